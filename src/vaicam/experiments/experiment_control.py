"""Experiment II: the paper's DFC, the tuned DFC, ORACLE and VAICAM on the test set.

Each controller re-executes every test trajectory planned in the test dataset's
manifest (same references and seeds). Per-episode metrics are cached as JSON under
``OUT/episodes/`` (keyed by the plan, the config and the model fingerprint), so an
interrupted run resumes where it stopped. The RMSE window is the line segment
(phase 2), identical for all controllers; the cells follow the one rule of
:mod:`vaicam.experiments.cells` for episodes that ended early.

``dfc`` is the paper's DFC (its runs are the test set itself); ``dfc_tuned`` is the
same PI law with the gains of ``vaicam tune-dfc`` (training plans only), the
strongest baseline of its kind; ``eta`` is given against both. ``oracle`` and
``vaicam`` are the paper's controllers, without a supervisor (the paper's form);
``oracle_safe`` and ``vaicam_safe`` are the same with the safety supervisor, reported
beside them with the supervisor's per-check counts per cell (``faults_detected``) and
the acceptance ratio against their fallback DFC (:mod:`vaicam.experiments.supervision`).

A plug-in controller (``package.module:Class``, ``file.py:Class`` or an entry
point; :mod:`vaicam.control.plugin`, docs/own_controller.md) runs beside them on
the same test lines: its name travels to the workers as a string, its cache key
holds the sha256 of its source file, and its episodes live under
``OUT/episodes/<name with ':' '/' as '_'>/``.
"""

from __future__ import annotations

import hashlib
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from vaicam.config import default_config, from_dict, to_dict
from vaicam.control.phases import LINE
from vaicam.data.episodes import load_dataset
from vaicam.data.protocols import EpisodePlan
from vaicam.errors import ConfigError
from vaicam.io import atomic_write_json, atomic_write_text, sha256_file
from vaicam.registry import (
    NAMES,
    controller_info,
    file_stem,
    is_plugin_name,
    layout_of,
    unknown_controller,
)

CONTROLLERS = ("dfc", "dfc_tuned", "oracle", "vaicam", "oracle_safe", "vaicam_safe")
TRACE_SPEED_MPS = 0.20
TRACE_DECIMATE = 10  # keep every 10th sample (100 Hz) of the traced episode

_MODELS: dict[str, Any] = {}  # per-process cache: model dir -> loaded checkpoint
#: Test lines per lock-step group. 1 (off): measured on the 2-core machine (0.3 m/s
#: VAICAM lines, CPU us per episode step, docs/performance.md), batching E episodes
#: saves ~2-12 us of the ~62 us model evaluation per step, but E interleaved plants,
#: loggers and optimizers no longer fit the 2 MB L2 next to the 1 MB of weights:
#: E = 2: 155 vs 152 alone, E = 3: 164 vs 165, E = 5: 236 vs 148.
LOCKSTEP_GROUP = 1


def run_groups_longest_first(tasks: list[tuple], cost, desc: str, workers, progress,
                             executor) -> list[dict[str, Any]]:
    """Run :func:`_control_group_task` over ``tasks``, the costliest first (``cost(task)``);
    returns the per-episode results flattened in task order."""
    from vaicam.rollout.episode import warm_up
    from vaicam.runner import run_tasks

    warm_up()       # the compiled laws: compiled once here, loaded by the workers
    order = sorted(range(len(tasks)), key=lambda i: -cost(tasks[i]))
    done = run_tasks(_control_group_task, [tasks[i] for i in order], workers=workers,
                     desc=desc, progress=progress, executor=executor)
    grouped: list[Any] = [None] * len(tasks)
    for i, r in zip(order, done, strict=True):
        grouped[i] = r
    return [r for g in grouped for r in g]


def sim_seconds(plan_ds: list[dict[str, Any]]) -> float:
    """Simulated line time of a group of test plans [s] (what its task costs)."""
    return sum(p["params"].get("length_m", 0.0) / max(p["params"].get("speed_mps", 1.0), 1e-6)
               for p in plan_ds)


