"""Per-host bundles of a fleet run across several hosts (``cpf deploy render``, ``cpf host``).

:func:`render_bundles` writes, for a scenario and a hosts file (:mod:`cpf.deploy.hosts`),
one folder per host, ``DIR/<host>/``, which is that host's run directory
(:mod:`cpf.rundir`) plus ``host.json``:

* ``run.json``, ``scenario.toml``, ``gains.json`` (the gain design, made once here),
  ``setup/vehicle-<i>.pkl`` of the host's own vehicles only;
* ``secrets/<user>`` of the processes that run on the host only (and ``operator`` on the
  shim's host, where the run is driven from); ``credentials.txt``, the dictionary its
  router checks: its local users and, on the shim's host, the link users
  ``router-<host>`` of the other hosts' routers;
* ``router.json5``: its router's Zenoh configuration (:func:`host_router_config_dict`):
  on the shim's host the shim's own session (listening on 127.0.0.1 and on the host's
  address), elsewhere the plain router (``python -m cpf.deploy.router``, listening on
  127.0.0.1 only, connecting to the shim's router with its link password);
* ``supervisord.conf``: its programs (``shim``/``logger``/``vehicle-<i>`` as placed, and
  ``router`` on the other hosts).

A folder holds no secret of a process that runs elsewhere.  The one exception by
construction: the shim's router must check the other routers' link passwords, so the
shim's host holds ``router-<host>`` lines (never a vehicle's or the logger's password).

:func:`install` prepares a copied bundle where it now lies (``cpf host``): it rewrites
the absolute paths, and as root creates the programs' system users
(:mod:`cpf.deploy.accounts`) and gives each only its own files, as :func:`prepare` does
for a single-host run.
"""

from __future__ import annotations

import json
import math
import os
import secrets
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from cpf.deploy.hosts import HostsFile
from cpf.deploy.programs import (
    CONF_FILE,
    DEFAULT_TRACE,
    LaunchError,
    Program,
    fleet_programs,
    import_root,
    render_config,
)
from cpf.messages import Role, user_name
from cpf.rundir import (
    Mode,
    Owner,
    RunInfo,
    make_private_dirs,
    write_run_design,
    write_shared,
    write_vehicle_setups,
)

HOST_FILE = "host.json"
#: The router's Zenoh configuration in a bundle (read by the shim or the router program).
ROUTER_FILE = "router.json5"
#: supervisord program of a host's plain router.
ROUTER_PROGRAM = "router"
ROUTER_MODULE = "cpf.deploy.router"
HOST_VERSION = 1


@dataclass(frozen=True)
class HostPart:
    """What one host runs of a multi-host run (from its ``host.json``).

    Attributes:
        host: this host's name.
        coordinator: whether it runs the shim (and drives the run).
        local: the programs it runs (names, start order).
        program_hosts: every program of the run -> its host.
        router_port: port of its router on 127.0.0.1.
    """

    host: str
    coordinator: bool
    local: tuple[str, ...]
    program_hosts: Mapping[str, str]
    router_port: int

    def programs(self, info: RunInfo, vehicle_ids: Sequence[int]) -> tuple[Program, ...]:
        """The local programs: the run's own ones placed here, plus ``router`` first on a
        host without the shim."""
        progs = [p for p in fleet_programs(info, vehicle_ids) if p.name in self.local]
        if not self.coordinator:
            progs.insert(0, router_program(info))
        return tuple(progs)

    def remote(self, info: RunInfo, vehicle_ids: Sequence[int]) -> tuple[Program, ...]:
        return tuple(p for p in fleet_programs(info, vehicle_ids) if p.name not in self.local)


def router_program(info: RunInfo) -> Program:
    """A host's plain router: the shim's account runs it (it reads the router's files),
    stopped after the vehicles (the shim's phase of :func:`stop_order`)."""
    return Program(ROUTER_PROGRAM, Role.SHIM, 0, ROUTER_MODULE, ("--run-dir", info.run_dir), 50)


def read_host_part(bundle: str | Path) -> HostPart:
    p = Path(bundle) / HOST_FILE
    try:
        raw = json.loads(p.read_text())
    except OSError as exc:
        raise LaunchError(f"{p}: cannot read ({exc.strerror}): is {bundle} a host bundle "
                          "made by 'cpf deploy render'?") from None
    except ValueError as exc:
        raise LaunchError(f"{p}: not JSON: {exc}") from None
    try:
        if raw["v"] != HOST_VERSION:
            raise LaunchError(f"{p}: version {raw['v']!r}, expected {HOST_VERSION}")
        return HostPart(host=str(raw["host"]), coordinator=bool(raw["coordinator"]),
                        local=tuple(str(x) for x in raw["local"]),
                        program_hosts={str(k): str(v) for k, v in raw["program_hosts"].items()},
                        router_port=int(raw["router_port"]))
    except (KeyError, TypeError, AttributeError) as exc:
        raise LaunchError(f"{p}: malformed host file ({exc!r})") from None


@dataclass(frozen=True)
class Bundles:
    """The rendered bundles: their folder, the run's fleet name, host -> its folder."""

    root: Path
    fleet: str
    hosts: Mapping[str, Path]
    coordinator: str


