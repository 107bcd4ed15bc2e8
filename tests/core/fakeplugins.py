"""Plugins used only by the core tests: a deterministic multi-rate source and two processors."""

from __future__ import annotations

import numpy as np

from fusionkit import hookimpl
from fusionkit.math.rotations import euler_to_quat, quat_rotate, quat_conj, quat_to_euler
from fusionkit.node import Calibrator, Param, Port, Source
from fusionkit.records import ACCEL, ATTITUDE, GYRO, MAG, HEADING, Chunk
from fusionkit.sanitize import POLICIES, sanitize


class SpinSource(Source):
    """A body turning at a constant yaw rate, level: gyro and accel at `rate`, mag at 37 Hz, a reference."""

    name = "spin"
    summary = "test source"
    params = (
        Param("duration", "float", 10.0, unit="s", minimum=0.1),
        Param("rate", "float", 100.0, unit="Hz", minimum=1.0),
        Param("yaw_rate", "float", 0.2, unit="rad/s"),
        Param("policy", "str", "drop", choices=POLICIES),
        Param("nan_every", "int", 0, minimum=0, doc="make every k-th gyro sample NaN"),
        Param("backward_at", "float", -1.0, unit="s", doc="repeat a timestamp at this time"),
        Param(
            "swap_accel_at",
            "float",
            -1.0,
            unit="s",
            doc="swap two accel timestamps at this time (the accel stream is not sanitised: out of order)",
        ),
    )
    outputs = (
        Port("gyro", "gyro"),
        Port("accel", "accel"),
        Port("mag", "mag"),
        Port("heading", "heading"),
        Port("reference", "attitude"),
    )

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        p = self.p
        t = np.arange(0.0, p["duration"], 1.0 / p["rate"])
        psi = p["yaw_rate"] * t
        gyro = np.column_stack([np.zeros_like(t), np.zeros_like(t), np.full_like(t, p["yaw_rate"])])
        rng = np.random.default_rng(3)
        gyro = gyro + 1e-3 * rng.standard_normal(gyro.shape)
        if p["nan_every"]:
            gyro[:: p["nan_every"]] = np.nan
        tg = t.copy()
        if p["backward_at"] >= 0:
            k = int(np.searchsorted(t, p["backward_at"]))
            tg[k] = tg[k - 1]
        # 9.81, not STANDARD_GRAVITY: the committed first-format log (tests/fixtures/logs) was written by this
        # source, and `fusionkit rerun` of it must reproduce it exactly
        accel = np.tile([0.0, 0.0, -9.81], (len(t), 1)) + 1e-2 * rng.standard_normal((len(t), 3))
        ta = t.copy()
        if p["swap_accel_at"] >= 0:
            k = int(np.searchsorted(t, p["swap_accel_at"]))
            ta[k], ta[k + 1] = t[k + 1], t[k]
        tm = np.arange(0.0, p["duration"], 1.0 / 37.0)
        q_m = euler_to_quat(0 * tm, 0 * tm, p["yaw_rate"] * tm)
        mag = quat_rotate(quat_conj(q_m), np.array([20.0, 0.0, 40.0]))
        q = euler_to_quat(0 * t, 0 * t, psi)
        self._streams = {
            "gyro": sanitize(Chunk(GYRO, tg, gyro), p["policy"], ctx, "gyro"),
            "accel": Chunk(ACCEL, ta, accel),
            "mag": Chunk(MAG, tm, mag),
            "heading": Chunk(
                HEADING,
                t[::10],
                np.column_stack([quat_to_euler(q[::10])[:, 2], np.ones(len(t[::10])), np.full(len(t[::10]), 2.0)]),
            ),
            "reference": Chunk(ATTITUDE, t, np.column_stack([quat_to_euler(q), q])),
        }
        self._pos = dict.fromkeys(self._streams, 0)

    def start_time(self):
        return 0.0

    def end_time(self):
        return self.p["duration"]

    def read(self, t_end):
        out = {}
        for k, ch in self._streams.items():
            j = int(np.searchsorted(ch.t, t_end))
            out[k] = ch.slice(self._pos[k], j)
            self._pos[k] = j
        return out

    @property
    def exhausted(self):
        return all(self._pos[k] >= len(c) for k, c in self._streams.items())


class Scale(Calibrator):
    """Multiplies a gyro stream by a factor; fails on purpose after `fail_after` seconds."""

    name = "scale"
    summary = "test calibrator"
    params = (
        Param("factor", "float", 1.0, minimum=-10, maximum=10),
        Param("fail_after", "float", -1.0, unit="s"),
        Param("emit_late", "bool", False),
    )
    inputs = (Port("gyro", "gyro"),)
    outputs = (Port("gyro", "gyro"),)

    def process(self, inputs, t_end):
        ch = inputs["gyro"]
        if 0 <= self.p["fail_after"] < t_end:
            raise RuntimeError("deliberate failure")
        if self.p["emit_late"] and len(ch):
            return {"gyro": Chunk(GYRO, ch.t - 5.0, ch.values)}
        return {"gyro": Chunk(GYRO, ch.t, ch.values * self.p["factor"])}


class FinalMean(Calibrator):
    """Emits nothing while the run goes; finish() returns one record, the mean of every gyro record it
    took, stamped at the last one's time (the contract's "final records", stamped in the last window)."""

    name = "finalmean"
    summary = "test calibrator with final records"
    inputs = (Port("gyro", "gyro"),)
    outputs = (Port("gyro", "gyro"),)

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.seen: list[Chunk] = []
        self.calls: list[str] = []

    def process(self, inputs, t_end):
        self.calls.append("process")
        if len(inputs["gyro"]):
            self.seen.append(inputs["gyro"])
        return {}

    def finish(self):
        self.calls.append("finish")
        if not self.seen:
            return {}
        ch = Chunk.concat(self.seen)
        return {"gyro": Chunk(GYRO, ch.t[-1:], ch.values.mean(axis=0, keepdims=True))}


@hookimpl
def fusionkit_sources():
    return [SpinSource]


@hookimpl
def fusionkit_calibrators():
    return [Scale, FinalMean]
