"""VAICAM+ (vaicam.control.optimizer_plus): spread term, residual bleed, lookahead."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vaicam.config import OptimizerConfig, OptimizerPlusConfig, default_config, from_dict
from vaicam.control.analytic_model import SpringForcePredictor
from vaicam.control.force_controller import FC_P, ForceTrackingController
from vaicam.control.optimizer import ResidualOptimizer
from vaicam.control.optimizer_plus import (
    EnsembleRollout,
    LinearDeltaStateModel,
    VaicamPlusOptimizer,
)
from vaicam.errors import ConfigError
from vaicam.ma.layouts import DMA
from vaicam.registry import layout_of

RHO = 0.003
K_NPM = 1700.0
OFF = OptimizerPlusConfig(spread_weight=0.0, bleed_rate_hz=0.0, lookahead_steps=1)


class WavySpring:
    """Spring with a ripple, a first-order response and a spread that varies with z."""

    layout = DMA

    def __init__(self, gamma: float = 0.7, spread_slope: float = 0.0, spread0: float = 0.1):
        self.gamma, self.spread_slope, self.spread0 = gamma, spread_slope, spread0

    def predict_force(self, state, z_cmd, out_mean, out_spread) -> None:
        k = z_cmd.shape[0]
        f_z = state[DMA.force_index]
        f_ss = np.maximum(0.0, -K_NPM * z_cmd + 0.2 * np.sin(3000.0 * z_cmd))
        out_mean[:k] = f_z + self.gamma * (f_ss - f_z)
        # Spread rising with the setpoint (relative to the surface at z = 0).
        out_spread[:k] = self.spread0 + self.spread_slope * np.maximum(0.0, z_cmd + 0.006)


def _opt_cfg(search: str, **kw) -> OptimizerConfig:
    return OptimizerConfig(search=search, **kw)


@pytest.mark.parametrize("search", ["coarse_to_fine", "dense"])
@pytest.mark.parametrize("beta_mode", ["residual", "setpoint"])
def test_all_off_is_bit_identical_to_vaicam_in_a_replay(search, beta_mode):
    """Closed-loop-like replay (moving x_f and f_ref, a first-order plant): same
    residuals, costs and predictions bit for bit."""
    cfg = _opt_cfg(search, beta_mode=beta_mode)
    base = ResidualOptimizer(cfg, WavySpring(spread_slope=50.0))
    plus = VaicamPlusOptimizer(cfg, OFF, WavySpring(spread_slope=50.0))
    rng = np.random.default_rng(3)
    s = np.zeros(DMA.n_state)
    f = 10.0
    for k in range(600):
        x_f = -0.006 + 0.002 * math.sin(k / 40.0) + 1e-5 * rng.standard_normal()
        f_ref = 10.0 + 4.0 * math.sin(k / 70.0)
        s[DMA.force_index] = f
        r1 = base.step(s, x_f, f_ref)
        r2 = plus.step(s, x_f, f_ref)
        assert r1 == r2
        assert base.last_cost == plus.last_cost
        assert base.last_f_hat_n == plus.last_f_hat_n
        assert base.last_spread_n == plus.last_spread_n
        assert base.n_evals == plus.n_evals
        f = 0.5 * f + 0.5 * max(0.0, -K_NPM * (x_f + r1)) + 0.05 * rng.standard_normal()


def test_defaults_leave_vaicam_bit_identical_on_a_short_episode():
    """The vaicam controller (ResidualOptimizer) is untouched by the new section, and
    VAICAM+ with every addition off reproduces it exactly (analytic stand-in model)."""
    from vaicam.rollout.episode import run_episode

    cfg = from_dict({"dfc": {"settle_s": 0.2},
                     "episode": {"speed_mps": 0.2, "length_m": 0.06, "controller": "vaicam"}})
    z_s = cfg.plant.table_height_m + cfg.plant.tip_radius_m
    cols = []
    for opt in (ResidualOptimizer(cfg.optimizer, SpringForcePredictor(DMA, z_surface_m=z_s)),
                VaicamPlusOptimizer(cfg.optimizer, OFF,
                                    SpringForcePredictor(DMA, z_surface_m=z_s))):
        res = run_episode(cfg, optimizer=opt, layout=DMA)
        assert sum(res.metrics["invariant_violations"].values()) == 0
        cols.append(res.columns)
    assert cols[0].keys() == cols[1].keys()
    for key in cols[0]:
        assert np.array_equal(cols[0][key], cols[1][key]), key
    assert np.abs(cols[0]["residual_m"]).max() > 0.0       # the residual did act


@pytest.mark.parametrize("search", ["coarse_to_fine", "dense"])
def test_spread_term_moves_the_argmin_away_from_uncertain_candidates(search):
    # f_ref = 10 N is met at z = -10/1700 (r ~ +0.12 mm with x_f = -6 mm); the spread
    # rises by 5 N/mm above z = -6 mm, so with lambda = 1 the force gain of going up
    # (1.7 N/mm) no longer pays: the optimum drops to r = 0.
    cfg = _opt_cfg(search, alpha=0.0, beta=0.0)
    pred = WavySpring(gamma=1.0, spread_slope=5000.0, spread0=0.1)
    s = np.zeros(DMA.n_state)
    s[DMA.force_index] = 10.0
    x_f = -0.0065
    r_base = ResidualOptimizer(cfg, pred).step(s, x_f, 10.0)
    plus = VaicamPlusOptimizer(cfg, OptimizerPlusConfig(spread_weight=1.0), pred)
    r_plus = plus.step(s, x_f, 10.0)
    cell = 2 * RHO / 60
    z_root = -10.0 / K_NPM
    assert abs((x_f + r_base) - z_root) < 2 * cell
    assert x_f + r_base > -0.006                       # VAICAM goes into the uncertain zone
    assert x_f + r_plus <= -0.006 + 1e-12              # VAICAM+ stays out of it
    assert r_plus < r_base
    assert plus.last_spread_n < 0.1 + 1e-9 + 5000.0 * 1e-12


def _contact_controller(opt):
    """A controller just in contact at z = 0 whose DFC integrator is off (ki = 0), so
    that x_f moves only by the bleed; the residual is applied in full from contact on
    (``handover_s = 0``: no hand-in ramp, which tests/test_rollout_faults.py checks)."""
    cfg = from_dict({"dfc": {"ki_mpns": 0.0, "kp_mpn": 0.0},
                     "safety": {"supervisor": {"handover_s": 0.0}}})
    ctrl = ForceTrackingController(cfg, opt, DMA)
    ctrl.reset(0.0)
    for i in range(100):           # approach: the free-space tare (safety.supervisor.tare_s)
        ctrl.step(0.001, 0.0, 0.1, 1e-3 * (i % 7), 10.0)
    for i in range(100):           # then contact is confirmed
        ctrl.step(0.0, 0.0, 0.1, 5.0 + 1e-3 * i, 10.0)
        if ctrl.in_contact_mode:
            break
    assert ctrl.in_contact_mode
    return ctrl


def test_bleed_is_bumpless_and_keeps_the_residual_within_rho():
    """A reference the model says needs more than rho: VAICAM pins r at -rho, VAICAM+
    moves it into the DFC setpoint. At every transfer the command equals what the
    optimizer chose (x_f_before + r*); the applied residual stays inside [-rho, rho]."""
    plus_cfg = OptimizerPlusConfig(bleed_rate_hz=100.0)
    # Surface at the contact height: f_ref = 12 N needs z ~ -7 mm, x_f starts at ~0.
    pred = SpringForcePredictor(DMA, z_surface_m=0.0)
    opt = VaicamPlusOptimizer(OptimizerConfig(), plus_cfg, pred)
    ctrl = _contact_controller(opt)
    ref = _contact_controller(ResidualOptimizer(OptimizerConfig(), pred))
    z_prev = ctrl.z_cmd
    gain = 100.0 * ctrl.dt
    cell = 2 * RHO / 60
    rs = []
    for k in range(400):
        f_meas = 4.0 + 1e-3 * (k % 7)                   # (the model sees only f_ref)
        zref0 = ctrl.dfc.z_ref_m
        bled0 = ctrl.bled_m
        z_cmd = ctrl.step(0.0, 0.0, 0.1, f_meas, 12.0)
        r_star = opt.r_prev_m + (ctrl.bled_m - bled0)  # what the optimizer chose this period
        assert abs(ctrl.residual) <= RHO + 1e-15
        assert not ctrl.fallback
        # bumpless: the command is x_f(before the transfer) + r*
        assert z_cmd == pytest.approx(ctrl.x_f - (ctrl.bled_m - bled0) + r_star, abs=1e-15)
        assert ctrl.dfc.z_ref_m - zref0 == pytest.approx(ctrl.bled_m - bled0, abs=1e-15)
        if abs(r_star) > 0 and abs(ctrl.bled_m) < 0.01 - 1e-12:
            assert ctrl.bled_m - bled0 == pytest.approx(gain * r_star, rel=1e-9, abs=1e-15)
        # continuity after the first contact period (where VAICAM too jumps to -rho): at
        # most one grid cell plus the last transfer (gain * rho) per period
        if k > 0:
            assert abs(z_cmd - z_prev) <= cell + gain * RHO + 1e-12
        z_prev = z_cmd
        rs.append(ctrl.residual)
        ref.step(0.0, 0.0, 0.1, f_meas, 12.0)
    assert abs(ctrl.bled_m) <= 0.01 + 1e-15
    # The setpoint took the offset (12 N needs z = -7.06 mm) and the residual re-centred.
    assert ctrl.bled_m < -0.006
    assert abs(rs[-1]) < 0.2 * RHO
    assert ctrl.z_cmd == pytest.approx(-12.0 / K_NPM, abs=2 * cell)
    assert ref.residual == pytest.approx(-RHO)         # while VAICAM's sits on it


def test_bleed_never_runs_for_vaicam_or_on_fallback():
    from vaicam.control.analytic_model import GarbagePredictor

    pred = SpringForcePredictor(DMA, z_surface_m=0.0)
    ctrl = _contact_controller(ResidualOptimizer(OptimizerConfig(), pred))
    assert ctrl.p[FC_P.bleed_gain] == 0.0
    plus = OptimizerPlusConfig(bleed_rate_hz=100.0)
    broken = _contact_controller(VaicamPlusOptimizer(OptimizerConfig(), plus,
                                                     GarbagePredictor(DMA)))
    for k in range(50):
        ctrl.step(0.0, 0.0, 0.1, 4.0 + 1e-3 * (k % 3), 12.0)
        broken.step(0.0, 0.0, 0.1, 4.0 + 1e-3 * (k % 3), 12.0)
        assert broken.fallback and broken.residual == 0.0
    assert ctrl.bled_m == 0.0 and broken.bled_m == 0.0
    assert ctrl.residual == pytest.approx(-RHO)


def _lag_model(g: float = 0.5, z_s: float = 0.0) -> LinearDeltaStateModel:
    """delta f = g (K (z_s - z_cmd) - f): a first-order force lag; other states frozen."""
    fi = DMA.force_index
    A = np.zeros((4, 4))
    A[fi, fi] = -g
    b = np.zeros(4)
    b[fi] = -g * K_NPM
    c = np.zeros(4)
    c[fi] = g * K_NPM * z_s
    return LinearDeltaStateModel(DMA, A, b, c, spread_n=0.05)


@pytest.mark.parametrize("search", ["coarse_to_fine", "dense"])
def test_lookahead_on_a_linear_model_picks_the_expected_setpoint(search):
    """f_{j} = f_ss + (1-g)^j (f_0 - f_ss): the one-step optimum overshoots (deadbeat),
    the terminal-H optimum solves f_H = f_ref, the uniform one lies in between."""
    g, f0, f_ref, x_f = 0.5, 8.0, 10.0, -10.0 / K_NPM
    model = _lag_model(g)
    cfg = _opt_cfg(search, alpha=0.0, beta=0.0)
    s = np.zeros(4)
    s[DMA.force_index] = f0
    grid = np.linspace(-RHO, RHO, 61)

    def nearest(f_ss: float) -> float:
        return float(grid[np.argmin(np.abs(grid + x_f + f_ss / K_NPM))])

    one = VaicamPlusOptimizer(cfg, OptimizerPlusConfig(), model).step(s, x_f, f_ref)
    assert one == pytest.approx(nearest(f0 + (f_ref - f0) / g), abs=1e-12)
    H = 3
    a = (1 - g) ** H
    term = VaicamPlusOptimizer(cfg, OptimizerPlusConfig(lookahead_steps=H,
                                                        lookahead_weighting="terminal"),
                               model, rollout=model)
    r_term = term.step(s, x_f, f_ref)
    assert r_term == pytest.approx(nearest((f_ref - a * f0) / (1 - a)), abs=1e-12)
    assert term.last_f_hat_n == pytest.approx(f0 + g * (K_NPM * -(x_f + r_term) - f0))
    assert term.last_spread_n == pytest.approx(0.05)
    uni = VaicamPlusOptimizer(cfg, OptimizerPlusConfig(lookahead_steps=H), model,
                              rollout=model)
    r_uni = uni.step(s, x_f, f_ref)
    # brute force of the uniform horizon cost over the grid
    z = x_f + grid
    f_ss = -K_NPM * z
    cost = np.mean([np.abs(f_ref - (f_ss + (1 - g) ** j * (f0 - f_ss))) for j in range(1, H + 1)],
                   axis=0)
    assert r_uni == pytest.approx(float(grid[np.argmin(cost)]), abs=1e-12)
    assert one < r_uni <= r_term + 1e-12 or one > r_uni >= r_term - 1e-12


def test_ensemble_rollout_matches_the_force_predictor():
    import torch

    from vaicam.ma.ensemble import BatchedEnsemble, EnsembleModel

    torch.manual_seed(0)
    module = BatchedEnsemble(5, 4, hidden=(16, 16), members=3)
    rng = np.random.default_rng(0)
    X = rng.normal([0.11, 0.0, 0.2, 10.0, 0.108], [0.002, 0.01, 0.1, 3.0, 0.002], (500, 5))
    Y = rng.normal(0.0, [1e-5, 1e-3, 1e-3, 0.5], (500, 4))
    module.set_normalization(X, Y)
    model = EnsembleModel(module, DMA)
    roll = EnsembleRollout(model)
    pred = model.predictor()
    s = X[0, :4].copy()
    z = 0.108 + np.linspace(-0.003, 0.003, 9)
    mean, spread = np.empty(9), np.empty(9)
    pred.predict_force(s, z, mean, spread)
    D, sp = np.empty((9, 4)), np.empty(9)
    roll.predict_delta_state(np.tile(s, (9, 1)), z, D, sp)
    np.testing.assert_allclose(s[3] + D[:, 3], mean, rtol=0, atol=1e-4)
    np.testing.assert_allclose(sp, spread, rtol=1e-3, atol=1e-5)
    members = model.predict_members(np.column_stack([np.tile(s, (9, 1)), z]))
    np.testing.assert_allclose(D, members.mean(axis=0), rtol=1e-3, atol=1e-6)


def test_configuration_is_validated_and_registered():
    with pytest.raises(ConfigError):
        from_dict({"optimizer_plus": {"spread_weight": -1.0}})
    with pytest.raises(ConfigError):
        from_dict({"optimizer_plus": {"lookahead_weighting": "both"}})
    with pytest.raises(ConfigError):
        from_dict({"optimizer_plus": {"bleed_threshold": 1.5}})
    with pytest.raises(ConfigError):
        VaicamPlusOptimizer(OptimizerConfig(), OptimizerPlusConfig(lookahead_steps=3),
                            SpringForcePredictor(DMA))
    assert from_dict({"episode": {"controller": "vaicam_plus"}}).episode.controller == \
        "vaicam_plus"
    assert layout_of("vaicam_plus") == "dma"
    assert default_config().optimizer_plus == OptimizerPlusConfig()


class _ShiftedBase(ResidualOptimizer):
    """The base optimizer with VAICAM+'s off-grid r*(k-1) (its own dense search)."""

    shift_previous = VaicamPlusOptimizer.shift_previous


