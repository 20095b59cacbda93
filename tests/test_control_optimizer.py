"""Residual optimizer of Algorithm 1 and its analytic force predictors."""

from __future__ import annotations

import functools
import math
import tracemalloc

import numpy as np
import pytest

from vaicam.config import OptimizerConfig
from vaicam.control.analytic_model import GarbagePredictor, SpringForcePredictor
from vaicam.control.optimizer import ResidualOptimizer, time_step
from vaicam.errors import ConfigError
from vaicam.ma.layouts import DMA, SMA

K_NPM = 1700.0
RHO = 0.003
MODES = ("residual", "setpoint")


class PerturbedSpring:
    """Spring model with smooth nonlinear perturbations (stand-in for a learned MA).

    f_ss = max(0, k d (1 + c d) + a sin(w z + phase)),  d = z_s - z_cmd,
    f_hat = f_z + gamma (f_ss - f_z).
    """

    layout = DMA

    def __init__(self) -> None:
        self.k, self.gamma, self.a, self.w, self.ph, self.c = K_NPM, 1.0, 0.0, 1.0, 0.0, 0.0
        self.fz, self.spread = 0.0, 0.0

    def randomize(self, rng: np.random.Generator, *, weak: bool = False) -> None:
        self.k = rng.uniform(1200.0, 2200.0)
        self.gamma = rng.uniform(0.05, 0.25) if weak else rng.uniform(0.5, 1.0)
        self.a = rng.uniform(0.0, 0.3)
        self.w = 2 * np.pi / rng.uniform(0.003, 0.010)
        self.ph = rng.uniform(0.0, 2 * np.pi)
        self.c = rng.uniform(-20.0, 20.0)
        self.spread = rng.uniform(0.0, 0.3)

    def predict_force(self, state, z_cmd, out_mean, out_spread) -> None:
        k = z_cmd.shape[0]
        d = -z_cmd
        f_ss = np.maximum(0.0, self.k * d * (1 + self.c * d) + self.a * np.sin(self.w * z_cmd
                                                                                + self.ph))
        out_mean[:k] = self.fz + self.gamma * (f_ss - self.fz)
        out_spread[:k] = self.spread


class TablePredictor:
    """f_hat given per grid index (exact values, for tie tests); x_f must be 0."""

    layout = SMA

    def __init__(self, values: list[float], rho: float = RHO) -> None:
        self.values = np.asarray(values, dtype=float)
        self.n = len(values)
        self.rho = rho

    def predict_force(self, state, z_cmd, out_mean, out_spread) -> None:
        idx = np.rint((z_cmd + self.rho) / (2 * self.rho / (self.n - 1))).astype(int)
        out_mean[:len(z_cmd)] = self.values[idx]
        out_spread[:len(z_cmd)] = 0.0


class Switchable:
    """Delegates to ``good`` or, once ``broken`` is set, to ``bad``."""

    def __init__(self, good, bad) -> None:
        self.layout, self.good, self.bad, self.broken = good.layout, good, bad, False

    def predict_force(self, state, z_cmd, out_mean, out_spread) -> None:
        (self.bad if self.broken else self.good).predict_force(state, z_cmd, out_mean, out_spread)


def brute_force_costs(opt: ResidualOptimizer, predictor, state, x_f, f_ref, r_prev, x_c_prev):
    """Eq. cost_function_optimizer over the grid, in plain Python floats."""
    cfg = opt.cfg
    grid = opt.grid_m.tolist()
    z = np.array([x_f + r for r in grid])
    mean, spread = np.empty(len(grid)), np.empty(len(grid))
    predictor.predict_force(state, z, mean, spread)
    costs = []
    for r, f_hat in zip(grid, mean.tolist(), strict=True):
        if cfg.beta_mode == "residual":
            beta_term = cfg.beta * abs(r - r_prev)
        else:
            beta_term = cfg.beta * abs((x_f + r) - x_c_prev)
        costs.append(abs(f_ref - f_hat) + cfg.alpha * r * r + beta_term)
    return costs


def first_near_min(costs: list[float], tol: float = 1e-12) -> int:
    """Index np.argmin would pick, robust to last-bit differences of the summation order."""
    lo = min(costs)
    return next(i for i, c in enumerate(costs) if c <= lo + tol)


