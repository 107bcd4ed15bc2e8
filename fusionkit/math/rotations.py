"""Rotations: quaternions (scalar first, Hamilton), ZYX Euler angles and rotation matrices.

Convention: an attitude ``q`` (or matrix ``R``) rotates body-frame vectors into the navigation frame,
``v_nav = R v_body = q * v_body * conj(q)``. Euler angles are ZYX (heading psi, then pitch theta, then
roll phi): ``R = Rz(psi) Ry(theta) Rx(phi)``. All functions accept a single rotation or a stack along the
first axis.

The conversions go through :class:`scipy.spatial.transform.Rotation` (one implementation, widely
tested), wrapped for this module's conventions: scalar-first quaternions, any leading shape, and NaN
rows (an occluded reference sample) passed through as NaN instead of refused. ``quat_mul`` and the other
few lines of quaternion algebra stay here, vectorised; the per-sample scalar helpers of the estimators'
hot loops are in :mod:`fusionkit.models.quaternion`.
"""

from __future__ import annotations

import warnings

import numpy as np
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from scipy.spatial.transform import Rotation


def _R():
    """scipy's Rotation, imported at the first conversion: a plugin listing loads no scipy (CLI start-up)."""
    from scipy.spatial.transform import Rotation

    return Rotation


TWO_PI = 2.0 * np.pi


def wrap_pi(angle):
    """Angle wrapped to (-pi, pi], rad."""
    a = np.asarray(angle, dtype=float)
    w = np.pi - np.mod(np.pi - a, TWO_PI)
    return float(w) if w.ndim == 0 else w


def wrap_2pi(angle):
    """Angle wrapped to [0, 2 pi), rad."""
    w = np.mod(np.asarray(angle, dtype=float), TWO_PI)
    return float(w) if w.ndim == 0 else w


def quat_mul(p, q):
    """Hamilton product p * q, shape (..., 4)."""
    p = np.asarray(p, float)
    q = np.asarray(q, float)
    # the components as contiguous arrays (three times faster than strided columns on a block of rows),
    # each sum written into its column: the same products and sums, in the same order, as a stack of them
    pw, px, py, pz = (np.ascontiguousarray(c) for c in np.moveaxis(p, -1, 0))
    qw, qx, qy, qz = (np.ascontiguousarray(c) for c in np.moveaxis(q, -1, 0))
    out = np.empty(np.broadcast_shapes(p.shape, q.shape))
    out[..., 0] = pw * qw - px * qx - py * qy - pz * qz
    out[..., 1] = pw * qx + px * qw + py * qz - pz * qy
    out[..., 2] = pw * qy - px * qz + py * qw + pz * qx
    out[..., 3] = pw * qz + px * qy - py * qx + pz * qw
    return out


def quat_conj(q):
    q = np.asarray(q, float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q):
    q = np.asarray(q, float)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quat_canonical(q):
    """The same rotation with a non-negative scalar part (q and -q are one rotation)."""
    q = np.asarray(q, float)
    return np.where(q[..., :1] < 0, -q, q)


def _rotations(q) -> tuple[Rotation, np.ndarray, tuple[int, ...]]:
    """(Rotation of the usable rows, mask of those rows, leading shape) of quaternions (..., 4)."""
    q = np.asarray(q, float)
    if q.shape[-1:] != (4,):
        raise ValueError(f"a quaternion has 4 components (w, x, y, z), not shape {q.shape}")
    flat = q.reshape(-1, 4)
    finite = np.isfinite(flat)
    nonzero = np.einsum("ij,ij->i", flat, flat) > 0
    ok = nonzero if finite.all() else finite.all(axis=1) & nonzero
    usable = flat if ok.all() else flat[ok]
    return _R().from_quat(usable[:, [1, 2, 3, 0]]), ok, q.shape[:-1]


