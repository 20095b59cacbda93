"""The Franka Panda scene as MJCF: arm, stick tool with spherical tip, F/T site, table.

Kinematics and identified link inertials are Franka's published values
(``franka_description`` as repackaged in example-robot-data 6.0.0, ``panda.urdf``;
MuJoCo Menagerie's ``panda_nohand.xml`` carries the same numbers; see
docs/design.md section 3). Joint armature 0.1 kg m^2 and damping 1 Nm s/rad
follow Menagerie. Actuators are direct torque motors limited to 87 / 12 Nm.

Only the tip sphere and the table collide (every other geom is visual), so the
only contact in the scene is the one the experiment is about.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vaicam.config import PlantConfig
from vaicam.errors import ConfigError

# Joint origin (xyz, rpy) relative to the previous link frame, range [rad],
# torque limit [Nm], velocity limit [rad/s] (Franka datasheet).
_JOINTS = (
    ((0.0, 0.0, 0.333), (0.0, 0.0, 0.0), (-2.8973, 2.8973), 87.0, 2.175),
    ((0.0, 0.0, 0.0), (-math.pi / 2, 0.0, 0.0), (-1.7628, 1.7628), 87.0, 2.175),
    ((0.0, -0.316, 0.0), (math.pi / 2, 0.0, 0.0), (-2.8973, 2.8973), 87.0, 2.175),
    ((0.0825, 0.0, 0.0), (math.pi / 2, 0.0, 0.0), (-3.0718, -0.0698), 87.0, 2.175),
    ((-0.0825, 0.384, 0.0), (-math.pi / 2, 0.0, 0.0), (-2.8973, 2.8973), 12.0, 2.61),
    ((0.0, 0.0, 0.0), (math.pi / 2, 0.0, 0.0), (-0.0175, 3.7525), 12.0, 2.61),
    ((0.088, 0.0, 0.0), (math.pi / 2, 0.0, 0.0), (-2.8973, 2.8973), 12.0, 2.61),
)
_FLANGE_OFFSET_M = 0.107

# Identified inertials: mass [kg], CoM [m], (Ixx Iyy Izz Ixy Ixz Iyz) [kg m^2].
_INERTIALS = (
    (0.629769, (-0.041018, -0.00014, 0.049974),
     (0.00315, 0.00388, 0.004285, 8.2904e-07, 0.00015, 8.2299e-06)),
    (4.970684, (0.003875, 0.002081, -0.04762),
     (0.70337, 0.70661, 0.009117, -0.000139, 0.006772, 0.019169)),
    (0.646926, (-0.003141, -0.02872, 0.003495),
     (0.007962, 0.02811, 0.025995, -0.003925, 0.010254, 0.000704)),
    (3.228604, (0.027518, 0.039252, -0.066502),
     (0.037242, 0.036155, 0.01083, -0.004761, -0.011396, -0.012805)),
    (3.587895, (-0.05317, 0.104419, 0.027454),
     (0.025853, 0.019552, 0.028323, 0.007796, -0.001332, 0.008641)),
    (1.225946, (-0.011953, 0.041065, -0.038437),
     (0.035549, 0.029474, 0.008627, -0.002117, -0.004037, 0.000229)),
    (1.666555, (0.060149, -0.014117, -0.010517),
     (0.001964, 0.004354, 0.005433, 0.000109, -0.001158, 0.000341)),
    (0.735522, (0.010517, -0.004252, 0.061597),
     (0.012516, 0.010027, 0.004815, -0.000428, -0.001196, -0.000741)),
)
ARMATURE = 0.1  # kg m^2, as Menagerie's panda_nohand.xml
JOINT_DAMPING = 1.0  # Nm s/rad, as Menagerie

#: Pose that points the tool straight down (flange at (0.554, 0, 0.625) m).
HOME_Q = np.array([0.0, 0.0, 0.0, -math.pi / 2, 0.0, math.pi / 2, -math.pi / 4])
TAU_MAX_NM = np.array([j[3] for j in _JOINTS])
DQ_MAX_RADPS = np.array([j[4] for j in _JOINTS])
JOINT_RANGE = np.array([j[2] for j in _JOINTS])
ARM_MASS_KG = sum(i[0] for i in _INERTIALS)

# Names the rest of the package relies on.
TIP_SITE = "tip"
FT_SITE = "ft_site"
TIP_GEOM = "tip_sphere"
TABLE_GEOM = "table"
TOOL_BODY = "tool"


@dataclass(frozen=True)
class SceneNames:
    joints: tuple[str, ...] = tuple(f"joint{i}" for i in range(1, 8))
    actuators: tuple[str, ...] = tuple(f"motor{i}" for i in range(1, 8))


def _rpy_to_quat(r: float, p: float, y: float) -> tuple[float, float, float, float]:
    """URDF fixed-axis roll-pitch-yaw (R = Rz(y) Ry(p) Rx(r)) to a (w, x, y, z) quaternion."""
    cr, sr = math.cos(r / 2), math.sin(r / 2)
    cp, sp = math.cos(p / 2), math.sin(p / 2)
    cy, sy = math.cos(y / 2), math.sin(y / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _v(values) -> str:
    return " ".join(f"{v:.10g}" for v in values)


def _inertial(i: int) -> str:
    mass, com, full = _INERTIALS[i]
    return f'<inertial pos="{_v(com)}" mass="{mass:.10g}" fullinertia="{_v(full)}"/>'


def _tool_xml(cfg: PlantConfig, contact_attrs: str) -> str:
    """Stick + spherical tip rigidly mounted on the flange; the F/T site is the flange."""
    L, r = cfg.tool_length_m, cfg.tip_radius_m
    # Tool mass split: the stick is a thin aluminium rod, the tip a small sphere;
    # one inertial at the tool's middle keeps the model simple and exact enough.
    m = max(cfg.tool_mass_kg, 1e-4)
    izz = 0.5 * m * 0.01**2
    ixx = m * L**2 / 12.0
    return f"""
        <body name="{TOOL_BODY}" pos="0 0 {_FLANGE_OFFSET_M}">
          <inertial pos="0 0 {L / 2:.6g}" mass="{m:.6g}" diaginertia="{ixx:.6g} {ixx:.6g} {izz:.6g}"/>
          <site name="{FT_SITE}" pos="0 0 0" size="0.01" rgba="1 0.5 0 1"/>
          <geom name="ft_sensor_vis" type="cylinder" size="0.035 0.01" pos="0 0 0.01"
                rgba="0.2 0.2 0.2 1" contype="0" conaffinity="0" group="1"/>
          <geom name="stick" type="capsule" fromto="0 0 0.02 0 0 {L - r:.6g}" size="0.008"
                rgba="0.7 0.7 0.75 1" contype="0" conaffinity="0" group="1"/>
          <geom name="{TIP_GEOM}" type="sphere" size="{r:.6g}" pos="0 0 {L:.6g}"
                rgba="0.9 0.2 0.2 1" contype="1" conaffinity="1" {contact_attrs}/>
          <site name="{TIP_SITE}" pos="0 0 {L:.6g}" size="0.005"/>
        </body>"""


def contact_attributes(cfg: PlantConfig) -> str:
    """MJCF attributes of the tip-table contact.

    The default model is a *frictionless* normal contact (condim 1) whose
    tangential force is added explicitly (``vaicam.plant.contact``). See that
    module for why: MuJoCo's native frictional soft contact trades normal force
    for friction while sliding (docs/design.md section 5), which shows up as 110-180 Hz
    normal-force chatter and contact loss under impedance control.
    """
    solref = f'solref="{cfg.contact_timeconst_s:.6g} {cfg.contact_dampratio:.6g}"'
    solimp = 'solimp="0.95 0.99 0.001 0.5 2"'
    if cfg.contact_model == "native":
        return f'condim="3" friction="{cfg.friction_mu:.6g} 0.005 0.0001" {solref} {solimp}'
    return f'condim="1" {solref} {solimp}'


def builtin_scene_xml(cfg: PlantConfig) -> str:
    """The whole scene (Panda + tool + table) as an MJCF string."""
    contact = contact_attributes(cfg)
    colors = ("1 1 1 1", "0.95 0.95 0.95 1")
    bodies = ""
    for i in range(7, 0, -1):  # build inside-out: link7 contains the tool
        pos, rpy, rng, _, _ = _JOINTS[i - 1]
        child = _tool_xml(cfg, contact) if i == 7 else bodies
        nxt = _JOINTS[i][0] if i < 7 else (0.0, 0.0, _FLANGE_OFFSET_M)
        if np.linalg.norm(nxt) > 1e-3:
            shape = f'type="capsule" fromto="0 0 0 {_v(nxt)}" size="0.045"'
        else:
            shape = 'type="sphere" size="0.06"'
        bodies = f"""
      <body name="link{i}" pos="{_v(pos)}" quat="{_v(_rpy_to_quat(*rpy))}">
        {_inertial(i)}
        <joint name="joint{i}" axis="0 0 1" range="{_v(rng)}"/>
        <geom {shape} rgba="{colors[i % 2]}" contype="0" conaffinity="0" group="1"/>
        {child}
      </body>"""
    motors = "\n".join(
        f'    <motor name="motor{i + 1}" joint="joint{i + 1}" ctrlrange="{-j[3]} {j[3]}"/>'
        for i, j in enumerate(_JOINTS))
    sensors = (f'    <force name="ft_force" site="{FT_SITE}"/>\n'
               f'    <torque name="ft_torque" site="{FT_SITE}"/>')
    th = cfg.table_height_m
    return f"""<mujoco model="vaicam_panda_table">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep_s:.6g}" integrator="implicitfast" gravity="0 0 -9.81"/>
  <default>
    <joint armature="{ARMATURE}" damping="{JOINT_DAMPING}"/>
  </default>
  <visual><global offwidth="1280" offheight="720"/></visual>
  <asset>
    <texture name="wood" type="2d" builtin="checker" rgb1="0.55 0.4 0.25" rgb2="0.5 0.36 0.22"
             width="64" height="64"/>
    <material name="wood" texture="wood" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.5 -1 2" dir="-0.2 0.5 -1"/>
    <geom name="floor" type="plane" size="2 2 0.01" pos="0 0 -0.4" rgba="0.3 0.3 0.35 1"
          contype="0" conaffinity="0"/>
    <geom name="{TABLE_GEOM}" type="box" size="0.25 0.8 0.02" pos="{cfg.table_x_m:.6g} 0 {th - 0.02:.6g}"
          material="wood" contype="1" conaffinity="1" {contact}/>
    <camera name="side" pos="1.6 -1.2 0.9" xyaxes="0.6 0.8 0 -0.3 0.22 0.93"/>
    <body name="link0">
      {_inertial(0)}
      <geom type="cylinder" size="0.06 0.05" pos="0 0 0.05" rgba="0.9 0.9 0.9 1"
            contype="0" conaffinity="0" group="1"/>
      {bodies}
    </body>
  </worldbody>
  <actuator>
{motors}
  </actuator>
  <sensor>
{sensors}
  </sensor>
