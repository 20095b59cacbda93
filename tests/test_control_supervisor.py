"""The safety supervisor: sensor sanity, model trust with hysteresis, output invariants."""

import math

import numpy as np
import pytest

from vaicam.config import SafetyConfig, SupervisorConfig, default_config, from_dict, override
from vaicam.control.analytic_model import SpringForcePredictor
from vaicam.control.force_controller import ForceTrackingController
from vaicam.control.optimizer import ResidualOptimizer
from vaicam.control.supervisor import (
    INVARIANTS,
    InputStats,
    Supervisor,
    input_stats_of,
    output_invariant_violations,
    survived,
)
from vaicam.ma.layouts import DMA
from vaicam.references import StaticWaypoint
from vaicam.rollout.episode import run_episode

DT = 0.001
RHO = 0.003


def _sup(**kw):
    return Supervisor(SupervisorConfig(**kw), DT, RHO)


def _feed(sup, forces, z=0.115):
    return [sup.check_measurement(z, 0.0, 0.0, f) for f in forces]


# ---------------------------------------------------------------- sensor sanity

def test_nonfinite_readings_are_rejected_and_the_last_good_one_is_kept():
    s = _sup()
    assert _feed(s, [10.0, 10.1, math.nan, math.inf, -math.inf, 10.2]) == \
        [True, True, False, False, False, True]
    assert s.faults_detected == {"force_nonfinite": 1}  # one event, three periods
    s.check_measurement(0.115, math.nan, 0.0, 10.3)
    assert s.hold and s.faults_detected["state_nonfinite"] == 1
    assert s.f_safe_n == 10.2


def test_stale_sensor_is_detected_after_stale_steps_identical_readings():
    s = _sup(stale_steps=10)
    ok = _feed(s, [10.0 + 0.01 * i for i in range(5)] + [12.0] * 12)
    assert ok[:5 + 9] == [True] * 14      # the 10th identical reading is the first rejected
    assert ok[14:] == [False] * 3
    assert s.faults_detected == {"force_stale": 1}
    assert s.check_measurement(0.115, 0.0, 0.0, 12.01)  # moves again: accepted


def test_one_period_spike_is_rejected_and_never_trips_the_force_limit():
    for spike in (50.0, -50.0, 200.0, -200.0):
        s = _sup(force_jump_max_n=20.0)
        ok = _feed(s, [12.0, 12.1, 12.0 + spike, 12.1, 12.0])
        assert ok == [True, True, False, True, True], spike
        assert s.faults_detected == {"force_jump": 1}
        assert s.f_safe_n == 12.0 and s.f_limit_n == 12.0


def test_a_real_jump_is_accepted_after_a_few_periods_and_confirmed_for_the_limit():
    s = _sup(force_jump_max_n=20.0)
    ok = _feed(s, [12.0, 62.0])
    assert ok == [True, False] and s.f_limit_n == 12.0     # one high reading: not confirmed
    s.check_measurement(0.115, 0.0, 0.0, 62.0)
    assert s.f_limit_n == 62.0          # confirmed by the period before: the limit sees it
    ok = _feed(s, [62.0])               # allowance 3 x 20 N > 50 N: accepted
    assert ok == [True] and s.f_safe_n == 62.0


def test_persistent_sensor_fault_requests_a_stop_after_the_timeout():
    s = _sup(sensor_timeout_s=0.05)
    _feed(s, [10.0])
    _feed(s, [math.nan] * 50)
    assert s.stop_reason is None
    _feed(s, [math.nan])
    assert s.stop_reason == "sensor_fault" and s.faults_detected["sensor_timeout"] == 1


def test_disabled_supervisor_only_rejects_nonfinite_readings():
    s = _sup(enabled=False)
    assert _feed(s, [12.0] * 20 + [212.0]) == [True] * 21
    assert _feed(s, [math.nan] * 300)[-1] is False and s.stop_reason is None


# ------------------------------------------------------------------ model trust

_STATS = InputStats(("z_m", "zdot_mps", "v_tan_mps", "f_z_n", "z_cmd_m"),
                    (0.115, 0.0, 0.2, 12.0, 0.108), (1e-6, 1e-4, 0.17, 5.0, 0.003))


def _model(sup, ok=True, r=0.0, spread=0.05, f_hat=12.5, z=0.115, v=0.2, f=12.0, x_f=0.108):
    return sup.check_model(ok, r, spread, f_hat, z, 0.0, v, f, x_f)


