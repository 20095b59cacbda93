"""An adaptive DFC (``dfc_adaptive``, issue 23): the PI force loop scheduled on an online
estimate of the contact, with the setpoint feedforward of an indirect scheme.

Why. The DFC's loop is ``z_f = z_r - (kp dh + ki integral(dh))``. The force answers the
setpoint through the series stiffness ``k_eq = K k / (K + k)`` of the impedance
``K = K_d,z`` and the surface ``k``, and through the contact mode of the tip's
effective mass ``m`` on both springs, damped by the impedance's ``D`` and the surface's
``b``. ``k_eq`` alone hardly moves (-15 % from the table to a 1e4 N/m surface), so a
schedule that keeps ``ki k_eq`` constant keeps ``ki`` within 25 % on every surface of
the catalogue; what sets the loop's limit is the contact mode: measured with the DFC
on tuning lines (seed 1000; scripts/adaptive_brackets.py), the default table (MuJoCo's contact, heavily damped) takes
``ki`` = 0.512 m/(N s), the explicit wood spring (5.2e6 N/m, 2000 N s/m: the same
stiffness, lightly damped) rings between 0.128 and 0.192, ``soft`` and the pad above
0.032 and below 0.064 (docs/dfc_adaptive.md). The loop model below predicts each of
these brackets.

The law, each period:

1. *Estimate* the stiffness and the damping by recursive least squares on
   ``dF = k (-dz) + b (-dzdot)`` over ``window`` periods (``dF = f(k) - f(k - n)``,
   the reading against the height and velocity one period earlier: the reading is of
   the state before, one period of sensor latency), with forgetting ``forgetting``;
   updated only under excitation (``|dF| >= excitation_n``, dynamics rather than the
   loop's own jitter, which follows the sensor noise and would bias the damping; or
   ``|dz| >= excitation_big_m``, the tip sinking or rising: a softening surface) with
   both readings in contact, in the approach too; each update moves an estimate by at
   most the factor ``step_factor``; the estimates clamped; the covariance kept between
   a floor and a cap relative to the estimates (alert, and no wind-up without
   excitation). The prior is the nominal table's.
2. *Schedule* the PI: ``ki k_eq_hat`` at the crossover ``dfc_tuned`` has on the nominal
   table (so there the gains are ``dfc_tuned``'s), but at most ``stability_fraction``
   times the *identified loop's stability limit*: the discrete integrator, the contact
   model ``K (k + b s) / (m s^2 + (D + b) s + K + k)`` and a delay of ``delay_periods``,
   its gain at the first phase crossover of -180 degrees (:func:`stability_limit`);
   ``kp k_eq_hat`` at its nominal value. The gain falls at once and rises at most with
   ``gain_doubling_s``; at each contact it starts from the paper's gain
   (``dfc.ki_mpns``, safe on every surface), so the loading of the contact identifies
   the surface before the gain gets high.
3. *Feed the setpoint forward* (Seraji and Colbaugh's indirect scheme, IJRR 16(1) 1997:
   ``z_r = z_e_hat - f_d / k_eq_hat``): with ``z_e_hat = z + f / k_hat`` (the surface's
   rest height) low-passed over ``surface_tau_s``, the DFC's output gets
   ``u = (z_e_hat - z_e_hat(0)) - (f_ref (1/K + 1/k_hat) - f_ref(0) (1/K + 1/k_hat(0)))``,
   its change since the contact began (0 at contact: the start is bumpless; the
   integrator holds the rest). ``feedforward`` switches the reference part,
   ``surface_feedforward`` the surface part.
4. *Transition guards* (soft to stiff: the setpoint is deep in a soft surface when the
   stiffness rises): where the model's RMS error of the force difference exceeds
   ``guard_n`` (the surface changes under the tip faster than the estimate) the gain
   drops to the paper's; and the setpoint may move into the surface by at most
   ``rate_limit_mps``, the integrator back-calculated where it binds (0: off, each).

Which of the optional parts are on, and the fraction, are chosen on the suite's
training surfaces by ``vaicam tune-adaptive`` (``tune-dfc``'s rule).

The DFC's own state (its integral and reference, :data:`~vaicam.control.dfc.DFC_S`) is
the one the supervisor's hand-over, VAICAM+'s bleed and the force ceiling write; this
law keeps its meaning (``x_f = z_r - (kp dh + integral) + u``), so every hand-over stays
continuous. The "model-free" adaptive laws (Jung, Hsia and Bonitz, IEEE TCST 2004;
Duan et al., RAS 2018) adapt the impedance's reference by integral force feedback,
which is this DFC without the schedule; they are not a separate row.
"""

