"""Finite-horizon linear-quadratic problems and observer gains by hybrid functions.

Reference: docs/bplpo-math.md, sections 3 to 5 (Keighobadi et al., ISA Transactions 2021,
sections 3.1 to 3.6).

Problem (the "1/2 convention")::

    x' = F(t) x + G(t) u,   x(0) = x0,   t in [0, tf],
    J  = 1/2 x(tf)^T S x(tf) + 1/2 integral_0^tf (x^T Wx x + u^T Wu u) dt.

Shapes: ``x`` has ``l`` entries, ``u`` has ``q``; ``F (l, l)``, ``G (l, q)``, ``Wx (l, l)``, ``Wu (q, q)``,
``S (l, l)``, ``x0 (l,)``. ``F, G, Wx, Wu`` may each be a constant array or a callable of ``t`` returning
one (time-varying); ``S`` and ``x0`` are constant. A scalar is accepted for a 1 x 1 matrix. The weights
enter only through their symmetric parts (they are symmetrised, which leaves ``J`` unchanged).

Discretisation (``n = N M`` basis functions, see :mod:`fusionkit.math.hybrid`):

* unknowns ``a`` (``l n``, coefficients of ``x'``), ``U`` (``q n``), multipliers ``lam`` (``l n``);
  stacked vectors are component-major: ``a = [a_1; ...; a_l]`` with ``x_i'(t) ~= a_i^T b(t)``;
* ``X = Pi a + D``, ``Pi = I_l kron P^T``, ``D = x0 kron d1`` (``x_i = x0_i + integral x_i'`` has
  coefficients ``P^T a_i + x0_i d1``: the transpose because coefficient vectors multiply ``b`` from the
  left; checked numerically in tests/math/test_lq.py);
* dynamics (paper Eq. 74): ``(F~ Pi - I) a + G~ U + F~ D = 0``, where ``F~`` has blocks
  ``C~(f_ij)^T`` (product matrices of the entries' coefficients; ``F kron I`` when ``F`` is constant);
* cost: ``1/2 X^T Qb X + 1/2 U^T Rb U + 1/2 x(tf)^T S x(tf)`` with ``Qb`` blocks ``C~(w_ij) L_M``
  (``Wx kron L_M`` when constant), exact for the represented functions;
* PAPER ERROR 2: the terminal state is ``x(tf) = x0 + (tf/N) sum_n a_n0`` (the exact integral of the
  represented ``x'``), not ``b(tf)^T X`` as printed: the latter brings the truncated ``P_M`` term of the
  integration matrix back and limits the accuracy to ``O(h^M)`` (``O(h)`` in the cost) when ``S != 0``;
  the exact endpoint keeps ``|J - J*| = O(h^(2M))``;
* stationarity (paper Eq. 81) gives one symmetric indefinite KKT system::

      [[Pi^T Qb Pi + Wt^T S Wt,  0,   A^T],   [a  ]   [-(Pi^T Qb D + Wt^T S x0)]
       [0,                       Rb,  B^T], * [U  ] = [0                       ]
       [A,                       B,   0  ]]   [lam]   [-F~ D                   ]

  with ``A = F~ Pi - I``, ``B = G~``, ``Wt = I_l kron end_row`` (so ``x(tf) = x0 + Wt a``).
  Size ``(2 l + q) N M``.

PAPER ERROR 3 (gain extraction): the paper's ``u = K_o [0; -x]`` is undefined as printed. The solution is
linear in ``x0``; solving the KKT system for the ``l`` unit vectors ``x0 = e_i`` (one factorisation,
``l`` right-hand sides) gives the value matrix ``P_hf`` with ``J = 1/2 x0^T P_hf x0`` (``O(h^(2M))``
accurate), and ``K(0) = Wu(0)^-1 G(0)^T P_hf`` (``u(0) = -K(0) x0``). Reading ``K`` off ``u(0)``
converges only at ``O(h^M)``.

Structured solver: for constant ``F, G, Wx, Wu`` the KKT system decouples into N identical blocks
(block-pulse structure of ``P``), each of which is one Gauss-Legendre collocation step, i.e. a diagonal
Pade step of the Hamiltonian system; ``value_matrix``, ``feedback_gain`` and ``observer_gain`` use that
recursion by default (``method="structured"``: N solves of size 2 l) and the KKT system with
``method="dense"``. Derivation in the notes above ``_value_matrix_structured``.

Observer (section 4, duality with time reversal): see :func:`observer_gain`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from .hybrid import (
    HybridBasis,
    _check_count,
    _check_horizon,
    _readonly,
    _triple_tensor,
    hybrid_basis,
)

__all__ = [
    "KalmanBucyReference",
    "LQSolution",
    "ObserverGain",
    "RiccatiReference",
    "feedback_gain",
    "kalman_bucy_reference",
    "observer_gain",
    "riccati_reference",
    "solve_lq",
    "value_matrix",
]

MatrixArg = np.ndarray | float | Callable[[float], Any]


# ----------------------------------------------------------------------------------------------
# argument handling
# ----------------------------------------------------------------------------------------------


def _as_matrix(name: str, value: Any) -> np.ndarray:
    """Constant 2-D float array (a scalar becomes 1 x 1); ValueError naming ``name`` otherwise."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a 2-D array of numbers, got {value!r}") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {arr!r}")
    return arr


@dataclass(frozen=True)
class _Coef:
    """A matrix coefficient of the problem: constant (``const``) or time-varying (``func``)."""

    name: str
    const: np.ndarray | None
    func: Callable[[float], Any] | None
    shape: tuple[int, int]

    def at(self, t: float) -> np.ndarray:
        """Value at time ``t`` as a 2-D array."""
        return self.const if self.func is None else _as_matrix(f"{self.name}(t={t!r})", self.func(t))

    def coefficients(self, hb: HybridBasis) -> np.ndarray:
        """Hybrid coefficients of a time-varying entry, shape ``(N M, rows, cols)``."""
        assert self.func is not None
        try:
            c = hb.project(lambda t: _as_matrix(f"{self.name}(t={t!r})", self.func(t)))
        except ValueError as exc:
            raise ValueError(f"{self.name}: {exc}") from exc
        if c.shape[1:] != self.shape:
            raise ValueError(f"{self.name}(t) must keep the shape {self.shape}, got {c.shape[1:]}")
        return c


