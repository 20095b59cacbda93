"""Sliding contact behaves physically (docs/design.md section 5): friction mu f_n against the
motion, no chatter, no loss of contact, no spurious force at rest."""

import numpy as np
import pytest

from vaicam.config import default_config, override
from vaicam.control.phases import LINE
from vaicam.plant.contact import coulomb_force
from vaicam.rollout.episode import build_position_reference, run_episode

LINES = {0.01: 0.03, 0.1: 0.3, 0.5: 1.2}  # speed -> line length (>= 3 s of sliding)


@pytest.fixture(scope="module")
def sliding_runs():
    out = {}
    for speed, length in LINES.items():
        cfg = override(default_config(), "episode", speed_mps=speed, length_m=length,
                       force_mean_n=10.0, force_amp_n=0.0)
        out[speed] = run_episode(cfg)
    return out


def _reference_along(res, cfg):
    """The line reference (y, ydot) at every LINE period of an episode."""
    c = res.columns
    line = c["phase"] == LINE
    t = c["t_s"][line] - c["t_s"][line][0]
    ref = build_position_reference(cfg)
    pos, vel = np.zeros(2), np.zeros(2)
    y, v = np.empty(t.size), np.empty(t.size)
    for i, tau in enumerate(t):
        ref.eval(tau, pos, vel)
        y[i], v[i] = pos[1], vel[1]
    return line, y, v


@pytest.mark.parametrize("speed", list(LINES))
def test_friction_lags_the_tip_by_mu_fn_over_the_stiffness(sliding_runs, speed):
    """Independent of how friction is imposed: at constant sliding speed the impedance
    spring must hold the friction force, so the tip lags its reference along the line
    by mu f_n / K_d (behind it: the force opposes the motion)."""
    res = sliding_runs[speed]
    c, cfg = res.columns, res.config
    line, y_ref, v_ref = _reference_along(res, cfg)
    steady = np.abs(v_ref - speed) < 1e-12          # the constant-speed part of the line
    assert steady.sum() > 1000
    lag = (y_ref - c["y_m"][line])[steady].mean()
    expected = cfg.plant.friction_mu * c["f_z_true_n"][line][steady].mean() / \
        cfg.impedance.k_trans_npm
    assert lag == pytest.approx(expected, rel=0.1)
    assert res.metrics["ft_ratio_mean"] == pytest.approx(0.2, rel=0.05)   # the F/T reading


def test_no_tangential_force_and_no_creep_at_rest():
    cfg = override(default_config(), "episode", speed_mps=0.0, static_duration_s=1.0,
                   force_mean_n=10.0, force_amp_n=0.0)
    c = run_episode(cfg).columns
    line = c["phase"] == LINE
    assert np.abs(c["f_t_n"][line]).max() < 0.05
    assert np.ptp(c["y_m"][line]) < 1e-5 and np.ptp(c["x_m"][line]) < 1e-5


@pytest.mark.parametrize("speed", list(LINES))
def test_no_loss_of_contact_at_constant_reference(sliding_runs, speed):
    res = sliding_runs[speed]
    assert res.metrics["contact_lost_steps"] == 0
    assert res.metrics["status"] == "completed"


@pytest.mark.parametrize("speed", list(LINES))
def test_no_normal_force_chatter_above_50hz(sliding_runs, speed):
    c = sliding_runs[speed].columns
    sliding = (c["phase"] == LINE) & (c["v_tan_mps"] > 0.9 * speed)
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
