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
    np.testing.assert_allclose(r.quat_to_matrix(r.quat_mul(q1, q2)),
                               r.quat_to_matrix(q1) @ r.quat_to_matrix(q2), atol=1e-12)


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
