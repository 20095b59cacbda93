"""BatchedEnsemble and FastEnsemblePredictor: equalities, definitions, hot-path properties."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import torch

from vaicam.ma.ensemble import BatchedEnsemble, EnsembleModel, normalization_stats
from vaicam.ma.layouts import DMA, SMA, StateLayout
from vaicam.ma.predictor import time_predict


def plausible_data(layout: StateLayout, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Inputs/targets with the scales of contact data (z ~ 0.1 m, f ~ 12 N, v in [0, 0.6])."""
    rng = np.random.default_rng(seed)
    cols = {"z_m": 0.095 + 0.002 * rng.standard_normal(n),
            "zdot_mps": 0.01 * rng.standard_normal(n),
            "v_tan_mps": 0.6 * rng.random(n),
            "f_z_n": 12.0 + 4.0 * rng.standard_normal(n)}
    X = np.column_stack([cols[c] for c in layout.state_columns]
                        + [0.093 + 0.003 * rng.standard_normal(n)])
    deltas = {"z_m": 1e-5, "zdot_mps": 1e-3, "v_tan_mps": 1e-3, "f_z_n": 0.5}
    Y = np.column_stack([deltas[c] * rng.standard_normal(n) for c in layout.state_columns])
    return X.astype(np.float32), Y.astype(np.float32)


def make_model(layout: StateLayout, hidden=(200, 200, 200), members=3,
               seed: int = 0) -> EnsembleModel:
    module = BatchedEnsemble(layout.n_state + 1, layout.n_state, hidden, members,
                             generator=torch.Generator().manual_seed(seed))
    module.set_normalization(*plausible_data(layout, 2000, seed))
    return EnsembleModel(module, layout)


def test_batched_forward_equals_members_one_by_one():
    model = make_model(DMA, hidden=(32, 24, 16), members=4)
    x = torch.from_numpy(plausible_data(DMA, 37, seed=1)[0])
    with torch.no_grad():
        out = model.module(x)
        assert out.shape == (4, 37, 4)
        for i in range(4):
            mlp = model.module.member_as_mlp(i)
            assert isinstance(mlp, torch.nn.Sequential)
            torch.testing.assert_close(mlp(x), out[i], rtol=1e-5, atol=1e-9)
        # One batch per member (the training path) equals the shared-batch path.
        torch.testing.assert_close(model.module(x.expand(4, -1, -1)), out, rtol=1e-6, atol=1e-9)


def test_members_are_initialised_independently_and_reproducibly():
    a = BatchedEnsemble(5, 4, (50, 50), 3, generator=torch.Generator().manual_seed(7))
    b = BatchedEnsemble(5, 4, (50, 50), 3, generator=torch.Generator().manual_seed(7))
    for wa, wb in zip(a.weights, b.weights, strict=True):
        assert torch.equal(wa, wb)
        assert not torch.equal(wa[0], wa[1]) and not torch.equal(wa[1], wa[2])
        bound = 1.0 / np.sqrt(wa.shape[1])   # nn.Linear default: U(-1/sqrt(fan_in), ..)
        assert float(wa.detach().abs().max()) <= bound


