"""The GPS-aided quaternion filters on a simulated drive that never stands still and turns in its first
20 s (vehicle_sim.py), Table 1 errors with a 3 deg/s turn-on gyro bias, 1 Hz GPS, no magnetometer; plus
the pure pieces of the GPS aid against independent values."""

import math

import numpy as np
import pytest

from fusionkit.estimators._quaternion_common import (
    GpsAid, QuaternionSettings, body_x_heading, course_variance, default_params, gps_dynamic_acceleration, yaw_rate)
from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
from fusionkit.estimators.mekf import Mekf
from fusionkit.math import rotations as rot
from fusionkit.sim import trajectory as tr

from .quaternion_sim import errors_deg
from .vehicle_sim import SEGMENTS, run_drive, simulate_drive


@pytest.fixture(scope="module")
def drive():
    return simulate_drive(seed=2)


def vehicle_params(cls, **kw):
    # the turn-on bias of Table 1 (3 deg/s, 1 sigma) is the prior of the bias states: the datasheet's figure
    return default_params(cls.params) | {"gyro_bias_sigma0": math.radians(3.0)} | kw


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
    assert np.degrees(np.abs(drive.gyro_bias[0])).max() > 2.0          # seed 2 draws a 3.2 deg/s bias


@pytest.mark.parametrize("cls", [Mekf, QuaternionBplpo])
def test_heading_within_2_deg_after_60_s_and_bias_learnt(drive, cls):
    node, out = run_drive(cls, vehicle_params(cls), drive)
    t, hd, inc, late = _scores(drive, out)
    assert np.sqrt(np.mean(hd[late] ** 2)) < 2.0
    assert np.sqrt(np.mean(inc[late] ** 2)) < 3.0       # the 0.02 g accelerometer bias is not estimated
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


def test_dynamic_acceleration_compensation_helps_the_tilt(drive):
    _, out = run_drive(Mekf, vehicle_params(Mekf), drive)
    _, _, inc, late = _scores(drive, out)
    # gps_timeout 0: a fix is never fresh at an accelerometer sample, so nothing is compensated; the
    # course still aids (applied at the fix itself)
    _, out_off = run_drive(Mekf, vehicle_params(Mekf, gps_timeout=0.0), drive)
    _, _, inc_off, _ = _scores(drive, out_off)
    assert np.sqrt(np.mean(inc[late] ** 2)) < 0.8 * np.sqrt(np.mean(inc_off[late] ** 2))


def test_gps_dynamic_acceleration_matches_the_route_model():
    route = tr.Route(tuple(tr.Segment(float(d), float(v), math.radians(h)) for d, v, h in SEGMENTS))
    t = np.arange(0.0, 60.0, 0.01)
    m = tr.evaluate(route, t)
    course = np.arctan2(m.velocity_ned[:, 1], m.velocity_ned[:, 0])
    rate = np.gradient(np.unwrap(course), t)
    a = np.array([gps_dynamic_acceleration(v, c, dv, 0.0, r) for v, c, dv, r in
                  zip(m.speed, course, m.speed_rate, rate)])
    sel = m.speed > 1.0
    # the route model's own d(velocity)/dt, horizontal part
    np.testing.assert_allclose(a[sel, :2], m.accel_ned[sel, :2], atol=0.02)


def test_pure_pieces():
    s = QuaternionSettings.from_params(default_params(Mekf.params))
    assert course_variance(10.0, s) == pytest.approx((s.gps_velocity_noise / 10.0) ** 2 + s.gps_course_noise ** 2)
    q = rot.euler_to_quat(0.1, -0.2, 2.5)
    assert body_x_heading(q) == pytest.approx(2.5)
    # a body turning about its own z axis, pitched: rate about NED down = cos(pitch) cos(roll) * wz
    assert yaw_rate(q, np.array([0.0, 0.0, 0.3])) == pytest.approx(0.3 * math.cos(0.1) * math.cos(-0.2))
    g = GpsAid()
    g.update(0.0, 10.0, 10.0, 0.0, 0.0, s)
    g.update(1.0, 12.0, 0.0, 12.0, -1.0, s)
    assert (g.accel_along, g.accel_down, g.course) == pytest.approx((2.0, -1.0, math.pi / 2))
    assert g.speed_at(1.5) == pytest.approx(13.0) and g.fresh(3.4, s) and not g.fresh(3.6, s)
