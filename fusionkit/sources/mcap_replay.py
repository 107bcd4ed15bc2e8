"""`mcap`: replays chosen channels of a fusionkit log into a new graph.

For example, rerun the estimators on the calibrated streams of an earlier run::

    replay:
      plugin: mcap
      params:
        path: run.mcap
        topics: {gyro: /gyro_cal/gyro, accel: /sim/accel, reference: /sim/reference}

Each output port takes the channel named in ``topics``; the channel's record type must be the port's.
Records are replayed exactly as logged (the log stores floats at full precision).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import ConfigError, Location
from ..mcaplog import read_log
from ..node import Param, Port, Source
from ..records import ACCEL, ATTITUDE, GPS, GYRO, GYRO_BIAS, HEADING, MAG, Chunk, RecordType

_PORTS: dict[str, RecordType] = {
    "gyro": GYRO, "accel": ACCEL, "mag": MAG, "gps": GPS, "heading": HEADING, "gyro_bias": GYRO_BIAS,
    "attitude": ATTITUDE, "reference": ATTITUDE,
}


class McapSource(Source):
    name = "mcap"
    summary = "Replays chosen channels of a fusionkit MCAP log (a crashed run's log is read up to its last chunk)."
    params = (
        Param("path", "path", doc="the MCAP log to replay"),
        Param("topics", "mapping", doc="output port -> logged topic, e.g. {gyro: /gyro_cal/gyro}; ports: "
              + ", ".join(_PORTS)),
    )
    outputs = tuple(Port(p, (rt.name,), doc=f"the channel named by topics.{p}") for p, rt in _PORTS.items())

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        topics = dict(self.p["topics"])
        unknown = set(topics) - set(_PORTS)
        if unknown:
            raise ConfigError(f"topics: no output port {sorted(unknown)}; ports are {', '.join(_PORTS)}",
                              Location(self.p["path"]), ctx.name, "params.topics")
        try:
            contents = read_log(self.p["path"], topics.values())
        except OSError as exc:
            raise ConfigError(f"cannot read the log: {exc.strerror}", Location(self.p["path"]), ctx.name,
                              "params.path") from None
        if contents.truncated:
            ctx.warn(f"{self.p['path']} was cut short; replaying up to its last complete chunk")
        self._streams: dict[str, Chunk] = {}
        for port, topic in topics.items():
            if topic not in contents.streams:
                raise ConfigError(f"the log has no channel {topic!r}", Location(self.p["path"]), ctx.name,
                                  f"params.topics.{port}")
            ch = contents.streams[topic]
            want = _PORTS[port]
            if ch.rtype.name != want.name:
                raise ConfigError(f"channel {topic!r} carries {ch.rtype.name!r} records, port {port!r} takes "
                                  f"{want.name!r}", Location(self.p["path"]), ctx.name, f"params.topics.{port}")
            self._streams[port] = Chunk(want, ch.t, ch.values)
        self._pos = {p: 0 for p in self._streams}

    def start_time(self) -> float:
        ts = [c.t[0] for c in self._streams.values() if len(c)]
        return float(min(ts)) if ts else 0.0

    def end_time(self) -> float:
        ts = [c.t[-1] for c in self._streams.values() if len(c)]
        return float(max(ts)) if ts else 0.0

    def read(self, t_end: float) -> dict[str, Chunk]:
        out = {}
        for port, ch in self._streams.items():
            i = self._pos[port]
            k = int(np.searchsorted(ch.t, t_end, side="left"))
            out[port] = ch.slice(i, k)
            self._pos[port] = k
        return out

    @property
    def exhausted(self) -> bool:
        return all(self._pos[p] >= len(c) for p, c in self._streams.items())
