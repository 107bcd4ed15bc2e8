"""ROS 2 interop without ROS: message definitions, stamps, REP-103 frames, and the export of estimates.

ROS (REP-103, REP-145) expresses body data in FLU (x forward, y left, z up) and world data in ENU; an
``sensor_msgs/Imu`` accelerometer reads about +9.81 m/s^2 on z at rest, level (specific force, z up) and
its orientation is the IMU frame relative to an ENU world. fusionkit is NED/FRD inside; the changes of
frame are the fixed rotations of :mod:`fusionkit.frames`.

Messages are CDR-encoded and decoded by mcap-ros2-support from the ros2msg definitions below (the
concatenated form that rosbag2 writes into MCAP schemas), so no ROS installation is needed. ``mcap`` and
``mcap_ros2`` are imported by the functions that read or write a file.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from . import frames
from .errors import FusionkitError, UsageError

# the message definitions (fields only; constants and comments left out, they do not change the wire format)
_DEFS = {
    "builtin_interfaces/Time": "int32 sec\nuint32 nanosec",
    "std_msgs/Header": "builtin_interfaces/Time stamp\nstring frame_id",
    "geometry_msgs/Vector3": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/Quaternion": "float64 x\nfloat64 y\nfloat64 z\nfloat64 w",
    "geometry_msgs/Pose": "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation",
    "geometry_msgs/PoseWithCovariance": "geometry_msgs/Pose pose\nfloat64[36] covariance",
    "geometry_msgs/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular",
    "geometry_msgs/TwistWithCovariance": "geometry_msgs/Twist twist\nfloat64[36] covariance",
    "geometry_msgs/TwistStamped": "std_msgs/Header header\ngeometry_msgs/Twist twist",
    "geometry_msgs/QuaternionStamped": "std_msgs/Header header\ngeometry_msgs/Quaternion quaternion",
    "nav_msgs/Odometry": "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
    "geometry_msgs/TwistWithCovariance twist",
    "sensor_msgs/Imu": "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\n"
    "float64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\n"
    "float64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\n"
    "float64[9] linear_acceleration_covariance",
    "sensor_msgs/MagneticField": "std_msgs/Header header\ngeometry_msgs/Vector3 magnetic_field\n"
    "float64[9] magnetic_field_covariance",
    "sensor_msgs/NavSatStatus": "int8 status\nuint16 service",
    "sensor_msgs/NavSatFix": "std_msgs/Header header\nsensor_msgs/NavSatStatus status\nfloat64 latitude\n"
    "float64 longitude\nfloat64 altitude\nfloat64[9] position_covariance\n"
    "uint8 position_covariance_type",
}
_SEPARATOR = "=" * 80


def schema_name(short: str) -> str:
    """``sensor_msgs/Imu`` as rosbag2 names its schema: ``sensor_msgs/msg/Imu``."""
    pkg, name = short.split("/")
    return f"{pkg}/msg/{name}"


def short_name(schema: str) -> str:
    """``sensor_msgs/msg/Imu`` (or ``sensor_msgs/Imu``) as ``sensor_msgs/Imu``."""
    parts = schema.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) >= 2 else schema


def msgdef(short: str) -> str:
    """The full ros2msg text of a message type: its fields, then each nested type once (``MSG:`` blocks)."""
    order: list[str] = []

    def visit(t: str) -> None:
        for line in _DEFS[t].splitlines():
            ftype = line.split()[0].split("[")[0]
            if "/" in ftype and ftype not in order:
                order.append(ftype)
                visit(ftype)

    visit(short)
    return "\n".join([_DEFS[short], *(f"{_SEPARATOR}\nMSG: {t}\n{_DEFS[t]}" for t in order)]) + "\n"


def stamp_ns(stamp: Any) -> int:
    """A ``builtin_interfaces/Time`` as integer ns since 1970."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> dict[str, int]:
    """Integer ns since 1970 as a ``builtin_interfaces/Time`` (``sec``, ``nanosec`` in [0, 1e9))."""
    sec, nsec = divmod(int(ns), 1_000_000_000)
    if not -(2**31) <= sec < 2**31:
        raise FusionkitError(f"time {ns} ns is outside what a ROS 2 stamp holds (int32 seconds since 1970)")
    return {"sec": sec, "nanosec": nsec}


# ---------------------------------------------------------------------------------------------------
# frames: ROS xyzw quaternions of FLU relative to ENU <-> fusionkit wxyz of FRD relative to NED


