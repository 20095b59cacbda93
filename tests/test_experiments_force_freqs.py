"""Experiment II's --force-freqs variant (run_force_freqs): every test line with its force
sine at each frequency, one Experiment II per frequency and a summary."""

import json

from vaicam.config import from_dict
from vaicam.data.protocols import EpisodePlan, plan_protocol


def test_each_frequency_reruns_the_test_lines_with_that_sine(tmp_path, monkeypatch):
    from vaicam.experiments.experiment_control import freq_folder, run_force_freqs
    from vaicam.rollout import collect as collect_mod

    cfg = from_dict({"dfc": {"settle_s": 0.3}, "plant": {"hardware": "fci"}})
    tiny = [EpisodePlan(p.name, p.split, p.motion, p.seed, {**p.params, "length_m": 0.1})
            for p in plan_protocol("test", "quick") if p.params["speed_mps"] >= 0.2][:2]
    monkeypatch.setattr(collect_mod, "plan_protocol", lambda *a, **k: tiny)
    collect_mod.collect("test", "quick", tmp_path / "test", workers=1, cfg=cfg, progress=False)
    freqs = (1.0, 5.0)
    s = run_force_freqs(None, None, tmp_path / "test", tmp_path / "ff", freqs, workers=1,
                        progress=False, controllers=("dfc", "dfc_tuned"))
    assert s["freqs_hz"] == [1.0, 5.0] and s["plant_hardware"] == "fci"
    for f in freqs:
        ctl = json.loads((tmp_path / "ff" / freq_folder(f) / "control.json").read_text())
        assert ctl["force_freq_hz"] == f and ctl["plant_hardware"] == "fci"
        key = json.loads(next((tmp_path / "ff" / freq_folder(f) / "episodes" / "dfc")
                              .iterdir()).read_text())["key"]
        assert key["plan"]["params"]["force_freq_hz"] == f     # the line ran at f, not its own
    # a faster sine is harder to track, for the paper's slow DFC above all
    dfc, tuned = s["rmse_true_mean_n"]["dfc"], s["rmse_true_mean_n"]["dfc_tuned"]
    assert dfc[1] > dfc[0] and tuned[1] > tuned[0] and tuned[1] < dfc[1]
    assert "force sine [Hz]" in (tmp_path / "ff" / "table_force_freqs.md").read_text()
