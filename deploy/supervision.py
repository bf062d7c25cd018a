"""supervisord for one run: its XML-RPC client, starting it, stopping programs, hygiene.

* :class:`Supervisor` -- the XML-RPC client over the run's unix socket;
* :func:`spawn_supervisord` -- ``supervisord -n -c RUN/supervisord.conf`` as a child
  that gets SIGTERM when the launcher dies (``PR_SET_PDEATHSIG``);
* :func:`stop_programs` -- stop programs phase by phase (vehicles, shim, logger),
  SIGTERM first and SIGKILL to the process group of whatever still runs
  :data:`~cpf.deploy.programs.STOP_WAIT_S` s later, all within
  :data:`STOP_LIMIT_S` s whatever the programs do;
* process hygiene: :func:`read_pid`, :func:`wait_pid_gone`, :func:`wait_pids_gone`,
  :func:`run_processes` and :func:`kill_leftovers` (nothing of a run outlives it).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import http.client
import os
import select
import signal
import subprocess
import sys
import threading
import time
import xmlrpc.client
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil

from cpf.deploy.fsview import Mask
from cpf.deploy.fsview import command as fsview_command
from cpf.deploy.programs import (
    CONF_FILE,
    PID_FILE,
    STOP_WAIT_S,
    SUPERVISORD_OUT,
)

#: Wall seconds from the first SIGTERM until every program of the run is gone: whatever
#: runs then is killed (SIGKILL to its process group), whatever phase it is in.
STOP_LIMIT_S = 2.5
#: Wall seconds each later phase still gets after the limit has passed (the shim and the
#: logger exit within milliseconds of SIGTERM; the logger needs them to finish the trace).
MIN_PHASE_S = 0.25
#: Wall seconds supervisord may take to update a stopped program's state.
SETTLE_S = 1.0
#: Wall seconds supervisord may take to exit after ``supervisor.shutdown``.
SHUTDOWN_TIMEOUT_S = 2.0
#: Wall seconds a SIGKILLed process may take to disappear.
KILL_WAIT_S = 2.0

FINAL_STATES = frozenset({"STOPPED", "EXITED", "FATAL", "UNKNOWN"})
RUNNING_STATES = frozenset({"STARTING", "RUNNING", "BACKOFF"})
FAULT_NOT_RUNNING = 70  # supervisor.xmlrpc.Faults.NOT_RUNNING
#: What a call to a supervisord that is not (or no longer) there raises.
RPC_DOWN: tuple[type[Exception], ...] = (
    OSError, http.client.HTTPException, xmlrpc.client.ProtocolError)
#: What any failed call raises (down, or a fault answer).
RPC_ERRORS: tuple[type[Exception], ...] = (*RPC_DOWN, xmlrpc.client.Fault)


# --------------------------------------------------------------------------- XML-RPC


class Supervisor:
    """XML-RPC client of one run's supervisord over its unix socket (one thread only)."""

    def __init__(self, sock: Path) -> None:
        from supervisor.xmlrpc import SupervisorTransport

        self.sock = sock
        self._transport = SupervisorTransport(None, None, f"unix://{sock}")
        self._proxy = xmlrpc.client.ServerProxy("http://127.0.0.1", transport=self._transport)

    def _call(self, method: str, *args: Any) -> Any:
        try:
            return getattr(self._proxy.supervisor, method)(*args)
        except RPC_DOWN:
            self._transport.close()  # a broken connection is not reused
            raise

    def state(self) -> str:
        """supervisord's own state name (RUNNING, SHUTDOWN, ...)."""
        return str(self._call("getState")["statename"])

    def reachable(self) -> bool:
        try:
            return self.state() == "RUNNING"
        except RPC_ERRORS:
            return False

    def info(self, name: str) -> dict[str, Any]:
        return dict(self._call("getProcessInfo", name))

    def all_info(self) -> list[dict[str, Any]]:
        return [dict(i) for i in self._call("getAllProcessInfo")]

    def start(self, name: str) -> None:
        self._call("startProcess", name, True)

    def start_many(self, names: Sequence[str]) -> dict[str, str]:
        """Start ``names`` in one request (supervisord spawns them all in one pass, not
        one round trip each); the fault message of each that failed to start, by name."""
        calls = [{"methodName": "supervisor.startProcess", "params": [n, False]}
                 for n in names]
        try:
            results: list[Any] = list(self._proxy.system.multicall(calls))  # type: ignore[arg-type]
        except RPC_DOWN:
            self._transport.close()
            raise
        return {n: str(r.get("faultString", r)) for n, r in zip(names, results, strict=True)
                if isinstance(r, dict)}

    def stop(self, name: str, wait: bool = True) -> bool:
        """Stop ``name`` (TERM to its group; with ``wait`` until it stopped, supervisord
        escalating to KILL after stopwaitsecs); False if it was not running."""
        try:
            self._call("stopProcess", name, wait)
        except xmlrpc.client.Fault as exc:
            if exc.faultCode == FAULT_NOT_RUNNING:
                return False
            raise
        return True

    def shutdown(self) -> None:
        with contextlib.suppress(*RPC_DOWN):  # it may close the socket while answering
            self._call("shutdown")

    def close(self) -> None:
        self._transport.close()


