"""The plant's own stability limit: the largest DFC integral gain on static contact,
measured by bisection and computed from the plant's parameters (``vaicam stability``).

On a stiff table the DFC loop is an integrator behind the plant's delays and filters:
the setpoint ``z_cmd = z_ref - (kp dh + ki sum(dh) dt)`` moves the force by ``k`` per
metre (the impedance stiffness in series with the table, ~1.7 kN/m), and the reading
answers after

* ``ideal``: one period (the reading of period k is the contact force of period k-1's
  step, which the torque of period k-1 produced);
* ``fci``: one period more for the command (libfranka applies it at the next tick),
  libfranka's first-order torque filter ``C``, the F/T transport latency ``L`` periods
  and the sensor's moving average ``S``.

The analytic limit is the gain margin of the open loop (``kp`` is ~1e-3 of ``ki dt``
and left out)

    discrete    L(z) = k ki dt / (1 - z^-1) z^-(1 + d + L) C(z) S(z)      (sampled, exact)
    continuous  L(s) = ki k e^(-s T) F(s) / s,  T = (1 + d + L) dt + (taps - 1) dt / 2

(``F``: the torque filter and the optional F/T low-pass as first-order lags): the gain
at the phase crossover (-180 deg) set to 1. The measured limit: static episodes (the
DFC from contact at a constant 12 N reference, F/T noise off so that the episode is a
pure response; lost cycles as the profile has them), each classified as *decaying*
(the RMS deviation of the true force from the reference over the last 50 ms is under
:data:`DECAY_RATIO` of the one over the first 50 ms after contact) or *growing* (a
safety stop, or an oscillation that does not decay: beyond the limit it grows until
the torque-rate limit holds it at a limit cycle of ~1-5 N), bisected on log(ki). Close
to the limit a stable loop decays slowly, so the measured limit lies a little below
the true one (by ~5-10 % with these windows).
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from vaicam.config import VaicamConfig, default_config, dfc_tuned_section, override

#: The static episode of a measurement: contact from 0.5 mm, 0.35 s of DFC at 12 N.
EPISODE = {"speed_mps": 0.0, "static_duration_s": 0.3, "force_mean_n": 12.0,
           "force_amp_n": 0.0, "seed": 0}
#: [s] the windows compared: the first after contact and the last of the episode.
WINDOW_S = 0.05
#: Decaying: the last window's RMS deviation is under this share of the first's.
DECAY_RATIO = 0.05


@dataclass(frozen=True)
class LoopModel:
    """The DFC loop's plant as the bounds see it (from a config)."""

    k_npm: float           # force per metre of setpoint (impedance in series with table)
    dt: float
    delay_periods: int     # whole periods from the setpoint to the reading
    torque_gain: float     # the FCI's first-order filter gain per period (1: none)
    ft_gain: float         # the optional F/T low-pass (plant.ft_filter_cutoff_hz; 1: none)
    taps: int              # the F/T sensor's moving average (1: none)


def loop_model(cfg: VaicamConfig) -> LoopModel:
    """:class:`LoopModel` of ``cfg``'s plant (its table stiffness at the line's centre)."""
    from vaicam.plant.plant import Plant

    plant = Plant(cfg.plant)
    k_table = plant.contact_stiffness_npm(cfg.episode.line_y_center_m)
    k_imp = cfg.impedance.k_trans_npm
    k = k_imp * k_table / (k_imp + k_table)
    fci = cfg.plant.hardware == "fci"
    p = cfg.plant
    lat = int(math.ceil(p.ft_sensor_latency_s / plant.dt - 1e-9)) if fci else 0
    d = p.fci_command_delay_periods if fci else 0
    g = Plant._lowpass_alpha(p.fci_torque_cutoff_hz, plant.dt) \
        if fci and p.fci_torque_cutoff_hz < 1000.0 else 1.0
    return LoopModel(k, plant.dt, 1 + d + lat, g, plant._lp_alpha,
                     p.ft_sensor_fir_taps if fci else 1)


