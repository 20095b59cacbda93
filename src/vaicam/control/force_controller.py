"""The normal-direction controller: approach, contact detection, DFC and the residual.

This object is the hardware-agnostic part of the loop. Each cycle it takes what
a robot driver provides (tip height and velocity, tangential speed, measured
normal force, force reference) and returns the z setpoint for the impedance
controller:

    approach:  z_cmd descends at ``approach_speed_mps`` until f_z > threshold
               for ``contact_confirm_s``;
    contact:   x_f = DFC(f_ref, f_z)                                  (eq. DFC)
               r*  = argmin_r L(r) over [-rho, rho]  (ORACLE / VAICAM, Algorithm 1)
               z_cmd = x_f + r*

Safety on this path (:class:`~vaicam.control.supervisor.Supervisor`, one per
controller): a measurement the supervisor rejects (non-finite, frozen, or a
physically impossible jump) holds the last command (``hold``) and is not fed to
the DFC or the model; a sensor fault outlasting its timeout sets
``stop_reason``. The residual is bounded by construction, re-checked, and
replaced by 0 (plain DFC, ``fallback``) whenever the optimizer reports a
non-finite model output or the supervisor does not trust the model (input out
of the training distribution, members disagreeing, an implausible prediction),
until the model has been trustworthy again for a hold time, and whenever the
residual loop chatters (:mod:`vaicam.control.chatter`).

Force ceiling (:class:`~vaicam.control.governor.ForceGovernor`): near the force
limit the setpoint may not move further into the surface; the DFC output and the
residual are held to a floor derived from the measured one-step slope.

Sensor tare and bias (as on real robots): the controller zeroes the F/T bias in
free space over the first ``tare_s`` of each task's approach (the mean reading, applied
when it is at least ``tare_min_n``; beyond ``tare_max_n`` the sensor is broken:
``tare_out_of_range``, stop). Contact is confirmed only after the tare. Every
reading is used minus the bias (``f_bias_n``). In contact, a reading of force
while the tip has lifted ``contact_drop_m`` above the height where it touched
(for ``ood_confirm_s``) can only be a bias: ``force_bias`` is flagged and the
sensor re-tared on the spot (the tip is in free space). A bias that makes the
sensor read *low* is not observable this way (the tip cannot go into the table);
the next tare shows it (``tare_change_n``).
"""

from __future__ import annotations

import math

import numpy as np

from vaicam.config import VaicamConfig
from vaicam.control.adaptive import (
    ADA_P,
    ADA_S,
    ada_contact,
    ada_observe,
    ada_reset,
    adaptive_params,
    adaptive_step,
)
from vaicam.control.chatter import CH_S
from vaicam.control.dfc import (
    DFC_P,
    DFC_S,
    DirectForceController,
    dfc_config_for,
    dfc_reset,
    dfc_step,
)
from vaicam.control.governor import GOV_P, ForceGovernor, governor_apply
from vaicam.control.supervisor import (
    K_CONTACT_LOST,
    K_FORCE_BIAS,
    K_LIFT_OFF,
    K_TARE_APPLIED,
    K_TARE_OUT,
    M_CHATTER,
    SUP_P,
    SUP_S,
    InputStats,
    Supervisor,
    check_measurement,
    check_model,
    contact_started,
    detect,
    expect,
    input_stats_of,
    observe,
    period_start,
    shift_reading,
)
from vaicam.jit import law, slots
from vaicam.ma.layouts import StateLayout

APPROACH, CONTACT = 0, 1
#: Tares recorded per task (more are counted, not recorded).
TARE_MAX = 32
#: What :func:`fc_head` leaves for the caller.
FC_DONE = 0        # the z setpoint of the period is in s[FC_S.z_cmd]
FC_MODEL = 1       # x_f in s[FC_S.x_fp], the model's state filled: run the optimizer
FC_LOST = 2        # contact lost: the caller resets the optimizer
#: Flags of :func:`fc_model` / :func:`fc_finish`: the optimizer calls the caller makes
#: (in this order).
FLAG_FALLBACK = 1  # optimizer.set_previous(0.0, s[FC_S.opt_x])
FLAG_BLEED = 2     # optimizer.shift_previous(-s[FC_S.bleed_b])
FLAG_GOVERNOR = 4  # optimizer.set_previous(s[FC_S.gov_r], s[FC_S.gov_x])

