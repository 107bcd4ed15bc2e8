"""What logging every stage to MCAP costs, as ratios measured in one run; writes section 7 of speed.md.

Three measurements, each interleaving the runs it compares (this machine is shared: its absolute
speed moves by 2x from one minute to the next, the ratios much less):

1. ``configs/paper_test1.yaml`` with the C backend, ``run_graph`` in this process: the run without a
   log against the run that logs every port (the stage logger's defaults, then the variants that
   chose them: the chunk filler, the worker thread, codec and level). Wall time, process CPU time (all
   threads) and the CPU time of the nodes' thread (the one the run waits for), medians; and, inside
   the logger, the nodes' thread's CPU in ``log_outputs`` (the runtime's hand-over of a node's window: staging, each chunk's time check and hand-over) and the
   worker's CPU (filling, compressing, checksumming and writing the chunks).
2. One hour at 286 Hz: a synthetic BROAD-format HDF5 trial (``speed.write_broad_hour``), graph
   broad -> tilt_heading -> ekf [c] (``speed.MEMORY_GRAPH``) in the runtime's 1 s windows, without and
   with the log; then codecs and levels measured on that log's own chunks (CPU throughput, size).
3. Throughput of that whole pipeline, logged, against the ekf [c] alone on the same samples (its
   ``process`` on one chunk of all of them, the gyro, accel and tilt_heading's heading computed once
   beforehand), in 1 s windows and in 60 s windows.

Every logged run writes a fresh file: the previous round's log is deleted before the clock starts
(replacing a log of hundreds of MB costs the file system's unlink, which is not the logger's work).
``--profile`` instead prints cProfile's top functions of the nodes' thread and of the worker thread for
one logged run of the hour graph (``--hours`` of it).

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
    python3 benchmarks/log_speed.py --profile --hours 0.25   # where the log's time goes, per thread
"""

from __future__ import annotations

import argparse
import datetime as _dt
import functools
import importlib.util
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
START, END = "<!-- log-overhead:start -->", "<!-- log-overhead:end -->"
RT_START, RT_END = "<!-- runtime-cost:start -->", "<!-- runtime-cost:end -->"


