"""Controller API for a real robot: replay of simulated runs, torques without MuJoCo, stops.

(The closed-loop torque path is also checked bit for bit against run_episode by
tests/test_ecosystem_gym_env.py, whose env drives the plant through this API.)
"""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import train_tiny_dma

from vaicam import cli
from vaicam.config import to_dict
from vaicam.control.robot import ExternalResidual, VaicamRobotController

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "replay_through_controller_api.py"
SHORT = ["--speed", "0.2", "--length", "0.15", "--force-mean", "10", "--force-amp", "3",
         "--force-freq", "0.5", "--seed", "3", "--no-progress"]


def _example():
    spec = importlib.util.spec_from_file_location("replay_example", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def short_config(tmp_path_factory):
    path = tmp_path_factory.mktemp("cfg") / "config.json"
    path.write_text(json.dumps({"dfc": {"settle_s": 0.5}}))
    return path


@pytest.fixture(scope="module")
def dfc_run(tmp_path_factory, short_config):
    out = tmp_path_factory.mktemp("dfc_run")
    assert cli.main(["simulate", "--controller", "dfc", *SHORT, "--config", str(short_config),
                     "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def dma_model(tmp_path_factory):
    return train_tiny_dma(tmp_path_factory.mktemp("dma"))


def test_replay_dfc_run_reproduces_the_commanded_setpoints(dfc_run):
    res = _example().replay(dfc_run)
    assert res["controller"] == "dfc" and res["steps"] > 1000
    assert res["identical"], res["max_abs_diff_m"]
    assert res["stopped"] is None


def test_replay_script_exit_status(dfc_run):
    out = subprocess.run([sys.executable, str(EXAMPLE), str(dfc_run), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["identical"] and summary["max_abs_diff_m"] == 0.0


def test_replay_vaicam_run_with_the_optimizer(tmp_path, dma_model):
    # The 2-epoch test model is weak: no regularisation (so that it picks residuals
    # other than 0) and relaxed model-trust checks (so that they are applied).
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"dfc": {"settle_s": 0.5}, "optimizer": {"alpha": 0.0,
                                  "beta": 0.0}, "safety": {"supervisor": {
                                      "spread_max_n": 1000.0, "zscore_max": 1000.0}}}))
    out = tmp_path / "vaicam_run"
    assert cli.main(["simulate", "--controller", "vaicam", "--model", str(dma_model), *SHORT,
                     "--config", str(config), "--out", str(out)]) == 0
    res = _example().replay(out, dma_model)
    assert res["controller"] == "vaicam"
    assert res["identical"], res["max_abs_diff_m"]
    # The residual optimizer really acted.
    from vaicam.data.episodes import read_episode

    ep = read_episode(out / "episode.parquet", ["residual_m"])
    assert np.count_nonzero(ep["residual_m"]) > 100


def test_joint_torques_without_mujoco():
    """The robot path runs with MuJoCo unavailable (numpy fallback of vaicam.control.linalg)."""
    code = r"""
import sys
class _Block:
    def find_spec(self, name, path=None, target=None):
        if name == "mujoco" or name.startswith("mujoco."):
            raise ImportError("mujoco blocked for this test")
sys.meta_path.insert(0, _Block())
import numpy as np
from vaicam.control.robot import VaicamRobotController
rng = np.random.default_rng(0)
a = rng.normal(size=(7, 7))
mass = a @ a.T + 7 * np.eye(7)
jac = rng.normal(size=(6, 7))
api = VaicamRobotController()
api.reset(0.12, tau_start_nm=np.zeros(7))
pos = np.array([0.45, 0.0, 0.12])
for k in range(5):
    cmd = api.step(k * 1e-3, pos, np.zeros(6), np.zeros(6), 12.0, pos[:2], tip_rot=np.eye(3),
                   q=np.zeros(7), qd=np.zeros(7), jac=jac, mass=mass, bias=np.ones(7))
assert cmd.tau_nm is not None and np.all(np.isfinite(cmd.tau_nm))
assert cmd.z_cmd_m < 0.12  # approaching
assert "mujoco" not in sys.modules
print("ok")
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"


#: Cycles of the free-space tare at the start of every approach (safety.supervisor.tare_s).
TARE = 100


def _approach(api, pos, sign=1.0):
    """Feed ``TARE`` free-space cycles (the tare) then 40 cycles of ~5 N (contact)."""
    w = np.zeros(6)
    for k in range(TARE + 40):  # then > contact_confirm_s above the threshold: contact mode
        # noisy-looking, so the supervisor never sees stale
        w[2] = -sign * ((5.0 if k >= TARE else 0.0) + 0.01 * (k % 3))
        api.step(k * 1e-3, pos, np.zeros(6), w, 5.0, pos[:2])


def _contact_controller(cfg=None, **kw):
    api = VaicamRobotController(cfg, **kw)
    api.reset(0.116)
    pos = np.array([0.45, 0.0, 0.114])
    _approach(api, pos)
    assert api.in_contact
    return api, pos


def test_force_limit_latches_a_retreat():
    api, pos = _contact_controller()
    cfg = api.cfg
    w = np.zeros(6)
    for k in range(60):  # ramp the reading past the force limit, within the jump bound
        w[2] = -(5.0 + 1.5 * k)
        cmd = api.step((TARE + 40 + k) * 1e-3, pos, np.zeros(6), w, 5.0, pos[:2])
        if cmd.stopped:
            break
    assert cmd.stopped == "force_limit"
    assert cmd.z_cmd_m == pytest.approx(pos[2] + cfg.safety.retract_m)
    z_hold = cmd.z_cmd_m
    cmd = api.step(1.0, pos, np.zeros(6), np.zeros(6), 30.0, np.array([0.6, 0.2]))
    assert cmd.stopped == "force_limit" and cmd.z_cmd_m == z_hold  # refs ignored once stopped
    assert cmd.pos_des_m[0] == pos[0]
    api.reset(0.116)
    assert api.stopped is None


def test_wrench_sign_and_external_residual():
    a, pos = _contact_controller()
    b = VaicamRobotController(wrench_sign=-1)
    b.reset(0.116)
    _approach(b, pos, sign=-1.0)  # the external wrench on the robot: +z
    t = (TARE + 40) * 1e-3
    wa = np.array([0, 0, -6.0, 0, 0, 0])
    ca = a.step(t, pos, np.zeros(6), wa, 8.0, pos[:2]).z_cmd_m
    cb = b.step(t, pos, np.zeros(6), -wa, 8.0, pos[:2]).z_cmd_m
    assert ca == cb
    ext = ExternalResidual()
    c, pos = _contact_controller(optimizer=ext)
    ext.value = 0.002
    # the supervisor hands the residual in at its rate after contact (w: 0 -> 1 in
    # safety.supervisor.handover_s): the residual's step is at most rho dt / handover_s
    step = c.cfg.optimizer.rho_m * c.dt / c.cfg.safety.supervisor.handover_s
    w_prev = c.force.supervisor.weight           # rising since contact (ext.value was 0)
    assert 0.0 < w_prev < 1.0
    r_prev = None
    k = 0
    while c.force.supervisor.weight < 1.0:
        f = 6.0 + 1e-3 * (k % 3)                 # a live sensor's reading (never stale)
        x_f = c.preview_x_f(f, 8.0)
        cmd = c.step(t, pos, np.zeros(6), np.array([0, 0, -f, 0, 0, 0]), 8.0, pos[:2])
        k += 1
        w = c.force.supervisor.weight
        assert w > w_prev and cmd.residual_m == pytest.approx(w * 0.002, abs=1e-18)
        assert cmd.z_cmd_m == x_f + cmd.residual_m
        if r_prev is not None:
            assert 0.0 < cmd.residual_m - r_prev <= step + 1e-18
        r_prev, w_prev = cmd.residual_m, w
        t += 0.001
    x_f = c.preview_x_f(6.0, 8.0)
    cmd = c.step(t, pos, np.zeros(6), wa, 8.0, pos[:2])
    assert cmd.x_f_m == x_f  # the preview is exactly the DFC output of the step
    assert cmd.residual_m == 0.002 and cmd.z_cmd_m == x_f + 0.002
    ext.value = 1.0  # beyond rho: the controller falls back to the DFC setpoint
    cmd = c.step(t + 0.001, pos, np.zeros(6), wa, 8.0, pos[:2])
    assert cmd.fallback and cmd.residual_m == 0.0


def test_from_model_uses_the_residual_optimizer(dma_model):
    api = VaicamRobotController.from_model(dma_model)
    from vaicam.control.optimizer import ResidualOptimizer

    assert isinstance(api.optimizer, ResidualOptimizer)
    assert api.force.layout.name == "dma"
    assert to_dict(api.cfg)["episode"]["controller"] == "vaicam"


def test_the_robot_side_controller_allocates_nothing_per_cycle():
    """A real robot's 1 kHz loop calls step() for hours: the Python heap must not grow."""
    import tracemalloc

    from vaicam.config import default_config
    from vaicam.control.robot import VaicamRobotController

    ctrl = VaicamRobotController(default_config())
    ctrl.reset(0.12)
    pos, tw, w = np.array([0.45, 0.0, 0.115]), np.zeros(6), np.zeros(6)
    rot, q, qd = np.eye(3), np.zeros(7), np.zeros(7)
    jac = np.random.default_rng(0).standard_normal((6, 7))
    mass, bias, xy = 2.0 * np.eye(7), np.zeros(7), np.array([0.45, 0.0])

    def run(a, b):
        for k in range(a, b):
            w[2] = -(12.0 + 1e-3 * (k % 13)) if k > 300 else -1e-3 * (k % 7)
            ctrl.step(k * 1e-3, pos, tw, w, 12.0, xy, tip_rot=rot, q=q, qd=qd, jac=jac,
                      mass=mass, bias=bias)

    run(0, 1000)
    assert ctrl.in_contact
    tracemalloc.start()
    try:
        run(1000, 3000)
        first, _ = tracemalloc.get_traced_memory()
        run(3000, 7000)
        second, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert second - first < 512, f"{second - first} B more after 4000 cycles"
