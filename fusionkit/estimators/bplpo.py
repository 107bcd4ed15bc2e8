"""BPLPO: the block-pulse functions and Legendre polynomials observer (Keighobadi et al., ISA Trans. 2021).

Plugin name ``bplpo``. Reference: docs/bplpo-math.md, sections 4 and 5. Model:
:mod:`fusionkit.models.ahrs`; ports, heading-aid selection (paper Eq. 9), initialisation and bad-input
handling: :mod:`fusionkit.estimators._euler_common`.

The observer is the continuous one ``x_hat' = f(x_hat, omega) + L (y - h(x_hat))`` with the gain ``L`` of
the Kalman-Bucy problem for the model linearised at ``x_hat`` (``F = df/dx``, ``H = dh/dx``,
``Gw = B(x_hat)`` the kinematics' input matrix, ``Qw = diag(q)``, ``Rv = diag(r)`` of the rows present),
computed by the dual finite-horizon LQ problem on hybrid functions
(:func:`fusionkit.math.lq.observer_gain`). It is stepped at the gyro rate by forward Euler with the step
``dt`` (PAPER ERROR 4: the paper's recursion omits ``dt``, which is unstable at 50 Hz).

Modes:

* ``recursive`` (default): one Riccati step per step: ``observer_gain`` over ``T = dt`` (time-scaled
  onto ``[0, 1]``, see step 2), ``N = 1``, ``M = 2`` (fixed: ``n_blocks`` and ``m_orders`` are not used
  in this mode), ``Sigma0 = Sigma_k``, and ``Sigma_{k+1} := result.Sigma``. KKT size ``(2 l + e) N M`` = 18 x 18 (``angles``) or 20 x 20
  (``vector``) with all rows present. With ``gain_refresh`` other than ``step`` the gain and covariance
  are held between refreshes; at the next refresh the covariance first catches up over the held steps in
  one Riccati step with the rows that were in effect (and the current linearisation), then takes the
  current step with the current rows (two KKT solves).
* ``sliding``: ``observer_gain`` over the fixed horizon ``T = horizon`` with ``N = n_blocks``,
  ``M = m_orders`` (paper: 3 and 2) and the fixed ``Sigma0 = diag(sigma0)`` at the start of every horizon;
  ``Sigma`` is recorded for diagnostics only. KKT size ``(2 l + e) N M`` = 54 x 54 or 60 x 60 (paper).
  The horizon's gain assumes every row it has is measured all along the horizon; a sparse aid (1 Hz GPS
  course, used at one step per sample) then corrects the heading weakly, because no covariance grows
  between its samples: from a 30 deg heading error it converges far more slowly than ``recursive``.

The gain is recomputed at every step (``gain_refresh = "step"``), every ``refresh_k`` steps
(``"every_k"``), or when any Euler angle moved by more than ``refresh_threshold`` since the last refresh
(``"attitude_change"``, angles compared wrapped); and always when the set of measurement rows present
changes (an aid appearing or lapsing), since the cached gain has the wrong columns then. With no
measurement row at all, the recursive mode still advances ``Sigma`` by the same solver with a zero
measurement row (``H = 0``, ``Rv = 1``: no information), and no correction is applied.

Per-step algorithm (:func:`bplpo_step`), exactly in this order (a C99 port must follow it):

1. ``omega = omega_measured - bias``.
2. Refresh decision (above); ``T_acc = since_refresh_t + dt``. If refreshing: at ``x``,
   ``F = kinematics_jacobian(x, omega)``, ``B = input_matrix(x)``, ``H = measurement_jacobian(x)[rows]``;
   recursive: with ``riccati_step(H, Rv, Sigma, T) = observer_gain(T F, H, B, T diag(q), Rv / T, Sigma,
   1, 1, 2)`` giving ``(g.L / T, symmetrized g.Sigma)`` (the horizon ``[0, T]`` mapped onto ``[0, 1]``:
   exact, and the hybrid basis stays the same for every ``dt``): if ``since_refresh_t > 0`` (gain held
   over earlier steps), first ``Sigma = ceiling(riccati_step(H(rows_held), Rv(rows_held), Sigma_k,
   since_refresh_t).Sigma)``, the catch-up over the held steps with the rows in effect then; then
   ``L, Sigma = riccati_step(H, Rv, Sigma, dt)`` and ``Sigma = ceiling(Sigma)``. (Without a row ``H``
   is a zero row with ``Rv = 1``.)
   sliding: ``g = observer_gain(F, H, B, diag(q), diag(r[rows]), diag(sigma0), horizon, n_blocks,
   m_orders)``, ``L = g.L``, ``Sigma = symmetrized g.Sigma``;
   then ``gain_x = x``, ``since_refresh = 0``. Else keep ``L``, ``Sigma``; ``since_refresh += dt``.
3. ``nu = y[rows] - h(x)[rows]``, angle rows wrapped to ``(-pi, pi]``.
4. ``x = normalize_euler(x + dt * (kinematics(x, omega) + L nu))`` (wraps roll and heading).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..math.lq import observer_gain
from ..models import ahrs
from ..node import NodeContext, Param
from ._euler_common import (
    COMMON_PARAMS,
    EulerEstimator,
    FilterConfig,
    FilterState,
    StepInfo,
    StepInput,
    covariance_ceiling,
    reduced_measurement,
    symmetrize,
)

MODES = ("recursive", "sliding")
REFRESH = ("step", "every_k", "attitude_change")
RECURSIVE_N, RECURSIVE_M = 1, 2

_NO_ROW_H = np.zeros((1, 3))
_NO_ROW_R = np.ones((1, 1))


@dataclass(frozen=True)
class BPLPOConfig(FilterConfig):
    """FilterConfig plus the observer's own settings (see the module docstring)."""

    mode: str = "recursive"
    n_blocks: int = 3
    m_orders: int = 2
    horizon: float = 1.0
    gain_refresh: str = "step"
    refresh_k: int = 10
    refresh_threshold: float = np.deg2rad(1.0)
    sigma0: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))


