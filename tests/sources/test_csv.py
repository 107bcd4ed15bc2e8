"""CSV source: column mapping, units, body and navigation frames, the policy, and errors that name things."""

import numpy as np
import pytest

from fusionkit import frames
from fusionkit.math.rotations import euler_to_quat, quat_to_euler
from fusionkit.sanitize import BadRecordError
from fusionkit.sources.csv_source import CsvSource
from fusionkit.sources.kitti import OXTS_COLUMNS, KittiOxtsSource, read_oxts
from fusionkit.units import STANDARD_GRAVITY, UnitError

IMU_COLUMNS = {"t": "time", "gyro": ["gx", "gy", "gz"], "accel": ["ax", "ay", "az"], "mag": ["mx", "my", "mz"]}


def write_csv(path, header, rows):
    lines = [",".join(header)] + [
        ",".join("" if (isinstance(v, float) and np.isnan(v)) else repr(v) for v in r) for r in rows
    ]
    path.write_text("\n".join(lines) + "\n")
    return path


def imu_csv(tmp_path, gyro, accel, mag, t=None, name="imu.csv"):
    n = len(gyro)
    t = np.arange(n) * 0.01 if t is None else t
    rows = np.column_stack([t, gyro, accel, mag]).tolist()
    return write_csv(tmp_path / name, ["time", "gx", "gy", "gz", "ax", "ay", "az", "mx", "my", "mz"], rows)


def test_device_at_rest_flu_in_deg_g_gauss(make_node, tmp_path):
    # level at rest in a FLU frame, turning at 10 deg/s to the left (about up), field 0.2 G north, 0.4 G down
    n = 5
    path = imu_csv(
        tmp_path, np.tile([0.0, 0.0, 10.0], (n, 1)), np.tile([0.0, 0.0, 1.0], (n, 1)), np.tile([0.2, 0.0, -0.4], (n, 1))
    )
    src = make_node(
        CsvSource,
        path=str(path),
        columns=IMU_COLUMNS,
        body_frame="FLU",
        units={"gyro": "deg/s", "accel": "g", "mag": "gauss"},
    )
    np.testing.assert_allclose(src.stream("accel").values, np.tile([0, 0, -STANDARD_GRAVITY], (n, 1)))
    np.testing.assert_allclose(src.stream("gyro").values, np.tile([0, 0, -np.radians(10)], (n, 1)))
    np.testing.assert_allclose(src.stream("mag").values, np.tile([20.0, 0.0, 40.0], (n, 1)))
    np.testing.assert_allclose(src.stream("gyro").t, np.arange(n) * 0.01)


def test_known_rotation_rfu_and_explicit_matrix_agree(make_node, tmp_path):
    # data axes: x right, y forward, z up; a forward specific force of 1 m/s^2 is data y
    path = imu_csv(tmp_path, [[0.1, 0.2, 0.3]], [[0.0, 1.0, 9.8]], [[1.0, 2.0, 3.0]])
    rfu = make_node(CsvSource, path=str(path), columns=IMU_COLUMNS, body_frame="RFU")
    np.testing.assert_allclose(rfu.stream("accel").values, [[1.0, 0.0, -9.8]])
    np.testing.assert_allclose(rfu.stream("gyro").values, [[0.2, 0.1, -0.3]])
    m = [0, 1, 0, 1, 0, 0, 0, 0, -1]
    explicit = make_node(CsvSource, path=str(path), columns=IMU_COLUMNS, body_frame="XYZ", body_matrix=m)
    for port in ("gyro", "accel", "mag"):
        np.testing.assert_allclose(explicit.stream(port).values, rfu.stream(port).values)


