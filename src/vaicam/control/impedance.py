"""Cartesian impedance control with dynamics compensation (eqs. tau_ctrl, h_c).

    tau = J^T h_c + C(q, qd) qd + tau_f(qd) + g(q) + tau_null
    h_c = K_d (x_d - x) + D_d (xdot_d - xdot)

The paper writes ``h_c = K_d dx + D_d xdot``; damping must oppose the velocity
*error* (including the reference velocity), which is what is implemented.
``C qd + g`` is the simulator's (or the robot model's) bias vector, ``tau_f`` the
viscous joint friction. The orientation error is the axis-angle of
``R_d R^T`` (Caccavale et al. 1999), not a difference of Euler angles.

Damping: ``D = xi sqrt(K)`` (the paper, default) or ``D = 2 xi sqrt(K Lambda_ii)``
with ``Lambda = (J M^-1 J^T)^-1`` the Cartesian inertia ("critical").

Null space: ``tau_null = (I - J^T Jbar^T) (K_n (q_n - q) - D_n qd)`` with the
dynamically consistent pseudo-inverse ``Jbar = M^-1 J^T Lambda``, so the
posture term does not disturb the Cartesian behaviour.

Inputs are plain arrays (no MuJoCo types): this is the code a real-robot bridge
calls with the driver's Jacobian, mass matrix and bias torques.
Hot path: every buffer is preallocated and the 6x6 solve is done in place
(``vaicam.control.linalg``). ``M^-1 J^T`` may be handed in precomputed (the
simulator gets it from MuJoCo's factorised inertia); otherwise it is solved here.
"""

from __future__ import annotations

import math

import numpy as np

from vaicam.config import ImpedanceConfig
from vaicam.control.linalg import spd_solve


def rotation_error(rot_des: np.ndarray, rot: np.ndarray, buf: np.ndarray, out: np.ndarray) -> None:
    """Axis-angle vector of ``R_d R^T`` (world frame) into ``out`` (3,). ``buf`` is (3, 3)."""
    np.matmul(rot_des, rot.T, out=buf)
    wx = buf[2, 1] - buf[1, 2]
    wy = buf[0, 2] - buf[2, 0]
    wz = buf[1, 0] - buf[0, 1]
    s2 = math.sqrt(wx * wx + wy * wy + wz * wz)  # = 2 sin(theta)
    if s2 < 1e-12:
        out[:] = 0.0
        return
    theta = math.atan2(0.5 * s2, 0.5 * (buf[0, 0] + buf[1, 1] + buf[2, 2] - 1.0))
    k = theta / s2
    out[0] = k * wx
    out[1] = k * wy
    out[2] = k * wz


class CartesianImpedance:
    """Impedance law of eq. tau_ctrl on a 7-DoF arm; explicit state = the posture target."""

    def __init__(self, cfg: ImpedanceConfig, joint_damping_nmsprad: float | np.ndarray = 1.0):
        self.cfg = cfg
        self.stiffness = np.array([cfg.k_trans_npm] * 3 + [cfg.k_rot_nmprad] * 3)
        self.damping = cfg.damping_ratio * np.sqrt(self.stiffness)  # paper: D = xi sqrt(K)
        self.critical = cfg.damping_mode == "critical"
        self.joint_damping = np.broadcast_to(
            np.asarray(joint_damping_nmsprad, dtype=float), (7,)).copy()
        if not cfg.compensate_joint_damping:
            self.joint_damping[:] = 0.0
        self.q_posture = np.zeros(7)
        self._err = np.zeros(6)
        self._verr = np.zeros(6)
        self._h = np.zeros(6)
        self._rbuf = np.zeros((3, 3))
        self._tau0 = np.zeros(7)
        self._tmp6 = np.zeros(6)
        self._tmp7 = np.zeros(7)
        self._d = self.damping.copy()
        self._minv_jt_t = np.zeros((6, 7))  # (M^-1 J^T)^T
        self._lam_inv = np.zeros((6, 6))
        self._reg = 1e-6 * np.eye(6)
        self._y6 = np.zeros(6)
        self.last_wrench = self._h

    def reset(self, q_posture: np.ndarray) -> None:
        """Set the null-space posture target (usually the episode's start configuration)."""
        self.q_posture[:] = q_posture

    def torque(self, pos: np.ndarray, rot: np.ndarray, twist: np.ndarray,
               pos_des: np.ndarray, rot_des: np.ndarray, twist_des: np.ndarray,
               q: np.ndarray, qd: np.ndarray, jac: np.ndarray, mass: np.ndarray,
               bias: np.ndarray, out: np.ndarray,
               minv_jac_t: np.ndarray | None = None) -> np.ndarray:
        """Joint torques [Nm] of eq. tau_ctrl into ``out`` (7,).

        Args:
            pos, rot, twist: tip position (3,), rotation (3, 3), twist (v, omega) (6,).
            pos_des, rot_des, twist_des: setpoint pose and twist.
            q, qd: joint positions and velocities (7,).
            jac: (6, 7) geometric Jacobian of the tip (world frame).
            mass: (7, 7) joint-space inertia ``B(q)``; bias: ``C qd + g`` (7,).
            minv_jac_t: optional (6, 7) ``(M^-1 J^T)^T``; computed from ``mass`` if None.
        """
        e, ve, h = self._err, self._verr, self._h
        np.subtract(pos_des, pos, out=e[:3])
        rotation_error(rot_des, rot, self._rbuf, e[3:])
        np.subtract(twist_des, twist, out=ve)
        x = self._minv_jt_t
        if minv_jac_t is None:
            x[:] = np.linalg.solve(mass, jac.T).T  # hardware path without a factorised M
        else:
            x[:] = minv_jac_t
        # Lambda^-1 = J M^-1 J^T (lightly regularised near singularities).
        lam_inv = self._lam_inv
        np.matmul(jac, x.T, out=lam_inv)
        lam_inv += self._reg
        d = self.damping
        if self.critical:
            d = self._d
            np.multiply(self.stiffness, np.diag(np.linalg.inv(lam_inv)), out=d)
            np.sqrt(d, out=d)
            d *= 2.0 * self.cfg.damping_ratio
        np.multiply(self.stiffness, e, out=h)
        np.multiply(d, ve, out=self._tmp6)
        h += self._tmp6
        np.matmul(h, jac, out=out)  # J^T h
        out += bias
        np.multiply(self.joint_damping, qd, out=self._tmp7)
        out += self._tmp7
        # Null-space posture: tau0 - J^T Lambda (M^-1 J^T)^T tau0
        t0 = self._tau0
        np.subtract(self.q_posture, q, out=t0)
        t0 *= self.cfg.null_k_nmprad
        np.multiply(qd, self.cfg.null_d_nmsprad, out=self._tmp7)
        t0 -= self._tmp7
        np.matmul(x, t0, out=self._tmp6)
        spd_solve(lam_inv, self._tmp6, self._y6)  # y = Lambda x tau0 (lam_inv overwritten)
        np.matmul(self._y6, jac, out=self._tmp7)
        t0 -= self._tmp7
        out += t0
        return out
