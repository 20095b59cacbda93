"""The configuration tree: one frozen dataclass per concept; defaults = the paper's parameters.

Every field carries its unit in its name (``_m``, ``_n``, ``_s``, ``_mps`` ...)
and, in its metadata, the range it must lie in. ``from_dict`` accepts a partial
tree (missing keys keep their defaults), rejects unknown keys and out-of-range
or non-finite values with a :class:`~vaicam.errors.ConfigError` that names the
offending key. ``to_dict`` gives the resolved tree that is saved next to every
dataset, model and result.

Where the paper gives a value, the default is the paper's. Where the default run
departs from the paper's method -- the coarse-to-fine residual search
(``optimizer.search``), the supervisor (``safety.supervisor``), the safety layer,
the contact model, the damping and orientation-error corrections -- the
departure is named in docs/design.md section 21 and in every ``report.md``.
The training data carry no exploration by default (``vaicam.data.protocols``:
data variant ``paper``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from vaicam.errors import ConfigError
from vaicam.registry import NAMES as CONTROLLER_NAMES
from vaicam.registry import controller_info
from vaicam.surfaces import SURFACE_NAMES


def _f(default: Any, *, lo: float | None = None, hi: float | None = None,
       lo_open: bool = False, choices: tuple | None = None, doc: str = "",
       check: Any = None) -> Any:
    """A dataclass field with range metadata (``lo``/``hi`` inclusive unless ``lo_open``;
    ``check(value)``: a further check that raises :class:`ConfigError`)."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices, "doc": doc}
    if check is not None:
        meta["check"] = check
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda: tuple(default), metadata=meta)
    return field(default=default, metadata=meta)


#: Encoder model defaults (``plant.encoder_*``, off by default). Franka publishes no
#: joint-encoder resolution for the Panda (neither the datasheet, which gives a pose
#: repeatability of +-0.1 mm (ISO 9283), nor the FCI documentation of ``q`` /
#: ``dq``; /work/shared/panda_parameters.md has none): we assume a 19-bit absolute
#: link-side encoder, 2 pi / 2**19 = 1.2e-5 rad per count, and one count / sqrt(12)
#: of Gaussian noise on top (as much again as the quantisation itself). At the
#: Panda's ~0.5-0.9 m lever arms that is ~5-10 um of tip height: it removes the
#: noise-free force proxy of the exact z (10 nm per 0.05 N on the 5.2 MN/m table).
ENCODER_RESOLUTION_RAD = 2.0 * math.pi / 2**19
ENCODER_NOISE_STD_RAD = ENCODER_RESOLUTION_RAD / math.sqrt(12.0)

#: Plant profiles (``plant.hardware``): the paper's idealised plant and a Panda through
#: libfranka's FCI with a Bota F/T sensor (docs/design.md section 23).
HARDWARE_PROFILES = ("ideal", "fci")


