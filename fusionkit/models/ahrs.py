"""The Euler-angle AHRS model: kinematics, measurement models and their Jacobians (pure functions).

Reference: docs/bplpo-math.md, section 1 (Keighobadi et al., ISA Transactions 2021,
section 2).

State ``x = [phi, theta, psi]`` (roll, pitch, heading; ZYX Euler angles of the body FRD frame relative to
NED, rad). Input ``omega = [w_x, w_y, w_z]``: the *true* body rate (rad/s, body FRD), that is the
measured rate minus the gyro bias (the paper writes ``omega + w + delta_w``: its ``delta_w`` is minus our
bias).

Kinematics (paper Eq. 4)::

    phi'   = w_x + (w_y sin phi + w_z cos phi) tan theta
    theta' = w_y cos phi - w_z sin phi
    psi'   = (w_y sin phi + w_z cos phi) / cos theta

Measurement models (``y`` is what the sensors give, ``h(x)`` its model):

* ``vector`` (4 outputs): ``y = [f_x, f_y, f_z, psi_aid]`` with ``f`` the accelerometer's *specific
  force* (m/s^2, body FRD; about ``[0, 0, -g]`` at rest, level) and ``psi_aid`` a heading aid (rad). The
  paper's ``h = [-g sin theta, g cos theta sin phi, g cos theta cos phi, psi]`` (Eq. 8, where the paper
  prints the 4th entry as "1") is the gravity vector in body axes; specific force at rest is its
  negative, so this module writes the model on specific force::

      h_vector(x) = [g sin theta, -g cos theta sin phi, -g cos theta cos phi, psi]

  i.e. the paper's first three entries negated. Raw accelerometer readings (specific force) go in as
  they are.
* ``angles`` (3 outputs): ``y = [phi_acc, theta_acc, psi_aid]``: roll and pitch computed from the specific force
  (:func:`accel_roll_pitch`), and the heading aid; ``h_angles(x) = x``, ``H = I``. This is the model
  the paper's three-entry ``R = diag(0.9, 0.9, 0.5) rad^2`` fits.

Residuals of angle rows (roll and heading in ``angles``, heading in ``vector``) are wrapped to
``(-pi, pi]`` (:func:`wrap_angle`) before they enter any gain.

The Euler model is singular at ``theta = +-pi/2``. Every function taking ``cos_min`` clamps
``|cos theta|`` to at least ``cos_min`` (keeping its sign), so that the kinematics and its Jacobian
stay finite (:func:`guarded_cos`); the estimators warn once when that happens.

All functions take and return plain floats / small numpy arrays and use only ``math`` for the scalar
work, so that a C99 port reproduces them operation for operation.
"""

from __future__ import annotations

import math

import numpy as np

from ..units import STANDARD_GRAVITY

MODELS = ("angles", "vector")
"""Measurement models: ``angles`` (3 rows: roll and pitch from the accelerometer, heading) and
``vector`` (4 rows: specific force along body x, y, z, heading)."""

COS_PITCH_MIN = 1e-2
"""Default floor of ``|cos theta|`` (pitch 89.43 deg): the kinematics' ``tan`` and ``1/cos`` stay finite."""

_TWO_PI = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """``a`` wrapped to ``(-pi, pi]``, rad.

    Uses the IEEE remainder (C99 ``remainder``), which is exact, then maps ``-pi`` to ``pi``.
    """
    w = math.remainder(a, _TWO_PI)
    return math.pi if w <= -math.pi else w


def guarded_cos(theta: float, cos_min: float = COS_PITCH_MIN) -> tuple[float, bool]:
    """``(c, engaged)``: ``cos theta`` with its magnitude clamped to at least ``cos_min``.

    The sign of ``cos theta`` is kept (``+`` at exactly zero); ``engaged`` tells whether the clamp acted.
    """
    c = math.cos(theta)
    if abs(c) >= cos_min:
        return c, False
    return (cos_min if c >= 0.0 else -cos_min), True


def normalize_euler(x: np.ndarray) -> np.ndarray:
    """The same attitude with ``theta`` in ``[-pi/2, pi/2]`` and ``phi``, ``psi`` in ``(-pi, pi]``, rad.

    An integration step can carry pitch past +-90 deg; ``(phi, theta, psi)`` and
    ``(phi + pi, pi - theta, psi + pi)`` are the same rotation, and the second is back in range.
    """
    phi, theta, psi = float(x[0]), float(x[1]), float(x[2])
    theta = wrap_angle(theta)
    if theta > 0.5 * math.pi:
        theta = math.pi - theta
        phi += math.pi
        psi += math.pi
    elif theta < -0.5 * math.pi:
        theta = -math.pi - theta
        phi += math.pi
        psi += math.pi
    return np.array([wrap_angle(phi), theta, wrap_angle(psi)])


