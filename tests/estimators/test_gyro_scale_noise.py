"""The rate-proportional gyro noise (``gyro_scale_noise``) of the quaternion filters, against independent values.

* Monte Carlo: a gyro whose error matrix E (omega_m = (I + E) omega + white noise, E's nine entries
  independent, 1-sigma sigma_E, drawn anew every sample) is integrated by the filter's own propagation while
  the truth turns at a constant rate about a tilted axis; the spread of the attitude error over many runs
  must be what ``Mekf.predict`` propagates as P with gyro_scale_noise = sigma_E sqrt(dt) (a held-for-dt
  error counts as a density sigma_E^2 dt), and not what it propagates without it.
* Closed form: with an isotropic attitude covariance and no bias uncertainty, the attitude covariance grows
  as (gyro_noise^2 + k^2 |omega|^2) T I whatever the rotation (isotropic noise stays isotropic), in
  ``Mekf.predict`` and in the BPLPO Riccati step (``lq.observer_gain`` with no measurement, and the C
  core's ``fkq_observer_gain``).
* The parameter reaches the C core and the FMU variables (FLOAT_PARAMS), and a negative value is refused.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusionkit import units
from fusionkit.estimators._quaternion_common import QuaternionSettings, default_params, gyro_noise_density
from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
from fusionkit.estimators.mekf import Mekf
from fusionkit.math import lq
from fusionkit.models import quaternion as qm
from fusionkit.native import quaternion as qcore
from fusionkit.node import NodeContext

OMEGA = np.array([1.0, -2.0, 1.5])  # rad/s, about a tilted axis


def _mekf(**kw) -> Mekf:
    p = default_params(Mekf) | {"backend": "numpy"} | kw
    node = Mekf(p, NodeContext("mekf"))
    # predict's rate-dependent noise is at the sample's measured rate, st.omega_hat, which the gyro handler
    # sets before it predicts (it differs from the propagation's rate only over a gap: gyro_gap_noise)
    node.st.omega_hat = OMEGA.copy()
    return node


def _qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of (n, 4) quaternion arrays, written here independently of fusionkit's."""
    pw, px, py, pz = p.T
    qw, qx, qy, qz = q.T
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=1,
    )


def _qexp(r: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(r, axis=1)
    s = np.where(a > 1e-12, np.sin(a / 2) / np.where(a > 0, a, 1.0), 0.5)
    return np.concatenate([np.cos(a / 2)[:, None], r * s[:, None]], axis=1)


def test_monte_carlo_scale_and_misalignment_errors_match_the_propagated_covariance():
    rng = np.random.default_rng(7)
    runs, dt, steps = 4000, 0.01, 100
    sigma_e, white = 0.01, 0.002  # 1 % scale/misalignment per sample; white noise density rad/s/sqrt(Hz)
    q_true = np.tile([1.0, 0.0, 0.0, 0.0], (runs, 1))
    q_est = q_true.copy()
    step_true = _qexp(np.tile(OMEGA * dt, (runs, 1)))
    for _ in range(steps):
        E = rng.normal(0.0, sigma_e, (runs, 3, 3))
        w_m = OMEGA + E @ OMEGA + rng.normal(0.0, white / math.sqrt(dt), (runs, 3))
        q_true = _qmul(q_true, step_true)
        q_est = _qmul(q_est, _qexp(w_m * dt))
    # the error in body axes, q_true = q_est * exp(delta_theta) (the model's convention)
    e = _qmul(q_est * np.array([1.0, -1.0, -1.0, -1.0]), q_true)
    dtheta = 2.0 * e[:, 1:] * np.sign(e[:, :1])
    emp = np.cov(dtheta.T)

    def propagated(k: float) -> np.ndarray:
        f = _mekf(gyro_noise=white, gyro_scale_noise=k, gyro_bias_noise=0.0)
        f.P = np.zeros((6, 6))
        for _ in range(steps):
            f.predict(OMEGA, dt)
        return f.P[:3, :3]

    P = propagated(sigma_e * math.sqrt(dt))
    # 4000 runs: a variance is known to about sqrt(2 / 4000) = 2.2 %, a covariance to 1.6 % of the variance
    np.testing.assert_allclose(np.diag(emp), np.diag(P), rtol=0.08)
    assert np.abs(emp - np.diag(np.diag(emp))).max() < 0.06 * np.diag(P).max()
    # white noise alone explains less than half of the spread: the test can tell the models apart
    assert np.diag(propagated(0.0)).max() < 0.5 * np.diag(emp).min()


@pytest.mark.parametrize("k", [0.0, 0.004, 0.02])
def test_isotropic_covariance_grows_by_the_rate_dependent_density(k):
    s = QuaternionSettings.from_params(default_params(Mekf) | {"gyro_scale_noise": k})
    q = s.gyro_noise**2 + k * k * float(OMEGA @ OMEGA)
    assert gyro_noise_density(OMEGA, s) == pytest.approx(q, rel=1e-15)
    dt, steps, p0 = 0.005, 200, 1e-4
    T = dt * steps
    f = _mekf(gyro_scale_noise=k)
    f.P = np.diag([p0] * 3 + [0.0] * 3)
    f.s = QuaternionSettings.from_params(f.p | {"gyro_bias_noise": 0.0})
    f.Qc = f.s.process_noise()
    for _ in range(steps):
        f.predict(OMEGA, dt)
    np.testing.assert_allclose(f.P[:3, :3], (p0 + q * T) * np.eye(3), rtol=1e-12, atol=1e-13 * (p0 + q * T))

    # the BPLPO Riccati step with no measurement (a zero-weight row), numpy and C, over a refresh horizon
    # (8 samples at 286 Hz: the hybrid functions of order 2 are exact to (|omega| T)^4 / 100 there)
    T = 0.028
    params = default_params(QuaternionBplpo) | {"gyro_scale_noise": k, "gyro_bias_noise": 0.0}
    s = QuaternionSettings.from_params(params)
    F, G = qm.error_dynamics(OMEGA)
    Sigma0 = np.diag([p0] * 3 + [0.0] * 3)
    H, rv = np.zeros((1, 6)), np.array([1.0])
    ref = lq.observer_gain(F, H, G, s.process_noise(OMEGA), np.diag(rv), Sigma0, T, 1, 2)
    np.testing.assert_allclose(ref.Sigma[:3, :3], (p0 + q * T) * np.eye(3), rtol=1e-6, atol=1e-6 * (p0 + q * T))
    if qcore.quaternion_available():
        _, Sigma = qcore.observer_gain(params, OMEGA, H, rv, Sigma0, T)
        np.testing.assert_allclose(Sigma[:3, :3], (p0 + q * T) * np.eye(3), rtol=1e-6, atol=1e-6 * (p0 + q * T))


def test_the_parameter_reaches_the_c_core_and_a_negative_value_is_refused():
    assert "gyro_scale_noise" in qcore.FLOAT_PARAMS
    assert units.parse_quantity("0.004 sqrt(s)", "sqrt(s)") == 0.004  # a config may name its unit
    if not qcore.quaternion_available():
        pytest.skip("no C compiler: the quaternion C core cannot be built")
    p = qcore.make_params("mekf", default_params(Mekf) | {"gyro_scale_noise": 0.003})
    assert p.gyro_scale_noise == 0.003
    with pytest.raises(ValueError, match="gyro_scale_noise"):
        qcore.make_params("mekf", default_params(Mekf) | {"gyro_scale_noise": -1.0})
