"""AgentCore event semantics, against closed forms of the coordination law (6)-(8)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from numpy.testing import assert_allclose

from cpf.agent import (
    AgentConfig,
    AgentCore,
    Compensation,
    Delivery,
    Telemetry,
    TopologySwitch,
    Transmission,
)
from cpf.errors import CausalityError, CpfError
from cpf.formation import FormationComponent

FLAT = FormationComponent(initial=0.0, starts=(), durations=(), targets=())


def _virtual(vid: int = 1, neighbors: tuple[int, ...] = (), kc: float = 0.0,
             comp: Compensation = Compensation.NONE, xi0: float = 0.0) -> AgentCore:
    return AgentCore(AgentConfig(
        vehicle_id=vid, t0=0.0, dt=0.05, h=10.0, v_L=1.0, kc=kc, neighbors=neighbors,
        formation=FLAT, telemetry_period=1.0, plant=None, xi0=xi0, compensation=comp,
    ))


def test_leader_without_neighbours_moves_at_v_L() -> None:
    a = _virtual(xi0=2.0)
    outs = a.advance(25.0)
    tms = [o for o in outs if isinstance(o, Telemetry)]
    txs = [o for o in outs if isinstance(o, Transmission)]
    assert [tx.t for tx in txs] == [0.0, 10.0, 20.0]
    assert [tx.seq for tx in txs] == [0, 1, 2]
    for tm in tms:  # chi_dot = v_L exactly; RK4 integrates a constant exactly (rounding only)
        assert_allclose(tm.chi, 2.0 + tm.t, atol=1e-12)
    assert len(tms) == 26  # samples at 0..25 s, update instants coincide with samples
    assert sum(tm.update for tm in tms) == 3


def test_follower_closed_form_after_reset() -> None:
    """One neighbour reset to c at t0: chi_hat = c + t, so
    e = chi - chi_hat obeys e' = -k e: chi(t) = c + t + (chi0 - c) exp(-k t)."""
    k = 0.07
    a = _virtual(vid=2, neighbors=(1,), kc=k, xi0=5.0)
    a.advance(0.0)
    a.queue(Delivery(t_deliver=0.0, src=1, chi=1.0, t_send=0.0, seq=0))
    outs = a.advance(9.0)
    for tm in (o for o in outs if isinstance(o, Telemetry)):
        # RK4 global error ~ (k dt)^4 k t ~ 1e-12: atol 1e-10
        assert_allclose(tm.chi, 1.0 + tm.t + 4.0 * math.exp(-k * tm.t), atol=1e-10)
        assert_allclose(dict(tm.chi_hat)[1], 1.0 + tm.t, atol=1e-12)


def test_resets_at_one_instant_do_not_depend_on_arrival_order() -> None:
    def run(order: list[int]) -> list[Telemetry]:
        a = _virtual(vid=3, neighbors=(1, 2), kc=0.05, xi0=1.0)
        a.advance(10.0)
        dl = {1: Delivery(10.0, 1, 4.0, 10.0, 1), 2: Delivery(10.0, 2, -3.0, 10.0, 1)}
        for j in order:
            a.queue(dl[j])
        return [o for o in a.advance(20.0) if isinstance(o, Telemetry)]

    assert run([1, 2]) == run([2, 1])


def test_delay_compensation_is_the_predictor_model() -> None:
    """chi_hat_j = chi_j(t_send) + v_L (t_now - t_send) with compensation; plain reset otherwise."""
    for comp, expected in ((Compensation.DELAY, 3.0 + 0.5), (Compensation.NONE, 3.0)):
        a = _virtual(vid=2, neighbors=(1,), kc=0.05, comp=comp)
        a.advance(0.0)
        a.queue(Delivery(t_deliver=10.5, src=1, chi=3.0, t_send=10.0, seq=1))
        outs = a.advance(12.0)
        tm = next(o for o in outs if isinstance(o, Telemetry) and o.t == 11.0)
        assert_allclose(dict(tm.chi_hat)[1], expected + 0.5, atol=1e-12)  # + v_L * 0.5 s


def test_late_application_extrapolates_with_the_model() -> None:
    """A delivery for t = 10 applied at 10.3 (realtime transport) holds the same predictor
    value from then on as one applied on time."""
    on_time = _virtual(vid=2, neighbors=(1,))
    late = _virtual(vid=2, neighbors=(1,))
    for a in (on_time, late):
        a.advance(10.0)
    d = Delivery(t_deliver=10.0, src=1, chi=7.0, t_send=10.0, seq=1)
    on_time.queue(d)
    late.advance(10.3)
    late.queue(d, at=late.t)
    for a in (on_time, late):
        a.advance(11.0)
        assert_allclose(a.chi_hat(11.0)[1], 8.0, atol=1e-12)


