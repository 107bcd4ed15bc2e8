"""Gyro bias from a stationary period: given as a time window, or detected from sensor statistics.

The true rate is ``omega = omega_measured - bias`` (doc section 1: the paper's delta_w is minus the bias).
While the stationary samples come in, the bias is the running mean so far, so corrected output starts at
once and improves; when the stationary period ends it is frozen. Its 1-sigma uncertainty is the
standard error of the mean, ``std / sqrt(n)`` per axis (sample std, ddof = 1): right for white rate
noise, optimistic when the noise is coloured (bias instability, vibration). Before any estimate exists
the bias is 0 and its uncertainty +inf ("unknown"), and the gyro passes through unchanged.

Detection (mode "detect"): a gyro sample at time t is stationary when, over the moving window
(t - detect_window, t], the per-axis standard deviation of the gyro is at most ``gyro_std_max`` and, if
the accelerometer is connected, that of the accelerometer (samples at or before t) is at most
``accel_std_max``, and, if GPS is connected, the latest valid GPS speed (at most 2 s old) is at most
``max_speed``; the first ``detect_window`` seconds of a run are never stationary. A detected
standstill seeds its mean with the gyro samples of the window that detected it.

Motion check (mode "given"): a window that is not a standstill would take the motion for bias (a car
turning 90 deg in a 20 s window adds 4.5 deg/s to the yaw "bias"). When the window closes (or the run
ends inside it), its statistics are checked: the per-axis standard deviation of the gyro samples against
``gyro_std_max``, the largest per-axis mean against ``max_bias`` (a mean rate no turn-on bias reaches:
a steady turn that the spread misses), the accelerometer's per-axis standard deviation (if connected)
against ``accel_std_max``, and the largest valid GPS speed in the window (if connected) against
``max_speed``. ``motion_check`` says what a failed check does: "error" (default) stops the run with a
:class:`CalibrationError` naming the node, the window and the measured rates; "warn" keeps the estimate
and warns with the same figures (counter ``window_motion``); "off" skips the check. What the
check measured is kept in the node's fitted state (``window_motion``).

Variance alone cannot tell a standstill from steady motion (constant speed, constant turn rate on a
smooth road: a simulated urban drive gave 35 "standstills" and a 3.6 deg/s RMS error in the yaw bias
when every one was trusted). Two guards: a later standstill whose mean differs from the current
estimate by more than ``max_bias_change`` on any axis (a steady turn, not a bias drift) is ignored
(counter ``standstills_rejected``), and the optional GPS speed gate. Prefer "given" for a known
standstill.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..node import Calibrator, NodeContext, Param, Port
from ..records import GYRO, GYRO_BIAS, Chunk, merge_order
from ._common import CalibrationError, resolve_path, who
from ._persist import load_calibration, save_calibration

_SAVED_UNITS = {"bias": "rad/s", "sigma": "rad/s", "n": ""}
_GPS_MAX_AGE = 2.0  # s: an older GPS speed does not gate the detector


@dataclass
class RunningMean:
    """Welford running mean and variance of 3-vectors (rad/s); numerically stable over long windows."""

    n: int = 0
    mean: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    m2: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])

    def add(self, v: list[float]) -> None:
        self.n += 1
        for i in range(3):
            d = v[i] - self.mean[i]
            self.mean[i] += d / self.n
            self.m2[i] += d * (v[i] - self.mean[i])

    def sigma(self) -> list[float]:
        """Standard error of the mean, std / sqrt(n), per axis; +inf with fewer than 2 samples."""
        if self.n < 2:
            return [math.inf] * 3
        return [math.sqrt(max(m, 0.0) / (self.n - 1) / self.n) for m in self.m2]


def bias_from_samples(w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bias (rad/s, mean of stationary samples (n, 3)) and its 1-sigma uncertainty std/sqrt(n)."""
    w = np.asarray(w, float)
    n = w.shape[0]
    if n < 2:
        return (w.mean(axis=0) if n else np.zeros(3)), np.full(3, np.inf)
    return w.mean(axis=0), w.std(axis=0, ddof=1) / math.sqrt(n)


