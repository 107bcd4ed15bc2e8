"""The log on the command line: `log info`, `log export`, `eval`, `rerun`, `export-fmu --log` and `run -o`
on good, failed, damaged, foreign and first-format logs; atomic writes; absolute log times from the sources."""

import csv
from pathlib import Path

import numpy as np
import pytest

from fusionkit.cli import main
from fusionkit.log import read_log, read_metadata
from fusionkit.timebase import DEFAULT_EPOCH_NS

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
JSON_LOG = FIXTURES / "logs" / "json_format_v1.mcap"
# `fusionkit run` of a sim -> tilt_heading -> ekf graph (3 s), by the stage log 2 writer (CDR messages
# beginning with a builtin_interfaces/Time stamp), at commit c7b5788
V2_LOG = FIXTURES / "logs" / "cdr_stamped_v2_run.mcap"
# the same graph (sim -> tilt_heading -> ekf [numpy], 3 s) run by the stage log 3 writer (one CDR message per port
# and record, zstd level 3 chunks) at commit feed72b, before the stage log 4 writer replaced it
V3_LOG = FIXTURES / "logs" / "cdr_v3_run.mcap"

GRAPH = """\
name: spin
nodes:
  src:
    plugin: spin
    params: {duration: 4 s, nan_every: 0}
  scaled:
    plugin: scale
    inputs: {gyro: src.gyro}
  est:
    plugin: complementary
    inputs: {gyro: scaled.gyro, accel: src.accel, heading: src.heading}
"""


@pytest.fixture
def cli(registry, monkeypatch, capsys):
    """``main`` with the test plugins registered; returns (exit code, stdout, stderr)."""
    monkeypatch.setattr("fusionkit.cli._registry", lambda args: registry)

    def run(*argv):
        code = main([str(a) for a in argv])
        out = capsys.readouterr()
        return code, out.out, out.err

    return run


def test_a_failing_run_never_replaces_a_good_log(cli, write, tmp_path):
    cfg = write(GRAPH)
    out = tmp_path / "run.mcap"
    code, text, _ = cli("run", cfg, "-o", out, "-q")
    assert code == 0 and str(out) in text
    good = out.read_bytes()
    code, _, err = cli("run", cfg, "-o", out, "-q", "--set", "scaled.fail_after=2.5")
    assert code != 0 and "node 'scaled' failed" in err and "Traceback" not in err
    assert out.read_bytes() == good
    partial = tmp_path / "run.partial.mcap"
    assert f"the log of this run is {partial}" in err
    # log info and eval say that the run failed
    code, text, _ = cli("log", "info", partial)
    assert code == 0 and "status: the run failed: node 'scaled' failed at t = 2.000 s" in text
    code, text, _ = cli("log", "info", out)
    assert "status: the run finished ok" in text
    code, text, _ = cli("eval", partial, "--no-plots", "--out", tmp_path / "ev")
    assert code == 0 and "the run failed" in text


@pytest.mark.parametrize(
    "content, expect",
    [(b"", "is empty"), (b"garbage\n" * 100, "is not an MCAP file"), (b"\x89MCAP0\r\n", "0 channels")],
    ids=["empty", "garbage", "magic-only"],
)
def test_foreign_empty_and_renamed_files_get_clear_errors(cli, tmp_path, content, expect):
    bad = tmp_path / "renamed.mcap"
    bad.write_bytes(content)
    code, text, err = cli("log", "info", bad)
    if expect == "0 channels":  # a bare header is an MCAP file whose run never started writing
        assert code == 0 and "0 channels" in text and "did not finish" in text
        return
    assert code != 0 and expect in err and "Traceback" not in err
    code, _, err = cli("eval", bad, "--no-plots", "--out", tmp_path / "ev")
    assert code != 0 and expect in err and "no reference" not in err
    code, _, err = cli("export-fmu", ROOT_CONFIG, "--node", "ekf", "-o", tmp_path / "x.fmu", "--log", bad)
    assert code != 0 and expect in err and "Traceback" not in err
    code, _, err = cli("log", "export", bad, "--topic", "/a/b", "-o", tmp_path / "x.csv")
    assert code != 0 and expect in err


