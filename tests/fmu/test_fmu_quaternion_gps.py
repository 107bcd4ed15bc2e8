"""The GPS-aided quaternion FMUs: a graph's `mekf` / `bplpo` (model quaternion) node with the gps and
mag_heading ports, exported by `fusionkit export-fmu --log`, reproduces the run's log in fmpy with the
natural input file (each record at its own time stamp, NaN between records), on a simulated drive without
standstill (sim_vehicle preset moving_start, with a GPS outage and invalid magnetometer headings); it
carries the node's GPS parameters; ecospy (FMI 2 and 3) and libcosimpy (FMI 2) simulate it like the node;
the KITTI fixture (irregular OXTS stamps, a standstill) runs with variable communication steps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
from fmpy import extract, read_model_description  # noqa: E402
from fmpy.fmi1 import FMICallException  # noqa: E402

from fusionkit.cli import main  # noqa: E402
from fusionkit.estimators._quaternion_common import STATUS  # noqa: E402
from fusionkit.log import read_streams  # noqa: E402
from fusionkit.node import NodeContext  # noqa: E402
from fusionkit.records import ACCEL, GPS, GYRO, HEADING, Chunk  # noqa: E402

from .test_fmu_export import Driver  # noqa: E402

pytestmark = pytest.mark.slow  # each export compiles the C core (about 10 s on a shared machine)

TOL = 1e-9
OUT = ("roll", "pitch", "heading", "qw", "qx", "qy", "qz")
GPS_INPUTS = ("gps_course", "gps_speed", "gps_vn", "gps_ve", "gps_vd")
DT = 0.02
KITTI = Path(__file__).resolve().parents[1] / "fixtures" / "kitti" / "2011_10_03_drive_0027_cut"
# Non-default GPS params, to see them carried into the FMU. The timeouts lie between the 50 Hz sample
# times: a timeout on the grid makes `t - t_used <= timeout` a tie, which an importer's own time grid
# (fmpy's n * h, not the source's k / rate) may break either way by one ulp.
GPS_PARAMS = {
    "gps_min_speed": 2.5,
    "gps_velocity_noise": 0.12,
    "gps_course_noise": 0.02,
    "gps_timeout": 2.51,
    "mag_timeout": 1.01,
    "gps_velocity_correlation_time": 3.0,
}
NODE_PARAMS = {  # the graph's nodes' params, which the FMU must carry (and the node runs below use)
    "mekf_gps": {"gyro_bias_sigma0": float(np.deg2rad(3.0)), "gyro_noise": 0.003, "accel_noise": 1.0, **GPS_PARAMS},
    "bplpo_q_gps": {
        "gain_refresh_steps": 3,
        "gyro_bias_sigma0": float(np.deg2rad(3.0)),
        "gyro_noise": 0.003,
        **GPS_PARAMS,
    },
}
GRAPH = """name: drive
chunk: 1 s
nodes:
  sim:
    plugin: sim_vehicle
    params: {{preset: moving_start, seed: 3, duration: 40, gps_outages: [20, 26]}}
  head:
    plugin: tilt_heading
    inputs: {{mag: sim.mag, accel: sim.accel}}
  mekf_gps:
    plugin: mekf
    inputs: {{gyro: sim.gyro, accel: sim.accel, gps: sim.gps, mag_heading: head.heading}}
    params: {{{mekf_gps}}}
  bplpo_q_gps:
    plugin: bplpo
    inputs: {{gyro: sim.gyro, accel: sim.accel, gps: sim.gps}}
    params: {{model: quaternion, {bplpo_q_gps}}}
"""


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """The graph, its run's log and the exported FMUs (built once per (node, fmi))."""
    root = tmp_path_factory.mktemp("drive")
    config = root / "drive.yaml"
    config.write_text(
        GRAPH.format(**{node: ", ".join(f"{k}: {v!r}" for k, v in p.items()) for node, p in NODE_PARAMS.items()})
    )
    log = root / "run.mcap"
    assert main(["run", str(config), "-o", str(log), "-q"]) == 0
    cache: dict = {}

    def fmu(node, fmi):
        if (node, fmi) not in cache:
            path = root / f"{node}-{fmi}.fmu"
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
                        str(path),
                        "--log",
                        str(log),
                        "--step-size",
                        str(DT),
                    ]
                )
                == 0
            )
            cache[node, fmi] = path
        return cache[node, fmi]

    return config, log, fmu


