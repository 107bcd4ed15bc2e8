"""One test per cause found on the KITTI drives (benchmarks/accuracy.md section 5), each on a synthetic
input built so that the code before the fix fails it; plus the new pure functions against independent
values. Both estimators and both backends where the path is shared."""

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fusionkit.estimators._quaternion_common import (
    QuaternionSettings,
    body_x_heading,
    centripetal_acceleration,
    course_prediction,
    course_variance,
    default_params,
    level_to_gravity,
    reset_tilt_variance,
    rest_rate_limit,
    rest_speed,
)
from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo, held_measurement_factor
from fusionkit.estimators.mekf import Mekf
from fusionkit.math import rotations as rot
from fusionkit.models import quaternion as qm
from fusionkit.native.quaternion import quaternion_available
from fusionkit.node import NodeContext
from fusionkit.records import ACCEL, GPS, GYRO, Chunk
from fusionkit.units import STANDARD_GRAVITY

from .vehicle_sim import run_drive, simulate_drive

G = STANDARD_GRAVITY
RATE = 10.0
BACKENDS = ["numpy"] + (["c"] if quaternion_available() else [])


def _params(cls, backend, **kw):
    return default_params(cls) | {"gyro_bias_sigma0": math.radians(3.0), "backend": backend} | kw


def _run(cls, backend, gyro, accel, t_gps, gps, **kw):
    t = np.arange(len(gyro)) / RATE
    node = cls(_params(cls, backend, **kw), NodeContext(cls.name))
    outs = []
    for t_end in np.arange(1.0, t[-1] + 2.0, 1.0):
        a, b = np.searchsorted(t, [t_end - 1.0, t_end])
        c, d = np.searchsorted(t_gps, [t_end - 1.0, t_end])
        outs.append(
            node.process(
                {
                    "gyro": Chunk(GYRO, t[a:b], gyro[a:b]),
                    "accel": Chunk(ACCEL, t[a:b], accel[a:b]),
                    "gps": Chunk(GPS, t_gps[c:d], gps[c:d]),
                },
                float(t_end),
            )
        )
    return node, {k: Chunk.concat([o[k] for o in outs if len(o[k])]) for k in outs[0]}