def _coef(name: str, value: MatrixArg, shape: tuple[int | None, int | None], symmetric: bool = False) -> _Coef:
    """Normalise ``value`` (array or callable of t) and check its shape; ``None`` = any size."""
    if callable(value):
        v0 = _as_matrix(f"{name}(t=0)", value(0.0))
        func = value
        if symmetric:
            func = _symmetrised(value, name)
        c = _Coef(name, None, func, v0.shape)
    else:
        arr = _as_matrix(name, value)
        if symmetric:
            arr = 0.5 * (arr + arr.T)
        c = _Coef(name, arr, None, arr.shape)
    if any(want is not None and want != got for want, got in zip(shape, c.shape)):
        raise ValueError(f"{name} must have shape {_shape_str(shape)}, got {c.shape}")
    if symmetric and c.shape[0] != c.shape[1]:
        raise ValueError(f"{name} must be square, got shape {c.shape}")
    return c


def _symmetrised(func: Callable[[float], Any], name: str) -> Callable[[float], np.ndarray]:
    def sym(t: float) -> np.ndarray:
        m = _as_matrix(f"{name}(t={t!r})", func(t))
        return 0.5 * (m + m.T)

    return sym


def _shape_str(shape: tuple[int | None, int | None]) -> str:
    return "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"