@dataclass(frozen=True)
class PlantConfig:
    """MuJoCo scene: Panda + stick tool with spherical tip + table (docs/design.md section 3)."""

    timestep_s: float = _f(0.001, lo=1e-4, hi=0.005, doc="physics and control period (1 kHz)")
    robot_model: str = _f("builtin", choices=("builtin", "menagerie"),
                          doc="'builtin' ships with vaicam; 'menagerie' loads panda_nohand.xml")
    menagerie_path: str = _f("", doc="folder of a local mujoco_menagerie checkout")
    tip_radius_m: float = _f(0.015, lo=0.002, hi=0.05, lo_open=False)
    tool_length_m: float = _f(0.10, lo=0.02, hi=0.3, doc="flange to tip-sphere centre")
    tool_mass_kg: float = _f(0.2, lo=0.0, hi=2.0)
    table_height_m: float = _f(0.10, lo=-0.3, hi=0.5, doc="world z of the table top")
    table_x_m: float = _f(0.45, lo=0.2, hi=0.8, doc="world x of the table centre")
    contact_model: str = _f("regularized_coulomb", choices=("regularized_coulomb", "native"),
                            doc="frictionless MuJoCo contact + explicit tanh-Coulomb force "
                                "(default), or MuJoCo's native condim-3 friction (chatters)")
    friction_mu: float = _f(0.2, lo=0.0, hi=2.0, doc="Coulomb sliding friction coefficient")
    friction_vs_mps: float = _f(0.002, lo=1e-5, hi=0.1, lo_open=True,
                                doc="regularisation speed of the tanh Coulomb model")
    surface: str = _f("default", choices=SURFACE_NAMES,
                      doc="named table surface (vaicam.surfaces): stiffness and mu "
                          "along the path; 'default' = the table above, unchanged")
    contact_timeconst_s: float = _f(0.005, lo=0.002, hi=0.1,
                                    doc="MuJoCo solref time constant of the tip-table contact")
    contact_dampratio: float = _f(1.0, lo=0.1, hi=5.0)
    ft_noise_std_n: float = _f(0.05, lo=0.0, hi=5.0, doc="Gaussian noise on the F/T force")
    ft_filter_cutoff_hz: float = _f(0.0, lo=0.0, hi=500.0,
                                    doc="first-order low-pass on the F/T reading; 0 = off")
    encoder_model: bool = _f(False, doc="measure z, zdot, v through joint encoders (issue 13): "
                             "quantised, noisy joint angles propagated to the tip through "
                             "the Jacobian; off = exact state (the paper's run)")
    encoder_resolution_rad: float = _f(ENCODER_RESOLUTION_RAD, lo=0.0, hi=0.01,
                                       doc="joint-angle quantisation step (vaicam.plant.plant."
                                           "ENCODER_RESOLUTION_RAD: no Franka figure is "
                                           "published)")
    encoder_noise_std_rad: float = _f(ENCODER_NOISE_STD_RAD, lo=0.0, hi=0.01,
                                      doc="Gaussian noise on each joint angle, on top of the "
                                          "quantisation")
    hardware: str = _f("ideal", choices=HARDWARE_PROFILES,
                       doc="plant profile: 'ideal' (the paper's reproduction: the torque acts "
                           "in the period it is computed, the F/T reading is one sample old "
                           "and unfiltered, no command is lost) or 'fci' (a Panda through "
                           "libfranka with a Bota F/T sensor: the fci_* and ft_sensor_* "
                           "fields below; docs/design.md section 23)")
    fci_command_delay_periods: int = _f(1, lo=0, hi=1,
                                        doc="[periods] 'fci': the torque computed from the state "
                                            "of period k acts from the next tick on (libfranka "
                                            "docs, control loop); 0 = in the same period")
    fci_torque_cutoff_hz: float = _f(100.0, lo=1.0, hi=1000.0,
                                     doc="[Hz] 'fci': libfranka's first-order low-pass on the "
                                         "commanded torques (kDefaultCutoffFrequency, "
                                         "lowpass_filter.h); 1000 (kMaxCutoffFrequency) = off")
    fci_lost_cycle_rate: float = _f(0.02, lo=0.0, hi=0.99,
                                    doc="'fci': share of periods whose command does not reach "
                                        "the robot, which keeps the last one it received "
                                        "(~2 % expected on a Panda: franka_ros issue #322); "
                                        "seeded per episode")
    fci_lost_cycles_abort: int = _f(20, lo=1, hi=1000,
                                    doc="'fci': this many lost commands in a row stop the "
                                        "robot (communication_constraints_violation; Polymetis "
                                        "troubleshooting docs); the episode ends")
    ft_sensor_latency_s: float = _f(0.001, lo=0.0, hi=0.01,
                                    doc="[s] 'fci': transport latency of the F/T sample beyond "
                                        "the one-period structure of the plant, rounded up to "
                                        "whole periods (EtherCAT at 1 kHz: one cycle)")
    ft_sensor_fir_taps: int = _f(2, lo=1, hi=4,
                                 doc="'fci': the F/T sensor's internal low-pass as a moving "
                                     "average of this many 1 kHz samples (2: -3 dB at 250 Hz, "
                                     "the Bota sensor's 252 Hz FIR cutoff at 1 kHz; 1 = off)")
    table_waviness_amp_m: float = _f(0.0, lo=0.0, hi=0.005,
                                     doc="[m] optional (any profile, off by default): the table "
                                         "height varies along y as amp sin(2 pi y / "
                                         "wavelength); the contact normal stays vertical")
    table_waviness_wavelength_m: float = _f(0.2, lo=0.01, hi=10.0,
                                            doc="[m] wavelength of the table waviness")




@dataclass(frozen=True)
class ImpedanceConfig:
    """Cartesian impedance with dynamics compensation (eqs. tau_ctrl, h_c)."""

    k_trans_npm: float = _f(1700.0, lo=0.0, hi=1e5, lo_open=True)
    k_rot_nmprad: float = _f(300.0, lo=0.0, hi=1e4, lo_open=True)
    damping_ratio: float = _f(1.0, lo=0.0, hi=10.0, doc="xi in D = xi*sqrt(K) (paper)")
    damping_mode: str = _f("paper", choices=("paper", "critical"),
                           doc="'paper': D = xi sqrt(K); 'critical': D = 2 xi sqrt(K Lambda_ii)")
    null_k_nmprad: float = _f(10.0, lo=0.0, hi=500.0, doc="null-space posture stiffness")
    null_d_nmsprad: float = _f(2.0, lo=0.0, hi=100.0, doc="null-space posture damping")
    compensate_joint_damping: bool = _f(True, doc="add tau_f = damping * qdot (eq. tau_ctrl)")


@dataclass(frozen=True)
class DFCConfig:
    """PI direct force control on z (eq. DFC) and the approach that precedes it."""

    kp_mpn: float = _f(1e-6, lo=0.0, hi=1e-2)
    ki_mpns: float = _f(2e-3, lo=0.0, hi=1.0)
    integral_limit_m: float = _f(0.03, lo=0.0, hi=0.2, lo_open=True,
                                 doc="anti-windup bound of the integral correction")
    contact_threshold_n: float = _f(1.0, lo=0.0, hi=50.0, lo_open=True)
    contact_confirm_s: float = _f(0.02, lo=0.0, hi=1.0)
    approach_height_m: float = _f(0.005, lo=0.0, hi=0.2, doc="tip start height above the table")
    approach_speed_mps: float = _f(0.005, lo=0.001, hi=0.5)
    settle_s: float = _f(1.5, lo=0.0, hi=20.0,
                        doc="force settling before the line starts (~5 DFC time constants)")


