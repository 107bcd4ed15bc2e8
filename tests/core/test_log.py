"""The stage log: a binary encoding that the mcap ROS 2 decoder reads without fusionkit, bit-exact round
trips, Foxglove frame transforms, absolute log times, CRCs, and clear errors for damaged or foreign files."""

import os
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from fusionkit.log import (
    CorruptLogError,
    LogReadError,
    LogWriteError,
    NotAnMcapError,
    StageLogger,
    read_log,
    read_metadata,
)
from fusionkit.log import encoding, foxglove
from fusionkit.plugins import Registry
from fusionkit.records import ATTITUDE, BUILTIN_TYPES, GYRO, Chunk, Field, RecordType
from fusionkit.timebase import DEFAULT_EPOCH_NS, TimeOrigin

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "logs" / "json_format_v1.mcap"
# written by the stage log 2 writer (CDR messages that start with a builtin_interfaces/Time stamp), from
# v2_fixture_streams() in 4 chunks of 8 KiB, attitude and gyro logged in turn 50 and 25 records at a time
V2_FIXTURE = FIXTURE.with_name("cdr_stamped_v2.mcap")


def awkward_values(rng, n, k):
    """Floats that a text encoding or a careless cast would change: subnormals, -0.0, huge, NaN, inf."""
    v = rng.standard_normal((n, k)) * 10.0 ** rng.integers(-308, 308, size=(n, k))
    v[1, 0] = -0.0
    v[2, 0] = np.nan
    v[3, -1] = np.inf
    v[4, 0] = -np.inf
    v[5, 0] = 5e-324
    return v


