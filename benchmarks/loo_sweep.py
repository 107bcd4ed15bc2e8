"""Leave-one-trial-out choice of the quaternion filters' parameters, and the out-of-sample figures.

Two pools, one small physical grid each (:data:`GRIDS`):

* ``broad``: the BROAD trials in ../shared/data/broad (handheld IMU, magnetometer) plus the simulated
  experiment of tests/estimators/quaternion_sim.py (a tumbling body through pitch +-90 deg with a 5 s
  magnet, scored after its first 10 s). Score: BROAD's total RMSE (deg) over the movement mask.
* ``kitti``: the nine KITTI drives in ../shared/data/kitti with the Table 1 errors (turn-on gyro bias
  3 deg/s included) and a 1 Hz GPS, seeds :data:`KITTI_SEEDS`; mekf with the ``gps`` input and no
  magnetometer, the raw gyro (no bias window), KITTI's lost-packet rows dropped (a gap: gyro_gap_noise). Score:
  heading RMSE + roll SD + pitch SD (deg) after the
  first 60 s (drives shorter than 60 s are reported, not scored).

Leave one out: for each member, the grid point with the lowest mean score over the *other* members is
chosen, and the member is scored with it (out of sample); the in-sample figure is the best single grid
point on all members. The sweep runs mekf; bplpo with model quaternion is run at each fold's chosen
point. vqf (BROAD, defaults) is measured in the same run. Per-run scores are cached in
``benchmarks/results/loo_<pool>.json`` under a fingerprint of the code (runs of other code are dropped, not
reused; pass --fresh to re-measure anyway); with the cache the
script only writes the tables.

Usage::

    nice -n 10 python3 benchmarks/loo_sweep.py broad [--workers 2]   # writes benchmarks/broad_quaternion.md
    nice -n 10 python3 benchmarks/loo_sweep.py kitti [--workers 2]   # writes the KITTI section of accuracy.md
"""

from __future__ import annotations

import argparse
import datetime as _dt
import functools
import itertools
import json
import math
import platform
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results"
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

_DEG = math.pi / 180.0
KITTI_SEEDS = (1, 2, 3)
SIM_NAME = "sim_tumbling_magnet"

# A few values per parameter, each spanning its physical range (Param docs of _quaternion_common):
GRIDS = {
    "broad": {
        # one value: the unmodelled rate errors of a hand-moved MEMS IMU (Param doc; the white noise of BROAD's
        # IMU is 1e-4, measured over the trials' initial rest); the filter's time constants are set by the
        # ratios to it: heading mag_noise / gyro_noise = 13, 20, 33 or 53 s
        "gyro_noise": (0.015,),
        # the rate-proportional part (scale factor and misalignment, sigma_E 0.1-1 %, held for tau 0.5-4 s a hand
        # keeps its rotation axis: k = sigma_E sqrt(tau), 0.0007-0.02 sqrt(s)) or none (added on 2026-12-16; the
        # values after an in-sample probe on the 9 trials: benchmarks/broad_quaternion.md, notes)
        "gyro_scale_noise": (0.0, 0.002, 0.005, 0.01),
        # (0.8, 53 s, added on 2026-12-16 after a first run chose the edge 0.5)
        "mag_noise": (0.2, 0.3, 0.5, 0.8),
        # how long a magnetic disturbance lasts: a magnet passed by (seconds) .. a magnet on the body (minutes)
        # (3 s added on 2026-12-16 after a first run chose the edge 10 s)
        "mag_disturbance_time": (3.0, 10.0, 30.0, 100.0),
        # the tilt (benchmarks/broad_quaternion.md, notes): the tilt time constant
        # (accel_noise / g) / gyro_noise = 1.0, 1.7, 2.4 or 3.4 s (VQF: 3 s), short enough that the scale-factor
        # drift of minutes of fast rotation (1 deg/s at 0.3 % and 6 rad/s) cannot build up to degrees
        # (0.15, 1.0 s, added on 2026-12-16 after a first run chose the edge 0.25)
        "accel_noise": (0.15, 0.25, 0.35, 0.5),
        # the gyro-stabilised low-pass: what it leaves of a hand's acceleration is its mean over the window,
        # about delta v / accel_filter_time: a hand swung at 1 m/s (delta v up to 2 m/s) tilts a 1 s mean by up
        # to 2 m/s^2 (12 deg), a 4 s mean by 0.5 (3 deg); against that, the window's gyro drift (scale-factor
        # errors in fast rotation) enters the tilt with the window's lag. 1, 2 or 4 s (VQF: 3 s)
        "accel_filter_time": (1.0, 2.0, 4.0),
        # accel_dynamic_time (does a low-passed specific force whose magnitude is off g deserve less trust?) is
        # held at 0 since 2026-12-16: the sweep of 0 / 0.2 s had every fold choose 0 (the magnitude error is a
        # poor measure of the direction error the low-pass leaves), and a shared machine had no time for both
        "accel_dynamic_time": (0.0,),
    },
    "kitti": {
        # a car's unmodelled rate errors are far below a hand's (slower, smaller rates): from the gyro's
        # white noise (0.05 deg/s/sqrt(Hz) = 0.001) to the handheld default
        "gyro_noise": (0.001, 0.003, 0.015),
        # road vibration and what the per-fix gravity measurement leaves (velocity noise over 1 s, a body
        # that pitches and rolls on its suspension within the interval)
        "accel_noise": (0.5, 1.0, 2.0),
        # sideslip and mounting misalignment: 1 to 3 deg
        "gps_course_noise": (1.0 * _DEG, 3.0 * _DEG),
        # the slowest course used: 5 sigma of the velocity noise (its course noise sigma_v / v is then 11 deg,
        # still a linear update; below, a standing receiver's noise speed, 3 sigma = 0.3 m/s, makes it
        # random), or the paper's 2 m/s
        "gps_min_speed": (0.5, 2.0),
        # where the measured velocity's point sits along body x from the rear axle (the non-skidding
        # point): over it, or half a metre behind it (a roof-mounted receiver or INS)
        "gps_lever_arm": (0.0, -0.5),
        # the GPS velocity error's correlation time: white (independent fixes), or a few seconds (a receiver's
        # tracking loops and navigation filter, multipath that lasts while the scene does; KITTI's "GPS" is the
        # RT3003's INS velocity, whose error after an outage decays with its filter): then fixes within it
        # count as about one (course_variance); it matters at crawling speed, where velocity dominates
        "gps_velocity_correlation_time": (0.0, 5.0),
    },
}
# not swept: the datasheet figure of Table 1 (turn-on bias, 1 sigma) is the bias prior for the KITTI runs;
# a standing car has no hand tremor, so a gyro sample at rest stays within 0.5 deg/s of its low-pass
# (4.5 sigma of Table 1's white noise at 10 Hz, 0.05 deg/s/sqrt(Hz) * sqrt(5 Hz) = 0.11 deg/s), and a car
# that pulls away into a turn leaves rest within a few samples (with VQF's handheld 2 deg/s it stayed at
# "rest" for 0.6 s and took the turn's first degrees for bias, KITTI 2011_09_30_drive_0027)
# accel_dynamic_time 0.2 s: in GPS outages a car's sustained braking and cornering stay in the low-passed
# specific force; its magnitude error down-weights it (every fold chose 0.2 over the handheld 0 when it was swept)
# accel_bias_sigma0 0.02 g: Table 1's accelerometer turn-on bias (1 sigma), the prior of mekf's accelerometer-bias
# states (bplpo model quaternion has none: run with 0); gps_course_gate (25, 5 sigma) and accel_bias_noise
# (1e-4 m/s^2/sqrt(s)) at their defaults
# gyro_scale_noise 0: a car turns at a fraction of a rad/s, where the rate-proportional part is far below the
# vehicle's gyro_noise (and the KITTI grid was swept without it)
# gyro_gap_noise 0.35 rad/s/sqrt(s) (20 deg/s/sqrt(s)): over a stretch of lost packets (KITTI's interpolated rows,
# dropped by the source) a car's yaw rate may go anywhere a driver takes it, from straight into a 30 deg/s turn
# within about 2 s; 10 deg of heading at 1 sigma over a 1.5 s gap (the Param doc)
KITTI_FIXED = {
    "gyro_bias_sigma0": 3.0 * _DEG,
    "rest_gyro_threshold": 0.5 * _DEG,
    "accel_dynamic_time": 0.2,
    "accel_bias_sigma0": 0.02 * 9.80665,
    "gyro_scale_noise": 0.0,
    "gyro_gap_noise": 20.0 * _DEG,
}
# The per-run cache's key holds this tag and KITTI_FIXED: entries of older code or other fixed values are never
# reused (change the tag whenever the filter's GPS path changes what it computes: code_fingerprint does not see it)
KITTI_CODE = (
    "gps-v9:accel-bias-states,outage-considers-it,reversal-gate,vd-optional,first-fix-levels-tilt,gaps-dropped,"
    "velocity-correlation,outage-dead-reckoned-speed"
)
NOTES_MARKER = "<!-- notes by hand: kept when the script rewrites the tables above -->"


