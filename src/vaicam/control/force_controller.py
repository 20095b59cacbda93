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

Safety on this path: a non-finite measurement holds the last command; the
residual is bounded by construction, re-checked, and replaced by 0 (plain DFC)
whenever the optimizer reports a non-finite model output (``fallback``).
"""

from __future__ import annotations

import math

import numpy as np

from vaicam.config import VaicamConfig
from vaicam.control.dfc import DirectForceController
from vaicam.ma.layouts import StateLayout

APPROACH, CONTACT = 0, 1


class ForceTrackingController:
    """DFC (+ optional residual optimizer) along the surface normal."""

    def __init__(self, cfg: VaicamConfig, optimizer=None, layout: StateLayout | None = None):
        self.cfg = cfg
        self.dt = cfg.plant.timestep_s
        self.dfc = DirectForceController(cfg.dfc, self.dt)
        self.optimizer = optimizer
        self.layout = layout
        if optimizer is not None and layout is None:
            raise ValueError("a residual optimizer needs the model's state layout")
        self._state = np.zeros(layout.n_state if layout else 0)
        self._has_v = layout is not None and "v_tan_mps" in layout.state_columns
        self.rho = cfg.optimizer.rho_m
        self._confirm_steps = max(1, round(cfg.dfc.contact_confirm_s / self.dt))
        self.exploration: np.ndarray | None = None  # per-contact-step residual (data collection)
        self.reset(0.0)

    def reset(self, z_start_m: float) -> None:
        self.mode = APPROACH
        self.z_cmd = z_start_m
        self.x_f = z_start_m
        self.residual = 0.0
        self.spread = 0.0
        self.fallback = False
        self._above = 0
        self.measurement_faults = 0
        self.fallback_steps = 0
        self._k_contact = 0
        if self.optimizer is not None:
            self.optimizer.reset()

    @property
    def in_contact_mode(self) -> bool:
        return self.mode == CONTACT

    def step(self, z_m: float, zdot_mps: float, v_tan_mps: float, f_z_n: float,
             f_ref_n: float) -> float:
        """One control period; returns the commanded z setpoint [m]."""
        if not (math.isfinite(f_z_n) and math.isfinite(z_m) and math.isfinite(zdot_mps)):
            self.measurement_faults += 1
            return self.z_cmd  # hold the last safe command
        if self.mode == APPROACH:
            return self._approach(f_z_n)
        x_f = self.dfc.step(f_ref_n, f_z_n)
        r = 0.0
        self.fallback = False
        if self.optimizer is not None:
            s = self._state
            s[0] = z_m
            s[1] = zdot_mps
            if self._has_v:
                s[2] = v_tan_mps
            s[-1] = f_z_n
            r = self.optimizer.step(s, x_f, f_ref_n)
            if not self.optimizer.last_ok or not (-self.rho <= r <= self.rho):
                r = 0.0
                self.fallback = True
                self.fallback_steps += 1
            self.spread = self.optimizer.last_spread_n if not self.fallback else float("nan")
        elif self.exploration is not None:
            r = self.exploration[min(self._k_contact, self.exploration.size - 1)]
        self._k_contact += 1
        self.x_f = x_f
        self.residual = r
        self.z_cmd = x_f + r
        return self.z_cmd

    def _approach(self, f_z_n: float) -> float:
        cfg = self.cfg.dfc
        if f_z_n > cfg.contact_threshold_n:
            self._above += 1
        else:
            self._above = 0
        if self._above >= self._confirm_steps:
            self.mode = CONTACT
            self.dfc.reset(self.z_cmd)
            return self.z_cmd
        self.z_cmd -= cfg.approach_speed_mps * self.dt
        self.x_f = self.z_cmd
        return self.z_cmd
