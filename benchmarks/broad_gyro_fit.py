"""Is BROAD's motion-dependent apparent gyro bias a rate-proportional error? The gyro error model
``omega_meas - omega_true = b + S omega (+ G f) (+ D alpha)`` fitted by least squares against the optical
reference, per trial and over all trials (diagnosis: nothing here chooses a parameter or enters a score).

* ``omega_true``: the reference's body rate, the rotation vector of ``conj(q_ref(k)) q_ref(k + W)`` over
  ``W dt`` (its mean rate over a window of ``W`` samples, ``--window`` s, 0.1 s by default); the gyro, the
  accelerometer (``f``, m/s^2, reported per g) and the rate change (``alpha``: a delay between the two clocks
  shows as ``D alpha``, D a time) are averaged over the same non-overlapping windows. Only windows wholly inside
  the movement mask with a finite reference are used.
* ``S`` (3 x 3, regressed on the measured rate, which is nearly noise-free, so that the reference's noise does not
  bias it): its diagonal is the scale-factor error, its symmetric off-diagonal the axes' non-orthogonality, its
  antisymmetric part a rotation between the gyro's axes and the reference's body frame (a gyro misalignment and
  the optical body-frame alignment alike, which a gyro fit cannot tell apart).
* ``G`` (3 x 3): g-sensitivity, deg/s per g.
* the apparent bias: the error's 10 s moving mean over the movement (what a bias estimator can follow), its
  spread (max - min per axis) and its RMS about its mean, with each model's prediction removed.

Also: the same model over all trials at once (one S and G, a bias per trial), and each trial's error predicted by
S and G fitted on the other trials only (``LOO``), its apparent-bias spread after that correction.

Usage::

    nice -n 10 .venv/bin/python benchmarks/broad_gyro_fit.py [--window 0.1] [--trial STEM ...] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
DATA = ROOT.parent / "shared" / "data" / "broad"
G0 = 9.81
DEG = 180.0 / math.pi
MODELS = ("b", "b+D", "b+S+D", "b+S+G+D")
LP_SECONDS = 10.0


def rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (n, 3) of unit quaternions (n, 4), the shorter way round."""
    q = np.where(q[:, :1] < 0, -q, q)
    v = q[:, 1:]
    s = np.linalg.norm(v, axis=1)
    ang = 2.0 * np.arctan2(s, q[:, 0])
    k = np.where(s > 1e-15, ang / np.where(s > 1e-15, s, 1.0), 2.0)
    return v * k[:, None]


