"""BROAD source: the z-up sensor frame and ENU reference converted to FRD/NED, checked against the data itself."""

import shutil

import h5py
import numpy as np
import pytest

from fusionkit.math.rotations import quat_conj, quat_mul, quat_rotate, quat_to_euler, rotvec_to_quat
from fusionkit.sanitize import BadRecordError
from fusionkit.sources.broad import BroadSource, broad_quat_to_ned_frd, broad_sensor_to_frd, load_broad
from fusionkit.units import STANDARD_GRAVITY

G = STANDARD_GRAVITY
HDF5 = "broad/02_undisturbed_slow_rotation_B_cut.hdf5"  # 38 s to 43 s of trial 02: rest, then movement from 2.07 s
MAT = "broad/01_undisturbed_slow_rotation_A_cut.mat"  # 26 s to 29 s of trial 01: rest, 10 occluded samples


def broad_errors_deg(q_est, q_ref):
    """BROAD's official error angles (total, heading, inclination), deg, of q_err = q_est * inv(q_ref)."""
    e = quat_mul(q_est, quat_conj(q_ref))
    w, z = np.abs(e[:, 0]), e[:, 3]
    total = 2 * np.arccos(np.clip(w, 0, 1))
    heading = 2 * np.arctan(np.abs(z / w))
    inclination = 2 * np.arccos(np.clip(np.sqrt(w**2 + z**2), 0, 1))
    return np.degrees(np.column_stack([total, heading, inclination]))


def integrate_body_rates(q0, t, w):
    """Attitude after integrating body rates w (n, 3) rad/s held over each interval of t, from q0."""
    q = np.asarray(q0, float)
    for k in range(len(t) - 1):
        q = quat_mul(q, rotvec_to_quat(w[k] * (t[k + 1] - t[k])))
    return q


def rotation_deg(q_a, q_b):
    e = quat_mul(quat_conj(q_a), q_b)
    return np.degrees(2 * np.arccos(np.clip(abs(e[0]), 0, 1)))


@pytest.fixture
def trial(make_node, fixtures_dir):
    return make_node(BroadSource, path=str(fixtures_dir / HDF5))


def test_streams_times_and_types(trial):
    gyro = trial.stream("gyro")
    assert len(gyro) == 1429
    np.testing.assert_allclose(np.diff(gyro.t), 7 / 2000, rtol=1e-9)  # 2000/7 Hz
    assert trial.stream("movement").rtype.columns == ("moving",)
    assert set(np.unique(trial.stream("movement").values)) == {0.0, 1.0}
    assert trial.record_types[0].name == "movement"
    # the movement phase starts at 40.068 s of the trial, 2.068 s into the cut
    first_moving = trial.stream("movement").t[np.argmax(trial.stream("movement").values[:, 0])]
    assert first_moving == pytest.approx(2.068, abs=0.01)


def test_read_window_independent(make_node, fixtures_dir, window_check):
    out = window_check(lambda: make_node(BroadSource, path=str(fixtures_dir / MAT)))
    assert np.isnan(out["reference"].values).any()  # NaN rows survive the windows too


def test_sensor_frame_to_frd_known_rotation():
    # z-up sensor aligned with ENU: x stays, y and z flip
    np.testing.assert_allclose(broad_sensor_to_frd([[0.0, 0.0, G], [1.0, 2.0, 3.0]]), [[0, 0, -G], [1, -2, -3]])
    # sensor aligned with ENU (identity quaternion): FRD forward = east, so heading +90 deg, level
    rpy = quat_to_euler(broad_quat_to_ned_frd([[1.0, 0, 0, 0]]))
    np.testing.assert_allclose(rpy, [[0, 0, np.pi / 2]], atol=1e-12)
    # sensor turned +90 deg about ENU up (x now north): heading 0
    q = [[np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]]
    np.testing.assert_allclose(quat_to_euler(broad_quat_to_ned_frd(q)), [[0, 0, 0]], atol=1e-12)


def test_at_rest_specific_force_is_minus_g_when_level(trial):
    still = trial.stream("movement").values[:, 0] == 0
    still[int(1.8 * 2000 / 7) :] = False  # the first 1.8 s, before the movement phase starts
    ref = trial.stream("reference")
    rpy = ref.cols("roll", "pitch")[still]
    assert np.all(np.abs(np.degrees(rpy)) < 2.0), "the reference says the IMU lies about level"
    f = trial.stream("accel").values[still].mean(axis=0)
    np.testing.assert_allclose(f, [0, 0, -G], atol=0.15)
    # and exactly: the body sees the reaction to gravity, NED up, through the reference attitude
    q = ref.cols("qw", "qx", "qy", "qz")[still]
    expected = quat_rotate(quat_conj(q), [0.0, 0.0, -G]).mean(axis=0)
    cos = f @ expected / np.linalg.norm(f) / np.linalg.norm(expected)
    assert np.degrees(np.arccos(min(cos, 1.0))) < 1.0


