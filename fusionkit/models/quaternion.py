"""Multiplicative (error-state) quaternion attitude model with gyro-bias states.

Frames and units: navigation frame NED, body frame FRD, rad, rad/s, m/s^2, uT, s. The nominal attitude
``q`` (scalar first, Hamilton) rotates body vectors into NED: ``v_nav = R(q) v_body``.

Error state (6 entries), body frame::

    q_true = q * exp(delta_theta)        delta_theta (3,) rad: a small rotation in body axes
    b_true = b + delta_b                 delta_b (3,) rad/s: gyro-bias error

Kinematics: the true rate is ``omega = omega_measured - b_true - n_g``; the nominal state follows
``q' = 1/2 q * [0, omega_measured - b]``, ``b' = 0``; the bias is a random walk ``b_true' = n_b``.
Linearized error dynamics (continuous time, :func:`error_dynamics`)::

    delta_theta' = -[omega_hat x] delta_theta - delta_b - n_g
    delta_b'     = n_b

so ``x' = F x + G w`` with ``x = [delta_theta, delta_b]``, ``w = [n_g, n_b]``.

Measurements:

* accelerometer direction: ``y = f / |f|`` (normalised specific force, body) against the gravity
  direction in body axes; at rest ``f = -g_body`` with ``g_nav = [0, 0, +g]``, so the prediction is
  ``h_a = R^T [0, 0, -1]`` and ``H_a = [[h_a x], 0]`` (:func:`accel_prediction`, :func:`accel_jacobian`).
* magnetometer, heading only: the horizontal direction, in NED, of the measured field rotated by the
  estimate, ``psi_m = atan2(v_y, v_x)`` with ``v = R m_body``, is compared with the declination of the
  reference field (the pseudo-measurement). The innovation ``declination - psi_m`` is exactly the angle
  of the rotation about the NED down axis that aligns the field, whatever the tilt. The model keeps only
  that rotation: ``H_m = [e_3^T R, 0]`` (:func:`mag_heading_jacobian`), so a disturbed or tilted field
  never enters roll and pitch through the measurement model (the full Jacobian, with the tilt terms a
  dipped field brings, is :func:`mag_heading_jacobian_full`, kept for tests and analysis). This is the
  choice of the strongest peers (VQF, Fusion): magnetic errors stay out of the inclination.

All functions here are pure and take one sample (``q`` shape (4,)); they are written out with floats
because the estimators call them once per sample.
"""

from __future__ import annotations

import math

import numpy as np

DOWN = np.array([0.0, 0.0, 1.0])
"""The NED down axis e_3."""


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix R(q), body FRD -> NED, of a unit quaternion (4,) (written out for speed)."""
    w, x, y, z = _floats(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def quat_exp(rv: np.ndarray) -> np.ndarray:
    """Unit quaternion exp(rv) of a rotation vector rv (3,), rad (exact, stable near zero)."""
    return np.array(_exp_floats(*_floats(rv)))


def _floats(v) -> list[float]:
    """Python floats of a short vector: float arithmetic is several times faster than numpy scalars'."""
    return v.tolist() if isinstance(v, np.ndarray) else [float(c) for c in v]


def _exp_floats(x: float, y: float, z: float) -> tuple[float, float, float, float]:
    a = math.sqrt(x * x + y * y + z * z)
    h = 0.5 * a
    k = 0.5 - a * a / 48.0 if a < 1e-4 else math.sin(h) / a
    return math.cos(h), k * x, k * y, k * z


def _mul_floats(p, q) -> tuple[float, float, float, float]:
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def _unit(q) -> np.ndarray:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return np.array([q[0] / n, q[1] / n, q[2] / n, q[3] / n])


