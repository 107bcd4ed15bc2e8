"""The CSV source read in blocks of rows (and the text in small byte blocks) gives what the whole-file reading gives.

The reference for "the whole-file reading" is the source with one block (``block_rows`` above the file's
rows), which is what every CSV file was read as before reading in blocks: its own tests (test_csv.py,
tests/reliability/test_data.py, tests/fuzz/test_fuzz_csv.py) pin its behaviour.
"""

import numpy as np
import pytest

import fusionkit.sources.csv_source as csv_source
from fusionkit.errors import DataError
from fusionkit.sanitize import BadRecordError
from fusionkit.sources.csv_source import CsvSource, iter_csv_columns, read_csv_columns

from .test_windowed import SKIP_COUNTERS, same

HEADER = "time,gx,gy,gz,ax,ay,az,mx,my,mz,vn,ve,vd,qw,qx,qy,qz"
COLUMNS = {
    "t": "time",
    "gyro": ["gx", "gy", "gz"],
    "accel": ["ax", "ay", "az"],
    "mag": ["mx", "my", "mz"],
    "gps": ["vn", "ve", "vd"],
    "reference": ["qw", "qx", "qy", "qz"],
}
WINDOWS = (1.0, 7.3, 1e9)  # 1 s, 7.3 s and the whole recording in one window


def damaged_rows(n=3000, rate=100.0):
    """A mixed-rate recording (mag at 1/5, GPS at 1/50 of the rows) with every kind of damage the source handles."""
    rng = np.random.default_rng(3)
    out = []
    for k in range(n):
        t = k / rate
        if 1500 <= k < 1700:
            t -= 4.0  # a backward jump of 4 s: 200 rows repeat earlier times
        g = rng.normal(0, 0.01, 3)
        cells = [f"{t:.4f}", *(f"{x:.6f}" for x in g), "0.1", "-0.2", "-9.8"]
        cells += ["20.5", "1.5", "40.25"] if k % 5 == 0 else ["", "", ""]
        cells += ["5.0", "0.5", "0.0"] if k % 50 == 0 else ["", "", ""]
        cells += ["1", "0", "0", "0"] if k % 7 else ["", "", "", ""]  # occluded reference rows
        out.append(cells)
    out[17][2] = "nan"  # a NaN gyro cell
    for k in range(600, 640):  # a hold across block edges of 16 and 64 rows
        out[k][1] = ""
    out[900][4] = "1e300"  # an implausible accelerometer value
    out[1205] = out[1205][:5]  # a short row
    out[2400][8] = ""  # one empty mag cell of three in a mag row: a bad record
    return [",".join(c) for c in out]


def write(tmp_path, lines, end="\n", newline="\n", bom=False):
    path = tmp_path / "imu.csv"
    text = newline.join([HEADER, *lines]) + end
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode())
    return path


def counters(src):
    return {k: v for k, v in src.ctx.counters.items() if not k.endswith(SKIP_COUNTERS)}


def build(make_node, path, **params):
    return make_node(CsvSource, path=str(path), columns=COLUMNS, **params)


@pytest.mark.parametrize("policy", ["drop", "hold"])
@pytest.mark.parametrize("rows", [16, 64, 1000])
def test_blocks_equal_the_whole_file(make_node, drain, tmp_path, monkeypatch, policy, rows):
    path = write(tmp_path, damaged_rows(), end="", newline="\r\n", bom=True)  # and a cut-off last line
    whole_src = build(make_node, path, policy=policy)
    assert not whole_src._windowed
    whole = {port: whole_src.stream(port) for port in COLUMNS if port != "t"}
    c = whole_src.ctx.counters
    assert c["csv.skipped_lines"] == 2 and c["gyro.non_increasing"] == 200 and c["accel.implausible"] == 1
    assert len(whole["gps"]) == 60 - 4 and np.isnan(whole["reference"].values).all(axis=1).sum() > 300
    monkeypatch.setattr(csv_source, "CSV_BLOCK_BYTES", 997)  # text blocks that cut lines and \r\n pairs
    for window in WINDOWS:
        src = build(make_node, path, policy=policy, block_rows=rows)
        assert src._windowed and src.start_time() == whole_src.start_time()
        got = drain(src, window)
        same(whole, {port: got[port] for port in whole})
        assert counters(src) == counters(whole_src), window
        assert any("line(s) skipped, the first: line 1207 has 5 cells, the header 17" in w for w in src.ctx.warnings)


