"""Tests of fusionkit.math.hybrid against independent values (design note bplpo-math.md, section 2).

The reference basis, Galerkin projections and integrals below are computed here by Gauss quadrature
with scipy's Legendre polynomials, independently of the module's closed forms.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
from scipy.special import eval_legendre

from fusionkit.math.hybrid import (
    HybridBasis,
    basis,
    evaluate,
    gram_matrix,
    hybrid_basis,
    integration_matrix,
    product_matrix,
    project,
)

CASES = [(1, 1, 1.0), (1, 2, 0.02), (3, 2, 1.0), (2, 3, 2.5), (4, 4, 0.7), (3, 5, 1.3)]


# ------------------------------------------------------------------------------------------------
# independent references
# ------------------------------------------------------------------------------------------------


def ref_basis(t: float, N: int, M: int, tf: float) -> np.ndarray:
    """b(t) straight from the definition, with the right end counted in the last block."""
    h = tf / N
    out = np.zeros(N * M)
    for n in range(1, N + 1):
        lo, hi = (n - 1) * h, n * h
        if lo <= t < hi or (n == N and t == tf):
            for m in range(M):
                out[(n - 1) * M + m] = eval_legendre(m, 2 * N * t / tf - 2 * n + 1)
    return out


def gauss_nodes(N: int, tf: float, nq: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Composite Gauss-Legendre nodes/weights on [0, tf] with the block edges as panel edges."""
    x, w = np.polynomial.legendre.leggauss(nq)
    h = tf / N
    t = np.concatenate([(k + (x + 1) / 2) * h for k in range(N)])
    wt = np.concatenate([w * h / 2 for _ in range(N)])
    return t, wt


def ref_integral_of_basis(t: float, N: int, M: int, tf: float, nq: int = 12) -> np.ndarray:
    """integral_0^t b(s) ds by Gauss quadrature on [0, t] split at the block edges."""
    x, w = np.polynomial.legendre.leggauss(nq)
    h = tf / N
    edges = [k * h for k in range(N + 1) if k * h < t] + [t]
    total = np.zeros(N * M)
    for lo, hi in itertools.pairwise(edges):
        if hi <= lo:
            continue
        s = lo + (x + 1) / 2 * (hi - lo)
        total += sum(wi * (hi - lo) / 2 * ref_basis(si, N, M, tf) for si, wi in zip(s, w))
    return total


def ref_gram(N: int, M: int, tf: float) -> np.ndarray:
    t, w = gauss_nodes(N, tf)
    B = np.array([ref_basis(ti, N, M, tf) for ti in t])
    return (B * w[:, None]).T @ B


# ------------------------------------------------------------------------------------------------
# argument checks
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "args, name",
    [
        ((0, 2, 1.0), "N"),
        ((2, 0, 1.0), "M"),
        ((2.5, 2, 1.0), "N"),
        ((True, 2, 1.0), "N"),
        ((2, 2, 0.0), "tf"),
        ((2, 2, -1.0), "tf"),
        ((2, 2, math.nan), "tf"),
        ((2, 2, math.inf), "tf"),
        ((2, 2, "1"), "tf"),
    ],
)
def test_arguments_are_validated_with_name_and_value(args, name):
    for fn in (integration_matrix, gram_matrix, HybridBasis, hybrid_basis):
        with pytest.raises(ValueError, match=rf"^{name} must be .*got {args[['N', 'M', 'tf'].index(name)]!r}"):
            fn(*args)
    with pytest.raises(ValueError, match=rf"^{name} must be"):
        basis(0.5, *args)


def test_basis_rejects_times_outside_horizon_and_bad_shapes():
    with pytest.raises(ValueError, match=r"t must lie in \[0, tf\]"):
        basis(1.5, 2, 2, 1.0)
    with pytest.raises(ValueError, match=r"t must lie in"):
        basis([-0.1, 0.2], 2, 2, 1.0)
    with pytest.raises(ValueError, match=r"t must be a scalar or a 1-D array"):
        basis(np.zeros((2, 2)), 2, 2, 1.0)
    with pytest.raises(ValueError, match=r"c must have shape \(N\*M,\) = \(6,\)"):
        product_matrix(np.zeros(5), 3, 2)
    with pytest.raises(ValueError, match=r"f must be a callable"):
        project(3.0, 2, 2, 1.0)
    with pytest.raises(ValueError, match=r"n_quad must be an integer >= 1, got 0"):
        project(np.sin, 2, 2, 1.0, n_quad=0)


