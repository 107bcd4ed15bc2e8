"""Benchmark an estimator against VQF on BROAD trials with `fusionkit batch` and `fusionkit eval`.

    python examples/broad_vs_vqf.py [--data FOLDER] [--estimator mekf] [--out FOLDER]

Without --data the committed cuts in tests/fixtures/broad run (two trials of a few seconds each: a
smoke test of the workflow, not a benchmark). With ``--data ../shared/data/broad`` (the BROAD
recordings, Laidig et al. 2021) every trial there runs. Both estimators see the same gyro (bias
removed over the initial rest), accelerometer and magnetometer; the score is BROAD's own (total,
heading and inclination RMSE over the movement phase). VQF comes from plugins/fusionkit-peers.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
FIXTURES = HERE.parent / "tests" / "fixtures" / "broad"

GRAPH = """\
name: broad_vs_vqf
nodes:
  imu:
    plugin: broad
    params: {{path: {first}}}
  gyro_cal:
    plugin: gyro_bias
    inputs: {{gyro: imu.gyro, accel: imu.accel}}
    params: {{mode: given, window_start: 0 s, window_end: {rest} s}}
  {estimator}:
    plugin: {estimator}
    inputs: {{gyro: gyro_cal.gyro, accel: imu.accel, mag: imu.mag}}
  vqf:
    plugin: vqf
    inputs: {{gyro: gyro_cal.gyro, accel: imu.accel, mag: imu.mag}}
"""


def fusionkit(*args: str) -> str:
    """Run one fusionkit command as a user would, and return what it printed."""
    res = subprocess.run([sys.executable, "-m", "fusionkit", *args], capture_output=True, text=True)
    if res.returncode != 0:
        sys.exit(f"fusionkit {' '.join(args)} failed:\n{res.stderr}")
    return res.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, help="a folder of BROAD trials (.hdf5 or .mat); default: the test fixtures")
    ap.add_argument("--estimator", default="mekf", help="the estimator to compare with vqf (mekf, bplpo, ...)")
    ap.add_argument("--out", type=Path, help="the batch folder (default: a temporary one)")
    args = ap.parse_args()

    if args.data is None and not FIXTURES.is_dir():
        print(
            f"skipped: no --data folder given and no test fixtures at {FIXTURES} (an installed copy of the "
            "examples has none; pass --data path/to/broad)"
        )
        return
    folder = args.data or FIXTURES
    trials = sorted(p for p in folder.iterdir() if p.suffix in (".hdf5", ".mat"))
    if not trials:
        sys.exit(f"no BROAD trials (.hdf5, .mat) in {folder}")
    out = args.out or Path(tempfile.mkdtemp(prefix="fusionkit-broad-"))
    # every BROAD trial starts at rest; the fixture cuts have 2 s of it, the full trials at least 20 s
    rest = 1.5 if args.data is None else 20.0
    config = out / "broad_vs_vqf.yaml"
    out.mkdir(parents=True, exist_ok=True)
    config.write_text(GRAPH.format(first=trials[0], rest=rest, estimator=args.estimator))

    # one run per trial (in parallel worker processes), each evaluated; resumable into the same folder
    pattern = str(folder / "[0-9]*")  # BROAD's trial files are numbered; the folder also holds LICENSE
    print(
        fusionkit(
            "batch", str(config), "--inputs", pattern, "--input-param", "imu.path", "--out", str(out / "batch"), "-q"
        )
    )
    # the per-trial evaluation of one run, with its BROAD metric table
    first_log = sorted((out / "batch" / "runs").glob("*.mcap"))[-1]
    print(fusionkit("eval", str(first_log), "--no-plots", "--out", str(out / "eval")))


if __name__ == "__main__":
    main()
