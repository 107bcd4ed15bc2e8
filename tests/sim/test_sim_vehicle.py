"""The sim_vehicle source: its streams, their truth, reproducibility, independence of the random streams,
window-length independence of read()."""

import json
import math

import numpy as np
import pytest

from fusionkit.math.rotations import euler_to_quat, wrap_pi
from fusionkit.node import NodeContext, Source
from fusionkit.records import ACCEL, ATTITUDE, GPS, GYRO, GYRO_BIAS, MAG
from fusionkit.sim import trajectory as tr
from fusionkit.sources.sim_vehicle import SimVehicle

D = math.pi / 180
G = 9.80665
CLEAN = dict(
    gyro_noise_density=0.0,
    gyro_bias_instability=0.0,
    gyro_turn_on_bias=0.0,
    gyro_scale_factor=0.0,
    gyro_nonlinearity=0.0,
    accel_noise=0.0,
    accel_bias_instability=0.0,
    accel_turn_on_bias=0.0,
    accel_scale_factor=0.0,
    accel_nonlinearity=0.0,
    mag_noise=0.0,
    gps_velocity_noise=0.0,
    gps_vertical_velocity_noise=0.0,
)


def make(**overrides) -> SimVehicle:
    params = {p.name: p.default for p in SimVehicle.params}
    unknown = set(overrides) - set(params)
    assert not unknown, unknown
    params.update(overrides)
    return SimVehicle(params, NodeContext("sim"))


def read_all(src):
    return src.read(math.inf)


@pytest.fixture(scope="module")
def test1():
    src = make(preset="test1")
    return src, read_all(src)


def test_declares_a_source_with_typed_ports():
    assert issubclass(SimVehicle, Source) and SimVehicle.name == "sim_vehicle"
    types = {p.name: p.types for p in SimVehicle.outputs}
    assert types == {
        "gyro": ("gyro",),
        "accel": ("accel",),
        "mag": ("mag",),
        "gps": ("gps",),
        "reference": ("attitude",),
        "truth_bias": ("gyro_bias",),
    }
    assert all(p.doc for p in SimVehicle.params)


def test_registered_by_the_builtin_sources_hook():
    pytest.importorskip("fusionkit.sources.mcap_replay")
    from fusionkit.sources import fusionkit_sources

    assert SimVehicle in fusionkit_sources()


def test_full_preset_has_the_rates_and_types(test1):
    # (how fast it generates is a benchmark's question, not a test's: timings fail on a loaded machine)
    src, out = test1
    assert {k: c.rtype for k, c in out.items()} == {
        "gyro": GYRO,
        "accel": ACCEL,
        "mag": MAG,
        "gps": GPS,
        "reference": ATTITUDE,
        "truth_bias": GYRO_BIAS,
    }
    assert len(out["gyro"]) == 29000 and len(out["mag"]) == 29000 and len(out["gps"]) == 580
    np.testing.assert_array_equal(out["gyro"].t, np.arange(29000) / 50.0)
    np.testing.assert_array_equal(out["gps"].t, np.arange(580.0))
    assert src.start_time() == 0.0 and src.end_time() == pytest.approx(579.98)
    assert src.exhausted
    assert all(len(c) == 0 for c in src.read(math.inf).values())


def test_presets_durations_and_stationary_periods():
    for preset, duration, first in (("test1", 580.0, 55.0), ("test2", 550.0, 40.0)):
        src = make(preset=preset, gps_rate=10.0)
        gps = read_all(src)["gps"]
        assert src.end_time() == pytest.approx(duration - 0.02)
        stops = src.state_metadata()["stationary_intervals_s"]
        assert stops[0] == [0.0, first]
        t = src.truth.t
        assert np.all(src.truth.speed[t < first] == 0.0) and np.all(src.truth.speed[(t > first) & (t < first + 2)] > 0)
        total = sum(b - a for a, b in stops)
        if preset == "test2":
            assert 90 <= total <= 110
        # the GPS sees it: a stopped receiver reports only noise
        assert np.all(gps.col("speed")[gps.t < first] < 0.6)


def test_duration_override_is_a_prefix_and_too_long_is_refused(test1):
    _, full = test1
    short = read_all(make(preset="test1", duration=60.0))
    for port in full:
        n = len(short[port])
        assert n and short[port].t[-1] < 60.0
        np.testing.assert_array_equal(short[port].values, full[port].values[:n])
    with pytest.raises(ValueError, match="duration 600 s must be in"):
        make(preset="test1", duration=600.0)


def test_same_seed_same_output_different_seed_different(test1):
    _, a = test1
    b = read_all(make(preset="test1"))
    c = read_all(make(preset="test1", seed=1))
    for port in a:
        np.testing.assert_array_equal(a[port].values, b[port].values)
    for port in ("gyro", "accel", "mag", "gps", "truth_bias"):
        assert not np.allclose(a[port].values, c[port].values, equal_nan=True)
    np.testing.assert_array_equal(a["reference"].values, c["reference"].values)  # the route is the route


