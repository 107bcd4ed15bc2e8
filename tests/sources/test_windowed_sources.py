"""KITTI OXTS and ROS 2 bags read in blocks give, bit for bit, what the whole reading gives, whatever the window.

Windows of 1 s, 7.3 s and one window for the whole recording; blocks small enough that the fixtures take
many of them (the whole reading is one block, as every recording of these sources was read before).
"""

import numpy as np
import pytest

from fusionkit.sources.kitti import KittiOxtsSource

from .test_windowed import counters, same

WINDOWS = (1.0, 7.3, 1e9)
DRIVE = "kitti/2011_10_03_drive_0027_cut"  # 80 samples


@pytest.mark.parametrize(
    "params",
    [{}, {"inject_errors": True, "seed": 3, "gps_rate": 2.0}, {"inject_errors": True, "gyro_bias_instability": 0.0}],
)
@pytest.mark.parametrize("rows", [16, 7])
def test_kitti_blocks_equal_whole(make_node, drain, fixtures_dir, params, rows):
    path = str(fixtures_dir / DRIVE)
    whole_src = make_node(KittiOxtsSource, path=path, **params)
    assert not whole_src._windowed
    whole = {p.name: whole_src.stream(p.name) for p in whole_src.outputs}
    for window in WINDOWS:
        src = make_node(KittiOxtsSource, path=path, block_rows=rows, **params)
        assert src._windowed and src.end_time() == whole_src.end_time()
        same(whole, drain(src, window))
        assert src.injected == whole_src.injected and counters(src) == counters(whole_src)


# -- ROS 2 bags ------------------------------------------------------------------------------------


