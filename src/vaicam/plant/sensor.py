"""The plant's measurement and friction arithmetic as laws: the F/T read-out, the encoder
model, the tip-table friction force (:mod:`vaicam.jit`; the same numbers compiled or not).

:class:`~vaicam.plant.plant.Plant` and the closed loop (:mod:`vaicam.rollout.loop`) call
them between MuJoCo's ``mj_step1`` and ``mj_step2``:

* :func:`sense` (after ``mj_step1`` / ``mj_jacSite``): the tip twist ``J qd``, the F/T
  sensor rotated to the world frame and compensated for the tool's weight, the noise
  sample, the optional first-order low-pass, the tangential force and the encoder model;
* :func:`friction` (before ``mj_step2``): the regularised Coulomb force at the tip's
  lowest point as a Cartesian force on the tool (:mod:`vaicam.plant.contact`).

On the ``fci`` plant (``plant.hardware``) :func:`sense` also models the F/T sensor's own
latency and filter (a Bota sensor at 1 kHz: its FIR low-pass as a moving average of the
last ``ft_taps`` samples, then ``ft_lat`` periods of transport), and the blocks ``fci``
of the vectors hold the FCI's command path (:mod:`vaicam.plant.fci`).
"""

from __future__ import annotations

import math

import numpy as np

from vaicam.jit import law, slots
from vaicam.plant.fci import FCI_P, FCI_S

#: Samples the ``fci`` F/T sensor's ring holds (latency + taps <= this).
FT_RING = 16
#: Parameters: the tool's weight [N], the low-pass coefficient (1: off), friction mu, the
#: regularisation speed, the tip radius, native friction (1: MuJoCo's own), the encoder
#: model (on, resolution, noise std), the period, mu varying along the path (1: the
#: profile of ``mu_profile``), the profile's start and step along y; the ``fci`` plant's
#: F/T sensor (``ft_taps``: 0 = the ideal plant's read-out, >= 1 the moving average;
#: ``ft_lat``: whole periods of transport latency) and its command path (block ``fci``).
PL_P = slots("PL_P", "tool_weight lp_alpha mu v_s tip_r native encoder enc_res enc_std dt "
                     f"mu_varies y0 dy ft_taps ft_lat fci:{FCI_P.N}")
#: State: the contact normal force after the last ``mj_step2``, the friction force's
#: magnitude and vector, the filter, this period's reading, the tangential F/T force, the
#: true normal force and contact flag, the tip twist, the wrench on the environment, the
#: controller's view of the tip (encoder model), its tangential speed, the encoder errors;
#: the ``fci`` F/T sensor (the ring of its last raw samples, the newest's index, started)
#: and the command path's state (block ``fci``).
PL_S = slots("PL_S", "fn f_fric fric:2 f_filt f_meas f_t f_true in_contact v_tan twist:6 "
                     "wrench:6 pos_meas:3 twist_meas:6 enc_e:7 enc_prev:7 enc_first "
                     f"ft_ring:{FT_RING} ft_head ft_init fci:{FCI_S.N}")


@law(inline=True)
def norm2(x, y):
    """``sqrt(x^2 + y^2)`` (one rounding per operation; no overflow at these magnitudes)."""
    return math.sqrt(x * x + y * y)


@law
def sense(p, s, jac, qd, ft_rot, ft_force, ft_torque, noise):
    """The measurements of this period (after ``mj_step1``; ``jac`` (6, 7) of the tip,
    ``ft_rot`` (3, 3) of the sensor site, ``ft_force`` / ``ft_torque`` (3,) the sensor's
    readings in its frame, ``noise`` this period's F/T noise sample [N]); returns the
    normal-force reading. MuJoCo's force sensor reports the force the tool exerts on its
    parent (link7); tool statics give ``F_sensor = -(F_env_on_tool + m g)``, so the wrench
    the tool exerts on the environment is ``F_sensor + m g``. The tool's inertial force
    ``m a`` is not compensated, as on a real statically calibrated F/T sensor."""
    tw = s[PL_S.twist:PL_S.twist + 6]
    for i in range(6):
        acc = 0.0
        for j in range(7):
            acc += jac[i, j] * qd[j]
        tw[i] = acc
    w = s[PL_S.wrench:PL_S.wrench + 6]
    for i in range(3):
        w[i] = (ft_rot[i, 0] * ft_force[0] + ft_rot[i, 1] * ft_force[1]) + ft_rot[i, 2] * ft_force[2]
        w[3 + i] = ((ft_rot[i, 0] * ft_torque[0] + ft_rot[i, 1] * ft_torque[1])
                    + ft_rot[i, 2] * ft_torque[2])
    fz = w[2] - p[PL_P.tool_weight]
    w[2] = fz
    if p[PL_P.ft_taps] > 0.0:                 # the fci plant's sensor: filter, latency
        f_meas = ft_sensor(p, s, -fz) + noise
    else:
        f_meas = -fz + noise                  # pressing on the table = force along -z
    if p[PL_P.lp_alpha] < 1.0:
        s[PL_S.f_filt] += p[PL_P.lp_alpha] * (f_meas - s[PL_S.f_filt])
        f_meas = s[PL_S.f_filt]
    s[PL_S.f_meas] = f_meas
    s[PL_S.f_t] = norm2(w[0], w[1])
    s[PL_S.f_true] = s[PL_S.fn]
    s[PL_S.in_contact] = 1.0 if s[PL_S.fn] > 0.0 else 0.0
    return f_meas


