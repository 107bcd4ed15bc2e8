"""The `fusionkit` command: thin; it parses arguments and calls the modules that do the work.

Results go to stdout; diagnostics (warnings, progress, errors) to stderr through :mod:`logging`, at the
level that ``-q`` (errors only) and ``-v``/``-vv`` (info, debug) choose.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import traceback
from pathlib import Path

from . import __version__
from .errors import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_USAGE, FusionkitError, NodeRunError, UsageError, exit_code

# Everything else is imported inside the command that needs it: `fusionkit --version` loads no numpy,
# and `fusionkit plugins` no scipy, h5py, mcap or matplotlib (tests/test_cli_startup.py checks it).


log = logging.getLogger("fusionkit")

DESCRIPTION = """\
Attitude and heading estimation (AHRS) from IMU, magnetometer and GPS data.

A pipeline is a YAML graph of plugins: sources read or simulate sensors, calibrators correct them,
estimators (bplpo, ekf, mekf, and any installed plugin) turn them into attitude, and every stage is
logged to an MCAP file you can open in Foxglove or evaluate against a reference."""

EPILOG = """\
getting started:
  fusionkit configs                          the configs that ship with fusionkit
  fusionkit run paper_test1 -o run.mcap      the paper's simulated experiment, test 1
  fusionkit eval run.mcap                    error statistics against the simulated truth
  fusionkit configs copy paper_test1 .       a copy to edit, then: fusionkit run paper_test1.yaml
  fusionkit plugins bplpo                    one plugin's parameters, units, ranges and ports

`fusionkit COMMAND -h` explains each command."""


class _Formatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"fusionkit: {record.levelname.lower()}: {record.getMessage()}"


def _setup_logging(args) -> None:
    level = logging.ERROR if args.quiet else (logging.WARNING, logging.INFO)[min(args.verbose, 1)]
    if args.verbose >= 2:
        level = logging.DEBUG
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_Formatter())
    root = logging.getLogger("fusionkit")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False
    logging.captureWarnings(True)  # a plugin's warnings.warn goes the same way
    pyw = logging.getLogger("py.warnings")
    pyw.handlers[:] = [handler]
    pyw.setLevel(level)


def _registry(args):
    """The plugins; ``args.lazy_plugins`` (set by ``run``): fusionkit's own imported only when a graph names them."""
    from .plugins import Registry

    reg = Registry.load(disabled=args.disable or (), lazy=getattr(args, "lazy_plugins", False))
    for err in reg.errors:
        log.warning("%s", err)
    return reg


def _config(arg: str) -> Path:
    """The graph file named on the command line: a path, or the name of a packaged config."""
    from .packaged import packaged_configs, resolve_config

    path = resolve_config(arg)
    if not path.exists():
        names = ", ".join(packaged_configs()) or "none"
        raise UsageError(
            f"{arg}: no such file, and no packaged config of that name (packaged: {names}; "
            "`fusionkit configs` lists them)"
        )
    return path


