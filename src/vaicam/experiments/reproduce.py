"""``vaicam reproduce``: the whole study in one command, resumable.

Stages (each skipped when its outputs are complete and verified):

    collect_test                            -> DIR/data/test/
    collect_sma, collect_dma                -> DIR/data/{sma,dma}/   (the data variant's)
    train_models (SMA and DMA)              -> DIR/models/{sma,dma}/
    experiment_ma                           -> DIR/ma/
    experiment_control                      -> DIR/control/  (per-episode cache)
    plant_limits                            -> DIR/plant/  (stability limit, DFC bandwidths)
    [experiment_extensions_fci]             -> DIR/extensions/  (plant.hardware = "fci":
                                               a reduced Experiment III, VAICAM-M and the
                                               perfect model beside the tuned DFC)
    report                                  -> DIR/report.md, DIR/results.json

The plant profile (``plant.hardware``, ``--plant``) is part of the config: every stage
runs on it, and the reports and ``results.json`` name it (``plant_hardware``).

The training data are recorded with the data variant ``variant`` (default
``paper``: the base controller only, as the paper's Training Procedure says;
``vaicam.data.protocols.DATA_VARIANTS``); the manifests, the models' ``model.json``
and the stage keys record it, so outputs of one variant are never reused for
another. ``--extensions`` adds, on the same test set:

    <other>/collect_sma, ... <other>/experiment_control  -> DIR/<other>/...
        every other data variant's Experiments I and II (model-free controllers'
        episodes shared with DIR/control/)
    experiment_extensions                   -> DIR/extensions/  (Experiment III)

Wall time per stage is kept in ``DIR/timing.json``; a reused stage keeps the
time it took when it ran. Every file is written atomically, so a killed run
leaves only complete files and the rerun continues from there.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

from vaicam.config import VaicamConfig, default_config, to_dict
from vaicam.data.episodes import dataset_fingerprint
from vaicam.data.protocols import DATA_VARIANTS, DEFAULT_DATA_VARIANT, PROFILES, data_variant
from vaicam.errors import ConfigError
from vaicam.experiments.models import model_is_complete
from vaicam.experiments.report import write_report
from vaicam.io import LOCK_FILE, atomic_write_json, output_folder
from vaicam.rollout.collect import collect, dataset_is_complete


def _log(msg: str) -> None:
    print(f"[vaicam reproduce] {msg}", flush=True)


class _Timer:
    def __init__(self, path: Path):
        self.path = path
        self.times: dict[str, float] = json.loads(path.read_text()) if path.is_file() else {}

    def run(self, name: str, done: bool, fn) -> Any:
        if done:
            _log(f"{name}: reusing finished outputs")
            return None
        _log(f"{name}: running")
        t0 = time.perf_counter()
        result = fn()
        self.times[name] = round(time.perf_counter() - t0, 2)
        atomic_write_json(self.path, self.times)
        _log(f"{name}: done in {self.times[name]:.1f} s")
        return result


def _variant_stages(timer: _Timer, root: Path, prefix: str, profile: str, seed: int,
                    variant: str, test_dir: Path, cfg: VaicamConfig, run_kw: dict[str, Any],
                    reuse_from: Path | None = None) -> tuple[dict, dict, dict[str, Path]]:
    """Collect, train and run Experiments I and II for one training-data variant under
    ``root`` (``root/data``, ``root/models``, ``root/ma``, ``root/control``) on the test
    set ``test_dir``; stage names get ``prefix``. Returns ``(ma, control, models)``."""
    from vaicam.experiments.experiment_control import run_experiment_control
    from vaicam.experiments.experiment_ma import run_experiment_ma
    from vaicam.ma.pipeline import train_task
    from vaicam.runner import run_tasks

    workers, progress = run_kw["workers"], run_kw["progress"]
    data = {p: root / "data" / p for p in ("sma", "dma")}
    models = {p: root / "models" / p for p in ("sma", "dma")}
    for p in ("sma", "dma"):
        timer.run(f"{prefix}collect_{p}", dataset_is_complete(data[p], p, profile, seed, variant),
                  lambda p=p: collect(p, profile, data[p], seed=seed, cfg=cfg,
                                      variant=variant, **run_kw))
    todo = [p for p in ("sma", "dma") if not model_is_complete(models[p], data[p])]
    # Both models train side by side, one torch thread each (see ma.pipeline).
    timer.run(f"{prefix}train_models", not todo, lambda: run_tasks(
        train_task, [(str(data[p]), p, str(models[p]), to_dict(cfg), seed,
                     "lines" if progress else "off") for p in todo],
        workers=min(len(todo), workers or 2), desc="train", progress=progress))
    ma_json, ctrl_json = root / "ma" / "ma.json", root / "control" / "control.json"
    key = _inputs_key(models, test_dir, cfg, variant)
    timer.run(f"{prefix}experiment_ma", _stage_done(root / "ma", ma_json, key),
              lambda: _mark(root / "ma", key, run_experiment_ma(
                  models["sma"], models["dma"], test_dir, root / "ma", workers=workers,
                  progress=progress)))
    timer.run(f"{prefix}experiment_control", _stage_done(root / "control", ctrl_json, key),
              lambda: _mark(root / "control", key, run_experiment_control(
                  models["sma"], models["dma"], test_dir, root / "control", cfg=cfg,
                  reuse_from=reuse_from, **run_kw)))
    return json.loads(ma_json.read_text()), json.loads(ctrl_json.read_text()), models


def reproduce(profile: str, out: str | Path, seed: int = 0, workers: int | None = None,
              fresh: bool = False, cfg: VaicamConfig | None = None, progress: bool = True,
              executor=None, extensions: bool = False,
              variant: str = DEFAULT_DATA_VARIANT, model_seeds: int = 1,
              force_freqs: tuple[float, ...] | None = None) -> dict[str, Any]:
    """Run (or resume) the study on the training-data ``variant`` (default ``paper``: the
    paper's protocol). ``extensions`` adds Experiment III (DIR/extensions/) and every
    other data variant's Experiments I and II (DIR/<variant>/, on the same test set).
    ``model_seeds`` > 1 adds Experiment II's learned controllers with models of that many
    training seeds on the same data (:mod:`vaicam.experiments.model_seeds`).
    ``force_freqs``: also Experiment II on faster force references (DIR/force_freqs/),
    with models trained on the ``fast`` data variant (DIR/fast/), which covers them.

    ``out`` is locked while the study runs (:func:`vaicam.io.output_folder`): a second
    process on the same folder fails at once; ``fresh`` empties it under the lock.
    """
    data_variant(variant)                                   # one-line error before any work
    if profile not in PROFILES:       # validate before the folder exists
        raise ConfigError(f"unknown profile {profile!r}; valid profiles: {', '.join(PROFILES)}")
    if isinstance(model_seeds, bool) or not isinstance(model_seeds, int) or model_seeds < 1:
        raise ConfigError(f"--model-seeds must be an integer >= 1, got {model_seeds!r}")
    with output_folder(out) as out:   # one process per output folder
        if fresh:
            for child in out.iterdir():
                if child.name != LOCK_FILE:
                    shutil.rmtree(child) if child.is_dir() else child.unlink()
        return _reproduce(profile, out, seed, workers, cfg, progress, executor, extensions,
                          variant, model_seeds, force_freqs)


def _reproduce(profile: str, out: Path, seed: int, workers: int | None,
               cfg: VaicamConfig | None, progress: bool, executor,
               extensions: bool, variant: str, model_seeds: int = 1,
               force_freqs: tuple[float, ...] | None = None) -> dict[str, Any]:
    from vaicam.experiments.argmin import load_result, load_section
    from vaicam.io import sha256_file

    for stale in out.rglob(".*.tmp"):  # temporary files of a killed run (never read)
        stale.unlink(missing_ok=True)
    from vaicam.provenance import Stopwatch

    watch = Stopwatch()
    cfg = cfg or default_config()
    timer = _Timer(out / "timing.json")
    t_total = time.perf_counter()
    run_kw = {"workers": workers, "progress": progress, "executor": executor}
    test_dir = out / "data" / "test"
    timer.run("collect_test", dataset_is_complete(test_dir, "test", profile, seed),
              lambda: collect("test", profile, test_dir, seed=seed, cfg=cfg, **run_kw))
    ma, control, models = _variant_stages(timer, out, "", profile, seed, variant, test_dir,
                                          cfg, run_kw)
    subs, extra = ["ma", "control"], []
    seeds_result = None
    if model_seeds > 1:
        seeds_result = _model_seed_stages(timer, out, profile, seed, variant, test_dir, cfg,
                                          run_kw, model_seeds, control, models)
        extra.append(_model_seeds_section(seeds_result))
    others: dict[str, dict[str, Any]] = {}
    if extensions:
        for other in (v for v, row in DATA_VARIANTS.items()
                      if v != variant and row.in_extensions):
            o_ma, o_ctrl, _ = _variant_stages(timer, out / other, f"{other}/", profile, seed,
                                              other, test_dir, cfg, run_kw,
                                              reuse_from=out / "control")
            others[other] = {"ma": o_ma, "control": o_ctrl}
        extra += _extensions_stage(timer, out, profile, seed, cfg, models, variant, run_kw)
        subs.append("extensions")
    elif cfg.plant.hardware == "fci":
        extra += _extensions_stage(timer, out, profile, seed, cfg, models, variant, run_kw,
                                   reduced=True)
        subs.append("extensions")
    if force_freqs:
        extra.append(_force_freqs_stage(timer, out, profile, seed, cfg, force_freqs,
                                        test_dir, run_kw))
        subs.append("force_freqs")
    extra.insert(0, _plant_stage(timer, out, cfg))
    for sub in subs:  # figures next to report.md
        for fig in (out / sub).glob("*.png"):
            shutil.copyfile(fig, out / fig.name)
    _log(f"this run took {time.perf_counter() - t_total:.1f} s")
    data = {"sma": out / "data" / "sma", "dma": out / "data" / "dma", "test": test_dir}
    extra += [_datasets_section(data), _models_section(models)]
    shas = {p: sha256_file(models[p] / "model.safetensors") for p in ("sma", "dma")}
    argmin = load_section(out, shas)
    if argmin:                        # measured by 'vaicam bench --argmin OUT'
        extra.insert(0, argmin)
    write_report(out, profile, ma, control, dict(timer.times), to_dict(cfg),
                 extra_sections=extra, variants=others, data_variant=variant,
                 provenance=watch.provenance(), argmin=load_result(out, shas))
    if seeds_result is not None:        # beside the others in results.json
        res = json.loads((out / "results.json").read_text())
        res["model_seeds"] = seeds_result
        atomic_write_json(out / "results.json", res)
    return json.loads((out / "results.json").read_text())


def _model_seed_stages(timer: _Timer, out: Path, profile: str, seed: int, variant: str,
                       test_dir: Path, cfg: VaicamConfig, run_kw: dict[str, Any], n: int,
                       control: dict[str, Any], models: dict[str, Path]) -> dict[str, Any]:
    """The other training seeds' models (``models/<layout>-train<k>``, on the run's data)
    and Experiment II's learned controllers with each (``control-train<k>/``)."""
    from vaicam.experiments.experiment_control import run_experiment_control
    from vaicam.experiments.model_seeds import LEARNED, summarize
    from vaicam.experiments.models import ensure_seeded_models, model_folder, model_is_complete

    seeds = [seed, *(k for k in range(n + 1) if k != seed)][:n]
    data = {p: out / "data" / p for p in ("sma", "dma")}
    folders = {p: [model_folder(out, p, k, seed) for k in seeds] for p in ("sma", "dma")}
    todo = any(not model_is_complete(f, data[p]) for p in folders for f in folders[p])
    timer.run("train_model_seeds", not todo, lambda: ensure_seeded_models(
        out, ("sma", "dma"), profile, cfg, seeds, seed=seed, variant=variant, **run_kw))
    per_seed = {seed: control}
    for i, k in enumerate(seeds[1:], start=1):
        mk = {p: folders[p][i] for p in ("sma", "dma")}
        stage, ctrl_json = out / f"control-train{k}", out / f"control-train{k}" / "control.json"
        key = _inputs_key(mk, test_dir, cfg, variant)
        timer.run(f"experiment_control_train{k}", _stage_done(stage, ctrl_json, key),
                  lambda mk=mk, stage=stage, key=key: _mark(stage, key, run_experiment_control(
                      mk["sma"], mk["dma"], test_dir, stage, cfg=cfg,
                      controllers=("dfc", *LEARNED), **run_kw)))
        per_seed[k] = json.loads(ctrl_json.read_text())
    result = summarize(control["speeds_mps"], per_seed, cfg.safety.supervisor.enabled)
    atomic_write_json(out / "model_seeds.json", result)
    return result


