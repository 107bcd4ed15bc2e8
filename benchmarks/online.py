"""Online figures: the runtime's cost per window, latency in real time, the highest rate sustained; writes online.md.

Sections (every figure measured by this script, in one run, on this machine):

1. The cost of a window: ``ekf`` [c] over 100,000 samples at 100 Hz (the synthetic tumbling motion of
   benchmarks/speed.py), its ``process`` on one chunk of all samples against the same in the runtime's
   1 s windows, both as ``process`` calls (the harness of speed.py) and through ``run_graph`` (an
   in-memory source -> ekf, no log; one window of all samples against 1 s and 20 ms windows). With
   ``--baseline DIR`` (a checkout of the tree before the change) the same in a child process there.
2. Latency in real time (``run_graph(realtime=True)``, the MCAP log on): from a sample's arrival (its
   time on the run clock: the reception time of a UDP line, or the time a replayed sample comes due)
   to the end of the window that emitted its estimate, median and 99th percentile, at 286 Hz, ekf and
   bplpo (recursive) with backend c; for a UDP board (a sender in a child process on 127.0.0.1) and for
   a paced replay, in windows of 5, 10 and 20 ms.
3. The highest input rate sustained for 60 s without falling behind: paced replay of gyro + accel at
   rate R -> ekf [c] -> MCAP log, 20 ms windows, R doubled from 1 kHz; falling behind means more than
   1 % of the windows closed over a window late, or a lag above 0.25 s. The mekf has no C backend on
   main yet (branch quat-c), so this is ekf [c], as the brief allows.

Usage::

    python3 benchmarks/online.py                       # writes benchmarks/online.md (about 12 minutes)
    python3 benchmarks/online.py --quick --md /tmp/online.md
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path


HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import speed  # noqa: E402  (the data and the process harness)


# ------------------------------------------------------------------------------------------------
# an in-memory source, registered for the run
# ------------------------------------------------------------------------------------------------


def memory_registry(t, gyro, accel):
    from fusionkit import hookimpl
    from fusionkit.plugins import Registry
    from fusionkit.records import ACCEL, GYRO, Chunk
    from fusionkit.node import Port
    from fusionkit.sources._recorded import POLICY_PARAM, RecordedSource

    class Memory(RecordedSource):
        name = "memory"
        summary = "benchmark arrays"
        params = (POLICY_PARAM,)
        outputs = (Port("gyro", "gyro"), Port("accel", "accel"))

        def __init__(self, params, ctx):
            super().__init__(params, ctx)
            self._set_streams({"gyro": Chunk(GYRO, t, gyro), "accel": Chunk(ACCEL, t, accel)}, sanitized=())

    class Plugin:
        @staticmethod
        @hookimpl
        def fusionkit_sources():
            return [Memory]

    reg = Registry.load()
    reg.register(Plugin, distribution="benchmark", version="0", entry_point="memory")
    return reg


GRAPH = """\
name: bench
nodes:
  src: {plugin: memory}
  ekf:
    plugin: ekf
    inputs: {gyro: src.gyro, accel: src.accel}
    params: {backend: c}
"""


def best(fn, rounds):
    b = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        b = min(b, time.perf_counter() - t0)
    return b


def window_cost(n: int, rounds: int) -> dict:
    from fusionkit.graph import parse_graph
    from fusionkit.runtime import run_graph

    t, gyro, accel = speed.make_data(n)
    one = speed.fusionkit_runner("ekf", "c", {}, t, gyro, accel)
    win = speed.fusionkit_runner("ekf", "c", {}, t, gyro, accel, window=1.0)
    reg = memory_registry(t, gyro, accel)
    g = parse_graph(GRAPH, reg, filename="bench.yaml")

    def runtime(chunk):
        return lambda: run_graph(g, reg, None, chunk_seconds=chunk, command=["bench"])

    runners = {
        "process, one chunk": one,
        "process, 1 s windows": win,
        "run_graph, one window": runtime(1e7),
        "run_graph, 1 s windows": runtime(1.0),
        "run_graph, 20 ms windows": runtime(0.02),
    }
    times = dict.fromkeys(runners, float("inf"))
    for _ in range(rounds):  # interleaved: a change in the machine's load touches every runner alike
        for name, fn in runners.items():
            times[name] = min(times[name], best(fn, 1))
    return {name: n / s for name, s in times.items()}


# ------------------------------------------------------------------------------------------------
# latency and sustained rate
# ------------------------------------------------------------------------------------------------

SENDER = textwrap.dedent("""
    import socket, sys, time
    port, rate, seconds = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    line = b"0.01,-0.02,0.03,0.1,-0.2,-9.8\\n"
    t0 = time.monotonic()
    k = 0
    while True:
        now = time.monotonic()
        if now - t0 > seconds:
            break
        due = int((now - t0) * rate) + 1
        while k < due:   # catch up after a late wake-up: the board's rate, not the sleeps', counts
            s.sendto(line, ("127.0.0.1", port))
            k += 1
        time.sleep(max(0.0, t0 + k / rate - time.monotonic()))