def grid_points(pool: str) -> list[dict]:
    g = GRIDS[pool]
    return [dict(zip(g, vals)) for vals in itertools.product(*g.values())]


def key_of(point: dict) -> str:
    return ",".join(f"{k}={point[k]:.6g}" for k in sorted(point))


# ------------------------------------------------------------------------------------------ members


def broad_members() -> list[str]:
    files = sorted(p.stem for p in (DATA / "broad").iterdir() if p.suffix in (".hdf5", ".mat"))
    return files + [SIM_NAME]


def kitti_members() -> list[str]:
    return sorted(p.name for p in (DATA / "kitti").glob("*_oxts") if p.is_dir())


@functools.lru_cache(maxsize=2)
def _broad_trial(name: str):
    import broad_quaternion as bq

    path = next(p for p in (DATA / "broad").iterdir() if p.stem == name)
    return bq.load_trial(path)


@functools.lru_cache(maxsize=1)
def _sim():
    from tests.estimators.quaternion_sim import simulate

    return simulate(magnet_window=(14.0, 19.0))


def _classes():
    from fusionkit.estimators.bplpo_node import Bplpo
    from fusionkit.estimators.mekf import Mekf
    from fusionkit_peers.estimators import VqfEstimator

    return {"mekf": (Mekf, {}), "bplpo_quaternion": (Bplpo, {"model": "quaternion"}), "vqf": (VqfEstimator, {})}


def score_broad(name: str, est: str, point: dict) -> dict:
    """(total, heading, inclination) RMSE, deg, of one estimator at one grid point on one member."""
    import broad_quaternion as bq

    cls, base = _classes()[est]
    t0 = time.process_time()
    if name == SIM_NAME:
        from tests.estimators.quaternion_sim import DECL, SETTLED, errors_deg, run

        sim = _sim()
        params = {p.name: p.default for p in cls.params} | base | point
        if est != "vqf":
            params["declination"] = DECL
        node, out = run(cls, params, sim, 0.5)
        a = out["attitude"]
        idx = np.searchsorted(sim.t, a.t)
        errs = errors_deg(a.cols("qw", "qx", "qy", "qz"), sim.q[idx])
        sel = a.t > SETTLED
        vals = [float(np.sqrt(np.mean(e[sel] ** 2))) for e in errs]
    else:
        trial = _broad_trial(name)
        q = bq.run_node(cls, trial, 5.0, base | point)
        vals = list(bq.rmse(trial, q))
    return {"total": vals[0], "heading": vals[1], "inclination": vals[2], "cpu_s": time.process_time() - t0}


