"""The exported FMUs (FMI 2.0 and 3.0 co-simulation, native C): validation, parity with the Python
estimators through fmpy and ecospy, independence of instances, checkpoints, misuse, and the per-step time
measured by a small C host (tests/fmu/host.c).

The Python reference is the estimator plugin run on record chunks (fusionkit.estimators.euler_arrays.python_run, the
plugins' own driver); the calibration chain inside the FMU is checked against a numpy reimplementation
of the design note's formulas (section 6) here.
"""

from __future__ import annotations

import math
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from fmpy.fmi3 import FMU3Slave  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from fusionkit.estimators import euler_arrays  # noqa: E402
from fusionkit.fmu.export import find_compiler  # noqa: E402
from fusionkit.fmu import model_description as md  # noqa: E402
from fusionkit.fmu.export import ExportError, export_fmu  # noqa: E402
from fusionkit.fmu.variables import variables  # noqa: E402
from fusionkit.models import ahrs  # noqa: E402

pytestmark = pytest.mark.slow  # every test builds or runs FMUs (compiles, several seconds each)

TOL = 1e-9
DT = 0.02
X0 = [0.1, -0.1, 0.5]
CASES = {"ekf": ("ekf", {}), "bplpo-recursive": ("bplpo", {}), "bplpo-sliding": ("bplpo", {"mode": "sliding"})}
HERE = Path(__file__).parent


def trajectory(n: int, seed: int = 0, gps_every: int = 50):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT
    x = np.column_stack([0.3 * np.sin(0.5 * t), 0.2 * np.sin(0.3 * t + 1.0), np.unwrap(2.5 * np.sin(0.1 * t) + 0.4)])
    xd = np.gradient(x, DT, axis=0)
    gyro = np.array([ahrs.body_rate_from_euler_rates(a, b) for a, b in zip(x, xd)]) + 0.01 * rng.normal(size=(n, 3))
    accel = np.array([ahrs.specific_force_at_rest(a) for a in x]) + 0.05 * rng.normal(size=(n, 3))
    heading = np.array([ahrs.wrap_angle(v) for v in x[:, 2] + 0.05 * rng.normal(size=n)])
    valid = (np.arange(n) % gps_every == 0).astype(float)
    return t, gyro, accel, heading, valid, x


@pytest.fixture(scope="module")
def build(fmu_build):
    """The FMU of a case, built once per session (tests/conftest.py's fmu_build, which test_fmu_recorded's
    FMI 2 builds at the same step share)."""

    def get(case: str, fmi: int, calibration=None) -> Path:
        est, extra = CASES[case]
        # validated by test_validate_fmu_reports_no_problem (not twice here)
        return fmu_build(est, {"initial": "given", "initial_attitude": X0, **extra}, calibration, fmi, validate=False)

    return get


def _signals(t, gyro, accel, heading, valid, speed=10.0):
    """The natural input file: each sample at its own time stamp."""
    names = [f"gyro[{i + 1}]" for i in range(3)] + [f"accel[{i + 1}]" for i in range(3)]
    dtype = (
        [("time", float)]
        + [(n, float) for n in names]
        + [("gps_course", float), ("gps_speed", float), ("gps_valid", bool)]
    )
    sig = np.zeros(len(t), dtype=dtype)
    sig["time"] = t
    for i in range(3):
        sig[f"gyro[{i + 1}]"] = gyro[:, i]
        sig[f"accel[{i + 1}]"] = accel[:, i]
    sig["gps_course"] = heading
    sig["gps_speed"] = speed
    sig["gps_valid"] = valid > 0.5
    return sig


def simulate(path, t, sig, outputs, dt=DT, **kw):
    """fmpy's simulate_fmu over the samples t (uniform, step dt) to t[-1] + dt, the step that reports the last
    sample's estimate; returns the n records whose estimate_time is t (the FMU's outputs at t_k + dt are
    the estimate at t_k), for comparison with the Python rows at t."""
    res = fmpy.simulate_fmu(
        str(path),
        start_time=0.0,
        stop_time=t[-1] + dt,
        step_size=dt,
        output_interval=dt,
        input=sig,
        output=["estimate_time", *outputs],
        **kw,
    )
    assert len(res) == len(t) + 1
    np.testing.assert_array_equal(res["estimate_time"][1:], t)
    return res[1:]


def _python(case, t, gyro, accel, heading, valid, bias=None, aid="gps"):
    est, extra = CASES[case]
    return euler_arrays.python_run(
        est, {"initial": "given", "initial_attitude": X0, **extra}, t, gyro, accel, heading, valid, bias, aid
    )


