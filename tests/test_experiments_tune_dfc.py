"""``vaicam tune-dfc`` (vaicam.experiments.tune_dfc) and the ``dfc_tuned`` controller."""

import pytest

from vaicam import cli
from vaicam.config import default_config, from_dict
from vaicam.control.dfc import dfc_config_for
from vaicam.errors import ConfigError
from vaicam.experiments.tune_dfc import choose, to_markdown, training_plans


def _row(kp, ki, rmse, ok=True):
    return {"gains": {"kp_mpn": kp, "ki_mpns": ki}, "admissible": ok,
            "rmse_mean_n": rmse if ok else None, "stops": 0 if ok else 1,
            "contact_recoveries": 0}


def test_rule_best_inside_the_grid_then_half_its_integral_gain():
    rows = [_row(1e-6, ki, r) for ki, r in ((0.1, 1.0), (0.2, 0.5), (0.4, 0.3), (0.8, 0.6))]
    rows.append(_row(1e-6, 1.6, None, ok=False))
    best, chosen = choose(rows, margin=2.0)
    assert best["gains"]["ki_mpns"] == 0.4 and chosen["gains"]["ki_mpns"] == 0.2
    rep = {"grid": {"kp_mpn": [1e-6], "ki_mpns": [0.1, 0.2, 0.4, 0.8, 1.6]},
           "paper_gains": {"kp_mpn": 1e-6, "ki_mpns": 0.1}, "results": rows, "best": best,
           "chosen_gains": chosen["gains"]}
    md = to_markdown(rep)
    assert "| **0.5000** | 0.3000 (best) | 0.6000 | 1 stop / 0 recov |" in md


def test_rule_refuses_an_optimum_at_the_edge_or_without_a_margin_point():
    edge = [_row(1e-6, 0.1, 1.0), _row(1e-6, 0.2, 0.5)]
    with pytest.raises(ConfigError, match="top of the grid"):
        choose(edge, margin=2.0)
    gap = [_row(1e-6, 0.1, 1.0), _row(1e-6, 0.3, 0.5), _row(1e-6, 0.9, 0.6)]
    with pytest.raises(ConfigError, match="no admissible point"):
        choose(gap, margin=2.0)
    with pytest.raises(ConfigError, match="completed every training plan"):
        choose([_row(1e-6, 0.1, None, ok=False)], margin=2.0)


def test_training_plans_are_the_dma_training_plans_without_exploration():
    plans = training_plans("paper", 0, 10.0)
    assert len(plans) == 20 and all(p.split == "train" and p.name.startswith("dma_")
                                    for p in plans)
    assert all(p.params["exploration_m"] == 0.0 and p.params["duration_s"] <= 10.0
               for p in plans)
    with pytest.raises(ConfigError):
        training_plans("paper", 0, 0.0)


def test_dfc_tuned_is_the_dfc_with_the_tuned_section_gains():
    cfg = from_dict({"episode": {"controller": "dfc_tuned"},
                     "dfc_tuned": {"kp_mpn": 2e-6, "ki_mpns": 0.1}})
    d = dfc_config_for(cfg)
    assert (d.kp_mpn, d.ki_mpns) == (2e-6, 0.1)
    assert d.integral_limit_m == cfg.dfc.integral_limit_m and d.settle_s == cfg.dfc.settle_s
    assert dfc_config_for(default_config()) == default_config().dfc     # the paper's DFC


def test_cli_tune_dfc_rejects_bad_grids_and_durations(tmp_path, capsys):
    out = tmp_path / "tune.json"
    assert cli.main(["tune-dfc", "--out", str(out), "--grid", "speed=1"]) == 2
    assert "unknown gain 'speed'" in capsys.readouterr().err
    assert cli.main(["tune-dfc", "--out", str(out), "--max-duration", "-1"]) == 2


# The rule on a reduced set (the first plans, shortened; three integral gains around the
# documented choice, both kp): it must still pick the gains the config holds for each
# plant profile, which the full runs of docs/dfc_tuned.md chose (a changed plant or loop
# that moves the choice fails here).
REDUCED = {"ideal": {"max_plans": 10, "max_duration_s": 3.0, "ki": (0.256, 0.512, 1.024)},
           "fci": {"max_plans": 6, "max_duration_s": 6.0, "ki": (0.064, 0.128, 0.256)}}


@pytest.mark.parametrize("hardware", sorted(REDUCED))
def test_the_rule_still_picks_the_configured_gains(hardware):
    from vaicam.config import dfc_tuned_section, override
    from vaicam.experiments.tune_dfc import tune_dfc

    r = REDUCED[hardware]
    cfg = override(default_config(), "plant", hardware=hardware)
    rep = tune_dfc("paper", 0, {"kp_mpn": (1e-6, 1e-4), "ki_mpns": r["ki"]}, cfg,
                   r["max_duration_s"], workers=2, max_plans=r["max_plans"])
    section = getattr(cfg, dfc_tuned_section(hardware))
    assert rep["plant_hardware"] == hardware and len(rep["plans"]) == r["max_plans"]
    assert rep["chosen_gains"] == {"kp_mpn": section.kp_mpn, "ki_mpns": section.ki_mpns}
    assert rep["best"]["gains"]["ki_mpns"] == 2 * section.ki_mpns      # the gain margin


def test_dfc_tuned_takes_the_gains_of_the_plant_it_runs_on():
    cfg = from_dict({"episode": {"controller": "dfc_tuned"}, "plant": {"hardware": "fci"}})
    d = dfc_config_for(cfg)
    assert (d.kp_mpn, d.ki_mpns) == (cfg.dfc_tuned_fci.kp_mpn, cfg.dfc_tuned_fci.ki_mpns)
    assert d.ki_mpns != cfg.dfc_tuned.ki_mpns
    assert dfc_config_for(from_dict({"plant": {"hardware": "fci"}})) == cfg.dfc  # paper's DFC
