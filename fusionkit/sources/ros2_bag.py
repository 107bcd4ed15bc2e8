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

Reading: a first pass reads only the header stamps of the chosen topics (from the CDR bytes, without
decoding), which gives the origin, the reordering and, for each block of ``block_rows`` messages in the
bag's order, the earliest stamp still to come after it. The messages are then decoded (one by one, by
mcap-ros2-support) as the windows advance, and each stream is handed out in header-stamp order as soon as
no later message can come before: the records are those of a whole read, bit for bit, while memory holds
about a block (plus the messages whose stamps run behind the bag's order).
"""

from __future__ import annotations

import struct
from array import array
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from .. import frames, ros2
from ..errors import ConfigError, Location
from ..node import NodeContext, Param, Port
from ..records import ACCEL, ATTITUDE, GYRO, MAG, Chunk, Field, RecordType
from ..timebase import TimeOrigin
from ._recorded import (
    BLOCK_ROWS_PARAM,
    DURATION_PARAM,
    POLICY_PARAM,
    Block,
    RecordedSource,
    gps_chunk,
    require_file,
    resolve_path,
)

FIX = RecordType(
    "navsat_fix",
    tuple(
        Field(*f)
        for f in (
            ("lat", "rad", "latitude, WGS 84"),
            ("lon", "rad", "longitude, WGS 84"),
            ("alt", "m", "altitude above the WGS 84 ellipsoid"),
            ("status", "", "sensor_msgs/NavSatStatus: -1 no fix, 0 fix, 1 SBAS, 2 GBAS"),
            (
                "sigma_h",
                "m",
                "1-sigma horizontal position (sqrt of the mean of the east and north variances); NaN when unknown",
            ),
            ("sigma_v", "m", "1-sigma vertical position; NaN when unknown"),
        )
    ),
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
# messages decoded before they are converted to arrays (and handed out, as far as their stamps allow)
DECODE_STEP = 2048


class Ros2BagSource(RecordedSource):
    """IMU, magnetometer, velocity and GNSS fix streams of a ROS 2 MCAP bag, in NED/FRD and canonical units."""

    name = "ros2"
    summary = "A ROS 2 bag (MCAP): sensor_msgs Imu, MagneticField, NavSatFix, TwistStamped/Odometry velocity."
    params = (
        Param("path", "path", doc="the bag's .mcap file"),
        Param(
            "topics",
            "mapping",
            {},
            doc="topic of each kind: imu (sensor_msgs/Imu), mag (sensor_msgs/MagneticField), velocity "
            "(geometry_msgs/TwistStamped or nav_msgs/Odometry), fix (sensor_msgs/NavSatFix); a kind not "
            "given takes the bag's only topic of its type (an error lists them when there are several), "
            "or is left out when there is none; null leaves it out",
        ),
        Param("body_frame", "str", "FLU", doc="the body axes of the bag's data (REP-103: FLU)"),
        Param("nav_frame", "str", "ENU", choices=frames.NAV_FRAMES, doc="the bag's world frame (REP-103: ENU)"),
        POLICY_PARAM,
        DURATION_PARAM,
        BLOCK_ROWS_PARAM,
    )
    outputs = (
        Port("gyro", "gyro", required=False, doc="angular rate, rad/s, body FRD"),
        Port("accel", "accel", required=False, doc="specific force, m/s^2, body FRD"),
        Port("mag", "mag", required=False, doc="magnetic flux density, uT, body FRD"),
        Port(
            "reference",
            "attitude",
            required=False,
            doc="the IMU message's own orientation, body FRD relative to NED (when the bag provides it)",
        ),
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
        plan = self._plan(sorted(set(self.topics.values())))
        if plan.origin_ns is None:
            raise ConfigError(
                f"the chosen topics {self.topics} hold no message", Location(str(self.path)), ctx.name, "params.topics"
            )
        self.origin_ns = plan.origin_ns
        for topic, n in plan.reordered.items():
            ctx.count(f"{topic}.reordered", n)
        self._frame_sets: dict[str, set[str]] = {}
        self._cov: dict[str, _CovarianceAccumulator] = {}
        self._kinds = {k: channels[t] for k, t in self.topics.items()}
        self._last_fix: tuple[float, float] | None = None
        self._fixes = plan.counts.get(self.topics.get("fix", ""), 0) > 0
        # the fix keeps its NaN sigmas (covariance unknown) and the reference is the IMU's own: time order only
        self._set_blocks(
            self._bag_blocks(plan),
            sanitized=("gyro", "accel", "mag", "gps"),
            end_time=(plan.last_ns - plan.origin_ns) * 1e-9,
        )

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
                    return {
                        ch.topic: ros2.short_name(summary.schemas[ch.schema_id].name)
                        for ch in summary.channels.values()
                        if ch.schema_id in summary.schemas
                    }
                out: dict[str, str] = {}  # a bag cut short has no summary: read its channels from the messages
                for schema, channel, _ in reader.iter_messages():
                    out.setdefault(channel.topic, ros2.short_name(schema.name) if schema else "")
                return out
        except (McapError, EOFError, ValueError, OSError) as exc:
            raise ConfigError(
                f"not a readable MCAP file ({type(exc).__name__}: {exc})",
                Location(str(self.path)),
                self.ctx.name,
                "params.path",
            ) from None

    def _choose(self, channels: dict[str, str]) -> dict[str, str]:
        given = dict(self.p["topics"] or {})
        unknown = set(given) - set(KINDS)
        if unknown:
            raise ConfigError(
                f"topics has unknown kind(s) {sorted(unknown)}; kinds: {', '.join(KINDS)}",
                Location(str(self.path)),
                self.ctx.name,
                "params.topics",
            )
        listing = ", ".join(f"{t} ({k})" for t, k in sorted(channels.items())) or "none"
        chosen = {}
        for kind, types in KINDS.items():
            if kind in given:
                topic = given[kind]
                if topic is None:
                    continue
                if topic not in channels:
                    raise ConfigError(
                        f"topics.{kind}: the bag has no topic {topic!r}; its topics: {listing}",
                        Location(str(self.path)),
                        self.ctx.name,
                        f"params.topics.{kind}",
                    )
                if channels[topic] not in types:
                    raise ConfigError(
                        f"topics.{kind}: {topic!r} carries {channels[topic]}, not {' or '.join(types)}",
                        Location(str(self.path)),
                        self.ctx.name,
                        f"params.topics.{kind}",
                    )
                chosen[kind] = topic
                continue
            candidates = sorted(t for t, k in channels.items() if k in types)
            if len(candidates) > 1:
                raise ConfigError(
                    f"the bag has {len(candidates)} {' / '.join(types)} topics "
                    f"({', '.join(candidates)}); choose one with topics.{kind}",
                    Location(str(self.path)),
                    self.ctx.name,
                    "params.topics",
                )
            if candidates:
                chosen[kind] = candidates[0]
        if not chosen:
            raise ConfigError(
                f"the bag has none of the message types this source reads "
                f"({', '.join(t for ts in KINDS.values() for t in ts)}); its topics: {listing}",
                Location(str(self.path)),
                self.ctx.name,
                "params.path",
            )
        return chosen

    def _plan(self, topics: list[str]) -> _Plan:
        """The first pass: header stamps only (read from the CDR bytes), per block of ``block_rows`` messages."""
        from mcap.reader import make_reader

        rows = min(self.p["block_rows"], DECODE_STEP)
        stamps = {t: array("q") for t in topics}
        block_min: list[int] = []
        lo, k = None, 0
        with open(self.path, "rb") as fh:
            for _, channel, message in make_reader(fh).iter_messages(topics=topics, log_time_order=True):
                ns = cdr_stamp_ns(message.data)
                stamps[channel.topic].append(ns)
                lo = ns if lo is None or ns < lo else lo
                k += 1
                if k == rows:
                    block_min.append(lo)
                    lo, k = None, 0
        if k:
            block_min.append(lo)
        plan = _Plan(topics=topics, rows=rows)
        # after block b, no message to come has a stamp before after[b] (the last block: nothing comes)
        after: list[int | None] = []
        low = None
        for m in reversed(block_min):
            after.append(low)
            low = m if low is None or m < low else low
        plan.after = list(reversed(after))
        for topic, arr in stamps.items():
            s = np.frombuffer(arr, np.int64) if len(arr) else np.empty(0, np.int64)
            if not len(s):
                continue
            plan.origin_ns = int(s.min()) if plan.origin_ns is None else min(plan.origin_ns, int(s.min()))
            plan.last_ns = max(plan.last_ns, int(s.max()))
            plan.counts[topic] = len(s)
            # the header stamp is the measurement's time; a bag is ordered by receive time
            order = np.argsort(s, kind="stable")
            moved = int(np.sum(order != np.arange(len(s))))
            if moved:
                plan.reordered[topic] = moved
        return plan

    def _bag_blocks(self, plan: _Plan):
        """The streams in header-stamp order, decoded as the windows ask for them, in blocks of about
        ``block_rows`` records; messages are decoded and converted ``DECODE_STEP`` at a time (a decoded
        message is a tree of Python objects, some kB: only converted arrays are held for a whole block)."""
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        pending: dict[str, list] = {t: [] for t in plan.topics}
        parts: list[Block] = []
        held = 0
        k, b, given = 0, 0, False
        with open(self.path, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for _, channel, _, msg in reader.iter_decoded_messages(topics=plan.topics, log_time_order=True):
                pending[channel.topic].append(msg)
                k += 1
                if k < plan.rows:
                    continue
                k = 0
                limit = plan.after[b]
                b += 1
                if limit is None:
                    continue  # the last step: handed out below
                ready = {t: _take_before(lst, limit) for t, lst in pending.items()}
                n = sum(map(len, ready.values()))
                if n:
                    parts.append(self._block_of(ready, until=(limit - self.origin_ns) * 1e-9))
                    held += n
                if held >= self.p["block_rows"]:
                    given = True
                    yield _joined(parts)
                    parts, held = [], 0
            if any(pending.values()) or parts or not given:
                parts.append(self._block_of({t: _take_before(lst, None) for t, lst in pending.items()}, until=np.inf))
                yield _joined(parts)

    def _block_of(self, msgs: dict[str, list], until: float) -> Block:
        """The streams of the messages of each topic (in stamp order); ``until``: no record comes before it later."""
        streams = Block(until=until)
        if "imu" in self.topics:
            streams.update(self._imu(msgs[self.topics["imu"]]))
        if "mag" in self.topics:
            streams.update(self._mag(msgs[self.topics["mag"]]))
        fix = None
        if "fix" in self.topics:
            fix = self._fix(msgs[self.topics["fix"]])
            streams["fix"] = fix
        if "velocity" in self.topics:
            streams["gps"] = self._velocity(msgs[self.topics["velocity"]], self._kinds["velocity"], fix)
        return streams

    # -- conversions -------------------------------------------------------------------------------

    def _t(self, msgs: list) -> np.ndarray:
        """Header stamps as seconds after the origin (integer ns subtracted first: no rounding of 1.7e18)."""
        return np.array([ros2.stamp_ns(m.header.stamp) - self.origin_ns for m in msgs], np.int64) * 1e-9

    def _frames_of(self, kind: str, msgs: list, attr: str = "frame_id") -> None:
        self._frame_sets.setdefault(kind, set()).update(
            getattr(m, attr) if attr != "frame_id" else m.header.frame_id for m in msgs
        )

    def _body_cov(self, key: str, covs: np.ndarray, scale: float, t: np.ndarray, m: np.ndarray | None = None) -> None:
        """Add a stream's covariances (n, 9 in the bag's frame and unit) to what the metadata will report."""
        acc = self._cov.get(key)
        if acc is None:
            acc = self._cov[key] = _CovarianceAccumulator(self.m_body if m is None else m, scale)
        acc.add(covs, t)

    def _imu(self, msgs: list) -> dict[str, Chunk]:
        self._frames_of("imu", msgs)
        t = self._t(msgs)
        w = np.array([[m.angular_velocity.x, m.angular_velocity.y, m.angular_velocity.z] for m in msgs], float)
        f = np.array([[m.linear_acceleration.x, m.linear_acceleration.y, m.linear_acceleration.z] for m in msgs], float)
        out = {
            "gyro": Chunk(GYRO, t, frames.rotate_vectors(self.m_body, w.reshape(-1, 3))),
            "accel": Chunk(ACCEL, t, frames.rotate_vectors(self.m_body, f.reshape(-1, 3))),
        }
        self._body_cov("gyro", np.array([m.angular_velocity_covariance for m in msgs], float), 1.0, t)
        self._body_cov("accel", np.array([m.linear_acceleration_covariance for m in msgs], float), 1.0, t)
        oc = np.array([m.orientation_covariance for m in msgs], float).reshape(-1, 9)
        has_q = oc[:, 0] != -1.0
        out["reference"] = Chunk.empty(ATTITUDE)
        if has_q.any():
            q = np.array([[m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w] for m in msgs], float)
            att = np.full((len(msgs), 7), np.nan)
            att[has_q] = frames.attitude_values(ros2.ros_quat_to_ned_frd(q[has_q], self.c_nav, self.m_body))
            out["reference"] = Chunk(ATTITUDE, t[has_q], att[has_q])
            # orientation errors are about the world's axes: ENU -> NED like the world's vectors
            self._body_cov("reference", oc[has_q], 1.0, t[has_q], m=self.c_nav)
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
            v_body = np.array(
                [[m.twist.twist.linear.x, m.twist.twist.linear.y, m.twist.twist.linear.z] for m in msgs], float
            ).reshape(-1, 3)
            q = np.array(
                [
                    [
                        m.pose.pose.orientation.w,
                        m.pose.pose.orientation.x,
                        m.pose.pose.orientation.y,
                        m.pose.pose.orientation.z,
                    ]
                    for m in msgs
                ],
                float,
            ).reshape(-1, 4)
            v_world = odometry_world_velocity(q, v_body)
            self._frames_of("velocity_child", msgs, "child_frame_id")
        else:
            v_world = np.array([[m.twist.linear.x, m.twist.linear.y, m.twist.linear.z] for m in msgs], float).reshape(
                -1, 3
            )
        v_ned = frames.rotate_vectors(self.c_nav, v_world)
        valid = np.ones(len(t))
        if fix is not None and self._fixes:
            # the latest fix at or before each record (this block's or the last of the blocks before); none: invalid
            ft, status = fix.t, fix.col("status")
            if self._last_fix is not None:
                ft, status = np.concatenate([[self._last_fix[0]], ft]), np.concatenate([[self._last_fix[1]], status])
            valid = np.zeros(len(t))
            if len(ft):
                k = np.searchsorted(ft, t, side="right") - 1
                valid = (np.where(k >= 0, status[np.maximum(k, 0)], -1.0) >= 0).astype(float)
                self._last_fix = (float(ft[-1]), float(status[-1]))
        return gps_chunk(t, v_ned, valid)

    @property
    def frame_ids(self) -> dict[str, list[str]]:
        return {k: sorted(v) for k, v in self._frame_sets.items()}

    @property
    def covariance(self) -> dict[str, Any]:
        """Per stream, the covariance of the messages read so far (all of them once the run is over)."""
        return {k: acc.summary() for k, acc in self._cov.items()}

    # -- Source ------------------------------------------------------------------------------------

    def time_origin(self) -> TimeOrigin:
        """The UTC time of t = 0 s: the first header stamp of the chosen topics."""
        return TimeOrigin(self.origin_ns, f"{self.path}: first header stamp of {', '.join(self.topics.values())}")

    def state_metadata(self) -> dict[str, Any]:
        return {
            "file": str(self.path),
            "topics": self.topics,
            "frame_ids": self.frame_ids,
            "time_origin_unix_ns": self.origin_ns,
            "covariance": self.covariance,
        }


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
    covs, counts = _merge_counts(np.empty((0, 9)), np.empty(0, np.int64), np.asarray(covs, float).reshape(-1, 9))
    dts, dt_counts = _merge_counts(np.empty((0, 1)), np.empty(0, np.int64), np.diff(np.asarray(t, float))[:, None])
    return covariance_summary_of_counts(covs, counts, m, scale, dts[:, 0], dt_counts, len(t))


def covariance_summary_of_counts(
    covs: np.ndarray, counts: np.ndarray, m: np.ndarray, scale: float, dts: np.ndarray, dt_counts: np.ndarray, n_t: int
) -> dict[str, Any]:
    """:func:`covariance_summary` from the distinct covariance rows and sample intervals with their counts."""
    given = (covs[:, 0] != -1.0) & np.any(covs != 0.0, axis=1)
    if not given.any():
        return {"provided": False}
    c = ros2.rotate_covariance(m, covs[given].reshape(-1, 3, 3)) * scale
    med = weighted_median(c.reshape(-1, 9), counts[given]).reshape(3, 3)
    sigma = np.sqrt(np.clip(np.diag(med), 0.0, None))
    out = {
        "provided": True,
        "matrix": med.tolist(),
        "sigma": sigma.tolist(),
        "varies": bool(np.ptp(c, axis=0).max() > 0),
        "messages_with_covariance": int(counts[given].sum()),
    }
    if n_t > 2:
        dt = float(weighted_median(dts[:, None], dt_counts)[0])
        if dt > 0:
            out["rate_hz"] = 1.0 / dt
            out["noise_density"] = (sigma / np.sqrt(0.5 / dt)).tolist()
    return out


def cdr_stamp_ns(data: bytes) -> int:
    """The ``header.stamp`` of a CDR-encoded message whose first field is a std_msgs/Header, as ns since 1970.

    After the 4-byte encapsulation header (byte 1: 1 little-endian, 0 big-endian) come the stamp's int32
    ``sec`` and uint32 ``nanosec``: read without decoding the message.
    """
    sec, nanosec = struct.unpack_from("<iI" if data[1] & 1 else ">iI", data, 4)
    return sec * 1_000_000_000 + nanosec


def _joined(parts: list[Block]) -> Block:
    """Successive blocks as one (every port's records in order; ``until`` of the last)."""
    out = Block(until=parts[-1].until)
    for port in parts[0]:
        out[port] = Chunk.concat([p[port] for p in parts])
    return out


def _take_before(msgs: list, limit: int | None) -> list:
    """The messages of ``msgs`` stamped before ``limit`` (all if None) in stamp order (ties in bag order);
    the others stay in ``msgs``, in bag order."""
    if not msgs:
        return []
    stamps = np.array([ros2.stamp_ns(m.header.stamp) for m in msgs], np.int64)
    order = np.argsort(stamps, kind="stable")
    if limit is None:
        out = [msgs[i] for i in order]
        msgs.clear()
        return out
    take = order[stamps[order] < limit]
    keep = np.sort(order[stamps[order] >= limit])
    out = [msgs[i] for i in take]
    msgs[:] = [msgs[i] for i in keep]
    return out


@dataclass
class _Plan:
    """What the stamps-only first pass learnt: origin, last stamp, reordered counts, per block the next stamp."""

    topics: list[str]
    rows: int
    origin_ns: int | None = None
    last_ns: int = 0
    reordered: dict[str, int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    after: list[int | None] = field(default_factory=list)


class _CovarianceAccumulator:
    """A stream's covariances and sample intervals gathered block by block as counts of distinct values.

    A bag's covariance is usually one matrix repeated in every message and its intervals a few values, so
    this holds a handful of rows whatever the bag's length; the summary is that of all the messages at once
    (:func:`covariance_summary`), medians included.
    """

    def __init__(self, m: np.ndarray, scale: float) -> None:
        self.m, self.scale = m, scale
        self.covs, self.cov_counts = np.empty((0, 9)), np.empty(0, np.int64)
        self.dts, self.dt_counts = np.empty(0), np.empty(0, np.int64)
        self.n = 0
        self.last_t: float | None = None

    def add(self, covs: np.ndarray, t: np.ndarray) -> None:
        if not len(t):
            return
        self.covs, self.cov_counts = _merge_counts(self.covs, self.cov_counts, np.asarray(covs, float).reshape(-1, 9))
        dt = np.diff(t if self.last_t is None else np.concatenate([[self.last_t], t]))
        self.dts, self.dt_counts = _merge_counts(self.dts[:, None], self.dt_counts, dt[:, None])
        self.dts = self.dts[:, 0]
        self.n += len(t)
        self.last_t = float(t[-1])

    def summary(self) -> dict[str, Any]:
        return covariance_summary_of_counts(
            self.covs, self.cov_counts, self.m, self.scale, self.dts, self.dt_counts, self.n
        )


def _merge_counts(rows: np.ndarray, counts: np.ndarray, new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of ``rows`` (with ``counts``) and ``new`` (each once), with their counts."""
    if not len(new):
        return rows, counts
    allrows = np.concatenate([rows, new])
    w = np.concatenate([counts, np.ones(len(new), np.int64)])
    uniq, inverse = np.unique(allrows, axis=0, return_inverse=True)
    return uniq, np.bincount(inverse.reshape(-1), weights=w, minlength=len(uniq)).astype(np.int64)


def weighted_median(values: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """``np.median(axis=0)`` of the rows ``values`` (k, m) each repeated ``counts`` times, without repeating them."""
    values = np.asarray(values, float)
    out = np.empty(values.shape[1])
    total = int(counts.sum())
    for j in range(values.shape[1]):
        col = values[:, j]
        if np.isnan(col).any():
            out[j] = np.nan
            continue
        order = np.argsort(col, kind="stable")
        # the i-th smallest of the repeated values, for the middle one or two
        mid = col[order[np.searchsorted(np.cumsum(counts[order]), [(total - 1) // 2, total // 2], side="right")]]
        out[j] = mid[0] if total % 2 else (mid[0] + mid[1]) / 2
    return out
