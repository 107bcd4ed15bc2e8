"""``bplpo_quaternion``: the BPLPO observer (dual hybrid-function gains) on the quaternion error-state model,
on the simulated tumbling body of quaternion_sim.py, and its gain against an independent Riccati solution."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fusionkit.estimators._quaternion_common import accel_noise_density
from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
from fusionkit.estimators.mekf import Mekf
from fusionkit.math import rotations as rot
from fusionkit.models import quaternion as qm
from fusionkit.node import NodeContext

from .quaternion_sim import BIAS, SETTLED, attitude_errors, clean_field_params, run, simulate


@pytest.fixture(scope="module")
def magnet_sim():
    return simulate(magnet_window=(14.0, 19.0))


@pytest.fixture(scope="module")
def magnet_run(magnet_sim):
    return run(QuaternionBplpo, clean_field_params(QuaternionBplpo), magnet_sim, 0.5)


def test_tumbling_through_pitch_90_with_a_magnet(magnet_sim, magnet_run):
    node, out = magnet_run
    pitch = np.degrees(rot.quat_to_euler(magnet_sim.q)[:, 1])
    assert pitch.max() > 89.5 and pitch.min() < -89.0
    t, (tot, hd, inc) = attitude_errors(magnet_sim, out)
    late = t > SETTLED
    assert inc[late].max() < 1.0
    assert hd[late].max() < 5.0 and np.sqrt(np.mean(hd[late] ** 2)) < 1.0
    st = out["status"]
    assert st.col("mag_trust")[(st.t > 14.5) & (st.t < 18.5)].max() < 0.05
    assert st.col("mag_trust")[(st.t > 2.0) & (st.t < 13.5)].min() > 0.6
    # refreshed about every gain_refresh_steps samples, plus the changes of the measurement set
    n = len(out["attitude"])
    assert n / 8 <= node.refreshes < n / 8 + 200


def test_bias_converges(magnet_run):
    _, out = magnet_run
    err = np.degrees(out["bias"].cols("bx", "by", "bz")[-1] - BIAS)
    assert np.all(np.abs(err) < 0.1), err


def test_agrees_with_the_mekf(magnet_sim, magnet_run):
    """Same model, same noise: the hybrid-function Riccati step and the discrete EKF nearly coincide."""
    _, out_b = magnet_run
    _, out_m = run(Mekf, clean_field_params(Mekf), magnet_sim, 0.5)
    qb = out_b["attitude"].cols("qw", "qx", "qy", "qz")
    qe = out_m["attitude"].cols("qw", "qx", "qy", "qz")
    diff = np.degrees(rot.quat_angle(rot.quat_mul(qb, rot.quat_conj(qe))))
    assert diff[out_b["attitude"].t > SETTLED].max() < 0.3


def test_window_length_does_not_change_results():
    sim = simulate(duration=12.0)
    _, a = run(QuaternionBplpo, clean_field_params(QuaternionBplpo), sim, 0.37)
    _, b = run(QuaternionBplpo, clean_field_params(QuaternionBplpo), sim, 1.3)
    for k in ("attitude", "bias", "status"):
        np.testing.assert_array_equal(a[k].t, b[k].t)
        np.testing.assert_allclose(a[k].values, b[k].values, rtol=0, atol=1e-12)


def riccati(F, H, W, Rc, S0, T):
    """Kalman-Bucy covariance by direct integration of Sigma' = F S + S F^T + W - S H^T Rc^-1 H S."""
    Ri = np.linalg.inv(Rc)

    def f(_, s):
        S = s.reshape(F.shape)
        return (F @ S + S @ F.T + W - S @ H.T @ Ri @ H @ S).ravel()

    return solve_ivp(f, (0.0, T), S0.ravel(), rtol=1e-12, atol=1e-16, method="DOP853").y[:, -1].reshape(F.shape)


