"""Issue 15, batch: a Dask cluster whose workers do not see the client's folder.

A `dask scheduler` and two `dask worker` processes on 127.0.0.1, each worker with its own working folder,
HOME and TMPDIR, and a preload that makes the client's folder (the graph, ``--out``) invisible to it: any
open, listing, creation, rename or removal there raises PermissionError and is written down. The inputs are
``file://`` URLs in a folder that stands for shared storage (an s3 bucket). The batch, submitted with
``fusionkit batch --scheduler``, must give a local run's results, with every log written into ``--out`` by
the client, resume on the inputs' contents, and fail clearly (never lose silently) above the size limit.
"""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")
pytest.importorskip("fsspec")

from .test_dask_cluster import kill_all, start_scheduler, start_worker, wait_for_workers  # noqa: E402

pytestmark = pytest.mark.slow

GRAPH = """\
name: csvbatch
nodes:
  imu:
    plugin: csv
    params:
      columns: {t: t, gyro: [gx, gy, gz], accel: [ax, ay, az], reference: [qw, qx, qy, qz]}
  ekf: {plugin: ekf, inputs: {gyro: imu.gyro, accel: imu.accel}}
"""

# the worker's preload: the client's folder does not exist for this process
INVISIBLE = textwrap.dedent("""
    import os, sys

    FORBIDDEN = os.path.realpath(os.environ["FK_FORBIDDEN"]) + os.sep
    VIOLATIONS = os.environ["FK_VIOLATIONS"]
    READS = {"open", "os.listdir", "os.scandir"}

    def _paths(args):
        for a in args:
            if isinstance(a, (str, bytes, os.PathLike)):
                p = os.fsdecode(os.fspath(a))
                yield os.path.realpath(p) if p else p

    def hook(event, args):
        if not (event == "open" or event.startswith(("os.", "shutil."))):
            return
        for p in _paths(args):
            if p and (p + os.sep).startswith(FORBIDDEN):
                write = event not in READS or (event == "open" and (
                    (isinstance(args[1], str) and any(c in args[1] for c in "wax+"))
                    or (isinstance(args[2], int) and args[2] & (os.O_WRONLY | os.O_RDWR | os.O_CREAT))))
                with open(VIOLATIONS, "a") as fh:
                    fh.write(f"{'write' if write else 'read'} {event} {p}\\n")
                raise PermissionError(13, "the client's folder is not visible on this worker", p)

    sys.addaudithook(hook)
""")


def write_recording(path: Path, seed: int, n: int = 400) -> None:
    """A level device at rest, FRD/NED, 100 Hz: gyro and accel noise from ``seed``, reference attitude identity."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.01
    rows = np.column_stack(
        [
            t,
            rng.normal(0, 0.01, (n, 3)),
            np.array([0, 0, -9.81]) + rng.normal(0, 0.05, (n, 3)),
            np.tile([1.0, 0, 0, 0], (n, 1)),
        ]
    )
    path.write_text("t,gx,gy,gz,ax,ay,az,qw,qx,qy,qz\n" + "".join(",".join(f"{v:.6f}" for v in r) + "\n" for r in rows))


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """client/ (the graph, --out; invisible to workers), store/ (the inputs, shared), w0/ w1/ (the workers)."""
    root = tmp_path_factory.mktemp("noshare")
    client, store = root / "client", root / "store"
    client.mkdir()
    store.mkdir()
    (client / "g.yaml").write_text(GRAPH)
    for k in range(3):
        write_recording(store / f"rec{k}.csv", k)
    (root / "invisible.py").write_text(INVISIBLE)
    scheduler, port = start_scheduler(root)
    procs = [scheduler]
    workers = []
    try:
        for k in range(2):
            w = root / f"w{k}"
            for sub in ("home", "tmp", "dask"):
                (w / sub).mkdir(parents=True)
            env = {
                **os.environ,
                "HOME": str(w / "home"),
                "TMPDIR": str(w / "tmp"),
                "FK_FORBIDDEN": str(client),
                "FK_VIOLATIONS": str(w / "violations.txt"),
            }
            procs.append(start_worker(port, w, w / "dask", "--preload", str(root / "invisible.py"), env=env))
            workers.append(w)
        wait_for_workers(port, 2)
        yield {
            "address": f"tcp://127.0.0.1:{port}",
            "client": client,
            "store": store,
            "workers": workers,
            "pids": {p.pid for p in procs[1:]},
        }
    finally:
        kill_all(procs)


def batch(site, out: str, *extra: str, scheduler: bool = True) -> tuple[subprocess.CompletedProcess, dict]:
    """``fusionkit batch`` as a user runs it, from the client's folder; returns the process and each record."""
    cmd = [
        sys.executable,
        "-m",
        "fusionkit",
        "batch",
        "g.yaml",
        "--inputs",
        f"file://{site['store']}/*.csv",
        "--input-param",
        "imu.path",
        "--out",
        out,
        "-q",
        *extra,
    ]
    if scheduler:
        cmd += ["--scheduler", site["address"]]
    p = subprocess.run(cmd, cwd=site["client"], capture_output=True, text=True, timeout=600)
    assert "Traceback" not in p.stderr, p.stderr
    runs = site["client"] / out / "runs"
    return p, {f.stem: json.loads(f.read_text()) for f in sorted(runs.glob("*.json"))}


