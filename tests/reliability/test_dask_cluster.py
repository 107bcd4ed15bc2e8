"""Issue 15, batch: a Dask cluster as users run it (a `dask scheduler` and two `dask worker` processes on
127.0.0.1), one worker SIGKILLed mid-batch: the batch completes with the results of a local run."""

import os
import signal
import socket
import subprocess
import sys
import time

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


@pytest.fixture
def cluster(tmp_path):
    port = free_port()
    procs = [
        subprocess.Popen(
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
            cwd=tmp_path,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
    ]
    try:
        wait_port(port, 90)
        for k in range(2):
            (tmp_path / f"w{k}").mkdir()
            procs.append(
                subprocess.Popen(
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
                        str(tmp_path / f"w{k}"),
                    ],
                    cwd=tmp_path / f"w{k}",
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                )
            )
        from distributed import Client

        with Client(f"tcp://127.0.0.1:{port}", timeout="60s") as c:
            c.wait_for_workers(2, timeout=90)
        yield f"tcp://127.0.0.1:{port}", procs[1:]
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGKILL)
            p.wait()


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
    assert workers[0].poll() is not None, "the worker was not killed during the batch"
    assert len(r.ok) + len(r.failed) == len(specs)
    # a member lost with the killed worker is recorded as failed, never silently missing; a rerun resumes it
    r2 = batch.run_batch(cfg, specs, out, scheduler=address, progress=False)
    assert len(r2.ok) == len(specs) and r2.resumed == len(r.ok)
    local = batch.run_batch(cfg, specs, tmp_path / "local", workers=1, progress=False)
    by_id = {x["run_id"]: x["metrics"] for x in local.records}
    for rec in r2.records:
        assert rec["metrics"] == by_id[rec["run_id"]], rec["run_id"]