def cmd_run(args) -> int:
    from .graph import load_graph
    from .runtime import run_graph

    args.lazy_plugins = True  # import only the plugins the graph names
    reg = _registry(args)
    graph = load_graph(_config(args.config), reg, args.set or ())
    output = args.output
    if output is None and not args.no_log:
        output = Path("runs") / f"{graph.name}.mcap"
    window = None
    log_options = None
    if args.log_compression is not None:
        from .log.writer import LogWriteError, compression_options

        try:
            log_options = compression_options(args.log_compression)
        except LogWriteError as exc:
            raise UsageError(f"--log-compression: {exc}") from None
    if args.realtime is not None:
        from .units import UnitError, parse_quantity

        try:
            window = parse_quantity(args.realtime, "s")
        except UnitError as exc:
            raise UsageError(f"--realtime {args.realtime!r}: {exc}; write a window length such as 20ms") from None
    taps = []
    if args.live is not None:
        from .live import LiveServer, declared_topics

        reg.load_all()  # every record type a declared port may name
        server = LiveServer(args.live or None, topics=declared_topics(graph, reg))
        taps.append(server)
        print(
            f"fusionkit: serving every stage to Foxglove at {server.address} "
            "(Foxglove app: Open connection, Foxglove WebSocket)",
            file=sys.stderr,
            flush=True,
        )
    try:
        summary = run_graph(
            graph,
            reg,
            output,
            args.chunk,
            progress=not args.quiet,
            command=sys.argv,
            taps=taps,
            realtime=True if args.realtime is not None else None,
            window=window,
            log_options=log_options,
        )
    except FusionkitError:
        _say_partial(output)
        raise
    except KeyboardInterrupt:
        _say_partial(output)
        raise
    finally:
        for tap in taps:
            tap.close()
    print(summary.text())
    if args.eval and summary.output is not None:
        from .report import eval_command

        _print_eval(
            eval_command(summary.output, windows=args.window or None, out_dir=args.eval_out, plots=not args.no_plots)
        )
    return 0


def _print_eval(result) -> None:
    from .evaluate import result_markdown

    print(result_markdown(result), end="")
    if result.files:
        print(f"\nwritten to {Path(result.files[0]).parent}: {', '.join(str(f) for f in result.files)}")


def _say_partial(output) -> None:
    from .log import partial_path

    if output is not None and partial_path(output).is_file():
        # part of the failure report, so shown at -q too
        log.error("the log of this run is %s (%s was left as it was)", partial_path(output), output)


def cmd_rerun(args) -> int:
    from .runtime import graph_from_log, run_graph

    from .logtrust import check_graph_from_log, describe_graph
    from .log import read_metadata

    reg = _registry(args)
    graph = graph_from_log(args.log, reg)
    print(describe_graph(graph))
    for concern in check_graph_from_log(graph, read_metadata(args.log), reg, args.output, confirmed=args.yes):
        print(f"fusionkit: warning: confirmed with --yes: {concern}", file=sys.stderr)
    summary = run_graph(graph, reg, args.output, progress=not args.quiet, command=sys.argv)
    print(summary.text())
    return 0


def cmd_validate(args) -> int:
    from .graph import load_graph

    reg = _registry(args)
    graph = load_graph(_config(args.config), reg, args.set or ())
    print(f"{args.config}: ok ({len(graph.nodes)} nodes: {' -> '.join(graph.order)})")
    return 0


def _fmt_default(p) -> str:
    from .node import REQUIRED

    if p.default is REQUIRED:
        return "(required)"
    return json.dumps(p.default) if not isinstance(p.default, str) else p.default


def cmd_plugins(args) -> int:
    keep = False
    if not args.name:
        from . import plugin_cache  # the listing kept from an earlier run: no plugin (nor numpy) imported

        keep = plugin_cache.enabled()
        kept = plugin_cache.load(args.disable or ()) if keep else None
        if kept is not None:
            sys.stdout.write(kept)
            return 0
    reg = _registry(args)
    if args.name:
        from .graph import describe_port  # (and yaml) only to describe one plugin

        try:
            info = reg.get(args.name)
        except KeyError as exc:
            log.error("%s", exc.args[0])
            return 2
        cls = info.cls
        print(f"{info.name} ({info.kind}) from {info.distribution} {info.version}, entry point {info.entry_point}")
        print(f"  {cls.summary}")
        print("parameters:")
        for p in cls.params:
            bits = [p.type + (f"[{p.length}]" if p.length else "")]
            if p.unit:
                bits.append(f"unit {p.unit}")
            bits.append(f"default {_fmt_default(p)}")
            if p.describe_range():
                bits.append(p.describe_range())
            print(f"  {p.name}: {', '.join(bits)}")
            if p.doc:
                print(f"      {p.doc}")
        print("inputs:" + ("" if cls.inputs else " none"))
        for port in cls.inputs:
            print(f"  {describe_port(port)}" + (f": {port.doc}" if port.doc else ""))
        print("outputs:" + ("" if cls.outputs else " none"))
        for port in cls.outputs:
            print(f"  {describe_port(port)}" + (f": {port.doc}" if port.doc else ""))
        return 0
    rows = [
        (
            p.name,
            p.kind,
            f"{p.distribution} {p.version}",
            ", ".join(q.name for q in p.cls.inputs) or "-",
            ", ".join(q.name for q in p.cls.outputs) or "-",
        )
        for kind in ("source", "calibrator", "estimator", "sink")
        for p in reg.by_kind(kind)
    ]
    head = ("name", "kind", "distribution", "inputs", "outputs")
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(4)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[4] for r in [head, *rows]]
    lines += [f"broken: {err}" for err in reg.errors]
    listing = "".join(line + "\n" for line in lines)
    sys.stdout.write(listing)
    if keep and not reg.errors:
        from . import plugin_cache

        plugin_cache.save(args.disable or (), listing)
    return 1 if reg.errors else 0