def _streams(log, node):
    names = [
        "/sim/gyro",
        "/sim/accel",
        "/sim/gps",
        "/head/heading",
        f"/{node}/attitude",
        f"/{node}/bias",
        f"/{node}/status",
    ]
    return read_streams(log, names)


def input_file(t, gyro, accel, gps=None, heading=None):
    """fmpy's input signals on the sample times t: gyro and accel at every row; a gps record (valid ones
    only) and a heading record on the row of its stamp, NaN (flags false) between."""
    names = [f"{k}[{i + 1}]" for k in ("gyro", "accel") for i in range(3)] + [*GPS_INPUTS, "mag_heading"]
    sig = np.zeros(
        len(t),
        dtype=[("time", float)] + [(n, float) for n in names] + [("gps_valid", bool), ("mag_heading_valid", bool)],
    )
    sig["time"] = t
    for k, a in (("gyro", gyro), ("accel", accel)):
        for i in range(3):
            sig[f"{k}[{i + 1}]"] = a[:, i]
    for n in (*GPS_INPUTS, "mag_heading"):
        sig[n] = np.nan
    if gps is not None:
        rows = _rows_of(t, gps[0])
        ok = gps[1][:, 5] > 0.5
        for j, n in enumerate(GPS_INPUTS):
            sig[n][rows[ok]] = gps[1][ok, j]
        sig["gps_valid"][rows[ok]] = True
    if heading is not None:
        rows = _rows_of(t, heading[0])
        sig["mag_heading"][rows] = heading[1][:, 0]
        sig["mag_heading_valid"][rows] = heading[1][:, 1] > 0.5
    return sig


def _rows_of(t, stamps):
    rows = np.searchsorted(t, stamps - 1e-9)
    assert np.abs(t[rows] - stamps).max() < 1e-9, "every record lies on the IMU's sample times"
    return rows


def _fmpy_rows(path, sig, outputs):
    res = fmpy.simulate_fmu(str(path), input=sig, output_interval=DT, output=["estimate_time", *outputs])
    rows = res[~np.isnan(res["estimate_time"])]
    return rows[np.r_[True, np.diff(rows["estimate_time"]) > 0]]  # each estimate once


@pytest.mark.parametrize("node,fmi", [("mekf_gps", 2), ("bplpo_q_gps", 3)])
def test_gps_aided_fmu_from_the_graph_reproduces_the_logged_run_in_fmpy(drive, node, fmi):
    config, log, fmu = drive
    path = fmu(node, fmi)
    md = read_model_description(str(path))
    starts = {v.name: v.start for v in md.modelVariables}
    for k, v in NODE_PARAMS[node].items():  # the node's params, its GPS ones among them, carried
        assert float(starts[k]) == v, k
    assert starts["use_mag_heading"] == ("true" if node == "mekf_gps" else "false")
    assert starts["use_magnetometer"] == "false"
    s = _streams(log, node)
    t = s["/sim/gyro"].t
    assert np.array_equal(s["/sim/accel"].t, t) and np.abs(np.diff(t) - DT).max() < 1e-9
    gps = s["/sim/gps"]
    assert np.isnan(gps.values).any(), "the outage's NaN records reach the node"
    heading = s["/head/heading"] if node == "mekf_gps" else None
    if heading is not None:
        assert (heading.values[:, 1] < 0.5).sum() > 20, "invalid heading records (accelerating) reach the node"
    sig = input_file(
        t - t[0],
        s["/sim/gyro"].values,
        s["/sim/accel"].values,
        (gps.t - t[0], gps.values),
        None if heading is None else (heading.t - t[0], heading.values),
    )
    assert float(md.defaultExperiment.stopTime) == pytest.approx(t[-1] - t[0] + DT, abs=1e-9)
    status_names = [v.name for v in md.modelVariables if v.causality == "output"][13:-1]
    assert status_names == list(STATUS.columns)  # the status outputs are the record's columns, in order
    rows = _fmpy_rows(path, sig, [*OUT, "bias[1]", "bias[2]", "bias[3]", *status_names])
    att, bias, status = s[f"/{node}/attitude"], s[f"/{node}/bias"], s[f"/{node}/status"]
    np.testing.assert_allclose(rows["estimate_time"] + t[0], att.t, rtol=0, atol=1e-9)
    assert np.abs(np.column_stack([rows[k] for k in OUT]) - att.values).max() < TOL
    assert np.abs(np.column_stack([rows[f"bias[{i}]"] for i in (1, 2, 3)]) - bias.values[:, :3]).max() < 1e-12
    for k, name in enumerate(status_names):  # flags identical, the rest within the attitude's tolerance
        if name in ("rest", "accel_gated", "mag_available", "course_available"):
            np.testing.assert_array_equal(rows[name], status.values[:, k], err_msg=name)
        else:
            np.testing.assert_allclose(rows[name], status.values[:, k], rtol=0, atol=TOL, err_msg=name)
    course = status.values[:, 4]
    assert course.min() == 0 and course.mean() > 0.8  # the course aids, and lapses in the outage
    assert (status.values[:, 3].max() == 1) == (node == "mekf_gps")
    assert np.ptp(np.unwrap(att.values[:, 2])) > 1.0  # the drive turns