</mujoco>
"""


def menagerie_scene_xml(cfg: PlantConfig) -> str:
    """Menagerie's ``panda_nohand.xml`` with our tool, table and torque motors added."""
    import mujoco

    root = Path(cfg.menagerie_path).expanduser()
    xml = root / "franka_emika_panda" / "panda_nohand.xml"
    if not xml.is_file():
        raise ConfigError(
            f"plant.menagerie_path: {xml} not found; point it at a mujoco_menagerie checkout "
            "or use plant.robot_model = 'builtin'")
    spec = mujoco.MjSpec.from_file(str(xml))
    for act in list(spec.actuators):
        spec.delete(act)
    for i, j in enumerate(_JOINTS):
        a = spec.add_actuator(name=f"motor{i + 1}", target=f"joint{i + 1}")
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        a.ctrlrange = [-j[3], j[3]]
        a.ctrllimited = 1
    own = mujoco.MjSpec.from_string(builtin_scene_xml(cfg))
    spec.option.timestep = cfg.timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINTEGRATOR_IMPLICITFAST
    # Disable every collision of the Menagerie arm: only tip and table touch.
    for g in spec.geoms:
        g.contype = 0
        g.conaffinity = 0
    frame = spec.body("link7").add_frame()
    frame.attach_body(own.body(TOOL_BODY), "", "")
    table = own.geom(TABLE_GEOM)
    spec.worldbody.add_geom(name=TABLE_GEOM, type=table.type, size=table.size, pos=table.pos,
                            contype=1, conaffinity=1, condim=table.condim,
                            solref=table.solref, solimp=table.solimp, friction=table.friction)
    for s in own.sensors:
        spec.add_sensor(name=s.name, type=s.type, objtype=s.objtype, objname=s.objname)
    return spec.to_xml()


def scene_xml(cfg: PlantConfig) -> str:
    if cfg.robot_model == "menagerie":
        return menagerie_scene_xml(cfg)
    return builtin_scene_xml(cfg)