@pytest.mark.parametrize("steps", [1, 8])
def test_gain_refresh_is_one_riccati_step(steps):
    node = QuaternionBplpo(clean_field_params(QuaternionBplpo, gain_refresh_steps=steps), NodeContext("b"))
    st = node.st
    st.q = rot.euler_to_quat(0.4, 1.45, -2.0)  # near pitch 90 deg: no singularity here
    st.omega_hat = np.array([3.0, -10.0, 5.0])  # fast rotation
    st.dt_gyro = 1 / 285.7
    rng = np.random.default_rng(5)
    A = rng.normal(size=(6, 6))
    node.P = A @ A.T * 1e-4 + np.eye(6) * 1e-5
    P0 = node.P.copy()
    node.horizon = steps * st.dt_gyro
    node._refresh(("accel", "mag"))
    F, G = qm.error_dynamics(st.omega_hat)
    H = np.vstack([qm.accel_jacobian(st.q), qm.mag_heading_jacobian(st.q)])
    s = node.s
    Rc = np.diag([accel_noise_density(s.gravity, s)] * 3 + [s.mag_noise**2])
    W = G @ s.process_noise(st.omega_hat) @ G.T  # with the rate-proportional part at this rate
    assert s.gyro_scale_noise > 0 and W[0, 0] > 2 * s.gyro_noise**2
    Sigma = riccati(F, H, W, Rc, P0, steps * st.dt_gyro)
    # N = 1, M = 2 is O(h^4) accurate: 1e-9 relative over one 3.5 ms step, 2e-6 over eight at 11 rad/s
    assert np.abs(node.P - Sigma).max() < (1e-8 if steps == 1 else 1e-5) * np.abs(Sigma).max()
    L = Sigma @ H.T @ np.linalg.inv(Rc)
    tol = (1e-7 if steps == 1 else 3e-5) * np.abs(L).max()
    np.testing.assert_allclose(node.gains["accel"].L, L[:, :3], rtol=0, atol=tol)
    np.testing.assert_allclose(node.gains["mag"].L, L[:, 3:], rtol=0, atol=tol)


def test_gain_is_carried_with_the_body_rotation():
    """Between refreshes the gain turns with the body: the correction for a tilt error fixed in NED is the
    same whether the gain was computed before or after a turn of the body."""
    node = QuaternionBplpo(clean_field_params(QuaternionBplpo), NodeContext("b"))
    st = node.st
    st.q = rot.euler_to_quat(0.2, 0.3, 0.5)
    st.dt_gyro = 0.01
    node.P = np.diag([1e-3] * 3 + [1e-6] * 3)
    node.horizon = 0.01
    node._refresh(("accel",))
    tilt_err_nav = np.array([0.01, -0.02, 0.0])
    q1 = qm.propagate(st.q, np.array([2.0, 0.0, 0.0]), 0.5)  # a 57 deg turn about body x (a roll)
    st.q = q1
    y = qm.accel_prediction(
        qm.apply_correction(
            q1, np.zeros(3), np.concatenate([rot.quat_rotate(rot.quat_conj(q1), tilt_err_nav), np.zeros(3)])
        )[0]
    )
    H = qm.accel_jacobian(q1)
    r = accel_noise_density(node.s.gravity, node.s)
    dx = node.correct("accel", H, y - qm.accel_prediction(q1), r, 0.01, "tilt")
    dx_nav = rot.quat_rotate(q1, dx[:3])
    # the carried correction points (in NED) along the tilt error, with the size of a fresh gain's
    cos = dx_nav @ tilt_err_nav / (np.linalg.norm(dx_nav) * np.linalg.norm(tilt_err_nav))
    assert cos > 0.99
    fresh = QuaternionBplpo(clean_field_params(QuaternionBplpo), NodeContext("b"))
    fresh.st.q, fresh.st.dt_gyro, fresh.P, fresh.horizon = q1, 0.01, np.diag([1e-3] * 3 + [1e-6] * 3), 0.01
    fresh._refresh(("accel",))
    dx_fresh = fresh.correct("accel", H, y - qm.accel_prediction(q1), r, 0.01, "tilt")
    np.testing.assert_allclose(dx, dx_fresh, rtol=1e-6, atol=1e-12)
    # a gain left in the old body axes would shrink the correction by cos(57 deg)
    node.gains["accel"].R_ref = qm.quat_matrix(q1)
    dx_stale = node.correct("accel", H, y - qm.accel_prediction(q1), r, 0.01, "tilt")
    assert np.linalg.norm(dx_stale[:3]) < 0.7 * np.linalg.norm(dx[:3])
