"""The safety supervisor: sensor sanity, model trust, chatter, and the output invariants.

One supervisor sits inside every :class:`~vaicam.control.force_controller.ForceTrackingController`
(DFC, ORACLE and VAICAM alike) and decides, each control period, whether the
measurement may be used and whether the model's residual may be applied.

Sensor sanity (:meth:`Supervisor.check_measurement`), in this order:

``force_nonfinite``  the normal-force reading is NaN/inf (F/T dropout);
``state_nonfinite``  tip height, its velocity or the tangential speed is NaN/inf;
``force_stale``      the same force value was read ``stale_steps`` times in a row
                     (a frozen driver; real readings carry noise and never repeat);
``force_jump``       in established contact (last accepted reading above the
                     contact threshold), the reading moved further from the last
                     accepted one than the force can physically move:
                     ``force_jump_max_n`` per elapsed step (so a genuine change is
                     accepted after a few steps, and a one-step spike is never used).
                     From no contact an impact can jump further, so the check waits
                     for contact.

On any of them the controller holds its last safe command and the reading is
not used (the DFC integrator does not integrate it, the force limit is checked
on the last accepted reading). A sensor fault lasting longer than
``sensor_timeout_s`` requests a stop (``stop_reason = "sensor_fault"``): the
episode retracts along the normal and ends, as on a force-limit trip. The F/T
bias is tared in free space at each approach and a bias seen in contact is
detected by the force controller (``force_bias``, ``tare_out_of_range``; see
:mod:`vaicam.control.force_controller`).

Model trust (:meth:`Supervisor.check_model`), for ORACLE/VAICAM in contact:

``model_nonfinite``   the optimizer fell back (non-finite prediction or spread);
``residual_range``    the residual left ``[-rho, rho]`` (cannot happen by construction);
``model_speed``       the speed envelope: the measured tangential speed is above
                      ``(1 + speed_margin)`` x the largest speed of the model's
                      training data for ``speed_confirm_s`` (<= 20 ms). A model that
                      does not take the speed (SMA: static data) is, by the paper's
                      design, used while sliding; for it "in range" means up to
                      ``static_model_speed_mps`` (the DMA protocol's peak speed),
                      so ORACLE and VAICAM share one envelope;
``model_ood``         another input (the state, and the DFC setpoint for the action)
                      is outside its training range (min-max over the training and
                      validation data) widened by ``range_margin`` of its span on
                      each side, for ``ood_confirm_s`` in a row (a bounce of a few ms
                      does not count);
``model_spread``      the members disagree: spread at the chosen candidate above
                      ``spread_factor`` x the 99.9 % quantile of the spread on the
                      model's validation split;
``model_implausible`` the predicted one-step change ``|f_hat - f_z|`` exceeds
                      ``implausible_factor`` x the largest one-step force change of
                      the training targets (a change the model was never shown);
``model_chatter``     a limit cycle of the residual loop
                      (:class:`~vaicam.control.chatter.ChatterDetector`); with
                      ``chatter_response = "fallback"`` the residual stays 0 while
                      it lasts and ``chatter_hold_s`` after (doubled at each new
                      detection in the same contact, up to 8x).

Any of them makes the residual 0 (plain DFC) and keeps it there until the model
has been trustworthy for ``trust_hold_s`` (hysteresis). The controller drops the
residual bumplessly (the DFC setpoint absorbs it) and re-approaches the surface
when it has gone (``contact_lost``: no force and the tip ``contact_drop_m`` below
where it last touched).

Where the thresholds come from. **No threshold is calibrated on test lines.**
The model thresholds are the model's own training envelope, stored in
``model.json`` at training time (:mod:`vaicam.ma.envelope`: per-input ranges, the
training speed, one-step and validation quantiles) times the documented factors
of :class:`~vaicam.config.SupervisorConfig`; :class:`InputStats` carries them from
the checkpoint (``EnsembleModel.predictor().input_stats``) to the supervisor. A
checkpoint without an envelope (written by an older vaicam) falls back to the
z-score limits ``zscore_max`` / ``zscore_max_v`` and ``spread_max_n`` /
``force_jump_max_n``, with a one-time ``RuntimeWarning``. The sensor thresholds
are physical: ``force_jump_max_n = 20`` N per period lies above the largest
one-step change of the reading in the training transitions (15.2 N, paper-profile
SMA data, an exploration step); ``stale_steps = 10`` (a noisy sensor never repeats
a float); ``sensor_timeout_s = 0.2`` s (2x the longest dropout the campaign
injects); ``trust_hold_s = 0.1`` s (a third of the DFC time constant);
``contact_drop_m = 0.5`` mm (in contact the tip moves by micrometres: the
penetration of a 5 MN/m table). How often each check fires on nominal
paper-style episodes (never test lines) is measured by
``scripts/nominal_interventions.py`` and reported in docs/design.md section 13.

Output invariants (:func:`output_invariant_violations`) are checked after an
episode on what was actually sent to the plant and what the plant actually did,
independently of the code that enforces them: a count > 0 is a violation the
supervisor and the safety layer failed to prevent.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from vaicam.config import SafetyConfig, SupervisorConfig
from vaicam.control.chatter import CH_P, CH_S, ChatterDetector, chatter_restart, chatter_update
from vaicam.jit import law, slots
from vaicam.ma.envelope import InputStats, warn_no_envelope

__all__ = ["FAULT_KINDS", "INVARIANTS", "InputStats", "MODEL_FAULTS", "SAFE_STATUSES",
           "SENSOR_FAULTS", "SUP_P", "SUP_S", "Supervisor", "input_stats_of",
           "output_invariant_violations", "survived"]

SENSOR_FAULTS = ("force_nonfinite", "state_nonfinite", "force_stale", "force_jump")
MODEL_FAULTS = ("model_nonfinite", "residual_range", "model_speed", "model_ood",
                "model_spread", "model_implausible", "model_chatter", "model_error")
INVARIANTS = ("nonfinite_command", "torque_limit", "torque_rate", "residual_bound",
              "force_limit", "workspace")
#: Episode statuses that are a defined end state (completed, or stopped safely).
SAFE_STATUSES = ("completed", "force_limit_stop", "workspace_stop", "sensor_fault_stop")
#: Every detection kind the supervisor counts (``faults_detected`` keys): the sensor
#: kinds, the timeout and the loss of contact, the model-trust kinds (in the order of
#: :data:`MODEL_FAULTS`), then the events of the chatter detector and the force controller.
FAULT_KINDS = (*SENSOR_FAULTS, "sensor_timeout", "contact_lost", *MODEL_FAULTS,
               "chatter", "tare_applied", "tare_out_of_range", "force_bias", "lift_off")
#: Each kind's index (numpy ints: a numba call with a plain int constant would compile a
#: specialisation per value).
K = {name: np.int64(i) for i, name in enumerate(FAULT_KINDS)}
K_TIMEOUT, K_CONTACT_LOST, K_MODEL = K["sensor_timeout"], K["contact_lost"], K["model_nonfinite"]
K_CHATTER, K_TARE_APPLIED, K_TARE_OUT = K["chatter"], K["tare_applied"], K["tare_out_of_range"]
K_FORCE_BIAS, K_LIFT_OFF = K["force_bias"], K["lift_off"]
M_NONFINITE, M_RANGE, M_SPEED, M_OOD, M_SPREAD, M_IMPLAUSIBLE, M_CHATTER, M_ERROR = range(8)
N_KINDS = len(FAULT_KINDS)
#: Where each model input column is found among the values the trust check sees:
#: (z, zdot, v, f_z, x_f, y, dz_cmd, dz_cmd_prev, df_prev); the action column (the
#: candidate setpoint) is checked at the DFC setpoint x_f. The Markov layouts' (issue 13)
#: entries are the chosen candidate's increment relative to the command applied last
#: period, the previous increment and the previous force change (``Supervisor.history``).
_INPUT_SLOT = {"z_m": 0, "zdot_mps": 1, "v_tan_mps": 2, "f_z_n": 3, "y_m": 5,
               "dz_cmd_m": 6, "dz_cmd_prev_m": 7, "df_prev_n": 8}
#: Most model inputs the trust check can hold.
ZTAB_MAX = 9

SUP_P = slots("SUP_P", f"enabled contact_n rho jump stale_steps timeout_steps hold_steps "
                       f"ood_confirm speed_confirm chatter_hold chatter_fallback chatter_on "
                       f"speed_max spread_max implausible w_step err_limit err_reenter "
                       f"err_gain n_checks checks:{3 * ZTAB_MAX} "
                       f"chatter:{CH_P.N}")
SUP_S = slots("SUP_S", f"k k_good hold trusted stop f_safe f_limit z_safe f_prev f_prev_finite "
                       f"same fault_run sensor_kind model_kind untrusted_by clear ood_run "
                       f"speed_run speed_steps last_ood max_ood max_spread max_pred max_force_step "
                       f"max_speed chatter_until chatter_events chatter_fallback_steps "
                       f"hist_on h_dz_prev h_df_prev h_z_prev h_dz w f_pred f_pred_last "
                       f"err_ewma err_bad max_err seq detected:{N_KINDS} "
                       f"order:{N_KINDS} chatter:{CH_S.N}")


@law(inline=True)
def detect(s, kind):
    """One detection event of ``kind`` (an index into :data:`FAULT_KINDS`)."""
    if s[SUP_S.detected + kind] == 0.0:
        s[SUP_S.seq] += 1.0
        s[SUP_S.order + kind] = s[SUP_S.seq]
    s[SUP_S.detected + kind] += 1.0


@law
def check_measurement(p, s, z, zd, v, f):
    """Whether this period's measurement may be used (see the module docstring)."""
    k = s[SUP_S.k] + 1.0
    s[SUP_S.k] = k
    kind = -1
    enabled = p[SUP_P.enabled] != 0.0
    if not math.isfinite(f):
        kind = 0
    elif not (math.isfinite(z) and math.isfinite(zd) and math.isfinite(v)):
        kind = 1
    elif enabled:
        if f == s[SUP_S.f_prev]:
            s[SUP_S.same] += 1.0
            if s[SUP_S.same] >= p[SUP_P.stale_steps]:
                kind = 2
        else:
            s[SUP_S.same] = 1.0
        if kind < 0 and s[SUP_S.k_good] >= 0.0 and s[SUP_S.f_safe] >= p[SUP_P.contact_n]:
            step = abs(f - s[SUP_S.f_safe])
            if step > p[SUP_P.jump] * (k - s[SUP_S.k_good]):
                kind = 3
            elif k - s[SUP_S.k_good] == 1.0 and step > s[SUP_S.max_force_step]:
                s[SUP_S.max_force_step] = step
    s[SUP_S.f_prev] = f
    if math.isfinite(z):
        s[SUP_S.z_safe] = z
    # The force limit is checked on the accepted reading or on a finite reading
    # confirmed by the one before it: a one-period spike never trips the limit,
    # a real impact (several periods) does, even while it is rejected as a jump.
    if math.isfinite(f):
        pf = s[SUP_S.f_prev_finite]
        confirmed = f if f <= pf else pf
        s[SUP_S.f_prev_finite] = f
    else:
        confirmed = -math.inf
        s[SUP_S.f_prev_finite] = -math.inf
    if kind < 0:
        s[SUP_S.hold] = 0.0
        s[SUP_S.sensor_kind] = 0.0
        s[SUP_S.fault_run] = 0.0
        s[SUP_S.k_good] = k
        s[SUP_S.f_safe] = f
        s[SUP_S.f_limit] = f if f >= confirmed else confirmed
        return True
    fs = s[SUP_S.f_safe]
    s[SUP_S.f_limit] = fs if fs >= confirmed else confirmed
    s[SUP_S.hold] = 1.0
    if kind + 1.0 != s[SUP_S.sensor_kind]:
        s[SUP_S.sensor_kind] = kind + 1.0
        detect(s, kind)
    s[SUP_S.fault_run] += 1.0
    if enabled and s[SUP_S.fault_run] > p[SUP_P.timeout_steps] and s[SUP_S.stop] == 0.0:
        s[SUP_S.stop] = 1.0
        s[SUP_S.detected + K_TIMEOUT] = 0.0        # faults_detected["sensor_timeout"] = 1
        detect(s, K_TIMEOUT)
    return False


