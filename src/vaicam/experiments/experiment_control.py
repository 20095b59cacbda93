"""Experiment II: DFC, ORACLE and VAICAM on the test set (same references and seeds).

Each controller re-executes every test trajectory planned in the test dataset's
manifest. Per-episode metrics are cached as JSON under ``OUT/episodes/`` (keyed
by the plan and the model fingerprint), so an interrupted run resumes where it
stopped. The RMSE window is the line segment (phase 2), identical for all
controllers.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from vaicam.config import default_config, from_dict, to_dict
from vaicam.data.episodes import load_dataset
from vaicam.data.protocols import EpisodePlan
from vaicam.io import atomic_write_json, sha256_file

CONTROLLERS = ("dfc", "oracle", "vaicam")
TRACE_SPEED_MPS = 0.20
TRACE_DECIMATE = 10  # keep every 10th sample (100 Hz) of the traced episode

_MODELS: dict[str, Any] = {}  # per-process cache: model dir -> loaded checkpoint


def _model(model_dir: str, layout: str):
    from vaicam.ma.checkpoint import load_checkpoint

    if model_dir not in _MODELS:
        _MODELS[model_dir] = load_checkpoint(model_dir, expected_layout=layout)
    return _MODELS[model_dir]


def _control_task(task: tuple) -> dict[str, Any]:
    """Worker: one controller on one planned test episode (or its cached result)."""
    from vaicam.data.collect import deterministic_metrics, run_plan
    from vaicam.experiments.controllers import make_residual_controller

    plan_d, cfg_d, controller, model_dir, model_sha, cache_path, want_trace = task
    key = {"plan": plan_d, "controller": controller, "model_sha256": model_sha}
    cache = Path(cache_path)
    if cache.is_file() and not want_trace:
        cached = json.loads(cache.read_text())
        if cached.get("key") == key:
            return cached
    plan = EpisodePlan.from_dict(plan_d)
    cfg = from_dict({"episode": {"controller": controller}}, from_dict(cfg_d))
    model = None
    if controller != "dfc":
        model = _model(model_dir, {"oracle": "sma", "vaicam": "dma"}[controller])
    optimizer, layout = make_residual_controller(cfg, model_dir, model=model)
    res = run_plan(plan, cfg, controller, optimizer, layout)
    c = res.columns
    seg = c["phase"] == 2
    out = {"key": key, "metrics": deterministic_metrics(res.metrics),
           "fallback_fraction": float(c["fallback"][seg].mean()) if seg.any() else 0.0}
    atomic_write_json(cache, out)
    if want_trace:
        out["trace"] = _trace_of(c)
    return out


def _trace_of(c: dict[str, np.ndarray]) -> dict[str, list[float]]:
    seg = c["phase"] == 2
    t = c["t_s"][seg]
    idx = slice(None, None, TRACE_DECIMATE)
    return {"t_s": (t - t[0])[idx].tolist(), "f_ref_n": c["f_ref_n"][seg][idx].tolist(),
            "f_z_n": c["f_z_n"][seg][idx].tolist(),
            "residual_m": c["residual_m"][seg][idx].tolist()}


def _dfc_from_dataset(ds, trace_plan: str | None) -> list[dict[str, Any]]:
    """DFC results of Experiment II read from the (checksum-verified) test dataset."""
    out = []
    for entry in ds.episodes("test"):
        r = {"metrics": entry["metrics"], "fallback_fraction": 0.0}
        if entry["params"]["name"] == trace_plan:
            r["trace"] = _trace_of(ds.read(entry))
        out.append(r)
    return out


def run_experiment_control(sma_dir: str | Path, dma_dir: str | Path, test_dir: str | Path,
                           out_dir: str | Path, cfg=None, workers: int | None = None,
                           progress: bool = True, controllers=CONTROLLERS,
                           executor=None) -> dict[str, Any]:
    """Run every controller on every test trajectory and write the Experiment II outputs."""
    from vaicam.experiments.report import write_control_outputs
    from vaicam.experiments.runner import run_tasks

    out = Path(out_dir)
    ds = load_dataset(test_dir, verify=True)
    base = cfg or from_dict(ds.manifest["config"], default_config())
    cfg_d = to_dict(base)
    models = {"dfc": (None, ""), "oracle": (str(sma_dir), sha256_file(Path(sma_dir) /
                                                                      "model.safetensors")),
              "vaicam": (str(dma_dir), sha256_file(Path(dma_dir) / "model.safetensors"))}
    plans = [EpisodePlan.from_dict(e["params"]) for e in ds.episodes("test")]
    trace_plan = next((p.name for p in plans
                       if abs(p.params["speed_mps"] - TRACE_SPEED_MPS) < 1e-9), None)
    # The test set *is* the DFC executing every test trajectory: when the config
    # is the one the dataset was collected with, reuse those runs instead of
    # simulating them again (same references, seeds and code path).
    reuse_dfc = "dfc" in controllers and ds.manifest["config"] == cfg_d
    dfc_results = _dfc_from_dataset(ds, trace_plan) if reuse_dfc else None
    tasks, index = [], []
    for ctrl in controllers:
        if ctrl == "dfc" and reuse_dfc:
            continue
        mdir, msha = models[ctrl]
        for p in plans:
            cache = out / "episodes" / ctrl / f"{p.name}.json"
            tasks.append((p.to_dict(), cfg_d, ctrl, mdir, msha, str(cache), p.name == trace_plan))
            index.append((ctrl, p))
    results = run_tasks(_control_task, tasks, workers=workers, desc="experiment II",
                        progress=progress, executor=executor)
    if dfc_results is not None:
        index = [("dfc", p) for p in plans] + index
        results = dfc_results + results
    per: dict[str, dict[float, list[float]]] = {c: defaultdict(list) for c in controllers}
    fallback: dict[str, list[float]] = {c: [] for c in controllers}
    violations: dict[str, int] = {c: 0 for c in controllers}
    trace: dict[str, Any] = {}
    for (ctrl, p), r in zip(index, results, strict=True):
        per[ctrl][round(p.params["speed_mps"], 4)].append(r["metrics"]["rmse_n"])
        fallback[ctrl].append(r["fallback_fraction"])
        violations[ctrl] += int(r["metrics"]["nonfinite_commands"]) + int(
            r["metrics"]["status"] != "completed")
        if "trace" in r:
            trace.setdefault("t_s", r["trace"]["t_s"])
            trace.setdefault("f_ref_n", r["trace"]["f_ref_n"])
            trace[ctrl] = {"t_s": r["trace"]["t_s"], "f_z_n": r["trace"]["f_z_n"]}
    speeds = sorted(per[controllers[0]])
    control = write_control_outputs(out, speeds, {c: [per[c][v] for v in speeds]
                                                  for c in controllers},
                                    trace if len(trace) > 2 else None)
    control["fallback_fraction"] = {c: float(np.mean(fallback[c])) for c in controllers}
    control["episodes_not_completed_or_nonfinite"] = violations
    atomic_write_json(out / "control.json", control)
    return control
