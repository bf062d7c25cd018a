"""The programs of a fleet run and the supervisord configuration that runs them.

:func:`fleet_programs` lists the processes of a run in start order (shim, logger,
one vehicle per id); :func:`render_config` renders ``supervisord.conf`` from
``deploy/supervisord.conf.tmpl`` with one ``[program:x]`` section per program
(``deploy/program.conf.tmpl``), with ``user=`` for each program when the run is
privileged (the launcher runs as root, see :mod:`cpf.deploy.accounts`).  Nothing here
starts anything.
"""

from __future__ import annotations

import hashlib
import os
import re
import shlex
import string
import sys
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from cpf.errors import CpfError
from cpf.messages import Keys, Role
from cpf.rundir import RunInfo

CONF_FILE = "supervisord.conf"
PID_FILE = "supervisord.pid"
SOCKET_FILE = "supervisor.sock"
SUPERVISORD_OUT = "supervisord.out"
SUPERVISORD_LOG = "supervisord.log"
RUNS_DIR = "runs"
DEFAULT_TRACE = "trace.mcap"
#: Wall seconds a program may take to exit after SIGTERM before the launcher (or
#: ``cpf down``) kills it (SIGKILL to its process group).
STOP_WAIT_S = 2
#: supervisord's own ``stopwaitsecs``: a later backstop, for a stop nobody watches (the
#: launcher gone).  Were it STOP_WAIT_S, supervisord and the launcher would race to
#: kill a stubborn program, and the launcher would report it as having stopped.
SUPERVISORD_STOP_WAIT_S = STOP_WAIT_S + 2

#: Longest unix socket path we bind (sun_path is 108 bytes with its NUL).
_SUN_PATH_MAX = 100
_TEMPLATES = Path(__file__).resolve().parent
_UNSAFE_IN_CONF = re.compile(r"[\n\r;#\"]")


class LaunchError(CpfError):
    """A fleet run cannot be prepared, started or stopped; the message says what and where."""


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
        return Keys(fleet).alive(self.role, self.ident)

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
        Program(f"vehicle-{i}", Role.VEHICLE, i, VEHICLE_MODULE,
                (*rd, "--vehicle", str(i)), 300)
        for i in sorted(vehicle_ids)
    ]
    return tuple(progs)


def stop_order(programs: Sequence[Program]) -> list[list[Program]]:
    """The phases in which a run is stopped: every vehicle at once, the shim, the logger
    last (so it records everything the others said before they left)."""
    vehicles = [p for p in programs if p.role is Role.VEHICLE]
    return [ph for ph in (vehicles, [p for p in programs if p.role is Role.SHIM],
                          [p for p in programs if p.role is Role.LOGGER]) if ph]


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


def _pyc_current(src: str, pyc: str) -> bool:
    """Whether ``pyc`` is what the interpreter would accept for ``src``: its header
    (PEP 552, timestamp-based) names this interpreter's magic, src's mtime and size."""
    import importlib.util

    try:
        st = os.stat(src)
        with open(pyc, "rb") as f:
            head = f.read(16)
    except OSError:
        return False
    return (len(head) == 16 and head[:4] == importlib.util.MAGIC_NUMBER
            and int.from_bytes(head[4:8], "little") == 0
            and int.from_bytes(head[8:12], "little") == int(st.st_mtime) & 0xFFFFFFFF
            and int.from_bytes(head[12:16], "little") == st.st_size & 0xFFFFFFFF)


def warm_bytecode(root: Path | None = None) -> int:
    """Byte-compile the ``cpf`` package (its symlinked sub-packages included) in place
    where a ``.pyc`` is missing or stale, as ``python -m compileall`` would, so that no
    fleet process compiles at start-up: as root the programs run as users who cannot
    write ``__pycache__``, and with ``PYTHONDONTWRITEBYTECODE`` nobody writes it; each
    of ~100 processes would compile every module on every start.  (A pycache prefix
    would not do: the interpreter then looks for the standard library's bytecode there
    too.)  Returns the number of files (re)compiled; a tree that cannot be written is
    left as it is (the processes then compile in memory)."""
    import importlib.util
    import py_compile

    pkg = (root or import_root()) / "cpf"
    n = 0
    for dirpath, _dirs, files in os.walk(pkg, followlinks=True):
        if "__pycache__" in dirpath:
            continue
        for name in files:
            if not name.endswith(".py"):
                continue
            src = os.path.join(dirpath, name)
            pyc = importlib.util.cache_from_source(src)
            if _pyc_current(src, pyc):
                continue
            try:
                py_compile.compile(src, cfile=pyc, doraise=True)
                n += 1
            except (OSError, py_compile.PyCompileError):
                continue  # not ours to write: the process compiles in memory
    return n


