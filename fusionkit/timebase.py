"""Absolute time: how a stream's seconds map to the recording's UTC time, for log times.

Streams move in seconds of their source's own time base (a recording's first sample is usually 0 s).
A source that knows the absolute time of its ``t = 0`` (KITTI's timestamps, a ULog's GPS time, a CSV
of UNIX times, a ROS bag's stamps) declares it as a :class:`TimeOrigin` from
:meth:`fusionkit.node.Source.time_origin`; the stage logger then writes every record at
``origin + t`` as its MCAP log time, so Foxglove shows the recording's real date and time. A graph
whose sources know no absolute time (the simulator, BROAD's HDF5 trials) is logged from the fixed,
documented :data:`DEFAULT_EPOCH_NS`, 2000-01-01T00:00:00Z, never 1970; the log's metadata says which.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass

DEFAULT_EPOCH_NS = 946_684_800 * 1_000_000_000
"""2000-01-01T00:00:00Z in ns since 1970: the log time of t = 0 s when no source knows the absolute time."""


@dataclass(frozen=True)
class TimeOrigin:
    """The UTC time of a source's ``t = 0 s``: ``unix_ns`` ns since 1970-01-01T00:00:00Z, and how it is known."""

    unix_ns: int
    how: str
    absolute: bool = True

    def iso(self) -> str:
        sec, ns = divmod(int(self.unix_ns), 1_000_000_000)
        stamp = _dt.datetime.fromtimestamp(sec, _dt.UTC).strftime("%Y-%m-%dT%H:%M:%S")
        return f"{stamp}.{ns:09d}Z"

    def as_dict(self) -> dict[str, object]:
        return {"unix_ns": int(self.unix_ns), "utc": self.iso(), "how": self.how, "absolute": self.absolute}


DEFAULT_ORIGIN = TimeOrigin(
    DEFAULT_EPOCH_NS,
    "no source knows the recording's absolute time: t = 0 s is logged as the fixed epoch 2000-01-01T00:00:00Z",
    absolute=False,
)


def unix_seconds_origin(t0_unix_s: float, how: str) -> TimeOrigin:
    """The origin of a stream whose first time ``t0_unix_s`` (s since 1970) was subtracted to start it at 0 s.

    Whole seconds and the fraction are converted apart: ``t0_unix_s * 1e9`` as a float would be off by
    up to 128 ns.
    """
    whole = math.floor(t0_unix_s)
    return TimeOrigin(int(whole) * 1_000_000_000 + round((t0_unix_s - whole) * 1e9), how)