def _speed_module():
    spec = importlib.util.spec_from_file_location("fusionkit_speed_bench", ROOT / "benchmarks" / "speed.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class _ThreadClock:
    """CPU time spent inside the logger: the nodes' thread in ``log_outputs`` (the runtime's hand-over of a
    node's window, which flushes chunks; ``log`` calls it too), the worker
    thread in ``_build_chunk`` (layout, fill, compress, CRC, write), measured with ``time.thread_time``."""

    def __init__(self) -> None:
        self.main = self.worker = 0.0

    def install(self):
        import threading

        from fusionkit.log import writer

        saved = {name: getattr(writer.StageLogger, name) for name in ("log_outputs", "_build_chunk")}

        def wrap(name):
            orig = saved[name]

            def timed(logger, *a, **kw):
                c0 = time.thread_time()
                try:
                    return orig(logger, *a, **kw)
                finally:
                    dt = time.thread_time() - c0
                    if threading.current_thread() is threading.main_thread():
                        if name == "log_outputs":
                            self.main += dt
                    else:
                        self.worker += dt

            return timed

        for name in saved:
            setattr(writer.StageLogger, name, wrap(name))
        return lambda: [setattr(writer.StageLogger, n, f) for n, f in saved.items()]


class _NullLogger:
    """A stage logger that writes nothing: with it the runtime computes every port (as for a log) and hands
    each node's window to ``log_outputs``, which returns at once; ``output`` is never created."""

    def __init__(self, path, *a, **kw) -> None:
        self.written = Path(path)

    def log(self, topic, chunk) -> None:
        return None

    def log_outputs(self, topics, outs) -> None:
        return None

    def close(self, summary=None):
        return self.written


def timed_run(graph, registry, output, logger_kw, chunk=None) -> dict[str, float]:
    """Wall s, CPU s (all threads), the nodes' thread's CPU s, log MB and the logger's thread CPU of one
    ``run_graph``; ``logger_kw`` are the StageLogger settings used."""
    import fusionkit.log as fl
    import fusionkit.runtime as rt
    from fusionkit.log import StageLogger

    if output is not None:
        output.unlink(missing_ok=True)
    # run_graph imports the logger when it opens a log (a run without one imports none): the module's name is
    # what it finds then
    saved = fl.StageLogger
    logger_kw = dict(logger_kw)
    cls = _NullLogger if logger_kw.pop("_null", False) else StageLogger
    fl.StageLogger = functools.partial(cls, **logger_kw)
    clock = _ThreadClock()
    restore = clock.install()
    try:
        w0, c0, m0 = time.perf_counter(), time.process_time(), time.thread_time()
        summary = rt.run_graph(graph, registry, output, chunk_seconds=chunk, command=["benchmark"])
        wall, cpu, main = time.perf_counter() - w0, time.process_time() - c0, time.thread_time() - m0
    finally:
        restore()
        fl.StageLogger = saved
    size = summary.output.stat().st_size / 1e6 if output is not None and summary.output.exists() else 0.0
    return {"wall": wall, "cpu": cpu, "main": main, "mb": size, "log_main": clock.main, "worker": clock.worker}


def compare(graph, registry, tmp: Path, variants: dict, rounds: int, chunk=None) -> dict[str, dict]:
    """Interleaved rounds of every variant (None: no log); the median of each figure."""
    res = {name: [] for name in variants}
    for _ in range(rounds):
        for name, kw in variants.items():
            out = None if kw is None else tmp / "bench.mcap"
            res[name].append(timed_run(graph, registry, out, kw or {}, chunk))
    return {
        name: {k: statistics.median(r[k] for r in rows) for k in rows[0]} | {"rounds": len(rows)}
        for name, rows in res.items()
    }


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


def log_chunks(log: Path, limit: int = 24) -> tuple[list[bytes], float, float]:
    """Up to ``limit`` of a log's chunks, decompressed (from its middle), and its uncompressed and
    compressed chunk bytes in MB."""
    import zstandard
    from mcap.reader import make_reader

    with open(log, "rb") as fh:
        summary = make_reader(fh).get_summary()
        cis = summary.chunk_indexes
        raw = sum(ci.uncompressed_size for ci in cis)
        packed = sum(ci.compressed_size for ci in cis)
        sample = []
        for ci in cis[len(cis) // 2 : len(cis) // 2 + limit]:
            fh.seek(ci.chunk_start_offset)
            rec = fh.read(ci.chunk_length)
            skip = 9 + 28 + 4 + len(ci.compression) + 8  # record head, times, sizes, crc, compression, length
            data = rec[skip:]
            if ci.compression == "zstd":
                data = zstandard.ZstdDecompressor().decompress(data, max_output_size=ci.uncompressed_size)
            sample.append(data)
    return sample, raw / 1e6, packed / 1e6


def worker_split(graph, registry, output: Path) -> dict[str, float]:
    """One logged run with the defaults, the worker's CPU time per step (``time.thread_time`` around the
    filler, the compressor, the CRC and the file write) and the nodes' thread's in ``log_outputs``."""
    import threading
    import types
    import zlib

    import fusionkit.runtime as rt
    from fusionkit.log import writer

    acc = dict.fromkeys(("layout", "fill", "compress", "crc", "write", "log"), 0.0)

    def timed(name, f):
        def g(*a, **kw):
            c0 = time.thread_time()
            try:
                return f(*a, **kw)
            finally:
                if name == "log" or threading.current_thread() is not threading.main_thread():
                    acc[name] += time.thread_time() - c0

        return g

    saved_init, saved_log, saved_zlib = writer.StageLogger.__init__, writer.StageLogger.log_outputs, writer.zlib

    def init(logger, *a, **kw):
        saved_init(logger, *a, **kw)
        logger._compress, logger._fill = timed("compress", logger._compress), timed("fill", logger._fill)
        logger._write, logger._layout = timed("write", logger._write), timed("layout", logger._layout)

    writer.StageLogger.__init__, writer.StageLogger.log_outputs = init, timed("log", saved_log)
    writer.zlib = types.SimpleNamespace(crc32=timed("crc", zlib.crc32))
    try:
        output.unlink(missing_ok=True)
        rt.run_graph(graph, registry, output, command=["benchmark"])
    finally:
        writer.StageLogger.__init__, writer.StageLogger.log_outputs, writer.zlib = saved_init, saved_log, saved_zlib
    return acc


def bytes_per_sample(log: Path, samples: int) -> list[tuple[str, float]]:
    """What the log's bytes are, per IMU sample: the parts of the chunks' Message records (counted from
    the summary's message counts and each channel's fixed message layout: a port's channel, a node message
    of stage log 4, a Foxglove transform), the message indexes, the compressed chunks and the file; and,
    computed from the same counts, what the stage log 3 layout (one message per port and record) weighed."""
    import json

    from mcap.reader import make_reader

    from fusionkit.log import foxglove, writer

    with open(log, "rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = summary.statistics.channel_message_counts
    head = cdr = t = fields = tf = 0
    per_port_msgs = 0  # the records as stage log 3 messages: one per port and record
    per_port_fields = 0
    tf_msgs = 0
    for cid, ch in summary.channels.items():
        m = counts.get(cid, 0)
        head += 31 * m
        cdr += 4 * m
        if ch.metadata.get("ports"):  # a node message: t and every port's fields
            ports = json.loads(ch.metadata["ports"])
            k = sum(len(p["fields"]) for p in ports)
            t += 8 * m
            fields += 8 * k * m
            per_port_msgs += len(ports) * m
            per_port_fields += k * m
        elif ch.metadata.get("fields"):
            k = len(json.loads(ch.metadata["fields"]))
            t += 8 * m
            fields += 8 * k * m
            per_port_msgs += m
            per_port_fields += k * m
        else:  # a Foxglove transform: stamp, frame names, translation, rotation after the encapsulation
            node = ch.metadata.get("child_frame_id", "x/body_frd").split("/")[0]
            tf += (foxglove.transform_dtype(foxglove.NAV_FRAME, foxglove.body_frame(node), False)[0].itemsize - 4) * m
            tf_msgs += m
    index = sum(ci.message_index_length for ci in summary.chunk_indexes)
    packed = sum(ci.compressed_size for ci in summary.chunk_indexes)
    records = head + cdr + t + fields + tf
    # stage log 3: each port's record its own message (head, encapsulation, t, its fields); transforms as they are
    per_port = per_port_msgs * (31 + 4 + 8) + 8 * per_port_fields + tf_msgs * (31 + 4) + tf
    per_port_index = 16 * (per_port_msgs + tf_msgs)
    per = 1.0 / samples
    return [
        ("Message record heads (opcode, length, channel, sequence, log and publish time: 31 bytes)", head * per),
        ("CDR encapsulation (4 bytes a message)", cdr * per),
        ("`t` of each record message", t * per),
        ("the fields", fields * per),
        ("Foxglove transforms' payload", tf * per),
        ("**chunk records, uncompressed**", records * per),
        ("message indexes (16 bytes a message, uncompressed, beside the chunks)", index * per),
        (f"chunks as written ({codec_name(writer.DEFAULT_COMPRESSION)})", packed * per),
        ("**the file**", log.stat().st_size * per),
        ("computed: the same records in stage log 3's layout (one message per port and record)", per_port * per),
        ("computed: their message indexes", per_port_index * per),
    ]


def channel_topics(log: Path) -> list[str]:
    """The topics of a log's channels that hold messages."""
    from mcap.reader import make_reader

    with open(log, "rb") as fh:
        summary = make_reader(fh).get_summary()
    counts = summary.statistics.channel_message_counts
    return sorted(ch.topic for cid, ch in summary.channels.items() if counts.get(cid, 0))


def codec_name(compression: str) -> str:
    from fusionkit.log import writer

    if compression == "zstd":
        return f"zstd level {writer.DEFAULT_ZSTD_LEVEL}"
    return compression or "no compression"


def codec_table(sample: list[bytes]) -> list[tuple[str, float, float]]:
    """(codec, MB/s of CPU time, compressed / raw) on the given chunks, one call per chunk as the writer
    makes them, best of 3; CRC-32 alongside (ratio 0)."""
    import zlib

    import zstandard

    levels = (-50, -20, -7, -5, -3, -1, 1, 3)
    codecs = [(f"zstd level {lv}", zstandard.ZstdCompressor(level=lv).compress) for lv in levels]
    try:
        import lz4.frame

        codecs.append(("lz4 (frame, default)", lz4.frame.compress))
    except ImportError:
        pass
    codecs.append(("CRC-32 (zlib)", lambda d: b""))
    from fusionkit.log import _native, chunk

    if chunk.c_available() and _native.crc32_accelerated():
        codecs.append(("CRC-32 (the log's library, carry-less multiplication)", lambda d: b""))
    raw = sum(len(c) for c in sample)
    out = []
    for name, f in codecs:
        best = float("inf")
        for _ in range(3):
            t0 = time.thread_time()
            if name == "CRC-32 (zlib)":
                packed = [zlib.crc32(c) for c in sample]
            elif name.startswith("CRC"):
                packed = [_native.crc32(c) for c in sample]
            else:
                packed = sum(len(f(c)) for c in sample)
            best = min(best, time.thread_time() - t0)
        out.append((name, raw / best / 1e6, packed / raw if isinstance(packed, int) else 0.0))
    return out


def gil_table(sample: list[bytes], tmp: Path, seconds: float = 0.3) -> list[tuple[str, float]]:
    """Whether each of the worker's byte-crunching calls releases the GIL: how fast a pure-Python loop runs
    on another thread while the call repeats (on these chunks), against the same loop while that thread
    sleeps, best of 3. A call that holds the GIL leaves the loop about nothing (ratio near 0); one that
    releases it leaves the loop its core (near 1 on a free core, less on a loaded machine)."""
    import threading

    import zstandard

    from fusionkit.log import _native, chunk

    data = b"".join(sample)
    out = tmp / "gil.bin"
    steps: list[tuple[str, Any]] = []
    if chunk.c_available():
        steps.append(
            (
                "a ctypes call into the log's library (fk_log_crc32; fk_fill_chunk is called alike)",
                lambda: _native.crc32(data),
            )
        )
    steps.append((f"zstd level {-3} compress", lambda: zstandard.ZstdCompressor(level=-3).compress(data)))
    try:
        import lz4.frame

        steps.append(("lz4 frame compress", lambda: lz4.frame.compress(data)))
    except ImportError:
        pass

    def write():
        with open(out, "wb", buffering=0) as fh:
            os.writev(fh.fileno(), [data])

    if hasattr(os, "writev"):
        steps.append(("os.writev of the chunks to a file", write))
    ints = [(i * 2654435761) % 2**30 for i in range(300_000)]
    steps.append(("for scale: a C call that holds the GIL (`sorted` of 300,000 ints)", lambda: sorted(ints)))

    def loop_rate(busy) -> float:
        stop = threading.Event()
        th = threading.Thread(target=busy, args=(stop,))
        th.start()
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for _ in range(1000):
                n += 1
        rate = n / (time.perf_counter() - t0)
        stop.set()
        th.join()
        return rate

    def sleeper(stop):
        stop.wait()

    rows = []
    for name, step in steps:

        def busy(stop, step=step):
            while not stop.is_set():
                step()

        best = 0.0
        for _ in range(3):
            idle = loop_rate(sleeper)
            best = max(best, loop_rate(busy) / idle)
        rows.append((name, best))
    out.unlink(missing_ok=True)
    return rows


def profile(hours: float, top: int = 20) -> None:
    """cProfile of one logged run of the hour graph: the nodes' thread, then the worker thread, each by its
    own CPU time (``time.thread_time``: a wall clock would count the waits for the GIL after each call
    that released it as that call's time)."""
    import cProfile
    import pstats
    import threading

    from fusionkit.graph import load_graph
    from fusionkit.log import writer
    from fusionkit.plugins import Registry
    import fusionkit.runtime as rt

    speed = _speed_module()
    registry = Registry.load()
    worker = cProfile.Profile(time.thread_time)
    orig = writer.StageLogger._build_chunk

    def build(logger, *a):
        if threading.current_thread() is threading.main_thread():
            return orig(logger, *a)
        worker.enable()
        try:
            return orig(logger, *a)
        finally:
            worker.disable()

    with tempfile.TemporaryDirectory(prefix="fk-logprof-") as d:
        tmp = Path(d)
        n = speed.write_broad_hour(tmp / "hour.hdf5", hours=hours)
        (tmp / "hour.yaml").write_text(speed.MEMORY_GRAPH.format(path=tmp / "hour.hdf5"))
        graph = load_graph(tmp / "hour.yaml", registry)
        writer.StageLogger._build_chunk = build
        main = cProfile.Profile(time.thread_time)
        try:
            main.enable()
            summary = rt.run_graph(graph, registry, tmp / "run.mcap", command=["profile"])
            main.disable()
        finally:
            writer.StageLogger._build_chunk = orig
        print(
            f"{n:,} samples; log {summary.output.stat().st_size / 1e6:.1f} MB; "
            f"log writing on the nodes' thread {summary.log_seconds:.2f} s (wall)\n\n## the nodes' thread"
        )
        pstats.Stats(main).sort_stats("tottime").print_stats(top)
        print("## the worker thread")
        pstats.Stats(worker).sort_stats("tottime").print_stats(top)


def runtime_cost(args, speed) -> str:
    """Section 7b (``--no-log-only``): the pipeline without a log against the ekf alone, and ekf [c] in 1 s
    windows at 100 Hz against one chunk; interleaved rounds, best wall and best CPU of each."""
    import numpy as np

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

        # the same samples in the runtime's 1 s windows: on a loaded machine the one-chunk run (outputs of
        # hundreds of MB) slows down more than any windowed run, which flatters the ratio to it
        t_all = inputs["gyro"].t
        edges = np.searchsorted(t_all, np.arange(float(t_all[0]), float(t_all[-1]) + 1.0, 1.0))
        edges = np.append(edges, len(t_all))
        windows = [
            ({k: c.slice(i, j) for k, c in inputs.items()}, float(t_all[min(j, len(t_all) - 1)]))
            for i, j in zip(edges[:-1], edges[1:])
            if j > i
        ]

        def ekf_windows():
            est, _ = instantiate(hour)
            for ins, t_end in windows:
                est["ekf"].process(ins, t_end)

        def pipeline():
            run_graph(hour, registry, None, command=["benchmark"])

        cases = {
            "ekf [c] alone, one chunk (hour)": ekf_alone,
            "ekf [c] alone, 1 s windows (hour)": ekf_windows,
            "whole pipeline, no log, 1 s windows (hour)": pipeline,
            "ekf [c], one chunk (100 Hz)": one,
            "ekf [c], 1 s windows (100 Hz)": win,
        }
        wall = {k: math.inf for k in cases}
        cpu = {k: math.inf for k in cases}
        summary = run_graph(hour, registry, None, command=["benchmark"])  # warm-up
        for _ in range(args.hour_rounds):
            for k, fn in cases.items():
                w0, c0 = time.perf_counter(), time.process_time()
                fn()
                wall[k] = min(wall[k], time.perf_counter() - w0)
                cpu[k] = min(cpu[k], time.process_time() - c0)
    load_after = speed.load()
    m = speed.machine()
    node_s = ", ".join(f"{k} {v:.2f} s" for k, v in summary.node_seconds.items())
    L = [
        RT_START,
        "## 7b. The runtime's own cost, without a log (benchmarks/log_speed.py --no-log-only)",
        "",
        f"Command: `python3 benchmarks/log_speed.py --no-log-only{' --quick' if args.quick else ''}`, "
        f"{started:%Y-%m-%d %H:%M} UTC. Machine: {m['cpu']}, nproc {m['nproc']} (shared with other work), Python "
        f"{m['python']}, numpy {m['numpy']}. Load (`uptime`): before `{load_before}`; after `{load_after}`. "
        f"Best of {args.hour_rounds} interleaved rounds each, in this process; CPU is the process's CPU time.",
        "",
        f"Hour: {args.hours:g} h at 286 Hz ({samples:,} samples, synthetic BROAD-format HDF5), broad -> tilt_heading "
        f"-> ekf [c]; the ekf alone is its `process` on one chunk of all samples (the source's streams and "
        f"tilt_heading's headings made beforehand). Time inside each node in the warm-up run: {node_s}. "
        "100 Hz: 100,000 samples of speed.py's synthetic motion, 6D, as in section 1.",
        "",
        "| run | wall s | samples/s (wall) | CPU s | samples/s (CPU) |",
        "|---|---:|---:|---:|---:|",
    ]
    ns = {k: (samples if "hour" in k else len(t100)) for k in cases}
    for k in cases:
        L.append(f"| {k} | {wall[k]:.3f} | {ns[k] / wall[k]:,.0f} | {cpu[k]:.3f} | {ns[k] / cpu[k]:,.0f} |")
    pk, ek = "whole pipeline, no log, 1 s windows (hour)", "ekf [c] alone, one chunk (hour)"
    ewk = "ekf [c] alone, 1 s windows (hour)"
    wk, ok = "ekf [c], 1 s windows (100 Hz)", "ekf [c], one chunk (100 Hz)"
    L += [
        "",
        "| ratio | wall | CPU | target |",
        "|---|---:|---:|---|",
        f"| pipeline without a log / ekf alone (throughput) | {wall[ek] / wall[pk]:.3f} | {cpu[ek] / cpu[pk]:.3f} | "
        "~0.7-0.8 (so that the logged pipeline can reach 0.5) |",
        f"| pipeline without a log / ekf alone in 1 s windows (throughput) | {wall[ewk] / wall[pk]:.3f} | "
        f"{cpu[ewk] / cpu[pk]:.3f} | (the same, against a denominator that the load moves less) |",
        f"| ekf [c] in 1 s windows / one chunk, 100 Hz (throughput) | {wall[ok] / wall[wk]:.3f} | "
        f"{cpu[ok] / cpu[wk]:.3f} | >= 0.70 |",
        "",
        RT_END,
    ]
    return "\n".join(L) + "\n"


DEFAULT = {}  # the stage logger's defaults
NULL = {"_null": True}  # a logger whose log() does nothing: what computing every port costs the graph
PAPER_VARIANTS = {
    "no log": None,
    "every port computed, none logged": NULL,
    "log (defaults)": DEFAULT,
    "log, numpy filler": {"filler": "numpy"},
    "log, no worker thread": {"background": False},
    "log, zstd level -3": {"compression": "zstd", "level": -3},
    "log, zstd level -20": {"compression": "zstd", "level": -20},
    "log, lz4": {"compression": "lz4"},
    "log, chunks of 1 MiB": {"chunk_size": 1 << 20},
}
HOUR_VARIANTS = {
    "no log": None,
    "every port computed, none logged": NULL,
    "log (defaults)": DEFAULT,
    "log, numpy filler": {"filler": "numpy"},
    "log, no worker thread": {"background": False},
    "log, zstd level -3": {"compression": "zstd", "level": -3},
    "log, zstd level -5": {"compression": "zstd", "level": -5},
    "log, zstd level -20": {"compression": "zstd", "level": -20},
    "log, lz4": {"compression": "lz4"},
    "log, chunks of 1 MiB": {"chunk_size": 1 << 20},
}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--md", default=str(ROOT / "benchmarks" / "speed.md"))
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds on paper_test1")
    ap.add_argument("--hour-rounds", type=int, default=3)
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument(
        "--no-log-only",
        action="store_true",
        help="only the runtime's own cost without a log (section 7b); section 7 is left as it is",
    )
    ap.add_argument("--profile", action="store_true", help="cProfile of both threads for one logged run, no table")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    if args.profile:
        profile(args.hours)
        return
    if args.quick:
        args.rounds, args.hour_rounds, args.hours = 2, 1, 0.1
    speed = _speed_module()
    if args.no_log_only:
        section = runtime_cost(args, speed)
        md = Path(args.md)
        text = md.read_text() if md.exists() else ""
        if RT_START in text and RT_END in text:
            text = text[: text.index(RT_START)] + section.rstrip("\n") + text[text.index(RT_END) + len(RT_END) :]
        elif END in text:  # right after section 7
            i = text.index(END) + len(END)
            text = text[:i] + "\n\n" + section.rstrip("\n") + text[i:]
        else:
            text = text.rstrip("\n") + "\n\n" + section
        md.write_text(text)
        print(section)
        return
    from fusionkit.graph import load_graph
    from fusionkit.log import chunk as log_chunk
    from fusionkit.log import writer
    from fusionkit.plugins import Registry

    command = "python3 " + " ".join(["benchmarks/log_speed.py"] + (argv if argv is not None else sys.argv[1:]))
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
        hour_res = compare(hour, registry, tmp, HOUR_VARIANTS, args.hour_rounds)
        split = worker_split(hour, registry, tmp / "bench.mcap")  # the defaults' log, for its chunks too
        parts = bytes_per_sample(tmp / "bench.mcap", n)
        n_channels = channel_topics(tmp / "bench.mcap")
        sample, raw_mb, packed_mb = log_chunks(tmp / "bench.mcap")
        codecs = codec_table(sample)
        gil = gil_table(sample, tmp)
        samples, ekf_s = ekf_alone(hour, registry, 3)
        windows = compare(hour, registry, tmp, {"60 s windows, log": DEFAULT}, args.hour_rounds, chunk=60.0)
        load_after = speed.load()
    finished = _dt.datetime.now(_dt.UTC)

    m = speed.machine()
    L = [
        START,
        "## 7. Logging overhead (benchmarks/log_speed.py)",
        "",
        f"Written by `benchmarks/log_speed.py` (command: `{command}`), {started:%Y-%m-%d %H:%M} to "
        f"{finished:%H:%M} UTC. Machine: {m['cpu']}, nproc {m['nproc']} (shared with other work), Python "
        f"{m['python']}, numpy {m['numpy']}, niceness {os.nice(0)}. Load (`uptime`): before `{load_before}`; after paper_test1 "
        f"`{load_mid}`; after `{load_after}`.",
        "",
        f"Stage logger defaults: stage log format {writer.LOG_VERSION} (ros2msg/CDR messages; from format 4 on "
        "one message per node and time for the ports of a node that share their times), "
        f"{codec_name(writer.DEFAULT_COMPRESSION)}, chunks of "
        f"{writer.DEFAULT_CHUNK_SIZE // 1024} KiB, worker thread {'on' if writer.DEFAULT_BACKGROUND else 'off'}, "
        f"Foxglove transforms at {writer.DEFAULT_TRANSFORM_RATE:g} Hz, chunk filler "
        f"{'C core' if log_chunk.c_available() else 'numpy (the C core did not load)'}. Times are medians of "
        "interleaved rounds. *CPU* is the process's CPU time (all threads); *nodes' thread* the CPU time of "
        "the thread that runs the graph, which the run waits for (the worker's share overlaps it on the "
        "second core); *log main* the part of it spent in the logger's `log_outputs` (the runtime's hand-over of each node's window: staging, each chunk's time "
        "check and hand-over, and the chunk's layout and bytes too without the worker or with the numpy "
        "filler); *every port computed, none logged*: a logger that drops every window, so the graph computes "
        "the ports only a log reads (without a log only the wired ones); *worker* "
        "the worker thread's CPU time (layout, fill, compress, CRC, write). On a loaded machine the wall ratio "
        "moves most: two threads wait for two cores that other jobs also want.",
        "",
    ]

    def table(res, base="no log"):
        b = res[base]
        rows = [
            "| run | wall s | wall ratio | CPU s | CPU ratio | nodes' thread s | ratio | log main s | "
            "worker s | log MB | rounds |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for name, r in res.items():
            rows.append(
                f"| {name} | {r['wall']:.2f} | {r['wall'] / b['wall']:.2f} | {r['cpu']:.2f} | "
                f"{r['cpu'] / b['cpu']:.2f} | {r['main']:.2f} | {r['main'] / b['main']:.2f} | "
                f"{r['log_main']:.2f} | {r['worker']:.2f} | {r['mb']:.1f} | {r['rounds']} |"
            )
        return rows

    L += ["### paper_test1, C backend (580 s of simulated data, 29,000 IMU samples, every port logged)", ""]
    L += table(paper_res) + [""]
    L += [f"### {args.hours:g} h at 286 Hz ({n:,} samples), broad -> tilt_heading -> ekf [c], 1 s windows", ""]
    L += table(hour_res) + [""]
    L += [
        f"Codecs on {len(sample)} chunks of that log ({sum(map(len, sample)) / 1e6:.1f} MB uncompressed; the "
        f"whole log: {raw_mb:,.0f} MB of chunk records, {raw_mb * 1e6 / n:,.0f} bytes per sample over its "
        f"{len(n_channels)} channels ({', '.join(n_channels)}), {packed_mb:,.0f} MB as written with the defaults' "
        f"{codec_name(writer.DEFAULT_COMPRESSION)}), one call per chunk, CPU time, "
        "best of 3:",
        "",
        "| codec | MB/s | compressed / raw |",
        "|---|---:|---:|",
    ]
    L += [
        f"| {name} | {rate:,.0f} | {ratio:.3f} |" if ratio else f"| {name} | {rate:,.0f} | - |"
        for name, rate, ratio in codecs
    ] + [""]
    L += [
        f"That log's bytes per IMU sample ({n:,} samples; the computed rows are arithmetic on the same message "
        "counts, not a log written that way):",
        "",
        "| part | bytes / sample |",
        "|---|---:|",
    ]
    L += [f"| {name} | {v:,.0f} |" for name, v in parts] + [""]
    L += [
        "Whether the worker's byte-crunching calls release the GIL (on the same chunks): the speed of a pure-Python "
        "loop on another thread while the call repeats, against that loop while the other thread sleeps, best of "
        "3 (near 0: the call holds the GIL; near 1 on a free core: it releases it):",
        "",
        "| call | loop speed while it runs / alone |",
        "|---|---:|",
    ]
    L += [f"| {name} | {ratio:.2f} |" for name, ratio in gil] + [""]
    L += [
        "Where the worker's CPU time goes, in one more logged run of the hour with the defaults "
        "(`time.thread_time` around each step; the nodes' thread's time in `log_outputs` for comparison):",
        "",
        "| step | CPU s |",
        "|---|---:|",
    ]
    L += [
        f"| {name} | {split[key]:.2f} |"
        for key, name in (
            ("layout", "layout (the blocks of each chunk, its message index heads, the Foxglove rows)"),
            ("fill", "fill (C, `fk_fill_chunk`: the records and, carry-less, their CRC-32)"),
            ("compress", f"compress ({codec_name(writer.DEFAULT_COMPRESSION)})"),
            ("crc", "CRC-32 by zlib (where the filler gave none)"),
            ("write", "write (file, one call a chunk)"),
            ("log", "nodes' thread: `log_outputs` (staging, the time check and hand-over of each chunk)"),
        )
    ] + [""]
    logged = hour_res["log (defaults)"]
    alone = samples / ekf_s
    rows = [
        ("ekf [c] alone, one chunk", alone),
        ("whole pipeline, no log, 1 s windows", samples / hour_res["no log"]["wall"]),
        ("whole pipeline -> MCAP, 1 s windows", samples / logged["wall"]),
        ("whole pipeline -> MCAP, 60 s windows", samples / windows["60 s windows, log"]["wall"]),
    ]
    L += [
        "### Whole pipeline against the ekf alone (same samples)",
        "",
        "| run | samples/s | ratio to ekf alone |",
        "|---|---:|---:|",
    ]
    L += [f"| {name} | {v:,.0f} | {v / alone:.3f} |" for name, v in rows] + [""]
    pr, hr = paper_res["log (defaults)"], hour_res["log (defaults)"]
    nl = hour_res["every port computed, none logged"]
    pn, hn = paper_res["no log"], hour_res["no log"]
    L += ["### Targets", "", "| target | measured | required | met |", "|---|---:|---:|:--:|"]
    for label, value, need, le in (
        ("paper_test1: logged / unlogged wall", pr["wall"] / pn["wall"], 1.2, True),
        ("paper_test1: logged / unlogged nodes' thread CPU", pr["main"] / pn["main"], 1.2, True),
        ("paper_test1: logged / unlogged CPU, all threads", pr["cpu"] / pn["cpu"], 1.2, True),
        (f"{args.hours:g} h at 286 Hz: logged / unlogged wall", hr["wall"] / hn["wall"], 1.2, True),
        (f"{args.hours:g} h at 286 Hz: logged / unlogged nodes' thread CPU", hr["main"] / hn["main"], 1.2, True),
        (f"{args.hours:g} h at 286 Hz: logged / unlogged CPU, all threads", hr["cpu"] / hn["cpu"], 1.2, True),
        ("pipeline -> MCAP (1 s windows) / ekf alone", rows[2][1] / alone, 0.5, False),
        ("pipeline -> MCAP (60 s windows) / ekf alone", rows[3][1] / alone, 0.5, False),
    ):
        ok = value <= need if le else value >= need
        L.append(f"| {label} | {value:.2f} | {'<=' if le else '>='} {need} | {'yes' if ok else 'NO'} |")
    rate = {name: r for name, r, _ in codecs}
    zstd_s = raw_mb / rate[f"zstd level {writer.DEFAULT_ZSTD_LEVEL}"]
    crc_name = next((k for k in rate if k.startswith("CRC-32 (the log")), "CRC-32 (zlib)")
    crc_s = raw_mb / rate[crc_name]
    L += [
        "",
        f"Where the hour's logging time goes: {raw_mb:,.0f} MB of records, at this run's codec rates, would cost "
        f"{zstd_s:.2f} s of zstd level {writer.DEFAULT_ZSTD_LEVEL} ({zstd_s / hn['cpu']:.0%} of the unlogged run's "
        f"{hn['cpu']:.2f} s of CPU) and cost {crc_s:.2f} s of CRC-32 ({crc_name[8:-1]}); with the defaults "
        f"({codec_name(writer.DEFAULT_COMPRESSION)}) the worker took {hr['worker']:.2f} s in all, the nodes' thread "
        f"{hr['log_main']:.2f} s in `log_outputs` and {hr['main'] - hn['main'] - hr['log_main']:.2f} s more outside it than "
        f"without a log, of which {nl['main'] - hn['main']:.2f} s are the graph computing every port for the log "
        "(the row 'every port computed, none logged': without a log only the wired ports are computed) and the "
        "rest its other work slowed by the log's (caches, memory traffic, the GIL's hand-overs). The whole "
        "pipeline without a log "
        f"runs at {rows[1][1] / alone:.2f} of the ekf alone: the rest of that target is the runtime's per-window "
        "cost, not the log's.",
        "",
        END,
    ]
    section = "\n".join(L) + "\n"
    md = Path(args.md)
    text = md.read_text() if md.exists() else ""
    if START in text and END in text:
        text = text[: text.index(START)] + section.rstrip("\n") + text[text.index(END) + len(END) :]
    else:
        text = text.rstrip("\n") + "\n\n" + section
    md.write_text(text)
    print(section)


if __name__ == "__main__":
    main()
