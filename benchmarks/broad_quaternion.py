"""Quaternion estimators against peers on the BROAD trials in ../shared/data/broad.

Runs fusionkit's ``mekf`` and ``bplpo_quaternion`` and the peers ``vqf``, ``imufusion`` and ``madgwick``
(plugins/fusionkit-peers) on every trial, each through its node interface (``process`` in windows), and
scores them with the dataset's own metric (Laidig et al., Data 2021): ``q_err = q_est * inv(q_ref)``;
total = 2 acos|w|; heading = 2 atan(|z/w|); inclination = 2 acos(sqrt(w^2 + z^2)); RMSE over the
``movement`` samples, NaN rows ignored, degrees: every estimator at its defaults, in sample. Writes the
tables to ``--out`` when given; ``benchmarks/broad_quaternion.md`` itself (the out-of-sample figures) is
written by ``benchmarks/loo_sweep.py broad``, which uses this module's loader, runner and metric.

Frames: BROAD's IMU frame has z up (accelerometer about +9.81 at rest) and its reference is ENU. The
sensor data is turned into body FRD (x, -y, -z) and the reference into FRD relative to NED; the error
quaternion then differs from BROAD's own by a conjugation with the ENU -> NED turn, which leaves the
three error angles unchanged (heading uses |z| only).

Usage::

    nice python3 benchmarks/broad_quaternion.py [--trials 01 07 ...] [--estimators mekf vqf ...]
                                                  [--window 5] [--out /tmp/broad_defaults.md]
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data" / "broad"

from fusionkit.math.rotations import quat_conj, quat_mul  # noqa: E402
from fusionkit.node import NodeContext  # noqa: E402
from fusionkit.records import ACCEL, GYRO, MAG, Chunk  # noqa: E402

Q_ENU_TO_NED = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])
Q_SENSOR_TO_FRD = np.array([0.0, 1.0, 0.0, 0.0])  # 180 deg about x
FLIP = np.array([1.0, -1.0, -1.0])


def load_trial(path: Path) -> dict[str, np.ndarray]:
    """One BROAD trial in fusionkit's frames: t (s), gyro, accel, mag (body FRD), q_ref (FRD -> NED), movement."""
    if path.suffix == ".mat":
        import scipy.io

        m = scipy.io.loadmat(path)
        get = lambda k: np.asarray(m[k], dtype=float)  # noqa: E731
        rate = float(np.asarray(m["sampling_rate"]).ravel()[0])
    else:
        import h5py

        f = h5py.File(path, "r")
        get = lambda k: np.asarray(f[k], dtype=float)  # noqa: E731
        rate = float(f.attrs["sampling_rate"])
    gyr, acc, mag, q = get("imu_gyr"), get("imu_acc"), get("imu_mag"), get("opt_quat")
    movement = get("movement").ravel() > 0.5
    q_ref = quat_mul(quat_mul(Q_ENU_TO_NED, q), quat_conj(Q_SENSOR_TO_FRD))
    n = gyr.shape[0]
    return {
        "t": np.arange(n) / rate,
        "gyro": gyr * FLIP,
        "accel": acc * FLIP,
        "mag": mag * FLIP,
        "q_ref": q_ref,
        "movement": movement,
        "rate": rate,
    }


def errors_deg(q_est: np.ndarray, q_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """BROAD's error angles per sample, degrees: total, heading, inclination."""
    e = quat_mul(q_est, quat_conj(q_ref))
    w, z = e[:, 0], e[:, 3]
    total = 2 * np.arccos(np.clip(np.abs(w), 0, 1))
    heading = 2 * np.arctan(np.abs(z / w))
    incl = 2 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0, 1))
    return np.degrees(total), np.degrees(heading), np.degrees(incl)


def rmse(trial: dict, q_est: np.ndarray) -> tuple[float, float, float]:
    tot, hd, inc = errors_deg(q_est, trial["q_ref"])
    sel = trial["movement"] & np.isfinite(tot)
    return tuple(float(np.sqrt(np.mean(x[sel] ** 2))) for x in (tot, hd, inc))


def estimator_classes() -> dict:
    """label -> (plugin class, parameter overrides): the registered plugins at their defaults."""
    from fusionkit.estimators.bplpo_node import Bplpo
    from fusionkit.estimators.mekf import Mekf
    from fusionkit_peers.estimators import ImufusionEstimator, MadgwickEstimator, VqfEstimator

    return {
        "mekf": (Mekf, {}),
        "bplpo_quaternion": (Bplpo, {"model": "quaternion"}),
        "vqf": (VqfEstimator, {}),
        "imufusion": (ImufusionEstimator, {}),
        "madgwick": (MadgwickEstimator, {}),
    }


def run_node(cls, trial: dict, window: float, overrides: dict | None = None) -> np.ndarray:
    """Drive one node over a trial in windows; returns q (n, 4) at every gyro sample (NaN before the first output)."""
    params = {p.name: p.default for p in cls.params} | dict(overrides or {})
    node = cls(params, NodeContext(cls.name))
    t = trial["t"]
    q = np.full((t.size, 4), np.nan)
    for out in drive_windows(node, trial, window):
        att = out.get("attitude")
        if att is not None and len(att):
            q[np.searchsorted(t, att.t)] = att.cols("qw", "qx", "qy", "qz")
    return q


