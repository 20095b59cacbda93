"""Assemble a controller by name: DFC, ORACLE (SMA model) or VAICAM (DMA model)."""

from __future__ import annotations

from pathlib import Path

from vaicam.config import VaicamConfig
from vaicam.errors import ConfigError
from vaicam.ma.layouts import CONTROLLER_LAYOUT, StateLayout


def make_residual_controller(cfg: VaicamConfig, model_dir: str | Path | None,
                             model=None) -> tuple[object | None, StateLayout | None]:
    """Return ``(optimizer, layout)`` for ``cfg.episode.controller`` (``(None, None)`` for DFC).

    ``model`` may be an already loaded checkpoint (avoids re-reading it per episode).
    """
    name = cfg.episode.controller
    if name == "dfc":
        return None, None
    from vaicam.control.optimizer import ResidualOptimizer
    from vaicam.ma.checkpoint import load_checkpoint

    if model is None:
        if model_dir is None:
            raise ConfigError(f"controller '{name}' needs --model (a '{CONTROLLER_LAYOUT[name]}' "
                              f"model from 'vaicam train --state {CONTROLLER_LAYOUT[name]}')")
        model = load_checkpoint(model_dir, expected_layout=CONTROLLER_LAYOUT[name])
    predictor = model.predictor()
    return ResidualOptimizer(cfg.optimizer, predictor), predictor.layout
