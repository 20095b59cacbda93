"""The ``vaicam`` command line.

Every user mistake (bad flag value, unknown config key, corrupted model or
dataset, unwritable output) is reported as one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from vaicam import __version__
from vaicam.errors import VaicamError

CONTROLLERS = ("dfc", "oracle", "vaicam")


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors in one line with exit status 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"vaicam: error: {message} (see '{self.prog} --help')\n")


def _add_episode_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("episode (defaults: the built-in config or --config)")
    g.add_argument("--controller", choices=CONTROLLERS, help="dfc | oracle (SMA) | vaicam (DMA)")
    g.add_argument("--model", type=Path, help="model folder from 'vaicam train' (oracle/vaicam)")
    g.add_argument("--speed", type=float, help="tangential speed [m/s]; 0 = static waypoint")
    g.add_argument("--length", type=float, help="line length [m] (<= 1.2 at x = 0.45 m)")
    g.add_argument("--force-mean", type=float, help="force reference mean m [N]")
    g.add_argument("--force-amp", type=float, help="force reference amplitude a [N]")
    g.add_argument("--force-freq", type=float, help="force reference frequency f [Hz]")
    g.add_argument("--force-phase", type=float, help="force reference phase [rad]")
    g.add_argument("--seed", type=int, help="seed of the sensor noise")
    p.add_argument("--config", type=Path, help="JSON file shaped like config.json (partial ok)")


_EPISODE_FLAGS = {"controller": "controller", "speed": "speed_mps", "length": "length_m",
                  "force_mean": "force_mean_n", "force_amp": "force_amp_n",
                  "force_freq": "force_freq_hz", "force_phase": "force_phase_rad", "seed": "seed"}


def resolve_config(args: argparse.Namespace):
    """Defaults <- --config file <- command-line flags, validated."""
    from vaicam.config import default_config, from_dict, load_config_file

    cfg = load_config_file(args.config) if getattr(args, "config", None) else default_config()
    changes = {key: getattr(args, flag) for flag, key in _EPISODE_FLAGS.items()
               if getattr(args, flag, None) is not None}
    return from_dict({"episode": changes}, cfg) if changes else cfg


def cmd_simulate(args: argparse.Namespace) -> int:
    from vaicam.config import to_dict
    from vaicam.data.episodes import write_episode
    from vaicam.experiments.controllers import make_residual_controller
    from vaicam.experiments.episode import run_episode
    from vaicam.experiments.plots import plot_episode
    from vaicam.io import atomic_write_json, ensure_writable_dir

    cfg = resolve_config(args)
    out = ensure_writable_dir(args.out)
    optimizer, layout = make_residual_controller(cfg, args.model)
    res = run_episode(cfg, optimizer=optimizer, layout=layout, progress=not args.no_progress)
    write_episode(out / "episode.parquet", res.columns,
                  metadata={"controller": cfg.episode.controller, "version": __version__})
    atomic_write_json(out / "config.json", to_dict(cfg))
    atomic_write_json(out / "metrics.json", res.metrics)
    if args.plot:
        m = res.metrics
        plot_episode(res.columns, out / "episode.png",
                     title=f"{m['controller']} at {m['speed_mps']} m/s: RMSE {m['rmse_n']:.3f} N")
    m = res.metrics
    print(f"{m['controller']}: rmse {m['rmse_n']:.4f} N, max f_z {m['max_f_z_n']:.2f} N, "
          f"status {m['status']}, {m['steps']} steps in {m['wall_time_s']:.2f} s "
          f"({m['realtime_factor']:.1f}x real time) -> {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="vaicam", description=(
        "Learned force control on a simulated Franka Panda: DFC, ORACLE and VAICAM "
        "(ICINCO 2025), reproducible end to end."))
    p.add_argument("--version", action="version", version=f"vaicam {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser("simulate", help="run one episode and save its trace and metrics")
    _add_episode_flags(s)
    s.add_argument("--out", type=Path, required=True, help="output folder")
    s.add_argument("--plot", action="store_true", help="also write episode.png")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)

    for register in _EXTRA_COMMANDS:
        register(sub)
    return p


# Further subcommands register themselves here (keeps this file about parsing).
_EXTRA_COMMANDS: list[Callable] = []


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except VaicamError as exc:
        print(f"vaicam: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vaicam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
