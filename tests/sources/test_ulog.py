"""ULog source: PX4 topics to canonical streams; FRD and the attitude convention checked against the log itself."""

import numpy as np
import pytest

from fusionkit.math.rotations import quat_conj, quat_mul, quat_rotate, rotvec_to_quat
from fusionkit.sources.ulog import TOPICS, ULogSource
from fusionkit.units import STANDARD_GRAVITY

FIXTURE = "px4/sample_log_small.ulg"  # copied whole from pyulog's test data: 6.5 s on the ground


def rotation_deg(q_a, q_b):
    e = quat_mul(quat_conj(q_a), q_b)
    return np.degrees(2 * np.arccos(np.clip(abs(e[0]), 0, 1)))


def angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


def gravity_check_deg(src, t0, t1):
    """Angle between the mean specific force and the reaction to gravity seen through the reference, deg."""
    a, ref = src.stream("accel"), src.stream("reference")
    rows = (a.t >= t0) & (a.t < t1)
    k = np.searchsorted(ref.t, a.t[rows]).clip(0, len(ref) - 1)
    expected = quat_rotate(quat_conj(ref.cols("qw", "qx", "qy", "qz")[k]), [0.0, 0.0, -STANDARD_GRAVITY]).mean(axis=0)
    return angle_deg(a.values[rows].mean(axis=0), expected)


def gyro_vs_reference_deg(src, t0, duration=1.0, sign=1.0):
    """(reference rotation, error of the integrated gyro) over [t0, t0 + duration), deg."""
    g, ref = src.stream("gyro"), src.stream("reference")
    q = ref.cols("qw", "qx", "qy", "qz")
    i0, i1 = np.searchsorted(g.t, [t0, t0 + duration])
    j0, j1 = np.searchsorted(ref.t, [g.t[i0], g.t[i1]])
    qi = q[j0]
    for k in range(i0, i1):
        qi = quat_mul(qi, rotvec_to_quat(sign * g.values[k] * (g.t[k + 1] - g.t[k])))
    return rotation_deg(q[j0], q[j1]), rotation_deg(qi, q[j1])


@pytest.fixture(scope="module")
def small():
    from fusionkit.node import NodeContext
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "fixtures" / FIXTURE
    params = {p.name: p.default for p in ULogSource.params if not p.required}
    return ULogSource({**params, "path": str(path)}, NodeContext("ulog"))


def test_fixture_streams_rates_and_times(small):
    rates = {
        port: (len(c) - 1) / (c.t[-1] - c.t[0])
        for port in ("gyro", "accel", "mag", "gps", "reference")
        for c in [small.stream(port)]
    }
    assert rates["gyro"] == pytest.approx(200, rel=0.05) and rates["accel"] == pytest.approx(200, rel=0.05)
    assert rates["mag"] == pytest.approx(49, rel=0.05)
    assert rates["gps"] == pytest.approx(5, rel=0.05)
    assert rates["reference"] == pytest.approx(200, rel=0.05)
    # seconds since the log's start: the first records come within 0.2 s of it, the last after 6.5 s
    assert 0 <= small.start_time() < 0.2 and small.end_time() == pytest.approx(6.51, abs=0.02)
    assert not small.ctx.warnings or all("gap" in w for w in small.ctx.warnings)


def test_fixture_at_rest_accel_and_attitude_agree(small):
    f = small.stream("accel").values.mean(axis=0)
    assert np.linalg.norm(f) == pytest.approx(9.7, abs=0.2)
    assert f[2] < -9.5  # already FRD: z down, so the reaction to gravity reads negative
    assert gravity_check_deg(small, 0.0, 7.0) < 1.0


def test_fixture_mag_in_microtesla_and_gps(small):
    norm = np.linalg.norm(small.stream("mag").values, axis=1)
    assert 25 < norm.mean() < 65  # the Earth's field in uT (the log has gauss: about 0.45)
    gps = small.stream("gps")
    np.testing.assert_allclose(gps.col("course"), np.mod(np.arctan2(gps.col("ve"), gps.col("vn")), 2 * np.pi))
    np.testing.assert_allclose(gps.col("speed"), np.hypot(gps.col("vn"), gps.col("ve")))
    assert set(np.unique(gps.col("valid"))) <= {0.0, 1.0}
    assert gps.col("valid").mean() > 0.5


