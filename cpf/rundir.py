"""The run directory shared by the launcher and every fleet process.

Layout (see also docs/design.md, "The run directory and start-up", and "Security model"):

* ``run.json``        -- :class:`RunInfo`, written by the launcher before anything starts
* ``scenario.toml``, ``gains.json``, ``processes.json`` -- the frozen scenario, the shared
  gain design, the process list (role, id, pid, host) once all are running
* ``secrets/<user>``  -- one Zenoh password per user (mode 0600)
* ``credentials.txt`` -- the router's usrpwd dictionary (``user:password`` lines, mode 0600)
* ``state/<program>/`` -- each program's private writable directory (mode 0700);
  ``state/vehicle-<i>/`` (:meth:`RunInfo.state_dir`) holds vehicle i's checkpoints
* ``logs/``           -- per-process logs; ``result.json`` -- the launcher's verdict

Who may read what.  The files every process reads (``run.json``, ``scenario.toml``,
``gains.json``, ``processes.json``) are written mode 0644 in a directory every process
can enter.  When the launcher runs as root (``cpf.deploy.accounts``) every program runs
as its own system user and the launcher passes ``owners`` here: ``secrets/`` is then 0711
(enterable, not listable) and each secret 0600 owned by its user, ``credentials.txt``
0600 owned by the shim's user, and each ``state/<program>/`` owned by its program's
user; otherwise everything belongs to the user who started the run (as before).
"""

from __future__ import annotations

import contextlib
import enum
import io
import json
import os
import pickle
import re
import sys
from collections.abc import Callable, Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NoReturn

from cpf.errors import CpfError

RUN_FILE = "run.json"
PROCESSES_FILE = "processes.json"
RESULT_FILE = "result.json"
STATE_DIR = "state"
#: Mode of the files every process of the run reads.
SHARED_MODE = 0o644
#: (uid, gid) of the system user that owns a file or directory of the run.
Owner = tuple[int, int]
#: Upper bound of the realtime pacing factor (sim seconds per wall second).
MAX_SPEED = 1e6


class RunDirError(CpfError):
    """The run directory is missing or malformed."""


#: Environment variable naming the directory that holds the run directories.
RUNS_DIR_ENV = "CPF_RUNS_DIR"
#: Wall seconds a program started before the run's router listens waits for it (the
#: launcher gives up sooner and stops the run; see RunInfo.router_up_file).
ROUTER_WAIT_S = 600.0


def runs_root(explicit: str | Path | None, env: Mapping[str, str]) -> Path:
    """The directory holding one user's run directories, whatever the current directory.

    In order: ``explicit`` (``--runs-dir``), ``$CPF_RUNS_DIR``, ``$XDG_STATE_HOME/cpf/runs``
    (an absolute XDG_STATE_HOME only, as the XDG base directory specification says), and
    ``~/.local/state/cpf/runs``.  ``env`` is the environment to read (``os.environ``).
    """
    if explicit is not None:
        return Path(explicit).expanduser().resolve()
    if env.get(RUNS_DIR_ENV):
        return Path(env[RUNS_DIR_ENV]).expanduser().resolve()
    state = env.get("XDG_STATE_HOME", "")
    if state and Path(state).is_absolute():
        return Path(state) / "cpf" / "runs"
    home = env.get("HOME") or str(Path.home())
    return Path(home) / ".local" / "state" / "cpf" / "runs"


class Mode(enum.Enum):
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


_FLEET_RE = re.compile(r"^[a-z0-9_-]+$")
_PROGRAM_RE = re.compile(r"^(shim|router|logger|vehicle-[1-9][0-9]*)$")


