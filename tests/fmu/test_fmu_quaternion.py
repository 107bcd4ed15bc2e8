"""The quaternion family's FMUs (mekf, bplpo with model quaternion; FMI 2.0 and 3.0): validation, parity with
the Python node (numpy backend) through fmpy on the BROAD fixture with the natural input file, and loading
and simulating in ecospy (FMI 2 and 3) and libcosimpy (FMI 2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
from fmpy import read_model_description  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from fusionkit.node import NodeContext  # noqa: E402
from fusionkit.plugins import Registry  # noqa: E402
from fusionkit.records import ACCEL, GYRO, MAG, Chunk  # noqa: E402

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "broad" / "02_undisturbed_slow_rotation_B_cut.hdf5"
TOL = 1e-9
OUT = ("roll", "pitch", "heading", "qw", "qx", "qy", "qz")
CASES = {"mekf": {}, "bplpo_quaternion": {"gain_refresh_steps": 4}}
CAL = {
    "gyro_bias": [0.002, -0.001, 0.0005],
    "hard_iron": [1.0, -2.0, 0.5],
    "soft_iron": [[1.02, 0.01, 0.0], [0.01, 0.98, 0.0], [0.0, 0.0, 1.01]],
}


def recording(n=None):
    cls = Registry.load().get("broad").cls
    src = cls({p.name: p.default for p in cls.params} | {"path": str(FIXTURE)}, NodeContext("broad"))
    s = src.read(np.inf)
    n = n or len(s["gyro"])
    gyro, accel, mag = s["gyro"].values[:n], s["accel"].values[:n], s["mag"].values[:n]
    dt = 0.0035
    return np.arange(n) * dt, dt, gyro, accel, mag


def python_run(est, t, gyro, accel, mag, mag_valid):
    """The node on what the FMU's calibrations hand it: gyro less the bias, calibrated magnetometer."""
    from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
    from fusionkit.estimators.mekf import Mekf

    cls = Mekf if est == "mekf" else QuaternionBplpo
    p = {q.name: q.default for q in cls.params} | CASES[est] | {"backend": "numpy"}
    node = cls(p, NodeContext(est))
    soft, hard = np.asarray(CAL["soft_iron"]), np.asarray(CAL["hard_iron"])
    m = (soft @ (mag - hard).T).T
    keep = mag_valid > 0.5
    out = node.process(
        {
            "gyro": Chunk(GYRO, t, gyro - np.asarray(CAL["gyro_bias"])),
            "accel": Chunk(ACCEL, t, accel),
            "mag": Chunk(MAG, t[keep], m[keep]),
        },
        t[-1] + 1.0,
    )
    return out


@pytest.fixture(scope="module")
def fmus(fmu_build):
    """The FMU of an estimator, built once per session (tests/conftest.py's fmu_build)."""

    def get(est, fmi):
        return fmu_build(est, CASES[est], CAL, fmi, step_size=0.0035)

    return get


def _signals(t, gyro, accel, mag, mag_valid):
    names = [f"{k}[{i + 1}]" for k in ("gyro", "accel", "mag") for i in range(3)]
    sig = np.zeros(len(t), dtype=[("time", float)] + [(n, float) for n in names] + [("mag_valid", bool)])
    sig["time"] = t
    for k, a in (("gyro", gyro), ("accel", accel), ("mag", mag)):
        for i in range(3):
            sig[f"{k}[{i + 1}]"] = a[:, i]
    sig["mag_valid"] = mag_valid > 0.5
    return sig


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("est", list(CASES))
def test_quaternion_fmu_equals_the_python_node_in_fmpy(fmus, est, fmi):
    t, dt, gyro, accel, mag = recording()
    mag_valid = (np.arange(len(t)) % 3 == 0).astype(float)  # the magnetometer at a third of the IMU rate
    path = fmus(est, fmi)
    assert validate_fmu(str(path)) == []
    ref = python_run(est, t, gyro, accel, mag, mag_valid)
    res = fmpy.simulate_fmu(
        str(path),
        start_time=0.0,
        stop_time=t[-1] + dt,
        step_size=dt,
        output_interval=dt,
        input=_signals(t, gyro, accel, mag, mag_valid),
        output=["estimate_time", *OUT, "bias[1]", "bias[2]", "bias[3]", "rest", "mag_available"],
    )
    rows = res[~np.isnan(res["estimate_time"])]
    rows = rows[np.r_[True, np.diff(rows["estimate_time"]) > 0]]  # each estimate once
    att = ref["attitude"]
    np.testing.assert_array_equal(rows["estimate_time"], att.t)
    got = np.column_stack([rows[k] for k in OUT])
    assert np.abs(got - att.values).max() < TOL
    bias = np.column_stack([rows[f"bias[{i}]"] for i in (1, 2, 3)])
    assert np.abs(bias - ref["bias"].values[:, :3]).max() < 1e-12
    np.testing.assert_array_equal(rows["mag_available"], ref["status"].values[:, 3])
    assert np.ptp(att.values[:, :3], axis=0).max() > 0.05  # the recording really moves the estimate


