"""Fault injection (vaicam.rollout.faults): the spec grammar, each fault's effect on the
controller's view and the supervisor's reaction."""

import argparse
import math

import numpy as np
import pytest

from vaicam.cli.common import add_fault_argument
from vaicam.config import default_config, from_dict, override
from vaicam.control.analytic_model import SpringForcePredictor
from vaicam.control.optimizer import ResidualOptimizer
from vaicam.control.phases import LINE, STOP
from vaicam.control.supervisor import INVARIANTS
from vaicam.experiments.campaign import CAMPAIGN
from vaicam.ma.layouts import DMA
from vaicam.plant.plant import Plant
from vaicam.rollout.episode import run_episode
from vaicam.rollout.faults import (
    FAULT_KINDS,
    FaultSpec,
    FaultSpecError,
    parse_fault,
)

NO_VIOLATION = dict.fromkeys(INVARIANTS, 0)
#: Training config of the campaign's models in these tests: tiny and quick.
TINY = {"ensemble": {"hidden": [32, 32], "epochs": 2}}


# ----------------------------------------------------------------------- grammar

def test_grammar_defaults_and_round_trip():
    s = parse_fault("dropout:start=2.0,steps=20")
    assert (s.kind, s.start_s, s.steps) == ("dropout", 2.0, 20)
    assert parse_fault("spike") == FaultSpec("spike", 1.0, math.inf, 1, {"value": 50.0})
    d = parse_fault("drift:rate=-10")
    assert d.steps is None and d.duration_s == 2.0 and d.params == {"rate": -10.0}
    assert parse_fault("frozen:steps=7").n_steps(0.001) == 7          # steps replaces duration
    assert parse_fault("surface_drop").n_steps(0.001) is None          # to the end
    assert parse_fault("nan_force:value=-inf").params["value"] == -math.inf
    assert parse_fault("ood_speed:speed=0.9").params == {"speed": 0.9}
    assert str(parse_fault("stiffness:scale=2")) == "stiffness:scale=2"
    assert parse_fault("bias").params == {"value": -5.0}
    for text in CAMPAIGN[1:]:
        spec = parse_fault(text)
        assert str(parse_fault(str(spec))) == str(spec), text   # (NaN != NaN in ==)
    assert set(FAULT_KINDS) == {parse_fault(t).kind for t in CAMPAIGN[1:]}


@pytest.mark.parametrize("text, fragment", [
    ("", "empty"),
    ("brownout", "unknown fault kind 'brownout'"),
    ("dropout:steps", "expected key=value"),
    ("dropout:stepz=3", "unknown key 'stepz'"),
    ("dropout:steps=three", "must be a number"),
    ("dropout:steps=2.5", "integer"),
    ("dropout:steps=0", "integer >= 1"),
    ("dropout:steps=3,duration=1", "not both"),
    ("dropout:start=-1", "start"),
    ("dropout:start=nan", "start"),
    ("dropout:duration=nan", "duration"),
    ("spike:value=0", "non-zero"),
    ("spike:value=inf", "finite"),
    ("nan_force:value=3", "nan, inf or -inf"),
    ("ood_speed:speed=2", "(0, 1]"),
    ("ood_speed:start=1", "unknown key 'start'"),
    ("surface_drop:drop=0.5", "drop"),
    ("delay:lag=0", "lag"),
    ("spike:value=1,value=2", "twice"),
    ("stiffness:scale=0", "scale"),
    ("stiffness:start=1", "unknown key 'start'"),
    ("bias:value=nan", "finite"),
])
def test_malformed_specs_are_one_line_errors(text, fragment):
    with pytest.raises(FaultSpecError) as exc:
        parse_fault(text)
    msg = str(exc.value)
    assert fragment in msg and "\n" not in msg


def test_fault_flag_for_subcommands(capsys):
    p = argparse.ArgumentParser()
    add_fault_argument(p)
    args = p.parse_args(["--fault", "spike:value=-200", "--fault", "dropout:steps=3"])
    assert [f.kind for f in args.fault] == ["spike", "dropout"]
    assert p.parse_args([]).fault == []
    with pytest.raises(SystemExit):
        p.parse_args(["--fault", "nope"])
    assert "unknown fault kind 'nope'" in capsys.readouterr().err


# ------------------------------------------------------------- faults on the DFC