def _model_seeds_section(result: dict[str, Any]) -> str:
    from vaicam.experiments.model_seeds import model_seeds_markdown
    from vaicam.experiments.palette import LABELS

    return model_seeds_markdown(result, dict(LABELS))


#: The reduced Experiment III of a run on the ``fci`` plant: VAICAM-M on both DFCs and
#: the perfect model beside the tuned DFC, on the default table.
FCI_EXT_CONTROLLERS = ("dfc", "dfc_tuned", "vaicam_m", "vaicam_m_tuned", "perfect")


def fci_ext_sizes(profile: str):
    """The reduced Experiment III's lines: the profile's Experiment III speeds, at most
    two lines each (paper; quick: its one)."""
    from vaicam.experiments.experiment_ext import EXT_SIZES, ExtSizes

    sz = EXT_SIZES.get(profile, EXT_SIZES["quick"])
    return ExtSizes(sz.speeds, min(sz.per_speed, 2))


def _extensions_stage(timer: _Timer, out: Path, profile: str, seed: int, cfg: VaicamConfig,
                      models: dict[str, Path], variant: str, run_kw: dict,
                      reduced: bool = False) -> list[str]:
    """Experiment III (DIR/extensions/) on the main variant's models (``reduced``: the
    ``fci`` run's :data:`FCI_EXT_CONTROLLERS` on the default table); its report section."""
    from vaicam.experiments.experiment_ext import run_experiment_extensions

    ext_json = out / "extensions" / "extensions.json"
    key = {**_inputs_key(models, out / "data" / "test", cfg, variant), "reduced": reduced,
           **({"controllers": list(FCI_EXT_CONTROLLERS)} if reduced else {})}
    kw = ({"controllers": FCI_EXT_CONTROLLERS, "surfaces": ["default"],
           "sizes": fci_ext_sizes(profile), "quality": False} if reduced else {})
    timer.run("experiment_extensions" + ("_fci" if reduced else ""),
              _stage_done(out / "extensions", ext_json, key),
              lambda: _mark(out / "extensions", key, run_experiment_extensions(
                  profile, out / "extensions", cfg=cfg, models=models, seed=seed,
                  variant=variant, **kw, **run_kw)))
    return [_extensions_section(json.loads(ext_json.read_text()))]