@dataclass(frozen=True)
class RunInfo:
    """What every process of one run needs to know.

    Attributes:
        run_id: unique name of the run.
        fleet: key-space fleet name F of this run (unique per run).
        scenario_path: absolute path of the scenario TOML.
        mode: lockstep (shim grants time) or realtime (wall clock x speed).
        speed: realtime pacing factor (sim seconds per wall second).
        forever: run until stopped (``cpf up``) instead of until the scenario's end.
        router_port: TCP port of the shim's router on 127.0.0.1.
        out: absolute path of the MCAP file the logger writes.
        run_dir: absolute path of this directory.
        foxglove: the logger adds the channels derived for Foxglove (:mod:`cpf.foxglove`)
            to the trace (``cpf run --no-foxglove``: false).
        direct: realtime, Zenoh itself carries the chi of the direct edges to their
            receivers (docs/protocol.md, "Direct edges"); false (``cpf run --via-shim``):
            the shim forwards every delivery.
    """

    run_id: str
    fleet: str
    scenario_path: str
    mode: Mode
    speed: float
    forever: bool
    router_port: int
    out: str
    run_dir: str
    v: int = 1
    foxglove: bool = True
    direct: bool = True

    def __post_init__(self) -> None:
        if not _FLEET_RE.match(self.fleet):
            raise RunDirError(f"run.json: fleet {self.fleet!r} must match [a-z0-9_-]+")
        if not (0 < self.speed < MAX_SPEED):
            raise RunDirError(f"run.json: speed {self.speed!r} must lie in (0, {MAX_SPEED:g})")
        if not 0 < self.router_port < 65536:
            raise RunDirError(f"run.json: router_port {self.router_port!r} out of range")

    @property
    def router_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.router_port}"

    @property
    def path(self) -> Path:
        return Path(self.run_dir)

    @property
    def credentials_file(self) -> Path:
        return self.path / "credentials.txt"

    @property
    def secrets_dir(self) -> Path:
        return self.path / "secrets"

    @property
    def logs_dir(self) -> Path:
        return self.path / "logs"

    @property
    def router_up_file(self) -> Path:
        """``RUN/router-up``: written by the launcher once the run's router listens (the
        shim came alive; on a host without the shim, its router).  A program started
        before it exists waits for the router (it was started together with the design,
        see cpf.deploy.launcher); one started after it, a restart, connects at once or
        fails: a router that went away does not come back."""
        return self.path / "router-up"

    @property
    def router_was_up(self) -> bool:
        """Whether the run's router has listened already (see :attr:`router_up_file`)."""
        return self.router_up_file.exists()

    @property
    def state_root(self) -> Path:
        """``RUN/state``: holds one private directory per program."""
        return self.path / STATE_DIR

    def private_dir(self, program: str) -> Path:
        """``RUN/state/<program>/``: the private writable directory (mode 0700, owned by
        the program's user) of the program ``shim``, ``logger`` or ``vehicle-<i>``."""
        if not _PROGRAM_RE.match(program):
            raise RunDirError(f"no private directory for program {program!r}")
        return self.state_root / program

    def state_dir(self, vid: int) -> Path:
        """``RUN/state/vehicle-<vid>/``: vehicle ``vid``'s private writable directory (its
        checkpoints); mode 0700, owned by the vehicle's user; created by the launcher."""
        return self.private_dir(f"vehicle-{int(vid)}")

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["mode"] = self.mode.value
        d["router_endpoint"] = self.router_endpoint
        d["credentials_file"] = str(self.credentials_file)
        d["secrets_dir"] = str(self.secrets_dir)
        return d

    def save(self) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        write_shared(self.path / RUN_FILE, json.dumps(self.to_json(), indent=2, sort_keys=True))

    @classmethod
    def load(cls, run_dir: str | Path) -> RunInfo:
        p = Path(run_dir) / RUN_FILE
        try:
            raw = json.loads(p.read_text())
        except OSError as exc:
            raise RunDirError(f"{p}: cannot read: {exc.strerror}") from None
        except ValueError as exc:
            raise RunDirError(f"{p}: not JSON: {exc}") from None
        try:
            return cls(
                run_id=str(raw["run_id"]),
                fleet=str(raw["fleet"]),
                scenario_path=str(raw["scenario_path"]),
                mode=Mode(raw["mode"]),
                speed=float(raw["speed"]),
                forever=bool(raw["forever"]),
                router_port=int(raw["router_port"]),
                out=str(raw["out"]),
                run_dir=str(raw["run_dir"]),
                foxglove=_flag(raw.get("foxglove", True), "foxglove"),
                direct=_flag(raw.get("direct", True), "direct"),
            )
        except KeyError as exc:
            raise RunDirError(f"{p}: missing field {exc.args[0]!r}") from None
        except ValueError as exc:
            raise RunDirError(f"{p}: {exc}") from None


