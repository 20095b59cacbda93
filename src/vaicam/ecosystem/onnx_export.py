"""The model approximator as one ONNX graph (for C++, ros2_control, onnxruntime ...).

:func:`export_onnx` traces the checkpoint's own torch module
(:meth:`vaicam.ma.ensemble.BatchedEnsemble.mean_and_spread`: input z-score,
all members' MLPs as batched matmuls, target de-normalisation, mean and
population std over members) with ``torch.onnx.export`` into one graph:

    input   ``state_action``  float32 ``[batch, n_state + 1]``  = (s_k, z_cmd_k), SI units,
            columns in the order of the metadata key ``vaicam.input_columns``
    output  ``delta_s_mean``  float32 ``[batch, n_state]``  mean over members of
            ``delta_s = s_{k+1} - s_k``
    output  ``delta_s_std``   float32 ``[batch, n_state]``  members' std (1/N form)

so the next-step force is ``f_hat = f_z + delta_s_mean[:, force_index]`` and its
uncertainty ``delta_s_std[:, force_index]``. The model's metadata
(``metadata_props``) carries the state layout, the package version, the source
checkpoint's SHA-256 and architecture. :class:`OnnxForcePredictor` runs the
file with onnxruntime behind the :class:`~vaicam.ma.layouts.ForcePredictor`
interface, so the residual optimizer (and
:meth:`~vaicam.ecosystem.robot_api.VaicamRobotController.from_onnx`) can use
it without torch.

Needs the ``onnx`` extra (onnx, onnxruntime, onnxscript for torch's exporter).
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

import vaicam
from vaicam.ecosystem import require
from vaicam.errors import CheckpointError, VaicamError
from vaicam.ma.layouts import StateLayout

FORMAT = "vaicam-ma-ensemble-onnx"
FORMAT_VERSION = 1
INPUT_NAME = "state_action"
OUTPUT_NAMES = ("delta_s_mean", "delta_s_std")
_OUT = list(OUTPUT_NAMES)
_WHAT = "ONNX export"


def _require_onnx(runtime_only: bool = False):
    ort = require("onnxruntime", "onnx", "The ONNX model")
    if runtime_only:
        return None, ort
    onnx = require("onnx", "onnx", _WHAT)
    require("onnxscript", "onnx", _WHAT)  # torch.onnx.export(dynamo=True) needs it
    return onnx, ort


def _load(model_or_dir):
    from vaicam.ma.checkpoint import load_checkpoint
    from vaicam.ma.ensemble import EnsembleModel

    if isinstance(model_or_dir, EnsembleModel):
        return model_or_dir
    return load_checkpoint(model_or_dir)


def _wrapper(module):
    import torch

    class MeanAndSpread(torch.nn.Module):
        """The ensemble's fused prediction and spread (what the ONNX graph computes)."""

        def __init__(self, ensemble: torch.nn.Module) -> None:
            super().__init__()
            self.ensemble = ensemble

        def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return self.ensemble.mean_and_spread(x)

    return MeanAndSpread(module).eval()


