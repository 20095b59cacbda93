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

The surface suite (issue 23; ``--surfaces suite`` of Experiment III)
--------------------------------------------------------------------
Beside the presets, three *families* that a polishing or inspection task meets,
each member drawn from a seed (:func:`draw_surface`; ``<family>_<seed>`` in the
catalogue, seeds :data:`SUITE_SEEDS`):

============  ==================================================================
``ramp``      a stiffness ramp along the path from a soft end to a stiff one: an
              explicit spring whose stiffness goes log-linearly from ``k_a`` to
              ``k_b``, one of them soft (log-uniform in [3e3, 3e4] N/m: a little
              softer than the pad up to three times ``soft``), the other stiff
              (log-uniform in [3e5, 5.2e6] N/m, up to wood), soft-to-stiff or
              stiff-to-soft with equal chance, between
              ``y_a`` (uniform in [-0.5, -0.1] m) and ``y_a + L`` (L uniform in
              [0.3, 0.8] m, at most 0.6 m), constant beyond; damping
              ``b = RAMP_DAMPING_RATIO sqrt(k)`` (1.2 sqrt(kg), between the
              catalogue's wood 0.88 and pad 1.41).
``patch``     a friction patchwork on the default table's own contact: the line
              cut into 3-6 bands (cuts uniform in [-0.6, 0.6] m) of mu uniform in
              [0.1, 0.6] each, blended over 0.05 m.
``wavy``      a slightly inclined, wavy table top on the default contact: its
              height along the path is ``slope y + amp sin(2 pi y / wavelength +
              phase)`` with slope uniform in [-5e-3, 5e-3] (+-3 mm over the
              1.2 m line), amp uniform in [0.1, 0.5] mm, wavelength uniform in
              [0.1, 0.4] m, phase uniform in [0, 2 pi): the surface is not where
              the reference (a flat table) assumes. The normal stays vertical
              (slopes of at most 3.2 %).
============  ==================================================================

The ranges were fixed before any run. Which members are training surfaces and
which are unseen is decided by the seed alone (:data:`SUITE_TRAIN_SEEDS`,
:data:`SUITE_UNSEEN_SEEDS`): ``SUITE_TRAINING`` = ``default`` + the families'
training seeds (the ``dma_suite`` data protocol and every tuning run use only
these), ``SUITE_UNSEEN`` = ``soft``, ``pad_mu`` + the families' unseen seeds.

How the plant realises a surface (MuJoCo solref per step, the friction lookup) is
described in :mod:`vaicam.plant.surface_profile`; this module is the catalogue only (no
simulator, no numpy arrays).
"""


from __future__ import annotations

import math
from dataclasses import dataclass, field

from vaicam.errors import ConfigError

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
class StiffnessRamp:
    """Stiffness log-linear from ``k_start_npm`` at ``y_start_m`` to ``k_end_npm`` at
    ``y_end_m``, constant beyond; damping ``damping_ratio * sqrt(k)`` [N s/m]."""

    y_start_m: float
    y_end_m: float
    k_start_npm: float
    k_end_npm: float
    damping_ratio: float

    def __post_init__(self) -> None:
        if not self.y_start_m < self.y_end_m:
            raise ConfigError("surface stiffness ramp: y_start_m must be below y_end_m")
        for k in (self.k_start_npm, self.k_end_npm):
            if not _K_MIN_NPM <= k <= _K_MAX_NPM:
                raise ConfigError(f"surface stiffness ramp: stiffness must be in "
                                  f"[{_K_MIN_NPM:g}, {_K_MAX_NPM:g}] N/m, got {k!r}")
        if not (math.isfinite(self.damping_ratio) and self.damping_ratio >= 0.0):
            raise ConfigError("surface stiffness ramp: damping_ratio must be >= 0")

    def material_at(self, y_m: float) -> Material:
        t = min(1.0, max(0.0, (y_m - self.y_start_m) / (self.y_end_m - self.y_start_m)))
        k = math.exp(math.log(self.k_start_npm)
                     + t * (math.log(self.k_end_npm) - math.log(self.k_start_npm)))
        return Material(k, self.damping_ratio * math.sqrt(k), None)


@dataclass(frozen=True)
class HeightProfile:
    """Where the table top is along the path, relative to its nominal height [m]:
    ``slope y + amp_m sin(2 pi y / wavelength_m + phase_rad)`` (the normal stays vertical)."""

    slope: float = 0.0
    amp_m: float = 0.0
    wavelength_m: float = 0.2
    phase_rad: float = 0.0

    def __post_init__(self) -> None:
        if not (abs(self.slope) <= 0.05 and 0.0 <= self.amp_m <= 0.005
                and 0.01 <= self.wavelength_m <= 10.0 and math.isfinite(self.phase_rad)):
            raise ConfigError("surface height: |slope| <= 0.05, amp_m in [0, 5 mm], "
                              "wavelength_m in [0.01, 10] m")

    def height_at(self, y_m: float) -> float:
        return self.slope * y_m + self.amp_m * math.sin(
            2.0 * math.pi * y_m / self.wavelength_m + self.phase_rad)


@dataclass(frozen=True)
class Surface:
    """A named table top: ``base`` everywhere (or the stiffness ramp), each patch over its
    band (later ones win); ``height``: the top is not flat (None: flat)."""

    name: str
    base: Material = field(default_factory=Material)
    patches: tuple[Patch, ...] = ()
    mu_ramp: MuRamp | None = None
    edge_m: float = 0.15
    description: str = ""
    stiffness_ramp: StiffnessRamp | None = None
    height: HeightProfile | None = None

    def __post_init__(self) -> None:
        mats = (self.base, *(p.material for p in self.patches))
        native = [m.stiffness_npm is None for m in mats]
        if any(native) and not all(native):
            raise ConfigError(f"surface {self.name!r}: the table's own contact "
                              "(stiffness_npm None) cannot be mixed with explicit stiffnesses")
        if self.stiffness_ramp is not None and self.base.stiffness_npm is None:
            raise ConfigError(f"surface {self.name!r}: a stiffness ramp needs an explicit "
                              "base stiffness")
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
        mat = self.base if self.stiffness_ramp is None else self.stiffness_ramp.material_at(y_m)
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


# ------------------------------------------------------------------ the suite
#: The families of the suite, with the salt of their seed stream.
FAMILIES = {"ramp": 231, "patch": 232, "wavy": 233}
RAMP_DAMPING_RATIO = 1.2
#: Seeds whose members are training surfaces, and seeds whose members are unseen.
SUITE_TRAIN_SEEDS = (0, 1)
SUITE_UNSEEN_SEEDS = (2, 3)
SUITE_SEEDS = SUITE_TRAIN_SEEDS + SUITE_UNSEEN_SEEDS


def draw_surface(family: str, seed: int) -> Surface:
    """The member ``<family>_<seed>`` of a family (module docstring), drawn from its seed."""
    import numpy as np

    if family not in FAMILIES:
        raise ConfigError(f"unknown surface family {family!r}; valid: {', '.join(FAMILIES)}")
    rng = np.random.default_rng([int(seed), FAMILIES[family]])
    name = f"{family}_{seed}"
    if family == "ramp":
        k_soft = float(math.exp(rng.uniform(math.log(3e3), math.log(3e4))))
        k_stiff = float(math.exp(rng.uniform(math.log(3e5), math.log(5.2e6))))
        ka, kb = (k_soft, k_stiff) if rng.uniform() < 0.5 else (k_stiff, k_soft)
        ya = float(rng.uniform(-0.5, -0.1))
        yb = min(0.6, ya + float(rng.uniform(0.3, 0.8)))
        ramp = StiffnessRamp(ya, yb, ka, kb, RAMP_DAMPING_RATIO)
        return Surface(name, ramp.material_at(ya), stiffness_ramp=ramp,
                       description=f"stiffness {ka:.3g} -> {kb:.3g} N/m over y in "
                                   f"[{ya:.2f}, {yb:.2f}] m")
    if family == "patch":
        n = int(rng.integers(3, 7))
        cuts = np.sort(rng.uniform(-0.6, 0.6, n - 1))
        mus = rng.uniform(0.1, 0.6, n)
        edges = [-1.0, *(float(c) for c in cuts), 1.0]
        patches = tuple(Patch(edges[i], edges[i + 1], Material(None, 0.0, float(mus[i])))
                        for i in range(1, n))
        return Surface(name, Material(None, 0.0, float(mus[0])), patches, edge_m=0.05,
                       description="mu " + " / ".join(f"{m:.2f}" for m in mus)
                                   + f" in {n} bands")
    h = HeightProfile(float(rng.uniform(-5e-3, 5e-3)), float(rng.uniform(1e-4, 5e-4)),
                      float(rng.uniform(0.1, 0.4)), float(rng.uniform(0.0, 2.0 * math.pi)))
    return Surface(name, height=h,
                   description=f"slope {h.slope * 1e3:+.1f} mm/m, waves {h.amp_m * 1e3:.2f} mm "
                               f"x {h.wavelength_m:.2f} m")


for _fam in FAMILIES:
    for _seed in SUITE_SEEDS:
        _s = draw_surface(_fam, _seed)
        SURFACES[_s.name] = _s
SURFACE_NAMES = tuple(SURFACES)
#: The suite's training surfaces (data and tuning) and its unseen ones (tests only).
SUITE_TRAINING: tuple[str, ...] = ("default", *(f"{f}_{k}" for f in FAMILIES
                                                for k in SUITE_TRAIN_SEEDS))
SUITE_UNSEEN: tuple[str, ...] = ("soft", "pad_mu", *(f"{f}_{k}" for f in FAMILIES
                                                     for k in SUITE_UNSEEN_SEEDS))
SUITE: tuple[str, ...] = SUITE_TRAINING + SUITE_UNSEEN


def get_surface(name: str) -> Surface:
    """The registered surface ``name`` (ConfigError listing the valid names otherwise)."""
    try:
        return SURFACES[name]
    except KeyError:
        raise ConfigError(f"plant.surface: unknown surface {name!r}; valid surfaces: "
                          f"{', '.join(SURFACE_NAMES)}") from None
