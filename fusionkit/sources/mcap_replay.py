"""`mcap`: replays chosen channels of a fusionkit log into a new graph.

For example, rerun the estimators on the calibrated streams of an earlier run::

    replay:
      plugin: mcap
      params:
        path: run.mcap
        topics: {gyro: /gyro_cal/gyro, accel: /sim/accel, reference: /sim/reference}

Each output port takes the channel named in ``topics``; the channel's record type must be the port's.
Records are replayed exactly as logged (the log stores floats at full precision).

The log is read a chunk at a time as the windows advance (:class:`fusionkit.log.ChunkWalker`), so memory
holds about one chunk and the window, whatever the log's length; a log of one chunk is read whole. A
damaged chunk stops the run when it is reached, naming it (the chunks before it were replayed).
"""

from __future__ import annotations

import math
from typing import Iterator

from ..errors import ConfigError, Location
from ..node import Param, Port
from ..records import ACCEL, ATTITUDE, GPS, GYRO, GYRO_BIAS, HEADING, MAG, Chunk, RecordType
from ..timebase import TimeOrigin
from ._recorded import Block, RecordedSource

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
        from ..log import META_LOG, ChunkWalker  # the mcap package only when a log is read (CLI start-up)

        try:
            walker = ChunkWalker(self.p["path"], topics.values())
        except OSError as exc:
            raise ConfigError(
                f"cannot read the log: {exc.strerror}", Location(self.p["path"]), ctx.name, "params.path"
            ) from None
        try:
            self._check_topics(walker, topics)
        except BaseException:
            walker.close()
            raise
        if walker.truncated:
            ctx.warn(f"{self.p['path']} was cut short; replaying up to its last complete chunk")
        origin = (walker.metadata.get(META_LOG) or {}).get("time_origin")
        self._origin = None
        if isinstance(origin, dict) and origin.get("absolute"):
            self._origin = TimeOrigin(int(origin["unix_ns"]), f"replayed from {self.p['path']}: {origin.get('how')}")
        self._walker = walker
        # a log is replayed as it was written: no policy is applied again
        self._set_blocks(self._blocks_of(walker, topics), sanitized=(), end_time=math.inf)

    def _check_topics(self, walker, topics: dict[str, str]) -> None:
        known = walker.topics()
        for port, topic in topics.items():
            rtype = known.get(topic)
            if rtype is None:
                raise ConfigError(
                    f"the log has no channel {topic!r}",
                    Location(self.p["path"]),
                    self.ctx.name,
                    f"params.topics.{port}",
                )
            want = _PORTS[port]
            if rtype.name != want.name:
                raise ConfigError(
                    f"channel {topic!r} carries {rtype.name!r} records, port {port!r} takes {want.name!r}",
                    Location(self.p["path"]),
                    self.ctx.name,
                    f"params.topics.{port}",
                )

    @staticmethod
    def _blocks_of(walker, topics: dict[str, str]) -> Iterator[Block]:
        """One block per chunk read: every port (empty when the chunk had none of its records), and the time
        before which no later block has a record."""
        for bound, streams in walker.batches():
            block = Block(until=walker.t_before(bound))
            for port, topic in topics.items():
                got = streams.get(topic)
                want = _PORTS[port]
                block[port] = Chunk.empty(want) if got is None else Chunk(want, got[0].t, got[0].values)
            yield block

    def end_time(self) -> float:
        """For progress: the log's last log time as t, once the chunks read agree with its time origin."""
        if not self._windowed:
            return super().end_time()
        end_ns = self._walker.end_ns
        end = -math.inf if end_ns is None else self._walker.t_before(end_ns + 2_000_000)
        return end if math.isfinite(end) else math.inf

    def time_origin(self) -> TimeOrigin | None:
        """The replayed log's own origin where it knew the recording's absolute time."""
        return self._origin