@dataclass(frozen=True)
class DFCTunedConfig:
    """PI gains of the ``dfc_tuned`` controller: the same DFC law (``dfc`` section for
    everything else) with gains chosen by ``vaicam tune-dfc`` on the DMA *training*
    plans only, never a test line (``vaicam.experiments.tune_dfc``; the command, the
    grid and the measured table are in docs/dfc_tuned.md). The paper's DFC is ``dfc``.
    """

    kp_mpn: float = _f(1e-6, lo=0.0, hi=1e-2, doc="proportional gain [m/N] (tuned)")
    ki_mpns: float = _f(0.256, lo=0.0, hi=10.0, doc="integral gain [m/(N s)] (tuned: 128 x "
                                                         "the paper's, time constant ~2.3 ms)")


@dataclass(frozen=True)
class DFCAdaptiveConfig:
    """The adaptive DFC (``dfc_adaptive``, ``vaicam_m_adaptive``; :mod:`vaicam.control.adaptive`):
    an online contact-stiffness estimate, the PI scheduled on it, the setpoint feedforward.
    Its nominal gains are ``dfc_tuned``'s (on the nominal table the schedule gives them);
    ``bandwidth_ratio`` is tuned on the suite's training surfaces (``vaicam tune-adaptive``,
    docs/dfc_adaptive.md)."""

    k_nominal_npm: float = _f(5.17e6, lo=1e3, hi=1e8,
                              doc="[N/m] the stiffness dfc_tuned was tuned on: the default "
                                  "table's static stiffness (vaicam.surfaces, derived and "
                                  "measured)")
    mass_kg: float = _f(5.5, lo=0.1, hi=100.0,
                        doc="[kg] the tip's effective mass along the normal: 1/(J M^-1 "
                            "J^T)_zz of the Panda model at the line's middle (4.3-5.5 kg "
                            "along the line)")
    stability_fraction: float = _f(0.5, lo=0.0, hi=10.0, lo_open=True,
                                   doc="the integral gain at most this fraction of the "
                                       "identified loop's stability limit (tuned: vaicam "
                                       "tune-adaptive)")
    delay_periods: float = _f(2.0, lo=0.0, hi=10.0,
                              doc="[periods] the loop's delay in the stability limit: one "
                                  "of sensor latency, one for the command to act through "
                                  "the next physics step")
    window: int = _f(10, lo=1, hi=31, doc="[periods] of the differences dF, dz, dzdot")
    forgetting: float = _f(0.998, lo=0.5, hi=1.0, doc="RLS forgetting factor per update")
    noise_n: float = _f(0.07, lo=0.0, hi=10.0, lo_open=True,
                        doc="[N] noise of a force difference: the F/T noise (0.05 N, "
                            "plant.ft_noise_std_n) times sqrt(2)")
    prior_std_k_npm: float = _f(1e7, lo=0.0, hi=1e9, lo_open=True,
                                doc="[N/m] prior uncertainty of the stiffness (RLS covariance)")
    prior_std_b_nspm: float = _f(1e5, lo=0.0, hi=1e8, lo_open=True,
                                 doc="[N s/m] prior uncertainty of the damping")
    relative_floor: float = _f(0.05, lo=0.0, hi=1.0,
                               doc="the RLS covariance never below this relative "
                                   "uncertainty of each estimate (it stays alert)")
    relative_cap: float = _f(0.3, lo=0.0, hi=100.0,
                             doc="the RLS covariance capped at this relative uncertainty of "
                                 "each estimate (no wind-up without excitation)")
    step_factor: float = _f(1.1, lo=1.0, hi=1e6, lo_open=True,
                            doc="an update changes each estimate by at most this factor")
    gain_doubling_s: float = _f(0.1, lo=0.0, hi=100.0,
                                doc="[s] the scheduled integral gain falls at once and rises "
                                    "at most this fast (doubling time; 0 = at once)")
    guard_n: float = _f(1.0, lo=0.0, hi=100.0,
                        doc="[N] transition guard: where the RMS error of the model's "
                            "force-difference prediction exceeds this (14 x noise_n), the "
                            "integral gain drops to the paper's (0 = off)")
    guard_tau_s: float = _f(0.01, lo=0.0, hi=10.0, doc="[s] averaging of that error")
    k_min_npm: float = _f(1e3, lo=1.0, hi=1e8, doc="[N/m] clamp of the stiffness estimate")
    k_max_npm: float = _f(1e7, lo=1.0, hi=1e9, doc="[N/m] clamp of the stiffness estimate")
    b_min_nspm: float = _f(10.0, lo=0.0, hi=1e7, doc="[N s/m] clamp of the damping estimate")
    b_max_nspm: float = _f(1e5, lo=0.0, hi=1e8, doc="[N s/m] clamp of the damping estimate")
    k_prior_npm: float = _f(5.17e6, lo=1.0, hi=1e9,
                            doc="[N/m] the stiffness estimate before any excitation: the "
                                "nominal table")
    b_prior_nspm: float = _f(5.4e4, lo=0.0, hi=1e8,
                             doc="[N s/m] the damping estimate before any excitation: the "
                                 "nominal table's, derived from its solref/solimp like its "
                                 "stiffness (2 / (dmax tc) d / ((1 - d) A0))")
    excitation_m: float = _f(1e-8, lo=0.0, hi=0.01,
                             doc="[m] update only when |dz| over the window is at least this")
    excitation_n: float = _f(0.35, lo=0.0, hi=50.0,
                             doc="[N] update only when |dF| over the window is at least this "
                                 "(5 x noise_n: dynamics, not the loop's own jitter, which "
                                 "is correlated with the sensor noise and biases the damping)")
    excitation_big_m: float = _f(2e-5, lo=0.0, hi=0.1,
                                 doc="[m] ... or when |dz| over the window is at least this "
                                     "(the tip sinking or rising at 2 mm/s: far above the "
                                     "loop's jitter, and the evidence of a softening surface)")
    contact_n: float = _f(0.5, lo=0.0, hi=50.0,
                          doc="[N] update only when both readings are at least this")
    feedforward: bool = _f(True, doc="the reference part of the setpoint feedforward")
    surface_feedforward: bool = _f(True, doc="the surface-height part of the feedforward")
    surface_tau_s: float = _f(0.05, lo=0.0, hi=10.0,
                              doc="[s] low-pass of the surface-height estimate")
    rate_limit_mps: float = _f(0.0, lo=0.0, hi=10.0,
                               doc="[m/s] the setpoint may move into the surface at most this "
                                   "fast (transition guard; 0 = off)")


