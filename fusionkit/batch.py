"""Batch runs: one graph over many recordings or Monte Carlo seeds, in local processes or on a Dask cluster.

A batch is a list of :class:`RunSpec` (an id and the ``--set`` overrides that make the run: the source's
path, or the seed). Each run is executed by a *run function* ``fn(config, spec, run_dir) -> metrics``
(a picklable callable; the default, :class:`EvalRun`, runs the graph with
:func:`fusionkit.runtime.run_config`, logs it to ``run_dir/<id>.mcap`` and evaluates the log with
:func:`fusionkit.evaluate.evaluate_run`); tests and studies inject their own.

Every run ends in one JSON record ``out_dir/runs/<id>.json`` (status "ok" with its metrics, or
"failed" with the error and traceback), written by the coordinating process the moment the run ends.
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
import socket
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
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


def _ids_for(paths: Sequence[Path]) -> list[str]:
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
    paths = sorted(Path(p).resolve() for p in globmod.glob(os.path.expanduser(pattern), recursive=True)
                   if Path(p).exists())
    if not paths:
        raise BatchError(f"--inputs {pattern!r} matches no file or folder")
    return [RunSpec(rid, (f"{input_param}={p}",), str(p)) for rid, p in zip(_ids_for(paths), paths)]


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

    def __call__(self, config: str, spec: RunSpec, run_dir: Path) -> dict[str, Any]:
        from .evaluate import evaluate_run
        from .runtime import run_config

        from .plugins import Registry

        log = Path(run_dir) / f"{spec.run_id}.mcap"
        registry = Registry.load()
        summary = run_config(config, output=log, overrides=spec.overrides, chunk_seconds=self.chunk_seconds,
                             progress=False, registry=registry)
        empty = [n for n, plugin in summary.nodes.items() if registry.plugins.get(plugin) is not None
                 and registry.plugins[plugin].kind == "estimator"
                 and not any(k.startswith(f"/{n}/") for k in summary.samples)]
        if empty:
            # an "ok" member without estimates would silently shrink the aggregate
            raise FusionkitError(f"estimator node(s) {', '.join(map(repr, empty))} produced no records; "
                                 f"warnings: {summary.warnings}")
        return evaluate_run(log, self.windows).metrics()


def execute_run(run_function: RunFunction, config: str, spec: RunSpec, run_dir: str) -> dict[str, Any]:
    """Run one member and return its record; never raises for a failure of the run itself.

    The record: run_id, label, overrides, status ("ok" or "failed"), error, traceback, metrics,
    wall_seconds, host, pid, log (the run's MCAP when one was written).
    """
    started = time.perf_counter()
    rec: dict[str, Any] = {"run_id": spec.run_id, "label": spec.label, "overrides": list(spec.overrides),
                           "host": socket.gethostname(), "pid": os.getpid()}
    try:
        Path(run_dir).mkdir(parents=True, exist_ok=True)
        metrics = run_function(config, spec, Path(run_dir))
        rec.update(status="ok", error=None, traceback=None, metrics=report.to_jsonable(dict(metrics or {})))
    except Exception as exc:  # any failure of one run is its record, not the batch's end
        rec.update(status="failed", error=f"{type(exc).__name__}: {exc}", traceback=traceback.format_exc(), metrics={})
    from .log import partial_path

    log = Path(run_dir) / f"{spec.run_id}.mcap"
    # a member that failed keeps its log under the .partial name (docs/logs.md)
    rec["log"] = next((str(p) for p in (log, partial_path(log)) if p.exists()), None)
    rec["wall_seconds"] = time.perf_counter() - started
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
        parts += [f"Window {window} s: mean across runs ± SD across runs, deg", "",
                  "| angle | " + " | ".join(f"{n} MV | {n} SD" for n in names) + " |",
                  "|---|" + "---:|---:|" * len(names)]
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


def _pool_pass(run_function, config, todo, run_dir, workers, broken: list[RunSpec]):
    """Run ``todo`` in one process pool, yielding (spec, record); specs lost to a dead worker go to ``broken``."""
    # spawn, not fork: the coordinating process may hold threads (tqdm, a Dask client), and a forked
    # child of a threaded process can deadlock
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_die_with_parent,
                               initargs=(os.getpid(),))
    try:
        futures = {pool.submit(execute_run, run_function, config, spec, run_dir): spec for spec in todo}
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


def _local_results(run_function, config, todo, run_dir, workers) -> Generator[tuple[RunSpec, dict[str, Any]], None, None]:
    """Runs in local processes. A worker that dies (a crash in native code, os._exit) breaks the whole pool,
    so the runs it took down are run again one per fresh process: only the one that kills its process fails."""
    broken: list[RunSpec] = []
    yield from _pool_pass(run_function, config, todo, run_dir, workers, broken)
    for spec in broken:
        again: list[RunSpec] = []
        yield from _pool_pass(run_function, config, [spec], run_dir, 1, again)
        if again:
            yield spec, _failure(spec, RuntimeError("the run's worker process died (a crash or an exit in the run)"))


def _dask_results(run_function, config, todo, run_dir, scheduler) -> Generator[tuple[RunSpec, dict[str, Any]], None, None]:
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
            fut = client.submit(execute_run, run_function, config, spec, run_dir, pure=False,
                                key=f"fusionkit-run-{spec.run_id}-{os.urandom(4).hex()}")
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
        raise BatchError(f"--scheduler {address!r}: write the scheduler's address as tcp://HOST:PORT "
                         "(for example tcp://127.0.0.1:8786)")
    try:
        with socket.create_connection((m.group(1), int(m.group(2))), timeout=timeout):
            pass
    except OSError as exc:
        raise BatchError(f"--scheduler {address}: no Dask scheduler answers there ({exc.strerror or exc}); "
                         "start one with `dask scheduler`, or check the address") from None


def _failure(spec: RunSpec, exc: BaseException) -> dict[str, Any]:
    """The record of a run whose worker could not return one (it died, or its result did not travel)."""
    return {"run_id": spec.run_id, "label": spec.label, "overrides": list(spec.overrides), "status": "failed",
            "error": f"{type(exc).__name__}: {exc}", "traceback": "".join(traceback.format_exception(exc)),
            "metrics": {}, "log": None, "wall_seconds": math.nan}


def run_batch(config: str | Path, specs: Sequence[RunSpec], out_dir: str | Path,
              run_function: RunFunction | None = None, workers: int | None = None, scheduler: str | None = None,
              progress: bool = True) -> BatchResult:
    """Run every spec (skipping those finished earlier in ``out_dir``), record each as it ends, aggregate.

    config: the YAML graph (passed to the run function as a string path).
    specs: the runs (:func:`plan_inputs`, :func:`plan_seeds`); their ids must be unique.
    run_function: a picklable ``fn(config, spec, run_dir) -> metrics``; default :class:`EvalRun`.
    workers: local processes (default 2); ignored with ``scheduler``.
    scheduler: a Dask scheduler address ("tcp://host:8786"): runs go to that cluster instead. Its workers
    must import fusionkit (and the run function's module) and see ``out_dir`` at the same path.
    progress: a tqdm bar of runs done and failed (shown only when stderr is a terminal).
    """
    ids = [s.run_id for s in specs]
    if len(set(ids)) != len(ids):
        dup = sorted({i for i in ids if ids.count(i) > 1})
        raise BatchError(f"run ids must be unique; repeated: {', '.join(dup)}")
    if workers is not None and workers < 1:
        raise BatchError(f"workers must be at least 1, not {workers}")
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
            stream = (_dask_results(fn, config, todo, str(run_dir), scheduler) if scheduler
                      else _local_results(fn, config, todo, str(run_dir), workers or DEFAULT_WORKERS))
            for spec, rec in stream:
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
    summary = {"out_dir": str(out), "planned": len(specs), "ok": len(result.ok), "failed": len(result.failed),
               "resumed": result.resumed, "pending": pending, "interrupted": result.interrupted,
               "sd_across_runs": "sample SD, ddof=1",
               "runs": [{c: r.get(c) for c in (*base, "overrides", "log")} for r in result.records],
               "aggregate": agg_rows}
    md = [f"# Batch {out}", "",
          f"{len(specs)} runs planned: {len(result.ok)} ok, {len(result.failed)} failed, "
          f"{result.resumed} resumed from an earlier batch, {len(pending)} not run.", ""]
    t3 = table3_across_runs(result.aggregates)
    if t3:
        md += ["Error = estimate - reference; MV and SD per run, then their mean and SD across the ok runs.", "",
               t3]
    md += ["## Runs", "", report.markdown_table(
        [{**r, "error": (r.get("error") or "")[:120].replace("|", "/").replace("\n", " ")} for r in rows],
        base, digits=2), ""]
    md += ["## Aggregate across ok runs (mean, SD with ddof=1)", "",
           report.markdown_table(agg_rows, ("metric", "mean", "sd", "n"), digits=4), ""]
    return [report.write_csv(out / "runs.csv", rows, (*base, *metric_cols)),
            report.write_csv(out / "aggregate.csv", agg_rows, ("metric", "mean", "sd", "n")),
            report.write_json(out / "summary.json", summary),
            report.write_text(out / "summary.md", "\n".join(md))]


def batch_command(config: str | Path, inputs: str | None = None, input_param: str | None = None,
                  seeds: str | Iterable[int] | None = None, seed_param: str | None = None, scheduler: str | None = None,
                  out_dir: str | Path = "batch", workers: int | None = None, progress: bool = True,
                  windows: Sequence[str] | None = None, run_function: RunFunction | None = None) -> BatchResult:
    """``fusionkit batch CONFIG (--inputs GLOB --input-param NODE.PARAM | --seeds A..B --seed-param NODE.PARAM)``.

    config: the YAML graph run for every member.
    inputs, input_param: a glob of recordings (quote it in the shell; ``**`` recurses) and the source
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

    Returns the :class:`BatchResult` (:func:`summary_text` says it in words); failed runs do not raise. Raises :class:`BatchError` (a FusionkitError and a ValueError) for a bad plan: no file
    matches, both or neither of inputs/seeds, bad seeds, a parameter not written NODE.PARAM.
    """
    if (inputs is None) == (seeds is None):
        raise BatchError("give either --inputs GLOB with --input-param NODE.PARAM, "
                         "or --seeds A..B with --seed-param NODE.PARAM")
    specs = plan_inputs(inputs, input_param) if inputs is not None else plan_seeds(seeds, seed_param)
    if run_function is None and specs:
        # a bad --seed-param or --input-param fails once, here, not once per member
        from .graph import load_graph
        from .plugins import Registry

        load_graph(config, Registry.load(), specs[0].overrides)
    fn = run_function if run_function is not None else EvalRun(tuple(windows) if windows else None)
    return run_batch(config, specs, out_dir, fn, workers=workers, scheduler=scheduler, progress=progress)


def summary_text(config: str | Path, result: BatchResult) -> str:
    """What ``fusionkit batch`` prints: counts, where the results are, each failure, the across-runs table."""
    lines = [f"batch {config}: {len(result.records)} runs, {len(result.ok)} ok, {len(result.failed)} failed, "
             f"{result.resumed} resumed; results in {result.out_dir}"]
    lines += [f"  failed {rec['run_id']}: {rec['error']}" for rec in result.failed]
    t3 = table3_across_runs(result.aggregates)
    if t3:
        lines.append(t3.rstrip("\n"))
    return "\n".join(lines)
