"""``vaicam tune-dfc``: grid search of the DFC's PI gains on training plans (``dfc_tuned``).

Why: the paper's DFC gains (``dfc.kp_mpn = 1e-6`` m/N, ``dfc.ki_mpns = 2e-3``
m/(N s)) were set for the paper's Gazebo plant. In this plant the next force
follows the setpoint within one period (about 1.6 N/mm), so the PI loop tolerates
a far larger integral gain (docs/design.md section 18). Experiment II compares the
learned controllers with the paper's DFC *and* with this tuned one, so that the
strongest honest baseline is in the table.

Training data only: the episodes are the DMA protocol's *training* plans
(``plan_protocol("dma", profile, seed)``, split ``train``; the ``paper`` data
variant: the DFC alone, no exploration), which carry the exaggerated force sines
and the sweep of the tangential speed over 0 to 0.15-0.6 m/s. No test line is
ever run. Every grid point runs every plan with ``controller = "dfc_tuned"`` and
its gains in the ``dfc_tuned`` section.

Rule (documented in docs/dfc_tuned.md):

1. *Admissible*: every plan completed (no safety stop), no contact recovery, no
   output-invariant violation.
2. *Best*: the admissible point with the lowest mean measured-force RMSE
   (``rmse_n``, as the experiments score; ties go to the first point, grids run
   low to high). Its integral gain must lie inside the grid (not at its top end):
   an optimum at the edge is no optimum, widen the grid.
3. *Gain margin*: the chosen gains are the best point's kp with ``ki_best /
   margin`` (a grid point, admissible) -- a gain margin of 2 (6 dB) by default,
   the textbook minimum, so that the chosen loop is not tuned to the edge of its
   performance: past the optimum the loop rings (the loop gain per period is
   ``K_d,z ki dt``, with one period of sensor latency).

The result (every grid point, the chosen gains) is written as JSON; the chosen
gains are the defaults of the ``dfc_tuned`` section of the plant profile the search ran
on (``plant.hardware``: ``DFCTunedConfig`` for ``ideal``, ``DFCTunedFciConfig`` for
``fci``; :func:`vaicam.config.dfc_tuned_section`), and
``tests/test_experiments_tune_dfc.py`` reruns the rule on a reduced set to check that
it still picks them.
"""

from __future__ import annotations

import itertools
import math
import time
from typing import Any

#: ki multiples of the paper's gain, and kp values, of the documented run.
KI_FACTORS = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0, 256.0, 512.0, 1024.0)
KP_VALUES = (1e-6, 1e-4)
GAIN_MARGIN = 2.0


def default_grid(ki_paper_mpns: float) -> dict[str, tuple[float, ...]]:
    """The documented grid: ``ki = factor x the paper's ki`` for :data:`KI_FACTORS`."""
    return {"kp_mpn": KP_VALUES, "ki_mpns": tuple(f * ki_paper_mpns for f in KI_FACTORS)}


def training_plans(profile: str, seed: int, max_duration_s: float | None,
                   max_plans: int | None = None):
    """The DMA protocol's training plans (paper data variant), each motion shortened
    to at most ``max_duration_s`` (None: as planned); the first ``max_plans`` of them
    (None: all; a reduced check of the rule)."""
    from vaicam.data.protocols import plan_protocol
    from vaicam.errors import ConfigError

    if max_duration_s is not None and not (math.isfinite(max_duration_s) and max_duration_s > 0):
        raise ConfigError(f"max_duration_s must be > 0, got {max_duration_s!r}")
    plans = [p for p in plan_protocol("dma", profile, seed, "paper") if p.split == "train"]
    if max_plans is not None:
        plans = plans[:max_plans]
    return capped(plans, max_duration_s)


