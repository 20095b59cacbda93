"""The simulated plant: MuJoCo model + data, the F/T sensor model, the friction force.

One control period = :meth:`Plant.sense` (after ``mj_step1``: kinematics,
mass matrix and bias forces of the current state) -> the controller computes
torques -> :meth:`Plant.actuate` (``mj_step2``: actuation, contact solve,
integration). The F/T reading available at step k is the one computed at the end
of step k-1 (one-sample sensor latency, as on the real robot). The arithmetic of both
is in the laws of :mod:`vaicam.plant.sensor` (the closed loop calls them directly);
their state is :attr:`Plant.ps` (parameters :attr:`Plant.pp`).

The ``fci`` profile (``plant.hardware``, docs/design.md section 23) adds the F/T
sensor's filter and latency (:func:`vaicam.plant.sensor.sense`) and the FCI's command
path (:mod:`vaicam.plant.fci`: the torque acts one tick later, through libfranka's
low-pass; seeded lost cycles, the abort after too many in a row). Optional on any
profile: a wavy table (``plant.table_waviness_*``), its height moved under the tip
before every ``mj_step1`` like a varying stiffness; a surface whose top is not flat
(the suite's ``wavy`` family, :mod:`vaicam.surfaces`) adds its height profile to it.

Surfaces (``plant.surface``, :mod:`vaicam.surfaces`): the table is one
geom. For a surface with explicit stiffness, its solref is rewritten before
every ``mj_step1`` from the stiffness profile at the tip's predicted y; for a
surface whose mu varies, mu is looked up at the contact point in
:func:`vaicam.plant.sensor.friction`. The ``default`` surface does neither (the
scene and the code path of the plain table).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from vaicam.config import PlantConfig
from vaicam.errors import ConfigError
from vaicam.plant import panda_model as pm
from vaicam.plant.fci import FCI_P, FCI_S, fci_command
from vaicam.plant.sensor import FT_RING, PL_P, PL_S, encode, friction, sense
from vaicam.plant.surface_profile import (
    PROFILE_STEP_M,
    PROFILE_Y_MIN_M,
    compile_surface,
    spring_solimp,
    spring_solref,
)
from vaicam.surfaces import get_surface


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
    #: What the controller measures of the tip (issue 13): the same arrays as
    #: ``tip_pos_m`` / ``tip_twist`` unless ``plant.encoder_model`` is on, then the
    #: pose and twist from quantised, noisy joint angles (:meth:`Plant.sense`).
    tip_pos_meas_m: np.ndarray | None = None
    tip_twist_meas: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.tip_pos_meas_m is None:
            self.tip_pos_meas_m = self.tip_pos_m
        if self.tip_twist_meas is None:
            self.tip_twist_meas = self.tip_twist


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
        #: Parameters and state of the sensor and friction laws (vaicam.plant.sensor).
        self.pp = np.zeros(PL_P.N)
        self.ps = np.zeros(PL_S.N)
        self.state = PlantState(tip_twist=self.ps[PL_S.twist:PL_S.twist + 6],
                                wrench_on_env=self.ps[PL_S.wrench:PL_S.wrench + 6])
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._cforce = np.zeros(6)
        self._rng = np.random.default_rng(seed)
        self._noise_std = cfg.ft_noise_std_n
        self._lp_alpha = self._lowpass_alpha(cfg.ft_filter_cutoff_hz, self.dt)
        self._native = cfg.contact_model == "native"
        pp = self.pp
        pp[PL_P.tool_weight] = 9.81 * self.tool_mass_kg
        pp[PL_P.lp_alpha] = self._lp_alpha
        pp[PL_P.v_s] = cfg.friction_vs_mps
        pp[PL_P.tip_r] = cfg.tip_radius_m
        pp[PL_P.native] = 1.0 if self._native else 0.0
        pp[PL_P.dt] = self.dt
        pp[PL_P.y0] = PROFILE_Y_MIN_M
        pp[PL_P.dy] = PROFILE_STEP_M
        self._setup_surface(cfg)
        pp[PL_P.mu] = self._mu
        pp[PL_P.mu_varies] = 1.0 if self._mu_varies else 0.0
        self.mu_profile = (np.array(self.surface_profile.mu, dtype=np.float64)
                           if self._mu_varies else np.zeros(2))
        self._setup_encoder(cfg, seed)
        self._setup_hardware(cfg, seed)
        self._bind_views()

    def _setup_encoder(self, cfg: PlantConfig, seed: int) -> None:
        """The encoder model (``plant.encoder_model``): the controller's tip pose and twist
        from joint angles ``q + e``, ``e = round(q / res) res - q + n``, ``n ~ N(0, sigma)``,
        to first order through the Jacobian (``e`` ~ 1e-5 rad: the second-order term is
        ~1e-10 m); the twist from the encoder positions differentiated over one period
        (``qd + (e_k - e_{k-1}) / dt``), as a driver that differentiates encoder counts.
        Friction, the surface lookup and the logs of the true force use the exact state."""
        self._encoder = bool(cfg.encoder_model)
        self._enc_n = np.zeros(7)
        if not self._encoder:
            return
        pp, ps, s = self.pp, self.ps, self.state
        pp[PL_P.encoder] = 1.0
        pp[PL_P.enc_res] = float(cfg.encoder_resolution_rad)
        pp[PL_P.enc_std] = float(cfg.encoder_noise_std_rad)
        s.tip_pos_meas_m = ps[PL_S.pos_meas:PL_S.pos_meas + 3]
        s.tip_twist_meas = ps[PL_S.twist_meas:PL_S.twist_meas + 6]
        self._enc_rng = np.random.default_rng([seed, 0xEC])

    def _setup_hardware(self, cfg: PlantConfig, seed: int) -> None:
        """The ``fci`` profile's sensor and command path (``plant.fci_*``, ``plant.ft_sensor_*``)
        and the optional table waviness (``plant.table_waviness_*``)."""
        self.fci = cfg.hardware == "fci"
        #: The robot stopped itself (too many lost cycles in a row, ``fci`` only).
        self.aborted = False
        self._lost_rate = cfg.fci_lost_cycle_rate if self.fci else 0.0
        self._lost_rng = np.random.default_rng([seed, 0xFC1])
        if self.fci:
            pp = self.pp
            lat = int(math.ceil(cfg.ft_sensor_latency_s / self.dt - 1e-9))
            if lat + cfg.ft_sensor_fir_taps > FT_RING:
                raise ConfigError(f"plant.ft_sensor_latency_s: at most {FT_RING - cfg.ft_sensor_fir_taps}"
                                  f" periods of latency with {cfg.ft_sensor_fir_taps} FIR taps")
            pp[PL_P.ft_taps] = float(cfg.ft_sensor_fir_taps)
            pp[PL_P.ft_lat] = float(lat)
            fp = pp[PL_P.fci:PL_P.fci + FCI_P.N]
            fp[FCI_P.on] = 1.0
            fp[FCI_P.gain] = (1.0 if cfg.fci_torque_cutoff_hz >= 1000.0
                              else self.dt / (self.dt + 1.0 / (2.0 * math.pi
                                                               * cfg.fci_torque_cutoff_hz)))
            fp[FCI_P.delay] = float(cfg.fci_command_delay_periods)
            fp[FCI_P.abort_n] = float(cfg.fci_lost_cycles_abort)
        self._wavy = cfg.table_waviness_amp_m > 0.0 or self._h_varies
        self._wave = (cfg.table_waviness_amp_m, 2.0 * math.pi / cfg.table_waviness_wavelength_m)
        self._table_z0 = float(self.model.geom_pos[self.table_geom][2])
        #: The table's state depends on the tip's y (stiffness profile or waviness).
        self.y_varies = self._k_varies or self._wavy
        if self._wavy:
            self._set_height(0.0)

    def _set_height(self, y_m: float) -> None:
        """Move the table to its height at ``y_m`` (wavy table, a surface's height
        profile, or both; hot path)."""
        amp, k = self._wave
        z = self._table_z0 + amp * math.sin(k * y_m)
        if self._h_varies:
            z += self.surface_profile.height_at(y_m)
        self.model.geom_pos[self.table_geom][2] = z

    def table_at(self, y_m: float) -> None:
        """The table's stiffness and height at the tip's ``y_m`` (before ``mj_step1``)."""
        if self._k_varies:
            self._set_spring(y_m)
        if self._wavy:
            self._set_height(y_m)

    def lost_block(self, n: int) -> np.ndarray:
        """Pre-draw which of ``n`` periods lose their command (1.0), ``fci`` only (zeros
        otherwise): a stream of its own, so the F/T noise is the same with and without."""
        if self._lost_rate <= 0.0:
            return np.zeros(n)
        return (self._lost_rng.random(n) < self._lost_rate).astype(np.float64)

    @property
    def lost_cycles(self) -> int:
        """Periods whose command did not reach the robot so far (``fci``)."""
        return int(self.ps[PL_S.fci + FCI_S.lost])

    def _bind_views(self) -> None:
        """Views into MjData's (fixed) buffers, made once: the hot path indexes nothing."""
        d, s = self.data, self.state
        self._qpos7, self._qvel7 = d.qpos[:7], d.qvel[:7]
        self._tip_xpos = d.site_xpos[self.tip_site]
        self._tip_xmat = d.site_xmat[self.tip_site].reshape(3, 3)
        self._ft_xmat = d.site_xmat[self.ft_site].reshape(3, 3)
        self._ft_force = d.sensordata[self._ft_force_adr]
        self._ft_torque = d.sensordata[self._ft_torque_adr]
        self._bias7, self._ctrl7 = d.qfrc_bias[:7], d.ctrl[:7]
        self._xfrc_tool = d.xfrc_applied[self.tool_body]
        self._tool_com = d.xipos[self.tool_body]
        self._ft_rot = d.site_xmat[self.ft_site].reshape(3, 3)
        # nv == 7 (the arm only): mj_jacSite writes straight into the two halves of jac.
        self._jac_direct = self.model.nv == 7
        self._jac_p, self._jac_r = s.jac[:3], s.jac[3:]

    def _setup_surface(self, cfg: PlantConfig) -> None:
        """Compile ``cfg.surface`` into the lookups the hot path uses (see module doc)."""
        m = self.model
        self.surface = get_surface(cfg.surface)
        if self.surface.name != "default" and self._native:
            raise ConfigError(f"plant.surface {cfg.surface!r} needs plant.contact_model "
                              "'regularized_coulomb' (the native model supports only 'default')")
        prof = self.surface_profile = compile_surface(self.surface, cfg.friction_mu)
        # A table top that is not flat (the suite's wavy family): its height is set
        # under the tip like the table waviness of plant.table_waviness_* (_set_height).
        self._h_varies = prof.height_varies
        # Friction: the default keeps cfg.friction_mu itself (bit-identical path).
        self._mu = cfg.friction_mu if self.surface.name == "default" else prof.mu_constant
        self._mu_varies = prof.mu_varies
        # Stiffness: explicit materials rewrite the solref of both contact geoms.
        self._spring = not self.surface.native_stiffness
        self._k_varies = prof.stiffness_varies
        self._y_next = 0.0
        self._last_solref = (math.nan, math.nan)
        # diagApprox of the tip-table contact row: translational invweight0 of both bodies.
        self.contact_diag_approx = float(m.body_invweight0[self.tool_body, 0]
                                         + m.body_invweight0[m.geom_bodyid[self.table_geom], 0])
        self._solref_rows = (m.geom_solref[self.tip_geom], m.geom_solref[self.table_geom])
        if self._spring:
            for g in (self.tip_geom, self.table_geom):
                m.geom_solimp[g] = spring_solimp()
            self._set_spring(0.0)

    def _set_spring(self, y_m: float) -> None:
        """Write the contact solref of the surface at ``y_m`` (hot path when k varies)."""
        k, b = self.surface_profile.spring_at(y_m)
        ref = spring_solref(k, b, self.contact_diag_approx)
        if ref != self._last_solref:
            self._last_solref = ref
            for row in self._solref_rows:
                row[0] = ref[0]
                row[1] = ref[1]

    def contact_stiffness_npm(self, y_m: float) -> float:
        """Static normal stiffness of the table at ``y_m`` [N/m] (edges blended).

        For the table's own MuJoCo contact (standard solref), the small-penetration
        value ``K d^2 / ((1 - d) A0)`` with ``K = 1 / (dmax tc dr)^2`` and
        ``d = solimp[0]`` (penetrations far below the solimp width, 1 mm).
        """
        if self._spring:
            return self.surface_profile.spring_at(y_m)[0]
        m = self.model
        tc, dr = m.geom_solref[self.table_geom]
        d0, dmax = m.geom_solimp[self.table_geom][:2]
        K = 1.0 / (dmax * dmax * tc * tc * dr * dr)
        return float(K * d0 * d0 / ((1.0 - d0) * self.contact_diag_approx))

    def friction_mu_at(self, y_m: float) -> float:
        """Coulomb coefficient the friction model uses at a contact point at ``y_m``."""
        return self.surface_profile.mu_at(y_m) if self._mu_varies else self._mu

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
        if self.y_varies:
            self._y_next = float(self.data.site_xpos[self.tip_site][1])
            self.table_at(self._y_next)
        # Hold the arm with gravity torques so the initial F/T reading is the static one.
        self.data.ctrl[:7] = self.data.qfrc_bias[:7]
        mujoco.mj_forward(self.model, self.data)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            if self._encoder:
                self._enc_rng = np.random.default_rng([seed, 0xEC])
            self._lost_rng = np.random.default_rng([seed, 0xFC1])
        self.ps[:] = 0.0
        self.aborted = False

    @property
    def f_n_contact(self) -> float:
        """The contact solver's normal force after the last ``mj_step2`` [N]."""
        return float(self.ps[PL_S.fn])

    @f_n_contact.setter
    def f_n_contact(self, v: float) -> None:
        self.ps[PL_S.fn] = v

    @property
    def f_fric_n(self) -> float:
        """The friction force's magnitude of the last period [N]."""
        return float(self.ps[PL_S.f_fric])

    def noise_block(self, n: int) -> np.ndarray:
        """Pre-draw ``n`` samples of F/T noise (one allocation per episode, not per step)."""
        return self._rng.normal(0.0, self._noise_std, size=n) if self._noise_std > 0 else np.zeros(n)

    def encoder_noise_block(self, n: int) -> np.ndarray:
        """Pre-draw ``n`` periods of the encoder noise (n, 7) (zeros without the model)."""
        if not self._encoder or self.pp[PL_P.enc_std] <= 0.0:
            return np.zeros((n if self._encoder else 1, 7))
        return self._enc_rng.standard_normal((n, 7))

    # -------------------------------------------------------------- per step
    def sense(self, noise_n: float = 0.0, encoder_noise: np.ndarray | None = None) -> PlantState:
        """Run ``mj_step1`` and fill :attr:`state` with the current measurements
        (``encoder_noise``: 7 standard-normal samples for the encoder model; drawn here
        when None)."""
        m, d, s = self.model, self.data, self.state
        if self.y_varies:
            self.table_at(self._y_next)     # the tip's y now, predicted one step ago
        mujoco.mj_step1(m, d)
        s.q[:] = self._qpos7
        s.qd[:] = self._qvel7
        s.tip_pos_m[:] = self._tip_xpos
        s.tip_rot[:] = self._tip_xmat
        if self._jac_direct:
            mujoco.mj_jacSite(m, d, self._jac_p, self._jac_r, self.tip_site)
        else:
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self.tip_site)
            s.jac[:3] = self._jacp[:, :7]
            s.jac[3:] = self._jacr[:, :7]
        mujoco.mj_fullM(m, d, s.mass_matrix)
        mujoco.mj_solveM(m, d, s.minv_jac_t, s.jac)  # uses the factorisation of mj_step1
        s.bias_nm[:] = self._bias7
        self._read_ft(noise_n)
        if self._encoder:
            if encoder_noise is None:
                encoder_noise = self._enc_n
                if self.pp[PL_P.enc_std] > 0.0:
                    self._enc_rng.standard_normal(out=encoder_noise)
            encode(self.pp, self.ps, s.q, s.jac, s.tip_pos_m, encoder_noise)
        if self.y_varies:
            self._y_next = s.tip_pos_m[1] + s.tip_twist[1] * self.dt
        return s

    def _read_ft(self, noise_n: float) -> None:
        """The F/T read-out of :func:`vaicam.plant.sensor.sense` into :attr:`state`."""
        s, ps = self.state, self.ps
        s.f_z_n = float(sense(self.pp, ps, s.jac, s.qd, self._ft_rot, self._ft_force,
                              self._ft_torque, float(noise_n)))
        s.f_t_n = float(ps[PL_S.f_t])
        s.f_z_true_n = float(ps[PL_S.f_true])
        s.in_contact = bool(ps[PL_S.in_contact])

    def actuate(self, tau_nm: np.ndarray, lost: float = 0.0) -> None:
        """Apply joint torques and the friction force, then run ``mj_step2``. On the
        ``fci`` plant the torque takes the FCI's command path (``lost``: 1.0 when this
        period's command does not reach the robot; :attr:`aborted` after too many)."""
        if self.fci:
            if fci_command(self.pp[PL_P.fci:PL_P.fci + FCI_P.N],
                           self.ps[PL_S.fci:PL_S.fci + FCI_S.N], tau_nm, self._ctrl7,
                           float(lost)):
                self.aborted = True
        else:
            self._ctrl7[:] = tau_nm
        s = self.state
        friction(self.pp, self.ps, s.tip_pos_m, s.tip_twist, self._tool_com, self._xfrc_tool,
                 self.mu_profile)
        mujoco.mj_step2(self.model, self.data)
        self.ps[PL_S.fn] = self._contact_normal_force()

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

    def scratch(self) -> Plant:
        """A clone with its own MjModel, MjData, arrays and state (the perfect-model
        predictor steps it ahead): config and RNGs are shared (a scratch plant draws no
        noise); :attr:`state` holds views of the clone's own :attr:`ps`."""
        import copy

        scr = copy.copy(self)
        for name, v in vars(self).items():
            if isinstance(v, np.ndarray):
                setattr(scr, name, v.copy())
        scr.model = copy.deepcopy(self.model)
        scr.data = mujoco.MjData(scr.model)
        st = self.state
        scr.state = PlantState(q=st.q.copy(), qd=st.qd.copy(), tip_pos_m=st.tip_pos_m.copy(),
                               tip_rot=st.tip_rot.copy(),
                               tip_twist=scr.ps[PL_S.twist:PL_S.twist + 6],
                               jac=st.jac.copy(), mass_matrix=st.mass_matrix.copy(),
                               minv_jac_t=st.minv_jac_t.copy(), bias_nm=st.bias_nm.copy(),
                               wrench_on_env=scr.ps[PL_S.wrench:PL_S.wrench + 6])
        if self._encoder:
            scr.state.tip_pos_meas_m = scr.ps[PL_S.pos_meas:PL_S.pos_meas + 3]
            scr.state.tip_twist_meas = scr.ps[PL_S.twist_meas:PL_S.twist_meas + 6]
        scr._bind_views()
        scr._solref_rows = (scr.model.geom_solref[self.tip_geom],
                            scr.model.geom_solref[self.table_geom])
        return scr

    # ------------------------------------------------------------- utilities
    def tip_pose(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics of the tip (position, rotation) at ``q`` (no side effects kept)."""
        d = mujoco.MjData(self.model)
        d.qpos[:7] = q
        mujoco.mj_kinematics(self.model, d)
        return d.site_xpos[self.tip_site].copy(), d.site_xmat[self.tip_site].reshape(3, 3).copy()
