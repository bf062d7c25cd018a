"""One topology path: a live request and the same topology in a scenario give the same graph
and the same announcement (cpf.fleet.graph_for_request / graph_announcement); one gain path."""

from __future__ import annotations

from pathlib import Path

import pytest

from cpf.errors import GraphError, NoGloballyReachableVertex
from cpf.fleet import Fleet, build_fleet, compute_gains, graph_announcement, graph_for_request
from cpf.gains import restricted_gains
from cpf.graphs import TopologyError
from cpf.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]
PAPER = (ROOT / "scenarios" / "paper.toml").read_text(encoding="utf-8")
LEADER6 = (ROOT / "scenarios" / "leader6.toml").read_text(encoding="utf-8")
PAPER_TOPOLOGY = 'family = "ring"         # 2->1, 3->2, 1->3'
LEADER6_TOPOLOGY = 'family = "star"\nleader = 1'


@pytest.fixture(scope="module")
def paper() -> Fleet:
    return build_fleet(parse_scenario(PAPER))


@pytest.fixture(scope="module")
def leader6() -> Fleet:
    return build_fleet(parse_scenario(LEADER6))


def _toml(req: dict[str, object]) -> str:
    def value(v: object) -> str:
        return f'"{v}"' if isinstance(v, str) else repr(v)

    return "\n".join(f"{k} = {value(v)}" for k, v in req.items())


REQUESTS: list[dict[str, object]] = [
    {"family": "ring"},
    {"family": "biring"},
    {"family": "chain"},
    {"family": "complete"},
    {"family": "star", "leader": 2},
    {"family": "random", "p": 0.0},
    {"family": "random", "p": 0.3},
    {"family": "random", "p": 0.3, "seed": 7},
    {"family": "random", "p": 0.8, "seed": 3},
    {"family": "edges", "edges": "3->1,1->2,2->3"},
]


@pytest.mark.parametrize("req", REQUESTS, ids=[str(r) for r in REQUESTS])
def test_request_graph_is_the_scenario_graph(paper: Fleet, req: dict[str, object]) -> None:
    scn = parse_scenario(PAPER.replace(PAPER_TOPOLOGY, _toml(req)))
    assert graph_for_request(paper, req) == build_fleet(scn).graph


@pytest.mark.parametrize("seed", range(6))
def test_random_request_with_a_virtual_leader_is_the_scenario_graph(
    leader6: Fleet, seed: int
) -> None:
    """The live path used to ignore the virtual leader (and refuse most random graphs)."""
    req = {"family": "random", "p": 0.3, "seed": seed}
    scn = parse_scenario(LEADER6.replace(LEADER6_TOPOLOGY, _toml(req)))
    graph = graph_for_request(leader6, req)
    assert graph.edges == frozenset(scn.topology.edges)
    assert all(i != 1 for _, i in graph.edges)  # vehicle 1 is virtual
    assert graph.globally_reachable_vertices() == (1,)


def test_edges_alone_and_none_values(paper: Fleet) -> None:
    assert graph_for_request(paper, {"edges": "3->1,1->2,2->3"}).to_text() == "3->1,1->2,2->3"
    # the wire form leaves absent fields out; None counts as absent too
    g = graph_for_request(paper, {"family": "star", "leader": None, "p": None})
    assert g.edges == frozenset({(1, 2), (1, 3)})


@pytest.mark.parametrize(
    ("req", "key", "fragment"),
    [
        ({}, "family", "give 'edges'"),
        ({"edges": "2->1,9->2"}, "edges", "unknown vehicle id 9"),
        ({"edges": "2-1"}, "edges", "bad edge token '2-1'"),
        ({"edges": 5}, "edges", "expected a string"),
        ({"family": "hexagon"}, "family", "unknown topology family 'hexagon'"),
        ({"family": "star", "leader": 7}, "leader", "unknown vehicle id 7"),
        ({"family": "random", "p": 2.0}, "p", "probability"),
        ({"family": "random"}, "p", 'required when family = "random"'),
        ({"family": "ring", "leader": 1}, "leader", "not allowed with family = 'ring'"),
        ({"family": "ring", "colour": "red"}, "colour", "unknown key"),
        ({"family": "random", "p": 0.5, "seed": -3}, "seed", ">= 0"),
    ],
)
def test_rejected_requests_name_the_key(
    paper: Fleet, req: dict[str, object], key: str, fragment: str
) -> None:
    with pytest.raises(TopologyError) as info:
        graph_for_request(paper, req)
    assert isinstance(info.value, GraphError)
    assert info.value.key == key and fragment in info.value.message
    assert str(info.value).startswith(f"{key}: ") and "\n" not in str(info.value)


def test_request_rules_are_the_scenario_rules(paper: Fleet, leader6: Fleet) -> None:
    with pytest.raises(NoGloballyReachableVertex, match="no globally reachable vertex"):
        graph_for_request(paper, {"edges": "2->1,3->1"})
    with pytest.raises(TopologyError, match="virtual vehicle 1 cannot receive") as info:
        graph_for_request(leader6, {"family": "complete"})
    assert info.value.key == "family"
    with pytest.raises(TopologyError, match="virtual vehicle 1 cannot receive") as info:
        graph_for_request(leader6, {"edges": "1->2,2->1,2->3,2->4,2->5,2->6"})
    assert info.value.key == "edges"
    with pytest.raises(TopologyError, match="request object"):
        graph_for_request(paper, ["ring"])  # type: ignore[arg-type]


def test_announcement_is_the_scheduled_event_announcement() -> None:
    """paper-switch's [[events]] biring at t = 200 s, and the same as a live request."""
    fleet = build_fleet(parse_scenario((ROOT / "scenarios" / "paper-switch.toml").read_text()))
    (scheduled,) = fleet.scheduled
    graph = graph_for_request(fleet, {"family": "biring"})
    ann = graph_announcement(fleet.scenario, graph, scheduled.version, scheduled.t_effective)
    assert ann == scheduled


def test_restricted_gains_are_the_gain_module_formula() -> None:
    text = PAPER.replace('gains = "auto"', 'gains = "restricted"\nkc = 0.9').replace(
        PAPER_TOPOLOGY, 'family = "edges"\nedges = "2->1,3->1,1->2,3->2,1->3"'
    )
    scn = parse_scenario(text)
    graph = scn.topology.graph()
    gains = compute_gains(scn, graph)
    assert gains.Kc == restricted_gains(graph, 0.9, scn.time.h)
    assert gains.Kc == (0.9 / 20.0, 0.9 / 20.0, 0.9 / 10.0)
