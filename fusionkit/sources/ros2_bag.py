"""`ros2`: sensor streams from a ROS 2 bag in MCAP (rosbag2's MCAP storage), decoded without ROS.

Topics (``topics`` param; each kind by default the bag's only topic of its message type):

- ``imu``: ``sensor_msgs/Imu`` -> ``gyro`` (rad/s), ``accel`` (specific force, m/s^2) and, when its
  ``orientation_covariance[0]`` is not -1 (REP: "orientation not provided"), ``reference`` (the IMU's own
  orientation estimate, e.g. to evaluate against).
- ``mag``: ``sensor_msgs/MagneticField`` -> ``mag`` (tesla in the bag, uT out).
- ``velocity``: ``geometry_msgs/TwistStamped`` (``twist.linear`` in the ENU world frame, as GPS drivers
  publish it) or ``nav_msgs/Odometry`` (``twist`` in the body frame ``child_frame_id``, turned into the
  world by the message's own ``pose.orientation``) -> ``gps`` (course over ground, speed, NED velocity).
- ``fix``: ``sensor_msgs/NavSatFix`` -> ``fix`` (latitude and longitude in rad, altitude m, status), and the
  validity of each ``gps`` record: valid while the latest fix at or before it has ``status >= 0`` (a fix).

Frames (REP-103, REP-145): body data in FLU, the world in ENU (``body_frame`` / ``nav_frame`` for bags that
break the convention), converted into FRD / NED as every source does (:mod:`fusionkit.frames`).

Time: each record's time is its ``header.stamp`` (not the bag's receive time), minus the first stamp of the
chosen topics, so streams start at 0 s; that first stamp is the recording's absolute time origin
(:meth:`time_origin`, and ``time_origin_unix_ns`` in the node's metadata).

Covariances: each stream's covariance (REP: row-major 3x3 about x, y, z of the message's frame) is converted
like its vectors (``M C M^T``, tesla^2 -> uT^2) and reported in :meth:`state_metadata` under
``covariance``: per stream, the median matrix over the messages, ``sigma`` (square roots of its diagonal),
whether it varied, and, for gyro and accelerometer, ``noise_density`` (sigma / sqrt(rate / 2), the unit
of the estimators' ``gyro_noise`` / ``accel_noise`` params). A stream whose covariance is -1 in element
0 ("not provided") or all zeros ("unknown", sensor_msgs' comment) is reported as ``provided: false``.
Estimators are not tuned from it automatically: their noise params stay the config's choice.

The whole bag is decoded when the node is built (messages are decoded one by one by mcap-ros2-support).
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from .. import frames, ros2
from ..errors import ConfigError, Location
from ..node import NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GYRO, MAG, Chunk, Field, RecordType
from ..timebase import TimeOrigin
from ._recorded import DURATION_PARAM, POLICY_PARAM, RecordedSource, gps_chunk, require_file, resolve_path

FIX = RecordType(
    "navsat_fix",
    tuple(Field(*f) for f in (
        ("lat", "rad", "latitude, WGS 84"), ("lon", "rad", "longitude, WGS 84"),
        ("alt", "m", "altitude above the WGS 84 ellipsoid"),
        ("status", "", "sensor_msgs/NavSatStatus: -1 no fix, 0 fix, 1 SBAS, 2 GBAS"),
        ("sigma_h", "m", "1-sigma horizontal position (sqrt of the mean of the east and north variances); "
                         "NaN when unknown"),
        ("sigma_v", "m", "1-sigma vertical position; NaN when unknown"))),
    frame="WGS 84",
    doc="A GNSS position fix (sensor_msgs/NavSatFix).",
)

KINDS = {
    "imu": ("sensor_msgs/Imu",),
    "mag": ("sensor_msgs/MagneticField",),
    "velocity": ("geometry_msgs/TwistStamped", "nav_msgs/Odometry"),
    "fix": ("sensor_msgs/NavSatFix",),
}
MAG_T_TO_UT = 1e6


class Ros2BagSource(RecordedSource):
    """IMU, magnetometer, velocity and GNSS fix streams of a ROS 2 MCAP bag, in NED/FRD and canonical units."""

    name = "ros2"
    summary = "A ROS 2 bag (MCAP): sensor_msgs Imu, MagneticField, NavSatFix, TwistStamped/Odometry velocity."
    params = (
        Param("path", "path", doc="the bag's .mcap file"),
        Param("topics", "mapping", {},
              doc="topic of each kind: imu (sensor_msgs/Imu), mag (sensor_msgs/MagneticField), velocity "
                  "(geometry_msgs/TwistStamped or nav_msgs/Odometry), fix (sensor_msgs/NavSatFix); a kind not "
                  "given takes the bag's only topic of its type (an error lists them when there are several), "
                  "or is left out when there is none; null leaves it out"),
        Param("body_frame", "str", "FLU", doc="the body axes of the bag's data (REP-103: FLU)"),
        Param("nav_frame", "str", "ENU", choices=frames.NAV_FRAMES, doc="the bag's world frame (REP-103: ENU)"),
        POLICY_PARAM,
        DURATION_PARAM,
    )
    outputs = (
        Port("gyro", "gyro", required=False, doc="angular rate, rad/s, body FRD"),
        Port("accel", "accel", required=False, doc="specific force, m/s^2, body FRD"),
        Port("mag", "mag", required=False, doc="magnetic flux density, uT, body FRD"),
        Port("reference", "attitude", required=False,
             doc="the IMU message's own orientation, body FRD relative to NED (when the bag provides it)"),
        Port("gps", "gps", required=False, doc="velocity, NED, m/s, with course and speed"),
        Port("fix", "navsat_fix", required=False, doc="GNSS position fix"),
    )
    record_types = (FIX,)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.path = require_file(resolve_path(self.p["path"], ctx), "ROS 2 bag")
        try:
            self.m_body = frames.body_axes_to_frd(self.p["body_frame"])
        except frames.FrameError as e:
            raise ConfigError(str(e), Location(str(self.path)), ctx.name, "params.body_frame") from None
        self.c_nav = frames.nav_to_ned_matrix(self.p["nav_frame"])
        channels = self._channels()
        self.topics = self._choose(channels)
        msgs = self._decode(set(self.topics.values()))
        stamps = [ros2.stamp_ns(m.header.stamp) for lst in msgs.values() for m in lst]
        if not stamps:
            raise ConfigError(f"the chosen topics {self.topics} hold no message", Location(str(self.path)),
                              ctx.name, "params.topics")
        self.origin_ns = min(stamps)
        self.frame_ids: dict[str, list[str]] = {}
        self.covariance: dict[str, Any] = {}
        streams: dict[str, Chunk] = {}
        kinds = {k: channels[t] for k, t in self.topics.items()}
        if "imu" in self.topics:
            streams.update(self._imu(msgs[self.topics["imu"]]))
        if "mag" in self.topics:
            streams.update(self._mag(msgs[self.topics["mag"]]))
        fix = None
        if "fix" in self.topics:
            fix = self._fix(msgs[self.topics["fix"]])
            streams["fix"] = fix
        if "velocity" in self.topics:
            streams["gps"] = self._velocity(msgs[self.topics["velocity"]], kinds["velocity"], fix)
        # the fix keeps its NaN sigmas (covariance unknown) and the reference is the IMU's own: time order only
        self._set_streams(streams, sanitized=("gyro", "accel", "mag", "gps"))

    # -- topics ------------------------------------------------------------------------------------

    def _channels(self) -> dict[str, str]:
        """topic -> message type (``sensor_msgs/Imu``) of every channel of the bag."""
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        try:
            with open(self.path, "rb") as fh:
                reader = make_reader(fh)
                summary = reader.get_summary()
                if summary is not None:
                    return {ch.topic: ros2.short_name(summary.schemas[ch.schema_id].name)
                            for ch in summary.channels.values() if ch.schema_id in summary.schemas}
                out: dict[str, str] = {}  # a bag cut short has no summary: read its channels from the messages
                for schema, channel, _ in reader.iter_messages():
                    out.setdefault(channel.topic, ros2.short_name(schema.name) if schema else "")
                return out
        except (McapError, EOFError, ValueError, OSError) as exc:
            raise ConfigError(f"not a readable MCAP file ({type(exc).__name__}: {exc})", Location(str(self.path)),
                              self.ctx.name, "params.path") from None

    def _choose(self, channels: dict[str, str]) -> dict[str, str]:
        given = dict(self.p["topics"] or {})
        unknown = set(given) - set(KINDS)
        if unknown:
            raise ConfigError(f"topics has unknown kind(s) {sorted(unknown)}; kinds: {', '.join(KINDS)}",
                              Location(str(self.path)), self.ctx.name, "params.topics")
        listing = ", ".join(f"{t} ({k})" for t, k in sorted(channels.items())) or "none"
        chosen = {}
        for kind, types in KINDS.items():
            if kind in given:
                topic = given[kind]
                if topic is None:
                    continue
                if topic not in channels:
                    raise ConfigError(f"topics.{kind}: the bag has no topic {topic!r}; its topics: {listing}",
                                      Location(str(self.path)), self.ctx.name, f"params.topics.{kind}")
                if channels[topic] not in types:
                    raise ConfigError(f"topics.{kind}: {topic!r} carries {channels[topic]}, not "
                                      f"{' or '.join(types)}", Location(str(self.path)), self.ctx.name,
                                      f"params.topics.{kind}")
                chosen[kind] = topic
                continue
            candidates = sorted(t for t, k in channels.items() if k in types)
            if len(candidates) > 1:
                raise ConfigError(f"the bag has {len(candidates)} {' / '.join(types)} topics "
                                  f"({', '.join(candidates)}); choose one with topics.{kind}",
                                  Location(str(self.path)), self.ctx.name, "params.topics")
            if candidates:
                chosen[kind] = candidates[0]
        if not chosen:
            raise ConfigError(f"the bag has none of the message types this source reads "
                              f"({', '.join(t for ts in KINDS.values() for t in ts)}); its topics: {listing}",
                              Location(str(self.path)), self.ctx.name, "params.path")
        return chosen

    def _decode(self, topics: set[str]) -> dict[str, list]:
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        out: dict[str, list] = {t: [] for t in topics}
        with open(self.path, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for _, channel, _, msg in reader.iter_decoded_messages(topics=sorted(topics), log_time_order=True):
                out[channel.topic].append(msg)
        for topic, lst in out.items():
            # the header stamp is the measurement's time; a bag is ordered by receive time
            order = np.argsort([ros2.stamp_ns(m.header.stamp) for m in lst], kind="stable")
            if np.any(order != np.arange(len(lst))):
                self.ctx.count(f"{topic}.reordered", int(np.sum(order != np.arange(len(lst)))))
                out[topic] = [lst[i] for i in order]
        return out

    # -- conversions -------------------------------------------------------------------------------

    def _t(self, msgs: list) -> np.ndarray:
        """Header stamps as seconds after the origin (integer ns subtracted first: no rounding of 1.7e18)."""
        return np.array([ros2.stamp_ns(m.header.stamp) - self.origin_ns for m in msgs], np.int64) * 1e-9

    def _frames_of(self, kind: str, msgs: list) -> None:
        self.frame_ids[kind] = sorted({m.header.frame_id for m in msgs})

    def _body_cov(self, key: str, covs: np.ndarray, scale: float, t: np.ndarray) -> None:
        """Record the covariance of a body stream (n, 9 in the bag's frame and unit) in the metadata."""
        self.covariance[key] = covariance_summary(covs, self.m_body, scale, t)

    def _imu(self, msgs: list) -> dict[str, Chunk]:
        self._frames_of("imu", msgs)
        t = self._t(msgs)
        w = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in msgs], float)
        f = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in msgs],
                     float)
        out = {"gyro": Chunk(GYRO, t, frames.rotate_vectors(self.m_body, w.reshape(-1, 3))),
               "accel": Chunk(ACCEL, t, frames.rotate_vectors(self.m_body, f.reshape(-1, 3)))}
        self._body_cov("gyro", np.array([m.angular_velocity_covariance for m in msgs], float), 1.0, t)
        self._body_cov("accel", np.array([m.linear_acceleration_covariance for m in msgs], float), 1.0, t)
        oc = np.array([m.orientation_covariance for m in msgs], float).reshape(-1, 9)
        has_q = oc[:, 0] != -1.0
        if has_q.any():
            q = np.array([[m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w] for m in msgs], float)
            att = np.full((len(msgs), 7), np.nan)
            att[has_q] = frames.attitude_values(ros2.ros_quat_to_ned_frd(q[has_q], self.c_nav, self.m_body))
            out["reference"] = Chunk(ATTITUDE, t[has_q], att[has_q])
            # orientation errors are about the world's axes: ENU -> NED like the world's vectors
            self.covariance["reference"] = covariance_summary(oc[has_q], self.c_nav, 1.0, t[has_q])
        return out

    def _mag(self, msgs: list) -> dict[str, Chunk]:
        self._frames_of("mag", msgs)
        t = self._t(msgs)
        b = np.array([[m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z] for m in msgs], float)
        self._body_cov("mag", np.array([m.magnetic_field_covariance for m in msgs], float), MAG_T_TO_UT**2, t)
        return {"mag": Chunk(MAG, t, frames.rotate_vectors(self.m_body, b.reshape(-1, 3) * MAG_T_TO_UT))}

    def _fix(self, msgs: list) -> Chunk:
        self._frames_of("fix", msgs)
        t = self._t(msgs)
        rows = []
        for m in msgs:
            c = np.asarray(m.position_covariance, float).reshape(3, 3)  # ENU, m^2; type 0 = unknown
            known = int(m.position_covariance_type) != 0
            sh = float(np.sqrt(0.5 * (c[0, 0] + c[1, 1]))) if known else np.nan
            sv = float(np.sqrt(c[2, 2])) if known else np.nan
            rows.append([np.radians(m.latitude), np.radians(m.longitude), m.altitude, m.status.status, sh, sv])
        return Chunk(FIX, t, np.array(rows, float).reshape(-1, 6))

    def _velocity(self, msgs: list, kind: str, fix: Chunk | None) -> Chunk:
        self._frames_of("velocity", msgs)
        t = self._t(msgs)
        if kind == "nav_msgs/Odometry":
            v_body = np.array([[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z]
                               for m in msgs], float).reshape(-1, 3)
            q = np.array([[m.pose.pose.orientation.w, m.pose.pose.orientation.x, m.pose.pose.orientation.y,
                           m.pose.pose.orientation.z] for m in msgs], float).reshape(-1, 4)
            v_world = odometry_world_velocity(q, v_body)
            self.frame_ids["velocity_child"] = sorted({m.child_frame_id for m in msgs})
        else:
            v_world = np.array([[m.twist.linear.x, m.twist.linear.y, m.twist.linear.z] for m in msgs],
                               float).reshape(-1, 3)
        v_ned = frames.rotate_vectors(self.c_nav, v_world)
        valid = np.ones(len(t))
        if fix is not None and len(fix):
            k = np.searchsorted(fix.t, t, side="right") - 1
            status = np.where(k >= 0, fix.col("status")[np.maximum(k, 0)], -1.0)
            valid = (status >= 0).astype(float)
        return gps_chunk(t, v_ned, valid)

    # -- Source ------------------------------------------------------------------------------------

    def time_origin(self) -> TimeOrigin:
        """The UTC time of t = 0 s: the first header stamp of the chosen topics."""
        return TimeOrigin(self.origin_ns, f"{self.path}: first header stamp of {', '.join(self.topics.values())}")

    def state_metadata(self) -> dict[str, Any]:
        return {"file": str(self.path), "topics": self.topics, "frame_ids": self.frame_ids,
                "time_origin_unix_ns": self.origin_ns, "covariance": self.covariance}


