"""Data-collection protocols: SMA, DMA and the 110-line test set (docs/design.md section 11).

Each protocol is a list of :class:`EpisodePlan` drawn from a seeded generator
(one ``SeedSequence`` child per episode), so the same seed gives the same
dataset whatever the number of workers or the order in which episodes finish.

``sma``   static waypoints on the table, sinusoidal force references with random
          mean, amplitude and frequency, the amplitude exaggerated beyond what the
          DFC tracks. 10 episodes (9 train / 1 validation) at ``paper``.
``dma``   sinusoidal position references ``y = -A cos(2 pi f t)`` along the surface
          whose speed sweeps ``[0, v_peak]``, with ``v_peak`` spread over
          [0.15, 0.6] m/s across the 20 training episodes, so the whole test range
          (0 to 0.5 m/s) is covered several times, at every phase of the exaggerated
          force references; 30 s each (600 k transitions at 1 kHz before
          subsampling, more than the ensemble needs — see ``EnsembleConfig``).
          Validation: 11 episodes, one per test speed (``v_peak`` = that speed).
``dma_surf`` DMA training data on varied surfaces (DMA-P, issue 8): the ``dma``
          plans (same sizes, its own seed stream) with ``params["surface"]``
          cycling over ``vaicam.surfaces.TRAINING_SURFACES`` (``default``,
          ``pad``, ``mu_ramp``) for the training and for the validation
          episodes; the unseen surfaces (``soft``, ``slippery``, ``rough``)
          are never used.
``dma_suite`` DMA training data on the surface suite's training surfaces (issue 23): the
          ``dma`` plans (its own seed stream) with ``params["surface"]`` cycling over
          ``vaicam.surfaces.SUITE_TRAINING`` (``default`` and the families' training
          seeds) for the training and the validation episodes; the suite's unseen
          surfaces are never used. With the ``mixed`` variant, the data of VAICAM-M and
          VAICAM on the suite (``dma_surf``-style).
``test``  110 straight lines of 1.2 m, 10 at each of the 11 test speeds, with
          sinusoidal force references m in [8, 16] N, a in [2, 6] N, f in
          [0.1, 0.5] Hz, random phase; executed with the DFC.

Data variants (training protocols only; :data:`DATA_VARIANTS`): what is added to
the base controller while SMA, DMA and DMA-P data are recorded.

``paper``   (default) nothing: the DFC alone tracks the reference forces and
            positions and its states and setpoints are recorded, as the paper's
            Training Procedure says. The setpoint is then a slow function of the
            force, so the data show little of how the next force answers a
            *different* setpoint (what the optimizer asks the model).
``explore`` a bounded random piecewise-constant residual (+-3 mm = rho, held
            5-50 ms, ``episode.exploration_m``) added to the DFC output: vaicam's
            addition, which makes the force-versus-setpoint slope identifiable at
            the price of a worse one-step fit on DFC-executed lines
            (docs/design.md section 18).

``mixed``   (issue 13) base-controller-only episodes plus episodes with a small,
            sparse exploration residual (every other training and validation episode;
            levels uniform in +-``exploration_m``, each level zero with probability
            ``exploration_zero_prob``, held 5-50 ms): enough setpoint variation to
            identify the one-step slope without moving the inputs far from the smooth
            DFC trajectories of the test lines. Its parameters were chosen on a
            validation set of training-like plans with their own seed, never on test
            lines (docs/extensions.md, issue 13; ``scripts/markov_mixed_sweep.py``).

``fast``    (issue 21) the base controller only, as ``paper``, with the training force
            sines' frequency drawn from [0.2, 5] Hz instead of [0.2, 2] Hz: data that
            cover the faster force references of Experiment II's ``--force-freqs``
            variant (ORACLE's public code trains on force sines up to 5 Hz). Not one of
            the variants ``reproduce --extensions`` compares (it serves that study).

All variants have the same plans (names, seeds); only the exploration (and for
``fast`` the force sines' frequency) differs. The test protocol never explores,
whatever the variant.

``quick`` keeps the structure and shrinks counts and durations so the whole
pipeline runs in minutes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from vaicam.errors import ConfigError

TEST_SPEEDS_MPS = (0.01, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50)
PROTOCOLS = ("sma", "dma", "dma_surf", "dma_suite", "test")
PROFILES = ("quick", "paper")
_PROTOCOL_SALT = {"sma": 11, "dma": 22, "test": 33, "dma_surf": 44, "dma_suite": 55}


@dataclass(frozen=True)
class EpisodePlan:
    """Everything needed to re-run one episode exactly."""

    name: str
    split: str
    motion: str  # "static" | "line" | "sine"
    seed: int
    params: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> EpisodePlan:
        return EpisodePlan(d["name"], d["split"], d["motion"], int(d["seed"]), dict(d["params"]))


@dataclass(frozen=True)
class ProfileSizes:
    sma_episodes: int
    sma_duration_s: float
    dma_train: int
    dma_duration_s: float
    dma_val_speeds: tuple[float, ...]
    dma_val_duration_s: float
    test_speeds: tuple[float, ...]
    test_per_speed: int
    test_length_m: float
    test_max_duration_s: float  # lines are shortened to at most this long (quick only)


SIZES = {
    "paper": ProfileSizes(10, 30.0, 20, 30.0, TEST_SPEEDS_MPS, 15.0, TEST_SPEEDS_MPS, 10, 1.2,
                          math.inf),
    # quick: the paper's episode counts (10 SMA, 20 + 11 DMA), shorter episodes. The
    # counts and the DMA's duration matter: with the paper protocol (no exploration)
    # the force-vs-setpoint slope is a weak signal that the DMA learns only from
    # enough diverse data. Measured (docs/reproduction.md, "The quick profile"):
    # 4 x 8 s DMA episodes learn -0.03 N/mm and VAICAM never leaves the DFC;
    # 20 x 6 s learn -0.06..-0.10 N/mm and VAICAM beats the DFC for 3 of 5 seeds;
    # 20 x 12 s learn -0.09..-0.16 N/mm (the paper profile: -0.13..-0.18).
    "quick": ProfileSizes(10, 6.0, 20, 12.0, TEST_SPEEDS_MPS, 6.0, (0.01, 0.1, 0.2, 0.35, 0.5),
                          1, 1.2, 3.0),
}

EXPLORATION_M = 0.003  # = rho: the optimizer's search range
#: ``mixed``: bound of the sparse residual (chosen on validation plans, docs/extensions.md)
MIXED_EXPLORATION_M = 0.003


@dataclass(frozen=True)
class DataVariant:
    """One way of recording training data (a row of :data:`DATA_VARIANTS`)."""

    name: str
    summary: str
    exploration_m: float = 0.0   # bound of the random residual added to the DFC output
    #: which episodes explore: every ``explore_every``-th, starting at index
    #: ``explore_every - 1`` (1 = all of them; separately for train and validation)
    explore_every: int = 1
    exploration_zero_prob: float = 0.0   # chance that an exploration level is 0 (sparse)
    #: [Hz] range of the training force sines' frequency
    force_freq_hz: tuple[float, float] = (0.2, 2.0)
    #: compared with the others by ``reproduce --extensions``
    in_extensions: bool = True

    def explores(self, i: int) -> bool:
        """Whether episode ``i`` (of its split) records an exploration residual."""
        return self.exploration_m > 0 and i % self.explore_every == self.explore_every - 1

    def params(self, i: int) -> dict[str, float]:
        """The exploration parameters of episode ``i`` of its split (plan params)."""
        if not self.explores(i):
            return {"exploration_m": 0.0}
        out = {"exploration_m": self.exploration_m}
        if self.exploration_zero_prob > 0:
            out["exploration_zero_prob"] = self.exploration_zero_prob
        return out


#: The training-data variants, by name; ``paper`` is the default (the paper's protocol).
DATA_VARIANTS: dict[str, DataVariant] = {v.name: v for v in (
    DataVariant("paper", "base controller only (the paper's Training Procedure)"),
    DataVariant("explore", "DFC + a random +-3 mm residual held 5-50 ms (vaicam's addition)",
                EXPLORATION_M),
    DataVariant("mixed", "every other episode DFC alone, the others DFC + a sparse "
                "+-3 mm residual (half its levels 0) held 5-50 ms (issue 13)",
                MIXED_EXPLORATION_M, explore_every=2, exploration_zero_prob=0.5),
    DataVariant("fast", "base controller only, training force sines up to 5 Hz (the data of "
                "Experiment II's --force-freqs; issue 21)", force_freq_hz=(0.2, 5.0),
                in_extensions=False),
)}


def register_data_variant(variant: DataVariant) -> None:
    """Add a row to :data:`DATA_VARIANTS` (parameter sweeps: scripts/markov_mixed_sweep.py)."""
    DATA_VARIANTS[variant.name] = variant
DEFAULT_DATA_VARIANT = "paper"
#: Protocols whose data depend on the variant (the test set never explores).
TRAINING_PROTOCOLS = ("sma", "dma", "dma_surf", "dma_suite")


def data_variant(name: str) -> DataVariant:
    """The row of ``name``; a :class:`ConfigError` listing the valid names otherwise."""
    try:
        return DATA_VARIANTS[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown data variant {name!r}; valid data variants: "
                          f"{', '.join(DATA_VARIANTS)}") from None


def variant_of_protocol(protocol: str, variant: str) -> str | None:
    """The variant a dataset of ``protocol`` records (None for the test set)."""
    data_variant(variant)
    return variant if protocol in TRAINING_PROTOCOLS else None


def _rngs(protocol: str, seed: int, n: int) -> list[tuple[np.random.Generator, int]]:
    ss = np.random.SeedSequence([seed, _PROTOCOL_SALT[protocol]])
    kids = ss.spawn(n)
    return [(np.random.default_rng(k), int(k.generate_state(1)[0])) for k in kids]


def _exaggerated_force(rng: np.random.Generator, explore: dict[str, float],
                       freq_hz: tuple[float, float] = (0.2, 2.0)) -> dict[str, float]:
    """Training force reference: amplitude beyond what the DFC tracks, f_ref >= 2 N
    (``explore``: the episode's exploration parameters, :meth:`DataVariant.params`;
    ``freq_hz``: the range of the sine's frequency, :attr:`DataVariant.force_freq_hz`)."""
    mean = rng.uniform(8.0, 18.0)
    amp = min(rng.uniform(4.0, 12.0), mean - 2.0)
    return {"force_mean_n": mean, "force_amp_n": amp,
            "force_freq_hz": rng.uniform(freq_hz[0], freq_hz[1]),
            "force_phase_rad": rng.uniform(0, 2 * math.pi), **explore}


def draw_test_force(rng: np.random.Generator) -> dict[str, float]:
    """One force reference of the test distribution (m, a, f, phase; no exploration)."""
    return {"force_mean_n": rng.uniform(8.0, 16.0), "force_amp_n": rng.uniform(2.0, 6.0),
            "force_freq_hz": rng.uniform(0.1, 0.5), "force_phase_rad": rng.uniform(0, 2 * math.pi),
            "exploration_m": 0.0}


_PAPER = DataVariant("paper", "")


def plan_sma(sizes: ProfileSizes, seed: int, variant: DataVariant = _PAPER) -> list[EpisodePlan]:
    n = sizes.sma_episodes
    plans = []
    for i, (rng, s) in enumerate(_rngs("sma", seed, n)):
        split = "val" if i == n - 1 else "train"
        # the validation episode explores like the first training one
        explore = variant.params(i if split == "train" else variant.explore_every - 1)
        params = {"x_m": rng.uniform(0.40, 0.50), "y_m": rng.uniform(-0.3, 0.3),
                  "duration_s": sizes.sma_duration_s,
                  **_exaggerated_force(rng, explore, variant.force_freq_hz)}
        plans.append(EpisodePlan(f"sma_{i:03d}", split, "static", s, params))
    return plans


def plan_dma(sizes: ProfileSizes, seed: int, variant: DataVariant = _PAPER,
             protocol: str = "dma") -> list[EpisodePlan]:
    n_tr, val_speeds = sizes.dma_train, sizes.dma_val_speeds
    rngs = _rngs(protocol, seed, n_tr + len(val_speeds))
    peaks = np.linspace(0.15, 0.6, n_tr)
    plans = []
    amplitude = 0.5
    for i in range(n_tr + len(val_speeds)):
        rng, s = rngs[i]
        if i < n_tr:
            v_peak, split, dur, name = peaks[i], "train", sizes.dma_duration_s, f"dma_{i:03d}"
            explore = variant.params(i)
        else:
            v_peak = val_speeds[i - n_tr]
            split, dur, name = "val", sizes.dma_val_duration_s, f"dma_val_{i - n_tr:02d}"
            explore = variant.params(i - n_tr)
        params = {"amplitude_m": amplitude, "freq_hz": float(v_peak) / (2 * math.pi * amplitude),
                  "peak_speed_mps": float(v_peak), "duration_s": dur,
                  **_exaggerated_force(rng, explore, variant.force_freq_hz)}
        plans.append(EpisodePlan(name, split, "sine", s, params))
    return plans


def plan_dma_surf(sizes: ProfileSizes, seed: int,
                  variant: DataVariant = _PAPER) -> list[EpisodePlan]:
    """The DMA plans spread over the training surfaces (``params["surface"]``)."""
    from vaicam.surfaces import TRAINING_SURFACES

    plans = []
    n_tr = sizes.dma_train
    for i, p in enumerate(plan_dma(sizes, seed, variant, protocol="dma_surf")):
        j = i if i < n_tr else i - n_tr  # cycle separately over train and val
        surface = TRAINING_SURFACES[j % len(TRAINING_SURFACES)]
        plans.append(EpisodePlan(p.name.replace("dma_", "dmas_", 1), p.split, p.motion, p.seed,
                                 {**p.params, "surface": surface}))
    return plans


def plan_dma_suite(sizes: ProfileSizes, seed: int,
                   variant: DataVariant = _PAPER) -> list[EpisodePlan]:
    """The DMA plans spread over the suite's training surfaces (``params["surface"]``)."""
    from vaicam.surfaces import SUITE_TRAINING

    return on_surfaces(plan_dma(sizes, seed, variant, protocol="dma_suite"), sizes.dma_train,
                       SUITE_TRAINING, "dmsu_")


def on_surfaces(plans: list[EpisodePlan], n_train: int, surfaces, prefix: str
                ) -> list[EpisodePlan]:
    """``plans`` (training first, then validation) with ``params["surface"]`` cycling over
    ``surfaces``, separately for the two splits; names ``prefix...``."""
    out = []
    for i, p in enumerate(plans):
        j = i if i < n_train else i - n_train
        out.append(EpisodePlan(p.name.replace("dma_", prefix, 1), p.split, p.motion, p.seed,
                               {**p.params, "surface": surfaces[j % len(surfaces)]}))
    return out


def plan_test(sizes: ProfileSizes, seed: int, variant: DataVariant = _PAPER) -> list[EpisodePlan]:
    del variant  # the test set is executed with the DFC alone, whatever the variant
    speeds = sizes.test_speeds
    rngs = _rngs("test", seed, len(speeds) * sizes.test_per_speed)
    plans = []
    for i, v in enumerate(speeds):
        length = min(sizes.test_length_m, v * sizes.test_max_duration_s)
        for j in range(sizes.test_per_speed):
            rng, s = rngs[i * sizes.test_per_speed + j]
            params = {"speed_mps": v, "length_m": length, **draw_test_force(rng)}
            plans.append(EpisodePlan(f"test_v{v:.2f}_{j:02d}", "test", "line", s, params))
    return plans


def plan_protocol(protocol: str, profile: str, seed: int = 0,
                  variant: str = DEFAULT_DATA_VARIANT) -> list[EpisodePlan]:
    """The plans of ``protocol``; ``variant`` (:data:`DATA_VARIANTS`) applies to the
    training protocols (:data:`TRAINING_PROTOCOLS`) only."""
    explore = data_variant(variant)
    if protocol not in PROTOCOLS:
        raise ConfigError(f"unknown protocol {protocol!r}; valid protocols: {', '.join(PROTOCOLS)}")
    if profile not in PROFILES:
        raise ConfigError(f"unknown profile {profile!r}; valid profiles: {', '.join(PROFILES)}")
    sizes = SIZES[profile]
    return {"sma": plan_sma, "dma": plan_dma, "dma_surf": plan_dma_surf,
            "dma_suite": plan_dma_suite, "test": plan_test}[protocol](sizes, seed, explore)
