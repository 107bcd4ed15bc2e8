"""Diagnostics of the GPS-aided mekf on one KITTI drive (the traces behind benchmarks/accuracy.md section 5's notes).

Not scores: the scores are loo_sweep.py's. Three views:

* ``trace``: mekf (numpy backend) on a drive with the Table 1 errors of loo_sweep (seed, point, optionally no
  accelerometer turn-on bias), one line per ``--step`` s: GPS speed and validity, yaw rate, the Euler errors
  against the OXTS attitude, the gyro z bias and its sigma, the accelerometer-bias estimate and sigma, rest,
  heading sigma; then every course fix and per-fix gravity update in ``--from``..``--to`` (innovation, its
  sigma, the correction).
* ``oxts``: the OXTS specific force (``ax/ay/az``) against its own attitude and velocity derivative, per drive:
  the mean and SD of f - R^T (a - g); and over 1 s fix intervals (as the filter forms them) the along-track
  residual's regression on omega^2 v (rectangle sums, the filter's, and the trapezoid rule).
* ``gaps``: the rows KITTI filled by interpolation (position, velocity or orientation mode -1), the rates at
  their ends, and the heading-error change of mekf across each.
* ``course``: the OXTS data itself at the 1 Hz GPS rows in ``--from``..``--to``: speed, the lateral velocity vl
  (body left), the course atan2(ve, vn) minus the OXTS heading (what the derived GPS course carries before its
  white noise), yaw rate, velocity mode, the unit's own velocity accuracy, satellites.
* ``tilt``: mekf's roll and pitch SD after 60 s split at ``--outage`` s, and how well a tilt error fixed in the
  navigation frame at that time, turned by the reference heading's change, predicts the error after it
  (``--until``): whether the tilt is gyro-propagated there; with and without the accelerometer turn-on bias.

Usage::

    python3 benchmarks/kitti_diag.py trace 2011_10_03_drive_0042 --seed 1 --from 0 --to 12
    python3 benchmarks/kitti_diag.py oxts
    python3 benchmarks/kitti_diag.py gaps 2011_10_03_drive_0027 --point gps_course_noise=0.0523599
    python3 benchmarks/kitti_diag.py gaps 2011_10_03_drive_0027 --rows keep --point gyro_gap_noise=0  # before
    python3 benchmarks/kitti_diag.py course 2011_09_29_drive_0071 --from 45 --to 80
    python3 benchmarks/kitti_diag.py tilt 2011_10_03_drive_0042 --point gps_course_noise=0.0174533
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import loo_sweep as L  # noqa: E402

from fusionkit import frames  # noqa: E402
from fusionkit.math.rotations import quat_to_euler  # noqa: E402
from fusionkit.models import quaternion as qm  # noqa: E402
from fusionkit.sources.kitti import columns, gps_sample_rows, read_oxts  # noqa: E402

G = 9.80665
# the in-sample point of the 2026-12-25 11:58 sweep (benchmarks/accuracy.md section 5); the notes before it were
# traced with gps_velocity_correlation_time 0 (--point gps_velocity_correlation_time=0)
POINT = {"accel_noise": 0.5, "gps_course_noise": math.radians(3.0), "gps_lever_arm": -0.5, "gps_min_speed": 0.5}
POINT |= {"gyro_noise": 0.001, "gps_velocity_correlation_time": 5.0}


def _drive(name: str) -> str:
    return name if name.endswith("_oxts") else name + "_oxts"


def run_traced(name: str, seed: int, point: dict, accel_bias: bool = True, rows: str = "drop") -> dict:
    """mekf (numpy) over the drive in 1 s windows as loo_sweep scores it, with every correction recorded; rows:
    the source's interpolated_rows (loo_sweep drops them; "keep" with gyro_gap_noise=0 is the code before the gap
    model)."""
    from fusionkit.estimators.mekf import Mekf
    from fusionkit.node import NodeContext
    from fusionkit.records import Chunk

    st = L._kitti_streams(_drive(name), seed, accel_bias, rows)
    params = {p.name: p.default for p in Mekf.params} | L.KITTI_FIXED | point | {"backend": "numpy"}
    node = Mekf(params, NodeContext("mekf"))
    corr: list = []
    rows: list = []
    correct, emit = node.correct, node._emit

    def traced_correct(channel, H, nu, r, dt_meas, keep, Ha=None, consider=False):
        dx = correct(channel, H, nu, r, dt_meas, keep, Ha, consider)
        if channel != "rest":
            corr.append((node.st.t_gyro, channel, np.atleast_1d(np.array(nu, float)), r / dt_meas, dx.copy()))
        return dx

    def traced_emit(out, has_mag):
        emit(out, has_mag)
        s = node.st
        sba = np.sqrt(np.diag(node.Pbb)) if s.ba_active else np.zeros(3)
        rows.append((*s.ba, *sba, float(node._at_rest(s.t_gyro))))

    node.correct, node._emit = traced_correct, traced_emit  # type: ignore[method-assign]
    outs: dict[str, list] = {"attitude": [], "bias": [], "status": []}
    for chunk, t_end in L.kitti_windows(st):
        for k, v in node.process(chunk, t_end).items():
            if len(v):
                outs[k].append(v)
    res = {k: Chunk.concat(v) for k, v in outs.items()}
    att = res["attitude"]
    q_ref = st["reference"].cols("qw", "qx", "qy", "qz")[np.searchsorted(st["reference"].t, att.t)]
    e = quat_to_euler(att.cols("qw", "qx", "qy", "qz")) - quat_to_euler(q_ref)
    return {
        "t": att.t,
        "err": np.degrees(np.remainder(e + np.pi, 2 * np.pi) - np.pi),
        "bias": res["bias"].values,
        "status": res["status"].values,
        "rows": np.array(rows),
        "corr": corr,
        "streams": st,
    }


def cmd_trace(args) -> None:
    r = run_traced(args.drive, args.seed, POINT | args.point, not args.no_accel_bias, args.rows)
    t, e, g, gy = r["t"], r["err"], r["streams"]["gps"], r["streams"]["gyro"]
    sel = t > 60.0
    if sel.any():
        print(
            f"after 60 s: heading RMSE {np.sqrt(np.mean(e[sel, 2] ** 2)):.2f}, roll mean / SD {e[sel, 0].mean():+.2f} / "
            f"{e[sel, 0].std():.2f}, pitch {e[sel, 1].mean():+.2f} / {e[sel, 1].std():.2f} deg"
        )
    print("    t  speed valid yaw_rate  d_roll d_pitch d_head   b_z  sig_bz    ba_x   ba_y   ba_z  sig_ba rest h_sig")
    for tt in np.arange(args.t0, min(args.t1, t[-1]), args.step):
        i = int(np.searchsorted(t, tt))
        j = min(int(np.searchsorted(g.t, tt)), len(g.t) - 1)
        k = int(np.searchsorted(gy.t, tt))
        w = r["rows"][i]
        print(
            f"{tt:5.1f} {g.values[j, 1]:6.2f} {g.values[j, 5]:5.0f} {np.degrees(gy.values[k, 2] - r['bias'][i, 2]):8.2f}"
            f" {e[i, 0]:7.2f} {e[i, 1]:7.2f} {e[i, 2]:6.2f} {np.degrees(r['bias'][i, 2]):6.3f} {np.degrees(r['bias'][i, 5]):6.3f}"
            f"  {w[0]:6.3f} {w[1]:6.3f} {w[2]:6.3f} {w[3]:6.3f} {w[6]:4.0f} {np.degrees(r['status'][i, 7]):5.2f}"
        )
    yaw_ref = None
    for tc, channel, nu, var, dx in r["corr"]:
        if not args.t0 <= tc <= args.t1:
            continue
        i = int(np.searchsorted(t, tc))
        extra = ""
        if channel == "course":
            if yaw_ref is None:
                st = r["streams"]["reference"]
                yaw_ref = np.degrees(quat_to_euler(st.cols("qw", "qx", "qy", "qz"))[:, 2])
            j = int(np.searchsorted(g.t, tc - 1e-6))
            yr = yaw_ref[int(np.searchsorted(r["streams"]["reference"].t, tc))]
            d = math.degrees(math.remainder(g.values[j, 0] - math.radians(yr), 2 * math.pi))
            extra = f" speed {g.values[j, 1]:.2f} course - reference yaw {d:+.2f}"
        dba = f" d_ba {np.round(dx[6:], 3)}" if len(dx) > 6 else ""
        print(
            f"{tc:7.2f} {channel:6s} nu {np.round(np.degrees(nu), 2)} sigma {math.degrees(math.sqrt(var)):.2f} deg"
            f" d_theta {np.round(np.degrees(dx[:3]), 2)}{dba} errors after {np.round(e[i], 2)}{extra}"
        )


def cmd_oxts(args) -> None:
    X, K = {"rectangle": [], "trapezoid": []}, []
    for folder in sorted((L.DATA / "kitti").glob("*_oxts")):
        t, v = read_oxts(folder)
        f = frames.flu_to_frd(columns(v, "ax", "ay", "az"))
        q = frames.kitti_attitude(*columns(v, "roll", "pitch", "yaw").T)
        Rs = np.array([qm.quat_matrix(x) for x in q])
        vel = np.column_stack([v[:, 6], v[:, 7], -v[:, 10]])
        a = np.gradient(vel, t, axis=0)
        res = np.einsum("nji,nj->ni", Rs, a - np.array([0.0, 0.0, G]))
        res = (f - res)[2:-2]
        at_rest = np.hypot(v[:, 6], v[:, 7]) < 0.05
        rest = (
            f"; at rest af/al {columns(v, 'af', 'al')[at_rest].mean(0).round(3)}, ax/ay {columns(v, 'ax', 'ay')[at_rest].mean(0).round(3)}"
            if at_rest.any()
            else ""
        )
        print(f"{folder.name}: f - R^T (a - g) mean {res.mean(0).round(3)} SD {res.std(0).round(3)} m/s^2{rest}")
        F = np.einsum("nij,nj->ni", Rs, f)
        rows = gps_sample_rows(t, 1.0)
        bad = (v[:, 27] < 0) | (v[:, 28] < 0) | (v[:, 29] < 0)
        for i0, i1 in zip(rows[:-1], rows[1:]):
            if bad[i0 : i1 + 1].any():
                continue
            T, dts = t[i1] - t[i0], np.diff(t[i0 : i1 + 1])
            an = (vel[i1] - vel[i0]) / T - np.array([0.0, 0.0, G])
            sums = {
                "rectangle": (F[i0 + 1 : i1 + 1] * dts[:, None]).sum(0),
                "trapezoid": (0.5 * (F[i0 + 1 : i1 + 1] + F[i0:i1]) * dts[:, None]).sum(0),
            }
            for m, s in sums.items():
                X[m].append((Rs[i1].T @ (s / T - an))[0])
            sl = slice(i0, i1 + 1)
            K.append(np.mean(v[sl, 19] ** 2 * v[sl, 8]))
    A = np.column_stack([np.ones(len(K)), K])
    for m, x in X.items():
        c = np.linalg.lstsq(A, np.array(x), rcond=None)[0]
        print(f"1 s intervals ({len(K)}), {m} sums: body-x residual = {c[0]:+.4f} m/s^2 {c[1]:+.4f} s * omega^2 v")


def cmd_gaps(args) -> None:
    name = _drive(args.drive)
    t_o, v = read_oxts(L.DATA / "kitti" / name)
    bad = (v[:, 27] < 0) | (v[:, 28] < 0) | (v[:, 29] < 0)
    idx = np.flatnonzero(bad)
    groups = [g for g in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(g)]
    point = POINT | args.point
    for seed in args.seeds:
        r = run_traced(name, seed, point, rows=args.rows)
        t, e, tilt = r["t"], r["err"][:, 2], r["err"][:, :2]
        sel, keep = t > 60.0, t > 60.0
        for g in groups:
            a, b = t_o[g[0]], t_o[g[-1]]
            w0, w1 = np.degrees(v[max(g[0] - 1, 0), 19]), np.degrees(v[min(g[-1] + 1, len(v) - 1), 19])
            jump = e[int(np.searchsorted(t, b + 0.3))] - e[int(np.searchsorted(t, a - 0.2))]
            if seed == args.seeds[0]:
                print(
                    f"rows {g[0]}-{g[-1]}, {a:.2f}-{b:.2f} s: yaw rate {w0:+.1f} .. {w1:+.1f} deg/s, heading error {jump:+.1f} deg"
                )
            if max(abs(w0), abs(w1)) > 10:
                keep = keep & ~((t >= a) & (t < b + 40.0))
        print(
            f"seed {seed}: after 60 s heading RMSE {np.sqrt(np.mean(e[sel] ** 2)):.2f} deg, roll / pitch SD "
            f"{tilt[sel, 0].std():.2f} / {tilt[sel, 1].std():.2f}; without the 40 s after the stretches in turns "
            f"(> 10 deg/s at an end) {np.sqrt(np.mean(e[keep] ** 2)):.2f}, {tilt[keep, 0].std():.2f} / {tilt[keep, 1].std():.2f}"
        )


def cmd_course(args) -> None:
    t, v = read_oxts(L.DATA / "kitti" / _drive(args.drive))
    vn, ve, yaw, vf, vl, wz, vacc, nsat, velmode = columns(
        v, "vn", "ve", "yaw", "vf", "vl", "wz", "vel_accuracy", "numsats", "velmode"
    ).T
    print("     t  speed     vl  course-heading  yaw_rate  velmode  vel_accuracy  sats   (deg, m/s, deg/s)")
    for i in gps_sample_rows(t, 1.0):
        if not args.t0 <= t[i] <= args.t1:
            continue
        sp = math.hypot(vn[i], ve[i])
        # OXTS yaw is ENU (from east, anticlockwise): the NED heading is pi/2 - yaw
        d = math.degrees(math.remainder(math.atan2(ve[i], vn[i]) - (math.pi / 2 - yaw[i]), 2 * math.pi))
        print(
            f"{t[i]:6.2f} {sp:6.2f} {vl[i]:+6.3f} {d if sp > 0.3 else math.nan:+15.2f} {math.degrees(wz[i]):+9.2f}"
            f" {velmode[i]:8.0f} {vacc[i]:13.3f} {nsat[i]:5.0f}"
        )


def cmd_tilt(args) -> None:
    point = POINT | args.point
    for seed in args.seeds:
        for bias in (True, False):
            r = run_traced(args.drive, seed, point, accel_bias=bias)
            t, e = r["t"], r["err"]
            ref = r["streams"]["reference"]
            yaw = np.unwrap(quat_to_euler(ref.cols("qw", "qx", "qy", "qz"))[:, 2])[np.searchsorted(ref.t, t)]
            s60, i0 = t > 60.0, int(np.searchsorted(t, args.outage))
            pre, post = s60 & (t < args.outage), t >= args.outage
            dpsi = yaw - yaw[i0]
            # a tilt error fixed in NED, seen as roll / pitch (about body x / y) after the heading turned by dpsi
            pr = np.cos(dpsi) * e[i0, 0] + np.sin(dpsi) * e[i0, 1]
            pp = -np.sin(dpsi) * e[i0, 0] + np.cos(dpsi) * e[i0, 1]
            k = post & (t < args.until)
            print(
                f"seed {seed}, accel bias {'injected' if bias else 'none'}: roll / pitch SD after 60 s "
                f"{e[s60, 0].std():.2f} / {e[s60, 1].std():.2f}; 60-{args.outage:g} s {e[pre, 0].std():.2f} / "
                f"{e[pre, 1].std():.2f} (mean {e[pre, 0].mean():+.2f} / {e[pre, 1].mean():+.2f}); {args.outage:g} s-end "
                f"{e[post, 0].std():.2f} / {e[post, 1].std():.2f}, heading turned up to {math.degrees(np.abs(dpsi[post]).max()):.0f} deg; "
                f"the NED-fixed error of {args.outage:g} s predicts {args.outage:g}-{args.until:g} s to "
                f"{np.sqrt(np.mean((pr[k] - e[k, 0]) ** 2)):.2f} / {np.sqrt(np.mean((pp[k] - e[k, 1]) ** 2)):.2f} deg RMS; "
                f"accel bias estimate at the end {np.round(r['rows'][-1][:3], 3)} m/s^2"
            )


def _kv(s: str) -> tuple[str, float]:
    k, _, val = s.partition("=")
    return k, float(val)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    tr = sub.add_parser("trace")
    tr.add_argument("drive")
    tr.add_argument("--seed", type=int, default=1)
    tr.add_argument("--point", type=_kv, nargs="*", default=[], help="grid values, e.g. gps_min_speed=2")
    tr.add_argument("--no-accel-bias", action="store_true")
    tr.add_argument("--from", dest="t0", type=float, default=0.0)
    tr.add_argument("--to", dest="t1", type=float, default=math.inf)
    tr.add_argument("--step", type=float, default=1.0)
    for p in (tr, gp := sub.add_parser("gaps")):
        p.add_argument("--rows", choices=("drop", "keep"), default="drop", help="the source's interpolated_rows")
    sub.add_parser("oxts")
    co = sub.add_parser("course")
    co.add_argument("drive")
    co.add_argument("--from", dest="t0", type=float, default=0.0)
    co.add_argument("--to", dest="t1", type=float, default=math.inf)
    ti = sub.add_parser("tilt")
    ti.add_argument("drive")
    ti.add_argument("--point", type=_kv, nargs="*", default=[])
    ti.add_argument("--seeds", type=int, nargs="*", default=[1, 2, 3])
    ti.add_argument("--outage", type=float, default=91.5, help="where the stretch to examine begins, s")
    ti.add_argument("--until", type=float, default=116.0, help="end of the prediction's check, s")
    gp.add_argument("drive")
    gp.add_argument("--point", type=_kv, nargs="*", default=[])
    gp.add_argument("--seeds", type=int, nargs="*", default=[1, 2, 3])
    args = ap.parse_args(argv)
    if hasattr(args, "point"):
        args.point = dict(args.point)
    {"trace": cmd_trace, "oxts": cmd_oxts, "gaps": cmd_gaps, "course": cmd_course, "tilt": cmd_tilt}[args.cmd](args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
