"""An episode as an MCAP file with ROS 2 messages (Foxglove, PlotJuggler, ros2 bag).

:func:`export_trace` converts ``episode.parquet`` (from ``vaicam simulate``)
into MCAP with the ``ros2`` profile, CDR-encoded messages and the ``ros2msg``
schema text embedded, so the file opens without a ROS installation:

==============================  ===============================  =====================================
topic                           type                             content
==============================  ===============================  =====================================
``/vaicam/wrench/measured``     ``geometry_msgs/msg/WrenchStamped``  measured normal force (F/T model)
``/vaicam/wrench/reference``    ``geometry_msgs/msg/WrenchStamped``  force reference
``/vaicam/tool/pose``           ``geometry_msgs/msg/PoseStamped``    tip-sphere centre + tool orientation
==============================  ===============================  =====================================

Conventions: frame ``world`` (z up, REP 103); the wrench is the one the tool
exerts on the table, so pressing with ``f_z_n`` newtons is ``force.z = -f_z_n``
(the episode stores only the normal component: force x/y and torque are 0).
The pose's orientation is the one the impedance controller holds (tool
pointing down, from the scene model); the episode does not log the measured
orientation. Stamps are episode time plus ``start_time_ns`` (default 0, i.e.
the episode starts at the epoch). The resolved config and the metrics are
stored as MCAP metadata records ``vaicam.config`` / ``vaicam.metrics``.

Needs the ``mcap`` extra (mcap, mcap-ros2-support).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from vaicam.errors import ConfigError, VaicamError
from vaicam.extras import require

TOPIC_WRENCH = "/vaicam/wrench/measured"
TOPIC_WRENCH_REF = "/vaicam/wrench/reference"
TOPIC_POSE = "/vaicam/tool/pose"
FRAME_ID = "world"

_SEP = "=" * 80
_HEADER = f"""{_SEP}
MSG: std_msgs/Header
# Standard metadata for higher-level stamped data types.
builtin_interfaces/Time stamp
string frame_id
{_SEP}
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

WRENCH_STAMPED_MSGDEF = f"""# A wrench with reference coordinate frame and timestamp
std_msgs/Header header
Wrench wrench
{_SEP}
MSG: geometry_msgs/Wrench
# This represents force in free space, separated into its linear and angular parts.
Vector3  force
Vector3  torque
{_SEP}
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
{_HEADER}"""

POSE_STAMPED_MSGDEF = f"""# A Pose with reference coordinate frame and timestamp
std_msgs/Header header
Pose pose
{_SEP}
MSG: geometry_msgs/Pose
# A representation of pose in free space, composed of position and orientation.
Point position
Quaternion orientation
{_SEP}
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
{_SEP}
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
{_HEADER}"""


def _tool_quaternion(cfg) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the tool orientation the controller holds (tip pointing down)."""
    import mujoco

    from vaicam.plant import panda_model as pm
    from vaicam.plant.plant import Plant

    _, rot = Plant(cfg.plant).tip_pose(pm.HOME_Q)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, rot.ravel())
    return float(q[1]), float(q[2]), float(q[3]), float(q[0])


def export_trace(episode_dir: str | Path, out_file: str | Path, rate_hz: float | None = None,
                 start_time_ns: int = 0) -> dict:
    """Write ``out_file`` (MCAP) from a saved episode.

    Args:
        episode_dir: folder from ``vaicam simulate`` (or its ``episode.parquet``).
        out_file: the ``.mcap`` to write (atomically).
        rate_hz: keep one sample per ``1 / rate_hz`` s (default: every 1 kHz step).
        start_time_ns: added to every stamp (e.g. a UNIX time for a wall-clock view).

    Returns:
        ``{"file", "messages": {topic: count}, "duration_s"}``.
    """
    require("mcap", "mcap", "MCAP export")
    require("mcap_ros2.writer", "mcap", "MCAP export")
    from mcap_ros2.writer import Writer

    from vaicam.config import to_dict
    from vaicam.ecosystem.render import load_episode

    cols, cfg, metrics = load_episode(episode_dir, ["t_s", "x_m", "y_m", "z_m", "f_z_n",
                                                     "f_ref_n"])
    t = cols["t_s"]
    if rate_hz is not None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ConfigError(f"rate_hz must be > 0, got {rate_hz}")
        keep = np.unique(np.searchsorted(t, np.arange(0.0, t[-1] + 1e-12, 1.0 / rate_hz)))
        keep = keep[keep < t.size]
    else:
        keep = np.arange(t.size)
    qx, qy, qz, qw = _tool_quaternion(cfg)
    out = Path(out_file)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial")
    counts = {TOPIC_WRENCH: 0, TOPIC_WRENCH_REF: 0, TOPIC_POSE: 0}
    zero = {"x": 0.0, "y": 0.0, "z": 0.0}
    try:
        with open(tmp, "wb") as fh:
            w = Writer(fh)
            s_wrench = w.register_msgdef("geometry_msgs/msg/WrenchStamped", WRENCH_STAMPED_MSGDEF)
            s_pose = w.register_msgdef("geometry_msgs/msg/PoseStamped", POSE_STAMPED_MSGDEF)
            raw = getattr(w, "_writer", None)  # the underlying mcap.writer.Writer
            if raw is not None and hasattr(raw, "add_metadata"):
                raw.add_metadata("vaicam.config", {"json": json.dumps(to_dict(cfg))})
                raw.add_metadata("vaicam.metrics", {"json": json.dumps(metrics)})
            x, y, z, f, fr = cols["x_m"], cols["y_m"], cols["z_m"], cols["f_z_n"], cols["f_ref_n"]
            for seq, k in enumerate(keep.tolist()):
                ns = int(start_time_ns) + int(round(t[k] * 1e9))
                header = {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000},
                          "frame_id": FRAME_ID}
                for topic, value in ((TOPIC_WRENCH, f[k]), (TOPIC_WRENCH_REF, fr[k])):
                    w.write_message(topic, s_wrench, {
                        "header": header,
                        "wrench": {"force": {"x": 0.0, "y": 0.0, "z": -float(value)},
                                   "torque": zero}}, log_time=ns, publish_time=ns, sequence=seq)
                w.write_message(TOPIC_POSE, s_pose, {
                    "header": header,
                    "pose": {"position": {"x": float(x[k]), "y": float(y[k]), "z": float(z[k])},
                             "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}},
                    log_time=ns, publish_time=ns, sequence=seq)
            counts = {topic: int(keep.size) for topic in counts}
            w.finish()
        os.replace(tmp, out)
    except OSError as exc:
        raise VaicamError(f"cannot write {out}: {exc.strerror or exc}") from None
    finally:
        if tmp.exists():
            tmp.unlink()
    return {"file": str(out), "messages": counts,
            "duration_s": float(t[keep[-1]] - t[keep[0]]) if keep.size else 0.0}
