"""The ``bplpo`` estimator: its gain against the Kalman-Bucy Riccati reference, its step against the
paper's recursion with dt, recursive and sliding modes on the synthetic drive, gain refresh policies,
window independence, the Euler singularity, and per-step timing."""

import math
import time

import numpy as np
import pytest

from fusionkit.estimators._euler_common import FilterState, StepInput
from fusionkit.estimators.bplpo import BPLPOConfig, BPLPOEstimator, bplpo_step, kkt_size
from fusionkit.estimators.ekf import EKFEstimator, ekf_step
from fusionkit.math.lq import kalman_bucy_reference, observer_gain
from fusionkit.models import ahrs
from fusionkit.node import NodeContext

DEG = math.pi / 180.0
Q = np.array([1.1e-3, 1.1e-3, 1.6e-1])
R_ANGLES = np.array([0.9, 0.9, 0.5])
R_VECTOR = np.array([86.55, 86.55, 86.55, 0.5])


def config(model="angles", **kw):
    return BPLPOConfig(
        model=model, q=Q, r=R_ANGLES if model == "angles" else R_VECTOR, sigma0=np.diag([1e-2, 1e-2, 2.5e-1]), **kw
    )


def step_input(model, x_true, omega, dt=0.02, rows=None):
    f = ahrs.specific_force_at_rest(x_true)
    y = ahrs.measurement_vector(model, f, x_true[2])
    rows = tuple(range(ahrs.measurement_size(model))) if rows is None else rows
    return StepInput(dt=dt, omega_measured=omega, bias=np.zeros(3), y=y, rows=rows)