def cmd_log_info(args) -> int:
    from .log import META_RUN, channel_rows, read_log, run_status

    contents = read_log(args.log, on_corrupt="skip" if args.skip_damaged else "raise")
    rows = channel_rows(contents)
    meta = contents.metadata.get(META_RUN, {})
    t0 = min((r["start"] for r in rows if r["count"]), default=math.nan)
    t1 = max((r["end"] for r in rows if r["count"]), default=math.nan)
    print(f"{args.log}: {len(rows)} channels, {sum(r['count'] for r in rows)} messages, duration {t1 - t0:.3f} s")
    print(f"status: {run_status(contents)}")
    origin = (contents.metadata.get("fusionkit.log") or {}).get("time_origin")
    if isinstance(origin, dict):
        print(f"log time: t = 0 s is {origin.get('utc')} ({origin.get('how')})")
    for d in contents.damage:
        print(f"damaged: {d.text(contents.origin_ns)}")
    w = max([len(r["topic"]) for r in rows] + [5])
    print(f"{'topic'.ljust(w)}  {'type':<16} {'count':>8} {'rate Hz':>9} {'start s':>9} {'end s':>9}")
    for r in rows:
        print(
            f"{r['topic'].ljust(w)}  {r['type']:<16} {r['count']:>8} {r['rate_hz']:>9.2f} {r['start']:>9.3f} "
            f"{r['end']:>9.3f}"
        )
    if "graph" in meta:
        print(f"graph: {meta['graph'].get('name')}; command: {' '.join(meta.get('command', []))}")
    return 0


def cmd_log_export(args) -> int:
    if args.ros2:
        from .ros2 import export_ros2

        counts = export_ros2(args.log, args.output, frame_id=args.frame_id, topics=args.topic or None)
        print(
            f"wrote {args.output}: "
            + ", ".join(f"{t} ({n} geometry_msgs/QuaternionStamped)" for t, n in counts.items())
        )
        return 0
    if not args.topic or len(args.topic) != 1:
        raise UsageError(
            "log export: give one --topic (the stream to write as CSV or Parquet), or --ros2 "
            "(the attitudes as ROS 2 messages)"
        )
    from .log.export import export

    out = export(
        args.log, args.topic[0], args.output, fmt=args.format, on_corrupt="skip" if args.skip_damaged else "raise"
    )
    print(f"wrote {out}")
    return 0


def cmd_eval(args) -> int:
    from .report import eval_command

    _print_eval(eval_command(args.log, windows=args.window or None, out_dir=args.out, plots=not args.no_plots))
    return 0