def grid_index(opt: ResidualOptimizer, r: float) -> int:
    return round((r + opt.cfg.rho_m) / (2 * opt.cfg.rho_m / (opt.cfg.grid_points - 1)))


def realistic_case(rng: np.random.Generator, pred: PerturbedSpring):
    """Random (state, x_f, f_ref, r_prev, x_c_prev) around an in-contact operating point."""
    pred.randomize(rng, weak=rng.random() < 0.1)
    f_ref = rng.uniform(2.0, 25.0)
    pred.fz = max(0.0, f_ref + rng.normal(0.0, 3.0))
    state = np.array([0.0, 0.0, 0.0, pred.fz])
    x_f = -f_ref / pred.k - rng.uniform(-2 * RHO, 2 * RHO)     # root of f_ss within +-2 rho
    r_prev = float(np.linspace(-RHO, RHO, 61)[rng.integers(0, 61)])
    x_c_prev = x_f + r_prev + rng.normal(0.0, 2e-5)           # x_f drifts between steps
    return state, x_f, f_ref, r_prev, x_c_prev


# ----------------------------------------------------------------- dense / reference
@pytest.mark.parametrize("mode", MODES)
def test_dense_equals_brute_force(mode):
    rng = np.random.default_rng(1)
    pred = PerturbedSpring()
    for trial in range(300):
        alpha, beta = (25.0, 200.0) if trial % 3 == 0 else (rng.uniform(0, 1e5),
                                                              rng.uniform(0, 3000))
        opt = ResidualOptimizer(OptimizerConfig(alpha=alpha, beta=beta, beta_mode=mode, search="dense"), pred)
        state, x_f, f_ref, r_prev, x_c_prev = realistic_case(rng, pred)
        opt.set_previous(r_prev, x_c_prev)
        r = opt.step(state, x_f, f_ref)
        costs = brute_force_costs(opt, pred, state, x_f, f_ref, r_prev, x_c_prev)
        b = first_near_min(costs)
        assert opt.last_ok
        assert r == opt.grid_m[b]
        assert opt.last_cost == pytest.approx(costs[b], abs=1e-9)
        assert opt.n_evals == 61 and opt.n_predictor_calls == 1
        assert opt.r_prev_m == r and opt.x_c_prev_m == x_f + r


def test_dense_ties_break_to_the_most_negative_residual():
    n = 61
    values = [10.0] * n                      # two isolated exact minima: 17 and 44
    values[17] = values[44] = 3.0
    opt = ResidualOptimizer(OptimizerConfig(alpha=0.0, beta=0.0, search="dense"), TablePredictor(values))
    assert grid_index(opt, opt.step(np.zeros(3), 0.0, 3.0)) == 17
    opt = ResidualOptimizer(OptimizerConfig(alpha=0.0, beta=0.0, search="dense"), TablePredictor([5.0] * n))
    assert opt.step(np.zeros(3), 0.0, 3.0) == -RHO            # everything ties -> -rho


@pytest.mark.parametrize("search", ("dense", "coarse_to_fine"))
def test_ties_and_kinks_both_modes(search):
    """Multi-modal model terms the seven-point first pass resolves. (The default
    three-point pass trades this for ~4 fewer evaluations per closed-loop step; see
    test_sparse_first_pass_* below for what it still finds.)"""
    n = 61
    cfg7 = functools.partial(OptimizerConfig, coarse_points=7)
    # Two exact zeros of the model term (indices 10 and 50): the lower index wins.
    values = [5.0 + 0.1 * min(abs(i - 10), abs(i - 50)) for i in range(n)]
    opt = ResidualOptimizer(cfg7(alpha=0.0, beta=0.0, search=search),
                            TablePredictor(values))
    assert grid_index(opt, opt.step(np.zeros(3), 0.0, 5.0)) == 10
    # A V-shaped model term between coarse points: the kink (index 17) is found.
    values = [5.0 + 0.1 * min(abs(i - 17), abs(i - 44) + 1) for i in range(n)]
    opt = ResidualOptimizer(cfg7(search=search), TablePredictor(values))
    assert grid_index(opt, opt.step(np.zeros(3), 0.0, 5.0)) == 17
    # Flat model, beta only: the kink at r_prev wins; alpha only: r = 0.
    opt = ResidualOptimizer(cfg7(alpha=0.0, beta=200.0, search=search),
                            TablePredictor([5.0] * n))
    opt.set_previous(0.0012)
    assert opt.step(np.zeros(3), 0.0, 3.0) == opt.grid_m[grid_index(opt, 0.0012)]
    opt = ResidualOptimizer(cfg7(alpha=25.0, beta=0.0, search=search),
                            TablePredictor([5.0] * n))
    opt.set_previous(0.002)
    assert opt.step(np.zeros(3), 0.0, 3.0) == 0.0


