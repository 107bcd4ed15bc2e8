"""The ULog data section read a block at a time (fusionkit.sources._ulog) gives what pyulog gives, and the
ulog source in blocks gives, bit for bit, what it gives reading the whole file, whatever the window."""

import numpy as np
import pytest
from pyulog import ULog

from fusionkit.sources._ulog import ULogData
from fusionkit.sources.ulog import TOPICS, ULogSource

from .test_windowed import counters, same

FIXTURE = "px4/sample_log_small.ulg"


def blocks_equal_pyulog(path, rows, topics=TOPICS):
    """Every (topic, instance) pyulog finds, read in blocks of ``rows`` messages: same fields, types, values."""
    ref = ULog(str(path), message_name_filter_list=list(topics))
    assert not ref.has_data_appended
    got: dict = {}
    for inst in {d.multi_id for d in ref.data_list} | {0}:
        reader = ULogData(path, topics, inst)
        assert reader.start_timestamp == ref.start_timestamp
        n_blocks = 0
        for block in reader.blocks(rows):
            n_blocks += 1
            assert sum(len(v) for v in block.values()) <= rows
            for name, arr in block.items():
                got.setdefault((name, inst), []).append(arr)
    assert set(got) == {(d.name, d.multi_id) for d in ref.data_list}
    for d in ref.data_list:
        mine = np.concatenate(got[(d.name, d.multi_id)])
        assert list(mine.dtype.names) == list(d.data), d.name
        for field, values in d.data.items():
            assert mine[field].dtype == values.dtype, (d.name, field)
            assert mine[field].tobytes() == values.tobytes(), (d.name, field)  # bit for bit, NaN included
    return ref


@pytest.mark.parametrize("rows", [1, 97, 1 << 17])
def test_the_fixture_equals_pyulog(fixtures_dir, rows):
    ref = blocks_equal_pyulog(fixtures_dir / FIXTURE, rows)
    assert {d.name for d in ref.data_list} == set(TOPICS)  # sensor_mag has two instances


def test_every_topic_of_the_shared_logs_equals_pyulog(shared_data):
    for name in ("sample.ulg", "sample_log_small.ulg"):
        path = shared_data / "px4" / name
        every = {d.name for d in ULog(str(path)).data_list}
        blocks_equal_pyulog(path, 5000, tuple(every))


def test_a_log_cut_anywhere_equals_pyulog(fixtures_dir, tmp_path):
    data = (fixtures_dir / FIXTURE).read_bytes()
    start = ULogData(fixtures_dir / FIXTURE, TOPICS).data_start
    rng = np.random.default_rng(2)
    for cut in [start - 5, start, start + 1, *rng.integers(start, len(data), 6), len(data) - 1]:
        path = tmp_path / "cut.ulg"
        path.write_bytes(data[:cut])
        blocks_equal_pyulog(path, 300)


def message_starts(data: bytes, start: int) -> list[int]:
    out, p = [], start
    while p + 3 <= len(data):
        out.append(p)
        p += 3 + int.from_bytes(data[p : p + 2], "little")
    return out


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("how", ["type 0", "size past 10000", "unknown type", "payload bytes"])
def test_damaged_data_messages_are_skipped_as_pyulog_skips_them(fixtures_dir, tmp_path, seed, how, capsys):
    """Message headers overwritten in the data section (corrupted, or a type neither knows), and payloads."""
    data = bytearray((fixtures_dir / FIXTURE).read_bytes())
    starts = message_starts(data, ULogData(fixtures_dir / FIXTURE, TOPICS).data_start)
    rng = np.random.default_rng(seed)
    for at in rng.choice(starts[:-1], 3, replace=False):
        if how == "type 0":
            data[at + 2] = 0
        elif how == "size past 10000":
            data[at : at + 3] = b"\x30\x75Z"  # 30,000 bytes of type 'Z'
        elif how == "unknown type":
            data[at + 2] = ord("Z")
        else:
            data[at + 5 + int(rng.integers(0, 8))] ^= 0xFF
    path = tmp_path / "damaged.ulg"
    path.write_bytes(bytes(data))
    ref = blocks_equal_pyulog(path, 200)
    assert ref.file_corruption == (how in ("type 0", "size past 10000"))
    capsys.readouterr()  # pyulog prints its warnings


def test_not_a_ulog(tmp_path):
    from fusionkit.sources._ulog import ULogError

    path = tmp_path / "x.ulg"
    path.write_bytes(b"ULo")
    with pytest.raises(ULogError, match="Header too short"):
        ULogData(path, TOPICS)
    path.write_bytes(b"not a ulog file at all")
    with pytest.raises(ULogError, match="Failed to parse header"):
        ULogData(path, TOPICS)


# -- the source ------------------------------------------------------------------------------------

WINDOWS = (0.3, 1.0, 1e9)


def source_blocks_equal_whole(make, rows):
    whole_src = make()
    assert not whole_src._windowed
    whole = {p.name: whole_src.stream(p.name) for p in whole_src.outputs}
    for window in WINDOWS:
        from .conftest import read_all

        src = make(block_rows=rows)
        assert src._windowed and src.time_origin() == whole_src.time_origin()
        assert src.end_time() == pytest.approx(whole_src.end_time(), abs=1e-9)
        same(whole, read_all(src, window))
        assert counters(src) == counters(whole_src)
        assert src.state_metadata() == whole_src.state_metadata()
    return whole_src


@pytest.mark.parametrize("rows", [16, 500])
def test_the_fixture_in_blocks_equals_the_whole_file(make_node, fixtures_dir, rows):
    src = source_blocks_equal_whole(lambda **kw: make_node(ULogSource, path=str(fixtures_dir / FIXTURE), **kw), rows)
    assert len(src.stream("gps")) > 10 and len(src.stream("mag")) > 100


def test_the_shared_sample_in_blocks_equals_the_whole_file(make_node, shared_data):
    """Its magnetometer comes from sensor_combined, repeated in every message: removed across block edges too."""
    path = str(shared_data / "px4" / "sample.ulg")
    src = source_blocks_equal_whole(lambda **kw: make_node(ULogSource, path=path, **kw), 1000)
    assert src.ctx.counters["mag.repeated_samples_removed"] > 5000


def test_a_gps_fix_with_utc_sets_the_time_origin_in_blocks(make_node, fixtures_dir, tmp_path):
    log = ULog(str(fixtures_dir / FIXTURE), message_name_filter_list=list(TOPICS))
    gps = next(d for d in log.data_list if d.name == "vehicle_gps_position")
    utc = np.zeros(len(gps.data["timestamp"]), np.uint64)
    utc[7:] = 1_600_000_000_000_000 + np.arange(len(utc) - 7, dtype=np.uint64) * 200_000
    gps.data["time_utc_usec"] = utc
    path = tmp_path / "utc.ulg"
    log.write_ulog(str(path))
    whole = make_node(ULogSource, path=str(path))
    blocks = make_node(ULogSource, path=str(path), block_rows=16)
    origin = whole.time_origin()
    assert origin is not None and origin == blocks.time_origin()
    k = 7
    assert origin.unix_ns == (int(utc[k]) - (int(gps.data["timestamp"][k]) - log.start_timestamp)) * 1000


def test_blocks_are_read_as_the_windows_advance(make_node, fixtures_dir):
    src = make_node(ULogSource, path=str(fixtures_dir / FIXTURE), block_rows=50)
    src.read(src.start_time() + 0.5)
    held = sum(len(c) for parts in src._buf.values() for c in parts)
    assert held < 4 * 50 * 2  # a few blocks of 50 messages (two streams from sensor_combined), not 3,000 records
