"""Accuracy of the paper's two estimators (BPLPO and the Euler EKF): simulation, KITTI and BROAD.

Measures, and writes as Markdown (default ``benchmarks/accuracy.md``):

1. The simulated tests 1 and 2 (``configs/paper_test1.yaml``, ``paper_test2.yaml``): MV and SD of the
   roll, pitch and heading error per seed (window ``55:`` as the configs say), their mean over seeds
   1..10 and the SD across seeds, in the paper's Table 3/4 layout beside the paper's published figures
   (as docs/bplpo-math.md section 7 gives them).
2. The three KITTI drives (``configs/kitti.yaml``): Table 1 MEMS errors injected, 1 Hz GPS course,
   gyro bias over the first 20 s while driving; seeds 1..10 of the error generator per drive. Also the
   contamination of that bias window (the mean true OXTS rate over it), measured from the data.
3. The nine BROAD trials (``configs/broad.yaml``): the dataset's own metric (total, heading and
   inclination RMSE over the movement mask) per trial and the mean per group (undisturbed, disturbed;
   ``trials.json``), plus how much of each movement phase lies near pitch 90 deg (where the Euler
   filters are singular), the same metric without those samples, and what a magnetometer ellipsoid
   fit over the trial's first 90 s gives.

Every run goes through ``fusionkit.batch`` (local processes, ``--workers``), its outputs (MCAP logs,
per-run JSON, summary.md) under ``--out-dir`` (default /tmp/fusionkit-accuracy), not in the repository.
The out-dir's section folders are emptied first unless ``--resume`` (the batch then skips finished runs,
and the wall times no longer measure the whole work).

Usage::

    nice -n 10 python3 benchmarks/accuracy.py                 # the full run, writes benchmarks/accuracy.md
    nice -n 10 python3 benchmarks/accuracy.py --quick         # 2 seeds, 1 KITTI seed, 2 BROAD trials;
                                                              # writes OUT_DIR/accuracy.md unless --md
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
CONFIGS = ROOT / "configs"
ANGLES = ("roll", "pitch", "heading")
ESTIMATORS = ("bplpo", "ekf")

# The paper's Tables 3 and 4 (Keighobadi et al., ISA Transactions 2021), as copied into
# docs/bplpo-math.md section 7: mean value / standard deviation of the error, deg.
PAPER = {
    1: {"roll": (0.04, 0.89, 0.28, 1.82), "pitch": (0.06, 1.13, -0.54, 1.78), "heading": (4.54, 9.52, 4.69, 11.13)},
    2: {"roll": (0.85, 1.84, -2.25, 5.60), "pitch": (-0.09, 2.22, -1.57, 3.05), "heading": (-5.17, 6.59, -5.07, 6.57)},
}

NEAR_VERTICAL_DEG = (60.0, 80.0)


# ------------------------------------------------------------------------------------------ helpers


def sh(*cmd: str) -> str:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, check=False).stdout.strip()
    except OSError:
        return ""


def machine() -> dict[str, str]:
    model = ""
    for line in sh("lscpu").splitlines():
        if line.startswith("Model name"):
            model = line.split(":", 1)[1].strip()
    try:
        from importlib.metadata import version

        fk = version("fusionkit")
    except Exception:  # not installed as a distribution: say so rather than guess
        fk = "unknown"
    dirty = sh("git", "status", "--porcelain", "--untracked-files=no")
    return {
        "cpu": model or "unknown",
        "nproc": sh("nproc") or str(os.cpu_count()),
        "commit": sh("git", "rev-parse", "--short", "HEAD") or "unknown",
        # porcelain lines are "XY path"; sh() strips the first line's leading blank, so split, not slice
        "dirty": ", ".join(l.split(maxsplit=1)[1] for l in dirty.splitlines() if l.strip()),
        "fusionkit": fk,
        "python": sys.version.split()[0],
    }


def f2(x: Any, digits: int = 2) -> str:
    if x is None or not isinstance(x, (int, float, np.floating)) or not math.isfinite(x):
        return "nan"
    return f"{round(float(x), digits) + 0.0:.{digits}f}"


def pm(mean: float, sd: float, digits: int = 2) -> str:
    return f2(mean, digits) + (f" ± {f2(sd, digits)}" if isinstance(sd, float) and math.isfinite(sd) else "")


def mean_sd(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean and sample SD (ddof=1) of the finite values; NaN SD for fewer than two."""
    a = np.asarray([v for v in values if v is not None], float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return math.nan, math.nan, 0
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else math.nan, int(a.size)


def get(metrics: Mapping[str, Any], *keys: str) -> float:
    cur: Any = metrics
    for k in keys:
        if not isinstance(cur, Mapping) or k not in cur:
            return math.nan
        cur = cur[k]
    return float(cur) if isinstance(cur, (int, float)) and cur is not None else math.nan


def fresh(path: Path, resume: bool) -> Path:
    if path.exists() and not resume:
        shutil.rmtree(path)
    path.mkdir(parents=True, exist_ok=True)
    return path


def failures(result) -> list[str]:
    return [f"- run `{r['run_id']}` failed: {(r.get('error') or '').splitlines()[0][:200]}" for r in result.failed]


# ----------------------------------------------------------------------------------------- simulation


def _find_key(obj: Any, key: str) -> Any:
    if isinstance(obj, Mapping):
        if key in obj:
            return obj[key]
        for v in obj.values():
            hit = _find_key(v, key)
            if hit is not None:
                return hit
    return None


def sim_bias_check(cfg: Path, log: Path) -> str:
    """The config's gyro bias window against the simulator's first standstill, and the bias error it gives.

    Why: the bias is the mean of the gyro over the window, so a window that runs past the standstill
    takes the vehicle's turning into the bias, which the heading then carries as an offset.
    """
    import yaml
    from fusionkit import log as mcaplog

    p = yaml.safe_load(cfg.read_text())["nodes"]["gyro_cal"]["params"]
    start, end = (float(str(p[k]).split()[0]) for k in ("window_start", "window_end"))
    c = mcaplog.read_log(str(log))
    still = _find_key(c.metadata, "stationary_intervals_s") or []
    truth, est = c.streams.get("/sim/truth_bias"), c.streams.get("/gyro_cal/bias")
    if truth is None or est is None or not len(est):
        return f"Gyro bias window [{start:g}, {end:g}) s; no truth or estimate in the log to compare."
    k = min(int(np.searchsorted(truth.t, end)), len(truth) - 1)
    err = np.degrees(est.values[-1, :3] - truth.values[k, :3])
    first = still[0] if still else None
    inside = first is not None and first[0] <= start and end <= first[1]
    return (
        (
            f"Gyro bias window of the config: [{start:g}, {end:g}) s; the simulator's first standstill: "
            f"[{first[0]:g}, {first[1]:g}) s"
            if first
            else f"Gyro bias window [{start:g}, {end:g}) s"
        )
        + ("" if inside else " (**the window runs past the standstill**)")
        + (
            f". Bias estimate minus truth at the window's end, {log.stem}: "
            + ", ".join(f2(x, 3) for x in err)
            + " deg/s (x, y, z)."
        )
    )


def sim_section(out: Path, seeds: str, workers: int, resume: bool) -> tuple[list[str], dict]:
    from fusionkit.batch import batch_command

    lines = ["## 1. Simulated tests 1 and 2 (the paper's experiment)", ""]
    summary: dict[str, Any] = {}
    for test in (1, 2):
        cfg = CONFIGS / f"paper_test{test}.yaml"
        t0 = time.perf_counter()
        res = batch_command(
            str(cfg),
            seeds=seeds,
            seed_param="sim.seed",
            out_dir=fresh(out / f"sim_test{test}", resume),
            workers=workers,
            progress=False,
        )
        wall = time.perf_counter() - t0
        ok = res.ok
        windows = sorted({w for r in ok for w in (r.get("metrics") or {})})
        window = windows[0] if windows else "55:"
        lines += [
            f"### Test {test}: `configs/paper_test{test}.yaml`, window `{window}` s, seeds {seeds} "
            f"({len(ok)} ok of {len(res.records)}; batch wall time {wall:.0f} s, {workers} workers)",
            "",
            "Ours: the mean over seeds of each run's MV and SD, ± the SD across seeds (ddof=1). "
            "Paper: its Table " + ("3" if test == 1 else "4") + " (one real drive, no seeds).",
            "",
            "| angle | paper BPLPO MV | paper BPLPO SD | paper EKF MV | paper EKF SD "
            "| ours BPLPO MV | ours BPLPO SD | ours EKF MV | ours EKF SD |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        summary[f"test{test}"] = {}
        for a in ANGLES:
            p = PAPER[test][a]
            cells = [f2(x) for x in p]
            for est in ESTIMATORS:
                for stat in ("mv_deg", "sd_deg"):
                    m, s, _ = mean_sd([get(r["metrics"], window, est, a, stat) for r in ok])
                    cells.append(pm(m, s))
                    summary[f"test{test}"][f"{est}.{a}.{stat}"] = (m, s)
            lines.append(f"| {a} | " + " | ".join(cells) + " |")
        # the per-seed RMSE as well: MV and SD alone hide which estimator is closer on the whole
        lines += [
            "",
            "RMSE per angle, mean over seeds ± SD across seeds, deg:",
            "",
            "| angle | BPLPO RMSE | EKF RMSE | BPLPO - EKF (mean of per-seed differences) |",
            "|---|---:|---:|---:|",
        ]
        for a in ANGLES:
            rb = [get(r["metrics"], window, "bplpo", a, "rmse_deg") for r in ok]
            re_ = [get(r["metrics"], window, "ekf", a, "rmse_deg") for r in ok]
            d = [x - y for x, y in zip(rb, re_)]
            lines.append(
                f"| {a} | {pm(*mean_sd(rb)[:2])} | {pm(*mean_sd(re_)[:2])} | {pm(*mean_sd(d)[:2], digits=3)} |"
            )
        logs = [Path(r["log"]) for r in ok if r.get("log")]
        if logs:
            lines += ["", sim_bias_check(cfg, sorted(logs)[0])]
        lines += [""] + failures(res) + ["", f"Per-run figures: `{res.out_dir}/summary.md`.", ""]
        summary[f"test{test}"]["wall_s"] = wall
    return lines, summary


# ---------------------------------------------------------------------------------------------- KITTI


def kitti_contamination(drives: Sequence[Path]) -> list[str]:
    """Each drive's standstills (OXTS speed < 0.1 m/s): where gyro_cal (mode detect) can measure the bias."""
    from fusionkit.sources.kitti import columns, read_oxts

    rows = ["| drive | duration (s) | standstills (speed < 0.1 m/s) |", "|---|---:|---|"]
    for d in drives:
        t, v = read_oxts(d)
        speed = np.hypot(columns(v, "vn")[:, 0], columns(v, "ve")[:, 0])
        still = speed < 0.1
        edges = np.flatnonzero(np.diff(np.r_[0, still.astype(int), 0]))
        spans = [f"{t[a]:.1f} to {t[b - 1]:.1f} s" for a, b in zip(edges[::2], edges[1::2])]
        rows.append(f"| {d.name} | {t[-1] - t[0]:.1f} | {', '.join(spans) or 'none'} |")
    return rows


def kitti_section(out: Path, seeds: str, workers: int, resume: bool) -> tuple[list[str], dict]:
    from fusionkit.batch import RunSpec, parse_seeds, run_batch

    drives = sorted(p for p in (DATA / "kitti").glob("*_oxts") if p.is_dir())
    window = 60.0  # the quaternion filters' target window (benchmarks/accuracy.md section 5)
    # plan_inputs (--inputs) keeps only files, and a KITTI drive is a folder: the specs are built here,
    # one per (drive, seed), with the same overrides --input-param car.path / --seed-param car.seed make
    specs = [
        RunSpec(f"{d.name[:21]}-seed-{s}", (f"car.path={d}", f"car.seed={s}"), f"{d.name} seed {s}")
        for d in drives
        for s in parse_seeds(seeds)
    ]
    # A comparison that isolates what the missing standstill costs the Euler pair: no turn-on bias injected
    # (as if a stationary alignment like the paper's had removed it exactly) and gyro_cal given a window past
    # the end of every drive, so it passes the gyro unchanged. Same seeds, so the noise and the bias drift
    # are the same draws.
    specs += [
        RunSpec(
            f"{d.name[:21]}-nobias-seed-{s}",
            (
                f"car.path={d}",
                f"car.seed={s}",
                "car.gyro_turn_on_bias=0",
                "gyro_cal.mode=given",
                "gyro_cal.window_start=100000",
                "gyro_cal.window_end=100001",
            ),
            f"{d.name} seed {s}, no turn-on bias",
        )
        for d in drives
        for s in parse_seeds(seeds)
    ]
    t0 = time.perf_counter()
    res = run_batch(str(CONFIGS / "kitti.yaml"), specs, fresh(out / "kitti", resume), workers=workers, progress=False)
    wall = time.perf_counter() - t0
    by_drive: dict[str, list[dict]] = {}
    for r in res.ok:
        drive, _, _ = (
            r["run_id"].partition("-nobias-seed-") if "-nobias-" in r["run_id"] else r["run_id"].partition("-seed-")
        )
        key = drive + (" (no turn-on bias, no bias window)" if "-nobias-" in r["run_id"] else "")
        by_drive.setdefault(key, []).append(r["metrics"])
    lines = [
        "## 2. KITTI drives, Table 1 MEMS errors injected, 1 Hz GPS course",
        "",
        f"`configs/kitti.yaml` on each drive in `../shared/data/kitti`, error and GPS-noise seeds {seeds} "
        f"per drive, and the same without the turn-on bias ({len(res.ok)} ok of {len(specs)} runs; batch wall time {wall:.0f} s, {workers} workers). "
        "Reference: the OXTS RTK-aided attitude (same unit as the rates: not independent). "
        "Heading aid: GPS course only (no magnetometer). Mean over seeds ± SD across seeds of each "
        "run's MV and SD, deg.",
        "",
        "Gyro bias: only 2011_09_26_drive_0101 starts at rest; the Euler pair (no bias state) gets its bias from `gyro_cal` "
        "in mode detect, the mean rate over the first GPS-confirmed standstill, and runs on the raw gyro "
        "(turn-on bias drawn with 1-sigma 3 deg/s per axis) until one, or throughout on a drive without "
        "one. The drives' standstills (OXTS speed):",
        "",
    ]
    tail = [
        'Rows marked "no turn-on bias, no bias window" rerun the same seeds with the source\'s '
        "`gyro_turn_on_bias` set to 0 and gyro_cal passing the gyro unchanged: the errors the filters make "
        "when only the noise and the 0.01 deg/s bias drift remain, i.e. what the missing standstill costs. "
        "The GPS-aided quaternion filters of the same config (bias estimated online) are in section 5.",
        "",
    ]
    lines += kitti_contamination(drives) + [""]
    summary: dict[str, Any] = {"wall_s": wall}
    for win in ("0:", f"{window:g}:"):
        lines += [
            f"### Window `{win}` s",
            "",
            "| drive | estimator | roll MV | roll SD | pitch MV | pitch SD | heading MV | heading SD | heading RMSE |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for drive in sorted(by_drive):
            for est in ESTIMATORS:
                cells = []
                for a in ANGLES:
                    for stat in ("mv_deg", "sd_deg"):
                        m, s, n = mean_sd([get(mx, win, est, a, stat) for mx in by_drive[drive]])
                        cells.append(pm(m, s) if n else "no samples")
                        summary[f"{drive}.{win}.{est}.{a}.{stat}"] = (m, s)
                m, s, n = mean_sd([get(mx, win, est, "heading", "rmse_deg") for mx in by_drive[drive]])
                cells.append(pm(m, s) if n else "no samples")
                lines.append(f"| {drive} | {est} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += tail + failures(res) + [f"Per-run figures: `{res.out_dir}/summary.md`.", ""]
    return lines, summary


# ---------------------------------------------------------------------------------------------- BROAD


def broad_trial_facts(path: Path) -> dict[str, Any]:
    """Near-vertical share of the movement phase, from the optical reference, and an ellipsoid fit over [0, 90) s."""
    from fusionkit.calibrators.mag_ellipsoid import fit_ellipsoid
    from fusionkit.sources.broad import load_broad

    d = load_broad(path)
    q = d["opt_quat"]
    w, x, y, z = q.T
    # elevation of the sensor x axis (the pitch axis of the ZYX angles, the same in ENU and NED up to
    # sign, and the same for the sensor frame and FRD, which share x): |pitch| = asin|R[2, 0]|
    r20 = 2.0 * (x * z - w * y)
    pitch = np.degrees(np.arcsin(np.clip(np.abs(r20), 0.0, 1.0)))
    move = (d["movement"] > 0.5) & np.isfinite(pitch)
    facts: dict[str, Any] = {
        f"near{int(lim)}": float(np.mean(pitch[move] > lim)) if move.any() else math.nan for lim in NEAR_VERTICAL_DEG
    }
    fs = d["sampling_rate"]
    try:
        fit = fit_ellipsoid(d["imu_mag"][: int(90 * fs)], min_coverage=0.2)
        facts["ellipsoid"] = (
            f"hard iron {', '.join(f2(v, 1) for v in fit.hard_iron)} uT; soft-iron diagonal "
            f"{', '.join(f2(v, 3) for v in np.diag(fit.soft_iron))}; residual "
            f"{f2(100 * fit.residual_rel, 1)} %"
        )
    except Exception as exc:  # the refusal is the finding
        facts["ellipsoid"] = f"fit refused: {exc}"
    return facts


def broad_off_vertical(log: Path, limit_deg: float) -> dict[str, dict[str, float]]:
    """BROAD metric per estimator over the movement samples whose reference |pitch| is below ``limit_deg``."""
    from fusionkit.evaluate import broad_metrics, evaluate_run

    res = evaluate_run(log)
    out = {}
    for name, cmp in res.comparisons.items():
        keep = np.abs(np.degrees(cmp.reference[:, 1])) < limit_deg
        out[name] = broad_metrics(cmp.q_est[keep], cmp.q_ref[keep], cmp.moving[keep]).to_dict()
    return out


def broad_section(out: Path, trials: Sequence[str] | None, workers: int, resume: bool) -> tuple[list[str], dict]:
    from fusionkit.batch import plan_inputs, run_batch

    folder = DATA / "broad"
    info = json.loads((folder / "trials.json").read_text())["trials"]
    # two globs (the trials come as .hdf5 and .mat), one batch
    specs = plan_inputs(str(folder / "*.hdf5"), "imu.path") + plan_inputs(str(folder / "*.mat"), "imu.path")
    specs.sort(key=lambda s: s.run_id)
    if trials:
        specs = [s for s in specs if any(s.run_id.startswith(t) for t in trials)]
    t0 = time.perf_counter()
    res = run_batch(str(CONFIGS / "broad.yaml"), specs, fresh(out / "broad", resume), workers=workers, progress=False)
    wall = time.perf_counter() - t0
    t1 = time.perf_counter()
    facts = {s.run_id: broad_trial_facts(Path(s.label)) for s in specs}
    off = {r["run_id"]: broad_off_vertical(Path(r["log"]), NEAR_VERTICAL_DEG[0]) for r in res.ok if r.get("log")}
    wall_extra = time.perf_counter() - t1

    lines = [
        "## 3. BROAD trials: the dataset's metric",
        "",
        f"`configs/broad.yaml` on {len(specs)} trials of `../shared/data/broad` ({len(res.ok)} ok; batch "
        f"wall time {wall:.0f} s, {workers} workers; the extra analyses below {wall_extra:.0f} s). "
        "Gyro bias over the initial rest (0 to 20 s), tilt-compensated magnetometer heading, "
        "no magnetometer calibration (see the ellipsoid fits below), no GPS. "
        "RMSE over the movement mask of BROAD's total, heading and inclination error "
        "(q_err = q_est inv(q_ref)), deg, whole trial.",
        "",
        "| trial | group | BPLPO total | BPLPO heading | BPLPO incl. | EKF total | EKF heading | EKF incl. "
        f"| movement share with pitch > {NEAR_VERTICAL_DEG[0]:g} deg | > {NEAR_VERTICAL_DEG[1]:g} deg |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    keys = ("total_rmse_deg", "heading_rmse_deg", "inclination_rmse_deg")
    per: dict[str, dict[str, float]] = {}
    for r in sorted(res.ok, key=lambda r: r["run_id"]):
        tid = r["run_id"]
        groups = info.get(tid, {}).get("groups", [])
        group = "disturbed" if "disturbed" in groups else "undisturbed" if "undisturbed" in groups else "?"
        vals = {f"{est}.{k}": get(r["metrics"], "0:", est, "broad", k) for est in ESTIMATORS for k in keys}
        per[tid] = {**vals, "group": group}
        fa = facts.get(tid, {})
        lines.append(
            f"| {tid} | {group} | "
            + " | ".join(f2(vals[f"{e}.{k}"]) for e in ESTIMATORS for k in keys)
            + f" | {f2(100 * fa.get('near60', math.nan), 1)} % | {f2(100 * fa.get('near80', math.nan), 1)} % |"
        )
    lines += [
        "",
        "Mean per group (mean of the trials' RMSEs ± SD across trials), deg:",
        "",
        "| group | trials | BPLPO total | BPLPO heading | BPLPO incl. | EKF total | EKF heading | EKF incl. |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    summary: dict[str, Any] = {"wall_s": wall, "per_trial": per}
    for group in ("undisturbed", "disturbed", "all"):
        members = [v for v in per.values() if group == "all" or v["group"] == group]
        cells = []
        for e in ESTIMATORS:
            for k in keys:
                m, s, _ = mean_sd([v[f"{e}.{k}"] for v in members])
                cells.append(pm(m, s))
                summary[f"{group}.{e}.{k}"] = (m, s)
        lines.append(f"| {group} | {len(members)} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"The Euler filters' kinematics are singular at pitch ±90 deg. The same metric over the movement "
        f"samples whose reference |pitch| is below {NEAR_VERTICAL_DEG[0]:g} deg (the rest left out), deg:",
        "",
        "| trial | BPLPO total | BPLPO heading | BPLPO incl. | EKF total | EKF heading | EKF incl. | samples kept |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for tid in sorted(off):
        o = off[tid]
        n = o.get("bplpo", {}).get("n", 0)
        lines.append(
            f"| {tid} | "
            + " | ".join(f2(o.get(e, {}).get(k, math.nan)) for e in ESTIMATORS for k in keys)
            + f" | {n} |"
        )
    lines += [
        "",
        "Magnetometer ellipsoid fit (`fit_ellipsoid`, min_coverage 0.2) over each trial's first 90 s, "
        "which is why `configs/broad.yaml` has no `mag_ellipsoid` node:",
        "",
        "| trial | result |",
        "|---|---|",
    ]
    for tid in sorted(facts):
        lines.append(f"| {tid} | {facts[tid]['ellipsoid'].replace('|', '/')} |")
    lines += [""] + failures(res) + [f"Per-run figures: `{res.out_dir}/summary.md`.", ""] + quaternion_section()
    return lines, summary


def quaternion_section() -> list[str]:
    """The quaternion estimators' BROAD tables, as benchmarks/broad_quaternion.py last wrote them (its own
    command, machine and date stay with them)."""
    md = Path(__file__).with_name("broad_quaternion.md")
    head = [
        "### Quaternion estimators on the same trials",
        "",
        "mekf and bplpo with model quaternion (parameters chosen by leave-one-trial-out cross-validation) "
        "beside vqf, measured by `benchmarks/loo_sweep.py broad`; copied here from "
        "[broad_quaternion.md](broad_quaternion.md) as that script wrote it:",
        "",
    ]
    if not md.exists():
        return head[:3] + ["(not run yet: `python3 benchmarks/loo_sweep.py broad`)", ""]
    body = md.read_text().splitlines()
    # its title becomes a quoted block under this section's heading
    return head + ["> " + line if line else ">" for line in body[1:]] + [""]


# ----------------------------------------------------------------------------------------------- main


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--quick",
        action="store_true",
        help="seeds 1..2 for the simulation, seed 1 for KITTI, BROAD trials 01 and 24 only",
    )
    ap.add_argument("--out-dir", default="/tmp/fusionkit-accuracy", help="where every run's outputs go")
    ap.add_argument(
        "--md",
        default=None,
        help="the Markdown written (default benchmarks/accuracy.md; with --quick OUT_DIR/accuracy.md)",
    )
    ap.add_argument("--workers", type=int, default=2, help="local worker processes per batch")
    ap.add_argument("--sections", nargs="+", choices=("sim", "kitti", "broad"), default=["sim", "kitti", "broad"])
    ap.add_argument(
        "--resume", action="store_true", help="keep earlier runs in OUT_DIR (their wall time is not counted)"
    )
    ap.add_argument("--nice", type=int, default=10, help="lower this process' priority to at least this niceness")
    args = ap.parse_args(argv)

    # a shared 2-core machine: the batch workers inherit the niceness
    try:
        cur = os.nice(0)
        if cur < args.nice:
            os.nice(args.nice - cur)
    except OSError:
        pass
    out = Path(args.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md_path = Path(args.md) if args.md else (out / "accuracy.md" if args.quick else ROOT / "benchmarks" / "accuracy.md")
    sim_seeds = "1..2" if args.quick else "1..10"
    kitti_seeds = "1" if args.quick else "1..10"
    broad_trials = ["01", "24"] if args.quick else None

    started = time.perf_counter()
    date = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    m = machine()
    body: list[str] = []
    walls: dict[str, float] = {}
    for section in args.sections:
        t0 = time.perf_counter()
        if section == "sim":
            lines, _ = sim_section(out, sim_seeds, args.workers, args.resume)
        elif section == "kitti":
            lines, _ = kitti_section(out, kitti_seeds, args.workers, args.resume)
        else:
            lines, _ = broad_section(out, broad_trials, args.workers, args.resume)
        walls[section] = time.perf_counter() - t0
        body += lines
        print(f"{section}: {walls[section]:.0f} s", flush=True)
    total = time.perf_counter() - started

    cmd = " ".join(
        [
            "python3",
            os.path.relpath(sys.argv[0], ROOT) if argv is None else "benchmarks/accuracy.py",
            *(sys.argv[1:] if argv is None else argv),
        ]
    )
    head = [
        "# Accuracy of BPLPO and the Euler EKF: simulation, KITTI, BROAD",
        "",
        f"- command: `nice -n {args.nice} {cmd}` (from the project root){' (QUICK: shortened)' if args.quick else ''}",
        f"- machine: {m['cpu']}, {m['nproc']} cores (shared with other jobs), Python {m['python']}",
        f"- date: {date}",
        f"- git commit: {m['commit']}{' (at the start, tracked files with uncommitted changes: ' + m['dirty'] + ')' if m['dirty'] else ''}; "
        f"fusionkit {m['fusionkit']}",
        f"- run outputs: `{out}` (not in the repository)",
        f"- wall time: {total:.0f} s in all ("
        + ", ".join(f"{k} {v:.0f} s" for k, v in walls.items())
        + f"), {args.workers} worker processes per batch"
        + ("" if not args.resume else "; RESUMED: runs finished earlier were not run again"),
        "",
        "Error = estimate - reference, deg; roll and heading wrapped to (-180, 180]; MV = mean, SD about the "
        "mean (ddof=0) over a run's window; across seeds or trials: mean ± sample SD (ddof=1).",
        "",
    ]
    md_path.parent.mkdir(parents=True, exist_ok=True)
    # the section benchmarks/loo_sweep.py kitti wrote (its own command and date) is kept, not measured here
    old = md_path.read_text() if md_path.exists() else ""
    b, e = "<!-- loo_sweep kitti: begin", "<!-- loo_sweep kitti: end -->"
    keep = [old[old.index(b) : old.index(e) + len(e)], ""] if b in old and e in old else []
    md_path.write_text("\n".join(head + body + keep))
    print(f"wrote {md_path} ({total:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