def capped(plans: list, max_duration_s: float | None) -> list:
    """``plans`` (:class:`~vaicam.data.protocols.EpisodePlan`) with their episodes cut to
    ``max_duration_s`` (None: as they are)."""
    from vaicam.data.protocols import EpisodePlan

    if max_duration_s is None:
        return plans
    return [EpisodePlan(p.name, p.split, p.motion, p.seed,
                        {**p.params, "duration_s": min(p.params["duration_s"], max_duration_s)})
            for p in plans]


def _episode(task: tuple[dict, dict, dict]) -> dict[str, Any]:
    """One (gains, plan) episode of ``dfc_tuned`` (its gains in the section of the plant
    profile it runs on); top level for a process pool."""
    from vaicam.config import default_config, dfc_tuned_section, from_dict
    from vaicam.data.protocols import EpisodePlan
    from vaicam.rollout.plans import run_plan

    cfg_d, gains, plan_d = task
    section = dfc_tuned_section(cfg_d["plant"]["hardware"])
    cfg = from_dict({**cfg_d, section: {**cfg_d.get(section, {}), **gains}},
                    default_config())
    m = run_plan(EpisodePlan.from_dict(plan_d), cfg, controller="dfc_tuned").metrics
    return {"rmse_n": m["rmse_n"], "rmse_true_n": m["rmse_true_n"], "status": m["status"],
            "invariant_violations": int(sum(m["invariant_violations"].values())),
            "contact_recoveries": m["contact_recoveries"], "max_f_z_n": m["max_f_z_n"]}


def _check_grid(grid: dict[str, tuple[float, ...]]) -> None:
    from vaicam.errors import ConfigError

    for k, vals in grid.items():
        if k not in ("kp_mpn", "ki_mpns"):
            raise ConfigError(f"tune-dfc: unknown gain {k!r}; valid: kp_mpn, ki_mpns")
        if not vals or not all(math.isfinite(v) and v >= 0 for v in vals):
            raise ConfigError(f"tune-dfc: grid of {k!r} must be non-empty finite gains >= 0")


def _rows(combos: list[dict], out: list[dict], n: int) -> list[dict[str, Any]]:
    rows = []
    for i, g in enumerate(combos):
        eps = out[i * n:(i + 1) * n]
        ok = all(e["status"] == "completed" and e["invariant_violations"] == 0
                 and e["contact_recoveries"] == 0 and e["rmse_n"] is not None
                 and math.isfinite(e["rmse_n"]) for e in eps)
        rows.append({"gains": g, "admissible": ok,
                     "rmse_mean_n": float(sum(e["rmse_n"] for e in eps) / n) if ok else None,
                     "rmse_true_mean_n": float(sum(e["rmse_true_n"] for e in eps) / n)
                     if ok else None,
                     "rmse_n": [e["rmse_n"] for e in eps],
                     "stops": sum(e["status"] != "completed" for e in eps),
                     "contact_recoveries": sum(e["contact_recoveries"] for e in eps),
                     "max_f_z_n": max(e["max_f_z_n"] for e in eps)})
    return rows


def choose(rows: list[dict[str, Any]], margin: float) -> tuple[dict, dict]:
    """``(best, chosen)`` rows of the rule in the module docstring."""
    from vaicam.errors import ConfigError

    ok = [r for r in rows if r["admissible"]]
    if not ok:
        raise ConfigError("tune-dfc: no grid point completed every training plan safely")
    best = min(ok, key=lambda r: r["rmse_mean_n"])         # first of equals: min is stable
    kp, ki = best["gains"]["kp_mpn"], best["gains"]["ki_mpns"]
    if ki >= max(r["gains"]["ki_mpns"] for r in rows):
        raise ConfigError(f"tune-dfc: the best integral gain {ki:g} is the top of the grid; "
                          "widen the grid")
    chosen = next((r for r in ok if r["gains"]["kp_mpn"] == kp
                   and math.isclose(r["gains"]["ki_mpns"], ki / margin, rel_tol=1e-9)), None)
    if chosen is None:
        raise ConfigError(f"tune-dfc: the grid has no admissible point at ki = {ki / margin:g} "
                          f"(the best {ki:g} / margin {margin:g}) with kp = {kp:g}")
    return best, chosen