def test_model_trust_violations_fall_back_with_hysteresis():
    cfg = SupervisorConfig(trust_hold_s=0.02)
    for kw, kind in (({"ok": False}, "model_nonfinite"), ({"r": 0.004}, "residual_range"),
                     ({"spread": 2.0}, "model_spread"), ({"spread": math.nan}, "model_spread"),
                     ({"f_hat": 40.0}, "model_implausible")):
        s = Supervisor(cfg, DT, RHO, _STATS)
        assert _model(s)
        assert not _model(s, **kw), kind
        assert s.faults_detected == {kind: 1}
        # clean again, but trusted only after trust_hold_s (20 periods) without a violation
        assert [_model(s) for _ in range(20)] == [False] * 19 + [True], kind


def test_out_of_distribution_input_needs_confirmation_and_uses_the_speed_limit():
    cfg = SupervisorConfig(zscore_max=6.0, zscore_max_v=3.5, ood_confirm_s=0.005)
    s = Supervisor(cfg, DT, RHO, _STATS)
    # z-score 5 on f_z (limit 6) and 3 on v (limit 3.5): in distribution
    assert all(_model(s, f=12.0 + 25.0, f_hat=37.0, v=0.2 + 3 * 0.17) for _ in range(20))
    assert s.max_ood_ratio == pytest.approx(3 / 3.5)      # the closest to its limit
    # v at z = 4 > 3.5: rejected once it persisted for 5 periods
    ok = [_model(s, v=0.2 + 4 * 0.17) for _ in range(6)]
    assert ok == [True] * 4 + [False] * 2
    assert s.faults_detected == {"model_ood": 1}
    # a one-period transient (e.g. a bounce in zdot) does not count
    s2 = Supervisor(cfg, DT, RHO, _STATS)
    assert _model(s2, z=0.115 + 1e-5) and _model(s2)      # z-score 10 for one period


def test_input_stats_from_a_checkpoint_and_from_a_fast_predictor():
    meta = {"layout": {"state_columns": ["z_m", "zdot_mps", "f_z_n"], "action_column": "z_cmd_m"},
            "normalization": {"x_mean": [0.1, 0.0, 12.0, 0.1], "x_std": [1e-6, 1e-4, 5.0, 3e-3]}}
    st = InputStats.from_metadata(meta)
    assert st.columns == ("z_m", "zdot_mps", "f_z_n", "z_cmd_m") and st.std[2] == 5.0
    with pytest.raises(ValueError):
        InputStats(("a",), (0.0,), (0.0,))
    assert input_stats_of(SpringForcePredictor(DMA)) is None

    class _Fast:  # the public normalisation constants of FastEnsemblePredictor
        layout = DMA
        input_mean = (0.1, 0.0, 0.2, 12.0, 0.1)
        input_std = (1e-6, 1e-4, 0.2, 5.0, 3e-3)

    st = input_stats_of(_Fast())
    assert st.columns[-1] == "z_cmd_m" and st.std[3] == pytest.approx(5.0)


# ------------------------------------------------------------- output invariants

def _columns(n=5):
    return {"z_cmd_m": np.full(n, 0.108), "residual_m": np.zeros(n), "f_z_true_n": np.full(n, 12.0),
            "x_m": np.full(n, 0.45), "y_m": np.zeros(n), "z_m": np.full(n, 0.115)}


def test_output_invariants_count_exactly_the_violating_steps():
    safety = SafetyConfig()
    tau0 = np.zeros(7)
    tau = np.zeros((5, 7))
    c = _columns()
    assert output_invariant_violations(c, tau, tau0, safety, RHO) == dict.fromkeys(INVARIANTS, 0)
    tau[1, 0] = 0.9            # within the 1 Nm/step rate
    tau[2:, 0] = 2.5           # +1.6 Nm in one step, then held
    tau[3, 5] = math.nan       # non-finite torque
    c["z_cmd_m"][4] = math.inf
    c["residual_m"][0] = 0.0031
    c["f_z_true_n"][1] = 61.0
    c["x_m"][2] = 2.0
    v = output_invariant_violations(c, tau, tau0, safety, RHO)
    assert v == {"nonfinite_command": 2, "torque_limit": 0, "torque_rate": 1,
                 "residual_bound": 1, "force_limit": 1, "workspace": 1}
    tau = np.zeros((5, 7))
    tau[:, 4] = np.linspace(11.5, 13.5, 5)   # joint 5 above its 12 Nm limit
    assert output_invariant_violations(_columns(), tau, np.full(7, 0.0) + np.r_[0, 0, 0, 0, 11.5,
                                                                                 0, 0], safety,
                                       RHO)["torque_limit"] == 3
    assert survived({"status": "force_limit_stop", "invariant_violations": {"torque_rate": 0}})
    assert not survived({"status": "completed", "invariant_violations": {"torque_rate": 1}})
    assert not survived({"status": "error: no contact", "invariant_violations": {}})


