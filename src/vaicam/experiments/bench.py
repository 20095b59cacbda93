"""``vaicam bench``: speed of the physics, the DFC loop and the VAICAM control step.

All figures of one report come from one run on one process, so their ratios are
meaningful on a noisy machine. The VAICAM step (DFC + optimizer + ensemble,
physics excluded) is timed by replaying the measurements of a closed-loop
VAICAM test episode through fresh controllers, once with the fast search
(``coarse_to_fine``) and once with the dense reference grid; the argmin
agreement compares both searches on exactly the same inputs at every step.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from vaicam.config import VaicamConfig, default_config, override
from vaicam.control.force_controller import ForceTrackingController
from vaicam.control.optimizer import ResidualOptimizer
from vaicam.plant.plant import Plant
from vaicam.rollout.episode import run_episode, start_configuration


def bench_mj_step(cfg: VaicamConfig, n: int = 5000) -> float:
    """Raw ``mj_step`` of the scene with the tip resting on the table [us/step]."""
    plant = Plant(cfg.plant)
    z = cfg.plant.table_height_m + cfg.plant.tip_radius_m
    q0, _ = start_configuration(plant, 0.45, 0.0, z)
    plant.reset(q0)
    m, d = plant.model, plant.data
    d.ctrl[:7] = d.qfrc_bias[:7]
    for _ in range(200):
        mujoco.mj_step(m, d)
    t0 = time.perf_counter()
    for _ in range(n):
        mujoco.mj_step(m, d)
    return (time.perf_counter() - t0) / n * 1e6


def bench_dfc(cfg: VaicamConfig) -> dict[str, float]:
    """Closed-loop DFC episode (physics + impedance + DFC + safety + logging) [us/step]."""
    c = override(cfg, "episode", controller="dfc", speed_mps=0.2, length_m=1.0)
    res = run_episode(c)
    m = res.metrics
    return {"dfc_step_us": m["wall_time_s"] / m["steps"] * 1e6,
            "dfc_realtime_factor": m["realtime_factor"]}


def _replay(cfg: VaicamConfig, predictor, cols: dict[str, np.ndarray], search: str):
    """Feed recorded measurements to a fresh controller; time each contact step."""
    opt = ResidualOptimizer(override(cfg, "optimizer", search=search).optimizer, predictor)
    ctrl = ForceTrackingController(cfg, opt, predictor.layout)
    ctrl.reset(cols["z_cmd_m"][0])
    contact = np.flatnonzero(cols["phase"] >= 1)
    z, zd, v, f, fr = (cols[k] for k in ("z_m", "zdot_mps", "v_tan_mps", "f_z_n", "f_ref_n"))
    for k in range(contact[0]):  # approach: same contact detection as the recording
        ctrl.step(z[k], zd[k], v[k], f[k], fr[k])
    times = np.empty(contact.size)
    res = np.empty(contact.size)
    clock = time.perf_counter_ns
    for i, k in enumerate(contact):
        t0 = clock()
        ctrl.step(z[k], zd[k], v[k], f[k], fr[k])
        times[i] = clock() - t0
        res[i] = ctrl.residual
    return times / 1e3, res, opt


def _agreement(cfg: VaicamConfig, predictor, cols: dict[str, np.ndarray]) -> float:
    """Fraction of recorded steps where coarse-to-fine lands within one dense cell."""
    fast = ResidualOptimizer(override(cfg, "optimizer", search="coarse_to_fine").optimizer,
                             predictor)
    dense = ResidualOptimizer(override(cfg, "optimizer", search="dense").optimizer, predictor)
    layout = predictor.layout
    seg = np.flatnonzero(cols["phase"] >= 1)[1:]
    state = np.zeros(layout.n_state)
    cell = 2 * cfg.optimizer.rho_m / (cfg.optimizer.grid_points - 1)
    hits = 0
    for k in seg:
        for i, name in enumerate(layout.state_columns):
            state[i] = cols[name][k]
        for o in (fast, dense):
            o.set_previous(cols["residual_m"][k - 1], cols["z_cmd_m"][k - 1])
        x_f = cols["x_f_m"][k]
        r_fast = fast.step(state, x_f, cols["f_ref_n"][k])
        r_dense = dense.step(state, x_f, cols["f_ref_n"][k])
        hits += abs(r_fast - r_dense) <= cell * (1 + 1e-9)
    return hits / max(1, seg.size)


def _default_model(cfg: VaicamConfig, workdir: Path):
    """A DMA ensemble of the paper's architecture trained briefly on quick-profile data."""
    from vaicam.ma.checkpoint import load_checkpoint
    from vaicam.ma.pipeline import train_model
    from vaicam.rollout.collect import collect

    collect("dma", "quick", workdir / "dma", workers=1, cfg=cfg, progress=False)
    train_model(workdir / "dma", "dma", workdir / "model",
                cfg=override(cfg, "ensemble", epochs=10), progress=False, threads=1)
    return load_checkpoint(workdir / "model", expected_layout="dma")


