"""Rotations: quaternions (scalar first, Hamilton), ZYX Euler angles and rotation matrices.

Convention: an attitude ``q`` (or matrix ``R``) rotates body-frame vectors into the navigation frame,
``v_nav = R v_body = q * v_body * conj(q)``. Euler angles are ZYX (heading psi, then pitch theta, then
roll phi): ``R = Rz(psi) Ry(theta) Rx(phi)``. All functions accept a single rotation or a stack along the
first axis.
"""

from __future__ import annotations

import numpy as np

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
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], axis=-1)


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


def quat_rotate(q, v):
    """v rotated by q (body -> navigation for an attitude), shape (..., 3)."""
    return np.einsum("...ij,...j->...i", quat_to_matrix(q), np.asarray(v, float))


def quat_to_matrix(q):
    """Rotation matrix of a unit quaternion, shape (..., 3, 3)."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(R):
    """Unit quaternion (scalar >= 0) of a rotation matrix, shape (..., 4); Shepperd's stable branch choice."""
    R = np.asarray(R, float)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    tr = np.trace(flat, axis1=1, axis2=2)
    diag = np.stack([tr, flat[:, 0, 0], flat[:, 1, 1], flat[:, 2, 2]], -1)
    k = np.argmax(diag, axis=1)
    for i, (m, kk) in enumerate(zip(flat, k)):
        if kk == 0:
            s = 2.0 * np.sqrt(1.0 + tr[i])
            q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif kk == 1:
            s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif kk == 2:
            s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        out[i] = q
    out = quat_canonical(quat_normalize(out))
    return out.reshape(R.shape[:-2] + (4,))


def euler_to_quat(roll, pitch, heading):
    """Quaternion of ZYX Euler angles (rad), shape (..., 4)."""
    hr, hp, hy = (0.5 * np.asarray(a, float) for a in (roll, pitch, heading))
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    return np.stack([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ], axis=-1)


def quat_to_euler(q):
    """ZYX Euler angles (roll, pitch, heading) of a quaternion, rad, shape (..., 3); heading in (-pi, pi]."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - x * z), -1.0, 1.0))
    heading = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, wrap_pi(heading)], axis=-1)


def euler_to_matrix(roll, pitch, heading):
    """Rz(heading) Ry(pitch) Rx(roll), body -> navigation, shape (..., 3, 3)."""
    return quat_to_matrix(euler_to_quat(roll, pitch, heading))


def rotvec_to_quat(rv):
    """Quaternion of a rotation vector (axis times angle, rad), shape (..., 4); exact for small angles too."""
    rv = np.asarray(rv, float)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(x)/x written with np.sinc, which is exact at 0
    k = 0.5 * np.sinc(half / np.pi)
    return np.concatenate([np.cos(half), k * rv], axis=-1)


def quat_to_rotvec(q):
    """Rotation vector (rad) of a quaternion, shape (..., 3), angle in [0, pi]."""
    q = quat_canonical(quat_normalize(q))
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(s > 1e-12, angle / np.where(s > 0, s, 1.0), 2.0 / np.maximum(q[..., :1], 1e-300))
    return k * v


def quat_angle(q):
    """Rotation angle of q, rad, in [0, pi]."""
    q = quat_normalize(q)
    return 2.0 * np.arccos(np.clip(np.abs(q[..., 0]), 0.0, 1.0))


def skew(v):
    """The cross-product matrix [v]x, so that skew(a) @ b == cross(a, b)."""
    x, y, z = np.asarray(v, float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