@dataclass
class MovingStats:
    """Per-axis variance of the samples with t > t_now - length, O(1) per sample.

    Sums are kept relative to a reference (the first sample) to avoid cancellation, and recomputed from
    the buffer every ``refresh`` pushes so rounding cannot drift over long runs. Everything depends only
    on the sample sequence, never on how it was chunked.
    """

    length: float
    refresh: int = 4096
    buf: deque = field(default_factory=deque)
    ref: list[float] | None = None
    s1: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    s2: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    pushes: int = 0

    def push(self, t: float, v: list[float]) -> None:
        if self.ref is None:
            self.ref = list(v)
        d = [v[i] - self.ref[i] for i in range(3)]
        self.buf.append((t, d))
        for i in range(3):
            self.s1[i] += d[i]
            self.s2[i] += d[i] * d[i]
        self.pushes += 1
        self.prune(t)
        if self.pushes % self.refresh == 0:
            self.s1 = [sum(e[1][i] for e in self.buf) for i in range(3)]
            self.s2 = [sum(e[1][i] ** 2 for e in self.buf) for i in range(3)]

    def prune(self, t_now: float) -> None:
        while self.buf and self.buf[0][0] <= t_now - self.length:
            _, d = self.buf.popleft()
            for i in range(3):
                self.s1[i] -= d[i]
                self.s2[i] -= d[i] * d[i]

    def max_std(self) -> float:
        """The largest per-axis sample standard deviation in the window; +inf with fewer than 3 samples."""
        n = len(self.buf)
        if n < 3:
            return math.inf
        return math.sqrt(max(max((self.s2[i] - self.s1[i] ** 2 / n) / (n - 1) for i in range(3)), 0.0))

    def mean(self) -> list[float]:
        """The window's per-axis mean (NaN when empty)."""
        n = len(self.buf)
        if n == 0 or self.ref is None:
            return [math.nan] * 3
        return [self.ref[i] + self.s1[i] / n for i in range(3)]

    def samples(self) -> list[list[float]]:
        """The window's samples (absolute values)."""
        assert self.ref is not None
        return [[d[i] + self.ref[i] for i in range(3)] for _, d in self.buf]


def _differs(a: list[float], b: list[float], limit: float) -> bool:
    return max(abs(x - y) for x, y in zip(a, b)) > limit


@dataclass
class _State:
    estimate: list[float] | None = None  # rad/s
    sigma: list[float] | None = None  # rad/s
    n: int = 0
    origin: str = ""  # "window", "standstill", "file"
    acc: RunningMean | None = None  # the estimate being accumulated
    adopted: bool = False  # acc feeds the output estimate
    frozen: bool = False  # given mode: the window has closed
    in_still: bool = False
    rejected: bool = False  # this standstill was taken for steady motion
    previous: tuple | None = None  # (estimate, sigma, n, origin) before this standstill was adopted
    still_start: float = math.nan
    t_first: float = math.nan
    dirty: bool = False  # changed since last saved
    gyro_stats: MovingStats | None = None
    accel_stats: MovingStats | None = None
    gps_t: float = -math.inf  # latest valid GPS record: time (s) and speed (m/s)
    gps_speed: float = math.nan
    window_accel: RunningMean | None = None  # given mode: accelerometer samples inside the window
    window_gps_max: float = -math.inf  # given mode: largest valid GPS speed inside the window, m/s
    checked: bool = False  # given mode: the motion check has run
    motion: dict | None = None  # what the motion check measured


