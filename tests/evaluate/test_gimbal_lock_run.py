"""End to end: a filter whose attitude is right near pitch 90 deg shows large Euler errors, marked as
gimbal lock, and small rotation-distance errors (issue 12 item 6)."""

import numpy as np
import pytest
import yaml

from fusionkit.evaluate import evaluate_streams, parse_window, result_markdown
from fusionkit.graph import parse_graph
from fusionkit.plugins import Registry
from fusionkit.records import Chunk
from fusionkit.runtime import run_graph


@pytest.mark.slow
def test_handheld_tour_through_pitch_90_is_judged_by_rotation_distance():
    g = {
        "name": "tour",
        "chunk": 1.0,
        "nodes": {
            "imu": {"plugin": "sim_handheld", "params": {"seed": 3, "duration": 50.0}},
            "mekf": {"plugin": "mekf", "inputs": {"gyro": "imu.gyro", "accel": "imu.accel", "mag": "imu.mag"}},
        },
    }
    reg = Registry.load()
    parts: dict[str, list[Chunk]] = {}
    run_graph(
        parse_graph(yaml.safe_dump(g), reg, "<tour>", "."),
        reg,
        taps=[lambda tp, ch: parts.setdefault(tp, []).append(ch)],
    )
    streams = {tp: Chunk.concat(c) for tp, c in parts.items()}
    res = evaluate_streams(streams, g, windows=["0:18", "18:46"])
    level, tour = (res.for_window(parse_window(w))[0] for w in ("0:18", "18:46"))
    # 18 to 46 s: pitch to 88 deg, a half turn about the near-vertical body x, over the top, pitch -90 deg
    assert tour.near_gimbal_lock and not level.near_gimbal_lock
    assert tour.broad.total_rmse_deg < 3.0  # the attitude is right ...
    # ... while Euler errors reach 140 to 180 deg (seeds 1, 3, 7): the split of roll and heading at pitch -90
    assert min(tour.roll.max_abs_deg, tour.heading.max_abs_deg) > 50 * tour.broad.total_rmse_deg
    md = result_markdown(res)
    assert "| roll (gimbal lock) |" in md.split("## Window 18:46 s")[1]
    assert np.isfinite(level.broad.total_rmse_deg) and level.broad.total_rmse_deg < 3.0
