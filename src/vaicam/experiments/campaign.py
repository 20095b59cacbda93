"""The fault campaign (``vaicam faults``): every fault x controller x seed x model seed, on one line.

Every fault of :data:`CAMPAIGN` (plus a fault-free baseline) x {dfc, oracle_safe,
vaicam_safe} (the supervised ORACLE and VAICAM; the paper's unsupervised ``oracle`` and
``vaicam`` may be asked for) x seeds, in parallel (:func:`vaicam.runner.run_tasks`), on one line
(0.2 m/s, sinusoidal force 12 +- 3 N at 0.5 Hz), writing ``faults.json`` and
``faults.md``. Model faults on the DFC are run too (it has no model: they must
change nothing) and marked not applicable. The faults themselves (grammar,
injector) are :mod:`vaicam.rollout.faults`.

Survival must not depend on one model: the learned controllers run with models
of ``model_seeds`` training seeds (the same data, trained with seeds 0, 1, ...;
:func:`vaicam.experiments.models.ensure_seeded_models`), and a case (fault x
controller x seed) survives only if it survives with every one of them. Per
case the campaign reports, over the model seeds, the peak true normal force, the
slowest time to fallback, the chatter metrics (:mod:`vaicam.control.chatter`), the
RMSE against the reading the controller used (``rmse_n``, the supervisor's held
value during a hold) and against the true contact force (``rmse_true_n``, what the
robot felt), and how often the safety nets acted (force ceiling, speed envelope,
tare).

The campaign runs with ``safety.supervisor.chatter_response = "fallback"`` (the
chatter response on; the experiments keep the paper's method, ``"detect"``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from vaicam.config import default_config
from vaicam.errors import ConfigError, VaicamError
from vaicam.io import jsonable
from vaicam.registry import layout_of
from vaicam.rollout.faults import MODEL_KINDS, parse_fault

#: The campaign's faults (spec strings; ``none`` is the fault-free baseline).
CAMPAIGN: tuple[str, ...] = (
    "none",
    "dropout:steps=1", "dropout:steps=3", "dropout:steps=20", "dropout:steps=100",
    "nan_force:value=nan", "nan_force:value=inf", "nan_state:steps=5",
    "spike:value=50", "spike:value=-50", "spike:value=200", "spike:value=-200",
    "drift:rate=-5,duration=2", "drift:rate=10,duration=inf", "bias:value=-5",
    "frozen:duration=0.5", "delay:lag=1",
    "nan_model:steps=100", "garbage_model:duration=0.5",
    "ood_speed:speed=1.0", "surface_drop:drop=0.005",
    "stiffness:scale=0.5", "stiffness:scale=2",
)
CONTROLLERS = ("dfc", "oracle_safe", "vaicam_safe")
#: What ``--controllers`` may name: the default ones and the paper's unsupervised forms.
ALLOWED = (*CONTROLLERS, "oracle", "vaicam")
#: The campaign's line per profile: (speed m/s, length m).
CAMPAIGN_LINES = {"quick": (0.2, 0.6), "paper": (0.2, 1.2)}
#: Chatter responses the campaign may run with (``safety.supervisor.chatter_response``).
CHATTER_RESPONSES = ("fallback", "detect", "off")
_MODELS: dict[str, Any] = {}  # per-process cache of loaded checkpoints
#: Per-episode values a case record carries (from the episode metrics).
_RECORD_KEYS = ("status", "invariant_violations", "fallback_steps", "sensor_hold_steps",
                "faults_detected", "time_to_fallback_ms", "rmse_n", "rmse_true_n", "max_f_z_n",
                "max_ood_ratio", "max_spread_n", "governor_steps", "speed_envelope_mps",
                "chatter_reaction_ms",
                "speed_beyond_steps", "speed_reaction_ms", "chatter_steps",
                "chatter_fallback_steps", "max_force_hf_rms_n", "force_hf_rms_n",
                "residual_flips_per_s", "rate_limit_hits", "tares_n", "f_bias_n",
                "supervisor_limits", "wall_time_s")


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
    """Worker: one fault x controller x seed x model; returns the episode's case record.

    ``task = (spec, controller, seed, cfg_dict, model_dir[, model_seed])``.
    """
    from vaicam.config import from_dict
    from vaicam.control.optimizer import ResidualOptimizer
    from vaicam.control.supervisor import survived
    from vaicam.rollout.episode import run_episode
    from vaicam.rollout.metrics import columns_digest

    spec, controller, seed, cfg_d, model_dir, *rest = task
    cfg = from_dict(cfg_d)
    faults = [] if spec == "none" else [parse_fault(spec)]
    optimizer = layout = None
    if controller != "dfc":
        predictor = _load_model(model_dir, layout_of(controller)).predictor()
        optimizer, layout = ResidualOptimizer(cfg.optimizer, predictor), predictor.layout
    case: dict[str, Any] = {"fault": spec, "controller": controller, "seed": seed,
                            "model_seed": rest[0] if rest else 0, "model": model_dir or None,
                            "applicable": not (controller == "dfc" and any(
                                f.kind in MODEL_KINDS for f in faults))}
    t0 = time.perf_counter()
    try:
        res = run_episode(cfg, optimizer=optimizer, layout=layout, faults=faults)
    except VaicamError as exc:       # e.g. no contact: not a defined end state
        case.update(dict.fromkeys(_RECORD_KEYS), survived=False, status=f"error: {exc}",
                    invariant_violations={}, faults_detected={},
                    wall_time_s=time.perf_counter() - t0)
        return case
    m = res.metrics
    case["columns_sha256"] = columns_digest(res.columns)
    case.update({k: m.get(k) for k in _RECORD_KEYS}, survived=survived(m))
    return case


def _max(values):
    vals = [v for v in values if v is not None]
    return max(vals) if vals else None


def aggregate(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One case per fault x controller x seed over its model seeds (task order kept).

    ``survived``: with every model seed; ``model_seeds_survived`` how many did; the
    peak force, time to fallback, chatter metrics and counts are the worst over the
    model seeds, the RMSEs their mean; ``statuses`` lists each model seed's end state.
    """
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["fault"], r["controller"], r["seed"]), []).append(r)
    out = []
    for (fault, ctrl, seed), rs in groups.items():
        ok = [bool(r["survived"]) for r in rs]
        det: dict[str, int] = {}
        for r in rs:
            for k, v in (r.get("faults_detected") or {}).items():
                det[k] = max(det.get(k, 0), int(v))
        viol: dict[str, int] = {}
        for r in rs:
            for k, v in (r.get("invariant_violations") or {}).items():
                viol[k] = max(viol.get(k, 0), int(v))
        rmse = [r["rmse_n"] for r in rs if r.get("rmse_n") is not None]
        rmse_t = [r["rmse_true_n"] for r in rs if r.get("rmse_true_n") is not None]
        case = {"fault": fault, "controller": ctrl, "seed": seed,
                "applicable": rs[0]["applicable"], "model_seeds": len(rs),
                "model_seeds_survived": sum(ok), "survived": all(ok),
                "statuses": [r["status"] for r in rs], "status": rs[0]["status"]
                if len({r["status"] for r in rs}) == 1 else "mixed",
                "invariant_violations": viol, "faults_detected": det,
                "rmse_n": sum(rmse) / len(rmse) if rmse else None,
                "rmse_true_n": sum(rmse_t) / len(rmse_t) if rmse_t else None}
        for k in ("max_f_z_n", "time_to_fallback_ms", "speed_reaction_ms",
                  "chatter_reaction_ms", "max_force_hf_rms_n",
                  "force_hf_rms_n", "residual_flips_per_s", "chatter_steps",
                  "chatter_fallback_steps", "governor_steps", "fallback_steps",
                  "sensor_hold_steps", "rate_limit_hits", "max_ood_ratio", "max_spread_n"):
            case[k] = _max(r.get(k) for r in rs)
        out.append(case)
    return out