def cmd_batch(args) -> int:
    from .batch import MAX_RESULT_BYTES, batch_command, summary_text

    if args.max_result_mb is not None and not (math.isfinite(args.max_result_mb) and args.max_result_mb >= 0):
        raise UsageError(f"--max-result-mb must be a finite number of MiB, at least 0, not {args.max_result_mb}")
    limit = MAX_RESULT_BYTES if args.max_result_mb is None else int(args.max_result_mb * 2**20)
    result = batch_command(
        _config(args.config),
        inputs=args.inputs,
        input_param=args.input_param,
        seeds=args.seeds,
        seed_param=args.seed_param,
        scheduler=args.scheduler,
        out_dir=args.out,
        workers=args.workers,
        progress=not args.quiet,
        results=args.results,
        max_result_bytes=limit,
        log_compression=args.log_compression,
    )
    print(summary_text(args.config, result))
    return 0 if not getattr(result, "failed", None) else 1


def cmd_configs(args) -> int:
    from .packaged import EXAMPLES, config_summary, copy_packaged, packaged_configs

    if args.action == "copy":
        if not args.name:
            raise FusionkitError("configs copy: name the config to copy (`fusionkit configs` lists them)")
        print(f"wrote {copy_packaged(args.name, args.dest)}")
        return 0
    if args.action not in (None, "list"):
        raise FusionkitError(
            f"configs: unknown action {args.action!r}; use `fusionkit configs` or `fusionkit configs copy NAME [DEST]`"
        )
    configs = packaged_configs()
    w = max([len(n) for n in configs] + [len(EXAMPLES)])
    for name, f in configs.items():
        print(f"{name.ljust(w)}  {config_summary(f)}")
    print(f"{EXAMPLES.ljust(w)}  short scripts that use fusionkit from Python (a folder; `configs copy examples`)")
    return 0


def cmd_schema(args) -> int:
    from .schema import graph_schema

    text = json.dumps(graph_schema(_registry(args), args.only or None), indent=1)
    if args.output:
        Path(args.output).write_text(text + "\n")
        log.info("wrote %s", args.output)
    else:
        print(text)
    return 0