def test_reference_quaternion_and_euler_in_enu(make_node, tmp_path):
    rpy = np.array([[0.1, -0.2, 0.3], [0.0, 0.0, np.pi / 2], [0.0, 0.0, 0.0]])  # FLU relative to ENU
    q = euler_to_quat(*rpy.T)
    header = ["t", "qw", "qx", "qy", "qz", "roll", "pitch", "yaw"]
    path = write_csv(tmp_path / "ref.csv", header, np.column_stack([[0.0, 1.0, 2.0], q, np.degrees(rpy)]).tolist())
    common = dict(path=str(path), body_frame="FLU", nav_frame="ENU")
    by_q = make_node(CsvSource, columns={"t": "t", "reference": ["qw", "qx", "qy", "qz"]}, **common).stream("reference")
    by_e = make_node(
        CsvSource, columns={"t": "t", "reference": ["roll", "pitch", "yaw"]}, units={"reference": "deg"}, **common
    ).stream("reference")
    expected = frames.enu_flu_to_ned_frd(q)
    np.testing.assert_allclose(by_q.cols("qw", "qx", "qy", "qz"), expected, atol=1e-12)
    np.testing.assert_allclose(by_e.values, by_q.values, atol=1e-12)
    # forward pointing north (ENU yaw 90 deg) is heading 0; forward east (yaw 0) is heading 90 deg
    np.testing.assert_allclose(by_q.col("heading")[1:], [0.0, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(by_q.values[:, :3], quat_to_euler(expected), atol=1e-12)


def test_gps_velocity_from_enu(make_node, tmp_path):
    path = write_csv(
        tmp_path / "gps.csv", ["t", "ve", "vn", "vu", "fix"], [[0.0, 3.0, 4.0, 1.0, 1], [1.0, -1.0, 0.0, 0.0, 0]]
    )
    gps = make_node(
        CsvSource, path=str(path), nav_frame="ENU", columns={"t": "t", "gps": ["ve", "vn", "vu"], "gps_valid": "fix"}
    ).stream("gps")
    np.testing.assert_allclose(gps.cols("vn", "ve", "vd"), [[4.0, 3.0, -1.0], [0.0, -1.0, 0.0]])
    np.testing.assert_allclose(gps.col("course"), [np.arctan2(3, 4), 1.5 * np.pi])
    np.testing.assert_allclose(gps.col("speed"), [5.0, 1.0])
    np.testing.assert_array_equal(gps.col("valid"), [1, 0])


def test_time_units_and_relative_time(make_node, tmp_path):
    path = imu_csv(tmp_path, np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), t=np.array([5000.0, 5010.0, 5020.0]))
    rel = make_node(CsvSource, path=str(path), columns=IMU_COLUMNS, units={"t": "ms"})
    np.testing.assert_allclose(rel.stream("gyro").t, [0.0, 0.01, 0.02])
    absolute = make_node(CsvSource, path=str(path), columns=IMU_COLUMNS, units={"t": "ms"}, relative_time=False)
    np.testing.assert_allclose(absolute.stream("gyro").t, [5.0, 5.01, 5.02])


def kitti_as_csv(kitti_folder, path):
    """The KITTI fixture drive written as one CSV (FLU body, ENU nav, rates in deg/s, angles in deg)."""
    t, v = read_oxts(kitti_folder)
    col = {n: v[:, i] for i, n in enumerate(OXTS_COLUMNS)}
    header = ["t", "wx", "wy", "wz", "ax", "ay", "az", "roll", "pitch", "yaw"]
    rates_deg = np.degrees(np.column_stack([col["wx"], col["wy"], col["wz"]]))
    angles_deg = np.degrees(np.column_stack([col["roll"], col["pitch"], col["yaw"]]))
    data = np.column_stack([t, rates_deg, col["ax"], col["ay"], col["az"], angles_deg])
    return write_csv(path, header, data.tolist())


def test_same_streams_as_the_kitti_source(make_node, tmp_path, fixtures_dir):
    folder = fixtures_dir / "kitti" / "2011_10_03_drive_0027_cut"
    path = kitti_as_csv(folder, tmp_path / "kitti.csv")
    csv_src = make_node(
        CsvSource,
        path=str(path),
        body_frame="FLU",
        nav_frame="ENU",
        columns={
            "t": "t",
            "gyro": ["wx", "wy", "wz"],
            "accel": ["ax", "ay", "az"],
            "reference": ["roll", "pitch", "yaw"],
        },
        units={"gyro": "deg/s", "reference": "deg"},
    )
    kitti = make_node(KittiOxtsSource, path=str(folder))
    for port in ("gyro", "accel", "reference"):
        np.testing.assert_allclose(csv_src.stream(port).t, kitti.stream(port).t, atol=1e-12)
        np.testing.assert_allclose(csv_src.stream(port).values, kitti.stream(port).values, atol=1e-9, err_msg=port)


def test_empty_cells_are_absent_samples_and_partial_rows_follow_the_policy(make_node, tmp_path, window_check):
    n = 10
    mag = np.full((n, 3), np.nan)
    mag[::3] = [10.0, 0.0, 40.0]  # a slower magnetometer leaves most cells empty: absent samples
    mag[6, 1] = np.nan  # one row with one empty cell of three: a bad record
    path = imu_csv(tmp_path, np.zeros((n, 3)), np.tile([0, 0, -9.8], (n, 1)), mag)
    drop = make_node(CsvSource, path=str(path), columns=IMU_COLUMNS)
    assert len(drop.stream("mag")) == 3 and len(drop.stream("gyro")) == n
    assert drop.ctx.counters["mag.nan"] == 1
    hold = make_node(CsvSource, path=str(path), columns=IMU_COLUMNS, policy="hold")
    assert len(hold.stream("mag")) == 4 and hold.ctx.counters["mag.nan_held"] == 1
    np.testing.assert_allclose(hold.stream("mag").t, np.arange(0, n, 3) * 0.01)
    with pytest.raises(BadRecordError, match="'mag', row 2"):
        make_node(CsvSource, path=str(path), columns=IMU_COLUMNS, policy="fail")
    mag[6, 1] = 0.0
    path = imu_csv(tmp_path, np.zeros((n, 3)), np.tile([0, 0, -9.8], (n, 1)), mag)
    out = window_check(lambda: make_node(CsvSource, path=str(path), columns=IMU_COLUMNS), windows=(0.004, 0.03, 1.0))
    assert len(out["mag"]) == 4 and len(out["reference"]) == 0


@pytest.mark.parametrize(
    "params, error, words",
    [
        (
            {"columns": {"t": "time", "gyro": ["gx", "gy", "gq"]}},
            KeyError,
            r"imu.csv: no column 'gq'; the header has time, gx",
        ),
        ({"columns": {"t": "time", "gyro": ["gx", "gy"]}}, ValueError, r"columns.gyro must be a list of 3"),
        (
            {"columns": {"t": "time", "gyros": ["gx", "gy", "gz"]}},
            ValueError,
            r"unknown key\(s\) \['gyros'\]; allowed: t, gyro",
        ),
        ({"columns": {"gyro": ["gx", "gy", "gz"]}}, ValueError, r"columns.t .* is required"),
        (
            {"columns": IMU_COLUMNS, "units": {"gyro": "deg/sec"}},
            UnitError,
            r"imu.csv: units.gyro: unknown unit 'deg/sec'.*deg/s",
        ),
        (
            {"columns": IMU_COLUMNS, "units": {"mag": "g"}},
            UnitError,
            r"imu.csv: units.mag: .*'g' is a m/s\^2 unit.*gauss",
        ),
        ({"columns": IMU_COLUMNS, "body_frame": "FLD"}, frames.FrameError, r"imu.csv: body frame 'FLD'.*left-handed"),
        (
            {"columns": IMU_COLUMNS, "body_matrix": [1, 0, 0, 0, 1, 0, 0, 0, -1]},
            frames.FrameError,
            r"body_matrix.*left-handed",
        ),
    ],
)
def test_errors_name_file_column_and_allowed(make_node, tmp_path, params, error, words):
    path = imu_csv(tmp_path, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(error, match=words):
        make_node(CsvSource, path=str(path), **params)


def test_missing_file_and_bad_cell(make_node, tmp_path):
    with pytest.raises(FileNotFoundError, match="absent.csv"):
        make_node(CsvSource, path=str(tmp_path / "absent.csv"), columns=IMU_COLUMNS)
    path = tmp_path / "bad.csv"
    path.write_text("time,gx,gy,gz\n0,1,2,3\n0.01,1,two,3\n")
    with pytest.raises(ValueError, match=r"bad.csv, line 3, column 'gy': 'two' is not a number"):
        make_node(CsvSource, path=str(path), columns={"t": "time", "gyro": ["gx", "gy", "gz"]})


def test_relative_path_resolved_against_base_dir(tmp_path):
    from fusionkit.node import NodeContext

    imu_csv(tmp_path, np.zeros((2, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
    params = {p.name: p.default for p in CsvSource.params if not p.required}
    params.update(path="imu.csv", columns=IMU_COLUMNS)
    src = CsvSource(params, NodeContext("csv", base_dir=str(tmp_path)))
    assert len(src.stream("gyro")) == 2


def test_reference_keeps_nan_rows_but_not_backward_times(make_node, tmp_path):
    q = [[1.0, 0, 0, 0], [np.nan] * 4, [1.0, 0, 0, 0], [1.0, 0, 0, 0]]
    path = write_csv(
        tmp_path / "ref.csv", ["t", "qw", "qx", "qy", "qz"], [[t, *row] for t, row in zip([0.0, 0.1, 0.2, 0.15], q)]
    )
    columns = {"t": "t", "reference": ["qw", "qx", "qy", "qz"]}
    ref = make_node(CsvSource, path=str(path), columns=columns, policy="drop")
    np.testing.assert_allclose(ref.stream("reference").t, [0.0, 0.1, 0.2])
    assert np.isnan(ref.stream("reference").values[1]).all()  # an occlusion stays for the evaluation to mask
    assert ref.ctx.counters == {"reference.non_increasing": 1, "warnings": 1}
    assert "backward jump is 0.050 s at row 3" in ref.ctx.warnings[0]
    with pytest.raises(BadRecordError, match=r"'reference', row 3: timestamp 0.15"):
        make_node(CsvSource, path=str(path), columns=columns, policy="fail")