ROOT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "paper_test1.yaml"


def test_missing_files_folders_and_a_folder_as_output(cli, write, tmp_path):
    code, _, err = cli("log", "info", tmp_path / "missing.mcap")
    assert code != 0 and "no such file" in err and "Traceback" not in err
    code, _, err = cli("log", "info", tmp_path)
    assert code != 0 and "is a folder, not a log" in err
    code, _, err = cli("run", write(GRAPH), "-o", tmp_path, "-q")
    assert code != 0 and "is a folder; give the log a file name" in err and "Traceback" not in err


def test_a_damaged_log_is_named_and_the_rest_listed(cli, write, tmp_path):
    out = tmp_path / "run.mcap"
    cli("run", write(GRAPH.replace("4 s", "300 s")), "-o", out, "-q")
    from mcap.reader import make_reader

    with open(out, "rb") as fh:
        offsets = [c.chunk_start_offset for c in make_reader(fh).get_summary().chunk_indexes]
    assert len(offsets) >= 2
    data = bytearray(out.read_bytes())
    data[offsets[0] + 100] ^= 0x55
    out.write_bytes(bytes(data))
    code, _, err = cli("log", "info", out)
    assert code != 0 and "chunk 1 at byte" in err and "still readable" in err
    code, text, _ = cli("log", "info", out, "--skip-damaged")
    assert code == 0 and "damaged: chunk 1" in text and "/est/attitude" in text


def test_log_export_csv_and_parquet_round_trip(cli, write, tmp_path):
    out = tmp_path / "run.mcap"
    cli("run", write(GRAPH), "-o", out, "-q")
    contents = read_log(out)
    att = contents.streams["/est/attitude"]
    code, text, _ = cli("log", "export", out, "--topic", "/est/attitude", "-o", tmp_path / "att.csv")
    assert code == 0 and "wrote" in text
    with open(tmp_path / "att.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t", "log_time_ns", "roll", "pitch", "heading", "qw", "qx", "qy", "qz"]
    got = np.array([[float(x) for x in r] for r in rows[1:]])
    assert got[:, 0].tobytes() == att.t.tobytes() and got[:, 2:].tobytes() == att.values.tobytes()
    np.testing.assert_array_equal(got[:, 1].astype(np.int64), contents.log_times["/est/attitude"])
    pq = pytest.importorskip("pyarrow.parquet")
    code, _, _ = cli("log", "export", out, "--topic", "/est/attitude", "-o", tmp_path / "att.parquet")
    table = pq.read_table(tmp_path / "att.parquet")
    assert table.column("roll").to_numpy().tobytes() == att.col("roll").tobytes()
    assert table.schema.field("roll").metadata[b"unit"] == b"rad"
    assert table.column("log_time_ns").to_numpy()[0] == DEFAULT_EPOCH_NS + round(att.t[0] * 1e9)
    # a topic that is not there, and a Foxglove channel, get errors that say what to give
    code, _, err = cli("log", "export", out, "--topic", "/est/nope", "-o", tmp_path / "x.csv")
    assert code != 0 and "its streams: /est/attitude" in err.replace("\n", " ") or "/est/attitude" in err
    code, _, err = cli("log", "export", out, "--topic", "/est/attitude_tf", "-o", tmp_path / "x.csv")
    assert code != 0 and "Foxglove channel" in err
    code, _, err = cli("log", "export", out, "--topic", "/est/attitude", "-o", tmp_path / "x.txt")
    assert code != 0 and "--format" in err