def _node_run(est, t, gyro, accel, gps, heading):
    """The node itself (numpy reference) on the given records."""
    from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
    from fusionkit.estimators.mekf import Mekf

    cls = Mekf if est == "mekf_gps" else QuaternionBplpo
    node = cls({q.name: q.default for q in cls.params} | NODE_PARAMS[est] | {"backend": "numpy"}, NodeContext(est))
    inputs = {"gyro": Chunk(GYRO, t, gyro), "accel": Chunk(ACCEL, t, accel), "gps": Chunk(GPS, *gps)}
    if heading is not None:
        inputs["mag_heading"] = Chunk(HEADING, *heading)
    return node.process(inputs, t[-1] + 1.0)["attitude"]


def _master_case(log, node, n=600):
    """The first n samples of the drive, the start-time sample made the FMU's start values (gyro 0, accel
    [0, 0, -9.81], no gps or heading record): co-simulation masters differ in whether inputs set before the
    first step reach the initialisation, and with these both ways are the same run. The node's run on them."""
    s = _streams(log, node)
    t = s["/sim/gyro"].t[:n] - s["/sim/gyro"].t[0]
    gyro, accel = s["/sim/gyro"].values[:n].copy(), s["/sim/accel"].values[:n].copy()
    gyro[0], accel[0] = 0.0, [0.0, 0.0, -9.81]
    g, h = s["/sim/gps"], s["/head/heading"]
    gk = (g.t - s["/sim/gyro"].t[0] > 1e-9) & (g.t - s["/sim/gyro"].t[0] <= t[-1] + 1e-9)
    hk = (h.t - s["/sim/gyro"].t[0] > 1e-9) & (h.t - s["/sim/gyro"].t[0] <= t[-1] + 1e-9)
    gps = (g.t[gk] - s["/sim/gyro"].t[0], g.values[gk])
    heading = (h.t[hk] - s["/sim/gyro"].t[0], h.values[hk]) if node == "mekf_gps" else None
    sig = input_file(t, gyro, accel, gps, heading)
    return sig, _node_run(node, t, gyro, accel, gps, heading)


_SIG_REALS = (*(f"{k}[{i + 1}]" for k in ("gyro", "accel") for i in range(3)), *GPS_INPUTS, "mag_heading")
_SIG_BOOLS = ("gps_valid", "mag_heading_valid")


