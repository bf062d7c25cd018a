"""The fleet across several hosts, proven on one machine with network namespaces as hosts
(issue 11).  Marked ``multihost``: they need root and ``ip netns``; where that is missing
they FAIL saying so, unless CPF_NO_NETNS=1 is set (then they are skipped)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, CpfCli, ShortScenario, leftovers

from cpf.commands import Summary, simulate
from cpf.deploy.hosts import HostsFile, load_hosts
from cpf.deploy.lab import lab_down, namespace_pids, netns_available, read_state
from cpf.fleet import build_fleet
from cpf.scenario import load_scenario
from cpf.trace import iter_messages, read_metadata

pytestmark = pytest.mark.multihost
THREE = ROOT / "deploy" / "lab" / "three-hosts.toml"


def _require_netns() -> None:
    why = netns_available()
    if why is None:
        return
    if os.environ.get("CPF_NO_NETNS") == "1":
        pytest.skip(f"CPF_NO_NETNS=1: network namespaces not used ({why})")
    pytest.fail(f"the multihost tests need network namespaces, which are not available here: "
                f"{why} (set CPF_NO_NETNS=1 to skip them explicitly)")


def _exists(kind: str, name: str) -> bool:
    return (Path("/run/netns", name) if kind == "ns" else Path("/sys/class/net", name)).exists()


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[tuple[Path, HostsFile]]:
    """The shipped three-host lab under a name of its own (other labs may run at once);
    afterwards none of its namespaces or links may remain."""
    _require_netns()
    name = f"t{os.getpid() % 0xFFFFF:05x}"
    path = tmp_path / "lab.toml"
    path.write_text(THREE.read_text().replace('name = "cpf3"', f'name = "{name}"'))
    hosts = load_hosts(path)
    yield path, hosts
    assert hosts.lab is not None
    if read_state(hosts.lab) is not None:
        lab_down(hosts)
    names = [hosts.lab.bridge] + [hosts.lab.veth(h) for h in hosts.names]
    assert not [n for n in names if _exists("link", n)]
    assert not [h for h in hosts.names if _exists("ns", hosts.lab.namespace(h))]


def _host_logs(rd: Path, lines: int = 15) -> str:
    """The last lines of every program log of every host of the run in ``rd`` (attached
    to a failure: a fleet run across hosts fails far from where its cause is logged)."""
    out = []
    for log in sorted(rd.glob("*/logs/*.log")):
        tail = log.read_text(errors="replace").splitlines()[-lines:]
        out.append(f"\n--- {log.relative_to(rd)}\n" + "\n".join(tail))
    return "".join(out)


def _by_topic(path: Path, fleet: str) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for m in iter_messages(path):
        parts = m.topic.split("/", 2)
        if parts[1] == fleet:
            out[parts[2]].append(m.data)
    return {k: sorted(v, key=lambda d: json.dumps(d, sort_keys=True)) for k, v in out.items()}


@pytest.mark.timeout(120)
def test_lab_up_and_down_leave_nothing(lab: tuple[Path, HostsFile], cpf: CpfCli) -> None:
    path, hosts = lab
    assert hosts.lab is not None
    up = cpf.run("lab", "up", str(path), timeout=60)
    assert up.returncode == 0, up.stderr
    again = cpf.run("lab", "up", str(path), timeout=60)
    assert again.returncode == 1 and "is up already" in again.stderr
    for h in hosts.hosts:
        ns = hosts.lab.namespace(h.name)
        inside = subprocess.run(["ip", "-n", ns, "-o", "-4", "addr"], capture_output=True,
                                text=True, check=True).stdout
        assert f"{h.address}/24" in inside and "127.0.0.1/8" in inside
    # the addresses exist only inside the namespaces
    outside = subprocess.run(["ip", "-o", "-4", "addr"], capture_output=True, text=True,
                             check=True).stdout
    assert not any(h.address + "/" in outside for h in hosts.hosts)
    # a process left in a namespace is removed with it
    ns1 = hosts.lab.namespace("h1")
    stray = subprocess.Popen(["ip", "netns", "exec", ns1, "sleep", "300"])
    try:
        deadline = time.monotonic() + 10
        while stray.pid not in namespace_pids(ns1):
            assert time.monotonic() < deadline
        down = cpf.run("lab", "down", str(path), timeout=60)
        assert down.returncode == 0, down.stderr
        assert stray.wait(10) == -signal.SIGKILL
    finally:
        if stray.poll() is None:
            stray.kill()
    assert read_state(hosts.lab) is None
    assert cpf.run("lab", "down", str(path), timeout=60).returncode == 1  # not up: refused


@pytest.mark.timeout(300)
@pytest.mark.parametrize("name", ["paper.toml", "paper-acoustic.toml"])
def test_lockstep_across_three_hosts_equals_simulate(lab: tuple[Path, HostsFile], cpf: CpfCli,
                                                     name: str) -> None:
    """issue 11: every topic, every field of the lockstep run across three namespaces equals
    `cpf simulate`; the trace's process list names each process's host."""
    path, hosts = lab
    scenario = ROOT / "scenarios" / name
    out, rd = cpf.cwd / "hosts.mcap", cpf.cwd / "run"
    res = cpf.run("run", str(scenario), "--hosts", str(path), "--out", str(out),
                  "--run-dir", str(rd), timeout=240)
    assert res.returncode == 0, res.stderr + res.stdout
    assert leftovers(cpf.cwd) == []
    assert hosts.lab is not None and read_state(hosts.lab) is None  # it brought it down
    scn = load_scenario(scenario)
    ref = cpf.cwd / "sim.mcap"
    simulate(build_fleet(scn), ref, progress=None, summary=Summary())
    fleet = json.loads((rd / "h1" / "run.json").read_text())["fleet"]
    mine, theirs = _by_topic(out, fleet), _by_topic(ref, scn.fleet)
    assert set(theirs) <= set(mine)
    for rel, msgs in theirs.items():
        assert mine[rel] == msgs, rel  # bit for bit: the same JSON numbers
    meta = read_metadata(out)
    assert meta["cpf.logger"]["rejected_total"] == "0"
    procs = json.loads(meta["cpf.run"]["processes"])
    where = {p["program"]: p["host"] for p in procs}
    assert where == hosts.program_hosts(scn.vehicle_ids)
    assert {where["shim"], where["logger"]} == {"h1"}
    assert {where[f"vehicle-{i}"] for i in scn.vehicle_ids} == {"h2", "h3"}


@pytest.mark.timeout(300)
def test_a_host_whose_router_dies_is_detected_and_its_vehicles_reported_lost(
        lab: tuple[Path, HostsFile], cpf: CpfCli, short_scenario: ShortScenario) -> None:
    """issue 11: killing h3's router mid-run (realtime) is detected within 2 s: its vehicle
    is reported lost with the remaining graph's reachability, in the trace; the run ends
    with the fault reported, and nothing of the lab remains."""
    path, hosts = lab
    scenario = short_scenario(60.0)
    out, rd = cpf.cwd / "hosts.mcap", cpf.cwd / "run"
    run = cpf.start("run", str(scenario), "--hosts", str(path), "--out", str(out),
                    "--run-dir", str(rd), "--mode", "realtime", "--speed", "10")
    run.wait_line(r"^running \(realtime\)", timeout=120)
    run.wait_line(r"t = \d+\.\d s \(", timeout=60)  # the shim's clock is running
    procs = json.loads((rd / "h3" / "processes.json").read_text())
    router = next(p["pid"] for p in procs if p["program"] == "router")
    killed_ns = time.time_ns()
    os.kill(router, signal.SIGKILL)
    rc, _stdout = run.wait(timeout=200)
    assert rc == 1, "".join(run.err)
    assert leftovers(cpf.cwd) == []
    shim_log = (rd / "h1" / "logs" / "shim.log").read_text()
    assert "vehicle 2 left" in shim_log, shim_log
    assert "router failed (terminated by SIGKILL" in "".join(run.err)
    fleet = json.loads((rd / "h1" / "run.json").read_text())["fleet"]
    sts = [m for m in iter_messages(out, [f"cpf/{fleet}/net/status"])]
    gone = [m for m in sts if m.data.get("state") == "vehicle-lost"]
    assert [m.data["vehicle"] for m in gone] == [2]
    assert gone[0].data["lost"] == [2]
    assert "remaining_globally_reachable" in gone[0].data
    # detected within 2 s of the kill (the publish time is the wall clock of this machine)
    lag_ns = gone[0].publish_time_ns - killed_ns
    assert 0 <= lag_ns < 2_000_000_000, lag_ns
    assert hosts.lab is not None and read_state(hosts.lab) is None


# The shim's side of the confinement test: h1's router (the shim's configuration) with a
# token alive/shim/0; it reports the chi samples it gets and, once vehicle 1 is alive,
# writes to the inboxes of vehicle 3 and then of vehicle 1 (FIFO on one route).
_SHIM_SIDE = r"""
import json, sys, threading, zenoh
bundle, fleet = sys.argv[1], sys.argv[2]
k = f"cpf/{fleet}"
got, alive, done = [], threading.Event(), threading.Event()
with zenoh.open(zenoh.Config.from_json5(open(bundle + "/router.json5").read())) as s:
    def on_chi(x):
        got.append([str(x.key_expr), x.payload.to_bytes().decode()])
        if got[-1][1] == "own":
            done.set()
    s.declare_subscriber(f"{k}/vehicle/*/chi", on_chi)
    s.liveliness().declare_subscriber(f"{k}/alive/vehicle/1",
                                      lambda x: alive.set(), history=True)
    tok = s.liveliness().declare_token(f"{k}/alive/shim/0")
    acked = threading.Event()
    s.declare_subscriber(f"{k}/vehicle/1/state", lambda x: acked.set())
    assert alive.wait(60) and done.wait(60), got
    # until vehicle 1 acknowledges its own inbox message (on its own state key); each
    # attempt writes both inboxes, in this order
    for _ in range(60):
        s.put(f"{k}/vehicle/3/inbox", b"secret-of-3")
        s.put(f"{k}/vehicle/1/inbox", b"for-1")
        if acked.wait(0.5):
            break
    print(json.dumps(sorted(set(map(tuple, got)))), flush=True)
    sys.stdin.read()  # until the test has the other side's answer
