"""One closed-loop episode in simulation: approach, settle, motion; metrics.

Timeline (1 ms steps):

    phase 0  approach  tip starts ``approach_height_m`` above the table, the z
                       setpoint descends until contact is confirmed
    phase 1  settle    DFC (+ residual) at the reference's initial value, ``settle_s``
    phase 2  motion    the position reference runs (line / static waypoint / sine)
                       with the force reference ``f(tau)``; RMSE is taken here
    phase 3  stop      only after a safety stop (force limit, workspace, or a sensor
                       fault outlasting its timeout): retract along the normal, then end

Safety: the controller's supervisor (``vaicam.control.supervisor``) vets every
measurement and the model's residual; the safety layer filters every torque and
checks the workspace and the force limit (on the force the supervisor vouches
for: the accepted reading, or a higher one confirmed by two periods).
After the episode the output invariants are checked on what was actually sent
and what the plant actually did (``invariant_violations``; 0 is the goal).

Faults (``faults=``, see ``vaicam.experiments.faults``) corrupt only the
controller's view of the plant (``pos``/``tw``/``f_meas`` below); the logged
positions and ``f_z_true_n`` are the truth, ``f_z_n`` is the reading the
controller used.

The loop below is the hot path: every column is preallocated for the longest
possible episode, noise is pre-drawn, and the per-step code allocates nothing
of its own (numpy.linalg's small temporaries inside the impedance law aside).
Without faults the injector costs one ``is None`` test per step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vaicam.config import VaicamConfig
from vaicam.control.force_controller import ForceTrackingController
from vaicam.control.impedance import CartesianImpedance
from vaicam.control.safety import SafetyLayer
from vaicam.errors import VaicamError
from vaicam.plant import panda_model as pm
from vaicam.plant.ik import solve_tip_ik
from vaicam.plant.plant import Plant
from vaicam.references import LineReference, SineForce, SineReference, StaticWaypoint

FLOAT_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "xdot_mps", "ydot_mps", "zdot_mps", "v_tan_mps",
                 "f_z_n", "f_z_true_n", "f_t_n", "f_ref_n", "z_ref_m", "x_f_m", "z_cmd_m",
                 "residual_m", "spread_n")
BOOL_COLUMNS = ("in_contact", "fallback", "tau_limit_hit")
#: Supervisor columns, stored after the schema's (kept out of BOOL_COLUMNS, whose
#: order other modules rely on).
SUPERVISOR_COLUMNS = ("sensor_hold", "contact_recovery", "fault_active")
SLIDING_MIN_SPEED_MPS = 0.005
STOP_STATUS = {"sensor_fault": "sensor_fault_stop"}


@dataclass
class EpisodeResult:
    columns: dict[str, np.ndarray]
    metrics: dict[str, Any]
    config: VaicamConfig
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class LoopContext:
    """The closed loop's objects, handed once to each loop hook before the first step.

    For controllers that need more than the measurements (``vaicam.control.bound``
    steps a copy of the plant ahead; ``vaicam.control.hybrid`` replaces the torque
    law in contact). The arrays are the loop's own (read them, do not write them);
    ``k`` is the current step index (set at the start of each step). A hook may set
    ``torque_law``: ``law(f_ref_n, tau_out)`` then computes the joint torque instead
    of the impedance law in phases 0-2 (phase 3, the retract, stays impedance), and
    the torque still passes the safety filter.
    """

    plant: Plant
    impedance: CartesianImpedance
    safety: SafetyLayer
    controller: ForceTrackingController
    pos_d: np.ndarray
    twist_d: np.ndarray
    rot_des: np.ndarray
    noise: np.ndarray
    pos: np.ndarray
    twist: np.ndarray
    k: int = 0
    torque_law: Any = None


def build_position_reference(cfg: VaicamConfig, motion: str = "line", **kw):
    """The episode's position reference from ``cfg.episode`` (or explicit ``kw``)."""
    e = cfg.episode
    if motion == "sine":
        return SineReference(e.line_x_m, e.line_y_center_m, kw["amplitude_m"], kw["freq_hz"],
                             kw["duration_s"])
    if motion == "static" or e.speed_mps == 0.0:
        return StaticWaypoint(kw.get("x_m", e.line_x_m), kw.get("y_m", e.line_y_center_m),
                              kw.get("duration_s", e.static_duration_s))
    return LineReference(e.line_x_m, e.line_y_center_m - e.length_m / 2, 0.0, 1.0,
                         e.length_m, e.speed_mps, e.accel_mps2)