def _first_order(gain: float, z1: complex) -> complex:
    """``gain / (1 - (1 - gain) z^-1)`` at ``z^-1 = z1``."""
    return gain / (1.0 - (1.0 - gain) * z1)


def open_loop(m: LoopModel, w: float) -> complex:
    """The discrete open loop per unit ki at ``w`` [rad per period]."""
    z1 = cmath.exp(-1j * w)
    s = sum(z1 ** i for i in range(m.taps)) / m.taps
    return (m.k_npm * m.dt / (1.0 - z1) * z1 ** m.delay_periods
            * _first_order(m.torque_gain, z1) * _first_order(m.ft_gain, z1) * s)


def _phase(m: LoopModel, w: float) -> float:
    """The open loop's unwrapped phase at ``w`` (integrator -90 deg at w -> 0)."""
    n = max(8, int(w / 0.002))
    prev, acc = -math.pi / 2, -math.pi / 2
    for i in range(1, n + 1):
        ph = cmath.phase(open_loop(m, w * i / n))
        d = ph - prev
        d -= 2 * math.pi * round(d / (2 * math.pi))
        acc += d
        prev = ph
    return acc


def discrete_limit(m: LoopModel) -> tuple[float, float]:
    """``(ki_max, phase-crossover frequency [Hz])`` of the sampled loop."""
    lo, hi = 1e-4, math.pi
    if _phase(m, hi) > -math.pi:            # never crosses below Nyquist: crossover at pi
        w = hi
    else:
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if _phase(m, mid) > -math.pi else (lo, mid)
        w = 0.5 * (lo + hi)
    return 1.0 / abs(open_loop(m, w)), w / (2 * math.pi * m.dt)


def _tau(gain: float, dt: float) -> float:
    """The time constant of a first-order filter of ``gain`` per period."""
    return 0.0 if gain >= 1.0 else dt * (1.0 - gain) / gain


def continuous_limit(m: LoopModel) -> tuple[float, float]:
    """``(ki_max, phase-crossover frequency [Hz])`` of ``ki k e^(-sT) F(s) / s``."""
    T = m.delay_periods * m.dt + (m.taps - 1) * m.dt / 2
    taus = [_tau(m.torque_gain, m.dt), _tau(m.ft_gain, m.dt)]

    def phase(w: float) -> float:
        return -math.pi / 2 - w * T - sum(math.atan(w * t) for t in taus)

    lo, hi = 1e-6, 1e6
    for _ in range(200):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if phase(mid) > -math.pi else (lo, mid)
    w = math.sqrt(lo * hi)
    return w * math.prod(math.sqrt(1 + (w * t) ** 2) for t in taus) / m.k_npm, \
        w / (2 * math.pi)


def analytic_limits(cfg: VaicamConfig) -> dict[str, Any]:
    """Both bounds and the loop model they come from."""
    m = loop_model(cfg)
    kd, fd = discrete_limit(m)
    kc, fc = continuous_limit(m)
    return {"k_npm": m.k_npm, "delay_periods": m.delay_periods,
            "torque_filter_gain": m.torque_gain, "ft_taps": m.taps,
            "discrete": {"ki_max_mpns": kd, "crossover_hz": fd},
            "continuous": {"ki_max_mpns": kc, "crossover_hz": fc}}


def _static_cfg(cfg: VaicamConfig, ki: float) -> VaicamConfig:
    """The static episode at ``ki`` (the DFC law through ``dfc_tuned``, whose gain range
    reaches the ideal plant's limit; kp as the paper's DFC)."""
    return override(cfg, {"episode": {**EPISODE, "controller": "dfc_tuned"},
                          "plant": {"ft_noise_std_n": 0.0},
                          dfc_tuned_section(cfg.plant.hardware): {"ki_mpns": ki,
                                                                  "kp_mpn": cfg.dfc.kp_mpn},
                          "dfc": {"settle_s": 0.05, "approach_height_m": 0.0005}})