# ------------------------------------------------------------------------------------------------
# basis
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("N, M, tf", CASES)
def test_basis_matches_definition_scalar_and_vectorised(N, M, tf):
    rng = np.random.default_rng(N * 10 + M)
    t = np.concatenate([rng.uniform(0, tf, 25), np.arange(N + 1) * tf / N])
    B = basis(t, N, M, tf)
    assert B.shape == (t.size, N * M)
    ref = np.array([ref_basis(ti, N, M, tf) for ti in t])
    np.testing.assert_allclose(B, ref, atol=1e-12)
    for ti in t[:5]:
        b = basis(float(ti), N, M, tf)
        assert b.shape == (N * M,)
        np.testing.assert_allclose(b, ref_basis(ti, N, M, tf), atol=1e-12)


def test_basis_block_major_order():
    # N=2, M=3 at t in block 2: entries 3..5 are P0, P1, P2 of the local variable
    t, tf = 0.8, 1.0
    tau = 2 * 2 * t / tf - 2 * 2 + 1
    np.testing.assert_allclose(basis(t, 2, 3, tf), [0, 0, 0, 1, tau, (3 * tau**2 - 1) / 2], atol=1e-15)


# ------------------------------------------------------------------------------------------------
# integration matrix
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("N, M, tf", CASES)
def test_integration_matrix_equals_galerkin_projection(N, M, tf):
    t, w = gauss_nodes(N, tf)
    B = np.array([ref_basis(ti, N, M, tf) for ti in t])
    IB = np.array([ref_integral_of_basis(ti, N, M, tf) for ti in t])
    P_ref = ((IB * w[:, None]).T @ B) @ np.linalg.inv(ref_gram(N, M, tf))
    np.testing.assert_allclose(integration_matrix(N, M, tf), P_ref, atol=1e-12 * max(1.0, tf))


def test_integration_matrix_diagonal_factor_is_tf_over_2N_not_paper_tf_over_N():
    # PAPER ERROR 1: E carries tf/(2N); the printed tf/N would make P[0, 0] = h.
    N, M, tf = 4, 3, 2.0
    P = integration_matrix(N, M, tf)
    h = tf / N
    np.testing.assert_allclose(P[:3, :3], h / 2 * np.array([[1, 1, 0], [-1 / 3, 0, 1 / 3], [0, -1 / 5, 0]]), atol=1e-15)
    # H = (tf/N) e1 e1^T on every block above the diagonal, zero below
    for i in range(N):
        for j in range(N):
            blk = P[i * M : (i + 1) * M, j * M : (j + 1) * M]
            if j > i:
                expected = np.zeros((M, M))
                expected[0, 0] = h
                np.testing.assert_array_equal(blk, expected)
            elif j < i:
                assert not blk.any()


