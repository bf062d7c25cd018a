"""The simulator over impaired networks (issue 4): reproducibility, delay compensation vs
theory, impairment windows."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import payloads
from numpy.testing import assert_allclose

from cpf.agent import Telemetry, Transmission
from cpf.fleet import build_fleet
from cpf.messages import NetEvent, Outcome
from cpf.scenario import load_scenario, parse_scenario
from cpf.sim import Record, RecordKind, run_lockstep
from cpf.theory import delayed_reset_speed

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


def _records(text: str) -> list[Record]:
    fleet = build_fleet(parse_scenario(text))
    out: list[Record] = []
    run_lockstep(fleet.make_agents(), fleet.make_core(), out.append)
    return out


def _with(base: str, network: str, compensation: str | None = None) -> str:
    text = base
    if compensation is not None:
        text = text.replace('compensation = "none"', f'compensation = "{compensation}"')
    return text + "\n" + network


PAPER = (SCENARIOS / "paper.toml").read_text()


def test_same_seed_same_trace_other_seed_other_trace() -> None:
    text = (SCENARIOS / "paper-acoustic.toml").read_text()
    a, b = _records(text), _records(text)
    assert a == b  # bit for bit: draws keyed by (seed, edge, seq), never by arrival order
    c = _records(text.replace("seed = 1", "seed = 2", 1))
    drops = [
        [ev.tx_seq for ev in payloads(rec, RecordKind.NET_EVENT, NetEvent)
         if ev.outcome is Outcome.DROPPED]
        for rec in (a, c)
    ]
    assert drops[0] != drops[1]


def _chi_at_updates(records: list[Record]) -> dict[int, list[tuple[float, float]]]:
    out: dict[int, list[tuple[float, float]]] = defaultdict(list)
    for tm in payloads(records, RecordKind.STATE, Telemetry):
        if tm.update:
            out[tm.vehicle_id].append((tm.t, tm.chi))
    return out


def _last(records: list[Record]) -> dict[int, Telemetry]:
    out: dict[int, Telemetry] = {}
    for r in records:
        if r.kind is RecordKind.STATE:
            assert isinstance(r.payload, Telemetry)
            out[r.payload.vehicle_id] = r.payload
    return out


DELAY = '[network]\n[network.delay]\nmodel = "constant"\nmean = {tau}\n'


@pytest.mark.parametrize("tau", [1.0, 3.0])
def test_constant_delay_with_and_without_compensation(tau: float) -> None:
    """Constant delay tau < h on the paper's example.

    Theory (cpf.theory.delayed_reset_speed, derived in its docstring): with the restricted
    gains every vehicle has the same k_ci d_i = k_c / h, so a plain reset that lags by
    v_L tau acts as one uniform input: the formation pattern is unchanged but the common
    speed of chi drops to s < v_L.  With compensation chi_hat_j = chi_j(t_send) + v_L tau the
    predictor is exact from the reset on and s = v_L.
    """
    a = np.log(2.0) / 10.0  # k_c* / h for the directed ring (paper: k_c* = 0.6931)
    for comp, compensated in (("delay", True), ("none", False)):
        rec = _records(_with(PAPER, DELAY.format(tau=tau), comp))
        chi = _chi_at_updates(rec)
        last = _last(rec)
        # the pattern: xi_1 - xi_2 -> 5, xi_2 - xi_3 -> -5 either way (within 0.01, issue 2)
        assert abs(last[1].xi - last[2].xi - 5.0) < 0.01
        assert abs(last[2].xi - last[3].xi + 5.0) < 0.01
        # speed of the consensus over the last 10 periods (disagreement ~0.5^20 of 5 m by then)
        t_a, c_a = chi[1][-11]
        t_b, c_b = chi[1][-1]
        s = (c_b - c_a) / (t_b - t_a)
        # the periodic solution is exact for the consensus mode; residual disagreement and
        # RK4 rounding are far below 1e-6
        assert_allclose(s, delayed_reset_speed(a, 10.0, tau, 1.0, compensated), atol=1e-6)
        if compensated:
            assert_allclose(s, 1.0, atol=1e-6)
            assert all(t.pf_error is not None and t.pf_error < 1e-3 for t in last.values())
        else:
            assert s < 1.0 - 0.02 * tau
            # the fleet is late on its schedule xi = v_L t: zeta = R (s - v_L) != 0 keeps the
            # path followers off their paths (ISS w.r.t. zeta, Lemma 1)
            assert all(t.pf_error is not None and t.pf_error > 1e-3 for t in last.values())


def test_impairment_windows_drop_what_they_cover() -> None:
    net = (
        '[network]\n'
        '[[network.windows]]\nkind = "link-down"\nt_start = 50.0\nt_end = 80.0\nedges = "2->1"\n'
        '[[network.windows]]\nkind = "partition"\nt_start = 100.0\nt_end = 120.0\n'
        'groups = [[1, 2], [3]]\n'
    )
    rec = _records(PAPER + "\n" + net)
    evs = payloads(rec, RecordKind.NET_EVENT, NetEvent)
    dropped = {(e.src, e.dst, e.t_send): e.reason for e in evs if e.outcome is Outcome.DROPPED}
    assert dropped == {
        (2, 1, 50.0): "link-down", (2, 1, 60.0): "link-down", (2, 1, 70.0): "link-down",
        (3, 2, 100.0): "partition", (1, 3, 100.0): "partition",
        (3, 2, 110.0): "partition", (1, 3, 110.0): "partition",
    }
    last = _last(rec)  # a lost message leaves the predictor running: still converges
    assert abs(last[1].xi - last[2].xi - 5.0) < 0.01


def test_acoustic_delays_are_distance_over_c() -> None:
    rec = _records((SCENARIOS / "paper-acoustic.toml").read_text())
    pos: dict[tuple[int, float], tuple[float, float]] = {}
    for r in rec:
        if r.kind is RecordKind.STATE:
            tm = r.payload
            assert isinstance(tm, Telemetry) and tm.eta is not None
            pos[(tm.vehicle_id, tm.t)] = (tm.eta[0], tm.eta[1])
    n = 0
    for ev in payloads(rec, RecordKind.NET_EVENT, NetEvent):
        if ev.outcome is Outcome.DELIVERED:
            assert ev.delay is not None
            ps = pos[(ev.src, ev.t_send)]
            # receiver: its position at its last grid point <= t_send; t_send is on the grid
            pd = pos.get((ev.dst, ev.t_send))
            if pd is None:
                continue
            d = float(np.hypot(ps[0] - pd[0], ps[1] - pd[1]))
            # delay = airtime 64 bit / 80 bit/s + distance / 1500 m/s (exact)
            assert_allclose(ev.delay, 0.8 + d / 1500.0, atol=1e-12)
            n += 1
    assert n > 50


def test_tdma_instants_as_configured() -> None:
    scn = load_scenario(SCENARIOS / "paper-acoustic.toml")
    fleet = build_fleet(scn)
    rec: list[Record] = []
    run_lockstep(fleet.make_agents(), fleet.make_core(), rec.append)
    sends: dict[int, list[float]] = defaultdict(list)
    for r in rec:
        if r.kind is RecordKind.CHI:
            assert isinstance(r.payload, Transmission)
            sends[r.payload.src].append(r.t)
    for k, vid in enumerate((1, 2, 3)):  # slot 2 s, order 1, 2, 3
        assert sends[vid][:3] == [2.0 * k, 10.0 + 2.0 * k, 20.0 + 2.0 * k]
