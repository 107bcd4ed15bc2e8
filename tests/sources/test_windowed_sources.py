"""KITTI OXTS and ROS 2 bags read in blocks give, bit for bit, what the whole reading gives, whatever the window.

Windows of 1 s, 7.3 s and one window for the whole recording; blocks small enough that the fixtures take
many of them (the whole reading is one block, as every recording of these sources was read before).
"""

import numpy as np
import pytest

from fusionkit.sources.kitti import KittiOxtsSource

from .test_windowed import SKIP_COUNTERS

WINDOWS = (1.0, 7.3, 1e9)
DRIVE = "kitti/2011_10_03_drive_0027_cut"   # 80 samples


def same(a, b):
    assert set(a) == set(b)
    for port in a:
        np.testing.assert_array_equal(a[port].t, b[port].t, err_msg=port)
        np.testing.assert_array_equal(a[port].values, b[port].values, err_msg=port)


def counters(src):
    return {k: v for k, v in src.ctx.counters.items() if not k.endswith(SKIP_COUNTERS)}


@pytest.mark.parametrize("params", [{}, {"inject_errors": True, "seed": 3, "gps_rate": 2.0},
                                    {"inject_errors": True, "gyro_bias_instability": 0.0}])
@pytest.mark.parametrize("rows", [16, 7])
def test_kitti_blocks_equal_whole(make_node, drain, fixtures_dir, params, rows):
    path = str(fixtures_dir / DRIVE)
    whole_src = make_node(KittiOxtsSource, path=path, **params)
    assert not whole_src._windowed
    whole = {p.name: whole_src.stream(p.name) for p in whole_src.outputs}
    for window in WINDOWS:
        src = make_node(KittiOxtsSource, path=path, block_rows=rows, **params)
        assert src._windowed and src.end_time() == whole_src.end_time()
        same(whole, drain(src, window))
        assert src.injected == whole_src.injected and counters(src) == counters(whole_src)
