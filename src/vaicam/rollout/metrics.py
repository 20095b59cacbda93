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
    period (at or after it) in which the residual was forced to 0, the command was
    held, the controller re-approached a lost surface, or the episode was stopping;
    None without a fault or without a reaction.
    """
    sup = ctrl.supervisor
    detected = dict(sup.faults_detected)
    sc = safety.counters
    if sc.force_limit_trips:
        detected["force_limit"] = sc.force_limit_trips
    if sc.workspace_trips:
        detected["workspace"] = sc.workspace_trips
    ttf = None
    onset = inj.onset_step if inj is not None else None
    if onset is not None and onset < c["t_s"].size:
        react = (c["fallback"][onset:] | c["sensor_hold"][onset:]
                 | c["contact_recovery"][onset:] | (c["phase"][onset:] == STOP))
        hit = np.flatnonzero(react)
        if hit.size:
            ttf = float(round(hit[0] * dt * 1000.0, 6))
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
        "max_ood_ratio": sup.max_ood_ratio,
        "max_spread_n": sup.max_spread_n,
        "max_force_step_n": sup.max_force_step_n,
        "max_prediction_step_n": sup.max_prediction_step_n,
    })


def columns_digest(columns: dict) -> str:
    """SHA-256 over an episode's columns (names, dtypes and bytes): equal = bit-identical."""
    h = hashlib.sha256()
    for name in sorted(columns):
        a = np.ascontiguousarray(columns[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(a.tobytes())
    return h.hexdigest()