def _quat_rows(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3), body -> navigation, of unit quaternions (n, 4) (NaN rows stay NaN)."""
    w, x, y, z = q.T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        1,
    )


def windows(trial: dict, seconds: float) -> dict[str, np.ndarray]:
    """Per non-overlapping window of the movement with a finite reference throughout: the rotation error psi
    (3,) = log(dR_gyro dR_ref^T) in the window's first body frame (rad; dR_gyro the raw gyro integrated, dR_ref
    the reference's turn), and the integrals that map the error model onto it, sum_j A_j x_j dt with A_j the
    reference's turn from the window's start to the middle of sample j's interval: ``B`` (3, 3) for b, ``Sx`` (3, 9) for S (the rate),
    ``Gx`` (3, 9) for G (f / g), ``Dx`` (3, 9) for D (the rate change); also the window's mean rate and its
    mid time. Exact to first order in the error for any window length."""
    from fusionkit.math.rotations import quat_conj, quat_mul

    W = max(2, round(seconds * trial["rate"]))
    dt = 1.0 / trial["rate"]
    n = (trial["t"].size - 1) // W
    N = n * W
    q = trial["q_ref"]
    q0, q1 = q[np.arange(n) * W], q[np.arange(n) * W + W]
    finite = np.isfinite(q).all(axis=1)
    ok = trial["movement"][:N].reshape(n, W).all(axis=1) & finite[:N].reshape(n, W).all(axis=1)
    ok &= np.isfinite(q1).all(axis=1)
    k = np.flatnonzero(ok)
    sel = (k[:, None] * W + np.arange(W)[None, :]).ravel()
    R = _quat_rows(q[(k[:, None] * W + np.arange(W + 1)[None, :]).ravel()]).reshape(k.size, W + 1, 3, 3)
    A = np.einsum("kba,kjbc->kjac", R[:, 0], R)  # R_start^T R_j
    A = 0.5 * (A[:, :-1] + A[:, 1:])  # sample j's rate acts over [j, j + 1]: its turn at mid-interval
    gyro = trial["gyro"][sel].reshape(k.size, W, 3)
    f = trial["accel"][sel].reshape(k.size, W, 3) / G0
    sm = np.apply_along_axis(lambda a: np.convolve(a, np.ones(5) / 5, mode="same"), 0, trial["gyro"])
    alpha = np.gradient(sm, dt, axis=0)[sel].reshape(k.size, W, 3)
    qg = np.tile([1.0, 0.0, 0.0, 0.0], (k.size, 1))
    for j in range(W):
        qg = quat_mul(qg, _exp(gyro[:, j] * dt))
    dq_ref = quat_mul(quat_conj(q0[k]), q1[k])
    psi = rotvec(quat_mul(qg, quat_conj(dq_ref)))
    kron = lambda x: np.einsum("kjab,kjc->kabc", A, x).reshape(k.size, 3, 9) * dt  # noqa: E731
    return {
        "psi": psi,
        "B": A.sum(axis=1) * dt,
        "Sx": kron(gyro),
        "Gx": kron(f),
        "Dx": kron(alpha),
        "gyro": gyro.mean(axis=1),
        "T": W * dt,
        "t": trial["t"][k * W] + 0.5 * W * dt,
    }


def _exp(rv: np.ndarray) -> np.ndarray:
    """Unit quaternions (n, 4) of rotation vectors (n, 3)."""
    a = np.linalg.norm(rv, axis=1)
    s = np.where(a > 1e-12, np.sin(0.5 * a) / np.where(a > 1e-12, a, 1.0), 0.5)
    return np.hstack([np.cos(0.5 * a)[:, None], rv * s[:, None]])


def design(win: dict, model: str) -> np.ndarray:
    """(n, 3, p) regressors of psi: b (3), then S (9, row-major: gyro axis, rate axis), G (9), D (9) as in model."""
    cols = [win["B"]]
    for name, key in (("S", "Sx"), ("G", "Gx"), ("D", "Dx")):
        if name in model:
            cols.append(win[key])
    return np.concatenate(cols, axis=2)


def split(theta: np.ndarray, model: str) -> dict[str, np.ndarray]:
    """Parameters after the bias -> S, G, D (3 x 3, row = gyro axis; zero when not in the model)."""
    out = {"S": np.zeros((3, 3)), "G": np.zeros((3, 3)), "D": np.zeros((3, 3))}
    i = 0
    for name in ("S", "G", "D"):
        if name in model:
            out[name] = theta[i : i + 9].reshape(3, 3)
            i += 9
    return out


def predict(win: dict, parts: dict[str, np.ndarray]) -> np.ndarray:
    """psi (n, 3) that S, G and D give (no bias)."""
    return sum(win[key] @ parts[name].ravel() for name, key in (("S", "Sx"), ("G", "Gx"), ("D", "Dx")))


def moving_mean(t: np.ndarray, x: np.ndarray, seconds: float) -> np.ndarray:
    """Centred mean over +-seconds/2 of the samples present (windows may have gaps)."""
    c = np.vstack([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0)])
    lo = np.searchsorted(t, t - 0.5 * seconds)
    hi = np.searchsorted(t, t + 0.5 * seconds, side="right")
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def apparent(win: dict, resid: np.ndarray) -> dict[str, list[float]]:
    """The error left's 10 s moving mean: its spread (max - min) and its RMS about its mean per axis, deg/s."""
    m = moving_mean(win["t"], resid, LP_SECONDS) * DEG
    return {
        "spread": list(np.ptp(m, axis=0)),
        "rms": list(np.sqrt(np.mean((m - m.mean(axis=0)) ** 2, axis=0))),
    }


def fit_trial(win: dict, model: str) -> tuple[np.ndarray, dict, np.ndarray]:
    """b (3), S/G/D, and the residual as a rate (n, 3), rad/s."""
    X = design(win, model)
    theta, *_ = np.linalg.lstsq(X.reshape(-1, X.shape[2]), win["psi"].ravel(), rcond=None)
    return theta[:3], split(theta[3:], model), (win["psi"] - X @ theta) / win["T"]


def fit_pooled(wins: dict[str, dict], model: str) -> dict:
    """One S and G over the given trials; a bias and a clock term D per trial (the reference's, not the gyro's)."""
    names = list(wins)
    shared = model.replace("+D", "")
    own = 3 + (9 if "D" in model else 0)
    rows, ys = [], []
    for i, nm in enumerate(names):
        w = wins[nm]
        X = design(w, shared)
        N = np.zeros((X.shape[0], 3, own * len(names)))
        N[:, :, own * i : own * i + 3] = w["B"]
        if "D" in model:
            N[:, :, own * i + 3 : own * i + own] = w["Dx"]
        rows.append(np.concatenate([N, X[:, :, 3:]], axis=2).reshape(-1, own * len(names) + X.shape[2] - 3))
        ys.append(w["psi"].ravel())
    theta, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(ys), rcond=None)
    return split(theta[own * len(names) :], shared)


def own_fit(win: dict, parts: dict) -> np.ndarray:
    """The residual rate (n, 3) after S and G given, with the trial's own bias and D fitted."""
    e = win["psi"] - predict(win, parts | {"D": np.zeros((3, 3))})
    X = design(win, "b+D")
    theta, *_ = np.linalg.lstsq(X.reshape(-1, X.shape[2]), e.ravel(), rcond=None)
    return (e - X @ theta) / win["T"]


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x**2)))


def fmt_m(M: np.ndarray, scale: float, digits: int = 2) -> str:
    return "[" + "; ".join(" ".join(f"{v * scale:+.{digits}f}" for v in row) for row in M) + "]"