def ros_quat_to_ned_frd(
    xyzw: np.ndarray, nav_to_ned: np.ndarray = frames.ENU_TO_NED, body_to_frd: np.ndarray = frames.FLU_TO_FRD
) -> np.ndarray:
    """ROS orientations (n, 4) as x, y, z, w of a body frame relative to a world frame, as FRD relative to NED."""
    q = np.asarray(xyzw, float).reshape(-1, 4)
    return frames.convert_attitude(q[:, [3, 0, 1, 2]], nav_to_ned, body_to_frd)


def ned_frd_to_ros_quat(wxyz: np.ndarray) -> np.ndarray:
    """fusionkit attitudes (n, 4; FRD relative to NED, scalar first) as ROS x, y, z, w of FLU relative to ENU."""
    q = frames.convert_attitude(np.asarray(wxyz, float).reshape(-1, 4), frames.NED_TO_ENU, frames.FRD_TO_FLU)
    return q[:, [1, 2, 3, 0]]


def rotate_covariance(m: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Covariances (..., 3, 3) of vectors ``v`` as those of ``m v``: ``m C m^T``."""
    return np.einsum("ij,...jk,lk->...il", m, cov, m)


# ---------------------------------------------------------------------------------------------------
# export: a run log's attitudes as geometry_msgs/QuaternionStamped

EXPORT_FRAME_ID = "map"
"""Default ``header.frame_id`` of the exported orientations: the world frame, ENU as REP-103/REP-105 define ``map``.

Each QuaternionStamped is the body (``base_link``, FLU) relative to that frame, x, y, z, w."""


def export_ros2(
    log: str | Path, output: str | Path, frame_id: str = EXPORT_FRAME_ID, topics: list[str] | None = None
) -> dict[str, int]:
    """Write every attitude stream of a run log (or the chosen topics) into a ROS 2 MCAP bag.

    Each fusionkit topic ``/<node>/<port>`` becomes the same topic of ``geometry_msgs/msg/QuaternionStamped``,
    FLU body relative to the ENU world ``frame_id``. Header stamp and log time are the log's time origin
    plus the record's time (the origin where the log states one, else 1970-01-01). Returns messages per topic.
    """
    from mcap_ros2.writer import Writer

    from .mcaplog import log_info, read_metadata, read_streams

    log = Path(log)
    if not log.exists():
        raise UsageError(f"log export: {str(log)!r} does not exist")
    kinds = {r["topic"]: r["type"] for r in log_info(log)}
    attitude_topics = sorted(t for t, k in kinds.items() if k == "attitude")
    chosen = list(topics) if topics else attitude_topics
    wrong = [t for t in chosen if kinds.get(t) != "attitude"]
    if wrong:
        raise UsageError(
            f"log export --ros2: {', '.join(wrong)} in {log} carry no attitude records; "
            f"attitude topics there: {', '.join(attitude_topics) or 'none'}"
        )
    if not chosen:
        raise UsageError(f"log export --ros2: {log} has no attitude stream to export")
    origin = read_metadata(log).get("log", {}).get("time_origin", {}).get("unix_ns", 0)
    streams = read_streams(log, chosen)
    counts = {}
    output = Path(output)
    with open(output, "wb") as fh:
        w = Writer(fh)
        schema = w.register_msgdef(
            schema_name("geometry_msgs/QuaternionStamped"), msgdef("geometry_msgs/QuaternionStamped")
        )
        for topic in chosen:
            ch = streams[topic]
            q = ch.cols("qw", "qx", "qy", "qz")
            ok = np.all(np.isfinite(q), axis=1)
            ros_q = ned_frd_to_ros_quat(q[ok])
            for t, (x, y, z, qw) in zip(ch.t[ok], ros_q):
                ns = int(origin) + _seconds_to_ns(t)
                w.write_message(
                    topic,
                    schema,
                    {
                        "header": {"stamp": ns_to_stamp(ns), "frame_id": frame_id},
                        "quaternion": {"x": x, "y": y, "z": z, "w": qw},
                    },
                    log_time=max(ns, 0),
                    publish_time=max(ns, 0),
                )
            counts[topic] = int(ok.sum())
        w.add_metadata(
            "fusionkit.ros2_export",
            {
                "source_log": str(log),
                "frame_id": frame_id,
                "convention": f"QuaternionStamped: base_link (FLU) relative to {frame_id} (ENU), x y z w; REP-103",
            },
        )
        w.finish()
    return counts


def _seconds_to_ns(t: float) -> int:
    whole = math.floor(t)
    return int(whole) * 1_000_000_000 + round((t - whole) * 1e9)