@pytest.mark.parametrize("node,fmi", [("mekf_gps", 2), ("bplpo_q_gps", 3)])
def test_ecospy_simulates_the_gps_aided_fmus_like_the_node(drive, node, fmi, ecospy):
    from ecospy import EcosSimulation, EcosSimulationStructure

    _, log, fmu = drive
    sig, ref = _master_case(log, node)
    ss = EcosSimulationStructure()
    ss.add_model("fk", str(fmu(node, fmi)))
    sim = EcosSimulation(structure=ss, step_size=DT)
    got = []
    try:
        sim.init()
        for row in sig:  # the sample of t_k set at t_k, the estimate of t_k read at t_k + dt
            for name in _SIG_REALS:
                sim.set_real(f"fk::{name}", float(row[name]))
            for name in _SIG_BOOLS:
                sim.set_bool(f"fk::{name}", bool(row[name]))
            sim.step(1)
            got.append([sim.get_real(f"fk::{k}") for k in ("estimate_time", *OUT)])
        sim.terminate()
    finally:
        sim.free()
        ss.free()
    got = np.array(got)[1:]  # no estimate at the start time (the node's first row is at t_1)
    np.testing.assert_allclose(got[:, 0], ref.t, rtol=0, atol=1e-9)
    assert np.abs(got[:, 1:] - ref.values).max() < TOL


def test_libcosimpy_simulates_the_gps_aided_fmi2_fmu_like_the_node(drive):
    pytest.importorskip("libcosimpy")
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimManipulator import CosimManipulator
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    log_output_level(CosimLogLevel.ERROR)
    _, log, fmu = drive
    sig, ref = _master_case(log, "mekf_gps")
    path = fmu("mekf_gps", 2)
    vr = {v.name: v.valueReference for v in read_model_description(str(path)).modelVariables}
    ex = CosimExecution.from_step_size(step_size=int(round(DT * 1e9)))  # libcosim counts nanoseconds
    i = ex.add_local_slave(local_slave=CosimLocalSlave(fmu_path=str(path), instance_name="fk"))
    man = CosimManipulator.create_override()
    ex.add_manipulator(manipulator=man)
    obs = CosimObserver.create_last_value()
    ex.add_observer(observer=obs)
    outs = [vr[k] for k in ("estimate_time", *OUT)]
    got = []
    for row in sig:
        man.slave_real_values(i, [vr[n] for n in _SIG_REALS], [float(row[n]) for n in _SIG_REALS])
        man.slave_boolean_values(i, [vr[n] for n in _SIG_BOOLS], [bool(row[n]) for n in _SIG_BOOLS])
        ex.step(1)
        got.append(obs.last_real_values(i, outs))
    got = np.array(got)[1:]
    np.testing.assert_allclose(got[:, 0], ref.t, rtol=0, atol=1e-9)
    assert np.abs(got[:, 1:] - ref.values).max() < TOL


def test_kitti_fixture_with_variable_communication_steps(tmp_path):
    """The KITTI cut (10 Hz OXTS stamps that jitter by 10 ms, a standstill, a right turn; 1 Hz GPS derived from
    the INS velocity) through mekf with gps, stepped from stamp to stamp, equals the node's log."""
    config = tmp_path / "k.yaml"
    config.write_text(f"""name: k
chunk: 1 s
nodes:
  car:
    plugin: kitti_oxts
    params: {{path: {KITTI}, inject_errors: true, seed: 2}}
  mekf_gps:
    plugin: mekf
    inputs: {{gyro: car.gyro, accel: car.accel, gps: car.gps}}
    params: {{gyro_bias_sigma0: 3 deg/s, gps_course_noise: 1 deg}}
""")
    log = tmp_path / "run.mcap"
    assert main(["run", str(config), "-o", str(log), "-q"]) == 0
    path = tmp_path / "k.fmu"
    assert (
        main(["export-fmu", str(config), "--node", "mekf_gps", "--fmi", "3", "-o", str(path), "--log", str(log)]) == 0
    )
    s = read_streams(log, ["/car/gyro", "/car/accel", "/car/gps", "/mekf_gps/attitude", "/mekf_gps/bias"])
    t = s["/car/gyro"].t
    assert np.array_equal(s["/car/accel"].t, t) and np.ptp(np.diff(t)) > 5e-3  # irregular stamps
    gps = s["/car/gps"]
    sig = input_file(t - t[0], s["/car/gyro"].values, s["/car/accel"].values, (gps.t - t[0], gps.values))
    assert sig["gps_valid"].sum() >= 5
    dr = Driver(path, 3, "k", extract(str(path), unzipdir=str(tmp_path / "u")))

    def set_inputs(row):
        dr.set_real(list(_SIG_REALS), [float(row[n]) for n in _SIG_REALS])
        dr.fmu.setBoolean([dr.vr[n] for n in _SIG_BOOLS], [bool(row[n]) for n in _SIG_BOOLS])

    dr.fmu.enterInitializationMode(startTime=0.0)
    set_inputs(sig[0])  # the start time's samples go in at exitInitializationMode
    dr.fmu.exitInitializationMode()
    got = []
    for k, row in enumerate(sig):
        if k:
            set_inputs(row)
        h = sig["time"][k + 1] - row["time"] if k + 1 < len(sig) else 0.1
        dr.fmu.doStep(currentCommunicationPoint=float(row["time"]), communicationStepSize=float(h))
        got.append(dr.get_real(["estimate_time", *OUT, "bias[1]", "bias[2]", "bias[3]"]))
    got = np.array(got)[1:]  # no estimate at the start time (the node's first row is at t_1)
    dr.close()
    att = s["/mekf_gps/attitude"]
    np.testing.assert_allclose(got[:, 0] + t[0], att.t, rtol=0, atol=1e-9)
    assert np.abs(got[:, 1:8] - att.values).max() < TOL
    assert np.abs(got[:, 8:] - s["/mekf_gps/bias"].values[:, :3]).max() < 1e-12


