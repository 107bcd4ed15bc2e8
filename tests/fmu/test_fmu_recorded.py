"""The FMUs on recorded input: the simulated experiment and real recordings (committed fixtures).

fmpy simulates each FMU with the recorded gyro, accelerometer and heading-aid signals in the natural input
file (each sample at its own time stamp); the outputs must equal the Python estimator's on the same input
within 1e-9 rad. The FMU steps at a fixed
communication interval, so each recording is fed to both as uniformly sampled at its nominal rate.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")

from fusionkit.calibrators.tilt_heading import roll_pitch_from_specific_force, tilt_compensated_heading  # noqa: E402
from fusionkit.node import NodeContext  # noqa: E402
from fusionkit.plugins import Registry  # noqa: E402

from .test_fmu_export import CASES, X0, _python, _signals, simulate  # noqa: E402

pytestmark = pytest.mark.slow  # end-to-end runs of several seconds each


FIXTURES = Path(__file__).resolve().parents[1] / "fixtures"
TOL = 1e-9


def _source(name, params):
    cls = Registry.load().get(name).cls
    full = {p.name: p.default for p in cls.params} | params
    src = cls(full, NodeContext(name))
    return src.read(np.inf)


def sim_recording():
    s = _source("sim_vehicle", {"preset": "test1", "duration": 65.0, "seed": 5})
    t = s["gyro"].t
    gps = s["gps"]
    # each GPS fix goes in at the first IMU sample at or after it, valid above 2 m/s (as gps_course does)
    heading, valid = np.zeros(len(t)), np.zeros(len(t))
    k = np.searchsorted(t, gps.t - 1e-9)
    ok = (gps.col("valid") > 0.5) & (gps.col("speed") >= 2.0) & (k < len(t))
    heading[k[ok]] = np.angle(np.exp(1j * gps.col("course")[ok]))
    valid[k[ok]] = 1.0
    return 0.02, s["gyro"].values, s["accel"].values, heading, valid


def kitti_recording():
    drive = next((FIXTURES / "kitti").iterdir())
    s = _source("kitti_oxts", {"path": str(drive), "inject_errors": True, "seed": 3})
    n = len(s["gyro"])
    gps = s["gps"]
    heading, valid = np.zeros(n), np.zeros(n)
    k = np.minimum(np.searchsorted(s["gyro"].t, gps.t - 1e-9), n - 1)
    ok = (gps.col("valid") > 0.5) & (gps.col("speed") >= 2.0)
    heading[k[ok]] = np.angle(np.exp(1j * gps.col("course")[ok]))
    valid[k[ok]] = 1.0
    return 0.1, s["gyro"].values, s["accel"].values, heading, valid


def broad_recording():
    s = _source("broad", {"path": str(FIXTURES / "broad" / "02_undisturbed_slow_rotation_B_cut.hdf5")})
    f, m = s["accel"].values, s["mag"].values
    roll, pitch = roll_pitch_from_specific_force(f)
    heading = np.angle(np.exp(1j * tilt_compensated_heading(m, roll, pitch)))
    valid = (np.arange(len(f)) % 10 == 0).astype(float)  # a magnetometer heading aid at 28.6 Hz
    return 0.0035, s["gyro"].values, f, heading, valid


RECORDINGS = {"sim_vehicle": sim_recording, "kitti_fixture": kitti_recording, "broad_fixture": broad_recording}


@pytest.fixture(scope="module")
def fmus(fmu_build):
    """The FMU of a case at the recording's step, built once per session (tests/conftest.py's fmu_build): the
    FMI 2 builds at 0.02 s are test_fmu_export's."""

    def get(case, fmi, dt):
        est, extra = CASES[case]
        return fmu_build(
            est, {"initial": "given", "initial_attitude": X0, **extra}, None, fmi, validate=False, step_size=dt
        )

    return get


@functools.cache
def _read(recording):
    return RECORDINGS[recording]()


def _recorded(recording):
    """A recording read once per session for the three estimator cases that run on it (the sim_vehicle
    drive takes seconds to generate); each test gets its own copies of the arrays."""
    dt, *arrays = _read(recording)
    return (dt, *(a.copy() for a in arrays))


# FMI 3 on the BROAD recording, FMI 2 on the others (the two versions wrap one model source)
RUNS = [(r, c, 3 if r == "broad_fixture" else 2) for r in RECORDINGS for c in CASES]


@pytest.mark.parametrize("recording,case,fmi", RUNS)
def test_fmu_equals_python_estimator_on_recorded_input(fmus, recording, case, fmi):
    dt, gyro, accel, heading, valid = _recorded(recording)
    t = np.arange(len(gyro)) * dt
    ref = _python(case, t, gyro, accel, heading, valid)
    # the natural input file: each sample at its own time stamp (see fusionkit/fmu/variables.py)
    res = simulate(
        fmus(case, fmi, dt),
        t,
        _signals(t, gyro, accel, heading, valid),
        ["roll", "pitch", "heading", "qw", "qx", "qy", "qz"],
        dt=dt,
    )
    got = np.column_stack([res[k] for k in ("roll", "pitch", "heading", "qw", "qx", "qy", "qz")])
    assert got.shape == ref.attitude.shape
    assert np.abs(got - ref.attitude).max() < TOL
    assert np.ptp(ref.attitude[:, 2]) > 0.05  # the recording really moves the estimate