@pytest.mark.parametrize("kind", ["base", "plus"])
def test_both_search_modes_use_the_exact_previous_residual(kind):
    """After the bleed moved r*(k-1) off the grid, the rate penalty of every candidate is
    beta |r - r*(k-1)| at the exact value, in 'dense' (whose precomputed rows are for
    grid points only) as in 'coarse_to_fine': the costs equal a brute-force evaluation
    and both modes pick its argmin with its cost."""
    pred = SpringForcePredictor(DMA, k_npm=1600.0, z_surface_m=0.0)
    state = np.array([-0.007, 0.0, 0.1, 11.0])
    x_f, f_ref = -0.0075, 12.3
    results = {}
    for search in ("dense", "coarse_to_fine"):
        cfg = OptimizerConfig(search=search, beta=2000.0)
        opt = (_ShiftedBase(cfg, pred) if kind == "base"
               else VaicamPlusOptimizer(cfg, OptimizerPlusConfig(), pred))
        opt.set_previous(0.0012)
        opt.shift_previous(-0.00003)          # 0.3 of a cell: between two grid points
        r_prev = opt.r_prev_m
        assert r_prev not in opt.grid_m.tolist()
        grid = opt.grid_m
        mean, spread = np.empty(grid.size), np.empty(grid.size)
        pred.predict_force(state, grid + x_f, mean, spread)
        want = np.abs(mean - f_ref) + (cfg.alpha * grid * grid + cfg.beta * np.abs(grid - r_prev))
        r = opt.step(state, x_f, f_ref)
        b = int(np.argmin(want))
        assert r == grid[b] and opt.last_cost == want[b], search
        if search == "dense" and kind == "base":
            np.testing.assert_array_equal(opt.costs, want)
        results[search] = (r, opt.last_cost)
    assert results["dense"] == results["coarse_to_fine"]