def _gps_rows(t_gps, speed, course=0.0, valid=1.0):
    n = len(t_gps)
    speed = np.broadcast_to(np.asarray(speed, float), (n,))
    return np.column_stack(
        [np.full(n, course), speed, speed * math.cos(course), speed * math.sin(course), np.zeros(n), np.full(n, valid)]
    )


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cls", [Mekf, QuaternionBplpo])
def test_a_car_driving_straight_in_an_outage_is_not_at_rest(cls, backend):
    # KITTI 2011_09_29_drive_0071: at a constant 3.7 m/s with the GPS velocity lost, the gyro and the
    # accelerometer were as quiet as at a standstill; the old test took it for rest (the GPS only vetoed
    # rest while a fresh fix said >= gps_min_speed) and the "bias" measured there took the yaw rate
    rng = np.random.default_rng(1)
    n = int(40 * RATE)
    bias = np.radians([0.5, -0.3, 1.0])
    gyro = bias + 1e-4 * rng.standard_normal((n, 3))
    accel = np.array([0.0, 0.0, -G]) + 0.01 * rng.standard_normal((n, 3))
    t_gps = np.arange(0.0, 40.0, 1.0)
    gps = _gps_rows(t_gps, 3.7)
    gps[t_gps >= 10.0, 5] = 0.0  # no velocity solution after 10 s (records still arrive)
    _, out = _run(cls, backend, gyro, accel, t_gps, gps)
    assert out["status"].col("rest").max() == 0.0


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_standing_car_with_a_large_bias_is_at_rest_and_learns_it(backend):
    # a standing car (fixes at 0.1 m/s) whose gyro reads a 4 deg/s turn-on bias, above rest_max_rate (2 deg/s):
    # the rest test compares the low-passed rate minus the bias estimate with rest_max_rate + 3 sigma of
    # the bias (3 deg/s prior), so the first standstill measures the bias; the old test (|low-pass| <
    # rest_max_rate) never saw rest there
    rng = np.random.default_rng(2)
    n = int(30 * RATE)
    bias = np.radians([3.0, -2.0, 2.5])  # 4.4 deg/s
    gyro = bias + 1e-3 * rng.standard_normal((n, 3))
    accel = np.array([0.0, 0.0, -G]) + 0.01 * rng.standard_normal((n, 3))
    t_gps = np.arange(0.0, 30.0, 1.0)
    _, out = _run(Mekf, backend, gyro, accel, t_gps, _gps_rows(t_gps, 0.1))
    st = out["status"]
    assert st.col("rest")[st.t > 10.0].min() == 1.0
    b = out["bias"].cols("bx", "by", "bz")[-1]
    assert np.all(np.abs(np.degrees(b - bias)) < 0.05)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_turn_in_an_outage_does_not_tilt_the_attitude(backend):
    # KITTI 2011_10_03_drive_0042: a 20 deg/s turn at 14 m/s (4.9 m/s^2 centripetal) with the GPS velocity
    # lost. The centripetal acceleration is perpendicular to gravity: the low-passed specific force's
    # magnitude grows by only 1.2 m/s^2, under accel_gate, and the old per-sample tilt update leaned
    # the attitude into the turn; the gyro and the speed dead-reckoned since the last fix measure it, and it is
    # removed
    rng = np.random.default_rng(3)
    v, w = 14.0, math.radians(20.0)
    n = int(60 * RATE)
    t = np.arange(n) / RATE
    turning = (t >= 30.0) & (t < 45.0)
    rate = np.where(turning, w, 0.0)
    gyro = np.column_stack([np.zeros(n), np.zeros(n), rate]) + 1e-4 * rng.standard_normal((n, 3))
    # a level car, no roll: specific force = centripetal (to the right in FRD for a right turn) - gravity
    accel = np.column_stack([np.zeros(n), v * rate, np.full(n, -G)]) + 0.01 * rng.standard_normal((n, 3))
    t_gps = np.arange(0.0, 60.0, 1.0)
    heading = np.cumsum(rate) / RATE
    gps = _gps_rows(t_gps, v)
    gps[:, 0] = np.remainder(heading[(t_gps * RATE).astype(int)], 2 * math.pi)
    gps[:, 2], gps[:, 3] = v * np.cos(gps[:, 0]), v * np.sin(gps[:, 0])
    gps[t_gps >= 25.0, 5] = 0.0  # outage from 25 s, through the turn
    _, out = _run(Mekf, backend, gyro, accel, t_gps, gps, gyro_bias_sigma0=math.radians(0.1))
    a = out["attitude"]
    roll = np.degrees(a.col("roll"))
    # before the dead-reckoned speed: 1.4 deg, from the low-pass's tail after the turn (the update gated in it
    # and down-weighted by the held speed's centripetal magnitude after it); before that the attitude leaned into
    # the turn by 20 deg and more. Now the centripetal acceleration, the gyro rate times the speed dead-reckoned
    # from the last fix (constant here), is removed from the low-passed specific force and the tilt update runs
    # through the turn: 0.03 deg
    sel = (a.t > 25.0) & (a.t < 60.0)
    assert np.abs(roll[sel]).max() < 0.2
    assert np.abs(np.degrees(a.col("pitch"))[sel]).max() < 0.2
    st = out["status"]
    assert st.col("accel_gated")[(st.t > 31.0) & (st.t < 44.0)].max() == 0.0


