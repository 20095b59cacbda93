"""The shipped Panda model against Franka's published numbers and an independent library."""

from importlib import metadata

import mujoco
import numpy as np
import pytest

from vaicam.config import PlantConfig
from vaicam.plant import panda_model as pm


@pytest.fixture(scope="module")
def arm():
    """The arm alone (no tool), to compare with example-robot-data's panda.urdf."""
    cfg = PlantConfig(tool_mass_kg=0.0)
    model = mujoco.MjModel.from_xml_string(pm.builtin_scene_xml(cfg))
    return model, mujoco.MjData(model)


def test_total_mass_is_the_published_one(arm):
    model, _ = arm
    arm_mass = sum(model.body_mass[model.body(f"link{i}").id] for i in range(8))
    # 16.692 kg: the identified link inertials (Franka / example-robot-data), links 0-7.
    assert arm_mass == pytest.approx(16.692, abs=1e-3)


def test_link_masses_match_example_robot_data():
    """Each link's mass against an independent source: example-robot-data's panda.urdf."""
    import xml.etree.ElementTree as ET

    model = mujoco.MjModel.from_xml_string(pm.builtin_scene_xml(PlantConfig(tool_mass_kg=0.0)))
    root = ET.fromstring(_panda_urdf_text())
    urdf = {link.get("name"): float(link.find("inertial/mass").get("value"))
            for link in root.findall("link") if link.find("inertial/mass") is not None}
    for i in range(8):
        assert model.body_mass[model.body(f"link{i}").id] == pytest.approx(
            urdf[f"panda_link{i}"], abs=1e-6), f"link{i}"


def test_home_pose_flange_position(arm):
    model, data = arm
    data.qpos[:] = pm.HOME_Q
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(data.site("ft_site").xpos, [0.554, 0.0, 0.625], atol=1e-3)
    # tool points straight down
    np.testing.assert_allclose(data.site("ft_site").xmat.reshape(3, 3)[:, 2], [0, 0, -1],
                               atol=1e-9)


def test_ready_pose_flange_position(arm):
    model, data = arm
    data.qpos[:] = [0, -np.pi / 4, 0, -3 * np.pi / 4, 0, np.pi / 2, np.pi / 4]
    mujoco.mj_kinematics(model, data)
    np.testing.assert_allclose(data.site("ft_site").xpos, [0.307, 0.0, 0.590], atol=1e-3)


def test_actuators_limits_and_joint_properties(arm):
    model, _ = arm
    np.testing.assert_allclose(model.actuator_ctrlrange[:, 1], [87] * 4 + [12] * 3)
    np.testing.assert_allclose(model.dof_armature, 0.1)
    np.testing.assert_allclose(model.dof_damping, 1.0)
    np.testing.assert_allclose(model.jnt_range, pm.JOINT_RANGE)


def test_only_tip_and_table_collide():
    model = mujoco.MjModel.from_xml_string(pm.builtin_scene_xml(PlantConfig()))
    colliding = {model.geom(i).name for i in range(model.ngeom)
                 if model.geom_contype[i] or model.geom_conaffinity[i]}
    assert colliding == {pm.TIP_GEOM, pm.TABLE_GEOM}


def test_tool_geometry_follows_config():
    cfg = PlantConfig(tip_radius_m=0.02, tool_length_m=0.15)
    model = mujoco.MjModel.from_xml_string(pm.builtin_scene_xml(cfg))
    data = mujoco.MjData(model)
    data.qpos[:] = pm.HOME_Q
    mujoco.mj_kinematics(model, data)
    assert model.geom(pm.TIP_GEOM).size[0] == pytest.approx(0.02)
    np.testing.assert_allclose(data.site(pm.TIP_SITE).xpos - data.site(pm.FT_SITE).xpos,
                               [0, 0, -0.15], atol=1e-9)


def _pinocchio_model():
    """Pinocchio on example-robot-data's panda.urdf (an independent dynamics computation)."""
    pin = pytest.importorskip("pinocchio", reason="pinocchio not installed (pip install "
                              "'vaicam[pin]' to compare with an independent dynamics library)")
    text = _panda_urdf_text()
    # The arm without the hand: cut the URDF before the hand is attached to the flange.
    cut = text.index('<joint name="panda_hand_joint"')
    return pin, pin.buildModelFromXML(text[:cut] + "</robot>\n")


def _panda_urdf_text() -> str:
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        pytest.skip("example-robot-data not installed (pip install 'vaicam[pin]')")
    urdf = [f for f in dist.files or [] if str(f).endswith("panda_description/urdf/panda.urdf")]
    if not urdf:
        pytest.skip("example-robot-data has no panda_description/urdf/panda.urdf")
    return open(urdf[0].locate()).read()


def test_mass_matrix_and_bias_match_pinocchio(arm):
    pin, pmodel = _pinocchio_model()
    model, data = arm
    pdata = pmodel.createData()
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.uniform(pm.JOINT_RANGE[:, 0] * 0.8, pm.JOINT_RANGE[:, 1] * 0.8)
        qd = rng.normal(0, 0.5, 7)
        assert pmodel.nq == 7
        qp, vp = q.copy(), qd.copy()
        data.qpos[:] = q
        data.qvel[:] = qd
        mujoco.mj_forward(model, data)
        m_mj = np.zeros((7, 7))
        mujoco.mj_fullM(model, data, m_mj)
        m_pin = pin.crba(pmodel, pdata, qp)[:7, :7]
        m_pin = np.triu(m_pin) + np.triu(m_pin, 1).T
        # MuJoCo adds the joint armature (0.1) on the diagonal; the URDF has none.
        # atol: the tool is a 0.1 g placeholder when tool_mass_kg = 0.
        np.testing.assert_allclose(m_mj - 0.1 * np.eye(7), m_pin, atol=1e-4)
        nle = pin.nonLinearEffects(pmodel, pdata, qp, vp)[:7]
        np.testing.assert_allclose(data.qfrc_bias[:7], nle, atol=1e-3)