def draw_zid() -> str:
    """A fresh Zenoh id for the shim's router: 16 hex digits, the first not 0 (zenoh 1.10
    refuses an id with a leading 0)."""
    return format(2**60 + secrets.randbelow(2**64 - 2**60), "x")


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600)
        f.write(text)


def _user_of(program: str) -> str | None:
    """The Zenoh user of a program (None: the shim, whose session is the router)."""
    if program == "shim":
        return None
    if program == "logger":
        return user_name(Role.LOGGER)
    return program  # vehicle-<i> is its own user name


def render_bundles(
    scenario_path: str | Path,
    hosts: HostsFile,
    out_dir: str | Path,
    *,
    out: str | Path | None = None,
    mode: Mode | None = None,
    speed: float = 1.0,
    forever: bool = False,
) -> Bundles:
    """Write one bundle per host of ``hosts`` into ``out_dir`` (which must be empty or
    absent).  ``out``: the trace on the logger's host (default ``<logger bundle>/trace.mcap``).

    Raises ScenarioError (bad scenario or placement) or LaunchError (the folder).
    """
    from cpf.fleet import build_fleet
    from cpf.network.ingress import direct_bounds
    from cpf.network.zenoh_config import (
        fleet_acl,
        generate_credentials,
        host_router_config_dict,
        link_rules,
        link_user,
        uplink_policy,
        write_credentials_file,
    )
    from cpf.scenario import load_scenario

    scn = load_scenario(Path(scenario_path).resolve())
    root = Path(out_dir).resolve()
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise LaunchError(f"{root} already exists and is not empty")
    placement = hosts.placement(scn.vehicle_ids)
    program_hosts = hosts.program_hosts(scn.vehicle_ids)
    fleet_name = f"{scn.fleet}-{secrets.token_hex(3)}"
    run_mode = Mode(scn.time.mode.value) if mode is None else mode
    fleet = build_fleet(scn)
    design = fleet.design_json()
    # realtime direct edges: each receiver may subscribe to these senders' chi
    direct = fleet.direct_sources(float(speed)) if run_mode is Mode.REALTIME else None
    members = [h.name for h in hosts.hosts if h.name != hosts.shim]
    users = [user_name(Role.LOGGER), user_name(Role.OPERATOR)]
    users += [user_name(Role.VEHICLE, i) for i in scn.vehicle_ids]
    users += [link_user(h) for h in members]
    creds = generate_credentials(users)
    shim_zid = draw_zid()
    shim_endpoint = hosts.router_endpoint(hosts.shim)
    root.mkdir(parents=True, exist_ok=True)
    dirs: dict[str, Path] = {}
    for h in hosts.hosts:
        d = root / h.name
        d.mkdir()
        os.chmod(d, 0o755)
        dirs[h.name] = d
        local = [n for n, where in program_hosts.items() if where == h.name]
        local.sort(key=lambda n: (0 if n == "shim" else 1 if n == "logger" else 2,
                                  int(n.split("-")[1]) if n.startswith("vehicle-") else 0))
        trace = Path(out).resolve() if (out is not None and h.name == hosts.logger) \
            else d / DEFAULT_TRACE
        info = RunInfo(run_id=f"{fleet_name}-{h.name}", fleet=fleet_name,
                       scenario_path=str(d / "scenario.toml"), mode=run_mode,
                       speed=float(speed), forever=forever, router_port=hosts.local_port,
                       out=str(trace), run_dir=str(d))
        info.save()
        write_shared(d / "scenario.toml", scn.source_text)
        write_run_design(info, design)
        vids = placement[h.name]
        write_vehicle_setups(info, {v: fleet.configs[v] for v in vids}, scn.time.duration,
                             direct=None if direct is None else direct_bounds(
                                 fleet, float(speed), vids, t_end=math.inf if forever else None))
        local_users = [u for u in (_user_of(n) for n in local) if u is not None]
        if h.name == hosts.shim:
            local_users.append(user_name(Role.OPERATOR))
        info.secrets_dir.mkdir()
        os.chmod(info.secrets_dir, 0o700)
        for u in local_users:
            _write_private(info.secrets_dir / u, creds[u])
        logger_here = h.name == hosts.logger
        acl = list(fleet_acl(fleet_name, vids,
                             logger_user=user_name(Role.LOGGER) if logger_here else None,
                             operator_user=user_name(Role.OPERATOR) if h.name == hosts.shim
                             else None, direct=direct))
        dictionary = {u: creds[u] for u in local_users}
        if h.name == hosts.shim:
            for m in members:
                behind = fleet_acl(fleet_name, placement[m],
                                   logger_user=user_name(Role.LOGGER)
                                   if m == hosts.logger else None, operator_user=None,
                                   direct=direct)
                acl += link_rules(behind, link_user(m))
                dictionary[link_user(m)] = creds[link_user(m)]
            cfg = host_router_config_dict(
                local_port=hosts.local_port, listen=[shim_endpoint],
                credentials_file=info.credentials_file, acl=acl, zid=shim_zid)
        else:
            cfg = host_router_config_dict(
                local_port=hosts.local_port, connect=[shim_endpoint],
                credentials_file=info.credentials_file, acl=acl,
                link_auth=(link_user(h.name), creds[link_user(h.name)]),
                uplink=uplink_policy(fleet_name, shim_zid))
        write_credentials_file(dictionary, info.credentials_file)
        _write_private(d / ROUTER_FILE, json.dumps(cfg, indent=1, sort_keys=True))
        host_json = {"v": HOST_VERSION, "host": h.name, "coordinator": h.name == hosts.shim,
                     "local": local, "program_hosts": program_hosts,
                     "router_port": hosts.local_port, "address": h.address,
                     "shim_endpoint": shim_endpoint}
        write_shared(d / HOST_FILE, json.dumps(host_json, indent=2, sort_keys=True))
        part = read_host_part(d)
        conf = render_config(info, part.programs(info, scn.vehicle_ids), python=sys.executable,
                             pythonpath=str(import_root()))
        (d / CONF_FILE).write_text(conf)
    return Bundles(root, fleet_name, dirs, hosts.shim)


