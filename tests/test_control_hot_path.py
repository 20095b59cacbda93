"""The fast paths of the hot loop and of Experiment I equal their reference implementations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vaicam.config import default_config
from vaicam.control.impedance import CartesianImpedance
from vaicam.control.safety import SafetyLayer
from vaicam.experiments.experiment_ma import prediction_rmse, trajectory_rmses
from vaicam.ma.ensemble import BatchedEnsemble, EnsembleModel
from vaicam.ma.layouts import DMA, SMA
from vaicam.plant import panda_model as pm


def _rot(rng):
    return np.linalg.qr(rng.standard_normal((3, 3)))[0]


@pytest.mark.parametrize("mode", ["paper", "critical"])
def test_impedance_fast_path_is_bit_identical(mode):
    from vaicam.config import override

    cfg = override(default_config(), "impedance", damping_mode=mode)
    imp = CartesianImpedance(cfg.impedance, pm.JOINT_DAMPING)
    rng = np.random.default_rng(0)
    for _ in range(200):
        imp.reset(rng.standard_normal(7))
        a = rng.standard_normal((7, 7))
        mass = a @ a.T + 7 * np.eye(7)
        jac = rng.standard_normal((6, 7))
        args = (rng.standard_normal(3), _rot(rng), rng.standard_normal(6), rng.standard_normal(3),
                _rot(rng), rng.standard_normal(6), rng.standard_normal(7), rng.standard_normal(7),
                jac, mass, rng.standard_normal(7))
        x = np.linalg.solve(mass, jac.T).T.copy()
        fast, ref, none = np.zeros(7), np.zeros(7), np.zeros(7)
        imp.torque(*args, fast, x)
        imp._torque_generic(*args, ref, x)
        assert np.array_equal(fast, ref)
        imp.torque(*args, none)                      # M^-1 J^T solved inside
        imp._torque_generic(*args, ref, None)
        assert np.array_equal(none, ref)
        f32 = np.zeros(7)                            # float32 inputs take the generic path
        imp.torque(*(np.asarray(v, dtype=np.float32) for v in args), f32, x)
        assert np.isfinite(f32).all()


def test_safety_filter_fast_path_equals_reference():
    cfg = default_config().safety
    fast, ref = SafetyLayer(cfg), SafetyLayer(cfg)
    rng = np.random.default_rng(1)
    tau0 = rng.uniform(-5, 5, 7)
    fast.reset(tau0)
    ref.reset(tau0)
    for i in range(3000):
        scale = (0.3, 1.5, 100.0)[i % 3]
        tau = fast.last_tau + rng.normal(0.0, scale, 7)
        if i % 97 == 0:
            tau[i % 7] = np.nan
        a, b = tau.copy(), tau.copy()
        fast.filter(a, a)
        ref._filter_limited(b, b)
        assert np.array_equal(a, b)
        assert fast.last_step_limited == ref.last_step_limited
        assert np.array_equal(fast.last_tau, ref.last_tau)
    assert fast.counters == ref.counters
    assert fast.counters.rate_limit_hits > 0 and fast.counters.torque_limit_hits > 0


def _model(layout, seed):
    g = torch.Generator().manual_seed(seed)
    module = BatchedEnsemble(layout.n_state + 1, layout.n_state, (16, 16), 3, generator=g)
    rng = np.random.default_rng(seed)
    module.set_normalization(rng.normal(size=(100, layout.n_state + 1)),
                             rng.normal(size=(100, layout.n_state)))
    return EnsembleModel(module, layout)


@pytest.mark.parametrize("threads", [1, 2])
def test_trajectory_rmses_equal_per_episode_reference(threads):
    rng = np.random.default_rng(2)
    episodes = []
    for n in (50, 333, 1200):
        ep = {c: rng.normal(size=n) for c in ("z_m", "zdot_mps", "v_tan_mps", "f_z_n", "z_cmd_m")}
        ep["phase"] = np.where(np.arange(n) < n // 5, 1, 2).astype(np.int8)
        ep["in_contact"] = rng.random(n) > 0.05
        episodes.append(ep)
    models = [_model(SMA, 0), _model(DMA, 1)]
    got = trajectory_rmses(models, episodes, chunk=64, threads=threads)
    for model, row in zip(models, got, strict=True):
        want = [prediction_rmse(model, ep) for ep in episodes]
        np.testing.assert_allclose(row, want, rtol=1e-12, atol=0)
