"""Issue 15, batch: inputs given as fsspec URLs, and a member's files travelling back to the client.

``memory://`` lives in one process, so these tests call the member's code (:func:`batch.execute_run`) here;
tests/reliability/test_dask_no_shared_fs.py runs the same code on a real Dask cluster with ``file://`` URLs.
"""

import hashlib
import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import pytest

fsspec = pytest.importorskip("fsspec")

from fusionkit import batch, cli  # noqa: E402


@dataclass(frozen=True)
class SeeInput:
    """Picklable: reports the path it was given and a digest of what is there; writes a fake log."""

    log_bytes: int = 100

    def __call__(self, config, spec, run_dir):
        path = Path(spec.overrides[0].split("=", 1)[1])
        files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path] * path.is_file()
        digest = hashlib.sha256(b"".join(p.read_bytes() for p in files)).hexdigest()
        (Path(run_dir) / f"{spec.run_id}.mcap").write_bytes(b"m" * self.log_bytes)
        (Path(run_dir) / "extra.txt").write_text(spec.run_id)
        return {"seen": str(path), "sha": digest, "n": len(files), "config": Path(config).read_text()}


@pytest.fixture
def memory_root():
    root = f"/fk-{uuid.uuid4().hex}"
    fs = fsspec.filesystem("memory")
    fs.pipe(
        {
            f"{root}/a.csv": b"t\n0\n",
            f"{root}/b.csv": b"t\n0\n1\n",
            f"{root}/notes.txt": b"-",
            f"{root}/drive/oxts/1.txt": b"1",
            f"{root}/drive/oxts/2.txt": b"22",
        }
    )
    yield root
    fs.rm(root, recursive=True)


@pytest.fixture
def cfg(tmp_path):
    p = tmp_path / "g.yaml"
    p.write_text("name: fake\nnodes: {}\n")
    return p


def test_plan_inputs_over_a_url_keeps_the_urls(memory_root):
    specs = batch.plan_inputs(f"memory://{memory_root}/*.csv", "imu.path")
    assert [s.run_id for s in specs] == ["a", "b"]
    assert specs[0].overrides == (f"imu.path=memory://{memory_root}/a.csv",)
    assert specs[1].label == f"memory://{memory_root}/b.csv"
    folder = batch.plan_inputs(f"memory://{memory_root}/drive", "kitti.path")  # no glob: the folder itself
    assert [s.run_id for s in folder] == ["drive"]
    with pytest.raises(batch.BatchError, match="matches no file or folder"):
        batch.plan_inputs(f"memory://{memory_root}/*.hdf5", "imu.path")
    with pytest.raises(batch.BatchError, match="fsspec cannot open this URL"):
        batch.plan_inputs("nosuchprotocol://x/*.csv", "imu.path")


def test_the_resume_key_follows_a_urls_contents(memory_root):
    fs = fsspec.filesystem("memory")
    a, drive = (batch.plan_inputs(f"memory://{memory_root}/{g}", "imu.path")[0] for g in ("a.csv", "drive"))
    before, before_drive = batch.inputs_digest(a), batch.inputs_digest(drive)
    assert batch.inputs_digest(a) == before
    fs.pipe(f"{memory_root}/a.csv", b"t\n9\n")  # same name and size, new contents
    assert batch.inputs_digest(a) != before
    fs.pipe(f"{memory_root}/drive/oxts/3.txt", b"333")  # a file more in the folder
    assert batch.inputs_digest(drive) != before_drive


def test_a_member_fetches_its_url_input_and_removes_its_scratch_folder(memory_root, cfg, tmp_path):
    spec = batch.plan_inputs(f"memory://{memory_root}/b.csv", "imu.path")[0]
    rec = batch.execute_run(SeeInput(), str(cfg), spec, str(tmp_path / "runs"))
    assert rec["status"] == "ok", rec["error"]
    seen = Path(rec["metrics"]["seen"])
    # the run function saw a local copy with the URL's bytes, in a scratch folder under TMPDIR, since removed
    assert rec["metrics"]["sha"] == hashlib.sha256(b"t\n0\n1\n").hexdigest()
    assert Path(os.path.commonpath([seen, Path(os.environ.get("TMPDIR", "/tmp")).resolve()])) != Path("/")
    assert not seen.exists() and not seen.parent.parent.exists()
    assert rec["overrides"] == list(spec.overrides)  # the record keeps the URL: resume matches on it
    # a folder (a KITTI drive) is fetched whole
    drive = batch.plan_inputs(f"memory://{memory_root}/drive", "kitti.path")[0]
    rec = batch.execute_run(SeeInput(), str(cfg), drive, str(tmp_path / "runs"))
    assert rec["status"] == "ok" and rec["metrics"]["n"] == 2
    assert rec["metrics"]["sha"] == hashlib.sha256(b"122").hexdigest()
    # a URL that cannot be fetched fails its member, naming the URL
    gone = batch.RunSpec("gone", (f"imu.path=memory://{memory_root}/gone.csv",))
    rec = batch.execute_run(SeeInput(), str(cfg), gone, str(tmp_path / "runs"))
    assert rec["status"] == "failed" and f"memory://{memory_root}/gone.csv" in rec["error"]


