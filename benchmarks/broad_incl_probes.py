"""Probes of mekf's BROAD inclination against vqf's: four changes to mekf that vqf's design suggests, each a
subclass of the numpy reference (not in the estimators; diagnosis, in sample). Nothing here chooses a parameter.

* ``butterworth``: the specific force's low-pass as vqf's (a second-order Butterworth whose lag is
  ``accel_filter_time``, VQF's ``filterCoeffs``), kept in a gyro-strapdown frame as vqf keeps it; first order in
  mekf. For the same two poles' product a Butterworth pair has sqrt(2 T T_k) / (T + T_k) of the lag of two real
  poles T and T_k (mekf's low-pass and its tilt loop), 0.71 when T = T_k: less lag at the same attenuation;
* ``mag_no_bias``: the magnetometer's heading update leaves the gyro bias alone (its gain rows 0; Joseph's form
  keeps the covariance exact for that gain), as vqf's magnetometer never touches its bias;
* ``bias_horizontal=<density>``: an extra bias random walk (rad/s/sqrt(s)) across NED down only (vqf's bias
  follows the inclination correction in motion, its vertical part barely: biasVerticalForgettingFactor 1e-4);
* ``bias_rate_steps=<sigma_E>``: the bias covariance grows by sigma_E^2 |delta omega|^2 per gyro sample (the
  apparent bias E omega of a scale-factor / misalignment error E moves when the rate changes);
* ``scale_states=<sigma0>``: three gyro scale-factor states (diagonal, random constants with a prior sigma0, e.g.
  0.003 or 0.01) added to mekf's error state: omega = omega_m - b - s * (omega_m - b), the attitude error driven by
  -diag(omega) ds as by -db (session 7: benchmarks/broad_gyro_fit.py measured per-trial scale factors of up to
  0.8 % against the optical reference);
* ``gyro_cal=<loo|own>[:diag|:sym|:iso][@window]``: no filter change; the gyro corrected before the filter by a
  fixed omega_m - S omega_m, S fitted against the optical reference by benchmarks/broad_gyro_fit.py (model b+S+D,
  windows of 1 s or ``@window`` s) on the *other* trials only (``loo``: one S, a bias and clock term per trial),
  or on the scored trial itself (``own``: in sample); ``:diag`` keeps S's diagonal, ``:sym`` its symmetric part
  (no rotation between the gyro's axes and the others'), ``:iso`` the mean of its diagonal times I (one scale
  factor, as a clock's rate error would give). Runs with any backend (``--backend c`` is fast).

Usage::

    nice -n 10 .venv/bin/python benchmarks/broad_incl_probes.py PROBE[=value] [--trial STEM ...]
        [--set name=value ...] [--backend numpy|c]

prints, per trial, mekf's total / heading / inclination RMSE (deg) with the probe and without it (numpy
backend: about 12 s per run on an idle core), and the means; ``--set`` overrides a parameter in both runs.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
DATA = ROOT.parent / "shared" / "data" / "broad"


def butterworth2(tau: float, dt: float) -> tuple[float, float, float, float, float]:
    """VQF's filterCoeffs: (b0, b1, b2, a1, a2), cutoff sqrt(2) / (2 pi tau) Hz (DC group delay tau), bilinear."""
    fc = math.sqrt(2.0) / (2.0 * math.pi * tau)
    c = math.tan(math.pi * fc * dt)
    d = c * c + math.sqrt(2.0) * c + 1.0
    b0 = c * c / d
    return b0, 2.0 * b0, b0, 2.0 * (c * c - 1.0) / d, (1.0 - math.sqrt(2.0) * c + c * c) / d


