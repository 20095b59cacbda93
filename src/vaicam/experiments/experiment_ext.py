"""Experiment III (beyond the paper): the method's ceiling, a stronger baseline, harder
surfaces and VAICAM+.

Controllers (``vaicam.control.builders``):

    dfc          the base controller
    oracle       DFC + residual on the SMA (static data), as in the paper: no supervisor
    vaicam       DFC + residual on the DMA (moving data, default table), no supervisor
    oracle_safe, vaicam_safe
                 the same with the safety supervisor (its per-check counts per cell and
                 the acceptance ratio against the DFC: :mod:`vaicam.experiments.supervision`)
    vaicam_plus  VAICAM with the kept VAICAM+ extensions (docs/vaicam_plus.md)
    vaicam_p     VAICAM on the DMA-P: tangential position in the state, trained on
                 varied surfaces (protocol ``dma_surf``; never on the unseen ones)
    dfc_tuned    the DFC with the gains of ``vaicam tune-dfc`` (training plans only)
    hybrid       an idealised hybrid force-impedance controller after Iskandar et al.
                 2023, on the simulator's exact task-space model (docs/hybrid.md)
    perfect      the same optimizer with the simulator as its one-step model, noise-free
                 (not deployable: the one-step perfect-model reference in this plant)
    (plug-ins)   a researcher's own controller by import path or entry point
                 (:mod:`vaicam.control.plugin`, docs/own_controller.md); one that
                 declares a layout gets that model, like the learned controllers
    vaicam_m, vaicam_m_plus, vaicam_m_tuned, vaicam_m_plus_tuned
                 VAICAM-M (issue 13): VAICAM on the Markov model (``dma_hist``: command
                 increment and a one-step history as inputs, ``mixed`` data), without
                 and with the residual bleed, on the paper's DFC and on the tuned DFC;
                 their model is trained only when one of them is requested

Model quality (issue 13): ``model_quality.json`` / ``table_model_quality.md``, every
model the run uses (and the paper's DMA) on the DFC-executed test lines of the
profile (collected into ``OUT/data/test`` when missing): one-step RMSE against
persistence and the action slope against the plant's
(:mod:`vaicam.experiments.model_quality`).

Surfaces (``vaicam.surfaces``): the default table (the standard test set),
an unseen uniform surface and a variable one (stiffness and friction changing
along the line). Every surface gets the *same* test lines (references and seeds
of the standard test set), so the comparison is paired.

Profiles: ``quick`` (seconds-long lines at a few speeds, tiny models when none are
given) and ``paper`` (the first :attr:`ExtSizes.per_speed` lines of the paper test
set at :attr:`ExtSizes.speeds`; the 0.01 m/s lines, 120 s each, are left out to
keep ``perfect`` -- one physics step per candidate -- affordable).

Outputs in ``OUT``: ``extensions.json`` (``speeds_mps``, ``surfaces``,
``controllers``, ``rmse_n[controller][surface] = {"mean": [...], "std": [...], "n":
[...], "ended_early": [...], ...}`` (the cell rule of :mod:`vaicam.experiments.cells`:
early-ended episodes are in the mean over the part they ran and counted),
ratios to ``perfect`` and to VAICAM, invariant counts), ``table_extensions.md``,
``fig_extensions_rmse.png``, ``fig_extensions_trace.png``; per-episode results are
cached under ``OUT/episodes/`` like Experiment II.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vaicam.config import VaicamConfig, default_config, to_dict
from vaicam.data.protocols import EpisodePlan, plan_protocol
from vaicam.errors import ConfigError
from vaicam.experiments.models import ensure_models, variant_label
from vaicam.io import atomic_write_json, atomic_write_text, sha256_file
from vaicam.ma.layouts import LAYOUTS
from vaicam.registry import file_stem, is_plugin_name, layout_of

EXT_CONTROLLERS = ("dfc", "dfc_tuned", "oracle", "vaicam", "oracle_safe", "vaicam_safe",
                   "vaicam_plus", "vaicam_p", "hybrid", "perfect", "vaicam_m", "vaicam_m_plus",
                   "vaicam_m_tuned", "vaicam_m_plus_tuned")
#: (surface name, what it stands for)
EXT_SURFACES = (("default", "training table (standard test set)"),
                ("soft", "unseen: uniformly softer"),
                ("pad_mu", "variable: soft pad + mu ramp 0.1 -> 0.4"))
TRACE_SURFACE = "pad_mu"
TRACE_SPEED_MPS = 0.30
EXT_GROUP = 1  # see experiment_control.LOCKSTEP_GROUP


def model_layout(controller: str) -> str | None:
    """The model layout a controller of Experiment III needs (plug-ins: the declared one)."""
    return layout_of(controller)


@dataclass(frozen=True)
class ExtSizes:
    speeds: tuple[float, ...]
    per_speed: int


EXT_SIZES = {"quick": ExtSizes((0.1, 0.2, 0.5), 1),
             "paper": ExtSizes((0.05, 0.1, 0.2, 0.3, 0.4, 0.5), 3)}


def plan_extensions(profile: str, seed: int = 0,
                    surfaces=tuple(s for s, _ in EXT_SURFACES),
                    sizes: ExtSizes | None = None) -> dict[str, list[EpisodePlan]]:
    """The test lines of Experiment III, per surface (same lines on every surface);
    ``sizes``: a subset of the profile's test lines (a reduced run) instead of
    :data:`EXT_SIZES`."""
    if profile not in EXT_SIZES:
        raise ConfigError(f"unknown profile {profile!r}; valid: {', '.join(EXT_SIZES)}")
    sz = sizes or EXT_SIZES[profile]
    picked: list[EpisodePlan] = []
    count: dict[float, int] = defaultdict(int)
    for p in plan_protocol("test", profile, seed):
        v = round(p.params["speed_mps"], 4)
        if any(abs(v - s) < 1e-9 for s in sz.speeds) and count[v] < sz.per_speed:
            count[v] += 1
            picked.append(p)
    missing = [s for s in sz.speeds if count[round(s, 4)] == 0]
    if missing:
        raise ConfigError(f"profile {profile!r} has no test lines at {missing} m/s")
    return {s: [EpisodePlan(f"{p.name}@{s}", p.split, p.motion, p.seed,
                            {**p.params, "surface": s}) for p in picked] for s in surfaces}


def run_experiment_extensions(profile: str, out_dir: str | Path, *,
                              cfg: VaicamConfig | None = None,
                              models: dict[str, Path] | None = None, seed: int = 0,
                              workers: int | None = None, progress: bool = True,
                              executor=None, controllers=EXT_CONTROLLERS,
                              surfaces=None, variant: str = "paper",
                              quality: bool = True,
                              sizes: ExtSizes | None = None) -> dict[str, Any]:
    """Run Experiment III and write its outputs; returns the ``extensions.json`` dict.

    ``models``: existing ``sma`` / ``dma`` / ``dmap`` folders to use (the others are
    collected and trained under OUT on data of the training-data ``variant``);
    ``surfaces``: a subset of :data:`EXT_SURFACES`; ``quality``: also write the model
    quality report (:func:`write_model_quality`).
    """
    from vaicam.experiments.experiment_control import (
        check_controllers,
        run_groups_longest_first,
        sim_seconds,
    )
    from vaicam.experiments.report import NO_MODEL
    from vaicam.provenance import Stopwatch

    watch = Stopwatch()
    out = Path(out_dir)
    cfg = cfg or default_config()
    controllers = check_controllers(controllers, EXT_CONTROLLERS)
    need = {model_layout(c) for c in controllers} - {None}
    mdirs = ensure_models(out, [n for n in LAYOUTS if n in need], profile, cfg,
                          seed=seed, workers=workers, progress=progress, executor=executor,
                          given={k: v for k, v in (models or {}).items() if k in need},
                          variant=variant) if need else {}
    all_surfaces = [s for s, _ in EXT_SURFACES]
    surfaces = list(surfaces or all_surfaces)
    bad = [s for s in surfaces if s not in all_surfaces]
    if bad:
        raise ConfigError(f"unknown surface(s) {bad}; valid: {', '.join(all_surfaces)}")
    plans = plan_extensions(profile, seed, surfaces=tuple(surfaces), sizes=sizes)
    cfg_d = to_dict(cfg)
    trace_surface = TRACE_SURFACE if TRACE_SURFACE in plans else next(iter(plans))
    traced = min(plans[trace_surface], key=lambda p: abs(p.params["speed_mps"] - TRACE_SPEED_MPS))
    trace_name, trace_speed = traced.name, float(traced.params["speed_mps"])
    tasks, index = _ext_tasks(controllers, mdirs, plans, cfg_d, out, trace_name)
    # The perfect model's and the model controllers' groups are the long ones: start them first.
    weight = {"perfect": 10.0, "dfc": 1.0, "dfc_tuned": 1.0, "hybrid": 1.0,
              **{c: 1.0 for c in controllers if is_plugin_name(c) and not model_layout(c)}}
    results = run_groups_longest_first(
        tasks, lambda t: weight.get(t[2], 3.0) * sim_seconds(t[0]), "experiment III",
        workers, progress, executor)
    ext = summarize(index, results, controllers, surfaces, (sizes or EXT_SIZES[profile]).speeds,
                    supervisor_on=cfg.safety.supervisor.enabled)
    ext["profile"] = profile
    ext["plant_hardware"] = cfg.plant.hardware
    if sizes is not None:
        ext["reduced"] = {"speeds_mps": list(sizes.speeds), "per_speed": sizes.per_speed}
    ext["models"] = {k: str(v) for k, v in mdirs.items()}
    ext["data_variant"] = variant_label(mdirs) if mdirs else NO_MODEL
    if quality and mdirs:
        ext["model_quality"] = write_model_quality(out, mdirs, profile, cfg, seed, workers,
                                                   progress, executor)
    trace = {r_ctrl: r["trace"] for (r_ctrl, _, _), r in zip(index, results, strict=True)
             if "trace" in r}
    _write_ext_outputs(out, ext, controllers, trace, trace_speed, trace_surface)
    watch.write(out)               # out/provenance.json: code, libraries, machine, time
    return ext


def _ext_tasks(controllers, mdirs: dict[str, Path], plans: dict[str, list[EpisodePlan]],
               cfg_d: dict[str, Any], out: Path, trace_name: str) -> tuple[list, list]:
    """The lockstep tasks of Experiment III (one per controller, surface and group of
    lines; the traced line records its trace) and the (controller, surface, plan) of
    each of their episodes, in order."""
    from vaicam.experiments.experiment_control import lockstep_groups

    tasks, index = [], []
    for ctrl in controllers:
        mdir = str(mdirs[model_layout(ctrl)]) if model_layout(ctrl) else None
        msha = sha256_file(Path(mdir) / "model.safetensors") if mdir else ""
        for surface, sp in plans.items():
            for grp in lockstep_groups(sp, EXT_GROUP):
                caches = [str(out / "episodes" / file_stem(ctrl) / f"{p.name}.json")
                          for p in grp]
                want = [p.name == trace_name for p in grp]
                tasks.append(([p.to_dict() for p in grp], cfg_d, ctrl, mdir, msha, caches, want))
                index.extend((ctrl, surface, p) for p in grp)
    return tasks, index


def _write_ext_outputs(out: Path, ext: dict[str, Any], controllers, trace: dict[str, Any],
                       trace_speed: float, trace_surface: str) -> None:
    """Experiment III's figures, table and ``extensions.json`` (labels and overlaps added
    to ``ext``)."""
    from vaicam.experiments.palette import labels_of

    out.mkdir(parents=True, exist_ok=True)
    ext["labels"] = labels_of(list(controllers))
    ext["rmse_overlaps"] = plot_extensions(ext, out / "fig_extensions_rmse.png")
    if trace:
        ext["trace_speed_mps"] = trace_speed
        ext["trace_overlaps"] = plot_trace(trace, out / "fig_extensions_trace.png",
                                           ext["labels"], trace_speed, trace_surface)
    atomic_write_text(out / "table_extensions.md", extensions_table_markdown(ext))
    atomic_write_json(out / "extensions.json", ext)


def write_model_quality(out: Path, mdirs: dict[str, Path], profile: str, cfg: VaicamConfig,
                        seed: int, workers, progress: bool, executor) -> dict[str, Any]:
    """The model-quality report of the run's models on the profile's DFC test lines."""
    from vaicam.experiments.model_quality import model_quality, quality_table_markdown
    from vaicam.rollout.collect import collect, dataset_is_complete

    test = out / "data" / "test"
    if not dataset_is_complete(test, "test", profile, seed):
        collect("test", profile, test, seed=seed, workers=workers, cfg=cfg, progress=progress,
                executor=executor)
    q = model_quality({k: v for k, v in mdirs.items()}, test, workers=workers,
                      progress=progress)
    atomic_write_json(out / "model_quality.json", q)
    atomic_write_text(out / "table_model_quality.md", quality_table_markdown(q))
    return q


def summarize(index, results, controllers, surfaces, speeds,
              supervisor_on: bool = True) -> dict[str, Any]:
    """Per controller, surface and speed: the cell (:func:`~vaicam.experiments.cells.cell_stats`:
    RMSE mean/std over the episodes with a window, early-ended ones included; counts);
    ratios; safety counts; the supervisor's detections by kind and the acceptance ratio
    of the supervised controllers against their DFC (``supervisor_on``: the config's)."""
    from vaicam.experiments.cells import cell_stats, has_window
    from vaicam.experiments.supervision import acceptance, count_checks

    per: dict[tuple, list[dict]] = defaultdict(list)
    per_true: dict[tuple, list[float]] = defaultdict(list)   # against the true force
    holds: dict[str, int] = defaultdict(int)
    viol: dict[str, int] = defaultdict(int)
    not_done: dict[str, int] = defaultdict(int)
    fallback: dict[tuple, list[float]] = defaultdict(list)
    fb_cell: dict[tuple, list[float]] = defaultdict(list)
    for (ctrl, surface, p), r in zip(index, results, strict=True):
        m = r["metrics"]
        per[ctrl, surface, round(p.params["speed_mps"], 4)].append(m)
        fb_cell[ctrl, surface, round(p.params["speed_mps"], 4)].append(
            r.get("fallback_fraction", 0.0))
        if has_window(m.get("rmse_true_n")):
            per_true[ctrl, surface, round(p.params["speed_mps"], 4)].append(m["rmse_true_n"])
        holds[ctrl] += int(m.get("sensor_hold_steps", 0) or 0)
        iv = m.get("invariant_violations", 0)
        viol[ctrl] += int(sum(iv.values()) if isinstance(iv, dict) else iv)
        not_done[ctrl] += int(m["status"] != "completed")
        fallback[ctrl, surface].append(r.get("fallback_fraction", 0.0))
    speeds = [round(v, 4) for v in speeds]
    keys = ("mean", "std", "n", "ended_early", "no_window", "lost_contact")
    rmse = {}
    for c in controllers:
        rmse[c] = {}
        for s in surfaces:
            cells = [cell_stats(per[c, s, v]) for v in speeds]
            rmse[c][s] = {k: [cell[k] for cell in cells] for k in keys}
            # What the robot felt (rmse_n scores a held reading during a supervisor hold).
            rmse[c][s]["mean_true"] = [float(np.mean(per_true[c, s, v])) if per_true[c, s, v]
                                       else None for v in speeds]

    def ratio(a: str, b: str) -> dict[str, list[float | None]] | None:
        if a not in rmse or b not in rmse:
            return None
        return {s: [(x / y if x is not None and y else None)
                    for x, y in zip(rmse[a][s]["mean"], rmse[b][s]["mean"], strict=True)]
                for s in surfaces}

    checks = {c: {s: [count_checks(per[c, s, v]) for v in speeds] for s in surfaces}
              for c in controllers}
    fb_speed = {c: {s: [float(np.mean(fb_cell[c, s, v])) if fb_cell[c, s, v] else None
                        for v in speeds] for s in surfaces} for c in controllers}
    accept = {s: acceptance({c: rmse[c][s]["mean"] for c in controllers}, controllers,
                            supervisor_on) for s in surfaces}
    return {"speeds_mps": speeds, "surfaces": surfaces,
            "surface_notes": dict(EXT_SURFACES), "controllers": list(controllers),
            "rmse_n": rmse, "faults_detected": checks, "fallback_fraction_per_speed": fb_speed,
            "acceptance": accept,
            "ratio_vaicam_over_perfect": ratio("vaicam", "perfect"),
            "ratio_vaicam_plus_over_vaicam": ratio("vaicam_plus", "vaicam"),
            "ratio_vaicam_plus_over_perfect": ratio("vaicam_plus", "perfect"),
            "ratio_vaicam_p_over_vaicam": ratio("vaicam_p", "vaicam"),
            "ratio_hybrid_over_vaicam": ratio("hybrid", "vaicam"),
            "ratio_dfc_tuned_over_vaicam": ratio("dfc_tuned", "vaicam"),
            "ratio_vaicam_m_over_perfect": ratio("vaicam_m", "perfect"),
            "ratio_vaicam_m_plus_over_dfc_tuned": ratio("vaicam_m_plus", "dfc_tuned"),
            "invariant_violations": dict(viol), "episodes_not_completed": dict(not_done),
            "sensor_hold_steps": dict(holds),
            # share of line steps with the residual forced to 0 by the supervisor
            "fallback_fraction": {c: {s: float(np.mean(fallback[c, s])) if fallback[c, s]
                                      else 0.0 for s in surfaces} for c in controllers}}


def _fmt(x) -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.3g}"


