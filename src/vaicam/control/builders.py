"""Build a controller of :mod:`vaicam.registry` by name: its optimizer, layout and loop hooks.

The registry says *what* each controller is; this module says how each kind is
assembled from the control parts:

``dfc``            no optimizer (the force controller's DFC alone)
``residual``       :class:`~vaicam.control.optimizer.ResidualOptimizer` on the model's
                   :meth:`predictor` (the checkpoint must have the controller's layout)
``residual_plus``  :class:`~vaicam.control.optimizer_plus.VaicamPlusOptimizer` on it
``perfect``        the same optimizer on :class:`~vaicam.control.perfect.PerfectModelPredictor`
                   (the simulator as the model; a loop hook binds it to the plant)
``hybrid``         no optimizer; a loop hook replaces the torque law
                   (:class:`~vaicam.control.hybrid.HybridLoop`)
``plugin``         the researcher's policy class (the registry row's ``factory``) behind
                   :class:`~vaicam.control.plugin.PluginResidual`, in the optimizer's
                   place (with the declared layout's model, if it declares one)
"""

from __future__ import annotations

from pathlib import Path

from vaicam.config import VaicamConfig
from vaicam.errors import ConfigError
from vaicam.ma.layouts import StateLayout
from vaicam.registry import MODEL_FREE, controller_info

__all__ = ["MODEL_FREE", "loop_extensions", "make_perfect_controller",
           "make_residual_controller", "supervised_config"]


def supervised_config(cfg: VaicamConfig) -> VaicamConfig:
    """``cfg`` with ``safety.supervisor.enabled`` as ``cfg.episode.controller``'s registry
    row says (``supervised``: False for the paper's ORACLE and VAICAM, True for
    ``oracle_safe`` / ``vaicam_safe``); unchanged for a row that follows the config."""
    from vaicam.config import override

    want = controller_info(cfg.episode.controller).supervised
    if want is None or cfg.safety.supervisor.enabled == want:
        return cfg
    return override(cfg, {"safety": {"supervisor": {"enabled": want}}})


def make_perfect_controller(cfg: VaicamConfig):
    """``(optimizer, layout)`` of the perfect-model reference (kind ``perfect``)."""
    from vaicam.control.optimizer import ResidualOptimizer
    from vaicam.control.perfect import HorizonOptimizer, PerfectModelPredictor

    H = cfg.optimizer.horizon_steps
    predictor = PerfectModelPredictor(horizon=H)
    if H > 1:   # issue 13: the short horizon, tried on the perfect model first
        return HorizonOptimizer(cfg.optimizer, predictor), predictor.layout
    return ResidualOptimizer(cfg.optimizer, predictor), predictor.layout


def make_residual_controller(cfg: VaicamConfig, model_dir: str | Path | None,
                             model=None) -> tuple[object | None, StateLayout | None]:
    """Return ``(optimizer, layout)`` for ``cfg.episode.controller`` (``(None, None)`` for
    the kinds without an optimizer: their laws are built by :func:`loop_extensions`).

    ``model`` may be an already loaded checkpoint (avoids re-reading it per episode).
    """
    info = controller_info(cfg.episode.controller)
    if info.kind in ("dfc", "hybrid"):
        return None, None
    if info.kind == "perfect":
        return make_perfect_controller(cfg)
    from vaicam.control.optimizer import ResidualOptimizer
    from vaicam.ma.checkpoint import load_checkpoint

    if info.kind == "plugin":
        from vaicam.control.plugin import make_plugin_controller

        if info.layout is not None and model is None:
            if model_dir is None:
                raise ConfigError(f"controller '{info.name}' declares layout "
                                  f"'{info.layout}': give model_dir, the folder of a "
                                  f"'{info.layout}' model (or a loaded checkpoint as model)")
            model = load_checkpoint(model_dir, expected_layout=info.layout)
        return make_plugin_controller(cfg, info.factory,
                                      model if info.layout is not None else None)
    if model is None:
        if model_dir is None:
            raise ConfigError(f"controller '{info.name}' needs a '{info.layout}' model: give "
                              "model_dir, the folder of one (from 'vaicam train --state "
                              f"{info.layout}'), or a loaded checkpoint as model")
        model = load_checkpoint(model_dir, expected_layout=info.layout)
    if cfg.optimizer.horizon_steps > 1:
        raise ConfigError("optimizer.horizon_steps > 1 is for the perfect-model reference "
                          "only; a learned model's horizon is optimizer_plus.lookahead_steps")
    predictor = model.predictor()
    if info.kind == "residual_plus":
        from vaicam.control.optimizer_plus import EnsembleRollout, VaicamPlusOptimizer

        plus = cfg.optimizer_plus
        lay = predictor.layout
        if plus.lookahead_steps > 1 and lay.lag > 0 and not lay.increment:
            raise ConfigError(f"optimizer_plus.lookahead_steps > 1 is not implemented for "
                              f"the layout {lay.name!r} (a history without the increment "
                              "action is not rolled); use lookahead_steps 1")
        rollout = EnsembleRollout(model) if plus.lookahead_steps > 1 else None
        return (VaicamPlusOptimizer(cfg.optimizer, plus, predictor, rollout=rollout),
                predictor.layout)
    return ResidualOptimizer(cfg.optimizer, predictor), predictor.layout


def loop_extensions(cfg: VaicamConfig, optimizer, layout, loop_hooks=()):
    """What the closed loop adds for a controller (called once per episode).

    Returns ``(optimizer, layout, hooks)``: a ``perfect`` controller without an
    optimizer gets one built here; an optimizer whose predictor has ``bind_loop``
    (the perfect model's) gets it as a hook; a ``hybrid`` gets its torque law's hook.
    """
    kind = controller_info(cfg.episode.controller).kind
    hooks = list(loop_hooks)
    if kind == "perfect" and optimizer is None:
        optimizer, layout = make_perfect_controller(cfg)
    bind = getattr(getattr(optimizer, "predictor", None), "bind_loop", None)
    if bind is not None:
        hooks.append(bind)
    if kind == "hybrid":
        if optimizer is not None:
            raise ConfigError(f"controller {cfg.episode.controller!r} takes no residual "
                              "optimizer")
        from vaicam.control.hybrid import HybridLoop

        hooks.append(HybridLoop(cfg).bind_loop)
    return optimizer, layout, hooks
