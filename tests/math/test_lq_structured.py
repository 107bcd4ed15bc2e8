"""Tests of the structured (block-recursion) gain solver in fusionkit.math.lq.

The structured solver replaces the dense KKT system of the constant-coefficient hybrid-function LQ
problem by N solves of size 2 l (derivation in the notes above ``lq._value_matrix_structured``).
Independent values used here:

* the dense KKT path (``method="dense"``, the colleague's tested implementation) for the same
  discrete problem: equal to round-off;
* ``kalman_bucy_reference`` / ``riccati_reference`` (scipy ODE integration) for the continuous answer;
* ``scipy.interpolate.pade`` for the Pade coefficients, and a Gauss-Legendre Runge-Kutta step built
  here from its Butcher tableau for the claim "one block = one Gauss step = diagonal Pade";
* a hand-derived closed form (block-pulse M = 1, scalar) exactly at a Pade pole.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.polynomial import legendre
from scipy.interpolate import pade

from fusionkit.math import lq
from fusionkit.math.lq import (
    feedback_gain,
    kalman_bucy_reference,
    observer_gain,
    riccati_reference,
    value_matrix,
)
from fusionkit.units import STANDARD_GRAVITY

TOL = 1e-12  # structured vs dense, relative (Frobenius)


def rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


def ahrs_jacobian(phi: float, theta: float, w: np.ndarray) -> np.ndarray:
    """Design note section 1: F = d f / d x of the ZYX Euler kinematics at (phi, theta), rate w."""
    a = w[1] * math.cos(phi) - w[2] * math.sin(phi)
    b = w[1] * math.sin(phi) + w[2] * math.cos(phi)
    c = math.cos(theta)
    return np.array([[a * math.tan(theta), b / c**2, 0.0], [-b, 0.0, 0.0], [a / c, b * math.sin(theta) / c**2, 0.0]])


def ahrs_measurement(phi: float, theta: float, e: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, Rv) of the `vector` model (e = 4, gravity in body axes plus heading) or the `angles` model
    (e = 3, the paper's R)."""
    if e == 3:
        return np.eye(3), np.diag([0.9, 0.9, 0.5])
    g = STANDARD_GRAVITY
    H = np.array(
        [
            [0.0, -g * math.cos(theta), 0.0],
            [g * math.cos(theta) * math.cos(phi), -g * math.sin(theta) * math.sin(phi), 0.0],
            [-g * math.cos(theta) * math.sin(phi), -g * math.sin(theta) * math.cos(phi), 0.0],
            [0.0, 0.0, 1.0],
        ]
    )
    return H, np.diag([0.05, 0.05, 0.05, 0.5])


GW, QW = np.eye(3), np.diag([1.1e-3, 1.1e-3, 1.6e-1])  # the paper's gyro noise


def random_ahrs_case(rng: np.random.Generator, e: int):
    phi, theta = rng.uniform(-0.6, 0.6, size=2)
    F = ahrs_jacobian(phi, theta, rng.normal(scale=0.5, size=3))
    H, Rv = ahrs_measurement(phi, theta, e)
    A = rng.normal(size=(3, 3))
    Sigma0 = A @ A.T * 10 ** rng.uniform(-3, 0)
    return F, H, Rv, Sigma0


def random_observer_case(rng: np.random.Generator, l: int, e: int):
    """A general observer problem: any F (stable or not), rank-deficient process noise allowed."""
    F = rng.normal(size=(l, l))
    H = rng.normal(size=(e, l))
    p = int(rng.integers(1, l + 1))  # p < l gives a singular W = Gw Qw Gw^T
    Gw = rng.normal(size=(l, p))
    B = rng.normal(size=(p, p))
    Qw = B @ B.T + 0.05 * np.eye(p)
    C = rng.normal(size=(e, e))
    Rv = C @ C.T + 0.1 * np.eye(e)
    D = rng.normal(size=(l, l))
    Sigma0 = D @ D.T * rng.uniform(0.0, 2.0)
    return F, H, Gw, Qw, Rv, Sigma0


