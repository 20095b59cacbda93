"""Experiment tables, figures and report (vaicam.experiments.report)."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

import vaicam
from vaicam.errors import VaicamError
from vaicam.experiments.report import (
    PAPER_CONTROL,
    PAPER_MA,
    PAPER_SPEEDS_MPS,
    write_control_outputs,
    write_ma_outputs,
    write_report,
)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def hand_made_ma() -> tuple[list[float], list[list[float]], list[list[float]]]:
    speeds = [0.01, 0.2, 0.5]
    sma = [[0.01, 0.03], [0.04, 0.04, 0.04], [0.1, 0.2]]
    dma = [[0.02, 0.02], [0.02, 0.01, 0.03], [0.05, 0.05]]
    return speeds, sma, dma


def hand_made_control() -> tuple[list[float], dict[str, list[list[float]]]]:
    speeds = [0.01, 0.2, 0.5]
    rmse = {"dfc": [[2.0, 2.2], [3.0, 3.0], [4.0, 5.0]],
            "oracle": [[2.5, 2.5], [4.0, 2.0], [6.0, 6.0]],
            "vaicam": [[2.0, 2.0], [2.0, 2.0], [3.0, 3.0]]}
    return speeds, rmse


def test_paper_tables_have_all_eleven_rows():
    assert PAPER_SPEEDS_MPS == (0.01, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5)
    for values in (PAPER_MA["rmse_sma_n"], PAPER_MA["rmse_dma_n"], PAPER_MA["eta"],
                   PAPER_CONTROL["eta_dfc"], PAPER_CONTROL["eta_oracle"],
                   *PAPER_CONTROL["rmse_n"].values()):
        assert len(values) == 11
    # the paper's eta is the ratio of its own columns; its RMSEs are printed with 3-4
    # significant digits, so the ratio of the printed values agrees to ~0.5 %
    np.testing.assert_allclose(np.divide(PAPER_MA["rmse_sma_n"], PAPER_MA["rmse_dma_n"]),
                               PAPER_MA["eta"], rtol=6e-3)
    rmse = PAPER_CONTROL["rmse_n"]
    np.testing.assert_allclose(np.divide(rmse["dfc"], rmse["vaicam"]),
                               PAPER_CONTROL["eta_dfc"], rtol=6e-3)
    np.testing.assert_allclose(np.divide(rmse["oracle"], rmse["vaicam"]),
                               PAPER_CONTROL["eta_oracle"], rtol=6e-3)


def test_ma_outputs_statistics_and_files(tmp_path):
    speeds, sma, dma = hand_made_ma()
    ma = write_ma_outputs(tmp_path, speeds, sma, dma)
    for name in ("table_ma.csv", "table_ma.md", "ma.json"):
        assert (tmp_path / name).is_file()
    assert (tmp_path / "fig_ma_rmse_vs_speed.png").read_bytes()[:8] == PNG_MAGIC
    assert json.loads((tmp_path / "ma.json").read_text()) == ma
    for key in ("speeds_mps", "rmse_sma_n", "rmse_dma_n", "std_sma_n", "std_dma_n", "eta"):
        assert len(ma[key]) == 3, key
    np.testing.assert_allclose(ma["rmse_sma_n"], [0.02, 0.04, 0.15])
    np.testing.assert_allclose(ma["rmse_dma_n"], [0.02, 0.02, 0.05])
    np.testing.assert_allclose(ma["std_sma_n"], [0.01, 0.0, 0.05], atol=1e-15)
    np.testing.assert_allclose(ma["eta"], [1.0, 2.0, 3.0])
    assert ma["n_traj"] == {"sma": [2, 3, 2], "dma": [2, 3, 2]}
    rows = list(csv.DictReader((tmp_path / "table_ma.csv").open()))
    assert len(rows) == 3 and float(rows[1]["eta"]) == pytest.approx(2.0)
    assert rows[1]["paper_eta"] == "1.511"


def test_ma_markdown_has_the_papers_numbers_beside_ours(tmp_path):
    speeds = list(PAPER_SPEEDS_MPS)
    write_ma_outputs(tmp_path, speeds, [[0.123456]] * 11, [[0.0123456]] * 11)
    md = (tmp_path / "table_ma.md").read_text()
    assert "| Velocity [m/s] | SMA RMSE [N] | DMA RMSE [N] | η |" in md
    for figure in ("0.0154", "0.0397", "0.3877", "0.104", "0.0188", "5.5422", "2.7628"):
        assert figure in md
    assert "0.1235 (n=1) | 0.01235 (n=1) | 10 |" in md  # 4 significant digits, no fake std
    header = next(ln for ln in md.splitlines() if ln.startswith("| Velocity"))
    assert "persistence" not in header and "slope" not in header   # not measured: no column
    assert "| — |" not in md


def test_control_outputs_eta_and_files(tmp_path):
    speeds, rmse = hand_made_control()
    t = np.linspace(0.0, 3.0, 300)
    f_ref = 12.0 + 4.0 * np.sin(2 * np.pi * 0.3 * t)
    trace = {"t_s": t, "f_ref_n": f_ref, "speed_mps": 0.2,
             "oracle": {"t_s": t, "f_z_n": f_ref + 0.5}, "vaicam": {"t_s": t, "f_z_n": f_ref}}
    control = write_control_outputs(tmp_path, speeds, rmse, trace)
    for name in ("table_control.csv", "table_control.md", "control.json"):
        assert (tmp_path / name).is_file()
    for name in ("fig_control_rmse_vs_speed.png", "fig_force_tracking_0.20.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG_MAGIC
    assert json.loads((tmp_path / "control.json").read_text()) == control
    assert set(control) >= {"speeds_mps", "rmse_n", "std_n", "eta_dfc", "eta_oracle"}
    assert list(control["rmse_n"]) == ["dfc", "oracle", "vaicam"]
    np.testing.assert_allclose(control["rmse_n"]["dfc"], [2.1, 3.0, 4.5])
    np.testing.assert_allclose(control["std_n"]["oracle"], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(control["eta_dfc"], [1.05, 1.5, 1.5])
    np.testing.assert_allclose(control["eta_oracle"], [1.25, 1.5, 2.0])


def test_control_markdown_has_the_papers_numbers(tmp_path):
    speeds, rmse = hand_made_control()
    write_control_outputs(tmp_path, speeds, rmse)
    md = (tmp_path / "table_control.md").read_text()
    assert md.count("\n| 0.") == 3
    assert ("| Velocity [m/s] | DFC (paper) [N] | ORACLE [N] | VAICAM [N] | η DFC (paper) | "
            "η ORACLE |") in md
    assert "the paper's DFC with the paper's gains" in md
    assert "Training-data variant: not recorded." in md
    for figure in ("2.0579", "2.1222", "2.0676", "0.9953", "1.0264",  # 0.01 m/s
                   "3.5081", "1.695", "3.3923", "5.4201", "2.8123", "1.9273"):
        assert figure in md
    assert not (tmp_path / "fig_force_tracking_0.20.png").exists()


def test_tuned_dfc_counts_and_the_variant_are_in_the_table(tmp_path):
    """Both DFCs with an η each; n per cell and early-ended episodes per row; the variant."""
    speeds, rmse = hand_made_control()
    rmse["dfc_tuned"] = [[0.5, 0.5], [1.0, 1.0], [1.5, 1.5]]
    zeros = [0, 0, 0]
    counts = {c: {"n": [2, 2, 2], "ended_early": zeros, "lost_contact": zeros,
                  "no_window": zeros} for c in rmse}
    counts["vaicam"] = {"n": [2, 2, 2], "ended_early": [0, 1, 0], "lost_contact": [0, 0, 2],
                        "no_window": zeros}
    control = write_control_outputs(tmp_path, speeds, rmse, counts=counts,
                                    data_variant="explore")
    assert list(control["rmse_n"]) == ["dfc", "dfc_tuned", "oracle", "vaicam"]
    np.testing.assert_allclose(control["eta_dfc_tuned"], [0.25, 0.5, 0.5])
    np.testing.assert_allclose(control["eta_dfc"], [1.05, 1.5, 1.5])
    assert control["data_variant"] == "explore"
    md = (tmp_path / "table_control.md").read_text()
    assert ("| DFC (paper) [N] | DFC tuned [N] | ORACLE [N] | VAICAM [N] | η DFC (paper) | "
            "η DFC tuned | η ORACLE | n per cell | ended early / lost contact |") in md
    assert "| 2 | VAICAM: 1 ended early |" in md and "| 2 | VAICAM: 2 lost contact |" in md
    assert "Training-data variant: `explore`" in md
    rows = list(csv.DictReader((tmp_path / "table_control.csv").open()))
    assert rows[1]["ended_early_vaicam"] == "1" and rows[0]["data_variant"] == "explore"


def test_ma_outputs_with_persistence_slopes_and_variant(tmp_path):
    speeds, sma, dma = hand_made_ma()
    pers = [[0.07, 0.07], [0.07, 0.07, 0.07], [0.08, 0.06]]
    slopes = {"sma": [[-0.1, -0.3], [-0.2], [-0.4]], "dma": [[-0.5], [-0.5], [-0.5]],
              "plant": [[-1.6, -1.6], [-1.5], [-1.7]]}
    ma = write_ma_outputs(tmp_path, speeds, sma, dma, persistence_per_traj=pers, slopes=slopes,
                          slope_info={"delta_m": 0.001, "probe_every": 50, "lines_per_speed": 2},
                          data_variant="paper")
    np.testing.assert_allclose(ma["rmse_persistence_n"], [0.07, 0.07, 0.07])
    np.testing.assert_allclose(ma["slope_sma_n_per_mm"], [-0.2, -0.2, -0.4])
    np.testing.assert_allclose(ma["slope_plant_n_per_mm"], [-1.6, -1.5, -1.7])
    assert ma["n_slope_states"] == [2, 1, 1] and ma["data_variant"] == "paper"
    md = (tmp_path / "table_ma.md").read_text()
    assert "| persistence [N] | slope SMA [N/mm] | slope DMA [N/mm] | slope plant [N/mm] |" in md
    assert "| 0.07 ± 0 | -0.2 | -0.5 | -1.6 |" in md
    assert "Training-data variant: `paper`" in md and "±1 mm at 4 states" in md
    assert json.loads((tmp_path / "ma.json").read_text()) == ma


def test_missing_and_extra_controllers(tmp_path):
    speeds, rmse = hand_made_control()
    rmse["hybrid"] = rmse.pop("oracle")
    control = write_control_outputs(tmp_path, speeds, rmse)
    assert list(control["rmse_n"]) == ["dfc", "vaicam", "hybrid"]
    assert control["eta_oracle"] == [None, None, None]
    md = (tmp_path / "table_control.md").read_text()
    header = md.splitlines()[2]
    # a controller that was not run has no column (no column of dashes), nor its paper η
    assert header == ("| Velocity [m/s] | DFC (paper) [N] | VAICAM [N] | hybrid [N] | "
                      "η DFC (paper) | η hybrid | paper DFC (paper) [N] | paper VAICAM [N] | "
                      "paper η DFC |"), header
    assert "ORACLE" not in md and "| — |" not in md
    assert control["eta"]["hybrid"] == [1.25, 1.5, 2.0]       # hybrid / VAICAM


def test_inputs_are_validated(tmp_path):
    speeds, sma, dma = hand_made_ma()
    with pytest.raises(VaicamError, match="3 speeds"):
        write_ma_outputs(tmp_path, speeds, sma[:2], dma)
    with pytest.raises(VaicamError, match="finite"):
        write_ma_outputs(tmp_path, speeds, [[0.1], [float("nan")], [0.2]], dma)
    with pytest.raises(VaicamError, match="non-empty"):
        write_ma_outputs(tmp_path, speeds, [[0.1], [], [0.2]], dma)


def test_report_and_results_json(tmp_path):
    speeds, sma, dma = hand_made_ma()
    ma = write_ma_outputs(tmp_path, speeds, sma, dma)
    speeds, rmse = hand_made_control()
    control = write_control_outputs(tmp_path, speeds, rmse)
    config = {"plant": {"timestep_s": 0.001}, "optimizer": {"alpha": 25.0}}
    timing = {"collect": 12.5, "train": 3725.0}
    write_report(tmp_path, "quick", ma, control, timing, config, ["## Notes\n\nAll good."])
    md = (tmp_path / "report.md").read_text()
    assert f"vaicam {vaicam.__version__}" in md and "profile `quick`" in md
    assert "![MA RMSE vs speed](fig_ma_rmse_vs_speed.png)" in md
    assert "(fig_control_rmse_vs_speed.png)" in md
    assert "fig_force_tracking" not in md  # no trace was drawn
    assert "| collect | 12.5 | 0:00:12 |" in md and "1:02:05" in md
    assert "## Notes\n\nAll good." in md
    assert "<details>" in md and '"alpha": 25.0' in md
    for figure in ("0.0397", "0.3877", "5.5422", "2.0579", "1.9273"):
        assert figure in md
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results) == {"profile", "data_variant", "plant_hardware", "ma", "control",
                            "variants", "timing_s", "provenance"}
    assert results["data_variant"] == "paper" and results["variants"] == {}
    assert results["plant_hardware"] == "ideal"          # the config names no other
    assert "Plant: `ideal`" in md
    assert "## Headline" in md and "## How this run differs from the paper" in md
    assert "VAICAM has the lower RMSE at 3 of 3 speeds" in md    # against DFC (paper)
    assert results["ma"] == ma and results["control"] == control
    assert results["timing_s"] == timing and results["profile"] == "quick"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_report_with_an_experiment_not_run(tmp_path):
    write_report(tmp_path, "quick", None, None, {}, {})
    assert "Not run." in (tmp_path / "report.md").read_text()
    assert json.loads((tmp_path / "results.json").read_text())["ma"] is None


# ------------------------------------------------ issue 16: honest, self-describing reports

def test_paper_names_not_latex_labels(tmp_path):
    from vaicam.experiments.report import PAPER_NAMES

    speeds, sma, dma = hand_made_ma()
    ma = write_ma_outputs(tmp_path, speeds, sma, dma)
    speeds, rmse = hand_made_control()
    control = write_control_outputs(tmp_path, speeds, rmse)
    write_report(tmp_path, "paper", ma, control, {}, {})
    md = (tmp_path / "report.md").read_text()
    assert "table:" not in md and "`table" not in md
    assert "## Experiment I: model approximators (the paper's Table 3 and Fig. 4)" in md
    assert "## Experiment II: force control (the paper's Table 4, Fig. 5 and Fig. 6)" in md
    # the numbering of the paper's own source: Tables 1-2 are parameters and FFNN config
    tex = Path("/work/shared/paper/vaicam-icinco2025.tex")
    if tex.is_file():
        labels = re.findall(r"\\label\{(table:[^}]*)\}", tex.read_text())
        assert labels.index("table:ma") + 1 == int(PAPER_NAMES["table_ma"].split()[1])
        assert labels.index("table:results") + 1 == int(PAPER_NAMES["table_control"].split()[1])


def test_quick_report_has_a_smoke_test_caveat_and_no_fake_std(tmp_path):
    speeds = [0.01, 0.2]
    ma = write_ma_outputs(tmp_path, speeds, [[0.1], [0.2]], [[0.05], [0.1]])
    control = write_control_outputs(tmp_path, speeds, {"dfc": [[2.0], [3.0]],
                                                       "oracle": [[2.5], [4.0]],
                                                       "vaicam": [[2.1], [3.2]]})
    write_report(tmp_path, "quick", ma, control, {}, {})
    md = (tmp_path / "report.md").read_text()
    head = md.split("## Headline")[0]
    assert "Smoke-test grade: do not compare these numbers with the paper" in head
    assert "1 test line per speed" in head and "`n=1`" in head
    assert "0.1 (n=1)" in md and "2.1 (n=1)" in md
    assert "± 0 " not in md and "± 0 |" not in md
    write_report(tmp_path, "paper", ma, control, {}, {})
    assert "Smoke-test grade" not in (tmp_path / "report.md").read_text()


def test_figures_share_the_y_axis_with_the_paper():
    from vaicam.experiments.report import control_figure, ma_figure

    ma = {"speeds_mps": [0.1, 0.5], "rmse_sma_n": [0.5, 1.4], "rmse_dma_n": [0.1, 0.15],
          "std_sma_n": [0.01, 0.01], "std_dma_n": [0.01, 0.01]}
    ours, paper = ma_figure(ma).axes[:2]
    assert ours.get_ylim() == paper.get_ylim()
    low, high = ours.get_ylim()
    assert low <= min(PAPER_MA["rmse_sma_n"]) and high >= 1.4   # both levels on one axis
    control = {"speeds_mps": [0.1, 0.5], "rmse_n": {"dfc": [0.5, 0.6], "vaicam": [0.3, 0.4]},
               "std_n": {"dfc": [0.1, 0.1], "vaicam": [0.1, 0.1]}}
    ours, paper = control_figure(control, ["dfc", "vaicam"]).axes[:2]
    assert ours.get_ylim() == paper.get_ylim()
    assert ours.get_ylim()[1] >= max(PAPER_CONTROL["rmse_n"]["oracle"])


def _trace(n: int = 200) -> dict:
    t = np.arange(n) * 0.01
    ref = 10.0 + 2.0 * np.sin(t)
    dfc = ref + 0.8 * np.cos(3 * t)
    oracle = dfc.copy()
    oracle[150:] += 1.5 * np.sin(7 * t[150:])           # identical until 1.5 s, then not
    res = np.zeros(n)
    res[150:] = 1e-3
    return {"t_s": t.tolist(), "f_ref_n": ref.tolist(),
            "dfc": {"t_s": t.tolist(), "f_z_n": dfc.tolist()},
            "oracle": {"t_s": t.tolist(), "f_z_n": oracle.tolist(), "residual_m": res.tolist()},
            "vaicam": {"t_s": t.tolist(), "f_z_n": (ref + 0.5 * np.sin(5 * t)).tolist()}}


def test_a_trace_hidden_under_another_is_found_and_named(tmp_path):
    from vaicam.experiments.report import overlap_sentence, trace_overlaps

    trace = _trace()
    overlaps = trace_overlaps(trace)
    assert [(o["hidden"], o["by"], o["kind"]) for o in overlaps] == [("dfc", "oracle",
                                                                     "identical")]
    o = overlaps[0]
    assert o["t0_s"] == 0.0 and o["t1_s"] == pytest.approx(1.49)
    assert o["residual_zero"] is True
    assert "DFC (paper) is identical to ORACLE over 0.00–1.49 s" in overlap_sentence(o)
    assert "residual is 0" in overlap_sentence(o)
    # a tuned DFC on top of the reference: close, not identical
    trace["dfc_tuned"] = {"t_s": trace["t_s"],
                          "f_z_n": (np.asarray(trace["f_ref_n"]) + 0.01).tolist()}
    kinds = {o["hidden"]: (o["by"], o["kind"]) for o in trace_overlaps(trace)}
    assert kinds["reference"] == ("dfc_tuned", "close")
    # no overlap: nothing said
    trace.pop("dfc_tuned")
    trace["oracle"]["f_z_n"] = (np.asarray(trace["oracle"]["f_z_n"]) + 3.0).tolist()
    assert trace_overlaps(trace) == []


def test_report_says_which_trace_is_hidden(tmp_path):
    speeds, rmse = hand_made_control()
    control = write_control_outputs(tmp_path, speeds, rmse, trace=_trace())
    assert (tmp_path / "fig_force_tracking_0.20.png").read_bytes()[:8] == PNG_MAGIC
    assert control["trace_overlaps"][0]["hidden"] == "dfc"
    saved = json.loads((tmp_path / "control.json").read_text())
    assert saved["trace_overlaps"] == control["trace_overlaps"]
    write_report(tmp_path, "paper", None, control, {}, {})
    md = (tmp_path / "report.md").read_text()
    assert "In `fig_force_tracking_0.20.png`: DFC (paper) is identical to ORACLE" in md


def test_report_and_results_carry_provenance(tmp_path):
    from vaicam.provenance import collect

    prov = collect(started_utc="2026-01-01T00:00:00+00:00", wall_time_s=12.345,
                   command=["vaicam", "reproduce", "--profile", "quick"])
    write_report(tmp_path, "quick", None, None, {"collect": 1.0}, {}, provenance=prov)
    md = (tmp_path / "report.md").read_text()
    assert "## Provenance" in md
    for text in ("`vaicam reproduce --profile quick`", "| mujoco |", "| torch |", "| numpy |",
                 "| numba |", "| CPU |", "| platform |", "2026-01-01T00:00:00+00:00",
                 "12.3 s", "| git commit |"):
        assert text in md, text
    saved = json.loads((tmp_path / "results.json").read_text())["provenance"]
    assert saved == prov


# ------------------------------------------------ issue 24: tables of a subset of controllers

def test_eta_is_against_a_named_reference_and_absent_without_one(tmp_path):
    """With DFC, DFC tuned and a plug-in every η column was '—' (η only against VAICAM):
    without VAICAM there is no η column and the caption says how to name a reference; with
    one named, η X = X / reference for every other controller."""
    speeds = [0.1, 0.5]
    rmse = {"dfc": [[2.0], [3.0]], "dfc_tuned": [[0.5], [0.6]], "my.mod:Ctl": [[1.0], [1.5]]}
    control = write_control_outputs(tmp_path / "a", speeds, rmse, data_variant="none")
    md = (tmp_path / "a" / "table_control.md").read_text()
    assert control["eta_reference"] is None and control["eta"] == {}
    assert "η" not in md.splitlines()[2] and "| — |" not in md
    assert "--eta-reference NAME" in md
    assert "No controller here uses a learned model" in md and "not recorded" not in md
    control = write_control_outputs(tmp_path / "b", speeds, rmse, eta_reference="dfc")
    assert list(control["eta"]) == ["dfc_tuned", "my.mod:Ctl"]
    np.testing.assert_allclose(control["eta"]["dfc_tuned"], [0.25, 0.2])
    np.testing.assert_allclose(control["eta"]["my.mod:Ctl"], [0.5, 0.5])
    header = (tmp_path / "b" / "table_control.md").read_text().splitlines()[2]
    assert header.endswith("| η DFC tuned | η Ctl | paper DFC (paper) [N] |"), header
    assert "eta_dfc" not in control                       # the paper's ratios are to VAICAM
    with pytest.raises(VaicamError, match="not one of the controllers run"):
        write_control_outputs(tmp_path / "c", speeds, rmse, eta_reference="vaicam")


def test_a_quick_test_set_gives_the_tables_the_smoke_test_caveat(tmp_path):
    speeds, rmse = hand_made_control()
    write_control_outputs(tmp_path / "q", speeds, rmse, profile="quick")
    assert (tmp_path / "q" / "table_control.md").read_text().startswith(
        "> **Smoke-test grade: do not compare these numbers with the paper.**")
    write_control_outputs(tmp_path / "p", speeds, rmse, profile="paper")
    assert "Smoke-test" not in (tmp_path / "p" / "table_control.md").read_text()
    speeds, sma, dma = hand_made_ma()
    write_ma_outputs(tmp_path / "m", speeds, sma, dma, profile="quick")
    assert "Smoke-test grade" in (tmp_path / "m" / "table_ma.md").read_text()
    # the report has its caveat once, at the top, not again above each table
    ma = write_ma_outputs(tmp_path / "r", speeds, sma, dma, profile="quick")
    speeds, rmse = hand_made_control()
    control = write_control_outputs(tmp_path / "r", speeds, rmse, profile="quick")
    write_report(tmp_path / "r", "quick", ma, control, {}, {})
    assert (tmp_path / "r" / "report.md").read_text().count("Smoke-test grade") == 1


def test_the_report_names_a_curve_hidden_in_the_rmse_figure(tmp_path):
    """In the quick report DFC (paper) lay hidden under ORACLE in the RMSE figure with no
    note (the trace figure had one)."""
    speeds, rmse = hand_made_control()
    rmse["oracle"] = [list(v) for v in rmse["dfc"]]         # ORACLE ran as plain DFC
    control = write_control_outputs(tmp_path, speeds, rmse)
    assert [(o["hidden"], o["by"], o["kind"]) for o in control["rmse_overlaps"]] == [
        ("dfc", "oracle", "identical")]
    write_report(tmp_path, "quick", None, control, {}, {})
    md = (tmp_path / "report.md").read_text()
    assert ("In `fig_control_rmse_vs_speed.png`: DFC (paper) has the same RMSE as ORACLE at "
            "every speed (hidden under it)") in md


def test_the_headline_says_when_two_controllers_have_the_same_rmse(tmp_path):
    """ORACLE running as plain DFC: 'lower at 0 of 3 speeds' alone read like a loss."""
    speeds, rmse = hand_made_control()
    rmse["oracle"] = [list(v) for v in rmse["dfc"]]
    control = write_control_outputs(tmp_path, speeds, rmse)
    write_report(tmp_path, "quick", None, control, {}, {})
    md = (tmp_path / "report.md").read_text()
    assert ("Against DFC (paper): ORACLE has the lower RMSE at 0 of 3 speeds (the same RMSE "
            "at 3)") in md


def test_fci_tables_lead_with_the_true_force_and_name_the_plant(tmp_path):
    speeds, rmse = hand_made_control()
    true = {c: [0.5 * sum(v) / len(v) for v in per] for c, per in rmse.items()}
    control = write_control_outputs(tmp_path, speeds, rmse, plant_hardware="fci",
                                    rmse_true_n=true)
    md = (tmp_path / "table_control.md").read_text()
    assert "Plant: `fci`" in md and "true / measured [N]" in md
    assert "paper DFC" not in md                  # the paper's Gazebo figures: another plant
    row = next(line for line in md.splitlines() if line.startswith(f"| {speeds[0]:g} "))
    first = row.split("|")[2].strip()
    assert first.startswith(f"{true['dfc'][0]:.4g} / ")
    assert control["plant_hardware"] == "fci" and control["rmse_true_n"] == true