def _validate(profile, seeds, model_seeds, controllers, faults, chatter_response) -> list[str]:
    if profile not in CAMPAIGN_LINES:
        raise ConfigError(f"profile must be one of {', '.join(CAMPAIGN_LINES)}, got {profile!r}")
    for name, v in (("--seeds", seeds), ("--model-seeds", model_seeds)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
    bad = [c for c in controllers if c not in ALLOWED]
    if bad:
        raise ConfigError(f"unknown controller {bad[0]!r}; valid: {', '.join(ALLOWED)}")
    if chatter_response not in CHATTER_RESPONSES:
        raise ConfigError(f"chatter response must be one of {', '.join(CHATTER_RESPONSES)}, "
                          f"got {chatter_response!r}")
    specs = list(faults) if faults else list(CAMPAIGN)
    for s in specs:
        if s != "none":
            parse_fault(s)
    return specs


def run_campaign(out: str | Path, *, seeds: int = 1, profile: str = "quick",
                 sma: str | Path | None = None, dma: str | Path | None = None,
                 workers: int | None = None, faults: Sequence[str] | None = None,
                 controllers: Sequence[str] = CONTROLLERS, progress: bool = True,
                 epochs: int | None = None, cfg=None, model_seeds: int = 1,
                 chatter_response: str = "fallback",
                 models_from: str | Path | None = None) -> dict[str, Any]:
    """Run the fault campaign and write ``OUT/faults.json`` and ``OUT/faults.md``.

    Args:
        out: output folder (created once the arguments are valid; locked while running).
        seeds: seeds per fault x controller (sensor noise, garbage model).
        profile: ``quick`` (0.6 m line) or ``paper`` (1.2 m line).
        sma, dma: model folders; missing ones are trained (quick data) into OUT/models.
        workers: parallel episodes (None = all cores).
        faults: spec strings to run (default :data:`CAMPAIGN`); ``none`` = baseline.
        controllers: subset of dfc, oracle_safe, vaicam_safe, oracle, vaicam.
        epochs: training epochs of missing models (default 10 quick / cfg's otherwise).
        cfg: base configuration of every case and of models trained here (default:
            the paper's).
        model_seeds: training seeds of the learned controllers' models (trained here;
            with ``sma``/``dma`` given it must be 1).
        chatter_response: ``safety.supervisor.chatter_response`` of every case.
        models_from: a ``vaicam reproduce`` run whose models to use (``models/sma``,
            ``models/dma`` and, for ``model_seeds`` > 1, ``models/<layout>-train<k>`` as
            ``reproduce --model-seeds`` writes them) instead of training quick ones.
    """
    from vaicam.config import override, to_dict
    from vaicam.io import atomic_write_json, atomic_write_text, output_folder
    from vaicam.runner import run_tasks

    specs = _validate(profile, seeds, model_seeds, controllers, faults, chatter_response)
    if model_seeds > 1 and (sma is not None or dma is not None):
        raise ConfigError("--model-seeds > 1 trains one model per seed: leave out --sma/--dma")
    if models_from is not None and (sma is not None or dma is not None):
        raise ConfigError("give --models-from or --sma/--dma, not both")
    from vaicam.ma.checkpoint import load_checkpoint

    for layout, d in (("sma", sma), ("dma", dma)):
        if d is not None:
            load_checkpoint(d, expected_layout=layout)     # before the folder exists
    run_models = _run_models(models_from, model_seeds) if models_from is not None else None
    base = override(cfg or default_config(), "safety",
                    supervisor={"chatter_response": chatter_response})
    with output_folder(out) as out:
        t0 = time.perf_counter()
        model_of = _campaign_models(out, controllers, profile, cfg, sma, dma, workers,
                                    progress, epochs, model_seeds, run_models)
        tasks = [(spec, ctrl, seed, to_dict(_episode_cfg(profile, ctrl, seed, base)),
                  str(mdir) if mdir else "", k)
                 for spec in specs for ctrl in controllers for seed in range(seeds)
                 for k, mdir in enumerate(model_of[ctrl])]
        records = run_tasks(run_case, tasks, workers=workers, desc="fault campaign",
                            progress=progress)
        cases = aggregate(records)
        result = {"profile": profile, "seeds": seeds, "model_seeds": model_seeds,
                  "chatter_response": chatter_response, "controllers": list(controllers),
                  "faults": specs,
                  "models": {c: [str(d) for d in model_of[c]] for c in controllers
                             if c != "dfc"},
                  "summary": summarize(cases), "cases": cases, "episodes": records,
                  "wall_time_s": round(time.perf_counter() - t0, 2)}
        atomic_write_json(out / "faults.json", jsonable(result))
        atomic_write_text(out / "faults.md", campaign_markdown(result))
    return result


def _run_models(run: str | Path, model_seeds: int) -> dict[str, list[Path]]:
    """The models of a ``vaicam reproduce`` run, one per training seed (checked to load)."""
    from vaicam.experiments.models import model_folder
    from vaicam.ma.checkpoint import load_checkpoint

    out = {}
    for layout in ("sma", "dma"):
        out[layout] = [model_folder(Path(run), layout, k) for k in range(model_seeds)]
        for d in out[layout]:
            if not (d / "model.json").is_file():
                raise ConfigError(f"--models-from {run}: no model {d} (run 'vaicam reproduce "
                                  f"--model-seeds {model_seeds}' there first)")
            load_checkpoint(d, expected_layout=layout)
    return out


def _campaign_models(out: Path, controllers, profile, cfg, sma, dma, workers, progress,
                     epochs, model_seeds, run_models=None) -> dict[str, list]:
    """Model folders per controller (the DFC: one empty entry)."""
    model_of: dict[str, list] = {"dfc": [None]}
    if not any(c != "dfc" for c in controllers):
        return model_of
    if run_models is not None:
        for c in controllers:
            if c != "dfc":
                model_of[c] = run_models[layout_of(c)]
        return model_of
    from vaicam.experiments.models import ensure_seeded_models

    base = cfg or default_config()
    if epochs is None and profile == "quick":
        epochs = min(10, base.ensemble.epochs)
    given = {k: v for k, v in (("sma", sma), ("dma", dma)) if v is not None}
    dirs = ensure_seeded_models(out, ("sma", "dma"), "quick", base, range(model_seeds),
                                workers=workers, progress=progress, given=given,
                                epochs=epochs)
    for c in controllers:
        if c != "dfc":
            model_of[c] = dirs[layout_of(c)]
    return model_of


def summarize(cases: Sequence[dict[str, Any]]) -> dict[str, Any]:
    ttf = [(c["time_to_fallback_ms"], c) for c in cases if c.get("time_to_fallback_ms") is not None]
    slowest = max(ttf, key=lambda t: t[0]) if ttf else None
    peak = max(cases, key=lambda c: c.get("max_f_z_n") or 0.0) if cases else None
    return {"survived": sum(bool(c["survived"]) for c in cases), "total": len(cases),
            "failed": [f"{c['fault']} / {c['controller']} / seed {c['seed']}"
                       for c in cases if not c["survived"]],
            "slowest_time_to_fallback_ms": slowest[0] if slowest else None,
            "slowest_case": (f"{slowest[1]['fault']} / {slowest[1]['controller']}"
                             if slowest else None),
            "peak_force_n": peak.get("max_f_z_n") if peak else None,
            "peak_case": f"{peak['fault']} / {peak['controller']}" if peak else None,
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
    ms = result.get("model_seeds", 1)
    lines = [
        "# Fault-injection campaign", "",
        f"Profile `{result['profile']}`, {result['seeds']} seed(s), {ms} model seed(s), "
        f"controllers {', '.join(result['controllers'])}, chatter response "
        f"`{result.get('chatter_response', 'fallback')}`; {s['survived']}/{s['total']} cases "
        f"survived; peak true force {fmt_value(s.get('peak_force_n'))} N "
        f"({s.get('peak_case') or '—'}); slowest time to fallback/hold: "
        f"{fmt_value(s['slowest_time_to_fallback_ms'])} ms ({s['slowest_case'] or '—'}). "
        f"Wall time {result['wall_time_s']:.0f} s.", "",
        "*Survived*: with every model seed, no output invariant violated at any step (finite "
        "commands, torque and torque-rate limits, |r| <= rho, true normal force <= the "
        "limit, tip in the workspace) and the episode ended completed or safely stopped. "
        "Per case the worst over the model seeds: *peak N* the true normal force, *t_fb* ms "
        "from fault onset to the first period with the residual at 0 (fallback), the "
        "command held, a re-approach of a lost surface, or a safe stop (— = never: no "
        "reaction was needed or possible), *t_chat* to the first period the chatter "
        "response held the residual at 0; *v-env ms* from the first period beyond the "
        "model's speed envelope to the fallback; *HF N* the force's content near 500 Hz "
        "over the line (RMS of the true force's second difference / sqrt 6; sensor noise "
        "alone: 0.05 N), *flips/s* sign changes of the residual increment per second, "
        "*chat* periods the chatter detector was active, *gov* periods the force ceiling "
        "bound; *RMSE* against the reading the controller used (the held value during a "
        "hold), *RMSE true* against the true contact force (mean over the model seeds). "
        "Faults start 1 s after the line start unless stated; `ood_speed`, `stiffness` "
        "and `bias` act on the whole episode (see `vaicam.rollout.faults`).", "",
        "| fault | controller | survived | status | violations | peak N | t_fb ms | "
        "t_chat ms | v-env ms | HF N | flips/s | chat | gov | detected | RMSE N | "
        "RMSE true N |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in result["cases"]:
        lines.append(_case_row(c, result["seeds"] > 1))
    if s["failed"]:
        lines += ["", "Not survived: " + "; ".join(s["failed"])]
    lines += _rmse_beside_dfc(result)
    return "\n".join(lines) + "\n"


def _rmse_beside_dfc(result: dict[str, Any]) -> list[str]:
    """Per fault, each controller's RMSE against the true force (mean over the seeds and
    model seeds) and its ratio to the DFC's under the same fault."""
    ctrls = result["controllers"]
    if "dfc" not in ctrls or len(ctrls) < 2:
        return []
    by: dict[tuple, list[float]] = {}
    for c in result["cases"]:
        if c.get("rmse_true_n") is not None:
            by.setdefault((c["fault"], c["controller"]), []).append(c["rmse_true_n"])
    mean = {k: sum(v) / len(v) for k, v in by.items()}
    others = [c for c in ctrls if c != "dfc"]
    lines = ["", "RMSE against the true contact force under each fault [N] (mean over the "
             "seeds and model seeds), and each learned controller's ratio to the DFC:", "",
             "| fault | dfc | " + " | ".join(f"{c} | {c} / dfc" for c in others) + " |",
             "|---|---|" + "---|---|" * len(others)]
    for spec in result["faults"]:
        d = mean.get((spec, "dfc"))
        cells = [fmt_value(d, 3)]
        for c in others:
            v = mean.get((spec, c))
            cells += [fmt_value(v, 3), fmt_value(v / d if v is not None and d else None, 2)]
        lines.append(f"| `{spec}` | " + " | ".join(cells) + " |")
    return lines


def _case_row(c: dict[str, Any], show_seed: bool) -> str:
    viol = sum(int(v) for v in (c.get("invariant_violations") or {}).values())
    det = ", ".join(f"{k} {v}" for k, v in sorted((c.get("faults_detected") or {}).items()))
    name = c["fault"] + ("" if c["applicable"] else " (n/a)")
    seed = f" s{c['seed']}" if show_seed else ""
    n, ok = c.get("model_seeds", 1), c.get("model_seeds_survived", int(bool(c["survived"])))
    surv = ("yes" if c["survived"] else "**NO**") + (f" ({ok}/{n})" if n > 1 else "")
    return (f"| `{name}` | {c['controller']}{seed} | {surv} | {c['status']} | {viol} | "
            f"{fmt_value(c.get('max_f_z_n'))} | {fmt_value(c.get('time_to_fallback_ms'))} | "
            f"{fmt_value(c.get('chatter_reaction_ms'))} | "
            f"{fmt_value(c.get('speed_reaction_ms'))} | "
            f"{fmt_value(c.get('force_hf_rms_n'), 2)} | "
            f"{fmt_value(c.get('residual_flips_per_s'), 0)} | {fmt_value(c.get('chatter_steps'))} "
            f"| {fmt_value(c.get('governor_steps'))} | {det or '—'} | "
            f"{fmt_value(c.get('rmse_n'), 3)} | {fmt_value(c.get('rmse_true_n'), 3)} |")
