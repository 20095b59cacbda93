"""Adapters that connect vaicam to the wider robotics and ML tool chain.

Each module is a thin layer over the core (``vaicam.control``, ``vaicam.plant``,
``vaicam.ma``, ``vaicam.rollout.episode``); none re-implements a control
law, the plant or the model. The third-party packages they need are optional
extras of the ``vaicam`` package:

=====================  ==================================  ==========================
module                 what                                extra (``pip install``)
=====================  ==================================  ==========================
``robot_api``          the robot-side controller           none (numpy only)
                       (:mod:`vaicam.control.robot`; re-exported)
``gym_env``            Gymnasium env ``vaicam/ForceTracking-v0``   ``vaicam[gym]``
``onnx_export``        the ensemble as one ONNX graph      ``vaicam[onnx]``
``render``             rollout video (MP4 / GIF)           ``vaicam[video]``
``mcap_trace``         episode as an MCAP file (ROS 2)     ``vaicam[mcap]``
=====================  ==================================  ==========================

Importing this package registers the Gymnasium environment when gymnasium is
installed (and does nothing otherwise); it imports neither MuJoCo nor torch.
"""

from __future__ import annotations

from vaicam.extras import require  # noqa: F401 - re-exported (older imports)

#: Gymnasium id of the force-tracking environment.
ENV_ID = "vaicam/ForceTracking-v0"
ENV_ENTRY_POINT = "vaicam.ecosystem.gym_env:ForceTrackingEnv"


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
