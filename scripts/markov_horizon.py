"""Issue 23: choose VAICAM-M's learned horizon (VAICAM+'s lookahead on the Markov model)
on the suite's training surfaces.

Never on test lines or unseen surfaces: the lines are the paper profile's test-line
*plans* drawn with the tuning seed (``--seed``, default 1000; the test set uses seed 0),
on the training surfaces of the suite (``vaicam.surfaces.SUITE_TRAINING``; a subset
with ``--surfaces``, an unseen surface is refused). ``vaicam_m_plus`` (the residual
bleed of VAICAM+) runs each line with ``optimizer_plus.lookahead_steps = H`` for each H
of ``--horizons`` on the given ``dma_hist`` model (e.g. a suite run's
``OUT/models/dma_hist``). Rule, fixed before the runs: the H with the lowest mean RMSE
over every line and surface, among those with no episode ended early; H = 1 (no
horizon) unless another beats it.

    PYTHONPATH=src python scripts/markov_horizon.py --model runs/suite/models/dma_hist \\
        --out runs/horizon.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from vaicam.config import default_config, from_dict, to_dict
from vaicam.data.protocols import EpisodePlan, plan_protocol
from vaicam.runner import run_tasks
from vaicam.surfaces import SUITE_TRAINING


def _episode(task):
    cfg_d, H, surface, plan_d, model_dir = task
    from vaicam.control.builders import make_residual_controller
    from vaicam.ma.checkpoint import load_checkpoint
    from vaicam.rollout.plans import run_plan

    cfg = from_dict({**cfg_d, "optimizer_plus": {**cfg_d.get("optimizer_plus", {}),
                                                 "lookahead_steps": H},
                     "episode": {"controller": "vaicam_m_plus"}}, default_config())
    model = load_checkpoint(model_dir, expected_layout="dma_hist")
    p = EpisodePlan.from_dict(plan_d)
    p = EpisodePlan(p.name, p.split, p.motion, p.seed, {**p.params, "surface": surface})
    opt, lay = make_residual_controller(cfg, None, model=model)
    m = run_plan(p, cfg, "vaicam_m_plus", opt, lay).metrics
    return {"rmse_n": m["rmse_n"], "status": m["status"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, required=True, help="a dma_hist model folder")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--horizons", default="1,3,5,10")
    ap.add_argument("--speeds", default="0.1,0.3,0.5")
    ap.add_argument("--surfaces", default=",".join(SUITE_TRAINING))
    ap.add_argument("--max-length", type=float, default=0.6,
                    help="shorten each line to this many metres (default 0.6)")
    ap.add_argument("--workers", type=int, default=None)
    a = ap.parse_args()
    surfaces = [s for s in a.surfaces.split(",") if s]
    bad = [s for s in surfaces if s not in SUITE_TRAINING]
    if bad:
        raise SystemExit(f"error: {bad[0]!r} is not a training surface of the suite")
    speeds = [float(v) for v in a.speeds.split(",")]
    hs = [int(h) for h in a.horizons.split(",")]
    plans, seen = [], set()
    for p in plan_protocol("test", "paper", a.seed):
        v = round(p.params["speed_mps"], 4)
        if v in speeds and v not in seen:
            seen.add(v)
            plans.append(EpisodePlan(p.name, p.split, p.motion, p.seed,
                                     {**p.params, "length_m": min(p.params["length_m"],
                                                                  a.max_length)}))
    cfg_d = to_dict(default_config())
    tasks = [(cfg_d, H, s, p.to_dict(), str(a.model)) for H in hs for s in surfaces
             for p in plans]
    out = run_tasks(_episode, tasks, workers=a.workers, desc="horizon", progress=False)
    n = len(surfaces) * len(plans)
    rows = {}
    for i, H in enumerate(hs):
        eps = out[i * n:(i + 1) * n]
        ok = all(e["status"] == "completed" for e in eps)
        rows[H] = {"rmse_mean_n": float(np.mean([e["rmse_n"] for e in eps])) if ok else None,
                   "ended_early": sum(e["status"] != "completed" for e in eps),
                   "rmse_n": [e["rmse_n"] for e in eps]}
        print(f"H = {H:3d}: mean RMSE {rows[H]['rmse_mean_n']} N, ended early "
              f"{rows[H]['ended_early']}", flush=True)
    ok = {H: r["rmse_mean_n"] for H, r in rows.items() if r["rmse_mean_n"] is not None}
    chosen = min(ok, key=lambda H: (ok[H], H)) if ok else 1
    print(f"chosen H = {chosen}")
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps({"seed": a.seed, "surfaces": surfaces, "speeds_mps": speeds,
                                 "model": str(a.model), "by_horizon": rows,
                                 "chosen_horizon": chosen}, indent=1))


if __name__ == "__main__":
    main()
