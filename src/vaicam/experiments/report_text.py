"""The prose sections of ``report.md``: the headline, the differences from the paper,
and the data variants side by side (pure functions of the run's numbers and config).

Nothing here holds a result: every number is read from the run's ``ma`` / ``control``
dicts or its resolved configuration, so the text changes when the run does.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def _finite(values: Sequence[Any]) -> list[float]:
    return [float(v) for v in values if v is not None and math.isfinite(float(v))]


def _mean(values: Sequence[Any]) -> float | None:
    vals = _finite(values)
    return float(np.mean(vals)) if vals else None


def _f(x: float | None, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}g}"


def _wins(num: Sequence[Any], den: Sequence[Any]) -> tuple[int, int]:
    """How many speeds ``den`` (the learned controller) has the lower RMSE than ``num``."""
    pairs = [(a, b) for a, b in zip(num, den, strict=True) if a is not None and b is not None]
    return sum(b < a for a, b in pairs), len(pairs)


def _lines_per_speed(ma: Mapping[str, Any] | None, control: Mapping[str, Any] | None
                     ) -> list[int]:
    counts: list[int] = []
    for block in (ma, control):
        for values in ((block or {}).get("n_traj") or {}).values():
            counts += [int(v) for v in values if v is not None]
    return counts


def profile_caveat(profile: str, ma: Mapping[str, Any] | None,
                   control: Mapping[str, Any] | None) -> str:
    """The warning at the top of a report of a profile other than ``paper``: its numbers
    are smoke-test grade (empty for the paper profile)."""
    if profile == "paper":
        return ""
    counts = _lines_per_speed(ma, control)
    few = (f"{min(counts)}" if counts and min(counts) == max(counts)
           else f"{min(counts)}–{max(counts)}" if counts else "few")
    one = (" With one line per speed there is no spread: such cells show `n=1` and no "
           "std (a `± 0` would be a fake)." if counts and min(counts) == 1 else "")
    return (f"> **Smoke-test grade: do not compare these numbers with the paper.** Profile "
            f"`{profile}` checks that the pipeline runs end to end: few, short lines "
            f"({few} test line{'' if few == '1' else 's'} per speed and cell), small "
            "training sets and short "
            "training, so the models and the learned controllers are not the paper's "
            f"and their ranking can flip.{one} Use `--profile paper` for numbers to "
            "compare.\n")


#: Names of the learned controllers in the headline.
NAMES = {"oracle": "ORACLE", "vaicam": "VAICAM", "oracle_safe": "ORACLE (supervised)",
         "vaicam_safe": "VAICAM (supervised)"}


def compare_line(control: Mapping[str, Any], learned: str, baseline: str) -> str | None:
    """One sentence: ``learned`` against ``baseline`` over the speeds (mean ratio, wins)."""
    rmse = control["rmse_n"]
    if learned not in rmse or baseline not in rmse:
        return None
    ratios = [a / b for a, b in zip(rmse[baseline], rmse[learned], strict=True)
              if a is not None and b]
    wins, n = _wins(rmse[baseline], rmse[learned])
    same = sum(a == b for a, b in zip(rmse[baseline], rmse[learned], strict=True)
               if a is not None and b is not None)
    return (f"{NAMES.get(learned, learned.upper())} has the lower RMSE at {wins} of {n} speeds"
            + (f" (the same RMSE at {same})" if same else "") + "; "
            f"RMSE({baseline}) / RMSE({learned}) = {_f(min(ratios))} … {_f(max(ratios))} "
            f"(mean {_f(float(np.mean(ratios)))})")


def headline_section(ma: Mapping[str, Any] | None, control: Mapping[str, Any] | None,
                     config: Mapping[str, Any]) -> str:
    """The first section: which DFC is the paper's, and how the learned controllers
    compare with each DFC and with each other; Experiment I in two lines."""
    d, t = config.get("dfc", {}), config.get("dfc_tuned", {})
    lines = ["## Headline", "",
             f"- **DFC (paper)** (`dfc`) is the paper's baseline with the paper's gains "
             f"(kp = {d.get('kp_mpn')} m/N, ki = {d.get('ki_mpns')} m/(N s)). **DFC tuned** "
             f"(`dfc_tuned`) is the same PI law with kp = {t.get('kp_mpn')} m/N, ki = "
             f"{t.get('ki_mpns')} m/(N s), chosen by `vaicam tune-dfc` on the DMA training "
             "plans only (docs/dfc_tuned.md): the strongest baseline of this kind that we "
             "know. The paper compares with the first only."]
    if control is not None:
        if any(c in control["rmse_n"] for c in ("oracle_safe", "vaicam_safe")):
            lines.append("- **ORACLE** and **VAICAM** are the paper's controllers as the "
                         "paper runs them, without a supervisor. **ORACLE (supervised)** and "
                         "**VAICAM (supervised)** (`oracle_safe`, `vaicam_safe`) are the "
                         "same with vaicam's safety supervisor, which hands the command to "
                         "the DFC (paper) wherever it does not trust the model.")
        for learned in ("vaicam", "oracle", "vaicam_safe", "oracle_safe"):
            for base, name in (("dfc", "DFC (paper)"), ("dfc_tuned", "DFC tuned")):
                line = compare_line(control, learned, base)
                if line:
                    lines.append(f"- Against {name}: {line}.")
        line = compare_line(control, "vaicam", "oracle")
        if line:
            lines.append(f"- VAICAM against ORACLE: {line}.")
        lines += _acceptance_lines(control)
    if ma is not None:
        wins, n = _wins(ma["rmse_sma_n"], ma["rmse_dma_n"])
        eta = _finite(ma["eta"])
        lines.append(f"- Experiment I: the DMA predicts the next force better than the SMA "
                     f"at {wins} of {n} speeds (η = {_f(eta[0])} at the lowest, "
                     f"{_f(eta[-1])} at the highest speed)"
                     + _persistence_clause(ma) + _slope_clause(ma) + ".")
    return "\n".join(lines) + "\n"


def _acceptance_lines(control: Mapping[str, Any]) -> list[str]:
    """The acceptance rule as measured: each supervised controller's largest RMSE ratio
    to its fallback DFC over the speeds."""
    from vaicam.experiments.supervision import ACCEPT_MAX

    out = []
    for name, a in (control.get("acceptance") or {}).items():
        if a.get("max") is None:
            continue
        verdict = "within" if a["max"] <= ACCEPT_MAX else "beyond"
        out.append(f"- Acceptance: {NAMES.get(name, name)} / {a['fallback']} is at most "
                   f"{a['max']:.3f} over the speeds ({verdict} the rule's {ACCEPT_MAX:g}).")
    return out


def _persistence_clause(ma: Mapping[str, Any]) -> str:
    pers = ma.get("rmse_persistence_n")
    if not pers:
        return ""
    beat = sum(d < p for d, p in zip(ma["rmse_dma_n"], pers, strict=True))
    return (f"; persistence f(k+1) = f(k) scores {_f(min(pers))} … {_f(max(pers))} N and "
            f"the DMA beats it at {beat} of {len(pers)} speeds")


def _slope_clause(ma: Mapping[str, Any]) -> str:
    if "slope_plant_n_per_mm" not in ma:
        return ""
    return (f"; one-step action slope d f / d z_cmd: plant {_f(_mean(ma['slope_plant_n_per_mm']))}"
            f", DMA {_f(_mean(ma['slope_dma_n_per_mm']))}, SMA "
            f"{_f(_mean(ma['slope_sma_n_per_mm']))} N/mm (means over the speeds)")


def differences_section(config: Mapping[str, Any], control: Mapping[str, Any] | None,
                        data_variant: str, argmin: Mapping[str, Any] | None = None) -> str:
    """Every place where this run's defaults differ from the paper's method, and why
    (``argmin``: this run's ``vaicam bench --argmin`` result, when it was measured)."""
    opt = config.get("optimizer", {})
    safety = config.get("safety", {})
    sup = safety.get("supervisor", {})
    plant = config.get("plant", {})
    fb = (control or {}).get("fallback_fraction", {})
    items = [
        "Simulator: MuJoCo (1 ms, `implicitfast`) and our own Panda model, not Gazebo/ODE; "
        "absolute RMSEs differ (docs/design.md §3).",
        f"Contact: `{plant.get('contact_model')}` -- a frictionless MuJoCo normal contact plus "
        "an explicit regularised Coulomb force, because MuJoCo's native friction chatters "
        "while sliding (docs/design.md §5).",
        _search_item(opt, argmin),
        _supervisor_item(sup, fb),
        "Safety layer: torque-rate and torque limits, a "
        f"{_f(safety.get('force_limit_n'))} N force limit and a workspace box on every "
        "command (docs/design.md §13.1); the paper states none.",
        "Impedance damping `D (xdot_d - xdot)` instead of the paper's `+ D xdot`, and an "
        "axis-angle orientation error (docs/design.md §7): the paper's forms are not a "
        "damping and not a rotation error.",
        "Model action input: the z setpoint actually commanded (`z_cmd`, = `x_f` while "
        "recording with the base controller), the regulariser read on the residual, and "
        "the other choices the paper leaves open (docs/design.md §19).",
        _variant_item(data_variant),
        "Idealised hybrid baseline (Experiment III only): an idealised hybrid "
        "force-impedance controller after Iskandar et al. 2023 that uses the simulator's "
        "exact task-space model; written without the publication at hand (docs/hybrid.md).",
        "Extra baselines and references not in the paper: `dfc_tuned` (Experiment II) and "
        "the one-step perfect-model reference `perfect` (Experiment III).",
    ]
    return ("## How this run differs from the paper\n\n"
            + "\n".join(f"- {x}" for x in items if x) + "\n")


def _search_item(opt: Mapping[str, Any], argmin: Mapping[str, Any] | None = None) -> str:
    if opt.get("search") != "coarse_to_fine":
        return (f"Residual search: `{opt.get('search')}` over {opt.get('grid_points')} "
                "points (the paper's grid resolution is not given).")
    text = ("Residual search: `coarse_to_fine` (a few evaluations per step) instead of "
            f"evaluating all {opt.get('grid_points')} grid points (docs/design.md §9, §17; "
            "`optimizer.search = \"dense\"` is the reference mode). ")
    summary = (argmin or {}).get("summary") or {}
    if not summary:
        return text + ("Its agreement with the dense argmin on this run's test lines is "
                       "measured by `vaicam bench --argmin` (not run on this run's models).")
    return text + "On the first test line of every speed (`vaicam bench --argmin`) it chose " \
        "the dense grid's argmin on " + ", ".join(
            f"{_pct(s['exact'])} % of {NAMES.get(c, c)}'s steps (within one cell on "
            f"{_pct(s['within_one_cell'])} %, at most {s['max_cells']} cells off)"
            for c, s in summary.items()) + "."


def _pct(share: float) -> str:
    """A share in percent with two decimals that never rounds up to 100 (or down to 0)."""
    text = f"{100 * share:.2f}"
    if share < 1.0 and text == "100.00":
        return "> 99.99"
    return "< 0.01" if share > 0.0 and text == "0.00" else text


def _supervisor_item(sup: Mapping[str, Any], fb: Mapping[str, float]) -> str:
    if not sup.get("enabled", True):
        return "Supervisor: off (only non-finite readings are rejected)."
    share = ", ".join(f"{NAMES.get(k, k)} {100 * v:.3g} %" for k, v in fb.items()
                      if k in ("oracle_safe", "vaicam_safe"))
    return ("Supervisor (docs/design.md §13.2): the paper's ORACLE and VAICAM run without "
            "it, as in the paper; ORACLE (supervised) and VAICAM (supervised) add it: it "
            "vets every reading and hands the command to the DFC, continuously, while the "
            "model is not trusted. The DFCs run with its sensor checks."
            + (f" Share of line steps with the residual forced to 0 in Experiment II: "
               f"{share}." if share else ""))


def _variant_item(variant: str) -> str:
    if variant == "paper":
        return ("Training data: the paper's protocol (base controller only, `data_variant = "
                "paper`); vaicam's exploration residual is the named variant `explore`, "
                "reported beside it with `--extensions`.")
    return (f"Training data: the `{variant}` variant, not the paper's base-controller-only "
            "recording (`data_variant = paper`).")


def variants_section(main: str, ma: Mapping[str, Any], control: Mapping[str, Any],
                     others: Mapping[str, Mapping[str, Any]]) -> str:
    """The data variants side by side: Experiment I fidelity vs action slope vs closed loop."""
    if not others:
        return ""
    rows = [_variant_row(main, ma, control)]
    rows += [_variant_row(v, r["ma"], r["control"]) for v, r in others.items()]
    header = ["data variant", "SMA RMSE [N]", "DMA RMSE [N]", "persistence [N]",
              "η at top speed", "slope SMA / DMA / plant [N/mm]", "ORACLE RMSE [N]",
              "VAICAM RMSE [N]", "η DFC (paper)", "η DFC tuned", "η ORACLE",
              "VAICAM wins vs DFC (paper) / tuned"]
    table = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    table += ["| " + " | ".join(r) + " |" for r in rows]
    return ("## Training-data variants side by side (Experiment III)\n\n"
            "Means over the speeds of the same test set; slopes are the one-step "
            "`d f / d z_cmd`. Per-speed tables of each variant follow.\n\n"
            + "\n".join(table) + "\n")


def _variant_row(name: str, ma: Mapping[str, Any], control: Mapping[str, Any]) -> list[str]:
    r = control["rmse_n"]
    slopes = " / ".join(_f(_mean(ma.get(f"slope_{k}_n_per_mm") or []))
                        for k in ("sma", "dma", "plant"))
    w_p = _wins(r.get("dfc", []), r.get("vaicam", []))
    w_t = _wins(r.get("dfc_tuned", []), r.get("vaicam", [])) if "dfc_tuned" in r else (0, 0)
    return [f"`{name}`", _f(_mean(ma["rmse_sma_n"])), _f(_mean(ma["rmse_dma_n"])),
            _f(_mean(ma.get("rmse_persistence_n") or [])), _f(_finite(ma["eta"])[-1]), slopes,
            _f(_mean(r.get("oracle", []))), _f(_mean(r.get("vaicam", []))),
            _f(_mean(control.get("eta_dfc", []))), _f(_mean(control.get("eta_dfc_tuned", []))),
            _f(_mean(control.get("eta_oracle", []))),
            f"{w_p[0]}/{w_p[1]} / {w_t[0]}/{w_t[1]}"]
