"""Cost of one BPLPO observer gain: the dense KKT solve against the structured block recursion.

For the AHRS sizes (l = 3 states, e = 3 or 4 measurements) and every N in {1, 2, 3, 4, 6, 8},
M in {1, 2, 3, 4}, measures the median wall time per gain of

* ``observer_gain(..., method="dense")`` and ``observer_gain(..., method="structured")``: the full call
  the estimators make every step (argument checks, W = Gw Qw Gw^T, Rv^-1, the solve, L);
* the solver cores alone: ``lq._value_matrix_constant`` (template scatter + KKT solve + value
  extraction) and ``lq._value_matrix_structured`` (Pade polynomial + N block solves), on the same data;

and writes them as Markdown (default ``benchmarks/gain_cost.md``) with the KKT size, the structured
solve sizes, flop estimates (formulas in :func:`dense_flops` and :func:`structured_flops`) and the
largest relative difference between the two methods' Sigma and L.

Timing: each call is timed alone (``time.perf_counter_ns``) and the dense and structured calls of one
cell are interleaved, so that the load of the shared machine (reported in the header with ``uptime``
before and after) hits both alike; the table gives the median over all calls of a cell. The number of
calls per cell adapts to a time budget (``--budget`` seconds per method and cell, at least
``--min-calls``).

BLAS threads: by default the measurement runs twice, in this process (the BLAS threading the
environment gives, which is what the estimators get) and in a child process with
``OPENBLAS_NUM_THREADS=1``. On the shared 2-core machine OpenBLAS's threaded path turned a 120 x 120
dense KKT solve of a non-contiguous view (``_value_matrix_constant`` solves ``KR[:, :size]``) from
about 0.25 ms into about 100 ms; the single-threaded table shows the algorithmic cost.
``--no-single-thread`` skips the second run.

Usage::

    nice -n 10 python3 benchmarks/gain_cost.py                  # writes benchmarks/gain_cost.md
    python3 benchmarks/gain_cost.py --budget 0.05 --md /tmp/gain_cost.md   # a quick look
"""

from __future__ import annotations

import argparse
import datetime as _dt
import functools
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import scipy

from fusionkit.math import lq

L_STATES = 3
N_VALUES = (1, 2, 3, 4, 6, 8)
M_VALUES = (1, 2, 3, 4)
E_VALUES = (4, 3)


# ------------------------------------------------------------------------------------------------
# the AHRS problem (design note section 1), at a tilted, rotating attitude so that F is full
# ------------------------------------------------------------------------------------------------


def ahrs_case(e: int) -> tuple[np.ndarray, ...]:
    """(F, H, Gw, Qw, Rv, Sigma0, T_sliding): Euler-kinematics Jacobian at phi = 0.3, theta = -0.2,
    omega = (0.1, 0.4, -0.3) rad/s; `vector` (e = 4) or `angles` (e = 3) measurement model; paper Q, R."""
    phi, theta, w = 0.3, -0.2, np.array([0.1, 0.4, -0.3])
    a = w[1] * math.cos(phi) - w[2] * math.sin(phi)
    b = w[1] * math.sin(phi) + w[2] * math.cos(phi)
    c = math.cos(theta)
    F = np.array([[a * math.tan(theta), b / c**2, 0.0], [-b, 0.0, 0.0], [a / c, b * math.sin(theta) / c**2, 0.0]])
    if e == 4:
        g = 9.81
        H = np.array(
            [
                [0.0, -g * c, 0.0],
                [g * c * math.cos(phi), -g * math.sin(theta) * math.sin(phi), 0.0],
                [-g * c * math.sin(phi), -g * math.sin(theta) * math.cos(phi), 0.0],
                [0.0, 0.0, 1.0],
            ]
        )
        Rv = np.diag([0.05, 0.05, 0.05, 0.5])
    else:
        H, Rv = np.eye(3), np.diag([0.9, 0.9, 0.5])
    Gw, Qw = np.eye(3), np.diag([1.1e-3, 1.1e-3, 1.6e-1])
    Sigma0 = np.diag([0.02, 0.02, 0.1]) + 0.001
    return F, H, Gw, Qw, Rv, Sigma0


