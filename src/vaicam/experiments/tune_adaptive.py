"""``vaicam tune-adaptive``: the adaptive DFC's settings chosen on the suite's training
surfaces, with ``tune-dfc``'s rule (``dfc_adaptive``; docs/dfc_adaptive.md).

What is tuned: the fraction of the identified loop's stability limit the integral gain
may use (``dfc_adaptive.stability_fraction``) and which of the law's optional parts are
on: the setpoint feedforward of Seraji and Colbaugh (``feedforward`` and
``surface_feedforward`` together) and the transition guard (``guard_n``: the gain drops
to the paper's where the model does not explain the force). The nominal gains are
``dfc_tuned``'s (``vaicam tune-dfc``); the estimator's settings are fixed a priori
(their sources are in :class:`~vaicam.config.DFCAdaptiveConfig`).

Training data only: the episodes are the ``dma_suite`` protocol's *training* plans
(``plan_protocol("dma_suite", profile, seed)``, split ``train``, the ``paper`` variant:
no exploration) on the suite's training surfaces (``vaicam.surfaces.SUITE_TRAINING``;
a subset may be given, never an unseen surface). No test line is run.

Rule (``tune-dfc``'s, :func:`vaicam.experiments.tune_dfc.choose`):

1. *Admissible*: every plan completed, no contact recovery, no invariant violation.
2. *Best*: the admissible point with the lowest mean RMSE; its fraction must not be the
   top of the grid.
3. *Gain margin*: the chosen point is the best point's variant at half its fraction
   (a grid point, admissible): a gain margin of 2 on top of the identified limit.
"""

from __future__ import annotations

import itertools
import math
import time
from typing import Any

#: The documented grid: fractions of the identified stability limit, and the variants.
FRACTIONS = (0.125, 0.25, 0.5, 1.0, 2.0)
VARIANTS = {
    "plain": {"feedforward": False, "surface_feedforward": False, "guard_n": 0.0},
    "feedforward": {"feedforward": True, "surface_feedforward": True, "guard_n": 0.0},
    "guard": {"feedforward": False, "surface_feedforward": False, "guard_n": 1.0},
    "feedforward+guard": {"feedforward": True, "surface_feedforward": True, "guard_n": 1.0},
}
GAIN_MARGIN = 2.0


def training_plans(profile: str, seed: int, max_duration_s: float | None,
                   surfaces: tuple[str, ...] | None = None):
    """The ``dma_suite`` training plans (paper variant), each motion shortened to at most
    ``max_duration_s``; ``surfaces``: only the plans on these training surfaces."""
    from vaicam.data.protocols import plan_protocol
    from vaicam.errors import ConfigError
    from vaicam.experiments.tune_dfc import capped
    from vaicam.surfaces import SUITE_TRAINING

    if surfaces is not None:
        bad = [s for s in surfaces if s not in SUITE_TRAINING]
        if bad:
            raise ConfigError(f"tune-adaptive: {bad[0]!r} is not a training surface of the "
                              f"suite; valid: {', '.join(SUITE_TRAINING)}")
    if max_duration_s is not None and not (math.isfinite(max_duration_s) and max_duration_s > 0):
        raise ConfigError(f"max_duration_s must be > 0, got {max_duration_s!r}")
    plans = [p for p in plan_protocol("dma_suite", profile, seed, "paper")
             if p.split == "train" and (surfaces is None or p.params["surface"] in surfaces)]
    return capped(plans, max_duration_s)


def _episode(task: tuple[dict, dict, dict]) -> dict[str, Any]:
    """One (settings, plan) episode of ``dfc_adaptive``; top level for a process pool."""
    from vaicam.config import default_config, from_dict
    from vaicam.data.protocols import EpisodePlan
    from vaicam.rollout.plans import run_plan

    cfg_d, settings, plan_d = task
    cfg = from_dict({**cfg_d, "dfc_adaptive": {**cfg_d.get("dfc_adaptive", {}), **settings}},
                    default_config())
    m = run_plan(EpisodePlan.from_dict(plan_d), cfg, controller="dfc_adaptive").metrics
    return {"rmse_n": m["rmse_n"], "rmse_true_n": m["rmse_true_n"], "status": m["status"],
            "invariant_violations": int(sum(m["invariant_violations"].values())),
            "contact_recoveries": m["contact_recoveries"], "max_f_z_n": m["max_f_z_n"]}


def choose(rows: list[dict[str, Any]], margin: float) -> tuple[dict, dict]:
    """``(best, chosen)`` rows of the rule in the module docstring."""
    from vaicam.errors import ConfigError

    ok = [r for r in rows if r["admissible"]]
    if not ok:
        raise ConfigError("tune-adaptive: no grid point completed every training plan safely")
    best = min(ok, key=lambda r: r["rmse_mean_n"])
    g, var = best["settings"]["stability_fraction"], best["variant"]
    if g >= max(r["settings"]["stability_fraction"] for r in rows):
        raise ConfigError(f"tune-adaptive: the best fraction {g:g} is the top of the grid; "
                          "widen the grid")
    chosen = next((r for r in ok if r["variant"] == var and math.isclose(
        r["settings"]["stability_fraction"], g / margin, rel_tol=1e-9)), None)
    if chosen is None:
        raise ConfigError(f"tune-adaptive: no admissible point at fraction {g / margin:g} "
                          f"(the best {g:g} / margin {margin:g}) of variant {var!r}")
    return best, chosen


