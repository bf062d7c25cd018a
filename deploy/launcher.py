"""Launch one fleet run under supervisord (``cpf run``, ``cpf up``).

The contract between the processes is in ``docs/design.md`` and ``docs/protocol.md``; in short:

1. :func:`prepare` creates the run directory: ``run.json`` (a fresh fleet name
   ``<scenario fleet>-<6 hex>`` and a free loopback port), one Zenoh password per
   user in ``secrets/`` plus the router's dictionary, and ``supervisord.conf``
   (:func:`cpf.deploy.programs.render_config`) with one ``[program:x]`` per process:
   ``shim``, ``logger``, ``vehicle-<i>`` (as root, each with its ``user=``).
2. :class:`Launcher` starts ``supervisord -n -c RUN/supervisord.conf`` as its
   child, waits until its XML-RPC interface (unix socket) answers ``RUNNING``,
   then starts the programs in order over XML-RPC and waits for each one's
   liveliness token ``cpf/F/alive/<role>/<id>`` (:class:`cpf.network.liveness.Liveness`)
   through its own Zenoh client session (user ``operator``): shim, then logger,
   then every vehicle.  Once all are RUNNING it writes ``processes.json``.
3. ``cpf run`` then waits until every program has exited; if one fails (non-zero
   exit, killed, cannot start) the others are stopped at once.  It prints each
   program's exit status, writes ``result.json``, shuts supervisord down and waits
   for it, and returns non-zero if anything failed (130 when interrupted by
   SIGINT/SIGTERM, which stop the fleet in order: vehicles, shim, logger).
   ``cpf up`` returns as soon as everything is alive and leaves supervisord
   running (detached, its pid in ``RUN/supervisord.pid``) until ``cpf down``.

Stopping is bounded (:func:`cpf.deploy.supervision.stop_programs`): each program gets
SIGTERM, and whatever still runs 2 s later is killed (SIGKILL to its process group)
and reported as killed, so a run is down within about 3 s of Ctrl-C or SIGTERM.
Nothing outlives ``cpf run``: supervisord gets SIGTERM if the launcher dies
(``PR_SET_PDEATHSIG``), every program is stopped with its whole process group, and
at the end any process whose command line still names the run directory is killed
and reported.

Least privilege (:mod:`cpf.deploy.accounts`).  Started as root, the launcher runs every
program as its own unprivileged system user (``cpf-shim``, ``cpf-logger``, ``cpf-v<i>``;
``cpf-operator`` owns the operator's secret), creating the missing users, and
:func:`prepare` gives each one only its own credentials, its own ``RUN/state/<program>/``
and, for the logger, the trace file itself (created here and handed over; taken back when
the run ends or at ``cpf down``).  Where the interpreter, the ``cpf`` package, the run
directory or the trace lies below a directory those users may not enter (``/root``),
supervisord runs in a private mount namespace showing them just those paths
(:mod:`cpf.deploy.fsview`).  Started by anyone else, every program runs as the invoking
user, as the launcher does (each still gets its ``RUN/state/<program>/``).

The scenario is loaded once per command (:func:`prepare` hands it to :func:`launch`).
"""

from __future__ import annotations

import contextlib
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
import xmlrpc.client
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import IO, TYPE_CHECKING, Any

from cpf.agent import CoordinationLaw
from cpf.deploy import fsview
from cpf.deploy import programs as programs_mod
from cpf.deploy.accounts import (
    ensure_accounts,
    hand_over_trace,
    privileged,
    require_usable,
    take_back_trace,
)
from cpf.deploy.bundle import ROUTER_PROGRAM
from cpf.deploy.programs import (
    CONF_FILE,
    DEFAULT_TRACE,
    SUPERVISORD_LOG,
    SUPERVISORD_OUT,
    LaunchError,
    Program,
    config_users,
    fleet_programs,
    import_root,
    render_config,
    socket_path,
    stop_order,
    vehicle_path,
    warm_bytecode,
)
from cpf.deploy.report import (
    ProgramResult,
    exit_messages,
    format_table,
    log_tail,
    program_failed,
    run_outcome,
    summarize,
    verdict,
    write_result,
)
from cpf.deploy.supervision import (
    FINAL_STATES,
    RPC_ERRORS,
    SHUTDOWN_TIMEOUT_S,
    Supervisor,
    kill_leftovers,
    shutdown_supervisord,
    spawn_supervisord,
    stop_programs,
)
from cpf.errors import MessageError, ScenarioError
from cpf.messages import STATUS_REQUEST, Keys, Role, RunStatus, decode_status, user_name
from cpf.network.liveness import Liveness, StopEvent
from cpf.rundir import (
    RESULT_FILE,
    Mode,
    RunInfo,
    clear_design_pending,
    design_wait_supported,
    fail_design_pending,
    make_private_dirs,
    mark_design_pending,
    read_secret,
    runs_root,
    write_credentials,
    write_processes,
    write_shared,
)
from cpf.scenario import Scenario, load_scenario

