"""The closed loop's period as laws: between ``mj_step1`` and ``mj_step2``, one call.

    mj_step1; mj_jacSite -> jac; mj_solveM -> M^-1 J^T      (MuJoCo, into fixed buffers)
    PhaseClock.advance, the position and force references     (Python, vaicam.references)
    period_dfc / period_model:                                 (one law call)
        sense (+ encode)            the F/T read-out, the controller's view of the tip
        cycle_head                  supervisor, approach, DFC (vaicam.control.cycle)
        [opt_run, fc_model]         Algorithm 1 with the compiled ensemble (period_model)
        cycle_tail, cycle_torque    limits, stop, impedance law, safety filter
        [fci_command]               the FCI's command path (plant.hardware = "fci")
        friction, log_row           the friction force for mj_step2, the log column
    mj_step2; the contact normal force                          (MuJoCo)

These are compositions of the laws of the control and plant modules, in the order the
episode runs them one by one where a period needs Python between them (fault
injection, a plug-in or Python predictor, a loop hook: :mod:`vaicam.rollout.episode`),
so both give the same numbers.

The MuJoCo arrays reach the law as one float64 view ``D`` of the part of MjData's buffer
that holds them (offsets in ``LI``); the loop's own buffers (the Jacobian, ``M^-1 J^T``,
the torque, the model's state, mu along the path) are blocks of ``W``.
"""

from __future__ import annotations

import ctypes

import numpy as np

from vaicam.control.cycle import CYC_P, CYC_S, cycle_head, cycle_tail, cycle_torque
from vaicam.control.force_controller import (
    FC_LOST,
    FC_MODEL,
    FC_P,
    FC_S,
    FLAG_BLEED,
    FLAG_FALLBACK,
    FLAG_GOVERNOR,
    fc_model,
)
from vaicam.control.optimizer import (
    OPT_O,
    opt_reset,
    opt_run,
    opt_set_previous,
    opt_shift_previous,
)
from vaicam.jit import law, slots
from vaicam.plant.fci import FCI_P, FCI_S, fci_command
from vaicam.plant.sensor import PL_P, PL_S, encode, friction, norm2, sense
from vaicam.rollout.log import log_row

#: Offsets (into ``D``) and sizes of the loop (int64 vector ``LI``).
LI_ = slots("LI_", "qpos qvel ctrl bias xfrc com tip_pos tip_mat ft_mat ft_force ft_torque "
                   "encoder has_model n_state n_grid n_mu fci lost_col")
#: What a period law returns when the robot stopped itself (the ``fci`` plant's
#: ``communication_constraints_violation``): not a trip of the controller's.
FCI_ABORT = 100
#: The loop's work vector ``W``: the Jacobian, ``(M^-1 J^T)^T``, the torque, the model's
#: state, then (``n_mu``) mu along the path.
LW = slots("LW", "jac:42 x:42 tau:7 state:16 mu")


@law
def period_begin(LI, D, W, P, S, pp, ps, noise, k, f_ref, explore):
    """The F/T read-out and the controller's head: returns the ``FC_*`` / ``CY_STOPPED``
    code of :func:`~vaicam.control.cycle.cycle_head` (the model's state in ``W``)."""
    jac = W[LW.jac:LW.jac + 42].reshape((6, 7))
    qpos = D[LI[LI_.qpos]:LI[LI_.qpos] + 7]
    qvel = D[LI[LI_.qvel]:LI[LI_.qvel] + 7]
    tip = D[LI[LI_.tip_pos]:LI[LI_.tip_pos] + 3]
    ft_rot = D[LI[LI_.ft_mat]:LI[LI_.ft_mat] + 9].reshape((3, 3))
    f = sense(pp, ps, jac, qvel, ft_rot, D[LI[LI_.ft_force]:LI[LI_.ft_force] + 3],
              D[LI[LI_.ft_torque]:LI[LI_.ft_torque] + 3], noise[k, 0])
    if LI[LI_.encoder] != 0:
        encode(pp, ps, qpos, jac, tip, noise[k, 1:8])
        pos = ps[PL_S.pos_meas:PL_S.pos_meas + 3]
        tw = ps[PL_S.twist_meas:PL_S.twist_meas + 6]
    else:
        pos = tip
        tw = ps[PL_S.twist:PL_S.twist + 6]
    v = norm2(tw[0], tw[1])
    state = W[LW.state:LW.state + LI[LI_.n_state]]
    return cycle_head(P, S, pos, tw, v, f, f_ref, explore, state)


