"""The chunk filler of the stage log: the C core's fk_fill_blocks and the numpy reference write the same
bytes, those bytes are what struct.pack says the MCAP and CDR layouts are, and a log built with either
reads back through the `mcap` package's reader (CRCs checked) message for message as the same records
written one by one with the `mcap` package's own Writer."""

import math
import struct

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from fusionkit.log import StageLogger, chunk, encoding, foxglove, read_log
from fusionkit.records import ATTITUDE, GYRO, Chunk

needs_c = pytest.mark.skipif(not chunk.c_available(), reason="the C core library is not built here")


def awkward(rng, n, k):
    v = rng.standard_normal((n, k)) * 10.0 ** rng.integers(-308, 308, size=(n, k))
    v.flat[:6] = [-0.0, np.nan, np.inf, -np.inf, 5e-324, np.float64.fromhex("0x1.fffffffffffffp+1023")]
    v.view(np.uint64).flat[6] = 0x7FF0000000000ABC  # a NaN with a payload
    return v


def times(rng, n, split):
    """Stream times: within the product's exact range, or UNIX-sized (then seconds and fraction apart),
    with a few exact halves of a ns, which round to even."""
    t = np.sort(rng.uniform(1.7e9, 1.8e9, n) if split else rng.uniform(-50.0, 3.9e6, n))
    if not split:
        t[:3] = [0.0, 2.5e-9, 3.5e-9]  # 2.5 ns and 3.5 ns: ties of the ns rounding
    return t


def random_blocks(rng, split=False):
    """A head; a gyro-like block that makes its stamps; an attitude-like block that makes its stamps and
    its Foxglove-like block of chosen rows and columns, reading those stamps, with a sequence that
    wraps past 2^32 and a builtin_interfaces/Time of its log time (the record blocks have none)."""
    gyro = encoding.FlatLayout(4).record
    att = encoding.FlatLayout(8).record
    tf_dtype, _ = foxglove.transform_dtype("ned", "ekf/body_frd", True)
    origin = 0 if split else 946_684_800 * 10**9
    head = rng.integers(0, 256, 37, dtype=np.uint8)
    blocks, at, iat = [chunk.Block(0, head, raw=True)], head.size, 0

    def add(dtype, n, vals, stamps, rows, cols, values_at, seq0, make, stamp_at=0):
        nonlocal at, iat
        tmpl = rng.integers(0, 256, dtype.itemsize, dtype=np.uint8)
        blocks.append(
            chunk.checked(
                chunk.Block(
                    at,
                    tmpl,
                    n,
                    vals,
                    stamps,
                    rows,
                    cols,
                    seq0,
                    values_at,
                    iat + 15,
                    stamp_at=stamp_at,
                    make_stamps=make,
                    origin_ns=origin,
                    split=split,
                )
            )
        )
        at += dtype.itemsize * n
        iat += 15 + 16 * n

    for dtype, k in ((gyro, 4), (att, 8)):
        n = 40
        vals = awkward(rng, n, k)
        vals[:, 0] = times(rng, n, split)
        stamps = np.full(n, -1, np.int64)
        add(dtype, n, vals, stamps, None, np.arange(k), dtype.fields["values"][1], 5, True)
    rows = np.sort(rng.choice(40, 17, replace=False))
    add(
        tf_dtype,
        17,
        blocks[-1].vals,
        blocks[-1].stamps,
        rows,
        np.array([5, 6, 7, 4]),
        tf_dtype.fields["rotation"][1],
        2**32 - 3,
        False,
        tf_dtype.fields["sec"][1],
    )
    return blocks, at, iat


def expected_ns(t: float, origin: int, split: bool) -> int:
    """Python's own float arithmetic and round (half to even), not numpy's or C's."""
    if not split:
        return round(t * 1e9) + origin
    whole = math.floor(t)
    return whole * 10**9 + round((t - whole) * 1e9) + origin


