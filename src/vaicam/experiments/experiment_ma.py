"""Experiment I: one-step-ahead force prediction of the SMA and the DMA on the test set.

For every DFC-executed test trajectory and each model, the next measured force
``f_z(k+1)`` is predicted from ``(s_k, z_cmd_k)`` (eq. MA_transition_function)
over the force-controlled line segment; the RMSE is taken per trajectory and
averaged per speed; ``eta = RMSE_SMA / RMSE_DMA``.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from vaicam.data.episodes import load_dataset
from vaicam.errors import DatasetError
from vaicam.ma.checkpoint import load_checkpoint


def segment_transitions(ep: dict[str, np.ndarray], columns: tuple[str, ...]):
    """Inputs ``(s_k, z_cmd_k)`` and the next measured force on the line segment."""
    seg = (ep["phase"] == 2) & ep["in_contact"]
    k = np.flatnonzero(seg[:-1] & seg[1:])
    x = np.column_stack([ep[c][k] for c in columns] + [ep["z_cmd_m"][k]])
    return x, ep["f_z_n"][k + 1]


def prediction_rmse(model, ep: dict[str, np.ndarray]) -> float:
    x, f_next = segment_transitions(ep, model.layout.state_columns)
    if x.shape[0] == 0:
        raise DatasetError("test episode has no force-controlled segment")
    s_next, _ = model.predict_next_state(x)
    f_hat = s_next[:, model.layout.force_index]
    return float(np.sqrt(np.mean((f_hat - f_next) ** 2)))


def run_experiment_ma(sma_dir: str | Path, dma_dir: str | Path, test_dir: str | Path,
                      out_dir: str | Path) -> dict[str, Any]:
    """Compute Experiment I and write its table, figure and ``ma.json``."""
    from vaicam.experiments.report import write_ma_outputs

    sma = load_checkpoint(sma_dir, expected_layout="sma")
    dma = load_checkpoint(dma_dir, expected_layout="dma")
    ds = load_dataset(test_dir, verify=True)
    per_speed: dict[float, dict[str, list[float]]] = defaultdict(lambda: {"sma": [], "dma": []})
    cols = sorted(set(dma.layout.state_columns) | {"z_cmd_m", "f_z_n", "phase", "in_contact"})
    for entry in ds.episodes("test"):
        ep = ds.read(entry, columns=cols)
        v = round(float(entry["params"]["params"]["speed_mps"]), 4)
        per_speed[v]["sma"].append(prediction_rmse(sma, ep))
        per_speed[v]["dma"].append(prediction_rmse(dma, ep))
    speeds = sorted(per_speed)
    return write_ma_outputs(out_dir, speeds, [per_speed[v]["sma"] for v in speeds],
                            [per_speed[v]["dma"] for v in speeds])