def _cell(r: dict[str, list], i: int, true_first: bool = False) -> str:
    early = r.get("ended_early", [0] * (i + 1))[i]
    one = r.get("n", [None] * (i + 1))[i] == 1          # one episode: no spread to show
    txt = ("–" if r["mean"][i] is None else f"{_fmt(r['mean'][i])} (n=1)" if one
           else f"{_fmt(r['mean'][i])} ± {_fmt(r['std'][i])}")
    if true_first:                      # fci: the true force leads, the measured beside
        txt = f"{_fmt(r.get('mean_true', [None] * (i + 1))[i])} / {txt}"
    return txt + (f" ({early} ended early)" if early else "")


#: The ratio columns of the Experiment III table: (key of extensions.json, numerator,
#: denominator); a column is shown only when both controllers ran.
RATIO_COLUMNS = (("ratio_vaicam_over_perfect", "vaicam", "perfect"),
                 ("ratio_vaicam_plus_over_vaicam", "vaicam_plus", "vaicam"))


def _labels(ext: dict[str, Any]) -> dict[str, str]:
    from vaicam.experiments.palette import labels_of

    return labels_of(ext["controllers"], ext.get("labels"))


def extensions_table_markdown(ext: dict[str, Any], caveat: bool = True) -> str:
    """One table per surface: RMSE mean ± std per controller and speed, and the ratios of
    the controllers that ran; ``caveat``: the smoke-test warning of a profile other than
    ``paper`` (a report has its own at the top)."""
    from vaicam.experiments.cells import EARLY_RULE, n_note
    from vaicam.experiments.report import plant_line

    ctrls = ext["controllers"]
    lab = _labels(ext)
    fci = ext.get("plant_hardware") == "fci"
    ratios = [(key, f"{lab[a]} / {lab[b]}") for key, a, b in RATIO_COLUMNS
              if a in ctrls and b in ctrls and ext.get(key)]
    lines = [plant_line(ext.get("plant_hardware"))
             + (" Each cell: RMSE against the true contact force / against the reading the "
                "controller used (mean ± std of the latter)." if fci else ""), ""]
    if caveat and ext.get("profile") not in (None, "paper"):
        from vaicam.experiments.report_text import profile_caveat

        counts = {c: ext["rmse_n"][c][s].get("n", []) for c in ctrls for s in ext["surfaces"]}
        lines += [profile_caveat(ext["profile"], None, {"n_traj": counts}).rstrip(), ""]
    for s in ext["surfaces"]:
        note = ext["surface_notes"].get(s, "")
        lines += [f"### Surface `{s}`" + (f": {note}" if note else ""), "",
                  "| v [m/s] | " + " | ".join(f"{lab[c]} [N]" for c in ctrls)
                  + " | n per cell |" + "".join(f" {h} |" for _, h in ratios),
                  "|---|" + "---|" * (len(ctrls) + 1 + len(ratios))]
        for i, v in enumerate(ext["speeds_mps"]):
            cells = [_cell(ext["rmse_n"][c][s], i, fci) for c in ctrls]
            ns = n_note({lab[c]: {"n": ext["rmse_n"][c][s].get("n", [None] * (i + 1))[i]}
                         for c in ctrls})
            rs = [_fmt(ext[key].get(s, [None] * (i + 1))[i]) for key, _ in ratios]
            lines.append(f"| {v:g} | " + " | ".join(cells) + f" | {ns} |"
                         + "".join(f" {r} |" for r in rs))
        lines += [] if fci else _true_force_lines(ext, s, ctrls, lab)
        fb = [f"{lab[c]} {100 * ext['fallback_fraction'][c][s]:.0f} %" for c in ctrls
              if layout_of(c) is not None or c == "perfect" or is_plugin_name(c)]
        if fb:
            lines += ["", "Supervisor fallback (residual forced to 0) on the line: "
                      + ", ".join(fb) + "."]
        lines += _supervision_lines(ext, s)
        lines.append("")
    if "data_variant" in ext:
        from vaicam.experiments.report import variant_line

        lines += [variant_line(ext["data_variant"]), ""]
    notes = [EARLY_RULE]
    if "perfect" in ctrls:
        notes.append("perfect = the same optimizer with the simulator as its noise-free "
                     "one-step model (a reference, not a bound).")
    if "hybrid" in ctrls:
        notes.append("hybrid = an idealised hybrid force-impedance controller on the "
                     "simulator's exact task-space model.")
    lines.append(" ".join(notes))
    lines.append("")
    for line in overlap_lines(ext):
        lines += [line, ""]
    lines.append("Safety: invariant violations per controller "
                 + ", ".join(f"{lab[c]} {ext['invariant_violations'].get(c, 0)}" for c in ctrls)
                 + "; episodes ended early "
                 + ", ".join(f"{lab[c]} {ext['episodes_not_completed'].get(c, 0)}"
                             for c in ctrls)
                 + ".")
    return "\n".join(lines) + "\n"