# ----------------------------------------------------------------------------------------------
# validation and the one description
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("case", list(CASES))
def test_validate_fmu_reports_no_problem(build, case, fmi):
    path = build(case, fmi)
    assert validate_fmu(str(path)) == []
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
    folder = "binaries/linux64" if fmi == 2 else "binaries/x86_64-linux"
    est = CASES[case][0]
    assert f"{folder}/fusionkit_{est}.so" in names
    assert {f"sources/{f}" for f in md.SOURCE_FILES} <= names and "sources/fk_variables.h" in names
    assert ("sources/buildDescription.xml" in names) == (fmi == 3)


@pytest.mark.parametrize("fmi", [2, 3])
def test_model_description_and_c_header_come_from_one_description(build, fmi):
    path = build("bplpo-recursive", fmi)
    mdesc = read_model_description(str(path))
    vs = variables("bplpo", euler_arrays.full_params("bplpo", {"initial": "given", "initial_attitude": X0}))
    got = [(v.name, v.valueReference, v.causality, v.variability) for v in mdesc.modelVariables]
    assert got == [(v.name, v.vr, v.causality, v.variability) for v in vs]
    with zipfile.ZipFile(path) as zf:
        header = zf.read("sources/fk_variables.h").decode()
    enum = dict((int(vr), name) for name, vr in re.findall(r"FK_VR_(\w+) = (\d+)", header))
    assert enum == {v.vr: md.c_identifier(v.name) for v in vs}
    starts = {v.name: v.start for v in mdesc.modelVariables}
    assert float(starts["initial_attitude[3]"]) == X0[2] and float(starts["q[3]"]) == 1.6e-1
    # the input convention travels with the FMU: every input's description states it
    inputs = [v for v in mdesc.modelVariables if v.causality == "input"]
    assert len(inputs) == 14
    assert all("stamped at" in v.description and "communication point t" in v.description for v in inputs)


