"""The shim's pure helpers: topology requests and the remaining-graph report."""

from __future__ import annotations

from pathlib import Path

import pytest

from cpf.fleet import build_fleet
from cpf.network.shim import remaining_graph_report, topology_request
from cpf.scenario import load_scenario
from cpf.sim import TopologyRejected

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def paper():  # type: ignore[no-untyped-def]
    fleet = build_fleet(load_scenario(ROOT / "scenarios" / "paper.toml"))
    return fleet, fleet.make_core()


def test_accepted_request_holds_from_an_update_instant(paper) -> None:  # type: ignore[no-untyped-def]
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
def test_rejected_requests_say_why(paper, req: dict, needle: str) -> None:  # type: ignore[no-untyped-def,type-arg]
    fleet, core = paper
    with pytest.raises(TopologyRejected, match=needle):
        topology_request(fleet, core, req, now=0.0)


def test_request_too_late_for_the_run_is_rejected(paper) -> None:  # type: ignore[no-untyped-def]
    fleet, core = paper
    with pytest.raises(TopologyRejected, match="ends"):
        topology_request(fleet, core, {"family": "biring"}, now=296.0)


def test_remaining_graph_report(paper) -> None:  # type: ignore[no-untyped-def]
    _fleet, core = paper
    # directed ring 2->1, 3->2, 1->3 without vehicle 2: edge 1->3 only, root 1
    ok, detail = remaining_graph_report(core, {2}, 0.0)
    assert ok and "(1)" in detail
    ok, detail = remaining_graph_report(core, {1, 2, 3}, 0.0)
    assert not ok and "no vehicle remains" in detail
    leader6 = build_fleet(load_scenario(ROOT / "scenarios" / "leader6.toml"))
    ok, detail = remaining_graph_report(leader6.make_core(), {1}, 0.0)
    assert not ok and "NO globally reachable vertex" in detail
