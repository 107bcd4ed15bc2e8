"""GPS course over ground as a heading aid (paper section 2.2, Eq. 9).

Course over ground equals the heading of body x only when the vehicle moves forward without sideslip,
and it is noise below a few m/s. So a course record becomes a valid heading only when the fix is valid
and the speed is at least ``min_speed``; otherwise the record is passed on flagged invalid, and an
estimator falls back to the magnetometer heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from ..math.rotations import wrap_pi
from ..node import Calibrator, NodeContext, Param, Port
from ..records import HEADING, Chunk

SOURCE_GPS = 1.0


def course_to_heading(course: np.ndarray, vn: np.ndarray, ve: np.ndarray) -> np.ndarray:
    """Heading (rad, (-pi, pi], from north, clockwise) from GPS course (rad, any range).

    Where the course is not finite it is computed from the NED velocity, atan2(ve, vn).
    """
    course = np.asarray(course, float)
    fallback = np.arctan2(np.asarray(ve, float), np.asarray(vn, float))
    return np.asarray(wrap_pi(np.where(np.isfinite(course), course, fallback)), float).reshape(course.shape)


def heading_valid(valid_fix: np.ndarray, speed: np.ndarray, heading: np.ndarray, min_speed: float) -> np.ndarray:
    """1.0 where the fix is valid, the speed (m/s) is at least ``min_speed`` and the heading is finite."""
    ok = (np.asarray(valid_fix) == 1.0) & (np.asarray(speed) >= min_speed) & np.isfinite(heading)
    return ok.astype(float)


@dataclass
class _State:
    last_t: float = -math.inf
    outage_warned: bool = False


class GpsCourse(Calibrator):
    """GPS course -> HEADING (source 1). Counters: ``invalid_fix``, ``below_min_speed``, ``nonfinite``, ``outages``."""

    name = "gps_course"
    summary = "GPS course over ground as a heading aid, valid above a minimum speed"
    params = (
        Param(
            "min_speed",
            "float",
            2.0,
            unit="m/s",
            minimum=0.0,
            doc="course is a valid heading only at or above this ground speed",
        ),
        Param(
            "outage",
            "float",
            3.0,
            unit="s",
            minimum=0.0,
            doc="a gap between GPS records longer than this is warned about as an outage",
        ),
    )
    inputs = (Port("gps", ("gps",), doc="GPS velocity solution"),)
    outputs = (Port("heading", ("heading",), doc="heading from course; valid = 1 only when usable"),)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.state = _State()

    def _check_outage(self, t_next: float) -> None:
        s = self.state
        if math.isfinite(s.last_t) and t_next - s.last_t > self.p["outage"] and not s.outage_warned:
            s.outage_warned = True
            self.ctx.count("outages")
            self.ctx.warn(
                f"GPS outage: no record since t={s.last_t:.3f} s (more than outage="
                f"{self.p['outage']:g} s); heading falls back to other aids",
                s.last_t + self.p["outage"],
            )

    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        gps = inputs.get("gps")
        out: dict[str, Chunk] = {}
        if gps is not None and len(gps):
            t = gps.t
            # gaps: before the first record of the window and between records
            prev = np.concatenate([[self.state.last_t], t[:-1]])
            for k in np.flatnonzero(t - prev > self.p["outage"]):
                self.state.last_t = float(prev[k])
                self._check_outage(float(t[k]))
                self.state.outage_warned = False
            self.state.last_t = float(t[-1])
            self.state.outage_warned = False
            heading = course_to_heading(gps.col("course"), gps.col("vn"), gps.col("ve"))
            fix = gps.col("valid")
            speed = gps.col("speed")
            valid = heading_valid(fix, speed, heading, self.p["min_speed"])
            self.ctx.count("invalid_fix", int(np.sum(fix != 1.0)))
            self.ctx.count("below_min_speed", int(np.sum((fix == 1.0) & ~(speed >= self.p["min_speed"]))))
            self.ctx.count("nonfinite", int(np.sum(~np.isfinite(heading))))
            out["heading"] = Chunk(HEADING, t.copy(), np.column_stack([heading, valid, np.full(len(t), SOURCE_GPS)]))
        # an outage still open at the end of the window (warned once; the next record re-arms it)
        self._check_outage(t_end)
        return out
