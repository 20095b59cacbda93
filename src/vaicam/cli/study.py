"""The study commands: ``experiment``, ``reproduce``, ``headline``, ``bench``, ``faults``
and the tunings (``tune-hybrid``, ``tune-dfc``, ``tune-adaptive``, ``tune-plus``, ``dfc-gain``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from vaicam.cli.common import (
    add_data_variant_flag,
    add_fault_argument,
    add_plant_flag,
    add_workers_flags,
    executor_of,
    positive_int,
    positive_workers,
    resolve_config,
    with_plant,
)
from vaicam.errors import ConfigError


def cmd_experiment(args: argparse.Namespace) -> int:
    from vaicam.io import output_folder

    if args.which == "extensions":
        if args.surfaces == "suite":
            return cmd_suite(args)
        return cmd_extensions(args)
    if getattr(args, "force_freqs", None) and args.which != "control":
        raise ConfigError("--force-freqs is a variant of experiment control (Experiment II)")
    if args.which == "control":
        _control_controllers(args)
    needed = ("sma", "dma", "test") if args.which == "ma" else ("test", *args.layouts)
    missing = [f"--{k}" for k in needed if getattr(args, k) is None]
    if missing:
        raise ConfigError(f"experiment {args.which} needs {' '.join(missing)} "
                          "(model and dataset folders, e.g. from 'vaicam reproduce')")
    positive_workers(args)
    _check_inputs(args)                  # before the output folder exists
    args.control_cfg = _control_config(args) if args.which == "control" else None
    with output_folder(args.out):
        return _run_experiment(args)


def _control_controllers(args: argparse.Namespace) -> None:
    """Experiment II's controllers (``--controllers``: built-ins and plug-ins, checked and
    imported now) into ``args.ctrls``, and the model layouts they need into ``args.layouts``."""
    from vaicam.experiments.experiment_control import (
        CONTROLLERS,
        check_controllers,
        check_eta_reference,
    )
    from vaicam.registry import layout_of

    names = [c.strip() for c in args.controllers.split(",")] if args.controllers else CONTROLLERS
    args.ctrls = check_controllers([c for c in names if c], CONTROLLERS)
    check_eta_reference(args.eta_reference, args.ctrls)
    args.layouts = tuple(dict.fromkeys(layout for c in args.ctrls
                                       if (layout := layout_of(c)) is not None))
    bad = [x for x in args.layouts if x not in ("sma", "dma")]
    if bad:
        raise ConfigError(f"experiment control takes --sma and --dma models only; a "
                          f"controller needs {bad[0]!r}")


def _check_inputs(args: argparse.Namespace) -> None:
    """Fail on a wrong model or dataset folder before anything is created."""
    from vaicam.data.episodes import load_dataset
    from vaicam.ma.checkpoint import load_checkpoint

    for layout in ("sma", "dma"):
        if getattr(args, layout, None) is not None:
            load_checkpoint(getattr(args, layout), expected_layout=layout)
    if getattr(args, "dma_m", None) is not None:
        from vaicam.registry import VAICAM_M_LAYOUT

        load_checkpoint(args.dma_m, expected_layout=VAICAM_M_LAYOUT)
    if getattr(args, "test", None) is not None:
        load_dataset(args.test, verify=False)


def _run_experiment(args: argparse.Namespace) -> int:
    if args.which == "ma":
        from vaicam.experiments.experiment_ma import run_experiment_ma
        from vaicam.experiments.report import ma_table_markdown

        ma = run_experiment_ma(args.sma, args.dma, args.test, args.out,
                               workers=positive_workers(args), progress=not args.no_progress)
        _print_caveat(ma.get("profile"), ma, None)
        print(ma_table_markdown(ma))
    elif args.force_freqs:
        from vaicam.experiments.experiment_control import run_force_freqs

        summary = run_force_freqs(args.sma, args.dma, args.test, args.out, args.force_freqs,
                                  cfg=args.control_cfg, workers=positive_workers(args),
                                  progress=not args.no_progress, controllers=args.ctrls,
                                  executor=executor_of(args))
        print(summary["markdown"], end="")
    else:
        from vaicam.experiments.experiment_control import run_experiment_control
        from vaicam.experiments.report import control_table_markdown

        control = run_experiment_control(args.sma, args.dma, args.test, args.out,
                                         cfg=args.control_cfg,
                                         workers=positive_workers(args),
                                         progress=not args.no_progress,
                                         controllers=args.ctrls,
                                         executor=executor_of(args),
                                         eta_reference=args.eta_reference)
        _print_caveat(control.get("profile"), None, control)
        print(control_table_markdown(control))
    print(f"-> {args.out}")
    return 0


def _print_caveat(profile: str | None, ma, control) -> None:
    """The smoke-test warning above a table of a test set that is not the paper profile's."""
    if profile not in (None, "paper"):
        from vaicam.experiments.report_text import profile_caveat

        print(profile_caveat(profile, ma, control))