def horizon(N: int, M: int) -> float:
    """The recursive mode's T = dt = 0.02 s at N = 1; a 1 s sliding horizon otherwise."""
    return 0.02 if N == 1 else 1.0


# ------------------------------------------------------------------------------------------------
# flop models (multiply and add counted separately; O(n^2) copies ignored)
# ------------------------------------------------------------------------------------------------


def kkt_size(l: int, e: int, N: int, M: int) -> int:
    return (2 * l + e) * N * M


def dense_flops(l: int, e: int, N: int, M: int) -> float:
    """LU of the n x n KKT matrix (2/3 n^3), forward and back substitution for l right-hand sides
    (2 n^2 l), value extraction R^T z (2 n l^2). Design note: 1.7e5 at (3, 2), 8e3 at (1, 2), e = 4."""
    n = kkt_size(l, e, N, M)
    return 2.0 / 3.0 * n**3 + 2.0 * n**2 * l + 2.0 * n * l**2


def structured_flops(l: int, e: int, N: int, M: int) -> float:
    """H^T Rv^-1 H from H^T Rv^-1 (2 l^2 e); Y scaling (4 l^2); Pade polynomial: M - 1 products of
    2l x 2l (2 (2l)^3 each) and scaled sums (2 (2l)^2 each, plus 2 (2l)^2 for Np, -Nm); per block: the
    2l x l product Nm_lam V (4 l^3) and sum (2 l^2), LU of 2l (2/3 (2l)^3), l right-hand sides
    (2 (2l)^2 l), symmetrisation (2 l^2)."""
    l2 = 2 * l
    pade = (M - 1) * (2.0 * l2**3 + 2.0 * l2**2) + 2.0 * l2**2
    block = 4.0 * l**3 + 2.0 * l**2 + 2.0 / 3.0 * l2**3 + 2.0 * l2**2 * l + 2.0 * l**2
    return 2.0 * l * l * e + 4.0 * l * l + pade + N * block


# ------------------------------------------------------------------------------------------------
# timing
# ------------------------------------------------------------------------------------------------


def interleaved_medians(funcs: list, budget: float, min_calls: int, max_calls: int) -> list[float]:
    """Median seconds per call of each function, calling them in turn (one call each per round)."""
    for f in funcs:  # warm-up: caches (template, basis, LAPACK workspace)
        f()
    samples: list[list[int]] = [[] for _ in funcs]
    spent = [0] * len(funcs)
    rounds = 0
    while rounds < max_calls and (rounds < min_calls or min(spent) < budget * 1e9):
        for i, f in enumerate(funcs):
            t0 = time.perf_counter_ns()
            f()
            dt = time.perf_counter_ns() - t0
            samples[i].append(dt)
            spent[i] += dt
        rounds += 1
    return [float(np.median(s)) * 1e-9 for s in samples]


def command_output(cmd: list[str]) -> str:
    try:
        return subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unavailable"


def cpu_model() -> str:
    for line in command_output(["lscpu"]).splitlines():
        if line.lower().startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


# ------------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------------


