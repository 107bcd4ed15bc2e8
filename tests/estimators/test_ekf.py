"""The ``ekf`` estimator, and the input handling it shares with ``bplpo`` (aid selection, initialisation,
bad inputs, window independence), on the synthetic drive of conftest.py with known truth."""

import math

import numpy as np
import pytest

from fusionkit.estimators._euler_common import (
    AID_GPS,
    AID_MAG,
    AID_NONE,
    FilterConfig,
    FilterState,
    StepInput,
    covariance_ceiling,
)
from fusionkit.estimators.bplpo import BPLPOEstimator
from fusionkit.estimators.ekf import EKFEstimator, ekf_step
from fusionkit.models import ahrs
from fusionkit.math.rotations import euler_to_quat, quat_angle, quat_conj, quat_mul
from fusionkit.records import GYRO, GYRO_BIAS, Chunk

DEG = math.pi / 180.0
BOTH = (EKFEstimator, BPLPOEstimator)


@pytest.fixture(scope="module")
def ekf_wrong_heading(drive, tools):
    x0 = drive.truth[0] + np.array([0.0, 0.0, 30.0 * DEG])
    p = tools.params_for(EKFEstimator, initial="given", initial_attitude=list(x0))
    return tools.run_windows(EKFEstimator, p, drive.chunks)


def test_converges_from_30_deg_heading_error_and_tracks(ekf_wrong_heading, drive, tools):
    out, ctx = ekf_wrong_heading
    t, err = tools.errors(out["attitude"], drive)
    assert abs(err[0, 2]) == pytest.approx(30 * DEG, abs=1e-9)
    assert len(out["attitude"]) == len(drive.t)  # "given": a row from the first gyro sample on
    rms = tools.rms_after(out["attitude"], drive, 35.0)
    assert np.all(rms < [0.6 * DEG, 0.6 * DEG, 1.5 * DEG]), np.rad2deg(rms)
    late = t >= 35.0
    assert np.max(np.abs(err[late]), axis=0)[2] < 4 * DEG
    # the outputs are consistent: the quaternion is the Euler angles'
    att = out["attitude"]
    q = euler_to_quat(att.col("roll"), att.col("pitch"), att.col("heading"))
    np.testing.assert_allclose(att.cols("qw", "qx", "qy", "qz"), q, atol=1e-15)
    assert np.all(np.isfinite(att.values))


def test_vector_model_tracks(tools):
    drive = tools.make_drive(duration=20.0, seed=11)
    p = tools.params_for(EKFEstimator, model="vector", initial="given", initial_attitude=list(drive.truth[0]))
    out, _ = tools.run_windows(EKFEstimator, p, drive.chunks)
    rms = tools.rms_after(out["attitude"], drive, 0.0)
    assert np.all(rms < [0.6 * DEG, 0.6 * DEG, 1.5 * DEG]), np.rad2deg(rms)
    inn = out["innovation"]
    # accelerometer residuals are in m/s^2 and small (the truth is at rest or compensated)
    assert np.nanmax(np.abs(inn.cols("nu0", "nu1", "nu2")[inn.t > 5])) < 0.5


