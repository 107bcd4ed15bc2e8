"""Runs a validated graph over timestamped, multi-rate streams, in time windows.

The runtime cuts time into windows ``[t, t + chunk)``. In each window it asks every source for its
records before the window's end, then calls every other node, in topological order, with all records of
the window on each of its connected inputs. Nodes therefore see only the past, and each sees its inputs
complete up to the window's end, so with nodes that keep their state across calls the result does not
depend on the window length (tested). After a window in which no source had a record, the next one runs
up to the end of the window holding the next record any source has (``Source.next_time``): a long pause, or
a stamp far ahead that a source kept, costs one window rather than one per ``chunk`` of it. Streams move as
columnar :class:`~fusionkit.records.Chunk` objects.

Every output port is logged to MCAP as ``/<node>/<port>`` when a log path is given. A failure in a node
stops the run with :class:`~fusionkit.errors.NodeRunError` naming the node and the time; the log written
so far is closed properly, with the error in its summary.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from . import __version__
from .errors import FusionkitError, NodeRunError
from .graph import Graph, load_graph, parse_graph
from .node import Estimator, Node, NodeContext, Source
from .plugins import Registry
from .records import Chunk


@dataclass
class RunSummary:
    """What a run did: per node its counters and warnings, per port its record count, and the log file."""

    graph: str
    output: Path | None
    nodes: dict[str, str]  # node -> plugin
    samples: dict[str, int]  # "/node/port" -> records
    counters: dict[str, dict[str, int]]
    warnings: dict[str, list[str]]
    wall_seconds: float
    sim_seconds: float
    status: str = "ok"
    error: str | None = None
    fitted: dict[str, dict[str, Any]] = field(default_factory=dict)
    node_seconds: dict[str, float] = field(default_factory=dict)  # wall time inside each node's read/process
    log_seconds: float = 0.0  # wall time spent writing the log
    realtime: dict[str, Any] | None = None  # real-time mode: windows, late windows, latency per estimator

    def as_dict(self) -> dict[str, Any]:
        return {
            "graph": self.graph,
            "output": str(self.output) if self.output else None,
            "nodes": self.nodes,
            "samples": self.samples,
            "counters": self.counters,
            "warnings": self.warnings,
            "wall_seconds": self.wall_seconds,
            "sim_seconds": self.sim_seconds,
            "status": self.status,
            "error": self.error,
            "fitted": self.fitted,
            "node_seconds": self.node_seconds,
            "log_seconds": self.log_seconds,
            "realtime": self.realtime,
        }

    def text(self) -> str:
        lines = [
            f"graph {self.graph}: {self.status}, {len(self.nodes)} nodes, "
            f"{self.sim_seconds:.1f} s of data in {self.wall_seconds:.2f} s"
        ]
        for node, plugin in self.nodes.items():
            n = sum(v for k, v in self.samples.items() if k.startswith(f"/{node}/"))
            extra = ", ".join(f"{k} {v}" for k, v in sorted(self.counters.get(node, {}).items()))
            secs = self.node_seconds.get(node, 0.0)
            lines.append(f"  {node:<14} {plugin:<16} {n:>9} records {secs:>7.2f} s" + (f"  ({extra})" if extra else ""))
        for node, ws in self.warnings.items():
            for w in ws[:5]:
                lines.append(f"  warning: {node}: {w}")
            if len(ws) > 5:
                lines.append(f"  warning: {node}: ... {len(ws) - 5} more")
        if self.realtime:
            rt = self.realtime
            lines.append(
                f"  real time: {rt['windows']} windows of {rt['window_s'] * 1e3:g} ms, {rt['late_windows']} "
                f"closed late (max lag {rt['max_lag_s'] * 1e3:.1f} ms)"
            )
            for node, lat in rt["latency"].items():
                lines.append(
                    f"  latency {node}: median {lat['median_ms']:.1f} ms, p99 {lat['p99_ms']:.1f} ms, "
                    f"max {lat['max_ms']:.1f} ms ({lat['n']} estimates)"
                )
        if self.error:
            lines.append(f"  error: {self.error}")
        if self.output:
            lines.append(f"  log: {self.output} ({self.log_seconds:.2f} s writing)")
        return "\n".join(lines)


def versions(registry: Registry) -> dict[str, str]:
    out = {"fusionkit": __version__, "python": sys.version.split()[0], "numpy": np.__version__}
    for p in registry.plugins.values():
        out.setdefault(p.distribution, p.version)
    return out


def instantiate(
    graph: Graph, consumed: dict[str, frozenset[str]] | None = None
) -> tuple[dict[str, Node], dict[str, NodeContext]]:
    """The graph's nodes and their contexts; ``consumed``: per node, the output ports the run reads (None: all)."""
    nodes: dict[str, Node] = {}
    ctxs: dict[str, NodeContext] = {}
    for name in graph.order:
        spec = graph.nodes[name]
        ctx = NodeContext(
            name, base_dir=graph.base_dir, consumed=None if consumed is None else consumed.get(name, frozenset())
        )
        try:
            nodes[name] = spec.plugin.cls(spec.params, ctx)
        except FusionkitError:
            raise
        except Exception as exc:
            raise NodeRunError(name, math.nan, exc) from exc
        ctxs[name] = ctx
    return nodes, ctxs


