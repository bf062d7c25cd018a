"""Launch one fleet run under supervisord (``cpf run``, ``cpf up``, ``cpf status``, ``cpf down``).

The contract between the processes is ``notes/fleet_contract.md``; in short:

1. :func:`prepare_run` creates the run directory: ``run.json`` (a fresh fleet
   name ``<scenario fleet>-<6 hex>`` and a free loopback port), one Zenoh password
   per user in ``secrets/`` plus the router's dictionary, and ``supervisord.conf``
   rendered from ``deploy/supervisord.conf.tmpl`` with one ``[program:x]`` per
   process (``deploy/program.conf.tmpl``): ``shim``, ``logger``, ``vehicle-<i>``.
2. :class:`Launcher` starts ``supervisord -n -c RUN/supervisord.conf`` as its
   child, waits until its XML-RPC interface (unix socket) answers ``RUNNING``,
   then starts the programs in order over XML-RPC and waits for each one's
   liveliness token ``cpf/F/alive/<role>/<id>`` through its own Zenoh client
   session (user ``operator``): shim, then logger, then every vehicle.  Once all
   are RUNNING it writes ``processes.json``.
3. ``cpf run`` then waits until every program has exited; if one fails (non-zero
   exit, killed, cannot start) the others are stopped at once.  It prints each
   program's exit status, writes ``result.json``, shuts supervisord down and waits
   for it, and returns non-zero if anything failed (130 when interrupted by
   SIGINT/SIGTERM, which stop the fleet in order: vehicles, shim, logger).
   ``cpf up`` returns as soon as everything is alive and leaves supervisord
   running (detached, its pid in ``RUN/supervisord.pid``) until ``cpf down``.

Nothing outlives ``cpf run``: supervisord gets SIGTERM if the launcher dies
(``PR_SET_PDEATHSIG``), every program is stopped with its whole process group, and
at the end any process whose command line still names the run directory is killed
and reported.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import hashlib
import http.client
import json
import os
import re
import secrets
import select
import shlex
import signal
import socket
import string
import subprocess
import sys
import tempfile
import threading
import time
import xmlrpc.client
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO, Any

import psutil

from cpf.errors import CpfError
from cpf.messages import key_control
from cpf.rundir import (
    PROCESSES_FILE,
    RESULT_FILE,
    Mode,
    Role,
    RunInfo,
    read_secret,
    user_name,
    write_credentials,
    write_processes,
)
from cpf.scenario import load_scenario

CONF_FILE = "supervisord.conf"
PID_FILE = "supervisord.pid"
SOCKET_FILE = "supervisor.sock"
SUPERVISORD_OUT = "supervisord.out"
SUPERVISORD_LOG = "supervisord.log"
RUNS_DIR = "runs"
DEFAULT_TRACE = "trace.mcap"

#: Wall seconds each role (shim, logger, all vehicles) may take to come alive.
START_TIMEOUT_S = 60.0
#: Wall seconds supervisord may take to answer XML-RPC after it was started.
RPC_TIMEOUT_S = 30.0
#: Wall seconds supervisord may take to exit after ``supervisor.shutdown``.
SHUTDOWN_TIMEOUT_S = 30.0
#: Wall seconds between two looks at the programs' states while a run is going.
POLL_S = 0.25
#: Wall seconds between two attempts to connect to the shim's router.
CONNECT_RETRY_S = 0.1
#: Longest unix socket path we bind (sun_path is 108 bytes with its NUL).
_SUN_PATH_MAX = 100

_TEMPLATES = Path(__file__).resolve().parent
_FINAL_STATES = frozenset({"STOPPED", "EXITED", "FATAL", "UNKNOWN"})
_BAD_STATES = frozenset({"FATAL", "BACKOFF", "UNKNOWN"})
_UNSAFE_IN_CONF = re.compile(r"[\n\r;#\"]")
_FAULT_NOT_RUNNING = 70  # supervisor.xmlrpc.Faults.NOT_RUNNING
_RPC_DOWN = (OSError, http.client.HTTPException, xmlrpc.client.ProtocolError)


class LaunchError(CpfError):
    """A fleet run cannot be prepared, started or stopped; the message says what and where."""


class Interrupted(Exception):
    """SIGINT/SIGTERM arrived while the launcher was waiting."""


# --------------------------------------------------------------------------- programs


@dataclass(frozen=True)
class Program:
    """One supervisord program of a run.

    Attributes:
        name: supervisord program name (``shim``, ``logger``, ``vehicle-<i>``).
        role: its role in the key space (``cpf/F/alive/<role>/<ident>``).
        ident: its id (vehicle id; 0 for shim and logger).
        module: the Python module it runs (``python -m module``).
        args: its command-line arguments.
        priority: supervisord priority (supervisord's own shutdown stops high first).
    """

    name: str
    role: Role
    ident: int
    module: str
    args: tuple[str, ...]
    priority: int

    def argv(self, python: str) -> list[str]:
        return [python, "-m", self.module, *self.args]

    def alive_key(self, fleet: str) -> str:
        return f"cpf/{fleet}/alive/{self.role.value}/{self.ident}"

    def log_file(self, info: RunInfo) -> Path:
        return info.logs_dir / f"{self.name}.log"


def fleet_programs(info: RunInfo, vehicle_ids: Sequence[int]) -> tuple[Program, ...]:
    """The programs of a run in start order: shim, logger, one vehicle per id."""
    rd = ("--run-dir", info.run_dir)
    progs = [
        Program("shim", Role.SHIM, 0, "cpf.network.shim", rd, 200),
        Program("logger", Role.LOGGER, 0, "cpf.recorder.logger", rd, 100),
    ]
    progs += [
        Program(f"vehicle-{i}", Role.VEHICLE, i, "cpf.agents.process",
                (*rd, "--vehicle", str(i)), 300)
        for i in sorted(vehicle_ids)
    ]
    return tuple(progs)


def socket_path(run_dir: str | Path) -> Path:
    """The supervisord XML-RPC socket of a run: ``RUN/supervisor.sock`` if short enough.

    A unix socket path is limited to 107 bytes; for a deeper run directory the
    socket goes to the temp directory under a name derived from the run directory,
    so every command finds it again from the run directory alone.
    """
    rd = Path(run_dir).resolve()
    p = rd / SOCKET_FILE
    if len(os.fsencode(p)) <= _SUN_PATH_MAX:
        return p
    digest = hashlib.sha256(os.fsencode(rd)).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"cpf-{digest}.sock"


def _conf_value(value: str, what: str) -> str:
    """``value`` for a supervisord ini value: no line breaks/comments, ``%`` escaped."""
    if _UNSAFE_IN_CONF.search(value):
        raise LaunchError(f"{what} {value!r} contains a character supervisord cannot take "
                          "(newline, ';', '#' or '\"')")
    return value.replace("%", "%%")


def import_root() -> Path:
    """The directory the ``cpf`` package (fleet processes included) is imported from."""
    import cpf

    return Path(cpf.__file__).parent.parent


def render_config(
    info: RunInfo, programs: Sequence[Program], *, python: str, pythonpath: str
) -> str:
    """The text of ``supervisord.conf`` for ``programs`` of the run ``info``."""
    main = string.Template((_TEMPLATES / "supervisord.conf.tmpl").read_text())
    section = string.Template((_TEMPLATES / "program.conf.tmpl").read_text())
    rd = _conf_value(info.run_dir, "run directory")
    blocks = []
    for prog in programs:
        cmd = " ".join(shlex.quote(a) for a in prog.argv(python))
        blocks.append(section.substitute(
            name=prog.name,
            role=prog.role.value,
            ident=prog.ident,
            command=_conf_value(cmd, "command"),
            run_dir=rd,
            priority=prog.priority,
            log=_conf_value(str(prog.log_file(info)), "log file"),
            pythonpath=_conf_value(pythonpath, "PYTHONPATH"),
        ))
    return main.substitute(
        run_dir=rd,
        run_id=_conf_value(info.run_id, "run id"),
        fleet=info.fleet,
        socket=_conf_value(str(socket_path(info.run_dir)), "socket path"),
        programs="\n".join(blocks),
    )


def prepare_run(
    scenario_path: str | Path,
    out: str | Path | None,
    mode: Mode | None,
    speed: float,
    forever: bool,
    run_dir: str | Path | None = None,
    *,
    python: str = sys.executable,
) -> RunInfo:
    """Create the run directory of a new run of ``scenario_path`` and return its RunInfo.

    Args:
        scenario_path: the scenario TOML (ScenarioError if it does not load).
        out: the MCAP file the logger writes; None: ``RUN/trace.mcap``.
        mode: lockstep or realtime; None: the scenario's ``time.mode``.
        speed: realtime pacing, simulated seconds per wall second (> 0).
        forever: run until ``cpf down`` instead of until the scenario's end.
        run_dir: the run directory (must not exist or be empty); None:
            ``runs/<fleet>-<YYYYmmdd-HHMMSS>-<hex>`` under the current directory.
        python: the interpreter the programs run with.
    """
    from cpf.network.zenoh_config import free_tcp_port

    scn_path = Path(scenario_path).resolve()
    scn = load_scenario(scn_path)
    tag = secrets.token_hex(3)
    fleet = f"{scn.fleet}-{tag}"
    if run_dir is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        rd = (Path.cwd() / RUNS_DIR / f"{scn.fleet}-{stamp}-{tag}").resolve()
    else:
        rd = Path(run_dir).resolve()
    if rd.exists() and (not rd.is_dir() or any(rd.iterdir())):
        raise LaunchError(f"run directory {rd} already exists and is not empty")
    out_path = (rd / DEFAULT_TRACE) if out is None else Path(out).resolve()
    # Every process of the run (and `cpf down`) reads this frozen copy, so editing the
    # original while the run starts or runs cannot make them disagree.
    rd.mkdir(parents=True, exist_ok=True)
    frozen = rd / "scenario.toml"
    frozen.write_text(scn.source_text)
    info = RunInfo(
        run_id=rd.name,
        fleet=fleet,
        scenario_path=str(frozen),
        mode=Mode(scn.time.mode.value) if mode is None else mode,
        speed=float(speed),
        forever=forever,
        router_port=free_tcp_port(),
        out=str(out_path),
        run_dir=str(rd),
    )
    info.save()
    info.logs_dir.mkdir(parents=True, exist_ok=True)
    users = [user_name(Role.LOGGER), user_name(Role.OPERATOR)]
    users += [user_name(Role.VEHICLE, i) for i in scn.vehicle_ids]
    write_credentials(info, users)
    conf = render_config(info, fleet_programs(info, scn.vehicle_ids), python=python,
                         pythonpath=str(import_root()))
    (rd / CONF_FILE).write_text(conf)
    return info


# --------------------------------------------------------------------------- supervisord RPC


class Supervisor:
    """XML-RPC client of one run's supervisord over its unix socket (main thread only)."""

    def __init__(self, sock: Path) -> None:
        from supervisor.xmlrpc import SupervisorTransport

        self.sock = sock
        self._transport = SupervisorTransport(None, None, f"unix://{sock}")
        self._proxy = xmlrpc.client.ServerProxy("http://127.0.0.1", transport=self._transport)

    def _call(self, method: str, *args: Any) -> Any:
        try:
            return getattr(self._proxy.supervisor, method)(*args)
        except _RPC_DOWN:
            self._transport.close()  # a broken connection is not reused
            raise

    def state(self) -> str:
        """supervisord's own state name (RUNNING, SHUTDOWN, ...)."""
        return str(self._call("getState")["statename"])

    def reachable(self) -> bool:
        try:
            return self.state() == "RUNNING"
        except (*_RPC_DOWN, xmlrpc.client.Fault):
            return False

    def info(self, name: str) -> dict[str, Any]:
        return dict(self._call("getProcessInfo", name))

    def all_info(self) -> list[dict[str, Any]]:
        return [dict(i) for i in self._call("getAllProcessInfo")]

    def start(self, name: str) -> None:
        self._call("startProcess", name, True)

    def stop(self, name: str) -> bool:
        """Stop ``name`` (TERM to its group, KILL after stopwaitsecs); False if not running."""
        try:
            self._call("stopProcess", name, True)
        except xmlrpc.client.Fault as exc:
            if exc.faultCode == _FAULT_NOT_RUNNING:
                return False
            raise
        return True

    def shutdown(self) -> None:
        with contextlib.suppress(*_RPC_DOWN):  # it may close the socket while answering
            self._call("shutdown")

    def close(self) -> None:
        self._transport.close()


def read_pid(run_dir: Path) -> int | None:
    """supervisord's pid from ``RUN/supervisord.pid`` (None if absent or garbled)."""
    try:
        return int((run_dir / PID_FILE).read_text().strip())
    except (OSError, ValueError):
        return None


def wait_pid_gone(pid: int, timeout: float) -> bool:
    """Block until process ``pid`` has exited (True) or ``timeout`` s passed (False).

    Uses a pidfd (Linux), which becomes readable when the process exits (also when
    it is not our child and nobody reaps it), so no polling.
    """
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:
        return True
    except OSError:  # no pidfd (old kernel, seccomp): psutil polls the pid instead
        try:
            psutil.Process(pid).wait(timeout)
        except psutil.NoSuchProcess:
            return True
        except psutil.TimeoutExpired:
            return False
        return True
    try:
        ready, _, _ = select.select([fd], [], [], timeout)
        return bool(ready)
    finally:
        os.close(fd)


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
    psutil.wait_procs(procs, timeout=5.0)
    return out


# --------------------------------------------------------------------------- liveliness


@dataclass
class AliveWatch:
    """Liveliness tokens seen (ever) and alive (now), fed by a Zenoh liveliness subscriber."""

    seen: set[str] = field(default_factory=set)
    alive: set[str] = field(default_factory=set)
    cond: threading.Condition = field(default_factory=threading.Condition)

    def on_sample(self, sample: Any) -> None:
        import zenoh

        key = str(sample.key_expr)
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.seen.add(key)
                self.alive.add(key)
            else:
                self.alive.discard(key)
            self.cond.notify_all()

    def wait_seen(self, keys: set[str], timeout: float, check: Callable[[], None]) -> bool:
        """Block until every key of ``keys`` came alive (True) or ``timeout`` s (False).

        ``check`` runs between waits (at most every POLL_S) and raises to abort.
        """
        deadline = time.monotonic() + timeout
        while True:
            with self.cond:
                if keys <= self.seen:
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(min(left, POLL_S))
                if keys <= self.seen:
                    return True
            check()


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class ProgramResult:
    """Final state of one program of a run."""

    program: str
    role: str
    ident: int
    pid: int | None
    state: str
    exitstatus: int | None
    failed: bool
    message: str
    log: str

    def to_json(self) -> dict[str, Any]:
        return {"program": self.program, "role": self.role, "id": self.ident, "pid": self.pid,
                "state": self.state, "exitstatus": self.exitstatus, "failed": self.failed,
                "message": self.message, "log": self.log}


def _exit_messages(run_dir: Path) -> dict[str, str]:
    """supervisord's last "exited:"/"stopped:" message per program, from supervisord.log."""
    pat = re.compile(r"(?:exited|stopped): (\S+) \((.*)\)\s*$")
    out: dict[str, str] = {}
    try:
        text = (run_dir / SUPERVISORD_LOG).read_text(errors="replace")
    except OSError:
        return out
    for line in text.splitlines():
        m = pat.search(line)
        if m:
            out[m.group(1)] = m.group(2)
    return out


def log_tail(path: Path, lines: int = 3) -> list[str]:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return []
    return [ln for ln in text.splitlines() if ln.strip()][-lines:]


def program_failed(info: Mapping[str, Any]) -> bool:
    """A program failed: it could not start, or exited with a non-zero status or a signal."""
    state = info["statename"]
    return state in _BAD_STATES or (state == "EXITED" and info["exitstatus"] != 0)


def summarize(
    info: RunInfo, programs: Sequence[Program], infos: Sequence[Mapping[str, Any]],
    pids: Mapping[str, int],
) -> list[ProgramResult]:
    by_name = {i["name"]: i for i in infos}
    msgs = _exit_messages(info.path)
    out = []
    for prog in programs:
        pi = by_name.get(prog.name)
        state = pi["statename"] if pi is not None else "UNKNOWN"
        started = prog.name in pids
        exitstatus = int(pi["exitstatus"]) if pi is not None and started else None
        failed = pi is not None and started and program_failed(pi)
        if not started:
            msg = "not started"
        else:
            msg = msgs.get(prog.name, "") or (pi["spawnerr"] if pi else "") or state.lower()
        out.append(ProgramResult(prog.name, prog.role.value, prog.ident, pids.get(prog.name),
                                 state, exitstatus, failed, msg, str(prog.log_file(info))))
    return out


def format_table(results: Sequence[ProgramResult]) -> list[str]:
    rows = [("program", "pid", "state", "exit", "result")]
    for r in results:
        verdict = ("FAILED: " if r.failed else "") + r.message
        rows.append((r.program, "-" if r.pid is None else str(r.pid), r.state,
                     "-" if r.exitstatus is None else str(r.exitstatus), verdict))
    widths = [max(len(row[k]) for row in rows) for k in range(4)]
    return ["  ".join(c.ljust(w) for c, w in zip(row[:4], widths, strict=True)) + "  " + row[4]
            for row in rows]


def write_result(info: RunInfo, results: Sequence[ProgramResult], *, ok: bool, rc: int,
                 interrupted: bool, error: str | None, leftovers: Sequence[str]) -> None:
    doc = {
        "v": 1,
        "run_id": info.run_id,
        "fleet": info.fleet,
        "ok": ok,
        "rc": rc,
        "interrupted": interrupted,
        "error": error,
        "programs": [r.to_json() for r in results],
        "failed_logs": [r.log for r in results if r.failed],
        "leftovers_killed": list(leftovers),
        "out": info.out,
    }
    tmp = info.path / (RESULT_FILE + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, sort_keys=True))
    tmp.replace(info.path / RESULT_FILE)


