"""Zenoh router/client configuration, usrpwd authentication and the fleet ACL.

The router (the shim's role) runs in the test process; each client runs in a
subprocess (tests/network/_acl_client.py), never a fork of a process holding
a zenoh session.  Readiness is synchronised on liveliness tokens, absence is
proven with the marker technique (see network/zenoh_config.py, "Ordering"):
the forbidden message is sent before an allowed marker on the same session
with the same QoS, and everything the router process receives goes through
ONE subscriber callback (one thread), so once the marker is in, a forbidden
message that got through would be in too.  Each scenario is also run with
the ACL disabled, where the forbidden message must arrive: the technique
itself can fail.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import stat
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from cpf.messages import Keys, Role, user_name
from cpf.network.liveness import wait_for
from cpf.network.zenoh_config import (
    AclFlow,
    AclMessage,
    AclRule,
    ZenohConfigError,
    access_control_section,
    client_config_dict,
    credentials_text,
    fleet_acl,
    free_tcp_port,
    generate_credentials,
    router_bound_port,
    router_config,
    router_config_dict,
    write_credentials_file,
)

F = "F"
K = Keys(F)
CLIENT = Path(__file__).with_name("_acl_client.py")
WAIT_S = 10.0  # bound of every wait; well above the ~10 ms the events take on loopback


# --------------------------------------------------------------------------- pure


def test_client_config_is_loopback_client_without_scouting() -> None:
    d = client_config_dict(7447, user="vehicle-1", password="pw")
    assert d["mode"] == "client"
    assert d["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert d["listen"]["endpoints"] == []
    assert d["scouting"] == {
        "delay": 0, "multicast": {"enabled": False}, "gossip": {"enabled": False}
    }
    assert d["transport"]["auth"]["usrpwd"] == {"user": "vehicle-1", "password": "pw"}
    assert "auth" not in client_config_dict(7447, user=None, password=None)["transport"]


def test_router_config_dict(tmp_path: Path) -> None:
    cred = tmp_path / "c.txt"
    d = router_config_dict(0, credentials_file=cred, acl=fleet_acl(F, [1]))
    assert d["mode"] == "router"
    assert d["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    assert d["scouting"]["multicast"]["enabled"] is False
    assert d["scouting"]["gossip"]["enabled"] is False
    assert d["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(cred.resolve())
    assert d["access_control"]["enabled"] is True
    assert d["access_control"]["default_permission"] == "deny"
    assert "access_control" not in router_config_dict(1, credentials_file=None, acl=None)


@pytest.mark.parametrize(
    "call",
    [
        lambda: client_config_dict(7447, user="vehicle-1", password=None),
        lambda: client_config_dict(0, user=None, password=None),
        lambda: client_config_dict(7447, user="a:b", password="pw"),
        lambda: client_config_dict(7447, user="u", password="two\nlines"),
        lambda: router_config_dict(70000, credentials_file=None, acl=None),
        lambda: router_config_dict(0, credentials_file=None, acl=fleet_acl(F, [1])),
        lambda: fleet_acl("a/b", [1]),
        lambda: fleet_acl(F, [1, 1]),
        lambda: AclRule("u", (AclMessage.PUT,), ("a/**/**",)),
        lambda: AclRule("u", (AclMessage.PUT,), ("a//b",)),
        lambda: AclRule("u", (), ("a",)),
        lambda: generate_credentials(["u", "u"]),
    ],
)
def test_invalid_parameters_raise(call: Any) -> None:
    with pytest.raises(ZenohConfigError):
        call()


def test_access_control_section_structure() -> None:
    rules = fleet_acl(F, [1, 2])
    ac = access_control_section(rules)
    assert len(ac["rules"]) == len(rules)
    assert len({r["id"] for r in ac["rules"]}) == len(rules)
    users = [s["usernames"][0] for s in ac["subjects"]]
    assert users == ["vehicle-1", "vehicle-2", "logger", "operator"]
    by_id = {r["id"]: r for r in ac["rules"]}
    v1 = next(p for p in ac["policies"] if p["subjects"] == ["user:vehicle-1"])
    v1_rules = [by_id[i] for i in v1["rules"]]
    puts = {
        k
        for r in v1_rules
        if r["flows"] == ["ingress"] and "put" in r["messages"]
        for k in r["key_exprs"]
    }
    assert puts == {"cpf/F/vehicle/1/chi", "cpf/F/vehicle/1/state", "cpf/F/vehicle/1/heartbeat"}
    subs = {
        k
        for r in v1_rules
        if r["flows"] == ["ingress"] and "declare_subscriber" in r["messages"]
        for k in r["key_exprs"]
    }
    assert subs == {"cpf/F/vehicle/1/inbox", "cpf/F/topology"}
    tokens = {
        k
        for r in v1_rules
        if r["flows"] == ["ingress"] and "liveliness_token" in r["messages"]
        for k in r["key_exprs"]
    }
    assert tokens == {"cpf/F/alive/vehicle/1"}
    assert all(r["permission"] == "allow" for r in ac["rules"])
    zenoh.Config.from_json5(json.dumps({"access_control": ac}))  # accepted by zenoh's schema


def test_credentials_file_format(tmp_path: Path) -> None:
    draws = iter(["aa" * 16, "bb" * 16])
    creds = generate_credentials(["vehicle-1", "logger"], token_hex=lambda n: next(draws))
    assert creds == {"vehicle-1": "aa" * 16, "logger": "bb" * 16}
    p = write_credentials_file(creds, tmp_path / "credentials.txt")
    assert p.read_text() == f"vehicle-1:{'aa' * 16}\nlogger:{'bb' * 16}\n"
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o600
    assert credentials_text({}) == ""
    real = generate_credentials(["a", "b"])
    assert len(set(real.values())) == 2 and all(len(v) == 32 for v in real.values())


def test_free_tcp_port_is_bindable() -> None:
    port = free_tcp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", port))


# --------------------------------------------------------------------------- fleet


@dataclass
class Router:
    session: zenoh.Session
    port: int
    creds: dict[str, str]
    data: queue.Queue[tuple[str, str]]
    alive: queue.Queue[tuple[str, str]]
    acl: bool


@pytest.fixture(params=[True, False], ids=["acl", "no-acl"])
def router(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Router]:
    """The shim's router: ephemeral port, usrpwd, fleet ACL (or none)."""
    creds = generate_credentials([user_name(Role.VEHICLE, 1), user_name(Role.VEHICLE, 2),
                                  "logger", "operator"])
    cred_file = write_credentials_file(creds, tmp_path / "credentials.txt")
    acl = fleet_acl(F, [1, 2]) if request.param else None
    session = zenoh.open(router_config(0, credentials_file=cred_file, acl=acl, adminspace=True))
    try:
        data: queue.Queue[tuple[str, str]] = queue.Queue()
        alive: queue.Queue[tuple[str, str]] = queue.Queue()
        # ONE data subscriber: one callback thread, so arrival order is kept.
        sub = session.declare_subscriber(
            f"cpf/{F}/**", lambda s: data.put((str(s.key_expr), s.payload.to_string()))
        )
        lsub = session.liveliness().declare_subscriber(
            f"cpf/{F}/alive/**", lambda s: alive.put((str(s.key_expr), _kind(s))), history=True
        )
        queryable = session.declare_queryable(
            f"cpf/{F}/control/**", lambda q: q.reply(q.key_expr, "accepted")
        )
        yield Router(session, router_bound_port(session), creds, data, alive, request.param)
        for entity in (sub, lsub, queryable):
            entity.undeclare()
    finally:
        session.close()


