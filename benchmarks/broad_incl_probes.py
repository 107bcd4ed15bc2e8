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
  apparent bias E omega of a scale-factor / misalignment error E moves when the rate changes).

Usage::

    nice -n 10 .venv/bin/python benchmarks/broad_incl_probes.py PROBE[=value] [--trial STEM ...]

prints, per trial, mekf's total / heading / inclination RMSE (deg) with the probe and without it (numpy
backend: about 12 s per run on an idle core).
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

    return {
        "butterworth": Butterworth,
        "mag_no_bias": MagNoBias,
        "bias_horizontal": BiasHorizontal,
        "bias_rate_steps": BiasRateSteps,
    }


def main(argv=None) -> int:
    import broad_quaternion as bq
    from fusionkit.estimators.mekf import Mekf

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "probe", help="butterworth | mag_no_bias | bias_horizontal=<rad/s/sqrt(s)> | bias_rate_steps=<sigma_E>"
    )
    ap.add_argument("--trial", action="append", default=[], help="trial stem (default: every trial)")
    args = ap.parse_args(argv)
    name, _, value = args.probe.partition("=")
    classes = probe_classes()
    if name not in classes:
        print(f"probe {name!r}: unknown; allowed: {', '.join(classes)}")
        return 2
    cls = classes[name]
    if name.startswith("bias_"):
        try:
            cls.value = float(value)
        except ValueError:
            print(f"probe {args.probe!r}: {name} needs a number, as {name}=0.0005")
            return 2
    paths = sorted(p for p in DATA.iterdir() if p.suffix in (".hdf5", ".mat"))
    if args.trial:
        paths = [p for p in paths if p.stem in args.trial]
    print(f"| trial | mekf | mekf with {args.probe} |")
    print("|---|---|---|")
    for path in paths:
        tr = bq.load_trial(path)
        base = bq.rmse(tr, bq.run_node(Mekf, tr, 5.0))
        got = bq.rmse(tr, bq.run_node(cls, tr, 5.0))
        fmt = " / ".join
        print(
            f"| {path.stem} | {fmt(f'{x:.3f}' for x in base)} | {fmt(f'{x:.3f}' for x in got)} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
