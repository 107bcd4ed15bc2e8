"""Batch runs: one graph over many recordings or Monte Carlo seeds, in local processes or on a Dask cluster.

A batch is a list of :class:`RunSpec` (an id and the ``--set`` overrides that make the run: the source's
path, or the seed). Each run is executed by a *run function* ``fn(config, spec, run_dir) -> metrics``
(a picklable callable; the default, :class:`EvalRun`, runs the graph with
:func:`fusionkit.runtime.run_config`, logs it to ``run_dir/<id>.mcap`` and evaluates the log with
:func:`fusionkit.evaluate.evaluate_run`); tests and studies inject their own.

Every run ends in one JSON record ``out_dir/runs/<id>.json`` (status "ok" with its metrics, or
"failed" with the error and traceback), written by the coordinating process the moment the run ends.
On a Dask cluster the workers need not share a filesystem with the coordinating process: the graph
travels with each task, inputs may be fsspec URLs that each member fetches (``s3://``, ``file://``), and
each member runs in a scratch folder whose files come back in its result (at most
:data:`MAX_RESULT_BYTES`) or go to a ``results`` URL; the coordinating process writes them into out_dir.
A run that fails does not stop the others. Rerunning the same batch into the same ``out_dir`` skips
every run whose record says "ok" for the same overrides and the same config contents (failed runs are
run again), so an interrupted batch resumes where it stopped. When all runs are done (or the batch is
interrupted), the aggregates are written: ``runs.csv`` (one row per run, metrics flattened to
"a.b.c" columns), ``aggregate.csv`` (per metric: the mean and the SD across the successful runs,
sample SD with ``ddof=1``, NaN for fewer than two runs), ``summary.json`` and ``summary.md``.
"""

from __future__ import annotations

import glob as globmod
import hashlib
import json
import math
import multiprocessing
import os
import re
import shutil
import socket
import sys
import tempfile
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Callable, Generator, Iterable, Mapping, Sequence

import numpy as np

from . import report
from .errors import FusionkitError, UsageError
from .evaluate import ANGLES

DEFAULT_WORKERS = 2
RUNS_DIR = "runs"

RunFunction = Callable[[str, "RunSpec", Path], Mapping[str, Any]]
"""``fn(config, spec, run_dir) -> metrics``: runs one member of a batch; raising marks the run failed."""


# ------------------------------------------------------------------------------------------ planning


class BatchError(UsageError, ValueError):
    """A batch that cannot be planned or started (no file matches, bad seeds, duplicate ids)."""


@dataclass(frozen=True)
class RunSpec:
    """One run of a batch: a file-name-safe id, the overrides ("node.param=value") and what it stands for."""

    run_id: str
    overrides: tuple[str, ...]
    label: str = ""


def _check_param(param: str | None, option: str) -> str:
    if not param or not re.fullmatch(r"[^.=\s]+\.[^=\s]+", param):
        raise BatchError(f"{option} must name a node parameter as NODE.PARAM (e.g. 'sim.seed'), not {param!r}")
    return param


def parse_seeds(seeds: str | int | Iterable[int]) -> list[int]:
    """Seeds from "A..B" (inclusive), a single "N", or an iterable of integers; each >= 0."""
    if isinstance(seeds, int):
        out = [seeds]
    elif isinstance(seeds, str):
        m = re.fullmatch(r"\s*(\d+)\s*(?:\.\.\s*(\d+)\s*)?", seeds)
        if not m:
            raise BatchError(f"seeds {seeds!r}: write A..B (inclusive, e.g. 0..99) or a single seed N")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) is not None else a
        if b < a:
            raise BatchError(f"seeds {seeds!r}: the last seed {b} is before the first {a}")
        out = list(range(a, b + 1))
    else:
        out = [int(s) for s in seeds]
    if any(s < 0 for s in out):
        raise BatchError(f"seeds must be non-negative, got {min(out)}")
    return out


def plan_seeds(seeds: str | int | Iterable[int], seed_param: str) -> list[RunSpec]:
    """One run per seed, overriding ``seed_param`` (NODE.PARAM); ids "seed-<n>"."""
    _check_param(seed_param, "--seed-param")
    return [RunSpec(f"seed-{s}", (f"{seed_param}={s}",), str(s)) for s in parse_seeds(seeds)]


_URL = re.compile(r"[A-Za-z][A-Za-z0-9+.-]*://")


def is_url(value: str) -> bool:
    """Whether ``value`` is an fsspec URL (``s3://``, ``memory://``, ``file://`` ...) rather than a local path."""
    return bool(_URL.match(value))


def _url_fs(url: str):
    """(fsspec file system, path inside it) of ``url``."""
    from .optional import require

    fsspec = require("fsspec", "batch inputs given as URLs")
    try:
        return fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as exc:  # an unknown protocol, or its package (s3fs, gcsfs) missing
        raise BatchError(f"{url}: fsspec cannot open this URL: {exc}") from None


