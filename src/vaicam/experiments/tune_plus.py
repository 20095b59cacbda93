"""Choose the VAICAM+ variant on a tuning set (no test-set information; docs/vaicam_plus.md).

Tuning set: line episodes from ``plan_test(SIZES["paper"], seed=1000)`` -- the test
distribution (speeds, force references) with other seeds than the test set
(seed 0) -- the first ``n_per_speed`` per tuning speed, lines shortened to
``min(length, max_length_m, v * max_duration_s)``. Every variant runs on the same
episodes with the same DMA model; VAICAM (controller ``vaicam``) is the baseline.

Stage 1 varies one addition at a time (``STAGE1``); stage 2 combines the best
setting of every family that beat VAICAM by more than ``min_gain`` on the
objective. Objective: the mean over speeds >= ``goal_speed_mps`` of
``RMSE(variant) / RMSE(VAICAM)`` (per-speed means over the episodes); admissible
only with zero invariant violations, every episode completed, and no tuning speed
worse than VAICAM by more than ``max_loss`` (relative). The chosen variant is the
admissible one with the lowest objective (VAICAM+ with everything off if none).
"""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from vaicam.config import VaicamConfig, default_config, from_dict, to_dict
from vaicam.control.phases import LINE
from vaicam.data.protocols import SIZES, EpisodePlan, plan_test
from vaicam.io import atomic_write_json

TUNE_SEED = 1000
TUNE_SPEEDS_MPS = (0.05, 0.20, 0.30, 0.40, 0.50)

#: Stage 1: one family at a time; name -> optimizer_plus overrides.
STAGE1: dict[str, dict[str, Any]] = {
    "spread_l0.5": {"spread_weight": 0.5},
    "spread_l1": {"spread_weight": 1.0},
    "spread_l2": {"spread_weight": 2.0},
    "spread_l4": {"spread_weight": 4.0},
    "bleed_2hz": {"bleed_rate_hz": 2.0},
    "bleed_5hz": {"bleed_rate_hz": 5.0},
    "bleed_20hz": {"bleed_rate_hz": 20.0},
    "bleed_50hz_at0.8rho": {"bleed_rate_hz": 50.0, "bleed_threshold": 0.8},
    "look_3": {"lookahead_steps": 3},
    "look_5": {"lookahead_steps": 5},
    "look_10": {"lookahead_steps": 10},
    "look_5_terminal": {"lookahead_steps": 5, "lookahead_weighting": "terminal"},
}
FAMILIES = ("spread", "bleed", "look")


def tuning_plans(n_per_speed: int = 2, speeds=TUNE_SPEEDS_MPS, seed: int = TUNE_SEED,
                 max_length_m: float = 0.8, max_duration_s: float = 4.0) -> list[EpisodePlan]:
    """The tuning episodes (test distribution, other seeds, shortened lines)."""
    out = []
    for p in plan_test(SIZES["paper"], seed=seed):
        v = p.params["speed_mps"]
        if not any(abs(v - s) < 1e-9 for s in speeds):
            continue
        if sum(abs(q.params["speed_mps"] - v) < 1e-9 for q in out) >= n_per_speed:
            continue
        length = min(p.params["length_m"], max_length_m, v * max_duration_s)
        out.append(EpisodePlan(p.name.replace("test_", "tune_"), "tune", p.motion, p.seed,
                               {**p.params, "length_m": length}))
    return out


def _run_variant(base: VaicamConfig, model, controller: str, plus: dict[str, Any],
                 plans: list[EpisodePlan]) -> dict[str, Any]:
    from vaicam.control.builders import make_residual_controller
    from vaicam.rollout.collect import run_plan

    cfg = from_dict({"episode": {"controller": controller}, "optimizer_plus": plus}, base)
    rows = []
    for p in plans:
        opt, layout = make_residual_controller(cfg, None, model=model)
        t0 = time.perf_counter()
        res = run_plan(p, cfg, controller, opt, layout)
        wall = time.perf_counter() - t0
        c, m = res.columns, res.metrics
        seg = c["phase"] == LINE
        rho = cfg.optimizer.rho_m
        r = c["residual_m"][seg]
        rows.append({
            "plan": p.name, "speed_mps": p.params["speed_mps"], "rmse_n": m["rmse_n"],
            "status": m["status"],
            "invariant_violations": int(sum(m["invariant_violations"].values())),
            "fallback_fraction": float(c["fallback"][seg].mean()) if seg.any() else 0.0,
            "at_bound_fraction": float(np.mean(np.abs(r) >= rho - 1e-9)) if r.size else 0.0,
            "mean_residual_m": float(r.mean()) if r.size else 0.0,
            "zref_shift_m": float(c["z_ref_m"][seg][-1] - c["z_ref_m"][seg][0]) if r.size else 0.0,
            "wall_per_step_us": wall / max(m["steps"], 1) * 1e6,
        })
    speeds = sorted({round(x["speed_mps"], 4) for x in rows})
    per = {str(v): float(np.mean([x["rmse_n"] for x in rows if round(x["speed_mps"], 4) == v]))
           for v in speeds}
    return {"controller": controller, "optimizer_plus": plus, "rmse_by_speed": per,
            "invariant_violations": sum(x["invariant_violations"] for x in rows),
            "all_completed": all(x["status"] == "completed" for x in rows),
            "fallback_fraction": float(np.mean([x["fallback_fraction"] for x in rows])),
            "at_bound_fraction": float(np.mean([x["at_bound_fraction"] for x in rows])),
            "wall_per_step_us": float(np.mean([x["wall_per_step_us"] for x in rows])),
            "episodes": rows}