@pytest.mark.parametrize("search", ("dense", "coarse_to_fine"))
@pytest.mark.parametrize("mode", MODES)
def test_unreachable_reference_goes_to_the_edges(mode, search):
    pred = SpringForcePredictor(DMA, K_NPM, z_surface_m=0.0)
    opt = ResidualOptimizer(OptimizerConfig(beta_mode=mode, search=search), pred)
    state = np.array([0.0, 0.0, 0.0, 10.0])
    x_f = pred.z_cmd_for_force_m(10.0)
    assert opt.step(state, x_f, 40.0) == -RHO        # press harder: lowest setpoint
    assert opt.last_f_hat_n == pytest.approx(10.0 + K_NPM * RHO)
    opt.reset()
    assert opt.step(state, x_f, 0.5) == RHO          # press less: highest setpoint
    assert opt.last_z_cmd_m == x_f + RHO


@pytest.mark.parametrize("search", ("dense", "coarse_to_fine"))
@pytest.mark.parametrize("mode", MODES)
def test_residual_never_leaves_the_ball(mode, search):
    rng = np.random.default_rng(2)
    pred = PerturbedSpring()
    opt = ResidualOptimizer(OptimizerConfig(beta_mode=mode, search=search), pred)
    grid = set(opt.grid_m.tolist())
    for _ in range(1000):
        state, x_f, f_ref, _, _ = realistic_case(rng, pred)
        x_f += rng.choice([0.0, rng.normal(0.0, 0.05)])       # also far from the surface
        f_ref = rng.choice([f_ref, rng.uniform(-100.0, 500.0)])
        r = opt.step(state, x_f, f_ref)
        assert -RHO <= r <= RHO and r in grid and opt.last_ok


# ----------------------------------------------------------------------- fallback
@pytest.mark.parametrize("search", ("dense", "coarse_to_fine"))
@pytest.mark.parametrize("mode", MODES)
def test_non_finite_predictions_fall_back(mode, search):
    cfg = OptimizerConfig(beta_mode=mode, search=search)
    good = SpringForcePredictor(DMA, K_NPM)
    state = np.array([0.0, 0.0, 0.0, 10.0])
    x_f = good.z_cmd_for_force_m(10.0)
    for bad in (GarbagePredictor(DMA), GarbagePredictor(DMA, math.inf, 0.0),
                GarbagePredictor(DMA, -math.inf, 0.0), GarbagePredictor(DMA, 10.0, math.nan)):
        pred = Switchable(good, bad)
        opt = ResidualOptimizer(cfg, pred)
        r_good = opt.step(state, x_f, 12.0)
        assert opt.last_ok and r_good != 0.0
        x_c_prev = opt.x_c_prev_m
        pred.broken = True
        assert opt.step(state, x_f, 12.0) == 0.0
        assert not opt.last_ok and math.isnan(opt.last_cost) and math.isnan(opt.last_f_hat_n)
        assert opt.last_z_cmd_m == x_f
        assert opt.r_prev_m == r_good and opt.x_c_prev_m == x_c_prev    # not updated
        pred.broken = False
        assert opt.step(state, x_f, 12.0) == r_good and opt.last_ok
    opt = ResidualOptimizer(cfg, good)
    for x, f in ((math.nan, 12.0), (x_f, math.nan), (math.inf, 12.0)):
        assert opt.step(state, x, f) == 0.0 and not opt.last_ok and opt.n_evals == 0
    assert opt.step(state, x_f, 12.0) != 0.0 and opt.last_ok                # recovers


