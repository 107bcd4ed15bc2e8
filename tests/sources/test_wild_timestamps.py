"""One record with an absurd timestamp (a damaged ULog payload: ULog has no CRC; a corrupt CSV cell).

Before: the non-increasing rule kept the wild record and dropped every record after it (all were "before" it),
and the runtime then stepped one empty window after another up to the wild time (1e9 windows of 1 s: a
hang). Now a record stamped far ahead of the records on both sides of it is dropped with a warning that
names the stream, the row and the value, and the runtime jumps over windows no source has a record in, so
a wild stamp that is kept (the recording's last record: nothing after it tells it from a real pause) costs
one window.
"""

import re
import struct
import time

import numpy as np
import pytest

from fusionkit.graph import parse_graph
from fusionkit.node import NodeContext
from fusionkit.plugins import Registry
from fusionkit.runtime import run_graph
from fusionkit.sanitize import BadRecordError
from fusionkit.sources.csv_source import CsvSource
from fusionkit.sources.ulog import ULogSource

CSV_GRAPH = """\
name: wild
chunk: 1 s
nodes:
  imu:
    plugin: csv
    params:
      path: imu.csv
      block_rows: BLOCK
      columns: {t: time, gyro: [gx, gy, gz], accel: [ax, ay, az], mag: [mx, my, mz]}
  mekf:
    plugin: mekf
    inputs: {gyro: imu.gyro, accel: imu.accel, mag: imu.mag}
"""
ULOG_GRAPH = """\
name: wild_ulog
chunk: 1 s
nodes:
  px4:
    plugin: ulog
    params: {path: PATH, block_rows: BLOCK}
  mekf:
    plugin: mekf
    inputs: {gyro: px4.gyro, accel: px4.accel, mag: px4.mag}
"""
N = 2000  # rows at 100 Hz


@pytest.fixture(scope="module")
def registry():
    return Registry.load()


