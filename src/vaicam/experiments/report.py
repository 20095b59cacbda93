"""Tables, figures and the report of the two experiments (pure functions of numbers).

Experiment I compares the model approximators (SMA vs DMA, the paper's Table 3),
Experiment II the controllers (DFC, ORACLE, VAICAM, the paper's Table 4); the
paper's names of its tables and figures are :data:`PAPER_NAMES`. Each writer takes per-trajectory RMSEs grouped by speed,
reduces them to mean and std per speed, and writes a CSV (full precision), a
Markdown table (4 significant digits, the paper's figures in side columns), a
figure and a JSON file. Everything is written atomically (:mod:`vaicam.io`);
figures use matplotlib's Agg canvas directly, so no global backend is changed.

Std is the population std (``ddof=0``) across the trajectories of one speed.
The improvement factors are ratios of the per-speed means:
``eta = RMSE_SMA / RMSE_DMA``, ``eta_DFC = RMSE_DFC / RMSE_VAICAM``,
``eta_ORACLE = RMSE_ORACLE / RMSE_VAICAM``.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np

from vaicam.errors import VaicamError
from vaicam.io import atomic_path, atomic_write_json, atomic_write_text
from vaicam.version import __version__

#: The paper's names of the tables and figures we compare with (numbered as the paper
#: prints them: Table 1 lists the simulation parameters, Table 2 the ensemble's
#: configuration, Fig. 1-3 show the setup, the architecture and the network).
PAPER_NAMES = MappingProxyType({
    "table_ma": "Table 3", "table_control": "Table 4", "table_ffnn": "Table 2",
    "fig_ma": "Fig. 4", "fig_control": "Fig. 5", "fig_trace": "Fig. 6",
})

PAPER_SPEEDS_MPS = (0.01, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5)

#: Paper, Table 3: average RMSE [N] of the next-force prediction.
PAPER_MA = MappingProxyType({
    "speeds_mps": PAPER_SPEEDS_MPS,
    "rmse_sma_n": (0.0154, 0.0135, 0.0155, 0.0203, 0.0312, 0.0456, 0.0557, 0.0684, 0.0819,
                   0.0936, 0.104),
    "rmse_dma_n": (0.0397, 0.0203, 0.022, 0.0228, 0.0207, 0.0165, 0.0225, 0.0216, 0.0188,
                   0.0196, 0.0188),
    "eta": (0.3877, 0.663, 0.7029, 0.8893, 1.511, 2.7628, 2.4777, 3.1683, 4.3528, 4.7841,
            5.5422),
})

#: Paper, Table 4: average force-tracking RMSE [N] per controller.
PAPER_CONTROL = MappingProxyType({
    "speeds_mps": PAPER_SPEEDS_MPS,
    "rmse_n": MappingProxyType({
        "dfc": (2.0579, 2.0602, 2.1022, 2.1563, 2.199, 2.3638, 2.4995, 2.6919, 2.973, 3.1873,
                3.3923),
        "oracle": (2.1222, 2.1867, 2.2118, 3.135, 3.5081, 3.8424, 4.3858, 4.6601, 4.883, 4.978,
                   5.4201),
        "vaicam": (2.0676, 1.8917, 2.0259, 2.0528, 2.0697, 2.0362, 2.1098, 2.0553, 2.3837,
                   2.5117, 2.8123),
    }),
    "eta_dfc": (0.9953, 1.0891, 1.0377, 1.0504, 1.0624, 1.1609, 1.1847, 1.3097, 1.2472, 1.269,
                1.2062),
    "eta_oracle": (1.0264, 1.1559, 1.0918, 1.5272, 1.695, 1.887, 2.0788, 2.2673, 2.0485, 1.982,
                   1.9273),
})

#: Controllers of the paper, in table order.
PAPER_CONTROLLERS = ("dfc", "oracle", "vaicam")
#: Column order of the controllers of our tables; others follow in the order given.
TABLE_ORDER = ("dfc", "dfc_tuned", "oracle", "vaicam")
_LABELS = {"dfc": "DFC (paper)", "dfc_tuned": "DFC tuned", "oracle": "ORACLE",
           "vaicam": "VAICAM", "sma": "SMA", "dma": "DMA"}
_COLORS = {"dfc": "tab:gray", "dfc_tuned": "tab:green", "oracle": "tab:orange",
           "vaicam": "tab:blue", "sma": "tab:orange", "dma": "tab:blue"}
TRACE_SPEED_MPS = 0.20
_DASH = "—"


# ------------------------------------------------------------------ numbers, text

def _fmt(x: float | None) -> str:
    """4 significant digits; a dash for a missing value."""
    return _DASH if x is None else f"{x:.4g}"


def _fmt_paper(x: float | None) -> str:
    """A paper figure exactly as printed in the paper."""
    return _DASH if x is None else repr(x)


def _fmt_mean_std(mean: float | None, std: float | None, n: int | None = None) -> str:
    """``mean ± std``; a cell of one trajectory has no spread: ``mean (n=1)``."""
    if mean is None:
        return _DASH
    return f"{mean:.4g} (n=1)" if n == 1 else f"{mean:.4g} ± {std:.4g}"


def _n_at(n_traj: Mapping[str, Any] | None, key: str, i: int) -> int | None:
    """The number of trajectories in cell ``i`` of ``key`` (None: not recorded)."""
    values = (n_traj or {}).get(key)
    return None if not values or i >= len(values) else values[i]


def _label(name: str) -> str:
    """The table name of a controller (a plug-in: its own ``label``, or its name)."""
    from vaicam.registry import label_of

    if name in _LABELS:
        return _LABELS[name]
    return label_of(name) or (name if ":" in name else name.upper())


def _ratio(num: float | None, den: float | None) -> float | None:
    if num is None or den is None or den == 0.0:
        return None
    return float(num / den)


def _paper_value(speed_mps: float, values: Sequence[float]) -> float | None:
    """The paper's value at ``speed_mps``, or None when the paper has no such speed."""
    for s, v in zip(PAPER_SPEEDS_MPS, values, strict=True):
        if math.isclose(s, speed_mps, rel_tol=0.0, abs_tol=1e-9):
            return v
    return None