def _kind(sample: zenoh.Sample) -> str:
    return "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"


def _spawn(port: int, user: str, password: str, actions: list[list[str]]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, str(CLIENT), str(port), user, password, json.dumps(actions)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _report(proc: subprocess.Popen[str]) -> dict[str, Any]:
    try:
        out, err = proc.communicate(timeout=WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    report: dict[str, Any] = json.loads(out)
    return report


def _until(q: queue.Queue[tuple[str, str]], item: tuple[str, str]) -> list[tuple[str, str]]:
    """Everything taken from ``q`` up to and including ``item`` (bounded wait)."""
    got: list[tuple[str, str]] = []
    while True:
        try:
            x = q.get(timeout=WAIT_S)
        except queue.Empty:
            raise AssertionError(f"{item} not received within {WAIT_S} s; got {got}") from None
        got.append(x)
        if x == item:
            return got


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_vehicle_publishes_only_its_own_keys(router: Router) -> None:
    acl_on = router.acl
    v = f"cpf/{F}/vehicle"
    forbidden = [
        ["put", f"{v}/2/chi", "spoof-session"],
        ["pub", f"{v}/2/chi", "spoof-publisher"],
        ["put", f"{v}/2/state", "spoof-state"],
        ["put", f"cpf/{F}/topology", "spoof-topology"],
        ["put", f"{v}/1/inbox", "spoof-inbox"],
        ["put", f"cpf/{F}/control/x", "spoof-control"],
        ["token", K.alive(Role.VEHICLE, 2)],
    ]
    allowed = [
        ["put", f"{v}/1/state", "state"],
        ["token", K.alive(Role.VEHICLE, 1)],
        ["pub", f"{v}/1/chi", "marker"],  # declared publisher: needs the egress rule
        ["hold"],
    ]
    proc = _spawn(router.port, "vehicle-1", router.creds["vehicle-1"], forbidden + allowed)
    try:
        got = _until(router.data, (f"{v}/1/chi", "marker"))
    finally:
        report = _report(proc)  # closes the client's stdin: "hold" returns
    assert report["connected"] and report["error"] is None
    assert report["matching"] == {f"{v}/2/chi": True, f"{v}/1/chi": True}
    spoofs = [(a[1], a[2]) for a in forbidden if a[0] in ("put", "pub")]
    if acl_on:
        assert got == [(f"{v}/1/state", "state"), (f"{v}/1/chi", "marker")]
    else:  # same sequence without ACL: the spoofs arrive before the marker
        assert got == [*spoofs, (f"{v}/1/state", "state"), (f"{v}/1/chi", "marker")]
    # liveliness: the router's (single) liveliness subscriber saw the own token
    # after the spoofed one would have arrived
    tokens = _until(router.alive, (K.alive(Role.VEHICLE, 1), "PUT"))
    spoofed = (K.alive(Role.VEHICLE, 2), "PUT")
    assert (spoofed in tokens) is (not acl_on)
    # clean shutdown of the client removes its token
    _until(router.alive, (K.alive(Role.VEHICLE, 1), "DELETE"))


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_vehicle_receives_only_its_inbox_and_topology(router: Router) -> None:
    acl_on = router.acl
    v = f"cpf/{F}/vehicle"
    snoops = [f"{v}/2/inbox", f"{v}/2/chi", f"cpf/{F}/net/event", f"cpf/{F}/**"]
    actions = [["sub", k] for k in [*snoops, f"cpf/{F}/topology"]]
    actions += [["marker", f"{v}/1/inbox"], ["token", K.alive(Role.VEHICLE, 1)], ["wait_marker"]]
    proc = _spawn(router.port, "vehicle-1", router.creds["vehicle-1"], actions)
    try:
        # token declared after the subscribers: once seen, they are all in place
        assert wait_for(router.session, K.alive(Role.VEHICLE, 1), WAIT_S)
        for key in [f"{v}/2/inbox", f"{v}/2/chi", f"cpf/{F}/net/event", f"cpf/{F}/topology"]:
            router.session.put(key, f"to {key}", congestion_control=zenoh.CongestionControl.BLOCK)
        router.session.put(
            f"{v}/1/inbox", "marker", congestion_control=zenoh.CongestionControl.BLOCK
        )
        report = _report(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert report["connected"] and report["marker"] and report["error"] is None
    rx = report["received"]
    assert rx[f"{v}/1/inbox"] == [[f"{v}/1/inbox", "marker"]]
    assert rx[f"cpf/{F}/topology"] == [[f"cpf/{F}/topology", f"to cpf/{F}/topology"]]
    # the wildcard subscriber is denied at the router but still matches, inside the
    # client, what the client legitimately receives
    wild = {k for k, _ in rx[f"cpf/{F}/**"]}
    if acl_on:
        assert rx[f"{v}/2/inbox"] == [] and rx[f"{v}/2/chi"] == []
        assert rx[f"cpf/{F}/net/event"] == []
        assert f"cpf/{F}/topology" in wild and wild <= {f"cpf/{F}/topology", f"{v}/1/inbox"}
    else:
        assert rx[f"{v}/2/inbox"] == [[f"{v}/2/inbox", f"to {v}/2/inbox"]]
        assert rx[f"{v}/2/chi"] == [[f"{v}/2/chi", f"to {v}/2/chi"]]
        assert rx[f"cpf/{F}/net/event"] == [[f"cpf/{F}/net/event", f"to cpf/{F}/net/event"]]
        assert {f"{v}/2/inbox", f"{v}/2/chi", f"cpf/{F}/net/event"} <= wild


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_vehicle_can_see_the_shim_token(router: Router) -> None:
    shim = K.alive(Role.SHIM, 0)
    actions = [
        ["token", K.alive(Role.VEHICLE, 1)],
        ["wait_line"],
        ["live_get", f"cpf/{F}/alive/shim/*"],  # get BEFORE any liveliness subscriber
        ["wait_token", shim],  # liveliness subscriber, history=True
    ]
    proc = _spawn(router.port, "vehicle-1", router.creds["vehicle-1"], actions)
    token = None
    try:
        assert wait_for(router.session, K.alive(Role.VEHICLE, 1), WAIT_S)
        token = router.session.liveliness().declare_token(shim)
        assert proc.stdin is not None
        proc.stdin.write("go\n")
        proc.stdin.flush()
    finally:
        report = _report(proc)
        if token is not None:
            token.undeclare()
    assert report["error"] is None
    assert report["tokens"] == {f"cpf/{F}/alive/shim/*": [shim], shim: True}


@pytest.mark.integration
@pytest.mark.timeout(20)
@pytest.mark.parametrize("who", ["wrong-password", "unknown-user", "no-credentials"])
def test_bad_credentials_are_refused(router: Router, who: str) -> None:
    user, password = {
        "wrong-password": ("vehicle-1", router.creds["vehicle-2"]),
        "unknown-user": ("vehicle-9", router.creds["vehicle-1"]),
        "no-credentials": ("-", "-"),
    }[who]
    report = _report(_spawn(router.port, user, password, [["put", f"cpf/{F}/vehicle/1/chi", "x"]]))
    assert not report["connected"]
    assert "Unable to connect" in report["error"]
    # a good client still gets through the same router
    good = _spawn(router.port, "vehicle-1", router.creds["vehicle-1"], [])
    assert _report(good)["connected"]


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_operator_queries_and_commands(router: Router) -> None:
    acl_on = router.acl
    actions = [
        ["get", f"cpf/{F}/control/topology"],
        ["put", f"cpf/{F}/vehicle/1/inbox", "spoof"],
        ["pub", f"cpf/{F}/control/cmd", "marker"],
        ["token", K.alive(Role.OPERATOR, 7)],
        ["hold"],
    ]
    proc = _spawn(router.port, "operator", router.creds["operator"], actions)
    try:
        got = _until(router.data, (f"cpf/{F}/control/cmd", "marker"))
        assert wait_for(router.session, K.alive(Role.OPERATOR, 7), WAIT_S)
    finally:
        report = _report(proc)
    assert report["replies"] == {
        f"cpf/{F}/control/topology": [[f"cpf/{F}/control/topology", "accepted"]]
    }
    assert report["matching"] == {f"cpf/{F}/control/cmd": True}
    spoof = (f"cpf/{F}/vehicle/1/inbox", "spoof")
    assert (spoof in got) is (not acl_on)


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_logger_receives_the_whole_fleet(router: Router) -> None:
    keys = [f"cpf/{F}/topology", f"cpf/{F}/vehicle/1/inbox", f"cpf/{F}/vehicle/2/state"]
    actions = [
        ["sub", f"cpf/{F}/**"],
        ["marker", f"cpf/{F}/net/event"],
        ["token", K.alive(Role.LOGGER, 0)],
        ["wait_marker"],
    ]
    proc = _spawn(router.port, "logger", router.creds["logger"], actions)
    try:
        assert wait_for(router.session, K.alive(Role.LOGGER, 0), WAIT_S)
        for key in [*keys, f"cpf/{F}/net/event"]:
            router.session.put(key, key, congestion_control=zenoh.CongestionControl.BLOCK)
    finally:
        report = _report(proc)
    assert report["marker"] and report["error"] is None
    # the marker itself may or may not be in the FIFO yet (it races the marker callback)
    assert [k for k, _ in report["received"][f"cpf/{F}/**"]][:3] == keys


def test_extra_rules_append() -> None:
    extra = AclRule("tool", (AclMessage.QUERY,), ("cpf/F/net/**",), (AclFlow.INGRESS,))
    rules = fleet_acl(F, [1], logger_user=None, operator_user=None, extra_rules=[extra])
    assert rules[-1] == extra
    assert {r.username for r in rules} == {"vehicle-1", "tool"}
