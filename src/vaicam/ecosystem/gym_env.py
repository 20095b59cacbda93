"""Gymnasium environment ``vaicam/ForceTracking-v0``: an RL agent in place of the optimizer.

One episode is one test-style line (Experiment II): the tip starts above the
table, descends until contact (DFC approach, run inside :meth:`reset`), holds the
initial force for ``cfg.dfc.settle_s`` and then slides along a straight line at
``speed_mps`` while the normal force follows a sine reference. Every step is one
1 ms control period of the same loop as
:func:`vaicam.rollout.episode.run_episode`, driven step by step from the
same components (Plant, references,
:class:`~vaicam.control.robot.VaicamRobotController` = ForceTrackingController
+ CartesianImpedance + SafetyLayer); with zero actions it reproduces the DFC
episode of ``run_episode`` bit for bit (tested).

Action
    ``[r]``, the z residual [m] in ``[-rho, rho]`` (``cfg.optimizer.rho_m``, 3 mm)
    added to the DFC output: ``z_cmd = x_f + r`` (what Algorithm 1's optimizer
    chooses in VAICAM). Use ``gymnasium.wrappers.RescaleAction`` for [-1, 1].
    The safety supervisor stays on (``cfg.safety.supervisor``): it hands the
    residual in over ``handover_s`` after contact (``w r``, w rising from 0 to 1,
    during the settle phase) and drops it to the DFC where it rejects it.
Observation
    ``(z, zdot, v, f_z, f_ref, x_f)``: the DMA state (tip height [m], vertical
    velocity [m/s], tangential speed [m/s], measured normal force [N]), the force
    reference [N] and the DFC output ``x_f`` [m] of this step (what the residual
    is added to), float64. Names in :data:`OBS_NAMES`.
Reward
    ``-|f_ref - f_z|`` [N] at the state the action leads to (the measured force
    of the next step, as the optimizer's cost). With ``regularize=True`` the
    optimizer's regulariser ``alpha r^2 + beta |r - r_prev|`` is subtracted as
    well. ``info`` holds the terms (``reward_force``, ``reward_omega``) and the
    force error, the noise-free contact force, ``x_f``, ``z_cmd``, the phase.
Episode end
    ``terminated`` on a safety stop (force limit or workspace; the retreat
    command of that step is applied, then the episode ends), ``truncated`` when
    the line is finished. ``info["status"]`` is ``"running"`` until then, and then
    ``"completed"`` or the stop (``"force_limit_stop"``, ...), as ``run_episode``'s.
``reset(seed=..., options={...})``
    options: ``speed_mps``, ``length_m``, ``force_mean_n``, ``force_amp_n``,
    ``force_freq_hz``, ``force_phase_rad``, ``seed`` (sensor-noise seed; default:
    the ``seed`` argument, else drawn from the env's generator). Missing values
    come from ``cfg.episode``, or with ``randomize=True`` from the test protocol's
    distribution (11 speeds 0.01..0.5 m/s, m in [8, 16] N, a in [2, 6] N,
    f in [0.1, 0.5] Hz).
Rendering
    ``render_mode="rgb_array"``: an offscreen MuJoCo frame (``mujoco.Renderer``,
    EGL by default on a headless Linux machine, see ``vaicam.ecosystem.render``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from vaicam.extras import require

require("gymnasium", "gym", "The Gymnasium environment")

import gymnasium as gym  # noqa: E402
from gymnasium import spaces  # noqa: E402

from vaicam.ecosystem.render import prefer_offscreen_gl  # noqa: E402

prefer_offscreen_gl()  # before MuJoCo is imported (a no-op if it already is)

from vaicam.config import VaicamConfig, default_config, from_dict, override  # noqa: E402
from vaicam.control.phases import (  # noqa: E402
    FINISHED,
    LINE,
    SETTLE,
    STOP,
    ApproachTimeout,
    approach_timeout_s,
)
from vaicam.control.robot import ExternalResidual, VaicamRobotController  # noqa: E402
from vaicam.data.protocols import TEST_SPEEDS_MPS, draw_test_force  # noqa: E402
from vaicam.errors import ConfigError, VaicamError  # noqa: E402
from vaicam.plant import panda_model as pm  # noqa: E402
from vaicam.plant.plant import Plant  # noqa: E402
from vaicam.references import SineForce  # noqa: E402
from vaicam.rollout.episode import (  # noqa: E402
    build_position_reference,
    n_steps_upper_bound,
    start_configuration,
)
from vaicam.rollout.log import EpisodeLog, true_tangential_speed  # noqa: E402
from vaicam.rollout.metrics import episode_metrics, supervisor_metrics  # noqa: E402

OBS_NAMES = ("z_m", "zdot_mps", "v_tan_mps", "f_z_n", "f_ref_n", "x_f_m")
#: Observation bounds: generous physical limits (a safety stop ends the episode
#: long before any of them is reached).
OBS_LOW = np.array([-2.0, -20.0, 0.0, -1000.0, -1000.0, -2.0])
OBS_HIGH = np.array([3.0, 20.0, 20.0, 1000.0, 1000.0, 3.0])
#: reset() options that set ``cfg.episode`` fields.
EPISODE_OPTIONS = ("speed_mps", "length_m", "force_mean_n", "force_amp_n", "force_freq_hz",
                   "force_phase_rad", "seed")


class ForceTrackingEnv(gym.Env):
    """Residual force control on the simulated Panda (see the module docstring).

    Args:
        cfg: a :class:`~vaicam.config.VaicamConfig`, a (partial) config dict shaped
            like ``config.json``, or None (the paper's defaults).
        render_mode: None or ``"rgb_array"``.
        randomize: draw missing speed / force options from the test protocol.
        max_line_s: shorten lines to at most this duration (``length = min(length,
            speed * max_line_s)``), e.g. for short training episodes; None = as given.
        act_from: ``"contact"`` (the agent acts from contact on, through the settle
            phase, like the optimizer in VAICAM) or ``"line"`` (settle with r = 0).
        regularize: subtract the optimizer's regulariser from the reward.
        record: keep every step in the episode schema (:meth:`episode_columns`);
            the last step's ``info`` then carries ``metrics`` as ``run_episode``.
        width, height, camera, render_quality: rendering (quality 'auto', 'fast' or
            'full', see :class:`vaicam.ecosystem.render.OffscreenRenderer`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, cfg: VaicamConfig | dict | None = None, render_mode: str | None = None,
                 randomize: bool = False, max_line_s: float | None = None,
                 act_from: str = "contact", regularize: bool = False, record: bool = False,
                 width: int = 640, height: int = 480, camera: str = "side",
                 render_quality: str = "auto") -> None:
        if isinstance(cfg, dict):
            cfg = from_dict(cfg)
        self.base_cfg = cfg if cfg is not None else default_config()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if act_from not in ("contact", "line"):
            raise ConfigError(f"act_from must be 'contact' or 'line', got {act_from!r}")
        if max_line_s is not None and not max_line_s > 0:
            raise ConfigError(f"max_line_s must be > 0, got {max_line_s!r}")
        self.render_mode = render_mode
        self.randomize = randomize
        self.max_line_s = max_line_s
        self._act_phase = SETTLE if act_from == "contact" else LINE
        self.regularize = regularize
        self.record = record
        self.width, self.height, self.camera = width, height, camera
        self.render_quality = render_quality
        rho = self.base_cfg.optimizer.rho_m
        self.action_space = spaces.Box(-rho, rho, shape=(1,), dtype=np.float64)
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float64)
        self.plant = Plant(self.base_cfg.plant, seed=self.base_cfg.episode.seed)
        self.cfg = self.base_cfg
        self._renderer = None
        self._obs = np.zeros(len(OBS_NAMES))
        self._pos_xy = np.zeros(2)
        self._vel_xy = np.zeros(2)
        self._wrench = np.zeros(6)
        self._ready = False

    # ------------------------------------------------------------ episode set-up
    def _episode_cfg(self, options: dict[str, Any], seed: int | None) -> VaicamConfig:
        unknown = sorted(set(options) - set(EPISODE_OPTIONS))
        if unknown:
            raise ConfigError(f"unknown reset option {unknown[0]!r}; valid options: "
                              f"{', '.join(EPISODE_OPTIONS)}")
        e = dict(options)
        rng = self.np_random
        if self.randomize:
            if "speed_mps" not in e:
                e["speed_mps"] = float(TEST_SPEEDS_MPS[int(rng.integers(len(TEST_SPEEDS_MPS)))])
            drawn = draw_test_force(rng)  # the test protocol's own force distribution
            for key in ("force_mean_n", "force_amp_n", "force_freq_hz", "force_phase_rad"):
                if key not in e:
                    e[key] = float(drawn[key])
        if "seed" not in e:
            e["seed"] = int(seed) if seed is not None else int(rng.integers(2**31 - 1))
        if self.max_line_s is not None:
            speed = e.get("speed_mps", self.base_cfg.episode.speed_mps)
            length = e.get("length_m", self.base_cfg.episode.length_m)
            if speed > 0:
                e["length_m"] = min(length, speed * self.max_line_s)
        cfg = override(self.base_cfg, "episode", controller="dfc", exploration_m=0.0, **e)
        if cfg.episode.speed_mps <= 0.0:
            raise ConfigError("ForceTracking-v0 runs lines: speed_mps must be > 0")
        return cfg

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.cfg = cfg = self._episode_cfg(dict(options or {}), seed)
        e = cfg.episode
        plant = self.plant
        self.dt = dt = plant.dt
        self.pos_ref = build_position_reference(cfg)
        self.f_ref_fn = SineForce(e.force_mean_n, e.force_amp_n, e.force_freq_hz,
                                  e.force_phase_rad)
        x0, y0 = self.pos_ref.start()
        z0 = cfg.plant.table_height_m + cfg.plant.tip_radius_m + cfg.dfc.approach_height_m
        q0, rot_des = start_configuration(plant, x0, y0, z0)
        plant.reset(q0, seed=e.seed)
        self.residual = ExternalResidual()
        self.ctrl = VaicamRobotController(cfg, optimizer=self.residual,
                                          layout=self.residual.layout,
                                          joint_damping_nmsprad=pm.JOINT_DAMPING,
                                          approach_timeout_s=approach_timeout_s(cfg))
        self.ctrl.reset(z0, rot_des=rot_des, q_posture=q0,
                        tau_start_nm=plant.data.qfrc_bias[:7])
        self.ctrl.clock.line_duration_s = self.pos_ref.duration_s
        self._tau0 = self.ctrl.safety.last_tau.copy()
        self.z0 = z0
        self._n_max = n_steps_upper_bound(cfg, self.pos_ref, dt)
        self._noise = plant.noise_block(self._n_max)
        self._lost = plant.lost_block(self._n_max)     # the fci plant's lost cycles
        self._pos_xy[:] = (x0, y0)
        self._vel_xy[:] = 0.0
        self._f_hold = self.f_ref_fn(0.0)
        self._k = 0
        self._r_prev = 0.0
        self.status = "running"       # until the episode ends: completed or a stop
        self._log = EpisodeLog(self._n_max, z0) if self.record else None
        self._n_logged = 0
        self._ready = True
        self._wall0 = time.perf_counter()
        end = self._sense()
        while end is None and (self._phase < self._act_phase or self.ctrl.stopped):
            self._control(0.0)
            end = self._advance()
        if end is not None:
            raise VaicamError(f"the episode ended ({self.status}) before the agent's first "
                              f"step (act_from={'line' if self._act_phase == LINE else 'contact'})")
        return self._observation(), self._info(0.0, 0.0)

    # ------------------------------------------------------------ one period
    @property
    def _phase(self) -> int:
        """The phase of this period (the controller's clock, :mod:`vaicam.control.phases`)."""
        return self.ctrl.clock.phase

    def _sense(self) -> str | None:
        """Sense step k and set its references from the phase; returns 'line_end' or None."""
        k = self._k
        if k >= self._n_max:
            return "line_end"
        self._t = t = k * self.dt
        st = self.plant.sense(self._noise[k])
        self._wrench[:] = st.wrench_on_env
        self._wrench[2] = -st.f_z_n  # the F/T model's noisy normal force, exactly
        event = self.ctrl.begin_period(t)
        if self.ctrl.stopped == "approach_timeout":
            raise ApproachTimeout()
        clock = self.ctrl.clock
        if event == FINISHED:
            return "line_end"
        ph = clock.phase
        if ph == LINE:
            self.pos_ref.eval(clock.line_s, self._pos_xy, self._vel_xy)
            self._f_ref = self.f_ref_fn(clock.line_s)
        else:
            self._f_ref = 0.0 if ph == STOP else self._f_hold
        return None

    def _control(self, residual_m: float) -> None:
        """Control and actuate step k with the given residual (and log it)."""
        st = self.plant.state
        self.residual.value = residual_m
        cmd = self.ctrl.step(self._t, st.tip_pos_m, st.tip_twist, self._wrench, self._f_ref,
                             self._pos_xy, self._vel_xy, tip_rot=st.tip_rot, q=st.q, qd=st.qd,
                             jac=st.jac, mass=st.mass_matrix, bias=st.bias_nm,
                             minv_jac_t=st.minv_jac_t)
        if cmd.stopped is not None and self.status == "running":
            self.status = f"{cmd.stopped}_stop"  # force_limit / workspace / sensor_fault
        self.plant.actuate(cmd.tau_nm, self._lost[self._k])
        if self.plant.aborted and self.status == "completed":
            self.status = "communication_constraints_violation"
        if self._log is not None:
            self._log.record(self._k, self._t, self.plant, true_tangential_speed(st), self._f_ref,
                             self.ctrl.cycle, self._phase, cmd.tau_nm)
            self._n_logged = self._k + 1

    def _advance(self) -> str | None:
        self._k += 1
        if self.plant.aborted:            # the robot stopped itself (fci): the episode ends
            return "stop"
        end = self._sense()
        if end is None and self._phase == STOP:
            return "stop"
        return end

    # ------------------------------------------------------------ gym API
    def step(self, action):
        if not self._ready:
            raise VaicamError("call reset() before step() (the episode has ended)")
        a = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        rho = self.cfg.optimizer.rho_m
        r = min(max(a, -rho), rho) if math.isfinite(a) else 0.0
        self._control(r)
        end = self._advance()
        terminated = end == "stop"
        truncated = end == "line_end"
        if (terminated or truncated) and self.status == "running":
            self.status = "completed"
        f_err = self._f_ref - self.plant.state.f_z_n
        reward_force = -abs(f_err)
        reward_omega = 0.0
        if self.regularize:
            o = self.cfg.optimizer
            reward_omega = -(o.alpha * r * r + o.beta * abs(r - self._r_prev))
        self._r_prev = r
        info = self._info(reward_force, reward_omega)
        if terminated or truncated:
            self._ready = False
            if self._log is not None:
                info["metrics"] = self.episode_metrics()
        return (self._observation(), reward_force + reward_omega, terminated, truncated, info)

    def _observation(self) -> np.ndarray:
        st, o = self.plant.state, self._obs
        tw = st.tip_twist
        o[0] = st.tip_pos_m[2]
        o[1] = tw[2]
        o[2] = math.hypot(tw[0], tw[1])
        o[3] = st.f_z_n
        o[4] = self._f_ref
        o[5] = self.ctrl.preview_x_f(st.f_z_n, self._f_ref)
        return o.copy()

    def _info(self, reward_force: float, reward_omega: float) -> dict[str, Any]:
        st, c = self.plant.state, self.ctrl.command
        return {"t_s": self._t, "phase": self._phase, "status": self.status,
                "f_ref_n": self._f_ref, "f_z_n": st.f_z_n, "f_z_true_n": st.f_z_true_n,
                "force_error_n": self._f_ref - st.f_z_n, "reward_force": reward_force,
                "reward_omega": reward_omega, "residual_m": c.residual_m, "x_f_m": c.x_f_m,
                "z_cmd_m": c.z_cmd_m, "tau_limit_hit": c.tau_limited,
                "seed": self.cfg.episode.seed, "speed_mps": self.cfg.episode.speed_mps}

    def episode_columns(self) -> dict[str, np.ndarray]:
        """The steps so far in the episode schema of run_episode (``record=True``)."""
        if self._log is None:
            raise VaicamError("episode_columns() needs ForceTrackingEnv(record=True)")
        return self._log.columns(self._n_logged)

    def episode_metrics(self) -> dict[str, Any]:
        """The metrics of run_episode for the steps so far (``record=True``)."""
        cols = self.episode_columns()
        tau = self._log.tau(self._n_logged)
        m = episode_metrics(cols, self.cfg, self.status, time.perf_counter() - self._wall0,
                            self.ctrl.safety, self.ctrl.force)
        m.update(supervisor_metrics(cols, self.cfg, tau, self._tau0, self.ctrl.safety,
                                    self.ctrl.force, None, self.dt))
        return m

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            from vaicam.ecosystem.render import OffscreenRenderer

            self._renderer = OffscreenRenderer(self.plant.model, self.height, self.width,
                                               self.camera, self.render_quality)
        return self._renderer.render(self.plant.data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
