"""Rotations against scipy's independent implementation, and the conventions the project relies on."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusionkit.math import rotations as r

RNG = np.random.default_rng(7)
EULER = np.column_stack([RNG.uniform(-np.pi, np.pi, 50), RNG.uniform(-1.5, 1.5, 50), RNG.uniform(-np.pi, np.pi, 50)])


def test_euler_matrix_matches_scipy_zyx():
    R = r.euler_to_matrix(EULER[:, 0], EULER[:, 1], EULER[:, 2])
    ref = Rotation.from_euler("ZYX", EULER[:, ::-1]).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-12)


def test_quat_round_trips():
    q = r.euler_to_quat(EULER[:, 0], EULER[:, 1], EULER[:, 2])
    np.testing.assert_allclose(r.quat_to_euler(q), np.column_stack([EULER[:, :2], r.wrap_pi(EULER[:, 2])]), atol=1e-10)
    np.testing.assert_allclose(r.matrix_to_quat(r.quat_to_matrix(q)), r.quat_canonical(q), atol=1e-12)
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(r.quat_to_matrix(q), ref, atol=1e-12)


def test_quat_mul_composes_like_matrices():
    q1 = r.euler_to_quat(*EULER[:10].T)
    q2 = r.euler_to_quat(*EULER[10:20].T)
    np.testing.assert_allclose(
        r.quat_to_matrix(r.quat_mul(q1, q2)), r.quat_to_matrix(q1) @ r.quat_to_matrix(q2), atol=1e-12
    )


def test_rotvec_round_trip_and_small_angle():
    rv = RNG.normal(size=(20, 3))
    np.testing.assert_allclose(r.quat_to_matrix(r.rotvec_to_quat(rv)), Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    small = np.array([1e-9, -2e-9, 3e-9])
    np.testing.assert_allclose(r.quat_to_rotvec(r.rotvec_to_quat(small)), small, rtol=1e-9)


def test_heading_rotates_north_to_east():
    # a body heading 90 deg east: body x (forward) points east in NED
    v = r.quat_rotate(r.euler_to_quat(0.0, 0.0, np.pi / 2), [1.0, 0.0, 0.0])
    np.testing.assert_allclose(v, [0.0, 1.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("a,w", [(np.pi, np.pi), (-np.pi, np.pi), (3 * np.pi / 2, -np.pi / 2), (0.1, 0.1)])
def test_wrap_pi(a, w):
    assert r.wrap_pi(a) == pytest.approx(w)


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def test_euler_convention_against_elementary_rotations_written_out():
    # independent of scipy: R = Rz(heading) Ry(pitch) Rx(roll), body -> NED
    for roll, pitch, heading in EULER[:10]:
        np.testing.assert_allclose(
            r.euler_to_matrix(roll, pitch, heading), _rz(heading) @ _ry(pitch) @ _rx(roll), atol=1e-12
        )


def test_the_hand_written_algebra_matches_scipy():
    q1 = r.quat_normalize(RNG.normal(size=(30, 4)))
    q2 = r.quat_normalize(RNG.normal(size=(30, 4)))
    s1, s2 = Rotation.from_quat(q1[:, [1, 2, 3, 0]]), Rotation.from_quat(q2[:, [1, 2, 3, 0]])
    np.testing.assert_allclose(r.quat_to_matrix(r.quat_mul(q1, q2)), (s1 * s2).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(r.quat_to_matrix(r.quat_conj(q1)), s1.inv().as_matrix(), atol=1e-12)
    v = RNG.normal(size=(30, 3))
    np.testing.assert_allclose(r.quat_rotate(q1, v), s1.apply(v), atol=1e-12)
    assert np.all(r.quat_canonical(-np.abs(q1))[:, 0] >= 0)


def test_the_per_sample_scalar_helpers_match_scipy():
    from fusionkit.models import quaternion as qm

    for q, rv in zip(r.quat_normalize(RNG.normal(size=(20, 4))), RNG.normal(size=(20, 3))):
        ref = Rotation.from_quat(q[[1, 2, 3, 0]])
        np.testing.assert_allclose(qm.quat_matrix(q), ref.as_matrix(), atol=1e-12)
        np.testing.assert_allclose(qm.quat_exp(rv)[[1, 2, 3, 0]], Rotation.from_rotvec(rv).as_quat(), atol=1e-12)
        p = qm.quat_exp(rv)
        np.testing.assert_allclose(
            r.quat_to_matrix(qm.quat_mul1(q, p)), (ref * Rotation.from_rotvec(rv)).as_matrix(), atol=1e-12
        )
    np.testing.assert_allclose(qm.quat_exp(np.array([1e-9, 0.0, 0.0])), [1.0, 5e-10, 0.0, 0.0], atol=1e-18)


def test_nan_rows_pass_through_as_nan():
    q = np.array([[np.nan, 0, 0, 0], [1.0, 0, 0, 0], [0.0, 0, 0, 0]])
    e = r.quat_to_euler(q)
    assert np.isnan(e[0]).all() and np.isnan(e[2]).all() and np.allclose(e[1], 0.0)
    assert np.isnan(r.quat_to_matrix(q)[0]).all() and np.isnan(r.quat_angle(q)[0])
    assert np.isnan(r.euler_to_quat([np.nan, 0.0], 0.0, 0.0)[0]).all()
    assert r.quat_to_euler(np.empty((0, 4))).shape == (0, 3)


def test_gimbal_lock_puts_the_vertical_rotation_into_the_heading():
    q = r.euler_to_quat(0.3, np.pi / 2, 0.1)
    roll, pitch, heading = r.quat_to_euler(q)
    assert roll == 0.0 and pitch == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(r.quat_to_matrix(r.euler_to_quat(roll, pitch, heading)), r.quat_to_matrix(q), atol=1e-7)
