"""Export an estimator as a native FMI 2.0 or FMI 3.0 co-simulation FMU (C only, no Python inside).

:func:`export_fmu` is the one entry point (the CLI ``fusionkit export-fmu`` calls it): it renders the
model description and the C header from :mod:`fusionkit.fmu.variables`, copies the C99 sources (the
estimator core of the top-level ``core/``; the neutral model and both FMI wrappers of ``fmu/src``; the
vendored FMI headers of ``fmu/third_party`` with their licence), flat into the FMU's ``sources/``, compiles
the shared library with the machine's C compiler, zips the FMU with its sources (so ``fmpy compile``
can rebuild it: FMI 2 ``<SourceFiles>``, FMI 3 ``sources/buildDescription.xml``) and validates it with
fmpy when fmpy is installed.
"""

from __future__ import annotations

import hashlib
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from pathlib import Path
from typing import Any, Mapping

from .. import native
from ..estimators.euler_arrays import full_params
from . import model_description as md
from .variables import QUATERNION_ESTIMATORS, full_calibration, quaternion_variables, variables

# an FMU's sources, by their path under native.c_sources() (the checkout's top level, or the installed
# package data); the FMU holds them flat in sources/, so an importer's build needs no include paths
C_SOURCES = (
    "core/src/observer.c",
    "core/include/observer.h",
    "core/src/quaternion.c",
    "core/include/quaternion.h",
    "fmu/src/model.c",
    "fmu/src/model.h",
    "fmu/src/fmi2_wrapper.c",
    "fmu/src/fmi3_wrapper.c",
    "fmu/third_party/fmi2/fmi2Functions.h",
    "fmu/third_party/fmi2/fmi2FunctionTypes.h",
    "fmu/third_party/fmi2/fmi2TypesPlatform.h",
    "fmu/third_party/fmi3/fmi3Functions.h",
    "fmu/third_party/fmi3/fmi3FunctionTypes.h",
    "fmu/third_party/fmi3/fmi3PlatformTypes.h",
    "fmu/third_party/LICENSE.txt",
)
# the library's optimisation flags (CMakeLists.txt, which says why each leaves every result as it is), so
# that an FMU computes what the Python fast path does; hidden visibility: only the FMI functions
# (FMI2_Export / FMI3_Export) leave the library, so two fusionkit FMUs in one process never share a symbol
CFLAGS = ("-std=c99", "-O3", "-fno-math-errno", "-ffp-contract=off", "-fPIC", "-shared", "-fvisibility=hidden")

MAX_N_BLOCKS, MAX_M_ORDERS = 8, 4


class ExportError(RuntimeError):
    """The FMU could not be built: the message names what is missing or wrong."""


def find_compiler() -> str | None:
    """The C compiler for FMUs: ``$CC`` if set (and found), else the first of cc, gcc, clang on PATH."""
    env = os.environ.get("CC")
    if env:
        found = shutil.which(env.split()[0])
        if found:
            return found
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _sources() -> Path:
    try:
        return native.c_sources()
    except native.CoreUnavailable as exc:
        raise ExportError(str(exc)) from None


def platform_folder(fmi_version: int) -> str:
    """binaries/<folder> of this machine: FMI 2 ``linux64``, FMI 3 ``x86_64-linux`` (or aarch64-linux)."""
    machine = platform.machine().lower()
    if not sys.platform.startswith("linux"):
        raise ExportError(f"FMU export builds for Linux only; this is {sys.platform}")
    if machine in ("x86_64", "amd64"):
        return "linux64" if fmi_version == 2 else "x86_64-linux"
    if machine in ("aarch64", "arm64") and fmi_version == 3:
        return "aarch64-linux"
    raise ExportError(f"no FMI {fmi_version} platform folder for machine {machine!r}")


def _check(estimator: str, p: Mapping[str, Any], fmi_version: int) -> None:
    if fmi_version not in (2, 3):
        raise ExportError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
    if estimator == "bplpo" and p["mode"] == "sliding":
        if not 1 <= int(p["n_blocks"]) <= MAX_N_BLOCKS:
            raise ExportError(f"n_blocks = {p['n_blocks']}: the C core (FMU) supports 1 to {MAX_N_BLOCKS} blocks")
        if not 1 <= int(p["m_orders"]) <= MAX_M_ORDERS:
            raise ExportError(f"m_orders = {p['m_orders']}: the C core (FMU) supports 1 to {MAX_M_ORDERS} orders")


def _token(identifier: str, md_parts: list[str]) -> str:
    h = hashlib.sha256(identifier.encode())
    for part in md_parts:
        h.update(part.encode())
    root = _sources()
    for name in C_SOURCES:
        h.update((root / name).read_bytes())
    return "{" + str(uuid.UUID(h.hexdigest()[:32])) + "}"


