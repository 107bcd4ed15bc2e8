"""Stand-ins for the devices of an online run: a pty pair for a serial board, a UDP sender on 127.0.0.1."""

from __future__ import annotations

import os
import socket
import threading
import time
import tty

import pytest

from fusionkit.plugins import Registry


class PtyDevice:
    """A pseudo-terminal pair: the test writes a device's lines into the master end at their rate, fusionkit
    reads the slave end (``self.port``) as a serial port. ``unplug()`` closes the master, as pulling the
    cable does to a USB serial adapter."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.port = os.ttyname(self.slave)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.written = 0

    def play(
        self,
        lines,
        rate: float,
        start_after: float = 0.0,
        unplug_after: float | None = None,
        stop_after: float | None = None,
    ) -> None:
        """Write ``lines`` (an iterable of bytes) at ``rate`` per second from a thread."""

        def run():
            time.sleep(start_after)
            t0 = time.monotonic()
            for k, line in enumerate(lines):
                if self._stop.is_set():
                    return
                el = time.monotonic() - t0
                if unplug_after is not None and el >= unplug_after:
                    self.unplug()
                    return
                if stop_after is not None and el >= stop_after:
                    return  # the device stays connected but sends nothing more (stalled)
                try:
                    os.write(self.master, line)
                except OSError:
                    return
                self.written += 1
                delay = t0 + (k + 1) / rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def unplug(self) -> None:
        if self.master is not None:
            os.close(self.master)
            self.master = None

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self.unplug()
        os.close(self.slave)


@pytest.fixture
def pty_device():
    devices = []

    def make() -> PtyDevice:
        d = PtyDevice()
        devices.append(d)
        return d

    yield make
    for d in devices:
        d.close()


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture(scope="module")
def registry():
    reg = Registry.load()
    assert not reg.errors, reg.errors
    return reg
