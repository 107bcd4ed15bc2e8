"""The package as a user gets it: sdist -> wheel -> a fresh venv outside the source tree.

The sdist must hold what the native build needs (CMakeLists.txt, core/, fmu/, LICENSE); the wheel built
from it must carry the C library and the C sources export-fmu compiles, under the tag of a ctypes
library without CPython ABI (py3-none-<platform>); installed into a fresh venv it must run the C
backend and export an FMU. The venv borrows the dependencies (numpy, scipy, ...) from the running
interpreter but none of its fusionkit (see fresh_venv).
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import tarfile
import zipfile
from pathlib import Path

import pytest

from fusionkit import native
from fusionkit.fmu.export import C_SOURCES
from fusionkit.log import _native as log_native

from .fresh_venv import fresh_venv

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow

# a graph without calibrators fitted during a run, so export-fmu needs no log
GRAPH = """
name: packaging
nodes:
  sim:
    plugin: sim_vehicle
    params: {preset: test1, seed: 1}
  bplpo:
    plugin: bplpo
    inputs: {gyro: sim.gyro, accel: sim.accel}
    params: {initial: given, initial_attitude: [0.0, 0.0, 0.5]}
"""


def _run(cmd, cwd, timeout=600, env=None):
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert res.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    return res


@pytest.fixture(scope="module")
def dist(tmp_path_factory):
    if importlib.util.find_spec("build") is None or importlib.util.find_spec("scikit_build_core") is None:
        pytest.skip("needs the build and scikit-build-core packages (the test extra)")
    if shutil.which("cmake") is None or shutil.which(os.environ.get("CC", "cc")) is None:
        pytest.skip("needs CMake and a C compiler")
    out = tmp_path_factory.mktemp("dist")
    # --no-isolation: the build requirements are installed (test extra), and the test needs no network
    _run([sys.executable, "-m", "build", "--sdist", "--no-isolation", "--outdir", out, ROOT], cwd=out)
    (sdist,) = out.glob("fusionkit-*.tar.gz")
    wheels = out / "wheels"
    _run(
        [sys.executable, "-m", "pip", "wheel", "--no-build-isolation", "--no-deps", "-q", "-w", wheels, sdist], cwd=out
    )
    (wheel,) = wheels.glob("fusionkit-*.whl")
    return sdist, wheel


def test_the_sdist_holds_what_the_build_needs(dist):
    sdist, _ = dist
    with tarfile.open(sdist) as tf:
        names = {n.split("/", 1)[1] for n in tf.getnames() if "/" in n}
    need = {
        "CMakeLists.txt",
        "LICENSE",
        "pyproject.toml",
        "core/src/observer.c",
        "core/include/observer.h",
        "native/log/src/logchunk.c",
        "native/log/include/logchunk.h",
        "fmu/third_party/LICENSE.txt",
        "fusionkit/native/__init__.py",
        *C_SOURCES,
    }
    assert need <= names, sorted(need - names)
    # no build products of the checkout (an editable install's library) ride along
    assert not [n for n in names if n.endswith((".so", ".dylib", ".dll"))]


def test_the_wheel_is_py3_none_platform_with_library_and_sources(dist):
    _, wheel = dist
    platform_tag = sysconfig.get_platform().replace("-", "_").replace(".", "_")
    assert wheel.name.endswith(f"-py3-none-{platform_tag}.whl") or "-py3-none-manylinux" in wheel.name, wheel.name
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
    assert f"fusionkit/native/{native.library_filename()}" in names
    assert f"fusionkit/log/{log_native.library_filename()}" in names  # the stage log's own library
    missing = [s for s in C_SOURCES if f"fusionkit/native/csrc/{s}" not in names]
    assert not missing, missing


def test_the_installed_wheel_runs_the_c_backend_and_exports_an_fmu(dist, tmp_path):
    _, wheel = dist
    venv = tmp_path / "venv"
    py = fresh_venv(venv)
    _run([sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", "--no-index", wheel], cwd=tmp_path)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "FUSIONKIT_CORE_LIB", "FUSIONKIT_LOG_LIB")}
    script = """
import sysconfig
import numpy as np, fusionkit, fusionkit.native as native
from fusionkit.estimators import euler_arrays
purelib = sysconfig.get_path("purelib")   # the venv's own site-packages, where the wheel went
assert fusionkit.__file__.startswith(purelib), fusionkit.__file__
lib = native.library()
assert lib._name.startswith(purelib), lib._name
n = 200
t = np.arange(n) * 0.02
gyro = np.tile([0.0, 0.0, 0.1], (n, 1))
accel = np.tile([0.0, 0.0, -9.80665], (n, 1))
c = euler_arrays.run("bplpo", gyro, accel, None, None, t, {"backend": "c"})
p = euler_arrays.python_run("bplpo", {"initial": "given"}, t, gyro, accel, None, None, None, "gps")
assert abs(c.attitude - p.attitude).max() < 1e-9
assert abs(c.attitude[-1, 2] - 0.1 * t[-1]) < 1e-6
from fusionkit.log import _native as log_native, chunk
assert chunk.c_available() and log_native.library()._name.startswith(purelib)
print("ok", lib._name)
"""
    res = _run([py, "-c", script], cwd=tmp_path, env=env)
    assert res.stdout.startswith("ok")
    (tmp_path / "graph.yaml").write_text(GRAPH)
    fmu = tmp_path / "bplpo.fmu"
    _run(
        [venv / "bin" / "fusionkit", "export-fmu", "graph.yaml", "--node", "bplpo", "--fmi", "2", "-o", fmu],
        cwd=tmp_path,
        env=env,
    )
    with zipfile.ZipFile(fmu) as zf:
        names = set(zf.namelist())
    assert "binaries/linux64/fusionkit_bplpo.so" in names and "sources/observer.c" in names
    assert "sources/LICENSE.txt" in names  # the FMI headers travel with their licence