def _ids_for(paths: Sequence[PurePosixPath | Path]) -> list[str]:
    """File stems when they are unique, else the paths relative to their common folder ('/' -> '__')."""
    stems = [p.stem for p in paths]
    if len(set(stems)) == len(stems):
        names = stems
    else:
        common = Path(os.path.commonpath([str(p.parent) for p in paths]))
        names = [str(p.relative_to(common).with_suffix("")).replace(os.sep, "__") for p in paths]
    return [report.safe_name(n) for n in names]


def plan_inputs(pattern: str, input_param: str) -> list[RunSpec]:
    """One run per file or folder matching the glob ``pattern`` (``**`` recursive; a KITTI drive is a
    folder); ``input_param`` gets its absolute path."""
    _check_param(input_param, "--input-param")
    if is_url(pattern):
        return _plan_urls(pattern, input_param)
    paths = sorted(
        Path(p).resolve() for p in globmod.glob(os.path.expanduser(pattern), recursive=True) if Path(p).exists()
    )
    if not paths:
        raise BatchError(f"--inputs {pattern!r} matches no file or folder")
    return [RunSpec(rid, (f"{input_param}={p}",), str(p)) for rid, p in zip(_ids_for(paths), paths)]


def _plan_urls(pattern: str, input_param: str) -> list[RunSpec]:
    """:func:`plan_inputs` for an fsspec URL (``s3://bucket/trials/*.hdf5``): the overrides keep the URLs, and
    each member fetches its input where it runs (:func:`localize`)."""
    fs, root = _url_fs(pattern)
    try:
        found = fs.glob(root) if any(c in root for c in "*?[") else ([root] if fs.exists(root) else [])
    except OSError as exc:
        raise BatchError(f"--inputs {pattern!r}: cannot list it: {exc}") from None
    paths = sorted(PurePosixPath(p) for p in found)
    if not paths:
        raise BatchError(f"--inputs {pattern!r} matches no file or folder")
    urls = [fs.unstrip_protocol(str(p)) for p in paths]
    return [RunSpec(rid, (f"{input_param}={u}",), u) for rid, u in zip(_ids_for(paths), urls)]


def localize(spec: RunSpec, folder: Path) -> RunSpec:
    """``spec`` with every override that names a URL replaced by a local path: ``file://`` by its path, any
    other by a copy fetched into ``folder`` (a file, or a folder such as a KITTI drive, recursively)."""
    out = []
    for k, ov in enumerate(spec.overrides):
        key, sep, value = ov.partition("=")
        if sep and is_url(value):
            fs, path = _url_fs(value)
            protocols = (fs.protocol,) if isinstance(fs.protocol, str) else tuple(fs.protocol)
            if "file" in protocols or "local" in protocols:
                value = path
            else:
                dest = Path(folder) / f"input-{k}" / (PurePosixPath(path).name or "input")
                dest.parent.mkdir(parents=True, exist_ok=True)
                try:
                    fs.get(path, str(dest), recursive=fs.isdir(path))
                except (OSError, ValueError) as exc:
                    raise FusionkitError(f"input {value}: cannot fetch it to {dest}: {exc}") from None
                value = str(dest)
        out.append(f"{key}{sep}{value}")
    return RunSpec(spec.run_id, tuple(out), spec.label)


# ------------------------------------------------------------------------------------------ one run


@dataclass(frozen=True)
class EvalRun:
    """The default run function: run the graph, log it to ``run_dir/<id>.mcap``, return its evaluation metrics.

    windows: evaluation windows ("A:B" specs) or None for the graph's ``evaluate:`` section / whole run.
    chunk_seconds: the runtime's window length (None: the graph's).
    The metrics are :meth:`fusionkit.evaluate.EvalResult.metrics`: {window: {estimator: {roll|pitch|heading:
    {mv_deg, sd_deg, rmse_deg, max_abs_deg, n}, "broad": {...} when the log has a movement channel}}}.
    """

    windows: tuple[str, ...] | None = None
    chunk_seconds: float | None = None
    log_compression: str | None = None

    def __call__(self, config: str, spec: RunSpec, run_dir: Path) -> dict[str, Any]:
        from .evaluate import evaluate_run
        from .runtime import run_config

        from .plugins import Registry

        log = Path(run_dir) / f"{spec.run_id}.mcap"
        log_options = None
        if self.log_compression is not None:
            from .log.writer import compression_options

            log_options = compression_options(self.log_compression)
        registry = Registry.load()
        summary = run_config(
            config,
            output=log,
            overrides=spec.overrides,
            chunk_seconds=self.chunk_seconds,
            progress=False,
            registry=registry,
            log_options=log_options,
        )
        empty = [
            n
            for n, plugin in summary.nodes.items()
            if registry.plugins.get(plugin) is not None
            and registry.plugins[plugin].kind == "estimator"
            and not any(k.startswith(f"/{n}/") for k in summary.samples)
        ]
        if empty:
            # an "ok" member without estimates would silently shrink the aggregate
            raise FusionkitError(
                f"estimator node(s) {', '.join(map(repr, empty))} produced no records; warnings: {summary.warnings}"
            )
        return evaluate_run(log, self.windows).metrics()


