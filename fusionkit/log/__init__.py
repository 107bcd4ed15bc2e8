"""The stage log: every output port of every node in an MCAP file that Foxglove and ROS tools open as it is.

- :mod:`.encoding`: ros2msg schemas generated from the record types, CDR messages as numpy layouts; from
  format 4 on, one message per node and time for the ports of a node that share their times.
- :mod:`.foxglove`: each attitude also as ``foxglove_msgs/msg/FrameTransform`` (NED -> body FRD).
- :mod:`.writer`: :class:`StageLogger`, chunk-at-a-time serialisation, CRCs, the ``.partial`` file.
- :mod:`.reader`: :func:`read_log` and friends, :class:`ChunkWalker` (a chunk at a time), CRC validation, clear errors for damaged or foreign files.
- :mod:`.export`: one channel to CSV or Parquet (``fusionkit log export``).
"""

from .reader import (
    ChannelInfo,
    ChunkWalker,
    CorruptLogError,
    Damage,
    LogContents,
    LogReadError,
    NotAnMcapError,
    channel_rows,
    log_info,
    log_version,
    read_log,
    read_metadata,
    read_streams,
    run_status,
)
from .writer import META_LOG, META_RUN, META_SUMMARY, LogWriteError, StageLogger, partial_path, topic_of

__all__ = [
    "ChannelInfo",
    "ChunkWalker",
    "CorruptLogError",
    "Damage",
    "LogContents",
    "LogReadError",
    "LogWriteError",
    "META_LOG",
    "META_RUN",
    "META_SUMMARY",
    "NotAnMcapError",
    "StageLogger",
    "channel_rows",
    "log_info",
    "log_version",
    "partial_path",
    "read_log",
    "read_metadata",
    "read_streams",
    "run_status",
    "topic_of",
]