def _flag(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, found {value!r}")
    return value


def write_shared(path: Path, data: str | bytes) -> None:
    """Write ``path`` atomically (``<name>.tmp``, then rename), mode 0644 whatever the
    umask: a file of the run every process reads (text, or bytes as they are)."""
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, SHARED_MODE)
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), SHARED_MODE)
        f.write(data.encode() if isinstance(data, str) else data)
    tmp.replace(path)


def write_credentials(info: RunInfo, users: Iterable[str], *,
                      owners: Mapping[str, Owner] | None = None,
                      router_owner: Owner | None = None) -> dict[str, str]:
    """Generate a random password per user; write secrets/ and the router dictionary.

    Without ``owners`` everything belongs to the caller and ``secrets/`` is 0700.  With
    ``owners`` (Zenoh user -> (uid, gid), one per user; the launcher running as root)
    ``secrets/`` is 0711, so a process can open its own secret by name but list none,
    each ``secrets/<user>`` is 0600 owned by ``owners[user]``, and ``credentials.txt``
    (0600) is owned by ``router_owner`` (the shim's user, whose router reads it).
    """
    from cpf.network.zenoh_config import generate_credentials, write_credentials_file

    users = list(users)
    if owners is not None and set(users) - set(owners):
        raise RunDirError(f"no owner for the secrets of {sorted(set(users) - set(owners))}")
    creds = generate_credentials(users)
    info.secrets_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(info.secrets_dir, 0o700 if owners is None else 0o711)
    for user, pw in creds.items():
        _write_private(info.secrets_dir / user, pw, None if owners is None else owners[user])
    write_credentials_file(creds, info.credentials_file)
    if router_owner is not None:
        os.chown(info.credentials_file, *router_owner, follow_symlinks=False)
    return creds


def _write_private(path: Path, text: str, owner: Owner | None = None) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600)
        if owner is not None:
            os.fchown(f.fileno(), *owner)
        f.write(text)


def make_private_dirs(info: RunInfo, owners: Mapping[str, Owner | None]) -> None:
    """Create ``RUN/state/`` (0755) and ``RUN/state/<program>/`` (0700) for every program
    of ``owners`` (program -> (uid, gid), or None: the caller's)."""
    info.state_root.mkdir(exist_ok=True)
    os.chmod(info.state_root, 0o755)
    for program, owner in owners.items():
        d = info.private_dir(program)
        d.mkdir(mode=0o700)
        os.chmod(d, 0o700)
        if owner is not None:
            os.chown(d, *owner, follow_symlinks=False)


def read_secret(info: RunInfo, user: str) -> str:
    p = info.secrets_dir / user
    try:
        return p.read_text().strip()
    except OSError as exc:
        raise RunDirError(f"{p}: cannot read password: {exc.strerror}") from None


def write_processes(info: RunInfo, processes: Iterable[Mapping[str, Any]]) -> None:
    write_shared(info.path / PROCESSES_FILE, json.dumps(list(processes), indent=2,
                                                        sort_keys=True))


def read_processes(info: RunInfo) -> list[dict[str, Any]]:
    p = info.path / PROCESSES_FILE
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return []
    return data if isinstance(data, list) else []


DESIGN_FILE = "gains.json"


#: ``RUN/design.pending``: the launcher is designing the gains; a shim started meanwhile
#: (it imports its code during the design) waits for DESIGN_FILE (:func:`await_design`).
#: It holds the launcher's pid; ``failed`` once the design failed; removed once the
#: design is written (after DESIGN_FILE) and when the launcher ends.
DESIGN_PENDING = "design.pending"
_DESIGN_FAILED = "failed"

_IN_CLOSE_WRITE, _IN_MOVED_TO, _IN_DELETE = 0x008, 0x080, 0x200


def design_wait_supported() -> bool:
    """Whether a process can wait for the design on events (Linux inotify)."""
    return sys.platform.startswith("linux")


def mark_design_pending(info: RunInfo) -> None:
    """Say the design is under way (:data:`DESIGN_PENDING`), before the shim starts."""
    write_shared(info.path / DESIGN_PENDING, f"{os.getpid()}\n")


def fail_design_pending(info: RunInfo) -> None:
    """The design failed: a waiting shim fails at once (it would otherwise design)."""
    write_shared(info.path / DESIGN_PENDING, f"{_DESIGN_FAILED}\n")