from __future__ import annotations

import math

import numpy as np

from vaicam.control.dfc import DFC_P, DFC_S, dfc_pi
from vaicam.jit import law, slots

#: Longest estimation window [periods] (the ring of past heights, velocities and forces).
ADA_RING = 32
#: Frequencies of the scan for the phase crossover (log-spaced up to Nyquist), and the
#: bisection steps that refine it.
ADA_SCAN = 64
ADA_BISECT = 40
ADA_P = slots("ADA_P", "on K D m wc_nom kp_keq g_stab delay window lam p0_k p0_b k_min "
                       "k_max b_min b_max k0 b0 dz_min f_min ff ff_surf alpha_e rate dt "
                       "resched noise p_floor p_cap df_min step rise ki_start guard2 alpha_g dz_big")
ADA_S = slots("ADA_S", f"k_hat b_hat P11 P12 P22 ki kp keq ki_stab k_used b_used "
                       f"zr:{ADA_RING} vr:{ADA_RING} fr:{ADA_RING} idx count ze ze0 fr0 c0 "
                       f"anchored u x_prev updates z_last zd_last e2 guards")


@law(inline=True)
def _keq(K, k):
    return K * k / (K + k)


@law
def ada_reset(p, s):
    """A new task: the estimate back at its prior, the schedule at the prior's gains."""
    for i in range(ADA_S.N):
        s[i] = 0.0
    s[ADA_S.k_hat] = p[ADA_P.k0]
    s[ADA_S.b_hat] = p[ADA_P.b0]
    s[ADA_S.P11] = p[ADA_P.p0_k]
    s[ADA_S.P22] = p[ADA_P.p0_b]
    s[ADA_S.k_used] = -1.0
    ada_schedule(p, s)


@law(inline=True)
def ada_contact(p, s):
    """Contact (re)starts: the feedforward's anchor starts afresh (the estimate and its
    ring are kept: the same surface), and the integral gain starts from ``ki_start``
    (the paper's DFC gain, safe on every surface) and rises with the doubling time as
    far as the estimate allows: the loading of the contact is the excitation that
    identifies the surface before the gain gets there."""
    s[ADA_S.anchored] = 0.0
    s[ADA_S.ki] = p[ADA_P.ki_start]
    s[ADA_S.u] = 0.0


@law(inline=True)
def _phase(p, k, b, w):
    """Phase [rad] of the force loop per unit integral gain at ``w`` [rad/s]: the discrete
    integrator, the contact model ``K (k + b s) / (m s^2 + (D + b) s + K + k)``, the
    loop's delay (continuous in ``w``: a sum of the parts' phases)."""
    th = w * p[ADA_P.dt]
    K = p[ADA_P.K]
    return (-0.5 * math.pi + 0.5 * th + math.atan2(b * w, k)
            - math.atan2((p[ADA_P.D] + b) * w, K + k - p[ADA_P.m] * w * w)
            - th * p[ADA_P.delay])


@law(inline=True)
def _gain(p, k, b, w):
    """|loop| per unit integral gain at ``w`` (see :func:`_phase`)."""
    th = w * p[ADA_P.dt]
    K = p[ADA_P.K]
    re = K + k - p[ADA_P.m] * w * w
    im = (p[ADA_P.D] + b) * w
    den = math.sqrt(re * re + im * im)
    si = math.sin(0.5 * th)
    if den <= 0.0 or si <= 0.0:
        return math.inf
    return p[ADA_P.dt] / (2.0 * si) * K * math.sqrt(k * k + b * b * w * w) / den


