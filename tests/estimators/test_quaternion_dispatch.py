"""The quaternion core's AVX2 clones give the bits of its portable code.

The package build compiles the observer gain's solve (value_matrix_structured, block_columns_*, lu_solve) and
fkq_drive twice (core/src/quaternion.c: FKQ_GAIN_CLONES, with ``-DFKQ_DISPATCH_AVX2`` as CMakeLists.txt sets it on
x86-64 Linux): an AVX2 clone chosen at load time on a CPU that has it, and the baseline code, which is all the
FMUs' portable build has. Both are the same IEEE operations in the same order (no contraction), so bplpo
quaternion with its gain refreshed every sample, and at its default refresh, and mekf give the same bits either way.
The same holds for ``-DFKQ_SCALAR``, which replaces the GCC vector extension's lanes with the scalar code.
Each variant is built from core/src with the FMUs' flags and run in a child process on a BROAD fixture; the
portable build is made once for both comparisons.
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


def _build_and_run(folder: Path, extra: list[str]) -> dict[str, np.ndarray]:
    """The core built from core/src with the FMUs' flags plus ``extra`` into ``folder``, and _CHILD's outputs on it."""
    from fusionkit import native as fk_native
    from fusionkit.fmu.export import CFLAGS, find_compiler

    cc = find_compiler()
    if cc is None:
        pytest.skip("no C compiler")
    sources = sorted((ROOT / "core" / "src").glob("*.c"))
    lib = folder / fk_native.library_filename()
    folder.mkdir(parents=True)
    flags = [f for f in CFLAGS if f != "-fvisibility=hidden"]
    cmd = [cc, *flags, *extra, "-I", str(ROOT / "core" / "include"), "-o", str(lib), *map(str, sources), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True)
    env = {**os.environ, "FUSIONKIT_CORE_LIB": str(lib)}
    out = folder / "out.npz"
    subprocess.run([sys.executable, "-c", _CHILD, str(FIXTURE), str(out)], check=True, env=env)
    return dict(np.load(out))


@pytest.fixture(scope="module")
def portable(tmp_path_factory) -> tuple[Path, dict[str, np.ndarray]]:
    folder = tmp_path_factory.mktemp("core") / "portable"
    outs = _build_and_run(folder, [])
    assert outs["every.refreshes"][0] > 1000  # the gain was refreshed at every sample
    assert {"mekf.attitude", "mekf.bias", "mekf.status", "mekf.P", "default.attitude"} <= outs.keys()
    return folder, outs


def _assert_same_bits(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> None:
    assert got.keys() == want.keys()
    for key, v in want.items():
        assert np.array_equal(v, got[key], equal_nan=True), key


pytestmark = pytest.mark.skipif(not qcore.quaternion_available(), reason="C core not built")


@pytest.mark.skipif(not _has_avx2(), reason="no AVX2 on this CPU: the dispatched build would run the baseline code")
def test_avx2_clones_give_the_bits_of_the_portable_build(portable, tmp_path):
    from fusionkit import native as fk_native

    folder, want = portable
    got = _build_and_run(tmp_path / "dispatch", ["-DFKQ_DISPATCH_AVX2"])
    # the dispatched library has the clones (an ifunc resolver per cloned function), the portable one not
    nm = shutil.which("nm")
    if nm:
        syms = {
            name: subprocess.run([nm, str(d / fk_native.library_filename())], capture_output=True, text=True).stdout
            for name, d in (("dispatch", tmp_path / "dispatch"), ("portable", folder))
        }
        assert "lu_solve.avx2" in syms["dispatch"] and "lu_solve.avx2" not in syms["portable"]
    _assert_same_bits(got, want)


def test_plain_c_build_gives_the_same_bits_as_the_vector_build(portable, tmp_path):
    """The vector extension's lanes are the scalar code's IEEE operations: -DFKQ_SCALAR changes no bit."""
    _assert_same_bits(_build_and_run(tmp_path / "scalar", ["-DFKQ_SCALAR"]), portable[1])
