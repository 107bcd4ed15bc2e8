"""Frame and unit conversions: basis vectors, a device at rest, known rotations, and the defining identity."""

import numpy as np
import pytest

from fusionkit import frames
from fusionkit.math.rotations import euler_to_quat, quat_rotate, quat_to_euler, quat_to_matrix, wrap_pi
from fusionkit.units import UnitError

G = 9.80665
RNG = np.random.default_rng(3)


def random_quats(n):
    q = RNG.standard_normal((n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_enu_to_ned_basis_vectors():
    east, north, up = np.eye(3)
    np.testing.assert_array_equal(frames.enu_to_ned(east), [0, 1, 0])
    np.testing.assert_array_equal(frames.enu_to_ned(north), [1, 0, 0])
    np.testing.assert_array_equal(frames.enu_to_ned(up), [0, 0, -1])
    v = RNG.standard_normal((5, 3))
    np.testing.assert_array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_array_equal(frames.enu_to_ned(v), v @ frames.ENU_TO_NED.T)
    assert np.linalg.det(frames.ENU_TO_NED) == pytest.approx(1.0)


def test_flu_to_frd_basis_vectors_and_gravity_at_rest():
    forward, left, up = np.eye(3)
    np.testing.assert_array_equal(frames.flu_to_frd(forward), [1, 0, 0])
    np.testing.assert_array_equal(frames.flu_to_frd(left), [0, -1, 0])
    np.testing.assert_array_equal(frames.flu_to_frd(up), [0, 0, -1])
    # an accelerometer at rest, level, reads the reaction to gravity: up in FLU, so -z in FRD
    np.testing.assert_allclose(frames.flu_to_frd([0.0, 0.0, G]), [0.0, 0.0, -G])
    v = RNG.standard_normal((4, 3))
    np.testing.assert_array_equal(frames.frd_to_flu(frames.flu_to_frd(v)), v)


@pytest.mark.parametrize(
    "name, data_axis_dirs",
    [
        ("FRD", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]),
        ("FLU", [[1, 0, 0], [0, -1, 0], [0, 0, -1]]),
        ("RFU", [[0, 1, 0], [1, 0, 0], [0, 0, -1]]),  # x right, y forward, z up
        ("LBU", [[0, -1, 0], [-1, 0, 0], [0, 0, -1]]),
    ],
)
def test_body_axes_to_frd(name, data_axis_dirs):
    m = frames.body_axes_to_frd(name)
    for i, expected in enumerate(data_axis_dirs):
        np.testing.assert_array_equal(m @ np.eye(3)[i], expected)


@pytest.mark.parametrize(
    "bad, words", [("FLD", "left-handed"), ("FFD", "orthonormal"), ("XYZ", "three letters"), ("FR", "three letters")]
)
def test_body_axes_refused(bad, words):
    with pytest.raises(frames.FrameError, match=words):
        frames.body_axes_to_frd(bad)


def test_check_rotation_matrix_refuses_reflection_and_wrong_size():
    with pytest.raises(frames.FrameError, match="left-handed"):
        frames.check_rotation_matrix(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(frames.FrameError, match="9 numbers"):
        frames.check_rotation_matrix([1.0, 0.0])
    with pytest.raises(frames.FrameError, match="ECEF"):
        frames.nav_to_ned_matrix("ECEF")


def test_convert_attitude_defining_identity():
    """R_ned_frd (M v) == C (R_nav_data v) for any data-frame vector v: the converted attitude maps the same vector."""
    q = random_quats(20)
    v = RNG.standard_normal((20, 3))
    for body in ("FLU", "RFU", "FRD"):
        m = frames.body_axes_to_frd(body)
        q_ned = frames.convert_attitude(q, frames.ENU_TO_NED, m)
        lhs = quat_rotate(q_ned, v @ m.T)
        rhs = quat_rotate(q, v) @ frames.ENU_TO_NED.T
        np.testing.assert_allclose(lhs, rhs, atol=1e-12)
        assert np.all(q_ned[:, 0] >= 0)


def test_enu_flu_attitude_at_rest_and_known_yaw():
    # FLU body level, forward pointing north: ENU yaw +90 deg; in NED this is the identity
    q = frames.enu_flu_to_ned_frd(euler_to_quat(0.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(q, [1, 0, 0, 0], atol=1e-12)
    # forward pointing east (ENU yaw 0): NED heading +90 deg, level
    rpy = quat_to_euler(frames.enu_flu_to_ned_frd(euler_to_quat(0.0, 0.0, 0.0)))
    np.testing.assert_allclose(rpy, [0, 0, np.pi / 2], atol=1e-12)
    # level at rest, gravity's reaction (NED up) seen in the body is [0, 0, -g] for any heading
    for yaw in (-2.0, 0.3, 3.0):
        r = quat_to_matrix(frames.enu_flu_to_ned_frd(euler_to_quat(0.0, 0.0, yaw)))
        np.testing.assert_allclose(r.T @ [0, 0, -G], [0, 0, -G], atol=1e-12)


@pytest.mark.parametrize(
    "yaw, heading",
    [
        (0.0, np.pi / 2),
        (np.pi / 2, 0.0),
        (np.pi, -np.pi / 2),
        (-np.pi / 2, np.pi),
        (np.pi / 4, np.pi / 4),
        (-3 * np.pi / 4, -3 * np.pi / 4),
    ],
)
def test_enu_yaw_to_ned_heading(yaw, heading):
    # e.g. ENU yaw -135 deg (south-west) is heading 225 deg, wrapped to -135 deg
    assert frames.enu_yaw_to_ned_heading(yaw) == pytest.approx(wrap_pi(heading), abs=1e-12)
    assert frames.ned_heading_to_enu_yaw(frames.enu_yaw_to_ned_heading(yaw)) == pytest.approx(wrap_pi(yaw), abs=1e-12)


def test_kitti_attitude_matches_the_ned_euler_angles():
    roll, pitch, yaw = RNG.uniform(-0.5, 0.5, 30), RNG.uniform(-0.5, 0.5, 30), RNG.uniform(-np.pi, np.pi, 30)
    rpy = quat_to_euler(frames.kitti_attitude(roll, pitch, yaw))
    np.testing.assert_allclose(rpy[:, 0], roll, atol=1e-12)
    np.testing.assert_allclose(rpy[:, 1], -pitch, atol=1e-12)  # OXTS pitch is positive front down
    np.testing.assert_allclose(wrap_pi(rpy[:, 2] - frames.enu_yaw_to_ned_heading(yaw)), 0, atol=1e-12)


def test_kitti_attitude_sign_conventions_of_dataformat():
    # "pitch positive = front down": the body's forward axis then has a positive NED down component
    r = quat_to_matrix(frames.kitti_attitude(0.0, 0.2, 0.0))
    assert (r @ [1, 0, 0])[2] == pytest.approx(np.sin(0.2))
    # "roll positive = left side up": the body's right axis points down
    r = quat_to_matrix(frames.kitti_attitude(0.2, 0.0, 0.0))
    assert (r @ [0, 1, 0])[2] == pytest.approx(np.sin(0.2))


@pytest.mark.parametrize(
    "vn, ve, course", [(1, 0, 0), (0, 1, np.pi / 2), (-1, 0, np.pi), (0, -1, 1.5 * np.pi), (1, -1e-9, 2 * np.pi - 1e-9)]
)
def test_course_from_velocity(vn, ve, course):
    c = frames.course_from_velocity(vn, ve)
    assert 0 <= c < 2 * np.pi
    assert c == pytest.approx(course, abs=1e-9)


def test_attitude_values_keeps_nan_rows_and_normalises():
    q = np.array([[2.0, 0, 0, 0], [np.nan] * 4, [-np.cos(0.5), 0, 0, -np.sin(0.5)]])
    v = frames.attitude_values(q)
    np.testing.assert_allclose(v[0], [0, 0, 0, 1, 0, 0, 0])
    assert np.isnan(v[1]).all()
    np.testing.assert_allclose(v[2, 3:], [np.cos(0.5), 0, 0, np.sin(0.5)])  # sign made scalar-positive
    assert v[2, 2] == pytest.approx(1.0)  # heading 2 * 0.5 rad


def test_to_canonical_units_and_error_message():
    np.testing.assert_allclose(frames.to_canonical([180.0], "deg/s", "rad/s", "x"), [np.pi])
    np.testing.assert_allclose(frames.to_canonical([1.0], "g", "m/s^2", "x"), [G])
    np.testing.assert_allclose(frames.to_canonical([0.5], "gauss", "uT", "x"), [50.0])
    with pytest.raises(UnitError, match=r"data.csv, column gx.*'furlong'.*deg/s"):
        frames.to_canonical([1.0], "furlong", "rad/s", "data.csv, column gx")
    with pytest.raises(UnitError, match=r"'g' is a m/s\^2 unit"):
        frames.to_canonical([1.0], "g", "rad/s", "data.csv")


@pytest.mark.parametrize(
    "m",
    [frames.FLU_TO_FRD, frames.ENU_TO_NED, np.eye(3), -np.eye(3), [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]],
    ids=["flu_frd", "enu_ned", "identity", "minus", "cycle"],
)
def test_rotate_vectors_by_a_signed_permutation_equals_einsum(m):
    """The fast path for the frame changes gives einsum's products and sums, -0 and NaN included, also when it
    overwrites its input (``in_place``: a diagonal's result is the input array itself) and when finite values
    sum to inf (the NaN rows are then looked for and none is found)."""
    rng = np.random.default_rng(7)
    specials = np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 1.0, -1.0, 5e-324, -5e-324, 1e308, -1e308])
    finite_specials = np.array([0.0, -0.0, 5e-324, 1e308, 1.7e308, -1e308])
    m = np.asarray(m, float)
    assert frames._signed_permutation(m) is not None
    diagonal = not (m - np.diag(np.diag(m))).any()
    for k in range(60):
        v = rng.normal(size=(300, 3))
        mask = rng.random(v.shape) < 0.3
        v[mask] = rng.choice(specials if k < 50 else finite_specials, size=int(mask.sum()))
        want = np.einsum("ij,nj->ni", m, v)
        for in_place in (False, True):
            arg = v.copy()
            got = frames.rotate_vectors(m, arg, in_place=in_place)
            same_bits = got.view(np.int64) == want.view(np.int64)
            assert (same_bits | (np.isnan(got) & np.isnan(want))).all()
            assert (got is arg) == (in_place and diagonal)
            if got is not arg:
                assert (arg.view(np.int64) == v.view(np.int64)).all()  # the input left as it was


def test_rotate_vectors_general_matrix_unchanged():
    m = frames.check_rotation_matrix(
        np.array([[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]]), "m"
    )  # not a permutation: einsum
    assert frames._signed_permutation(m) is None
    v = np.random.default_rng(1).normal(size=(10, 3))
    np.testing.assert_array_equal(frames.rotate_vectors(m, v), np.einsum("ij,nj->ni", m, v))