def test_causality_and_unknown_senders() -> None:
    a = _virtual(vid=2, neighbors=(1,))
    a.advance(5.0)
    with pytest.raises(CausalityError):
        a.queue(Delivery(t_deliver=1.0, src=1, chi=0.0, t_send=1.0, seq=0))
    a.queue(Delivery(t_deliver=6.0, src=9, chi=0.0, t_send=6.0, seq=0))  # not a neighbour
    a.advance(7.0)
    # the two are counted apart: one causality reject, one non-neighbour delivery
    assert a.causality_rejects == 1
    assert a.non_neighbour_deliveries == 1


def test_grant_is_applied_all_or_nothing() -> None:
    a = _virtual(vid=2, neighbors=(1,))
    a.advance(5.0)
    good = Delivery(t_deliver=6.0, src=1, chi=3.0, t_send=6.0, seq=0)
    late = Delivery(t_deliver=1.0, src=1, chi=9.0, t_send=1.0, seq=1)
    with pytest.raises(CausalityError, match="not applied"):
        a.queue_all([good, late])
    a.advance(7.0)
    # the valid delivery of the refused grant was not applied either: chi_hat_1 is still
    # the agent's own initial chi extrapolated by v_L, not 3 + v_L * (7 - 6)
    assert a.chi_hat(7.0)[1] != pytest.approx(3.0 + 1.0)
    a.queue_all([Delivery(t_deliver=8.0, src=1, chi=3.0, t_send=8.0, seq=2)])
    a.advance(9.0)
    assert_allclose(a.chi_hat(9.0)[1], 4.0, atol=1e-12)  # reset to 3 at t = 8, + v_L * 1 s


def test_update_instants_share_one_rounding_rule() -> None:
    from cpf.agent import is_update_instant, next_update_instant

    # t0 = 0.1, h = 0.1: 0.1 + 3 * 0.1 = 0.4000000000000001 is an update instant
    assert is_update_instant(0.1, 0.1, 0.1 + 3 * 0.1)
    assert next_update_instant(0.1, 0.1, 0.4, strict=True) == pytest.approx(0.5, abs=1e-15)
    assert next_update_instant(0.1, 0.1, 0.4, strict=False) == pytest.approx(0.4, abs=1e-15)
    assert next_update_instant(0.0, 10.0, 12.5, strict=False) == 20.0
    assert next_update_instant(0.0, 10.0, -5.0, strict=True) == 0.0
    assert not is_update_instant(0.0, 10.0, 5.0)


def test_topology_switch_changes_neighbours_at_its_instant() -> None:
    a = _virtual(vid=2, neighbors=(1,), kc=0.05)
    a.advance(0.0)
    a.queue(TopologySwitch(t_effective=20.0, version=2, neighbors=(1, 3), kc=0.025))
    outs = a.advance(30.0)
    before = next(o for o in outs if isinstance(o, Telemetry) and o.t == 20.0)
    after = next(o for o in outs if isinstance(o, Telemetry) and o.t == 21.0)
    assert before.topology_version == 1 and [j for j, _ in before.chi_hat] == [1]
    assert after.topology_version == 2 and [j for j, _ in after.chi_hat] == [1, 3]


def test_grant_boundaries_off_the_grid_do_not_split_steps() -> None:
    ref = _virtual(vid=2, neighbors=(1,), kc=0.3, xi0=3.0)
    sliced = _virtual(vid=2, neighbors=(1,), kc=0.3, xi0=3.0)
    for a in (ref, sliced):
        a.advance(0.0)
        a.queue(Delivery(0.0, 1, 0.0, 0.0, 0))
    ref_out = ref.advance(9.0)
    sliced_out = []
    for T in (0.013, 0.5071, 3.3333, 7.77, 9.0):
        sliced_out += sliced.advance(T)
    assert ref_out == sliced_out


def test_bad_config_refused() -> None:
    with pytest.raises(CpfError, match="own neighbour"):
        _virtual(vid=1, neighbors=(1,))
    with pytest.raises(CpfError, match="tx_offset"):
        AgentCore(AgentConfig(vehicle_id=1, t0=0.0, dt=0.05, h=10.0, v_L=1.0, kc=0.0,
                              neighbors=(), formation=FLAT, telemetry_period=1.0, plant=None,
                              tx_offset=10.0))


def _clocked(offset: float, drift: float, tx_offset: float = 0.0) -> AgentCore:
    return AgentCore(AgentConfig(
        vehicle_id=1, t0=0.0, dt=0.05, h=10.0, v_L=1.0, kc=0.0, neighbors=(), formation=FLAT,
        telemetry_period=1.0, plant=None, tx_offset=tx_offset, clock_offset=offset,
        clock_drift=drift,
    ))


