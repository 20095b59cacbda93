"""ONNX export of the ensemble: parity with PyTorch, metadata, predictor, latency, CLI."""

import sys

import numpy as np
import pytest

pytest.importorskip("onnxruntime", reason="needs the 'onnx' extra: pip install 'vaicam[onnx]'")
pytest.importorskip("onnx", reason="needs the 'onnx' extra: pip install 'vaicam[onnx]'")
pytest.importorskip("onnxscript", reason="needs the 'onnx' extra: pip install 'vaicam[onnx]'")

import torch  # noqa: E402
from helpers import train_tiny_dma  # noqa: E402

import vaicam  # noqa: E402
from vaicam import cli  # noqa: E402
from vaicam.ecosystem.onnx_export import (  # noqa: E402
    INPUT_NAME,
    OUTPUT_NAMES,
    OnnxForcePredictor,
    export_onnx,
    onnx_latency_us,
    onnx_parity,
    random_inputs,
    read_metadata,
)
from vaicam.errors import CheckpointError, MissingExtraError  # noqa: E402
from vaicam.ma.checkpoint import load_checkpoint  # noqa: E402

TOL = 1e-5


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("onnx")
    train_tiny_dma(root)
    info = export_onnx(root / "model", root / "dma.onnx")
    return root, info


def test_export_and_parity_on_random_inputs(trained):
    root, info = trained
    assert info["layout"] == "dma" and info["n_in"] == 5 and info["n_out"] == 4
    assert info["max_abs_diff"] <= TOL
    model = load_checkpoint(root / "model")
    for seed, n in ((1, 4096), (2, 1), (3, 61)):
        assert onnx_parity(model, root / "dma.onnx", random_inputs(model, n, seed)) <= TOL


def test_parity_on_recorded_inputs(trained):
    import onnxruntime as ort

    from vaicam.data.episodes import load_dataset
    from vaicam.ma.transitions import build_transitions

    root, _ = trained
    model = load_checkpoint(root / "model")
    # The recorded (s_k, z_cmd_k) of the model's domain (contact rows), as in training.
    X, _ = build_transitions([ep for _, ep in load_dataset(root / "data")], model.layout,
                             stride=7)
    assert X.shape[0] > 5000 and X.dtype == np.float32
    sess = ort.InferenceSession(str(root / "dma.onnx"), providers=["CPUExecutionProvider"])
    mean, std = sess.run(list(OUTPUT_NAMES), {INPUT_NAME: X})
    with torch.no_grad():
        ref_mean, ref_std = model.module.mean_and_spread(torch.from_numpy(X))
    assert mean.shape == (X.shape[0], 4) and std.shape == (X.shape[0], 4)
    assert np.abs(mean - ref_mean.numpy()).max() <= TOL
    assert np.abs(std - ref_std.numpy()).max() <= TOL
    # The fused force prediction of the core (float64 members) agrees too.
    f_mean, f_std = model.predict_delta(X.astype(np.float64))
    np.testing.assert_allclose(mean, f_mean, atol=TOL)
    np.testing.assert_allclose(std, f_std, atol=TOL)


def test_metadata(trained):
    root, _ = trained
    meta = read_metadata(root / "dma.onnx")
    assert meta["vaicam.layout"] == "dma"
    assert meta["vaicam.package_version"] == vaicam.__version__
    assert meta["vaicam.input_columns"] == (
        '["z_m", "zdot_mps", "v_tan_mps", "f_z_n", "z_cmd_m"]')
    assert meta["vaicam.force_index"] == "3"
    src = load_checkpoint(root / "model").metadata
    assert meta["vaicam.source_weights_sha256"] == src["weights_sha256"]


def test_onnx_predictor_matches_the_fast_predictor(trained):
    root, _ = trained
    fast = load_checkpoint(root / "model").predictor()
    onnx_pred = OnnxForcePredictor(root / "dma.onnx", max_candidates=61)
    state = np.array([0.114, 0.001, 0.2, 11.0])
    z = 0.113 + np.linspace(-0.003, 0.003, 61)
    m1, s1, m2, s2 = (np.empty(61) for _ in range(4))
    fast.predict_force(state, z, m1, s1)
    onnx_pred.predict_force(state, z, m2, s2)
    np.testing.assert_allclose(m2, m1, atol=1e-3)
    np.testing.assert_allclose(s2, s1, atol=1e-3)
    with pytest.raises(ValueError, match="candidates"):
        onnx_pred.predict_force(state, np.zeros(62), np.empty(62), np.empty(62))


