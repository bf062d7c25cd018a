"""The coordination laws (``coordination.law``): zero-order hold and event-triggered, against
closed forms; their scenario validation; the event law in the reference simulator."""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path

import pytest
from numpy.testing import assert_allclose

from cpf.agent import (
    DEFAULT_EVENT,
    AgentConfig,
    AgentCore,
    CoordinationLaw,
    Delivery,
    EventTrigger,
    Telemetry,
    Transmission,
)
from cpf.errors import ScenarioError
from cpf.formation import FormationComponent
from cpf.scenario import parse_scenario
from cpf.study.sweepfile import set_dotted, to_toml

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "scenarios" / "paper.toml"
FLAT = FormationComponent(initial=0.0, starts=(), durations=(), targets=())


def _virtual(vid: int, neighbors: tuple[int, ...], kc: float, xi0: float,
             law: CoordinationLaw, event: EventTrigger = DEFAULT_EVENT,
             dt: float = 0.05, h: float = 10.0) -> AgentCore:
    return AgentCore(AgentConfig(
        vehicle_id=vid, t0=0.0, dt=dt, h=h, v_L=1.0, kc=kc, neighbors=neighbors,
        formation=FLAT, telemetry_period=1.0, plant=None, xi0=xi0, law=law, event=event))


def test_zoh_holds_chi_hat_and_matches_the_closed_form() -> None:
    """Leader chi_1(t) = 1 + t delivered at t_k = 10 k: with the hold, chi_hat_1 = c_k =
    1 + t_k on [t_k, t_k+1), so chi' = v_L - k (chi - c_k) and
    chi(t) = c_k + v_L/k + (chi(t_k) - c_k - v_L/k) exp(-k (t - t_k))."""
    k, h = 0.07, 10.0
    a = _virtual(2, (1,), k, 5.0, CoordinationLaw.ZOH)
    chi_k = 5.0  # chi(t_k)
    for n in range(3):
        tk = n * h
        ck = 1.0 + tk
        a.advance(tk)
        a.queue(Delivery(t_deliver=tk, src=1, chi=ck, t_send=tk, seq=n))
        outs = a.advance(tk + h)
        tms = [o for o in outs if isinstance(o, Telemetry) and tk < o.t < tk + h]
        assert len(tms) == 9
        for tm in tms:
            assert dict(tm.chi_hat)[1] == ck  # held exactly between updates
            want = ck + 1.0 / k + (chi_k - ck - 1.0 / k) * math.exp(-k * (tm.t - tk))
            # RK4 global error ~ (k dt)^4 k t ~ 1e-12: atol 1e-10 (as tests/cpf/test_agent.py)
            assert_allclose(tm.chi, want, atol=1e-10)
        sent = next(o.chi for o in outs if isinstance(o, Transmission) and o.t == tk + h)
        assert_allclose(sent, ck + 1.0 / k + (chi_k - ck - 1.0 / k) * math.exp(-k * h),
                        atol=1e-10)  # same source
        chi_k = sent


def _predicted_events(e0: float, k: float, trig: EventTrigger, dt: float, t_end: float
                      ) -> list[float]:
    """Closed form of the follower's events: e(t) = e0 exp(-k t) (the leader's predictor is
    exact), the gap to its own broadcast predictor |e(t) - e(t_l)|, checked on t = m dt."""
    events = [0.0]
    m = 1
    while m * dt <= t_end + 1e-9:
        t = m * dt
        tl = events[-1]
        gap = abs(e0 * math.exp(-k * t) - e0 * math.exp(-k * tl))
        thr = trig.threshold(t, 0.0)
        # no grid point near a tie: RK4's 1e-12 cannot flip a decision
        assert abs(gap - thr) > 1e-8
        if t - tl >= trig.min_interval - 1e-9 and gap >= thr:
            events.append(t)
        m += 1
    return events


@pytest.mark.parametrize("trig", [
    EventTrigger(delta0=0.05),
    EventTrigger(delta0=0.02, delta1=0.5, lam=0.05, min_interval=1.5),
])
def test_event_instants_match_the_closed_form(trig: EventTrigger) -> None:
    k, dt, t_end = 0.07, 0.05, 60.0
    lead = _virtual(1, (), 0.0, 1.0, CoordinationLaw.EVENT, trig)
    foll = _virtual(2, (1,), k, 6.0, CoordinationLaw.EVENT, trig)
    lead_tx = [o for o in lead.advance(t_end) if isinstance(o, Transmission)]
    # chi_1 = 1 + t exactly: its own predictor never departs, one transmission at t0
    assert [tx.t for tx in lead_tx] == [0.0]
    foll.queue(Delivery(0.0, 1, lead_tx[0].chi, 0.0, 0))
    txs = [o for o in foll.advance(t_end) if isinstance(o, Transmission)]
    want = _predicted_events(6.0 - 1.0, k, trig, dt, t_end)
    assert len(want) > 3
    assert_allclose([tx.t for tx in txs], want, atol=1e-9)  # grid instants m dt, rounding
    assert [tx.seq for tx in txs] == list(range(len(want)))


def test_event_law_does_not_depend_on_grant_slicing() -> None:
    trig = EventTrigger(delta0=0.05, min_interval=0.3)

    def run(grants: list[float]) -> list[Telemetry | Transmission]:
        a = _virtual(2, (1,), 0.07, 6.0, CoordinationLaw.EVENT, trig)
        a.queue(Delivery(0.0, 1, 1.0, 0.0, 0))
        out: list[Telemetry | Transmission] = []
        for T in grants:
            out += a.advance(T)
        return out

    assert run([40.0]) == run([0.05 * m for m in range(1, 801)])