if TYPE_CHECKING:
    from cpf.deploy.bundle import Installed

__all__ = ["Interrupted", "LaunchError", "Launcher", "PreparedRun", "Progress", "launch",
           "prepare", "prepare_run", "stop_on_signals"]

#: Wall seconds each role (shim, logger, all vehicles) may take to come alive.
START_TIMEOUT_S = 60.0
#: Wall seconds supervisord may take to answer XML-RPC after it was started.
RPC_TIMEOUT_S = 30.0
#: Wall seconds between two looks at the programs' states while a run is going.
POLL_S = 0.25
#: ... and for POLL_S after a liveliness token went (a program ending).
FAST_POLL_S = 0.02
#: Wall seconds the other programs may run on after the shim has ended (the shim waits
#: for them with its own bounds; beyond this they are stopped and the run fails).
LINGER_S = 45.0
#: Wall seconds a restartable program (a lockstep vehicle) may stay down while
#: supervisord restarts it before the run counts it as failed.
RESTART_GRACE_S = 5.0
#: Wall seconds between two attempts to connect to the shim's router.
CONNECT_RETRY_S = 0.1
#: Wall seconds between two status questions to the shim for the progress lines.
ASK_S = 2.0
#: Wall seconds the shim may take to answer a status question.
STATUS_TIMEOUT_S = 2.0


class _AllFinished(Exception):
    """Every program still awaited already exited 0: it came alive and did its part."""


class Interrupted(Exception):
    """SIGINT/SIGTERM arrived while the launcher was waiting."""


# --------------------------------------------------------------------------- preparation


@dataclass(frozen=True)
class PreparedRun:
    """A prepared run directory and the scenario it was prepared from (loaded once)."""

    info: RunInfo
    scenario: Scenario


def prepare(
    scenario_path: str | Path,
    out: str | Path | None,
    mode: Mode | None,
    speed: float,
    forever: bool,
    run_dir: str | Path | None = None,
    *,
    python: str = sys.executable,
    runs_dir: Path | None = None,
    foxglove: bool = True,
    direct: bool = True,
) -> PreparedRun:
    """Create the run directory of a new run of ``scenario_path``.

    Args:
        scenario_path: the scenario TOML (ScenarioError if it does not load).
        out: the MCAP file the logger writes; None: ``RUN/trace.mcap``.  As root it is
            created here and owned by the logger's user until the run ends.
        mode: lockstep or realtime; None: the scenario's ``time.mode``.
        speed: realtime pacing, simulated seconds per wall second (> 0).
        forever: run until ``cpf down`` instead of until the scenario's end.
        run_dir: the run directory (must not exist or be empty); None:
            ``<fleet>-<YYYYmmdd-HHMMSS>-<hex>`` under ``runs_dir``.
        python: the interpreter the programs run with.
        runs_dir: where new run directories go; None: :func:`cpf.rundir.runs_root`
            (``$CPF_RUNS_DIR``, else the per-user XDG state directory).
        foxglove: the logger adds the channels derived for Foxglove (``--no-foxglove``).
        direct: realtime direct edges (false: ``--via-shim``, the shim forwards all).
    """
    from cpf.network.zenoh_config import free_tcp_port

    scn = load_scenario(Path(scenario_path).resolve())
    run_mode = Mode(scn.time.mode.value) if mode is None else mode
    if scn.coordination.law is CoordinationLaw.EVENT and (forever
                                                          or run_mode is Mode.REALTIME):
        # a realtime shim cannot know when an event-triggered vehicle has said its last
        raise ScenarioError("coordination.law", 'the event law runs in a lockstep fleet only '
                            '(found a realtime run); use --mode lockstep, cpf simulate or '
                            'cpf sweep')
    tag = secrets.token_hex(3)
    fleet = f"{scn.fleet}-{tag}"
    if run_dir is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        root = runs_dir if runs_dir is not None else runs_root(None, os.environ)
        rd = (root / f"{scn.fleet}-{stamp}-{tag}").resolve()
    else:
        rd = Path(run_dir).resolve()
    _check_empty(rd)
    out_path = (rd / DEFAULT_TRACE) if out is None else Path(out).resolve()
    frozen = rd / "scenario.toml"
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
        foxglove=foxglove,
        direct=direct,
    )
    programs = fleet_programs(info, scn.vehicle_ids)
    # Least privilege (deploy/accounts.py): as root, every program runs as its own system
    # user; the users exist (or fail the run) before anything is written.
    accounts = None
    if privileged():
        accounts = ensure_accounts(programs)
        require_usable(fleet_paths(info, python, run_dir=False))
    rd.mkdir(parents=True, exist_ok=True)
    if accounts is not None:
        # an empty directory someone else made: theirs no longer (they could swap files)
        os.chown(rd, 0, 0, follow_symlinks=False)
        _check_empty(rd)
        os.chmod(rd, 0o755)
    # Every process of the run (and `cpf down`) reads this frozen copy, so editing the
    # original while the run starts or runs cannot make them disagree.
    write_shared(frozen, scn.source_text)
    info.save()
    info.logs_dir.mkdir(parents=True, exist_ok=True)
    users = [user_name(Role.LOGGER), user_name(Role.OPERATOR)]
    users += [user_name(Role.VEHICLE, i) for i in scn.vehicle_ids]
    if accounts is None:
        write_credentials(info, users)
        make_private_dirs(info, {p.name: None for p in programs})
    else:
        os.chmod(info.logs_dir, 0o700)  # supervisord (root) writes the programs' logs
        write_credentials(info, users, owners=accounts.secret_owners(programs),
                          router_owner=accounts.programs["shim"].owner)
        make_private_dirs(info, {n: a.owner for n, a in accounts.programs.items()})
    same_python = os.path.realpath(python) == os.path.realpath(sys.executable)
    if same_python:
        # ~100 programs must not each compile cpf at start-up (compileall's work, done
        # also under PYTHONDONTWRITEBYTECODE, which would otherwise make every start
        # compile every module)
        warm_bytecode()
    conf = render_config(info, programs, python=python, pythonpath=str(import_root()),
                         fast_vehicles=vehicle_path() if same_python else None,
                         users=None if accounts is None else accounts.users)
    (rd / CONF_FILE).write_text(conf)
    if accounts is not None:
        # the logger writes the trace in place: it needs no right on --out's directory
        hand_over_trace(out_path, accounts.programs["logger"])
    return PreparedRun(info, scn)


