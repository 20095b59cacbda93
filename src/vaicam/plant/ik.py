"""Inverse kinematics of the tip for the episode's start pose (damped least squares)."""

from __future__ import annotations

import mujoco
import numpy as np

from vaicam.errors import ConfigError
from vaicam.plant import panda_model as pm


def orientation_error(rot_des: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """Axis-angle error ``log(R_d R^T)`` in the world frame (Caccavale et al. 1999)."""
    quat_err = np.zeros(4)
    mujoco.mju_mat2Quat(quat_err, (rot_des @ rot.T).ravel())
    err = np.zeros(3)
    mujoco.mju_quat2Vel(err, quat_err, 1.0)
    return err


def solve_tip_ik(model: mujoco.MjModel, pos_des: np.ndarray, rot_des: np.ndarray,
                 q_init: np.ndarray, iters: int = 300, tol_m: float = 1e-6) -> np.ndarray:
    """Joint angles that put the tip site at ``pos_des`` with orientation ``rot_des``.

    Damped least squares with joint-range clipping and a weak pull towards
    ``q_init`` in the null space. Raises ConfigError when the pose is unreachable.
    """
    d = mujoco.MjData(model)
    site = model.site(pm.TIP_SITE).id
    q = np.array(q_init, dtype=float)
    jacp = np.zeros((3, model.nv))
    jacr = np.zeros((3, model.nv))
    lam = 1e-4
    lo, hi = pm.JOINT_RANGE[:, 0], pm.JOINT_RANGE[:, 1]
    err = np.zeros(6)
    for _ in range(iters):
        d.qpos[:7] = q
        mujoco.mj_kinematics(model, d)
        mujoco.mj_comPos(model, d)
        err[:3] = pos_des - d.site_xpos[site]
        err[3:] = orientation_error(rot_des, d.site_xmat[site].reshape(3, 3))
        if np.linalg.norm(err[:3]) < tol_m and np.linalg.norm(err[3:]) < 1e-5:
            return q
        mujoco.mj_jacSite(model, d, jacp, jacr, site)
        jac = np.vstack([jacp[:, :7], jacr[:, :7]])
        jjt = jac @ jac.T + lam * np.eye(6)
        dq = jac.T @ np.linalg.solve(jjt, err)
        null = np.eye(7) - np.linalg.pinv(jac) @ jac
        dq += 0.05 * null @ (q_init - q)
        q = np.clip(q + dq, lo + 1e-3, hi - 1e-3)
    raise ConfigError(
        f"tip pose {np.round(pos_des, 3).tolist()} is not reachable by the Panda "
        f"(IK residual {np.linalg.norm(err[:3]):.4f} m); move the line or the table")