# ------------------------------------------------------------------------------------------------
# structured equals dense
# ------------------------------------------------------------------------------------------------

GRID = [(N, M) for N in (1, 2, 3, 4, 6, 8) for M in (1, 2, 3, 4)]


@pytest.mark.slow
@pytest.mark.parametrize("N, M", GRID)
def test_structured_equals_dense_ahrs_sizes(N, M):
    """l = 3 states, e = 3 and 4 outputs, random attitudes, rates, covariances and horizons."""
    rng = np.random.default_rng(100 * N + M)
    for e in (3, 4):
        for T in (0.02, float(rng.uniform(0.1, 2.0))):
            F, H, Rv, Sigma0 = random_ahrs_case(rng, e)
            gs = observer_gain(F, H, GW, QW, Rv, Sigma0, T, N, M, method="structured")
            gd = observer_gain(F, H, GW, QW, Rv, Sigma0, T, N, M, method="dense")
            assert rel(gs.Sigma, gd.Sigma) < TOL
            assert rel(gs.L, gd.L) < TOL
            assert gs.L.shape == (3, e)
            np.testing.assert_array_equal(gs.Sigma, gs.Sigma.T)


@pytest.mark.parametrize("N, M", [(1, 1), (1, 2), (2, 2), (3, 2), (2, 3), (3, 3), (1, 4)])
def test_structured_equals_dense_random_sizes(N, M):
    """Random l, e in 1..4, random F, noise, S and T (h |F| up to about 1)."""
    rng = np.random.default_rng(7 * N + 31 * M)
    for _ in range(12):
        l, e = (int(v) for v in rng.integers(1, 5, size=2))
        F, H, Gw, Qw, Rv, Sigma0 = random_observer_case(rng, l, e)
        T = float(10 ** rng.uniform(-2, 0.3))
        gs = observer_gain(F, H, Gw, Qw, Rv, Sigma0, T, N, M, method="structured")
        gd = observer_gain(F, H, Gw, Qw, Rv, Sigma0, T, N, M, method="dense")
        assert rel(gs.Sigma, gd.Sigma) < TOL
        assert rel(gs.L, gd.L) < TOL


def test_structured_equals_dense_lq_functions():
    """value_matrix and feedback_gain (primal problem, general Wu, non-symmetric input weights)."""
    rng = np.random.default_rng(3)
    for N, M in ((1, 2), (3, 2), (4, 3), (2, 1)):
        l, q = 3, 2
        F, G = rng.normal(size=(l, l)), rng.normal(size=(l, q))
        Wx = rng.normal(size=(l, l))
        Wx = Wx @ Wx.T + rng.normal(scale=0.1, size=(l, l))  # non-symmetric part: ignored by both
        B = rng.normal(size=(q, q))
        Wu, S = B @ B.T + 0.2 * np.eye(q), np.diag(rng.uniform(0, 2, size=l))
        tf = float(rng.uniform(0.2, 1.5))
        Ps = value_matrix(F, G, Wx, Wu, S, tf, N, M, method="structured")
        Pd = value_matrix(F, G, Wx, Wu, S, tf, N, M, method="dense")
        assert rel(Ps, Pd) < TOL
        Ks, _ = feedback_gain(F, G, Wx, Wu, S, tf, N, M, method="structured")
        Kd, _ = feedback_gain(F, G, Wx, Wu, S, tf, N, M, method="dense")
        assert rel(Ks, Kd) < TOL