def test_fmpy_compile_rebuilds_the_fmu_from_its_sources(build, tmp_path):
    if shutil.which("cmake") is None or find_compiler() is None:
        pytest.skip("fmpy compile needs cmake and a C compiler")
    original = build("bplpo-recursive", 3)
    rebuilt = tmp_path / "rebuilt.fmu"
    shutil.copy(original, rebuilt)
    with zipfile.ZipFile(rebuilt) as zf:
        before = zf.read("binaries/x86_64-linux/fusionkit_bplpo.so")
    res = subprocess.run(
        [sys.executable, "-m", "fmpy.cli", "compile", str(rebuilt)], capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stdout + res.stderr
    with zipfile.ZipFile(rebuilt) as zf:
        assert zf.read("binaries/x86_64-linux/fusionkit_bplpo.so") != before  # really rebuilt
    assert validate_fmu(str(rebuilt)) == []
    t, gyro, accel, heading, valid, _ = trajectory(100)
    sig = _signals(t, gyro, accel, heading, valid)
    runs = [simulate(p, t, sig, ["roll", "pitch", "heading"]) for p in (original, rebuilt)]
    for k in ("roll", "pitch", "heading"):
        np.testing.assert_array_equal(runs[0][k], runs[1][k])


def test_export_refuses_what_the_c_core_cannot_do(tmp_path):
    with pytest.raises(ExportError, match="n_blocks = 12"):
        export_fmu("bplpo", {"mode": "sliding", "n_blocks": 12}, None, 2, tmp_path / "x.fmu")
    with pytest.raises(ExportError, match="fmi_version must be 2 or 3"):
        export_fmu("ekf", {}, None, 4, tmp_path / "x.fmu")
    with pytest.raises(ValueError, match="unknown calibration keys"):
        export_fmu("ekf", {}, {"hardiron": [0, 0, 0]}, 2, tmp_path / "x.fmu")


# ----------------------------------------------------------------------------------------------
# parity with the Python estimators
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("case", list(CASES))
def test_fmpy_simulation_equals_python_estimator(build, case, fmi):
    n = 300
    t, gyro, accel, heading, valid, _ = trajectory(n)
    ref = _python(case, t, gyro, accel, heading, valid)
    res = simulate(
        build(case, fmi),
        t,
        _signals(t, gyro, accel, heading, valid),
        ["roll", "pitch", "heading", "qw", "qx", "qy", "qz", "aid", "innovation_norm"],
    )
    got = np.column_stack([res[k] for k in ("roll", "pitch", "heading", "qw", "qx", "qy", "qz")])
    assert got.shape == ref.attitude.shape == (n, 7)
    assert np.abs(got - ref.attitude).max() < TOL
    np.testing.assert_array_equal(res["aid"], ref.aid)
    assert np.abs(res["innovation_norm"][1:] - ref.norm[1:]).max() < TOL
    assert (ref.aid == 1).sum() >= 5


def _ecos_run(path, t, gyro, accel, heading, valid):
    """ecospy as a master with the natural convention: the sample of t_k set at t_k, the estimate of t_k
    read at t_k + dt."""
    from ecospy import EcosSimulation, EcosSimulationStructure

    ss = EcosSimulationStructure()
    ss.add_model("fk", str(path))
    sim = EcosSimulation(structure=ss, step_size=DT)

    def put(k):
        for i in range(3):
            sim.set_real(f"fk::gyro[{i + 1}]", float(gyro[k, i]))
            sim.set_real(f"fk::accel[{i + 1}]", float(accel[k, i]))
        sim.set_real("fk::gps_course", float(heading[k]))
        sim.set_real("fk::gps_speed", 10.0)
        sim.set_bool("fk::gps_valid", bool(valid[k] > 0.5))

    try:
        sim.init()
        out = []
        for k in range(len(t)):
            if k:  # the start time's samples went in with the initialisation (the start values here)
                put(k)
            sim.step(1)
            assert sim.get_real("fk::estimate_time") == pytest.approx(t[k], abs=1e-12)
            out.append([sim.get_real(f"fk::{k}") for k in ("roll", "pitch", "heading")])
        sim.terminate()
    finally:
        sim.free()
        ss.free()
    return np.array(out)


@pytest.mark.parametrize("fmi", [2, 3])
def test_ecospy_runs_the_fmu_with_the_same_results(build, fmi, ecospy):
    n = 150
    t, gyro, accel, heading, valid, _ = trajectory(n, seed=3)
    for case in ("bplpo-recursive", "ekf"):
        ref = _python(case, t, gyro, accel, heading, valid)
        got = _ecos_run(build(case, fmi), t, gyro, accel, heading, valid)
        assert np.abs(got - ref.euler).max() < TOL


def test_libcosimpy_runs_the_fmi2_fmu_with_the_same_results(build):
    pytest.importorskip("libcosimpy")
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    n = 150
    t, gyro, accel, heading, valid, _ = trajectory(n, seed=4)
    path = build("bplpo-sliding", 2)
    vr = {v.name: v.valueReference for v in read_model_description(str(path)).modelVariables}
    ref = _python("bplpo-sliding", t, gyro, accel, heading, valid)
    ex = CosimExecution.from_step_size(step_size=int(round(DT * 1e9)))  # libcosim counts nanoseconds
    i = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=str(path), instance_name="fk"))
    man = CosimManipulator.create_override()
    ex.add_manipulator(manipulator=man)
    obs = CosimObserver.create_last_value()
    ex.add_observer(observer=obs)
    outs = [vr["roll"], vr["pitch"], vr["heading"]]
    ins = (
        [vr[f"gyro[{j + 1}]"] for j in range(3)]
        + [vr[f"accel[{j + 1}]"] for j in range(3)]
        + [vr["gps_course"], vr["gps_speed"]]
    )
    got = []
    for k in range(n):  # the sample of t_k set at t_k, the estimate of t_k read at t_k + dt
        man.slave_real_values(i, ins, [*map(float, gyro[k]), *map(float, accel[k]), float(heading[k]), 10.0])
        man.slave_boolean_values(i, [vr["gps_valid"]], [bool(valid[k] > 0.5)])
        ex.step(1)
        got.append(obs.last_real_values(i, outs))
        assert obs.last_real_values(i, [vr["estimate_time"]])[0] == pytest.approx(t[k], abs=1e-12)
    assert np.abs(np.array(got) - ref.euler).max() < TOL