@functools.lru_cache(maxsize=4)
def _kitti_streams(name: str, seed: int, accel_bias: bool = True, interpolated_rows: str = "drop"):
    from fusionkit.node import NodeContext
    from fusionkit.sources.kitti import KittiOxtsSource

    params = {p.name: p.default for p in KittiOxtsSource.params} | {
        "path": str(DATA / "kitti" / name),
        "inject_errors": True,
        "gps_rate": 1.0,
        "seed": seed,
        # the rows KITTI filled in for lost packets are not measurements: a gap, which gyro_gap_noise models
        "interpolated_rows": interpolated_rows,
    }
    if not accel_bias:
        params["accel_turn_on_bias"] = 0.0
    src = KittiOxtsSource(params, NodeContext("car"))
    return {k: src.stream(k) for k in ("gyro", "accel", "gps", "reference")}


def kitti_windows(st: dict):
    """A drive's gyro, accelerometer and gps streams in the runtime's 1 s windows: (inputs, window end)."""
    t_all = st["gyro"].t
    for t_end in np.arange(t_all[0] + 1.0, t_all[-1] + 2.0, 1.0):
        chunk = {}
        for k in ("gyro", "accel", "gps"):
            c = st[k]
            a, b = np.searchsorted(c.t, [t_end - 1.0, t_end])
            chunk[k] = c.slice(int(a), int(b))
        yield chunk, float(t_end)


def score_kitti(name: str, est: str, point: dict, seed: int) -> dict:
    """Heading RMSE, roll/pitch mean and SD (deg) after 60 s, and over the whole drive, of one run."""
    from fusionkit.math.rotations import quat_to_euler
    from fusionkit.node import NodeContext
    from tests.estimators.quaternion_sim import errors_deg

    # "mekf_no_accel_bias": mekf on the same drive and seed without the accelerometer's turn-on bias
    # (every other error and the GPS noise drawn alike): what the bias still costs; "mekf_no_ba_state": mekf
    # without its accelerometer-bias states (accel_bias_sigma0 0), the filter before they were added
    cls, base = _classes()[est.replace("_no_accel_bias", "").replace("_no_ba_state", "")]
    st = _kitti_streams(name, seed, not est.endswith("_no_accel_bias"))
    params = {p.name: p.default for p in cls.params} | base | KITTI_FIXED | point
    if est.startswith("bplpo") or est.endswith("_no_ba_state"):
        params["accel_bias_sigma0"] = 0.0
    node = cls(params, NodeContext(est))
    t0 = time.process_time()
    outs = []
    for chunk, t_end in kitti_windows(st):
        out = node.process(chunk, t_end)
        if len(out["attitude"]):
            outs.append(out["attitude"])
    from fusionkit.records import Chunk

    att = Chunk.concat(outs)
    ref = st["reference"]
    idx = np.searchsorted(ref.t, att.t)
    q_est = att.cols("qw", "qx", "qy", "qz")
    q_ref = ref.cols("qw", "qx", "qy", "qz")[idx]
    _, hd, inc = errors_deg(q_est, q_ref)
    e = quat_to_euler(q_est) - quat_to_euler(q_ref)
    e = np.degrees(np.remainder(e + np.pi, 2 * np.pi) - np.pi)
    res = {
        "cpu_s": time.process_time() - t0,
        "duration": float(att.t[-1] - att.t[0]),
        "course_rejected": int(node.ctx.counters.get("gps.course_rejected", 0)),
    }
    for tag, sel in (("all", att.t >= 0.0), ("60", att.t > 60.0)):
        if sel.sum() < 10:
            continue
        res[tag] = {
            "heading_rmse": float(np.sqrt(np.mean(hd[sel] ** 2))),
            "incl_rmse": float(np.sqrt(np.mean(inc[sel] ** 2))),
            "roll_mean": float(e[sel, 0].mean()),
            "roll_sd": float(e[sel, 0].std()),
            "pitch_mean": float(e[sel, 1].mean()),
            "pitch_sd": float(e[sel, 1].std()),
        }
    return res


def kitti_score(r: dict) -> float:
    w = r["60"]
    return w["heading_rmse"] + w["roll_sd"] + w["pitch_sd"]


# ------------------------------------------------------------------------------------------ runner


def _task(args):
    pool, name, est, point, seed = args
    if pool == "broad":
        return args, score_broad(name, est, point)
    return args, score_kitti(name, est, point, seed)


# the fingerprint's run sets every grid parameter to these (fixed, not the grid's values, so that neither a new
# grid value nor a changed shipped default of a swept parameter makes the cache stale)
FINGERPRINT_POINTS = {
    "broad": {
        "gyro_noise": 0.015,
        "gyro_scale_noise": 0.005,
        "mag_noise": 0.5,
        "mag_disturbance_time": 10.0,
        "accel_noise": 0.35,
        "accel_filter_time": 2.0,
        "accel_dynamic_time": 0.2,
    },
    "kitti": {
        "gyro_noise": 0.003,
        "accel_noise": 1.0,
        "gps_course_noise": 3.0 * _DEG,
        "gps_min_speed": 0.5,
        "gps_lever_arm": -0.5,
        "gps_velocity_correlation_time": 5.0,
    },
}


