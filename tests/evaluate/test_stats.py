"""Error statistics, alignment, BROAD metrics and tables of fusionkit.evaluate, against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusionkit import evaluate as ev
from fusionkit.math.rotations import euler_to_quat, quat_mul, quat_to_euler, rotvec_to_quat
from fusionkit.records import ATTITUDE, Chunk, diagnostics_type

MOVEMENT = diagnostics_type("movement", ["moving"])
D = math.radians


def attitude_chunk(t, roll, pitch, heading, q=None) -> Chunk:
    t = np.asarray(t, float)
    roll, pitch, heading = (np.broadcast_to(np.asarray(a, float), t.shape) for a in (roll, pitch, heading))
    q = euler_to_quat(roll, pitch, heading) if q is None else np.asarray(q, float)
    return Chunk(ATTITUDE, t, np.column_stack([roll, pitch, heading, q]))


# ------------------------------------------------------------------------------------------ statistics


def test_angle_stats_hand_computed():
    # errors 1, 2, 3, -2 deg: mean 1; deviations 0, 1, 2, -3 -> variance 14/4; squares 1+4+9+4 = 18
    s = ev.angle_stats(np.radians([1.0, 2.0, 3.0, -2.0]))
    assert s.mv_deg == pytest.approx(1.0)
    assert s.sd_deg == pytest.approx(math.sqrt(3.5))
    assert s.rmse_deg == pytest.approx(math.sqrt(4.5))
    assert s.max_abs_deg == pytest.approx(3.0)
    assert s.n == 4
    # population SD: RMSE^2 = MV^2 + SD^2 exactly
    assert s.rmse_deg**2 == pytest.approx(s.mv_deg**2 + s.sd_deg**2)


def test_angle_stats_ignores_nan_and_empty_is_nan():
    s = ev.angle_stats(np.radians([np.nan, -4.0, 2.0]))
    assert (s.mv_deg, s.n, s.max_abs_deg) == (pytest.approx(-1.0), 2, pytest.approx(4.0))
    assert s.sd_deg == pytest.approx(3.0)
    e = ev.angle_stats(np.array([np.nan]))
    assert e.n == 0 and math.isnan(e.mv_deg) and math.isnan(e.rmse_deg)


def test_heading_error_wraps_estimate_minus_reference():
    # estimate 179 deg, reference -179 deg: estimate minus reference is -2 deg, not 358
    err = ev.attitude_errors(
        np.radians([[0.0, 0.0, 179.0], [0, 0, -179.0]]), np.radians([[0.0, 0.0, -179.0], [0, 0, 179.0]])
    )
    assert np.degrees(err[:, 2]) == pytest.approx([-2.0, 2.0])
    # roll wraps the same way; pitch is a plain difference
    err = ev.attitude_errors(np.radians([[-179.5, 10.0, 0.0]]), np.radians([[179.5, -5.0, 0.0]]))
    assert np.degrees(err[0]) == pytest.approx([1.0, 15.0, 0.0])
    # exactly 180 deg of difference lands on +180, the closed end of (-180, 180]
    half_turn = ev.attitude_errors(np.radians([[0, 0, 90.0]]), np.radians([[0, 0, -90.0]]))[0, 2]
    assert np.degrees(half_turn) == pytest.approx(180.0)


def test_heading_wrap_through_the_whole_pipeline():
    t = np.arange(5) * 0.1
    ref = attitude_chunk(t, 0.0, 0.0, D(-179.0))
    est = attitude_chunk(t, 0.0, 0.0, D(179.0))
    s = ev.window_stats(ev.compare_attitude(est, ref))
    assert s.heading.mv_deg == pytest.approx(-2.0)
    assert s.heading.sd_deg == pytest.approx(0.0, abs=1e-9)
    assert s.heading.max_abs_deg == pytest.approx(2.0)


# ------------------------------------------------------------------------------------------- windows


def test_parse_window():
    assert ev.parse_window("60:") == ev.Window(60.0, math.inf)
    assert ev.parse_window("0:55") == ev.Window(0.0, 55.0)
    assert ev.parse_window(":30") == ev.Window(0.0, 30.0)
    assert ev.parse_window("60:").label == "60:"
    assert ev.parse_windows(None) == (ev.WHOLE_RUN,)
    assert ev.parse_windows(["0:55", "60:"]) == (ev.Window(0, 55), ev.Window(60, math.inf))
    for bad in ("60", "a:b", "10:5"):
        with pytest.raises(ValueError):
            ev.parse_window(bad)


def test_window_selects_relative_to_reference_start():
    t = 100.0 + np.arange(10.0)  # reference starts at t0 = 100 s
    ref = attitude_chunk(t, 0.0, 0.0, 0.0)
    # roll error 1 deg for t - t0 < 5, 3 deg after
    est = attitude_chunk(t, np.where(t - 100 < 5, D(1.0), D(3.0)), 0.0, 0.0)
    cmp = ev.compare_attitude(est, ref)
    early = ev.window_stats(cmp, ev.parse_window(":5"), t0=100.0)
    late = ev.window_stats(cmp, ev.parse_window("5:"), t0=100.0)
    whole = ev.window_stats(cmp, ev.WHOLE_RUN, t0=100.0)
    assert (early.roll.mv_deg, early.roll.n) == (pytest.approx(1.0), 5)
    assert (late.roll.mv_deg, late.roll.n) == (pytest.approx(3.0), 5)
    assert whole.roll.mv_deg == pytest.approx(2.0) and whole.roll.sd_deg == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------ alignment


def test_slerp_is_exact_for_rotation_about_a_fixed_axis():
    q0 = euler_to_quat(0.0, 0.0, D(170.0))
    q1 = -euler_to_quat(0.0, 0.0, D(-170.0))  # opposite sign: must still take the 20 deg short arc
    q = ev.slerp(np.stack([q0, q0]), np.stack([q1, q1]), np.array([0.5, 0.25]))
    assert np.degrees(quat_to_euler(q)[:, 2]) == pytest.approx([180.0, 175.0])


def test_align_reference_different_rates_analytic_motion():
    # reference at 100 Hz, estimate at 30 Hz, heading turning through the +-180 deg wrap
    def angles(t):
        return 0.2 * np.sin(1.3 * t), 0.1 * np.cos(0.7 * t), ev.wrap_pi(D(170.0) + 0.5 * t)

    t_ref = np.arange(0.0, 4.0, 0.01)
    ref = attitude_chunk(t_ref, *angles(t_ref))
    t_est = np.arange(0.005, 3.99, 1.0 / 30.0)
    r, p, h = angles(t_est)
    est = attitude_chunk(t_est, r + D(0.5), p - D(0.25), ev.wrap_pi(h + D(1.0)))
    cmp = ev.compare_attitude(est, ref)
    assert cmp.valid.all()
    # interpolating the quaternion over 10 ms of this motion errs by far less than 1e-3 deg
    assert np.degrees(cmp.reference - np.column_stack([r, p, h])) == pytest.approx(np.zeros((t_est.size, 3)), abs=1e-3)
    s = ev.window_stats(cmp)
    assert (s.roll.mv_deg, s.pitch.mv_deg, s.heading.mv_deg) == (
        pytest.approx(0.5, abs=1e-3),
        pytest.approx(-0.25, abs=1e-3),
        pytest.approx(1.0, abs=1e-3),
    )
    assert s.heading.sd_deg < 1e-3 and s.heading.n == t_est.size
    # componentwise interpolation of heading would have made errors of ~180 deg at the wrap
    assert s.heading.max_abs_deg < 1.001


def test_align_reference_outside_range_is_invalid():
    t_ref = np.arange(1.0, 2.0, 0.1)
    a = ev.align_reference(t_ref, euler_to_quat(0 * t_ref, 0 * t_ref, 0 * t_ref), np.array([0.5, 1.0, 1.9, 2.5]))
    assert a.valid.tolist() == [False, True, True, False]
    assert np.isnan(a.q[0]).all() and np.isnan(a.q[3]).all()


def test_masked_reference_nan_rows_and_gaps():
    t_ref = np.arange(0.0, 3.0, 0.1)  # 30 rows, median interval 0.1 s
    q_ref = euler_to_quat(0 * t_ref, 0 * t_ref, 0.1 * t_ref)
    q_ref[10] = np.nan  # one NaN row at t = 1.0
    keep = ~((t_ref > 1.95) & (t_ref < 2.55))  # rows 2.0 .. 2.5 missing: a 0.7 s gap from 1.9 to 2.6
    t_ref, q_ref = t_ref[keep], q_ref[keep]
    t_q = np.array([0.95, 1.0, 1.05, 1.1, 1.15, 1.9, 2.2, 2.6, 2.65])
    a = ev.align_reference(t_ref, q_ref, t_q, gap_factor=3.0)
    # 0.95 and 1.05 touch the NaN row, 1.0 is it; 1.1 is an exact finite row; 2.2 is inside the gap
    assert a.valid.tolist() == [False, False, False, True, True, True, False, True, True]
    assert np.degrees(quat_to_euler(a.q[4])[2]) == pytest.approx(np.degrees(0.115))
    # with a factor that admits the 0.7 s interval, the gap is interpolated (and exactly, for this motion)
    b = ev.align_reference(t_ref, q_ref, np.array([2.2]), gap_factor=8.0)
    assert b.valid[0] and quat_to_euler(b.q[0])[2] == pytest.approx(0.22)


def test_masked_reference_excluded_from_statistics():
    t = np.arange(0.0, 1.0, 0.1)  # 10 samples
    ref = attitude_chunk(t, 0.0, 0.0, 0.0)
    ref.values[3] = np.nan
    est = attitude_chunk(t, D(1.0), 0.0, 0.0)
    est.values[7, 0] = D(50.0)  # a large error where the estimate has its own NaN in pitch
    est.values[7, 1] = np.nan
    s = ev.window_stats(ev.compare_attitude(est, ref))
    assert s.roll.n == 8 and s.roll.max_abs_deg == pytest.approx(1.0)


def test_align_previous_holds_the_last_sample():
    v, ok = ev.align_previous(
        np.array([1.0, 2.0, 3.0]), np.array([0.0, 1.0, 0.0]), np.array([0.5, 1.0, 1.5, 2.99, 3.0, 9.0])
    )
    assert ok.tolist() == [False, True, True, True, True, True]
    assert v[1:].tolist() == [0.0, 0.0, 1.0, 0.0, 0.0]


# ---------------------------------------------------------------------------------------------- BROAD


def test_broad_heading_only_error():
    q_ref = euler_to_quat(D(20.0), D(-10.0), D(75.0))
    q_err = rotvec_to_quat(np.array([0.0, 0.0, D(30.0)]))  # 30 deg about the vertical
    a = ev.broad_angles(quat_mul(q_err, q_ref), q_ref)
    assert np.degrees(a.heading) == pytest.approx(30.0)
    assert np.degrees(a.inclination) == pytest.approx(0.0, abs=1e-6)
    assert np.degrees(a.total) == pytest.approx(30.0)


def test_broad_inclination_only_error():
    q_ref = euler_to_quat(D(5.0), D(40.0), D(-120.0))
    q_err = rotvec_to_quat(np.array([D(20.0), 0.0, 0.0]))  # 20 deg about a horizontal axis
    a = ev.broad_angles(quat_mul(q_err, q_ref), q_ref)
    assert np.degrees(a.inclination) == pytest.approx(20.0)
    assert np.degrees(a.heading) == pytest.approx(0.0, abs=1e-9)
    assert np.degrees(a.total) == pytest.approx(20.0)
    # the sign of a quaternion changes nothing
    b = ev.broad_angles(-quat_mul(q_err, q_ref), q_ref)
    assert np.degrees(b.inclination) == pytest.approx(20.0)


def test_broad_angles_invariant_under_enu_ned_and_sensor_frd():
    rng = np.random.default_rng(1)
    q_ref = rotvec_to_quat(rng.normal(size=(20, 3)))
    q_est = quat_mul(rotvec_to_quat(0.3 * rng.normal(size=(20, 3))), q_ref)
    c = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])  # ENU -> NED: 180 deg about (1, 1, 0)/sqrt 2
    s = rotvec_to_quat(np.array([0.4, -1.1, 0.7]))  # some sensor -> FRD rotation
    a = ev.broad_angles(q_est, q_ref)
    b = ev.broad_angles(quat_mul(quat_mul(c, q_est), s), quat_mul(quat_mul(c, q_ref), s))
    for x, y in ((a.total, b.total), (a.heading, b.heading), (a.inclination, b.inclination)):
        assert x == pytest.approx(y, abs=1e-9)


def test_broad_metrics_rmse_over_movement_ignores_nan():
    q_ref = np.tile(euler_to_quat(0.0, 0.0, 0.0), (5, 1))
    q_est = np.stack([rotvec_to_quat(np.array([0.0, 0.0, D(a)])) for a in (10.0, 20.0, 90.0, 5.0, 0.0)])
    q_est[3] = np.nan
    moving = np.array([1, 1, 0, 1, 1], float)  # the 90 deg sample is not moving, the NaN row is ignored
    m = ev.broad_metrics(q_est, q_ref, moving)
    # heading errors 10, 20, 0 over three samples: sqrt(500 / 3)
    assert m.n == 3
    assert m.heading_rmse_deg == pytest.approx(math.sqrt(500.0 / 3.0))
    assert m.total_rmse_deg == pytest.approx(math.sqrt(500.0 / 3.0))
    assert m.inclination_rmse_deg == pytest.approx(0.0, abs=1e-6)
    assert ev.broad_metrics(q_est, q_ref, np.zeros(5)).n == 0


# ----------------------------------------------------------------------------------------- whole logs


def synthetic_streams():
    t = np.arange(0.0, 10.0, 0.01)
    ref = attitude_chunk(t, 0.0, 0.0, D(10.0))
    streams = {
        "/sim/reference": ref,
        "/sim/attitude": attitude_chunk(t, D(9.0), 0.0, 0.0),  # a source's own attitude: not an estimator
        "/bplpo/attitude": attitude_chunk(t[::2], D(1.0), 0.0, D(12.0)),
        "/ekf/attitude": attitude_chunk(t[::5], D(-1.0), D(2.0), D(10.0)),
        "/sim/movement": Chunk(MOVEMENT, np.array([0.0, 5.0]), np.array([[0.0], [1.0]])),
    }
    graph = {
        "nodes": {
            "sim": {"plugin": "sim", "params": {}, "inputs": {}},
            "bplpo": {"plugin": "bplpo", "params": {}, "inputs": {"gyro": "sim.gyro"}},
            "ekf": {"plugin": "ekf", "params": {}, "inputs": {"gyro": "sim.gyro"}},
        }
    }
    return streams, graph


def test_find_roles_skips_sources():
    streams, graph = synthetic_streams()
    roles = ev.find_roles(streams, graph)
    assert roles.reference == "/sim/reference"
    assert roles.estimators == {"bplpo": "/bplpo/attitude", "ekf": "/ekf/attitude"}
    assert roles.movement == "/sim/movement"
    # without the graph, the source's attitude cannot be told apart
    assert "sim" in ev.find_roles(streams).estimators
    with pytest.raises(ValueError, match="reference"):
        ev.find_roles({"/bplpo/attitude": streams["/bplpo/attitude"]})


def test_evaluate_streams_and_tables():
    streams, graph = synthetic_streams()
    r = ev.evaluate_streams(streams, graph, windows=["0:5", "5:"])
    assert [s.estimator for s in r.for_window(ev.Window(0, 5))] == ["bplpo", "ekf"]
    b = r.for_window(ev.Window(5.0))[0]
    assert b.roll.mv_deg == pytest.approx(1.0) and b.heading.mv_deg == pytest.approx(2.0)
    assert b.roll.n == 250  # 100 Hz / 2 over 5 s
    e = r.for_window(ev.Window(0, 5))[1]
    assert e.pitch.mv_deg == pytest.approx(2.0) and e.roll.n == 100
    # BROAD: moving only from 5 s on; before it the window has no moving sample
    assert e.broad.n == 0
    assert b.broad.n == 250 and b.broad.heading_rmse_deg == pytest.approx(2.0, abs=1e-6)
    # bplpo's error is a 1 deg roll and a 2 deg heading: the inclination error is the 1 deg roll
    assert b.broad.inclination_rmse_deg == pytest.approx(1.0, abs=1e-3)

    md = ev.table3_markdown(r.for_window(ev.Window(5.0)))
    lines = md.splitlines()
    assert lines[0] == "| angle | bplpo MV (deg) | bplpo SD (deg) | ekf MV (deg) | ekf SD (deg) |"
    assert lines[2] == "| roll | 1.00 | 0.00 | -1.00 | 0.00 |"
    assert lines[4] == "| heading | 2.00 | 0.00 | 0.00 | 0.00 |"
    rows = ev.stats_rows(r.stats)
    assert len(rows) == 2 * 2 * (3 + 3)
    assert {r_["metric"] for r_ in rows} == {"error", "broad"}
    full = ev.result_markdown(r)
    assert "estimate - reference" in full and "## Window 5: s" in full and "BROAD" in full
    m = r.metrics()
    assert m["5:"]["ekf"]["pitch"]["mv_deg"] == pytest.approx(2.0)