MAX_RESULT_BYTES = 256 << 20
"""The most a member's files (its log, anything else its run function wrote) may weigh when they travel back
to the client inside the task's result (held in memory on the worker and the client)."""


@dataclass(frozen=True)
class ConfigCopy:
    """The batch's graph as it travels to a worker: its path on the client and its bytes, for a worker that
    cannot read that path."""

    path: str
    data: bytes
    sha256: str

    def usable_path(self, scratch: Path) -> str:
        """The client's file when this worker reads the same contents there (a shared filesystem: the
        graph's relative paths keep their meaning), else a copy written into ``scratch``."""
        try:
            if hashlib.sha256(Path(self.path).read_bytes()).hexdigest() == self.sha256:
                return self.path
        except OSError:
            pass
        copy = Path(scratch) / "config" / Path(self.path).name
        copy.parent.mkdir(parents=True, exist_ok=True)
        copy.write_bytes(self.data)
        return str(copy)


@dataclass(frozen=True)
class Delivery:
    """How a member's files reach the client when the member ran where ``out_dir`` may not be visible:
    inside the result (up to ``limit`` bytes in all), or, with ``url``, written by the worker to that fsspec
    folder (``s3://bucket/batch``: storage the workers and the client share)."""

    limit: int = MAX_RESULT_BYTES
    url: str | None = None


def execute_run(
    run_function: RunFunction,
    config: str | ConfigCopy,
    spec: RunSpec,
    run_dir: str | None,
    delivery: Delivery | None = None,
) -> dict[str, Any]:
    """Run one member and return its record; never raises for a failure of the run itself.

    The record: run_id, label, overrides, status ("ok" or "failed"), error, traceback, metrics,
    wall_seconds, host, pid, log (the run's MCAP when one was written). Inputs given as URLs are fetched
    into a scratch folder under the worker's TMPDIR first (the run function sees local paths; the record
    keeps the URLs). With ``delivery`` the member runs in that scratch folder, and its files come back in
    the record's "files" ({relative path: bytes}) or go to ``delivery.url``; the scratch folder is removed.
    """
    started = time.perf_counter()
    rec: dict[str, Any] = {
        "run_id": spec.run_id,
        "label": spec.label,
        "overrides": list(spec.overrides),
        "host": socket.gethostname(),
        "pid": os.getpid(),
    }
    scratch = Path(tempfile.mkdtemp(prefix=f"fusionkit-{spec.run_id}-"))
    try:
        here = Path(run_dir) if delivery is None else scratch / "run"
        try:
            here.mkdir(parents=True, exist_ok=True)
            cfg = config.usable_path(scratch) if isinstance(config, ConfigCopy) else config
            metrics = run_function(cfg, localize(spec, scratch), here)
            rec.update(status="ok", error=None, traceback=None, metrics=report.to_jsonable(dict(metrics or {})))
        except Exception as exc:  # any failure of one run is its record, not the batch's end
            rec.update(
                status="failed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(), metrics={}
            )
        rec["log"] = _log_of(here, spec.run_id)
        if delivery is not None:
            _deliver(rec, here, delivery)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    rec["wall_seconds"] = time.perf_counter() - started
    return rec


def _log_of(run_dir: Path, run_id: str) -> str | None:
    from .log import partial_path

    log = Path(run_dir) / f"{run_id}.mcap"
    # a member that failed keeps its log under the .partial name (docs/logs.md)
    return next((str(p) for p in (log, partial_path(log)) if p.exists()), None)


def _deliver(rec: dict[str, Any], run_dir: Path, delivery: Delivery) -> None:
    """Put the member's files into ``rec["files"]`` or write them to ``delivery.url`` (then "log" is the URL)."""
    files = sorted(f for f in run_dir.rglob("*") if f.is_file())
    names = [f.relative_to(run_dir).as_posix() for f in files]
    log = rec.pop("log")
    log_name = Path(log).relative_to(run_dir).as_posix() if log else None
    if delivery.url is not None:
        base = delivery.url.rstrip("/")
        try:
            fs, root = _url_fs(base)
            for f, name in zip(files, names):
                fs.makedirs(str(PurePosixPath(root, name).parent), exist_ok=True)
                fs.put_file(str(f), str(PurePosixPath(root, name)))
        except (OSError, ValueError, FusionkitError) as exc:
            _fail(rec, f"cannot write the member's files to --results {delivery.url}: {exc}")
            rec["log"] = None
            return
        rec["log"] = f"{base}/{log_name}" if log_name else None
        rec["files_at"] = [f"{base}/{n}" for n in names]
        return
    size = sum(f.stat().st_size for f in files)
    if size > delivery.limit:
        _fail(
            rec,
            f"the member's files ({', '.join(names)}) weigh {_size(size)}, more than the "
            f"{_size(delivery.limit)} that travel back to the client inside a result; write them "
            "to storage the workers share with --results URL (e.g. s3://bucket/batch or a shared folder), "
            "or raise the limit with --max-result-mb",
        )
        rec["log"] = None
        return
    rec["files"] = {n: f.read_bytes() for f, n in zip(files, names)}
    rec["log"] = log_name