def clear_design_pending(info: RunInfo) -> None:
    """The design is written (or the launcher ends): nothing is pending any more."""
    with contextlib.suppress(FileNotFoundError):
        (info.path / DESIGN_PENDING).unlink()


def _pending_state(path: Path) -> str | None:
    """Why the design is still pending: None while it runs; else what ended it."""
    try:
        text = path.read_text(errors="replace").strip()
    except FileNotFoundError:
        return "the launcher ended the gain design without writing it"
    except OSError as exc:
        return f"cannot read {path.name}: {exc.strerror}"
    if text == _DESIGN_FAILED:
        return "the launcher's gain design failed (see its report)"
    if text.isdigit() and len(text) <= 10:
        try:
            os.kill(int(text), 0)
        except ProcessLookupError:
            return f"the launcher (pid {text}) is gone and left no design"
        except PermissionError:  # alive, another user's
            pass
    return None


def _inotify(directory: Path) -> int | None:
    """An inotify fd watching ``directory`` for files written or renamed into it; None
    where inotify is unavailable (no Linux, or the user's instances used up)."""
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)  # the process's own symbols: libc's
        fd = int(libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC))
    except (OSError, AttributeError):
        return None
    if fd < 0:
        return None
    if libc.inotify_add_watch(fd, os.fsencode(directory),
                              _IN_CLOSE_WRITE | _IN_MOVED_TO | _IN_DELETE) < 0:
        os.close(fd)
        return None
    return fd


def await_design(info: RunInfo, stopped: Callable[[], bool], timeout_s: float,
                 poll_s: float = 0.1) -> bool:
    """Wait until the launcher's design is written, woken by inotify's events for the
    run directory.  True once DESIGN_FILE exists; False at once when none is pending
    (the shim then loads or makes it as before), and when ``stopped()`` (looked at
    every ``poll_s``: a SIGTERM while waiting; the caller looks too).  RunDirError when
    the design failed, the launcher went away without one, or after ``timeout_s``.
    Where inotify is unavailable the files are looked at every ``poll_s``."""
    import select
    import time

    pending, design = info.path / DESIGN_PENDING, info.path / DESIGN_FILE
    if not pending.exists():
        return False
    fd = _inotify(info.path)  # the watch first, then the look: no rename is missed
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if design.exists():
                return True
            why = _pending_state(pending)
            if why is not None:
                if design.exists():  # written, then the marker removed, between looks
                    return True
                raise RunDirError(f"no {DESIGN_FILE}: {why}")
            left = deadline - time.monotonic()
            if left <= 0:
                raise RunDirError(f"no {DESIGN_FILE} within {timeout_s:g} s of the start")
            if stopped():
                return False
            wait = min(left, poll_s)
            if fd is None:
                time.sleep(wait)  # no inotify here: a bounded look every poll_s
            elif select.select([fd], [], [], wait)[0]:
                with contextlib.suppress(BlockingIOError):
                    os.read(fd, 65536)  # the events only wake us: the files are looked at
    finally:
        if fd is not None:
            os.close(fd)


def write_run_design(info: RunInfo, design: Mapping[str, Any]) -> None:
    """The shim's gain design (gains + scheduled topology versions), shared with the run."""
    write_shared(info.path / DESIGN_FILE, json.dumps(design, sort_keys=True))


def load_run_fleet(info: RunInfo) -> Any:
    """The run's :class:`cpf.fleet.Fleet`, from its frozen scenario and, when the shim has
    written it, its shared design (so no process but the shim runs the SOCP)."""
    from cpf.fleet import build_fleet, build_fleet_from_design
    from cpf.scenario import load_scenario

    scn = load_scenario(info.scenario_path)
    p = info.path / DESIGN_FILE
    if not p.exists():
        return build_fleet(scn)
    try:
        design = json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise RunDirError(f"{p}: cannot read the shared design: {exc}") from None
    if not isinstance(design, dict):
        raise RunDirError(f"{p}: the shared design is not a JSON object")
    return build_fleet_from_design(scn, design)


#: ``RUN/setup/vehicle-<id>.pkl``: each vehicle's :class:`VehicleSetup`, written by the
#: launcher once the gains are designed, so that a vehicle process starts without loading
#: the scenario, designing anything or importing numpy.
SETUP_DIR = "setup"
#: Version of the setup files' contents.
SETUP_VERSION = 1