def _control_config(args: argparse.Namespace):
    """Experiment II's config: the test set's own (None) or, with ``--config`` and / or
    ``--plant``, those applied over the test set's config (the references and plant the
    lines were drawn with; only what they name changes)."""
    if getattr(args, "config", None) is None and getattr(args, "plant", None) is None:
        return None
    from vaicam.config import default_config, from_dict, load_config_file
    from vaicam.data.episodes import load_dataset

    base = from_dict(load_dataset(args.test, verify=False).manifest["config"], default_config())
    cfg = load_config_file(args.config, base) if args.config is not None else base
    return with_plant(args, cfg)


def ext_sizes_of(args: argparse.Namespace):
    """``--speeds`` / ``--per-speed``: a subset of the profile's Experiment III lines."""
    from vaicam.errors import ConfigError
    from vaicam.experiments.experiment_ext import EXT_SIZES, ExtSizes

    if args.speeds is None and args.per_speed is None:
        return None
    base = EXT_SIZES.get(args.profile, EXT_SIZES["quick"])
    try:
        speeds = (tuple(float(v) for v in args.speeds.split(",")) if args.speeds
                  else base.speeds)
    except ValueError:
        raise ConfigError(f"--speeds must be comma-separated numbers, got {args.speeds!r}") \
            from None
    per = base.per_speed if args.per_speed is None else args.per_speed
    if per < 1 or not speeds:
        raise ConfigError("--per-speed must be >= 1 and --speeds not empty")
    return ExtSizes(speeds, per)


def cmd_suite(args: argparse.Namespace) -> int:
    """``vaicam experiment extensions --surfaces suite``: Experiment III on the surface suite."""
    from vaicam.experiments.experiment_control import check_controllers
    from vaicam.experiments.experiment_suite import (
        SUITE_CONTROLLERS,
        run_experiment_suite,
        suite_table_markdown,
    )
    from vaicam.io import output_folder

    if args.sma or args.dma or args.dma_m:
        raise ConfigError("--surfaces suite trains its own models on the suite's data "
                          "(OUT/models); --sma, --dma and --dma-m do not apply")
    ctrls = (tuple(c.strip() for c in args.controllers.split(",") if c.strip())
             if args.controllers else SUITE_CONTROLLERS)
    ctrls = check_controllers(ctrls, SUITE_CONTROLLERS)
    if args.model_seeds < 1:
        raise ConfigError("--model-seeds must be >= 1")
    cfg = resolve_config(args)
    workers = positive_workers(args)
    sizes = ext_sizes_of(args)
    with output_folder(args.out):
        suite = run_experiment_suite(args.profile, args.out, cfg=cfg,
                                     model_seeds=tuple(range(args.model_seeds)),
                                     controllers=ctrls, sizes=sizes, workers=workers,
                                     progress=not args.no_progress,
                                     executor=executor_of(args))
    print(suite_table_markdown(suite))
    print(f"-> {args.out} ({suite['wall_time_s']:.0f} s)")
    return 0