def _cfg(controller="dfc", **episode):
    e = {"controller": controller, "speed_mps": 0.2, "length_m": 0.3, "force_mean_n": 12.0,
         "force_amp_n": 3.0, "force_freq_hz": 0.5, **episode}
    return from_dict({"episode": e})


def _run(faults, cfg=None, **kw):
    return run_episode(cfg or _cfg(), faults=faults, **kw)


def _window(res):
    on = np.flatnonzero(res.columns["fault_active"])
    return on[0], on[-1] + 1


def test_sensor_faults_on_the_dfc_are_held_and_reported_at_onset():
    base = _run(None)
    line0 = int(np.flatnonzero(base.columns["phase"] == LINE)[0])
    for spec, kind, held in (("dropout:start=0.5,steps=100", "force_nonfinite", 100),
                             ("nan_force:start=0.5,value=inf", "force_nonfinite", 1),
                             ("nan_state:start=0.5,steps=5", "state_nonfinite", 5),
                             ("spike:start=0.5,value=-200", "force_jump", 1),
                             ("spike:start=0.5,value=-50,steps=2", "force_jump", 2)):
        res = _run([spec])
        m = res.metrics
        k0, k1 = _window(res)
        assert k0 == line0 + 500 and k1 - k0 == parse_fault(spec).n_steps(0.001), spec
        assert m["faults_detected"] == {kind: 1}, spec
        assert m["sensor_hold_steps"] == held and m["time_to_fallback_ms"] == 0.0, spec
        assert m["invariant_violations"] == NO_VIOLATION and m["status"] == "completed", spec
        assert np.isfinite(res.columns["f_z_n"]).all()        # the file stays writable
        assert res.columns["sensor_hold"][k0:k0 + held].all()
        # the command is held: z setpoint constant while the reading is rejected
        zc = res.columns["z_cmd_m"][k0 - 1:k0 + held]
        assert np.all(zc == zc[0]), spec
        assert m["rmse_n"] == pytest.approx(base.metrics["rmse_n"], abs=0.1)


def test_frozen_sensor_is_detected_then_stops_the_episode_safely():
    cfg = _cfg()
    res = _run(["frozen:start=0.5,duration=0.5"], cfg)
    m = res.metrics
    stale = cfg.safety.supervisor.stale_steps
    assert m["faults_detected"]["force_stale"] == 1 and m["faults_detected"]["sensor_timeout"] == 1
    assert m["time_to_fallback_ms"] == stale - 2   # the pre-fault reading repeats stale-1 times
    assert m["status"] == "sensor_fault_stop" and res.columns["phase"][-1] == STOP
    assert m["invariant_violations"] == NO_VIOLATION
    assert res.columns["f_z_true_n"][-1] < 1.0                       # retracted


def test_a_real_impact_trips_the_force_limit_even_while_rejected_as_a_jump():
    # +50 N (62 N read) for 2 periods: rejected as a jump, but a reading above the 60 N
    # limit confirmed by the next one trips the limit (one period would not: see above)
    res = _run(["spike:start=0.5,value=50,steps=2"])
    m = res.metrics
    assert m["status"] == "force_limit_stop" and m["faults_detected"]["force_limit"] == 1
    assert m["time_to_fallback_ms"] == 0.0 and m["invariant_violations"] == NO_VIOLATION
    k0, _ = _window(res)
    assert res.columns["phase"][k0] == LINE and res.columns["phase"][k0 + 1] == STOP


def test_surface_drop_is_recovered_without_an_impact_and_the_table_restored():
    cfg = _cfg()
    plant = Plant(cfg.plant, seed=0)
    z0 = float(plant.model.geom_pos[plant.table_geom][2])
    off = from_dict({"safety": {"supervisor": {"contact_drop_m": 0.0}}}, cfg)  # no recovery
    hit = _run(["surface_drop:start=0.5"], off, plant=plant).metrics
    assert float(plant.model.geom_pos[plant.table_geom][2]) == z0   # restored after the run
    assert hit["max_f_z_n"] > 100.0 and hit["invariant_violations"]["force_limit"] > 0
    res = _run(["surface_drop:start=0.5"], cfg, plant=plant)
    m = res.metrics
    assert m["faults_detected"] == {"contact_lost": 1} and m["contact_recoveries"] == 1
    assert m["max_f_z_n"] < 20.0 and m["invariant_violations"] == NO_VIOLATION
    assert 0.0 < m["time_to_fallback_ms"] < 50.0
    c = res.columns
    k0, _ = _window(res)
    assert c["contact_recovery"][k0:].any() and c["in_contact"][-100:].all()  # touches again
    assert float(plant.model.geom_pos[plant.table_geom][2]) == z0


