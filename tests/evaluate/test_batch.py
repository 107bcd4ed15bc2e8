"""Batch runs of fusionkit.batch with an injected trivial run function: local processes and a Dask LocalCluster."""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import pytest

from fusionkit import batch


@dataclass(frozen=True)
class FakeRun:
    """A picklable run function: metrics from the seed; fails (or kills its process) for chosen run ids.

    Every call appends a line to ``<id>.calls`` in ``calls_dir`` (default: the run's folder) so a test can
    count how often a run executed. On a Dask cluster the run's folder is a scratch folder whose files are
    copied back (replacing the earlier copy), so a count across batches needs a ``calls_dir`` of its own.
    """

    fail: tuple[str, ...] = ()
    crash: tuple[str, ...] = ()
    calls_dir: str | None = None

    def __call__(self, config, spec, run_dir):
        with open(Path(self.calls_dir or run_dir) / f"{spec.run_id}.calls", "a") as fh:
            fh.write(f"{os.getpid()}\n")
        seed = int(spec.overrides[0].split("=", 1)[1])
        if spec.run_id in self.crash:
            os._exit(3)
        if spec.run_id in self.fail:
            raise RuntimeError(f"boom at seed {seed}")
        return {
            "60:": {
                "est": {
                    "roll": {"mv_deg": float(seed), "sd_deg": 2.0 * seed},
                    "heading": {"mv_deg": None, "sd_deg": 1.0},
                }
            }
        }


@dataclass(frozen=True)
class FileRun:
    """A picklable run function for recordings: the metric is the size of the file the override names."""

    def __call__(self, config, spec, run_dir):
        param, path = spec.overrides[0].split("=", 1)
        if param != "imu.path":
            raise ValueError(f"unexpected override {spec.overrides[0]}")
        return {"bytes": Path(path).stat().st_size}


def calls(out: Path, run_id: str, folder: str = "runs") -> int:
    p = out / folder / f"{run_id}.calls"
    return len(p.read_text().splitlines()) if p.exists() else 0


@pytest.fixture
def config(tmp_path):
    p = tmp_path / "graph.yaml"
    p.write_text("name: fake\nnodes: {}\n")
    return p


# ------------------------------------------------------------------------------------------ planning


def test_parse_and_plan_seeds():
    assert batch.parse_seeds("3..6") == [3, 4, 5, 6]
    assert batch.parse_seeds("7") == [7]
    for bad in ("5..3", "a..b", "1-4", "-1..2"):
        with pytest.raises(ValueError):
            batch.parse_seeds(bad)
    specs = batch.plan_seeds("0..2", "sim.seed")
    assert [s.run_id for s in specs] == ["seed-0", "seed-1", "seed-2"]
    assert specs[2].overrides == ("sim.seed=2",)
    with pytest.raises(ValueError, match="NODE.PARAM"):
        batch.plan_seeds("0..2", "seed")


def test_plan_inputs_ids_and_absolute_paths(tmp_path):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        (tmp_path / sub / "trial_1.hdf5").write_text("")
    (tmp_path / "a" / "trial_2.hdf5").write_text("")
    specs = batch.plan_inputs(str(tmp_path / "**" / "*.hdf5"), "imu.path")
    # stems collide, so ids are the paths relative to the common folder
    assert [s.run_id for s in specs] == ["a__trial_1", "a__trial_2", "b__trial_1"]
    assert specs[0].overrides == (f"imu.path={(tmp_path / 'a' / 'trial_1.hdf5').resolve()}",)
    specs = batch.plan_inputs(str(tmp_path / "a" / "*.hdf5"), "imu.path")
    assert [s.run_id for s in specs] == ["trial_1", "trial_2"]
    with pytest.raises(ValueError, match="matches no file or folder"):
        batch.plan_inputs(str(tmp_path / "*.nope"), "imu.path")


