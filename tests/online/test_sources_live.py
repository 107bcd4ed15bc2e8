"""The live sources as a user runs them: a pty pair stands in for the IMU board and the GPS receiver, a
UDP sender on 127.0.0.1 for a networked board; unplugging, garbage and a stalled GPS included.

Every run is bounded (the sources' ``duration``, or the device going away without ``reconnect``); the
assertions are on what was received and how, with margins wide enough for a loaded machine.
"""

from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
import pytest
import yaml

from fusionkit.graph import parse_graph
from fusionkit.mcaplog import read_metadata, read_streams
from fusionkit.runtime import run_graph

from .conftest import free_udp_port
from .lines import GYRO_DEG_S, IMU_PARAMS, expected_velocity, gps_epochs, imu_lines, nmea

G0 = 9.80665


def graph(nodes: dict, name: str = "online") -> str:
    return yaml.safe_dump({"name": name, "nodes": nodes}, sort_keys=False)


def run(registry, text, tmp_path, log=True, **kw):
    g = parse_graph(text, registry, filename=str(tmp_path / "g.yaml"), base_dir=str(tmp_path))
    out = tmp_path / "run.mcap" if log else None
    return run_graph(g, registry, out, command=["test"], **kw), out


def imu_node(port: str, **extra) -> dict:
    return {"plugin": "serial", "params": {"port": port, **IMU_PARAMS, "duration": "2.5 s", **extra}}


def test_serial_board_on_a_pty_feeds_the_ekf(registry, pty_device, tmp_path):
    board = pty_device()
    board.play(imu_lines(), rate=100.0, start_after=0.3)
    text = graph(
        {
            "imu": imu_node(board.port),
            "ekf": {
                "plugin": "ekf",
                "inputs": {"gyro": "imu.gyro", "accel": "imu.accel"},
                "params": {"init_duration": "0.3 s"},
            },
        }
    )
    summary, out = run(registry, text, tmp_path)
    assert summary.status == "ok"
    logs = read_streams(out)
    gyro, accel, mag = logs["/imu/gyro"], logs["/imu/accel"], logs["/imu/mag"]
    # about 2.2 s of lines at 100 Hz; wide margins for a loaded machine
    assert 100 < len(gyro) <= 260, len(gyro)
    # units converted at the source: deg/s -> rad/s, g -> m/s^2, gauss -> uT
    np.testing.assert_allclose(gyro.values, np.tile(np.radians(GYRO_DEG_S), (len(gyro), 1)), rtol=1e-12)
    np.testing.assert_allclose(accel.values[0], [0.0, 0.0, -G0], rtol=1e-12)
    np.testing.assert_allclose(mag.values[0], [20.0, 0.0, 40.0], rtol=1e-12)
    # mag lines are every 4th: the empty fields are no records
    assert abs(len(mag) - len(gyro) / 4) <= 2
    # device time stamps keep the board's 10 ms spacing on the run clock, but where a line arrived later
    # than any before (the offset moves forward only then)
    dt = np.diff(gyro.t)
    assert np.all(dt >= 0.01 - 1e-9) and np.mean(np.abs(dt - 0.01) < 1e-9) > 0.75
    att = logs["/ekf/attitude"]
    assert len(att) > 50 and np.all(np.abs(att.values[:, :2]) < 0.05)  # level
    meta = read_metadata(out)
    assert "device's time stamps" in meta["clocks"]["imu"]
    rt = summary.realtime
    assert rt["windows"] > 50 and "ekf" in rt["latency"]


def test_unplugged_board_ends_the_source_with_a_warning(registry, pty_device, tmp_path):
    board = pty_device()
    board.play(imu_lines(), rate=100.0, start_after=0.2, unplug_after=0.8)
    text = graph(
        {
            "imu": imu_node(board.port, reconnect=False, duration="20 s"),
            "ekf": {
                "plugin": "ekf",
                "inputs": {"gyro": "imu.gyro", "accel": "imu.accel"},
                "params": {"init_duration": "0.2 s"},
            },
        }
    )
    t0 = time.monotonic()
    summary, out = run(registry, text, tmp_path)
    assert time.monotonic() - t0 < 10  # the run ended when the board went away, long before 20 s
    assert summary.status == "ok"
    assert summary.counters["imu"]["unplugged"] == 1
    assert any("went away" in w for w in summary.warnings["imu"]), summary.warnings
    assert read_metadata(out)["summary"]["status"] == "ok"  # the log is closed properly
    assert summary.samples["/imu/gyro"] > 20