def expected_record(b: chunk.Block, i: int, ns: int) -> bytes:
    """One record as struct.pack lays it out (the spec's byte offsets, independent of both fillers)."""
    r = b.rows[i] if b.rows is not None else i
    rec = bytearray(b.tmpl.tobytes())
    struct.pack_into("<IQQ", rec, 11, (b.seq0 + i) % 2**32, ns, ns)
    if b.stamp_at:
        struct.pack_into("<iI", rec, b.stamp_at, ns // 10**9, ns % 10**9)
    for j, c in enumerate(b.cols):
        rec[b.values_at + 8 * j : b.values_at + 8 * j + 8] = b.vals[r, c].tobytes()
    return bytes(rec)


def run(fill, blocks, size, isize):
    for b in blocks:
        if b.make_stamps:
            b.stamps[:] = -1  # each filler writes them itself
    buf = np.full(size + 8, 0xEE, np.uint8)  # a guard after the end: nothing written past the blocks
    index = np.full(isize, 0xEE, np.uint8)
    fill(buf, index, blocks)
    assert (buf[size:] == 0xEE).all()
    return buf[:size].tobytes(), index.tobytes()


@pytest.mark.parametrize("split", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_the_numpy_reference_writes_the_layout_struct_pack_gives(seed, split):
    blocks, size, isize = random_blocks(np.random.default_rng(seed), split)
    data, index = run(chunk.fill_numpy, blocks, size, isize)
    assert data[:37] == blocks[0].tmpl.tobytes()
    for b in blocks[1:]:
        for i in range(b.n):
            r = b.rows[i] if b.rows is not None else i
            ns = expected_ns(float(b.vals[r, 0]), b.origin_ns, split)
            assert data[b.out_at + i * b.itemsize : b.out_at + (i + 1) * b.itemsize] == expected_record(b, i, ns)
            assert index[b.index_at + 16 * i : b.index_at + 16 * i + 16] == struct.pack(
                "<QQ", ns, b.out_at + i * b.itemsize
            )
    if not split:  # the ties: 2.5 ns and 3.5 ns round to 2 and 4
        assert [int(s) - blocks[1].origin_ns for s in blocks[1].stamps[1:3]] == [2, 4]


@needs_c
@pytest.mark.parametrize("split", [False, True])
@pytest.mark.parametrize("seed", range(5))
def test_the_c_filler_writes_the_same_bytes_as_the_numpy_reference(seed, split):
    blocks, size, isize = random_blocks(np.random.default_rng(seed), split)
    assert run(chunk.fill_c, blocks, size, isize) == run(chunk.fill_numpy, blocks, size, isize)


def times_apart(blocks):
    """The same blocks as the stage writer stages them: each record block's times in an array of their own
    (``t``, written at ``t_at``, where column 0 of the values was) and its values without them; the
    Foxglove-like block reads the attitude's values by columns one less."""
    out, apart = [], None
    for b in blocks:
        if b.raw:
            out.append(b)
        elif b.make_stamps:
            apart = np.ascontiguousarray(b.vals[:, 1:])
            t = np.ascontiguousarray(b.vals[:, 0])
            kw = dict(make_stamps=True, origin_ns=b.origin_ns, split=b.split, t=t, t_at=b.values_at)
            cols = b.cols[1:] - 1
            out.append(
                chunk.Block(
                    b.out_at, b.tmpl, b.n, apart, b.stamps, None, cols, b.seq0, b.values_at + 8, b.index_at, **kw
                )
            )
        else:
            out.append(
                chunk.Block(
                    b.out_at,
                    b.tmpl,
                    b.n,
                    apart,
                    b.stamps,
                    b.rows,
                    b.cols - 1,
                    b.seq0,
                    b.values_at,
                    b.index_at,
                    stamp_at=b.stamp_at,
                )
            )
    return [chunk.checked(b) for b in out]


@pytest.mark.parametrize("split", [False, True])
@pytest.mark.parametrize("seed", range(3))
def test_times_staged_apart_from_the_values_give_the_same_bytes(seed, split):
    blocks, size, isize = random_blocks(np.random.default_rng(seed), split)
    want = run(chunk.fill_numpy, blocks, size, isize)
    fills = [chunk.fill_numpy] + ([chunk.fill_c] if chunk.c_available() else [])
    for fill in fills:
        assert run(fill, times_apart(blocks), size, isize) == want


@pytest.mark.parametrize("seed", range(3))
def test_a_node_message_of_several_ports_gives_the_bytes_of_one_block_over_their_values_side_by_side(seed):
    """Stage log 4: a first port's block (its head, t, fields and index entries, the template's rest left to
    the others) and values-only blocks of the further ports (their own arrays, chosen columns, one with rows)
    write what one block of the same template over the ports' values side by side writes."""
    rng = np.random.default_rng(seed)
    n, widths = 37, (3, 4, 1)
    ports = [awkward(rng, n, k) for k in widths]
    t = times(rng, n, False)
    total = sum(widths)
    dtype = encoding.FlatLayout(1 + total).record
    tmpl = rng.integers(0, 256, dtype.itemsize, dtype=np.uint8)
    head = rng.integers(0, 256, 11, dtype=np.uint8)
    at = dtype.fields["values"][1]
    kw = dict(make_stamps=True, origin_ns=946_684_800 * 10**9, t=t, t_at=at)
    one = [
        chunk.Block(0, head, raw=True),
        chunk.checked(
            chunk.Block(
                11, tmpl, n, np.hstack(ports), np.empty(n, np.int64), None, np.arange(total), 9, at + 8, 0, **kw
            )
        ),
    ]
    # the second port's values with their columns reversed in a wider array, the third's from rows of a longer one
    wide = np.hstack([ports[1][:, ::-1], rng.standard_normal((n, 2))])
    longer = np.vstack([rng.standard_normal((5, 1)), ports[2]])
    apart = [
        chunk.Block(0, head, raw=True),
        chunk.Block(
            11, tmpl, n, ports[0], np.empty(n, np.int64), None, np.arange(3), 9, at + 8, 0, rest_filled=True, **kw
        ),
        chunk.Block(11, tmpl, n, wide, None, None, np.array([3, 2, 1, 0]), values_at=at + 8 + 24, values_only=True),
        chunk.Block(
            11, tmpl, n, longer, None, np.arange(5, 5 + n), np.array([0]), values_at=at + 8 + 56, values_only=True
        ),
    ]
    apart = [apart[0]] + [chunk.checked(b) for b in apart[1:]]
    size, isize = 11 + n * dtype.itemsize, 15 + 16 * n
    want = run(chunk.fill_numpy, one, size, isize)
    for fill in [chunk.fill_numpy] + ([chunk.fill_c] if chunk.c_available() else []):
        assert run(fill, apart, size, isize) == want


@needs_c
def test_a_block_that_writes_t_needs_its_t():
    blocks, size, isize = random_blocks(np.random.default_rng(0))
    apart = times_apart(blocks)
    apart[1].t = None
    with pytest.raises(ValueError, match="needs its t"):
        chunk.fill_c(np.empty(size, np.uint8), np.empty(isize, np.uint8), apart)


@needs_c
def test_the_c_filler_refuses_a_block_past_its_buffer():
    blocks, size, isize = random_blocks(np.random.default_rng(0))
    with pytest.raises(ValueError, match="past its buffer"):
        chunk.fill_c(np.empty(size - 1, np.uint8), np.empty(isize, np.uint8), blocks)
    blocks[-1].make_stamps = True  # a block of chosen rows cannot make the stamps of all
    for fill in (chunk.fill_c, chunk.fill_numpy):
        with pytest.raises(ValueError, match="makes its stamps"):
            fill(np.empty(size, np.uint8), np.empty(isize, np.uint8), blocks)


def records(n=700):
    rng = np.random.default_rng(7)
    q = rng.standard_normal((n, 4))
    att = Chunk(
        ATTITUDE,
        np.arange(n) / 100.0,
        np.column_stack([rng.standard_normal((n, 3)), q / np.linalg.norm(q, axis=1, keepdims=True)]),
    )
    gyro = Chunk(GYRO, np.arange(n) / 100.0 + 0.005, awkward(rng, n, 3))
    return att, gyro


def write_stage_log(path, filler, background):
    att, gyro = records()
    with StageLogger(path, chunk_size=16 * 1024, background=background, filler=filler) as log:
        for i in range(0, len(att), 50):
            log.log("/ekf/attitude", att.slice(i, i + 50))
            log.log("/imu/gyro", gyro.slice(i, i + 50))
        log.close({"status": "ok"})
    return att, gyro


def messages(path):
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        return [
            (ch.topic, m.sequence, m.log_time, m.publish_time, bytes(m.data))
            for _, ch, m in reader.iter_messages(log_time_order=False)
        ]


@pytest.mark.parametrize("background", [False, True])
def test_both_fillers_write_the_same_file(background, tmp_path):
    fillers = ["numpy"] + (["c"] if chunk.c_available() else [])
    files = []
    for k, filler in enumerate(fillers):
        write_stage_log(tmp_path / f"{k}.mcap", filler, background)
        files.append((tmp_path / f"{k}.mcap").read_bytes())
    assert all(f == files[0] for f in files)
    c = read_log(tmp_path / "0.mcap")
    att, gyro = records()
    assert c.streams["/ekf/attitude"].values.tobytes() == att.values.tobytes()
    assert c.streams["/imu/gyro"].values.tobytes() == gyro.values.tobytes()


def test_a_built_chunk_reads_as_the_mcap_writers_messages(tmp_path):
    """The same messages through the mcap package's Writer (its own record-building code, one message at
    a time): its reader, validating every CRC, gives identical messages, message indexes included."""
    ours = tmp_path / "ours.mcap"
    write_stage_log(ours, "auto", True)
    got = messages(ours)
    theirs = tmp_path / "theirs.mcap"
    with open(ours, "rb") as fh:
        summary = make_reader(fh).get_summary()
    with open(theirs, "wb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD)
        w.start()
        ids = {}
        for _cid, ch in sorted(summary.channels.items()):
            s = summary.schemas[ch.schema_id]
            sid = w.register_schema(s.name, s.encoding, s.data)
            ids[ch.topic] = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
        for topic, seq, log_time, publish_time, data in got:
            w.add_message(ids[topic], log_time=log_time, data=data, publish_time=publish_time, sequence=seq)
        w.finish()
    assert sorted(messages(theirs)) == sorted(got)
    # the index of every chunk finds each of its messages by log time (what Foxglove's indexed reader uses)
    with open(ours, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        att = [m for _, ch, m in reader.iter_messages(topics=["/ekf/attitude"])]
        tf = [m for _, ch, m in reader.iter_messages(topics=["/ekf/attitude_tf"])]
    assert [m.sequence for m in att] == list(range(700)) and [m.sequence for m in tf] == list(range(350))
    assert all(a.log_time == b.log_time for a, b in zip(att[::2], tf))


def test_an_unknown_filler_is_refused(tmp_path):
    from fusionkit.log import LogWriteError

    with pytest.raises(LogWriteError, match="filler 'fast': one of 'auto', 'c', 'numpy'"):
        StageLogger(tmp_path / "x.mcap", filler="fast")


def test_a_chunk_spans_its_least_and_greatest_log_time_when_a_stream_steps_back(tmp_path):
    path = tmp_path / "x.mcap"
    t = np.array([5.0, 6.0, 1.0, 7.0, 2.0])
    with StageLogger(path, background=False) as log:
        log.log("/imu/gyro", Chunk(GYRO, t, np.zeros((5, 3))))
        log.close({"status": "ok"})
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        (ci,) = reader.get_summary().chunk_indexes
        stamps = [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]
    assert (ci.message_start_time, ci.message_end_time) == (min(stamps), max(stamps))
    assert read_log(path).streams["/imu/gyro"].t.tolist() == sorted(t)


@needs_c
def test_the_log_filler_is_a_library_of_its_own_apart_from_the_estimator_core(tmp_path):
    """native/log builds libfusionkit_log with its own source hash; the estimator core holds none of it."""
    import ctypes
    import shutil

    from fusionkit import native
    from fusionkit.log import _native

    lib = _native.library()
    assert _native.library_path().name == _native.library_filename() != native.library_filename()
    root = _native.sources_root()
    if root is not None:  # a checkout: the hash the library records is that of the sources beside it
        assert lib.fk_log_source_hash().decode() == _native.source_hash(root)
        copy = tmp_path / "log"
        shutil.copytree(root, copy)
        (copy / "src" / "logchunk.c").write_text((root / "src" / "logchunk.c").read_text() + "\n/* edited */\n")
        assert _native.source_hash(copy) != _native.source_hash(root)  # an edit makes the library stale
    assert not hasattr(lib, "fk_source_hash")  # no estimator symbol in the log's library
    if native.available():
        core = ctypes.CDLL(str(native.library_path()))
        assert not hasattr(core, "fk_fill_blocks")  # and no log code in the estimator core
    assert not any(p.name.startswith("logchunk") for p in native.core_files())


def _x_pow_mod_p(e: int) -> int:
    """x^e mod the CRC-32 polynomial, by shifts (GF(2) arithmetic, independent of both CRCs)."""
    r = 1
    for _ in range(e):
        r <<= 1
        if r >> 32:
            r ^= 0x104C11DB7
    return r


def test_the_carry_less_crc_constants_are_x_to_the_power_mod_p_bit_reversed():
    from fusionkit.log import _native

    root = _native.sources_root()
    if root is None:
        pytest.skip("the C sources are not beside this install")
    text = (root / "src" / "crc32.c").read_text()
    for d in (127, 191, 511, 575):
        k = int(f"{_x_pow_mod_p(d):064b}"[::-1], 2)
        assert f"#define K{d} 0x{k:016x}ull" in text


@needs_c
def test_the_log_crc_is_zlibs_crc32_at_every_length_offset_and_start():
    import zlib

    from fusionkit.log import _native

    rng = np.random.default_rng(5)
    data = rng.integers(0, 256, 5000, dtype=np.uint8)
    for n in [*range(0, 260), 1024, 4095, 4096, 4097]:
        off = int(rng.integers(0, 16))
        part = data[off : off + n]
        start = int(rng.integers(0, 2**32))
        assert _native.crc32(part, start) == zlib.crc32(part.tobytes(), start), (n, off)


@needs_c
@pytest.mark.parametrize("split", [False, True])
def test_the_c_filler_returns_the_crc_of_the_chunk_it_filled(split):
    import zlib

    from fusionkit.log import _native

    blocks, size, isize = random_blocks(np.random.default_rng(9), split)
    buf = np.zeros(size + 64, np.uint8)
    index = np.zeros(isize, np.uint8)
    crc = chunk.fill_c(buf, index, blocks, crc_size=size)
    if not _native.crc32_accelerated():
        assert crc is None  # the writer uses zlib's then
    else:
        assert crc == zlib.crc32(buf[:size].tobytes())
    assert chunk.fill_numpy(buf, index, blocks, crc_size=size) is None
    with pytest.raises(ValueError, match="past the buffer"):
        chunk.fill_c(buf, index, blocks, crc_size=buf.size + 1)