@dataclass(frozen=True)
class DFCTunedFciConfig:
    """The ``dfc_tuned`` gains on the ``fci`` plant (``plant.hardware = "fci"``): the same
    rule as :class:`DFCTunedConfig` (``vaicam tune-dfc --plant fci``: DMA training plans
    only, gain margin 2), on that plant (docs/dfc_tuned.md)."""

    kp_mpn: float = _f(1e-4, lo=0.0, hi=1e-2, doc="proportional gain [m/N] (tuned on the "
                                                   "fci plant)")
    ki_mpns: float = _f(0.064, lo=0.0, hi=10.0, doc="integral gain [m/(N s)] (tuned on the "
                                                         "fci plant: 32 x the paper's, time "
                                                         "constant ~9 ms)")


#: The config section of the ``dfc_tuned`` gains per plant profile (``plant.hardware``).
DFC_TUNED_SECTIONS = {"ideal": "dfc_tuned", "fci": "dfc_tuned_fci"}


def dfc_tuned_section(hardware: str) -> str:
    """The section holding the ``dfc_tuned`` gains tuned for plant profile ``hardware``."""
    return DFC_TUNED_SECTIONS[hardware]


@dataclass(frozen=True)
class SupervisorConfig:
    """Safety supervisor: sensor sanity, sensor tare, model trust, chatter
    (``vaicam.control.supervisor``).

    Where each value comes from is in its ``doc`` and, with the measurements, in the
    module docstring of ``vaicam.control.supervisor``. The model thresholds are
    factors applied to the model's own training envelope (``model.json``,
    ``vaicam.ma.envelope``); nothing here was calibrated on test lines.
    """

    enabled: bool = _f(True, doc="false: only non-finite readings are rejected (legacy)")
    force_jump_max_n: float = _f(20.0, lo=0.0, hi=1000.0, lo_open=True,
                                 doc="[N per period] largest physically possible change of the "
                                     "normal-force reading: above the largest one-step change "
                                     "of the reading in the training datasets (15.2 N, an "
                                     "exploration step on static SMA data, paper profile); "
                                     "without a model envelope it also bounds a model's "
                                     "one-step prediction")
    stale_steps: int = _f(10, lo=2, hi=100_000,
                          doc="this many identical consecutive force readings = frozen sensor "
                              "(a sensor with noise never repeats a float)")
    sensor_timeout_s: float = _f(0.2, lo=0.0, hi=10.0, lo_open=True,
                                 doc="[s] a sensor fault lasting longer stops the episode "
                                     "(retract); 2x the longest dropout the campaign injects")
    range_margin: float = _f(0.25, lo=0.0, hi=100.0,
                             doc="each model input's range (min-max over its training and "
                                 "validation data, model.json envelope) is widened by this "
                                 "fraction of its span on both sides; beyond it for "
                                 "ood_confirm_s = out of distribution (model_ood)")
    speed_margin: float = _f(0.1, lo=0.0, hi=10.0,
                             doc="speed envelope = (1 + this) x the largest tangential speed "
                                 "of the model's training data; beyond it for speed_confirm_s "
                                 "the residual goes to 0 (model_speed). 10 %: 4x the "
                                 "overshoot of the DMA training data over their commanded "
                                 "0.6 m/s peak (0.615 m/s, paper profile)")
    static_model_speed_mps: float = _f(0.6, lo=0.0, hi=10.0,
                                       doc="[m/s] 'in range' speed of a model that does not "
                                           "take the speed as input (SMA, trained on static "
                                           "data; the paper runs ORACLE at 0.01-0.5 m/s by "
                                           "design): the peak speed of the DMA training "
                                           "protocol, so ORACLE and VAICAM share one envelope")
    speed_confirm_s: float = _f(0.01, lo=0.0, hi=0.02,
                                doc="[s] the speed must be beyond its envelope this long "
                                    "(<= 20 ms: the residual is 0 within 20 ms)")
    spread_factor: float = _f(5.0, lo=0.0, hi=1e6, lo_open=True,
                              doc="residual falls back to 0 when the members' spread exceeds "
                                  "this x the 99.9 % quantile of the spread on the model's "
                                  "validation split (model.json envelope)")
    implausible_factor: float = _f(2.0, lo=0.0, hi=1e6, lo_open=True,
                                   doc="a predicted one-step change |f_hat - f_z| above this x "
                                       "the largest one-step force change of the training "
                                       "targets is implausible (model_implausible)")
    spread_max_n: float = _f(1.5, lo=0.0, hi=1000.0, lo_open=True,
                             doc="[N] legacy: spread limit for a checkpoint without an "
                                 "envelope (older vaicam)")
    zscore_max: float = _f(6.0, lo=0.0, hi=1e6, lo_open=True,
                           doc="legacy: largest |z-score| of a model input for a checkpoint "
                               "without an envelope (older vaicam)")
    zscore_max_v: float = _f(3.5, lo=0.0, hi=1e6, lo_open=True,
                             doc="legacy: the same for the tangential speed")
    ood_confirm_s: float = _f(0.01, lo=0.0, hi=10.0,
                              doc="[s] an input must be beyond its range this long to count "
                                  "(a bounce of a few ms does not)")
    contact_drop_m: float = _f(0.0005, lo=0.0, hi=0.1,
                               doc="[m] tip this far below its last in-contact height without "
                                   "force = the surface is gone; this far above the height "
                                   "where it touched without force for ood_confirm_s = it "
                                   "lifted off: re-approach in both cases (0 = off); with "
                                   "force there, the reading is a sensor bias (re-tare)")
    trust_hold_s: float = _f(0.1, lo=0.0, hi=10.0,
                             doc="[s] the model is trusted again only after this long without "
                                 "a trust violation (hysteresis; a third of the DFC's 0.29 s "
                                 "time constant)")
    handover_s: float = _f(0.1, lo=0.0, hi=10.0,
                           doc="[s] the hand-back ramp: once trusted, the residual's weight "
                               "w rises from 0 to 1 in this time (the applied residual is "
                               "w r*, its hand-over step at most rho dt / handover_s per "
                               "period: 0.03 mm, ~0.05 N at the 1.6 N/mm one-step slope, "
                               "the F/T noise); 0 = at once")
    error_factor: float = _f(1.0, lo=0.0, hi=1e6,
                             doc="model_error: the model is untrusted while the EWMA of its "
                                 "realised one-step error |f(k) - f_hat(k | k-1)| (the "
                                 "prediction made for the command applied) exceeds this x "
                                 "the 99.9 % quantile of its one-step error on its "
                                 "validation split (model.json envelope); 0 = off")
    error_window_s: float = _f(0.02, lo=0.001, hi=10.0,
                               doc="[s] time constant of the realised error's EWMA")
    error_reenter: float = _f(0.5, lo=0.0, hi=1.0,
                              doc="hysteresis of model_error: once above its limit, the "
                                  "realised error must fall below this x the limit")
    chatter_response: str = _f("detect", choices=("fallback", "detect", "off"),
                               doc="on a detected limit cycle of the residual: 'detect' = "
                                   "report only (default: the paper's method unchanged; the "
                                   "paper's ORACLE chatters on the default table at >= 0.35 "
                                   "m/s), 'fallback' = residual 0 for chatter_hold_s (the "
                                   "fault campaign's setting), 'off'")
    chatter_force_rms_n: float = _f(1.0, lo=0.0, hi=1000.0, lo_open=True,
                                    doc="[N] chatter when the force's content near the "
                                        "Nyquist rate (EWMA RMS of its second difference / "
                                        "sqrt 6) exceeds this: 20x the F/T noise; an "
                                        "alternating +-0.6 N per period, ~0.75 mm of setpoint "
                                        "at the one-step slope; references have no content "
                                        "above 2 Hz (< 1e-3 N here)")
    chatter_flips_per_s: float = _f(100.0, lo=0.0, hi=1000.0,
                                    doc="[1/s] ... and the residual's increment changes sign "
                                        "more often than this (EWMA): the residual itself "
                                        "oscillates (no reference needs > 4 reversals/s)")
    chatter_window_s: float = _f(0.02, lo=0.001, hi=10.0,
                                 doc="[s] time constant of the two chatter EWMAs")
    chatter_hold_s: float = _f(0.5, lo=0.0, hi=100.0,
                               doc="[s] after a chatter detection the residual stays 0 this long, "
                                   "doubled at each new detection in the same contact (up to "
                                   "8x; hysteresis: the cycle restarts within tens of ms of "
                                   "trusting the model again)")
    tare_s: float = _f(0.1, lo=0.0, hi=10.0,
                       doc="[s] the F/T bias is the mean reading over the first tare_s of "
                           "each approach (free space, as on real robots); 0 = no tare")
    tare_min_n: float = _f(0.05, lo=0.0, hi=100.0,
                           doc="[N] a tare smaller than this (the F/T noise of one reading; "
                               "10x the noise of the mean) is not applied")
    tare_max_n: float = _f(20.0, lo=0.0, hi=1000.0, lo_open=True,
                           doc="[N] a larger bias is a broken sensor: sensor_fault stop")