def _reference(est, n=300):
    """A recording whose start-time sample is the FMU's start values (gyro 0, accel [0, 0, -gravity], no
    magnetometer): co-simulation masters differ in whether inputs set before the first step reach the
    initialisation, and with these samples both ways are the same run, so parity can be exact."""
    t, _, gyro, accel, mag = recording(n)
    gyro, accel = gyro.copy(), accel.copy()
    gyro[0], accel[0] = 0.0, [0.0, 0.0, -9.81]
    mag_valid = np.ones(len(t))
    mag_valid[0] = 0.0
    ref = python_run(est, t, gyro, accel, mag, mag_valid)
    return t, gyro, accel, mag, mag_valid, ref


@pytest.mark.parametrize("fmi", [2, 3])
def test_ecospy_simulates_the_quaternion_fmus_like_the_node(fmus, fmi, ecospy):
    from ecospy import EcosSimulation, EcosSimulationStructure

    for est in CASES:
        t, gyro, accel, mag, mag_valid, ref = _reference(est)
        ss = EcosSimulationStructure()
        ss.add_model("fk", str(fmus(est, fmi)))
        sim = EcosSimulation(structure=ss, step_size=0.0035)
        got = []
        try:
            sim.init()
            for k in range(len(t)):  # the sample of t_k set at t_k, the estimate of t_k read at t_k + dt
                for name, a in (("gyro", gyro), ("accel", accel), ("mag", mag)):
                    for i in range(3):
                        sim.set_real(f"fk::{name}[{i + 1}]", float(a[k, i]))
                sim.set_bool("fk::mag_valid", bool(mag_valid[k]))
                sim.step(1)
                got.append([sim.get_real(f"fk::{k}") for k in ("estimate_time", *OUT)])
            sim.terminate()
        finally:
            sim.free()
            ss.free()
        got = np.array(got)[1:]  # no estimate at the start time (the node's first row is at t_1)
        np.testing.assert_allclose(got[:, 0], ref["attitude"].t, rtol=0, atol=1e-12)  # ecospy sums its steps
        assert np.abs(got[:, 1:] - ref["attitude"].values).max() < TOL


def test_libcosimpy_simulates_the_quaternion_fmi2_fmu_like_the_node(fmus):
    pytest.importorskip("libcosimpy")
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    for est in CASES:
        t, gyro, accel, mag, mag_valid, ref = _reference(est)
        path = fmus(est, 2)
        vr = {v.name: v.valueReference for v in read_model_description(str(path)).modelVariables}
        ex = CosimExecution.from_step_size(step_size=3_500_000)  # libcosim counts nanoseconds
        i = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=str(path), instance_name="fk"))
        man = CosimManipulator.create_override()
        ex.add_manipulator(manipulator=man)
        obs = CosimObserver.create_last_value()
        ex.add_observer(observer=obs)
        ins = [vr[f"{k}[{j + 1}]"] for k in ("gyro", "accel", "mag") for j in range(3)]
        outs = [vr[k] for k in ("estimate_time", *OUT)]
        got = []
        for k in range(len(t)):
            man.slave_real_values(i, ins, [*map(float, gyro[k]), *map(float, accel[k]), *map(float, mag[k])])
            man.slave_boolean_values(i, [vr["mag_valid"]], [bool(mag_valid[k])])
            ex.step(1)
            got.append(obs.last_real_values(i, outs))
        got = np.array(got)[1:]
        np.testing.assert_allclose(got[:, 0], ref["attitude"].t, rtol=0, atol=1e-12)
        assert np.abs(got[:, 1:] - ref["attitude"].values).max() < TOL