def test_clock_offset_and_drift_shift_transmissions() -> None:
    """The vehicle sends when its clock t + offset + drift t reads k h + tx_offset:
    t_k = (k h + tx_offset - offset) / (1 + drift)  (closed form)."""
    for offset, drift, txo in ((0.3, 0.0, 0.0), (-0.2, 1e-3, 2.0), (0.0, -2e-3, 0.5)):
        a = _clocked(offset, drift, txo)
        sends = [o.t for o in a.advance(35.0) if isinstance(o, Transmission)]
        all_k = [(k * 10.0 + txo - offset) / (1 + drift) for k in range(-1, 10)]
        want = [t for t in all_k if 0.0 <= t <= 35.0]
        assert len(sends) == len(want)
        assert_allclose(sends, want, atol=1e-9)  # TIME_TOL snapping
        assert_allclose(a.config.send_instants(35.0), want, atol=1e-12)  # the shim's schedule


def test_stale_and_duplicate_deliveries_are_ignored() -> None:
    a = _virtual(vid=2, neighbors=(1,), kc=0.05)
    a.advance(0.0)
    a.queue(Delivery(t_deliver=1.0, src=1, chi=5.0, t_send=0.5, seq=3))
    a.queue(Delivery(t_deliver=2.0, src=1, chi=4.0, t_send=0.2, seq=2))  # overtaken
    a.queue(Delivery(t_deliver=2.5, src=1, chi=5.0, t_send=0.5, seq=3))  # duplicate
    a.advance(3.0)
    assert a.stale_deliveries == 2
    assert_allclose(a.chi_hat(3.0)[1], 5.0 + 2.0, atol=1e-12)  # reset at t=1, model since


def test_switch_and_delivery_at_one_instant_in_any_order() -> None:
    """A delivery from a neighbour that a switch adds at the same instant is applied
    whatever the order in which the two were queued (switches go first)."""
    def run(switch_first: bool) -> dict[int, float]:
        a = _virtual(vid=2, neighbors=(1,), kc=0.05)
        a.advance(10.0)
        sw = TopologySwitch(t_effective=10.0, version=2, neighbors=(1, 3), kc=0.025)
        dl = Delivery(t_deliver=10.0, src=3, chi=4.0, t_send=10.0, seq=1)
        for ev in ((sw, dl) if switch_first else (dl, sw)):
            a.queue(ev)
        a.advance(11.0)
        assert a.causality_rejects == 0
        assert a.non_neighbour_deliveries == 0
        return a.chi_hat(11.0)

    assert run(True) == run(False)
    assert_allclose(run(False)[3], 5.0, atol=1e-12)  # reset to 4 at t = 10, + v_L * 1 s


def test_divergence_is_an_error_not_a_nan_in_the_trace() -> None:
    """k d dt = 50 is far outside RK4's stability region (|lambda dt| < 2.785): the agent
    raises instead of emitting non-finite samples."""
    from cpf.errors import DivergenceError

    a = _virtual(vid=2, neighbors=(1,), kc=1000.0, xi0=1.0)
    a.advance(0.0)
    a.queue(Delivery(0.0, 1, 0.0, 0.0, 0))
    with pytest.raises(DivergenceError, match="diverged"):
        a.advance(30.0)


def test_fleet_refuses_gains_too_fast_for_the_step() -> None:
    from cpf.errors import ScenarioError
    from cpf.fleet import build_fleet
    from cpf.scenario import parse_scenario

    root = __import__("pathlib").Path(__file__).resolve().parents[2]
    text = (root / "scenarios" / "paper.toml").read_text()
    # a chain: with large gains E11 -> I - D^+ L restricted, eigenvalues 0, so rho < 1 and only
    # the step is at fault (k d dt = 3 > 2.5)
    fast = text.replace('gains = "auto"', 'gains = "explicit"\nKc = [60.0, 60.0, 60.0]').replace(
        'family = "ring"', 'family = "chain"')
    with pytest.raises(ScenarioError, match="RK4") as ei:
        build_fleet(parse_scenario(fast))
    assert ei.value.field == "time.dt"
    huge = text.replace('gains = "auto"', 'gains = "explicit"\nKc = [1000.0, 1000.0, 1000.0]')
    with pytest.raises(ScenarioError, match="does not converge"):
        build_fleet(parse_scenario(huge))


def test_a_pickled_agent_resumes_bit_identically() -> None:
    """Vehicle processes checkpoint their AgentCore with pickle: the fused vessel step (a
    closure) is rebuilt on unpickling, and the resumed agent's outputs are those of an
    agent that was never pickled, bit for bit."""
    import pickle

    from cpf.fleet import build_fleet
    from cpf.scenario import load_scenario

    root = Path(__file__).resolve().parents[2]
    fleet = build_fleet(load_scenario(root / "scenarios" / "paper.toml"))
    a, b = fleet.make_agents()[1], fleet.make_agents()[1]
    assert a._step is not None  # the paper's vessel takes the fused step
    a.advance(35.0)
    b.advance(35.0)
    c = pickle.loads(pickle.dumps(b))
    assert c._step is not None
    assert c.advance(120.0) == a.advance(120.0)
    assert c._x == a._x