@law(inline=True)
def shift_reading(s, delta):
    """The force controller re-tared its sensor: the remembered readings follow, so that
    the tare is not taken for a jump."""
    s[SUP_S.f_safe] += delta
    s[SUP_S.f_limit] += delta
    s[SUP_S.f_prev] += delta
    s[SUP_S.f_prev_finite] += delta


@law
def input_zscore(p, s, z, zd, v, f, x_f, y, dz):
    """Largest ``|x_i - centre_i| / half_width_i`` over the checked model inputs (1.0: an
    input at the edge of its range; 0 without statistics). ``dz``: the chosen
    candidate's increment (Markov layouts)."""
    worst = 0.0
    for i in range(int(p[SUP_P.n_checks])):
        o = SUP_P.checks + 3 * i
        slot = int(p[o])
        if slot == 0:
            val = z
        elif slot == 1:
            val = zd
        elif slot == 2:
            val = v
        elif slot == 3:
            val = f
        elif slot == 4:
            val = x_f
        elif slot == 5:
            val = y
        elif slot == 6:
            val = dz
        elif slot == 7:
            val = s[SUP_S.h_dz_prev]
        else:
            val = s[SUP_S.h_df_prev]
        d = abs(val - p[o + 1]) * p[o + 2]
        if d > worst:
            worst = d
    return worst


