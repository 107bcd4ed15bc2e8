"""A batch over BROAD trials with the real runtime: through a Dask LocalCluster and the local process pool.

The committed fixtures always run; the nine trials of ../shared/data/broad run too when present, each
shortened to its first 8 s so that the suite stays fast.
"""

from pathlib import Path

import pytest

from fusionkit import batch

pytestmark = pytest.mark.slow  # end-to-end runs of several seconds each


ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "fixtures" / "broad"
SHARED = ROOT.parent / "shared" / "data" / "broad"

GRAPH = """\
name: broad_batch
nodes:
  imu: {plugin: broad, params: {path: PLACEHOLDER, duration: 8 s}}
  heading: {plugin: tilt_heading, inputs: {mag: imu.mag, accel: imu.accel}}
  ekf:
    plugin: ekf
    inputs: {gyro: imu.gyro, accel: imu.accel, mag_heading: heading.heading}
    params: {init_duration: 0.2 s}
"""


def trials() -> list[Path]:
    found = sorted(FIXTURES.glob("*.hdf5")) + sorted(FIXTURES.glob("*.mat"))
    if SHARED.is_dir():
        found += sorted(SHARED.glob("*.hdf5")) + sorted(SHARED.glob("*.mat"))
    return found


@pytest.fixture
def setup(tmp_path):
    cfg = tmp_path / "broad.yaml"
    cfg.write_text(GRAPH)
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    for i, f in enumerate(trials()):
        (inputs / f"{i:02d}_{f.name}").symlink_to(f)
    return cfg, str(inputs / "*")


def check(result, n_trials):
    assert len(result.ok) == n_trials, result.failed
    for rec in result.ok:
        m = rec["metrics"]
        (window,) = m
        stats = m[window]["ekf"]
        # occluded reference rows are masked, so some shortened trials have few comparable samples
        if stats["roll"]["n"] > 500:
            assert stats["roll"]["rmse_deg"] < 5 and stats["pitch"]["rmse_deg"] < 5
        broad = stats["broad"]
        # the dataset's own metric, over each trial's movement mask (the first seconds of a full trial
        # are its rest phase, so a shortened trial may have no movement sample yet)
        if broad["n"]:
            assert broad["total_rmse_deg"] >= broad["inclination_rmse_deg"] >= 0
    assert any(rec["metrics"][next(iter(rec["metrics"]))]["ekf"]["broad"]["n"] for rec in result.ok)


def test_broad_batch_on_a_dask_local_cluster(setup, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    cfg, pattern = setup
    n = len(trials())
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} is absent: the nine-trial batch runs where the shared data is")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        result = batch.batch_command(
            cfg,
            inputs=pattern,
            input_param="imu.path",
            out_dir=tmp_path / "dask",
            scheduler=cluster.scheduler_address,
            progress=False,
        )
    check(result, n)


def test_broad_batch_on_the_local_process_pool(setup, tmp_path):
    cfg, pattern = setup
    result = batch.batch_command(
        cfg, inputs=pattern, input_param="imu.path", out_dir=tmp_path / "pool", workers=2, progress=False
    )
    check(result, len(trials()))
