"""Realtime direct edges (issue 10; docs/protocol.md, "Direct edges"): which edges qualify,
the ACL that confines a receiver to them (on a real router), the receiver's checks (the
shim's own ingress, then its topology, then late switches), the ready message, and the
shim that accounts a direct delivery without sending it."""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from pathlib import Path

import pytest
import zenoh
from conftest import Clock, Ports

from benchmarks.scenarios import line_fleet_toml
from cpf.agent import Delivery, TopologySwitch, Transmission
from cpf.agents.direct import DirectIn
from cpf.errors import MessageError
from cpf.fleet import Fleet, build_fleet
from cpf.links import LinkContext, build_link_model
from cpf.messages import (
    INBOX_READY,
    ChiMessage,
    InboxBatch,
    Keys,
    Outcome,
    Role,
    decode_inbox,
    decode_net_event,
    decode_ready,
    encode_chi,
    encode_ready,
    is_net_event_batch,
    split_net_events,
    user_name,
)
from cpf.network.ingress import DIRECT_BURST, SHIM_DIRECT_BURST, RateBudget, direct_bounds
from cpf.network.shim import Inbound, Ready, Sample, Shim
from cpf.network.zenoh_config import (
    CHI_EGRESS_LIMIT,
    AclMessage,
    fleet_acl,
    generate_credentials,
    router_bound_port,
    router_config,
    vehicle_rules,
    write_credentials_file,
)
from cpf.rundir import Mode, RunInfo
from cpf.scenario import parse_scenario

LOSSY_EDGE = """
[network.edges."2->1"]
loss = { model = "bernoulli", p = 0.5 }
"""


def fleet_of(n: int, topology: str = "complete", extra: str = "") -> Fleet:
    text = line_fleet_toml(n, duration=60.0, h=1.0, topology=topology, mode="realtime",
                           fleet="direct") + extra
    return build_fleet(parse_scenario(text))


# --------------------------------------------------------------------------- which edges
def test_direct_sources_are_the_edges_whose_link_always_delivers() -> None:
    fleet = fleet_of(3)
    assert fleet.direct_sources(1.0) == {1: (2, 3), 2: (1, 3), 3: (1, 2)}
    lossy = fleet_of(3, extra=LOSSY_EDGE)
    assert lossy.direct_sources(1.0) == {1: (3,), 2: (1, 3), 3: (1, 2)}  # 2->1 goes via the shim


def test_always_delivers_means_the_decision_is_delivered_at_once_unchanged() -> None:
    fleet = fleet_of(3, extra=LOSSY_EDGE)
    scn = fleet.scenario
    model = build_link_model(scn.network, scn.seed, v_L=scn.coordination.v_L)
    ctx = LinkContext(src_xy=None, dst_xy=None)
    for src, dst in ((1, 2), (3, 1), (2, 1)):
        decisions = [model.decide(src, dst, Transmission(src=src, seq=k, t=float(k),
                                                         chi=0.1 * k), ctx)
                     for k in range(200)]
        at_once = all(len(d) == 1 and d[0].delivered and d[0].delay == 0.0
                      and d[0].chi == 0.1 * k for k, d in enumerate(decisions))
        assert model.always_delivers(src, dst) is at_once
    assert not model.always_delivers(2, 1)  # loss 0.5: 200 draws lose some


def test_an_outage_window_or_an_acoustic_channel_makes_no_edge_direct() -> None:
    window = """
[[network.windows]]
kind = "link-down"
t_start = 10.0
t_end = 20.0
edges = "1->2"
"""
    fleet = fleet_of(3, extra=window)
    src = fleet.direct_sources(1.0)
    assert 1 not in src[2] and src[1] == (2, 3)


# --------------------------------------------------------------------------- ACL
def test_acl_rules_allow_the_direct_chi_and_no_other() -> None:
    rules = vehicle_rules("F", 1, direct_from=(2, 3))
    k = Keys("F")
    subs = {e for r in rules if AclMessage.DECLARE_SUBSCRIBER in r.messages
            and r.flows[0].value == "ingress" for e in r.key_exprs}
    assert {k.chi(2), k.chi(3), k.inbox(1)} <= subs and k.chi(4) not in subs
    assert k.chi(1) not in subs  # its own chi: never
    plain = vehicle_rules("F", 1)
    assert not any(k.chi(2) in r.key_exprs for r in plain)


