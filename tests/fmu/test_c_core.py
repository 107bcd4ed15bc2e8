"""The C99 observer core (core/src/observer.c) against the Python reference, through ctypes.

The references are independent of the C code: numpy's LAPACK solver, fusionkit.math.hybrid and
fusionkit.math.lq for the hybrid-function machinery, and the Python estimator plugins (ekf, bplpo, run
on record chunks through their own driver) for whole runs. Agreement is required to 1e-9 rad.
"""

from __future__ import annotations

import ctypes
import math
import time
import warnings

import numpy as np
import pytest

from fusionkit import native
from fusionkit.estimators import euler_arrays as ea
from fusionkit.math import hybrid, lq
from fusionkit.models import ahrs

TOL = 1e-9
DP = ctypes.POINTER(ctypes.c_double)


def _p(a: np.ndarray):
    return a.ctypes.data_as(DP)


@pytest.fixture(scope="module")
def lib():
    return native.library()


@pytest.fixture(scope="module")
def workspace(lib):
    return ctypes.create_string_buffer(lib.fk_struct_size(2))


def trajectory(n: int, dt: float = 0.02, seed: int = 0, gps_every: int = 50):
    """A smooth tumbling trajectory with noisy gyro (plus bias), specific force and a heading aid."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * dt
    x = np.column_stack([0.3 * np.sin(0.5 * t), 0.2 * np.sin(0.3 * t + 1.0), np.unwrap(2.5 * np.sin(0.1 * t) + 0.4)])
    xd = np.gradient(x, dt, axis=0)
    gyro = np.array([ahrs.body_rate_from_euler_rates(a, b) for a, b in zip(x, xd)])
    gyro += 0.01 * rng.normal(size=(n, 3)) + np.array([0.01, -0.02, 0.005])
    accel = np.array([ahrs.specific_force_at_rest(a) for a in x]) + 0.05 * rng.normal(size=(n, 3))
    heading = np.array([ahrs.wrap_angle(v) for v in x[:, 2] + 0.05 * rng.normal(size=n)])
    valid = (np.arange(n) % gps_every == 0).astype(float)
    return t, gyro, accel, heading, valid


# ----------------------------------------------------------------------------------------------
# the small pieces
# ----------------------------------------------------------------------------------------------


def test_lu_solve_matches_numpy_with_pivoting(lib):
    rng = np.random.default_rng(3)
    for n in (2, 5, 20, 60):
        A = rng.normal(size=(n, n))
        A[0, 0] = 0.0  # forces a row exchange at the first column
        B = rng.normal(size=(n, 3))
        Ac, Bc = A.copy(), B.copy()
        piv = (ctypes.c_int * n)()
        assert lib.fk_lu_solve(n, _p(Ac), 3, _p(Bc), piv) == 0
        np.testing.assert_allclose(Bc, np.linalg.solve(A, B), rtol=1e-10, atol=1e-12)


def test_lu_solve_reports_a_singular_matrix(lib):
    A = np.array([[1.0, 2.0], [2.0, 4.0]])
    B = np.ones((2, 1))
    piv = (ctypes.c_int * 2)()
    assert lib.fk_lu_solve(2, _p(A), 1, _p(B), piv) == 3  # FK_ERR_SINGULAR


@pytest.mark.parametrize("N,M,tf", [(1, 1, 0.3), (1, 2, 0.02), (3, 2, 1.0), (4, 3, 2.5), (8, 4, 1.0)])
def test_operational_matrices_match_hybrid(lib, N, M, tf):
    n = N * M
    P = np.zeros((n, n))
    d = np.zeros(n)
    lib.fk_integration_matrix(N, M, tf, _p(P))
    lib.fk_gram_diagonal(N, M, tf, _p(d))
    np.testing.assert_allclose(P, hybrid.integration_matrix(N, M, tf), rtol=0, atol=1e-15)
    np.testing.assert_allclose(d, np.diag(hybrid.gram_matrix(N, M, tf)), rtol=0, atol=1e-15)


@pytest.mark.parametrize("diagonal_rv", [True, False], ids=["reduced-kkt", "full-kkt"])
@pytest.mark.parametrize(
    "N,M,T,e", [(1, 2, 0.02, 4), (1, 2, 0.02, 1), (3, 2, 1.0, 4), (3, 2, 1.0, 3), (8, 3, 0.5, 2), (2, 4, 2.0, 3)]
)
def test_observer_gain_matches_lq(lib, workspace, N, M, T, e, diagonal_rv):
    """Diagonal Rv takes the path that eliminates the U block first; a full Rv the whole KKT system."""
    rng = np.random.default_rng(N * 100 + M * 10 + e)
    F = rng.normal(size=(3, 3))
    H = rng.normal(size=(e, 3))
    B = rng.normal(size=(3, 3))
    q = np.array([1.1e-3, 1.1e-3, 1.6e-1])
    W = B @ np.diag(q) @ B.T
    Rv = np.diag(rng.uniform(0.1, 1.0, e))
    if not diagonal_rv:
        C = rng.normal(size=(e, e))
        Rv = Rv + 0.05 * C @ C.T
    S0 = np.diag([0.1, 0.2, 0.3])
    L = np.zeros((3, e))
    Sigma = np.zeros((3, 3))
    st = lib.fk_observer_gain(
        workspace, _p(F), _p(np.ascontiguousarray(H)), e, _p(W), _p(Rv), _p(S0), T, N, M, _p(L), _p(Sigma)
    )
    assert st == 0
    ref = lq.observer_gain(F, H, B, np.diag(q), Rv, S0, T, N, M)
    np.testing.assert_allclose(L, ref.L, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(Sigma, ref.Sigma, rtol=1e-11, atol=1e-14)


def test_observer_gain_rejects_sizes_beyond_the_compile_time_maxima(lib, workspace):
    F = np.zeros((3, 3))
    H = np.eye(3)
    L = np.zeros((3, 3))
    S = np.zeros((3, 3))
    assert (
        lib.fk_observer_gain(
            workspace, _p(F), _p(H), 3, _p(np.eye(3)), _p(np.eye(3)), _p(np.eye(3)), 1.0, 9, 2, _p(L), _p(S)
        )
        == 1
    )


def test_magnetometer_heading_matches_the_formulas(lib):
    # numpy reimplementation of design note section 6 with a calibration
    lib.fk_mag_heading.argtypes = [ctypes.c_void_p, DP, DP, DP]
    rng = np.random.default_rng(5)

    class Cal(ctypes.Structure):
        _fields_ = [
            ("gyro_bias", ctypes.c_double * 3),
            ("hard_iron", ctypes.c_double * 3),
            ("soft_iron", ctypes.c_double * 9),
            ("swing", ctypes.c_double * 5),
            ("min_gps_speed", ctypes.c_double),
        ]

    assert ctypes.sizeof(Cal) == lib.fk_struct_size(4)
    cal = Cal()
    hard = np.array([3.0, -2.0, 5.0])
    soft = np.eye(3) + 0.05 * rng.normal(size=(3, 3))
    swing = np.array([0.1385, -0.0275, 0.3608, 0.3573, -0.1172])
    cal.hard_iron[:] = hard
    cal.soft_iron[:] = soft.ravel()
    cal.swing[:] = swing
    for _ in range(20):
        mag = rng.normal(size=3) * 30.0
        f = np.array([0.5, -0.8, -9.7]) + rng.normal(size=3)
        out = ctypes.c_double()
        assert lib.fk_mag_heading(ctypes.byref(cal), _p(mag), _p(f), ctypes.byref(out)) == 1
        m = soft @ (mag - hard)
        roll, pitch = math.atan2(-f[1], -f[2]), math.atan2(f[0], math.hypot(f[1], f[2]))
        mhx = m[0] * math.cos(pitch) + m[1] * math.sin(pitch) * math.sin(roll) + m[2] * math.cos(roll) * math.sin(pitch)
        mhy = m[1] * math.cos(roll) - m[2] * math.sin(roll)
        raw = math.atan2(-mhy, mhx)
        a, b, c, d, e = swing
        psi = raw + a + b * math.sin(raw) + c * math.cos(raw) + d * math.sin(2 * raw) + e * math.cos(2 * raw)
        assert abs(ahrs.wrap_angle(out.value - psi)) < 1e-12
    zero = np.zeros(3)
    assert (
        lib.fk_mag_heading(ctypes.byref(cal), _p(hard.copy()), _p(np.array([0.0, 0.0, -9.8])), ctypes.byref(out)) == 0
    )
    assert zero.sum() == 0.0


# ----------------------------------------------------------------------------------------------
# whole runs against the Python estimator plugins
# ----------------------------------------------------------------------------------------------

CONFIGS = [
    ("ekf", {}, 600),
    ("ekf", {"model": "vector"}, 400),
    ("bplpo", {}, 600),
    ("bplpo", {"mode": "sliding"}, 400),
    ("bplpo", {"gain_refresh": "every_k", "refresh_k": 7}, 400),
    ("bplpo", {"gain_refresh": "attitude_change", "model": "vector"}, 400),
    ("bplpo", {"mode": "sliding", "model": "vector", "n_blocks": 4, "m_orders": 3, "horizon": 0.5}, 150),
]


@pytest.mark.parametrize(
    "estimator,extra,n", CONFIGS, ids=[f"{c[0]}-{'-'.join(map(str, c[1].values())) or 'default'}" for c in CONFIGS]
)
def test_c_run_equals_python_estimator(estimator, extra, n):
    t, gyro, accel, heading, valid = trajectory(n)
    gyro[n // 2] = np.nan  # the driver repeats the output and does not step
    accel[n // 3] = np.nan  # the previous sample stays in use
    valid[n // 2] = 1.0  # an aid sample that waits for the next good gyro sample
    params = dict(initial="given", initial_attitude=[0.1, -0.1, 0.5], **extra)
    bias = [0.01, -0.02, 0.0]
    c = ea.run(estimator, gyro, accel, heading, valid, t, params, bias=bias)
    p = ea.python_run(estimator, params, t, gyro, accel, heading, valid, bias, "gps")
    assert c.t.shape == p.t.shape == (n,)
    np.testing.assert_array_equal(c.t, p.t)
    assert np.abs(c.attitude - p.attitude).max() < TOL
    np.testing.assert_array_equal(np.isnan(c.nu), np.isnan(p.nu))
    assert np.nanmax(np.abs(c.nu - p.nu)) < TOL
    np.testing.assert_array_equal(np.isnan(c.gain), np.isnan(p.gain))
    assert np.nanmax(np.abs(c.gain - p.gain)) < 1e-7
    np.testing.assert_array_equal(c.aid, p.aid)
    assert np.nanmax(np.abs(c.norm - p.norm)) < TOL
    # the run is not trivial: the filter moved and used the aid
    assert np.ptp(c.euler[:, 2]) > 0.5 and (c.aid == 1).sum() >= n // 50 - 1


def test_split_run_equals_unbroken_run():
    t, gyro, accel, heading, valid = trajectory(300, seed=2)
    params = {"initial": "given", "initial_attitude": [0.0, 0.0, 0.4]}
    whole = ea.run_arrays(ea.core_driver("bplpo", params), t, gyro, accel, heading, valid)
    f = ea.core_driver("bplpo", params)
    a = ea.run_arrays(f, t[:137], gyro[:137], accel[:137], heading[:137], valid[:137])
    b = ea.run_arrays(f, t[137:], gyro[137:], accel[137:], heading[137:], valid[137:])
    np.testing.assert_array_equal(np.vstack([a.attitude, b.attitude]), whole.attitude)


def test_steps_equal_python_step_functions():
    from fusionkit.estimators._euler_common import FilterState, StepInput
    from fusionkit.estimators.bplpo import BPLPOConfig, bplpo_step

    t, gyro, accel, heading, valid = trajectory(200, seed=4)
    n = len(t)
    cfg = BPLPOConfig(
        model="angles",
        q=np.array([1.1e-3, 1.1e-3, 1.6e-1]),
        r=np.array([0.9, 0.9, 0.5]),
        mode="sliding",
        sigma0=np.diag([1e-2, 1e-2, 2.5e-1]),
    )
    y = np.array([ahrs.measurement_vector("angles", f, h) for f, h in zip(accel, heading)])
    rows = np.ones((n, 3), bool)
    rows[:, 2] = valid > 0.5
    rows[50:60, :2] = False  # accelerometer lapse: a zero-row step when no heading either
    st = FilterState(x=np.array([0.1, 0.0, 0.3]), sigma=np.diag([1e-2, 1e-2, 2.5e-1]), gain_x=np.array([0.1, 0.0, 0.3]))
    xs = []
    for k in range(n):
        r = tuple(int(i) for i in np.nonzero(rows[k])[0])
        st, _ = bplpo_step(st, StepInput(dt=0.02, omega_measured=gyro[k], bias=np.zeros(3), y=y[k], rows=r), cfg)
        xs.append(st.x)
    f = ea.core_filter("bplpo", {"mode": "sliding", "initial_attitude": [0.1, 0.0, 0.3], "initial": "given"})
    out = f.steps(np.full(n, 0.02), gyro, np.zeros(3), np.where(rows, y, np.nan), rows)
    assert np.abs(out["x"] - np.array(xs)).max() < TOL
    assert np.all(out["flags"] & 4)  # refreshed every step


def test_bad_params_are_refused_with_the_reason():
    with pytest.raises(ValueError, match="n_blocks must be in \\[1, 8\\]"):
        ea.core_driver("bplpo", {"mode": "sliding", "n_blocks": 9})
    with pytest.raises(ValueError, match="estimator must be one of"):
        ea.run("ukf", np.zeros((2, 3)), np.zeros((2, 3)), None, None, 0.02)
    with pytest.raises(ValueError, match="gyro must have shape \\(2, 3\\)"):
        ea.core_driver("ekf").run_arrays([0.0, 0.1], np.zeros((3, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="aid must be 'gps' or 'mag'"):
        ea.core_driver("ekf").run_arrays([0.0], np.zeros((1, 3)), np.zeros((1, 3)), [0.0], [1.0], aid="vision")


def test_missing_library_falls_back_to_numpy_with_one_warning(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "_lib", None)
    monkeypatch.setattr(native, "_load_error", None)
    monkeypatch.setenv("FUSIONKIT_CORE_LIB", str(tmp_path / native.library_filename()))  # not there
    monkeypatch.setattr(native.available, "_warned", False, raising=False)
    t, gyro, accel, heading, valid = trajectory(60)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r1 = ea.run_ekf(gyro, accel, heading, valid, 0.02, {"initial_attitude": [0.1, -0.1, 0.5]})
        ea.run_ekf(gyro, accel, heading, valid, 0.02, {"initial_attitude": [0.1, -0.1, 0.5]})
    msgs = [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(msgs) == 1 and "is not built" in msgs[0] and "pip install -e ." in msgs[0] and "\n" not in msgs[0]
    monkeypatch.setattr(native, "_lib", None)
    monkeypatch.setattr(native, "_load_error", None)
    monkeypatch.undo()
    r2 = ea.run_ekf(gyro, accel, heading, valid, 0.02, {"initial_attitude": [0.1, -0.1, 0.5]})
    assert np.abs(r1.attitude - r2.attitude).max() < TOL


def test_a_library_built_from_other_sources_is_refused(monkeypatch, tmp_path):
    """An editable checkout whose C core changed after the build must not load the stale library."""
    import shutil

    src = native.c_sources()
    fake = tmp_path / "csrc"
    shutil.copytree(src / "core", fake / "core")
    shutil.copytree(src / "fmu", fake / "fmu")
    with open(fake / "core" / "src" / "observer.c", "a") as fh:
        fh.write("\n/* edited */\n")
    assert native.source_hash(fake) != native.source_hash()
    monkeypatch.setattr(native, "_lib", None)
    monkeypatch.setattr(native, "_load_error", None)
    monkeypatch.setattr(native, "c_sources", lambda: fake)
    with pytest.raises(native.CoreUnavailable, match="was built from other sources"):
        native.library()
    monkeypatch.undo()
    monkeypatch.setattr(native, "_lib", None)
    monkeypatch.setattr(native, "_load_error", None)
    assert native.library().fk_source_hash().decode() == native.source_hash()


def test_status_texts_come_from_the_core():
    assert native.status_text(3).startswith("a linear system is singular")
    assert native.status_text(99) == "unknown status"


def test_two_filters_are_independent():
    t, gyro, accel, heading, valid = trajectory(200, seed=7)
    a1 = ea.core_driver("bplpo", {"initial": "given"})
    b1 = ea.core_driver("bplpo", {"initial": "given", "initial_attitude": [0.5, 0.2, -1.0]})
    ra, rb = [], []
    for k in range(0, 200, 20):  # interleaved
        ra.append(
            ea.run_arrays(
                a1, t[k : k + 20], gyro[k : k + 20], accel[k : k + 20], heading[k : k + 20], valid[k : k + 20]
            ).attitude
        )
        rb.append(
            ea.run_arrays(
                b1, t[k : k + 20], gyro[k : k + 20], accel[k : k + 20], heading[k : k + 20], valid[k : k + 20]
            ).attitude
        )
    alone = ea.run_arrays(ea.core_driver("bplpo", {"initial": "given"}), t, gyro, accel, heading, valid).attitude
    np.testing.assert_array_equal(np.vstack(ra), alone)
    assert np.abs(np.vstack(rb) - alone).max() > 1e-3


def test_throughput_report(capsys):
    """Samples per second of the array binding (gain every step), printed for the record."""
    n = 5000
    t, gyro, accel, heading, valid = trajectory(n, seed=1)
    rates = {}
    for name, est, extra in (
        ("ekf", "ekf", {}),
        ("bplpo recursive", "bplpo", {}),
        ("bplpo sliding N=3 M=2", "bplpo", {"mode": "sliding", "n_blocks": 3, "m_orders": 2}),
    ):
        f = ea.core_driver(est, {"initial": "given", **extra})
        t0 = time.perf_counter()
        f.run_arrays(t, gyro, accel, heading, valid)
        rates[name] = n / (time.perf_counter() - t0)
    with capsys.disabled():
        print("\nC core samples/s: " + ", ".join(f"{k} {v:,.0f}" for k, v in rates.items()))
    assert all(v > 1000 for v in rates.values())