def bench_training(cfg: VaicamConfig, n: int = 20_000, epochs: int = 2) -> float:
    """Training throughput of the paper's ensemble on synthetic data [transitions/s]."""
    from vaicam.ma.layouts import DMA
    from vaicam.ma.train import train_ensemble

    rng = np.random.default_rng(0)
    X = rng.normal(size=(n, 5)).astype(np.float32)
    Y = (X[:, :4] * 0.1 + 0.01 * rng.normal(size=(n, 4))).astype(np.float32)
    ec = override(cfg, "ensemble", epochs=epochs).ensemble
    t0 = time.perf_counter()
    train_ensemble(X, Y, X[:2000], Y[:2000], DMA, ec, seed=0, progress=False, threads=1)
    return n * epochs / (time.perf_counter() - t0)


def _onnx_latency(model_dir: Path, tmp: Path) -> float | None:
    """onnxruntime single-thread latency of one 61-candidate batch (None without the extra)."""
    try:
        from vaicam.ecosystem.onnx_export import export_onnx, onnx_latency_us
    except ImportError:
        return None
    try:
        export_onnx(model_dir, tmp / "model.onnx")
    except Exception:  # the 'onnx' extra is optional
        return None
    return onnx_latency_us(tmp / "model.onnx", K=61, n=1000)


def run_bench(model_dir: str | Path | None = None, cfg: VaicamConfig | None = None,
              speed_mps: float = 0.3, length_m: float = 0.6) -> dict[str, Any]:
    """Run every measurement (one process, one thread) and return the report."""
    import torch

    from vaicam.control.builders import make_residual_controller
    from vaicam.ma.checkpoint import load_checkpoint
    from vaicam.ma.predictor import time_predict

    torch.set_num_threads(1)
    cfg = cfg or default_config()
    report: dict[str, Any] = {"machine": platform.processor() or platform.machine(),
                              "cpus": os.cpu_count(), "threads": 1}
    report["mj_step_us"] = bench_mj_step(cfg)
    report.update(bench_dfc(cfg))
    with tempfile.TemporaryDirectory() as tmp:
        if model_dir is None:
            model = _default_model(cfg, Path(tmp))
            model_path = Path(tmp) / "model"
        else:
            model = load_checkpoint(model_dir, expected_layout="dma")
            model_path = Path(model_dir)
        report["onnx_predict_us_k61"] = _onnx_latency(model_path, Path(tmp))
    report["model"] = str(model_dir) if model_dir else "DMA trained 10 epochs on quick data"
    ep_cfg = override(cfg, "episode", controller="vaicam", speed_mps=speed_mps,
                      length_m=length_m, force_mean_n=12.0, force_amp_n=4.0, force_freq_hz=0.3)
    optimizer, layout = make_residual_controller(
        override(ep_cfg, "optimizer", search="coarse_to_fine"), None, model=model)
    closed = run_episode(override(ep_cfg, "optimizer", search="coarse_to_fine"),
                         optimizer=optimizer, layout=layout)
    cols = closed.columns
    predictor = model.predictor()
    t_fast, _, opt_fast = _replay(ep_cfg, predictor, cols, "coarse_to_fine")
    t_dense, _, _ = _replay(ep_cfg, predictor, cols, "dense")
    report["vaicam_step_us_p50"] = float(np.percentile(t_fast, 50))
    report["vaicam_step_us_p99"] = float(np.percentile(t_fast, 99))
    report["dense_step_us_p50"] = float(np.percentile(t_dense, 50))
    report["dense_step_us_p99"] = float(np.percentile(t_dense, 99))
    report["closed_loop_steps"] = int(t_fast.size)
    report["argmin_agreement"] = _agreement(ep_cfg, predictor, cols)
    report["predict_us"] = {f"K={k}": time_predict(predictor, k, n=1000) for k in (61, 15, 7)}
    report["train_transitions_per_s"] = bench_training(cfg)
    report["ratio_dense_over_vaicam_p50"] = report["dense_step_us_p50"] / report[
        "vaicam_step_us_p50"]
    report["ratio_dfc_over_mj_step"] = report["dfc_step_us"] / report["mj_step_us"]
    return report


def format_report(r: dict[str, Any]) -> str:
    rows = [("raw mj_step", f"{r['mj_step_us']:.1f} us"),
            ("DFC closed-loop step (physics incl.)", f"{r['dfc_step_us']:.1f} us "
             f"({r['dfc_realtime_factor']:.1f}x real time)"),
            ("VAICAM step p50 / p99 (coarse-to-fine)",
             f"{r['vaicam_step_us_p50']:.1f} / {r['vaicam_step_us_p99']:.1f} us"),
            ("dense-grid step p50 / p99", f"{r['dense_step_us_p50']:.1f} / "
             f"{r['dense_step_us_p99']:.1f} us"),
            ("argmin agreement (within one dense cell)", f"{r['argmin_agreement']:.4f}"),
            ("ensemble predict (numpy), K = 61 / 15 / 7",
             " / ".join(f"{v:.1f}" for v in r["predict_us"].values()) + " us"),
            ("ensemble predict (onnxruntime), K = 61",
             f"{r['onnx_predict_us_k61']:.1f} us" if r.get("onnx_predict_us_k61") else "n/a"),
            ("training throughput", f"{r['train_transitions_per_s']:.0f} transitions/s"),
            ("dense / VAICAM p50", f"{r['ratio_dense_over_vaicam_p50']:.2f}x"),
            ("DFC step / mj_step", f"{r['ratio_dfc_over_mj_step']:.2f}x")]
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)
