"""``vaicam simulate``, ``vaicam collect`` and ``vaicam train``: one episode, a dataset, a model."""

from __future__ import annotations

import argparse
from pathlib import Path

from vaicam.cli.common import (
    add_data_variant_flag,
    add_episode_flags,
    add_fault_argument,
    add_plant_flag,
    add_workers_flags,
    executor_of,
    positive_workers,
    resolve_config,
)
from vaicam.version import __version__


def cmd_simulate(args: argparse.Namespace) -> int:
    from vaicam.config import to_dict
    from vaicam.control.builders import make_residual_controller, supervised_config
    from vaicam.data.episodes import write_episode
    from vaicam.experiments.palette import label_of_controller
    from vaicam.experiments.plots import plot_episode
    from vaicam.io import atomic_write_json, output_folder
    from vaicam.rollout.episode import run_episode

    # the supervision the controller's row asks for (config.json records what ran)
    cfg = supervised_config(resolve_config(args))
    _check_model_flag(cfg, args.model)
    optimizer, layout = make_residual_controller(cfg, args.model)   # before the folder
    with output_folder(args.out) as out:    # removed again if the episode fails
        res = run_episode(cfg, optimizer=optimizer, layout=layout,
                          progress=not args.no_progress, faults=args.fault)
        write_episode(out / "episode.parquet", res.columns,
                      metadata={"controller": cfg.episode.controller, "version": __version__})
        atomic_write_json(out / "config.json", to_dict(cfg))
        atomic_write_json(out / "metrics.json", {**res.metrics,
                                                 "plant_hardware": cfg.plant.hardware})
        m = res.metrics
        if args.plot:
            plot_episode(res.columns, out / "episode.png", cfg=cfg,
                         title=f"{label_of_controller(m['controller'])} at {m['speed_mps']} "
                               f"m/s: RMSE {m['rmse_n']:.3f} N")
    print(f"{m['controller']} on plant {cfg.plant.hardware}: rmse {m['rmse_n']:.4f} N (true "
          f"force {m['rmse_true_n']:.4f} N), "
          f"max f_z {m['max_f_z_n']:.2f} N, "
          f"status {m['status']}, {m['steps']} steps in {m['wall_time_s']:.2f} s "
          f"({m['realtime_factor']:.1f}x real time) -> {out}")
    return 0


def _check_model_flag(cfg, model) -> None:
    """A controller that needs a model, without ``--model``: say so in the CLI's words."""
    from vaicam.errors import ConfigError
    from vaicam.registry import controller_info

    info = controller_info(cfg.episode.controller)
    if info.layout is not None and model is None:
        what = ("declares layout" if info.is_plugin else "needs a model of layout")
        raise ConfigError(f"controller '{info.name}' {what} '{info.layout}': it needs --model "
                          f"(a model folder from 'vaicam train --state {info.layout}')")


def cmd_collect(args: argparse.Namespace) -> int:
    from vaicam.rollout.collect import collect

    cfg = resolve_config(args)
    m = collect(args.protocol, args.profile, args.out, seed=args.seed_dataset,
                workers=positive_workers(args), cfg=cfg, progress=not args.no_progress,
                executor=executor_of(args), variant=args.data_variant)
    variant = m.get("data_variant") or "none (the test set never explores)"
    print(f"collected {m['n_episodes']} episodes ({m['total_rows']} rows), data variant "
          f"{variant} -> {args.out}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from vaicam.ma.pipeline import train_model
    from vaicam.ma.train import best_epoch_number

    cfg = resolve_config(args)
    if args.epochs is not None:
        from vaicam.config import override

        cfg = override(cfg, "ensemble", epochs=args.epochs)
    h = train_model(args.data, args.state, args.out, cfg=cfg, seed=args.seed_model,
                    progress=not args.no_progress, check_protocol=not args.any_protocol)
    print(f"trained {args.state} ensemble on {h['n_train']} transitions: best val loss "
          f"{h['best_val_loss']:.4g} at epoch {best_epoch_number(h)} (1-based), "
          f"{h['wall_time_s']:.1f} s "
          f"-> {args.out}")
    return 0


def cmd_warm_up(args: argparse.Namespace) -> int:
    import vaicam.jit as jit
    from vaicam.rollout.episode import warm_up

    if not jit.COMPILED:
        print(f"nothing to compile: the laws run {jit.describe()}")
        return 0
    seconds = warm_up(models=not args.dfc_only)
    print(f"control laws compiled or loaded in {seconds:.1f} s; {jit.describe()}")
    return 0


def register(sub) -> None:
    """Add ``simulate``, ``collect``, ``train`` and ``warm-up`` to the ``vaicam``
    subparsers."""
    w = sub.add_parser("warm-up", help="compile the control laws into the cache now (the "
                                       "first episode of a new install then starts at once)",
                       description="Compiles (once per machine and version, ~20-40 s) or "
                       "loads the numba-compiled control laws of the DFC and the learned "
                       "controllers. 'make setup' runs it after the install.")
    w.add_argument("--dfc-only", action="store_true", help="only the DFC's laws")
    w.set_defaults(func=cmd_warm_up)

    s = sub.add_parser("simulate", help="run one episode and save its trace and metrics")
    add_episode_flags(s)
    s.add_argument("--out", type=Path, required=True, help="output folder")
    add_plant_flag(s)
    s.add_argument("--plot", action="store_true", help="also write episode.png")
    s.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_fault_argument(s)
    s.set_defaults(func=cmd_simulate)

    c = sub.add_parser("collect", help="collect a dataset with the base controller (DFC)")
    c.add_argument("--protocol", choices=("sma", "dma", "dma_surf", "dma_suite", "test"),
                   required=True)
    c.add_argument("--profile", choices=("quick", "paper"), default="paper")
    c.add_argument("--out", type=Path, required=True, help="dataset folder")
    c.add_argument("--seed", dest="seed_dataset", type=int, default=0, help="protocol seed")
    c.add_argument("--config", type=Path, help="JSON config (plant, gains ...)")
    add_plant_flag(c)
    add_data_variant_flag(c)
    add_workers_flags(c)
    c.set_defaults(func=cmd_collect)

    t = sub.add_parser("train", help="train the model-approximator ensemble on a dataset")
    t.add_argument("--data", type=Path, required=True, help="dataset folder from vaicam collect")
    from vaicam.ma.layouts import LAYOUTS

    t.add_argument("--state", choices=tuple(LAYOUTS), required=True,
                   help="state layout: sma = (z, zdot, f_z), dma = (z, zdot, v, f_z), "
                        "dmap = (z, zdot, v, y, f_z); the Markov layouts of issue 13 "
                        "(action: the command increment dz_cmd): dma_inc = dma's state, "
                        "dma_hist = (z, zdot, v, dz_cmd_prev, df_prev, f_z), dma_hist_noz "
                        "= dma_hist without z, sma_hist = (z, zdot, dz_cmd_prev, df_prev, "
                        "f_z)")
    t.add_argument("--out", type=Path, required=True, help="model folder")
    t.add_argument("--epochs", type=int, help="override ensemble.epochs")
    t.add_argument("--seed", dest="seed_model", type=int, default=0)
    t.add_argument("--config", type=Path, help="JSON config (ensemble section)")
    t.add_argument("--any-protocol", action="store_true",
                   help="train even if the dataset's protocol is not the layout's own "
                        "(e.g. a DMA model on static SMA data)")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=cmd_train)