# ----------------------------------------------------------------------------------------------
# kinematics
# ----------------------------------------------------------------------------------------------


def kinematics(x: np.ndarray, omega: np.ndarray, cos_min: float = COS_PITCH_MIN) -> np.ndarray:
    """Euler-angle rates ``x' = f(x, omega)`` (paper Eq. 4), rad/s.

    ``x``: ``[roll, pitch, heading]`` rad; ``omega``: true body rate (rad/s, FRD) = measured - bias.
    """
    sp, cp = math.sin(x[0]), math.cos(x[0])
    st = math.sin(x[1])
    ct, _ = guarded_cos(x[1], cos_min)
    wx, wy, wz = float(omega[0]), float(omega[1]), float(omega[2])
    b = wy * sp + wz * cp
    return np.array([wx + b * st / ct, wy * cp - wz * sp, b / ct])


def kinematics_jacobian(x: np.ndarray, omega: np.ndarray, cos_min: float = COS_PITCH_MIN) -> np.ndarray:
    """``F = d f / d x`` at ``(x, omega)``, 3 x 3, 1/s.

    With ``a = w_y cos phi - w_z sin phi`` and ``b = w_y sin phi + w_z cos phi``::

        F = [[a tan theta,   b / cos^2 theta,            0],
             [-b,            0,                          0],
             [a / cos theta, b sin theta / cos^2 theta,  0]]
    """
    sp, cp = math.sin(x[0]), math.cos(x[0])
    st = math.sin(x[1])
    ct, _ = guarded_cos(x[1], cos_min)
    wy, wz = float(omega[1]), float(omega[2])
    a = wy * cp - wz * sp
    b = wy * sp + wz * cp
    ct2 = ct * ct
    return np.array(
        [
            [a * st / ct, b / ct2, 0.0],
            [-b, 0.0, 0.0],
            [a / ct, b * st / ct2, 0.0],
        ]
    )


def input_matrix(x: np.ndarray, cos_min: float = COS_PITCH_MIN) -> np.ndarray:
    """``B(x)`` with ``f(x, omega) = B(x) omega``, 3 x 3 (rad/s of Euler rate per rad/s of body rate).

    Gyro noise enters the kinematics through this matrix: ``Gw = B(x_hat)`` in the estimators.
    """
    sp, cp = math.sin(x[0]), math.cos(x[0])
    st = math.sin(x[1])
    ct, _ = guarded_cos(x[1], cos_min)
    return np.array(
        [
            [1.0, sp * st / ct, cp * st / ct],
            [0.0, cp, -sp],
            [0.0, sp / ct, cp / ct],
        ]
    )


def body_rate_from_euler_rates(x: np.ndarray, x_dot: np.ndarray) -> np.ndarray:
    """Inverse kinematics: the body rate (rad/s, FRD) that gives Euler rates ``x_dot`` at attitude ``x``.

    ``omega = [phi' - psi' sin theta, theta' cos phi + psi' cos theta sin phi,
    -theta' sin phi + psi' cos theta cos phi]`` (no singularity). Used to synthesise consistent gyro data.
    """
    sp, cp = math.sin(x[0]), math.cos(x[0])
    st, ct = math.sin(x[1]), math.cos(x[1])
    dphi, dtheta, dpsi = float(x_dot[0]), float(x_dot[1]), float(x_dot[2])
    return np.array([dphi - dpsi * st, dtheta * cp + dpsi * ct * sp, -dtheta * sp + dpsi * ct * cp])


# ----------------------------------------------------------------------------------------------
# measurement models
# ----------------------------------------------------------------------------------------------


def gravity_body(x: np.ndarray, g: float = STANDARD_GRAVITY) -> np.ndarray:
    """The gravity vector in body axes, m/s^2 (the paper's first three entries of h):
    ``[-g sin theta, g cos theta sin phi, g cos theta cos phi]``."""
    sp, cp = math.sin(x[0]), math.cos(x[0])
    st, ct = math.sin(x[1]), math.cos(x[1])
    return np.array([-g * st, g * ct * sp, g * ct * cp])


def specific_force_at_rest(x: np.ndarray, g: float = STANDARD_GRAVITY) -> np.ndarray:
    """Specific force (m/s^2, body FRD) of a device at rest at attitude ``x``: ``-gravity_body(x)``."""
    return -gravity_body(x, g)