def _size(n: int) -> str:
    return f"{n / 2**20:.1f} MiB" if n >= 2**17 else f"{n:,} bytes"


def _fail(rec: dict[str, Any], why: str) -> None:
    """Mark a record failed after its run (the metrics stay, for the reader; the aggregate leaves it out)."""
    earlier = f"; the run itself: {rec['error']}" if rec.get("error") else ""
    rec.update(status="failed", error=f"BatchError: {why}{earlier}", traceback=rec.get("traceback"))


def receive_files(rec: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """On the client: write the files that came back inside ``rec`` into ``run_dir`` (each atomically) and
    point "log" at the local copy; a record without files is returned as it is."""
    files = rec.pop("files", None)
    if files is None:
        return rec
    root = Path(run_dir).resolve()
    for name, data in files.items():
        target = (root / name).resolve()
        if root not in target.parents:  # only our own workers send these, but a name is never a way out
            raise BatchError(f"member {rec['run_id']}: refused a returned file outside {root}: {name!r}")
        report.write_bytes(target, data)
    if rec.get("log"):
        from .log import partial_path

        rec["log"] = str(root / rec["log"])
        final = root / f"{rec['run_id']}.mcap"
        for stale in (final, partial_path(final)):  # an earlier attempt's log, under the other name
            if str(stale) != rec["log"] and stale.exists():
                stale.unlink()
    return rec


# ---------------------------------------------------------------------------------------- aggregates


def flatten_metrics(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """Numeric leaves of nested metrics as {"a.b.c": value}; None becomes NaN, non-numbers are left out."""
    out: dict[str, float] = {}
    for k, v in metrics.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten_metrics(v, key))
        elif v is None:
            out[key] = math.nan
        elif isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool):
            out[key] = float(v)
    return out


@dataclass(frozen=True)
class MetricAggregate:
    """One metric across the successful runs: mean, sample SD (ddof=1; NaN for n < 2), over n finite values."""

    metric: str
    mean: float
    sd: float
    n: int


def aggregate(records: Iterable[Mapping[str, Any]]) -> list[MetricAggregate]:
    """Mean and SD across the "ok" records of every flattened metric (NaN values are left out)."""
    values: dict[str, list[float]] = {}
    for rec in records:
        if rec.get("status") != "ok":
            continue
        for k, v in flatten_metrics(rec.get("metrics") or {}).items():
            values.setdefault(k, []).append(v)
    out = []
    for k, vs in values.items():
        a = np.asarray(vs, float)
        a = a[np.isfinite(a)]
        mean = float(a.mean()) if a.size else math.nan
        sd = float(a.std(ddof=1)) if a.size >= 2 else math.nan
        out.append(MetricAggregate(k, mean, sd, int(a.size)))
    return out


def table3_across_runs(aggs: Sequence[MetricAggregate], digits: int = 2) -> str:
    """For metrics shaped like :class:`EvalRun`'s, the paper's Table 3 layout of the across-run means.

    Per window: rows roll, pitch, heading; per estimator the mean MV and mean SD across runs, each with
    its SD across runs. "" when no metric has that shape.
    """
    by = {a.metric: a for a in aggs}
    found: dict[str, list[str]] = {}
    for key in by:
        m = re.fullmatch(r"(.*)\.([^.]+)\.(roll|pitch|heading)\.mv_deg", key)
        if m and m.group(2) not in found.setdefault(m.group(1), []):
            found[m.group(1)].append(m.group(2))

    def cell(key: str) -> str:
        a = by.get(key)
        if a is None or not math.isfinite(a.mean):
            return "nan"
        sd = f" ± {a.sd:.{digits}f}" if math.isfinite(a.sd) else ""
        return f"{a.mean:.{digits}f}{sd}"

    parts = []
    for window, names in found.items():
        parts += [
            f"Window {window} s: mean across runs ± SD across runs, deg",
            "",
            "| angle | " + " | ".join(f"{n} MV | {n} SD" for n in names) + " |",
            "|---|" + "---:|---:|" * len(names),
        ]
        for angle in ANGLES:
            cells = []
            for n in names:
                cells += [cell(f"{window}.{n}.{angle}.mv_deg"), cell(f"{window}.{n}.{angle}.sd_deg")]
            parts.append(f"| {angle} | " + " | ".join(cells) + " |")
        parts.append("")
    return "\n".join(parts)


