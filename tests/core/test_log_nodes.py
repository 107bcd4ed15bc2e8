"""Stage log 4: one message per node and time for the ports of a node that share their times (channel
``/<node>``), the other ports on their own channels; what a chunk's ports do not share (a window staged in
part, a member without records) goes on the port channels. Every port reads back bit for bit, alike by
read_log, the chunk walker and the mcap ROS 2 decoder (which shares no code with fusionkit), and the
readers dispatch on the format's version."""

from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from fusionkit.log import ChunkWalker, StageLogger, encoding, log_info, read_log
from fusionkit.log.reader import log_version
from fusionkit.records import ACCEL, ATTITUDE, GYRO, Chunk
from fusionkit.timebase import DEFAULT_EPOCH_NS

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "logs"


def awkward(rng, n, k):
    v = rng.standard_normal((n, k)) * 10.0 ** rng.integers(-300, 300, size=(n, k))
    v[1, 0], v[2, -1], v[3, 0], v[4, 0] = -0.0, np.nan, np.inf, 5e-324
    return v


def attitudes(rng, n):
    q = rng.standard_normal((n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return np.column_stack([rng.standard_normal((n, 3)), q])


def streams(rng, n=2000, rate=100.0):
    """A source node whose gyro, accel and reference share their times and whose gps runs at 1 Hz, and a
    one-port estimator node that starts later."""
    t = np.arange(n) / rate - 1.5
    t[7] = -0.0 if t[7] == 0.0 else t[7]
    tg = t[::100]
    te = t[300:]
    return {
        "/src/gyro": Chunk(GYRO, t, awkward(rng, n, 3)),
        "/src/accel": Chunk(ACCEL, t.copy(), awkward(rng, n, 3)),
        "/src/gps_like": Chunk(GYRO, tg, rng.standard_normal((len(tg), 3))),
        "/src/reference": Chunk(ATTITUDE, t.copy(), attitudes(rng, n)),
        "/est/attitude": Chunk(ATTITUDE, te, attitudes(rng, len(te))),
    }


def write(path, data, window=0.37, chunk_size=6000, skip=None, **kw):
    """Log ``data`` in windows of ``window`` s, as the runtime does (every port of a window in turn); ``skip``:
    (topic, first, last) windows in which that port logs nothing."""
    t0 = min(float(c.t[0]) for c in data.values())
    t1 = max(float(c.t[-1]) for c in data.values())
    edges = np.arange(t0, t1 + window, window)
    logged: dict[str, list[Chunk]] = {}
    with StageLogger(path, {"graph": {"name": "nodes"}}, chunk_size=chunk_size, **kw) as log:
        for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
            for topic, ch in data.items():
                if skip and topic == skip[0] and skip[1] <= k <= skip[2]:
                    continue
                i, j = np.searchsorted(ch.t, [a, b], side="left")
                if j > i:
                    log.log(topic, ch.slice(int(i), int(j)))
                    logged.setdefault(topic, []).append(ch.slice(int(i), int(j)))
        log.close({"status": "ok"})
    return {
        t: Chunk(p[0].rtype, np.concatenate([c.t for c in p]), np.vstack([c.values for c in p]))
        for t, p in logged.items()
    }


def assert_same(got: dict[str, Chunk], want: dict[str, Chunk]):
    assert set(got) == set(want)
    for topic, ch in want.items():
        assert got[topic].rtype.columns == ch.rtype.columns, topic
        assert got[topic].t.tobytes() == ch.t.tobytes(), topic
        assert got[topic].values.tobytes() == ch.values.tobytes(), topic


def walked(path, topics):
    out: dict[str, list] = {}
    for _, batch in ChunkWalker(path, topics).batches():
        for topic, (ch, _) in batch.items():
            out.setdefault(topic, []).append(ch)
    return {
        t: Chunk(parts[0].rtype, np.concatenate([c.t for c in parts]), np.vstack([c.values for c in parts]))
        for t, parts in out.items()
    }


def channel_counts(path):
    with open(path, "rb") as fh:
        summary = make_reader(fh, validate_crcs=True).get_summary()
    counts = summary.statistics.channel_message_counts
    return {ch.topic: counts.get(cid, 0) for cid, ch in summary.channels.items()}, summary


@pytest.mark.parametrize("seed", range(2))
def test_the_ports_a_node_shares_times_on_are_one_message_read_back_bit_for_bit(tmp_path, seed):
    data = streams(np.random.default_rng(seed))
    path = tmp_path / "x.mcap"
    assert_same(write(path, data), data)
    c = read_log(path)
    assert c.metadata["fusionkit.log"]["version"] == 4 and log_version(c.metadata) == 4
    assert not c.damage and not c.truncated and c.status == "ok"
    assert_same(c.streams, data)
    for topic, ch in data.items():
        assert np.array_equal(c.log_times[topic], np.round(ch.t * 1e9).astype(np.int64) + DEFAULT_EPOCH_NS)
    counts, summary = channel_counts(path)
    # gyro, accel and reference in one message per time (after the first windows, which tell which ports share
    # their times); gps_like (other times) and the one-port node apart
    n = len(data["/src/gyro"])
    assert counts["/src"] > 0.9 * n and counts["/src"] + counts.get("/src/gyro", 0) == n
    assert counts["/src/gps_like"] == len(data["/src/gps_like"])
    assert counts["/est/attitude"] == len(data["/est/attitude"])
    assert "/src/reference_tf" in counts and "/est/attitude_tf" in counts
    # the windows were staged in part at many chunk ends: what the members did not share waited, nothing else
    # went on the port channels after the group formed
    assert counts.get("/src/accel", 0) == n - counts["/src"] and summary.statistics.chunk_count > 20
    schema = summary.schemas[next(ch.schema_id for ch in summary.channels.values() if ch.topic == "/src")]
    assert schema.name == encoding.node_msg_type_name("src") == "fusionkit_msgs/msg/SrcNode"
    # the mcap ROS 2 decoder reads the node message: every port's fields under <port>_<field>
    with open(path, "rb") as fh:
        msgs = [m for *_, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(["/src"])]
    assert np.array([m.t for m in msgs]).tobytes() == data["/src/gyro"].t[n - len(msgs) :].tobytes()
    for port in ("gyro", "accel", "reference"):
        ch = data[f"/src/{port}"]
        got = np.array([[getattr(m, f"{port}_{col}") for col in ch.rtype.columns] for m in msgs])
        assert got.tobytes() == ch.values[n - len(msgs) :].tobytes(), port
    with open(path, "rb") as fh:
        assert len(list(StreamReader(fh, validate_crcs=True).records)) > 50
    # the chunk walker hands out the same streams; log info lists the ports, not the node message
    assert_same(walked(path, list(data)), data)
    assert_same(walked(path, ["/src/accel"]), {"/src/accel": data["/src/accel"]})
    rows = {r["topic"]: r for r in log_info(path)}
    assert "/src" not in rows and rows["/src/accel"]["count"] == len(data["/src/accel"])
    assert rows["/src/reference_tf"]["type"] == "FrameTransform"


@pytest.mark.parametrize("skip", [("/src/accel", 5, 9), ("/src/gyro", 0, 2), ("/src/reference", 50, 10_000)])
def test_a_chunk_whose_member_ports_do_not_share_their_records_writes_them_on_the_port_channels(tmp_path, skip):
    data = streams(np.random.default_rng(3))
    path = tmp_path / "x.mcap"
    want = write(path, data, skip=skip)
    c = read_log(path)
    assert_same(c.streams, want)
    assert_same(walked(path, list(want)), want)
    counts, _ = channel_counts(path)
    # the skipped port's records are all there, on its own channel and on the node message's
    port = skip[0]
    assert counts.get(port, 0) + counts.get("/src", 0) >= len(want[port]) and counts.get(port, 0) > 0
    assert {r["topic"]: r["count"] for r in log_info(path)}[port] == len(want[port])


def test_the_last_chunk_writes_what_the_members_did_not_share(tmp_path):
    """A run that ends in the middle of a window: the gyro has records the accel never gets."""
    rng = np.random.default_rng(5)
    t = np.arange(500) / 100.0
    data = {
        "/src/gyro": Chunk(GYRO, t, awkward(rng, 500, 3)),
        "/src/accel": Chunk(ACCEL, t[:480], awkward(rng, 480, 3)),
    }
    path = tmp_path / "x.mcap"
    write(path, data, window=1.0, chunk_size=1 << 20)
    assert_same(read_log(path).streams, data)
    assert_same(walked(path, list(data)), data)
    counts, _ = channel_counts(path)
    assert counts == {"/src": 480, "/src/gyro": 20}


def test_the_readers_dispatch_on_the_format_version(tmp_path):
    assert log_version(read_log(FIXTURES / "json_format_v1.mcap").metadata) == 1
    assert log_version(read_log(FIXTURES / "cdr_stamped_v2.mcap").metadata) == 2
    assert log_version(read_log(FIXTURES / "cdr_v3_run.mcap").metadata) == 3
    # a log that says it is of format 3 has no node messages: a channel with ports metadata is read as it is
    data = streams(np.random.default_rng(1), n=400)
    path = tmp_path / "x.mcap"
    write(path, data)
    c = read_log(path)
    assert "/src" not in c.streams and "/src/gyro" in c.streams
    from fusionkit.log import reader

    orig = reader.log_version
    try:
        reader.log_version = lambda meta: 3
        old = read_log(path)
    finally:
        reader.log_version = orig
    assert "/src" in old.streams and len(old.streams["/src/accel"]) < len(c.streams["/src/accel"])
    assert len(old.streams["/src"].rtype.fields) == 3 + 3 + 7


def write_nodes(path, data, window=0.37, chunk_size=6000, skip=None, **kw):
    """Log ``data`` as the runtime does, one ``log_outputs`` call per node and window; ports whose times equal
    the node's first port's carry that port's very time array (as a C driver's ports do). ``skip``: (topic,
    first, last) windows in which that port logs nothing."""
    t0 = min(float(c.t[0]) for c in data.values())
    t1 = max(float(c.t[-1]) for c in data.values())
    edges = np.arange(t0, t1 + window, window)
    nodes: dict[str, list[str]] = {}
    for topic in data:
        nodes.setdefault(topic.split("/")[1], []).append(topic)
    logged: dict[str, list[Chunk]] = {}
    with StageLogger(path, {"graph": {"name": "nodes"}}, chunk_size=chunk_size, **kw) as log:
        for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
            for topics in nodes.values():
                outs, lead = {}, None
                for topic in topics:
                    ch = data[topic]
                    if skip and topic == skip[0] and skip[1] <= k <= skip[2]:
                        continue
                    i, j = np.searchsorted(ch.t, [a, b], side="left")
                    if j <= i:
                        continue
                    tw = ch.t[i:j]
                    if lead is None:
                        lead = tw
                    elif tw.tobytes() == lead.tobytes():
                        tw = lead
                    outs[topic] = Chunk.of_arrays(ch.rtype, tw, ch.values[i:j])
                    logged.setdefault(topic, []).append(ch.slice(int(i), int(j)))
                log.log_outputs({p: p for p in outs}, outs)
        log.close({"status": "ok"})
    return {
        t: Chunk(p[0].rtype, np.concatenate([c.t for c in p]), np.vstack([c.values for c in p]))
        for t, p in logged.items()
    }


@pytest.mark.parametrize(
    "skip", [None, ("/src/gyro", 3, 7), ("/src/accel", 5, 9), ("/src/gyro", 0, 2), ("/src/reference", 50, 10_000)]
)
@pytest.mark.parametrize("kw", [{}, {"background": False}, {"filler": "numpy", "chunk_size": 2500}])
def test_a_node_s_window_logged_in_one_call_reads_back_bit_for_bit(tmp_path, skip, kw):
    """The runtime's hand-over (StageLogger.log_outputs: every port of a node's window, then one chunk-size
    check), whichever port skips windows (the first one too), across chunk ends at which every staged member
    of the node message waits for the rest of a window (no chunk is written then), with either filler."""
    data = streams(np.random.default_rng(7))
    path = tmp_path / "x.mcap"
    want = write_nodes(path, data, skip=skip, **kw)
    c = read_log(path)
    assert not c.damage and c.status == "ok"
    assert_same(c.streams, want)
    assert_same(walked(path, list(want)), want)
    counts, _ = channel_counts(path)
    assert counts.get("/src", 0) > 0