@dataclass
class _Stage:
    """One node as the window loop needs it, resolved once per run: no dict building per window."""

    name: str
    node: Node
    is_source: bool
    inputs: tuple[tuple[str, str, str, Chunk], ...]  # (port, upstream node, upstream port, empty chunk)
    declared: dict[str, str]  # output port -> record-type name
    topics: dict[str, str]  # output port -> "/node/port"
    estimator: bool


def _stages(graph: Graph, nodes: dict[str, Node], registry: Registry) -> list[_Stage]:
    out = []
    for name in graph.order:
        node, spec = nodes[name], graph.nodes[name]
        ins = tuple((port, a, b, Chunk.empty(_out_type(graph, a, b, registry))) for port, (a, b) in spec.inputs.items())
        out.append(
            _Stage(
                name,
                node,
                isinstance(node, Source),
                ins,
                {p.name: p.types[0] for p in node.outputs},
                {p.name: f"/{name}/{p.name}" for p in node.outputs},  # fusionkit.log.topic_of's names
                node.kind == "estimator",
            )
        )
    return out


@dataclass
class _Pacing:
    """Real-time mode: the run clock (s, in the data's time base) against the host's monotonic clock."""

    window: float
    t0: float
    m0: float = field(default_factory=time.monotonic)
    windows: int = 0
    late: int = 0
    max_lag: float = 0.0
    latencies: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def now(self) -> float:
        return self.t0 + (time.monotonic() - self.m0)

    def wait_until(self, t: float) -> float:
        """Sleep until the run clock reaches ``t``; return how far past ``t`` it is (>= 0 s: the lag)."""
        while True:
            ahead = t - self.now()
            if ahead <= 0:
                return -ahead
            time.sleep(ahead)

    def stats(self) -> dict[str, Any]:
        lat = {}
        for node, parts in self.latencies.items():
            v = np.concatenate(parts) * 1e3 if parts else np.empty(0)
            if len(v):
                lat[node] = {
                    "n": int(len(v)),
                    "median_ms": float(np.median(v)),
                    "p99_ms": float(np.percentile(v, 99)),
                    "max_ms": float(v.max()),
                }
        return {
            "window_s": self.window,
            "windows": self.windows,
            "late_windows": self.late,
            "max_lag_s": self.max_lag,
            "latency": lat,
        }


_LATENCY_KEEP = 2_000_000  # latencies kept per node (the first ones of a very long run)


