"""The quaternion core's AVX2 clones give the bits of its portable code.

The package build compiles the observer gain's solve (value_matrix_structured, block_columns_*, lu_solve) and
fkq_drive twice (core/src/quaternion.c: FKQ_GAIN_CLONES, with ``-DFKQ_DISPATCH_AVX2`` as CMakeLists.txt sets it on
x86-64 Linux): an AVX2 clone chosen at load time on a CPU that has it, and the baseline code, which is all the
FMUs' portable build has. Both are the same IEEE operations in the same order (no contraction), so bplpo
quaternion with its gain refreshed every sample, and at its default refresh, and mekf give the same bits either way.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fusionkit.native import quaternion as qcore

ROOT = Path(__file__).resolve().parents[2]
FIXTURE = ROOT / "tests" / "fixtures" / "broad" / "02_undisturbed_slow_rotation_B_cut.hdf5"

_CHILD = r"""
import sys
import numpy as np
from fusionkit.estimators._quaternion_common import default_params
from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
from fusionkit.estimators.mekf import Mekf
from fusionkit.node import NodeContext
from fusionkit.records import ACCEL, GYRO, MAG, Chunk
from fusionkit.sources.broad import broad_sensor_to_frd, load_broad

d = load_broad(sys.argv[1])
t = np.arange(d["imu_gyr"].shape[0]) / float(d["sampling_rate"])
inputs = {name: Chunk(rt, t, broad_sensor_to_frd(d[key]))
          for name, rt, key in (("gyro", GYRO, "imu_gyr"), ("accel", ACCEL, "imu_acc"), ("mag", MAG, "imu_mag"))}
out = {}
for name, cls, extra in (("every", QuaternionBplpo, {"gain_refresh_steps": 1}), ("default", QuaternionBplpo, {}),
                         ("mekf", Mekf, {})):
    node = cls({**default_params(cls), **extra, "backend": "c"}, NodeContext(name))
    res = node.process(inputs, float(t[-1]) + 1.0)
    out.update({f"{name}.{k}": c.values for k, c in res.items()})
    out[f"{name}.P"] = node._core.P
    if name != "mekf":
        out[f"{name}.refreshes"] = np.array([node.refreshes])
np.savez(sys.argv[2], **out)
"""


def _has_avx2() -> bool:
    try:
        return " avx2 " in Path("/proc/cpuinfo").read_text().replace("\n", " ")
    except OSError:
        return False


@pytest.mark.skipif(not qcore.quaternion_available(), reason="C core not built")
@pytest.mark.skipif(not _has_avx2(), reason="no AVX2 on this CPU: the dispatched build would run the baseline code")
def test_avx2_clones_give_the_bits_of_the_portable_build(tmp_path):
    from fusionkit import native as fk_native
    from fusionkit.fmu.export import CFLAGS, find_compiler

    cc = find_compiler()
    if cc is None:
        pytest.skip("no C compiler")
    sources = sorted((ROOT / "core" / "src").glob("*.c"))
    outs = {}
    for name, extra in (("portable", []), ("dispatch", ["-DFKQ_DISPATCH_AVX2"])):
        lib = tmp_path / name / fk_native.library_filename()
        lib.parent.mkdir()
        flags = [f for f in CFLAGS if f != "-fvisibility=hidden"]
        cmd = [cc, *flags, *extra, "-I", str(ROOT / "core" / "include"), "-o", str(lib), *map(str, sources), "-lm"]
        subprocess.run(cmd, check=True, capture_output=True)
        env = {**os.environ, "FUSIONKIT_CORE_LIB": str(lib)}
        out = tmp_path / f"{name}.npz"
        subprocess.run([sys.executable, "-c", _CHILD, str(FIXTURE), str(out)], check=True, env=env)
        outs[name] = dict(np.load(out))
    # the dispatched library has the clones (an ifunc resolver per cloned function), the portable one not
    nm = [shutil.which("nm")]
    if nm[0]:
        syms = {
            n: subprocess.run(
                [*nm, str(tmp_path / n / fk_native.library_filename())], capture_output=True, text=True
            ).stdout
            for n in outs
        }
        assert "lu_solve.avx2" in syms["dispatch"] and "lu_solve.avx2" not in syms["portable"]
    assert outs["portable"].keys() == outs["dispatch"].keys()
    assert outs["portable"]["every.refreshes"][0] > 1000  # the gain was refreshed at every sample
    for key, v in outs["portable"].items():
        assert np.array_equal(v, outs["dispatch"][key], equal_nan=True), key
