"""Algorithm 1's argmin where it matters: coarse-to-fine against the dense grid in the study.

``vaicam bench --argmin RUN`` takes the models and the test set of a finished
``vaicam reproduce`` run and, for ORACLE (SMA), VAICAM (DMA) and VAICAM+ (DMA),
runs the first test line of every speed exactly as Experiment II does (the
default coarse-to-fine search, the compiled loop). At every step the optimizer
is asked, a dense twin (all 61 grid points, same model, same settings) first
adopts the live optimizer's previous decision exactly
(:meth:`~vaicam.control.optimizer.ResidualOptimizer.take_previous`, VAICAM+'s
off-grid residual included) and answers the same question; the live search then
answers and drives the episode, so the episode is Experiment II's.

Per line: the steps where both answered (no fallback), the fraction with the
same grid point (exact agreement), the fraction within one cell, the largest
distance in cells, and the largest cost gap ``L(r_fast) - L(r_dense)`` [N]
(>= 0: the dense grid point is the grid's minimiser). Results go to
``RUN/argmin/argmin.json`` and ``argmin.md``, and into ``RUN/report.md`` as a
section.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from vaicam.config import default_config, from_dict, override, to_dict
from vaicam.data.episodes import load_dataset
from vaicam.data.protocols import EpisodePlan
from vaicam.io import atomic_write_json, atomic_write_text, sha256_file

#: (controller, model folder under RUN/models) measured.
CASES = (("oracle", "sma"), ("vaicam", "dma"), ("vaicam_plus", "dma"))
SECTION = "## Algorithm 1's argmin: coarse-to-fine against the dense grid"


class _DenseShadow:
    """Wraps the live optimizer's ``step``: a dense twin answers each question first."""

    def __init__(self, live, twin):
        self.live, self.twin = live, twin
        self._step = live.step
        self.fast: list[int] = []
        self.dense: list[int] = []
        self.gap: list[float] = []

    def step(self, state, x_f, f_ref):
        twin, live = self.twin, self.live
        twin.take_previous(live)
        twin.step(state, x_f, f_ref)
        r = self._step(state, x_f, f_ref)
        if live.last_ok and twin.last_ok:
            self.fast.append(live.last_index)
            self.dense.append(twin.last_index)
            self.gap.append(live.last_cost - twin.last_cost)
        return r


def line_agreement(task: tuple) -> dict[str, Any]:
    """Worker: one controller on one planned test line with the dense shadow."""
    plan_d, cfg_d, controller, model_dir, layout = task
    from vaicam.control.builders import make_residual_controller
    from vaicam.ma.checkpoint import load_checkpoint
    from vaicam.rollout.plans import run_plan

    plan = EpisodePlan.from_dict(plan_d)
    cfg = from_dict({"episode": {"controller": controller}}, from_dict(cfg_d))
    model = load_checkpoint(model_dir, expected_layout=layout)
    live, lay = make_residual_controller(cfg, None, model=model)
    twin, _ = make_residual_controller(override(cfg, "optimizer", search="dense"), None,
                                       model=model)
    shadow = _DenseShadow(live, twin)
    live.step = shadow.step
    res = run_plan(plan, cfg, controller, live, lay)
    fast, dense = np.asarray(shadow.fast), np.asarray(shadow.dense)
    dist = np.abs(fast - dense)
    n = int(fast.size)
    return {"controller": controller, "plan": plan.name,
            "speed_mps": plan.params["speed_mps"], "steps": n,
            "exact": float((dist == 0).mean()) if n else float("nan"),
            "within_one_cell": float((dist <= 1).mean()) if n else float("nan"),
            "max_cells": int(dist.max()) if n else 0,
            "differing_steps": int((dist > 0).sum()),
            "max_cost_gap_n": float(max(shadow.gap)) if n else 0.0,
            "rmse_n": res.metrics["rmse_n"]}


def _tasks(run_dir: Path, speeds=None) -> tuple[list[tuple], dict[str, str]]:
    ds = load_dataset(run_dir / "data" / "test", verify=True)
    cfg_d = to_dict(from_dict(ds.manifest["config"], default_config()))
    first: dict[float, EpisodePlan] = {}
    for e in ds.episodes("test"):
        p = EpisodePlan.from_dict(e["params"])
        first.setdefault(round(p.params["speed_mps"], 4), p)
    tasks = []
    shas = {}
    for controller, layout in CASES:
        mdir = run_dir / "models" / layout
        shas[layout] = sha256_file(mdir / "model.safetensors")
        for v in sorted(first):
            if speeds is not None and not any(abs(v - w) < 1e-9 for w in speeds):
                continue
            tasks.append((first[v].to_dict(), cfg_d, controller, str(mdir), layout))
    tasks.sort(key=lambda t: t[0]["params"]["speed_mps"])  # longest lines first
    return tasks, shas