def compile_library(sources: Path, out: Path, compiler: str | None = None) -> None:
    """Compile the FMU's sources (folder with the rendered fk_variables.h) into the shared library ``out``."""
    cc = compiler or find_compiler()
    if cc is None:
        raise ExportError("no C compiler found: set $CC or install cc, gcc or clang (the FMU is native C)")
    cmd = [cc, *CFLAGS, "-I", str(sources), "-o", str(out)]
    cmd += [str(sources / f) for f in md.SOURCE_FILES] + ["-lm"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise ExportError(f"compiling the FMU failed:\n{' '.join(cmd)}\n{res.stderr}")


def export_fmu(
    estimator: str,
    params: Mapping[str, Any],
    calibration: Mapping[str, Any] | None,
    fmi_version: int,
    output: Path | str,
    *,
    validate: bool = True,
    step_size: float = 0.02,
    stop_time: float | None = None,
) -> Path:
    """Build the FMU of ``estimator`` ("ekf", "bplpo", or of the quaternion family "mekf", "bplpo_quaternion")
    and return its path.

    params: the estimator node's params (plugin names and canonical units; missing ones take the
    plugin's defaults); they become the start values of the FMU's parameters. The FMU always starts from
    ``initial_attitude`` (``initial = "rest"``, the Python driver's alignment window, has no FMU
    counterpart: the host aligns, or sets initial_attitude). calibration: the
    calibrations applied inside the FMU (:data:`fusionkit.fmu.variables.CALIBRATION_DEFAULTS`: gyro_bias,
    hard_iron, soft_iron, swing, min_gps_speed, use_magnetometer), or None for identity. fmi_version: 2
    or 3. output: the .fmu file to write. validate: run ``fmpy.validate_fmu`` and raise on any problem
    (skipped if fmpy is not installed). step_size: the default experiment's step, s. stop_time: the
    default experiment's stop time, s (importers such as fmpy and fmusim stop at 1 s without one; for a
    recording of duration D use D + step_size, the step that reports the last sample's estimate).
    """
    output = Path(output)
    quaternion = estimator in QUATERNION_ESTIMATORS
    if quaternion:
        if fmi_version not in (2, 3):
            raise ExportError(f"fmi_version must be 2 or 3, got {fmi_version!r}")
        vs = quaternion_variables(estimator, params, calibration)
    elif estimator in ("ekf", "bplpo"):
        p = full_params(estimator, params)
        _check(estimator, p, fmi_version)
        vs = variables(estimator, p, full_calibration(calibration))
    else:
        raise ExportError(f"estimator must be one of ekf, bplpo, {', '.join(QUATERNION_ESTIMATORS)}, got {estimator!r}")
    identifier = f"fusionkit_{estimator}"
    desc = f"fusionkit {estimator} attitude and heading estimator (FMI {fmi_version}.0 co-simulation)"
    provisional = [md.render_fmi2(vs, identifier, "{0}", desc, step_size, "2000-01-01T00:00:00Z")]
    token = _token(identifier + str(fmi_version), provisional)
    if stop_time is not None and not (math.isfinite(stop_time) and stop_time > 0.0):
        raise ExportError(f"stop_time must be a finite time > 0 s, got {stop_time!r}")
    if not (math.isfinite(step_size) and step_size > 0.0):
        raise ExportError(f"step_size must be a finite time > 0 s, got {step_size!r}")
    xml = (md.render_fmi2 if fmi_version == 2 else md.render_fmi3)(
        vs, identifier, token, desc, step_size, stop_time=stop_time
    )
    header = md.render_c_header(vs, identifier, token, fmi_version, quaternion)
    folder = platform_folder(fmi_version)

    with tempfile.TemporaryDirectory(prefix="fusionkit-fmu-") as tmp:
        root = Path(tmp)
        src = root / "sources"
        src.mkdir()
        root_src = _sources()
        for name in C_SOURCES:
            shutil.copy2(root_src / name, src / Path(name).name)
        (src / "fk_variables.h").write_text(header)
        if fmi_version == 3:
            (src / "buildDescription.xml").write_text(md.render_build_description(identifier))
        (root / "modelDescription.xml").write_text(xml)
        bindir = root / "binaries" / folder
        bindir.mkdir(parents=True)
        compile_library(src, bindir / f"{identifier}.so")
        output.parent.mkdir(parents=True, exist_ok=True)
        partial = output.with_name(output.name + ".partial")
        with zipfile.ZipFile(partial, "w", zipfile.ZIP_DEFLATED) as zf:
            for path in sorted(root.rglob("*")):
                if path.is_file():
                    zf.write(path, path.relative_to(root).as_posix())
        os.replace(partial, output)

    if validate:
        try:
            from fmpy.validation import validate_fmu
        except ImportError:  # validation is a check of the build, not a feature: skipped without the fmu extra
            return output
        problems = validate_fmu(str(output))
        if problems:
            raise ExportError(f"{output}: fmpy.validate_fmu reports:\n" + "\n".join(problems))
    return output


__all__ = ["C_SOURCES", "ExportError", "compile_library", "export_fmu", "find_compiler", "platform_folder"]
