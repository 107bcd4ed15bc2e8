"""Instruction counts (valgrind callgrind) of the quaternion C core's fkq_drive on a BROAD trial, per sample and
per gain refresh: the repeatable measure of the C work (a shared machine's load moves timings, not counts).

A small C program (written here) reads the trial's FRD gyro / accelerometer / magnetometer arrays and the
C params of ``bplpo_quaternion`` (``gain_refresh_steps`` 1 and 8; and ``mekf``) and runs ``fkq_drive`` once
over all samples; it is compiled from core/src with the portable build's flags
(:func:`speed_quaternion.portable_flags`) plus ``-DFKQ_DISPATCH_AVX2`` as CMakeLists.txt sets it on x86-64
Linux (``--no-dispatch``: without), and run under ``valgrind --tool=callgrind``. Printed: the total
instructions, per sample, and the self cost of the functions over 1 % per call of ``bplpo_refresh``.

Usage::

    python3 benchmarks/callgrind_quaternion.py             # BROAD 02, about 1 min
    python3 benchmarks/callgrind_quaternion.py --no-dispatch
"""

from __future__ import annotations

import argparse
import ctypes
import platform
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
from speed_quaternion import DEFAULT_TRIAL, portable_flags, trial_arrays  # noqa: E402

HARNESS = r"""
#include "quaternion.h"
#include <stdio.h>
#include <stdlib.h>
int main(int argc, char **argv)
{
    fkq_params p; fkq_workspace w; fkq_state s;
    FILE *f = fopen(argv[1], "rb");
    if (!f || fread(&p, sizeof p, 1, f) != 1) return 2;
    fclose(f);
    f = fopen(argv[2], "rb");
    long n = atol(argv[3]);
    double *d = malloc(n * 80), *t = malloc(n * 8), *g = malloc(n * 24), *a = malloc(n * 24), *m = malloc(n * 24);
    if (!f || fread(d, 80, n, f) != (size_t)n) return 3;
    fclose(f);
    for (long i = 0; i < n; i++) {
        t[i] = d[10 * i];
        for (int j = 0; j < 3; j++) { g[3*i+j] = d[10*i+1+j]; a[3*i+j] = d[10*i+4+j]; m[3*i+j] = d[10*i+7+j]; }
    }
    fkq_init_workspace(&p, &w);
    fkq_init_state(&s);
    fkq_stream st[FKQ_N_PORTS] = {{n, t, g, 3}, {n, t, a, 3}, {n, t, m, 3}, {0, 0, 0, 0}, {0, 0, 0, 0}};
    double *att = malloc(n * 8 * FKQ_ATTITUDE), *bias = malloc(n * 8 * FKQ_BIAS), *stat = malloc(n * 8 * FKQ_STATUS);
    fkq_out o = {NULL, att, bias, stat};
    long rows = 0, counts[FKQ_N_COUNTS] = {0};
    int rc = fkq_drive(&p, &w, &s, st, 1, 0, NULL, NULL, &o, &rows, counts);
    printf("%d %ld %ld %.17g %.17g %.17g %.17g\n", rc, rows, s.refreshes, s.q[0], s.q[1], s.q[2], s.q[3]);
    return 0;
}
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trial", type=Path, default=DEFAULT_TRIAL)
    ap.add_argument("--no-dispatch", action="store_true", help="compile without -DFKQ_DISPATCH_AVX2")
    args = ap.parse_args()
    from fusionkit.estimators._quaternion_common import default_params
    from fusionkit.estimators.bplpo_quaternion import QuaternionBplpo
    from fusionkit.estimators.mekf import Mekf
    from fusionkit.native import quaternion as nq

    if shutil.which("valgrind") is None or shutil.which("gcc") is None:
        sys.exit("needs valgrind and gcc")
    t, _, frd, _ = trial_arrays(args.trial)
    tmp = Path(tempfile.mkdtemp(prefix="fk-callgrind-"))
    data = tmp / "data.bin"
    np.concatenate([t[:, None], *frd], axis=1).astype(np.float64).tofile(data)
    (tmp / "harness.c").write_text(HARNESS)
    flags = portable_flags().split() + ([] if args.no_dispatch else ["-DFKQ_DISPATCH_AVX2"])
    exe = tmp / "harness"
    core = ROOT / "core"
    subprocess.run(
        [
            "gcc",
            *flags,
            "-g",
            f"-I{core / 'include'}",
            str(tmp / "harness.c"),
            *map(str, sorted((core / "src").glob("*.c"))),
            "-lm",
            "-o",
            str(exe),
        ],
        check=True,
    )
    cases = [
        (
            "bplpo quaternion, gain every sample",
            "bplpo_quaternion",
            {**default_params(QuaternionBplpo), "gain_refresh_steps": 1},
        ),
        ("bplpo quaternion, default (every 8)", "bplpo_quaternion", default_params(QuaternionBplpo)),
        ("mekf", "mekf", default_params(Mekf)),
    ]
    print(f"{args.trial.name}: {len(t):,} samples; gcc {' '.join(flags)}; {platform.processor() or platform.machine()}")
    for label, est, params in cases:
        pfile = tmp / f"{est}.params"
        p = nq.make_params(est, params)
        pfile.write_bytes(bytes(p)[: ctypes.sizeof(p)])
        out = tmp / "cg.out"
        run = subprocess.run(
            [
                "valgrind",
                "--tool=callgrind",
                f"--callgrind-out-file={out}",
                str(exe),
                str(pfile),
                str(data),
                str(len(t)),
            ],
            capture_output=True,
            text=True,
            check=True,
        )
        refreshes = int(run.stdout.split()[2])
        ann = subprocess.run(["callgrind_annotate", str(out)], capture_output=True, text=True, check=True).stdout
        total = int(re.search(r"([\d,]+) \(100.0%\)\s+PROGRAM TOTALS", ann).group(1).replace(",", ""))
        funcs = []
        for line in ann.splitlines():
            mm = re.match(r"\s*([\d,]+) \(\s*[\d.]+%\)\s+\S*quaternion\.c:(\S+)", line)
            if mm:
                funcs.append((mm.group(2), int(mm.group(1).replace(",", ""))))
        main_ir = sum(
            int(x.replace(",", "")) for x in re.findall(r"([\d,]+) \(\s*[\d.]+%\)\s+\S*harness\.c:main", ann)[:1]
        )
        print(
            f"\n{label}: {total - main_ir:,} instructions in the core ({(total - main_ir) / len(t):,.0f} per sample), "
            f"{refreshes:,} refreshes"
        )
        for name, ir in funcs:
            if ir / len(t) >= 20:
                per = (
                    f", {ir / refreshes:,.0f} per refresh"
                    if refreshes
                    and any(
                        k in name for k in ("value_matrix", "refresh", "observer_gain", "lu_solve", "block_columns")
                    )
                    else ""
                )
                print(f"  {name:40s} {ir / len(t):8,.0f} per sample{per}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
