"""Tests for cpf.scenario: the paper's scenario, leader6, and every kind of refusal."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cpf.errors import ScenarioError
from cpf.graphs import Family
from cpf.scenario import (
    ArcSpec,
    Compensation,
    GainMode,
    LineSpec,
    PathPreset,
    Scenario,
    SegmentType,
    TimeMode,
    load_scenario,
    parse_scenario,
    scenario_to_dict,
    u_path_spec,
)

REPO = Path(__file__).resolve().parents[2]
PAPER_PATH = REPO / "scenarios" / "paper.toml"
LEADER6_PATH = REPO / "scenarios" / "leader6.toml"
PAPER = PAPER_PATH.read_text(encoding="utf-8")

# Exact decimal literals in the file are parsed to the nearest double; derived values
# (radians, arc end points) carry a few ulps of rounding: 1e-12 absolute is ample.
TOL = 1e-12


def edit(old: str, new: str, text: str = PAPER) -> str:
    """``text`` with the single occurrence of ``old`` replaced (fails if not exactly one)."""
    assert text.count(old) == 1, f"{old!r} occurs {text.count(old)} times"
    return text.replace(old, new)


def refused(text: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(text)
    return info.value


# --------------------------------------------------------------------------- paper.toml


def test_paper_scenario_values() -> None:
    scn = load_scenario(PAPER_PATH)
    assert scn.schema == 1
    assert scn.fleet == "paper"
    assert scn.seed == 1
    assert scn.source_path == str(PAPER_PATH)
    assert scn.source_text == PAPER
    # Sec. VII: h = 10 s; docs/paper-example.md: dt, duration, telemetry.
    assert (scn.time.t0, scn.time.duration, scn.time.dt, scn.time.h) == (0.0, 300.0, 0.05, 10.0)
    assert scn.time.telemetry_period == 1.0
    assert scn.time.t_end == 300.0
    assert scn.time.mode is TimeMode.LOCKSTEP
    assert scn.coordination.v_L == 1.0
    assert scn.coordination.gains is GainMode.AUTO
    assert scn.coordination.kc is None and scn.coordination.Kc is None
    assert scn.coordination.compensation is Compensation.NONE
    assert scn.controller.K1 == (0.15, 0.15, 0.15)
    assert scn.controller.K2 == (200.0, 200.0, 200.0)
    # Directed circular graph: 2->1, 3->2, 1->3.
    assert scn.topology.family is Family.RING
    assert scn.topology.ids == (1, 2, 3)
    assert set(scn.topology.edges) == {(2, 1), (3, 2), (1, 3)}
    assert scn.vehicle_ids == (1, 2, 3)
    # phi_0 = 0 until t1 = 150 s, then phi_1 = (5, -10, 5)/3.
    assert scn.formation.initial == (0.0, 0.0, 0.0)
    (change,) = scn.formation.changes
    assert change.t == 150.0 and change.duration == 20.0
    assert_allclose(change.phi, np.array([5.0, -10.0, 5.0]) / 3.0, rtol=0, atol=TOL)
    # eta_i(t0) = (-5, -5, pi/3), (-5, 15, -pi/4), (5, 17, 2 pi/3); nu_i(t0) = 0.
    expected_eta = [
        (-5.0, -5.0, math.pi / 3),
        (-5.0, 15.0, -math.pi / 4),
        (5.0, 17.0, 2 * math.pi / 3),
    ]
    for vid, eta in zip((1, 2, 3), expected_eta, strict=True):
        v = scn.vehicle(vid)
        assert not v.is_virtual
        assert v.preset == "paper-vessel"
        assert v.path == f"u{vid}"
        assert v.eta0 is not None
        assert_allclose(v.eta0, eta, rtol=0, atol=TOL)
        assert v.nu0 == (0.0, 0.0, 0.0)
        assert v.gamma0 is None  # closest point
        assert scn.controller_for(vid) == scn.controller


@pytest.mark.parametrize("i", [1, 2, 3])
def test_paper_paths_are_the_u_preset(i: int) -> None:
    scn = load_scenario(PAPER_PATH)
    p = scn.path(f"u{i}")
    preset = u_path_spec(f"u{i}", i)
    assert p.gamma_start == -200.0 and p.xi_ref == 0.0 and p.gamma_ref == 0.0
    assert [s.type for s in p.segments] == [SegmentType.LINE, SegmentType.ARC, SegmentType.LINE]
    assert [s.R for s in p.segments] == [1.0, float(i), 1.0]
    for mine, ref in zip(p.segments, preset.segments, strict=True):
        assert type(mine) is type(ref)
        assert_allclose(mine.start_point(), ref.start_point(), rtol=0, atol=TOL)
        assert_allclose(mine.end_point(), ref.end_point(), rtol=0, atol=1e-9)
        assert mine.length == pytest.approx(ref.length, abs=TOL)
    line1, arc, line2 = p.segments
    assert isinstance(line1, LineSpec) and isinstance(arc, ArcSpec) and isinstance(line2, LineSpec)
    assert line1.start == (-200.0, -25.0 + 20.0 * i)
    assert line1.length == 255.0
    assert arc.radius == 20.0 * i
    assert_allclose((arc.start_angle, arc.sweep), (math.pi / 2, -math.pi), rtol=0, atol=TOL)
    # Half circle of radius 20 i with R = i spans 20 pi of xi (docs/paper-example.md).
    assert arc.length / arc.R == pytest.approx(20.0 * math.pi, abs=1e-9)
    assert line2.start == (55.0, -25.0 - 20.0 * i)
    assert line2.length == 400.0
    assert p.gamma_end == pytest.approx(-200.0 + 255.0 + 20.0 * math.pi * i + 400.0, abs=1e-9)


def test_u_preset_matches_paths_module_and_gives_paper_gamma0() -> None:
    """The preset expansion agrees with cpf.paths.u_path, and the paper's initial
    positions project to gamma(t0) = (-5, -5, 5) (Sec. VII)."""
    import cpf.paths as paths
    scn = load_scenario(PAPER_PATH)
    for i in (1, 2, 3):
        ref_path, _ = paths.u_path(i)
        spec = scn.path(f"u{i}")
        assert spec.gamma_start == ref_path.gamma_start
        built = paths.CompositePath(
            tuple(
                paths.Line(start=s.start, heading=s.heading, length=s.length)
                if isinstance(s, LineSpec)
                else paths.Arc(
                    center=s.center, radius=s.radius, start_angle=s.start_angle, sweep=s.sweep
                )
                for s in spec.segments
            ),
            gamma_start=spec.gamma_start,
        )
        assert built.segments == ref_path.segments
        eta0 = scn.vehicle(i).eta0
        assert eta0 is not None
        # Closest points are exact projections onto y = const lines: 1e-9 m covers rounding.
        assert paths.closest_gamma(built, eta0[:2]) == pytest.approx(
            (-5.0, -5.0, 5.0)[i - 1], abs=1e-9
        )


def test_preset_path_form() -> None:
    text = edit(
        PAPER[PAPER.index("[paths.u2]") : PAPER.index("[paths.u3]")],
        '[paths.u2]\npreset = "u"\nindex = 2\n\n',
    )
    scn = parse_scenario(text)
    p = scn.path("u2")
    assert p.preset is PathPreset.U and p.index == 2
    assert p == u_path_spec("u2", 2)
    ref = load_scenario(PAPER_PATH).path("u2")
    assert_allclose(
        [c for s in p.segments for c in s.start_point()],
        [c for s in ref.segments for c in s.start_point()],
        rtol=0,
        atol=TOL,
    )


def test_paper_to_dict_json_round_trip() -> None:
    scn = load_scenario(PAPER_PATH)
    d = scenario_to_dict(scn)
    back = json.loads(json.dumps(d, allow_nan=False))
    assert back == d
    assert back["fleet"] == "paper"
    assert back["time"]["mode"] == "lockstep"
    assert back["coordination"]["gains"] == "auto"
    assert sorted(map(tuple, back["topology"]["edges"])) == [(1, 3), (2, 1), (3, 2)]
    assert back["paths"][0]["segments"][1]["type"] == "arc"
    assert back["source_text"] == PAPER
    assert "source_text" not in scenario_to_dict(scn, include_source=False)


def test_replace_and_parse_source() -> None:
    scn = parse_scenario(PAPER)
    assert scn.source_path is None
    other = scn.replace(seed=7)
    assert isinstance(other, Scenario)
    assert other.seed == 7 and scn.seed == 1
    assert other.time == scn.time


# --------------------------------------------------------------------------- leader6.toml


def test_leader6_loads() -> None:
    scn = load_scenario(LEADER6_PATH)
    assert scn.vehicle_ids == (1, 2, 3, 4, 5, 6)
    leader = scn.vehicle(1)
    assert leader.is_virtual
    assert leader.path is None and leader.eta0 is None and leader.xi0 == 0.0
    followers = [scn.vehicle(k) for k in range(2, 7)]
    assert not any(v.is_virtual for v in followers)
    for k, v in enumerate(followers, start=1):
        assert v.path is not None
        (seg,) = scn.path(v.path).segments
        assert isinstance(seg, LineSpec)
        assert seg.start[1] == 20.0 * k and seg.heading == 0.0 and seg.R == 1.0
    assert scn.time.duration == 100.0 and scn.time.h == 5.0
    assert scn.topology.family in (Family.STAR, Family.CHAIN)
    # The leader receives from nobody and reaches everyone.
    assert all(i != 1 for _, i in scn.topology.edges)
    assert len(scn.formation.initial) == 6
    json.dumps(scenario_to_dict(scn), allow_nan=False)


# --------------------------------------------------------------------------- topology families


def _family(family: str, extra: str = "") -> tuple[tuple[int, int], ...]:
    text = edit('family = "ring"         # 2->1, 3->2, 1->3', f'family = "{family}"\n{extra}')
    return parse_scenario(text).topology.edges


@pytest.mark.parametrize(
    ("family", "extra", "expected"),
    [
        ("ring", "", {(2, 1), (3, 2), (1, 3)}),
        ("biring", "", {(2, 1), (3, 2), (1, 3), (1, 2), (2, 3), (3, 1)}),
        ("chain", "", {(1, 2), (2, 3)}),
        ("star", "", {(1, 2), (1, 3)}),
        ("star", "leader = 2", {(2, 1), (2, 3)}),
        ("complete", "", {(1, 2), (1, 3), (2, 1), (2, 3), (3, 1), (3, 2)}),
        ("edges", 'edges = "2->1, 3->2,1 -> 3"', {(2, 1), (3, 2), (1, 3)}),
        ("edges", 'edges = "1->2,1->3"', {(1, 2), (1, 3)}),
    ],
)
def test_topology_families(family: str, extra: str, expected: set[tuple[int, int]]) -> None:
    edges = _family(family, extra)
    assert set(edges) == expected
    assert list(edges) == sorted(edges)


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 11])
@pytest.mark.parametrize("p", [0.0, 0.3, 1.0])
def test_random_family_deterministic_reachable(seed: int, p: float) -> None:
    extra = f"p = {p}\nseed = {seed}"
    a = _family("random", extra)
    assert a == _family("random", extra)
    # Agrees with cpf.graphs' definition of the family when that module is present.
    import cpf.graphs as graphs
    g = graphs.Digraph.family(graphs.Family.RANDOM, (1, 2, 3), rng=np.random.default_rng(seed), p=p)
    assert set(a) == set(g.edges)
    if p == 1.0:
        assert len(a) == 6


def test_random_family_defaults_to_scenario_seed() -> None:
    text = edit('family = "ring"         # 2->1, 3->2, 1->3', 'family = "random"\np = 0.2')
    scn = parse_scenario(text)
    assert scn.topology.seed == scn.seed == 1
    assert scn.topology.p == 0.2


def test_random_family_with_virtual_leader() -> None:
    text = LEADER6_PATH.read_text(encoding="utf-8")
    text = edit('family = "star"\nleader = 1', 'family = "random"\np = 0.3', text)
    scn = parse_scenario(text)
    assert all(i != 1 for _, i in scn.topology.edges)
    assert len(scn.topology.edges) >= 5


# --------------------------------------------------------------------------- refusals

_V2 = 'id = 2\npreset = "paper-vessel"\npath = "u2"\n'
_ARC1 = "radius = 20.0, start_angle_deg = 90.0, sweep_deg = -180.0, R = 1.0 }"
_LINE1 = "start = [-200.0, -5.0], heading_deg = 0.0, length = 255.0, R = 1.0 }"
_RING = 'family = "ring"         # 2->1, 3->2, 1->3'
_GAINS = 'gains = "auto"          # SOCP (15); the paper finds k_c* = 0.6931, K_c* = 0.0693 I'
_CHANGE = "t = 150.0                   # t1, s"
_DESCRIPTION = next(ln for ln in PAPER.splitlines() if ln.startswith("description = "))

BAD: list[tuple[str, str, str, str, str]] = [
    # (case id, old, new, field, message substring)
    ("unknown-top-key", "seed = 1\n", "seed = 1\ncolour = 3\n", "colour", "allowed keys"),
    ("unknown-time-key", "h = 10.0 ", "hh = 1.0\nh = 10.0 ", "time.hh", "allowed keys: t0"),
    ("unknown-vehicle-key", _V2, _V2 + "speed = 3.0\n", "vehicles[1].speed", "unknown key"),
    (
        "unknown-segment-key",
        _LINE1,
        _LINE1[:-2] + ", radius = 3.0 }",
        "paths.u1.segments[0].radius",
        "allowed keys: type, start",
    ),
    (
        "unknown-path-key",
        "[paths.u3]\n",
        "[paths.u3]\nwidth = 2.0\n",
        "paths.u3.width",
        "unknown key",
    ),
    ("missing-key", "h = 10.0 ", "# ", "time.h", "missing"),
    ("bool-not-number", "dt = 0.05 ", "dt = true ", "time.dt", "expected a number, found boolean"),
    ("string-not-number", "duration = 300.0", 'duration = "300"', "time.duration", "found string"),
    (
        "bool-in-vector",
        "K1 = [0.15, 0.15, 0.15]",
        "K1 = [0.15, false, 0.15]",
        "controller.K1[1]",
        "boolean",
    ),
    ("float-not-int", "seed = 1\n", "seed = 1.0\n", "seed", "expected an integer"),
    ("bool-not-int-id", "id = 3\n", "id = true\n", "vehicles[2].id", "expected an integer"),
    ("negative-seed", "seed = 1\n", "seed = -1\n", "seed", ">= 0"),
    ("inf", "heading_deg = 120.0", "heading_deg = inf", "vehicles[2].heading_deg", "finite"),
    ("nan", "v_L = 1.0 ", "v_L = nan ", "coordination.v_L", "finite"),
    (
        "nan-in-phi",
        "phi = [1.6666666666666667,",
        "phi = [nan,",
        "formation.changes[0].phi[0]",
        "finite",
    ),
    ("zero-h", "h = 10.0 ", "h = 0.0 ", "time.h", "> 0"),
    ("negative-dt", "dt = 0.05 ", "dt = -0.05 ", "time.dt", "> 0"),
    ("zero-duration", "duration = 300.0", "duration = 0", "time.duration", "> 0"),
    (
        "zero-telemetry",
        "telemetry_period = 1.0",
        "telemetry_period = 0.0",
        "time.telemetry_period",
        "> 0",
    ),
    ("dt-gt-h", "dt = 0.05 ", "dt = 20.0 ", "time.dt", "dt <= h"),
    ("duplicate-id", "id = 3\n", "id = 2\n", "vehicles[2].id", "duplicate vehicle id 2"),
    ("zero-id", "id = 3\n", "id = 0\n", "vehicles[2].id", ">= 1"),
    (
        "unknown-id-in-edges",
        _RING,
        'family = "edges"\nedges = "2->1,3->2,4->3,1->3"',
        "topology.edges",
        "unknown vehicle id 4",
    ),
    (
        "unknown-leader",
        _RING,
        'family = "star"\nleader = 9',
        "topology.leader",
        "unknown vehicle id 9",
    ),
    (
        "bad-edge-syntax",
        _RING,
        'family = "edges"\nedges = "2>1,3->2"',
        "topology.edges",
        "expected edges like",
    ),
    (
        "self-loop",
        _RING,
        'family = "edges"\nedges = "2->1,3->2,1->3,2->2"',
        "topology.edges",
        "self-loop",
    ),
    (
        "duplicate-edge",
        _RING,
        'family = "edges"\nedges = "2->1,3->2,1->3,2->1"',
        "topology.edges",
        "duplicate edge 2->1",
    ),
    ("edges-missing", _RING, 'family = "edges"', "topology.edges", "required"),
    (
        "edges-wrong-family",
        _RING,
        _RING + '\nedges = "2->1"',
        "topology.edges",
        "not allowed with family = 'ring'",
    ),
    ("p-out-of-range", _RING, 'family = "random"\np = 1.5', "topology.p", "[0, 1]"),
    (
        "no-root",
        _RING,
        'family = "edges"\nedges = "2->1,1->2"',
        "topology.edges",
        "no globally reachable vertex",
    ),
    (
        "no-root-empty",
        _RING,
        'family = "edges"\nedges = ""',
        "topology.edges",
        "no globally reachable vertex",
    ),
    ("unknown-path", 'path = "u2"', 'path = "u9"', "vehicles[1].path", "unknown path 'u9'"),
    (
        "initial-length",
        "initial = [0.0, 0.0, 0.0]",
        "initial = [0.0, 0.0]",
        "formation.initial",
        "expected 3 entries, found 2",
    ),
    (
        "phi-length",
        "phi = [1.6666666666666667, ",
        "phi = [1.0, 1.6666666666666667, ",
        "formation.changes[0].phi",
        "expected 3 entries, found 4",
    ),
    ("change-before-t0", _CHANGE, "t = -1.0", "formation.changes[0].t", ">= t0"),
    (
        "change-times-not-increasing",
        "duration = 20.0             # s",
        "duration = 20.0\n[[formation.changes]]\nt = 150.0\nphi = [0.0, 0.0, 0.0]",
        "formation.changes[1].t",
        "strictly increasing",
    ),
    (
        "change-overlap",
        "duration = 20.0             # s",
        "duration = 20.0\n[[formation.changes]]\nt = 160.0\nphi = [0.0, 0.0, 0.0]",
        "formation.changes[1].t",
        "end of the previous transition",
    ),
    (
        "negative-change-duration",
        "duration = 20.0             # s",
        "duration = -1.0",
        "formation.changes[0].duration",
        ">= 0",
    ),
    (
        "bad-time-mode",
        'mode = "lockstep"',
        'mode = "fast"',
        "time.mode",
        "expected one of 'lockstep', 'realtime', found 'fast'",
    ),
    ("bad-gains", _GAINS, 'gains = "magic"', "coordination.gains", "'auto', 'restricted'"),
    ("bad-family", _RING, 'family = "tree"', "topology.family", "'ring', 'biring'"),
    (
        "bad-compensation",
        'compensation = "none"',
        'compensation = "full"',
        "coordination.compensation",
        "'none', 'delay'",
    ),
    (
        "bad-segment-type",
        '{ type = "arc", center = [55.0, -25.0], radius = 20.0',
        '{ type = "spline", center = [55.0, -25.0], radius = 20.0',
        "paths.u1.segments[1].type",
        "'line', 'arc'",
    ),
    (
        "explicit-wrong-length",
        _GAINS,
        'gains = "explicit"\nKc = [0.0693, 0.0693]',
        "coordination.Kc",
        "expected 3 entries, found 2",
    ),
    (
        "explicit-negative",
        _GAINS,
        'gains = "explicit"\nKc = [0.0693, -0.1, 0.0693]',
        "coordination.Kc[1]",
        ">= 0",
    ),
    ("explicit-missing", _GAINS, 'gains = "explicit"', "coordination.Kc", "required"),
    ("restricted-missing", _GAINS, 'gains = "restricted"', "coordination.kc", "required"),
    (
        "kc-with-auto",
        _GAINS,
        _GAINS + "\nkc = 0.6931",
        "coordination.kc",
        'only allowed with gains = "restricted"',
    ),
    ("zero-k-max", _GAINS, _GAINS + "\nk_max = 0.0", "coordination.k_max", "> 0"),
    ("R-zero", _ARC1, _ARC1.replace("R = 1.0", "R = 0.0"), "paths.u1.segments[1].R", "> 0"),
    ("R-negative", _LINE1, _LINE1.replace("R = 1.0", "R = -1.0"), "paths.u1.segments[0].R", "> 0"),
    (
        "radius-zero",
        _ARC1,
        _ARC1.replace("radius = 20.0", "radius = 0.0"),
        "paths.u1.segments[1].radius",
        "> 0",
    ),
    (
        "length-negative",
        _LINE1,
        _LINE1.replace("length = 255.0", "length = -255.0"),
        "paths.u1.segments[0].length",
        "> 0",
    ),
    (
        "sweep-zero",
        _ARC1,
        _ARC1.replace("sweep_deg = -180.0", "sweep_deg = 0.0"),
        "paths.u1.segments[1].sweep_deg",
        "non-zero",
    ),
    (
        "segment-gap",
        _LINE1,
        _LINE1.replace("length = 255.0", "length = 250.0"),
        "paths.u1.segments[1]",
        "expected to start where segment 0 ends",
    ),
    (
        "no-segments",
        "[paths.u3]\n",
        "[paths.u0]\nsegments = []\n\n[paths.u3]\n",
        "paths.u0.segments",
        "non-empty",
    ),
    (
        "bad-path-name",
        "[paths.u3]\n",
        '[paths."u 0"]\npreset = "u"\nindex = 1\n\n[paths.u3]\n',
        "paths.u 0",
        "[A-Za-z0-9_-]+",
    ),
    (
        "preset-bad-index",
        "[paths.u3]\n",
        '[paths.u0]\npreset = "u"\nindex = 0\n\n[paths.u3]\n',
        "paths.u0.index",
        ">= 1",
    ),
    (
        "preset-extra-key",
        "[paths.u3]\n",
        '[paths.u0]\npreset = "u"\nindex = 1\ngamma_start = 0.0\n\n[paths.u3]\n',
        "paths.u0.gamma_start",
        "allowed keys: preset, index",
    ),
    (
        "virtual-with-path",
        'id = 2\npreset = "paper-vessel"',
        'id = 2\npreset = "virtual"',
        "vehicles[1].path",
        "not allowed for a virtual vehicle",
    ),
    ("real-without-path", _V2, 'id = 2\npreset = "paper-vessel"\n', "vehicles[1].path", "missing"),
    ("xi0-on-real", _V2, _V2 + "xi0 = 1.0\n", "vehicles[1].xi0", "only allowed for a virtual"),
    (
        "bad-preset-name",
        'id = 2\npreset = "paper-vessel"',
        'id = 2\npreset = "Paper Vessel"',
        "vehicles[1].preset",
        "[a-z0-9_-]+",
    ),
    (
        "gamma0-word",
        'gamma0 = "closest"\n\n[[vehicles]]\nid = 2',
        'gamma0 = "nearest"\n\n[[vehicles]]\nid = 2',
        "vehicles[0].gamma0",
        '"closest" or a number',
    ),
    (
        "gamma0-outside",
        'gamma0 = "closest"\n\n[[vehicles]]\nid = 2',
        "gamma0 = -500.0\n\n[[vehicles]]\nid = 2",
        "vehicles[0].gamma0",
        "domain",
    ),
    (
        "nu0-length",
        'nu0 = [0.0, 0.0, 0.0]\ngamma0 = "closest"\n\n[[vehicles]]\nid = 2',
        'nu0 = [0.0, 0.0]\ngamma0 = "closest"\n\n[[vehicles]]\nid = 2',
        "vehicles[0].nu0",
        "expected 3 entries, found 2",
    ),
    ("K1-override-nonpositive", _V2, _V2 + "K1 = [0.15, 0.0, 0.15]\n", "vehicles[1].K1[1]", "> 0"),
    ("clock-drift-inf", _V2, _V2 + "clock_drift = -inf\n", "vehicles[1].clock_drift", "finite"),
    ("schema-2", "schema = 1\n", "schema = 2\n", "schema", "expected 1, found 2"),
    ("schema-missing", "schema = 1\n", "\n", "schema", "missing"),
    ("fleet-bad-chars", 'fleet = "paper"', 'fleet = "Paper/1"', "fleet", "[a-z0-9_-]+"),
    ("fleet-empty", 'fleet = "paper"', 'fleet = ""', "fleet", "[a-z0-9_-]+"),
    ("description-type", _DESCRIPTION, "description = 3", "description", "expected a string"),
    ("time-not-table", "[time]\n", "[[time]]\n", "time", "expected a table"),
]


@pytest.mark.parametrize(
    ("old", "new", "field", "fragment"),
    [case[1:] for case in BAD],
    ids=[case[0] for case in BAD],
)
def test_refused(old: str, new: str, field: str, fragment: str) -> None:
    err = refused(edit(old, new))
    assert err.field == field, str(err)
    assert fragment in err.message, err.message
    assert "\n" not in str(err)


APPENDED: list[tuple[str, str, str, str]] = [
    ("network-not-table", "network = 3\n", "network", "expected a table"),
    ("network-nan", "[network]\nloss = { model = \"bernoulli\", p = nan }\n", "network.loss.p",
     "finite"),
    ("network-datetime", "[network]\nwhen = 1979-05-27T07:32:00Z\n", "network.when", "datetime"),
    ("event-without-t", '[[events]]\nkind = "topology"\ntopology = { family = "biring" }\n',
     "events[0].t", "missing"),
    ("event-before-t0", '[[events]]\nt = -5.0\nkind = "topology"\n'
     'topology = { family = "biring" }\n', "events[0].t", ">= t0"),
    ("event-t-inf", '[[events]]\nt = inf\nkind = "topology"\ntopology = { family = "ring" }\n',
     "events[0].t", "finite"),
    ("event-bad-kind", '[[events]]\nt = 5.0\nkind = "party"\ntopology = { family = "ring" }\n',
     "events[0].kind", "topology"),
    ("event-unknown-key", '[[events]]\nt = 5.0\nkind = "topology"\ncolour = 1\n'
     'topology = { family = "ring" }\n', "events[0].colour", "unknown key"),
    ("event-no-grv", '[[events]]\nt = 5.0\nkind = "topology"\n'
     'topology = { family = "edges", edges = "2->1,3->1" }\n', "events[0].topology.edges",
     "no globally reachable vertex"),
    ("event-unknown-id", '[[events]]\nt = 5.0\nkind = "topology"\n'
     'topology = { family = "edges", edges = "2->1,7->2" }\n', "events[0].topology.edges",
     "7"),
]


@pytest.mark.parametrize(
    ("tail", "field", "fragment"),
    [case[1:] for case in APPENDED],
    ids=[case[0] for case in APPENDED],
)
def test_refused_reserved_tables(tail: str, field: str, fragment: str) -> None:
    if tail.startswith("network ="):
        # A top-level key must come before the first table header.
        text = edit("seed = 1\n", "seed = 1\n" + tail)
    else:
        text = PAPER + "\n" + tail
    err = refused(text)
    assert err.field == field, str(err)
    assert fragment in err.message, err.message


def test_network_and_events_are_parsed() -> None:
    text = (
        PAPER
        + '\n[network]\nloss = { model = "bernoulli", p = 0.1 }\n'
        + '[[events]]\nt = 20.0\nkind = "topology"\ntopology = { family = "biring" }\n'
    )
    scn = parse_scenario(text)
    assert scn.network.link(2, 1).loss.p == 0.1
    (ev,) = scn.events
    assert ev.t == 20.0 and len(ev.topology.edges) == 6
    json.dumps(scenario_to_dict(scn), allow_nan=False)


def test_virtual_vehicle_cannot_receive() -> None:
    text = LEADER6_PATH.read_text(encoding="utf-8")
    err = refused(edit('family = "star"\nleader = 1', 'family = "complete"', text))
    assert err.field == "topology.family"
    assert "virtual vehicle 1 cannot receive" in err.message


def test_virtual_vehicle_with_position_refused() -> None:
    text = LEADER6_PATH.read_text(encoding="utf-8")
    err = refused(edit("xi0 = 0.0 ", "position = [0.0, 0.0]\nxi0 = 0.0 ", text))
    assert err.field == "vehicles[0].position"
    assert "not allowed for a virtual vehicle" in err.message


def test_toml_syntax_error_names_line() -> None:
    err = refused(edit("h = 10.0 ", "h = = 10.0 "))
    assert err.field == "<toml>"
    line = PAPER.splitlines().index(
        next(ln for ln in PAPER.splitlines() if ln.startswith("h = 10.0"))
    )
    assert f"line {line + 1}" in err.message


def test_missing_file() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(REPO / "scenarios" / "does-not-exist.toml")
    assert info.value.field == "<file>"


def test_restricted_and_explicit_gains_parsed() -> None:
    scn = parse_scenario(edit(_GAINS, 'gains = "restricted"\nkc = 0.6931\nk_max = 5.0'))
    assert scn.coordination.gains is GainMode.RESTRICTED
    assert scn.coordination.kc == 0.6931 and scn.coordination.k_max == 5.0
    scn = parse_scenario(edit(_GAINS, 'gains = "explicit"\nKc = [0.0693, 0, 0.0693]'))
    assert scn.coordination.gains is GainMode.EXPLICIT
    assert scn.coordination.Kc == (0.0693, 0.0, 0.0693)


def test_per_vehicle_overrides() -> None:
    text = edit(_V2, _V2 + "K1 = [0.3, 0.3, 0.3]\n")
    text = edit(
        'heading_deg = -45.0\nnu0 = [0.0, 0.0, 0.0]\ngamma0 = "closest"',
        "heading_deg = -45.0\nnu0 = [0.0, 0.0, 0.0]\ngamma0 = 12.5",
        text,
    )
    scn = parse_scenario(text)
    assert scn.controller_for(2).K1 == (0.3, 0.3, 0.3)
    assert scn.controller_for(2).K2 == scn.controller.K2
    assert scn.controller_for(1) == scn.controller
    assert scn.vehicle(2).gamma0 == 12.5
    assert scn.vehicle(3).gamma0 is None


# --------------------------------------------------------------------------- sizes and nesting

HUGE: list[tuple[str, str, str, str, str]] = [
    # The reported bug: a 400-digit integer gave an OverflowError traceback.
    ("huge-int-heading", "heading_deg = 120.0", "heading_deg = 1" + "0" * 400,
     "vehicles[2].heading_deg", "expected a finite number, found integer <integer of about"),
    ("huge-int-dt", "dt = 0.05 ", "dt = -" + "9" * 400 + " ", "time.dt", "finite number"),
    ("huge-int-vector", "K1 = [0.15, 0.15, 0.15]", "K1 = [0.15, 1" + "0" * 400 + ", 0.15]",
     "controller.K1[1]", "finite number"),
    ("huge-seed", "seed = 1\n", "seed = 1" + "0" * 30 + "\n", "seed", "(a 64-bit TOML integer)"),
    ("huge-hex-seed", "seed = 1\n", "seed = 0x" + "f" * 20_000 + "\n", "seed", "digits>"),
    ("huge-schema", "schema = 1\n", "schema = 0x" + "f" * 20_000 + "\n", "schema", "digits>"),
    ("huge-id", "id = 3\n", "id = 99999999999\n", "vehicles[2].id", "<= 2147483647"),
    ("huge-topology-seed", _RING, 'family = "random"\np = 0.5\nseed = 1' + "0" * 400,
     "topology.seed", "<= 18446744073709551615"),
    ("huge-random-seed", _RING, 'family = "random"\np = 0.5\nseed = 18446744073709551616',
     "topology.seed", "<= 18446744073709551615, found 18446744073709551616"),
    ("huge-p", _RING, 'family = "random"\np = 1' + "0" * 400, "topology.p", "probability"),
    ("huge-leader", _RING, 'family = "star"\nleader = 1' + "0" * 400, "topology.leader",
     "<= 2147483647"),
    ("huge-edge-id", _RING, 'family = "edges"\nedges = "2->1,' + "9" * 5000 + '->1"',
     "topology.edges", "at most 2147483647"),
    ("toml-decimal-limit", "seed = 1\n", "seed = 1" + "0" * 5000 + "\n", "<toml>",
     "Exceeds the limit (4300 digits)"),
    ("table-not-number", "dt = 0.05 ", "dt = { a = 1 } ", "time.dt",
     "expected a number, found table {'a': 1}"),
    ("array-not-number", "dt = 0.05 ", "dt = [0.05] ", "time.dt", "found array"),
    ("table-not-string", 'fleet = "paper"', "fleet = { a = 1 }", "fleet", "found table"),
    ("datetime-not-number", "dt = 0.05 ", "dt = 1979-05-27 ", "time.dt", "found datetime"),
    ("deep-table-not-number", "dt = 0.05 ", "dt = " + "{ a = " * 60 + "1" + " }" * 60 + " ",
     "time.dt", "found table {'a': {'a': {'a': {...}}}}"),
    ("too-deep-for-toml", "dt = 0.05 ", "dt = " + "{ a = " * 600 + "1" + " }" * 600 + " ",
     "<toml>", "nested too deeply"),
    ("run-too-long", "duration = 300.0", "duration = 1e300", "time.duration",
     "t0 + duration < 1.8e+10 s"),
    ("segment-overflow", _LINE1, _LINE1.replace("length = 255.0", "length = 1.7e308").replace(
        "start = [-200.0, -5.0]", "start = [1.7e308, -5.0]"), "paths.u1.segments[0]",
     "finite length ending at a finite point"),
    ("long-string", 'mode = "lockstep"', 'mode = "' + "x" * 100_000 + '"', "time.mode", "..."),
]


@pytest.mark.parametrize(
    ("old", "new", "field", "fragment"),
    [case[1:] for case in HUGE],
    ids=[case[0] for case in HUGE],
)
def test_refused_sizes(old: str, new: str, field: str, fragment: str) -> None:
    err = refused(edit(old, new))
    assert err.field == field, str(err)[:300]
    assert fragment in err.message, err.message[:300]
    assert "\n" not in str(err) and len(str(err)) < 600


@pytest.mark.slow
def test_deep_nesting_is_refused_with_a_field() -> None:
    err = refused(PAPER + "\n[network]\n" + "x" + ".x" * 5000 + " = 1\n")
    assert err.field.startswith("network.x.x") and "nested more than 32" in err.message
    err = refused(PAPER + "\n[network]\ndeep = " + "[" * 3000 + "]" * 3000 + "\n")
    assert err.field == "<toml>" and "nested too deeply" in err.message
    # a deep table where a number is expected: the message stays short
    err = refused(edit("dt = 0.05 ", "dt.a" + ".a" * 3000 + " = 1\n"))
    assert err.field == "time.dt" and "found table" in err.message and len(err.message) < 200


def test_too_many_vehicles() -> None:
    from cpf.scenario import MAX_VEHICLES

    vehicles = "".join(f"[[vehicles]]\nid = {k}\npreset = \"virtual\"\n"
                       for k in range(4, MAX_VEHICLES + 2))
    err = refused(PAPER + "\n" + vehicles)
    assert err.field == "vehicles" and f"at most {MAX_VEHICLES}" in err.message


def test_edges_without_family_says_what_to_add() -> None:
    err = refused(edit(_RING, 'edges = "2->1,3->2,1->3"'))
    assert err.field == "topology.family"
    assert 'add family = "edges"' in err.message
    err = refused(edit(_RING, "# no family"))
    assert err.field == "topology.family" and "'ring', 'biring'" in err.message


def test_family_aliases_and_explicit_edges_round_trip() -> None:
    scn = parse_scenario(edit(_RING, 'family = "bidirectional-ring"'))
    assert scn.topology.family is Family.BIRING and len(scn.topology.edges) == 6
    scn = parse_scenario(edit(_RING, 'family = "edges"\nedges = "3->1,1->2,2->3"'))
    assert scn.topology.family is None and scn.topology.family_name == "edges"
    assert scn.topology.graph().to_text() == "3->1,1->2,2->3"
    assert scenario_to_dict(scn)["topology"]["family"] == "edges"  # as before: a name
    star = parse_scenario(edit(_RING, 'family = "star"')).topology
    assert star.leader == 1 and star.family_name == "star"
