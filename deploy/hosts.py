"""The hosts file: which machine runs which process of a fleet, and how their routers meet.

A hosts file is TOML (see ``deploy/lab/three-hosts.toml`` and ``docs/hosts.md``)::

    shim = "h1"            # the host of the shim (its session is that host's router)
    logger = "h1"          # the host of the logger (default: the shim's host)
    port = 7447            # TCP port of the router links on each host's address
    local_port = 7448      # TCP port on 127.0.0.1 where each host's local clients connect

    [lab]                  # only for `cpf lab up/down` (network namespaces on one machine)
    name = "cpf3"          # prefix of the namespaces (cpf3-h1), bridge (cpf3-br), links
    prefix_len = 24        # the hosts' addresses form one subnet of this length

    [[host]]
    name = "h1"
    address = "10.77.3.1"  # the address this host's router is reached at
    [[host]]
    name = "h2"
    address = "10.77.3.2"
    vehicles = "spread"    # or a list of vehicle ids: [1, 2]

Placement: vehicles named explicitly run where they are named; every other vehicle of the
scenario is dealt round-robin (in increasing id order) over the hosts whose ``vehicles``
is ``"spread"``; a vehicle that lands nowhere is an error.  Errors are
:class:`cpf.errors.ScenarioError` naming the field (``host[1].vehicles``).
"""

from __future__ import annotations

import ipaddress
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cpf import tomlcheck as tc
from cpf.errors import ScenarioError

#: Default TCP port of the router links (Zenoh's own default port).
DEFAULT_PORT = 7447
#: Default TCP port of each host's router on 127.0.0.1 (its local clients).
DEFAULT_LOCAL_PORT = 7448
#: Longest network interface name Linux accepts (IFNAMSIZ - 1).
IFNAME_MAX = 15

_HOST_RE = re.compile(r"^[a-z][a-z0-9]{0,7}$")
_LAB_RE = re.compile(r"^[a-z][a-z0-9]{0,5}$")
_TOP = {"shim", "logger", "port", "local_port", "lab", "host"}
_HOST_KEYS = {"name", "address", "vehicles"}
_LAB_KEYS = {"name", "prefix_len"}


@dataclass(frozen=True)
class Host:
    """One host: its name, the IPv4 address its router is reached at, its vehicles.

    ``vehicles``: the ids named explicitly; ``spread``: it also takes a share of the
    vehicles named nowhere.
    """

    name: str
    address: str
    vehicles: tuple[int, ...]
    spread: bool


@dataclass(frozen=True)
class Lab:
    """The network namespaces standing in for the hosts on one machine (``cpf lab``)."""

    name: str
    prefix_len: int

    def namespace(self, host: str) -> str:
        return f"{self.name}-{host}"

    @property
    def bridge(self) -> str:
        return f"{self.name}-br"

    def veth(self, host: str) -> str:
        """The bridge's end of the host's veth pair (the other end is ``eth0`` inside)."""
        return f"{self.name}-{host}"

    def veth_peer(self, host: str) -> str:
        """The namespace's end before it is moved into the namespace and renamed."""
        return f"{self.name}-{host}p"


@dataclass(frozen=True)
class HostsFile:
    """A validated hosts file."""

    hosts: tuple[Host, ...]
    shim: str
    logger: str
    port: int
    local_port: int
    lab: Lab | None
    source: str

    def host(self, name: str) -> Host:
        for h in self.hosts:
            if h.name == name:
                return h
        raise KeyError(name)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(h.name for h in self.hosts)

    def router_endpoint(self, name: str) -> str:
        """The Zenoh endpoint of host ``name``'s router links."""
        return f"tcp/{self.host(name).address}:{self.port}"

    def placement(self, vehicle_ids: Sequence[int]) -> dict[str, tuple[int, ...]]:
        """Host -> the ids of the vehicles it runs (every host present, maybe empty).

        ScenarioError when a host names a vehicle the scenario does not have, or a
        vehicle is named nowhere and no host spreads.
        """
        ids = sorted(int(i) for i in vehicle_ids)
        known = set(ids)
        out: dict[str, list[int]] = {h.name: [] for h in self.hosts}
        placed: set[int] = set()
        for n, h in enumerate(self.hosts):
            for v in h.vehicles:
                if v not in known:
                    raise ScenarioError(f"host[{n}].vehicles",
                                        f"vehicle {v} is not in the scenario (ids {ids})")
                out[h.name].append(v)
                placed.add(v)
        spreaders = [h.name for h in self.hosts if h.spread]
        rest = [i for i in ids if i not in placed]
        if rest and not spreaders:
            raise ScenarioError("host", f"vehicles {rest} run on no host (name them in a "
                                        "host's vehicles, or give a host vehicles = \"spread\")")
        for k, v in enumerate(rest):
            out[spreaders[k % len(spreaders)]].append(v)
        return {h: tuple(sorted(v)) for h, v in out.items()}

    def program_hosts(self, vehicle_ids: Sequence[int]) -> dict[str, str]:
        """supervisord program name -> the host it runs on."""
        out = {"shim": self.shim, "logger": self.logger}
        for h, ids in self.placement(vehicle_ids).items():
            for v in ids:
                out[f"vehicle-{v}"] = h
        return out