def run_argmin_agreement(run_dir: str | Path, workers: int | None = None,
                         progress: bool = True, speeds=None) -> dict[str, Any]:
    """Measure every case on one full test line per speed (``speeds``: only these);
    write the outputs."""
    from vaicam.rollout.episode import warm_up
    from vaicam.runner import run_tasks

    run_dir = Path(run_dir)
    tasks, shas = _tasks(run_dir, speeds)
    warm_up()
    rows = run_tasks(line_agreement, tasks, workers=workers, desc="argmin agreement",
                     progress=progress)
    rows.sort(key=lambda r: ([c for c, _ in CASES].index(r["controller"]), r["speed_mps"]))
    result = {"models_sha256": shas, "lines": rows, "summary": _summary(rows)}
    out = run_dir / "argmin"
    atomic_write_json(out / "argmin.json", result)
    text = agreement_markdown(result)
    atomic_write_text(out / "argmin.md", SECTION + "\n\n" + text)
    report = run_dir / "report.md"
    if report.is_file():
        atomic_write_text(report, replace_section(report.read_text(), SECTION, text))
    return result


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for controller, _ in CASES:
        r = [x for x in rows if x["controller"] == controller]
        steps = sum(x["steps"] for x in r)
        out[controller] = {
            "steps": steps,
            "exact": sum(x["exact"] * x["steps"] for x in r) / max(steps, 1),
            "within_one_cell": sum(x["within_one_cell"] * x["steps"] for x in r) / max(steps, 1),
            "max_cells": max((x["max_cells"] for x in r), default=0),
            "max_cost_gap_n": max((x["max_cost_gap_n"] for x in r), default=0.0)}
    return out


def agreement_markdown(result: dict[str, Any]) -> str:
    """The per-speed table (exact agreement, largest cell distance) and the summary."""
    rows = result["lines"]
    speeds = sorted({r["speed_mps"] for r in rows})
    names = [c for c, _ in CASES]
    by = {(r["controller"], r["speed_mps"]): r for r in rows}
    head = "| speed [m/s] | " + " | ".join(f"{c}: exact / max cells" for c in names) + " |"
    lines = [head, "|" + "---|" * (len(names) + 1)]
    for v in speeds:
        cells = []
        for c in names:
            r = by.get((c, v))
            cells.append("-" if r is None else f"{r['exact']:.4f} / {r['max_cells']}")
        lines.append(f"| {v:.2f} | " + " | ".join(cells) + " |")
    s = result["summary"]
    lines.append("| **all** | " + " | ".join(
        f"**{s[c]['exact']:.4f} / {s[c]['max_cells']}**" for c in names) + " |")
    lines.append("")
    lines.append("Steps compared (both searches answered): " + ", ".join(
        f"{c} {s[c]['steps']}" for c in names) + "; within one cell: " + ", ".join(
        f"{c} {s[c]['within_one_cell']:.5f}" for c in names) + "; largest cost gap "
        "L(r_fast) - L(r_dense): " + ", ".join(
        f"{c} {s[c]['max_cost_gap_n']:.2e} N" for c in names) + ".")
    return (
        "First test line of every speed, run as in Experiment II (coarse-to-fine, the "
        "default); at every step a dense twin (61 points) adopted the live optimizer's "
        "previous decision exactly and answered the same question. exact = same grid "
        "point; max cells = largest distance between the two answers, in grid cells "
        "(0.1 mm).\n\n" + "\n".join(lines) + "\n")


def replace_section(report: str, title: str, body: str) -> str:
    """``report`` with the section ``title`` (a ``## `` heading) set to ``body``: replaced
    where it exists, else inserted before the configuration section (or appended)."""
    block = title + "\n\n" + body.rstrip("\n") + "\n"
    parts = report.split("\n## ")
    head, sections = parts[0], ["## " + p for p in parts[1:]]
    sections = [s for s in sections if not s.startswith(title)]
    at = next((i for i, s in enumerate(sections) if s.startswith("## Configuration")),
              len(sections))
    sections.insert(at, block)
    return "\n".join([head.rstrip("\n") + "\n", *(s.rstrip("\n") + "\n" for s in sections)])


def load_result(run_dir: str | Path, models_sha256: dict[str, str]) -> dict[str, Any] | None:
    """``RUN/argmin/argmin.json`` when it was measured on these models, else None."""
    path = Path(run_dir) / "argmin" / "argmin.json"
    if not path.is_file():
        return None
    result = json.loads(path.read_text())
    return result if result.get("models_sha256") == models_sha256 else None


def load_section(run_dir: str | Path, models_sha256: dict[str, str]) -> str | None:
    """The report section of ``RUN/argmin/argmin.json`` when it was measured on these
    models, else None (``vaicam reproduce`` adds it to the report it writes)."""
    result = load_result(run_dir, models_sha256)
    return None if result is None else SECTION + "\n\n" + agreement_markdown(result)