@law(inline=True)
def ft_sensor(p, s, f):
    """The ``fci`` plant's F/T sensor on the raw normal force ``f``: into its ring of the
    last :data:`FT_RING` samples, out the moving average of ``ft_taps`` samples that are
    ``ft_lat`` periods old (the sensor's FIR low-pass, then the transport). The first
    call fills the ring with ``f`` (a sensor at rest)."""
    ring = s[PL_S.ft_ring:PL_S.ft_ring + FT_RING]
    if s[PL_S.ft_init] == 0.0:
        for i in range(FT_RING):
            ring[i] = f
        s[PL_S.ft_init] = 1.0
    h = int(s[PL_S.ft_head]) + 1
    if h >= FT_RING:
        h = 0
    ring[h] = f
    s[PL_S.ft_head] = h
    taps = int(p[PL_P.ft_taps])
    j = h - int(p[PL_P.ft_lat])
    acc = 0.0
    for _ in range(taps):
        if j < 0:
            j += FT_RING
        acc += ring[j]
        j -= 1
    return acc / taps


@law
def encode(p, s, q, jac, pos, noise7):
    """The controller's view of the tip from quantised, noisy joint angles (``plant.encoder_
    model``): ``e = round(q / res) res - q + n`` to first order through the Jacobian, the
    twist from the encoder positions differentiated over one period, into ``pos_meas`` /
    ``twist_meas`` (``noise7``: this period's 7 standard-normal samples)."""
    res = p[PL_P.enc_res]
    std = p[PL_P.enc_std]
    e = s[PL_S.enc_e:PL_S.enc_e + 7]
    ep = s[PL_S.enc_prev:PL_S.enc_prev + 7]
    for i in range(7):
        v = 0.0
        if res > 0.0:
            v = np.rint(q[i] / res) * res - q[i]
        if std > 0.0:
            v += std * noise7[i]
        e[i] = v
    if s[PL_S.enc_first] == 0.0:
        for i in range(7):
            ep[i] = e[i]
        s[PL_S.enc_first] = 1.0
    pm = s[PL_S.pos_meas:PL_S.pos_meas + 3]
    tm = s[PL_S.twist_meas:PL_S.twist_meas + 6]
    tw = s[PL_S.twist:PL_S.twist + 6]
    dt = p[PL_P.dt]
    for i in range(6):
        a = 0.0
        b = 0.0
        for j in range(7):
            a += jac[i, j] * e[j]
            b += jac[i, j] * ((e[j] - ep[j]) / dt)
        if i < 3:
            pm[i] = pos[i] + a
        tm[i] = tw[i] + b
    for i in range(7):
        ep[i] = e[i]


@law(inline=True)
def profile_at(profile, y0, dy, y):
    """Linear interpolation of ``profile`` (samples every ``dy`` from ``y0``) at ``y``."""
    last = profile.shape[0] - 2
    u = (y - y0) * (1.0 / dy)
    if not u > 0.0:
        return profile[0]
    i = int(u)
    if i > last:
        return profile[last + 1]
    t = u - i
    return profile[i] + t * (profile[i + 1] - profile[i])


@law
def coulomb(vx, vy, f_n, mu, v_s, out):
    """Regularised Coulomb friction ``-mu f_n tanh(|v|/v_s) v/|v|`` on the tangential
    velocity (vx, vy) into ``out`` (2,); returns its magnitude."""
    speed = norm2(vx, vy)
    if f_n <= 0.0 or speed < 1e-12:
        out[0] = 0.0
        out[1] = 0.0
        return 0.0
    mag = mu * f_n * math.tanh(speed / v_s)
    out[0] = -mag * vx / speed
    out[1] = -mag * vy / speed
    return mag


@law
def friction(p, s, pos, tw, com, xfrc, mu_profile):
    """The friction force on the tool (``xfrc`` (6,): ``xfrc_applied`` of the tool body,
    so that MuJoCo's F/T sensor sees it like a real one), or zeros without contact or
    with MuJoCo's native friction. ``pos`` / ``tw``: the tip position and twist; ``com``:
    the tool's centre of mass; ``mu_profile``: mu along y (used when ``p[mu_varies]``)."""
    if p[PL_P.native] != 0.0 or not s[PL_S.fn] > 0.0:
        for i in range(6):
            xfrc[i] = 0.0
        s[PL_S.f_fric] = 0.0
        return
    r = p[PL_P.tip_r]
    px = pos[0]
    py = pos[1]
    pz = pos[2] - r                  # the lowest point of the tip sphere
    vx = tw[0] - tw[4] * r           # v_point = v_tip + omega x (0, 0, -r)
    vy = tw[1] + tw[3] * r
    mu = p[PL_P.mu]
    if p[PL_P.mu_varies] != 0.0:
        mu = profile_at(mu_profile, p[PL_P.y0], p[PL_P.dy], py)
    fr = s[PL_S.fric:PL_S.fric + 2]
    s[PL_S.f_fric] = coulomb(vx, vy, s[PL_S.fn], mu, p[PL_P.v_s], fr)
    fx = fr[0]
    fy = fr[1]
    rx = px - com[0]                 # torque about the tool's CoM of (fx, fy, 0) at the point
    ry = py - com[1]
    rz = pz - com[2]
    xfrc[0] = fx
    xfrc[1] = fy
    xfrc[2] = 0.0
    xfrc[3] = -rz * fy
    xfrc[4] = rz * fx
    xfrc[5] = rx * fy - ry * fx