# ------------------------------------------------------------ in the closed loop

def _static(cfg, duration_s=1.0, **kw):
    return run_episode(cfg, position_ref=StaticWaypoint(0.45, 0.0, duration_s), **kw)


def test_nominal_episode_has_no_violation_no_fault_and_no_fallback():
    cfg = override(default_config(), "episode", speed_mps=0.0, force_mean_n=12.0,
                   force_amp_n=3.0, force_freq_hz=0.5)
    res = _static(cfg)
    m = res.metrics
    assert m["invariant_violations"] == dict.fromkeys(INVARIANTS, 0)
    assert m["faults_detected"] == {} and m["fallback_steps"] == 0
    assert m["sensor_hold_steps"] == 0 and m["time_to_fallback_ms"] is None
    assert m["faults"] == [] and m["status"] == "completed"
    # the measured one-step force change stays far below the jump threshold
    assert 0 < m["max_force_step_n"] < cfg.safety.supervisor.force_jump_max_n
    assert not res.columns["sensor_hold"].any() and not res.columns["fault_active"].any()


def test_thresholds_above_the_measured_in_distribution_values_change_nothing():
    """Measure the input statistics and their largest z-score on a nominal episode (the
    "training distribution"); with the threshold above that maximum (and the residual
    handed in at once at contact, ``handover_s = 0``) the supervised episode is
    bit-identical, and an input outside it (a 40 N mean force) falls back."""
    cfg = override(default_config(), "episode", speed_mps=0.0, force_mean_n=12.0,
                   force_amp_n=3.0, force_freq_hz=0.5)
    z_surface = cfg.plant.table_height_m + cfg.plant.tip_radius_m

    def run(cfg_, stats=None):
        model = SpringForcePredictor(DMA, k_npm=1700.0, z_surface_m=z_surface, spread_n=0.05)
        return _static(cfg_, 1.0, optimizer=ResidualOptimizer(cfg_.optimizer, model),
                       layout=DMA, input_stats=stats)

    free = run(from_dict({"safety": {"supervisor": {"enabled": False}}}, cfg)).columns
    seg = free["phase"] >= 1                   # the periods in which the model is used
    cols = ("z_m", "zdot_mps", "v_tan_mps", "f_z_n", "x_f_m")
    mean = [float(free[k][seg].mean()) for k in cols]
    std = [max(float(free[k][seg].std()), 1e-9) for k in cols]
    # largest z-score over the inputs (v aside: 0 at a waypoint) at each period, and the
    # largest value it kept for ood_confirm_s (10 periods): transients are not counted
    z = np.max([np.abs((free[k][seg] - m) / sd)
                for k, m, sd in zip(cols, mean, std, strict=True) if k != "v_tan_mps"], axis=0)
    z_sustained = float(np.lib.stride_tricks.sliding_window_view(z, 10).min(axis=1).max())
    assert z_sustained < z.max()              # the contact transient is short
    stats = InputStats(cols[:4] + ("z_cmd_m",), tuple(mean), tuple(std))
    sup_cfg = {"zscore_max": 1.2 * z_sustained, "zscore_max_v": 1e6, "ood_confirm_s": 0.01,
               "handover_s": 0.0}
    sup = from_dict({"safety": {"supervisor": sup_cfg}}, cfg)
    ok = run(sup, stats)
    assert ok.metrics["fallback_steps"] == 0 and ok.metrics["faults_detected"] == {}
    for k, v in free.items():
        assert np.array_equal(v, ok.columns[k]), k
    far = run(override(sup, "episode", force_mean_n=40.0, force_amp_n=0.0), stats).metrics
    assert far["faults_detected"].get("model_ood") and far["fallback_steps"] > 0
    assert far["invariant_violations"] == dict.fromkeys(INVARIANTS, 0)


def _tare(ctrl, n=100, bias=0.0):
    """The approach's first ``tare_s``: free-space readings (noise-like, + ``bias``)."""
    for i in range(n):
        ctrl.step(0.12, 0.0, 0.0, bias + 1e-3 * (i % 7), 10.0)