def _force_freqs_stage(timer: _Timer, out: Path, profile: str, seed: int,
                       cfg: VaicamConfig, freqs: tuple[float, ...], test_dir: Path,
                       run_kw: dict) -> str:
    """Experiment II on faster force references (DIR/force_freqs/) with SMA and DMA models
    of the ``fast`` data variant (DIR/fast/: training force sines up to 5 Hz)."""
    from vaicam.experiments.experiment_control import run_force_freqs
    from vaicam.experiments.models import ensure_models

    root = out / "fast"
    done = all(model_is_complete(root / "models" / p, root / "data" / p) for p in ("sma", "dma"))
    timer.run("fast/collect_and_train", done, lambda: ensure_models(
        root, ("sma", "dma"), profile, cfg, seed=seed, variant="fast", **run_kw))
    models = {p: root / "models" / p for p in ("sma", "dma")}
    path = out / "force_freqs" / "force_freqs.json"
    key = {**_inputs_key(models, test_dir, cfg, "fast"), "freqs_hz": [float(f) for f in freqs]}
    timer.run("experiment_force_freqs", _stage_done(out / "force_freqs", path, key),
              lambda: _mark(out / "force_freqs", key, run_force_freqs(
                  models["sma"], models["dma"], test_dir, out / "force_freqs", freqs, cfg=cfg,
                  **run_kw)))
    text = (out / "force_freqs" / "table_force_freqs.md").read_text()
    return "## Experiment II on faster force references (`--force-freqs`)\n\n" + text


