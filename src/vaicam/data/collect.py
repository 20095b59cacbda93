"""Execute protocol plans and store them as a dataset (``vaicam collect``).

Each episode is written atomically as ``<name>.parquet`` together with a
``<name>.sha256`` sidecar; a rerun reuses every episode whose file matches its
sidecar and recomputes nothing else. ``manifest.json`` is written last.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vaicam import __version__
from vaicam.config import VaicamConfig, default_config, from_dict, to_dict
from vaicam.data.episodes import episode_is_complete, load_dataset, write_episode, write_manifest
from vaicam.data.protocols import EpisodePlan, plan_protocol
from vaicam.experiments.episode import EpisodeResult, build_position_reference, run_episode
from vaicam.io import atomic_write_text, ensure_writable_dir, sha256_file


def episode_config(base: VaicamConfig, plan: EpisodePlan, controller: str = "dfc") -> VaicamConfig:
    """The resolved config of one planned episode."""
    p = plan.params
    ep: dict[str, Any] = {"controller": controller, "seed": plan.seed}
    for key in ("force_mean_n", "force_amp_n", "force_freq_hz", "force_phase_rad",
                "exploration_m"):
        if key in p:
            ep[key] = p[key]
    if controller != "dfc":
        ep["exploration_m"] = 0.0
    if plan.motion == "line":
        ep.update(speed_mps=p["speed_mps"], length_m=p["length_m"])
    elif plan.motion == "static":
        ep.update(speed_mps=0.0, line_x_m=p["x_m"], line_y_center_m=p["y_m"],
                  static_duration_s=p["duration_s"])
    if "surface" in p:  # protocols on varied surfaces (dma_surf)
        return from_dict({"episode": ep, "plant": {"surface": p["surface"]}}, base)
    return from_dict({"episode": ep}, base)


def run_plan(plan: EpisodePlan, base: VaicamConfig, controller: str = "dfc", optimizer=None,
             layout=None) -> EpisodeResult:
    """Run one planned episode with the given controller."""
    cfg = episode_config(base, plan, controller)
    p = plan.params
    if plan.motion == "sine":
        pos_ref = build_position_reference(cfg, "sine", amplitude_m=p["amplitude_m"],
                                           freq_hz=p["freq_hz"], duration_s=p["duration_s"])
    else:
        pos_ref = build_position_reference(cfg)
    return run_episode(cfg, position_ref=pos_ref, optimizer=optimizer, layout=layout)


#: Metrics that depend on the machine, not on the episode: kept out of the files so
#: that the same seed gives byte-identical datasets (whatever the worker count).
TIMING_KEYS = ("wall_time_s", "realtime_factor")


def deterministic_metrics(metrics: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in metrics.items() if k not in TIMING_KEYS}


def _sidecar(path: Path) -> Path:
    return path.with_suffix(".sha256")


def reusable(path: Path) -> bool:
    """True when ``path`` exists and matches the checksum recorded when it was written."""
    side = _sidecar(path)
    if not (path.is_file() and side.is_file()):
        return False
    expected = side.read_text().strip()
    return episode_is_complete(path, expected) and sha256_file(path) == expected


def _collect_task(task: tuple[dict, dict, str]) -> dict[str, Any]:
    """Worker: run (or reuse) one episode; returns its manifest entry."""
    plan_d, cfg_d, out_dir = task
    plan = EpisodePlan.from_dict(plan_d)
    path = Path(out_dir) / f"{plan.name}.parquet"
    metrics: dict[str, Any] | None = None
    if not reusable(path):
        res = run_plan(plan, from_dict(cfg_d))
        metrics = deterministic_metrics(res.metrics)
        sha = write_episode(path, res.columns, metadata={"plan": plan.to_dict(),
                                                          "metrics": metrics,
                                                          "version": __version__})
        atomic_write_text(_sidecar(path), sha + "\n")
    return {"file": path.name, "split": plan.split, "params": plan.to_dict(), "metrics": metrics}


def collect(protocol: str, profile: str, out: str | Path, seed: int = 0, workers: int | None = None,
            cfg: VaicamConfig | None = None, progress: bool = True, executor=None) -> dict:
    """Run a protocol with the DFC and write the dataset; returns the manifest."""
    from vaicam.experiments.runner import run_tasks

    cfg = cfg or default_config()
    out = ensure_writable_dir(out)
    plans = plan_protocol(protocol, profile, seed)
    cfg_d = to_dict(cfg)
    tasks = [(p.to_dict(), cfg_d, str(out)) for p in plans]
    entries = run_tasks(_collect_task, tasks, workers=workers, desc=f"collect {protocol}",
                        progress=progress, executor=executor)
    for e in entries:
        if e["metrics"] is None:  # reused: keep the metrics stored in the file
            from vaicam.data.episodes import read_episode_metadata

            e["metrics"] = read_episode_metadata(out / e["file"]).get("metrics")
    explore = max(p.params.get("exploration_m", 0.0) for p in plans)
    return write_manifest(out, protocol, profile, seed, entries, cfg_d,
                          extra={"exploration_m": explore})


def dataset_is_complete(out: str | Path, protocol: str, profile: str, seed: int) -> bool:
    """True when ``out`` holds a verified dataset for exactly this protocol/profile/seed."""
    try:
        ds = load_dataset(out, verify=True)
    except Exception:
        return False
    m = ds.manifest
    return (m.get("protocol"), m.get("profile"), m.get("seed")) == (protocol, profile, seed)
