"""The quick profile end to end, and resuming after SIGKILL gives the same results."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

#: Margins of test_the_papers_claims_hold_on_the_quick_profile, from the quick profile
#: run with the dataset/model seeds 5-8, which its sizes were not chosen on (they were
#: chosen looking at seeds 0-4; docs/reproduction.md, "The quick profile"). eta =
#: RMSE_SMA / RMSE_DMA at the two top speeds of Experiment I, seeds 5 / 6 / 7 / 8:
#: 0.35 m/s 1.09 / 1.20 / 4.50 / 1.63, 0.5 m/s 1.28 / 1.77 / 6.08 / 2.41.
ETA_MIN = {0.35: 1.0, 0.5: 1.15}
#: RMSE VAICAM / RMSE DFC (paper) per speed of Experiment II, worst over the speeds:
#: 1.000 on every one of the seeds 5-8 (VAICAM never worse than the paper's DFC). That it
#: is *better* at most speeds held on seeds 5-7 (3, 5, 5 of 5 speeds) but not on seed 8
#: (0 of 5: its DMA learned an action slope of 0.07 N/mm, below beta's 0.2 N/mm, so its
#: residual never left 0): the quick profile cannot test that claim; the paper profile
#: shows it (docs/reproduction.md).
VAICAM_OVER_DFC_MAX = 1.02


def _reproduce(out: Path, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vaicam.cli", "reproduce", "--profile", "quick",
                           "--out", str(out), "--no-progress"], capture_output=True, text=True,
                          timeout=timeout)


def _without_timing(results: dict) -> dict:
    """The results without what changes from run to run (wall times, provenance)."""
    return {k: v for k, v in results.items() if k not in ("timing_s", "provenance")}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    t0 = time.perf_counter()
    proc = _reproduce(out)
    assert proc.returncode == 0, proc.stderr
    out.with_name(out.name + "_stdout.txt").write_text(proc.stdout)
    return out, time.perf_counter() - t0


def test_quick_profile_writes_everything(quick_run):
    out, wall = quick_run
    for name in ("report.md", "results.json", "timing.json", "ma/table_ma.csv", "ma/table_ma.md",
                 "ma/fig_ma_rmse_vs_speed.png", "ma/ma.json", "control/table_control.csv",
                 "control/table_control.md", "control/fig_control_rmse_vs_speed.png",
                 "control/fig_force_tracking_0.20.png", "control/control.json",
                 "models/sma/model.safetensors", "models/dma/model.json",
                 "data/test/manifest.json", "ma/provenance.json", "control/provenance.json",
                 "plant/plant.json"):
        assert (out / name).is_file(), name
    res = json.loads((out / "results.json").read_text())
    assert set(res) == {"profile", "data_variant", "plant_hardware", "ma", "control",
                        "variants", "timing_s", "provenance"}
    assert res["plant_hardware"] == res["control"]["plant_hardware"] == "ideal"
    plant = json.loads((out / "plant" / "plant.json").read_text())
    assert set(plant["stability"]) == {"ideal"} and set(plant["bandwidth"]["ideal"]) == {
        "dfc", "dfc_tuned"}
    prov = res["provenance"]
    assert set(prov) >= {"vaicam", "git", "python", "libraries", "cpu", "platform",
                         "started_utc", "ended_utc", "wall_time_s", "command"}
    assert "reproduce" in prov["command"] and prov["wall_time_s"] > 0
    assert set(res["ma"]) >= {"speeds_mps", "rmse_sma_n", "rmse_dma_n", "std_sma_n",
                              "std_dma_n", "eta", "rmse_persistence_n", "slope_sma_n_per_mm",
                              "slope_dma_n_per_mm", "slope_plant_n_per_mm"}
    assert set(res["control"]["rmse_n"]) == {"dfc", "dfc_tuned", "oracle", "vaicam", "oracle_safe",
                                             "vaicam_safe"}
    assert len(res["control"]["eta_dfc_tuned"]) == len(res["control"]["speeds_mps"])
    report = (out / "report.md").read_text()
    assert "## The plant's limits" in report and "Plant: `ideal`" in report
    assert "## Headline" in report and "## How this run differs from the paper" in report
    assert "Smoke-test grade" in report.split("## Headline")[0] and "## Provenance" in report
    assert "table:" not in report
    assert wall < 300


def test_a_clean_finish_leaves_no_lock_and_says_report_once(quick_run):
    """'report: ...' was printed twice and .vaicam.lock left behind after a clean finish."""
    from vaicam.io import LOCK_FILE

    out, _ = quick_run
    assert not list(out.rglob(LOCK_FILE))
    stdout = out.with_name(out.name + "_stdout.txt").read_text()
    assert stdout.count("report:") == 1, stdout


def test_default_data_carry_no_exploration_and_say_so(quick_run):
    """The manifests and model.json record the paper variant; a dataset of one variant is
    not complete for the other (never silently reused)."""
    from vaicam.rollout.collect import dataset_is_complete

    out, _ = quick_run
    res = json.loads((out / "results.json").read_text())
    assert res["data_variant"] == "paper"
    assert res["ma"]["data_variant"] == res["control"]["data_variant"] == "paper"
    for name in ("sma", "dma"):
        manifest = json.loads((out / "data" / name / "manifest.json").read_text())
        assert manifest["data_variant"] == "paper" and manifest["exploration_m"] == 0.0
        model = json.loads((out / "models" / name / "model.json").read_text())
        assert model["data_variant"] == "paper"
        assert dataset_is_complete(out / "data" / name, name, "quick", 0, "paper")
        assert not dataset_is_complete(out / "data" / name, name, "quick", 0, "explore")
    test_manifest = json.loads((out / "data" / "test" / "manifest.json").read_text())
    assert test_manifest["data_variant"] is None and test_manifest["exploration_m"] == 0.0
    for table in ("ma/table_ma.md", "control/table_control.md"):
        assert "Training-data variant: `paper`" in (out / table).read_text()


def test_rerun_reuses_every_stage(quick_run):
    out, _ = quick_run
    before = json.loads((out / "results.json").read_text())
    t0 = time.perf_counter()
    proc = _reproduce(out)
    assert proc.returncode == 0
    assert proc.stdout.count("reusing finished outputs") >= 5
    assert time.perf_counter() - t0 < 60
    assert _without_timing(json.loads((out / "results.json").read_text())) == _without_timing(
        before)


def test_killed_run_resumes_to_the_same_results(quick_run, tmp_path):
    ref_out, _ = quick_run
    reference = json.loads((ref_out / "results.json").read_text())
    out = tmp_path / "killed"
    for delay in (6.0, 14.0):  # during collection, then during training / experiments
        proc = subprocess.Popen([sys.executable, "-m", "vaicam.cli", "reproduce", "--profile",
                                 "quick", "--out", str(out), "--no-progress"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
        time.sleep(delay)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    done = _reproduce(out)
    assert done.returncode == 0, done.stderr
    assert not list(out.rglob(".*.tmp"))  # leftovers of the killed runs are cleaned up
    resumed = json.loads((out / "results.json").read_text())
    assert _without_timing(resumed) == _without_timing(reference)


def test_the_papers_claims_hold_on_the_quick_profile(quick_run):
    """The scientific claims, per speed where the paper makes them, as a test that can
    fail (quick profile, seed 0), with margins that held on every one of the seeds 5-8
    (the constants' comments):

    1. The DMA beats the SMA at the top speeds (Experiment I): eta = RMSE_SMA / RMSE_DMA
       above ETA_MIN at each of the two top speeds.
    2. The paper's VAICAM is never worse than the paper's DFC (Experiment II), at any
       speed (RMSE ratio at most VAICAM_OVER_DFC_MAX).

    They fail when a change breaks what the claims rest on: the DMA's speed input, the
    model's action slope, the optimizer's use of it, the paper's form of VAICAM.
    """
    out, _ = quick_run
    res = json.loads((out / "results.json").read_text())
    ma, control = res["ma"], res["control"]
    eta = dict(zip(ma["speeds_mps"], ma["eta"], strict=True))
    for v, low in ETA_MIN.items():
        assert eta[v] > low, (v, ma["eta"])
    dfc, vaicam = control["rmse_n"]["dfc"], control["rmse_n"]["vaicam"]
    worst = max(b / a for a, b in zip(dfc, vaicam, strict=True))
    assert worst <= VAICAM_OVER_DFC_MAX, (worst, control["eta_dfc"])


def test_the_supervised_rows_are_reported_and_meet_the_acceptance_rule_on_tuning_lines(
        quick_run):
    """Experiment II reports the supervised rows beside the paper's with the per-check
    counts per cell and the acceptance column; on tuning lines (seed 1000, never test
    lines) the quick models' supervised controllers are at most 5 % worse than their DFC
    on every surface (measured: at most 1.033 at 0.05 / 0.3 / 0.5 m/s, 2 s lines)."""
    from vaicam.experiments.supervision import ACCEPT_MAX, run_acceptance

    out, _ = quick_run
    control = json.loads((out / "results.json").read_text())["control"]
    n = len(control["speeds_mps"])
    assert set(control["acceptance"]) == {"oracle_safe", "vaicam_safe"}
    for name in ("oracle_safe", "vaicam_safe"):
        assert len(control["faults_detected"][name]) == n
        assert len(control["acceptance"][name]["ratio"]) == n
    assert control["faults_detected"]["oracle"] == [{}] * n      # no supervisor: no checks
    report = (out / "report.md").read_text()
    assert "Acceptance rule" in report and "checks fired" in report
    result = run_acceptance({p: out / "models" / p for p in ("sma", "dma")},
                            speeds=(0.05, 0.3, 0.5), max_duration_s=2.0, workers=2)
    assert result["not_completed"] == 0 and result["invariant_violations"] == 0
    worst = max(a["max"] for acc in result["acceptance"].values() for a in acc.values())
    assert worst <= ACCEPT_MAX, result["acceptance"]


def test_argmin_agreement_on_the_quick_run(quick_run, tmp_path):
    """``vaicam bench --argmin``: the shadowed test lines give a table, JSON and a report
    section (which a later reproduce keeps while the models are the same)."""
    import shutil

    from vaicam.experiments.argmin import SECTION, load_section, run_argmin_agreement
    from vaicam.io import sha256_file

    src, _ = quick_run
    run = tmp_path / "run"
    for sub in ("models", "data/test"):
        shutil.copytree(src / sub, run / sub)
    shutil.copyfile(src / "report.md", run / "report.md")
    speeds = json.loads((src / "results.json").read_text())["control"]["speeds_mps"]
    result = run_argmin_agreement(run, workers=1, progress=False, speeds=[max(speeds)])
    assert [r["controller"] for r in result["lines"]] == ["oracle", "vaicam", "vaicam_plus"]
    for r in result["lines"]:
        assert r["steps"] > 1000 and 0.5 <= r["exact"] <= 1.0 and r["max_cost_gap_n"] >= 0.0
    assert (run / "argmin" / "argmin.md").read_text().startswith(SECTION)
    report = (run / "report.md").read_text()
    assert report.count(SECTION) == 1 and report.index(SECTION) < report.index("## Configuration")
    shas = {p: sha256_file(run / "models" / p / "model.safetensors") for p in ("sma", "dma")}
    assert load_section(run, shas).startswith(SECTION)
    assert load_section(run, {"sma": "0", "dma": "0"}) is None