def test_calibrations_inside_the_fmu_match_the_formulas(build):
    """Gyro bias, hard and soft iron, tilt compensation and the swing table, against numpy; GPS below
    the minimum speed is not used, so the magnetometer heading is."""
    rng = np.random.default_rng(11)
    n = 200
    t, gyro, accel, _, _, x = trajectory(n, seed=5)
    bias = np.array([0.01, -0.02, 0.005])
    hard = np.array([4.0, -3.0, 6.0])
    soft = np.eye(3) + 0.03 * rng.normal(size=(3, 3))
    swing = np.array([0.02, -0.01, 0.03, 0.01, -0.02])
    field_ned = np.array([20.0, 1.5, 45.0])
    # raw magnetometer whose calibrated value is the body-frame field
    body = np.array([ahrs_rotation(a).T @ field_ned for a in x])
    raw = np.linalg.solve(soft, body.T).T + hard + 0.05 * rng.normal(size=(n, 3))
    cal = {"gyro_bias": bias, "hard_iron": hard, "soft_iron": soft, "swing": swing, "min_gps_speed": 3.0}
    path = build("bplpo-recursive", 2, calibration=cal)

    def psi_m(m_raw, f):
        m = soft @ (m_raw - hard)
        roll, pitch = math.atan2(-f[1], -f[2]), math.atan2(f[0], math.hypot(f[1], f[2]))
        mhx = m[0] * math.cos(pitch) + m[1] * math.sin(pitch) * math.sin(roll) + m[2] * math.cos(roll) * math.sin(pitch)
        mhy = m[1] * math.cos(roll) - m[2] * math.sin(roll)
        r = math.atan2(-mhy, mhx)
        a, b, c, d, e = swing
        return ahrs.wrap_angle(r + a + b * math.sin(r) + c * math.cos(r) + d * math.sin(2 * r) + e * math.cos(2 * r))

    mag_heading = np.array([psi_m(m, f) for m, f in zip(raw, accel)])
    ref = _python("bplpo-recursive", t, gyro + bias, accel, mag_heading, np.ones(n), bias=bias, aid="mag")
    sig = _signals(t, gyro + bias, accel, np.zeros(n), np.ones(n), speed=1.0)  # GPS valid but too slow
    sig = _add_fields(sig, {f"mag[{i + 1}]": raw[:, i] for i in range(3)})
    res = simulate(path, t, sig, ["roll", "pitch", "heading", "aid"])
    got = np.column_stack([res["roll"], res["pitch"], res["heading"]])
    assert np.abs(got - ref.euler).max() < TOL
    assert np.all(res["aid"][1:] == 2)
    # and the estimate follows the truth (the calibrated heading is right)
    assert np.abs(np.vectorize(ahrs.wrap_angle)(got[-50:, 2] - x[-50:, 2])).max() < 0.1


def test_heading_aid_selection_follows_paper_eq9_like_the_python_driver(build):
    """GPS while its fixes are recent (within aid_timeout), the magnetometer after the GPS lapses (here: the
    speed drops below min_gps_speed), both through the FMU's own selection, against the Python driver
    fed with the GPS course and the magnetometer heading on its two ports."""
    from fusionkit.estimators.bplpo import BPLPOEstimator
    from fusionkit.node import NodeContext
    from fusionkit.records import ACCEL, GYRO, HEADING, Chunk

    n = 400
    t, gyro, accel, heading, valid, x = trajectory(n, seed=12)
    field_ned = np.array([20.0, 0.0, 45.0])
    mag = np.array([ahrs_rotation(a).T @ field_ned for a in x])
    speed = np.where(t < 3.0, 10.0, 0.5)  # GPS usable for 3 s, then too slow (min_gps_speed = 2)
    gps_ok = (valid > 0.5) & (speed >= 2.0)
    assert valid[0] == 1.0  # a GPS fix at the start time, which starts the GPS timeout in both

    def psi(m, f):
        roll, pitch = math.atan2(-f[1], -f[2]), math.atan2(f[0], math.hypot(f[1], f[2]))
        mhx = m[0] * math.cos(pitch) + m[1] * math.sin(pitch) * math.sin(roll) + m[2] * math.cos(roll) * math.sin(pitch)
        mhy = m[1] * math.cos(roll) - m[2] * math.sin(roll)
        return ahrs.wrap_angle(math.atan2(-mhy, mhx))

    est = BPLPOEstimator(
        euler_arrays.full_params("bplpo", {"initial": "given", "initial_attitude": X0}), NodeContext("ref")
    )
    ones = np.ones(n)
    out = est.process(
        {
            "gyro": Chunk(GYRO, t, gyro),
            "accel": Chunk(ACCEL, t, accel),
            "gps_heading": Chunk(HEADING, t, np.column_stack([heading, gps_ok.astype(float), ones])),
            "mag_heading": Chunk(
                HEADING, t, np.column_stack([[psi(m, f) for m, f in zip(mag, accel)], ones, 2 * ones])
            ),
        },
        t[-1] + 1.0,
    )
    ref_x, ref_aid = out["attitude"].values[:, :3], out["innovation"].values[:, 5]
    sig = _signals(t, gyro, accel, heading, valid)
    sig["gps_speed"] = speed
    sig = _add_fields(sig, {f"mag[{i + 1}]": mag[:, i] for i in range(3)})
    res = simulate(build("bplpo-recursive", 3), t, sig, ["roll", "pitch", "heading", "aid"])
    np.testing.assert_array_equal(res["aid"], ref_aid)
    assert set(np.unique(ref_aid)) == {0.0, 1.0, 2.0}  # all three cases happened
    assert np.abs(np.column_stack([res["roll"], res["pitch"], res["heading"]]) - ref_x).max() < TOL


