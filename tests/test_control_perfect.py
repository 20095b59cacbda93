"""The one-step perfect-model reference controller ``perfect`` (vaicam.control.perfect)."""

import json

import numpy as np
import pytest

from vaicam.config import from_dict
from vaicam.control.builders import make_residual_controller
from vaicam.control.optimizer import ResidualOptimizer
from vaicam.control.perfect import PerfectModelPredictor
from vaicam.errors import VaicamError
from vaicam.rollout.episode import run_episode


class _Recording(ResidualOptimizer):
    """Records, at each optimizer step k, the chosen candidate's prediction, the reading and
    the loop's noise sample of step k."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.ctx = None
        self.log = {}

    def step(self, state, x_f, f_ref):
        r = super().step(state, x_f, f_ref)
        k = self.ctx.k
        self.log[k] = (self.last_f_hat_n, self.ctx.plant.state.f_z_n, self.n_evals,
                       float(self.ctx.noise[k]))
        return r


def _short_line(**episode):
    # handover_s = 0: the applied residual is the chosen candidate's from the contact on
    # (the supervisor's hand-over ramp applies w r*, which the predictions are not for;
    # the ramp has its own tests)
    return from_dict({"episode": {"controller": "perfect", "speed_mps": 0.3, "length_m": 0.3,
                                  **episode}, "dfc": {"settle_s": 0.2},
                      "safety": {"supervisor": {"handover_s": 0.0}}})


# exact: the look-ahead is the loop's own computation; only ``(f + n) - n != f`` rounds
@pytest.mark.parametrize("exact, tol, surface", [(False, 1e-9, "default"),
                                                 (True, 1e-12, "default"),
                                                 (True, 1e-12, "pad")])
def test_prediction_of_the_chosen_candidate_is_the_next_noise_free_reading(exact, tol,
                                                                          surface):
    """The prediction at step k is the reading at k+1 without its noise sample (the
    future: never seen). ``pad`` rewrites the model's contact solref every step: the
    look-ahead must use the same one and must not touch the real plant's."""
    cfg = from_dict({"plant": {"surface": surface}}, _short_line())
    pred = PerfectModelPredictor(exact=exact)
    opt = _Recording(cfg.optimizer, pred)

    def hook(ctx):
        opt.ctx = ctx

    res = run_episode(cfg, optimizer=opt, layout=pred.layout, loop_hooks=[hook])
    m = res.metrics
    assert m["status"] == "completed"
    assert sum(m["invariant_violations"].values()) == 0
    fb, ph = res.columns["fallback"], res.columns["phase"]
    pairs = [(f_hat, opt.log[k + 1][1], opt.log[k + 1][3]) for k, (f_hat, *_) in opt.log.items()
             if k + 1 in opt.log and not fb[k] and ph[k] != 3]
    assert len(pairs) >= 300
    assert max(abs(f_hat - (f - noise)) for f_hat, f, noise in pairs) <= tol
    # ... and it does not know the noise: against the noisy reading it errs by the noise
    err_noisy = np.array([f_hat - f for f_hat, f, _ in pairs])
    assert 0.8 * cfg.plant.ft_noise_std_n < err_noisy.std() < 1.2 * cfg.plant.ft_noise_std_n
    # the coarse-to-fine search: a handful of simulated candidates per step
    assert np.mean([v[2] for v in opt.log.values()]) < 15
    assert pred.n_candidates == sum(v[2] for v in opt.log.values())


def test_perfect_needs_no_model_and_runs_through_run_episode_alone():
    cfg = _short_line(length_m=0.1)
    opt, layout = make_residual_controller(cfg, None)
    assert isinstance(opt.predictor, PerfectModelPredictor) and layout.name == "dma"
    m = run_episode(cfg).metrics          # the optimizer is built inside the episode too
    assert m["controller"] == "perfect" and m["status"] == "completed"
    assert m["fallback_steps"] == 0 and m["max_spread_n"] == 0.0


def test_unbound_predictor_refuses_to_guess():
    pred = PerfectModelPredictor()
    with pytest.raises(VaicamError, match="run_episode"):
        pred.predict_force(np.zeros(4), np.zeros(3), np.zeros(3), np.zeros(3))


def test_prediction_with_the_sensor_filter_uses_its_state_not_the_next_noise():
    """With the F/T low-pass on, the prediction is the filter's update with the noise-free
    next measurement: what the filter state (the past) and the plant give."""
    cfg = from_dict({"plant": {"ft_filter_cutoff_hz": 200.0}}, _short_line(length_m=0.15))
    pred = PerfectModelPredictor(exact=True)
    opt = _Recording(cfg.optimizer, pred)

    def hook(ctx):
        opt.ctx = ctx

    res = run_episode(cfg, optimizer=opt, layout=pred.layout, loop_hooks=[hook])
    assert res.metrics["status"] == "completed"
    dt = cfg.plant.timestep_s
    alpha = dt / (1.0 / (2 * np.pi * 200.0) + dt)
    fb, ph = res.columns["fallback"], res.columns["phase"]
    # reading(k+1) = prediction(k) + alpha * noise(k+1): the filter's share of the noise
    err = [abs(f_hat + alpha * opt.log[k + 1][3] - opt.log[k + 1][1])
           for k, (f_hat, *_) in opt.log.items()
           if k + 1 in opt.log and not fb[k] and ph[k] != 3]
    assert len(err) >= 100 and max(err) < 1e-9


def test_cli_simulate_perfect(tmp_path):
    from helpers import simulate_short_dfc

    out = simulate_short_dfc(tmp_path, ["--speed", "0.2", "--length", "0.1", "--no-progress"],
                             settle_s=0.2, controller="perfect")
    m = json.loads((out / "metrics.json").read_text())
    assert m["controller"] == "perfect" and m["status"] == "completed"