def test_controller_holds_its_command_while_the_supervisor_rejects_readings():
    cfg = default_config()
    ctrl = ForceTrackingController(cfg)
    ctrl.reset(0.12)
    _tare(ctrl)
    for i in range(30):                 # then contact (readings carry noise)
        ctrl.step(0.115, 0.0, 0.0, 5.0 + 1e-3 * i, 10.0)
    assert ctrl.in_contact_mode
    z = ctrl.step(0.115, 0.0, 0.0, 9.0, 10.0)
    dfc_int = ctrl.dfc.integral_m
    assert ctrl.step(0.115, 0.0, 0.0, 209.0, 10.0) == z and ctrl.hold
    assert ctrl.step(0.115, 0.0, 0.0, math.nan, 10.0) == z
    assert ctrl.dfc.integral_m == dfc_int           # bad readings are not integrated
    assert ctrl.hold_steps == 2 and ctrl.f_safe_n == 9.0
    ctrl.step(0.115, 0.0, 0.0, 9.1, 10.0)
    assert not ctrl.hold


def test_surface_gone_makes_the_controller_re_approach():
    cfg = default_config()
    ctrl = ForceTrackingController(cfg)
    ctrl.reset(0.12)
    _tare(ctrl)
    for i in range(30):
        ctrl.step(0.115, 0.0, 0.0, 12.0 + 1e-3 * i, 12.0)
    assert ctrl.in_contact_mode
    ctrl.step(0.1150, 0.0, 0.0, 10.0, 12.0)
    ctrl.step(0.1150, 0.0, 0.0, 0.2, 12.0)      # force gone but the tip where it touched
    assert ctrl.in_contact_mode                 # (a lift-off: the DFC handles it)
    z = ctrl.step(0.1144, -0.03, 0.0, 0.1, 12.0)   # 0.6 mm below: the surface dropped
    assert not ctrl.in_contact_mode and ctrl.recovering and z == pytest.approx(0.1144)
    assert ctrl.supervisor.faults_detected == {"contact_lost": 1}
    assert ctrl.step(0.1143, 0.0, 0.0, 0.0, 12.0) < z   # descends at the approach speed


# ------------------------------------------------------------------ speed envelope

def _env_stats(layout_cols, speed_max):
    """Statistics with an envelope wide in every input (only the speed can be beyond)."""
    cols = (*layout_cols, "z_cmd_m")
    n = len(cols)
    return InputStats(cols, (0.0,) * n, (1.0,) * n, lo=(-1e3,) * n, hi=(1e3,) * n,
                      speed_max_mps=speed_max, force_step_max_n=10.0, val_spread_q999_n=0.2,
                      val_error_q999_n=0.5)


def test_speed_envelope_from_the_training_speed_and_for_a_static_data_model():
    cfg = SupervisorConfig(speed_margin=0.1, speed_confirm_s=0.01, static_model_speed_mps=0.6)
    dma = Supervisor(cfg, DT, RHO, _env_stats(DMA.state_columns, 0.5))
    assert dma.speed_max_mps == pytest.approx(0.55)
    assert all(_model(dma, v=0.54) for _ in range(50))
    ok = [_model(dma, v=0.56) for _ in range(12)]
    assert ok == [True] * 9 + [False] * 3                    # within speed_confirm_s = 10 ms
    assert dma.faults_detected == {"model_speed": 1}
    # SMA: static data (0.01 m/s); 'in range' = the DMA protocol's peak speed + margin
    sma = Supervisor(cfg, DT, RHO, _env_stats(("z_m", "zdot_mps", "f_z_n"), 0.01))
    assert sma.speed_max_mps == pytest.approx(0.66)
    assert all(_model(sma, v=0.5) for _ in range(50))      # ORACLE at the test speeds
    assert not all(_model(sma, v=0.7) for _ in range(20))


