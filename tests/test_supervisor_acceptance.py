"""The acceptance rule on tuning lines (seed 1000, never the test lines): a supervised
controller is never worse than its fallback DFC by more than 5 % in any cell, on the
default table and on Experiment III's surfaces (:mod:`vaicam.experiments.supervision`).

Here the models are drawn by numpy from a seed (no training): a model that knows nothing,
the case the supervisor exists for. The unsupervised controllers on the same models show
that the rule is not met by default (it can fail). The trained models' case is checked on
the quick profile's models (tests/test_experiments_reproduce.py).
"""

import pytest

from vaicam.experiments.digests import seeded_model
from vaicam.experiments.supervision import ACCEPT_MAX, acceptance, run_acceptance
from vaicam.ma.layouts import DMA, SMA

MODELS = {"sma": seeded_model(SMA, seed=3), "dma": seeded_model(DMA, seed=3)}
LINES = {"speeds": (0.05, 0.4), "max_duration_s": 0.6, "workers": 1}


@pytest.fixture(scope="module")
def result():
    return run_acceptance(MODELS, controllers=("dfc", "oracle_safe", "vaicam_safe"), **LINES)


def test_supervised_controllers_are_never_worse_than_their_dfc_by_more_than_5_percent(result):
    assert result["not_completed"] == 0 and result["invariant_violations"] == 0
    for surface, acc in result["acceptance"].items():
        assert set(acc) == {"oracle_safe", "vaicam_safe"}, surface
        for name, a in acc.items():
            assert a["fallback"] == "dfc"
            assert a["holds"] and a["max"] <= ACCEPT_MAX, (surface, name, a["ratio"])
    # the checks that made them fall back are counted per cell
    fired = [k for s in result["surfaces"] for cell in result["checks"]["vaicam_safe"][s]
             for k in cell]
    assert "model_error" in fired


def test_without_the_supervisor_the_same_models_break_the_rule(result):
    free = run_acceptance(MODELS, controllers=("dfc", "oracle", "vaicam"),
                          surfaces=("default",), **LINES)
    rmse = {c: free["rmse_n"][c]["default"] for c in free["controllers"]}
    assert rmse["dfc"] == result["rmse_n"]["dfc"]["default"]          # the same lines
    ratio = acceptance({"dfc": rmse["dfc"], "vaicam_safe": rmse["vaicam"],
                        "oracle_safe": rmse["oracle"]}, ("oracle_safe", "vaicam_safe"))
    assert any(not a["holds"] for a in ratio.values()), ratio