@pytest.mark.integration
@pytest.mark.timeout(30)
def test_a_receiver_gets_its_direct_senders_chi_and_nothing_else(tmp_path: Path) -> None:
    """On a real router with the fleet ACL: vehicle 1 (direct from 2) receives chi_2 put
    by vehicle 2 itself, and nothing of chi_3 (a subscription the ACL denies)."""
    fleet = "dacl"
    k = Keys(fleet)
    users = [user_name(Role.VEHICLE, i) for i in (1, 2, 3)]
    creds = generate_credentials(users)
    cred_file = write_credentials_file(creds, tmp_path / "credentials.txt")
    acl = fleet_acl(fleet, [1, 2, 3], direct={1: (2,)})
    router = zenoh.open(router_config(0, credentials_file=cred_file, acl=acl, adminspace=True))
    opened: list[zenoh.Session] = []
    try:
        port = router_bound_port(router)
        from cpf.network.zenoh_config import client_config

        def client(vid: int) -> zenoh.Session:
            u = user_name(Role.VEHICLE, vid)
            s = zenoh.open(client_config(port, user=u, password=creds[u]))
            opened.append(s)
            return s

        at_router: queue.Queue[str] = queue.Queue()
        tap = router.declare_subscriber(f"cpf/{fleet}/vehicle/*/chi",
                                        lambda s: at_router.put(str(s.key_expr)))
        rx: queue.Queue[str] = queue.Queue()
        v1 = client(1)
        s2 = v1.declare_subscriber(k.chi(2), lambda s: rx.put(
            str(s.key_expr) if len(s.payload) <= CHI_EGRESS_LIMIT else "big"))
        s3 = v1.declare_subscriber(k.chi(3), lambda s: rx.put(str(s.key_expr)))
        marker = v1.declare_subscriber(k.inbox(1), lambda s: rx.put("marker"))
        # the receiver's declarations are known to the router once it answers a query
        # (probed again until it does, as the shim does)
        ready = v1.declare_queryable(k.inbox(1), lambda q: q.reply(q.key_expr, INBOX_READY))
        deadline = time.monotonic() + 10.0
        while not any(r.ok is not None for r in router.get(k.inbox(1), timeout=1.0)):
            assert time.monotonic() < deadline, "the receiver's queryable never answered"
        v2, v3 = client(2), client(3)
        v3.put(k.chi(3), b"from 3", congestion_control=zenoh.CongestionControl.BLOCK)
        # far over the chi limit: the router's own session (the shim) gets it, no client
        v2.put(k.chi(2), b"x" * (CHI_EGRESS_LIMIT + 1),
               congestion_control=zenoh.CongestionControl.BLOCK)
        v2.put(k.chi(2), b"from 2", congestion_control=zenoh.CongestionControl.BLOCK)
        # all reached the router; vehicle 1 gets vehicle 2's small chi (in order after the
        # big one, which the filter dropped), never vehicle 3's
        assert sorted(at_router.get(timeout=10.0) for _ in range(3)) == sorted(
            [k.chi(2), k.chi(2), k.chi(3)])
        seen: list[str] = [rx.get(timeout=10.0)]
        for _ in range(2):  # twice more: chi_3 again, then chi_2, then the router's marker
            v3.put(k.chi(3), b"again", congestion_control=zenoh.CongestionControl.BLOCK)
            v2.put(k.chi(2), b"again", congestion_control=zenoh.CongestionControl.BLOCK)
            seen.append(rx.get(timeout=10.0))
            router.put(k.inbox(1), b"marker",
                       congestion_control=zenoh.CongestionControl.BLOCK)
            seen.append(rx.get(timeout=10.0))
        assert seen == [k.chi(2), k.chi(2), "marker", k.chi(2), "marker"]
        assert rx.empty()
        tap.undeclare()
        for e in (s2, s3, marker, ready):
            e.undeclare()
    finally:
        for s in opened:
            s.close()
        router.close()


