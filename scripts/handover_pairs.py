"""The supervisor's hand-over, measured: six drops of the residual and six returns.

A supervised VAICAM on the analytic spring model (``SpringForcePredictor``, no training,
half as stiff as the plant's contact, 800 N/m: its residual sits at +-rho, the largest
step a hand-back can make) slides at 0.2 m/s while its model reports a spread far above
the supervisor's limit in
six windows of 20 periods (``FlakySpread``: the supervisor drops the residual there, and
hands it back ``trust_hold_s`` after each window). For each drop and each return it
prints the command step ``|dz_cmd|`` in that period, the largest command step of the
100 ms after it, and the largest change of the true contact force within 2 ms of it
(against the period before), and the residual applied just before it.

    PYTHONPATH=src python scripts/handover_pairs.py [--json FILE]

It runs on the versions since the laws were written once (issue 20: ``OPT_O``), so that
the hand-over before issue 22 (e.g. ``git worktree add /tmp/t 4c9e916`` and
``PYTHONPATH=/tmp/t/src``) and after can be compared on the same episode and windows.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from vaicam.config import from_dict
from vaicam.control.analytic_model import SpringForcePredictor
from vaicam.control.optimizer import OPT_O, ResidualOptimizer
from vaicam.ma.layouts import DMA
from vaicam.registry import CONTROLLERS
from vaicam.rollout.episode import run_episode

#: The optimizer's periods (counted from contact) at which a spread window starts.
WINDOWS = tuple(600 + 400 * i for i in range(6))
WINDOW_STEPS = 20


class FlakySpread(ResidualOptimizer):
    """The optimizer of Algorithm 1 whose model reports a 10 N spread in the windows."""

    def reset(self) -> None:
        super().reset()
        self.k = 0

    def step(self, state, x_f, f_ref):
        r = super().step(state, x_f, f_ref)
        if any(w <= self.k < w + WINDOW_STEPS for w in WINDOWS):
            self.O[OPT_O.spread] = 10.0
        self.k += 1
        return r


def measure() -> dict:
    controller = "vaicam_safe" if "vaicam_safe" in CONTROLLERS else "vaicam"
    cfg = from_dict({"episode": {"controller": controller, "speed_mps": 0.2, "length_m": 0.7,
                                 "force_mean_n": 12.0, "force_amp_n": 3.0,
                                 "force_freq_hz": 0.5}})
    z_surface = cfg.plant.table_height_m + cfg.plant.tip_radius_m
    model = SpringForcePredictor(DMA, k_npm=800.0, z_surface_m=z_surface, spread_n=0.05)
    res = run_episode(cfg, optimizer=FlakySpread(cfg.optimizer, model), layout=DMA)
    c = res.columns
    fb = c["fallback"].astype(int)
    dz = np.abs(np.diff(c["z_cmd_m"], prepend=c["z_cmd_m"][0]))
    f = c["f_z_true_n"]
    edges = np.flatnonzero(np.diff(fb) != 0) + 1
    events = []
    for k in edges:
        kind = "drop" if fb[k] else "return"
        jump = float(np.max(np.abs(f[k:k + 3] - f[k - 1])))
        events.append({"kind": kind, "t_s": float(c["t_s"][k]),
                       "dz_cmd_mm": 1e3 * float(dz[k]),
                       "max_dz_cmd_100ms_mm": 1e3 * float(dz[k:k + 100].max()),
                       "force_jump_2ms_n": jump,
                       "residual_before_mm": 1e3 * float(c["residual_m"][k - 1])})
    return {"controller": controller, "rmse_n": res.metrics["rmse_n"],
            "faults_detected": res.metrics["faults_detected"], "events": events}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="also write the measurement to this file")
    args = ap.parse_args()
    out = measure()
    print(f"{out['controller']}: RMSE {out['rmse_n']:.4f} N, detected {out['faults_detected']}")
    print("event   t [s]  |dz_cmd| [mm]  max |dz_cmd| 100 ms [mm]  true force jump 2 ms [N]  "
          "residual before [mm]")
    for e in out["events"]:
        print(f"{e['kind']:<7} {e['t_s']:6.3f}  {e['dz_cmd_mm']:13.4f}  "
              f"{e['max_dz_cmd_100ms_mm']:24.4f}  {e['force_jump_2ms_n']:24.3f}  "
              f"{e['residual_before_mm']:20.4f}")
    for kind in ("drop", "return"):
        ev = [e for e in out["events"] if e["kind"] == kind]
        if ev:
            print(f"{kind}s: {len(ev)}, |dz_cmd| max {max(e['dz_cmd_mm'] for e in ev):.4f} mm, "
                  f"force jump 2 ms {min(e['force_jump_2ms_n'] for e in ev):.3f}-"
                  f"{max(e['force_jump_2ms_n'] for e in ev):.3f} N")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1, default=lambda x: None if isinstance(x, float)
                      and not math.isfinite(x) else x)


if __name__ == "__main__":
    main()
