"""Run a config from Python and read the result: the paper's simulated test 1, shortened.

    python examples/run_from_python.py [--duration SECONDS] [--out FOLDER]

The config is the packaged ``paper_test1`` (``fusionkit configs`` lists the packaged ones); ``--set``
style overrides shorten it. The run writes an MCAP log; the script reads the estimators' attitude
channels back and computes each one's heading error against the simulated truth itself, then asks
fusionkit's evaluation for the same statistics.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from fusionkit.evaluate import evaluate_run, result_markdown
from fusionkit.mcaplog import read_streams
from fusionkit.packaged import resolve_config
from fusionkit.runtime import run_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=360.0, help="simulated seconds (the paper's run: 580)")
    ap.add_argument("--out", type=Path, default=None, help="folder for the log (default: a temporary one)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="fusionkit-example-"))
    log = out / "paper_test1.mcap"

    # the config fits its heading swing table over 240 s of driving from the first GPS fix: keep
    # --duration above about 300 s, or the heading stays uncalibrated (the run summary says so)
    overrides = [f"sim.duration={args.duration} s"]
    summary = run_config(resolve_config("paper_test1"), log, overrides)
    print(summary.text())

    streams = read_streams(log)  # "/node/port" -> Chunk (t, values, column names)
    truth = streams["/sim/reference"]
    for name in ("bplpo", "ekf"):
        att = streams[f"/{name}/attitude"]
        heading_true = np.interp(att.t, truth.t, np.unwrap(truth.col("heading")))
        err = np.angle(np.exp(1j * (att.col("heading") - heading_true)))
        late = att.t >= 55.0  # after the stationary alignment
        print(
            f"{name}: {len(att)} attitude records; heading error after 55 s: RMS "
            f"{np.degrees(np.sqrt(np.mean(err[late] ** 2))):.2f} deg"
        )

    print(result_markdown(evaluate_run(log, ["55:"])))


if __name__ == "__main__":
    main()