# --------------------------------------------------------------------------- receiver
def receiver(fleet: Fleet, vid: int = 1, log: list[str] | None = None) -> DirectIn:
    bounds = direct_bounds(fleet, 1.0, [vid])[vid]
    cfg = fleet.configs[vid]
    lines = [] if log is None else log
    return DirectIn(Keys(fleet.scenario.fleet), vid, bounds, cfg.neighbors,
                    lines.append)


def chi(src: int, seq: int, t: float | None = None, value: float = 0.5) -> bytes:
    return encode_chi(ChiMessage(Transmission(src=src, seq=seq,
                                              t=float(seq) if t is None else t, chi=value),
                                 wall_ns=time.time_ns()))


def test_an_honest_chi_becomes_the_network_cores_delivery() -> None:
    fleet = fleet_of(3)
    rx = receiver(fleet)
    k = Keys(fleet.scenario.fleet)
    dl = rx.accept(k.chi(2), chi(2, 0, value=0.25), now=0.0)
    # what NetworkCore.route gives receiver 1 for the same transmission (ideal link)
    core = fleet.make_core()
    routed = core.route(Transmission(src=2, seq=0, t=0.0, chi=0.25))
    (mine,) = [d for dst, d, _ev in routed if dst == 1]
    assert dl == mine
    assert rx.accepted == 1 and rx.rejects.total == 0


@pytest.mark.parametrize(("raw", "reason"), [
    (b'{"v":1,"id":2,"seq":0,"t":NaN,"chi":0.5,"wall_ns":1}', "nonfinite"),
    (b'{"v":1,"id":2,"seq":0,"t":50.0,"chi":0.5,"wall_ns":1}', "time"),  # not tx 0's instant
    (b'{"v":1,"id":2,"seq":5,"t":5.0,"chi":0.5,"wall_ns":1}', "time"),  # ahead of the clock
    (b'{"v":1,"id":2,"seq":0,"t":0.0,"chi":1e9,"wall_ns":1}', "range"),  # |chi| too large
    (b'{"v":1,"id":3,"seq":0,"t":0.0,"chi":0.5,"wall_ns":1}', "sender"),  # body id != key id
    (b'{"v":' + b"[" * 300 + b"]" * 300 + b"}", "depth"),                 # deep nesting
    (b"{" * 5000, "size"),                                               # over the limit
], ids=["nan", "schedule", "future", "range", "sender", "depth", "size"])
def test_the_receiver_refuses_what_the_shim_refuses(raw: bytes, reason: str) -> None:
    fleet = fleet_of(3)
    rx = receiver(fleet)
    k = Keys(fleet.scenario.fleet)
    assert rx.accept(k.chi(2), raw, now=0.0) is None
    assert rx.rejects.total == 1 and rx.accepted == 0
    shim_rx = fleet_shim(fleet)[0]
    shim_rx.on_sample(Sample(k.chi(2), raw, len(raw)))
    assert shim_rx.rejects.by_reason == rx.rejects.by_reason == {reason: 1}  # same verdict


def test_replays_and_forged_jumps_on_a_direct_edge() -> None:
    fleet = fleet_of(3)
    rx = receiver(fleet)
    k = Keys(fleet.scenario.fleet)
    first = chi(2, 0)
    assert rx.accept(k.chi(2), first, now=0.0) is not None
    assert rx.accept(k.chi(2), first, now=0.5) is None  # exact replay: dropped, not counted
    assert rx.rejects.total == 0
    assert rx.accept(k.chi(2), chi(2, 0, value=0.75), now=0.5) is None  # same seq, other body
    assert rx.rejects.total == 1
    assert rx.accept(k.chi(2), chi(2, 1), now=1.0) is not None
    assert rx.accepted == 2


def test_oversized_chi_is_counted() -> None:
    fleet = fleet_of(3)
    rx = receiver(fleet)
    rx.oversize(Keys(fleet.scenario.fleet).chi(2), 10**6, now=0.0)
    assert rx.rejects.by_reason == {"size": 1}


