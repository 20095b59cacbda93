"""One control period from a measurement to joint torques: the same in simulation and on a robot.

    measured tip state and normal force ─► ForceTrackingController.step
        (its supervisor vets the reading; approach, DFC x_f, + the residual of the
        optimizer if the supervisor trusts it)                       ─► z setpoint
    ─► SafetyLayer.check_state (force limit on the accepted or confirmed reading,
       workspace; a sensor fault outlasting its timeout)   ─► latch a stop: retreat
    ─► torque law (Cartesian impedance, or the hook's law)  ─► SafetyLayer.filter

:class:`ControlCycle` owns the three parts and the Cartesian setpoint
(``pos_d``, ``rot_des``, ``twist_d``). The caller writes the in-plane part of the
setpoint (x, y and their velocity) from its references before :meth:`command`;
:meth:`command` writes z (or the retreat); :meth:`torque` turns the setpoint into
limited joint torques. The simulated episode (:mod:`vaicam.rollout.episode`) and
the robot-side controller (:class:`~vaicam.control.robot.VaicamRobotController`)
both run exactly this.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vaicam.config import VaicamConfig
from vaicam.control.force_controller import ForceTrackingController
from vaicam.control.impedance import CartesianImpedance
from vaicam.control.safety import SafetyLayer
from vaicam.ma.layouts import StateLayout


class ControlCycle:
    """Force controller + impedance law + safety layer, composed in the order of the loop.

    Args:
        cfg: the resolved configuration.
        optimizer, layout: the residual optimizer and its model's state layout (None: DFC).
        input_stats: the model's training statistics for the supervisor (default: the
            optimizer predictor's).
        joint_damping_nmsprad: viscous joint friction the impedance law compensates.
    """

    def __init__(self, cfg: VaicamConfig, optimizer=None, layout: StateLayout | None = None,
                 input_stats=None, joint_damping_nmsprad: float | np.ndarray = 1.0) -> None:
        self.cfg = cfg
        self.force = ForceTrackingController(cfg, optimizer, layout, input_stats=input_stats)
        self.impedance = CartesianImpedance(cfg.impedance, joint_damping_nmsprad)
        self.safety = SafetyLayer(cfg.safety)
        self.pos_d = np.zeros(3)
        self.rot_des = np.eye(3)
        self.twist_d = np.zeros(6)
        #: ``law(f_ref_n, tau_out)``: replaces the impedance law until a stop (a loop hook
        #: sets it, e.g. the hybrid controller's); the torque still passes the filter.
        self.torque_law: Callable[[float, np.ndarray], object] | None = None
        self.stopped: str | None = None

    def reset(self, z_start_m: float, q_posture: np.ndarray | None = None,
              tau_start_nm: np.ndarray | None = None) -> None:
        """Start a task from tip height ``z_start_m`` (the approach descends from there).

        ``q_posture``: null-space posture target (None: keep the current one);
        ``tau_start_nm``: the torque applied now (the rate limiter starts from it).
        """
        self.force.reset(z_start_m)
        if q_posture is not None:
            self.impedance.reset(q_posture)
        self.safety.reset(np.zeros(7) if tau_start_nm is None else tau_start_nm)
        self.stopped = None

    def command(self, pos: np.ndarray, twist: np.ndarray, v_tan_mps: float, f_z_n: float,
                f_ref_n: float) -> str | None:
        """The z setpoint of this period into ``pos_d[2]``; returns the reason of a stop
        latched in this period (``force_limit``, ``workspace``, ``sensor_fault``), else None.

        After a stop the retreat setpoint is held and the supervisor still vets every
        reading (it keeps the accepted force current for the logs and the limits).
        """
        ctrl = self.force
        sup = ctrl.supervisor
        if self.stopped is not None:
            sup.check_measurement(pos[2], twist[2], v_tan_mps, f_z_n)
            return None
        z_cmd = ctrl.step(pos[2], twist[2], v_tan_mps, f_z_n, f_ref_n, y_m=pos[1])
        trip = self.safety.check_state(pos, sup.f_limit_n)  # see ForceTrackingController.f_limit_n
        if trip is None and sup.stop_reason is not None:
            trip = sup.stop_reason
        if trip is None:
            self.pos_d[2] = z_cmd
            return None
        self.stopped = trip  # latch: retreat along the normal from the last valid height
        self.pos_d[2] = sup.z_safe_m + self.cfg.safety.retract_m
        self.twist_d[:] = 0.0
        return trip

    def torque(self, pos: np.ndarray, rot: np.ndarray, twist: np.ndarray, q: np.ndarray,
               qd: np.ndarray, jac: np.ndarray, mass: np.ndarray, bias: np.ndarray,
               out: np.ndarray, minv_jac_t: np.ndarray | None = None,
               f_ref_n: float = 0.0) -> np.ndarray:
        """Limited joint torques [Nm] for the setpoint into ``out`` (7,).

        The impedance law (eq. tau_ctrl; after a stop always), or :attr:`torque_law`;
        then the safety filter (saturation, rate limit, non-finite hold).
        """
        if self.torque_law is None or self.stopped is not None:
            self.impedance.torque(pos, rot, twist, self.pos_d, self.rot_des, self.twist_d, q,
                                  qd, jac, mass, bias, out, minv_jac_t)
        else:
            self.torque_law(f_ref_n, out)
        self.safety.filter(out, out)
        return out