"""

# h2's side: vehicle 1 (its own password) tries to publish as vehicle 3 and to read vehicle
# 3's inbox through its own host's router; vehicle 3 itself listens to its inbox.
_VEHICLE_SIDE = r"""
import json, sys, threading, zenoh
bundle, fleet = sys.argv[1], sys.argv[2]
k = f"cpf/{fleet}"
def client(user):
    pw = open(f"{bundle}/secrets/{user}").read().strip()
    return zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "client", "connect": {"endpoints": ["tcp/127.0.0.1:7448"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"auth": {"usrpwd": {"user": user, "password": pw}}}})))
spied, mine, legit, shim = [], threading.Event(), [], threading.Event()
got3 = threading.Event()
text = lambda x: x.payload.to_bytes().decode()
def on_3(x):
    legit.append(text(x))
    got3.set()
with client("vehicle-3") as v3:
    # the router link is up once the shim's token shows
    v3.liveliness().declare_subscriber(f"{k}/alive/shim/0", lambda x: shim.set(), history=True)
    assert shim.wait(60)
    v3.declare_subscriber(f"{k}/vehicle/3/inbox", on_3)
    v3tok = v3.liveliness().declare_token(f"{k}/alive/vehicle/3")
    with client("vehicle-1") as v1:
        v1.declare_subscriber(f"{k}/vehicle/3/inbox", lambda x: spied.append(text(x)))
        v1.declare_subscriber(f"{k}/vehicle/1/inbox", lambda x: mine.set())
        tok = v1.liveliness().declare_token(f"{k}/alive/vehicle/1")
        # until the shim answers on its own inbox: a put right after a session opens may
        # leave before the session knows of any subscriber (and is then not sent)
        for _ in range(120):
            v1.put(f"{k}/vehicle/3/chi", b"forged")
            v1.put(f"{k}/vehicle/1/chi", b"own")
            if mine.wait(0.5):
                break
        assert mine.is_set()
        # vehicle 3 listens on another link of this router: no order with vehicle 1's
        got3.wait(30)
        v1.put(f"{k}/vehicle/1/state", b"got it")
        # vehicle 3 is subscribed too: the other's inbox did reach this host's router
        print(json.dumps({"spied": spied, "legit": sorted(set(legit))}), flush=True)