def load_hosts(path: str | Path) -> HostsFile:
    """Read and validate a hosts file (ScenarioError naming the field; ``hosts`` for an
    unreadable file or bad TOML)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ScenarioError("hosts", f"{p}: cannot read: {exc.strerror}") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError("hosts", f"{p}: not TOML: {exc}") from None
    return parse_hosts(raw, source=str(p))


def _unknown(d: Mapping[str, Any], allowed: set[str], where: str) -> None:
    for k in d:
        if k not in allowed:
            raise ScenarioError(f"{where}{'.' if where else ''}{k}",
                                f"unknown field (expected one of {', '.join(sorted(allowed))})")


def _name(value: object, where: str, pattern: re.Pattern[str], what: str) -> str:
    if not isinstance(value, str) or not pattern.match(value):
        raise ScenarioError(where, f"expected {what}, found {tc.found(value)}")
    return value


def _address(value: object, where: str) -> str:
    if not isinstance(value, str):
        raise ScenarioError(where, f"expected an IPv4 address string, found {tc.found(value)}")
    try:
        addr = ipaddress.IPv4Address(value)
    except ValueError:
        raise ScenarioError(where, f"expected an IPv4 address, found {tc.show(value)}") from None
    if addr.is_loopback or addr.is_unspecified or addr.is_multicast:
        raise ScenarioError(where, f"{value} is not a host address (loopback, unspecified or "
                                   "multicast)")
    return str(addr)


def _vehicles(value: object, where: str) -> tuple[tuple[int, ...], bool]:
    if value == "spread":
        return (), True
    if not isinstance(value, list):
        raise ScenarioError(where, f"expected \"spread\" or an array of vehicle ids, found "
                                   f"{tc.found(value)}")
    ids = tuple(tc.integer(v, f"{where}[{k}]", minimum=1) for k, v in enumerate(value))
    if len(set(ids)) != len(ids):
        raise ScenarioError(where, f"duplicate vehicle ids in {list(ids)}")
    return ids, False


def parse_hosts(raw: Mapping[str, Any], *, source: str = "<hosts>") -> HostsFile:
    """Validate the table of a hosts file."""
    _unknown(raw, _TOP, "")
    port = tc.integer(raw.get("port", DEFAULT_PORT), "port", minimum=1, maximum=65535)
    local_port = tc.integer(raw.get("local_port", DEFAULT_LOCAL_PORT), "local_port",
                            minimum=1, maximum=65535)
    items = raw.get("host")
    if not isinstance(items, list) or not items:
        raise ScenarioError("host", f"expected at least one [[host]] table, found "
                                    f"{tc.found(items)}")
    hosts: list[Host] = []
    seen_vehicles: dict[int, str] = {}
    for n, item in enumerate(items):
        where = f"host[{n}]"
        t = tc.table(item, where)
        _unknown(t, _HOST_KEYS, where)
        if "name" not in t or "address" not in t:
            missing = "name" if "name" not in t else "address"
            raise ScenarioError(f"{where}.{missing}", "missing")
        name = _name(t["name"], f"{where}.name", _HOST_RE,
                     "a host name of 1-8 lower-case letters and digits, starting with a letter")
        address = _address(t["address"], f"{where}.address")
        vids, spread = _vehicles(t.get("vehicles", []), f"{where}.vehicles")
        for v in vids:
            if v in seen_vehicles:
                raise ScenarioError(f"{where}.vehicles",
                                    f"vehicle {v} is already placed on {seen_vehicles[v]}")
            seen_vehicles[v] = name
        if any(h.name == name for h in hosts):
            raise ScenarioError(f"{where}.name", f"duplicate host {name!r}")
        if any(h.address == address for h in hosts):
            raise ScenarioError(f"{where}.address", f"duplicate address {address}")
        hosts.append(Host(name, address, vids, spread))
    names = [h.name for h in hosts]
    if "shim" not in raw:
        raise ScenarioError("shim", "missing (the name of the host that runs the shim)")
    shim = raw["shim"]
    if shim not in names:
        raise ScenarioError("shim", f"expected one of the hosts {names}, found {tc.found(shim)}")
    logger = raw.get("logger", shim)
    if logger not in names:
        raise ScenarioError("logger", f"expected one of the hosts {names}, found "
                                      f"{tc.found(logger)}")
    lab = None
    if "lab" in raw:
        lt = tc.table(raw["lab"], "lab")
        _unknown(lt, _LAB_KEYS, "lab")
        if "name" not in lt:
            raise ScenarioError("lab.name", "missing")
        lname = _name(lt["name"], "lab.name", _LAB_RE,
                      "a lab name of 1-6 lower-case letters and digits, starting with a letter")
        plen = tc.integer(lt.get("prefix_len", 24), "lab.prefix_len", minimum=8, maximum=30)
        lab = Lab(lname, plen)
        nets = {ipaddress.IPv4Interface(f"{h.address}/{plen}").network for h in hosts}
        if len(nets) != 1:
            raise ScenarioError("lab.prefix_len", f"the hosts' addresses are not in one /{plen} "
                                                  f"subnet ({', '.join(sorted(map(str, nets)))})")
        net = next(iter(nets))
        for n, h in enumerate(hosts):
            a = ipaddress.IPv4Address(h.address)
            if a in (net.network_address, net.broadcast_address):
                raise ScenarioError(f"host[{n}].address",
                                    f"{a} is the network or broadcast address of {net}")
    return HostsFile(tuple(hosts), shim, logger, port, local_port, lab, source)