def _plant_stage(timer: _Timer, out: Path, cfg: VaicamConfig) -> str:
    """The plant's limits (DIR/plant/plant.json): the DFC stability limit on static
    contact, measured and analytic, and the closed force loop's -3 dB bandwidth of both
    DFCs (:mod:`vaicam.experiments.stability`, :mod:`vaicam.experiments.bandwidth`)."""
    path = out / "plant" / "plant.json"
    key = {"config": to_dict(cfg)}

    def run() -> dict[str, Any]:
        from vaicam.experiments.bandwidth import bandwidth_report
        from vaicam.experiments.stability import stability_report

        hw = cfg.plant.hardware
        rep = {"plant_hardware": hw, "stability": stability_report((hw,), cfg),
               "bandwidth": bandwidth_report(cfg, (hw,))}
        atomic_write_json(path, rep)
        return _mark(out / "plant", key, rep)

    timer.run("plant_limits", _stage_done(out / "plant", path, key), run)
    return _plant_section(json.loads(path.read_text()))


def _plant_section(rep: dict[str, Any]) -> str:
    from vaicam.experiments.bandwidth import to_markdown as bw_md
    from vaicam.experiments.report import plant_line
    from vaicam.experiments.stability import to_markdown as st_md

    return ("## The plant's limits\n\n" + plant_line(rep["plant_hardware"]) + "\n\n"
            "Stability of the DFC loop on static contact: the largest integral gain whose "
            "response decays (bisected on static episodes, F/T noise off), beside the gain "
            "margin of the loop integrator + delay + filters from the same parameters "
            "(sampled and continuous; `vaicam stability`, docs/design.md section 23):\n\n"
            + st_md(rep["stability"]) + "\nClosed force loop: the -3 dB frequency of the "
            "true contact force over a 2 N force sine on static contact, per DFC "
            "(`plant/plant.json`):\n\n" + bw_md(rep["bandwidth"]))


