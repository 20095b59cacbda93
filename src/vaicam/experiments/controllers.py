"""Assemble a controller by name.

``dfc``     impedance + PI force loop on the z setpoint (no residual);
``oracle``  DFC + residual optimizer on an SMA model (``--model``);
``vaicam``  DFC + residual optimizer on a DMA model (``--model``);
``vaicam_plus``  VAICAM + ``cfg.optimizer_plus`` (:mod:`vaicam.control.optimizer_plus`;
            DMA model, ``--model``);
``bound``   DFC + the same residual optimizer on the simulator itself
            (:mod:`vaicam.control.bound`; the method's ceiling, needs no model);
``hybrid``  hybrid force-impedance control (:mod:`vaicam.control.hybrid`; no residual).
"""

from __future__ import annotations

from pathlib import Path

from vaicam.config import VaicamConfig
from vaicam.errors import ConfigError
from vaicam.ma.layouts import CONTROLLER_LAYOUT, StateLayout

#: Controllers that need no model folder.
MODEL_FREE = ("dfc", "bound", "hybrid")


def make_bound_controller(cfg: VaicamConfig):
    """``(optimizer, layout)`` of the perfect-model reference controller ``bound``."""
    from vaicam.control.bound import PerfectModelPredictor
    from vaicam.control.optimizer import ResidualOptimizer

    predictor = PerfectModelPredictor()
    return ResidualOptimizer(cfg.optimizer, predictor), predictor.layout


def make_residual_controller(cfg: VaicamConfig, model_dir: str | Path | None,
                             model=None) -> tuple[object | None, StateLayout | None]:
    """Return ``(optimizer, layout)`` for ``cfg.episode.controller`` (``(None, None)`` for
    DFC and hybrid: their laws are built by :func:`loop_extensions` inside the episode).

    ``model`` may be an already loaded checkpoint (avoids re-reading it per episode).
    """
    name = cfg.episode.controller
    if name in ("dfc", "hybrid"):
        return None, None
    if name == "bound":
        return make_bound_controller(cfg)
    from vaicam.control.optimizer import ResidualOptimizer
    from vaicam.ma.checkpoint import load_checkpoint

    if model is None:
        if model_dir is None:
            raise ConfigError(f"controller '{name}' needs --model (a '{CONTROLLER_LAYOUT[name]}' "
                              f"model from 'vaicam train --state {CONTROLLER_LAYOUT[name]}')")
        model = load_checkpoint(model_dir, expected_layout=CONTROLLER_LAYOUT[name])
    predictor = model.predictor()
    if name == "vaicam_plus":
        from vaicam.control.optimizer_plus import EnsembleRollout, VaicamPlusOptimizer

        plus = cfg.optimizer_plus
        rollout = EnsembleRollout(model) if plus.lookahead_steps > 1 else None
        return (VaicamPlusOptimizer(cfg.optimizer, plus, predictor, rollout=rollout),
                predictor.layout)
    return ResidualOptimizer(cfg.optimizer, predictor), predictor.layout


def loop_extensions(cfg: VaicamConfig, optimizer, layout, loop_hooks=()):
    """What :func:`~vaicam.experiments.episode.run_episode` adds to the loop for a controller.

    Returns ``(optimizer, layout, hooks)``: ``bound`` without an optimizer gets one
    built here; an optimizer whose predictor has ``bind_loop`` (the bound's) gets it
    as a hook; ``hybrid`` gets its torque law's hook. Called once per episode.
    """
    name = cfg.episode.controller
    hooks = list(loop_hooks)
    if name == "bound" and optimizer is None:
        optimizer, layout = make_bound_controller(cfg)
    bind = getattr(getattr(optimizer, "predictor", None), "bind_loop", None)
    if bind is not None:
        hooks.append(bind)
    if name == "hybrid":
        if optimizer is not None:
            raise ConfigError("controller 'hybrid' takes no residual optimizer")
        from vaicam.control.hybrid import HybridLoop

        hooks.append(HybridLoop(cfg).bind_loop)
    return optimizer, layout, hooks