def cmd_extensions(args: argparse.Namespace) -> int:
    from vaicam.experiments.experiment_control import check_controllers
    from vaicam.experiments.experiment_ext import (
        EXT_CONTROLLERS,
        extensions_table_markdown,
        run_experiment_extensions,
    )
    from vaicam.io import output_folder
    from vaicam.registry import VAICAM_M_LAYOUT

    models = {k: v for k, v in (("sma", args.sma), ("dma", args.dma),
                                (VAICAM_M_LAYOUT, args.dma_m)) if v is not None}
    ctrls = (tuple(c.strip() for c in args.controllers.split(",") if c.strip())
             if args.controllers else EXT_CONTROLLERS)
    ctrls = check_controllers(ctrls, EXT_CONTROLLERS)     # plug-ins imported here
    cfg = resolve_config(args)
    workers = positive_workers(args)
    sizes = ext_sizes_of(args)
    _check_inputs(args)
    with output_folder(args.out):
        ext = run_experiment_extensions(args.profile, args.out, cfg=cfg, models=models,
                                        workers=workers, progress=not args.no_progress,
                                        executor=executor_of(args), controllers=ctrls,
                                        variant=args.data_variant,
                                        surfaces=(args.surfaces.split(",") if args.surfaces
                                                  else None),
                                        sizes=sizes)
    print(extensions_table_markdown(ext))
    print(f"-> {args.out}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from vaicam.experiments.reproduce import reproduce

    cfg = resolve_config(args)
    reproduce(args.profile, args.out, seed=args.seed_dataset, workers=positive_workers(args),
              model_seeds=args.model_seeds,
              fresh=args.fresh, cfg=cfg, progress=not args.no_progress,
              executor=executor_of(args), extensions=args.extensions,
              variant=args.data_variant, force_freqs=args.force_freqs)
    print(f"report: {Path(args.out) / 'report.md'}")
    return 0


def cmd_headline(args: argparse.Namespace) -> int:
    import sys

    from vaicam.experiments.headline import (
        headline_markdown,
        load_results,
        replace_block,
        run_commit,
    )

    results = load_results(args.run)
    block = headline_markdown(results, run_label=str(args.run))
    commit, dirty = run_commit(results)
    if commit is None or dirty:
        print(f"vaicam: warning: {args.run}/results.json "
              + ("records no git commit (run 'vaicam reproduce' from a git checkout to "
                 "have one)" if commit is None else "was made with uncommitted changes"),
              file=sys.stderr)
    if args.readme is not None:
        replace_block(args.readme, block, results.get("plant_hardware", "ideal"))
        print(f"headline table of {args.run} -> {args.readme}")
    else:
        print(block, end="")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from vaicam.experiments.bench import format_report, run_bench
    from vaicam.io import atomic_write_json

    if args.argmin is not None:
        from vaicam.experiments.argmin import agreement_markdown, run_argmin_agreement

        positive_workers(args)
        result = run_argmin_agreement(args.argmin, workers=args.workers,
                                      progress=not args.no_progress)
        print(agreement_markdown(result))
        print(f"-> {args.argmin / 'argmin' / 'argmin.json'}")
        return 0
    if args.lockstep:
        from vaicam.experiments.bench import bench_lockstep, format_lockstep

        if args.model is None:
            raise ConfigError("bench --lockstep needs --model (a DMA model folder)")
        rows = bench_lockstep(args.model)
        print(format_lockstep(rows))
        if args.out:
            atomic_write_json(args.out, {"lockstep": rows})
        return 0

    report = run_bench(args.model, repeat=args.repeat, sma_dir=args.sma)
    print(format_report(report))
    if args.out:
        atomic_write_json(args.out, report)
        print(f"-> {args.out}")
    return 0


def cmd_faults(args: argparse.Namespace) -> int:
    from vaicam.config import load_config_file
    from vaicam.experiments.campaign import fmt_value, run_campaign

    positive_workers(args)
    cfg = load_config_file(args.config) if args.config else None
    faults = ["none", *(str(f) for f in args.fault)] if args.fault else None
    result = run_campaign(args.out, seeds=args.seeds, profile=args.profile, sma=args.sma,
                          dma=args.dma, workers=args.workers, faults=faults,
                          controllers=args.controllers, progress=not args.no_progress,
                          epochs=args.epochs, cfg=cfg, model_seeds=args.model_seeds,
                          chatter_response=args.chatter_response,
                          models_from=args.models_from)
    s = result["summary"]
    print(f"fault campaign: {s['survived']}/{s['total']} cases survived, peak force "
          f"{fmt_value(s['peak_force_n'])} N ({s['peak_case']}), slowest time to "
          f"fallback {fmt_value(s['slowest_time_to_fallback_ms'])} ms ({s['slowest_case']}) "
          f"-> {Path(args.out) / 'faults.md'}")
    return 0


def _campaign_controllers(text: str) -> list[str]:
    from vaicam.experiments.campaign import ALLOWED

    names = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in names if c not in ALLOWED]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"controllers must be a comma-separated subset of "
                                         f"{', '.join(ALLOWED)}, got {text!r}")
    return names


