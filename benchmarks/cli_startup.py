"""CLI start-up time: `fusionkit --version` and `fusionkit plugins`, repeated, against bare interpreters.

Usage: python benchmarks/cli_startup.py [--runs 20]. Prints a markdown table (wall time of each child
process: min, median, max over the runs, and its CPU time, interleaved so that load changes hit every command alike) and
the ten slowest imports of `fusionkit plugins` from `python -X importtime`.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import datetime, UTC

COMMANDS = {
    "python -c pass": [sys.executable, "-c", "pass"],
    "python -c 'import numpy'": [sys.executable, "-c", "import numpy"],
    "fusionkit --version": [sys.executable, "-m", "fusionkit", "--version"],
    "fusionkit plugins": [sys.executable, "-m", "fusionkit", "plugins"],
    "fusionkit plugins, no kept listing": [sys.executable, "-m", "fusionkit", "plugins"],
}
# the listing kept between runs (fusionkit.plugin_cache) in a folder of this benchmark's; the warm-up run
# writes it. The last command turns it off: what a first listing, or one after a plugin changed, costs.
CACHE = tempfile.mkdtemp(prefix="fk_startup_cache_")
ENVS = {"fusionkit plugins, no kept listing": {"FUSIONKIT_NO_PLUGIN_CACHE": "1"}}


# as an installed package runs: with its bytecode cache (the warm-up run writes it). Without one, every
# start compiles ~60 modules (PYTHONDONTWRITEBYTECODE=1 in this machine's sessions: +0.35 s CPU).
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"} | {"FUSIONKIT_CACHE_DIR": CACHE}


def wall(cmd: list[str], extra: dict | None = None) -> tuple[float, float]:
    """(wall s, user + system CPU s) of one child process."""
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV | (extra or {}))
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode:
        raise SystemExit(f"{cmd} failed ({p.returncode})")
    return time.perf_counter() - t0, ru.ru_utime + ru.ru_stime


def slowest_imports(n: int = 10) -> list[tuple[int, str]]:
    r = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "fusionkit", "plugins"],
        capture_output=True,
        text=True,
        check=True,
        env=ENV | {"FUSIONKIT_NO_PLUGIN_CACHE": "1"},
    )
    rows = []
    for line in r.stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            _, cum, name = line[len("import time:") :].split("|")
            if cum.strip().isdigit():
                rows.append((int(cum), name.rstrip()))
    top = [r for r in rows if not r[1].startswith("   ")]  # top-level imports only (no nesting)
    return sorted(top, reverse=True)[:n]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    args = ap.parse_args()
    for k, cmd in COMMANDS.items():  # warm the file cache (and write the kept listing)
        wall(cmd, ENVS.get(k))
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in COMMANDS}
    for _ in range(args.runs):
        for k, cmd in COMMANDS.items():
            times[k].append(wall(cmd, ENVS.get(k)))
    print(
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.processor() or platform.machine()}, "
        f"nproc {os.cpu_count()}, Python {platform.python_version()}, load average {os.getloadavg()}"
    )
    print(f"`python benchmarks/cli_startup.py --runs {args.runs}`\n")
    print("| command | wall min s | wall median s | wall max s | CPU (user+sys) median s |\n|---|---:|---:|---:|---:|")
    for k, ts in times.items():
        w = [a for a, _ in ts]
        print(
            f"| `{k}` | {min(w):.3f} | {statistics.median(w):.3f} | {max(w):.3f} | "
            f"{statistics.median(b for _, b in ts):.3f} |"
        )
    print(
        "\nSlowest top-level imports of `fusionkit plugins` without a kept listing (`python -X importtime`, "
        "cumulative us):\n"
    )
    for us, name in slowest_imports():
        print(f"- {name.strip()}: {us:,} us")


if __name__ == "__main__":
    try:
        main()
    finally:
        shutil.rmtree(CACHE, ignore_errors=True)