def measure(args: argparse.Namespace) -> list[dict]:
    rows = []
    l = L_STATES
    for e in E_VALUES:
        F, H, Gw, Qw, Rv, Sigma0 = ahrs_case(e)
        # the cores' inputs, prepared as observer_gain prepares them
        W = Gw @ Qw @ Gw.T
        W = 0.5 * (W + W.T)
        Rinv = np.linalg.inv(Rv)
        GRG = H.T @ Rinv @ H
        for N in N_VALUES:
            for M in M_VALUES:
                T = horizon(N, M)
                gd = lq.observer_gain(F, H, Gw, Qw, Rv, Sigma0, T, N, M, method="dense")
                gs = lq.observer_gain(F, H, Gw, Qw, Rv, Sigma0, T, N, M, method="structured")
                data = (F, H, Gw, Qw, Rv, Sigma0, T, N, M)
                t_full_d, t_full_s = interleaved_medians(
                    [
                        functools.partial(lq.observer_gain, *data, method="dense"),
                        functools.partial(lq.observer_gain, *data, method="structured"),
                    ],
                    args.budget,
                    args.min_calls,
                    args.max_calls,
                )
                t_core_d, t_core_s = interleaved_medians(
                    [
                        functools.partial(lq._value_matrix_constant, F.T, H.T, W, Rv, Sigma0, N, M, T),
                        functools.partial(lq._value_matrix_structured, F.T, GRG, W, Sigma0, N, M, T),
                    ],
                    args.budget,
                    args.min_calls,
                    args.max_calls,
                )
                rows.append(
                    {
                        "e": e,
                        "N": N,
                        "M": M,
                        "T": T,
                        "kkt": kkt_size(l, e, N, M),
                        "flops_d": dense_flops(l, e, N, M),
                        "flops_s": structured_flops(l, e, N, M),
                        "full_d": t_full_d,
                        "full_s": t_full_s,
                        "core_d": t_core_d,
                        "core_s": t_core_s,
                        "diff": max(rel(gs.Sigma, gd.Sigma), rel(gs.L, gd.L)),
                    }
                )
                print(
                    f"e={e} N={N} M={M}: full {t_full_d * 1e6:9.1f} / {t_full_s * 1e6:7.1f} us, "
                    f"core {t_core_d * 1e6:9.1f} / {t_core_s * 1e6:7.1f} us, diff {rows[-1]['diff']:.1e}",
                    file=sys.stderr,
                )
    return rows


def us(t: float) -> str:
    return f"{t * 1e6:.1f}" if t < 1e-3 else f"{t * 1e6:.0f}"