def test_robot_controller_from_onnx(trained):
    """The ONNX controller chooses what the checkpoint's (numpy) controller chooses, on
    recorded training states (in the model's distribution, so the model is trusted)."""
    from vaicam.control.robot import VaicamRobotController
    from vaicam.data.episodes import load_dataset

    root, _ = trained
    ds = load_dataset(root / "data")
    c = ds.read(ds.episodes("train")[0])
    rows = np.flatnonzero(c["phase"] >= 1)[:400]
    api = VaicamRobotController.from_onnx(root / "dma.onnx")
    ref = VaicamRobotController.from_model(root / "model")   # the same ensemble, numpy path
    chosen = {}
    for ctrl in (api, ref):
        ctrl.reset(float(c["z_m"][rows[0]]))
        out = chosen[id(ctrl)] = []
        w = np.zeros(6)
        for i, k in enumerate(rows):
            pos = np.array([c["x_m"][k], c["y_m"][k], c["z_m"][k]])
            tw = np.array([c["xdot_mps"][k], c["ydot_mps"][k], c["zdot_mps"][k], 0, 0, 0])
            w[2] = -c["f_z_n"][k]
            cmd = ctrl.step(i * 1e-3, pos, tw, w, float(c["f_ref_n"][k]), pos[:2])
            out.append((cmd.residual_m, cmd.fallback, cmd.spread_n))
    assert api.in_contact and np.isfinite(cmd.z_cmd_m)
    a, b = np.array(chosen[id(api)]), np.array(chosen[id(ref)])
    np.testing.assert_array_equal(a[:, :2], b[:, :2])        # same residual, same trust
    assert (b[:, 2] > 0).sum() > 200                          # the model was evaluated ...
    np.testing.assert_allclose(a[:, 2], b[:, 2], atol=1e-3)  # ... and ONNX gave its spread


def test_latency_is_the_median_time_of_one_call_in_microseconds(trained, monkeypatch):
    """The arithmetic of the measurement (how fast ONNX is, is printed by ``vaicam
    export``, not asserted): with a clock that advances 7 us per session call and a
    one-off 1 s stall, the median per-call time is 7 us, on the K candidates asked."""
    from types import SimpleNamespace

    import vaicam.ma.onnx_runtime as rt

    root, _ = trained
    clock = {"t": 0.0, "calls": 0}
    real = rt.open_session

    class Timed:
        def __init__(self, sess):
            self.sess = sess

        def get_modelmeta(self):
            return self.sess.get_modelmeta()

        def run(self, out, feed):
            clock["calls"] += 1
            clock["t"] += 7e-6 + (1.0 if clock["calls"] == 250 else 0.0)
            assert next(iter(feed.values())).shape[0] == 61
            return self.sess.run(out, feed)

    monkeypatch.setattr(rt, "open_session", lambda *a, **k: Timed(real(*a, **k)))
    monkeypatch.setattr(rt, "time", SimpleNamespace(perf_counter=lambda: clock["t"]))
    assert onnx_latency_us(root / "dma.onnx", K=61, n=200) == pytest.approx(7.0)
    assert clock["calls"] == 200 + 200                 # the warm-up, then 10 blocks of 20


def test_cli_export(trained, tmp_path, capsys):
    root, _ = trained
    out = tmp_path / "m.onnx"
    assert cli.main(["export", "--model", str(root / "model"), "--format", "onnx",
                              "--out", str(out), "--latency", "5"]) == 0
    text = capsys.readouterr().out
    assert "max |diff|" in text and "latency, K=5" in text and out.is_file()


def test_errors(trained, tmp_path, monkeypatch, capsys):
    root, _ = trained
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not an onnx file")
    with pytest.raises(CheckpointError, match="cannot be loaded"):
        OnnxForcePredictor(bad)
    assert cli.main(["export", "--model", str(tmp_path / "nope"), "--out",
                              str(tmp_path / "x.onnx")]) == 2
    assert "model folder not found" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if not installed
    with pytest.raises(MissingExtraError, match=r"pip install 'vaicam\[onnx\]'"):
        export_onnx(root / "model", tmp_path / "y.onnx")
    assert cli.main(["export", "--model", str(root / "model"), "--out",
                              str(tmp_path / "y.onnx")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'onnx' extra" in err
