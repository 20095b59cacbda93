"""The simulated plant: MuJoCo model + data, the F/T sensor model, the friction force.

One control period = :meth:`Plant.sense` (after ``mj_step1``: kinematics,
mass matrix and bias forces of the current state) -> the controller computes
torques -> :meth:`Plant.actuate` (``mj_step2``: actuation, contact solve,
integration). The F/T reading available at step k is the one computed at the end
of step k-1 (one-sample sensor latency, as on the real robot).

Hot path: every array the loop touches is preallocated here; ``sense`` and
``actuate`` allocate nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from vaicam.config import PlantConfig
from vaicam.plant import panda_model as pm
from vaicam.plant.contact import coulomb_force


@dataclass
class PlantState:
    """What a robot driver would give the controller each cycle (world frame, SI units)."""

    q: np.ndarray = field(default_factory=lambda: np.zeros(7))
    qd: np.ndarray = field(default_factory=lambda: np.zeros(7))
    tip_pos_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tip_rot: np.ndarray = field(default_factory=lambda: np.eye(3))
    tip_twist: np.ndarray = field(default_factory=lambda: np.zeros(6))  # (v, omega)
    jac: np.ndarray = field(default_factory=lambda: np.zeros((6, 7)))
    mass_matrix: np.ndarray = field(default_factory=lambda: np.zeros((7, 7)))
    minv_jac_t: np.ndarray = field(default_factory=lambda: np.zeros((6, 7)))  # (M^-1 J^T)^T
    bias_nm: np.ndarray = field(default_factory=lambda: np.zeros(7))  # C qd + g
    wrench_on_env: np.ndarray = field(default_factory=lambda: np.zeros(6))  # measured, world
    f_z_n: float = 0.0  # measured normal force exerted on the table (pressing > 0)
    f_z_true_n: float = 0.0  # contact-solver normal force
    f_t_n: float = 0.0  # tangential force magnitude seen by the F/T sensor (noise-free)
    in_contact: bool = False


class Plant:
    """Panda + tool + table in MuJoCo with a Coulomb friction model and an F/T sensor."""

    def __init__(self, cfg: PlantConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self.model = mujoco.MjModel.from_xml_string(pm.scene_xml(cfg))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.dt = m.opt.timestep
        self.tip_site = m.site(pm.TIP_SITE).id
        self.ft_site = m.site(pm.FT_SITE).id
        self.tip_geom = m.geom(pm.TIP_GEOM).id
        self.table_geom = m.geom(pm.TABLE_GEOM).id
        self.tool_body = m.body(pm.TOOL_BODY).id
        adr = m.sensor("ft_force").adr[0]
        self._ft_force_adr = slice(adr, adr + 3)
        adr = m.sensor("ft_torque").adr[0]
        self._ft_torque_adr = slice(adr, adr + 3)
        self.table_top_z_m = cfg.table_height_m
        self.tool_mass_kg = float(m.body_subtreemass[self.tool_body])
        self.state = PlantState()
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._f_fric = np.zeros(2)
        self._point = np.zeros(3)
        self._vt = np.zeros(2)
        self._cforce = np.zeros(6)
        self._f_sensor_world = np.zeros(3)
        self._t_sensor_world = np.zeros(3)
        self._rng = np.random.default_rng(seed)
        self._noise_std = cfg.ft_noise_std_n
        self._lp_alpha = self._lowpass_alpha(cfg.ft_filter_cutoff_hz, self.dt)
        self._f_filt = 0.0
        self._native = cfg.contact_model == "native"
        self.f_n_contact = 0.0
        self.f_fric_n = 0.0

    @staticmethod
    def _lowpass_alpha(cutoff_hz: float, dt: float) -> float:
        if cutoff_hz <= 0:
            return 1.0
        rc = 1.0 / (2 * math.pi * cutoff_hz)
        return dt / (rc + dt)

    # ------------------------------------------------------------------ setup
    def reset(self, q0: np.ndarray, seed: int | None = None) -> None:
        """Put the robot at rest in ``q0`` and clear the sensor state."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:7] = q0
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        # Hold the arm with gravity torques so the initial F/T reading is the static one.
        self.data.ctrl[:7] = self.data.qfrc_bias[:7]
        mujoco.mj_forward(self.model, self.data)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._f_filt = 0.0
        self.f_n_contact = 0.0
        self.f_fric_n = 0.0

    def noise_block(self, n: int) -> np.ndarray:
        """Pre-draw ``n`` samples of F/T noise (one allocation per episode, not per step)."""
        return self._rng.normal(0.0, self._noise_std, size=n) if self._noise_std > 0 else np.zeros(n)

    # -------------------------------------------------------------- per step
    def sense(self, noise_n: float = 0.0) -> PlantState:
        """Run ``mj_step1`` and fill :attr:`state` with the current measurements."""
        m, d, s = self.model, self.data, self.state
        mujoco.mj_step1(m, d)
        s.q[:] = d.qpos[:7]
        s.qd[:] = d.qvel[:7]
        s.tip_pos_m[:] = d.site_xpos[self.tip_site]
        s.tip_rot[:] = d.site_xmat[self.tip_site].reshape(3, 3)
        mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self.tip_site)
        s.jac[:3] = self._jacp[:, :7]
        s.jac[3:] = self._jacr[:, :7]
        np.matmul(s.jac, s.qd, out=s.tip_twist)
        mujoco.mj_fullM(m, d, s.mass_matrix)
        mujoco.mj_solveM(m, d, s.minv_jac_t, s.jac)  # uses the factorisation of mj_step1
        s.bias_nm[:] = d.qfrc_bias[:7]
        self._read_ft(noise_n)
        return s

    def _read_ft(self, noise_n: float) -> None:
        """F/T at the flange -> wrench the robot exerts on the environment (world frame).

        MuJoCo's force/torque sensors give the force and torque the parent (link7)
        is reported in the sensor-site frame; it is rotated to the world frame and
        compensated for the tool's weight.
        """
        d, s = self.data, self.state
        rot = d.site_xmat[self.ft_site].reshape(3, 3)
        np.matmul(rot, d.sensordata[self._ft_force_adr], out=self._f_sensor_world)
        np.matmul(rot, d.sensordata[self._ft_torque_adr], out=self._t_sensor_world)
        f = self._f_sensor_world
        # MuJoCo's force sensor reports the force the tool exerts on its parent
        # (link7). Tool statics: F_sensor = -(F_env_on_tool + m g), so the wrench
        # the tool exerts on the environment is F_sensor + m g (checked in tests
        # against the contact solver). The tool's inertial force m a is not
        # compensated, as on a real statically calibrated F/T sensor.
        s.wrench_on_env[0] = f[0]
        s.wrench_on_env[1] = f[1]
        s.wrench_on_env[2] = f[2] - 9.81 * self.tool_mass_kg
        s.wrench_on_env[3:] = self._t_sensor_world
        f_meas = -s.wrench_on_env[2] + noise_n  # pressing on the table = force along -z
        if self._lp_alpha < 1.0:
            self._f_filt += self._lp_alpha * (f_meas - self._f_filt)
            f_meas = self._f_filt
        s.f_z_n = f_meas
        s.f_t_n = math.hypot(s.wrench_on_env[0], s.wrench_on_env[1])
        s.f_z_true_n = self.f_n_contact
        s.in_contact = self.f_n_contact > 0.0

    def actuate(self, tau_nm: np.ndarray) -> None:
        """Apply joint torques and the friction force, then run ``mj_step2``."""
        m, d = self.model, self.data
        d.ctrl[:7] = tau_nm
        xfrc = d.xfrc_applied[self.tool_body]
        if not self._native and self.f_n_contact > 0.0:
            self._apply_friction(xfrc)
        else:
            xfrc[:] = 0.0
            self.f_fric_n = 0.0
        mujoco.mj_step2(m, d)
        self.f_n_contact = self._contact_normal_force()

    def _apply_friction(self, xfrc: np.ndarray) -> None:
        """Friction as a Cartesian force on the tool body (``xfrc_applied``).

        ``xfrc_applied`` (not ``qfrc_applied``) so that MuJoCo's F/T sensor, which
        is computed from body interaction forces, sees the friction like a real one.
        """
        d, s = self.data, self.state
        # Contact point: lowest point of the tip sphere; its velocity from the twist.
        r = self.cfg.tip_radius_m
        self._point[0] = s.tip_pos_m[0]
        self._point[1] = s.tip_pos_m[1]
        self._point[2] = s.tip_pos_m[2] - r
        w = s.tip_twist
        # v_point = v_tip + omega x (0, 0, -r)
        self._vt[0] = w[0] - w[4] * r
        self._vt[1] = w[1] + w[3] * r
        self.f_fric_n = coulomb_force(self._vt, self.f_n_contact, self.cfg.friction_mu,
                                      self.cfg.friction_vs_mps, self._f_fric)
        fx, fy = self._f_fric
        # Torque about the tool's CoM of a force (fx, fy, 0) applied at the contact point.
        com = d.xipos[self.tool_body]
        rx = self._point[0] - com[0]
        ry = self._point[1] - com[1]
        rz = self._point[2] - com[2]
        xfrc[0] = fx
        xfrc[1] = fy
        xfrc[2] = 0.0
        xfrc[3] = -rz * fy
        xfrc[4] = rz * fx
        xfrc[5] = rx * fy - ry * fx

    def _contact_normal_force(self) -> float:
        """Sum of the normal forces of the tip-table contacts after the solve [N]."""
        d = self.data
        total = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            if c.geom1 == self.tip_geom or c.geom2 == self.tip_geom:
                mujoco.mj_contactForce(self.model, d, i, self._cforce)
                total += self._cforce[0]
        return total

    # ------------------------------------------------------------- utilities
    def tip_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics of the tip (position, rotation) at ``q`` (no side effects kept)."""
        d = mujoco.MjData(self.model)
        d.qpos[:7] = q
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.tip_site].copy(), d.site_xmat[self.tip_site].reshape(3, 3).copy()