FC_P = slots("FC_P", f"dt thr approach_speed confirm drop lost tare_steps tare_min tare_max "
                     f"bias_confirm lift explore has_opt n_state z_slot zd_slot v_slot y_slot "
                     f"dzp_slot dfp_slot increment history bleed_gain bleed_min bleed_max "
                     f"ada:{ADA_P.N} dfc:{DFC_P.N} gov:{GOV_P.N} sup:{SUP_P.N}")
FC_S = slots("FC_S", f"mode z_cmd x_f residual spread fallback hold recovering "
                     f"contact_recoveries z_contact above measurement_faults hold_steps "
                     f"fallback_steps k_contact bled f_bias tare_left tare_sum tare_applied "
                     f"tare_change bias_run lift_run z_touch governor_steps n_tares "
                     f"tares:{TARE_MAX} z_prev dz_last f_last f_cur x_fp opt_x bleed_b gov_r "
                     f"gov_x ref_m gov_out:2 ada:{ADA_S.N} dfc:{DFC_S.N} sup:{SUP_S.N}")


@law(inline=True)
def _sup(p, s):
    return p[FC_P.sup:FC_P.sup + SUP_P.N], s[FC_S.sup:FC_S.sup + SUP_S.N]


@law
def apply_tare(p, s, b):
    """Add ``b`` [N] to the bias (when it matters) and record the tare."""
    sp, ss = _sup(p, s)
    s[FC_S.tare_applied] = 0.0
    if abs(s[FC_S.f_bias] + b) > p[FC_P.tare_max]:
        detect(ss, K_TARE_OUT)
        ss[SUP_S.stop] = 1.0                 # stop_reason = stop_reason or "sensor_fault"
        return
    n = int(s[FC_S.n_tares])
    if n < TARE_MAX:
        s[FC_S.tares + n] = s[FC_S.f_bias] + b
    s[FC_S.n_tares] = n + 1
    s[FC_S.tare_change] = b
    if abs(b) >= p[FC_P.tare_min]:
        s[FC_S.f_bias] += b
        s[FC_S.tare_applied] = b
        shift_reading(ss, -b)
        detect(ss, K_TARE_APPLIED)


@law
def contact_lost(p, s, z, kind):
    """The surface went away (no force, tip below where it touched; ``kind`` K_CONTACT_LOST)
    or the tip left it (``K_LIFT_OFF``): re-approach from the tip (the caller resets the
    optimizer). Without it the DFC integrator keeps lowering the setpoint into the void
    and the tip hits the surface it finds hard (measured: 195 N after a 5 mm drop)."""
    sp, ss = _sup(p, s)
    s[FC_S.mode] = APPROACH
    s[FC_S.recovering] = 1.0
    s[FC_S.contact_recoveries] += 1.0
    s[FC_S.lift_run] = 0.0
    detect(ss, kind)
    s[FC_S.above] = 0.0
    s[FC_S.z_cmd] = z
    s[FC_S.x_f] = z
    s[FC_S.residual] = 0.0
    s[FC_S.fallback] = 0.0


@law
def surface_check(p, s, z, f):
    """Where the tip is against the surface it touched (force control only); returns the
    reading to use, or NaN after a loss of contact (the caller re-approaches).

    * force, tip near the touch height: in contact (the usual case);
    * force, tip ``contact_drop_m`` above the touch height for ``ood_confirm_s``: the
      reading is a sensor bias (``force_bias``): re-tare on the spot, return 0;
    * no force, tip ``contact_drop_m`` below where it last touched: the surface is
      gone (``contact_lost``);
    * no force, tip ``contact_drop_m`` above the touch height for ``ood_confirm_s``:
      the tip has left the surface (``lift_off``): re-approach from where it is, so
      that it lands at the approach speed instead of falling onto the table with the
      DFC wound up in the air (measured: 74-116 N impacts).
    """
    if f >= p[FC_P.thr]:
        s[FC_S.lift_run] = 0.0
        if z <= s[FC_S.z_touch] + p[FC_P.lift]:
            s[FC_S.bias_run] = 0.0
            s[FC_S.z_contact] = z
            return f
        s[FC_S.bias_run] += 1.0
        if s[FC_S.bias_run] >= p[FC_P.bias_confirm]:
            s[FC_S.bias_run] = 0.0
            sp, ss = _sup(p, s)
            detect(ss, K_FORCE_BIAS)
            apply_tare(p, s, f)
            return 0.0                        # re-tared: this reading is the bias
        return f
    s[FC_S.bias_run] = 0.0
    if f < p[FC_P.lost]:
        if z < s[FC_S.z_contact] - p[FC_P.drop]:
            contact_lost(p, s, z, K_CONTACT_LOST)
            return math.nan
        if z > s[FC_S.z_touch] + p[FC_P.lift]:
            s[FC_S.lift_run] += 1.0
            if s[FC_S.lift_run] >= p[FC_P.bias_confirm]:
                contact_lost(p, s, z, K_LIFT_OFF)
                return math.nan
            return f
    s[FC_S.lift_run] = 0.0
    return f


