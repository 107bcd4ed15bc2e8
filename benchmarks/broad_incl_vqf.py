"""Why is mekf's BROAD inclination above vqf's? Each hypothesis of issue 12 item 4 measured per trial (diagnosis,
in sample: every run below uses the shipped defaults or one switch; nothing here chooses a parameter).

For each trial in ../shared/data/broad, mekf (C backend, shipped defaults) and vqf 2.1 (``updateBatch``, its
defaults, with its internal states) run over the trial; printed per trial (inclination RMSE over the movement
samples, deg, unless said):

* ``mekf`` / ``vqf``: the two filters;
* ``slow`` / ``fast``: the RMS of the navigation-frame tilt error vector (north, east; 2 * the quaternion error's
  x, y) split into its 5 s centred mean and the rest: lag and drift against dynamic acceleration and noise;
* ``6D``: mekf without the magnetometer (every sample zero, so none is used): how far the heading update leaks into
  the inclination (its gain's attitude rows are projected on NED down, its bias rows are not);
* ``gated`` / ``rest``: the share of movement samples whose tilt update the accelerometer gate withheld, and that
  mekf took for rest;
* ``bias difference``: the RMS difference of the two filters' gyro-bias estimates over the movement samples, deg/s (vqf's in
  motion comes from its own Kalman filter on the inclination correction, horizontal components only);
* ``vqf nomb``: vqf with its motion bias estimation off (``motionBiasEstEnabled=False``);
* ``bias x3``: mekf with the bias random walk ``gyro_bias_noise`` three times its default (a bias that follows
  faster in motion, on every axis), inclination and total RMSE.

``--series TRIAL`` prints, per 10 s of that trial, the share of movement samples, the mean |gyro|, both filters'
inclination RMSE and their mean bias estimates (deg/s). ``--sensitivity`` prints both filters' per-trial
inclination at the low-pass times either side of their defaults (mekf ``accel_filter_time`` 1 / 2 / 4 s, vqf
``tauAcc`` 2 / 3 / 4 s), the lag / attenuation trade-off both make.

Usage::

    nice -n 10 .venv/bin/python benchmarks/broad_incl_vqf.py [--trial 01_undisturbed_slow_rotation_A ...]
    nice -n 10 .venv/bin/python benchmarks/broad_incl_vqf.py --series 01_undisturbed_slow_rotation_A
    nice -n 10 .venv/bin/python benchmarks/broad_incl_vqf.py --sensitivity
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
DATA = ROOT.parent / "shared" / "data" / "broad"


def run_mekf(trial: dict, overrides: dict | None = None, window: float = 5.0) -> dict[str, np.ndarray]:
    """mekf over a trial in windows: q (n, 4), bias b (n, 3) and status (n, 8) at every gyro sample (NaN before)."""
    import broad_quaternion as bq

    from fusionkit.estimators.mekf import Mekf
    from fusionkit.node import NodeContext

    params = {p.name: p.default for p in Mekf.params} | dict(overrides or {})
    node = Mekf(params, NodeContext("mekf"))
    t = trial["t"]
    n = t.size
    out = {"q": np.full((n, 4), np.nan), "b": np.full((n, 3), np.nan), "status": np.full((n, 8), np.nan)}
    for res in bq.drive_windows(node, trial, window):
        att = res.get("attitude")
        if att is not None and len(att):
            idx = np.searchsorted(t, att.t)
            out["q"][idx] = att.cols("qw", "qx", "qy", "qz")
            out["b"][idx] = res["bias"].values[:, :3]
            st = res["status"].values
            out["status"][idx, : st.shape[1]] = st
    return out


def run_vqf(trial: dict, **params) -> dict[str, np.ndarray]:
    """vqf 2.1 updateBatch in BROAD's sensor frame; q (FRD -> NED) and bias (FRD, rad/s) in fusionkit's frames."""
    import broad_quaternion as bq
    from vqf import VQF

    flip = bq.FLIP
    v = VQF(1.0 / trial["rate"], **params)
    res = v.updateBatch(
        np.ascontiguousarray(trial["gyro"] * flip),
        np.ascontiguousarray(trial["accel"] * flip),
        np.ascontiguousarray(trial["mag"] * flip),
    )
    q = bq.quat_mul(bq.quat_mul(bq.Q_ENU_TO_NED, res["quat9D"]), bq.quat_conj(bq.Q_SENSOR_TO_FRD))
    return {"q": q, "b": res["bias"] * flip, "rest": np.asarray(res["restDetected"], bool)}


def tilt_vector(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    """Navigation-frame tilt error (north, east components of the error rotation), deg, per sample."""
    import broad_quaternion as bq

    e = bq.quat_mul(q, bq.quat_conj(q_ref))
    e = e * np.where(e[:, :1] < 0, -1.0, 1.0)
    return np.degrees(2.0 * e[:, 1:3])


def centred_mean(x: np.ndarray, n: int) -> np.ndarray:
    k = np.ones(n) / n
    return np.column_stack([np.convolve(np.nan_to_num(x[:, i]), k, mode="same") for i in range(x.shape[1])])


def diagnose(path: Path) -> dict[str, float]:
    import broad_quaternion as bq

    tr = bq.load_trial(path)
    sel = tr["movement"]
    m = run_mekf(tr)
    v = run_vqf(tr)
    r = {"mekf": bq.rmse(tr, m["q"])[2], "vqf": bq.rmse(tr, v["q"])[2]}
    n5 = int(round(5.0 * tr["rate"]))
    for name, q in (("mekf", m["q"]), ("vqf", v["q"])):
        tv = tilt_vector(q, tr["q_ref"])
        ok = sel & np.isfinite(tv).all(axis=1)
        slow = centred_mean(tv, n5)
        r[f"{name}_slow"] = float(np.sqrt(np.mean(np.sum(slow[ok] ** 2, axis=1))))
        r[f"{name}_fast"] = float(np.sqrt(np.mean(np.sum((tv - slow)[ok] ** 2, axis=1))))
    tr6 = dict(tr)
    tr6["mag"] = np.zeros_like(tr["mag"])
    r["mekf_6d"] = bq.rmse(tr, run_mekf(tr6)["q"])[2]
    ok = sel & np.isfinite(m["status"][:, 0])
    r["gated"] = float(np.mean(m["status"][ok, 1]))
    r["rest"] = float(np.mean(m["status"][ok, 0]))
    db = m["b"] - v["b"]
    ok = sel & np.isfinite(db).all(axis=1)
    r["db"] = float(np.degrees(np.sqrt(np.mean(np.sum(db[ok] ** 2, axis=1)))))
    r["vqf_nomb"] = bq.rmse(tr, run_vqf(tr, motionBiasEstEnabled=False)["q"])[2]
    from fusionkit.estimators.mekf import Mekf

    gbn = next(p.default for p in Mekf.params if p.name == "gyro_bias_noise")
    tot, _, inc = bq.rmse(tr, run_mekf(tr, {"gyro_bias_noise": 3.0 * gbn})["q"])
    r["bias3_incl"], r["bias3_total"] = inc, tot
    r["mekf_total"] = bq.rmse(tr, m["q"])[0]
    return r


COLUMNS = (
    ("mekf", "mekf", "{:.3f}"),
    ("vqf", "vqf", "{:.3f}"),
    ("mekf slow / fast", ("mekf_slow", "mekf_fast"), "{:.2f} / {:.2f}"),
    ("vqf slow / fast", ("vqf_slow", "vqf_fast"), "{:.2f} / {:.2f}"),
    ("mekf 6D", "mekf_6d", "{:.3f}"),
    ("gated", "gated", "{:.1%}"),
    ("rest", "rest", "{:.1%}"),
    ("bias difference (deg/s)", "db", "{:.3f}"),
    ("vqf nomb", "vqf_nomb", "{:.3f}"),
    ("bias x3 incl (total)", ("bias3_incl", "bias3_total", "mekf_total"), "{:.3f} ({:.2f} vs {:.2f})"),
)


def series(path: Path, step: float = 10.0) -> None:
    import broad_quaternion as bq

    tr = bq.load_trial(path)
    m, v = run_mekf(tr), run_vqf(tr)
    e_m = bq.errors_deg(m["q"], tr["q_ref"])[2]
    e_v = bq.errors_deg(v["q"], tr["q_ref"])[2]
    rate = np.linalg.norm(tr["gyro"], axis=1)
    t, sel = tr["t"], tr["movement"]
    print(f"{path.stem}: per {step:g} s (inclination RMSE over its movement samples, deg; bias means, deg/s)")
    print("| t (s) | movement | mean gyro norm (rad/s) | mekf | vqf | mekf bias x, y, z | vqf bias x, y, z |")
    print("|---|---|---|---|---|---|---|")
    for k in np.arange(0.0, t[-1], step):
        s = (t >= k) & (t < k + step)
        sm = s & sel & np.isfinite(e_m) & np.isfinite(e_v)

        def r(e, sm=sm):
            return f"{np.sqrt(np.mean(e[sm] ** 2)):.2f}" if sm.any() else "-"

        bm = ", ".join(f"{x:+.3f}" for x in np.degrees(np.nanmean(m["b"][s], axis=0)))
        bv = ", ".join(f"{x:+.3f}" for x in np.degrees(np.nanmean(v["b"][s], axis=0)))
        print(
            f"| {k:.0f} | {sm.sum() / max(s.sum(), 1):.0%} | {rate[s].mean():.2f} | {r(e_m)} | {r(e_v)} | {bm} | {bv} |"
        )


def sensitivity(paths: list[Path]) -> None:
    import broad_quaternion as bq

    runs = (
        ("mekf accel_filter_time 1", lambda tr: run_mekf(tr, {"accel_filter_time": 1.0})["q"]),
        ("mekf accel_filter_time 2 (default)", lambda tr: run_mekf(tr)["q"]),
        ("mekf accel_filter_time 4", lambda tr: run_mekf(tr, {"accel_filter_time": 4.0})["q"]),
        ("vqf tauAcc 2", lambda tr: run_vqf(tr, tauAcc=2.0)["q"]),
        ("vqf tauAcc 3 (default)", lambda tr: run_vqf(tr)["q"]),
        ("vqf tauAcc 4", lambda tr: run_vqf(tr, tauAcc=4.0)["q"]),
    )
    trials = [bq.load_trial(p) for p in paths]
    print("| inclination RMSE, deg | " + " | ".join(p.stem[:2] for p in paths) + " | mean |")
    print("|---" * (len(paths) + 2) + "|")
    for label, run in runs:
        inc = [bq.rmse(tr, run(tr))[2] for tr in trials]
        print(f"| {label} | " + " | ".join(f"{x:.3f}" for x in inc) + f" | {np.mean(inc):.3f} |", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trial", action="append", default=[], help="trial stem (default: every trial)")
    ap.add_argument("--series", metavar="TRIAL", help="the per-10 s table of one trial instead")
    ap.add_argument("--sensitivity", action="store_true", help="the low-pass-time table instead")
    args = ap.parse_args(argv)
    paths = sorted(p for p in DATA.iterdir() if p.suffix in (".hdf5", ".mat"))
    if args.series:
        found = [p for p in paths if p.stem == args.series]
        if not found:
            print(f"--series {args.series}: no such trial in {DATA} (have: {', '.join(p.stem for p in paths)})")
            return 2
        series(found[0])
        return 0
    if args.trial:
        paths = [p for p in paths if p.stem in args.trial]
    if args.sensitivity:
        sensitivity(paths)
        return 0
    print("| trial | " + " | ".join(c[0] for c in COLUMNS) + " |")
    print("|---" * (len(COLUMNS) + 1) + "|")
    rows = []
    for path in paths:
        r = diagnose(path)
        rows.append(r)
        cells = []
        for _, key, fmt in COLUMNS:
            keys = key if isinstance(key, tuple) else (key,)
            cells.append(fmt.format(*(r[k] for k in keys)))
        print(f"| {path.stem[:2]} | " + " | ".join(cells) + " |", flush=True)
    if len(rows) > 1:
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        cells = []
        for _, key, fmt in COLUMNS:
            keys = key if isinstance(key, tuple) else (key,)
            cells.append(fmt.format(*(mean[k] for k in keys)))
        print("| mean | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
