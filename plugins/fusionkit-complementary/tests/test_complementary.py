"""The complementary filter, found through its entry point, tracks roll and pitch on the simulated drive."""

import pytest

from fusionkit.evaluate import evaluate_streams
from fusionkit.graph import parse_graph
from fusionkit.log import read_streams
from fusionkit.plugins import Registry
from fusionkit.runtime import run_graph

GRAPH = """\
nodes:
  sim: {plugin: sim_vehicle, params: {preset: test1, duration: 150 s, seed: 2}}
  gb: {plugin: gyro_bias, inputs: {gyro: sim.gyro, accel: sim.accel}, params: {window_start: 0, window_end: 50}}
  course: {plugin: gps_course, inputs: {gps: sim.gps}}
  comp: {plugin: complementary, inputs: {gyro: gb.gyro, accel: sim.accel, heading: course.heading}}
"""


@pytest.mark.slow
def test_tracks_the_simulated_drive(tmp_path):
    reg = Registry.load()
    assert reg.get("complementary").distribution == "fusionkit-complementary"
    out = tmp_path / "run.mcap"
    run_graph(parse_graph(GRAPH, reg), reg, out)
    result = evaluate_streams(read_streams(out), windows=["60:"])
    (stats,) = result.stats
    assert stats.estimator == "comp"
    assert stats.angle("roll").rmse_deg < 3.0 and stats.angle("pitch").rmse_deg < 3.0
    assert stats.angle("heading").rmse_deg < 5.0