def test_one_nan_candidate_makes_dense_fall_back():
    class OneNaN(SpringForcePredictor):
        def predict_force(self, state, z_cmd, out_mean, out_spread):
            super().predict_force(state, z_cmd, out_mean, out_spread)
            out_mean[len(z_cmd) - 1] = math.nan

    opt = ResidualOptimizer(OptimizerConfig(), OneNaN(DMA, K_NPM))
    assert opt.step(np.array([0, 0, 0, 10.0]), -10.0 / K_NPM, 12.0) == 0.0
    assert not opt.last_ok and opt.r_prev_m == 0.0


# ---------------------------------------------------------------- coarse to fine
@pytest.mark.parametrize("mode", MODES)
def test_coarse_to_fine_agrees_with_dense(mode):
    rng = np.random.default_rng(3)
    pred = PerturbedSpring()
    dense = ResidualOptimizer(OptimizerConfig(beta_mode=mode, search="dense"), pred)
    ctf = ResidualOptimizer(OptimizerConfig(beta_mode=mode, search="coarse_to_fine"), pred)
    n_cases, within, exact, evals, calls, regret = 2500, 0, 0, 0, 0, 0.0
    for _ in range(n_cases):
        state, x_f, f_ref, r_prev, x_c_prev = realistic_case(rng, pred)
        for opt in (dense, ctf):
            opt.set_previous(r_prev, x_c_prev)
        i_d = grid_index(dense, dense.step(state, x_f, f_ref))
        i_c = grid_index(ctf, ctf.step(state, x_f, f_ref))
        assert ctf.last_ok and ctf.last_cost >= dense.last_cost - 1e-12
        within += abs(i_c - i_d) <= 1
        exact += i_c == i_d
        evals += ctf.n_evals
        calls += ctf.n_predictor_calls
        regret = max(regret, ctf.last_cost - dense.last_cost)
    print(f"\n[{mode}] coarse_to_fine vs dense over {n_cases} cases: within one cell "
          f"{within / n_cases:.4f}, exact {exact / n_cases:.4f}, mean n_evals "
          f"{evals / n_cases:.2f} (dense 61), mean predictor calls {calls / n_cases:.2f}, "
          f"max cost regret {regret:.4f} N")
    assert within / n_cases >= 0.99
    assert evals / n_cases < 16


@pytest.mark.parametrize("mode", MODES)
def test_coarse_to_fine_in_closed_loop(mode):
    """Dense drives a toy loop (plant = perturbed spring, DFC integrator); at every step
    coarse_to_fine starts from the same previous decision and must match it."""
    rng = np.random.default_rng(4)
    plant, model = PerturbedSpring(), PerturbedSpring()
    plant.randomize(rng)
    plant.gamma = 0.8
    model.__dict__.update(plant.__dict__)                # a decent, not perfect, model
    model.k, model.gamma, model.ph = 1.1 * plant.k, 0.9, plant.ph + 1.0
    dense = ResidualOptimizer(OptimizerConfig(beta_mode=mode, search="dense"), model)
    ctf = ResidualOptimizer(OptimizerConfig(beta_mode=mode, search="coarse_to_fine"), model)
    x_f, f_z, z_buf, m_buf, s_buf = -8.0 / plant.k, 8.0, np.empty(1), np.empty(1), np.empty(1)
    n, within, evals, calls, interior = 2000, 0, 0, 0, 0
    for k in range(n):
        f_ref = 12.0 + 4.0 * math.sin(2 * math.pi * 0.5 * k * 1e-3) + (3.0 if k > 1000 else 0.0)
        model.fz = f_z
        state = np.array([0.0, 0.0, 0.0, f_z])
        ctf.set_previous(dense.r_prev_m, None if k == 0 else dense.x_c_prev_m)
        r = dense.step(state, x_f, f_ref)
        r_c = ctf.step(state, x_f, f_ref)
        within += abs(grid_index(ctf, r_c) - grid_index(dense, r)) <= 1
        interior += abs(r) < RHO
        evals += ctf.n_evals
        calls += ctf.n_predictor_calls
        z_buf[0] = x_f + r                                # plant: one step of the true model
        plant.fz = f_z
        plant.predict_force(state, z_buf, m_buf, s_buf)
        f_z = float(m_buf[0]) + rng.normal(0.0, 0.05)
        x_f -= 2e-3 * (f_ref - f_z) * 1e-3               # DFC integral action (K_I dt)
    print(f"\n[{mode}] closed loop: within one cell {within / n:.4f}, mean n_evals "
          f"{evals / n:.2f}, mean predictor calls {calls / n:.2f}, r* inside the ball "
          f"{interior / n:.2f}")
    assert within / n >= 0.99
    assert evals / n < 14 and calls / n < 1.5 and interior / n > 0.5


