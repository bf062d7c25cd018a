"""Reference simulator against closed forms and the paper's Sec. VII example."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import payloads
from numpy.testing import assert_allclose

from cpf.agent import Telemetry
from cpf.fleet import Fleet, build_fleet
from cpf.messages import NetEvent, TopologyAnnouncement
from cpf.scenario import load_scenario
from cpf.sim import Record, RecordKind, run_lockstep
from cpf.theory import chi_update_map, e11, theta
from cpf.trace import iter_messages


def _run(fleet: Fleet) -> list[Record]:
    records: list[Record] = []
    agents = fleet.make_agents()
    run_lockstep(agents, fleet.make_core(), records.append)
    return records


def _states(records: list[Record]) -> dict[int, list[Telemetry]]:
    out: dict[int, list[Telemetry]] = defaultdict(list)
    for r in records:
        if r.kind is RecordKind.STATE:
            assert isinstance(r.payload, Telemetry)
            out[r.payload.vehicle_id].append(r.payload)
    return out


@pytest.fixture(scope="module")
def paper_fleet(paper_scenario_path: Path) -> Fleet:
    return build_fleet(load_scenario(paper_scenario_path))


@pytest.fixture(scope="module")
def paper_states(paper_fleet: Fleet) -> dict[int, list[Telemetry]]:
    return _states(_run(paper_fleet))


def test_chi_at_update_instants_equals_closed_form(
    paper_fleet: Fleet, paper_states: dict[int, list[Telemetry]]
) -> None:
    """chi(t_k) from RK4 equals the exact affine map chi_{k+1} = M chi_k + c (Prop. 1 with the
    v_L drift), and theta_k = G chi_k follows E11^k theta_0 (12)."""
    ids = paper_fleet.graph.ids
    h = paper_fleet.scenario.time.h
    upd = {vid: [s for s in paper_states[vid] if s.update] for vid in ids}
    chi = np.array([[s.chi for s in upd[vid]] for vid in ids]).T  # (K, n)
    M, c = chi_update_map(paper_fleet.graph, paper_fleet.gains.Kc, h, 1.0)
    pred = chi[0].copy()
    for k in range(1, chi.shape[0]):
        pred = M @ pred + c
        # RK4 of a linear ODE with kc d dt = 3.5e-3: local error ~1e-15, values up to 300,
        # accumulated rounding over 6000 steps ~1e-11; the issue asks for 1e-9.
        assert_allclose(chi[k], pred, atol=1e-9, rtol=0)
    E = e11(paper_fleet.graph, paper_fleet.gains.Kc, h)
    th0 = theta(paper_fleet.graph, chi[0])
    for k in range(chi.shape[0]):
        assert_allclose(theta(paper_fleet.graph, chi[k]), np.linalg.matrix_power(E, k) @ th0,
                        atol=1e-9, rtol=0)


def test_coordination_error_contracts_by_rho(
    paper_fleet: Fleet, paper_states: dict[int, list[Telemetry]]
) -> None:
    """docs/paper-example.md: the coordination error contracts by rho(E11) = 0.5 per
    period.  For the directed ring the one-period map is circulant, hence normal on the disagreement
    subspace 1^perp, with both eigenvalues (0.25 +- 0.433i) of modulus 0.5: the norm of
    chi - mean(chi) shrinks by exactly 0.5 each period (atol from RK4 rounding)."""
    ids = paper_fleet.graph.ids
    upd = {vid: [s for s in paper_states[vid] if s.update] for vid in ids}
    chi = np.array([[s.chi for s in upd[vid]] for vid in ids]).T
    norms = [np.linalg.norm(row - row.mean()) for row in chi]
    for k in range(8):  # while the error (5 m * 0.5^k) is well above rounding
        assert_allclose(norms[k + 1] / norms[k], 0.5, atol=1e-6)


def _series(states: list[Telemetry], field: str) -> tuple[np.ndarray, np.ndarray]:
    per = [s for s in states if not s.update or s.t % 1.0 == 0.0]
    t = np.array([s.t for s in per])
    v = np.array([getattr(s, field) for s in per])
    return t, v


def test_paper_example_path_errors(paper_states: dict[int, list[Telemetry]]) -> None:
    """Sec. VII / Fig. 3: path errors decay, with peaks at the kinks near 60 s and 125 s."""
    for vid in (1, 2, 3):
        t, e = _series(paper_states[vid], "pf_error")
        assert np.all(e[t >= 200.0] < 0.01), vid  # issue: below 0.01 m after t = 200 s
    for vid in (2, 3):  # vehicle 1's arc has R = 1: no speed jump at its kinks
        t, e = _series(paper_states[vid], "pf_error")
        for lo, hi, before in ((55.0, 75.0, 54.0), (118.0, 140.0, 110.0)):
            window = (t >= lo) & (t <= hi)
            k_peak = np.argmax(np.where(window, e, -1.0))
            assert lo < t[k_peak] < hi
            assert e[k_peak] > 5 * e[t == before][0], (vid, lo)
            assert e[k_peak] < 5.0  # "small peaks"


def test_paper_example_along_path_distances(paper_states: dict[int, list[Telemetry]]) -> None:
    """Fig. 4: xi_12, xi_23 -> 0 before t1 = 150 s, then -> 5 and -5 (phi_1 = (5, -10, 5)/3)."""
    def at(vid: int, t: float) -> float:
        return next(s.xi for s in paper_states[vid] if abs(s.t - t) < 1e-9)

    assert abs(at(1, 149.0) - at(2, 149.0)) < 0.01
    assert abs(at(2, 149.0) - at(3, 149.0)) < 0.01
    assert abs(at(1, 300.0) - at(2, 300.0) - 5.0) < 0.01
    assert abs(at(2, 300.0) - at(3, 300.0) + 5.0) < 0.01


def test_trace_has_design_topics(paper_trace: Path) -> None:
    counts: dict[str, int] = defaultdict(int)
    fields: dict[str, set[str]] = {}
    for m in iter_messages(paper_trace):
        counts[m.topic] += 1
        fields.setdefault(m.topic, set(m.data))
    for vid in (1, 2, 3):
        # 301 periodic samples at 1 s (update instants coincide with them)
        assert counts[f"cpf/paper/vehicle/{vid}/state"] == 301
        assert counts[f"cpf/paper/vehicle/{vid}/chi"] == 31
        assert {"t", "eta", "nu", "tau", "gamma", "xi", "chi", "phi", "pf_error"} <= fields[
            f"cpf/paper/vehicle/{vid}/state"
        ]
    assert counts["cpf/paper/net/event"] == 93  # 31 transmissions x 3 edges
    assert counts["cpf/paper/topology"] == 1


def test_grant_slicing_does_not_change_the_trajectory(paper_fleet: Fleet) -> None:
    """Agents split steps only at their own events: granting in irregular slices (as a
    shim with TDMA might) gives bit-identical telemetry."""
    ref = _states(_run(paper_fleet))
    agents = paper_fleet.make_agents()
    core = paper_fleet.make_core()
    rng = np.random.default_rng(7)
    got: dict[int, list[Telemetry]] = defaultdict(list)
    T = 0.0
    t_end = 60.0
    while T < t_end:
        nxt = min(a.next_send_time() for a in agents.values())
        T = min(nxt, T + float(rng.uniform(0.01, 3.0)), t_end)
        txs = []
        for vid in sorted(agents):
            for out in agents[vid].advance(T):
                if isinstance(out, Telemetry):
                    got[vid].append(out)
                else:
                    txs.append(out)
        core.granted(T)
        for tx in txs:
            for _dst, dl, _ in core.route(tx):
                assert dl is not None
        for vid in sorted(agents):
            for ev in core.take(vid):
                agents[vid].queue(ev)
    for vid in got:
        n = len(got[vid])
        assert got[vid] == ref[vid][:n]
        assert n >= 61


def test_virtual_leader_fleet_converges() -> None:
    scn = load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / "leader6.toml")
    fleet = build_fleet(scn)
    states = _states(_run(fleet))
    leader = min(states)
    assert states[leader][-1].eta is None  # no plant
    last = {vid: s[-1] for vid, s in states.items()}
    for vid, s in last.items():
        # chi consensus with the leader at rate rho per period (atol: rho^K x initial spread)
        assert abs(s.chi - last[leader].chi) < 0.05, vid


def test_scheduled_topology_change_applies_at_the_same_instant_everywhere() -> None:
    """paper-switch.toml: directed ring -> bidirectional ring at the update instant 200 s.
    Every agent samples version 1 at t = 200 (left limit) and version 2 from the next sample on;
    transmissions from t = 200 on travel along the new edges (6 per update)."""
    scn = load_scenario(Path(__file__).resolve().parents[2] / "scenarios" / "paper-switch.toml")
    fleet = build_fleet(scn)
    assert [a.t_effective for a in fleet.scheduled] == [200.0]
    records = _run(fleet)
    tops = payloads(records, RecordKind.TOPOLOGY, TopologyAnnouncement)
    assert [t.version for t in tops] == [1, 2]
    states = _states(records)
    for vid in (1, 2, 3):
        by_t = {s.t: s for s in states[vid]}
        assert by_t[200.0].topology_version == 1 and len(by_t[200.0].chi_hat) == 1
        assert by_t[201.0].topology_version == 2 and len(by_t[201.0].chi_hat) == 2
    events = payloads(records, RecordKind.NET_EVENT, NetEvent)
    per_t: dict[float, int] = defaultdict(int)
    for ev in events:
        per_t[ev.t_send] += 1
    assert per_t[190.0] == 3 and per_t[200.0] == 6
    # the complete graph on 3 vertices: SOCP gives k_c = ln 3 (y* = 2/3), rho = 0 (to 1e-9)
    assert tops[1].kc == pytest.approx(np.log(3.0), abs=1e-6)
    assert tops[1].rho < 1e-8
