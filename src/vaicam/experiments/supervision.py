"""What the supervisor did in a table, and the acceptance rule it is held to.

The supervised controllers (``oracle_safe``, ``vaicam_safe``, and the rows that follow a
configuration with the supervisor on: VAICAM+, VAICAM-P, VAICAM-M) fall back to their DFC
(``dfc``, or ``dfc_tuned`` for a row on the tuned gains) whenever the model is not
trusted. Two things are reported for each cell (controller x speed, and surface in
Experiment III):

* **the per-check counts** (:func:`count_checks`): how many times each of the
  supervisor's checks fired (``faults_detected`` by kind, summed over the cell's
  episodes), and the share of line periods with the residual forced to 0;
* **the acceptance rule** (:func:`acceptance`): a supervised controller is never worse
  than its fallback DFC by more than :data:`ACCEPT_MAX` - 1 (5 %) in any cell. The
  column is the ratio RMSE(supervised) / RMSE(its DFC) per cell and its maximum.

``tests/test_supervisor_acceptance.py`` checks the rule on tuning lines (seed 1000),
never on the test lines these tables report.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from vaicam.registry import controller_info

#: A supervised controller may be at most this many times its fallback DFC's RMSE.
ACCEPT_MAX = 1.05
#: The checks whose counts the tables show, in this order (faults_detected keys).
CHECKS = ("model_speed", "model_ood", "model_spread", "model_implausible", "model_error",
          "model_chatter", "model_nonfinite", "chatter", "contact_lost", "lift_off")


def is_supervised(name: str, supervisor_on: bool = True) -> bool:
    """Whether ``name`` runs a learned residual under the supervisor (its row says so,
    or it follows a configuration with the supervisor on: ``supervisor_on``)."""
    row = controller_info(name)
    if row.kind not in ("residual", "residual_plus") and not (row.kind == "plugin"
                                                             and row.layout):
        return False
    return row.supervised if row.supervised is not None else supervisor_on


def fallback_of(name: str) -> str:
    """The DFC a supervised controller falls back to (the row's PI gains)."""
    return "dfc_tuned" if controller_info(name).dfc_gains == "dfc_tuned" else "dfc"


def acceptance(rmse: Mapping[str, Sequence[float | None]], names: Iterable[str],
               supervisor_on: bool = True) -> dict[str, dict[str, Any]]:
    """Per supervised controller of ``names`` whose fallback DFC is in ``rmse``: its
    fallback, the ratio RMSE / RMSE(fallback) per cell, the largest ratio and whether
    it is at most :data:`ACCEPT_MAX` (``holds``)."""
    out = {}
    for name in names:
        if name not in rmse or not is_supervised(name, supervisor_on):
            continue
        base = fallback_of(name)
        if base not in rmse:
            continue
        ratio = [a / b if a is not None and b else None
                 for a, b in zip(rmse[name], rmse[base], strict=True)]
        vals = [r for r in ratio if r is not None and math.isfinite(r)]
        worst = max(vals) if vals else None
        out[name] = {"fallback": base, "ratio": ratio, "max": worst,
                     "holds": worst is not None and worst <= ACCEPT_MAX}
    return out


def count_checks(episodes: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    """``faults_detected`` summed over a cell's episodes (their metrics), every kind."""
    total: dict[str, int] = {}
    for m in episodes:
        for kind, n in (m.get("faults_detected") or {}).items():
            total[kind] = total.get(kind, 0) + int(n)
    return total


def checks_note(counts: Mapping[str, int]) -> str:
    """One table cell: the counts of the checks that fired (``–`` when none)."""
    parts = [f"{k.removeprefix('model_')} {counts[k]}" for k in CHECKS if counts.get(k)]
    parts += [f"{k} {n}" for k, n in sorted(counts.items()) if k not in CHECKS and n]
    return ", ".join(parts) if parts else "–"


def supervision_markdown(speeds: Sequence[float], acc: Mapping[str, Mapping[str, Any]],
                         checks: Mapping[str, Sequence[Mapping[str, int]]],
                         fallback: Mapping[str, Sequence[float | None]],
                         labels: Mapping[str, str] | None = None) -> str:
    """The supervised controllers of one table (``acc``: :func:`acceptance`): per speed
    the acceptance ratio (RMSE / RMSE of the fallback DFC), the share of line periods at
    the fallback and each check's count; then the largest ratio of each. Empty when none
    ran."""
    if not acc:
        return ""
    lab = labels or {}
    names = list(acc)
    header = ["v [m/s]"]
    for n in names:
        who = lab.get(n, n)
        header += [f"{who} / {lab.get(acc[n]['fallback'], acc[n]['fallback'])}",
                   f"{who} fallback", f"{who} checks fired"]
    rows = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for i, v in enumerate(speeds):
        cells = [f"{v:g}"]
        for n in names:
            r = acc[n]["ratio"][i]
            fb = (fallback.get(n) or [None] * len(speeds))[i]
            cells += ["–" if r is None else f"{r:.3f}",
                      "–" if fb is None else f"{100 * fb:.1f} %",
                      checks_note((checks.get(n) or [{}] * len(speeds))[i])]
        rows.append("| " + " | ".join(cells) + " |")
    worst = "; ".join(
        f"{lab.get(n, n)}: max {acc[n]['max']:.3f} "
        f"({'within' if acc[n]['holds'] else 'beyond'} {ACCEPT_MAX:g})"
        for n in names if acc[n]["max"] is not None)
    return ("Acceptance rule: a supervised controller at most "
            f"{100 * (ACCEPT_MAX - 1):.0f} % worse than its fallback DFC in any cell "
            f"(RMSE ratio <= {ACCEPT_MAX:g}). {worst}. Fallback = share of line periods "
            "with the residual forced to 0; checks fired = the supervisor's detections "
            "per check over the cell's episodes (a fault lasting several periods counts "
            "once).\n\n" + "\n".join(rows) + "\n")


# ------------------------------------------------------------ on tuning lines

#: The tuning lines' surfaces: the default table and Experiment III's two others.
TUNE_SURFACES = ("default", "soft", "pad_mu")


def tuning_lines(speeds: Sequence[float], n_per_speed: int = 1, max_duration_s: float = 4.0,
                 surfaces: Sequence[str] = TUNE_SURFACES) -> dict[str, list]:
    """The tuning lines (the test distribution drawn with the tuning seed 1000, never the
    test set's; :func:`vaicam.experiments.tune_plus.tuning_plans`), the same on every
    surface."""
    from vaicam.data.protocols import EpisodePlan
    from vaicam.experiments.tune_plus import TUNE_SEED, tuning_plans

    plans = tuning_plans(n_per_speed, tuple(speeds), seed=TUNE_SEED,
                         max_duration_s=max_duration_s)
    return {s: [EpisodePlan(f"{p.name}@{s}", p.split, p.motion, p.seed,
                            {**p.params, "surface": s}) for p in plans] for s in surfaces}


_LOADED: dict[str, Any] = {}


def _line_task(task: tuple) -> dict[str, Any]:
    """Worker: one controller on one tuning line; its cell metrics."""
    from vaicam.config import from_dict
    from vaicam.control.builders import make_residual_controller
    from vaicam.control.phases import LINE
    from vaicam.data.protocols import EpisodePlan
    from vaicam.ma.checkpoint import load_checkpoint
    from vaicam.rollout.plans import run_plan

    plan_d, cfg_d, controller, model = task
    cfg = from_dict({"episode": {"controller": controller}}, from_dict(cfg_d))
    if isinstance(model, str):
        if model not in _LOADED:
            _LOADED[model] = load_checkpoint(model)
        model = _LOADED[model]
    opt, layout = make_residual_controller(cfg, None, model=model)
    res = run_plan(EpisodePlan.from_dict(plan_d), cfg, controller, opt, layout)
    seg = res.columns["phase"] == LINE
    m = res.metrics
    return {"rmse_n": m["rmse_n"], "status": m["status"],
            "faults_detected": m["faults_detected"],
            "invariant_violations": int(sum(m["invariant_violations"].values())),
            "fallback_fraction": float(res.columns["fallback"][seg].mean()) if seg.any()
            else 0.0}


def run_acceptance(models: Mapping[str, Any], *, controllers: Sequence[str] = (
        "dfc", "oracle_safe", "vaicam_safe"), speeds: Sequence[float] = (0.05, 0.2, 0.3, 0.4,
                                                                         0.5),
                   n_per_speed: int = 1, surfaces: Sequence[str] = TUNE_SURFACES,
                   cfg=None, workers: int | None = None, max_duration_s: float = 4.0,
                   progress: bool = False) -> dict[str, Any]:
    """The acceptance rule on tuning lines: every controller on every line and surface.

    ``models``: ``{"sma": ..., "dma": ...}`` model folders (or loaded checkpoints, then
    ``workers`` must be 1). Returns per controller and surface the RMSE per speed (mean
    over the lines), the per-check counts and the fallback share per speed, and per
    surface :func:`acceptance` of the supervised controllers against their DFC.
    """
    from collections import defaultdict

    import numpy as np

    from vaicam.config import default_config, to_dict
    from vaicam.runner import run_tasks

    cfg = cfg or default_config()
    cfg_d = to_dict(cfg)
    need = {"dfc"} | {fallback_of(c) for c in controllers if is_supervised(c)}
    names = list(dict.fromkeys([*need, *controllers]))
    lines = tuning_lines(speeds, n_per_speed, max_duration_s, surfaces)
    tasks, index = [], []
    for c in names:
        layout = controller_info(c).layout
        model = None if layout is None else models[layout]
        model = str(model) if model is not None and not hasattr(model, "predictor") else model
        for s, plans in lines.items():
            for p in plans:
                tasks.append((p.to_dict(), cfg_d, c, model))
                index.append((c, s, round(p.params["speed_mps"], 4)))
    done = run_tasks(_line_task, tasks, workers=workers, desc="acceptance", progress=progress)
    per: dict[tuple, list[dict]] = defaultdict(list)
    for key, r in zip(index, done, strict=True):
        per[key].append(r)
    v = [round(x, 4) for x in speeds]

    def mean(rs, k):
        vals = [r[k] for r in rs if r[k] is not None and math.isfinite(r[k])]
        return float(np.mean(vals)) if vals else None

    rmse = {c: {s: [mean(per[c, s, x], "rmse_n") for x in v] for s in surfaces} for c in names}
    return {"speeds_mps": v, "surfaces": list(surfaces), "controllers": names,
            "rmse_n": rmse,
            "fallback": {c: {s: [mean(per[c, s, x], "fallback_fraction") for x in v]
                             for s in surfaces} for c in names},
            "checks": {c: {s: [count_checks(per[c, s, x]) for x in v] for s in surfaces}
                       for c in names},
            "not_completed": sum(r["status"] != "completed" for r in done),
            "invariant_violations": sum(r["invariant_violations"] for r in done),
            "acceptance": {s: acceptance({c: rmse[c][s] for c in names}, names,
                                         cfg.safety.supervisor.enabled) for s in surfaces}}


def acceptance_summary(result: Mapping[str, Any]) -> str:
    """The tuning-line acceptance as text: per surface the table of
    :func:`supervision_markdown`, then the largest ratio over everything."""
    out = []
    for s in result["surfaces"]:
        out += [f"Surface `{s}`:", "", supervision_markdown(
            result["speeds_mps"], result["acceptance"][s],
            {c: v[s] for c, v in result["checks"].items()},
            {c: v[s] for c, v in result["fallback"].items()})]
    worst = [(a["max"], c, s) for s, acc in result["acceptance"].items()
             for c, a in acc.items() if a["max"] is not None]
    if worst:
        m, c, s = max(worst)
        out.append(f"Largest ratio to the fallback DFC: {m:.3f} ({c} on `{s}`); "
                   f"episodes not completed {result['not_completed']}, invariant "
                   f"violations {result['invariant_violations']}.")
    return "\n".join(out) + "\n"