def _supervision_lines(ext: dict[str, Any], s: str) -> list[str]:
    """The supervised controllers on surface ``s``: acceptance ratio, fallback share and
    per-check counts per speed (:func:`~vaicam.experiments.supervision.supervision_markdown`)."""
    from vaicam.experiments.supervision import supervision_markdown

    acc = (ext.get("acceptance") or {}).get(s)
    if not acc:
        return []
    text = supervision_markdown(
        ext["speeds_mps"], acc, {c: v[s] for c, v in ext.get("faults_detected", {}).items()},
        {c: v[s] for c, v in ext.get("fallback_fraction_per_speed", {}).items()})
    return ["", text.rstrip("\n")]


def _true_force_lines(ext: dict[str, Any], s: str, ctrls, lab: dict[str, str]) -> list[str]:
    """RMSE against the true contact force on surface ``s``, shown where a stop or a
    sensor hold occurred (``rmse_n`` then scores a held or partial reading)."""
    held = any(ext.get("sensor_hold_steps", {}).get(c, 0) for c in ctrls)
    stopped = any(any(ext["rmse_n"][c][s].get("ended_early", ())) for c in ctrls)
    if not (held or stopped) or "mean_true" not in ext["rmse_n"][ctrls[0]][s]:
        return []
    rows = [f"| {v:g} | " + " | ".join(_fmt(ext["rmse_n"][c][s]["mean_true"][i])
                                      for c in ctrls) + " |"
            for i, v in enumerate(ext["speeds_mps"])]
    return ["", "Against the true contact force (sensor holds: " + ", ".join(
        f"{lab[c]} {ext.get('sensor_hold_steps', {}).get(c, 0)}" for c in ctrls) + "):", "",
            "| v [m/s] | " + " | ".join(f"{lab[c]} true [N]" for c in ctrls) + " |",
            "|---|" + "---|" * len(ctrls), *rows]


