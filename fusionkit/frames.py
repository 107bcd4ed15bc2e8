"""The canonical frames, and the conversions of recorded data into them.

Canonical frames: navigation frame NED (x north, y east, z down), body frame FRD (x forward, y right,
z down). An attitude is the quaternion (scalar first, Hamilton) that rotates body FRD vectors into NED,
as in :mod:`fusionkit.math.rotations`.

Recorded data comes in other frames: ENU navigation (KITTI, BROAD), FLU body (KITTI OXTS, ROS), a z-up
sensor frame (BROAD), or any axis labelling of a CSV. Every conversion here is a proper rotation, so it
applies alike to vectors (specific force, field) and to pseudo-vectors (angular rate).

For a body whose data frame ``S`` is related to FRD by ``v_frd = M v_s`` and a navigation frame ``N``
related to NED by ``v_ned = C v_n``, an attitude ``R_ns`` (S relative to N) becomes
``R_ned_frd = C R_ns M^T``; as quaternions ``q = q_C * q_ns * conj(q_M)``.
"""

from __future__ import annotations

import numpy as np

from . import units
from .math.rotations import (
    euler_to_quat,
    matrix_to_quat,
    quat_canonical,
    quat_conj,
    quat_mul,
    quat_to_euler,
    wrap_2pi,
    wrap_pi,
)

# v_ned = ENU_TO_NED @ v_enu: north = y_enu, east = x_enu, down = -z_enu. A proper rotation (180 deg
# about the horizontal axis halfway between north and east) that is its own inverse.
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
NED_TO_ENU = ENU_TO_NED.T

# v_frd = FLU_TO_FRD @ v_flu: 180 deg about x; also its own inverse.
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])
FRD_TO_FLU = FLU_TO_FRD.T

NAV_FRAMES = ("NED", "ENU")

# direction of a data axis labelled by a letter, expressed in FRD
_AXIS_LETTERS = {
    "F": (1.0, 0.0, 0.0),
    "B": (-1.0, 0.0, 0.0),
    "R": (0.0, 1.0, 0.0),
    "L": (0.0, -1.0, 0.0),
    "D": (0.0, 0.0, 1.0),
    "U": (0.0, 0.0, -1.0),
}


class FrameError(ValueError):
    """A frame name or matrix that does not describe a proper rotation into the canonical frames."""