def _score(v: dict[str, Any], ref: dict[str, Any], goal_speed: float,
           max_loss: float) -> tuple[float, bool]:
    ratios = {s: v["rmse_by_speed"][s] / ref["rmse_by_speed"][s] for s in ref["rmse_by_speed"]}
    goal = [r for s, r in ratios.items() if float(s) >= goal_speed - 1e-9]
    obj = float(np.mean(goal))
    ok = (v["invariant_violations"] == 0 and v["all_completed"]
          and all(r <= 1.0 + max_loss for r in ratios.values()))
    v["rmse_ratio_by_speed"] = ratios
    v["objective"] = obj
    v["admissible"] = ok
    return obj, ok


def _run_stage2(variants: dict[str, Any], run, min_gain: float) -> dict[str, str]:
    """Stage 2: every combination of the best admissible setting of each family that
    helped (by more than ``min_gain``); returns that best setting per family."""
    best: dict[str, str] = {}
    for fam in FAMILIES:
        cands = [(v["objective"], n) for n, v in variants.items()
                 if n.startswith(fam) and v["admissible"] and v["objective"] < 1.0 - min_gain]
        if cands:
            best[fam] = min(cands)[1]
    for k in range(2, len(best) + 1):
        for combo in itertools.combinations(sorted(best), k):
            plus: dict[str, Any] = {}
            for fam in combo:
                plus.update(variants[best[fam]]["optimizer_plus"])
            run("+".join(best[f] for f in combo), "vaicam_plus", plus)
    return best


def tune_vaicam_plus(model_dir: str | Path = "results/paper/models/dma",
                     out_path: str | Path | None = "results/tune_plus/tune_plus.json", *,
                     base: VaicamConfig | None = None, test_dir: str | Path | None =
                     "results/paper/data/test", n_per_speed: int = 2,
                     speeds=TUNE_SPEEDS_MPS, max_length_m: float = 0.8,
                     max_duration_s: float = 4.0, stage1: dict[str, dict] | None = None,
                     goal_speed_mps: float = 0.3, min_gain: float = 0.01,
                     max_loss: float = 0.05, progress: bool = True) -> dict[str, Any]:
    """Run the tuning grid and return (and write) the table and the choice.

    Args:
        model_dir: the DMA checkpoint.
        out_path: JSON output (None: do not write).
        base: base configuration; default: the test dataset's (``test_dir``) as in
            Experiment II, else the paper defaults. Only ``config.json``'s config is
            read from the test folder, none of its episodes.
        n_per_speed, speeds, max_length_m, max_duration_s: the tuning set
            (:func:`tuning_plans`).
        stage1: the one-family-at-a-time grid (default :data:`STAGE1`).
        goal_speed_mps, min_gain, max_loss: objective and admissibility (module doc).
    """
    from threadpoolctl import threadpool_limits

    from vaicam.ma.checkpoint import load_checkpoint

    if base is None:
        base = default_config()
        if test_dir is not None and (Path(test_dir) / "manifest.json").is_file():
            manifest = json.loads((Path(test_dir) / "manifest.json").read_text())
            base = from_dict(manifest["config"])
    stage1 = STAGE1 if stage1 is None else stage1
    plans = tuning_plans(n_per_speed, speeds, TUNE_SEED, max_length_m, max_duration_s)
    model = load_checkpoint(model_dir, expected_layout="dma")
    t_start = time.perf_counter()
    out: dict[str, Any] = {"tuning_set": {"seed": TUNE_SEED, "speeds_mps": list(speeds),
                                          "n_per_speed": n_per_speed,
                                          "max_length_m": max_length_m,
                                          "max_duration_s": max_duration_s,
                                          "plans": [p.to_dict() for p in plans]},
                           "model_dir": str(model_dir), "goal_speed_mps": goal_speed_mps,
                           "min_gain": min_gain, "max_loss": max_loss, "variants": {}}
    variants = out["variants"]

    def run(name: str, controller: str, plus: dict[str, Any]) -> dict[str, Any]:
        t0 = time.perf_counter()
        with threadpool_limits(1):
            v = _run_variant(base, model, controller, plus, plans)
        v["wall_s"] = time.perf_counter() - t0
        if name != "vaicam":
            _score(v, variants["vaicam"], goal_speed_mps, max_loss)
        variants[name] = v
        if progress:
            print(f"{name:28s} obj={v.get('objective', 1.0):.3f} "
                  f"{ {s: round(x, 3) for s, x in v['rmse_by_speed'].items()} } "
                  f"viol={v['invariant_violations']} bound={v['at_bound_fraction']:.2f} "
                  f"fb={v['fallback_fraction']:.3f} {v['wall_s']:.0f}s", flush=True)
        return v

    run("vaicam", "vaicam", {})
    for name, plus in stage1.items():
        run(name, "vaicam_plus", plus)
    out["stage1_best"] = _run_stage2(variants, run, min_gain)
    scored = [(v["objective"], n) for n, v in variants.items()
              if n != "vaicam" and v["admissible"]]
    chosen = min(scored)[1] if scored and min(scored)[0] < 1.0 - min_gain else None
    out["chosen"] = chosen
    out["chosen_optimizer_plus"] = variants[chosen]["optimizer_plus"] if chosen else {}
    out["total_wall_s"] = time.perf_counter() - t_start
    out["base_config"] = to_dict(base)
    if out_path is not None:
        atomic_write_json(Path(out_path), out)
    return out