def gyro_vs_reference(src, t0, duration=1.0):
    """Integrate the converted gyro over [t0, t0 + duration) from the reference attitude at t0.

    Returns (reference rotation, error of the integral, error had the z-up sensor-frame rates been
    integrated unconverted), deg; the last shows that the check can tell a wrong frame apart.
    """
    gyro, ref = src.stream("gyro"), src.stream("reference")
    i0, i1 = np.searchsorted(gyro.t, [t0, t0 + duration])
    q_ref = ref.cols("qw", "qx", "qy", "qz")
    assert np.isfinite(q_ref[i0 : i1 + 1]).all(), "pick a stretch where the markers are visible"
    t, w = gyro.t[i0 : i1 + 1], gyro.values[i0 : i1 + 1]
    q_int = integrate_body_rates(q_ref[i0], t, w)
    q_wrong = integrate_body_rates(q_ref[i0], t, broad_sensor_to_frd(w))
    return rotation_deg(q_ref[i0], q_ref[i1]), rotation_deg(q_int, q_ref[i1]), rotation_deg(q_wrong, q_ref[i1])


def test_gyro_integral_matches_reference_change(trial):
    moved, err, wrong = gyro_vs_reference(trial, t0=3.5)
    assert moved > 10, f"the stretch barely rotates ({moved:.1f} deg): the check would be weak"
    assert err < 1.0, f"gyro integral and reference differ by {err:.2f} deg over {moved:.1f} deg"
    assert wrong > 3.0


def test_error_metric_invariant_under_conversion():
    rng = np.random.default_rng(11)
    q_ref = rng.standard_normal((40, 4))
    q_ref /= np.linalg.norm(q_ref, axis=1, keepdims=True)
    # estimates off by errors of up to about 20 deg, about random axes
    q_est = quat_mul(rotvec_to_quat(rng.uniform(-0.2, 0.2, (40, 3))), q_ref)
    before = broad_errors_deg(q_est, q_ref)
    after = broad_errors_deg(broad_quat_to_ned_frd(q_est), broad_quat_to_ned_frd(q_ref))
    assert before[:, 1].max() > 1 and before[:, 2].max() > 1  # both parts are exercised
    np.testing.assert_allclose(after, before, atol=1e-9)


def test_mat_file_shapes_and_reference_nan_kept(make_node, fixtures_dir):
    src = make_node(BroadSource, path=str(fixtures_dir / MAT))
    n = len(src.stream("gyro"))
    assert n == len(src.stream("reference")) == len(src.stream("movement")) == 857
    nan_rows = np.isnan(src.stream("reference").values).all(axis=1)
    assert nan_rows.sum() == 10  # the occlusion at 27.12 s is kept, not dropped or held
    assert src.ctx.counters["reference.nan_kept"] == 10
    assert not any(k.startswith("reference.") and k != "reference.nan_kept" for k in src.ctx.counters)
    # at rest in trial 01 too
    np.testing.assert_allclose(np.linalg.norm(src.stream("accel").values, axis=1).mean(), G, atol=0.1)


@pytest.fixture
def broken_trial(tmp_path, fixtures_dir):
    """A copy of the HDF5 fixture with NaN gyro samples at rows 5 and 6."""
    path = tmp_path / "broken.hdf5"
    shutil.copyfile(fixtures_dir / HDF5, path)
    with h5py.File(path, "r+") as f:
        g = f["imu_gyr"][()]
        g[5:7, 1] = np.nan
        f["imu_gyr"][...] = g
    return path


def test_policy_applies_to_sensor_streams(make_node, broken_trial):
    dropped = make_node(BroadSource, path=str(broken_trial), policy="drop")
    assert len(dropped.stream("gyro")) == len(dropped.stream("accel")) - 2
    assert dropped.ctx.counters["gyro.nan"] == 2
    held = make_node(BroadSource, path=str(broken_trial), policy="hold")
    g = held.stream("gyro").values
    assert held.ctx.counters["gyro.nan_held"] == 2
    assert g[5, 1] == g[4, 1] == g[6, 1]
    with pytest.raises(BadRecordError, match="gyro"):
        make_node(BroadSource, path=str(broken_trial), policy="fail")