def test_read_window_independent(make_node, fixtures_dir, window_check):
    window_check(lambda: make_node(ULogSource, path=str(fixtures_dir / FIXTURE)), windows=(0.011, 0.7, 10.0))


def test_missing_topics_give_empty_streams_and_warnings(make_node, fixtures_dir, tmp_path):
    from pyulog import ULog

    log = ULog(str(fixtures_dir / FIXTURE), message_name_filter_list=list(TOPICS))
    log._data_list = [d for d in log.data_list if d.name in ("sensor_combined", "vehicle_attitude")]
    reduced = tmp_path / "reduced.ulg"
    log.write_ulog(str(reduced))
    src = make_node(ULogSource, path=str(reduced))
    assert len(src.stream("gyro")) > 1000 and len(src.stream("gps")) == 0 and len(src.stream("mag")) == 0
    assert src.read(np.inf)["gps"].rtype.name == "gps"
    text = "\n".join(src.ctx.warnings)
    assert "'vehicle_gps_position'" in text and "reduced.ulg" in text and "magnetometer" in text


def test_missing_and_foreign_files(make_node, tmp_path):
    with pytest.raises(FileNotFoundError, match=r"ULog file .*nothere.ulg"):
        make_node(ULogSource, path=str(tmp_path / "nothere.ulg"))
    junk = tmp_path / "junk.ulg"
    junk.write_bytes(b"not a ulog at all" * 10)
    with pytest.raises(ValueError, match="junk.ulg: cannot be read as a ULog"):
        make_node(ULogSource, path=str(junk))


@pytest.fixture(scope="module")
def sample():
    from pathlib import Path

    from fusionkit.node import NodeContext

    path = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "px4" / "sample.ulg"
    if not path.exists():
        pytest.skip(f"shared data file {path.resolve()} is absent (PX4 sample.ulg from pyulog)")
    params = {p.name: p.default for p in ULogSource.params if not p.required}
    return ULogSource({**params, "path": str(path)}, NodeContext("ulog"))


def test_shared_small_log_equals_the_fixture(make_node, shared_data, small):
    shared = make_node(ULogSource, path=str(shared_data / "px4" / "sample_log_small.ulg"))
    for port in ("gyro", "accel", "mag", "gps", "reference"):
        np.testing.assert_array_equal(shared.stream(port).values, small.stream(port).values, err_msg=port)


def test_shared_sample_streams(sample):
    assert (len(sample.stream("gyro")) - 1) / sample.stream("gyro").t[-1] == pytest.approx(248, rel=0.05)
    assert len(sample.stream("gps")) == 0
    assert any("'vehicle_gps_position'" in w for w in sample.ctx.warnings)
    # the magnetometer comes from sensor_combined, each sample once though repeated in several messages
    mag = sample.stream("mag")
    assert sample.ctx.counters["mag.repeated_samples_removed"] > 5000
    assert np.all(np.diff(mag.t) > 0)
    assert 25 < np.linalg.norm(mag.values, axis=1).mean() < 65


def test_shared_sample_gyro_integrates_to_ekf_attitude(sample):
    # the log starts with a few seconds of hand-held rotation, then stands still
    for t0 in (2.0, 3.0, 5.0):
        moved, err = gyro_vs_reference_deg(sample, t0)
        _, wrong = gyro_vs_reference_deg(sample, t0, sign=np.array([1.0, -1.0, -1.0]))  # as if FLU
        assert moved > 7 and err < 0.6 and wrong > 5, (t0, moved, err, wrong)


def test_shared_sample_tilted_at_rest(sample):
    # standing tilted by about 7 deg: accel and the EKF attitude agree, as they would not with q inverted
    rpy = np.degrees(sample.stream("reference").values[-1, :3])
    assert abs(rpy[1]) > 5
    assert gravity_check_deg(sample, 20.0, 60.0) < 1.0


def test_shared_sample_mag_steady_in_ned_while_rotating(sample):
    mag, ref = sample.stream("mag"), sample.stream("reference")
    rows = (mag.t > 2.0) & (mag.t < 6.0)
    k = np.searchsorted(ref.t, mag.t[rows]).clip(0, len(ref) - 1)
    ned = quat_rotate(ref.cols("qw", "qx", "qy", "qz")[k], mag.values[rows])
    body = mag.values[rows]
    assert np.abs(ned.std(axis=0)).max() < 0.5 * np.abs(body.std(axis=0)).max()
    assert ned.mean(axis=0)[2] > 20  # the northern hemisphere's field points down, as NED says
