"""Table surfaces whose normal stiffness and Coulomb friction change along the path.

Data model
----------
A :class:`Surface` is a base :class:`Material` plus :class:`Patch` es, bands of
the table top ``y_min_m <= y < y_max_m`` (world y, the direction of the test
line at x = ``episode.line_x_m``), each with its own material, and optionally a
:class:`MuRamp` (mu linear in y). A material has

- ``stiffness_npm``: the normal contact stiffness [N/m], i.e. the static slope
  dF_n / d(penetration); ``None`` = the table's own MuJoCo contact
  (``plant.contact_timeconst_s`` / ``contact_dampratio`` and the default solimp,
  exactly today's table: 5.17e6 N/m, see below);
- ``damping_nspm``: the normal contact damping [N s/m];
- ``mu``: the Coulomb coefficient of the regularised friction force
  (``vaicam.plant.contact``); ``None`` = ``plant.friction_mu``.

Presets (``SURFACES``; select with ``plant.surface``)
------------------------------------------------------

============  ==================================================================
``default``   today's table, bit-identical: MuJoCo contact solref
              (0.005 s, 1.0) / solimp (0.95, 0.99, 1 mm), constant
              ``mu = plant.friction_mu`` (0.2). Its static stiffness, measured
              and derived (K imp^2 / ((1 - imp) diagApprox), K = 1/(0.99 * 0.005)^2,
              imp = 0.95, diagApprox = 0.1426 1/kg), is 5.17e6 N/m.
``wood``      uniform wood as an explicit spring: 5.2e6 N/m (the default's
              stiffness, rounded up), 2000 N s/m, mu 0.2. The base of ``pad``.
``pad``       ``wood`` with a soft pad over y in [-0.2, 0.2] m (0.4 m wide,
              centred on the line's middle): 5000 N/m, 100 N s/m, mu 0.2. At
              12 N the pad compresses 2.4 mm (wood: 2.3 um); in series with the
              impedance stiffness K_d,z = 1700 N/m the force-per-setpoint slope
              drops from ~1700 to 1270 N/m (-25 %), and crossing an edge moves
              the surface by F/k, a disturbance the DFC must reject.
              Damping: contact mode of the ~3 kg Cartesian tip mass on the pad
              (~6.5 Hz) at damping ratio ~0.4. The edges are blended over
              ``edge_m`` = 0.15 m (fully soft for |y| < 0.125 m, wood for
              |y| > 0.275 m), see "Edges" below.
``mu_ramp``   the default table's stiffness (its own contact) with mu rising
              linearly from 0.1 at y = -0.6 m to 0.4 at y = +0.6 m (the test
              line), constant beyond; the mean 0.25 is close to the default 0.2.
``pad_mu``    ``pad`` + the ``mu_ramp`` friction: the "variable" surface.
``soft``      unseen, uniformly softer: 1e4 N/m, 150 N s/m, mu 0.2 (between the
              pad and wood: slope 1450 N/m in series with K_d,z, -15 %).
``slippery``  unseen: the default table's contact, mu 0.05 (below the trained
              range 0.1-0.4).
``rough``     unseen: the default table's contact, mu 0.5 (above it).
============  ==================================================================

``TRAINING_SURFACES`` (``default``, ``pad``, ``mu_ramp``) are the ones the
``dma_surf`` data protocol trains on; ``soft``, ``slippery`` and ``rough`` are
held out.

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

*Friction.* ``mu(y)`` of the contact point is a table lookup in
``Plant._apply_friction`` (1 mm grid, linear interpolation, no allocation); a
mu ramp is sampled exactly (not blended).
Surfaces with a constant mu use the constant path.

The native MuJoCo friction (``plant.contact_model = "native"``) supports only
the ``default`` surface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vaicam.errors import ConfigError

#: Constant MuJoCo impedance of every explicit-stiffness material (see module doc).
SPRING_IMPEDANCE = 0.01
#: Extent and resolution of the compiled profile along y (the table spans +-0.8 m).
PROFILE_Y_MIN_M = -0.8
PROFILE_Y_MAX_M = 0.8
PROFILE_STEP_M = 0.001
_K_MIN_NPM, _K_MAX_NPM = 100.0, 1e7


@dataclass(frozen=True)
class Material:
    """Contact properties of a piece of the table top.

    Attributes:
        stiffness_npm: normal stiffness dF_n/d(penetration) [N/m]; None = the
            table's own MuJoCo contact (``plant.contact_timeconst_s``, ~5.17e6 N/m).
        damping_nspm: normal damping [N s/m] (ignored when stiffness_npm is None).
        mu: Coulomb coefficient; None = ``plant.friction_mu`` (or the surface's ramp).
    """

    stiffness_npm: float | None = None
    damping_nspm: float = 0.0
    mu: float | None = None

    def __post_init__(self) -> None:
        k = self.stiffness_npm
        if k is not None and not (_K_MIN_NPM <= k <= _K_MAX_NPM):
            raise ConfigError(f"surface material: stiffness_npm must be in "
                              f"[{_K_MIN_NPM:g}, {_K_MAX_NPM:g}] N/m, got {k!r}")
        if not (math.isfinite(self.damping_nspm) and self.damping_nspm >= 0.0):
            raise ConfigError(f"surface material: damping_nspm must be >= 0, got "
                              f"{self.damping_nspm!r}")
        if self.mu is not None and not (0.0 <= self.mu <= 2.0):
            raise ConfigError(f"surface material: mu must be in [0, 2], got {self.mu!r}")


@dataclass(frozen=True)
class Patch:
    """A band ``y_min_m <= y < y_max_m`` of the table top (world y) made of ``material``."""

    y_min_m: float
    y_max_m: float
    material: Material

    def __post_init__(self) -> None:
        if not self.y_min_m < self.y_max_m:
            raise ConfigError(f"surface patch: y_min_m {self.y_min_m} must be below "
                              f"y_max_m {self.y_max_m}")


@dataclass(frozen=True)
class MuRamp:
    """mu linear from ``mu_start`` at ``y_start_m`` to ``mu_end`` at ``y_end_m``, constant beyond."""

    y_start_m: float
    y_end_m: float
    mu_start: float
    mu_end: float

    def __post_init__(self) -> None:
        if not self.y_start_m < self.y_end_m:
            raise ConfigError("surface mu ramp: y_start_m must be below y_end_m")
        for mu in (self.mu_start, self.mu_end):
            if not 0.0 <= mu <= 2.0:
                raise ConfigError(f"surface mu ramp: mu must be in [0, 2], got {mu!r}")

    def mu_at(self, y_m: float) -> float:
        t = min(1.0, max(0.0, (y_m - self.y_start_m) / (self.y_end_m - self.y_start_m)))
        return self.mu_start + t * (self.mu_end - self.mu_start)


@dataclass(frozen=True)
class Surface:
    """A named table top: ``base`` everywhere, each patch over its band (later ones win)."""

    name: str
    base: Material = field(default_factory=Material)
    patches: tuple[Patch, ...] = ()
    mu_ramp: MuRamp | None = None
    edge_m: float = 0.15
    description: str = ""

    def __post_init__(self) -> None:
        mats = (self.base, *(p.material for p in self.patches))
        native = [m.stiffness_npm is None for m in mats]
        if any(native) and not all(native):
            raise ConfigError(f"surface {self.name!r}: the table's own contact "
                              "(stiffness_npm None) cannot be mixed with explicit stiffnesses")
        if self.mu_ramp is not None and any(m.mu is not None for m in mats):
            raise ConfigError(f"surface {self.name!r}: with a mu ramp, every material's mu "
                              "must be None")
        if not 0.0 <= self.edge_m <= 0.2:
            raise ConfigError(f"surface {self.name!r}: edge_m must be in [0, 0.2] m")

    @property
    def native_stiffness(self) -> bool:
        """True when the table keeps its own MuJoCo contact (no runtime solref update)."""
        return self.base.stiffness_npm is None

    def material_at(self, y_m: float) -> Material:
        """The material of the band containing ``y_m`` (no edge blending)."""
        mat = self.base
        for p in self.patches:
            if p.y_min_m <= y_m < p.y_max_m:
                mat = p.material
        return mat

    def stiffness_npm_at(self, y_m: float) -> float | None:
        """Configured normal stiffness at ``y_m`` [N/m] (None: the table's own contact)."""
        return self.material_at(y_m).stiffness_npm

    def mu_at(self, y_m: float, default_mu: float) -> float:
        """Configured Coulomb coefficient at ``y_m`` (no edge blending)."""
        if self.mu_ramp is not None:
            return self.mu_ramp.mu_at(y_m)
        mu = self.material_at(y_m).mu
        return default_mu if mu is None else mu

    def compile(self, default_mu: float) -> SurfaceProfile:
        """Sample the surface on the plant's lookup grid (edges blended over ``edge_m``)."""
        return SurfaceProfile.build(self, default_mu)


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
            c = _blend(np.array([1.0 / m.stiffness_npm for m in mats]), surface.edge_m)
            # Damping is blended as b / sqrt(k) (= 2 zeta sqrt(m), a damping ratio), not
            # as b: a linear blend of b would put the stiff side's damping on the soft
            # middle of an edge (over-damped: the tip then lags the rising surface).
            b = _blend(np.array([m.damping_nspm / math.sqrt(m.stiffness_npm) for m in mats]),
                       surface.edge_m)
            comp, damp = tuple(float(v) for v in c), tuple(float(v) for v in b)
            k_varies = bool(np.ptp(c) > 0 or np.ptp(b) > 0)
        mu_varies = bool(np.ptp(mu) > 0)
        return SurfaceProfile(surface, comp, damp, tuple(float(v) for v in mu), k_varies,
                              mu_varies, float(mu[0]))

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


# ---------------------------------------------------------------- the registry
WOOD = Material(5.2e6, 2000.0, None)
PAD = Material(5000.0, 100.0, None)
SOFT = Material(1.0e4, 150.0, None)
PAD_PATCH = Patch(-0.2, 0.2, PAD)
LINE_MU_RAMP = MuRamp(-0.6, 0.6, 0.1, 0.4)

SURFACES: dict[str, Surface] = {s.name: s for s in (
    Surface("default", description="today's table: MuJoCo contact, mu = plant.friction_mu"),
    Surface("wood", WOOD, description="uniform wood, explicit 5.2e6 N/m spring"),
    Surface("pad", WOOD, (PAD_PATCH,), description="wood + 5000 N/m pad over |y| < 0.2 m"),
    Surface("mu_ramp", mu_ramp=LINE_MU_RAMP,
            description="default stiffness, mu 0.1 -> 0.4 along y in [-0.6, 0.6] m"),
    Surface("pad_mu", WOOD, (PAD_PATCH,), mu_ramp=LINE_MU_RAMP,
            description="pad + mu ramp (the variable surface)"),
    Surface("soft", SOFT, description="unseen: uniform 1e4 N/m"),
    Surface("slippery", Material(None, 0.0, 0.05), description="unseen: mu 0.05"),
    Surface("rough", Material(None, 0.0, 0.5), description="unseen: mu 0.5"),
)}
SURFACE_NAMES: tuple[str, ...] = tuple(SURFACES)
#: Surfaces of the ``dma_surf`` training protocol; the others are unseen.
TRAINING_SURFACES: tuple[str, ...] = ("default", "pad", "mu_ramp")
UNSEEN_SURFACES: tuple[str, ...] = ("soft", "slippery", "rough")


def get_surface(name: str) -> Surface:
    """The registered surface ``name`` (ConfigError listing the valid names otherwise)."""
    try:
        return SURFACES[name]
    except KeyError:
        raise ConfigError(f"plant.surface: unknown surface {name!r}; valid surfaces: "
                          f"{', '.join(SURFACE_NAMES)}") from None