def test_logs_of_the_first_json_format_work_everywhere(cli, tmp_path):
    code, text, _ = cli("log", "info", JSON_LOG)
    assert code == 0 and "/est/attitude" in text and "200" in text and "finished ok" in text
    code, text, _ = cli("eval", JSON_LOG, "--no-plots", "--out", tmp_path / "ev")
    assert code == 0 and "est" in text
    code, _, _ = cli("log", "export", JSON_LOG, "--topic", "/src/gyro", "-o", tmp_path / "g.csv")
    assert code == 0
    # rerun rebuilds the graph from the old log's metadata and writes a new-format log
    code, _, err = cli("rerun", JSON_LOG, "-o", tmp_path / "again.mcap", "-q")
    assert code == 0, err
    old, new = read_log(JSON_LOG), read_log(tmp_path / "again.mcap")
    # equal to round-off, not bit for bit: the rotation helpers the estimator calls have changed
    # implementation (scipy's Rotation) since this log was written
    np.testing.assert_allclose(
        new.streams["/est/attitude"].values, old.streams["/est/attitude"].values, rtol=0, atol=1e-12
    )
    # and the mcap source replays it
    replay = tmp_path / "replay.yaml"
    replay.write_text(f"""nodes:
  log: {{plugin: mcap, params: {{path: {JSON_LOG}, topics: {{gyro: /src/gyro, accel: /src/accel}}}}}}
  est: {{plugin: complementary, inputs: {{gyro: log.gyro, accel: log.accel}}}}
""")
    code, _, err = cli("run", replay, "-o", tmp_path / "replayed.mcap", "-q")
    assert code == 0, err
    got = read_log(tmp_path / "replayed.mcap").streams["/log/gyro"]
    assert got.values.tobytes() == old.streams["/src/gyro"].values.tobytes()


def test_logs_of_the_stamped_cdr_format_2_work_everywhere(cli, tmp_path):
    old = read_log(V2_LOG)
    assert old.metadata["fusionkit.log"]["format"].startswith("fusionkit stage log 2")
    code, text, _ = cli("log", "info", V2_LOG)
    assert code == 0 and "/ekf/attitude" in text and "finished ok" in text
    code, text, _ = cli("eval", V2_LOG, "--no-plots", "--out", tmp_path / "ev")
    assert code == 0 and "ekf" in text
    code, _, _ = cli("log", "export", V2_LOG, "--topic", "/sim/gyro", "-o", tmp_path / "g.csv")
    assert code == 0
    exported = np.loadtxt(tmp_path / "g.csv", delimiter=",", skiprows=1)
    assert exported[:, 2:].tobytes() == old.streams["/sim/gyro"].values.tobytes()
    # rerun rebuilds the graph from the log's metadata and writes a log of the current format with the same records
    code, _, err = cli("rerun", V2_LOG, "-o", tmp_path / "again.mcap", "-q")
    assert code == 0, err
    new = read_log(tmp_path / "again.mcap")
    assert new.metadata["fusionkit.log"]["format"].startswith("fusionkit stage log 4")
    assert new.metadata["fusionkit.log"]["version"] == 4
    for topic in ("/sim/gyro", "/mag_heading/heading"):
        assert new.streams[topic].values.tobytes() == old.streams[topic].values.tobytes()
        assert np.array_equal(new.log_times[topic], old.log_times[topic])
    np.testing.assert_allclose(
        new.streams["/ekf/attitude"].values, old.streams["/ekf/attitude"].values, rtol=0, atol=1e-12
    )
    # and the mcap source replays it
    replay = tmp_path / "replay.yaml"
    replay.write_text(f"""nodes:
  log: {{plugin: mcap, params: {{path: {V2_LOG}, topics: {{gyro: /sim/gyro, accel: /sim/accel}}}}}}
  est: {{plugin: complementary, inputs: {{gyro: log.gyro, accel: log.accel}}}}
""")
    code, _, err = cli("run", replay, "-o", tmp_path / "replayed.mcap", "-q")
    assert code == 0, err
    got = read_log(tmp_path / "replayed.mcap").streams["/log/gyro"]
    assert got.values.tobytes() == old.streams["/sim/gyro"].values.tobytes()


