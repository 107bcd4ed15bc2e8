"""The multiplicative quaternion model: kinematics, linearization and measurement Jacobians against finite
differences, scipy's matrix exponential and the independent rotation routines."""

import math

import numpy as np
import pytest
from scipy.linalg import expm

from fusionkit.math import rotations as rot
from fusionkit.models import quaternion as qm
from fusionkit.units import STANDARD_GRAVITY

RNG = np.random.default_rng(11)
# attitudes including pitch at and near +-90 deg, where an Euler model is singular
ATTITUDES = [
    rot.euler_to_quat(r, p, h)
    for r, p, h in [
        (0.3, -0.2, 1.0),
        (1.2, 1.5707963, -2.0),
        (-2.5, -1.5707963, 0.4),
        (0.0, 0.0, 0.0),
        (2.9, 1.4, 3.0),
        (-0.7, -1.55, -1.2),
    ]
]


def err_state(q_nom, b_nom, q_true, b_true):
    """[delta_theta, delta_b] with q_true = q_nom * exp(delta_theta), independent of the model code."""
    return np.concatenate([rot.quat_to_rotvec(rot.quat_mul(rot.quat_conj(q_nom), q_true)), b_true - b_nom])


@pytest.mark.parametrize("q", ATTITUDES)
def test_quat_matrix_and_exp_match_rotations(q):
    np.testing.assert_allclose(qm.quat_matrix(q), rot.quat_to_matrix(q), atol=1e-14)
    rv = RNG.normal(size=3)
    np.testing.assert_allclose(qm.quat_exp(rv), rot.rotvec_to_quat(rv), atol=1e-14)
    np.testing.assert_allclose(qm.quat_exp(rv * 1e-9), rot.rotvec_to_quat(rv * 1e-9), atol=1e-18)


def test_propagate_is_exact_for_constant_rate():
    q0 = ATTITUDES[0]
    w = np.array([25.0, -3.0, 4.0])  # 1450 deg/s
    q = q0
    for _ in range(100):  # 100 small steps equal one large one at a constant rate
        q = qm.propagate(q, w, 1e-4)
    np.testing.assert_allclose(rot.quat_canonical(q), rot.quat_canonical(qm.propagate(q0, w, 1e-2)), atol=1e-12)
    np.testing.assert_allclose(
        rot.quat_canonical(q), rot.quat_canonical(rot.quat_mul(q0, rot.rotvec_to_quat(w * 1e-2))), atol=1e-12
    )


@pytest.mark.parametrize("q", ATTITUDES[:3])
def test_error_dynamics_F_G_by_finite_differences(q):
    """delta_x' = F delta_x + G w, checked by propagating a nominal and a true state over a tiny step."""
    w_m = np.array([1.3, -0.4, 2.2])
    b = np.array([0.01, -0.02, 0.005])
    omega_hat = w_m - b
    F, G = qm.error_dynamics(omega_hat)
    h = 1e-6
    for k in range(6):
        dx0 = np.zeros(6)
        dx0[k] = 1e-5
        q_t = rot.quat_mul(q, rot.rotvec_to_quat(dx0[:3]))
        b_t = b + dx0[3:]
        # both follow their own bias-corrected rate; the truth's rate is w_m - b_t (no noise)
        q_nom_h = rot.quat_mul(q, rot.rotvec_to_quat(omega_hat * h))
        q_t_h = rot.quat_mul(q_t, rot.rotvec_to_quat((w_m - b_t) * h))
        deriv = (err_state(q_nom_h, b, q_t_h, b_t) - dx0) / h
        np.testing.assert_allclose(deriv, F @ dx0, atol=1e-9 + 1e-3 * np.abs(F @ dx0).max())
    # gyro noise n_g: the true rate is w_m - b - n_g, so delta_theta' = -n_g (G's upper-left block)
    n_g = np.array([2e-5, -1e-5, 3e-5])
    q_nom_h = rot.quat_mul(q, rot.rotvec_to_quat(omega_hat * h))
    q_t_h = rot.quat_mul(q, rot.rotvec_to_quat((omega_hat - n_g) * h))
    deriv = err_state(q_nom_h, b, q_t_h, b) / h
    np.testing.assert_allclose(deriv, (G @ np.concatenate([n_g, np.zeros(3)])), atol=1e-9)
    np.testing.assert_array_equal(G[3:, 3:], np.eye(3))


@pytest.mark.parametrize("w", [[0.0, 0.0, 0.0], [1e-7, 0, 0], [0.3, -2.0, 1.0], [25.0, 3.0, -4.0]])
def test_transition_equals_matrix_exponential(w):
    w = np.array(w, float)
    F, _ = qm.error_dynamics(w)
    for dt in (1 / 285.7, 0.02):
        np.testing.assert_allclose(qm.transition(w, dt), expm(F * dt), atol=1e-13)


