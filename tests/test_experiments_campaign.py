"""The fault campaign (vaicam.experiments.campaign): every case survives, the CLI, and
determinism across runs and worker counts."""

import json

import pytest

from vaicam import cli
from vaicam.config import default_config, from_dict, override, to_dict
from vaicam.control.supervisor import INVARIANTS
from vaicam.experiments.campaign import run_campaign, run_case
from vaicam.runner import run_tasks

NO_VIOLATION = dict.fromkeys(INVARIANTS, 0)
#: Training config of the campaign's models in these tests: tiny and quick.
TINY = {"ensemble": {"hidden": [32, 32], "epochs": 2}}


# --------------------------------------------------------------------- campaign

@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """A campaign subset that trains its own (tiny) SMA and DMA models into DIR/models."""
    out = tmp_path_factory.mktemp("faults")
    faults = ["none", "dropout:steps=20", "spike:value=200", "nan_model:steps=50",
              "surface_drop"]
    result = run_campaign(out, seeds=1, faults=faults, workers=2, progress=False,
                          cfg=from_dict(TINY), model_seeds=2)
    return out, result


def test_campaign_writes_cases_and_every_case_survives(campaign):
    out, result = campaign
    data = json.loads((out / "faults.json").read_text())
    for name in ("sma", "dma", "sma-train1", "dma-train1"):      # 2 training seeds each
        assert (out / "models" / name / "model.json").is_file()
    cases = data["cases"]
    assert len(cases) == 5 * 3
    # one episode per model seed for the learned controllers, aggregated per case
    assert len(data["episodes"]) == 5 * (1 + 2 + 2)
    assert {c["model_seeds"] for c in cases if c["controller"] != "dfc"} == {2}
    assert data["chatter_response"] == "fallback"
    for c in cases:
        eps = [e for e in data["episodes"] if (e["fault"], e["controller"]) ==
               (c["fault"], c["controller"])]
        assert c["survived"] == all(e["survived"] for e in eps)
        assert c["max_f_z_n"] == max(e["max_f_z_n"] for e in eps)
        assert {"rmse_true_n", "force_hf_rms_n", "residual_flips_per_s",
                "governor_steps"} <= set(c)
    keys = {"fault", "controller", "seed", "survived", "invariant_violations", "fallback_steps",
            "time_to_fallback_ms"}
    assert all(keys <= set(c) for c in cases)
    failed = [(c["fault"], c["controller"], c["status"], c["invariant_violations"])
              for c in cases if not c["survived"]]
    assert not failed
    assert data["summary"]["survived"] == data["summary"]["total"] == 15
    by = {(c["fault"], c["controller"]): c for c in cases}
    assert by[("none", "vaicam_safe")]["time_to_fallback_ms"] is None
    assert by[("spike:value=200", "oracle_safe")]["time_to_fallback_ms"] == 0.0
    assert by[("nan_model:steps=50", "vaicam_safe")]["fallback_steps"] >= 50
    assert not by[("nan_model:steps=50", "dfc")]["applicable"]
    md = (out / "faults.md").read_text()
    assert "15/15 cases survived" in md and "| `surface_drop" in md
    assert "2 model seed(s)" in md and "RMSE true N" in md and "yes (2/2)" in md
    assert "| fault | dfc | oracle_safe | oracle_safe / dfc | vaicam_safe |" in md


def test_campaign_cli_reuses_models_and_reports(campaign, capsys, monkeypatch):
    out, _ = campaign
    dest = out / "cli"
    rc = cli.main(["faults", "--out", str(dest), "--sma", str(out / "models" / "sma"),
                   "--dma", str(out / "models" / "dma"), "--fault", "spike:value=-50",
                   "--controllers", "dfc,vaicam_safe", "--workers", "1", "--no-progress"])
    assert rc == 0
    assert "4/4 cases survived" in capsys.readouterr().out      # baseline + the fault, x2
    cases = json.loads((dest / "faults.json").read_text())["cases"]
    spike = "spike:start=1,steps=1,value=-50"        # specs are recorded in full
    assert [c["fault"] for c in cases] == ["none", "none", spike, spike]
    with pytest.raises(SystemExit) as exc:
        cli.main(["faults", "--out", str(dest), "--fault", "spike:value=0"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "non-zero" in err[0]
    assert cli.main(["faults", "--out", str(dest), "--seeds", "0", "--no-progress"]) == 2


def test_same_seed_is_bit_identical_across_runs_and_worker_counts(campaign):
    out, _ = campaign
    cfg_d = to_dict(override(default_config(), "episode", speed_mps=0.2, length_m=0.3))
    models = {"dfc": "", "vaicam_safe": str(out / "models" / "dma")}
    tasks = []
    for spec, ctrl in (("none", "dfc"), ("garbage_model:start=0.5,duration=0.2", "vaicam_safe"),
                       ("spike:start=0.5,value=200", "vaicam_safe")):
        c = dict(cfg_d, episode=dict(cfg_d["episode"], controller=ctrl, seed=3))
        tasks.append((spec, ctrl, 3, c, models[ctrl]))
    one = run_tasks(run_case, tasks, workers=1, progress=False)
    again = run_tasks(run_case, tasks, workers=1, progress=False)
    two = run_tasks(run_case, tasks, workers=2, progress=False)

    def strip(cases):
        return [{k: v for k, v in c.items() if k != "wall_time_s"} for c in cases]

    assert strip(one) == strip(again) == strip(two)
    assert len({c["columns_sha256"] for c in one}) == 3


def test_campaign_on_a_runs_models_of_several_seeds(campaign, tmp_path):
    """--models-from RUN: the run's models/<layout> and models/<layout>-train<k>."""
    from vaicam.errors import ConfigError

    out, _ = campaign
    res = run_campaign(tmp_path / "c", faults=["none"], controllers=("dfc", "vaicam_safe"),
                       models_from=out, model_seeds=2, workers=1, progress=False)
    assert res["models"]["vaicam_safe"] == [str(out / "models" / "dma"),
                                            str(out / "models" / "dma-train1")]
    assert res["summary"]["survived"] == res["summary"]["total"] == 2
    with pytest.raises(ConfigError, match="no model"):
        run_campaign(tmp_path / "d", faults=["none"], models_from=out, model_seeds=3,
                     progress=False)
    with pytest.raises(ConfigError, match="not both"):
        run_campaign(tmp_path / "e", faults=["none"], models_from=out,
                     sma=out / "models" / "sma", progress=False)