def lockstep_groups(plans: list[EpisodePlan], size: int) -> list[list[EpisodePlan]]:
    """Consecutive plans of the same speed, ``size`` at most per group (plan order kept)."""
    if size < 1:
        raise ValueError(f"group size must be >= 1, got {size}")
    groups: list[list[EpisodePlan]] = []
    for p in plans:
        v = p.params.get("speed_mps")
        if groups and len(groups[-1]) < size and groups[-1][0].params.get("speed_mps") == v:
            groups[-1].append(p)
        else:
            groups.append([p])
    return groups


def check_controllers(names, builtins) -> tuple[str, ...]:
    """``names`` if each is one of ``builtins`` or a plug-in that resolves
    (:func:`vaicam.registry.controller_info`); a one-line ConfigError otherwise."""
    names = tuple(names)
    if not names:
        raise ConfigError("no controllers given")
    for name in names:
        if name in builtins:
            continue
        if is_plugin_name(name) and name in NAMES:   # looks like a plug-in (NAMES: registry)
            controller_info(name)        # imports it; ConfigError says what failed
            continue
        raise ConfigError(unknown_controller(name, builtins, "valid here"))
    return names


def check_eta_reference(reference: str | None, controllers) -> None:
    """A one-line ConfigError unless ``reference`` (None: the default) is one of
    ``controllers``."""
    if reference is not None and reference not in controllers:
        raise ConfigError(f"--eta-reference {reference!r} is not one of the controllers run "
                          f"({', '.join(controllers)}); η is RMSE / RMSE of that controller")


def plugin_key(controller: str) -> dict[str, str]:
    """The cache-key entry of a plug-in (the sha256 of its source file; {} for built-ins)."""
    if not is_plugin_name(controller):
        return {}
    return {"plugin_sha256": controller_info(controller).fingerprint}


def _model(model_dir: str, layout: str):
    from vaicam.ma.checkpoint import load_checkpoint

    if model_dir not in _MODELS:
        _MODELS[model_dir] = load_checkpoint(model_dir, expected_layout=layout)
    return _MODELS[model_dir]


def _episode_result(res, key: dict[str, Any]) -> dict[str, Any]:
    from vaicam.rollout.collect import deterministic_metrics

    c = res.columns
    seg = c["phase"] == LINE
    return {"key": key, "metrics": deterministic_metrics(res.metrics),
            "fallback_fraction": float(c["fallback"][seg].mean()) if seg.any() else 0.0}


class _ProxyModel:
    """A loaded checkpoint stand-in whose ``predictor()`` is a lock-step proxy."""

    def __init__(self, proxy):
        self._proxy = proxy

    def predictor(self):
        return self._proxy


def run_group(plans: list[EpisodePlan], cfg, controller: str, model_dir: str | None) -> list:
    """Run ``controller`` on every plan; with a model, in lock-step (batched model calls).

    Model-free controllers (``dfc``, ``dfc_tuned``, ``hybrid``, ``perfect``) run one after the other.
    Returns the :class:`~vaicam.rollout.episode.EpisodeResult` list in plan order.
    """
    from vaicam.control.builders import make_residual_controller
    from vaicam.rollout.collect import run_plan
    from vaicam.rollout.lockstep import LockstepHub

    if model_dir is None:
        return [run_plan(p, cfg, controller, *make_residual_controller(
            from_dict({"episode": {"controller": controller}}, cfg), None)) for p in plans]
    model = _model(model_dir, layout_of(controller))
    if len(plans) == 1:
        return [run_plan(plans[0], cfg, controller,
                         *make_residual_controller(cfg, None, model=model))]
    hub = LockstepHub(model.predictor(), max_group=len(plans))

    def episode(plan):
        def fn(proxy):
            opt, layout = make_residual_controller(cfg, None, model=_ProxyModel(proxy))
            return run_plan(plan, cfg, controller, opt, layout)
        return fn

    return hub.run([episode(p) for p in plans])


