"""KITTI OXTS source: FLU/ENU to FRD/NED, the attitude from roll/pitch/yaw, the derived GPS, injected errors."""

import numpy as np
import pytest

from fusionkit.math.rotations import quat_conj, quat_mul, quat_rotate, rotvec_to_quat
from fusionkit.sanitize import BadRecordError
from fusionkit.math.rotations import euler_to_matrix
from fusionkit.sources.kitti import (
    OXTS_COLUMNS,
    KittiOxtsSource,
    gauss_markov,
    gps_sample_rows,
    parse_timestamps,
    read_oxts,
)
from fusionkit.units import STANDARD_GRAVITY

G = STANDARD_GRAVITY
DRIVE = "kitti/2011_10_03_drive_0027_cut"  # 8 s: braking, about 1 s standing still, a right turn of ~85 deg
COL = {n: i for i, n in enumerate(OXTS_COLUMNS)}


def write_drive(folder, rows, dt=0.1, start="2011-09-26 13:02:25.964389445"):
    """A synthetic drive folder: one OXTS line per row of ``rows`` (n, 30), timestamps every ``dt`` s."""
    (folder / "data").mkdir(parents=True)
    base = np.datetime64(start.replace(" ", "T"), "ns")
    stamps = [str(base + np.timedelta64(int(round(k * dt * 1e9)), "ns")).replace("T", " ") for k in range(len(rows))]
    (folder / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    for k, row in enumerate(rows):
        (folder / "data" / f"{k:010d}.txt").write_text(" ".join(repr(float(x)) for x in row) + "\n")
    return folder


def still_rows(n, yaw=0.0, roll=0.0, pitch=0.0):
    """OXTS rows of a car standing still with the given attitude; specific force is gravity's reaction."""
    rows = np.zeros((n, 30))
    rows[:, COL["roll"]], rows[:, COL["pitch"]], rows[:, COL["yaw"]] = roll, pitch, yaw
    rows[:, COL["az"]] = G
    rows[:, COL["velmode"]] = 5
    return rows


def rotation_deg(q_a, q_b):
    e = quat_mul(quat_conj(q_a), q_b)
    return np.degrees(2 * np.arccos(np.clip(abs(e[0]), 0, 1)))


@pytest.fixture
def drive(make_node, fixtures_dir):
    return make_node(KittiOxtsSource, path=str(fixtures_dir / DRIVE))


def test_timestamps_keep_nanoseconds(tmp_path):
    p = tmp_path / "timestamps.txt"
    p.write_text("2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.074347616\n2011-09-26 13:03:00.000000001\n")
    np.testing.assert_allclose(parse_timestamps(p), [0.0, 0.109958171, 34.035610556], atol=1e-12)
    p.write_text("2011-09-26 13:02:25.96\nyesterday\n")
    with pytest.raises(ValueError, match=r"timestamps.txt, line 2: 'yesterday'"):
        parse_timestamps(p)


def test_fixture_streams(drive):
    assert len(drive.stream("gyro")) == len(drive.stream("reference")) == 80
    assert drive.stream("gyro").t[0] == 0.0 and drive.end_time() == pytest.approx(8.189, abs=1e-3)
    assert "mag" not in [p.name for p in drive.outputs]


def test_read_window_independent(make_node, fixtures_dir, window_check):
    window_check(lambda: make_node(KittiOxtsSource, path=str(fixtures_dir / DRIVE), inject_errors=True, seed=4))


def test_at_rest_specific_force_is_minus_g(drive):
    # the samples where the car stands: INS ground speed below 0.1 m/s
    _, raw = read_oxts(drive.folder)
    still = np.hypot(raw[:, COL["vn"]], raw[:, COL["ve"]]) < 0.1
    assert 4 <= still.sum() <= 12
    f = drive.stream("accel").values[still].mean(axis=0)
    np.testing.assert_allclose(f, [0, 0, -G], atol=0.3)
    assert np.linalg.norm(f) == pytest.approx(G, abs=0.1)
    # and through the OXTS attitude: the body sees gravity's reaction (NED up) within 2 deg
    q = drive.stream("reference").cols("qw", "qx", "qy", "qz")[still]
    expected = quat_rotate(quat_conj(q), [0.0, 0.0, -G]).mean(axis=0)
    assert np.degrees(np.arccos(f @ expected / np.linalg.norm(f) / np.linalg.norm(expected))) < 2.0
    assert drive.stream("gps").col("speed").min() < 0.3  # the derived GPS sees the stop too


def test_synthetic_still_car_level_and_tilted(make_node, tmp_path):
    src = make_node(KittiOxtsSource, path=str(write_drive(tmp_path / "d", still_rows(5, yaw=1.0))))
    np.testing.assert_allclose(src.stream("accel").values, np.tile([0, 0, -G], (5, 1)))
    # tilted: the OXTS specific force in FLU is R_enu_flu^T [0, 0, g]; FRD accel agrees with the converted attitude
    roll, pitch, yaw = 0.1, -0.2, 0.5
    rows = still_rows(3, yaw=yaw, roll=roll, pitch=pitch)
    rows[:, [COL["ax"], COL["ay"], COL["az"]]] = euler_to_matrix(roll, pitch, yaw).T @ [0, 0, G]
    src = make_node(KittiOxtsSource, path=str(write_drive(tmp_path / "tilted", rows)))
    q = src.stream("reference").cols("qw", "qx", "qy", "qz")
    np.testing.assert_allclose(src.stream("accel").values, quat_rotate(quat_conj(q), [0, 0, -G]), atol=1e-9)


@pytest.mark.parametrize("yaw_deg, heading_deg", [(0, 90), (90, 0), (180, -90), (-90, 180), (30, 60), (120, -30)])
def test_known_yaw_gives_ned_heading(make_node, tmp_path, yaw_deg, heading_deg):
    src = make_node(KittiOxtsSource, path=str(write_drive(tmp_path / "d", still_rows(2, yaw=np.radians(yaw_deg)))))
    h = np.degrees(src.stream("reference").col("heading"))
    np.testing.assert_allclose(np.mod(h - heading_deg + 180, 360) - 180, 0, atol=1e-9)


def test_rates_integrate_to_attitude_change(drive):
    """Over the turn (~74 deg in 3 s), the FRD rates integrate to the OXTS attitude change within 2 deg.

    The midpoint rule is used, as the rates are sampled at only 10 Hz; rates left in FLU would miss by ~150 deg.
    """
    g, ref = drive.stream("gyro"), drive.stream("reference")
    q = ref.cols("qw", "qx", "qy", "qz")
    i0, i1 = 35, 65
    w_mid = 0.5 * (g.values[i0:i1] + g.values[i0 + 1 : i1 + 1])
    for name, sign, ok in (("FRD", 1.0, True), ("FLU left unconverted", np.array([1.0, -1.0, -1.0]), False)):
        qi = q[i0]
        for k in range(i0, i1):
            qi = quat_mul(qi, rotvec_to_quat(sign * w_mid[k - i0] * (g.t[k + 1] - g.t[k])))
        err = rotation_deg(qi, q[i1])
        assert rotation_deg(q[i0], q[i1]) > 60
        assert (err < 2.0) == ok, f"{name}: {err:.2f} deg"


def test_gps_at_1hz_course_from_velocity(drive):
    gps = drive.stream("gps")
    assert len(gps) == 9  # 8.19 s: one fix per second
    assert np.all(np.diff(gps.t) > 0.8) and np.all(np.diff(gps.t) < 1.2)
    c = gps.col("course")
    assert np.all((c >= 0) & (c < 2 * np.pi))
    np.testing.assert_allclose(c, np.mod(np.arctan2(gps.col("ve"), gps.col("vn")), 2 * np.pi))
    # while moving, course agrees with the heading within a few degrees (noise 0.1 m/s, no side-slip to speak of)
    ref = drive.stream("reference")
    moving = gps.col("speed") > 2.0
    heading = ref.col("heading")[np.searchsorted(ref.t, gps.t[moving])]
    assert moving.sum() >= 4
    assert np.all(np.abs(np.degrees(np.angle(np.exp(1j * (c[moving] - heading))))) < 5.0)
    assert np.all(gps.col("valid") == 1)


def test_gps_velocity_ned_and_noise(make_node, tmp_path):
    rows = still_rows(50)
    rows[:, COL["vn"]], rows[:, COL["ve"]], rows[:, COL["vu"]] = 3.0, -4.0, 1.0
    rows[20:, COL["velmode"]] = 0  # the receiver lost its velocity fix
    d = write_drive(tmp_path / "d", rows)
    exact = make_node(KittiOxtsSource, path=str(d), gps_velocity_noise=0.0, gps_rate=2.0).stream("gps")
    assert len(exact) == 10
    np.testing.assert_allclose(exact.cols("vn", "ve", "vd"), np.tile([3.0, -4.0, -1.0], (10, 1)))
    np.testing.assert_allclose(exact.col("speed"), 5.0)
    np.testing.assert_allclose(exact.col("course"), np.arctan2(-4, 3) + 2 * np.pi)
    np.testing.assert_array_equal(exact.col("valid"), [1] * 4 + [0] * 6)
    noisy = make_node(KittiOxtsSource, path=str(d), gps_velocity_noise=0.1, gps_rate=10.0).stream("gps")
    err = noisy.cols("vn", "ve", "vd") - [3.0, -4.0, -1.0]
    assert 0.07 < err.std() < 0.13


def test_gps_sample_rows_picks_first_sample_of_each_period():
    t = np.arange(0, 3.05, 0.1) + 0.003
    rows = gps_sample_rows(t, 1.0)
    np.testing.assert_array_equal(np.floor(t[rows]), [0, 1, 2, 3])
    assert np.all(t[rows] - np.floor(t[rows]) < 0.1)


def test_injected_errors_statistics_and_seed(make_node, tmp_path):
    d = write_drive(tmp_path / "d", still_rows(2000))
    zero = {
        "gyro_noise_density": 0.0,
        "gyro_turn_on_bias": 0.0,
        "gyro_bias_instability": 0.0,
        "accel_noise": 0.0,
        "accel_turn_on_bias": 0.0,
    }
    clean = make_node(KittiOxtsSource, path=str(d)).stream("gyro").values
    np.testing.assert_array_equal(clean, 0.0)
    # white gyro noise, one-sided density: per-sample sigma = 0.05 deg/s/sqrt(Hz) * sqrt(10 Hz / 2)
    noise = (
        make_node(KittiOxtsSource, path=str(d), inject_errors=True, **{**zero, "gyro_noise_density": np.radians(0.05)})
        .stream("gyro")
        .values
    )
    assert noise.std(axis=0) == pytest.approx(np.full(3, np.radians(0.05) * np.sqrt(5)), rel=0.06)
    # turn-on biases: constant over the run, the same for the same seed and reported in the metadata
    runs = [
        make_node(
            KittiOxtsSource,
            path=str(d),
            inject_errors=True,
            seed=s,
            **{**zero, "gyro_turn_on_bias": np.radians(3.0), "accel_turn_on_bias": 0.02 * 9.80665},
        )
        for s in (1, 1, 2)
    ]
    g = runs[0].stream("gyro").values
    np.testing.assert_allclose(g, np.tile(g[0], (2000, 1)))
    np.testing.assert_allclose(g[0], runs[0].state_metadata()["injected"]["gyro_turn_on_bias"])
    np.testing.assert_array_equal(g, runs[1].stream("gyro").values)
    assert not np.allclose(g, runs[2].stream("gyro").values)
    a = runs[0].stream("accel").values - [0, 0, -G]
    np.testing.assert_allclose(a, np.tile(a[0], (2000, 1)), atol=1e-12)
    assert 0 < np.abs(a[0]).max() < 5 * 0.02 * 9.80665
    # accelerometer white noise, per sample
    acc = (
        make_node(KittiOxtsSource, path=str(d), inject_errors=True, **{**zero, "accel_noise": 0.01})
        .stream("accel")
        .values
    )
    assert (acc - [0, 0, -G]).std(axis=0) == pytest.approx(np.full(3, 0.01), rel=0.06)


def test_interpolated_rows_dropped_on_request(make_node, tmp_path):
    # KITTI fills lost packets by interpolation and marks the rows with position, velocity and orientation
    # modes -1 (2011_10_03_drive_0027: nine stretches of 1.3 to 1.5 s); 'drop' leaves a gap in the gyro, accel
    # and reference streams there, the other rows (and their injected errors) as with 'keep'
    rows = still_rows(60)
    rows[:, COL["wz"]] = np.linspace(0.0, 0.5, 60)
    rows[20:35, COL["posmode"]] = rows[20:35, COL["velmode"]] = rows[20:35, COL["orimode"]] = -1
    rows[40, COL["velmode"]] = -1  # one mode alone: an outage of the velocity, not a filled row
    d = write_drive(tmp_path / "d", rows)
    kw = {"path": str(d), "inject_errors": True, "seed": 3}
    keep, drop = make_node(KittiOxtsSource, **kw), make_node(KittiOxtsSource, **kw, interpolated_rows="drop")
    mask = np.ones(60, bool)
    mask[20:35] = False
    for name in ("gyro", "accel", "reference"):
        a, b = keep.stream(name), drop.stream(name)
        assert len(a) == 60 and len(b) == 45
        np.testing.assert_array_equal(b.t, a.t[mask])
        np.testing.assert_array_equal(b.values, a.values[mask])
    np.testing.assert_array_equal(drop.stream("gps").values, keep.stream("gps").values)


def test_gauss_markov_sigma_and_correlation():
    rng = np.random.default_rng(0)
    t = np.arange(20000) * 0.1
    x = gauss_markov(rng, t, sigma=2.0, tau=1.0, dim=2)
    assert x.std(axis=0) == pytest.approx([2.0, 2.0], rel=0.08)
    lag1 = np.mean(x[1:] * x[:-1], axis=0) / np.mean(x * x, axis=0)
    np.testing.assert_allclose(lag1, np.exp(-0.1), atol=0.02)


def test_policy_and_file_errors(make_node, tmp_path):
    rows = still_rows(10)
    rows[4, COL["wx"]] = np.nan
    d = write_drive(tmp_path / "nan", rows)
    src = make_node(KittiOxtsSource, path=str(d))
    assert len(src.stream("gyro")) == 9 and src.ctx.counters["gyro.nan"] == 1
    with pytest.raises(BadRecordError, match="gyro"):
        make_node(KittiOxtsSource, path=str(d), policy="fail")
    with pytest.raises(FileNotFoundError, match="nodrive"):
        make_node(KittiOxtsSource, path=str(tmp_path / "nodrive"))
    short = write_drive(tmp_path / "short", still_rows(3))
    (short / "data" / "0000000001.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"0000000001.txt: 3 values, expected 30"):
        make_node(KittiOxtsSource, path=str(short))
    (short / "data" / "0000000002.txt").unlink()
    with pytest.raises(ValueError, match=r"2 files in data/ but 3 lines in timestamps.txt"):
        make_node(KittiOxtsSource, path=str(short))


@pytest.mark.parametrize("drive_name", ["2011_09_26_drive_0001_oxts", "2011_09_30_drive_0033_oxts"])
def test_shared_drives(make_node, shared_data, drive_name):
    src = make_node(KittiOxtsSource, path=str(shared_data / "kitti" / drive_name))
    g, ref = src.stream("gyro"), src.stream("reference")
    q = ref.cols("qw", "qx", "qy", "qz")
    assert len(g) > 100
    # every 2 s stretch: the midpoint-integrated FRD rates follow the OXTS attitude within 1 deg + 5 %
    for i0 in range(0, len(g) - 21, max(20, len(g) // 30)):
        qi = q[i0]
        for k in range(i0, i0 + 20):
            qi = quat_mul(qi, rotvec_to_quat(0.5 * (g.values[k] + g.values[k + 1]) * (g.t[k + 1] - g.t[k])))
        moved = rotation_deg(q[i0], q[i0 + 20])
        assert rotation_deg(qi, q[i0 + 20]) < 1.0 + 0.05 * moved