def test_structured_is_the_default_and_dense_is_the_old_path():
    rng = np.random.default_rng(11)
    F, H, Rv, Sigma0 = random_ahrs_case(rng, 4)
    g_default = observer_gain(F, H, GW, QW, Rv, Sigma0, 1.0, 3, 2)
    g_struct = observer_gain(F, H, GW, QW, Rv, Sigma0, 1.0, 3, 2, method="structured")
    np.testing.assert_array_equal(g_default.Sigma, g_struct.Sigma)
    np.testing.assert_array_equal(g_default.L, g_struct.L)
    # "dense" is the cached-template KKT path, bit for bit
    g_dense = observer_gain(F, H, GW, QW, Rv, Sigma0, 1.0, 3, 2, method="dense")
    W = GW @ QW @ GW.T
    Sigma_kkt = lq._value_matrix_constant(F.T, H.T, 0.5 * (W + W.T), Rv, 0.5 * (Sigma0 + Sigma0.T), 3, 2, 1.0)
    np.testing.assert_array_equal(g_dense.Sigma, Sigma_kkt)
    # and the structured answer is not a copy of it: they differ in the last bits somewhere
    # (otherwise this file would not test a second algorithm)
    assert not np.array_equal(g_struct.Sigma, g_dense.Sigma)


def test_dense_method_uses_the_horizon_independent_template():
    """The dense path keeps its cached KKT pattern per (N, M, l, e) when called explicitly."""
    rng = np.random.default_rng(12)
    F, H, Rv, Sigma0 = random_ahrs_case(rng, 4)
    observer_gain(F, H, GW, QW, Rv, Sigma0, 0.02, 1, 2, method="dense")
    info = lq._template.cache_info()
    for T in 0.02 + 1e-5 * np.arange(1, 10):
        observer_gain(F, H, GW, QW, Rv, Sigma0, float(T), 1, 2, method="dense")
    after = lq._template.cache_info()
    assert after.misses == info.misses and after.hits == info.hits + 9


def test_time_varying_data_take_the_dense_path_under_either_method():
    """The structured solver needs constant F, H; callables are solved by the general KKT assembly."""

    def F(t):
        return np.array([[-0.5, 1.0 + 0.5 * np.sin(2 * t), 0.0], [-1.0, -0.3, 0.4 * np.cos(t)], [0.2 * t, 0.0, -0.8]])

    def H(t):
        return np.array([[1.0, 0.0, 0.3 * np.sin(t)], [0.0, 1.0 + 0.2 * np.cos(3 * t), 1.0]])

    Gw, Qw, Rv, Sigma0 = np.eye(3), np.diag([0.4, 0.2, 0.1]), np.diag([0.3, 0.5]), np.eye(3)
    gs = observer_gain(F, H, Gw, Qw, Rv, Sigma0, 2.0, 3, 2, method="structured")
    gd = observer_gain(F, H, Gw, Qw, Rv, Sigma0, 2.0, 3, 2, method="dense")
    np.testing.assert_array_equal(gs.Sigma, gd.Sigma)
    ref = kalman_bucy_reference(F, H, Gw, Qw, Rv, Sigma0, 2.0)
    assert rel(gs.L, ref.L) < 1e-3


@pytest.mark.parametrize("bad", ["Dense", "kkt", None, 1])
def test_method_must_be_known(bad):
    args = (np.zeros((2, 2)), np.ones((1, 2)), np.eye(2), np.eye(2), np.eye(1), np.eye(2), 0.1, 1, 2)
    with pytest.raises(ValueError, match=r"^method must be one of \('dense', 'structured'\)"):
        observer_gain(*args, method=bad)
    with pytest.raises(ValueError, match=r"^method must be one of"):
        value_matrix(np.zeros((2, 2)), np.ones((2, 1)), np.eye(2), 1.0, np.eye(2), 1.0, 1, 2, method=bad)
    with pytest.raises(ValueError, match=r"^method must be one of"):
        feedback_gain(np.zeros((2, 2)), np.ones((2, 1)), np.eye(2), 1.0, np.eye(2), 1.0, 1, 2, method=bad)


# ------------------------------------------------------------------------------------------------
# against the continuous references (independent of the hybrid-function machinery)
# ------------------------------------------------------------------------------------------------


