"""``cpf fleets``, ``cpf status`` and ``cpf down``: find, look at and stop the fleets that
are up (see ``cpf up``).

Run directories live under one per-user directory (:func:`cpf.rundir.runs_root`:
``--runs-dir``, ``$CPF_RUNS_DIR`` or the XDG state directory), so a fleet is found from any
working directory.  Every fleet command names its fleet the same way
(:func:`resolve_run`): ``--run-dir DIR``; or ``--fleet F``, the fleet name (``paper-1a2b3c``)
or the run directory's name; or nothing: the only fleet that is up, and when several are up
an error listing them.
"""

from __future__ import annotations

import datetime
import json
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from cpf.deploy.accounts import privileged, take_back_trace
from cpf.deploy.programs import fleet_programs, socket_path, stop_order
from cpf.deploy.report import down_exit_code, format_table, summarize, write_result
from cpf.deploy.supervision import (
    RPC_ERRORS,
    SHUTDOWN_TIMEOUT_S,
    Supervisor,
    kill_leftovers,
    read_pid,
    shutdown_supervisord,
    stop_programs,
)
from cpf.errors import CpfError
from cpf.rundir import PROCESSES_FILE, RUN_FILE, RunDirError, RunInfo, runs_root
from cpf.scenario import load_scenario

#: Exit status when no fleet is up (``status``/``down`` without a fleet named).
EXIT_NONE_UP = 1
#: Exit status for a fleet that cannot be named: unknown, or several up and none chosen.
EXIT_BAD_FLEET = 2


