"""Experiment III on the surface suite (issue 23; ``vaicam experiment extensions --surfaces
suite``): every controller on every surface of :data:`vaicam.surfaces.SUITE`, the learned
ones with several model seeds.

Surfaces: the suite's training surfaces (``default`` and the families' training seeds:
what the data and every tuning saw) and its unseen ones (``soft``, ``pad_mu`` and the
families' unseen seeds), split by seed in the catalogue. Every surface gets the *same*
test lines (the Experiment III subset of the standard test set, :func:`plan_extensions`),
so the comparison is paired.

Models: the DMA (``vaicam``) and the Markov DMA (``dma_hist``: VAICAM-M and its
variants) trained on the ``dma_suite`` protocol with the ``mixed`` excitation (DMA plans
cycling over the suite's training surfaces; the unseen ones never), one model per
training seed of ``model_seeds``, all on the same data (``OUT/data/dma_suite``,
``OUT/models/<layout>[-train<k>]``; reused when complete). Each model's envelope is
its own data's, so the supervisor trusts it where the data went.

Outputs in ``OUT``: ``suite.json`` (per controller, surface and speed: the cell of each
seed (:func:`~vaicam.experiments.cells.cell_stats`), the mean over seeds and the worst
seed; the suite table (mean over the speeds); the supervisor's fallback share and its
detections by check; the goals of issue 23 evaluated), ``table_suite.md``,
``model_quality_suite.json`` / ``table_model_quality_suite.md`` (every model on the DFC
run of the same lines on each surface: one-step RMSE against persistence, action slope
against the plant's) and ``fig_suite_rmse.png``; per-episode results are cached under
``OUT/episodes/<controller>/<seed>/``.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from vaicam.config import VaicamConfig, default_config, to_dict
from vaicam.errors import ConfigError
from vaicam.io import atomic_write_json, atomic_write_text, sha256_file
from vaicam.registry import controller_info, file_stem, layout_of

#: The controllers of the suite: the classical ones (the paper's DFC, the tuned DFC, the
#: adaptive DFC, the idealised hybrid), the one-step perfect-model reference, and the
#: learned ones on the suite's data.
SUITE_CONTROLLERS = ("dfc", "dfc_tuned", "dfc_adaptive", "hybrid", "perfect", "vaicam",
                     "vaicam_m", "vaicam_m_plus", "vaicam_m_tuned", "vaicam_m_adaptive")
#: The deployable classical baselines the goals compare with.
CLASSICAL = ("dfc", "dfc_tuned", "dfc_adaptive")
MODEL_SEEDS = (0, 1, 2)
SUITE_PROTOCOL = "dma_suite"
SUITE_VARIANT = "mixed"
#: issue 23's goals: a learned controller worse than its own base DFC by more than this
#: (relative) in a cell, and VAICAM-M's largest ratio to ``perfect`` on the training surfaces.
BASE_TOLERANCE = 0.05
PERFECT_RATIO = 1.2


def base_of(controller: str) -> str:
    """The DFC a learned controller runs on (its row's gains and schedule)."""
    info = controller_info(controller)
    if info.adaptive:
        return "dfc_adaptive"
    return "dfc_tuned" if info.dfc_gains == "dfc_tuned" else "dfc"


def _seed_tag(seed: int | None) -> str:
    return "-" if seed is None else f"seed{seed}"


def run_experiment_suite(profile: str, out_dir: str | Path, *,
                         cfg: VaicamConfig | None = None, seed: int = 0,
                         model_seeds=MODEL_SEEDS, controllers=SUITE_CONTROLLERS,
                         surfaces=None, sizes=None, workers: int | None = None,
                         progress: bool = True, executor=None, quality: bool = True,
                         epochs: int | None = None) -> dict[str, Any]:
    """Run the suite and write its outputs; returns the ``suite.json`` dict.

    ``surfaces``: a subset of the suite (default: all); ``sizes``: a subset of the
    profile's Experiment III lines (:class:`~vaicam.experiments.experiment_ext.ExtSizes`);
    ``epochs``: training epochs of missing models (default: 10 on ``quick``, the
    config's otherwise)."""
    from vaicam.experiments.experiment_control import (
        check_controllers,
        run_groups_longest_first,
        sim_seconds,
    )
    from vaicam.experiments.experiment_ext import EXT_SIZES, plan_extensions
    from vaicam.experiments.models import ensure_seeded_models
    from vaicam.provenance import Stopwatch
    from vaicam.surfaces import SUITE, SUITE_TRAINING

    watch = Stopwatch()
    out = Path(out_dir)
    cfg = cfg or default_config()
    controllers = check_controllers(controllers, SUITE_CONTROLLERS)
    surfaces = list(surfaces or SUITE)
    bad = [s for s in surfaces if s not in SUITE]
    if bad:
        raise ConfigError(f"unknown suite surface(s) {bad}; valid: {', '.join(SUITE)}")
    model_seeds = tuple(int(k) for k in model_seeds)
    if not model_seeds or len(set(model_seeds)) != len(model_seeds):
        raise ConfigError("model seeds must be distinct and at least one")
    layouts = sorted({layout_of(c) for c in controllers} - {None})
    if epochs is None and profile == "quick":
        epochs = min(10, cfg.ensemble.epochs)
    mdirs = ensure_seeded_models(out, layouts, profile, cfg, model_seeds, seed=seed,
                                 workers=workers, progress=progress, executor=executor,
                                 epochs=epochs, variant=SUITE_VARIANT,
                                 protocol=SUITE_PROTOCOL) if layouts else {}
    plans = plan_extensions(profile, seed, surfaces=tuple(surfaces), sizes=sizes)
    speeds = (sizes or EXT_SIZES[profile]).speeds
    cfg_d = to_dict(cfg)
    tasks, index = _suite_tasks(controllers, model_seeds, mdirs, plans, cfg_d, out)
    weight = {"perfect": 10.0, "dfc": 1.0, "dfc_tuned": 1.0, "dfc_adaptive": 1.0, "hybrid": 1.0}
    results = run_groups_longest_first(
        tasks, lambda t: weight.get(t[2], 3.0) * sim_seconds(t[0]), "experiment III (suite)",
        workers, progress, executor)
    suite = summarize_suite(index, results, controllers, surfaces, speeds,
                            training=[s for s in surfaces if s in SUITE_TRAINING])
    suite.update(profile=profile, model_seeds=list(model_seeds),
                 models={k: [str(d) for d in v] for k, v in mdirs.items()},
                 data={"protocol": SUITE_PROTOCOL, "variant": SUITE_VARIANT,
                       "training_surfaces": list(SUITE_TRAINING)})
    if sizes is not None:
        suite["reduced"] = {"speeds_mps": list(sizes.speeds), "per_speed": sizes.per_speed}
    out.mkdir(parents=True, exist_ok=True)
    if quality and mdirs:
        suite["model_quality"] = write_suite_quality(out, mdirs, plans, profile, cfg, seed,
                                                     workers, progress, executor)
    from vaicam.experiments.palette import labels_of

    suite["labels"] = labels_of(list(controllers))
    plot_suite(suite, out / "fig_suite_rmse.png")
    suite["wall_time_s"] = watch.elapsed_s()
    atomic_write_text(out / "table_suite.md", suite_table_markdown(suite))
    atomic_write_json(out / "suite.json", suite)
    watch.write(out)               # out/provenance.json: code, libraries, machine, time
    return suite


def _suite_tasks(controllers, model_seeds, mdirs, plans, cfg_d: dict[str, Any],
                 out: Path) -> tuple[list, list]:
    """The lockstep tasks of the suite (per controller, model seed, surface and group of
    lines) and the (controller, seed, surface, plan) of each of their episodes, in order."""
    from vaicam.experiments.experiment_control import lockstep_groups
    from vaicam.experiments.experiment_ext import EXT_GROUP

    tasks, index = [], []
    for ctrl in controllers:
        lay = layout_of(ctrl)
        runs = ([(k, str(d)) for k, d in zip(model_seeds, mdirs[lay], strict=True)] if lay
                else [(None, None)])
        for k, mdir in runs:
            msha = sha256_file(Path(mdir) / "model.safetensors") if mdir else ""
            for surface, sp in plans.items():
                for grp in lockstep_groups(sp, EXT_GROUP):
                    caches = [str(out / "episodes" / file_stem(ctrl) / _seed_tag(k)
                                  / f"{p.name}.json") for p in grp]
                    tasks.append(([p.to_dict() for p in grp], cfg_d, ctrl, mdir, msha, caches,
                                  [False] * len(grp)))
                    index.extend((ctrl, k, surface, p) for p in grp)
    return tasks, index


# ------------------------------------------------------------------ summary
def summarize_suite(index, results, controllers, surfaces, speeds,
                    training=()) -> dict[str, Any]:
    """Per controller, surface and speed: each seed's cell, the mean over seeds and the
    worst seed; the suite table; fallback shares and detections; the goals."""
    from vaicam.experiments.cells import cell_stats

    speeds = [round(float(v), 4) for v in speeds]
    per: dict[tuple, list[dict]] = defaultdict(list)
    fb: dict[tuple, list[float]] = defaultdict(list)
    detected: dict[tuple, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    seeds_of: dict[str, list] = defaultdict(list)
    viol: dict[str, int] = defaultdict(int)
    for (ctrl, k, surface, p), r in zip(index, results, strict=True):
        m = r["metrics"]
        per[ctrl, k, surface, round(p.params["speed_mps"], 4)].append(m)
        fb[ctrl, surface].append(r.get("fallback_fraction", 0.0))
        for check, n in (m.get("faults_detected") or {}).items():
            detected[ctrl, surface][check] += int(n)
        iv = m.get("invariant_violations", 0)
        viol[ctrl] += int(sum(iv.values()) if isinstance(iv, dict) else iv)
        if k not in seeds_of[ctrl]:
            seeds_of[ctrl].append(k)
    rmse: dict[str, dict[str, Any]] = {}
    table: dict[str, dict[str, Any]] = {}
    for c in controllers:
        rmse[c], table[c] = {}, {}
        for s in surfaces:
            by_seed = {_seed_tag(k): [cell_stats(per[c, k, s, v]) for v in speeds]
                       for k in seeds_of[c]}
            means = np.array([[np.nan if cell["mean"] is None else cell["mean"]
                               for cell in cells] for cells in by_seed.values()])
            early = [int(sum(cells[i]["ended_early"] for cells in by_seed.values()))
                     for i in range(len(speeds))]
            rmse[c][s] = {"mean": _list(np.nanmean(means, axis=0)),
                          "worst": _list(np.nanmax(means, axis=0)),
                          "by_seed": {t: [cell["mean"] for cell in cells]
                                      for t, cells in by_seed.items()},
                          "n": [int(sum(cells[i]["n"] for cells in by_seed.values()))
                                for i in range(len(speeds))],
                          "ended_early": early}
            seed_means = np.nanmean(means, axis=1)
            table[c][s] = {"mean": _num(np.nanmean(means)), "worst": _num(np.nanmax(seed_means)),
                           "ended_early": int(sum(early))}
    out = {"speeds_mps": speeds, "surfaces": list(surfaces), "training_surfaces": list(training),
           "unseen_surfaces": [s for s in surfaces if s not in training],
           "controllers": list(controllers), "rmse_n": rmse, "table": table,
           "fallback_fraction": {c: {s: float(np.mean(fb[c, s])) if fb[c, s] else 0.0
                                     for s in surfaces} for c in controllers},
           "faults_detected": {c: {s: dict(detected[c, s]) for s in surfaces}
                               for c in controllers},
           "invariant_violations": dict(viol)}
    out["goals"] = evaluate_goals(out)
    return out


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _list(a) -> list[float | None]:
    return [_num(x) for x in a]


def _surface_mean(suite: dict[str, Any], c: str, surfaces) -> float | None:
    """Mean over ``surfaces`` (and their speeds and seeds) of ``c``'s RMSE."""
    vals = [suite["table"][c][s]["mean"] for s in surfaces]
    vals = [v for v in vals if v is not None]
    return float(np.mean(vals)) if vals and len(vals) == len(list(surfaces)) else None


def evaluate_goals(suite: dict[str, Any]) -> dict[str, Any]:
    """Issue 23's goals, as measured (each with what it compared)."""
    ctrls = suite["controllers"]
    learned = [c for c in ctrls if layout_of(c) is not None]
    classical = [c for c in CLASSICAL if c in ctrls]
    unseen = suite["unseen_surfaces"]
    goals: dict[str, Any] = {}
    if unseen and learned and classical:
        means = {c: _surface_mean(suite, c, unseen) for c in (*learned, *classical)}
        stops = {c: sum(suite["table"][c][s]["ended_early"] for s in unseen)
                 for c in (*learned, *classical)}
        ok = [c for c in learned if means[c] is not None and stops[c] == 0]
        best = min(ok, key=lambda c: means[c]) if ok else None
        best_classical = min((c for c in classical if means[c] is not None),
                             key=lambda c: means[c], default=None)
        goals["unseen_best_learned_beats_classical"] = {
            "met": bool(best is not None and best_classical is not None
                        and means[best] < means[best_classical]),
            "best_learned": best, "best_classical": best_classical,
            "suite_mean_n": means, "ended_early": stops}
    worse = []
    for c in learned:
        b = base_of(c)
        if b not in ctrls:
            continue
        for s in suite["surfaces"]:
            for i, v in enumerate(suite["speeds_mps"]):
                x, y = suite["rmse_n"][c][s]["mean"][i], suite["rmse_n"][b][s]["mean"][i]
                if x is not None and y is not None and x > (1 + BASE_TOLERANCE) * y:
                    worse.append({"controller": c, "base": b, "surface": s, "speed_mps": v,
                                  "ratio": x / y})
    if learned:
        goals["no_learned_worse_than_its_base"] = {
            "met": not worse, "tolerance": BASE_TOLERANCE,
            "cells": len(learned) * len(suite["surfaces"]) * len(suite["speeds_mps"]),
            "violations": sorted(worse, key=lambda w: -w["ratio"])}
    train = suite["training_surfaces"]
    if "vaicam_m" in ctrls and "perfect" in ctrls and train:
        ratios = []
        for i, _ in enumerate(suite["speeds_mps"]):
            a = [suite["rmse_n"]["vaicam_m"][s]["mean"][i] for s in train]
            b = [suite["rmse_n"]["perfect"][s]["mean"][i] for s in train]
            ok = all(x is not None for x in (*a, *b)) and sum(b) > 0
            ratios.append(float(np.mean(a) / np.mean(b)) if ok else None)
        goals["vaicam_m_within_perfect_on_training"] = {
            "met": all(r is not None and r <= PERFECT_RATIO for r in ratios),
            "limit": PERFECT_RATIO, "ratio_per_speed": ratios}
    return goals


# ------------------------------------------------------------------ model quality
def write_suite_quality(out: Path, mdirs: dict[str, list[Path]], plans, profile: str,
                        cfg: VaicamConfig, seed: int, workers, progress: bool,
                        executor) -> dict[str, Any]:
    """Every model on the DFC run of each surface's lines (one dataset per surface under
    ``OUT/data/lines/<surface>``): :func:`~vaicam.experiments.model_quality.model_quality`."""
    from vaicam.errors import DatasetError
    from vaicam.experiments.model_quality import model_quality

    models = {f"{lay}@{k}": d for lay, dirs in mdirs.items() for k, d in enumerate(dirs)}
    per: dict[str, Any] = {}
    for surface, sp in plans.items():
        ds = collect_lines(sp, out / "data" / "lines" / surface, cfg, profile, seed, workers,
                           progress, executor)
        try:
            per[surface] = model_quality(models, ds, workers=workers, progress=progress)
        except DatasetError as e:
            # the plant-slope probe's re-simulation disagrees with the dataset (seen on a
            # height-varying table): the one-step RMSEs without the slopes, and why
            per[surface] = _finite(model_quality(models, ds, slope_lines_per_speed=0,
                                                 workers=workers, progress=progress))
            per[surface]["slope_error"] = str(e)
    q = {"surfaces": per, "models": {k: str(v) for k, v in models.items()}}
    atomic_write_json(out / "model_quality_suite.json", q)
    atomic_write_text(out / "table_model_quality_suite.md", quality_suite_markdown(q))
    return q


def _finite(x):
    """``x`` with every non-finite float replaced by None (JSON)."""
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return None if isinstance(x, float) and not math.isfinite(x) else x


def collect_lines(plans, out: Path, cfg: VaicamConfig, profile: str, seed: int, workers,
                  progress: bool, executor) -> Path:
    """The DFC run of ``plans`` as a dataset in ``out`` (reused when it holds exactly these
    plans, verified)."""
    from vaicam.data.episodes import load_dataset, write_manifest
    from vaicam.errors import VaicamError
    from vaicam.io import output_folder
    from vaicam.rollout.collect import _collect_task
    from vaicam.rollout.episode import warm_up
    from vaicam.runner import run_tasks

    names = [p.name for p in plans]
    try:
        ds = load_dataset(out, verify=True)
        if ds.manifest.get("lines") == names and ds.manifest.get("config") == to_dict(cfg):
            return out
    except VaicamError:
        pass
    cfg_d = to_dict(cfg)
    with output_folder(out) as folder:
        warm_up(models=False)
        entries = run_tasks(_collect_task, [(p.to_dict(), cfg_d, str(folder)) for p in plans],
                            workers=workers, desc="collect lines", progress=progress,
                            executor=executor)
        write_manifest(folder, "test", profile, seed, entries, cfg_d,
                       extra={"lines": names, "data_variant": None, "exploration_m": 0.0})
    return out


def quality_suite_markdown(q: dict[str, Any]) -> str:
    """Per surface and model: the one-step RMSE over persistence and the slope over the
    plant's, each as the mean over the speeds (the per-speed tables follow)."""
    from vaicam.experiments.model_quality import quality_table_markdown

    models = list(q["models"])
    lines = ["### Model quality per surface", "",
             "Mean over the speeds of the one-step force RMSE / persistence and of the "
             "action slope / the plant's, on the DFC run of each surface's lines (< 1: below "
             "persistence; 1: the plant's slope):", "",
             "| surface | " + " | ".join(f"{m} RMSE/pers. | {m} slope ratio" for m in models)
             + " |", "|---|" + "---|---|" * len(models)]
    for s, r in q["surfaces"].items():
        pers = r["persistence_n"]["mean"]
        cells = []
        for m in models:
            mm = r["models"][m]
            rr = [a / b for a, b in zip(mm["rmse_n"]["mean"], pers, strict=True) if b]
            sr = [x for x in mm["slope_ratio"] if x is not None]
            cells += [f"{np.mean(rr):.2f}" if rr else "–", f"{np.mean(sr):.2f}" if sr else "–"]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines.append("")
    failed = [s for s, r in q["surfaces"].items() if r.get("slope_error")]
    if failed:
        lines += ["No slopes on " + ", ".join(f"`{s}`" for s in failed) + ": the plant-slope "
                  "probe's re-simulation differed from the surface's DFC dataset (" +
                  q["surfaces"][failed[0]]["slope_error"] + ").", ""]
    for s, r in q["surfaces"].items():
        lines.append(quality_table_markdown(r, title=f"Surface `{s}`"))
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ tables, figure
def _f(x) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.3g}"


def suite_table_markdown(suite: dict[str, Any]) -> str:
    """The suite table (surface x controller: mean over speeds, lines and seeds, and the
    worst seed), the per-speed tables, the supervisor's counts and the goals."""
    from vaicam.experiments.cells import EARLY_RULE
    from vaicam.experiments.palette import labels_of
    from vaicam.surfaces import get_surface

    ctrls = suite["controllers"]
    lab = labels_of(ctrls, suite.get("labels"))
    seeds = suite.get("model_seeds", [])
    lines = []
    if suite.get("profile") not in (None, "paper"):
        lines += [f"Profile `{suite.get('profile')}`: a smoke test, not a result.", ""]
    lines += [f"### The suite: force RMSE [N], mean over the speeds {suite['speeds_mps']} m/s "
              f"(and the lines, and the {len(seeds)} model seeds of the learned controllers); "
              "in brackets the worst seed's mean", "",
              "| surface | split | " + " | ".join(lab[c] for c in ctrls) + " |",
              "|---|---|" + "---|" * len(ctrls)]
    for s in suite["surfaces"]:
        split = "training" if s in suite["training_surfaces"] else "unseen"
        cells = []
        for c in ctrls:
            t = suite["table"][c][s]
            txt = _f(t["mean"])
            if layout_of(c) is not None and len(seeds) > 1:
                txt += f" ({_f(t['worst'])})"
            if t["ended_early"]:
                txt += f" [{t['ended_early']} ended early]"
            cells.append(txt)
        lines.append(f"| `{s}` | {split} | " + " | ".join(cells) + " |")
    for name, group in (("training", suite["training_surfaces"]),
                        ("unseen", suite["unseen_surfaces"])):
        if group:
            vals = [_surface_mean(suite, c, group) for c in ctrls]
            lines.append(f"| **mean, {name}** | | " + " | ".join(f"**{_f(v)}**" for v in vals)
                         + " |")
    lines += ["", EARLY_RULE, ""]
    lines += _goal_lines(suite, lab)
    lines += ["", "#### Per speed (mean over seeds; worst seed in brackets)", ""]
    for s in suite["surfaces"]:
        desc = get_surface(s).description
        lines += [f"Surface `{s}`" + (f" ({desc})" if desc else "") + ":", "",
                  "| v [m/s] | " + " | ".join(lab[c] for c in ctrls) + " |",
                  "|---|" + "---|" * len(ctrls)]
        for i, v in enumerate(suite["speeds_mps"]):
            cells = []
            for c in ctrls:
                r = suite["rmse_n"][c][s]
                txt = _f(r["mean"][i])
                if layout_of(c) is not None and len(seeds) > 1:
                    txt += f" ({_f(r['worst'][i])})"
                if r["ended_early"][i]:
                    txt += f" [{r['ended_early'][i]} e.e.]"
                cells.append(txt)
            lines.append(f"| {v:g} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += _supervisor_lines(suite, lab)
    lines.append("Safety: invariant violations " + ", ".join(
        f"{lab[c]} {suite['invariant_violations'].get(c, 0)}" for c in ctrls) + ".")
    return "\n".join(lines) + "\n"


def _goal_lines(suite: dict[str, Any], lab: dict[str, str]) -> list[str]:
    g = suite.get("goals", {})
    out = ["#### The goals of issue 23, as measured", ""]
    a = g.get("unseen_best_learned_beats_classical")
    if a:
        out.append(f"- Unseen surfaces, best learned controller without a stop "
                   f"({lab.get(a['best_learned'], a['best_learned'])}: "
                   f"{_f(a['suite_mean_n'].get(a['best_learned']))} N) against the best "
                   f"classical ({lab.get(a['best_classical'], a['best_classical'])}: "
                   f"{_f(a['suite_mean_n'].get(a['best_classical']))} N): "
                   f"**{'met' if a['met'] else 'not met'}**.")
    b = g.get("no_learned_worse_than_its_base")
    if b:
        worst = b["violations"][:5]
        out.append(f"- No learned controller worse than its own base DFC by more than "
                   f"{100 * b['tolerance']:.0f} % in any cell: **{'met' if b['met'] else 'not met'}**"
                   + (f" ({len(b['violations'])} of {b['cells']} cells; worst: "
                      + "; ".join(f"{lab.get(w['controller'], w['controller'])} on `{w['surface']}` "
                                  f"at {w['speed_mps']:g} m/s, {w['ratio']:.2f} x "
                                  f"{lab.get(w['base'], w['base'])}" for w in worst) + ")"
                      if worst else "") + ".")
    c = g.get("vaicam_m_within_perfect_on_training")
    if c:
        out.append("- Training surfaces, VAICAM-M / perfect per speed: "
                   + ", ".join(_f(r) for r in c["ratio_per_speed"])
                   + f" (limit {c['limit']:g}): **{'met' if c['met'] else 'not met'}**.")
    return out


def _supervisor_lines(suite: dict[str, Any], lab: dict[str, str]) -> list[str]:
    ctrls = [c for c in suite["controllers"] if layout_of(c) is not None or c == "perfect"]
    if not ctrls:
        return []
    lines = ["#### Supervisor", "",
             "Share of line steps with the residual forced to 0, and the detections by check "
             "(summed over the lines and seeds):", "",
             "| surface | " + " | ".join(lab[c] for c in ctrls) + " |",
             "|---|" + "---|" * len(ctrls)]
    for s in suite["surfaces"]:
        cells = []
        for c in ctrls:
            det = suite["faults_detected"][c][s]
            txt = f"{100 * suite['fallback_fraction'][c][s]:.0f} %"
            if det:
                txt += " (" + ", ".join(f"{k} {v}" for k, v in sorted(det.items())) + ")"
            cells.append(txt)
        lines.append(f"| `{s}` | " + " | ".join(cells) + " |")
    return lines + [""]


def plot_suite(suite: dict[str, Any], path: Path) -> None:
    """The suite table as a figure: per surface, every controller's mean RMSE (bars; the
    worst seed as a tick), training surfaces left of the line, unseen right."""
    from vaicam.experiments.palette import labels_of, styles
    from vaicam.experiments.report import _new_figure, _save_figure, legend_below

    ctrls = suite["controllers"]
    lab, sty = labels_of(ctrls, suite.get("labels")), styles(ctrls)
    surfaces = suite["surfaces"]
    fig, axes = _new_figure(1, width_in=max(8.0, 0.9 * len(surfaces) + 3), height_in=4.4)
    ax = axes[0][0]
    w = 0.8 / max(1, len(ctrls))
    x = np.arange(len(surfaces))
    for j, c in enumerate(ctrls):
        m = [suite["table"][c][s]["mean"] or np.nan for s in surfaces]
        ax.bar(x + (j - len(ctrls) / 2 + 0.5) * w, m, w, color=sty[c].color, label=lab[c])
        worst = [suite["table"][c][s]["worst"] or np.nan for s in surfaces]
        if layout_of(c) is not None:
            ax.plot(x + (j - len(ctrls) / 2 + 0.5) * w, worst, "_", color="k", ms=6)
    n_train = sum(s in suite["training_surfaces"] for s in surfaces)
    if 0 < n_train < len(surfaces):
        ax.axvline(n_train - 0.5, color="k", lw=0.8, ls="--")
    ax.set_xticks(x, surfaces, rotation=45, ha="right", fontsize=8)
    ax.set_yscale("log")
    ax.set_ylabel("force RMSE [N] (mean over speeds)")
    ax.set_title(f"Experiment III on the suite ({suite.get('profile')} profile; training "
                 "surfaces left of the dashed line, unseen right)", fontsize=9)
    legend_below(fig, [ax])
    _save_figure(fig, path)