def main(argv=None) -> int:
    import broad_quaternion as bq

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--window", type=float, default=1.0, help="window, s (default 1)")
    ap.add_argument("--trial", action="append", default=[], help="trial stem (default: every trial)")
    ap.add_argument("--json", type=Path, help="write the fitted S, G, D per trial and pooled here")
    args = ap.parse_args(argv)
    if not args.window > 0:
        print(f"--window {args.window}: must be > 0 s")
        return 2
    paths = sorted(p for p in DATA.iterdir() if p.suffix in (".hdf5", ".mat"))
    if args.trial:
        paths = [p for p in paths if p.stem in args.trial]
        if not paths:
            print(f"--trial {args.trial}: no such trial in {DATA}")
            return 2
    wins = {p.stem: windows(bq.load_trial(p), args.window) for p in paths}
    out: dict = {"window_s": args.window, "trials": {}, "pooled": {}}

    print(f"Per trial (window {args.window} s; movement windows only; S in 1e-3, G in deg/s/g, D in ms; deg/s)\n")
    print(
        "| trial | windows | max rate | rms rate | bias (b only) | diag S | S sym off (xy xz yz) | S antisym (mrad) "
        "| G | D diag | resid rms b / b+D / b+S+D / b+S+G+D | 10 s apparent-bias spread x,y,z: b+D -> b+S+D -> b+S+G+D |"
    )
    print("|" + "---|" * 12)
    for nm, w in wins.items():
        res, app = {}, {}
        for model in MODELS:
            b, parts, r = fit_trial(w, model)
            res[model] = rms(r) * DEG
            app[model] = apparent(w, r)
            if model == "b":
                b0 = b
            if model == "b+S+G+D":
                full = (b, parts)
        b, parts = full
        S = parts["S"]
        sym, anti = 0.5 * (S + S.T), 0.5 * (S - S.T)
        rate = np.linalg.norm(w["gyro"], axis=1)
        out["trials"][nm] = {
            "windows": int(w["gyro"].shape[0]),
            "b_deg_s": list(b * DEG),
            "S": S.tolist(),
            "G_deg_s_per_g": (parts["G"] * DEG).tolist(),
            "D_s": parts["D"].tolist(),
            "resid_rms_deg_s": res,
            "apparent": app,
        }
        sp = lambda m, app=app: " ".join(f"{v:.3f}" for v in app[m]["spread"])  # noqa: E731
        print(
            f"| {nm[:2]} | {w['gyro'].shape[0]} | {rate.max():.2f} | {rms(rate):.2f} | "
            f"{' '.join(f'{v:+.3f}' for v in b0 * DEG)} | {' '.join(f'{v:+.2f}' for v in np.diag(S) * 1e3)} | "
            f"{sym[0, 1] * 1e3:+.2f} {sym[0, 2] * 1e3:+.2f} {sym[1, 2] * 1e3:+.2f} | "
            f"{anti[2, 1] * 1e3:+.2f} {anti[0, 2] * 1e3:+.2f} {anti[1, 0] * 1e3:+.2f} | "
            f"{fmt_m(parts['G'], DEG, 3)} | {' '.join(f'{v * 1e3:+.1f}' for v in np.diag(parts['D']))} | "
            f"{' / '.join(f'{res[m]:.3f}' for m in MODELS)} | {sp('b+D')} -> {sp('b+S+D')} -> {sp('b+S+G+D')} |",
            flush=True,
        )

    if len(wins) > 1:
        print("\nPooled over the trials above (one S, G; a bias and D per trial):\n")
        for model in ("b+S+D", "b+S+G+D"):
            parts = fit_pooled(wins, model)
            out["pooled"][model] = {k: v.tolist() for k, v in parts.items()}
            g = f", G (deg/s/g) {fmt_m(parts['G'], DEG, 3)}" if "G" in model else ""
            print(f"- {model}: S (1e-3) {fmt_m(parts['S'], 1e3)}{g}")
        print(
            "\nLeave one out (S, G fitted on the other trials; the scored trial's own bias and D fitted, nothing "
            "else): error RMS and 10 s apparent-bias spread x,y,z (deg/s)\n"
        )
        print("| trial | b+D own fit | b+S+D LOO | b+S+G+D LOO | b+S+G+D own fit |")
        print("|---|---|---|---|---|")
        for nm, w in wins.items():
            cells = []
            for model, loo in (("b+D", False), ("b+S+D", True), ("b+S+G+D", True), ("b+S+G+D", False)):
                if loo:
                    parts = fit_pooled({k: v for k, v in wins.items() if k != nm}, model)
                    r = own_fit(w, parts)
                    out["trials"][nm][f"loo_{model}"] = {k: v.tolist() for k, v in parts.items()}
                else:
                    _, _, r = fit_trial(w, model)
                a = apparent(w, r)
                cells.append(f"{rms(r) * DEG:.3f}: {' '.join(f'{v:.3f}' for v in a['spread'])}")
            print(f"| {nm[:2]} | " + " | ".join(cells) + " |", flush=True)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
