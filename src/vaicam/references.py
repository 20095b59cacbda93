"""Position and force references.

Position references move the tip in the table plane (x, y); the normal
direction z is force-controlled. Each reference is evaluated at ``tau``, the time
since the start of the motion, and writes position and velocity into
preallocated (2,) arrays (hot path, allocation-free).

- :class:`StaticWaypoint`: hold (x, y) for a given duration.
- :class:`LineReference`: straight line of given length at constant speed with
  smooth (raised-cosine velocity) start and stop of bounded acceleration.
- :class:`SineReference`: ``y = y_c - A cos(2 pi f tau)`` along the surface; the speed
  ``2 pi f A |sin(2 pi f tau)|`` sweeps ``[0, 2 pi f A]`` (DMA training data).
- :class:`SineForce`: ``f(tau) = m + a sin(2 pi f tau + phi)`` (constant when a = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class StaticWaypoint:
    x_m: float
    y_m: float
    duration_s: float

    def start(self) -> tuple[float, float]:
        return self.x_m, self.y_m

    def eval(self, tau: float, pos: np.ndarray, vel: np.ndarray) -> None:
        pos[0] = self.x_m
        pos[1] = self.y_m
        vel[0] = 0.0
        vel[1] = 0.0


@dataclass(frozen=True)
class LineReference:
    """Line from (x0, y0) along unit direction (ux, uy) over ``length_m`` at ``speed_mps``.

    The speed ramps up and down as a raised cosine of duration
    ``T_r = pi v / (2 a)`` (peak acceleration ``a``); if the line is too short
    to reach the cruise speed, the ramps are shortened and the cruise speed kept
    (the acceleration then exceeds ``accel_mps2``).
    """

    x0_m: float
    y0_m: float
    ux: float
    uy: float
    length_m: float
    speed_mps: float
    accel_mps2: float = 2.0

    @property
    def ramp_s(self) -> float:
        t_r = math.pi * self.speed_mps / (2.0 * self.accel_mps2)
        return min(t_r, self.length_m / self.speed_mps)  # ramp distance v T_r / 2 each

    @property
    def duration_s(self) -> float:
        t_r = self.ramp_s
        cruise = (self.length_m - self.speed_mps * t_r) / self.speed_mps
        return 2.0 * t_r + cruise

    def start(self) -> tuple[float, float]:
        return self.x0_m, self.y0_m

    def _s_and_v(self, tau: float) -> tuple[float, float]:
        v, t_r, total = self.speed_mps, self.ramp_s, self.duration_s
        if tau <= 0.0:
            return 0.0, 0.0
        if tau >= total:
            return self.length_m, 0.0
        if tau < t_r:  # v(t) = v (1 - cos(pi t / T_r)) / 2
            w = math.pi / t_r
            return 0.5 * v * (tau - math.sin(w * tau) / w), 0.5 * v * (1 - math.cos(w * tau))
        if tau > total - t_r:
            s_end, v_end = self._s_and_v_tail(total - tau)
            return self.length_m - s_end, v_end
        return 0.5 * v * t_r + v * (tau - t_r), v

    def _s_and_v_tail(self, rem: float) -> tuple[float, float]:
        v, t_r = self.speed_mps, self.ramp_s
        w = math.pi / t_r
        return 0.5 * v * (rem - math.sin(w * rem) / w), 0.5 * v * (1 - math.cos(w * rem))

    def eval(self, tau: float, pos: np.ndarray, vel: np.ndarray) -> None:
        s, v = self._s_and_v(tau)
        pos[0] = self.x0_m + self.ux * s
        pos[1] = self.y0_m + self.uy * s
        vel[0] = self.ux * v
        vel[1] = self.uy * v


@dataclass(frozen=True)
class SineReference:
    """Oscillation along y around ``y_c`` with amplitude ``A`` and frequency ``f``."""

    x_m: float
    y_center_m: float
    amplitude_m: float
    freq_hz: float
    duration_s: float

    @property
    def peak_speed_mps(self) -> float:
        return 2.0 * math.pi * self.freq_hz * self.amplitude_m

    def start(self) -> tuple[float, float]:
        return self.x_m, self.y_center_m - self.amplitude_m

    def eval(self, tau: float, pos: np.ndarray, vel: np.ndarray) -> None:
        w = 2.0 * math.pi * self.freq_hz
        pos[0] = self.x_m
        pos[1] = self.y_center_m - self.amplitude_m * math.cos(w * tau)
        vel[0] = 0.0
        vel[1] = self.amplitude_m * w * math.sin(w * tau)


@dataclass(frozen=True)
class SineForce:
    """Normal-force reference ``m + a sin(2 pi f tau + phi)`` [N]."""

    mean_n: float
    amp_n: float = 0.0
    freq_hz: float = 0.0
    phase_rad: float = 0.0

    def __call__(self, tau: float) -> float:
        if self.amp_n == 0.0:
            return self.mean_n
        return self.mean_n + self.amp_n * math.sin(2.0 * math.pi * self.freq_hz * tau
                                                   + self.phase_rad)


def line_for_speed(x_m: float, y_center_m: float, length_m: float, speed_mps: float,
                   accel_mps2: float) -> LineReference | None:
    """The test-set line along +y centred at ``y_center_m``; None for speed 0."""
    if speed_mps <= 0.0:
        return None
    return LineReference(x_m, y_center_m - length_m / 2, 0.0, 1.0, length_m, speed_mps, accel_mps2)