def code_fingerprint(pool: str) -> str:
    """A hash of what the code computes, not of its text: mekf and bplpo quaternion (C backend, the sweep's)
    run on the simulated tumbling body with its magnet at the defaults with the grid's parameters at :data:`FINGERPRINT_POINTS`, their
    attitude and bias rounded to 1e-9, with vqf's version. A change to the filters (or to a default the grid
    does not set) changes it, so cached scores of older code are not reused; a changed comment, or a shipped
    default that the grid sets anyway, does not. The simulated body has no GPS: for the kitti pool a change
    confined to the GPS paths is not seen, and needs --fresh."""
    import hashlib

    import vqf

    from tests.estimators.quaternion_sim import run

    sim = _sim()
    h = hashlib.sha256(f"{pool}|vqf {getattr(vqf, '__version__', '?')}".encode())
    for est in ("mekf", "bplpo_quaternion"):
        point = FINGERPRINT_POINTS[pool]
        cls, base = _classes()[est]
        params = {p.name: p.default for p in cls.params} | base | (KITTI_FIXED if pool == "kitti" else {}) | point
        if est.startswith("bplpo"):  # as score_kitti: bplpo model quaternion has no accelerometer-bias states
            params["accel_bias_sigma0"] = 0.0
        params["backend"] = "c"
        _, out = run(cls, params, sim, 0.5)
        for port in ("attitude", "bias"):
            h.update(np.round(out[port].values, 9).tobytes())
    return h.hexdigest()[:16]


class Cache:
    """Per-run scores, in a file that names the code that computed them (:func:`code_fingerprint`): runs of
    other code are dropped, with a message, never reused."""

    def __init__(self, path: Path, fresh: bool, fingerprint: str, tag: str = ""):
        self.path = path
        self.fingerprint = fingerprint
        self.tag = tag  # appended to every key: what else the runs depend on (KITTI: the GPS code, fixed values)
        raw = {} if fresh or not path.exists() else json.loads(path.read_text())
        # files from before the fingerprint held the runs at the top level
        runs = raw.get("runs", raw) if "fingerprint" in raw else raw
        self.stale = 0
        if raw.get("fingerprint") == fingerprint:
            self.data = dict(runs)
        else:
            self.data = {}
            self.stale = len(runs)
            if runs:
                print(
                    f"{path.name}: {len(runs)} cached runs were computed by other code (fingerprint "
                    f"{raw.get('fingerprint', 'none')}, now {fingerprint}): ignored, re-measuring",
                    flush=True,
                )

    def key(self, name, est, point, seed) -> str:
        return f"{name}|{est}|{key_of(point)}|{seed}{self.tag}"

    def get(self, *k):
        return self.data.get(self.key(*k))

    def put(self, value, *k):
        self.data[self.key(*k)] = value

    def save(self):
        if self.tag:  # entries of older code or other fixed values are dropped, never reused
            self.data = {k: v for k, v in self.data.items() if k.endswith(self.tag)}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # written aside and renamed: a sweep stopped while saving leaves the last complete file
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"fingerprint": self.fingerprint, "runs": self.data}, indent=0, sort_keys=True))
        tmp.replace(self.path)