def test_a_chi_from_a_sender_that_is_no_neighbour_at_its_instant_is_not_applied() -> None:
    fleet = fleet_of(3)
    rx = receiver(fleet)
    k = Keys(fleet.scenario.fleet)
    # from t = 2 vehicle 1 hears only vehicle 3 (sent ahead, as the shim does)
    sw = TopologySwitch(t_effective=2.0, version=2, neighbors=(3,), kc=0.1)
    assert rx.switch(sw, agent_t=0.0) == []
    assert rx.accept(k.chi(2), chi(2, 1), now=1.0) is not None  # t = 1: version 1
    assert rx.accept(k.chi(2), chi(2, 2), now=2.0) is None      # t = 2: not a neighbour
    assert rx.accept(k.chi(3), chi(3, 2), now=2.0) is not None
    assert (rx.accepted, rx.not_neighbour, rx.rejects.total) == (2, 1, 0)


def test_a_late_switch_rejudges_what_it_governs() -> None:
    fleet = fleet_of(3)
    log: list[str] = []
    rx = receiver(fleet, log=log)
    k = Keys(fleet.scenario.fleet)
    assert rx.accept(k.chi(2), chi(2, 1), now=1.0) is not None  # t = 1: before the switch
    applied = rx.accept(k.chi(2), chi(2, 2), now=2.0)  # t = 2, judged under version 1
    assert applied is not None
    # version 2 (from t = 2: only vehicle 3 is heard) arrives now, late: the agent has
    # applied the chi of t = 2 already (its state is at 2.5)
    sw2 = TopologySwitch(t_effective=2.0, version=2, neighbors=(3,), kc=0.1)
    assert rx.switch(sw2, agent_t=2.5) == []
    assert rx.misjudged == 1 and "arrived after the direct chi of vehicle 2" in log[-1]
    # a switch back to 2 and 3 from t = 3, late too: a chi of 2 at t = 3 refused under
    # version 2 is now due
    assert rx.accept(k.chi(2), chi(2, 3), now=3.0) is None
    due = rx.switch(TopologySwitch(t_effective=3.0, version=3, neighbors=(2, 3), kc=0.1),
                    agent_t=3.0)
    assert [(d.src, d.seq) for d in due] == [(2, 3)]
    assert (rx.accepted, rx.not_neighbour, rx.misjudged) == (3, 0, 1)
    # a switch sent again (a rejoin) changes nothing
    again = TopologySwitch(t_effective=3.0, version=3, neighbors=(2, 3), kc=0.1)
    assert rx.switch(again, agent_t=3.5) == []


def test_a_late_switch_the_agent_has_not_reached_costs_nothing() -> None:
    """The state lags the clock: a switch that comes after a chi it excludes was queued,
    but before the agent reached that chi's instant, needs nothing: the agent applies the
    switch first and drops the chi itself (and the shim had not routed it either)."""
    fleet = fleet_of(3)
    rx = receiver(fleet)
    k = Keys(fleet.scenario.fleet)
    assert rx.accept(k.chi(2), chi(2, 2), now=2.0) is not None
    sw = TopologySwitch(t_effective=2.0, version=2, neighbors=(3,), kc=0.1)
    assert rx.switch(sw, agent_t=1.95) == []
    assert (rx.accepted, rx.not_neighbour, rx.misjudged) == (0, 1, 0)


def test_a_late_switch_while_the_chi_waits_in_a_held_instant_costs_nothing() -> None:
    """Outputs held: the agent queued the chi of t = 2 at its held instant 2.5; a switch
    that excludes it and comes while the agent is at 2.2 is applied first by the agent,
    which then drops the chi itself: nothing was misjudged."""
    fleet = fleet_of(3)
    rx = receiver(fleet)
    k = Keys(fleet.scenario.fleet)
    assert rx.accept(k.chi(2), chi(2, 2), now=2.0, agent_t=2.5) is not None
    sw = TopologySwitch(t_effective=2.0, version=2, neighbors=(3,), kc=0.1)
    assert rx.switch(sw, agent_t=2.2) == []
    assert (rx.misjudged, rx.not_neighbour) == (0, 1)


