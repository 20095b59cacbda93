"""What one episode is scored by: its metrics, the supervisor's record, and a column digest.

``episode_metrics``: force-tracking RMSE over the line (phase LINE, the same window
for every controller), against the reading the controller used (``rmse_n``) and
against the true contact force (``rmse_true_n``), peak force, safety counters and
the sliding friction ratio. ``supervisor_metrics``: output invariant violations,
fallbacks, detected faults and the reaction time to an injected fault.
``columns_digest``: equal digests = bit-identical episodes.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

from vaicam.config import VaicamConfig
from vaicam.control.force_controller import ForceTrackingController
from vaicam.control.phases import LINE, STOP
from vaicam.control.safety import SafetyLayer
from vaicam.control.supervisor import output_invariant_violations
from vaicam.io import jsonable

SLIDING_MIN_SPEED_MPS = 0.005
#: Metrics that depend on the machine, not on the episode: kept out of the files so
#: that the same seed gives byte-identical datasets (whatever the worker count).
TIMING_KEYS = ("wall_time_s", "realtime_factor")


def deterministic_metrics(metrics: dict[str, Any]) -> dict[str, Any]:
    """``metrics`` without the machine-dependent timing keys."""
    return {k: v for k, v in metrics.items() if k not in TIMING_KEYS}


def episode_metrics(c: dict[str, np.ndarray], cfg: VaicamConfig, status: str, wall_s: float,
                    safety: SafetyLayer, ctrl: ForceTrackingController) -> dict[str, Any]:
    """Metrics of one episode (RMSE over phase LINE, the force-controlled motion segment)."""
    seg = c["phase"] == LINE
    err = c["f_ref_n"][seg] - c["f_z_n"][seg]
    rmse = float(np.sqrt(np.mean(err**2))) if err.size else float("nan")
    sliding = seg & (c["v_tan_mps"] > SLIDING_MIN_SPEED_MPS) & (c["f_z_true_n"] > 1.0)
    # f_t / f_n from the noise-free F/T reading (tangential) and the contact normal force.
    ratio = c["f_t_n"][sliding] / np.maximum(c["f_z_true_n"][sliding], 1e-9)
    sc = safety.counters
    return jsonable({
        "controller": cfg.episode.controller,
        "speed_mps": cfg.episode.speed_mps,
        "status": status,
        "rmse_n": rmse,
        "rmse_true_n": float(np.sqrt(np.mean((c["f_ref_n"][seg] - c["f_z_true_n"][seg]) ** 2)))
        if err.size else float("nan"),
        "max_f_z_n": float(np.max(c["f_z_true_n"])) if c["f_z_true_n"].size else 0.0,
        "steps": int(c["t_s"].size),
        "segment_steps": int(seg.sum()),
        "sim_time_s": float(c["t_s"].size * cfg.plant.timestep_s),
        "wall_time_s": wall_s,
        "realtime_factor": float(c["t_s"].size * cfg.plant.timestep_s / max(wall_s, 1e-9)),
        "contact_lost_steps": int((seg & (c["f_z_true_n"] <= 0.0)).sum()),
        "torque_limit_hits": sc.torque_limit_hits,
        "rate_limit_hits": sc.rate_limit_hits,
        "nonfinite_commands": sc.nonfinite_steps,
        "measurement_faults": ctrl.measurement_faults,
        "fallback_steps": ctrl.fallback_steps,
        "ft_ratio_mean": float(np.mean(ratio)) if ratio.size else float("nan"),
        "sliding_steps": int(sliding.sum()),
    })


def supervisor_metrics(c: dict[str, np.ndarray], cfg: VaicamConfig, tau_nm: np.ndarray,
                       tau0_nm: np.ndarray, safety: SafetyLayer, ctrl: ForceTrackingController,
                       inj, dt: float) -> dict[str, Any]:
    """Invariant violations, fallbacks, detected faults and the reaction time of one episode.

    ``time_to_fallback_ms``: from the onset of the first injected fault to the first
    period (at or after it) in which the residual was forced to 0 (other than by the
    chatter response, which reacts to the loop, not to the fault: see
    ``chatter_reaction_ms``), the command was held, the controller re-approached a lost
    surface, or the episode was stopping; None without a fault or without a reaction.
    """
    sup = ctrl.supervisor
    detected = dict(sup.faults_detected)
    sc = safety.counters
    if sc.force_limit_trips:
        detected["force_limit"] = sc.force_limit_trips
    if sc.workspace_trips:
        detected["workspace"] = sc.workspace_trips
    ttf = chatter_ttf = None
    onset = inj.onset_step if inj is not None else None
    if onset is not None and onset < c["t_s"].size:
        react = ((c["fallback"][onset:] & ~c["chatter_hold"][onset:]) | c["sensor_hold"][onset:]
                 | c["contact_recovery"][onset:] | (c["phase"][onset:] == STOP))
        hit = np.flatnonzero(react)
        if hit.size:
            ttf = float(round(hit[0] * dt * 1000.0, 6))
        hit = np.flatnonzero(c["chatter_hold"][onset:])
        chatter_ttf = float(round(hit[0] * dt * 1000.0, 6)) if hit.size else None
    return jsonable({
        "invariant_violations": output_invariant_violations(c, tau_nm, tau0_nm, cfg.safety,
                                                            cfg.optimizer.rho_m),
        "sensor_hold_steps": ctrl.hold_steps,
        "contact_recoveries": ctrl.contact_recoveries,
        "faults_detected": detected,
        "faults": [str(f) for f in inj.specs] if inj is not None else [],
        "fault_onset_s": float(c["t_s"][onset]) if ttf is not None or (
            onset is not None and onset < c["t_s"].size) else None,
        "time_to_fallback_ms": ttf,
        "chatter_reaction_ms": chatter_ttf,
        "max_ood_ratio": sup.max_ood_ratio,
        "max_spread_n": sup.max_spread_n,
        "max_force_step_n": sup.max_force_step_n,
        "max_prediction_step_n": sup.max_prediction_step_n,
        "max_realised_error_n": sup.max_realised_error_n,
        **safety_net_metrics(c, ctrl, dt),
    })


def safety_net_metrics(c: dict[str, np.ndarray], ctrl: ForceTrackingController,
                       dt: float) -> dict[str, Any]:
    """How often the safety nets beyond the paper acted, and the chatter metrics.

    ``governor_steps``: periods the force ceiling bound the setpoint;
    ``speed_envelope_mps`` / ``speed_beyond_steps``: the model's speed envelope and the
    periods the measured speed was beyond it; ``speed_reaction_ms``: from the first
    such period (in force control) to the first fallback period at or after it;
    ``chatter_steps`` / ``chatter_fallback_steps``: periods the chatter detector was
    active / the residual was held at 0 for chatter; ``max_force_hf_rms_n`` /
    ``max_residual_flips_per_s``: its two metrics' largest values, and
    ``residual_flips_per_s`` / ``force_hf_rms_n`` the same over the whole line
    (sign changes of the residual increment per second; RMS of the force's second
    difference / sqrt 6, against the true contact force); ``tares_n``: the bias of
    each tare, ``f_bias_n`` the bias in use at the end; ``supervisor_limits``: the
    model-trust limits in force and where they came from (``envelope``: the
    checkpoint's training envelope; ``legacy``: z-score limits).
    """
    sup = ctrl.supervisor
    ch = sup.chatter
    seg = c["phase"] == LINE
    r = c["residual_m"][seg]
    dr = np.diff(r)
    sgn = np.sign(dr[dr != 0.0])
    line_s = max(int(seg.sum()) * dt, dt)
    flips = float((sgn[1:] * sgn[:-1] < 0).sum() / line_s) if sgn.size > 1 else 0.0
    d2 = np.diff(c["f_z_true_n"][seg], 2)
    hf = float(np.sqrt(np.mean(d2 * d2) / 6.0)) if d2.size else 0.0
    env = sup.speed_max_mps
    react = None
    if np.isfinite(env):
        beyond = np.flatnonzero((c["v_tan_mps"] > env) & c["in_contact"] & (c["phase"] >= 1))
        if beyond.size:
            fb = np.flatnonzero(c["fallback"][beyond[0]:])
            react = float(round(fb[0] * dt * 1000.0, 6)) if fb.size else None
    lim = sup.limits
    return {
        "governor_steps": ctrl.governor.governor_steps,
        "speed_envelope_mps": env if np.isfinite(env) else None,
        "speed_beyond_steps": sup.speed_steps,
        "speed_reaction_ms": react,
        "chatter_steps": ch.chatter_steps,
        "chatter_fallback_steps": sup.chatter_fallback_steps,
        "max_force_hf_rms_n": ch.max_force_hf_rms_n,
        "max_residual_flips_per_s": ch.max_residual_flips_per_s,
        "residual_flips_per_s": flips,
        "force_hf_rms_n": hf,
        "tares_n": list(ctrl.tares),
        "f_bias_n": ctrl.f_bias_n,
        "supervisor_limits": {"source": lim["source"], "spread_max_n": lim["spread_max_n"],
                              "implausible_n": lim["implausible_n"],
                              "error_n": lim["error_n"] if np.isfinite(lim["error_n"])
                              else None},
    }


def columns_digest(columns: dict) -> str:
    """SHA-256 over an episode's columns (names, dtypes and bytes): equal = bit-identical."""
    h = hashlib.sha256()
    for name in sorted(columns):
        a = np.ascontiguousarray(columns[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(a.tobytes())
    return h.hexdigest()
