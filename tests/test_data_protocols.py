"""Protocols produce the speeds and references they claim; seeds make them reproducible."""

import math

import numpy as np
import pytest

from vaicam.data.protocols import TEST_SPEEDS_MPS, plan_protocol
from vaicam.errors import ConfigError


def test_paper_test_set_is_110_lines_10_per_speed():
    plans = plan_protocol("test", "paper", seed=0)
    assert len(plans) == 110
    speeds = [p.params["speed_mps"] for p in plans]
    for v in TEST_SPEEDS_MPS:
        assert speeds.count(v) == 10
    for p in plans:
        assert p.motion == "line" and p.params["length_m"] == pytest.approx(1.2)
        assert 8 <= p.params["force_mean_n"] <= 16 and 2 <= p.params["force_amp_n"] <= 6
        assert 0.1 <= p.params["force_freq_hz"] <= 0.5
        assert p.params["exploration_m"] == 0.0  # executed with the DFC alone
    assert len({p.seed for p in plans}) == 110


def test_paper_sma_is_static_9_train_1_val_with_exaggerated_force():
    plans = plan_protocol("sma", "paper", seed=0)
    assert [p.split for p in plans].count("train") == 9
    assert [p.split for p in plans].count("val") == 1
    assert all(p.motion == "static" for p in plans)
    assert min(p.params["force_amp_n"] for p in plans) > 2.0
    assert all(p.params["force_mean_n"] - p.params["force_amp_n"] >= 2.0 - 1e-12 for p in plans)


def test_paper_dma_sweeps_the_test_speed_range():
    plans = plan_protocol("dma", "paper", seed=0)
    train = [p for p in plans if p.split == "train"]
    val = [p for p in plans if p.split == "val"]
    assert len(val) == 11
    assert sorted(p.params["peak_speed_mps"] for p in val) == pytest.approx(TEST_SPEEDS_MPS)
    peaks = [2 * math.pi * p.params["freq_hz"] * p.params["amplitude_m"] for p in train]
    assert max(peaks) >= 0.5 and min(peaks) <= 0.2
    from vaicam.references import SineReference

    pos, vel = np.zeros(2), np.zeros(2)
    for p in train:  # within each episode the speed sweeps the whole range 0 .. peak
        ref = SineReference(0.45, 0.0, p.params["amplitude_m"], p.params["freq_hz"],
                            p.params["duration_s"])
        speeds = []
        for t in np.arange(0.0, ref.duration_s, 0.001):
            ref.eval(t, pos, vel)
            speeds.append(abs(vel[1]))
        assert min(speeds) < 1e-3
        assert max(speeds) >= 0.999 * p.params["peak_speed_mps"]


def test_same_seed_same_plan_other_seed_other_plan():
    a, b = plan_protocol("dma", "quick", 3), plan_protocol("dma", "quick", 3)
    assert a == b
    assert plan_protocol("dma", "quick", 4) != a


def test_unknown_protocol_or_profile():
    with pytest.raises(ConfigError, match="valid protocols"):
        plan_protocol("xyz", "quick")
    with pytest.raises(ConfigError, match="valid profiles"):
        plan_protocol("sma", "huge")


def test_sine_reference_speed_sweep():
    from vaicam.references import SineReference

    ref = SineReference(0.45, 0.0, 0.5, 0.15, 10.0)
    pos, vel = np.zeros(2), np.zeros(2)
    speeds = []
    for t in np.arange(0, 1 / 0.15, 0.001):
        ref.eval(t, pos, vel)
        speeds.append(abs(vel[1]))
    assert max(speeds) == pytest.approx(ref.peak_speed_mps, rel=1e-4)
    assert min(speeds) < 1e-3


