"""The ``mekf`` estimator and the shared quaternion machinery (rest, gating, magnetic disturbances) on a
simulated tumbling body with known truth (quaternion_sim.py), plus unit tests of the pieces."""

import math

import numpy as np
import pytest

from fusionkit.estimators._quaternion_common import (
    STATUS, MagDisturbanceDetector, QuaternionSettings, RestDetector, accel_noise_density, default_params,
    project_correction)
from fusionkit.estimators.mekf import Mekf, inv_small
from fusionkit.math import rotations as rot
from fusionkit.node import NodeContext
from fusionkit.records import ACCEL, GYRO, MAG, Chunk
from fusionkit.units import STANDARD_GRAVITY

from .quaternion_sim import BIAS, SETTLED, attitude_errors, clean_field_params, errors_deg, run, simulate

@pytest.fixture(scope="module")
def tumbling():
    return simulate()


@pytest.fixture(scope="module")
def tumbling_run(tumbling):
    return run(Mekf, clean_field_params(Mekf), tumbling, 0.5)


@pytest.fixture(scope="module")
def magnet_sim():
    return simulate(magnet_window=(14.0, 19.0))


def test_simulation_passes_through_pitch_90(tumbling):
    pitch = np.degrees(rot.quat_to_euler(tumbling.q)[:, 1])
    assert pitch.max() > 89.5 and pitch.min() < -89.0
    assert np.abs(tumbling.gyro).max() > 4.0


def test_inclination_below_1_deg_and_heading_tracks(tumbling, tumbling_run):
    _, out = tumbling_run
    t, (tot, hd, inc) = attitude_errors(tumbling, out)
    late = t > SETTLED
    assert inc[late].max() < 1.0
    assert np.sqrt(np.mean(hd[late] ** 2)) < 1.0
    assert np.isfinite(out["attitude"].values).all()
    # through the loop itself (pitch +-90 deg at 4 rad/s, 4 s after the start) the tilt stays right as well
    loop = (t > 4.0) & (t < 7.0)
    assert inc[loop].max() < 1.0 and tot[loop].max() < 4.0


def test_bias_converges_to_the_injected_bias(tumbling, tumbling_run):
    node, out = tumbling_run
    b = out["bias"]
    err = np.degrees(b.cols("bx", "by", "bz")[-1] - BIAS)
    assert np.all(np.abs(err) < 0.1), err                   # deg/s, injected 0.7 to 1.1 deg/s
    sig = np.degrees(b.cols("sx", "sy", "sz")[-1])
    assert np.all(sig < 0.2) and np.all(np.abs(err) < 3 * sig + 0.02)
    st = out["status"]
    at_rest = st.col("rest") > 0.5
    # rest is found in both rest phases (after the low-pass settles and rest_min_time) and never while moving
    assert at_rest[(st.t > 2.0) & (st.t < 3.9)].all()
    assert at_rest[(st.t > 27.5) & (st.t < 27.95)].all()
    turning = np.linalg.norm(tumbling.gyro - BIAS, axis=1) > 0.1        # rad/s, true rate
    assert not at_rest[turning[np.searchsorted(tumbling.t, st.t)]].any()


@pytest.mark.slow
def test_magnet_is_rejected_and_heading_stays_bounded(magnet_sim):
    node, out = run(Mekf, clean_field_params(Mekf), magnet_sim, 0.5)
    t, (tot, hd, inc) = attitude_errors(magnet_sim, out)
    st = out["status"]
    strong = (st.t > 14.5) & (st.t < 18.5)
    assert st.col("mag_rejected")[strong].mean() > 0.95
    assert st.col("mag_rejected")[st.t < 13.5].max() == 0.0
    assert st.col("mag_rejected")[st.t > 20.0].max() == 0.0
    assert hd[t > SETTLED].max() < 5.0         # the ramp-up below the thresholds pulls a little
    assert inc[t > SETTLED].max() < 1.0
    assert node.ctx.counters["mag.rejected"] > 0
    # without rejection the same magnet pulls the heading far off: the test can fail
    _, out_off = run(Mekf, clean_field_params(Mekf, mag_norm_threshold=100.0, mag_dip_threshold=math.pi), magnet_sim, 0.5)
    _, (_, hd_off, _) = attitude_errors(magnet_sim, out_off)
    assert hd_off[t > SETTLED].max() > 10.0


def test_window_length_does_not_change_results():
    sim = simulate(duration=12.0)
    _, a = run(Mekf, clean_field_params(Mekf), sim, 0.37)
    _, b = run(Mekf, clean_field_params(Mekf), sim, 1.3)
    for k in ("attitude", "bias", "status"):
        np.testing.assert_array_equal(a[k].t, b[k].t)
        np.testing.assert_allclose(a[k].values, b[k].values, rtol=0, atol=1e-12)