# --------------------------------------------------------------------------- launcher


def _die_with_parent() -> Callable[[], None] | None:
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


class Launcher:
    """Starts, watches and stops one run's processes through supervisord.

    Args:
        info: the prepared run (:func:`prepare_run`).
        stop: set by SIGINT/SIGTERM; every wait of the launcher checks it.
        detach: ``cpf up``: leave supervisord and the fleet running once all are alive.
        progress: stream of the progress lines ("starting shim ... alive (0.4 s)");
            default stderr.
        report: stream of the final table; default stdout.
        start_timeout: wall seconds each role may take to come alive.
    """

    def __init__(
        self,
        info: RunInfo,
        *,
        stop: threading.Event,
        detach: bool = False,
        progress: IO[str] | None = None,
        report: IO[str] | None = None,
        start_timeout: float = START_TIMEOUT_S,
        python: str = sys.executable,
    ) -> None:
        self.info = info
        self.stop = stop
        self.detach = detach
        self.progress = sys.stderr if progress is None else progress
        self.report = sys.stdout if report is None else report
        self.start_timeout = start_timeout
        self.python = python
        scn = load_scenario(info.scenario_path)
        self.programs = fleet_programs(info, scn.vehicle_ids)
        self.rpc = Supervisor(socket_path(info.run_dir))
        self.proc: subprocess.Popen[bytes] | None = None
        self.session: Any = None
        self._design_error: str | None = None
        self._live_sub: Any = None
        self.watch = AliveWatch()
        self.pids: dict[str, int] = {}
        self._idle = threading.Event()  # never set: a plain interval wait for polling

    # ------------------------------------------------------------------ output
    def say(self, text: str, end: str = "\n") -> None:
        print(text, end=end, file=self.progress, flush=True)

    def _rel(self, p: str | Path) -> str:
        try:
            return str(Path(p).relative_to(Path.cwd()))
        except ValueError:
            return str(p)

    # ------------------------------------------------------------------ supervisord
    def _design(self) -> None:
        """Write the run's shared design (gains, scheduled topology versions)."""
        from cpf.errors import CpfError
        from cpf.fleet import build_fleet
        from cpf.rundir import write_run_design
        from cpf.scenario import load_scenario

        try:
            fleet = build_fleet(load_scenario(self.info.scenario_path))
            write_run_design(self.info, fleet.design_json())
        except (CpfError, OSError) as exc:
            self._design_error = f"gain design failed: {exc}"

    def start_supervisord(self) -> None:
        """Start supervisord (child, own session) and wait until its RPC answers RUNNING."""
        rd = self.info.path
        with open(rd / SUPERVISORD_OUT, "ab") as out:
            self.proc = subprocess.Popen(
                [self.python, "-m", "supervisor.supervisord", "-n", "-c", str(rd / CONF_FILE)],
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                cwd=rd,
                start_new_session=True,  # a terminal's Ctrl-C reaches the launcher only
                preexec_fn=None if self.detach else _die_with_parent(),
            )
        deadline = time.monotonic() + RPC_TIMEOUT_S
        while True:
            rc = self.proc.poll()
            if rc is not None:
                tail = log_tail(rd / SUPERVISORD_OUT, 1) or log_tail(rd / SUPERVISORD_LOG, 1)
                raise LaunchError(f"supervisord exited with status {rc} at startup: "
                                  f"{tail[0] if tail else '(no output)'}")
            with contextlib.suppress(*_RPC_DOWN):
                if self.rpc.state() == "RUNNING":
                    return
            if time.monotonic() > deadline:
                raise LaunchError(f"supervisord did not answer on {self.rpc.sock} within "
                                  f"{RPC_TIMEOUT_S:g} s; see {self._rel(rd / SUPERVISORD_LOG)}")
            if self.stop.wait(0.05):
                raise Interrupted()

    # ------------------------------------------------------------------ programs
    def _check(self, progs: Sequence[Program]) -> None:
        """Raise if the user interrupted or one of ``progs`` is no longer running."""
        if self.stop.is_set():
            raise Interrupted()
        for prog in progs:
            pi = self.rpc.info(prog.name)
            if pi["statename"] not in ("RUNNING", "STARTING"):
                msg = _exit_messages(self.info.path).get(prog.name, pi["statename"].lower())
                tail = log_tail(prog.log_file(self.info), 1)
                raise LaunchError(
                    f"{prog.name} stopped before it came alive ({msg}); see "
                    f"{self._rel(prog.log_file(self.info))}" + (f": {tail[0]}" if tail else "")
                )

    def _start(self, prog: Program) -> None:
        try:
            self.rpc.start(prog.name)
        except xmlrpc.client.Fault as exc:
            tail = log_tail(prog.log_file(self.info), 1)
            raise LaunchError(
                f"{prog.name} failed to start ({exc.faultString}); see "
                f"{self._rel(prog.log_file(self.info))}" + (f": {tail[0]}" if tail else "")
            ) from None
        self.pids[prog.name] = int(self.rpc.info(prog.name)["pid"])

    def _connect(self, shim: Program, deadline: float) -> None:
        """Open the operator's Zenoh session to the shim's router (retried until it listens)."""
        import zenoh

        from cpf.network.zenoh_config import client_config

        user = user_name(Role.OPERATOR)
        password = read_secret(self.info, user)
        while True:
            try:
                self.session = zenoh.open(
                    client_config(self.info.router_port, user=user, password=password)
                )
                break
            except zenoh.ZError as exc:
                last = str(exc)
            self._check([shim])
            if time.monotonic() > deadline:
                raise LaunchError(
                    f"cannot connect to the shim's router at {self.info.router_endpoint} "
                    f"within {self.start_timeout:g} s ({last}); see "
                    f"{self._rel(shim.log_file(self.info))}"
                )
            if self.stop.wait(CONNECT_RETRY_S):
                raise Interrupted()
        self._live_sub = self.session.liveliness().declare_subscriber(
            f"cpf/{self.info.fleet}/alive/**", self.watch.on_sample, history=True
        )

    def _wait_alive(self, progs: Sequence[Program], t0: float) -> None:
        keys = {p.alive_key(self.info.fleet) for p in progs}
        if not self.watch.wait_seen(keys, self.start_timeout, lambda: self._check(progs)):
            with self.watch.cond:
                late = [p for p in progs if p.alive_key(self.info.fleet) not in self.watch.seen]
            self.say(" TIMEOUT")
            raise LaunchError(
                f"not alive within {self.start_timeout:g} s: "
                + ", ".join(f"{p.name} (token {p.alive_key(self.info.fleet)}, log "
                            f"{self._rel(p.log_file(self.info))})" for p in late)
            )
        self.say(f" alive ({time.monotonic() - t0:.1f} s)")

    def start_fleet(self) -> None:
        """Start shim, logger and vehicles in order, each once the previous is alive."""
        shim, logger, *vehicles = self.programs
        t0 = time.monotonic()
        self.say("starting shim ...", end="")
        self._start(shim)
        self._connect(shim, t0 + self.start_timeout)
        self._wait_alive([shim], t0)
        t = time.monotonic()
        self.say("starting logger ...", end="")
        self._start(logger)
        self._wait_alive([logger], t)
        t = time.monotonic()
        self.say(f"starting {len(vehicles)} vehicles ({', '.join(v.name for v in vehicles)}) ...",
                 end="")
        for v in vehicles:
            self._start(v)
        self.write_processes()
        self._wait_alive(vehicles, t)
        self.say(f"all {len(self.programs)} processes alive in {time.monotonic() - t0:.1f} s: "
                 f"fleet {self.info.fleet}, run dir {self._rel(self.info.run_dir)}")

    def write_processes(self) -> None:
        host = socket.gethostname()
        write_processes(self.info, [
            {"role": p.role.value, "id": p.ident, "pid": self.pids[p.name], "host": host,
             "program": p.name}
            for p in self.programs if p.name in self.pids
        ])

    def stop_programs(self) -> None:
        """Stop every running program: vehicles first, then the shim, the logger last."""
        shim, logger, *vehicles = self.programs
        for prog in (*vehicles, shim, logger):
            with contextlib.suppress(xmlrpc.client.Fault):
                if self.rpc.stop(prog.name):
                    self.say(f"stopped {prog.name}")

    def wait_for_end(self) -> tuple[list[dict[str, Any]], bool]:
        """Wait until every program has exited; stop the rest at the first failure or signal.

        Returns the final process infos and whether the run was interrupted.
        """
        stopping = False
        interrupted = False
        progress = _Progress(self)
        while True:
            infos = self.rpc.all_info()
            if all(i["statename"] in _FINAL_STATES for i in infos):
                return infos, interrupted
            if not stopping:
                bad = [i for i in infos if program_failed(i)]
                if self.stop.is_set():
                    interrupted = stopping = True
                    self.say("interrupted: stopping the fleet")
                    self.stop_programs()
                    continue
                if bad:
                    stopping = True
                    msgs = _exit_messages(self.info.path)
                    self.say("; ".join(f"{i['name']} failed ({msgs.get(i['name'], i['statename'])})"
                                       for i in bad) + ": stopping the fleet")
                    self.stop_programs()
                    continue
                progress.report()
                self.stop.wait(POLL_S)
            else:
                self._idle.wait(POLL_S)

    def shim_status(self, timeout: float = 2.0) -> dict[str, Any] | None:
        """The shim's status answer (None when it does not answer in time)."""
        if self.session is None:
            return None
        try:
            replies = list(self.session.get(key_control(self.info.fleet, "status"),
                                            timeout=timeout))
        except Exception:
            return None
        for r in replies:
            if r.ok is not None:
                try:
                    obj = json.loads(r.ok.payload.to_bytes())
                except ValueError:
                    return None
                return obj if isinstance(obj, dict) else None
        return None

    # ------------------------------------------------------------------ teardown
    def close_session(self) -> None:
        if self._live_sub is not None:
            self._live_sub.undeclare()
            self._live_sub = None
        if self.session is not None:
            self.session.close()
            self.session = None

    def teardown(self) -> tuple[list[dict[str, Any]] | None, list[str]]:
        """Stop what runs, shut supervisord down, kill leftovers; (final infos, leftovers)."""
        infos: list[dict[str, Any]] | None = None
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.stop_programs()
                infos = self.rpc.all_info()
                self.rpc.shutdown()
            except (*_RPC_DOWN, xmlrpc.client.Fault) as exc:
                self.say(f"supervisord does not answer ({exc}); terminating it")
                self.proc.terminate()
            try:
                self.proc.wait(SHUTDOWN_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.say(f"supervisord did not exit within {SHUTDOWN_TIMEOUT_S:g} s; killing it")
                self.proc.kill()
                self.proc.wait()
        self.rpc.close()
        leftovers = kill_leftovers(self.info.run_dir)
        for d in leftovers:
            self.say(f"killed a leftover process of the run: {d}")
        return infos, leftovers

    # ------------------------------------------------------------------ the whole thing
    def execute(self) -> int:
        """Run (or, with ``detach``, bring up) the fleet; the exit code of ``cpf run``/``up``."""
        infos: list[dict[str, Any]] | None = None
        interrupted = False
        error: str | None = None
        keep = False
        rc = 1
        try:
            # The gain design (cvxpy import + SOCP, ~1 s) overlaps supervisord's start-up;
            # the shim and every other process then read it from the run directory.
            designer = threading.Thread(target=self._design, name="design", daemon=True)
            designer.start()
            self.start_supervisord()
            designer.join()
            if self._design_error is not None:
                raise LaunchError(self._design_error)
            self.start_fleet()
            if self.detach:
                keep = True
                print(f"run dir: {self.info.run_dir}\nfleet: {self.info.fleet}\n"
                      f"trace: {self.info.out}", file=self.report, flush=True)
                return 0
            self.say(f"running ({self.info.mode.value}) ...")
            infos, interrupted = self.wait_for_end()
        except Interrupted:
            self.say(" interrupted")
            interrupted = True
        except LaunchError as exc:
            error = str(exc)
            self.say(f"cpf {'up' if self.detach else 'run'}: error: {exc}")
        except (*_RPC_DOWN, xmlrpc.client.Fault) as exc:
            error = f"supervisord ({self.rpc.sock}) failed: {exc!r}"
            self.say(f"cpf {'up' if self.detach else 'run'}: error: {error}")
        finally:
            self.close_session()
            if not keep:
                final, leftovers = self.teardown()
                infos = infos or final or []
                results = summarize(self.info, self.programs, infos, self.pids)
                failed = [r for r in results if r.failed]
                ok = (not interrupted and error is None and not failed and not leftovers
                      and bool(results) and all(r.state == "EXITED" for r in results))
                rc = 0 if ok else (130 if interrupted else 1)
                write_result(self.info, results, ok=ok, rc=rc, interrupted=interrupted,
                             error=error, leftovers=leftovers)
                self._print_report(results, ok, interrupted)
        return rc

    def _print_report(self, results: Sequence[ProgramResult], ok: bool,
                      interrupted: bool) -> None:
        for line in format_table(results):
            print(line, file=self.report)
        for r in results:
            if r.failed:
                print(f"{r.program} failed: see {self._rel(r.log)}", file=self.report)
                for ln in log_tail(Path(r.log)):
                    print(f"  | {ln}", file=self.report)
        verdict = "ok" if ok else ("interrupted" if interrupted else "FAILED")
        print(f"run {self.info.run_id}: {verdict}; trace {self._rel(self.info.out)}; "
              f"result {self._rel(self.info.path / RESULT_FILE)}", file=self.report, flush=True)


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM set ``stop`` instead of killing the launcher."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def launch(info: RunInfo, *, detach: bool, progress: IO[str] | None = None,
           report: IO[str] | None = None, start_timeout: float = START_TIMEOUT_S) -> int:
    """``cpf run`` (detach=False) or ``cpf up`` (detach=True) of a prepared run."""
    stop = threading.Event()
    with stop_on_signals(stop):
        launcher = Launcher(info, stop=stop, detach=detach, progress=progress, report=report,
                            start_timeout=start_timeout)
        return launcher.execute()