def tune_dfc(profile: str = "paper", seed: int = 0, grid: dict | None = None, cfg=None,
             max_duration_s: float | None = 10.0, workers: int | None = None,
             progress: bool = False, margin: float = GAIN_MARGIN,
             max_plans: int | None = None) -> dict[str, Any]:
    """Grid-search the ``dfc_tuned`` PI gains on the DMA training plans; returns the report.

    Args:
        profile, seed: which DMA protocol (``plan_protocol("dma", profile, seed)``).
        grid: ``{"kp_mpn": values, "ki_mpns": values}`` (default :func:`default_grid`).
        cfg: base configuration (default: the built-in one).
        max_duration_s: shorten each plan's motion to at most this long (None: as planned).
        workers: worker processes (None: all cores).
        margin: the gain margin of the rule (module docstring).
        max_plans: only the first this many training plans (None: all; a reduced check).
    """
    from vaicam.config import default_config, dfc_tuned_section, to_dict
    from vaicam.errors import ConfigError
    from vaicam.runner import run_tasks

    base = cfg or default_config()
    grid = {**default_grid(base.dfc.ki_mpns), **(grid or {})}
    _check_grid(grid)
    if not (math.isfinite(margin) and margin >= 1.0):
        raise ConfigError(f"tune-dfc: margin must be >= 1, got {margin!r}")
    plans = training_plans(profile, seed, max_duration_s, max_plans)
    combos = [{"kp_mpn": float(kp), "ki_mpns": float(ki)}
              for kp, ki in itertools.product(grid["kp_mpn"], grid["ki_mpns"])]
    cfg_d = to_dict(base)
    tasks = [(cfg_d, g, p.to_dict()) for g in combos for p in plans]
    t0 = time.perf_counter()
    out = run_tasks(_episode, tasks, workers=workers, desc="tune-dfc", progress=progress)
    rows = _rows(combos, out, len(plans))
    best, chosen = choose(rows, margin)
    return {"protocol": "dma", "data_variant": "paper", "profile": profile, "seed": seed,
            "plant_hardware": base.plant.hardware,
            "section": dfc_tuned_section(base.plant.hardware),
            "split": "train", "plans": [p.name for p in plans], "max_duration_s": max_duration_s,
            "grid": {k: [float(v) for v in vs] for k, vs in grid.items()},
            "paper_gains": {"kp_mpn": base.dfc.kp_mpn, "ki_mpns": base.dfc.ki_mpns},
            "margin": margin, "results": rows, "best": best, "chosen": chosen,
            "chosen_gains": chosen["gains"],
            "episodes": len(tasks), "wall_time_s": time.perf_counter() - t0}


def to_markdown(rep: dict[str, Any]) -> str:
    """The grid as a table: mean RMSE [N] per (kp, ki); ``stop``/``recov`` mark the
    inadmissible points, ``(best)`` the lowest RMSE, bold the chosen gains."""
    kis = rep["grid"]["ki_mpns"]
    ki0 = rep["paper_gains"]["ki_mpns"]
    lines = ["| kp [m/N] \\ ki [m/(N s)] | " + " | ".join(f"{ki:g} (x{ki / ki0:g})" for ki in kis)
             + " |", "|---|" + "---|" * len(kis)]
    for kp in rep["grid"]["kp_mpn"]:
        cells = []
        for ki in kis:
            r = next(x for x in rep["results"]
                     if x["gains"] == {"kp_mpn": float(kp), "ki_mpns": float(ki)})
            if not r["admissible"]:
                cells.append(f"{r['stops']} stop / {r['contact_recoveries']} recov")
                continue
            txt = f"{r['rmse_mean_n']:.4f}" + (" (best)" if r["gains"] == rep["best"]["gains"]
                                                else "")
            cells.append(f"**{txt}**" if r["gains"] == rep["chosen_gains"] else txt)
        lines.append(f"| {kp:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