def _check_empty(rd: Path) -> None:
    if rd.exists() and (not rd.is_dir() or any(rd.iterdir())):
        raise LaunchError(f"run directory {rd} already exists and is not empty")


def fleet_paths(info: RunInfo, python: str, *, run_dir: bool = True) -> list[Path]:
    """What the fleet's programs must reach: the interpreter and its prefixes, the
    directory ``cpf`` is imported from, (``run_dir``) the run directory and the trace."""
    exe = Path(python)
    paths = [exe, Path(os.path.realpath(exe)), exe.parent.parent,
             Path(os.path.realpath(exe)).parent.parent, import_root()]
    if os.path.realpath(python) == os.path.realpath(sys.executable):
        paths += [Path(p) for p in (sys.prefix, sys.base_prefix, sys.exec_prefix,
                                    sys.base_exec_prefix)]
    if run_dir:
        paths += [info.path, Path(info.out)]
    return list(dict.fromkeys(paths))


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
    """:func:`prepare`, returning only the run's RunInfo."""
    return prepare(scenario_path, out, mode, speed, forever, run_dir, python=python).info


# --------------------------------------------------------------------------- progress


class Progress:
    """Prints the run's simulated time every 10 % of it (asks the shim every ASK_S s).

    Args:
        t0, span: the scenario's start time and duration (span None: no progress).
        say: prints one line.
        ask: sends one status question; its answer goes to :meth:`on_status` (from any
            thread), so the launcher's main loop never blocks on the shim.
    """

    def __init__(self, t0: float, span: float | None, say: Callable[[str], None],
                 ask: Callable[[Callable[[RunStatus], None]], None],
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.t0 = t0
        self.span = span
        self.say = say
        self.ask = ask
        self.clock = clock
        self.next_frac = 0.1
        self.wall0 = clock()
        self.next_ask = self.wall0 + ASK_S
        self._latest: RunStatus | None = None  # written by on_status, read by report

    def on_status(self, st: RunStatus) -> None:
        self._latest = st

    def report(self) -> None:
        """Ask when due; print a line when the last answer crossed the next 10 %."""
        if self.span is None or self.span <= 0:
            return
        now = self.clock()
        st, self._latest = self._latest, None
        if st is not None:
            frac = (st.t - self.t0) / self.span
            if frac + 1e-9 >= self.next_frac:
                self.say(f"  t = {st.t:.1f} s ({100 * min(frac, 1.0):.0f} %), "
                         f"{st.delivered} delivered, {st.dropped} dropped, "
                         f"wall {now - self.wall0:.1f} s")
                while self.next_frac <= frac + 1e-9:
                    self.next_frac += 0.1
        if now >= self.next_ask:
            self.next_ask = now + ASK_S
            self.ask(self.on_status)


# --------------------------------------------------------------------------- launcher


class Launcher:
    """Starts, watches and stops one run's processes through supervisord.

    Args:
        info: the prepared run (:func:`prepare`).
        stop: set by SIGINT/SIGTERM; every wait of the launcher checks it (a
            :class:`~cpf.network.liveness.StopEvent` also wakes the liveliness waits).
        detach: ``cpf up``: leave supervisord and the fleet running once all are alive.
        progress: stream of the progress lines ("starting shim ... alive (0.4 s)");
            default stderr.
        report: stream of the final table; default stdout.
        start_timeout: wall seconds each role may take to come alive.
        scenario: the run's scenario (None: loaded from the run directory).
        host: one host's part of a run across several hosts (``cpf host``,
            :mod:`cpf.deploy.bundle`): only its programs are started here; on the shim's
            host the launcher also waits for the other hosts' processes to come alive.
            None: every program runs here.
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
        scenario: Scenario | None = None,
        host: Installed | None = None,
    ) -> None:
        self.info = info
        self.stop = stop
        self.detach = detach
        self.progress = sys.stderr if progress is None else progress
        self.report = sys.stdout if report is None else report
        self.start_timeout = start_timeout
        self.python = python
        self.scenario = load_scenario(info.scenario_path) if scenario is None else scenario
        self.programs = fleet_programs(info, self.scenario.vehicle_ids)
        #: processes of the run that other hosts start (waited for, never started here)
        self.remote: tuple[Program, ...] = ()
        self.host = host
        if host is not None:
            self.programs, self.remote = host.programs, host.remote
        #: the shim starts with the others and waits for the design (cpf.rundir
        #: .await_design): its imports overlap the design instead of following it
        self.early_shim = host is None and design_wait_supported()
        self.keys = Keys(info.fleet)
        self.rpc = Supervisor(socket_path(info.run_dir))
        #: restarts per program seen during the run, and the last pid of each
        self.restarts: dict[str, int] = {}
        self.pids_seen: dict[str, int] = {}
        self.proc: subprocess.Popen[bytes] | None = None
        self.session: Any = None
        self._design_error: str | None = None
        self._live_sub: Any = None
        self.liveness = Liveness(self.keys)
        self._fast_until = 0.0  # monotonic s: look at the programs often until then
        self.pids: dict[str, int] = {}
        self.killed: list[str] = []
        #: a host's router was stopped (cleanly) because its processes had all ended
        self.router_retired = False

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
        from cpf.network.ingress import direct_bounds
        from cpf.rundir import write_run_design, write_vehicle_setups

        if self.host is not None:
            return  # a host bundle carries the run's design (cpf deploy render made it)
        try:
            fleet = build_fleet(self.scenario)
            # each vehicle starts from its own setup file: no scenario, SOCP or numpy;
            # written before the design, whose file lets the waiting shim go on (its
            # router up, a vehicle reads its setup at once)
            info = self.info
            direct = (direct_bounds(fleet, info.speed,
                                    t_end=math.inf if info.forever else None)
                      if info.mode is Mode.REALTIME and info.direct else None)
            write_vehicle_setups(info, fleet.configs, self.scenario.time.duration,
                                 direct=direct)
            write_run_design(self.info, fleet.design_json())
        except (CpfError, OSError) as exc:
            self._design_error = f"gain design failed: {exc}"
        except Exception as exc:  # a bug: reported as the run's error, not as the shim's
            self._design_error = f"gain design failed: {exc!r}"
            raise
        finally:
            if self.early_shim:  # a waiting shim goes on, or fails at once
                if self._design_error is None:
                    clear_design_pending(self.info)
                else:
                    fail_design_pending(self.info)

    def start_supervisord(self) -> None:
        """Start supervisord (child, own session) and wait until its RPC answers RUNNING."""
        rd = self.info.path
        masks: tuple[fsview.Mask, ...] = ()
        if config_users((rd / CONF_FILE).read_text()):
            # the programs run as other users: they get a view of what they must reach
            masks = fsview.plan(fleet_paths(self.info, self.python))
        self.proc = spawn_supervisord(rd, self.python, detach=self.detach, masks=masks)
        deadline = time.monotonic() + RPC_TIMEOUT_S
        while True:
            rc = self.proc.poll()
            if rc is not None:
                tail = log_tail(rd / SUPERVISORD_OUT, 1) or log_tail(rd / SUPERVISORD_LOG, 1)
                raise LaunchError(f"supervisord exited with status {rc} at startup: "
                                  f"{tail[0] if tail else '(no output)'}")
            with contextlib.suppress(*RPC_ERRORS):
                if self.rpc.state() == "RUNNING":
                    return
            if time.monotonic() > deadline:
                raise LaunchError(f"supervisord did not answer on {self.rpc.sock} within "
                                  f"{RPC_TIMEOUT_S:g} s; see {self._rel(rd / SUPERVISORD_LOG)}")
            if self.stop.wait(0.05):
                raise Interrupted()

    # ------------------------------------------------------------------ programs
    def _check(self, progs: Sequence[Program], *, finished: bool = False) -> None:
        """Raise if the user interrupted or one of ``progs`` is no longer running;
        ``finished``: raise :class:`_AllFinished` when every one of ``progs`` whose token
        has not been seen exited 0."""
        if self.stop.is_set():
            raise Interrupted()
        done = 0
        seen = self.liveness.seen
        unseen = [p for p in progs if p.alive_key(self.info.fleet) not in seen]
        for prog in progs:
            pi = self.rpc.info(prog.name)
            if pi["statename"] == "EXITED" and pi.get("exitstatus") == 0:
                # it came alive and finished its part before we saw its token (a short
                # run on a busy machine: the programs started before our session, and a
                # token that came and went before it is in no history)
                done += prog in unseen
                continue
            if pi["statename"] not in ("RUNNING", "STARTING"):
                msg = exit_messages(self.info.path).get(prog.name, pi["statename"].lower())
                tail = log_tail(prog.log_file(self.info), 1)
                raise LaunchError(
                    f"{prog.name} stopped before it came alive ({msg}); see "
                    f"{self._rel(prog.log_file(self.info))}" + (f": {tail[0]}" if tail else "")
                )
        if finished and unseen and done == len(unseen):
            raise _AllFinished()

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

    def _start_many(self, progs: Sequence[Program]) -> None:
        failed = self.rpc.start_many([p.name for p in progs])
        for prog in progs:
            if prog.name in failed:
                tail = log_tail(prog.log_file(self.info), 1)
                raise LaunchError(
                    f"{prog.name} failed to start ({failed[prog.name]}); see "
                    f"{self._rel(prog.log_file(self.info))}" + (f": {tail[0]}" if tail else ""))
        infos = {i["name"]: i for i in self.rpc.all_info()}
        for prog in progs:
            self.pids[prog.name] = int(infos[prog.name]["pid"])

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
        self._live_sub = self.liveness.subscribe(self.session)

    def _wait_alive(self, progs: Sequence[Program], t0: float) -> None:
        keys = {p.alive_key(self.info.fleet) for p in progs}
        local = [p for p in progs if p not in self.remote]  # supervisord knows these
        try:
            alive = self.liveness.wait_seen(
                keys, self.start_timeout,
                lambda: self._check(local, finished=len(local) == len(progs)),
                check_every=POLL_S, stop=self.stop)
        except _AllFinished:
            alive = True
        if not alive:
            if self.stop.is_set():
                raise Interrupted()
            seen = self.liveness.seen
            late = [p for p in progs if p.alive_key(self.info.fleet) not in seen]
            self.say(" TIMEOUT")
            raise LaunchError(
                f"not alive within {self.start_timeout:g} s: "
                + ", ".join(f"{p.name} (token {p.alive_key(self.info.fleet)}, log "
                            f"{self._rel(p.log_file(self.info))})" for p in late)
            )
        self.say(f" alive ({time.monotonic() - t0:.1f} s)")

    def _await_design(self, designer: threading.Thread | None) -> None:
        """Wait for the gain design (a thread since supervisord's start); LaunchError if
        it failed, Interrupted on SIGINT/SIGTERM."""
        while designer is not None and designer.is_alive():
            designer.join(POLL_S)
            if self.stop.is_set():
                raise Interrupted()
        if self._design_error is not None:
            raise LaunchError(self._design_error)
        if self.stop.is_set():
            raise Interrupted()

    def _router_up(self) -> None:
        """Mark the run's router as listening: a program that starts from now on (a
        restart) connects at once or fails, it does not wait (RunInfo.router_up_file)."""
        write_shared(self.info.router_up_file, f"{time.time():.6f}\n")

    def start_fleet(self, designer: threading.Thread | None = None) -> None:
        """Start the fleet's programs and wait until all are alive.

        On one host, the shim, the logger and the vehicles start at once, while the
        gain design (``designer``) is still running: they import their code meanwhile;
        the shim waits for the design (``RUN/design.pending``, cpf.rundir.await_design;
        where it cannot, it starts once the design is written), the others for its
        router (Zenoh retries the connection) and read the design once connected.  Across
        hosts, the shim first, then the rest (the other hosts start their own)."""
        if self.host is not None:
            self._await_design(designer)
            if not self.host.part.coordinator:
                self._start_member()
                return
            shim, *rest = self.programs
            self._start_coordinator(shim, rest)
            return
        shim, logger, *vehicles = self.programs
        t0 = time.monotonic()
        early = [shim] if self.early_shim else []
        # supervisord spawns them in one request; they wait for the router (and the
        # shim, started with them where it can wait for the design, for the design)
        self.say(f"starting {'the shim, ' if early else ''}the logger and {len(vehicles)} "
                 f"vehicles ({', '.join(v.name for v in vehicles)}) ...", end="")
        self._start_many([*early, logger, *vehicles])
        self.write_processes()
        self.say(" started; they wait for the gain design" if early
                 else " started; they wait for the shim's router")
        self._await_design(designer)
        t1 = time.monotonic()
        if early:
            self.say("design written; waiting for the shim ...", end="")
        else:
            self.say("starting shim ...", end="")
            self._start(shim)
            self.write_processes()
        self._connect(shim, t1 + self.start_timeout)
        self._wait_alive([shim], t1)
        self._router_up()
        self.say(f"waiting for the logger and {len(vehicles)} vehicles ...", end="")
        self._wait_alive([logger, *vehicles], time.monotonic())
        now = time.monotonic()
        since = "the design was written" if early else "the shim's start"
        self.say(f"all {len(self.programs)} processes alive in {now - t1:.1f} s from "
                 f"{since} ({now - t0:.1f} s from the first program's): fleet "
                 f"{self.info.fleet}, run dir {self._rel(self.info.run_dir)}")

    def _start_coordinator(self, shim: Program, rest: Sequence[Program]) -> None:
        """The shim's host of a run across hosts: the shim, then what else runs here, then
        wait until every process of every host is alive (the others start their own)."""
        t0 = time.monotonic()
        self.say("starting shim ...", end="")
        self._start(shim)
        self._connect(shim, t0 + self.start_timeout)
        self._wait_alive([shim], t0)
        self._router_up()
        t = time.monotonic()
        if rest:
            self.say(f"starting {', '.join(p.name for p in rest)} ...", end="")
            self._start_many(rest)
            self.say(" started")
        self.write_processes()
        self.say(f"waiting for {len(rest) + len(self.remote)} processes "
                 f"({len(self.remote)} on other hosts) ...", end="")
        self._wait_alive([*rest, *self.remote], t)
        self.say(f"all {len(self.programs) + len(self.remote)} processes alive in "
                 f"{time.monotonic() - t0:.1f} s: fleet {self.info.fleet}, run dir "
                 f"{self._rel(self.info.run_dir)}")

    def _start_member(self) -> None:
        """A host without the shim: its router, once it listens its vehicles (the shim's
        host waits for them to come alive through the routers)."""
        router, *rest = self.programs
        t0 = time.monotonic()
        self.say("starting router ...", end="")
        self._start(router)
        while not _listening(self.info.router_port):
            self._check([router])
            if time.monotonic() - t0 > self.start_timeout:
                raise LaunchError(f"the router does not listen on 127.0.0.1:"
                                  f"{self.info.router_port} within {self.start_timeout:g} s; "
                                  f"see {self._rel(router.log_file(self.info))}")
            if self.stop.wait(CONNECT_RETRY_S):
                raise Interrupted()
        self.say(f" listening ({time.monotonic() - t0:.1f} s)")
        self._router_up()
        if rest:
            self.say(f"starting {', '.join(p.name for p in rest)} ...", end="")
            self._start_many(rest)
            self.say(" started")
        self.write_processes()

    def write_processes(self) -> None:
        host = socket.gethostname()
        rows: list[dict[str, Any]] = []
        hosts = {} if self.host is None else self.host.part.program_hosts
        for p in (*self.programs, *self.remote):
            if p.name not in self.pids and p not in self.remote:
                continue
            row: dict[str, Any] = {"role": p.role.value, "id": p.ident,
                                   "pid": self.pids.get(p.name), "host": hosts.get(p.name, host),
                                   "program": p.name}
            if self.host is not None:
                row["machine"] = host
            rows.append(row)
        write_processes(self.info, rows)

    def stop_programs_named(self, names: Sequence[str]) -> None:
        outcome = stop_programs(self.rpc, [list(names)], say=self.say)
        self.killed += [n for n in outcome.killed if n not in self.killed]

    def stop_programs(self) -> list[dict[str, Any]] | None:
        """Stop every running program: vehicles first, then the shim, the logger last;
        SIGKILL for any still running 2 s after its SIGTERM.  supervisord's final infos."""
        outcome = stop_programs(
            self.rpc, [[p.name for p in phase] for phase in stop_order(self.programs)],
            say=self.say)
        self.killed += [n for n in outcome.killed if n not in self.killed]
        return outcome.infos

    def wait_for_end(self) -> tuple[list[dict[str, Any]], bool]:
        """Wait until every program has exited; stop the rest at the first failure or signal.

        Returns the final process infos and whether the run was interrupted.
        """
        progress = Progress(self.scenario.time.t0,
                            None if self.info.forever else self.scenario.time.duration,
                            self.say, self.ask_status)
        restartable = {p.name for p in self.programs if programs_mod.restartable(self.info, p)}
        down_since: dict[str, float] = {}
        shim_done: float | None = None
        router = _router_program(self.programs)
        # the pids started are the baseline: a program killed and restarted before the
        # first look below is still seen as restarted
        for name, pid in self.pids.items():
            self.pids_seen.setdefault(name, pid)
        while True:
            infos = self.rpc.all_info()
            self._note_restarts(infos)
            if router is not None and all(i["statename"] in FINAL_STATES
                                          and not program_failed(i)
                                          for i in infos if i["name"] != router):
                # a host's own processes have all ended: its router has nothing left to do
                self.stop_programs_named([router])
                self.router_retired = router not in self.killed
                infos = self.rpc.all_info()
            if all(i["statename"] in FINAL_STATES for i in infos) and not any(
                    program_failed(i) and i["name"] in restartable
                    and time.monotonic() - down_since.get(i["name"], time.monotonic())
                    < RESTART_GRACE_S for i in infos):
                return infos, False
            interrupted = self.stop.is_set()
            now = time.monotonic()
            shim = next((i for i in infos if i["name"] == "shim"), None)
            if shim is not None and shim["statename"] in FINAL_STATES:
                shim_done = now if shim_done is None else shim_done
                if now - shim_done > LINGER_S:
                    late = [i["name"] for i in infos if i["statename"] not in FINAL_STATES]
                    raise LaunchError(f"{', '.join(late)} still running {LINGER_S:g} s after "
                                      "the shim ended (frozen?): stopped")
            bad = []
            for i in infos:
                if not program_failed(i):
                    down_since.pop(i["name"], None)
                elif i["name"] in restartable and i["statename"] != "FATAL":
                    # supervisord restarts it (the vehicle resumes from its checkpoint)
                    if now - down_since.setdefault(i["name"], now) > RESTART_GRACE_S:
                        bad.append(i)
                else:
                    bad.append(i)
            if interrupted:
                self.say("interrupted: stopping the fleet")
            elif bad:
                msgs = exit_messages(self.info.path)
                self.say("; ".join(f"{i['name']} failed ({msgs.get(i['name'], i['statename'])})"
                                   for i in bad) + ": stopping the fleet")
            else:
                progress.report()
                self._await_change(POLL_S)
                continue
            final = self.stop_programs()
            return (final if final is not None else self.rpc.all_info()), interrupted

    def _await_change(self, timeout: float) -> None:
        """Wait up to ``timeout`` s before the next look at the programs, less when a
        liveliness token goes: a program's token goes as it ends, and
        supervisord sees its exit a few milliseconds later, so the next looks follow at
        FAST_POLL_S for a while."""
        now = time.monotonic()
        if now < self._fast_until:
            self.stop.wait(FAST_POLL_S)
            return
        before = self.liveness.alive
        # a token that goes (a program ending); at most one fast stretch a second, so a
        # vehicle flapping its own token cannot keep the launcher polling supervisord
        if (self.liveness.wait(lambda v: not before <= v.alive, timeout, stop=self.stop)
                and now - self._fast_until >= 1.0):
            self._fast_until = time.monotonic() + POLL_S

    def _note_restarts(self, infos: Sequence[Mapping[str, Any]]) -> None:
        """Count the restarts of each program (a new pid while the run goes on)."""
        for i in infos:
            pid = i.get("pid") or 0
            if not pid:
                continue
            old = self.pids_seen.get(i["name"])
            if old is not None and old != pid:
                self.restarts[i["name"]] = self.restarts.get(i["name"], 0) + 1
                self.say(f"{i['name']} was restarted (pid {old} -> {pid})")
            self.pids_seen[i["name"]] = pid

    def ask_status(self, then: Callable[[RunStatus], None]) -> None:
        """Ask the shim for its status without waiting; ``then`` gets the answer (in a
        Zenoh thread).  Nothing happens when there is no session or no valid answer."""
        if self.session is None:
            return

        def on_reply(reply: Any) -> None:
            if reply.ok is None:
                return
            try:
                st = decode_status(reply.ok.payload.to_bytes())
            except MessageError:
                return
            then(st)

        with contextlib.suppress(Exception):  # a closing session: no progress line
            self.session.get(self.keys.control_status, on_reply, payload=STATUS_REQUEST,
                             timeout=STATUS_TIMEOUT_S)

    # ------------------------------------------------------------------ teardown
    def close_session(self) -> None:
        if self._live_sub is not None:
            with contextlib.suppress(Exception):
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
                infos = self.stop_programs()
                if infos is None:
                    infos = self.rpc.all_info()
            except RPC_ERRORS as exc:
                self.say(f"supervisord does not answer ({exc}); terminating it")
                self.proc.terminate()
            if not shutdown_supervisord(self.rpc, None, self.proc):
                self.say(f"supervisord did not exit within {SHUTDOWN_TIMEOUT_S:g} s; killed it")
        self.rpc.close()
        leftovers = kill_leftovers(self.info.run_dir)
        for d in leftovers:
            self.say(f"killed a leftover process of the run: {d}")
        if privileged():
            take_back_trace(self.info.out)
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
            # The logger and the vehicles start during the design too (start_fleet).
            if self.early_shim:
                mark_design_pending(self.info)  # the shim starts during the design
            designer = threading.Thread(target=self._design, name="design", daemon=True)
            designer.start()
            self.start_supervisord()
            if self.stop.is_set():
                raise Interrupted()
            self.start_fleet(designer)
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
        except RPC_ERRORS as exc:
            error = f"supervisord ({self.rpc.sock}) failed: {exc!r}"
            self.say(f"cpf {'up' if self.detach else 'run'}: error: {error}")
        finally:
            self.close_session()
            if not keep:
                final, leftovers = self.teardown()
                if self.early_shim:  # (interrupted during the design: no marker left)
                    clear_design_pending(self.info)
                infos = final if final is not None else (infos or [])
                results = summarize(self.info, self.programs, infos, self.pids,
                                    killed=self.killed)
                # a host's router stopped once its processes ended is how it should end
                judged = [r for r in results if not (
                    self.router_retired and r.program == _router_program(self.programs)
                    and r.state == "STOPPED" and r.exitstatus == 0)]
                ok, rc = run_outcome(judged, interrupted=interrupted, error=error,
                                     leftovers=leftovers)
                write_result(self.info, results, ok=ok, rc=rc, interrupted=interrupted,
                             error=error, leftovers=leftovers, restarts=self.restarts)
                self._print_report(results, ok, interrupted)
        return rc

    def _print_report(self, results: Sequence[ProgramResult], ok: bool,
                      interrupted: bool) -> None:
        for line in format_table(results):
            print(line, file=self.report)
        for r in results:
            if r.bad:
                what = "failed" if r.failed else "had to be killed"
                print(f"{r.program} {what}: see {self._rel(r.log)}", file=self.report)
                for ln in log_tail(Path(r.log)):
                    print(f"  | {ln}", file=self.report)
        print(f"run {self.info.run_id}: {verdict(ok, interrupted)}; "
              f"trace {self._rel(self.info.out)}; "
              f"result {self._rel(self.info.path / RESULT_FILE)}", file=self.report, flush=True)


def _router_program(programs: Sequence[Program]) -> str | None:
    return ROUTER_PROGRAM if any(p.name == ROUTER_PROGRAM for p in programs) else None


def _listening(port: int) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:``port`` (a router's
    readiness: zenoh binds its listeners before ``zenoh.open`` returns)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


# --------------------------------------------------------------------------- signals


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM set ``stop`` instead of killing the launcher.

    The Python-level handlers do nothing; the signal number reaches a watcher thread
    through :func:`signal.set_wakeup_fd`, and that thread sets ``stop``.  So no lock is
    ever taken inside a signal handler (``Event.set`` in a handler can deadlock with the
    main thread's own ``stop.wait``), and the main thread wakes at once from
    ``stop.wait``.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    watched = {int(signal.SIGINT), int(signal.SIGTERM)}
    r, w = os.pipe()
    os.set_blocking(w, False)

    def watch() -> None:
        while True:
            try:
                data = os.read(r, 64)
            except OSError:
                return
            if not data:
                return
            if watched & set(data):
                stop.set()

    def handler(signum: int, frame: FrameType | None) -> None:
        pass  # the wakeup fd already carried it to watch()

    watcher = threading.Thread(target=watch, name="signals", daemon=True)
    watcher.start()
    old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        signal.set_wakeup_fd(old_fd)
        os.close(w)
        watcher.join(1.0)
        os.close(r)


def launch(info: RunInfo, *, detach: bool, progress: IO[str] | None = None,
           report: IO[str] | None = None, start_timeout: float = START_TIMEOUT_S,
           scenario: Scenario | None = None, host: Installed | None = None) -> int:
    """``cpf run`` (detach=False) or ``cpf up`` (detach=True) of a prepared run; with
    ``host``, one host's part of a run across several hosts (``cpf host``)."""
    stop = StopEvent()
    with stop_on_signals(stop):
        launcher = Launcher(info, stop=stop, detach=detach, progress=progress, report=report,
                            start_timeout=start_timeout, scenario=scenario, host=host)
        return launcher.execute()
