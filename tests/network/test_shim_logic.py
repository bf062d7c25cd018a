"""The shim's pure helpers: topology requests and the remaining-graph report."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from cpf.agent import Telemetry, Transmission
from cpf.fleet import Fleet, build_fleet
from cpf.links import LinkContext, LinkDecision
from cpf.messages import KeyKind, RejectRecord
from cpf.network.control import remaining_graph_report, topology_request
from cpf.network.ingress import Ingress
from cpf.scenario import load_scenario
from cpf.sim import NetworkCore, TopologyRejected

ROOT = Path(__file__).resolve().parents[2]
#: The paper's fleet and a network core of it.
Paper = tuple[Fleet, NetworkCore]


@pytest.fixture(scope="module")
def paper() -> Paper:
    fleet = build_fleet(load_scenario(ROOT / "scenarios" / "paper.toml"))
    return fleet, fleet.make_core()


def test_accepted_request_holds_from_an_update_instant(paper: Paper) -> None:
    fleet, core = paper
    ann = topology_request(fleet, core, {"family": "biring"}, now=42.0)
    # the first update instant after now + h/2 = 47 s
    assert ann.version == 2 and ann.t_effective == 50.0
    assert len(ann.edges) == 6 and ann.rho < 1e-8  # complete graph on 3: rho = 0 (SOCP)
    ann = topology_request(fleet, core, {"edges": "3->1,1->2,2->3"}, now=0.0)
    assert ann.t_effective == 10.0 and abs(ann.rho - 0.5) < 1e-9  # the reversed ring


@pytest.mark.parametrize(
    ("req", "needle"),
    [
        ({"edges": "2->1,3->1"}, "no globally reachable vertex"),
        ({"edges": "2->1,9->2"}, "9"),
        ({"edges": "2-1"}, "2-1"),
        ({"edges": 5}, "string"),
        ({"family": "hexagon"}, "hexagon"),
        ({"family": "star", "leader": 7}, "7"),
        ({"family": "random", "p": 2.0}, "probability"),
        ({}, "edges"),
    ],
)
def test_rejected_requests_say_why(paper: Paper, req: dict[str, Any], needle: str) -> None:
    fleet, core = paper
    with pytest.raises(TopologyRejected, match=needle):
        topology_request(fleet, core, req, now=0.0)


def test_request_too_late_for_the_run_is_rejected(paper: Paper) -> None:
    fleet, core = paper
    with pytest.raises(TopologyRejected, match="ends"):
        topology_request(fleet, core, {"family": "biring"}, now=296.0)


def test_remaining_graph_report(paper: Paper) -> None:
    _fleet, core = paper
    # directed ring 2->1, 3->2, 1->3 without vehicle 2: edge 1->3 only, root 1
    ok, detail = remaining_graph_report(core, {2}, 0.0)
    assert ok and "(1)" in detail
    ok, detail = remaining_graph_report(core, {1, 2, 3}, 0.0)
    assert not ok and "no vehicle remains" in detail
    leader6 = build_fleet(load_scenario(ROOT / "scenarios" / "leader6.toml"))
    ok, detail = remaining_graph_report(leader6.make_core(), {1}, 0.0)
    assert not ok and "NO globally reachable vertex" in detail


# --------------------------------------------------------------------------- realtime timers
def test_due_releases_deliveries_at_their_instant_in_routing_order(paper: Paper) -> None:
    from cpf.agent import Delivery, TopologySwitch

    fleet, _ = paper
    core = fleet.make_core()
    # ring 2->1, 3->2, 1->3 with the ideal link: delay 0
    core.route(Transmission(src=1, seq=0, t=0.0, chi=1.0))
    core.route(Transmission(src=2, seq=0, t=0.0, chi=2.0))
    out = core.due(0.0)
    assert [(dst, ev.src) for dst, ev in out if isinstance(ev, Delivery)] == [(1, 2), (3, 1)]
    assert core.due(0.0) == [] and core.next_due() is None
    # a scheduled topology switch leaves at once, whatever its instant
    from cpf.network.control import topology_request

    core.schedule(topology_request(fleet, core, {"family": "biring"}, now=0.0))
    switches = [ev for _dst, ev in core.due(1.0) if isinstance(ev, TopologySwitch)]
    assert len(switches) == 3 and all(s.t_effective == 10.0 for s in switches)


def test_due_waits_for_delayed_deliveries() -> None:
    from cpf.agent import Delivery
    from cpf.messages import TopologyAnnouncement
    from cpf.sim import NetworkCore

    class Delay:
        def decide(self, src: int, dst: int, tx: Transmission,
                   ctx: LinkContext | None = None) -> tuple[LinkDecision, ...]:
            return (LinkDecision(delivered=True, delay=2.5 if dst == 1 else 0.5, chi=None),)

    ann = TopologyAnnouncement(version=1, t_effective=0.0, ids=(1, 2, 3),
                               edges=((3, 1), (3, 2)), h=10.0, kc=None, Kc=(0.1, 0.1, 0.0),
                               rho=0.5)
    core = NetworkCore(ids=(1, 2, 3), t0=0.0, t_end=100.0, h=10.0, topology=ann, link=Delay(),
                       first_sends={1: 0.0, 2: 0.0, 3: 0.0})
    core.route(Transmission(src=3, seq=0, t=10.0, chi=7.0))
    assert core.due(10.0) == []
    assert core.next_due() == 10.5
    (dst, ev), = core.due(10.5)
    assert dst == 2 and isinstance(ev, Delivery) and ev.t_deliver == 10.5
    assert core.due(12.0) == []
    assert [d for d, _ in core.due(12.5)] == [1]
    assert core.snapshot().pending_timers == 0


# --------------------------------------------------------------------------- ingress
def _ingress(paper: Paper) -> tuple[Ingress, list[RejectRecord], list[float]]:
    from cpf.messages import Keys
    from cpf.network.ingress import Bounds, RejectLog

    fleet, _ = paper
    records: list[RejectRecord] = []
    clock = [0.0]
    log = RejectLog(records.append, clock=lambda: clock[0])
    return Ingress(Keys("paper"), Bounds.of(fleet.configs), log), records, clock


def _chi(vid: int, seq: int, t: float, chi: float) -> bytes:
    from cpf.messages import ChiMessage, encode_chi

    return encode_chi(ChiMessage(Transmission(src=vid, seq=seq, t=t, chi=chi)))


def test_ingress_refuses_hostile_chi_without_changing_state(paper: Paper) -> None:
    ing, records, _clock = _ingress(paper)
    key = "cpf/paper/vehicle/1/chi"
    assert ing.accept(key, _chi(1, 0, 0.0, -5.0), now=0.0) is not None
    hostile = {
        "range": _chi(1, 1, 10.0, 1e300),            # |chi| far beyond the bound
        "time": _chi(1, 10**18, 10.0, 0.0),          # a forged sequence number: its t is
                                                     # not that transmission's instant
    }
    for reason, raw in hostile.items():
        assert ing.accept(key, raw, now=10.0) is None, reason
    assert ing.accept(key, _chi(1, 1, -50.0, 0.0), now=10.0) is None  # far from its instant
    assert ing.accept(key, _chi(1, 1, 1e12, 0.0), now=10.0) is None  # from the far future
    assert ing.accept(key, b"[" * 100_000, now=10.0) is None
    assert ing.accept("cpf/paper/vehicle/1/chi", _chi(2, 1, 10.0, 0.0), now=10.0) is None
    # none of them moved the account: the real transmission 1 is accepted
    assert ing.accept(key, _chi(1, 1, 10.0, 5.0), now=10.0) is not None
    assert ing.last[key] == 1
    by = ing.rejects.by_reason
    assert by == {"range": 1, "time": 3, "size": 1, "sender": 1}
    # at most one record per (key, reason) per second; every rejection counted
    ing.rejects.flush()
    assert sum(r.count for r in records) == 6
    # a jump beyond the window whose t is that transmission's instant is what an honest
    # vehicle sends after a stretch the receiver missed: taken up again, the gap counted
    far = 2000
    t_far = ing.bounds.send_instant(1, far)
    assert ing.accept(key, _chi(1, far, t_far, 0.0), now=t_far) is not None
    assert ing.last[key] == far and ing.tracker.missing[key] == far - 2
    assert "sequence" not in ing.rejects.by_reason


def _tm(vid: int, seq: int, t: float) -> bytes:
    from cpf.messages import encode_telemetry

    return encode_telemetry(Telemetry(vehicle_id=vid, seq=seq, t=t, update=False, xi=0.0,
                                      chi=0.0, phi=0.0, phi_dot=0.0, chi_hat=(),
                                      topology_version=0))


def test_ingress_ties_a_telemetry_seq_jump_to_its_time(paper: Paper) -> None:
    """A telemetry seq may jump beyond SEQ_WINDOW only as far as the sender's schedule
    allows between the two samples' times (Bounds.max_rate: twice one sample per
    telemetry period plus one per transmission); a forged seq far ahead of its t is
    refused and not adopted."""
    from cpf.network.ingress import SEQ_WINDOW

    ing, _records, _clock = _ingress(paper)
    key = "cpf/paper/vehicle/2/state"
    assert ing.accept(key, _tm(2, 1, 0.0), now=0.0) is not None
    # 10 s later: at most the window plus ceil(10 s x max_rate) above seq 1
    rate = ing.bounds.max_rate(2, KeyKind.STATE)
    limit = 1 + SEQ_WINDOW + math.ceil(10.0 * rate)
    assert ing.accept(key, _tm(2, limit + 1, 10.0), now=10.0) is None
    assert ing.rejects.by_reason == {"sequence": 1} and ing.last[key] == 1
    assert ing.accept(key, _tm(2, limit, 10.0), now=10.0) is not None
    assert ing.last[key] == limit and ing.tracker.missing[key] == limit - 2
    # the next sample at the same time may not jump beyond the window again
    assert ing.accept(key, _tm(2, limit + SEQ_WINDOW + 1, 10.0), now=10.0) is None
    assert ing.rejects.by_reason == {"sequence": 2}


def test_reject_log_summarises_floods(paper: Paper) -> None:
    ing, records, clock = _ingress(paper)
    key = "cpf/paper/vehicle/2/chi"
    for n in range(20_000):
        clock[0] = n * 1e-4  # 20,000 junk messages in 2 s
        ing.accept(key, b"junk", now=0.0)
    ing.rejects.flush()
    assert ing.rejects.total == 20_000
    assert len(records) <= 4  # the first, one a second, the flush
    assert sum(r.count for r in records) == 20_000
