"""Why recursive BPLPO equals the EKF and sliding BPLPO is worse on simulated tests 1 and 2.

Runs configs/paper_test{1,2}.yaml once per seed with several ``bplpo`` variants beside the ``ekf``
(all on the same simulated sensors and calibrations), and records per variant: the error statistics
(MV, SD, RMSE per angle, deg, in the config's evaluation window) and the observer gains the estimators
log (``gain`` channel: the correction rate per unit innovation, 1/s), whose median over the window says
how fast each filter trusts the aids (a larger gain: faster, noisier).

    nice -n 10 .venv/bin/python benchmarks/bplpo_vs_ekf.py --test 1 --seeds 1-20 --out /tmp/t1.json
    nice -n 10 .venv/bin/python benchmarks/bplpo_vs_ekf.py --test 1 --seeds 1-10 --aid --out /tmp/aid1.json

Results and their reading: benchmarks/accuracy.md, section 1, "Why recursive BPLPO equals the EKF".
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fusionkit.evaluate import evaluate_streams
from fusionkit.graph import parse_graph
from fusionkit.plugins import Registry
from fusionkit.records import Chunk
from fusionkit.runtime import run_graph

# name -> bplpo params (ekf is always run, with the config's params)
VARIANTS = {
    "recursive": {"mode": "recursive"},
    "sliding": {"mode": "sliding"},  # the paper's N = 3, M = 2, horizon 1 s
    "sl_N1M1": {"mode": "sliding", "n_blocks": 1, "m_orders": 1},
    "sl_N6M2": {"mode": "sliding", "n_blocks": 6, "m_orders": 2},
    "sl_N3M4": {"mode": "sliding", "n_blocks": 3, "m_orders": 4},
    "sl_h5": {"mode": "sliding", "horizon": 5.0},
    "sl_h30": {"mode": "sliding", "horizon": 30.0},
    # each horizon starts at the stationary covariance sqrt(q r) of the default q and r
    "sl_ss": {"mode": "sliding", "sigma0": [0.0315, 0.0315, 0.283]},
}


def aid_error(test: int, seed: int) -> dict:
    """The accelerometer tilt aid's error (deg RMS, after the evaluation window's start): raw, and as a
    first-order low-pass of 28 s and 81 s (the recursive and the sliding tilt time constants) keeps it."""
    from scipy.signal import lfilter

    cfg_path = ROOT / "configs" / f"paper_test{test}.yaml"
    raw = yaml.safe_load(cfg_path.read_text())
    raw["nodes"]["sim"]["params"]["seed"] = seed
    for k in ("bplpo", "ekf", "swing", "mag_heading", "course"):
        raw["nodes"].pop(k)
    registry = Registry.load()
    graph = parse_graph(yaml.safe_dump(raw), registry, str(cfg_path), str(cfg_path.parent))
    parts: dict[str, list[Chunk]] = {}
    run_graph(graph, registry, taps=[lambda topic, ch: parts.setdefault(topic, []).append(ch)])
    acc, ref = Chunk.concat(parts["/accel_cal/accel"]), Chunk.concat(parts["/sim/reference"])
    idx = np.searchsorted(ref.t, acc.t)
    f = acc.values
    roll = np.arctan2(-f[:, 1], -f[:, 2]) - ref.col("roll")[idx]
    pitch = np.arcsin(np.clip(f[:, 0] / np.linalg.norm(f, axis=1), -1, 1)) - ref.col("pitch")[idx]
    sel = acc.t >= float(raw["evaluate"]["windows"][0].split(":")[0])
    dt = float(np.median(np.diff(acc.t)))
    out = {}
    for name, e in (("roll", np.degrees(roll[sel])), ("pitch", np.degrees(pitch[sel]))):
        out[name] = {"raw": float(np.sqrt(np.mean(e**2)))}
        for tau in (28.0, 81.0):
            a = math.exp(-dt / tau)
            out[name][f"lowpass_{tau:g}s"] = float(np.sqrt(np.mean(lfilter([1 - a], [1, -a], e) ** 2)))
    return out


def parse_seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def run_seed(test: int, seed: int, variants: dict) -> dict:
    cfg_path = ROOT / "configs" / f"paper_test{test}.yaml"
    raw = yaml.safe_load(cfg_path.read_text())
    raw["nodes"]["sim"]["params"]["seed"] = seed
    base = raw["nodes"].pop("bplpo")
    for name, params in variants.items():
        node = json.loads(json.dumps(base))
        node["params"] = {**(node.get("params") or {}), **params}
        raw["nodes"][f"bplpo_{name}"] = node
    registry = Registry.load()
    graph = parse_graph(yaml.safe_dump(raw), registry, str(cfg_path), str(cfg_path.parent))
    parts: dict[str, list[Chunk]] = {}
    run_graph(graph, registry, taps=[lambda topic, ch: parts.setdefault(topic, []).append(ch)])
    streams = {
        tp: Chunk(chs[0].rtype, np.concatenate([c.t for c in chs]), np.vstack([c.values for c in chs]))
        for tp, chs in parts.items()
    }
    window = raw["evaluate"]["windows"][0]
    res = evaluate_streams(streams, raw, windows=[window])
    out: dict = {}
    start = float(window.split(":")[0])
    for s in res.stats:
        d = {
            a: {"mv": s.angle(a).mv_deg, "sd": s.angle(a).sd_deg, "rmse": s.angle(a).rmse_deg}
            for a in ("roll", "pitch", "heading")
        }
        gain = streams.get(f"/{s.estimator}/gain")
        if gain is not None:
            # L (3 x 4, row-major): the diagonal L[i, i] is how fast angle i follows its own aid row
            g = gain.values[gain.t >= start][:, [0, 5, 10]]
            d["gain_diag_median"] = [
                float(np.nanmedian(g[:, i])) if np.isfinite(g[:, i]).any() else None for i in range(3)
            ]
            inn = streams[f"/{s.estimator}/innovation"]
            aid = inn.col("aid")[np.searchsorted(inn.t, gain.t[gain.t >= start])]
            # the heading gain at the steps that used each heading aid (1 = GPS course, 2 = magnetometer)
            d["heading_gain_median_gps"] = float(np.nanmedian(g[aid == 1, 2])) if np.any(aid == 1) else None
            d["heading_gain_median_mag"] = float(np.nanmedian(g[aid == 2, 2])) if np.any(aid == 2) else None
            d["steps_gps"], d["steps_mag"] = int(np.sum(aid == 1)), int(np.sum(aid == 2))
        out[s.estimator] = d
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--test", type=int, choices=(1, 2), default=1)
    ap.add_argument("--seeds", default="1-10")
    ap.add_argument("--variants", default=None, help="JSON object name -> bplpo params (default: recursive, sliding)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--aid", action="store_true", help="measure the tilt aid's error instead of the filters")
    a = ap.parse_args()
    if a.aid:
        res = {seed: aid_error(a.test, seed) for seed in parse_seeds(a.seeds)}
        Path(a.out).write_text(json.dumps(res, indent=1))
        for k in ("roll", "pitch"):
            print(k, {m: round(float(np.mean([r[k][m] for r in res.values()])), 2) for m in res[next(iter(res))][k]})
        return 0
    variants = json.loads(a.variants) if a.variants else VARIANTS
    results = {"test": a.test, "variants": variants, "seeds": {}}
    t0 = time.time()
    for seed in parse_seeds(a.seeds):
        results["seeds"][seed] = run_seed(a.test, seed, variants)
        Path(a.out).write_text(json.dumps(results, indent=1))
        print(f"seed {seed} done, {time.time() - t0:.0f} s", flush=True)
    results["wall_s"] = time.time() - t0
    Path(a.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
