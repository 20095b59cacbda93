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
from vaicam.errors import ConfigError, VaicamError
from vaicam.experiments.faults import add_fault_argument
from vaicam.experiments.faults import register as _register_faults
from vaicam.experiments.tune_hybrid import register as _register_tune_hybrid


def _controller_choices() -> tuple[str, ...]:
    import dataclasses

    from vaicam.config import EpisodeConfig

    field = next(f for f in dataclasses.fields(EpisodeConfig) if f.name == "controller")
    return tuple(field.metadata["choices"])


CONTROLLERS = _controller_choices()  # one list: EpisodeConfig.controller's choices


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors in one line with exit status 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(2, f"vaicam: error: {message} (see '{self.prog} --help')\n")


def _add_episode_flags(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("episode (defaults: the built-in config or --config)")
    g.add_argument("--controller", choices=CONTROLLERS,
                   help="dfc | oracle (SMA) | vaicam (DMA) | vaicam_plus (DMA, VAICAM+) | "
                        "vaicam_p (DMA-P) | bound (perfect model, no --model) | "
                        "hybrid (force-impedance baseline)")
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
    res = run_episode(cfg, optimizer=optimizer, layout=layout, progress=not args.no_progress,
                      faults=args.fault)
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


def _workers_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes (default: all cores)")
    p.add_argument("--executor", choices=("local", "ray"), default="local",
                   help="local worker processes (default) or Ray (pip install 'vaicam[ray]')")
    p.add_argument("--ray-address", default=None,
                   help="join an existing Ray cluster (default: start a local one)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _executor(args: argparse.Namespace):
    """The episode executor chosen on the command line (None = local processes)."""
    if args.executor == "local" and args.ray_address is None:
        return None
    from vaicam.experiments.runner import get_executor

    return get_executor(args.executor, _positive_workers(args), args.ray_address)


def _positive_workers(args: argparse.Namespace) -> int | None:
    if args.workers is not None and args.workers < 1:
        raise VaicamError(f"--workers must be >= 1, got {args.workers}")
    return args.workers


def cmd_collect(args: argparse.Namespace) -> int:
    from vaicam.data.collect import collect

    cfg = resolve_config(args)
    m = collect(args.protocol, args.profile, args.out, seed=args.seed_dataset,
                workers=_positive_workers(args), cfg=cfg, progress=not args.no_progress,
                executor=_executor(args))
    print(f"collected {m['n_episodes']} episodes ({m['total_rows']} rows) -> {args.out}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from vaicam.ma.pipeline import train_model

    cfg = resolve_config(args)
    if args.epochs is not None:
        from vaicam.config import override

        cfg = override(cfg, "ensemble", epochs=args.epochs)
    h = train_model(args.data, args.state, args.out, cfg=cfg, seed=args.seed_model,
                    progress=not args.no_progress)
    print(f"trained {args.state} ensemble on {h['n_train']} transitions: best val loss "
          f"{h['best_val_loss']:.4g} at epoch {h['best_epoch'] + 1}, {h['wall_time_s']:.1f} s "
          f"-> {args.out}")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from vaicam.io import ensure_writable_dir

    if args.which == "extensions":
        return cmd_extensions(args)
    missing = [f"--{k}" for k in ("sma", "dma", "test") if getattr(args, k) is None]
    if missing:
        raise ConfigError(f"experiment {args.which} needs {' '.join(missing)} "
                          "(model and dataset folders, e.g. from 'vaicam reproduce')")
    ensure_writable_dir(args.out)
    if args.which == "ma":
        from vaicam.experiments.experiment_ma import run_experiment_ma
        from vaicam.experiments.report import ma_table_markdown

        ma = run_experiment_ma(args.sma, args.dma, args.test, args.out)
        print(ma_table_markdown(ma))
    else:
        from vaicam.experiments.experiment_control import run_experiment_control
        from vaicam.experiments.report import control_table_markdown

        control = run_experiment_control(args.sma, args.dma, args.test, args.out,
                                         workers=_positive_workers(args),
                                         progress=not args.no_progress,
                                         executor=_executor(args))
        print(control_table_markdown(control))
    print(f"-> {args.out}")
    return 0


def cmd_extensions(args: argparse.Namespace) -> int:
    from vaicam.experiments.experiment_ext import (
        EXT_CONTROLLERS,
        extensions_table_markdown,
        run_experiment_extensions,
    )
    from vaicam.io import ensure_writable_dir

    ensure_writable_dir(args.out)
    models = {k: v for k, v in (("sma", args.sma), ("dma", args.dma)) if v is not None}
    ctrls = tuple(args.controllers.split(",")) if args.controllers else EXT_CONTROLLERS
    ext = run_experiment_extensions(args.profile, args.out, cfg=resolve_config(args),
                                    models=models, workers=_positive_workers(args),
                                    progress=not args.no_progress, executor=_executor(args),
                                    controllers=ctrls)
    print(extensions_table_markdown(ext))
    print(f"-> {args.out}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from vaicam.experiments.reproduce import reproduce

    cfg = resolve_config(args)
    reproduce(args.profile, args.out, seed=args.seed_dataset, workers=_positive_workers(args),
              fresh=args.fresh, cfg=cfg, progress=not args.no_progress, executor=_executor(args),
              extensions=args.extensions)
    print(f"report: {Path(args.out) / 'report.md'}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from vaicam.experiments.bench import format_report, run_bench
    from vaicam.io import atomic_write_json

    report = run_bench(args.model)
    print(format_report(report))
    if args.out:
        atomic_write_json(args.out, report)
        print(f"-> {args.out}")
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
    add_fault_argument(s)
    s.set_defaults(func=cmd_simulate)

    c = sub.add_parser("collect", help="collect a dataset with the base controller (DFC)")
    c.add_argument("--protocol", choices=("sma", "dma", "dma_surf", "test"), required=True)
    c.add_argument("--profile", choices=("quick", "paper"), default="paper")
    c.add_argument("--out", type=Path, required=True, help="dataset folder")
    c.add_argument("--seed", dest="seed_dataset", type=int, default=0, help="protocol seed")
    c.add_argument("--config", type=Path, help="JSON config (plant, gains ...)")
    _workers_flag(c)
    c.set_defaults(func=cmd_collect)

    t = sub.add_parser("train", help="train the model-approximator ensemble on a dataset")
    t.add_argument("--data", type=Path, required=True, help="dataset folder from vaicam collect")
    t.add_argument("--state", choices=("sma", "dma", "dmap"), required=True,
                   help="state layout: sma = (z, zdot, f_z), dma = (z, zdot, v, f_z), "
                        "dmap = (z, zdot, v, y, f_z)")
    t.add_argument("--out", type=Path, required=True, help="model folder")
    t.add_argument("--epochs", type=int, help="override ensemble.epochs")
    t.add_argument("--seed", dest="seed_model", type=int, default=0)
    t.add_argument("--config", type=Path, help="JSON config (ensemble section)")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("experiment", help="Experiment I (ma), II (control) or III (extensions)",
                       description="ma / control need --sma --dma --test; extensions "
                       "(bound, hybrid, VAICAM+, DMA-P, unseen and variable surfaces) "
                       "collects and trains what it needs under OUT unless --sma/--dma "
                       "are given")
    e.add_argument("which", choices=("ma", "control", "extensions"))
    e.add_argument("--sma", type=Path, help="SMA model folder")
    e.add_argument("--dma", type=Path, help="DMA model folder")
    e.add_argument("--test", type=Path, help="test dataset folder (ma, control)")
    e.add_argument("--out", type=Path, required=True)
    e.add_argument("--profile", choices=("quick", "paper"), default="quick",
                   help="extensions: size of the study (default quick)")
    e.add_argument("--controllers", default=None,
                   help="extensions: comma-separated subset (default: all)")
    e.add_argument("--config", type=Path, help="JSON config applied to every episode")
    _workers_flag(e)
    e.set_defaults(func=cmd_experiment)

    r = sub.add_parser("reproduce", help="the whole study: datasets, models, Experiments I+II")
    r.add_argument("--profile", choices=("quick", "paper"), default="paper")
    r.add_argument("--out", type=Path, default=Path("results/paper"))
    r.add_argument("--fresh", action="store_true", help="delete OUT and start over")
    r.add_argument("--seed", dest="seed_dataset", type=int, default=0)
    r.add_argument("--config", type=Path, help="JSON config applied to every stage")
    r.add_argument("--extensions", action="store_true",
                   help="also run Experiment III (vaicam experiment extensions) on the same "
                        "profile and models, as a section of report.md")
    _workers_flag(r)
    r.set_defaults(func=cmd_reproduce)

    b = sub.add_parser("bench", help="time physics, DFC loop and the VAICAM control step")
    b.add_argument("--out", type=Path, help="write the report as JSON")
    b.add_argument("--model", type=Path, help="DMA model folder (default: train a small one)")
    b.set_defaults(func=cmd_bench)

    # export / render / export-trace: their optional extras are checked when they run.
    from vaicam.ecosystem.cli_commands import register as _register_ecosystem

    for register in dict.fromkeys([*_EXTRA_COMMANDS, _register_ecosystem]):
        register(sub)
    return p


# Further subcommands register themselves here (keeps this file about parsing).
_EXTRA_COMMANDS: list[Callable] = [_register_faults, _register_tune_hybrid]


def _single_threaded_blas():
    """One BLAS thread per process: vaicam parallelises over processes, and the tiny
    matrices of the control loop get slower (up to 8x under load) with more threads."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a core dependency
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        with _single_threaded_blas():
            return int(args.func(args) or 0)
    except VaicamError as exc:
        print(f"vaicam: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vaicam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
