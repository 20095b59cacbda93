"""The lookahead of VAICAM+ on a Markov layout (issue 23): the increment action held, the
history entries of the rolled state set exactly, the optimum of a known Markov system."""

from __future__ import annotations

import numpy as np
import pytest

from vaicam.config import OptimizerConfig, OptimizerPlusConfig
from vaicam.control.optimizer_plus import VaicamPlusOptimizer
from vaicam.ma.layouts import DMA_HIST

K = 1600.0      # N/m: the force falls by K per metre of increment into the surface
A = 0.6         # the next force change keeps A of the previous one (a Markov memory)
RHO = 0.003


class MarkovModel:
    """``delta f = -K dz + A df_prev`` with ``dz = z_cmd - reference_m``; the other state
    entries predicted as their exact one-step changes (the history) or 0. Records the
    rolled states it was called with."""

    layout = DMA_HIST

    def __init__(self):
        self.reference_m = 0.0
        self.calls: list[np.ndarray] = []
        cols = DMA_HIST.state_columns
        self.fi, self.dzp, self.dfp = (cols.index(c) for c in
                                       ("f_z_n", "dz_cmd_prev_m", "df_prev_n"))

    def _delta(self, states, dz):
        d = np.zeros_like(states)
        df = -K * dz + A * states[:, self.dfp]
        d[:, self.fi] = df
        d[:, self.dzp] = dz - states[:, self.dzp]
        d[:, self.dfp] = df - states[:, self.dfp]
        return d

    def predict_force(self, state, z_cmd, out_mean, out_spread):
        k = z_cmd.shape[0]
        d = self._delta(np.tile(state, (k, 1)), z_cmd - self.reference_m)
        out_mean[:k] = state[self.fi] + d[:, self.fi]
        out_spread[:k] = 0.0

    def predict_delta_state(self, states, z_cmd, out_delta, out_spread_f):
        k = z_cmd.shape[0]
        self.calls.append(states[:k].copy())
        out_delta[:k] = self._delta(states[:k], z_cmd - self.reference_m)
        out_spread_f[:k] = 0.0


def test_the_rolled_history_is_the_applied_increment_and_the_predicted_change():
    model = MarkovModel()
    cfg = OptimizerConfig(search="dense", alpha=0.0, beta=0.0)
    H = 4
    opt = VaicamPlusOptimizer(cfg, OptimizerPlusConfig(lookahead_steps=H, bleed_rate_hz=0.0,
                                                       spread_weight=0.0), model,
                              rollout=model)
    s = np.zeros(DMA_HIST.n_state)
    s[model.fi], s[model.dfp], s[model.dzp] = 10.0, 0.5, 1e-4
    ref, x_f, f_ref = 0.1, 0.1 - 0.001, 12.0
    model.reference_m = ref
    r = opt.step(s, x_f, f_ref)
    assert len(model.calls) == H
    first, second = model.calls[0], model.calls[1]
    assert np.all(first[:, model.dzp] == 1e-4) and np.all(first[:, model.dfp] == 0.5)
    # after the first step: the increment just applied, the force change just predicted
    dz0 = second[:, model.dzp]
    df0 = second[:, model.fi] - 10.0
    np.testing.assert_allclose(second[:, model.dfp], df0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(df0, -K * dz0 + A * 0.5, rtol=0, atol=1e-9)
    # then the candidate is held: no increment
    assert np.all(model.calls[2][:, model.dzp] == 0.0)
    assert model.reference_m == ref          # the rollout's reference is restored
    # brute force of the uniform horizon cost on the same grid
    grid = np.unique(np.concatenate([c[:, model.dzp] for c in model.calls[1:2]])) + ref - x_f
    best, best_cost = None, np.inf
    for g in grid:
        f, dfp, dz = 10.0, 0.5, x_f + g - ref
        cost = 0.0
        for j in range(H):
            df = -K * (dz if j == 0 else 0.0) + A * dfp
            f, dfp = f + df, df
            cost += abs(f_ref - f) / H
        if cost < best_cost - 1e-12:
            best, best_cost = g, cost
    assert r == pytest.approx(best, abs=1e-12)


def test_a_markov_lookahead_is_built_for_the_markov_rows():
    from vaicam.config import default_config, from_dict
    from vaicam.control.builders import make_residual_controller
    from vaicam.ma.seeded import seeded_model

    cfg = from_dict({"episode": {"controller": "vaicam_m_plus"},
                     "optimizer_plus": {"lookahead_steps": 3}}, default_config())
    opt, layout = make_residual_controller(cfg, None, model=seeded_model(DMA_HIST, seed=8))
    assert layout.name == "dma_hist" and opt._H == 3 and opt._inc
