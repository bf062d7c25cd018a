"""The zero-order-hold and event-triggered laws in a lockstep fleet equal `cpf simulate`
(a realtime fleet refuses the event law: tests/study/test_laws.py)."""

from __future__ import annotations

import itertools
import tomllib
from collections import defaultdict
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, CpfCli, leftovers

from cpf.commands import Summary, simulate
from cpf.fleet import build_fleet
from cpf.rundir import RunInfo
from cpf.scenario import load_scenario
from cpf.study.sweepfile import set_dotted, to_toml
from cpf.trace import iter_messages


def _by_topic(path: Path, fleet: str) -> dict[str, list[dict[str, Any]]]:
    """Every message of the fleet's vehicle, topology and net-event topics, by topic."""
    out: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for m in iter_messages(path):
        parts = m.topic.split("/")
        rel = "/".join(parts[2:])
        if parts[1] == fleet and (rel.endswith(("state", "chi")) or rel in (
                "topology", "net/event")):
            out[rel].append(m.data)
    return {k: sorted(v, key=lambda d: (d.get("seq", 0), d.get("version", 0)))
            for k, v in out.items()}


def _fleet_and_reference(fleet_dir: Path, cpf: CpfCli, **fields: Any
                         ) -> tuple[dict[str, list[dict[str, Any]]], int]:
    """The paper's example (60 s) with ``fields`` set, as a lockstep fleet and by `cpf
    simulate`: asserts every message equal, returns the fleet's messages and rounds."""
    doc = tomllib.loads((ROOT / "scenarios" / "paper.toml").read_text())
    set_dotted(doc, "time.duration", 60.0, "duration")
    for path, value in fields.items():
        set_dotted(doc, path.replace("__", "."), value, path)
    scenario = fleet_dir / "law.toml"
    scenario.write_text(to_toml(doc))
    out, rd = fleet_dir / "fleet.mcap", fleet_dir / "run"
    res = cpf.run("run", str(scenario), "--out", str(out), "--run-dir", str(rd), timeout=300)
    assert res.returncode == 0, res.stderr + res.stdout
    assert leftovers(fleet_dir) == []
    info = RunInfo.load(rd)
    scn = load_scenario(scenario)
    ref = fleet_dir / "sim.mcap"
    stats = simulate(build_fleet(scn), ref, progress=None, summary=Summary())
    got, want = _by_topic(out, info.fleet), _by_topic(ref, scn.fleet)
    assert sorted(want) == sorted(got)
    for rel, msgs in want.items():
        assert got[rel] == msgs, rel  # bit-identical: the same AgentCore code, same grants
    return got, stats.grants


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_lockstep_fleet_equals_simulate_under_the_zoh_law(fleet_dir: Path, cpf: CpfCli) -> None:
    got, _ = _fleet_and_reference(fleet_dir, cpf, coordination__law="zoh")
    assert len(got["vehicle/1/state"]) == 61
    # the hold: chi_hat constant between updates in the fleet's own telemetry (an update
    # sample is the left limit t_k^-, before the reset)
    s1 = got["vehicle/1/state"]
    pairs = [(a, b) for a, b in itertools.pairwise(s1) if not a["update"] and not b["update"]]
    assert len(pairs) == 6 * 8  # samples t_k + 1 .. t_k + 9 s of each of the 6 periods
    for a, b in pairs:
        assert a["chi_hat"] == b["chi_hat"]


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_lockstep_fleet_equals_simulate_under_the_event_law(fleet_dir: Path,
                                                            cpf: CpfCli) -> None:
    got, rounds = _fleet_and_reference(
        fleet_dir, cpf, coordination__law="event",
        coordination__event={"delta0": 0.05, "min_interval": 2.0})
    assert rounds == 60 / 0.05 + 1  # one lockstep round per integration step (and t0)
    for vid in (1, 2, 3):
        txs = got[f"vehicle/{vid}/chi"]
        assert 2 <= len(txs) < 31  # at least t0 and one event; at most one per 2 s
        assert all(b["t"] - a["t"] >= 2.0 - 1e-9 for a, b in itertools.pairwise(txs))