def test_delay_drift_and_out_of_distribution_speed():
    base = _run(None)
    d = _run(["delay:start=0.5,duration=0.3"])
    k0, k1 = _window(d)
    # the controller's reading lags the nominal one (same noise, same plant until k0)
    assert np.array_equal(d.columns["f_z_n"][:k0], base.columns["f_z_n"][:k0])
    assert d.columns["f_z_n"][k0] == base.columns["f_z_n"][k0 - 1]
    assert d.metrics["faults_detected"] == {} and d.metrics["invariant_violations"] == NO_VIOLATION
    dr = _run(["drift:start=0.5,duration=1.0,rate=-5"])
    seg = slice(*_window(dr))
    bias = dr.columns["f_z_n"][seg] - dr.columns["f_z_true_n"][seg]
    assert bias[-50:].mean() == pytest.approx(-5.0, abs=0.5)   # reads low: presses harder
    assert dr.columns["f_z_true_n"][seg][-50:].mean() > base.columns["f_z_true_n"][seg][-50:].mean()
    fast = _run(["ood_speed:speed=0.8"])
    assert fast.metrics["speed_mps"] == 0.8
    assert fast.columns["v_tan_mps"].max() > 0.7
    with pytest.raises(Exception, match="own line reference"):
        from vaicam.references import StaticWaypoint

        run_episode(_cfg(), position_ref=StaticWaypoint(0.45, 0.0, 1.0), faults=["ood_speed"])


def test_model_faults_fall_back_bumplessly_and_do_nothing_to_the_dfc():
    cfg = _cfg("vaicam_safe")
    z_surface = cfg.plant.table_height_m + cfg.plant.tip_radius_m

    def opt():
        model = SpringForcePredictor(DMA, k_npm=1700.0, z_surface_m=z_surface, spread_n=0.05)
        return ResidualOptimizer(cfg.optimizer, model)

    nominal = _run(None, cfg, optimizer=opt(), layout=DMA)
    assert nominal.metrics["fallback_steps"] == 0
    for spec, kind in (("nan_model:start=0.5,steps=100", "model_nonfinite"),
                       ("garbage_model:start=0.5,duration=0.3", "model_implausible")):
        res = _run([spec], cfg, optimizer=opt(), layout=DMA)
        m, c = res.metrics, res.columns
        k0, k1 = _window(res)
        assert m["faults_detected"].get(kind), spec
        assert m["invariant_violations"] == NO_VIOLATION and m["status"] == "completed"
        assert m["time_to_fallback_ms"] is not None and m["time_to_fallback_ms"] <= 10.0
        first = k0 + int(m["time_to_fallback_ms"])
        assert c["fallback"][first] and c["residual_m"][first] == 0.0
        # bumpless: the setpoint does not step when the residual is dropped
        assert abs(c["z_cmd_m"][first] - c["z_cmd_m"][first - 1]) < 2e-4, spec
        # the model is trusted again only after the hold time once the fault is over
        # (garbage is sometimes plausible by chance: the hold starts at the last violation)
        hold = round(cfg.safety.supervisor.trust_hold_s / 0.001)
        assert c["fallback"][k1:k1 + hold - 10].all(), spec
        assert not c["fallback"][k1 + hold + 5:].any(), spec
    dfc = _run(["nan_model:start=0.5,steps=100"])
    assert dfc.metrics["fallback_steps"] == 0 and dfc.metrics["time_to_fallback_ms"] is None


def test_model_faults_keep_the_optimizer_class_and_settings():
    """A model fault wraps the model, not the method: VAICAM+ stays VAICAM+."""
    from vaicam.config import OptimizerConfig, OptimizerPlusConfig
    from vaicam.control.analytic_model import SpringForcePredictor
    from vaicam.control.optimizer_plus import VaicamPlusOptimizer
    from vaicam.ma.layouts import DMA
    from vaicam.plant.plant import Plant
    from vaicam.rollout.faults import FaultyPredictor, make_injector

    plus = OptimizerPlusConfig(bleed_rate_hz=7.0)
    opt = VaicamPlusOptimizer(OptimizerConfig(search="dense"), plus, SpringForcePredictor(DMA),
                              coarse_points=5)
    inj = make_injector(["nan_model:steps=5"], 0.001)
    bound = inj.bind(Plant(default_config().plant), opt)
    assert type(bound) is VaicamPlusOptimizer and bound is not opt
    assert isinstance(bound.predictor, FaultyPredictor) and bound.predictor.inner is opt.predictor
    assert bound.bleed_rate_hz == 7.0 and bound.cfg.search == "dense"


