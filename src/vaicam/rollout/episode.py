"""One closed-loop episode in simulation: approach, settle, line; its record and metrics.

Timeline (1 ms periods; phases of :mod:`vaicam.control.phases`):

    APPROACH  tip starts ``approach_height_m`` above the table, the z setpoint
              descends until contact is confirmed
    SETTLE    DFC (+ residual) at the reference's initial value, ``settle_s``
    LINE      the position reference runs (line / static waypoint / sine) with the
              force reference ``f(tau)``; RMSE is taken here
    STOP      only after a safety stop (force limit, workspace, or a sensor fault
              outlasting its timeout): retract along the normal, then end

Each period: the plant senses; the injector (if any) corrupts the controller's
view; the phase clock sets the references; the control cycle
(:class:`~vaicam.control.cycle.ControlCycle`: supervisor, approach/DFC/residual,
force-limit and workspace checks, torque law, safety filter -- the same object a
robot runs) computes the torque; the plant actuates; the log records the period.

Safety: the controller's supervisor (``vaicam.control.supervisor``) vets every
measurement and the model's residual; the safety layer filters every torque and
checks the workspace and the force limit (on the force the supervisor vouches
for: the accepted reading, or a higher one confirmed by two periods).
After the episode the output invariants are checked on what was actually sent
and what the plant actually did (``invariant_violations``; 0 is the goal).

On the ``fci`` plant (``plant.hardware``) the torque reaches MuJoCo through the FCI's
command path (:mod:`vaicam.plant.fci`), in both loops; when the robot stops itself
(too many lost cycles in a row) the episode ends at once with status
``communication_constraints_violation`` (no retreat: the robot has stopped).

Faults (``faults=``, see :mod:`vaicam.rollout.faults`) corrupt only the
controller's view of the plant (``pos``/``tw``/``f_meas`` below); the logged
positions and ``f_z_true_n`` are the truth, ``f_z_n`` is the reading the
controller used.

The loop is the hot path: the log is preallocated for the longest possible episode,
noise is pre-drawn, and a period allocates nothing. A period without Python between
its laws (the DFC, ORACLE and VAICAM on their ensembles: no fault injection, no loop
hook, no plug-in) is one law call between MuJoCo's two half-steps
(:mod:`vaicam.rollout.loop`); the others call the same laws one by one with the Python
parts between them (``loop="staged"`` forces that path: the same numbers).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import mujoco
import numpy as np

from vaicam.config import VaicamConfig, default_config, override
from vaicam.control.builders import loop_extensions, supervised_config
from vaicam.control.cycle import ControlCycle, cycle_head, cycle_tail, cycle_torque
from vaicam.control.force_controller import (
    FC_LOST,
    FC_MODEL,
    ForceTrackingController,
    run_optimizer,
)
from vaicam.control.impedance import CartesianImpedance
from vaicam.control.phases import (
    FINISHED,
    LINE,
    LINE_STARTS,
    RETRACT_S,
    STOP,
    PhaseClock,
    approach_timeout_s,
)
from vaicam.control.safety import TRIPS, SafetyLayer
from vaicam.errors import VaicamError
from vaicam.plant import panda_model as pm
from vaicam.plant.ik import solve_tip_ik
from vaicam.plant.plant import Plant
from vaicam.plant.sensor import PL_S
from vaicam.progress import Progress
from vaicam.references import LineReference, SineForce, SineReference, StaticWaypoint
from vaicam.rollout import loop as L
from vaicam.rollout.faults import make_injector
from vaicam.rollout.log import LOG, log_columns, log_row, true_tangential_speed
from vaicam.rollout.metrics import episode_metrics, supervisor_metrics


@dataclass
class EpisodeResult:
    columns: dict[str, np.ndarray]
    metrics: dict[str, Any]
    config: VaicamConfig
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class LoopContext:
    """The closed loop's objects, handed once to each loop hook before the first step.

    For controllers that need more than the measurements (``vaicam.control.perfect``
    steps a copy of the plant ahead; ``vaicam.control.hybrid`` replaces the torque
    law in contact). The arrays are the loop's own (read them, do not write them);
    ``k`` is the current step index (set at the start of each step). A hook may set
    ``torque_law``: ``law(f_ref_n, tau_out)`` then computes the joint torque instead
    of the impedance law until a stop (the retract stays impedance), and the torque
    still passes the safety filter. A hook may set ``step_hook``: ``hook(k, phase)``
    is then called every period after the command (``pos_d`` holds this period's
    setpoint) and before the torque law; it must not change the loop (Experiment I
    measures the plant's one-step slope there, :mod:`vaicam.rollout.slope`).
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
    step_hook: Any = None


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


STOP_STATUS = {"sensor_fault": "sensor_fault_stop"}
#: The status of an episode in which the robot stopped itself (``fci`` plant: too many
#: lost cycles in a row, libfranka's reflex of that name).
ROBOT_ABORT = "communication_constraints_violation"
LOOPS = ("auto", "fused", "staged")


def run_episode(cfg: VaicamConfig, *, position_ref=None, force_ref: SineForce | None = None,
                optimizer=None, layout=None, progress: bool | str = False,
                plant: Plant | None = None, faults=None, input_stats=None,
                loop_hooks=(), loop: str = "auto") -> EpisodeResult:
    """Simulate one episode and return its per-step columns and metrics.

    Args:
        cfg: resolved configuration (``cfg.episode`` describes the default line).
        position_ref: a reference from :mod:`vaicam.references` (default: from cfg).
        force_ref: force reference (default: the sine of ``cfg.episode``).
        optimizer, layout: a residual optimizer and its model's state layout
            (ORACLE / VAICAM, a plug-in); None for the DFC.
        progress: show a progress bar (simulated seconds).
        plant: reuse an existing plant (same ``cfg.plant``) to skip model compilation.
        faults: fault specs to inject (strings such as ``"dropout:steps=20"`` or
            :class:`~vaicam.rollout.faults.FaultSpec`); None = nominal.
        input_stats: the model's training statistics for the supervisor's
            out-of-distribution check (default: from the optimizer's predictor).
        loop_hooks: callables ``hook(ctx: LoopContext)`` run once before the first step;
            the ``perfect`` and ``hybrid`` controllers add theirs
            (:func:`vaicam.control.builders.loop_extensions`).
        loop: ``"auto"`` (one law call per period where nothing in Python runs between
            the laws), ``"fused"`` (require it), ``"staged"`` (the laws one by one; the
            same numbers).
    """
    if loop not in LOOPS:
        raise VaicamError(f"loop must be one of {', '.join(LOOPS)}, got {loop!r}")
    cfg = supervised_config(cfg)      # the row's supervision (the paper's ORACLE: none)
    inj = None
    if faults:
        inj = make_injector(faults, cfg.plant.timestep_s, seed=cfg.episode.seed)
        cfg = _episode_level_faults(cfg, inj, position_ref, plant)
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
    optimizer, layout, hooks = loop_extensions(cfg, optimizer, layout, loop_hooks)
    if inj is not None:
        optimizer = inj.bind(plant, optimizer)
    cycle = ControlCycle(cfg, optimizer, layout, input_stats, pm.JOINT_DAMPING)
    cycle.reset(z0, q0, plant.data.qfrc_bias[:7])
    if e.exploration_m > 0 and optimizer is None:
        cycle.force.exploration = exploration_signal(cfg, n_steps_upper_bound(cfg, pos_ref,
                                                                               plant.dt))
    cycle.pos_d[:] = (x0, y0, z0)
    cycle.rot_des[:] = rot_des
    why = staged_because(optimizer, inj, hooks)
    if loop == "fused" and why is not None:
        raise VaicamError(f"this episode cannot run one law call per period: {why}")
    fused = loop != "staged" and why is None
    try:
        return _rollout(cfg, plant, cycle, pos_ref, f_ref_fn, inj, hooks, progress, fused)
    finally:
        if inj is not None:
            inj.finish()


def staged_because(optimizer, inj, hooks) -> str | None:
    """Why an episode's periods need Python between the laws (None: one law call)."""
    if inj is not None:
        return "fault injection (the injector corrupts the controller's view in Python)"
    if hooks:
        return "a loop hook (perfect, hybrid, or a caller's) runs in Python every period"
    if optimizer is not None and L.fused_optimizer(optimizer) is None:
        return (f"the residual source {type(optimizer).__name__} runs in Python (a plug-in, "
                "a Python predictor or a wrapper)")
    return None


def _episode_level_faults(cfg: VaicamConfig, inj, position_ref, plant) -> VaicamConfig:
    """Apply the faults that change the episode itself: ``ood_speed`` (the line's speed)
    and ``stiffness`` (the table's contact time constant / sqrt(scale))."""
    for spec in inj.episode_level:
        if spec.kind == "ood_speed":
            if position_ref is not None:
                raise VaicamError(f"fault {spec} needs the episode's own line reference "
                                  "(no explicit position_ref)")
            cfg = override(cfg, "episode", speed_mps=spec.params["speed"])
        else:
            if plant is not None or cfg.plant.surface != "default":
                raise VaicamError(f"fault {spec} needs the default surface and a plant "
                                  "built for the episode (no explicit plant)")
            tc = cfg.plant.contact_timeconst_s / math.sqrt(spec.params["scale"])
            cfg = override(cfg, "plant", contact_timeconst_s=tc)
    return cfg


def _bind_hooks(hooks, plant: Plant, cycle: ControlCycle, noise: np.ndarray, pos: np.ndarray,
                tw: np.ndarray) -> LoopContext | None:
    """Hand the loop's objects to each hook; a hook's torque law goes to the cycle."""
    if not hooks:
        return None
    ctx = LoopContext(plant, cycle.impedance, cycle.safety, cycle.force, cycle.pos_d,
                      cycle.twist_d, cycle.rot_des, noise, pos, tw)
    for hook in hooks:
        hook(ctx)
    cycle.torque_law = ctx.torque_law
    return ctx


def _rollout(cfg: VaicamConfig, plant: Plant, cycle: ControlCycle, pos_ref, f_ref_fn, inj,
             hooks, progress, fused: bool) -> EpisodeResult:
    """The closed loop of :func:`run_episode` and the episode's metrics."""
    dt = plant.dt
    tau0 = cycle.safety.last_tau.copy()
    n_max = n_steps_upper_bound(cfg, pos_ref, dt)
    noise = L.episode_noise(plant, n_max)     # F/T noise, the encoders', the lost cycles
    log = np.zeros((LOG.N, n_max))
    run = _loop_fused if fused else _loop_staged
    n, status, wall = run(cfg, plant, cycle, pos_ref, f_ref_fn, inj, hooks, progress, noise,
                          log)
    out, tau = log_columns(log, n)
    ctrl = cycle.force
    metrics = episode_metrics(out, cfg, status, wall, cycle.safety, ctrl)
    metrics.update(supervisor_metrics(out, cfg, tau, tau0, cycle.safety, ctrl, inj, dt))
    if plant.fci:                     # (the ideal plant's metrics stay the paper run's)
        metrics["lost_cycles"] = plant.lost_cycles
    return EpisodeResult(out, metrics, cfg)


def _references(clock, pos_ref, f_ref_fn, f_hold, p2, v2, pos_d, twist_d) -> float:
    """This period's references: the in-plane setpoint on the line, the force reference."""
    ph = clock.phase
    if ph == LINE:
        pos_ref.eval(clock.line_s, p2, v2)
        pos_d[0], pos_d[1] = p2[0], p2[1]
        twist_d[0], twist_d[1] = v2[0], v2[1]
        return f_ref_fn(clock.line_s)
    return 0.0 if ph == STOP else f_hold


def _loop_fused(cfg, plant: Plant, cycle: ControlCycle, pos_ref, f_ref_fn, inj, hooks,
                progress, noise: np.ndarray, log: np.ndarray) -> tuple[int, str, float]:
    """One law call per period between MuJoCo's half-steps (hot path)."""
    buf = L.LoopBuffers(plant, cycle)
    LI, D, W, P, S, pp, ps = buf.LI, buf.D, buf.W, cycle.P, cycle.S, plant.pp, plant.ps
    m, d, site = plant.model, plant.data, plant.tip_site
    jac, x = buf.jac, buf.x
    jp, jr = jac[:3], jac[3:]
    step1, step2, jac_site, solve_m = (mujoco.mj_step1, mujoco.mj_step2, mujoco.mj_jacSite,
                                       mujoco.mj_solveM)
    contact_force = L.contact_force_fn(plant)
    ctrl = cycle.force
    explore = ctrl.exploration if ctrl.exploration is not None else buf.no_explore
    model = L.fused_optimizer(ctrl.optimizer)
    period = L.period_dfc if model is None else L.period_model
    extra = () if model is None else model
    y_varies = plant.y_varies
    dt = plant.dt
    z0 = float(cycle.pos_d[2])
    clock = PhaseClock.for_episode(cfg, pos_ref.duration_s)
    p2, v2 = np.zeros(2), np.zeros(2)
    pos_d, twist_d = cycle.pos_d, cycle.twist_d
    fs = ctrl.s
    in_contact_slot = L.FC_S.mode
    f_hold = f_ref_fn(0.0)
    status = "completed"
    n_max = noise.shape[0]
    bar = _progress_bar(progress, n_max * dt)
    tip_y = buf.tip_pos[1:2]
    vy = ps[PL_S.twist + 1:PL_S.twist + 2]
    wall0 = time.perf_counter()
    k = 0
    for k in range(n_max):  # noqa: B007 - k is used after the loop
        t = k * dt
        if y_varies:
            plant.table_at(plant._y_next)      # the tip's y now, predicted one step ago
        step1(m, d)
        jac_site(m, d, jp, jr, site)
        solve_m(m, d, x, jac)
        if clock.advance(t, fs[in_contact_slot] == 1.0) == FINISHED:
            break
        f_ref = _references(clock, pos_ref, f_ref_fn, f_hold, p2, v2, pos_d, twist_d)
        trip = period(LI, D, W, P, S, pp, ps, noise, explore, log, k, t, f_ref, z0,
                      clock.phase, *extra)
        if trip:
            if trip < 0:
                L.bad_period(trip)
            if trip == L.FCI_ABORT:          # the robot stopped itself: the episode ends
                plant.aborted = True
                status = ROBOT_ABORT
                k += 1
                break
            status = STOP_STATUS.get(TRIPS[trip], f"{TRIPS[trip]}_stop")
            clock.stop(t)
        if y_varies:
            plant._y_next = tip_y[0] + vy[0] * dt
        step2(m, d)
        ps[PL_S.fn] = contact_force()
        if bar is not None and k % 1000 == 0:
            bar.update(1000 * dt)
    else:
        k = n_max
    if bar is not None:
        bar.close()
    return k, status, time.perf_counter() - wall0


def _loop_staged(cfg, plant: Plant, cycle: ControlCycle, pos_ref, f_ref_fn, inj, hooks,
                 progress, noise: np.ndarray, log: np.ndarray) -> tuple[int, str, float]:
    """The laws of a period one by one, with the Python parts between them: the fault
    injector, the optimizer or plug-in, the loop hooks (their torque law, their step hook)."""
    dt = plant.dt
    n_max = noise.shape[0]
    clock = PhaseClock.for_episode(cfg, pos_ref.duration_s)
    pos_d, twist_d = cycle.pos_d, cycle.twist_d
    p2, v2, tau = np.zeros(2), np.zeros(2), np.zeros(7)
    st = plant.state
    # The controller's view of the tip: the plant's own arrays, or the injector's copies.
    # (plant.encoder_model: the measured arrays; otherwise the same arrays as the true ones)
    pos = inj.pos if inj is not None else st.tip_pos_meas_m
    tw = inj.twist if inj is not None else st.tip_twist_meas
    ctx = _bind_hooks(hooks, plant, cycle, noise[:, 0], pos, tw)
    step_hook = ctx.step_hook if ctx is not None else None
    ctrl = cycle.force
    P, S, pp, ps = cycle.P, cycle.S, plant.pp, plant.ps
    explore = ctrl.exploration if ctrl.exploration is not None else np.zeros(1)
    state = ctrl.state
    enc = bool(pp[L.PL_P.encoder])
    lost_col = L.noise_columns(plant) - 1 if plant.fci else 0
    z0 = float(pos_d[2])
    status = "completed"
    f_hold = f_ref_fn(0.0)
    bar = _progress_bar(progress, n_max * dt)
    wall0 = time.perf_counter()
    k = 0
    for k in range(n_max):  # noqa: B007 - k is used after the loop
        t = k * dt
        if ctx is not None:
            ctx.k = k
        plant.sense(noise[k, 0], noise[k, 1:] if enc else None)
        f_meas = st.f_z_n if inj is None else inj.apply(k, st)
        v_tan = math.sqrt(tw[0] * tw[0] + tw[1] * tw[1])
        # ---- phase and references
        event = clock.advance(t, ctrl.in_contact_mode)
        if event == FINISHED:
            break
        if event == LINE_STARTS and inj is not None:
            inj.line_started(k)
        f_ref = _references(clock, pos_ref, f_ref_fn, f_hold, p2, v2, pos_d, twist_d)
        # ---- control (the supervisor vets the measurement), the limits, the torque
        code = cycle_head(P, S, pos, tw, v_tan, f_meas, f_ref, explore, state)
        if code == FC_MODEL:
            run_optimizer(ctrl.optimizer, ctrl.p, ctrl.s, state, float(pos[2]), float(tw[2]),
                          v_tan, float(pos[1]), f_ref)
        elif code == FC_LOST and ctrl.optimizer is not None:
            ctrl.optimizer.reset()
        trip = cycle_tail(P, S, code, pos)
        if trip:
            status = STOP_STATUS.get(TRIPS[trip], f"{TRIPS[trip]}_stop")
            clock.stop(t)
        if step_hook is not None:
            step_hook(k, clock.phase)
        if cycle.torque_law is None or cycle.S[L.CYC_S.stopped] != 0.0:
            cycle_torque(P, S, pos, st.tip_rot, tw, st.q, st.qd, st.jac, st.bias_nm,
                         st.minv_jac_t, tau)
        else:
            cycle.torque_law(f_ref, tau)
            cycle.safety.filter(tau, tau)
        plant.actuate(tau, noise[k, lost_col] if plant.fci else 0.0)
        # ---- log (true state at the start of step k, command of step k)
        v_log = v_tan if inj is None else true_tangential_speed(st)
        log_row(P, S, ps, log, k, t, st.tip_pos_meas_m, st.tip_twist_meas, v_log, f_ref, z0,
                clock.phase, inj is not None and inj.active, tau)
        if plant.aborted:                   # the robot stopped itself: the episode ends
            status = ROBOT_ABORT
            k += 1
            break
        if bar is not None and k % 1000 == 0:
            bar.update(1000 * dt)
    else:
        k = n_max
    if bar is not None:
        bar.close()
    return k, status, time.perf_counter() - wall0


def n_steps_upper_bound(cfg: VaicamConfig, pos_ref, dt: float) -> int:
    """Longest possible episode in steps (approach timeout + settle + motion + retract)."""
    total = approach_timeout_s(cfg) + cfg.dfc.settle_s + pos_ref.duration_s + RETRACT_S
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
    p0 = e.exploration_zero_prob      # sparse levels (data variant 'mixed'); 0: one draw less
    while k < n:
        hold = int(rng.integers(lo, hi + 1))
        level = rng.uniform(-e.exploration_m, e.exploration_m)
        out[k:k + hold] = 0.0 if p0 > 0 and rng.random() < p0 else level
        k += hold
    return out


def _progress_bar(enabled: bool | str, total_s: float) -> Progress | None:
    """Simulated seconds of the episode (a bar on a terminal, lines otherwise)."""
    if not enabled:
        return None
    return Progress(round(total_s, 1), "episode", "sim s", mode=enabled, bound=True)


def warm_up(models: bool = True) -> float:
    """Compile (the first time on a machine) or load from numba's cache the laws the
    loops use, by running two tiny episodes: the DFC, and (``models``) VAICAM on a tiny
    ensemble drawn by numpy (:func:`vaicam.ma.seeded.seeded_model`). Call it in a parent process before starting workers, so that they
    load instead of compiling. Returns the seconds it took (0 uncompiled)."""
    import vaicam.jit as jit

    if not jit.COMPILED:
        return 0.0
    t0 = time.perf_counter()
    cfg = override(default_config(), {"episode": {"speed_mps": 0.0, "static_duration_s": 0.005},
                                      "dfc": {"settle_s": 0.0, "approach_height_m": 0.0002}})
    plant = Plant(cfg.plant)
    run_episode(cfg, plant=plant)
    if models:
        from vaicam.control.optimizer import ResidualOptimizer
        from vaicam.ma.layouts import DMA
        from vaicam.ma.seeded import seeded_model

        opt = ResidualOptimizer(cfg.optimizer, seeded_model(DMA, hidden=(8, 8)).predictor())
        run_episode(override(cfg, "episode", controller="vaicam"), plant=plant, optimizer=opt,
                    layout=DMA)
    return time.perf_counter() - t0
