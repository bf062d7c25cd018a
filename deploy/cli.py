"""``cpf run``, ``cpf up``, ``cpf fleets``, ``cpf status``, ``cpf down``: the fleet as real
processes.

Registered into the ``cpf`` command by :func:`add_parsers` (called by the composition root
:mod:`cpf.cli`); ``python -m cpf.deploy.cli ...`` runs the same commands alone.

Exit codes: 0 success; 1 a failed run -- a program could not start, exited non-zero,
died of a signal or had to be killed while stopping (for ``down``: a program of the run
had failed or had to be killed; for ``status``: not everything RUNNING); 2 bad input,
including a scenario that does not load (one line on stderr); 130 interrupted
(SIGINT/SIGTERM stop the whole fleet, within about 3 s).

Modules: :mod:`cpf.deploy.programs` (the programs, supervisord.conf),
:mod:`cpf.deploy.supervision` (XML-RPC client, bounded stop, process hygiene),
:mod:`cpf.deploy.report` (results, exit codes, result.json),
:mod:`cpf.deploy.launcher` (``run``/``up``), :mod:`cpf.deploy.fleetctl`
(``status``/``down``), :mod:`cpf.deploy.operator` (``topology``),
:mod:`cpf.deploy.accounts` (as root: one system user per program, who owns what) and
:mod:`cpf.deploy.fsview` (the file system as those users see it).

Run as root, every program of a run runs as its own unprivileged system user (created
when missing) and can read only its own credentials; run by anyone else, every program
runs as that user, as the launcher does.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cpf.errors import CpfError, ScenarioError


def _fail(cmd: str, msg: str) -> int:
    print(f"cpf {cmd}: error: {msg}", file=sys.stderr)
    return 2


def _speed(cmd: str, text: str) -> float | None:
    from cpf.rundir import MAX_SPEED

    try:
        s = float(text)
    except ValueError:
        s = math.nan
    if not (math.isfinite(s) and 0 < s < MAX_SPEED):
        _fail(cmd, f"--speed must be a number in (0, {MAX_SPEED:g}) (sim seconds per wall "
                   f"second), got {text!r}")
        return None
    return s


def _launch(args: argparse.Namespace, cmd: str, *, forever: bool) -> int:
    from cpf.deploy.launcher import LaunchError, launch, prepare
    from cpf.rundir import Mode, runs_root

    speed = _speed(cmd, args.speed)
    if speed is None:
        return 2
    mode_text = getattr(args, "mode", None)
    mode: Mode | None = Mode.REALTIME if forever else None
    if mode_text is not None:
        try:
            mode = Mode(mode_text)
        except ValueError:
            return _fail(cmd, f"--mode must be one of {', '.join(m.value for m in Mode)}, "
                              f"got {mode_text!r}")
    out: Path | None = None
    if args.out is not None:
        out = Path(args.out)
        if out.is_dir():
            return _fail(cmd, f"--out {args.out}: is a directory, expected an MCAP file name")
        if not out.resolve().parent.is_dir():
            return _fail(cmd, f"--out {args.out}: directory {out.resolve().parent} does not "
                              "exist")
        if out.exists() and not args.force:
            return _fail(cmd, f"--out {args.out}: exists (give --force to overwrite it)")
    elif not forever:
        return _fail(cmd, "--out FILE.mcap is required (the trace the logger writes)")
    if getattr(args, "hosts", None) is not None:  # several hosts (cpf.deploy.multihost)
        from cpf.deploy.multihost import run_on_lab

        if args.no_foxglove:
            return _fail(cmd, "--no-foxglove is not supported with --hosts (yet)")
        if args.via_shim:
            return _fail(cmd, "--via-shim is not supported with --hosts (yet)")

        assert out is not None
        return run_on_lab(args, mode=mode, speed=speed, out=out)
    try:
        runs_dir = None if args.runs_dir is None else runs_root(args.runs_dir, os.environ)
        run = prepare(args.scenario, out, mode, speed, forever, args.run_dir, runs_dir=runs_dir,
                      foxglove=not args.no_foxglove, direct=not args.via_shim)
    except ScenarioError as exc:
        return _fail(cmd, f"{args.scenario}: {exc}")
    except (LaunchError, CpfError, OSError) as exc:
        return _fail(cmd, str(exc))
    return launch(run.info, detach=forever, scenario=run.scenario)


def cmd_run(args: argparse.Namespace) -> int:
    return _launch(args, "run", forever=False)


def cmd_up(args: argparse.Namespace) -> int:
    return _launch(args, "up", forever=True)


def cmd_status(args: argparse.Namespace) -> int:
    from cpf.deploy.fleetctl import default_root, status

    try:
        return status(args.run_dir, fleet=args.fleet, root=default_root(args.runs_dir))
    except CpfError as exc:
        return _fail("status", str(exc))


def cmd_down(args: argparse.Namespace) -> int:
    from cpf.deploy.fleetctl import default_root, down

    try:
        return down(args.run_dir, fleet=args.fleet, root=default_root(args.runs_dir))
    except CpfError as exc:
        return _fail("down", str(exc))


def cmd_fleets(args: argparse.Namespace) -> int:
    from cpf.deploy.fleetctl import default_root, fleets

    return fleets(default_root(args.runs_dir), as_json=args.json)


RUNS_DIR_HELP = ("where run directories live (default: $CPF_RUNS_DIR, else "
                 "$XDG_STATE_HOME/cpf/runs, i.e. ~/.local/state/cpf/runs)")


def add_fleet_options(p: argparse.ArgumentParser) -> None:
    """``--fleet``, ``--run-dir`` and ``--runs-dir``: how every fleet command names its fleet
    (default: the only fleet that is up; an error listing them when several are)."""
    p.add_argument("--fleet", metavar="F",
                   help="the fleet (its name, as printed by cpf up and cpf fleets, or its run "
                        "directory's name); default: the only fleet that is up")
    p.add_argument("--run-dir", metavar="DIR", help="the run directory instead of --fleet")
    p.add_argument("--runs-dir", metavar="DIR", help=RUNS_DIR_HELP)


VIA_SHIM_HELP = ("realtime: the shim forwards every delivery, also on the direct edges "
                 "(ideal links, which Zenoh otherwise carries from sender to receiver "
                 "itself; see docs/protocol.md); for comparisons")
NO_FOXGLOVE_HELP = ("the logger leaves out the channels derived for Foxglove "
                    "(/foxglove/scene, /foxglove/vehicle/ID/pose and /location); the fleet's "
                    "topics are unchanged")


def add_parsers(sub: Any) -> None:
    """Add ``run``, ``up``, ``status`` and ``down`` to the ``cpf`` subcommands."""
    p = sub.add_parser(
        "run",
        help="run a scenario as a fleet of processes over Zenoh and write an MCAP trace",
        description=(
            "Run SCENARIO as real OS processes under supervisord: the network shim (Zenoh "
            "router, topology, time authority), the logger and one process per vehicle. "
            "Waits until the run ends, prints each process's exit status, and exits "
            "non-zero if any failed. Ctrl-C or SIGTERM stops the whole fleet within about "
            "3 s (exit 130)."
        ),
    )
    p.add_argument("scenario", help="scenario TOML file (see scenarios/paper.toml)")
    p.add_argument("--out", "-o", metavar="FILE.mcap", help="MCAP trace to write (required)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--mode", metavar="MODE",
                   help="lockstep (virtual time granted by the shim) or realtime (wall clock "
                        "x speed); default: the scenario's time.mode")
    p.add_argument("--speed", default="1.0", metavar="S",
                   help="realtime pacing: simulated seconds per wall second (default 1)")
    p.add_argument("--run-dir", metavar="DIR",
                   help="run directory to create (default RUNS/<fleet>-<time>-<hex>)")
    p.add_argument("--runs-dir", metavar="RUNS", help=RUNS_DIR_HELP)
    p.add_argument("--hosts", metavar="LAB.toml",
                   help="run across the hosts of a lab (network namespaces, as root; see "
                        "docs/hosts.md), e.g. deploy/lab/three-hosts.toml")
    p.add_argument("--no-foxglove", action="store_true", help=NO_FOXGLOVE_HELP)
    p.add_argument("--via-shim", action="store_true", help=VIA_SHIM_HELP)
    p.set_defaults(func=cmd_run, exit_at_once=True)

    p = sub.add_parser(
        "up",
        help="start a scenario's fleet in realtime and leave it running (see cpf down)",
        description=(
            "Start the fleet of SCENARIO in realtime mode, running until 'cpf down'. "
            "Returns once every process is alive, printing the run directory and fleet."
        ),
    )
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--speed", default="1.0", metavar="S",
                   help="simulated seconds per wall second (default 1)")
    p.add_argument("--out", "-o", metavar="FILE.mcap",
                   help="MCAP trace to write (default RUN/trace.mcap)")
    p.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    p.add_argument("--run-dir", metavar="DIR",
                   help="run directory to create (default RUNS/<fleet>-<time>-<hex>)")
    p.add_argument("--runs-dir", metavar="RUNS", help=RUNS_DIR_HELP)
    p.add_argument("--no-foxglove", action="store_true", help=NO_FOXGLOVE_HELP)
    p.add_argument("--via-shim", action="store_true", help=VIA_SHIM_HELP)
    p.set_defaults(func=cmd_up, exit_at_once=True)

    p = sub.add_parser("fleets", help="the fleets that are up: name, mode, since, processes up",
                       description="List every fleet whose supervisord answers, newest first: "
                                   "its name (for --fleet), mode, start time, programs running "
                                   "of all, and run directory. Exit 0.")
    p.add_argument("--runs-dir", metavar="DIR", help=RUNS_DIR_HELP)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_fleets)

    p = sub.add_parser("status", help="state and pid of each process of a running fleet",
                       description="Print each program's state and pid; exit 0 if all are "
                                   "RUNNING, else 1 (also when no fleet is up); 2 for an "
                                   "unknown fleet or several fleets up and none named.")
    add_fleet_options(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("down", help="stop a fleet started by cpf up",
                       description="Stop every process of the run (vehicles, shim, logger), "
                                   "shut supervisord down and check nothing of the run remains. "
                                   "Exits 1 if a program of the run had failed or had to be "
                                   "killed; 2 for an unknown fleet or several fleets up "
                                   "and none named.")
    add_fleet_options(p)
    p.set_defaults(func=cmd_down)

    from cpf.deploy import multihost

    multihost.add_parsers(sub)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cpf", description="Fleet commands of cpf.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    add_parsers(sub)
    args = parser.parse_args(argv)
    rc: int = args.func(args)
    return rc


if __name__ == "__main__":
    sys.exit(main())