def odometry_world_velocity(q_world_body_wxyz: np.ndarray, v_body: np.ndarray) -> np.ndarray:
    """nav_msgs/Odometry velocity (``twist``, in the child/body frame) in the pose's world frame: ``R(q) v``."""
    from ..math.rotations import quat_rotate

    q = np.asarray(q_world_body_wxyz, float).reshape(-1, 4)
    return quat_rotate(q / np.linalg.norm(q, axis=1, keepdims=True), np.asarray(v_body, float).reshape(-1, 3))


def covariance_summary(covs: np.ndarray, m: np.ndarray, scale: float, t: np.ndarray) -> dict[str, Any]:
    """A stream's covariance for the metadata: median over messages of ``scale * M C M^T`` and its sigmas.

    ``covs``: (n, 9) row-major as in the messages. Not provided (element 0 is -1) or unknown (all zeros)
    gives ``{"provided": False}``; ``noise_density`` = sigma / sqrt(rate / 2) uses the median rate of ``t``.
    """
    covs = np.asarray(covs, float).reshape(-1, 9)
    given = (covs[:, 0] != -1.0) & np.any(covs != 0.0, axis=1)
    if not given.any():
        return {"provided": False}
    c = ros2.rotate_covariance(m, covs[given].reshape(-1, 3, 3)) * scale
    med = np.median(c, axis=0)
    sigma = np.sqrt(np.clip(np.diag(med), 0.0, None))
    out = {"provided": True, "matrix": med.tolist(), "sigma": sigma.tolist(),
           "varies": bool(np.ptp(c, axis=0).max() > 0), "messages_with_covariance": int(given.sum())}
    if len(t) > 2:
        dt = float(np.median(np.diff(t)))
        if dt > 0:
            out["rate_hz"] = 1.0 / dt
            out["noise_density"] = (sigma / np.sqrt(0.5 / dt)).tolist()
    return out
