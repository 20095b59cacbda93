"""Experiment I: one-step-ahead force prediction of the SMA and the DMA on the test set.

For every DFC-executed test trajectory and each model, the next measured force
``f_z(k+1)`` is predicted from ``(s_k, z_cmd_k)`` (eq. MA_transition_function)
over the force-controlled line segment; the RMSE is taken per trajectory and
averaged per speed; ``eta = RMSE_SMA / RMSE_DMA``. Beside the models, per speed:

* the trivial reference, persistence ``f_hat(k+1) = f_z(k)`` (same pairs);
* the one-step action slope ``d f_hat / d z_cmd`` [N/mm] of each model and the
  plant's own, at states probed along re-simulated DFC test lines
  (:mod:`vaicam.rollout.slope`): the quantity the residual optimizer relies on
  when it compares candidate setpoints, which the RMSE along DFC-executed lines
  (whose setpoint moves slowly) does not measure.

Cost: ~1.9 M segment rows x 2 models x 3 members x ~82 k MAC ~ 1.9 TFLOP on the
paper test set, so the evaluation is written to be compute-bound: the segment
rows of all trajectories are stacked into one float32 input per model and cut
into cache-sized chunks (:data:`CHUNK_ROWS`); the chunks of both models are
shared out over :func:`eval_threads` Python threads, each running torch on one
intra-op thread (torch releases the GIL inside its kernels; unlike torch's own
OpenMP threads on small GEMMs this does not collapse when other jobs load the
cores). The arithmetic per row is that of
:meth:`~vaicam.ma.ensemble.EnsembleModel.predict_next_state` (float32 network
including the de-normalisation, members' mean in float64, added to ``f_z(k)`` in
float64).
"""

from __future__ import annotations

import os
import threading
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from vaicam.control.phases import LINE
from vaicam.data.episodes import load_dataset
from vaicam.errors import DatasetError
from vaicam.ma.checkpoint import load_checkpoint
from vaicam.ma.ensemble import EnsembleModel
from vaicam.ma.layouts import StateLayout
from vaicam.ma.transitions import layout_inputs

#: Rows per forward pass: the [members, rows, 200] activations stay in L2 (measured
#: on this machine, 1 thread: ~93 GFLOP/s at 512-2048 rows vs ~64 at 65536).
CHUNK_ROWS = 2048


def segment_transitions(ep: dict[str, np.ndarray], layout: StateLayout):
    """Inputs ``(s_k, action_k)`` of ``layout`` and the next measured force on the line
    segment (derived inputs, such as the command increment, from this episode's rows)."""
    seg = (ep["phase"] == LINE) & ep["in_contact"]
    k = np.flatnonzero(seg[:-1] & seg[1:])
    return layout_inputs(ep, layout, k), ep["f_z_n"][k + 1]


def prediction_rmse(model, ep: dict[str, np.ndarray]) -> float:
    """Next-force RMSE of ``model`` along one episode (reference, one call per episode)."""
    x, f_next = segment_transitions(ep, model.layout)
    if x.shape[0] == 0:
        raise DatasetError("test episode has no force-controlled segment")
    s_next, _ = model.predict_next_state(x)
    f_hat = s_next[:, model.layout.force_index]
    return float(np.sqrt(np.mean((f_hat - f_next) ** 2)))


def eval_threads() -> int:
    """Worker threads for the evaluation: the usable cores, at most 2."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        n = os.cpu_count() or 1
    return max(1, min(2, n))


class _Stacked:
    """One model's segment rows of all trajectories, stacked (inputs float32)."""

    def __init__(self, model: EnsembleModel, n_rows: int):
        self.model = model
        self.fi = model.layout.force_index
        self.x32 = np.empty((n_rows, model.module.n_in), dtype=np.float32)
        self.f_k = np.empty(n_rows, dtype=np.float64)     # f_z(k), float64
        self.f_hat = np.empty(n_rows, dtype=np.float64)   # predicted f_z(k+1)

    @torch.inference_mode()
    def predict(self, start: int, stop: int) -> None:
        """``f_hat[start:stop] = f_z(k) + mean_m delta_f_hat[m]``."""
        y = self.model.module(torch.from_numpy(self.x32[start:stop]))   # [M, b, n_out] f32
        delta = y[:, :, self.fi].numpy().astype(np.float64)            # [M, b]
        np.add(self.f_k[start:stop], delta.mean(axis=0), out=self.f_hat[start:stop])


def _predict_all(stacks: list[_Stacked], chunk: int, threads: int) -> None:
    tasks = [(s, a, min(a + chunk, s.x32.shape[0]))
             for s in stacks for a in range(0, s.x32.shape[0], chunk)]
    # One intra-op thread per worker always: torch's own 2 OpenMP threads on these
    # small GEMMs run at a fraction of one thread's speed (measured 3-16 GFLOP/s vs
    # ~93 at 512-2048 rows), worst when other jobs share the cores.
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        if threads <= 1 or len(tasks) < 2:
            for s, a, b in tasks:
                s.predict(a, b)
        else:
            _run_threads(tasks, threads)
    finally:
        torch.set_num_threads(old)


