"""Issue 15, data: cut, short, binary, empty, implausible, mixed-rate and backward-in-time CSV input."""

import numpy as np
import pytest

from fusionkit.cli import main
from fusionkit.errors import DataError
from fusionkit.log import read_metadata, read_streams
from fusionkit.node import NodeContext
from fusionkit.sources.csv_source import CsvSource

HEADER = "time,gx,gy,gz,ax,ay,az,mx,my,mz,vn,ve,vd"
COLUMNS = {
    "t": "time",
    "gyro": ["gx", "gy", "gz"],
    "accel": ["ax", "ay", "az"],
    "mag": ["mx", "my", "mz"],
    "gps": ["vn", "ve", "vd"],
}
GRAPH = """\
nodes:
  imu:
    plugin: csv
    params:
      path: imu.csv
      policy: POLICY
      columns: {t: time, gyro: [gx, gy, gz], accel: [ax, ay, az], mag: [mx, my, mz], gps: [vn, ve, vd]}
  course: {plugin: gps_course, inputs: {gps: imu.gps}}
  mekf: {plugin: mekf, inputs: {gyro: imu.gyro, accel: imu.accel, mag: imu.mag}}
"""


def rows(seconds=20.0, rate=50.0, gps_rate=1.0):
    """A level vehicle driving north at 5 m/s; IMU and mag at ``rate``, GPS cells filled at ``gps_rate``."""
    t = np.arange(int(seconds * rate)) / rate
    out = []
    for k, tk in enumerate(t):
        gps = "5.0,0.0,0.0" if k % int(rate / gps_rate) == 0 else ",,"
        out.append(f"{tk:.4f},0.001,-0.002,0.0005,0.0,0.0,-9.81,20.0,0.0,40.0,{gps}")
    return out


def write(tmp_path, lines, end="\n", name="imu.csv"):
    p = tmp_path / name
    p.write_text(HEADER + "\n" + "\n".join(lines) + end)
    return p


def source(path, **params):
    p = {q.name: q.default for q in CsvSource.params if not q.required}
    p.update(path=str(path), columns=COLUMNS, **params)
    return CsvSource(p, NodeContext("imu"))


def run(tmp_path, capsys, policy="drop"):
    (tmp_path / "g.yaml").write_text(GRAPH.replace("POLICY", policy))
    log = tmp_path / "out.mcap"
    code = main(["run", str(tmp_path / "g.yaml"), "-o", str(log), "-q"])
    out, err = capsys.readouterr()
    return code, out, err, log


def test_a_cut_last_line_is_not_read_as_a_value(tmp_path):
    lines = rows(1.0)
    lines[-1] = lines[-1][:-2] + "5.0,0.0,0.00"  # the writer was killed in "0.00983"
    src = source(write(tmp_path, lines, end=""))
    assert len(src.stream("gyro")) == 49 and src.ctx.counters["csv.skipped_lines"] == 1
    assert "line 51, the last, has no line break at its end: the file looks cut off" in src.ctx.warnings[0]
    with pytest.raises(DataError, match=r"imu.csv: line 51, the last, has no line break"):
        source(write(tmp_path, lines, end=""), policy="fail")


def test_short_rows_are_flagged_not_padded(tmp_path):
    lines = rows(1.0)
    lines[10] = "0.2000,0.001,-0.002"
    src = source(write(tmp_path, lines))
    assert len(src.stream("gyro")) == 49 and src.ctx.counters["csv.skipped_lines"] == 1
    assert "line 12 has 3 cells, the header 13" in src.ctx.warnings[0]


def test_a_binary_file_is_named(tmp_path, capsys):
    (tmp_path / "imu.csv").write_bytes(bytes(range(256)) * 40)
    code, _, err, _ = run(tmp_path, capsys)
    assert code == 1 and "imu.csv: this is a binary file" in err and "Traceback" not in err
    (tmp_path / "imu.csv").write_bytes(b"time,gx\n0,\xff\xfe\n")
    code, _, err, _ = run(tmp_path, capsys)
    assert code == 1 and "imu.csv, line 2: not UTF-8 text (byte 0xff" in err and "Traceback" not in err


def test_a_header_only_file_is_an_error(tmp_path, capsys):
    write(tmp_path, [], end="")
    code, _, err, _ = run(tmp_path, capsys)
    assert code == 1 and "imu.csv: no data rows after the header" in err


def test_an_all_nan_gyro_is_warned_about(tmp_path, capsys):
    write(tmp_path, [r.replace("0.001,-0.002,0.0005", "nan,nan,nan") for r in rows(5.0)])
    code, out, err, _ = run(tmp_path, capsys)
    assert code == 0, err
    assert "warning: imu: stream 'gyro': all 250 records are bad" in out
    assert "warning: mekf: produced no records" in out


def test_implausible_values_are_bad_records_not_a_math_error(tmp_path, capsys):
    lines = rows(10.0)
    lines[100] = lines[100].replace("0.001,-0.002,0.0005", "1e300,0.0,1e300")
    write(tmp_path, lines)
    code, out, err, log = run(tmp_path, capsys)
    assert code == 0, err
    assert "gyro.implausible 1" in out and "beyond the plausibility limit (|value| <= 200 rad/s for gyro)" in out
    streams = read_streams(log)
    assert len(streams["/imu/gyro"]) == 499
    att = streams["/mekf/attitude"]
    assert len(att) >= 498 and np.all(np.isfinite(att.values))
    code, _, err, _ = run(tmp_path, capsys, policy="fail")
    assert code == 1 and "row 100" in err and "implausible value [1e+300, 0.0, 1e+300]" in err


@pytest.mark.parametrize("policy", ["drop", "hold"])
def test_empty_cells_of_a_slower_stream_are_absent_not_repeated(tmp_path, capsys, policy):
    write(tmp_path, rows(200.0))
    code, out, err, log = run(tmp_path, capsys, policy)
    assert code == 0, err
    streams = read_streams(log)
    assert len(streams["/imu/gps"]) == 200 and len(streams["/course/heading"]) == 200
    assert len(streams["/imu/gyro"]) == 10000
    counters = read_metadata(log)["summary"]["counters"].get("imu", {})
    assert not any(k.startswith("gps.") for k in counters), counters


def test_a_backward_time_jump_is_a_warning_with_its_size(tmp_path, capsys):
    lines = rows(120.0)
    # at 100 s the clock jumps back to 50 s: the 50 s that follow repeat earlier times
    t = np.arange(len(lines)) / 50.0
    lines = [f"{(tk if tk < 100 else tk - 50):.4f}{ln[ln.index(',') :]}" for tk, ln in zip(t, lines)]
    write(tmp_path, lines)
    code, out, err, _ = run(tmp_path, capsys)
    assert code == 0, err
    assert "gyro.non_increasing 1000" in out and "gps.non_increasing 20" in out
    assert (
        "warning: imu: stream 'gyro': 1000 row(s) dropped whose time is not after an earlier one; the "
        "largest backward jump is 49.980 s at row 5000 (t = 50.000 s after 99.980 s)"
    ) in out
