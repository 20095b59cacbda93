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
from vaicam.experiments.palette import (
    BUILTIN,
    LABELS,
    Style,
    label_of_controller,
    labels_of,
    styles,
)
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
TABLE_ORDER = ("dfc", "dfc_tuned", "oracle", "vaicam", "oracle_safe", "vaicam_safe")
#: The controller η is taken against when none is named (if it was run).
ETA_REFERENCE = "vaicam"
#: ``data_variant`` of results whose controllers use no learned model.
NO_MODEL = "none"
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


def _label(name: str, labels: Mapping[str, str] | None = None) -> str:
    """The table name of a controller (:func:`vaicam.experiments.palette.label_of_controller`;
    ``labels``: the names stored with a run's results)."""
    return label_of_controller(name, labels)


def n_phrase(n_traj: Mapping[str, Sequence[int | None]] | None) -> str:
    """What one point of a figure is: ``n = 1 line per speed`` (no spread to show) or
    ``mean ± std over n = 10 lines per speed`` (a range where the cells differ)."""
    counts = sorted({int(v) for vals in (n_traj or {}).values() for v in vals or ()
                     if v is not None and v > 0})
    if not counts:
        return "mean ± std per speed"
    if counts == [1]:
        return "n = 1 line per speed (no spread)"
    n = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}–{counts[-1]}"
    return f"mean ± std over n = {n} lines per speed"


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


def _plot_band(ax: Any, speeds: Sequence[float], mean: Sequence[float],
               std: Sequence[float] | None, label: str, style: Style, log: bool,
               halo: int = 0) -> None:
    """A mean curve and, where ``std`` is given, its ±std band. ``halo`` > 0: the curve
    lies under that many others drawn later; a pale ring beneath it keeps it in sight."""
    x, m = (np.asarray(v, dtype=np.float64) for v in (speeds, mean))
    if halo:
        _halo(ax, x, m, style.color, halo)
    ax.plot(x, m, label=label, markersize=4.5, zorder=3, **style.kw())
    if std is not None:
        s = np.asarray(std, dtype=np.float64)
        lower = m - s
        if log:  # a band that reaches 0 cannot be drawn on a log axis: clip it
            lower = np.maximum(lower, m / 10.0)
        ax.fill_between(x, lower, m + s, color=style.color, alpha=0.15, linewidth=0)


#: Two curves of a speed figure closer than this share of the panel's range at every
#: speed are drawn on top of each other.
CURVE_CLOSE_OF_RANGE = 0.01


def curve_overlaps(series: Sequence[tuple[str, Sequence[float | None]]],
                   close_of_range: float = CURVE_CLOSE_OF_RANGE) -> list[dict[str, Any]]:
    """Which curves of a per-speed figure hide under one drawn later (``series`` in drawing
    order): ``identical`` (equal to 1e-9 relative at every speed) or ``close`` (within
    ``close_of_range`` of the panel's range, ``within_n``, at every speed). One entry per
    hidden curve, ``{hidden, by, kind, within_n, covered_by}``: ``by`` the curve that hides
    it best (identical before close, then the smallest gap; ties: the one drawn last),
    ``covered_by`` every later curve that hides it."""
    arrs = [(n, np.array([math.nan if v is None else v for v in vals], dtype=np.float64))
            for n, vals in series]
    finite = np.concatenate([a[np.isfinite(a)] for _, a in arrs]) if arrs else np.zeros(0)
    span = float(np.ptp(finite)) if finite.size else 0.0
    tol = close_of_range * span
    out = []
    for i, (low, a) in enumerate(arrs):
        found = []
        for top, b in reversed(arrs[i + 1:]):
            both = np.isfinite(a) & np.isfinite(b)
            if not both.any() or not np.array_equal(np.isfinite(a), np.isfinite(b)):
                continue
            gap = float(np.max(np.abs(a[both] - b[both])))
            scale = float(np.max(np.abs(b[both]))) or 1.0
            if gap <= 1e-9 * scale:
                found.append({"hidden": low, "by": top, "kind": "identical", "within_n": gap})
            elif gap <= tol:
                found.append({"hidden": low, "by": top, "kind": "close", "within_n": gap})
        if found:
            best = min(found, key=lambda o: (o["kind"] != "identical", o["within_n"]))
            out.append({**best, "covered_by": [o["by"] for o in found]})
    return out


