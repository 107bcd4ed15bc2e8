"""Sensor error models against analytic values: Allan deviation, Gauss-Markov statistics, noise density,
the deterministic error terms, saturation, the magnetometer and the GPS."""

import math

import numpy as np
import pytest
from scipy.signal import welch

from fusionkit.math.rotations import euler_to_matrix, wrap_pi
from fusionkit.sim import sensors as sn

D = math.pi / 180
ADIS_GYRO = sn.TriadSpec(
    noise_density=0.05 * D,
    bias_instability=0.01 * D,
    bias_correlation_time=100.0,
    turn_on_bias=3 * D,
    scale_factor=0.005,
    nonlinearity=0.001,
    full_scale=150 * D,
)


def _no_errors():
    return sn.TriadErrors(np.zeros(3), np.zeros(3), np.zeros(3))


def test_allan_deviation_of_white_noise_and_of_a_rate_ramp():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((200_000, 2))
    tau, adev = sn.allan_deviation(x, 100.0, m=np.array([1, 10, 100]))
    np.testing.assert_allclose(tau, [0.01, 0.1, 1.0])
    # white noise of per-sample sigma 1: adev = 1 / sqrt(m)
    np.testing.assert_allclose(adev, np.tile(1 / np.sqrt([1, 10, 100]), (2, 1)).T, rtol=0.05)
    # a rate ramp R t: adev = R tau / sqrt(2), exactly (the integrated signal is quadratic)
    rate = 50.0
    ramp = 0.3 * np.arange(5000) / rate
    tau, adev = sn.allan_deviation(ramp, rate, m=np.array([1, 7, 100, 1000]))
    np.testing.assert_allclose(adev, 0.3 * tau / math.sqrt(2), rtol=1e-9)
    with pytest.raises(ValueError, match="cluster sizes"):
        sn.allan_deviation(ramp, rate, m=np.array([3000]))


def test_gauss_markov_adev_limits():
    # small tau: rate random walk sigma sqrt(2 tau / (3 T)); large tau: white sigma sqrt(2 T / tau)
    assert sn.gauss_markov_adev(0.01, 2.0, 100.0) == pytest.approx(2.0 * math.sqrt(2 * 0.01 / 300), rel=1e-4)
    assert sn.gauss_markov_adev(1e6, 2.0, 100.0) == pytest.approx(2.0 * math.sqrt(200 / 1e6), rel=1e-3)
    tau = np.logspace(0, 4, 4001)
    a = sn.gauss_markov_adev(tau, 1.0, 100.0)
    assert a.max() == pytest.approx(0.6174, abs=1e-3)
    assert tau[a.argmax()] == pytest.approx(189.1, rel=0.01)


def test_gauss_markov_statistics():
    rng = np.random.default_rng(1)
    dt, T, sigma = 0.02, 0.5, 2.0
    x = sn.gauss_markov(400_000, dt, sigma, T, rng)
    assert x.std(axis=0) == pytest.approx(np.full(3, sigma), rel=0.03)
    lag = 10
    r = (x[lag:] * x[:-lag]).mean(axis=0) / x.var(axis=0)
    np.testing.assert_allclose(r, math.exp(-lag * dt / T), atol=0.02)
    # a shorter run is a prefix of a longer one
    a = sn.gauss_markov(100, dt, sigma, T, np.random.default_rng(5))
    b = sn.gauss_markov(50, dt, sigma, T, np.random.default_rng(5))
    np.testing.assert_array_equal(a[:50], b)
    const = sn.gauss_markov(10, dt, sigma, math.inf, np.random.default_rng(5))
    np.testing.assert_array_equal(const, np.tile(const[0], (10, 1)))


@pytest.fixture(scope="module")
def gyro_at_rest():
    """4000 s of an ADIS16407-class gyro at rest, 50 Hz."""
    rate = 50.0
    errors = sn.draw_triad_errors(ADIS_GYRO, np.random.default_rng(2))
    meas, bias = sn.simulate_triad(
        np.zeros((200_000, 3)), rate, ADIS_GYRO, errors, np.random.default_rng(3), np.random.default_rng(4)
    )
    return rate, meas, bias, errors


def test_gyro_noise_density_and_allan_deviation(gyro_at_rest):
    rate, meas, _, _ = gyro_at_rest
    f, psd = welch(meas, fs=rate, nperseg=1024, axis=0)  # one-sided PSD, (rad/s)^2/Hz
    band = (f > 1.0) & (f < 20.0)
    density = np.sqrt(psd[band].mean(axis=0))
    # the brief asks for 20 %; 200 000 samples resolve it to about 1 %
    np.testing.assert_allclose(density, ADIS_GYRO.noise_density, rtol=0.05)
    tau, adev = sn.allan_deviation(meas, rate, m=np.array([50]))
    np.testing.assert_allclose(adev[0], ADIS_GYRO.noise_density / math.sqrt(2 * 1.0), rtol=0.2)
    # per-sample sigma: density sqrt(rate / 2) = 0.25 deg/s at 50 Hz (the drift adds 0.01 deg/s in quadrature)
    np.testing.assert_allclose(meas.std(axis=0), ADIS_GYRO.noise_density * math.sqrt(rate / 2), rtol=0.05)