def test_the_accelerometer_low_pass_is_current_when_an_outage_begins():
    # KITTI 2011_10_03_drive_0027: while fixes arrived the low-pass was frozen, and the first per-sample
    # update of an outage used the specific force of a turn minutes earlier. Here: 10 s of a 2 m/s^2
    # lateral acceleration without GPS, then 20 s with fixes on a level straight road
    n = int(31 * RATE)
    t = np.arange(n) / RATE
    gyro = np.zeros((n, 3))
    accel = np.tile([0.0, 0.0, -G], (n, 1))
    accel[t < 10.0, 1] = 2.0
    t_gps = np.arange(10.0, 31.0, 1.0)
    node, _ = _run(Mekf, "numpy", gyro, accel, t_gps, _gps_rows(t_gps, 5.0))
    # 20 s are ten time constants: what is left is the lag of a low-pass turned at the bias error's rate
    assert abs(node.st.accel_lp[1]) < 0.05


def test_a_course_fix_never_overshoots_in_bplpo():
    # bplpo applied its continuous gain as one Euler step over the 1 s fix interval: with a heading sigma
    # far above the course noise the step removed Sigma / var times the innovation (KITTI 0071 after 40 s
    # without a usable fix: 5 deg sigma against 3 deg noise, a gain of 3: the error came back reversed and
    # larger). Integrated over the interval, the fraction removed is 1 - exp(-a) < 1
    p = _params(QuaternionBplpo, "numpy")
    node = QuaternionBplpo(p, NodeContext("b"))
    st = node.st
    st.q = rot.euler_to_quat(0.0, 0.0, 0.3)
    st.heading_initialized = True
    st.dt_gyro = 0.1
    node.P = np.diag([1e-4, 1e-4, math.radians(20.0) ** 2, 1e-6, 1e-6, 1e-6])
    var = math.radians(1.0) ** 2
    st.gps.course_r = var * 1.0
    d = np.array([0.0, 0.0, 1.0])  # NED down in body axes, level
    nu = 0.1
    dx = node.correct("course", np.hstack([d, np.zeros(3)])[None, :], np.array([nu]), var * 1.0, 1.0, "down")
    frac = float(d @ dx[:3]) / nu
    assert 0.5 < frac < 1.0


def test_held_measurement_factor_integrates_the_continuous_correction():
    # x' = -(a / T) x over one interval T from x(0) = 1 (the innovation the correction acts on): the part
    # removed is 1 - x(T); the Euler step removes a: the factor is their ratio
    for a in (1e-6, 0.1, 1.0, 3.0, 25.0):
        sol = solve_ivp(lambda _t, x, a=a: -a * x, (0.0, 1.0), [1.0], rtol=1e-10, atol=1e-12)
        assert held_measurement_factor(a) == pytest.approx((1.0 - sol.y[0, -1]) / a, rel=1e-6)


def test_course_prediction_adds_the_sideslip_of_the_measured_point():
    # independent: the NED velocity of a point l ahead of the rear axle of a car at heading psi, speed v,
    # turning at r about NED down, is R (v e_x + omega x l e_x); its course is atan2(east, north)
    s = QuaternionSettings.from_params(default_params(Mekf) | {"gps_lever_arm": -0.7})
    for roll, pitch, psi, r, v in (
        (0.0, 0.0, 0.4, 0.3, 2.0),
        (0.05, -0.03, -2.0, -0.5, 1.0),
        (0.1, 0.2, 3.0, 0.0, 9.0),
    ):
        q = rot.euler_to_quat(roll, pitch, psi)
        R = rot.quat_to_matrix(q)
        omega_body = R.T @ np.array([0.0, 0.0, r])  # a pure heading rate, in body axes
        vel = R @ (np.array([v, 0.0, 0.0]) + np.cross(omega_body, [-0.7, 0.0, 0.0]))
        # on a tilted body the point's forward speed is v; the course's ground projection:
        want = math.atan2(vel[1], vel[0])
        got = course_prediction(q, omega_body, math.hypot(vel[0], vel[1]), s)
        assert math.remainder(got - want, 2 * math.pi) == pytest.approx(0.0, abs=3e-3 if roll or pitch else 1e-12)
    assert course_prediction(q, np.zeros(3), 5.0, s) == pytest.approx(body_x_heading(q))