@pytest.mark.parametrize("node,fmi", [("mekf", 2), ("bplpo", 3)])
def test_export_fmu_of_a_quaternion_node_reproduces_its_logged_run(tmp_path, node, fmi):
    """`fusionkit export-fmu` of a graph's mekf / bplpo (model quaternion) node, fed in fmpy with the
    recording as the natural input file, gives the attitude of the run's log within 1e-9 rad."""
    from fusionkit.cli import main
    from fusionkit.log import read_streams

    config = tmp_path / "g.yaml"
    config.write_text(f"""name: q
chunk: 1 s
nodes:
  imu:
    plugin: broad
    params: {{path: {FIXTURE}}}
  mekf:
    plugin: mekf
    inputs: {{gyro: imu.gyro, accel: imu.accel, mag: imu.mag}}
  bplpo:
    plugin: bplpo
    inputs: {{gyro: imu.gyro, accel: imu.accel, mag: imu.mag}}
    params: {{model: quaternion, gain_refresh_steps: 2}}
""")
    log = tmp_path / "run.mcap"
    assert main(["run", str(config), "-o", str(log), "-q"]) == 0
    fmu = tmp_path / f"{node}.fmu"
    assert (
        main(
            [
                "export-fmu",
                str(config),
                "--node",
                node,
                "--fmi",
                str(fmi),
                "-o",
                str(fmu),
                "--log",
                str(log),
                "--step-size",
                "0.0035",
            ]
        )
        == 0
    )
    s = read_streams(log, ["/imu/gyro", "/imu/accel", "/imu/mag", f"/{node}/attitude"])
    t = s["/imu/gyro"].t
    assert np.array_equal(s["/imu/accel"].t, t) and np.array_equal(s["/imu/mag"].t, t)
    t0, dt = t[0], 0.0035
    assert np.abs(np.diff(t) - dt).max() < 1e-9  # a uniform recording: the natural input file on fmpy's grid
    sig = _signals(t - t0, s["/imu/gyro"].values, s["/imu/accel"].values, s["/imu/mag"].values, np.ones(len(t)))
    md = read_model_description(str(fmu))
    assert float(md.defaultExperiment.stopTime) == pytest.approx(t[-1] - t0 + dt, abs=1e-9)
    res = fmpy.simulate_fmu(
        str(fmu), input=sig, output_interval=dt, output=["estimate_time", *OUT]
    )  # stops at stopTime
    rows = res[~np.isnan(res["estimate_time"])]
    rows = rows[np.r_[True, np.diff(rows["estimate_time"]) > 0]]
    att = s[f"/{node}/attitude"]
    np.testing.assert_allclose(rows["estimate_time"] + t0, att.t, rtol=0, atol=1e-9)
    assert np.abs(np.column_stack([rows[k] for k in OUT]) - att.values).max() < TOL


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("est", list(CASES))
def test_quaternion_checkpoint_restored_mid_run_continues_exactly(fmus, tmp_path, est, fmi):
    from fmpy import extract
    from fmpy.fmi1 import FMICallException

    from .test_fmu_export import Driver

    _, dt, gyro, accel, mag = recording(160)
    path = fmus(est, fmi)
    dr = Driver(path, fmi, "q", extract(str(path), unzipdir=str(tmp_path / "u")))
    dr.init()

    def run(ks):
        out = []
        for k in ks:
            dr.set_real([f"mag[{i + 1}]" for i in range(3)], list(mag[k]))
            dr.fmu.setBoolean([dr.vr["mag_valid"]], [True])
            dr.set_real(
                [f"gyro[{i + 1}]" for i in range(3)] + [f"accel[{i + 1}]" for i in range(3)],
                list(gyro[k]) + list(accel[k]),
            )
            dr.fmu.doStep(currentCommunicationPoint=dr.t, communicationStepSize=dt)
            dr.t += dt
            out.append(dr.get_real([*OUT, "bias[1]", "heading_sigma"]))
        return np.array(out)

    run(range(80))
    f = dr.fmu
    state = f.getFMUstate() if fmi == 2 else f.getFMUState()
    blob = f.serializeFMUstate(state) if fmi == 2 else f.serializeFMUState(state)
    t_mid = dr.t
    unbroken = run(range(80, 160))
    assert np.isfinite(unbroken).all()
    (f.setFMUstate if fmi == 2 else f.setFMUState)(state)
    dr.t = t_mid
    np.testing.assert_array_equal(run(range(80, 160)), unbroken)
    state2 = f.deSerializeFMUstate(blob) if fmi == 2 else f.deserializeFMUState(blob)
    (f.setFMUstate if fmi == 2 else f.setFMUState)(state2)
    dr.t = t_mid
    np.testing.assert_array_equal(run(range(80, 160)), unbroken)
    assert bytes(blob[:4]) == b"5SKF"  # the marker of this state layout, "FKS5" as a little-endian unsigned
    with pytest.raises(FMICallException):  # a state of an older build (fields shifted) is refused
        f.deSerializeFMUstate(b"4SKF" + bytes(blob[4:])) if fmi == 2 else f.deserializeFMUState(
            b"4SKF" + bytes(blob[4:])
        )
    with pytest.raises(FMICallException):  # state-checked: a fixed parameter in step mode
        dr.set_real(["gyro_noise"], [0.02])
    with pytest.raises(FMICallException):  # a NaN field while mag_valid is true
        dr.set_real([f"mag[{i + 1}]" for i in range(3)], [np.nan] * 3)
        dr.fmu.doStep(currentCommunicationPoint=dr.t, communicationStepSize=dt)
    dr.close()


