"""Local processes (1 or 2 workers) and a local 2-CPU Ray instance give identical results."""

import json

import pytest

from vaicam.config import default_config, override
from vaicam.data.episodes import load_dataset
from vaicam.rollout.collect import collect
from vaicam.runner import get_executor

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def small_study(tmp_path_factory):
    """A quick test set and a tiny SMA model, collected with the local executor."""
    from vaicam.ma.pipeline import train_model

    root = tmp_path_factory.mktemp("exec")
    collect("test", "quick", root / "test", workers=2, progress=False)
    collect("sma", "quick", root / "sma", workers=2, progress=False)
    train_model(root / "sma", "sma", root / "model",
                cfg=override(default_config(), "ensemble", epochs=2), progress=False, threads=1)
    return root


def _shas(path):
    return [(e["file"], e["sha256"]) for e in load_dataset(path).episodes()]


def test_one_and_two_workers_write_identical_datasets(small_study, tmp_path):
    collect("test", "quick", tmp_path / "w1", workers=1, progress=False)
    assert _shas(tmp_path / "w1") == _shas(small_study / "test")


def test_ray_executor_matches_the_local_one(small_study, tmp_path):
    pytest.importorskip("ray", reason="Ray is optional: pip install 'vaicam[ray]'")
    from vaicam.experiments.experiment_control import run_experiment_control

    ray_exec = get_executor("ray", workers=2)
    try:
        collect("test", "quick", tmp_path / "ray", progress=False, executor=ray_exec)
        assert _shas(tmp_path / "ray") == _shas(small_study / "test")
        model = small_study / "model"
        kw = {"controllers": ("oracle",), "progress": False}
        via_ray = run_experiment_control(model, model, small_study / "test", tmp_path / "c_ray",
                                         executor=ray_exec, **kw)
    finally:
        ray_exec.close()
    local = run_experiment_control(model, model, small_study / "test", tmp_path / "c_local",
                                   workers=2, **kw)
    assert json.dumps(via_ray, sort_keys=True) == json.dumps(local, sort_keys=True)
