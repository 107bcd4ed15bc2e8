"""Writers of evaluation results: Markdown, CSV and JSON files, and PNG plots.

Plots are drawn on matplotlib's Agg canvas directly (``matplotlib.figure.Figure`` with
``FigureCanvasAgg``), never through pyplot, so importing this module changes no global backend and works
without a display, in worker processes too. Angles in files and plots are in degrees.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .evaluate import (
    ANGLES,
    STATS_COLUMNS,
    AttitudeComparison,
    EvalResult,
    EvaluationError,
    evaluate_run,
    result_markdown,
    stats_rows,
    topic_parts,
)
from .records import Chunk

# ------------------------------------------------------------------------------------------- writers


def to_jsonable(obj: Any) -> Any:
    """``obj`` with numpy values as Python ones, NaN and inf as None (JSON has neither), paths as strings."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _replace_atomically(path: Path, write, binary: bool = False) -> Path:
    """Write through a temporary file and rename it, so a reader never sees half a file (interrupted runs)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") if binary else open(tmp, "w", newline="", encoding="utf-8") as fh:
            write(fh)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_json(path: str | Path, obj: Any) -> Path:
    """``obj`` as indented JSON (NaN written as null), replaced atomically."""
    text = json.dumps(to_jsonable(obj), indent=2, allow_nan=False)
    return _replace_atomically(Path(path), lambda fh: fh.write(text + "\n"))


def write_bytes(path: str | Path, data: bytes) -> Path:
    """A binary file (a batch member's log that travelled back from its worker), replaced atomically."""
    return _replace_atomically(Path(path), lambda fh: fh.write(data), binary=True)


def write_text(path: str | Path, text: str) -> Path:
    """A text (Markdown) file, replaced atomically."""
    return _replace_atomically(Path(path), lambda fh: fh.write(text))


def write_csv(path: str | Path, rows: Iterable[Mapping[str, Any]], columns: Sequence[str]) -> Path:
    """Rows as CSV with the given columns; None and NaN are written as empty cells."""
    rows = list(rows)

    def cell(v: Any) -> Any:
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            return ""
        return repr(float(v)) if isinstance(v, (float, np.floating)) else v

    def write(fh) -> None:
        w = csv.writer(fh)
        w.writerow(columns)
        for r in rows:
            w.writerow([cell(r.get(c)) for c in columns])

    return _replace_atomically(Path(path), write)


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str], digits: int = 3) -> str:
    """A generic Markdown table of rows (floats with ``digits`` decimals, NaN/None as "nan"/"")."""

    def cell(v: Any) -> str:
        if v is None:
            return ""
        if isinstance(v, (float, np.floating)):
            return f"{v:.{digits}f}" if math.isfinite(v) else "nan"
        return str(v)

    out = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    out += ["| " + " | ".join(cell(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(out)


# --------------------------------------------------------------------------------------------- plots


def _figure(rows: int, cols: int, size: tuple[float, float]):
    from .optional import require

    require("matplotlib", "plotting (`fusionkit eval` without --no-plots)")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False)


def break_wraps(angle_deg: np.ndarray, jump_deg: float = 180.0) -> np.ndarray:
    """A copy with NaN inserted where consecutive values jump by more than ``jump_deg`` (no line across +-180)."""
    a = np.asarray(angle_deg, float).copy()
    if a.size > 1:
        a[1:][np.abs(np.diff(a)) > jump_deg] = np.nan
    return a


def plot_attitude(cmp: AttitudeComparison, path: str | Path, reference_label: str = "reference") -> Path:
    """Roll, pitch and heading of one estimator against the reference (left) and their errors (right), deg.

    The style of the BPLPO paper's Figs. 7 to 10. Error = estimate minus reference, roll and heading wrapped.
    """
    fig, ax = _figure(3, 2, (12.0, 8.0))
    t = cmp.t
    for k, angle in enumerate(ANGLES):
        left, right = ax[k, 0], ax[k, 1]
        left.plot(t, break_wraps(np.degrees(cmp.reference[:, k])), "k-", lw=1.0, label=reference_label)
        left.plot(t, break_wraps(np.degrees(cmp.estimate[:, k])), "-", lw=0.8, color="tab:red", label=cmp.name)
        left.set_ylabel(f"{angle} (deg)")
        right.plot(t, break_wraps(np.degrees(cmp.error[:, k])), "-", lw=0.8, color="tab:blue")
        right.axhline(0.0, color="0.6", lw=0.6)
        right.set_ylabel(f"{angle} error (deg)")
        for a in (left, right):
            a.grid(True, lw=0.3)
    ax[0, 0].legend(loc="best", fontsize="small")
    ax[0, 0].set_title(f"{cmp.name} and {reference_label}")
    ax[0, 1].set_title(f"{cmp.name} error (estimate - reference)")
    for a in ax[-1]:
        a.set_xlabel("time (s)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


@dataclass(frozen=True)
class Trajectory:
    """A horizontal track, m north and east of its first point, and where it came from."""

    north: np.ndarray
    east: np.ndarray
    topic: str
    how: str


POSITION_FIELD_PAIRS = (("pn", "pe"), ("north", "east"), ("n", "e"), ("x", "y"))


def integrate_velocity(t: np.ndarray, vn: np.ndarray, ve: np.ndarray, valid: np.ndarray | None = None):
    """North and east positions (m) from NED velocities (m/s) by the trapezoidal rule over the valid fixes.

    Invalid or NaN fixes are skipped: the track bridges an outage with the straight line between the
    fixes either side of it. Returns (t, north, east) of the kept fixes.
    """
    t, vn, ve = (np.asarray(a, float) for a in (t, vn, ve))
    keep = np.isfinite(t) & np.isfinite(vn) & np.isfinite(ve)
    if valid is not None:
        keep &= np.asarray(valid, float) > 0.5
    t, vn, ve = t[keep], vn[keep], ve[keep]
    if t.size == 0:
        return t, t.copy(), t.copy()
    dt = np.diff(t)
    north = np.concatenate([[0.0], np.cumsum(0.5 * dt * (vn[1:] + vn[:-1]))])
    east = np.concatenate([[0.0], np.cumsum(0.5 * dt * (ve[1:] + ve[:-1]))])
    return t, north, east


def trajectory_from_streams(streams: Mapping[str, Chunk]) -> Trajectory | None:
    """The track from a position channel if the log has one, else from a GPS channel's velocities; or None.

    A position channel is one whose record type or port is named "position" with fields (pn, pe),
    (north, east), (n, e) or (x, y). A GPS channel is one of record type "gps" (vn, ve, valid).
    """
    for topic in sorted(streams):
        ch = streams[topic]
        if "position" not in (ch.rtype.name, topic_parts(topic)[1]):
            continue
        for fn, fe in POSITION_FIELD_PAIRS:
            if fn in ch.rtype.columns and fe in ch.rtype.columns:
                n, e = ch.col(fn), ch.col(fe)
                ok = np.isfinite(n) & np.isfinite(e)
                if ok.any():
                    return Trajectory(n[ok] - n[ok][0], e[ok] - e[ok][0], topic, f"position fields {fn}, {fe}")
    gps = sorted(tp for tp, ch in streams.items() if ch.rtype.name == "gps" and len(ch))
    gps.sort(key=lambda tp: topic_parts(tp)[1] != "gps")
    for topic in gps:
        ch = streams[topic]
        valid = ch.col("valid") if "valid" in ch.rtype.columns else None
        _, n, e = integrate_velocity(ch.t, ch.col("vn"), ch.col("ve"), valid)
        if n.size >= 2:
            return Trajectory(n, e, topic, "GPS velocity integrated (trapezoidal)")
    return None


def plot_trajectory(traj: Trajectory, path: str | Path) -> Path:
    """The horizontal track, east to the right and north up, m, equal scales."""
    fig, ax = _figure(1, 1, (7.0, 7.0))
    a = ax[0, 0]
    a.plot(traj.east, traj.north, "-", lw=1.0)
    a.plot(traj.east[:1], traj.north[:1], "go", label="start")
    a.plot(traj.east[-1:], traj.north[-1:], "rs", label="end")
    a.set_aspect("equal", adjustable="datalim")
    a.set_xlabel("east (m)")
    a.set_ylabel("north (m)")
    a.set_title(f"trajectory: {traj.how} ({traj.topic})")
    a.grid(True, lw=0.3)
    a.legend(loc="best", fontsize="small")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def safe_name(name: str) -> str:
    """A file-name-safe version of an estimator or run name."""
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name) or "_"


# ----------------------------------------------------------------------------------------- eval files


def write_eval_report(result: EvalResult, out_dir: str | Path, plots: bool = True) -> list[Path]:
    """Write eval.md, eval.csv (long format), eval.json and, with ``plots``, the PNGs; returns their paths.

    The paths are also appended to ``result.files``; a skipped plot adds a note to ``result.notes``
    (written into the Markdown and JSON, so write the plots first).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files: list[Path] = []
    if plots:
        for name, cmp in result.comparisons.items():
            files.append(plot_attitude(cmp, out / f"attitude_{safe_name(name)}.png", result.reference_topic))
        traj = trajectory_from_streams(result.streams or {})
        if traj is None:
            result.notes.append("trajectory plot skipped: the log has neither a position nor a GPS channel")
        else:
            files.append(plot_trajectory(traj, out / "trajectory.png"))
    files.append(write_text(out / "eval.md", result_markdown(result)))
    files.append(write_csv(out / "eval.csv", stats_rows(result.stats), STATS_COLUMNS))
    files.append(write_json(out / "eval.json", result.to_dict()))
    result.files.extend(files)
    return files


# -------------------------------------------------------------------------------------- the command


def default_eval_dir(run_path: str | Path) -> Path:
    """Where ``fusionkit eval RUN.mcap`` writes without --out: a folder "<RUN>_eval" next to the log, unless
    that is a tracked part of fusionkit's own source checkout; then "runs/<RUN>_eval" there (git ignores runs/)."""
    p = Path(run_path)
    target = p.with_name(p.stem + "_eval")
    repo = _source_checkout()
    if repo is not None:
        folder = p.resolve().parent
        ignored = [repo / d for d in ("runs", "batch")]
        if folder.is_relative_to(repo) and not any(folder.is_relative_to(d) for d in ignored):
            return repo / "runs" / target.name
    return target


def _source_checkout() -> Path | None:
    """The root of the fusionkit git checkout this module runs from, if it runs from one."""
    root = Path(__file__).resolve().parents[1]
    return root if (root / ".git").exists() and (root / "pyproject.toml").exists() else None


def eval_command(
    run_path: str | Path,
    windows: str | Iterable[str] | None = None,
    out_dir: str | Path | None = None,
    plots: bool = True,
) -> EvalResult:
    """``fusionkit eval RUN.mcap [--window A:B ...] [--out DIR]``: evaluate a run log, write files.

    run_path: the MCAP log of a run (``fusionkit run``). The reference is its attitude channel on a port
    named "reference"; the estimators are the attitude channels of the non-source nodes.
    windows: one or more "A:B" specs, seconds after the reference's first sample ("60:" skips the
    first minute; each window gets its own tables); None: the windows of the graph's ``evaluate:``
    section as logged, else the whole run.
    out_dir: the folder for the files (created); None means "<RUN>_eval" next to the log.
    plots: also write PNG plots (attitude and errors per estimator, trajectory).

    Writes ``eval.md``, ``eval.csv`` (long format), ``eval.json`` and, with plots, ``attitude_<name>.png``
    and ``trajectory.png`` (skipped with a note when the log has neither a position nor a GPS channel).
    Returns the :class:`EvalResult` (its ``files`` lists what was written). Raises
    :class:`EvaluationError` (a FusionkitError and a ValueError) when the log does not exist, has no
    reference channel, or a window is malformed.
    """
    if not Path(run_path).is_file():
        raise EvaluationError(
            f"run log {str(run_path)!r} does not exist (write one with `fusionkit run CONFIG -o RUN.mcap`)"
        )

    result = evaluate_run(run_path, windows)
    out = Path(out_dir) if out_dir is not None else default_eval_dir(run_path)
    write_eval_report(result, out, plots=plots)
    return result