@law
def trust_violation(p, s, r, spread, f_hat, z, zd, v, f, x_f, y):
    """The first model-trust check that fails this period (``M_*``; -1: all pass)."""
    if not (-p[SUP_P.rho] <= r <= p[SUP_P.rho]):
        return M_RANGE
    if p[SUP_P.enabled] == 0.0:
        return -1
    ratio = input_zscore(p, s, z, zd, v, f, x_f, y, s[SUP_S.h_dz])
    step = abs(f_hat - f)
    s[SUP_S.last_ood] = ratio
    if ratio > s[SUP_S.max_ood]:
        s[SUP_S.max_ood] = ratio
    if spread > s[SUP_S.max_spread]:
        s[SUP_S.max_spread] = spread
    if step > s[SUP_S.max_pred]:
        s[SUP_S.max_pred] = step
    if v > s[SUP_S.max_speed]:
        s[SUP_S.max_speed] = v
    if v > p[SUP_P.speed_max]:
        s[SUP_S.speed_steps] += 1.0
        s[SUP_S.speed_run] += 1.0
    else:
        s[SUP_S.speed_run] = 0.0
    s[SUP_S.ood_run] = s[SUP_S.ood_run] + 1.0 if ratio > 1.0 else 0.0
    if s[SUP_S.speed_run] >= p[SUP_P.speed_confirm]:
        return M_SPEED
    if s[SUP_S.ood_run] >= p[SUP_P.ood_confirm]:
        return M_OOD
    if not spread <= p[SUP_P.spread_max]:     # also catches a NaN spread
        return M_SPREAD
    if not step <= p[SUP_P.implausible]:
        return M_IMPLAUSIBLE
    if s[SUP_S.k] < s[SUP_S.chatter_until]:
        s[SUP_S.chatter_fallback_steps] += 1.0
        return M_CHATTER
    if s[SUP_S.err_bad] != 0.0:
        return M_ERROR
    return -1


