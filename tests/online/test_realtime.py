"""Real-time runs: a recording replayed at its rate gives the batch run's estimates; Ctrl-C ends a live
run with its log closed; the live view serves the stages to a Foxglove WebSocket client."""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from fusionkit.graph import parse_graph
from fusionkit.mcaplog import read_metadata, read_streams
from fusionkit.runtime import run_graph

from .conftest import free_udp_port
from .lines import IMU_PARAMS

ROOT = Path(__file__).resolve().parents[2]


def write_recording(path: Path, seconds: float = 2.0, rate: float = 100.0) -> None:
    """A CSV recording of a body rolling slowly: gyro (rad/s) and specific force (m/s^2), FRD."""
    t = np.arange(0.0, seconds, 1.0 / rate)
    roll = 0.2 * np.sin(0.8 * t)
    gyro = np.column_stack([0.16 * np.cos(0.8 * t), np.zeros_like(t), np.zeros_like(t)])
    g = 9.80665
    accel = np.column_stack([np.zeros_like(t), -g * np.sin(roll), -g * np.cos(roll)])
    rows = np.column_stack([t, gyro, accel])
    np.savetxt(path, rows, delimiter=",", header="t,gx,gy,gz,ax,ay,az", comments="", fmt="%.17g")


RECORDED = {
    "name": "replay",
    "nodes": {
        "rec": {
            "plugin": "csv",
            "params": {
                "path": "rec.csv",
                "columns": {"t": "t", "gyro": ["gx", "gy", "gz"], "accel": ["ax", "ay", "az"]},
            },
        },
        "ekf": {
            "plugin": "ekf",
            "inputs": {"gyro": "rec.gyro", "accel": "rec.accel"},
            "params": {"backend": "c", "init_duration": "0.2 s"},
        },
    },
}


def test_paced_replay_gives_the_batch_estimates_at_the_recordings_rate(registry, tmp_path):
    write_recording(tmp_path / "rec.csv", seconds=1.5)
    g = parse_graph(yaml.safe_dump(RECORDED), registry, filename=str(tmp_path / "g.yaml"), base_dir=str(tmp_path))
    batch = run_graph(g, registry, tmp_path / "batch.mcap", command=["test"])
    t0 = time.monotonic()
    rt = run_graph(g, registry, tmp_path / "rt.mcap", command=["test"], realtime=True, window=0.02)
    wall = time.monotonic() - t0
    assert wall >= 1.45  # paced: 1.5 s of data take 1.5 s
    a = read_streams(tmp_path / "batch.mcap")["/ekf/attitude"]
    b = read_streams(tmp_path / "rt.mcap")["/ekf/attitude"]
    np.testing.assert_array_equal(a.t, b.t)  # the window length does not change the result
    np.testing.assert_array_equal(a.values, b.values)
    assert batch.realtime is None
    info = rt.realtime
    assert info["window_s"] == 0.02 and info["windows"] >= 70
    lat = info["latency"]["ekf"]
    assert lat["n"] == len(b)
    # an estimate leaves at most a window after its sample plus the work (bounds for a loaded machine)
    assert 0.0 <= lat["median_ms"] <= lat["p99_ms"] <= lat["max_ms"] < 1000.0
    meta = read_metadata(tmp_path / "rt.mcap")
    assert "replayed at the recording's rate" in meta["clocks"]["rec"]
    assert meta["realtime"] == {"window_s": 0.02}