@dataclass(frozen=True)
class SafetyConfig:
    """Limits every command passes through (libfranka-style)."""

    tau_max_nm: tuple[float, ...] = _f((87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0), lo=0.0,
                                       lo_open=True)
    tau_rate_max_nm_per_step: float = _f(1.0, lo=0.0, hi=100.0, lo_open=True,
                                         doc="1 Nm per 1 ms step = 1000 Nm/s")
    force_limit_n: float = _f(60.0, lo=0.0, hi=500.0, lo_open=True)
    retract_m: float = _f(0.02, lo=0.0, hi=0.2, doc="retreat along the normal on a force stop")
    governor: bool = _f(True, doc="force ceiling: near force_limit_n the z setpoint may not move "
                                  "further into the surface (vaicam.control.governor); the "
                                  "force-limit stop stays as the last line")
    governor_slope_npm: float = _f(1600.0, lo=1.0, hi=1e7,
                                   doc="[N/m] one-step slope of the normal force over the z "
                                       "setpoint in contact, measured (docs/design.md section "
                                       "17: 9.6 N over +-3 mm); the ceiling's margin below "
                                       "force_limit_n is this x 2 rho (the largest one-period "
                                       "setpoint change of the residual: 9.6 N)")
    workspace_min_m: tuple[float, ...] = _f((0.1, -0.8, -0.2))
    workspace_max_m: tuple[float, ...] = _f((0.9, 0.8, 1.0))
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)