def kkt_size(cfg: BPLPOConfig, n_rows: int, l: int = 3) -> int:
    """Size of the KKT system per gain: ``(2 l + e) N M`` (``e`` rows, at least 1)."""
    N, M = (RECURSIVE_N, RECURSIVE_M) if cfg.mode == "recursive" else (cfg.n_blocks, cfg.m_orders)
    return (2 * l + max(n_rows, 1)) * N * M


def _measurement_rows(cfg: BPLPOConfig, x: np.ndarray, rows: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """``(H, Rv)`` of the present rows at ``x``; with no row, a zero row of unit noise (no information)."""
    if not rows:
        return _NO_ROW_H, _NO_ROW_R
    return ahrs.measurement_jacobian(cfg.model, x, cfg.gravity)[list(rows)], np.diag(cfg.r[list(rows)])


def riccati_step(
    F: np.ndarray, H: np.ndarray, B: np.ndarray, q: np.ndarray, Rv: np.ndarray, sigma: np.ndarray, T: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(L, Sigma(T))``: one hybrid-function (N = 1, M = 2) step of the filter Riccati equation from
    ``Sigma(0) = sigma`` over ``T`` seconds, and the gain ``L = Sigma(T) H^T Rv^-1`` (1/s).

    Time scaling ``s = t / T``: the problem on ``[0, T]`` with ``(F, Qw, Rv)`` is the one on ``[0, 1]`` with
    ``(T F, T Qw, Rv / T)``, whose gain is ``T L``. Exact, and one cached hybrid basis (``tf = 1``) then
    serves every ``dt`` (a basis per distinct ``dt`` would be rebuilt at every step of a jittery clock).
    """
    g = observer_gain(T * F, H, B, T * np.diag(q), Rv / T, sigma, 1.0, RECURSIVE_N, RECURSIVE_M)
    return g.L / T, symmetrize(g.Sigma)


def refresh_due(state: FilterState, rows: tuple[int, ...], cfg: BPLPOConfig) -> bool:
    """Whether step 2 recomputes the gain: rows changed, or the configured rule fires."""
    if state.gain_rows is None or state.gain_rows != rows:
        return True
    if cfg.gain_refresh == "step":
        return True
    if cfg.gain_refresh == "every_k":
        return state.since_refresh_steps + 1 >= cfg.refresh_k
    moved = max(abs(ahrs.wrap_angle(float(a) - float(b))) for a, b in zip(state.x, state.gain_x))
    return moved > cfg.refresh_threshold


def bplpo_step(state: FilterState, inp: StepInput, cfg: BPLPOConfig) -> tuple[FilterState, StepInfo]:
    """One BPLPO step (module docstring, steps 1 to 4). Pure: ``state`` is not modified."""
    dt = inp.dt
    x = state.x
    rows = tuple(inp.rows)
    omega = inp.omega_measured - inp.bias  # 1
    guard = ahrs.guarded_cos(float(x[1]), cfg.cos_min)[1]
    t_acc = state.since_refresh_t + dt  # 2
    ceiling = False
    refreshed = refresh_due(state, rows, cfg)
    if refreshed:
        F = ahrs.kinematics_jacobian(x, omega, cfg.cos_min)
        B = ahrs.input_matrix(x, cfg.cos_min)
        H, Rv = _measurement_rows(cfg, x, rows)
        if cfg.mode == "recursive":
            sigma = state.sigma
            if state.since_refresh_t > 0.0:
                # catch up over the steps since the last refresh, with the rows in effect during them
                H0, R0 = _measurement_rows(cfg, x, state.gain_rows)
                _, sigma = riccati_step(F, H0, B, cfg.q, R0, sigma, state.since_refresh_t)
                sigma, ceiling = covariance_ceiling(sigma, cfg.sigma_max)
            L, sigma = riccati_step(F, H, B, cfg.q, Rv, sigma, dt)
            sigma, hit = covariance_ceiling(sigma, cfg.sigma_max)
            ceiling = ceiling or hit
        else:
            g = observer_gain(F, H, B, np.diag(cfg.q), Rv, cfg.sigma0, cfg.horizon, cfg.n_blocks, cfg.m_orders)
            L = g.L
            sigma = symmetrize(g.Sigma)
        L = L if rows else np.zeros((3, 0))
        state = replace(
            state, sigma=sigma, gain=L, gain_rows=rows, gain_x=x.copy(), since_refresh_t=0.0, since_refresh_steps=0
        )
    else:
        state = replace(state, since_refresh_t=t_acc, since_refresh_steps=state.since_refresh_steps + 1)
    nu, _, _, nu_full = reduced_measurement(cfg, x, inp)  # 3
    x_dot = ahrs.kinematics(x, omega, cfg.cos_min)  # 4
    if rows:
        x_dot = x_dot + state.gain @ nu
    x_new = ahrs.normalize_euler(x + dt * x_dot)
    return replace(state, x=x_new), StepInfo(nu=nu_full, pitch_guard=guard, ceiling=ceiling, refreshed=refreshed)


class BPLPOEstimator(EulerEstimator):
    """The hybrid-function (block-pulse and Legendre) observer; see the module docstring."""

    name = "bplpo"
    summary = "Block-pulse functions and Legendre polynomials observer (Keighobadi et al. 2021), Euler-angle AHRS"
    cfg: BPLPOConfig
    params = COMMON_PARAMS + (
        Param(
            "mode",
            "str",
            "recursive",
            choices=MODES,
            doc="'recursive': one hybrid-function Riccati step per refresh (horizon dt, N = 1, M = 2, "
            "Sigma carried over); 'sliding': fixed horizon with n_blocks, m_orders and sigma0",
        ),
        Param(
            "n_blocks",
            "int",
            3,
            minimum=1,
            maximum=64,
            doc="block-pulse count N of the sliding horizon (the paper: 3); unused in recursive mode",
        ),
        Param(
            "m_orders",
            "int",
            2,
            minimum=1,
            maximum=8,
            doc="Legendre orders M per block of the sliding horizon (the paper: 2); unused in recursive mode",
        ),
        Param(
            "horizon",
            "float",
            1.0,
            unit="s",
            minimum=1e-3,
            maximum=600.0,
            doc="dual horizon T_h of the sliding mode (a few filter time constants)",
        ),
        Param(
            "gain_refresh",
            "str",
            "step",
            choices=REFRESH,
            doc="when the gain is recomputed: every step, every refresh_k steps, or when an Euler angle "
            "moved more than refresh_threshold (always when the measurement rows change)",
        ),
        Param("refresh_k", "int", 10, minimum=1, doc="steps between refreshes for gain_refresh = 'every_k'"),
        Param(
            "refresh_threshold",
            "float",
            float(np.deg2rad(1.0)),
            unit="rad",
            minimum=0.0,
            doc="attitude change that triggers a refresh for gain_refresh = 'attitude_change'",
        ),
    )

    def __init__(self, params, ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        p = self.p
        self.cfg = BPLPOConfig(
            model=self.cfg.model,
            q=self.cfg.q,
            r=self.cfg.r,
            gravity=self.cfg.gravity,
            mode=p["mode"],
            n_blocks=int(p["n_blocks"]),
            m_orders=int(p["m_orders"]),
            horizon=float(p["horizon"]),
            gain_refresh=p["gain_refresh"],
            refresh_k=int(p["refresh_k"]),
            refresh_threshold=float(p["refresh_threshold"]),
            sigma0=self.sigma0.copy(),
        )
        self._step = self._make_step()

    def _make_step(self):
        def step(state: FilterState, inp: StepInput) -> tuple[FilterState, StepInfo]:
            return bplpo_step(state, inp, self.cfg)

        return step


__all__ = ["BPLPOConfig", "BPLPOEstimator", "bplpo_step", "kkt_size", "refresh_due", "riccati_step"]