def _filled(values: np.ndarray, ok: np.ndarray, lead: tuple[int, ...], tail: tuple[int, ...]) -> np.ndarray:
    if ok.all():  # no row to fill with NaN: ``values`` (a new array) is the result
        return values.reshape(lead + tail)
    out = np.full((ok.shape[0], *tail), np.nan)
    out[ok] = values
    return out.reshape(lead + tail)


def _xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return q[..., [3, 0, 1, 2]]


def quat_rotate(q, v):
    """v rotated by q (body -> navigation for an attitude), shape (..., 3)."""
    return np.einsum("...ij,...j->...i", quat_to_matrix(q), np.asarray(v, float))


def quat_to_matrix(q):
    """Rotation matrix of a quaternion (normalised first), shape (..., 3, 3)."""
    rot, ok, lead = _rotations(q)
    return _filled(rot.as_matrix(), ok, lead, (3, 3))


def matrix_to_quat(R):
    """Unit quaternion (scalar >= 0) of a rotation matrix, shape (..., 4)."""
    R = np.asarray(R, float)
    flat = R.reshape(-1, 3, 3)
    ok = np.isfinite(flat).all(axis=(1, 2))
    q = _xyzw_to_wxyz(_R().from_matrix(flat[ok]).as_quat()) if ok.any() else np.empty((0, 4))
    return quat_canonical(_filled(q, ok, R.shape[:-2], (4,)))


def _euler(roll, pitch, heading) -> tuple[Rotation, np.ndarray, tuple[int, ...]]:
    r, p, h = np.broadcast_arrays(*(np.asarray(a, float) for a in (roll, pitch, heading)))
    zyx = np.stack([h, p, r], axis=-1).reshape(-1, 3)
    ok = np.isfinite(zyx).all(axis=1)
    return _R().from_euler("ZYX", zyx[ok]), ok, r.shape


def euler_to_quat(roll, pitch, heading):
    """Quaternion of ZYX Euler angles (rad), shape (..., 4)."""
    rot, ok, lead = _euler(roll, pitch, heading)
    return _filled(_xyzw_to_wxyz(rot.as_quat()), ok, lead, (4,))


def quat_to_euler(q):
    """ZYX Euler angles (roll, pitch, heading) of a quaternion, rad, shape (..., 3); heading in (-pi, pi].

    At pitch +-90 deg (gimbal lock) roll and heading are not separable: the roll is then 0 and the
    heading takes the whole rotation about the vertical.
    """
    rot, ok, lead = _rotations(q)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Gimbal lock detected")
        hpr = rot.as_euler("ZYX")
    rph = hpr[:, ::-1].copy()
    rph[:, 2] = wrap_pi(rph[:, 2]) if len(rph) else rph[:, 2]
    return _filled(rph, ok, lead, (3,))


def euler_to_matrix(roll, pitch, heading):
    """Rz(heading) Ry(pitch) Rx(roll), body -> navigation, shape (..., 3, 3)."""
    rot, ok, lead = _euler(roll, pitch, heading)
    return _filled(rot.as_matrix(), ok, lead, (3, 3))


def rotvec_to_quat(rv):
    """Quaternion of a rotation vector (axis times angle, rad), shape (..., 4); exact for small angles too."""
    rv = np.asarray(rv, float)
    flat = rv.reshape(-1, 3)
    ok = np.isfinite(flat).all(axis=1)
    return _filled(_xyzw_to_wxyz(_R().from_rotvec(flat[ok]).as_quat()), ok, rv.shape[:-1], (4,))


def quat_to_rotvec(q):
    """Rotation vector (rad) of a quaternion, shape (..., 3), angle in [0, pi]."""
    rot, ok, lead = _rotations(q)
    return _filled(rot.as_rotvec(), ok, lead, (3,))


def quat_angle(q):
    """Rotation angle of q, rad, in [0, pi]."""
    rot, ok, lead = _rotations(q)
    return _filled(rot.magnitude(), ok, lead, ())


def skew(v):
    """The cross-product matrix [v]x, so that skew(a) @ b == cross(a, b)."""
    x, y, z = np.asarray(v, float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