def test_setpoint_mode_differs_from_residual_when_x_f_moves():
    """A model that predicts f_ref everywhere leaves only Omega_k: 'residual' keeps r,
    'setpoint' keeps the total setpoint x_f + r and so compensates the motion of x_f."""
    flat = GarbagePredictor(SMA, mean_value=12.0, spread_value=0.0)
    out = {}
    for mode in MODES:
        for search in ("dense", "coarse_to_fine"):
            opt = ResidualOptimizer(OptimizerConfig(beta_mode=mode, search=search), flat)
            opt.set_previous(0.001, x_c_prev_m=-0.010 + 0.001)
            out[mode, search] = opt.step(np.zeros(3), -0.010 + 0.0015, 12.0)   # x_f moved up
            assert opt.last_ok
    for search in ("dense", "coarse_to_fine"):
        assert out["residual", search] == pytest.approx(0.001, abs=1e-15)
        assert out["setpoint", search] == pytest.approx(-0.0005, abs=1e-15)


# ------------------------------------------------------------ performance, hygiene
@pytest.mark.parametrize("search", ("dense", "coarse_to_fine"))
@pytest.mark.parametrize("mode", MODES)
def test_step_is_allocation_free(mode, search):
    pred = SpringForcePredictor(DMA, K_NPM)
    opt = ResidualOptimizer(OptimizerConfig(beta_mode=mode, search=search), pred)
    state = np.array([0.0, 0.0, 0.0, 10.0])
    f_ref = [12.0 + 4.0 * math.sin(k / 50.0) for k in range(1600)]
    x_f = -10.0 / K_NPM
    for k in range(100):
        opt.step(state, x_f, f_ref[k])
    tracemalloc.start()
    try:
        for k in range(100, 600):
            opt.step(state, x_f, f_ref[k])
        first, _ = tracemalloc.get_traced_memory()
        tracemalloc.reset_peak()
        for k in range(600, 1600):
            opt.step(state, x_f, f_ref[k])
        second, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # One leaked object per step would be >= 24 kB over these 1000 steps (a float is
    # 24 B). What may survive legitimately is one-off: the measurement's own ints and
    # an occasional interpreter/numpy cache entry (CI once saw 248 B), so the bound
    # sits at 4 kB -- far above those, far below any per-step leak.
    assert second - first < 4096, f"memory grew by {second - first} B over 1000 steps"
    # Only transient scalars/views/short index lists: a single temporary array over the
    # 61-point grid alone would take ~600 B.
    # The one-off survivors above are not transients: measure from the higher level.
    transient = peak - max(first, second)
    limit = 600 if search == "dense" else 2048
    assert transient < limit, f"transient peak {transient} B within a step"


def test_time_step_reports_percentiles():
    opt = ResidualOptimizer(OptimizerConfig(search="coarse_to_fine"),
                            SpringForcePredictor(DMA, K_NPM))
    res = time_step(opt, n=200, x_f_m=-10.0 / K_NPM)
    assert 0 < res["p50_us"] <= res["p99_us"]
    assert 1 <= res["mean_n_evals"] < 61 and res["mean_n_predictor_calls"] >= 1


def test_invalid_configuration_is_rejected():
    pred = SpringForcePredictor(SMA, K_NPM)
    with pytest.raises(ConfigError, match="odd"):
        ResidualOptimizer(OptimizerConfig(grid_points=60), pred)
    with pytest.raises(ConfigError, match="search"):
        ResidualOptimizer(OptimizerConfig(search="golden"), pred)
    with pytest.raises(ConfigError, match="beta_mode"):
        ResidualOptimizer(OptimizerConfig(beta_mode="total"), pred)
    with pytest.raises(TypeError):
        ResidualOptimizer(OptimizerConfig(), object())


