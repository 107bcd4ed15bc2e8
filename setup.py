"""Build step of fusionkit: the C99 observer core compiled into the package at install time.

Everything else about the package is declared in pyproject.toml. This file only adds one step to
``build_py``: compile ``fusionkit/fmu/csrc/observer.c`` into ``fusionkit/fmu/libfusionkit_core.so``,
the library :mod:`fusionkit.fmu.ccore` loads for the estimators' ``backend: c``:

* ``pip install .``: into the build tree, so the wheel carries it;
* ``pip install -e .``: next to the sources (``fusionkit/fmu/``), where the editable install finds it.

Without a C compiler (``$CC``, else cc, gcc or clang on PATH) or when the compile fails, the step is
skipped with a one-line warning and the install still succeeds: ccore then builds the library on first
use into its cache if a compiler appears later, and the estimators' ``backend: auto`` falls back to numpy.

Flags: portable ``-std=c99 -O2`` (the library may be copied to another machine of the same platform, and
the FMUs are built from the same source with the same flags). ``FUSIONKIT_NATIVE_BUILD=1`` adds ``-O3
-march=native`` for a local-only build (benchmarks/speed.md gives its measured effect).

The library records a hash of its sources (``fk_source_hash``); ccore ignores a shipped library whose
hash differs from the sources beside it (an editable checkout edited after the install), and builds a
fresh one into its cache instead.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.dist import Distribution

HERE = Path(__file__).resolve().parent
CSRC = HERE / "fusionkit" / "fmu" / "csrc"
LIB_NAME = "libfusionkit_core.so"
# the same flags and source hash as fusionkit/fmu/ccore.py (_CFLAGS, _SOURCES), which cannot be imported
# here: the isolated build environment has no numpy
CFLAGS = ["-std=c99", "-O2", "-fPIC", "-shared"]
NATIVE_FLAGS = ["-O3", "-march=native"]
SOURCES = ("observer.c", "observer.h", "quaternion.c", "quaternion.h")


def source_hash() -> str:
    h = hashlib.sha256()
    for name in SOURCES:
        h.update((CSRC / name).read_bytes())
    return h.hexdigest()[:16]


def find_compiler() -> str | None:
    env = os.environ.get("CC")
    if env:
        # an explicit $CC that does not exist means "no compiler" (how the no-compiler install is tested)
        return shutil.which(env.split()[0])
    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    return None


def warn(message: str) -> None:
    print(f"warning: fusionkit: {message}", file=sys.stderr)


def compile_core(out_dir: Path) -> Path | None:
    """Compile the core into ``out_dir / LIB_NAME``; None (after one warning line) when impossible."""
    cc = find_compiler()
    if cc is None:
        warn("no C compiler found ($CC, cc, gcc, clang); the C core is not built (backend 'auto' will use numpy)")
        return None
    flags = CFLAGS + (NATIVE_FLAGS if os.environ.get("FUSIONKIT_NATIVE_BUILD") == "1" else [])
    out_dir.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out_dir)
    os.close(fd)
    cmd = [cc, *flags, f'-DFK_SOURCE_HASH="{source_hash()}"', "-o", tmp,
           *(str(CSRC / name) for name in SOURCES if name.endswith(".c")), "-lm"]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    except OSError as exc:
        res = None
        err = str(exc)
    if res is None or res.returncode != 0:
        os.unlink(tmp)
        first = (err if res is None else (res.stderr.strip().splitlines() or ["?"])[0])
        warn(f"compiling the C core failed ({first}); it is not built (backend 'auto' will use numpy)")
        return None
    os.chmod(tmp, 0o755)  # mkstemp made it private; an installed library must be readable by all
    lib = out_dir / LIB_NAME
    os.replace(tmp, lib)
    return lib


class BuildPyWithCore(build_py):
    """build_py, then the C core into the package (build tree, or the source tree when editable)."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            target = HERE / "fusionkit" / "fmu"
        else:
            target = Path(self.build_lib) / "fusionkit" / "fmu"
            # a library left in the build tree by an earlier build must not ship when this one cannot
            # compile (in-tree builds reuse build/)
            (target / LIB_NAME).unlink(missing_ok=True)
        lib = compile_core(target)
        if lib is not None:
            print(f"fusionkit: built the C core {lib}")

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outs = super().get_outputs(include_bytecode)
        lib = Path(self.build_lib) / "fusionkit" / "fmu" / LIB_NAME
        if not getattr(self, "editable_mode", False) and lib.exists():
            outs.append(str(lib))
        return outs


class BinaryDistribution(Distribution):
    """The wheel holds a platform library, so it must carry a platform tag (not py3-none-any)."""

    def has_ext_modules(self) -> bool:
        return True


setup(cmdclass={"build_py": BuildPyWithCore}, distclass=BinaryDistribution)