def _paper(**fields: object) -> str:
    doc = tomllib.loads(PAPER.read_text())
    for path, value in fields.items():
        set_dotted(doc, path.replace("__", "."), value, path)
    return to_toml(doc)


@pytest.mark.parametrize(("fields", "field", "needle"), [
    ({"coordination__law": "sometimes"}, "coordination.law", "'periodic', 'zoh', 'event'"),
    ({"coordination__event": {"delta0": 0.0}}, "coordination.event.delta0", "> 0"),
    ({"coordination__event": {"delta1": -1.0}}, "coordination.event.delta1", ">= 0"),
    ({"coordination__event": {"lambda": -0.1}}, "coordination.event.lambda", ">= 0"),
    ({"coordination__event": {"min_interval": float("nan")}},
     "coordination.event.min_interval", "finite"),
    ({"coordination__event": {"delta": 1.0}}, "coordination.event.delta", "unknown key"),
    ({"coordination__law": "zoh", "coordination__compensation": "delay"},
     "coordination.compensation", "zoh"),
    ({"coordination__law": "event", "vehicles[1]__clock_offset": 0.5},
     "vehicles[1].clock_offset", "event"),
    ({"coordination__law": "event",
      "network__tdma": {"slot": 1.0, "order": [1, 2, 3]}}, "network.tdma", "event"),
])
def test_law_fields_are_validated(fields: dict[str, object], field: str, needle: str) -> None:
    with pytest.raises(ScenarioError) as ei:
        parse_scenario(_paper(**fields))
    assert ei.value.field == field
    assert needle in ei.value.message


def test_law_parameters_are_parsed() -> None:
    scn = parse_scenario(_paper(coordination__law="event", coordination__event={
        "delta0": 0.1, "delta1": 2.0, "lambda": 0.05, "min_interval": 1.0}))
    assert scn.coordination.law is CoordinationLaw.EVENT
    assert scn.coordination.event == EventTrigger(0.1, 2.0, 0.05, 1.0)
    assert parse_scenario(_paper()).coordination.law is CoordinationLaw.PERIODIC


def test_event_law_in_the_simulator_sends_only_when_triggered() -> None:
    """The paper's example under the event law: every transmission after t0 satisfies the
    trigger against the previous one (chi_i(t) - chi_i(t_l) - v_L (t - t_l) from the
    transmitted values) and the minimum inter-event time; fewer than periodic."""
    from cpf.fleet import build_fleet
    from cpf.sim import Record, RecordKind, run_lockstep

    trig = {"delta0": 0.2, "delta1": 1.0, "lambda": 0.02, "min_interval": 2.0}
    scn = parse_scenario(_paper(coordination__law="event", coordination__event=trig,
                                time__duration=120.0))
    fleet = build_fleet(scn)
    recs: list[Record] = []
    run_lockstep(fleet.make_agents(), fleet.make_core(), recs.append)
    ev = scn.coordination.event
    for vid in scn.vehicle_ids:
        txs = [r.payload for r in recs if r.kind is RecordKind.CHI
               and isinstance(r.payload, Transmission) and r.payload.src == vid]
        assert txs[0].t == 0.0
        assert 2 <= len(txs) < 13  # periodic h = 10 s over 120 s: 13
        for a, b in itertools.pairwise(txs):
            assert b.t - a.t >= ev.min_interval - 1e-9
            gap = abs(b.chi - (a.chi + scn.coordination.v_L * (b.t - a.t)))
            assert gap >= ev.threshold(b.t, 0.0)
            assert abs(b.t / scn.time.dt - round(b.t / scn.time.dt)) < 1e-6  # on the grid


def test_a_realtime_fleet_refuses_the_event_law(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from cpf.cli import main

    scn = tmp_path / "s.toml"
    scn.write_text(_paper(coordination__law="event"))
    assert main(["run", str(scn), "--out", str(tmp_path / "t.mcap"), "--mode", "realtime",
                 "--run-dir", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "coordination.law: the event law runs in a lockstep fleet only" in err
    assert not (tmp_path / "run").exists() and not (tmp_path / "t.mcap").exists()


def test_ingress_accepts_event_transmissions_only_on_the_integration_grid() -> None:
    from cpf.errors import MessageError
    from cpf.fleet import build_fleet
    from cpf.messages import Keys
    from cpf.network.ingress import Bounds, Ingress, RejectLog

    scn = parse_scenario(_paper(coordination__law="event"))
    fleet = build_fleet(scn)
    ing = Ingress(Keys("paper"), Bounds.of(fleet.configs, fleet.t_end),
                  RejectLog(lambda _rec: None))
    chi = fleet.make_agents()[1].chi
    # an event at t = 123.45 s = 2469 dt (any seq: the event law has no schedule)
    ing.check_transmission(Transmission(src=1, seq=3, t=123.45, chi=chi + 123.45), 200.0)
    with pytest.raises(MessageError, match="not an integration instant"):
        ing.check_transmission(Transmission(src=1, seq=4, t=123.47, chi=chi), 200.0)
    with pytest.raises(MessageError, match="after the end of the run"):
        ing.check_transmission(Transmission(src=1, seq=5, t=400.0, chi=chi), 500.0)
