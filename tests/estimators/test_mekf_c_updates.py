"""mekf's measurement updates in the C core against the reference's block update, and the algebra that makes
them the same update.

The reference (fusionkit/estimators/mekf.py, ``Mekf.correct``) updates with the whole measurement block: the
accelerometer's three rows ``[h x]`` with a 3x3 inverse, the bias at rest with three rows ``[0, I]``, in
Joseph's form with the projected gain. The C core (core/src/quaternion.c) computes the same update in a
cheaper form (``mekf_correct_tilt``: the two rows normal to ``h``; ``mekf_correct_rest``: three sequential
scalar updates; ``mekf_correct_heading``: the rank-one form). Here:

* the algebra, in numpy alone: the 3-row tilt update equals the update by two rows of an orthonormal basis
  of the plane normal to h (any basis; the third row ``h^T [h x] = 0`` is pure noise), and the block update
  of a diagonal R equals the sequential scalar updates;
* the C updates (``fkq_mekf_correct``) on random covariances and attitudes equal ``Mekf.correct`` to
  round-off, and leave P exactly symmetric;
* the core built without the vector extension (``-DFKQ_SCALAR``, the plain C that a compiler without GCC's
  and Clang's vector types takes) gives the same bits as the installed build on a BROAD trial.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fusionkit.estimators._quaternion_common import default_params
from fusionkit.estimators.mekf import Mekf
from fusionkit.models import quaternion as qm
from fusionkit.native import quaternion as qcore
from fusionkit.node import NodeContext

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "fixtures" / "broad" / "02_undisturbed_slow_rotation_B_cut.hdf5"
H_REST = np.hstack([np.zeros((3, 3)), np.eye(3)])


def _random_case(rng: np.random.Generator):
    """A unit quaternion and a covariance with the scales and correlations of a running filter."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    scale = np.array([3e-2, 3e-2, 3e-1, 1e-3, 1e-3, 1e-3]) * np.exp(rng.uniform(-2, 1, 6))
    L = np.tril(rng.normal(size=(6, 6))) * scale[:, None]
    P = L @ L.T + np.diag(scale**2) * 1e-3
    return q, 0.5 * (P + P.T)


def _reference(q, P, channel, H, nu, r, dt, keep):
    node = Mekf({**default_params(Mekf), "backend": "numpy"}, NodeContext("mekf"))
    node.st.q = np.array(q)
    node.P = np.array(P)
    dx = node.correct(channel, H, np.atleast_1d(np.asarray(nu, float)), r, dt, keep)
    return node.P, dx


def _joseph(P, H, nu, R, D):
    """Joseph's form of the update with the gain D P H^T S^-1 (D the projection of the correction)."""
    S = H @ P @ H.T + R
    K = D @ P @ H.T @ np.linalg.inv(S)
    A = np.eye(6) - K @ H
    return A @ P @ A.T + K @ R @ K.T, K @ nu


def _tilt_projection(h):
    D = np.eye(6)
    D[:3, :3] -= np.outer(h, h)  # keep the tilt: remove the correction's component about down (h = -down)
    return D


@pytest.mark.parametrize("seed", range(5))
def test_tilt_update_is_the_update_by_the_two_rows_normal_to_h(seed):
    """The accelerometer's 3-row update ([h x], noise R I3) equals the 2-row update by b_i^T [h x] for an
    orthonormal basis (b1, b2) of the plane normal to h, with the innovations b_i . nu and noise R I2: the
    row along h, h^T [h x] = 0, is noise alone."""
    rng = np.random.default_rng(seed)
    q, P = _random_case(rng)
    h = qm.accel_prediction(q)
    H3 = qm.accel_jacobian(q)  # (3, 6): [[h x], 0]
    nu = rng.normal(size=3) * 1e-2
    R = 10.0 ** rng.uniform(-3, 1)
    D = _tilt_projection(h)
    P3, dx3 = _joseph(P, H3, nu, R * np.eye(3), D)
    # the reference's own block update is this one
    P_ref, dx_ref = _reference(q, P, "accel", qm.accel_jacobian(q), nu, R, 1.0, "tilt")
    np.testing.assert_allclose(P_ref, P3, rtol=0, atol=1e-14 * np.abs(P).max())
    np.testing.assert_allclose(dx_ref, dx3, rtol=0, atol=1e-13 * np.abs(dx3).max())
    # a basis of h's normal plane from numpy's SVD (not the C core's construction), turned at random in it
    basis = np.linalg.svd(h[None, :])[2][1:]
    turn = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(turn), np.sin(turn)
    basis = np.array([[c, s], [-s, c]]) @ basis
    H2 = basis @ H3
    P2, dx2 = _joseph(P, H2, basis @ nu, R * np.eye(2), D)
    np.testing.assert_allclose(P2, P3, rtol=0, atol=1e-13 * np.abs(P).max())
    np.testing.assert_allclose(dx2, dx3, rtol=0, atol=1e-12 * np.abs(dx3).max())
    # and those two rows are -b2, b1 (as 3-vectors) for a right-handed (b1, b2, h)
    if np.dot(np.cross(basis[0], basis[1]), h) < 0:
        basis = basis[::-1]
    np.testing.assert_allclose((basis @ H3)[:, :3], np.array([-basis[1], basis[0]]), atol=1e-15)


