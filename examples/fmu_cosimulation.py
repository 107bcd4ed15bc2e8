"""Co-simulate an exported estimator FMU in fmpy, driven by a simple vehicle model.

    python examples/fmu_cosimulation.py [--fmi 2|3] [--duration SECONDS]

1. `fusionkit export-fmu` turns the ``ekf`` node of a small graph into an FMI co-simulation FMU (the C
   core the Python estimator's ``backend: c`` also runs).
2. A vehicle model written here, a car on level ground driving at 10 m/s through gentle S-bends, gives
   the true body rate, specific force and heading at 50 Hz, and a 1 Hz GPS course with noise.
3. fmpy instantiates the FMU and steps it; the host sets the sensor samples of each communication point
   t before the step from t and reads roll, pitch and heading after it: the estimate at t (estimate_time). The script prints the heading error against the model's truth.
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

GRAPH = """\
name: fmu_source
nodes:
  sim:
    plugin: sim_vehicle
    params: {duration: 10 s}
  course:
    plugin: gps_course
    inputs: {gps: sim.gps}
    params: {min_speed: 2 m/s}
  ekf:
    plugin: ekf
    inputs: {gyro: sim.gyro, accel: sim.accel, gps_heading: course.heading}
    params: {initial: given, initial_attitude: [0, 0, 0]}
"""
G = 9.80665
DT = 0.02  # s: the FMU's step, one IMU sample per step


def vehicle(t: float) -> dict[str, float]:
    """The car at time t: heading psi (rad), yaw rate r (rad/s), speed v (m/s), forward acceleration a."""
    r = 0.15 * math.sin(2 * math.pi * t / 40.0)
    psi = -0.15 * 40.0 / (2 * math.pi) * (math.cos(2 * math.pi * t / 40.0) - 1.0)
    return {"psi": psi, "r": r, "v": 10.0, "a": 0.0}


def sensors(t: float, rng: np.random.Generator) -> tuple[list[float], list[float]]:
    """Gyro (rad/s) and specific force (m/s^2) in body FRD on level ground, with white noise."""
    s = vehicle(t)
    gyro = [0.0, 0.0, s["r"]] + 1e-3 * rng.standard_normal(3)
    # specific force = acceleration - gravity: forward a, rightward centripetal v r, and -g along down
    accel = [s["a"], s["v"] * s["r"], -G] + 0.02 * rng.standard_normal(3)
    return list(gyro), list(accel)


def export(folder: Path, fmi: int) -> Path:
    config = folder / "fmu_source.yaml"
    config.write_text(GRAPH)
    fmu = folder / f"ekf_fmi{fmi}.fmu"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "fusionkit",
            "export-fmu",
            str(config),
            "--node",
            "ekf",
            "--fmi",
            str(fmi),
            "-o",
            str(fmu),
        ],
        check=True,
    )
    return fmu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fmi", type=int, choices=(2, 3), default=2)
    ap.add_argument("--duration", type=float, default=120.0, help="simulated seconds")
    args = ap.parse_args()
    try:
        import fmpy
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave
    except ImportError:
        sys.exit("this example needs fmpy: pip install 'fusionkit[fmu]'")

    folder = Path(tempfile.mkdtemp(prefix="fusionkit-fmu-"))
    path = export(folder, args.fmi)
    md = fmpy.read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzipped = fmpy.extract(str(path), unzipdir=str(folder / "unzipped"))
    cls = FMU2Slave if args.fmi == 2 else FMU3Slave
    fmu = cls(
        guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier, instanceName="ekf"
    )
    set_real = fmu.setReal if args.fmi == 2 else fmu.setFloat64
    get_real = fmu.getReal if args.fmi == 2 else fmu.getFloat64
    set_bool = fmu.setBoolean

    fmu.instantiate()
    if args.fmi == 2:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
    else:
        fmu.enterInitializationMode(startTime=0.0)
    fmu.exitInitializationMode()

    rng = np.random.default_rng(1)
    inputs = [vr[f"gyro[{i}]"] for i in (1, 2, 3)] + [vr[f"accel[{i}]"] for i in (1, 2, 3)]
    gps = [vr["gps_course"], vr["gps_speed"]]
    outputs = [vr["roll"], vr["pitch"], vr["heading"], vr["estimate_time"]]
    t, errors = 0.0, []
    for k in range(int(round(args.duration / DT))):
        # the FMU's input convention: the samples stamped t are set at communication point t; the step
        # from t takes them, and the outputs after it are the estimate at t (estimate_time)
        gyro, accel = sensors(t, rng)
        set_real(inputs, gyro + accel)
        fix = k > 0 and k % int(round(1.0 / DT)) == 0  # a GPS fix once a second
        if fix:
            s = vehicle(t)
            set_real(gps, [s["psi"] + math.radians(1.0) * rng.standard_normal(), s["v"]])
        set_bool([vr["gps_valid"]], [fix])
        fmu.doStep(currentCommunicationPoint=t, communicationStepSize=DT)
        t = (k + 1) * DT
        roll, pitch, heading, t_est = get_real(outputs)
        err = math.remainder(heading - vehicle(t_est)["psi"], 2 * math.pi)
        errors.append((t_est, roll, pitch, err))
    fmu.terminate()
    fmu.freeInstance()

    e = np.array(errors)
    late = e[:, 0] >= 20.0
    print(f"{path.name}: FMI {args.fmi}, {len(e)} steps of {DT} s")
    print(
        f"after 20 s: heading error RMS {math.degrees(math.sqrt(np.mean(e[late, 3] ** 2))):.2f} deg, "
        f"max |roll| {math.degrees(np.abs(e[late, 1]).max()):.2f} deg (the car stays level; centripetal "
        f"acceleration is not compensated here)"
    )


if __name__ == "__main__":
    main()