def _run_threads(tasks: list, threads: int) -> None:
    lock = threading.Lock()
    it = iter(tasks)
    errors: list[BaseException] = []

    def work() -> None:
        try:
            torch.set_num_threads(1)  # OpenMP's thread count is per thread: set it here too
            while True:
                with lock:
                    task = next(it, None)
                    if task is None or errors:
                        return
                task[0].predict(task[1], task[2])
        except BaseException as exc:  # re-raised in the caller
            with lock:
                errors.append(exc)

    pool = [threading.Thread(target=work, daemon=True) for _ in range(threads)]
    for t in pool:
        t.start()
    for t in pool:
        t.join()
    if errors:
        raise errors[0]


def trajectory_rmses(models: list[EnsembleModel], episodes: list[dict[str, np.ndarray]],
                     chunk: int = CHUNK_ROWS, threads: int | None = None) -> list[list[float]]:
    """Next-force RMSE of every model along every episode: ``[model][episode]``.

    Equal (to float32 rounding of the network) to :func:`prediction_rmse` per pair.
    """
    index = []
    for i, ep in enumerate(episodes):
        seg = (ep["phase"] == LINE) & ep["in_contact"]
        k = np.flatnonzero(seg[:-1] & seg[1:])
        if k.size == 0:
            raise DatasetError(f"test episode {i} has no force-controlled segment")
        index.append(k)
    bounds = np.concatenate([[0], np.cumsum([k.size for k in index])])
    n_rows = int(bounds[-1])
    f_next = np.empty(n_rows, dtype=np.float64)
    for ep, k, a, b in zip(episodes, index, bounds[:-1], bounds[1:], strict=True):
        f_next[a:b] = ep["f_z_n"][k + 1]
    stacks = []
    for model in models:
        s = _Stacked(model, n_rows)
        for ep, k, a, b in zip(episodes, index, bounds[:-1], bounds[1:], strict=True):
            s.x32[a:b] = layout_inputs(ep, model.layout, k)
            s.f_k[a:b] = ep["f_z_n"][k]
        stacks.append(s)
    _predict_all(stacks, int(chunk), eval_threads() if threads is None else int(threads))
    out = []
    for s in stacks:
        err2 = (s.f_hat - f_next) ** 2
        out.append([float(np.sqrt(np.mean(err2[a:b])))
                    for a, b in zip(bounds[:-1], bounds[1:], strict=True)])
    return out


def speed_of(entry: dict) -> float:
    """The speed of a dataset entry's plan [m/s]: a line's speed, or a DMA sine's peak
    speed (so that validation sets of training-like plans group the same way)."""
    p = entry["params"]["params"]
    return round(float(p["speed_mps"] if "speed_mps" in p else p["peak_speed_mps"]), 4)


#: Test lines per speed re-simulated for the plant's slope (the first ones of each speed).
SLOPE_LINES_PER_SPEED = 2


def persistence_rmses(episodes: list[dict[str, np.ndarray]]) -> list[float]:
    """RMSE of the persistence reference ``f_hat(k+1) = f_z(k)`` along every episode, on the
    same pairs as the models (line segment, both rows in contact)."""
    out = []
    for i, ep in enumerate(episodes):
        seg = (ep["phase"] == LINE) & ep["in_contact"]
        k = np.flatnonzero(seg[:-1] & seg[1:])
        if k.size == 0:
            raise DatasetError(f"test episode {i} has no force-controlled segment")
        out.append(float(np.sqrt(np.mean((ep["f_z_n"][k + 1] - ep["f_z_n"][k]) ** 2))))
    return out


def model_slopes(model: EnsembleModel, ep: dict[str, np.ndarray], k: np.ndarray,
                 delta_m: float) -> np.ndarray:
    """``(f_hat(s_k, z_cmd + delta) - f_hat(s_k, z_cmd - delta)) / (2 delta)`` [N/mm] at rows k.

    For an increment layout the action column is ``z_cmd - z_cmd(k-1)``: moving the
    candidate setpoint by delta moves it by delta too."""
    x = layout_inputs(ep, model.layout, k)
    hi, lo = x.copy(), x.copy()
    hi[:, -1] += delta_m
    lo[:, -1] -= delta_m
    fi = model.layout.force_index
    f_hi = model.predict_next_state(hi)[0][:, fi]
    f_lo = model.predict_next_state(lo)[0][:, fi]
    return (f_hi - f_lo) / (2.0 * delta_m) / 1000.0


def _slope_plans(entries: list[dict], lines_per_speed: int) -> list[int]:
    """Indices of the first ``lines_per_speed`` test lines of every speed."""
    count: dict[float, int] = defaultdict(int)
    picked = []
    for i, e in enumerate(entries):
        v = speed_of(e)
        if count[v] < lines_per_speed:
            count[v] += 1
            picked.append(i)
    return picked