def start_configuration(plant: Plant, x_m: float, y_m: float, z_m: float) -> tuple:
    """Joint angles with the tip at (x, y, z) pointing down, and the desired rotation.

    Solved afresh for every episode (a few ms): an episode must not depend on what
    ran before it in the same process, or datasets would depend on the worker count.
    """
    _, rot_down = plant.tip_pose(pm.HOME_Q)
    q_guess = pm.HOME_Q.copy()
    q_guess[0] = math.atan2(y_m, x_m)
    return solve_tip_ik(plant.model, np.array([x_m, y_m, z_m]), rot_down, q_guess), rot_down


def run_episode(cfg: VaicamConfig, position_ref=None, force_ref: SineForce | None = None,
                optimizer=None, layout=None, progress: bool = False,
                plant: Plant | None = None, faults=None, input_stats=None,
                loop_hooks=()) -> EpisodeResult:
    """Simulate one episode and return its per-step columns and metrics.

    Args:
        cfg: resolved configuration (``cfg.episode`` describes the default line).
        position_ref: a reference from :mod:`vaicam.references` (default: from cfg).
        force_ref: force reference (default: the sine of ``cfg.episode``).
        optimizer, layout: a residual optimizer and its model's state layout
            (ORACLE / VAICAM); None for the DFC.
        progress: show a progress bar (simulated seconds).
        plant: reuse an existing plant (same ``cfg.plant``) to skip model compilation.
        faults: fault specs to inject (strings such as ``"dropout:steps=20"`` or
            :class:`~vaicam.experiments.faults.FaultSpec`); None = nominal.
        input_stats: the model's training statistics for the supervisor's
            out-of-distribution check (default: from the optimizer's predictor).
        loop_hooks: callables ``hook(ctx: LoopContext)`` run once before the first step;
            the ``bound`` and ``hybrid`` controllers add theirs
            (:func:`vaicam.experiments.controllers.loop_extensions`).
    """
    inj = None
    if faults:
        from vaicam.experiments.faults import make_injector

        inj = make_injector(faults, cfg.plant.timestep_s, seed=cfg.episode.seed)
        for spec in inj.episode_level:      # ood_speed: the line itself changes
            if position_ref is not None:
                raise VaicamError(f"fault {spec} needs the episode's own line reference "
                                  "(no explicit position_ref)")
            from vaicam.config import override

            cfg = override(cfg, "episode", speed_mps=spec.params["speed"])
    e = cfg.episode
    pos_ref = position_ref if position_ref is not None else build_position_reference(cfg)
    f_ref_fn = force_ref if force_ref is not None else SineForce(
        e.force_mean_n, e.force_amp_n, e.force_freq_hz, e.force_phase_rad)
    if plant is None:
        plant = Plant(cfg.plant, seed=e.seed)
    x0, y0 = pos_ref.start()
    z_surface = cfg.plant.table_height_m + cfg.plant.tip_radius_m
    z0 = z_surface + cfg.dfc.approach_height_m
    q0, rot_des = start_configuration(plant, x0, y0, z0)
    plant.reset(q0, seed=e.seed)
    from vaicam.experiments.controllers import loop_extensions

    optimizer, layout, hooks = loop_extensions(cfg, optimizer, layout, loop_hooks)
    if inj is not None:
        optimizer = inj.bind(plant, optimizer)
    try:
        return _rollout(cfg, pos_ref, f_ref_fn, optimizer, layout, progress, plant, inj,
                        input_stats, q0, rot_des, x0, y0, z0, hooks)
    finally:
        if inj is not None:
            inj.finish()


