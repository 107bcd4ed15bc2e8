"""The calibrators in a real graph: simulated vehicle -> bias, centripetal, iron, tilt heading, swing, course.

Runs through the YAML graph parser and the runtime (so the param schemas, record types and the window
contract are those a user meets), in two window lengths that must agree bit for bit."""

import numpy as np
import pytest

from fusionkit.math.rotations import wrap_pi

pytest.importorskip("fusionkit.sources.sim_vehicle")

from fusionkit.graph import parse_graph  # noqa: E402
from fusionkit.plugins import Registry  # noqa: E402
from fusionkit.records import Chunk  # noqa: E402
from fusionkit.runtime import run_graph  # noqa: E402

SOFT = np.array([1.04, 0.02, -0.01, 0.02, 0.97, 0.015, -0.01, 0.015, 1.01]).reshape(3, 3)  # the sim's default


def graph_text():
    w = ", ".join(f"{x:.15g}" for x in np.linalg.inv(SOFT).reshape(-1))
    return f"""\
name: calibrators
nodes:
  sim:
    plugin: sim_vehicle
    params: {{preset: test1, duration: 300 s}}
  bias:
    plugin: gyro_bias
    params: {{mode: given, window_start: 0 s, window_end: 50 s}}
    inputs: {{gyro: sim.gyro}}
  course:
    plugin: gps_course
    inputs: {{gps: sim.gps}}
  centri:
    plugin: centripetal
    inputs: {{accel: sim.accel, gyro: bias.gyro, gps: sim.gps}}
  iron:
    plugin: mag_ellipsoid
    params: {{mode: given, hard_iron: [6, -4, 2.5], soft_iron: [{w}]}}
    inputs: {{mag: sim.mag}}
  tilt:
    plugin: tilt_heading
    inputs: {{mag: iron.mag, accel: centri.accel}}
  swing:
    plugin: heading_swing
    params: {{window: 230 s}}
    inputs: {{heading: tilt.heading, gps: sim.gps}}
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    registry = Registry.load()
    tmp = tmp_path_factory.mktemp("pipeline")
    out = {}
    for chunk in (0.37, 7.0):
        g = parse_graph(graph_text(), registry, filename=str(tmp / "g.yaml"), base_dir=str(tmp))
        streams: dict[str, list[Chunk]] = {}
        # a tap instead of the MCAP log keeps the test fast (the logger is tested elsewhere)
        summary = run_graph(
            g,
            registry,
            None,
            chunk_seconds=chunk,
            command=["test"],
            taps=[lambda topic, c: streams.setdefault(topic, []).append(c)],  # noqa: B023 (called in the loop)
        )
        out[chunk] = (summary, {k: Chunk.concat(v) for k, v in streams.items()})
    return out


@pytest.mark.slow
def test_window_length_does_not_matter(runs):
    (_, a), (_, b) = runs[0.37], runs[7.0]
    for topic in (
        "/bias/gyro",
        "/bias/bias",
        "/course/heading",
        "/centri/accel",
        "/iron/mag",
        "/tilt/heading",
        "/swing/heading",
        "/swing/table",
        "/iron/calibration",
    ):
        np.testing.assert_array_equal(a[topic].t, b[topic].t, err_msg=topic)
        np.testing.assert_array_equal(a[topic].values, b[topic].values, err_msg=topic)


def test_figures_on_the_simulated_drive(runs):
    summary, s = runs[0.37]
    assert summary.status == "ok"
    truth = s["/sim/truth_bias"]
    k = np.searchsorted(truth.t, 60.0)
    est = s["/bias/bias"]
    # 50 s of 0.25 deg/s noise gives 0.005 deg/s; the true bias also wanders (0.01 deg/s instability)
    assert np.all(np.abs(np.degrees(est.values[k, :3] - truth.values[k, :3])) < 0.03)
    assert summary.fitted["bias"]["origin"] == "window"
    ref = s["/sim/reference"]

    def heading_rms(topic, t_from):
        h = s[topic]
        sel = (h.t >= t_from) & (h.col("valid") == 1)
        true = np.interp(h.t[sel], ref.t, np.unwrap(ref.col("heading")))
        return np.degrees(np.sqrt(np.mean(wrap_pi(h.col("heading")[sel] - true) ** 2)))

    t_fit = summary.fitted["swing"]["window_s"][1]
    raw, cal = heading_rms("/tilt/heading", t_fit), heading_rms("/swing/heading", t_fit)
    assert cal < 0.5 * raw and cal < 4.0, (raw, cal)
    assert heading_rms("/course/heading", 0.0) < 2.0
    # the centripetal correction takes the turn's lateral acceleration out of the roll from levelling
    for topic, limit in (("/sim/accel", None), ("/centri/accel", 1.0)):
        f = s[topic].values
        roll = np.arctan2(-f[:, 1], -f[:, 2])
        err = np.degrees(wrap_pi(roll - np.interp(s[topic].t, ref.t, ref.col("roll"))))
        if limit is None:
            raw_roll = np.sqrt(np.mean(err**2))
        else:
            assert np.sqrt(np.mean(err**2)) < min(limit, 0.3 * raw_roll)
    assert len(s["/iron/calibration"]) == 1 and len(s["/swing/table"]) == 1
