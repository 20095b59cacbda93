"""Adapters that connect vaicam to the wider robotics and ML tool chain.

Each module is a thin layer over the core (``vaicam.control``, ``vaicam.plant``,
``vaicam.ma``, ``vaicam.experiments.episode``); none re-implements a control
law, the plant or the model. The third-party packages they need are optional
extras of the ``vaicam`` package:

=====================  ==================================  ==========================
module                 what                                extra (``pip install``)
=====================  ==================================  ==========================
``robot_api``          controller API for a real robot     none (numpy only)
``gym_env``            Gymnasium env ``vaicam/ForceTracking-v0``   ``vaicam[gym]``
``onnx_export``        the ensemble as one ONNX graph      ``vaicam[onnx]``
``render``             rollout video (MP4 / GIF)           ``vaicam[video]``
``mcap_trace``         episode as an MCAP file (ROS 2)     ``vaicam[mcap]``
``cli_commands``       ``vaicam export / render / export-trace``
=====================  ==================================  ==========================

Importing this package registers the Gymnasium environment when gymnasium is
installed (and does nothing otherwise); it imports neither MuJoCo nor torch.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from vaicam.errors import MissingExtraError

#: Gymnasium id of the force-tracking environment.
ENV_ID = "vaicam/ForceTracking-v0"
ENV_ENTRY_POINT = "vaicam.ecosystem.gym_env:ForceTrackingEnv"


def require(module: str, extra: str, what: str) -> ModuleType:
    """Import an optional dependency or raise a one-line :class:`MissingExtraError`.

    Args:
        module: the module to import (``"onnxruntime"``).
        extra: the vaicam extra that installs it (``"onnx"``).
        what: the feature that needs it, for the message (``"ONNX export"``).
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingExtraError(
            f"{what} needs the '{extra}' extra ({module} is not installed): "
            f"pip install 'vaicam[{extra}]'") from None


def register_gym_env() -> bool:
    """Register :data:`ENV_ID` with gymnasium; False when gymnasium is not installed."""
    try:
        import gymnasium
    except ImportError:
        return False
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point=ENV_ENTRY_POINT)
    return True


register_gym_env()