def write_csv(path, t, keep=None):
    """A level IMU at rest, gyro noise drawn for ``len(t)`` rows; ``keep``: only those rows (as if the others
    had never been recorded)."""
    n = len(t)
    rng = np.random.default_rng(5)
    g = 1e-3 * rng.standard_normal((n, 3))
    if keep is not None:
        t, g, n = t[keep], g[keep], int(np.count_nonzero(keep))
    a = np.tile([0.0, 0.0, -9.81], (n, 1))
    m = np.tile([20.0, 0.0, 40.0], (n, 1))
    rows = np.column_stack([t, g, a, m])
    lines = ["time,gx,gy,gz,ax,ay,az,mx,my,mz"] + [",".join(repr(float(x)) for x in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def run_csv(registry, tmp_path, t, block_rows=1 << 17, chunk=None, keep=None):
    write_csv(tmp_path / "imu.csv", t, keep)
    text = CSV_GRAPH.replace("BLOCK", str(block_rows))
    g = parse_graph(text, registry, filename=str(tmp_path / "g.yaml"), base_dir=str(tmp_path))
    taps = []
    got: dict = {}
    taps.append(lambda topic, ch: got.setdefault(topic, []).append(ch))
    t0 = time.perf_counter()
    summary = run_graph(g, registry, None, chunk_seconds=chunk, taps=taps)
    return summary, time.perf_counter() - t0, got


def times(got, topic):
    return np.concatenate([c.t for c in got[topic]])


@pytest.mark.parametrize("block_rows", [1 << 17, 16, 1001])
def test_one_absurd_stamp_in_a_csv_is_dropped_and_named(registry, tmp_path, block_rows):
    # 1001: the wild row (1000) is the last of the first block, told from a real jump by the next block only
    t = np.arange(N) * 0.01
    t[1000] = 1e9
    summary, wall, got = run_csv(registry, tmp_path, t, block_rows)
    assert summary.status == "ok" and wall < 5.0, wall  # it stepped 1e9 windows of 1 s before
    c = summary.counters["imu"]
    assert c["gyro.time_ahead"] == 1 and c["accel.time_ahead"] == 1 and c["mag.time_ahead"] == 1
    assert "gyro.non_increasing" not in c  # the records after it are kept, not dropped as "before" it
    assert summary.samples["/imu/gyro"] == N - 1
    np.testing.assert_array_equal(times(got, "/imu/gyro"), np.delete(t, 1000))
    # the estimates are those of the recording without the damaged row: nothing else is lost
    (tmp_path / "clean").mkdir()
    keep = np.ones(N, bool)
    keep[1000] = False
    _, _, clean = run_csv(registry, tmp_path / "clean", t, block_rows, keep=keep)
    for topic in clean:
        np.testing.assert_array_equal(times(got, topic), times(clean, topic))
        np.testing.assert_array_equal(
            np.concatenate([c.values for c in got[topic]]), np.concatenate([c.values for c in clean[topic]])
        )
    w = [x for x in summary.warnings["imu"] if "'gyro'" in x]
    assert len(w) == 1, summary.warnings
    assert (
        "stream 'gyro': 1 record(s) stamped far ahead of the recording around them, dropped (a damaged timestamp); "
        f"the first at row {1000 % block_rows}: timestamp 1000000000.0 s" in w[0]  # a row of its block
    )
    assert "gap limit (5 x the median interval 0.01 s = 0.05 s)" in w[0] and "(t = 10.01 s)" in w[0]
    assert "warning: imu: stream 'gyro': 1 record(s) stamped far ahead" in summary.text()


def test_a_run_of_wild_stamps_and_a_wild_stamp_behind(registry, tmp_path):
    t = np.arange(N) * 0.01
    t[500:503] = 5e8 + np.arange(3) * 0.01  # three in a row far ahead
    t[1500] = -3e8  # one far behind: not after the previous, dropped as before
    summary, wall, got = run_csv(registry, tmp_path, t)
    c = summary.counters["imu"]
    assert c["gyro.time_ahead"] == 3 and c["gyro.non_increasing"] == 1
    np.testing.assert_array_equal(times(got, "/imu/gyro"), np.delete(t, [500, 501, 502, 1500]))
    assert any("row 500 (the first of 3 in a row): timestamp 500000000.0 s" in w for w in summary.warnings["imu"])


def test_a_backward_jump_without_a_forward_one_is_unchanged(registry, tmp_path):
    # the clock steps back by 4 s and goes on: the 4 s repeated are dropped (the earlier records are kept)
    t = np.arange(N) * 0.01
    t[1000:] -= 4.0
    summary, _, got = run_csv(registry, tmp_path, t)
    c = summary.counters["imu"]
    assert "gyro.time_ahead" not in c and c["gyro.non_increasing"] == 400


def test_a_wild_last_stamp_is_kept_as_a_gap_and_costs_one_window(registry, tmp_path):
    # nothing after it: a wild stamp and a real pause look the same; kept, warned as a gap naming it
    t = np.arange(N) * 0.01
    t[-1] = 1e9
    summary, wall, got = run_csv(registry, tmp_path, t)
    assert summary.status == "ok" and wall < 5.0, wall
    assert summary.samples["/imu/gyro"] == N
    np.testing.assert_array_equal(times(got, "/imu/gyro"), t)
    assert any(
        "stream 'gyro': 1 gap(s), the first of 999999980.020 s, from the record at t = 19.980000 s to the one at "
        "t = 1000000000.000000 s" in w
        for w in summary.warnings["imu"]
    ), summary.warnings
    assert summary.sim_seconds == pytest.approx(1e9)


def test_skipping_empty_windows_gives_the_results_of_one_window(registry, tmp_path):
    # a real pause of ~1e6 s inside the recording: the 1 s windows jump over it; the estimates are those of a
    # run in one window (the results never depend on the window length)
    t = np.concatenate([np.arange(N // 2) * 0.01, 1e6 + np.arange(N // 2) * 0.01])
    s1, wall, got1 = run_csv(registry, tmp_path, t)
    s2, _, got2 = run_csv(registry, tmp_path, t, chunk=1e7)
    assert wall < 5.0
    assert s1.samples == s2.samples and s1.samples["/mekf/attitude"] == N - 1
    for topic in got2:
        a = np.concatenate([c.values for c in got1[topic]])
        b = np.concatenate([c.values for c in got2[topic]])
        np.testing.assert_array_equal(times(got1, topic), times(got2, topic))
        np.testing.assert_array_equal(a, b)


def test_the_fail_policy_stops_at_the_wild_record(make_node, tmp_path):
    t = np.arange(200) * 0.01
    t[50] = 1e12
    path = write_csv(tmp_path / "imu.csv", t)
    cols = {"t": "time", "gyro": ["gx", "gy", "gz"], "accel": ["ax", "ay", "az"], "mag": ["mx", "my", "mz"]}
    with pytest.raises(BadRecordError, match=r"stream 'gyro', row 50: timestamp 1000000000000.0 s"):
        make_node(CsvSource, path=str(path), columns=cols, policy="fail")


def ulog_with_stamp(data: bytes, topic: str, k: int, stamp_us: int) -> bytes:
    """The ULog ``data`` with the ``k``-th data message of ``topic`` stamped ``stamp_us`` (its first field)."""
    buf = bytearray(data)
    names: dict[int, str] = {}
    seen = 0
    pos = 16  # the file header
    while pos + 3 <= len(buf):
        size, kind = struct.unpack_from("<HB", buf, pos)
        body = pos + 3
        if kind == ord("A"):  # subscription: multi id, message id, topic name
            _, msg_id = struct.unpack_from("<BH", buf, body)
            names[msg_id] = bytes(buf[body + 3 : body + size]).decode()
        elif kind == ord("D") and names.get(struct.unpack_from("<H", buf, body)[0]) == topic:
            if seen == k:
                struct.pack_into("<Q", buf, body + 2, stamp_us)
                return bytes(buf)
            seen += 1
        pos = body + size
    raise AssertionError(f"no data message {k} of {topic!r}")


@pytest.mark.parametrize("block_rows", [1 << 17, 97])
def test_a_damaged_ulog_stamp_is_dropped_and_the_run_ends(registry, fixtures_dir, tmp_path, block_rows):
    good = (fixtures_dir / "px4" / "sample_log_small.ulg").read_bytes()
    params = {p.name: p.default for p in ULogSource.params if not p.required}
    clean = ULogSource({**params, "path": str(fixtures_dir / "px4" / "sample_log_small.ulg")}, NodeContext("px4"))
    gyro = clean.stream("gyro")
    wild_us = clean.t0 + 10**15  # 31 years after the log's start
    path = tmp_path / "wild.ulg"
    path.write_bytes(ulog_with_stamp(good, "sensor_combined", 300, wild_us))
    g = parse_graph(
        ULOG_GRAPH.replace("PATH", str(path)).replace("BLOCK", str(block_rows)),
        registry,
        filename=str(tmp_path / "g.yaml"),
        base_dir=str(tmp_path),
    )
    got: dict = {}
    t0 = time.perf_counter()
    summary = run_graph(g, registry, None, taps=[lambda topic, ch: got.setdefault(topic, []).append(ch)])
    # stepping the 31 years window by window would take days: a minute tells a hang from a loaded machine
    assert summary.status == "ok" and time.perf_counter() - t0 < 60.0
    c = summary.counters["px4"]
    assert c["gyro.time_ahead"] == 1 and c["accel.time_ahead"] == 1
    np.testing.assert_array_equal(times(got, "/px4/gyro"), np.delete(gyro.t, 300))
    assert summary.samples["/mekf/attitude"] == len(gyro) - 2  # the first gyro sample starts the clock
    text = summary.text()
    assert "warning: px4: stream 'gyro': 1 record(s) stamped far ahead of the recording around them" in text
    # the row counts from its block's start (a block holds block_rows messages of every topic)
    row = r"300" if block_rows > len(good) else r"\d+"
    assert re.search(rf"the first at row {row}: timestamp {re.escape(repr((wild_us - clean.t0) * 1e-6))} s", text)