def extensions_figure(ext: dict[str, Any]) -> Any:
    """Force-tracking RMSE vs speed, one panel per surface (shared y-axis), every
    controller in its palette style; a curve hidden under another has a halo and a note
    in the legend (``fig.vaicam_overlaps``: ``{surface: overlaps}``)."""
    from vaicam.experiments.palette import styles
    from vaicam.experiments.report import (
        _curve_note,
        _new_figure,
        _plot_band,
        _variant_phrase,
        curve_overlaps,
        halo_depths,
        legend_below,
        n_phrase,
    )

    surfaces = ext["surfaces"]
    ctrls = ext["controllers"]
    lab, style = _labels(ext), styles(ctrls)
    fig, axes = _new_figure(len(surfaces), width_in=4.2 * len(surfaces) + 2.6, height_in=4.4)
    axes = axes[0]
    v = ext["speeds_mps"]
    counts = {f"{c}@{s}": ext["rmse_n"][c][s].get("n", []) for c in ctrls for s in surfaces}
    n = n_phrase(counts)
    one = n.startswith("n = 1")
    means = {s: {c: [math.nan if x is None else x for x in ext["rmse_n"][c][s]["mean"]]
                 for c in ctrls} for s in surfaces}
    overlaps = {s: curve_overlaps([(c, means[s][c]) for c in ctrls]) for s in surfaces}
    common = common_overlaps(overlaps)
    for ax, s in zip(axes, surfaces, strict=True):
        if ax is not axes[0]:
            ax.sharey(axes[0])
        depth = halo_depths(overlaps[s])
        for c in ctrls:
            std = None if one else [math.nan if x is None else x
                                    for x in ext["rmse_n"][c][s]["std"]]
            # one legend for the panels: a note where the overlap holds on every panel
            _plot_band(ax, v, means[s][c], std, lab[c] + _curve_note(common.get(c), lab),
                       style[c], log=False, halo=depth.get(c, 0))
        ax.set_title(f"{s}\n{ext['surface_notes'].get(s, '')}", fontsize=9)
        ax.set_xlabel("tangential speed [m/s]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("force RMSE [N]")
    axes[0].set_ylim(bottom=0.0)
    fig.suptitle(f"Experiment III: force-tracking RMSE ({n}; "
                 f"{_variant_phrase(ext.get('data_variant'))})", fontsize=10)
    legend_below(fig, [axes[-1]])
    fig.vaicam_overlaps = overlaps
    return fig


def common_overlaps(overlaps: dict[str, list]) -> dict[str, dict[str, Any]]:
    """``{hidden: overlap}`` of the curves hidden under the same curve on every surface
    (the first surface's entry)."""
    if not overlaps:
        return {}
    first, *rest = overlaps.values()
    return {o["hidden"]: o for o in first
            if all(any(p["hidden"] == o["hidden"] and p["by"] == o["by"] for p in ov)
                   for ov in rest)}


def overlap_lines(ext: dict[str, Any]) -> list[str]:
    """The sentences under the table: which curve of ``fig_extensions_rmse.png`` (per
    surface) and which trace of ``fig_extensions_trace.png`` is hidden under another."""
    from vaicam.experiments.report import curve_overlap_sentence, overlap_sentence

    lab = _labels(ext)
    out = []
    for s, ov in (ext.get("rmse_overlaps") or {}).items():
        if ov:
            out.append(f"In `fig_extensions_rmse.png`, surface `{s}`: "
                       + curve_overlap_sentence(ov, lab) + ".")
    if ext.get("trace_overlaps"):
        out.append("In `fig_extensions_trace.png`: "
                   + "; ".join(overlap_sentence(o, lab) for o in ext["trace_overlaps"]) + ".")
    return out


def plot_extensions(ext: dict[str, Any], path: Path) -> dict[str, list]:
    """Write :func:`extensions_figure`; returns its overlaps per surface."""
    from vaicam.experiments.report import _save_figure

    fig = extensions_figure(ext)
    _save_figure(fig, path)
    return fig.vaicam_overlaps


def plot_trace(trace: dict[str, Any], path: Path, labels: dict[str, str] | None = None,
               speed_mps: float | None = None, surface: str = TRACE_SURFACE) -> list:
    """The traced line of every controller (force and error, :func:`plot_force_trace`);
    ``trace``: ``{controller: {t_s, f_ref_n, f_z_n, residual_m}}``. Returns the overlaps."""
    from vaicam.experiments.report import plot_force_trace

    first = next(iter(trace.values()))
    data: dict[str, Any] = {"t_s": first["t_s"], "f_ref_n": first["f_ref_n"]}
    for c, tr in trace.items():
        data[c] = {k: tr[k] for k in ("t_s", "f_z_n", "residual_m") if k in tr}
    speed = f" at {speed_mps:g} m/s" if speed_mps is not None else ""
    return plot_force_trace(path, data, labels=labels,
                            title=f"One test line on surface {surface}{speed} (n = 1)")
