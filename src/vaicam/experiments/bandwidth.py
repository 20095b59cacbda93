"""The closed force loop's bandwidth (-3 dB) of a DFC on a plant (``vaicam bandwidth``).

On static contact the force reference is a sine ``12 + 2 sin(2 pi f t)`` N; after the
loop's transient (five of its time constants ``1 / (k ki)``, at least 0.5 s) the gain is
the ratio of the amplitudes of the true contact force and of the reference at ``f``
(their Fourier coefficients over whole periods, at least 1 s of them), also for the
reading the controller used (on the ``fci`` plant delayed and filtered). The -3 dB
frequency is the first ``f`` of a doubling scan, from a quarter of the integrator's
``k ki / (2 pi)``, with a true-force gain under 1/sqrt(2), refined by bisection on
log f (``steps``). F/T noise stays on (the plant as it is), the seed fixed.

A ~10 Hz (-3 dB) force-control bandwidth is quoted for the Panda (on a secondary page
only, unverified); this measures what the simulated plant gives each DFC.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from vaicam.config import VaicamConfig, default_config, dfc_tuned_section, override

MEAN_N, AMP_N = 12.0, 2.0
#: The DFCs measured: the paper's gains and the tuned ones of the plant's profile.
DFCS = ("dfc", "dfc_tuned")


def _gains(cfg: VaicamConfig, controller: str) -> tuple[float, float]:
    if controller == "dfc":
        return cfg.dfc.kp_mpn, cfg.dfc.ki_mpns
    sec = getattr(cfg, dfc_tuned_section(cfg.plant.hardware))
    return sec.kp_mpn, sec.ki_mpns


def loop_gain(cfg: VaicamConfig, controller: str, f_hz: float, k_npm: float,
              plant=None) -> dict[str, float]:
    """One static episode with the sine at ``f_hz``: the gains of the true and the
    measured force over the reference (and the phase of the true one, degrees)."""
    from vaicam.control.phases import LINE
    from vaicam.rollout.episode import run_episode

    _, ki = _gains(cfg, controller)
    tau = 1.0 / max(k_npm * ki, 1e-9)
    periods = max(2, math.ceil(1.0 * f_hz))
    settle = max(0.5, 5.0 * tau)
    dur = settle + periods / f_hz
    c = override(cfg, {"episode": {"controller": controller, "speed_mps": 0.0,
                                   "static_duration_s": dur, "force_mean_n": MEAN_N,
                                   "force_amp_n": AMP_N, "force_freq_hz": f_hz,
                                   "force_phase_rad": 0.0, "seed": 0},
                       "dfc": {"settle_s": 0.2, "approach_height_m": 0.0005}})
    res = run_episode(c, plant=plant)
    col = res.columns
    seg = np.flatnonzero(col["phase"] == LINE)
    n = int(round(periods / f_hz / c.plant.timestep_s))
    if res.metrics["status"] != "completed" or seg.size < n:
        return {"true": math.nan, "measured": math.nan, "phase_deg": math.nan}
    idx = seg[-n:]
    t = col["t_s"][idx]
    e = np.exp(-2j * math.pi * f_hz * t)

    def coef(x: np.ndarray) -> complex:
        return complex(np.mean((x - x.mean()) * e))

    ref = coef(col["f_ref_n"][idx])
    true = coef(col["f_z_true_n"][idx]) / ref
    meas = coef(col["f_z_n"][idx]) / ref
    return {"true": abs(true), "measured": abs(meas),
            "phase_deg": math.degrees(math.atan2(true.imag, true.real))}


def bandwidth(cfg: VaicamConfig, controller: str, steps: int = 5) -> dict[str, Any]:
    """The -3 dB frequency [Hz] of ``controller``'s closed force loop on ``cfg``'s plant
    (true force), the measured force's gain there, and every frequency tried."""
    from vaicam.experiments.stability import loop_model
    from vaicam.plant.plant import Plant

    k = loop_model(cfg).k_npm
    _, ki = _gains(cfg, controller)
    plant = Plant(cfg.plant)
    target = 1.0 / math.sqrt(2.0)
    tried: list[dict[str, float]] = []

    def g(f: float) -> float:
        r = loop_gain(cfg, controller, f, k, plant)
        tried.append({"f_hz": f, **r})
        return r["true"]

    f_lo = max(0.02, 0.25 * k * ki / (2 * math.pi))
    if not g(f_lo) > target:
        return {"controller": controller, "ki_mpns": ki, "bandwidth_hz": None,
                "note": f"gain at {f_lo:.3g} Hz already below -3 dB", "tried": tried}
    f_hi = f_lo
    while True:
        f_hi *= 2.0
        if not g(f_hi) > target or f_hi > 120.0:
            break
        f_lo = f_hi
    for _ in range(steps):
        mid = math.sqrt(f_lo * f_hi)
        f_lo, f_hi = (mid, f_hi) if g(mid) > target else (f_lo, mid)
    f3 = math.sqrt(f_lo * f_hi)
    at = min(tried, key=lambda r: abs(math.log(r["f_hz"] / f3)))
    return {"controller": controller, "ki_mpns": ki, "bandwidth_hz": f3,
            "bracket_hz": [f_lo, f_hi], "integrator_hz": k * ki / (2 * math.pi),
            "measured_gain_near": at["measured"], "tried": tried}


def bandwidth_report(cfg: VaicamConfig | None = None, profiles=("ideal", "fci"),
                     controllers=DFCS, steps: int = 5) -> dict[str, Any]:
    """``{profile: {controller: bandwidth(...)}}``."""
    base = cfg or default_config()
    return {hw: {c: bandwidth(override(base, "plant", hardware=hw), c, steps)
                 for c in controllers} for hw in profiles}


def to_markdown(rep: dict[str, Any]) -> str:
    lines = ["| plant | DFC | ki [m/(N s)] | -3 dB bandwidth, true force [Hz] | k ki / 2 pi "
             "[Hz] | measured-force gain there |", "|---|---|---|---|---|---|"]
    for hw, per in rep.items():
        for c, r in per.items():
            bw = r.get("bandwidth_hz")
            lines.append(f"| {hw} | {c} | {r['ki_mpns']:.3g} | "
                         + (f"{bw:.3g} ({r['bracket_hz'][0]:.3g}-{r['bracket_hz'][1]:.3g})"
                            if bw is not None else "–")
                         + f" | {r.get('integrator_hz', math.nan):.3g} | "
                         f"{r.get('measured_gain_near', math.nan):.2f} |")
    return "\n".join(lines) + "\n"