def _control_group_task(task: tuple) -> list[dict[str, Any]]:
    """Worker: one controller on a group of planned test episodes (or their cached results).

    A group with a model runs in lock-step (:mod:`vaicam.rollout.lockstep`):
    the episodes' model calls are answered together. The group is the unit of
    work and of caching, since an answer depends at float32 rounding on what it
    was batched with; the grouping is fixed by the plan list (never by the worker
    count), so results are reproducible.
    """
    plan_ds, cfg_d, controller, model_dir, model_sha, cache_paths, want_traces = task
    group = [p["name"] for p in plan_ds]
    cfg_sha = hashlib.sha256(json.dumps(cfg_d, sort_keys=True).encode()).hexdigest()
    keys = [{"plan": p, "controller": controller, "model_sha256": model_sha,
             "config_sha256": cfg_sha, "lockstep_group": group, **plugin_key(controller)}
            for p in plan_ds]
    cached = []
    for cache, key, want in zip(cache_paths, keys, want_traces, strict=True):
        path = Path(cache)
        if not path.is_file():
            break
        r = json.loads(path.read_text())
        if r.get("key") != key or (want and "trace" not in r):
            break
        cached.append(r)
    else:
        return cached
    plans = [EpisodePlan.from_dict(p) for p in plan_ds]
    cfg = from_dict({"episode": {"controller": controller}}, from_dict(cfg_d))
    results = run_group(plans, cfg, controller, model_dir or None)
    out = []
    for res, key, cache, want in zip(results, keys, cache_paths, want_traces, strict=True):
        r = _episode_result(res, key)
        if want:
            r["trace"] = _trace_of(res.columns)
        atomic_write_json(Path(cache), r)
        out.append(r)
    return out


def _trace_of(c: dict[str, np.ndarray]) -> dict[str, list[float]]:
    seg = c["phase"] == LINE
    t = c["t_s"][seg]
    idx = slice(None, None, TRACE_DECIMATE)
    return {"t_s": (t - t[0])[idx].tolist(), "f_ref_n": c["f_ref_n"][seg][idx].tolist(),
            "f_z_n": c["f_z_n"][seg][idx].tolist(),
            "residual_m": c["residual_m"][seg][idx].tolist()}


#: The safety nets beyond the paper (docs/design.md section 13) and how they are counted.
SAFETY_NET_COUNTS = ("governor_steps", "speed_beyond_steps", "chatter_steps",
                     "chatter_fallback_steps")
SAFETY_NET_EVENTS = ("lift_off", "force_bias", "tare_applied", "model_speed", "chatter")


def _count_safety_nets(acc: dict[str, int], m: dict[str, Any]) -> None:
    """Add one episode's safety-net activity to ``acc``: periods per net, and episodes
    with each detection (absent in metrics of older runs: counted as 0)."""
    acc["episodes"] += 1
    for k in SAFETY_NET_COUNTS:
        acc[k] += int(m.get(k) or 0)
    det = m.get("faults_detected") or {}
    for k in SAFETY_NET_EVENTS:
        acc[f"episodes_{k}"] += int(bool(det.get(k)))


def _dfc_from_dataset(ds, trace_plan: str | None) -> list[dict[str, Any]]:
    """DFC results of Experiment II read from the (checksum-verified) test dataset."""
    out = []
    for entry in ds.episodes("test"):
        r = {"metrics": entry["metrics"], "fallback_fraction": 0.0}
        if entry["params"]["name"] == trace_plan:
            r["trace"] = _trace_of(ds.read(entry))
        out.append(r)
    return out