# --------------------------------------------------------------------------- supervisord


def die_with_parent() -> Callable[[], None] | None:
    """A preexec_fn giving the child SIGTERM when the launcher dies (Linux prctl)."""
    name = ctypes.util.find_library("c")
    if not sys.platform.startswith("linux") or name is None:
        return None
    libc = ctypes.CDLL(name, use_errno=True)  # loaded before fork: no dlopen in the child
    parent = os.getpid()
    pr_set_pdeathsig = 1

    def preexec() -> None:
        libc.prctl(pr_set_pdeathsig, signal.SIGTERM)
        if os.getppid() != parent:  # the launcher died before prctl took effect
            os._exit(1)

    return preexec


def spawn_supervisord(run_dir: Path, python: str, *, detach: bool,
                      masks: Sequence[Mask] = ()) -> subprocess.Popen[bytes]:
    """Start ``supervisord -n`` for the run (own session: a terminal's Ctrl-C reaches the
    launcher only); without ``detach`` it gets SIGTERM if the launcher dies.  With
    ``masks`` it and its programs run in the fleet's view of the file system
    (:mod:`cpf.deploy.fsview`; same process: it executes supervisord once set up)."""
    argv = [python, "-m", "supervisor.supervisord", "-n", "-c", str(run_dir / CONF_FILE)]
    with open(run_dir / SUPERVISORD_OUT, "ab") as out:
        return subprocess.Popen(
            fsview_command(masks, python, argv),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=run_dir,
            start_new_session=True,
            preexec_fn=None if detach else die_with_parent(),
        )


def read_pid(run_dir: Path) -> int | None:
    """supervisord's pid from ``RUN/supervisord.pid`` (None if absent or garbled)."""
    try:
        return int((run_dir / PID_FILE).read_text().strip())
    except (OSError, ValueError):
        return None


# --------------------------------------------------------------------------- waiting for pids


def wait_pids_gone(pids: Mapping[str, int], timeout: float) -> set[str]:
    """Block until every process of ``pids`` (name -> pid) has exited or ``timeout`` s
    passed; the names of those still running.

    Uses pidfds (Linux), which become readable when the process exits (also when it
    is not our child and nobody reaps it yet), so no polling.
    """
    deadline = time.monotonic() + timeout
    fds: dict[int, str] = {}
    left: set[str] = set()
    try:
        for name, pid in pids.items():
            try:
                fds[os.pidfd_open(pid)] = name
            except ProcessLookupError:
                continue
            except OSError:  # no pidfd (old kernel, seccomp): psutil polls the pid
                left |= _psutil_wait({name: pid}, deadline)
        while fds:
            wait = deadline - time.monotonic()
            if wait <= 0:
                break
            ready, _, _ = select.select(list(fds), [], [], wait)
            for fd in ready:
                fds.pop(fd)
                os.close(fd)
        return left | set(fds.values())
    finally:
        for fd in fds:
            os.close(fd)


def _psutil_wait(pids: Mapping[str, int], deadline: float) -> set[str]:
    procs = {}
    for name, pid in pids.items():
        with contextlib.suppress(psutil.NoSuchProcess):
            procs[name] = psutil.Process(pid)
    _, alive = psutil.wait_procs(list(procs.values()),
                                 timeout=max(0.0, deadline - time.monotonic()))
    return {n for n, p in procs.items() if p in alive}


def wait_pid_gone(pid: int, timeout: float) -> bool:
    """Block until process ``pid`` has exited (True) or ``timeout`` s passed (False)."""
    return not wait_pids_gone({"pid": pid}, timeout)