def test_6d_mode_flags_drifting_heading(tumbling):
    _, out = run(Mekf, clean_field_params(Mekf), tumbling, 1.0, with_mag=False)
    st = out["status"]
    assert st.col("mag_available").max() == 0.0 and st.col("mag_rejected").max() == 0.0
    t, (tot, hd, inc) = attitude_errors(tumbling, out)
    assert inc[t > SETTLED].max() < 1.0
    # heading is not observed: its uncertainty grows while moving (it only stays put at rest)
    hs = st.col("heading_sigma")
    assert hs[-1] > 1.0            # rad: initialised as unknown


def test_nan_taps_and_sustained_acceleration():
    sim = simulate(duration=20.0)
    acc = sim.accel.copy()
    gyr = sim.gyro.copy()
    acc[300] = np.nan
    gyr[310] = np.nan
    acc[1200:1203] += np.array([0.0, 40.0, 0.0])            # a tap: 4 g for 30 ms
    # a sustained acceleration of 4.2 m/s^2 (3 north, 3 up) for 4 s, seen in body axes
    sus = (sim.t >= 15.0) & (sim.t < 19.0)
    R = rot.quat_to_matrix(sim.q[sus])
    acc[sus] += np.einsum("nji,j->ni", R, np.array([3.0, 0.0, -3.0]))
    node = Mekf(clean_field_params(Mekf), NodeContext("mekf"))
    out = node.process({"gyro": Chunk(GYRO, sim.t, gyr), "accel": Chunk(ACCEL, sim.t, acc),
                        "mag": Chunk(MAG, sim.t, sim.mag)}, sim.t[-1] + 1.0)
    assert node.ctx.counters["accel.nan"] == 1 and node.ctx.counters["gyro.nan"] == 1
    st = out["status"]
    gated = st.col("accel_gated") > 0.5
    assert not gated[st.t < 15.0].any()                     # the tap is averaged out, not gated
    assert gated[(st.t > 17.0) & (st.t < 19.0)].all() and node.ctx.counters["accel.gated"] > 100
    assert np.isfinite(out["attitude"].values).all()
    # one record per valid gyro sample once initialised (the first gyro sample precedes the first accel one)
    assert len(out["attitude"]) == len(sim.t) - 2
    _, _, inc = errors_deg(out["attitude"].cols("qw", "qx", "qy", "qz"), sim.q[np.searchsorted(sim.t, out["attitude"].t)])
    assert inc[out["attitude"].t > SETTLED].max() < 2.0      # 1.2 s pass before the low-pass trips the gate
    # without the gate the same acceleration tilts the estimate much further: the test can fail
    node2 = Mekf(clean_field_params(Mekf, accel_gate=100.0), NodeContext("mekf"))
    out2 = node2.process({"gyro": Chunk(GYRO, sim.t, gyr), "accel": Chunk(ACCEL, sim.t, acc),
                          "mag": Chunk(MAG, sim.t, sim.mag)}, sim.t[-1] + 1.0)
    _, _, inc2 = errors_deg(out2["attitude"].cols("qw", "qx", "qy", "qz"), sim.q[np.searchsorted(sim.t, out2["attitude"].t)])
    assert inc2[out2["attitude"].t > SETTLED].max() > 2 * inc[out["attitude"].t > SETTLED].max()


def test_magnetometer_at_its_own_rate():
    sim = simulate(duration=20.0)
    node = Mekf(clean_field_params(Mekf), NodeContext("mekf"))
    sl = slice(None, None, 4)                               # 25 Hz magnetometer
    out = node.process({"gyro": Chunk(GYRO, sim.t, sim.gyro), "accel": Chunk(ACCEL, sim.t, sim.accel),
                        "mag": Chunk(MAG, sim.t[sl] + 0.003, sim.mag[sl])}, sim.t[-1] + 1.0)
    _, hd, inc = errors_deg(out["attitude"].cols("qw", "qx", "qy", "qz"), sim.q[np.searchsorted(sim.t, out["attitude"].t)])
    late = out["attitude"].t > SETTLED
    assert np.sqrt(np.mean(hd[late] ** 2)) < 1.5 and inc[late].max() < 1.0
    assert out["status"].col("mag_available")[late].min() == 1.0


# ---- the pieces ----------------------------------------------------------------------------------

S = QuaternionSettings.from_params(default_params(Mekf))


