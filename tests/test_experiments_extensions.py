"""Experiment III: plans, summary, table, CLI errors, and a small end-to-end run."""

import json
import math

import pytest

from vaicam.cli import main
from vaicam.data.protocols import plan_protocol
from vaicam.errors import ConfigError
from vaicam.experiments.experiment_ext import (
    EXT_SIZES,
    EXT_SURFACES,
    extensions_table_markdown,
    plan_extensions,
    summarize,
)


def test_every_surface_gets_the_same_standard_test_lines():
    plans = plan_extensions("paper")
    assert set(plans) == {s for s, _ in EXT_SURFACES}
    test = {p.name: p for p in plan_protocol("test", "paper")}
    sz = EXT_SIZES["paper"]
    for surface, sp in plans.items():
        assert len(sp) == len(sz.speeds) * sz.per_speed
        for p in sp:
            base_name, s = p.name.split("@")
            assert s == surface == p.params["surface"]
            ref = test[base_name]                       # same line, reference and seed
            assert p.seed == ref.seed
            assert {k: v for k, v in p.params.items() if k != "surface"} == ref.params
    with pytest.raises(ConfigError):
        plan_extensions("huge")


def _fake(ctrl, surface, speed, rmse, viol=0, status="completed", recoveries=0):
    from vaicam.data.protocols import EpisodePlan

    p = EpisodePlan(f"x@{surface}", "test", "line", 0, {"speed_mps": speed, "surface": surface})
    return (ctrl, surface, p), {"metrics": {"rmse_n": rmse, "status": status,
                                            "contact_recoveries": recoveries,
                                            "invariant_violations": {"torque_rate": viol}},
                                "fallback_fraction": 0.25}


def test_summary_ratios_and_table_with_the_one_rule_for_early_ended_episodes():
    """An early-ended episode with a window is in the mean and counted; one without a
    window is only counted; a lost contact is in the mean and counted."""
    rows = [_fake("vaicam", "default", 0.1, 2.0), _fake("vaicam", "default", 0.1, 4.0,
                                                         recoveries=1),
            _fake("perfect", "default", 0.1, 1.0), _fake("perfect", "default", 0.1, 2.0, viol=1),
            _fake("vaicam", "default", 0.1, None, status="force_limit_stop"),
            _fake("vaicam", "default", 0.1, 9.0, status="force_limit_stop")]
    index, results = zip(*rows, strict=True)
    ext = summarize(list(index), list(results), ("vaicam", "perfect"), ["default"], (0.1,))
    cell = ext["rmse_n"]["vaicam"]["default"]
    assert cell["mean"] == [5.0] and cell["n"] == [3]      # (2 + 4 + 9) / 3: the stop is in
    assert cell["std"][0] == pytest.approx(math.sqrt(((2 - 5) ** 2 + 1 + 16) / 3))
    assert cell["ended_early"] == [2] and cell["no_window"] == [1]
    assert cell["lost_contact"] == [1]
    assert ext["episodes_not_completed"]["vaicam"] == 2
    assert ext["ratio_vaicam_over_perfect"]["default"] == [pytest.approx(5.0 / 1.5)]
    assert ext["ratio_vaicam_plus_over_vaicam"] is None
    assert ext["invariant_violations"] == {"vaicam": 0, "perfect": 1}
    md = extensions_table_markdown(ext)
    assert "| 0.1 | 5 ± 2.94 (2 ended early) | 1.5 ± 0.5 | vaicam 3, perfect 2 | 3.33 |" in md
    assert "VAICAM+ / VAICAM" not in md            # no VAICAM+: no column of dashes
    assert "perfect 1" in md and "ended early (safety stop) is in the mean" in md
    assert ext["fallback_fraction"]["vaicam"]["default"] == 0.25
    json.dumps(ext, allow_nan=False)
    assert "vaicam 25 %" in md
    assert not any(isinstance(v, float) and math.isnan(v)
                   for v in ext["ratio_vaicam_over_perfect"]["default"])


def test_cli_experiment_needs_its_folders(tmp_path, capsys):
    assert main(["experiment", "ma", "--out", str(tmp_path / "o")]) == 2
    assert "--sma --dma --test" in capsys.readouterr().err
    assert main(["experiment", "extensions", "--out", str(tmp_path / "o"),
                 "--controllers", "dfc,nope", "--no-progress"]) == 2
    assert "unknown controller" in capsys.readouterr().err


@pytest.mark.slow
def test_quick_extensions_end_to_end_and_resume(tmp_path):
    from helpers import train_tiny_dma

    from vaicam.experiments.experiment_ext import run_experiment_extensions

    dma = train_tiny_dma(tmp_path / "tiny")
    out = tmp_path / "ext"
    kw = {"models": {"dma": dma}, "controllers": ("dfc", "vaicam", "perfect"),
          "surfaces": ("default", "pad_mu"), "workers": 2, "progress": False}
    ext = run_experiment_extensions("quick", out, **kw)
    speeds = list(EXT_SIZES["quick"].speeds)
    assert ext["speeds_mps"] == speeds and ext["surfaces"] == ["default", "pad_mu"]
    for c in ("dfc", "vaicam", "perfect"):
        for s in ("default", "pad_mu"):
            r = ext["rmse_n"][c][s]
            assert len(r["mean"]) == len(r["std"]) == len(speeds)
            assert all(math.isfinite(x) and x > 0 for x in r["mean"])
        assert ext["invariant_violations"][c] == 0
        assert ext["episodes_not_completed"][c] == 0
    assert len(ext["ratio_vaicam_over_perfect"]["default"]) == len(speeds)
    for f in ("extensions.json", "table_extensions.md", "fig_extensions_rmse.png",
              "fig_extensions_trace.png"):
        assert (out / f).is_file(), f
    again = run_experiment_extensions("quick", out, **kw)      # every episode cached
    assert json.dumps(again, sort_keys=True) == json.dumps(ext, sort_keys=True)


def test_dfc_gain_sweep_structure_and_the_stronger_integral_tracks_better():
    from vaicam import cli
    from vaicam.experiments.dfc_gain import dfc_gain_sweep, to_markdown

    r = dfc_gain_sweep(None, factors=(1.0, 8.0), speeds=(0.3,), n_per_speed=1,
                       max_duration_s=1.0)
    assert list(r["rmse_n"]) == ["dfc ki x1", "dfc ki x8"]
    assert r["completed"] == {"dfc ki x1": "1/1", "dfc ki x8": "1/1"}
    assert r["rmse_n"]["dfc ki x8"][0] < r["rmse_n"]["dfc ki x1"][0]
    assert "| dfc ki x8 |" in to_markdown(r)
    with pytest.raises(SystemExit):
        cli.main(["dfc-gain", "--bogus"])
