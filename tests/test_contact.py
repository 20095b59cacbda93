"""Sliding contact behaves physically (SPEC.md section 2): f_t/f_n = mu, no chatter, no loss."""

import numpy as np
import pytest

from vaicam.config import default_config, override
from vaicam.experiments.episode import run_episode
from vaicam.plant.contact import coulomb_force

LINES = {0.01: 0.03, 0.1: 0.3, 0.5: 1.2}  # speed -> line length (>= 3 s of sliding)


@pytest.fixture(scope="module")
def sliding_runs():
    out = {}
    for speed, length in LINES.items():
        cfg = override(default_config(), "episode", speed_mps=speed, length_m=length,
                       force_mean_n=10.0, force_amp_n=0.0)
        out[speed] = run_episode(cfg)
    return out


@pytest.mark.parametrize("speed", list(LINES))
def test_friction_ratio_is_mu_while_sliding(sliding_runs, speed):
    m = sliding_runs[speed].metrics
    assert m["sliding_steps"] > 1000
    assert m["ft_ratio_mean"] == pytest.approx(0.2, rel=0.05)


@pytest.mark.parametrize("speed", list(LINES))
def test_no_loss_of_contact_at_constant_reference(sliding_runs, speed):
    res = sliding_runs[speed]
    assert res.metrics["contact_lost_steps"] == 0
    assert res.metrics["status"] == "completed"


@pytest.mark.parametrize("speed", list(LINES))
def test_no_normal_force_chatter_above_50hz(sliding_runs, speed):
    c = sliding_runs[speed].columns
    sliding = (c["phase"] == 2) & (c["v_tan_mps"] > 0.9 * speed)
    f = c["f_z_true_n"][sliding]
    assert f.size > 1000
    spec = np.fft.rfft(f - f.mean())
    freqs = np.fft.rfftfreq(f.size, d=1e-3)
    spec[freqs <= 50.0] = 0.0
    hf = np.fft.irfft(spec, n=f.size)
    assert np.sqrt(np.mean(hf**2)) < 0.2


def test_coulomb_force_model():
    out = np.zeros(2)
    mag = coulomb_force(np.array([0.1, 0.0]), 10.0, 0.2, 0.002, out)
    assert mag == pytest.approx(2.0, rel=1e-6)
    np.testing.assert_allclose(out, [-2.0, 0.0], atol=1e-6)
    assert coulomb_force(np.array([0.0, 0.0]), 10.0, 0.2, 0.002, out) == 0.0
    assert coulomb_force(np.array([0.0, 0.1]), 0.0, 0.2, 0.002, out) == 0.0
    # continuous through zero velocity, opposing the motion
    small = coulomb_force(np.array([0.0, -1e-4]), 10.0, 0.2, 0.002, out)
    assert 0 < small < 0.2 and out[1] > 0