class FleetNotFound(CpfError):
    """No fleet matches, or several do: the message says which ones there are."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class FleetUp:
    """One fleet that is up: its run, since when (s since the epoch), programs running."""

    info: RunInfo
    since: float
    running: int
    programs: int

    def row(self) -> tuple[str, str, str, str, str]:
        since = datetime.datetime.fromtimestamp(self.since).strftime("%Y-%m-%d %H:%M:%S")
        mode = self.info.mode.value + (" (until down)" if self.info.forever else "")
        return (self.info.fleet, mode, since, f"{self.running}/{self.programs}",
                self.info.run_dir)


def default_root(runs_dir: str | Path | None) -> Path:
    """The runs directory of the fleet commands (``--runs-dir``, else :func:`runs_root`)."""
    return runs_root(runs_dir, os.environ)


def run_dirs(root: Path) -> list[Path]:
    """Every run directory under ``root``, newest first."""
    try:
        dirs = [d for d in root.iterdir() if (d / RUN_FILE).is_file()]
    except OSError:
        return []
    return sorted(dirs, key=lambda d: (d / RUN_FILE).stat().st_mtime, reverse=True)


def probe(rd: Path) -> FleetUp | None:
    """The fleet of run directory ``rd`` if its supervisord answers, else None."""
    try:
        info = RunInfo.load(rd)
    except RunDirError:
        return None
    rpc = Supervisor(socket_path(rd))
    try:
        if not rpc.reachable():
            return None
        infos = rpc.all_info()
    except RPC_ERRORS:
        return None
    finally:
        rpc.close()
    running = sum(1 for i in infos if i["statename"] == "RUNNING")
    return FleetUp(info, (rd / RUN_FILE).stat().st_mtime, running, len(infos))


def fleets_up(root: Path) -> list[FleetUp]:
    """The fleets under ``root`` whose supervisord answers, newest first."""
    return [f for f in (probe(d) for d in run_dirs(root)) if f is not None]


def _listing(up: list[FleetUp]) -> str:
    return "; ".join(f"{f.info.fleet} ({f.info.run_dir})" for f in up)


def find_up_run(root: Path) -> Path | None:
    """The only fleet up under ``root`` (None when there is none; FleetNotFound when
    there are several)."""
    up = fleets_up(root)
    if len(up) > 1:
        raise FleetNotFound(f"{len(up)} fleets are up under {root}: {_listing(up)}; choose "
                            "one with --fleet F", EXIT_BAD_FLEET)
    return up[0].info.path.resolve() if up else None


def resolve_run(fleet: str | None, run_dir: str | Path | None, root: Path) -> Path:
    """The run directory a fleet command acts on (see the module docstring).

    Raises:
        FleetNotFound: ``code`` EXIT_BAD_FLEET for a bad ``--run-dir``, an unknown
            ``--fleet`` or several fleets up; EXIT_NONE_UP when none is up.
    """
    if run_dir is not None:
        p = Path(run_dir).resolve()
        if not (p / RUN_FILE).is_file():
            raise FleetNotFound(f"{p} is not a run directory (no run.json)", EXIT_BAD_FLEET)
        return p
    if fleet is not None:
        for d in run_dirs(root):
            try:
                info = RunInfo.load(d)
            except RunDirError:
                continue
            if fleet in (info.fleet, d.name):
                return d.resolve()
        up = fleets_up(root)
        known = f"; fleets up: {_listing(up)}" if up else "; no fleet is up there"
        raise FleetNotFound(f"no fleet {fleet!r} under {root}{known}", EXIT_BAD_FLEET)
    found = find_up_run(root)
    if found is None:
        raise FleetNotFound(f"no fleet is up under {root}", EXIT_NONE_UP)
    return found


def resolve_run_dir(run_dir: str | Path | None, root: Path, cmd: str, err: IO[str],
                    fleet: str | None = None) -> tuple[Path | None, int]:
    """:func:`resolve_run`, printing its refusal as one line on ``err``: (run dir or None,
    the exit status to return when None)."""
    try:
        return resolve_run(fleet, run_dir, root), 0
    except FleetNotFound as exc:
        print(f"cpf {cmd}: error: {exc}", file=err)
        return None, exc.code


def fleets(root: Path, *, out: IO[str] | None = None, as_json: bool = False) -> int:
    """``cpf fleets``: name, mode, since, programs running, run directory of every fleet
    that is up under ``root``; exit 0 (also when none is)."""
    out = sys.stdout if out is None else out
    up = fleets_up(root)
    if as_json:
        print(json.dumps([{"fleet": f.info.fleet, "mode": f.info.mode.value,
                           "forever": f.info.forever, "since": f.since,
                           "running": f.running, "programs": f.programs,
                           "run_dir": f.info.run_dir} for f in up], indent=2), file=out)
        return 0
    if not up:
        print(f"no fleet is up under {root}", file=out)
        return 0
    rows = [("fleet", "mode", "since", "up", "run dir"), *(f.row() for f in up)]
    w = [max(len(r[k]) for r in rows) for k in range(4)]
    for r in rows:
        print("  ".join(c.ljust(w[k]) for k, c in enumerate(r[:4])) + "  " + r[4], file=out)
    return 0


def recorded_pids(info: RunInfo) -> dict[str, int]:
    """program -> pid from ``processes.json`` ({} if absent or garbled)."""
    try:
        data = json.loads((info.path / PROCESSES_FILE).read_text())
        return {str(p["program"]): int(p["pid"]) for p in data}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def status(run_dir: str | Path | None, *, fleet: str | None = None, root: Path | None = None,
           out: IO[str] | None = None, err: IO[str] | None = None) -> int:
    """``cpf status``: each program's state and pid; 0 if all RUNNING, else 1 (1 also when
    no fleet is up; 2: a bad run directory or fleet, or several fleets up)."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    rd, code = resolve_run_dir(run_dir, root or default_root(None), "status", err, fleet)
    if rd is None:
        return code
    info = RunInfo.load(rd)
    rpc = Supervisor(socket_path(rd))
    try:
        try:
            infos = rpc.all_info()
        except RPC_ERRORS:
            print(f"run {info.run_id}: not up (supervisord does not answer on {rpc.sock})",
                  file=out)
            return 1
    finally:
        rpc.close()
    print(f"run {info.run_id}: fleet {info.fleet}, {info.mode.value}"
          f"{' (forever)' if info.forever else ''}, run dir {rd}", file=out)
    rows = [("program", "state", "pid")]
    rows += [(i["name"], i["statename"], str(i["pid"]) if i["pid"] else "-") for i in infos]
    w = [max(len(r[k]) for r in rows) for k in range(2)]
    for r in rows:
        print(f"{r[0].ljust(w[0])}  {r[1].ljust(w[1])}  {r[2]}", file=out)
    return 0 if infos and all(i["statename"] == "RUNNING" for i in infos) else 1