@law
def stability_limit(p, k, b):
    """The integral gain [m/(N s)] at which the identified loop (stiffness ``k``, damping
    ``b``, the impedance, the tip's mass, the delay) reaches its stability limit: 1 over
    its gain at the first phase crossover of -pi (inf when the phase never gets there
    below Nyquist)."""
    w_hi = math.pi / p[ADA_P.dt] * 0.999
    w_lo = 1.0
    r = math.log(w_hi / w_lo) / (ADA_SCAN - 1.0)
    a = w_lo
    found = False
    for i in range(1, ADA_SCAN):
        w = w_lo * math.exp(r * i)
        if _phase(p, k, b, w) <= -math.pi:
            found = True
            break
        a = w
    if not found:
        return math.inf
    lo = a
    hi = w
    for _ in range(ADA_BISECT):
        mid = 0.5 * (lo + hi)
        if _phase(p, k, b, mid) <= -math.pi:
            hi = mid
        else:
            lo = mid
    g = _gain(p, k, b, hi)
    if not g > 0.0:
        return math.inf
    return 1.0 / g


@law
def ada_schedule(p, s):
    """The PI gains for the present estimate: ``ki k_eq`` at the nominal crossover,
    capped at ``g_stab`` times the identified loop's stability limit; ``kp k_eq`` at its
    nominal value. The limit is recomputed when the estimate moved by ``resched``."""
    K = p[ADA_P.K]
    k = s[ADA_S.k_hat]
    b = s[ADA_S.b_hat]
    ku = s[ADA_S.k_used]
    bu = s[ADA_S.b_used]
    tol = p[ADA_P.resched]
    if (ku <= 0.0 or abs(k - ku) > tol * ku or abs(b - bu) > tol * bu):
        s[ADA_S.ki_stab] = stability_limit(p, k, b)
        s[ADA_S.k_used] = k
        s[ADA_S.b_used] = b
    keq = _keq(K, k)
    ki = p[ADA_P.wc_nom] / keq
    cap = p[ADA_P.g_stab] * s[ADA_S.ki_stab]
    if cap < ki:
        ki = cap
    # the gain falls at once, and rises at most by the factor ``rise`` per period
    up = s[ADA_S.ki] * p[ADA_P.rise]
    if s[ADA_S.ki] > 0.0 and ki > up:
        ki = up
    # transition guard: where the model does not explain the force (the surface changes
    # under the tip faster than the estimate), the gain drops to the safe start value
    if s[ADA_S.e2] > p[ADA_P.guard2] and ki > p[ADA_P.ki_start]:
        ki = p[ADA_P.ki_start]
        s[ADA_S.guards] += 1.0
    s[ADA_S.keq] = keq
    s[ADA_S.ki] = ki
    s[ADA_S.kp] = p[ADA_P.kp_keq] / keq


@law(inline=True)
def _rls_update(p, s, x1, x2, y):
    """The RLS update of ``(k, b)`` and its covariance on one regressor ``(x1, x2)`` and
    force difference ``y`` (bounded steps, the covariance's floor and cap, the clamps)."""
    lam = p[ADA_P.lam]
    P11 = s[ADA_S.P11]
    P12 = s[ADA_S.P12]
    P22 = s[ADA_S.P22]
    q1 = P11 * x1 + P12 * x2           # P x
    q2 = P12 * x1 + P22 * x2
    den = lam + x1 * q1 + x2 * q2
    if den > 0.0:
        e = y - x1 * s[ADA_S.k_hat] - x2 * s[ADA_S.b_hat]
        k0 = s[ADA_S.k_hat]
        b0 = s[ADA_S.b_hat]
        k = k0 + q1 / den * e
        b = b0 + q2 / den * e
        # bounded steps: at most a factor ``step`` per update (a transition that
        # the model does not describe - the stiffness changing under the tip -
        # moves the estimate gradually, not in one jump)
        st = p[ADA_P.step]
        if k > k0 * st:
            k = k0 * st
        elif k < k0 / st:
            k = k0 / st
        if b > b0 * st:
            b = b0 * st
        elif b < b0 / st:
            b = b0 / st
        P11 = (P11 - q1 * q1 / den) / lam
        P12 = (P12 - q1 * q2 / den) / lam
        P22 = (P22 - q2 * q2 / den) / lam
        # a floor and a cap, each a relative uncertainty of the estimate (the
        # floor keeps it alert, like a random walk of the parameters; the cap keeps
        # a direction without excitation from winding up under the forgetting)
        for_k = k if k > p[ADA_P.k_min] else p[ADA_P.k_min]
        for_b = b if b > p[ADA_P.b_min] else p[ADA_P.b_min]
        lo = p[ADA_P.p_floor] * for_k / p[ADA_P.noise]
        hi = p[ADA_P.p_cap] * for_k / p[ADA_P.noise]
        if P11 < lo * lo:
            P11 = lo * lo
        elif P11 > hi * hi:
            P11 = hi * hi
        lo = p[ADA_P.p_floor] * for_b / p[ADA_P.noise]
        hi = p[ADA_P.p_cap] * for_b / p[ADA_P.noise]
        if P22 < lo * lo:
            P22 = lo * lo
        elif P22 > hi * hi:
            P22 = hi * hi
        lim = math.sqrt(P11 * P22)
        if P12 > lim:
            P12 = lim
        elif P12 < -lim:
            P12 = -lim
        if k < p[ADA_P.k_min]:
            k = p[ADA_P.k_min]
        elif k > p[ADA_P.k_max]:
            k = p[ADA_P.k_max]
        if b < p[ADA_P.b_min]:
            b = p[ADA_P.b_min]
        elif b > p[ADA_P.b_max]:
            b = p[ADA_P.b_max]
        s[ADA_S.k_hat] = k
        s[ADA_S.b_hat] = b
        s[ADA_S.P11] = P11
        s[ADA_S.P12] = P12
        s[ADA_S.P22] = P22
        s[ADA_S.updates] += 1.0