def test_external_heading_aid_is_the_nodes_magnetometer_port(build):
    """The FMU's heading_aid input (when heading_aid_valid) is the sample of the node's mag_heading port:
    the same driver (fk_drive) then gives the same aid codes and attitude as the Python node."""
    from fusionkit.estimators.bplpo import BPLPOEstimator
    from fusionkit.node import NodeContext
    from fusionkit.records import ACCEL, GYRO, HEADING, Chunk

    n = 300
    t, gyro, accel, heading, _, x = trajectory(n, seed=21)
    aid_valid = (np.arange(n) % 5 == 0).astype(float)
    est = BPLPOEstimator(
        euler_arrays.full_params("bplpo", {"initial": "given", "initial_attitude": X0}), NodeContext("ref")
    )
    out = est.process(
        {
            "gyro": Chunk(GYRO, t, gyro),
            "accel": Chunk(ACCEL, t, accel),
            "mag_heading": Chunk(HEADING, t, np.column_stack([heading, aid_valid, 2 * np.ones(n)])),
        },
        t[-1] + 1.0,
    )
    ref_x, ref_aid = out["attitude"].values[:, :3], out["innovation"].values[:, 5]
    sig = _signals(t, gyro, accel, heading, np.zeros(n))  # no GPS; the magnetometer inputs stay zero
    sig = _add_fields(sig, {"heading_aid": heading, "heading_aid_valid": aid_valid > 0.5})
    res = simulate(build("bplpo-recursive", 2), t, sig, ["roll", "pitch", "heading", "aid"])
    np.testing.assert_array_equal(res["aid"], ref_aid)
    assert (ref_aid == 2.0).sum() >= n // 5 - 2
    assert np.abs(np.column_stack([res["roll"], res["pitch"], res["heading"]]) - ref_x).max() < TOL


def ahrs_rotation(x):
    from fusionkit.math.rotations import euler_to_matrix

    return euler_to_matrix(x[0], x[1], x[2])


def _add_fields(sig, columns):
    dtype = sig.dtype.descr + [(k, float) for k in columns]
    out = np.zeros(sig.shape, dtype=dtype)
    for k in sig.dtype.names:
        out[k] = sig[k]
    for k, v in columns.items():
        out[k] = v
    return out


# ----------------------------------------------------------------------------------------------
# instances, checkpoints, misuse (through fmpy's low-level classes)
# ----------------------------------------------------------------------------------------------


class Driver:
    """A thin co-simulation master for one instance."""

    def __init__(self, path: Path, fmi: int, name: str, unzipdir: str):
        self.md = read_model_description(str(path))
        self.fmi = fmi
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        cls = FMU2Slave if fmi == 2 else FMU3Slave
        self.fmu = cls(
            guid=self.md.guid,
            unzipDirectory=unzipdir,
            modelIdentifier=self.md.coSimulation.modelIdentifier,
            instanceName=name,
        )
        self.fmu.instantiate()
        self.t = 0.0

    def init(self, start_values=None):
        if self.fmi == 2:
            self.fmu.setupExperiment(startTime=0.0)
            self.fmu.enterInitializationMode()
        else:
            self.fmu.enterInitializationMode(startTime=0.0)
        for k, v in (start_values or {}).items():
            self.set_real([k], [v])
        self.fmu.exitInitializationMode()

    def set_real(self, names, values):
        vrs = [self.vr[n] for n in names]
        (self.fmu.setReal if self.fmi == 2 else self.fmu.setFloat64)(vrs, list(values))

    def get_real(self, names):
        vrs = [self.vr[n] for n in names]
        return (self.fmu.getReal if self.fmi == 2 else self.fmu.getFloat64)(vrs)

    def step(self, gyro, accel):
        self.set_real(
            [f"gyro[{i + 1}]" for i in range(3)] + [f"accel[{i + 1}]" for i in range(3)], list(gyro) + list(accel)
        )
        self.fmu.doStep(currentCommunicationPoint=self.t, communicationStepSize=DT)
        self.t += DT
        return self.get_real(["roll", "pitch", "heading"])

    def close(self):
        self.fmu.terminate()
        self.fmu.freeInstance()


