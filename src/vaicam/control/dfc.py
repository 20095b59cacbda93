"""Direct force control: a PI loop on the normal force (eq. DFC).

    x_f = x_r + Gamma (K_P dh + K_I * integral(dh dt)),   dh = h_r - h_e,
    Gamma = diag(0, 0, 1, 0, 0, 0)

Only z is force-controlled. Sign convention: ``f`` is the normal force the
tool exerts on the table (pressing > 0) and z points up, so a force *below* the
reference must move the setpoint *into* the surface (lower z):

    z_f = z_r - (K_P dh + K_I * integral(dh dt))

With the impedance stiffness K_d,z the loop is essentially an integrator with
time constant ``1 / (K_d,z K_I)`` (0.29 s with the paper's gains).
Anti-windup: the integral correction is clamped to ``+-integral_limit_m``
(conditional integration: the integrator stops when it is at the clamp and the
error would push it further).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vaicam.config import DFCConfig, VaicamConfig, dfc_tuned_section
from vaicam.jit import law, slots
from vaicam.registry import controller_info

DFC_P = slots("DFC_P", "kp ki dt limit")
DFC_S = slots("DFC_S", "integral_m z_ref_m saturated")


@law(inline=True)
def dfc_pi(s, kp, ki, dt, lim, dh):
    """The PI law with its anti-windup clamp for the force error ``dh = f_ref - f``, with
    the gains given (the DFC's own, or ``dfc_adaptive``'s scheduled ones): the z
    setpoint ``x_f`` [m] (``s``: :data:`DFC_S`)."""
    nxt = s[DFC_S.integral_m] + ki * dh * dt
    if nxt > lim:
        nxt = lim
        s[DFC_S.saturated] = 1.0
    elif nxt < -lim:
        nxt = -lim
        s[DFC_S.saturated] = 1.0
    else:
        s[DFC_S.saturated] = 0.0
    s[DFC_S.integral_m] = nxt
    return s[DFC_S.z_ref_m] - (kp * dh + nxt)


@law(inline=True)
def dfc_step(p, s, f_ref, f_meas):
    """One control period: the z setpoint ``x_f`` [m] (``s``: :data:`DFC_S`)."""
    return dfc_pi(s, p[DFC_P.kp], p[DFC_P.ki], p[DFC_P.dt], p[DFC_P.limit], f_ref - f_meas)


@law(inline=True)
def dfc_reset(s, z_ref):
    """Start the force loop around the reference height ``z_ref`` (e.g. at contact)."""
    s[DFC_S.integral_m] = 0.0
    s[DFC_S.z_ref_m] = z_ref
    s[DFC_S.saturated] = 0.0


def dfc_config_for(cfg: VaicamConfig) -> DFCConfig:
    """The DFC section ``cfg.episode.controller`` runs with: ``cfg.dfc``, with the PI
    gains of the section its registry row names (``dfc_gains``: ``dfc_tuned`` for the
    tuned DFC, whose gains come from the section of the plant profile it runs on,
    :func:`vaicam.config.dfc_tuned_section`); approach, contact and anti-windup settings
    always from ``cfg.dfc``."""
    section = controller_info(cfg.episode.controller).dfc_gains
    if section == "dfc":
        return cfg.dfc
    if section == "dfc_tuned":
        section = dfc_tuned_section(cfg.plant.hardware)
    gains = getattr(cfg, section)
    return dataclasses.replace(cfg.dfc, kp_mpn=gains.kp_mpn, ki_mpns=gains.ki_mpns)


def dfc_params(cfg: DFCConfig, dt_s: float, out: np.ndarray) -> None:
    out[DFC_P.kp] = cfg.kp_mpn
    out[DFC_P.ki] = cfg.ki_mpns
    out[DFC_P.dt] = dt_s
    out[DFC_P.limit] = cfg.integral_limit_m


class DirectForceController:
    """PI force loop along z with anti-windup. Explicit state: the integral and z_r.

    ``p``, ``s``: views of a parent's vectors (the force controller embeds its DFC);
    None: own arrays.
    """

    def __init__(self, cfg: DFCConfig, dt_s: float, p: np.ndarray | None = None,
                 s: np.ndarray | None = None):
        self.cfg = cfg
        self.dt = dt_s
        self.p = np.zeros(DFC_P.N) if p is None else p
        self.s = np.zeros(DFC_S.N) if s is None else s
        dfc_params(cfg, dt_s, self.p)

    integral_m = property(lambda self: float(self.s[DFC_S.integral_m]),
                          lambda self, v: self.s.__setitem__(DFC_S.integral_m, v))
    z_ref_m = property(lambda self: float(self.s[DFC_S.z_ref_m]),
                       lambda self, v: self.s.__setitem__(DFC_S.z_ref_m, v))
    saturated = property(lambda self: bool(self.s[DFC_S.saturated]))

    def reset(self, z_ref_m: float) -> None:
        """Start the force loop around the reference height ``z_ref_m`` (e.g. at contact)."""
        dfc_reset(self.s, float(z_ref_m))

    def step(self, f_ref_n: float, f_meas_n: float) -> float:
        """One control period: returns the z setpoint ``x_f`` [m]."""
        return float(dfc_step(self.p, self.s, float(f_ref_n), float(f_meas_n)))

    def copy(self) -> DirectForceController:
        """An independent DFC with this one's gains and state (a preview)."""
        return DirectForceController(self.cfg, self.dt, self.p.copy(), self.s.copy())