@law
def approach(p, s, z, f):
    """The approach: the setpoint descends until the force exceeds the threshold for
    ``contact_confirm_s`` (after the tare of the first ``tare_s`` of a task)."""
    if s[FC_S.tare_left] > 0.0:               # contact counts only after the tare
        s[FC_S.tare_applied] = 0.0
        s[FC_S.tare_sum] += f
        s[FC_S.tare_left] -= 1.0
        if s[FC_S.tare_left] > 0.0:
            f = 0.0
        else:
            apply_tare(p, s, s[FC_S.tare_sum] / p[FC_P.tare_steps])
            f = f - s[FC_S.tare_applied]
    # A re-approach touches down near where the tip touched before: force read higher
    # up is no contact (a drifting sensor must not start the DFC in the air).
    if f > p[FC_P.thr] and not z > s[FC_S.z_touch] + p[FC_P.lift]:
        s[FC_S.above] += 1.0
    else:
        s[FC_S.above] = 0.0
    if s[FC_S.above] >= p[FC_P.confirm]:
        s[FC_S.mode] = CONTACT
        s[FC_S.recovering] = 0.0
        s[FC_S.z_contact] = z
        s[FC_S.z_touch] = z
        dfc_reset(s[FC_S.dfc:FC_S.dfc + DFC_S.N], s[FC_S.z_cmd])
        ada_contact(p[FC_P.ada:FC_P.ada + ADA_P.N], s[FC_S.ada:FC_S.ada + ADA_S.N])
        s[FC_S.bled] = 0.0
        contact_started(s[FC_S.sup:FC_S.sup + SUP_S.N])
        return
    s[FC_S.z_cmd] -= p[FC_P.approach_speed] * p[FC_P.dt]
    s[FC_S.x_f] = s[FC_S.z_cmd]


@law
def fill_state(p, s, state, z, zd, v, y, f, f_last):
    """The model's state in its layout's order (z, zdot, v, y, the Markov history, f_z)
    and, for the Markov layouts, the history the supervisor checks and the reference of
    the candidates' increment (the command applied last period)."""
    i = int(p[FC_P.z_slot])
    if i >= 0:
        state[i] = z
    i = int(p[FC_P.zd_slot])
    if i >= 0:
        state[i] = zd
    i = int(p[FC_P.v_slot])
    if i >= 0:
        state[i] = v
    i = int(p[FC_P.y_slot])
    if i >= 0:
        state[i] = y
    state[int(p[FC_P.n_state]) - 1] = f
    if p[FC_P.history] != 0.0:
        df = f - f_last if math.isfinite(f_last) else 0.0
        i = int(p[FC_P.dzp_slot])
        if i >= 0:
            state[i] = s[FC_S.dz_last]
        i = int(p[FC_P.dfp_slot])
        if i >= 0:
            state[i] = df
        s[FC_S.ref_m] = s[FC_S.z_cmd]
        ss = s[FC_S.sup:FC_S.sup + SUP_S.N]
        ss[SUP_S.hist_on] = 1.0
        ss[SUP_S.h_dz_prev] = s[FC_S.dz_last]
        ss[SUP_S.h_df_prev] = df
        ss[SUP_S.h_z_prev] = s[FC_S.z_cmd]