def test_structured_matches_kalman_bucy_and_converges_at_order_2M():
    rng = np.random.default_rng(21)
    F, H, Gw, Qw, Rv, Sigma0 = random_observer_case(rng, 3, 2)
    F = F - 1.0 * np.eye(3)
    T = 1.5
    ref = kalman_bucy_reference(F, H, Gw, Qw, Rv, Sigma0, T)
    g = observer_gain(F, H, Gw, Qw, Rv, Sigma0, T, 8, 3, method="structured")
    assert rel(g.Sigma, ref.Sigma) < 1e-6
    assert rel(g.L, ref.L) < 1e-6
    for M in (1, 2):
        err = [rel(observer_gain(F, H, Gw, Qw, Rv, Sigma0, T, N, M).Sigma, ref.Sigma) for N in (8, 16)]
        assert math.log2(err[0] / err[1]) == pytest.approx(2 * M, abs=0.6)


def test_structured_value_matrix_matches_riccati():
    F = np.array([[0.0, 1.0], [-2.0, -0.3]])
    G = np.array([[0.0], [1.0]])
    Wx, Wu, S, tf = np.diag([1.0, 0.2]), 0.5, np.array([[3.0, 0.5], [0.5, 1.0]]), 1.5
    ref = riccati_reference(F, G, Wx, Wu, S, tf)
    P = value_matrix(F, G, Wx, Wu, S, tf, 8, 3, method="structured")
    assert rel(P, ref.P0) < 1e-8
    K, _ = feedback_gain(F, G, Wx, Wu, S, tf, 8, 3, method="structured")
    assert rel(K, ref.K0) < 1e-8


@pytest.mark.parametrize("e", [3, 4])
def test_paper_modes_match_kalman_bucy(e):
    """Recursive (1, 2) with T = dt and sliding (3, 2) with T = 1 s at the AHRS sizes."""
    F = ahrs_jacobian(0.2, -0.1, np.array([0.1, 0.3, -0.2]))
    H, Rv = ahrs_measurement(0.2, -0.1, e)
    Sigma0 = 0.1 * np.eye(3)
    for (N, M, T), tol in (((1, 2, 0.02), 1e-9), ((3, 2, 1.0), 1e-3)):
        g = observer_gain(F, H, GW, QW, Rv, Sigma0, T, N, M, method="structured")
        ref = kalman_bucy_reference(F, H, GW, QW, Rv, Sigma0, T)
        assert rel(g.L, ref.L) < tol


def test_structured_recursive_mode_tracks_kalman_bucy():
    """Recursive mode, 500 steps at 50 Hz with Sigma_{k+1} := Sigma (design note section 5)."""
    F = ahrs_jacobian(0.3, 0.2, np.array([0.2, -0.4, 0.5]))
    H, Rv = ahrs_measurement(0.3, 0.2, 4)
    Sigma0, dt, steps = np.diag([0.05, 0.05, 0.3]), 0.02, 500
    Sigma = Sigma0
    for _ in range(steps):
        g = observer_gain(F, H, GW, QW, Rv, Sigma, dt, 1, 2, method="structured")
        Sigma = g.Sigma
    ref = kalman_bucy_reference(F, H, GW, QW, Rv, Sigma0, steps * dt)
    assert rel(Sigma, ref.Sigma) < 1e-9
    assert rel(g.L, ref.L) < 1e-9


# ------------------------------------------------------------------------------------------------
# the derivation's steps
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("M", [1, 2, 3, 4])
def test_pade_coefficients(M):
    """g_k = c_k 2^k, c the numerator of the (M, M) Pade approximant of exp (scipy.interpolate.pade)."""
    p, q = pade([1.0 / math.factorial(k) for k in range(2 * M + 1)], M, M)
    c = p.coeffs[::-1] / q.coeffs[-1]  # ascending powers, normalised to q(0) = 1
    np.testing.assert_allclose(lq._pade_half_coefficients(M), c * 2.0 ** np.arange(M + 1), rtol=1e-12)
    # the denominator is the numerator at -z (diagonal Pade of exp)
    np.testing.assert_allclose(q.coeffs[::-1] / q.coeffs[-1], c * (-1.0) ** np.arange(M + 1), rtol=1e-12)


