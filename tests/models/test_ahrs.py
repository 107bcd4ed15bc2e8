"""The Euler-angle AHRS model against independent values: finite differences, quaternion integration,
rotation matrices of a device at rest, and hand-worked signs."""

import math

import numpy as np
import pytest

from fusionkit.math.rotations import euler_to_matrix, quat_mul, quat_to_euler, euler_to_quat, rotvec_to_quat, wrap_pi
from fusionkit.models import ahrs

G = 9.80665
DEG = math.pi / 180.0
RNG = np.random.default_rng(3)
STATES = np.column_stack([RNG.uniform(-3.0, 3.0, 12), RNG.uniform(-1.3, 1.3, 12), RNG.uniform(-3.0, 3.0, 12)])
RATES = RNG.normal(scale=0.7, size=(12, 3))


def fd_jacobian(fun, x, h=1e-6):
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h
        cols.append((fun(x + e) - fun(x - e)) / (2 * h))
    return np.column_stack(cols)


@pytest.mark.parametrize("k", range(12))
def test_kinematics_jacobian_by_finite_differences(k):
    x, w = STATES[k], RATES[k]
    F = ahrs.kinematics_jacobian(x, w)
    np.testing.assert_allclose(F, fd_jacobian(lambda z: ahrs.kinematics(z, w), x), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("k", range(12))
def test_input_matrix_is_the_rate_derivative(k):
    x, w = STATES[k], RATES[k]
    B = ahrs.input_matrix(x)
    np.testing.assert_allclose(B @ w, ahrs.kinematics(x, w), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(B, fd_jacobian(lambda v: ahrs.kinematics(x, v), w), rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("k", range(12))
def test_kinematics_matches_quaternion_integration(k):
    """Independent: rotate the attitude quaternion by the body rate (q' = q * [0, w]/2), read the Euler
    angles back, differentiate centrally."""
    x, w = STATES[k], RATES[k]
    h = 1e-5
    q = euler_to_quat(*x)
    ahead = quat_to_euler(quat_mul(q, rotvec_to_quat(w * h)))
    behind = quat_to_euler(quat_mul(q, rotvec_to_quat(-w * h)))
    rate = wrap_pi(ahead - behind) / (2 * h)
    np.testing.assert_allclose(ahrs.kinematics(x, w), rate, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("k", range(12))
def test_body_rate_inverts_the_kinematics(k):
    x, xd = STATES[k], RATES[k]
    np.testing.assert_allclose(ahrs.kinematics(x, ahrs.body_rate_from_euler_rates(x, xd)), xd, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("model", ahrs.MODELS)
@pytest.mark.parametrize("k", range(12))
def test_measurement_jacobian_by_finite_differences(model, k):
    x = STATES[k]
    H = ahrs.measurement_jacobian(model, x, G)
    np.testing.assert_allclose(H, fd_jacobian(lambda z: ahrs.measurement_model(model, z, G), x), rtol=1e-6, atol=1e-7)


REST_ATTITUDES = [(0, 0, 0), (30, 0, 0), (0, 30, 0), (-40, 20, 100), (10, -60, -170), (170, 5, 45), (-120, -45, 179.9)]


@pytest.mark.parametrize("deg", REST_ATTITUDES)
def test_device_at_rest_gives_zero_innovation(deg):
    """Specific force of a device at rest from the rotation matrix: f = R^T (-g_nav), g_nav = [0, 0, g]."""
    x = np.deg2rad(deg)
    f = euler_to_matrix(*x).T @ np.array([0.0, 0.0, -G])
    np.testing.assert_allclose(ahrs.measurement_model("vector", x, G)[:3], f, atol=1e-12)
    for model in ahrs.MODELS:
        y = ahrs.measurement_vector(model, f, x[2])
        nu = ahrs.innovation(model, y, ahrs.measurement_model(model, x, G))
        np.testing.assert_allclose(nu, 0.0, atol=1e-12)


def test_specific_force_signs_by_hand():
    # level: the accelerometer reads up, which is -z in FRD
    np.testing.assert_allclose(ahrs.specific_force_at_rest(np.zeros(3)), [0, 0, -G], atol=1e-15)
    # nose up 30 deg: gravity points back along -x body, the accelerometer reads +g sin(30) on x
    np.testing.assert_allclose(ahrs.specific_force_at_rest(np.deg2rad([0, 30, 0]))[0], G / 2, rtol=1e-14)
    # right side down 30 deg: gravity gains a +y body component, the accelerometer reads -g sin(30) on y
    np.testing.assert_allclose(ahrs.specific_force_at_rest(np.deg2rad([30, 0, 0]))[1], -G / 2, rtol=1e-14)
    # the paper's h (gravity in body axes) is the negative
    x = np.deg2rad([12, -7, 33])
    np.testing.assert_allclose(ahrs.gravity_body(x), -ahrs.specific_force_at_rest(x), rtol=1e-15)


def test_accel_roll_pitch_inverts_rest_model():
    for deg in REST_ATTITUDES:
        x = np.deg2rad(deg)
        roll, pitch = ahrs.accel_roll_pitch(ahrs.specific_force_at_rest(x) * 0.7)  # scale-free
        assert abs(wrap_pi(roll - x[0])) < 1e-12 and abs(pitch - x[1]) < 1e-12


def test_heading_residual_is_wrapped():
    y = np.array([0.0, 0.0, 179.0 * DEG])
    nu = ahrs.innovation("angles", y, np.array([0.0, 0.0, -179.0 * DEG]))
    assert nu[2] == pytest.approx(-2.0 * DEG, abs=1e-12)
    nu = ahrs.innovation(
        "vector",
        np.array([0, 0, -G, 179.0 * DEG]),
        ahrs.measurement_model("vector", np.array([0.0, 0.0, -179.0 * DEG])),
    )
    assert nu[3] == pytest.approx(-2.0 * DEG, abs=1e-12)
    # the roll residual of the angles model is an angle too (upside down: +-180 deg)
    nu = ahrs.innovation("angles", np.array([179.0 * DEG, 0, 0]), np.array([-179.0 * DEG, 0, 0]))
    assert nu[0] == pytest.approx(-2.0 * DEG, abs=1e-12)


def test_wrap_angle_range_and_agreement():
    a = np.concatenate([RNG.uniform(-50, 50, 200), [math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.0]])
    w = np.array([ahrs.wrap_angle(float(v)) for v in a])
    assert np.all(w > -math.pi) and np.all(w <= math.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert ahrs.wrap_angle(-math.pi) == math.pi
    np.testing.assert_allclose(w[:200], wrap_pi(a[:200]), atol=1e-12)


def test_pitch_guard_keeps_kinematics_finite():
    c, engaged = ahrs.guarded_cos(math.pi / 2)
    assert engaged and c == ahrs.COS_PITCH_MIN
    c, engaged = ahrs.guarded_cos(-math.pi / 2 - 1e-4)
    assert engaged and c == -ahrs.COS_PITCH_MIN
    assert ahrs.guarded_cos(0.3) == (math.cos(0.3), False)
    x = np.array([0.2, math.pi / 2, 0.1])
    w = np.array([0.1, 0.2, 0.3])
    for arr in (ahrs.kinematics(x, w), ahrs.kinematics_jacobian(x, w), ahrs.input_matrix(x)):
        assert np.all(np.isfinite(arr))
    # within the guard the formulas use the clamped cosine exactly
    st = math.sin(x[1])
    b = w[1] * math.sin(x[0]) + w[2] * math.cos(x[0])
    assert ahrs.kinematics(x, w)[2] == pytest.approx(b / ahrs.COS_PITCH_MIN, rel=1e-14)
    assert ahrs.kinematics(x, w)[0] == pytest.approx(w[0] + b * st / ahrs.COS_PITCH_MIN, rel=1e-14)


@pytest.mark.parametrize("deg", [(10, 100, 20), (-30, -120, 170), (0, 90, 0), (200, 10, -400)])
def test_normalize_euler_keeps_the_rotation(deg):
    x = np.deg2rad(deg)
    n = ahrs.normalize_euler(x)
    assert -math.pi / 2 <= n[1] <= math.pi / 2
    assert -math.pi < n[0] <= math.pi and -math.pi < n[2] <= math.pi
    np.testing.assert_allclose(euler_to_matrix(*n), euler_to_matrix(*x), atol=1e-12)


def test_unknown_model_is_refused_with_the_allowed_ones():
    with pytest.raises(ValueError, match="angles, vector"):
        ahrs.measurement_size("quaternion")
