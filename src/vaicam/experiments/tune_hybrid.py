"""``vaicam tune-hybrid``: grid search of the hybrid controller's force gains on training data.

Training data only: the episodes are the DMA protocol's *training* plans
(``plan_protocol("dma", profile, seed)``, split ``train``: sinusoidal motions whose
speed sweeps 0 to 0.15-0.6 m/s with the exaggerated force references), never
the test set. Every grid point runs every plan with ``controller = "hybrid"``;
the objective is the mean force-tracking RMSE (``rmse_n``, the measured force,
as the experiments report it); a grid point with a safety stop, a contact
recovery or an output-invariant violation on any plan is rejected. Ties go to
the first grid point (grids are listed low to high gain). The result (every grid
point, the chosen gains) is written as JSON; docs/hybrid.md records the run that
set the ``HybridConfig`` defaults.
"""

from __future__ import annotations

import itertools
import math
import time
from typing import Any

#: The grid of the documented tuning run (docs/hybrid.md).
#: kd_z_nspm is not searched: a first run (docs/hybrid.md) showed it changes the
#: training RMSE by < 1e-3 N (in sliding contact zdot ~ 0); it stays at its default.
DEFAULT_GRID: dict[str, tuple[float, ...]] = {
    "kp": (0.0, 0.25, 0.5, 1.0),
    "ki_hz": (30.0, 100.0, 300.0, 1000.0),
}


def _episode(task: tuple[dict, dict, dict]) -> dict[str, Any]:
    """One (gains, plan) episode; top level so that a process pool can run it."""
    from vaicam.config import default_config, from_dict
    from vaicam.data.protocols import EpisodePlan
    from vaicam.rollout.collect import run_plan

    cfg_d, gains, plan_d = task
    cfg = from_dict({**cfg_d, "hybrid": {**cfg_d.get("hybrid", {}), **gains}}, default_config())
    res = run_plan(EpisodePlan.from_dict(plan_d), cfg, controller="hybrid")
    m = res.metrics
    return {"rmse_n": m["rmse_n"], "rmse_true_n": m["rmse_true_n"], "status": m["status"],
            "invariant_violations": int(sum(m["invariant_violations"].values())),
            "contact_recoveries": m["contact_recoveries"], "max_f_z_n": m["max_f_z_n"]}


def tune_hybrid(profile: str = "quick", seed: int = 0, grid: dict | None = None, cfg=None,
                max_duration_s: float | None = None, workers: int | None = 1,
                progress: bool = False) -> dict[str, Any]:
    """Grid-search ``HybridConfig`` gains on the DMA training plans; returns the report.

    Args:
        profile, seed: which DMA protocol (``plan_protocol("dma", profile, seed)``).
        grid: ``{field: values}`` over ``HybridConfig`` fields (default :data:`DEFAULT_GRID`).
        cfg: base configuration (default: the built-in one).
        max_duration_s: shorten each plan's motion to at most this long (None: as planned).
        workers: worker processes (1 = inline).
    """
    from vaicam.config import HybridConfig, default_config, to_dict
    from vaicam.data.protocols import EpisodePlan, plan_protocol
    from vaicam.errors import ConfigError
    from vaicam.runner import run_tasks

    grid = dict(DEFAULT_GRID if grid is None else grid)
    fields = set(HybridConfig.__dataclass_fields__)
    for k, vals in grid.items():
        if k not in fields:
            raise ConfigError(f"tune-hybrid: unknown HybridConfig field {k!r}; valid: "
                              f"{', '.join(sorted(fields))}")
        if not vals:
            raise ConfigError(f"tune-hybrid: grid of {k!r} is empty")
    if max_duration_s is not None and not (math.isfinite(max_duration_s) and max_duration_s > 0):
        raise ConfigError(f"tune-hybrid: max_duration_s must be > 0, got {max_duration_s!r}")
    base = cfg or default_config()
    plans = [p for p in plan_protocol("dma", profile, seed) if p.split == "train"]
    if max_duration_s is not None:
        plans = [EpisodePlan(p.name, p.split, p.motion, p.seed,
                             {**p.params, "duration_s": min(p.params["duration_s"],
                                                            max_duration_s)})
                 for p in plans]
    keys = list(grid)
    combos = [dict(zip(keys, (float(v) for v in vals), strict=True))
              for vals in itertools.product(*(grid[k] for k in keys))]
    cfg_d = to_dict(base)
    tasks = [(cfg_d, g, p.to_dict()) for g in combos for p in plans]
    t0 = time.perf_counter()
    out = run_tasks(_episode, tasks, workers=workers, desc="tune-hybrid", progress=progress)
    wall = time.perf_counter() - t0
    rows = []
    n = len(plans)
    for i, g in enumerate(combos):
        eps = out[i * n:(i + 1) * n]
        ok = all(e["status"] == "completed" and e["invariant_violations"] == 0
                 and e["contact_recoveries"] == 0 and e["rmse_n"] is not None for e in eps)
        mean = float(sum(e["rmse_n"] for e in eps) / n) if ok else None
        rows.append({"gains": g, "ok": ok, "rmse_mean_n": mean,
                     "rmse_n": [e["rmse_n"] for e in eps],
                     "rmse_true_mean_n": float(sum(e["rmse_true_n"] for e in eps) / n)
                     if ok else None,
                     "max_f_z_n": max(e["max_f_z_n"] for e in eps)})
    valid = [r for r in rows if r["ok"]]
    if not valid:
        raise ConfigError("tune-hybrid: no grid point completed every training plan safely")
    best = min(valid, key=lambda r: r["rmse_mean_n"])      # first of equals: min is stable
    return {"protocol": "dma", "profile": profile, "seed": seed, "split": "train",
            "plans": [p.name for p in plans], "max_duration_s": max_duration_s,
            "grid": {k: [float(v) for v in vs] for k, vs in grid.items()},
            "fixed": {k: v for k, v in to_dict(base.hybrid).items() if k not in grid},
            "results": rows, "best": best, "chosen_gains": best["gains"],
            "episodes": len(tasks), "wall_time_s": wall}