@pytest.mark.parametrize("M", [1, 2, 3, 4])
def test_gauss_runge_kutta_step_is_the_pade_relation(M):
    """Step 2: the M-stage Gauss-Legendre RK step of y' = Ham y satisfies Np y_0 = Nm y_1 with the
    solver's polynomials; the tableau is built here from the Gauss nodes (a_ij = integral_0^c_i l_j)."""
    x, w = legendre.leggauss(M)
    c, b = (x + 1) / 2, w / 2
    A = np.zeros((M, M))
    for j in range(M):
        others = np.delete(c, j)
        lj = np.poly1d(np.poly(others)) / np.prod(c[j] - others) if M > 1 else np.poly1d([1.0])
        A[:, j] = [np.polyint(lj)(ci) for ci in c]
    rng = np.random.default_rng(M)
    Z = 0.4 * rng.normal(size=(6, 6))  # h Ham
    I6 = np.eye(6)
    # y_1 = y_0 + sum_i b_i K_i, K = (I - A kron Z)^-1 (1 kron Z y_0)
    stage_map = np.linalg.solve(np.eye(6 * M) - np.kron(A, Z), np.kron(np.ones((M, 1)), Z))
    R_gauss = I6 + np.kron(b[None, :], I6) @ stage_map
    g = lq._pade_half_coefficients(M)
    Y = Z / 2
    Np = sum(g[k] * np.linalg.matrix_power(Y, k) for k in range(M + 1))
    Nm = sum(g[k] * np.linalg.matrix_power(-Y, k) for k in range(M + 1))
    np.testing.assert_allclose(Nm @ R_gauss, Np, atol=1e-13)


def test_recursive_closed_form():
    """N = 1, M = 2 closed form of the docstring, written out here with np.block and a dense solve."""
    rng = np.random.default_rng(5)
    F, H, Rv, Sigma0 = random_ahrs_case(rng, 4)
    dt = 0.02
    W = GW @ QW @ GW.T
    Y = (dt / 2) * np.block([[F.T, -H.T @ np.linalg.inv(Rv) @ H], [-W, -F]])
    Ev = np.eye(6) + Y @ Y / 3
    lhs = np.hstack([Ev[:, 3:] + Y[:, 3:], -(Ev[:, :3] - Y[:, :3] + (Ev[:, 3:] - Y[:, 3:]) @ Sigma0)])
    Sigma1 = np.linalg.solve(lhs, -(Ev[:, :3] + Y[:, :3]))[:3]
    g = observer_gain(F, H, GW, QW, Rv, Sigma0, dt, 1, 2, method="structured")
    gd = observer_gain(F, H, GW, QW, Rv, Sigma0, dt, 1, 2, method="dense")
    assert rel(g.Sigma, Sigma1) < TOL
    assert rel(gd.Sigma, Sigma1) < TOL


@pytest.mark.parametrize("h", [0.5, 1.9, 2.0, 2.1, 4.0])
def test_block_pulse_scalar_closed_form_through_a_pade_pole(h):
    """M = 1, x' = u, J = 1/2 integral (x^2 + u^2) on one block of width h: with x = x0 + a t,
    X = x0 + a h/2, U = a, minimising h/2 (X^2 + U^2) gives P_hf = h / (1 + h^2/4). At h = 2 the
    Hamiltonian eigenvalue h * 1 is the pole of the (1, 1) Pade approximant (2 + z)/(2 - z): the
    structured recursion forms no inverse of a Pade polynomial and stays exact there."""
    expected = h / (1 + h * h / 4)
    Ps = value_matrix(0.0, 1.0, 1.0, 1.0, 0.0, h, 1, 1, method="structured")
    Pd = value_matrix(0.0, 1.0, 1.0, 1.0, 0.0, h, 1, 1, method="dense")
    assert Ps[0, 0] == pytest.approx(expected, rel=1e-14)
    assert Pd[0, 0] == pytest.approx(expected, rel=1e-14)