def growth(cfg: VaicamConfig, ki: float, plant=None) -> tuple[bool, float]:
    """One static episode at ``ki``: ``(growing, late / early RMS deviation)``."""
    from vaicam.control.phases import SETTLE
    from vaicam.rollout.episode import run_episode

    c = _static_cfg(cfg, ki)
    res = run_episode(c, plant=plant)
    col = res.columns
    on = np.flatnonzero(col["phase"] >= SETTLE)
    n = int(round(WINDOW_S / c.plant.timestep_s))
    if res.metrics["status"] != "completed" or on.size < 3 * n:
        return True, math.inf
    e = col["f_z_true_n"][on] - col["f_ref_n"][on]
    early = float(np.sqrt(np.mean(e[:n] ** 2)))
    late = float(np.sqrt(np.mean(e[-n:] ** 2)))
    ratio = late / early if early > 0 else math.inf
    return ratio > DECAY_RATIO, ratio


def measured_limit(cfg: VaicamConfig, lo: float, hi: float, steps: int = 6) -> dict[str, Any]:
    """Bisect log(ki) between ``lo`` (must decay) and ``hi`` (must grow), ``steps``
    times; the limit is the geometric mean of the final bracket."""
    from vaicam.errors import VaicamError
    from vaicam.plant.plant import Plant

    plant = Plant(_static_cfg(cfg, lo).plant)
    trials = []
    for ki, want in ((lo, False), (hi, True)):
        g, r = growth(cfg, ki, plant)
        trials.append({"ki_mpns": ki, "growing": g, "ratio": r})
        if g != want:
            raise VaicamError(f"stability: ki = {ki:g} {'grows' if g else 'decays'}; the "
                              "bracket must decay at its low end and grow at its high end")
    for _ in range(steps):
        mid = math.sqrt(lo * hi)
        g, r = growth(cfg, mid, plant)
        trials.append({"ki_mpns": mid, "growing": g, "ratio": r})
        lo, hi = (lo, mid) if g else (mid, hi)
    return {"ki_max_mpns": math.sqrt(lo * hi), "bracket": [lo, hi], "trials": trials}


def stability_report(profiles=("ideal", "fci"), cfg: VaicamConfig | None = None,
                     steps: int = 6) -> dict[str, Any]:
    """Measured and analytic limits per plant profile; the bracket starts at a factor
    4 either side of the discrete bound."""
    base = cfg or default_config()
    out: dict[str, Any] = {}
    for hw in profiles:
        c = override(base, "plant", hardware=hw)
        a = analytic_limits(c)
        kd = a["discrete"]["ki_max_mpns"]
        meas = measured_limit(c, kd / 4, kd * 4, steps)
        out[hw] = {"analytic": a, "measured": meas,
                   "measured_over_discrete": meas["ki_max_mpns"] / kd,
                   "measured_over_continuous":
                       meas["ki_max_mpns"] / a["continuous"]["ki_max_mpns"]}
    return out


def to_markdown(rep: dict[str, Any]) -> str:
    lines = ["| plant | k [N/m] | delay [periods] | measured ki_max [m/(N s)] | discrete "
             "bound | measured / discrete | continuous bound | measured / continuous |",
             "|---|---|---|---|---|---|---|---|"]
    for hw, r in rep.items():
        a, m = r["analytic"], r["measured"]
        lo, hi = m["bracket"]
        lines.append(f"| {hw} | {a['k_npm']:.0f} | {a['delay_periods']} | "
                     f"{m['ki_max_mpns']:.3g} ({lo:.3g}-{hi:.3g}) | "
                     f"{a['discrete']['ki_max_mpns']:.3g} ({a['discrete']['crossover_hz']:.0f} "
                     f"Hz) | {r['measured_over_discrete']:.2f} | "
                     f"{a['continuous']['ki_max_mpns']:.3g} "
                     f"({a['continuous']['crossover_hz']:.0f} Hz) | "
                     f"{r['measured_over_continuous']:.2f} |")
    return "\n".join(lines) + "\n"
