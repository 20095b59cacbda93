"""What the sub-commands share: the one-line-error parser, episode and worker flags, configs."""

from __future__ import annotations

import argparse
from pathlib import Path

from vaicam.config import VaicamConfig
from vaicam.errors import VaicamError
from vaicam.registry import controller_name, help_text
from vaicam.rollout.faults import FAULT_KINDS, FaultSpec, FaultSpecError, parse_fault


class Parser(argparse.ArgumentParser):
    """argparse that reports errors in one line with exit status 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"vaicam: error: {message} (see '{self.prog} --help')\n")


def add_episode_flags(p: argparse.ArgumentParser) -> None:
    from vaicam.config import EpisodeConfig, field_range

    def rng(name: str) -> str:
        return f"; {field_range(EpisodeConfig, name)}"

    g = p.add_argument_group("episode (defaults: the built-in config or --config)")
    g.add_argument("--controller", type=_controller_arg, metavar="NAME", help=help_text())
    g.add_argument("--model", type=Path, help="model folder from 'vaicam train' (learned "
                                              "controllers)")
    g.add_argument("--speed", type=float, help="tangential speed [m/s]; 0 = static waypoint"
                   + rng("speed_mps"))
    g.add_argument("--length", type=float, help="line length [m]" + rng("length_m")
                   + " (the Panda reaches |y| <= 0.6 m at x = 0.45 m)")
    g.add_argument("--force-mean", type=float, help="force reference mean m [N]"
                   + rng("force_mean_n"))
    g.add_argument("--force-amp", type=float, help="force reference amplitude a [N]"
                   + rng("force_amp_n") + "; m - a must stay above the contact threshold")
    g.add_argument("--force-freq", type=float, help="force reference frequency f [Hz]"
                   + rng("force_freq_hz"))
    g.add_argument("--force-phase", type=float, help="force reference phase [rad]"
                   + rng("force_phase_rad"))
    g.add_argument("--seed", type=int, help="seed of the sensor noise")
    p.add_argument("--config", type=Path, help="JSON file shaped like config.json (partial ok)")


EPISODE_FLAGS = {"controller": "controller", "speed": "speed_mps", "length": "length_m",
                 "force_mean": "force_mean_n", "force_amp": "force_amp_n",
                 "force_freq": "force_freq_hz", "force_phase": "force_phase_rad", "seed": "seed"}


def resolve_config(args: argparse.Namespace) -> VaicamConfig:
    """Defaults <- --config file <- command-line flags (episode flags, ``--plant``),
    validated."""
    from vaicam.config import default_config, from_dict, load_config_file

    cfg = load_config_file(args.config) if getattr(args, "config", None) else default_config()
    changes = {key: getattr(args, flag) for flag, key in EPISODE_FLAGS.items()
               if getattr(args, flag, None) is not None}
    cfg = from_dict({"episode": changes}, cfg) if changes else cfg
    return with_plant(args, cfg)


def add_plant_flag(p: argparse.ArgumentParser) -> None:
    """``--plant ideal|fci`` (``plant.hardware``; over ``--config``)."""
    from vaicam.config import HARDWARE_PROFILES

    p.add_argument("--plant", choices=HARDWARE_PROFILES, default=None,
                   help="plant profile (plant.hardware): ideal = the paper's reproduction "
                        "(default), fci = a Panda through libfranka's FCI with a Bota F/T "
                        "sensor (command one tick later, 100 Hz torque filter, lost cycles, "
                        "the sensor's latency and filter; docs/design.md section 23)")


def with_plant(args: argparse.Namespace, cfg: VaicamConfig) -> VaicamConfig:
    """``cfg`` with ``--plant`` applied (unchanged without the flag)."""
    from vaicam.config import override

    hw = getattr(args, "plant", None)
    return cfg if hw is None else override(cfg, "plant", hardware=hw)


def add_data_variant_flag(p: argparse.ArgumentParser) -> None:
    from vaicam.data.protocols import DATA_VARIANTS, DEFAULT_DATA_VARIANT

    p.add_argument("--data-variant", choices=tuple(DATA_VARIANTS), default=DEFAULT_DATA_VARIANT,
                   help="how training data are recorded: " + "; ".join(
                       f"{v.name}: {v.summary}" for v in DATA_VARIANTS.values())
                   + f" (default {DEFAULT_DATA_VARIANT}; the test set never explores)")


def add_workers_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: all cores)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local worker processes (default) or Ray (pip install 'vaicam[ray]')")
    p.add_argument("--ray-address", default=None,
                   help="join an existing Ray cluster (default: start a local one)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def executor_of(args: argparse.Namespace):
    """The episode executor chosen on the command line (None = local processes)."""
    if args.executor == "local" and args.ray_address is None:
        return None
    from vaicam.runner import get_executor

    return get_executor(args.executor, positive_workers(args), args.ray_address)


def positive_workers(args: argparse.Namespace) -> int | None:
    if args.workers is not None and args.workers < 1:
        raise VaicamError(f"--workers must be >= 1, got {args.workers}")
    return args.workers


def positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def add_fault_argument(parser: argparse.ArgumentParser) -> None:
    """``--fault SPEC`` (repeatable) on a subcommand; parsed into :class:`FaultSpec`."""
    parser.add_argument("--fault", action="append", default=[], type=_fault_arg,
                        metavar="SPEC",
                        help="inject a fault, e.g. dropout:start=2.0,steps=20 (repeatable; "
                             "kinds: " + ", ".join(FAULT_KINDS) + "; see "
                             "vaicam.rollout.faults)")


def _controller_arg(text: str) -> str:
    try:
        return controller_name(text)
    except VaicamError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _fault_arg(text: str) -> FaultSpec:
    try:
        return parse_fault(text)
    except FaultSpecError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