@pytest.fixture
def unzipped(build, tmp_path):
    def get(case, fmi):
        return extract(str(build(case, fmi)), unzipdir=str(tmp_path / f"{case}-{fmi}"))

    return get


@pytest.mark.parametrize("fmi", [2, 3])
def test_two_instances_in_one_process_are_independent(build, unzipped, fmi):
    t, gyro, accel, *_ = trajectory(120, seed=8)
    d = unzipped("bplpo-recursive", fmi)
    path = build("bplpo-recursive", fmi)
    a, b = Driver(path, fmi, "a", d), Driver(path, fmi, "b", d)
    a.init()
    b.init({"initial_attitude[1]": 0.4, "initial_attitude[3]": -1.0})
    ra, rb = [], []
    for k in range(1, len(t)):  # interleaved, b gets different inputs
        ra.append(a.step(gyro[k], accel[k]))
        rb.append(b.step(-gyro[k], accel[k]))
    a.close()
    b.close()
    alone = Driver(path, fmi, "alone", d)
    alone.init()
    ref = [alone.step(gyro[k], accel[k]) for k in range(1, len(t))]
    alone.close()
    np.testing.assert_array_equal(np.array(ra), np.array(ref))
    assert np.abs(np.array(rb) - np.array(ref)).max() > 0.1


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("case", ["bplpo-recursive", "bplpo-sliding", "ekf"])
def test_checkpoint_restored_mid_run_continues_exactly(build, unzipped, case, fmi):
    t, gyro, accel, *_ = trajectory(160, seed=9)
    dr = Driver(build(case, fmi), fmi, "c", unzipped(case, fmi))
    dr.init()
    start_run = np.array([dr.step(gyro[k], accel[k]) for k in range(1, 80)])
    f = dr.fmu
    state = f.getFMUstate() if fmi == 2 else f.getFMUState()
    blob = f.serializeFMUstate(state) if fmi == 2 else f.serializeFMUState(state)
    t_mid = dr.t
    unbroken = np.array([dr.step(gyro[k], accel[k]) for k in range(80, 160)])
    # restore the checkpoint, and separately its serialized copy
    (f.setFMUstate if fmi == 2 else f.setFMUState)(state)
    dr.t = t_mid
    again = np.array([dr.step(gyro[k], accel[k]) for k in range(80, 160)])
    np.testing.assert_array_equal(again, unbroken)
    state2 = f.deSerializeFMUstate(blob) if fmi == 2 else f.deserializeFMUState(blob)
    (f.setFMUstate if fmi == 2 else f.setFMUState)(state2)
    dr.t = t_mid
    np.testing.assert_array_equal(np.array([dr.step(gyro[k], accel[k]) for k in range(80, 160)]), unbroken)
    (f.freeFMUstate if fmi == 2 else f.freeFMUState)(state)
    (f.freeFMUstate if fmi == 2 else f.freeFMUState)(state2)
    # reset returns to the start values: the same run again
    f.reset()
    dr.t = 0.0
    dr.init()
    np.testing.assert_array_equal(np.array([dr.step(gyro[k], accel[k]) for k in range(1, 80)]), start_run)
    dr.close()


