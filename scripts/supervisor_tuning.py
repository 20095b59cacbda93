"""The acceptance rule on tuning lines, for settings of the supervisor (never test lines).

Runs the DFC and the supervised ORACLE and VAICAM (``oracle_safe``, ``vaicam_safe``) on
the tuning lines (the test distribution drawn with the tuning seed 1000,
:func:`vaicam.experiments.supervision.tuning_lines`) on the default table and Experiment
III's surfaces, once per supervisor setting given, and prints per setting the ratio of
each supervised controller's RMSE to its DFC's per cell (the acceptance rule: <= 1.05),
the fallback share and the checks that fired.

    PYTHONPATH=src python scripts/supervisor_tuning.py --models DIR [--per-speed 1]
        [--setting '{"absorbed_decay_s": 3.0}' ...] [--json FILE] [--workers N]

``DIR`` holds ``sma/`` and ``dma/`` model folders. Without ``--setting`` the defaults run.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vaicam.config import default_config, from_dict
from vaicam.experiments.supervision import acceptance_summary, run_acceptance


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, required=True)
    ap.add_argument("--per-speed", type=int, default=1)
    ap.add_argument("--speeds", default="0.05,0.2,0.3,0.4,0.5")
    ap.add_argument("--surfaces", default="default,soft,pad_mu")
    ap.add_argument("--setting", action="append", default=[],
                    help="JSON of safety.supervisor fields (repeatable)")
    ap.add_argument("--controllers", default="dfc,oracle_safe,vaicam_safe")
    ap.add_argument("--json")
    ap.add_argument("--workers", type=int, default=None)
    args = ap.parse_args()
    models = {"sma": args.models / "sma", "dma": args.models / "dma"}
    speeds = [float(v) for v in args.speeds.split(",")]
    out = {}
    for text in args.setting or ["{}"]:
        sup = json.loads(text)
        cfg = from_dict({"safety": {"supervisor": sup}}, default_config())
        r = run_acceptance(models, controllers=args.controllers.split(","), speeds=speeds,
                           n_per_speed=args.per_speed, surfaces=args.surfaces.split(","),
                           cfg=cfg, workers=args.workers)
        out[text] = r
        print(f"## setting {text}\n")
        print(acceptance_summary(r))
        for s in r["surfaces"]:
            print(s, {c: [None if x is None else round(x, 3) for x in r["rmse_n"][c][s]]
                      for c in r["controllers"]})
        print(flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
