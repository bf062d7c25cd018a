"""``cpf sweep SWEEP.toml --out DIR`` and ``cpf sweep plot DIR`` (registered by
:mod:`cpf.cli`).

Exit codes: 0 every run has a row (runs that diverged are rows with ``error``), 1 some
runs were lost (no row; re-running the command retries them), 2 bad input (the sweep
file, one of its points, an option) or a cluster that cannot be reached, 130
interrupted (the finished rows are kept).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from cpf.errors import CpfError


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, found {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, found {text!r}")
    return n


def cmd_sweep(args: argparse.Namespace) -> int:
    targets: list[str] = args.target
    if targets and targets[0] == "plot":
        return cmd_plot(args, targets[1:])
    if len(targets) != 1:
        print("cpf sweep: error: expected one sweep file (or 'plot DIR')", file=sys.stderr)
        return 2
    if args.out is None:
        print("cpf sweep: error: --out DIR is required", file=sys.stderr)
        return 2
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://")):
        print(f"cpf sweep: error: --scheduler: expected tcp://HOST:PORT, found "
              f"{args.scheduler!r}", file=sys.stderr)
        return 2
    from cpf.study.execute import make_plan, run_sweep
    from cpf.study.sweepfile import load_sweep

    start = time.perf_counter()
    try:
        spec = load_sweep(targets[0])
        plan = make_plan(spec)
    except CpfError as exc:
        print(f"cpf sweep: error: {targets[0]}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"cpf sweep: error: --out: {out} exists and is not a directory", file=sys.stderr)
        return 2
    print(f"cpf sweep: {len(plan.runs)} runs ({spec.n_points} points x {spec.replicates} "
          f"replicates), {len(plan.designs)} gain design(s)", file=sys.stderr)
    try:
        rep = run_sweep(plan, out, scheduler=args.scheduler, workers=args.workers,
                        keep_traces=args.keep_traces, progress=not args.no_progress)
    except CpfError as exc:
        print(f"cpf sweep: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"cpf sweep: error: {out}: {exc}", file=sys.stderr)
        return 2
    print(f"cpf sweep: {rep.runs} runs: {rep.kept} kept from before, {rep.ran} ran now "
          f"({rep.failed} with an error row), {rep.lost} lost; wall "
          f"{time.perf_counter() - start:.1f} s; wrote {rep.results}")
    return 1 if rep.lost else 0


def cmd_plot(args: argparse.Namespace, rest: list[str]) -> int:
    if len(rest) != 1:
        print("cpf sweep plot: error: expected one sweep directory", file=sys.stderr)
        return 2
    from cpf.study.plots import PlotOptions, make_sweep_plots

    formats = tuple(args.format or ("png", "pdf"))
    opts = PlotOptions(metric=args.metric, x=args.x, y=args.y, formats=formats)
    try:
        written = make_sweep_plots(Path(rest[0]), opts, Path(args.out) if args.out else None)
    except CpfError as exc:
        print(f"cpf sweep plot: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"cpf sweep plot: error: {exc}", file=sys.stderr)
        return 2
    for p in written:
        print(f"wrote {p}")
    return 0


def add_parsers(sub: Any) -> None:
    """Register ``sweep`` on the ``cpf`` subparsers ``sub``."""
    p = sub.add_parser(
        "sweep",
        help="run a parameter sweep of a scenario on Dask (results.parquet), or plot one",
        description=(
            "cpf sweep SWEEP.toml --out DIR: expand the sweep file's grid (axes by dotted "
            "scenario path) x replicates, validate every point, design the gains once per "
            "distinct graph and h, run every point with the reference simulator on a "
            "dask.distributed cluster (by default a LocalCluster of one single-threaded worker "
            "process per core; --scheduler for an existing one) and write DIR/results.parquet "
            "(one row per run: the axes, replicate, seed, the metrics of 'cpf analyze --json' "
            "flattened with dots, transmissions/deliveries/drops per vehicle, wall time). "
            "Re-running resumes: only missing runs execute.  "
            "cpf sweep plot DIR: stability map of a metric over two axes with the theory's "
            "rho(E11) = 1 contour, rho predicted against measured, and coordination error "
            "against transmissions per vehicle per coordination law (PNG and PDF)."
        ),
    )
    p.add_argument("target", nargs="+", metavar="SWEEP.toml | plot DIR")
    p.add_argument("--out", metavar="DIR",
                   help="sweep: the results directory (plot: where figures go, default DIR)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on this existing Dask scheduler instead of a LocalCluster")
    p.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                   help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--keep-traces", action="store_true",
                   help="also keep each run's MCAP trace in DIR/traces/")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--metric", default="coordination.rho_measured",
                   help="plot: the heat map's metric column (default coordination.rho_measured)")
    p.add_argument("--x", default=None, help="plot: the heat map's x axis (default: 2nd axis)")
    p.add_argument("--y", default=None, help="plot: the heat map's y axis (default: 1st axis)")
    p.add_argument("--format", action="append", choices=("png", "pdf"), default=None,
                   help="plot: output format, repeatable (default png and pdf)")
    p.set_defaults(func=cmd_sweep)