def test_gyro_allan_curve_matches_white_plus_gauss_markov(gyro_at_rest):
    rate, meas, _, _ = gyro_at_rest
    tau, adev = sn.allan_deviation(meas, rate, m=np.array([5, 50, 500, 5000, 20_000]))
    model = np.sqrt(
        ADIS_GYRO.noise_density**2 / (2 * tau)
        + sn.gauss_markov_adev(tau, ADIS_GYRO.bias_instability, ADIS_GYRO.bias_correlation_time) ** 2
    )
    pooled = np.sqrt((adev**2).mean(axis=1))  # three axes pooled
    np.testing.assert_allclose(pooled, model, rtol=0.2)
    # bias instability: the Allan floor is of the configured order (about 0.65 of the Gauss-Markov sigma here)
    tau, adev = sn.allan_deviation(meas, rate, m=np.unique(np.logspace(0, np.log10(20_000), 40).astype(int)))
    floor = np.sqrt((adev**2).mean(axis=1)).min()
    assert 0.4 * ADIS_GYRO.bias_instability < floor < 1.0 * ADIS_GYRO.bias_instability


def test_truth_bias_is_the_additive_part(gyro_at_rest):
    rate, meas, bias, errors = gyro_at_rest
    residual = meas - bias
    np.testing.assert_allclose(residual.mean(axis=0), 0.0, atol=5 * 0.25 * D / math.sqrt(len(meas)))
    np.testing.assert_allclose(bias[0], errors.turn_on_bias, atol=5 * ADIS_GYRO.bias_instability)
    assert np.all(np.abs(bias - errors.turn_on_bias).std(axis=0) < 2 * ADIS_GYRO.bias_instability)


def test_turn_on_bias_and_scale_factor_draws_have_the_configured_spread():
    rng = np.random.default_rng(6)
    draws = [sn.draw_triad_errors(ADIS_GYRO, rng) for _ in range(3000)]
    b = np.array([d.turn_on_bias for d in draws])
    s = np.array([d.scale_factor for d in draws])
    k = np.array([d.nonlinearity for d in draws])
    np.testing.assert_allclose(b.std(axis=0), 3 * D, rtol=0.06)
    np.testing.assert_allclose(s.std(axis=0), 0.005, rtol=0.06)
    np.testing.assert_allclose(np.abs(k), 0.001 / (150 * D), rtol=1e-15)
    assert 0.4 < (k > 0).mean() < 0.6


def test_apply_triad_terms_and_saturation():
    errors = sn.TriadErrors(
        turn_on_bias=np.array([0.01, -0.02, 0.03]),
        scale_factor=np.array([0.01, 0.0, -0.02]),
        nonlinearity=np.array([0.001, -0.002, 0.0]) / (150 * D),
    )
    true = np.array([[1.0, -0.5, 0.2]])
    out = sn.apply_triad(true, errors, np.zeros((1, 3)), np.zeros((1, 3)), 150 * D)
    expected = [1.01 * 1.0 + 0.001 / (150 * D) + 0.01, -0.5 - 0.002 / (150 * D) * 0.25 - 0.02, 0.98 * 0.2 + 0.03]
    np.testing.assert_allclose(out[0], expected, rtol=1e-14)
    # the nonlinearity reaches its percentage of full scale at full scale
    full = np.array([[150 * D, 0.0, 0.0]])
    err = (
        sn.apply_triad(
            full,
            sn.TriadErrors(np.zeros(3), np.zeros(3), np.array([0.001, 0, 0]) / (150 * D)),
            np.zeros((1, 3)),
            np.zeros((1, 3)),
            1e9,
        )[0, 0]
        - 150 * D
    )
    assert err == pytest.approx(0.001 * 150 * D, rel=1e-12)
    # saturation at +-150 deg/s
    big = np.array([[200 * D, -400 * D, 149 * D]])
    out = sn.apply_triad(big, _no_errors(), np.zeros((1, 3)), np.zeros((1, 3)), 150 * D)
    np.testing.assert_array_equal(out[0], [150 * D, -150 * D, 149 * D])