def _and(names: Sequence[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def curve_overlap_sentence(overlaps: Sequence[Mapping[str, Any]],
                           labels: Mapping[str, str] | None = None) -> str:
    """The overlaps of :func:`curve_overlaps` in one sentence (curves hidden under the
    same one grouped); empty without overlaps."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for o in overlaps:
        groups.setdefault((o["by"], o["kind"]), []).append(o)
    parts = []
    for (by, kind), os_ in groups.items():
        low = _and([_label(o["hidden"], labels) for o in os_])
        top = _label(by, labels)
        if kind == "identical":
            verb = "has" if len(os_) == 1 else "have"
            parts.append(f"{low} {verb} the same RMSE as {top} at every speed (hidden under it)")
        else:
            gap = max(o["within_n"] for o in os_)
            verb = "lies" if len(os_) == 1 else "lie"
            parts.append(f"{low} {verb} within {gap:.2g} N of {top} at every speed (hard to "
                         "see under it)")
    return "; ".join(parts) + ("; a hidden curve is drawn with a pale halo" if parts else "")


def halo_depths(overlaps: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """How many curves lie above each hidden one (``a`` under ``b`` and ``c``, ``b`` under
    ``c``: a 2, b 1): its halo is drawn wider the deeper it lies, so every curve of a
    stack shows a ring."""
    return {o["hidden"]: len(o.get("covered_by") or [o["by"]]) for o in overlaps}


def _halo(ax: Any, x: Any, y: Any, color: str, depth: int) -> None:
    ax.plot(x, y, color=color, linewidth=2.0 + 2.5 * min(depth, 4), alpha=0.45,
            zorder=2 - 0.1 * depth, solid_capstyle="round")


def legend_below(fig: Any, axes: Sequence[Any], ncol: int | None = None,
                 extra: Sequence[tuple[Any, str]] = ()) -> Any:
    """One legend for ``axes`` below the figure (outside every axes), with ``extra``
    ``(handle, label)`` entries after theirs; duplicate labels once."""
    handles, names = [], []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in names and not lab.startswith("_"):
                handles.append(h)
                names.append(lab)
    for h, lab in extra:
        handles.append(h)
        names.append(lab)
    if not handles:
        return None
    longest = max(len(n) for n in names)
    ncol = ncol or max(1, min(len(names), 4 if longest < 30 else 3 if longest < 45 else
                              2 if longest < 75 else 1))
    rows = -(-len(names) // ncol)
    fig.set_figheight(fig.get_figheight() + 0.19 * rows + 0.1)   # the axes keep their size
    return fig.legend(handles, names, loc="outside lower center", ncol=ncol, fontsize=8,
                      frameon=False)


def _curve_note(o: Mapping[str, Any] | None, labels: Mapping[str, str] | None) -> str:
    if o is None:
        return ""
    top = _label(o["by"], labels)
    if o["kind"] == "identical":
        return f" (= {top}: hidden under it)"
    return f" (within {o['within_n']:.2g} N of {top}: under it)"


# ----------------------------------------------------------------- Experiment I

def _slope_cell(ma: Mapping[str, Any], key: str, i: int) -> str:
    values = ma.get(f"slope_{key}_n_per_mm")
    return _DASH if not values or values[i] is None else f"{values[i]:.3g}"


def variant_line(data_variant: str | None) -> str:
    """The sentence every table and figure carries about its training data."""
    from vaicam.data.protocols import DATA_VARIANTS

    if data_variant is None:
        return "Training-data variant: not recorded."
    if data_variant == NO_MODEL:
        return "No controller here uses a learned model: no training data."
    row = DATA_VARIANTS.get(data_variant)
    what = f", {row.summary}" if row is not None else ""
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
    models' and persistence's next-force RMSE, η, and the one-step action slopes (the
    persistence and slope columns only where they were measured)."""
    pers = ma.get("rmse_persistence_n")
    slopes = "slope_plant_n_per_mm" in ma
    header = ["Velocity [m/s]", "SMA RMSE [N]", "DMA RMSE [N]", "η",
              *(["persistence [N]"] if pers else []),
              *(["slope SMA [N/mm]", "slope DMA [N/mm]", "slope plant [N/mm]"] if slopes
                else []),
              "paper SMA [N]", "paper DMA [N]", "paper η"]

    def n(key: str, i: int) -> int | None:
        return _n_at(ma.get("n_traj"), key, i)

    rows = []
    for i, v in enumerate(ma["speeds_mps"]):
        rows.append([
            _fmt(v), _fmt_mean_std(ma["rmse_sma_n"][i], ma["std_sma_n"][i], n("sma", i)),
            _fmt_mean_std(ma["rmse_dma_n"][i], ma["std_dma_n"][i], n("dma", i)),
            _fmt(ma["eta"][i]),
            *([_fmt_mean_std(pers[i], ma["std_persistence_n"][i], n("dma", i))] if pers
              else []),
            *((_slope_cell(ma, k, i) for k in ("sma", "dma", "plant")) if slopes else ()),
            *(_fmt_paper(_paper_value(v, PAPER_MA[k])) for k in ("rmse_sma_n", "rmse_dma_n",
                                                                   "eta")),
        ])
    return _md_table(header, rows)


def _per_speed(counts: Sequence[int]) -> str:
    values = sorted(set(counts))
    return str(values[0]) if len(values) == 1 else ", ".join(str(c) for c in counts)


def _ma_caption(ma: Mapping[str, Any], caveat: bool = True) -> str:
    n = ma.get("n_slope_states")
    slope = ("" if not n else
             f" Slopes: one-step `d f / d z_cmd` by central differences of ±"
             f"{1000 * ma['slope_delta_m']:g} mm at {sum(n)} states probed every "
             f"{ma.get('slope_probe_every', '?')} ms on re-simulated DFC test lines "
             f"({_per_speed(ma['slope_lines'])} per speed); the plant's "
             "from copies of the simulator stepped one period.")
    head = ""
    if caveat and ma.get("profile") not in (None, "paper"):
        from vaicam.experiments.report_text import profile_caveat

        head = profile_caveat(ma["profile"], ma, None) + "\n"
    return (head + "Average next-force RMSE of the static (SMA) and dynamic (DMA) model "
            f"approximators across trajectories: {n_phrase(ma.get('n_traj'))}. η = SMA / "
            "DMA; persistence = "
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
                     profile: str | None = None,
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
        profile: The test set's profile (not ``paper``: the table carries the smoke-test
            caveat).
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
          "profile": profile, "plant_hardware": plant_hardware}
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


def _variant_phrase(variant: str | None) -> str:
    if variant == NO_MODEL:
        return "no learned model"
    return f"data variant {variant}" if variant else "data variant not recorded"


def ma_figure(ma: Mapping[str, Any]) -> Any:
    """The Experiment I figure: ours and the paper's RMSEs on one shared log y-axis (two
    panels, ``sharey``), so a 10x difference in level is seen as one; the slopes beside."""
    # Log y: the models are judged by their ratio, and a ratio is a distance on a log axis.
    has_slope = "slope_plant_n_per_mm" in ma
    fig, axes = _new_figure(3 if has_slope else 2, width_in=17.0 if has_slope else 12.0,
                            height_in=4.4)
    ours, paper = axes[0][0], axes[0][1]
    paper.sharey(ours)
    n = n_phrase(ma.get("n_traj"))
    one = n.startswith("n = 1")
    for key in ("sma", "dma"):
        _plot_band(ours, ma["speeds_mps"], ma[f"rmse_{key}_n"],
                   None if one else ma[f"std_{key}_n"], _label(key), BUILTIN[key], log=True)
        paper.plot(PAPER_MA["speeds_mps"], PAPER_MA[f"rmse_{key}_n"], "s--", markersize=4,
                   color=BUILTIN[key].color, label=f"{_label(key)}, paper")
    if "rmse_persistence_n" in ma:
        ours.plot(ma["speeds_mps"], ma["rmse_persistence_n"], "k:", label="persistence")
    variant = _variant_phrase(ma.get("data_variant"))
    _style_axes(ours, f"This run (MuJoCo, {variant})\n{n}", "next-force RMSE [N]", log=True)
    _style_axes(paper, f"Paper (Gazebo), {PAPER_NAMES['table_ma']} / {PAPER_NAMES['fig_ma']}"
                "\n(same y-axis)", "next-force RMSE [N]", log=True)
    if has_slope:
        ax = axes[0][2]
        for key in ("sma", "dma"):
            ax.plot(ma["speeds_mps"], ma[f"slope_{key}_n_per_mm"], markersize=4,
                    label=_label(key), **BUILTIN[key].kw())
        ax.plot(ma["speeds_mps"], ma["slope_plant_n_per_mm"], "k^--", markersize=4,
                label="plant")
        _style_axes(ax, f"One-step action slope\n({variant}; mean per speed)",
                    "d f / d z_cmd [N/mm]", log=False)
    legend_below(fig, [ax for row in axes for ax in row])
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


# ---------------------------------------------------------------- Experiment II

def _controller_order(names: Sequence[str]) -> list[str]:
    order = [c for c in TABLE_ORDER if c in names]
    return order + [c for c in names if c not in order]


def _eta_columns(control: Mapping[str, Any]) -> list[tuple[str, str]]:
    """``(controller, header)`` of the improvement factors in ``control``: η X = RMSE X /
    RMSE of the reference (``eta_reference``), one per other controller."""
    eta = _eta_table(control)
    labels = control.get("labels")
    return [(c, f"η {_label(c, labels)}") for c in eta]


def _eta_table(control: Mapping[str, Any]) -> dict[str, list[float | None]]:
    """``{controller: η per speed}``; results written before ``eta`` was a table have the
    three fixed ratios to VAICAM."""
    if "eta" in control:
        return dict(control["eta"])
    old = {"dfc": "eta_dfc", "dfc_tuned": "eta_dfc_tuned", "oracle": "eta_oracle"}
    return {c: control[k] for c, k in old.items() if k in control and c in control["rmse_n"]}


def _eta_reference_of(control: Mapping[str, Any]) -> str | None:
    if "eta_reference" in control:
        return control["eta_reference"]
    return ETA_REFERENCE if ETA_REFERENCE in control["rmse_n"] else None


def _paper_columns(control: Mapping[str, Any], ctrls: Sequence[str]
                   ) -> tuple[list[str], list[str]]:
    """The paper's controllers that were run, and its η columns that mean the same here
    (ratios to VAICAM, with DFC (paper) / ORACLE run)."""
    paper = [c for c in PAPER_CONTROLLERS if c in ctrls]
    etas = ([k for k, c in (("eta_dfc", "dfc"), ("eta_oracle", "oracle")) if c in ctrls]
            if _eta_reference_of(control) == ETA_REFERENCE else [])
    return paper, etas


_PAPER_ETA_HEADER = {"eta_dfc": "paper η DFC", "eta_oracle": "paper η ORACLE"}


def _count_cells(control: Mapping[str, Any], ctrls: Sequence[str], i: int) -> list[str]:
    from vaicam.experiments.cells import counts_note, n_note

    counts = control.get("counts")
    if not counts:
        return []
    labels = control.get("labels")
    cells = {_label(c, labels): {k: counts[c][k][i] for k in counts[c]} for c in ctrls
             if c in counts}
    return [n_note(cells), counts_note(cells)]


def control_table_markdown(control: Mapping[str, Any]) -> str:
    """Experiment II table (paper layout, the paper's figures beside ours): the controllers
    that were run; η of each against the reference; per row the episodes in each mean and
    those that ended early or lost contact; the paper's columns of the controllers run. On
    the ``fci`` plant the true-force RMSE leads (:func:`_true_first_table`)."""
    if control.get("plant_hardware") == "fci" and control.get("rmse_true_n"):
        return _true_first_table(control)
    ctrls = _controller_order(list(control["rmse_n"]))
    labels = control.get("labels")
    etas = _eta_columns(control)
    eta = _eta_table(control)
    paper, paper_etas = _paper_columns(control, ctrls)
    header = ["Velocity [m/s]", *(f"{_label(c, labels)} [N]" for c in ctrls),
              *(h for _, h in etas)]
    if control.get("counts"):
        header += ["n per cell", "ended early / lost contact"]
    header += [*(f"paper {_label(c)} [N]" for c in paper),
               *(_PAPER_ETA_HEADER[k] for k in paper_etas)]
    rows = []
    for i, v in enumerate(control["speeds_mps"]):
        cells = [_fmt(v)]
        for c in ctrls:
            cells.append(_fmt_mean_std(control["rmse_n"][c][i], control["std_n"][c][i],
                                       _n_at(control.get("n_traj"), c, i)))
        cells += [_fmt(eta[c][i]) for c, _ in etas]
        cells += _count_cells(control, ctrls, i)
        cells += [_fmt_paper(_paper_value(v, PAPER_CONTROL["rmse_n"][c])) for c in paper]
        cells += [_fmt_paper(_paper_value(v, PAPER_CONTROL[k])) for k in paper_etas]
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
    labels = control.get("labels")
    holds = control.get("sensor_hold_steps", {})
    header = ["Velocity [m/s]", *(f"{_label(c, labels)} true [N]" for c in ctrls if c in true)]
    rows = [[_fmt(v), *(_fmt(true[c][i]) for c in ctrls if c in true)]
            for i, v in enumerate(control["speeds_mps"])]
    note = ", ".join(f"{_label(c, labels)} {holds.get(c, 0)}" for c in ctrls if c in true)
    return ("\nRMSE against the true contact force (the same window; sensor holds, "
            f"periods: {note}):\n\n" + _md_table(header, rows))


def supervision_part(control: Mapping[str, Any]) -> str:
    """The supervised controllers of Experiment II: the acceptance ratio against their
    fallback DFC, the fallback share and the per-check counts per speed (empty when no
    supervised controller ran)."""
    from vaicam.experiments.supervision import supervision_markdown

    if not control.get("acceptance"):
        return ""
    return supervision_markdown(control["speeds_mps"], control["acceptance"],
                                control.get("faults_detected", {}),
                                control.get("fallback_fraction_per_speed", {}),
                                {c: _label(c, control.get("labels")) for c in control["rmse_n"]})


def control_caption(control: Mapping[str, Any], caveat: bool = True) -> str:
    """What the Experiment II table shows, in words (both DFCs, η and its reference, the
    rule, the variant); ``caveat``: the smoke-test warning of a test set that is not the
    paper profile's (the report has its own at the top)."""
    from vaicam.experiments.cells import EARLY_RULE
    from vaicam.experiments.report_text import profile_caveat

    labels = control.get("labels")
    names = control["rmse_n"]
    bits = []
    if "dfc" in names:
        bits.append("DFC (paper) = the paper's DFC with the paper's gains")
    if "dfc_tuned" in names:
        bits.append("DFC tuned = the same PI law with gains from `vaicam tune-dfc` on the "
                    "DMA training plans (never a test line)")
    if any(c in names for c in ("oracle_safe", "vaicam_safe")):
        bits.append("ORACLE and VAICAM = the paper's controllers as the paper runs them, "
                    "without a supervisor; (supervised) = the same with vaicam's safety "
                    "supervisor (`oracle_safe`, `vaicam_safe`)")
    ref = _eta_reference_of(control)
    if ref is not None and _eta_table(control):
        r = _label(ref, labels)
        bits.append(f"η X = RMSE X / RMSE {r} (the reference), η > 1 favours {r}")
    elif len(names) > 1:
        bits.append("no η: it needs a reference controller that was run (VAICAM by default; "
                    "`--eta-reference NAME` names another)")
    head = ""
    if caveat and control.get("profile") not in (None, "paper"):
        head = profile_caveat(control["profile"], None, control) + "\n"
    return (head + "Average force-tracking RMSE across trajectories: "
            f"{n_phrase(control.get('n_traj'))}. " + "".join(f"{b}. " for b in bits)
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
                          eta_reference: str | None = None,
                          profile: str | None = None,
                          labels: Mapping[str, str] | None = None,
                          plant_hardware: str = "ideal",
                          rmse_true_n: Mapping[str, Sequence[float | None]] | None = None,
                          ) -> dict[str, Any]:
    """Write the Experiment II outputs: ``table_control.csv/.md``, figures, ``control.json``.

    Args:
        out_dir: Output folder (created if needed).
        speeds: Tangential speeds [m/s], one per group.
        rmse_per_traj: Controller name (``dfc``, ``dfc_tuned``, ``oracle``, ``vaicam``,
            a plug-in ...) -> per speed, the force-tracking RMSE [N] of each trajectory
            in the mean (:mod:`vaicam.experiments.cells`: early-ended episodes included).
        trace: Optional force trace of one trajectory (at 0.2 m/s): ``t_s`` and
            ``f_ref_n`` of the reference, and per controller a dict with ``t_s`` and
            ``f_z_n``, e.g. ``trace["vaicam"]["f_z_n"]``; drawn as
            ``fig_force_tracking_0.20.png``.
        counts: Optional, per controller, per-speed lists ``ended_early``,
            ``lost_contact``, ``no_window`` and ``n`` (the cell rule's counts).
        data_variant: The models' training-data variant (the label every table carries;
            :data:`NO_MODEL` when no controller uses a learned model).
        eta_reference: The controller η is taken against (default: VAICAM when it was
            run; without one, no η).
        profile: The test set's profile (not ``paper``: the table carries the smoke-test
            caveat).
        labels: Names of the controllers in tables and figures (default: the built-ins'
            and each plug-in's own label).
        plant_hardware: The plant profile (``plant.hardware``): named in the caption; on
            ``fci`` the table leads with ``rmse_true_n`` (per controller, per speed: the
            mean RMSE against the true contact force).

    Returns:
        The ``control.json`` dict: ``speeds_mps``, ``rmse_n`` and ``std_n``
        ({controller: list per speed}), ``eta_reference`` and ``eta`` ({controller:
        RMSE / RMSE of the reference per speed}, every controller but the reference;
        None where one is missing); with VAICAM as the reference also ``eta_dfc``,
        ``eta_oracle`` and (with a ``dfc_tuned``) ``eta_dfc_tuned``; ``n_traj``,
        ``counts``, ``data_variant``, ``profile``, ``labels``, ``rmse_overlaps``.
    """
    out = Path(out_dir)
    speeds = _check_speeds(speeds)
    if not rmse_per_traj:
        raise VaicamError("write_control_outputs: no controller results given")
    ctrls = _controller_order(list(rmse_per_traj))
    if eta_reference is not None and eta_reference not in ctrls:
        raise VaicamError(f"η reference {eta_reference!r} is not one of the controllers run "
                          f"({', '.join(ctrls)})")
    ref = eta_reference or (ETA_REFERENCE if ETA_REFERENCE in ctrls else None)
    stats = {c: _stats(_label(c, labels), speeds, rmse_per_traj[c],
                       allow_empty=counts is not None) for c in ctrls}
    rmse = {c: stats[c][0] for c in ctrls}
    none = [None] * len(speeds)

    def eta(c: str) -> list[float | None]:
        return [_ratio(a, b) for a, b in zip(rmse.get(c, none), rmse[ref], strict=True)]

    control = {"speeds_mps": speeds, "rmse_n": rmse, "std_n": {c: stats[c][1] for c in ctrls},
               "eta_reference": ref,
               "eta": {c: eta(c) for c in ctrls if c != ref} if ref is not None else {}}
    if ref == ETA_REFERENCE:               # the paper's three ratios, under their own keys
        control["eta_dfc"], control["eta_oracle"] = eta("dfc"), eta("oracle")
        if "dfc_tuned" in rmse:
            control["eta_dfc_tuned"] = eta("dfc_tuned")
    control.update({"n_traj": {c: stats[c][2] for c in ctrls}, "data_variant": data_variant,
                    "profile": profile, "labels": labels_of(ctrls, labels),
                    "plant_hardware": plant_hardware})
    if rmse_true_n is not None:
        control["rmse_true_n"] = {c: list(rmse_true_n[c]) for c in ctrls if c in rmse_true_n}
    if counts is not None:
        control["counts"] = {c: {k: list(v) for k, v in counts[c].items()} for c in ctrls
                             if c in counts}
    _write_control_csv(out / "table_control.csv", control, ctrls)
    atomic_write_text(out / "table_control.md",
                      control_caption(control) + control_table_markdown(control))
    control["rmse_overlaps"] = _plot_control(out / "fig_control_rmse_vs_speed.png", control,
                                             ctrls)
    if trace is not None:
        control["trace_overlaps"] = plot_force_trace(
            out / f"fig_force_tracking_{TRACE_SPEED_MPS:.2f}.png", trace,
            labels=control["labels"])
    atomic_write_json(out / "control.json", control)
    return control


def _write_control_csv(path: Path, control: Mapping[str, Any], ctrls: Sequence[str]) -> None:
    eta = _eta_table(control)
    counts = control.get("counts") or {}
    paper, paper_etas = _paper_columns(control, ctrls)
    header = ["speed_mps"]
    for c in ctrls:
        header += [f"rmse_{c}_n", f"std_{c}_n", f"n_traj_{c}"]
        if c in counts:
            header += [f"ended_early_{c}", f"lost_contact_{c}"]
    header += [*(f"eta_{c}" for c in eta), "eta_reference",
               *(f"paper_rmse_{c}_n" for c in paper), *(f"paper_{k}" for k in paper_etas),
               "data_variant"]
    rows = []
    for i, v in enumerate(control["speeds_mps"]):
        row: list[Any] = [v]
        for c in ctrls:
            row += [control["rmse_n"][c][i], control["std_n"][c][i], control["n_traj"][c][i]]
            if c in counts:
                row += [counts[c]["ended_early"][i], counts[c]["lost_contact"][i]]
        row += [eta[c][i] for c in eta]
        row.append(_eta_reference_of(control))
        row += [_paper_value(v, PAPER_CONTROL["rmse_n"][c]) for c in paper]
        row += [_paper_value(v, PAPER_CONTROL[k]) for k in paper_etas]
        rows.append([*row, control.get("data_variant")])
    _write_csv(path, header, rows)


def control_figure(control: Mapping[str, Any], ctrls: Sequence[str]) -> Any:
    """The Experiment II figure: ours and the paper's RMSEs in two panels on one shared
    y-axis (``sharey``), so the levels compare at a glance; a curve hidden under another
    (:func:`curve_overlaps`) is drawn with a halo and says so in the legend. The overlaps
    are on ``fig.vaicam_overlaps``."""
    # Linear y: the controllers' RMSEs lie within a factor of ~3 of each other, except
    # the tuned DFC (near the noise floor), which a linear axis shows near 0 as it is.
    fig, axes = _new_figure(2, width_in=12.5, height_in=4.4)
    ours, paper = axes[0]
    paper.sharey(ours)
    labels = labels_of(ctrls, control.get("labels"))
    style = styles(ctrls)
    means = {c: [math.nan if x is None else x for x in control["rmse_n"][c]] for c in ctrls}
    overlaps = curve_overlaps([(c, means[c]) for c in ctrls])
    hidden = {o["hidden"]: o for o in overlaps}
    depth = halo_depths(overlaps)
    n = n_phrase(control.get("n_traj"))
    one = n.startswith("n = 1")
    for c in ctrls:
        std = None if one else [math.nan if x is None else x for x in control["std_n"][c]]
        _plot_band(ours, control["speeds_mps"], means[c], std,
                   labels[c] + _curve_note(hidden.get(c), labels), style[c], log=False,
                   halo=depth.get(c, 0))
    for c in PAPER_CONTROLLERS:
        paper.plot(PAPER_CONTROL["speeds_mps"], PAPER_CONTROL["rmse_n"][c], "s--",
                   markersize=4, color=BUILTIN[c].color, label=f"{LABELS[c]}, paper")
    variant = _variant_phrase(control.get("data_variant"))
    _style_axes(ours, f"This run (MuJoCo, {variant})\n{n}", "force-tracking RMSE [N]",
                log=False)
    _style_axes(paper, f"Paper (Gazebo), {PAPER_NAMES['table_control']} / "
                f"{PAPER_NAMES['fig_control']}\n(same y-axis)", "force-tracking RMSE [N]",
                log=False)
    ours.set_ylim(bottom=0.0)
    legend_below(fig, [ours, paper])
    fig.vaicam_overlaps = overlaps
    return fig


def _plot_control(path: Path, control: Mapping[str, Any], ctrls: Sequence[str]
                  ) -> list[dict[str, Any]]:
    fig = control_figure(control, ctrls)
    _save_figure(fig, path)
    return fig.vaicam_overlaps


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
    ``{hidden, by, kind, ...}``, against the series drawn later that hides it best (the
    longest identical span, else the largest close share; ties: the one drawn last)."""
    series = _trace_series(trace)
    forces = np.concatenate([np.asarray(s["f_z_n"], dtype=np.float64) for _, s in series])
    tol_close = TRACE_CLOSE_OF_RANGE * float(np.ptp(forces))
    out = []
    for i, (low, a) in enumerate(series):
        best, score, covered = None, None, []
        for top, b in reversed(series[i + 1:]):      # the series drawn last covers it
            found = _overlap(a, b, tol_close, min_span_s)
            if found is None:
                continue
            covered.append(top)
            rank = ((1, found["t1_s"] - found["t0_s"]) if found["kind"] == "identical"
                    else (0, found["share"]))
            if score is None or rank > score:
                best, score = {"hidden": low, "by": top, **found}, rank
        if best is not None:
            out.append({**best, "covered_by": covered})
    return out


def _series_label(name: str, labels: Mapping[str, str] | None = None) -> str:
    return "the reference" if name == "reference" else _label(name, labels)


def overlap_sentence(o: Mapping[str, Any], labels: Mapping[str, str] | None = None) -> str:
    """One overlap of :func:`trace_overlaps` in words."""
    low, top = _series_label(o["hidden"], labels), _series_label(o["by"], labels)
    if o.get("kind") == "close":
        return (f"{low} lies within {o['within_n']:.2g} N of {top} on "
                f"{100 * o['share']:.0f} % of the samples, so it is hard to see under it")
    why = (f" ({top}'s residual is 0 there: it ran as plain DFC)"
           if o.get("residual_zero") else "")
    return (f"{low} is identical to {top} over {o['t0_s']:.2f}–{o['t1_s']:.2f} s{why}, "
            "so its trace is hidden under it")


def _legend_note(o: Mapping[str, Any] | None, labels: Mapping[str, str] | None = None) -> str:
    if o is None:
        return ""
    top = _series_label(o["by"], labels)
    if o.get("kind") == "close":
        return f" (within {o['within_n']:.2g} N of {top}: under it)"
    return f" (= {top} over {o['t0_s']:.2f}–{o['t1_s']:.2f} s: hidden under it)"


def plot_force_trace(path: str | Path, trace: Mapping[str, Any],
                     labels: Mapping[str, str] | None = None,
                     title: str | None = None) -> list[dict[str, Any]]:
    """Write :func:`force_trace_figure` to ``path``; returns its overlaps."""
    fig = force_trace_figure(trace, labels, title)
    _save_figure(fig, Path(path))
    return fig.vaicam_overlaps


def force_trace_figure(trace: Mapping[str, Any], labels: Mapping[str, str] | None = None,
                       title: str | None = None) -> Any:
    """Force vs time of each controller in ``trace`` against the reference, and its error.

    ``trace`` holds ``t_s`` and ``f_ref_n`` (the reference) and, per controller,
    a dict with ``t_s`` and ``f_z_n`` (and optionally ``residual_m``); ``speed_mps``
    (optional) labels the title, unless ``title`` is given. A series hidden under another
    (identical over a span, or close: :func:`trace_overlaps`) is drawn with a halo and
    says so in the legend; the overlaps are on ``fig.vaicam_overlaps``.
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
    labels = labels_of(ctrls, labels)
    style = styles(ctrls)
    overlaps = trace_overlaps(trace)
    hidden = {o["hidden"]: o for o in overlaps}
    depth = halo_depths(overlaps)
    fig, axes = _new_figure(1, nrows=2, width_in=11.0, height_in=6.2)
    top, bottom = axes[0][0], axes[1][0]
    bottom.sharex(top)
    if "reference" in depth:
        _halo(top, t_ref, f_ref, "#000000", depth["reference"])
    top.plot(t_ref, f_ref, "k--", linewidth=1.2, zorder=3,
             label="reference" + _legend_note(hidden.get("reference"), labels))
    for c in ctrls:
        t, f = _trace_array(trace, c, "t_s"), _trace_array(trace, c, "f_z_n")
        st = style[c]
        label = labels[c] + _legend_note(hidden.get(c), labels)
        err = f - np.interp(t, t_ref, f_ref)
        for ax, y in ((top, f), (bottom, err)):
            if c in depth:
                _halo(ax, t, y, st.color, depth[c])
            ax.plot(t, y, color=st.color, linestyle=st.linestyle, linewidth=0.9, zorder=3,
                    label=label if ax is top else None)
    speed = float(trace.get("speed_mps", TRACE_SPEED_MPS))
    top.set_title(title or (f"Force tracking on one test trajectory at {speed:.2f} m/s "
                            f"(n = 1; cf. the paper's {PAPER_NAMES['fig_trace']})"),
                  fontsize=10)
    top.set_ylabel("normal force f_z [N]")
    bottom.set_ylabel("f_z − f_ref [N]")
    bottom.set_xlabel("time on the line [s]")
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
    legend_below(fig, [top])
    fig.vaicam_overlaps = overlaps
    return fig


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
                f"| {_label(c, (control or {}).get('labels'))} | {n.get('episodes', 0)} | {n.get('governor_steps', 0)} | "
                f"{n.get('speed_beyond_steps', 0)} | {n.get('chatter_steps', 0)} "
                f"({n.get('chatter_fallback_steps', 0)}) | {n.get('episodes_lift_off', 0)} / "
                f"{n.get('episodes_force_bias', 0)} / {n.get('episodes_tare_applied', 0)} |")
    return "\n".join(lines) + "\n"