def run_all(pool: str, tasks: list[tuple], cache: Cache, workers: int) -> None:
    todo = [t for t in tasks if cache.get(*t[1:]) is None]
    print(f"{pool}: {len(tasks)} runs, {len(todo)} to do", flush=True)
    if not todo:
        return
    # member by member, in chunks: a worker loads a trial once for many grid points (lru_cache of _broad_trial)
    todo.sort(key=lambda t: t[1])
    chunk = max(1, min(16, len(todo) // (4 * workers)))
    with ProcessPoolExecutor(max_workers=workers) as ex:
        for i, (args, res) in enumerate(ex.map(_task, todo, chunksize=chunk)):
            cache.put(res, *args[1:])
            if i % 20 == 19 or i + 1 == len(todo):
                cache.save()
            print(
                f"  [{i + 1}/{len(todo)}] {args[1]} {args[2]} {key_of(args[3])} seed {args[4]}: "
                + (
                    f"{res['total']:.2f}"
                    if pool == "broad"
                    else (f"{kitti_score(res):.2f}" if "60" in res else "(short)")
                ),
                flush=True,
            )


def loo(members: list[str], points: list[dict], score) -> dict:
    """For each member: the grid point chosen on the others (lowest mean score) and its key."""
    out = {}
    for m in members:
        others = [o for o in members if o != m]
        best = min(points, key=lambda p: np.mean([score(o, p) for o in others]))
        out[m] = best
    return out


# Upper limits of the points a default may come from: the simulated disturbance-recovery requirements (issue 12,
# item 2) fail beyond them, measured on the shipped code: mag_noise 0.8 (a heading time constant of 53 s) leaves
# mekf's heading after the sim_handheld disturbances at 2.47-3.51 deg against bounds of 2-3 that VQF meets
# (tests/sim/test_handheld_recovery.py), mag_disturbance_time 10 s leaves the trust after the simulated magnet at
# 0.29 against 0.5 (tests/estimators/test_mekf.py). The grid still runs the other values (the tables show them).
ADMISSIBLE = {"broad": {"mag_noise": 0.5, "mag_disturbance_time": 3.0}}


def admissible(pool: str, points: list[dict]) -> list[dict]:
    """The grid points within :data:`ADMISSIBLE`'s limits."""
    lim = ADMISSIBLE.get(pool, {})
    return [p for p in points if all(p[k] <= v for k, v in lim.items())]


NESTED_PARAM = {"broad": "gyro_scale_noise"}
"""The parameter chosen one level out (:func:`nested_choice`): its value by what its sub-grid is worth out of
sample, not by its best point, because a free extra parameter made the single-level choice unstable."""


def nested_choice(pool: list[str], points: list[dict], score, param: str) -> dict:
    """The point chosen on the members ``pool``: param's value with the lowest leave-one-out score over pool
    (each of pool's members scored at the best point of that value's sub-grid on the rest of pool), then the
    best point of that sub-grid on all of pool."""

    def worth(v):
        sub = [p for p in points if p[param] == v]
        ch = loo(pool, sub, score)
        return float(np.mean([score(i, ch[i]) for i in pool]))

    v = min(sorted({p[param] for p in points}), key=worth)
    sub = [p for p in points if p[param] == v]
    return min(sub, key=lambda p: np.mean([score(o, p) for o in pool]))


def nested_loo(members: list[str], points: list[dict], score, param: str) -> dict:
    """For each member: the point :func:`nested_choice` makes on the others (leave one out, two levels)."""
    return {m: nested_choice([o for o in members if o != m], points, score, param) for m in members}


# ------------------------------------------------------------------------------------------ reports


def machine() -> str:
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name"):
                return (
                    line.split(":", 1)[1].strip()
                    + f", {subprocess.run(['nproc'], capture_output=True, text=True).stdout.strip()} cores"
                )
    except OSError:
        pass
    return platform.processor() or "unknown"


def fmt3(r: dict) -> str:
    return f"{r['total']:.2f} / {r['heading']:.2f} / {r['inclination']:.2f}"


def broad_report(args, cache: Cache, members, points, started) -> list[str]:
    def get(m, est, p):
        return cache.get(m, est, p, 0)

    def total(m, p):
        return get(m, "mekf", p)["total"]

    allowed = admissible("broad", points)
    flat = loo(members, allowed, total)
    chosen = nested_loo(members, allowed, total, NESTED_PARAM["broad"])
    from fusionkit.estimators.mekf import Mekf

    defaults = {p.name: p.default for p in Mekf.params}
    shipped = {k: defaults[k] for k in GRIDS["broad"]}
    insample = nested_choice(members, allowed, total, NESTED_PARAM["broad"])
    best_single = min(allowed, key=lambda p: np.mean([total(m, p) for m in members]))
    vqf = {m: get(m, "vqf", {}) for m in members}
    rows, agg = [], {e: [] for e in ("mekf", "bplpo_quaternion", "vqf")}
    for m in members:
        rm, rb = get(m, "mekf", chosen[m]), get(m, "bplpo_quaternion", chosen[m])
        rows.append((m, rm, rb, vqf[m], chosen[m]))
        for e, r in (("mekf", rm), ("bplpo_quaternion", rb), ("vqf", vqf[m])):
            agg[e].append(r)
    real = [i for i, m in enumerate(members) if m != SIM_NAME]

    def mean3(rs, idx):
        return {k: float(np.mean([rs[i][k] for i in idx])) for k in ("total", "heading", "inclination")}

    lines = [
        "# BROAD: quaternion estimators against peers, out of sample",
        "",
        f"Command: `nice -n 10 python3 benchmarks/loo_sweep.py broad --workers {args.workers}` "
        f"(per-run scores cached in `benchmarks/results/loo_broad.json`)  ",
        f"Date: {started:%Y-%m-%d %H:%M} UTC; machine: {machine()} (shared with other work); Python "
        f"{platform.python_version()}.",
        "",
        "Metric (BROAD's `calculateRMSE`): q_err = q_est * inv(q_ref); total = 2 acos|w|, heading = 2 atan(|z/w|), "
        "inclination = 2 acos(sqrt(w^2 + z^2)); RMSE over the movement samples, deg. The simulated member "
        f"(`{SIM_NAME}`: tests/estimators/quaternion_sim.py, a body tumbling through pitch +-90 deg with a magnet for 5 s) "
        "is scored after its first 10 s.",
        "",
        "**Out of sample (leave one trial out, two levels):** each row's mekf and bplpo-quaternion parameters "
        "were chosen from the grid below on the *other* members only (8 BROAD trials + the simulation, or the 9 "
        f"BROAD trials for the simulation's own row): first `{NESTED_PARAM['broad']}`, the value whose sub-grid "
        "scores best in a leave-one-out over those members (each of them scored at the point with the lowest mean "
        "total RMSE of mekf on the rest), then, with that value, the point with the lowest mean total RMSE of "
        "mekf over those members (`nested_choice`); only points within "
        + ", ".join(f"`{k} <= {v:g}`" for k, v in ADMISSIBLE["broad"].items())
        + " are chosen (`ADMISSIBLE`: beyond them mekf fails the simulated disturbance-recovery tests); vqf runs at "
        "its defaults, measured in the same run.",
        "",
        "| member | mekf (LOO) | bplpo quaternion (LOO) | vqf (defaults) | mekf - vqf total | chosen without it |",
        "|---|---|---|---|---|---|",
    ]
    for m, rm, rb, rv, p in rows:
        lines.append(
            f"| {m} | {fmt3(rm)} | {fmt3(rb)} | {fmt3(rv)} | {rm['total'] - rv['total']:+.2f} | `{key_of(p)}` |"
        )
    mm, mb, mv = mean3(agg["mekf"], real), mean3(agg["bplpo_quaternion"], real), mean3(agg["vqf"], real)
    lines.append(
        f"| **mean of the {len(real)} BROAD trials** | **{fmt3(mm)}** | **{fmt3(mb)}** | **{fmt3(mv)}** | "
        f"{mm['total'] - mv['total']:+.2f} | |"
    )
    worst = max(rows[i][1]["total"] - rows[i][3]["total"] for i in real)
    lines += [
        "",
        "Targets (out of sample, BROAD trials): mean total <= 2.0 deg: "
        f"{'met' if mm['total'] <= 2.0 else 'missed'} ({mm['total']:.2f}); no trial more than 1 deg worse than vqf: "
        f"{'met' if worst <= 1.0 else 'missed'} (worst {worst:+.2f}); mean inclination <= vqf's: "
        f"{'met' if mm['inclination'] <= mv['inclination'] else 'missed'} ({mm['inclination']:.2f} vs {mv['inclination']:.2f}).",
        "",
    ]
    fr = [get(m, "mekf", flat[m]) for m in members]
    fb = [get(m, "bplpo_quaternion", flat[m]) for m in members]
    lines += [
        "Single level, for comparison (the protocol of the previous runs: each fold's point is the one with the "
        "lowest mean total over the other members, every parameter at once): mekf "
        f"{fmt3(mean3(fr, real))}, bplpo quaternion {fmt3(mean3(fb, real))} (mean of the {len(real)} BROAD "
        f"trials); worst trial against vqf {max(fr[i]['total'] - vqf[members[i]]['total'] for i in real):+.2f}. "
        "Per member, mekf: "
        + "; ".join(f"{m[:2] if m != SIM_NAME else 'sim'} {fmt3(r)}" for m, r in zip(members, fr))
        + ".",
        "",
        "## In sample (labelled: chosen on every member, so optimistic)",
        "",
        f"The same two-level choice made on all {len(members)} members: `{key_of(insample)}`, chosen by "
        f"{sum(1 for m in members if chosen[m] == insample)} of the {len(members)} folds (the best single "
        f"grid point on all members: `{key_of(best_single)}`); "
        + (
            "it is what the estimators ship as their defaults (`_quaternion_common.COMMON_PARAMS`)."
            if shipped == insample
            else f"the estimators ship `{key_of(shipped)}` (`_quaternion_common.COMMON_PARAMS`; the notes say why)."
        ),
        "",
        "| member | mekf (in sample) | vqf |",
        "|---|---|---|",
    ]
    ins = [get(m, "mekf", insample) for m in members]
    for m, r in zip(members, ins):
        lines.append(f"| {m} | {fmt3(r)} | {fmt3(vqf[m])} |")
    lines.append(f"| **mean of the {len(real)} BROAD trials** | **{fmt3(mean3(ins, real))}** | **{fmt3(mv)}** |")

    def broad_mean(p, k):
        return float(np.mean([get(m, "mekf", p)[k] for m in members if m != SIM_NAME]))

    grid = GRIDS["broad"]
    lines += [
        "",
        f"## The grid ({len(points)} points; mekf, in sample)",
        "",
        "Values: " + "; ".join(f"`{k}` {', '.join(f'{v:g}' for v in vals)}" for k, vals in grid.items()) + ".",
        "",
        "Each value's best point (the lowest BROAD mean total with that value held), mean over the 9 BROAD "
        "trials, deg:",
        "",
        "| parameter = value | best BROAD mean total / inclination | simulation total |",
        "|---|---|---|",
    ]
    for k, vals in grid.items():
        if len(vals) < 2:
            continue
        for v in vals:
            best = min((p for p in points if p[k] == v), key=lambda p: broad_mean(p, "total"))
            lines.append(
                f"| `{k}={v:g}` | {broad_mean(best, 'total'):.2f} / {broad_mean(best, 'inclination'):.3f} | "
                f"{get(SIM_NAME, 'mekf', best)['total']:.2f} |"
            )
    lines += [
        "",
        "The ten best points (BROAD mean total):",
        "",
        "| point | BROAD mean total / inclination | simulation total |",
        "|---|---|---|",
    ]
    for p in sorted(points, key=lambda p: broad_mean(p, "total"))[:10]:
        lines.append(
            f"| `{key_of(p)}` | {broad_mean(p, 'total'):.3f} / {broad_mean(p, 'inclination'):.3f} | "
            f"{get(SIM_NAME, 'mekf', p)['total']:.2f} |"
        )
    best_inc = min(points, key=lambda p: broad_mean(p, "inclination"))
    lines += [
        "",
        f"Lowest BROAD mean inclination of any grid point (in sample): {broad_mean(best_inc, 'inclination'):.3f} "
        f"at `{key_of(best_inc)}` (total {broad_mean(best_inc, 'total'):.2f}); vqf "
        f"{float(np.mean([vqf[m]['inclination'] for m in members if m != SIM_NAME])):.3f}.",
    ]

    # what each parameter's freedom is worth out of sample: the same leave-one-out with one value held
    def loo_means(sub, crit="total"):
        ch = loo(members, sub, lambda m, p: get(m, "mekf", p)[crit])
        return {k: float(np.mean([get(m, "mekf", ch[m])[k] for m in members if m != SIM_NAME])) for k in agg_keys}

    agg_keys = ("total", "heading", "inclination")
    lines += [
        "",
        "Out of sample with one parameter held at one value (the same single-level leave-one-out over the rest of "
        "the admissible grid; "
        "mekf, mean of the 9 BROAD trials, total / heading / inclination, deg):",
        "",
        "| held | mekf (LOO) |",
        "|---|---|",
    ]
    for k, vals in grid.items():
        if len(vals) < 2:
            continue
        for v in vals:
            sub = [p for p in allowed if p[k] == v]
            if not sub:  # beyond ADMISSIBLE
                continue
            r = loo_means(sub)
            lines.append(f"| `{k}={v:g}` | {r['total']:.2f} / {r['heading']:.2f} / {r['inclination']:.3f} |")
    r = loo_means(allowed, "inclination")
    lines += [
        "",
        "Not the protocol, for comparison: the same leave-one-out choosing each fold's point by the lowest mean "
        f"*inclination* instead of total: {r['total']:.2f} / {r['heading']:.2f} / {r['inclination']:.3f}.",
    ]
    cpu = {e: sum(r["cpu_s"] for r in agg[e]) for e in agg}
    lines += [
        "",
        "CPU time of the out-of-sample runs (s): " + ", ".join(f"{e} {v:.0f}" for e, v in cpu.items()),
        "",
        "Every parameter not in the grid is at its default (fusionkit/estimators/_quaternion_common.py, "
        "each with its physical argument in the Param doc).",
    ]
    return lines


def kitti_report(args, cache: Cache, members, points, started) -> list[str]:
    def runs(m, est, p):
        return [cache.get(m, est, p, s) for s in KITTI_SEEDS]

    scored = [m for m in members if "60" in runs(m, "mekf", points[0])[0]]

    def score(m, p):
        return float(np.mean([kitti_score(r) for r in runs(m, "mekf", p)]))

    chosen = loo(scored, points, score)
    # a drive too short to be scored is run with the point chosen on all scored drives
    everywhere = min(points, key=lambda p: np.mean([score(m, p) for m in scored]))
    for m in members:
        chosen.setdefault(m, everywhere)
    lines = [
        "<!-- loo_sweep kitti: begin (written by benchmarks/loo_sweep.py kitti; do not edit by hand) -->",
        "## 5. KITTI: the GPS-aided quaternion filters, out of sample",
        "",
        f"Command: `nice -n 10 python3 benchmarks/loo_sweep.py kitti --workers {args.workers}` (per-run scores cached "
        "in `benchmarks/results/loo_kitti.json`)  ",
        f"Date: {started:%Y-%m-%d %H:%M} UTC; machine: {machine()} (shared); Python {platform.python_version()}.",
        "",
        "Each drive of `../shared/data/kitti` with the Table 1 errors injected by `kitti_oxts` (gyro turn-on bias "
        "3 deg/s 1 sigma included, white noise, bias instability; accelerometer noise and turn-on bias 0.02 g), a "
        f"1 Hz GPS (0.1 m/s velocity noise), error seeds {', '.join(map(str, KITTI_SEEDS))}; the rows KITTI filled "
        "in for lost packets dropped (`interpolated_rows: drop`), a gap in the streams that the filters' "
        "`gyro_gap_noise` (20 deg/s/sqrt(s), fixed) models. mekf and bplpo "
        "`model: quaternion` take the raw gyro (no bias window), the accelerometer and the `gps` record (course as "
        "heading aid above `gps_min_speed`, its velocity part inflated for a velocity error correlated over "
        "`gps_velocity_correlation_time` (0 or 5 s, swept), a course that fits a reversing car (5 sigma) rejected, "
        "GPS dynamic acceleration); no "
        "magnetometer. The gyro bias is estimated online (prior 3 deg/s, the datasheet figure; rest only while a fix "
        "says the car stands, gyro within 0.5 deg/s of its low-pass); **mekf also estimates the accelerometer bias** "
        "(three body-fixed states, prior 0.02 g, Table 1's turn-on figure, observable through the GPS velocity and "
        "the turns); bplpo-q does not (it has no such states), so its roll and pitch means carry the bias (0.02 g is "
        "1.15 deg at 1 sigma). Errors against the OXTS attitude after the first 60 s (heading RMSE; roll and pitch: "
        "mean and SD of the Euler error), mean over the seeds. Last columns, at the same point on the same drive "
        "and seeds: mekf without its accelerometer-bias states (the filter before they were added: what they buy), "
        "and mekf on the drive without the injected accelerometer turn-on bias (what the bias still costs).",
        "",
        "**Out of sample (leave one drive out):** each drive's parameters were chosen as the grid point with the "
        "lowest mean of heading RMSE + roll SD + pitch SD of mekf over the *other* drives. "
        "2011_09_26_drive_0001 lasts 11 s: it has no 'after 60 s', is not scored, runs with the point chosen on all "
        "scored drives, and is shown over its whole length.",
        "",
        "| drive | window | mekf heading RMSE | mekf roll mean / SD | mekf pitch mean / SD | bplpo-q heading RMSE | "
        "bplpo-q roll SD / pitch SD | chosen without it | mekf without bias states: heading | roll mean / SD | "
        "pitch mean / SD | no accel bias injected: heading | roll SD / pitch SD |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    agg = {"mekf": [], "bplpo_quaternion": [], "mekf_no_accel_bias": [], "mekf_no_ba_state": []}
    for m in members:
        p = chosen[m]
        tag = "60" if m in scored else "all"
        rm = [r[tag] for r in runs(m, "mekf", p)]
        rb = [r[tag] for r in runs(m, "bplpo_quaternion", p)]
        rn = [r[tag] for r in runs(m, "mekf_no_accel_bias", p)]
        rs = [r[tag] for r in runs(m, "mekf_no_ba_state", p)]
        a = {k: float(np.mean([r[k] for r in rm])) for k in rm[0]}
        b = {k: float(np.mean([r[k] for r in rb])) for k in rb[0]}
        c = {k: float(np.mean([r[k] for r in rn])) for k in rn[0]}
        d = {k: float(np.mean([r[k] for r in rs])) for k in rs[0]}
        if m in scored:
            agg["mekf"].append(a)
            agg["bplpo_quaternion"].append(b)
            agg["mekf_no_accel_bias"].append(c)
            agg["mekf_no_ba_state"].append(d)
        lines.append(
            f"| {m.replace('_oxts', '')} | {'60 s:' if tag == '60' else 'whole'} | {a['heading_rmse']:.2f} | "
            f"{a['roll_mean']:+.2f} / {a['roll_sd']:.2f} | {a['pitch_mean']:+.2f} / {a['pitch_sd']:.2f} | "
            f"{b['heading_rmse']:.2f} | {b['roll_sd']:.2f} / {b['pitch_sd']:.2f} | `{key_of(p)}` | "
            f"{d['heading_rmse']:.2f} | {d['roll_mean']:+.2f} / {d['roll_sd']:.2f} | "
            f"{d['pitch_mean']:+.2f} / {d['pitch_sd']:.2f} | "
            f"{c['heading_rmse']:.2f} | {c['roll_sd']:.2f} / {c['pitch_sd']:.2f} |"
        )
    for e in agg:
        agg[e] = {k: float(np.mean([r[k] for r in agg[e]])) for k in agg[e][0]}
    a, b, c, d = agg["mekf"], agg["bplpo_quaternion"], agg["mekf_no_accel_bias"], agg["mekf_no_ba_state"]
    lines.append(
        f"| **mean of the {len(scored)} scored drives** | 60 s: | **{a['heading_rmse']:.2f}** | "
        f"{a['roll_mean']:+.2f} / **{a['roll_sd']:.2f}** | {a['pitch_mean']:+.2f} / **{a['pitch_sd']:.2f}** | "
        f"**{b['heading_rmse']:.2f}** | **{b['roll_sd']:.2f} / {b['pitch_sd']:.2f}** | | "
        f"{d['heading_rmse']:.2f} | {d['roll_mean']:+.2f} / {d['roll_sd']:.2f} | "
        f"{d['pitch_mean']:+.2f} / {d['pitch_sd']:.2f} | "
        f"{c['heading_rmse']:.2f} | {c['roll_sd']:.2f} / {c['pitch_sd']:.2f} |"
    )
    worst_h = max(float(np.mean([r["60"]["heading_rmse"] for r in runs(m, "mekf", chosen[m])])) for m in scored)
    worst_sd = max(
        max(
            float(np.mean([r["60"]["roll_sd"] for r in runs(m, "mekf", chosen[m])])),
            float(np.mean([r["60"]["pitch_sd"] for r in runs(m, "mekf", chosen[m])])),
        )
        for m in scored
    )
    lines += [
        "",
        f"Targets (out of sample, mekf, on every scored drive): heading RMSE <= 2 deg: "
        f"{'met' if worst_h <= 2.0 else 'missed'} (worst drive {worst_h:.2f}, mean {a['heading_rmse']:.2f}, "
        f"{sum(1 for m in scored if np.mean([r['60']['heading_rmse'] for r in runs(m, 'mekf', chosen[m])]) <= 2.0)} of "
        f"{len(scored)} drives within); roll and pitch SD <= 1 deg: {'met' if worst_sd <= 1.0 else 'missed'} "
        f"(worst drive {worst_sd:.2f}, means {a['roll_sd']:.2f} / {a['pitch_sd']:.2f}).",
        "",
        f"In sample (labelled): the best single point on all scored drives, `{key_of(everywhere)}`, gives a mean "
        f"heading RMSE of {np.mean([np.mean([r['60']['heading_rmse'] for r in runs(m, 'mekf', everywhere)]) for m in scored]):.2f} deg "
        "(mekf). The grid (mean over scored drives and seeds of heading RMSE + roll SD + pitch SD, deg):",
        "",
        "| point | score |",
        "|---|---|",
    ]
    for p in points:
        lines.append(f"| `{key_of(p)}` | {np.mean([score(m, p) for m in scored]):.2f} |")
    lines += ["", "<!-- loo_sweep kitti: end -->"]
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pool", choices=("broad", "kitti"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--fresh", action="store_true", help="ignore the cache")
    ap.add_argument("--report-only", action="store_true", help="write the tables from the cache")
    args = ap.parse_args(argv)
    started = _dt.datetime.now(_dt.UTC)
    tag = "" if args.pool == "broad" else f"|{KITTI_CODE}|{key_of(KITTI_FIXED)}"
    cache = Cache(RESULTS / f"loo_{args.pool}.json", args.fresh, code_fingerprint(args.pool), tag)
    if args.report_only and not cache.data:
        print("--report-only: no cached runs of this code; run without it to measure them", flush=True)
        return 2
    points = grid_points(args.pool)
    if args.pool == "broad":
        members = broad_members()
        tasks = [("broad", m, "vqf", {}, 0) for m in members]
        tasks += [("broad", m, "mekf", p, 0) for p in points for m in members]
    else:
        members = kitti_members()
        # drive and seed outermost: each worker loads a drive once (_kitti_streams' cache), not once per point
        tasks = [("kitti", m, "mekf", p, s) for m in members for s in KITTI_SEEDS for p in points]
    if not args.report_only:
        run_all(args.pool, tasks, cache, args.workers)
        # bplpo quaternion at each fold's chosen point (and at the in-sample point)
        if args.pool == "broad":

            def total(m, p):
                return cache.get(m, "mekf", p, 0)["total"]

            allowed = admissible("broad", points)
            flat = loo(members, allowed, total)
            nested = nested_loo(members, allowed, total, NESTED_PARAM["broad"])
            tasks = [("broad", m, "bplpo_quaternion", ch[m], 0) for ch in (nested, flat) for m in members]
        else:

            def sc(m, p):
                return float(np.mean([kitti_score(cache.get(m, "mekf", p, s)) for s in KITTI_SEEDS]))

            scored = [m for m in members if "60" in cache.get(m, "mekf", points[0], KITTI_SEEDS[0])]
            chosen = loo(scored, points, sc)
            everywhere = min(points, key=lambda p: np.mean([sc(m, p) for m in scored]))
            tasks = [
                ("kitti", m, est, chosen.get(m, everywhere), s)
                for m in members
                for s in KITTI_SEEDS
                for est in ("bplpo_quaternion", "mekf_no_accel_bias", "mekf_no_ba_state")
            ]
        run_all(args.pool, tasks, cache, args.workers)
    if args.pool == "broad":
        md = ROOT / "benchmarks" / "broad_quaternion.md"
        # the hand-written notes below the marker stay
        old = md.read_text() if md.exists() else ""
        notes = old[old.index(NOTES_MARKER) :] if NOTES_MARKER in old else NOTES_MARKER + "\n"
        md.write_text("\n".join(broad_report(args, cache, members, points, started)) + "\n\n" + notes)
    else:
        md = ROOT / "benchmarks" / "accuracy.md"
        section = "\n".join(kitti_report(args, cache, members, points, started))
        text = md.read_text() if md.exists() else ""
        b, e = "<!-- loo_sweep kitti: begin", "<!-- loo_sweep kitti: end -->"
        if b in text and e in text:
            text = text[: text.index(b)] + section + text[text.index(e) + len(e) :]
        else:
            text = text.rstrip("\n") + "\n\n" + section + "\n"
        md.write_text(text)
    print("written", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