def cmd_tune_hybrid(args: argparse.Namespace) -> int:
    from vaicam.config import default_config, load_config_file
    from vaicam.experiments.tune_hybrid import tune_hybrid
    from vaicam.io import atomic_write_json

    positive_workers(args)
    cfg = load_config_file(args.config) if args.config else default_config()
    grid = dict(args.grid) if args.grid else None
    rep = tune_hybrid(args.profile, args.seed, grid, cfg, args.max_duration, args.workers,
                      progress=not args.no_progress)
    atomic_write_json(args.out, rep)
    b = rep["best"]
    gains = ", ".join(f"{k} = {v:g}" for k, v in b["gains"].items())
    print(f"tune-hybrid: {len(rep['results'])} grid points x {len(rep['plans'])} DMA training "
          f"plans in {rep['wall_time_s']:.0f} s; best {gains}: mean RMSE "
          f"{b['rmse_mean_n']:.4f} N -> {args.out}")
    return 0


def cmd_tune_dfc(args: argparse.Namespace) -> int:
    from vaicam.config import default_config, load_config_file
    from vaicam.experiments.tune_dfc import to_markdown, tune_dfc
    from vaicam.io import atomic_write_json

    workers = positive_workers(args)
    cfg = with_plant(args, load_config_file(args.config) if args.config else default_config())
    grid = dict(args.grid) if args.grid else None
    rep = tune_dfc(args.profile, args.seed, grid, cfg, args.max_duration, workers,
                   progress=not args.no_progress)
    atomic_write_json(args.out, rep)
    print(to_markdown(rep))
    b, c = rep["best"], rep["chosen"]
    print(f"tune-dfc on plant {rep['plant_hardware']}: {len(rep['results'])} grid points x "
          f"{len(rep['plans'])} DMA training plans in {rep['wall_time_s']:.0f} s; best ki_mpns = {b['gains']['ki_mpns']:g} "
          f"({b['rmse_mean_n']:.4f} N); chosen (gain margin {rep['margin']:g}) kp_mpn = "
          f"{c['gains']['kp_mpn']:g}, ki_mpns = {c['gains']['ki_mpns']:g}: mean RMSE "
          f"{c['rmse_mean_n']:.4f} N -> {args.out}")
    return 0


