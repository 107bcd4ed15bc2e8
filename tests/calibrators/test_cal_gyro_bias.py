"""gyro_bias: running mean in the window, frozen after, detection, chunking invariance, save/load."""

import json

import numpy as np
import pytest

from fusionkit.calibrators._common import CalibrationError
from fusionkit.calibrators.gyro_bias import GyroBias, MovingStats, RunningMean, bias_from_samples
from fusionkit.records import ACCEL, GPS, GYRO
from fusionkit.units import STANDARD_GRAVITY

from ._cal_helpers import assert_same_outputs, chunk, make, run

RATE = 50.0
B1 = np.array([0.02, -0.035, 0.05])  # rad/s (about 1 to 3 deg/s, as the paper's initial bias)
SIGMA = 0.004  # rad/s per sample, white


def stationary_gyro(t0, t1, bias, seed=0):
    t = np.arange(int(round(t0 * RATE)), int(round(t1 * RATE))) / RATE
    rng = np.random.default_rng(seed)
    return t, bias + SIGMA * rng.standard_normal((len(t), 3))


def test_running_mean_matches_numpy():
    w = np.random.default_rng(3).normal(0.1, 0.01, (200, 3))
    acc = RunningMean()
    for row in w.tolist():
        acc.add(row)
    mean, sigma = bias_from_samples(w)
    np.testing.assert_allclose(acc.mean, w.mean(axis=0), rtol=1e-13)
    np.testing.assert_allclose(acc.sigma(), w.std(axis=0, ddof=1) / np.sqrt(200), rtol=1e-12)
    np.testing.assert_allclose(mean, acc.mean, rtol=1e-13)
    np.testing.assert_allclose(sigma, acc.sigma(), rtol=1e-12)


def test_moving_stats_matches_numpy_window():
    rng = np.random.default_rng(4)
    t = np.arange(600) / RATE
    x = 0.05 + rng.normal(0, 0.01, (600, 3)) * (1 + (t > 6))[:, None]
    ms = MovingStats(1.0, refresh=97)
    for k in range(600):
        ms.push(t[k], x[k].tolist())
        win = x[(t > t[k] - 1.0) & (t <= t[k])]
        ref = np.sqrt(np.max(win.var(axis=0, ddof=1))) if len(win) >= 3 else np.inf
        assert ms.max_std() == pytest.approx(ref, rel=1e-9)


def test_given_window_running_mean_then_frozen():
    t, w = stationary_gyro(0.0, 30.0, B1)
    node = make(GyroBias, mode="given", window_start=2.0, window_end=12.0)
    out = run(node, {"gyro": chunk(GYRO, t, w)}, 0.0, 30.0)
    bias, sig = out["bias"].values[:, :3], out["bias"].values[:, 3:]
    before = t < 2.0
    assert np.all(bias[before] == 0.0) and np.all(np.isinf(sig[before]))
    inside = (t >= 2.0) & (t < 12.0)
    # independent: cumulative mean of the window's samples
    cum = np.cumsum(w[inside], axis=0) / np.arange(1, inside.sum() + 1)[:, None]
    np.testing.assert_allclose(bias[inside], cum, rtol=1e-10, atol=1e-15)
    after = t >= 12.0
    mean, sigma = bias_from_samples(w[inside])
    np.testing.assert_allclose(bias[after], np.broadcast_to(mean, (after.sum(), 3)), rtol=1e-12)
    np.testing.assert_allclose(sig[after][0], sigma, rtol=1e-10)
    np.testing.assert_allclose(sig[after][0], SIGMA / np.sqrt(500), rtol=0.15)  # the white-noise value
    assert np.all(np.abs(mean - B1) < 4 * SIGMA / np.sqrt(500))
    # true rate = measured - bias
    np.testing.assert_array_equal(out["gyro"].values, w - bias)
    assert node.state_metadata()["bias_rad_s"] == pytest.approx(mean.tolist())


def _moving_scenario(steady=False):
    """Still 0-20 s (bias B1), driving 20-40 s, still 40-55 s with a drifted bias B2.

    ``steady``: the drive is a steady turn (constant rates, constant specific force), which variance
    alone takes for a standstill."""
    b2 = B1 + np.array([0.004, 0.003, -0.005])
    t = np.arange(0, int(55 * RATE)) / RATE
    rng = np.random.default_rng(11)
    moving = (t >= 20) & (t < 40)
    bias = np.where((t >= 40)[:, None], b2, B1)
    if steady:
        rates = np.tile([0.0, 0.0, 0.2], (len(t), 1)) * moving[:, None]
    else:
        rates = (
            np.column_stack([0.1 * np.sin(2.1 * t), 0.08 * np.sin(1.3 * t + 1), 0.3 * np.sin(0.5 * t)])
            * moving[:, None]
        )
    w = rates + bias + SIGMA * rng.standard_normal((len(t), 3))
    f = np.array([0.0, 0.0, -STANDARD_GRAVITY]) + 0.01 * rng.standard_normal((len(t), 3))
    if steady:
        f[moving] += [0.0, 2.0, 0.0]
    else:
        f[moving] += np.column_stack([0.5 * np.sin(0.7 * t), 0.8 * np.sin(0.4 * t), 0.3 * np.sin(3 * t)])[moving]
    return t, w, f, b2


