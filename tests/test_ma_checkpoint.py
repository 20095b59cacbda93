"""Checkpoint round trip and every hostile input giving a one-line CheckpointError."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save as st_save

import vaicam
from vaicam.config import EnsembleConfig
from vaicam.errors import CheckpointError
from vaicam.ma.checkpoint import load_checkpoint, save_checkpoint
from vaicam.ma.ensemble import BatchedEnsemble, EnsembleModel
from vaicam.ma.layouts import DMA, SMA, StateLayout

HIDDEN = (16, 12)


def make_model(layout: StateLayout, seed: int = 0) -> EnsembleModel:
    rng = np.random.default_rng(seed)
    module = BatchedEnsemble(layout.n_state + 1, layout.n_state, HIDDEN, 3,
                             generator=torch.Generator().manual_seed(seed))
    X = np.column_stack([0.095 + 0.002 * rng.standard_normal((200, layout.n_state)),
                         0.093 + 0.003 * rng.standard_normal(200)])
    module.set_normalization(X, 1e-3 * rng.standard_normal((200, layout.n_state)))
    return EnsembleModel(module, layout)


HISTORY = {"train_loss": [1.0, 0.5], "val_loss": [0.9, 0.6], "lr": [1e-3, 1e-3],
           "best_epoch": 1, "best_val_loss": 0.6, "wall_time_s": 1.0, "n_train": 200,
           "n_val": 50}


def save(model: EnsembleModel, path: Path) -> Path:
    return save_checkpoint(model, path, model.layout, EnsembleConfig(hidden=HIDDEN), HISTORY,
                           {"dataset": "synthetic", "sha256": "0" * 64}, extra={"note": "test"})


@pytest.fixture
def ckpt(tmp_path) -> tuple[EnsembleModel, Path]:
    model = make_model(SMA)
    return model, save(model, tmp_path / "sma")


def expect_error(path: Path, *patterns: str, **kw) -> str:
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(path, **kw)
    msg = str(info.value)
    assert "\n" not in msg, "messages are one line"
    for p in patterns:
        assert p in msg, f"{p!r} not in {msg!r}"
    return msg


def test_round_trip_is_bit_exact(ckpt):
    model, path = ckpt
    assert sorted(p.name for p in path.iterdir()) == ["model.json", "model.safetensors"]
    loaded = load_checkpoint(path, expected_layout="sma")
    assert loaded.layout is SMA
    for (ka, a), (kb, b) in zip(model.module.state_dict().items(),
                                loaded.module.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(a, b)
    X = np.column_stack([np.full((9, 3), 0.095), np.linspace(0.09, 0.096, 9)])
    for got, want in zip(loaded.predict_delta(X), model.predict_delta(X), strict=True):
        np.testing.assert_array_equal(got, want)
    meta = loaded.metadata
    assert meta["package_version"] == vaicam.__version__
    assert meta["layout"] == {"name": "sma", "state_columns": list(SMA.state_columns),
                              "action_column": "z_cmd_m", "force_index": 2}
    assert meta["best_epoch"] == 1 and meta["val_loss"] == 0.6
    assert meta["training_config"]["hidden"] == list(HIDDEN)
    assert meta["dataset_fingerprint"]["dataset"] == "synthetic"
    assert meta["tensors"]["weights.0"]["shape"] == [3, 4, 16]
    assert len(meta["normalization"]["x_std"]) == 4
    # the file itself is also accepted in place of the folder
    load_checkpoint(path / "model.json")


def test_layout_mismatch_names_the_model_to_train(ckpt):
    _, path = ckpt
    for expected in ("dma", "vaicam"):
        expect_error(path, "has layout 'sma' (ORACLE)", "controller 'vaicam' needs a 'dma' model",
                     "vaicam train --state dma", expected_layout=expected)
    dma_path = save(make_model(DMA), path.parent / "dma")
    expect_error(dma_path, "has layout 'dma' (VAICAM)", "controller 'oracle' needs a 'sma'",
                 expected_layout="oracle")
    load_checkpoint(dma_path, expected_layout="vaicam")


def test_missing_folder_and_files(ckpt, tmp_path):
    _, path = ckpt
    expect_error(tmp_path / "nope", "not found")
    (path / "model.safetensors").unlink()
    expect_error(path, "model.safetensors is missing")
    (path / "model.json").unlink()
    expect_error(path, "model.json is missing")


def test_truncated_weights(ckpt):
    _, path = ckpt
    f = path / "model.safetensors"
    data = f.read_bytes()
    for n in (len(data) // 2, 20, 4, 0):
        f.write_bytes(data[:n])
        expect_error(path, "model.safetensors is not a valid safetensors file")


def test_flipped_bytes_in_header_and_payload(ckpt):
    _, path = ckpt
    f = path / "model.safetensors"
    data = bytearray(f.read_bytes())
    header_len = int.from_bytes(data[:8], "little")
    for pos in (2, 8, 9, 8 + header_len // 2):          # size field, '{', inside the JSON
        bad = bytearray(data)
        bad[pos] ^= 0xFF
        f.write_bytes(bytes(bad))
        expect_error(path, "model.safetensors")
    bad = bytearray(data)
    bad[-3] ^= 0x01                                       # a weight's bits: caught by SHA-256
    f.write_bytes(bytes(bad))
    expect_error(path, "SHA-256 differs")


class _Marker:
    """Unpickling this would create a file: proof that nothing is unpickled."""

    def __init__(self, target: str):
        self.target = target

    def __reduce__(self):
        return (Path.touch, (Path(self.target),))


def test_pickle_renamed_to_safetensors_is_rejected_without_unpickling(ckpt, tmp_path):
    model, path = ckpt
    marker = tmp_path / "unpickled"
    blob = pickle.dumps({"state": model.module.state_dict(), "evil": _Marker(str(marker))})
    (path / "model.safetensors").write_bytes(blob)
    expect_error(path, "not a valid safetensors file")
    assert not marker.exists()
    torch.save(model.module.state_dict(), path / "model.safetensors")  # torch's zip pickle
    expect_error(path, "not a valid safetensors file")


def edit_json(path: Path, fn) -> None:
    meta = json.loads((path / "model.json").read_text())
    fn(meta)
    (path / "model.json").write_text(json.dumps(meta))      # json.dumps writes NaN as NaN


def test_nan_and_bad_statistics_in_json(ckpt):
    _, path = ckpt
    good = (path / "model.json").read_text()
    edit_json(path, lambda m: m["normalization"]["x_std"].__setitem__(1, float("nan")))
    expect_error(path, "'x_std'", "NaN")
    (path / "model.json").write_text(good)
    edit_json(path, lambda m: m["normalization"]["x_mean"].__setitem__(0, float("-inf")))
    expect_error(path, "'x_mean'", "NaN/inf")
    (path / "model.json").write_text(good)
    edit_json(path, lambda m: m["normalization"]["y_std"].__setitem__(0, None))
    expect_error(path, "'y_std'")
    (path / "model.json").write_text(good)
    edit_json(path, lambda m: m["normalization"].__setitem__("y_mean", [0.0]))
    expect_error(path, "'y_mean'", "list of 3")


def test_statistics_that_disagree_with_the_weights_file(ckpt):
    _, path = ckpt
    edit_json(path, lambda m: m["normalization"]["y_mean"].__setitem__(0, 123.0))
    expect_error(path, "'y_mean'", "disagrees")


def test_invalid_json_and_missing_keys(ckpt):
    _, path = ckpt
    good = (path / "model.json").read_text()
    (path / "model.json").write_text(good[: len(good) // 2])
    expect_error(path, "model.json is not valid JSON")
    (path / "model.json").write_text(good)
    edit_json(path, lambda m: m.pop("normalization"))
    expect_error(path, "lacks key(s) 'normalization'")
    (path / "model.json").write_text("[1, 2]")
    expect_error(path, "JSON object")
    (path / "model.json").write_text(good)
    edit_json(path, lambda m: m.__setitem__("format_version", 99))
    expect_error(path, "newer")
    (path / "model.json").write_text(good)
    edit_json(path, lambda m: m["layout"].__setitem__("name", "xyz"))
    expect_error(path, "unknown state layout 'xyz'")


def test_shape_mismatch(ckpt):
    model, path = ckpt
    good = (path / "model.json").read_text()
    # model.json describes another architecture than the weights file holds
    edit_json(path, lambda m: m["architecture"].__setitem__("hidden", [16, 8]))
    expect_error(path, "shape")
    (path / "model.json").write_text(good)
    edit_json(path, lambda m: m["tensors"]["weights.1"].__setitem__("shape", [3, 16, 13]))
    expect_error(path, "'weights.1'", "shape")
    # a consistent-looking file (checksum updated) whose tensors have other shapes
    (path / "model.json").write_text(good)
    tensors = {k: v.contiguous() for k, v in model.module.state_dict().items()}
    tensors["weights.1"] = torch.zeros(3, 16, 13)
    blob = st_save(tensors)
    (path / "model.safetensors").write_bytes(blob)
    import hashlib

    edit_json(path, lambda m: m.__setitem__("weights_sha256", hashlib.sha256(blob).hexdigest()))
    expect_error(path, "tensor 'weights.1'", "[3, 16, 13]", "[3, 16, 12]")


def test_save_refuses_inconsistent_input(tmp_path):
    model = make_model(SMA)
    with pytest.raises(CheckpointError, match="layout"):
        save_checkpoint(model, tmp_path / "x", DMA, EnsembleConfig(), HISTORY, {})
    with torch.no_grad():
        model.module.weights[0][0, 0, 0] = float("nan")
    with pytest.raises(CheckpointError, match="non-finite"):
        save_checkpoint(model, tmp_path / "y", SMA, EnsembleConfig(), HISTORY, {})
