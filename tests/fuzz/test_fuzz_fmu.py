"""Fuzzing exported FMUs (ekf, and the GPS-aided mekf with a mag_heading port) through fmpy's low-level API:
random orders of FMI calls with random values (NaN, Inf, huge, negative steps, unknown value references,
the Boolean inputs' valid flags), in a worker process so that a crash or a hang is caught. Every call returns
OK or an error status; the process never dies; a step that returns OK gives finite outputs (a quaternion
FMU's are all NaN until its first row, its second gyro sample).
"""

import json
import math
import os
import queue
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import pytest
from hypothesis import given, strategies as st

pytest.importorskip("fmpy")

from fmpy import read_model_description


WORKER = Path(__file__).with_name("fmu_worker.py")
VERSIONS = [2, 3] if os.environ.get("FUSIONKIT_FUZZ") == "long" else [2]
CASES = [(est, fmi) for fmi in VERSIONS for est in ("ekf", "mekf")]
CALIBRATION = {"ekf": None, "mekf": {"use_mag_heading": True}}


class Worker:
    """The worker process; its stdout is read by a thread, so a hung worker is seen by a timeout."""

    def __init__(self, path, fmi):
        self.args = [sys.executable, str(WORKER), str(path), str(fmi)]
        self.start()

    def start(self):
        # stderr to a file: a pipe nobody reads fills up and blocks the worker
        self.err = tempfile.TemporaryFile("w+")
        self.proc = subprocess.Popen(
            self.args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.err, text=True, bufsize=1
        )
        self.lines: queue.Queue = queue.Queue()
        threading.Thread(target=self._pump, args=(self.proc.stdout, self.lines), daemon=True).start()

    @staticmethod
    def _pump(stream, lines):
        for line in stream:
            if line.startswith("@@"):
                lines.put(line[2:])
        lines.put(None)  # end of output: the worker exited

    def run(self, ops, timeout=60.0):
        """The results, or ("died", returncode, stderr) / ("hung",)."""
        if self.proc.poll() is not None:
            self.start()
        try:
            self.proc.stdin.write(json.dumps(ops) + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            pass
        try:
            line = self.lines.get(timeout=timeout)
        except queue.Empty:
            self.proc.kill()
            self.proc.wait()
            return ("hung",)
        if line is None:
            code = self.proc.wait()
            self.err.seek(0)
            return ("died", code, self.err.read()[-2000:])
        return json.loads(line)

    def close(self):
        if self.proc.poll() is None:
            self.proc.stdin.close()
            self.proc.wait(timeout=30)


@pytest.fixture(scope="session", params=CASES, ids=[f"{e}-fmi{f}" for e, f in CASES])
def worker(request, fmu_build):
    est, fmi = request.param
    fmu = fmu_build(est, {}, CALIBRATION[est], fmi, validate=False)
    md = read_model_description(str(fmu))
    reals = [v.valueReference for v in md.modelVariables if v.type in ("Real", "Float64")]
    flags = [v.valueReference for v in md.modelVariables if v.type == "Boolean" and v.causality == "input"]
    w = Worker(fmu, fmi)
    yield w, reals, flags, est == "mekf"
    w.close()


numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, 0.02, -0.02, 1e300, -1e300, 9.81, 1e-300, 5e-324]),
)


@st.composite
def sequences(draw, reals, flags):
    vr = st.one_of(st.sampled_from(reals), st.sampled_from([99999, 2**31 - 1, 0]))
    normal = [["setup"], ["enter_init"], ["exit_init"]]
    ops = normal if draw(st.booleans()) else []
    t = 0.0
    for _ in range(draw(st.integers(1, 25))):
        kind = draw(
            st.sampled_from(
                [
                    "set",
                    "set",
                    "setb",
                    "get",
                    "step",
                    "step",
                    "step",
                    "setup",
                    "enter_init",
                    "exit_init",
                    "reset",
                    "terminate",
                    "save",
                    "restore",
                    "serialize",
                ]
            )
        )
        if kind == "set":
            ops.append(["set", draw(vr), draw(numbers)])
        elif kind == "setb":
            ops.append(["setb", draw(st.sampled_from(flags)), draw(st.booleans())])
        elif kind == "get":
            ops.append(["get", draw(vr)])
        elif kind == "step":
            dt = draw(st.one_of(st.just(0.02), numbers))
            ops.append(["step", draw(st.one_of(st.just(t), numbers)), dt])
            if isinstance(dt, float) and math.isfinite(dt) and dt > 0:
                t += dt
        else:
            ops.append([kind])
    return ops


@given(data=st.data())
def test_random_fmi_call_sequences(worker, data):
    w, reals, flags, quaternion = worker
    ops = data.draw(sequences(reals, flags))
    results = w.run(ops)
    assert results[0] not in ("died", "hung"), (results, ops)
    assert len(results) == len(ops)
    for op, res in zip(ops, results):
        if isinstance(res, list) and res[0] == "error":
            assert res[1] >= 2, (op, res)  # fmi2Warning would be 1; refusals are errors, not a fatal (4)
            assert res[1] != 4, (op, "fatal", ops)
        if isinstance(res, list) and res[0] == "stepped":
            before_first_row = quaternion and all(math.isnan(x) for x in res[1])
            assert all(math.isfinite(x) for x in res[1]) or before_first_row, (op, res, ops)