def test_each_sensor_draws_from_its_own_stream(test1):
    _, a = test1
    b = read_all(make(preset="test1", gps_rate=5.0, mag_noise=1.0, accel_noise=0.1, gps_velocity_noise=1.0))
    for port in ("gyro", "truth_bias", "reference"):
        np.testing.assert_array_equal(a[port].values, b[port].values)
    assert not np.array_equal(a["accel"].values, b["accel"].values)
    c = read_all(make(preset="test1", gyro_noise_density=0.1 * D))
    np.testing.assert_array_equal(a["accel"].values, c["accel"].values)
    np.testing.assert_array_equal(a["mag"].values, c["mag"].values)
    np.testing.assert_array_equal(a["gps"].values, c["gps"].values)


def test_results_do_not_depend_on_the_read_window(test1):
    _, whole = test1
    src = make(preset="test1")
    parts = {k: [] for k in whole}
    t_end = 0.0
    while not src.exhausted:
        t_end += 0.37
        for k, c in src.read(t_end).items():
            assert np.all(c.t < t_end)
            parts[k].append(c)
    assert t_end < 581
    for k in whole:
        joined = type(whole[k]).concat(parts[k])
        np.testing.assert_array_equal(joined.t, whole[k].t)
        np.testing.assert_array_equal(joined.values, whole[k].values)


def test_reference_is_the_true_attitude_and_bias_truth_has_zero_uncertainty(test1):
    src, out = test1
    ref = out["reference"]
    np.testing.assert_array_equal(ref.t, out["gyro"].t)
    r, p, h = ref.col("roll"), ref.col("pitch"), ref.col("heading")
    np.testing.assert_allclose(ref.cols("qw", "qx", "qy", "qz"), euler_to_quat(r, p, h), atol=1e-12)
    assert np.all((h > -np.pi) & (h <= np.pi))
    bias = out["truth_bias"]
    np.testing.assert_array_equal(bias.cols("sx", "sy", "sz"), 0.0)
    meta = src.state_metadata()
    np.testing.assert_allclose(
        bias.cols("bx", "by", "bz").mean(axis=0), meta["gyro_turn_on_bias_rad_s"], atol=4 * 0.01 * D
    )
    # at rest (first 55 s) the gyro reads the bias plus noise: its mean matches the true bias's mean
    still = out["gyro"].t < 55.0
    err = out["gyro"].values[still].mean(axis=0) - bias.cols("bx", "by", "bz")[still].mean(axis=0)
    assert np.all(np.abs(err) < 5 * 0.25 * D / math.sqrt(still.sum()))


def test_clean_sensors_read_the_truth_exactly():
    src = make(
        preset="test2",
        duration=200.0,
        mag_hard_iron=[0.0, 0.0, 0.0],
        mag_soft_iron=[1, 0, 0, 0, 1, 0, 0, 0, 1],
        **CLEAN,
    )
    out = read_all(src)
    np.testing.assert_allclose(out["gyro"].values, src.truth.body_rate, rtol=1e-15, atol=1e-18)
    np.testing.assert_allclose(out["accel"].values, src.truth.specific_force, rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(out["mag"].values, axis=1), 47.0, rtol=1e-13)
    still = src.truth.t < 40.0
    np.testing.assert_allclose(np.linalg.norm(out["accel"].values[still], axis=1), G, rtol=1e-14)
    gps = out["gps"]
    truth = tr.evaluate(src.route, gps.t)
    np.testing.assert_allclose(gps.cols("vn", "ve", "vd"), truth.velocity_ned, atol=1e-12)
    np.testing.assert_allclose(gps.col("speed"), truth.speed * np.cos(truth.pitch), atol=1e-12)
    np.testing.assert_array_equal(gps.col("valid"), 1.0)


def test_magnetometer_carries_the_metadata_hard_and_soft_iron():
    src = make(preset="test1", duration=120.0, mag_noise=0.0)
    out = read_all(src)
    meta = src.state_metadata()
    S, h = np.array(meta["mag_soft_iron"]), np.array(meta["mag_hard_iron_uT"])
    m_body = np.einsum("nji,j->ni", src.truth.dcm, meta["mag_field_ned_uT"])
    np.testing.assert_allclose(out["mag"].values, m_body @ S.T + h, atol=1e-12)
    assert meta["mag_declination_rad"] == pytest.approx(5 * D)
    json.dumps(meta)  # serialisable


def test_magnetic_disturbance_adds_its_magnitude_in_its_interval():
    base = dict(preset="test1", duration=100.0, mag_noise=0.0, mag_soft_iron=[1, 0, 0, 0, 1, 0, 0, 0, 1])
    clean = read_all(make(**base))["mag"]
    dist = read_all(make(**base, mag_disturbances=[60.0, 70.0, 15.0]))["mag"]
    diff = np.linalg.norm(dist.values - clean.values, axis=1)
    inside = (dist.t >= 60.0) & (dist.t < 70.0)
    np.testing.assert_allclose(diff[inside], 15.0, rtol=1e-12)
    np.testing.assert_array_equal(diff[~inside], 0.0)