""")


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def realtime_graph(source: dict) -> str:
    import yaml

    nodes = {
        "imu": source,
        "ekf": {
            "plugin": "ekf",
            "inputs": {"gyro": "imu.gyro", "accel": "imu.accel"},
            "params": {"backend": "c", "init_duration": "0.5 s"},
        },
        "bplpo": {
            "plugin": "bplpo",
            "inputs": {"gyro": "imu.gyro", "accel": "imu.accel"},
            "params": {"backend": "c", "init_duration": "0.5 s"},
        },
        "mekf": {"plugin": "mekf", "inputs": {"gyro": "imu.gyro", "accel": "imu.accel"}, "params": {"backend": "c"}},
    }
    return yaml.safe_dump({"name": "online_bench", "nodes": nodes}, sort_keys=False)


def latency_udp(rate: float, seconds: float, window: float, tmp: Path) -> dict:
    from fusionkit.graph import parse_graph
    from fusionkit.plugins import Registry
    from fusionkit.runtime import run_graph

    port = free_udp_port()
    src = {
        "plugin": "udp",
        "params": {
            "port": port,
            "fields": "gx,gy,gz,ax,ay,az",
            "columns": {"gyro": ["gx", "gy", "gz"], "accel": ["ax", "ay", "az"]},
            "duration": f"{seconds} s",
        },
    }
    reg = Registry.load()
    g = parse_graph(realtime_graph(src), reg, filename="bench.yaml")
    sender = subprocess.Popen([sys.executable, "-c", SENDER, str(port), str(rate), str(seconds + 1.0)])
    try:
        summary = run_graph(g, reg, tmp / "udp.mcap", command=["bench"], realtime=True, window=window)
    finally:
        sender.wait(timeout=seconds + 10)
    return {"summary": summary.realtime, "samples": summary.samples.get("/imu/gyro", 0)}


def paced(rate: float, seconds: float, window: float, tmp: Path, estimators=("ekf", "bplpo")) -> dict:
    from fusionkit.graph import parse_graph
    from fusionkit.runtime import run_graph
    import yaml

    n = int(rate * seconds)
    t, gyro, accel = speed.make_data(n, rate=rate)
    reg = memory_registry(t, gyro, accel)
    doc = yaml.safe_load(realtime_graph({"plugin": "memory"}))
    doc["nodes"] = {k: v for k, v in doc["nodes"].items() if k == "imu" or k in estimators}
    g = parse_graph(yaml.safe_dump(doc), reg, filename="bench.yaml")
    w0 = time.monotonic()
    summary = run_graph(g, reg, tmp / "paced.mcap", command=["bench"], realtime=True, window=window)
    return {
        "summary": summary.realtime,
        "samples": n,
        "wall": time.monotonic() - w0,
        "log_s": summary.log_seconds,
        "nodes_s": summary.node_seconds,
    }


# ------------------------------------------------------------------------------------------------


def sustained(estimator: str, seconds: float, tmp: Path, rate: float = 1000.0) -> list:
    """Paced replay at rate R, doubled from ``rate`` until the run falls behind: [(R, result, kept up)]."""
    out = []
    while rate <= 64000:
        r = paced(rate, seconds, 0.02, tmp, estimators=(estimator,))
        rt = r["summary"]
        ok = rt["late_windows"] <= 0.01 * rt["windows"] and rt["max_lag_s"] <= 0.25
        out.append((rate, r, ok))
        if not ok:
            break
        rate *= 2
    return out


def fmt(x: float) -> str:
    return f"{x:,.0f}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--md", default=str(HERE / "online.md"))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--baseline", help="a checkout of the tree before the change: section 1 measured there too")
    ap.add_argument("--baseline-label", default="", help="what the baseline tree is (for the report)")
    ap.add_argument("--section", choices=("window",), help="only this section, as JSON on stdout (for --baseline)")
    ap.add_argument(
        "--sustain",
        metavar="ESTIMATOR",
        choices=("ekf", "bplpo", "mekf"),
        help="only section 3 for this estimator [c], from 2 kHz; a Markdown table on stdout",
    )
    args = ap.parse_args()
    if args.sustain:
        with tempfile.TemporaryDirectory() as d:
            rows = sustained(args.sustain, 10.0 if args.quick else 60.0, Path(d), rate=2000.0)
        print(f"{_dt.datetime.now(_dt.UTC):%Y-%m-%d %H:%M} UTC, load {speed.load()}")
        print(f"| rate Hz | windows | late | max lag ms | wall s | log writing s | {args.sustain} s | kept up |")
        print("|---:|---:|---:|---:|---:|---:|---:|---|")
        for rate, r, ok in rows:
            rt = r["summary"]
            print(
                f"| {rate:,.0f} | {rt['windows']} | {rt['late_windows']} | {rt['max_lag_s'] * 1e3:.0f} | {r['wall']:.1f} | "
                f"{r['log_s']:.1f} | {r['nodes_s'].get(args.sustain, 0.0):.2f} | {'yes' if ok else 'NO'} |"
            )
        return 0
    n, rounds = (20_000, 3) if args.quick else (100_000, 9)
    if args.section == "window":
        base = os.environ.get("FUSIONKIT_BASELINE")
        if base:  # the editable install's finder would import this checkout's fusionkit, not the baseline's
            sys.meta_path[:] = [f for f in sys.meta_path if not type(f).__module__.startswith("_editable")]
            sys.path.insert(0, base)
            import fusionkit

            if not Path(fusionkit.__file__).resolve().is_relative_to(Path(base).resolve()):
                raise SystemExit(f"the baseline run imported {fusionkit.__file__}, not the tree in {base}")
        print(json.dumps(window_cost(n, rounds)))
        return 0

    started = _dt.datetime.now(_dt.UTC)
    loads = [("before", speed.load())]
    cost = window_cost(n, rounds)
    base = None
    if args.baseline:
        env = dict(os.environ, FUSIONKIT_BASELINE=str(Path(args.baseline).resolve()))
        out = subprocess.run(
            [
                sys.executable,
                str(Path(__file__).resolve()),
                "--section",
                "window",
                *(["--quick"] if args.quick else []),
            ],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        base = json.loads(out.stdout.strip().splitlines()[-1])
    loads.append(("after section 1", speed.load()))

    lat_seconds = 8.0 if args.quick else 20.0
    windows = (0.005, 0.01, 0.02)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        lat = {}
        for w in windows:
            lat[("udp", w)] = latency_udp(286.0, lat_seconds, w, tmp)
            lat[("replay", w)] = paced(286.0, lat_seconds, w, tmp)
        loads.append(("after section 2", speed.load()))
        seconds = 10.0 if args.quick else 60.0
        sustain = sustained("ekf", seconds, tmp)
        loads.append(("after section 3", speed.load()))
    finished = _dt.datetime.now(_dt.UTC)
    write_md(
        Path(args.md),
        started,
        finished,
        loads,
        cost,
        base,
        lat,
        windows,
        sustain,
        lat_seconds,
        seconds,
        n,
        args.baseline_label,
    )
    print(f"wrote {args.md}")
    return 0


def write_md(path, started, finished, loads, cost, base, lat, windows, sustain, lat_seconds, seconds, n, label=""):
    m = speed.machine()
    cmd = "python3 " + " ".join([str(Path(sys.argv[0]))] + sys.argv[1:])
    L = [
        "# fusionkit online: window cost, latency, sustained rate",
        "",
        f"Written by `benchmarks/online.py` (command: `{cmd}`), {started:%Y-%m-%d %H:%M} to {finished:%H:%M} UTC.",
        "",
        f"Machine: {m['cpu']}, nproc {m['nproc']} (shared with other work: figures move with the load; compare "
        f"within this run). Python {m['python']}, numpy {m['numpy']}, {m['platform']}.",
        "",
        "Load (`uptime`): " + "; ".join(f"{k} `{v}`" for k, v in loads) + ".",
        "",
        "## 1. The cost of a window",
        "",
        f"ekf [c], {n:,} samples at 100 Hz (speed.py's synthetic motion), samples/s, best of interleaved rounds. "
        "`process`: the plugin's calls as speed.py times them; `run_graph`: an in-memory source -> ekf, no log, "
        "the whole window loop." + (f" Before: {label}, measured in a child process in the same run." if base else ""),
        "",
    ]
    one = cost["process, one chunk"]
    head = "| runner | samples/s | share of one chunk |" + (" before: samples/s | before: share |" if base else "")
    L += [head, "|---|---:|---:|" + ("---:|---:|" if base else "")]
    for name, v in cost.items():
        row = f"| {name} | {fmt(v)} | {v / one:.2f} |"
        if base:
            row += f" {fmt(base[name])} | {base[name] / base['process, one chunk']:.2f} |"
        L.append(row)
    L += [
        "",
        "Target (issue 13 item 6): ekf [c] in the runtime's 1 s windows keeps >= 70 % of its one-chunk "
        f"throughput: `process` in 1 s windows {cost['process, 1 s windows'] / one:.0%}, the whole `run_graph` loop "
        f"in 1 s windows {cost['run_graph, 1 s windows'] / one:.0%}.",
        "",
        "## 2. Latency in real time, 286 Hz, log on",
        "",
        f"{lat_seconds:g} s per run; ekf and bplpo (recursive), backend c, both fed by the same source; the MCAP log "
        "written. Latency: from a sample's arrival (UDP: its reception, stamped by the reader thread; replay: the "
        "moment it comes due on the run clock) to the end of the window that emitted its estimate (after the "
        "log and the taps). Goal: p99 <= 20 ms.",
        "",
        "| source | window | estimates (ekf) | ekf median ms | ekf p99 ms | bplpo median ms | bplpo p99 ms | "
        "late windows |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for (kind, w), r in lat.items():
        rt = r["summary"]
        e, b = rt["latency"].get("ekf", {}), rt["latency"].get("bplpo", {})
        L.append(
            f"| {'UDP board (sender process)' if kind == 'udp' else 'paced replay'} | {w * 1e3:g} ms | "
            f"{e.get('n', 0):,} | {e.get('median_ms', float('nan')):.1f} | {e.get('p99_ms', float('nan')):.1f} | "
            f"{b.get('median_ms', float('nan')):.1f} | {b.get('p99_ms', float('nan')):.1f} | "
            f"{rt['late_windows']} of {rt['windows']} |"
        )
    L += [
        "",
        "## 3. The highest input rate sustained for 60 s",
        "",
        f"Paced replay of gyro + accel at the rate -> ekf [c] -> MCAP log, windows of 20 ms, {seconds:g} s per rate. "
        "Falling behind: more than 1 % of windows closed over a window late, or a lag above 0.25 s. "
        "(mekf [c] is not on main: the C quaternion backend is on branch quat-c; this is ekf [c].)",
        "",
        "| rate Hz | windows | late | max lag ms | wall s | log writing s | ekf s | kept up |",
        "|---:|---:|---:|---:|---:|---:|---:|:--:|",
    ]
    for rate, r, ok in sustain:
        rt = r["summary"]
        L.append(
            f"| {fmt(rate)} | {rt['windows']} | {rt['late_windows']} | {rt['max_lag_s'] * 1e3:.1f} | "
            f"{r['wall']:.1f} | {r['log_s']:.1f} | {r['nodes_s'].get('ekf', 0.0):.2f} | {'yes' if ok else 'NO'} |"
        )
    kept = [rate for rate, _, ok in sustain if ok]
    L += [
        "",
        f"Highest rate kept up with: {fmt(max(kept)) + ' Hz' if kept else 'none of those tried'} (goal >= 2,000 Hz).",
        "",
    ]
    path.write_text("\n".join(L))


if __name__ == "__main__":
    sys.exit(main())
