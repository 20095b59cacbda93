"""How much of VAICAM's gain over the DFC would a retuned DFC give? (diagnostic)

The paper's DFC gains (``dfc.ki_mpns = 2e-3`` m/(N s), ``kp ~ 0``) were chosen for
the paper's Gazebo plant. In this MuJoCo plant the force follows the setpoint
within a period, so the PI loop tolerates a much larger integral gain. This
sweep runs the DFC at multiples of ``ki`` and VAICAM / VAICAM+ on the paper gain
and on a stronger one, on the VAICAM+ tuning lines (test distribution, seed 1000,
shortened; never the test set), and prints the RMSE per speed.

    vaicam dfc-gain --model results/paper/models/dma [--out FILE.json]

It is a diagnostic, not a tuning: no default changes with it (the DFC stays the
paper's, as the reproduction requires). Findings are in docs/extensions.md.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from vaicam.config import VaicamConfig, default_config, override
from vaicam.experiments.tune_plus import tuning_plans

FACTORS = (1.0, 2.0, 4.0, 8.0, 16.0)
SPEEDS_MPS = (0.05, 0.1, 0.2, 0.3, 0.5)


def dfc_gain_sweep(model_dir: str | Path | None, factors=FACTORS, speeds=SPEEDS_MPS,
                   n_per_speed: int = 2, learned_factors=(1.0, 4.0),
                   cfg: VaicamConfig | None = None, max_duration_s: float = 4.0) -> dict[str, Any]:
    """RMSE [N] per variant and speed (mean over ``n_per_speed`` tuning lines).

    Variants: ``dfc x f`` for every factor f; with a model, ``vaicam x f`` and
    ``vaicam_plus x f`` for every f in ``learned_factors``.
    """
    from vaicam.control.builders import make_residual_controller
    from vaicam.ma.checkpoint import load_checkpoint
    from vaicam.rollout.collect import run_plan

    base = cfg or default_config()
    plans = tuning_plans(n_per_speed=n_per_speed, speeds=speeds, max_duration_s=max_duration_s)
    model = load_checkpoint(model_dir, "dma") if model_dir else None
    variants = [("dfc", f) for f in factors]
    if model is not None:
        variants += [(c, f) for c in ("vaicam", "vaicam_plus") for f in learned_factors]
    out: dict[str, Any] = {"speeds_mps": list(speeds), "ki_base_mpns": base.dfc.ki_mpns,
                           "rmse_n": {}, "completed": {}}
    for ctrl, f in variants:
        c = override(override(base, "dfc", ki_mpns=base.dfc.ki_mpns * f), "episode",
                     controller=ctrl)
        per: dict[float, list[float]] = defaultdict(list)
        done = 0
        for p in plans:
            opt, layout = make_residual_controller(c, None, model=model)
            m = run_plan(p, c, ctrl, opt, layout).metrics
            done += m["status"] == "completed"
            per[round(p.params["speed_mps"], 4)].append(m["rmse_n"])
        name = f"{ctrl} ki x{f:g}"
        out["rmse_n"][name] = [float(np.mean(per[round(v, 4)])) for v in speeds]
        out["completed"][name] = f"{done}/{len(plans)}"
    return out


def to_markdown(r: dict[str, Any]) -> str:
    head = "| variant | " + " | ".join(f"{v:g} m/s" for v in r["speeds_mps"]) + " | completed |"
    lines = [head, "|---|" + "---|" * (len(r["speeds_mps"]) + 1)]
    for name, vals in r["rmse_n"].items():
        lines.append(f"| {name} | " + " | ".join(f"{x:.3f}" for x in vals)
                     + f" | {r['completed'][name]} |")
    return "\n".join(lines) + "\n"
