"""``vaicam headline``: the README's headline table, generated from a finished run.

:func:`headline_markdown` turns a run's ``results.json`` (written by ``vaicam
reproduce``) into a Markdown block: Experiment II per speed -- the paper's figures
(its Table 4) beside ours for DFC (paper), ORACLE and VAICAM, and our tuned DFC (the
strongest baseline we know; not in the paper) -- a mean row, the win counts, and
Experiment I's η at the top speed. :func:`replace_block` puts the block between the
markers :data:`MARK_START` and :data:`MARK_END` of a README, atomically (a temporary
file, then a rename); nothing outside the markers changes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vaicam.errors import VaicamError
from vaicam.experiments.report import (
    PAPER_CONTROL,
    PAPER_MA,
    PAPER_NAMES,
    _paper_value,
)
from vaicam.io import atomic_write_text

MARK_START = "<!-- headline:start -->"
MARK_END = "<!-- headline:end -->"
#: The markers of each plant profile's block (``results.json``'s ``plant_hardware``).
MARKS = {"ideal": (MARK_START, MARK_END),
         "fci": ("<!-- headline-fci:start -->", "<!-- headline-fci:end -->")}
#: The controllers of the table: (key, header, in the paper).
COLUMNS = (("dfc", "DFC (paper)", True), ("dfc_tuned", "DFC tuned", False),
           ("oracle", "ORACLE", True), ("vaicam", "VAICAM", True),
           ("oracle_safe", "ORACLE (supervised)", False),
           ("vaicam_safe", "VAICAM (supervised)", False))
_DASH = "—"


def load_results(run_dir: str | Path) -> dict[str, Any]:
    """The ``results.json`` of a finished run, with its Experiment II (one-line errors)."""
    path = Path(run_dir) / "results.json"
    if not path.is_file():
        raise VaicamError(f"{run_dir}: no results.json; give the folder of a finished "
                          "'vaicam reproduce' run (e.g. results/paper)")
    try:
        results = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise VaicamError(f"{path}: not a readable results.json ({exc})") from None
    control = results.get("control") if isinstance(results, dict) else None
    if not isinstance(control, dict) or not isinstance(control.get("rmse_n"), dict):
        raise VaicamError(f"{path}: has no Experiment II results (control.rmse_n)")
    return results


def _f(x: float | None) -> str:
    return _DASH if x is None or not math.isfinite(x) else f"{x:.3g}"


def _mean(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def _wins(base: Sequence[float | None], learned: Sequence[float | None]) -> str:
    pairs = [(b, v) for b, v in zip(base, learned, strict=True) if b is not None and v is not None]
    return f"{sum(v < b for b, v in pairs)}/{len(pairs)}"


def _columns(control: Mapping[str, Any]) -> list[tuple[str, str, bool]]:
    return [c for c in COLUMNS if c[0] in control["rmse_n"]]


def _rows(control: Mapping[str, Any], speeds: Sequence[float]) -> list[str]:
    cols = _columns(control)
    ours = {k: control["rmse_n"][k] for k, _, _ in cols}
    paper = {k: [_paper_value(v, PAPER_CONTROL["rmse_n"][k]) for v in speeds]
             for k, _, in_paper in cols if in_paper}
    rows = []
    for i, v in enumerate(speeds):
        cells = [f"{v:g}"]
        for k, _, in_paper in cols:
            cells.append(f"{_f(paper[k][i])} / {_f(ours[k][i])}" if in_paper
                         else _f(ours[k][i]))
        rows.append("| " + " | ".join(cells) + " |")
    cells = ["**mean**"]
    for k, _, in_paper in cols:
        m = _f(_mean(ours[k]))
        cells.append(f"**{_f(_mean(paper[k]))} / {m}**" if in_paper else f"**{m}**")
    rows.append("| " + " | ".join(cells) + " |")
    return rows


def _wins_line(control: Mapping[str, Any], speeds: Sequence[float]) -> str:
    r = control["rmse_n"]
    paper = {k: [_paper_value(v, PAPER_CONTROL["rmse_n"][k]) for v in speeds]
             for k in ("dfc", "oracle", "vaicam")}
    bits = []
    for base, name in (("dfc", "DFC (paper)"), ("dfc_tuned", "DFC tuned"), ("oracle", "ORACLE")):
        if base in r and "vaicam" in r:
            ours = _wins(r[base], r["vaicam"])
            theirs = (f" (paper: {_wins(paper[base], paper['vaicam'])})" if base in paper
                      else " (not in the paper)")
            bits.append(f"{name} at {ours} speeds{theirs}")
    return ("VAICAM has a lower RMSE than " + ", than ".join(bits) + "." if bits else "")


def _ma_line(ma: Mapping[str, Any] | None) -> str:
    if not ma or not ma.get("eta"):
        return ""
    top = len(ma["speeds_mps"]) - 1
    v = ma["speeds_mps"][top]
    paper = _paper_value(v, PAPER_MA["eta"])
    return (f"Experiment I: η = RMSE SMA / RMSE DMA at {v:g} m/s: {_f(ma['eta'][top])} "
            f"(paper {_f(paper)}, its {PAPER_NAMES['table_ma']}).")


def run_commit(results: Mapping[str, Any]) -> tuple[str | None, bool | None]:
    """``(commit, dirty)`` of the code the run's ``results.json`` was made with, from its
    provenance (None where it records none: a run from an installed copy, not a git
    checkout, or a results.json older than provenance)."""
    git = (results.get("provenance") or {}).get("git") or {}
    commit = git.get("commit")
    if not isinstance(commit, str) or not commit or commit == "unknown":
        return None, None
    dirty = git.get("dirty")
    return commit, dirty if isinstance(dirty, bool) else None


def _source_line(results: Mapping[str, Any], run_label: str) -> str:
    prov = results.get("provenance") or {}
    commit, dirty = run_commit(results)
    bits = [f"profile `{results.get('profile', '?')}`",
            f"data variant `{results.get('data_variant', '?')}`"]
    if prov.get("vaicam"):
        bits.append(f"vaicam {prov['vaicam']}")
    if commit is None:
        bits.append("commit not recorded in its results.json")
    else:
        bits.append(f"commit `{commit[:12]}`" + (" with uncommitted changes" if dirty else ""))
    if prov.get("ended_utc"):
        bits.append(f"finished {prov['ended_utc']}")
    return (f"Generated by `vaicam headline --run {run_label}` from its `results.json` "
            f"({', '.join(bits)}); do not edit by hand.")


def fci_markdown(results: Mapping[str, Any], run_label: str = "DIR") -> str:
    """The ``fci`` plant's headline block: Experiment II per speed, the RMSE against the
    true contact force / against the reading (delayed and filtered on this plant), for
    each controller of the run, and VAICAM's wins on the true force."""
    control = results["control"]
    speeds = [float(v) for v in control["speeds_mps"]]
    cols = _columns(control)
    true, meas = control.get("rmse_true_n") or {}, control["rmse_n"]
    header = ["v [m/s]"] + [f"{name} [N] true / measured" for _, name, _ in cols]
    rows = []
    for i, v in enumerate(speeds):
        rows.append("| " + " | ".join([f"{v:g}"] + [
            f"{_f(true.get(k, [None] * len(speeds))[i])} / {_f(meas[k][i])}"
            for k, _, _ in cols]) + " |")
    rows.append("| " + " | ".join(["**mean**"] + [
        f"**{_f(_mean(true.get(k, [])))} / {_f(_mean(meas[k]))}**" for k, _, _ in cols]) + " |")
    bits = [f"{name} at {_wins(true[k], true['vaicam'])} speeds" for k, name, _ in cols
            if k != "vaicam" and k in true and "vaicam" in true]
    n = (control.get("n_traj") or {}).get("vaicam") or []
    lines = ["On the `fci` plant (a Panda through libfranka's FCI with a Bota F/T sensor: "
             "the torque one tick later through a 100 Hz filter, ~2 % lost cycles, the F/T "
             "reading one period later through the sensor's filter), Experiment II, mean over "
             f"{min(n) if n else '?'} test lines per speed; DFC tuned = `vaicam tune-dfc "
             "--plant fci`'s gains:", "", "| " + " | ".join(header) + " |",
             "|" + "---|" * len(header), *rows, ""]
    if bits:
        lines += ["On the true force VAICAM has a lower RMSE than " + ", than ".join(bits)
                  + ".", ""]
    lines.append(_source_line(results, run_label))
    return "\n".join(lines) + "\n"