def kill_group(pid: int) -> None:
    """SIGKILL process ``pid`` and, when it leads one (supervisord's programs do), its
    process group."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        if os.getpgid(pid) == pid:
            os.killpg(pid, signal.SIGKILL)
            return
        os.kill(pid, signal.SIGKILL)


# --------------------------------------------------------------------------- stopping


@dataclass
class StopOutcome:
    """What :func:`stop_programs` did.

    Attributes:
        stopped: programs that exited after SIGTERM, in stop order.
        killed: programs still running at their deadline, killed with SIGKILL.
        infos: supervisord's process infos once the states settled (None if it stopped
            answering).
    """

    stopped: list[str] = field(default_factory=list)
    killed: list[str] = field(default_factory=list)
    infos: list[dict[str, Any]] | None = None


def stop_programs(
    rpc: Supervisor,
    phases: Sequence[Sequence[str]],
    *,
    grace: float = STOP_WAIT_S,
    limit: float = STOP_LIMIT_S,
    say: Callable[[str], None] | None = None,
) -> StopOutcome:
    """Stop the running programs of ``phases``, one phase after the other.

    Each phase's programs get SIGTERM at once (supervisord ``stopProcess`` without
    waiting); a program still running ``grace`` s later, or when ``limit`` s have
    passed since the first phase began (each phase gets at least MIN_PHASE_S), is
    killed (SIGKILL to its process group) and reported.  So however the programs
    behave this returns within about ``limit + MIN_PHASE_S`` s (plus the few
    milliseconds supervisord takes to notice, at most SETTLE_S).  ``say`` gets one
    line per program ("stopped X" or "killed X ...").
    """
    out = StopOutcome()
    end = time.monotonic() + limit
    touched: set[str] = set()
    for phase in phases:
        infos = {i["name"]: i for i in rpc.all_info()}
        targets: dict[str, int] = {}
        for name in phase:
            pi = infos.get(name)
            if pi is None or not pi.get("pid"):
                continue
            if pi["statename"] in RUNNING_STATES:
                with contextlib.suppress(xmlrpc.client.Fault):
                    rpc.stop(name, wait=False)
            elif pi["statename"] != "STOPPING":
                continue
            targets[name] = int(pi["pid"])
        touched |= set(targets)
        t0 = time.monotonic()
        phase_end = min(t0 + grace, max(end, t0 + MIN_PHASE_S))
        running = wait_pids_gone(targets, max(0.0, phase_end - t0))
        waited = time.monotonic() - t0
        for name in phase:
            if name in running:
                kill_group(targets[name])
                out.killed.append(name)
                if say is not None:
                    say(f"killed {name} (SIGKILL): still running {waited:.1f} s after SIGTERM")
            elif name in targets:
                out.stopped.append(name)
                if say is not None:
                    say(f"stopped {name}")
        if running:
            wait_pids_gone({n: targets[n] for n in running}, KILL_WAIT_S)
    out.infos = _settled_infos(rpc, touched)
    return out


def _settled_infos(rpc: Supervisor, names: set[str]) -> list[dict[str, Any]] | None:
    """supervisord's infos once none of ``names`` is still STOPPING (it reaps on SIGCHLD,
    within milliseconds; bounded by SETTLE_S)."""
    deadline = time.monotonic() + SETTLE_S
    tick = threading.Event()  # never set: the interval of this short bounded poll
    while True:
        try:
            infos = rpc.all_info()
        except RPC_ERRORS:
            return None
        busy = [i for i in infos if i["name"] in names and i["statename"] not in FINAL_STATES]
        if not busy or time.monotonic() > deadline:
            return infos
        tick.wait(0.02)


# --------------------------------------------------------------------------- leftovers


def run_processes(run_dir: str | Path) -> list[psutil.Process]:
    """Live processes whose command line names ``run_dir`` (not us, nor our ancestors)."""
    rd = str(Path(run_dir).resolve())
    me = psutil.Process()
    skip = {me.pid, *(p.pid for p in me.parents())}
    found = []
    for p in psutil.process_iter(["cmdline", "status"]):
        if p.pid in skip or p.info["status"] == psutil.STATUS_ZOMBIE:
            continue
        for part in p.info["cmdline"] or ():
            if part == rd or rd + os.sep in part:
                found.append(p)
                break
    return found


def kill_leftovers(run_dir: str | Path) -> list[str]:
    """SIGKILL every process of the run still alive; one description per process killed."""
    procs = run_processes(run_dir)
    out = []
    for p in procs:
        with contextlib.suppress(psutil.Error):
            out.append(f"pid {p.pid}: {' '.join(p.cmdline())}")
            p.kill()
    psutil.wait_procs(procs, timeout=KILL_WAIT_S)
    return out


def shutdown_supervisord(rpc: Supervisor, pid: int | None,
                         proc: subprocess.Popen[bytes] | None = None) -> bool:
    """Ask supervisord to exit and wait for it (SHUTDOWN_TIMEOUT_S); SIGKILL it if it
    does not.  True if it exited by itself.  ``proc``: our child (reaped), else ``pid``."""
    try:
        rpc.shutdown()
    except xmlrpc.client.Fault:
        pass
    if proc is not None:
        try:
            proc.wait(SHUTDOWN_TIMEOUT_S)
            return True
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            return False
    if pid is None or wait_pid_gone(pid, SHUTDOWN_TIMEOUT_S):
        return True
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signal.SIGKILL)
    return False
