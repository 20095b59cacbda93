"""The robot-side controller under its first import path (the docs and examples use it).

The controller lives in :mod:`vaicam.control.robot` (it composes the same
:class:`~vaicam.control.cycle.ControlCycle` as the simulated episode); this module
re-exports it.
"""

from vaicam.control.robot import (
    DEFAULT_JOINT_DAMPING,
    ExternalResidual,
    RobotCommand,
    VaicamRobotController,
)

__all__ = ["DEFAULT_JOINT_DAMPING", "ExternalResidual", "RobotCommand", "VaicamRobotController"]