def test_aid_selection_follows_paper_eq9(ekf_wrong_heading, drive):
    out, ctx = ekf_wrong_heading
    inn = out["innovation"]
    aid, t = inn.col("aid"), inn.t
    gps = drive.chunks["gps_heading"]
    valid_gps_t = gps.t[gps.col("valid") > 0.5]
    # while at rest GPS is invalid: magnetometer; while driving: GPS only, once per GPS sample
    assert set(aid[t < 8.0]) == {AID_NONE, AID_MAG}
    assert set(aid[t > valid_gps_t[0] + 0.05]) <= {AID_NONE, AID_GPS}
    assert int(np.sum(aid == AID_GPS)) == len(valid_gps_t)
    # each used sample is used at the first gyro step at or after its time
    used = t[aid == AID_GPS]
    first_step = drive.t[np.searchsorted(drive.t, valid_gps_t)]
    np.testing.assert_array_equal(used, first_step)
    # magnetometer samples are used until the step that sees the first valid GPS sample (not at it)
    mag_step = drive.t[np.searchsorted(drive.t, drive.chunks["mag_heading"].t)]
    expected = (mag_step > t[0]) & (mag_step < first_step[0])
    np.testing.assert_array_equal(t[aid == AID_MAG], mag_step[expected])
    # the heading residual is present exactly when an aid is used, and wrapped
    nu_h = inn.col("nu2")
    assert np.all(np.isfinite(nu_h) == (aid != AID_NONE))
    assert np.nanmax(np.abs(nu_h)) <= math.pi
    assert ctx.counters["gps_heading.invalid"] == int(np.sum(gps.col("valid") < 0.5))


def test_magnetometer_takes_over_after_gps_timeout(tools):
    drive = tools.make_drive(duration=35.0, seed=12)
    chunks = dict(drive.chunks)
    chunks["gps_heading"] = drive.chunks["gps_heading"].split_at(20.0)[0]
    last_gps = float(chunks["gps_heading"].t[-1])
    p = tools.params_for(EKFEstimator, initial="given", initial_attitude=list(drive.truth[0]), aid_timeout=1.5)
    out, _ = tools.run_windows(EKFEstimator, p, chunks)
    inn = out["innovation"]
    aid, t = inn.col("aid"), inn.t
    last_gps_step = drive.t[np.searchsorted(drive.t, last_gps)]
    assert aid[t == last_gps_step] == AID_GPS
    assert np.all(aid[(t > last_gps_step) & (t <= last_gps + 1.5)] == AID_NONE)
    after = t > last_gps + 1.5
    assert set(aid[after]) == {AID_NONE, AID_MAG}
    # every magnetometer sample whose first gyro step comes after the timeout is used, once
    mag_t = drive.chunks["mag_heading"].t
    first_step = drive.t[np.minimum(np.searchsorted(drive.t, mag_t), len(drive.t) - 1)]
    assert np.sum(aid[after] == AID_MAG) == np.sum((first_step > last_gps + 1.5) & (mag_t <= drive.t[-1]))
    rms = tools.rms_after(out["attitude"], drive, 25.0)
    assert rms[2] < 2.0 * DEG


@pytest.mark.parametrize("cls", BOTH)
def test_no_heading_aid_predicts_heading_only(cls, tools):
    drive = tools.make_drive(duration=20.0, seed=13)
    chunks = {k: drive.chunks[k] for k in ("gyro", "accel")}
    out, ctx = tools.run_windows(cls, tools.params_for(cls), chunks)  # rest initialisation, no aid
    assert any("no heading aid" in w for w in ctx.warnings)
    att, inn, gain = out["attitude"], out["innovation"], out["gain"]
    assert np.all(np.isfinite(att.values))
    assert np.all(inn.col("aid") == AID_NONE) and np.all(np.isnan(inn.col("nu2")))
    g = gain.values.reshape(-1, 3, 4)[1:]
    assert np.all(np.isnan(g[:, :, 2:])) and np.all(np.isfinite(g[:, :, :2]))
    # heading starts at 0 and only integrates the gyro; roll and pitch are still tracked
    assert att.col("heading")[0] == 0.0
    _, err = tools.errors(att, drive)
    dpsi = np.unwrap(att.col("heading")) - np.unwrap(drive.truth[len(drive.t) - len(att) :, 2])
    assert np.max(np.abs(dpsi - dpsi[0])) < 2 * DEG  # gyro-only heading drift over 20 s
    assert np.sqrt(np.mean(err[:, :2] ** 2)) < 1.0 * DEG


