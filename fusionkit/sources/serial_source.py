"""IMU boards on a serial port (``serial``) or sending UDP datagrams (``udp``): the line protocol.

One line per sample, fields separated by ``delimiter`` in the order ``fields`` names them (as a CSV
header would), ended by a newline; which fields give which stream, their units and the board's axes
are declared as the ``csv`` source declares them (``columns``, ``units``, ``body_frame``). Empty
fields are NaN (a magnetometer sampled more slowly leaves its fields empty). With a time field
(``columns.t``), records carry the board's time stamps shifted onto the run clock, else the host's
reception time (see :mod:`fusionkit.sources._live`). A UDP datagram holds one or more lines.
``framing: binary`` reads frames instead: the sync word 0xA5 0x5A, the fields as little-endian
float32 (or float64) in the order of ``fields``, a CRC-16/CCITT-FALSE of the values (little-endian);
a frame whose CRC fails is garbage, and the reader resynchronises on the next sync word.
"""

from __future__ import annotations

import socket
from typing import Any, Mapping

import numpy as np

from ..node import NodeContext, Param, Port
from ..records import Chunk
from ._live import LINE_OUTPUTS_DOC, LINE_PARAMS, LIVE_PARAMS, DeviceGone, LineLayout, LiveSource, split_frames

_READ_TIMEOUT = 0.02  # s: how long a read waits for bytes before the reader looks at its stop flag

_OUTPUTS = tuple(Port(k, k, required=False, doc=d) for k, d in LINE_OUTPUTS_DOC.items())


class _LineSource(LiveSource):
    outputs = _OUTPUTS

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.layout = LineLayout(self.p, f"node {ctx.name!r}")
        self.time_source = "device" if self.layout.has_time else "host"

    def _parse_line(self, line: str, t_rx: float):
        t, row = self.layout.parse(line)
        return self.layout.records(t, row)

    def _split(self, buf: bytes):
        if self.p["framing"] == "text":
            return super()._split(buf)
        return split_frames(buf, len(self.layout.fields), 4 if self.p["binary_type"] == "float32" else 8)

    def _parse_item(self, item, t_parse: float):
        if self.p["framing"] == "text":
            return super()._parse_item(item, t_parse)
        t, row = self.layout.from_values(item)
        return self.layout.records(t, row)

    def _to_chunks(self, port: str, t: np.ndarray, rows: list) -> Chunk:
        return self.layout.chunk(port, t, rows)


class SerialSource(_LineSource):
    """An IMU board on a serial port, its line protocol declared like a CSV file's columns."""

    name = "serial"
    summary = "IMU board on a serial port (pyserial): one text line per sample, columns and units declared"
    params = (
        Param("port", "str", doc="the serial device (/dev/ttyUSB0, COM3) or a pyserial URL (socket://host:port)"),
        Param("baudrate", "int", 115200, minimum=50),
        *LINE_PARAMS,
        *LIVE_PARAMS,
    )

    def describe(self) -> str:
        return f"serial port {self.p['port']}"

    def _open(self) -> None:
        import serial

        self._dev = serial.serial_for_url(self.p["port"], baudrate=self.p["baudrate"], timeout=_READ_TIMEOUT)

    def _read_bytes(self) -> bytes:
        dev = self._dev
        data = dev.read(max(1, dev.in_waiting))
        return data

    def _close_device(self) -> None:
        dev = getattr(self, "_dev", None)
        if dev is not None:
            self._dev = None
            dev.close()


class UdpSource(_LineSource):
    """An IMU board sending UDP datagrams of the same line protocol (one or more lines each)."""

    name = "udp"
    summary = "IMU board sending UDP datagrams of text lines, columns and units declared"
    params = (
        Param("host", "str", "127.0.0.1", doc="the address to listen on (0.0.0.0: every interface)"),
        Param("port", "int", minimum=1, maximum=65535, doc="the UDP port to listen on"),
        *LINE_PARAMS,
        *LIVE_PARAMS,
    )

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        # bound now, so a port in use is an error before the run starts, and no datagram sent after
        # the graph is built is lost
        self._sock = self._bind()

    def describe(self) -> str:
        return f"UDP {self.p['host']}:{self.p['port']}"

    def _bind(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((self.p["host"], self.p["port"]))
        except OSError as exc:
            s.close()
            raise ValueError(
                f"node {self.ctx.name!r}: cannot listen on UDP {self.p['host']}:{self.p['port']}: {exc.strerror or exc}"
            ) from None
        s.settimeout(_READ_TIMEOUT)
        return s

    def _open(self) -> None:
        if self._sock is None:
            self._sock = self._bind()

    def _read_bytes(self) -> bytes:
        if self._sock is None:
            raise DeviceGone("the socket is closed")
        try:
            data, _ = self._sock.recvfrom(65535)
        except TimeoutError:
            return b""
        if self.p["framing"] == "binary":
            return data
        return data if data.endswith(b"\n") else data + b"\n"  # a datagram ends its last line

    def _close_device(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