def probe_classes():
    from fusionkit.estimators import _quaternion_common as qc
    from fusionkit.estimators.mekf import Mekf, inv_small
    from fusionkit.models import quaternion as qm

    class Butterworth(Mekf):
        """accel_lp from a second-order Butterworth in a gyro-strapdown frame (the numpy handler, low-pass swapped)."""

        def __init__(self, params, ctx):
            super().__init__(dict(params) | {"backend": "numpy"}, ctx)
            self.qg = np.array([1.0, 0.0, 0.0, 0.0])  # body -> strapdown frame, the bias-corrected gyro alone
            self.zs = None  # the filter's two state vectors, strapdown frame

        def _on_gyro(self, t, w):
            st = self.st
            dt = 0.0 if math.isnan(st.t_gyro) else t - st.t_gyro
            done = super()._on_gyro(t, w)
            if st.q is not None and dt > 0:
                self.qg = qm.propagate(self.qg, st.omega_hat, dt)
            return done

        def _on_accel(self, t, f):
            st, s = self.st, self.s
            if st.q is None or st.accel_lp is None:
                return super()._on_accel(t, f)
            # the parent's low-pass with accel_filter_time 0 passes f through: feed it the Butterworth's
            # output instead, and keep the rest detector on the raw sample
            dt = self._interval(t, st.t_accel)
            R = qm.quat_matrix(self.qg)
            x = R @ f
            b0, b1, b2, a1, a2 = butterworth2(s.accel_filter_time, dt)
            if self.zs is None:
                x0 = R @ st.accel_lp
                self.zs = [x0 * (1.0 - b0), x0 * (b2 - a2)]
            y = b0 * x + self.zs[0]
            self.zs = [b1 * x - a1 * y + self.zs[1], b2 * x - a2 * y]
            lp = R.T @ y
            rest_update = st.rest.update_accel
            st.rest.update_accel(t, f, dt, s)
            st.rest.update_accel = lambda *a: None  # already fed the raw sample
            saved = self.s
            self.s = qc.QuaternionSettings(**{**saved.__dict__, "accel_filter_time": 0.0})
            try:
                super()._on_accel(t, lp)
            finally:
                self.s = saved
                st.rest.update_accel = rest_update

    class MagNoBias(Mekf):
        """the magnetometer's heading update with the bias's gain rows 0."""

        def __init__(self, params, ctx):
            super().__init__(dict(params) | {"backend": "numpy"}, ctx)

        def correct(self, channel, H, nu, r, dt_meas, keep, Ha=None, consider=False):
            if channel != "mag" or self.st.ba_active:
                return super().correct(channel, H, nu, r, dt_meas, keep, Ha, consider)
            P = self.P
            PHt = P @ H.T
            S = H @ PHt
            m = S.shape[0]
            S.flat[:: m + 1] += r / dt_meas
            K = PHt @ inv_small(S)
            K[:3] = qc.project_correction(K[:3], self.st.q, keep)
            K[3:] = 0.0
            KPH = K @ PHt.T
            P = P - KPH - KPH.T + K @ S @ K.T
            self.P = 0.5 * (P + P.T)
            return K @ nu

    class BiasHorizontal(Mekf):
        """an extra bias random walk of density `value` across NED down."""

        value = 0.0

        def __init__(self, params, ctx):
            super().__init__(dict(params) | {"backend": "numpy"}, ctx)

        def predict(self, omega_hat, dt):
            super().predict(omega_hat, dt)
            d = qm.mag_heading_jacobian(self.st.q)[0, :3]
            self.P[3:, 3:] += self.value**2 * dt * (np.eye(3) - np.outer(d, d))

    class BiasRateSteps(Mekf):
        """the bias covariance grows by value^2 |delta omega|^2 per gyro sample."""

        value = 0.0

        def __init__(self, params, ctx):
            super().__init__(dict(params) | {"backend": "numpy"}, ctx)
            self.w_prev = None

        def predict(self, omega_hat, dt):
            super().predict(omega_hat, dt)
            if self.w_prev is not None:
                dw = omega_hat - self.w_prev
                self.P[3:, 3:] += self.value**2 * float(dw @ dw) * np.eye(3)
            self.w_prev = np.array(omega_hat, dtype=float)

    class ScaleStates(Mekf):
        """gyro scale-factor states s (3,) beside [dtheta, db]: covariance blocks Pxs (6, 3) and Pss (3, 3)."""

        value = 0.0

        def __init__(self, params, ctx):
            super().__init__(dict(params) | {"backend": "numpy"}, ctx)
            self.sf = np.zeros(3)
            self.Pxs = np.zeros((6, 3))
            self.Pss = np.eye(3) * self.value**2

        def _on_gyro(self, t, w):
            # the filter sees the rate with the scale-factor estimate removed: omega_m - b - s * (omega_m - b)
            return super()._on_gyro(t, w - self.sf * (w - self.st.b))

        def predict(self, omega_hat, dt):
            Phi = qm.transition(omega_hat, dt)
            super().predict(omega_hat, dt)
            C = np.zeros((6, 3))
            C[:3] = Phi[:3, 3:] * omega_hat[None, :]  # the ds column: Phi_tb diag(omega)
            cross = Phi @ self.Pxs @ C.T
            self.P = self.P + cross + cross.T + C @ self.Pss @ C.T
            self.Pxs = Phi @ self.Pxs + C @ self.Pss

        def correct(self, channel, H, nu, r, dt_meas, keep, Ha=None, consider=False):
            P9 = np.block([[self.P, self.Pxs], [self.Pxs.T, self.Pss]])
            H9 = np.hstack([H, np.zeros((H.shape[0], 3))])
            PHt = P9 @ H9.T
            S = H9 @ PHt
            m = S.shape[0]
            S.flat[:: m + 1] += r / dt_meas
            K = PHt @ inv_small(S)
            if keep is not None:
                K[:3] = qc.project_correction(K[:3], self.st.q, keep)
            KPH = K @ PHt.T
            P9 = P9 - KPH - KPH.T + K @ S @ K.T
            P9 = 0.5 * (P9 + P9.T)
            self.P, self.Pxs, self.Pss = P9[:6, :6].copy(), P9[:6, 6:].copy(), P9[6:, 6:].copy()
            return K @ nu

        def _apply(self, dx):
            self.sf = self.sf + dx[6:]
            super()._apply(dx[:6])

        def reset_heading_variance(self, var):
            super().reset_heading_variance(var)
            d = qm.mag_heading_jacobian(self.st.q)[0, :3]
            self.Pxs[:3] -= np.outer(d, d @ self.Pxs[:3])

        def reset_tilt_variance(self, var):
            super().reset_tilt_variance(var)
            d = qm.mag_heading_jacobian(self.st.q)[0, :3]
            self.Pxs[:3] = np.outer(d, d @ self.Pxs[:3])

    return {
        "butterworth": Butterworth,
        "mag_no_bias": MagNoBias,
        "bias_horizontal": BiasHorizontal,
        "bias_rate_steps": BiasRateSteps,
        "scale_states": ScaleStates,
    }