class GyroBias(Calibrator):
    """Estimates and removes the gyro bias. Outputs ``gyro`` (measured - bias) and ``bias`` (GYRO_BIAS,
    one record per gyro sample). Counters: ``nonfinite_gyro``, ``standstills``."""

    name = "gyro_bias"
    summary = "gyro bias from a given or detected stationary period (running mean, then frozen)"
    params = (
        Param(
            "mode",
            "str",
            "given",
            choices=("given", "detect"),
            doc="'given': the stationary window is [window_start, window_end); 'detect': from statistics",
        ),
        Param("window_start", "float", 0.0, unit="s", doc="start of the stationary window (mode 'given')"),
        Param("window_end", "float", 10.0, unit="s", doc="end of the stationary window (mode 'given')"),
        Param("detect_window", "float", 1.0, unit="s", minimum=1e-3, doc="moving window of the detector"),
        Param(
            "gyro_std_max",
            "float",
            0.01,
            unit="rad/s",
            minimum=0.0,
            doc="stationary when every gyro axis' std over the moving window is at most this",
        ),
        Param(
            "accel_std_max",
            "float",
            0.1,
            unit="m/s^2",
            minimum=0.0,
            doc="and every accelerometer axis' std (if connected) is at most this",
        ),
        Param(
            "reestimate", "bool", False, doc="mode 'detect': re-estimate at every later standstill lasting min_still"
        ),
        Param(
            "min_still",
            "float",
            2.0,
            unit="s",
            minimum=0.0,
            doc="a later standstill replaces the estimate once it has lasted this long",
        ),
        Param(
            "max_bias_change",
            "float",
            0.002,
            unit="rad/s",
            minimum=0.0,
            doc="a later standstill differing from the estimate by more (any axis) is steady motion: ignored",
        ),
        Param(
            "max_speed",
            "float",
            0.5,
            unit="m/s",
            minimum=0.0,
            doc="with GPS connected: stationary only when the latest valid GPS speed is at most this",
        ),
        Param(
            "motion_check",
            "str",
            "error",
            choices=("error", "warn", "off"),
            doc="mode 'given': when the window shows motion (gyro or accelerometer spread, mean rate, GPS "
            "speed): stop with an error, warn and keep the estimate, or do not check",
        ),
        Param(
            "max_bias",
            "float",
            0.2,
            unit="rad/s",
            minimum=0.0,
            doc="mode 'given': a window mean rate above this on any axis is motion, not bias "
            "(0.2 rad/s = 11.5 deg/s, above 3 sigma of a 3 deg/s MEMS turn-on bias)",
        ),
        Param("save", "path", None, nullable=True, io="write", doc="write the estimate here (JSON) when it is frozen"),
        Param(
            "load",
            "path",
            None,
            nullable=True,
            io="read",
            doc="use the estimate of this file from the first sample (no window is needed)",
        ),
    )
    inputs = (
        Port("gyro", ("gyro",), doc="measured angular rate"),
        Port("accel", ("accel",), required=False, doc="specific force, for standstill detection"),
        Port("gps", ("gps",), required=False, doc="GPS speed, for standstill detection"),
    )
    outputs = (
        Port("gyro", ("gyro",), doc="rate corrected: measured - bias"),
        Port("bias", ("gyro_bias",), doc="bias estimate and its 1-sigma uncertainty"),
    )

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        p = self.p
        if p["mode"] == "given" and not p["window_end"] > p["window_start"]:
            raise CalibrationError(
                f"{who(self)}: window_end={p['window_end']:g} s must be after window_start={p['window_start']:g} s"
            )
        self.state = _State(gyro_stats=MovingStats(p["detect_window"]), accel_stats=MovingStats(p["detect_window"]))
        path = resolve_path(self, p["load"])
        if path is not None:
            v = load_calibration(path, self.name, ctx.name, _SAVED_UNITS)
            bias, sigma = np.asarray(v["bias"], float), np.asarray(v["sigma"], float)
            if bias.shape != (3,) or sigma.shape != (3,) or not np.all(np.isfinite(bias)):
                raise CalibrationError(
                    f"{who(self)}: {path!r} must hold a finite 3-vector 'bias' and a "
                    f"3-vector 'sigma', got {v['bias']!r}, {v['sigma']!r}"
                )
            s = self.state
            s.estimate, s.sigma, s.n, s.origin, s.frozen = bias.tolist(), sigma.tolist(), int(v["n"]), "file", True

    # -- the estimate ------------------------------------------------------------------------------------

    def _adopt(self) -> None:
        s = self.state
        assert s.acc is not None
        s.estimate, s.sigma, s.n = list(s.acc.mean), s.acc.sigma(), s.acc.n
        s.dirty = True

    def _freeze(self) -> None:
        if self.state.dirty:
            self._save()

    def _save(self) -> None:
        s = self.state
        path = resolve_path(self, self.p["save"])
        if path is None or s.estimate is None:
            return
        save_calibration(
            path,
            self.name,
            self.ctx.name,
            {"bias": (s.estimate, "rad/s"), "sigma": (s.sigma, "rad/s"), "n": (s.n, "")},
            info={"origin": s.origin, "sigma_is": "std/sqrt(n), ddof=1"},
        )
        s.dirty = False

    def _in_window(self, t: float) -> bool:
        return self.p["window_start"] <= t < self.p["window_end"]

    def _check_motion(self) -> None:
        """The motion check of the closed window (module docstring): raise, warn, or record only."""
        s, p = self.state, self.p
        if s.checked or p["mode"] != "given" or s.origin != "window" or s.acc is None:
            return
        s.checked = True
        if p["motion_check"] == "off":
            return
        acc = s.acc
        g_std = [math.sqrt(max(m, 0.0) / (acc.n - 1)) if acc.n > 1 else 0.0 for m in acc.m2]
        found = []
        k = max(range(3), key=lambda i: g_std[i])
        if g_std[k] > p["gyro_std_max"]:
            found.append(
                f"gyro std {math.degrees(g_std[k]):.2f} deg/s on axis {'xyz'[k]} (gyro_std_max = "
                f"{math.degrees(p['gyro_std_max']):.2f} deg/s)"
            )
        k = max(range(3), key=lambda i: abs(acc.mean[i]))
        if abs(acc.mean[k]) > p["max_bias"]:
            found.append(
                f"mean rate {math.degrees(acc.mean[k]):.2f} deg/s on axis {'xyz'[k]} (max_bias = "
                f"{math.degrees(p['max_bias']):.2f} deg/s)"
            )
        a = s.window_accel
        a_std = [math.sqrt(max(m, 0.0) / (a.n - 1)) for m in a.m2] if a is not None and a.n > 1 else None
        if a_std is not None:
            k = max(range(3), key=lambda i: a_std[i])
            if a_std[k] > p["accel_std_max"]:
                found.append(
                    f"accelerometer std {a_std[k]:.3g} m/s^2 on axis {'xyz'[k]} (accel_std_max = "
                    f"{p['accel_std_max']:g} m/s^2)"
                )
        if s.window_gps_max > p["max_speed"]:
            found.append(f"GPS speed up to {s.window_gps_max:.2f} m/s (max_speed = {p['max_speed']:g} m/s)")
        s.motion = {
            "moving": bool(found),
            "gyro_std_rad_s": g_std,
            "gyro_mean_rad_s": list(acc.mean),
            "accel_std_m_s2": a_std,
            "gps_speed_max_m_s": s.window_gps_max if math.isfinite(s.window_gps_max) else None,
        }
        if not found:
            return
        mean = ", ".join(f"{math.degrees(x):.2f}" for x in acc.mean)
        what = (
            f"{who(self)}: the bias window [{p['window_start']:g}, {p['window_end']:g}) s is not a "
            f"standstill: {'; '.join(found)}. Its mean rate ({mean}) deg/s (x, y, z) would be taken for "
            "gyro bias, motion included"
        )
        if p["motion_check"] == "error":
            raise CalibrationError(
                what + ". Give a window in which the sensor stands still (window_start, "
                "window_end), use mode 'detect', or set motion_check: warn to keep "
                "this estimate anyway."
            )
        self.ctx.count("window_motion")
        self.ctx.warn(what + " (motion_check = warn: the estimate is kept)")

    def _given_step(self, t: float, v: list[float], finite: bool) -> None:
        s, p = self.state, self.p
        if s.frozen:
            return
        if t >= p["window_end"]:
            s.frozen = True
            self._check_motion()
            self._freeze()
        elif t >= p["window_start"] and finite:
            if s.acc is None:
                s.acc, s.origin = RunningMean(), "window"
            s.acc.add(v)
            self._adopt()

    def _detect_step(self, t: float, v: list[float], finite: bool, use_accel: bool) -> None:
        s, p = self.state, self.p
        if s.estimate is not None and not p["reestimate"] and not s.in_still:
            return  # frozen for good: nothing left to detect
        assert s.gyro_stats is not None and s.accel_stats is not None
        if math.isnan(s.t_first):
            s.t_first = t
        if finite:
            s.gyro_stats.push(t, v)
        s.accel_stats.prune(t)
        gps_ok = not (t - s.gps_t <= _GPS_MAX_AGE) or s.gps_speed <= p["max_speed"]
        still = (
            finite
            and gps_ok
            and t - s.t_first >= p["detect_window"]
            and s.gyro_stats.max_std() <= p["gyro_std_max"]
            and (not use_accel or s.accel_stats.max_std() <= p["accel_std_max"])
        )
        if still and not s.in_still:
            s.in_still, s.still_start = True, t
            s.acc = RunningMean()
            for w in s.gyro_stats.samples():
                s.acc.add(w)
            s.adopted, s.rejected, s.previous = s.estimate is None, False, None
            self.ctx.count("standstills")
        elif still:
            assert s.acc is not None
            s.acc.add(v)
            if not s.adopted and p["reestimate"] and t - s.still_start >= p["min_still"] and not s.rejected:
                assert s.estimate is not None
                if _differs(s.acc.mean, s.estimate, p["max_bias_change"]):
                    self._reject()
                else:
                    s.adopted, s.previous = True, (s.estimate, s.sigma, s.n, s.origin)
            elif s.adopted and s.previous is not None and _differs(s.acc.mean, s.previous[0], p["max_bias_change"]):
                # the rate crept away (a turn entered slowly): steady motion after all; go back
                s.estimate, s.sigma, s.n, s.origin = s.previous
                s.adopted, s.previous = False, None
                self._reject()
        elif s.in_still and finite:
            s.in_still = False
            if s.adopted:
                self._freeze()
            s.adopted = False
            return
        if s.in_still and s.adopted:
            s.origin = "standstill"
            self._adopt()

    def _reject(self) -> None:
        self.state.rejected = True
        self.ctx.count("standstills_rejected")

    # -- the runtime interface -----------------------------------------------------------------------------

    def process(self, inputs: Mapping[str, Chunk], t_end: float) -> dict[str, Chunk]:
        gyro = inputs.get("gyro") or Chunk.empty(GYRO)
        accel = inputs.get("accel")
        gps = inputs.get("gps")
        use_accel = accel is not None
        n = len(gyro)
        bias = np.zeros((n, 3))
        sigma = np.full((n, 3), np.inf)
        finite = np.all(np.isfinite(gyro.values), axis=1)
        self.ctx.count("nonfinite_gyro", int(n - finite.sum()))
        gv, gt, fin = gyro.values.tolist(), gyro.t.tolist(), finite.tolist()
        detect = self.p["mode"] == "detect"
        given_aids = not detect and not self.state.frozen and (accel is not None or gps is not None)
        if detect or given_aids:
            merged = {k: c for k, c in (("accel", accel), ("gps", gps), ("gyro", gyro)) if c is not None}
            ports, rows = merge_order(merged, ["accel", "gps", "gyro"])  # aids at t before gyro at t: causal
            av = accel.values.tolist() if accel is not None else []
            at = accel.t.tolist() if accel is not None else []
            afin = np.all(np.isfinite(accel.values), axis=1).tolist() if accel is not None else []
            if gps is not None:
                gspeed, gvalid, gt_ = gps.col("speed").tolist(), gps.col("valid").tolist(), gps.t.tolist()
            elif not detect:
                gspeed = gvalid = gt_ = []
        else:
            ports, rows = np.full(n, 2, np.intp), np.arange(n)
        s = self.state
        for port, k in zip(ports.tolist(), rows.tolist()):
            if port == 0:  # accel
                if not detect:
                    if afin[k] and not s.frozen and self._in_window(at[k]):
                        if s.window_accel is None:
                            s.window_accel = RunningMean()
                        s.window_accel.add(av[k])
                elif afin[k] and s.accel_stats is not None:
                    s.accel_stats.push(at[k], av[k])
                continue
            if port == 1:  # gps: remember the latest valid speed
                if gvalid[k] == 1.0 and math.isfinite(gspeed[k]):
                    s.gps_t, s.gps_speed = gt_[k], gspeed[k]
                    if not detect and self._in_window(gt_[k]):
                        s.window_gps_max = max(s.window_gps_max, gspeed[k])
                continue
            if detect:
                self._detect_step(gt[k], gv[k], fin[k], use_accel)
            else:
                self._given_step(gt[k], gv[k], fin[k])
            if s.estimate is not None:
                bias[k] = s.estimate
                sigma[k] = s.sigma
        out = {
            "gyro": Chunk(GYRO, gyro.t.copy(), gyro.values - bias),
            "bias": Chunk(GYRO_BIAS, gyro.t.copy(), np.hstack([bias, sigma])),
        }
        return out

    def finish(self) -> dict[str, Chunk]:
        self._check_motion()  # a run that ended inside the window
        if self.state.estimate is None:
            self.ctx.warn(
                "no gyro bias was estimated: "
                + (
                    f"no gyro sample fell in [{self.p['window_start']:g}, {self.p['window_end']:g}) s"
                    if self.p["mode"] == "given"
                    else "no standstill was detected (raise gyro_std_max or accel_std_max, or use mode 'given')"
                )
            )
        elif self.state.dirty:
            self._save()
        return {}

    def state_metadata(self) -> dict[str, Any]:
        s = self.state
        if s.estimate is None:
            return {"bias_rad_s": None}
        return {
            "bias_rad_s": list(s.estimate),
            "sigma_rad_s": [x if math.isfinite(x) else None for x in s.sigma],
            "n": s.n,
            "origin": s.origin,
            "sigma_is": "std/sqrt(n), ddof=1",
            **({"window_motion": s.motion} if s.motion is not None else {}),
        }