def _rollout(cfg, pos_ref, f_ref_fn, optimizer, layout, progress, plant, inj, input_stats,
             q0, rot_des, x0, y0, z0, hooks=()) -> EpisodeResult:
    """The closed loop of :func:`run_episode` (hot path)."""
    dt = plant.dt
    e = cfg.episode
    imp = CartesianImpedance(cfg.impedance, pm.JOINT_DAMPING)
    imp.reset(q0)
    ctrl = ForceTrackingController(cfg, optimizer, layout, input_stats=input_stats)
    ctrl.reset(z0)
    if e.exploration_m > 0 and optimizer is None:
        ctrl.exploration = exploration_signal(cfg, n_steps_upper_bound(cfg, pos_ref, dt))
    safety = SafetyLayer(cfg.safety)
    safety.reset(plant.data.qfrc_bias[:7])
    tau0 = safety.last_tau.copy()

    approach_max_s = _approach_max_s(cfg)
    n_max = n_steps_upper_bound(cfg, pos_ref, dt)
    cols = {k: np.zeros(n_max) for k in FLOAT_COLUMNS}
    bcols = {k: np.zeros(n_max, dtype=bool) for k in (*BOOL_COLUMNS, *SUPERVISOR_COLUMNS)}
    phase = np.zeros(n_max, dtype=np.int8)
    tau_log = np.zeros((n_max, 7))
    noise = plant.noise_block(n_max)

    pos_d = np.array([x0, y0, z0])
    twist_d = np.zeros(6)
    p2 = np.zeros(2)
    v2 = np.zeros(2)
    tau = np.zeros(7)
    st = plant.state
    # The controller's view of the tip: the plant's own arrays, or the injector's copies.
    pos = inj.pos if inj is not None else st.tip_pos_m
    tw = inj.twist if inj is not None else st.tip_twist
    sup = ctrl.supervisor
    ctx = law = None
    if hooks:
        ctx = LoopContext(plant, imp, safety, ctrl, pos_d, twist_d, rot_des, noise, pos, tw)
        for hook in hooks:
            hook(ctx)
        law = ctx.torque_law
    status = "completed"
    ph = 0
    t_phase = 0.0  # time when the current phase began
    f_hold = f_ref_fn(0.0)
    retract_until = -1.0
    retract_s = RETRACT_S
    bar = _progress_bar(progress, n_max * dt)
    wall0 = time.perf_counter()

    # Bind the columns to locals: the loop below runs ~1e5-1e6 times.
    c_t, c_x, c_y, c_z = cols["t_s"], cols["x_m"], cols["y_m"], cols["z_m"]
    c_xd, c_yd, c_zd, c_v = cols["xdot_mps"], cols["ydot_mps"], cols["zdot_mps"], cols["v_tan_mps"]
    c_f, c_ft, c_fn, c_fr = cols["f_z_n"], cols["f_z_true_n"], cols["f_t_n"], cols["f_ref_n"]
    c_zr, c_xf, c_zc, c_r, c_sp = (cols["z_ref_m"], cols["x_f_m"], cols["z_cmd_m"],
                                   cols["residual_m"], cols["spread_n"])
    b_c, b_fb, b_lim = bcols["in_contact"], bcols["fallback"], bcols["tau_limit_hit"]
    b_hold, b_rec, b_fault = (bcols["sensor_hold"], bcols["contact_recovery"],
                              bcols["fault_active"])
    k = 0
    for k in range(n_max):  # noqa: B007 - k is used after the loop
        t = k * dt
        if ctx is not None:
            ctx.k = k
        plant.sense(noise[k])
        f_meas = st.f_z_n if inj is None else inj.apply(k, st)
        v_tan = math.hypot(tw[0], tw[1])
        # ---- phase logic and references
        if ph == 0:
            f_ref = f_hold
            if ctrl.in_contact_mode:
                ph, t_phase = 1, t
            if t > approach_max_s:
                raise VaicamError("no contact with the table during the approach; "
                                  "check plant.table_height_m and dfc.approach_height_m")
        if ph == 1:
            f_ref = f_hold
            if t - t_phase >= cfg.dfc.settle_s:
                ph, t_phase = 2, t
                if inj is not None:
                    inj.line_started(k)
        if ph == 2:
            tau_m = t - t_phase
            if tau_m > pos_ref.duration_s:
                break
            pos_ref.eval(tau_m, p2, v2)
            pos_d[0], pos_d[1] = p2[0], p2[1]
            twist_d[0], twist_d[1] = v2[0], v2[1]
            f_ref = f_ref_fn(tau_m)
        # ---- control (the supervisor inside ctrl vets the measurement), then the limits
        if ph == 3:
            f_ref = 0.0
            if t >= retract_until:
                break
            sup.check_measurement(pos[2], tw[2], v_tan, f_meas)  # keeps f_safe_n current
        else:
            z_cmd = ctrl.step(pos[2], tw[2], v_tan, f_meas, f_ref, y_m=pos[1])
            trip = safety.check_state(pos, sup.f_limit_n)  # see ForceTrackingController.f_limit_n
            if trip is None and sup.stop_reason is not None:
                trip = sup.stop_reason
            if trip is not None:
                status = STOP_STATUS.get(trip, f"{trip}_stop")
                ph = 3
                retract_until = t + retract_s
                pos_d[2] = sup.z_safe_m + cfg.safety.retract_m
                twist_d[:] = 0.0
            else:
                pos_d[2] = z_cmd
        if law is None or ph == 3:
            imp.torque(pos, st.tip_rot, tw, pos_d, rot_des, twist_d, st.q, st.qd,
                       st.jac, st.mass_matrix, st.bias_nm, tau, st.minv_jac_t)
        else:
            law(f_ref, tau)
        safety.filter(tau, tau)
        plant.actuate(tau)
        tau_log[k] = tau
        # ---- log (true state at the start of step k, command of step k)
        c_t[k] = t
        c_x[k], c_y[k], c_z[k] = st.tip_pos_m
        c_xd[k], c_yd[k], c_zd[k] = st.tip_twist[0], st.tip_twist[1], st.tip_twist[2]
        c_v[k] = v_tan if inj is None else math.hypot(st.tip_twist[0], st.tip_twist[1])
        c_f[k] = sup.f_safe_n
        c_ft[k] = st.f_z_true_n
        c_fn[k] = st.f_t_n
        c_fr[k] = f_ref
        c_zr[k] = ctrl.dfc.z_ref_m if ctrl.in_contact_mode else z0
        c_xf[k] = ctrl.x_f
        c_zc[k] = pos_d[2]
        c_r[k] = ctrl.residual
        c_sp[k] = ctrl.spread
        b_c[k] = st.in_contact
        b_fb[k] = ctrl.fallback
        b_lim[k] = safety.last_step_limited
        b_hold[k] = ctrl.hold
        b_rec[k] = ctrl.recovering
        phase[k] = ph
        if inj is not None:
            b_fault[k] = inj.active
        if bar is not None and k % 1000 == 0:
            bar.update(1000 * dt)
    else:
        k = n_max
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - wall0
    n = k
    out = {kk: v[:n].copy() for kk, v in cols.items()}
    out.update({kk: v[:n].copy() for kk, v in bcols.items()})
    out["phase"] = phase[:n].copy()
    metrics = episode_metrics(out, cfg, status, wall, safety, ctrl)
    metrics.update(supervisor_metrics(out, cfg, tau_log[:n], tau0, safety, ctrl, inj, dt))
    return EpisodeResult(out, metrics, cfg)


