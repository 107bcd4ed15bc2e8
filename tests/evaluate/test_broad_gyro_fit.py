"""benchmarks/broad_gyro_fit.py recovers a gyro error model it did not see: a synthetic trial (a body turned at
up to 3 rad/s about every axis, its attitude the reference) with a known bias b and rate-proportional error S."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from fusionkit.models import quaternion as qm

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
import broad_gyro_fit as gf  # noqa: E402

RATE = 2000.0 / 7.0  # BROAD's 285.7 Hz


def synthetic_trial(S: np.ndarray, b: np.ndarray, seconds: float = 60.0, seed: int = 3) -> dict:
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    t = np.arange(n) / RATE
    w = np.zeros((n, 3))
    for axis in range(3):
        for _ in range(3):
            f, a, ph = rng.uniform(0.05, 0.6), rng.uniform(0.3, 1.0), rng.uniform(0, 2 * np.pi)
            w[:, axis] += a * np.sin(2 * np.pi * f * t + ph)
    q = np.empty((n, 4))
    q[0] = np.array([0.9, 0.1, -0.3, 0.2]) / np.linalg.norm([0.9, 0.1, -0.3, 0.2])
    for k in range(n - 1):  # the rate held over each sample's interval: the gyro sample is its mean rate
        q[k + 1] = qm.propagate(q[k], w[k], 1.0 / RATE)
    g_body = np.einsum("nji,j->ni", gf._quat_rows(q), np.array([0.0, 0.0, -9.81]))
    return {
        "t": t,
        "gyro": w + w @ S.T + b,
        "accel": g_body,
        "mag": np.zeros((n, 3)),
        "q_ref": q,
        "movement": np.ones(n, dtype=bool),
        "rate": RATE,
    }


@pytest.mark.parametrize("window", [0.5, 1.0])
def test_fit_recovers_bias_and_rate_proportional_error(window):
    S = np.array([[2.0e-3, 1.0e-3, -0.5e-3], [-0.8e-3, -1.5e-3, 0.7e-3], [0.3e-3, -0.6e-3, 4.0e-3]])
    b = np.radians([0.2, -0.1, 0.45])
    win = gf.windows(synthetic_trial(S, b), window)
    got_b, parts, resid = gf.fit_trial(win, "b+S+D")
    # regressed on the measured rate: omega_m - omega = (I - (I + S)^-1) omega_m + (I + S)^-1 b, exactly
    inv = np.linalg.inv(np.eye(3) + S)
    np.testing.assert_allclose(got_b, inv @ b, atol=2e-6)
    np.testing.assert_allclose(parts["S"], np.eye(3) - inv, atol=1e-5)  # the rest: second order in the error
    assert np.abs(parts["S"] - S).max() < 3e-5  # S itself to second order
    assert np.abs(parts["D"]).max() < 1e-4  # no clock offset in the synthetic reference
    # the bias alone cannot explain a rate-proportional error: its residual is far larger than the full model's
    _, _, resid_b = gf.fit_trial(win, "b")
    assert gf.rms(resid_b) > 50 * gf.rms(resid)


def test_pooled_fit_shares_S_and_keeps_each_trials_bias_out_of_it():
    S = np.diag([-1.2e-3, -1.2e-3, -1.2e-3])
    wins = {
        f"t{k}": gf.windows(synthetic_trial(S, np.radians(b), seconds=30.0, seed=k), 1.0)
        for k, b in enumerate(([0.3, 0.0, -0.5], [-0.2, 0.25, 0.1]))
    }
    parts = gf.fit_pooled(wins, "b+S+D")
    np.testing.assert_allclose(parts["S"], np.eye(3) - np.linalg.inv(np.eye(3) + S), atol=1e-5)
    # and without the error the fit finds none
    clean = {k: gf.windows(synthetic_trial(np.zeros((3, 3)), np.zeros(3), 30.0, seed=9), 1.0) for k in ("a",)}
    assert np.abs(gf.fit_pooled(clean, "b+S+D")["S"]).max() < 1e-5