def headline_markdown(results: Mapping[str, Any], run_label: str = "DIR") -> str:
    """The headline block: Experiment II per speed, paper / ours, and the tuned DFC (a run
    on the ``fci`` plant: :func:`fci_markdown`)."""
    if results.get("plant_hardware") == "fci":
        return fci_markdown(results, run_label)
    control = results["control"]
    speeds = [float(v) for v in control["speeds_mps"]]
    cols = _columns(control)
    header = ["v [m/s]"] + [f"{name} [N]" + (" paper / ours" if in_paper else " ours")
                            for _, name, in_paper in cols]
    n = (control.get("n_traj") or {}).get("vaicam") or []
    n_text = (f"{min(n)}" if n and min(n) == max(n) else f"{min(n)}–{max(n)}") if n else "?"
    lines = [f"Force-tracking RMSE [N] of Experiment II, mean over {n_text} test lines per "
             f"speed: the paper's {PAPER_NAMES['table_control']} (Gazebo) / this run "
             "(MuJoCo). DFC tuned is not in the paper: the same PI law with gains from "
             "`vaicam tune-dfc`, the strongest baseline we know."
             + (" ORACLE and VAICAM are the paper's controllers, run as the paper runs them "
                "(no supervisor); ORACLE (supervised) and VAICAM (supervised) are the same "
                "with vaicam's safety supervisor, which hands the command to the DFC "
                "(paper) where it does not trust the model (not in the paper)."
                if any(k in control["rmse_n"] for k in ("oracle_safe", "vaicam_safe"))
                else ""), "",
             "| " + " | ".join(header) + " |", "|" + "---|" * len(header),
             *_rows(control, speeds), ""]
    for extra in (_wins_line(control, speeds), _ma_line(results.get("ma"))):
        if extra:
            lines += [extra, ""]
    lines.append(_source_line(results, run_label))
    return "\n".join(lines) + "\n"


def replace_block(readme: str | Path, block: str, plant: str = "ideal") -> None:
    """Put ``block`` between the README's headline markers of plant profile ``plant``
    (:data:`MARKS`; atomically: temp + rename)."""
    MARK_START, MARK_END = MARKS[plant]  # noqa: N806 - the markers of this profile
    path = Path(readme)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise VaicamError(f"{readme}: cannot read it ({exc})") from None
    starts, ends = text.count(MARK_START), text.count(MARK_END)
    if starts != 1 or ends != 1 or text.index(MARK_START) > text.index(MARK_END):
        raise VaicamError(f"{readme}: needs one '{MARK_START}' line followed by one "
                          f"'{MARK_END}' line where the headline table belongs "
                          f"(found {starts} and {ends})")
    head, rest = text.split(MARK_START, 1)
    _, tail = rest.split(MARK_END, 1)
    atomic_write_text(path, f"{head}{MARK_START}\n{block.rstrip()}\n{MARK_END}{tail}")