class _Progress:
    """Prints the run's simulated time every 10 % of it (asks the shim every 2 s of wall)."""

    def __init__(self, launcher: Launcher) -> None:
        from cpf.scenario import load_scenario

        self.launcher = launcher
        scn = load_scenario(launcher.info.scenario_path)
        self.t0 = scn.time.t0
        self.span = None if launcher.info.forever else scn.time.duration
        self.next_frac = 0.1
        self.next_ask = time.monotonic() + 2.0
        self.wall0 = time.monotonic()

    def report(self) -> None:
        if self.span is None or time.monotonic() < self.next_ask:
            return
        self.next_ask = time.monotonic() + 2.0
        st = self.launcher.shim_status()
        if st is None or not isinstance(st.get("t"), int | float):
            return
        frac = (float(st["t"]) - self.t0) / self.span
        if frac + 1e-9 >= self.next_frac:
            self.launcher.say(
                f"  t = {float(st['t']):.1f} s ({100 * min(frac, 1.0):.0f} %), "
                f"{st.get('delivered', 0)} delivered, {st.get('dropped', 0)} dropped, "
                f"wall {time.monotonic() - self.wall0:.1f} s"
            )
            while self.next_frac <= frac:
                self.next_frac += 0.1


# --------------------------------------------------------------------------- status / down