def quat_mul1(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p * q of two single quaternions (4,)."""
    return np.array(_mul_floats(_floats(p), _floats(q)))


def normalized(q: np.ndarray) -> np.ndarray:
    return q / math.sqrt(float(q @ q))


def skew3(v: np.ndarray) -> np.ndarray:
    """[v x] (3, 3)."""
    x, y, z = _floats(v)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def propagate(q: np.ndarray, omega_hat: np.ndarray, dt: float) -> np.ndarray:
    """Nominal attitude after ``dt`` s at the constant body rate ``omega_hat`` (3,) rad/s: q * exp(omega dt).

    Exact for a rate constant over the step.
    """
    wx, wy, wz = _floats(omega_hat)
    return _unit(_mul_floats(_floats(q), _exp_floats(wx * dt, wy * dt, wz * dt)))


def error_dynamics(omega_hat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time linearization ``x' = F x + G w`` of the error state about the estimate.

    omega_hat: bias-corrected body rate (3,) rad/s. Returns ``F (6, 6)``, ``G (6, 6)`` with noise
    ``w = [n_g (rad/s, gyro white noise), n_b (rad/s^2, bias random walk)]``.
    """
    F = np.zeros((6, 6))
    F[:3, :3] = -skew3(omega_hat)
    F[:3, 3:] = -np.eye(3)
    G = np.zeros((6, 6))
    G[:3, :3] = -np.eye(3)
    G[3:, 3:] = np.eye(3)
    return F, G


def transition(omega_hat: np.ndarray, dt: float) -> np.ndarray:
    """Discrete error transition Phi = expm(F dt) (6, 6) for a rate constant over the step.

    Phi_tt = exp(-[w x] dt) = R(exp(w dt))^T exactly; Phi_tb = -integral_0^dt exp(-[w x] s) ds, written
    with the closed form (Rodrigues), so it stays exact at 1450 deg/s. Written out with floats: the
    estimators call it once per gyro sample.
    """
    x, y, z = (float(c) * dt for c in omega_hat)
    a2 = x * x + y * y + z * z
    if a2 < 1e-12:
        s1, c1, c2 = 1.0 - a2 / 6.0, 0.5 - a2 / 24.0, 1.0 / 6.0 - a2 / 120.0
    else:
        a = math.sqrt(a2)
        s1, c1, c2 = math.sin(a) / a, (1.0 - math.cos(a)) / a2, (a - math.sin(a)) / (a2 * a)
    # K = [v x], K^2 = v v^T - |v|^2 I
    k2 = ((x * x - a2, x * y, x * z), (x * y, y * y - a2, y * z), (x * z, y * z, z * z - a2))
    k = ((0.0, -z, y), (z, 0.0, -x), (-y, x, 0.0))
    rows = [
        [(i == j) - s1 * k[i][j] + c1 * k2[i][j] for j in range(3)]
        + [-dt * ((i == j) - c1 * k[i][j] + c2 * k2[i][j]) for j in range(3)]
        for i in range(3)
    ]
    return np.array(rows + _LOWER_ROWS)


_LOWER_ROWS = [[0.0, 0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]


def rotate_into_new_body(v: np.ndarray, omega_hat: np.ndarray, dt: float) -> np.ndarray:
    """A vector fixed in the navigation frame, given in body axes (3,), expressed in the body axes after the body
    turned at omega_hat (rad/s) for dt s: exp(-[omega x] dt) v (Rodrigues, exact for a constant rate)."""
    x, y, z = _floats(omega_hat)
    x, y, z = -x * dt, -y * dt, -z * dt
    vx, vy, vz = _floats(v)
    a2 = x * x + y * y + z * z
    if a2 < 1e-12:
        s1, c1 = 1.0 - a2 / 6.0, 0.5 - a2 / 24.0
    else:
        a = math.sqrt(a2)
        s1, c1 = math.sin(a) / a, (1.0 - math.cos(a)) / a2
    cx, cy, cz = y * vz - z * vy, z * vx - x * vz, x * vy - y * vx  # r x v
    dx, dy, dz = y * cz - z * cy, z * cx - x * cz, x * cy - y * cx  # r x (r x v)
    return np.array([vx + s1 * cx + c1 * dx, vy + s1 * cy + c1 * dy, vz + s1 * cz + c1 * dz])


def accel_prediction(q: np.ndarray) -> np.ndarray:
    """Predicted normalised specific force (body FRD) at rest: -R^T e_3 (3,)."""
    w, x, y, z = _floats(q)
    return np.array([-2 * (x * z - w * y), -2 * (y * z + w * x), 2 * (x * x + y * y) - 1])


def accel_jacobian(q: np.ndarray) -> np.ndarray:
    """H_a (3, 6): d accel_prediction(q * exp(dtheta)) / d[dtheta, db] at 0 = [[h x], 0]."""
    w, x, y, z = _floats(q)
    hx, hy, hz = -2 * (x * z - w * y), -2 * (y * z + w * x), 2 * (x * x + y * y) - 1
    return np.array([[0.0, -hz, hy, 0.0, 0.0, 0.0], [hz, 0.0, -hx, 0.0, 0.0, 0.0], [-hy, hx, 0.0, 0.0, 0.0, 0.0]])


def mag_heading(q: np.ndarray, m_body: np.ndarray) -> float:
    """Apparent declination: heading (rad, from north, clockwise seen from above) of the horizontal part
    of the field m_body (body FRD, any unit) rotated into NED by the estimate q."""
    v = quat_matrix(q) @ m_body
    return math.atan2(v[1], v[0])


def mag_heading_innovation(q: np.ndarray, m_body: np.ndarray, declination: float) -> float:
    """declination - mag_heading(q, m), wrapped to (-pi, pi], rad: the rotation about NED down that aligns
    the field's horizontal direction with the reference."""
    d = declination - mag_heading(q, m_body)
    return math.remainder(d, 2.0 * math.pi)


def mag_heading_jacobian(q: np.ndarray) -> np.ndarray:
    """Heading-only H_m (1, 6) = [e_3^T R(q), 0]: the sensitivity of mag_heading to a rotation of the
    estimate about NED down (exactly 1), with the tilt terms dropped on purpose (module docstring)."""
    w, x, y, z = _floats(q)
    return np.array([[2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y), 0.0, 0.0, 0.0]])


def mag_heading_jacobian_full(q: np.ndarray, m_body: np.ndarray) -> np.ndarray:
    """Full d mag_heading(q * exp(dtheta), m) / d[dtheta, db] (1, 6), tilt terms included."""
    R = quat_matrix(q)
    v = R @ m_body
    h2 = v[0] ** 2 + v[1] ** 2
    J = np.array([-v[1], v[0], 0.0]) / h2
    H = np.zeros((1, 6))
    H[0, :3] = -J @ R @ skew3(m_body)
    return H


def dip_angle(q: np.ndarray, m_body: np.ndarray) -> float:
    """Dip (inclination) of the field, rad, positive pointing down (NED): atan2(v_z, |v_xy|), v = R m."""
    v = quat_matrix(q) @ m_body
    return math.atan2(v[2], math.hypot(v[0], v[1]))


def tilt_from_accel(f_body: np.ndarray) -> np.ndarray:
    """Attitude with heading 0 whose gravity direction matches the specific force f_body (body FRD, m/s^2).

    Roll and pitch from f = -R^T g: roll = atan2(-f_y, -f_z), pitch = atan2(f_x, hypot(f_y, f_z)).
    """
    fx, fy, fz = f_body
    roll = math.atan2(-fy, -fz)
    pitch = math.atan2(fx, math.hypot(fy, fz))
    cr, sr, cp, sp = math.cos(roll / 2), math.sin(roll / 2), math.cos(pitch / 2), math.sin(pitch / 2)
    return np.array([cr * cp, sr * cp, cr * sp, -sr * sp])


def rotate_about_down(q: np.ndarray, angle: float) -> np.ndarray:
    """exp(angle e_3) * q: the attitude turned by ``angle`` rad about NED down (heading + angle)."""
    h = 0.5 * angle
    return _unit(_mul_floats((math.cos(h), 0.0, 0.0, math.sin(h)), _floats(q)))


def apply_correction(q: np.ndarray, b: np.ndarray, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Fold an error-state correction dx = [dtheta, db] (6,) into the nominal state: q * exp(dtheta), b + db."""
    d = _floats(dx)
    return _unit(_mul_floats(_floats(q), _exp_floats(d[0], d[1], d[2]))), b + dx[3:]