# ----------------------------------------------------------------------------------------------
# one step against independent references
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("model", ["angles", "vector"])
def test_recursive_step_is_one_kalman_bucy_step_with_dt(model):
    """Sigma_{k+1} and L against the forward Riccati ODE over dt (scipy, independent of hybrid
    functions); the state update is x + dt (f + L nu) (PAPER ERROR 4: with dt)."""
    cfg = config(model)
    x = np.array([0.2, -0.1, 1.0])
    omega = np.array([0.05, -0.1, 0.3])
    sigma = np.array([[0.02, 0.001, 0.0], [0.001, 0.015, 0.002], [0.0, 0.002, 0.3]])
    inp = step_input(model, x + np.array([0.01, -0.02, 0.05]), omega)
    new, info = bplpo_step(FilterState(x=x, sigma=sigma), inp, cfg)
    F = ahrs.kinematics_jacobian(x, omega)
    H = ahrs.measurement_jacobian(model, x)
    ref = kalman_bucy_reference(F, H, ahrs.input_matrix(x), np.diag(Q), np.diag(cfg.r), sigma, inp.dt)
    np.testing.assert_allclose(new.sigma, ref.Sigma, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(new.gain, ref.L, rtol=1e-8, atol=1e-12)
    nu = ahrs.innovation(model, inp.y, ahrs.measurement_model(model, x))
    np.testing.assert_allclose(info.nu, nu, rtol=1e-15)
    expected = x + inp.dt * (ahrs.kinematics(x, omega) + ref.L @ nu)
    np.testing.assert_allclose(new.x, expected, rtol=1e-9, atol=1e-12)
    assert x[0] == 0.2 and sigma[0, 0] == 0.02  # pure: inputs unchanged


def test_time_scaling_equals_the_direct_horizon():
    """The recursive mode maps [0, T] onto [0, 1] ((T F, T Qw, Rv / T), gain / T): same result as
    calling observer_gain with the horizon T directly."""
    x, omega = np.array([0.3, 0.2, -2.0]), np.array([0.1, 0.2, -0.4])
    F, B, H = ahrs.kinematics_jacobian(x, omega), ahrs.input_matrix(x), ahrs.measurement_jacobian("vector", x)
    S0, Rv, T = np.diag([0.02, 0.03, 0.4]), np.diag(R_VECTOR), 0.037
    direct = observer_gain(F, H, B, np.diag(Q), Rv, S0, T, 1, 2)
    scaled = observer_gain(T * F, H, B, T * np.diag(Q), Rv / T, S0, 1.0, 1, 2)
    np.testing.assert_allclose(scaled.Sigma, direct.Sigma, rtol=1e-11)
    np.testing.assert_allclose(scaled.L / T, direct.L, rtol=1e-11)


@pytest.mark.parametrize("N, M, rtol", [(3, 2, 2e-3), (8, 3, 1e-6)])
def test_sliding_gain_matches_kalman_bucy_over_the_horizon(N, M, rtol):
    cfg = config("angles", mode="sliding", n_blocks=N, m_orders=M, horizon=1.0)
    x, omega = np.array([0.1, 0.05, 0.4]), np.array([0.02, -0.05, 0.2])
    new, _ = bplpo_step(FilterState(x=x, sigma=np.eye(3)), step_input("angles", x, omega), cfg)
    ref = kalman_bucy_reference(
        ahrs.kinematics_jacobian(x, omega),
        np.eye(3),
        ahrs.input_matrix(x),
        np.diag(Q),
        np.diag(R_ANGLES),
        cfg.sigma0,
        1.0,
    )
    np.testing.assert_allclose(new.gain, ref.L, rtol=rtol)


def test_recursive_gain_reaches_the_continuous_steady_state():
    """At rest and level every axis is x' = w, y = x + v: the Kalman-Bucy steady gain is sqrt(q / r).
    The recursive BPLPO integrates the continuous Riccati equation, so no O(dt) error remains (unlike
    the EKF), even with a long dt."""
    cfg = config("angles")
    st = FilterState(x=np.zeros(3), sigma=np.diag([1e-2, 1e-2, 2.5e-1]))
    inp = step_input("angles", np.zeros(3), np.zeros(3), dt=0.1)
    for _ in range(1500):  # 150 s, 10 time constants of the slowest covariance
        st, _ = bplpo_step(st, inp, cfg)
    np.testing.assert_allclose(np.diag(st.gain), np.sqrt(Q / R_ANGLES), rtol=1e-4)
    np.testing.assert_allclose(st.gain - np.diag(np.diag(st.gain)), 0.0, atol=1e-12)


def test_recursive_bplpo_and_ekf_are_the_same_filter_as_dt_shrinks():
    """Same state, covariance and input: the EKF's K / dt (Qd = Q dt through B, Rd = R / dt) and the
    BPLPO's L agree to first order in dt; their difference falls as dt^2."""
    x, omega = np.array([0.2, -0.1, 1.0]), np.array([0.05, -0.1, 0.3])
    sigma = np.diag([0.02, 0.015, 0.3])
    diffs = []
    for dt in (0.02, 0.01, 0.005):
        inp = step_input("angles", x + 0.01, omega, dt=dt)
        b, _ = bplpo_step(FilterState(x=x, sigma=sigma), inp, config("angles"))
        e, _ = ekf_step(FilterState(x=x, sigma=sigma), inp, config("angles"))
        diffs.append(np.max(np.abs(b.gain - e.gain)) / np.max(np.abs(b.gain)))
    assert diffs[0] < 1e-3
    assert diffs[1] == pytest.approx(diffs[0] / 4, rel=0.1) and diffs[2] == pytest.approx(diffs[1] / 4, rel=0.1)
    # reading Rd = R instead would make the EKF's correction 1/dt times stronger: not the same filter
    inp = step_input("angles", x + 0.01, omega, dt=0.02)
    strong = BPLPOConfig(model="angles", q=Q, r=R_ANGLES * 0.02)
    e, _ = ekf_step(FilterState(x=x, sigma=sigma), inp, strong)
    b, _ = bplpo_step(FilterState(x=x, sigma=sigma), inp, config("angles"))
    assert np.max(np.abs(e.gain - b.gain)) / np.max(np.abs(b.gain)) > 10


def test_reduced_measurement_without_heading():
    cfg = config("vector")
    x = np.array([0.1, 0.2, 0.3])
    inp = step_input("vector", x, np.zeros(3), rows=(0, 1, 2))
    new, info = bplpo_step(FilterState(x=x, sigma=np.diag([0.01, 0.01, 0.2])), inp, cfg)
    assert new.gain.shape == (3, 3) and new.gain_rows == (0, 1, 2) and np.isnan(info.nu[3])
    ref = kalman_bucy_reference(
        np.zeros((3, 3)),
        ahrs.measurement_jacobian("vector", x)[:3],
        ahrs.input_matrix(x),
        np.diag(Q),
        np.diag(R_VECTOR[:3]),
        np.diag([0.01, 0.01, 0.2]),
        inp.dt,
    )
    np.testing.assert_allclose(new.gain, ref.L, rtol=1e-8, atol=1e-14)
    # no row at all: the covariance still grows by the same solver, no correction
    none, info = bplpo_step(
        FilterState(x=x, sigma=np.diag([0.01, 0.01, 0.2])), step_input("vector", x, np.zeros(3), rows=()), cfg
    )
    ref = kalman_bucy_reference(
        np.zeros((3, 3)),
        np.zeros((1, 3)),
        ahrs.input_matrix(x),
        np.diag(Q),
        np.eye(1),
        np.diag([0.01, 0.01, 0.2]),
        inp.dt,
    )
    np.testing.assert_allclose(none.sigma, ref.Sigma, rtol=1e-9)
    np.testing.assert_array_equal(none.x, ahrs.normalize_euler(x))
    assert np.all(np.isnan(info.nu))


@pytest.mark.parametrize("step", [bplpo_step, ekf_step])
def test_heading_residual_wraps_inside_the_step(step):
    """Aid at +179 deg, estimate at -179 deg: the residual is -2 deg and the estimate moves towards
    -180 deg (through the wrap), not 358 deg the other way."""
    x = np.array([0.0, 0.0, -179.0 * DEG])
    y = np.array([0.0, 0.0, 179.0 * DEG])
    inp = StepInput(dt=0.02, omega_measured=np.zeros(3), bias=np.zeros(3), y=y, rows=(0, 1, 2))
    new, info = step(FilterState(x=x, sigma=np.diag([0.01, 0.01, 0.25])), inp, config("angles"))
    assert info.nu[2] == pytest.approx(-2.0 * DEG, abs=1e-12)
    assert -179.0 * DEG - 0.1 * DEG < new.x[2] < -179.0 * DEG


def test_invalid_choice_is_refused_naming_node_and_allowed_values(tools):
    with pytest.raises(ValueError, match=r"obs: parameter 'mode' = 'slide' is not one of 'recursive', 'sliding'"):
        BPLPOEstimator(tools.params_for(BPLPOEstimator, mode="slide"), NodeContext("obs"))


def test_kkt_sizes():
    # design note: 20 x 20 (recursive) and 60 x 60 (sliding, N = 3, M = 2) for l = 3, e = 4
    assert kkt_size(config("vector"), 4) == 20 and kkt_size(config("angles"), 3) == 18
    assert kkt_size(config("vector", mode="sliding"), 4) == 60 and kkt_size(config("angles", mode="sliding"), 3) == 54
    assert kkt_size(config("angles", mode="sliding", n_blocks=8, m_orders=3), 2) == 8 * 8 * 3


# ----------------------------------------------------------------------------------------------
# the plugin on the synthetic drive
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def wrong_heading_runs(drive, tools):
    x0 = list(drive.truth[0] + np.array([0.0, 0.0, 30.0 * DEG]))
    out = {}
    for cls in (BPLPOEstimator, EKFEstimator):
        out[cls.name] = tools.run_windows(
            cls, tools.params_for(cls, initial="given", initial_attitude=x0), drive.chunks
        )
    return out


def test_recursive_converges_and_is_within_10_percent_of_the_ekf(wrong_heading_runs, drive, tools):
    b_out, b_ctx = wrong_heading_runs["bplpo"]
    e_out, _ = wrong_heading_runs["ekf"]
    _, err = tools.errors(b_out["attitude"], drive)
    assert abs(err[0, 2]) == pytest.approx(30 * DEG, abs=1e-9)
    rms_b = tools.rms_after(b_out["attitude"], drive, 35.0)
    rms_e = tools.rms_after(e_out["attitude"], drive, 35.0)
    assert np.all(rms_b < [0.6 * DEG, 0.6 * DEG, 1.5 * DEG]), np.rad2deg(rms_b)
    assert np.all(np.abs(rms_b - rms_e) <= 0.1 * rms_e), (np.rad2deg(rms_b), np.rad2deg(rms_e))
    assert b_ctx.counters["gain_refreshes"] == len(drive.t) - 1
    g = b_out["gain"].values
    assert np.all(np.isfinite(g[1:, [0, 1, 4, 5, 8, 9]]))  # accelerometer columns, every step


def test_sliding_mode_tracks_with_finite_gains(tools):
    drive = tools.make_drive(duration=25.0, seed=21)
    p = tools.params_for(BPLPOEstimator, mode="sliding", initial="given", initial_attitude=list(drive.truth[0]))
    out, ctx = tools.run_windows(BPLPOEstimator, p, drive.chunks, window=0.37)
    rms = tools.rms_after(out["attitude"], drive, 0.0)
    assert np.all(rms < [0.6 * DEG, 0.6 * DEG, 1.5 * DEG]), np.rad2deg(rms)
    g = out["gain"].values.reshape(-1, 3, 4)[1:]
    aid = out["innovation"].col("aid")[1:]
    assert np.all(np.isfinite(g[:, :, :2]))
    assert np.all(np.isfinite(g[aid > 0][:, :, 2])) and np.all(np.isnan(g[aid == 0][:, :, 2]))
    # the sliding gain does not carry a covariance: at rest it is the same at every aided step
    assert np.all(np.abs(g[:, 0, 0]) < 1.0)


@pytest.mark.parametrize("refresh, k", [("every_k", 10), ("attitude_change", None)])
def test_gain_refresh_policies(refresh, k, tools):
    drive = tools.make_drive(duration=20.0, seed=22)
    x0 = list(drive.truth[0])
    base, base_ctx = tools.run_windows(
        BPLPOEstimator, tools.params_for(BPLPOEstimator, initial="given", initial_attitude=x0), drive.chunks
    )
    p = tools.params_for(BPLPOEstimator, initial="given", initial_attitude=x0, gain_refresh=refresh)
    out, ctx = tools.run_windows(BPLPOEstimator, p, drive.chunks)
    n_steps = len(drive.t) - 1
    assert ctx.counters["gain_refreshes"] < 0.3 * n_steps
    if refresh == "every_k":
        # at least every k-th step, plus a refresh at each change of the measurement rows
        aid = out["innovation"].col("aid")[1:]
        changes = int(np.sum((aid[1:] > 0) != (aid[:-1] > 0)))
        assert n_steps / k <= ctx.counters["gain_refreshes"] <= n_steps / k + changes + 1
    rms, rms0 = tools.rms_after(out["attitude"], drive, 0.0), tools.rms_after(base["attitude"], drive, 0.0)
    # the held covariance catches up over the held steps at the next refresh: nearly the same filter
    assert np.all(np.abs(rms - rms0) < 0.05 * rms0), (np.rad2deg(rms), np.rad2deg(rms0))


@pytest.mark.parametrize(
    "params",
    [
        {"mode": "sliding"},
        {"gain_refresh": "attitude_change"},
        {"gain_refresh": "every_k", "refresh_k": 7, "model": "vector"},
    ],
)
def test_window_length_does_not_change_results(params, tools):
    drive = tools.make_drive(duration=15.0, seed=23)
    p = tools.params_for(BPLPOEstimator, **params)
    one, _ = tools.run_windows(BPLPOEstimator, p, drive.chunks)
    many, _ = tools.run_windows(BPLPOEstimator, p, drive.chunks, window=0.37)
    for k in ("attitude", "innovation", "gain"):
        np.testing.assert_array_equal(one[k].t, many[k].t)
        np.testing.assert_array_equal(one[k].values, many[k].values)


@pytest.mark.parametrize("mode", ["recursive", "sliding"])
@pytest.mark.parametrize("top", [90.0, 100.0])
def test_pitch_near_90_never_gives_nan(mode, top, tools):
    ch, q = tools.pitch_over(top)  # the same manoeuvre as for the EKF
    p = tools.params_for(BPLPOEstimator, mode=mode, initial="given", initial_attitude=[0.0, 0.0, 0.3])
    out, ctx = tools.run_windows(BPLPOEstimator, p, ch, window=0.37)
    assert np.all(np.isfinite(out["attitude"].values))
    assert np.all(np.isfinite(out["gain"].values.reshape(-1, 3, 4)[1:, :, :2]))
    assert ctx.counters["pitch_guard"] > 0 and sum("singular" in w for w in ctx.warnings) == 1


def test_median_step_time_is_reported(tools, capsys):
    """Median wall time per filter step (the pure step function, on the drive's inputs) and the
    throughput of the whole node (input handling included), for each estimator and mode. Printed for
    the record; the bound only catches a pathological slowdown such as a cache miss per step."""
    drive = tools.make_drive(duration=6.0, seed=24, dt_jitter=0.3)
    cases = [
        ("ekf", EKFEstimator, {}),
        ("bplpo recursive", BPLPOEstimator, {}),
        ("bplpo sliding", BPLPOEstimator, {"mode": "sliding"}),
    ]
    lines = []
    for label, cls, kw in cases:
        node = cls(tools.params_for(cls, initial="given", **kw), NodeContext(label))
        t0 = time.perf_counter()
        node.process(drive.chunks, drive.t[-1] + 1.0)
        per_row = (time.perf_counter() - t0) / len(drive.t)
        # replay the same steps through the pure function
        step, cfg = (ekf_step, node.cfg) if cls is EKFEstimator else (bplpo_step, node.cfg)
        st = FilterState(x=drive.truth[0].copy(), sigma=node.sigma0.copy())
        g, a, mag = drive.chunks["gyro"], drive.chunks["accel"], drive.chunks["mag_heading"]
        times = []
        for i in range(1, len(g)):
            y = ahrs.measurement_vector(cfg.model, a.values[i], float(mag.values[min(i // 5, len(mag) - 1), 0]))
            rows = tuple(range(ahrs.measurement_size(cfg.model))) if i % 5 == 0 else node.accel_rows
            inp = StepInput(dt=float(g.t[i] - g.t[i - 1]), omega_measured=g.values[i], bias=np.zeros(3), y=y, rows=rows)
            t1 = time.perf_counter()
            st, _ = step(st, inp, cfg)
            times.append(time.perf_counter() - t1)
        med = float(np.median(times))
        lines.append(
            f"{label}: median {med * 1e6:.0f} us per step (pure step), {per_row * 1e6:.0f} us per gyro "
            f"sample (node, with input handling)"
        )
        assert med < 0.02 and np.all(np.isfinite(st.x))
    with capsys.disabled():
        print("\n" + "\n".join(lines))