# ---------------------------------------------------------------------------------------------- batch


@dataclass
class BatchResult:
    """What a batch did. records: one per planned run, in plan order (resumed ones as read back)."""

    out_dir: Path
    records: list[dict[str, Any]]
    resumed: int = 0
    aggregates: list[MetricAggregate] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    interrupted: bool = False

    @property
    def ok(self) -> list[dict[str, Any]]:
        return [r for r in self.records if r.get("status") == "ok"]

    @property
    def failed(self) -> list[dict[str, Any]]:
        return [r for r in self.records if r.get("status") == "failed"]


def config_digest(config: str) -> str:
    """SHA-256 of the config file's contents (of the string itself when it names no file)."""
    p = Path(config)
    data = p.read_bytes() if p.is_file() else str(config).encode()
    return hashlib.sha256(data).hexdigest()


def record_path(out_dir: Path, run_id: str) -> Path:
    return Path(out_dir) / RUNS_DIR / f"{run_id}.json"


def inputs_digest(spec: RunSpec) -> str:
    """SHA-256 over the contents of every file an override names (a folder: every file's relative path, size
    and modification time), so that a resumed batch reruns a member whose recording changed under its name."""
    h = hashlib.sha256()
    for ov in spec.overrides:
        value = ov.split("=", 1)[1] if "=" in ov else ""
        if is_url(value):
            h.update(_url_digest(ov, value))
            continue
        p = Path(value).expanduser()
        try:
            if value and p.is_file():
                h.update(ov.encode())
                with open(p, "rb") as fh:
                    for block in iter(lambda: fh.read(1 << 20), b""):
                        h.update(block)
            elif value and p.is_dir():
                h.update(ov.encode())
                for f in sorted(q for q in p.rglob("*") if q.is_file()):
                    st = f.stat()
                    h.update(f"{f.relative_to(p)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{ov}: unreadable".encode())
    return h.hexdigest()


def _url_digest(ov: str, url: str) -> bytes:
    """:func:`inputs_digest`'s part for a URL: a file's contents; a folder's file names, sizes and the
    version its store reports (modification time, ETag)."""
    h = hashlib.sha256(ov.encode())
    fs, path = _url_fs(url)
    try:
        if fs.isfile(path):
            with fs.open(path, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
        elif fs.isdir(path):
            for name, info in sorted(fs.find(path, detail=True).items()):
                version = [str(info[k]) for k in ("mtime", "LastModified", "ETag", "etag", "created") if k in info]
                h.update(f"{name}\0{info.get('size')}\0{'/'.join(version)}\n".encode())
    except OSError:
        h.update(b": unreadable")
    return h.digest()


def _finished(out_dir: Path, spec: RunSpec, digest: str, inputs: str | None = None) -> dict[str, Any] | None:
    """The record of an earlier successful run of the same spec, config and input contents, or None (then it
    is run again)."""
    p = record_path(out_dir, spec.run_id)
    try:
        rec = json.loads(p.read_text())
    except (OSError, ValueError):
        return None
    same = rec.get("overrides") == list(spec.overrides) and rec.get("config_sha256") == digest
    if inputs is not None:
        same = same and rec.get("inputs_sha256") == inputs
    return rec if rec.get("status") == "ok" and same else None


def _pool_pass(run_function, config, todo, run_dir, workers, broken: list[RunSpec], delivery=None):
    """Run ``todo`` in one process pool, yielding (spec, record); specs lost to a dead worker go to ``broken``."""
    # spawn, not fork: the coordinating process may hold threads (tqdm, a Dask client), and a forked
    # child of a threaded process can deadlock
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_die_with_parent, initargs=(os.getpid(),)
    )
    try:
        futures = {pool.submit(execute_run, run_function, config, spec, run_dir, delivery): spec for spec in todo}
        for fut in as_completed(futures):
            spec = futures[fut]
            try:
                rec = fut.result()
            except BrokenProcessPool:
                broken.append(spec)
                continue
            except Exception as exc:  # e.g. an unpicklable run function or result
                rec = _failure(spec, exc)
            yield spec, rec
    finally:
        # pending runs are cancelled; running ones finish (no process is left behind)
        pool.shutdown(wait=True, cancel_futures=True)


