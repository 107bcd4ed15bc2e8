"""The suite's compiler cache (tests/cc_cache.py, in front of the FMU builds): a library built through it
computes what the one-step build computes, a second build reuses the objects, and a changed header or flag
is a new compile."""

from __future__ import annotations

import ctypes
import subprocess
import sys
from pathlib import Path

import pytest

from fusionkit.fmu.export import CFLAGS

SCRIPT = Path(__file__).with_name("cc_cache.py")
FLAGS = [f for f in CFLAGS if f != "-fvisibility=hidden"]  # export_fmu's flags, with fk_a and fk_b visible


def _which_cc() -> str:
    import shutil

    for name in ("cc", "gcc", "clang"):
        found = shutil.which(name)
        if found:
            return found
    pytest.skip("no C compiler")


def _tree(root: Path, scale: int) -> Path:
    src = root / "src"
    src.mkdir(parents=True, exist_ok=True)
    (src / "scale.h").write_text(f"#define SCALE {scale}\n")
    (src / "a.c").write_text('#include "scale.h"\ndouble fk_a(double x) { return SCALE * x; }\n')
    (src / "b.c").write_text("double fk_a(double);\ndouble fk_b(double x) { return fk_a(x) + 1.0; }\n")
    return src


def _build(cc: str, cache: Path, src: Path, out: Path, *extra: str) -> None:
    cmd = [sys.executable, SCRIPT, cc, cache, *FLAGS, *extra, "-I", src, "-o", out, src / "a.c", src / "b.c", "-lm"]
    subprocess.run([str(c) for c in cmd], check=True, capture_output=True)


def test_cached_builds_compute_what_the_direct_build_does_and_follow_their_inputs(tmp_path):
    cc = _which_cc()
    cache = tmp_path / "cache"
    cache.mkdir()
    src = _tree(tmp_path / "one", 3)
    direct = tmp_path / "direct.so"
    subprocess.run(
        [cc, *FLAGS, "-I", str(src), "-o", str(direct), str(src / "a.c"), str(src / "b.c"), "-lm"], check=True
    )
    first, second = tmp_path / "first.so", tmp_path / "second.so"
    _build(cc, cache, src, first)
    objects = sorted(cache.glob("*.o"))
    assert len(objects) == 2
    stamps = [o.stat().st_mtime_ns for o in objects]
    _build(cc, cache, _tree(tmp_path / "two", 3), second)  # same text, another folder
    assert sorted(cache.glob("*.o")) == objects and [o.stat().st_mtime_ns for o in objects] == stamps
    for lib in (direct, first, second):
        f = ctypes.CDLL(str(lib)).fk_b
        f.restype, f.argtypes = ctypes.c_double, [ctypes.c_double]
        assert f(2.0) == 7.0
    # a changed header: a.c compiles anew (b.c does not include it); a changed flag: both do
    changed = tmp_path / "changed.so"
    _build(cc, cache, _tree(tmp_path / "three", 5), changed)
    assert len(list(cache.glob("*.o"))) == 3
    f = ctypes.CDLL(str(changed)).fk_b
    f.restype, f.argtypes = ctypes.c_double, [ctypes.c_double]
    assert f(2.0) == 11.0
    _build(cc, cache, src, tmp_path / "define.so", "-DOTHER=1")
    assert len(list(cache.glob("*.o"))) == 5


def test_a_compile_error_is_reported_with_the_compilers_message(tmp_path):
    cc = _which_cc()
    src = _tree(tmp_path, 3)
    (src / "b.c").write_text("double fk_b(double x) { return x +; }\n")
    cmd = [sys.executable, SCRIPT, cc, tmp_path, *FLAGS, "-I", src, "-o", tmp_path / "x.so", src / "a.c", src / "b.c"]
    res = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
    assert res.returncode != 0 and "b.c" in res.stderr and "error" in res.stderr
    assert not (tmp_path / "x.so").exists()