def test_logs_of_the_per_port_cdr_format_3_work_everywhere(cli, tmp_path):
    old = read_log(V3_LOG)
    assert old.metadata["fusionkit.log"]["format"].startswith("fusionkit stage log 3")
    assert old.status == "ok" and not old.damage
    code, text, _ = cli("log", "info", V3_LOG)
    assert code == 0 and "/ekf/attitude" in text and "/sim/gps" in text and "finished ok" in text
    code, text, _ = cli("eval", V3_LOG, "--no-plots", "--out", tmp_path / "ev")
    assert code == 0 and "ekf" in text
    code, _, _ = cli("log", "export", V3_LOG, "--topic", "/sim/gyro", "-o", tmp_path / "g.csv")
    assert code == 0
    exported = np.loadtxt(tmp_path / "g.csv", delimiter=",", skiprows=1)
    assert exported[:, 2:].tobytes() == old.streams["/sim/gyro"].values.tobytes()
    # rerun rebuilds the graph from the log's metadata and writes today's format with the same records: the
    # simulator's bit for bit; the nodes computed from them as today's code computes them, which may round
    # differently from the code that wrote the fixture (accel_roll_pitch's hypot moved the ekf's innovation
    # by 3.5e-18), so within the numpy/C parity tolerance
    code, _, err = cli("rerun", V3_LOG, "-o", tmp_path / "again.mcap", "-q")
    assert code == 0, err
    new = read_log(tmp_path / "again.mcap")
    assert set(new.streams) == set(old.streams)
    for topic in old.streams:
        assert new.streams[topic].t.tobytes() == old.streams[topic].t.tobytes(), topic
        got, want = new.streams[topic].values, old.streams[topic].values
        if topic.startswith("/sim/"):
            assert got.tobytes() == want.tobytes(), topic
        else:
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12, equal_nan=True, err_msg=topic)
        assert np.array_equal(new.log_times[topic], old.log_times[topic])
    # and the mcap source replays it
    replay = tmp_path / "replay.yaml"
    replay.write_text(f"""nodes:
  log: {{plugin: mcap, params: {{path: {V3_LOG}, topics: {{gyro: /sim/gyro, accel: /sim/accel}}}}}}
  est: {{plugin: complementary, inputs: {{gyro: log.gyro, accel: log.accel}}}}
""")
    code, _, err = cli("run", replay, "-o", tmp_path / "replayed.mcap", "-q")
    assert code == 0, err
    got = read_log(tmp_path / "replayed.mcap").streams["/log/gyro"]
    assert got.values.tobytes() == old.streams["/sim/gyro"].values.tobytes()


def test_log_time_is_the_recordings_utc_where_the_source_knows_it(cli, tmp_path):
    kitti = FIXTURES / "kitti" / "2011_10_03_drive_0027_cut"
    first = (kitti / "timestamps.txt").read_text().split("\n")[0].strip()
    cfg = tmp_path / "k.yaml"
    cfg.write_text(f"nodes:\n  src: {{plugin: kitti_oxts, params: {{path: {kitti}}}}}\n")
    out = tmp_path / "k.mcap"
    assert cli("run", cfg, "-o", out, "-q")[0] == 0
    origin = read_metadata(out)["log"]["time_origin"]
    assert origin["absolute"] and origin["utc"].replace("T", " ")[:29] == first[:29]
    c = read_log(out)
    assert c.log_times["/src/gyro"][0] == origin["unix_ns"]
    code, text, _ = cli("log", "info", out)
    assert "log time: t = 0 s is 2011-10-03T" in text


