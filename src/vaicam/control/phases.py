"""The phases of a contact task and the clock that moves through them.

One clock for every loop that runs a task: the simulated episode
(:mod:`vaicam.rollout.episode`), the Gymnasium environment and the robot-side
controller (:class:`~vaicam.control.robot.VaicamRobotController`, which reports the
phase of each cycle to the driver).

    APPROACH  the z setpoint descends until contact is confirmed
              (:class:`~vaicam.control.force_controller.ForceTrackingController`);
              longer than ``approach_timeout_s`` = no surface: :class:`ApproachTimeout`
    SETTLE    force control at the reference's initial value for ``settle_s``
    LINE      the position reference runs (line / waypoint / sine); ``line_s`` is the
              time into it; over ``line_duration_s`` the task is finished
    STOP      after a safety stop: the retreat runs for ``retract_s``, then the task ends

:meth:`PhaseClock.advance` is called at the start of every period with the
contact state the controller reached in the period before (so contact confirmed
in period k makes period k + 1 the first of SETTLE).
"""

from __future__ import annotations

import math

from vaicam.config import VaicamConfig
from vaicam.errors import VaicamError

APPROACH, SETTLE, LINE, STOP = 0, 1, 2, 3
PHASE_NAMES = ("approach", "settle", "line", "stop")
#: Duration of the retreat after a safety stop [s].
RETRACT_S = 0.3
#: :meth:`PhaseClock.advance` results.
GO_ON, LINE_STARTS, FINISHED = 0, 1, -1


class ApproachTimeout(VaicamError):
    """No contact within the approach timeout."""

    def __init__(self) -> None:
        super().__init__("no contact with the table during the approach; check "
                         "plant.table_height_m and dfc.approach_height_m")


def approach_timeout_s(cfg: VaicamConfig) -> float:
    """Longest approach [s]: the start height at the approach speed, plus 1 s."""
    return cfg.dfc.approach_height_m / cfg.dfc.approach_speed_mps + 1.0


class PhaseClock:
    """The phase of each control period (see the module docstring).

    Args:
        settle_s: duration of SETTLE [s].
        approach_timeout_s: APPROACH may last until this time [s] (``inf``: forever).
        line_duration_s: duration of LINE [s] (``inf``: until stopped).
        retract_s: duration of STOP [s].
    """

    def __init__(self, settle_s: float, approach_timeout_s: float = math.inf,
                 line_duration_s: float = math.inf, retract_s: float = RETRACT_S) -> None:
        self.settle_s = settle_s
        self.approach_timeout_s = approach_timeout_s
        self.line_duration_s = line_duration_s
        self.retract_s = retract_s
        self.reset()

    @classmethod
    def for_episode(cls, cfg: VaicamConfig, line_duration_s: float) -> PhaseClock:
        """The clock of a simulated task with ``cfg``'s settle time and approach timeout."""
        return cls(cfg.dfc.settle_s, approach_timeout_s(cfg), line_duration_s)

    def reset(self) -> None:
        self.phase = APPROACH
        self.t_phase = 0.0          # when the current phase began [s]
        self.line_s = 0.0           # time into LINE [s]
        self._stop_until = -1.0

    def advance(self, t: float, in_contact: bool) -> int:
        """Enter the period that starts at ``t`` [s] (``in_contact``: contact confirmed in
        the period before). Returns :data:`LINE_STARTS` in the first LINE period,
        :data:`FINISHED` when the task is over (this period is not run), else
        :data:`GO_ON`; raises :class:`ApproachTimeout`."""
        ph = self.phase
        event = GO_ON
        if ph == APPROACH:
            if in_contact:
                ph, self.t_phase = SETTLE, t
            if t > self.approach_timeout_s:
                raise ApproachTimeout()
        if ph == SETTLE and t - self.t_phase >= self.settle_s:
            ph, self.t_phase = LINE, t
            event = LINE_STARTS
        self.phase = ph
        if ph == LINE:
            self.line_s = t - self.t_phase
            if self.line_s > self.line_duration_s:
                return FINISHED
        elif ph == STOP and t >= self._stop_until:
            return FINISHED
        return event

    def stop(self, t: float) -> None:
        """A safety stop latched in the period at ``t``: STOP until ``t + retract_s``."""
        if self.phase != STOP:
            self.phase = STOP
            self._stop_until = t + self.retract_s