def test_flatten_and_aggregate_hand_computed():
    recs = [
        {"status": "ok", "metrics": {"w": {"x": 1.0, "y": None, "name": "skip"}}},
        {"status": "ok", "metrics": {"w": {"x": 3.0, "y": 4.0}}},
        {"status": "failed", "metrics": {"w": {"x": 100.0}}},
    ]
    assert batch.flatten_metrics(recs[0]["metrics"])["w.x"] == 1.0
    assert math.isnan(batch.flatten_metrics(recs[0]["metrics"])["w.y"])
    agg = {a.metric: a for a in batch.aggregate(recs)}
    assert agg["w.x"].mean == pytest.approx(2.0) and agg["w.x"].sd == pytest.approx(math.sqrt(2.0))
    assert agg["w.x"].n == 2
    assert agg["w.y"].mean == 4.0 and agg["w.y"].n == 1 and math.isnan(agg["w.y"].sd)


# ---------------------------------------------------------------------------------- local processes


@pytest.mark.slow
def test_local_pool_failure_resume_and_summary(tmp_path, config):
    out = tmp_path / "out"
    specs = batch.plan_seeds("0..4", "sim.seed")
    r = batch.run_batch(config, specs, out, FakeRun(fail=("seed-2",)), workers=2, progress=False)
    assert [x["run_id"] for x in r.records] == [s.run_id for s in specs]
    assert len(r.ok) == 4 and [x["run_id"] for x in r.failed] == ["seed-2"]
    assert r.failed[0]["error"] == "RuntimeError: boom at seed 2"
    assert "Traceback" in r.failed[0]["traceback"]
    rec = json.loads((out / "runs" / "seed-3.json").read_text())
    assert rec["status"] == "ok" and rec["metrics"]["60:"]["est"]["roll"]["mv_deg"] == 3.0
    agg = {a.metric: a for a in r.aggregates}
    # ok seeds 0, 1, 3, 4: mean 2, deviations -2, -1, 1, 2 -> sample SD sqrt(10 / 3)
    assert agg["60:.est.roll.mv_deg"].mean == pytest.approx(2.0)
    assert agg["60:.est.roll.mv_deg"].sd == pytest.approx(math.sqrt(10.0 / 3.0))
    assert agg["60:.est.roll.sd_deg"].mean == pytest.approx(4.0)
    assert agg["60:.est.heading.mv_deg"].n == 0
    for name in ("runs.csv", "aggregate.csv", "summary.json", "summary.md"):
        assert (out / name).exists()
    md = (out / "summary.md").read_text()
    assert "| roll | 2.00 ± 1.83 | 4.00 ± 3.65 |" in md and "boom at seed 2" in md
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["ok"], summary["failed"], summary["resumed"]) == (4, 1, 0)

    # rerun: the four finished runs are skipped, the failed one runs again (and now succeeds)
    r2 = batch.run_batch(config, specs, out, FakeRun(), workers=2, progress=False)
    assert r2.resumed == 4 and len(r2.ok) == 5
    assert [calls(out, s.run_id) for s in specs] == [1, 1, 2, 1, 1]
    agg = {a.metric: a for a in r2.aggregates}
    assert agg["60:.est.roll.mv_deg"].sd == pytest.approx(math.sqrt(10.0 / 4.0))

    # a changed graph is a different batch: nothing is skipped
    config.write_text("name: fake2\nnodes: {}\n")
    r3 = batch.run_batch(config, specs[:2], out, FakeRun(), workers=1, progress=False)
    assert r3.resumed == 0 and calls(out, "seed-0") == 2


@pytest.mark.slow
def test_interrupted_batch_resumes_from_what_it_finished(tmp_path, config):
    out = tmp_path / "out"
    # the first two runs of a five-run batch, as an interrupted batch would have left them
    batch.run_batch(config, batch.plan_seeds("0..1", "sim.seed"), out, FakeRun(), workers=1, progress=False)
    r = batch.run_batch(config, batch.plan_seeds("0..4", "sim.seed"), out, FakeRun(), workers=2, progress=False)
    assert r.resumed == 2 and len(r.ok) == 5
    assert [calls(out, f"seed-{i}") for i in range(5)] == [1, 1, 1, 1, 1]


@pytest.mark.slow
def test_a_crashing_worker_fails_only_its_run(tmp_path, config):
    out = tmp_path / "out"
    r = batch.run_batch(
        config, batch.plan_seeds("0..3", "sim.seed"), out, FakeRun(crash=("seed-1",)), workers=2, progress=False
    )
    assert [x["run_id"] for x in r.failed] == ["seed-1"]
    assert "process died" in r.failed[0]["error"]
    assert sorted(x["run_id"] for x in r.ok) == ["seed-0", "seed-2", "seed-3"]