@pytest.mark.parametrize("n_points", (3, 5, 7, 21, 201))
def test_other_grid_sizes(n_points):
    rng = np.random.default_rng(n_points)
    pred = PerturbedSpring()
    for mode in MODES:
        dense = ResidualOptimizer(OptimizerConfig(grid_points=n_points, beta_mode=mode,
                                                  search="dense"), pred)
        ctf = ResidualOptimizer(OptimizerConfig(grid_points=n_points, beta_mode=mode,
                                                search="coarse_to_fine"), pred)
        assert dense.grid_m[0] == -RHO and dense.grid_m[-1] == RHO
        assert dense.grid_m[(n_points - 1) // 2] == 0.0
        within = 0
        for _ in range(200):
            state, x_f, f_ref, r_prev, x_c_prev = realistic_case(rng, pred)
            for opt in (dense, ctf):
                opt.set_previous(r_prev, x_c_prev)
            i_d = grid_index(dense, dense.step(state, x_f, f_ref))
            within += abs(grid_index(ctf, ctf.step(state, x_f, f_ref)) - i_d) <= 1
            assert ctf.n_evals <= n_points
        assert within >= 196


# ------------------------------------------------------------- analytic predictors
def test_spring_predictor_physics():
    pred = SpringForcePredictor(DMA, K_NPM, z_surface_m=0.1)
    z = np.array([0.1 - 0.01, 0.1 - 0.009, 0.1, 0.105])
    mean, spread = np.full(6, -1.0), np.full(6, -1.0)
    pred.predict_force(np.array([0, 0, 0, 5.0]), z, mean, spread)
    assert mean[:4] == pytest.approx([17.0, 15.3, 0.0, 0.0])      # 1.7 N/mm, clipped at 0
    assert mean[4] == -1.0 and spread[4] == -1.0                  # only the first K written
    assert (spread[:4] == 0.0).all()
    assert pred.steady_force_n(pred.z_cmd_for_force_m(12.0)) == pytest.approx(12.0)
    first_order = SpringForcePredictor(DMA, K_NPM, z_surface_m=0.1, response=0.5, spread_n=0.2)
    first_order.predict_force(np.array([0, 0, 0, 5.0]), z, mean, spread)
    assert mean[:4] == pytest.approx([11.0, 10.15, 2.5, 2.5])     # f_z + 0.5 (f_ss - f_z)
    assert spread[:4] == pytest.approx([0.2] * 4)
    with pytest.raises(ConfigError):
        SpringForcePredictor(DMA, -1.0)
    with pytest.raises(ConfigError):
        SpringForcePredictor(DMA, K_NPM, response=0.0)


def test_garbage_predictor_fills_nan():
    mean, spread = np.zeros(3), np.zeros(3)
    GarbagePredictor("sma").predict_force(np.zeros(3), np.zeros(2), mean, spread)
    assert np.isnan(mean[:2]).all() and np.isnan(spread[:2]).all() and mean[2] == 0.0


def test_sparse_first_pass_finds_kinks_next_to_the_previous_optimum_and_roots():
    """Default (3 coarse points): a single root anywhere, and a V-shaped model term
    whose kink lies near the previous optimum, are found exactly as by 'dense'."""
    n = 61
    for root in (3, 17, 30, 44, 58):
        values = [5.0 - 0.1 * (i - root) for i in range(n)]       # h = 0 at index root
        for search in ("dense", "coarse_to_fine"):
            opt = ResidualOptimizer(OptimizerConfig(alpha=0.0, beta=0.0, search=search),
                                    TablePredictor(values))
            assert grid_index(opt, opt.step(np.zeros(3), 0.0, 5.0)) == root
    values = [5.0 + 0.1 * abs(i - 40) for i in range(n)]
    opt = ResidualOptimizer(OptimizerConfig(search="coarse_to_fine"), TablePredictor(values))
    opt.set_previous(opt.grid_m[39])
    assert grid_index(opt, opt.step(np.zeros(3), 0.0, 5.0)) == 40
