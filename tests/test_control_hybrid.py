"""The hybrid force-impedance baseline (vaicam.control.hybrid) and its tuning command."""

import json
import math

import numpy as np
import pytest

from vaicam.config import default_config, from_dict
from vaicam.control.builders import make_residual_controller
from vaicam.control.hybrid import HybridForceImpedance
from vaicam.control.phases import LINE
from vaicam.control.safety import SafetyLayer
from vaicam.errors import ConfigError
from vaicam.references import SineForce
from vaicam.rollout.episode import run_episode


def _slow_line(**hybrid):
    return from_dict({"episode": {"controller": "hybrid", "speed_mps": 0.05, "length_m": 0.1},
                      "dfc": {"settle_s": 0.5}, "hybrid": hybrid})


def test_tracks_a_constant_10n_on_a_slow_line_within_the_invariants():
    cfg = _slow_line()
    res = run_episode(cfg, force_ref=SineForce(10.0, 0.0, 0.0, 0.0))
    m = res.metrics
    assert m["controller"] == "hybrid" and m["status"] == "completed"
    assert all(v == 0 for v in m["invariant_violations"].values()), m["invariant_violations"]
    assert m["rmse_n"] < 0.2                      # measured reading, 0.05 N sensor noise
    assert m["rmse_true_n"] < 0.2
    assert m["contact_lost_steps"] == 0 and m["contact_recoveries"] == 0
    seg = res.columns["phase"] == LINE
    assert np.all(np.abs(res.columns["f_z_true_n"][seg] - 10.0) < 1.0)


def test_make_residual_controller_has_no_optimizer_for_hybrid():
    cfg = _slow_line()
    assert make_residual_controller(cfg, None) == (None, None)
    with pytest.raises(ConfigError, match="no residual optimizer"):
        from vaicam.control.builders import loop_extensions

        loop_extensions(cfg, object(), None)


@pytest.mark.parametrize("section, fragment", [
    ({"kp": -0.1}, "hybrid.kp"),
    ({"ki_hz": float("nan")}, "hybrid.ki_hz"),
    ({"integral_limit_n": 0.0}, "hybrid.integral_limit_n"),
    ({"kd_z_nspm": "30"}, "hybrid.kd_z_nspm"),
    ({"compensate_dynamics": 1}, "hybrid.compensate_dynamics"),
    ({"gain": 1.0}, "unknown key 'gain'"),
    ({"f_cmd_max_n": 0.0}, "hybrid.f_cmd_max_n"),
])
def test_config_validation(section, fragment):
    with pytest.raises(ConfigError, match=fragment):
        from_dict({"hybrid": section})
    assert from_dict({"episode": {"controller": "hybrid"}}).episode.controller == "hybrid"


def _law_inputs():
    from vaicam.plant.plant import Plant
    from vaicam.rollout.episode import start_configuration

    cfg = default_config()
    plant = Plant(cfg.plant)
    q0, rot = start_configuration(plant, 0.45, 0.0, 0.2)
    plant.reset(q0)
    st = plant.sense()
    return cfg, st, rot


def test_law_bounds_the_commanded_force_and_nonfinite_inputs_reach_the_safety_filter():
    cfg, st, rot = _law_inputs()
    law = HybridForceImpedance(cfg.hybrid, cfg.impedance, cfg.plant.timestep_s)
    law.reset(st.q)
    tau = np.zeros(7)
    zero6, zero2 = np.zeros(6), np.zeros(2)
    args = (st.tip_pos_m, st.tip_rot, st.tip_twist, st.tip_pos_m, rot, zero6, zero2, st.q,
            st.qd, st.jac, st.bias_nm, st.minv_jac_t)
    law.torque(*args, 0.0, 1e6, zero2, tau)          # absurd reference: bounded command
    assert law.f_cmd_n == cfg.hybrid.f_cmd_max_n and np.all(np.isfinite(tau))
    assert abs(law.integral_n) <= cfg.hybrid.integral_limit_n
    capped = HybridForceImpedance(cfg.hybrid, cfg.impedance, cfg.plant.timestep_s,
                                  force_limit_n=20.0)  # a lowered safety limit caps f_c
    capped.reset(st.q)
    capped.torque(*args, 0.0, 1e6, zero2, np.zeros(7))
    assert capped.f_cmd_n == pytest.approx(18.0)
    law.torque(*args, math.nan, 10.0, zero2, tau)    # NaN reading: NaN torque ...
    assert not np.all(np.isfinite(tau))
    assert law.integral_n == 0.0                      # a non-finite integral restarts
    safety = SafetyLayer(cfg.safety)
    safety.reset(st.bias_nm)
    safety.filter(tau, tau)                          # ... which the safety layer rejects
    assert np.all(np.isfinite(tau)) and safety.counters.nonfinite_steps == 1


def test_law_at_rest_presses_with_the_commanded_force():
    """At rest with the setpoint at the tip, the wrench along z is -f_c (no coupling)."""
    cfg, st, rot = _law_inputs()
    law = HybridForceImpedance(cfg.hybrid, cfg.impedance, cfg.plant.timestep_s)
    law.reset(st.q)
    law.start_contact(10.0, 10.0)
    tau = np.zeros(7)
    zero6, zero2 = np.zeros(6), np.zeros(2)
    law.torque(st.tip_pos_m, st.tip_rot, st.tip_twist, st.tip_pos_m, rot, zero6, zero2, st.q,
               st.qd, st.jac, st.bias_nm, st.minv_jac_t, 10.0, 10.0, zero2, tau)
    assert law.f_cmd_n == pytest.approx(10.0)
    assert law.last_wrench[2] == pytest.approx(-10.0, abs=1e-3)


def test_cli_simulate_hybrid_and_tune_hybrid(tmp_path):
    from helpers import simulate_short_dfc

    from vaicam import cli

    out = simulate_short_dfc(tmp_path, ["--speed", "0.2", "--length", "0.1", "--no-progress"],
                             settle_s=0.2, controller="hybrid")
    cfg = tmp_path / "config.json"
    m = json.loads((out / "metrics.json").read_text())
    assert m["controller"] == "hybrid" and m["status"] == "completed"

    res = tmp_path / "tune.json"
    assert cli.main(["tune-hybrid", "--out", str(res), "--grid", "kp=0,0.5", "--grid",
                     "ki_hz=20", "--max-duration", "0.1", "--config", str(cfg),
                     "--no-progress"]) == 0
    rep = json.loads(res.read_text())
    assert rep["split"] == "train" and all(p.startswith("dma_") for p in rep["plans"])
    assert len(rep["results"]) == 2 and set(rep["chosen_gains"]) == {"kp", "ki_hz"}
    assert cli.main(["tune-hybrid", "--out", str(res), "--grid", "gain=1"]) == 2
