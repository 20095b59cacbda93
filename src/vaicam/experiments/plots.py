"""Figures of single episodes (matplotlib, Agg backend, written atomically)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vaicam.control.phases import LINE
from vaicam.io import atomic_path


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: str | Path, dpi: int = 110) -> None:
    plt = _pyplot()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format=Path(path).suffix.lstrip(".") or "png")
    plt.close(fig)


def plot_episode(columns: dict[str, np.ndarray], path: str | Path, title: str = "") -> None:
    """Force vs reference, z command vs z, and the residual over time."""
    plt = _pyplot()
    t = columns["t_s"]
    seg = columns["phase"] == LINE
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    ax = axes[0]
    ax.plot(t, columns["f_z_n"], lw=0.8, label="measured $f_z$")
    ax.plot(t, columns["f_ref_n"], lw=1.2, ls="--", label="reference $f_r$")
    if seg.any():
        ax.axvspan(t[seg][0], t[seg][-1], color="0.92", zorder=-1, label="RMSE window")
    ax.set_ylabel("normal force [N]")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title)
    ax = axes[1]
    ax.plot(t, 1e3 * columns["z_m"], lw=0.8, label="tip z")
    ax.plot(t, 1e3 * columns["z_cmd_m"], lw=0.8, label="z command")
    ax.plot(t, 1e3 * columns["x_f_m"], lw=0.8, ls=":", label="DFC output $x_f$")
    ax.set_ylabel("z [mm]")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    ax.plot(t, 1e3 * columns["residual_m"], lw=0.8, label="residual r*")
    ax.plot(t, columns["v_tan_mps"], lw=0.8, label="tangential speed [m/s]")
    ax.set_ylabel("r [mm] / v [m/s]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="upper right", fontsize=8)
    save_figure(fig, path)
