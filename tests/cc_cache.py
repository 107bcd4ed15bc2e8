"""A compiler cache for the suite's FMU builds (tests/conftest.py puts it in front of the real compiler).

Usage: ``python cc_cache.py REAL_CC CACHE_DIR ARGS...``. Every FMU compiles the same C core (observer.c,
quaternion.c: about 94 % of an FMU's compile time) beside the few files that include the FMU's own
fk_variables.h. Called as ``export_fmu`` calls the compiler, in one step (``cc FLAGS -o LIB a.c b.c ... -lm``),
this does what the compiler driver does, one translation unit at a time: each ``.c`` is compiled with the same
flags (``-c``) and the objects are linked with the same flags, in the same order. An object is kept in
CACHE_DIR under a hash of the compiler, the flags and the file's preprocessed text (``-E -P`` with the same
flags: every header and macro it sees), so a changed source, header or flag is a new compile. Any other
call (``-c``, ``-E``, no ``-o``, object inputs, as CMake and fmpy make) goes to the real compiler untouched.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import subprocess
import sys
from pathlib import Path


def _run(cmd: list[str], cwd: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, cwd=cwd)


def _fail(res: subprocess.CompletedProcess) -> int:
    sys.stdout.buffer.write(res.stdout)
    sys.stderr.buffer.write(res.stderr)
    return res.returncode or 1


def main(argv: list[str]) -> int:
    real, cache, args = argv[0], Path(argv[1]), argv[2:]
    sources = [a for a in args if a.endswith(".c") and os.path.isfile(a)]
    out = args.index("-o") if "-o" in args[:-1] else -1
    other_inputs = [a for a in args if a.endswith((".o", ".a", ".so")) and a != args[out + 1]]
    if not sources or out < 0 or {"-c", "-E", "-S", "-M", "-MM"} & set(args) or other_inputs:
        os.execv(real, [real, *args])
    flags = [a for i, a in enumerate(args) if a not in sources and i not in (out, out + 1) and not a.startswith("-l")]
    flags = [os.path.abspath(a) if i and flags[i - 1] == "-I" else a for i, a in enumerate(flags)]  # cwd moves
    # the key names no include folder (a temporary one per build): what the folders hold is in the text
    keyed = ["-I" if i and flags[i - 1] == "-I" else a for i, a in enumerate(flags)]
    identity = os.stat(real)
    objects: dict[str, str] = {}
    for src in sources:
        src = os.path.abspath(src)
        # run in the source's folder by its bare name, so that the object names no build's temporary folder
        pre = _run([real, *flags, "-E", "-P", os.path.basename(src)], cwd=os.path.dirname(src))
        if pre.returncode:
            return _fail(pre)
        h = hashlib.sha256(f"{os.path.realpath(real)} {identity.st_size} {identity.st_mtime_ns}\0".encode())
        h.update("\0".join(keyed).encode() + b"\0" + os.path.basename(src).encode() + b"\0" + pre.stdout)
        obj = cache / f"{Path(src).stem}-{h.hexdigest()[:24]}.o"
        with open(cache / f"{obj.name}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # the other worker waits for the object instead of compiling it too
            if not obj.exists():
                partial = obj.with_name(f"{obj.name}.{os.getpid()}.partial")
                res = _run([real, *flags, "-c", os.path.basename(src), "-o", str(partial)], cwd=os.path.dirname(src))
                if res.returncode:
                    return _fail(res)
                os.replace(partial, obj)
        objects[src] = str(obj)
    link = [real] + [objects.get(os.path.abspath(a), a) if a in sources else a for a in args]
    res = _run(link)
    if res.returncode:
        return _fail(res)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
