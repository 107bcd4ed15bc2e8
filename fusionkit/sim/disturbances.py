"""BROAD's disturbance kinds as physics: magnetic dipoles, taps and vibration.

The BROAD dataset (Laidig et al., Data 6(7):72, 2021) records three kinds of disturbance beside
undisturbed motion; each is modelled here so that a simulated IMU meets the same thing:

* **a magnet fixed to the body** (BROAD "attached magnet", at 1 to 5 cm from the IMU): a dipole of
  moment ``m`` (body frame) at a body-frame offset ``r_m`` from the sensor adds the constant body-frame
  field ``B = dipole_field(m, -r_m)``: a hard-iron change that turns with the body. Ferrous parts
  that come with it change the soft iron too (``S -> S + dS``, acting on the external field).
* **stationary magnets passed by** (BROAD "stationary magnet"): dipoles fixed in the world (NED position,
  NED moment); the field at the sensor depends on where the body is, so it varies in space and the
  body moves through it.
* **tapping and vibration** (BROAD "tapping", "vibrating"): short impulses and a band of sinusoids in the
  motion itself, so that specific force, rates and the true attitude stay consistent (the taps and the
  vibration are motion of the body, not sensor noise): see :func:`tap_profile` and
  :func:`vibration_profile`, whose derivatives are analytic.

The magnetic field of a point dipole of moment ``m`` (A m^2) at displacement ``r`` (m) from it is
``B = mu0 / (4 pi) (3 r_hat (m . r_hat) - m) / |r|^3``; with ``mu0 / (4 pi) = 1e-7 T m / A`` this is
``0.1 (3 r_hat (m . r_hat) - m) / |r|^3`` in uT. Units: m, A m^2, uT, s, m/s^2, rad, rad/s.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "MU0_OVER_4PI_UT",
    "dipole_field",
    "dipoles_field",
    "tap_profile",
    "envelope",
    "vibration_profile",
    "right_jacobian",
]

MU0_OVER_4PI_UT = 0.1
"""mu0 / (4 pi) = 1e-7 T m / A, expressed as uT m^3 / (A m^2)."""


def dipole_field(moment: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Field (uT) of a point dipole ``moment`` (A m^2, (..., 3)) at displacement ``r`` (m, (..., 3)) from it.

    The displacement runs from the dipole to the point where the field is wanted, in the same frame as
    ``moment``; the result is in that frame. ``|r| = 0`` gives inf (a dipole has no field at itself).
    """
    m = np.asarray(moment, float)
    r = np.asarray(r, float)
    d = np.linalg.norm(r, axis=-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_hat = r / d
        dot = np.sum(m * r_hat, axis=-1, keepdims=True)
        return MU0_OVER_4PI_UT * (3.0 * r_hat * dot - m) / d**3


def dipoles_field(positions: np.ndarray, moments: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Sum of the fields (uT, (n, 3)) of dipoles at ``positions`` (k, 3) m with ``moments`` (k, 3) A m^2,
    at the points ``at`` (n, 3) m, all in one frame (NED for magnets fixed in the world)."""
    at = np.asarray(at, float).reshape(-1, 3)
    out = np.zeros_like(at)
    for p, m in zip(np.asarray(positions, float).reshape(-1, 3), np.asarray(moments, float).reshape(-1, 3)):
        out += dipole_field(m, at - p)
    return out


def tap_profile(t: np.ndarray, t0: float, width: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tap: the Gaussian bump ``g = exp(-s^2 / (2 w^2))``, ``s = t - t0``, and its first two derivatives.

    As a displacement ``A g(t)`` it is a push that comes back: velocity and displacement return to zero
    (no drift of the body), and the acceleration ``A g''`` peaks at ``-A / w^2`` at ``t0``. As an angle
    it is a knock that the body returns from, with the rate ``A g'`` peaking at ``A e^(-1/2) / w``.
    """
    s = np.asarray(t, float) - t0
    g = np.exp(-0.5 * (s / width) ** 2)
    return g, -s / width**2 * g, (s * s / width**4 - 1.0 / width**2) * g


def envelope(t: np.ndarray, start: float, end: float, ramp: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1 on [start + ramp, end - ramp], 0 outside [start, end], quintic smoothstep ramps; value, d/dt, d2/dt2.

    The ramps make the vibration's displacement and attitude start and stop smoothly, so that the
    analytic derivatives hold everywhere. ``ramp`` is clipped to half the interval.
    """
    t = np.asarray(t, float)
    ramp = max(min(ramp, 0.5 * (end - start)), 1e-9)

    def smooth(u):
        u = np.clip(u, 0.0, 1.0)
        return (u**3 * (10 - 15 * u + 6 * u * u), 30 * u * u * (1 - u) ** 2, 60 * u * (1 - u) * (1 - 2 * u))

    up, dup, ddup = smooth((t - start) / ramp)
    dn, ddn, dddn = smooth((end - t) / ramp)
    # E = up * dn; d/dt of dn(u) with u = (end - t) / ramp is -dn'(u) / ramp
    e = up * dn
    de = dup / ramp * dn - up * ddn / ramp
    dde = ddup / ramp**2 * dn - 2.0 * dup * ddn / ramp**2 + up * dddn / ramp**2
    return e, de, dde


def vibration_profile(
    t: np.ndarray, frequency: float, phase: float, start: float, end: float, ramp: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x = E(t) sin(2 pi f t + phase) / (2 pi f)^2`` with its first and second time derivatives.

    Scaled by an acceleration amplitude ``A`` (m/s^2) as a displacement, its second derivative is
    ``A sin(...)`` inside the plateau of the envelope ``E`` (:func:`envelope`); the first derivative scaled
    by ``A_w * 2 pi f`` is a rate of amplitude ``A_w`` (as an angle: ``A_w 2 pi f x``).
    """
    t = np.asarray(t, float)
    w = 2.0 * math.pi * frequency
    e, de, dde = envelope(t, start, end, ramp)
    s, c = np.sin(w * t + phase), np.cos(w * t + phase)
    base, dbase, ddbase = s / w**2, c / w, -s
    return e * base, de * base + e * dbase, dde * base + 2.0 * de * dbase + e * ddbase


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """The right Jacobian of SO(3), (n, 3, 3): the body rate of ``R = exp([phi]x)`` is ``J_r(phi) phi'``.

    ``J_r = I - (1 - cos a) / a^2 [phi]x + (a - sin a) / a^3 [phi]x^2``, ``a = |phi|``; series for small a.
    """
    phi = np.asarray(phi, float).reshape(-1, 3)
    a = np.linalg.norm(phi, axis=1)
    small = a < 1e-4
    a_safe = np.where(small, 1.0, a)
    c1 = np.where(small, 0.5 - a * a / 24.0, (1.0 - np.cos(a_safe)) / a_safe**2)
    c2 = np.where(small, 1.0 / 6.0 - a * a / 120.0, (a_safe - np.sin(a_safe)) / a_safe**3)
    x, y, z = phi[:, 0], phi[:, 1], phi[:, 2]
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    return np.eye(3)[None] - c1[:, None, None] * k + c2[:, None, None] * (k @ k)