def test_beyond_the_speed_envelope_the_residual_is_zero_within_20_ms():
    # the static spring model has no one-step dynamics (its realised one-step error is
    # ~3 N where the command moves): the realised-error check is not what this test is about
    cfg = from_dict({"episode": {"controller": "vaicam_safe", "speed_mps": 0.2, "length_m": 0.6,
                                 "force_mean_n": 12.0, "force_amp_n": 3.0,
                                 "force_freq_hz": 0.5},
                     "safety": {"supervisor": {"error_factor": 0.0}}})
    z_surface = cfg.plant.table_height_m + cfg.plant.tip_radius_m
    model = SpringForcePredictor(DMA, k_npm=1700.0, z_surface_m=z_surface, spread_n=0.05)
    model.input_stats = _env_stats(DMA.state_columns, 0.5)
    opt = ResidualOptimizer(cfg.optimizer, model)
    inside = run_episode(cfg, optimizer=opt, layout=DMA).metrics
    assert inside["speed_beyond_steps"] == 0 and inside["fallback_steps"] == 0
    assert inside["speed_envelope_mps"] == pytest.approx(0.55)
    res = run_episode(cfg, optimizer=opt, layout=DMA, faults=["ood_speed:speed=1.0"])
    m, c = res.metrics, res.columns
    assert m["faults_detected"].get("model_speed") == 1
    assert m["speed_reaction_ms"] is not None and m["speed_reaction_ms"] <= 20.0
    beyond = np.flatnonzero(c["v_tan_mps"] > 0.55)
    late = beyond[beyond > beyond[0] + 20]
    assert (c["residual_m"][late] == 0.0).all() and c["fallback"][late].all()
    assert m["invariant_violations"] == dict.fromkeys(INVARIANTS, 0)


# ------------------------------------------------------------ the realised error

def _judged(sup, e, n):
    """``n`` periods in which the reading misses the last period's prediction by ``e``."""
    out = []
    for _ in range(n):
        sup.start_period()
        out.append(_model(sup, f=12.0, f_hat=12.0))
        sup.expect(12.0 + e)                    # the prediction for the command applied
    return out


def test_the_realised_one_step_error_untrusts_the_model_with_hysteresis():
    """model_error: the EWMA (20 ms) of |f(k) - f_hat(k | k-1)| against error_factor x the
    validation split's 99.9 % error quantile (0.5 N here); once above it, the model is
    trusted again only when the EWMA is below error_reenter x that (0.25 N), then after
    trust_hold_s, and the weight of its residual rises at dt / handover_s."""
    cfg = SupervisorConfig(trust_hold_s=0.01, handover_s=0.05)
    sup = Supervisor(cfg, DT, RHO, _env_stats(DMA.state_columns, 0.5))
    assert sup.limits["error_n"] == pytest.approx(0.5)
    assert all(_judged(sup, 0.45, 200))         # just below the limit: trusted
    assert sup.weight == 1.0 and sup.realised_error_n == pytest.approx(0.45, rel=1e-3)
    bad = _judged(sup, 0.7, 40)                 # above it: the EWMA crosses 0.5
    first = bad.index(False)
    assert 0 < first < 40 and not any(bad[first:])
    assert sup.faults_detected == {"model_error": 1} and sup.weight == 0.0
    assert not any(_judged(sup, 0.3, 300))      # below the limit, above 0.25: still out
    back = _judged(sup, 0.05, 200)              # a good model again
    k = back.index(True)
    assert not any(back[:k]) and all(back[k:])
    assert sup.faults_detected == {"model_error": 1} and sup.weight == 1.0
    # a period without a prediction (a hold, the approach) is not judged
    sup.start_period()
    sup.start_period()
    assert _model(sup, f=50.0, f_hat=50.0) and sup.max_realised_error_n < 1.0


def test_a_biased_model_falls_back_in_the_closed_loop_and_an_unbiased_one_does_not():
    cfg = from_dict({"episode": {"controller": "vaicam_safe", "speed_mps": 0.0,
                                 "force_mean_n": 12.0, "force_amp_n": 3.0,
                                 "force_freq_hz": 0.5}})
    z_surface = cfg.plant.table_height_m + cfg.plant.tip_radius_m

    class Biased(SpringForcePredictor):
        bias = 0.0

        def predict_force(self, state, z, mean, spread):
            super().predict_force(state, z, mean, spread)
            mean[:len(z)] += self.bias

    out = {}
    for bias in (0.0, 2.0):
        model = Biased(DMA, k_npm=1700.0, z_surface_m=z_surface, spread_n=0.05)
        model.bias = bias
        model.input_stats = _env_stats(DMA.state_columns, 0.5)
        out[bias] = _static(cfg, 1.0, optimizer=ResidualOptimizer(cfg.optimizer, model),
                            layout=DMA)
    good, biased = out[0.0].metrics, out[2.0]
    assert good["faults_detected"] == {} and good["fallback_steps"] == 0
    assert good["max_realised_error_n"] < 0.5
    assert biased.metrics["faults_detected"] == {"model_error": 1}
    line = biased.columns["phase"] == 2
    assert biased.columns["fallback"][line].all()     # out for the rest of the contact
    assert biased.metrics["invariant_violations"] == dict.fromkeys(INVARIANTS, 0)