def test_centripetal_magnitude_and_rest_thresholds():
    rng = np.random.default_rng(4)
    for _ in range(5):
        w, v = rng.standard_normal(3), abs(rng.standard_normal()) * 10
        np.testing.assert_allclose(centripetal_acceleration(w, v), np.cross(w, [v, 0.0, 0.0]), rtol=0, atol=1e-12)
    s = QuaternionSettings.from_params(default_params(Mekf))
    # Rayleigh: P(speed > 3 sigma) = exp(-4.5) for a standing receiver
    speeds = np.hypot(*(s.gps_velocity_noise * rng.standard_normal((2, 200000))))
    assert np.mean(speeds > rest_speed(s)) == pytest.approx(math.exp(-4.5), rel=0.1)
    P = np.diag([0.0] * 3 + [1e-6, 4e-6, 2.5e-5])
    assert rest_rate_limit(P, s) == pytest.approx(s.rest_max_rate + 3.0 * 5e-3)


def _mid_turn_drive(seed):
    """The simulated car (vehicle_sim) at 10 m/s in a 100 deg turn over 6 s, its data cut at the turn's middle
    (29 deg/s, 5 m/s^2 of centripetal acceleration in the first sample), then 60 s straight; the
    accelerometer's turn-on bias taken out (there is none to learn)."""
    d = simulate_drive(seed=seed, segments=((4, 10, 0), (6, 10, 100), (60, 20, 0)), initial_speed=10.0)
    t0 = 7.0
    k, j = d.t >= t0 - 1e-9, d.t_gps >= t0 - 1e-9
    return dataclasses.replace(
        d,
        t=d.t[k] - t0,
        q=d.q[k],
        gyro=d.gyro[k],
        accel=d.accel[k] - d.accel_bias,
        gyro_bias=d.gyro_bias[k],
        t_gps=d.t_gps[j] - t0,
        gps=d.gps[j],
        accel_bias=np.zeros(3),
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_drive_that_starts_in_a_turn_is_levelled_by_the_first_fix_interval(backend):
    # KITTI 2011_10_03_drive_0042 starts in a 26 deg/s turn at 10 m/s: the first sample's tilt was 23 deg off,
    # the first GPS fix interval's gravity went through a linear update, and the accelerometer-bias states took
    # 0.14 m/s^2 for the tilt it left (also with no bias injected). Here (the code before: x or y bias estimates
    # of 0.16 to 0.34 m/s^2, roll RMSE 1.4 to 1.5 deg after 10 s) the tilt is set from that gravity.
    for seed in (1, 2, 3):
        d = _mid_turn_drive(seed)
        assert abs(math.degrees(d.gyro[0, 2])) > 25.0
        params = _params(Mekf, backend, gps_min_speed=0.5, accel_noise=0.5, accel_dynamic_time=0.2, gyro_noise=0.003)
        params |= {"accel_bias_sigma0": 0.02 * G, "gyro_scale_noise": 0.0}
        node, out = run_drive(Mekf, params, d)
        ba = np.array(node._core.raw_state.ba[:]) if node._core is not None else node.st.ba
        assert np.abs(ba[:2]).max() < 0.15, (seed, ba)
        att = out["attitude"]
        e = np.degrees(att.values[:, :2] - rot.quat_to_euler(d.q[np.searchsorted(d.t, att.t)])[:, :2])
        rms = np.sqrt(np.mean(e[att.t > 10.0] ** 2, axis=0))
        assert (rms < 0.6).all(), (seed, rms)


@pytest.mark.skipif(not quaternion_available(), reason="the C core is not built")
def test_the_levelling_is_the_same_in_numpy_and_c():
    d = _mid_turn_drive(1)
    params = _params(Mekf, "numpy", gps_min_speed=0.5, accel_noise=0.5, accel_dynamic_time=0.2, gyro_noise=0.003)
    params |= {"accel_bias_sigma0": 0.02 * G, "gyro_scale_noise": 0.0}
    n_np, o_np = run_drive(Mekf, params, d)
    n_c, o_c = run_drive(Mekf, params | {"backend": "c"}, d)
    q_np, q_c = o_np["attitude"].cols("qw", "qx", "qy", "qz"), o_c["attitude"].cols("qw", "qx", "qy", "qz")
    # the rotation between the two attitudes, every sample: twice the vector part of q_np^-1 q_c (arccos of
    # their dot product cannot resolve 1e-9 rad)
    angle = 2.0 * np.linalg.norm(rot.quat_mul(rot.quat_conj(q_np), q_c)[:, 1:], axis=1)
    assert angle.max() < 1e-9, angle.max()
    assert n_np.st.tilt_leveled and n_c._core.raw_state.tilt_leveled
    np.testing.assert_allclose(np.array(n_c._core.raw_state.ba[:]), n_np.st.ba, atol=1e-9)


def test_level_to_gravity_is_the_fixed_point_and_reset_tilt_variance_keeps_the_heading():
    rng = np.random.default_rng(3)
    for _ in range(20):
        # a vehicle's attitude and acceleration (4.4 m/s^2 horizontal, 0.5 vertical), the heading known (the
        # course), the tilt 25 deg off
        roll, pitch, heading = rng.normal(size=3) * np.array([0.05, 0.05, 2.0])
        q_true = rot.euler_to_quat(roll, pitch, heading)
        q = rot.euler_to_quat(roll + rng.choice([-1, 1]) * math.radians(25.0), pitch + rng.normal() * 0.1, heading)
        a_nav = np.array([*(4.4 * rng.normal(size=2) / math.sqrt(2)), 0.5 * rng.normal()])
        f = qm.quat_matrix(q_true).T @ (a_nav - np.array([0.0, 0.0, G]))  # specific force of q_true
        q1, ln = level_to_gravity(q, f, a_nav)
        y = f - qm.quat_matrix(q1).T @ a_nav
        np.testing.assert_allclose(qm.accel_prediction(q1), y / np.linalg.norm(y), atol=1e-10)
        assert ln == pytest.approx(np.linalg.norm(y), rel=1e-9)
        # the tilt found is the true one up to what the small heading change of the levelling rotation leaves
        # in R^T a_nav (the linear update left 4 deg of such an error on KITTI)
        e = math.degrees(math.acos(min(1.0, float(qm.accel_prediction(q1) @ qm.accel_prediction(q_true)))))
        assert e < 0.5, e
    P = np.diag([1e-2, 2e-2, 3e-2, 1e-6, 2e-6, 3e-6])
    P[0, 3] = P[3, 0] = 1e-4
    q = qm.normalized(np.array([1.0, 0.1, -0.2, 0.3]))
    d = qm.mag_heading_jacobian(q)[0, :3]
    out = reset_tilt_variance(P, q, 4e-4)
    assert d @ out[:3, :3] @ d == pytest.approx(d @ P[:3, :3] @ d, rel=1e-12)
    for u in np.linalg.svd(np.eye(3) - np.outer(d, d))[0][:, :2].T:
        assert u @ out[:3, :3] @ u == pytest.approx(4e-4, rel=1e-9)
        np.testing.assert_allclose(u @ out[:3, 3:], 0.0, atol=1e-15)
    np.testing.assert_allclose(out[3:, 3:], P[3:, 3:], atol=1e-18)


def _gap_drive(seed, a=8.0, b=9.5):
    """The simulated drive (vehicle_sim) with no gyro or accelerometer sample and no valid GPS fix from a to b s,
    inside its first right turn while the rate grows from 10 to 16 deg/s (KITTI's lost packets, dropped)."""
    d = simulate_drive(seed=seed)
    keep = ~((d.t > a) & (d.t < b))
    gps = d.gps.copy()
    gps[(d.t_gps > a) & (d.t_gps < b), 5] = 0.0
    return dataclasses.replace(
        d, t=d.t[keep], q=d.q[keep], gyro=d.gyro[keep], accel=d.accel[keep], gyro_bias=d.gyro_bias[keep], gps=gps
    )


def _heading_error_deg(d, out):
    att = out["attitude"]
    e = att.values[:, 2] - rot.quat_to_euler(d.q[np.searchsorted(d.t, att.t)])[:, 2]
    return att.t, np.degrees(np.remainder(e + np.pi, 2 * np.pi) - np.pi)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_gap_in_a_turn_is_propagated_with_the_mean_rate_and_its_uncertainty(backend):
    # KITTI 2011_10_03_drive_0027: nine stretches of lost packets (1.3 to 1.5 s), four in turns; the heading
    # error jumped by 3 to 11 deg across them while the heading sigma stayed at 0.9 deg, and lasted 30 to 45 s.
    # With gyro_gap_noise 0 (the code before) the 1.5 s gap here leaves 3.5 to 3.7 deg, corrected slowly.
    params = _params(Mekf, backend, gps_min_speed=0.5, accel_noise=0.5, accel_dynamic_time=0.2, gyro_noise=0.003)
    params |= {"accel_bias_sigma0": 0.02 * G, "gyro_scale_noise": 0.0}
    for seed in (1, 2, 3):
        d = _gap_drive(seed)
        node, out = run_drive(Mekf, params | {"gyro_gap_noise": math.radians(20.0)}, d)
        t, e = _heading_error_deg(d, out)
        after = (t > 9.5) & (t < 29.5)
        assert np.abs(e[after]).max() < 1.5, (seed, np.abs(e[after]).max())
        assert np.sqrt(np.mean(e[after] ** 2)) < 0.5
        assert node.ctx.counters.get("gyro.gap") == 1
        off_node, off = run_drive(Mekf, params, d)
        t, e = _heading_error_deg(d, off)
        assert np.abs(e[(t > 9.5) & (t < 10.0)]).max() > 3.0  # the gap's error, there without the model
        assert "gyro.gap" not in off_node.ctx.counters


@pytest.mark.skipif(not quaternion_available(), reason="the C core is not built")
def test_the_gap_model_is_the_same_in_numpy_and_c():
    d = _gap_drive(1)
    params = _params(Mekf, "numpy", gps_min_speed=0.5, accel_noise=0.5, accel_dynamic_time=0.2, gyro_noise=0.003)
    params |= {"accel_bias_sigma0": 0.02 * G, "gyro_scale_noise": 0.002, "gyro_gap_noise": math.radians(20.0)}
    _, o_np = run_drive(Mekf, params, d)
    _, o_c = run_drive(Mekf, params | {"backend": "c"}, d)
    q_np, q_c = o_np["attitude"].cols("qw", "qx", "qy", "qz"), o_c["attitude"].cols("qw", "qx", "qy", "qz")
    angle = 2.0 * np.linalg.norm(rot.quat_mul(rot.quat_conj(q_np), q_c)[:, 1:], axis=1)
    assert angle.max() < 1e-9, angle.max()
    np.testing.assert_allclose(o_c["bias"].values, o_np["bias"].values, atol=1e-12)


def _crawl(seed, tau=5.0, sigma=0.1):
    """A straight car at 10 m/s for 20 s, then crawling at 1.3 m/s to 80 s (KITTI 2011_09_29_drive_0071, 53 to 64 s),
    whose GPS velocity error is a first-order Gauss-Markov process (tau s, sigma m/s per horizontal axis) and no
    white part: at 1.3 m/s 0.1 m/s is 4.4 deg of course, wandering over tau."""
    rng = np.random.default_rng(seed)
    n = int(80.0 * RATE)
    gyro = np.radians([0.2, -0.1, 0.3]) + math.radians(0.05) * math.sqrt(RATE / 2) * rng.standard_normal((n, 3))
    accel = np.array([0.0, 0.0, -G]) + 0.01 * rng.standard_normal((n, 3))
    t_gps = np.arange(0.0, 80.0, 1.0)
    a = math.exp(-1.0 / tau)
    e = np.zeros((len(t_gps), 2))
    e[0] = sigma * rng.standard_normal(2)
    for k in range(1, len(t_gps)):
        e[k] = a * e[k - 1] + sigma * math.sqrt(1 - a * a) * rng.standard_normal(2)
    vn, ve = np.where(t_gps < 20.0, 10.0, 1.3) + e[:, 0], e[:, 1]
    gps = np.column_stack([np.arctan2(ve, vn), np.hypot(vn, ve), vn, ve, np.zeros_like(vn), np.ones_like(vn)])
    return gyro, accel, t_gps, gps


def _crawl_heading_rmse(backend, seed, tau):
    node, out = _run(
        Mekf,
        backend,
        *_crawl(seed),
        gps_min_speed=0.5,
        gyro_noise=0.003,
        gps_course_noise=math.radians(1.0),
        gps_velocity_correlation_time=tau,
    )
    att = out["attitude"]
    sel = att.t > 25.0
    return float(np.sqrt(np.mean(np.degrees(att.values[sel, 2]) ** 2)))  # the true heading is 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_correlated_velocity_error_at_crawling_speed_is_not_averaged_as_white(backend):
    # KITTI 2011_09_29_drive_0071: 11 course fixes at 1.1 to 2.1 m/s read +3 deg above the reference yaw on
    # average, an error of the (INS) velocity that lasts for seconds; the white model took each fix as new
    # information and the heading followed them to +3.7 deg. With gps_velocity_correlation_time the fixes
    # within a correlation time count about as one: the gyro's heading keeps more weight at a crawl.
    white = [_crawl_heading_rmse(backend, seed, 0.0) for seed in range(1, 7)]
    correlated = [_crawl_heading_rmse(backend, seed, 5.0) for seed in range(1, 7)]
    assert all(c < w for c, w in zip(correlated, white)), (white, correlated)
    assert np.mean(correlated) < 0.8 * np.mean(white), (white, correlated)


def test_course_variance_inflates_the_velocity_part_of_a_correlated_error():
    s = QuaternionSettings.from_params(default_params(Mekf) | {"gps_velocity_correlation_time": 5.0})
    a = math.exp(-1.0 / 5.0)
    v2 = (s.gps_velocity_noise / 2.0) ** 2
    assert course_variance(2.0, s, 1.0) == pytest.approx(v2 * (1 + a) / (1 - a) + s.gps_course_noise**2, rel=1e-14)
    # dt << tau: the noise density var * dt tends to 2 tau v2 (the Gauss-Markov process's white-noise limit)
    assert course_variance(2.0, s, 1e-3) * 1e-3 == pytest.approx(2.0 * 5.0 * v2, rel=1e-3)
    white = dataclasses.replace(s, gps_velocity_correlation_time=0.0)
    assert course_variance(2.0, white, 0.3) == pytest.approx(v2 + s.gps_course_noise**2, rel=1e-15)


@pytest.mark.skipif(not quaternion_available(), reason="the C core is not built")
def test_the_correlated_course_variance_is_the_same_in_numpy_and_c():
    gyro, accel, t_gps, gps = _crawl(1)
    kw = {"gps_min_speed": 0.5, "gps_course_noise": math.radians(1.0), "gps_velocity_correlation_time": 5.0}
    kw |= {"accel_bias_sigma0": 0.02 * G}
    _, o_np = _run(Mekf, "numpy", gyro, accel, t_gps, gps, **kw)
    _, o_c = _run(Mekf, "c", gyro, accel, t_gps, gps, **kw)
    q_np, q_c = o_np["attitude"].cols("qw", "qx", "qy", "qz"), o_c["attitude"].cols("qw", "qx", "qy", "qz")
    angle = 2.0 * np.linalg.norm(rot.quat_mul(rot.quat_conj(q_np), q_c)[:, 1:], axis=1)
    assert angle.max() < 1e-9, angle.max()
    np.testing.assert_allclose(o_c["bias"].values, o_np["bias"].values, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_turn_in_an_outage_with_a_speed_change_keeps_the_tilt(backend):
    # KITTI 2011_10_03_drive_0042: the GPS velocity is lost at 19.7 m/s, the car slows to 14 m/s and turns 270
    # deg, with an accelerometer bias the straight road before could not separate from the tilt. Held at the
    # last fix's speed, the turn's centripetal acceleration (gyro rate times speed) was off by 6 m/s x 0.26 rad/s
    # = 1.6 m/s^2: the filter distrusted gravity, the tilt was the gyro's, and its error, fixed in the navigation
    # frame, turned with the body into a varying roll and pitch error. The speed dead-reckoned from the
    # along-track specific force (gravity removed at the filter's tilt and bias, whose combination the fixes
    # made consistent) gives the turn's centripetal acceleration: the tilt error stays the bias's, body-fixed
    rng = np.random.default_rng(5)
    n = int(90 * RATE)
    t = np.arange(n) / RATE
    # 20 m/s straight with fixes to 40 s; in the outage: slowing to 14 m/s by 45 s, a 15 deg/s right turn to
    # 63 s (270 deg), speeding up to 18 m/s by 70 s, then straight
    accel_x = np.select([(t >= 40.0) & (t < 45.0), (t >= 63.0) & (t < 70.0)], [-1.2, 4.0 / 7.0], 0.0)
    speed = 20.0 + np.concatenate([[0.0], np.cumsum(accel_x[:-1]) / RATE])
    rate = np.where((t >= 45.0) & (t < 63.0), math.radians(15.0), 0.0)
    heading = np.concatenate([[0.0], np.cumsum(rate[:-1]) / RATE])
    bias = np.array([0.2, -0.25, 0.0])  # m/s^2, about 0.02 g on each horizontal axis
    gyro = np.column_stack([np.zeros(n), np.zeros(n), rate]) + 1e-4 * rng.standard_normal((n, 3))
    # a level car, no roll: specific force = (v', r v, -g) in FRD
    accel = np.column_stack([accel_x, speed * rate, np.full(n, -G)]) + bias + 0.01 * rng.standard_normal((n, 3))
    t_gps = np.arange(0.0, 90.0, 1.0)
    k = (t_gps * RATE).astype(int)
    gps = _gps_rows(t_gps, speed[k])
    gps[:, 0] = heading[k]
    gps[:, 2], gps[:, 3] = speed[k] * np.cos(heading[k]), speed[k] * np.sin(heading[k])
    gps[t_gps >= 40.0, 5] = 0.0
    kw = {"gyro_bias_sigma0": math.radians(0.1), "accel_noise": 0.5, "gyro_noise": 0.001, "gps_min_speed": 0.5}
    kw |= {"accel_dynamic_time": 0.2, "accel_bias_sigma0": 0.02 * G}
    _, out = _run(Mekf, backend, gyro, accel, t_gps, gps, **kw)
    a = out["attitude"]
    sel = a.t > 40.0
    sd = np.degrees([a.col("roll")[sel].std(), a.col("pitch")[sel].std()])
    # the code before (the last fix's speed held): 1.17 / 1.26 deg; with the dead-reckoned speed 0.78 / 0.71
    assert (sd < 1.0).all(), sd