def _as_vector(name: str, value: Any, size: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a vector of {size} numbers, got {value!r}") from exc
    arr = arr.reshape(1) if arr.ndim == 0 else arr
    if arr.shape != (size,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be a finite vector of shape ({size},), got {arr!r}")
    return arr


def _basis(N: Any, M: Any, tf: Any, tf_name: str = "tf") -> HybridBasis:
    return hybrid_basis(_check_count("N", N), _check_count("M", M), _check_horizon(tf_name, tf))


@dataclass(frozen=True)
class _Problem:
    """A validated LQ problem: ``F (l, l)``, ``G (l, q)``, ``Wx (l, l)``, ``Wu (q, q)``, ``S (l, l)``."""

    F: _Coef
    G: _Coef
    Wx: _Coef
    Wu: _Coef
    S: np.ndarray

    @property
    def l(self) -> int:
        return self.F.shape[0]

    @property
    def q(self) -> int:
        return self.G.shape[1]


def _problem(F: MatrixArg, G: MatrixArg, Wx: MatrixArg, Wu: MatrixArg, S: Any) -> _Problem:
    Fc = _coef("F", F, (None, None))
    if Fc.shape[0] != Fc.shape[1]:
        raise ValueError(f"F must be square (l, l), got shape {Fc.shape}")
    l = Fc.shape[0]
    Gc = _coef("G", G, (l, None))
    q = Gc.shape[1]
    Wxc = _coef("Wx", Wx, (l, l), symmetric=True)
    Wuc = _coef("Wu", Wu, (q, q), symmetric=True)
    Sm = _as_matrix("S", S)
    if Sm.shape != (l, l):
        raise ValueError(f"S must have shape ({l}, {l}), got {Sm.shape}")
    _check_positive_definite("Wu" if Wuc.func is None else "Wu(t=0)", Wuc.at(0.0))
    return _Problem(Fc, Gc, Wxc, Wuc, 0.5 * (Sm + Sm.T))


@lru_cache(maxsize=16)
def _spd_inverse_cached(name: str, data: bytes, e: int) -> np.ndarray:
    W = np.frombuffer(data, dtype=float).reshape(e, e)
    _check_positive_definite(name, W)
    return _readonly(np.linalg.inv(W))


def _spd_inverse(name: str, W: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive definite matrix, checked; cached on its bytes because the
    measurement covariance is normally the same at every estimator step (saves two LAPACK calls)."""
    W = np.ascontiguousarray(W, dtype=float)
    return _spd_inverse_cached(name, W.tobytes(), W.shape[0])


def _check_positive_definite(name: str, W: np.ndarray) -> None:
    """The control (dual: measurement) weight must be positive definite for the problem to be regular."""
    try:
        np.linalg.cholesky(W)
    except np.linalg.LinAlgError:
        raise ValueError(f"{name} must be symmetric positive definite, got {W.tolist()!r}") from None


# ----------------------------------------------------------------------------------------------
# KKT assembly
# ----------------------------------------------------------------------------------------------


def _kron(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Kronecker product of two 2-D arrays by one broadcast multiply.

    ``numpy.kron`` handles any dimensionality, and its generality costs call overhead that dominates on the
    small matrices of the general assembly, called once per solve.
    """
    (r1, c1), (r2, c2) = A.shape, B.shape
    return (A[:, None, :, None] * B[None, :, None, :]).reshape(r1 * r2, c1 * c2)


@dataclass(frozen=True)
class _Structure:
    """Pieces that depend only on ``(N, M, tf, l)``: cached, read-only."""

    hb: HybridBasis
    Pi: np.ndarray  # (l n, l n)  I_l kron P^T
    Dm: np.ndarray  # (l n, l)    I_l kron d1   (D = Dm x0)
    Wt: np.ndarray  # (l, l n)    I_l kron end_row   (x(tf) = x0 + Wt a)
    PLPT: np.ndarray  # (n, n)      P L_M P^T      (Pi^T (W kron L) Pi = W kron PLPT)
    PLd1: np.ndarray  # (n, 1)      P L_M d1       (Pi^T (W kron L) Dm = W kron PLd1)
    d1col: np.ndarray  # (n, 1)
    wwT: np.ndarray  # (n, n)      end_row end_row^T
    wcol: np.ndarray  # (n, 1)
    I_n: np.ndarray  # (n, n)


@lru_cache(maxsize=128)
def _structure(hb: HybridBasis, l: int) -> _Structure:
    n = hb.size
    I_l = np.eye(l)
    w = hb.end_row
    return _Structure(
        hb=hb,
        Pi=_readonly(_kron(I_l, hb.PT)),
        Dm=_readonly(_kron(I_l, hb.d1[:, None])),
        Wt=_readonly(_kron(I_l, w[None, :])),
        PLPT=_readonly(hb.P @ hb.L @ hb.PT),
        PLd1=_readonly((hb.P @ (hb.L_diag * hb.d1))[:, None]),
        d1col=_readonly(hb.d1[:, None].copy()),
        wwT=_readonly(np.outer(w, w)),
        wcol=_readonly(w[:, None].copy()),
        I_n=_readonly(np.eye(n)),
    )


def _multiplication_operator(coef: np.ndarray, hb: HybridBasis) -> np.ndarray:
    """Operator of ``y -> g(t) y`` on coefficients, for a matrix function ``g`` (rows r, cols c).

    ``coef`` has shape ``(N M, r, c)``. Returns ``(r n, c n)`` with block ``(p, k)`` equal to
    ``C~(g_pk)^T`` (block diagonal over the N blocks), so that the coefficients of ``sum_k g_pk y_k``
    are ``sum_k C~(g_pk)^T Y_k`` (exact Galerkin projection of the product).
    """
    N, M = hb.N, hb.M
    r, c = coef.shape[1:]
    cn = coef.reshape(N, M, r, c)
    # blocks[p, k, nb, j, i] = (C~(g_pk)_nb)_ij, i.e. the transposed block
    blocks = np.einsum("ijm,nmpk->pknji", _triple_tensor(M), cn)
    out = np.zeros((r, N, M, c, N, M))
    idx = np.arange(N)
    out[:, idx, :, :, idx, :] = blocks.transpose(2, 0, 3, 1, 4)  # assigned array is (nb, p, j, k, i)
    return out.reshape(r * N * M, c * N * M)


def _weight_operator(coef: np.ndarray, hb: HybridBasis) -> np.ndarray:
    """Gram-type operator ``Qb`` with ``integral y^T W(t) y dt = Y^T Qb Y`` (blocks ``C~(w_pk) L_M``).

    ``C~ L_M = L_M C~^T``, so ``Qb = (I kron L_M) * multiplication operator``: a row scaling.
    """
    r = coef.shape[1]
    return np.tile(hb.L_diag, r)[:, None] * _multiplication_operator(coef, hb)


@dataclass(frozen=True)
class _KKT:
    """Assembled KKT system of one problem, for right-hand sides ``R @ x0s``.

    K : ``(size, size)`` KKT matrix, ``size = (2 l + q) n``, unknowns ``[a; U; lam]``.
    R : ``(size, l)`` right-hand side per unit initial state.
    R0 : ``(l, l)`` cost of the zero-control, zero-derivative part: ``Dm^T Qb Dm + S``.
    Qb, Rb : ``(l n, l n)``, ``(q n, q n)`` state / control Gram operators (only for the explicit cost).
    """

    K: np.ndarray
    R: np.ndarray
    R0: np.ndarray
    Qb: np.ndarray | None
    Rb: np.ndarray | None


def _assemble(prob: _Problem, hb: HybridBasis, with_gram: bool = True, identity: float = 1.0) -> _KKT:
    """Assemble the KKT system of paper Eq. 74-81 (module docstring) with exact endpoint.

    ``identity`` scales the ``-I`` of ``A = F~ Pi - I``; 0 gives the part linear in the data (used to
    build the constant-coefficient template without cancellation error).
    """
    l, q, n = prob.l, prob.q, hb.size
    st = _structure(hb, l)
    F, G, Wx, Wu, S = prob.F, prob.G, prob.Wx, prob.Wu, prob.S

    # dynamics: A = F~ Pi - I, F~ D = (F~ Dm) x0
    if F.func is None:
        FPi = _kron(F.const, hb.PT)  # (F kron I)(I kron P^T)
        FDm = _kron(F.const, st.d1col)  # (F kron I)(I kron d1)
    else:
        Ft = _multiplication_operator(F.coefficients(hb), hb)
        FPi = Ft @ st.Pi
        FDm = Ft @ st.Dm
    A = FPi
    A[np.diag_indices(l * n)] -= identity
    B = _kron(G.const, st.I_n) if G.func is None else _multiplication_operator(G.coefficients(hb), hb)

    # state cost: Qb and its pull-backs through X = Pi a + Dm x0
    if Wx.func is None:
        Qb = _kron(Wx.const, hb.L) if with_gram else None
        PiQPi = _kron(Wx.const, st.PLPT)
        PiQDm = _kron(Wx.const, st.PLd1)
        R0 = hb.tf * Wx.const + S  # Dm^T (Wx kron L) Dm = Wx d1^T L d1 = tf Wx
    else:
        Qb = _weight_operator(Wx.coefficients(hb), hb)
        Qb = 0.5 * (Qb + Qb.T)  # symmetric in exact arithmetic; remove round-off
        QDm = Qb @ st.Dm
        PiQPi = st.Pi.T @ (Qb @ st.Pi)
        PiQDm = st.Pi.T @ QDm
        R0 = st.Dm.T @ QDm + S
    if Wu.func is None:
        Rb = _kron(Wu.const, hb.L)
    else:
        Rb = _weight_operator(Wu.coefficients(hb), hb)
        Rb = 0.5 * (Rb + Rb.T)

    # terminal cost with the exact endpoint x(tf) = x0 + Wt a (PAPER ERROR 2)
    WSW = _kron(S, st.wwT)
    WS = _kron(S, st.wcol)

    ln, qn = l * n, q * n
    size = 2 * ln + qn
    K = np.zeros((size, size))
    K[:ln, :ln] = PiQPi + WSW
    K[:ln, ln + qn :] = A.T
    K[ln : ln + qn, ln : ln + qn] = Rb
    K[ln : ln + qn, ln + qn :] = B.T
    K[ln + qn :, :ln] = A
    K[ln + qn :, ln : ln + qn] = B
    R = np.zeros((size, l))
    R[:ln] = -(PiQDm + WS)
    R[ln + qn :] = -FDm
    return _KKT(K=K, R=R, R0=R0, Qb=Qb, Rb=Rb if with_gram else None)


def _solve(K: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(K, rhs)
    except np.linalg.LinAlgError as exc:
        raise ValueError("the hybrid-function KKT system is singular; check that Wu is positive definite") from exc


def _value_from_solution(kkt_R: np.ndarray, R0: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Value matrix from the unit-x0 solutions ``z`` (size, l) of ``K z = R``.

    For the QP  min 1/2 z^T Hq z + z^T C x0 + 1/2 x0^T R0 x0  s.t.  E z = -D x0, the KKT equations give
    ``z^T Hq z = -z^T C x0 + x0^T D^T lam``, hence ``J* = 1/2 x0^T (R0 - R^T z) x0`` with
    ``R = -[C; 0; D]``. One (l x size)(size x l) product instead of re-evaluating the cost.
    """
    V = R0 - kkt_R.T @ z
    return 0.5 * (V + V.T)


# --- constant-coefficient fast path -----------------------------------------------------------
#
# Time scaling: with t = h s (h = tf/N) the problem (F, G, Wx, Wu, S) on [0, tf] becomes
# (h F, h G, h Wx, h Wu, S) on [0, N], with the same optimal cost for every x0, and the hybrid
# discretisation maps exactly (b_nm is a function of t/h). So the constant-coefficient KKT system is
# assembled on the normalised horizon tf = N (block width 1) and its pattern depends only on
# (N, M, l, q), not on the horizon. That matters in recursive mode, where T is the time since the last
# gain refresh and changes from call to call with timestamp jitter.


@dataclass(frozen=True)
class _Template:
    """``[K | R]`` as an affine function of the constant data, built once per ``(N, M, l, q)``.

    ``theta = [vec F, vec G, vec Wx, vec Wu, vec S, 1]`` (data of the normalised problem, block width 1);
    ``[K | R].flat[flat] += theta[param] * coef``. Generated from :func:`_assemble` itself (at unit
    data), so it cannot drift from the readable path.
    """

    flat: np.ndarray
    param: np.ndarray
    coef: np.ndarray
    size: int
    l: int
    q: int


@lru_cache(maxsize=64)
def _template(N: int, M: int, l: int, q: int) -> _Template:
    hb = hybrid_basis(N, M, float(N))  # normalised horizon: block width 1
    shapes = [(l, l), (l, q), (l, l), (q, q), (l, l)]
    n_par = sum(r * c for r, c in shapes)

    def assembled(theta: np.ndarray, identity: float) -> np.ndarray:
        mats, k = [], 0
        for r, c in shapes:
            mats.append(theta[k : k + r * c].reshape(r, c))
            k += r * c
        F, G, Wx, Wu, S = mats
        prob = _Problem(
            _Coef("F", F, None, (l, l)),
            _Coef("G", G, None, (l, q)),
            _Coef("Wx", Wx, None, (l, l)),
            _Coef("Wu", Wu, None, (q, q)),
            S,
        )
        kkt = _assemble(prob, hb, with_gram=False, identity=identity)
        return np.hstack([kkt.K, kkt.R]).ravel()

    base = assembled(np.zeros(n_par), 1.0)  # the data-independent part: the -I blocks
    flats, params, coefs = [np.flatnonzero(base)], [np.full(np.count_nonzero(base), n_par)], [base[base != 0]]
    for p in range(n_par):
        # the assembly is affine in the data: each entry enters linearly, no products of entries
        d = assembled(np.eye(n_par)[p], 0.0)
        nz = np.flatnonzero(d)
        flats.append(nz)
        params.append(np.full(nz.size, p))
        coefs.append(d[nz])
    size = (2 * l + q) * hb.size
    return _Template(
        flat=_readonly(np.concatenate(flats)),
        param=_readonly(np.concatenate(params)),
        coef=_readonly(np.concatenate(coefs)),
        size=size,
        l=l,
        q=q,
    )


def _value_matrix_constant(
    F: np.ndarray, G: np.ndarray, Wx: np.ndarray, Wu: np.ndarray, S: np.ndarray, N: int, M: int, tf: float
) -> np.ndarray:
    """Value matrix for constant (already symmetrised) data: cached template, one scatter, one solve."""
    l, q = G.shape
    tp = _template(N, M, l, q)
    h = tf / N
    # the normalised problem (time-scaling note above); R0 = N (h Wx) + S = tf Wx + S
    theta = np.concatenate([(h * F).ravel(), (h * G).ravel(), (h * Wx).ravel(), (h * Wu).ravel(), S.ravel(), (1.0,)])
    size = tp.size
    KR = np.bincount(tp.flat, weights=theta[tp.param] * tp.coef, minlength=size * (size + l))
    KR = KR.reshape(size, size + l)
    R = KR[:, size:]
    z = _solve(np.ascontiguousarray(KR[:, :size]), R)  # a strided view is much slower in threaded OpenBLAS
    return _value_from_solution(R, tf * Wx + S, z)


# --- structured solver (constant coefficients) ------------------------------------------------
#
# Derivation (checked numerically against the dense KKT in tests/math/test_lq_structured.py; the steps
# to port are in _value_matrix_structured's docstring).
#
# 1. Block decoupling. P = I_N kron E + (strictly upper ones) kron H with H = h e1 e1^T. Writing a, X, U
#    as l x NM matrices with block columns a_n, X_n, U_n (l x M, e x M), X = a P + x0 d1^T reads
#        X_n = a_n E + x_{n-1} e1^T,    x_n = x_{n-1} + h a_n e1   (x_0 = x0, x_N = x(tf) exactly),
#    because H only carries each earlier block's integral forward. With constant data F~ = F kron I,
#    Qb = Wx kron L_M and Rb = Wu kron L_M are block diagonal, so the dynamics and the cost are sums of
#    one and the same block function of (x_{n-1}, a_n, U_n): the KKT system is the optimality system of
#    an N-stage discrete LQ problem in the block-start states x_n (l entries). Eliminating a_n, U_n and
#    the block's multipliers stage by stage (dynamic programming, exact for this QP) gives a backward
#    recursion V_{n-1} = Phi(V_n), V_N = S, and P_hf = V_0.
# 2. One block is one Gauss-Legendre collocation step. The block dynamics (I - F kron E^T) vec a_n =
#    (F kron e1) x_{n-1} + (G kron I_M) vec U_n say Proj_{M-1}(x' - F x - G u) = 0 on the block, for
#    x = x_{n-1} + integral a_n of degree M: the degree-M residual is a multiple of P_M, i.e. it vanishes
#    at the M Gauss nodes (roots of P_M). Also Proj_{M-1} x = x at those nodes, so the block's cost
#    terms are the M-node Gauss quadratures of x^T Wx x and u^T Wu u (exact, degree 2M - 2). The block
#    is therefore the M-stage Gauss Runge-Kutta discretisation with stage controls; for a symplectic
#    scheme with positive weights the discrete costate follows the same scheme (Hager, Numer. Math. 87,
#    2000), so the block's optimality conditions are the Gauss step on the Hamiltonian system
#        y' = Ham y,  y = [x; lam],  Ham = [[F, -G Wu^-1 G^T], [-Wx, -F^T]],  lam = V x,
#    and for constant Ham the Gauss step is the diagonal (M, M) Pade approximant of exp(h Ham):
#        Np y_{n-1} = Nm y_n,   Np = sum_k c_k (h Ham)^k,  Nm = sum_k c_k (-h Ham)^k,
#        c_k = (2M - k)! M! / ((2M)! k! (M - k)!).
# 3. With lam_n = V_n x_n and lam_{n-1} = V_{n-1} x_{n-1}, the block relation is linear in the pair
#    (V_{n-1}, T_n), T_n: x_{n-1} -> x_n:
#        [Np[:, l:],  -(Nm[:, :l] + Nm[:, l:] V_n)] [V_{n-1}; T_n] = -Np[:, :l]
#    one 2l x 2l solve with l right-hand sides per block. No inverse of Np or Nm is formed, so the
#    recursion stays defined when h eig(Ham) hits a pole of the Pade approximant (the dense KKT is
#    regular there too; checked at h = 2 for M = 1).
# So the (2 l + q) N M KKT system reduces to N solves of size 2 l (6 for the AHRS, independent of the
# number of measurements q = e, which enters only through the l x l product G Wu^-1 G^T).
# Round-off: at the AHRS sizes and rates the two paths agree to 2e-13 (tests). On stiff random blocks
# (h max|F_ij| of 1 to 6) they differed by up to 4e-11; against a 40-digit solution of the same KKT
# system (mpmath, a one-off check, not in the tests) the structured error was up to 4e-11 and the
# dense one up to 1.4e-11, neither path more accurate in every case.

_METHODS = ("dense", "structured")


def _check_method(method: Any) -> str:
    if method not in _METHODS:  # a str compare; also rejects non-str values
        raise ValueError(f"method must be one of {_METHODS!r}, got {method!r}")
    return method


@lru_cache(maxsize=16)
def _pade_half_coefficients(M: int) -> tuple[float, ...]:
    """``c_k 2^k`` for ``k = 0..M``: the (M, M) Pade coefficients of ``exp`` in powers of ``Y = Z/2``.

    ``c_k = (2M - k)! M! / ((2M)! k! (M - k)!)`` (numerator of the diagonal Pade approximant of
    ``exp(z)``); working in ``Y = (h/2) Ham`` makes the first two coefficients exactly 1. M = 1: (1, 1);
    M = 2: (1, 1, 1/3); M = 3: (1, 1, 2/5, 1/15).
    """
    f = math.factorial
    return tuple(f(2 * M - k) * f(M) * 2**k / (f(2 * M) * f(k) * f(M - k)) for k in range(M + 1))


def _small_solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A^-1 B`` by LAPACK dgesv (LU with partial pivoting).

    At the AHRS sizes (6 x 6, 3 right-hand sides) the time is call overhead, not flops, and LAPACK's
    dgesv called directly has less of it than ``numpy.linalg.solve``.
    """
    from scipy.linalg.lapack import dgesv as _dgesv  # scipy only when a gain is computed (CLI start-up)

    _, _, x, info = _dgesv(A, B)
    if info != 0:
        raise ValueError(
            "the structured block system is singular (exactly, in floating point); "
            "check that Wu is positive definite, or use method='dense'"
        )
    return x


def _value_matrix_structured(
    F: np.ndarray, GRG: np.ndarray, Wx: np.ndarray, S: np.ndarray, N: int, M: int, tf: float
) -> np.ndarray:
    """Value matrix ``P_hf`` of the constant-coefficient problem without the KKT system.

    Equal (to round-off) to the dense KKT solution of the same hybrid-function problem; derivation in
    the comment above. Inputs: ``F (l, l)``, ``GRG = G Wu^-1 G^T (l, l)`` (dual problem: ``H^T Rv^-1 H``
    with ``F`` replaced by the model's ``F^T``), symmetric ``Wx``, ``S``; ``N`` blocks, ``M`` orders,
    horizon ``tf``. Only ``h = tf / N`` enters (time scaling).

    Algorithm (small dense operations; ``l2 = 2 l``):

    1. ``Y = (h/2) [[F, -GRG], [-Wx, -F^T]]``                         (l2 x l2)
    2. ``Ev = sum_{k even} g_k Y^k``, ``Od = sum_{k odd} g_k Y^k`` with ``g = _pade_half_coefficients(M)``
       (M - 1 products of l2 x l2 matrices); ``Np = Ev + Od``, ``Nm = Ev - Od``.
       M = 2: ``Ev = I + Y Y / 3``, ``Od = Y``.
    3. ``V = S``; repeat N times (blocks n = N..1):
         ``Bm = Nm[:, :l] + Nm[:, l:] V``                              (l2 x l product)
         ``A = [Np[:, l:], -Bm]``                                       (l2 x l2)
         solve ``A Z = -Np[:, :l]`` (LU, partial pivoting, l right-hand sides); ``V = Z[:l]``
         (``Z[l:]`` is the block's closed-loop state map, not needed).
       Then ``V = (V + V^T) / 2``: V is symmetric in exact arithmetic, the solves leave round-off.
       (The code carries ``W = -V``, solving ``[Np[:, l:], -Nm[:, :l] + Nm[:, l:] W] [W'; -T] =
       Np[:, :l]``, which is the same system with both unknown blocks negated and saves the
       negations.)
    4. ``P_hf = V``.

    Recursive observer mode (N = 1, M = 2, ``tf = dt``, ``S = Sigma_k``) in closed form:
    ``Y = (dt/2) [[F^T, -H^T Rv^-1 H], [-W, -F]]``, ``Ev = I + Y^2/3``,
    ``[Ev[:, l:] + Y[:, l:],  -(Ev[:, :l] - Y[:, :l] + (Ev[:, l:] - Y[:, l:]) Sigma_k)] [Sigma_{k+1}; T] =
    -(Ev[:, :l] + Y[:, :l])``: one 6 x 6 product, one 6 x 3 product and one 6 x 6 solve for l = 3,
    against the 20 x 20 KKT solve (e = 4).
    """
    l = F.shape[0]
    l2 = 2 * l
    g = _pade_half_coefficients(M)
    # Y = (h/2) Ham: plain block copies and one multiply by the signed scale (scalar ufuncs with out=
    # slices cost several times an array-array operation here)
    Y = np.empty((l2, l2))
    Y[:l, :l] = F
    Y[:l, l:] = GRG
    Y[l:, :l] = Wx
    Y[l:, l:] = F.T
    Y *= _hamiltonian_signs(l) * (0.5 * tf / N)
    # even and odd parts of the Pade polynomial in Y (g_0 = g_1 = 1)
    Od = Y
    Ev = _identity(l2)
    Yk = Y
    for k in range(2, M + 1):
        Yk = Yk @ Y
        if k % 2 == 0:
            Ev = Ev + g[k] * Yk
        else:
            Od = Od + g[k] * Yk
    Np = Ev + Od
    Nm_x_neg = Od[:, :l] - Ev[:, :l]  # -Nm[:, :l]
    Nm_lam = Ev[:, l:] - Od[:, l:]  # Nm[:, l:]
    # The block system [Np_lam, -(Nm_x + Nm_lam V)] [V_{n-1}; T_n] = -Np_x is solved for the negated
    # unknowns, [Np_lam, -Nm_x + Nm_lam W] [W_{n-1}; -T_n] = Np_x with W = -V, so that no block needs
    # a separate negation and the solution feeds the next block as it is.
    A = np.empty((l2, l2))
    A[:, :l] = Np[:, l:]
    rhs = Np[:, :l]
    Wn = -S
    for _ in range(N):
        np.matmul(Nm_lam, Wn, out=A[:, l:])
        A[:, l:] += Nm_x_neg
        Wn = _small_solve(A, rhs)[:l]
    # V is symmetric in exact arithmetic; symmetrise away the round-off of the solves once, at the end
    # (per block would change nothing measurable: the tests compare with the dense KKT to 1e-12)
    return (Wn + Wn.T) * -0.5


@lru_cache(maxsize=16)
def _hamiltonian_signs(l: int) -> np.ndarray:
    """``[[+1, -1], [-1, -1]]`` in ``l x l`` blocks: the signs of ``Ham = [[F, -GRG], [-Wx, -F^T]]``."""
    s = -np.ones((2 * l, 2 * l))
    s[:l, :l] = 1.0
    return _readonly(s)


@lru_cache(maxsize=16)
def _identity(n: int) -> np.ndarray:
    return _readonly(np.eye(n))


# ----------------------------------------------------------------------------------------------
# public LQ API
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LQSolution:
    """Hybrid-function solution of one LQ problem.

    Attributes
    ----------
    J : optimal cost of the discretised problem (1/2 convention).
    X : ``(l, N M)`` coefficients of ``x``: ``x(t) ~= X @ b(t)``. Flattened row-major it is the
        stacked vector ``(I_l kron P^T) a + x0 kron d1``.
    U : ``(q, N M)`` coefficients of ``u``.
    a : ``(l, N M)`` coefficients of ``x'``.
    x_tf : ``(l,)`` terminal state ``x0 + (tf/N) sum_n a_n0`` (exact integral of ``x'``).
    basis : the :class:`~fusionkit.math.hybrid.HybridBasis` used.
    """

    J: float
    X: np.ndarray
    U: np.ndarray
    a: np.ndarray
    x_tf: np.ndarray
    basis: HybridBasis

    def x(self, t: float | np.ndarray) -> np.ndarray:
        """State at ``t``: shape ``(l,)`` for scalar t, ``(len(t), l)`` for 1-D t."""
        return self.basis.basis(t) @ self.X.T

    def u(self, t: float | np.ndarray) -> np.ndarray:
        """Control at ``t``: shape ``(q,)`` for scalar t, ``(len(t), q)`` for 1-D t."""
        return self.basis.basis(t) @ self.U.T


def solve_lq(
    F: MatrixArg, G: MatrixArg, Wx: MatrixArg, Wu: MatrixArg, S: Any, x0: Any, tf: float, N: int, M: int
) -> LQSolution:
    """Solve the finite-horizon LQ problem (module docstring) with ``N`` blocks and ``M`` orders.

    Parameters
    ----------
    F : ``(l, l)`` array or callable of t.   G : ``(l, q)`` array or callable.
    Wx : ``(l, l)`` array or callable.       Wu : ``(q, q)`` array or callable, positive definite.
    S : ``(l, l)`` terminal weight.          x0 : ``(l,)`` initial state.
    tf : horizon > 0.                        N, M : integers >= 1.

    Returns
    -------
    :class:`LQSolution`. ``|J - J*| = O((tf/N)^(2M))`` (exact terminal endpoint, PAPER ERROR 2).
    """
    hb = _basis(N, M, tf)
    prob = _problem(F, G, Wx, Wu, S)
    x0v = _as_vector("x0", x0, prob.l)
    kkt = _assemble(prob, hb)
    z = _solve(kkt.K, kkt.R @ x0v)
    l, q, n = prob.l, prob.q, hb.size
    st = _structure(hb, l)
    a, U = z[: l * n], z[l * n : (l + q) * n]
    X = st.Pi @ a + st.Dm @ x0v  # X = (I kron P^T) a + x0 kron d1
    x_tf = x0v + st.Wt @ a  # exact endpoint (PAPER ERROR 2)
    # the cost evaluated explicitly (not through the value-matrix identity) so the two can be compared
    J = 0.5 * float(X @ kkt.Qb @ X + U @ kkt.Rb @ U + x_tf @ prob.S @ x_tf)
    return LQSolution(J=J, X=X.reshape(l, n), U=U.reshape(q, n), a=a.reshape(l, n), x_tf=x_tf, basis=hb)


def _value_matrix(prob: _Problem, hb: HybridBasis, method: str = "dense") -> np.ndarray:
    """``P_hf``: PAPER ERROR 3, the l unit initial states as l right-hand sides of one factorisation
    (``method="dense"``), or the structured block recursion for constant data (``"structured"``)."""
    F, G, Wx, Wu = prob.F, prob.G, prob.Wx, prob.Wu
    if F.func is None and G.func is None and Wx.func is None and Wu.func is None:
        if method == "structured":
            GRG = G.const @ np.linalg.solve(Wu.const, G.const.T)
            return _value_matrix_structured(F.const, GRG, Wx.const, prob.S, hb.N, hb.M, hb.tf)
        return _value_matrix_constant(F.const, G.const, Wx.const, Wu.const, prob.S, hb.N, hb.M, hb.tf)
    kkt = _assemble(prob, hb, with_gram=False)
    return _value_from_solution(kkt.R, kkt.R0, _solve(kkt.K, kkt.R))


def value_matrix(
    F: MatrixArg,
    G: MatrixArg,
    Wx: MatrixArg,
    Wu: MatrixArg,
    S: Any,
    tf: float,
    N: int,
    M: int,
    *,
    method: str = "structured",
) -> np.ndarray:
    """Value matrix ``P_hf`` (``l x l``, symmetric) with optimal ``J = 1/2 x0^T P_hf x0``.

    ``P_hf`` approximates the Riccati solution ``P(0)`` to ``O(h^(2M))``. It is obtained by solving the KKT
    system for the ``l`` unit vectors ``x0 = e_i`` with one factorisation (PAPER ERROR 3: the paper's
    ``u = K_o [0; -x]`` is undefined as printed). Arguments as in :func:`solve_lq`.

    ``method``: ``"dense"`` solves the KKT system; ``"structured"`` (default) uses, for constant ``F, G,
    Wx, Wu``, the block recursion of the structured solver (module notes above
    ``_value_matrix_structured``: N solves of size 2 l instead of one of size (2 l + q) N M), equal to
    the dense result to round-off. Time-varying data always take the dense KKT path.
    """
    method = _check_method(method)
    return _value_matrix(_problem(F, G, Wx, Wu, S), _basis(N, M, tf), method)


def _gain(prob: _Problem, P_hf: np.ndarray) -> np.ndarray:
    Wu0 = prob.Wu.at(0.0)
    G0 = prob.G.at(0.0)
    try:
        return np.linalg.solve(Wu0, G0.T @ P_hf)
    except np.linalg.LinAlgError as exc:
        raise ValueError(f"Wu(0) must be positive definite, got {Wu0!r}") from exc


def feedback_gain(
    F: MatrixArg,
    G: MatrixArg,
    Wx: MatrixArg,
    Wu: MatrixArg,
    S: Any,
    tf: float,
    N: int,
    M: int,
    *,
    method: str = "structured",
) -> tuple[np.ndarray, np.ndarray]:
    """Optimal feedback gain at ``t = 0`` and value matrix: ``(K0, P_hf)``.

    ``K0 = Wu(0)^-1 G(0)^T P_hf`` (shape ``(q, l)``, ``u(0) = -K0 x0``), ``P_hf`` from
    :func:`value_matrix` (PAPER ERROR 3). Converges at ``O(h^(2M))``; reading ``K`` off ``u(0)`` would
    converge only at ``O(h^M)``. ``method`` as in :func:`value_matrix`.
    """
    method = _check_method(method)
    prob = _problem(F, G, Wx, Wu, S)
    P_hf = _value_matrix(prob, _basis(N, M, tf), method)
    return _gain(prob, P_hf), P_hf


# ----------------------------------------------------------------------------------------------
# observer gain (dual problem with time reversal)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ObserverGain:
    """Observer gain at the end of the horizon.

    L : ``(l, e)`` gain ``Sigma(T) H(T)^T Rv^-1``.
    Sigma : ``(l, l)`` error covariance at time ``T`` (the dual value matrix ``P_hf``).
    """

    L: np.ndarray
    Sigma: np.ndarray


def _reversed_transpose(func: Callable[[float], Any], T: float, name: str) -> Callable[[float], np.ndarray]:
    """``tau -> func(T - tau)^T``: the dual problem runs backward in time."""

    def dual(tau: float) -> np.ndarray:
        return _as_matrix(f"{name}(t={T - tau!r})", func(T - tau)).T

    return dual


def _observer_weights(Gw: Any, Qw: Any, Rv: Any, Sigma0: Any, l: int, e: int) -> tuple[np.ndarray, ...]:
    """Shape-checked, symmetrised ``W = Gw Qw Gw^T`` (l, l), ``Rv`` (e, e) and ``Sigma0`` (l, l)."""
    Gwm = _as_matrix("Gw", Gw)
    if Gwm.shape[0] != l:
        raise ValueError(f"Gw must have shape ({l}, p), got {Gwm.shape}")
    p = Gwm.shape[1]
    Qwm = _as_matrix("Qw", Qw)
    if Qwm.shape != (p, p):
        raise ValueError(f"Qw must have shape ({p}, {p}), got {Qwm.shape}")
    Rvm = _as_matrix("Rv", Rv)
    if Rvm.shape != (e, e):
        raise ValueError(f"Rv must have shape ({e}, {e}), got {Rvm.shape}")
    S0 = _as_matrix("Sigma0", Sigma0)
    if S0.shape != (l, l):
        raise ValueError(f"Sigma0 must have shape ({l}, {l}), got {S0.shape}")
    W = Gwm @ Qwm @ Gwm.T
    return 0.5 * (W + W.T), 0.5 * (Rvm + Rvm.T), 0.5 * (S0 + S0.T)


def observer_gain(
    F: MatrixArg,
    H: MatrixArg,
    Gw: Any,
    Qw: Any,
    Rv: Any,
    Sigma0: Any,
    T: float,
    N: int,
    M: int,
    *,
    method: str = "structured",
) -> ObserverGain:
    """Continuous observer (Kalman-Bucy) gain at time ``T`` by the dual hybrid-function LQ problem.

    Model ``x' = F x + Gw w``, ``y = H x + v``, ``cov(w) = Qw``, ``cov(v) = Rv``, ``cov(x(0)) = Sigma0``.
    The filter Riccati equation ``Sigma' = F Sigma + Sigma F^T + Gw Qw Gw^T - Sigma H^T Rv^-1 H Sigma``
    runs forward; its dual LQ problem on ``tau in [0, T]`` runs backward in time (``tau = T - t``)::

        z' = F(T - tau)^T z + H(T - tau)^T u,   Wx = Gw Qw Gw^T,   Wu = Rv,   S = Sigma0,

    so that ``P_dual(tau) = Sigma(T - tau)``: ``Sigma(T) = P_hf`` and ``L = P_hf H(T)^T Rv^-1``.
    Without the time reversal a time-varying model gets the wrong gain (design note section 4).

    Parameters
    ----------
    F : ``(l, l)`` array or callable of ``t`` on ``[0, T]``.   H : ``(e, l)`` array or callable.
    Gw : ``(l, p)``, Qw : ``(p, p)``, Rv : ``(e, e)`` positive definite, Sigma0 : ``(l, l)``: constants.
    T : horizon > 0.  N, M : integers >= 1.

    Usage by the estimators: ``recursive`` mode ``T = dt, N = 1, M = 2, Sigma0 = Sigma_k`` and
    ``Sigma_{k+1} := result.Sigma`` (one Riccati step, 20 x 20 KKT for l = 3, e = 4); ``sliding`` mode
    ``T = horizon, N = 3, M = 2`` (60 x 60 KKT). With constant ``F, H`` the KKT pattern is cached per
    ``(N, M, l, e)`` (independent of ``T`` by time scaling, so a jittering ``T`` costs nothing extra),
    filled by one scatter of the data and solved once for the ``l`` right-hand sides
    (``method="dense"``). ``method="structured"`` (the default) skips the KKT system for constant
    ``F, H``: N solves of size 2 l (6 x 6 for the AHRS, for e = 3 or 4 alike) on the Hamiltonian
    [[F^T, -H^T Rv^-1 H], [-Gw Qw Gw^T, -F]] (module notes above ``_value_matrix_structured``), equal to
    the dense result to round-off (1e-12 relative in tests/math/test_lq_structured.py) and with far
    fewer flops (measured times: benchmarks/gain_cost.md). Callable ``F`` or ``H`` always take the dense
    KKT path.

    Returns
    -------
    :class:`ObserverGain` with ``L (l, e)`` and ``Sigma (l, l)``.
    """
    N, M, T = _check_count("N", N), _check_count("M", M), _check_horizon("T", T)
    method = _check_method(method)
    F0 = _as_matrix("F(t=0)", F(0.0)) if callable(F) else _as_matrix("F", F)
    if F0.shape[0] != F0.shape[1]:
        raise ValueError(f"F must be square (l, l), got shape {F0.shape}")
    l = F0.shape[0]
    HT = _as_matrix(f"H(t={T!r})", H(T)) if callable(H) else _as_matrix("H", H)
    if HT.shape[1] != l:
        raise ValueError(f"H must have shape (e, {l}), got {HT.shape}")
    e = HT.shape[0]
    W, Rs, S0 = _observer_weights(Gw, Qw, Rv, Sigma0, l, e)
    Rinv = _spd_inverse("Rv", Rs)
    if not callable(F) and not callable(H):
        if method == "structured":
            # hot path of the estimators: the dual problem's G Wu^-1 G^T is H^T Rv^-1 H, and
            # H^T Rv^-1 is reused for the gain
            HR = HT.T @ Rinv
            Sigma = _value_matrix_structured(F0.T, HR @ HT, W, S0, N, M, T)
            return ObserverGain(L=Sigma @ HR, Sigma=Sigma)
        # dense: cached template, one scatter, one solve
        Sigma = _value_matrix_constant(F0.T, HT.T, W, Rs, S0, N, M, T)
    else:
        Fd = _Coef("F", None, _reversed_transpose(F, T, "F"), (l, l)) if callable(F) else _Coef("F", F0.T, None, (l, l))
        Hd = _Coef("H", None, _reversed_transpose(H, T, "H"), (l, e)) if callable(H) else _Coef("H", HT.T, None, (l, e))
        prob = _Problem(Fd, Hd, _Coef("Wx", W, None, (l, l)), _Coef("Wu", Rs, None, (e, e)), S0)
        Sigma = _value_matrix(prob, hybrid_basis(N, M, T))
    return ObserverGain(L=Sigma @ (HT.T @ Rinv), Sigma=Sigma)  # L = Sigma H(T)^T Rv^-1


# ----------------------------------------------------------------------------------------------
# independent references (Riccati ODEs)
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RiccatiReference:
    """Backward Riccati solution: ``P0 = P(0)`` (l, l), ``K0 = Wu(0)^-1 G(0)^T P0`` (q, l),
    ``J = 1/2 x0^T P0 x0`` (None when no ``x0`` was given)."""

    P0: np.ndarray
    K0: np.ndarray
    J: float | None


def riccati_reference(
    F: MatrixArg,
    G: MatrixArg,
    Wx: MatrixArg,
    Wu: MatrixArg,
    S: Any,
    tf: float,
    x0: Any = None,
    rtol: float = 1e-12,
    atol: float = 1e-14,
) -> RiccatiReference:
    """Optimal LQ cost by the backward Riccati ODE ``-P' = F^T P + P F + Wx - P G Wu^-1 G^T P``,
    ``P(tf) = S``, integrated with ``scipy.integrate.solve_ivp`` (DOP853, ``rtol``, ``atol``).

    Independent of the hybrid-function machinery; used as the reference value in tests.
    """
    tf = _check_horizon("tf", tf)
    prob = _problem(F, G, Wx, Wu, S)
    l = prob.l

    def rhs(s: float, p: np.ndarray) -> np.ndarray:
        t = tf - s  # integrate in reversed time s = tf - t, from s = 0 (P = S)
        P = p.reshape(l, l)
        Ft, Gt = prob.F.at(t), prob.G.at(t)
        GP = Gt.T @ P
        dP = Ft.T @ P + P @ Ft + prob.Wx.at(t) - GP.T @ np.linalg.solve(prob.Wu.at(t), GP)
        return (0.5 * (dP + dP.T)).ravel()

    from scipy.integrate import solve_ivp

    res = solve_ivp(rhs, (0.0, tf), prob.S.ravel(), method="DOP853", rtol=rtol, atol=atol)
    if not res.success:
        raise RuntimeError(f"Riccati integration failed: {res.message}")
    P0 = res.y[:, -1].reshape(l, l)
    P0 = 0.5 * (P0 + P0.T)
    K0 = _gain(prob, P0)
    J = None
    if x0 is not None:
        x0v = _as_vector("x0", x0, l)
        J = 0.5 * float(x0v @ P0 @ x0v)
    return RiccatiReference(P0=P0, K0=K0, J=J)


@dataclass(frozen=True)
class KalmanBucyReference:
    """Forward filter Riccati solution at ``T``: ``Sigma`` (l, l) and ``L = Sigma H(T)^T Rv^-1`` (l, e)."""

    Sigma: np.ndarray
    L: np.ndarray


def kalman_bucy_reference(
    F: MatrixArg,
    H: MatrixArg,
    Gw: Any,
    Qw: Any,
    Rv: Any,
    Sigma0: Any,
    T: float,
    rtol: float = 1e-12,
    atol: float = 1e-14,
) -> KalmanBucyReference:
    """Kalman-Bucy covariance by the forward ODE
    ``Sigma' = F Sigma + Sigma F^T + Gw Qw Gw^T - Sigma H^T Rv^-1 H Sigma``, ``Sigma(0) = Sigma0``,
    with ``scipy.integrate.solve_ivp`` (DOP853). ``F``, ``H`` constant or callables of ``t``.
    """
    T = _check_horizon("T", T)
    Fc = _coef("F", F, (None, None))
    l = Fc.shape[0]
    if Fc.shape != (l, l):
        raise ValueError(f"F must be square (l, l), got shape {Fc.shape}")
    Hc = _coef("H", H, (None, l))
    e = Hc.shape[0]
    W, Rvm, S0 = _observer_weights(Gw, Qw, Rv, Sigma0, l, e)

    def rhs(t: float, s: np.ndarray) -> np.ndarray:
        Sg = s.reshape(l, l)
        Ft, Ht = Fc.at(t), Hc.at(t)
        HS = Ht @ Sg
        dS = Ft @ Sg + Sg @ Ft.T + W - HS.T @ np.linalg.solve(Rvm, HS)
        return (0.5 * (dS + dS.T)).ravel()

    from scipy.integrate import solve_ivp

    res = solve_ivp(rhs, (0.0, T), (0.5 * (S0 + S0.T)).ravel(), method="DOP853", rtol=rtol, atol=atol)
    if not res.success:
        raise RuntimeError(f"Kalman-Bucy integration failed: {res.message}")
    Sigma = res.y[:, -1].reshape(l, l)
    Sigma = 0.5 * (Sigma + Sigma.T)
    L = np.linalg.solve(Rvm, Hc.at(T) @ Sigma).T
    return KalmanBucyReference(Sigma=Sigma, L=L)