def accel_roll_pitch(f: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (rad) of a device at rest from its specific force ``f`` (m/s^2, body FRD).

    ``roll = atan2(-f_y, -f_z)``, ``pitch = atan2(f_x, hypot(f_y, f_z))``: the inverse of
    :func:`specific_force_at_rest` for ``|pitch| < pi/2``. numpy's hypot, which is the C library's, as the
    C core's accel_roll_pitch calls it (math.hypot is CPython's own, a different last bit on ~0.6 % of
    samples); hypot rather than sqrt(f_y^2 + f_z^2): see core/src/observer.c.
    """
    fx, fy, fz = float(f[0]), float(f[1]), float(f[2])
    return math.atan2(-fy, -fz), math.atan2(fx, float(np.hypot(fy, fz)))


def measurement_size(model: str) -> int:
    """Number of rows of the full measurement of ``model``: 3 (``angles``) or 4 (``vector``)."""
    if model == "angles":
        return 3
    if model == "vector":
        return 4
    raise ValueError(f"measurement model {model!r} is not one of {', '.join(MODELS)}")


def heading_row(model: str) -> int:
    """Index of the heading row in the full measurement of ``model``."""
    return measurement_size(model) - 1


def angle_rows(model: str) -> tuple[int, ...]:
    """Rows whose residual is an angle and is wrapped to (-pi, pi]: roll and heading, or heading."""
    return (0, 2) if model == "angles" else (3,)


def measurement_vector(model: str, f: np.ndarray, heading: float) -> np.ndarray:
    """The full measurement ``y`` of ``model`` from specific force ``f`` (m/s^2) and a heading aid (rad).

    ``angles``: ``[roll_acc, pitch_acc, heading]`` rad; ``vector``: ``[f_x, f_y, f_z, heading]``.
    Pass ``nan`` for an absent part; the caller selects the rows present.
    """
    if model == "angles":
        roll, pitch = accel_roll_pitch(f)
        return np.array([roll, pitch, heading])
    if model == "vector":
        return np.array([float(f[0]), float(f[1]), float(f[2]), heading])
    raise ValueError(f"measurement model {model!r} is not one of {', '.join(MODELS)}")


def measurement_model(model: str, x: np.ndarray, g: float = STANDARD_GRAVITY) -> np.ndarray:
    """``h(x)``, all rows: ``angles``: ``x`` (rad); ``vector``: ``[g sin theta, -g cos theta sin phi,
    -g cos theta cos phi, psi]`` (m/s^2, m/s^2, m/s^2, rad), the specific force at rest and heading."""
    if model == "angles":
        return np.array([float(x[0]), float(x[1]), float(x[2])])
    if model == "vector":
        f = specific_force_at_rest(x, g)
        return np.array([f[0], f[1], f[2], float(x[2])])
    raise ValueError(f"measurement model {model!r} is not one of {', '.join(MODELS)}")


def measurement_jacobian(model: str, x: np.ndarray, g: float = STANDARD_GRAVITY) -> np.ndarray:
    """``H = d h / d x``, all rows: ``angles`` 3 x 3 identity; ``vector`` 4 x 3::

    [[0,                   g cos theta,          0],
     [-g cos theta cos phi, g sin theta sin phi, 0],
     [g cos theta sin phi,  g sin theta cos phi, 0],
     [0,                    0,                   1]]
    """
    if model == "angles":
        return np.eye(3)
    if model == "vector":
        sp, cp = math.sin(x[0]), math.cos(x[0])
        st, ct = math.sin(x[1]), math.cos(x[1])
        return np.array(
            [
                [0.0, g * ct, 0.0],
                [-g * ct * cp, g * st * sp, 0.0],
                [g * ct * sp, g * st * cp, 0.0],
                [0.0, 0.0, 1.0],
            ]
        )
    raise ValueError(f"measurement model {model!r} is not one of {', '.join(MODELS)}")


def innovation(model: str, y: np.ndarray, hx: np.ndarray) -> np.ndarray:
    """``nu = y - h(x)`` over all rows of ``model``, angle rows wrapped to ``(-pi, pi]``.

    Without the wrap a heading aid at +179 deg against an estimate at -179 deg would give 358 deg
    instead of -2 deg.
    """
    nu = np.asarray(y, float) - np.asarray(hx, float)
    for i in angle_rows(model):
        if math.isfinite(nu[i]):
            nu[i] = wrap_angle(float(nu[i]))
    return nu
