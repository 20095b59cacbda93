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

#: ``np.dot`` with ``out=`` calls the same BLAS routines as ``np.matmul`` (checked
#: bit for bit on these shapes) with ~0.5 us less dispatch per call; it needs float64
#: operands, so every use falls back to the generic path on a ValueError.
_dot = np.dot


def rotation_error(rot_des: np.ndarray, rot: np.ndarray, buf: np.ndarray, out: np.ndarray) -> None:
    """Axis-angle vector of ``R_d R^T`` (world frame) into ``out`` (3,). ``buf`` is (3, 3)."""
    try:
        _dot(rot_des, rot.T, buf)  # the BLAS call of np.matmul, less dispatch (same bits)
    except ValueError:  # out= needs float64 operands; anything else goes through matmul
        np.matmul(rot_des, rot.T, out=buf)
    out[0], out[1], out[2] = _axis_angle(*buf.ravel().tolist())


def impedance_wrench(stiffness: np.ndarray, damping: np.ndarray, critical: bool,
                     damping_ratio: float, lam_inv: np.ndarray, err: np.ndarray,
                     verr: np.ndarray, d_buf: np.ndarray, tmp6: np.ndarray,
                     out: np.ndarray) -> None:
    """The Cartesian spring-damper wrench ``out = K e + D ve`` (6,), in place (hot path).

    ``D`` is ``damping``, or with ``critical`` ``2 xi sqrt(K Lambda_ii)`` from the
    (regularised) ``lam_inv = Lambda^-1``, written into ``d_buf``. Shared by the
    impedance law and the hybrid force-impedance law.
    """
    d = damping
    if critical:
        d = d_buf
        np.multiply(stiffness, np.diag(np.linalg.inv(lam_inv)), out=d)
        np.sqrt(d, out=d)
        d *= 2.0 * damping_ratio
    np.multiply(stiffness, err, out=out)
    np.multiply(d, verr, out=tmp6)
    out += tmp6


def _axis_angle(b00: float, b01: float, b02: float, b10: float, b11: float, b12: float,
                b20: float, b21: float, b22: float) -> tuple[float, float, float]:
    """Axis-angle vector of a rotation matrix given row by row (plain floats)."""
    wx = b21 - b12
    wy = b02 - b20
    wz = b10 - b01
    s2 = math.sqrt(wx * wx + wy * wy + wz * wz)  # = 2 sin(theta)
    if s2 < 1e-12:
        return 0.0, 0.0, 0.0
    theta = math.atan2(0.5 * s2, 0.5 * (b00 + b11 + b22 - 1.0))
    k = theta / s2
    return k * wx, k * wy, k * wz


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
        self._err_pos, self._err_rot = self._err[:3], self._err[3:]  # views
        self._verr = np.zeros(6)
        self._h = np.zeros(6)
        self._rbuf = np.zeros((3, 3))
        self._rflat = self._rbuf.reshape(9)  # a view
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
        try:
            return self._torque_fast(pos, rot, twist, pos_des, rot_des, twist_des, q, qd, jac,
                                     bias, out, minv_jac_t if minv_jac_t is not None
                                     else self._solve_minv_jac_t(mass, jac))
        except (ValueError, AttributeError):  # non-float64 or non-array inputs
            return self._torque_generic(pos, rot, twist, pos_des, rot_des, twist_des, q, qd,
                                        jac, mass, bias, out, minv_jac_t)

    def _solve_minv_jac_t(self, mass: np.ndarray, jac: np.ndarray) -> np.ndarray:
        x = self._minv_jt_t
        x[:] = np.linalg.solve(mass, jac.T).T  # hardware path without a factorised M
        return x

    def _torque_fast(self, pos, rot, twist, pos_des, rot_des, twist_des, q, qd, jac, bias,
                     out, x) -> np.ndarray:
        """:meth:`torque` for float64 arrays (hot path), bit-identical to the generic one.

        The same element-wise ufuncs in the same order as :meth:`_torque_generic`; the
        products through ``np.dot`` (the same BLAS calls as ``np.matmul``, ~0.3 us less
        dispatch each); ``M^-1 J^T`` used in place; views made once in ``__init__``.
        (Plain-float loops were measured too: slower than one ufunc call per 6- or
        7-vector.)
        """
        h, tmp6, tmp7, t0 = self._h, self._tmp6, self._tmp7, self._tau0
        np.subtract(pos_des, pos, out=self._err_pos)
        _dot(rot_des, rot.T, self._rbuf)
        self._err_rot[:] = _axis_angle(*self._rflat.tolist())
        np.subtract(twist_des, twist, out=self._verr)
        lam_inv = self._lam_inv
        _dot(jac, x.T, lam_inv)  # Lambda^-1 = J M^-1 J^T (lightly regularised near singularities)
        lam_inv += self._reg
        impedance_wrench(self.stiffness, self.damping, self.critical, self.cfg.damping_ratio,
                         lam_inv, self._err, self._verr, self._d, tmp6, h)
        _dot(h, jac, out)  # J^T h
        out += bias
        np.multiply(self.joint_damping, qd, out=tmp7)
        out += tmp7
        # Null-space posture: tau0 - J^T Lambda (M^-1 J^T)^T tau0
        np.subtract(self.q_posture, q, out=t0)
        t0 *= self.cfg.null_k_nmprad
        np.multiply(qd, self.cfg.null_d_nmsprad, out=tmp7)
        t0 -= tmp7
        _dot(x, t0, tmp6)
        spd_solve(lam_inv, tmp6, self._y6)  # y = Lambda x tau0 (lam_inv overwritten)
        _dot(self._y6, jac, tmp7)
        t0 -= tmp7
        out += t0
        return out

    def _torque_generic(self, pos: np.ndarray, rot: np.ndarray, twist: np.ndarray,
                        pos_des: np.ndarray, rot_des: np.ndarray, twist_des: np.ndarray,
                        q: np.ndarray, qd: np.ndarray, jac: np.ndarray, mass: np.ndarray,
                        bias: np.ndarray, out: np.ndarray,
                        minv_jac_t: np.ndarray | None = None) -> np.ndarray:
        """The reference implementation of :meth:`torque` (numpy ufuncs; any dtype)."""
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
        impedance_wrench(self.stiffness, self.damping, self.critical, self.cfg.damping_ratio,
                         lam_inv, e, ve, self._d, self._tmp6, h)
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
