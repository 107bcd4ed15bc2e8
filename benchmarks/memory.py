"""Peak memory of a long recording through broad -> tilt_heading -> ekf [c], with and without a log.

    python benchmarks/memory.py [--hours 10] [--format broad|csv|ros2|kitti|ulog|mcap] [--skip-log] [--tmp DIR]

Writes a synthetic BROAD-format HDF5 trial (or the same signal as CSV, ``--format csv``, as a ROS 2 bag of
sensor_msgs/Imu and MagneticField, ``--format ros2``, as a KITTI OXTS drive folder at ``--kitti-rate``
Hz, ``--format kitti``, or as the stage log of the broad trial's run, replayed, ``--format mcap``) (the signal of benchmarks/speed.py's one-hour trial, written in blocks so that
the writer never holds the recording) into a temporary folder; ``--format ulog`` repeats the PX4 log given
with ``--ulog`` end to end instead (its data messages, copied with shifted timestamps). It runs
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
from speed import MEMORY_GRAPH  # noqa: E402  (the one-hour benchmark's graph)

# The child reports its own peak, VmHWM of /proc/self/status at exit: ru_maxrss (os.wait4) also counts the
# pages of the parent it was forked from (the exec records the old image's high-water mark), so a
# benchmark process that has just written a large recording inflated it (measured: 322 MB for an
# interpreter that peaks at 40 MB).
_HWM = """import atexit, os, runpy, sys
def _hwm():
    with open("/proc/self/status") as f:
        kib = next(line for line in f if line.startswith("VmHWM")).split()[1]
    with open(os.environ["FK_HWM_FILE"], "w") as out:
        out.write(kib)
atexit.register(_hwm)
mode, arg, *rest = sys.argv[1:]
sys.argv = [arg, *rest]
if mode == "-m":
    runpy.run_module(arg, run_name="__main__", alter_sys=True)
else:
    exec(compile(arg, "<benchmark>", "exec"))
"""


def child_peak(cmd: list[str]) -> tuple[int, float]:
    """(peak RSS in KiB, wall s) of ``[python, -m|-c, ...]`` run as a child, measured by the child itself."""
    import subprocess

    with tempfile.NamedTemporaryFile("r", suffix=".hwm") as hwm:
        t0 = time.perf_counter()
        proc = subprocess.run(
            [cmd[0], "-c", _HWM, *cmd[1:]],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            env={**os.environ, "FK_HWM_FILE": hwm.name},
        )
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr.decode()[-2000:]}")
        return int(hwm.read()), wall


G0 = 9.80665
BLOCK = 1 << 18


def write_broad(path: Path, hours: float, rate: float = 286.0) -> int:
    """The synthetic trial of speed.write_broad_hour, written block by block into resizable datasets."""
    import h5py

    n = int(round(hours * 3600.0 * rate))
    rng = np.random.default_rng(1)
    with h5py.File(path, "w") as f:
        ds = {
            name: f.create_dataset(name, (n, w), dtype="f8", chunks=(min(BLOCK, n), w))
            for name, w in (("imu_gyr", 3), ("imu_acc", 3), ("imu_mag", 3), ("opt_quat", 4))
        }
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
            rows = np.column_stack(
                [
                    t,
                    w + 0.003 * rng.normal(size=(b - a, 3)),
                    np.array([0.0, 0.0, G0]) + 0.05 * rng.normal(size=(b - a, 3)),
                    np.array([20.0, 0.0, -40.0]) + 0.3 * rng.normal(size=(b - a, 3)),
                ]
            )
            np.savetxt(fh, rows, fmt="%.9g", delimiter=",")
    return n


ROS2_GRAPH = CSV_GRAPH.replace("memory_csv", "memory_ros2").replace(
    """    plugin: csv
    params:
      path: {path}
      body_frame: FLU
      columns: {{t: t, gyro: [gx, gy, gz], accel: [ax, ay, az], mag: [mx, my, mz]}}""",
    """    plugin: ros2
    params: {{path: {path}}}""",
)

KITTI_GRAPH = """
name: memory_kitti
chunk: 1 s
nodes:
  car:
    plugin: kitti_oxts
    params: {{path: {path}, inject_errors: true}}
  course:
    plugin: gps_course
    inputs: {{gps: car.gps}}
  ekf:
    plugin: ekf
    inputs: {{gyro: car.gyro, accel: car.accel, gps_heading: course.heading}}
    params: {{backend: c}}
