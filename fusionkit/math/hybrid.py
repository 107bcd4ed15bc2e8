"""Hybrid functions: block-pulse functions times shifted Legendre polynomials.

Reference: docs/bplpo-math.md, section 2 (Keighobadi et al., ISA Transactions 2021,
section 3.3).

On ``[0, tf)`` with ``N`` blocks of width ``h = tf / N`` and ``M`` Legendre orders::

    b_nm(t) = P_m(2 N t / tf - 2 n + 1)   for (n - 1) h <= t < n h,  0 elsewhere,
    n = 1..N,  m = 0..M-1.

Conventions used throughout fusionkit:

* ``b(t)`` is ordered block-major, ``[b_10 .. b_1,M-1, b_20, ..., b_N,M-1]``, length ``N M``. In code the
  block index is 0-based: entry ``n * M + m`` is ``b_(n+1),m``.
* A scalar function is represented by a coefficient column ``c`` (shape ``(N M,)``) with
  ``f(t) ~= c^T b(t)``. A vector- or matrix-valued function has coefficients of shape ``(N M, *shape)``.
* The right end ``t = tf`` is counted in the last block (the blocks are half-open otherwise), so
  ``b(tf)`` is defined and equals the left limit.

Operational matrices (all ``(N M, N M)``):

* ``P`` (integration): ``integral_0^t b(s) ds ~= P b(t)``; coefficients of ``integral_0^t f`` are ``P^T c``.
* ``L_M`` (Gram): ``integral_0^tf b b^T dt``.
* ``C~(c)`` (product): ``b(t) b(t)^T c ~= C~(c) b(t)``; coefficients of ``f(t) g(t)`` are ``C~(c_f)^T c_g``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property, lru_cache
from numbers import Integral, Real
from typing import Any

import numpy as np
from numpy.polynomial import legendre as _legendre

__all__ = [
    "HybridBasis",
    "basis",
    "evaluate",
    "gram_matrix",
    "hybrid_basis",
    "integration_matrix",
    "product_matrix",
    "project",
]

# Extra Gauss points per block in `project` beyond M: exact for f of polynomial degree <= M + 2*16 - 1
# on each block, and spectrally accurate for smooth f.
_DEFAULT_EXTRA_QUAD = 16


# ----------------------------------------------------------------------------------------------
# argument checks
# ----------------------------------------------------------------------------------------------


def _check_count(name: str, value: Any) -> int:
    """Validate a block count / order: a true integer >= 1 (bools rejected)."""
    if type(value) is int and value >= 1:  # fast path (called every estimator step); bool is not int here
        return value
    if isinstance(value, bool) or not isinstance(value, Integral) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _check_horizon(name: str, value: Any) -> float:
    """Validate a horizon: a finite real number > 0."""
    if type(value) is float and 0.0 < value < math.inf:  # fast path, as in _check_count
        return value
    if isinstance(value, bool) or not isinstance(value, Real) or not (math.isfinite(value) and float(value) > 0):
        raise ValueError(f"{name} must be a finite real number > 0, got {value!r}")
    return float(value)


def _check_all(N: Any, M: Any, tf: Any) -> tuple[int, int, float]:
    return _check_count("N", N), _check_count("M", M), _check_horizon("tf", tf)


def _readonly(a: np.ndarray) -> np.ndarray:
    """Mark a cached array read-only so that no caller can corrupt the cache in place."""
    a.setflags(write=False)
    return a


# ----------------------------------------------------------------------------------------------
# the basis
# ----------------------------------------------------------------------------------------------


def basis(t: float | np.ndarray, N: int, M: int, tf: float) -> np.ndarray:
    """Hybrid basis vector ``b(t)``.

    Parameters
    ----------
    t : float or 1-D array, in ``[0, tf]`` (values within ``1e-12 tf`` outside are clipped).
    N, M : number of blocks and of Legendre orders, integers >= 1.
    tf : horizon > 0.

    Returns
    -------
    ndarray, shape ``(N M,)`` for scalar ``t``, ``(len(t), N M)`` for a 1-D array; block-major order.
    """
    N, M, tf = _check_all(N, M, tf)
    t_arr = np.asarray(t, dtype=float)
    if t_arr.ndim > 1:
        raise ValueError(f"t must be a scalar or a 1-D array, got an array of shape {t_arr.shape}")
    tt = np.atleast_1d(t_arr)
    tol = 1e-12 * tf
    if not np.all(np.isfinite(tt)) or np.any(tt < -tol) or np.any(tt > tf + tol):
        bad = tt[~(np.isfinite(tt) & (tt >= -tol) & (tt <= tf + tol))][0]
        raise ValueError(f"t must lie in [0, tf] = [0, {tf!r}], got {bad!r}")
    tt = np.clip(tt, 0.0, tf)
    h = tf / N
    q = tt / h
    r = np.rint(q)
    # A nominal block edge k*tf/N computed in floating point may land an ulp below k*h; count it in
    # block k+1 as the half-open convention intends (b is discontinuous there, so this is a tie-break).
    q = np.where(np.abs(q - r) <= 4.0 * np.finfo(float).eps * np.maximum(r, 1.0), r, np.floor(q))
    n = np.minimum(q.astype(np.intp), N - 1)  # t = tf belongs to the last block
    tau = np.clip(2.0 * tt / h - 2.0 * n - 1.0, -1.0, 1.0)  # local variable on [-1, 1]
    vals = _legendre.legvander(tau, M - 1)  # (len(t), M): P_0..P_{M-1}(tau)
    out = np.zeros((tt.size, N, M))
    out[np.arange(tt.size), n, :] = vals
    out = out.reshape(tt.size, N * M)
    return out[0] if t_arr.ndim == 0 else out


def evaluate(coeffs: np.ndarray, t: float | np.ndarray, N: int, M: int, tf: float) -> np.ndarray:
    """Evaluate a function from its coefficients: ``f(t) = b(t)^T coeffs``.

    ``coeffs`` has shape ``(N M, *shape)``; the result has shape ``shape`` for scalar ``t`` and
    ``(len(t), *shape)`` for a 1-D ``t``.
    """
    c = np.asarray(coeffs, dtype=float)
    N, M, tf = _check_all(N, M, tf)
    if c.ndim < 1 or c.shape[0] != N * M:
        raise ValueError(f"coeffs must have leading dimension N*M = {N * M}, got shape {c.shape}")
    b = basis(t, N, M, tf)
    return np.tensordot(b, c, axes=([-1], [0]))


# ----------------------------------------------------------------------------------------------
# operational matrices
# ----------------------------------------------------------------------------------------------


def _integration_block(M: int, h: float) -> np.ndarray:
    """Diagonal block E (M x M) of the integration matrix for block width h.

    Row m holds the Legendre expansion of ``integral_-1^tau P_m``, scaled by ``h / 2``:
    row 0 is ``P_0 + P_1``; row m >= 1 is ``(P_{m+1} - P_{m-1}) / (2m + 1)``. The ``P_M`` term of the
    last row falls outside the basis and is dropped (that is the method's truncation).
    """
    E = np.zeros((M, M))
    E[0, 0] = 1.0
    if M > 1:
        E[0, 1] = 1.0
        m = np.arange(1, M)
        E[m, m - 1] = -1.0 / (2 * m + 1)
        m = np.arange(1, M - 1)
        E[m, m + 1] = 1.0 / (2 * m + 1)
    return (h / 2.0) * E


def integration_matrix(N: int, M: int, tf: float) -> np.ndarray:
    """Integration operational matrix ``P`` (``N M x N M``): ``integral_0^t b(s) ds ~= P b(t)``.

    Block upper triangular with ``E`` on the diagonal and ``H = (tf/N) e_1 e_1^T`` on every block above
    it (a full earlier block contributes its whole integral ``h`` through ``b_n0`` only).

    ``E = tf/(2N) * [[1, 1, 0, ...], [-1/3, 0, 1/3, 0, ...], [0, -1/5, 0, 1/5, ...], ..., [..., -1/(2M-1), 0]]``.

    PAPER ERROR 1: the paper prints ``E`` with the factor ``tf/N``. The correct factor is ``tf/(2N)``
    (the local variable runs over ``[-1, 1]``, twice the block width in units of ``h``). With ``tf/N``
    the scheme does not converge: ``x' = -x, x(0) = 1`` on ``[0, 1]`` gives ``x(1) = 0.279`` instead of
    ``exp(-1) = 0.368``. The paper's ``H`` block (its ``L``) is right.

    The coefficients of ``integral_0^t f`` are ``P^T c`` when ``f = c^T b``.
    """
    N, M, tf = _check_all(N, M, tf)
    h = tf / N
    E = _integration_block(M, h)
    Hblk = np.zeros((M, M))
    Hblk[0, 0] = h
    return np.kron(np.eye(N), E) + np.kron(np.triu(np.ones((N, N)), 1), Hblk)


def gram_matrix(N: int, M: int, tf: float) -> np.ndarray:
    """Gram matrix ``L_M = integral_0^tf b b^T dt = blockdiag(T, ..., T)``, ``T = (tf/N) diag(1, 1/3, ..., 1/(2M-1))``.

    Shape ``(N M, N M)``. (The paper's ``L_M`` is right.)
    """
    N, M, tf = _check_all(N, M, tf)
    return np.diag(_gram_diagonal(N, M, tf))


def _gram_diagonal(N: int, M: int, tf: float) -> np.ndarray:
    return np.tile((tf / N) / (2.0 * np.arange(M) + 1.0), N)


@lru_cache(maxsize=32)
def _triple_tensor(M: int) -> np.ndarray:
    """``T[i, j, k] = (2j + 1)/2 * integral_-1^1 P_i P_j P_k``, shape ``(M, M, M)``, read-only.

    Gauss-Legendre with 2M points is exact for the degree ``3(M - 1)`` integrand.
    """
    x, w = _legendre.leggauss(2 * M)
    V = _legendre.legvander(x, M - 1)  # (2M, M)
    T = np.einsum("q,qi,qj,qk->ijk", w, V, V, V)
    T *= ((2.0 * np.arange(M) + 1.0) / 2.0)[None, :, None]
    return _readonly(T)


def _product_blocks(c: np.ndarray, N: int, M: int) -> np.ndarray:
    """Diagonal blocks of ``C~(c)``: shape ``(N, M, M)``, block n = ``sum_k c_nk T[:, :, k]``."""
    return np.einsum("ijk,nk->nij", _triple_tensor(M), c.reshape(N, M))


def _block_diag(blocks: np.ndarray) -> np.ndarray:
    """Assemble ``(N, M, M)`` blocks into an ``(N M, N M)`` block-diagonal matrix."""
    N, M, _ = blocks.shape
    out = np.zeros((N, M, N, M))
    idx = np.arange(N)
    out[idx, :, idx, :] = blocks  # advanced indices first: assigned array is (n, i, j)
    return out.reshape(N * M, N * M)


def product_matrix(c: np.ndarray, N: int, M: int) -> np.ndarray:
    """Product operational matrix ``C~(c)`` (``N M x N M``, block diagonal): ``b b^T c ~= C~ b``.

    Block n: ``(C~_n)_ij = (2j + 1)/2 * sum_k c_nk integral_-1^1 P_i P_j P_k``. Closed forms:
    M = 2: ``[[c0, c1], [c1/3, c0]]``; M = 3: ``[[c0, c1, c2], [c1/3, c0 + 2c2/5, 2c1/3],
    [c2/5, 2c1/5, c0 + 2c2/7]]``.

    If ``f = c^T b`` and ``g = d^T b`` then the Galerkin coefficients of ``f g`` are exactly
    ``C~(c)^T d``, and ``integral_0^tf g f k = d^T C~(c) L_M e`` exactly for ``k = e^T b``.
    The block width does not enter (it cancels), hence no ``tf`` argument.
    """
    N, M = _check_count("N", N), _check_count("M", M)
    c = np.asarray(c, dtype=float)
    if c.shape != (N * M,):
        raise ValueError(f"c must have shape (N*M,) = ({N * M},), got {c.shape}")
    return _block_diag(_product_blocks(c, N, M))


def project(f: Callable[[float], Any], N: int, M: int, tf: float, n_quad: int | None = None) -> np.ndarray:
    """Coefficients of ``f`` on the hybrid basis (``L2`` projection).

    ``c_nm = (2m + 1)/2 * integral_-1^1 f(t(tau)) P_m(tau) d tau`` on each block, by ``n_quad``-point
    Gauss-Legendre quadrature per block (default ``M + 16``: exact for polynomial ``f`` up to degree
    ``M + 31`` per block).

    Parameters
    ----------
    f : callable of a float ``t`` returning a scalar or an array of a fixed shape.
    n_quad : Gauss points per block, integer >= 1.

    Returns
    -------
    ndarray of shape ``(N M,)`` for scalar ``f``, ``(N M, *shape)`` for array-valued ``f``.
    """
    N, M, tf = _check_all(N, M, tf)
    if not callable(f):  # ValueError like every other argument check here (fusionkit convention)
        raise ValueError(f"f must be a callable of t, got {type(f).__name__}")  # noqa: TRY004
    nq = M + _DEFAULT_EXTRA_QUAD if n_quad is None else _check_count("n_quad", n_quad)
    x, w = _legendre.leggauss(nq)
    h = tf / N
    times = (np.arange(N)[:, None] + (x[None, :] + 1.0) / 2.0) * h  # (N, nq)
    vals = [np.asarray(f(float(ti)), dtype=float) for ti in times.ravel()]
    shape = vals[0].shape
    for ti, v in zip(times.ravel(), vals):
        if v.shape != shape:
            raise ValueError(
                f"f must return values of one shape; got {shape} at t={times.flat[0]!r} and {v.shape} at t={ti!r}"
            )
    V = np.stack(vals).reshape(N, nq, -1)  # (N, nq, size)
    weights = w[:, None] * _legendre.legvander(x, M - 1) * ((2.0 * np.arange(M) + 1.0) / 2.0)  # (nq, M)
    coef = np.einsum("qm,nqs->nms", weights, V)
    return coef.reshape((N * M,) + shape)


# ----------------------------------------------------------------------------------------------
# cached bundle
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HybridBasis:
    """Hybrid basis on ``[0, tf]`` with cached operational matrices (all read-only arrays).

    Build it through :func:`hybrid_basis` to share one instance per ``(N, M, tf)``.

    Attributes (cached on first use)
    --------------------------------
    P : ``(N M, N M)`` integration matrix (see :func:`integration_matrix`).
    PT : ``P^T``.
    L : ``(N M, N M)`` Gram matrix ``L_M``; ``L_diag`` its diagonal.
    d1 : ``(N M,)`` coefficients of the constant 1 (1 at every ``m = 0`` entry).
    b0 : ``(N M,)`` ``b(0)``.
    b_end : ``(N M,)`` ``b(tf)`` (left limit).
    end_row : ``(N M,)`` ``integral_0^tf b dt = L_M d1`` (``h`` at every ``m = 0`` entry). With it the
        terminal value of ``x = x0 + integral x'`` is exact: ``x(tf) = x0 + end_row . a`` (PAPER ERROR 2,
        see :mod:`fusionkit.math.lq`), whereas ``b(tf)^T P^T a`` re-introduces the truncated ``P_M`` term.
    """

    N: int
    M: int
    tf: float

    def __post_init__(self) -> None:
        N, M, tf = _check_all(self.N, self.M, self.tf)
        # normalise numpy scalars so that equal bases hash equally
        object.__setattr__(self, "N", N)
        object.__setattr__(self, "M", M)
        object.__setattr__(self, "tf", tf)

    @property
    def size(self) -> int:
        """Number of basis functions ``N M``."""
        return self.N * self.M

    @property
    def h(self) -> float:
        """Block width ``tf / N``."""
        return self.tf / self.N

    @cached_property
    def P(self) -> np.ndarray:
        return _readonly(integration_matrix(self.N, self.M, self.tf))

    @cached_property
    def PT(self) -> np.ndarray:
        return _readonly(np.ascontiguousarray(self.P.T))

    @cached_property
    def L_diag(self) -> np.ndarray:
        return _readonly(_gram_diagonal(self.N, self.M, self.tf))

    @cached_property
    def L(self) -> np.ndarray:
        return _readonly(np.diag(self.L_diag))

    @cached_property
    def d1(self) -> np.ndarray:
        d = np.zeros((self.N, self.M))
        d[:, 0] = 1.0
        return _readonly(d.ravel())

    @cached_property
    def b0(self) -> np.ndarray:
        return _readonly(basis(0.0, self.N, self.M, self.tf))

    @cached_property
    def b_end(self) -> np.ndarray:
        return _readonly(basis(self.tf, self.N, self.M, self.tf))

    @cached_property
    def end_row(self) -> np.ndarray:
        return _readonly(self.L_diag * self.d1)

    def basis(self, t: float | np.ndarray) -> np.ndarray:
        """``b(t)``; see :func:`basis`."""
        return basis(t, self.N, self.M, self.tf)

    def evaluate(self, coeffs: np.ndarray, t: float | np.ndarray) -> np.ndarray:
        """``b(t)^T coeffs``; see :func:`evaluate`."""
        return evaluate(coeffs, t, self.N, self.M, self.tf)

    def project(self, f: Callable[[float], Any], n_quad: int | None = None) -> np.ndarray:
        """Coefficients of ``f``; see :func:`project`."""
        return project(f, self.N, self.M, self.tf, n_quad)

    def product_matrix(self, c: np.ndarray) -> np.ndarray:
        """``C~(c)``; see :func:`product_matrix`."""
        return product_matrix(c, self.N, self.M)


@lru_cache(maxsize=128)
def _hybrid_basis_cached(N: int, M: int, tf: float) -> HybridBasis:
    return HybridBasis(N, M, tf)


def hybrid_basis(N: int, M: int, tf: float) -> HybridBasis:
    """Shared :class:`HybridBasis` for ``(N, M, tf)`` (LRU-cached, so repeated calls are free)."""
    N, M, tf = _check_all(N, M, tf)
    return _hybrid_basis_cached(N, M, tf)
