"""The comparator of the paper: a discrete extended Kalman filter on the Euler-angle AHRS model.

Plugin name ``ekf``. Same model (:mod:`fusionkit.models.ahrs`), ports, inputs, ``Q`` and ``R`` as the
``bplpo`` estimator (see :mod:`fusionkit.estimators._euler_common` for the ports, the heading-aid
selection of paper Eq. 9, initialisation and bad-input handling).

Discretisation, chosen so that this EKF and the recursive BPLPO are the same filter as ``dt -> 0``:

* ``q`` is the gyro noise intensity (rad^2/s^2 per rad/s of bandwidth, i.e. the continuous ``Qw``) and
  enters the angles through the kinematics' input matrix ``B(x)`` (``f = B(x) omega``), as ``Gw = B`` does
  in the BPLPO: ``Qd = dt B Qw B^T``.
* ``r`` is the continuous-time measurement intensity the BPLPO's ``Rv`` is; a measurement sampled at a
  step of length ``dt`` has ``Rd = R / dt``. Then ``K = P H^T (H P H^T + R/dt)^-1 = dt P H^T R^-1 + O(dt^2)``,
  which is ``dt L`` with the BPLPO's ``L = Sigma H^T R^-1`` (the two gains differ by ``O(dt^2)``
  relative, tested); reading ``Rd = R`` instead would make this filter's correction ``1/dt`` (50) times
  stronger than the observer's.
* ``Fd = I + dt F`` and the state prediction ``x + dt f(x, omega)``: the forward-Euler step the BPLPO takes.

Per-step algorithm (:func:`ekf_step`), exactly in this order (a C99 port must follow it):

1. ``omega = omega_measured - bias``.
2. At the prior ``x``: ``F = kinematics_jacobian(x, omega)``, ``B = input_matrix(x)``, guard flag
   ``|cos theta| < cos_min``.
3. ``x_pred = normalize_euler(x + dt * kinematics(x, omega))``.
4. ``Fd = I + dt F``; ``P = Fd P Fd^T + dt * B diag(q) B^T``.
5. Rows present (accelerometer rows if a recent sample, heading row if an aid sample): ``nu = y - h(x_pred)``
   (angle rows wrapped), ``H`` at ``x_pred``, ``Rd = diag(r_rows) / dt``.
6. If any row: ``S = H P H^T + Rd``; ``K = solve(S, H P)^T``; ``x = normalize_euler(x_pred + K nu)``;
   ``A = I - K H``; ``P = A P A^T + K Rd K^T`` (Joseph form); gain output ``K / dt``. Else ``x = x_pred``.
7. ``P = (P + P^T) / 2``; covariance ceiling (``SIGMA_MAX``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..models import ahrs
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

_I3 = np.eye(3)


def ekf_step(state: FilterState, inp: StepInput, cfg: FilterConfig) -> tuple[FilterState, StepInfo]:
    """One EKF step (module docstring, steps 1 to 7). Pure: ``state`` is not modified."""
    dt = inp.dt
    x = state.x
    omega = inp.omega_measured - inp.bias  # 1
    F = ahrs.kinematics_jacobian(x, omega, cfg.cos_min)  # 2
    B = ahrs.input_matrix(x, cfg.cos_min)
    guard = ahrs.guarded_cos(float(x[1]), cfg.cos_min)[1]
    x_pred = ahrs.normalize_euler(x + dt * ahrs.kinematics(x, omega, cfg.cos_min))  # 3
    Fd = _I3 + dt * F  # 4
    P = Fd @ state.sigma @ Fd.T + dt * ((B * cfg.q[None, :]) @ B.T)
    nu, H, r, nu_full = reduced_measurement(cfg, x_pred, inp)  # 5
    if len(inp.rows):  # 6
        Rd = np.diag(r / dt)
        S = H @ P @ H.T + Rd
        K = np.linalg.solve(S, H @ P).T
        x_new = ahrs.normalize_euler(x_pred + K @ nu)
        A = _I3 - K @ H
        P = A @ P @ A.T + K @ Rd @ K.T
        gain = K / dt
    else:
        x_new = x_pred
        gain = np.zeros((3, 0))
    P, ceiling = covariance_ceiling(symmetrize(P), cfg.sigma_max)  # 7
    new = replace(
        state,
        x=x_new,
        sigma=P,
        gain=gain,
        gain_rows=tuple(inp.rows),
        gain_x=x_new,
        since_refresh_t=0.0,
        since_refresh_steps=0,
    )
    return new, StepInfo(nu=nu_full, pitch_guard=guard, ceiling=ceiling, refreshed=True)


class EKFEstimator(EulerEstimator):
    """Discrete Euler-angle EKF (the paper's comparator); see the module docstring."""

    name = "ekf"
    summary = "Euler-angle extended Kalman filter (the BPLPO paper's comparator), GPS/magnetometer heading aid"
    params = COMMON_PARAMS

    def _make_step(self):
        cfg = self.cfg

        def step(state: FilterState, inp: StepInput) -> tuple[FilterState, StepInfo]:
            return ekf_step(state, inp, cfg)

        return step


__all__ = ["EKFEstimator", "ekf_step"]