def _tasks(plans, controllers, models, cfg_d, out: Path, trace_plan, group_size, reuse_dfc,
           reuse_from: Path | None):
    """The work of Experiment II: one task per controller and lock-step group; the cache
    of a model-free controller may live in ``reuse_from`` (another variant's run)."""
    tasks, index = [], []
    for ctrl in controllers:
        if ctrl == "dfc" and reuse_dfc:
            continue
        mdir, msha = models.get(ctrl, (None, ""))
        root = reuse_from if (reuse_from is not None and mdir is None) else out
        for grp in lockstep_groups(plans, group_size):
            caches = [str(root / "episodes" / file_stem(ctrl) / f"{p.name}.json") for p in grp]
            tasks.append(([p.to_dict() for p in grp], cfg_d, ctrl, mdir, msha, caches,
                          [p.name == trace_plan for p in grp]))
            index.extend((ctrl, p) for p in grp)
    return tasks, index


def _summarize(index, results, controllers):
    """Cells per controller and speed (:func:`~vaicam.experiments.cells.cell_stats`), the
    fallback fraction, non-finite commands, and the traced episode."""
    from vaicam.experiments.cells import cell_stats

    per: dict[str, dict[float, list[dict]]] = {c: defaultdict(list) for c in controllers}
    fallback: dict[str, list[float]] = {c: [] for c in controllers}
    nonfinite: dict[str, int] = {c: 0 for c in controllers}
    trace: dict[str, Any] = {}
    for (ctrl, p), r in zip(index, results, strict=True):
        per[ctrl][round(p.params["speed_mps"], 4)].append(r["metrics"])
        fallback[ctrl].append(r["fallback_fraction"])
        nonfinite[ctrl] += int(r["metrics"]["nonfinite_commands"])
        if "trace" in r:
            trace.setdefault("t_s", r["trace"]["t_s"])
            trace.setdefault("f_ref_n", r["trace"]["f_ref_n"])
            trace[ctrl] = {k: r["trace"][k] for k in ("t_s", "f_z_n", "residual_m")
                           if k in r["trace"]}
    speeds = sorted(per[controllers[0]])
    cells = {c: [cell_stats(per[c][v]) for v in speeds] for c in controllers}
    return speeds, cells, fallback, nonfinite, trace


def _safety_summary(index, results, controllers, speeds) -> dict[str, Any]:
    """What the safety nets did per controller: the true-force RMSE per speed (the
    robot's force, where ``rmse_n`` scores a held reading), sensor-hold steps, the
    periods and episodes of each net, and episodes not completed or with a
    non-finite command."""
    from vaicam.experiments.cells import has_window

    per_true: dict[str, dict[float, list[float]]] = {c: defaultdict(list) for c in controllers}
    holds: dict[str, int] = {c: 0 for c in controllers}
    nets: dict[str, dict[str, int]] = {c: defaultdict(int) for c in controllers}
    violations: dict[str, int] = {c: 0 for c in controllers}
    for (ctrl, p), r in zip(index, results, strict=True):
        m = r["metrics"]
        if has_window(m.get("rmse_true_n")):
            per_true[ctrl][round(p.params["speed_mps"], 4)].append(float(m["rmse_true_n"]))
        holds[ctrl] += int(m.get("sensor_hold_steps", 0) or 0)
        _count_safety_nets(nets[ctrl], m)
        violations[ctrl] += int(m["nonfinite_commands"]) + int(m["status"] != "completed")
    rmse_true = {c: [float(np.mean(per_true[c][v])) if per_true[c][v] else None for v in speeds]
                 for c in controllers}
    return {"rmse_true_n": rmse_true, "sensor_hold_steps": holds,
            "safety_nets": {c: dict(nets[c]) for c in controllers}, "violations": violations}


