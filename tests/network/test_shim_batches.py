"""The realtime shim's batches (issue 10): the deliveries of the chi that came together go
out as one inbox message per receiver, and the net events as one message, on the shim's
own ports (no Zenoh); what the batches hold is what single messages held."""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest
from conftest import Clock, Ports

from benchmarks.scenarios import line_fleet_toml
from cpf.agent import Delivery, Transmission
from cpf.fleet import build_fleet
from cpf.messages import (
    INBOX_BATCH_MAX,
    NET_EVENT_BATCH_MAX,
    ChiMessage,
    InboxBatch,
    Outcome,
    decode_inbox,
    decode_net_event,
    encode_chi,
    is_net_event_batch,
    split_net_events,
)
from cpf.network.shim import Inbound, Ready, Sample, Shim, ShimError
from cpf.rundir import Mode, RunInfo
from cpf.scenario import parse_scenario


def realtime_shim(n: int) -> tuple[Shim, Ports]:
    text = line_fleet_toml(n, duration=60.0, h=1.0, topology="complete", mode="realtime",
                           fleet="batches")
    fleet = build_fleet(parse_scenario(text))
    run = RunInfo(run_id="t-batches", fleet=fleet.scenario.fleet, scenario_path="",
                  mode=Mode.REALTIME, speed=1.0, forever=False, router_port=7447, out="",
                  run_dir="")
    ports = Ports()
    return Shim(run, fleet, ports, Inbound(), threading.Event(), lambda s: None,
                clock=Clock()), ports


def send(shim: Shim, vid: int, seq: int = 0) -> None:
    raw = encode_chi(ChiMessage(Transmission(src=vid, seq=seq, t=float(seq), chi=0.5 * vid),
                                wall_ns=time.time_ns()))
    shim.on_sample(Sample(shim.keys.chi(vid), raw, len(raw)))


def inbox_items(shim: Shim, ports: Ports, vid: int) -> list[list[Delivery]]:
    """The deliveries of each message put to vehicle ``vid``'s inbox."""
    out = []
    for key, data in ports.puts:
        if key == shim.keys.inbox(vid):
            msg = decode_inbox(data)
            items = msg.items if isinstance(msg, InboxBatch) else (msg,)
            out.append([d for d in items if isinstance(d, Delivery)])
            assert len(out[-1]) == len(items)
    return out


def events(shim: Shim, ports: Ports) -> tuple[int, list[int]]:
    """(messages on net/event, the seq of each event in them, in order)."""
    msgs = [d for k, d in ports.puts if k == shim.keys.net_event]
    seqs = []
    for d in msgs:
        for one in split_net_events(d) if is_net_event_batch(d) else [d]:
            ev = decode_net_event(one)
            assert ev.outcome is Outcome.DELIVERED
            seqs.append(ev.seq)
    return len(msgs), seqs


def test_chi_that_came_together_reach_each_receiver_in_one_message() -> None:
    shim, ports = realtime_shim(5)
    for vid in range(1, 6):
        send(shim, vid)  # drained together: routed, nothing sent yet
    assert ports.puts == []
    shim.send_due()
    for dst in range(1, 6):
        (batch,) = inbox_items(shim, ports, dst)
        assert [d.src for d in batch] == [j for j in range(1, 6) if j != dst]
        assert all(d.t_deliver == 0.0 and d.chi == 0.5 * d.src for d in batch)
    n_msgs, seqs = events(shim, ports)
    assert n_msgs == 1 and seqs == list(range(20))  # 5 x 4 edges, in routing order
    # the inbox messages go before the net events (what the receivers wait for first)
    assert ports.puts[-1][0] == shim.keys.net_event


def test_a_chi_alone_makes_single_messages() -> None:
    shim, ports = realtime_shim(2)  # one edge each way
    send(shim, 1)
    shim.send_due()
    assert [len(m) for m in inbox_items(shim, ports, 2)] == [1]
    assert inbox_items(shim, ports, 1) == []
    (ev,) = [d for k, d in ports.puts if k == shim.keys.net_event]
    assert not is_net_event_batch(ev)  # one event: the message of a single event
    assert events(shim, ports) == (1, [0])