def test_earth_field_and_magnetometer():
    m = sn.earth_field_ned(47.0, 55 * D, 5 * D)
    assert np.linalg.norm(m) == pytest.approx(47.0, rel=1e-14)
    assert math.atan2(m[2], math.hypot(m[0], m[1])) == pytest.approx(55 * D, rel=1e-14)
    assert math.atan2(m[1], m[0]) == pytest.approx(5 * D, rel=1e-14)
    # clean sensor: tilt compensation (bplpo-math.md section 6) gives the magnetic heading = true - declination
    roll, pitch, heading = np.array([0.3, -0.2, 0.1]), np.array([0.1, 0.25, -0.15]), np.array([0.5, 2.5, -2.0])
    R = euler_to_matrix(roll, pitch, heading)
    z = np.zeros((3, 3))
    mb = sn.magnetometer(R, m, np.eye(3), np.zeros(3), z, 200.0)
    mx, my, mz = mb.T
    mhx = mx * np.cos(pitch) + my * np.sin(pitch) * np.sin(roll) + mz * np.cos(roll) * np.sin(pitch)
    mhy = my * np.cos(roll) - mz * np.sin(roll)
    np.testing.assert_allclose(wrap_pi(np.arctan2(-mhy, mhx) - (heading - 5 * D)), 0.0, atol=1e-12)
    # hard and soft iron: measured = S m_body + h, then clipped
    S = np.array([[1.05, 0.02, 0.0], [0.02, 0.95, 0.01], [0.0, 0.01, 1.0]])
    h = np.array([10.0, -5.0, 3.0])
    out = sn.magnetometer(R, m, S, h, z, 200.0)
    np.testing.assert_allclose(out, mb @ S.T + h, rtol=1e-14)
    out = sn.magnetometer(R, m, np.eye(3), np.array([0.0, 0.0, 190.0]), z, 200.0)
    assert np.all(out[:, 2] == 200.0)


def test_disturbance_field():
    t = np.arange(0.0, 10.0, 0.5)
    d = sn.random_unit_vectors(2, np.random.default_rng(0))
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
    f = sn.disturbance_field(t, np.array([[2.0, 4.0, 10.0], [3.0, 5.0, 5.0]]), d)
    np.testing.assert_array_equal(f[t < 2.0], 0.0)
    np.testing.assert_allclose(f[(t >= 2.0) & (t < 3.0)], np.tile(10.0 * d[0], (2, 1)))
    np.testing.assert_allclose(f[(t >= 3.0) & (t < 4.0)], np.tile(10.0 * d[0] + 5.0 * d[1], (2, 1)))
    np.testing.assert_array_equal(f[t >= 5.0], 0.0)


def test_gps_fix_course_speed_noise_and_outages():
    t = np.arange(10.0)
    course_true = np.linspace(0.0, 2 * np.pi, 10, endpoint=False)
    v = np.column_stack([8 * np.cos(course_true), 8 * np.sin(course_true), np.full(10, 0.3)])
    fix = sn.gps_fix(v, t, 0.0, 0.0, np.empty((0, 2)), "nan", np.random.default_rng(0))
    np.testing.assert_allclose(wrap_pi(fix.course - course_true), 0.0, atol=1e-12)
    assert np.all((fix.course >= 0) & (fix.course < 2 * np.pi))
    np.testing.assert_allclose(fix.speed, 8.0)
    np.testing.assert_allclose(fix.velocity_ned, v)
    np.testing.assert_array_equal(fix.valid, 1.0)
    # noise statistics
    n = 20000
    fix = sn.gps_fix(np.zeros((n, 3)), np.arange(n), 0.1, 0.2, np.empty((0, 2)), "nan", np.random.default_rng(1))
    np.testing.assert_allclose(fix.velocity_ned.std(axis=0), [0.1, 0.1, 0.2], rtol=0.03)
    # outages
    outages = np.array([[2.0, 4.0], [7.0, 7.5]])
    fix = sn.gps_fix(v, t, 0.0, 0.0, outages, "nan", np.random.default_rng(0))
    np.testing.assert_array_equal(fix.valid, [1, 1, 0, 0, 1, 1, 1, 0, 1, 1])
    assert np.all(np.isnan(fix.velocity_ned[[2, 3, 7]])) and np.all(np.isnan(fix.course[[2, 3, 7]]))
    held = sn.gps_fix(v, t, 0.0, 0.0, outages, "hold", np.random.default_rng(0))
    np.testing.assert_array_equal(held.valid, fix.valid)
    np.testing.assert_allclose(held.velocity_ned[[2, 3, 7]], v[[1, 1, 6]])
    held = sn.gps_fix(v, t, 0.0, 0.0, np.array([[0.0, 1.5]]), "hold", np.random.default_rng(0))
    assert np.all(np.isnan(held.speed[:2])) and held.speed[2] == pytest.approx(8.0)
    with pytest.raises(ValueError, match="fill"):
        sn.gps_fix(v, t, 0.0, 0.0, outages, "zero", np.random.default_rng(0))