def _supervision_summary(index, results, controllers, speeds) -> dict[str, Any]:
    """Per controller and speed: the supervisor's detections by kind (summed over the
    cell's episodes) and the share of line periods at the fallback."""
    from vaicam.experiments.supervision import count_checks

    per: dict[tuple, list[dict]] = defaultdict(list)
    fb: dict[tuple, list[float]] = defaultdict(list)
    for (ctrl, p), r in zip(index, results, strict=True):
        v = round(p.params["speed_mps"], 4)
        per[ctrl, v].append(r["metrics"])
        fb[ctrl, v].append(float(r.get("fallback_fraction", 0.0)))
    return {"faults_detected": {c: [count_checks(per[c, v]) for v in speeds]
                                for c in controllers},
            "fallback_fraction_per_speed": {c: [float(np.mean(fb[c, v])) if fb[c, v] else None
                                                for v in speeds] for c in controllers}}


def _models_of(controllers, sma_dir, dma_dir) -> dict[str, tuple[str, str]]:
    """``{controller: (model folder, its sha256)}`` of the controllers that need a model."""
    given = {"sma": sma_dir, "dma": dma_dir}
    out = {}
    for c in controllers:
        layout = layout_of(c)
        if layout is None:
            continue
        if given.get(layout) is None:
            flag = f"--{layout}" if layout in given else f"a '{layout}' model"
            raise ConfigError(f"Experiment II: controller {c!r} needs {flag}"
                              + ("" if layout in given else " (Experiment II takes only "
                                 "--sma and --dma)"))
        d = given[layout]
        out[c] = (str(d), sha256_file(Path(d) / "model.safetensors"))
    return out


def run_experiment_control(sma_dir: str | Path | None, dma_dir: str | Path | None,
                           test_dir: str | Path,
                           out_dir: str | Path, cfg=None, workers: int | None = None,
                           progress: bool = True, controllers=CONTROLLERS,
                           executor=None, group_size: int = LOCKSTEP_GROUP,
                           reuse_from: str | Path | None = None,
                           eta_reference: str | None = None,
                           force_freq_hz: float | None = None) -> dict[str, Any]:
    """Run every controller on every test trajectory and write the Experiment II outputs.

    ``group_size``: test lines of one speed simulated in lock-step per task (their
    model calls batched; 1 = every episode on its own). ``reuse_from``: another
    Experiment II folder on the same test set and config whose model-free
    controllers' episode caches to share (the ``explore`` variant's run reuses the
    paper variant's ``dfc_tuned`` episodes; they do not depend on a model).
    ``controllers``: built-ins of :data:`CONTROLLERS` and plug-ins; ``sma_dir`` /
    ``dma_dir`` may be None when no controller needs that model. ``eta_reference``: the
    controller η is taken against (default VAICAM when it runs; a ConfigError before any
    episode runs if it is not one of ``controllers``). ``force_freq_hz``: every test line
    with its force sine at this frequency instead of its own (mean, amplitude and phase
    kept; the ``--force-freqs`` variant, :func:`run_force_freqs`).
    """
    from vaicam.provenance import Stopwatch

    watch = Stopwatch()
    out = Path(out_dir)
    controllers = check_controllers(controllers, CONTROLLERS)
    check_eta_reference(eta_reference, controllers)
    models = _models_of(controllers, sma_dir, dma_dir)
    ds = load_dataset(test_dir, verify=True)
    base = cfg or from_dict(ds.manifest["config"], default_config())
    cfg_d = to_dict(base)
    plans, trace_plan = _test_plans(ds, force_freq_hz)
    # The test set *is* the DFC executing every test trajectory: when the config
    # is the one the dataset was collected with, reuse those runs instead of
    # simulating them again (same references, seeds and code path).
    reuse_dfc = ("dfc" in controllers and ds.manifest["config"] == cfg_d
                 and force_freq_hz is None)
    tasks, index = _tasks(plans, controllers, models, cfg_d, out, trace_plan, group_size,
                          reuse_dfc, Path(reuse_from) if reuse_from is not None else None)
    # Longest groups first (the 0.01 m/s lines take 120 s each): balances the workers.
    results = run_groups_longest_first(tasks, lambda t: sim_seconds(t[0]), "experiment II",
                                       workers, progress, executor)
    if reuse_dfc:
        index = [("dfc", p) for p in plans] + index
        results = _dfc_from_dataset(ds, trace_plan) + results
    control = _control_outputs(out, index, results, controllers, models, ds, base,
                               eta_reference, force_freq_hz)
    atomic_write_json(out / "control.json", control)
    watch.write(out)               # out/provenance.json: code, libraries, machine, time
    return control