@pytest.mark.parametrize("N, M, tf", CASES)
def test_pointwise_residual_is_the_dropped_legendre_term(N, M, tf):
    """P b(t) - integral_0^t b = -(h/2) P_M(tau) / (2M - 1) in row (n, M-1) of t's block n, 0 elsewhere."""
    h = tf / N
    P = integration_matrix(N, M, tf)
    rng = np.random.default_rng(7)
    for t in rng.uniform(0, tf, 12):
        n = min(int(t // h), N - 1)
        tau = 2 * t / h - 2 * n - 1
        expected = np.zeros(N * M)
        expected[n * M + M - 1] = -(h / 2) * eval_legendre(M, tau) / (2 * M - 1)
        residual = P @ basis(t, N, M, tf) - ref_integral_of_basis(t, N, M, tf)
        np.testing.assert_allclose(residual, expected, atol=1e-13)


@pytest.mark.parametrize("N, M, tf", [(1, 2, 1.0), (3, 3, 1.0), (2, 5, 2.0), (4, 4, 0.5)])
def test_polynomials_are_integrated_exactly(N, M, tf):
    """f of degree <= M-2: P^T c are the exact coefficients of integral_0^t f; degree <= M-1: end_row."""
    rng = np.random.default_rng(3)
    hb = hybrid_basis(N, M, tf)
    if M >= 2:
        poly = np.polynomial.Polynomial(rng.normal(size=M - 1))  # degree M-2
        c = project(poly, N, M, tf)
        integral = poly.integ()  # antiderivative with value 0 at t = 0
        coef_int = hb.PT @ c
        t = np.linspace(0, tf, 17)
        np.testing.assert_allclose(evaluate(coef_int, t, N, M, tf), integral(t), atol=1e-12)
        np.testing.assert_allclose(coef_int, project(integral, N, M, tf), atol=1e-12)
    poly = np.polynomial.Polynomial(rng.normal(size=M))  # degree M-1
    c = project(poly, N, M, tf)
    antideriv = poly.integ()
    assert hb.end_row @ c == pytest.approx(antideriv(tf) - antideriv(0.0), abs=1e-12)


def _solve_decay(P: np.ndarray, hb: HybridBasis) -> tuple[float, float]:
    """x' = -x, x(0) = 1: a = coefficients of x', X = P^T a + d1, a = -X. Returns (exact end, b(tf)^T X)."""
    n = hb.size
    a = np.linalg.solve(np.eye(n) + P.T, -hb.d1)
    X = P.T @ a + hb.d1
    return 1.0 + hb.end_row @ a, hb.b_end @ X


def _paper_P(N: int, M: int, tf: float) -> np.ndarray:
    """The integration matrix as printed (E with tf/N, i.e. twice ours); H unchanged."""
    P = integration_matrix(N, M, tf).copy()
    for n in range(N):
        P[n * M : (n + 1) * M, n * M : (n + 1) * M] *= 2.0
    return P


@pytest.mark.parametrize("M", [1, 2, 3])
def test_decay_ode_converges_to_exp_minus_one(M):
    exact = math.exp(-1.0)
    errs = []
    for N in (3, 6):
        hb = hybrid_basis(N, M, 1.0)
        x_end, _ = _solve_decay(hb.P, hb)
        errs.append(abs(x_end - exact))
    assert errs[1] < errs[0]
    assert math.log2(errs[0] / errs[1]) == pytest.approx(2 * M, abs=0.6)
    assert errs[1] < {1: 1e-3, 2: 1e-6, 3: 1e-10}[M]


def test_decay_ode_fails_with_the_paper_factor():
    """PAPER ERROR 1 documented: with E = tf/N * [...] x(1) = 0.279 at N=3, M=2, and only O(h) after."""
    hb = hybrid_basis(3, 2, 1.0)
    _, x_b_end = _solve_decay(_paper_P(3, 2, 1.0), hb)
    assert x_b_end == pytest.approx(0.279, abs=5e-4)
    x_end_ok, _ = _solve_decay(hb.P, hb)
    assert abs(x_end_ok - math.exp(-1)) < 1e-5
    # refining does not rescue it: first order at best, for any M
    for M in (2, 3):
        errs = [abs(_solve_decay(_paper_P(N, M, 1.0), hybrid_basis(N, M, 1.0))[0] - math.exp(-1)) for N in (6, 12)]
        assert errs[1] > 1e-2
        assert math.log2(errs[0] / errs[1]) < 1.2


# ------------------------------------------------------------------------------------------------
# Gram and product matrices
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("N, M, tf", CASES)
def test_gram_matrix(N, M, tf):
    np.testing.assert_allclose(gram_matrix(N, M, tf), ref_gram(N, M, tf), atol=1e-13)
    T = (tf / N) * np.diag(1.0 / (2 * np.arange(M) + 1))
    np.testing.assert_allclose(gram_matrix(N, M, tf)[:M, :M], T, rtol=1e-15)


@pytest.mark.parametrize("N, M, tf", CASES)
def test_product_matrix_equals_galerkin_projection(N, M, tf):
    rng = np.random.default_rng(N + 100 * M)
    c = rng.normal(size=N * M)
    t, w = gauss_nodes(N, tf)
    B = np.array([ref_basis(ti, N, M, tf) for ti in t])
    BBc = B * (B @ c)[:, None]  # rows: b(t) b(t)^T c
    C_ref = ((BBc * w[:, None]).T @ B) @ np.linalg.inv(ref_gram(N, M, tf))
    np.testing.assert_allclose(product_matrix(c, N, M), C_ref, atol=1e-12)


def test_product_matrix_closed_forms():
    c0, c1, c2 = 0.7, -1.3, 2.1
    np.testing.assert_allclose(product_matrix(np.array([c0, c1]), 1, 2), [[c0, c1], [c1 / 3, c0]], atol=1e-15)
    np.testing.assert_allclose(
        product_matrix(np.array([c0, c1, c2]), 1, 3),
        [[c0, c1, c2], [c1 / 3, c0 + 2 * c2 / 5, 2 * c1 / 3], [c2 / 5, 2 * c1 / 5, c0 + 2 * c2 / 7]],
        atol=1e-15,
    )
    # block diagonal, one block per coefficient block
    c = np.array([1.0, 2.0, 3.0, 4.0])
    C = product_matrix(c, 2, 2)
    np.testing.assert_allclose(C, [[1, 2, 0, 0], [2 / 3, 1, 0, 0], [0, 0, 3, 4], [0, 0, 4 / 3, 3]], atol=1e-15)


def test_product_coefficients_of_a_product_of_polynomials():
    """C~(c_f)^T c_g are the exact coefficients of f g when deg f + deg g <= M - 1."""
    N, M, tf = 3, 4, 1.5
    f = np.polynomial.Polynomial([0.5, -1.0])
    g = np.polynomial.Polynomial([1.0, 0.3, 2.0])
    cf, cg = project(f, N, M, tf), project(g, N, M, tf)
    np.testing.assert_allclose(product_matrix(cf, N, M).T @ cg, project(f * g, N, M, tf), atol=1e-12)
    # and the identity C~ L_M = (C~ L_M)^T used for the weighted Gram operator
    CL = product_matrix(cf, N, M) @ gram_matrix(N, M, tf)
    np.testing.assert_allclose(CL, CL.T, atol=1e-14)


# ------------------------------------------------------------------------------------------------
# projection and the cached bundle
# ------------------------------------------------------------------------------------------------


def test_project_scalar_vector_and_matrix_valued():
    N, M, tf = 3, 3, 1.2
    poly = np.polynomial.Polynomial([1.0, -2.0, 0.5])  # degree M-1: represented exactly
    c = project(poly, N, M, tf)
    assert c.shape == (N * M,)
    t = np.linspace(0, tf, 13)
    np.testing.assert_allclose(evaluate(c, t, N, M, tf), poly(t), atol=1e-12)

    cv = project(lambda s: np.array([s, s**2]), N, M, tf)
    assert cv.shape == (N * M, 2)
    np.testing.assert_allclose(evaluate(cv, t, N, M, tf), np.stack([t, t**2], axis=1), atol=1e-12)

    cm = project(lambda s: np.array([[1.0, s], [s**2, 2.0]]), N, M, tf)
    assert cm.shape == (N * M, 2, 2)
    np.testing.assert_allclose(evaluate(cm, 0.5, N, M, tf), [[1, 0.5], [0.25, 2]], atol=1e-12)

    # a smooth non-polynomial f: the projection error is the truncation error, small and converging
    e = [np.max(np.abs(evaluate(project(np.exp, n, 3, 1.0), t / tf, n, 3, 1.0) - np.exp(t / tf))) for n in (2, 4)]
    assert e[1] < e[0] / 6 and e[1] < 1e-3  # pointwise O(h^M): about 8 per halving at M = 3

    with pytest.raises(ValueError, match="f must return values of one shape"):
        project(lambda s: np.zeros(2) if s < 0.5 else np.zeros(3), 2, 2, 1.0)


def test_hybrid_basis_caches_consistent_read_only_pieces():
    N, M, tf = 3, 2, 1.5
    hb = hybrid_basis(N, M, tf)
    assert hybrid_basis(N, M, tf) is hb
    assert hybrid_basis(np.int64(3), 2, np.float64(1.5)) is hb
    assert hb.size == 6 and hb.h == pytest.approx(0.5)
    np.testing.assert_array_equal(hb.P, integration_matrix(N, M, tf))
    np.testing.assert_array_equal(hb.PT, hb.P.T)
    np.testing.assert_array_equal(hb.L, gram_matrix(N, M, tf))
    np.testing.assert_allclose(hb.d1, project(lambda t: 1.0, N, M, tf), atol=1e-14)
    np.testing.assert_array_equal(hb.b0, basis(0.0, N, M, tf))
    np.testing.assert_array_equal(hb.b_end, basis(tf, N, M, tf))
    np.testing.assert_allclose(hb.end_row, hb.L @ hb.d1, atol=1e-15)
    np.testing.assert_allclose(hb.end_row, [0.5, 0, 0.5, 0, 0.5, 0])
    for arr in (hb.P, hb.PT, hb.L, hb.L_diag, hb.d1, hb.b0, hb.b_end, hb.end_row):
        assert not arr.flags.writeable
    with pytest.raises(ValueError):
        hb.P[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        hb.N = 4