@pytest.mark.parametrize("q", ATTITUDES)
def test_accel_prediction_is_minus_gravity_in_body(q):
    g_body = rot.quat_rotate(rot.quat_conj(q), np.array([0.0, 0.0, STANDARD_GRAVITY]))
    np.testing.assert_allclose(qm.accel_prediction(q), -g_body / STANDARD_GRAVITY, atol=1e-14)
    # the tilt read back from that specific force is the attitude's roll and pitch
    r, p, _ = rot.quat_to_euler(q)
    q_tilt = qm.tilt_from_accel(-g_body)
    assert abs(q_tilt[3] * q_tilt[0] + q_tilt[1] * q_tilt[2]) < 1e-12  # ZYX heading 0
    if abs(abs(p) - math.pi / 2) > 1e-3:  # Euler angles are ill-conditioned at +-90 deg pitch
        rr, pp, _ = rot.quat_to_euler(q_tilt)
        assert abs(rot.wrap_pi(rr - r)) < 1e-9 and abs(pp - p) < 1e-9
    np.testing.assert_allclose(qm.accel_prediction(qm.tilt_from_accel(-g_body)), -g_body / STANDARD_GRAVITY, atol=1e-9)


def central_jacobian(fun, q, eps=1e-6):
    cols = []
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        plus = fun(rot.quat_mul(q, rot.rotvec_to_quat(d)))
        minus = fun(rot.quat_mul(q, rot.rotvec_to_quat(-d)))
        cols.append((np.atleast_1d(plus) - np.atleast_1d(minus)) / (2 * eps))
    return np.column_stack(cols)


@pytest.mark.parametrize("q", ATTITUDES)
def test_accel_jacobian_by_finite_differences(q):
    H = qm.accel_jacobian(q)
    np.testing.assert_allclose(H[:, :3], central_jacobian(qm.accel_prediction, q), atol=1e-8)
    np.testing.assert_array_equal(H[:, 3:], 0.0)


M_NED = np.array([18.0, 1.5, 46.0])


@pytest.mark.parametrize("q", ATTITUDES)
def test_mag_heading_jacobians(q):
    m_b = rot.quat_rotate(rot.quat_conj(q), M_NED)
    # the apparent declination with the true attitude is the field's declination
    assert abs(qm.mag_heading(q, m_b) - math.atan2(M_NED[1], M_NED[0])) < 1e-12
    assert abs(qm.dip_angle(q, m_b) - math.atan2(M_NED[2], math.hypot(M_NED[0], M_NED[1]))) < 1e-12
    full = qm.mag_heading_jacobian_full(q, m_b)
    np.testing.assert_allclose(full[:, :3], central_jacobian(lambda x: qm.mag_heading(x, m_b), q), atol=1e-7)
    # heading-only row: exactly the sensitivity to a turn about NED down, and blind to tilt
    H = qm.mag_heading_jacobian(q)[0, :3]
    down_body = rot.quat_rotate(rot.quat_conj(q), np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(H, down_body, atol=1e-14)
    assert abs(full[0, :3] @ down_body - 1.0) < 1e-12
    tilt_axis = np.cross(down_body, RNG.normal(size=3))
    assert abs(H @ tilt_axis) < 1e-12


@pytest.mark.parametrize("q", ATTITUDES)
@pytest.mark.parametrize("angle", [0.05, -1.0, 3.0])
def test_heading_innovation_is_the_turn_about_down(q, angle):
    """Large heading errors too, at any tilt: rotating the truth by -angle about down gives innovation angle."""
    m_b = rot.quat_rotate(rot.quat_conj(q), M_NED)
    decl = math.atan2(M_NED[1], M_NED[0])
    q_est = qm.rotate_about_down(q, -angle)
    nu = qm.mag_heading_innovation(q_est, m_b, decl)
    assert abs(nu - angle) < 1e-9
    # applying it restores the attitude
    q_back = qm.rotate_about_down(q_est, nu)
    assert rot.quat_angle(rot.quat_mul(q_back, rot.quat_conj(q))) < 1e-9
    # and the heading-only Jacobian predicts it to first order through the body-frame correction
    if abs(angle) < 0.1:
        dtheta = angle * qm.mag_heading_jacobian(q_est)[0, :3]
        q_corr, _ = qm.apply_correction(q_est, np.zeros(3), np.concatenate([dtheta, np.zeros(3)]))
        assert rot.quat_angle(rot.quat_mul(q_corr, rot.quat_conj(q))) < 1e-12 + 1e-9


def test_apply_correction_composes_on_the_right():
    q = ATTITUDES[1]
    dx = np.array([0.01, -0.02, 0.03, 1e-3, 2e-3, -1e-3])
    q2, b2 = qm.apply_correction(q, np.ones(3), dx)
    np.testing.assert_allclose(q2, rot.quat_mul(q, rot.rotvec_to_quat(dx[:3])), atol=1e-15)
    np.testing.assert_allclose(b2, 1 + dx[3:])
    np.testing.assert_allclose(qm.skew3([1.0, 2.0, 3.0]), rot.skew([1.0, 2.0, 3.0]))
