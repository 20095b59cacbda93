"""The command line: outputs, config handling and one-line errors with exit status 2."""

import json
import subprocess
import sys

import pytest

from vaicam.cli import main
from vaicam.data.episodes import read_episode

REQUIRED_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "v_tan_mps", "f_z_n", "f_ref_n", "z_cmd_m",
                    "x_f_m", "residual_m", "in_contact")
REQUIRED_METRICS = ("controller", "speed_mps", "rmse_n", "max_f_z_n", "steps", "sim_time_s",
                    "wall_time_s", "contact_lost_steps", "torque_limit_hits", "ft_ratio_mean")


def test_simulate_dfc_writes_episode_config_metrics_and_plot(tmp_path):
    out = tmp_path / "run"
    rc = main(["simulate", "--controller", "dfc", "--speed", "0.1", "--length", "0.3",
               "--force-mean", "10", "--force-amp", "0", "--out", str(out), "--plot",
               "--no-progress"])
    assert rc == 0
    cols = read_episode(out / "episode.parquet")
    assert all(c in cols for c in REQUIRED_COLUMNS)
    metrics = json.loads((out / "metrics.json").read_text())
    assert all(k in metrics for k in REQUIRED_METRICS)
    # the "must show" of issue 2
    assert metrics["rmse_n"] < 1.0
    assert metrics["contact_lost_steps"] == 0
    assert abs(metrics["ft_ratio_mean"] - 0.2) < 0.01
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["episode"]["speed_mps"] == 0.1
    assert (out / "episode.png").stat().st_size > 10_000


def test_simulate_on_the_fci_plant_names_it_in_config_and_metrics(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["simulate", "--plant", "fci", "--speed", "0.2", "--length", "0.1",
                 "--out", str(out), "--no-progress"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["plant_hardware"] == "fci" and metrics["lost_cycles"] >= 0
    assert json.loads((out / "config.json").read_text())["plant"]["hardware"] == "fci"
    assert "on plant fci" in capsys.readouterr().out
    ideal = tmp_path / "ideal"
    assert main(["simulate", "--speed", "0.2", "--length", "0.1", "--out", str(ideal),
                 "--no-progress"]) == 0
    assert json.loads((ideal / "metrics.json").read_text())["plant_hardware"] == "ideal"


def test_config_file_then_flags(tmp_path):
    cfg_file = tmp_path / "c.json"
    cfg_file.write_text(json.dumps({"episode": {"speed_mps": 0.2, "length_m": 0.2},
                                    "dfc": {"settle_s": 0.5}}))
    out = tmp_path / "run"
    assert main(["simulate", "--config", str(cfg_file), "--speed", "0.3", "--out", str(out),
                 "--no-progress"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["episode"]["speed_mps"] == 0.3  # flag wins
    assert cfg["episode"]["length_m"] == 0.2 and cfg["dfc"]["settle_s"] == 0.5


@pytest.mark.parametrize("argv, fragment", [
    (["simulate", "--length", "-1", "--out", "{tmp}/a"], "length_m"),
    (["simulate", "--speed", "5", "--out", "{tmp}/a"], "speed_mps"),
    (["simulate", "--controller", "pid", "--out", "{tmp}/a"], "unknown controller 'pid'"),
    (["simulate", "--controller", "vaicam", "--out", "{tmp}/a"], "needs --model"),
    (["simulate", "--controller", "vaicam", "--model", "{tmp}/nope", "--out", "{tmp}/a"], "nope"),
    (["simulate", "--out", "/proc/vaicam-not-writable"], "not writable"),
    (["simulate", "--config", "{tmp}/missing.json", "--out", "{tmp}/a"], "not found"),
    (["train", "--data", "{tmp}/nodata", "--state", "sma", "--out", "{tmp}/m"], "nodata"),
    (["simulate", "--plant", "gazebo", "--out", "{tmp}/a"], "invalid choice"),
    (["experiment", "control", "--force-freqs", "0,2", "--test", "{tmp}/t", "--out", "{tmp}/o"],
     "frequencies"),
    (["experiment", "ma", "--force-freqs", "1", "--out", "{tmp}/o"], "experiment control"),
    (["stability", "--steps", "0"], "positive integer"),
])
def test_bad_input_is_one_line_exit_2(tmp_path, argv, fragment):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    proc = subprocess.run([sys.executable, "-m", "vaicam.cli", *argv], capture_output=True,
                          text=True)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert fragment in lines[0]
    assert "Traceback" not in proc.stderr


def test_unknown_config_key_is_one_line_error(tmp_path):
    cfg_file = tmp_path / "c.json"
    cfg_file.write_text(json.dumps({"dfc": {"kp": 1.0}}))
    proc = subprocess.run([sys.executable, "-m", "vaicam.cli", "simulate", "--config",
                           str(cfg_file), "--out", str(tmp_path / "a")],
                          capture_output=True, text=True)
    assert proc.returncode == 2 and "unknown key 'kp'" in proc.stderr
    assert not (tmp_path / "a" / "metrics.json").exists()


def test_help_lists_commands():
    proc = subprocess.run([sys.executable, "-m", "vaicam.cli", "--help"], capture_output=True,
                          text=True)
    for cmd in ("simulate", "collect", "train", "experiment", "reproduce"):
        assert cmd in proc.stdout


def test_train_refuses_a_dataset_of_another_protocol(tmp_path, capsys):
    from vaicam.rollout.collect import collect

    collect("sma", "quick", tmp_path / "sma", workers=1, progress=False)
    rc = main(["train", "--data", str(tmp_path / "sma"), "--state", "dma", "--out",
                   str(tmp_path / "m"), "--epochs", "1", "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "protocol 'sma'" in err and "--any-protocol" in err
    assert not (tmp_path / "m").exists()


def test_force_reference_below_the_contact_threshold_is_refused(tmp_path, capsys):
    rc = main(["simulate", "--force-mean", "2", "--force-amp", "6", "--out",
                   str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "contact threshold" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "run").exists()


def test_help_ranges_are_the_validated_ones(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "line length [m]; (0, 1.2]" in out
    assert main(["simulate", "--length", "1.3", "--out", "x"]) == 2
    assert "must be <= 1.2" in capsys.readouterr().err


def test_an_eta_reference_that_is_not_run_is_one_line_and_no_folder(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["experiment", "control", "--test", str(tmp_path), "--controllers",
                 "dfc,dfc_tuned", "--eta-reference", "vaicam", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--eta-reference 'vaicam' is not one of" in err[0]
    assert not out.exists()
