"""The ``mekf`` estimator and the shared quaternion machinery (rest, gating, magnetic disturbances) on a
simulated tumbling body with known truth (quaternion_sim.py), plus unit tests of the pieces."""

import math

import numpy as np
import pytest

from fusionkit.estimators._quaternion_common import (
    STATUS,
    MagFieldReference,
    QuaternionSettings,
    RestDetector,
    accel_noise_density,
    default_params,
    mag_heading_noise_density,
    project_correction,
)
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
    assert np.all(np.abs(err) < 0.1), err  # deg/s, injected 0.7 to 1.1 deg/s
    sig = np.degrees(b.cols("sx", "sy", "sz")[-1])
    assert np.all(sig < 0.2) and np.all(np.abs(err) < 3 * sig + 0.02)
    st = out["status"]
    at_rest = st.col("rest") > 0.5
    # rest is found in both rest phases (after the low-pass settles and rest_min_time) and never while moving
    assert at_rest[(st.t > 2.0) & (st.t < 3.9)].all()
    assert at_rest[(st.t > 27.5) & (st.t < 27.95)].all()
    turning = np.linalg.norm(tumbling.gyro - BIAS, axis=1) > 0.1  # rad/s, true rate
    assert not at_rest[turning[np.searchsorted(tumbling.t, st.t)]].any()


@pytest.mark.slow
def test_magnet_lowers_trust_and_heading_stays_bounded(magnet_sim):
    node, out = run(Mekf, clean_field_params(Mekf), magnet_sim, 0.5)
    t, (tot, hd, inc) = attitude_errors(magnet_sim, out)
    st = out["status"]
    trust = st.col("mag_trust")
    strong = (st.t > 14.5) & (st.t < 18.5)
    assert trust[strong].max() < 0.05  # the magnet (+75 % of the field) is hardly trusted
    assert trust[(st.t > 2.0) & (st.t < 13.5)].min() > 0.6
    # and again once it is gone: the recent field matches the remembered earth field (not fully: the earth
    # field itself moved a little while the field changed)
    late = trust[st.t > 22.0]
    assert late.min() > 0.5
    assert st.col("mag_available")[st.t > 1.0].min() == 1.0  # never switched off
    hs = st.col("heading_sigma")
    assert hs[(st.t > 18.0) & (st.t < 19.0)].mean() > 1.25 * hs[(st.t > 12.0) & (st.t < 13.0)].mean()
    assert hd[t > SETTLED].max() < 5.0
    assert inc[t > SETTLED].max() < 1.0
    # without the down-weighting the same magnet pulls the heading far off: the test can fail
    _, out_off = run(Mekf, clean_field_params(Mekf, mag_disturbance_time=0.0), magnet_sim, 0.5)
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
    assert st.col("mag_available").max() == 0.0 and st.col("mag_trust").max() == 0.0
    assert st.col("course_available").max() == 0.0
    t, (tot, hd, inc) = attitude_errors(tumbling, out)
    assert inc[t > SETTLED].max() < 1.0
    # heading is not observed: its uncertainty grows while moving (it only stays put at rest)
    hs = st.col("heading_sigma")
    assert hs[-1] > 1.0  # rad: initialised as unknown


