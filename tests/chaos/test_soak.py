"""Soak: 10 vehicles on a complete graph, h = 1 s, loss and duplication on, realtime for
10 minutes of simulated time at 10 x.  Every transmission must be accounted for, edge by
edge, as delivered or dropped with a reason; nothing rejected, nothing missing."""

from __future__ import annotations

import json
from collections import Counter, defaultdict

import pytest
from conftest import CpfCli, line_fleet, only_fell_behind

from cpf.rundir import RunInfo
from cpf.trace import iter_messages, read_metadata

DURATION = 600.0  # s simulated: the "at least 10 minutes"
#: What this 2-core machine sustains with margin while other work loads both cores: at
#: 30 x a period is 33 ms of wall time, and under load a transmission sometimes went more
#: than a period late (the shim's keep-up watchdog then fails the run); 10 x gives 100 ms.
SPEED = "10"
N = 10


@pytest.mark.integration
@pytest.mark.slow
@pytest.mark.timeout(300)
def test_soak_every_transmission_is_accounted_for(cpf: CpfCli) -> None:
    scn = line_fleet(cpf.cwd / "soak.toml", N, duration=DURATION, h=1.0,
                     topology="complete", mode="realtime")
    scn.write_text(scn.read_text() + "[network]\n[network.loss]\nmodel = \"bernoulli\"\n"
                   "p = 0.1\n[network.duplicate]\np = 0.05\n")
    rd, out = cpf.cwd / "run", cpf.cwd / "soak.mcap"
    res = cpf.run("run", str(scn), "--out", str(out), "--run-dir", str(rd), "--mode",
                  "realtime", "--speed", SPEED, timeout=280)
    # a loaded machine may miss a period now and then: reported, and only that
    assert res.returncode == 0 or only_fell_behind(out), res.stderr + res.stdout
    info = RunInfo.load(rd)
    F = info.fleet

    # every vehicle transmitted at every instant t0 + k h, k = 0..600, once
    sent: dict[int, list[int]] = {}
    for vid in range(1, N + 1):
        sent[vid] = [m.data["seq"] for m in iter_messages(out, [f"cpf/{F}/vehicle/{vid}/chi"])]
        assert sent[vid] == list(range(int(DURATION) + 1)), vid
    # each transmission on each of its 9 edges: delivered (1 or 2 copies) or dropped
    per_edge: dict[tuple[int, int, int], Counter[str]] = defaultdict(Counter)
    seqs = []
    for m in iter_messages(out, [f"cpf/{F}/net/event"]):
        e = m.data
        seqs.append(e["seq"])
        per_edge[(e["src"], e["tx_seq"], e["dst"])][
            e["outcome"] if e["outcome"] == "delivered" else f"dropped:{e['reason']}"] += 1
    assert sorted(seqs) == list(range(len(seqs)))  # the shim's event counter has no gap
    expected_edges = {(src, s, dst) for src in sent for s in sent[src]
                      for dst in range(1, N + 1) if dst != src}
    assert set(per_edge) == expected_edges  # nothing unexplained, nothing missing
    outcomes: Counter[str] = Counter()
    for c in per_edge.values():
        assert set(c) <= {"delivered", "dropped:loss"}, c
        # one fate per transmission and edge: dropped, or delivered once or twice
        assert c == Counter({"dropped:loss": 1}) or c["delivered"] in (1, 2), c
        outcomes.update(c)
    total = len(expected_edges)
    # the link models did what the scenario says: 10 % loss, 5 % duplicates (binomial
    # bounds at about 6 sigma on 54,090 edges)
    assert abs(outcomes["dropped:loss"] / total - 0.10) < 0.01, outcomes
    dup = sum(1 for c in per_edge.values() if c["delivered"] == 2)
    assert abs(dup / (total - outcomes["dropped:loss"]) - 0.05) < 0.01, dup
    meta = read_metadata(out)["cpf.logger"]
    assert meta["end"] == "ended" and json.loads(meta["missing_at_end"]) == {}
    assert meta["rejected_total"] == "0"
    assert [m.data for m in iter_messages(out, [f"cpf/{F}/net/reject"])] == []