@law
def ada_estimate(p, s, z, zd, f):
    """One RLS step for ``(k, b)`` on the ring of heights, velocities and forces (see the
    module doc): ``dF = k (-dz) + b (-dzdot)``."""
    n = int(p[ADA_P.window])
    i = int(s[ADA_S.idx])
    cnt = s[ADA_S.count]
    if cnt >= n:
        j = i - n
        if j < 0:
            j += ADA_RING
        f_old = s[ADA_S.fr + j]
        x1 = s[ADA_S.zr + j] - z               # -dz: pressing in is positive
        x2 = s[ADA_S.vr + j] - zd              # -dzdot
        y = f - f_old
        if f >= p[ADA_P.f_min] and f_old >= p[ADA_P.f_min]:
            # how well the model explains the force now (the transition guard's input)
            e0 = y - x1 * s[ADA_S.k_hat] - x2 * s[ADA_S.b_hat]
            s[ADA_S.e2] += p[ADA_P.alpha_g] * (e0 * e0 - s[ADA_S.e2])
        if (abs(x1) >= p[ADA_P.dz_min]
                and (abs(y) >= p[ADA_P.df_min] or abs(x1) >= p[ADA_P.dz_big])
                and f >= p[ADA_P.f_min] and f_old >= p[ADA_P.f_min]):
            _rls_update(p, s, x1, x2, y)
    s[ADA_S.zr + i] = z
    s[ADA_S.vr + i] = zd
    s[ADA_S.fr + i] = f
    i += 1
    if i >= ADA_RING:
        i = 0
    s[ADA_S.idx] = i
    s[ADA_S.count] = cnt + 1.0


@law
def ada_observe(p, s, z, zd, f):
    """The estimator's period (in the approach too: pressing onto a soft surface is the
    first excitation it sees) and the schedule for its estimate."""
    # the reading of period k is of the state at k - 1 (one period of sensor latency):
    # regress it on the height and velocity of the period before
    if s[ADA_S.count] == 0.0:
        s[ADA_S.z_last] = z
        s[ADA_S.zd_last] = zd
    ada_estimate(p, s, s[ADA_S.z_last], s[ADA_S.zd_last], f)
    s[ADA_S.z_last] = z
    s[ADA_S.zd_last] = zd
    ada_schedule(p, s)