def run_graph(
    graph: Graph,
    registry: Registry,
    output: str | Path | None = None,
    chunk_seconds: float | None = None,
    progress: bool = False,
    command: Iterable[str] | None = None,
    taps: Iterable[Any] = (),
    realtime: bool | None = None,
    window: float | None = None,
    log_options: dict[str, Any] | None = None,
) -> RunSummary:
    """Run ``graph``; log every port to ``output`` (MCAP) if given. ``taps`` get ``tap(topic, chunk)`` calls.
    ``log_options``: further settings of the :class:`~fusionkit.log.StageLogger` (e.g. ``compression``).

    ``realtime``: close windows by the wall clock, ``window`` s long (default 20 ms); recorded sources are
    paced at their recording's rate, live sources (``Source.live``) are asked what they received before
    each window's end. None: real time when the graph has a live source. The summary's ``realtime``
    gives the windows that closed late and each estimator's latency from a sample's time (its arrival,
    on the run clock) to the end of the window that emitted its estimate.
    """
    started = time.perf_counter()
    taps = list(taps)
    # without a log or a tap, only the wired ports are read: the others' values need not be computed
    nodes, ctxs = instantiate(graph, None if output is not None or taps else consumed_ports(graph))
    sources = {n: node for n, node in nodes.items() if isinstance(node, Source)}
    if not sources:
        raise FusionkitError(f"graph {graph.name!r} has no source node")
    live = [n for n, s in sources.items() if getattr(s, "live", False)]
    if realtime is None:
        realtime = bool(live)
    elif not realtime and live:
        raise FusionkitError(
            f"source(s) {', '.join(live)} read a live device; a graph with a live source runs in "
            "real time (fusionkit run --realtime), since its data arrive at the wall clock's pace"
        )
    if realtime:
        chunk = float(window if window is not None else (chunk_seconds or DEFAULT_WINDOW))
    else:
        chunk = float(chunk_seconds or graph.chunk_seconds)
    if not chunk > 0:
        raise FusionkitError(f"the window length must be positive, not {chunk}")
    stages = _stages(graph, nodes, registry)
    logger = None
    samples: dict[str, int] = {}
    last_t: dict[Any, float] = {}  # "/node/port" -> the time of its last record
    pacing: _Pacing | None = None
    t = 0.0
    node_seconds = dict.fromkeys(graph.order, 0.0)
    log_seconds = 0.0
    clock = time.perf_counter
    status, error = "ok", None
    current = ""
    bar = None

    def count(stage: _Stage, outs: dict[str, Chunk]) -> None:
        """``emit`` without a log and a tap: the records are only counted (no clock read for log time)."""
        for port, ch in outs.items():
            n = ch.t.shape[0]
            if n:
                topic = stage.topics[port]
                samples[topic] = samples.get(topic, 0) + n

    def emit(stage: _Stage, outs: dict[str, Chunk], counted: bool = False) -> None:
        """Log and tap a node's window (``counted``: its records are already counted, by the output check)."""
        nonlocal log_seconds
        c0 = clock()
        if not counted:
            count(stage, outs)
        if logger is not None:
            logger.log_outputs(stage.topics, outs)  # one call per node and window
        if taps:
            for port, ch in outs.items():
                if ch.t.shape[0]:
                    topic = stage.topics[port]
                    for tap in taps:
                        tap(topic, ch)
        log_seconds += clock() - c0

    recorded = [s for n, s in sources.items() if n not in live]
    t0 = min((s.start_time() for s in recorded), default=0.0)
    t_last = max((s.end_time() for s in recorded), default=math.inf) if not live else math.inf
    if realtime:
        pacing = _Pacing(chunk, t0)
        # the UTC time of the run clock's t = 0 s, which is a live source's time origin
        wall0 = time.time_ns() - round((time.monotonic() - pacing.m0 + t0) * 1e9)
        for n in live:
            sources[n].anchor(wall0)
    if output is not None:
        from .log import StageLogger  # a run without a log does not import the logger (nor mcap)

        origin, origins = time_origin(sources)
        logger = StageLogger(
            output,
            {
                "graph": graph.as_run(),
                "versions": versions(registry),
                "command": list(command) if command is not None else sys.argv,
                "config": graph.path,
                "base_dir": str(Path(graph.base_dir).resolve()),
                "overrides": graph.overrides,
                "time_origins": origins,
                "clocks": _clocks(sources, realtime),
                "realtime": {"window_s": chunk} if realtime else None,
            },
            time_origin=origin,
            **(log_options or {}),
        )
    hand_on = emit if logger is not None or taps else count
    logged = hand_on is emit  # the window loop's records are counted by the output check itself
    try:
        if pacing is not None:
            for n in live:
                current = n
                sources[n].start(pacing.now)
        bar = _progress(progress and not realtime, t0, t_last)
        t = t0
        source_list = list(sources.values())
        quiet = False  # the last window had no source record: the next may be far ahead (see _next_record)
        while not all(s.exhausted for s in source_list):
            t_end = t + chunk
            if quiet and pacing is None:
                # jump over the windows that no source has a record in: this window runs up to the end of the
                # window holding the next record, as one longer window would (the results do not depend on the
                # window length). One stamp far ahead (a damaged ULog payload) is then one window, not 1e9.
                nxt = _next_record(source_list)
                if nxt is not None and nxt >= t_end and math.isfinite(nxt):
                    t_end = t + (math.floor((nxt - t) / chunk) + 1) * chunk
                    while t_end <= nxt:  # rounding
                        t_end += chunk
            quiet = pacing is None
            if pacing is not None:
                lag = pacing.wait_until(t_end)
                pacing.windows += 1
                if lag > chunk:  # behind by more than a window: this one takes in all that arrived
                    pacing.late += 1
                    pacing.max_lag = max(pacing.max_lag, lag)
                    t_end = pacing.now()
            window: dict[str, dict[str, Chunk]] = {}
            for st in stages:
                current = st.name
                c0 = clock()
                if st.is_source:
                    outs = st.node.read(t_end)
                    if quiet:
                        for ch in outs.values():
                            if ch.t.shape[0]:
                                quiet = False
                                break
                else:
                    ins = {}
                    for port, a, b, empty in st.inputs:
                        ch = window[a].get(b)
                        ins[port] = empty if ch is None else ch
                    outs = st.node.process(ins, t_end)
                node_seconds[st.name] += clock() - c0
                if outs:
                    _check_outputs(st.name, st.declared, outs, t, t_end, last_t, st.topics, samples)
                    if logged:
                        emit(st, outs, True)
                    window[st.name] = outs
                else:
                    window[st.name] = {}
            if pacing is not None:
                now = pacing.now()
                for st in stages:
                    if st.estimator:
                        att = window[st.name].get("attitude")
                        if att is not None and len(att):
                            kept = pacing.latencies.setdefault(st.name, [])
                            if len(kept) * chunk < _LATENCY_KEEP:
                                kept.append(now - att.t)
            t = t_end
            if bar is not None:
                bar.update(min(t, t_last) - bar.n - t0 if math.isfinite(t_last) else 0)
        _finish(stages, last_t, hand_on, node_seconds, clock, t)
        for name in graph.order:
            # an estimator with no output is a run nobody should trust as "ok" without a word
            if isinstance(nodes[name], Estimator) and not any(k.startswith(f"/{name}/") for k in samples):
                ctxs[name].warn(
                    "produced no records (its inputs were empty, or every record was dropped; see the "
                    "sources' counters)"
                )
    except Exception as exc:
        if isinstance(exc, NodeRunError):
            status, error = "failed", str(exc)
            raise
        err = NodeRunError(current, t, exc)
        status, error = "failed", str(err)
        raise err from exc
    except BaseException:
        status, error = "interrupted", f"interrupted at t = {t:.3f} s"
        raise
    finally:
        if bar is not None:
            bar.close()
        for name, node in nodes.items():
            close = getattr(node, "close", None)
            if close is not None:
                try:
                    close()
                except Exception as exc:  # a failing close must not hide the run's own error
                    ctxs[name].warn(f"close failed: {exc}")
        summary = RunSummary(
            graph.name,
            Path(output) if output is not None else None,
            {n: graph.nodes[n].plugin.name for n in graph.order},
            samples,
            {n: dict(c.counters) for n, c in ctxs.items() if c.counters},
            {n: list(c.warnings) for n, c in ctxs.items() if c.warnings},
            time.perf_counter() - started,
            max(0.0, min(t, t_last) - t0) if math.isfinite(t_last) else t - t0,
            status,
            error,
            {n: m for n, node in nodes.items() if (m := _fitted(node))},
            node_seconds,
            log_seconds,
            pacing.stats() if pacing is not None else None,
        )
        if logger is not None:
            # a run that did not end ok keeps its log under the .partial name, beside any good one
            summary.output = logger.close(summary.as_dict() | {"output": str(output)})
    return summary