def test_a_chi_before_a_rejoins_start_is_refused_and_counted() -> None:
    fleet = fleet_of(3)
    rx = receiver(fleet)
    rx.before_start(Keys(fleet.scenario.fleet).chi(2), 60, 5.0)
    assert rx.rejects.by_reason == {"sequence": 1} and rx.accepted == 0


def test_a_restarted_receiver_starts_from_the_topology_it_holds() -> None:
    fleet = fleet_of(3)
    bounds = direct_bounds(fleet, 1.0, [1])[1]
    rx = DirectIn(Keys(fleet.scenario.fleet), 1, bounds, (3,), lambda s: None, version=4)
    k = Keys(fleet.scenario.fleet)
    assert rx.accept(k.chi(2), chi(2, 0), now=0.0) is None  # 2 is not in version 4
    assert rx.accept(k.chi(3), chi(3, 0), now=0.0) is not None


# --------------------------------------------------------------------------- ready message
def test_ready_message_round_trip_and_bounds() -> None:
    assert encode_ready(()) == INBOX_READY and decode_ready(INBOX_READY) == ()
    assert decode_ready(encode_ready((3, 2))) == (2, 3)
    for bad in (b'{"v":1,"kind":"ready","direct":[0]}', b'{"v":1,"kind":"ready","direct":"2"}',
                b'{"v":1,"kind":"ready","direct":[true]}', b'{"v":1,"kind":"start"}',
                json.dumps({"v": 1, "kind": "ready", "direct": list(range(1, 5000))}).encode()):
        with pytest.raises(MessageError):
            decode_ready(bad)


# --------------------------------------------------------------------------- the shim
def fleet_shim(fleet: Fleet, direct: bool = True) -> tuple[Shim, Ports]:
    run = RunInfo(run_id="t-direct", fleet=fleet.scenario.fleet,
                  scenario_path="", mode=Mode.REALTIME, speed=1.0, forever=False,
                  router_port=7447, out="", run_dir="", direct=direct)
    ports = Ports()
    return Shim(run, fleet, ports, Inbound(), threading.Event(), lambda s: None,
                clock=Clock()), ports


def inbox_srcs(shim: Shim, ports: Ports, vid: int) -> list[int]:
    out = []
    for key, data in ports.puts:
        if key == shim.keys.inbox(vid):
            msg = decode_inbox(data)
            out += [d.src for d in (msg.items if isinstance(msg, InboxBatch) else (msg,))
                    if isinstance(d, Delivery)]
    return out


def delivered_events(shim: Shim, ports: Ports) -> list[tuple[int, int]]:
    out = []
    for key, data in ports.puts:
        if key == shim.keys.net_event:
            for one in split_net_events(data) if is_net_event_batch(data) else [data]:
                ev = decode_net_event(one)
                assert ev.outcome is Outcome.DELIVERED
                out.append((ev.src, ev.dst))
    return out


@pytest.mark.parametrize("via_shim", [False, True])
def test_the_shim_accounts_direct_deliveries_and_sends_the_others(via_shim: bool) -> None:
    fleet = fleet_of(3, extra=LOSSY_EDGE.replace("0.5", "0.01"))  # 2->1: not ideal
    shim, ports = fleet_shim(fleet, direct=not via_shim)
    assert fleet.direct_sources(1.0)[1] == (3,)
    # vehicle 1 subscribed to 3 (its direct edge) and also, wrongly, to 2; vehicle 2 to 1
    # and 3; vehicle 3 to nothing (an old vehicle, or one started by hand)
    for vid, subscribed in ((1, (2, 3)), (2, (1, 3)), (3, ())):
        shim.handle(Ready(vid, subscribed))
    for vid in (1, 2, 3):
        raw = chi(vid, 0)
        shim.on_sample(Sample(shim.keys.chi(vid), raw, len(raw)))
    shim.send_due()
    # every edge is routed and accounted, direct or not
    assert sorted(delivered_events(shim, ports)) == sorted(
        (j, i) for i in (1, 2, 3) for j in (1, 2, 3) if i != j)
    if via_shim:
        assert inbox_srcs(shim, ports, 1) == [2, 3] and inbox_srcs(shim, ports, 2) == [1, 3]
        assert shim.direct_deliveries == 0
    else:
        assert inbox_srcs(shim, ports, 1) == [2]     # 3->1 direct; 2->1 is no direct edge
        assert inbox_srcs(shim, ports, 2) == []      # both direct
        assert inbox_srcs(shim, ports, 3) == [1, 2]  # it subscribed to none: all forwarded
        assert shim.direct_deliveries == 3
    assert math.isfinite(shim.now_sim())


