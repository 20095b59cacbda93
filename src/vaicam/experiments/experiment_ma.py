"""Experiment I: one-step-ahead force prediction of the SMA and the DMA on the test set.

For every DFC-executed test trajectory and each model, the next measured force
``f_z(k+1)`` is predicted from ``(s_k, z_cmd_k)`` (eq. MA_transition_function)
over the force-controlled line segment; the RMSE is taken per trajectory and
averaged per speed; ``eta = RMSE_SMA / RMSE_DMA``.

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

#: Rows per forward pass: the [members, rows, 200] activations stay in L2 (measured
#: on this machine, 1 thread: ~93 GFLOP/s at 512-2048 rows vs ~64 at 65536).
CHUNK_ROWS = 2048


def segment_transitions(ep: dict[str, np.ndarray], columns: tuple[str, ...]):
    """Inputs ``(s_k, z_cmd_k)`` and the next measured force on the line segment."""
    seg = (ep["phase"] == LINE) & ep["in_contact"]
    k = np.flatnonzero(seg[:-1] & seg[1:])
    x = np.column_stack([ep[c][k] for c in columns] + [ep["z_cmd_m"][k]])
    return x, ep["f_z_n"][k + 1]


def prediction_rmse(model, ep: dict[str, np.ndarray]) -> float:
    """Next-force RMSE of ``model`` along one episode (reference, one call per episode)."""
    x, f_next = segment_transitions(ep, model.layout.state_columns)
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
        cols = (*model.layout.state_columns, "z_cmd_m")
        for ep, k, a, b in zip(episodes, index, bounds[:-1], bounds[1:], strict=True):
            for j, c in enumerate(cols):
                s.x32[a:b, j] = ep[c][k]
            s.f_k[a:b] = ep["f_z_n"][k]
        stacks.append(s)
    _predict_all(stacks, int(chunk), eval_threads() if threads is None else int(threads))
    out = []
    for s in stacks:
        err2 = (s.f_hat - f_next) ** 2
        out.append([float(np.sqrt(np.mean(err2[a:b])))
                    for a, b in zip(bounds[:-1], bounds[1:], strict=True)])
    return out


def run_experiment_ma(sma_dir: str | Path, dma_dir: str | Path, test_dir: str | Path,
                      out_dir: str | Path) -> dict[str, Any]:
    """Compute Experiment I and write its table, figure and ``ma.json``."""
    from vaicam.experiments.report import write_ma_outputs

    sma = load_checkpoint(sma_dir, expected_layout="sma")
    dma = load_checkpoint(dma_dir, expected_layout="dma")
    ds = load_dataset(test_dir, verify=True)
    cols = sorted(set(dma.layout.state_columns) | {"z_cmd_m", "f_z_n", "phase", "in_contact"})
    entries = ds.episodes("test")
    episodes = [ds.read(entry, columns=cols) for entry in entries]
    rmse_sma, rmse_dma = trajectory_rmses([sma, dma], episodes)
    per_speed: dict[float, dict[str, list[float]]] = defaultdict(lambda: {"sma": [], "dma": []})
    for entry, r_sma, r_dma in zip(entries, rmse_sma, rmse_dma, strict=True):
        v = round(float(entry["params"]["params"]["speed_mps"]), 4)
        per_speed[v]["sma"].append(r_sma)
        per_speed[v]["dma"].append(r_dma)
    speeds = sorted(per_speed)
    return write_ma_outputs(out_dir, speeds, [per_speed[v]["sma"] for v in speeds],
                            [per_speed[v]["dma"] for v in speeds])