def find_up_run(root: Path) -> Path | None:
    """The most recent run directory under ``root`` whose supervisord answers."""
    try:
        dirs = [d for d in root.iterdir() if (d / "run.json").is_file()]
    except OSError:
        return None
    for d in sorted(dirs, key=lambda d: (d / "run.json").stat().st_mtime, reverse=True):
        rpc = Supervisor(socket_path(d))
        try:
            if rpc.reachable():
                return d.resolve()
        finally:
            rpc.close()
    return None


def _resolve_run_dir(run_dir: str | Path | None, root: Path, cmd: str,
                     err: IO[str]) -> Path | None:
    if run_dir is not None:
        p = Path(run_dir).resolve()
        if not (p / "run.json").is_file():
            print(f"cpf {cmd}: error: {p} is not a run directory (no run.json)", file=err)
            return None
        return p
    found = find_up_run(root)
    if found is None:
        print(f"cpf {cmd}: error: no fleet is up under {root}", file=err)
    return found


def status(run_dir: str | Path | None, *, root: Path | None = None,
           out: IO[str] | None = None, err: IO[str] | None = None) -> int:
    """``cpf status``: each program's state and pid; 0 if all RUNNING, else 1 (2: bad dir)."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    rd = _resolve_run_dir(run_dir, root or Path.cwd() / RUNS_DIR, "status", err)
    if rd is None:
        return 2 if run_dir is not None else 1
    info = RunInfo.load(rd)
    rpc = Supervisor(socket_path(rd))
    try:
        try:
            infos = rpc.all_info()
        except (*_RPC_DOWN, xmlrpc.client.Fault):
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
    """``cpf down``: stop every program, shut supervisord down, make sure nothing remains."""
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    rd = _resolve_run_dir(run_dir, root or Path.cwd() / RUNS_DIR, "down", err)
    if rd is None:
        return 2 if run_dir is not None else 1
    info = RunInfo.load(rd)
    scn = load_scenario(info.scenario_path)
    programs = fleet_programs(info, scn.vehicle_ids)
    rpc = Supervisor(socket_path(rd))
    pid = read_pid(rd)
    rc = 0
    if rpc.reachable():
        try:
            pids = {i["name"]: int(i["pid"]) for i in rpc.all_info() if i["pid"]}
            shim, logger, *vehicles = programs
            for prog in (*vehicles, shim, logger):
                with contextlib.suppress(xmlrpc.client.Fault):
                    if rpc.stop(prog.name):
                        print(f"stopped {prog.name}", file=err, flush=True)
            results = summarize(info, programs, rpc.all_info(), _recorded_pids(info) | pids)
            rpc.shutdown()
        finally:
            rpc.close()
        failed = [r for r in results if r.failed]
        write_result(info, results, ok=not failed, rc=1 if failed else 0, interrupted=False,
                     error=None, leftovers=())
        for line in format_table(results):
            print(line, file=out)
        if pid is not None and not wait_pid_gone(pid, SHUTDOWN_TIMEOUT_S):
            print(f"cpf down: supervisord (pid {pid}) did not exit within "
                  f"{SHUTDOWN_TIMEOUT_S:g} s; killing it", file=err)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            rc = 1
    else:
        print(f"run {info.run_id}: supervisord is not running", file=err)
    leftovers = kill_leftovers(rd)
    for d in leftovers:
        print(f"cpf down: killed a leftover process of the run: {d}", file=err)
    if leftovers:
        rc = 1
    print(f"run {info.run_id}: down; trace {info.out}", file=out, flush=True)
    return rc


def _recorded_pids(info: RunInfo) -> dict[str, int]:
    try:
        data = json.loads((info.path / PROCESSES_FILE).read_text())
        return {str(p["program"]): int(p["pid"]) for p in data}
    except (OSError, ValueError, KeyError, TypeError):
        return {}