def test_errors_name_the_file_and_field(make_node, tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.hdf5"):
        make_node(BroadSource, path=str(tmp_path / "nothere.hdf5"))
    bad = tmp_path / "partial.hdf5"
    with h5py.File(bad, "w") as f:
        f["imu_gyr"] = np.zeros((3, 3))
    with pytest.raises(KeyError, match=r"partial.hdf5.*'imu_acc'"):
        load_broad(bad)


@pytest.mark.parametrize("name", ["02_undisturbed_slow_rotation_B.hdf5", "01_undisturbed_slow_rotation_A.mat"])
def test_shared_trials(make_node, shared_data, name):
    src = make_node(BroadSource, path=str(shared_data / "broad" / name))
    assert len(src.stream("gyro")) > 40000
    assert src.end_time() > 160
    # before the movement phase the IMU lies still: the accel agrees with the reference's gravity
    still = np.flatnonzero(src.stream("movement").values[:, 0] == 0)
    ref = src.stream("reference").cols("qw", "qx", "qy", "qz")
    rows = still[(still > 2000) & (still < 5000)]
    rows = rows[np.isfinite(ref[rows]).all(axis=1)]
    expected = quat_rotate(quat_conj(ref[rows]), [0.0, 0.0, -G]).mean(axis=0)
    f = src.stream("accel").values[rows].mean(axis=0)
    assert np.degrees(np.arccos(f @ expected / np.linalg.norm(f) / np.linalg.norm(expected))) < 1.5
    # in the movement phase, one-second stretches of gyro integrate to the reference's change, within 2 deg
    # (the slow trials' worst case, from the gyro's scale and the optical reference's own error)
    moving_t = src.stream("movement").t[src.stream("movement").values[:, 0] == 1]
    results = []
    for t0 in np.linspace(moving_t[0] + 5, moving_t[-1] - 5, 12):
        i0, i1 = np.searchsorted(src.stream("gyro").t, [t0, t0 + 1.0])
        if np.isfinite(ref[i0 : i1 + 1]).all():
            results.append(gyro_vs_reference(src, t0))
    moved, err, wrong = np.array(results).T
    assert len(results) >= 6 and np.median(moved) > 20
    assert err.max() < 2.0, f"errors {np.round(err, 2)} deg over rotations {np.round(moved, 1)} deg"
    assert np.median(wrong) > 5 * np.median(err)


def test_occluded_rows_are_the_rows_the_conversion_makes_nan():
    from fusionkit import frames
    from fusionkit.sources.broad import occluded_rows, reference_values

    rng = np.random.default_rng(3)
    q = rng.normal(size=(40, 4))
    q[3, 1] = np.nan
    q[7] = 0.0  # no attitude at all
    q[11, 0] = np.inf
    q[15] = [-0.0, 0.0, -0.0, 0.0]
    q[19] = 1e-170  # a norm that underflows: the normalisation divides by zero
    bad = occluded_rows(q)
    assert np.flatnonzero(bad).tolist() == [3, 7, 11, 15, 19]
    ref = reference_values(q, bad)
    assert np.isnan(ref[bad]).all() and np.isfinite(ref[~bad]).all()
    # every other row as the plain conversion gives it, bit for bit
    with np.errstate(divide="ignore", invalid="ignore"):
        plain = frames.attitude_values(broad_quat_to_ned_frd(q))
    np.testing.assert_array_equal(ref[~bad], plain[~bad])
    assert np.isnan(plain[[3, 7, 11, 15]]).all()  # the conversion makes those NaN itself
    assert not np.isfinite(plain[19, 3])  # and this one inf: the reference had no attitude there either


def _run_broad(path, tmp_path, log, extra=""):
    from fusionkit.graph import parse_graph
    from fusionkit.plugins import Registry
    from fusionkit.runtime import run_graph

    registry = Registry.load()
    text = (
        "name: b\nnodes:\n  imu:\n    plugin: broad\n"
        f"    params: {{path: {path}, block_rows: 300}}\n"
        "  gyro_out:\n    plugin: csv_sink\n    inputs: {stream: imu.gyro}\n    params: {path: gyro.csv}\n" + extra
    )
    g = parse_graph(text, registry, filename="b.yaml", base_dir=str(tmp_path))
    seen = {}

    def keep(topic, ch):
        seen.setdefault(topic, []).append(ch.values.copy())

    summary = run_graph(g, registry, tmp_path / "b.mcap" if log else None, taps=[keep] if log else ())
    return summary, seen, (tmp_path / "gyro.csv").read_bytes()


@pytest.mark.parametrize("fixture", [HDF5, MAT])
def test_streams_nothing_reads_are_counted_but_not_converted(fixtures_dir, tmp_path, monkeypatch, fixture):
    """Without a log or tap, the reference and the movement flag are not converted, yet the summary reports
    the same record counts and counters, and the consumer gets the same records, as in a logged run."""
    import fusionkit.sources.broad as broad

    calls = []
    real = broad.reference_values
    monkeypatch.setattr(broad, "reference_values", lambda *a: calls.append(1) or real(*a))
    logged, seen, gyro_logged = _run_broad(fixtures_dir / fixture, tmp_path, log=True)
    assert calls, "a logged run converts the reference"
    calls.clear()
    unlogged, _, gyro = _run_broad(fixtures_dir / fixture, tmp_path, log=False)
    assert not calls, "nothing reads the reference: it is not converted"
    assert gyro == gyro_logged
    assert unlogged.samples == logged.samples and "/imu/reference" in unlogged.samples
    assert unlogged.counters == logged.counters
    assert unlogged.warnings == logged.warnings
    if fixture == MAT:
        assert unlogged.counters["imu"]["reference.nan_kept"] == 10
    # a node wired to the reference gets it converted, as the logged run had it
    _run_broad(
        fixtures_dir / fixture,
        tmp_path,
        log=False,
        extra="  ref_out:\n    plugin: csv_sink\n    inputs: {stream: imu.reference}\n    params: {path: ref.csv}\n",
    )
    assert calls
    np.testing.assert_array_equal(
        np.loadtxt(tmp_path / "ref.csv", delimiter=",", skiprows=1)[:, 1:], np.concatenate(seen["/imu/reference"])
    )