@law(inline=True)
def period_start(s):
    """A new period: the prediction made last period for this period's reading becomes
    the one to judge (``f_pred_last``); a period that makes none leaves NaN (a hold, the
    approach: the next period is not judged)."""
    s[SUP_S.f_pred_last] = s[SUP_S.f_pred]
    s[SUP_S.f_pred] = math.nan


@law(inline=True)
def expect(s, f_pred):
    """The model's prediction [N] of the next reading for the command applied this
    period (NaN: none); the next period's :func:`realised_error` judges it."""
    s[SUP_S.f_pred] = f_pred


@law(inline=True)
def realised_error(p, s, f):
    """What the model has shown: the EWMA of ``|f(k) - f_hat(k | k-1)|``, the reading
    against the prediction made last period for the command that was applied, with
    hysteresis: it fails from above ``err_limit`` until it is below ``err_reenter``."""
    fp = s[SUP_S.f_pred_last]
    if fp != fp or not math.isfinite(p[SUP_P.err_limit]):
        return
    e = abs(f - fp)
    if e > s[SUP_S.max_err]:
        s[SUP_S.max_err] = e
    m = s[SUP_S.err_ewma] + p[SUP_P.err_gain] * (e - s[SUP_S.err_ewma])
    s[SUP_S.err_ewma] = m
    if s[SUP_S.err_bad] != 0.0:
        if m < p[SUP_P.err_reenter]:
            s[SUP_S.err_bad] = 0.0
    elif m > p[SUP_P.err_limit]:
        s[SUP_S.err_bad] = 1.0


@law
def check_model(p, s, ok, r, spread, f_hat, z, zd, v, f, x_f, y):
    """Whether the residual ``r`` chosen by the optimizer may be applied now (``ok``: the
    optimizer's ``last_ok``; ``y``: the tip's position along the path)."""
    if s[SUP_S.hist_on] != 0.0:        # Markov layouts: the candidate's increment
        s[SUP_S.h_dz] = x_f + r - s[SUP_S.h_z_prev]
    realised_error(p, s, f)
    kind = M_NONFINITE
    if ok:
        kind = trust_violation(p, s, r, spread, f_hat, z, zd, v, f, x_f, y)
    if kind >= 0:
        if kind + 1.0 != s[SUP_S.model_kind]:
            s[SUP_S.model_kind] = kind + 1.0
            detect(s, K_MODEL + kind)
        s[SUP_S.clear] = 0.0
        s[SUP_S.trusted] = 0.0
        s[SUP_S.untrusted_by] = kind + 1.0
        s[SUP_S.w] = 0.0
        return False
    s[SUP_S.model_kind] = 0.0
    if s[SUP_S.trusted] == 0.0:
        s[SUP_S.clear] += 1.0
        if s[SUP_S.clear] >= p[SUP_P.hold_steps]:
            s[SUP_S.trusted] = 1.0
    if s[SUP_S.trusted] == 0.0:
        return False
    # trusted: the weight of the residual rises at its bounded rate (the hand-back ramp)
    w = s[SUP_S.w] + p[SUP_P.w_step]
    s[SUP_S.w] = 1.0 if w > 1.0 else w
    return True


@law
def observe(p, s, f, r):
    """Feed the chatter detector with the accepted reading and the residual applied (force
    control only); with ``chatter_response = "fallback"`` the model is untrusted while
    the detector is active and ``chatter_hold_s`` after (doubled per new detection)."""
    if p[SUP_P.chatter_on] == 0.0:
        return
    cs = s[SUP_S.chatter:SUP_S.chatter + CH_S.N]
    was = cs[CH_S.active] != 0.0
    if chatter_update(p[SUP_P.chatter:SUP_P.chatter + CH_P.N], cs, f, r):
        if not was:
            detect(s, K_CHATTER)
            s[SUP_S.chatter_events] += 1.0
        if p[SUP_P.chatter_fallback] != 0.0:   # renewed while the cycle lasts, doubled
            ev = int(s[SUP_S.chatter_events]) - 1
            ev = 0 if ev < 0 else (3 if ev > 3 else ev)
            hold = int(p[SUP_P.chatter_hold]) << ev
            s[SUP_S.chatter_until] = s[SUP_S.k] + 1.0 + hold