@pytest.mark.parametrize("fmi", [2, 3])
def test_misuse_returns_an_error_and_the_process_lives(build, unzipped, fmi, capsys):
    from fmpy.fmi1 import FMICallException

    path = build("ekf", fmi)
    dr = Driver.__new__(Driver)
    dr.md = read_model_description(str(path))
    dr.fmi = fmi
    dr.vr = {v.name: v.valueReference for v in dr.md.modelVariables}
    cls = FMU2Slave if fmi == 2 else FMU3Slave
    dr.fmu = cls(
        guid=dr.md.guid,
        unzipDirectory=unzipped("ekf", fmi),
        modelIdentifier=dr.md.coSimulation.modelIdentifier,
        instanceName="misuse",
    )
    if fmi == 2:
        dr.fmu.instantiate(callbacks=None)
    else:
        dr.fmu.instantiate()
    dr.t = 0.0
    f = dr.fmu

    def refused(call):
        with pytest.raises(FMICallException) as exc:
            call()
        assert exc.value.status >= 3  # fmi2Error / fmi3Error

    refused(lambda: f.doStep(currentCommunicationPoint=0.0, communicationStepSize=DT))  # before initialization
    refused(lambda: dr.set_real(["roll"], [1.0]))  # an output
    refused(lambda: (f.setReal if fmi == 2 else f.setFloat64)([99999], [1.0]))  # no such value reference
    refused(lambda: dr.set_real(["gyro[1]"], [math.nan]))  # NaN input
    refused(lambda: dr.set_real(["q[1]"], [-1.0]))  # out of range
    dr.init()
    refused(lambda: (f.getReal if fmi == 2 else f.getFloat64)([424242]))
    refused(lambda: dr.set_real(["sigma0[1]"], [0.5]))  # fixed, in step mode
    refused(lambda: dr.set_real(["accel[3]"], [math.inf]))
    refused(lambda: f.doStep(currentCommunicationPoint=5.0, communicationStepSize=DT))  # wrong time
    refused(lambda: f.doStep(currentCommunicationPoint=0.0, communicationStepSize=-DT))  # bad step
    refused(lambda: f.exitInitializationMode())  # wrong sequence
    # the instance is still usable and the refused values did not stick
    assert dr.get_real(["gyro[1]"]) == [0.0]
    assert dr.step([0.0, 0.0, 0.1], [0.0, 0.0, -9.80665]) == pytest.approx(X0)  # the start's samples went in
    out = dr.step([0.0, 0.0, 0.1], [0.0, 0.0, -9.80665])  # the sample of t = DT, integrated over DT
    assert np.isfinite(out).all() and abs(out[2] - (X0[2] + 0.1 * DT)) < 1e-3
    dr.set_real(["q[1]"], [2e-3])  # a tunable parameter in step mode is fine
    dr.close()
    # every refusal was logged with its reason (fmpy's default logger prints them)
    log = capsys.readouterr().out
    for reason in (
        "DoStep is not allowed in state Instantiated",
        "roll is an output and cannot be set",
        "99999 is not the value reference",
        "nan (not finite) of gyro[1] is refused",
        "q[1] must be finite and >= 0",
        "fixed parameter) cannot be set in state StepMode",
        "differs from the FMU's time",
        "communicationStepSize must be finite and > 0",
        "ExitInitializationMode is not allowed in state StepMode",
    ):
        assert reason in log, reason