def table(rows: list[dict], e: int) -> list[str]:
    out = [
        (
            "| N | M | KKT | dense flops | structured flops | full dense us | full structured us | full speed-up "
            "| core dense us | core structured us | core speed-up | diff |"
        ),
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in (r for r in rows if r["e"] == e):
        out.append(
            f"| {r['N']} | {r['M']} | {r['kkt']} | {r['flops_d']:.2g} | {r['flops_s']:.2g} "
            f"| {us(r['full_d'])} | {us(r['full_s'])} | {r['full_d'] / r['full_s']:.1f} "
            f"| {us(r['core_d'])} | {us(r['core_s'])} | {r['core_d'] / r['core_s']:.1f} | {r['diff']:.1e} |"
        )
    return out + [""]


def summary(rows: list[dict]) -> list[str]:
    out = []
    for (N, M), name in (
        ((1, 2), "recursive mode (1, 2)"),
        ((3, 2), "sliding mode (3, 2)"),
        ((max(N_VALUES), max(M_VALUES)), f"largest ({max(N_VALUES)}, {max(M_VALUES)})"),
    ):
        for e in E_VALUES:
            r = next(r for r in rows if (r["N"], r["M"], r["e"]) == (N, M, e))
            out.append(
                f"- {name}, e = {e}: full call {us(r['full_d'])} us dense, {us(r['full_s'])} us structured "
                f"({r['full_d'] / r['full_s']:.1f}x); core {us(r['core_d'])} us against {us(r['core_s'])} us "
                f"({r['core_d'] / r['core_s']:.1f}x); flops {r['flops_d']:.2g} against {r['flops_s']:.2g}; "
                f"diff {r['diff']:.1e}."
            )
    return out + [""]


def markdown(rows: list[dict], header: dict, rows_1t: list[dict] | None) -> str:
    out = [
        "# Cost of one BPLPO observer gain: dense KKT against the structured recursion",
        "",
        "Generated by `benchmarks/gain_cost.py`; every number below was measured or computed by that script.",
        "",
        f"- command: `{header['command']}`",
        f"- machine: {header['cpu']}, {header['cores']} cores (shared with other engineers' jobs)",
        f"- date (UTC): {header['start']} to {header['end']}",
        f"- load (`uptime`) before: {header['load_before']}",
        f"- load (`uptime`) after: {header['load_after']}",
        f"- Python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}",
        (
            f"- timing: median of single calls, dense and structured interleaved; budget {header['budget']} s "
            f"per method and cell, {header['min_calls']} to {header['max_calls']} calls"
        ),
        "",
        "Problem: l = 3 Euler-angle states, the `vector` (e = 4) and `angles` (e = 3) measurement models,",
        "the paper's Q and R, F and H at roll 0.3 rad, pitch -0.2 rad, rates (0.1, 0.4, -0.3) rad/s.",
        "T = 0.02 s (the recursive mode's dt) for N = 1, T = 1 s (sliding) for N > 1.",
        "",
        "Columns: *KKT* is the dense system's size (2l + e) N M; the structured solver does N solves of",
        "size 2l = 6 (plus M - 1 products of 6 x 6 matrices), whatever e. *flops* from the models in the",
        "script (LU 2/3 n^3 and substitutions for the dense path). *full* is `observer_gain` as the",
        "estimators call it (argument checks, W, Rv^-1 and L included, the same for both methods); *core*",
        "is the value-matrix solver alone. *diff* is the largest relative (Frobenius) difference of",
        "Sigma and L between the methods.",
        "",
    ]
    blas = header["blas_threads"]
    for e in E_VALUES:
        out += [f"## e = {e}, BLAS threads as in the environment (OPENBLAS_NUM_THREADS={blas})", ""] + table(rows, e)
    out += ["## Summary (BLAS threads as in the environment)", ""] + summary(rows)
    if rows_1t is not None:
        for e in E_VALUES:
            out += [f"## e = {e}, OPENBLAS_NUM_THREADS=1 (child process)", ""] + table(rows_1t, e)
        out += ["## Summary (OPENBLAS_NUM_THREADS=1)", ""] + summary(rows_1t)
    worst = max(r["diff"] for r in rows + (rows_1t or []))
    out += ["", f"Largest difference between the methods over the table: {worst:.1e} (relative).", ""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--md",
        type=Path,
        default=Path(__file__).with_name("gain_cost.md"),
        help="Markdown output (default: benchmarks/gain_cost.md)",
    )
    parser.add_argument("--budget", type=float, default=0.25, help="seconds per method and cell")
    parser.add_argument("--min-calls", type=int, default=15)
    parser.add_argument("--max-calls", type=int, default=3000)
    parser.add_argument(
        "--no-single-thread", action="store_true", help="skip the second measurement with OPENBLAS_NUM_THREADS=1"
    )
    parser.add_argument("--rows-json", type=Path, help=argparse.SUPPRESS)  # child mode: rows only
    args = parser.parse_args(argv)
    if args.rows_json is not None:
        args.rows_json.write_text(json.dumps(measure(args)))
        return 0
    header = {
        "command": "python3 " + " ".join([Path(sys.argv[0]).as_posix()] + (sys.argv[1:] if argv is None else argv)),
        "cpu": cpu_model(),
        "cores": command_output(["nproc"]),
        "start": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S"),
        "load_before": command_output(["uptime"]),
        "budget": args.budget,
        "min_calls": args.min_calls,
        "max_calls": args.max_calls,
        "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
    }
    rows = measure(args)
    rows_1t = None
    if not args.no_single_thread:
        # OPENBLAS_NUM_THREADS is read when numpy loads, hence a child process
        child_json = args.md.with_suffix(".rows.json")
        cmd = [
            sys.executable,
            __file__,
            "--rows-json",
            str(child_json),
            "--budget",
            str(args.budget),
            "--min-calls",
            str(args.min_calls),
            "--max-calls",
            str(args.max_calls),
        ]
        subprocess.run(cmd, check=True, env=dict(os.environ, OPENBLAS_NUM_THREADS="1"))
        rows_1t = json.loads(child_json.read_text())
        child_json.unlink()
    header["end"] = _dt.datetime.now(_dt.UTC).strftime("%H:%M:%S")
    header["load_after"] = command_output(["uptime"])
    args.md.write_text(markdown(rows, header, rows_1t))
    print(f"wrote {args.md}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
