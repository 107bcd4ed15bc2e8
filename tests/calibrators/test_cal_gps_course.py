"""gps_course: valid only with a fix above min_speed, wrapped, counted; outages warned once."""

import numpy as np

from fusionkit.calibrators.gps_course import GpsCourse, course_to_heading
from fusionkit.records import GPS

from ._cal_helpers import assert_same_outputs, chunk, make, run


def gps(t, course, speed, valid):
    t = np.asarray(t, float)
    course, speed = np.asarray(course, float), np.asarray(speed, float)
    return chunk(
        GPS,
        t,
        np.column_stack(
            [course, speed, speed * np.cos(course), speed * np.sin(course), 0 * t, np.asarray(valid, float)]
        ),
    )


def test_course_to_heading_wraps_and_falls_back_to_velocity():
    h = course_to_heading(
        np.array([0.0, np.pi, 1.5 * np.pi, 2 * np.pi - 1e-3, np.nan]),
        np.array([1, 1, 1, 1, -1.0]),
        np.array([0, 0, 0, 0, -1.0]),
    )
    np.testing.assert_allclose(h, [0.0, np.pi, -0.5 * np.pi, -1e-3, -0.75 * np.pi], atol=1e-12)


def test_valid_only_with_fix_and_speed():
    t = np.arange(8.0)
    course = np.radians([10, 200, 350, 90, 180, 270, 45, 5])
    speed = [5.0, 5.0, 1.9, 2.0, 8.0, 8.0, 0.0, 3.0]
    valid = [1, 1, 1, 1, 0, 1, 1, 1]
    node = make(GpsCourse)
    out = run(node, {"gps": gps(t, course, speed, valid)}, 0.0, 8.0)["heading"]
    np.testing.assert_array_equal(out.col("valid"), [1, 1, 0, 1, 0, 1, 0, 1])
    np.testing.assert_allclose(out.col("heading"), np.radians([10, -160, -10, 90, 180, -90, 45, 5]), atol=1e-12)
    assert np.all(out.col("source") == 1)
    assert node.ctx.counters["invalid_fix"] == 1 and node.ctx.counters["below_min_speed"] == 2


def test_outage_is_warned_once_and_independent_of_windows():
    t = np.concatenate([np.arange(0.0, 10.0), np.arange(20.0, 25.0)])
    g = {"gps": gps(t, np.full(len(t), 1.0), np.full(len(t), 5.0), np.ones(len(t)))}
    a, b = make(GpsCourse), make(GpsCourse)
    out_a, out_b = run(a, g, 0.0, 25.0), run(b, g, 0.0, 25.0, 0.37)
    assert_same_outputs(out_a, out_b)
    assert a.ctx.counters["outages"] == 1 and b.ctx.counters["outages"] == 1
    assert a.ctx.warnings == b.ctx.warnings
    assert "t=12.000 s" in a.ctx.warnings[0] and "since t=9.000 s" in a.ctx.warnings[0]


def test_open_outage_at_the_end_is_warned():
    node = make(GpsCourse, outage=2.0)
    run(node, {"gps": gps([0.0, 1.0], [0.0, 0.0], [5.0, 5.0], [1, 1])}, 0.0, 10.0, 1.0)
    assert node.ctx.counters["outages"] == 1
