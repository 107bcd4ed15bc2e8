"""Issue 15, batch: a Dask cluster as users run it (a `dask scheduler` and two `dask worker` processes on
127.0.0.1), one worker SIGKILLed mid-batch: the batch completes with the results of a local run."""

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from fusionkit import batch  # noqa: E402

pytestmark = pytest.mark.slow

GRAPH = """\
name: dask
nodes:
  sim: {plugin: sim_vehicle, params: {preset: test1, duration: 6 s, seed: 0}}
  ekf: {plugin: ekf, inputs: {gyro: sim.gyro, accel: sim.accel}}
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_port(port: int, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=1):
                return
        except OSError:
            time.sleep(0.3)
    raise TimeoutError(f"nothing listens on {port}")


def start_scheduler(cwd: Path) -> tuple[subprocess.Popen, int]:
    """A `dask scheduler` on 127.0.0.1 at a free port, started from ``cwd``; returns once it listens."""
    port = free_port()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "distributed.cli.dask_scheduler",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--no-dashboard",
        ],
        cwd=cwd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_port(port, 90)
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    return proc, port


def start_worker(port: int, cwd: Path, local_dir: Path, *extra: str, env=None) -> subprocess.Popen:
    """A one-thread `dask worker` without a nanny (SIGKILL ends it for good), attached to ``port``."""
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "distributed.cli.dask_worker",
            f"tcp://127.0.0.1:{port}",
            "--no-nanny",
            "--nthreads",
            "1",
            "--no-dashboard",
            "--local-directory",
            str(local_dir),
            *extra,
        ],
        cwd=cwd,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def wait_for_workers(port: int, n: int) -> None:
    from distributed import Client

    with Client(f"tcp://127.0.0.1:{port}", timeout="60s") as c:
        c.wait_for_workers(n, timeout=90)


def kill_all(procs: list[subprocess.Popen]) -> None:
    for p in reversed(procs):
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
        p.wait()


@pytest.fixture
def cluster(tmp_path):
    scheduler, port = start_scheduler(tmp_path)
    procs = [scheduler]
    try:
        for k in range(2):
            w = tmp_path / f"w{k}"
            w.mkdir()
            procs.append(start_worker(port, w, w))
        wait_for_workers(port, 2)
        yield f"tcp://127.0.0.1:{port}", procs[1:]
    finally:
        kill_all(procs)


def test_a_worker_killed_mid_batch_loses_nothing(tmp_path, cluster):
    address, workers = cluster
    cfg = tmp_path / "g.yaml"
    cfg.write_text(GRAPH)
    specs = batch.plan_seeds("0..5", "sim.seed")
    out = tmp_path / "out"
    import threading

    def kill_one_after_the_first_record():
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and not list((out / "runs").glob("*.json")):
            time.sleep(0.1)
        os.kill(workers[0].pid, signal.SIGKILL)

    killer = threading.Thread(target=kill_one_after_the_first_record, daemon=True)
    killer.start()
    r = batch.run_batch(cfg, specs, out, scheduler=address, progress=False)
    killer.join(timeout=5)
    try:  # SIGKILL is delivered at once, but the process is reaped a moment later (seen under load)
        workers[0].wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass
    assert workers[0].poll() is not None, "the worker was not killed during the batch"
    assert len(r.ok) + len(r.failed) == len(specs)
    # a member lost with the killed worker is recorded as failed, never silently missing; a rerun resumes it
    r2 = batch.run_batch(cfg, specs, out, scheduler=address, progress=False)
    assert len(r2.ok) == len(specs) and r2.resumed == len(r.ok)
    local = batch.run_batch(cfg, specs, tmp_path / "local", workers=1, progress=False)
    by_id = {x["run_id"]: x["metrics"] for x in local.records}
    for rec in r2.records:
        assert rec["metrics"] == by_id[rec["run_id"]], rec["run_id"]