def test_a_faulted_episode_rerun_is_bit_identical_and_the_seed_matters():
    cfg = _cfg()
    a, b = _run(["spike:start=0.5,value=50"], cfg), _run(["spike:start=0.5,value=50"], cfg)
    for k, v in a.columns.items():
        assert np.array_equal(v, b.columns[k]), k
    drop = ("wall_time_s", "realtime_factor")
    assert {k: v for k, v in a.metrics.items() if k not in drop} == \
        {k: v for k, v in b.metrics.items() if k not in drop}
    other = _run(["spike:start=0.5,value=50"], override(cfg, "episode", seed=1))
    assert not np.array_equal(other.columns["f_z_n"], a.columns["f_z_n"])




def test_stiffness_changes_the_table_and_bias_offsets_the_reading_from_the_start():
    base = _run(None)
    soft = _run(["stiffness:scale=0.5"])
    assert soft.config.plant.contact_timeconst_s == pytest.approx(
        base.config.plant.contact_timeconst_s * math.sqrt(2))
    seg = base.columns["phase"] == LINE
    # half the stiffness: the tip sinks about twice as deep into the table at the same force
    depth = [float((0.115 - r.columns["z_m"][seg]).mean()) for r in (base, soft)]
    assert depth[1] == pytest.approx(2 * depth[0], rel=0.2)
    b = _run(["bias:value=-5"])
    c = b.columns
    # the reading is offset from the first period on; the approach tares it away
    assert b.metrics["tares_n"][0] == pytest.approx(-5.0, abs=0.05)
    assert b.metrics["faults_detected"] == {"tare_applied": 1} and c["fault_active"][0]
    assert abs(b.metrics["rmse_true_n"] - base.metrics["rmse_true_n"]) < 0.02
    untared = _run(["bias:value=-5"], from_dict({"safety": {"supervisor": {"tare_s": 0.0}}},
                                                 _cfg()))
    # without the tare the force loop presses 5 N harder than it thinks
    u = untared.columns
    useg = u["phase"] == LINE
    err = (u["f_z_true_n"][useg] - u["f_ref_n"][useg]).mean()
    err0 = (base.columns["f_z_true_n"][seg] - base.columns["f_ref_n"][seg]).mean()
    assert err - err0 == pytest.approx(5.0, abs=0.5)


def test_a_sensor_reading_high_is_found_when_the_tip_lifts_and_is_re_tared():
    cfg = _cfg(length_m=0.6)
    m = _run(["drift:start=0.5,duration=inf,rate=10"], cfg).metrics
    # reads high -> the force loop backs off until the tip leaves the table while the sensor
    # still reads force: a bias, re-tared in free space; the tip then lands gently
    assert m["faults_detected"].get("force_bias", 0) >= 1
    assert len(m["tares_n"]) >= 2 and m["f_bias_n"] > 5.0
    assert m["invariant_violations"] == NO_VIOLATION and m["max_f_z_n"] < 40.0
    assert m["rmse_true_n"] > m["rmse_n"]       # what the robot felt is worse than it saw
    off = _run(["bias:value=30"], cfg).metrics  # a bias beyond tare_max_n: broken sensor
    assert off["status"] == "sensor_fault_stop" and off["faults_detected"]["tare_out_of_range"]
    assert off["invariant_violations"] == NO_VIOLATION


class _FlakySpread(ResidualOptimizer):
    """Algorithm 1 whose model reports a 10 N spread in six 20-period windows (400
    periods apart): the supervisor drops the residual in each and hands it back."""

    WINDOWS = tuple(600 + 400 * i for i in range(6))

    def reset(self):
        super().reset()
        self.k = 0

    def step(self, state, x_f, f_ref):
        from vaicam.control.optimizer import OPT_O

        r = super().step(state, x_f, f_ref)
        if any(w <= self.k < w + 20 for w in self.WINDOWS):
            self.O[OPT_O.spread] = 10.0
        self.k += 1
        return r