def _die_with_parent(parent: int) -> None:
    """Pool-worker initializer: on Linux the kernel kills the worker when the batch process dies, even by
    SIGKILL (which runs no clean-up), so no worker keeps running its member, orphaned, holding the resource
    tracker open."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)


def _local_results(
    run_function, config, todo, run_dir, workers, delivery: Delivery | None = None
) -> Generator[tuple[RunSpec, dict[str, Any]], None, None]:
    """Runs in local processes. A worker that dies (a crash in native code, os._exit) breaks the whole pool,
    so the runs it took down are run again one per fresh process: only the one that kills its process fails."""
    broken: list[RunSpec] = []
    yield from _pool_pass(run_function, config, todo, run_dir, workers, broken, delivery)
    for spec in broken:
        again: list[RunSpec] = []
        yield from _pool_pass(run_function, config, [spec], run_dir, 1, again, delivery)
        if again:
            yield spec, _failure(spec, RuntimeError("the run's worker process died (a crash or an exit in the run)"))


def _dask_results(
    run_function, config: ConfigCopy, todo, delivery: Delivery, scheduler
) -> Generator[tuple[RunSpec, dict[str, Any]], None, None]:
    """Runs on a Dask cluster. The workers need not share a filesystem with the client: the graph travels
    with each task, inputs given as URLs are fetched by the worker, and each member's files come back in its
    result (or go to ``delivery.url``); the client writes them into out_dir."""
    from .optional import require

    distributed = require("dask.distributed", "batch on a Dask cluster (--scheduler)")
    Client, dask_as_completed = distributed.Client, distributed.as_completed
    _reach_scheduler(scheduler)
    try:
        client = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
    except (OSError, TimeoutError) as exc:
        raise BatchError(f"--scheduler {scheduler}: cannot connect within {SCHEDULER_TIMEOUT} ({exc})") from None
    try:
        futures = {}
        for spec in todo:
            fut = client.submit(
                execute_run,
                run_function,
                config,
                spec,
                None,
                delivery,
                pure=False,
                key=f"fusionkit-run-{spec.run_id}-{os.urandom(4).hex()}",
            )
            futures[fut.key] = (fut, spec)
        try:
            for fut in dask_as_completed([f for f, _ in futures.values()]):
                spec = futures[fut.key][1]
                try:
                    rec = fut.result()
                except Exception as exc:  # the worker died (KilledWorker) or the result did not travel
                    rec = _failure(spec, exc)
                yield spec, rec
        finally:
            client.cancel([f for f, _ in futures.values()])
    finally:
        client.close()


SCHEDULER_TIMEOUT = "10s"


def _reach_scheduler(address: str, timeout: float = 5.0) -> None:
    """Fail in seconds, with the address, when nothing listens there (Dask itself retries for 30 s)."""
    m = re.fullmatch(r"(?:tcp://)?\[?([^\]/]+?)\]?:(\d+)/?", address.strip())
    if not m:
        if "://" in address and not address.startswith("tcp://"):
            return  # another transport (tls://, inproc://, ucx://): leave it to Dask
        raise BatchError(
            f"--scheduler {address!r}: write the scheduler's address as tcp://HOST:PORT "
            "(for example tcp://127.0.0.1:8786)"
        )
    try:
        with socket.create_connection((m.group(1), int(m.group(2))), timeout=timeout):
            pass
    except OSError as exc:
        raise BatchError(
            f"--scheduler {address}: no Dask scheduler answers there ({exc.strerror or exc}); "
            "start one with `dask scheduler`, or check the address"
        ) from None


def _received(spec: RunSpec, rec: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    try:
        return receive_files(rec, run_dir)
    except (OSError, BatchError) as exc:  # the client's disk is full, or a name was refused
        return _failure(spec, exc)


def _failure(spec: RunSpec, exc: BaseException) -> dict[str, Any]:
    """The record of a run whose worker could not return one (it died, or its result did not travel)."""
    return {
        "run_id": spec.run_id,
        "label": spec.label,
        "overrides": list(spec.overrides),
        "status": "failed",
        "error": f"{type(exc).__name__}: {exc}",
        "traceback": "".join(traceback.format_exception(exc)),
        "metrics": {},
        "log": None,
        "wall_seconds": math.nan,
    }


def run_batch(
    config: str | Path,
    specs: Sequence[RunSpec],
    out_dir: str | Path,
    run_function: RunFunction | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = True,
    results: str | None = None,
    max_result_bytes: int = MAX_RESULT_BYTES,
) -> BatchResult:
    """Run every spec (skipping those finished earlier in ``out_dir``), record each as it ends, aggregate.

    config: the YAML graph (passed to the run function as a string path).
    specs: the runs (:func:`plan_inputs`, :func:`plan_seeds`); their ids must be unique.
    run_function: a picklable ``fn(config, spec, run_dir) -> metrics``; default :class:`EvalRun`.
    workers: local processes (default 2); ignored with ``scheduler``.
    scheduler: a Dask scheduler address ("tcp://host:8786"): runs go to that cluster instead. Its workers
    must import fusionkit (and the run function's module) and reach the inputs (local paths at the same
    path, or URLs they can open); they need not see ``out_dir`` or the config: each member runs in a scratch
    folder under the worker's TMPDIR and its files travel back to this process, which writes them.
    progress: a tqdm bar of runs done and failed (shown only when stderr is a terminal).
    results: an fsspec folder URL (``s3://bucket/batch``, ``file:///shared/batch``): the members' files are
    written there by the workers instead of travelling back (records and aggregates stay in ``out_dir``).
    max_result_bytes: the most a member's files may weigh when they travel back inside its result; a member
    above it is failed with an error that says so (never a silent loss).
    """
    ids = [s.run_id for s in specs]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise BatchError(f"run ids must be unique; repeated: {', '.join(dup)}")
    if workers is not None and workers < 1:
        raise BatchError(f"workers must be at least 1, not {workers}")
    if max_result_bytes < 0:
        raise BatchError(f"the result size limit must be at least 0 bytes, not {max_result_bytes}")
    if results is not None:
        _url_fs(results)  # an unknown protocol fails here, once, before anything is written
    delivery = Delivery(max_result_bytes, results) if results is not None else None
    # absolute paths: a Dask worker's (or a spawned process') working folder need not be ours
    config = str(Path(config).resolve()) if Path(config).is_file() else str(config)
    out = Path(out_dir).resolve()
    run_dir = out / RUNS_DIR
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BatchError(f"--out {out_dir}: cannot create the batch folder {run_dir}: {exc.strerror}") from None
    fn = run_function if run_function is not None else EvalRun()
    digest = config_digest(config)
    records: dict[str, dict[str, Any]] = {}
    input_digests = {spec.run_id: inputs_digest(spec) for spec in specs}
    for spec in specs:
        done = _finished(out, spec, digest, input_digests[spec.run_id])
        if done is not None:
            records[spec.run_id] = done
    resumed = len(records)
    todo = [s for s in specs if s.run_id not in records]
    result = BatchResult(out, [], resumed)
    bar = _progress_bar(progress, len(specs), resumed)
    stream: Generator[tuple[RunSpec, dict[str, Any]], None, None] | None = None
    try:
        if todo:
            if scheduler:
                copy = ConfigCopy(
                    config, Path(config).read_bytes() if Path(config).is_file() else config.encode(), digest
                )
                stream = _dask_results(fn, copy, todo, Delivery(max_result_bytes, results), scheduler)
            else:
                stream = _local_results(fn, config, todo, str(run_dir), workers or DEFAULT_WORKERS, delivery)
            for spec, rec in stream:
                rec = _received(spec, rec, run_dir)
                rec["config"] = config
                rec["config_sha256"] = digest
                rec["inputs_sha256"] = input_digests[spec.run_id]
                report.write_json(record_path(out, spec.run_id), rec)
                records[spec.run_id] = rec
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(failed=sum(r["status"] == "failed" for r in records.values()))
    except KeyboardInterrupt:
        result.interrupted = True
        raise
    finally:
        if stream is not None:
            stream.close()  # shuts the pool down or closes the Dask client now, not at garbage collection
        if bar is not None:
            bar.close()
        result.records = [records[s.run_id] for s in specs if s.run_id in records]
        result.aggregates = aggregate(result.records)
        result.files = write_batch_summary(result, specs)
    return result


def _progress_bar(enabled: bool, total: int, initial: int):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="runs", unit="run", disable=not sys.stderr.isatty())


def write_batch_summary(result: BatchResult, specs: Sequence[RunSpec]) -> list[Path]:
    """runs.csv, aggregate.csv, summary.json and summary.md in the batch's folder; returns their paths."""
    out = result.out_dir
    flat = [flatten_metrics(r.get("metrics") or {}) for r in result.records]
    metric_cols: list[str] = []
    for f in flat:
        metric_cols += [k for k in f if k not in metric_cols]
    base = ("run_id", "label", "status", "error", "wall_seconds")
    rows = [{**{c: r.get(c) for c in base}, **f} for r, f in zip(result.records, flat)]
    agg_rows = [{"metric": a.metric, "mean": a.mean, "sd": a.sd, "n": a.n} for a in result.aggregates]
    pending = [s.run_id for s in specs if s.run_id not in {r["run_id"] for r in result.records}]
    summary = {
        "out_dir": str(out),
        "planned": len(specs),
        "ok": len(result.ok),
        "failed": len(result.failed),
        "resumed": result.resumed,
        "pending": pending,
        "interrupted": result.interrupted,
        "sd_across_runs": "sample SD, ddof=1",
        "runs": [{c: r.get(c) for c in (*base, "overrides", "log")} for r in result.records],
        "aggregate": agg_rows,
    }
    md = [
        f"# Batch {out}",
        "",
        f"{len(specs)} runs planned: {len(result.ok)} ok, {len(result.failed)} failed, "
        f"{result.resumed} resumed from an earlier batch, {len(pending)} not run.",
        "",
    ]
    t3 = table3_across_runs(result.aggregates)
    if t3:
        md += ["Error = estimate - reference; MV and SD per run, then their mean and SD across the ok runs.", "", t3]
    md += [
        "## Runs",
        "",
        report.markdown_table(
            [{**r, "error": (r.get("error") or "")[:120].replace("|", "/").replace("\n", " ")} for r in rows],
            base,
            digits=2,
        ),
        "",
    ]
    md += [
        "## Aggregate across ok runs (mean, SD with ddof=1)",
        "",
        report.markdown_table(agg_rows, ("metric", "mean", "sd", "n"), digits=4),
        "",
    ]
    return [
        report.write_csv(out / "runs.csv", rows, (*base, *metric_cols)),
        report.write_csv(out / "aggregate.csv", agg_rows, ("metric", "mean", "sd", "n")),
        report.write_json(out / "summary.json", summary),
        report.write_text(out / "summary.md", "\n".join(md)),
    ]


def batch_command(
    config: str | Path,
    inputs: str | None = None,
    input_param: str | None = None,
    seeds: str | Iterable[int] | None = None,
    seed_param: str | None = None,
    scheduler: str | None = None,
    out_dir: str | Path = "batch",
    workers: int | None = None,
    progress: bool = True,
    windows: Sequence[str] | None = None,
    run_function: RunFunction | None = None,
    results: str | None = None,
    max_result_bytes: int = MAX_RESULT_BYTES,
    log_compression: str | None = None,
) -> BatchResult:
    """``fusionkit batch CONFIG (--inputs GLOB --input-param NODE.PARAM | --seeds A..B --seed-param NODE.PARAM)``.

    config: the YAML graph run for every member.
    inputs, input_param: a glob of recordings (quote it in the shell; ``**`` recurses), or an fsspec URL
    with a glob (``s3://bucket/broad/*.hdf5``; each member fetches its own), and the source
    parameter that takes each file's path, e.g. ``--inputs 'data/broad/*.hdf5' --input-param imu.path``.
    seeds, seed_param: Monte Carlo seeds "A..B" (inclusive) or a list of ints, and the parameter that
    takes each, e.g. ``--seeds 0..99 --seed-param sim.seed``. Exactly one of the two pairs must be given.
    scheduler: a Dask scheduler address; the runs go to that cluster (default: local processes).
    out_dir: the batch folder: ``runs/<id>.json`` and ``runs/<id>.mcap`` per run, then runs.csv,
    aggregate.csv, summary.json, summary.md. Rerunning into the same folder resumes (finished runs skipped).
    workers: local processes, default 2.
    progress: the runs-done/failed bar (only on a terminal).
    windows: evaluation windows for every run ("A:B" specs); None: the graph's ``evaluate:`` section.
    run_function: replaces the default :class:`EvalRun` (``windows`` is then unused); for tests and studies.
    results, max_result_bytes: see :func:`run_batch`.
    log_compression: the members' log compression, as ``fusionkit run --log-compression`` spells it (none, lz4,
    zstd, zstd:LEVEL; None: the stage logger's default); checked here, before any member runs.

    Returns the :class:`BatchResult` (:func:`summary_text` says it in words); failed runs do not raise. Raises :class:`BatchError` (a FusionkitError and a ValueError) for a bad plan: no file
    matches, both or neither of inputs/seeds, bad seeds, a parameter not written NODE.PARAM.
    """
    if (inputs is None) == (seeds is None):
        raise BatchError(
            "give either --inputs GLOB with --input-param NODE.PARAM, or --seeds A..B with --seed-param NODE.PARAM"
        )
    if log_compression is not None:
        from .log.writer import LogWriteError, compression_options

        try:
            compression_options(log_compression)
        except LogWriteError as exc:
            raise BatchError(f"--log-compression: {exc}") from None
    specs = plan_inputs(inputs, input_param) if inputs is not None else plan_seeds(seeds, seed_param)
    if run_function is None and specs:
        # a bad --seed-param or --input-param fails once, here, not once per member
        from .graph import load_graph
        from .plugins import Registry

        with tempfile.TemporaryDirectory(prefix="fusionkit-check-") as scratch:
            load_graph(config, Registry.load(), localize(specs[0], Path(scratch)).overrides)
    fn = (
        run_function
        if run_function is not None
        else EvalRun(tuple(windows) if windows else None, log_compression=log_compression)
    )
    return run_batch(
        config,
        specs,
        out_dir,
        fn,
        workers=workers,
        scheduler=scheduler,
        progress=progress,
        results=results,
        max_result_bytes=max_result_bytes,
    )


def summary_text(config: str | Path, result: BatchResult) -> str:
    """What ``fusionkit batch`` prints: counts, where the results are, each failure, the across-runs table."""
    lines = [
        f"batch {config}: {len(result.records)} runs, {len(result.ok)} ok, {len(result.failed)} failed, "
        f"{result.resumed} resumed; results in {result.out_dir}"
    ]
    lines += [f"  failed {rec['run_id']}: {rec['error']}" for rec in result.failed]
    t3 = table3_across_runs(result.aggregates)
    if t3:
        lines.append(t3.rstrip("\n"))
    return "\n".join(lines)
