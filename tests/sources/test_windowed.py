"""Recorded sources read in blocks of rows hand out the same records, bit for bit, as the whole-file reading."""

import shutil

import h5py
import numpy as np
import pytest

from fusionkit.graph import load_graph
from fusionkit.plugins import Registry
from fusionkit.runtime import run_graph
from fusionkit.sources.broad import BroadSource

HDF5 = "broad/02_undisturbed_slow_rotation_B_cut.hdf5"  # 1429 rows
MAT = "broad/01_undisturbed_slow_rotation_A_cut.mat"  # 857 rows, 10 occluded reference rows
SKIP_COUNTERS = ("gaps", "warnings")  # judged per block (documented); every other counter must agree


def same(a, b):
    assert set(a) == set(b)
    for port in a:
        np.testing.assert_array_equal(a[port].t, b[port].t, err_msg=port)
        np.testing.assert_array_equal(a[port].values, b[port].values, err_msg=port)


def counters(src):
    return {k: v for k, v in src.ctx.counters.items() if not k.endswith(SKIP_COUNTERS)}


@pytest.fixture
def broken_trial(tmp_path, fixtures_dir):
    """The HDF5 fixture with NaN gyro rows (one across a block edge of 64 rows) and NaN mag cells."""
    path = tmp_path / "broken.hdf5"
    shutil.copyfile(fixtures_dir / HDF5, path)
    with h5py.File(path, "r+") as f:
        g, m = f["imu_gyr"][()], f["imu_mag"][()]
        g[5:7, 1] = np.nan
        g[62:67, :] = np.nan
        m[127:129, 2] = np.nan
        m[700:900, 0] = np.nan  # a hold across several blocks
        f["imu_gyr"][...], f["imu_mag"][...] = g, m
    return path


@pytest.mark.parametrize("policy", ["drop", "hold"])
@pytest.mark.parametrize("rows", [16, 64, 1000])
def test_broad_blocks_equal_whole(make_node, drain, broken_trial, policy, rows):
    whole = make_node(BroadSource, path=str(broken_trial), policy=policy)
    blocks = make_node(BroadSource, path=str(broken_trial), policy=policy, block_rows=rows)
    assert not whole._windowed and blocks._windowed
    assert blocks.start_time() == whole.start_time() and blocks.end_time() == whole.end_time()
    for w in (0.013, 1.0):
        a = drain(make_node(BroadSource, path=str(broken_trial), policy=policy), w)
        b_src = make_node(BroadSource, path=str(broken_trial), policy=policy, block_rows=rows)
        same(a, drain(b_src, w))
    assert counters(b_src) == counters(whole)
    assert counters(whole)["gyro.nan" if policy == "drop" else "gyro.nan_held"] == 7


def test_mat_trial_in_blocks_keeps_the_occlusions(make_node, drain, fixtures_dir):
    a = drain(make_node(BroadSource, path=str(fixtures_dir / MAT)), 0.5)
    src = make_node(BroadSource, path=str(fixtures_dir / MAT), block_rows=100)
    b = drain(src, 0.5)
    same(a, b)
    assert np.isnan(b["reference"].values).all(axis=1).sum() == 10
    assert src.ctx.counters["reference.nan_kept"] == 10


def test_duration_in_blocks(make_node, drain, fixtures_dir):
    a = drain(make_node(BroadSource, path=str(fixtures_dir / HDF5), duration=1.7), 0.25)
    b = drain(make_node(BroadSource, path=str(fixtures_dir / HDF5), duration=1.7, block_rows=50), 0.25)
    same(a, b)
    assert a["gyro"].t[-1] < 1.7 <= a["gyro"].t[-1] + 0.004


def test_pipeline_result_identical_bit_for_bit(fixtures_dir, tmp_path):
    """broad -> tilt_heading -> ekf [c]: every estimator output the same with the trial read in 64-row blocks."""
    cfg = tmp_path / "g.yaml"
    cfg.write_text(f"""
name: blocks
nodes:
  imu: {{plugin: broad, params: {{path: {fixtures_dir / HDF5}}}}}
  heading:
    plugin: tilt_heading
    inputs: {{mag: imu.mag, accel: imu.accel}}
    params: {{tilt_from: accel, declination: 0 deg}}
  ekf:
    plugin: ekf
    inputs: {{gyro: imu.gyro, accel: imu.accel, mag_heading: heading.heading}}
    params: {{backend: c}}
""")
    reg = Registry.load()
    results = []
    for rows in (1 << 17, 64):
        got = {}
        run_graph(
            load_graph(cfg, reg, [f"imu.block_rows={rows}"]),
            reg,
            None,
            taps=[lambda topic, ch, got=got: got.setdefault(topic, []).append(ch)],
        )
        results.append(
            {k: (np.concatenate([c.t for c in v]), np.concatenate([c.values for c in v])) for k, v in got.items()}
        )
    assert results[0].keys() == results[1].keys() and "/ekf/attitude" in results[0]
    for topic, (t, v) in results[0].items():
        np.testing.assert_array_equal(results[1][topic][0], t, err_msg=topic)
        np.testing.assert_array_equal(results[1][topic][1], v, err_msg=topic)


@pytest.mark.parametrize("rows", [1 << 17, 64])  # the whole file, and blocks
def test_recorded_sources_vouch_for_their_order(make_node, broken_trial, rows):
    """What ``Chunk.ordered`` rests on (the runtime skips its order test for such chunks): a recorded source's
    streams come out of sanitize or its time-order filter strictly increasing, whole or in blocks, and so
    do the windows cut from them."""
    src = make_node(BroadSource, path=str(broken_trial), block_rows=rows)
    last = {p.name: -np.inf for p in BroadSource.outputs}
    t_end = 0.0
    while not src.exhausted:
        t_end += 0.37
        for port, ch in src.read(t_end).items():
            if len(ch):
                assert ch.ordered, port
                assert ch.t[0] > last[port] and bool(np.all(np.diff(ch.t) > 0)) and ch.t[-1] < t_end, port
                last[port] = ch.t[-1]
    assert all(v > 4.9 for v in last.values())  # the 1429 rows at 286 Hz: 5 s
