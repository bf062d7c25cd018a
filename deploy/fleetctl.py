"""``cpf status`` and ``cpf down``: look at and stop a run that is up (see ``cpf up``).

The run is named by its directory (``--run-dir``) or is the most recent one under
``./runs`` whose supervisord answers.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import IO

from cpf.deploy.accounts import privileged, take_back_trace
from cpf.deploy.programs import RUNS_DIR, fleet_programs, socket_path, stop_order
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
from cpf.rundir import PROCESSES_FILE, RUN_FILE, RunInfo
from cpf.scenario import load_scenario


def find_up_run(root: Path) -> Path | None:
    """The most recent run directory under ``root`` whose supervisord answers."""
    try:
        dirs = [d for d in root.iterdir() if (d / RUN_FILE).is_file()]
    except OSError:
        return None
    for d in sorted(dirs, key=lambda d: (d / RUN_FILE).stat().st_mtime, reverse=True):
        rpc = Supervisor(socket_path(d))
        try:
            if rpc.reachable():
                return d.resolve()
        finally:
            rpc.close()
    return None


def resolve_run_dir(run_dir: str | Path | None, root: Path, cmd: str,
                    err: IO[str]) -> Path | None:
    """The run directory given, or the newest one up under ``root``; None (after one
    line on ``err``) when there is none."""
    if run_dir is not None:
        p = Path(run_dir).resolve()
        if not (p / RUN_FILE).is_file():
            print(f"cpf {cmd}: error: {p} is not a run directory (no run.json)", file=err)
            return None
        return p
    found = find_up_run(root)
    if found is None:
        print(f"cpf {cmd}: error: no fleet is up under {root}", file=err)
    return found


def recorded_pids(info: RunInfo) -> dict[str, int]:
    """program -> pid from ``processes.json`` ({} if absent or garbled)."""
    try:
        data = json.loads((info.path / PROCESSES_FILE).read_text())
        return {str(p["program"]): int(p["pid"]) for p in data}
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def status(run_dir: str | Path | None, *, root: Path | None = None,
           out: IO[str] | None = None, err: IO[str] | None = None) -> int:
    """``cpf status``: each program's state and pid; 0 if all RUNNING, else 1 (2: bad dir)."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    rd = resolve_run_dir(run_dir, root or Path.cwd() / RUNS_DIR, "status", err)
    if rd is None:
        return 2 if run_dir is not None else 1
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


def down(run_dir: str | Path | None, *, root: Path | None = None,
         out: IO[str] | None = None, err: IO[str] | None = None) -> int:
    """``cpf down``: stop every program (vehicles, shim, logger; SIGKILL for one that does
    not stop within 2 s), shut supervisord down, make sure nothing of the run remains.

    Returns 0 when everything stopped cleanly; 1 when a program had failed before
    (non-zero exit, killed, could not start) or had to be killed, supervisord had to
    be killed, or a leftover process was killed; 2 for a bad run directory.
    """
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    rd = resolve_run_dir(run_dir, root or Path.cwd() / RUNS_DIR, "down", err)
    if rd is None:
        return 2 if run_dir is not None else 1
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
