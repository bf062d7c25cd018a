"""Tests for cpf.gains (the paper's gains, Sec. VII; SOCP (15); per-vehicle search) and the
``cpf gains`` command (cpf.commands)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cpf.commands import add_gains_parser, gains_from_graph, run_gains
from cpf.errors import CoordinationParameterError, NoGloballyReachableVertex
from cpf.gains import (
    DEFAULT_K_MAX,
    design_gains,
    per_vehicle_search,
    restricted_gains,
    socp_objective,
)
from cpf.graphs import Digraph, Family
from cpf.theory import GraphMatrices, coordination_rho, mu_eigenvalues, spectral_radius

PAPER_RING = Digraph.family(Family.RING, (1, 2, 3))
PAPER_H = 10.0


# ----------------------------------------------------------------------------- the paper


def test_paper_example_gains() -> None:
    """Sec. VII: directed ring, n = 3, h = 10 s."""
    d = design_gains(PAPER_RING, PAPER_H)
    # Paper prints k_c* = 0.6931 (4 decimals): atol 5e-5. Exact value ln 2 (y* = 1/2); the
    # SOCP is solved to ~1e-8, so ln 2 itself is matched to 1e-6.
    assert d.kc == pytest.approx(0.6931, abs=5e-5)
    assert d.kc == pytest.approx(math.log(2.0), abs=1e-6)
    assert d.y == pytest.approx(0.5, abs=1e-6)
    # Paper prints rho(E11*) = 0.5.
    assert d.rho == pytest.approx(0.5, abs=5e-5)
    # Paper prints sigma(E11*) = {0.25 +- 0.433i} (3 decimals): atol 5e-4.
    assert_allclose(
        np.sort_complex(np.array(d.eigenvalues)),
        np.sort_complex(np.array([0.25 - 0.433j, 0.25 + 0.433j])),
        rtol=0,
        atol=5e-4,
    )
    # Paper prints K_c* = 0.0693 I_3 (4 decimals): atol 5e-5.
    assert_allclose(d.Kc, [0.0693] * 3, rtol=0, atol=5e-5)
    assert d.ids == (1, 2, 3)
    assert d.edges == "2->1,3->2,1->3"


def test_paper_example_json_fields() -> None:
    data = json.loads(json.dumps(design_gains(PAPER_RING, PAPER_H).to_json_dict()))
    for key in ("kc", "y", "rho", "eigenvalues", "Kc", "ids", "h", "k_max", "edges"):
        assert key in data
    assert data["ids"] == [1, 2, 3]
    assert data["h"] == PAPER_H and data["k_max"] == DEFAULT_K_MAX
    assert data["edges"] == "2->1,3->2,1->3"
    assert len(data["eigenvalues"]) == 2 and all(len(p) == 2 for p in data["eigenvalues"])
    # Paper: 0.25 +- 0.433i (3 decimals).
    assert_allclose(sorted(p[1] for p in data["eigenvalues"]), [-0.433, 0.433], atol=5e-4)


# ----------------------------------------------------------------------------- closed forms


@pytest.mark.parametrize("family", [Family.STAR, Family.CHAIN])
def test_tree_graphs_hit_k_max(family: Family) -> None:
    """Star/chain: every mu_i = 1, so y* = 1, k_c* = k_max and rho = e^{-k_max} exactly."""
    for n in (2, 4, 8):
        g = Digraph.family(family, range(1, n + 1))
        for k_max in (DEFAULT_K_MAX, 2.0):
            d = design_gains(g, 0.5, k_max)
            assert d.y == pytest.approx(1.0, abs=1e-6)  # SOCP accuracy ~1e-8
            assert d.kc == k_max
            assert d.y_applied == pytest.approx(1.0 - math.exp(-k_max), rel=1e-14)
            # Blockwise spectrum of a triangular similarity: exact to rounding.
            assert d.rho == pytest.approx(math.exp(-k_max), rel=1e-12)
            assert d.Kc[0] == 0.0  # root / leader (d = 0) gets k_c = 0, as in the paper


@pytest.mark.parametrize("n", [2, 3, 5, 7])
def test_complete_graph_is_deadbeat(n: int) -> None:
    """Complete graph: mu_i = n/(n-1), so y* = (n-1)/n, k_c* = ln n and E11* = 0."""
    d = design_gains(Digraph.family(Family.COMPLETE, range(1, n + 1)), 1.0)
    # SOCP tolerance ~1e-8 on y; rho = |1 - y mu| is then ~1e-8.
    assert d.y == pytest.approx((n - 1) / n, abs=1e-6)
    assert d.kc == pytest.approx(math.log(n), abs=1e-5)
    assert d.rho < 1e-6


def test_restricted_gain_form_and_rho_consistency() -> None:
    g = Digraph.from_text(None, "2->1,3->1,1->2,1->3,2->3,3->4")
    d = design_gains(g, 2.5)
    degrees = [2, 1, 2, 1]
    assert_allclose(d.Kc, [d.kc / (2.5 * di) for di in degrees], rtol=1e-15, atol=0)
    assert restricted_gains(g, d.kc, 2.5) == d.Kc
    # rho recomputed via the public wrapper and by plain eigvals of E11: rounding only.
    assert coordination_rho(g, d.Kc, 2.5) == pytest.approx(d.rho, abs=1e-12)
    from cpf.theory import e11

    assert spectral_radius(e11(g, d.Kc, 2.5)) == pytest.approx(d.rho, abs=1e-9)
    # Straight-line property: sigma(E11(y)) = 1 - y mu with the applied y.
    mu = mu_eigenvalues(GraphMatrices.of(g))
    assert socp_objective(mu, d.y_applied) == pytest.approx(d.rho, abs=1e-12)


def test_design_refusals() -> None:
    with pytest.raises(NoGloballyReachableVertex, match="no globally reachable vertex"):
        design_gains(Digraph.from_text(None, "1->2,2->1,3->4,4->3"), 1.0)
    for h in (0.0, -2.0, float("nan")):
        with pytest.raises(CoordinationParameterError, match="h"):
            design_gains(PAPER_RING, h)
    for k_max in (0.0, -1.0, float("inf")):
        with pytest.raises(CoordinationParameterError, match="k_max"):
            design_gains(PAPER_RING, 1.0, k_max)


# ----------------------------------------------------------------------------- SOCP vs grid


def _random_graphs(seed: int, count: int) -> list[Digraph]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        n = int(rng.integers(2, 9))
        out.append(
            Digraph.family(Family.RANDOM, range(1, n + 1), rng=rng, p=float(rng.uniform(0, 0.7)))
        )
    return out


@pytest.mark.slow
def test_socp_beats_brute_force_grid() -> None:
    """(15) solved by cvxpy is at least as good as a fine grid over y in [0, 1]."""
    grid = np.linspace(0.0, 1.0, 2001)
    checked_direct = 0
    for g in _random_graphs(2024, 30):
        d = design_gains(g, 1.0)
        m = GraphMatrices.of(g)
        mu = mu_eigenvalues(m)
        grid_best = min(socp_objective(mu, y) for y in grid)
        # The SOCP optimum t* (solver tolerance ~1e-8) cannot exceed the grid minimum.
        assert d.socp_value <= grid_best + 1e-6
        assert socp_objective(mu, d.y) <= grid_best + 1e-6
        # Independent check of (14) == (15): grid on rho(E11(y)) from plain eigvals of the
        # matrix I - y G D^+ F, where that is reliable (well-conditioned eigenvectors).
        gdf = m.G @ m.D_plus @ m.F
        if np.linalg.cond(np.linalg.eig(gdf)[1]) < 1e6:
            eye = np.eye(g.n - 1)
            direct_best = min(spectral_radius(eye - y * gdf) for y in grid)
            assert d.socp_value <= direct_best + 1e-6
            checked_direct += 1
    assert checked_direct >= 10


# ----------------------------------------------------------------------------- per vehicle


@pytest.mark.slow
def test_per_vehicle_never_worse_and_consistent() -> None:
    for seed, g in enumerate(_random_graphs(77, 6)):
        r = per_vehicle_search(g, 1.5, np.random.default_rng(seed), restarts=3)
        assert r.rho_per_vehicle <= r.rho_restricted + 1e-12
        assert r.improved == (r.rho_per_vehicle < r.rho_restricted - 1e-9)
        # The reported gains reproduce the reported rho through the public wrapper.
        assert coordination_rho(g, r.kc, 1.5) == pytest.approx(r.rho_per_vehicle, abs=1e-12)
        assert r.rho_restricted == pytest.approx(design_gains(g, 1.5).rho, abs=1e-12)
        degrees = g.degrees
        for k, di in zip(r.kc, degrees, strict=True):
            if di == 0:
                assert k == 0.0
            else:  # inside the exponent box a_i = k_ci d_i h in [1e-4, k_max]
                assert 1e-4 * (1 - 1e-12) <= k * di * 1.5 <= DEFAULT_K_MAX * (1 + 1e-12)


@pytest.mark.slow
def test_per_vehicle_is_deterministic_for_a_seed() -> None:
    g = _random_graphs(5, 1)[0]
    a = per_vehicle_search(g, 2.0, np.random.default_rng(42), restarts=2)
    b = per_vehicle_search(g, 2.0, np.random.default_rng(42), restarts=2)
    assert a == b
    assert a.to_json_dict() == json.loads(json.dumps(b.to_json_dict()))


def test_per_vehicle_beats_restricted_on_the_paper_ring() -> None:
    """The restricted form is not optimal for (13) on the directed ring.

    Witness (independent of the search): silencing vehicle 2's gain turns the ring into the
    chain 2 -> 1 -> 3 with exponent a = k_max, whose E11 eigenvalues are close to e^{-a}, far
    below the restricted 0.5. The search must find something at least that good in spirit
    (well below 0.5).
    """
    witness = [DEFAULT_K_MAX / PAPER_H, 1e-4 / PAPER_H, DEFAULT_K_MAX / PAPER_H]
    assert coordination_rho(PAPER_RING, witness, PAPER_H) < 0.05
    r = per_vehicle_search(PAPER_RING, PAPER_H, np.random.default_rng(0), restarts=2)
    assert r.rho_restricted == pytest.approx(0.5, abs=1e-9)
    assert r.improved
    assert r.rho_per_vehicle < 0.05


def test_per_vehicle_refusals() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(CoordinationParameterError, match="restarts"):
        per_vehicle_search(PAPER_RING, 1.0, rng, restarts=-1)
    with pytest.raises(CoordinationParameterError, match="exponent_bounds"):
        per_vehicle_search(PAPER_RING, 1.0, rng, exponent_bounds=(1.0, 0.5))
    with pytest.raises(NoGloballyReachableVertex):
        per_vehicle_search(Digraph.from_text(None, "1->3,2->3"), 1.0, rng)


# ----------------------------------------------------------------------------- CLI


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="cpf")
    add_gains_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    assert args.func is run_gains
    return run_gains(args)


def test_cli_ring_json(capsys: pytest.CaptureFixture[str]) -> None:
    rc = _run(["gains", "--topology", "ring", "--vehicles", "3", "--period", "10", "--json"])
    out = capsys.readouterr()
    assert rc == 0 and out.err == ""
    data = json.loads(out.out)
    assert data["kc"] == pytest.approx(0.6931, abs=5e-5)  # paper, 4 decimals
    assert data["rho"] == pytest.approx(0.5, abs=5e-5)
    assert data["ids"] == [1, 2, 3]
    assert data["edges"] == "2->1,3->2,1->3"
    assert_allclose(data["Kc"], [0.0693] * 3, atol=5e-5)  # paper, 4 decimals
    assert "per_vehicle" not in data


def test_cli_edges_form_matches_topology(capsys: pytest.CaptureFixture[str]) -> None:
    rc = _run(["gains", "--edges", "2->1, 3->2, 1->3", "--period", "10", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert data == gains_from_graph(PAPER_RING, 10.0, DEFAULT_K_MAX, False, None)


def test_cli_table_and_per_vehicle(capsys: pytest.CaptureFixture[str]) -> None:
    rc = _run(["gains", "--topology", "leader", "--vehicles", "4", "--period", "2"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "rho(E11*)" in out and "K_c*" in out and "1->2" in out
    rc = _run(["gains", "--edges", "2->1,3->2,1->3", "--period", "10", "--per-vehicle", "--json"])
    data = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert data["per_vehicle"]["rho_per_vehicle"] <= data["per_vehicle"]["rho_restricted"]


def test_cli_no_globally_reachable_vertex(capsys: pytest.CaptureFixture[str]) -> None:
    rc = _run(["gains", "--edges", "1->2,2->1,3->4,4->3", "--period", "1"])
    err = capsys.readouterr().err
    assert rc == 3
    assert err.startswith("cpf gains: error: ") and err.count("\n") == 1
    assert "no globally reachable vertex" in err
    # --vehicles adds an isolated vehicle 3 to a two-vehicle cycle.
    rc = _run(["gains", "--edges", "1->2,2->1", "--vehicles", "3", "--period", "1"])
    assert rc == 3 and "no globally reachable vertex" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--edges", "2-1", "--period", "1"], "'2-1'"),
        (["--edges", "2->1,1->2"], "--period"),
        (["--topology", "hypercube", "--vehicles", "3", "--period", "1"], "biring"),
        (["--topology", "ring", "--period", "1"], "--vehicles"),
        (["--topology", "ring", "--vehicles", "3", "--period", "-1"], "h"),
        (["--topology", "ring", "--vehicles", "3", "--period", "1", "--k-max", "0"], "k_max"),
        (["--edges", "2->1,5->2", "--vehicles", "3", "--period", "1"], "unknown vehicle id 5"),
        (["--period", "1"], "--topology"),
    ],
)
def test_cli_bad_input(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc = _run(["gains", *argv])
    err = capsys.readouterr().err
    assert rc == 2
    assert err.startswith("cpf gains: error: ") and err.count("\n") == 1
    assert needle in err


def test_gains_module_is_pure() -> None:
    """The SOCP and the search only: the command line lives in cpf.commands."""
    import cpf.gains

    for name in ("add_gains_parser", "run_gains", "graph_from_args", "gains_from_graph"):
        assert not hasattr(cpf.gains, name)
    assert "argparse" not in vars(cpf.gains)


def test_the_cli_parser_names_the_default_cap_and_imports_no_scipy() -> None:
    import subprocess
    import sys

    from cpf.commands import K_MAX_HELP

    assert K_MAX_HELP == f"{DEFAULT_K_MAX:g}"
    code = ("import sys; from cpf.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('scipy', 'cvxpy', 'cpf.gains') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"  # every cpf command builds the parser: it must stay light
