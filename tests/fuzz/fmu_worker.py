"""Runs FMI call sequences on one FMU for test_fuzz_fmu.py, in its own process so that a crash is caught.

Protocol: one JSON list of operations per line on stdin; one line "@@" + JSON list of results on stdout
(other stdout lines are the FMU's log messages). Operations: ["setup"], ["enter_init"], ["exit_init"],
["set", vr, value], ["setb", vr, flag], ["get", vr], ["step", t, dt], ["reset"], ["terminate"], ["save"],
["restore"], ["serialize"]; each sequence runs on a fresh instance, freed at its end.
"""

import json
import math
import sys

from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave


def run(ops, md, unzipdir, fmi, outputs):
    cls = FMU2Slave if fmi == 2 else FMU3Slave
    fmu = cls(
        guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier, instanceName="fuzz"
    )
    fmu.instantiate()
    set_real = fmu.setReal if fmi == 2 else fmu.setFloat64
    get_real = fmu.getReal if fmi == 2 else fmu.getFloat64
    states = []
    results = []
    for op in ops:
        name = op[0]
        try:
            if name == "setup":
                if fmi == 2:
                    fmu.setupExperiment(startTime=0.0)
                res = "ok"
            elif name == "enter_init":
                fmu.enterInitializationMode() if fmi == 2 else fmu.enterInitializationMode(startTime=0.0)
                res = "ok"
            elif name == "exit_init":
                fmu.exitInitializationMode()
                res = "ok"
            elif name == "set":
                set_real([op[1]], [op[2]])
                res = "ok"
            elif name == "setb":
                fmu.setBoolean([op[1]], [bool(op[2])])
                res = "ok"
            elif name == "get":
                res = ["value", get_real([op[1]])[0]]
            elif name == "step":
                fmu.doStep(currentCommunicationPoint=op[1], communicationStepSize=op[2])
                # a step that succeeded must give finite attitude outputs (never a silent NaN; the quaternion
                # FMUs' are all NaN until their first row)
                res = ["stepped", get_real(outputs)]
            elif name == "reset":
                fmu.reset()
                res = "ok"
            elif name == "terminate":
                fmu.terminate()
                res = "ok"
            elif name == "save":
                states.append(fmu.getFMUstate() if fmi == 2 else fmu.getFMUState())
                res = "ok"
            elif name == "restore" and states:
                (fmu.setFMUstate if fmi == 2 else fmu.setFMUState)(states[-1])
                res = "ok"
            elif name == "serialize" and states:
                blob = fmu.serializeFMUstate(states[-1]) if fmi == 2 else fmu.serializeFMUState(states[-1])
                states.append(fmu.deSerializeFMUstate(blob) if fmi == 2 else fmu.deserializeFMUState(blob))
                res = "ok"
            else:
                res = "skipped"
        except FMICallException as exc:
            res = ["error", int(exc.status)]
        results.append(res)
    for s in states:
        try:
            (fmu.freeFMUstate if fmi == 2 else fmu.freeFMUState)(s)
        except FMICallException:
            pass
    fmu.freeInstance()
    return results


def main():
    path, fmi = sys.argv[1], int(sys.argv[2])
    md = read_model_description(path)
    unzipdir = extract(path)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    outputs = [vr[n] for n in ("roll", "pitch", "heading")]
    for line in sys.stdin:
        ops = json.loads(line)
        results = run(ops, md, unzipdir, fmi, outputs)
        text = json.dumps(results, allow_nan=True)
        sys.stdout.write("@@" + text + "\n")
        sys.stdout.flush()


if __name__ == "__main__":
    math.isfinite(0.0)
    main()
