"""Algorithm 1 in the closed loop: with a perfect analytic model it beats the DFC."""

import math

import numpy as np
import pytest
from helpers import replay_residuals

from vaicam.config import default_config, override
from vaicam.control.analytic_model import GarbagePredictor, SpringForcePredictor
from vaicam.control.optimizer import ResidualOptimizer
from vaicam.control.phases import LINE
from vaicam.ma.layouts import DMA
from vaicam.references import StaticWaypoint
from vaicam.rollout.episode import run_episode


class _StepForce:
    """15 N, then a step down to 10 N at tau = 0.5 s.

    A step *down*: while the reference was constant, the residual drifted to the
    bound -rho (the DFC integrator and the residual are redundant at equilibrium
    and alpha = 25 N/m^2 is too weak to pull r back to 0), so only the upward
    direction of the residual is free. An upward step from there is tracked by
    the DFC alone (see the closing note of issue 4).
    """

    def __call__(self, tau):
        return 15.0 if tau < 0.5 else 10.0


_ONE_TAU = 1 - math.exp(-1)


def _fall_time(res, frac=_ONE_TAU):
    c = res.columns
    seg = c["phase"] == LINE
    t = c["t_s"][seg] - c["t_s"][seg][0]
    f = c["f_z_true_n"][seg]
    target = 15.0 - frac * 5.0
    return t[(t >= 0.5) & (f <= target)][0] - 0.5


def _run(optimizer=None, force_ref=None, duration_s=1.5):
    cfg = override(default_config(), "episode", speed_mps=0.0, force_mean_n=12.0,
                   force_amp_n=4.0, force_freq_hz=0.5)
    ref = StaticWaypoint(0.45, 0.0, duration_s)
    return run_episode(cfg, position_ref=ref, force_ref=force_ref, optimizer=optimizer,
                       layout=DMA if optimizer else None)


def _perfect_optimizer():
    cfg = default_config()
    z_surface = cfg.plant.table_height_m + cfg.plant.tip_radius_m
    model = SpringForcePredictor(DMA, k_npm=cfg.impedance.k_trans_npm, z_surface_m=z_surface)
    return ResidualOptimizer(cfg.optimizer, model), cfg


def test_perfect_model_tracks_a_force_step_faster_than_the_dfc():
    opt, cfg = _perfect_optimizer()
    dfc, vaicam = _run(force_ref=_StepForce()), _run(opt, force_ref=_StepForce())
    assert _fall_time(vaicam) < 0.1 * _fall_time(dfc)
    assert vaicam.metrics["rmse_n"] < dfc.metrics["rmse_n"]
    assert vaicam.metrics["fallback_steps"] == 0
    # The residual applied at every contact step is the optimizer's choice for the
    # state the controller measured (a fresh optimizer replayed on the log agrees).
    logged, replayed = replay_residuals(vaicam.columns, _perfect_optimizer()[0], DMA)
    assert logged.size > 1000
    np.testing.assert_array_equal(logged, replayed)
    # ... and right after the step down it lifts the setpoint (r > 0) at once.
    c = vaicam.columns
    line = np.flatnonzero(c["phase"] == LINE)
    k_step = line[0] + 500
    assert c["residual_m"][k_step + 2] > c["residual_m"][k_step - 1] + 0.002


class _StepUp:
    """10 N, then a step up to 15 N at tau = 0.5 s."""

    def __call__(self, tau):
        return 10.0 if tau < 0.5 else 15.0


def _rise_time(res, start_n, end_n, frac=_ONE_TAU):
    c = res.columns
    k = np.flatnonzero(c["phase"] == LINE)[0] + 500
    return int(np.flatnonzero(c["f_z_true_n"][k:] >= start_n + frac * (end_n - start_n))[0])


def test_an_upward_step_is_left_to_the_dfc_because_the_residual_sits_at_its_bound():
    """The limitation of Algorithm 1 that the downward step above avoids, measured.

    At a constant reference the residual drifts to -rho (the DFC integrator and the
    residual are redundant at equilibrium and alpha = 25 N/m^2 does not pull r back),
    so it cannot press harder when the reference rises: the step is tracked by the
    DFC's integrator alone, as slowly as without the optimizer. This test fails as
    soon as the optimizer (or its regulariser) frees the residual.
    """
    opt, cfg = _perfect_optimizer()
    dfc, vaicam = _run(force_ref=_StepUp()), _run(opt, force_ref=_StepUp())
    c = vaicam.columns
    k = np.flatnonzero(c["phase"] == LINE)[0] + 500
    np.testing.assert_array_equal(c["residual_m"][k - 200:k], -cfg.optimizer.rho_m)
    assert _rise_time(vaicam, 10.0, 15.0) == pytest.approx(_rise_time(dfc, 10.0, 15.0), rel=0.05)
    assert _rise_time(dfc, 10.0, 15.0) > 250          # ~ the DFC time constant, 0.29 s


def test_perfect_model_tracks_a_sine_better_than_the_dfc():
    opt, _ = _perfect_optimizer()
    dfc, vaicam = _run(duration_s=4.0), _run(opt, duration_s=4.0)
    assert vaicam.metrics["rmse_n"] < 0.5 * dfc.metrics["rmse_n"]


def test_non_finite_model_falls_back_to_the_dfc_command():
    cfg = default_config()
    opt = ResidualOptimizer(cfg.optimizer, GarbagePredictor(DMA))
    res = _run(opt, force_ref=_StepForce())
    dfc = _run(force_ref=_StepForce())
    assert res.metrics["fallback_steps"] > 0
    assert res.columns["fallback"][res.columns["phase"] == LINE].all()
    assert (res.columns["residual_m"] == 0).all()
    # falling back means exactly the DFC episode
    assert res.metrics["rmse_n"] == pytest.approx(dfc.metrics["rmse_n"], abs=1e-12)