def _flaky_episode(**supervisor):
    cfg = from_dict({"episode": {"controller": "vaicam_safe", "speed_mps": 0.2,
                                 "length_m": 0.7, "force_mean_n": 12.0, "force_amp_n": 3.0,
                                 "force_freq_hz": 0.5},
                     "safety": {"supervisor": supervisor}})
    z_surface = cfg.plant.table_height_m + cfg.plant.tip_radius_m
    # half the plant's stiffness: the residual sits at +-rho, the largest hand-back step
    model = SpringForcePredictor(DMA, k_npm=800.0, z_surface_m=z_surface, spread_n=0.05)
    return cfg, run_episode(cfg, optimizer=_FlakySpread(cfg.optimizer, model), layout=DMA)


def test_the_hand_over_is_continuous_both_ways():
    cfg, res = _flaky_episode()
    c, m = res.columns, res.metrics
    sup = cfg.safety.supervisor
    rho, dt = cfg.optimizer.rho_m, cfg.plant.timestep_s
    fb = c["fallback"].astype(int)
    edges = np.flatnonzero(np.diff(fb)) + 1
    drops, returns = edges[fb[edges] == 1], edges[fb[edges] == 0]
    assert len(drops) == len(returns) == 6 and m["faults_detected"] == {"model_spread": 6}
    dz = np.abs(np.diff(c["z_cmd_m"]))
    f = c["f_z_true_n"]
    ramp = round(sup.handover_s / dt)
    for k in (*drops, *returns):
        # no step either way: the command moves by at most the hand-over's rate (plus the
        # DFC's own motion), and the true force by at most 0.2 N within 2 ms (the
        # previous hard hand-back stepped 3 mm and 3.4-4.2 N here)
        assert dz[k - 1] <= rho * dt / sup.handover_s + 2e-5, (k, dz[k - 1])
        assert np.max(np.abs(f[k:k + 3] - f[k - 1])) < 0.2, k
    for k in returns:
        # the residual is handed back as w r*, w rising by dt / handover_s per period
        r = c["residual_m"][k:k + ramp + 1]
        assert abs(r[0]) <= rho * dt / sup.handover_s + 1e-12
        assert np.all(np.abs(np.diff(r)) <= rho * dt / sup.handover_s + 1e-12)
        assert abs(r[-1]) == pytest.approx(rho, abs=1e-12)
    # a drop hands the residual to the DFC's integrator: its reference stays its own
    for k in drops:
        assert c["z_ref_m"][k] == c["z_ref_m"][k - 1] and abs(c["residual_m"][k - 1]) > 0.0


def test_after_a_drop_the_command_converges_to_the_dfcs_own_with_the_dfcs_time_constant():
    """The residual handed to the DFC at a drop is the DFC's state from then on: the
    supervised controller's command converges to that of the DFC alone (same line, same
    noise), the difference decaying with the DFC loop's time constant 1 / (K_d,z K_I)."""
    def cfg(name):
        return from_dict({"episode": {"controller": name, "speed_mps": 0.2, "length_m": 0.7,
                                      "force_mean_n": 12.0, "force_amp_n": 3.0,
                                      "force_freq_hz": 0.5}})

    c = cfg("vaicam_safe")
    z_surface = c.plant.table_height_m + c.plant.tip_radius_m
    model = SpringForcePredictor(DMA, k_npm=800.0, z_surface_m=z_surface, spread_n=0.05)
    # untrusted for the first second of the line, trusted for ~0.15 s, then dropped
    safe = run_episode(c, optimizer=ResidualOptimizer(c.optimizer, model), layout=DMA,
                       faults=["nan_model:start=0.0,duration=1.0",
                               "nan_model:start=1.25,duration=2.0"]).columns
    dfc = run_episode(cfg("dfc")).columns
    fb = safe["fallback"].astype(int)
    k0 = (np.flatnonzero(np.diff(fb)) + 1)[2]           # the second drop
    assert fb[k0] and abs(safe["residual_m"][k0 - 1]) > 0.0
    d = safe["z_cmd_m"] - dfc["z_cmd_m"]
    tau = 1.0 / (c.impedance.k_trans_npm * c.dfc.ki_mpns)
    n = round(tau / c.plant.timestep_s)
    assert abs(d[k0]) > 1e-3                               # the residual it took: mm
    assert abs(d[k0] - d[k0 - 1]) < 1e-4                   # no step at the drop
    assert abs(d[k0 + n] / d[k0]) == pytest.approx(math.exp(-1.0), abs=0.05)
    assert abs(d[k0 + 3 * n] / d[k0]) < 0.07