def gyro_calibrations(how: str, stems: list[str], window: float = 1.0) -> dict[str, np.ndarray]:
    """Per trial stem, the S (3, 3) of ``gyro_cal=how``: ``loo`` fitted on the other trials, ``own`` on the trial
    itself (benchmarks/broad_gyro_fit.py, model b+S+D); ``:diag`` keeps the diagonal."""
    import broad_gyro_fit as gf
    import broad_quaternion as bq

    how, _, w = how.partition("@")
    window = float(w) if w else window
    mode, _, part = how.partition(":")
    paths = sorted(p for p in DATA.iterdir() if p.suffix in (".hdf5", ".mat"))
    wins = {p.stem: gf.windows(bq.load_trial(p), window) for p in paths}
    out = {}
    for stem in stems:
        if mode == "loo":
            S = gf.fit_pooled({k: v for k, v in wins.items() if k != stem}, "b+S+D")["S"]
        else:
            S = gf.fit_trial(wins[stem], "b+S+D")[1]["S"]
        out[stem] = {
            "": S,
            "diag": np.diag(np.diag(S)),
            "sym": 0.5 * (S + S.T),
            "iso": np.eye(3) * np.trace(S) / 3.0,
        }[part]
    return out


def main(argv=None) -> int:
    import broad_quaternion as bq
    from fusionkit.estimators.mekf import Mekf

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "probe",
        help="butterworth | mag_no_bias | bias_horizontal=<rad/s/sqrt(s)> | bias_rate_steps=<sigma_E> | "
        "scale_states=<sigma0> | gyro_cal=<loo|own>[:diag]",
    )
    ap.add_argument("--trial", action="append", default=[], help="trial stem (default: every trial)")
    ap.add_argument("--set", action="append", default=[], help="name=value: a parameter for both runs")
    ap.add_argument("--backend", default=None, help="gyro_cal only: the filter's backend (numpy or c)")
    ap.add_argument(
        "--estimator", default="mekf", help="gyro_cal only: the filter to run (mekf, bplpo_quaternion or vqf)"
    )
    args = ap.parse_args(argv)
    name, _, value = args.probe.partition("=")
    classes = probe_classes()
    if name not in classes and name != "gyro_cal":
        print(f"probe {name!r}: unknown; allowed: {', '.join(classes)}, gyro_cal")
        return 2
    overrides: dict = {}
    known = {p.name: p for p in Mekf.params}
    for item in args.set:
        k, _, v = item.partition("=")
        if k not in known or not v:
            print(f"--set {item!r}: expected name=value with name one of mekf's parameters")
            return 2
        try:
            overrides[k] = type(known[k].default)(v) if not isinstance(known[k].default, str) else v
        except ValueError:
            print(f"--set {item!r}: {v!r} is not a {type(known[k].default).__name__}")
            return 2
    if name in ("gyro_cal",):
        how, _, w = value.partition("@")
        try:
            bad_window = bool(w) and not float(w) > 0
        except ValueError:
            bad_window = True
        if how.partition(":")[0] not in ("loo", "own") or how.partition(":")[2] not in ("", "diag", "sym", "iso"):
            bad_window = True
        if bad_window:
            print(
                f"probe {args.probe!r}: gyro_cal needs loo or own, optionally :diag, :sym or :iso and @window "
                "(s, > 0), as gyro_cal=loo:diag@2"
            )
            return 2
        if args.backend is not None:
            overrides["backend"] = args.backend
        ests = bq.estimator_classes()
        if args.estimator not in ("mekf", "bplpo_quaternion", "vqf"):
            print(f"--estimator {args.estimator!r}: allowed mekf, bplpo_quaternion, vqf")
            return 2
        cls, extra_params = ests[args.estimator]
        if args.estimator == "vqf" and (overrides or args.set):
            print("--estimator vqf: runs at its defaults (no --set or --backend)")
            return 2
        overrides = extra_params | overrides
    else:
        cls = classes[name]
        if args.backend is not None or args.estimator != "mekf":
            print("--backend, --estimator: only for gyro_cal (the other probes are numpy subclasses of mekf)")
            return 2
    if name.startswith("bias_") or name == "scale_states":
        try:
            cls.value = float(value)
        except ValueError:
            print(f"probe {args.probe!r}: {name} needs a number, as {name}=0.0005")
            return 2
    paths = sorted(p for p in DATA.iterdir() if p.suffix in (".hdf5", ".mat"))
    if args.trial:
        paths = [p for p in paths if p.stem in args.trial]
    cal = gyro_calibrations(value, [p.stem for p in paths]) if name == "gyro_cal" else {}
    label = args.probe + "".join(f", {k}={v}" for k, v in overrides.items())
    est = args.estimator
    print(f"| trial | {est} | {est} with {label} | " + ("S applied |" if cal else "final scale states (1e-3) |"))
    print("|---|---|---|---|")
    rows = []
    for path in paths:
        tr = bq.load_trial(path)
        base = bq.rmse(tr, bq.run_node(cls if name == "gyro_cal" else Mekf, tr, 5.0, overrides))
        extra = ""
        if name == "gyro_cal":
            S = cal[path.stem]
            got = bq.rmse(tr, bq.run_node(cls, tr | {"gyro": tr["gyro"] - tr["gyro"] @ S.T}, 5.0, overrides))
            extra = " S (1e-3) [" + "; ".join(" ".join(f"{v * 1e3:+.2f}" for v in row) for row in S) + "] |"
        else:
            node_holder = []

            class Kept(cls):  # keeps the node for its final state
                def __init__(self, params, ctx, holder=node_holder):
                    super().__init__(params, ctx)
                    holder.append(self)

            got = bq.rmse(tr, bq.run_node(Kept, tr, 5.0, overrides))
            if hasattr(node_holder[0], "sf"):
                extra = " " + " ".join(f"{v * 1e3:+.2f}" for v in node_holder[0].sf) + " |"
        rows.append((base, got))
        fmt = " / ".join
        print(
            f"| {path.stem} | {fmt(f'{x:.3f}' for x in base)} | {fmt(f'{x:.3f}' for x in got)} |{extra}",
            flush=True,
        )
    mb, mg = np.mean([r[0] for r in rows], axis=0), np.mean([r[1] for r in rows], axis=0)
    print(f"| mean | {' / '.join(f'{x:.3f}' for x in mb)} | {' / '.join(f'{x:.3f}' for x in mg)} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