def test_unplugged_board_with_reconnect_keeps_the_run_going(registry, pty_device, tmp_path):
    board = pty_device()
    board.play(imu_lines(), rate=100.0, start_after=0.2, unplug_after=0.6)
    text = graph({"imu": imu_node(board.port, duration="2 s", stall_timeout="0.3 s")})
    summary, _ = run(registry, text, tmp_path, log=False)
    assert summary.status == "ok"
    warnings = " ".join(summary.warnings["imu"])
    assert "reopening" in warnings and "nothing received" in warnings
    assert 1.9 <= summary.sim_seconds <= 3.0


def test_garbage_is_counted_and_quoted_never_raised(registry, pty_device, tmp_path):
    good = imu_lines()

    def mixed():
        for k, line in enumerate(good):
            if k % 10 == 5:
                yield b"\xff\xfe\x00\x17 noise\r\n"
            elif k % 10 == 7:
                yield b"1.0,2.0,oops\n"
            else:
                yield line

    board = pty_device()
    board.play(mixed(), rate=200.0, start_after=0.2)
    summary, out = run(registry, graph({"imu": imu_node(board.port, duration="1.5 s")}), tmp_path)
    c = summary.counters["imu"]
    n = summary.samples["/imu/gyro"]
    assert c["garbage"] >= 0.2 * n / 0.8 * 0.8 and n > 50
    quoted = [w for w in summary.warnings["imu"] if "garbage" in w]
    assert 1 <= len(quoted) <= 3 and ("oops" in " ".join(quoted) or "noise" in " ".join(quoted))
    g = read_streams(out)["/imu/gyro"]
    assert np.all(np.diff(g.t) > 0) and np.all(np.isfinite(g.values))


def test_udp_datagrams_stamped_at_reception(registry, tmp_path):
    port = free_udp_port()
    params = dict(
        IMU_PARAMS,
        fields=IMU_PARAMS["fields"].replace("t_ms,", ""),
        columns={k: v for k, v in IMU_PARAMS["columns"].items() if k != "t"},
        units={k: v for k, v in IMU_PARAMS["units"].items() if k != "t"},
    )
    text = graph({"imu": {"plugin": "udp", "params": {"port": port, **params, "duration": "1.5 s"}}})
    g = parse_graph(text, registry, filename=str(tmp_path / "g.yaml"), base_dir=str(tmp_path))
    stop = threading.Event()

    def send():
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        lines = imu_lines(with_time=False)
        time.sleep(0.3)
        while not stop.is_set():
            # two lines per datagram, then one, as boards batch them
            s.sendto(next(lines) + next(lines), ("127.0.0.1", port))
            s.sendto(next(lines), ("127.0.0.1", port))
            time.sleep(0.01)
        s.close()

    th = threading.Thread(target=send, daemon=True)
    th.start()
    try:
        summary = run_graph(g, registry, tmp_path / "udp.mcap", command=["test"])
    finally:
        stop.set()
        th.join()
    gyro = read_streams(tmp_path / "udp.mcap")["/imu/gyro"]
    assert len(gyro) > 60
    assert np.all(np.diff(gyro.t) > 0)  # lines of one datagram share its reception time: later ones dropped
    assert summary.counters["imu"].get("gyro.non_increasing", 0) > 0
    assert gyro.t[0] >= 0.0 and gyro.t[-1] < 1.6  # on the run clock, seconds since the run started
    meta = read_metadata(tmp_path / "udp.mcap")
    assert "host monotonic clock at reception" in meta["clocks"]["imu"]
    # the log's times are the time of day of the run: t = 0 s is the host's UTC clock at the start
    origin = meta["time_origins"]["imu"]
    assert "host's clock" in origin["how"] and abs(origin["unix_ns"] * 1e-9 - time.time()) < 120


def test_udp_port_in_use_is_a_clear_error(registry, tmp_path):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    try:
        text = graph({"imu": {"plugin": "udp", "params": {"port": port, **IMU_PARAMS, "duration": "1 s"}}})
        with pytest.raises(Exception) as info:
            run(registry, text, tmp_path, log=False)
        assert f"cannot listen on UDP 127.0.0.1:{port}" in str(info.value)
    finally:
        s.close()


