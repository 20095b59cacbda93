"""How often each safety net acts on nominal, paper-style episodes (never the test set).

Runs the DFC and the supervised ORACLE and VAICAM (``oracle_safe``, ``vaicam_safe``; on
vaicam versions without these rows, ``oracle`` and ``vaicam``, which were supervised
then) on tuning lines: the test distribution (the 11 test
speeds, the test force references) drawn with the tuning seed 1000 instead of the
test set's seed 0 (``vaicam.experiments.tune_plus.tuning_plans``), lines shortened
to at most 1.2 m and 4 s. Per episode it records the RMSE, the peak force, a
digest of the columns (equal digests = bit-identical episodes, e.g. across code
versions) and how often each mechanism acted: the force ceiling
(``governor_steps``), the speed envelope (``speed_beyond_steps``), the model checks
(``faults_detected``, ``fallback_steps``), the chatter detector (``chatter_steps``,
``chatter_fallback_steps``), the tare and the bias detection.

    PYTHONPATH=src python scripts/nominal_interventions.py --models DIR --out FILE.json
        [--per-speed 2] [--chatter-response detect|fallback] [--workers N]

``DIR`` holds ``sma/`` and ``dma/`` model folders. It runs on older vaicam
versions too (the metrics they lack are left out), so that the digests of two
versions can be compared.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SPEEDS = (0.01, 0.05, 0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50)
_MODELS: dict = {}
#: Episode columns added after the first version of this script (left out of the digest).
NEW_COLUMNS = ("chatter_hold",)
KEYS = ("rmse_n", "rmse_true_n", "max_f_z_n", "status", "fallback_steps", "faults_detected",
        "rate_limit_hits", "sensor_hold_steps", "governor_steps", "speed_beyond_steps",
        "chatter_steps", "chatter_fallback_steps", "max_force_hf_rms_n", "tares_n",
        "f_bias_n", "supervisor_limits", "invariant_violations")


def run_one(task):
    """Worker: one plan x controller; returns its record."""
    import warnings

    from vaicam.config import from_dict
    from vaicam.control.optimizer import ResidualOptimizer
    from vaicam.data.protocols import EpisodePlan
    from vaicam.ma.checkpoint import load_checkpoint
    from vaicam.rollout.metrics import columns_digest
    from vaicam.rollout.plans import run_plan

    warnings.simplefilter("ignore")
    plan_d, ctrl, models, extra = task
    cfg = from_dict(extra) if extra else from_dict({})
    opt = layout = None
    if ctrl != "dfc":
        lay = "sma" if ctrl.startswith("oracle") else "dma"
        key = f"{models}/{lay}"
        if key not in _MODELS:
            _MODELS[key] = load_checkpoint(key, expected_layout=lay)
        pred = _MODELS[key].predictor()
        opt, layout = ResidualOptimizer(cfg.optimizer, pred), pred.layout
    plan = EpisodePlan.from_dict(plan_d)
    res = run_plan(plan, cfg, ctrl, optimizer=opt, layout=layout)
    m = res.metrics
    # the digest over the columns every version logs (newer ones add e.g. chatter_hold)
    common = {k: v for k, v in res.columns.items() if k not in NEW_COLUMNS}
    return {"plan": plan.name, "speed_mps": plan.params["speed_mps"], "controller": ctrl,
            "digest": columns_digest(common), **{k: m[k] for k in KEYS if k in m}}


def summary(records):
    """Per controller: episodes and periods in which each mechanism acted."""
    out = {}
    for ctrl in dict.fromkeys(r["controller"] for r in records):
        rs = [r for r in records if r["controller"] == ctrl]
        row = {"episodes": len(rs)}
        for k in ("governor_steps", "speed_beyond_steps", "fallback_steps", "chatter_steps",
                  "chatter_fallback_steps", "sensor_hold_steps"):
            vals = [r.get(k) or 0 for r in rs]
            row[k] = {"episodes": sum(v > 0 for v in vals), "periods": sum(vals)}
        det = {}
        for r in rs:
            for k in (r.get("faults_detected") or {}):
                det[k] = det.get(k, 0) + 1
        row["episodes_with_detection"] = det
        row["max_f_z_n"] = max((r["max_f_z_n"] for r in rs), default=None)
        out[ctrl] = row
    return out


def main(argv=None):
    from vaicam.experiments.tune_plus import tuning_plans
    from vaicam.runner import run_tasks

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--per-speed", type=int, default=2)
    ap.add_argument("--chatter-response", default=None)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    extra = ({"safety": {"supervisor": {"chatter_response": a.chatter_response}}}
             if a.chatter_response else {})
    plans = tuning_plans(a.per_speed, SPEEDS, max_length_m=1.2, max_duration_s=4.0)
    from vaicam.registry import CONTROLLERS

    learned = ("oracle_safe", "vaicam_safe") if "vaicam_safe" in CONTROLLERS else (
        "oracle", "vaicam")
    tasks = [(p.to_dict(), c, str(a.models), extra) for p in plans
             for c in ("dfc", *learned)]
    records = run_tasks(run_one, tasks, workers=a.workers, progress=False)
    result = {"models": str(a.models), "chatter_response": a.chatter_response,
              "summary": summary(records), "episodes": records}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1, default=str) + "\n")
    json.dump(result["summary"], sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