def vehicle_path() -> str:
    """``PYTHONPATH`` of a vehicle started with ``python -S`` by this interpreter: the
    import root, then every directory of this process's ``sys.path`` that is not the
    standard library's (site-packages, .pth additions).  Skipping ``site`` saves each
    of up to ~100 vehicle processes its start-up work (about 45 ms of CPU here)."""
    import sysconfig

    std = {os.path.realpath(p) for p in (sysconfig.get_path("stdlib"),
                                         sysconfig.get_path("platstdlib")) if p}
    std |= {os.path.join(p, "lib-dynload") for p in set(std)}
    dirs = [str(import_root())]
    for p in sys.path[1:]:
        if (p and os.path.isdir(p) and os.path.realpath(p) not in std
                and p not in dirs):
            dirs.append(p)
    return os.pathsep.join(dirs)


#: The vehicle process (it checkpoints, so supervisord may restart it).
VEHICLE_MODULE = "cpf.agents.process"
#: Exit status of a vehicle restarted too often (see cpf.agents.process).
EXIT_GAVE_UP = 6


def restartable(info: RunInfo, prog: Program) -> bool:
    """Whether supervisord restarts ``prog`` when it dies: vehicles (they resume from
    their checkpoint; in lockstep the shim grants them again, in realtime it hands them
    the clock and the topology)."""
    return prog.role is Role.VEHICLE and prog.module == VEHICLE_MODULE


#: umask of a program that runs as its own user: what it creates is its own alone.
PROGRAM_UMASK = "077"
_USER_RE = re.compile(r"^[a-z_][a-z0-9_-]{0,31}$")


def _account(prog: Program, info: RunInfo, user: str | None) -> tuple[str, str]:
    """The ``user=``/``umask=`` lines and the extra environment of ``prog``."""
    if user is None:
        return "; runs as the user who started the run (the launcher is not root)", ""
    if not _USER_RE.match(user):
        raise LaunchError(f"system user {user!r} of {prog.name} is not a valid user name")
    home = _conf_value(str(info.private_dir(prog.name)), "home directory")
    return (f"; runs as its own system user (see deploy/accounts.py)\nuser={user}\n"
            f"umask={PROGRAM_UMASK}",
            f',HOME="{home}",USER="{user}",LOGNAME="{user}"')


def render_config(
    info: RunInfo, programs: Sequence[Program], *, python: str, pythonpath: str,
    users: Mapping[str, str] | None = None, fast_vehicles: str | None = None,
) -> str:
    """The text of ``supervisord.conf`` for ``programs`` of the run ``info``.

    ``users``: program name -> the system user it runs as (``user=``, umask 077, and
    HOME its private directory ``RUN/state/<program>``); None: every program runs as
    supervisord does (the invoking user).  ``fast_vehicles``: vehicles run
    ``python -S`` with this ``PYTHONPATH`` (see :func:`vehicle_path`).
    """
    main = string.Template((_TEMPLATES / "supervisord.conf.tmpl").read_text())
    section = string.Template((_TEMPLATES / "program.conf.tmpl").read_text())
    rd = _conf_value(info.run_dir, "run directory")
    blocks = []
    for prog in programs:
        argv, path = prog.argv(python), pythonpath
        if fast_vehicles is not None and prog.role is Role.VEHICLE:
            argv, path = [argv[0], "-S", *argv[1:]], fast_vehicles
        cmd = " ".join(shlex.quote(a) for a in argv)
        account, environment = _account(prog, info, None if users is None else users[prog.name])
        blocks.append(section.substitute(
            name=prog.name,
            role=prog.role.value,
            ident=prog.ident,
            command=_conf_value(cmd, "command"),
            run_dir=rd,
            priority=prog.priority,
            stopwaitsecs=SUPERVISORD_STOP_WAIT_S,
            # a vehicle that dies is restarted by supervisord and resumes from its
            # checkpoint; anything else that dies fails the run
            autorestart="unexpected" if restartable(info, prog) else "false",
            # a vehicle ends its own crash loop: after MAX_RESTARTS restarts it exits
            # with EXIT_GAVE_UP, which supervisord does not restart (and the run fails)
            exitcodes=f"0,{EXIT_GAVE_UP}" if restartable(info, prog) else "0",
            log=_conf_value(str(prog.log_file(info)), "log file"),
            pythonpath=_conf_value(path, "PYTHONPATH"),
            account=account,
            environment=environment,
        ))
    return main.substitute(
        run_dir=rd,
        run_id=_conf_value(info.run_id, "run id"),
        fleet=info.fleet,
        socket=_conf_value(str(socket_path(info.run_dir)), "socket path"),
        programs="\n".join(blocks),
    )


_SECTION_RE = re.compile(r"^\[program:([^\]]+)\]\s*$")
_USER_LINE_RE = re.compile(r"^user=(\S+)\s*$")


def config_users(text: str) -> dict[str, str]:
    """Program -> ``user=`` of the ``[program:x]`` sections of a ``supervisord.conf``
    (those without ``user=`` are left out; {} for a run that is not privileged)."""
    out: dict[str, str] = {}
    program = None
    for line in text.splitlines():
        m = _SECTION_RE.match(line)
        if m:
            program = m.group(1)
            continue
        if line.startswith("["):
            program = None
            continue
        u = _USER_LINE_RE.match(line)
        if u and program is not None:
            out[program] = u.group(1)
    return out