@dataclass(frozen=True)
class OptimizerConfig:
    """Residual optimizer of Algorithm 1 (eqs. optimization_problem, cost_function)."""

    alpha: float = _f(25.0, lo=0.0, hi=1e6, doc="N/m^2, penalty on the residual")
    beta: float = _f(200.0, lo=0.0, hi=1e6, doc="N/m, penalty on the residual change")
    rho_m: float = _f(0.003, lo=0.0, hi=0.05, lo_open=True)
    grid_points: int = _f(61, lo=3, hi=10001)
    beta_mode: str = _f("residual", choices=("residual", "setpoint"),
                        doc="beta on r - r_prev (paper) or on the total setpoint change (ORACLE code)")
    horizon_steps: int = _f(1, lo=1, hi=50,
                            doc="perfect-model reference only (issue 13): hold each candidate "
                                "this many periods and step the simulator, cost = mean over "
                                "them of |f_ref - f_j|; 1 = the paper's one-step cost (learned "
                                "models: optimizer_plus.lookahead_steps)")
    search: str = _f("coarse_to_fine", choices=("dense", "coarse_to_fine"),
                     doc="coarse_to_fine reaches the dense argmin (within one cell on >= 99.9 % "
                         "of closed-loop steps, vaicam bench) with ~5-8 instead of 61 "
                         "evaluations; dense is the reference mode")
    coarse_points: int = _f(3, lo=3, hi=10001,
                            doc="coarse_to_fine: evenly spaced points of the first pass (both "
                                "ends and r = 0 always; 3 = just those, next to the previous "
                                "optimum's neighbours). 7 was the first default: same argmin on "
                                "the closed-loop bench episodes, ~4 more evaluations per step")


@dataclass(frozen=True)
class OptimizerPlusConfig:
    """VAICAM+ (controller ``vaicam_plus`` only; ``vaicam.control.optimizer_plus``).

    Defaults = the variant chosen on the tuning set (docs/vaicam_plus.md): the residual
    bleed at 5 Hz; the spread term and the lookahead stay off (neutral values: spread_weight
    0, bleed_rate_hz 0, lookahead_steps 1). ORACLE and VAICAM never read this section.
    """

    spread_weight: float = _f(0.0, lo=0.0, hi=1e3,
                              doc="lambda [N/N]: cost + lambda * members' force spread")
    bleed_rate_hz: float = _f(5.0, lo=0.0, hi=1000.0,
                              doc="residual moved into the DFC setpoint per second (bumpless; "
                                  "b = rate * dt * r each period); 0 = off")
    bleed_threshold: float = _f(0.0, lo=0.0, hi=1.0,
                                doc="bleed only while |r| >= this fraction of rho")
    bleed_max_m: float = _f(0.01, lo=0.0, hi=0.05,
                            doc="cap of the total setpoint shift by the bleed per contact")
    lookahead_steps: int = _f(1, lo=1, hi=50,
                              doc="hold each candidate this many steps and roll the model; 1 = off")
    lookahead_weighting: str = _f("uniform", choices=("uniform", "terminal"),
                                  doc="force term: mean over the horizon or its last step")


@dataclass(frozen=True)
class HybridConfig:
    """Hybrid force-impedance baseline (controller ``hybrid``; ``vaicam.control.hybrid``).

    Explicit force control along the normal with feed-forward of the reference and
    compensation of the motion-induced dynamics; impedance (``impedance`` section)
    in the tangential directions and orientation. Defaults: ``vaicam tune-hybrid``
    on the DMA training plans (docs/hybrid.md).
    """

    kp: float = _f(0.0, lo=0.0, hi=10.0, doc="[N/N] proportional gain on f_ref - f_meas "
                                              "(>= 1 oscillates: one-period sensor delay)")
    ki_hz: float = _f(100.0, lo=0.0, hi=1000.0, doc="[1/s] integral gain on f_ref - f_meas")
    integral_limit_n: float = _f(20.0, lo=0.0, hi=100.0, lo_open=True,
                                 doc="[N] anti-windup bound of the integral term")
    kd_z_nspm: float = _f(30.0, lo=0.0, hi=1000.0,
                          doc="[N s/m] damping of the normal velocity (bounces, lift-off)")
    f_cmd_max_n: float = _f(50.0, lo=0.0, hi=500.0, lo_open=True,
                            doc="[N] bound of the commanded normal force (the loop also caps it at "
                                "0.9 x safety.force_limit_n)")
    compensate_dynamics: bool = _f(True, doc="cancel the motion-induced coupling along the "
                                             "normal (task-space mobility, J-dot qd, "
                                             "tangential contact forces)")
    motion_feedforward: bool = _f(True, doc="feed-forward Lambda (a_d - J-dot qd) in the "
                                            "impedance-controlled directions")