@law
def period_end(LI, D, W, P, S, pp, ps, noise, code, log, k, t, f_ref, z_start, phase):
    """The rest of the period after the controller's head (and the optimizer): the stop
    decision, the torque into MjData's ``ctrl`` (on the ``fci`` plant through the FCI's
    command path, ``noise[k, lost_col]`` this period's lost flag), the friction force
    into its ``xfrc_applied``, the log column ``k``; returns the trip code, or
    :data:`FCI_ABORT` when the robot stopped itself."""
    jac = W[LW.jac:LW.jac + 42].reshape((6, 7))
    x = W[LW.x:LW.x + 42].reshape((6, 7))
    tau = W[LW.tau:LW.tau + 7]
    qpos = D[LI[LI_.qpos]:LI[LI_.qpos] + 7]
    qvel = D[LI[LI_.qvel]:LI[LI_.qvel] + 7]
    tip = D[LI[LI_.tip_pos]:LI[LI_.tip_pos] + 3]
    rot = D[LI[LI_.tip_mat]:LI[LI_.tip_mat] + 9].reshape((3, 3))
    if LI[LI_.encoder] != 0:
        pos = ps[PL_S.pos_meas:PL_S.pos_meas + 3]
        tw = ps[PL_S.twist_meas:PL_S.twist_meas + 6]
    else:
        pos = tip
        tw = ps[PL_S.twist:PL_S.twist + 6]
    trip = cycle_tail(P, S, code, pos)
    cycle_torque(P, S, pos, rot, tw, qpos, qvel, jac, D[LI[LI_.bias]:LI[LI_.bias] + 7], x, tau)
    ctrl = D[LI[LI_.ctrl]:LI[LI_.ctrl] + 7]
    if LI[LI_.fci] != 0:
        if fci_command(pp[PL_P.fci:PL_P.fci + FCI_P.N], ps[PL_S.fci:PL_S.fci + FCI_S.N], tau,
                       ctrl, noise[k, LI[LI_.lost_col]]) != 0 and trip == 0:
            trip = FCI_ABORT
    else:
        for i in range(7):
            ctrl[i] = tau[i]
    friction(pp, ps, tip, ps[PL_S.twist:PL_S.twist + 6], D[LI[LI_.com]:LI[LI_.com] + 3],
             D[LI[LI_.xfrc]:LI[LI_.xfrc] + 6], W[LW.mu:LW.mu + LI[LI_.n_mu]])
    log_row(P, S, ps, log, k, t, pos, tw, norm2(tw[0], tw[1]), f_ref, z_start, phase, False,
            tau)
    return trip


@law
def period_model(LI, D, W, P, S, pp, ps, noise, explore, log, k, t, f_ref, z_start, phase, O,
                 I, z, mean, spread, herr, aerr, EI, EW, EM, X):
    """One ORACLE / VAICAM period with the optimizer and its ensemble inside the law:
    :func:`period_begin`, Algorithm 1 (:func:`~vaicam.control.optimizer.opt_run`), the
    supervisor's trust check and the optimizer calls it asks for, :func:`period_end`;
    returns the trip code (-1: a non-finite setpoint where the optimizer needs one)."""
    code = period_begin(LI, D, W, P, S, pp, ps, noise, k, f_ref, explore)
    fp = P[CYC_P.fc:CYC_P.fc + FC_P.N]
    fs = S[CYC_S.fc:CYC_S.fc + FC_S.N]
    if code == FC_MODEL:
        pos, tw = _view(LI, D, ps)
        ref = fs[FC_S.ref_m] if fp[FC_P.increment] != 0.0 else 0.0
        state = W[LW.state:LW.state + LI[LI_.n_state]]
        r = opt_run(O, I, z, mean, spread, herr, aerr, EI, EW, EM, X, state, ref,
                    fs[FC_S.x_fp], f_ref)
        flags = fc_model(fp, fs, pos[2], tw[2], norm2(tw[0], tw[1]), pos[1], r,
                         O[OPT_O.ok] != 0.0, O[OPT_O.spread], O[OPT_O.f_hat],
                         O[OPT_O.f_hat0])
        if flags & FLAG_FALLBACK:
            if not opt_set_previous(O, 0.0, fs[FC_S.opt_x], True):
                return -1
        if flags & FLAG_BLEED:
            opt_shift_previous(O, -fs[FC_S.bleed_b])
        if flags & FLAG_GOVERNOR:
            if not opt_set_previous(O, fs[FC_S.gov_r], fs[FC_S.gov_x], True):
                return -1
    elif code == FC_LOST:
        opt_reset(O)
    return period_end(LI, D, W, P, S, pp, ps, noise, code, log, k, t, f_ref, z_start, phase)