def test_stalled_gps_warns_and_the_estimator_falls_back_to_the_magnetometer(registry, pty_device, tmp_path):
    board, gps = pty_device(), pty_device()
    board.play(imu_lines(), rate=100.0, start_after=0.2)
    gps.play(gps_epochs(rate=5.0), rate=5.0, start_after=0.2, stop_after=1.0)
    text = graph(
        {
            "imu": imu_node(board.port, duration="3 s"),
            "gps": {"plugin": "nmea", "params": {"port": gps.port, "duration": "3 s", "stall_timeout": "0.5 s"}},
            "course": {"plugin": "gps_course", "inputs": {"gps": "gps.gps"}, "params": {"min_speed": "2 m/s"}},
            "mag_heading": {"plugin": "tilt_heading", "inputs": {"mag": "imu.mag", "accel": "imu.accel"}},
            "ekf": {
                "plugin": "ekf",
                "inputs": {
                    "gyro": "imu.gyro",
                    "accel": "imu.accel",
                    "gps_heading": "course.heading",
                    "mag_heading": "mag_heading.heading",
                },
                "params": {"init_duration": "0.3 s", "aid_timeout": "0.5 s"},
            },
        }
    )
    summary, out = run(registry, text, tmp_path)
    assert summary.status == "ok"
    assert summary.counters["gps"]["stalls"] == 1
    assert any("nothing received" in w for w in summary.warnings["gps"])
    logs = read_streams(out)
    fix = logs["/gps/gps"]
    assert 2 <= len(fix) <= 8
    speed, vn, ve = expected_velocity(10.0, 30.0)
    np.testing.assert_allclose(fix.cols("speed", "vn", "ve")[0], [speed, vn, ve], rtol=1e-9)
    np.testing.assert_allclose(fix.col("course")[0], math.radians(30.0), rtol=1e-12)
    assert np.all(fix.col("valid") == 1.0) and np.all(np.isnan(fix.col("vd")))
    dt = np.diff(fix.t)  # the receiver's own time, 5 Hz (the offset moves forward only on a later arrival)
    assert np.all(dt >= 0.2 - 1e-6) and np.sum(np.abs(dt - 0.2) < 1e-6) >= len(dt) / 2
    # Eq. 9: GPS course while it comes, the magnetometer heading after the stall
    aid = logs["/ekf/innovation"].col("aid")
    t = logs["/ekf/innovation"].t
    t_gps_end = fix.t[-1]
    assert np.any(aid[t < t_gps_end] == 1.0)
    after = aid[t > t_gps_end + 0.6]  # past aid_timeout: the magnetometer (25 Hz) aids, GPS no more
    assert len(after) > 50 and not np.any(after == 1.0) and np.sum(after == 2.0) >= len(after) / 4 - 2


def test_nmea_log_file_as_a_recording(registry, tmp_path):
    lines = list(gps_epochs(rate=1.0, n=5, speed_kn=4.0, course_deg=350.0))
    rmc, gga = lines[2].split(b"\r\n")[:2]
    bad_checksum = rmc[:-2] + (b"00" if rmc[-2:] != b"00" else b"11") + b"\r\n" + gga + b"\r\n"
    body = (
        lines[0]
        + lines[1]
        + b"not nmea at all\r\n"
        + bad_checksum
        + lines[3]
        + nmea("GPGSV,1,1,01,01,40,083,46")
        + lines[4]
    )
    (tmp_path / "gps.nmea").write_bytes(body)
    text = graph({"gps": {"plugin": "nmea", "params": {"path": "gps.nmea"}}})
    summary, out = run(registry, text, tmp_path)
    gps = read_streams(out)["/gps/gps"]
    np.testing.assert_allclose(gps.t, [0.0, 1.0, 3.0, 4.0])  # the epoch with a bad RMC checksum is gone
    speed, vn, ve = expected_velocity(4.0, 350.0)
    np.testing.assert_allclose(gps.cols("speed", "vn", "ve"), np.tile([speed, vn, ve], (4, 1)), rtol=1e-9)
    fix = read_streams(out)["/gps/fix"]
    assert len(fix) == 5 and np.all(fix.cols("quality", "satellites") == [1.0, 8.0])
    np.testing.assert_allclose(fix.col("hdop"), 0.9)
    c = summary.counters["gps"]
    assert c["garbage"] == 2 and c["ignored"] == 1
    assert summary.fitted["gps"]["date"] == "1994-03-23"


