"""The chunk walker (the replay source's reader): a chunk at a time in log-time order, and the same records,
bit for bit, as the whole reading, for overlapping chunks, logs cut short, damaged chunks and foreign logs."""

from pathlib import Path

import numpy as np
import pytest

from fusionkit.log import ChunkWalker, CorruptLogError, NotAnMcapError, StageLogger, read_log
from fusionkit.records import ATTITUDE, GYRO, Chunk

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "logs" / "json_format_v1.mcap"


def lagging_log(path, n=4000, lag=3.0, chunk_size=8 * 1024, **kw):
    """/a/gyro on time and /b/attitude ``lag`` s behind it, 100 Hz, logged window by window: every chunk's
    span overlaps the next ones'. /a/gyro also steps back once inside a window."""
    rng = np.random.default_rng(5)
    t = np.arange(n) / 100.0
    ta = t.copy()
    ta[n // 4], ta[n // 4 + 1] = ta[n // 4 + 1], ta[n // 4]
    a = Chunk(GYRO, ta, rng.standard_normal((n, 3)))
    b = Chunk(ATTITUDE, t - lag, rng.standard_normal((n, 7)))
    with StageLogger(path, {"graph": {"name": "lag"}}, chunk_size=chunk_size, **kw) as log:
        for i in range(0, n, 50):
            log.log("/a/gyro", a.slice(i, i + 50))
            log.log("/b/attitude", b.slice(i, i + 50))
        log.close({"status": "ok"})
    return path


def walk(path, topics, **kw):
    """The walker, and its batches joined per topic (records and log times)."""
    w = ChunkWalker(path, topics, **kw)
    parts: dict[str, list] = {t: [] for t in topics}
    last_bound = 0
    for bound, streams in w.batches():
        for topic, (chunk, stamps) in streams.items():
            parts[topic].append((chunk, stamps))
            if bound is not None:
                assert (stamps < bound).all()
            assert (stamps >= last_bound).all()  # nothing handed out later comes before an earlier bound
        last_bound = max(last_bound, bound or 0)
    return w, {
        t: (Chunk.concat([c for c, _ in p]), np.concatenate([s for _, s in p]) if p else np.empty(0))
        for t, p in parts.items()
        if p
    }


def same_as_whole(path, topics, **kw):
    whole = read_log(path, topics, **kw)
    w, got = walk(path, topics, **kw)
    assert set(got) == set(whole.streams)
    for topic, (chunk, stamps) in got.items():
        np.testing.assert_array_equal(chunk.t, whole.streams[topic].t, err_msg=topic)
        assert chunk.values.tobytes() == whole.streams[topic].values.tobytes(), topic
        np.testing.assert_array_equal(stamps, whole.log_times[topic], err_msg=topic)
        assert chunk.rtype == whole.streams[topic].rtype
    return w, whole


def test_overlapping_chunks_come_out_in_order_and_equal_the_whole_reading(tmp_path):
    path = lagging_log(tmp_path / "lag.mcap")
    w, whole = same_as_whole(path, ["/a/gyro", "/b/attitude"])
    refs = sorted(w._refs, key=lambda r: r.start_ns)
    assert len(refs) > 20
    overlapping = sum(a.end_ns >= b.start_ns for a, b in zip(refs, refs[1:]))
    assert overlapping > 10  # the case the walker is for: chunk spans that overlap
    assert len(whole.streams["/a/gyro"]) == 4000


def test_one_topic_and_the_memory_held(tmp_path):
    path = lagging_log(tmp_path / "lag.mcap", n=6000)
    same_as_whole(path, ["/b/attitude"])
    # what waits between batches is bounded by the overlap (3 s of records), not the log (60 s)
    w = ChunkWalker(path, ["/a/gyro", "/b/attitude"])
    most = 0
    gen = w.batches()
    for _ in gen:
        held = sum(len(p[0]) for parts in gen.gi_frame.f_locals["pending"].values() for p in parts)
        most = max(most, held)
    assert 0 < most < 2 * 3.6 * 100 + 400


@pytest.mark.parametrize("compression", ["zstd", ""])
def test_a_log_cut_short_equals_its_whole_reading(tmp_path, compression):
    data = lagging_log(tmp_path / "lag.mcap", compression=compression).read_bytes()
    for frac in (0.05, 0.41, 0.9, 0.999):
        cut = tmp_path / "cut.partial.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        w, whole = same_as_whole(cut, ["/a/gyro", "/b/attitude"])
        assert w.truncated and whole.truncated


def test_a_damaged_chunk_stops_where_it_is_reached_or_is_skipped(tmp_path):
    path = lagging_log(tmp_path / "lag.mcap", compression="")
    w = ChunkWalker(path, ["/a/gyro"])
    victim = sorted(w._refs, key=lambda r: r.start_ns)[20]
    w.close()
    data = bytearray(path.read_bytes())
    data[victim.offset + 300] ^= 0x04
    path.write_bytes(bytes(data))
    w = ChunkWalker(path, ["/a/gyro"])  # nothing damaged is read yet: the construction passes
    got = 0
    with pytest.raises(CorruptLogError) as info:
        for _, streams in w.batches():
            got += len(streams["/a/gyro"][0]) if "/a/gyro" in streams else 0
    msg = str(info.value)
    assert f"chunk {victim.number} at byte {victim.offset}" in msg and "CRC does not match" in msg
    assert "after 20 read before it" in msg and "--skip-damaged" in msg and str(path) in msg
    assert got > 0
    same_as_whole(path, ["/a/gyro", "/b/attitude"], on_corrupt="skip")


def test_a_damaged_summary_or_data_section_is_named_at_construction(tmp_path):
    path = lagging_log(tmp_path / "lag.mcap")
    data = bytearray(path.read_bytes())
    data[-60] ^= 0x01  # inside the summary section
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptLogError, match="the summary section"):
        ChunkWalker(path, ["/a/gyro"])
    path = lagging_log(tmp_path / "crc.mcap", data_crc=True, compression="")
    clean = path.read_bytes()
    data = bytearray(clean)
    at = data.index(b'"name": "lag"')  # a metadata record, outside every chunk
    data[at + 9] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptLogError, match="the data section at byte 0: its CRC does not match"):
        ChunkWalker(path, ["/a/gyro"])
    # a damaged chunk fails the data section's CRC too: the chunk is named, as the whole reading does
    path.write_bytes(clean)
    w = ChunkWalker(path, ["/a/gyro"])
    victim = w._refs[3]
    w.close()
    data = bytearray(clean)
    data[victim.offset + 200] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptLogError) as info:
        ChunkWalker(path, ["/a/gyro"])
    assert f"chunk {victim.number}" in str(info.value) and "data section" not in str(info.value)
    with pytest.raises(CorruptLogError, match=f"chunk {victim.number}"):
        read_log(path)