@law(inline=True)
def _view(LI, D, ps):
    """The controller's view of the tip: the encoder model's, or MjData's own."""
    if LI[LI_.encoder] != 0:
        return ps[PL_S.pos_meas:PL_S.pos_meas + 3], ps[PL_S.twist_meas:PL_S.twist_meas + 6]
    return D[LI[LI_.tip_pos]:LI[LI_.tip_pos] + 3], ps[PL_S.twist:PL_S.twist + 6]


@law
def period_dfc(LI, D, W, P, S, pp, ps, noise, explore, log, k, t, f_ref, z_start, phase):
    """One period without an optimizer (the DFC, data collection): :func:`period_begin`,
    :func:`period_end`; returns the trip code."""
    code = period_begin(LI, D, W, P, S, pp, ps, noise, k, f_ref, explore)
    return period_end(LI, D, W, P, S, pp, ps, noise, code, log, k, t, f_ref, z_start, phase)


def mjdata_view(data, fields: dict[str, np.ndarray]) -> tuple[np.ndarray, dict[str, int]]:
    """One float64 array over the part of MjData's buffer that holds ``fields`` (numpy
    views of MjData, all float64) and each field's offset in it. The view shares the
    memory of ``data`` (keep ``data`` alive while it is used)."""
    addrs = {k: v.ctypes.data for k, v in fields.items()}
    for k, v in fields.items():
        if v.dtype != np.float64 or not v.flags.c_contiguous:
            raise ValueError(f"MjData field {k} is not a contiguous float64 array")
    base = min(addrs.values())
    end = max(addrs[k] + fields[k].nbytes for k in fields)
    n = (end - base) // 8
    buf = (ctypes.c_double * n).from_address(base)
    view = np.ctypeslib.as_array(buf)
    return view, {k: (a - base) // 8 for k, a in addrs.items()}


__all__ = ["CYC_P", "CYC_S", "FCI_ABORT", "FC_LOST", "FC_MODEL", "FC_P", "FC_S", "FLAG_BLEED",
           "FLAG_FALLBACK", "FLAG_GOVERNOR", "LI_", "LW", "PL_P", "fc_model", "mjdata_view",
           "period_begin", "period_dfc", "period_end"]


class LoopBuffers:
    """The arrays :func:`period_dfc` / ``period_model`` take for one episode: ``LI``
    (offsets into ``D`` and sizes), ``D`` (the MjData view), ``W`` (the loop's work:
    ``jac`` and ``x`` are its blocks, filled by MuJoCo in the loop)."""

    def __init__(self, plant, cycle) -> None:
        d, m = plant.data, plant.model
        if m.nv != 7:
            raise ValueError("the loop reads the 7-DoF arm's Jacobian in place (nv must be 7)")
        fields = {"qpos": d.qpos[:7], "qvel": d.qvel[:7], "ctrl": d.ctrl[:7],
                  "bias": d.qfrc_bias[:7], "xfrc": d.xfrc_applied[plant.tool_body],
                  "com": d.xipos[plant.tool_body], "tip_pos": d.site_xpos[plant.tip_site],
                  "tip_mat": d.site_xmat[plant.tip_site], "ft_mat": d.site_xmat[plant.ft_site],
                  "ft_force": d.sensordata[plant._ft_force_adr],
                  "ft_torque": d.sensordata[plant._ft_torque_adr]}
        self._data = d                          # D shares its memory
        self.D, off = mjdata_view(d, fields)
        self.LI = LI = np.zeros(LI_.N, dtype=np.int64)
        for name, o in off.items():
            LI[getattr(LI_, name)] = o
        LI[LI_.encoder] = 1 if plant.pp[PL_P.encoder] else 0
        LI[LI_.fci] = 1 if plant.fci else 0
        LI[LI_.lost_col] = noise_columns(plant) - 1
        layout = cycle.force.layout
        LI[LI_.n_state] = layout.n_state if layout is not None else 1
        if LI[LI_.n_state] > 16:
            raise ValueError("the loop holds model states of at most 16 columns")
        mu = plant.mu_profile
        LI[LI_.n_mu] = mu.size
        self.W = np.zeros(LW.N + mu.size)
        self.W[LW.mu:LW.mu + mu.size] = mu
        self.jac = self.W[LW.jac:LW.jac + 42].reshape(6, 7)
        self.x = self.W[LW.x:LW.x + 42].reshape(6, 7)
        self.tip_pos = self.D[off["tip_pos"]:off["tip_pos"] + 3]
        self.no_explore = np.zeros(1)


def noise_columns(plant) -> int:
    """Columns of an episode's pre-drawn randomness: the F/T noise, the encoders' 7 (with
    the encoder model), the lost-cycle flags (on the ``fci`` plant)."""
    return 1 + (7 if plant.pp[PL_P.encoder] else 0) + (1 if plant.fci else 0)


def episode_noise(plant, n: int) -> np.ndarray:
    """The episode's pre-drawn randomness, ``n`` periods x :func:`noise_columns`."""
    enc = bool(plant.pp[PL_P.encoder])
    noise = np.zeros((n, noise_columns(plant)))
    noise[:, 0] = plant.noise_block(n)
    if enc:
        noise[:, 1:8] = plant.encoder_noise_block(n)
    if plant.fci:
        noise[:, -1] = plant.lost_block(n)
    return noise


def fused_optimizer(opt):
    """The extra arguments of :func:`period_model` when ``opt``'s step can run inside the
    period's law (Algorithm 1 on the trained ensemble, nothing replaced on the objects),
    else None (its step runs in Python between the laws: the same numbers)."""
    from vaicam.control.optimizer import ResidualOptimizer
    from vaicam.ma.predictor import FastEnsemblePredictor

    if opt is None or not isinstance(opt, ResidualOptimizer):
        return None
    if not opt.fusable or "step" in vars(opt) or "_evaluate" in vars(opt) or \
            type(opt).step is not ResidualOptimizer.step:
        return None
    pred = opt.predictor
    if type(pred) is not FastEnsemblePredictor or "predict_force" in vars(pred) or \
            opt._predict != pred.predict_force:
        return None
    pk = pred.weights
    if pk.X.shape[0] < opt._n:
        return None
    return (opt.O, opt.I, opt._z, opt._mean, opt._spread, opt._herr, opt._aerr, pk.EI, pk.EW,
            pk.EM, pk.X)


def contact_force_fn(plant):
    """``Plant._contact_normal_force`` as a closure; without the per-contact geom test
    (``d.contact[i]``, ~0.6 us) when only the tip and the table can collide (every
    contact is then a tip contact: the same sum in the same order)."""
    import mujoco

    m, d = plant.model, plant.data
    colliding = {int(g) for g in
                 np.flatnonzero((m.geom_contype != 0) | (m.geom_conaffinity != 0))}
    if m.npair or m.nflex or not colliding <= {plant.tip_geom, plant.table_geom}:
        return plant._contact_normal_force
    cf = plant._cforce
    force = mujoco.mj_contactForce

    def tip_table_force() -> float:
        total = 0.0
        for i in range(d.ncon):
            force(m, d, i, cf)
            total += cf[0]
        return total

    return tip_table_force


def bad_period(code: int) -> None:
    """A period law's negative return: a call the Python optimizer would have refused."""
    raise ValueError("x_c_prev_m must be finite (a fallback or the force ceiling with a "
                     "non-finite DFC setpoint)")