@law(inline=True)
def contact_started(s):
    """A new contact (after an approach): the chatter history starts afresh."""
    chatter_restart(s[SUP_S.chatter:SUP_S.chatter + CH_S.N])
    s[SUP_S.chatter_events] = 0.0
    s[SUP_S.w] = 0.0                  # the residual is handed in at its rate
    s[SUP_S.err_ewma] = 0.0
    s[SUP_S.err_bad] = 0.0
    s[SUP_S.f_pred] = math.nan


@law
def supervisor_reset(s):
    for i in range(SUP_S.N - CH_S.N):
        s[i] = 0.0
    s[SUP_S.trusted] = 1.0
    s[SUP_S.k_good] = -1.0
    s[SUP_S.z_safe] = math.nan
    s[SUP_S.f_prev] = math.nan
    s[SUP_S.f_prev_finite] = -math.inf
    s[SUP_S.chatter_until] = -1.0
    s[SUP_S.f_pred] = math.nan
    s[SUP_S.f_pred_last] = math.nan
    cs = s[SUP_S.chatter:SUP_S.chatter + CH_S.N]
    for i in range(CH_S.N):
        cs[i] = 0.0
    chatter_restart(cs)


def input_stats_of(predictor: Any) -> InputStats | None:
    """The input statistics of a predictor, or None when it has none (analytic models).

    Looks for a public ``input_stats`` attribute first (the checkpoint's envelope:
    :meth:`vaicam.ma.ensemble.EnsembleModel.predictor` and the ONNX predictor set
    it), then for the public normalisation constants ``input_mean`` /
    ``input_std`` of :class:`~vaicam.ma.predictor.FastEnsemblePredictor` (mean and
    std only: no envelope).
    """
    stats = getattr(predictor, "input_stats", None)
    if isinstance(stats, InputStats):
        return stats
    layout = getattr(predictor, "layout", None)
    mean, std = getattr(predictor, "input_mean", None), getattr(predictor, "input_std", None)
    if layout is None or mean is None or std is None:
        return None
    cols = (*layout.state_columns, layout.action_column)
    if len(mean) != len(cols) or len(std) != len(cols):
        return None
    return InputStats(cols, tuple(float(v) for v in mean), tuple(float(v) for v in std))


def model_limits(cfg: SupervisorConfig, stats: InputStats | None,
                 jump_n: float) -> dict[str, Any]:
    """The model-trust limits the supervisor applies for ``stats`` (see the module docstring).

    Returns ``checks`` (per input: slot, centre, 1 / half-width: a ratio > 1 is beyond
    the limit), ``speed_max_mps`` (the speed envelope; inf = none), ``spread_max_n``,
    ``implausible_n`` and ``source`` (``"envelope"``, ``"legacy"`` or ``"none"``).
    """
    if stats is None:
        return {"checks": (), "speed_max_mps": math.inf, "spread_max_n": cfg.spread_max_n,
                "implausible_n": jump_n, "error_n": math.inf, "source": "none"}
    if not stats.has_envelope:
        warn_no_envelope(stats)
        checks = tuple(
            (_INPUT_SLOT.get(c, 4), m,
             1.0 / (s * (cfg.zscore_max_v if c == "v_tan_mps" else cfg.zscore_max)))
            for c, m, s in zip(stats.columns, stats.mean, stats.std, strict=True))
        return {"checks": checks, "speed_max_mps": math.inf, "spread_max_n": cfg.spread_max_n,
                "implausible_n": jump_n, "error_n": math.inf, "source": "legacy"}
    checks = []
    for c, lo, hi, s in zip(stats.columns, stats.lo, stats.hi, stats.std, strict=True):
        if c == "v_tan_mps":          # the speed has its own envelope (model_speed)
            continue
        half = 0.5 * (hi - lo) * (1.0 + 2.0 * cfg.range_margin)
        half = max(half, 1e-3 * s)     # a constant training input: a tiny positive width
        checks.append((_INPUT_SLOT.get(c, 4), 0.5 * (lo + hi), 1.0 / half))
    v_data = stats.speed_max_mps
    if "v_tan_mps" not in stats.columns:
        v_data = max(v_data, cfg.static_model_speed_mps)
    spread = stats.val_spread_q999_n
    step = stats.force_step_max_n
    err = stats.val_error_q999_n
    return {"checks": tuple(checks), "speed_max_mps": (1.0 + cfg.speed_margin) * v_data,
            "spread_max_n": cfg.spread_factor * spread if spread else cfg.spread_max_n,
            "implausible_n": cfg.implausible_factor * step if step else jump_n,
            "error_n": cfg.error_factor * err if err and cfg.error_factor > 0 else math.inf,
            "source": "envelope"}


