"""A source reading one BROAD trial (Laidig et al., Data 6(7):72, 2021), HDF5 or MATLAB .mat.

BROAD's IMU frame ``S`` is a z-up sensor frame: at rest, aligned with ENU, ``imu_acc`` is about
[0, 0, +9.81]. The body FRD frame is ``S`` turned 180 deg about its x axis, ``v_frd = Rx(pi) v_s``, and
the optical reference ``opt_quat`` (S relative to ENU) becomes FRD relative to NED by
:func:`fusionkit.frames.convert_attitude`. Both changes of frame are fixed rotations, so BROAD's error
metric (total, heading and inclination angles of ``q_est * inv(q_ref)``) is unchanged by them.

The reference keeps its NaN rows (marker occlusions) as NaN: the ``policy`` is applied to the sensor
streams only, so that an evaluation masks the same samples as the official one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import numpy as np

from .. import frames
from ..node import NodeContext, Param, Port, uncomputed
from ..records import ACCEL, ATTITUDE, GYRO, MAG, Chunk, diagnostics_type
from ._recorded import (
    BLOCK_ROWS_PARAM,
    DURATION_PARAM,
    POLICY_PARAM,
    RecordedSource,
    require_file,
    resolve_path,
    row_blocks,
)

MOVEMENT = diagnostics_type(
    "movement", ["moving"], doc="1 where BROAD evaluates errors (the movement phase of a trial), else 0"
)

# v_frd = SENSOR_TO_FRD v_s: 180 deg about the sensor's x axis takes z-up to z-down
SENSOR_TO_FRD = frames.FLU_TO_FRD

BROAD_FIELDS = ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement", "sampling_rate")


def load_broad(path: Path) -> dict[str, np.ndarray]:
    """The fields of a BROAD trial file as arrays: imu_* (N, 3), opt_quat (N, 4), movement (N,), sampling_rate.

    Reads HDF5 (sampling rate in the attribute ``sampling_rate``) or .mat v5 (a (1, 1) variable, and
    ``movement`` as (N, 1) uint8). Raises KeyError naming the file and the missing field.
    """
    with open(path, "rb") as fh:
        magic = fh.read(8)
    if magic == b"\x89HDF\r\n\x1a\n":
        out = _load_hdf5(path)
    else:
        out = _load_mat(path)
    n = out["imu_gyr"].shape[0]
    for name, width in (("imu_gyr", 3), ("imu_acc", 3), ("imu_mag", 3), ("opt_quat", 4)):
        if out[name].shape != (n, width):
            raise ValueError(f"{path}: field {name!r} has shape {out[name].shape}, expected ({n}, {width})")
    if out["movement"].shape != (n,):
        raise ValueError(f"{path}: field 'movement' has {out['movement'].shape[0]} rows, expected {n}")
    if not (np.isfinite(out["sampling_rate"]) and out["sampling_rate"] > 0):
        raise ValueError(f"{path}: sampling_rate {out['sampling_rate']!r} is not a positive number of Hz")
    return out


def broad_blocks(path: Path, rows: int, fields: tuple[str, ...] = BROAD_FIELDS[:-1], scratch: tuple[str, ...] = ()):
    """``(n, sampling_rate, blocks)``: the trial's row count, rate, and an iterator of its ``fields`` in blocks
    of ``rows`` rows (dicts as :func:`load_broad`'s without ``sampling_rate``).

    An HDF5 trial is read by slices (only a block in memory, and only the fields asked for) into new arrays,
    except the ``scratch`` fields: those of a float64 dataset are read into one array per field that the next
    block overwrites (for a caller that has made what it keeps of them by then: no fresh memory per block); a
    .mat file is loaded whole (MATLAB v5 cannot be read in parts) and handed out in blocks, views of it. Every
    field's shape is checked first, as :func:`load_broad` does.
    """
    with open(path, "rb") as fh:
        magic = fh.read(8)
    if magic != b"\x89HDF\r\n\x1a\n":
        d = load_broad(path)
        n = d["imu_gyr"].shape[0]
        return n, d["sampling_rate"], ({k: d[k][a:b] for k in fields} for a, b in row_blocks(n, rows))
    from ..optional import require

    h5py = require("h5py", "reading a BROAD trial in HDF5 (.hdf5)")
    f = h5py.File(path, "r")
    try:
        for name in BROAD_FIELDS[:-1]:
            if name not in f:
                raise KeyError(f"{path}: no dataset {name!r}; a BROAD trial has {', '.join(BROAD_FIELDS)}")
        rate = _hdf5_rate(f, path)
        n = f["imu_gyr"].shape[0] if f["imu_gyr"].ndim == 2 else -1
        for name, width in (("imu_gyr", 3), ("imu_acc", 3), ("imu_mag", 3), ("opt_quat", 4)):
            if f[name].shape != (n, width):
                raise ValueError(f"{path}: field {name!r} has shape {f[name].shape}, expected ({n}, {width})")
        mv = f["movement"]
        if int(np.prod(mv.shape)) != n or (mv.ndim == 2 and mv.shape[1] != 1) or mv.ndim > 2:
            raise ValueError(f"{path}: field 'movement' has shape {mv.shape}, expected ({n},) or ({n}, 1)")
        if not (np.isfinite(rate) and rate > 0):
            raise ValueError(f"{path}: sampling_rate {rate!r} is not a positive number of Hz")
    except Exception:
        f.close()
        raise

    def blocks():
        with f:
            kept = {name: np.empty((min(rows, n), *f[name].shape[1:])) for name in fields if name in scratch}
            for a, b in row_blocks(n, rows):
                # each dataset opened per block: h5py Dataset objects kept open across the blocks raised the
                # peak memory of a ten-hour run from 118 to 154 MB (VmHWM)
                out = {name: _read_rows(f[name], a, b, kept.get(name)) for name in fields}
                if "movement" in out:
                    out["movement"] = out["movement"].reshape(-1)
                yield out

    return n, rate, blocks()


def _read_rows(ds, a: int, b: int, into: np.ndarray | None = None) -> np.ndarray:
    """Rows ``a:b`` of an HDF5 dataset as a float64 array: a new one, or the first rows of ``into`` (an array of
    at least ``b - a`` rows). A float64 dataset is read straight into an uninitialised array (h5py's slicing
    zeroes its array before reading into it, a pass over every block); any other type is converted by numpy
    into a new array, as :func:`load_broad` converts it."""
    if ds.dtype != np.float64:
        return np.asarray(ds[a:b], float)
    out = np.empty((b - a, *ds.shape[1:])) if into is None else into[: b - a]
    ds.read_direct(out, np.s_[a:b])
    return out


def _hdf5_rate(f, path: Path) -> float:
    if "sampling_rate" in f.attrs:
        rate = f.attrs["sampling_rate"]
    elif "sampling_rate" in f:
        rate = f["sampling_rate"][()]
    else:
        raise KeyError(f"{path}: no attribute 'sampling_rate' (Hz)")
    return float(np.asarray(rate).reshape(-1)[0])


def _load_hdf5(path: Path) -> dict[str, np.ndarray]:
    from ..optional import require

    h5py = require("h5py", "reading a BROAD trial in HDF5 (.hdf5)")

    with h5py.File(path, "r") as f:
        out: dict[str, Any] = {}
        for name in BROAD_FIELDS[:-1]:
            if name not in f:
                raise KeyError(f"{path}: no dataset {name!r}; a BROAD trial has {', '.join(BROAD_FIELDS)}")
            out[name] = np.asarray(f[name][()])
        rate = _hdf5_rate(f, path)
    out = {k: np.asarray(v, float) for k, v in out.items()}  # float64 datasets are not copied again
    out["movement"] = out["movement"].reshape(-1)
    out["sampling_rate"] = rate
    return out


def _load_mat(path: Path) -> dict[str, np.ndarray]:
    import scipy.io

    try:
        m = scipy.io.loadmat(path)
    except NotImplementedError:
        # MATLAB v7.3 files are HDF5 underneath; the shared BROAD .mat files are v5
        raise ValueError(f"{path}: a MATLAB v7.3 file; save it as v7 or use the HDF5 trial") from None
    out: dict[str, Any] = {}
    for name in BROAD_FIELDS:
        if name not in m:
            raise KeyError(f"{path}: no variable {name!r}; a BROAD trial has {', '.join(BROAD_FIELDS)}")
        out[name] = np.asarray(m[name], float)
    out["movement"] = out["movement"].reshape(-1)
    out["sampling_rate"] = float(out["sampling_rate"].reshape(-1)[0])
    return out


def broad_sensor_to_frd(v_sensor, in_place: bool = False) -> np.ndarray:
    """BROAD sensor-frame vectors (z up) as body FRD vectors, shape (n, 3); same unit. ``in_place``: a float64
    array the caller owns may be turned into the result (:func:`fusionkit.frames.rotate_vectors`)."""
    return frames.rotate_vectors(SENSOR_TO_FRD, v_sensor, in_place)


def broad_quat_to_ned_frd(q_enu_sensor) -> np.ndarray:
    """BROAD ``opt_quat`` (sensor relative to ENU, scalar first) as body FRD relative to NED, (n, 4)."""
    return frames.convert_attitude(q_enu_sensor, frames.ENU_TO_NED, SENSOR_TO_FRD)


def occluded_rows(q: np.ndarray) -> np.ndarray:
    """Rows of ``opt_quat`` (n, 4) that are no attitude: a NaN or inf, or a zero (or underflowing) norm."""
    s = np.einsum("ij,ij->i", q, q)
    return ~((s > 0.0) & (s < np.inf))


def reference_values(q: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """ATTITUDE rows of BROAD ``opt_quat`` (n, 4); the ``occluded`` rows (:func:`occluded_rows`) all NaN."""
    if not occluded.any():
        return frames.attitude_values(broad_quat_to_ned_frd(q))
    ref = np.full((q.shape[0], 7), np.nan)
    # each row converted on its own: the others as the whole block's conversion gives them, bit for bit
    ref[~occluded] = frames.attitude_values(broad_quat_to_ned_frd(q[~occluded]))
    return ref


class BroadSource(RecordedSource):
    """One BROAD trial: gyro, accel, mag in body FRD, the optical reference and the movement flag."""

    name = "broad"
    summary = "A BROAD benchmark trial (HDF5 or .mat): IMU streams, optical reference, movement phase."
    params = (
        Param("path", "path", io="read", doc="the trial file, .hdf5 or .mat"),
        POLICY_PARAM,
        DURATION_PARAM,
        BLOCK_ROWS_PARAM,
    )
    outputs = (
        Port("gyro", "gyro", doc="angular rate, rad/s, body FRD"),
        Port("accel", "accel", doc="specific force, m/s^2, body FRD"),
        Port("mag", "mag", doc="magnetic flux density, uT, body FRD"),
        Port("reference", "attitude", doc="optical reference, body FRD relative to NED; NaN while occluded"),
        Port("movement", "movement", doc="1 during the movement phase, where errors are evaluated"),
    )
    record_types = (MOVEMENT,)

    def __init__(self, params: Mapping[str, Any], ctx: NodeContext) -> None:
        super().__init__(params, ctx)
        self.path = require_file(resolve_path(self.p["path"], ctx), "BROAD trial")
        # the movement flag is read only when something reads it; the reference always (its NaN rows are counted)
        fields = tuple(f for f in BROAD_FIELDS[:-1] if f != "movement" or ctx.wants("movement"))
        # the optical quaternions are only read to make the reference (new arrays) and count its occluded rows
        n, self.sampling_rate, blocks = broad_blocks(self.path, self.p["block_rows"], fields, scratch=("opt_quat",))
        self._set_blocks(
            self._convert(blocks),
            sanitized=("gyro", "accel", "mag"),
            end_time=(n - 1) / self.sampling_rate if n else 0.0,
        )

    def _convert(self, blocks):
        """Each block of raw fields as the node's streams; counts the occluded reference rows kept.

        The reference and the movement flag, which no estimator reads, are converted only when the run reads
        them (a log, a tap, a wire; :attr:`NodeContext.consumed`); otherwise their records keep their times
        and counts, with uncomputed values. The sensor streams are always converted: they are sanitised,
        which counts what it drops.
        """
        start = 0
        want_ref, want_mv = self.ctx.wants("reference"), self.ctx.wants("movement")
        for d in blocks:
            n = d["imu_gyr"].shape[0]
            t = np.arange(start, start + n) / self.sampling_rate
            start += n
            occluded = occluded_rows(d["opt_quat"])
            self.ctx.count("reference.nan_kept", int(np.count_nonzero(occluded)))
            # float64 arrays of the right shapes by construction; one time array for the five streams (so
            # that the windows' time slices are shared too). An HDF5 block's arrays are new ones, read for this
            # block only: they become the FRD streams themselves (no second array); a .mat trial's blocks are
            # views of the loaded file, converted into new arrays
            gyr, acc, mag = d["imu_gyr"], d["imu_acc"], d["imu_mag"]
            yield {
                "gyro": Chunk.of_arrays(GYRO, t, broad_sensor_to_frd(gyr, gyr.flags.owndata)),
                "accel": Chunk.of_arrays(ACCEL, t, broad_sensor_to_frd(acc, acc.flags.owndata)),
                "mag": Chunk.of_arrays(MAG, t, broad_sensor_to_frd(mag, mag.flags.owndata)),
                "reference": Chunk.of_arrays(
                    ATTITUDE, t, reference_values(d["opt_quat"], occluded) if want_ref else uncomputed(n, 7)
                ),
                "movement": Chunk.of_arrays(
                    MOVEMENT, t, (d["movement"] != 0).astype(float).reshape(-1, 1) if want_mv else uncomputed(n, 1)
                ),
            }

    def state_metadata(self) -> dict[str, Any]:
        return {"file": str(self.path), "sampling_rate_hz": self.sampling_rate}