@law
def fc_head(p, s, z, zd, v, f, f_ref, y, explore, state):
    """:meth:`ForceTrackingController.step` up to the optimizer (returns ``FC_*``).

    Without an optimizer the whole step: the tare, the approach, the surface checks
    (contact loss, lift-off, sensor bias), the DFC, the exploration residual
    (``explore``, when ``p[explore]``), the force ceiling, the chatter detector. With
    one: after the DFC step ``x_f`` goes to ``s[x_fp]``, the model's state into
    ``state``, and it returns ``FC_MODEL``; :func:`fc_model` finishes the step with the
    optimizer's answer."""
    sp, ss = _sup(p, s)
    period_start(ss)
    s[FC_S.z_prev] = s[FC_S.z_cmd]
    f = f - s[FC_S.f_bias]                    # the tare (NaN stays NaN)
    s[FC_S.f_cur] = f
    if not check_measurement(sp, ss, z, zd, v, f):
        s[FC_S.hold] = 1.0
        s[FC_S.hold_steps] += 1.0
        s[FC_S.measurement_faults] += 1.0
        return FC_DONE                        # hold the last safe command
    s[FC_S.hold] = 0.0
    f_last = s[FC_S.f_last]
    s[FC_S.f_last] = f
    ada = p[FC_P.ada + ADA_P.on] != 0.0      # the adaptive DFC (dfc_adaptive)
    if s[FC_S.mode] == APPROACH:
        if ada:
            ada_observe(p[FC_P.ada:FC_P.ada + ADA_P.N], s[FC_S.ada:FC_S.ada + ADA_S.N],
                        z, zd, f)
        approach(p, s, z, f)
        return FC_DONE
    f = surface_check(p, s, z, f)
    if f != f:                                # the surface is gone or left: re-approach
        return FC_LOST
    s[FC_S.f_cur] = f
    if ada:
        x_f = adaptive_step(p[FC_P.ada:FC_P.ada + ADA_P.N], s[FC_S.ada:FC_S.ada + ADA_S.N],
                            p[FC_P.dfc:FC_P.dfc + DFC_P.N], s[FC_S.dfc:FC_S.dfc + DFC_S.N],
                            z, zd, f_ref, f)
    else:
        x_f = dfc_step(p[FC_P.dfc:FC_P.dfc + DFC_P.N], s[FC_S.dfc:FC_S.dfc + DFC_S.N], f_ref,
                       f)
    s[FC_S.fallback] = 0.0
    if p[FC_P.has_opt] != 0.0:
        s[FC_S.x_fp] = x_f
        fill_state(p, s, state, z, zd, v, y, f, f_last)
        return FC_MODEL
    r = 0.0
    if p[FC_P.explore] != 0.0:
        kc = int(s[FC_S.k_contact])
        n = explore.shape[0]
        r = explore[kc if kc < n else n - 1]
    fc_finish(p, s, f, x_f, r)
    return FC_DONE


@law(inline=True)
def hand_to_dfc(p, s, a):
    """A drop of the residual: the DFC's integrator takes the residual ``a`` applied last
    period (``x_f = z_ref - (kp dh + integral)``: the integral falls by ``a``), so the
    command does not step; what its anti-windup clamp cannot take goes into ``z_ref``.
    The DFC's reference stays its own; the absorbed part is the DFC's state from now
    on, which its loop keeps where the force needs it and removes, with the loop's time
    constant, where it does not (docs/design.md section 13.2)."""
    ds = s[FC_S.dfc:FC_S.dfc + DFC_S.N]
    lim = p[FC_P.dfc + DFC_P.limit]
    old = ds[DFC_S.integral_m]
    i = old - a
    if i > lim:
        i = lim
    elif i < -lim:
        i = -lim
    ds[DFC_S.integral_m] = i
    ds[DFC_S.z_ref_m] += a + i - old          # 0 unless the clamp bound