def _stats(name: str, speeds: Sequence[float], per_traj: Sequence[Sequence[float]],
           allow_empty: bool = False) -> tuple[list, list, list[int]]:
    """Per-speed mean, population std and count of per-trajectory RMSEs (``allow_empty``:
    a speed without values gets None, e.g. a cell whose episodes all lack a window)."""
    if len(per_traj) != len(speeds):
        raise VaicamError(f"{name}: {len(per_traj)} groups of RMSEs for {len(speeds)} speeds; "
                          "give one list of per-trajectory RMSEs per speed")
    means, stds, counts = [], [], []
    for speed, values in zip(speeds, per_traj, strict=True):
        arr = np.asarray(values, dtype=np.float64)
        if allow_empty and arr.size == 0:
            means.append(None)
            stds.append(None)
            counts.append(0)
            continue
        if arr.ndim != 1 or arr.size == 0 or not np.isfinite(arr).all():
            raise VaicamError(f"{name}: the RMSEs at {speed} m/s must be a non-empty list of "
                              f"finite numbers, got {list(values)!r}")
        means.append(float(arr.mean()))
        stds.append(float(arr.std()))
        counts.append(int(arr.size))
    return means, stds, counts


def _check_speeds(speeds: Sequence[float]) -> list[float]:
    out = [float(s) for s in speeds]
    if not out or not all(math.isfinite(s) for s in out):
        raise VaicamError(f"speeds must be a non-empty list of finite numbers, got {speeds!r}")
    return out


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([["" if v is None else v for v in row] for row in rows])
    atomic_write_text(path, buf.getvalue())