@pytest.mark.slow
def test_batch_command_over_recordings(tmp_path, config, capsys, monkeypatch):
    data = tmp_path / "data"
    data.mkdir()
    for name, size in (("t1.hdf5", 10), ("t2.hdf5", 30), ("t3.hdf5", 20), ("skip.txt", 99)):
        (data / name).write_bytes(b"x" * size)
    monkeypatch.chdir(tmp_path)  # relative out_dir and config: resolved before they reach the workers
    r = batch.batch_command(
        config.name,
        inputs=str(data / "*.hdf5"),
        input_param="imu.path",
        out_dir="out",
        workers=2,
        progress=False,
        run_function=FileRun(),
    )
    assert "3 runs, 3 ok, 0 failed" in batch.summary_text(config.name, r)
    assert [x["run_id"] for x in r.records] == ["t1", "t2", "t3"]
    assert [x["metrics"]["bytes"] for x in r.records] == [10, 30, 20]
    agg = {a.metric: a for a in r.aggregates}
    assert (agg["bytes"].mean, agg["bytes"].sd, agg["bytes"].n) == (20.0, 10.0, 3)
    assert r.out_dir == (tmp_path / "out") and (tmp_path / "out" / "runs" / "t2.json").exists()


def test_batch_command_validates_the_plan(tmp_path, config):
    with pytest.raises(ValueError, match="either"):
        batch.batch_command(config, out_dir=tmp_path)
    with pytest.raises(ValueError, match="either"):
        batch.batch_command(config, inputs="*.x", input_param="a.b", seeds="0..1", seed_param="a.c", out_dir=tmp_path)
    with pytest.raises(batch.BatchError, match=r"--log-compression: .*'zip'.*none, lz4, zstd"):
        batch.batch_command(config, seeds="0..1", seed_param="a.c", out_dir=tmp_path, log_compression="zip")
    assert not (tmp_path / "runs").exists()  # refused before any member ran


def test_run_batch_refuses_duplicate_ids(tmp_path, config):
    s = batch.RunSpec("a", ("x.y=1",))
    with pytest.raises(ValueError, match="unique"):
        batch.run_batch(config, [s, s], tmp_path, FakeRun(), progress=False)


# ---------------------------------------------------------------------------------------------- Dask


@pytest.mark.slow
def test_dask_local_cluster(tmp_path, config):
    distributed = pytest.importorskip("dask.distributed")
    out = tmp_path / "out"
    (tmp_path / "calls").mkdir()
    counted = str(tmp_path / "calls")
    specs = batch.plan_seeds("0..3", "sim.seed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        r = batch.run_batch(
            config,
            specs,
            out,
            FakeRun(fail=("seed-0",), calls_dir=counted),
            scheduler=cluster.scheduler_address,
            progress=False,
        )
        assert [x["run_id"] for x in r.failed] == ["seed-0"]
        assert r.failed[0]["error"] == "RuntimeError: boom at seed 0"
        assert len(r.ok) == 3
        # the runs really ran in the cluster's worker processes, not here
        assert {x["pid"] for x in r.ok}.isdisjoint({os.getpid()})
        agg = {a.metric: a for a in r.aggregates}
        assert agg["60:.est.roll.mv_deg"].mean == pytest.approx(2.0)
        assert agg["60:.est.roll.mv_deg"].sd == pytest.approx(1.0)
        r2 = batch.run_batch(
            config, specs, out, FakeRun(calls_dir=counted), scheduler=cluster.scheduler_address, progress=False
        )
        assert r2.resumed == 3 and len(r2.ok) == 4
        assert calls(tmp_path, "seed-0", "calls") == 2 and calls(tmp_path, "seed-3", "calls") == 1


# ------------------------------------------------------------------------------- the real run function


AID_PORT = {"ekf": "gps_heading", "bplpo": "gps_heading", "complementary": "heading"}


def available_estimator() -> str | None:
    """The first registered estimator usable in the test graph, or None (also when there is no simulator)."""
    from fusionkit.plugins import Registry

    known = set(Registry.load().plugins)
    if "sim_vehicle" not in known or "gps_course" not in known:
        return None
    return next((e for e in AID_PORT if e in known), None)