"""


@pytest.mark.timeout(120)
def test_a_vehicle_is_confined_to_its_own_keys_by_its_hosts_router(
        lab: tuple[Path, HostsFile], tmp_path: Path) -> None:
    """issue 11: through its own host's router a vehicle can neither publish as another
    nor read another's inbox (the vehicles of h2 are 1 and 3)."""
    import sys

    from cpf.deploy.bundle import render_bundles
    from cpf.deploy.lab import lab_up

    _path, hosts = lab
    assert hosts.lab is not None
    b = render_bundles(ROOT / "scenarios" / "paper.toml", hosts, tmp_path / "b")
    (tmp_path / "shim_side.py").write_text(_SHIM_SIDE)
    (tmp_path / "vehicle_side.py").write_text(_VEHICLE_SIDE)
    lab_up(hosts)
    lab_ns = {h: hosts.lab.namespace(h) for h in hosts.names}

    def in_ns(host: str, *argv: str, **kw: Any) -> subprocess.Popen[str]:
        ns = lab_ns[host]
        return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, *argv], text=True,
                                **kw)

    shim = in_ns("h1", str(tmp_path / "shim_side.py"), str(b.hosts["h1"]), b.fleet,
                 stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    router = in_ns("h2", "-m", "cpf.deploy.router", "--run-dir", str(b.hosts["h2"]),
                   stderr=subprocess.PIPE)
    try:
        assert router.stderr is not None
        assert router.stderr.readline().startswith("router: up")  # it listens (readiness)
        veh = in_ns("h2", str(tmp_path / "vehicle_side.py"), str(b.hosts["h2"]), b.fleet,
                    stdout=subprocess.PIPE)
        v_out, _ = veh.communicate(timeout=90)
        assert veh.returncode == 0
        assert shim.stdout is not None
        s_line = shim.stdout.readline()
        seen = json.loads(v_out)
        chis = json.loads(s_line)
        # the forged chi never reached the shim; vehicle 1's own did
        assert chis == [[f"cpf/{b.fleet}/vehicle/1/chi", "own"]]  # (each sent until answered)
        # vehicle 3's inbox reached vehicle 3 (so it did reach h2's router), never vehicle 1
        assert seen == {"spied": [], "legit": ["secret-of-3"]}
    finally:
        for p in (shim, router):
            p.terminate()
            p.wait(10)


@pytest.mark.timeout(300)
def test_realtime_at_speed_10_across_three_hosts_converges_like_the_reference(
        lab: tuple[Path, HostsFile], cpf: CpfCli) -> None:
    path, _hosts = lab
    out, rd = cpf.cwd / "hosts.mcap", cpf.cwd / "run"
    res = cpf.run("run", str(ROOT / "scenarios" / "paper.toml"), "--hosts", str(path),
                  "--out", str(out), "--run-dir", str(rd), "--mode", "realtime", "--speed",
                  "10", timeout=240)
    assert res.returncode == 0, res.stderr + res.stdout + _host_logs(rd)
    fleet = json.loads((rd / "h1" / "run.json").read_text())["fleet"]
    last: dict[int, dict[str, Any]] = {}
    for m in iter_messages(out):
        parts = m.topic.split("/")
        if parts[1] == fleet and len(parts) == 5 and parts[4] == "state":
            if int(parts[3]) not in last or m.data["seq"] > last[int(parts[3])]["seq"]:
                last[int(parts[3])] = m.data
    assert sorted(last) == [1, 2, 3]
    # the criteria of the single-host realtime test (issue 3): xi_1 - xi_2 within 0.1 of 5,
    # xi_2 - xi_3 within 0.1 of -5, every path error below 0.05 m at t = 300 s
    assert abs(last[1]["xi"] - last[2]["xi"] - 5.0) < 0.1
    assert abs(last[2]["xi"] - last[3]["xi"] + 5.0) < 0.1
    assert all(s["pf_error"] < 0.05 for s in last.values()), last
    # the ring is ideal: every edge is direct, across hosts and on one host alike (the
    # host routers' ACL and the link rules let each receiver subscribe to its sender's
    # chi); each receiver took its sender's 30 chi before the end and refused none
    logs = {log.stem: log.read_text() for log in rd.glob("*/logs/*.log")}
    assert "shim: 3 direct edges" in logs["shim"], _host_logs(rd)
    for vid in (1, 2, 3):
        assert re.search(r"direct edges from \[\d+\]: 30 accepted, 0 refused",
                         logs[f"vehicle-{vid}"]), _host_logs(rd)
