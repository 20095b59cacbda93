"""How the plant realises a surface of :mod:`vaicam.surfaces` (the catalogue).

How the plant realises a surface
--------------------------------
*Stiffness.* MuJoCo's soft contact with a negative solref ``(-k_d, -b_d)`` and
a constant impedance ``solimp = (d, d, ...)`` gives the reference acceleration
``a_ref = -(k_d r + b_d v) / d`` and the regulariser ``R = (1 - d) A0 / d``
(``A0`` = the constraint's ``diagApprox``, for the tip-table contact the tool
body's translational ``body_invweight0``, configuration-independent). At rest
(zero constraint acceleration) the normal force is ``a_ref / R``, so with

    k_d = k (1 - d) A0,   b_d = b (1 - d) A0

the contact is exactly ``f_n = k r + b v`` (r = penetration) statically. Out of
equilibrium MuJoCo blends it with the rigid constraint:
``f_n = (R F_spring + A F_push) / (R + A)``; with ``d = SPRING_IMPEDANCE = 0.01``
(R ~ 99 A) the contact is a Kelvin-Voigt spring-damper to ~1 %. Measured on the
pressed tip: 5000 / 2e4 / 2e5 / 1e6 N/m configured -> the same to 4 digits;
stable while sliding at 0.5 m/s up to the wood stiffness with damping >= 500
N s/m (0 N s/m at 5e6 N/m is not).

*Where.* One table geom, its solref set before every ``mj_step1`` from the
surface's profile at the tip's predicted y (1 ms ahead; the tip and table geoms
get the same values, so MuJoCo's solref mixing is irrelevant). Separate boxes
tiling the top would put a box edge under a tip that is millimetres deep in a
pad: the sphere-edge contact has a slanted normal and the hard neighbour would
see the whole pad compression as penetration (a ~1 kN impulse).

*Edges.* The profile is blended over ``edge_m`` (default 0.15 m) at patch
boundaries with a C1 S-curve (a step convolved with a triangle) in compliance
1/k, so the equilibrium penetration F/k follows a smooth ramp, like a chamfered
pad edge; damping is blended as b/sqrt(k) (a damping ratio: blending b itself
over-damps the soft middle of an edge and the tip then lags the rising
surface); mu linearly (same S-curve). Leaving the pad, the tip must climb the
pad's compression (2.4 mm at 12 N) before the surface turns rigid; measured
with the DFC at 12 N along the 1.2 m line at 0.5 m/s: edge 0.05 m -> tip
launched, force-limit stop (58 N); 0.10 m -> 26 N peak, 3 steps without
contact; 0.15 m -> 17 N peak, no loss (0.1 m/s: 13.4 N peak). A log-k blend
was worse (61 N at 0.05 m, 55 N at 0.10 m).

*Height* (the ``wavy`` family of :mod:`vaicam.surfaces`). The table top's height
along the path, sampled on the same grid (:attr:`SurfaceProfile.height_m`); the plant
sets the table's height under the tip before every ``mj_step1``, like the stiffness.

*Friction.* ``mu(y)`` of the contact point is a table lookup in
``vaicam.plant.sensor.friction`` (1 mm grid, linear interpolation, no allocation); a
mu ramp is sampled exactly (not blended).
Surfaces with a constant mu use the constant path.

The native MuJoCo friction (``plant.contact_model = "native"``) supports only
the ``default`` surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vaicam.surfaces import Surface

#: Constant MuJoCo impedance of every explicit-stiffness material (see module doc).
SPRING_IMPEDANCE = 0.01
#: Extent and resolution of the compiled profile along y (the table spans +-0.8 m).
PROFILE_Y_MIN_M = -0.8
PROFILE_Y_MAX_M = 0.8
PROFILE_STEP_M = 0.001


def _blend(values: np.ndarray, width_m: float) -> np.ndarray:
    """Two moving averages over ``width_m / 2``: a step becomes a C1 S-curve of ``width_m``.

    (Piecewise quadratic, the step convolved with a triangle: bounded curvature
    4 D / width^2 for a step D, where a linear ramp would have a kink.)
    """
    return _box_filter(_box_filter(values, 0.5 * width_m), 0.5 * width_m)


def _box_filter(values: np.ndarray, width_m: float) -> np.ndarray:
    """Moving average over ``width_m`` (edge-padded): a step becomes a linear ramp.

    Samples whose whole window is constant keep their exact value (no rounding),
    so a patch's interior has exactly its configured value.
    """
    n = int(round(width_m / PROFILE_STEP_M))
    if n < 2:
        return values
    n |= 1  # odd: centred
    pad = n // 2
    padded = np.concatenate([np.full(pad, values[0]), values, np.full(pad, values[-1])])
    csum = np.concatenate([[0.0], np.cumsum(padded)])
    smooth = (csum[n:] - csum[:-n]) / n
    # number of value changes inside each window (integer-exact)
    changes = np.concatenate([[0], np.cumsum(padded[1:] != padded[:-1])])
    in_window = changes[n - 1:] - changes[:-(n - 1)]
    return np.where(in_window > 0, smooth, values)


@dataclass(frozen=True)
class SurfaceProfile:
    """A surface sampled every ``PROFILE_STEP_M`` along y, for the plant's hot path.

    Python lists (not arrays): indexing a list with an int is several times cheaper
    than indexing a numpy array from Python.
    """

    surface: Surface
    compliance_mpn: tuple[float, ...]   # 1/k; empty for the table's own contact
    damping_per_sqrt_k: tuple[float, ...]   # b / sqrt(k) [sqrt(kg)]
    mu: tuple[float, ...]
    stiffness_varies: bool
    mu_varies: bool
    mu_constant: float
    #: the table top's height relative to its nominal one [m] (empty: flat)
    height_m: tuple[float, ...] = ()

    @staticmethod
    def build(surface: Surface, default_mu: float) -> SurfaceProfile:
        n = int(round((PROFILE_Y_MAX_M - PROFILE_Y_MIN_M) / PROFILE_STEP_M)) + 1
        ys = PROFILE_Y_MIN_M + PROFILE_STEP_M * np.arange(n)
        mats = [surface.material_at(float(y)) for y in ys]
        if surface.mu_ramp is not None:
            mu = np.array([surface.mu_ramp.mu_at(float(y)) for y in ys])
        else:
            mu = _blend(np.array([default_mu if m.mu is None else m.mu for m in mats]),
                             surface.edge_m)
        if surface.native_stiffness:
            comp: tuple[float, ...] = ()
            damp: tuple[float, ...] = ()
            k_varies = False
        else:
            # A stiffness ramp (without patches) is sampled exactly: it is its own smooth
            # transition. Patch edges are blended:
            width = 0.0 if surface.stiffness_ramp is not None and not surface.patches \
                else surface.edge_m
            c = _blend(np.array([1.0 / m.stiffness_npm for m in mats]), width)
            # Damping is blended as b / sqrt(k) (= 2 zeta sqrt(m), a damping ratio), not
            # as b: a linear blend of b would put the stiff side's damping on the soft
            # middle of an edge (over-damped: the tip then lags the rising surface).
            b = _blend(np.array([m.damping_nspm / math.sqrt(m.stiffness_npm) for m in mats]),
                       width)
            comp, damp = tuple(float(v) for v in c), tuple(float(v) for v in b)
            k_varies = bool(np.ptp(c) > 0 or np.ptp(b) > 0)
        mu_varies = bool(np.ptp(mu) > 0)
        height: tuple[float, ...] = ()
        if surface.height is not None:
            height = tuple(surface.height.height_at(float(y)) for y in ys)
        return SurfaceProfile(surface, comp, damp, tuple(float(v) for v in mu), k_varies,
                              mu_varies, float(mu[0]), height)

    @property
    def height_varies(self) -> bool:
        """True when the table top is not flat (its height is set under the tip)."""
        return bool(self.height_m)

    def height_at(self, y_m: float) -> float:
        """The table top's height relative to its nominal one at ``y_m`` [m] (hot path)."""
        if not self.height_m:
            return 0.0
        i, t = self._cell(y_m)
        h = self.height_m
        return h[i] + t * (h[i + 1] - h[i])

    @staticmethod
    def _cell(y_m: float) -> tuple[int, float]:
        u = (y_m - PROFILE_Y_MIN_M) * (1.0 / PROFILE_STEP_M)
        last = int(round((PROFILE_Y_MAX_M - PROFILE_Y_MIN_M) / PROFILE_STEP_M)) - 1
        if u <= 0.0:
            return 0, 0.0
        i = int(u)
        if i > last:
            return last, 1.0
        return i, u - i

    def mu_at(self, y_m: float) -> float:
        """Blended mu at ``y_m`` (linear interpolation on the grid; hot path)."""
        i, t = self._cell(y_m)
        m = self.mu
        return m[i] + t * (m[i + 1] - m[i])

    def spring_at(self, y_m: float) -> tuple[float, float]:
        """Blended (stiffness [N/m], damping [N s/m]) at ``y_m`` (explicit materials only)."""
        i, t = self._cell(y_m)
        c, q = self.compliance_mpn, self.damping_per_sqrt_k
        k = 1.0 / (c[i] + t * (c[i + 1] - c[i]))
        return k, (q[i] + t * (q[i + 1] - q[i])) * math.sqrt(k)


def spring_solref(stiffness_npm: float, damping_nspm: float, diag_approx: float,
                  impedance: float = SPRING_IMPEDANCE) -> tuple[float, float]:
    """MuJoCo's direct solref ``(-k_d, -b_d)`` that makes the contact ``f = k r + b v``."""
    s = (1.0 - impedance) * diag_approx
    return -stiffness_npm * s, -damping_nspm * s


def spring_solimp(impedance: float = SPRING_IMPEDANCE) -> tuple[float, float, float, float, float]:
    """Constant impedance ``d`` (dmin = dmax), so the stiffness does not depend on penetration."""
    return (impedance, impedance, 0.001, 0.5, 2.0)


def compile_surface(surface: Surface, default_mu: float) -> SurfaceProfile:
    """Sample ``surface`` on the plant's lookup grid (edges blended over ``edge_m``)."""
    return SurfaceProfile.build(surface, default_mu)
