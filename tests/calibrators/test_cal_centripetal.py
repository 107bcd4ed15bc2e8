"""centripetal: a steady turn gives back -g_body; attitude mode; the longitudinal term; stale inputs."""

import numpy as np
import pytest

from fusionkit.calibrators._common import CalibrationError
from fusionkit.calibrators.centripetal import Centripetal, body_velocity_from_attitude, centripetal_acceleration
from fusionkit.math.rotations import euler_to_matrix, quat_to_euler
from fusionkit.records import ACCEL, ATTITUDE, GPS, GYRO

from ._cal_helpers import assert_same_outputs, chunk, make, run

G = 9.80665
RATE = 50.0


def gps_records(t, speed, v_ned, valid=None):
    course = np.mod(np.arctan2(v_ned[:, 1], v_ned[:, 0]), 2 * np.pi)
    valid = np.ones_like(t) if valid is None else valid
    return chunk(GPS, t, np.column_stack([course, speed, v_ned, valid]))


def steady_turn(t_end=20.0, speed=15.0, yaw_rate=0.2):
    """Level right turn at constant speed: f = [0, r V, -g] (centripetal towards +y, the turn's inside)."""
    t = np.arange(int(t_end * RATE)) / RATE
    psi = yaw_rate * t
    f = np.tile([0.0, yaw_rate * speed, -G], (len(t), 1))
    w = np.tile([0.0, 0.0, yaw_rate], (len(t), 1))
    tg = np.arange(0.0, t_end, 1.0)
    v_ned = speed * np.column_stack([np.cos(yaw_rate * tg), np.sin(yaw_rate * tg), 0 * tg])
    return t, psi, f, w, gps_records(tg, np.full(len(tg), speed), v_ned)


def test_cross_product_sign():
    np.testing.assert_allclose(centripetal_acceleration([[0, 0, 0.2]], [[15.0, 0, 0]]), [[0, 3.0, 0]])


def test_steady_turn_gives_minus_g_body():
    t, _, f, w, gps = steady_turn()
    node = make(Centripetal)
    out = run(node, {"accel": chunk(ACCEL, t, f), "gyro": chunk(GYRO, t, w), "gps": gps}, 0.0, 20.0, 0.37)
    np.testing.assert_allclose(out["accel"].values, np.tile([0.0, 0.0, -G], (len(t), 1)), atol=1e-12)
    assert node.ctx.counters.get("uncorrected", 0) == 0


def test_attitude_mode_banked_and_pitched():
    # constant body velocity and body rate: dv_b/dt = 0, so a_body = omega x v_b exactly
    n = 200
    t = np.arange(n) / RATE
    omega = np.array([0.05, -0.1, 0.25])
    v_b = np.array([12.0, 0.7, -0.4])
    # attitude from integrating the constant body rate: R(t) = R0 exp([omega] t)
    from scipy.spatial.transform import Rotation

    r0 = euler_to_matrix(0.3, -0.15, 1.0)
    r = np.array([r0 @ Rotation.from_rotvec(omega * tk).as_matrix() for tk in t])
    f = np.cross(omega, v_b) - np.einsum("nji,j->ni", r, [0.0, 0.0, G])
    v_ned = np.einsum("nij,j->ni", r, v_b)
    from fusionkit.math.rotations import matrix_to_quat

    q = matrix_to_quat(r)
    att = np.column_stack([quat_to_euler(q), q])
    np.testing.assert_allclose(body_velocity_from_attitude(q, v_ned), np.tile(v_b, (n, 1)), atol=1e-12)
    inputs = {
        "accel": chunk(ACCEL, t, f),
        "gyro": chunk(GYRO, t, np.tile(omega, (n, 1))),
        "gps": gps_records(t, np.hypot(v_ned[:, 0], v_ned[:, 1]), v_ned),
        "attitude": chunk(ATTITUDE, t, att),
    }
    out = run(make(Centripetal, velocity_from="attitude"), inputs, 0.0, n / RATE, 0.37)
    np.testing.assert_allclose(out["accel"].values, -np.einsum("nji,j->ni", r, [0.0, 0.0, G]), atol=1e-10)


def test_attitude_mode_needs_attitude_input():
    t, _, f, w, gps = steady_turn(2.0)
    with pytest.raises(CalibrationError, match="needs the 'attitude' input"):
        make(Centripetal, velocity_from="attitude").process(
            {"accel": chunk(ACCEL, t, f), "gyro": chunk(GYRO, t, w), "gps": gps}, 2.0
        )


def test_longitudinal_term_from_differenced_speed():
    a = 1.5  # m/s^2, straight and level
    t = np.arange(int(10 * RATE)) / RATE
    tg = np.arange(0.0, 10.0, 1.0)
    speed = 2.0 + a * tg
    f = np.tile([a, 0.0, -G], (len(t), 1))
    inputs = {
        "accel": chunk(ACCEL, t, f),
        "gyro": chunk(GYRO, t, np.zeros((len(t), 3))),
        "gps": gps_records(tg, speed, np.column_stack([speed, 0 * tg, 0 * tg])),
    }
    node = make(Centripetal, longitudinal=True)
    out = run(node, inputs, 0.0, 10.0)["accel"]
    later = t >= 1.0  # the derivative needs two GPS records
    np.testing.assert_allclose(out.values[later], np.tile([0.0, 0.0, -G], (later.sum(), 1)), atol=1e-12)
    np.testing.assert_array_equal(out.values[~later], f[~later])
    assert node.ctx.counters["uncorrected"] == np.sum(~later)


def test_stale_or_invalid_gps_leaves_accel_uncorrected():
    t, _, f, w, gps = steady_turn(10.0)
    valid = np.ones(len(gps))
    valid[5:] = 0.0
    bad = chunk(GPS, gps.t, np.column_stack([gps.values[:, :5], valid]))
    node = make(Centripetal)
    out = run(node, {"accel": chunk(ACCEL, t, f), "gyro": chunk(GYRO, t, w), "gps": bad}, 0.0, 10.0)["accel"]
    good = t < 5.0
    np.testing.assert_allclose(out.values[good][:, 1], 0.0, atol=1e-12)
    np.testing.assert_array_equal(out.values[~good], f[~good])
    assert node.ctx.counters["uncorrected"] == np.sum(~good)
    # and a GPS older than max_gps_age
    node = make(Centripetal, max_gps_age=0.5)
    out = run(node, {"accel": chunk(ACCEL, t, f), "gyro": chunk(GYRO, t, w), "gps": gps}, 0.0, 10.0)["accel"]
    frac = np.mod(t, 1.0)
    np.testing.assert_array_equal(out.values[frac > 0.5 + 1e-9], f[frac > 0.5 + 1e-9])


def test_does_not_depend_on_window_length():
    t, _, f, w, gps = steady_turn()
    rng = np.random.default_rng(0)
    f = f + 0.01 * rng.standard_normal(f.shape)
    w = w + 0.001 * rng.standard_normal(w.shape)
    inputs = {"accel": chunk(ACCEL, t, f), "gyro": chunk(GYRO, t[::2], w[::2]), "gps": gps}
    assert_same_outputs(
        run(make(Centripetal, longitudinal=True), inputs, 0.0, 20.0),
        run(make(Centripetal, longitudinal=True), inputs, 0.0, 20.0, 0.37),
    )
