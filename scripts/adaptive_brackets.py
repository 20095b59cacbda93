"""Issue 23: where the DFC's integral gain rings, per surface, against the adaptive DFC's
identified stability limit (docs/dfc_adaptive.md, "Why a stability limit").

Never on test lines: the lines are the paper profile's test-line *plans* drawn with the
tuning seed (``--seed``, default 1000; the test set uses seed 0). The DFC (the
``dfc_tuned`` row, its ``ki_mpns`` overridden) runs each line at each gain of
``--kis`` on each surface; a gain "holds" a surface when every line completes with a
force RMSE below ``--ok-n``. Beside it, :func:`vaicam.control.adaptive.stability_limit`
for the surface's configured stiffness and damping (the default table: its derived
5.17e6 N/m and 5.4e4 N s/m).

    PYTHONPATH=src python scripts/adaptive_brackets.py --out runs/brackets.json
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from vaicam.config import default_config, from_dict, to_dict
from vaicam.control.adaptive import ADA_P, adaptive_params, stability_limit
from vaicam.data.protocols import EpisodePlan, plan_protocol
from vaicam.runner import run_tasks

SURFACES = {"default": (5.17e6, 5.4e4), "wood": (5.2e6, 2000.0), "soft": (1e4, 150.0),
            "pad": (5000.0, 100.0)}


def _episode(task):
    cfg_d, ki, surface, plan_d = task
    from vaicam.rollout.plans import run_plan

    cfg = from_dict({**cfg_d, "dfc_tuned": {"ki_mpns": ki}, "plant": {"surface": surface}},
                    default_config())
    p = EpisodePlan.from_dict(plan_d)
    if surface == "pad":           # on the pad itself: a line over its soft middle
        p = EpisodePlan(p.name, p.split, p.motion, p.seed,
                        {**p.params, "length_m": min(p.params["length_m"], 0.2)})
    m = run_plan(p, cfg, controller="dfc_tuned").metrics
    return {"rmse_n": m["rmse_n"], "status": m["status"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--speeds", default="0.05,0.3")
    ap.add_argument("--kis", default="0.016,0.032,0.064,0.128,0.192,0.256,0.512")
    ap.add_argument("--ok-n", type=float, default=0.5)
    ap.add_argument("--workers", type=int, default=None)
    a = ap.parse_args()
    speeds = [float(v) for v in a.speeds.split(",")]
    kis = [float(v) for v in a.kis.split(",")]
    plans, seen = [], set()
    for p in plan_protocol("test", "paper", a.seed):
        v = round(p.params["speed_mps"], 4)
        if v in speeds and v not in seen:
            seen.add(v)
            plans.append(p)
    cfg = default_config()
    cfg_d = to_dict(cfg)
    tasks = [(cfg_d, ki, s, p.to_dict()) for s in SURFACES for ki in kis for p in plans]
    out = run_tasks(_episode, tasks, workers=a.workers, desc="brackets", progress=False)
    pa = np.zeros(ADA_P.N)
    adaptive_params(from_dict({"episode": {"controller": "dfc_adaptive"}}, cfg), pa)
    rep, i = {}, 0
    for s, (k, b) in SURFACES.items():
        rows = {}
        for ki in kis:
            eps = out[i:i + len(plans)]
            i += len(plans)
            rows[f"{ki:g}"] = {"rmse_n": [e["rmse_n"] for e in eps],
                               "holds": all(e["status"] == "completed" and e["rmse_n"] is not None
                                            and e["rmse_n"] < a.ok_n for e in eps)}
        held = [ki for ki in kis if rows[f"{ki:g}"]["holds"]]
        lost = [ki for ki in kis if not rows[f"{ki:g}"]["holds"] and held and ki > max(held)]
        rep[s] = {"k_npm": k, "b_nspm": b, "by_ki": rows,
                  "highest_holding_ki": max(held) if held else None,
                  "lowest_failing_ki_above": min(lost) if lost else None,
                  "stability_limit_ki": stability_limit(pa, k, b)}
        lim = rep[s]["stability_limit_ki"]
        print(f"{s:8s} holds up to ki = {rep[s]['highest_holding_ki']}, fails at "
              f"{rep[s]['lowest_failing_ki_above']}; identified limit "
              f"{lim if math.isfinite(lim) else 'none'}", flush=True)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"seed": a.seed, "speeds_mps": speeds, "ok_n": a.ok_n,
                                 "surfaces": rep}, indent=1))


if __name__ == "__main__":
    main()