def test_giving_a_sender_up_is_said_once() -> None:
    fleet = fleet_of(3)
    log: list[str] = []
    rx = receiver(fleet, log=log)
    rx.give_up(2)
    rx.give_up(2)
    assert len(log) == 1 and "vehicle 2" in log[0] and rx.given_up == {2}


def test_a_receiver_above_the_direct_rate_gets_its_deliveries_from_the_shim() -> None:
    fleet = fleet_of(10)  # complete graph, h = 1 s: nine senders a receiver
    assert all(len(v) == 9 for v in fleet.direct_sources(10.0).values())  # 90 a second
    assert fleet.direct_sources(60.0) == {i: () for i in range(1, 11)}  # 540 a second
    assert direct_bounds(fleet, 60.0) == {}


def test_the_direct_budget_cuts_a_flood_and_refills_at_its_rate() -> None:
    now = [0.0]
    budget = RateBudget(rate_per_s=4.0, burst=DIRECT_BURST, clock=lambda: now[0])
    assert all(budget.take() for _ in range(DIRECT_BURST))  # a burst: a catch-up, say
    assert not budget.take() and budget.dropped == 1
    now[0] = 1.0  # one second: four more
    assert [budget.take() for _ in range(5)] == [True] * 4 + [False]
    assert budget.dropped == 2
    now[0] = 1e6  # refilled, never beyond the burst
    assert sum(budget.take() for _ in range(DIRECT_BURST + 10)) == DIRECT_BURST


def test_a_sender_that_floods_loses_its_direct_edges_before_any_receiver_cuts() -> None:
    """A flood on vehicle 2's chi key (junk and exact replays alike): the shim, whose
    allowance is a tenth of the receivers', forwards 2's deliveries again from the
    message that exceeds it; the edges of the others stay direct."""
    fleet = fleet_of(3)
    shim, ports = fleet_shim(fleet)
    for vid, subscribed in ((1, (2, 3)), (2, (1, 3)), (3, (1, 2))):
        shim.handle(Ready(vid, subscribed))
    key = shim.keys.chi(2)
    honest = chi(2, 0)
    shim.on_sample(Sample(key, honest, len(honest)))
    shim.send_due()  # direct: nothing to put
    assert inbox_srcs(shim, ports, 1) == inbox_srcs(shim, ports, 3) == []
    for n in range(SHIM_DIRECT_BURST + 5):  # the clock does not move: no refill
        junk = honest if n % 2 else b"junk %d" % n
        shim.on_sample(Sample(key, junk, len(junk)))
    assert SHIM_DIRECT_BURST < DIRECT_BURST
    later = chi(2, 1, t=1.0)
    assert isinstance(shim.clock, Clock)
    shim.clock.now += 1.0
    shim.on_sample(Sample(key, later, len(later)))
    raw3 = chi(3, 1, t=1.0)
    shim.on_sample(Sample(shim.keys.chi(3), raw3, len(raw3)))
    shim.send_due()
    # seq 1 is forwarded to both receivers of 2
    assert inbox_srcs(shim, ports, 1) == [2] and inbox_srcs(shim, ports, 3) == [2]
    assert inbox_srcs(shim, ports, 2) == []  # 3 -> 2 is still direct
    assert shim._direct == {1: frozenset({3}), 2: frozenset({1, 3}), 3: frozenset({1})}
    # a receiver that rejoins (a new probe answer) does not get 2's edges back
    shim.handle(Ready(1, (2, 3)))
    assert shim._direct[1] == frozenset({3})
