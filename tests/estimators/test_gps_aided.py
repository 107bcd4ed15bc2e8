"""The GPS-aided quaternion filters on a simulated drive that never stands still and turns in its first
20 s (vehicle_sim.py), Table 1 errors with a 3 deg/s turn-on gyro bias, 1 Hz GPS, no magnetometer; plus
the pure pieces of the GPS aid against independent values."""

import math

import numpy as np
import pytest

from fusionkit.estimators._quaternion_common import (
    GpsAid,
    QuaternionSettings,
    body_x_heading,
    course_variance,
    default_params,
    gps_tilt_noise_density,
)
from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
from fusionkit.estimators.mekf import Mekf
from fusionkit.math import rotations as rot

from .quaternion_sim import errors_deg
from .vehicle_sim import run_drive, simulate_drive


@pytest.fixture(scope="module")
def drive():
    return simulate_drive(seed=2)


def vehicle_params(cls, **kw):
    # the turn-on bias of Table 1 (3 deg/s, 1 sigma) is the prior of the bias states: the datasheet's figure
    return default_params(cls) | {"gyro_bias_sigma0": math.radians(3.0)} | kw


def _scores(drive, out):
    a = out["attitude"]
    idx = np.searchsorted(drive.t, a.t)
    _, hd, inc = errors_deg(a.cols("qw", "qx", "qy", "qz"), drive.q[idx])
    late = a.t > 60.0
    return a.t, hd, inc, late


def test_drive_never_stops_and_turns_early(drive):
    speed = np.hypot(drive.gps[:, 2], drive.gps[:, 3])
    assert speed[drive.t_gps >= 2.0].min() > 3.0
    heading = rot.quat_to_euler(drive.q)[:, 2]
    turn = np.degrees(np.unwrap(heading))
    assert abs(turn[drive.t < 20.0].max() - turn[drive.t < 20.0].min()) > 80.0
    assert np.degrees(np.abs(drive.gyro_bias[0])).max() > 2.0  # seed 2 draws a 3.2 deg/s bias


@pytest.mark.parametrize("cls", [Mekf, QuaternionBplpo])
def test_heading_within_2_deg_after_60_s_and_bias_learnt(drive, cls):
    node, out = run_drive(cls, vehicle_params(cls), drive)
    t, hd, inc, late = _scores(drive, out)
    assert np.sqrt(np.mean(hd[late] ** 2)) < 2.0
    assert np.sqrt(np.mean(inc[late] ** 2)) < 3.0  # the 0.02 g accelerometer bias is not estimated
    b = out["bias"].cols("bx", "by", "bz")[-1]
    assert np.all(np.abs(np.degrees(b - drive.gyro_bias[-1])) < 0.2)
    st = out["status"]
    assert st.col("rest").max() == 0.0 and st.col("mag_available").max() == 0.0
    assert st.col("course_available")[st.t > 2.0].min() == 1.0


def test_without_the_course_the_heading_is_lost(drive):
    # the same drive with the course never used (min speed above the route's): the test above can fail
    _, out = run_drive(Mekf, vehicle_params(Mekf, gps_min_speed=50.0), drive)
    _, hd, _, late = _scores(drive, out)
    assert np.sqrt(np.mean(hd[late] ** 2)) > 10.0


def test_a_heading_input_aids_like_the_magnetometer(drive):
    # a heading of body x from another node (here: the truth + 2 deg noise at 10 Hz), no GPS at all
    rng = np.random.default_rng(5)
    k = np.arange(0, len(drive.t), 5)
    psi = rot.quat_to_euler(drive.q[k])[:, 2] + math.radians(2.0) * rng.standard_normal(len(k))
    values = np.column_stack([psi, np.ones(len(k)), np.full(len(k), 2.0)])
    values[(drive.t[k] > 80.0) & (drive.t[k] < 90.0), 1] = 0.0  # invalid for 10 s: skipped
    # mag_noise 0.05 rad sqrt(s): this heading is far cleaner than an indoor magnetometer (2 deg at 10 Hz is
    # 0.011 rad sqrt(s)); at the default 0.3 the car's uncompensated turns (no GPS) tilt it more
    _, out = run_drive(Mekf, vehicle_params(Mekf, mag_noise=0.05), drive, gps=False, heading=(drive.t[k], values))
    _, hd, _, late = _scores(drive, out)
    assert np.sqrt(np.mean(hd[late] ** 2)) < 1.0
    st = out["status"]
    assert st.col("course_available").max() == 0.0 and st.col("mag_available")[st.t > 1.0].mean() > 0.9


