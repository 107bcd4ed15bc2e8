"""BROAD's disturbance kinds on the simulated handheld IMU: the scenarios, and the errors a filter makes.

Shared by tests/sim/test_handheld_recovery.py and by the measurement that set its bounds (VQF through the
peers plugin, seeds 1 to 5: ``python -m tests.sim.handheld_scenarios``). Times refer to the preset
``all_attitudes`` (:mod:`fusionkit.sim.handheld`): the tour through every attitude runs 10 to 73 s, the
walk north past the stationary magnets 73 to 93 s, the swings about the vertical 97 to 201 s.
"""

from __future__ import annotations

import sys

import numpy as np
import yaml

from fusionkit.evaluate import broad_angles
from fusionkit.graph import parse_graph
from fusionkit.plugins import Registry
from fusionkit.records import Chunk
from fusionkit.runtime import run_graph

_MAGNET = {
    "attached_moment": [0.02, 0.01, -0.01],
    "attached_offset": [0.05, 0.0, 0.0],  # 34 uT at the IMU
    "attached_soft_iron": [0.1, 0, 0, 0, 0.05, 0, 0, 0, -0.05],
}
SCENARIOS: dict[str, dict] = {
    # a magnet fixed to the body for 40 s of the tour through every attitude
    "attached_short": {**_MAGNET, "attached_interval": [20.0, 60.0]},
    # ... and for 130 s: longer than a rejection time limit of 60 s (BROAD's 60 s stretch of issue 12)
    "attached_long": {**_MAGNET, "attached_interval": [20.0, 150.0]},
    # two magnets beside the 2 m walk (closest approach 0.27 and 0.30 m: up to 11 uT at the IMU)
    "stationary": {"magnets": [1.0, 0.3, 0.0, 0.0, 0.0, 3.0, 1.5, -0.25, 0.1, 2.0, 0.0, 0.0]},
    # six taps of 25 to 50 m/s^2 and 1 to 3 rad/s while the body turns, then 40 s of vibration
    "taps_vibration": {
        "taps": [30, 30, 2, 31.5, 40, 3, 33, 25, 2, 35, 30, 1, 36.2, 50, 3, 40, 30, 2],
        "vibration": [25, 5, 0.5, 40, 3, 0.3, 60, 2, 0.2],
        "vibration_interval": [100.0, 140.0],
    },
}


def run_scenario(name: str, estimators: tuple[str, ...], seed: int = 1) -> dict[str, dict[str, np.ndarray]]:
    """Run the scenario with each estimator (9D: gyro, accel, mag); per estimator t and the BROAD error
    angles heading and inclination, deg, against the simulator's truth."""
    g = {
        "name": name,
        "chunk": 1.0,
        "nodes": {"imu": {"plugin": "sim_handheld", "params": {"seed": seed, **SCENARIOS[name]}}},
    }
    for e in estimators:
        g["nodes"][e] = {"plugin": e, "inputs": {"gyro": "imu.gyro", "accel": "imu.accel", "mag": "imu.mag"}}
    reg = Registry.load()
    graph = parse_graph(yaml.safe_dump(g), reg, f"<scenario {name}>", ".")
    parts: dict[str, list[Chunk]] = {}
    run_graph(graph, reg, taps=[lambda tp, ch: parts.setdefault(tp, []).append(ch)])
    ref = Chunk.concat(parts["/imu/reference"])
    out = {}
    for e in estimators:
        est = Chunk.concat(parts[f"/{e}/attitude"])
        idx = np.searchsorted(ref.t, est.t)  # the estimates are stamped at the IMU times
        assert np.array_equal(ref.t[idx], est.t)
        a = broad_angles(est.cols("qw", "qx", "qy", "qz"), ref.cols("qw", "qx", "qy", "qz")[idx])
        out[e] = {"t": est.t, "heading": np.degrees(a.heading), "inclination": np.degrees(a.inclination)}
    return out


def worst(err: dict[str, np.ndarray], key: str, start: float, end: float) -> float:
    """The largest error ``key`` (deg) over start <= t < end."""
    sel = (err["t"] >= start) & (err["t"] < end)
    return float(err[key][sel].max())


# the checks of the recovery tests: (scenario, quantity, start s, end s, bound deg)
CHECKS = {
    "attached_short": [("inclination", 20.0, 60.0, 1.5), ("heading", 20.0, 60.0, 10.0), ("heading", 70.0, 211.0, 2.0)],
    "attached_long": [("inclination", 20.0, 150.0, 1.5), ("heading", 180.0, 211.0, 3.0)],
    "stationary": [("inclination", 73.0, 93.0, 1.5), ("heading", 73.0, 93.0, 6.0), ("heading", 103.0, 211.0, 2.5)],
    "taps_vibration": [
        ("inclination", 29.0, 45.0, 1.5),
        ("heading", 29.0, 45.0, 3.0),
        ("inclination", 100.0, 140.0, 1.5),
        ("heading", 100.0, 211.0, 2.5),
    ],
}


if __name__ == "__main__":  # the measurement behind the bounds
    ests = tuple(sys.argv[1].split(",")) if len(sys.argv) > 1 else ("vqf", "mekf")
    for name, checks in CHECKS.items():
        for seed in range(1, 6):
            res = run_scenario(name, ests, seed)
            cells = [
                f"{e} "
                + " ".join(f"{q[:4]}[{a:g},{b:g})={worst(res[e], q, a, b):.2f}/{lim:g}" for q, a, b, lim in checks)
                for e in ests
            ]
            print(f"{name} seed {seed}: " + " | ".join(cells), flush=True)