def _test_plans(ds, force_freq_hz: float | None) -> tuple[list[EpisodePlan], str | None]:
    """The test set's plans (with their force sine at ``force_freq_hz`` if given) and the
    name of the one whose trace is drawn (the first at :data:`TRACE_SPEED_MPS`)."""
    plans = [EpisodePlan.from_dict(e["params"]) for e in ds.episodes("test")]
    if force_freq_hz is not None:
        plans = [EpisodePlan(p.name, p.split, p.motion, p.seed,
                             {**p.params, "force_freq_hz": float(force_freq_hz)})
                 for p in plans]
    trace_plan = next((p.name for p in plans
                       if abs(p.params["speed_mps"] - TRACE_SPEED_MPS) < 1e-9), None)
    return plans, trace_plan


def _control_outputs(out: Path, index, results, controllers, models, ds, base,
                     eta_reference: str | None, force_freq_hz: float | None) -> dict[str, Any]:
    """The cells, the tables and figures of Experiment II and the ``control.json`` dict
    (without writing it): RMSE, counts, safety nets, the supervision and its acceptance."""
    from vaicam.experiments.models import variant_label
    from vaicam.experiments.report import NO_MODEL, supervision_part, write_control_outputs
    from vaicam.experiments.supervision import acceptance

    speeds, cells, fallback, nonfinite, trace = _summarize(index, results, controllers)
    nets_extra = _safety_summary(index, results, controllers, speeds)
    counts = {c: {k: [cell[k] for cell in cells[c]]
                  for k in ("n", "ended_early", "lost_contact", "no_window")}
              for c in controllers}
    # the variant of the models the controllers used (none: no training data involved)
    label = (variant_label({layout_of(c): Path(d) for c, (d, _) in models.items()})
             if models else NO_MODEL)
    control = write_control_outputs(out, speeds, {c: [cell["rmse_n"] for cell in cells[c]]
                                                  for c in controllers},
                                    trace if len(trace) > 2 else None, counts=counts,
                                    data_variant=label, eta_reference=eta_reference,
                                    profile=ds.manifest.get("profile"),
                                    plant_hardware=base.plant.hardware,
                                    rmse_true_n=nets_extra["rmse_true_n"])
    control["fallback_fraction"] = {c: float(np.mean(fallback[c])) for c in controllers}
    control["nonfinite_commands"] = nonfinite
    control["episodes_ended_early"] = {c: sum(counts[c]["ended_early"]) for c in controllers}
    control["episodes_not_completed_or_nonfinite"] = nets_extra["violations"]
    # What the robot felt (rmse_n scores the held reading during a supervisor hold).
    control["rmse_true_n"] = nets_extra["rmse_true_n"]
    control["sensor_hold_steps"] = nets_extra["sensor_hold_steps"]
    control["safety_nets"] = nets_extra["safety_nets"]
    control.update(_supervision_summary(index, results, controllers, speeds))
    control["acceptance"] = acceptance(control["rmse_n"], controllers,
                                       base.safety.supervisor.enabled)
    atomic_write_text(out / "table_supervision.md", supervision_part(control))
    if force_freq_hz is not None:
        control["force_freq_hz"] = float(force_freq_hz)
    return control


#: The faster force references of the ``--force-freqs`` variant [Hz] (ORACLE's public
#: code trains on force sines up to 5 Hz; the test set's own are 0.1-0.5 Hz).
FORCE_FREQS_HZ = (1.0, 2.0, 5.0)