def _terminal_signals() -> None:
    """In the child before exec: SIGINT handled by default and no signal blocked, as a shell starts a command.
    A disposition or mask that an earlier test left in this test process (a library's threads, a C extension)
    would otherwise be inherited through fork and exec, and a SIGINT that is ignored or blocked never reaches
    the run (the Ctrl-C test hung in 2 of 4 full suites of a clean clone, never alone)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_SETMASK, [])


def cli(*args, **kw):
    # faulthandler: a run that hangs is sent SIGABRT by the tests and dumps every thread's stack to stderr
    env = dict(os.environ, PYTHONUNBUFFERED="1", PYTHONFAULTHANDLER="1")
    return subprocess.Popen(
        [sys.executable, "-m", "fusionkit", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        preexec_fn=_terminal_signals,
        **kw,
    )


def _signal_state(pid: int) -> str:
    """Process ``pid``'s blocked, ignored and caught signal masks (a SIGINT blocked or ignored by inheritance from
    the test process would never reach the run)."""
    try:
        lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    except OSError:
        return "no /proc status"
    return ", ".join(line.replace("\t", " ") for line in lines if line.startswith(("SigBlk", "SigIgn", "SigCgt")))


def test_ctrl_c_ends_a_live_run_cleanly_with_its_log_closed(tmp_path):
    port = free_udp_port()
    params = dict(
        IMU_PARAMS,
        fields=IMU_PARAMS["fields"].replace("t_ms,", ""),
        columns={k: v for k, v in IMU_PARAMS["columns"].items() if k != "t"},
        units={k: v for k, v in IMU_PARAMS["units"].items() if k != "t"},
    )
    g = {
        "name": "udp_live",
        "nodes": {
            "imu": {"plugin": "udp", "params": {"port": port, **params}},
            "ekf": {
                "plugin": "ekf",
                "inputs": {"gyro": "imu.gyro", "accel": "imu.accel"},
                "params": {"init_duration": "0.2 s"},
            },
        },
    }
    (tmp_path / "g.yaml").write_text(yaml.safe_dump(g))
    out = tmp_path / "live.mcap"
    proc = cli("run", str(tmp_path / "g.yaml"), "-o", str(out), "--realtime", "10ms", "-q", cwd=tmp_path)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    line = b"0.5,-0.25,1.0,0.0,0.0,-1.0,0.2,0.0,0.4\n"
    t0 = time.monotonic()
    try:
        from fusionkit.log import partial_path

        while not partial_path(out).exists() and time.monotonic() - t0 < 60 and proc.poll() is None:
            time.sleep(0.05)  # start-up: the log is opened (under its .partial name) when the run begins
        assert partial_path(out).exists(), proc.communicate()[1] if proc.poll() is not None else "no log after 60 s"
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:  # about 2 s of data at 200 Hz
            s.sendto(line, ("127.0.0.1", port))
            time.sleep(0.005)
        signals = _signal_state(proc.pid)
        proc.send_signal(signal.SIGINT)
        try:
            # generous: a loaded 2-core machine (CI beside other jobs) has made the clean end take over 20 s
            stdout, stderr = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)  # faulthandler's stacks
            try:
                _, late = proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                _, late = proc.communicate()
            here = _signal_state(os.getpid())
            pytest.fail(
                f"the run did not end within 60 s of its SIGINT (the run: {signals}; this test process: {here}); "
                f"its stderr:\n{late}"
            )
    finally:
        s.close()
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    from fusionkit.log import partial_path

    kept = partial_path(out)  # a run that did not end ok keeps its log under the .partial name
    meta = read_metadata(kept)
    assert meta["summary"]["status"] == "interrupted"
    assert len(read_streams(kept)["/ekf/attitude"]) > 20


# ------------------------------------------------------------------------------------------------
# the live view: a WebSocket client as the Foxglove app is one
# ------------------------------------------------------------------------------------------------


def _varint(b: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        c = b[i]
        i += 1
        value |= (c & 0x7F) << shift
        shift += 7
        if not c & 0x80:
            return value, i


def decode_protobuf(b: bytes) -> dict[int, list]:
    """The protobuf wire format, by hand (an independent reading of what foxglove-sdk encodes):
    field number -> values (ints for varints, floats for 64-bit, bytes for length-delimited)."""
    out: dict[int, list] = {}
    i = 0
    while i < len(b):
        key, i = _varint(b, i)
        field, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(b, i)
        elif wire == 1:
            v = struct.unpack_from("<d", b, i)[0]
            i += 8
        elif wire == 2:
            n, i = _varint(b, i)
            v = b[i : i + n]
            i += n
        elif wire == 5:
            v = struct.unpack_from("<f", b, i)[0]
            i += 4
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(field, []).append(v)
    return out


def decode_frame_transform(b: bytes) -> dict:
    """foxglove.FrameTransform: 1 timestamp {1 sec, 2 nsec}, 2 parent_frame_id, 3 child_frame_id,
    4 translation {1 x, 2 y, 3 z}, 5 rotation {1 x, 2 y, 3 z, 4 w}."""
    f = decode_protobuf(b)
    ts = decode_protobuf(f[1][0]) if 1 in f else {}
    rot = decode_protobuf(f[5][0])
    return {
        "sec": ts.get(1, [0])[0],
        "nsec": ts.get(2, [0])[0],
        "parent": f[2][0].decode(),
        "child": f[3][0].decode(),
        "q": [rot.get(k, [0.0])[0] for k in (4, 1, 2, 3)],
    }


def free_tcp_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_live_view_serves_the_attitude_to_a_foxglove_websocket_client(tmp_path):
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    # 300 s, so that a run slowed by a loaded machine is still going when the client subscribes; Ctrl-C
    # ends it once the client has its messages
    write_recording(tmp_path / "rec.csv", seconds=300.0)
    (tmp_path / "g.yaml").write_text(yaml.safe_dump(RECORDED))
    port = free_tcp_port()
    args = ["run", str(tmp_path / "g.yaml"), "--no-log", "-q", "--live", f"127.0.0.1:{port}"]
    proc = cli(*args, "--realtime", cwd=tmp_path)
    got_tf, got_json = [], []
    try:
        ws = None
        t0 = time.monotonic()
        while ws is None and time.monotonic() - t0 < 20:
            try:
                ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=2)
            except OSError:
                time.sleep(0.1)
        assert ws is not None, proc.stderr.read() if proc.poll() is not None else "no server"
        with ws:
            assert ws.subprotocol == "foxglove.sdk.v1"
            channels: dict[str, dict] = {}
            subscribed = False
            t0 = time.monotonic()
            while time.monotonic() - t0 < 30 and (len(got_tf) < 5 or len(got_json) < 5):
                try:
                    msg = ws.recv(timeout=1.0)
                except TimeoutError:
                    continue
                except ConnectionClosed:  # the run ended, and its server with it
                    break
                if isinstance(msg, str):
                    d = json.loads(msg)
                    if d["op"] == "advertise":
                        for c in d["channels"]:
                            channels[c["topic"]] = c
                    if not subscribed and {"/ekf/tf", "/ekf/attitude"} <= set(channels):
                        ws.send(
                            json.dumps(
                                {
                                    "op": "subscribe",
                                    "subscriptions": [
                                        {"id": 1, "channelId": channels["/ekf/tf"]["id"]},
                                        {"id": 2, "channelId": channels["/ekf/attitude"]["id"]},
                                    ],
                                }
                            )
                        )
                        subscribed = True
                    continue
                op, sub, log_time = struct.unpack_from("<BIQ", msg)
                assert op == 1
                payload = msg[13:]
                (got_tf if sub == 1 else got_json).append((log_time, payload))
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
    assert channels["/ekf/tf"]["schemaName"] == "foxglove.FrameTransform"
    assert channels["/ekf/tf"]["encoding"] == "protobuf"
    assert channels["/ekf/attitude"]["schemaName"] == "fusionkit.attitude"
    assert {"/rec/gyro", "/rec/accel", "/ekf/innovation"} <= set(channels)  # every stage is served
    assert len(got_tf) >= 5 and len(got_json) >= 5
    by_time = {lt: json.loads(p) for lt, p in got_json}
    matched = 0
    for lt, p in got_tf:
        tf = decode_frame_transform(p)
        assert tf["parent"] == "ned" and tf["child"] == "ekf/body_frd"
        assert tf["sec"] * 1_000_000_000 + tf["nsec"] == lt
        assert math.isclose(sum(x * x for x in tf["q"]), 1.0, rel_tol=1e-9)
        if lt in by_time:  # the same record on both topics: the same rotation
            a = by_time[lt]
            np.testing.assert_allclose(tf["q"], [a["qw"], a["qx"], a["qy"], a["qz"]], rtol=0, atol=1e-15)
            matched += 1
    assert matched >= 3
    # decimated to the viewer's rate: at most about 30 messages a second per topic
    times = np.array([lt for lt, _ in got_json], float) * 1e-9
    assert len(times) / max(times[-1] - times[0], 1e-3) < 45
