"""Where on BROAD does the quaternion filters' inclination error arise, against vqf's? (diagnosis, in sample)

For each trial in ../shared/data/broad, mekf (at its defaults, or with ``--set name=value`` overrides) and
vqf (defaults) run over the trial; the movement samples are binned by the 1 s centred mean of |gyro|
(rad/s) and by the 1 s centred mean of the magnitude error | |f| - g | (m/s^2, a measure of dynamic
acceleration), and each bin's share of the samples and the inclination RMSE (deg) of both filters are
printed, with its share of the mean squared error (what a bin contributes to the trial's RMSE^2).

Usage::

    nice -n 10 .venv/bin/python benchmarks/broad_incl_diag.py [--set gyro_scale_noise=0.01 ...]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
DATA = ROOT.parent / "shared" / "data" / "broad"

RATE_BINS = (0.0, 0.5, 2.0, 4.0, np.inf)
DYN_BINS = (0.0, 0.5, 1.5, 3.0, np.inf)


def centred_mean(x: np.ndarray, n: int) -> np.ndarray:
    k = np.ones(n) / n
    return np.convolve(x, k, mode="same")


def table(label, key, bins, sel, e_m, e_v) -> list[str]:
    out = []
    tot_m, tot_v = np.sum(e_m[sel] ** 2), np.sum(e_v[sel] ** 2)
    for lo, hi in zip(bins[:-1], bins[1:]):
        b = sel & (key >= lo) & (key < hi)
        if b.sum() == 0:
            continue
        out.append(
            f"  {label} [{lo:g}, {hi:g}): {b.sum() / sel.sum():5.1%} of samples, incl RMSE mekf "
            f"{np.sqrt(np.mean(e_m[b] ** 2)):.2f} vqf {np.sqrt(np.mean(e_v[b] ** 2)):.2f}, share of MSE mekf "
            f"{np.sum(e_m[b] ** 2) / tot_m:5.1%} vqf {np.sum(e_v[b] ** 2) / tot_v:5.1%}"
        )
    return out


def main(argv=None) -> int:
    import broad_quaternion as bq
    from fusionkit.estimators.mekf import Mekf
    from fusionkit_peers.estimators import VqfEstimator

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", action="append", default=[], help="mekf parameter override name=value")
    args = ap.parse_args(argv)
    over = {k: float(v) for k, v in (s.split("=", 1) for s in args.set)}
    pooled = {"rate": [], "dyn": [], "m": [], "v": []}
    for path in sorted(p for p in DATA.iterdir() if p.suffix in (".hdf5", ".mat")):
        tr = bq.load_trial(path)
        n = max(1, int(round(tr["rate"])))
        rate = centred_mean(np.linalg.norm(tr["gyro"], axis=1), n)
        dyn = centred_mean(np.abs(np.linalg.norm(tr["accel"], axis=1) - 9.81), n)
        e_m = bq.errors_deg(bq.run_node(Mekf, tr, 5.0, over), tr["q_ref"])[2]
        e_v = bq.errors_deg(bq.run_node(VqfEstimator, tr, 5.0), tr["q_ref"])[2]
        sel = tr["movement"] & np.isfinite(e_m) & np.isfinite(e_v)
        print(
            f"{path.stem}: incl RMSE mekf {np.sqrt(np.mean(e_m[sel] ** 2)):.3f} vqf {np.sqrt(np.mean(e_v[sel] ** 2)):.3f}"
        )
        print("\n".join(table("rate", rate, RATE_BINS, sel, e_m, e_v)))
        print("\n".join(table("dyn ", dyn, DYN_BINS, sel, e_m, e_v)))
        for k, v in (("rate", rate), ("dyn", dyn), ("m", e_m), ("v", e_v)):
            pooled[k].append(v[sel])
    r, d, m, v = (np.concatenate(pooled[k]) for k in ("rate", "dyn", "m", "v"))
    allsel = np.ones(r.size, bool)
    print("all trials pooled (samples, not the mean of trial RMSEs):")
    print("\n".join(table("rate", r, RATE_BINS, allsel, m, v)))
    print("\n".join(table("dyn ", d, DYN_BINS, allsel, m, v)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