@pytest.mark.parametrize("node,fmi", [("mekf_gps", 2), ("bplpo_q_gps", 3)])
def test_an_aid_flagged_valid_must_be_finite_and_nan_is_no_record(drive, tmp_path, node, fmi):
    """NaN GPS and heading inputs are accepted while their flags are false; a valid flag on a NaN value is
    refused; a checkpoint taken before the refused step resumes the run; a non-finite estimate is refused."""
    _, log, fmu = drive
    path = fmu(node, fmi)
    dr = Driver(path, fmi, "q", extract(str(path), unzipdir=str(tmp_path / "u")))
    dr.init()
    dr.set_real(list(GPS_INPUTS) + ["mag_heading"], [np.nan] * 6)
    dr.step([0.0] * 3, [0.0, 0.0, -9.81])  # the start time's (its inputs went in at initialisation)
    assert np.isfinite(dr.step([0.0] * 3, [0.0, 0.0, -9.81])).all()
    f = dr.fmu
    state = f.getFMUstate() if fmi == 2 else f.getFMUState()
    for valid in ("gps_valid", "mag_heading_valid"):
        f.setBoolean([dr.vr[valid]], [True])
        with pytest.raises(FMICallException):
            dr.step([0.0] * 3, [0.0, 0.0, -9.81])
        (f.setFMUstate if fmi == 2 else f.setFMUState)(state)
        f.setBoolean([dr.vr[valid]], [False])
    assert np.isfinite(dr.step([0.0] * 3, [0.0, 0.0, -9.81])).all()  # the restored checkpoint runs on
    # a fix without vertical velocity (NMEA's RMC / VTG) is accepted, and its course aids the heading
    dr.set_real(list(GPS_INPUTS), [0.3, 5.0, 5.0 * np.cos(0.3), 5.0 * np.sin(0.3), np.nan])
    f.setBoolean([dr.vr["gps_valid"]], [True])
    assert np.isfinite(dr.step([0.0] * 3, [0.0, 0.0, -9.81])).all()
    assert dr.get_real(["course_available"])[0] == 1.0
    f.setBoolean([dr.vr["gps_valid"]], [False])
    # a gap the core cannot integrate (mekf's covariance overflows; found by tests/fuzz/test_fuzz_fmu.py) is an
    # error, never an OK step with a NaN estimate
    f.doStep(currentCommunicationPoint=dr.t, communicationStepSize=1e79)
    try:
        f.doStep(currentCommunicationPoint=dr.t + 1e79, communicationStepSize=DT)
        refused = False
    except FMICallException:
        refused = True
    assert refused if node == "mekf_gps" else (refused or np.isfinite(dr.get_real(list(OUT))).all())
    dr.close()