def test_mean_and_spread_definitions():
    model = make_model(SMA, hidden=(20, 20), members=5)
    X = plausible_data(SMA, 64, seed=2)[0]
    x = torch.from_numpy(X)
    with torch.no_grad():
        per = model.module(x).double().numpy()
        mean, spread = (t.double().numpy() for t in model.module.mean_and_spread(x))
        np.testing.assert_allclose(model.module.mean(x).double().numpy(), mean)
        np.testing.assert_allclose(model.module.spread(x).double().numpy(), spread)
    np.testing.assert_allclose(mean, per.mean(axis=0), rtol=1e-5, atol=1e-12)
    pop_std = np.sqrt(((per - per.mean(axis=0)) ** 2).mean(axis=0))   # 1/N, not 1/(N-1)
    np.testing.assert_allclose(spread, pop_std, rtol=1e-4, atol=1e-12)
    d_mean, d_std = model.predict_delta(X)
    np.testing.assert_allclose(d_mean, per.mean(axis=0), rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(d_std, per.std(axis=0), rtol=1e-6, atol=1e-12)


def test_normalisation_uses_training_statistics_with_a_floor():
    X = np.column_stack([np.linspace(0.09, 0.1, 100), np.zeros(100), np.full(100, 0.093)])
    mean, std = normalization_stats(X)
    np.testing.assert_allclose(mean, X.mean(axis=0))
    assert std[0] == pytest.approx(X[:, 0].std())
    assert std[1] == 1.0 and std[2] == 1.0     # constant columns pass through un-scaled
    module = BatchedEnsemble(3, 2, (8,), 1)
    module.set_normalization(X, X[:, :2])
    assert torch.isfinite(module.normalize_x(torch.from_numpy(X).float())).all()


@pytest.mark.parametrize("layout", [SMA, DMA], ids=["sma", "dma"])
def test_fast_predictor_equals_torch_model(layout):
    model = make_model(layout, seed=3)
    pred = model.predictor(max_candidates=128)
    assert pred.layout is layout
    rng = np.random.default_rng(4)
    states = plausible_data(layout, 20, seed=5)[0][:, :layout.n_state].astype(np.float64)
    fi = layout.force_index
    for i, K in enumerate((1, 5, 7, 15, 61, 128, 61, 5)):
        s = states[i]
        z = s[0] - 0.002 + 0.006 * rng.random(K)        # unsorted candidates
        out_mean, out_spread = np.full(K + 3, -7.0), np.full(K + 3, -7.0)
        pred.predict_force(s, z, out_mean, out_spread)
        X = np.column_stack([np.tile(s, (K, 1)), z])
        d_mean, d_std = model.predict_delta(X)
        scale = max(1.0, float(np.abs(d_mean[:, fi]).max()))
        np.testing.assert_allclose(out_mean[:K], s[fi] + d_mean[:, fi], rtol=0, atol=1e-5 * scale)
        np.testing.assert_allclose(out_spread[:K], d_std[:, fi], rtol=0, atol=1e-5 * scale)
        assert np.all(out_mean[K:] == -7.0) and np.all(out_spread[K:] == -7.0)


def test_fast_predictor_nan_propagation():
    model = make_model(DMA, hidden=(40, 40), seed=6)
    p32 = model.predictor()
    s = np.array([0.095, 0.0, 0.2, 12.0])
    z = np.linspace(0.092, 0.098, 9)
    m32, s32 = np.empty(9), np.empty(9)
    z[3] = np.nan                      # a NaN candidate must not turn into a finite guess
    p32.predict_force(s, z, m32, s32)
    assert np.isnan(m32[3]) and np.isfinite(np.delete(m32, 3)).all()


def test_fast_predictor_rejects_too_many_candidates():
    pred = make_model(SMA, hidden=(8,), seed=0).predictor(max_candidates=4)
    with pytest.raises(ValueError, match="max_candidates"):
        pred.predict_force(np.zeros(3), np.zeros(5), np.empty(5), np.empty(5))


def test_fast_predictor_is_allocation_free():
    pred = make_model(DMA, seed=7).predictor()
    s = np.array([0.095, 0.001, 0.3, 11.0])
    z = np.linspace(0.090, 0.096, 61)
    out_mean, out_spread = np.empty(61), np.empty(61)
    pred.predict_force(s, z, out_mean, out_spread)    # first call with K=61 builds its buffers
    tracemalloc.start()
    try:
        pred.predict_force(s, z, out_mean, out_spread)
        base = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        for _ in range(200):
            pred.predict_force(s, z, out_mean, out_spread)
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # A leak of one float per call would be 4.8 kB over 200 calls; one-off cache
    # entries of the interpreter/numpy stay far below 1 kB.
    assert current - base < 1024, f"memory grew by {current - base} B across calls"
    # No temporary the size of an activation (3 x 61 x 200 float32 = 146 kB) is made:
    # the forward law allocates nothing (compiled without the numba runtime).
    assert peak - base < 16_384


def test_time_predict_reports_the_median_call_in_microseconds(monkeypatch):
    """The arithmetic of the measurement (the speed itself is printed by ``vaicam
    bench``, not asserted): with a clock that advances 3 us per call and one 1 s stall,
    the median per-call time is 3 us, with the K candidates asked."""
    from types import SimpleNamespace

    import vaicam.ma.predictor as P

    pred = make_model(SMA, hidden=(16, 16), seed=0).predictor()
    clock = {"t": 0.0, "calls": 0}
    inner = pred.predict_force

    def timed(state, z, mean, spread):
        clock["calls"] += 1
        clock["t"] += 3e-6 + (1.0 if clock["calls"] == 60 else 0.0)
        assert z.shape == (7,)
        inner(state, z, mean, spread)

    pred.predict_force = timed
    monkeypatch.setattr(P, "time", SimpleNamespace(perf_counter=lambda: clock["t"]))
    assert time_predict(pred, 7, n=50) == pytest.approx(3.0)
    assert clock["calls"] == 50 + 50                   # the warm-up, then 10 blocks of 5