@law(inline=True)
def prediction_for(u, r, f_hat, f_hat0):
    """The model's prediction [N] for the command ``x_f + u`` from its predictions at
    ``x_f + r`` (the optimizer's choice, ``f_hat``) and at ``x_f`` (``f_hat0``), linear
    between them (the model is close to affine in its action); NaN outside them or
    where a prediction is missing (a residual source that predicts nothing: a plug-in)."""
    if f_hat0 != f_hat0:
        return math.nan
    if r == 0.0:
        return f_hat if u == 0.0 else math.nan
    if u == 0.0:
        return f_hat0
    t = u / r
    if abs(t - 1.0) < 1e-6:
        return f_hat
    if t < 0.0 or t > 1.0:
        return math.nan
    return f_hat0 + t * (f_hat - f_hat0)


@law
def fc_finish(p, s, f, x_f, r):
    """The end of the step in force control: the contact step count, the force ceiling,
    the chatter detector, the setpoint; returns ``FLAG_GOVERNOR`` when the ceiling changed
    an optimizer's residual (the caller's ``set_previous``)."""
    s[FC_S.k_contact] += 1.0
    flags = 0
    out = s[FC_S.gov_out:FC_S.gov_out + 2]
    if governor_apply(p[FC_P.gov:FC_P.gov + GOV_P.N], s[FC_S.dfc:FC_S.dfc + DFC_S.N],
                      s[FC_S.z_cmd], f, x_f, r, out):
        s[FC_S.governor_steps] += 1.0
        x_g = out[0]
        r_g = out[1]
        if r_g != r and p[FC_P.has_opt] != 0.0:
            s[FC_S.gov_r] = r_g
            s[FC_S.gov_x] = x_g + r_g
            flags = FLAG_GOVERNOR
        x_f = x_g
        r = r_g
    sp, ss = _sup(p, s)
    observe(sp, ss, f, r)
    s[FC_S.x_f] = x_f
    s[FC_S.residual] = r
    s[FC_S.z_cmd] = x_f + r
    return flags


@law
def fc_model(p, s, z, zd, v, y, r, ok, spread, f_hat, f_hat0):
    """The rest of the step after the optimizer (its ``r``, ``last_ok``,
    ``last_spread_n``, ``last_f_hat_n`` and its prediction at ``r = 0``, ``f_hat0``, NaN
    where it has none): the supervisor's trust check, the hand-over (the bumpless drop,
    the absorbed residual, the chatter's centre after a chatter; the weight ``w`` of the
    residual on the way back), VAICAM+'s bleed, the logged spread, :func:`fc_finish`,
    the prediction for the command applied (the next period's realised error); returns
    the ``FLAG_*`` of the optimizer calls the caller makes."""
    sp, ss = _sup(p, s)
    x_f = s[FC_S.x_fp]
    f = s[FC_S.f_cur]
    flags = 0
    r_opt = r
    if not check_model(sp, ss, ok, r, spread, f_hat, z, zd, v, f, x_f, y):
        if s[FC_S.residual] != 0.0:
            # Bumpless transfer: the DFC's integrator takes the residual applied last
            # period, so dropping the residual does not step the command (a 3 mm step is
            # ~5 N, enough to lift the tip off at high speed). Out of a limit cycle it
            # takes the cycle's centre (vaicam.control.chatter).
            if ss[SUP_S.untrusted_by] == M_CHATTER + 1.0:
                r_abs = ss[SUP_S.chatter + CH_S.r_mean_m]
            else:
                r_abs = s[FC_S.residual]
            hand_to_dfc(p, s, r_abs)
            x_f += r_abs
        r = 0.0
        s[FC_S.fallback] = 1.0
        s[FC_S.fallback_steps] += 1.0
        s[FC_S.opt_x] = x_f
        flags = FLAG_FALLBACK
    elif ss[SUP_S.w] < 1.0:
        r = ss[SUP_S.w] * r                 # the hand-back ramp: w r*
    elif p[FC_P.bleed_gain] > 0.0 and r != 0.0 and abs(r) >= p[FC_P.bleed_min]:
        # VAICAM+: move b = gain * r of the trusted residual into the DFC setpoint;
        # bumpless (x_f + r unchanged), |r - b| <= |r|, the total within +-bleed_max.
        lim = p[FC_P.bleed_max]
        total = s[FC_S.bled] + p[FC_P.bleed_gain] * r
        if total < -lim:
            total = -lim
        if total > lim:
            total = lim
        b = total - s[FC_S.bled]
        if not (b == 0.0 or abs(b) > abs(r) or b * r < 0.0):
            s[FC_S.bled] = total
            s[FC_S.dfc + DFC_S.z_ref_m] += b
            s[FC_S.bleed_b] = b
            flags = FLAG_BLEED
            x_f = x_f + b
            r = r - b
    s[FC_S.spread] = spread if math.isfinite(spread) else 0.0
    flags |= fc_finish(p, s, f, x_f, r)
    if ok:
        expect(ss, prediction_for(s[FC_S.z_cmd] - s[FC_S.x_fp], r_opt, f_hat, f_hat0))
    return flags