def test_nan_taps_and_sustained_acceleration():
    sim = simulate(duration=20.0)
    acc = sim.accel.copy()
    gyr = sim.gyro.copy()
    acc[300] = np.nan
    gyr[310] = np.nan
    acc[1200:1203] += np.array([0.0, 40.0, 0.0])  # a tap: 4 g for 30 ms
    # a sustained acceleration of 4.2 m/s^2 (3 north, 3 up) for 4 s, seen in body axes
    sus = (sim.t >= 15.0) & (sim.t < 19.0)
    R = rot.quat_to_matrix(sim.q[sus])
    acc[sus] += np.einsum("nji,j->ni", R, np.array([3.0, 0.0, -3.0]))
    node = Mekf(clean_field_params(Mekf), NodeContext("mekf"))
    out = node.process(
        {"gyro": Chunk(GYRO, sim.t, gyr), "accel": Chunk(ACCEL, sim.t, acc), "mag": Chunk(MAG, sim.t, sim.mag)},
        sim.t[-1] + 1.0,
    )
    assert node.ctx.counters["accel.nan"] == 1 and node.ctx.counters["gyro.nan"] == 1
    st = out["status"]
    gated = st.col("accel_gated") > 0.5
    assert not gated[st.t < 15.0].any()  # the tap is averaged out, not gated
    assert gated[(st.t > 17.0) & (st.t < 19.0)].all() and node.ctx.counters["accel.gated"] > 100
    assert np.isfinite(out["attitude"].values).all()
    # one record per valid gyro sample once initialised (the first gyro sample precedes the first accel one)
    assert len(out["attitude"]) == len(sim.t) - 2
    _, _, inc = errors_deg(
        out["attitude"].cols("qw", "qx", "qy", "qz"), sim.q[np.searchsorted(sim.t, out["attitude"].t)]
    )
    # 1.2 s pass before the low-pass trips the gate; at the handheld defaults (tilt time constant 1.7 s, no
    # down-weighting by the magnitude error) the estimate tilts by up to 3 deg meanwhile (2.98 measured),
    # with the vehicle setting accel_dynamic_time 0.2 s (configs/kitti.yaml) by less
    assert inc[out["attitude"].t > SETTLED].max() < 3.5
    node3 = Mekf(clean_field_params(Mekf, accel_dynamic_time=0.2), NodeContext("mekf"))
    out3 = node3.process(
        {"gyro": Chunk(GYRO, sim.t, gyr), "accel": Chunk(ACCEL, sim.t, acc), "mag": Chunk(MAG, sim.t, sim.mag)},
        sim.t[-1] + 1.0,
    )
    _, _, inc3 = errors_deg(
        out3["attitude"].cols("qw", "qx", "qy", "qz"), sim.q[np.searchsorted(sim.t, out3["attitude"].t)]
    )
    assert inc3[out3["attitude"].t > SETTLED].max() < 0.8 * inc[out["attitude"].t > SETTLED].max()
    # without the gate the same acceleration tilts the estimate much further: the test can fail
    node2 = Mekf(clean_field_params(Mekf, accel_gate=100.0), NodeContext("mekf"))
    out2 = node2.process(
        {"gyro": Chunk(GYRO, sim.t, gyr), "accel": Chunk(ACCEL, sim.t, acc), "mag": Chunk(MAG, sim.t, sim.mag)},
        sim.t[-1] + 1.0,
    )
    _, _, inc2 = errors_deg(
        out2["attitude"].cols("qw", "qx", "qy", "qz"), sim.q[np.searchsorted(sim.t, out2["attitude"].t)]
    )
    assert inc2[out2["attitude"].t > SETTLED].max() > 2 * inc[out["attitude"].t > SETTLED].max()


def test_magnetometer_at_its_own_rate():
    sim = simulate(duration=20.0)
    node = Mekf(clean_field_params(Mekf), NodeContext("mekf"))
    sl = slice(None, None, 4)  # 25 Hz magnetometer
    out = node.process(
        {
            "gyro": Chunk(GYRO, sim.t, sim.gyro),
            "accel": Chunk(ACCEL, sim.t, sim.accel),
            "mag": Chunk(MAG, sim.t[sl] + 0.003, sim.mag[sl]),
        },
        sim.t[-1] + 1.0,
    )
    _, hd, inc = errors_deg(
        out["attitude"].cols("qw", "qx", "qy", "qz"), sim.q[np.searchsorted(sim.t, out["attitude"].t)]
    )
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
    assert accel_noise_density(S.gravity + 2.0, S) == pytest.approx(
        base + (2.0 / S.gravity) ** 2 * S.accel_dynamic_time
    )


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
    det.update_gyro(t + dt, np.array([0.3, 0.0, 0.0]), dt, S)  # a turn of 17 deg/s
    assert not det.at_rest(t + dt, S)
    det2 = RestDetector()  # a constant 5 deg/s is not rest
    for k in range(300):
        det2.update_gyro(k * dt, np.full(3, 0.05), dt, S)
        det2.update_accel(k * dt, np.array([0, 0, -STANDARD_GRAVITY]), dt, S)
    assert not det2.at_rest(3.0, S)


def test_mag_heading_noise_density_formula():
    dip = math.radians(68.0)
    s = QuaternionSettings.from_params(default_params(Mekf) | {"mag_noise": 0.3, "mag_disturbance_time": 30.0})
    assert mag_heading_noise_density(49.0, dip, 49.0, dip, s) == pytest.approx(0.09)
    # a 10 % norm change and 5 deg of dip: (0.1^2 + 0.0873^2) / cos(68 deg)^2 * 30 s added
    extra = (0.01 + math.radians(5.0) ** 2) / math.cos(dip) ** 2 * 30.0
    assert mag_heading_noise_density(53.9, dip + math.radians(5.0), 49.0, dip, s) == pytest.approx(0.09 + extra)