def worker_traces(site) -> tuple[list[str], list[Path]]:
    """What the workers tried in the client's folder, and any file of a run left in their own folders."""
    tried = []
    for w in site["workers"]:
        v = w / "violations.txt"
        tried += v.read_text().splitlines() if v.exists() else []
    left = [
        f
        for w in site["workers"]
        for f in w.rglob("*")
        if f.suffix in (".mcap", ".json", ".csv", ".yaml") or f.name.startswith("fusionkit-")
    ]
    return tried, left


def test_the_workers_never_see_out_dir_and_the_results_equal_a_local_run(site):
    p, remote = batch(site, "out")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "3 runs, 3 ok, 0 failed, 0 resumed" in p.stdout
    assert sorted(remote) == ["rec0", "rec1", "rec2"]
    tried, left = worker_traces(site)
    # the workers really could not see the client's folder (they tried to read the graph there and were
    # refused, so they ran the copy that came with the task), never wrote there, and left nothing behind
    assert tried and all(t.startswith("read open ") and t.endswith("/client/g.yaml") for t in tried), tried
    assert left == [], left
    runs = site["client"] / "out" / "runs"
    from fusionkit.evaluate import evaluate_run

    for rid, rec in remote.items():
        assert rec["status"] == "ok", rec["error"]
        assert rec["pid"] in site["pids"]  # ran on a worker
        assert rec["log"] == str(runs / f"{rid}.mcap")
        # the log came back whole: evaluated here it gives the numbers the worker computed
        assert evaluate_run(rec["log"]).metrics() == rec["metrics"]
    p, local = batch(site, "local", scheduler=False)
    assert p.returncode == 0, p.stderr
    assert {k: r["metrics"] for k, r in local.items()} == {k: r["metrics"] for k, r in remote.items()}
    assert (site["client"] / "out" / "aggregate.csv").read_text() == (
        site["client"] / "local" / "aggregate.csv"
    ).read_text()

    # resume: nothing changed, nothing runs; a recording changed under its name runs again
    p, again = batch(site, "out")
    assert "3 resumed" in p.stdout and again == remote
    write_recording(site["store"] / "rec1.csv", 99)
    try:
        p, again = batch(site, "out")
        assert p.returncode == 0 and "3 ok, 0 failed, 2 resumed" in p.stdout, p.stdout
        assert again["rec1"]["metrics"] != remote["rec1"]["metrics"] and again["rec0"] == remote["rec0"]
    finally:
        write_recording(site["store"] / "rec1.csv", 1)


def test_logs_above_the_limit_fail_clearly_and_results_can_go_to_a_url(site):
    p, recs = batch(site, "small", "--max-result-mb", "0.001")
    assert p.returncode == 1 and "3 runs, 0 ok, 3 failed" in p.stdout, p.stdout
    for rec in recs.values():
        assert "more than the 1,048 bytes that travel back to the client" in rec["error"]
        assert rec["log"] is None
    assert not list((site["client"] / "small" / "runs").glob("*.mcap"))  # nothing half-delivered
    # the same batch with its logs written by the workers to storage they share (here a folder by URL)
    url = f"file://{site['store']}/results"
    p, recs = batch(site, "small", "--max-result-mb", "0.001", "--results", url)
    assert p.returncode == 0 and "3 runs, 3 ok, 0 failed" in p.stdout, p.stdout
    from fusionkit.evaluate import evaluate_run

    for rid, rec in recs.items():
        assert rec["log"] == f"{url}/{rid}.mcap"
        assert evaluate_run(site["store"] / "results" / f"{rid}.mcap").metrics() == rec["metrics"]
    assert not list((site["client"] / "small" / "runs").glob("*.mcap"))
    tried, left = worker_traces(site)
    assert all(t.startswith("read ") for t in tried) and left == [], (tried, left)