@law(inline=True)
def fc_close(s):
    """After the period's step: the command increment ``z_cmd(k) - z_cmd(k-1)``."""
    s[FC_S.dz_last] = s[FC_S.z_cmd] - s[FC_S.z_prev]


@law
def fc_reset(p, s, z_start):
    """A new task from tip height ``z_start`` (the approach descends from there). The
    sensor's bias (``f_bias``) is kept: it is the sensor's, found by earlier tares."""
    bias = s[FC_S.f_bias]
    for i in range(FC_S.N - DFC_S.N - SUP_S.N):
        s[i] = 0.0
    s[FC_S.f_bias] = bias
    s[FC_S.mode] = APPROACH
    s[FC_S.z_cmd] = z_start
    s[FC_S.x_f] = z_start
    s[FC_S.z_contact] = math.nan
    s[FC_S.f_last] = math.nan
    s[FC_S.z_touch] = math.nan
    s[FC_S.tare_left] = p[FC_P.tare_steps]
    s[FC_S.z_prev] = z_start
    ds = s[FC_S.dfc:FC_S.dfc + DFC_S.N]
    for i in range(DFC_S.N):
        ds[i] = 0.0
    ada_reset(p[FC_P.ada:FC_P.ada + ADA_P.N], s[FC_S.ada:FC_S.ada + ADA_S.N])


def force_params(cfg: VaicamConfig, optimizer, layout: StateLayout | None,
                 out: np.ndarray) -> None:
    """Fill :data:`FC_P` except its embedded blocks (DFC, governor, supervisor)."""
    dt = cfg.plant.timestep_s
    d = cfg.dfc
    sup = cfg.safety.supervisor
    drop = sup.contact_drop_m
    # 0 (or a disabled supervisor) = no contact-loss recovery, no lift-off / bias detection
    drop_m = drop if drop > 0 and sup.enabled else math.inf
    out[FC_P.dt] = dt
    out[FC_P.thr] = d.contact_threshold_n
    out[FC_P.approach_speed] = d.approach_speed_mps
    out[FC_P.confirm] = max(1, round(d.contact_confirm_s / dt))
    out[FC_P.drop] = drop_m
    out[FC_P.lost] = 0.5 * d.contact_threshold_n
    out[FC_P.tare_steps] = max(0, round(sup.tare_s / dt))
    out[FC_P.tare_min] = sup.tare_min_n
    out[FC_P.tare_max] = sup.tare_max_n
    out[FC_P.bias_confirm] = max(1, round(sup.ood_confirm_s / dt))
    out[FC_P.lift] = drop_m
    out[FC_P.has_opt] = 1.0 if optimizer is not None else 0.0
    cols = layout.state_columns if layout is not None else ()

    def slot(name: str) -> int:
        return cols.index(name) if name in cols else -1
    out[FC_P.n_state] = len(cols)
    for key, name in (("z_slot", "z_m"), ("zd_slot", "zdot_mps"), ("v_slot", "v_tan_mps"),
                      ("y_slot", "y_m"), ("dzp_slot", "dz_cmd_prev_m"),
                      ("dfp_slot", "df_prev_n")):
        out[getattr(FC_P, key)] = slot(name)
    increment = layout is not None and layout.increment
    out[FC_P.increment] = 1.0 if increment else 0.0
    out[FC_P.history] = 1.0 if (increment or slot("dz_cmd_prev_m") >= 0
                                or slot("df_prev_n") >= 0) else 0.0
    # VAICAM+ residual bleed (vaicam.control.optimizer_plus): only an optimizer that
    # carries bleed settings enables it; ORACLE / VAICAM (ResidualOptimizer) do not.
    rho = cfg.optimizer.rho_m
    out[FC_P.bleed_gain] = float(getattr(optimizer, "bleed_rate_hz", 0.0)) * dt
    out[FC_P.bleed_min] = float(getattr(optimizer, "bleed_threshold", 0.0)) * rho
    out[FC_P.bleed_max] = float(getattr(optimizer, "bleed_max_m", 0.0))
    # The adaptive DFC (vaicam.control.adaptive) where the controller's row asks for it.
    ada = out[FC_P.ada:FC_P.ada + ADA_P.N]
    adaptive_params(cfg, ada)
    ada[ADA_P.on] = 1.0 if _row_is_adaptive(cfg) else 0.0