def test_line_reference_length_speed_and_smooth_ends():
    from vaicam.references import LineReference

    ref = LineReference(0.45, -0.6, 0.0, 1.0, 1.2, 0.5, 1.0)
    pos, vel = np.zeros(2), np.zeros(2)
    ts = np.arange(0, ref.duration_s + 1e-9, 0.001)
    ys, vs = [], []
    for t in ts:
        ref.eval(t, pos, vel)
        ys.append(pos[1])
        vs.append(vel[1])
    assert ys[-1] == pytest.approx(0.6, abs=1e-9) and ys[0] == pytest.approx(-0.6)
    assert max(vs) == pytest.approx(0.5) and vs[0] == 0.0 and abs(vs[-1]) < 1e-3
    acc = np.diff(vs) / 0.001
    assert np.abs(acc).max() <= 1.0 + 1e-3
    # the velocity integrates to the position
    assert np.sum(vs) * 0.001 == pytest.approx(1.2, abs=2e-3)


@pytest.mark.parametrize("protocol", ["sma", "dma", "dma_surf"])
def test_training_data_variants_differ_only_in_the_exploration(protocol):
    """``paper`` (the default) records the base controller alone; ``explore`` adds the
    +-3 mm residual; names, seeds and references are the same plans."""
    from vaicam.data.protocols import DATA_VARIANTS, EXPLORATION_M

    default = plan_protocol(protocol, "quick", seed=0)
    paper = plan_protocol(protocol, "quick", seed=0, variant="paper")
    explore = plan_protocol(protocol, "quick", seed=0, variant="explore")
    assert default == paper
    assert all(p.params["exploration_m"] == 0.0 for p in paper)
    assert all(p.params["exploration_m"] == EXPLORATION_M for p in explore)
    for a, b in zip(paper, explore, strict=True):
        assert (a.name, a.seed, a.split) == (b.name, b.seed, b.split)
        assert {k: v for k, v in a.params.items() if k != "exploration_m"} == {
            k: v for k, v in b.params.items() if k != "exploration_m"}
    assert set(DATA_VARIANTS) >= {"paper", "explore"}


def test_the_test_set_never_explores_and_unknown_variants_are_refused():
    assert plan_protocol("test", "quick", variant="explore") == plan_protocol("test", "quick")
    with pytest.raises(ConfigError, match="valid data variants: paper, explore, mixed"):
        plan_protocol("sma", "quick", variant="bogus")


def test_mixed_variant_explores_every_other_episode_sparsely():
    paper, mixed = plan_protocol("dma", "quick"), plan_protocol("dma", "quick", variant="mixed")
    tr = [p for p in mixed if p.split == "train"]
    va = [p for p in mixed if p.split == "val"]
    for plans in (tr, va):
        assert [p.params["exploration_m"] > 0 for p in plans] == [i % 2 == 1
                                                                  for i in range(len(plans))]
    for a, b in zip(paper, mixed, strict=True):   # same plans, only the exploration differs
        assert (a.name, a.seed) == (b.name, b.seed)
        assert a.params["force_mean_n"] == b.params["force_mean_n"]
    explored = [p for p in mixed if p.params["exploration_m"] > 0]
    assert all(p.params["exploration_zero_prob"] == 0.5 for p in explored)
    assert all(p.params["exploration_m"] == 0.003 for p in explored)
    sma = plan_protocol("sma", "quick", variant="mixed")
    assert sma[-1].split == "val" and sma[-1].params["exploration_m"] > 0


def test_fast_variant_covers_force_sines_up_to_5_hz_and_changes_nothing_else():
    from vaicam.data.protocols import DATA_VARIANTS

    paper = plan_protocol("dma", "paper", seed=0)
    fast = plan_protocol("dma", "paper", seed=0, variant="fast")
    f = [p.params["force_freq_hz"] for p in fast]
    assert 0.2 <= min(f) and max(f) <= 5.0 and max(f) > 3.0
    for a, b in zip(paper, fast, strict=True):
        assert (a.name, a.seed, a.split) == (b.name, b.seed, b.split)
        assert {k: v for k, v in a.params.items() if k != "force_freq_hz"} == {
            k: v for k, v in b.params.items() if k != "force_freq_hz"}
    assert not DATA_VARIANTS["fast"].in_extensions and DATA_VARIANTS["explore"].in_extensions
