"""The trained models a study needs: reuse finished ones, collect and train the missing ones.

One rule for every study (``reproduce``, Experiment III, the fault campaign): a
model folder counts as finished when its checkpoint loads and was trained on
exactly the dataset next to it (:func:`model_is_complete`); anything else --
missing, half-written, corrupted, or trained on other data -- is (re)trained.
Models the caller gives are used as they are, after a layout check.

The training-data variant (``vaicam.data.protocols.DATA_VARIANTS``) is part of
a model's identity: the dataset's manifest records it, the model's ``model.json``
copies it, and a dataset or model of one variant is never reused for another
(:func:`~vaicam.rollout.collect.dataset_is_complete` checks it, and the dataset
fingerprint a model must match includes the manifest).
"""

from __future__ import annotations

from pathlib import Path

from vaicam.config import VaicamConfig, override, to_dict
from vaicam.data.episodes import dataset_fingerprint
from vaicam.data.protocols import DEFAULT_DATA_VARIANT
from vaicam.errors import VaicamError
from vaicam.ma.checkpoint import load_checkpoint
from vaicam.ma.layouts import LAYOUTS
from vaicam.ma.pipeline import train_task
from vaicam.rollout.collect import collect, dataset_is_complete
from vaicam.runner import run_tasks

#: The data protocol each layout trains on.

def data_dir_of(root: Path, layout: str, variant: str,
                protocol: str | None = None) -> tuple[Path, str]:
    """Where ``layout``'s training data live in a study folder, and their variant
    (``protocol``: one of the layout's training protocols instead of its first)."""
    lay = LAYOUTS[layout]
    v = lay.data_variant or variant      # a layout's own variant: root/<variant>/data/...
    proto = protocol or lay.protocol
    return (root / "data" / proto if v == variant else root / v / "data" / proto), v


def model_is_complete(model_dir: str | Path, data_dir: str | Path) -> bool:
    """True when a checkpoint in ``model_dir`` loads, was trained on ``data_dir`` and
    stores its training envelope (``vaicam.ma.envelope``; a checkpoint of an older
    vaicam without one is retrained: the same seed gives the same weights, now with
    the envelope the supervisor's thresholds come from).

    Only vaicam's own errors (a missing, incomplete or corrupted model or dataset)
    mean "not complete"; anything else is a bug and propagates.
    """
    try:
        model = load_checkpoint(model_dir)
        return ("envelope" in model.metadata and model.metadata.get("dataset_fingerprint")
                == dataset_fingerprint(data_dir))
    except VaicamError:
        return False


def model_folder(root: Path, layout: str, train_seed: int, data_seed: int = 0) -> Path:
    """``root/models/<layout>`` for the data seed's own training seed, else
    ``root/models/<layout>-train<k>`` (the same data, another training seed)."""
    if train_seed == data_seed:
        return root / "models" / layout
    return root / "models" / f"{layout}-train{train_seed}"


def data_variant_of(model_dir: str | Path) -> str | None:
    """The training-data variant recorded in a model's ``model.json`` (None: not recorded)."""
    return load_checkpoint(model_dir).metadata.get("data_variant")


def variant_label(model_dirs: dict[str, str | Path]) -> str:
    """One label for the data variant of a set of models: ``paper``, or ``sma: paper,
    dma: explore`` when they differ (``unrecorded`` where a model has none)."""
    got = {k: data_variant_of(v) or "unrecorded" for k, v in model_dirs.items()}
    values = set(got.values())
    return values.pop() if len(values) == 1 else ", ".join(f"{k}: {v}" for k, v in got.items())


def ensure_models(root: Path, layouts, data_profile: str, cfg: VaicamConfig, seed: int = 0,
                  workers: int | None = None, progress: bool = True, executor=None,
                  given: dict[str, str | Path] | None = None,
                  epochs: int | None = None,
                  variant: str = DEFAULT_DATA_VARIANT) -> dict[str, Path]:
    """Model folders for ``layouts`` (names of :data:`vaicam.ma.layouts.LAYOUTS`).

    A layout in ``given`` uses that folder (checked to load with the right layout);
    the others are trained into ``root/models/<layout>`` on ``data_profile`` data
    collected into ``root/data/<protocol>`` (``root/<variant>/data/<protocol>`` for a
    layout with its own ``data_variant``; both reused when complete), side by
    side in worker processes, with ``cfg.ensemble`` (``epochs`` overrides its epochs).
    """
    seeded = ensure_seeded_models(root, layouts, data_profile, cfg, (seed,), seed=seed,
                                  workers=workers, progress=progress, executor=executor,
                                  given=given, epochs=epochs, variant=variant)
    return {name: dirs[0] for name, dirs in seeded.items()}


def ensure_seeded_models(root: Path, layouts, data_profile: str, cfg: VaicamConfig,
                         train_seeds, seed: int = 0, workers: int | None = None,
                         progress: bool = True, executor=None,
                         given: dict[str, str | Path] | None = None,
                         epochs: int | None = None,
                         variant: str = DEFAULT_DATA_VARIANT,
                         protocol: str | None = None) -> dict[str, list[Path]]:
    """Like :func:`ensure_models`, with one model per training seed in ``train_seeds``
    (all on the data of ``seed``; folders :func:`model_folder`). A layout in ``given``
    is that one folder (one model, whatever ``train_seeds``). ``protocol``: the data
    protocol of every layout (one of its training protocols; default: its first)."""
    given = dict(given or {})
    out: dict[str, list[Path]] = {}
    todo = []
    train_cfg = override(cfg, "ensemble", epochs=epochs) if epochs is not None else cfg
    for name in layouts:
        if name in given:
            load_checkpoint(given[name], expected_layout=name)     # fail early, one line
            out[name] = [Path(given[name])]
            continue
        proto = protocol or LAYOUTS[name].protocol
        if proto not in LAYOUTS[name].training_protocols:
            raise VaicamError(f"layout {name!r} does not train on {proto!r} data")
        data, v = data_dir_of(root, name, variant, proto)
        if not dataset_is_complete(data, proto, data_profile, seed, v):
            collect(proto, data_profile, data, seed=seed, workers=workers, cfg=cfg,
                    progress=progress, executor=executor, variant=v)
        out[name] = [model_folder(root, name, int(k), seed) for k in train_seeds]
        for k, folder in zip(train_seeds, out[name], strict=True):
            if not model_is_complete(folder, data):
                todo.append((str(data), name, str(folder), to_dict(train_cfg), int(k),
                             "lines" if progress else "off"))
    if todo:
        # One torch thread per model, trained side by side (see vaicam.ma.pipeline).
        run_tasks(train_task, todo, workers=min(len(todo), workers or 2), desc="train",
                  progress=progress)
    return out