def _save_figure(fig: Any, path: Path) -> None:
    """Render ``fig`` (a matplotlib Figure) to PNG atomically."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=150, bbox_inches="tight")


def _new_figure(ncols: int, nrows: int = 1, width_in: float = 11.0,
                height_in: float = 4.0) -> tuple[Any, Any]:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    axes = fig.subplots(nrows, ncols, squeeze=False)
    return fig, axes


def _plot_band(ax: Any, speeds: Sequence[float], mean: Sequence[float], std: Sequence[float],
               label: str, color: str, log: bool) -> None:
    x, m, s = (np.asarray(v, dtype=np.float64) for v in (speeds, mean, std))
    lower = m - s
    if log:  # a band that reaches 0 cannot be drawn on a log axis: clip it
        lower = np.maximum(lower, m / 10.0)
    ax.plot(x, m, "o-", color=color, label=label, markersize=4)
    ax.fill_between(x, lower, m + s, color=color, alpha=0.2, linewidth=0)


# ----------------------------------------------------------------- Experiment I

def _slope_cell(ma: Mapping[str, Any], key: str, i: int) -> str:
    values = ma.get(f"slope_{key}_n_per_mm")
    return _DASH if not values or values[i] is None else f"{values[i]:.3g}"


def variant_line(data_variant: str | None) -> str:
    """The sentence every table and figure carries about its training data."""
    from vaicam.data.protocols import DATA_VARIANTS

    if data_variant is None:
        return "Training-data variant: not recorded."
    row = DATA_VARIANTS.get(data_variant)
    what = f" ({row.summary})" if row is not None else ""
    return f"Training-data variant: `{data_variant}`{what}."


#: What each plant profile is, in a table caption (``plant.hardware``).
PLANT_NOTES = {"ideal": "the paper's idealised plant: torque in the period it is computed, "
                        "the F/T reading one sample old, unfiltered, no command lost",
               "fci": "a Panda through libfranka's FCI with a Bota F/T sensor: the torque "
                      "one tick later through a 100 Hz filter, ~2 % lost cycles, the F/T "
                      "reading one period later than on ideal through the sensor's "
                      "2-sample average (-3 dB at 250 Hz)"}


def plant_line(hardware: str | None) -> str:
    """The caption sentence naming the plant a table was measured on."""
    hw = hardware or "ideal"
    return f"Plant: `{hw}` ({PLANT_NOTES.get(hw, 'unknown profile')})."


def ma_table_markdown(ma: Mapping[str, Any]) -> str:
    """Experiment I table (paper layout, the paper's figures beside ours): per speed the
    models' and persistence's next-force RMSE, η, and the one-step action slopes."""
    header = ["Velocity [m/s]", "SMA RMSE [N]", "DMA RMSE [N]", "η",
              "persistence [N]", "slope SMA [N/mm]", "slope DMA [N/mm]", "slope plant [N/mm]",
              "paper SMA [N]", "paper DMA [N]", "paper η"]
    pers = ma.get("rmse_persistence_n")

    def n(key: str, i: int) -> int | None:
        return _n_at(ma.get("n_traj"), key, i)

    rows = []
    for i, v in enumerate(ma["speeds_mps"]):
        rows.append([
            _fmt(v), _fmt_mean_std(ma["rmse_sma_n"][i], ma["std_sma_n"][i], n("sma", i)),
            _fmt_mean_std(ma["rmse_dma_n"][i], ma["std_dma_n"][i], n("dma", i)),
            _fmt(ma["eta"][i]),
            _DASH if not pers else _fmt_mean_std(pers[i], ma["std_persistence_n"][i],
                                                 n("dma", i)),
            *(_slope_cell(ma, k, i) for k in ("sma", "dma", "plant")),
            *(_fmt_paper(_paper_value(v, PAPER_MA[k])) for k in ("rmse_sma_n", "rmse_dma_n",
                                                                   "eta")),
        ])
    return _md_table(header, rows)


def _per_speed(counts: Sequence[int]) -> str:
    values = sorted(set(counts))
    return str(values[0]) if len(values) == 1 else ", ".join(str(c) for c in counts)


def _ma_caption(ma: Mapping[str, Any]) -> str:
    n = ma.get("n_slope_states")
    slope = ("" if not n else
             f" Slopes: one-step `d f / d z_cmd` by central differences of ±"
             f"{1000 * ma['slope_delta_m']:g} mm at {sum(n)} states probed every "
             f"{ma.get('slope_probe_every', '?')} ms on re-simulated DFC test lines "
             f"({_per_speed(ma['slope_lines'])} per speed); the plant's "
             "from copies of the simulator stepped one period.")
    return ("Average next-force RMSE of the static (SMA) and dynamic (DMA) model "
            "approximators across trajectories (mean ± std); η = SMA / DMA; persistence = "
            "the trivial reference f(k+1) = f(k)." + slope + " "
            + variant_line(ma.get("data_variant")) + " "
            + plant_line(ma.get("plant_hardware")) + "\n\n")


def write_ma_outputs(out_dir: str | Path, speeds: Sequence[float],
                     rmse_sma_per_traj: Sequence[Sequence[float]],
                     rmse_dma_per_traj: Sequence[Sequence[float]],
                     persistence_per_traj: Sequence[Sequence[float]] | None = None,
                     slopes: Mapping[str, Sequence[Sequence[float]]] | None = None,
                     slope_info: Mapping[str, Any] | None = None,
                     data_variant: str | None = None,
                     plant_hardware: str = "ideal") -> dict[str, Any]:
    """Write the Experiment I outputs: ``table_ma.csv/.md``, the figure and ``ma.json``.

    Args:
        out_dir: Output folder (created if needed).
        speeds: Tangential speeds [m/s], one per group.
        rmse_sma_per_traj: Per speed, the SMA's next-force RMSE [N] of each trajectory.
        rmse_dma_per_traj: The same for the DMA.
        persistence_per_traj: The same for the persistence reference (optional).
        slopes: ``{"sma"|"dma"|"plant": per speed, the one-step slopes [N/mm] at the
            probed states}`` (optional); ``slope_info``: how they were measured
            (``delta_m``, ``probe_every`` [steps], ``lines_per_speed``).
        data_variant: The models' training-data variant (the label every table carries).
        plant_hardware: The plant profile the lines ran on (``plant.hardware``; named in
            the caption, kept in ``ma.json``).

    Returns:
        The ``ma.json`` dict: ``speeds_mps, rmse_sma_n, rmse_dma_n, std_sma_n,
        std_dma_n, eta`` (lists per speed; ``eta[i] = rmse_sma_n[i] / rmse_dma_n[i]``,
        None if the DMA's RMSE is 0), ``n_traj``, ``data_variant``; with persistence
        ``rmse_persistence_n``, ``std_persistence_n``; with slopes
        ``slope_{sma,dma,plant}_n_per_mm`` (means per speed), ``n_slope_states``.
    """
    out = Path(out_dir)
    speeds = _check_speeds(speeds)
    sma, sma_std, n_sma = _stats("SMA", speeds, rmse_sma_per_traj)
    dma, dma_std, n_dma = _stats("DMA", speeds, rmse_dma_per_traj)
    ma = {"speeds_mps": speeds, "rmse_sma_n": sma, "rmse_dma_n": dma, "std_sma_n": sma_std,
          "std_dma_n": dma_std, "eta": [_ratio(s, d) for s, d in zip(sma, dma, strict=True)],
          "n_traj": {"sma": n_sma, "dma": n_dma}, "data_variant": data_variant,
          "plant_hardware": plant_hardware}
    if persistence_per_traj is not None:
        pers, pers_std, _ = _stats("persistence", speeds, persistence_per_traj)
        ma.update(rmse_persistence_n=pers, std_persistence_n=pers_std)
    if slopes is not None:
        info = dict(slope_info or {})
        for key in ("sma", "dma", "plant"):
            m, _, n = _stats(f"slope {key}", speeds, slopes[key])
            ma[f"slope_{key}_n_per_mm"] = m
        ma.update(n_slope_states=n, slope_delta_m=info.get("delta_m"),
                  slope_probe_every=info.get("probe_every"),
                  slope_lines=[min(int(info.get("lines_per_speed", c)), c) for c in n_sma])
    _write_ma_csv(out / "table_ma.csv", ma)
    atomic_write_text(out / "table_ma.md", _ma_caption(ma) + ma_table_markdown(ma))
    _plot_ma(out / "fig_ma_rmse_vs_speed.png", ma)
    atomic_write_json(out / "ma.json", ma)
    return ma


def _write_ma_csv(path: Path, ma: Mapping[str, Any]) -> None:
    extra = [k for k in ("rmse_persistence_n", "std_persistence_n", "slope_sma_n_per_mm",
                         "slope_dma_n_per_mm", "slope_plant_n_per_mm") if k in ma]
    _write_csv(path,
               ["speed_mps", "rmse_sma_n", "std_sma_n", "rmse_dma_n", "std_dma_n", "eta",
                "n_traj_sma", "n_traj_dma", *extra, "paper_rmse_sma_n", "paper_rmse_dma_n",
                "paper_eta", "data_variant"],
               [[v, ma["rmse_sma_n"][i], ma["std_sma_n"][i], ma["rmse_dma_n"][i],
                 ma["std_dma_n"][i], ma["eta"][i], ma["n_traj"]["sma"][i],
                 ma["n_traj"]["dma"][i], *(ma[k][i] for k in extra),
                 *(_paper_value(v, PAPER_MA[k]) for k in ("rmse_sma_n", "rmse_dma_n", "eta")),
                 ma.get("data_variant")]
                for i, v in enumerate(ma["speeds_mps"])])


def ma_figure(ma: Mapping[str, Any]) -> Any:
    """The Experiment I figure: ours and the paper's RMSEs on one shared log y-axis (two
    panels, ``sharey``), so a 10x difference in level is seen as one; the slopes beside."""
    # Log y: the models are judged by their ratio, and a ratio is a distance on a log axis.
    has_slope = "slope_plant_n_per_mm" in ma
    fig, axes = _new_figure(3 if has_slope else 2, width_in=16.0 if has_slope else 11.0)
    ours, paper = axes[0][0], axes[0][1]
    paper.sharey(ours)
    for key in ("sma", "dma"):
        _plot_band(ours, ma["speeds_mps"], ma[f"rmse_{key}_n"], ma[f"std_{key}_n"],
                   _label(key), _COLORS[key], log=True)
        paper.plot(PAPER_MA["speeds_mps"], PAPER_MA[f"rmse_{key}_n"], "s--", markersize=4,
                   color=_COLORS[key], label=_label(key))
    if "rmse_persistence_n" in ma:
        ours.plot(ma["speeds_mps"], ma["rmse_persistence_n"], "k:", label="persistence")
    variant = ma.get("data_variant") or "not recorded"
    _style_axes(ours, f"This run (MuJoCo, data variant {variant}): mean ± std",
                "next-force RMSE [N]", log=True)
    _style_axes(paper, f"Paper (Gazebo), {PAPER_NAMES['table_ma']} / {PAPER_NAMES['fig_ma']}"
                " (same y-axis)", "next-force RMSE [N]", log=True)
    if has_slope:
        ax = axes[0][2]
        for key, style in (("sma", "o-"), ("dma", "o-"), ("plant", "k^--")):
            kw = {"color": _COLORS[key]} if key in _COLORS else {}
            ax.plot(ma["speeds_mps"], ma[f"slope_{key}_n_per_mm"], style, markersize=4,
                    label=_label(key) if key != "plant" else "plant", **kw)
        _style_axes(ax, f"One-step action slope (data variant {variant})",
                    "d f / d z_cmd [N/mm]", log=False)
    return fig


def _plot_ma(path: Path, ma: Mapping[str, Any]) -> None:
    _save_figure(ma_figure(ma), path)


def _style_axes(ax: Any, title: str, ylabel: str, log: bool) -> None:
    if log:
        ax.set_yscale("log")
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("tangential speed [m/s]")
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()


# ---------------------------------------------------------------- Experiment II

def _controller_order(names: Sequence[str]) -> list[str]:
    order = [c for c in TABLE_ORDER if c in names]
    return order + [c for c in names if c not in order]


def _eta_columns(control: Mapping[str, Any]) -> list[tuple[str, str]]:
    """``(key, header)`` of the improvement factors present in ``control``."""
    cols = [("eta_dfc", "η DFC (paper)")]
    if "eta_dfc_tuned" in control:
        cols.append(("eta_dfc_tuned", "η DFC tuned"))
    return cols + [("eta_oracle", "η ORACLE")]


def _count_cells(control: Mapping[str, Any], ctrls: Sequence[str], i: int) -> list[str]:
    from vaicam.experiments.cells import counts_note, n_note

    counts = control.get("counts")
    if not counts:
        return []
    cells = {c: {k: counts[c][k][i] for k in counts[c]} for c in ctrls if c in counts}
    return [n_note(cells), counts_note(cells)]


def control_table_markdown(control: Mapping[str, Any]) -> str:
    """Experiment II table (paper layout, the paper's figures beside ours): the paper's DFC
    and the tuned DFC, ORACLE and VAICAM; η against each DFC and ORACLE; per row the
    episodes in each mean and those that ended early or lost contact. On the ``fci``
    plant the true-force RMSE leads (:func:`_true_first_table`)."""
    if control.get("plant_hardware") == "fci" and control.get("rmse_true_n"):
        return _true_first_table(control)
    ctrls = _controller_order(list(control["rmse_n"]))
    shown = _controller_order(list(PAPER_CONTROLLERS) + ctrls)
    etas = _eta_columns(control)
    header = ["Velocity [m/s]", *(f"{_label(c)} [N]" for c in shown), *(h for _, h in etas)]
    if control.get("counts"):
        header += ["n per cell", "ended early / lost contact"]
    header += [*(f"paper {_label(c)} [N]" for c in PAPER_CONTROLLERS), "paper η DFC",
               "paper η ORACLE"]
    rows = []
    for i, v in enumerate(control["speeds_mps"]):
        cells = [_fmt(v)]
        for c in shown:
            if c in control["rmse_n"]:
                cells.append(_fmt_mean_std(control["rmse_n"][c][i], control["std_n"][c][i],
                                           _n_at(control.get("n_traj"), c, i)))
            else:
                cells.append(_DASH)
        cells += [_fmt(control[k][i]) for k, _ in etas]
        cells += _count_cells(control, ctrls, i)
        cells += [_fmt_paper(_paper_value(v, PAPER_CONTROL["rmse_n"][c]))
                  for c in PAPER_CONTROLLERS]
        cells += [_fmt_paper(_paper_value(v, PAPER_CONTROL[k])) for k in ("eta_dfc",
                                                                         "eta_oracle")]
        rows.append(cells)
    return _md_table(header, rows) + _true_force_table(control, ctrls)


def _true_first_table(control: Mapping[str, Any]) -> str:
    """The ``fci`` plant's Experiment II table: per controller the RMSE against the true
    contact force, then the measured one (mean over the cell's trajectories), η on the
    true force, the cell counts (the paper's Gazebo figures are left out: another plant)."""
    ctrls = _controller_order(list(control["rmse_n"]))
    true = control["rmse_true_n"]
    v_true = true.get("vaicam")
    etas = [c for c in ("dfc", "dfc_tuned", "oracle") if c in true and v_true is not None]
    header = ["Velocity [m/s]", *(f"{_label(c)} true / measured [N]" for c in ctrls),
              *(f"η {_label(c)} (true)" for c in etas)]
    if control.get("counts"):
        header += ["n per cell", "ended early / lost contact"]
    rows = []
    for i, v in enumerate(control["speeds_mps"]):
        cells = [_fmt(v)] + [f"{_fmt(true.get(c, [None] * (i + 1))[i])} / "
                             f"{_fmt(control['rmse_n'][c][i])}" for c in ctrls]
        cells += [_fmt(_ratio(true[c][i], v_true[i])) for c in etas]
        cells += _count_cells(control, ctrls, i)
        rows.append(cells)
    return _md_table(header, rows)


def _true_force_table(control: Mapping[str, Any], ctrls: Sequence[str]) -> str:
    """What the robot felt: the RMSE against the true contact force (``rmse_true_n``).

    ``rmse_n`` scores the reading the controller used; while the supervisor rejects
    readings (a hold) that is its last accepted value. This table scores the simulator's
    contact force instead, with the holds per controller (empty for older outputs).
    """
    true = control.get("rmse_true_n")
    if not true:
        return ""
    holds = control.get("sensor_hold_steps", {})
    header = ["Velocity [m/s]", *(f"{_label(c)} true [N]" for c in ctrls if c in true)]
    rows = [[_fmt(v), *(_fmt(true[c][i]) for c in ctrls if c in true)]
            for i, v in enumerate(control["speeds_mps"])]
    note = ", ".join(f"{_label(c)} {holds.get(c, 0)}" for c in ctrls if c in true)
    return ("\nRMSE against the true contact force (the same window; sensor holds, "
            f"periods: {note}):\n\n" + _md_table(header, rows))


def control_caption(control: Mapping[str, Any]) -> str:
    """What the Experiment II table shows, in words (both DFCs, the rule, the variant)."""
    from vaicam.experiments.cells import EARLY_RULE

    tuned = ("; DFC tuned = the same PI law with gains from `vaicam tune-dfc` on the DMA "
             "training plans (never a test line), η DFC tuned = DFC tuned / VAICAM"
             if "dfc_tuned" in control["rmse_n"] else "")
    return ("Average force-tracking RMSE across trajectories (mean ± std). DFC (paper) = "
            "the paper's DFC with the paper's gains, η DFC (paper) = DFC (paper) / VAICAM"
            + tuned + "; η ORACLE = ORACLE / VAICAM; η > 1 favours VAICAM. "
            + EARLY_RULE + " " + variant_line(control.get("data_variant")) + " "
            + plant_line(control.get("plant_hardware"))
            + (" Each cell: RMSE against the true contact force / against the reading "
               "the controller used (delayed and filtered on this plant); η on the true "
               "force." if control.get("plant_hardware") == "fci" else "") + "\n\n")


def write_control_outputs(out_dir: str | Path, speeds: Sequence[float],
                          rmse_per_traj: Mapping[str, Sequence[Sequence[float]]],
                          trace: Mapping[str, Any] | None = None,
                          counts: Mapping[str, Mapping[str, Sequence[int]]] | None = None,
                          data_variant: str | None = None,
                          plant_hardware: str = "ideal",
                          rmse_true_n: Mapping[str, Sequence[float | None]] | None = None,
                          ) -> dict[str, Any]:
    """Write the Experiment II outputs: ``table_control.csv/.md``, figures, ``control.json``.

    Args:
        out_dir: Output folder (created if needed).
        speeds: Tangential speeds [m/s], one per group.
        rmse_per_traj: Controller name (``dfc``, ``dfc_tuned``, ``oracle``, ``vaicam``,
            ...) -> per speed, the force-tracking RMSE [N] of each trajectory in the mean
            (:mod:`vaicam.experiments.cells`: early-ended episodes included).
        trace: Optional force trace of one trajectory (at 0.2 m/s): ``t_s`` and
            ``f_ref_n`` of the reference, and per controller a dict with ``t_s`` and
            ``f_z_n``, e.g. ``trace["vaicam"]["f_z_n"]``; drawn as
            ``fig_force_tracking_0.20.png``.
        counts: Optional, per controller, per-speed lists ``ended_early``,
            ``lost_contact``, ``no_window`` and ``n`` (the cell rule's counts).
        data_variant: The models' training-data variant (the label every table carries).
        plant_hardware: The plant profile (``plant.hardware``): named in the caption; on
            ``fci`` the table leads with ``rmse_true_n`` (per controller, per speed: the
            mean RMSE against the true contact force).

    Returns:
        The ``control.json`` dict: ``speeds_mps``, ``rmse_n`` and ``std_n``
        ({controller: list per speed}), ``eta_dfc``, ``eta_oracle`` and (with a
        ``dfc_tuned``) ``eta_dfc_tuned`` (lists; None where a controller is missing),
        ``n_traj``, ``counts``, ``data_variant``.
    """
    out = Path(out_dir)
    speeds = _check_speeds(speeds)
    if not rmse_per_traj:
        raise VaicamError("write_control_outputs: no controller results given")
    ctrls = _controller_order(list(rmse_per_traj))
    stats = {c: _stats(_label(c), speeds, rmse_per_traj[c], allow_empty=counts is not None)
             for c in ctrls}
    rmse = {c: stats[c][0] for c in ctrls}
    none = [None] * len(speeds)
    vaicam_rmse = rmse.get("vaicam", none)

    def eta(c: str) -> list[float | None]:
        return [_ratio(a, b) for a, b in zip(rmse.get(c, none), vaicam_rmse, strict=True)]

    control = {"speeds_mps": speeds, "rmse_n": rmse, "std_n": {c: stats[c][1] for c in ctrls},
               "eta_dfc": eta("dfc"), "eta_oracle": eta("oracle"),
               "n_traj": {c: stats[c][2] for c in ctrls}, "data_variant": data_variant,
               "plant_hardware": plant_hardware}
    if rmse_true_n is not None:
        control["rmse_true_n"] = {c: list(rmse_true_n[c]) for c in ctrls if c in rmse_true_n}
    if "dfc_tuned" in rmse:
        control["eta_dfc_tuned"] = eta("dfc_tuned")
    if counts is not None:
        control["counts"] = {c: {k: list(v) for k, v in counts[c].items()} for c in ctrls
                             if c in counts}
    _write_control_csv(out / "table_control.csv", control, ctrls)
    atomic_write_text(out / "table_control.md",
                      control_caption(control) + control_table_markdown(control))
    _plot_control(out / "fig_control_rmse_vs_speed.png", control, ctrls)
    if trace is not None:
        control["trace_overlaps"] = plot_force_trace(
            out / f"fig_force_tracking_{TRACE_SPEED_MPS:.2f}.png", trace)
    atomic_write_json(out / "control.json", control)
    return control


def _write_control_csv(path: Path, control: Mapping[str, Any], ctrls: Sequence[str]) -> None:
    etas = [k for k, _ in _eta_columns(control)]
    counts = control.get("counts") or {}
    header = ["speed_mps"]
    for c in ctrls:
        header += [f"rmse_{c}_n", f"std_{c}_n", f"n_traj_{c}"]
        if c in counts:
            header += [f"ended_early_{c}", f"lost_contact_{c}"]
    header += [*etas, *(f"paper_rmse_{c}_n" for c in PAPER_CONTROLLERS),
               "paper_eta_dfc", "paper_eta_oracle", "data_variant"]
    rows = []
    for i, v in enumerate(control["speeds_mps"]):
        row: list[Any] = [v]
        for c in ctrls:
            row += [control["rmse_n"][c][i], control["std_n"][c][i], control["n_traj"][c][i]]
            if c in counts:
                row += [counts[c]["ended_early"][i], counts[c]["lost_contact"][i]]
        row += [control[k][i] for k in etas]
        row += [_paper_value(v, PAPER_CONTROL["rmse_n"][c]) for c in PAPER_CONTROLLERS]
        row += [_paper_value(v, PAPER_CONTROL[k]) for k in ("eta_dfc", "eta_oracle")]
        rows.append([*row, control.get("data_variant")])
    _write_csv(path, header, rows)


def control_figure(control: Mapping[str, Any], ctrls: Sequence[str]) -> Any:
    """The Experiment II figure: ours and the paper's RMSEs in two panels on one shared
    y-axis (``sharey``), so the levels compare at a glance."""
    # Linear y: the controllers' RMSEs lie within a factor of ~3 of each other, except
    # the tuned DFC (near the noise floor), which a linear axis shows near 0 as it is.
    fig, axes = _new_figure(2)
    ours, paper = axes[0]
    paper.sharey(ours)
    for c in ctrls:
        mean, std = ([math.nan if x is None else x for x in control[k][c]]
                     for k in ("rmse_n", "std_n"))
        _plot_band(ours, control["speeds_mps"], mean, std, _label(c),
                   _COLORS.get(c, "tab:purple"), log=False)
    for c in PAPER_CONTROLLERS:
        paper.plot(PAPER_CONTROL["speeds_mps"], PAPER_CONTROL["rmse_n"][c], "s--",
                   markersize=4, color=_COLORS[c], label=_label(c))
    variant = control.get("data_variant") or "not recorded"
    _style_axes(ours, f"This run (MuJoCo, data variant {variant}): mean ± std",
                "force-tracking RMSE [N]", log=False)
    _style_axes(paper, f"Paper (Gazebo), {PAPER_NAMES['table_control']} / "
                f"{PAPER_NAMES['fig_control']} (same y-axis)", "force-tracking RMSE [N]",
                log=False)
    ours.set_ylim(bottom=0.0)
    return fig


def _plot_control(path: Path, control: Mapping[str, Any], ctrls: Sequence[str]) -> None:
    _save_figure(control_figure(control, ctrls), path)


def _trace_array(trace: Mapping[str, Any], *keys: str) -> np.ndarray:
    value: Any = trace
    for key in keys:
        if not isinstance(value, Mapping) or key not in value:
            raise VaicamError(f"force trace: missing {'/'.join(keys)}")
        value = value[key]
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0 or not np.isfinite(arr).all():
        raise VaicamError(f"force trace: {'/'.join(keys)} must be a non-empty 1-D array of "
                          "finite numbers")
    return arr


#: Two traces closer than this [N] at every sample of a span are drawn on top of each other.
TRACE_SAME_N = 1e-6
#: The shortest span [s] of identical traces worth a note.
TRACE_SAME_MIN_S = 0.05
#: A trace within this share of the panel's force range of another one drawn later, on at
#: least :data:`TRACE_CLOSE_SHARE` of its samples, is hard to see under it.
TRACE_CLOSE_OF_RANGE = 0.01
TRACE_CLOSE_SHARE = 0.8


def _longest_run(mask: np.ndarray) -> tuple[int, int] | None:
    """``(start, stop)`` of the longest run of True in ``mask`` (None: no True)."""
    if not mask.any():
        return None
    edges = np.flatnonzero(np.diff(np.concatenate(([0], mask.astype(np.int8), [0]))))
    starts, stops = edges[0::2], edges[1::2]
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k])


def _trace_series(trace: Mapping[str, Any]) -> list[tuple[str, Mapping[str, Any]]]:
    """The drawn series in drawing order: the reference first, then the controllers."""
    ctrls = _controller_order([k for k, v in trace.items() if isinstance(v, Mapping)])
    ref = {"t_s": trace["t_s"], "f_z_n": trace["f_ref_n"]}
    return [("reference", ref), *((c, trace[c]) for c in ctrls)]


def _overlap(low: Mapping[str, Any], top: Mapping[str, Any], tol_close: float,
             min_span_s: float) -> dict[str, Any] | None:
    """How series ``low`` hides under ``top`` (identical over a span, or close)."""
    t = np.asarray(low["t_s"], dtype=np.float64)
    fa, fb = (np.asarray(x["f_z_n"], dtype=np.float64) for x in (low, top))
    if fa.shape != fb.shape or not np.array_equal(t, np.asarray(top["t_s"], dtype=np.float64)):
        return None
    gap = np.abs(fa - fb)
    run = _longest_run(gap <= TRACE_SAME_N)
    if run is not None and t[run[1] - 1] - t[run[0]] >= min_span_s:
        res = top.get("residual_m")
        zero = (None if res is None or len(res) != len(t)
                else bool(np.all(np.asarray(res[run[0]:run[1]]) == 0.0)))
        return {"kind": "identical", "t0_s": float(t[run[0]]), "t1_s": float(t[run[1] - 1]),
                "residual_zero": zero}
    share = float(np.mean(gap <= tol_close))
    if share >= TRACE_CLOSE_SHARE:
        return {"kind": "close", "within_n": float(tol_close), "share": share}
    return None


def trace_overlaps(trace: Mapping[str, Any],
                   min_span_s: float = TRACE_SAME_MIN_S) -> list[dict[str, Any]]:
    """Which drawn series (the reference or a controller) hide under one drawn later, found
    from the data: ``identical`` (equal to :data:`TRACE_SAME_N` over a span of at least
    ``min_span_s``; ``t0_s``, ``t1_s``, and ``residual_zero``: the covering controller's
    residual is 0 there, i.e. it ran as plain DFC; None when not in the trace) or
    ``close`` (within :data:`TRACE_CLOSE_OF_RANGE` of the force range, ``within_n``, on a
    ``share`` >= :data:`TRACE_CLOSE_SHARE` of the samples). One entry per hidden series,
    ``{hidden, by, kind, ...}``, against the topmost series that hides it."""
    series = _trace_series(trace)
    forces = np.concatenate([np.asarray(s["f_z_n"], dtype=np.float64) for _, s in series])
    tol_close = TRACE_CLOSE_OF_RANGE * float(np.ptp(forces))
    out = []
    for i, (low, a) in enumerate(series):
        for top, b in reversed(series[i + 1:]):      # the series drawn last covers it
            found = _overlap(a, b, tol_close, min_span_s)
            if found is not None:
                out.append({"hidden": low, "by": top, **found})
                break
    return out


def _series_label(name: str) -> str:
    return "the reference" if name == "reference" else _label(name)


def overlap_sentence(o: Mapping[str, Any]) -> str:
    """One overlap of :func:`trace_overlaps` in words."""
    low, top = _series_label(o["hidden"]), _series_label(o["by"])
    if o.get("kind") == "close":
        return (f"{low} lies within {o['within_n']:.2g} N of {top} on "
                f"{100 * o['share']:.0f} % of the samples, so it is hard to see under it")
    why = (f" ({top}'s residual is 0 there: it ran as plain DFC)"
           if o.get("residual_zero") else "")
    return (f"{low} is identical to {top} over {o['t0_s']:.2f}–{o['t1_s']:.2f} s{why}, "
            "so its trace is hidden under it")


def _legend_note(o: Mapping[str, Any] | None) -> str:
    if o is None:
        return ""
    top = _series_label(o["by"])
    if o.get("kind") == "close":
        return f" (under {top}: within {o['within_n']:.2g} N)"
    return f" (hidden under {top}, {o['t0_s']:.2f}–{o['t1_s']:.2f} s: identical)"


def plot_force_trace(path: str | Path, trace: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Force vs time of each controller in ``trace`` against the reference, and its error.

    ``trace`` holds ``t_s`` and ``f_ref_n`` (the reference) and, per controller,
    a dict with ``t_s`` and ``f_z_n`` (and optionally ``residual_m``); ``speed_mps``
    (optional) labels the title. A series hidden under another (identical over a span,
    or close: :func:`trace_overlaps`) says so in the legend. Returns those overlaps.
    """
    t_ref, f_ref = _trace_array(trace, "t_s"), _trace_array(trace, "f_ref_n")
    if t_ref.shape != f_ref.shape:
        raise VaicamError("force trace: t_s and f_ref_n have different lengths")
    ctrls = _controller_order([k for k, v in trace.items() if isinstance(v, Mapping)])
    if not ctrls:
        raise VaicamError("force trace: no controller traces (dicts with t_s and f_z_n)")
    for c in ctrls:
        if _trace_array(trace, c, "t_s").shape != _trace_array(trace, c, "f_z_n").shape:
            raise VaicamError(f"force trace: {c}/t_s and {c}/f_z_n have different lengths")
    overlaps = trace_overlaps(trace)
    hidden = {o["hidden"]: o for o in overlaps}
    fig, axes = _new_figure(1, nrows=2, width_in=10.0, height_in=6.0)
    top, bottom = axes[0][0], axes[1][0]
    top.plot(t_ref, f_ref, "k--", linewidth=1.2,
             label="reference" + _legend_note(hidden.get("reference")))
    for c in ctrls:
        t, f = _trace_array(trace, c, "t_s"), _trace_array(trace, c, "f_z_n")
        color = _COLORS.get(c, "tab:green")
        label = _label(c) + _legend_note(hidden.get(c))
        top.plot(t, f, color=color, linewidth=0.9, label=label)
        bottom.plot(t, f - np.interp(t, t_ref, f_ref), color=color, linewidth=0.9,
                    label=label)
    speed = float(trace.get("speed_mps", TRACE_SPEED_MPS))
    top.set_title(f"Force tracking on one test trajectory at {speed:.2f} m/s "
                  f"(cf. the paper's {PAPER_NAMES['fig_trace']})", fontsize=10)
    top.set_ylabel("normal force f_z [N]")
    bottom.set_ylabel("f_z − f_ref [N]")
    bottom.set_xlabel("time [s]")
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    _save_figure(fig, Path(path))
    return overlaps


# ----------------------------------------------------------------------- report

def _timing_table(timing_s: Mapping[str, float]) -> str:
    rows = [[name, _fmt(float(sec)), _hms(float(sec))] for name, sec in timing_s.items()]
    total = float(sum(float(v) for v in timing_s.values()))
    rows.append(["**total**", f"**{_fmt(total)}**", f"**{_hms(total)}**"])
    return _md_table(["stage", "wall time [s]", "h:mm:ss"], rows)


def _hms(seconds: float) -> str:
    whole = int(round(seconds))
    return f"{whole // 3600}:{whole % 3600 // 60:02d}:{whole % 60:02d}"


def _figure_links(out: Path, names: Sequence[tuple[str, str]]) -> str:
    return "".join(f"![{alt}]({name})\n\n" for name, alt in names if (out / name).is_file())


def safety_nets_markdown(config: Mapping[str, Any], control: Mapping[str, Any] | None) -> str:
    """The section of report.md that lists the safety nets beyond the paper (differences
    from the paper's method) and how often each acted in Experiment II."""
    sup = config.get("safety", {}).get("supervisor", {})
    gov = config.get("safety", {}).get("governor", True)
    lines = [
        "## Differences from the paper: safety nets\n",
        "The paper's method runs unchanged; these nets sit around it "
        "(docs/design.md section 13) and act only outside nominal operation:\n",
        f"- force ceiling (governor, {'on' if gov else 'off'}): near the force limit the "
        "setpoint may not move further into the surface;",
        "- speed envelope and training-range checks: thresholds from each model's own "
        "training envelope (model.json), never from test lines;",
        f"- chatter detection (response `{sup.get('chatter_response', 'detect')}`; "
        "`detect` = report only, the paper's method);",
        f"- sensor tare over the first {sup.get('tare_s', 0.1)} s of each approach, "
        "bias detection on lift-off, and re-approach after a lift-off.\n"]
    nets = (control or {}).get("safety_nets")
    if nets:
        lines += ["| controller | episodes | governor periods | beyond speed envelope "
                  "periods | chatter periods (held at 0) | episodes with lift-off / "
                  "bias / tare applied |", "|---|---|---|---|---|---|"]
        for c, n in nets.items():
            lines.append(
                f"| {_label(c)} | {n.get('episodes', 0)} | {n.get('governor_steps', 0)} | "
                f"{n.get('speed_beyond_steps', 0)} | {n.get('chatter_steps', 0)} "
                f"({n.get('chatter_fallback_steps', 0)}) | {n.get('episodes_lift_off', 0)} / "
                f"{n.get('episodes_force_bias', 0)} / {n.get('episodes_tare_applied', 0)} |")
    return "\n".join(lines) + "\n"


def _ma_part(out: Path, ma: Mapping[str, Any] | None, figures: bool = True) -> str:
    if ma is None:
        return "Not run.\n"
    return (_ma_caption(ma) + ma_table_markdown(ma) + "\n"
            + (_figure_links(out, [("fig_ma_rmse_vs_speed.png", "MA RMSE vs speed")])
               if figures else ""))


def _control_part(out: Path, control: Mapping[str, Any] | None, figures: bool = True) -> str:
    if control is None:
        return "Not run.\n"
    trace_fig = f"fig_force_tracking_{TRACE_SPEED_MPS:.2f}.png"
    notes = [overlap_sentence(o) for o in control.get("trace_overlaps") or ()]
    note = (f"In `{trace_fig}`: " + "; ".join(notes) + ".\n\n"
            if figures and notes and (out / trace_fig).is_file() else "")
    return (control_caption(control) + control_table_markdown(control) + "\n"
            + (_figure_links(out, [("fig_control_rmse_vs_speed.png", "control RMSE vs speed"),
                                   (trace_fig, "force tracking at 0.20 m/s")])
               if figures else "") + note)


def _short_commit(prov: Mapping[str, Any]) -> str:
    git = prov.get("git") or {}
    commit = str(git.get("commit", "unknown"))
    if commit == "unknown":
        return "unknown"
    return f"`{commit[:12]}`" + (" (dirty)" if git.get("dirty") is True else "")


def write_report(out_dir: str | Path, profile: str, ma: Mapping[str, Any] | None,
                 control: Mapping[str, Any] | None, timing_s: Mapping[str, float],
                 config: Mapping[str, Any], extra_sections: Sequence[str] | None = None,
                 variants: Mapping[str, Mapping[str, Any]] | None = None,
                 data_variant: str | None = None,
                 provenance: Mapping[str, Any] | None = None) -> None:
    """Write ``report.md`` and ``results.json`` for a finished run.

    Args:
        out_dir: The run's output folder (where the tables and figures are).
        profile: Run profile (``paper``, ``quick`` ...).
        ma: The dict returned by :func:`write_ma_outputs` (None: not run).
        control: The dict returned by :func:`write_control_outputs` (None: not run).
        timing_s: Stage name -> wall time [s], in run order.
        config: The resolved configuration tree (``vaicam.config.to_dict``).
        extra_sections: Markdown sections appended before the configuration.
        variants: Other training-data variants' results, ``{name: {"ma": ..., "control":
            ...}}`` (their tables and figures in ``out_dir/<name>/``), shown side by side.
        data_variant: The main run's training-data variant.
        provenance: :func:`vaicam.provenance.collect` of the run (None: collected now,
            without a start time).
    """
    from vaicam.experiments.report_text import (
        differences_section,
        headline_section,
        profile_caveat,
        variants_section,
    )
    from vaicam.provenance import collect as collect_provenance
    from vaicam.provenance import markdown as provenance_markdown

    prov = dict(provenance) if provenance is not None else collect_provenance()

    out = Path(out_dir)
    variant = data_variant or (ma or {}).get("data_variant") or "paper"
    created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    parts = [f"# VAICAM reproduction report\n\n"
             f"vaicam {__version__} · commit {_short_commit(prov)} · profile `{profile}` · "
             f"{created}\n\n"
             + variant_line(variant) + " Absolute RMSEs depend on the simulator (the paper "
             "used Gazebo, this run MuJoCo); compare the ratios η and the shapes of the "
             "curves.\n"]
    caveat = profile_caveat(profile, ma, control)
    if caveat:
        parts.append(caveat)
    parts += [headline_section(ma, control, config),
             differences_section(config, control, variant)]
    parts.append("## Experiment I: model approximators (the paper's "
                 f"{PAPER_NAMES['table_ma']} and {PAPER_NAMES['fig_ma']})\n")
    parts.append(_ma_part(out, ma))
    parts.append("## Experiment II: force control (the paper's "
                 f"{PAPER_NAMES['table_control']}, {PAPER_NAMES['fig_control']} and "
                 f"{PAPER_NAMES['fig_trace']})\n")
    parts.append(_control_part(out, control))
    parts.append(safety_nets_markdown(config, control))
    if variants and ma is not None and control is not None:
        parts.append(variants_section(variant, ma, control, variants))
        for name, r in variants.items():
            parts.append(f"### Variant `{name}`: Experiment I\n\n" + _ma_part(out, r["ma"],
                                                                             False)
                         + f"![{name} MA]({name}/ma/fig_ma_rmse_vs_speed.png)\n")
            parts.append(f"### Variant `{name}`: Experiment II\n\n"
                         + _control_part(out, r["control"], False)
                         + f"![{name} control]({name}/control/fig_control_rmse_vs_speed.png)\n")
    parts.append("## Wall time per stage\n\n" + _timing_table(timing_s))
    parts.append(provenance_markdown(prov))
    parts += [section.rstrip("\n") + "\n" for section in (extra_sections or [])]
    config_json = json.dumps(config, indent=2, allow_nan=False)
    parts.append("## Configuration\n\n<details>\n<summary>Resolved configuration "
                 "(config.json)</summary>\n\n```json\n" + config_json + "\n```\n\n</details>\n")
    atomic_write_text(out / "report.md", "\n".join(parts))
    atomic_write_json(out / "results.json",
                      {"profile": profile, "data_variant": variant,
                       "plant_hardware": (config.get("plant") or {}).get("hardware", "ideal"),
                       "ma": ma,
                       "control": control, "variants": dict(variants or {}),
                       "timing_s": {k: float(v) for k, v in timing_s.items()},
                       "provenance": prov})