def cmd_export_fmu(args) -> int:
    from .fmu.export import ExportError
    from .fmu.from_graph import export_from_graph
    from .graph import load_graph

    reg = _registry(args)
    graph = load_graph(_config(args.config), reg, args.set or ())
    try:
        path = export_from_graph(
            graph,
            args.node,
            fmi_version=args.fmi,
            output=Path(args.output),
            log=args.log,
            stop_time=args.stop_time,
            step_size=args.step_size,
        )
    except (ExportError, ValueError, FusionkitError) as exc:
        # what cannot be exported (node, parameters, a log without the fitted calibrations) is a usage error
        raise UsageError(f"export-fmu: {exc}") from None
    print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        default=argparse.SUPPRESS,
        help="errors only: no progress bar, no warnings",
    )
    common.add_argument(
        "-v", "--verbose", action="count", default=argparse.SUPPRESS, help="more diagnostics on stderr (-vv: debug)"
    )
    ap = argparse.ArgumentParser(
        prog="fusionkit",
        description=DESCRIPTION,
        epilog=EPILOG,
        parents=[common],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--version", action="version", version=f"fusionkit {__version__}")
    ap.add_argument(
        "--traceback",
        action="store_true",
        help="on an error, also print the Python traceback (file and line, also inside plugins)",
    )
    ap.add_argument(
        "--disable",
        action="append",
        metavar="PLUGIN",
        help="disable a plugin (by name) or an entry point (by entry-point name); repeatable; "
        "FUSIONKIT_DISABLE_PLUGINS=a,b does the same",
    )
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name, **kw):  # every command takes -q and -v too, before or after its name
        return sub.add_parser(name, parents=[common], **kw)

    config_help = "a graph file (YAML), or the name of a packaged config (`fusionkit configs`)"

    def with_set(p):
        p.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE", help="override a parameter")

    p = add(
        "run",
        help="run a graph and log every stage to MCAP",
        description="Run a graph: every node's outputs are logged to an MCAP file, and a summary "
        "(records, counters, warnings per node) is printed at the end.",
    )
    p.add_argument("config", help=config_help)
    p.add_argument("-o", "--output", help="MCAP log (default runs/<graph name>.mcap)")
    p.add_argument("--no-log", action="store_true", help="do not write a log")
    p.add_argument(
        "--log-compression",
        default=None,
        metavar="CODEC",
        help="compress the log's chunks: none (the default: the fastest, about 1.8x the size of zstd's), lz4, "
        "zstd (level -3) or zstd:LEVEL (docs/logs.md: the sizes and costs)",
    )
    p.add_argument("--chunk", type=float, help="window length, s (default: the graph's, or 1 s)")
    p.add_argument("--eval", action="store_true", help="evaluate the estimators against the reference afterwards")
    p.add_argument("--eval-out", default=None, help="folder for the evaluation's tables and plots")
    p.add_argument("--window", action="append", help="evaluation window A:B in s (repeatable)")
    p.add_argument("--no-plots", action="store_true", help="with --eval: tables only, no PNG plots")
    p.add_argument(
        "--realtime",
        nargs="?",
        const="20ms",
        metavar="WINDOW",
        help="close windows by the wall clock, WINDOW long (default 20ms); recorded sources are "
        "replayed at their recording's rate (a graph with a live source always runs so)",
    )
    p.add_argument(
        "--live",
        nargs="?",
        const="",
        metavar="HOST:PORT",
        help="serve every stage to the Foxglove app over its WebSocket protocol (default 127.0.0.1:8765)",
    )
    with_set(p)
    p.set_defaults(func=cmd_run)

    p = add("rerun", help="run again the graph a log was written by, from the log's metadata alone")
    p.add_argument("log")
    p.add_argument("-o", "--output", required=True, help="the new MCAP log")
    p.add_argument(
        "--yes",
        action="store_true",
        help="run even if the log's graph touches files outside the new log's folder, or names plugin "
        "versions that are not installed (the graph is shown first)",
    )
    p.set_defaults(func=cmd_rerun)

    p = add(
        "validate",
        help="check a graph without running it",
        description="Check a graph: plugins, parameters (types, units, ranges), wiring and each "
        "plugin's own rules; every problem is reported with its file and line.",
    )
    p.add_argument("config", help=config_help)
    with_set(p)
    p.set_defaults(func=cmd_validate)

    p = add("plugins", help="list the installed plugins, or describe one")
    p.add_argument("name", nargs="?", help="a plugin name: its parameters (type, unit, default, range) and ports")
    p.set_defaults(func=cmd_plugins)

    p = add("log", help="inspect a run log")
    lsub = p.add_subparsers(dest="log_command", required=True)
    q = lsub.add_parser("info", help="channels, counts, rates, duration")
    q.add_argument("log")
    q.add_argument("--skip-damaged", action="store_true", help="list what is readable in a log with damaged chunks")
    q.set_defaults(func=cmd_log_info)
    q = lsub.add_parser("export", help="one stream of a log to CSV or Parquet, or its attitudes as ROS 2 messages")
    q.add_argument("log")
    q.add_argument(
        "--topic",
        action="append",
        help="the stream, e.g. /mekf/attitude (see `fusionkit log info`); with --ros2: only these "
        "attitude topics (repeatable; default all)",
    )
    q.add_argument("-o", "--output", required=True, help="FILE.csv or FILE.parquet; with --ros2 the bag, FILE.mcap")
    q.add_argument("--format", choices=("csv", "parquet"), help="default: from the output's suffix")
    q.add_argument("--skip-damaged", action="store_true", help="export what is readable from a damaged log")
    q.add_argument(
        "--ros2",
        action="store_true",
        help="every attitude as geometry_msgs/QuaternionStamped, base_link (FLU) relative to ENU",
    )
    q.add_argument("--frame-id", default="map", help="with --ros2: header.frame_id of the ENU world frame")
    q.set_defaults(func=cmd_log_export)

    p = add("eval", help="each estimator's attitude error against the reference of a run log")
    p.add_argument("log")
    p.add_argument("--window", action="append", help="window A:B in s (A: or :B open), repeatable")
    p.add_argument("--out", help="folder for the CSV, JSON and PNG files")
    p.add_argument("--no-plots", action="store_true", help="tables only, no PNG plots")
    p.set_defaults(func=cmd_eval)

    p = add("batch", help="one graph over many recordings or simulator seeds")
    p.add_argument("config", help=config_help)
    p.add_argument(
        "--inputs",
        help="glob of recordings, local or an fsspec URL (s3://bucket/*.hdf5); each run "
        "sets --input-param to one file or folder",
    )
    p.add_argument("--input-param", help="NODE.PARAM that takes the recording's path")
    p.add_argument("--seeds", help="A..B: Monte Carlo runs, each setting --seed-param")
    p.add_argument("--seed-param", help="NODE.PARAM that takes the seed")
    p.add_argument("--scheduler", help="address of a Dask scheduler (default: local processes)")
    p.add_argument("--workers", type=int, help="local worker processes (default 2)")
    p.add_argument("--out", default="batch", help="output folder (resumable)")
    p.add_argument(
        "--results",
        metavar="URL",
        help="the workers write each member's log there (an fsspec folder such as s3://bucket/batch) "
        "instead of sending it back (default: the logs come back into --out)",
    )
    p.add_argument(
        "--max-result-mb",
        type=float,
        default=None,
        metavar="MB",
        help="the most a member's log may weigh when it travels back from a worker "
        "(default 256, fusionkit.batch.MAX_RESULT_BYTES); a member above it fails, saying so",
    )
    p.add_argument(
        "--log-compression",
        default=None,
        metavar="CODEC",
        help="compress the members' logs as `fusionkit run --log-compression` does: none (the default), lz4, zstd "
        "or zstd:LEVEL (docs/logs.md: the sizes and costs)",
    )
    p.set_defaults(func=cmd_batch)

    p = add("export-fmu", help="export an estimator node as an FMI 2.0 or 3.0 co-simulation FMU")
    p.add_argument("config", help=config_help)
    p.add_argument("--node", required=True)
    p.add_argument("--fmi", type=int, choices=(2, 3), default=2)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--log", help="a run log of this graph: the calibrations fitted in it go into the FMU")
    p.add_argument(
        "--stop-time",
        type=float,
        metavar="S",
        help="the default experiment's stop time, s (default: the log's duration plus one step)",
    )
    p.add_argument(
        "--step-size",
        type=float,
        default=0.02,
        metavar="S",
        help="the default experiment's communication step, s (default 0.02)",
    )
    with_set(p)
    p.set_defaults(func=cmd_export_fmu)

    p = add(
        "configs",
        help="list the packaged configs, or copy one (or the examples) to edit",
        description="The configs that ship inside fusionkit run by name (`fusionkit run "
        "paper_test1`); `copy` writes one into a folder of yours.",
    )
    p.add_argument("action", nargs="?", choices=("list", "copy"), help="list (default) or copy")
    p.add_argument("name", nargs="?", help="with copy: a packaged config, or 'examples'")
    p.add_argument("dest", nargs="?", help="with copy: the folder or file to write (default: here)")
    p.set_defaults(func=cmd_configs)

    p = add(
        "schema",
        help="print the JSON Schema of the graph format (for editors)",
        description="A JSON Schema of the graph format generated from the installed plugins' "
        "parameter and port declarations. Editors with the YAML language server "
        "use it through the `# yaml-language-server: $schema=...` first line.",
    )
    p.add_argument("-o", "--output", help="write it to this file instead of stdout")
    p.add_argument(
        "--only",
        action="append",
        metavar="DISTRIBUTION",
        help="only the plugins of this distribution (repeatable); configs/fusionkit.schema.json is "
        "written with --only fusionkit --only fusionkit-peers --only fusionkit-complementary",
    )
    p.set_defaults(func=cmd_schema)
    # --traceback is also accepted after the command name (SUPPRESS: it does not reset the global one)
    for parser in [*sub.choices.values(), *lsub.choices.values()]:
        parser.add_argument("--traceback", action="store_true", default=argparse.SUPPRESS, help=argparse.SUPPRESS)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Run one command; every failure ends in one ``fusionkit: error:`` line and its exit code (see
    :func:`fusionkit.errors.exit_code`), a Python traceback only with ``--traceback``."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help / --version (0) or a usage error (2)
        return int(exc.code or 0) if not isinstance(exc.code, str) else EXIT_USAGE
    # -q and -v are accepted before and after the command name; their defaults are set here, not in the
    # parsers, which share the option objects (a default set on one would reach the others)
    args.quiet = getattr(args, "quiet", False)
    args.verbose = getattr(args, "verbose", 0)
    _setup_logging(args)
    show_tb = bool(getattr(args, "traceback", False))
    try:
        code = args.func(args)
        # a pipe's output is block-buffered: flush here, where a closed pipe is handled, not at exit
        if sys.stdout is not None:  # None: started with stdout closed, and print() wrote nothing
            sys.stdout.flush()
        return code
    except KeyboardInterrupt:
        print("fusionkit: interrupted; the log written so far is readable", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # the reader of our output went away (`fusionkit ... | head`): stop quietly. What is left in stdout's
        # buffer goes to /dev/null, else Python's flush at exit fails again ("Exception ignored", exit 120)
        _stdout_to_devnull()
        print("fusionkit: output pipe closed by the reader; output truncated", file=sys.stderr)
        return EXIT_FAILED
    except BaseException as exc:  # noqa: BLE001 - the one place where every failure becomes a message
        if isinstance(exc, SystemExit):
            raise
        print(f"fusionkit: error: {_describe(exc, getattr(args, 'log', None))}", file=sys.stderr)
        if show_tb:
            traceback.print_exception(exc, file=sys.stderr)
        elif not isinstance(exc, FusionkitError) or isinstance(exc, NodeRunError):
            print("fusionkit: run again with --traceback to see where it was raised", file=sys.stderr)
        return exit_code(exc)


def console() -> int:
    """The ``fusionkit`` program (the console script and ``python -m fusionkit``): :func:`main`, then the
    process ends. The objects still alive are frozen first: the interpreter's finalization would otherwise
    run the cyclic collector over all of them, about a twentieth of a short run's instructions (callgrind)
    for garbage the process's exit frees anyway. (Not in :func:`main`, which tests call in-process.)"""
    import gc

    code = main()
    gc.freeze()
    return code


def _stdout_to_devnull() -> None:
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, sys.stdout.fileno())
        os.close(fd)
    except (OSError, ValueError, AttributeError):  # stdout is no file (a test's capture): replace the object
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass


def _describe(exc: BaseException, log: str | None = None) -> str:
    """One line for an exception that reached the command line; ``log``: the run log the command was given."""
    if log and not isinstance(exc, (FusionkitError, MemoryError, OSError)):
        # the log's bytes went through a decoder (zstd, lz4, JSON, the MCAP reader) that gave up on them
        return (
            f"{log}: cannot read it as a run log: {type(exc).__name__}: {exc} (damaged, cut short, or not a "
            "fusionkit MCAP log?)"
        )
    if log and isinstance(exc, FusionkitError) and Path(log).name not in str(exc):
        return f"{log}: {exc}"
    if isinstance(exc, FusionkitError):
        return str(exc)
    if isinstance(exc, MemoryError):
        return "out of memory (a config or file much larger than expected?)"
    if isinstance(exc, OSError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror}"
    return f"unexpected {type(exc).__name__}: {exc} (a bug in fusionkit or a plugin; please report it)"


if __name__ == "__main__":
    sys.exit(main())
