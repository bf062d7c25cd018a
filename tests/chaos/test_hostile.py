"""Chaos on a real fleet: ordinary traffic that once deadlocked the shim, and hostile
messages sent with a vehicle's own credentials.  The fleet must carry on, every honest
vehicle exit 0, and every rejection be counted and recorded."""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, CpfCli, line_fleet

from cpf.network.zenoh_config import CHI_EGRESS_LIMIT
from cpf.rundir import RunInfo, read_secret
from cpf.trace import iter_messages, read_metadata


def _results(rd: Path) -> dict[str, dict[str, Any]]:
    return {p["program"]: p for p in json.loads((rd / "result.json").read_text())["programs"]}


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_complete_graph_of_10_at_speed_60_does_not_hang(cpf: CpfCli) -> None:
    """10 vehicles, complete graph, h = 1 s, realtime at 60 x: this hung the shim (a
    callback holding the shim's lock while its own subscriber's queue filled).  Every
    transmission must be routed and recorded: 121 per vehicle x 9 receivers.  On a busy
    machine the fleet may not keep up with 60 x (16.7 ms of wall time per period): then
    the run must say so and fail with that fault only, never report success."""
    scn = line_fleet(cpf.cwd / "fleet.toml", 10, duration=120.0, h=1.0, topology="complete",
                      mode="realtime")
    rd, out = cpf.cwd / "run", cpf.cwd / "rt.mcap"
    res = cpf.run("run", str(scn), "--out", str(out), "--run-dir", str(rd), "--mode",
                  "realtime", "--speed", "60", timeout=200)
    info = RunInfo.load(rd)
    status = [m.data for m in iter_messages(out, [f"cpf/{info.fleet}/net/status"])]
    behind = [st for st in status if st["state"] == "behind"]
    if res.returncode != 0:
        assert behind, res.stderr + res.stdout
        assert "does not keep up with speed 60" in res.stderr + res.stdout
        faults = status[-1]["faults"]  # the 'ended' status: nothing else went wrong
        assert status[-1]["state"] == "ended" and faults
        assert all("does not keep up" in f for f in faults), faults
    else:
        assert behind == []
    events = [m.data for m in iter_messages(out, [f"cpf/{info.fleet}/net/event"])]
    assert len(events) == 121 * 10 * 9
    assert all(e["outcome"] == "delivered" for e in events)
    meta = read_metadata(out)["cpf.logger"]
    assert meta["end"] == "ended" and json.loads(meta["missing_at_end"]) == {}
    assert meta["rejected_total"] == "0"


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_hostile_messages_are_refused_counted_and_survived(cpf: CpfCli) -> None:
    """With vehicle 1's credentials (the ACL lets it use only its own chi and state keys):
    deep nesting, a 401-digit t, chi = 1e300, seq = 10**18, t = -50 and t = 1e12, three
    10 MB state messages, "v": true, and a flood of 20,000 junk puts.  The shim and the
    logger survive, vehicles 2 and 3 exit 0 and do not diverge, vehicle 1's real
    transmissions are all routed, and every refusal is counted; the run's exit status says
    that messages were rejected."""
    import zenoh

    from cpf.network.zenoh_config import client_config

    rd, out = cpf.cwd / "run", cpf.cwd / "paper.mcap"
    run = cpf.start("run", str(ROOT / "scenarios" / "paper.toml"), "--out", str(out),
                    "--run-dir", str(rd), "--mode", "realtime", "--speed", "20")
    run.wait_line(r"all \d+ processes alive", 120)
    info = RunInfo.load(rd)
    chi, state = f"cpf/{info.fleet}/vehicle/1/chi", f"cpf/{info.fleet}/vehicle/1/state"
    big = b'{"v":1,"id":1,"pad":"' + b"x" * (10 * 1024 * 1024) + b'"}'
    hostile = [
        (state, b"[" * 100_000),
        (state, b'{"v":1,"id":1,"seq":1,"t":' + b"1" * 401 + b"}"),
        (chi, b'{"v":1,"id":1,"seq":1,"t":10.0,"chi":1e300}'),
        (chi, b'{"v":1,"id":1,"seq":1000000000000000000,"t":10.0,"chi":0.0}'),
        (chi, b'{"v":1,"id":1,"seq":1,"t":-50.0,"chi":0.0}'),
        (chi, b'{"v":1,"id":1,"seq":2,"t":1000000000000.0,"chi":0.0}'),
        (chi, b'{"v":true,"id":1,"seq":3,"t":30.0,"chi":0.0}'),
        (chi, b'{"v":1,"id":1,"pad":"' + b"x" * 3000 + b'"}'),  # over 2 KiB: no client
        (state, big), (state, big), (state, big),
    ]
    flood = 20_000
    cfg = client_config(info.router_port, user="vehicle-1",
                        password=read_secret(info, "vehicle-1"))
    block = zenoh.CongestionControl.BLOCK  # the sender drops nothing: all must be counted
    with zenoh.open(cfg) as session:
        for key, payload in hostile:
            session.put(key, payload, congestion_control=block)
        for n in range(flood):
            session.put(chi, b"junk %d" % n, congestion_control=block)
    rc, stdout = run.wait(240)
    progs = _results(rd)
    assert {progs[f"vehicle-{i}"]["exitstatus"] for i in (1, 2, 3)} == {0}, stdout
    assert progs["shim"]["exitstatus"] == 4, stdout  # completed, messages rejected
    assert progs["logger"]["exitstatus"] == 4, stdout
    assert rc != 0, stdout  # the run reports the rejections as not clean

    recs = [m.data for m in iter_messages(out, [f"cpf/{info.fleet}/net/reject"])]
    counted: Counter[str] = Counter()
    for r in recs:
        assert r["key"] in (chi, state)
        counted[r["reason"]] += r["count"]
    # every hostile message was refused by the shim and accounted in its records
    assert sum(counted.values()) == len(hostile) + flood, counted
    # 3 x 10 MB, 100 kB of "[", the 3 KB chi (which only the shim saw)
    assert counted["size"] == 5 and counted["schema"] == 1
    # vehicle 1's 31 real transmissions were all routed (nothing poisoned its sequence)
    events = [m.data for m in iter_messages(out, [f"cpf/{info.fleet}/net/event"])]
    assert len([e for e in events if e["src"] == 1]) == 31
    # nobody diverged: every vehicle's chi stays within a few path lengths
    for vid in (2, 3):
        topic = f"cpf/{info.fleet}/vehicle/{vid}/state"
        chis = [m.data["chi"] for m in iter_messages(out, [topic])]
        assert chis and max(abs(c) for c in chis) < 1e3
    # the logger kept vehicle 1's real transmissions and only them
    real = [m.data for m in iter_messages(out, [chi])]
    assert [d["seq"] for d in real] == list(range(31))
    meta = read_metadata(out)["cpf.logger"]
    assert meta["end"] == "ended" and json.loads(meta["missing_at_end"]) == {}
    # 1 -> 3 was a direct edge: vehicle 3 received vehicle 1's chi from Zenoh itself, the
    # hostile ones too, and refused each (the shim's checks) or cut the flood before
    # reading it (what it took before the cut it judged; after, it counts what it cut,
    # vehicle 1's real chi among them: all 31 are accounted one way or the other).  The
    # shim, whose allowance is smaller, took the edge back at the flood and forwarded 1's
    # chi from then on: vehicle 3 applied each of the 30 real ones before the end once
    # (a copy that came both ways is dropped as a duplicate)
    assert "shim: vehicle 1 published chi beyond" in (rd / "logs" / "shim.log").read_text()
    v3 = (rd / "logs" / "vehicle-3.log").read_text()
    m = re.search(r"direct edges from \[1\]: (\d+) accepted, (\d+) refused, 0 from "
                  r"non-neighbours \(not applied\), 0 judged", v3)
    assert m is not None, v3
    cut = re.search(r"direct chi over the rate allowance, not read: \{1: (\d+)\}", v3)
    n_cut = 0 if cut is None else int(cut.group(1))
    # (a chi over 2 KiB never reaches a client: only the shim saw it)
    n_chi = sum(1 for key, raw in hostile if key == chi and len(raw) <= CHI_EGRESS_LIMIT)
    got = int(m.group(1)) + int(m.group(2)) + n_cut
    assert got == n_chi + flood + 31, v3
    assert "vehicle 1 sent chi beyond the direct allowance" in v3, v3
    assert n_cut > 0, v3  # 20,000 at once: beyond the burst allowance (1,000)
    done = re.search(r"deliveries (\d+), .* (\d+) stale or duplicate", v3)
    assert done is not None and int(done.group(1)) - int(done.group(2)) == 30, v3
    # no lost vehicle: they all finished
    statuses = [m.data for m in iter_messages(out, [f"cpf/{info.fleet}/net/status"])]
    assert [s["state"] for s in statuses] == ["ended"] and statuses[-1]["lost"] == []