@dataclass(frozen=True)
class VehicleSetup:
    """What one vehicle process needs to start: its agent configuration and the end of
    the run on the simulated clock (s); in realtime, the bounds it checks what its direct
    edges bring against (the shim's, restricted to those senders; None: no direct edge).
    """

    config: Any  # cpf.agent.AgentConfig (not imported here: this module stays light)
    t_end: float
    direct: Any = None  # cpf.network.ingress.Bounds | None


class _SetupUnpickler(pickle.Unpickler):
    """Loads only the project's own classes (and functools.partial): a setup file is
    written by the launcher, but nothing else should ever be instantiated from it."""

    def find_class(self, module: str, name: str) -> Any:
        if module == "cpf" or module.startswith("cpf.") or (module, name) == (
                "functools", "partial"):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"{module}.{name} is not allowed in a setup file")


def setup_path(info: RunInfo, vid: int) -> Path:
    return info.path / SETUP_DIR / f"vehicle-{int(vid)}.pkl"


def write_vehicle_setups(info: RunInfo, configs: Mapping[int, Any], duration: float, *,
                         direct: Mapping[int, Any] | None = None) -> None:
    """Write every vehicle's setup (mode 0644: the configuration is no secret); the run
    ends ``duration`` s after each configuration's t0.  ``direct``: vehicle -> the bounds
    of its direct edges (:func:`cpf.network.ingress.direct_bounds`)."""
    d = info.path / SETUP_DIR
    d.mkdir(exist_ok=True)
    os.chmod(d, 0o755)
    for vid, cfg in configs.items():
        data = pickle.dumps({"v": SETUP_VERSION, "vid": int(vid),
                             "setup": VehicleSetup(
                                 config=cfg, t_end=cfg.t0 + float(duration),
                                 direct=None if direct is None else direct.get(vid))},
                            protocol=pickle.HIGHEST_PROTOCOL)
        write_shared(setup_path(info, vid), data)


def load_vehicle_setup(info: RunInfo, vid: int) -> VehicleSetup | None:
    """Vehicle ``vid``'s setup, or None when the launcher wrote none (a vehicle started
    by hand on a run directory of an older version)."""
    path = setup_path(info, vid)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise RunDirError(f"{path}: cannot read the vehicle's setup: {exc.strerror}") from None
    try:
        obj = _SetupUnpickler(io.BytesIO(raw)).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, ValueError,
            TypeError, IndexError, KeyError) as exc:
        raise RunDirError(f"{path}: damaged setup file: {exc}") from None
    if (not isinstance(obj, dict) or obj.get("v") != SETUP_VERSION or obj.get("vid") != vid
            or not isinstance(obj.get("setup"), VehicleSetup)):
        raise RunDirError(f"{path}: not a setup of vehicle {vid}")
    setup: VehicleSetup = obj["setup"]
    if getattr(setup.config, "vehicle_id", None) != vid:
        raise RunDirError(f"{path}: not a setup of vehicle {vid}")
    return setup


#: Environment variable: a directory where every fleet process (shim, logger, vehicle)
#: writes a cProfile of its whole run, ``<program>-<pid>.prof`` (for benchmarks).
PROFILE_ENV = "CPF_PROFILE_DIR"


def run_profiled(main: Callable[[], int], program: str) -> int:
    """``main()``, under cProfile when :data:`PROFILE_ENV` names a directory."""
    where = os.environ.get(PROFILE_ENV)
    if not where:
        return main()
    import cProfile

    prof = cProfile.Profile()
    try:
        return prof.runcall(main)
    finally:
        with contextlib.suppress(OSError):
            prof.dump_stats(os.path.join(where, f"{program}-{os.getpid()}.prof"))


def exit_process(code: int) -> NoReturn:
    """End a fleet process (shim, logger, vehicle) once its session is closed and its
    outputs flushed: ``os._exit`` skips the interpreter's teardown of numpy, scipy and
    the Zenoh runtime, which on a loaded machine made a stopped process overrun
    supervisord's 2 s stop window."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`cpf run ... | head`): nothing to do
            pass
    os._exit(code)
