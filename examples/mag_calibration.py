"""Calibrate a magnetometer from a recording, save the fit, and reuse it in another run.

    python examples/mag_calibration.py [--recording FILE] [--fit START:END]

The recording is a BROAD trial (by default the committed 60 s cut of trial 07, fast rotations through
most directions: a 3-D hard- and soft-iron fit needs the sensor turned through many directions, which
a ground vehicle that only turns in yaw never does). Run 1 fits ``mag_ellipsoid`` over the fit window
and saves the calibration as JSON; run 2 loads it and calibrates the whole recording. The check is out
of sample: the spread of the field magnitude after the fit window, before and after calibration.
(BROAD delivers its magnetometer already calibrated, so on BROAD the fit stays close to the identity;
a fit over too few directions, ``--fit 6:20`` say, is refused or generalises badly: try it.)
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from fusionkit.graph import parse_graph
from fusionkit.mcaplog import read_streams
from fusionkit.plugins import Registry
from fusionkit.runtime import run_graph

HERE = Path(__file__).resolve().parent
RECORDING = (
    HERE.parent / "tests" / "fixtures" / "broad" / "magcal" / "07_undisturbed_fast_rotation_B_20-80s_every10.hdf5"
)

GRAPH = """\
name: magcal
nodes:
  imu:
    plugin: broad
    params: {{path: {recording}}}
  magcal:
    plugin: mag_ellipsoid
    inputs: {{mag: imu.mag}}
    params: {params}
"""


def run(recording: Path, params: dict, log: Path | None, registry: Registry):
    graph = parse_graph(GRAPH.format(recording=recording, params=json.dumps(params)), registry, "magcal.yaml")
    return run_graph(graph, registry, log)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", type=Path, default=RECORDING, help="a BROAD trial (.hdf5 or .mat)")
    ap.add_argument("--fit", default="6:45", help="fit window START:END in s (default: most of the cut's movement)")
    args = ap.parse_args()
    if not args.recording.exists():
        print(
            f"skipped: no recording at {args.recording} (an installed copy of the examples has no test "
            "fixtures; pass --recording path/to/a/broad/trial.hdf5)"
        )
        return
    start, end = (float(x) for x in args.fit.split(":"))
    out = Path(tempfile.mkdtemp(prefix="fusionkit-magcal-"))
    saved = out / "magcal.json"
    registry = Registry.load()

    # run 1: fit over the window and save (the node outputs calibrated samples from the window's end on)
    summary = run(args.recording, {"fit_start": start, "fit_end": end, "save": str(saved)}, None, registry)
    fit = summary.fitted.get("magcal", {})
    print(f"fit over [{start:g}, {end:g}) s saved to {saved}")
    soft = np.array(fit["soft_iron"])
    print(
        f"  hard iron {np.round(fit['hard_iron_uT'], 2).tolist()} uT, soft-iron diagonal "
        f"{np.round(np.diag(soft), 3).tolist()}, field {fit['field_strength_uT']:.2f} uT, residual RMS "
        f"{fit['residual_rms_uT']:.3f} uT, direction coverage {fit['coverage']:.2f}, {fit['n']} samples"
    )

    # run 2: a new graph that loads the saved fit and calibrates every sample
    log = out / "calibrated.mcap"
    run(args.recording, {"load": str(saved)}, log, registry)
    streams = read_streams(log)
    raw, cal = streams["/imu/mag"], streams["/magcal/mag"]
    after = raw.t >= end
    norm_raw = np.linalg.norm(raw.values[after], axis=1)
    norm_cal = np.linalg.norm(cal.values[cal.t >= end], axis=1)  # a loaded fit calibrates every sample
    print(
        f"after the fit window ({after.sum()} samples): |m| = {norm_raw.mean():.2f} +- {norm_raw.std():.3f} uT raw, "
        f"{norm_cal.mean():.2f} +- {norm_cal.std():.3f} uT calibrated"
    )


if __name__ == "__main__":
    main()