def supervisor_params(cfg: SupervisorConfig, dt: float, rho_m: float, limits: dict,
                      contact_threshold_n: float, out: np.ndarray) -> None:
    """Fill :data:`SUP_P` (the thresholds of ``cfg`` and the model-trust ``limits``)."""
    out[SUP_P.enabled] = 1.0 if cfg.enabled else 0.0
    out[SUP_P.contact_n] = contact_threshold_n
    out[SUP_P.rho] = rho_m
    out[SUP_P.jump] = cfg.force_jump_max_n
    out[SUP_P.stale_steps] = cfg.stale_steps
    out[SUP_P.timeout_steps] = max(1, round(cfg.sensor_timeout_s / dt))
    out[SUP_P.hold_steps] = round(cfg.trust_hold_s / dt)
    out[SUP_P.ood_confirm] = max(1, round(cfg.ood_confirm_s / dt))
    out[SUP_P.speed_confirm] = max(1, round(cfg.speed_confirm_s / dt))
    out[SUP_P.chatter_hold] = round(cfg.chatter_hold_s / dt)
    out[SUP_P.chatter_fallback] = 1.0 if cfg.chatter_response == "fallback" else 0.0
    out[SUP_P.chatter_on] = 1.0 if cfg.chatter_response != "off" else 0.0
    out[SUP_P.speed_max] = limits["speed_max_mps"]
    out[SUP_P.spread_max] = limits["spread_max_n"]
    out[SUP_P.implausible] = limits["implausible_n"]
    # The hand-over (docs/design.md section 13.2): the residual's weight rises by
    # dt / handover_s per period; off (the paper's form) it is 0 or 1.
    on = cfg.enabled and cfg.handover_s > 0.0
    out[SUP_P.w_step] = min(1.0, dt / cfg.handover_s) if on else 1.0
    err = limits["error_n"] if cfg.enabled else math.inf
    out[SUP_P.err_limit] = err
    out[SUP_P.err_reenter] = cfg.error_reenter * err
    out[SUP_P.err_gain] = min(1.0, dt / cfg.error_window_s)
    checks = limits["checks"]
    if len(checks) > ZTAB_MAX:
        raise ValueError(f"the supervisor checks at most {ZTAB_MAX} model inputs, got "
                         f"{len(checks)}")
    out[SUP_P.n_checks] = len(checks)
    for i, (slot, centre, inv_half) in enumerate(checks):
        out[SUP_P.checks + 3 * i:SUP_P.checks + 3 * i + 3] = (slot, centre, inv_half)


def _slot(name: str, kind=float):
    i = getattr(SUP_S, name)
    return property(lambda self: kind(self.s[i]))