@pytest.mark.parametrize("reestimate", [False, True])
def test_detect_standstills(reestimate):
    t, w, f, b2 = _moving_scenario()
    # max_bias_change above the drift B2 - B1 (the default, 0.002 rad/s, would reject it as motion)
    node = make(GyroBias, mode="detect", reestimate=reestimate, min_still=2.0, max_bias_change=0.01)
    out = run(node, {"gyro": chunk(GYRO, t, w), "accel": chunk(ACCEL, t, f)}, 0.0, 55.0, 0.37)
    bias = out["bias"].values[:, :3]
    sig = out["bias"].values[:, 3:]
    tol = 5 * SIGMA / np.sqrt(15 * RATE)
    # nothing before the detector's first full window, the estimate from then on
    assert np.all(np.isinf(sig[t < 1.0 - 1e-9]))
    assert np.all(np.isfinite(sig[t > 1.1]))
    at = lambda s: bias[np.searchsorted(t, s)]  # noqa: E731
    assert np.all(np.abs(at(19.9) - B1) < tol)
    np.testing.assert_array_equal(at(30.0), at(21.0))  # frozen while moving
    assert np.all(np.abs(at(30.0) - B1) < tol)
    if reestimate:
        assert np.all(np.abs(at(54.9) - b2) < 2 * tol)
        np.testing.assert_array_equal(at(42.0), at(30.0))  # a new standstill counts only after min_still
    else:
        np.testing.assert_array_equal(at(54.9), at(30.0))
    # without re-estimation the detector stops once the first standstill is over
    assert node.ctx.counters["standstills"] == (2 if reestimate else 1)


def test_steady_turn_is_not_taken_for_a_standstill():
    t, w, f, b2 = _moving_scenario(steady=True)
    inputs = {"gyro": chunk(GYRO, t, w), "accel": chunk(ACCEL, t, f)}
    node = make(GyroBias, mode="detect", reestimate=True, max_bias_change=0.01)
    bias = run(node, inputs, 0.0, 55.0, 0.37)["bias"].values[:, :3]
    at = lambda s: bias[np.searchsorted(t, s)]  # noqa: E731
    assert node.ctx.counters["standstills"] == 3 and node.ctx.counters["standstills_rejected"] == 1
    np.testing.assert_array_equal(at(39.9), at(21.0))  # the turn's 0.2 rad/s never entered the bias
    assert np.all(np.abs(at(54.9) - b2) < 2 * 5 * SIGMA / np.sqrt(15 * RATE))
    # with GPS speed connected the turn is not even a candidate
    tg = np.arange(0.0, 55.0, 1.0)
    speed = np.where((tg >= 20) & (tg < 40), 10.0, 0.0)
    gps = chunk(GPS, tg, np.column_stack([0 * tg, speed, speed, 0 * tg, 0 * tg, np.ones_like(tg)]))
    node = make(GyroBias, mode="detect", reestimate=True, max_bias_change=0.01)
    run(node, inputs | {"gps": gps}, 0.0, 55.0, 0.37)
    assert node.ctx.counters["standstills"] == 2 and "standstills_rejected" not in node.ctx.counters


@pytest.mark.parametrize("mode", ["given", "detect"])
def test_result_does_not_depend_on_window_length(mode):
    t, w, f, _ = _moving_scenario()
    inputs = {"gyro": chunk(GYRO, t, w), "accel": chunk(ACCEL, t, f)}
    kw = dict(mode=mode, window_start=1.0, window_end=15.0, reestimate=True)
    one = run(make(GyroBias, **kw), inputs, 0.0, 55.0)
    many = run(make(GyroBias, **kw), inputs, 0.0, 55.0, 0.37)
    assert_same_outputs(one, many)


def test_nonfinite_samples_are_skipped_and_counted():
    t, w = stationary_gyro(0.0, 10.0, B1)
    w[[10, 20, 30]] = np.nan
    node = make(GyroBias, window_end=10.0)
    out = run(node, {"gyro": chunk(GYRO, t, w)}, 0.0, 10.0)
    assert node.ctx.counters["nonfinite_gyro"] == 3
    np.testing.assert_allclose(out["bias"].values[-1, :3], np.nanmean(w, axis=0), rtol=1e-12)


def test_save_load_round_trip(tmp_path):
    t, w = stationary_gyro(0.0, 20.0, B1)
    path = tmp_path / "gyro.json"
    a = make(GyroBias, window_end=10.0, save=str(path))
    run(a, {"gyro": chunk(GYRO, t, w)}, 0.0, 20.0)
    doc = json.loads(path.read_text())
    assert doc["calibrator"] == "gyro_bias" and doc["values"]["bias"]["unit"] == "rad/s"
    b = make(GyroBias, window_start=100.0, window_end=200.0, load=str(path))
    out = run(b, {"gyro": chunk(GYRO, t, w)}, 0.0, 20.0)
    np.testing.assert_array_equal(out["bias"].values[0, :3], a.state.estimate)  # from the first sample
    np.testing.assert_array_equal(out["bias"].values[0, 3:], a.state.sigma)


def test_load_of_another_kind_is_refused(tmp_path):
    from fusionkit.calibrators._persist import save_calibration

    path = tmp_path / "mag.json"
    save_calibration(str(path), "mag_ellipsoid", "magcal", {"hard_iron": ([1, 2, 3], "uT")})
    with pytest.raises(CalibrationError, match=r"'mag_ellipsoid' calibration.*not a 'gyro_bias'"):
        make(GyroBias, name="gb", load=str(path))


def test_bad_window_is_refused():
    with pytest.raises(CalibrationError, match=r"node 'gb' \(gyro_bias\): window_end=1 s"):
        make(GyroBias, name="gb", window_start=5.0, window_end=1.0)