def sim_config(tmp_path: Path, duration: float) -> Path:
    """A simulated drive into one estimator, written to ``tmp_path``; skips when the plugins are missing."""
    est = available_estimator()
    if est is None:
        pytest.skip("needs the sim_vehicle source and one of the estimators ekf, bplpo, complementary")
    cfg = tmp_path / "sim.yaml"
    cfg.write_text(f"""name: seeds
nodes:
  sim:
    plugin: sim_vehicle
    params: {{preset: test1, duration: {duration}, seed: 0}}
  course:
    plugin: gps_course
    inputs: {{gps: sim.gps}}
  est:
    plugin: {est}
    inputs: {{gyro: sim.gyro, accel: sim.accel, {AID_PORT[est]}: course.heading}}
""")
    return cfg


@pytest.mark.slow
def test_batch_command_over_seeds_with_the_real_runtime(tmp_path, capsys):
    cfg = sim_config(tmp_path, duration=12)
    out = tmp_path / "batch"
    r = batch.batch_command(
        cfg, seeds="3..4", seed_param="sim.seed", out_dir=out, workers=2, progress=False, windows=["2:"]
    )
    printed = batch.summary_text(cfg, r)
    assert "2 runs, 2 ok, 0 failed" in printed and "| roll |" in printed
    assert len(r.ok) == 2, r.failed
    for rec in r.ok:
        assert Path(rec["log"]).exists()
        stats = rec["metrics"]["2:"]["est"]
        # Euler errors, the rotation-distance errors (every source with a reference has them), gimbal lock
        assert set(stats) == {"roll", "pitch", "heading", "broad", "gimbal_lock_fraction"}
        # 12 s at the simulator's 50 Hz IMU rate, from 2 s on
        assert stats["roll"]["n"] == 500 == stats["broad"]["n"]
        assert stats["gimbal_lock_fraction"] == 0.0
    # different seeds give different noise, so different statistics
    assert r.ok[0]["metrics"] != r.ok[1]["metrics"]
    # the logged run evaluates to the same numbers as the batch recorded
    from fusionkit.evaluate import evaluate_run

    again = evaluate_run(r.ok[0]["log"], ["2:"]).metrics()
    assert again["2:"]["est"]["pitch"]["sd_deg"] == pytest.approx(r.ok[0]["metrics"]["2:"]["est"]["pitch"]["sd_deg"])

    # a bad override is a failed run with the runtime's error, and the others still finish
    r = batch.run_batch(
        cfg, [batch.RunSpec("bad", ("sim.seed=-5",)), *batch.plan_seeds("3", "sim.seed")], out, progress=False
    )
    assert [x["run_id"] for x in r.failed] == ["bad"] and "seed" in r.failed[0]["error"]
    assert r.resumed == 1 and len(r.ok) == 1


@pytest.mark.slow
def test_batch_members_log_with_the_compression_asked_for(tmp_path):
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from fusionkit.evaluate import evaluate_run

    cfg = sim_config(tmp_path, duration=6)
    metrics = {}
    for codec, expect in (("zstd:3", "zstd"), (None, "")):
        out = tmp_path / f"batch-{expect or 'none'}"
        r = batch.batch_command(
            cfg, seeds="1", seed_param="sim.seed", out_dir=out, workers=1, progress=False, log_compression=codec
        )
        assert len(r.ok) == 1, r.failed
        log = r.ok[0]["log"]
        with open(log, "rb") as f:
            chunks = [
                rec for rec in StreamReader(f, skip_magic=False, emit_chunks=True).records if isinstance(rec, Chunk)
            ]
        assert chunks and {c.compression for c in chunks} == {expect}
        metrics[expect] = r.ok[0]["metrics"]
        window = next(iter(metrics[expect]))
        again = evaluate_run(log, [window]).metrics()[window]["est"]["roll"]
        assert again["rmse_deg"] == metrics[expect][window]["est"]["roll"]["rmse_deg"]
    # the same seed: the codec changes the file's bytes, not what it holds
    assert metrics["zstd"] == metrics[""]