def test_foreign_and_first_format_logs(tmp_path):
    from mcap.writer import Writer

    from fusionkit.log import encoding

    rng = np.random.default_rng(3)
    path = tmp_path / "foreign.mcap"
    lay = encoding.layout_of(GYRO).payload
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=2000)
        w.start()
        sid = w.register_schema(encoding.msg_type_name("gyro"), "ros2msg", encoding.ros2msg_schema(GYRO))
        ids = [w.register_channel(topic, "cdr", sid) for topic in ("/g/gyro", "/h/gyro")]
        for i in range(500):
            for k, cid in enumerate(ids):
                rec = np.zeros(1, lay)
                t = i * 0.01 - 0.5 * k
                rec["cdr_header"] = encoding.CDR_LE_HEADER_U4
                rec["values"][0] = [t, *rng.standard_normal(3)]
                stamp = 10**9 + int(t * 1e9)
                w.add_message(cid, log_time=stamp, data=rec.tobytes(), publish_time=0)
        w.finish()
    walker, _ = same_as_whole(path, ["/g/gyro", "/h/gyro"])
    assert len(walker._refs) > 10 and walker.t_before(10**9) == -np.inf  # not fusionkit's log times
    same_as_whole(FIXTURE, ["/est/attitude", "/src/gyro"])


def test_errors_of_the_whole_reading_are_kept(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"t,wx\n1,2\n")
    with pytest.raises(NotAnMcapError, match="is not an MCAP file: it starts with the text"):
        ChunkWalker(junk, ["/a/gyro"])
    junk.write_bytes(b"")
    with pytest.raises(NotAnMcapError, match="is empty"):
        ChunkWalker(junk, ["/a/gyro"])


def test_a_chunk_span_its_records_contradict_ends_the_promises(tmp_path):
    """A chunk header's span is outside its CRC: once a chunk's records fall outside it, t_before says -inf."""
    import struct

    path = lagging_log(tmp_path / "lag.mcap")
    w = ChunkWalker(path, ["/a/gyro"])
    victim = w._refs[4]
    w.close()
    data = bytearray(path.read_bytes())
    struct.pack_into("<Q", data, victim.offset + 9, victim.start_ns + 2_000_000_000)  # starts 2 s later
    path.write_bytes(bytes(data))
    w = ChunkWalker(path, ["/a/gyro", "/b/attitude"])  # /b/attitude's records lie before the new span
    seen = []
    for bound, _ in w.batches():
        seen.append(w.t_before(bound))
    assert np.isfinite(seen[0]) and seen[-2] == -np.inf
    assert len(read_log(path).streams["/a/gyro"]) == 4000  # the whole reading does not go by spans