RETRACT_S = 0.3


def _approach_max_s(cfg: VaicamConfig) -> float:
    return cfg.dfc.approach_height_m / cfg.dfc.approach_speed_mps + 1.0


def n_steps_upper_bound(cfg: VaicamConfig, pos_ref, dt: float) -> int:
    """Longest possible episode in steps (approach timeout + settle + motion + retract)."""
    total = _approach_max_s(cfg) + cfg.dfc.settle_s + pos_ref.duration_s + RETRACT_S
    return int(math.ceil(total / dt)) + 2


def exploration_signal(cfg: VaicamConfig, n: int) -> np.ndarray:
    """Random piecewise-constant residual in [-b, b] with random hold times (data collection).

    The MA must learn how the next force responds to the commanded setpoint; with
    the DFC alone the setpoint is a slow function of the force, so the data would
    not show that response. Seeded by the episode seed (independent stream).
    """
    e = cfg.episode
    rng = np.random.default_rng([e.seed, 0xE7])
    lo, hi = (max(1, round(h / cfg.plant.timestep_s)) for h in e.exploration_hold_s)
    out = np.empty(n)
    k = 0
    while k < n:
        hold = int(rng.integers(lo, hi + 1))
        out[k:k + hold] = rng.uniform(-e.exploration_m, e.exploration_m)
        k += hold
    return out


def episode_metrics(c: dict[str, np.ndarray], cfg: VaicamConfig, status: str, wall_s: float,
                    safety: SafetyLayer, ctrl: ForceTrackingController) -> dict[str, Any]:
    """Metrics of one episode (RMSE over phase 2, the force-controlled motion segment)."""
    seg = c["phase"] == 2
    err = c["f_ref_n"][seg] - c["f_z_n"][seg]
    rmse = float(np.sqrt(np.mean(err**2))) if err.size else float("nan")
    sliding = seg & (c["v_tan_mps"] > SLIDING_MIN_SPEED_MPS) & (c["f_z_true_n"] > 1.0)
    # f_t / f_n from the noise-free F/T reading (tangential) and the contact normal force.
    ratio = c["f_t_n"][sliding] / np.maximum(c["f_z_true_n"][sliding], 1e-9)
    sc = safety.counters
    return _json_safe({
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
    from vaicam.control.supervisor import output_invariant_violations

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
                 | c["contact_recovery"][onset:] | (c["phase"][onset:] == 3))
        hit = np.flatnonzero(react)
        if hit.size:
            ttf = float(round(hit[0] * dt * 1000.0, 6))
    return _json_safe({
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


def _json_safe(d: dict[str, Any]) -> dict[str, Any]:
    """Non-finite floats become None (JSON has no NaN)."""
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _progress_bar(enabled: bool, total_s: float):
    if not enabled:
        return None
    import sys

    from tqdm import tqdm

    if not sys.stderr.isatty():
        return None
    return tqdm(total=round(total_s, 1), unit="sim s", desc="episode", leave=False,
                bar_format="{l_bar}{bar}| {n:.1f}/{total:.1f} sim s [{elapsed}<{remaining}]")
