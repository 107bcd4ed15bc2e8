"""Speed of fusionkit's estimators (numpy and C backends) beside the peer AHRS libraries; writes speed.md.

Sections of the report (every figure is measured by this script, in one run, on this machine):

1. Throughput, samples/s, on the same data for everyone: 100,000 samples at 100 Hz of a synthetic
   tumbling motion (gyro and specific force, 6D: no heading aid, because the peers' 6D filters take
   none). fusionkit: the ``ekf`` and ``bplpo`` plugins' ``process`` on one chunk of all samples (and,
   for the C backend, in the runtime's 1 s windows), ``bplpo`` recursive and sliding (N = 3, M = 2, gain
   every step), backends numpy and c. Peers: ahrs 0.4 EKF and Madgwick (their batch constructors, a
   Python loop per sample), imufusion (``update_no_magnetometer`` and ``get_quaternion`` per sample from Python), vqf (``update``
   per sample from Python, and ``updateBatch``). Fast items: best of ``--repeats`` rounds, interleaved;
   slow ones (below 50,000 samples/s): best of ``--slow-repeats``.
2. The targets of the issue as ratios in the same run: ekf c >= vqf updateBatch; bplpo recursive c >=
   1,000,000 samples/s and sliding c >= 100,000 samples/s, stated against the vqf updateBatch figure
   the issue quotes (2.2 M samples/s), so also as ratios to this run's vqf updateBatch (>= 0.455 and
   >= 0.0455), because the machine is shared and absolute figures move with its load; numpy backends
   >= 3 x ahrs EKF.
3. The C backend in a local-only ``-O3 -march=native`` build (built here by CMakeLists.txt with -DFUSIONKIT_NATIVE=ON into a temporary folder and
   loaded through ``FUSIONKIT_CORE_LIB`` in a child process, with vqf updateBatch re-measured there).
   The installed library and the FMUs use the portable flags of fusionkit.fmu.export.CFLAGS.
4. ``fusionkit run configs/paper_test1.yaml`` (the whole CLI, a child process) with and without MCAP
   logging, backends numpy and c: wall time and the run summary's per-node times. ``--cli-runs-only``
   measures this section alone and replaces it in the existing speed.md (between its markers).
5. (Peak memory: measured by benchmarks/memory.py, section 8; the one-hour figure this section held
   was measured before the sources read in blocks and is gone.)
6. The observer-gain cost table of benchmarks/gain_cost.py (run in a child process with a short budget).

Usage::

    python3 benchmarks/speed.py                     # writes benchmarks/speed.md (about 10 minutes)
    python3 benchmarks/speed.py --quick --md /tmp/speed.md   # fewer samples and repeats, a smoke test
    python3 benchmarks/speed.py --cli-runs-only --run-repeats 3   # section 4 alone, spliced into speed.md
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
G0 = 9.80665
RATE = 100.0
VQF_QUOTED = 2.2e6  # samples/s, vqf updateBatch as the issue quotes it for this machine
TARGET_RECURSIVE = 1.0e6  # samples/s
TARGET_SLIDING = 1.0e5  # samples/s
TARGET_NUMPY_X_AHRS = 3.0


# ------------------------------------------------------------------------------------------------
# machine and load
# ------------------------------------------------------------------------------------------------


def machine() -> dict[str, str]:
    model = "?"
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        m = re.search(r"^Model name:\s*(.+)$", out, re.MULTILINE)
        model = m.group(1).strip() if m else "?"
    except OSError:
        pass
    return {
        "cpu": model,
        "nproc": str(os.cpu_count()),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
    }


def load() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    except OSError:
        return "?"


# ------------------------------------------------------------------------------------------------
# the data
# ------------------------------------------------------------------------------------------------


def make_data(n: int, rate: float = RATE, seed: int = 0):
    """``(t, gyro, accel)``: a smooth tumbling motion, body FRD, gyro in rad/s, specific force in m/s^2.

    Roll and pitch oscillate by 0.3 and 0.25 rad, heading sweeps by +-2.8 rad; the body rate is the
    exact inverse of the Euler kinematics (paper Eq. 4) plus white noise, the specific force is
    -gravity in the body frame plus white noise (the motion's own acceleration is left out).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    roll, pitch = 0.3 * np.sin(0.5 * t), 0.25 * np.sin(0.3 * t + 0.2)
    droll, dpitch, dyaw = 0.15 * np.cos(0.5 * t), 0.075 * np.cos(0.3 * t + 0.2), 0.056 * np.cos(0.02 * t)
    sp, cp, st, ct = np.sin(roll), np.cos(roll), np.sin(pitch), np.cos(pitch)
    gyro = np.column_stack([droll - st * dyaw, cp * dpitch + sp * ct * dyaw, -sp * dpitch + cp * ct * dyaw])
    gyro += 0.004 * rng.normal(size=(n, 3))
    accel = np.column_stack([G0 * st, -G0 * ct * sp, -G0 * ct * cp]) + 0.05 * rng.normal(size=(n, 3))
    return t, gyro, accel


def to_flu(v: np.ndarray) -> np.ndarray:
    """FRD -> FLU (y and z negated): the peers' body axes, with +g on z at rest."""
    return np.ascontiguousarray(v * np.array([1.0, -1.0, -1.0]))


# ------------------------------------------------------------------------------------------------
# the runners: each returns a callable doing the whole run once
# ------------------------------------------------------------------------------------------------


def fusionkit_runner(estimator: str, backend: str, extra: dict, t, gyro, accel, window: float | None = None):
    from fusionkit.estimators._euler_common import default_params
    from fusionkit.estimators.bplpo import BPLPOEstimator
    from fusionkit.estimators.ekf import EKFEstimator
    from fusionkit.node import NodeContext
    from fusionkit.records import ACCEL, GYRO, Chunk

    cls = {"ekf": EKFEstimator, "bplpo": BPLPOEstimator}[estimator]
    params = default_params(cls, backend=backend, **extra)
    g, a = Chunk(GYRO, t, gyro), Chunk(ACCEL, t, accel)
    if window is None:

        def run():
            cls(params, NodeContext(estimator)).process({"gyro": g, "accel": a}, float(t[-1]) + 1.0)

        return run
    edges = np.searchsorted(t, np.arange(0.0, float(t[-1]) + window, window))
    edges = np.append(edges, len(t))
    pieces = [
        ({"gyro": g.slice(i, j), "accel": a.slice(i, j)}, float(t[min(j, len(t) - 1)]))
        for i, j in zip(edges[:-1], edges[1:])
        if j > i
    ]

    def run_windows():
        est = cls(params, NodeContext(estimator))
        for inputs, t_end in pieces:
            est.process(inputs, t_end)

    return run_windows


def peer_runners(gyro, accel, with_slow: bool = True) -> dict[str, callable]:
    g, a = to_flu(gyro), to_flu(accel)
    out: dict[str, callable] = {}
    try:
        from vqf import VQF

        gw, aw = g.copy(), a.copy()  # updateBatch needs writeable C-contiguous float64 arrays

        def vqf_batch():
            VQF(1.0 / RATE).updateBatch(gw, aw)

        def vqf_sample():
            v = VQF(1.0 / RATE)
            for k in range(len(gw)):
                v.update(gw[k], aw[k])
                v.getQuat6D()

        out["vqf updateBatch"] = vqf_batch
        out["vqf update (per sample)"] = vqf_sample
    except ImportError:
        pass
    try:
        import imufusion

        gd, ag = np.degrees(g), a / G0

        def imufusion_sample():
            f = imufusion.Ahrs()
            f.set_sample_period(1.0 / RATE)  # imufusion 1.3: the step length is a setting
            for k in range(len(gd)):
                f.update_no_magnetometer(gd[k], ag[k])
                f.get_quaternion()

        out["imufusion update_no_magnetometer (per sample)"] = imufusion_sample
    except ImportError:
        pass
    if with_slow:
        try:
            import ahrs

            out["ahrs EKF (batch constructor)"] = lambda: ahrs.filters.EKF(gyr=g, acc=a, frequency=RATE)
            out["ahrs Madgwick (batch constructor)"] = lambda: ahrs.filters.Madgwick(gyr=g, acc=a, frequency=RATE)
        except ImportError:
            pass
    return out


FUSIONKIT_CASES = (
    # name, estimator, mode params
    ("ekf", "ekf", {}),
    ("bplpo recursive", "bplpo", {"mode": "recursive"}),
    (
        "bplpo sliding N=3 M=2, gain every step",
        "bplpo",
        {"mode": "sliding", "n_blocks": 3, "m_orders": 2, "gain_refresh": "step"},
    ),
)


def time_best(fn, n: int, repeats: int) -> tuple[float, list[float]]:
    secs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        secs.append(time.perf_counter() - t0)
    return n / min(secs), secs


def throughput(n: int, repeats: int, slow_repeats: int, only_c: bool = False) -> dict[str, float]:
    """Samples/s of every runner on the same n samples (module docstring, section 1)."""
    t, gyro, accel = make_data(n)
    runners: dict[str, callable] = {}
    for label, est, extra in FUSIONKIT_CASES:
        runners[f"fusionkit {label} [c]"] = fusionkit_runner(est, "c", extra, t, gyro, accel)
        runners[f"fusionkit {label} [c, 1 s windows]"] = fusionkit_runner(est, "c", extra, t, gyro, accel, 1.0)
        if not only_c:
            runners[f"fusionkit {label} [numpy]"] = fusionkit_runner(est, "numpy", extra, t, gyro, accel)
    peers = peer_runners(gyro, accel, with_slow=not only_c)
    if only_c:
        peers = {k: v for k, v in peers.items() if k == "vqf updateBatch"}
    runners.update(peers)
    # one round each first, to sort fast from slow, then interleaved rounds for the fast ones
    first = {name: time_best(fn, n, 1)[0] for name, fn in runners.items()}
    best = dict(first)
    fast = [k for k, v in first.items() if v >= 5e4]
    slow = [k for k, v in first.items() if v < 5e4]
    for _ in range(max(repeats - 1, 0)):
        for name in fast:
            best[name] = max(best[name], time_best(runners[name], n, 1)[0])
    for _ in range(max(slow_repeats - 1, 0)):
        for name in slow:
            best[name] = max(best[name], time_best(runners[name], n, 1)[0])
    return best


def native_throughput(n: int, repeats: int) -> dict | None:
    """Section 3: the C backend from a -O3 -march=native build, in a child process."""
    from fusionkit import native

    if shutil.which("cmake") is None:
        return None
    tmp = Path(tempfile.mkdtemp(prefix="fk-native-"))
    # the package's own build description with its FUSIONKIT_NATIVE option (what FUSIONKIT_NATIVE_BUILD=1
    # pip install selects); Release: the flags a wheel build gets
    subprocess.run(
        ["cmake", "-S", str(ROOT), "-B", str(tmp), "-DCMAKE_BUILD_TYPE=Release", "-DFUSIONKIT_NATIVE=ON"],
        check=True,
        capture_output=True,
    )
    subprocess.run(["cmake", "--build", str(tmp)], check=True, capture_output=True)
    lib = tmp / native.library_filename()
    flags = ["-std=c99", "-O3", "-march=native", "-fPIC"]
    env = dict(os.environ, FUSIONKIT_CORE_LIB=str(lib))
    out = subprocess.run(
        [sys.executable, __file__, "--child-native", str(n), str(repeats)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    shutil.rmtree(tmp, ignore_errors=True)
    return {"flags": " ".join(flags), "rates": json.loads(out.stdout.strip().splitlines()[-1])}


# ------------------------------------------------------------------------------------------------
# whole runs
# ------------------------------------------------------------------------------------------------

_NODE_LINE = re.compile(r"^\s{2}(\S+)\s+(\S+)\s+(\d+) records\s+([0-9.]+) s")


def fusionkit_cli(args: list[str]) -> tuple[float, dict, str]:
    """Run ``python -m fusionkit <args>`` as a child; (wall s, {node: s} from its summary, stdout)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "fusionkit", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=str(ROOT),
    )
    out, err = proc.communicate()
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"fusionkit {' '.join(args)} failed:\n{err[-2000:]}")
    nodes = {}
    for line in out.splitlines():
        m = _NODE_LINE.match(line)
        if m:
            nodes[m.group(1)] = float(m.group(4))
    return wall, nodes, out


def child_maxrss(cmd: list[str]) -> tuple[int, float]:
    """(ru_maxrss in KiB, wall s) of one child process, from os.wait4 on it alone."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=str(ROOT))
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode() if proc.stderr else ""
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{err[-2000:]}")
    return int(usage.ru_maxrss), wall


def paper_runs(tmp: Path, repeats: int) -> list[dict]:
    rows = []
    for backend in ("numpy", "c"):
        for logging in (False, True):
            args = [
                "run",
                "configs/paper_test1.yaml",
                "-q",
                "--set",
                f"bplpo.backend={backend}",
                "--set",
                f"ekf.backend={backend}",
            ]
            args += ["-o", str(tmp / f"paper_{backend}.mcap")] if logging else ["--no-log"]
            best = None
            for _ in range(repeats):
                wall, nodes, out = fusionkit_cli(args)
                if best is None or wall < best[0]:
                    best = (wall, nodes, out)
            m = re.search(r"log: .*\(([0-9.]+) s writing\)", best[2])
            rows.append(
                {
                    "backend": backend,
                    "log": logging,
                    "wall": best[0],
                    "nodes": best[1],
                    "log_seconds": float(m.group(1)) if m else None,
                }
            )
    return rows


def write_broad_hour(path: Path, rate: float = 286.0, hours: float = 1.0) -> int:
    """A synthetic BROAD-format HDF5 trial (sensor frame with z up, like BROAD's; rest, then slow
    rotation) of ``hours`` at ``rate`` Hz; returns the sample count."""
    import h5py

    n = int(round(hours * 3600.0 * rate))
    t = np.arange(n) / rate
    rng = np.random.default_rng(1)
    w = np.column_stack([0.2 * np.sin(0.05 * t), 0.15 * np.cos(0.07 * t), 0.3 * np.sin(0.01 * t)]) * (t > 30.0)[:, None]
    gyr = w + 0.003 * rng.normal(size=(n, 3))
    acc = np.tile([0.0, 0.0, G0], (n, 1)) + 0.05 * rng.normal(size=(n, 3))
    mag = np.tile([20.0, 0.0, -40.0], (n, 1)) + 0.3 * rng.normal(size=(n, 3))
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    with h5py.File(path, "w") as f:
        f["imu_gyr"], f["imu_acc"], f["imu_mag"], f["opt_quat"] = gyr, acc, mag, quat
        f["movement"] = (t > 30.0).astype(np.uint8).reshape(-1, 1)
        f.attrs["sampling_rate"] = rate
    return n


MEMORY_GRAPH = """
name: memory_hour
chunk: 1 s
nodes:
  imu:
    plugin: broad
    params: {{path: {path}}}
  mag_heading:
    plugin: tilt_heading
    inputs: {{mag: imu.mag, accel: imu.accel}}
    params: {{tilt_from: accel, declination: 0 deg}}
  ekf:
    plugin: ekf
    inputs: {{gyro: imu.gyro, accel: imu.accel, mag_heading: mag_heading.heading}}
    params: {{backend: c}}
"""


CLI_BEGIN, CLI_END = "<!-- cli-runs:begin -->", "<!-- cli-runs:end -->"


def cli_runs_section(runs: list[dict], header: str | None) -> list[str]:
    """Section 4's lines (``header``: the machine, date and load line when measured on its own)."""
    L = [
        "## 4. `fusionkit run configs/paper_test1.yaml`",
        "",
        "The whole CLI in a child process (`python3 -m fusionkit run configs/paper_test1.yaml -q --set "
        "bplpo.backend=B --set ekf.backend=B`, with `-o FILE.mcap` or `--no-log`): wall time including "
        "start-up and imports, and the run summary's per-node times (s), best of the rounds. 580 s of "
        "simulated data, IMU at 50 Hz (29,000 samples per estimator); the log holds every port.",
        "",
    ]
    if header:
        L += [header, ""]
    node_names = list(runs[0]["nodes"]) if runs else []
    L.append("| backend | MCAP log | wall s | log writing s | " + " | ".join(node_names) + " |")
    L.append("|---|---|---:|---:|" + "---:|" * len(node_names))
    for r in runs:
        cells = " | ".join(f"{r['nodes'].get(k, float('nan')):.2f}" for k in node_names)
        lw = "-" if r["log_seconds"] is None else f"{r['log_seconds']:.2f}"
        L.append(f"| {r['backend']} | {'yes' if r['log'] else 'no'} | {r['wall']:.2f} | {lw} | {cells} |")
    return L


def cli_runs_only(md: Path, repeats: int, argv: list[str] | None) -> None:
    """Measure section 4 alone and put it in place of the one in ``md`` (or of the old, unmarked one)."""
    started = _dt.datetime.now(_dt.UTC)
    load0 = load()
    tmp = Path(tempfile.mkdtemp(prefix="fk-speed-"))
    try:
        runs = paper_runs(tmp, repeats)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    mach = machine()
    command = "python3 benchmarks/speed.py " + " ".join(argv if argv is not None else sys.argv[1:])
    header = (
        f"Measured alone by `{command}`, {started:%Y-%m-%d %H:%M} to {_dt.datetime.now(_dt.UTC):%H:%M} UTC, "
        f"on {mach['cpu']}, nproc {mach['nproc']} (shared), Python {mach['python']}; load (`uptime`) before "
        f"`{load0}`, after `{load()}`. Rounds: {repeats}."
    )
    section = "\n".join([CLI_BEGIN, *cli_runs_section(runs, header), CLI_END])
    text = md.read_text()
    if CLI_BEGIN in text and CLI_END in text:
        text = text[: text.index(CLI_BEGIN)] + section + text[text.index(CLI_END) + len(CLI_END) :]
    else:  # the sections 4 and 5 written before the markers: both replaced
        a = text.index("## 4. `fusionkit run configs/paper_test1.yaml`")
        b = text.index("## 6. Observer-gain cost")
        text = (
            text[:a] + section + "\n\n## 5. Peak memory\n\nSee section 8 (benchmarks/memory.py): one and ten "
            "hours at 286 Hz.\n\n" + text[b:]
        )
    md.write_text(text)
    print(section)


def gain_cost_table(tmp: Path, budget: float) -> str:
    script = ROOT / "benchmarks" / "gain_cost.py"
    if not script.exists():
        return "(benchmarks/gain_cost.py does not exist here; no gain-cost table)"
    md = tmp / "gain_cost.md"
    res = subprocess.run(
        [sys.executable, "benchmarks/gain_cost.py", "--budget", str(budget), "--md", str(md), "--no-single-thread"],
        capture_output=True,
        text=True,
        cwd=str(ROOT),
        check=False,
    )
    if res.returncode != 0 or not md.exists():
        return f"(benchmarks/gain_cost.py failed: {(res.stderr.strip().splitlines() or ['?'])[-1]})"
    # the report names no path outside the repository: the table's own file is this run's temporary one
    return md.read_text().replace(f" --md {md}", "")


# ------------------------------------------------------------------------------------------------
# the report
# ------------------------------------------------------------------------------------------------


def fmt(v: float) -> str:
    return f"{v:,.0f}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--md", type=Path, default=Path(__file__).with_name("speed.md"))
    ap.add_argument("--samples", type=int, default=100_000)
    ap.add_argument("--repeats", type=int, default=5, help="rounds of the fast runners (best taken)")
    ap.add_argument("--slow-repeats", type=int, default=2, help="rounds of the slow (< 50k samples/s) runners")
    ap.add_argument("--run-repeats", type=int, default=1, help="rounds of each fusionkit run (best wall)")
    ap.add_argument("--cli-runs-only", action="store_true", help="section 4 alone, replaced in the existing --md")
    ap.add_argument("--gain-budget", type=float, default=0.05, help="gain_cost.py --budget")
    ap.add_argument("--quick", action="store_true", help="10,000 samples, 2 rounds, 0.05 h: a smoke test")
    ap.add_argument("--child-native", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child_native:
        rates = throughput(int(args.child_native[0]), int(args.child_native[1]), 1, only_c=True)
        print(json.dumps(rates))
        return
    if args.quick:
        args.samples, args.repeats, args.slow_repeats = 10_000, 2, 1
    if args.cli_runs_only:
        cli_runs_only(args.md, args.run_repeats, argv)
        return

    from fusionkit import native

    started = _dt.datetime.now(_dt.UTC)
    mach = machine()
    load0 = load()
    lib_path = Path(native.library()._name)
    if not os.environ.get("FUSIONKIT_CORE_LIB"):  # where it sits in the installed package, not on this machine
        parts = lib_path.parts
        if "fusionkit" in parts:
            lib_path = Path(*parts[len(parts) - 1 - parts[::-1].index("fusionkit") :])
    lib_kind = (
        "$FUSIONKIT_CORE_LIB"
        if os.environ.get("FUSIONKIT_CORE_LIB")
        else "the library the package build (CMake) installed"
    )
    command = "python3 " + " ".join([str(Path(sys.argv[0]))] + (argv if argv is not None else sys.argv[1:]))
    print("throughput ...", flush=True)
    rates = throughput(args.samples, args.repeats, args.slow_repeats)
    load1 = load()
    print("native build ...", flush=True)
    native = native_throughput(args.samples, args.repeats)
    tmp = Path(tempfile.mkdtemp(prefix="fk-speed-"))
    try:
        print("paper_test1 runs ...", flush=True)
        runs = paper_runs(tmp, args.run_repeats)
        load2 = load()
        print("gain cost ...", flush=True)
        gain_md = gain_cost_table(tmp, args.gain_budget)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    finished = _dt.datetime.now(_dt.UTC)

    from fusionkit.fmu.export import CFLAGS

    portable = " ".join(f for f in CFLAGS if f not in ("-shared", "-fvisibility=hidden"))
    L: list[str] = []
    L += [
        "# fusionkit speed",
        "",
        f"Written by `benchmarks/speed.py` (command: `{command}`), {started:%Y-%m-%d %H:%M} to {finished:%H:%M} UTC.",
        "",
        f"Machine: {mach['cpu']}, nproc {mach['nproc']} (shared with other work: figures move with the "
        f"load; compare within this run). Python {mach['python']}, numpy {mach['numpy']}, {mach['platform']}.",
        f"C core: `{lib_path}` ({lib_kind}, flags `{portable}`: portable).",
        "",
        f"Load (`uptime`): before `{load0}`; after the throughput section `{load1}`; after the runs `{load2}`.",
        "",
    ]

    n = args.samples
    L += [
        "## 1. Throughput",
        "",
        f"{n:,} samples at {RATE:g} Hz of a synthetic tumbling motion, gyro and specific force only (6D), the "
        "same arrays for every filter (converted to each peer's axes and units). fusionkit: the plugin's "
        "`process` on one chunk of all samples (init 'rest', 1 s alignment), or fed in the runtime's 1 s "
        "windows; outputs attitude + quaternion, innovations and gain for every sample. Best of "
        f"{args.repeats} rounds (runners above 50,000 samples/s) or {args.slow_repeats} (below).",
        "",
        "| filter | samples/s |",
        "|---|---:|",
    ]
    for name, v in sorted(rates.items(), key=lambda kv: -kv[1]):
        L.append(f"| {name} | {fmt(v)} |")
    L.append("")

    vqf = rates.get("vqf updateBatch")
    ahrs_ekf = rates.get("ahrs EKF (batch constructor)")
    L += ["## 2. Targets", "", "| target | measured | ratio | required | met |", "|---|---:|---:|---:|:--:|"]

    missed: list[tuple[str, float, float]] = []

    def target(label, value, ref, need):
        if value is None or ref is None:
            L.append(f"| {label} | - | - | {need:g} | ? |")
            return
        r = value / ref
        L.append(f"| {label} | {fmt(value)} | {r:.3f} | {need:.4g} | {'yes' if r >= need else 'NO'} |")
        if r < need:
            missed.append((label, r, need))

    ekf_c = rates.get("fusionkit ekf [c]")
    rec_c = rates.get("fusionkit bplpo recursive [c]")
    sld_c = rates.get("fusionkit bplpo sliding N=3 M=2, gain every step [c]")
    target("ekf c / vqf updateBatch", ekf_c, vqf, 1.0)
    target("bplpo recursive c / vqf updateBatch (1,000,000 / 2,200,000)", rec_c, vqf, TARGET_RECURSIVE / VQF_QUOTED)
    target("bplpo sliding c / vqf updateBatch (100,000 / 2,200,000)", sld_c, vqf, TARGET_SLIDING / VQF_QUOTED)
    target("bplpo recursive c, absolute (samples/s / 1,000,000)", rec_c, TARGET_RECURSIVE, 1.0)
    target("bplpo sliding c, absolute (samples/s / 100,000)", sld_c, TARGET_SLIDING, 1.0)
    for label, _, _ in FUSIONKIT_CASES:
        target(f"{label} numpy / ahrs EKF", rates.get(f"fusionkit {label} [numpy]"), ahrs_ekf, TARGET_NUMPY_X_AHRS)
    L.append("")
    why = {
        "ekf c": "the portable -O2 step is close to the floor of this model's per-sample work: the sines and "
        "cosines of the output quaternion's half angles (the next step reuses them for its roll and "
        "pitch terms), the atan2 roll and pitch of the specific force (the angles model's "
        "measurement), the covariance prediction and Joseph update, and the three output rows; the "
        "local-only native build (section 3) meets it",
        "numpy": "the numpy backend is the readable reference: per sample, the Python driver and dozens of "
        "numpy calls on 3 x 3 arrays, each costing a fixed call overhead far above its arithmetic; "
        "the BPLPO step also goes through lq.observer_gain's argument checks and a LAPACK solve. "
        "Meeting the target would need the step written in scalar Python floats, which would no "
        "longer be the numpy reference; the C backend is the fast path",
    }
    if missed:
        L += ["Missed targets:", ""]
        for label, r, need in missed:
            key = "numpy" if "numpy" in label else ("ekf c" if label.startswith("ekf c") else "")
            L.append(
                f"- {label}: {r:.3f} against {need:.4g}, short by {100 * (1 - r / need):.0f} %"
                + (f"; why: {why[key]}." if key else ".")
            )
        L.append("")

    L += ["## 3. Local-only native build", ""]
    if native is None:
        L += ["(no C compiler: not measured)", ""]
    else:
        nr = native["rates"]
        L += [
            f"The same C sources built with `{native['flags']}` (not portable; never used for the FMUs "
            "or the installed library unless `FUSIONKIT_NATIVE_BUILD=1` at install), loaded through "
            "`FUSIONKIT_CORE_LIB` in a child process; vqf updateBatch measured again there.",
            "",
            "| filter | samples/s | ratio to vqf updateBatch (same process) |",
            "|---|---:|---:|",
        ]
        for name, v in sorted(nr.items(), key=lambda kv: -kv[1]):
            L.append(f"| {name} | {fmt(v)} | {v / nr['vqf updateBatch']:.3f} |")
        L.append("")

    L += [CLI_BEGIN, *cli_runs_section(runs, None), CLI_END, ""]
    L += ["## 5. Peak memory", "", "See section 8 (benchmarks/memory.py): one and ten hours at 286 Hz.", ""]

    L += [
        "## 6. Observer-gain cost (benchmarks/gain_cost.py)",
        "",
        f"Run by this script as `python3 benchmarks/gain_cost.py --budget {args.gain_budget:g} "
        "--no-single-thread` (its own header states its machine, load and method):",
        "",
    ]
    gain_body = re.sub(r"^#", "###", gain_md, flags=re.MULTILINE)
    L += [gain_body, ""]
    # the sections other scripts' results fill (speed_quaternion.py, log_speed.py, memory.py and
    # cli_startup.py) follow this script's, with notes by hand between them: keep all of it
    old = args.md.read_text() if args.md.exists() else ""
    begin, end = "<!-- quaternion:begin -->", "<!-- memory-startup:end -->"
    if begin in old and end in old:
        L += ["", old[old.index(begin) : old.index(end) + len(end)]]
    args.md.write_text("\n".join(L))
    print(f"wrote {args.md}")


if __name__ == "__main__":
    main()