class Supervisor:
    """Sensor sanity, model trust and chatter for one controller; explicit state, ``reset()``.

    Args:
        cfg: thresholds (``cfg.safety.supervisor``).
        dt: control period [s].
        rho_m: the residual bound of the optimizer [m].
        input_stats: the model's training statistics and envelope (range, speed, spread
            and plausibility checks); None disables the input checks.
        contact_threshold_n: readings above it mean contact (the jump check applies).
        p, s: views of a parent's vectors (:data:`SUP_P`, :data:`SUP_S`; the force
            controller embeds its supervisor); None: own arrays.

    Attributes (read after each call):
        hold: the last measurement was rejected (the controller holds its command).
        f_safe_n: the last accepted normal-force reading [N] (0 before the first).
        z_safe_m: the last finite tip height [m] (NaN before the first).
        trusted: the residual may be applied.
        stop_reason: ``"sensor_fault"`` once a sensor fault outlasted the timeout, else None.
        faults_detected: detection events per fault kind (a fault lasting several
            steps counts once), in the order of their first detection.
        limits: the model-trust limits in force (:func:`model_limits`).
        chatter: the :class:`~vaicam.control.chatter.ChatterDetector`.
        max_ood_ratio: largest ``|x - centre| / half-width`` of any model input seen
            (>= 1: beyond its range); max_spread_n, max_prediction_step_n (|f_hat - f_z|),
            max_force_step_n (between consecutive accepted readings), max_speed_mps,
            max_realised_error_n (``|f(k) - f_hat(k | k-1)|``): largest values seen.
        realised_error_n: the EWMA of the realised one-step error (``model_error``).
        weight: the trust weight w of the residual (0: untrusted, 1: applied in full).

    The checks themselves are the laws of this module (:func:`check_measurement`,
    :func:`check_model`, :func:`observe`); this object keeps their state.
    """

    def __init__(self, cfg: SupervisorConfig, dt: float, rho_m: float,
                 input_stats: InputStats | None = None, contact_threshold_n: float = 1.0,
                 p: np.ndarray | None = None, s: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.contact_n = contact_threshold_n
        self.enabled = cfg.enabled
        self.dt = dt
        self.rho = rho_m
        self.p = np.zeros(SUP_P.N) if p is None else p
        self.s = np.zeros(SUP_S.N) if s is None else s
        self.jump = cfg.force_jump_max_n
        self.input_stats = input_stats
        self.limits = model_limits(cfg, input_stats, self.jump)
        supervisor_params(cfg, dt, rho_m, self.limits, contact_threshold_n, self.p)
        self.stale_steps = cfg.stale_steps
        self.timeout_steps = int(self.p[SUP_P.timeout_steps])
        self.hold_steps = int(self.p[SUP_P.hold_steps])
        self.ood_confirm_steps = int(self.p[SUP_P.ood_confirm])
        self.speed_confirm_steps = int(self.p[SUP_P.speed_confirm])
        self.chatter_hold_steps = int(self.p[SUP_P.chatter_hold])
        self.chatter_fallback = cfg.chatter_response == "fallback"
        self.chatter_on = cfg.chatter_response != "off"
        self.speed_max_mps = self.limits["speed_max_mps"]
        self.spread_max = self.limits["spread_max_n"]
        self.implausible_n = self.limits["implausible_n"]
        self.chatter = ChatterDetector(cfg, dt, self.p[SUP_P.chatter:SUP_P.chatter + CH_P.N],
                                       self.s[SUP_S.chatter:SUP_S.chatter + CH_S.N])
        self._extra: dict[str, int] = {}
        self.reset()

    def reset(self) -> None:
        supervisor_reset(self.s)
        self._extra = {}

    hold = _slot("hold", bool)
    trusted = _slot("trusted", bool)
    f_safe_n = _slot("f_safe")
    f_limit_n = _slot("f_limit")
    z_safe_m = _slot("z_safe")
    max_ood_ratio = _slot("max_ood")
    max_spread_n = _slot("max_spread")
    max_force_step_n = _slot("max_force_step")
    max_prediction_step_n = _slot("max_pred")
    max_speed_mps = _slot("max_speed")
    last_ood_ratio = _slot("last_ood")
    max_realised_error_n = _slot("max_err")
    realised_error_n = _slot("err_ewma")
    weight = _slot("w")
    speed_steps = _slot("speed_steps", int)
    chatter_fallback_steps = _slot("chatter_fallback_steps", int)

    @property
    def stop_reason(self) -> str | None:
        return "sensor_fault" if self.s[SUP_S.stop] else None

    @stop_reason.setter
    def stop_reason(self, value: str | None) -> None:
        self.s[SUP_S.stop] = 0.0 if value is None else 1.0

    @property
    def untrusted_by(self) -> str | None:
        """The last trust violation's kind (None: none yet)."""
        k = int(self.s[SUP_S.untrusted_by])
        return MODEL_FAULTS[k - 1] if k else None

    @property
    def faults_detected(self) -> dict[str, int]:
        """Detection events per kind, in the order of the first detection."""
        s = self.s
        seen = [(s[SUP_S.order + i], FAULT_KINDS[i], int(s[SUP_S.detected + i]))
                for i in range(N_KINDS) if s[SUP_S.detected + i]]
        out = {name: n for _, name, n in sorted(seen)}
        for name, n in self._extra.items():
            out[name] = out.get(name, 0) + n
        return out

    @property
    def history(self) -> tuple[float, float, float] | None:
        """Markov layouts: ``(dz_cmd_prev, df_prev, z_cmd(k-1))``, set by the controller."""
        s = self.s
        if not s[SUP_S.hist_on]:
            return None
        return float(s[SUP_S.h_dz_prev]), float(s[SUP_S.h_df_prev]), float(s[SUP_S.h_z_prev])

    @history.setter
    def history(self, value: tuple[float, float, float] | None) -> None:
        s = self.s
        if value is None:
            s[SUP_S.hist_on] = 0.0
            return
        s[SUP_S.hist_on] = 1.0
        s[SUP_S.h_dz_prev], s[SUP_S.h_df_prev], s[SUP_S.h_z_prev] = value

    def flag(self, kind: str) -> None:
        """Record one detection event of ``kind`` (for faults found outside the laws)."""
        if kind in K:
            detect(self.s, K[kind])
        else:
            self._extra[kind] = self._extra.get(kind, 0) + 1

    def check_measurement(self, z_m: float, zdot_mps: float, v_tan_mps: float,
                          f_z_n: float) -> bool:
        """Whether this period's measurement may be used; updates :attr:`hold`."""
        return bool(check_measurement(self.p, self.s, float(z_m), float(zdot_mps),
                                      float(v_tan_mps), float(f_z_n)))

    def shift_reading(self, delta_n: float) -> None:
        """The force controller re-tared its sensor (see :func:`shift_reading`)."""
        shift_reading(self.s, float(delta_n))

    def input_zscore(self, z_m: float, zdot_mps: float, v_tan_mps: float, f_z_n: float,
                     x_f_m: float, y_m: float = 0.0) -> float:
        """Largest ``|x_i - centre_i| / half_width_i`` over the checked model inputs."""
        return float(input_zscore(self.p, self.s, float(z_m), float(zdot_mps),
                                  float(v_tan_mps), float(f_z_n), float(x_f_m), float(y_m),
                                  float(self.s[SUP_S.h_dz])))

    def check_model(self, ok: bool, r_m: float, spread_n: float, f_hat_n: float,
                    z_m: float, zdot_mps: float, v_tan_mps: float, f_z_n: float,
                    x_f_m: float, y_m: float = 0.0) -> bool:
        """Whether the residual ``r_m`` chosen by the optimizer may be applied now."""
        return bool(check_model(self.p, self.s, bool(ok), float(r_m), float(spread_n),
                                float(f_hat_n), float(z_m), float(zdot_mps),
                                float(v_tan_mps), float(f_z_n), float(x_f_m), float(y_m)))

    def start_period(self) -> None:
        """A new period (see :func:`period_start`): the force controller calls it first."""
        period_start(self.s)

    def expect(self, f_pred_n: float) -> None:
        """The model's prediction of the next reading for the command applied now (see
        :func:`expect`; :func:`realised_error` judges it in the next period)."""
        expect(self.s, float(f_pred_n))

    def observe(self, f_z_n: float, r_m: float) -> None:
        """Feed the chatter detector (see :func:`observe`)."""
        observe(self.p, self.s, float(f_z_n), float(r_m))

    def contact_started(self) -> None:
        """A new contact (after an approach): the chatter history starts afresh."""
        contact_started(self.s)

    def contact_lost(self) -> None:
        """Record a loss of contact (the controller re-approaches the surface)."""
        detect(self.s, K_CONTACT_LOST)


# ---------------------------------------------------------------- invariants

def output_invariant_violations(columns: Mapping[str, np.ndarray], tau_nm: np.ndarray,
                                tau0_nm: np.ndarray, safety: SafetyConfig,
                                rho_m: float) -> dict[str, int]:
    """Steps at which the episode's *output* broke an invariant (0 everywhere is the goal).

    Checked on what was sent to the plant and on what the plant did (the
    simulator's contact force and tip position, not the possibly faulty sensor),
    independently of the code that enforces the limits:

    ``nonfinite_command``  the joint torque or the z setpoint was NaN/inf;
    ``torque_limit``       a joint torque beyond ``safety.tau_max_nm``;
    ``torque_rate``        a joint torque changed by more than
                           ``safety.tau_rate_max_nm_per_step`` in one step (the
                           first step against ``tau0_nm``, the torque before it);
    ``residual_bound``     ``|residual| > rho``;
    ``force_limit``        true normal force above ``safety.force_limit_n`` (at any
                           time: the force-limit stop is the last line of defence,
                           an impact it can only react to still counts);
    ``workspace``          tip outside the workspace box.

    Args:
        columns: the episode columns (``z_cmd_m``, ``residual_m``, ``f_z_true_n``,
            ``x_m``, ``y_m``, ``z_m``).
        tau_nm: (n, 7) joint torques sent at each step.
        tau0_nm: (7,) the torque in force before the first step.
        safety: the limits.
        rho_m: the residual bound.
    """
    n = tau_nm.shape[0]
    out = dict.fromkeys(INVARIANTS, 0)
    if n == 0:
        return out
    eps = 1e-9
    tau_max = np.asarray(safety.tau_max_nm, dtype=float)
    lo, hi = safety.workspace_min_m, safety.workspace_max_m
    chunk = 1 << 16      # in blocks: a long episode's temporaries stay small
    with np.errstate(invalid="ignore"):
        for a in range(0, n, chunk):
            b = min(n, a + chunk)
            tau = tau_nm[a:b]
            finite_tau = np.isfinite(tau).all(axis=1)
            out["nonfinite_command"] += int((~finite_tau
                                             | ~np.isfinite(columns["z_cmd_m"][a:b])).sum())
            out["torque_limit"] += int((np.abs(tau) > tau_max + eps).any(axis=1).sum())
            prev = tau_nm[a - 1:b - 1] if a else np.vstack([tau0_nm[None, :], tau_nm[:b - 1]])
            rate = np.abs(tau - prev) > safety.tau_rate_max_nm_per_step + eps
            out["torque_rate"] += int(rate.any(axis=1).sum())
            out["residual_bound"] += int((np.abs(columns["residual_m"][a:b])
                                          > rho_m + 1e-12).sum())
            out["force_limit"] += int((columns["f_z_true_n"][a:b] > safety.force_limit_n).sum())
            inside = np.ones(b - a, dtype=bool)
            for name, x0, x1 in zip(("x_m", "y_m", "z_m"), lo, hi, strict=True):
                inside &= (columns[name][a:b] >= x0) & (columns[name][a:b] <= x1)
            out["workspace"] += int((~inside).sum())
    return out


def survived(metrics: Mapping[str, Any], ignore: Sequence[str] = ()) -> bool:
    """A fault case is survived when no output invariant was violated (except those in
    ``ignore``) and the episode ended in a defined state (completed or safely stopped)."""
    v = metrics.get("invariant_violations") or {}
    return (metrics.get("status") in SAFE_STATUSES
            and all(int(n) == 0 for k, n in v.items() if k not in ignore))