def test_mekf_update_equals_textbook_kalman_update():
    rng = np.random.default_rng(2)
    A = rng.normal(size=(6, 6))
    P0 = A @ A.T * 1e-3 + np.eye(6) * 1e-4
    H = rng.normal(size=(3, 6))
    nu = rng.normal(size=3) * 0.01
    node = Mekf(clean_field_params(Mekf), NodeContext("mekf"))
    node.st.q = rot.euler_to_quat(0.1, 0.2, 0.3)
    node.P = P0.copy()
    dx = node.correct("accel", H, nu, 0.02, 0.01, None)
    R = np.eye(3) * 0.02 / 0.01
    K = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + R)
    np.testing.assert_allclose(dx, K @ nu, rtol=1e-10)
    np.testing.assert_allclose(node.P, (np.eye(6) - K @ H) @ P0, atol=1e-14)
    # projected gain: Joseph's form, written out independently
    node.P = P0.copy()
    dx = node.correct("accel", H, nu, 0.02, 0.01, "tilt")
    Kp = K.copy()
    Kp[:3] = project_correction(K[:3], node.st.q, "tilt")
    J = (np.eye(6) - Kp @ H) @ P0 @ (np.eye(6) - Kp @ H).T + Kp @ R @ Kp.T
    np.testing.assert_allclose(node.P, J, atol=1e-14)
    np.testing.assert_allclose(dx, Kp @ nu, rtol=1e-10)
    S3 = A[:3, :3] @ A[:3, :3].T + np.eye(3)
    np.testing.assert_allclose(inv_small(S3), np.linalg.inv(S3), rtol=1e-12)


def test_projection_splits_heading_and_tilt():
    q = rot.euler_to_quat(0.7, 1.2, -2.0)
    rows = np.random.default_rng(1).normal(size=(3, 4))
    down = rot.quat_rotate(rot.quat_conj(q), np.array([0.0, 0.0, 1.0]))
    a, b = project_correction(rows, q, "down"), project_correction(rows, q, "tilt")
    np.testing.assert_allclose(a + b, rows, atol=1e-14)
    np.testing.assert_allclose(down @ b, 0.0, atol=1e-14)
    np.testing.assert_allclose(np.cross(down, a.T), 0.0, atol=1e-14)


def test_accel_noise_grows_with_dynamic_acceleration():
    base = accel_noise_density(S.gravity, S)
    assert base == pytest.approx((S.accel_noise / S.gravity) ** 2)
    assert accel_noise_density(S.gravity + 2.0, S) == pytest.approx(base + (2.0 / S.gravity) ** 2 * S.accel_dynamic_time)


def test_rest_detector():
    det = RestDetector()
    rng = np.random.default_rng(0)
    dt = 0.01
    for k in range(300):
        t = k * dt
        det.update_gyro(t, 0.01 + 0.002 * rng.standard_normal(3), dt, S)
        det.update_accel(t, np.array([0, 0, -STANDARD_GRAVITY]) + 0.02 * rng.standard_normal(3), dt, S)
        if t < S.rest_min_time - dt:
            assert not det.at_rest(t, S)
    assert det.at_rest(t, S)
    det.update_gyro(t + dt, np.array([0.3, 0.0, 0.0]), dt, S)          # a turn of 17 deg/s
    assert not det.at_rest(t + dt, S)
    det2 = RestDetector()                                                 # a constant 5 deg/s is not rest
    for k in range(300):
        det2.update_gyro(k * dt, np.full(3, 0.05), dt, S)
        det2.update_accel(k * dt, np.array([0, 0, -STANDARD_GRAVITY]), dt, S)
    assert not det2.at_rest(3.0, S)


def test_mag_disturbance_detector_rejects_then_accepts():
    det = MagDisturbanceDetector()
    dip = math.radians(68.0)
    for _ in range(10):
        assert det.update(49.0, dip, 0.01, 0.0, S)
    # a magnet: norm +30 %
    assert not det.update(64.0, dip, 0.01, 0.0, S) and det.rejected
    # still and consistent: the time does not count towards a new field, only the rejection limit does
    n = int(S.mag_max_rejection_time / 0.01) - 3
    assert not any(det.update(64.0, dip, 0.01, 0.0, S) for _ in range(n))
    accepted = [det.update(64.0, dip, 0.01, 0.0, S) for _ in range(5)]
    assert any(accepted) and det.accepted_new_fields == 1 and det.ref_norm == pytest.approx(64.0)
    # a new homogeneous field while turning is accepted after mag_new_field_time
    det2 = MagDisturbanceDetector()
    det2.update(49.0, dip, 0.01, 0.0, S)
    steps = int(S.mag_new_field_time / 0.01)
    res = [det2.update(40.0, dip - 0.3, 0.01, 1.0, S) for _ in range(steps + 2)]
    assert not any(res[:steps - 2]) and res[-1] and det2.accepted_new_fields == 1


def test_ports_params_and_status_type():
    assert Mekf.name == "mekf"
    assert [p.name for p in Mekf.inputs] == ["gyro", "accel", "mag"] and not Mekf.inputs[2].required
    assert [p.name for p in Mekf.outputs] == ["attitude", "bias", "status"]
    assert STATUS in Mekf.record_types and Mekf.outputs[2].types == (STATUS.name,)
    assert {"rest", "accel_gated", "mag_rejected", "mag_available", "innovation_norm"} <= set(STATUS.columns)
    for p in Mekf.params:
        assert p.doc and (p.default is None or p.minimum is None or p.minimum <= p.default <= p.maximum)


def test_registered_through_the_hook():
    from fusionkit.estimators import fusionkit_estimators
    names = {c.name for c in fusionkit_estimators()}
    assert {"mekf", "bplpo"} <= names