def test_epoch_time_and_a_first_block_without_time(make_node, drain, tmp_path):
    """relative_time subtracts the first finite time even when the first blocks have none."""
    lines = [f"{1.7e9 + k / 50:.3f},0.01,0,0,0,0,-9.8,20,0,40,,,,,,," for k in range(400)]
    for k in range(40):
        lines[k] = "," + lines[k].split(",", 1)[1]
    path = write(tmp_path, lines)
    whole_src = build(make_node, path, epoch_time=True)
    src = build(make_node, path, epoch_time=True, block_rows=16)
    got = drain(src, 1.0)
    assert (
        src.time_origin() == whole_src.time_origin()
        and abs(src.time_origin().unix_ns - 1_700_000_000_800_000_000) < 1000
    )
    np.testing.assert_array_equal(got["gyro"].t, whole_src.stream("gyro").t)
    assert got["gyro"].t[0] == 0.0 and counters(src) == counters(whole_src)


@pytest.mark.parametrize(
    "text, error",
    [
        (
            b"time,gx\n" + b"0,1\n" * 19999 + b"0.5,\xc3\x28\n",  # after the first 64 KiB, which are checked at once
            r"imu.csv, line 20001: not UTF-8 text \(byte 0xc3 at offset 80008\)",
        ),
        (b"time,gx\n" + b"0,1\n" * 600 + b"1,x\n", r"imu.csv, line 602, column 'gx': 'x' is not a number"),
        (b"time,gx\n" + b"0,1\n" * 600 + b"1,2,3\n", r"imu.csv: line 602 has 3 cells, the header 2 \(policy 'fail'"),
        (b"time,gx\n" + b"0,1\n" * 600 + b"1,2", r"imu.csv: line 602, the last, has no line break"),
    ],
    ids=["utf8", "cell", "short", "cut"],
)
def test_errors_further_on_name_the_same_line(tmp_path, monkeypatch, text, error):
    path = tmp_path / "imu.csv"
    path.write_bytes(text)
    with pytest.raises((DataError, ValueError), match=error):
        read_csv_columns(path, ["time", "gx"], strict=True)
    monkeypatch.setattr(csv_source, "CSV_BLOCK_BYTES", 7)  # a multi-byte character cut by a block edge too
    blocks = iter_csv_columns(path, ["time", "gx"], strict=True, rows=16)
    assert next(blocks).rows == 16  # the start of the file is read before the damage is reached
    with pytest.raises((DataError, ValueError), match=error):
        list(blocks)


def test_multibyte_text_cut_by_block_edges(tmp_path, monkeypatch):
    path = tmp_path / "imu.csv"
    path.write_bytes(b"time,gx,note\n" + "".join(f"{k},{k / 2},\u00e9\u20ac\u2028x\r\n" for k in range(300)).encode())
    whole = read_csv_columns(path, ["time", "gx"])
    for size in (1, 2, 3, 5, 64):
        monkeypatch.setattr(csv_source, "CSV_BLOCK_BYTES", size)
        blocks = list(iter_csv_columns(path, ["time", "gx"], rows=7))
        assert sum(b.rows for b in blocks) == whole.rows
        np.testing.assert_array_equal(np.concatenate([b.values["gx"] for b in blocks]), whole.values["gx"])
        assert [s for b in blocks for s in b.skipped] == whole.skipped


def test_fail_policy_in_blocks_stops_at_the_bad_record(make_node, drain, tmp_path):
    lines = [f"{k / 100:.2f},0,0,0,0,0,-9.8,20,0,40,,,,,,," for k in range(500)]
    lines[300] = lines[300].replace("0,0,0,0,0,-9.8", "nan,0,0,0,0,-9.8", 1)
    path = write(tmp_path, lines)
    with pytest.raises(BadRecordError, match="'gyro', row 300"):
        build(make_node, path, policy="fail")
    src = build(make_node, path, policy="fail", block_rows=100)
    with pytest.raises(BadRecordError, match=r"'gyro', row 0 \(t=3.000000 s\)"):
        drain(src, 1.0)