def test_nmea_vtg_only_receiver_and_no_fix(registry, tmp_path):
    gga = [
        nmea(f"GPGGA,1200{k:02d}.00,4807.038,N,01131.000,E,{q},05,1.5,10.0,M,0.0,M,,") for k, q in enumerate((1, 1, 0))
    ]
    vtg = nmea("GPVTG,090.0,T,,M,2.0,N,3.7,K")
    (tmp_path / "v.nmea").write_bytes(b"".join(g + vtg for g in gga))
    summary, out = run(registry, graph({"gps": {"plugin": "nmea", "params": {"path": "v.nmea"}}}), tmp_path)
    gps = read_streams(out)["/gps/gps"]
    np.testing.assert_allclose(gps.t, [0.0, 1.0, 2.0])
    np.testing.assert_allclose(gps.col("speed"), 2.0 * 1852 / 3600)
    np.testing.assert_allclose(gps.col("course"), math.pi / 2)
    np.testing.assert_array_equal(gps.col("valid"), [1.0, 1.0, 0.0])  # GGA quality 0: no fix


def test_a_live_source_needs_real_time(registry, tmp_path):
    text = graph({"imu": imu_node("/dev/null-does-not-exist")})
    with pytest.raises(Exception) as info:
        run(registry, text, tmp_path, log=False, realtime=False)
    assert "runs in real time" in str(info.value)


def test_binary_frames_with_crc_resynchronise_after_garbage(registry, pty_device, tmp_path):
    import binascii
    import struct

    def frame(values, corrupt=False):
        payload = struct.pack("<10f", *values)
        crc = binascii.crc_hqx(payload, 0xFFFF)  # the standard library's CRC-16/CCITT-FALSE
        if corrupt:
            payload = payload[:-1] + bytes([payload[-1] ^ 0xFF])
        return b"\xa5\x5a" + payload + crc.to_bytes(2, "little")

    def frames():
        for k in range(100_000):
            v = [10.0 * k, 0.5, -0.25, 1.0, 0.0, 0.0, -1.0, 0.2, 0.0, 0.4]
            if k % 20 == 7:
                yield b"\x00junk\xa5"  # noise, with a false sync byte
            yield frame(v, corrupt=(k % 20 == 13))

    from fusionkit.sources._live import crc16_ccitt

    assert crc16_ccitt(b"123456789") == 0x29B1 == binascii.crc_hqx(b"123456789", 0xFFFF)
    board = pty_device()
    board.play(frames(), rate=200.0, start_after=0.2)
    summary, out = run(registry, graph({"imu": imu_node(board.port, duration="1.5 s", framing="binary")}), tmp_path)
    gyro = read_streams(out)["/imu/gyro"]
    assert len(gyro) > 80
    np.testing.assert_allclose(gyro.values, np.tile(np.radians(GYRO_DEG_S), (len(gyro), 1)), rtol=1e-6)
    # one frame in 20 fails its CRC: there the board's 10 ms spacing shows a 20 ms step
    dt = np.diff(gyro.t)
    skipped = int(np.sum(np.abs(dt - 0.02) < 1e-4))
    assert abs(skipped - len(dt) / 20) <= max(3, len(dt) / 40), (skipped, len(dt))
    assert summary.counters["imu"]["garbage"] >= 2 * skipped  # the CRC failures and the noise between frames
    assert np.all(np.diff(gyro.t) > 0)


def test_a_port_that_is_not_there_is_a_warning_once(registry, tmp_path):
    missing = str(tmp_path / "ttyUSB9")
    summary, _ = run(registry, graph({"imu": imu_node(missing, duration="1.2 s")}), tmp_path, log=False)
    opened = [w for w in summary.warnings["imu"] if "cannot open" in w]
    assert len(opened) == 1 and "trying again every 0.5 s" in opened[0] and "ttyUSB9" in opened[0]
    t0 = time.monotonic()
    summary, _ = run(registry, graph({"imu": imu_node(missing, duration="20 s", reconnect=False)}), tmp_path, log=False)
    assert time.monotonic() - t0 < 5 and summary.status == "ok"
    assert any("the source ends" in w for w in summary.warnings["imu"])
