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

from ..errors import ConfigError, Location
from ..node import Param, Port
from ..records import ACCEL, ATTITUDE, GPS, GYRO, GYRO_BIAS, HEADING, MAG, Chunk, RecordType
from ..timebase import TimeOrigin
from ._recorded import RecordedSource

_PORTS: dict[str, RecordType] = {
    "gyro": GYRO,
    "accel": ACCEL,
    "mag": MAG,
    "gps": GPS,
    "heading": HEADING,
    "gyro_bias": GYRO_BIAS,
    "attitude": ATTITUDE,
    "reference": ATTITUDE,
}


class McapSource(RecordedSource):
    name = "mcap"
    summary = "Replays chosen channels of a fusionkit MCAP log (a crashed run's log is read up to its last chunk)."
    params = (
        Param("path", "path", io="read", doc="the MCAP log to replay"),
        Param(
            "topics",
            "mapping",
            doc="output port -> logged topic, e.g. {gyro: /gyro_cal/gyro}; ports: " + ", ".join(_PORTS),
        ),
    )
    outputs = tuple(Port(p, (rt.name,), doc=f"the channel named by topics.{p}") for p, rt in _PORTS.items())

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        topics = dict(self.p["topics"])
        unknown = set(topics) - set(_PORTS)
        if unknown:
            raise ConfigError(
                f"topics: no output port {sorted(unknown)}; ports are {', '.join(_PORTS)}",
                Location(self.p["path"]),
                ctx.name,
                "params.topics",
            )
        from ..log import META_LOG, read_log  # the mcap package only when a log is read (CLI start-up)

        try:
            contents = read_log(self.p["path"], topics.values())
        except OSError as exc:
            raise ConfigError(
                f"cannot read the log: {exc.strerror}", Location(self.p["path"]), ctx.name, "params.path"
            ) from None
        if contents.truncated:
            ctx.warn(f"{self.p['path']} was cut short; replaying up to its last complete chunk")
        streams = {}
        for port, topic in topics.items():
            if topic not in contents.streams:
                raise ConfigError(
                    f"the log has no channel {topic!r}", Location(self.p["path"]), ctx.name, f"params.topics.{port}"
                )
            ch = contents.streams[topic]
            want = _PORTS[port]
            if ch.rtype.name != want.name:
                raise ConfigError(
                    f"channel {topic!r} carries {ch.rtype.name!r} records, port {port!r} takes {want.name!r}",
                    Location(self.p["path"]),
                    ctx.name,
                    f"params.topics.{port}",
                )
            streams[port] = Chunk(want, ch.t, ch.values)
        # a log is replayed as it was written: no policy is applied again
        self._set_streams(streams, sanitized=())
        origin = (contents.metadata.get(META_LOG) or {}).get("time_origin")
        self._origin = None
        if isinstance(origin, dict) and origin.get("absolute"):
            self._origin = TimeOrigin(int(origin["unix_ns"]), f"replayed from {self.p['path']}: {origin.get('how')}")

    def time_origin(self) -> TimeOrigin | None:
        """The replayed log's own origin where it knew the recording's absolute time."""
        return self._origin