def _inputs_key(models: dict[str, Path], test_dir: Path, cfg: VaicamConfig,
                variant: str) -> dict[str, Any]:
    """What an experiment's result depends on: both models (and their data variant), the
    test set, the config."""
    from vaicam.io import sha256_file

    return {"data_variant": variant,
            "sma": sha256_file(models["sma"] / "model.safetensors"),
            "dma": sha256_file(models["dma"] / "model.safetensors"),
            "test": dataset_fingerprint(test_dir)["manifest_sha256"],
            "config": to_dict(cfg)}


def _stage_done(stage_dir: Path, output: Path, key: dict[str, Any]) -> bool:
    marker = stage_dir / "stage.json"
    return output.is_file() and marker.is_file() and json.loads(marker.read_text()) == key


def _mark(stage_dir: Path, key: dict[str, Any], result: Any) -> Any:
    atomic_write_json(stage_dir / "stage.json", key)
    return result


def _datasets_section(data: dict[str, Path]) -> str:
    lines = ["## Datasets", "", "| dataset | episodes | rows (1 kHz steps) |", "|---|---|---|"]
    for name, d in data.items():
        fp = dataset_fingerprint(d)
        lines.append(f"| {name} | {fp['n_episodes']} | {fp['total_rows']} |")
    return "\n".join(lines) + "\n"


def _models_section(models: dict[str, Path]) -> str:
    from vaicam.ma.checkpoint import load_checkpoint
    from vaicam.ma.train import best_epoch_number

    lines = ["## Models", "", "Epochs are numbered from 1, as in `loss_curve.png` and "
             "`model.json` (`epoch_numbering`).", "",
             "| model | train transitions | best epoch | val loss | train wall s |",
             "|---|---|---|---|---|"]
    for name, d in models.items():
        md = load_checkpoint(d).metadata
        h = md.get("history", md)
        lines.append(f"| {name} | {h.get('n_train')} | {best_epoch_number(md)} | "
                     f"{h.get('best_val_loss'):.4g} | {h.get('wall_time_s', 0):.1f} |")
    return "\n".join(lines) + "\n"


def _extensions_section(ext: dict[str, Any]) -> str:
    from vaicam.experiments.experiment_ext import extensions_table_markdown
    from vaicam.experiments.report import n_phrase

    if ext.get("reduced") and ext.get("plant_hardware") == "fci":
        return ("## Experiment III, reduced: VAICAM-M and the perfect model on the fci plant"
                "\n\nForce-tracking RMSE [N] over the line segment on the first "
                f"{ext.get('reduced', {}).get('per_speed', '?')} test lines per speed; VAICAM-M = VAICAM on the Markov model "
                "(`dma_hist`: the command increment and a one-step history as inputs, "
                "`mixed` data), on the paper's DFC and on the tuned DFC; `perfect` = the "
                "same optimizer with the simulator as its noise-free one-step model. See "
                "`extensions/extensions.json`.\n\n" + extensions_table_markdown(ext)
                + "\n![Experiment III RMSE](fig_extensions_rmse.png)\n")
    counts = {f"{c}@{s}": r.get("n", []) for c, per in ext["rmse_n"].items()
              for s, r in per.items()}
    return ("## Experiment III: beyond the paper (one-step perfect model, tuned DFC, "
            "idealised hybrid baseline, VAICAM+, DMA-P, unseen and variable surfaces)\n\n"
            f"Force-tracking RMSE [N] over the line segment ({n_phrase(counts)}), on the "
            "same test lines for every surface. See `extensions/extensions.json`.\n\n"
            + extensions_table_markdown(ext, caveat=False)
            + "\n![Experiment III RMSE](fig_extensions_rmse.png)\n\n"
            "![Experiment III trace](fig_extensions_trace.png)\n")