def _ma_part(out: Path, ma: Mapping[str, Any] | None, figures: bool = True) -> str:
    if ma is None:
        return "Not run.\n"
    return (_ma_caption(ma, caveat=False) + ma_table_markdown(ma) + "\n"
            + (_figure_links(out, [("fig_ma_rmse_vs_speed.png", "MA RMSE vs speed")])
               if figures else ""))


def figure_notes(out: Path, control: Mapping[str, Any]) -> str:
    """The sentences under the Experiment II figures: which curve or trace is hidden."""
    labels = control.get("labels")
    trace_fig = f"fig_force_tracking_{TRACE_SPEED_MPS:.2f}.png"
    parts = []
    rmse = curve_overlap_sentence(control.get("rmse_overlaps") or (), labels)
    for fig, notes in (("fig_control_rmse_vs_speed.png", [rmse] if rmse else []),
                       (trace_fig, [overlap_sentence(o, labels)
                                    for o in control.get("trace_overlaps") or ()])):
        if notes and (out / fig).is_file():
            parts.append(f"In `{fig}`: " + "; ".join(notes) + ".\n\n")
    return "".join(parts)


def _control_part(out: Path, control: Mapping[str, Any] | None, figures: bool = True) -> str:
    if control is None:
        return "Not run.\n"
    trace_fig = f"fig_force_tracking_{TRACE_SPEED_MPS:.2f}.png"
    sup = supervision_part(control)
    return (control_caption(control, caveat=False) + control_table_markdown(control) + "\n"
            + (sup + "\n" if sup else "")
            + (_figure_links(out, [("fig_control_rmse_vs_speed.png", "control RMSE vs speed"),
                                   (trace_fig, "force tracking at 0.20 m/s")])
               + figure_notes(out, control) if figures else ""))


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
                 provenance: Mapping[str, Any] | None = None,
                 argmin: Mapping[str, Any] | None = None) -> None:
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
        argmin: the run's ``vaicam bench --argmin`` result (``argmin.json``) when it was
            measured on the run's models (the differences section quotes it).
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
             differences_section(config, control, variant, argmin)]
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