@law
def adaptive_step(p, s, dp, ds, z, zd, f_ref, f):
    """One period of the adaptive DFC: the z setpoint ``x_f`` [m] (``p``, ``s``:
    :data:`ADA_P`, :data:`ADA_S`; ``dp``, ``ds``: the DFC's, whose integral and reference
    it uses with the scheduled gains)."""
    ada_observe(p, s, z, zd, f)
    K = p[ADA_P.K]
    c = 1.0 / s[ADA_S.k_hat]
    ze = z + f * c
    if s[ADA_S.anchored] == 0.0:
        s[ADA_S.anchored] = 1.0
        s[ADA_S.ze] = ze
        s[ADA_S.ze0] = ze
        s[ADA_S.fr0] = f_ref
        s[ADA_S.c0] = c
        s[ADA_S.x_prev] = ds[DFC_S.z_ref_m] - ds[DFC_S.integral_m]
    else:
        s[ADA_S.ze] += p[ADA_P.alpha_e] * (ze - s[ADA_S.ze])
    u = 0.0
    if p[ADA_P.ff] != 0.0:
        u -= f_ref * (1.0 / K + c) - s[ADA_S.fr0] * (1.0 / K + s[ADA_S.c0])
    if p[ADA_P.ff_surf] != 0.0:
        u += s[ADA_S.ze] - s[ADA_S.ze0]
    s[ADA_S.u] = u
    # the DFC with the scheduled gains (its anti-windup), plus the feedforward
    x_f = dfc_pi(ds, s[ADA_S.kp], s[ADA_S.ki], p[ADA_P.dt], dp[DFC_P.limit], f_ref - f) + u
    rate = p[ADA_P.rate]
    if rate > 0.0:
        floor = s[ADA_S.x_prev] - rate * p[ADA_P.dt]
        if x_f < floor:
            ds[DFC_S.integral_m] -= floor - x_f       # back-calculated: no wind-up
            x_f = floor
    s[ADA_S.x_prev] = x_f
    return x_f


def adaptive_params(cfg, out: np.ndarray) -> None:
    """Fill :data:`ADA_P` from ``cfg.dfc_adaptive``, the nominal gains (the DFC section of
    the controller's row: ``dfc_tuned`` for the adaptive rows,
    :func:`~vaicam.control.dfc.dfc_config_for`) and the impedance's z stiffness and
    damping (``out[on]`` is set by the caller)."""
    from vaicam.control.dfc import dfc_config_for

    a = cfg.dfc_adaptive
    imp = cfg.impedance
    K = imp.k_trans_npm
    keq_nom = K * a.k_nominal_npm / (K + a.k_nominal_npm)
    nominal = dfc_config_for(cfg)
    out[ADA_P.K] = K
    out[ADA_P.D] = (imp.damping_ratio * math.sqrt(K) if imp.damping_mode == "paper"
                    else 2.0 * imp.damping_ratio * math.sqrt(K * a.mass_kg))
    out[ADA_P.m] = a.mass_kg
    out[ADA_P.wc_nom] = nominal.ki_mpns * keq_nom
    out[ADA_P.kp_keq] = nominal.kp_mpn * keq_nom
    out[ADA_P.g_stab] = a.stability_fraction
    out[ADA_P.delay] = a.delay_periods
    out[ADA_P.window] = float(a.window)
    out[ADA_P.lam] = a.forgetting
    out[ADA_P.p0_k] = (a.prior_std_k_npm / a.noise_n) ** 2
    out[ADA_P.p0_b] = (a.prior_std_b_nspm / a.noise_n) ** 2
    out[ADA_P.k_min] = a.k_min_npm
    out[ADA_P.k_max] = a.k_max_npm
    out[ADA_P.b_min] = a.b_min_nspm
    out[ADA_P.b_max] = a.b_max_nspm
    out[ADA_P.k0] = a.k_prior_npm
    out[ADA_P.b0] = a.b_prior_nspm
    out[ADA_P.dz_min] = a.excitation_m
    out[ADA_P.f_min] = a.contact_n
    out[ADA_P.ff] = 1.0 if a.feedforward else 0.0
    out[ADA_P.ff_surf] = 1.0 if a.surface_feedforward else 0.0
    dt = cfg.plant.timestep_s
    out[ADA_P.alpha_e] = 1.0 if a.surface_tau_s <= 0 else dt / (dt + a.surface_tau_s)
    out[ADA_P.rate] = a.rate_limit_mps
    out[ADA_P.dt] = dt
    out[ADA_P.resched] = 0.02
    out[ADA_P.noise] = a.noise_n
    out[ADA_P.p_floor] = a.relative_floor
    out[ADA_P.p_cap] = a.relative_cap
    out[ADA_P.df_min] = a.excitation_n
    out[ADA_P.dz_big] = a.excitation_big_m
    out[ADA_P.step] = a.step_factor
    out[ADA_P.ki_start] = cfg.dfc.ki_mpns
    out[ADA_P.guard2] = a.guard_n ** 2 if a.guard_n > 0 else math.inf
    out[ADA_P.alpha_g] = dt / (dt + a.guard_tau_s)
    out[ADA_P.rise] = math.exp(math.log(2.0) * dt / a.gain_doubling_s) if a.gain_doubling_s > 0 \
        else math.inf