def _grid_arg(text: str) -> tuple[str, tuple[float, ...]]:
    try:
        name, vals = text.split("=", 1)
        return name.strip(), tuple(float(v) for v in vals.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FIELD=v1,v2,..., got {text!r}") from None


def cmd_tune_plus(args: argparse.Namespace) -> int:
    from vaicam.experiments.tune_plus import tune_vaicam_plus

    res = tune_vaicam_plus(args.model, args.out, test_dir=args.test,
                           progress=not args.no_progress)
    print(f"tune-plus: chosen {res['chosen']} {res['chosen_optimizer_plus']} -> {args.out}")
    return 0


def cmd_dfc_gain(args: argparse.Namespace) -> int:
    from vaicam.experiments.dfc_gain import dfc_gain_sweep, to_markdown
    from vaicam.io import atomic_write_json

    r = dfc_gain_sweep(args.model)
    print(to_markdown(r))
    if args.out:
        atomic_write_json(args.out, r)
        print(f"-> {args.out}")
    return 0


def cmd_digests(args: argparse.Namespace) -> int:
    import vaicam.jit as jit
    from vaicam.experiments.digests import run_digests

    now, changed = run_digests(args.out, args.compare, which=args.cases, loop=args.loop)
    print(f"{len(now)} episodes digested, laws {jit.describe()}"
          + (f" -> {args.out}" if args.out else ""))
    if changed is None:
        return 0
    if changed:
        print(f"{len(changed)} differ from {args.compare}: {', '.join(changed)}")
        return 1
    print(f"every column and metric identical to {args.compare}")
    return 0


def cmd_stability(args: argparse.Namespace) -> int:
    from vaicam.config import load_config_file
    from vaicam.experiments.stability import stability_report, to_markdown
    from vaicam.io import atomic_write_json

    cfg = load_config_file(args.config) if args.config else None
    profiles = (args.plant,) if args.plant else ("ideal", "fci")
    rep = stability_report(profiles, cfg, steps=args.steps)
    print(to_markdown(rep), end="")
    if args.out:
        atomic_write_json(args.out, rep)
        print(f"-> {args.out}")
    return 0


def register(sub) -> None:
    """Add the study commands to the ``vaicam`` subparsers."""
    for add in (_add_experiment, _add_reproduce, _add_headline, _add_bench, _add_faults, _add_tune_hybrid,
                _add_tune_dfc, _add_tune_adaptive, _add_tune_plus, _add_dfc_gain, _add_digests,
                _add_stability):
        add(sub)


def _add_stability(sub) -> None:
    s = sub.add_parser("stability", help="the plant's DFC stability limit on static contact: "
                                         "measured (bisection) vs the analytic bound",
                       description="The largest DFC integral gain that decays on static "
                       "contact, bisected on short static episodes, beside the gain margin "
                       "of the loop integrator + delay + filters computed from the same "
                       "plant parameters (vaicam.experiments.stability)")
    add_plant_flag(s)
    s.add_argument("--steps", type=positive_int, default=6,
                   help="bisection steps (default 6: ~7 %% resolution)")
    s.add_argument("--config", type=Path, help="JSON config (partial ok)")
    s.add_argument("--out", type=Path, help="write the report as JSON")
    s.set_defaults(func=cmd_stability)



def _add_experiment(sub) -> None:
    e = sub.add_parser("experiment", help="Experiment I (ma), II (control) or III (extensions)",
                       description="ma needs --sma --dma --test, control needs --test and "
                       "the models of its controllers (their data variant is read from the "
                       "models); extensions (perfect, dfc_tuned, hybrid, "
                       "VAICAM+, DMA-P, unseen and variable surfaces) "
                       "collects and trains what it needs under OUT unless --sma/--dma "
                       "are given")
    e.add_argument("which", choices=("ma", "control", "extensions"))
    e.add_argument("--sma", type=Path, help="SMA model folder")
    e.add_argument("--dma", type=Path, help="DMA model folder")
    e.add_argument("--dma-m", type=Path, dest="dma_m",
                   help="extensions: the VAICAM-M model folder (layout dma_hist)")
    e.add_argument("--surfaces", default=None,
                   help="extensions: comma-separated subset of default,soft,pad_mu; or "
                        "'suite': the surface suite (vaicam.surfaces.SUITE: training and "
                        "unseen surfaces, the models trained on the suite's data, "
                        "--model-seeds of them)")
    e.add_argument("--model-seeds", type=int, default=3, dest="model_seeds",
                   help="extensions --surfaces suite: training seeds per learned model "
                        "(default 3)")
    e.add_argument("--speeds", default=None,
                   help="extensions: comma-separated subset of speeds [m/s] (reduced run)")
    e.add_argument("--per-speed", type=int, default=None, dest="per_speed",
                   help="extensions: test lines per speed (reduced run)")
    e.add_argument("--test", type=Path, help="test dataset folder (ma, control)")
    e.add_argument("--out", type=Path, required=True)
    e.add_argument("--profile", choices=("quick", "paper"), default="quick",
                   help="extensions: size of the study (default quick)")
    e.add_argument("--controllers", default=None,
                   help="control, extensions: comma-separated controllers (default: every "
                        "built-in one of the experiment); built-in names and your own: "
                        "'package.module:Class', 'file.py:Class' or an entry point of group "
                        "vaicam.controllers (docs/own_controller.md)")
    e.add_argument("--eta-reference", default=None, dest="eta_reference", metavar="NAME",
                   help="control: the controller η is taken against, η X = RMSE X / RMSE "
                        "NAME (one of --controllers; default vaicam when it runs, else no η)")
    e.add_argument("--config", type=Path, help="JSON config applied to every episode")
    add_force_freqs_flag(e)
    add_plant_flag(e)
    add_data_variant_flag(e)
    add_workers_flags(e)
    e.set_defaults(func=cmd_experiment)


def _force_freqs_arg(text: str) -> tuple[float, ...]:
    import math

    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        vals = ()
    if not vals or not all(math.isfinite(v) and 0.0 < v <= 50.0 for v in vals):
        raise argparse.ArgumentTypeError(f"expected comma-separated frequencies in (0, 50] "
                                         f"Hz, e.g. 1,2,5; got {text!r}")
    return vals


def add_force_freqs_flag(p) -> None:
    p.add_argument("--force-freqs", type=_force_freqs_arg, default=None, dest="force_freqs",
                   metavar="F1,F2,...",
                   help="Experiment II on faster force references: every test line with its "
                        "force sine at each of these frequencies [Hz] (e.g. 1,2,5); "
                        "reproduce trains its models on the 'fast' data variant (force sines "
                        "up to 5 Hz) for it")


def _add_headline(sub) -> None:
    h = sub.add_parser("headline", help="the README's headline table from a finished run",
                       description="Print the headline table (Experiment II per speed: the "
                       "paper's Table 4 beside this run, and the tuned DFC) from RUN/"
                       "results.json; with --readme, replace the block between "
                       "'<!-- headline:start -->' and '<!-- headline:end -->' instead "
                       "(a run on the fci plant: its own block, '<!-- headline-fci:start "
                       "-->' ... '<!-- headline-fci:end -->')")
    h.add_argument("--run", type=Path, required=True,
                   help="folder of a finished 'vaicam reproduce' run (e.g. results/paper)")
    h.add_argument("--readme", type=Path, default=None,
                   help="README to update in place (atomically) between the markers")
    h.set_defaults(func=cmd_headline)


def _add_reproduce(sub) -> None:
    r = sub.add_parser("reproduce", help="the whole study: datasets, models, Experiments I+II")
    r.add_argument("--profile", choices=("quick", "paper"), default="paper")
    r.add_argument("--out", type=Path, default=Path("results/paper"))
    r.add_argument("--fresh", action="store_true", help="delete OUT and start over")
    r.add_argument("--seed", dest="seed_dataset", type=int, default=0)
    r.add_argument("--config", type=Path, help="JSON config applied to every stage")
    add_plant_flag(r)
    add_force_freqs_flag(r)
    r.add_argument("--extensions", action="store_true",
                   help="also run Experiment III (vaicam experiment extensions) on the same "
                        "profile and models, and every other data variant's Experiments I "
                        "and II (OUT/<variant>/) on the same test set, as sections of "
                        "report.md")
    r.add_argument("--model-seeds", type=int, default=1, dest="model_seeds",
                   help="also run Experiment II's learned controllers with models of this "
                        "many training seeds on the same data and report the spread per "
                        "cell (default 1: the run's own models only)")
    add_data_variant_flag(r)
    add_workers_flags(r)
    r.set_defaults(func=cmd_reproduce)


def _add_bench(sub) -> None:
    b = sub.add_parser("bench", help="time physics, the DFC, VAICAM and ORACLE loops and the "
                       "ensemble forward on this CPU")
    b.add_argument("--out", type=Path, help="write the report as JSON")
    b.add_argument("--model", type=Path, help="DMA model folder (default: train a small one)")
    b.add_argument("--sma", type=Path, help="SMA model folder for ORACLE (default: train a "
                   "small one)")
    b.add_argument("--repeat", type=int, default=3,
                   help="closed-loop episodes per loop, interleaved (best of; default 3)")
    b.add_argument("--argmin", type=Path, metavar="RUN",
                   help="instead: coarse-to-fine vs the dense grid on every step of one test "
                        "line per speed (ORACLE, VAICAM, VAICAM+) with the models and test "
                        "set of a 'vaicam reproduce' folder; writes RUN/argmin/ and a "
                        "report.md section")
    b.add_argument("--lockstep", action="store_true",
                   help="instead: lock-step groups of 2, 3, 5 VAICAM lines against the same "
                        "lines one by one (CPU us per episode step; needs --model)")
    add_workers_flags(b)
    b.set_defaults(func=cmd_bench)


def _add_faults(sub) -> None:
    from vaicam.experiments.campaign import (
        ALLOWED,
        CAMPAIGN_LINES,
        CHATTER_RESPONSES,
        CONTROLLERS,
    )

    f = sub.add_parser("faults", help="fault-injection campaign (every fault x "
                                      "dfc/oracle_safe/vaicam_safe x seeds)")
    f.add_argument("--out", type=Path, required=True, help="output folder (faults.md, .json)")
    f.add_argument("--seeds", type=int, default=1, help="seeds per case (default 1)")
    f.add_argument("--model-seeds", type=int, default=1,
                   help="training seeds of the learned controllers' models (default 1); a "
                        "case survives only if it survives with every one")
    f.add_argument("--chatter-response", choices=CHATTER_RESPONSES, default="fallback",
                   help="safety.supervisor.chatter_response of every case (default fallback)")
    f.add_argument("--profile", choices=tuple(CAMPAIGN_LINES), default="quick",
                   help="quick: 0.6 m line, paper: 1.2 m line")
    f.add_argument("--sma", type=Path, help="SMA model folder (default: train a quick one "
                                            "into OUT/models)")
    f.add_argument("--dma", type=Path, help="DMA model folder (default: train a quick one)")
    f.add_argument("--epochs", type=int, help="epochs for models trained here")
    f.add_argument("--models-from", type=Path, dest="models_from",
                   help="a 'vaicam reproduce' run whose models to use (its models/sma, "
                        "models/dma and, with --model-seeds N, the models/<layout>-train<k> "
                        "of 'reproduce --model-seeds N') instead of training quick ones")
    f.add_argument("--controllers", type=_campaign_controllers, default=list(CONTROLLERS),
                   help="comma-separated subset of " + ",".join(ALLOWED) + " (default "
                        + ",".join(CONTROLLERS) + ": the supervised ORACLE and VAICAM)")
    add_fault_argument(f)
    f.add_argument("--config", type=Path, help="JSON config applied to every case")
    f.add_argument("--workers", type=int, default=None, help="worker processes (default: all)")
    f.add_argument("--no-progress", action="store_true", help="no progress bars")
    f.set_defaults(func=cmd_faults)


def _add_tune_hybrid(sub) -> None:
    h = sub.add_parser("tune-hybrid", help="grid-search the hybrid force-impedance gains on the "
                                           "DMA training plans")
    h.add_argument("--out", type=Path, required=True, help="JSON file for the results")
    h.add_argument("--profile", choices=("quick", "paper"), default="quick")
    h.add_argument("--seed", type=int, default=0, help="DMA protocol seed")
    h.add_argument("--grid", type=_grid_arg, action="append", metavar="FIELD=V1,V2,...",
                   help="grid of one HybridConfig field (repeatable; default: kp x ki_hz "
                        "as in docs/hybrid.md)")
    h.add_argument("--max-duration", type=float, default=None,
                   help="shorten each training plan to this many seconds")
    h.add_argument("--config", type=Path, help="JSON config (partial ok)")
    h.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    h.add_argument("--no-progress", action="store_true")
    h.set_defaults(func=cmd_tune_hybrid)


def _add_tune_dfc(sub) -> None:
    d = sub.add_parser("tune-dfc", help="grid-search the dfc_tuned PI gains on the DMA "
                                        "training plans (docs/dfc_tuned.md; never a test line)")
    d.add_argument("--out", type=Path, required=True, help="JSON file for the results")
    d.add_argument("--profile", choices=("quick", "paper"), default="paper")
    d.add_argument("--seed", type=int, default=0, help="DMA protocol seed")
    d.add_argument("--grid", type=_grid_arg, action="append", metavar="GAIN=V1,V2,...",
                   help="grid of kp_mpn or ki_mpns (repeatable; default: kp in {1e-6, 1e-4} x "
                        "ki = 1..256 x the paper's, as in docs/dfc_tuned.md)")
    d.add_argument("--max-duration", type=float, default=10.0,
                   help="shorten each training plan to this many seconds (default 10)")
    d.add_argument("--config", type=Path, help="JSON config (partial ok)")
    add_plant_flag(d)
    d.add_argument("--workers", type=int, default=None, help="worker processes (default: all)")
    d.add_argument("--no-progress", action="store_true")
    d.set_defaults(func=cmd_tune_dfc)


def _add_tune_adaptive(sub) -> None:
    d = sub.add_parser("tune-adaptive", help="choose the dfc_adaptive settings on the suite's "
                                             "training plans (docs/dfc_adaptive.md; never a "
                                             "test line or an unseen surface)")
    d.add_argument("--out", type=Path, required=True, help="JSON file for the results")
    d.add_argument("--profile", choices=("quick", "paper"), default="paper")
    d.add_argument("--seed", type=int, default=0, help="dma_suite protocol seed")
    d.add_argument("--fractions", type=_floats, default=None, metavar="G1,G2,...",
                   help="fractions of the identified stability limit (default "
                        "0.125,0.25,0.5,1,2)")
    d.add_argument("--variants", default=None, metavar="V1,V2,...",
                   help="plain, feedforward, guard, feedforward+guard (default: all)")
    d.add_argument("--surfaces", default=None, metavar="S1,S2,...",
                   help="only the plans on these training surfaces (default: every one)")
    d.add_argument("--max-duration", type=float, default=10.0,
                   help="shorten each training plan to this many seconds (default 10)")
    d.add_argument("--config", type=Path, help="JSON config (partial ok)")
    d.add_argument("--workers", type=int, default=None, help="worker processes (default: all)")
    d.add_argument("--no-progress", action="store_true")
    d.set_defaults(func=cmd_tune_adaptive)


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") \
            from None


def cmd_tune_adaptive(args: argparse.Namespace) -> int:
    from vaicam.config import default_config, load_config_file
    from vaicam.experiments.tune_adaptive import (
        FRACTIONS,
        VARIANTS,
        to_markdown,
        tune_adaptive,
    )
    from vaicam.io import atomic_write_json

    workers = positive_workers(args)
    cfg = load_config_file(args.config) if args.config else default_config()
    variants = (tuple(v.strip() for v in args.variants.split(",") if v.strip())
                if args.variants else tuple(VARIANTS))
    surfaces = (tuple(s.strip() for s in args.surfaces.split(",") if s.strip())
                if args.surfaces else None)
    rep = tune_adaptive(args.profile, args.seed, cfg, args.max_duration, workers,
                        progress=not args.no_progress, fractions=args.fractions or FRACTIONS,
                        variants=variants, surfaces=surfaces)
    atomic_write_json(args.out, rep)
    print(to_markdown(rep))
    b, c = rep["best"], rep["chosen"]
    print(f"tune-adaptive: {len(rep['results'])} grid points x {len(rep['plans'])} training "
          f"plans on {', '.join(rep['surfaces'])} in {rep['wall_time_s']:.0f} s; best "
          f"{b['variant']} at {b['settings']['stability_fraction']:g} "
          f"({b['rmse_mean_n']:.4f} N); chosen (gain margin {rep['margin']:g}) "
          f"{c['variant']} at {c['settings']['stability_fraction']:g}: mean RMSE "
          f"{c['rmse_mean_n']:.4f} N -> {args.out}")
    return 0


def _add_tune_plus(sub) -> None:
    p = sub.add_parser("tune-plus", help="choose the VAICAM+ variant on tuning lines "
                                         "(docs/vaicam_plus.md; never the test set)")
    p.add_argument("--model", type=Path, required=True, help="DMA model folder")
    p.add_argument("--out", type=Path, required=True, help="JSON file for the results")
    p.add_argument("--test", type=Path, default=None,
                   help="test dataset folder whose config to use (its episodes are not read)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_tune_plus)


def _add_dfc_gain(sub) -> None:
    g = sub.add_parser("dfc-gain", help="diagnostic: the DFC at multiples of the paper's "
                                        "integral gain next to VAICAM / VAICAM+ (tuning lines)")
    g.add_argument("--model", type=Path, help="DMA model folder (omit: DFC only)")
    g.add_argument("--out", type=Path, help="write the result as JSON")
    g.set_defaults(func=cmd_dfc_gain)


def _add_digests(sub) -> None:
    d = sub.add_parser("digests", help="column digests of every controller, fault kind and "
                                       "feature on short episodes (the same bits compiled or "
                                       "not, on every CPU?)",
                       description="Models are drawn by numpy from a seed (no training), so "
                       "the digests are the same on every CPU. Compare an uncompiled run "
                       "(VAICAM_CYCLE=reference vaicam digests --out a.json) with a compiled "
                       "one (vaicam digests --compare a.json).")
    d.add_argument("--cases", choices=("all", "core"), default="all",
                   help="all: every controller nominal and faulted, every fault kind, the "
                        "features; core: DFC, ORACLE and VAICAM nominal")
    d.add_argument("--loop", choices=("auto", "staged"), default="auto",
                   help="staged: call the laws one by one in every period")
    d.add_argument("--out", type=Path, help="write the digests as JSON")
    d.add_argument("--compare", type=Path, help="digests JSON of an earlier run: exit 1 if any "
                                                "episode differs")
    d.set_defaults(func=cmd_digests)