@pytest.mark.parametrize("fmi", [2, 3])
@pytest.mark.parametrize("est", list(CASES))
def test_a_step_longer_than_max_dt_warns_and_integrates_it_as_the_node(fmus, tmp_path, est, fmi, capsys):
    """A 2 s gap in the recording (longer than max_dt = 0.5 s): the doStep that spans it returns fmi2Warning /
    fmi3Warning and logs why; the next samples are integrated over the whole gap, as the node integrates
    them, so the outputs stay the node's within 1e-9 rad (the quaternion node has no gap rule to follow)."""
    from fmpy import extract

    from fusionkit.fmu.variables import QUATERNION_MAX_DT

    from .test_fmu_export import Driver, _raw_do_step

    t, gyro, accel, mag, mag_valid, _ = _reference(est, n=120)
    gap = 2.0
    assert gap > QUATERNION_MAX_DT
    t = np.where(np.arange(len(t)) >= 60, t + gap, t)
    ref = python_run(est, t, gyro, accel, mag, mag_valid)
    path = fmus(est, fmi)
    dr = Driver(path, fmi, "gap", extract(str(path), unzipdir=str(tmp_path / "u")))
    dr.init()
    steps = np.append(np.diff(t), t[1] - t[0])
    status, got = [], []
    for k in range(len(t)):
        dr.set_real(
            [f"{n}[{i + 1}]" for n in ("gyro", "accel", "mag") for i in range(3)],
            [*gyro[k], *accel[k], *mag[k]],
        )
        dr.fmu.setBoolean([dr.vr["mag_valid"]], [bool(mag_valid[k])])
        status.append(_raw_do_step(dr, float(t[k]), float(steps[k])))
        got.append(dr.get_real(["estimate_time", *OUT]))
    dr.close()
    assert [k for k, s in enumerate(status) if s != 0] == [59] and status[59] == 1  # fmi2Warning / fmi3Warning
    log = capsys.readouterr().out
    assert f"communicationStepSize {steps[59]:g} s is longer than max_dt = 0.5 s" in log
    assert "over the whole step, as the node does" in log
    got = np.array(got)[1:]  # no estimate at the start time (the node's first row is at t_1)
    np.testing.assert_array_equal(got[:, 0], ref["attitude"].t)
    assert np.abs(got[:, 1:] - ref["attitude"].values).max() < TOL