# ----------------------------------------------------------------------------------------------
# the C host: per-step time
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", list(CASES))
def test_c_host_times_do_step(build, tmp_path, case):
    cc = find_compiler()
    if cc is None:
        pytest.skip("no C compiler")
    host = tmp_path / "host"
    subprocess.run([cc, "-std=c99", "-O2", "-o", str(host), str(HERE / "host.c"), "-ldl", "-lm"], check=True)
    path = build(case, 2)
    d = extract(str(path), unzipdir=str(tmp_path / "u"))
    mdesc = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in mdesc.modelVariables}
    lib = Path(d) / "binaries" / "linux64" / f"{mdesc.coSimulation.modelIdentifier}.so"
    names = [f"gyro[{i}]" for i in (1, 2, 3)] + [f"accel[{i}]" for i in (1, 2, 3)] + ["roll", "pitch", "heading"]
    res = subprocess.run(
        [str(host), str(lib), mdesc.guid, "20000", *[str(vr[n]) for n in names]],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    m = re.search(r"us_per_step=([0-9.]+)", res.stdout)
    assert m, res.stdout
    roll, pitch, heading = map(float, re.search(r"final=([-0-9.e]+),([-0-9.e]+),([-0-9.e]+)", res.stdout).groups())
    # the host turns at 0.1 rad/s about body z, level, for 20000 steps of 0.02 s: heading + 40 rad, wrapped
    assert abs(ahrs.wrap_angle(heading - (X0[2] + 40.0))) < 0.05 and abs(roll) < 0.05 and abs(pitch) < 0.05
    print(f"\n{case}: {res.stdout.strip()} fmu_bytes={path.stat().st_size}")


# ----------------------------------------------------------------------------------------------
# what an importer meets: the stop time, long steps, NaN on aids between fixes
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmi", [2, 3])
def test_default_experiment_stops_where_the_export_says(tmp_path, fmi):
    path = export_fmu(
        "ekf", {"initial": "given"}, None, fmi, tmp_path / "e.fmu", validate=False, step_size=0.05, stop_time=12.5
    )
    exp = read_model_description(str(path)).defaultExperiment
    assert float(exp.stopTime) == 12.5 and float(exp.stepSize) == 0.05
    res = fmpy.simulate_fmu(str(path), output=["heading"])  # the importer's defaults: the default experiment
    assert res["time"][-1] == pytest.approx(12.5)
    with pytest.raises(ExportError, match="stop_time must be a finite time > 0 s"):
        export_fmu("ekf", {}, None, fmi, tmp_path / "x.fmu", stop_time=-1.0)


def _raw_do_step(dr, t, h):
    """The FMU's own doStep status (fmpy's doStep hides a warning)."""
    from ctypes import byref

    f = dr.fmu
    if dr.fmi == 2:
        return f.fmi2DoStep(f.component, t, h, 1)
    from fmpy.fmi3 import fmi3Boolean, fmi3Float64

    flags, last = [fmi3Boolean() for _ in range(3)], fmi3Float64()
    return f.fmi3DoStep(f.component, t, h, fmi3Boolean(True), *map(byref, flags), byref(last))


@pytest.mark.parametrize("fmi", [2, 3])
def test_a_step_longer_than_max_dt_warns_and_integrates_max_dt(build, unzipped, fmi, capsys):
    dr = Driver(build("ekf", fmi), fmi, "long", unzipped("ekf", fmi))
    dr.init()
    rate = [0.0, 0.0, 0.1]
    dr.set_real([f"gyro[{i + 1}]" for i in range(3)], rate)
    assert _raw_do_step(dr, 0.0, DT) == 0
    assert _raw_do_step(dr, DT, 100.0) == 1  # fmi2Warning / fmi3Warning
    assert _raw_do_step(dr, DT + 100.0, DT) == 0  # takes the samples of DT + 100 s, 100 s after the last
    (heading,) = dr.get_real(["heading"])
    # the sample of DT moved the heading by 0.1 rad/s * DT, the one of DT + 100 s by 0.1 rad/s * max_dt
    max_dt = euler_arrays.full_params("ekf", {})["max_dt"]
    assert heading == pytest.approx(X0[2] + 0.1 * (DT + max_dt), abs=1e-3)
    assert max_dt < 1.0
    log = capsys.readouterr().out
    assert "communicationStepSize 100 s is longer than max_dt" in log and "over max_dt only" in log
    dr.close()


@pytest.mark.parametrize("fmi", [2, 3])
def test_nan_on_an_aid_whose_valid_flag_is_false_is_accepted(build, unzipped, fmi, capsys):
    """Between GPS fixes an importer passes NaN course and speed (and NaN heading_aid, magnetometer): the
    run equals the one with finite placeholders there; a NaN with its valid flag true is refused."""
    from fmpy.fmi1 import FMICallException

    t, gyro, accel, heading, valid, _ = trajectory(120, seed=31)
    d = unzipped("bplpo-recursive", fmi)
    path = build("bplpo-recursive", fmi)
    runs = []
    for gap in (0.0, math.nan):
        dr = Driver(path, fmi, f"nan{gap}", d)
        dr.init()
        out = []
        for k in range(1, len(t)):
            fix = valid[k] > 0.5
            dr.set_real(
                ["gps_course", "gps_speed", "heading_aid"] + [f"mag[{i + 1}]" for i in range(3)],
                [heading[k] if fix else gap, 10.0 if fix else gap] + [gap] * 4,
            )
            dr.fmu.setBoolean([dr.vr["gps_valid"]], [bool(fix)])
            out.append(dr.step(gyro[k], accel[k]))
        runs.append(np.array(out))
        if math.isnan(gap):
            dr.fmu.setBoolean([dr.vr["gps_valid"]], [True])
            with pytest.raises(FMICallException):
                dr.fmu.doStep(currentCommunicationPoint=dr.t, communicationStepSize=DT)
            assert "gps_valid is true but gps_course = nan" in capsys.readouterr().out
            dr.set_real(["gps_course", "gps_speed"], [0.3, 10.0])
            dr.fmu.setBoolean([dr.vr["heading_aid_valid"]], [True])
            with pytest.raises(FMICallException):
                dr.fmu.doStep(currentCommunicationPoint=dr.t, communicationStepSize=DT)
            assert "heading_aid_valid is true but heading_aid = nan" in capsys.readouterr().out
            dr.set_real(["heading_aid"], [0.3])
            dr.step(gyro[0], accel[0])  # the instance lives on
            with pytest.raises(FMICallException):
                dr.set_real(["gyro[1]"], [math.nan])  # the IMU inputs stay finite
        dr.close()
    assert np.isfinite(runs[1]).all()
    np.testing.assert_array_equal(runs[1], runs[0])
    assert valid[1:].sum() >= 2
