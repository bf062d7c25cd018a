"""``cpf analyze`` and ``cpf recover`` (registered by the composition root :mod:`cpf.cli`).

Exit codes: 0 success (warnings about a damaged file or a violated theory bound are
printed, not fatal, unless ``--strict``), 1 ``--strict`` and there were warnings,
2 the file cannot be read at all (not an MCAP file, missing) or bad options.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from cpf.errors import CpfError


def _analyze_one(path: str, args: argparse.Namespace) -> tuple[Any, dict[str, Any]]:
    from cpf.analysis.run import load_run
    from cpf.analysis.summary import AnalysisOptions, analyze

    run = load_run(path)
    opts = AnalysisOptions(settle_t=args.settle)
    return run, analyze(run, opts)


def cmd_analyze(args: argparse.Namespace) -> int:
    from cpf.analysis.summary import compare, render_compare, render_text

    try:
        run, summary = _analyze_one(args.trace, args)
        other = None
        if args.compare:
            _run_b, other = _analyze_one(args.compare, args)
    except (CpfError, OSError) as exc:
        print(f"cpf analyze: error: {exc}", file=sys.stderr)
        return 2
    for w in summary["warnings"]:
        print(f"cpf analyze: warning: {w}", file=sys.stderr)
    if other is not None:
        for w in other["warnings"]:
            print(f"cpf analyze: warning: {args.compare}: {w}", file=sys.stderr)
    written: list[str] = []
    if args.export:
        from cpf.analysis.export import export_parquet

        try:
            written += [str(p) for p in export_parquet(args.trace, args.export)]
        except OSError as exc:
            print(f"cpf analyze: error: --export {args.export}: {exc}", file=sys.stderr)
            return 2
    if args.plots:
        from cpf.analysis.plots import make_plots

        written += [str(p) for p in make_plots(run, summary, args.plots)]
    if args.rrd:
        try:
            from cpf.analysis.rerun_export import export_rrd
        except ModuleNotFoundError as exc:  # pragma: no cover - rerun is a test dependency
            print(f"cpf analyze: error: --rrd needs rerun-sdk ({exc})", file=sys.stderr)
            return 2
        written.append(str(export_rrd(run, summary, args.rrd)))
    if args.json:
        doc: dict[str, Any] = summary
        if other is not None:
            doc = {"a": summary, "b": other, "compare": compare(summary, other)}
        json.dump(doc, sys.stdout, indent=2, sort_keys=False, allow_nan=False, default=str)
        sys.stdout.write("\n")
    else:
        print(render_text(summary))
        if other is not None:
            print()
            print(render_compare(compare(summary, other), only_changed=args.only_changed))
        for p in written:
            print(f"wrote {p}")
    if args.strict and (summary["warnings"] or (other is not None and other["warnings"])):
        return 1
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from cpf.analysis.recover import recover

    try:
        report = recover(args.source, args.target)
    except (CpfError, OSError) as exc:
        print(f"cpf recover: error: {exc}", file=sys.stderr)
        return 2
    for line in report.lines():
        print(line)
    return 0


def add_parsers(sub: Any) -> None:
    """Register ``analyze`` and ``recover`` on the ``cpf`` subparsers ``sub``."""
    p = sub.add_parser(
        "analyze",
        help="summarise an MCAP trace: path following, formation, coordination vs theory, "
        "network, faults",
        description=(
            "Read an MCAP trace of 'cpf simulate' or of a fleet run (truncated or damaged files "
            "are read as far as they go, with warnings saying what is missing) and print a "
            "summary: path-following errors, along-path distances, formation settling, the "
            "measured contraction of the coordination error against rho(E11) predicted from "
            "the run's gains and graph (periods exceeding the bound are flagged), per-edge "
            "network statistics, for realtime runs transmission jitter, and the run's faults: "
            "lost, frozen and restarted vehicles with their intervals (from net/status), "
            "deliveries applied late, messages rejected by the shim and by the logger, gaps "
            "of the trace (sequence gaps, messages missing at the end, the logger's end "
            "reason, file damage) and why the run failed, if it did ('faults' in --json, "
            "with 'clean': true when there are none)."
        ),
    )
    p.add_argument("trace", help="MCAP trace (cpf simulate --out, or a fleet run's trace)")
    p.add_argument(
        "--json",
        action="store_true",
        help="print the machine-readable summary (keys run, vehicles, along_path, formation, "
        "coordination, network, timing, faults, file, warnings)",
    )
    p.add_argument("--plots", metavar="DIR", help="write the paper's figures as PNG into DIR")
    p.add_argument("--rrd", metavar="FILE", help="write a Rerun recording (.rrd)")
    p.add_argument("--export", metavar="DIR", help="write the trace's tables (telemetry, "
                   "transmissions, network events, topology versions) as Parquet into DIR "
                   "(Python: cpf.analysis.export.load_frames returns them as pandas DataFrames)")
    p.add_argument("--compare", metavar="OTHER", help="compare with another trace (b - a)")
    p.add_argument(
        "--only-changed", action="store_true", help="with --compare: hide unchanged metrics"
    )
    p.add_argument(
        "--settle",
        type=float,
        default=None,
        metavar="T",
        help="start of the 'after settling' window, s (default: t0 + 2/3 of the duration)",
    )
    p.add_argument(
        "--strict", action="store_true", help="exit 1 if there are warnings (damage, theory)"
    )
    p.set_defaults(func=cmd_analyze)

    r = sub.add_parser(
        "recover",
        help="rewrite the readable part of a damaged MCAP file into a valid one",
        description=(
            "Read SOURCE as far as it goes (a logger killed mid-write leaves no summary and may "
            "end inside a chunk; corrupt chunks are skipped) and write everything readable to "
            "TARGET as a complete MCAP file, with a 'cpf.recover' metadata record listing what "
            "was lost."
        ),
    )
    r.add_argument("source", help="damaged MCAP file")
    r.add_argument("target", help="MCAP file to write")
    r.set_defaults(func=cmd_recover)