def _row_is_adaptive(cfg: VaicamConfig) -> bool:
    from vaicam.registry import controller_info

    return controller_info(cfg.episode.controller).adaptive


def _slot(name: str, kind=float):
    i = getattr(FC_S, name)
    return property(lambda self: kind(self.s[i]))


def _rw(name: str, kind=float):
    i = getattr(FC_S, name)
    return property(lambda self: kind(self.s[i]),
                    lambda self, v: self.s.__setitem__(i, v))


class ForceTrackingController:
    """DFC (+ optional residual optimizer) along the surface normal.

    The period's laws are :func:`fc_head`, :func:`fc_model` and :func:`fc_finish` of this
    module; this object keeps their state (:data:`FC_S`, with the DFC's and the
    supervisor's blocks) and calls the optimizer between them.
    """

    def __init__(self, cfg: VaicamConfig, optimizer=None, layout: StateLayout | None = None,
                 input_stats: InputStats | None = None, p: np.ndarray | None = None,
                 s: np.ndarray | None = None):
        """Args:
            cfg: the resolved configuration.
            optimizer: a :class:`~vaicam.control.optimizer.ResidualOptimizer` (ORACLE,
                VAICAM), any object with its interface (a plug-in) or None (DFC).
            layout: the state layout of the optimizer's model.
            input_stats: the model's training statistics for the supervisor's checks;
                default: taken from the optimizer's predictor when it has them.
            p, s: views of a parent's vectors (:data:`FC_P`, :data:`FC_S`); None: own.
        """
        if optimizer is not None and layout is None:
            raise ValueError("a residual optimizer needs the model's state layout")
        self.cfg = cfg
        self.dt = cfg.plant.timestep_s
        self.p = p = np.zeros(FC_P.N) if p is None else p
        self.s = s = np.zeros(FC_S.N) if s is None else s
        force_params(cfg, optimizer, layout, p)
        self.dfc = DirectForceController(dfc_config_for(cfg), self.dt,
                                         p[FC_P.dfc:FC_P.dfc + DFC_P.N],
                                         s[FC_S.dfc:FC_S.dfc + DFC_S.N])
        self.optimizer = optimizer
        self.layout = layout
        self._state = np.zeros(layout.n_state if layout else 1)
        self._increment = layout is not None and layout.increment
        self.rho = cfg.optimizer.rho_m
        self._exploration: np.ndarray | None = None
        self._no_explore = np.zeros(1)
        if input_stats is None and optimizer is not None:
            input_stats = input_stats_of(getattr(optimizer, "predictor", None))
        self.supervisor = Supervisor(cfg.safety.supervisor, self.dt, self.rho, input_stats,
                                     contact_threshold_n=cfg.dfc.contact_threshold_n,
                                     p=p[FC_P.sup:FC_P.sup + SUP_P.N],
                                     s=s[FC_S.sup:FC_S.sup + SUP_S.N])
        self.governor = ForceGovernor(cfg, p[FC_P.gov:FC_P.gov + GOV_P.N],
                                      counter=lambda: int(self.s[FC_S.governor_steps]))
        self.reset(0.0)

    def reset(self, z_start_m: float) -> None:
        fc_reset(self.p, self.s, float(z_start_m))
        self.supervisor.reset()
        if self.optimizer is not None:
            self.optimizer.reset()

    mode = _slot("mode", int)
    z_cmd = _rw("z_cmd")
    x_f = _slot("x_f")
    residual = _slot("residual")
    spread = _slot("spread")
    fallback = _slot("fallback", bool)
    hold = _slot("hold", bool)
    recovering = _slot("recovering", bool)
    contact_recoveries = _slot("contact_recoveries", int)
    measurement_faults = _slot("measurement_faults", int)
    hold_steps = _slot("hold_steps", int)
    fallback_steps = _slot("fallback_steps", int)
    bled_m = _slot("bled")
    dz_last_m = _slot("dz_last")
    f_last_n = _slot("f_last")
    f_bias_n = _rw("f_bias")
    tare_change_n = _slot("tare_change")

    @property
    def exploration(self) -> np.ndarray | None:
        """The per-contact-step exploration residual of data collection (None: none; only
        without an optimizer)."""
        return self._exploration

    @exploration.setter
    def exploration(self, value: np.ndarray | None) -> None:
        self._exploration = None if value is None else np.ascontiguousarray(value, np.float64)
        self.p[FC_P.explore] = 0.0 if value is None or len(value) == 0 else 1.0

    @property
    def tares(self) -> list[float]:
        """The bias of each tare of this task [N] (the first ``TARE_MAX``)."""
        n = min(int(self.s[FC_S.n_tares]), TARE_MAX)
        return [float(v) for v in self.s[FC_S.tares:FC_S.tares + n]]

    @property
    def in_contact_mode(self) -> bool:
        return self.s[FC_S.mode] == CONTACT

    @property
    def f_safe_n(self) -> float:
        """The last normal-force reading the supervisor accepted [N] (check limits on this)."""
        return self.supervisor.f_safe_n

    @property
    def f_limit_n(self) -> float:
        """The reading to check the force limit on: the accepted one, or a higher reading
        confirmed by the period before (a real impact trips the limit even while the
        supervisor rejects it as a jump; a one-period spike does not)."""
        return self.supervisor.f_limit_n

    @property
    def stop_reason(self) -> str | None:
        """``"sensor_fault"`` once a sensor fault outlasted its timeout: stop the episode."""
        return self.supervisor.stop_reason

    @property
    def state(self) -> np.ndarray:
        """The model's state as filled in the last period (layout order)."""
        return self._state

    def step(self, z_m: float, zdot_mps: float, v_tan_mps: float, f_z_n: float,
             f_ref_n: float, y_m: float = 0.0) -> float:
        """One control period; returns the commanded z setpoint [m].

        ``y_m``: the tip's position along the path, used only by a model whose
        layout has a ``y_m`` column (DMA-P)."""
        p, s = self.p, self.s
        explore = self.exploration
        if explore is None:
            explore = self._no_explore
        code = fc_head(p, s, float(z_m), float(zdot_mps), float(v_tan_mps), float(f_z_n),
                       float(f_ref_n), float(y_m), explore, self._state)
        if code == FC_MODEL:
            run_optimizer(self.optimizer, p, s, self._state, float(z_m), float(zdot_mps),
                          float(v_tan_mps), float(y_m), float(f_ref_n))
        elif code == FC_LOST and self.optimizer is not None:
            self.optimizer.reset()
        fc_close(s)
        return float(s[FC_S.z_cmd])


def run_optimizer(opt, p, s, state, z, zd, v, y, f_ref) -> None:
    """The optimizer of a period between :func:`fc_head` and :func:`fc_model` (a Python
    optimizer, or a plug-in): its answer, the trust check, and the calls back into the
    optimizer that the flags ask for, in their order."""
    if p[FC_P.increment]:
        opt.predictor.reference_m = float(s[FC_S.ref_m])
    r = opt.step(state, float(s[FC_S.x_fp]), f_ref)
    flags = fc_model(p, s, z, zd, v, y, float(r), bool(opt.last_ok),
                     float(opt.last_spread_n), float(opt.last_f_hat_n),
                     float(getattr(opt, "last_f_hat0_n", math.nan)))
    if flags & FLAG_FALLBACK:
        opt.set_previous(0.0, float(s[FC_S.opt_x]))
    if flags & FLAG_BLEED:
        opt.shift_previous(-float(s[FC_S.bleed_b]))
    if flags & FLAG_GOVERNOR:
        opt.set_previous(float(s[FC_S.gov_r]), float(s[FC_S.gov_x]))
