"""What logging every stage to MCAP costs, as ratios measured in one run; writes section 7 of speed.md.

Three measurements, each interleaving the runs it compares (this machine is shared: its absolute
speed moves by 2x from one minute to the next, the ratios much less):

1. ``configs/paper_test1.yaml`` with the C backend, ``run_graph`` in this process: the run without a
   log against the run that logs every port (the stage logger's defaults, then the variants that
   chose them: zstd level, the worker thread). Wall time and process CPU time (all threads), medians.
2. One hour at 286 Hz: a synthetic BROAD-format HDF5 trial (``speed.write_broad_hour``), graph
   broad -> tilt_heading -> ekf [c] (``speed.MEMORY_GRAPH``) in the runtime's 1 s windows, without and
   with the log.
3. Throughput of that whole pipeline, logged, against the ekf [c] alone on the same samples (its
   ``process`` on one chunk of all of them, the gyro, accel and tilt_heading's heading computed once
   beforehand), in 1 s windows and in 60 s windows.

The results replace the part of benchmarks/speed.md between the ``log-overhead`` markers (appended
the first time), so the rest of speed.md, written by speed.py, stays as it was.

Usage::

    python3 benchmarks/log_speed.py                  # about 5 minutes; updates benchmarks/speed.md
    python3 benchmarks/log_speed.py --quick --md /tmp/x.md   # a smoke test (6 minutes of data)
    python3 benchmarks/log_speed.py --no-log-only    # the runtime's own cost alone (section 7b, below)

``--no-log-only`` measures what the runtime and the nodes cost without any log, and writes it between the
``runtime-cost`` markers (section 7 stays as its run wrote it): the hour's pipeline without a log against
the ekf [c] alone on the same samples, and ekf [c] fed in the runtime's 1 s windows at 100 Hz
(``speed.fusionkit_runner`` on ``speed.make_data``, as in speed.md section 1) against one chunk, each in
interleaved rounds, by wall and by process CPU time.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import functools
import importlib.util
import math
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
START, END = "<!-- log-overhead:start -->", "<!-- log-overhead:end -->"
RT_START, RT_END = "<!-- runtime-cost:start -->", "<!-- runtime-cost:end -->"


def _speed_module():
    spec = importlib.util.spec_from_file_location("fusionkit_speed_bench", ROOT / "benchmarks" / "speed.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def timed_run(graph, registry, output, logger_kw, chunk=None) -> tuple[float, float, float]:
    """(wall s, CPU s, log MB) of one ``run_graph``; ``logger_kw`` are the StageLogger settings used."""
    import fusionkit.runtime as rt
    from fusionkit.log import StageLogger

    saved = rt.StageLogger
    rt.StageLogger = functools.partial(StageLogger, **logger_kw)
    try:
        w0, c0 = time.perf_counter(), time.process_time()
        summary = rt.run_graph(graph, registry, output, chunk_seconds=chunk, command=["benchmark"])
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    finally:
        rt.StageLogger = saved
    size = summary.output.stat().st_size / 1e6 if output is not None else 0.0
    return wall, cpu, size


def compare(graph, registry, tmp: Path, variants: dict, rounds: int, chunk=None) -> dict[str, dict]:
    """Interleaved rounds of every variant (None: no log); medians of wall and CPU time."""
    res = {name: [] for name in variants}
    for _ in range(rounds):
        for name, kw in variants.items():
            out = None if kw is None else tmp / "bench.mcap"
            res[name].append(timed_run(graph, registry, out, kw or {}, chunk))
    out = {}
    for name, rows in res.items():
        out[name] = {"wall": statistics.median(r[0] for r in rows), "cpu": statistics.median(r[1] for r in rows),
                     "mb": rows[-1][2], "rounds": len(rows)}
    return out


def ekf_alone(graph, registry, repeats: int) -> tuple[int, float]:
    """(samples, best s) of the ekf plugin's ``process`` on one chunk of all samples of the graph's source."""
    from fusionkit.runtime import instantiate

    nodes, _ = instantiate(graph)
    src = nodes["imu"].read(float("inf"))
    heading = nodes["mag_heading"].process({"mag": src["mag"], "accel": src["accel"]}, float("inf"))["heading"]
    inputs = {"gyro": src["gyro"], "accel": src["accel"], "mag_heading": heading}
    best = float("inf")
    for _ in range(repeats):
        est, _ = instantiate(graph)
        t0 = time.perf_counter()
        est["ekf"].process(inputs, float("inf"))
        best = min(best, time.perf_counter() - t0)
    return len(src["gyro"]), best


def byte_floor(log: Path) -> dict[str, float]:
    """What the bytes of a log cost at least: its uncompressed size, and zstd (the default level) and
    CRC-32 throughput measured on its own chunks (the work the writer cannot skip per byte)."""
    import zlib

    import zstandard
    from mcap.reader import make_reader

    from fusionkit.log import writer

    with open(log, "rb") as fh:
        summary = make_reader(fh).get_summary()
        raw = sum(ci.uncompressed_size for ci in summary.chunk_indexes)
        packed = sum(ci.compressed_size for ci in summary.chunk_indexes)
        sample = []
        for ci in summary.chunk_indexes[:16]:
            fh.seek(ci.chunk_start_offset)
            rec = fh.read(ci.chunk_length)
            skip = 9 + 28 + 4 + len(ci.compression) + 8  # record head, times, sizes, crc, compression, length
            sample.append(zstandard.ZstdDecompressor().decompress(rec[skip:], max_output_size=ci.uncompressed_size))
    data = b"".join(sample)
    comp = zstandard.ZstdCompressor(level=writer.DEFAULT_ZSTD_LEVEL)
    t0 = time.process_time()
    for _ in range(3):
        for chunk in sample:
            comp.compress(chunk)
    zstd_rate = 3 * len(data) / (time.process_time() - t0)
    t0 = time.process_time()
    for _ in range(10):
        zlib.crc32(data)
    crc_rate = 10 * len(data) / (time.process_time() - t0)
    return {"raw_mb": raw / 1e6, "packed_mb": packed / 1e6, "zstd_mb_s": zstd_rate / 1e6, "crc_mb_s": crc_rate / 1e6,
            "floor_s": raw / zstd_rate + raw / crc_rate}


def runtime_cost(args, speed) -> str:
    """Section 7b (``--no-log-only``): the pipeline without a log against the ekf alone, and ekf [c] in 1 s
    windows at 100 Hz against one chunk; interleaved rounds, best wall and best CPU of each."""
    from fusionkit.graph import load_graph
    from fusionkit.plugins import Registry
    from fusionkit.runtime import instantiate, run_graph

    started = _dt.datetime.now(_dt.UTC)
    load_before = speed.load()
    registry = Registry.load()
    t100, g100, a100 = speed.make_data(100_000)
    one = speed.fusionkit_runner("ekf", "c", {}, t100, g100, a100)
    win = speed.fusionkit_runner("ekf", "c", {}, t100, g100, a100, 1.0)
    with tempfile.TemporaryDirectory(prefix="fk-rtcost-") as d:
        h5 = Path(d) / "hour.hdf5"
        speed.write_broad_hour(h5, hours=args.hours)
        cfg = Path(d) / "hour.yaml"
        cfg.write_text(speed.MEMORY_GRAPH.format(path=h5))
        hour = load_graph(cfg, registry)
        nodes, _ = instantiate(hour)
        src = nodes["imu"].read(float("inf"))
        heading = nodes["mag_heading"].process({"mag": src["mag"], "accel": src["accel"]}, float("inf"))["heading"]
        inputs = {"gyro": src["gyro"], "accel": src["accel"], "mag_heading": heading}
        samples = len(src["gyro"])
        del nodes, src

        def ekf_alone():
            est, _ = instantiate(hour)
            est["ekf"].process(inputs, float("inf"))

        def pipeline():
            run_graph(hour, registry, None, command=["benchmark"])

        cases = {"ekf [c] alone, one chunk (hour)": ekf_alone, "whole pipeline, no log, 1 s windows (hour)": pipeline,
                 "ekf [c], one chunk (100 Hz)": one, "ekf [c], 1 s windows (100 Hz)": win}
        wall = {k: math.inf for k in cases}
        cpu = {k: math.inf for k in cases}
        summary = run_graph(hour, registry, None, command=["benchmark"])   # warm-up
        for _ in range(args.hour_rounds):
            for k, fn in cases.items():
                w0, c0 = time.perf_counter(), time.process_time()
                fn()
                wall[k] = min(wall[k], time.perf_counter() - w0)
                cpu[k] = min(cpu[k], time.process_time() - c0)
    load_after = speed.load()
    m = speed.machine()
    node_s = ", ".join(f"{k} {v:.2f} s" for k, v in summary.node_seconds.items())
    L = [RT_START, "## 7b. The runtime's own cost, without a log (benchmarks/log_speed.py --no-log-only)", "",
         f"Command: `python3 benchmarks/log_speed.py --no-log-only{' --quick' if args.quick else ''}`, "
         f"{started:%Y-%m-%d %H:%M} UTC. Machine: {m['cpu']}, nproc {m['nproc']} (shared with other work), Python "
         f"{m['python']}, numpy {m['numpy']}. Load (`uptime`): before `{load_before}`; after `{load_after}`. "
         f"Best of {args.hour_rounds} interleaved rounds each, in this process; CPU is the process's CPU time.", "",
         f"Hour: {args.hours:g} h at 286 Hz ({samples:,} samples, synthetic BROAD-format HDF5), broad -> tilt_heading "
         f"-> ekf [c]; the ekf alone is its `process` on one chunk of all samples (the source's streams and "
         f"tilt_heading's headings made beforehand). Time inside each node in the warm-up run: {node_s}. "
         "100 Hz: 100,000 samples of speed.py's synthetic motion, 6D, as in section 1.", "",
         "| run | wall s | samples/s (wall) | CPU s | samples/s (CPU) |", "|---|---:|---:|---:|---:|"]
    ns = {k: (samples if "hour" in k else len(t100)) for k in cases}
    for k in cases:
        L.append(f"| {k} | {wall[k]:.3f} | {ns[k] / wall[k]:,.0f} | {cpu[k]:.3f} | {ns[k] / cpu[k]:,.0f} |")
    pk, ek = "whole pipeline, no log, 1 s windows (hour)", "ekf [c] alone, one chunk (hour)"
    wk, ok = "ekf [c], 1 s windows (100 Hz)", "ekf [c], one chunk (100 Hz)"
    L += ["", "| ratio | wall | CPU | target |", "|---|---:|---:|---|",
          f"| pipeline without a log / ekf alone (throughput) | {wall[ek] / wall[pk]:.3f} | {cpu[ek] / cpu[pk]:.3f} | "
          "~0.7-0.8 (so that the logged pipeline can reach 0.5) |",
          f"| ekf [c] in 1 s windows / one chunk, 100 Hz (throughput) | {wall[ok] / wall[wk]:.3f} | "
          f"{cpu[ok] / cpu[wk]:.3f} | >= 0.70 |", "", RT_END]
    return "\n".join(L) + "\n"


DEFAULT = {}  # the stage logger's defaults
PAPER_VARIANTS = {"no log": None, "log (defaults)": DEFAULT, "log, zstd level 1": {"level": 1},
                  "log, no worker thread": {"background": False}, "log, lz4": {"compression": "lz4"}}


SUMMARY_CHANNELS = ("gyro", "accel", "mag", "reference", "reference_tf", "movement", "heading", "attitude",
                    "attitude_tf", "innovation", "gain")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--md", default=str(ROOT / "benchmarks" / "speed.md"))
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds on paper_test1")
    ap.add_argument("--hour-rounds", type=int, default=2)
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--no-log-only", action="store_true",
                    help="only the runtime's own cost without a log (section 7b); section 7 is left as it is")
    args = ap.parse_args(argv)
    if args.quick:
        args.rounds, args.hour_rounds, args.hours = 2, 1, 0.1
    speed = _speed_module()
    sys.path.insert(0, str(ROOT))
    if args.no_log_only:
        if not any(a.startswith("--hour-rounds") for a in (argv if argv is not None else sys.argv[1:])) and not args.quick:
            args.hour_rounds = 3
        section = runtime_cost(args, speed)
        md = Path(args.md)
        text = md.read_text() if md.exists() else ""
        if RT_START in text and RT_END in text:
            text = text[:text.index(RT_START)] + section.rstrip("\n") + text[text.index(RT_END) + len(RT_END):]
        elif END in text:   # right after section 7
            i = text.index(END) + len(END)
            text = text[:i] + "\n\n" + section.rstrip("\n") + text[i:]
        else:
            text = text.rstrip("\n") + "\n\n" + section
        md.write_text(text)
        print(section)
        return
    from fusionkit.graph import load_graph
    from fusionkit.log import writer
    from fusionkit.plugins import Registry

    started = _dt.datetime.now(_dt.UTC)
    load_before = speed.load()
    registry = Registry.load()
    with tempfile.TemporaryDirectory(prefix="fk-logspeed-") as d:
        tmp = Path(d)
        paper = load_graph(ROOT / "configs" / "paper_test1.yaml", registry, ["bplpo.backend=c", "ekf.backend=c"])
        paper_res = compare(paper, registry, tmp, PAPER_VARIANTS, args.rounds)
        load_mid = speed.load()
        h5 = tmp / "hour.hdf5"
        n = speed.write_broad_hour(h5, hours=args.hours)
        cfg = tmp / "hour.yaml"
        cfg.write_text(speed.MEMORY_GRAPH.format(path=h5))
        hour = load_graph(cfg, registry)
        hour_res = compare(hour, registry, tmp, {"no log": None, "log (defaults)": DEFAULT,
                                                 "log, no worker thread": {"background": False}}, args.hour_rounds)
        floor = byte_floor(tmp / "bench.mcap")
        samples, ekf_s = ekf_alone(hour, registry, 3)
        windows = compare(hour, registry, tmp, {"60 s windows, log": DEFAULT}, args.hour_rounds, chunk=60.0)
        load_after = speed.load()
    finished = _dt.datetime.now(_dt.UTC)

    m = speed.machine()
    L = [START, "## 7. Logging overhead (benchmarks/log_speed.py)", "",
         "The log-writing figures of sections 4 and 5, where they predate this section, were measured with the "
         "first stage logger (one JSON message per record); this section measures the ros2msg/CDR logger.", "",
         f"Written by `benchmarks/log_speed.py` (command: `python3 benchmarks/log_speed.py"
         f"{' --quick' if args.quick else ''}`), {started:%Y-%m-%d %H:%M} to {finished:%H:%M} UTC. "
         f"Machine: {m['cpu']}, nproc {m['nproc']} (shared with other work), Python {m['python']}, numpy {m['numpy']}. "
         f"Load (`uptime`): before `{load_before}`; after paper_test1 `{load_mid}`; after `{load_after}`.", "",
         f"Stage logger defaults: ros2msg/CDR messages, zstd level {writer.DEFAULT_ZSTD_LEVEL}, chunks of "
         f"{writer.DEFAULT_CHUNK_SIZE // 1024} KiB, worker thread {'on' if writer.DEFAULT_BACKGROUND else 'off'}, "
         f"Foxglove transforms at {writer.DEFAULT_TRANSFORM_RATE:g} Hz. Times are medians of interleaved rounds; "
         "CPU is the process's CPU time (all threads), which the machine's load moves less than the wall time.", ""]

    def table(res, base="no log"):
        b = res[base]
        rows = ["| run | wall s | wall ratio | CPU s | CPU ratio | log MB | rounds |", "|---|---:|---:|---:|---:|---:|---:|"]
        for name, r in res.items():
            rows.append(f"| {name} | {r['wall']:.2f} | {r['wall'] / b['wall']:.2f} | {r['cpu']:.2f} | "
                        f"{r['cpu'] / b['cpu']:.2f} | {r['mb']:.1f} | {r['rounds']} |")
        return rows

    L += ["### paper_test1, C backend (580 s of simulated data, 29,000 IMU samples, every port logged)", ""]
    L += table(paper_res) + [""]
    L += [f"### {args.hours:g} h at 286 Hz ({n:,} samples), broad -> tilt_heading -> ekf [c], 1 s windows", ""]
    L += table(hour_res) + [""]
    logged = hour_res["log (defaults)"]
    alone = samples / ekf_s
    rows = [("ekf [c] alone, one chunk", alone),
            ("whole pipeline, no log, 1 s windows", samples / hour_res["no log"]["wall"]),
            ("whole pipeline -> MCAP, 1 s windows", samples / logged["wall"]),
            ("whole pipeline -> MCAP, 60 s windows", samples / windows["60 s windows, log"]["wall"])]
    L += ["### Whole pipeline against the ekf alone (same samples)", "",
          "| run | samples/s | ratio to ekf alone |", "|---|---:|---:|"]
    L += [f"| {name} | {v:,.0f} | {v / alone:.3f} |" for name, v in rows] + [""]
    pr, hr = paper_res["log (defaults)"], hour_res["log (defaults)"]
    L += ["### Targets", "", "| target | measured | required | met |", "|---|---:|---:|:--:|"]
    for label, value, need, le in (
            ("paper_test1: logged / unlogged wall", pr["wall"] / paper_res["no log"]["wall"], 1.2, True),
            ("paper_test1: logged / unlogged CPU", pr["cpu"] / paper_res["no log"]["cpu"], 1.2, True),
            (f"{args.hours:g} h at 286 Hz: logged / unlogged wall", hr["wall"] / hour_res["no log"]["wall"], 1.2, True),
            (f"{args.hours:g} h at 286 Hz: logged / unlogged CPU", hr["cpu"] / hour_res["no log"]["cpu"], 1.2, True),
            ("pipeline -> MCAP (1 s windows) / ekf alone", rows[2][1] / alone, 0.5, False),
            ("pipeline -> MCAP (60 s windows) / ekf alone", rows[3][1] / alone, 0.5, False)):
        ok = value <= need if le else value >= need
        L.append(f"| {label} | {value:.2f} | {'<=' if le else '>='} {need} | {'yes' if ok else 'NO'} |")
    nolog = hour_res["no log"]
    L += ["", f"Where the hour's logging time goes: the log holds {floor['raw_mb']:,.0f} MB of MCAP records "
          f"({floor['raw_mb'] * 1e6 / n:,.0f} bytes per sample over its {len(SUMMARY_CHANNELS)} channels) that "
          f"compress to {floor['packed_mb']:,.0f} MB; measured here on the log's own chunks, zstd at the default "
          f"level compresses {floor['zstd_mb_s']:,.0f} MB/s and CRC-32 runs at {floor['crc_mb_s']:,.0f} MB/s, so "
          f"those two alone cost {floor['floor_s']:.2f} s of CPU, {floor['floor_s'] / nolog['cpu']:.0%} of the "
          f"unlogged run's {nolog['cpu']:.2f} s, before a byte is copied or written. The whole pipeline without a "
          f"log is already at {rows[1][1] / alone:.2f} of the ekf alone: that target is the runtime's per-window "
          "cost, not the log's.", "", END]
    section = "\n".join(L) + "\n"
    md = Path(args.md)
    text = md.read_text() if md.exists() else ""
    if START in text and END in text:
        text = text[:text.index(START)] + section.rstrip("\n") + text[text.index(END) + len(END):]
    else:
        text = text.rstrip("\n") + "\n\n" + section
    md.write_text(text)
    print(section)


if __name__ == "__main__":
    main()
