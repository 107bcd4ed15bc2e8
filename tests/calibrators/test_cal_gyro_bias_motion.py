"""gyro_bias motion check: a "given" window that is not a standstill stops the run or warns, with the rates.

A turning vehicle (simulated, and the KITTI fixture: a right turn of about 85 deg in 8 s), a steady turn
that only the mean-rate bound sees, a GPS speed inside the window, a run that ends inside the window,
and a true standstill (the simulator's 55 s alignment of test 1) that passes.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from fusionkit.calibrators._common import CalibrationError
from fusionkit.calibrators.gyro_bias import GyroBias
from fusionkit.errors import FusionkitError
from fusionkit.graph import parse_graph
from fusionkit.plugins import Registry
from fusionkit.records import ACCEL, GPS, GYRO, Chunk
from fusionkit.runtime import run_graph

from ._cal_helpers import chunk, make, run

ROOT = Path(__file__).resolve().parents[2]
KITTI_FIXTURE = ROOT / "tests" / "fixtures" / "kitti" / "2011_10_03_drive_0027_cut"
RATE = 50.0


def run_yaml(text: str):
    reg = Registry.load()
    graph = parse_graph(textwrap.dedent(text), reg, "<test>", str(ROOT))
    return run_graph(graph, reg)


def sim_graph(window: tuple[float, float], check: str, duration: float = 120.0) -> str:
    return f"""
    name: motion
    chunk: 1 s
    nodes:
      sim: {{plugin: sim_vehicle, params: {{preset: test1, seed: 3, duration: {duration}}}}}
      gyro_cal:
        plugin: gyro_bias
        inputs: {{gyro: sim.gyro, accel: sim.accel, gps: sim.gps}}
        params: {{mode: given, window_start: {window[0]}, window_end: {window[1]}, motion_check: {check}}}
    """


def test_a_window_with_a_turn_stops_the_run_naming_node_window_and_rate():
    # test 1: standing until 55 s, then driving; a 90 deg right turn at 95 to 103 s
    with pytest.raises(FusionkitError) as err:
        run_yaml(sim_graph((55.0, 105.0), "error"))
    msg = str(err.value)
    assert "node 'gyro_cal' (gyro_bias)" in msg and "[55, 105) s is not a standstill" in msg
    assert "gyro std" in msg and "deg/s on axis z" in msg and "GPS speed up to" in msg
    assert "motion_check: warn" in msg and "mode 'detect'" in msg  # says what to do
    # the measured yaw std is that of the true rate (independent: the simulator's truth over the window)
    from fusionkit.sim import trajectory as tr

    t = np.arange(int(55 * RATE), int(105 * RATE)) / RATE
    truth = tr.evaluate(tr.preset_route("test1"), t)
    std_z = math.degrees(np.std(truth.body_rate[:, 2], ddof=1))
    got = float(msg.split("gyro std ")[1].split(" deg/s")[0])
    assert got == pytest.approx(std_z, rel=0.05)


def test_warn_mode_keeps_the_estimate_and_says_so():
    summary = run_yaml(sim_graph((55.0, 105.0), "warn"))
    assert summary.counters["gyro_cal"]["window_motion"] == 1
    (warning,) = summary.warnings["gyro_cal"]
    assert "[55, 105) s is not a standstill" in warning and "the estimate is kept" in warning
    assert summary.fitted["gyro_cal"]["window_motion"]["moving"] is True


def test_a_true_standstill_passes():
    summary = run_yaml(sim_graph((0.0, 55.0), "error", duration=60.0))
    assert not summary.warnings.get("gyro_cal")
    assert summary.fitted["gyro_cal"]["window_motion"]["moving"] is False


def test_kitti_fixture_turn_is_refused():
    text = f"""
    name: kitti_motion
    chunk: 1 s
    nodes:
      car: {{plugin: kitti_oxts, params: {{path: {KITTI_FIXTURE}, inject_errors: true, seed: 1}}}}
      gyro_cal:
        plugin: gyro_bias
        inputs: {{gyro: car.gyro, accel: car.accel, gps: car.gps}}
        params: {{mode: given, window_start: 0 s, window_end: 8 s}}
    """
    with pytest.raises(FusionkitError, match=r"\[0, 8\) s is not a standstill: gyro std .* on axis z"):
        run_yaml(text)


def _still(t0, t1, bias=(0.02, -0.03, 0.01), seed=0):
    t = np.arange(round(t0 * RATE), round(t1 * RATE)) / RATE
    rng = np.random.default_rng(seed)
    w = np.asarray(bias) + 0.004 * rng.standard_normal((len(t), 3))
    f = np.array([0.0, 0.0, -9.81]) + 0.01 * rng.standard_normal((len(t), 3))
    return t, w, f


def test_steady_turn_is_caught_by_the_mean_rate():
    # a constant 0.3 rad/s turn, no spread in gyro or accelerometer: only the mean gives it away
    t, w, f = _still(0.0, 20.0, bias=(0.0, 0.0, 0.3))
    node = make(GyroBias, mode="given", window_start=0.0, window_end=10.0)
    with pytest.raises(CalibrationError, match=r"mean rate 17.19 deg/s on axis z \(max_bias = 11.46 deg/s\)"):
        run(node, {"gyro": chunk(GYRO, t, w), "accel": chunk(ACCEL, t, f)}, 0.0, 20.0, 1.0)


def test_gps_speed_in_the_window_is_motion():
    t, w, f = _still(0.0, 20.0)
    tg = np.arange(0.0, 20.0, 1.0)
    gps = Chunk.from_columns(
        GPS,
        tg,
        {
            "course": 0 * tg,
            "speed": np.where(tg < 4, 0.0, 6.0),
            "vn": 0 * tg,
            "ve": 0 * tg,
            "vd": 0 * tg,
            "valid": np.ones_like(tg),
        },
    )
    node = make(GyroBias, mode="given", window_start=0.0, window_end=10.0, motion_check="warn")
    out = run(node, {"gyro": chunk(GYRO, t, w), "accel": chunk(ACCEL, t, f), "gps": gps}, 0.0, 20.0, 1.0)
    assert node.ctx.counters["window_motion"] == 1
    assert "GPS speed up to 6.00 m/s (max_speed = 0.5 m/s)" in node.ctx.warnings[0]
    assert node.state_metadata()["window_motion"]["moving"] is True
    # warn keeps the estimate: the window's mean
    np.testing.assert_allclose(out["bias"].values[-1, :3], w[t < 10.0].mean(axis=0), rtol=1e-10)


def test_run_ending_inside_the_window_is_checked_too():
    t, w, _ = _still(0.0, 6.0)
    w[t > 3.0, 2] += 0.2 * np.sin(2.0 * t[t > 3.0])  # starts turning at 3 s
    node = make(GyroBias, mode="given", window_start=0.0, window_end=20.0)
    with pytest.raises(CalibrationError, match=r"\[0, 20\) s is not a standstill"):
        run(node, {"gyro": chunk(GYRO, t, w)}, 0.0, 6.0)


def test_still_window_passes_and_off_skips():
    t, w, f = _still(0.0, 20.0)
    node = make(GyroBias, mode="given", window_start=0.0, window_end=10.0)
    run(node, {"gyro": chunk(GYRO, t, w), "accel": chunk(ACCEL, t, f)}, 0.0, 20.0, 1.0)
    m = node.state_metadata()["window_motion"]
    assert m["moving"] is False and not node.ctx.warnings
    assert max(m["gyro_std_rad_s"]) == pytest.approx(0.004, rel=0.1)  # the white noise put in
    t2, w2, _ = _still(0.0, 20.0, bias=(0.0, 0.0, 0.3))
    off = make(GyroBias, mode="given", window_start=0.0, window_end=10.0, motion_check="off")
    run(off, {"gyro": chunk(GYRO, t2, w2)}, 0.0, 20.0, 1.0)
    assert "window_motion" not in off.state_metadata() and not off.ctx.warnings


def test_simulated_drive_without_standstill_is_refused():
    # sim_vehicle's moving_start: moving from the first sample, a 105 deg turn in the first 13 s (as KITTI)
    text = """
    name: moving
    chunk: 1 s
    nodes:
      sim: {plugin: sim_vehicle, params: {preset: moving_start, seed: 2, duration: 30}}
      gyro_cal:
        plugin: gyro_bias
        inputs: {gyro: sim.gyro, accel: sim.accel, gps: sim.gps}
        params: {mode: given, window_start: 0 s, window_end: 20 s}
    """
    with pytest.raises(FusionkitError) as err:
        run_yaml(text)
    msg = str(err.value)
    assert "[0, 20) s is not a standstill" in msg and "on axis z" in msg and "GPS speed up to" in msg