def test_a_ulog_is_logged_at_its_gps_utc_time(cli, tmp_path):
    ulg = FIXTURES / "px4" / "sample_log_small.ulg"
    cfg = tmp_path / "u.yaml"
    cfg.write_text(f"nodes:\n  src: {{plugin: ulog, params: {{path: {ulg}}}}}\n")
    out = tmp_path / "u.mcap"
    assert cli("run", cfg, "-o", out, "-q")[0] == 0
    origin = read_metadata(out)["log"]["time_origin"]
    from pyulog import ULog

    u = ULog(str(ulg), ["vehicle_gps_position"])
    gps = u.data_list[0].data
    # the first fix: its UTC minus its time since the log's start
    expect_us = int(gps["time_utc_usec"][0]) - (int(gps["timestamp"][0]) - int(u.start_timestamp))
    assert origin["absolute"] and origin["unix_ns"] == expect_us * 1000 and origin["utc"].startswith("2021-04-21")


def test_a_csv_of_unix_times_is_logged_at_those_times(cli, tmp_path):
    data = tmp_path / "imu.csv"
    t0 = 1_700_000_000.25
    rows = ["time,gx,gy,gz"] + [f"{t0 + 0.01 * i!r},0.1,0.0,0.0" for i in range(100)]
    data.write_text("\n".join(rows) + "\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        f"nodes:\n  src: {{plugin: csv, params: {{path: {data}, epoch_time: true, "
        "columns: {t: time, gyro: [gx, gy, gz]}}}\n"
    )
    out = tmp_path / "c.mcap"
    code, _, err = cli("run", cfg, "-o", out, "-q")
    assert code == 0, err
    c = read_log(out)
    assert c.streams["/src/gyro"].t[0] == 0.0
    assert c.log_times["/src/gyro"][0] == 1_700_000_000_250_000_000


def chunk_compressions(path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return {c.compression for c in make_reader(fh).get_summary().chunk_indexes}


def test_the_log_is_uncompressed_unless_run_is_asked_to_compress(cli, write, tmp_path):
    cfg = write(GRAPH)
    logs = {}
    for flag in (None, "none", "lz4", "zstd", "zstd:5", "ZSTD:-20"):
        out = tmp_path / f"{flag or 'default'}.mcap".replace(":", "_")
        code, _, err = cli("run", cfg, "-o", out, "-q", *(["--log-compression", flag] if flag else []))
        assert code == 0, err
        logs[flag] = out
    assert chunk_compressions(logs[None]) == chunk_compressions(logs["none"]) == {""}
    assert chunk_compressions(logs["lz4"]) == {"lz4"}
    assert all(chunk_compressions(logs[f]) == {"zstd"} for f in ("zstd", "zstd:5", "ZSTD:-20"))
    assert logs["zstd:5"].stat().st_size < logs["ZSTD:-20"].stat().st_size < logs[None].stat().st_size
    want = read_log(logs[None]).streams
    for path in logs.values():  # bit for bit the same records, whatever the codec
        got = read_log(path).streams
        assert got.keys() == want.keys()
        for topic, ch in want.items():
            assert got[topic].t.tobytes() == ch.t.tobytes() and got[topic].values.tobytes() == ch.values.tobytes()


@pytest.mark.parametrize(
    "flag, expect",
    [
        ("gzip", "one of none, lz4, zstd or zstd:LEVEL"),
        ("zstd:fast", "zstd's level is an integer from -131072 to 22"),
        ("zstd:23", "zstd's level is an integer"),
        ("lz4:3", "one of none, lz4, zstd"),
    ],
)
def test_a_log_compression_that_does_not_exist_is_a_usage_error(cli, write, tmp_path, flag, expect):
    code, _, err = cli("run", write(GRAPH), "-o", tmp_path / "x.mcap", "-q", "--log-compression", flag)
    assert code != 0 and f"--log-compression: log compression {flag!r}: " in err and expect in err
    assert "Traceback" not in err and not (tmp_path / "x.mcap").exists()