@dataclass(frozen=True)
class EnsembleConfig:
    """Model approximator: ensemble of MLPs (the paper's Table 2)."""

    members: int = _f(3, lo=1, hi=32)
    hidden: tuple[int, ...] = _f((200, 200, 200), lo=1)
    lr: float = _f(1e-3, lo=0.0, hi=1.0, lo_open=True)
    epochs: int = _f(50, lo=1, hi=10000)
    # Training cost (vaicam.ma.train, 3 x 200-200-200 members, 2 cores, measured):
    # compute-bound at ~1.5 MFLOP per transition-epoch. Idle machine: ~75k
    # transitions/s with 2 torch threads at batch 512 (62k at 256, 79k at 1024),
    # ~55k/s with 1 thread; with other sessions' jobs on the cores: ~35k/s on 1
    # thread, 4-22k/s on 2 (pass threads=1 then). 50 epochs x 50k transitions,
    # SMA + DMA incl. validation: ~75 s idle (2 threads), ~100 s (1 thread),
    # ~150 s on 1 thread of a shared machine: inside the 3-minute budget.
    # 512 gives ~4.9k Adam steps at the cap and converged as well as 256 on the
    # synthetic contact model.
    batch_size: int = _f(512, lo=1, hi=1 << 20)
    force_noise_std_n: float = _f(0.05, lo=0.0, hi=10.0, doc="noise on f_z during training")
    lr_factor: float = _f(0.5, lo=0.0, hi=1.0, lo_open=True)
    lr_patience: int = _f(3, lo=0, hi=1000)
    stride: int = _f(5, lo=1, hi=1000, doc="keep every n-th transition (1 kHz is correlated)")
    # 50k (was 200k, ~4.5 min per model at 2 threads): the training-time budget above;
    # = 250 s of contact data at stride 5. Cap the validation set too (e.g. 1/3 of
    # this): each validation transition costs ~1/3 of a training one per epoch.
    max_train_transitions: int = _f(50_000, lo=100)


@dataclass(frozen=True)
class EpisodeConfig:
    """One episode: which controller, which position and force references."""

    controller: str = _f("dfc", choices=CONTROLLER_NAMES, check=controller_info,
                         doc="a controller of vaicam.registry (the table of every "
                             "controller), or a plug-in: 'package.module:Class', "
                             "'file.py:Class' or an entry point (docs/own_controller.md)")
    speed_mps: float = _f(0.1, lo=0.0, hi=1.0, doc="0 = static waypoint")
    length_m: float = _f(1.2, lo=0.0, hi=1.2, lo_open=True,
                         doc="line length; the Panda reaches |y| <= 0.6 m at x = 0.45 m")
    accel_mps2: float = _f(1.0, lo=0.01, hi=13.0, doc="ramp acceleration of the line")
    line_x_m: float = _f(0.45, lo=0.2, hi=0.8)
    line_y_center_m: float = _f(0.0, lo=-0.6, hi=0.6)
    static_duration_s: float = _f(5.0, lo=0.0, hi=600.0, lo_open=True,
                                  doc="duration of a static-waypoint episode")
    force_mean_n: float = _f(12.0, lo=0.0, hi=60.0, lo_open=True)
    force_amp_n: float = _f(4.0, lo=0.0, hi=60.0)
    force_freq_hz: float = _f(0.2, lo=0.0, hi=250.0)
    force_phase_rad: float = _f(0.0, lo=-10.0, hi=10.0)
    seed: int = _f(0, lo=0)
    exploration_m: float = _f(0.0, lo=0.0, hi=0.02,
                              doc="data collection: bound of a random piecewise-constant "
                                  "residual added to the DFC output (0 = DFC alone)")
    exploration_hold_s: tuple[float, ...] = _f((0.005, 0.05), lo=0.001, hi=10.0,
                                               doc="min, max hold time of each exploration level")
    exploration_zero_prob: float = _f(0.0, lo=0.0, hi=0.99,
                                      doc="chance that an exploration level is 0 (sparse "
                                          "exploration, data variant 'mixed')")


@dataclass(frozen=True)
class VaicamConfig:
    """The whole tree; the resolved copy is written as ``config.json``."""

    plant: PlantConfig = field(default_factory=PlantConfig)
    impedance: ImpedanceConfig = field(default_factory=ImpedanceConfig)
    dfc: DFCConfig = field(default_factory=DFCConfig)
    dfc_tuned: DFCTunedConfig = field(default_factory=DFCTunedConfig)
    dfc_adaptive: DFCAdaptiveConfig = field(default_factory=DFCAdaptiveConfig)
    dfc_tuned_fci: DFCTunedFciConfig = field(default_factory=DFCTunedFciConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    optimizer: OptimizerConfig = field(default_factory=OptimizerConfig)
    optimizer_plus: OptimizerPlusConfig = field(default_factory=OptimizerPlusConfig)
    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    hybrid: HybridConfig = field(default_factory=HybridConfig)


def default_config() -> VaicamConfig:
    """The paper's parameters (and the named departures of the module docstring)."""
    return VaicamConfig()


def field_range(section: type, name: str) -> str:
    """The valid range of a config field as text, e.g. ``"(0, 1.2]"`` -- the same bounds
    :func:`from_dict` enforces (for ``--help`` texts; one source for both)."""
    meta = next(f for f in dataclasses.fields(section) if f.name == name).metadata
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "-inf" if lo is None else f"{lo:g}"
    right = "inf" if hi is None else f"{hi:g}"
    return f"{'(' if meta.get('lo_open') or lo is None else '['}{left}, {right}" \
           f"{']' if hi is not None else ')'}"


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain JSON-able dict of a config dataclass (tuples become lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


def _check_number(path: str, value: Any, meta: dict, is_int: bool) -> float | int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{path}: expected a number, got {value!r}")
    if is_int:
        if isinstance(value, float) and not value.is_integer():
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        value = int(value)
    else:
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{path}: must be finite, got {value!r}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value <= lo)):
        op = ">" if meta.get("lo_open") else ">="
        raise ConfigError(f"{path}: must be {op} {lo}, got {value!r}")
    if hi is not None and value > hi:
        raise ConfigError(f"{path}: must be <= {hi}, got {value!r}")
    return value