def _next_record(sources: list[Source]) -> float | None:
    """The earliest next record time of all ``sources`` (inf: none left), or None when one cannot tell."""
    out = math.inf
    for s in sources:
        nxt = s.next_time()
        if nxt is None:
            return None
        out = min(out, nxt)
    return out


DEFAULT_WINDOW = 0.02
"""The real-time window, s: an estimate leaves the pipeline at most this long (plus the work) after its sample."""


def _finish(
    stages: list[_Stage],
    last_t: dict[Any, float],
    emit,
    node_seconds: dict[str, float],
    clock,
    t_end: float,
) -> None:
    """The final pass: each node's ``finish()`` records flow downstream like a window's records.

    In graph order, a processor first processes what its upstream nodes returned from ``finish()``
    (if anything), then finishes; both parts are checked (strictly increasing after the node's earlier
    records), counted, logged, tapped and passed on.
    """
    final: dict[str, dict[str, Chunk]] = {}
    for st in stages:
        if st.is_source:
            final[st.name] = {}
            continue
        c0 = clock()
        outs: dict[str, Chunk] = {}
        ins = {port: final[a].get(b) or empty for port, a, b, empty in st.inputs}
        if any(len(ch) for ch in ins.values()):
            outs = dict(st.node.process(ins, t_end) or {})
        last = st.node.finish() or {}
        node_seconds[st.name] += clock() - c0
        for port, ch in last.items():
            outs[port] = Chunk.concat([outs[port], ch]) if port in outs and len(outs[port]) else ch
        if outs:
            _check_outputs(st.name, st.declared, outs, -math.inf, math.inf, last_t, st.topics)
            emit(st, outs)
        final[st.name] = outs


