"""Speed of the quaternion estimators (``mekf``, ``bplpo`` with ``model: quaternion``) beside vqf's
``updateBatch``; writes the "Quaternion estimators" section of speed.md (between its markers).

Every figure is measured by this script in one run on this machine:

1. Throughput on a BROAD trial (default 02, 53,240 samples at 286 Hz, 9D: gyro, accelerometer and
   magnetometer), the same arrays for everyone: vqf 2.x ``updateBatch`` (9D, BROAD's sensor frame as vqf
   expects it) and the fusionkit nodes' ``process`` with ``backend: c`` on one chunk of all samples and
   in the runtime's 1 s windows: mekf, bplpo quaternion with its default gain refresh (every 8 gyro
   samples) and with the gain refreshed every sample (``gain_refresh_steps: 1``). Best of ``--repeats``
   interleaved rounds, by this process's CPU time (the targets are checked on it; the wall time beside
   it). The numpy backends on the trial's first 20 s (best of 2). Ratios to vqf in the
   same run; targets (issue 11): mekf [c] and bplpo quaternion [c] >= vqf updateBatch, bplpo with the
   gain every sample >= 1,000,000 samples/s.
2. The same C runners and vqf in a child process whose core is a local ``-O3 -march=native`` build
   (the CMake build's ``FUSIONKIT_NATIVE`` option, loaded through ``FUSIONKIT_CORE_LIB``); the installed
   library is the portable build, with the FMUs' flags (:func:`portable_flags`).
3. ``fusionkit run`` (the CLI, a child process) of broad -> mekf (backend c) with ``--no-log`` on the
   trial tiled to ``--hours`` (BROAD-format HDF5 in a temporary folder), against the estimator alone
   on the same arrays in this process (one chunk, and 1 s windows). Target: the CLI within 1.5 x of
   the estimator alone.

Usage::

    python3 benchmarks/speed_quaternion.py                 # updates benchmarks/speed.md (a few minutes)
    python3 benchmarks/speed_quaternion.py --quick --md /tmp/speed.md
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from speed import _NODE_LINE, load, machine  # noqa: E402  (the same machine and load lines)

BEGIN, END = "<!-- quaternion:begin -->", "<!-- quaternion:end -->"
DEFAULT_TRIAL = ROOT.parent / "shared" / "data" / "broad" / "02_undisturbed_slow_rotation_B.hdf5"
TARGET_REFRESH_EVERY = 1.0e6  # samples/s
TARGET_CLI_RATIO = 1.5

C_CASES = (
    ("mekf", "mekf", {}),
    ("bplpo quaternion (gain every 8 samples, default)", "bplpo_quaternion", {}),
    ("bplpo quaternion, gain every sample", "bplpo_quaternion", {"gain_refresh_steps": 1}),
)


def portable_flags() -> str:
    """The portable build's flags: the FMUs' (fusionkit.fmu.export.CFLAGS), which CMakeLists.txt uses too."""
    from fusionkit.fmu.export import CFLAGS

    return " ".join(f for f in CFLAGS if f not in ("-fPIC", "-shared", "-fvisibility=hidden"))


def trial_arrays(path: Path):
    """(t, sensor-frame gyr/acc/mag for vqf, FRD gyr/acc/mag for fusionkit, rate) of a BROAD trial."""
    from fusionkit.sources.broad import broad_sensor_to_frd, load_broad

    d = load_broad(path)
    rate = float(d["sampling_rate"])
    n = d["imu_gyr"].shape[0]
    t = np.arange(n) / rate
    raw = tuple(np.ascontiguousarray(d[k], dtype=np.float64) for k in ("imu_gyr", "imu_acc", "imu_mag"))
    frd = tuple(np.ascontiguousarray(broad_sensor_to_frd(a)) for a in raw)
    return t, raw, frd, rate


def node_runner(estimator: str, backend: str, extra: dict, t, frd, window: float | None = None):
    from fusionkit.estimators._quaternion_common import default_params
    from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
    from fusionkit.estimators.mekf import Mekf
    from fusionkit.node import NodeContext
    from fusionkit.records import ACCEL, GYRO, MAG, Chunk

    cls = Mekf if estimator == "mekf" else QuaternionBplpo
    params = {**default_params(cls), **extra, "backend": backend}
    inputs = {"gyro": Chunk(GYRO, t, frd[0]), "accel": Chunk(ACCEL, t, frd[1]), "mag": Chunk(MAG, t, frd[2])}
    if window is None:

        def run():
            node = cls(params, NodeContext(estimator))
            assert node.backend == backend
            node.process(inputs, float(t[-1]) + 1.0)

        return run
    edges = np.searchsorted(t, np.arange(t[0], t[-1] + window, window))
    edges = np.append(edges, len(t))
    windows = [
        {k: Chunk(c.rtype, c.t[a:b], c.values[a:b]) for k, c in inputs.items()}
        for a, b in zip(edges[:-1], edges[1:])
        if b > a
    ]

    def run_windows():
        node = cls(params, NodeContext(estimator))
        for k, w in enumerate(windows):
            node.process(w, float(t[0]) + (k + 1) * window)

    return run_windows


def vqf_runner(raw, rate):
    from vqf import VQF

    g, a, m = (x.copy() for x in raw)

    def run():
        VQF(1.0 / rate).updateBatch(g, a, m)

    return run


def best_rates(runners: dict, n: dict, repeats: int) -> tuple[dict[str, float], dict[str, float]]:
    """Best samples/s of each runner over interleaved rounds, by this process's CPU time and by wall time.
    Every runner is single-threaded in this process, so its CPU time is its own work; on a shared machine a
    busy neighbour stretches the wall time (the process waits for a core) far more than the CPU time."""
    cpu, wall = {k: 0.0 for k in runners}, {k: 0.0 for k in runners}
    for _ in range(repeats):
        for name, fn in runners.items():
            c0, w0 = time.process_time(), time.perf_counter()
            fn()
            c1, w1 = time.process_time(), time.perf_counter()
            cpu[name] = max(cpu[name], n[name] / max(c1 - c0, 1e-9))
            wall[name] = max(wall[name], n[name] / (w1 - w0))
    return cpu, wall


def throughput(path: Path, repeats: int, with_numpy: bool = True) -> dict:
    t, raw, frd, rate = trial_arrays(path)
    n_all = len(t)
    runners, n = {"vqf updateBatch (9D)": vqf_runner(raw, rate)}, {"vqf updateBatch (9D)": n_all}
    for label, est, extra in C_CASES:
        runners[f"{label} [c]"] = node_runner(est, "c", extra, t, frd)
        runners[f"{label} [c, 1 s windows]"] = node_runner(est, "c", extra, t, frd, 1.0)
        n[f"{label} [c]"] = n[f"{label} [c, 1 s windows]"] = n_all
    rates, wall = best_rates(runners, n, repeats)
    if with_numpy:
        cut = int(20.0 * rate)
        tn, fn = t[:cut], tuple(a[:cut] for a in frd)
        slow = {
            f"{label} [numpy, first 20 s]": node_runner(est, "numpy", extra, tn, fn) for label, est, extra in C_CASES
        }
        r_cpu, r_wall = best_rates(slow, {k: cut for k in slow}, 2)
        rates.update(r_cpu)
        wall.update(r_wall)
    return {"samples": n_all, "rate": rate, "rates": rates, "wall": wall}


def native(path: Path, repeats: int) -> dict | None:
    """Section 2: the package's own CMake build with its FUSIONKIT_NATIVE option, in a child process."""
    from fusionkit import native as fk_native

    if shutil.which("cmake") is None:
        return None
    tmp = Path(tempfile.mkdtemp(prefix="fk-native-q-"))
    subprocess.run(
        ["cmake", "-S", str(ROOT), "-B", str(tmp), "-DCMAKE_BUILD_TYPE=Release", "-DFUSIONKIT_NATIVE=ON"],
        check=True,
        capture_output=True,
    )
    subprocess.run(["cmake", "--build", str(tmp)], check=True, capture_output=True)
    lib = tmp / fk_native.library_filename()
    flags = [*portable_flags().split(), "-march=native", "-fPIC"]
    env = dict(os.environ, FUSIONKIT_CORE_LIB=str(lib))
    out = subprocess.run(
        [sys.executable, __file__, "--child-native", str(path), str(repeats)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    shutil.rmtree(tmp, ignore_errors=True)
    return {"flags": " ".join(flags), **json.loads(out.stdout.strip().splitlines()[-1])}


CLI_GRAPH = """
name: quaternion_hour
chunk: 1 s
nodes:
  imu:
    plugin: broad
    params: {{path: {path}}}
  mekf:
    plugin: mekf
    inputs: {{gyro: imu.gyro, accel: imu.accel, mag: imu.mag}}
    params: {{backend: c}}
"""


# the children run as an installed package does, with its bytecode cache (the warm-up run writes it);
# this machine's sessions set PYTHONDONTWRITEBYTECODE=1, which makes every start compile ~60 modules again
CHILD_ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}


def child_cpu(cmd: list[str]) -> tuple[float, float, str]:
    """(wall s, CPU s of the child: user + system, stdout) of one child process (os.wait4)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=str(ROOT), env=CHILD_ENV)
    out = proc.stdout.read().decode()
    err = proc.stderr.read().decode()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{err[-2000:]}")
    return wall, usage.ru_utime + usage.ru_stime, out


def cli_vs_alone(path: Path, hours: float, repeats: int) -> dict:
    import h5py
    from fusionkit.sources.broad import load_broad

    d = load_broad(path)
    rate = float(d["sampling_rate"])
    n = int(round(hours * 3600.0 * rate))
    reps = -(-n // d["imu_gyr"].shape[0])
    tmp = Path(tempfile.mkdtemp(prefix="fk-q-hour-"))
    h5 = tmp / "broad_hour.hdf5"
    with h5py.File(h5, "w") as f:
        for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat"):
            f[k] = np.tile(d[k], (reps, 1))[:n]
        f["movement"] = np.tile(np.asarray(d["movement"], np.uint8), reps)[:n].reshape(-1, 1)
        f.attrs["sampling_rate"] = rate
    cfg = tmp / "quaternion_hour.yaml"
    cfg.write_text(CLI_GRAPH.format(path=h5))
    run_cmd = [sys.executable, "-m", "fusionkit", "run", str(cfg), "-q", "--no-log"]
    start_cmd = [
        sys.executable,
        "-c",
        "import fusionkit.cli, fusionkit.runtime, fusionkit.sources.broad, "
        "fusionkit.estimators.mekf, fusionkit.native.quaternion as q; q.quaternion_available()",
    ]
    child_cpu(run_cmd)  # warm-up: writes the bytecode cache, fills the page cache with the HDF5 file
    t, _, frd, _ = trial_arrays(h5)
    runners = {
        "one chunk": node_runner("mekf", "c", {}, t, frd),
        "1 s windows": node_runner("mekf", "c", {}, t, frd, 1.0),
    }
    # interleaved rounds (the machine's speed moves from minute to minute); the estimator alone runs in this
    # process, timed by wall clock and process CPU time
    best = None
    startup = []
    alone = {k: [] for k in runners}
    alone_cpu = {k: [] for k in runners}
    for _ in range(repeats):
        wall, cpu, out = child_cpu(run_cmd)
        m = re.search(r"of data in ([0-9.]+) s", out)
        nodes = {mm.group(1): float(mm.group(4)) for line in out.splitlines() if (mm := _NODE_LINE.match(line))}
        if best is None or wall < best[0]:
            best = (wall, nodes, float(m.group(1)) if m else None, cpu)
        startup.append(child_cpu(start_cmd)[:2])
        for label, fn in runners.items():
            w0, c0 = time.perf_counter(), time.process_time()
            fn()
            alone[label].append(time.perf_counter() - w0)
            alone_cpu[label].append(time.process_time() - c0)
    shutil.rmtree(tmp, ignore_errors=True)
    return {
        "samples": n,
        "hours": hours,
        "cli_wall": best[0],
        "cli_cpu": best[3],
        "cli_node": best[1].get("mekf"),
        "cli_graph": best[2],
        "startup": min(s[0] for s in startup),
        "startup_cpu": min(s[1] for s in startup),
        "alone": {k: min(v) for k, v in alone.items()},
        "alone_cpu": {k: min(v) for k, v in alone_cpu.items()},
        "repeats": repeats,
    }


def fmt(v: float) -> str:
    return f"{v:,.0f}"


def section(args, thr: dict, nat: dict | None, cli: dict | None) -> str:
    m = machine()
    date = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    cmd = "python3 benchmarks/speed_quaternion.py " + " ".join(sys.argv[1:])
    vqf = thr["rates"]["vqf updateBatch (9D)"]
    lines = [
        BEGIN,
        "## Quaternion estimators (mekf, bplpo model: quaternion) against vqf updateBatch",
        "",
        f"Machine: {m['cpu']}, {m['nproc']} cores (shared with other jobs), Python {m['python']}, numpy "
        f"{m['numpy']}, {m['platform']}. Date: {date}. Command: `{cmd.strip()}`. Load at the start: "
        f"`{args.load_start}`; at the end: `{load()}`.",
        "",
        f"### 1. Throughput on BROAD {args.trial.name} ({fmt(thr['samples'])} samples, {thr['rate']:.1f} Hz, 9D), "
        f"portable build ({portable_flags()}), best of {args.repeats} interleaved rounds",
        "",
        "Samples/s by the process's CPU time (the targets below are checked on it: each runner is "
        "single-threaded, and a loaded machine stretches the wall time of whichever runner it happens to "
        "interrupt) and, beside it, by wall time.",
        "",
        "| runner | samples/s (CPU) | ratio to vqf updateBatch | samples/s (wall) | ratio (wall) |",
        "|---|---:|---:|---:|---:|",
    ]
    vqf_wall = thr["wall"]["vqf updateBatch (9D)"]
    for name, r in thr["rates"].items():
        w = thr["wall"][name]
        lines.append(f"| {name} | {fmt(r)} | {r / vqf:.3f} | {fmt(w)} | {w / vqf_wall:.3f} |")
    rates = thr["rates"]
    lines += ["", "Targets (issue 11), this run:", ""]

    def target(label, value, need, unit=""):
        lines.append(f"- {label}: {value:,.3f}{unit} (target {need}{unit}): {'met' if value >= need else 'NOT met'}")

    target("mekf [c] / vqf updateBatch", rates["mekf [c]"] / vqf, 1.0)
    target(
        "bplpo quaternion [c] (default refresh) / vqf updateBatch",
        rates["bplpo quaternion (gain every 8 samples, default) [c]"] / vqf,
        1.0,
    )
    target(
        "bplpo quaternion [c], gain every sample, M samples/s",
        rates["bplpo quaternion, gain every sample [c]"] / 1e6,
        TARGET_REFRESH_EVERY / 1e6,
    )
    if nat is not None:
        nv, nw = nat["rates"]["vqf updateBatch (9D)"], nat["wall"]["vqf updateBatch (9D)"]
        lines += [
            "",
            f"### 2. Local-only build `{nat['flags']}` (child process, vqf re-measured there)",
            "",
            "| runner | samples/s (CPU) | ratio to vqf updateBatch | samples/s (wall) | ratio (wall) |",
            "|---|---:|---:|---:|---:|",
        ]
        for name, r in nat["rates"].items():
            w = nat["wall"][name]
            lines.append(f"| {name} | {fmt(r)} | {r / nv:.3f} | {fmt(w)} | {w / nw:.3f} |")
    if cli is not None:
        lines += [""] + cli_lines(cli)
    lines += [END]
    return "\n".join(lines) + "\n"


CLI_HEADER = "### 3. `fusionkit run` broad -> mekf"


def cli_lines(cli: dict, stamp: str | None = None) -> list[str]:
    """Section 3's lines; ``stamp`` (machine, date, command, load) when it is measured on its own."""
    a1, aw = cli["alone"]["one chunk"], cli["alone"]["1 s windows"]
    c1, cw = cli["alone_cpu"]["one chunk"], cli["alone_cpu"]["1 s windows"]
    lines = [
        f"{CLI_HEADER} (backend c, `--no-log`) on the trial tiled to {cli['hours']:g} h "
        f"({fmt(cli['samples'])} samples), against the estimator alone",
        "",
    ]
    if stamp:
        lines += [stamp, ""]
    lines += [
        f"Best of {cli['repeats']} interleaved rounds (the CLI a child process with its bytecode cache, as an "
        "installed package runs; the estimator alone in the benchmark's process). CPU: the child's user + "
        "system time, or this process's CPU time for the estimator alone; the machine's load moves it less "
        "than the wall time.",
        "",
        "| what | wall s | wall ratio to the estimator alone (one chunk) | CPU s | CPU ratio |",
        "|---|---:|---:|---:|---:|",
        f"| mekf [c] alone, one chunk of all samples | {a1:.3f} | 1.00 | {c1:.3f} | 1.00 |",
        f"| mekf [c] alone, 1 s windows | {aw:.3f} | {aw / a1:.2f} | {cw:.3f} | {cw / c1:.2f} |",
        f"| fusionkit run, the child process (start-up, HDF5 read, graph, summary) | {cli['cli_wall']:.3f} | "
        f"{cli['cli_wall'] / a1:.2f} | {cli['cli_cpu']:.3f} | {cli['cli_cpu'] / c1:.2f} |",
        f"| of which: interpreter start-up with fusionkit imported and the core loaded (measured alone) | "
        f"{cli['startup']:.3f} | {cli['startup'] / a1:.2f} | {cli['startup_cpu']:.3f} | "
        f"{cli['startup_cpu'] / c1:.2f} |",
    ]
    if cli["cli_graph"] is not None:
        lines.append(
            f"| of which: the graph run (run summary: source read and FRD conversion, windows, estimator) | "
            f"{cli['cli_graph']:.3f} | {cli['cli_graph'] / a1:.2f} | | |"
        )
    if cli["cli_node"] is not None:
        lines.append(
            f"| fusionkit run, time inside the mekf node (run summary) | {cli['cli_node']:.3f} | "
            f"{cli['cli_node'] / a1:.2f} | | |"
        )
    wr, cr = cli["cli_wall"] / a1, cli["cli_cpu"] / c1
    lines += [
        "",
        f"Target: the CLI within {TARGET_CLI_RATIO} x of the estimator alone: {wr:.2f} x in wall time, "
        f"{cr:.2f} x in CPU time ({'met' if max(wr, cr) <= TARGET_CLI_RATIO else 'NOT met'}).",
    ]
    return lines


def write_cli_only(md: Path, lines: list[str]) -> None:
    """Replace section 3 alone inside the quaternion block (sections 1-2 stay as their run wrote them)."""
    old = md.read_text()
    if BEGIN not in old or END not in old or CLI_HEADER not in old[old.index(BEGIN) : old.index(END)]:
        raise SystemExit(
            f"speed_quaternion: {md} has no section 3 between the quaternion markers; run without --only-cli"
        )
    a = old.index(CLI_HEADER, old.index(BEGIN))
    b = old.index(END, a)
    md.write_text(old[:a] + "\n".join(lines) + "\n" + old[b:])


def write_section(md: Path, text: str) -> None:
    old = md.read_text() if md.exists() else ""
    if BEGIN in old and END in old:
        new = old[: old.index(BEGIN)] + text + old[old.index(END) + len(END) + 1 :]
    else:
        new = old.rstrip("\n") + "\n\n" + text
    md.write_text(new)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--md", type=Path, default=Path(__file__).with_name("speed.md"))
    ap.add_argument("--trial", type=Path, default=DEFAULT_TRIAL)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--cli-repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="2 rounds, 0.05 h: a smoke test")
    ap.add_argument(
        "--only-cli",
        action="store_true",
        help="measure section 3 alone and replace only it in the markdown (sections 1-2 kept)",
    )
    ap.add_argument("--child-native", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_native:
        res = throughput(Path(args.child_native[0]), int(args.child_native[1]), with_numpy=False)
        print(json.dumps({"rates": res["rates"], "wall": res["wall"]}))
        return
    if not args.trial.exists():
        sys.exit(f"speed_quaternion: the BROAD trial {args.trial} does not exist (see ../shared/data/README.md)")
    if args.quick:
        args.repeats, args.hours, args.cli_repeats = 2, 0.05, 1
    args.load_start = load()
    if args.only_cli:
        cli = cli_vs_alone(args.trial, args.hours, args.cli_repeats)
        m = machine()
        cmd = "python3 benchmarks/speed_quaternion.py " + " ".join(sys.argv[1:])
        stamp = (
            f"Measured alone (`{cmd.strip()}`): {_dt.datetime.now(_dt.UTC):%Y-%m-%d %H:%M} UTC, {m['cpu']}, "
            f"{m['nproc']} cores (shared with other jobs), Python {m['python']}, numpy {m['numpy']}. Load at the "
            f"start: `{args.load_start}`; at the end: `{load()}`."
        )
        lines = cli_lines(cli, stamp)
        write_cli_only(args.md, lines)
        print("\n".join(lines))
        return
    thr = throughput(args.trial, args.repeats)
    nat = native(args.trial, args.repeats)
    cli = cli_vs_alone(args.trial, args.hours, args.cli_repeats)
    text = section(args, thr, nat, cli)
    write_section(args.md, text)
    print(text)


if __name__ == "__main__":
    main()