def enu_to_ned(v):
    """ENU vectors (east, north, up) as NED vectors (north, east, down), shape (..., 3); same unit."""
    v = np.asarray(v, float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(v):
    """NED vectors as ENU vectors, shape (..., 3); the inverse of :func:`enu_to_ned` (and the same map)."""
    return enu_to_ned(v)


def flu_to_frd(v):
    """Body FLU vectors (forward, left, up) as body FRD vectors (forward, right, down), shape (..., 3)."""
    v = np.asarray(v, float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def frd_to_flu(v):
    """Body FRD vectors as FLU vectors; the inverse of :func:`flu_to_frd` (and the same map)."""
    return flu_to_frd(v)


def body_axes_to_frd(frame: str) -> np.ndarray:
    """The matrix ``M`` with ``v_frd = M v_data`` for a data frame named by its axes' directions.

    ``frame``: three letters, the direction of the data's x, y and z axes, each one of F(orward),
    B(ack), R(ight), L(eft), U(p), D(own): "FRD" (identity), "FLU", "RFU", "FLD" is refused (left-handed).
    Raises FrameError for an unknown letter, a repeated axis or a left-handed frame.
    """
    name = str(frame).strip().upper()
    if len(name) != 3 or any(c not in _AXIS_LETTERS for c in name):
        raise FrameError(
            f"body frame {frame!r}: give three letters from F, B, R, L, U, D naming the "
            "directions of the data's x, y, z axes (for example FRD, FLU, RFU), or a 3x3 matrix"
        )
    m = np.column_stack([_AXIS_LETTERS[c] for c in name])
    return check_rotation_matrix(m, f"body frame {frame!r}")


def check_rotation_matrix(m, what: str = "matrix") -> np.ndarray:
    """``m`` as a (3, 3) float array, if it is a proper rotation (orthonormal, det +1, to 1e-6); else FrameError."""
    try:
        a = np.asarray(m, float).reshape(3, 3)
    except (ValueError, TypeError):
        raise FrameError(f"{what}: expected 3x3 = 9 numbers (rows), got {m!r}") from None
    if not np.allclose(a @ a.T, np.eye(3), atol=1e-6):
        raise FrameError(f"{what}: {a.tolist()} is not orthonormal (rows must be unit and perpendicular)")
    if np.linalg.det(a) < 0:
        raise FrameError(
            f"{what}: {a.tolist()} is left-handed (determinant -1); a rotation is needed, since "
            "angular rates do not convert correctly through a reflection"
        )
    return a


def nav_to_ned_matrix(nav: str) -> np.ndarray:
    """The matrix ``C`` with ``v_ned = C v_nav`` for the navigation frame "NED" or "ENU"."""
    if nav == "NED":
        return np.eye(3)
    if nav == "ENU":
        return ENU_TO_NED.copy()
    raise FrameError(f"navigation frame {nav!r} is not one of {', '.join(NAV_FRAMES)}")


def rotate_vectors(m: np.ndarray, v, in_place: bool = False) -> np.ndarray:
    """``m @ v`` for each row of ``v`` (shape (n, 3)); NaN rows stay NaN.

    ``in_place``: ``v`` (a float64 array the caller owns and no longer needs) may be overwritten with the
    result, which is then ``v`` itself, where ``m`` is diagonal (FLU <-> FRD, z up <-> down): one array and
    one pass fewer, the same bits. Otherwise, or for any other ``m``, a new array as without it."""
    m = np.asarray(m, float)
    v = np.asarray(v, float)
    perm = _signed_permutation(m)
    if perm is not None and v.ndim == 2 and v.shape[1] == 3:
        return _permute_signs(perm, v, in_place)
    # einsum, not ``v @ m.T``: a (n, 3) x (3, 3) matmul goes to a threaded BLAS, which took 1.2 s for an hour of
    # 286 Hz samples on a loaded 2-core machine against 0.1 s here (the same products and sums)
    return np.einsum("ij,nj->ni", m, v)


def _signed_permutation(m: np.ndarray) -> tuple[tuple[int, float], ...] | None:
    """Per row of a 3 x 3 ``m``, (the column of its one nonzero entry, that entry +-1); None if ``m`` is not so."""
    if m.shape != (3, 3):
        return None
    out = []
    for row in m:
        nz = np.flatnonzero(row)
        if len(nz) != 1 or abs(row[nz[0]]) != 1.0:
            return None
        out.append((int(nz[0]), float(row[nz[0]])))
    return tuple(out) if sorted(j for j, _ in out) == [0, 1, 2] else None


def _permute_signs(perm: tuple[tuple[int, float], ...], v: np.ndarray, in_place: bool = False) -> np.ndarray:
    """:func:`rotate_vectors` by a signed permutation (the frame changes between ENU/NED, FLU/FRD, z up/down),
    with einsum's result bit for bit at a third of its time: einsum sums ``+0 + m_i0 v_0 + m_i1 v_1 + m_i2
    v_2``, so a -0 comes out +0, and a NaN or inf in one column makes the row's other columns NaN (0 * inf).
    (Only the sign bit of a NaN may differ, which no comparison, sanitize or log reader sees.)
    ``in_place``: see :func:`rotate_vectors` (a diagonal's signs are applied to ``v`` itself: each element is
    read before it is written, and a sign change keeps an element finite or not, so the NaN rows below are
    found the same in ``v`` after it)."""
    if tuple(j for j, _ in perm) == (0, 1, 2) and v.flags.c_contiguous and v.shape[0] <= _PATTERN_ROWS:
        # a diagonal (FLU <-> FRD, z up <-> down): one pass over the flat rows with a sign per element, not
        # three strided column passes (about 3 times faster on (n, 3) rows)
        flat = v.reshape(-1)
        signs = _sign_pattern(tuple(s for _, s in perm), v.shape[0])
        if in_place and v.flags.writeable and v.dtype == np.float64:
            out = v
            np.multiply(flat, signs, out=flat)
        else:
            out = np.multiply(flat, signs).reshape(v.shape)
    else:
        out = np.empty(v.shape)
        for i, (j, sign) in enumerate(perm):
            np.multiply(v[:, j], sign, out=out[:, i])
    out += 0.0
    # a finite sum has no NaN or inf among its terms (one pass, no mask of the rows); only otherwise find them
    with np.errstate(over="ignore", invalid="ignore"):  # inf, or huge values summed to inf: the mask below decides
        total = out.sum()
    if not np.isfinite(total) and not (finite := np.isfinite(v)).all():
        bad = ~finite
        for i, (j, _) in enumerate(perm):
            others = bad[:, [k for k in range(3) if k != j]].any(axis=1)
            out[others, i] = np.nan
    return out


_PATTERN: dict[tuple[float, ...], np.ndarray] = {}
_PATTERN_ROWS = 1 << 18  # a block's rows (block_rows is 1 << 17 by default); longer arrays take the column passes


def _sign_pattern(signs: tuple[float, ...], n: int) -> np.ndarray:
    """``signs`` repeated for ``n`` rows, flat (read-only); the longest asked for is kept per sign triple."""
    kept = _PATTERN.get(signs)
    if kept is None or kept.shape[0] < 3 * n:
        kept = np.tile(np.asarray(signs, float), n)
        kept.flags.writeable = False
        _PATTERN[signs] = kept
    return kept[: 3 * n]


_NATIVE_MIN_ROWS = 64  # fewer rows: numpy (a C call's fixed cost is then most of it)


def _native():
    """:mod:`fusionkit.native.frames` when the C core is built, else None: the numpy code below, which gives
    the same bits (tests/core/test_frames_c.py), only slower on long arrays."""
    from . import native

    if native.unavailable_reason():
        return None
    from .native import frames as native_frames

    return native_frames


def convert_attitude(q, nav_to_ned: np.ndarray, data_to_frd: np.ndarray) -> np.ndarray:
    """An attitude of a data frame relative to a navigation frame, as body FRD relative to NED.

    q: shape (..., 4), scalar first, rotating data-frame vectors into the navigation frame.
    nav_to_ned: ``C`` with ``v_ned = C v_nav``; data_to_frd: ``M`` with ``v_frd = M v_data``.
    Returns ``q_C * q * conj(q_M)`` with a non-negative scalar part; NaN rows stay NaN. Rows (n, 4) of
    at least 64 go through the C core where it is built (the same products in the same order).
    """
    q_c = matrix_to_quat(check_rotation_matrix(nav_to_ned, "navigation-frame matrix"))
    q_m = matrix_to_quat(check_rotation_matrix(data_to_frd, "body-frame matrix"))
    q = np.asarray(q, float)
    if q.ndim == 2 and q.shape[0] >= _NATIVE_MIN_ROWS and q.shape[1] == 4 and (c := _native()) is not None:
        return c.convert_attitude(q, q_c, quat_conj(q_m))
    return quat_canonical(quat_mul(quat_mul(q_c, q), quat_conj(q_m)))


def enu_flu_to_ned_frd(q_enu_flu) -> np.ndarray:
    """Attitude of a FLU body relative to ENU, as FRD relative to NED; quaternions scalar first, (..., 4)."""
    return convert_attitude(q_enu_flu, ENU_TO_NED, FLU_TO_FRD)


def enu_yaw_to_ned_heading(yaw):
    """ENU yaw (0 = east, counter-clockwise positive, rad) as NED heading (0 = north, clockwise), in (-pi, pi]."""
    return wrap_pi(np.pi / 2 - np.asarray(yaw, float))


def ned_heading_to_enu_yaw(heading):
    """NED heading (rad, from north clockwise) as ENU yaw (from east counter-clockwise), in (-pi, pi]."""
    return wrap_pi(np.pi / 2 - np.asarray(heading, float))


def kitti_attitude(roll, pitch, yaw) -> np.ndarray:
    """KITTI OXTS roll, pitch, yaw (rad) as the quaternion of body FRD relative to NED, shape (..., 4).

    OXTS angles are ZYX Euler angles of the FLU body relative to ENU: ``R_enu_flu = Rz(yaw) Ry(pitch)
    Rx(roll)`` (roll positive left side up, pitch positive front down, yaw 0 = east counter-clockwise),
    as in the KITTI devkit's pose computation. In NED/FRD this is roll, -pitch, pi/2 - yaw.
    """
    return enu_flu_to_ned_frd(euler_to_quat(roll, pitch, yaw))


def course_from_velocity(vn, ve):
    """Course over ground, rad, from north clockwise, in [0, 2 pi), of NED velocity components (m/s)."""
    return wrap_2pi(np.arctan2(np.asarray(ve, float), np.asarray(vn, float)))


def attitude_values(q) -> np.ndarray:
    """Rows of the ATTITUDE record type (roll, pitch, heading, qw, qx, qy, qz) of NED/FRD quaternions (n, 4).

    The quaternion is normalised and given a non-negative scalar part; rows with a NaN stay all NaN.
    At least 64 rows go through the C core where it is built: one pass per row, scipy's Euler angles
    computed as its compiled backend computes them (the same bits).
    """
    q = np.asarray(q, float).reshape(-1, 4)
    if q.shape[0] >= _NATIVE_MIN_ROWS and (c := _native()) is not None:
        return c.attitude_values(q)
    finite = np.isfinite(q)
    every = bool(finite.all())  # over the whole array first: much faster than row by row
    ok = np.ones(q.shape[0], bool) if every else np.all(finite, axis=1)
    out = np.empty((q.shape[0], 7)) if every else np.full((q.shape[0], 7), np.nan)
    if every or ok.any():
        qok = q if every else q[ok]  # a whole block without occlusion: no masked copies
        qn = quat_canonical(qok / np.linalg.norm(qok, axis=1, keepdims=True))
        if every:
            out[:, :3] = quat_to_euler(qn)
            out[:, 3:] = qn
        else:
            out[ok, :3] = quat_to_euler(qn)
            out[ok, 3:] = qn
    return out


def to_canonical(values, unit: str, canonical: str, what: str) -> np.ndarray:
    """``values`` given in ``unit`` converted to ``canonical`` (see :mod:`fusionkit.units`).

    ``what`` names the data (file and stream) for the error: a UnitError names it, the unit and the
    allowed units.
    """
    try:
        f = units.factor(unit, canonical)
    except units.UnitError as e:
        raise units.UnitError(f"{what}: {e}") from None
    return np.asarray(values, float) * f
