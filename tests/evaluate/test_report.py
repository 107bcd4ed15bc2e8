"""Writers, plots and the `fusionkit eval` command of fusionkit.report / fusionkit.evaluate."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest

from fusionkit import evaluate as ev
from fusionkit import report
from fusionkit.math.rotations import euler_to_quat
from fusionkit.records import ATTITUDE, GPS, Chunk, diagnostics_type

D = math.radians


def attitude_chunk(t, roll, pitch, heading) -> Chunk:
    t = np.asarray(t, float)
    r, p, h = (np.broadcast_to(np.asarray(a, float), t.shape) for a in (roll, pitch, heading))
    return Chunk(ATTITUDE, t, np.column_stack([r, p, h, euler_to_quat(r, p, h)]))


GRAPH = {
    "name": "synthetic",
    "nodes": {
        "sim": {"plugin": "sim_vehicle", "params": {}, "inputs": {}},
        "bplpo": {"plugin": "bplpo", "params": {}, "inputs": {"gyro": "sim.gyro"}},
        "ekf": {"plugin": "ekf", "params": {}, "inputs": {"gyro": "sim.gyro"}},
    },
}


def synthetic_streams(with_gps: bool = True) -> dict[str, Chunk]:
    t = np.arange(0.0, 20.0, 0.02)
    heading = ev.wrap_pi(D(170.0) + 0.05 * t)  # crosses +-180 deg at t = 10 deg / 0.05 rad/s, about 3.5 s
    streams = {
        "/sim/reference": attitude_chunk(t, 0.0, D(1.0), heading),
        "/bplpo/attitude": attitude_chunk(t, D(0.5), D(1.0), ev.wrap_pi(heading + D(2.0))),
        "/ekf/attitude": attitude_chunk(t[::3], D(-0.5), D(2.0), heading[::3]),
    }
    if with_gps:
        tg = np.arange(0.0, 20.0, 1.0)
        # 10 m/s north, then 5 m/s east; the fix at 7 s is invalid
        vn = np.where(tg < 10, 10.0, 0.0)
        ve = np.where(tg < 10, 0.0, 5.0)
        valid = np.ones_like(tg)
        valid[7] = 0.0
        streams["/sim/gps"] = Chunk.from_columns(
            GPS, tg, {"course": 0 * tg, "speed": np.hypot(vn, ve), "vn": vn, "ve": ve, "vd": 0 * tg, "valid": valid}
        )
    return streams


def write_log(path, streams, graph=GRAPH):
    from fusionkit.log import StageLogger

    with StageLogger(path, {"graph": graph, "command": ["test"], "versions": {}}) as log:
        for topic, ch in streams.items():
            log.log(topic, ch)
    return path


def test_to_jsonable_and_writers(tmp_path):
    obj = {
        "a": np.float64(1.5),
        "b": float("nan"),
        "c": [np.int64(3), np.inf],
        "d": np.array([1.0, np.nan]),
        "w": ev.Window(1.0, 2.0),
    }
    assert report.to_jsonable(obj) == {
        "a": 1.5,
        "b": None,
        "c": [3, None],
        "d": [1.0, None],
        "w": {"start": 1.0, "stop": 2.0},
    }
    p = report.write_json(tmp_path / "x.json", obj)
    assert json.loads(p.read_text())["b"] is None
    q = report.write_csv(tmp_path / "x.csv", [{"k": "a", "v": 0.1}, {"k": "b", "v": float("nan")}], ("k", "v"))
    assert list(csv.reader(q.open())) == [["k", "v"], ["a", "0.1"], ["b", ""]]
    md = report.markdown_table([{"k": "a", "v": 1.23456}], ("k", "v"), digits=2)
    assert md.splitlines() == ["| k | v |", "|---|---|", "| a | 1.23 |"]
    # no temporary file is left next to what was written
    assert sorted(f.name for f in tmp_path.iterdir()) == ["x.csv", "x.json"]


def test_break_wraps():
    a = report.break_wraps(np.array([170.0, 179.0, -179.0, -170.0]))
    assert np.isnan(a[2]) and a[[0, 1, 3]].tolist() == [170.0, 179.0, -170.0]


def test_integrate_velocity_trapezoid_skips_invalid():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    t_out, n, e = report.integrate_velocity(
        t, np.array([0.0, 2.0, 99.0, 2.0]), np.array([1.0, 1.0, 1.0, 1.0]), valid=np.array([1, 1, 0, 1])
    )
    # kept fixes at 0, 1, 3 s: north 0, (0+2)/2 = 1, 1 + 2 * (2+2)/2 = 5; east at 1 m/s
    assert t_out.tolist() == [0.0, 1.0, 3.0]
    assert n.tolist() == pytest.approx([0.0, 1.0, 5.0])
    assert e.tolist() == pytest.approx([0.0, 1.0, 3.0])


def test_trajectory_prefers_position_channel():
    pos_t = diagnostics_type("position", ["pn", "pe", "pd"])
    streams = synthetic_streams()
    streams["/sim/position"] = Chunk(pos_t, np.array([0.0, 1.0]), np.array([[5.0, 6.0, 0.0], [7.0, 6.0, 0.0]]))
    tr = report.trajectory_from_streams(streams)
    assert tr.topic == "/sim/position" and tr.north.tolist() == [0.0, 2.0] and tr.east.tolist() == [0.0, 0.0]
    tr = report.trajectory_from_streams(synthetic_streams())
    assert tr.topic == "/sim/gps" and "GPS" in tr.how
    # 10 s north at 10 m/s (the last interval half ramps down to 0) then east
    assert tr.north[-1] == pytest.approx(95.0)
    assert report.trajectory_from_streams(synthetic_streams(with_gps=False)) is None


@pytest.mark.slow
def test_eval_command_on_a_logged_run(tmp_path, capsys):
    run = write_log(tmp_path / "run.mcap", synthetic_streams())
    r = report.eval_command(run, windows=["0:10", "10:"], out_dir=tmp_path / "out")
    out = ev.result_markdown(r)
    assert "| angle | bplpo MV (deg) | bplpo SD (deg) | ekf MV (deg) | ekf SD (deg) |" in out
    assert "| roll | 0.50 | 0.00 | -0.50 | 0.00 |" in out
    assert "| heading | 2.00 | 0.00 | 0.00 | 0.00 |" in out
    assert r.reference_topic == "/sim/reference" and set(r.comparisons) == {"bplpo", "ekf"}
    names = sorted(p.name for p in r.files)
    assert names == ["attitude_bplpo.png", "attitude_ekf.png", "eval.csv", "eval.json", "eval.md", "trajectory.png"]
    for p in r.files:
        assert p.exists() and p.stat().st_size > 0
    assert (tmp_path / "out" / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((tmp_path / "out" / "eval.json").read_text())
    assert data["windows"] == ["0:10", "10:"]
    late_ekf = next(s for s in data["stats"] if s["window"] == "10:" and s["estimator"] == "ekf")
    assert late_ekf["pitch"]["mv_deg"] == pytest.approx(1.0)
    assert late_ekf["pitch"]["n"] == len(np.arange(0.0, 20.0, 0.06)[np.arange(0.0, 20.0, 0.06) >= 10.0])
    rows = list(csv.DictReader((tmp_path / "out" / "eval.csv").open()))
    # per window and estimator: three Euler rows and three rotation-distance rows (every source has them)
    assert len(rows) == 2 * 2 * (3 + 3)
    assert {x["metric"] for x in rows} == {"error", "broad"}
    assert "Rotation-distance errors (BROAD's definitions, over every aligned sample of the window)" in out
    assert float(
        next(x for x in rows if x["window"] == "0:10" and x["estimator"] == "bplpo" and x["angle"] == "heading")[
            "mv_deg"
        ]
    ) == pytest.approx(2.0)


def test_eval_command_broad_metrics_from_a_movement_channel(tmp_path, capsys):
    streams = synthetic_streams(with_gps=False)
    t = streams["/sim/reference"].t
    moving = diagnostics_type("movement", ["moving"])
    streams["/sim/movement"] = Chunk(moving, t, (t >= 10.0).astype(float))
    # occluded reference rows (NaN, written as null in the log) are left out, not interpolated across
    streams["/sim/reference"].values[600:650] = np.nan
    run = write_log(tmp_path / "broad.mcap", streams)
    r = report.eval_command(run, out_dir=tmp_path / "o", plots=False)
    out = ev.result_markdown(r)
    b = r.for_window(ev.WHOLE_RUN)[0]
    assert r.movement_topic == "/sim/movement"
    assert b.estimator == "bplpo" and b.broad.n == 500 - 50
    # bplpo: a 0.5 deg roll and a 2 deg heading error, about axes that are not quite the BROAD ones at
    # 1 deg pitch, so the heading and inclination RMSE are those to within 0.02 deg
    assert b.broad.heading_rmse_deg == pytest.approx(2.0, abs=0.02)
    assert b.broad.inclination_rmse_deg == pytest.approx(0.5, abs=0.02)
    assert b.roll.n == 1000 - 50
    assert (
        "Rotation-distance errors (BROAD's definitions, over the samples the movement channel "
        "`/sim/movement` marks as moving)"
    ) in out
    data = json.loads((tmp_path / "o" / "eval.json").read_text())
    assert data["stats"][0]["broad"]["n"] == 450


@pytest.mark.slow
def test_eval_command_defaults_and_notes(tmp_path, capsys):
    graph = dict(GRAPH, evaluate={"windows": ["5:"]})
    run = write_log(tmp_path / "r2.mcap", synthetic_streams(with_gps=False), graph)
    r = report.eval_command(run, plots=True)
    capsys.readouterr()
    assert r.windows == (ev.Window(5.0),)
    assert any("trajectory plot skipped" in n for n in r.notes)
    out_dir = tmp_path / "r2_eval"
    assert (out_dir / "eval.md").exists() and not (out_dir / "trajectory.png").exists()
    assert "trajectory plot skipped" in (out_dir / "eval.md").read_text()
    r = report.eval_command(run, plots=False, out_dir=tmp_path / "np")
    capsys.readouterr()
    assert not list((tmp_path / "np").glob("*.png"))


def test_eval_command_without_reference_says_so(tmp_path):
    streams = synthetic_streams()
    del streams["/sim/reference"]
    run = write_log(tmp_path / "noref.mcap", streams)
    with pytest.raises(ev.EvaluationError, match="reference"):
        report.eval_command(run, out_dir=tmp_path / "o")
    # a FusionkitError, so the CLI prints it without a traceback
    from fusionkit.errors import FusionkitError

    with pytest.raises(FusionkitError, match="does not exist"):
        report.eval_command(tmp_path / "missing.mcap")


def test_eval_of_a_log_without_graph(tmp_path, capsys):
    from fusionkit.log import StageLogger

    path = tmp_path / "nograph.mcap"
    with StageLogger(path, None) as log:
        for topic, ch in synthetic_streams(with_gps=False).items():
            log.log(topic, ch)
    r = report.eval_command(path, out_dir=tmp_path / "o", plots=False)
    capsys.readouterr()
    assert any("no graph metadata" in n for n in r.notes)
    # without the graph every non-reference attitude channel is an estimator
    assert set(r.comparisons) == {"bplpo", "ekf"}


def test_eval_of_a_log_cut_short(tmp_path, capsys):
    from fusionkit.log import StageLogger

    full = tmp_path / "full.mcap"
    with StageLogger(full, {"graph": GRAPH}, chunk_size=4096) as log:
        for topic, ch in synthetic_streams(with_gps=False).items():
            log.log(topic, ch)
    data = full.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.8)])
    r = report.eval_command(cut, out_dir=tmp_path / "o", plots=False)
    capsys.readouterr()
    assert any("cut short" in n for n in r.notes)
    s = r.for_window(ev.WHOLE_RUN)[0]
    assert 0 < s.roll.n and s.roll.mv_deg == pytest.approx(0.5 if s.estimator == "bplpo" else -0.5)


def _near_lock_streams():
    """A reference that pitches up to 89 deg and back; the estimate is the reference turned by 1 deg about
    body z (at level, a pure heading error of 1 deg)."""
    from fusionkit.math.rotations import quat_mul, quat_to_euler

    t = np.arange(0.0, 20.0, 0.02)
    pitch = D(89.0) * np.sin(np.pi * t / 20.0) ** 2 * (t >= 10.0)  # level for 0-10 s, then up to 89 deg
    q_ref = euler_to_quat(0.0 * t, pitch, np.full_like(t, D(30.0)))
    q_err = np.tile([math.cos(D(0.5)), 0.0, 0.0, math.sin(D(0.5))], (len(t), 1))  # 1 deg about body z
    q_est = quat_mul(q_ref, q_err)
    e = quat_to_euler(q_est)
    ref = Chunk(ATTITUDE, t, np.column_stack([0.0 * t, pitch, np.full_like(t, D(30.0)), q_ref]))
    est = Chunk(ATTITUDE, t, np.column_stack([e, q_est]))
    return {"/sim/reference": ref, "/bplpo/attitude": est}


def test_rotation_distance_for_every_source_and_gimbal_lock_marked(tmp_path, capsys):
    run = write_log(
        tmp_path / "lock.mcap",
        _near_lock_streams(),
        {"name": "lock", "nodes": {"sim": GRAPH["nodes"]["sim"], "bplpo": GRAPH["nodes"]["bplpo"]}},
    )
    r = report.eval_command(run, windows=["0:10", "10:"], out_dir=tmp_path / "o", plots=False)
    out = ev.result_markdown(r)
    level, up = r.for_window(ev.parse_window("0:10"))[0], r.for_window(ev.parse_window("10:"))[0]
    # the rotation distance is the 1 deg everywhere, gimbal lock or not (independent: the error built in)
    for s in (level, up):
        assert s.broad.total_rmse_deg == pytest.approx(1.0, abs=1e-6)
    assert level.heading.rmse_deg == pytest.approx(1.0, abs=1e-6) and not level.near_gimbal_lock
    assert level.roll.rmse_deg < 1e-6
    # near 89 deg pitch the same 1 deg shows as tens of degrees of roll and heading error
    assert up.roll.max_abs_deg > 20 and up.heading.max_abs_deg > 20
    # the samples within 5 deg of 90: 89 sin^2(pi t / 20) > 85 (independent count on the time grid)
    t = np.arange(0.0, 20.0, 0.02)
    t_up = t[t >= 10.0]
    expected = np.mean(89.0 * np.sin(np.pi * t_up / 20.0) ** 2 > 85.0)
    assert up.gimbal_lock == pytest.approx(expected) and 0 < expected < 1
    md = (tmp_path / "o" / "eval.md").read_text()
    win_up = md.split("## Window 10: s")[1]
    win_level = md.split("## Window 10: s")[0]
    assert "| roll (gimbal lock) |" in win_up and "| heading (gimbal lock) |" in win_up
    assert "| pitch |" in win_up and "(gimbal lock)" not in win_level
    assert f"{100 * expected:.1f} % of this window's samples" in win_up
    assert "judge by the rotation-distance errors" in out
    data = json.loads((tmp_path / "o" / "eval.json").read_text())
    assert data["stats"][1]["gimbal_lock_fraction"] == pytest.approx(expected)


def test_gimbal_lock_fraction_margin():
    p = np.radians([0.0, 84.9, 85.1, -85.1, -90.0, 89.99])
    assert ev.gimbal_lock_fraction(p) == pytest.approx(4 / 6)
    assert ev.gimbal_lock_fraction(p, margin_deg=0.5) == pytest.approx(2 / 6)
    assert ev.gimbal_lock_fraction(np.array([])) == 0.0


def test_evaluate_does_not_import_report():
    """Imports run one way: report (writers, the eval command) -> evaluate, never back (issue 14 item 4)."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(ev))
    imported = set()
    for node in ast.walk(tree):  # function-level imports too
        if isinstance(node, ast.ImportFrom):
            imported.add((node.module or "") + ":" + ",".join(a.name for a in node.names))
        elif isinstance(node, ast.Import):
            imported.update(a.name for a in node.names)
    assert not [m for m in imported if "report" in m], imported