def drive_windows(node, trial: dict, window: float):
    """``node.process`` over a trial's gyro, accelerometer and magnetometer in windows of ``window`` s, as the
    runtime calls it; yields each window's outputs."""
    t = trial["t"]
    start = 0
    t_end = t[0] + window
    while start < t.size:
        stop = int(np.searchsorted(t, t_end, side="left"))
        sl = slice(start, stop)
        yield node.process(
            {
                "gyro": Chunk(GYRO, t[sl], trial["gyro"][sl]),
                "accel": Chunk(ACCEL, t[sl], trial["accel"][sl]),
                "mag": Chunk(MAG, t[sl], trial["mag"][sl]),
            },
            float(t_end),
        )
        start, t_end = stop, t_end + window


def group_means(results: dict, trials: list[str], groups: dict[str, list[str]]) -> dict:
    out = {}
    for est, per in results.items():
        out[est] = {}
        for g in ("all_trials", "undisturbed", "disturbed"):
            names = [n for n in trials if g in groups.get(n, [])]
            if names:
                out[est][g] = tuple(float(np.mean([per[n][i] for n in names])) for i in range(3))
    return out


def cpu_model() -> str:
    try:
        for line in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def write_report(path: Path, results, timing, trials, groups, argv, started) -> None:
    means = group_means(results, trials, groups)
    ests = list(results)
    lines = [
        "# BROAD: quaternion estimators against peers",
        "",
        f"Command: `{' '.join(argv)}`  ",
        f"Date: {started:%Y-%m-%d %H:%M} UTC; machine: {cpu_model()}, 2 cores (shared with other work, so run "
        "times are indicative); Python " + platform.python_version() + ".",
        "",
        "Metric (BROAD's): q_err = q_est * inv(q_ref); total = 2 acos|w|, heading = 2 atan(|z/w|), inclination = "
        "2 acos(sqrt(w^2 + z^2)); RMSE over the movement samples, NaN reference rows ignored, degrees. Every "
        "estimator runs with its default parameters (one set for all trials), magnetometer connected, "
        "through the fusionkit node interface in windows.",
        "",
        "## Mean RMSE per group (total / heading / inclination, deg)",
        "",
        "| estimator | " + " | ".join(g for g in ("all_trials", "undisturbed", "disturbed")) + " | run time (s) |",
        "|---|---|---|---|---|",
    ]
    for e in ests:
        cells = [
            " / ".join(f"{v:.2f}" for v in means[e][g]) if g in means[e] else "-"
            for g in ("all_trials", "undisturbed", "disturbed")
        ]
        lines.append(f"| {e} | " + " | ".join(cells) + f" | {sum(timing[e].values()):.0f} |")
    lines += [
        "",
        "## Per trial (total / heading / inclination RMSE, deg)",
        "",
        "| trial | " + " | ".join(ests) + " |",
        "|---|" + "---|" * len(ests),
    ]
    for n in trials:
        lines.append(f"| {n} | " + " | ".join(" / ".join(f"{v:.2f}" for v in results[e][n]) for e in ests) + " |")
    best = min(
        (e for e in ests if e in ("mekf", "bplpo_quaternion")), key=lambda e: means[e]["all_trials"][0], default=None
    )
    if best and "vqf" in means:
        b, v = means[best]["all_trials"][0], means["vqf"]["all_trials"][0]
        lines += [
            "",
            f"Best fusionkit estimator: `{best}`, mean total {b:.2f} deg against vqf's {v:.2f} deg in the "
            f"same run: {'at or below' if b <= v else 'above'} the target.",
        ]
    path.write_text("\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", nargs="*", help="trial number prefixes (default: all in the folder)")
    ap.add_argument("--estimators", nargs="*", default=["mekf", "bplpo_quaternion", "vqf", "imufusion", "madgwick"])
    ap.add_argument("--window", type=float, default=5.0, help="window length, s")
    ap.add_argument("--out", default=None, help="write the Markdown tables here (default: print only)")
    args = ap.parse_args(argv[1:])
    if not DATA.is_dir():
        print(f"BROAD data not found at {DATA}", file=sys.stderr)
        return 2
    meta = json.loads((DATA / "trials.json").read_text())["trials"]
    files = sorted(p for p in DATA.iterdir() if p.suffix in (".hdf5", ".mat"))
    if args.trials:
        files = [p for p in files if any(p.name.startswith(k) for k in args.trials)]
    trials = [p.stem for p in files]
    groups = {n: meta[n]["groups"] for n in trials}
    classes = estimator_classes()
    results = {e: {} for e in args.estimators}
    timing = {e: {} for e in args.estimators}
    started = _dt.datetime.now(_dt.UTC)
    for p in files:
        trial = load_trial(p)
        for e in args.estimators:
            t0 = time.process_time()
            q = run_node(*classes[e][:1], trial, args.window, classes[e][1])
            timing[e][p.stem] = time.process_time() - t0
            results[e][p.stem] = rmse(trial, q)
            print(
                f"{p.stem:42s} {e:18s} "
                + " ".join(f"{v:6.2f}" for v in results[e][p.stem])
                + f"   {timing[e][p.stem]:6.1f} s",
                flush=True,
            )
    if args.out:
        write_report(
            Path(args.out),
            results,
            timing,
            trials,
            groups,
            ["python3", "benchmarks/broad_quaternion.py", *argv[1:]],
            started,
        )
    for e, g in group_means(results, trials, groups).items():
        print(e, {k: tuple(round(x, 2) for x in v) for k, v in g.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