def test_mag_field_reference_trust_is_continuous_and_adapts():
    # the trust bounds below are for these heading settings (not the defaults: they follow the cross-validation)
    S = QuaternionSettings.from_params(default_params(Mekf) | {"mag_noise": 0.3, "mag_disturbance_time": 10.0})
    dip = math.radians(68.0)

    def learnt():
        r = MagFieldReference()
        for _ in range(2000):  # 20 s of a clean field: the reference is learnt
            r.update(49.0, dip, 0.01, 0.0, S)
        return r

    ref = learnt()
    assert ref.trust == pytest.approx(1.0)
    # a growing disturbance: trust falls monotonically, never to a hard zero
    trusts = []
    for k in range(1, 11):
        for _ in range(100):  # each level held 1 s: the recent field (1 s low-pass) follows
            ref.update(49.0 * (1 + 0.03 * k), dip, 0.01, 0.0, S)
        trusts.append(ref.trust)
    assert all(a > b for a, b in zip(trusts, trusts[1:])) and 0.0 < trusts[-1] < 0.1
    # a magnet on the body, body still: the field is consistent but the reference stays (moves by < 2 % in 20 s)
    still = learnt()
    for _ in range(2000):
        still.update(64.0, dip, 0.01, 0.0, S)
    assert abs(still.ref_norm - 49.0) < 0.3 and still.trust < 0.1
    # a new homogeneous field while turning: the reference moves to it over about mag_new_field_time
    new = learnt()
    n = int(S.mag_new_field_time / 0.01)
    for _ in range(n // 4):
        new.update(40.0, dip - 0.1, 0.01, 1.0, S)
    assert 49.0 - 0.05 * 9.0 < new.ref_norm < 49.0  # 5 s: a passing disturbance moves it by < 5 %
    for _ in range(n - n // 4):
        new.update(40.0, dip - 0.1, 0.01, 1.0, S)
    assert 40.0 < new.ref_norm < 49.0 - 0.3 * 9.0
    for _ in range(3 * n):
        new.update(40.0, dip - 0.1, 0.01, 1.0, S)
    assert new.ref_norm == pytest.approx(40.0, abs=0.5) and new.trust > 0.9
    # the disturbance ends, the field is the earth's again: the reference returns to the earth field it
    # learnt, and trust is full at once, not after another mag_new_field_time
    assert new.earth_norm == pytest.approx(49.0, abs=0.5)  # moved only while the field changed over
    trust = []
    for _ in range(300):
        new.update(49.0, dip, 0.01, 1.0, S)
        trust.append(new.trust)
    # the recent field (1 s low-pass) needs about 2 s to come within the thresholds of a field 18 % away
    assert trust[50] < 0.5 < trust[200] and trust[-1] > 0.95
    assert 45.0 < new.ref_norm < 49.0  # and the adapted reference is on its way back
    # a field that changes while turning (a magnet on a turning body) is not consistent: no move
    fixed = learnt()
    for k in range(n):
        fixed.update(64.0 + 10.0 * math.sin(2 * math.pi * 0.5 * k * 0.01), dip, 0.01, 1.0, S)
    assert abs(fixed.ref_norm - 49.0) < 2.0


def test_ports_params_and_status_type():
    assert Mekf.name == "mekf"
    assert [p.name for p in Mekf.inputs] == ["gyro", "accel", "mag", "gps", "mag_heading"]
    assert not Mekf.inputs[2].required and not Mekf.inputs[3].required
    assert [p.name for p in Mekf.outputs] == ["attitude", "bias", "status"]
    assert STATUS in Mekf.record_types and Mekf.outputs[2].types == (STATUS.name,)
    assert {"rest", "accel_gated", "mag_trust", "mag_available", "course_available", "innovation_norm"} <= set(
        STATUS.columns
    )
    for p in Mekf.params:
        assert p.doc and (p.default is None or p.minimum is None or p.minimum <= p.default <= p.maximum)


def test_registered_through_the_hook():
    from fusionkit.estimators import fusionkit_estimators

    names = {c.name for c in fusionkit_estimators()}
    assert {"mekf", "bplpo"} <= names
