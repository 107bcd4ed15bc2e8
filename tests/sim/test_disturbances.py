"""The physics of BROAD's disturbance kinds: the dipole field, taps, vibration, the SO(3) Jacobian."""

import math

import numpy as np
import pytest

from fusionkit.math.rotations import quat_conj, quat_mul, quat_to_matrix, rotvec_to_quat
from fusionkit.sim import disturbances as ds

RNG = np.random.default_rng(7)


def test_dipole_on_axis_and_equatorial_values():
    # independent textbook values: on the axis B = mu0/(4 pi) 2 m / r^3, on the equator -mu0/(4 pi) m / r^3
    m, r = 0.02, 0.05  # A m^2, m
    mu = 1e-7 * 1e6  # mu0/(4 pi) in uT m / A: 1e-7 T m / A
    np.testing.assert_allclose(ds.dipole_field([m, 0, 0], [r, 0, 0]), [mu * 2 * m / r**3, 0, 0], rtol=1e-14)
    np.testing.assert_allclose(ds.dipole_field([m, 0, 0], [0, 0, -r]), [-mu * m / r**3, 0, 0], rtol=1e-14)
    assert mu * 2 * m / r**3 == pytest.approx(32.0)  # 0.02 A m^2 at 5 cm on its axis: 32 uT


def test_dipole_is_minus_the_gradient_of_its_scalar_potential():
    # B = -mu0 grad(psi), psi = m . r / (4 pi r^3): an independent route, by central finite differences
    def psi(m, r):
        return ds.MU0_OVER_4PI_UT * np.dot(m, r) / np.linalg.norm(r) ** 3

    h = 1e-6
    for _ in range(20):
        m = RNG.normal(size=3)
        r = RNG.normal(size=3) * 0.3
        grad = np.array([(psi(m, r + h * e) - psi(m, r - h * e)) / (2 * h) for e in np.eye(3)])
        np.testing.assert_allclose(ds.dipole_field(m, r), -grad, rtol=1e-6, atol=1e-9)


def test_dipole_field_falls_with_the_cube_and_sums():
    m, r = RNG.normal(size=3), RNG.normal(size=3)
    np.testing.assert_allclose(ds.dipole_field(m, 2 * r), ds.dipole_field(m, r) / 8, rtol=1e-13)
    pos = RNG.normal(size=(3, 3))
    mom = RNG.normal(size=(3, 3))
    at = RNG.normal(size=(5, 3)) + 5
    expected = sum(ds.dipole_field(mom[k], at - pos[k]) for k in range(3))
    np.testing.assert_allclose(ds.dipoles_field(pos, mom, at), expected, rtol=1e-13)


def _fd(f, t, h):
    return (f(t + h) - f(t - h)) / (2 * h)


def test_tap_profile_derivatives_and_it_comes_back():
    t = np.linspace(0.9, 1.1, 2001)
    h = 1e-7
    g, dg, ddg = ds.tap_profile(t, 1.0, 0.01)
    np.testing.assert_allclose(dg, _fd(lambda x: ds.tap_profile(x, 1.0, 0.01)[0], t, h), atol=1e-5 * np.abs(dg).max())
    np.testing.assert_allclose(ddg, _fd(lambda x: ds.tap_profile(x, 1.0, 0.01)[1], t, h), atol=1e-5 * np.abs(ddg).max())
    assert ddg[1000] == pytest.approx(-1 / 0.01**2)
    assert np.abs(dg).max() == pytest.approx(math.exp(-0.5) / 0.01, rel=1e-4)
    assert g[0] < 1e-20 and g[-1] < 1e-20 and abs(dg[0]) < 1e-15  # no drift after the tap


def test_envelope_and_vibration_derivatives():
    t = np.linspace(-0.5, 6.5, 7001)
    h = 1e-6
    e, de, dde = ds.envelope(t, 0.0, 6.0, 0.5)
    np.testing.assert_allclose(de, _fd(lambda x: ds.envelope(x, 0.0, 6.0, 0.5)[0], t, h), atol=1e-6)
    # (S'' has a kink at the ramp ends: there the central difference is off by about h S''' / 2)
    np.testing.assert_allclose(dde, _fd(lambda x: ds.envelope(x, 0.0, 6.0, 0.5)[1], t, h), atol=1e-3)
    assert np.all(e[(t >= 0.5) & (t <= 5.5)] == 1.0) and np.all(e[(t < 0) | (t > 6)] == 0.0)
    _, dx, ddx = ds.vibration_profile(t, 25.0, 0.3, 0.0, 6.0, 0.5)
    np.testing.assert_allclose(
        dx, _fd(lambda s: ds.vibration_profile(s, 25.0, 0.3, 0.0, 6.0, 0.5)[0], t, 1e-7), atol=1e-6 * np.abs(dx).max()
    )
    np.testing.assert_allclose(
        ddx, _fd(lambda s: ds.vibration_profile(s, 25.0, 0.3, 0.0, 6.0, 0.5)[1], t, 1e-7), atol=1e-5 * np.abs(ddx).max()
    )
    plateau = (t >= 0.5) & (t <= 5.5)
    np.testing.assert_allclose(ddx[plateau], -np.sin(2 * np.pi * 25 * t[plateau] + 0.3), atol=1e-12)


def test_right_jacobian_gives_the_body_rate_of_exp():
    # [w]x = R^T R' for R = exp([phi(t)]x), by finite differences of the rotation matrices
    h = 1e-6
    for scale in (1e-6, 0.3, 2.5):
        phi0, dphi = RNG.normal(size=3) * scale, RNG.normal(size=3)
        r = quat_to_matrix(rotvec_to_quat(phi0))
        dr = (quat_to_matrix(rotvec_to_quat(phi0 + h * dphi)) - quat_to_matrix(rotvec_to_quat(phi0 - h * dphi))) / (
            2 * h
        )
        wx = r.T @ dr
        w = np.array([wx[2, 1], wx[0, 2], wx[1, 0]])
        np.testing.assert_allclose(ds.right_jacobian(phi0)[0] @ dphi, w, atol=1e-8)
    assert np.allclose(quat_mul(rotvec_to_quat(phi0), quat_conj(rotvec_to_quat(phi0)))[0], 1.0)
