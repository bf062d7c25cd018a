"""Tests for cpf.graphs: parsing, families, matrices, reachability, L = F G."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from cpf.errors import GraphError, NoGloballyReachableVertex
from cpf.graphs import Digraph, Family, factor_laplacian, parse_edges

# ----------------------------------------------------------------------------- parsing


def test_parse_edges_paper_example_and_whitespace() -> None:
    assert parse_edges("2->1,3->2,1->3") == ((2, 1), (3, 2), (1, 3))
    assert parse_edges("  2 -> 1 ,3->2 ,\t1 ->3 ") == ((2, 1), (3, 2), (1, 3))
    assert parse_edges("") == ()
    assert parse_edges("   ") == ()


@pytest.mark.parametrize(
    "text, token",
    [
        ("2-1,3->2", "2-1"),
        ("2->1,,3->2", ""),
        ("a->1", "a->1"),
        ("2->1,3->", "3->"),
        ("1->2->3", "1->2->3"),
    ],
)
def test_parse_edges_names_bad_token(text: str, token: str) -> None:
    with pytest.raises(GraphError, match="bad edge token") as info:
        parse_edges(text)
    assert repr(token) in str(info.value)


def test_parse_edges_rejects_duplicates_and_zero_ids() -> None:
    with pytest.raises(GraphError, match="more than once"):
        parse_edges("2->1, 2->1")
    with pytest.raises(GraphError, match="positive"):
        parse_edges("0->1")


def test_family_parse_aliases_and_error() -> None:
    assert Family.parse("ring") is Family.RING
    assert Family.parse("Bidirectional-Ring") is Family.BIRING
    assert Family.parse("bidirectional_ring") is Family.BIRING
    assert Family.parse("leader") is Family.STAR
    assert Family.parse(" Complete ") is Family.COMPLETE
    assert Family.parse("directed ring") is Family.RING
    with pytest.raises(GraphError) as info:
        Family.parse("hypercube")
    message = str(info.value)
    assert "'hypercube'" in message
    for family in Family:
        assert family.value in message


# ----------------------------------------------------------------------------- validation


def test_digraph_validation() -> None:
    with pytest.raises(GraphError, match="unknown vehicle id 4"):
        Digraph((1, 2, 3), frozenset({(4, 1)}))
    with pytest.raises(GraphError, match="self-loop"):
        Digraph((1, 2), frozenset({(2, 2)}))
    with pytest.raises(GraphError, match="duplicate"):
        Digraph((1, 1, 2), frozenset())
    with pytest.raises(GraphError, match="not positive"):
        Digraph((0, 1), frozenset())
    with pytest.raises(GraphError, match="not an integer"):
        Digraph((True, 2), frozenset())
    with pytest.raises(GraphError, match="at least one"):
        Digraph((), frozenset())
    with pytest.raises(GraphError, match="unknown vehicle id 7"):
        Digraph.from_text((1, 2, 3), "2->1, 7->2")


def test_ids_are_sorted_and_text_round_trips() -> None:
    g = Digraph((3, 1, 2), frozenset({(2, 1), (3, 2), (1, 3)}))
    assert g.ids == (1, 2, 3)
    assert g.to_text() == "2->1,3->2,1->3"
    assert Digraph.from_text(None, g.to_text()) == g
    assert Digraph.from_text((1, 2, 3, 4), "2->1").ids == (1, 2, 3, 4)
    with pytest.raises(GraphError, match="infer"):
        Digraph.from_text(None, "")


# ----------------------------------------------------------------------------- families


def test_directed_ring_is_the_paper_example() -> None:
    ring = Digraph.family(Family.RING, (1, 2, 3))
    assert ring.edges == frozenset({(2, 1), (3, 2), (1, 3)})
    assert ring == Digraph.from_text((1, 2, 3), "2->1,3->2,1->3")
    assert ring.neighbors(1) == (2,)
    assert ring.neighbors(3) == (1,)
    # a_ij = 1 when i receives from j (row = receiver).
    assert_array_equal(ring.A, [[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    assert_array_equal(ring.D, np.eye(3))
    assert_array_equal(ring.L, [[1, -1, 0], [0, 1, -1], [-1, 0, 1]])
    assert_array_equal(ring.D_plus, np.eye(3))


def test_ring_on_non_contiguous_ids() -> None:
    ring = Digraph.family(Family.RING, (9, 2, 5))
    assert ring.ids == (2, 5, 9)
    assert ring.edges == frozenset({(5, 2), (9, 5), (2, 9)})
    assert ring.index(9) == 2
    with pytest.raises(GraphError, match="unknown vehicle id 4"):
        ring.index(4)


def test_chain_matrices_by_hand() -> None:
    chain = Digraph.family(Family.CHAIN, (1, 2, 3))
    assert chain.edges == frozenset({(1, 2), (2, 3)})
    assert_array_equal(chain.A, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert_array_equal(chain.D, np.diag([0, 1, 1]))
    assert_array_equal(chain.L, [[0, 0, 0], [-1, 1, 0], [0, -1, 1]])
    assert_array_equal(chain.D_plus, np.diag([0, 1, 1]))
    assert chain.neighbors(1) == ()


def test_star_with_leader_by_hand() -> None:
    star = Digraph.family(Family.STAR, (1, 2, 3), leader=2)
    assert star.edges == frozenset({(2, 1), (2, 3)})
    assert_array_equal(star.A, [[0, 1, 0], [0, 0, 0], [0, 1, 0]])
    assert_array_equal(star.D, np.diag([1, 0, 1]))
    assert_array_equal(star.D_plus, np.diag([1, 0, 1]))
    assert Digraph.family(Family.STAR, (4, 5, 6)).edges == frozenset({(4, 5), (4, 6)})
    with pytest.raises(GraphError, match="leader 7"):
        Digraph.family(Family.STAR, (1, 2, 3), leader=7)
    with pytest.raises(GraphError, match="star"):
        Digraph.family(Family.RING, (1, 2, 3), leader=1)


def test_biring_and_complete_by_hand() -> None:
    biring = Digraph.family(Family.BIRING, (1, 2, 3, 4))
    assert_array_equal(biring.A, [[0, 1, 0, 1], [1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]])
    assert_array_equal(biring.D, 2 * np.eye(4))
    assert_allclose(
        biring.D_plus, 0.5 * np.eye(4), rtol=0, atol=0
    )  # exact: 1/2 is a binary fraction
    assert Digraph.family(Family.BIRING, (1, 2)).edges == frozenset({(1, 2), (2, 1)})
    complete = Digraph.family(Family.COMPLETE, (1, 2, 3))
    assert_array_equal(complete.A, np.ones((3, 3)) - np.eye(3))
    assert_array_equal(complete.L, 3 * np.eye(3) - np.ones((3, 3)))


def test_families_need_two_vehicles() -> None:
    with pytest.raises(GraphError, match="at least 2"):
        Digraph.family(Family.RING, (1,))


def test_random_family_is_seeded_and_globally_reachable() -> None:
    with pytest.raises(GraphError, match="Generator"):
        Digraph.family(Family.RANDOM, (1, 2, 3))
    with pytest.raises(GraphError, match=r"\[0, 1\]"):
        Digraph.family(Family.RANDOM, (1, 2, 3), rng=np.random.default_rng(0), p=1.5)
    for seed in range(50):
        n = 2 + seed % 7
        a = Digraph.family(Family.RANDOM, range(1, n + 1), rng=np.random.default_rng(seed))
        b = Digraph.family(Family.RANDOM, range(1, n + 1), rng=np.random.default_rng(seed))
        assert a == b
        assert a.has_globally_reachable_vertex()
        # p = 0: only the edges added for reachability, i.e. a spanning tree (n - 1 edges).
        tree = Digraph.family(
            Family.RANDOM, range(1, n + 1), rng=np.random.default_rng(seed), p=0.0
        )
        assert len(tree.edges) == n - 1
        assert len(tree.globally_reachable_vertices()) == 1
    seeds = {
        Digraph.family(Family.RANDOM, range(1, 7), rng=np.random.default_rng(s)).edges
        for s in range(10)
    }
    assert len(seeds) > 1


# ----------------------------------------------------------------------------- reachability


def test_globally_reachable_vertices_of_families() -> None:
    ids = (1, 2, 3, 4)
    assert Digraph.family(Family.RING, ids).globally_reachable_vertices() == ids
    assert Digraph.family(Family.BIRING, ids).globally_reachable_vertices() == ids
    assert Digraph.family(Family.COMPLETE, ids).globally_reachable_vertices() == ids
    assert Digraph.family(Family.CHAIN, ids).globally_reachable_vertices() == (1,)
    assert Digraph.family(Family.STAR, ids, leader=3).globally_reachable_vertices() == (3,)
    # 1 <-> 2 is a cycle informed by 3: only 3 reaches everyone.
    assert Digraph.from_text(None, "3->1,1->2,2->1").globally_reachable_vertices() == (3,)


def test_two_components_refused() -> None:
    g = Digraph.from_text(None, "1->2,2->1,3->4,4->3")
    assert not g.has_globally_reachable_vertex()
    assert g.root_groups() == ((1, 2), (3, 4))
    with pytest.raises(NoGloballyReachableVertex, match="no globally reachable vertex") as info:
        g.require_globally_reachable()
    assert "2->1" in str(info.value)  # names the graph
    assert "{1, 2}" in str(info.value) and "{3, 4}" in str(info.value)


def test_two_uninformed_vehicles_refused() -> None:
    # Vehicles 1 and 2 receive from nobody; 3 receives from both: neither 1 nor 2 reaches the
    # other.
    g = Digraph.from_text(None, "1->3,2->3")
    assert g.globally_reachable_vertices() == ()
    assert g.root_groups() == ((1,), (2,))
    with pytest.raises(NoGloballyReachableVertex, match="no globally reachable vertex"):
        g.require_globally_reachable()
    # An isolated vehicle is its own root group.
    isolated = Digraph.from_text((1, 2, 3), "2->1,1->2")
    assert not isolated.has_globally_reachable_vertex()


def test_reachability_agrees_with_laplacian_rank() -> None:
    """Globally reachable vertex <=> rank L = n - 1, on arbitrary (unrepaired) random digraphs."""
    rng = np.random.default_rng(20240611)
    counts = {True: 0, False: 0}
    for _ in range(300):
        n = int(rng.integers(2, 8))
        p = float(rng.uniform(0.05, 0.5))
        mask = (rng.random((n, n)) < p) & ~np.eye(n, dtype=bool)
        edges = frozenset((j + 1, i + 1) for i, j in zip(*np.nonzero(mask), strict=True))
        g = Digraph(tuple(range(1, n + 1)), edges)
        has = g.has_globally_reachable_vertex()
        assert has == (np.linalg.matrix_rank(g.L) == n - 1)
        counts[has] += 1
        assert (len(g.root_groups()) == 1) == has
    assert counts[True] > 20 and counts[False] > 20  # both branches were exercised


# ----------------------------------------------------------------------------- L = F G


@pytest.mark.parametrize("family", list(Family))
def test_factor_laplacian_properties(family: Family) -> None:
    rng = np.random.default_rng(7)
    for n in range(2, 8):
        g = Digraph.family(family, range(1, n + 1), rng=rng)
        F, G = factor_laplacian(g.L)
        assert F.shape == (n, n - 1) and G.shape == (n - 1, n)
        # Integer matrices: the product is exact.
        assert_array_equal(F @ G, g.L)
        assert_array_equal(G @ np.ones(n), np.zeros(n - 1))
        assert np.linalg.matrix_rank(F) == n - 1
        assert np.linalg.matrix_rank(G) == n - 1


def test_factor_laplacian_refuses() -> None:
    g = Digraph.from_text(None, "1->2,2->1,3->4,4->3")
    with pytest.raises(NoGloballyReachableVertex, match="rank L"):
        factor_laplacian(g.L)
    with pytest.raises(GraphError, match="sum to zero"):
        factor_laplacian(np.eye(3))
    with pytest.raises(GraphError, match="square"):
        factor_laplacian(np.zeros((2, 3)))


# ----------------------------------------------------------------------------- one edge parser


def test_parse_edge_and_known_ids() -> None:
    from cpf.graphs import MAX_VEHICLE_ID, parse_edge

    assert parse_edge(" 12 -> 3 ") == (12, 3)
    assert parse_edge("2->1", (1, 2)) == (2, 1)
    with pytest.raises(GraphError, match=r"unknown vehicle id 9 in edge 9->1; vehicle ids: 1, 2"):
        parse_edge("9->1", (1, 2))
    with pytest.raises(GraphError, match="self-loop 1->1"):
        parse_edge("1->1")
    with pytest.raises(GraphError, match="an edge like"):
        parse_edge("2->1,3->2")
    with pytest.raises(GraphError, match="bad edge token '-1->2'"):
        parse_edge("-1->2")
    with pytest.raises(GraphError, match="positive"):
        parse_edge("0->2")
    with pytest.raises(GraphError, match="expected an edge"):
        parse_edge(21)  # type: ignore[arg-type]
    assert parse_edge(f"{MAX_VEHICLE_ID}->1") == (MAX_VEHICLE_ID, 1)
    with pytest.raises(GraphError, match="at most"):
        parse_edge(f"{MAX_VEHICLE_ID + 1}->1")
    assert parse_edges("0002->1") == ((2, 1),)  # leading zeros are not digits of size


def test_parse_edges_bounded_cost_and_message() -> None:
    # 5000 digits: int() would refuse the string (and would cost); the message stays short
    with pytest.raises(GraphError, match="at most") as info:
        parse_edges("2->1," + "9" * 5000 + "->1")
    assert len(str(info.value)) < 200
    with pytest.raises(GraphError, match="expected a string"):
        parse_edges(None)  # type: ignore[arg-type]
    with pytest.raises(GraphError, match=r"unknown vehicle id 4 in edge 4->3"):
        parse_edges("2->1,4->3", range(1, 4))
    with pytest.raises(GraphError, match="duplicate edge 2->1"):
        parse_edges("2->1, 2 -> 1")
    many = ",".join(f"{k + 1}->{k}" for k in range(1, 20_000))
    assert len(parse_edges(many)) == 19_999


# ----------------------------------------------------------------------------- linear reachability


@pytest.mark.slow
def test_reachability_is_linear_on_large_graphs() -> None:
    import time

    t = time.perf_counter()
    n = 20_000
    chain = Digraph.family(Family.CHAIN, range(1, n + 1))
    ring = Digraph.family(Family.RING, range(1, n + 1))
    assert chain.globally_reachable_vertices() == (1,)
    assert len(ring.globally_reachable_vertices()) == n
    cut = frozenset((k, k + 1) for k in range(1, n) if k != n // 2)
    split = Digraph(tuple(range(1, n + 1)), cut)
    assert split.root_groups() == ((1,), (n // 2 + 1,))
    rnd = Digraph.family(Family.RANDOM, range(1, 2001), rng=np.random.default_rng(1), p=0.0)
    assert len(rnd.edges) == 1999 and rnd.has_globally_reachable_vertex()
    assert time.perf_counter() - t < 10.0  # quadratic algorithms take minutes here


# ----------------------------------------------------------------------------- random, no input


def test_random_family_with_a_vertex_that_cannot_receive() -> None:
    for seed in range(30):
        g = Digraph.family(Family.RANDOM, range(1, 7), rng=np.random.default_rng(seed), p=0.3,
                           no_input=(4,))
        assert all(i != 4 for _, i in g.edges)
        assert 4 in g.globally_reachable_vertices()
    with pytest.raises(NoGloballyReachableVertex):
        Digraph.family(Family.RANDOM, (1, 2, 3), rng=np.random.default_rng(0), no_input=(1, 2))
    with pytest.raises(GraphError, match="only applies to the random family"):
        Digraph.family(Family.STAR, (1, 2, 3), no_input=(1,))
    with pytest.raises(GraphError, match="not one of the ids"):
        Digraph.family(Family.RANDOM, (1, 2, 3), rng=np.random.default_rng(0), no_input=(7,))


# ----------------------------------------------------------------------------- topology specs


def test_graph_spec_families_and_defaults() -> None:
    from cpf.graphs import GraphSpec, topology_graph

    ids = (1, 2, 3)
    assert topology_graph({"family": "ring"}, ids) == Digraph.family(Family.RING, ids)
    assert topology_graph({"family": "Bidirectional Ring"}, ids) == Digraph.family(
        Family.BIRING, ids)
    assert topology_graph({"family": "star", "leader": 2}, ids).edges == {(2, 1), (2, 3)}
    spec = GraphSpec.parse({"family": "edges", "edges": "2->1, 3->2,1->3"})
    assert spec.family is None and spec.name == "edges" and spec.edges == ((2, 1), (3, 2), (1, 3))
    assert spec.build(ids) == Digraph.family(Family.RING, ids)
    rnd = GraphSpec.parse({"family": "random", "p": 0.25}, default_seed=9)
    assert (rnd.p, rnd.seed) == (0.25, 9)
    assert rnd.build(ids) == Digraph.family(Family.RANDOM, ids, rng=np.random.default_rng(9),
                                            p=0.25)
    # one vehicle: every family is the empty graph (the vehicle is trivially a root)
    assert topology_graph({"family": "complete"}, (5,)).edges == frozenset()


@pytest.mark.parametrize(
    ("raw", "key", "fragment"),
    [
        ({}, "family", "required key is missing; expected one of 'ring'"),
        ({"edges": "2->1"}, "family", 'add family = "edges"'),
        ({"family": 3}, "family", "expected a string, found integer 3"),
        ({"family": "tree"}, "family", "'random', 'edges' (aliases:"),
        ({"family": "ring", "edges": "2->1"}, "edges", "not allowed with family = 'ring'"),
        ({"family": "star", "p": 0.5}, "p", "not allowed with family = 'star'"),
        ({"family": "ring", "colour": 1}, "colour", "unknown key 'colour'; allowed keys: family"),
        ({"family": "edges"}, "edges", "required"),
        ({"family": "edges", "edges": 5}, "edges", "expected a string"),
        ({"family": "edges", "edges": "2>1"}, "edges", "bad edge token '2>1'"),
        ({"family": "edges", "edges": "2->1,4->3"}, "edges", "unknown vehicle id 4"),
        ({"family": "edges", "edges": "2->1,1->2"}, "edges", "no globally reachable vertex"),
        ({"family": "edges", "edges": ""}, "edges", "(no edges)"),
        ({"family": "star", "leader": 9}, "leader", "unknown vehicle id 9; vehicle ids: 1, 2, 3"),
        ({"family": "star", "leader": True}, "leader", "expected an integer, found boolean"),
        ({"family": "star", "leader": 10**400}, "leader", "<= 2147483647"),
        ({"family": "random"}, "p", "required"),
        ({"family": "random", "p": float("nan")}, "p", "probability"),
        ({"family": "random", "p": 10**400}, "p", "probability"),
        ({"family": "random", "p": "0.5"}, "p", "expected a number"),
        ({"family": "random", "p": 0.5, "seed": -1}, "seed", ">= 0"),
        ({"family": "random", "p": 0.5, "seed": 2**64}, "seed", "<= 18446744073709551615"),
        ({"family": "complete"}, "family", "virtual vehicle 1 cannot receive"),
        ({"family": "edges", "edges": "2->1,1->3"}, "edges", "virtual vehicle 1 cannot receive"),
    ],
)
def test_graph_spec_refusals(raw: dict[str, object], key: str, fragment: str) -> None:
    from cpf.graphs import TopologyError, topology_graph

    virtual = (1,) if "virtual" in fragment else ()
    with pytest.raises(TopologyError) as info:
        topology_graph(raw, (1, 2, 3), no_input=virtual)
    assert info.value.key == key, str(info.value)
    assert fragment in info.value.message, info.value.message
    assert str(info.value) == f"{key}: {info.value.message}"
    assert "\n" not in str(info.value)


def test_unreachable_spec_is_a_no_globally_reachable_vertex_error() -> None:
    from cpf.graphs import TopologyUnreachable, topology_graph

    with pytest.raises(NoGloballyReachableVertex) as info:
        topology_graph({"family": "edges", "edges": "2->1,3->1"}, (1, 2, 3))
    assert isinstance(info.value, TopologyUnreachable)
    assert "{2}; {3}" in str(info.value)  # the groups nobody informs
    with pytest.raises(TopologyUnreachable, match="2 virtual vehicles"):
        topology_graph({"family": "random", "p": 0.5}, (1, 2, 3), no_input=(1, 2))
