"""Attitude in Foxglove's well-known schema ``foxglove_msgs/msg/FrameTransform`` (ros2msg + CDR).

Foxglove's 3D panel builds its transform tree from every channel of this schema, so it shows each
estimator's body frame turning in the navigation frame. Frames: parent ``ned`` (the navigation frame,
north-east-down), child ``<node>/body_frd`` (the body frame, forward-right-down); the rotation is the
attitude quaternion that turns body vectors into NED, which is FrameTransform's meaning (the
orientation of the child frame in the parent). The translation is zero: an AHRS estimates no position.

The strings are the same in every message of a channel, so the messages have one size and one layout
and a whole run serialises at once with numpy, like the record channels (see ``encoding``).
"""

from __future__ import annotations

import numpy as np

from ..records import ATTITUDE, Chunk
from .encoding import MESSAGE_RECORD_HEAD, STAMP

SCHEMA_NAME = "foxglove_msgs/msg/FrameTransform"
NAV_FRAME = "ned"
BODY_FRAME_SUFFIX = "body_frd"
FRAME_CONVENTION = (
    "navigation frame 'ned' (x north, y east, z down); body frames '<node>/body_frd' "
    "(x forward, y right, z down); quaternions rotate body vectors into NED"
)

_SEP = "=" * 80
SCHEMA = f"""\
# foxglove_msgs/msg/FrameTransform: a transform between two reference frames in 3D space
builtin_interfaces/Time timestamp
string parent_frame_id
string child_frame_id
geometry_msgs/Vector3 translation
geometry_msgs/Quaternion rotation
{_SEP}
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
{_SEP}
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
""".encode()


def topic_for(attitude_topic: str) -> str:
    """``/ekf/attitude`` -> ``/ekf/attitude_tf``."""
    return attitude_topic + "_tf"


def body_frame(node: str) -> str:
    return f"{node}/{BODY_FRAME_SUFFIX}"


def _cdr_string(s: str, offset: int) -> tuple[bytes, int]:
    """A CDR string (uint32 length with the NUL, bytes, NUL) at ``offset`` after the encapsulation, 4-aligned first."""
    pad = -offset % 4
    raw = s.encode() + b"\0"
    out = b"\0" * pad + len(raw).to_bytes(4, "little") + raw
    return out, offset + len(out)


def _frames_block(parent: str, child: str) -> bytes:
    """The constant bytes between the stamp and the translation (both strings and the padding to 8)."""
    a, off = _cdr_string(parent, 8)
    b, off = _cdr_string(child, off)
    return a + b + b"\0" * (-off % 8)


def transform_dtype(parent: str, child: str, with_record_head: bool) -> tuple[np.dtype, np.ndarray]:
    block = np.frombuffer(_frames_block(parent, child), np.uint8)
    fields = (
        (MESSAGE_RECORD_HEAD if with_record_head else [])
        + STAMP
        + [("frames", "u1", (block.size,)), ("translation", "<f8", (3,)), ("rotation", "<f8", (4,))]
    )
    return np.dtype(fields), block


def rotation_xyzw(chunk: Chunk) -> np.ndarray:
    """The attitude records' quaternions in FrameTransform's order (x, y, z, w)."""
    if chunk.rtype.name != ATTITUDE.name:
        raise ValueError(f"a frame transform needs attitude records, not {chunk.rtype.name!r}")
    return chunk.cols("qx", "qy", "qz", "qw")