def down(run_dir: str | Path | None, *, fleet: str | None = None, root: Path | None = None,
         out: IO[str] | None = None, err: IO[str] | None = None) -> int:
    """``cpf down``: stop every program (vehicles, shim, logger; SIGKILL for one that does
    not stop within 2 s), shut supervisord down, make sure nothing of the run remains.

    Returns 0 when everything stopped cleanly; 1 when a program had failed before
    (non-zero exit, killed, could not start) or had to be killed, supervisord had to
    be killed, or a leftover process was killed; 2 for a bad run directory or fleet (or
    several fleets up and none named).
    """
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    rd, code = resolve_run_dir(run_dir, root or default_root(None), "down", err, fleet)
    if rd is None:
        return code
    info = RunInfo.load(rd)
    programs = fleet_programs(info, load_scenario(info.scenario_path).vehicle_ids)
    rpc = Supervisor(socket_path(rd))
    pid = read_pid(rd)
    results = []
    restarted: dict[str, tuple[int, int]] = {}
    supervisord_killed = False
    if rpc.reachable():
        try:
            before = rpc.all_info()
            # a program whose pid is not the one recorded at the start died and was
            # restarted by supervisord (vehicles): it had failed
            first = recorded_pids(info)
            restarted = {i["name"]: (first[i["name"]], int(i["pid"])) for i in before
                         if i["pid"] and i["name"] in first and first[i["name"]] != i["pid"]}
            # started once (supervisord's "start" time), running now (its pid), recorded
            started = {i["name"]: 0 for i in before if i.get("start")}
            pids = started | recorded_pids(info) | {
                i["name"]: int(i["pid"]) for i in before if i["pid"]}
            outcome = stop_programs(
                rpc, [[p.name for p in phase] for phase in stop_order(programs)],
                say=lambda line: print(line, file=err, flush=True))
            infos = outcome.infos if outcome.infos is not None else rpc.all_info()
            results = summarize(info, programs, infos, pids, killed=outcome.killed)
            for line in format_table(results):
                print(line, file=out)
            if not shutdown_supervisord(rpc, pid):
                supervisord_killed = True
                print(f"cpf down: supervisord (pid {pid}) did not exit within "
                      f"{SHUTDOWN_TIMEOUT_S:g} s; killed it", file=err)
        finally:
            rpc.close()
    else:
        print(f"run {info.run_id}: supervisord is not running", file=err)
    leftovers = kill_leftovers(rd)
    for d in leftovers:
        print(f"cpf down: killed a leftover process of the run: {d}", file=err)
    if privileged():
        take_back_trace(info.out)  # the logger's user had it while the run was up
    rc = down_exit_code(results, leftovers=leftovers, supervisord_killed=supervisord_killed)
    if restarted:
        rc = max(rc, 1)
        print("cpf down: " + "; ".join(
            f"{name} had failed and was restarted (pid {a} -> {b})"
            for name, (a, b) in sorted(restarted.items())), file=err)
    bad = [r for r in results if r.bad]
    if bad:
        print("cpf down: " + "; ".join(
            f"{r.program} {'had failed' if r.failed else 'had to be killed'} ({r.message})"
            for r in bad), file=err)
    if results:
        write_result(info, results, ok=rc == 0, rc=rc, interrupted=False, error=None,
                     leftovers=leftovers)
    print(f"run {info.run_id}: down; trace {info.out}", file=out, flush=True)
    return rc
