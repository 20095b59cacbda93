"""The safety layer every joint-torque command passes through (libfranka-style).

Per step, in this order:

1. non-finite command -> rejected; the last safe command is held and the
   episode is flagged (``nonfinite_steps``);
2. torque-rate limit: each joint may change by at most ``tau_rate_max_nm_per_step``
   per control period (1 Nm per 1 ms = 1000 Nm/s, libfranka's limit);
3. saturation at the joint torque limits (87 / 12 Nm).

The normal-force limit and the workspace box are checked on measurements by
:meth:`SafetyLayer.check_state`; the episode reacts by retracting along the
normal and ending (see ``vaicam.rollout.episode``). Pass it the force the
supervisor vouches for (``ForceTrackingController.f_limit_n``: the accepted
reading, or a higher one confirmed by the next period), not the raw reading: a
one-period spike must not stop the robot, a real impact must.

Sensor sanity and model trust live in :mod:`vaicam.control.supervisor`; the
output invariants (finite commands, torque and torque-rate limits, residual
bound, force limit, workspace) are verified after each episode by
:func:`vaicam.control.supervisor.output_invariant_violations`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vaicam.config import SafetyConfig


@dataclass
class SafetyCounters:
    nonfinite_steps: int = 0
    torque_limit_hits: int = 0  # steps with at least one joint saturated
    rate_limit_hits: int = 0  # steps with at least one joint rate-limited
    force_limit_trips: int = 0
    workspace_trips: int = 0
    nonfinite_measurements: int = 0
    events: list[str] = field(default_factory=list)


class SafetyLayer:
    """Clamp, rate-limit and sanity-check joint torques; explicit state = last safe torque."""

    def __init__(self, cfg: SafetyConfig):
        self.cfg = cfg
        self.tau_max = np.asarray(cfg.tau_max_nm, dtype=float)
        self._tau_max_l = self.tau_max.tolist()
        self.rate = cfg.tau_rate_max_nm_per_step
        self.last_tau = np.zeros(7)
        self._lo = np.zeros(7)
        self._hi = np.zeros(7)
        self.ws_min = tuple(cfg.workspace_min_m)
        self.ws_max = tuple(cfg.workspace_max_m)
        self.counters = SafetyCounters()
        self.last_step_limited = False

    def reset(self, tau0: np.ndarray) -> None:
        """Start from ``tau0`` (e.g. the gravity torque at rest) so step 1 is not rate-limited."""
        np.clip(tau0, -self.tau_max, self.tau_max, out=self.last_tau)
        self.counters = SafetyCounters()

    def filter(self, tau: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Make ``tau`` safe into ``out`` (may alias ``tau``); updates the counters.

        Hot path: the usual period (finite, inside the rate window and the limits) is
        decided on plain floats; a limited or non-finite command takes the numpy
        path of :meth:`_filter_limited` (the same decisions and values either way).
        """
        try:
            t = tau.tolist()
            last = self.last_tau.tolist()
            total = 0.0
            for v in t:
                total += v
        except (AttributeError, TypeError):  # not a float array: the generic path
            return self._filter_limited(tau, out)
        if math.isfinite(total):
            r = self.rate
            for v, lt, m in zip(t, last, self._tau_max_l, strict=True):
                # v outside [max(lt - r, -m), min(lt + r, m)]
                if v < lt - r or v > lt + r or v < -m or v > m:
                    break
            else:
                if out is not tau:
                    out[:] = tau
                self.last_step_limited = False
                self.last_tau[:] = out
                return out
        return self._filter_limited(tau, out)

    def _filter_limited(self, tau: np.ndarray, out: np.ndarray) -> np.ndarray:
        """The reference implementation of :meth:`filter` (numpy ufuncs)."""
        c = self.counters
        if not math.isfinite(tau.sum()):
            c.nonfinite_steps += 1
            out[:] = self.last_tau
            self.last_step_limited = True
            return out
        lo, hi = self._lo, self._hi
        np.subtract(self.last_tau, self.rate, out=lo)
        np.add(self.last_tau, self.rate, out=hi)
        np.maximum(lo, -self.tau_max, out=lo)  # the window never leaves the torque limits
        np.minimum(hi, self.tau_max, out=hi)
        limited = bool((tau < lo).any() or (tau > hi).any())
        if limited:
            sat = bool((np.abs(tau) > self.tau_max).any())
            c.torque_limit_hits += sat
            c.rate_limit_hits += not sat or bool(((tau < lo) & (tau > -self.tau_max)).any()
                                                 or ((tau > hi) & (tau < self.tau_max)).any())
            np.maximum(tau, lo, out=out)
            np.minimum(out, hi, out=out)
        elif out is not tau:
            out[:] = tau
        self.last_step_limited = limited
        self.last_tau[:] = out
        return out

    def check_state(self, tip_pos_m: np.ndarray, f_z_n: float) -> str | None:
        """Return the name of a tripped measurement invariant, or None.

        Args:
            tip_pos_m: (3,) tip position, world frame.
            f_z_n: the normal force to check (the supervisor's ``f_limit_n``).
        """
        x, y, z = tip_pos_m.tolist() if isinstance(tip_pos_m, np.ndarray) else tip_pos_m
        if not (math.isfinite(f_z_n) and math.isfinite(x + y + z)):
            self.counters.nonfinite_measurements += 1
            return None  # the controller holds its command; not a stop by itself
        if f_z_n > self.cfg.force_limit_n:
            self.counters.force_limit_trips += 1
            return "force_limit"
        lo, hi = self.ws_min, self.ws_max
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
            self.counters.workspace_trips += 1
            return "workspace"
        return None
