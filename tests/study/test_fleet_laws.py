"""The zero-order-hold law in a lockstep fleet equals `cpf simulate` (the event law is
refused by the fleet: tests/study/test_laws.py)."""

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


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_lockstep_fleet_equals_simulate_under_the_zoh_law(fleet_dir: Path, cpf: CpfCli) -> None:
    doc = tomllib.loads((ROOT / "scenarios" / "paper.toml").read_text())
    set_dotted(doc, "coordination.law", "zoh", "law")
    set_dotted(doc, "time.duration", 60.0, "duration")
    scenario = fleet_dir / "zoh.toml"
    scenario.write_text(to_toml(doc))
    out, rd = fleet_dir / "fleet.mcap", fleet_dir / "run"
    res = cpf.run("run", str(scenario), "--out", str(out), "--run-dir", str(rd), timeout=300)
    assert res.returncode == 0, res.stderr + res.stdout
    assert leftovers(fleet_dir) == []
    info = RunInfo.load(rd)
    scn = load_scenario(scenario)
    ref = fleet_dir / "sim.mcap"
    simulate(build_fleet(scn), ref, progress=None, summary=Summary())
    got, want = _by_topic(out, info.fleet), _by_topic(ref, scn.fleet)
    assert sorted(want) == sorted(got)
    assert len(want["vehicle/1/state"]) == 61
    for rel, msgs in want.items():
        assert got[rel] == msgs, rel  # bit-identical: the same AgentCore code, same grants
    # the hold: chi_hat constant between updates in the fleet's own telemetry (an update
    # sample is the left limit t_k^-, before the reset)
    s1 = got["vehicle/1/state"]
    pairs = [(a, b) for a, b in itertools.pairwise(s1) if not a["update"] and not b["update"]]
    assert len(pairs) == 6 * 8  # samples t_k + 1 .. t_k + 9 s of each of the 6 periods
    for a, b in pairs:
        assert a["chi_hat"] == b["chi_hat"]