def consumed_ports(graph: Graph) -> dict[str, frozenset[str]]:
    """Per node, its output ports that another node's input is wired to."""
    wired: dict[str, set[str]] = {name: set() for name in graph.order}
    for spec in graph.nodes.values():
        for a, b in spec.inputs.values():
            wired[a].add(b)
    return {name: frozenset(ports) for name, ports in wired.items()}


def _clocks(sources: dict[str, Source], realtime: bool) -> dict[str, str]:
    """What each source's time stamps are (the log's clock model)."""
    out = {}
    for name, s in sources.items():
        model = getattr(s, "clock_model", None)
        out[name] = model() if callable(model) else "the recording's own time stamps, s"
        if realtime and not getattr(s, "live", False):
            out[name] += "; replayed at the recording's rate (run clock = host monotonic clock from the run's start)"
    return out


def time_origin(sources: dict[str, Source]):
    """The time origin of the log (the first source, in graph order, that knows it) and every source's."""
    found = {}
    for name, src in sources.items():
        origin = src.time_origin()
        if origin is not None:
            found[name] = origin
    first = next(iter(found.values()), None)
    return first, {name: o.as_dict() for name, o in found.items()}


def run_config(
    config: str | Path,
    output: str | Path | None = None,
    overrides: Iterable[str] = (),
    chunk_seconds: float | None = None,
    progress: bool = False,
    registry: Registry | None = None,
    disabled: Iterable[str] = (),
    command: Iterable[str] | None = None,
    log_options: dict[str, Any] | None = None,
) -> RunSummary:
    """Load, validate and run a YAML graph file; see :func:`run_graph`."""
    registry = registry or Registry.load(disabled=disabled)
    graph = load_graph(config, registry, overrides)
    return run_graph(graph, registry, output, chunk_seconds, progress, command, log_options=log_options)


def graph_from_log(log: str | Path, registry: Registry) -> Graph:
    """The graph a log was written by, rebuilt from its metadata alone (relative paths as they were resolved)."""
    import yaml

    from .log import read_metadata

    meta = read_metadata(log)
    if "graph" not in meta:
        damage = "; it is damaged: " + "; ".join(meta["damage"]) if meta.get("damage") else ""
        raise FusionkitError(f"{log}: the log has no 'fusionkit' metadata with the graph it was run with{damage}")
    if not isinstance(meta["graph"], dict):
        raise FusionkitError(f"{log}: the log's 'graph' metadata is not a graph (a mapping with 'nodes')")
    base_dir = meta.get("base_dir", ".")
    try:
        text = yaml.safe_dump(meta["graph"], sort_keys=False)
    except (yaml.YAMLError, RecursionError) as exc:
        raise FusionkitError(f"{log}: the log's 'graph' metadata cannot be read as a graph: {exc}") from None
    return parse_graph(
        text, registry, filename=f"{log} (graph as run)", base_dir=base_dir if isinstance(base_dir, str) else "."
    )