def _coerce(path: str, tp: Any, value: Any, meta: dict) -> Any:
    choices = meta.get("choices")
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        if choices and value not in choices:
            raise ConfigError(f"{path}: must be one of {', '.join(choices)}; got {value!r}")
        check = meta.get("check")
        if check is not None:
            try:
                check(value)
            except ConfigError as exc:
                raise ConfigError(f"{path}: {exc}") from None
        return value
    if tp in (int, float):
        return _check_number(path, value, meta, tp is int)
    if get_origin(tp) is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        (elt, *_rest) = get_args(tp)
        return tuple(_coerce(f"{path}[{i}]", elt, v, meta) for i, v in enumerate(value))
    raise ConfigError(f"{path}: unsupported type {tp}")  # pragma: no cover


def _merge(cls: type, base: Any, data: dict[str, Any], prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected an object, got {data!r}")
    hints = get_type_hints(cls)
    names = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        where = prefix or "config"
        raise ConfigError(f"{where}: unknown key {unknown[0]!r}; valid keys: {', '.join(names)}")
    changes = {}
    for name, value in data.items():
        f = names[name]
        path = f"{prefix}.{name}" if prefix else name
        tp = hints[name]
        if dataclasses.is_dataclass(tp):
            changes[name] = _merge(tp, getattr(base, name), value, path)
        else:
            changes[name] = _coerce(path, tp, value, dict(f.metadata))
    return dataclasses.replace(base, **changes)


def from_dict(data: dict[str, Any], base: VaicamConfig | None = None) -> VaicamConfig:
    """Apply a (partial) tree onto ``base`` (default: the paper's config), validating it."""
    cfg = _merge(VaicamConfig, base or default_config(), data, "")
    validate(cfg)
    return cfg


def override(cfg: Any, section: str | dict[str, Any] | None = None, **changes: Any) -> Any:
    """Validated ``dataclasses.replace`` of a config.

    ``override(cfg, "episode", speed_mps=0.2)`` changes one section;
    ``override(cfg, {"episode": {"speed_mps": 0.2}, "dfc": {"ki_mpns": 0.016}})`` takes a
    partial tree shaped like ``config.json``.
    """
    if isinstance(section, dict):
        if changes:
            raise ConfigError("override(cfg, tree) takes the changes in the tree, not as "
                              "keywords")
        return from_dict(section, cfg)
    if section is None:
        return from_dict(changes, cfg)
    if not isinstance(section, str):
        raise ConfigError(f"override: expected a section name or a tree (dict), got "
                          f"{type(section).__name__}")
    return from_dict({section: changes}, cfg)


def validate(cfg: VaicamConfig) -> None:
    """Cross-field checks that a single field's range cannot express."""
    s = cfg.safety
    if len(s.tau_max_nm) != 7:
        raise ConfigError(f"safety.tau_max_nm: expected 7 values, got {len(s.tau_max_nm)}")
    for name in ("workspace_min_m", "workspace_max_m"):
        if len(getattr(s, name)) != 3:
            raise ConfigError(f"safety.{name}: expected 3 values (x, y, z)")
    if any(lo >= hi for lo, hi in zip(s.workspace_min_m, s.workspace_max_m, strict=True)):
        raise ConfigError("safety.workspace_min_m must be below workspace_max_m on every axis")
    if cfg.optimizer.grid_points % 2 == 0:
        raise ConfigError("optimizer.grid_points must be odd so that r = 0 is a candidate")
    if cfg.plant.contact_timeconst_s < 2 * cfg.plant.timestep_s:
        raise ConfigError("plant.contact_timeconst_s must be at least 2 * plant.timestep_s")
    e = cfg.episode
    f_min = e.force_mean_n - e.force_amp_n
    if f_min <= cfg.dfc.contact_threshold_n:
        raise ConfigError(
            f"episode: the force reference falls to {f_min:g} N (force_mean_n - force_amp_n), "
            f"at or below the contact threshold {cfg.dfc.contact_threshold_n:g} N: the tip "
            "would lift off; raise --force-mean or lower --force-amp")
    if abs(e.line_y_center_m) + e.length_m / 2 > 0.6 + 1e-9 and e.speed_mps > 0:
        raise ConfigError(
            f"episode: the line reaches |y| = {abs(e.line_y_center_m) + e.length_m / 2:.3f} m; "
            "the Panda reaches |y| <= 0.6 m at x = 0.45 m (shorten --length)")


def load_config_file(path: str | Path, base: VaicamConfig | None = None) -> VaicamConfig:
    """Read a JSON file shaped like ``config.json`` (partial trees allowed)."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {p}") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"config file {p} is not valid JSON: {exc.msg} (line {exc.lineno})") from None
    return from_dict(data, base)
