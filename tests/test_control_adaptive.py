"""The adaptive DFC (vaicam.control.adaptive): its estimator, its schedule, its stability
limit against an independent computation, and the closed loop on a soft surface."""

import math

import numpy as np
import pytest

from vaicam.config import default_config, from_dict, override
from vaicam.control.adaptive import (
    ADA_P,
    ADA_S,
    ada_estimate,
    ada_reset,
    ada_schedule,
    adaptive_params,
    stability_limit,
)
from vaicam.registry import controller_info
from vaicam.rollout.episode import run_episode


def _params(cfg=None):
    p = np.zeros(ADA_P.N)
    cfg = cfg or default_config()
    adaptive_params(override(cfg, "episode", controller="dfc_adaptive"), p)
    p[ADA_P.on] = 1.0
    return p


def _numpy_limit(k, b, K=1700.0, D=41.23105625617661, m=5.5, dt=1e-3, d=2.0):
    """The same stability limit by brute force: the loop on a dense grid (complex numpy),
    the first crossing of -pi of its unwrapped phase."""
    w = np.logspace(0.0, np.log10(np.pi / dt * 0.999), 200001)
    s = 1j * w
    loop = (dt / (1 - np.exp(-s * dt)) * K * (k + b * s) / (m * s**2 + (D + b) * s + K + k)
            * np.exp(-s * dt * d))
    ph = np.unwrap(np.angle(loop))
    i = int(np.argmax(ph <= -np.pi))
    return 1.0 / abs(loop[i])


@pytest.mark.parametrize("k,b", [(5.17e6, 5.4e4), (5.2e6, 2000.0), (1e4, 150.0),
                                 (5000.0, 100.0), (3e5, 700.0)])
def test_the_stability_limit_matches_a_brute_force_computation(k, b):
    assert stability_limit(_params(), k, b) == pytest.approx(_numpy_limit(k, b), rel=2e-3)


def test_the_limit_predicts_what_the_tuned_dfc_does_on_the_catalogue():
    """Measured with the DFC (scripts/adaptive_brackets.py): the default table takes 0.512 (the
    tune-dfc optimum), wood rings between 0.128 and 0.192, soft and pad above 0.032 and
    below 0.064: the identified loop's limit falls in each bracket."""
    p = _params()
    assert stability_limit(p, 5.17e6, 5.4e4) > 0.512
    assert 0.128 < stability_limit(p, 5.2e6, 2000.0) < 0.25
    for k, b in ((1e4, 150.0), (5000.0, 100.0)):
        assert 0.032 < stability_limit(p, k, b) < 0.064


def test_on_the_nominal_table_the_schedule_gives_the_tuned_gains():
    cfg = default_config()
    p = _params(cfg)
    s = np.zeros(ADA_S.N)
    ada_reset(p, s)
    assert s[ADA_S.k_hat] == cfg.dfc_adaptive.k_prior_npm
    assert s[ADA_S.ki] == pytest.approx(cfg.dfc_tuned.ki_mpns, rel=1e-12)
    assert s[ADA_S.kp] == pytest.approx(cfg.dfc_tuned.kp_mpn, rel=1e-12)
    # a soft, lightly damped surface: the contact mode caps the gain far below
    s[ADA_S.k_hat], s[ADA_S.b_hat], s[ADA_S.ki] = 1e4, 150.0, 0.0
    ada_schedule(p, s)
    assert s[ADA_S.ki] == pytest.approx(cfg.dfc_adaptive.stability_fraction
                                        * stability_limit(p, 1e4, 150.0))
    # the gain rises at most by its doubling time
    s[ADA_S.k_hat], s[ADA_S.b_hat] = 5.17e6, 5.4e4
    before = s[ADA_S.ki]
    ada_schedule(p, s)
    assert s[ADA_S.ki] == pytest.approx(before * p[ADA_P.rise])


def test_rls_identifies_stiffness_and_damping_under_excitation():
    """Synthetic contact f = k pen + b pen_dot + noise with a 5 Hz motion of the tip: from
    the nominal prior, the estimate converges to the surface within 5 %."""
    cfg = default_config()
    p = _params(cfg)
    s = np.zeros(ADA_S.N)
    ada_reset(p, s)
    rng = np.random.default_rng(0)
    k, b, dt = 8000.0, 120.0, 1e-3
    for i in range(3000):
        t = i * dt
        pen = 1.5e-3 + 3e-4 * math.sin(2 * math.pi * 5 * t) + 1e-4 * math.sin(2 * math.pi * 23 * t)
        pend = (3e-4 * 2 * math.pi * 5 * math.cos(2 * math.pi * 5 * t)
                + 1e-4 * 2 * math.pi * 23 * math.cos(2 * math.pi * 23 * t))
        f = k * pen + b * pend + 0.05 * rng.standard_normal()
        ada_estimate(p, s, 0.1 - pen, -pend, f)
    assert s[ADA_S.k_hat] == pytest.approx(k, rel=0.05)
    assert s[ADA_S.b_hat] == pytest.approx(b, rel=0.05)
    assert s[ADA_S.updates] > 1000
    # without excitation (no force change over the window) nothing is updated
    for _ in range(cfg.dfc_adaptive.window):
        ada_estimate(p, s, 0.1, 0.0, 12.0)
    n = s[ADA_S.updates]
    for _ in range(200):
        ada_estimate(p, s, 0.1, 0.0, 12.0)
    assert s[ADA_S.updates] == n


def _line(surface, controller, speed=0.3):
    cfg = override(default_config(), "episode", speed_mps=speed, length_m=0.3,
                   force_mean_n=12.0, force_amp_n=3.0, force_freq_hz=0.5,
                   controller=controller)
    cfg = override(cfg, "dfc", settle_s=0.5)
    return run_episode(override(cfg, "plant", surface=surface)).metrics


def test_the_adaptive_dfc_holds_a_soft_surface_where_the_tuned_one_rings():
    tuned = _line("soft", "dfc_tuned")
    adaptive = _line("soft", "dfc_adaptive")
    assert adaptive["status"] == "completed"
    assert adaptive["rmse_n"] < 0.25 * tuned["rmse_n"]
    # and on the nominal table it is the tuned DFC, to a few per cent
    a, t = _line("default", "dfc_adaptive"), _line("default", "dfc_tuned")
    assert a["rmse_n"] == pytest.approx(t["rmse_n"], rel=0.05)


def test_the_rows_and_their_config():
    assert controller_info("dfc_adaptive").adaptive
    assert controller_info("vaicam_m_adaptive").adaptive
    assert controller_info("vaicam_m_adaptive").layout == "dma_hist"
    assert not controller_info("dfc_tuned").adaptive
    cfg = from_dict({"dfc_adaptive": {"stability_fraction": 0.25}})
    assert cfg.dfc_adaptive.stability_fraction == 0.25
    from vaicam.errors import ConfigError

    with pytest.raises(ConfigError):
        from_dict({"dfc_adaptive": {"stability_fraction": -1.0}})