def freq_folder(f_hz: float) -> str:
    """The subfolder of one frequency of the ``--force-freqs`` variant."""
    return f"f{f_hz:g}hz"


def run_force_freqs(sma_dir, dma_dir, test_dir, out_dir, freqs=FORCE_FREQS_HZ, cfg=None,
                    **kw) -> dict[str, Any]:
    """Experiment II's ``--force-freqs`` variant: the test lines once per frequency of
    ``freqs`` (``OUT/f<f>hz/``, each a full Experiment II), and a summary
    (``force_freqs.json``, ``table_force_freqs.md``): per frequency and controller the
    mean over the speeds of the RMSE against the true and the measured force, and at how
    many speeds VAICAM beats each DFC (true force)."""
    from vaicam.experiments.report import plant_line

    out = Path(out_dir)
    freqs = tuple(float(f) for f in freqs)
    if not freqs or not all(np.isfinite(f) and 0.0 < f <= 50.0 for f in freqs):
        raise ConfigError(f"--force-freqs must be frequencies in (0, 50] Hz, got {freqs}")
    per = {f: run_experiment_control(sma_dir, dma_dir, test_dir, out / freq_folder(f),
                                     cfg=cfg, force_freq_hz=f, **kw) for f in freqs}
    first = next(iter(per.values()))
    ctrls = list(first["rmse_n"])

    def mean(xs):
        vals = [x for x in xs if x is not None]
        return float(np.mean(vals)) if vals else None

    def wins(base, learned):
        pairs = [(b, v) for b, v in zip(base, learned, strict=True)
                 if b is not None and v is not None]
        return [sum(v < b for b, v in pairs), len(pairs)]

    summary = {"freqs_hz": list(freqs), "controllers": ctrls,
               "plant_hardware": first.get("plant_hardware", "ideal"),
               "data_variant": first.get("data_variant"),
               "speeds_mps": first["speeds_mps"],
               "rmse_true_mean_n": {c: [mean(per[f]["rmse_true_n"][c]) for f in freqs]
                                    for c in ctrls},
               "rmse_mean_n": {c: [mean(per[f]["rmse_n"][c]) for f in freqs] for c in ctrls},
               "vaicam_wins_true": {c: [wins(per[f]["rmse_true_n"][c],
                                             per[f]["rmse_true_n"]["vaicam"]) for f in freqs]
                                    for c in ctrls if c != "vaicam" and "vaicam" in ctrls}}
    atomic_write_json(out / "force_freqs.json", summary)
    from vaicam.experiments.palette import labels_of

    lab = labels_of(ctrls, first.get("labels"))
    head = ["force sine [Hz]", *(f"{lab[c]} true / measured [N]" for c in ctrls),
            *(f"VAICAM < {lab[c]} (true), speeds" for c in summary["vaicam_wins_true"])]
    rows = []
    for i, f in enumerate(freqs):
        cells = [f"{f:g}"] + [f"{_f3(summary['rmse_true_mean_n'][c][i])} / "
                              f"{_f3(summary['rmse_mean_n'][c][i])}" for c in ctrls]
        cells += [f"{w[i][0]}/{w[i][1]}" for w in summary["vaicam_wins_true"].values()]
        rows.append("| " + " | ".join(cells) + " |")
    text = ("Experiment II on faster force references: every test line with its force sine "
            "at the frequency of the row (its mean, amplitude and phase kept); RMSE mean "
            "over the speeds (per speed: `" + "`, `".join(freq_folder(f) for f in freqs)
            + "/table_control.md`). " + plant_line(summary["plant_hardware"])
            + f" Models: data variant {summary['data_variant']}.\n\n"
            + "| " + " | ".join(head) + " |\n|" + "---|" * len(head) + "\n"
            + "\n".join(rows) + "\n")
    atomic_write_text(out / "table_force_freqs.md", text)
    summary["markdown"] = text
    return summary


def _f3(x) -> str:
    return "–" if x is None else f"{x:.3g}"
