"""vaicam tune-adaptive: training surfaces only, tune-dfc's rule, a small end-to-end run."""

import json

import pytest

from vaicam.cli import main
from vaicam.errors import ConfigError
from vaicam.experiments.tune_adaptive import choose, to_markdown, training_plans, tune_adaptive
from vaicam.surfaces import SUITE_TRAINING, SUITE_UNSEEN


def test_the_plans_are_the_suite_training_plans_and_never_an_unseen_surface():
    plans = training_plans("quick", 0, 3.0)
    assert plans and all(p.split == "train" for p in plans)
    assert {p.params["surface"] for p in plans} == set(SUITE_TRAINING)
    assert all(p.params["duration_s"] <= 3.0 for p in plans)
    assert all(p.params.get("exploration_m", 0.0) == 0.0 for p in plans)
    some = training_plans("quick", 0, None, ("default", "ramp_0"))
    assert {p.params["surface"] for p in some} == {"default", "ramp_0"}
    with pytest.raises(ConfigError, match="not a training surface"):
        training_plans("quick", 0, 3.0, (SUITE_UNSEEN[0],))


def _row(var, g, rmse, ok=True):
    return {"variant": var, "settings": {"stability_fraction": g}, "admissible": ok,
            "rmse_mean_n": rmse if ok else None, "stops": 0 if ok else 1,
            "contact_recoveries": 0}


def test_the_rule_takes_the_best_variant_at_half_its_fraction():
    rows = [_row("plain", 0.25, 0.5), _row("plain", 0.5, 0.4), _row("plain", 1.0, 0.6),
            _row("feedforward", 0.25, 0.3), _row("feedforward", 0.5, 0.2),
            _row("feedforward", 1.0, 0.9, ok=False)]
    best, chosen = choose(rows, 2.0)
    assert best["variant"] == "feedforward" and best["settings"]["stability_fraction"] == 0.5
    assert chosen["variant"] == "feedforward" and chosen["settings"]["stability_fraction"] == 0.25
    with pytest.raises(ConfigError, match="top of the grid"):
        choose([_row("plain", 0.25, 0.5), _row("plain", 1.0, 0.1)], 2.0)
    with pytest.raises(ConfigError, match="no admissible point"):
        choose([_row("plain", 0.25, 0.5, ok=False), _row("plain", 0.5, 0.1),
                _row("plain", 1.0, 0.3)], 2.0)


def test_a_small_grid_end_to_end_and_the_cli_errors(tmp_path, capsys):
    rep = tune_adaptive("quick", 0, max_duration_s=0.5, workers=1, fractions=(0.125, 0.25, 0.5),
                        variants=("plain",), surfaces=("ramp_1",))
    assert rep["surfaces"] == ["ramp_1"] and len(rep["results"]) == 3
    assert rep["chosen_settings"]["stability_fraction"] == \
        rep["best"]["settings"]["stability_fraction"] / 2
    md = to_markdown(rep)
    assert "| plain |" in md and "**" in md
    json.dumps(rep, allow_nan=False)
    code = main(["tune-adaptive", "--out", str(tmp_path / "t.json"), "--profile", "quick",
                 "--surfaces", "soft"])
    assert code == 2 and not (tmp_path / "t.json").exists()
    assert "not a training surface" in capsys.readouterr().err