def test_gps_course_is_the_true_heading_when_moving(test1):
    src, out = test1
    gps = out["gps"]
    truth = tr.evaluate(src.route, gps.t)
    horizontal = truth.speed * np.cos(truth.pitch)
    moving = horizontal > 3.0
    err = wrap_pi(gps.col("course")[moving] - truth.heading[moving])
    # cross-track velocity noise 0.1 m/s over the speed: the course noise, rad
    sigma = 0.1 / horizontal[moving]
    assert np.all(np.abs(err) < 5 * sigma)
    assert np.std(err / sigma) == pytest.approx(1.0, abs=0.15)
    assert np.all((gps.col("course") >= 0) & (gps.col("course") < 2 * np.pi))


def test_gps_outages_invalidate_the_fixes():
    out = read_all(make(preset="test1", duration=100.0, gps_outages=[10.0, 20.0, 70.5, 72.0]))["gps"]
    lost = ((out.t >= 10) & (out.t < 20)) | ((out.t >= 70.5) & (out.t < 72))
    np.testing.assert_array_equal(out.col("valid"), np.where(lost, 0.0, 1.0))
    assert np.all(np.isnan(out.cols("course", "speed", "vn", "ve", "vd")[lost]))
    assert np.all(np.isfinite(out.values[~lost]))
    held = read_all(make(preset="test1", duration=100.0, gps_outages=[10.0, 20.0], gps_outage_fill="hold"))["gps"]
    np.testing.assert_array_equal(held.values[10:20, :5], np.tile(held.values[9, :5], (10, 1)))
    with pytest.raises(ValueError, match="groups of 2"):
        make(preset="test1", duration=10.0, gps_outages=[1.0, 2.0, 3.0])


def test_gyro_saturates_at_its_range():
    # the vehicle's turns reach about 25 deg/s; a 10 deg/s range must clip them
    src = make(preset="test1", gyro_range=10 * D, **CLEAN)
    wz = read_all(src)["gyro"].col("wz")
    assert np.abs(src.truth.body_rate[:, 2]).max() > 20 * D
    assert np.abs(wz).max() == pytest.approx(10 * D, rel=1e-15)
    np.testing.assert_array_equal(
        wz[np.abs(src.truth.body_rate[:, 2]) > 10 * D],
        10 * D * np.sign(src.truth.body_rate[np.abs(src.truth.body_rate[:, 2]) > 10 * D, 2]),
    )


def test_earth_rate_is_added_when_asked():
    src = make(preset="test1", duration=10.0, earth_rate=True, latitude=35.7 * D, **CLEAN)
    g = read_all(src)["gyro"].values
    np.testing.assert_allclose(np.linalg.norm(g, axis=1), 7.292115e-5, rtol=1e-12)
    # level at rest: the vertical component is -Omega sin(lat) along body z (down)
    level = make(preset="test1", duration=10.0, earth_rate=True, grade_amplitude=0.0, **CLEAN)
    gz = read_all(level)["gyro"].col("wz")
    np.testing.assert_allclose(gz, -7.292115e-5 * math.sin(35.7 * D), rtol=1e-12)


def test_other_rates_and_read_only_chunks(test1):
    _, a = test1
    src = make(preset="test1", duration=30.0, mag_rate=10.0, imu_rate=100.0)
    out = read_all(src)
    np.testing.assert_array_equal(out["mag"].t, np.arange(300) / 10.0)
    np.testing.assert_array_equal(out["gyro"].t, np.arange(3000) / 100.0)
    np.testing.assert_allclose(out["reference"].values[::10], a["reference"].values[: 30 * 50 : 5], atol=1e-15)
    with pytest.raises(ValueError, match="read-only"):
        out["gyro"].values[0, 0] = 1.0


def test_config_values_with_units_convert_through_the_param_schema():
    from fusionkit.graph import check_param

    schema = {p.name: p for p in SimVehicle.params}
    given = {
        "gyro_noise_density": "0.05 deg/s/sqrt(Hz)",
        "gyro_turn_on_bias": "3 deg/s",
        "accel_turn_on_bias": "0.02 g",
        "accel_range": "18 g",
        "mag_field": "0.47 gauss",
        "mag_inclination": "55 deg",
        "duration": "1 min",
        "gps_outages": ["10 s", 20],
        "mag_hard_iron": ["60 mG", 0, 0],
    }
    params = {p.name: p.default for p in SimVehicle.params}
    params.update({k: check_param(schema[k], v) for k, v in given.items()})
    assert params["gyro_noise_density"] == pytest.approx(0.05 * D)
    assert params["accel_turn_on_bias"] == pytest.approx(0.02 * G)
    assert params["mag_field"] == pytest.approx(47.0)
    assert params["gps_outages"] == [10.0, 20.0] and params["mag_hard_iron"][0] == pytest.approx(6.0)
    src = SimVehicle(params, NodeContext("sim"))
    assert src.end_time() == pytest.approx(59.98)
    for p in schema.values():  # every default passes its own schema
        check_param(p, list(p.default) if isinstance(p.default, tuple) else p.default)
