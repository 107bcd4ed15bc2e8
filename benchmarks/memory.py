"""Peak memory of a long recording through broad -> tilt_heading -> ekf [c], with and without a log.

    python benchmarks/memory.py [--hours 10] [--format broad|csv] [--skip-log] [--tmp DIR]

Writes a synthetic BROAD-format HDF5 trial (or the same signal as CSV, ``--format csv``) (the signal of benchmarks/speed.py's one-hour trial, written
in blocks so that the writer never holds the recording) into a temporary folder, runs
`python -m fusionkit run` on it as a child process and reports its ru_maxrss (os.wait4) and wall time,
beside the interpreter with the same modules imported. Nothing is kept (the folder is removed).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from speed import MEMORY_GRAPH, child_maxrss  # noqa: E402  (the one-hour benchmark's graph and probe)

G0 = 9.80665
BLOCK = 1 << 18


def write_broad(path: Path, hours: float, rate: float = 286.0) -> int:
    """The synthetic trial of speed.write_broad_hour, written block by block into resizable datasets."""
    import h5py

    n = int(round(hours * 3600.0 * rate))
    rng = np.random.default_rng(1)
    with h5py.File(path, "w") as f:
        ds = {name: f.create_dataset(name, (n, w), dtype="f8", chunks=(min(BLOCK, n), w))
              for name, w in (("imu_gyr", 3), ("imu_acc", 3), ("imu_mag", 3), ("opt_quat", 4))}
        mv = f.create_dataset("movement", (n, 1), dtype="u1", chunks=(min(BLOCK, n), 1))
        f.attrs["sampling_rate"] = rate
        for a in range(0, n, BLOCK):
            b = min(a + BLOCK, n)
            t = np.arange(a, b) / rate
            moving = (t > 30.0)[:, None]
            w = np.column_stack([0.2 * np.sin(0.05 * t), 0.15 * np.cos(0.07 * t), 0.3 * np.sin(0.01 * t)]) * moving
            ds["imu_gyr"][a:b] = w + 0.003 * rng.normal(size=(b - a, 3))
            ds["imu_acc"][a:b] = np.array([0.0, 0.0, G0]) + 0.05 * rng.normal(size=(b - a, 3))
            ds["imu_mag"][a:b] = np.array([20.0, 0.0, -40.0]) + 0.3 * rng.normal(size=(b - a, 3))
            ds["opt_quat"][a:b] = np.tile([1.0, 0.0, 0.0, 0.0], (b - a, 1))  # a full array: h5py broadcasts row by row
            mv[a:b] = moving.astype(np.uint8)
    return n


CSV_GRAPH = """
name: memory_csv
chunk: 1 s
nodes:
  imu:
    plugin: csv
    params:
      path: {path}
      body_frame: FLU
      columns: {{t: t, gyro: [gx, gy, gz], accel: [ax, ay, az], mag: [mx, my, mz]}}
  mag_heading:
    plugin: tilt_heading
    inputs: {{mag: imu.mag, accel: imu.accel}}
    params: {{tilt_from: accel, declination: 0 deg}}
  ekf:
    plugin: ekf
    inputs: {{gyro: imu.gyro, accel: imu.accel, mag_heading: mag_heading.heading}}
    params: {{backend: c}}
"""


def write_csv(path: Path, hours: float, rate: float = 286.0) -> int:
    """The same signal as a CSV file (time, gyro, accel, mag; the z-up sensor frame is FLU-like), in blocks."""
    n = int(round(hours * 3600.0 * rate))
    rng = np.random.default_rng(1)
    with open(path, "w") as fh:
        fh.write("t,gx,gy,gz,ax,ay,az,mx,my,mz\n")
        for a in range(0, n, BLOCK):
            b = min(a + BLOCK, n)
            t = np.arange(a, b) / rate
            moving = (t > 30.0)[:, None]
            w = np.column_stack([0.2 * np.sin(0.05 * t), 0.15 * np.cos(0.07 * t), 0.3 * np.sin(0.01 * t)]) * moving
            rows = np.column_stack([t, w + 0.003 * rng.normal(size=(b - a, 3)),
                                    np.array([0.0, 0.0, G0]) + 0.05 * rng.normal(size=(b - a, 3)),
                                    np.array([20.0, 0.0, -40.0]) + 0.3 * rng.normal(size=(b - a, 3))])
            np.savetxt(fh, rows, fmt="%.9g", delimiter=",")
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hours", type=float, default=10.0)
    ap.add_argument("--tmp", default=None, help="folder for the temporary files (default: the system's)")
    ap.add_argument("--skip-log", action="store_true", help="only the run without a log")
    ap.add_argument("--format", choices=("broad", "csv"), default="broad", help="the recording's file format")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="fk_memory_", dir=args.tmp))
    try:
        t0 = time.perf_counter()
        if args.format == "broad":
            h5 = tmp / "long_286hz.hdf5"
            n = write_broad(h5, args.hours)
        else:
            h5 = tmp / "long_286hz.csv"
            n = write_csv(h5, args.hours)
        print(f"wrote {h5} ({n:,} samples, {h5.stat().st_size / 1e6:.0f} MB) in {time.perf_counter() - t0:.0f} s",
              flush=True)
        cfg = tmp / "memory.yaml"
        cfg.write_text((MEMORY_GRAPH if args.format == "broad" else CSV_GRAPH).format(path=h5))
        py = sys.executable
        rows = [("interpreter with fusionkit imported and the C core loaded",
                 *child_maxrss([py, "-c", f"import fusionkit.runtime, fusionkit.sources.{args.format.replace('csv', 'csv_source')}, "
                                "fusionkit.estimators.ekf, fusionkit.native as c; c.library()"]))]
        print(rows[-1], flush=True)
        rows.append(("fusionkit run, no log", *child_maxrss([py, "-m", "fusionkit", "run", str(cfg), "-q", "--no-log"])))
        print(rows[-1], flush=True)
        extra = ""
        if not args.skip_log:
            log = tmp / "long.mcap"
            rows.append(("fusionkit run, MCAP log", *child_maxrss([py, "-m", "fusionkit", "run", str(cfg), "-q",
                                                                   "-o", str(log)])))
            extra = f"; the MCAP log was {log.stat().st_size / 1e6:,.0f} MB"
            print(rows[-1], flush=True)
        print(f"\n{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.machine()}, nproc {os.cpu_count()}, Python "
              f"{platform.python_version()}, load average at the end {os.getloadavg()}")
        print(f"`python benchmarks/memory.py --hours {args.hours:g} --format {args.format}`: {n:,} samples at 286 Hz "
              f"({h5.stat().st_size / 1e6:,.0f} MB {args.format}){extra}.\n")
        print("| process | peak RSS MB | wall s |\n|---|---:|---:|")
        for name, rss_kib, wall in rows:
            print(f"| {name} | {rss_kib / 1024:,.0f} | {wall:,.1f} |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
