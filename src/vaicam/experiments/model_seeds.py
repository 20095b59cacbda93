"""Experiment II over several model seeds: how much a table cell hangs on one model.

``vaicam reproduce --model-seeds N`` trains, beside the run's models (training seed =
the run's seed), ``N - 1`` more SMA and DMA models on the *same* data with the
training seeds ``0 .. N-1`` (``models/sma-train<k>``, :func:`~vaicam.experiments.models.ensure_seeded_models`)
and runs Experiment II's learned controllers with each pair on the same test lines
(``control-train<k>/``; the DFC's episodes are the test set's own). Per controller and
speed it reports the RMSE of every seed and the spread ``(max - min) / mean`` over the
seeds (the goal: at most :data:`SPREAD_GOAL`), and the acceptance ratio of the
supervised controllers per seed. Results go to ``model_seeds.json`` and a section of
``report.md``.
"""

from __future__ import annotations

import math
from typing import Any

from vaicam.experiments.supervision import acceptance

#: The per-cell spread over the model seeds the tables aim at (10 %).
SPREAD_GOAL = 0.10
#: The controllers whose columns depend on the models (the DFC runs once, as a reference).
LEARNED = ("oracle", "vaicam", "oracle_safe", "vaicam_safe")


def spread(values: list[float | None]) -> float | None:
    """``(max - min) / mean`` of the finite values (None with fewer than two)."""
    v = [x for x in values if x is not None and math.isfinite(x)]
    if len(v) < 2:
        return None
    m = sum(v) / len(v)
    return (max(v) - min(v)) / m if m else None


def summarize(speeds: list[float], per_seed: dict[int, dict[str, Any]],
              supervisor_on: bool = True) -> dict[str, Any]:
    """``per_seed``: training seed -> that seed's ``control.json``. Per controller the
    RMSE of each seed per speed, the spread per speed and its largest value; per seed
    the acceptance of the supervised controllers."""
    seeds = sorted(per_seed)
    ctrls = [c for c in (*LEARNED, "dfc") if all(c in per_seed[k]["rmse_n"] for k in seeds)]
    rmse = {c: {str(k): per_seed[k]["rmse_n"][c] for k in seeds} for c in ctrls}
    sp = {c: [spread([per_seed[k]["rmse_n"][c][i] for k in seeds]) for i in range(len(speeds))]
          for c in ctrls}
    worst = {c: max((x for x in sp[c] if x is not None), default=None) for c in ctrls}
    acc = {str(k): acceptance(per_seed[k]["rmse_n"], ctrls, supervisor_on) for k in seeds}
    return {"speeds_mps": speeds, "seeds": seeds, "rmse_n": rmse, "spread": sp,
            "max_spread": worst, "goal": SPREAD_GOAL, "acceptance": acc}


def model_seeds_markdown(res: dict[str, Any], labels: dict[str, str] | None = None) -> str:
    """The section of report.md: per speed each controller's RMSE over the seeds (min -
    max) and its spread; then the largest spread and the acceptance per seed."""
    lab = labels or {}
    ctrls = [c for c in res["rmse_n"] if c != "dfc"]
    seeds = res["seeds"]
    head = ["v [m/s]", *(f"{lab.get(c, c)}: RMSE seeds {'/'.join(map(str, seeds))} [N] "
                         f"(spread)" for c in ctrls)]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, v in enumerate(res["speeds_mps"]):
        cells = [f"{v:g}"]
        for c in ctrls:
            vals = [res["rmse_n"][c][str(k)][i] for k in seeds]
            s = res["spread"][c][i]
            cells.append(" / ".join("–" if x is None else f"{x:.3g}" for x in vals)
                         + ("" if s is None else f" ({100 * s:.0f} %)"))
        rows.append("| " + " | ".join(cells) + " |")
    worst = ", ".join(f"{lab.get(c, c)} {100 * res['max_spread'][c]:.0f} %" for c in ctrls
                      if res["max_spread"][c] is not None)
    acc = "; ".join(
        f"seed {k}: " + ", ".join(f"{lab.get(c, c)} max {a['max']:.3f}"
                                  for c, a in res["acceptance"][k].items()
                                  if a["max"] is not None)
        for k in map(str, seeds))
    return ("## Experiment II over model seeds\n\n"
            f"The learned controllers with models of the training seeds "
            f"{', '.join(map(str, seeds))} (the same data, the same test lines). Spread = "
            "(max - min) / mean over the seeds per cell; the goal is at most "
            f"{100 * res['goal']:.0f} %. Largest spread per controller: {worst}. "
            f"Acceptance (supervised / its DFC, largest over the speeds): {acc}.\n\n"
            + "\n".join(rows) + "\n")