def tune_adaptive(profile: str = "paper", seed: int = 0, cfg=None,
                  max_duration_s: float | None = 10.0, workers: int | None = None,
                  progress: bool = False, margin: float = GAIN_MARGIN,
                  fractions=FRACTIONS, variants=tuple(VARIANTS),
                  surfaces: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Grid-search the adaptive DFC's settings on the suite's training plans; returns the
    report (every grid point, the best, the chosen settings)."""
    from vaicam.config import default_config, to_dict
    from vaicam.errors import ConfigError
    from vaicam.runner import run_tasks

    if not (math.isfinite(margin) and margin >= 1.0):
        raise ConfigError(f"tune-adaptive: margin must be >= 1, got {margin!r}")
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise ConfigError(f"tune-adaptive: unknown variant {bad[0] if bad else None!r}; "
                          f"valid: {', '.join(VARIANTS)}")
    if not fractions or not all(math.isfinite(g) and g > 0 for g in fractions):
        raise ConfigError("tune-adaptive: fractions must be finite and > 0")
    base = cfg or default_config()
    plans = training_plans(profile, seed, max_duration_s, surfaces)
    if not plans:
        raise ConfigError("tune-adaptive: no training plan on the given surfaces")
    combos = [(v, {"stability_fraction": float(g), **VARIANTS[v]})
              for v, g in itertools.product(variants, sorted(fractions))]
    cfg_d = to_dict(base)
    tasks = [(cfg_d, s, p.to_dict()) for _, s in combos for p in plans]
    t0 = time.perf_counter()
    out = run_tasks(_episode, tasks, workers=workers, desc="tune-adaptive", progress=progress)
    rows = []
    n = len(plans)
    for i, (var, settings) in enumerate(combos):
        eps = out[i * n:(i + 1) * n]
        ok = all(e["status"] == "completed" and e["invariant_violations"] == 0
                 and e["contact_recoveries"] == 0 and e["rmse_n"] is not None
                 and math.isfinite(e["rmse_n"]) for e in eps)
        per_surface: dict[str, list[float]] = {}
        for p, e in zip(plans, eps, strict=True):
            if e["rmse_n"] is not None:
                per_surface.setdefault(p.params["surface"], []).append(e["rmse_n"])
        rows.append({"variant": var, "settings": settings, "admissible": ok,
                     "rmse_mean_n": float(sum(e["rmse_n"] for e in eps) / n) if ok else None,
                     "rmse_n": [e["rmse_n"] for e in eps],
                     "rmse_by_surface_n": {k: float(sum(v) / len(v))
                                           for k, v in per_surface.items()},
                     "stops": sum(e["status"] != "completed" for e in eps),
                     "contact_recoveries": sum(e["contact_recoveries"] for e in eps),
                     "max_f_z_n": max(e["max_f_z_n"] for e in eps)})
    best, chosen = choose(rows, margin)
    return {"protocol": "dma_suite", "data_variant": "paper", "profile": profile, "seed": seed,
            "split": "train", "plans": [p.name for p in plans],
            "surfaces": sorted({p.params["surface"] for p in plans}),
            "max_duration_s": max_duration_s, "fractions": sorted(float(g) for g in fractions),
            "variants": {v: VARIANTS[v] for v in variants}, "margin": margin,
            "nominal_gains": {"kp_mpn": base.dfc_tuned.kp_mpn,
                              "ki_mpns": base.dfc_tuned.ki_mpns},
            "results": rows, "best": best, "chosen": chosen,
            "chosen_settings": chosen["settings"], "episodes": len(tasks),
            "wall_time_s": time.perf_counter() - t0}


def to_markdown(rep: dict[str, Any]) -> str:
    """The grid as a table: mean RMSE [N] per (variant, fraction); ``stop`` marks the
    inadmissible points, ``(best)`` the lowest RMSE, bold the chosen settings."""
    gs = rep["fractions"]
    lines = ["| variant \\ fraction of the stability limit | " + " | ".join(f"{g:g}" for g in gs)
             + " |", "|---|" + "---|" * len(gs)]
    for var in rep["variants"]:
        cells = []
        for g in gs:
            r = next(x for x in rep["results"] if x["variant"] == var
                     and x["settings"]["stability_fraction"] == g)
            if not r["admissible"]:
                cells.append(f"{r['stops']} stop / {r['contact_recoveries']} recov")
                continue
            txt = f"{r['rmse_mean_n']:.4f}" + (" (best)" if r is rep["best"]
                                                or r == rep["best"] else "")
            cells.append(f"**{txt}**" if r == rep["chosen"] else txt)
        lines.append(f"| {var} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