"""

ULOG_GRAPH = """
name: memory_ulog
chunk: 1 s
nodes:
  px4:
    plugin: ulog
    params: {{path: {path}}}
  ekf:
    plugin: ekf
    inputs: {{gyro: px4.gyro, accel: px4.accel}}
    params: {{backend: c}}
"""


MCAP_GRAPH = """
name: memory_mcap
chunk: 1 s
nodes:
  replay:
    plugin: mcap
    params: {{path: {path}, topics: {{gyro: /imu/gyro, accel: /imu/accel, heading: /mag_heading/heading}}}}
  ekf:
    plugin: ekf
    inputs: {{gyro: replay.gyro, accel: replay.accel, mag_heading: replay.heading}}
    params: {{backend: c}}
"""


def write_mcap(tmp: Path, hours: float) -> int:
    """A stage log to replay: the broad trial's run (broad -> tilt_heading -> ekf) logged to MCAP."""
    import subprocess

    h5 = tmp / "long_286hz.hdf5"
    n = write_broad(h5, hours)
    cfg = tmp / "log_it.yaml"
    cfg.write_text(MEMORY_GRAPH.format(path=h5))
    subprocess.run(
        [sys.executable, "-m", "fusionkit", "run", str(cfg), "-q", "-o", str(tmp / "long.mcap")],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    h5.unlink()
    return n


def _signal(a: int, b: int, rate: float, rng) -> tuple[np.ndarray, ...]:
    """Rows a..b of the benchmark's signal: t, gyro, specific force, field (z-up sensor frame)."""
    t = np.arange(a, b) / rate
    moving = (t > 30.0)[:, None]
    w = np.column_stack([0.2 * np.sin(0.05 * t), 0.15 * np.cos(0.07 * t), 0.3 * np.sin(0.01 * t)]) * moving
    return (
        t,
        w + 0.003 * rng.normal(size=(b - a, 3)),
        np.array([0.0, 0.0, G0]) + 0.05 * rng.normal(size=(b - a, 3)),
        np.array([20.0, 0.0, -40.0]) + 0.3 * rng.normal(size=(b - a, 3)),
    )


def write_ros2(path: Path, hours: float, rate: float = 286.0) -> int:
    """The signal as a ROS 2 bag (mcap-ros2-support's writer): /imu (sensor_msgs/Imu), /mag (MagneticField, T)."""
    from mcap_ros2.writer import Writer

    from fusionkit import ros2

    n = int(round(hours * 3600.0 * rate))
    rng = np.random.default_rng(1)
    t0 = 1_700_000_000_000_000_000
    cov = [0.0] * 9
    with open(path, "wb") as fh:
        w = Writer(fh)
        imu = w.register_msgdef(ros2.schema_name("sensor_msgs/Imu"), ros2.msgdef("sensor_msgs/Imu"))
        mag = w.register_msgdef(ros2.schema_name("sensor_msgs/MagneticField"), ros2.msgdef("sensor_msgs/MagneticField"))
        for a in range(0, n, BLOCK):
            t, g, f, m = _signal(a, min(a + BLOCK, n), rate, rng)
            for k in range(len(t)):
                ns = t0 + round(t[k] * 1e9)
                head = {"stamp": ros2.ns_to_stamp(ns), "frame_id": "imu"}
                w.write_message(
                    "/imu",
                    imu,
                    {
                        "header": head,
                        "orientation": {"x": 0, "y": 0, "z": 0, "w": 1},
                        "orientation_covariance": [-1.0] + [0.0] * 8,
                        "angular_velocity": dict(zip("xyz", g[k].tolist())),
                        "angular_velocity_covariance": cov,
                        "linear_acceleration": dict(zip("xyz", f[k].tolist())),
                        "linear_acceleration_covariance": cov,
                    },
                    log_time=ns,
                    publish_time=ns,
                )
                w.write_message(
                    "/mag",
                    mag,
                    {
                        "header": head,
                        "magnetic_field": dict(zip("xyz", (m[k] * 1e-6).tolist())),
                        "magnetic_field_covariance": cov,
                    },
                    log_time=ns,
                    publish_time=ns,
                )
        w.finish()
    return n


def write_kitti(folder: Path, hours: float, rate: float) -> int:
    """The signal as a KITTI OXTS drive: timestamps.txt and one data/NNNNNNNNNN.txt of 30 values per sample."""
    import datetime as dt

    n = int(round(hours * 3600.0 * rate))
    rng = np.random.default_rng(1)
    (folder / "data").mkdir(parents=True)
    start = dt.datetime(2011, 9, 26, 13, 0, 0, tzinfo=dt.UTC)
    with open(folder / "timestamps.txt", "w") as ts:
        for a in range(0, n, BLOCK):
            t, g, f, _ = _signal(a, min(a + BLOCK, n), rate, rng)
            for k in range(len(t)):
                ts.write(f"{(start + dt.timedelta(seconds=float(t[k]))):%Y-%m-%d %H:%M:%S.%f}000\n")
                row = np.zeros(30)
                row[6:8] = (5.0, 0.0)  # vn, ve: a car driving north at 5 m/s
                row[11:14] = f[k]  # ax, ay, az (FLU)
                row[17:20] = g[k]  # wx, wy, wz
                row[28] = 4  # velmode: a velocity fix
                (folder / "data" / f"{a + k:010d}.txt").write_text(" ".join(f"{x:.9g}" for x in row) + "\n")
    return n


def write_ulog(src: Path, path: Path, hours: float) -> int:
    """The PX4 log ``src`` repeated end to end for ``hours`` (timestamps shifted by its length each time), with
    the topics the ulog source reads: its header and definitions, their subscriptions, then its data
    messages of those topics copy after copy, each copy's bytes made at once (the writer never holds more
    than one copy). Returns the sensor_combined rows."""
    from fusionkit.sources._ulog import ULogData, topic_dtype
    from fusionkit.sources.ulog import TOPICS

    reader = ULogData(src, TOPICS, None)
    data = src.read_bytes()
    adds, messages, stamp_at, combined, blob_size = [], [], [], 0, 0
    subs: dict[int, tuple[str, int]] = {}  # msg_id -> (topic, timestamp offset in the message)
    p = reader.data_start
    while p + 3 <= len(data):
        size, typ = int.from_bytes(data[p : p + 2], "little"), data[p + 2]
        msg = data[p : p + 3 + size]
        if len(msg) < 3 + size:
            break
        if typ == ord("A"):
            name = msg[6:].decode()
            if name in TOPICS:
                offset = topic_dtype(reader.formats, name).fields["timestamp"][1]
                subs[int.from_bytes(msg[4:6], "little")] = (name, offset)
                adds.append(msg)
        elif typ == ord("D") and int.from_bytes(msg[3:5], "little") in subs:
            name, off = subs[int.from_bytes(msg[3:5], "little")]
            stamp_at.append(blob_size + 5 + off)  # header (3), msg_id (2), then the fields
            messages.append(msg)
            blob_size += len(msg)
            combined += name == "sensor_combined"
        p += 3 + size
    blob = np.frombuffer(b"".join(messages), np.uint8)
    at = np.asarray(stamp_at, np.int64)[:, None] + np.arange(8)
    stamps = np.ascontiguousarray(blob[at]).view("<u8").reshape(-1)
    span = int(stamps.max()) - reader.start_timestamp + 1000
    copies = max(1, int(np.ceil(hours * 3600e6 / span)))
    with open(path, "wb") as fh:
        fh.write(data[: reader.data_start])
        fh.write(b"".join(adds))
        out = blob.copy()
        for k in range(copies):
            out[at] = (stamps + np.uint64(k * span)).view(np.uint8).reshape(-1, 8)
            fh.write(out.tobytes())
    return combined * copies


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hours", type=float, default=10.0)
    ap.add_argument("--tmp", default=None, help="folder for the temporary files (default: the system's)")
    ap.add_argument("--skip-log", action="store_true", help="only the run without a log")
    ap.add_argument(
        "--format",
        choices=("broad", "csv", "ros2", "kitti", "ulog", "mcap"),
        default="broad",
        help="the recording's file format",
    )
    ap.add_argument("--kitti-rate", type=float, default=100.0, help="OXTS rate of --format kitti, Hz")
    ap.add_argument("--ulog", default=None, help="the PX4 log of --format ulog")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="fk_memory_", dir=args.tmp))
    try:
        t0 = time.perf_counter()
        if args.format == "broad":
            h5 = tmp / "long_286hz.hdf5"
            n = write_broad(h5, args.hours)
        elif args.format == "csv":
            h5 = tmp / "long_286hz.csv"
            n = write_csv(h5, args.hours)
        elif args.format == "ros2":
            h5 = tmp / "long_286hz.mcap"
            n = write_ros2(h5, args.hours)
        elif args.format == "mcap":
            h5 = tmp / "long.mcap"
            n = write_mcap(tmp, args.hours)
        elif args.format == "kitti":
            h5 = tmp / "drive_oxts"
            n = write_kitti(h5, args.hours, args.kitti_rate)
        else:
            if not args.ulog:
                raise SystemExit("--format ulog needs --ulog FILE.ulg (repeated end to end for --hours)")
            h5 = tmp / "long.ulg"
            n = write_ulog(Path(args.ulog), h5, args.hours)
        size = sum(f.stat().st_size for f in h5.rglob("*") if f.is_file()) if h5.is_dir() else h5.stat().st_size
        print(f"wrote {h5} ({n:,} samples, {size / 1e6:.0f} MB) in {time.perf_counter() - t0:.0f} s", flush=True)
        cfg = tmp / "memory.yaml"
        graphs = {
            "broad": MEMORY_GRAPH,
            "csv": CSV_GRAPH,
            "ros2": ROS2_GRAPH,
            "kitti": KITTI_GRAPH,
            "ulog": ULOG_GRAPH,
            "mcap": MCAP_GRAPH,
        }
        cfg.write_text(graphs[args.format].format(path=h5))
        module = {"csv": "csv_source", "ros2": "ros2_bag", "mcap": "mcap_replay"}.get(args.format, args.format)
        py = sys.executable
        rows = [
            (
                "interpreter with fusionkit imported and the C core loaded",
                *child_peak(
                    [
                        py,
                        "-c",
                        f"import fusionkit.runtime, fusionkit.sources.{module}, "
                        "fusionkit.estimators.ekf, fusionkit.native as c; c.library()",
                    ]
                ),
            )
        ]
        print(rows[-1], flush=True)
        rows.append(("fusionkit run, no log", *child_peak([py, "-m", "fusionkit", "run", str(cfg), "-q", "--no-log"])))
        print(rows[-1], flush=True)
        extra = ""
        if not args.skip_log:
            log = tmp / "long.mcap"
            rows.append(
                ("fusionkit run, MCAP log", *child_peak([py, "-m", "fusionkit", "run", str(cfg), "-q", "-o", str(log)]))
            )
            extra = f"; the MCAP log was {log.stat().st_size / 1e6:,.0f} MB"
            print(rows[-1], flush=True)
        print(
            f"\n{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.machine()}, nproc {os.cpu_count()}, Python "
            f"{platform.python_version()}, load average at the end {os.getloadavg()}"
        )
        rate = args.kitti_rate if args.format == "kitti" else 286.0
        if args.format == "ulog":
            print(
                f"`python benchmarks/memory.py --hours {args.hours:g} --format ulog --ulog {args.ulog}`: {n:,} "
                f"sensor_combined rows ({size / 1e6:,.0f} MB ulog){extra}.\n"
            )
        else:
            print(
                f"`python benchmarks/memory.py --hours {args.hours:g} --format {args.format}`: {n:,} samples at "
                f"{rate:g} Hz ({size / 1e6:,.0f} MB {args.format}){extra}.\n"
            )
        print("| process | peak RSS MB | wall s |\n|---|---:|---:|")
        for name, rss_kib, wall in rows:
            print(f"| {name} | {rss_kib / 1024:,.0f} | {wall:,.1f} |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
