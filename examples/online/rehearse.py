"""Rehearse the paper's online setup without hardware: a simulated IMU board and GPS receiver on
pseudo-terminals, read by ``configs/online.yaml`` as if they were serial ports.

The paper's reference drive (``sim_vehicle``, test 1: still for 55 s, then driving) is turned into what
the devices send: the board's text lines at 50 Hz (board time in ms, deg/s, g, uT) and the receiver's
NMEA RMC + GGA sentences at 1 Hz, written into the master ends of two pty pairs at their rates. Then
``fusionkit run configs/online.yaml --realtime`` reads the slave ends, exactly as it would read
/dev/ttyUSB0 and /dev/ttyUSB1, and logs every stage. Add ``--live`` to watch it in Foxglove.

    python examples/online/rehearse.py                 # 60 s from t = 35 s of the drive
    python examples/online/rehearse.py --live          # and serve it at ws://127.0.0.1:8765
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import threading
import time
import tty
from functools import reduce
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
G0 = 9.80665


def drive(start: float, seconds: float):
    """The simulated drive's gyro, accel, mag (body FRD, canonical units) and GPS records in [start, start + seconds)."""
    from fusionkit.graph import parse_graph
    from fusionkit.plugins import Registry
    from fusionkit.runtime import instantiate

    text = f"name: sim\nnodes:\n  sim: {{plugin: sim_vehicle, params: {{preset: test1, seed: 1, duration: {start + seconds} s}}}}\n"
    nodes, _ = instantiate(parse_graph(text, Registry.load(), filename="rehearse"))
    streams = nodes["sim"].read(math.inf)
    return {k: c.split_at(start)[1] for k, c in streams.items()}


def board_lines(s, start: float) -> list[tuple[float, bytes]]:
    g, a, m = s["gyro"], s["accel"], s["mag"]
    deg = np.degrees(g.values)
    acc = a.values / G0
    out = []
    for k, t in enumerate(g.t):
        mx, my, mz = m.values[k] if k < len(m) else (math.nan,) * 3
        line = (
            f"{(t - start) * 1e3:.1f},{deg[k, 0]:.6f},{deg[k, 1]:.6f},{deg[k, 2]:.6f},"
            f"{acc[k, 0]:.6f},{acc[k, 1]:.6f},{acc[k, 2]:.6f},{mx:.4f},{my:.4f},{mz:.4f}\r\n"
        )
        out.append((t - start, line.encode()))
    return out


def nmea(body: str) -> bytes:
    return f"${body}*{reduce(lambda x, c: x ^ ord(c), body, 0):02X}\r\n".encode()


def gps_sentences(s, start: float) -> list[tuple[float, bytes]]:
    gps = s["gps"]
    out = []
    for t, (course, speed, _vn, _ve, _vd, valid) in zip(gps.t, gps.values):
        sod = 12 * 3600.0 + (t - start)
        hh, rem = divmod(sod, 3600.0)
        mm, ss = divmod(rem, 60.0)
        hms = f"{int(hh):02d}{int(mm):02d}{ss:05.2f}"
        status, q = ("A", 1) if valid > 0.5 else ("V", 0)
        out.append(
            (
                t - start,
                nmea(
                    f"GPRMC,{hms},{status},4807.038,N,01131.000,E,{speed / 0.514444:.2f},"
                    f"{math.degrees(course):.2f},230394,,"
                )
                + nmea(f"GPGGA,{hms},4807.038,N,01131.000,E,{q},08,0.9,545.4,M,46.9,M,,"),
            )
        )
    return out


def play(master: int, lines: list[tuple[float, bytes]], t0: float, stop: threading.Event) -> None:
    for t, line in lines:
        delay = t0 + t - time.monotonic()
        if delay > 0 and stop.wait(delay):
            return
        try:
            os.write(master, line)
        except OSError:
            return


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--start", type=float, default=35.0, help="where in the drive to start, s (still until 55 s)")
    ap.add_argument("--seconds", type=float, default=60.0, help="how long to run, s")
    ap.add_argument("--live", nargs="?", const="", metavar="HOST:PORT", help="also serve the run to Foxglove")
    ap.add_argument("-o", "--output", default="runs/online-rehearsal.mcap")
    args = ap.parse_args()

    s = drive(args.start, args.seconds + 5.0)
    board, gps = os.openpty(), os.openpty()
    for _, slave in (board, gps):
        tty.setraw(slave)
    cmd = [
        sys.executable,
        "-m",
        "fusionkit",
        "run",
        str(ROOT / "configs" / "online.yaml"),
        "--realtime",
        "-q",
        "-o",
        args.output,
        "--set",
        f"imu.port={os.ttyname(board[1])}",
        "--set",
        f"gps.port={os.ttyname(gps[1])}",
        "--set",
        f"imu.duration={args.seconds} s",
        "--set",
        f"gps.duration={args.seconds} s",
    ]
    if args.live is not None:
        cmd += ["--live", args.live] if args.live else ["--live"]
    proc = subprocess.Popen(cmd)
    time.sleep(2.0)  # fusionkit starts (imports, opens the ports) before the devices begin to talk
    stop = threading.Event()
    t0 = time.monotonic()
    threads = [
        threading.Thread(target=play, args=(board[0], board_lines(s, args.start), t0, stop), daemon=True),
        threading.Thread(target=play, args=(gps[0], gps_sentences(s, args.start), t0, stop), daemon=True),
    ]
    for th in threads:
        th.start()
    try:
        return proc.wait()
    finally:
        stop.set()
        for fd in (*board, *gps):
            os.close(fd)


if __name__ == "__main__":
    sys.exit(main())
