"""Experiment III on the surface suite: the summary over seeds, the goals, the tables, the
CLI, and a small end-to-end run of model-free controllers."""

import json

import pytest

from vaicam.cli import main
from vaicam.data.protocols import EpisodePlan
from vaicam.experiments.experiment_ext import ExtSizes
from vaicam.experiments.experiment_suite import (
    base_of,
    run_experiment_suite,
    suite_table_markdown,
    summarize_suite,
)


def test_each_learned_controller_has_its_own_base():
    assert base_of("vaicam") == "dfc" and base_of("vaicam_m") == "dfc"
    assert base_of("vaicam_m_tuned") == "dfc_tuned"
    assert base_of("vaicam_m_adaptive") == "dfc_adaptive"


def _r(ctrl, seed, surface, speed, rmse, status="completed", det=None):
    p = EpisodePlan(f"x{speed}@{surface}", "test", "line", 0,
                    {"speed_mps": speed, "surface": surface})
    return (ctrl, seed, surface, p), {"metrics": {"rmse_n": rmse, "status": status,
                                                  "contact_recoveries": 0,
                                                  "faults_detected": det or {},
                                                  "invariant_violations": {}},
                                      "fallback_fraction": 0.1}


def test_the_summary_takes_the_mean_and_the_worst_seed_and_evaluates_the_goals():
    rows = []
    for s, dfc, ada, per in (("default", 2.0, 0.1, 0.05), ("soft", 2.0, 0.5, 0.3)):
        rows += [_r("dfc", None, s, 0.1, dfc), _r("dfc_adaptive", None, s, 0.1, ada),
                 _r("perfect", None, s, 0.1, per)]
    # VAICAM-M: seeds 0 and 1; on soft it beats every classical controller
    rows += [_r("vaicam_m", 0, "default", 0.1, 0.05), _r("vaicam_m", 1, "default", 0.1, 0.07),
             _r("vaicam_m", 0, "soft", 0.1, 0.2, det={"model_ood": 3}),
             _r("vaicam_m", 1, "soft", 0.1, 0.4)]
    # VAICAM-M adaptive: worse than its base on soft, with a stop
    rows += [_r("vaicam_m_adaptive", k, s, 0.1, x, st) for k in (0, 1)
             for s, x, st in (("default", 0.1, "completed"), ("soft", 0.9, "force_limit_stop"))]
    index, results = zip(*rows, strict=True)
    ctrls = ("dfc", "dfc_adaptive", "perfect", "vaicam_m", "vaicam_m_adaptive")
    suite = summarize_suite(list(index), list(results), ctrls, ["default", "soft"], (0.1,),
                            training=["default"])
    cell = suite["rmse_n"]["vaicam_m"]["soft"]
    assert cell["mean"] == [pytest.approx(0.3)] and cell["worst"] == [pytest.approx(0.4)]
    assert cell["by_seed"] == {"seed0": [0.2], "seed1": [0.4]}
    assert suite["table"]["vaicam_m"]["default"]["worst"] == pytest.approx(0.07)
    assert suite["table"]["vaicam_m_adaptive"]["soft"]["ended_early"] == 2
    assert suite["faults_detected"]["vaicam_m"]["soft"] == {"model_ood": 3}
    g = suite["goals"]
    a = g["unseen_best_learned_beats_classical"]
    assert a["met"] and a["best_learned"] == "vaicam_m" and a["best_classical"] == "dfc_adaptive"
    b = g["no_learned_worse_than_its_base"]
    assert not b["met"]
    assert {(w["controller"], w["surface"]) for w in b["violations"]} == {
        ("vaicam_m_adaptive", "soft")}
    assert b["violations"][0]["ratio"] == pytest.approx(1.8)
    c = g["vaicam_m_within_perfect_on_training"]
    assert c["ratio_per_speed"] == [pytest.approx(1.2)] and c["met"]
    md = suite_table_markdown({**suite, "model_seeds": [0, 1], "profile": "paper"})
    assert "| `soft` | unseen |" in md and "0.3 (0.4)" in md and "[2 ended early]" in md
    assert "**met**" in md and "**not met**" in md
    assert "model_ood 3" in md
    json.dumps(suite, allow_nan=False)


def test_a_small_suite_run_of_model_free_controllers(tmp_path):
    suite = run_experiment_suite("quick", tmp_path / "s", controllers=("dfc", "dfc_adaptive"),
                                 surfaces=("default", "ramp_2"), workers=1, progress=False,
                                 sizes=ExtSizes((0.5,), 1))
    assert suite["training_surfaces"] == ["default"] and suite["unseen_surfaces"] == ["ramp_2"]
    t = suite["table"]
    # the adaptive DFC beats the paper's on both (at the tuned defaults: 0.60 x on this
    # ramp_2 line, by far on the default table)
    assert t["dfc_adaptive"]["default"]["mean"] < 0.2 * t["dfc"]["default"]["mean"]
    assert t["dfc_adaptive"]["ramp_2"]["mean"] < 0.75 * t["dfc"]["ramp_2"]["mean"]
    assert (tmp_path / "s" / "table_suite.md").is_file()
    assert (tmp_path / "s" / "fig_suite_rmse.png").is_file()
    assert json.loads((tmp_path / "s" / "suite.json").read_text())["model_seeds"] == [0, 1, 2]


def test_cli_suite_errors(tmp_path, capsys):
    out = str(tmp_path / "o")
    assert main(["experiment", "extensions", "--surfaces", "suite", "--out", out,
                 "--dma", str(tmp_path)]) == 2
    assert "--sma, --dma and --dma-m do not apply" in capsys.readouterr().err
    assert main(["experiment", "extensions", "--surfaces", "suite", "--out", out,
                 "--controllers", "oracle"]) == 2
    assert main(["experiment", "extensions", "--surfaces", "suite", "--out", out,
                 "--model-seeds", "0"]) == 2


def test_the_quality_table_says_where_the_slope_probe_failed():
    from vaicam.experiments.experiment_suite import _finite, quality_suite_markdown

    r = _finite({"speeds_mps": [0.1], "persistence_n": {"mean": [1.0]}, "split": "test",
                 "plant_slope_n_per_mm": [float("nan")], "slope_lines_per_speed": 0,
                 "slope_delta_m": 0.001,
                 "models": {"m@0": {"layout": "dma_hist", "data_variant": "mixed",
                                    "rmse_n": {"mean": [0.9]}, "slope_n_per_mm": [float("nan")],
                                    "slope_ratio": [float("nan")]}}})
    assert r["plant_slope_n_per_mm"] == [None]
    json.dumps(r, allow_nan=False)
    r["slope_error"] = "the re-simulated episode differs"
    md = quality_suite_markdown({"surfaces": {"wavy_1": r}, "models": {"m@0": "x"}})
    assert "| wavy_1 | 0.90 | – |" in md and "No slopes on `wavy_1`" in md