def export_onnx(model_dir: str | Path, out_file: str | Path, verify: bool = True) -> dict:
    """Write the ensemble in ``model_dir`` as ``out_file`` (ONNX, normalisation inside).

    Args:
        model_dir: a checkpoint folder from ``vaicam train``.
        out_file: the ``.onnx`` file to write (atomically).
        verify: run onnxruntime against the torch model on random inputs spread
            like the training data and fail if they differ by more than 1e-5.

    Returns:
        ``{"file", "layout", "n_in", "n_out", "members", "opset", "max_abs_diff"}``
        (``max_abs_diff`` is None without ``verify``).
    """
    onnx, _ = _require_onnx()
    import torch

    from vaicam.io import atomic_write_bytes

    model = _load(model_dir)
    module, layout, meta = model.module, model.layout, model.metadata
    wrapper = _wrapper(module)
    example = (module.x_mean + module.x_std * torch.linspace(-1, 1, 3)[:, None]).float()
    quiet = logging.getLogger("torch.onnx")
    old_level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                wrapper, (example,), dynamo=True, input_names=[INPUT_NAME],
                output_names=list(OUTPUT_NAMES),
                dynamic_shapes=({0: torch.export.Dim("batch", min=1)},),
                optimize=True, verbose=False, report=False)
    except Exception as exc:  # noqa: BLE001 - exporter failures become one line
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise VaicamError(f"ONNX export of {model_dir} failed: {first}") from None
    finally:
        quiet.setLevel(old_level)
    proto = program.model_proto
    props = _metadata(layout, module, meta)
    del proto.metadata_props[:]
    for key, value in props.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.doc_string = (
        f"vaicam {layout.name.upper()} model approximator: {module.members} MLPs "
        f"{module.n_in}->{'x'.join(map(str, module.hidden))}->{module.n_out}. "
        f"Input {INPUT_NAME} [batch, {module.n_in}] = {props['vaicam.input_columns']} (SI); "
        f"outputs {OUTPUT_NAMES[0]}, {OUTPUT_NAMES[1]} [batch, {module.n_out}]: mean and std "
        "over members of delta_s = s_(k+1) - s_k.")
    proto.producer_name = "vaicam"
    proto.producer_version = vaicam.__version__
    onnx.checker.check_model(proto)
    atomic_write_bytes(out_file, proto.SerializeToString())
    diff = None
    if verify:
        diff = onnx_parity(model, out_file)
        if not diff <= 1e-5:
            raise VaicamError(f"ONNX export of {model_dir}: onnxruntime differs from the "
                              f"torch model by {diff:.3g} (> 1e-5)")
    opset = next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), None)
    return {"file": str(out_file), "layout": layout.name, "n_in": module.n_in,
            "n_out": module.n_out, "members": module.members, "opset": opset,
            "max_abs_diff": diff}


def _metadata(layout: StateLayout, module, meta: dict[str, Any]) -> dict[str, str]:
    return {
        "vaicam.format": FORMAT,
        "vaicam.format_version": str(FORMAT_VERSION),
        "vaicam.package_version": vaicam.__version__,
        "vaicam.layout": layout.name,
        "vaicam.state_columns": json.dumps(list(layout.state_columns)),
        "vaicam.action_column": layout.action_column,
        "vaicam.input_columns": json.dumps([*layout.state_columns, layout.action_column]),
        "vaicam.force_index": str(layout.force_index),
        "vaicam.outputs": json.dumps({
            OUTPUT_NAMES[0]: "mean over members of delta_s = s_(k+1) - s_k (state columns)",
            OUTPUT_NAMES[1]: "population std over members of delta_s"}),
        "vaicam.members": str(module.members),
        "vaicam.hidden": json.dumps(list(module.hidden)),
        "vaicam.normalization": "inside the graph (z-score of the input, de-normalised output)",
        "vaicam.source_weights_sha256": str(meta.get("weights_sha256", "")),
        "vaicam.source_created_utc": str(meta.get("created_utc", "")),
        "vaicam.source_val_loss": json.dumps(meta.get("val_loss")),
        "vaicam.dataset_fingerprint": json.dumps(meta.get("dataset_fingerprint", {})),
    }


def read_metadata(onnx_file: str | Path) -> dict[str, str]:
    """The ``vaicam.*`` metadata of an exported file (onnxruntime only)."""
    _, ort = _require_onnx(runtime_only=True)
    return dict(_session(ort, onnx_file).get_modelmeta().custom_metadata_map)


def _session(ort, onnx_file: str | Path, threads: int = 1):
    path = Path(onnx_file)
    if not path.is_file():
        raise CheckpointError(f"ONNX model not found: {path} (write one with vaicam export)")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), sess_options=opts,
                                    providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 - invalid/corrupted file: one line
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(f"ONNX model {path} cannot be loaded: {first}") from None


def random_inputs(model, n: int = 4096, seed: int = 0) -> np.ndarray:
    """``(n, n_in)`` float32 inputs spread like the training data (mean +- 3 std)."""
    module = _load(model).module
    rng = np.random.default_rng(seed)
    mu = module.x_mean.detach().double().numpy()
    sd = module.x_std.detach().double().numpy()
    return (mu + sd * rng.uniform(-3.0, 3.0, size=(n, mu.size))).astype(np.float32)