def _probed_rows(pr: dict[str, Any], ep: dict[str, np.ndarray], name: str):
    """The probed rows that are Experiment I pairs (line, both rows in contact), and the
    plant's slope there [N/mm]; raises if the re-simulation drifted from the dataset."""
    k = np.asarray(pr["k"], dtype=np.int64)
    f = {c: np.asarray(pr[c], dtype=np.float64) for c in ("f_minus_n", "f_cmd_n", "f_plus_n",
                                                          "noise_next_n")}
    seg = (ep["phase"] == LINE) & ep["in_contact"]
    inside = k + 1 < seg.size
    k, f = k[inside], {c: v[inside] for c, v in f.items()}
    keep = seg[k] & seg[k + 1]
    k, f = k[keep], {c: v[keep] for c, v in f.items()}
    drift = np.abs(f["f_cmd_n"] + f["noise_next_n"] - ep["f_z_n"][k + 1])
    if drift.size and float(drift.max()) > 1e-6:
        raise DatasetError(f"test line {name}: the re-simulated episode differs from the "
                           f"dataset by {float(drift.max()):.3g} N (config or code changed "
                           "since it was collected; collect the test set again)")
    return k, (f["f_plus_n"] - f["f_minus_n"]) / (2.0 * pr["delta_m"]) / 1000.0


def slopes_per_speed(models: dict[str, EnsembleModel], ds, entries, episodes,
                     lines_per_speed: int, workers=None, progress: bool = False):
    """Per speed, the plant's and each model's one-step action slopes [N/mm] at the probed
    states of the re-simulated test lines (pooled); verifies the re-simulation."""
    from vaicam.rollout.slope import PROBE_EVERY, SLOPE_DELTA_M, probe_task
    from vaicam.runner import run_tasks

    picked = _slope_plans(entries, lines_per_speed)
    tasks = [(entries[i]["params"], ds.manifest["config"], PROBE_EVERY, SLOPE_DELTA_M)
             for i in picked]
    probes = run_tasks(probe_task, tasks, workers=workers, desc="experiment I: plant slope",
                       progress=progress)
    out: dict[float, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for i, pr in zip(picked, probes, strict=True):
        ep = episodes[i]
        k, plant = _probed_rows(pr, ep, entries[i]["params"]["name"])
        v = speed_of(entries[i])
        out[v]["plant"].extend(plant.tolist())
        for name, model in models.items():
            out[v][name].extend(model_slopes(model, ep, k, pr["delta_m"]).tolist())
    return out, SLOPE_DELTA_M


def run_experiment_ma(sma_dir: str | Path, dma_dir: str | Path, test_dir: str | Path,
                      out_dir: str | Path, workers: int | None = None, progress: bool = False,
                      slope_lines_per_speed: int = SLOPE_LINES_PER_SPEED) -> dict[str, Any]:
    """Compute Experiment I and write its table, figure and ``ma.json``.

    Per speed: the SMA's, the DMA's and the persistence reference's next-force RMSE
    (every test line), and the one-step action slopes of both models and of the plant
    at the states probed on the first ``slope_lines_per_speed`` lines of each speed.
    """
    from vaicam.experiments.models import variant_label
    from vaicam.experiments.report import write_ma_outputs
    from vaicam.provenance import Stopwatch
    from vaicam.rollout.slope import PROBE_EVERY

    watch = Stopwatch()
    sma = load_checkpoint(sma_dir, expected_layout="sma")
    dma = load_checkpoint(dma_dir, expected_layout="dma")
    ds = load_dataset(test_dir, verify=True)
    cols = sorted(set(dma.layout.source_columns) | {"z_cmd_m", "f_z_n", "phase", "in_contact"})
    entries = ds.episodes("test")
    episodes = [ds.read(entry, columns=cols) for entry in entries]
    rmse_sma, rmse_dma = trajectory_rmses([sma, dma], episodes)
    rmse_pers = persistence_rmses(episodes)
    per_speed: dict[float, dict[str, list[float]]] = defaultdict(
        lambda: {"sma": [], "dma": [], "persistence": []})
    for entry, r_sma, r_dma, r_p in zip(entries, rmse_sma, rmse_dma, rmse_pers, strict=True):
        v = speed_of(entry)
        per_speed[v]["sma"].append(r_sma)
        per_speed[v]["dma"].append(r_dma)
        per_speed[v]["persistence"].append(r_p)
    speeds = sorted(per_speed)
    slopes, delta = slopes_per_speed({"sma": sma, "dma": dma}, ds, entries, episodes,
                                     slope_lines_per_speed, workers, progress)
    ma = write_ma_outputs(out_dir, speeds, [per_speed[v]["sma"] for v in speeds],
                          [per_speed[v]["dma"] for v in speeds],
                          persistence_per_traj=[per_speed[v]["persistence"] for v in speeds],
                          slopes={k: [slopes[v][k] for v in speeds]
                                  for k in ("sma", "dma", "plant")},
                          slope_info={"delta_m": delta, "probe_every": PROBE_EVERY,
                                      "lines_per_speed": slope_lines_per_speed},
                          data_variant=variant_label({"sma": sma_dir, "dma": dma_dir}),
                          profile=ds.manifest.get("profile"),
                          plant_hardware=ds.manifest["config"].get("plant", {})
                          .get("hardware", "ideal"))
    watch.write(out_dir)           # out_dir/provenance.json: code, libraries, machine, time
    return ma
