"""The `fusionkit` command: thin; it parses arguments and calls the modules that do the work."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from . import __version__
from .errors import FusionkitError
from .graph import describe_port, load_graph
from .node import REQUIRED
from .plugins import Registry


def _registry(args) -> Registry:
    reg = Registry.load(disabled=args.disable or ())
    for err in reg.errors:
        print(f"fusionkit: warning: {err}", file=sys.stderr)
    return reg


def cmd_run(args) -> int:
    from .runtime import run_graph

    reg = _registry(args)
    graph = load_graph(args.config, reg, args.set or ())
    output = args.output
    if output is None and not args.no_log:
        output = Path("runs") / f"{graph.name}.mcap"
    try:
        summary = run_graph(graph, reg, output, args.chunk, progress=not args.quiet, command=sys.argv)
    except FusionkitError:
        _say_partial(output)
        raise
    except KeyboardInterrupt:
        _say_partial(output)
        raise
    print(summary.text())
    if args.eval and output is not None:
        from .report import eval_command

        eval_command(summary.output, windows=args.window or None, out_dir=args.eval_out, plots=not args.no_plots)
    return 0


def _say_partial(output) -> None:
    from .log import partial_path

    if output is not None and partial_path(output).is_file():
        print(f"fusionkit: the log of this run is {partial_path(output)} ({output} was left as it was)",
              file=sys.stderr)


def cmd_rerun(args) -> int:
    from .runtime import graph_from_log, run_graph

    reg = _registry(args)
    graph = graph_from_log(args.log, reg)
    summary = run_graph(graph, reg, args.output, progress=not args.quiet, command=sys.argv)
    print(summary.text())
    return 0


def cmd_validate(args) -> int:
    reg = _registry(args)
    graph = load_graph(args.config, reg, args.set or ())
    print(f"{args.config}: ok ({len(graph.nodes)} nodes: {' -> '.join(graph.order)})")
    return 0


def _fmt_default(p) -> str:
    if p.default is REQUIRED:
        return "(required)"
    return json.dumps(p.default) if not isinstance(p.default, str) else p.default


def cmd_plugins(args) -> int:
    reg = _registry(args)
    if args.name:
        try:
            info = reg.get(args.name)
        except KeyError as exc:
            print(f"fusionkit: {exc.args[0]}", file=sys.stderr)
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
    rows = [(p.name, p.kind, f"{p.distribution} {p.version}",
             ", ".join(q.name for q in p.cls.inputs) or "-", ", ".join(q.name for q in p.cls.outputs) or "-")
            for kind in ("source", "calibrator", "estimator", "sink") for p in reg.by_kind(kind)]
    head = ("name", "kind", "distribution", "inputs", "outputs")
    widths = [max(len(r[i]) for r in rows + [head]) for i in range(4)]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)) + "  " + head[4])
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths)) + "  " + r[4])
    for err in reg.errors:
        print(f"broken: {err}")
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
        print(f"{r['topic'].ljust(w)}  {r['type']:<16} {r['count']:>8} {r['rate_hz']:>9.2f} {r['start']:>9.3f} "
              f"{r['end']:>9.3f}")
    if "graph" in meta:
        print(f"graph: {meta['graph'].get('name')}; command: {' '.join(meta.get('command', []))}")
    return 0


def cmd_log_export(args) -> int:
    from .log.export import export

    out = export(args.log, args.topic, args.output, fmt=args.format,
                 on_corrupt="skip" if args.skip_damaged else "raise")
    print(f"wrote {out}")
    return 0


def cmd_eval(args) -> int:
    from .report import eval_command

    eval_command(args.log, windows=args.window or None, out_dir=args.out, plots=not args.no_plots)
    return 0


def cmd_batch(args) -> int:
    from .batch import batch_command

    seeds = None
    if args.seeds:
        a, _, b = args.seeds.partition("..")
        try:
            seeds = list(range(int(a), int(b) + 1))
        except ValueError:
            raise FusionkitError(f"--seeds {args.seeds!r}: write A..B, for example 1..10") from None
    result = batch_command(args.config, inputs=args.inputs, input_param=args.input_param, seeds=seeds,
                           seed_param=args.seed_param, scheduler=args.scheduler, out_dir=args.out,
                           workers=args.workers, progress=not args.quiet)
    return 0 if not getattr(result, "failed", None) else 1


def cmd_export_fmu(args) -> int:
    from .fmu.export import ExportError
    from .fmu.from_graph import export_from_graph

    reg = _registry(args)
    graph = load_graph(args.config, reg, args.set or ())
    try:
        path = export_from_graph(graph, args.node, fmi_version=args.fmi, output=Path(args.output), log=args.log,
                                 stop_time=args.stop_time, step_size=args.step_size)
    except (ExportError, ValueError) as exc:
        raise FusionkitError(f"export-fmu: {exc}") from None
    print(f"wrote {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fusionkit", description=__doc__)
    ap.add_argument("--version", action="version", version=f"fusionkit {__version__}")
    ap.add_argument("--disable", action="append", metavar="PLUGIN",
                    help="disable a plugin or entry point by name (repeatable)")
    sub = ap.add_subparsers(dest="command", required=True)

    def with_set(p):
        p.add_argument("--set", action="append", metavar="NODE.PARAM=VALUE", help="override a parameter")

    p = sub.add_parser("run", help="run a YAML graph and log every stage to MCAP")
    p.add_argument("config")
    p.add_argument("-o", "--output", help="MCAP log (default runs/<graph name>.mcap)")
    p.add_argument("--no-log", action="store_true", help="do not write a log")
    p.add_argument("--chunk", type=float, help="window length, s (default: the graph's, or 1 s)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.add_argument("--eval", action="store_true", help="evaluate the estimators against the reference afterwards")
    p.add_argument("--eval-out", default=None, help="folder for the evaluation's tables and plots")
    p.add_argument("--window", action="append", help="evaluation window A:B in s (repeatable)")
    p.add_argument("--no-plots", action="store_true")
    with_set(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("rerun", help="run again the graph a log was written by, from the log's metadata alone")
    p.add_argument("log")
    p.add_argument("-o", "--output", required=True, help="the new MCAP log")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_rerun)

    p = sub.add_parser("validate", help="check a graph without running it")
    p.add_argument("config")
    with_set(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("plugins", help="list plugins, or describe one")
    p.add_argument("name", nargs="?")
    p.set_defaults(func=cmd_plugins)

    p = sub.add_parser("log", help="inspect a run log")
    lsub = p.add_subparsers(dest="log_command", required=True)
    q = lsub.add_parser("info", help="channels, counts, rates, duration")
    q.add_argument("log")
    q.add_argument("--skip-damaged", action="store_true", help="list what is readable in a log with damaged chunks")
    q.set_defaults(func=cmd_log_info)
    q = lsub.add_parser("export", help="one stream of a log to CSV or Parquet")
    q.add_argument("log")
    q.add_argument("--topic", required=True, help="the stream, e.g. /mekf/attitude (see `fusionkit log info`)")
    q.add_argument("-o", "--output", required=True, help="FILE.csv or FILE.parquet")
    q.add_argument("--format", choices=("csv", "parquet"), help="default: from the output's suffix")
    q.add_argument("--skip-damaged", action="store_true", help="export what is readable from a damaged log")
    q.set_defaults(func=cmd_log_export)

    p = sub.add_parser("eval", help="each estimator's attitude error against the reference of a run log")
    p.add_argument("log")
    p.add_argument("--window", action="append", help="window A:B in s (A: or :B open), repeatable")
    p.add_argument("--out", help="folder for the CSV, JSON and PNG files")
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("batch", help="one graph over many recordings or simulator seeds")
    p.add_argument("config")
    p.add_argument("--inputs", help="glob of recordings; each run sets --input-param to one file")
    p.add_argument("--input-param", help="NODE.PARAM that takes the recording's path")
    p.add_argument("--seeds", help="A..B: Monte Carlo runs, each setting --seed-param")
    p.add_argument("--seed-param", help="NODE.PARAM that takes the seed")
    p.add_argument("--scheduler", help="address of a Dask scheduler (default: local processes)")
    p.add_argument("--workers", type=int, help="local worker processes (default 2)")
    p.add_argument("--out", default="batch", help="output folder (resumable)")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_batch)

    p = sub.add_parser("export-fmu", help="export an estimator node as an FMI 2.0 or 3.0 co-simulation FMU")
    p.add_argument("config")
    p.add_argument("--node", required=True)
    p.add_argument("--fmi", type=int, choices=(2, 3), default=2)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--log", help="a run log of this graph: the calibrations fitted in it go into the FMU")
    p.add_argument("--stop-time", type=float, metavar="S",
                   help="the default experiment's stop time, s (default: the log's duration plus one step)")
    p.add_argument("--step-size", type=float, default=0.02, metavar="S",
                   help="the default experiment's communication step, s (default 0.02)")
    with_set(p)
    p.set_defaults(func=cmd_export_fmu)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except FusionkitError as exc:
        print(f"fusionkit: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fusionkit: interrupted; the log written so far is readable", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
