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

import argparse
import itertools
import math
import time
from pathlib import Path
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
    from vaicam.data.collect import run_plan
    from vaicam.data.protocols import EpisodePlan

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
    from vaicam.experiments.runner import run_tasks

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


def _grid_arg(text: str) -> tuple[str, tuple[float, ...]]:
    try:
        name, vals = text.split("=", 1)
        return name.strip(), tuple(float(v) for v in vals.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FIELD=v1,v2,..., got {text!r}") from None


def cmd_tune_hybrid(args: argparse.Namespace) -> int:
    from vaicam.config import default_config, load_config_file
    from vaicam.errors import VaicamError
    from vaicam.io import atomic_write_json

    if args.workers is not None and args.workers < 1:
        raise VaicamError(f"--workers must be >= 1, got {args.workers}")
    cfg = load_config_file(args.config) if args.config else default_config()
    grid = dict(args.grid) if args.grid else None
    rep = tune_hybrid(args.profile, args.seed, grid, cfg, args.max_duration, args.workers,
                      progress=not args.no_progress)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(args.out, rep)
    b = rep["best"]
    gains = ", ".join(f"{k} = {v:g}" for k, v in b["gains"].items())
    print(f"tune-hybrid: {len(rep['results'])} grid points x {len(rep['plans'])} DMA training "
          f"plans in {rep['wall_time_s']:.0f} s; best {gains}: mean RMSE "
          f"{b['rmse_mean_n']:.4f} N -> {args.out}")
    return 0


def register(subparsers) -> None:
    """Add ``vaicam tune-hybrid`` to the CLI's subparsers."""
    p = subparsers.add_parser("tune-hybrid", help="grid-search the hybrid force-impedance "
                                                  "gains on the DMA training plans")
    p.add_argument("--out", type=Path, required=True, help="JSON file for the results")
    p.add_argument("--profile", choices=("quick", "paper"), default="quick")
    p.add_argument("--seed", type=int, default=0, help="DMA protocol seed")
    p.add_argument("--grid", type=_grid_arg, action="append", metavar="FIELD=V1,V2,...",
                   help="grid of one HybridConfig field (repeatable; default: kp x ki_hz "
                        "as in docs/hybrid.md)")
    p.add_argument("--max-duration", type=float, default=None,
                   help="shorten each training plan to this many seconds")
    p.add_argument("--config", type=Path, help="JSON config (partial ok)")
    p.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_tune_hybrid)
