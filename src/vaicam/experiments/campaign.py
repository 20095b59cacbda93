"""The fault campaign (``vaicam faults``): every fault x controller x seed, on one line.

Every fault of :data:`CAMPAIGN` (plus a fault-free baseline) x {dfc, oracle,
vaicam} x seeds, in parallel (:func:`vaicam.runner.run_tasks`), on one line
(0.2 m/s, sinusoidal force 12 +- 3 N at 0.5 Hz), writing ``faults.json`` and
``faults.md``. Model faults on the DFC are run too (it has no model: they must
change nothing) and marked not applicable. The faults themselves (grammar,
injector) are :mod:`vaicam.rollout.faults`.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vaicam.config import default_config
from vaicam.errors import ConfigError, VaicamError
from vaicam.io import jsonable
from vaicam.rollout.faults import MODEL_KINDS, parse_fault

#: The campaign's faults (spec strings; ``none`` is the fault-free baseline).
CAMPAIGN: tuple[str, ...] = (
    "none",
    "dropout:steps=1", "dropout:steps=3", "dropout:steps=20", "dropout:steps=100",
    "nan_force:value=nan", "nan_force:value=inf", "nan_state:steps=5",
    "spike:value=50", "spike:value=-50", "spike:value=200", "spike:value=-200",
    "drift:rate=-5,duration=2", "frozen:duration=0.5", "delay:lag=1",
    "nan_model:steps=100", "garbage_model:duration=0.5",
    "ood_speed:speed=1.0", "surface_drop:drop=0.005",
)
CONTROLLERS = ("dfc", "oracle", "vaicam")
#: The campaign's line per profile: (speed m/s, length m).
CAMPAIGN_LINES = {"quick": (0.2, 0.6), "paper": (0.2, 1.2)}
_MODELS: dict[str, Any] = {}  # per-process cache of loaded checkpoints


def _episode_cfg(profile: str, controller: str, seed: int, base=None):
    from vaicam.config import default_config, from_dict

    speed, length = CAMPAIGN_LINES[profile]
    return from_dict({"episode": {"controller": controller, "seed": seed, "speed_mps": speed,
                                  "length_m": length, "force_mean_n": 12.0, "force_amp_n": 3.0,
                                  "force_freq_hz": 0.5, "force_phase_rad": 0.0}},
                     base or default_config())


def _load_model(model_dir: str, layout: str):
    from vaicam.ma.checkpoint import load_checkpoint

    key = f"{model_dir}:{layout}"
    if key not in _MODELS:
        _MODELS[key] = load_checkpoint(model_dir, expected_layout=layout)
    return _MODELS[key]


def run_case(task: tuple) -> dict[str, Any]:
    """Worker: one fault x controller x seed; returns the case record."""
    from vaicam.config import from_dict
    from vaicam.control.optimizer import ResidualOptimizer
    from vaicam.control.supervisor import InputStats, survived
    from vaicam.rollout.episode import run_episode

    spec, controller, seed, cfg_d, model_dir = task
    cfg = from_dict(cfg_d)
    faults = [] if spec == "none" else [parse_fault(spec)]
    optimizer = stats = None
    layout = None
    if controller != "dfc":
        model = _load_model(model_dir, {"oracle": "sma", "vaicam": "dma"}[controller])
        predictor = model.predictor()
        optimizer, layout = ResidualOptimizer(cfg.optimizer, predictor), predictor.layout
        stats = InputStats.from_metadata(model.metadata)
    case: dict[str, Any] = {"fault": spec, "controller": controller, "seed": seed,
                            "applicable": not (controller == "dfc" and any(
                                f.kind in MODEL_KINDS for f in faults))}
    t0 = time.perf_counter()
    try:
        res = run_episode(cfg, optimizer=optimizer, layout=layout, faults=faults,
                          input_stats=stats)
    except VaicamError as exc:       # e.g. no contact: not a defined end state
        case.update(survived=False, status=f"error: {exc}", invariant_violations={},
                    fallback_steps=0, sensor_hold_steps=0, faults_detected={},
                    time_to_fallback_ms=None, rmse_n=None, max_f_z_n=None,
                    wall_time_s=time.perf_counter() - t0)
        return case
    m = res.metrics
    from vaicam.rollout.metrics import columns_digest

    case["columns_sha256"] = columns_digest(res.columns)
    case.update(survived=survived(m), status=m["status"],
                invariant_violations=m["invariant_violations"],
                fallback_steps=m["fallback_steps"], sensor_hold_steps=m["sensor_hold_steps"],
                faults_detected=m["faults_detected"],
                time_to_fallback_ms=m["time_to_fallback_ms"], rmse_n=m["rmse_n"],
                max_f_z_n=m["max_f_z_n"], max_ood_ratio=m["max_ood_ratio"],
                max_spread_n=m["max_spread_n"], wall_time_s=m["wall_time_s"])
    return case


def run_campaign(out: str | Path, seeds: int = 1, profile: str = "quick",
                 sma: str | Path | None = None, dma: str | Path | None = None,
                 workers: int | None = None, faults: Sequence[str] | None = None,
                 controllers: Sequence[str] = CONTROLLERS, progress: bool = True,
                 epochs: int | None = None, cfg=None) -> dict[str, Any]:
    """Run the fault campaign and write ``OUT/faults.json`` and ``OUT/faults.md``.

    Args:
        out: output folder.
        seeds: seeds per fault x controller (sensor noise, garbage model).
        profile: ``quick`` (0.6 m line) or ``paper`` (1.2 m line).
        sma, dma: model folders; missing ones are trained (quick data) into OUT/models.
        workers: parallel episodes (None = all cores).
        faults: spec strings to run (default :data:`CAMPAIGN`); ``none`` = baseline.
        controllers: subset of dfc, oracle, vaicam.
        epochs: training epochs of missing models (default 10 quick / cfg's otherwise).
        cfg: base configuration of every case and of models trained here (default:
            the paper's).
    """
    from vaicam.config import to_dict
    from vaicam.io import atomic_write_json, atomic_write_text, ensure_writable_dir
    from vaicam.runner import run_tasks

    if profile not in CAMPAIGN_LINES:
        raise ConfigError(f"profile must be one of {', '.join(CAMPAIGN_LINES)}, got {profile!r}")
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ConfigError(f"--seeds must be an integer >= 1, got {seeds!r}")
    bad = [c for c in controllers if c not in CONTROLLERS]
    if bad:
        raise ConfigError(f"unknown controller {bad[0]!r}; valid: {', '.join(CONTROLLERS)}")
    specs = list(faults) if faults else list(CAMPAIGN)
    for s in specs:
        if s != "none":
            parse_fault(s)
    out = ensure_writable_dir(out)
    t0 = time.perf_counter()
    needs_models = any(c != "dfc" for c in controllers)
    sma_dir = dma_dir = None
    if needs_models:
        from vaicam.experiments.models import ensure_models

        if epochs is None and profile == "quick":
            epochs = min(10, (cfg or default_config()).ensemble.epochs)
        given = {k: v for k, v in (("sma", sma), ("dma", dma)) if v is not None}
        dirs = ensure_models(out, ("sma", "dma"), "quick", cfg or default_config(),
                             workers=workers, progress=progress, given=given, epochs=epochs)
        sma_dir, dma_dir = dirs["sma"], dirs["dma"]
    model_of = {"dfc": "", "oracle": str(sma_dir), "vaicam": str(dma_dir)}
    tasks = [(spec, ctrl, seed, to_dict(_episode_cfg(profile, ctrl, seed, cfg)), model_of[ctrl])
             for spec in specs for ctrl in controllers for seed in range(seeds)]
    cases = run_tasks(run_case, tasks, workers=workers, desc="fault campaign",
                      progress=progress)
    summary = summarize(cases)
    result = {"profile": profile, "seeds": seeds, "controllers": list(controllers),
              "faults": specs, "models": {"sma": model_of["oracle"] or None,
                                          "dma": model_of["vaicam"] or None},
              "summary": summary, "cases": cases,
              "wall_time_s": round(time.perf_counter() - t0, 2)}
    atomic_write_json(out / "faults.json", jsonable(result))
    atomic_write_text(out / "faults.md", campaign_markdown(result))
    return result


def summarize(cases: Sequence[dict[str, Any]]) -> dict[str, Any]:
    ttf = [(c["time_to_fallback_ms"], c) for c in cases if c.get("time_to_fallback_ms") is not None]
    slowest = max(ttf, key=lambda t: t[0]) if ttf else None
    return {"survived": sum(bool(c["survived"]) for c in cases), "total": len(cases),
            "failed": [f"{c['fault']} / {c['controller']} / seed {c['seed']}"
                       for c in cases if not c["survived"]],
            "slowest_time_to_fallback_ms": slowest[0] if slowest else None,
            "slowest_case": (f"{slowest[1]['fault']} / {slowest[1]['controller']}"
                             if slowest else None),
            "undetected_faults": sorted({f"{c['fault']} / {c['controller']}" for c in cases
                                         if c["fault"] != "none" and c["applicable"]
                                         and c.get("time_to_fallback_ms") is None})}


def fmt_value(v: Any, nd: int = 1) -> str:
    """A table cell: None as a dash, floats with ``nd`` decimals."""
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def campaign_markdown(result: dict[str, Any]) -> str:
    s = result["summary"]
    lines = [
        "# Fault-injection campaign", "",
        f"Profile `{result['profile']}`, {result['seeds']} seed(s), controllers "
        f"{', '.join(result['controllers'])}; {s['survived']}/{s['total']} cases survived; "
        f"slowest time to fallback/hold: {fmt_value(s['slowest_time_to_fallback_ms'])} ms "
        f"({s['slowest_case'] or '—'}). Wall time {result['wall_time_s']:.0f} s.", "",
        "*Survived*: no output invariant violated at any step (finite commands, torque and "
        "torque-rate limits, |r| <= rho, true normal force <= the limit, tip in the "
        "workspace) and the episode ended completed or safely stopped. "
        "*t_fb*: ms from fault onset to the first period with the residual at 0 (fallback), "
        "the command held, a re-approach of a lost surface, or a safe stop; — = never (no "
        "reaction was needed or possible: a one-period delay, a slow drift within the "
        "limits, a model fault on the DFC). Faults start 1 s after the line start unless "
        "stated; `ood_speed` starts with the line (see `vaicam.rollout.faults`).", "",
        "| fault | controller | survived | status | violations | fallback steps | "
        "hold steps | t_fb ms | detected | RMSE N | max f_z N |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in result["cases"]:
        viol = sum(int(v) for v in (c.get("invariant_violations") or {}).values())
        det = ", ".join(f"{k} {v}" for k, v in sorted((c.get("faults_detected") or {}).items()))
        name = c["fault"] + ("" if c["applicable"] else " (n/a)")
        seed = f" s{c['seed']}" if result["seeds"] > 1 else ""
        lines.append(
            f"| `{name}` | {c['controller']}{seed} | {'yes' if c['survived'] else '**NO**'} | "
            f"{c['status']} | {viol} | {c['fallback_steps']} | {c['sensor_hold_steps']} | "
            f"{fmt_value(c['time_to_fallback_ms'])} | {det or '—'} | {fmt_value(c['rmse_n'], 3)} | "
            f"{fmt_value(c['max_f_z_n'])} |")
    if s["failed"]:
        lines += ["", "Not survived: " + "; ".join(s["failed"])]
    return "\n".join(lines) + "\n"