def test_rest_initialisation(tools):
    drive = tools.make_drive(duration=6.0, seed=14)
    p = tools.params_for(EKFEstimator, init_duration=2.0)
    out, _ = tools.run_windows(EKFEstimator, p, drive.chunks, window=0.37)
    att = out["attitude"]
    t_first_accel = drive.chunks["accel"].t[0]
    assert att.t[0] == drive.t[np.searchsorted(drive.t, t_first_accel + 2.0)]
    # mean of the noisy rest specific force: the static tilt 2 deg, -1.5 deg
    assert att.col("roll")[0] == pytest.approx(2.0 * DEG, abs=0.05 * DEG)
    assert att.col("pitch")[0] == pytest.approx(-1.5 * DEG, abs=0.05 * DEG)
    assert att.col("heading")[0] == drive.chunks["mag_heading"].col("heading")[0]
    assert np.all(np.isnan(out["innovation"].values[0, :5])) and np.all(np.isnan(out["gain"].values[0]))


@pytest.mark.parametrize("cls", BOTH)
def test_nan_inputs_are_skipped_and_counted(cls, tools):
    drive = tools.make_drive(duration=15.0, seed=5)
    ch = {k: Chunk(c.rtype, c.t.copy(), c.values.copy()) for k, c in drive.chunks.items()}
    ch["gyro"].values[[100, 101, 500], 1] = np.nan
    ch["accel"].values[[10, 200, 201, 202, 700], 2] = np.nan
    ch["mag_heading"].values[[3, 40], 0] = np.nan
    ch["gps_heading"].values[12, 0] = np.nan  # flagged valid (moving), but NaN
    bias = Chunk(GYRO_BIAS, [0.0, 5.0, 10.0], [[0, 0, 0, 0, 0, 0], [np.nan, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]])
    ch["gyro_bias"] = bias
    out, ctx = tools.run_windows(cls, tools.params_for(cls, initial="given", initial_attitude=list(drive.truth[0])), ch)
    c = ctx.counters
    assert (c["gyro.nan"], c["accel.nan"], c["mag_heading.nan"], c["gps_heading.nan"], c["gyro_bias.nan"]) == (
        3,
        5,
        2,
        1,
        1,
    )
    for port in ("attitude", "innovation"):
        assert len(out[port]) == len(drive.t)  # one row per gyro sample, NaN ones included
    assert np.all(np.isfinite(out["attitude"].values))
    # a skipped gyro sample repeats the previous attitude
    att = out["attitude"].values
    np.testing.assert_array_equal(att[100], att[99])
    np.testing.assert_array_equal(att[101], att[99])
    assert tools.rms_after(out["attitude"], drive, 0.0)[0] < 1.0 * DEG


@pytest.mark.parametrize("cls", BOTH)
def test_variable_dt(cls, tools):
    drive = tools.make_drive(duration=20.0, dt=0.02, dt_jitter=0.5, seed=2)
    dts = np.diff(drive.t)
    assert dts.min() < 0.012 and dts.max() > 0.028
    out, ctx = tools.run_windows(
        cls, tools.params_for(cls, initial="given", initial_attitude=list(drive.truth[0])), drive.chunks, window=0.37
    )
    rms = tools.rms_after(out["attitude"], drive, 0.0)
    assert np.all(rms < [0.6 * DEG, 0.6 * DEG, 1.5 * DEG]), np.rad2deg(rms)
    assert "gyro.gap" not in ctx.counters


def test_gap_is_clipped_to_max_dt_and_warned(tools):
    drive = tools.make_drive(duration=10.0, seed=4)
    gy = drive.chunks["gyro"]
    keep = (gy.t < 4.0) | (gy.t > 5.0)
    ch = dict(drive.chunks, gyro=Chunk(GYRO, gy.t[keep], gy.values[keep]))
    out, ctx = tools.run_windows(EKFEstimator, tools.params_for(EKFEstimator, initial="given", max_dt=0.1), ch)
    assert ctx.counters["gyro.gap"] == 1 and any("max_dt" in w for w in ctx.warnings)
    assert np.all(np.isfinite(out["attitude"].values))