def test_a_file_url_is_read_in_place(tmp_path, cfg):
    data = tmp_path / "data"
    data.mkdir()
    (data / "x.csv").write_bytes(b"t\n0\n")
    specs = batch.plan_inputs(f"file://{data}/*.csv", "imu.path")
    assert specs[0].overrides == (f"imu.path=file://{data}/x.csv",)
    r = batch.run_batch(cfg, specs, tmp_path / "out", SeeInput(), workers=1, progress=False)
    assert r.ok[0]["metrics"]["seen"] == str(data / "x.csv")
    (data / "x.csv").write_bytes(b"t\n1\n")  # new contents: run again, not resumed
    r = batch.run_batch(cfg, specs, tmp_path / "out", SeeInput(), workers=1, progress=False)
    assert r.resumed == 0
    r = batch.run_batch(cfg, specs, tmp_path / "out", SeeInput(), workers=1, progress=False)
    assert r.resumed == 1


def test_a_members_files_travel_back_and_the_client_writes_them(cfg, tmp_path):
    spec = batch.RunSpec("s1", ("sim.seed=1",))
    copy = batch.ConfigCopy("/nonexistent/folder/g.yaml", cfg.read_bytes(), batch.config_digest(str(cfg)))
    rec = batch.execute_run(SeeInput(log_bytes=3000), copy, spec, None, batch.Delivery(limit=10_000))
    assert rec["status"] == "ok", rec["error"]
    # the graph came as text: the member read it from its own copy
    assert rec["metrics"]["config"] == cfg.read_text()
    assert rec["files"] == {"s1.mcap": b"m" * 3000, "extra.txt": b"s1"} and rec["log"] == "s1.mcap"
    runs = tmp_path / "out" / "runs"
    batch.receive_files(rec, runs)
    assert (runs / "s1.mcap").read_bytes() == b"m" * 3000 and (runs / "extra.txt").read_text() == "s1"
    assert rec["log"] == str(runs.resolve() / "s1.mcap") and "files" not in rec
    # a returned name can never leave the run folder
    with pytest.raises(batch.BatchError, match="outside"):
        batch.receive_files({"run_id": "x", "files": {"../evil": b""}, "log": None}, runs)


def test_the_graph_is_read_where_the_worker_sees_the_same_file(cfg, tmp_path):
    # a shared filesystem: the client's file itself, so the graph's relative paths keep their meaning
    same = batch.ConfigCopy(str(cfg), cfg.read_bytes(), batch.config_digest(str(cfg)))
    assert same.usable_path(tmp_path / "scratch") == str(cfg)
    # a different file at that path on the worker: the copy that came with the task
    other = batch.ConfigCopy(str(cfg), b"name: other\nnodes: {}\n", "0" * 64)
    copy = Path(other.usable_path(tmp_path / "scratch"))
    assert copy != cfg and copy.read_bytes() == b"name: other\nnodes: {}\n"


def test_files_above_the_limit_fail_the_member_and_say_so(cfg):
    spec = batch.RunSpec("big", ("sim.seed=1",))
    rec = batch.execute_run(SeeInput(log_bytes=5000), str(cfg), spec, None, batch.Delivery(limit=4096))
    assert rec["status"] == "failed" and "files" not in rec and rec["log"] is None
    assert (
        "(big.mcap, extra.txt) weigh 5,003 bytes, more than the 4,096 bytes" in rec["error"]
        and "--results URL" in rec["error"]
    )
    assert "--max-result-mb" in rec["error"]


def test_results_written_to_a_url_by_the_member(cfg, tmp_path):
    store = tmp_path / "store"
    spec = batch.RunSpec("s2", ("sim.seed=2",))
    rec = batch.execute_run(SeeInput(), str(cfg), spec, None, batch.Delivery(url=f"file://{store}/batch"))
    assert rec["status"] == "ok", rec["error"]
    assert rec["log"] == f"file://{store}/batch/s2.mcap" and "files" not in rec
    assert (store / "batch" / "s2.mcap").read_bytes() == b"m" * 100


def test_the_cli_default_limit_is_the_modules():
    assert batch.MAX_RESULT_BYTES == 256 << 20
    helps = {a.dest: a.help for a in cli.build_parser()._subparsers._group_actions[0].choices["batch"]._actions}
    assert "default 256," in helps["max_result_mb"]


def test_a_bad_results_url_fails_up_front_and_writes_nothing(cfg, tmp_path):
    with pytest.raises(batch.BatchError, match="nosuch://x: fsspec cannot open this URL"):
        batch.run_batch(
            cfg, [batch.RunSpec("a", ("x.y=1",))], tmp_path / "out", SeeInput(), results="nosuch://x", progress=False
        )
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("value", ["nan", "1e400", "-1"])
def test_a_bad_size_limit_is_a_usage_error(cfg, tmp_path, capsys, value):
    assert (
        cli.main(
            [
                "batch",
                str(cfg),
                "--seeds",
                "1",
                "--seed-param",
                "sim.seed",
                "--out",
                str(tmp_path / "o"),
                "--max-result-mb",
                value,
                "-q",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "--max-result-mb must be a finite number of MiB, at least 0" in err and "Traceback" not in err