def _out_type(graph: Graph, node: str, port: str, registry: Registry):
    cls = graph.nodes[node].plugin.cls
    tname = next(p.types[0] for p in cls.outputs if p.name == port)
    for rt in cls.record_types:
        if rt.name == tname:
            return rt
    if tname not in registry.record_types:
        registry.load_all()  # a type another plugin defines, which a lazy registry has not imported yet
    return registry.record_types[tname]


def _check_outputs(
    name: str,
    declared: dict[str, str],
    outs: dict[str, Chunk],
    t0: float,
    t1: float,
    last_t: dict[Any, float],
    topics: dict[str, str] | None = None,
    samples: dict[str, int] | None = None,
) -> None:
    """Every output on a declared port, of its type, strictly increasing, inside ``[t0, t1)``, after the last.

    ``last_t`` is keyed by the port's topic (``topics``: port -> "/node/port") or, without ``topics``, by
    ``(node, port)``. ``samples``: the records are also counted there per topic (a run with neither log nor
    tap has nothing else to do with them).
    """
    checked = None  # the time array already found increasing in [t0, t1) (ports of one node often share it)
    bounds = (0.0, 0.0)
    for port, ch in outs.items():
        tname = declared.get(port)
        if tname is None:
            raise FusionkitError(
                f"node {name!r} returned records on port {port!r}, which it does not declare "
                f"(outputs: {', '.join(declared)})"
            )
        if ch.rtype.name != tname:
            raise FusionkitError(
                f"node {name!r} returned {ch.rtype.name!r} records on port {port!r}, which declares {tname!r}"
            )
        t = ch.t
        n = t.shape[0]
        if n == 0:
            continue
        key = (name, port) if topics is None else topics[port]
        if samples is not None:
            samples[key] = samples.get(key, 0) + n  # key is the topic here: samples comes with topics
        prev = last_t.get(key, -math.inf)
        if t is checked:  # the time array of another port of this node, already found in order and inside
            (first, last), ok = bounds, True
        elif ch.ordered:
            # ``ordered`` is set only where the maker has enforced strict increase itself (a recorded source
            # after sanitize or its time-order filter; a C driver that steps only at a later gyro time) and is
            # kept only by row slices; a chunk built by the constructor, as any plugin builds one, does not
            # have it, so its order is tested below (tests/core/test_runtime.py,
            # test_a_source_without_an_order_guarantee_is_checked). What the flag does not vouch for, the
            # window's bounds and the continuity with the stream's earlier records, is still checked here.
            first, last = float(t[0]), float(t[n - 1])
            ok = first >= t0 and last < t1
            if ok:
                checked, bounds = t, (first, last)
        else:
            if n <= 32:  # a few records (real-time windows): Python floats beat numpy's call overhead
                tl = t.tolist()
                first, last = tl[0], tl[-1]
                ok = first >= t0 and last < t1 and all(a < b for a, b in zip(tl, tl[1:]))
            else:
                first, last = float(t[0]), float(t[-1])
                ok = first >= t0 and last < t1 and bool((t[1:] > t[:-1]).all())
            if ok:
                checked, bounds = t, (first, last)
        # "not (a < b)" rather than "a >= b": NaN times fail too
        if not (ok and first > prev):
            raise FusionkitError(
                f"node {name!r}, port {port!r}: records must be strictly increasing in time and inside the window "
                f"[{t0:.6f}, {t1:.6f}) s (after {prev:.6f}); got {float(t[0]):.6f} .. {float(t[-1]):.6f}. A node "
                "may not emit records stamped in the past: that would make results depend on the window length"
            )
        last_t[key] = last


def _fitted(node: Node) -> dict[str, Any]:
    try:
        return node.state_metadata() or {}
    except Exception as exc:
        return {"error": f"state_metadata failed: {exc}"}


def _progress(enabled: bool, t0: float, t1: float):
    if not enabled or not sys.stderr.isatty() or not math.isfinite(t1):
        return None
    from tqdm import tqdm

    return tqdm(
        total=t1 - t0,
        unit="s",
        unit_scale=False,
        desc="run",
        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{elapsed}<{remaining}]",
    )
