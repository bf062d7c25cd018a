"""The ``cpf`` command line.

This is the composition root: it registers every subcommand from the module that
implements it (the core's ``simulate``/``gains``/``check``, the fleet's ``run``/``up``/
``status``/``down``, the operator's ``topology``, the analysis's ``analyze``/``recover``).

Every subcommand returns an exit code: 0 success, 1 a failed
run (or a rejected request), 2 bad input (one line on stderr naming the bad field or
value; a scenario whose graph has no globally reachable vertex is bad input), and
``cpf gains`` uses 3 for a graph without a globally reachable vertex.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from cpf import __version__


def build_parser() -> argparse.ArgumentParser:
    from cpf import commands
    from cpf.analysis import cli as analysis_cli
    from cpf.deploy import cli as fleet_cli
    from cpf.deploy import operator
    from cpf.study import cli as study_cli

    parser = argparse.ArgumentParser(
        prog="cpf",
        description=(
            "Coordinated path following of networked vehicles with periodic communications "
            "(Almeida, Silvestre, Pascoal). Simulate a scenario in one process, design "
            "coordination gains, and (see 'cpf run --help') run it as a fleet of processes."
        ),
    )
    parser.add_argument("--version", action="version", version=f"cpf {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    commands.add_simulate_parser(sub)
    commands.add_gains_parser(sub)
    commands.add_check_parser(sub)
    fleet_cli.add_parsers(sub)
    operator.add_parsers(sub)
    analysis_cli.add_parsers(sub)
    study_cli.add_parsers(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return _dispatch(build_parser().parse_args(argv))


def _dispatch(args: argparse.Namespace) -> int:
    try:
        rc: int = args.func(args)
    except KeyboardInterrupt:
        print("cpf: interrupted", file=sys.stderr)
        return 130
    return rc


def entry() -> None:
    """The ``cpf`` command.  The commands that close all they open before they return
    (``run``, ``up``, ``simulate``: ``exit_at_once``) then end the process without the
    interpreter's teardown of scipy, cvxpy and the Zenoh runtime (0.3 to 0.7 s here)."""
    args = build_parser().parse_args()
    rc = _dispatch(args)
    if getattr(args, "exit_at_once", False):
        from cpf.rundir import exit_process

        exit_process(rc)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