def messy_bag(tmp_path, odometry=False, n=400):
    """IMU at 100 Hz (stamps running up to 35 ms behind the bag's order, orientation in part, covariances that
    change), mag at 20 Hz, a fix at 2 Hz that starts late and loses its fix, velocity at 10 Hz."""
    from .test_ros2_bag import T0_NS, Bag, header, imu_msg

    rng = np.random.default_rng(7)
    bag = Bag(tmp_path / ("odom.mcap" if odometry else "messy.mcap"))
    s = np.sqrt(0.5)
    for k in range(n):
        log = T0_NS + k * 10_000_000
        late = int(rng.integers(0, 4)) * 11_000_000 if k % 9 == 0 else 0
        w_cov = [1e-4 * (1 + (k // 150)), 0, 0, 0, 2e-4, 0, 0, 0, 3e-4]
        q_cov = [0.01] + [0.0] * 8 if 100 <= k < 250 else None
        bag.add(
            "/imu",
            "sensor_msgs/Imu",
            imu_msg(log - late, w=rng.normal(0, 0.1, 3).tolist(), w_cov=w_cov, q_xyzw=(0, 0, s, s), q_cov=q_cov),
            log,
        )
        if k % 5 == 2:
            bag.add(
                "/mag",
                "sensor_msgs/MagneticField",
                {
                    "header": header(log + 3),
                    "magnetic_field": {"x": 2e-5, "y": -1e-5 * k / n, "z": -4e-5},
                    "magnetic_field_covariance": [1e-14, 0, 0, 0, 1e-14, 0, 0, 0, 4e-14],
                },
                log + 5,
            )
        if k % 50 == 7 and k > 60:
            bag.add(
                "/fix",
                "sensor_msgs/NavSatFix",
                {
                    "header": header(log, "gps"),
                    "status": {"status": -1 if 200 < k < 300 else 0, "service": 1},
                    "latitude": 48.1,
                    "longitude": 11.5,
                    "altitude": 520.0,
                    "position_covariance": [4.0, 0, 0, 0, 9.0, 0, 0, 0, 16.0],
                    "position_covariance_type": 2,
                },
                log,
            )
        if k % 10 == 4:
            if odometry:
                bag.add(
                    "/vel",
                    "nav_msgs/Odometry",
                    {
                        "header": header(log, "odom"),
                        "child_frame_id": "base_link",
                        "pose": {
                            "pose": {
                                "position": {"x": 0, "y": 0, "z": 0},
                                "orientation": {"x": 0, "y": 0, "z": s, "w": s},
                            },
                            "covariance": [0.0] * 36,
                        },
                        "twist": {
                            "twist": {"linear": {"x": 3.0, "y": 1.0, "z": 0}, "angular": {"x": 0, "y": 0, "z": 0}},
                            "covariance": [0.0] * 36,
                        },
                    },
                    log,
                )
            else:
                bag.add(
                    "/vel",
                    "geometry_msgs/TwistStamped",
                    {
                        "header": header(log + 1, "gps"),
                        "twist": {"linear": {"x": 1.0, "y": 2.0, "z": 0.5}, "angular": {"x": 0, "y": 0, "z": 0}},
                    },
                    log,
                )
    return bag.close()


@pytest.mark.parametrize("odometry", [False, True])
@pytest.mark.parametrize("rows, step", [(16, 2048), (100, 2048), (100, 7)])
def test_ros2_blocks_equal_whole(make_node, drain, tmp_path, monkeypatch, odometry, rows, step):
    from fusionkit.sources import ros2_bag
    from fusionkit.sources.ros2_bag import Ros2BagSource

    monkeypatch.setattr(ros2_bag, "DECODE_STEP", step)  # messages decoded and converted this many at a time

    path = str(messy_bag(tmp_path, odometry))
    whole_src = make_node(Ros2BagSource, path=path)
    assert not whole_src._windowed
    whole = {p.name: whole_src.stream(p.name) for p in whole_src.outputs}
    assert len(whole["reference"]) == 150 and whole_src.ctx.counters["/imu.reordered"] > 0
    assert 0 < whole["gps"].col("valid").sum() < len(whole["gps"])
    for window in WINDOWS:
        src = make_node(Ros2BagSource, path=path, block_rows=rows)
        assert src._windowed and src.time_origin() == whole_src.time_origin()
        same(whole, drain(src, window))
        assert counters(src) == counters(whole_src)
        assert src.state_metadata() == whole_src.state_metadata()


def test_ros2_a_topic_without_orientation_does_not_read_ahead(make_node, tmp_path):
    """The reference port stays empty (no orientation in the bag): the blocks are still read one at a time."""
    from fusionkit.sources.ros2_bag import Ros2BagSource

    from .test_ros2_bag import imu_bag

    src = make_node(Ros2BagSource, path=str(imu_bag(tmp_path, n=2000).close()), block_rows=100)
    src.read(1.0)
    assert sum(len(c) for c in src._buf.values()) < 2 * 3 * 100


def test_weighted_median_is_numpys_median():
    from fusionkit.sources.ros2_bag import weighted_median

    rng = np.random.default_rng(2)
    for n in (1, 2, 3, 10, 101):
        rows = rng.integers(0, 4, (n, 3)).astype(float) * 0.1  # few distinct values, many repeats
        uniq, inverse = np.unique(rows, axis=0, return_inverse=True)
        counts = np.bincount(inverse.reshape(-1))
        np.testing.assert_array_equal(weighted_median(uniq, counts), np.median(rows, axis=0))


def test_cdr_stamp_both_byte_orders():
    import struct

    from fusionkit.sources.ros2_bag import cdr_stamp_ns

    assert (
        cdr_stamp_ns(b"\x00\x01\x00\x00" + struct.pack("<iI", 1_700_000_000, 123_456_789) + b"rest")
        == 1_700_000_000_123_456_789
    )
    assert cdr_stamp_ns(b"\x00\x00\x00\x00" + struct.pack(">iI", -2, 5)) == -2_000_000_000 + 5


def test_close_stops_the_reading_and_closes_the_file(make_node, tmp_path):
    """The runtime calls close() at the end of every run, a failed one too: the bag's file is closed then."""
    import gc

    from fusionkit.sources.ros2_bag import Ros2BagSource

    from .test_ros2_bag import imu_bag

    src = make_node(Ros2BagSource, path=str(imu_bag(tmp_path, n=500).close()), block_rows=50)
    src.read(0.5)
    frame = src._blocks.gi_frame
    assert frame is not None and any(getattr(v, "closed", None) is False for v in frame.f_locals.values())
    fh = next(v for v in frame.f_locals.values() if getattr(v, "closed", None) is False)
    src.close()
    gc.collect()
    assert fh.closed


def test_kitti_data_files_without_a_list_of_paths(tmp_path):
    from fusionkit.sources.kitti import _data_files, _Numbered

    data = tmp_path / "data"
    data.mkdir()
    for k in range(12):
        (data / f"{k:010d}.txt").write_text("")
    files = _data_files(data)
    assert isinstance(files, _Numbered) and list(files) == sorted(data.glob("*.txt")) and files[-1] == files[11]
    assert list(files[3:7]) == sorted(data.glob("*.txt"))[3:7] and len(files[3:7]) == 4 and files[3:7][-1] == files[6]
    (data / "0000000013.txt").write_text("")  # a gap in the numbers: the sorted list, as before
    assert _data_files(data) == sorted(data.glob("*.txt"))
    (data / "0000000013.txt").unlink()
    (data / "note.txt").write_text("")
    assert _data_files(data) == sorted(data.glob("*.txt"))