def test_long_dispatches_are_split_into_bounded_batches() -> None:
    n = INBOX_BATCH_MAX + 6  # each receiver gets n - 1 = 69 deliveries at once
    shim, ports = realtime_shim(n)
    for vid in range(1, n + 1):
        send(shim, vid)
    shim.send_due()
    for dst in (1, n):
        msgs = inbox_items(shim, ports, dst)
        assert [len(m) for m in msgs] == [INBOX_BATCH_MAX, n - 1 - INBOX_BATCH_MAX]
        assert [d.src for m in msgs for d in m] == [j for j in range(1, n + 1) if j != dst]
    total = n * (n - 1)
    n_msgs, seqs = events(shim, ports)
    assert seqs == list(range(total))
    assert n_msgs == -(-total // NET_EVENT_BATCH_MAX)


# --------------------------------------------------------------------------- keeping up
def statuses(shim: Shim, ports: Ports) -> list[Any]:
    from cpf.messages import decode_status

    return [decode_status(d) for k, d in ports.puts if k == shim.keys.net_status]


def test_a_fleet_that_does_not_keep_up_is_a_fault_with_a_status() -> None:
    from cpf.messages import RunState

    shim, ports = realtime_shim(3)  # h = 1 s, speed 1: now_sim = the clock
    clock = shim.clock
    assert isinstance(clock, Clock)
    clock.now = 0.9
    send(shim, 1, seq=0)  # 0.9 s after its instant: late, but within h
    assert shim.faults == [] and statuses(shim, ports) == []
    clock.now = 2.6
    send(shim, 2, seq=1)  # t = 1 s, 1.6 s late: more than h
    send(shim, 2, seq=2)  # t = 2 s, 0.6 s late: fine
    clock.now = 4.5
    send(shim, 2, seq=3)  # t = 3 s, 1.5 s late again: counted, not reported twice
    (st,) = statuses(shim, ports)
    assert st.state is RunState.BEHIND and st.vehicle == 2 and st.since == 1.0
    assert shim.faults == ["the fleet does not keep up with speed 1: vehicle 2 was 1.600 s "
                           "late (simulated) with its transmission of t = 1.000 s, more "
                           "than h = 1 s"]
    shim.close_faults()
    assert shim.faults[-1] == "vehicle 2: 2 message(s) more than h = 1 s late, the worst by 1.600 s"


def test_lateness_is_when_a_transmission_arrived_not_when_the_shim_handled_it() -> None:
    shim, ports = realtime_shim(3)
    clock = shim.clock
    assert isinstance(clock, Clock)
    raw = encode_chi(ChiMessage(Transmission(src=1, seq=1, t=1.0, chi=0.5), wall_ns=1))
    clock.now = 5.0  # a busy shim handles it 4 s late; it arrived 0.1 s after its instant
    shim.on_sample(Sample(shim.keys.chi(1), raw, len(raw), at=1.1))
    assert shim.faults == [] and statuses(shim, ports) == []


def test_what_a_vehicle_sends_of_its_outage_is_not_falling_behind() -> None:
    shim, ports = realtime_shim(3)
    clock = shim.clock
    assert isinstance(clock, Clock)
    clock.now = 5.2
    shim.rejoin_realtime(2)  # back at t = 5.2 s after an outage
    shim._frozen[3] = 1.0  # frozen since t = 1 s, not back yet
    ports.puts.clear()
    send(shim, 2, seq=2)  # t = 2 s: its catch-up, late by the outage (recorded as such)
    send(shim, 3, seq=2)  # t = 2 s from a frozen vehicle: its freeze is the fault
    shim.send_due()
    assert shim.faults == [] and statuses(shim, ports) == []
    send(shim, 2, seq=5)  # t = 5 s, 0.2 s late: caught up
    clock.now = 7.5
    send(shim, 2, seq=6)  # t = 6 s, 1.5 s late after catching up: the fleet is behind
    assert [s.vehicle for s in statuses(shim, ports)] == [2]


def test_a_pass_of_the_shims_loop_longer_than_h_is_the_shim_falling_behind() -> None:
    """The shim's own lag: a pass over what arrived together (begun when the first of it
    was taken from the queue) that takes more than h (simulated) is a fault with a
    ``behind`` status naming the shim; a shorter pass is not."""
    from cpf.messages import RunState

    shim, ports = realtime_shim(3)  # h = 1 s, speed 1
    clock = shim.clock
    assert isinstance(clock, Clock)
    clock.now = 10.0
    shim._pass_begun = 9.2  # a pass of 0.8 s: within h
    shim.realtime_pass(shim.now_sim())
    assert shim.faults == [] and statuses(shim, ports) == [] and shim._pass_begun is None
    shim._pass_begun = 8.5  # 1.5 s
    shim.realtime_pass(shim.now_sim())
    (st,) = statuses(shim, ports)
    assert st.state is RunState.BEHIND and st.vehicle is None
    assert shim.faults == ["the fleet does not keep up with speed 1: the shim was 1.500 s "
                           "late (simulated) with a pass over its queue of t = 10.000 s, more "
                           "than h = 1 s"]
    shim.close_faults()
    assert shim.faults[-1].startswith("the shim: 1 message(s) more than h = 1 s late")


def test_a_gain_design_in_a_pass_is_not_the_shim_falling_behind() -> None:
    """A topology request's gain design takes seconds of the pass; that time is not lag of
    the loop (the deliveries it holds up are counted late by their receivers)."""
    shim, ports = realtime_shim(3)
    clock = shim.clock
    assert isinstance(clock, Clock)
    clock.now = 10.0

    def slow_design(_now: float) -> None:
        clock.now += 5.0  # five wall seconds of SOCP

    shim.handle_control = slow_design  # type: ignore[method-assign,assignment]
    shim._pass_begun = 9.9
    shim.realtime_pass(shim.now_sim())
    assert shim.faults == [] and statuses(shim, ports) == []


class AnsweringPorts(Ports):
    """Ports whose probes the vehicles answer except those of ``silent``."""

    def __init__(self, inbound: Inbound, silent: frozenset[int] = frozenset()) -> None:
        super().__init__()
        self.inbound = inbound
        self.silent = silent

    def probe(self, vid: int) -> None:
        super().probe(vid)
        if vid not in self.silent:
            self.inbound.put(Ready(vid))


def probing_shim(silent: frozenset[int] = frozenset()) -> tuple[Shim, AnsweringPorts]:
    shim, _ = realtime_shim(3)
    ports = AnsweringPorts(shim.inbound, silent)
    shim.ports = ports
    return shim, ports


def test_the_realtime_start_waits_until_every_inbox_answers_its_probe() -> None:
    """A put to an inbox whose route the shim's router does not know yet is lost (across
    hosts, a vehicle's token can arrive before the route to its subscription): the shim
    probes every inbox and starts only once all answered."""
    shim, ports = probing_shim()
    shim.await_ready()
    assert sorted(ports.probes) == [1, 2, 3] and shim._unready == {}


def test_an_inbox_that_never_answers_fails_the_start_naming_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import cpf.network.shim as shim_mod

    monkeypatch.setattr(shim_mod, "READY_TIMEOUT_S", 0.3)
    shim, ports = probing_shim(silent=frozenset({2}))
    with pytest.raises(ShimError, match=r"inbox of vehicle\(s\) 2 within 0.3 s"):
        shim.await_ready()
    assert ports.probes.count(2) >= 2  # probed again every PROBE_RETRY_S
    assert ports.probes.count(1) == 1 and ports.probes.count(3) == 1


def test_a_restarted_vehicle_gets_the_clock_once_its_inbox_answers() -> None:
    from cpf.messages import Role, Start

    shim, ports = realtime_shim(3)
    shim._started = True  # the run's start went out
    alive = shim.keys.alive(Role.VEHICLE, 2)
    shim.on_departure(alive)
    shim.on_arrival(alive)
    inbox = shim.keys.inbox(2)
    assert ports.probes == [2] and not [d for k, d in ports.puts if k == inbox]
    shim.handle(Ready(2))
    sent = [decode_inbox(d) for k, d in ports.puts if k == inbox]
    assert isinstance(sent[0], Start) and len(sent) >= 2  # the clock, then the topology
    shim.handle(Ready(2))  # a late second answer changes nothing
    assert len([d for k, d in ports.puts if k == inbox]) == len(sent)


def test_a_vehicle_that_leaves_and_comes_back_before_the_start_waits_for_the_common_start(
        ) -> None:
    """Before the start there is no clock to hand over: a vehicle whose token goes and
    comes back is probed again, the start waits for its answer, and it gets the one
    start message every vehicle gets (a start of its own would carry no wall0 yet)."""
    from cpf.messages import Role

    shim, ports = probing_shim(silent=frozenset({2}))
    for vid in (1, 3):
        shim.probe(vid)
        shim.pump(0.0)  # it answered
    alive = shim.keys.alive(Role.VEHICLE, 2)
    shim.on_departure(alive)
    assert 2 in shim._unready  # still awaited
    ports.silent = frozenset()
    shim.on_arrival(alive)  # back: probed, and it answers
    shim.pump(0.0)
    assert shim._unready == {} and not shim._rejoining
    assert not [d for k, d in ports.puts if k == shim.keys.inbox(2)]  # no start of its own
