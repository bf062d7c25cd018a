"""A lab of hosts on one machine: one network namespace per host (``cpf lab up/down``).

For a hosts file with a ``[lab]`` table (name ``L``), :func:`lab_up` creates, as root:

* a bridge ``L-br`` in the machine's own namespace, up, without any address;
* per host ``H``: a namespace ``L-H``, a veth pair ``L-H`` (bridge side, enslaved to the
  bridge) / ``eth0`` (inside the namespace, with the host's address and prefix), and
  ``lo`` up inside (each host's processes reach their router on 127.0.0.1).

The addresses exist only inside the namespaces: nothing is routed to or from the machine
itself.  Everything created is recorded, as it is created, in a state file
(``/run/cpf-lab/L.json``, or ``$CPF_LAB_STATE_DIR``); :func:`lab_down` removes exactly
what that file lists -- first every process still running in the lab's namespaces
(SIGKILL), then the namespaces (their veth ends go with them), the bridge ends and the
bridge -- and then the file.  Nothing else is touched.  A failed ``up`` takes back what it
had created.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cpf.deploy.hosts import HostsFile, Lab
from cpf.errors import CpfError

#: Where the state files of the labs live (one per lab name).
STATE_DIR = Path("/run/cpf-lab")
STATE_ENV = "CPF_LAB_STATE_DIR"
#: Seconds a killed process of a lab namespace may take to disappear.
KILL_WAIT_S = 5.0
#: Seconds one ``ip`` command may take.
IP_TIMEOUT_S = 30.0


class LabError(CpfError):
    """A lab cannot be brought up or down; the message says what and why."""


@dataclass(frozen=True)
class LabState:
    """What ``cpf lab up`` created (in creation order)."""

    name: str
    namespaces: tuple[str, ...]
    links: tuple[str, ...]

    def to_json(self) -> str:
        return json.dumps({"v": 1, "name": self.name, "namespaces": list(self.namespaces),
                           "links": list(self.links)}, indent=2)


def state_dir() -> Path:
    return Path(os.environ.get(STATE_ENV) or STATE_DIR)


def state_file(lab: Lab) -> Path:
    return state_dir() / f"{lab.name}.json"


def require_lab(hosts: HostsFile) -> Lab:
    if hosts.lab is None:
        raise LabError(f"{hosts.source}: no [lab] table (a lab needs lab.name)")
    return hosts.lab


def netns_available() -> str | None:
    """None if network namespaces can be made here; otherwise why not (one line)."""
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (run as root)"
    try:
        r = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True,
                           timeout=IP_TIMEOUT_S, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"ip netns does not run: {exc}"
    if r.returncode != 0:
        return f"ip netns list failed: {r.stderr.strip()}"
    return None


def _ip(*args: str, ns: str | None = None) -> None:
    argv = ["ip", *(("-n", ns) if ns else ()), *args]
    try:
        r = subprocess.run(argv, capture_output=True, text=True, timeout=IP_TIMEOUT_S,
                           check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise LabError(f"{' '.join(argv)}: {exc}") from None
    if r.returncode != 0:
        raise LabError(f"{' '.join(argv)}: {r.stderr.strip() or f'exit {r.returncode}'}")


def _exists_ns(ns: str) -> bool:
    return Path("/run/netns", ns).exists()


def _exists_link(name: str) -> bool:
    return Path("/sys/class/net", name).exists()


def read_state(lab: Lab) -> LabState | None:
    """The state of an up lab, or None when it is not up."""
    p = state_file(lab)
    try:
        raw = json.loads(p.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise LabError(f"{p}: unreadable lab state ({exc}); remove it by hand") from None
    try:
        return LabState(str(raw["name"]), tuple(map(str, raw["namespaces"])),
                        tuple(map(str, raw["links"])))
    except (KeyError, TypeError) as exc:
        raise LabError(f"{p}: malformed lab state ({exc!r})") from None


def _save(lab: Lab, st: LabState) -> None:
    p = state_file(lab)
    p.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(st.to_json())
    tmp.replace(p)


def lab_up(hosts: HostsFile) -> LabState:
    """Create the lab of ``hosts`` (LabError if it is up already, a name is taken, or an
    ``ip`` command fails; then nothing it made is left)."""
    lab = require_lab(hosts)
    why = netns_available()
    if why is not None:
        raise LabError(f"network namespaces are not available: {why}")
    if read_state(lab) is not None:
        raise LabError(f"lab {lab.name} is up already ({state_file(lab)}); 'cpf lab down' first")
    for h in hosts.hosts:
        if _exists_ns(lab.namespace(h.name)):
            raise LabError(f"network namespace {lab.namespace(h.name)} exists already (not ours)")
        for link in (lab.veth(h.name), lab.veth_peer(h.name)):
            if _exists_link(link):
                raise LabError(f"network interface {link} exists already (not ours)")
    if _exists_link(lab.bridge):
        raise LabError(f"network interface {lab.bridge} exists already (not ours)")
    st = LabState(lab.name, (), ())
    _save(lab, st)
    try:
        _ip("link", "add", lab.bridge, "type", "bridge")
        st = LabState(lab.name, st.namespaces, (*st.links, lab.bridge))
        _save(lab, st)
        _ip("link", "set", lab.bridge, "up")
        for h in hosts.hosts:
            ns, veth, peer = lab.namespace(h.name), lab.veth(h.name), lab.veth_peer(h.name)
            _ip("netns", "add", ns)
            st = LabState(lab.name, (*st.namespaces, ns), st.links)
            _save(lab, st)
            _ip("link", "add", veth, "type", "veth", "peer", "name", peer)
            st = LabState(lab.name, st.namespaces, (*st.links, veth))
            _save(lab, st)
            _ip("link", "set", peer, "netns", ns)
            _ip("link", "set", peer, "name", "eth0", ns=ns)
            _ip("addr", "add", f"{h.address}/{lab.prefix_len}", "dev", "eth0", ns=ns)
            _ip("link", "set", "eth0", "up", ns=ns)
            _ip("link", "set", "lo", "up", ns=ns)
            _ip("link", "set", veth, "master", lab.bridge)
            _ip("link", "set", veth, "up")
    except LabError:
        with contextlib.suppress(LabError):
            lab_down(hosts)
        raise
    return st


def namespace_pids(ns: str) -> list[int]:
    """The processes running in network namespace ``ns``."""
    r = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True,
                       timeout=IP_TIMEOUT_S, check=False)
    if r.returncode != 0:
        return []
    return [int(x) for x in r.stdout.split() if x.isdigit()]


def _kill_all(namespaces: Sequence[str]) -> list[int]:
    """SIGKILL every process in ``namespaces`` and wait (KILL_WAIT_S) until they are gone."""
    import psutil

    procs: list[psutil.Process] = []
    for ns in namespaces:
        if not _exists_ns(ns):
            continue
        for pid in namespace_pids(ns):
            with contextlib.suppress(psutil.Error):
                proc = psutil.Process(pid)
                proc.kill()
                procs.append(proc)
    def dead(p: psutil.Process) -> bool:  # a zombie is dead: its parent reaps it
        try:
            return p.status() == psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return True

    deadline = time.monotonic() + KILL_WAIT_S
    alive = procs
    while alive and time.monotonic() < deadline:
        _gone, alive = psutil.wait_procs(alive, timeout=0.1)
        alive = [p for p in alive if not dead(p)]
    if alive:
        raise LabError(f"processes {[p.pid for p in alive]} of the lab survived SIGKILL")
    return [p.pid for p in procs]


def lab_down(hosts: HostsFile) -> list[str]:
    """Remove what ``lab_up`` created for ``hosts``'s lab; one line per thing removed
    (LabError if the lab is not up, or something could not be removed)."""
    lab = require_lab(hosts)
    st = read_state(lab)
    if st is None:
        raise LabError(f"lab {lab.name} is not up (no {state_file(lab)})")
    done: list[str] = []
    for pid in _kill_all(st.namespaces):
        done.append(f"killed process {pid}")
    errors: list[str] = []
    for ns in reversed(st.namespaces):
        if _exists_ns(ns):
            try:
                _ip("netns", "del", ns)
                done.append(f"namespace {ns}")
            except LabError as exc:
                errors.append(str(exc))
    for link in reversed(st.links):
        if _exists_link(link):
            try:
                _ip("link", "del", link)
                done.append(f"link {link}")
            except LabError as exc:
                if _exists_link(link):  # else its namespace's end took it meanwhile
                    errors.append(str(exc))
    if errors:
        raise LabError("; ".join(errors))
    state_file(lab).unlink(missing_ok=True)
    return done


def lab_namespace(hosts: HostsFile, host: str) -> str:
    """The namespace of ``host`` in the up lab of ``hosts`` (LabError if it is not up)."""
    lab = require_lab(hosts)
    st = read_state(lab)
    ns = lab.namespace(host)
    if st is None or ns not in st.namespaces or not _exists_ns(ns):
        raise LabError(f"lab {lab.name} is not up: run 'cpf lab up {hosts.source}' first")
    return ns
