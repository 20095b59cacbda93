"""What the tables say about the supervisor: the acceptance ratio, the per-check counts,
the model-seed spread, and report text that states only what the run measured."""

import pytest

from vaicam.experiments import model_seeds as MS
from vaicam.experiments.report_text import differences_section, headline_section
from vaicam.experiments.supervision import (
    ACCEPT_MAX,
    acceptance,
    checks_note,
    count_checks,
    fallback_of,
    is_supervised,
    supervision_markdown,
)


def test_which_rows_are_supervised_and_what_they_fall_back_to():
    assert not is_supervised("oracle") and not is_supervised("vaicam")
    assert is_supervised("oracle_safe") and is_supervised("vaicam_safe")
    assert is_supervised("vaicam_m") and not is_supervised("vaicam_m", supervisor_on=False)
    assert is_supervised("vaicam_safe", supervisor_on=False)       # the row says so
    assert not is_supervised("dfc") and not is_supervised("perfect")
    assert fallback_of("vaicam_safe") == "dfc" and fallback_of("vaicam_m_tuned") == "dfc_tuned"


def test_acceptance_ratio_per_cell_and_its_maximum():
    rmse = {"dfc": [2.0, 1.0, None], "vaicam_safe": [1.0, 1.06, 0.5], "oracle_safe": [2.0, 1.05,
                                                                                       0.5],
            "vaicam": [9.0, 9.0, 9.0]}
    acc = acceptance(rmse, list(rmse))
    assert set(acc) == {"vaicam_safe", "oracle_safe"}                 # the paper's: none
    assert acc["vaicam_safe"]["ratio"] == [0.5, pytest.approx(1.06), None]
    assert acc["vaicam_safe"]["max"] == pytest.approx(1.06) and not acc["vaicam_safe"]["holds"]
    assert acc["oracle_safe"]["max"] == pytest.approx(ACCEPT_MAX) and acc["oracle_safe"]["holds"]
    assert acceptance({"vaicam_safe": [1.0]}, ["vaicam_safe"]) == {}   # no DFC: no ratio


def test_the_checks_are_counted_per_cell_and_written_in_order():
    cell = count_checks([{"faults_detected": {"model_error": 2, "chatter": 1}},
                         {"faults_detected": {"model_spread": 3, "model_error": 1}}, {}])
    assert cell == {"model_error": 3, "chatter": 1, "model_spread": 3}
    assert checks_note(cell) == "spread 3, error 3, chatter 1"
    assert checks_note({}) == "–"
    acc = acceptance({"dfc": [1.0, 2.0], "vaicam_safe": [0.5, 2.2]}, ["vaicam_safe"])
    md = supervision_markdown([0.1, 0.5], acc, {"vaicam_safe": [cell, {}]},
                              {"vaicam_safe": [0.25, None]}, {"vaicam_safe": "VAICAM (s)"})
    assert "| 0.1 | 0.500 | 25.0 % | spread 3, error 3, chatter 1 |" in md
    assert "| 0.5 | 1.100 | – | – |" in md and "VAICAM (s): max 1.100 (beyond 1.05)" in md


def test_model_seed_spread_per_cell():
    assert MS.spread([1.0, 1.1, 0.9]) == pytest.approx(0.2)
    assert MS.spread([1.0, None]) is None
    per = {k: {"rmse_n": {"dfc": [2.0, 2.0], "vaicam": [1.0 + 0.1 * k, 1.0],
                          "vaicam_safe": [1.0, 1.0 + 0.05 * k]}} for k in (0, 1, 2)}
    res = MS.summarize([0.1, 0.5], per)
    assert res["seeds"] == [0, 1, 2] and set(res["rmse_n"]) == {"vaicam", "vaicam_safe", "dfc"}
    assert res["spread"]["vaicam"][0] == pytest.approx(0.2 / 1.1)
    assert res["max_spread"]["vaicam_safe"] == pytest.approx(0.1 / 1.05)
    assert res["acceptance"]["2"]["vaicam_safe"]["max"] == pytest.approx(0.55)
    md = MS.model_seeds_markdown(res)
    assert "| 0.1 | 1 / 1.1 / 1.2 (18 %) | 1 / 1 / 1 (0 %) |" in md


def test_report_text_says_only_what_was_measured():
    cfg = {"optimizer": {"search": "coarse_to_fine", "grid_points": 61},
           "safety": {"force_limit_n": 45.0, "supervisor": {"enabled": True}}, "plant": {}}
    text = differences_section(cfg, None, "paper")
    assert "a 45 N force limit" in text and "60 N" not in text
    assert "100 %" not in text and "not run on this run's models" in text
    argmin = {"summary": {"oracle": {"exact": 0.997, "within_one_cell": 0.9995,
                                     "max_cells": 55, "steps": 10}}}
    text = differences_section(cfg, None, "paper", argmin)
    assert "99.70 % of ORACLE's steps (within one cell on 99.95 %, at most 55 cells off)" in text
    argmin["summary"]["oracle"]["within_one_cell"] = 0.99999
    assert "within one cell on > 99.99 %" in differences_section(cfg, None, "paper", argmin)
    control = {"rmse_n": {"dfc": [2.0], "vaicam": [1.0], "vaicam_safe": [1.9]},
               "acceptance": {"vaicam_safe": {"fallback": "dfc", "max": 0.95, "ratio": [0.95]}}}
    head = headline_section(None, control, cfg)
    assert "**VAICAM (supervised)**" in head and "without a supervisor" in head
    assert "VAICAM (supervised) / dfc is at most 0.950" in head
