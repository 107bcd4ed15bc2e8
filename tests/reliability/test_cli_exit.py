"""Issue 15, the command line: distinct exit codes, no tracebacks, fail-fast batch options, eval's folder."""

import io
import sys

import pytest

from fusionkit import cli, report as evaluate
from fusionkit.cli import main

GRAPH = """\
name: g
nodes:
  sim: {plugin: sim_vehicle, params: {preset: test1, duration: 8 s, seed: 1}}
  ekf: {plugin: ekf, inputs: {gyro: sim.gyro, accel: sim.accel}}
"""


@pytest.fixture
def cfg(write):
    return write(GRAPH)


def test_exit_codes_are_distinct(cfg, write, tmp_path, capsys, monkeypatch):
    assert main(["validate", str(cfg)]) == 0  # ok
    assert main(["validate", str(write("nodes: {a: {plugin: nope}}", "bad.yaml"))]) == 2  # configuration
    assert main(["run"]) == 2  # usage (argparse)
    (tmp_path / "empty.csv").write_text("t,gx,gy,gz\n")
    data = write(
        "nodes:\n  imu: {plugin: csv, params: {path: empty.csv, columns: {t: t, gyro: [gx, gy, gz]}}}\n"
        "  ekf: {plugin: ekf, inputs: {gyro: imu.gyro, accel: imu.gyro}}\n",
        "data.yaml",
    )
    assert main(["validate", str(data)]) == 2  # a gyro wired into an accel port
    data.write_text(
        data.read_text()
        .replace("accel: imu.gyro", "accel: imu.accel")
        .replace("[gx, gy, gz]}", "[gx, gy, gz], accel: [gx, gy, gz]}")
    )
    assert main(["run", str(data), "--no-log", "-q"]) == 1  # a run that failed
    assert "no data rows after the header" in capsys.readouterr().err

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "cmd_validate", interrupted)
    assert main(["validate", str(cfg)]) == 130  # interrupted


def test_a_bug_is_one_line_and_exit_1(cfg, capsys, monkeypatch):
    def bug(args):
        return {}["missing"]

    monkeypatch.setattr(cli, "cmd_validate", bug)
    assert main(["validate", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("fusionkit: error: unexpected KeyError: 'missing'") and "Traceback" not in err


def test_a_closed_pipe_is_not_a_traceback(cfg, capsys, monkeypatch):
    class Closed(io.StringIO):
        def write(self, s):
            raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(sys, "stdout", Closed())
    assert main(["plugins"]) == 1
    err = capsys.readouterr().err
    assert "output pipe closed by the reader" in err and "Traceback" not in err


def test_batch_out_that_cannot_be_created_is_a_usage_error(cfg, capsys):
    assert main(["batch", str(cfg), "--seeds", "1..2", "--seed-param", "sim.seed", "--out", "/proc/x", "-q"]) == 2
    err = capsys.readouterr().err
    assert "--out /proc/x: cannot create the batch folder /proc/x/runs" in err and "Traceback" not in err


def test_an_unreachable_scheduler_fails_before_dask_retries(cfg, tmp_path, capsys):
    import socket

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    argv = ["batch", str(cfg), "--seeds", "1..2", "--seed-param", "sim.seed", "--out", str(tmp_path / "b"), "-q"]
    assert main(argv + ["--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    assert f"--scheduler tcp://127.0.0.1:{port}: no Dask scheduler answers there" in capsys.readouterr().err
    assert main(argv + ["--scheduler", "not an address"]) == 2
    assert "write the scheduler's address as tcp://HOST:PORT" in capsys.readouterr().err


def test_reversed_seeds_and_a_bad_seed_param_fail_once_up_front(cfg, tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["batch", str(cfg), "--seeds", "5..1", "--seed-param", "sim.seed", "--out", str(out), "-q"]) == 2
    assert "the last seed 1 is before the first 5" in capsys.readouterr().err
    assert main(["batch", str(cfg), "--seeds", "1..3", "--seed-param", "sim.sed", "--out", str(out), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.count("has no parameter 'sed'; did you mean 'seed'") == 1 and not out.exists()


def test_a_member_without_estimates_is_not_ok(write, tmp_path, capsys):
    (tmp_path / "nan.csv").write_text(
        "t,gx,gy,gz,ax,ay,az\n" + "".join(f"{k * 0.02:.2f},nan,nan,nan,0,0,-9.8\n" for k in range(100))
    )
    g = write(
        "nodes:\n  imu: {plugin: csv, params: {path: nan.csv, columns: {t: t, gyro: [gx, gy, gz], "
        "accel: [ax, ay, az]}}}\n  ekf: {plugin: ekf, inputs: {gyro: imu.gyro, accel: imu.accel}}\n",
        "m.yaml",
    )
    code = main(
        [
            "batch",
            str(g),
            "--inputs",
            str(tmp_path / "nan.csv"),
            "--input-param",
            "imu.path",
            "--out",
            str(tmp_path / "b"),
            "-q",
            "--workers",
            "1",
        ]
    )
    out = capsys.readouterr().out
    assert code == 1 and "0 ok, 1 failed" in out and "'ekf' produced no records" in out


def test_eval_does_not_write_into_the_source_checkout(cfg, tmp_path, monkeypatch, capsys):
    repo = tmp_path / "repo"
    (repo / "logs").mkdir(parents=True)
    monkeypatch.setattr(evaluate, "_source_checkout", lambda: repo)
    assert evaluate.default_eval_dir(repo / "logs" / "r.mcap") == repo / "runs" / "r_eval"
    assert evaluate.default_eval_dir(repo / "runs" / "r.mcap") == repo / "runs" / "r_eval"
    assert evaluate.default_eval_dir(tmp_path / "mine" / "r.mcap") == tmp_path / "mine" / "r_eval"
    log = repo / "logs" / "r.mcap"
    assert main(["run", str(cfg), "-o", str(log), "-q"]) == 0
    assert main(["eval", str(log), "--no-plots"]) == 0
    assert f"written to {repo / 'runs' / 'r_eval'}" in capsys.readouterr().out
    assert not (repo / "logs" / "r_eval").exists()