def onnx_parity(model, onnx_file: str | Path, X: np.ndarray | None = None) -> float:
    """Max |onnxruntime - torch| over both outputs on ``X`` (default: random inputs)."""
    import torch

    _, ort = _require_onnx(runtime_only=True)
    model = _load(model)
    X = random_inputs(model) if X is None else np.ascontiguousarray(X, dtype=np.float32)
    sess = _session(ort, onnx_file)
    got_mean, got_std = sess.run(list(OUTPUT_NAMES), {INPUT_NAME: X})
    with torch.no_grad():
        ref_mean, ref_std = model.module.mean_and_spread(torch.from_numpy(X))
    return float(max(np.abs(got_mean - ref_mean.numpy()).max(),
                     np.abs(got_std - ref_std.numpy()).max()))


def _layout_from(meta: dict[str, str], path: Path) -> StateLayout:
    from vaicam.ma.layouts import get_layout

    if meta.get("vaicam.format") != FORMAT:
        raise CheckpointError(f"{path} is not a vaicam ONNX model (no vaicam.format "
                              "metadata); export one with vaicam export")
    layout = get_layout(meta.get("vaicam.layout", ""))
    if json.loads(meta.get("vaicam.state_columns", "[]")) != list(layout.state_columns):
        raise CheckpointError(f"{path}: state columns disagree with layout {layout.name!r}")
    return layout


class OnnxForcePredictor:
    """:class:`~vaicam.ma.layouts.ForcePredictor` over an exported file (onnxruntime).

    Args:
        onnx_file: from :func:`export_onnx`.
        max_candidates: largest K per call (the input buffer is preallocated).
        threads: onnxruntime intra-op threads (1 = the control loop's core only).
    """

    def __init__(self, onnx_file: str | Path, max_candidates: int = 256, threads: int = 1):
        _, ort = _require_onnx(runtime_only=True)
        self.path = Path(onnx_file)
        self._sess = _session(ort, self.path, threads)
        self.metadata = dict(self._sess.get_modelmeta().custom_metadata_map)
        self.layout = _layout_from(self.metadata, self.path)
        ns = self.layout.n_state
        self._fi = self.layout.force_index
        self._x = np.zeros((int(max_candidates), ns + 1), dtype=np.float32)
        self._views: dict[int, np.ndarray] = {}
        self.max_candidates = int(max_candidates)
        self._ns = ns

    def predict_force(self, state: np.ndarray, z_cmd: np.ndarray, out_mean: np.ndarray,
                      out_spread: np.ndarray) -> None:
        K = z_cmd.shape[0]
        if not 1 <= K <= self.max_candidates:
            raise ValueError(f"got {K} candidates; this predictor was built for "
                             f"1..{self.max_candidates}")
        x = self._views.get(K)
        if x is None:
            x = self._views[K] = self._x[:K]
        x[:, :self._ns] = state
        x[:, self._ns] = z_cmd
        mean, std = self._sess.run(_OUT, {INPUT_NAME: x})
        np.add(mean[:, self._fi], state[self._fi], out=out_mean[:K])
        out_spread[:K] = std[:, self._fi]


def onnx_latency_us(onnx_file: str | Path, K: int = 61, n: int = 2000, seed: int = 0) -> float:
    """Median single-thread onnxruntime latency of one call with K candidates [us].

    The input is one plausible contact state (z = 0.095 m, f_z = 12 N, v = 0.2 m/s)
    with K setpoints over +-3 mm, as the residual optimizer asks each step
    (the same set-up as :func:`vaicam.ma.predictor.time_predict`); the calls are
    timed in 10 blocks of ``n / 10`` after a warm-up.
    """
    _, ort = _require_onnx(runtime_only=True)
    sess = _session(ort, onnx_file, threads=1)
    layout = _layout_from(dict(sess.get_modelmeta().custom_metadata_map), Path(onnx_file))
    values = {"z_m": 0.095, "zdot_mps": 0.0, "v_tan_mps": 0.2, "f_z_n": 12.0}
    x = np.zeros((K, layout.n_state + 1), dtype=np.float32)
    for i, name in enumerate(layout.state_columns):
        x[:, i] = values.get(name, 0.0)
    rng = np.random.default_rng(seed)
    x[:, -1] = 0.093 + np.linspace(-0.003, 0.003, K) + 1e-6 * rng.random(K)
    feed = {INPUT_NAME: x}
    for _ in range(min(200, n)):
        sess.run(_OUT, feed)
    block = max(1, n // 10)
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        for _ in range(block):
            sess.run(_OUT, feed)
        times.append((time.perf_counter() - t0) / block)
    return float(np.median(times) * 1e6)
