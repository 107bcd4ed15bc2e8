"""Live monitoring: every stage of a run served to the Foxglove app over the Foxglove WebSocket protocol.

:class:`LiveServer` is a runtime tap (``tap(topic, chunk)``): it starts a foxglove-sdk WebSocket server
(127.0.0.1:8765 by default) and publishes

* every port ``/<node>/<port>`` as JSON messages, fusionkit's JSON schema of the record type (the one the
  MCAP log carries: time ``t`` in s and every field, so the Plot panel plots any of them);
* every estimator's attitude also as ``foxglove.FrameTransform`` on ``/<node>/tf``, parent frame ``ned``,
  child frame ``<node>/body_frd``: the rotation of the body FRD frame in NED (the attitude
  quaternion, which rotates body vectors into NED), so the 3D panel shows the body turning.

Decimated to a viewer's rate: at most ``rate`` messages per second of wall time per topic (the newest
record when one is due), so a run faster than real time and a 1 kHz IMU alike leave the viewer a
steady stream. Messages carry the record's time on a wall-clock epoch (the run's start), so the app's
time axis reads as the time of day of a real-time run.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable
from typing import Any

from .errors import FusionkitError, UsageError
from .records import ATTITUDE, Chunk, RecordType

DEFAULT_ADDRESS = "127.0.0.1:8765"
DEFAULT_RATE = 30.0  # messages per second and topic


def parse_address(text: str | None) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT``, ``PORT`` or ``HOST`` -> (host, port); the defaults fill what is left out."""
    host, port = DEFAULT_ADDRESS.rsplit(":", 1)
    if text:
        h, sep, p = text.rpartition(":")
        if not sep:
            h, p = (text, port) if not text.isdigit() else (host, text)
        host = h or host
        port = p
    try:
        n = int(port)
        if not 0 <= n <= 65535:
            raise ValueError
    except ValueError:
        raise UsageError(
            f"--live {text!r}: the port must be a number from 0 to 65535; write HOST:PORT, "
            f"for example {DEFAULT_ADDRESS}"
        ) from None
    return host, n


def declared_topics(graph, registry) -> list[tuple[str, RecordType]]:
    """Every output port of ``graph`` whose record type is known before the run, as (topic, type)."""
    from .graph import active_output_ports

    topics = []
    for name, spec in graph.nodes.items():
        for port in active_output_ports(spec):
            rtype = registry.record_types.get(port.types[0])
            if rtype is not None:
                topics.append((f"/{name}/{port.name}", rtype))
    return topics


class LiveServer:
    """A runtime tap serving every stage to Foxglove (see the module docstring); ``close()`` stops it.

    ``topics``: the (topic, record type) pairs known before the run. Their channels are made before the
    server starts, so a client is told of them all on connecting: foxglove-sdk 0.30 can advertise a channel
    made while a client is connected a moment before it accepts subscriptions to it, and an app that
    subscribes at once then gets "Unknown channel ID" and no messages. Other topics (diagnostics, whose
    columns the run decides) get their channel at their first record.
    """

    def __init__(
        self,
        address: str | None = None,
        rate: float = DEFAULT_RATE,
        name: str = "fusionkit",
        topics: Iterable[tuple[str, RecordType]] = (),
    ) -> None:
        import foxglove

        self.host, port = parse_address(address)
        self.rate = float(rate)
        self._ctx = foxglove.Context()
        self._channels: dict[str, Any] = {}
        self._tf: dict[str, Any] = {}
        for topic, rtype in topics:
            self._channels[topic] = self._json_channel(topic, rtype)
            if rtype.name == ATTITUDE.name:
                self._tf_channel(topic)
        try:
            self.server = foxglove.start_server(name=name, host=self.host, port=port, context=self._ctx)
        except Exception as exc:  # the port in use, an address not on this machine
            raise FusionkitError(f"--live: cannot serve on {self.host}:{port}: {exc}") from None
        self.port = self.server.port
        self._due: dict[str, float] = {}
        self._epoch = time.time()
        self.sent: dict[str, int] = {}

    @property
    def address(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def __call__(self, topic: str, chunk: Chunk) -> None:
        if not len(chunk):
            return
        now = time.monotonic()
        if now < self._due.get(topic, -math.inf):
            return
        self._due[topic] = now + 1.0 / self.rate
        k = len(chunk) - 1
        t = float(chunk.t[k])
        row = chunk.values[k]
        stamp = int(round((self._epoch + t) * 1e9)) if math.isfinite(t) else time.time_ns()
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._channels[topic] = self._json_channel(topic, chunk.rtype)
        msg = {"t": t}
        for name, v in zip(chunk.rtype.columns, row.tolist()):
            msg[name] = v if math.isfinite(v) else None
        ch.log(json.dumps(msg).encode(), log_time=stamp)
        self.sent[topic] = self.sent.get(topic, 0) + 1
        if chunk.rtype.name == ATTITUDE.name:
            self._transform(topic, row, stamp)

    def _json_channel(self, topic: str, rtype: RecordType):
        import foxglove

        schema = foxglove.Schema(
            name=f"fusionkit.{rtype.name}", encoding="jsonschema", data=json.dumps(rtype.json_schema()).encode()
        )
        return foxglove.Channel(
            topic, schema=schema, message_encoding="json", context=self._ctx, metadata={"record_type": rtype.name}
        )

    def _tf_channel(self, topic: str):
        from foxglove.channels import FrameTransformChannel

        tf_topic = f"/{topic.strip('/').split('/')[0]}/tf"
        ch = self._tf.get(tf_topic)
        if ch is None:
            ch = self._tf[tf_topic] = FrameTransformChannel(tf_topic, context=self._ctx)
        return tf_topic, ch

    def _transform(self, topic: str, row, stamp: int) -> None:
        from foxglove.messages import FrameTransform, Quaternion, Timestamp, Vector3

        node = topic.strip("/").split("/")[0]
        q = [float(row[ATTITUDE.index(c)]) for c in ("qw", "qx", "qy", "qz")]
        if not all(map(math.isfinite, q)):
            return
        tf_topic, ch = self._tf_channel(topic)
        sec, nsec = divmod(stamp, 1_000_000_000)
        ch.log(
            FrameTransform(
                timestamp=Timestamp(sec=sec, nsec=nsec),
                parent_frame_id="ned",
                child_frame_id=f"{node}/body_frd",
                translation=Vector3(x=0.0, y=0.0, z=0.0),
                rotation=Quaternion(x=q[1], y=q[2], z=q[3], w=q[0]),
            ),
            log_time=stamp,
        )
        self.sent[tf_topic] = self.sent.get(tf_topic, 0) + 1

    def close(self) -> None:
        for ch in (*self._channels.values(), *self._tf.values()):
            try:
                ch.close()
            except Exception:  # a channel already gone with its server
                pass
        self.server.stop()