def test_dynamic_acceleration_compensation_helps_the_tilt(drive):
    _, out = run_drive(Mekf, vehicle_params(Mekf), drive)
    _, _, inc, late = _scores(drive, out)
    # gps_timeout 0: a fix is never fresh at an accelerometer sample, so the tilt is updated per sample
    # with no dynamic acceleration removed; the course still aids (applied at the fix itself)
    _, out_off = run_drive(Mekf, vehicle_params(Mekf, gps_timeout=0.0), drive)
    _, _, inc_off, _ = _scores(drive, out_off)
    assert np.sqrt(np.mean(inc[late] ** 2)) < 0.8 * np.sqrt(np.mean(inc_off[late] ** 2))


def test_pure_pieces():
    s = QuaternionSettings.from_params(default_params(Mekf))
    assert course_variance(10.0, s) == pytest.approx((s.gps_velocity_noise / 10.0) ** 2 + s.gps_course_noise**2)
    q = rot.euler_to_quat(0.1, -0.2, 2.5)
    assert body_x_heading(q) == pytest.approx(2.5)
    g = GpsAid()
    g.update(1.0, 12.0, 0.0, 12.0, -1.0, s)
    assert g.velocity.tolist() == [0.0, 12.0, -1.0] and g.fresh(3.4, s) and not g.fresh(3.6, s)
    # 1 s interval: two velocity noises and the accelerometer's, as a direction, times T
    want = (2 * s.gps_velocity_noise**2 + s.accel_noise**2) / s.gravity**2
    assert gps_tilt_noise_density(1.0, s) == pytest.approx(want)
    assert gps_tilt_noise_density(2.0, s) == pytest.approx(
        (2 * s.gps_velocity_noise**2 / 4 + s.accel_noise**2 / 2) / s.gravity**2 * 2.0
    )


@pytest.mark.parametrize("cls", [Mekf, QuaternionBplpo])
def test_sim_vehicle_moving_start_heading_within_2_deg_after_60_s(cls):
    """The same claim on sim_vehicle's preset moving_start (no standstill, 105 deg turn in 13 s, Table 1
    errors with the turn-on bias, 1 Hz GPS), which landed on main after vehicle_sim.py was written."""
    from fusionkit.evaluate import broad_angles
    from fusionkit.node import NodeContext
    from fusionkit.sources.sim_vehicle import SimVehicle

    src = SimVehicle(
        {p.name: p.default for p in SimVehicle.params} | {"preset": "moving_start", "seed": 2}, NodeContext("sim")
    )
    st = {k: src.stream(k) for k in ("gyro", "accel", "gps", "reference")}
    node = cls(vehicle_params(cls), NodeContext(cls.name))
    out = node.process({k: st[k] for k in ("gyro", "accel", "gps")}, float(st["gyro"].t[-1]) + 1.0)
    a, ref = out["attitude"], st["reference"]
    idx = np.searchsorted(ref.t, a.t)
    hd = np.degrees(broad_angles(a.cols("qw", "qx", "qy", "qz"), ref.cols("qw", "qx", "qy", "qz")[idx]).heading)
    late = a.t > 60.0
    assert np.sqrt(np.mean(hd[late] ** 2)) < 2.0
    assert out["status"].col("rest").max() == 0.0