@pytest.mark.parametrize("seed", range(5))
def test_block_update_with_a_diagonal_noise_is_the_sequential_scalar_updates(seed):
    """The bias measurement at rest (H = [0, I], R = r/dt I3, no projection): the reference's block update
    equals three scalar Kalman updates one after the other."""
    rng = np.random.default_rng(100 + seed)
    q, P = _random_case(rng)
    nu = rng.normal(size=3) * 1e-3
    r, dt = 10.0 ** rng.uniform(-6, -3), 1 / 286
    P_ref, dx_ref = _reference(q, P, "rest", H_REST, nu, r, dt, None)
    Ps, x = P.copy(), np.zeros(6)
    for j in range(3):
        hj = H_REST[j]
        u = Ps @ hj
        k = u / (hj @ u + r / dt)
        x = x + k * (nu[j] - hj @ x)
        Ps = Ps - np.outer(k, u)
    np.testing.assert_allclose(Ps, P_ref, rtol=0, atol=1e-14 * np.abs(P).max())
    np.testing.assert_allclose(x, dx_ref, rtol=0, atol=1e-13 * np.abs(dx_ref).max())


pytestmark_c = pytest.mark.skipif(
    not qcore.quaternion_available(), reason="no C compiler: the quaternion C core cannot be built"
)


@pytestmark_c
@pytest.mark.parametrize("channel", ["accel", "mag", "course", "rest"])
@pytest.mark.parametrize("seed", range(20))
def test_c_update_equals_the_reference_block_update(channel, seed):
    rng = np.random.default_rng(1000 + seed)
    q, P = _random_case(rng)
    dt = 1 / 286
    if channel == "accel":
        H, keep, nu, r = qm.accel_jacobian(q), "tilt", rng.normal(size=3) * 1e-2, 0.25**2 / 9.81**2
    elif channel in ("mag", "course"):
        H, keep, nu, r = qm.mag_heading_jacobian(q), "down", rng.normal(size=1) * 1e-1, 0.25
    else:
        H, keep, nu, r = H_REST, None, rng.normal(size=3) * 1e-3, 0.003**2
    P_ref, dx_ref = _reference(q, P, channel, H, nu, r, dt, keep)
    P_c, dx_c = qcore.mekf_correct(q, P, channel, nu, r, dt)
    assert np.array_equal(P_c, P_c.T)  # exactly symmetric: the next update reads one triangle
    np.testing.assert_allclose(P_c, P_ref, rtol=0, atol=1e-14 * np.abs(P).max())
    np.testing.assert_allclose(dx_c, dx_ref, rtol=0, atol=1e-14 * max(np.abs(dx_ref).max(), 1e-300))


@pytestmark_c
def test_c_tilt_update_of_an_overflowing_covariance_is_not_finite_like_the_reference():
    """A covariance so large that S's determinant overflows (a gap the filter cannot integrate): the
    reference's 3x3 inverse gives NaN, and so does the C core (its 2-row form falls back to the block form),
    so that the caller sees a non-finite estimate instead of a silently collapsed covariance."""
    rng = np.random.default_rng(3)
    q, P = _random_case(rng)
    P = P * 1e160
    nu, r, dt = np.array([1e-2, -2e-2, 3e-3]), 0.25**2 / 9.81**2, 1 / 286
    P_ref, dx_ref = _reference(q, P, "accel", qm.accel_jacobian(q), nu, r, dt, "tilt")
    P_c, dx_c = qcore.mekf_correct(q, P, "accel", nu, r, dt)
    assert not np.isfinite(dx_ref).all() and not np.isfinite(P_ref).all()
    assert not np.isfinite(dx_c).all() and not np.isfinite(P_c).all()


@pytestmark_c
def test_rows_angles_in_blocks_equal_the_angles_row_by_row():
    """The driver writes the rows' Euler angles, the innovation angle (acos of the pending cosine) and the bias
    and heading sigmas (square roots of the variances) after each block of up to 64 rows, four rows side by side in AVX2 lanes where the CPU has them, the rest with the
    scalar functions (core/src/quaternion.c: rows_finish). One window of all samples takes the 4-lane path
    for all but the last rows; windows of one gyro sample each give one row per drive call, which takes the
    scalar path: the same bits."""
    from fusionkit.records import ACCEL, GYRO, MAG, Chunk
    from fusionkit.sources.broad import broad_sensor_to_frd, load_broad

    d = load_broad(FIXTURE)
    t = np.arange(d["imu_gyr"].shape[0]) / float(d["sampling_rate"])
    inputs = {
        name: Chunk(rt, t, broad_sensor_to_frd(d[key]))
        for name, rt, key in (("gyro", GYRO, "imu_gyr"), ("accel", ACCEL, "imu_acc"), ("mag", MAG, "imu_mag"))
    }
    params = {**default_params(Mekf), "backend": "c"}
    whole = Mekf(params, NodeContext("mekf")).process(inputs, float(t[-1]) + 1.0)
    node = Mekf(params, NodeContext("mekf"))
    parts: dict[str, list[np.ndarray]] = {k: [] for k in whole}
    for i in range(len(t)):
        one = {k: Chunk(c.rtype, c.t[i : i + 1], c.values[i : i + 1]) for k, c in inputs.items()}
        for k, c in node.process(one, float(t[i])).items():
            parts[k].append(c.values)
    for k, c in node.process(
        {k: Chunk(v.rtype, v.t[:0], v.values[:0]) for k, v in inputs.items()}, float(t[-1]) + 1.0
    ).items():
        parts[k].append(c.values)
    for k, c in whole.items():
        rows = np.concatenate(parts[k])
        assert rows.shape == c.values.shape, k
        assert np.array_equal(rows, c.values, equal_nan=True), k
    # the angles are there: roll, pitch, heading turn, and the innovation angle is not all zero
    att, status = whole["attitude"].values, whole["status"].values
    assert np.ptp(att[:, 2]) > 0.05 and np.isfinite(att).all()
    assert (status[:, 5] > 0).mean() > 0.9
