"""Tests of fusionkit.math.lq (design note bplpo-math.md, sections 3 to 5).

Independent values: closed-form optimal costs and trajectories, and the Riccati / Kalman-Bucy ODEs
integrated by scipy (riccati_reference, kalman_bucy_reference, themselves checked against closed forms).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusionkit.math import lq
from fusionkit.math.hybrid import hybrid_basis, project
from fusionkit.math.lq import (
    feedback_gain,
    kalman_bucy_reference,
    observer_gain,
    riccati_reference,
    solve_lq,
    value_matrix,
)
from fusionkit.units import STANDARD_GRAVITY

SQ2 = math.sqrt(2.0)
J_INTEGRATOR = math.tanh(1.0) / 2  # x' = u
J_DECAY = math.sinh(SQ2) / (2 * (SQ2 * math.cosh(SQ2) + math.sinh(SQ2)))  # x' = -x + u


# ------------------------------------------------------------------------------------------------
# model problems
# ------------------------------------------------------------------------------------------------


def tv_problem():
    """A three-state, two-input time-varying problem (every coefficient depends on t) with S != 0."""

    def F(t):
        return np.array(
            [[0.0, 1.0, 0.0], [-1.0 - 0.5 * np.sin(t), -0.2, 0.3 * t], [0.1, 0.0, -0.5 + 0.2 * np.cos(2 * t)]]
        )

    def G(t):
        return np.array([[0.0, 0.0], [1.0, 0.2 * t], [0.0, 1.0 + 0.1 * np.sin(t)]])

    def Wx(t):
        return np.diag([1.0 + 0.5 * t, 0.5, 1.0 + 0.2 * np.cos(t)])

    def Wu(t):
        return np.diag([0.1, 0.2 + 0.05 * t])

    return F, G, Wx, Wu, np.diag([2.0, 1.0, 0.5]), np.array([1.0, -0.5, 0.3]), 2.0


def tv_observer_model():
    """Time-varying 3-state, 2-output observer model."""

    def F(t):
        return np.array([[-0.5, 1.0 + 0.5 * np.sin(2 * t), 0.0], [-1.0, -0.3, 0.4 * np.cos(t)], [0.2 * t, 0.0, -0.8]])

    def H(t):
        return np.array([[1.0, 0.0, 0.3 * np.sin(t)], [0.0, 1.0 + 0.2 * np.cos(3 * t), 1.0]])

    Gw = np.array([[1.0, 0.0], [0.5, 1.0], [0.0, 0.3]])
    Qw = np.diag([0.4, 0.2])
    Rv = np.diag([0.3, 0.5])
    Sigma0 = np.diag([1.0, 2.0, 0.5]) + 0.1
    return F, H, Gw, Qw, Rv, Sigma0


def rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


# ------------------------------------------------------------------------------------------------
# references
# ------------------------------------------------------------------------------------------------


def test_riccati_reference_reproduces_closed_forms():
    assert riccati_reference(0.0, 1.0, 1.0, 1.0, 0.0, 1.0, x0=1.0).J == pytest.approx(J_INTEGRATOR, abs=1e-12)
    r = riccati_reference(-1.0, 1.0, 1.0, 1.0, 0.0, 1.0, x0=[1.0])
    assert r.J == pytest.approx(J_DECAY, abs=1e-12)
    assert r.K0[0, 0] == pytest.approx(2 * J_DECAY, abs=1e-12)  # Wu = G = 1, x0 = 1: K = P = 2 J
    assert riccati_reference(-1.0, 1.0, 1.0, 1.0, 0.0, 1.0).J is None


def test_kalman_bucy_reference_scalar_closed_form():
    # Sigma' = q - Sigma^2 / r (F = 0, H = 1): Sigma = sqrt(q r) tanh(t sqrt(q/r) + atanh(Sigma0/sqrt(q r)))
    q, r, s0, T = 0.5, 0.2, 0.1, 0.7
    ref = kalman_bucy_reference(0.0, 1.0, 1.0, q, r, s0, T)
    c = math.sqrt(q * r)
    expected = c * math.tanh(T * math.sqrt(q / r) + math.atanh(s0 / c))
    assert ref.Sigma[0, 0] == pytest.approx(expected, rel=1e-11)
    assert ref.L[0, 0] == pytest.approx(expected / r, rel=1e-11)


# ------------------------------------------------------------------------------------------------
# LQ: literature values
# ------------------------------------------------------------------------------------------------


def test_integrator_problem_value_and_trajectory():
    sol = solve_lq(0.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 8, 3)
    assert J_INTEGRATOR == pytest.approx(0.380797077978, abs=1e-12)
    assert sol.J == pytest.approx(J_INTEGRATOR, abs=1e-9)
    # optimal x = cosh(1 - t)/cosh 1, u = -sinh(1 - t)/cosh 1 (pointwise accuracy is O(h^M))
    t = np.linspace(0.0, 1.0, 21)
    np.testing.assert_allclose(sol.x(t)[:, 0], np.cosh(1 - t) / np.cosh(1), atol=3e-5)
    np.testing.assert_allclose(sol.u(t)[:, 0], -np.sinh(1 - t) / np.cosh(1), atol=3e-5)
    assert sol.x_tf[0] == pytest.approx(1 / np.cosh(1), abs=1e-8)
    assert sol.X.shape == (1, 24) and sol.U.shape == (1, 24) and sol.a.shape == (1, 24)
    assert sol.x(0.5).shape == (1,)


def test_decay_problem_datta_mohan():
    assert J_DECAY == pytest.approx(0.1929092981, abs=1e-10)
    assert solve_lq(-1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 8, 3).J == pytest.approx(J_DECAY, abs=1e-10)


def test_jacobson_lele_unconstrained():
    # J = integral (x1^2 + x2^2 + 0.005 u^2) without 1/2: Wx = 2 I, Wu = 0.01 in the 1/2 convention
    F = np.array([[0.0, 1.0], [0.0, -1.0]])
    G = np.array([[0.0], [1.0]])
    args = (F, G, 2 * np.eye(2), 0.01, np.zeros((2, 2)))
    assert solve_lq(*args, [0.0, -1.0], 1.0, 8, 3).J == pytest.approx(0.0693609437, abs=2e-10)
    assert riccati_reference(*args, 1.0, x0=[0.0, -1.0]).J == pytest.approx(0.0693609437, abs=1e-10)


# ------------------------------------------------------------------------------------------------
# LQ: time-varying, terminal cost, conventions
# ------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_time_varying_three_state_problem_matches_riccati():
    F, G, Wx, Wu, S, x0, tf = tv_problem()
    for Sx in (np.zeros((3, 3)), S):
        ref = riccati_reference(F, G, Wx, Wu, Sx, tf, x0=x0)
        sol = solve_lq(F, G, Wx, Wu, Sx, x0, tf, 8, 3)
        assert abs(sol.J / ref.J - 1) < 3e-7
        P_hf = value_matrix(F, G, Wx, Wu, Sx, tf, 8, 3)
        assert rel(P_hf, ref.P0) < 3e-7
        # the value-matrix identity and the explicitly evaluated cost agree
        assert 0.5 * x0 @ P_hf @ x0 == pytest.approx(sol.J, rel=1e-11)
    K0, P_hf = feedback_gain(F, G, Wx, Wu, S, tf, 8, 3)
    ref = riccati_reference(F, G, Wx, Wu, S, tf)
    assert K0.shape == (2, 3)
    assert rel(K0, ref.K0) < 1e-6


def test_time_varying_converges_at_order_2M():
    F, G, Wx, Wu, S, x0, tf = tv_problem()
    J_ref = riccati_reference(F, G, Wx, Wu, S, tf, x0=x0).J
    e = [abs(solve_lq(F, G, Wx, Wu, S, x0, tf, N, 3).J - J_ref) for N in (8, 16)]
    assert math.log2(e[0] / e[1]) == pytest.approx(6.0, abs=0.6)


def test_terminal_weight_constant_problem_matches_riccati_at_order_2M():
    """PAPER ERROR 2: with the exact endpoint the S != 0 cost keeps converging at O(h^(2M))."""
    F = np.array([[0.0, 1.0], [-2.0, -0.3]])
    G = np.array([[0.0], [1.0]])
    Wx, Wu, S, x0, tf = np.diag([1.0, 0.2]), 0.5, np.array([[3.0, 0.5], [0.5, 1.0]]), [1.0, 0.5], 1.5
    J_ref = riccati_reference(F, G, Wx, Wu, S, tf, x0=x0).J
    for M in (1, 2):
        e = [abs(solve_lq(F, G, Wx, Wu, S, x0, tf, N, M).J - J_ref) for N in (8, 16)]
        assert math.log2(e[0] / e[1]) == pytest.approx(2 * M, abs=0.6)
    sol = solve_lq(F, G, Wx, Wu, S, x0, tf, 8, 3)
    assert sol.J == pytest.approx(J_ref, rel=3e-9)
    # the endpoint is x0 + (tf/N) sum_n a_n0, literally
    np.testing.assert_allclose(sol.x_tf, np.array(x0) + (tf / 8) * sol.a[:, ::3].sum(axis=1), atol=1e-15)


def test_callable_with_constant_values_equals_constant_path():
    """The cached constant-coefficient template and the general time-varying assembly agree."""
    rng = np.random.default_rng(5)
    F, G = rng.normal(size=(3, 3)), rng.normal(size=(3, 2))
    Wx, Wu, S = np.eye(3) + 0.1, np.diag([0.5, 2.0]), np.diag([1.0, 2.0, 3.0])
    P_const = value_matrix(F, G, Wx, Wu, S, 1.5, 3, 2)
    P_tv = value_matrix(lambda t: F, lambda t: G, lambda t: Wx, lambda t: Wu, S, 1.5, 3, 2)
    np.testing.assert_allclose(P_const, P_tv, atol=1e-13)
    x0 = rng.normal(size=3)
    assert solve_lq(F, G, Wx, Wu, S, x0, 1.5, 3, 2).J == pytest.approx(0.5 * x0 @ P_const @ x0, rel=1e-12)


def test_state_coefficients_use_P_transpose():
    """X = (I kron P^T) a + x0 kron d1: check on x(t) = 1 + 2t - t^2 (x' of degree 1, exact at M = 3)."""
    N, M, tf = 3, 3, 1.0
    hb = hybrid_basis(N, M, tf)
    a = project(lambda t: 2.0 - 2.0 * t, N, M, tf)
    X_expected = project(lambda t: 1.0 + 2.0 * t - t**2, N, M, tf)
    np.testing.assert_allclose(hb.PT @ a + 1.0 * hb.d1, X_expected, atol=1e-13)
    assert np.max(np.abs(hb.P @ a + hb.d1 - X_expected)) > 0.1
    # and the solver's output satisfies the same relation
    sol = solve_lq(
        np.array([[0.0, 1.0], [-1.0, 0.0]]),
        np.array([[0.0], [1.0]]),
        np.eye(2),
        1.0,
        np.zeros((2, 2)),
        [1.0, 2.0],
        tf,
        N,
        M,
    )
    np.testing.assert_allclose(sol.X, sol.a @ hb.P + np.outer([1.0, 2.0], hb.d1), atol=1e-14)


# ------------------------------------------------------------------------------------------------
# LQ: convergence and gains
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("M, table_N3, table_N8", [(1, 7.4e-4, 1.0e-4), (2, 2.8e-6, 5.4e-8), (3, 4.4e-9, 1.2e-11)])
def test_convergence_order_and_table(M, table_N3, table_N8):
    """|J - J*| falls by 2^(2M) when N doubles, and the design note's table (x' = -x + u, exact J*)."""
    err = {N: abs(solve_lq(-1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, N, M).J - J_DECAY) for N in (3, 6, 8)}
    assert math.log2(err[3] / err[6]) == pytest.approx(2 * M, abs=0.6)
    assert err[3] == pytest.approx(table_N3, rel=0.05)
    assert err[8] == pytest.approx(table_N8, rel=0.1)


def test_gain_from_value_matrix_beats_reading_u0():
    """PAPER ERROR 3: K(0) = Wu^-1 G^T P_hf is O(h^(2M)); -u(0)/x0 only O(h^M)."""
    K0, P_hf = feedback_gain(-1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 3, 2)
    K_ref = riccati_reference(-1.0, 1.0, 1.0, 1.0, 0.0, 1.0).K0[0, 0]
    err_value = abs(K0[0, 0] / K_ref - 1)
    assert err_value < 1e-4
    assert err_value == pytest.approx(1.4e-5, rel=0.1)
    u0 = solve_lq(-1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 3, 2).u(0.0)[0]
    assert abs(-u0 / K_ref - 1) > 100 * err_value
    assert P_hf.shape == (1, 1) and P_hf[0, 0] == pytest.approx(K0[0, 0], rel=1e-14)


# ------------------------------------------------------------------------------------------------
# observer gain
# ------------------------------------------------------------------------------------------------


def test_observer_gain_time_varying_matches_kalman_bucy():
    F, H, Gw, Qw, Rv, Sigma0 = tv_observer_model()
    T = 2.0
    ref = kalman_bucy_reference(F, H, Gw, Qw, Rv, Sigma0, T)
    g = observer_gain(F, H, Gw, Qw, Rv, Sigma0, T, 8, 3)
    assert g.L.shape == (3, 2) and g.Sigma.shape == (3, 3)
    assert rel(g.L, ref.L) < 1e-6
    assert rel(g.Sigma, ref.Sigma) < 1e-6
    np.testing.assert_allclose(g.Sigma, g.Sigma.T, atol=0)
    coarse = observer_gain(F, H, Gw, Qw, Rv, Sigma0, T, 3, 2)
    assert 1e-5 < rel(coarse.L, ref.L) < 1e-3  # converging, and the test can tell the difference


def test_time_reversal_matters():
    """The dual problem without the time reversal (z' = F(tau)^T z) gives a wrong gain."""
    F, H, Gw, Qw, Rv, Sigma0 = tv_observer_model()
    T = 2.0
    ref = kalman_bucy_reference(F, H, Gw, Qw, Rv, Sigma0, T)
    P_wrong = value_matrix(lambda t: F(t).T, lambda t: H(t).T, Gw @ Qw @ Gw.T, Rv, Sigma0, T, 8, 3)
    L_wrong = P_wrong @ H(T).T @ np.linalg.inv(Rv)
    assert rel(L_wrong, ref.L) > 1e-2


def test_observer_recursive_constant_model_tracks_kalman_bucy():
    """Recursive mode: T = dt, N = 1, M = 2, Sigma_{k+1} := Sigma; 500 steps at 50 Hz."""
    F, H, Gw, Qw, Rv, Sigma0 = tv_observer_model()
    Fc, Hc, dt, steps = F(0.3), H(0.3), 0.02, 500
    Sigma = Sigma0
    for _ in range(steps):
        g = observer_gain(Fc, Hc, Gw, Qw, Rv, Sigma, dt, 1, 2)
        Sigma = g.Sigma
    ref = kalman_bucy_reference(Fc, Hc, Gw, Qw, Rv, Sigma0, steps * dt)
    assert rel(Sigma, ref.Sigma) < 1e-9
    assert rel(g.L, ref.L) < 1e-9


def test_observer_recursive_time_varying_model_tracks_kalman_bucy():
    F, H, Gw, Qw, Rv, Sigma0 = tv_observer_model()
    dt, steps = 0.02, 60
    Sigma = Sigma0
    for k in range(steps):
        tk = k * dt
        g = observer_gain(lambda s, tk=tk: F(tk + s), lambda s, tk=tk: H(tk + s), Gw, Qw, Rv, Sigma, dt, 1, 2)
        Sigma = g.Sigma
    ref = kalman_bucy_reference(F, H, Gw, Qw, Rv, Sigma0, steps * dt)
    assert rel(Sigma, ref.Sigma) < 1e-8
    assert rel(g.L, ref.L) < 1e-8


def test_observer_constant_path_is_horizon_independent_cache():
    """Recursive mode passes T = time since the last refresh, which jitters: the cached KKT pattern is
    per (N, M, l, e) (time scaling), so new T values neither rebuild it nor change the answer."""
    F, H, Gw, Qw, Rv, Sigma0 = tv_observer_model()
    Fc, Hc = F(0.1), H(0.1)
    observer_gain(Fc, Hc, Gw, Qw, Rv, Sigma0, 0.02, 1, 2, method="dense")
    misses = lq._template.cache_info().misses
    for T in 0.02 + 1e-5 * np.arange(1, 30):
        g = observer_gain(Fc, Hc, Gw, Qw, Rv, Sigma0, float(T), 1, 2, method="dense")
    assert lq._template.cache_info().misses == misses
    # same result as the general assembly on the unscaled horizon (callables take that path)
    g_general = observer_gain(lambda t: Fc, lambda t: Hc, Gw, Qw, Rv, Sigma0, float(T), 1, 2)
    np.testing.assert_allclose(g.Sigma, g_general.Sigma, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(g.L, g_general.L, rtol=1e-12, atol=1e-15)


def test_observer_sliding_mode_ahrs_sizes():
    """l = 3 states, e = 4 outputs: KKT 20 x 20 at (N, M) = (1, 2), 60 x 60 at (3, 2); gains vs KB."""
    F = np.array([[0.0, 0.3, 0.0], [-0.3, 0.0, 0.0], [0.1, 0.2, 0.0]])
    H = np.array([[0.0, -STANDARD_GRAVITY, 0.0], [STANDARD_GRAVITY, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    Gw, Qw = np.eye(3), np.diag([1.1e-3, 1.1e-3, 1.6e-1])
    Rv, Sigma0 = np.diag([0.05, 0.05, 0.05, 0.5]), 0.1 * np.eye(3)
    for (N, M, T), size in (((1, 2, 0.02), 20), ((3, 2, 1.0), 60)):
        assert lq._template(N, M, 3, 4).size == size
        g = observer_gain(F, H, Gw, Qw, Rv, Sigma0, T, N, M)
        ref = kalman_bucy_reference(F, H, Gw, Qw, Rv, Sigma0, T)
        assert g.L.shape == (3, 4)
        assert rel(g.L, ref.L) < 1e-3


# ------------------------------------------------------------------------------------------------
# argument checks
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"F": np.zeros((2, 3))}, r"^F must be square \(l, l\), got shape \(2, 3\)"),
        ({"G": np.zeros((3, 1))}, r"^G must have shape \(2, any\), got \(3, 1\)"),
        ({"Wx": np.eye(3)}, r"^Wx must have shape \(2, 2\), got \(3, 3\)"),
        ({"Wu": np.eye(2)}, r"^Wu must have shape \(1, 1\), got \(2, 2\)"),
        ({"S": np.eye(3)}, r"^S must have shape \(2, 2\), got \(3, 3\)"),
        ({"x0": [1.0, 2.0, 3.0]}, r"^x0 must be a finite vector of shape \(2,\)"),
        ({"F": lambda t: np.zeros((2, 2)) if t < 0.5 else np.zeros((3, 3))}, r"^F: .*one shape"),
        ({"F": np.array([[np.nan, 0], [0, 0]])}, r"^F must be finite"),
        ({"F": np.zeros((2, 2, 2))}, r"^F must be a 2-D array, got shape \(2, 2, 2\)"),
        ({"N": 0}, r"^N must be an integer >= 1, got 0"),
        ({"M": 1.5}, r"^M must be an integer >= 1, got 1.5"),
        ({"tf": -1.0}, r"^tf must be a finite real number > 0, got -1.0"),
        ({"Wu": np.zeros((1, 1))}, r"^Wu must be symmetric positive definite, got \[\[0.0\]\]"),
        ({"Wu": lambda t: -1.0}, r"^Wu\(t=0\) must be symmetric positive definite"),
    ],
)
def test_solve_lq_argument_errors(kwargs, match):
    args = {
        "F": np.zeros((2, 2)),
        "G": np.ones((2, 1)),
        "Wx": np.eye(2),
        "Wu": 1.0,
        "S": np.zeros((2, 2)),
        "x0": [1.0, 0.0],
        "tf": 1.0,
        "N": 2,
        "M": 2,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        solve_lq(**args)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"H": np.zeros((2, 2))}, r"^H must have shape \(e, 3\), got \(2, 2\)"),
        ({"Gw": np.eye(2)}, r"^Gw must have shape \(3, p\), got \(2, 2\)"),
        ({"Qw": np.eye(2)}, r"^Qw must have shape \(3, 3\), got \(2, 2\)"),
        ({"Rv": np.eye(3)}, r"^Rv must have shape \(2, 2\), got \(3, 3\)"),
        ({"Sigma0": np.eye(2)}, r"^Sigma0 must have shape \(3, 3\), got \(2, 2\)"),
        ({"T": 0.0}, r"^T must be a finite real number > 0, got 0.0"),
        ({"Rv": np.diag([1.0, -1.0])}, r"^Rv must be symmetric positive definite"),
    ],
)
def test_observer_gain_argument_errors(kwargs, match):
    args = {
        "F": np.zeros((3, 3)),
        "H": np.ones((2, 3)),
        "Gw": np.eye(3),
        "Qw": np.eye(3),
        "Rv": np.eye(2),
        "Sigma0": np.eye(3),
        "T": 0.1,
        "N": 1,
        "M": 2,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        observer_gain(**args)