def quaternions(rng, n):
    q = rng.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def write_log(path, n=3000, chunk_size=32 * 1024, origin=None, **kw):
    rng = np.random.default_rng(1)
    att = Chunk(
        ATTITUDE, np.arange(n) / 100.0 - 2.5, np.column_stack([rng.standard_normal((n, 3)), quaternions(rng, n)])
    )
    gyro = Chunk(GYRO, np.arange(0, n, 2) / 100.0, awkward_values(rng, n // 2, 3))
    with StageLogger(path, {"graph": {"name": "x"}}, chunk_size=chunk_size, time_origin=origin, **kw) as log:
        for i in range(0, n, 64):
            log.log("/ekf/attitude", att.slice(i, i + 64))
            log.log("/src/gyro", gyro.slice(i // 2, i // 2 + 32))
        log.close({"status": "ok"})
    return att, gyro


def test_round_trip_is_bit_exact_and_the_file_is_valid_mcap(tmp_path):
    path = tmp_path / "x.mcap"
    att, gyro = write_log(path)
    c = read_log(path)
    for topic, ch in (("/ekf/attitude", att), ("/src/gyro", gyro)):
        got = c.streams[topic]
        assert got.t.tobytes() == ch.t.tobytes()
        assert got.values.tobytes() == ch.values.tobytes()  # NaN, inf, -0.0 and subnormals bit for bit
    assert not c.truncated and not c.damage and c.status == "ok"
    # the mcap package's own readers accept it, validating every CRC
    with open(path, "rb") as fh:
        assert len(list(StreamReader(fh, validate_crcs=True).records)) > 100
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        # the attitude at 100 Hz gets its Foxglove transforms at the default 50 Hz
        assert summary.statistics.message_count == len(att) + len(att) // 2 + len(gyro)
        assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 3
        assert sorted(ch.topic for ch in summary.channels.values()) == [
            "/ekf/attitude",
            "/ekf/attitude_tf",
            "/src/gyro",
        ]
        start = DEFAULT_EPOCH_NS + 10_000_000_000
        window = list(
            reader.iter_messages(topics=["/src/gyro"], starting_at=start, ending_before=start + 1_000_000_000)
        )
        assert len(window) == 50
        assert [m.name for m in reader.iter_metadata()] == ["fusionkit.log", "fusionkit", "fusionkit.summary"]


def test_the_ros2_decoder_reads_every_record_without_fusionkit(tmp_path):
    path = tmp_path / "x.mcap"
    att, gyro = write_log(path, n=600)
    rows = {"/ekf/attitude": [], "/src/gyro": []}
    with open(path, "rb") as fh:
        for _schema, channel, message, msg in make_reader(
            fh, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages(topics=list(rows)):
            cols = ["t", *(ATTITUDE if channel.topic == "/ekf/attitude" else GYRO).columns]
            rows[channel.topic].append([getattr(msg, c) for c in cols])
            # no stamp field: the message's time is its log time, origin + t rounded to the ns
            assert not hasattr(msg, "stamp") and message.log_time == DEFAULT_EPOCH_NS + round(msg.t * 1e9)
    for topic, ch in (("/ekf/attitude", att), ("/src/gyro", gyro)):
        got = np.array(rows[topic])
        assert got.tobytes() == np.column_stack([ch.t, ch.values]).tobytes()


def all_record_types():
    return {rt.name: rt for rt in (*BUILTIN_TYPES, *Registry.load().record_types.values())}.values()


@pytest.mark.parametrize("rtype", all_record_types(), ids=lambda r: r.name)
def test_every_record_type_has_a_generated_schema_that_the_ros2_decoder_parses(rtype, tmp_path):
    path = tmp_path / "x.mcap"
    n = 5
    values = np.arange(n * len(rtype.fields), dtype=float).reshape(n, -1) + 0.25
    with StageLogger(path, chunk_size=1 << 20) as log:
        log.log("/n/p", Chunk(rtype, np.arange(n) * 0.5, values))
    with open(path, "rb") as fh:
        decoded = list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/n/p"]))
    schema = decoded[0][0]
    assert schema.encoding == "ros2msg" and schema.name == encoding.msg_type_name(rtype.name)
    text = schema.data.decode()
    for f in rtype.fields:  # every field carries its unit and meaning into Foxglove
        assert f"float64 {f.name}" in text and (not f.unit or f"[{f.unit}]" in text)
    got = np.array([[getattr(m[3], c) for c in rtype.columns] for m in decoded])
    np.testing.assert_array_equal(got, values)
    # read back from the schema alone (a log whose channel metadata was lost)
    back = encoding.record_type_from_schema(schema.name, text)
    assert back.columns == rtype.columns and [f.unit for f in back.fields] == [f.unit for f in rtype.fields]


def test_column_names_that_ros_forbids_are_mapped_and_the_record_type_survives(tmp_path):
    rtype = RecordType("Odd Type", (Field("Gain1", "1/s"), Field("t"), Field("x__y_"), Field("3d")))
    assert encoding.ros_field_names(rtype.columns) == ("gain1", "field_t", "x_y", "field_3d")
    path = tmp_path / "x.mcap"
    with StageLogger(path) as log:
        log.log("/n/odd", Chunk(rtype, [0.0, 1.0], [[1, 2, 3, 4], [5, 6, 7, 8]]))
    c = read_log(path)
    assert c.streams["/n/odd"].rtype == rtype
    with open(path, "rb") as fh:
        msgs = list(make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert msgs[1][3].field_3d == 8.0 and msgs[0][0].name == "fusionkit_msgs/msg/OddType"


@pytest.mark.parametrize("rate", [None, 50.0, 7.0])
def test_attitude_is_also_a_foxglove_frame_transform_ned_to_body_frd(tmp_path, rate):
    path = tmp_path / "x.mcap"
    att, _ = write_log(path, n=1000, transform_rate=rate)
    got, stamps = [], []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, channel, message, msg in reader.iter_decoded_messages(topics=["/ekf/attitude_tf"]):
            assert schema.name == "foxglove_msgs/msg/FrameTransform" and channel.message_encoding == "cdr"
            assert (msg.parent_frame_id, msg.child_frame_id) == ("ned", "ekf/body_frd")
            assert (msg.translation.x, msg.translation.y, msg.translation.z) == (0.0, 0.0, 0.0)
            assert msg.timestamp.sec * 10**9 + msg.timestamp.nanosec == message.log_time
            got.append([msg.rotation.w, msg.rotation.x, msg.rotation.y, msg.rotation.z])
            stamps.append(message.log_time)
    # each transform is the attitude record of the same time, quaternion for quaternion
    rows = np.searchsorted(read_log(path).log_times["/ekf/attitude"], stamps)
    np.testing.assert_array_equal(np.array(got), att.cols("qw", "qx", "qy", "qz")[rows])
    if rate is None:
        assert len(got) == len(att)
    else:  # the first record of every 1/rate bin: as many transforms as bins the records touch
        assert len(got) == len(np.unique(np.floor(att.t * rate + 1e-6)))


def test_a_stream_at_the_transform_rate_keeps_every_transform(tmp_path):
    path = tmp_path / "x.mcap"
    t = np.arange(3000) * 0.02  # 50 Hz, as the simulator stamps it
    with StageLogger(path, transform_rate=50.0) as log:
        log.log("/ekf/attitude", Chunk(ATTITUDE, t, np.tile([0, 0, 0, 1.0, 0, 0, 0], (len(t), 1))))
    assert read_log(path).channels["/ekf/attitude_tf"].count == len(t)
    meta = read_metadata(path)["log"]
    assert "ned" in meta["frames"] and "body_frd" in meta["frames"]


def test_the_foxglove_schema_matches_foxglove_sdk_fields():
    """The field names and order of the hand-written ros2msg schema are Foxglove's own (foxglove-sdk)."""
    foxglove_messages = pytest.importorskip("foxglove.messages")
    ft = foxglove_messages.FrameTransform(parent_frame_id="ned", child_frame_id="b")
    lines = [
        ln.split()[1]
        for ln in foxglove.SCHEMA.decode().split("=" * 80)[0].splitlines()
        if ln and not ln.startswith("#")
    ]
    assert lines == ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"]
    shown = repr(ft)
    assert [shown.index(f"{name}=") for name in lines] == sorted(shown.index(f"{name}=") for name in lines)


def test_log_time_is_origin_plus_t_and_never_clamped(tmp_path):
    # the documented default epoch, 2000-01-01, not 1970; times before t = 0 are kept (the epoch is far from 1970)
    path = tmp_path / "a.mcap"
    att, _ = write_log(path, n=200)
    c = read_log(path)
    assert att.t[0] < 0
    np.testing.assert_array_equal(
        c.log_times["/ekf/attitude"], DEFAULT_EPOCH_NS + np.round(att.t * 1e9).astype(np.int64)
    )
    origin = read_metadata(path)["log"]["time_origin"]
    assert origin["utc"] == "2000-01-01T00:00:00.000000000Z" and origin["absolute"] is False
    # a known origin: log time is the recording's UTC
    kitti = TimeOrigin(1317646048_123456789, "test")
    path = tmp_path / "b.mcap"
    att, _ = write_log(path, n=400, origin=kitti)
    assert read_log(path).log_times["/ekf/attitude"][300] == 1317646048_123456789 + 500_000_000
    # an origin that puts records before 1970 is an error naming the topic and the time
    with pytest.raises(LogWriteError, match=r"/ekf/attitude: record at t = -2.5 s.*does not clamp"):
        write_log(tmp_path / "c.mcap", n=200, origin=TimeOrigin(1_000_000_000, "test"))


@pytest.mark.parametrize("compression", ["zstd", "lz4", ""])
def test_every_compression_reads_back(compression, tmp_path):
    path = tmp_path / "x.mcap"
    att, gyro = write_log(path, n=400, compression=compression)
    assert read_log(path).streams["/src/gyro"].values.tobytes() == gyro.values.tobytes()


def chunk_offsets(path):
    with open(path, "rb") as fh:
        return [ci.chunk_start_offset for ci in make_reader(fh).get_summary().chunk_indexes]


def test_a_damaged_chunk_is_named_with_what_is_still_readable(tmp_path):
    path = tmp_path / "x.mcap"
    att, _ = write_log(path, n=3000, compression="")  # uncompressed: only the CRC can catch the flipped bit
    offsets = chunk_offsets(path)
    data = bytearray(path.read_bytes())
    data[offsets[2] + 200] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptLogError) as info:
        read_log(path)
    msg = str(info.value)
    assert f"chunk 3 at byte {offsets[2]}" in msg and "CRC does not match" in msg and "t = " in msg
    assert f"still readable: {len(offsets) - 1} of {len(offsets)} chunks" in msg
    rest = read_log(path, on_corrupt="skip")
    assert [d.what for d in rest.damage] == ["chunk 3"]
    got = rest.streams["/ekf/attitude"]
    assert 0 < len(got) < len(att)
    keep = np.isin(att.t, got.t)
    np.testing.assert_array_equal(got.values, att.values[keep])  # what is read is right


def test_a_damaged_compressed_chunk_and_summary(tmp_path):
    path = tmp_path / "x.mcap"
    write_log(path, n=3000, compression="zstd")  # the default writes its chunks uncompressed
    offsets = chunk_offsets(path)
    data = bytearray(path.read_bytes())
    data[offsets[1] + 300] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptLogError, match="chunk 2 at byte"):
        read_log(path)
    path2 = tmp_path / "y.mcap"
    write_log(path2, n=3000)
    data = bytearray(path2.read_bytes())
    data[-60] ^= 0x01  # inside the summary section
    path2.write_bytes(bytes(data))
    with pytest.raises(CorruptLogError, match="the summary section"):
        read_log(path2)


@pytest.mark.parametrize(
    "content, expect",
    [
        (b"", "is empty"),
        (b"t,wx,wy,wz\n0,1,2,3\n", "is not an MCAP file: it starts with the text 't,wx,wy,wz"),
        (bytes(range(256)) * 10, "is not an MCAP file: it starts with the bytes 00 01 02"),
        (b'{"graph": 1}', "is not an MCAP file: it starts like JSON"),
    ],
    ids=["empty", "csv", "garbage", "json"],
)
def test_a_file_that_is_not_mcap_is_called_that(content, expect, tmp_path):
    path = tmp_path / "renamed.mcap"
    path.write_bytes(content)
    for read in (read_log, read_metadata):
        with pytest.raises(NotAnMcapError, match=expect):
            read(path)


def test_the_optional_data_section_crc_guards_the_metadata(tmp_path):
    path = tmp_path / "x.mcap"
    write_log(path, n=300, data_crc=True)
    with open(path, "rb") as fh:
        list(StreamReader(fh, validate_crcs=True).records)  # the mcap package agrees with the CRC
    data = bytearray(path.read_bytes())
    at = data.index(b'"name": "x"')  # inside the run's metadata record, outside every chunk
    data[at + 10] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptLogError, match="the data section at byte 0: its CRC does not match"):
        read_log(path)


@pytest.mark.parametrize("background", [False, True])
def test_chunks_written_by_the_worker_thread_are_the_same(background, tmp_path):
    path = tmp_path / "x.mcap"
    att, gyro = write_log(path, n=2000, background=background)
    c = read_log(path)
    assert c.streams["/ekf/attitude"].values.tobytes() == att.values.tobytes() and not c.damage


@pytest.mark.skipif(not hasattr(os, "writev"), reason="the writer joins the parts where the OS has no writev")
def test_short_writes_are_completed(tmp_path, monkeypatch):
    """A chunk, its head and its message indexes go out in one writev; one that writes only part of them
    (a signal, a nearly full disk) is followed by the rest, so the file is byte for byte the same."""
    from fusionkit.log import writer

    write_log(tmp_path / "whole.mcap", n=2000)
    real, calls = os.writev, []

    def short(fd, bufs):
        first = memoryview(bufs[0]).cast("B")
        calls.append(len(bufs))
        return real(fd, [first[: max(1, len(first) // 2)]])  # at most half of the first part

    monkeypatch.setattr(writer.os, "writev", short)
    write_log(tmp_path / "short.mcap", n=2000)
    assert max(calls) == 3  # a chunk with its head and indexes, in one call
    assert (tmp_path / "short.mcap").read_bytes() == (tmp_path / "whole.mcap").read_bytes()


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(LogReadError, match="no such file"):
        read_log(tmp_path / "nope.mcap")
    with pytest.raises(LogReadError, match="is a folder, not a log"):
        read_log(tmp_path)


def test_a_log_cut_anywhere_reads_its_complete_chunks(tmp_path):
    path = tmp_path / "x.mcap"
    att, _ = write_log(path, n=3000)
    data = path.read_bytes()
    for frac in (0.3, 0.77, 0.999):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        c = read_log(cut)
        assert c.truncated and not c.damage
        # the summary is written last, just before the data end: a cut in the indexes keeps it
        assert c.status == ("ok" if frac > 0.99 else "unfinished")
        got = c.streams["/ekf/attitude"]
        np.testing.assert_array_equal(got.values, att.values[: len(got)])


def test_messages_written_one_by_one_by_the_mcap_writer_are_read(tmp_path):
    """A log written by another tool (interleaved channels, one message at a time) reads the same."""
    from mcap.writer import Writer

    rng = np.random.default_rng(3)
    gyro = Chunk(GYRO, np.arange(50) * 0.01, awkward_values(rng, 50, 3))
    att = Chunk(ATTITUDE, np.arange(50) * 0.01, rng.standard_normal((50, 7)))
    path = tmp_path / "foreign.mcap"
    lay_g, lay_a = encoding.layout_of(GYRO).payload, encoding.layout_of(ATTITUDE).payload
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        ids = {}
        for topic, rt in (("/g/gyro", GYRO), ("/a/attitude", ATTITUDE)):
            sid = w.register_schema(encoding.msg_type_name(rt.name), "ros2msg", encoding.ros2msg_schema(rt))
            ids[topic] = w.register_channel(topic, "cdr", sid)
        for i in range(50):
            for topic, ch, lay in (("/g/gyro", gyro, lay_g), ("/a/attitude", att, lay_a)):
                rec = np.zeros(1, lay)
                rec["cdr_header"] = encoding.CDR_LE_HEADER_U4
                rec["values"][0] = [ch.t[i], *ch.values[i]]
                w.add_message(ids[topic], log_time=int(ch.t[i] * 1e9), data=rec.tobytes(), publish_time=0)
        w.finish()
    c = read_log(path)
    assert c.streams["/g/gyro"].values.tobytes() == gyro.values.tobytes()
    assert c.streams["/a/attitude"].values.tobytes() == att.values.tobytes()
    assert c.streams["/g/gyro"].rtype.columns == GYRO.columns  # from the schema text alone


def test_the_json_logs_of_the_first_format_are_still_read():
    c = read_log(FIXTURE)
    assert c.metadata["fusionkit"]["graph"]["name"] == "spin_json_log" and c.status == "ok"
    att = c.streams["/est/attitude"]
    assert att.rtype.columns == ATTITUDE.columns and len(att) == 200
    assert np.isfinite(att.values).all() and np.all(np.diff(att.t) > 0)
    assert set(c.streams) >= {"/src/gyro", "/src/accel", "/src/reference", "/est/attitude"}
    assert read_metadata(FIXTURE)["summary"]["status"] == "ok"


def v2_fixture_streams():
    """The records tests/fixtures/logs/cdr_stamped_v2.mcap holds (do not change: the file was written from them)."""
    rng = np.random.default_rng(7)
    n = 300
    att = Chunk(
        ATTITUDE, np.arange(n) / 100.0 - 0.5, np.column_stack([rng.standard_normal((n, 3)), quaternions(rng, n)])
    )
    gyro = Chunk(GYRO, np.arange(0, n, 2) / 100.0, awkward_values(rng, n // 2, 3))
    return att, gyro


def ros2_decoded(path, topic, columns):
    """A topic's ``t`` and fields as mcap-ros2-support decodes them from the file's own ros2msg schemas: a
    decoder that shares no code with fusionkit's."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        msgs = [
            m for _s, _c, _m, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages([topic])
        ]
    return np.array([m.t for m in msgs]), np.array([[getattr(m, c) for c in columns] for m in msgs])


def test_the_cdr_logs_with_a_stamp_field_of_format_2_are_still_read_bit_exact():
    c = read_log(V2_FIXTURE)
    assert c.metadata["fusionkit.log"]["format"].startswith("fusionkit stage log 2")
    assert c.status == "ok" and not c.damage and c.chunks_read == 4
    att, gyro = v2_fixture_streams()
    for topic, want in (("/ekf/attitude", att), ("/src/gyro", gyro)):
        got = c.streams[topic]
        assert got.rtype.columns == want.rtype.columns
        t, values = ros2_decoded(V2_FIXTURE, topic, got.rtype.columns)
        assert got.t.tobytes() == t.tobytes() and got.values.tobytes() == values.tobytes()
        # The file holds the arrays as the machine that wrote it computed them; numpy's float power is not
        # correctly rounded and differs between CPUs by an ulp or two (AVX-512 or not), so the arrays
        # recomputed here are the same numbers only to within a few ulps.
        assert got.t.tobytes() == want.t.tobytes()
        assert np.array_equal(np.isnan(got.values), np.isnan(want.values))
        assert np.allclose(got.values, want.values, rtol=1e-15, atol=0.0, equal_nan=True)
        assert np.array_equal(np.signbit(got.values), np.signbit(want.values))
        assert np.array_equal(c.log_times[topic], np.round(want.t * 1e9).astype(np.int64) + DEFAULT_EPOCH_NS)
    assert c.channels["/ekf/attitude_tf"].count == 150


def test_the_mcap_aliases_stay_importable():
    from fusionkit import mcaplog

    assert mcaplog.read_log is read_log and mcaplog.StageLogger is StageLogger