def test_gyro_bias_sign(tools):
    """True rate = measured - bias: a biased gyro with its bias given on the bias port tracks as an
    unbiased one; with the bias of the wrong sign the heading drifts twice as fast as with none."""
    drive = tools.make_drive(duration=12.0, seed=6)
    gy = drive.chunks["gyro"]
    p = tools.params_for(EKFEstimator, initial="given", initial_attitude=list(drive.truth[0]))
    ref, _ = tools.run_windows(EKFEstimator, p, {k: drive.chunks[k] for k in ("gyro", "accel")})

    def run(b_true, b_given):
        ch = {"gyro": Chunk(GYRO, gy.t, gy.values + b_true), "accel": drive.chunks["accel"]}
        if b_given is not None:
            ch["gyro_bias"] = Chunk(GYRO_BIAS, [0.0], [list(b_given) + [0, 0, 0]])
        return tools.run_windows(EKFEstimator, p, ch)[0]["attitude"]

    b = np.array([0.01, -0.02, 0.03])  # rad/s
    np.testing.assert_allclose(run(b, b).values, ref["attitude"].values, atol=1e-9)
    # heading drift with a z bias only (roll and pitch stay small, so the drift is b_z * T)
    bz = np.array([0.0, 0.0, 0.02])
    drift = lambda att: np.unwrap(att.col("heading"))[-1] - np.unwrap(ref["attitude"].col("heading"))[-1]
    none, wrong = drift(run(bz, None)), drift(run(bz, -bz))
    span = gy.t[-1] - gy.t[0]
    assert none == pytest.approx(0.02 * span, rel=0.05)  # measured = true + bias: heading runs ahead
    assert wrong == pytest.approx(2 * none, rel=0.02)


@pytest.mark.parametrize("cls", BOTH)
def test_window_length_does_not_change_results(cls, tools):
    drive = tools.make_drive(duration=18.0, seed=8)
    p = tools.params_for(cls)
    one, _ = tools.run_windows(cls, p, drive.chunks)
    many, _ = tools.run_windows(cls, p, drive.chunks, window=0.37)
    assert set(one) == set(many) == {"attitude", "innovation", "gain"}
    for k in one:
        np.testing.assert_array_equal(one[k].t, many[k].t)
        np.testing.assert_array_equal(one[k].values, many[k].values)


@pytest.mark.parametrize("top", [89.95, 90.0, 100.0])
@pytest.mark.parametrize("model", ["angles", "vector"])
def test_pitch_near_90_never_gives_nan(top, model, tools):
    ch, q = tools.pitch_over(top)
    p = tools.params_for(EKFEstimator, model=model, initial="given", initial_attitude=[0.0, 0.0, 0.3])
    out, ctx = tools.run_windows(EKFEstimator, p, ch, window=0.37)
    assert np.all(np.isfinite(out["attitude"].values))
    assert np.all(np.isfinite(out["innovation"].cols("nu0", "nu1")[1:]))  # accelerometer rows, every step
    assert np.all(np.isfinite(out["gain"].values.reshape(-1, 3, 4)[1:, :, :2]))
    guard_deg = math.degrees(math.acos(ahrs.COS_PITCH_MIN))
    if top >= 90.0:
        assert ctx.counters.get("pitch_guard", 0) > 0
        assert sum("singular" in w for w in ctx.warnings) == 1  # warned once
    else:  # 89.95 deg in 0.57 deg steps stops short of the guard: Euler rates of 1/cos(89.4 deg) stay finite
        assert np.max(np.abs(out["attitude"].col("pitch"))) < math.radians(guard_deg)
    err = np.rad2deg(quat_angle(quat_mul(quat_conj(q), out["attitude"].cols("qw", "qx", "qy", "qz"))))
    assert err[-1] < 5.0