@dataclass(frozen=True)
class Installed:
    """A bundle made ready to run where it lies."""

    info: RunInfo
    part: HostPart
    programs: tuple[Program, ...]
    remote: tuple[Program, ...]


def _relocated(info: RunInfo, bundle: Path) -> RunInfo:
    old = Path(info.run_dir)
    out = Path(info.out)
    if out.parent == old:
        out = bundle / out.name
    return replace(info, run_dir=str(bundle), scenario_path=str(bundle / "scenario.toml"),
                   out=str(out))


def install(bundle: str | Path, *, python: str = sys.executable) -> Installed:
    """Make the bundle ``bundle`` ready to run here (``cpf host``): paths rewritten to
    where it lies, its state directories, its supervisord.conf; as root each program's
    system user and the ownership of its files (LaunchError if something is missing)."""
    from cpf.deploy.accounts import ensure_accounts, hand_over_trace, privileged, require_usable
    from cpf.deploy.launcher import fleet_paths
    from cpf.scenario import load_scenario

    b = Path(bundle).resolve()
    part = read_host_part(b)
    info = _relocated(RunInfo.load(b), b)
    if info.state_root.exists():
        raise LaunchError(f"{b} has run already ({info.state_root} exists): render the bundles "
                          "again for a new run")
    info.save()
    router_file = b / ROUTER_FILE
    try:
        cfg = json.loads(router_file.read_text())
        cfg["transport"]["auth"]["usrpwd"]["dictionary_file"] = str(info.credentials_file)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise LaunchError(f"{router_file}: cannot read the router's configuration ({exc})") \
            from None
    _write_private(router_file, json.dumps(cfg, indent=1, sort_keys=True))
    scn = load_scenario(info.scenario_path)
    programs = part.programs(info, scn.vehicle_ids)
    remote = part.remote(info, scn.vehicle_ids)
    info.logs_dir.mkdir(exist_ok=True)
    users = None
    if privileged():
        accounts = ensure_accounts(programs)
        require_usable(fleet_paths(info, python, run_dir=False))
        os.chown(b, 0, 0, follow_symlinks=False)
        os.chmod(info.logs_dir, 0o700)
        os.chmod(info.secrets_dir, 0o711)
        owners: dict[str, Owner] = dict(accounts.secret_owners(programs))
        for f in info.secrets_dir.iterdir():
            if f.name not in owners:
                raise LaunchError(f"{f}: a secret of no program of this host")
            os.chown(f, *owners[f.name], follow_symlinks=False)
        router_owner = next(a for n, a in accounts.programs.items()
                            if n in ("shim", ROUTER_PROGRAM)).owner
        for f in (info.credentials_file, router_file):
            os.chown(f, *router_owner, follow_symlinks=False)
        make_private_dirs(info, {n: a.owner for n, a in accounts.programs.items()})
        users = accounts.users
        if "logger" in accounts.programs:
            hand_over_trace(Path(info.out), accounts.programs["logger"])
    else:
        make_private_dirs(info, {p.name: None for p in programs})
    conf = render_config(info, programs, python=python, pythonpath=str(import_root()),
                         users=users)
    (b / CONF_FILE).write_text(conf)
    return Installed(info, part, programs, remote)


def bundle_secrets(bundle: str | Path) -> dict[str, str]:
    """Every password a bundle holds: ``secrets/<user>`` and its router's dictionary and
    link credentials (user -> password; for tests and audits)."""
    b = Path(bundle)
    out: dict[str, str] = {}
    sd = b / "secrets"
    if sd.is_dir():
        for f in sd.iterdir():
            out[f.name] = f.read_text().strip()
    cred = b / "credentials.txt"
    if cred.exists():
        for line in cred.read_text().splitlines():
            user, _, pw = line.partition(":")
            out[user.strip()] = pw.strip()
    cfg: dict[str, Any] = json.loads((b / ROUTER_FILE).read_text())
    up = cfg.get("transport", {}).get("auth", {}).get("usrpwd", {})
    if "user" in up:
        out[up["user"]] = up["password"]
    return out
