"""Lock-step episodes: batched answers equal single ones; groups are deterministic."""

import numpy as np
import pytest
from helpers import train_tiny_dma
from test_ma_ensemble import make_model

from vaicam.config import default_config, override
from vaicam.control.optimizer import ResidualOptimizer
from vaicam.data.protocols import EpisodePlan
from vaicam.errors import VaicamError
from vaicam.experiments.experiment_control import lockstep_groups
from vaicam.ma.layouts import DMA
from vaicam.ma.predictor import MultiStatePredictor
from vaicam.rollout.episode import run_episode
from vaicam.rollout.lockstep import LockstepHub


def test_multistate_predictor_matches_single_requests():
    pred = make_model(DMA, seed=3).predictor()
    multi = MultiStatePredictor(pred, max_requests=8, max_rows=200)
    rng = np.random.default_rng(0)
    states, zs = [], []
    for _ in range(6):
        s = np.array([0.095 + 1e-3 * rng.normal(), 0.01 * rng.normal(), rng.uniform(0, 0.5),
                      rng.uniform(5, 15)])
        states.append(s)
        zs.append(s[0] - 0.002 + np.linspace(-0.003, 0.003, int(rng.integers(1, 14))))
    means = [np.full(61, np.nan) for _ in states]
    spreads = [np.full(61, np.nan) for _ in states]
    multi.predict_many(states, zs, means, spreads)
    for s, z, m, sp in zip(states, zs, means, spreads, strict=True):
        k = z.size
        m1, s1 = np.empty(k), np.empty(k)
        pred.predict_force(s, z, m1, s1)
        scale = 1.0 + np.abs(m1).max()
        np.testing.assert_allclose(m[:k], m1, atol=2e-5 * scale)
        np.testing.assert_allclose(sp[:k], s1, atol=2e-5 * scale)
        assert np.isnan(m[k:]).all()          # nothing written past each request's K


def test_multistate_predictor_rejects_oversized_calls():
    multi = MultiStatePredictor(make_model(DMA, hidden=(8,), seed=0).predictor(),
                                max_requests=2, max_rows=4)
    s = np.zeros(4)
    with pytest.raises(ValueError, match="requests"):
        multi.predict_many([s] * 3, [np.zeros(1)] * 3, [np.empty(1)] * 3, [np.empty(1)] * 3)
    with pytest.raises(ValueError, match="rows"):
        multi.predict_many([s], [np.zeros(5)], [np.empty(5)], [np.empty(5)])


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from vaicam.ma.checkpoint import load_checkpoint

    return load_checkpoint(train_tiny_dma(tmp_path_factory.mktemp("lockstep")), "dma")


def _episodes(model_pred, n):
    cfg = override(default_config(), "dfc", settle_s=0.3)
    cfgs = [override(cfg, "episode", controller="vaicam", speed_mps=0.3,
                     length_m=0.15 + 0.05 * i, seed=10 + i, force_mean_n=10.0 + i)
            for i in range(n)]                 # different lengths: groups shrink as they end

    def fn(c):
        return lambda pred: run_episode(c, optimizer=ResidualOptimizer(c.optimizer, pred),
                                        layout=pred.layout)
    return cfgs, [fn(c) for c in cfgs]


def test_lockstep_group_matches_sequential_episodes_and_is_deterministic(tiny_model):
    base = tiny_model.predictor()
    cfgs, fns = _episodes(base, 3)
    seq = [f(base) for f in fns]
    hub = LockstepHub(base, max_group=3)
    a = hub.run(fns)
    b = LockstepHub(base, max_group=3).run(fns)
    assert hub.batched_calls > 0 and hub.requests_served > hub.batched_calls
    for s, x, y in zip(seq, a, b, strict=True):
        assert x.metrics["status"] == "completed" == s.metrics["status"]
        assert sum(x.metrics["invariant_violations"].values()) == 0
        for k in x.columns:                        # same grouping -> identical bits
            assert np.array_equal(x.columns[k], y.columns[k]), k
        # batched vs single answers differ only at float32 rounding
        assert x.metrics["steps"] == s.metrics["steps"]
        assert x.metrics["rmse_n"] == pytest.approx(s.metrics["rmse_n"], rel=2e-2, abs=2e-2)


def test_lockstep_errors_propagate_and_proxies_need_the_hub(tiny_model):
    base = tiny_model.predictor()
    hub = LockstepHub(base, max_group=2)

    def boom(pred):
        raise RuntimeError("episode failed")

    _, fns = _episodes(base, 1)
    with pytest.raises(RuntimeError, match="episode failed"):
        hub.run([fns[0], boom])
    proxy = hub.proxies(1)[0]
    with pytest.raises(VaicamError, match="outside"):
        proxy.predict_force(np.zeros(4), np.zeros(1), np.empty(1), np.empty(1))
    with pytest.raises(ValueError, match="1..2"):
        hub.run([])
    assert proxy.input_mean == base.input_mean      # supervisor statistics pass through


def test_lockstep_groups_keep_order_and_never_mix_speeds():
    plans = [EpisodePlan(f"p{i}", "test", "line", i, {"speed_mps": v})
             for i, v in enumerate([0.1] * 7 + [0.2] * 3)]
    groups = lockstep_groups(plans, 3)
    assert [[p.name for p in g] for g in groups] == [
        ["p0", "p1", "p2"], ["p3", "p4", "p5"], ["p6"], ["p7", "p8", "p9"]]
    with pytest.raises(ValueError):
        lockstep_groups(plans, 0)