def test_ekf_step_matches_scalar_kalman_filter():
    """Level, no rotation: F = 0, B = I, H = I, so each axis is a scalar Kalman filter with
    Qd = q dt and Rd = r / dt, worked out by hand here."""
    q, r = np.array([1e-3, 2e-3, 0.1]), np.array([0.9, 0.8, 0.5])
    cfg = FilterConfig(model="angles", q=q, r=r)
    P0 = np.diag([0.01, 0.02, 0.3])
    st = FilterState(x=np.zeros(3), sigma=P0.copy())
    y = np.array([0.01, -0.02, 0.05])
    dt = 0.02
    inp = StepInput(dt=dt, omega_measured=np.zeros(3), bias=np.zeros(3), y=y, rows=(0, 1, 2))
    new, info = ekf_step(st, inp, cfg)
    Pp = np.diag(P0) + q * dt
    K = Pp / (Pp + r / dt)
    np.testing.assert_allclose(new.x, K * y, rtol=1e-13)
    np.testing.assert_allclose(np.diag(new.sigma), (1 - K) * Pp, rtol=1e-12)
    np.testing.assert_allclose(np.diag(new.gain), K / dt, rtol=1e-13)
    np.testing.assert_allclose(info.nu, y, rtol=1e-15)
    assert st.x[0] == 0.0 and st.sigma[0, 0] == 0.01  # pure: the input state is unchanged


def test_ekf_gain_tends_to_the_continuous_steady_state():
    """Kalman-Bucy steady state of x' = w, y = x + v per axis: L = sqrt(q / r) (scalar Riccati
    0 = q - Sigma^2 / r). The EKF with Rd = R/dt reaches it as dt -> 0."""
    q, r = np.array([1.1e-3, 1.1e-3, 0.16]), np.array([0.9, 0.9, 0.5])
    cfg = FilterConfig(model="angles", q=q, r=r)
    st = FilterState(x=np.zeros(3), sigma=np.diag([0.01, 0.01, 0.25]))
    dt = 0.02
    inp = StepInput(dt=dt, omega_measured=np.zeros(3), bias=np.zeros(3), y=np.zeros(3), rows=(0, 1, 2))
    for _ in range(5000):  # 100 s: 7 time constants of the slowest covariance
        st, _ = ekf_step(st, inp, cfg)
    L = np.sqrt(q / r)
    assert np.all(np.abs(np.diag(st.gain) / L - 1.0) < 1e-3 + L * dt)  # O(L dt) discretisation


def test_covariance_ceiling_scales_by_congruence():
    P = np.array([[40.0, 2.0, 0.0], [2.0, 1.0, 0.1], [0.0, 0.1, 0.5]])
    Pc, engaged = covariance_ceiling(P, 10.0)
    assert engaged and Pc[0, 0] == pytest.approx(10.0)
    assert np.all(np.linalg.eigvalsh(Pc) > 0)
    corr = lambda M: M / np.sqrt(np.outer(np.diag(M), np.diag(M)))
    np.testing.assert_allclose(corr(Pc), corr(P), rtol=1e-14)
    same, engaged = covariance_ceiling(np.eye(3), 10.0)
    assert not engaged and np.array_equal(same, np.eye(3))


def test_ports_params_and_record_types():
    for cls in BOTH:
        assert [p.name for p in cls.inputs] == ["gyro", "accel", "gps_heading", "mag_heading", "gyro_bias"]
        assert [p.required for p in cls.inputs] == [True, True, False, False, False]
        assert [p.name for p in cls.outputs] == ["attitude", "innovation", "gain"]
        assert {t.name for t in cls.record_types} == {"euler_innovation", "euler_gain"}
        names = {p.name: p for p in cls.params}
        assert (
            names["q"].unit == "rad^2/s^2" and names["r_angles"].unit == "rad^2" and names["aid_timeout"].default == 1.5
        )
    assert EKFEstimator.name == "ekf" and BPLPOEstimator.name == "bplpo"
