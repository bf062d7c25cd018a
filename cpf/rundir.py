"""The run directory shared by the launcher and every fleet process.

Layout (see also ARCHITECTURE.md, "Fleet runs"):

* ``run.json``        -- :class:`RunInfo`, written by the launcher before anything starts
* ``secrets/<user>``  -- one Zenoh password per user (mode 0600)
* ``credentials.txt`` -- the router's usrpwd dictionary (``user:password`` lines, mode 0600)
* ``processes.json``  -- the process list (role, id, pid, host), once all are running
* ``logs/``           -- per-process logs; ``result.json`` -- the launcher's verdict
"""

from __future__ import annotations

import enum
import json
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from cpf.errors import CpfError

RUN_FILE = "run.json"
PROCESSES_FILE = "processes.json"
RESULT_FILE = "result.json"
#: Upper bound of the realtime pacing factor (sim seconds per wall second).
MAX_SPEED = 1e6


class RunDirError(CpfError):
    """The run directory is missing or malformed."""


class Mode(enum.Enum):
    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


_FLEET_RE = re.compile(r"^[a-z0-9_-]+$")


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

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["mode"] = self.mode.value
        d["router_endpoint"] = self.router_endpoint
        d["credentials_file"] = str(self.credentials_file)
        d["secrets_dir"] = str(self.secrets_dir)
        return d

    def save(self) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        tmp = self.path / (RUN_FILE + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=2, sort_keys=True))
        tmp.replace(self.path / RUN_FILE)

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
            )
        except KeyError as exc:
            raise RunDirError(f"{p}: missing field {exc.args[0]!r}") from None
        except ValueError as exc:
            raise RunDirError(f"{p}: {exc}") from None


def write_credentials(info: RunInfo, users: Iterable[str]) -> dict[str, str]:
    """Generate a random password per user; write secrets/ and the router dictionary."""
    from cpf.network.zenoh_config import generate_credentials, write_credentials_file

    creds = generate_credentials(users)
    info.secrets_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(info.secrets_dir, 0o700)
    for user, pw in creds.items():
        _write_private(info.secrets_dir / user, pw)
    write_credentials_file(creds, info.credentials_file)
    return creds


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def read_secret(info: RunInfo, user: str) -> str:
    p = info.secrets_dir / user
    try:
        return p.read_text().strip()
    except OSError as exc:
        raise RunDirError(f"{p}: cannot read password: {exc.strerror}") from None


def write_processes(info: RunInfo, processes: Iterable[Mapping[str, Any]]) -> None:
    tmp = info.path / (PROCESSES_FILE + ".tmp")
    tmp.write_text(json.dumps(list(processes), indent=2, sort_keys=True))
    tmp.replace(info.path / PROCESSES_FILE)


def read_processes(info: RunInfo) -> list[dict[str, Any]]:
    p = info.path / PROCESSES_FILE
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return []
    return data if isinstance(data, list) else []


DESIGN_FILE = "gains.json"


def write_run_design(info: RunInfo, design: Mapping[str, Any]) -> None:
    """The shim's gain design (gains + scheduled topology versions), shared with the run."""
    p = info.path / DESIGN_FILE
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(design, sort_keys=True))
    tmp.replace(p)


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
