"""Whole-scenario fleet runs on localhost (issue 3): lockstep equals `cpf simulate`, realtime
converges like the reference.  Each test starts a real supervisord, Zenoh router, logger and one
OS process per vehicle."""

from __future__ import annotations

import json
import math
import os
import re
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from conftest import ROOT, CpfCli, ShortScenario, leftovers, only_fell_behind

from cpf.commands import Summary, simulate
from cpf.fleet import build_fleet
from cpf.rundir import RunInfo
from cpf.scenario import load_scenario
from cpf.trace import iter_messages, read_metadata

STATE_FIELDS = ("t", "eta", "nu", "tau", "gamma", "xi", "chi", "phi", "phi_dot", "pf_error",
                "zeta", "v_d", "z1", "z2", "V", "chi_hat", "update", "seq")


def _flat(v: float | list[float] | dict[str, float] | None) -> list[float]:
    if v is None:
        return []
    if isinstance(v, dict):
        return [float(v[k]) for k in sorted(v)]
    if isinstance(v, list):
        return [float(x) for x in v]
    return [float(v)]


def _states(path: Path, fleet: str) -> dict[int, list[dict[str, Any]]]:
    out: dict[int, list[dict[str, Any]]] = defaultdict(list)
    for m in iter_messages(path):
        parts = m.topic.split("/")
        if parts[1] == fleet and len(parts) == 5 and parts[4] == "state":
            out[int(parts[3])].append(m.data)
    for v in out.values():
        v.sort(key=lambda d: d["seq"])
    return out


def _fleet_run(cpf: CpfCli, scenario: Path, *extra: str) -> tuple[Path, RunInfo, str]:
    out = cpf.cwd / "fleet.mcap"
    rd = cpf.cwd / "run"
    res = cpf.run("run", str(scenario), "--out", str(out), "--run-dir", str(rd), *extra,
                  timeout=300)
    # realtime on a machine loaded on purpose may miss a period: reported, and only that
    assert res.returncode == 0 or ("realtime" in extra and only_fell_behind(out)), (
        res.stderr + res.stdout)
    assert leftovers(cpf.cwd) == []
    return out, RunInfo.load(rd), res.stderr


def _check_processes(info: RunInfo, n_vehicles: int) -> None:
    procs = json.loads((info.path / "processes.json").read_text())
    vehicles = [p for p in procs if p["role"] == "vehicle"]
    assert len(vehicles) == n_vehicles
    pids = [p["pid"] for p in procs]
    assert len(set(pids)) == len(pids), "every process has its own pid"
    assert os.getpid() not in pids
    launcher_meta = json.loads((info.path / "result.json").read_text())
    assert launcher_meta["ok"] is True


@pytest.mark.integration
@pytest.mark.timeout(300)
@pytest.mark.parametrize(
    "name", ["paper.toml", "leader6.toml", "paper-switch.toml", "paper-acoustic.toml",
             "paper-sonar.toml"]
)
def test_lockstep_fleet_equals_simulate(fleet_dir: Path, cpf: CpfCli, name: str) -> None:
    scenario = ROOT / "scenarios" / name
    out, info, _ = _fleet_run(cpf, scenario)
    scn = load_scenario(scenario)
    _check_processes(info, len(scn.vehicles))
    ref = fleet_dir / "sim.mcap"
    simulate(build_fleet(scn), ref, progress=None, summary=Summary())
    got, want = _states(out, info.fleet), _states(ref, scn.fleet)
    assert sorted(got) == sorted(want) == list(scn.vehicle_ids)
    for vid in want:
        assert len(got[vid]) == len(want[vid]), vid
        for a, b in zip(got[vid], want[vid], strict=True):
            for f in STATE_FIELDS:
                xa, xb = _flat(a[f]), _flat(b[f])
                assert len(xa) == len(xb), (vid, f)
                # issue 3: every state field within 1e-9 (same code, same event instants:
                # in practice bit-identical)
                assert all(abs(p - q) <= 1e-9 for p, q in zip(xa, xb, strict=True)), (vid, f)

    # every other topic of the simulator too: transmissions, net events, topology versions
    def by_topic(path: Path, fleet: str) -> dict[str, list[dict[str, Any]]]:
        out_: dict[str, list[dict[str, Any]]] = defaultdict(list)
        for m in iter_messages(path):
            rel = m.topic.split("/", 2)[2]
            if m.topic.split("/")[1] == fleet and not rel.endswith("state"):
                out_[rel].append(m.data)
        return {k: sorted(v, key=lambda d: (d.get("seq", 0), d.get("version", 0)))
                for k, v in out_.items()}

    mine, theirs = by_topic(out, info.fleet), by_topic(ref, scn.fleet)
    assert set(theirs) <= set(mine)
    for rel, msgs in theirs.items():
        assert mine[rel] == msgs, rel
    meta = read_metadata(out)
    assert meta["cpf.logger"]["rejected_total"] == "0"


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_realtime_speed_30_converges_like_the_reference(cpf: CpfCli) -> None:
    scenario = ROOT / "scenarios" / "paper.toml"
    out, info, stderr = _fleet_run(cpf, scenario, "--mode", "realtime", "--speed", "30")
    # progress while it runs: the shim's simulated time, from its status answers
    assert re.search(r"t = \d+\.\d s \(\d+ %\)", stderr), stderr
    _check_processes(info, 3)
    st = _states(out, info.fleet)
    last = {vid: s[-1] for vid, s in st.items()}
    assert all(math.isclose(s["t"], 300.0) for s in last.values())
    # issue 3: xi_1 - xi_2 within 0.1 of 5 and every path error below 0.05 m at the end
    assert abs(last[1]["xi"] - last[2]["xi"] - 5.0) < 0.1
    assert abs(last[2]["xi"] - last[3]["xi"] + 5.0) < 0.1
    for vid, s in last.items():
        assert s["pf_error"] < 0.05, vid
    chis = [m.data for m in iter_messages(out) if m.topic.endswith("/chi")]
    assert len(chis) == 93 and all("wall_ns" in c for c in chis)
    # the paper's ring is ideal: every edge is direct (Zenoh carries the chi to the
    # receiver, the shim accounts it); every receiver accepted the 30 before the end (the
    # last, at t_end, comes after its final state) and refused none
    logs = info.path / "logs"
    shim_log = (logs / "shim.log").read_text()
    assert "shim: 3 direct edges" in shim_log, shim_log
    # (its summary counts what it routed by t_end; the last instant's may come after it)
    routed = re.search(r"shim: 0 grants, (\d+) delivered, 0 dropped", shim_log)
    direct = re.search(r"shim: (\d+) of the deliveries were on direct edges", shim_log)
    assert routed and direct and routed.group(1) == direct.group(1), shim_log
    for vid, src in ((1, 2), (2, 3), (3, 1)):
        text = (logs / f"vehicle-{vid}.log").read_text()
        assert (f"direct edges from [{src}]: 30 accepted, 0 refused, 0 from non-neighbours "
                "(not applied), 0 judged under an old topology") in text, text


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_live_topology_change_and_refusal(fleet_dir: Path, cpf: CpfCli,
                                          short_scenario: ShortScenario) -> None:
    """`cpf topology set` on a running realtime fleet: an invalid request is refused (exit 1,
    reason printed, nothing changes); a valid one is accepted with an update instant at which
    every agent switches (all their samples after it carry the new version, none before).
    The run is finite (120 s at speed 5), so its end is what the test waits for."""
    scenario = short_scenario(120.0)
    rd = fleet_dir / "run"
    out = fleet_dir / "live.mcap"
    run = cpf.start("run", str(scenario), "--out", str(out), "--run-dir", str(rd), "--mode",
                    "realtime", "--speed", "5")
    run.wait_line(r"running \(realtime\)", 120)
    bad = cpf.run("topology", "set", "--run-dir", str(rd), "--edges", "2->1,3->1", timeout=90)
    assert bad.returncode == 1
    assert "rejected" in bad.stderr and "no globally reachable vertex" in bad.stderr
    unknown = cpf.run("topology", "set", "--run-dir", str(rd), "--edges", "2->1,9->2",
                      timeout=90)
    assert unknown.returncode == 1 and "9" in unknown.stderr
    ok = cpf.run("topology", "set", "--run-dir", str(rd), "--family", "biring", "--json",
                 timeout=90)
    assert ok.returncode == 0, ok.stderr
    ans = json.loads(ok.stdout.splitlines()[-1])
    assert ans["accepted"] is True and ans["version"] == 2
    t_eff = float(ans["t_effective"])
    assert t_eff % 10.0 == 0.0 and t_eff < 120.0  # an update instant t_k = k h
    rc, _ = run.wait(200)
    # on a failure, say why: the launcher's last lines and the shim's and logger's logs
    logs = {n: (rd / "logs" / f"{n}.log").read_text()[-3000:] for n in ("shim", "logger")
            if (rd / "logs" / f"{n}.log").exists()}
    assert rc == 0, (run.err[-3000:], logs)
    assert leftovers(fleet_dir) == []
    info = RunInfo.load(rd)
    tops = [m.data["version"] for m in iter_messages(out, [f"cpf/{info.fleet}/topology"])]
    assert tops == [1, 2]  # the refused requests changed nothing
    st = _states(out, info.fleet)
    for vid, samples in st.items():
        for s in samples:
            expect = 2 if s["t"] > t_eff + 1e-9 else 1
            assert s["topology_version"] == expect, (vid, s["t"], t_eff)
        assert any(s["topology_version"] == 2 for s in samples), vid


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_lost_vehicle_is_reported_with_reachability(fleet_dir: Path, cpf: CpfCli) -> None:
    """leader6 (a virtual leader informing 5 vessels, star): when the leader's process dies
    the shim reports it (status and cpf/F/net/status) and says that the remaining graph has
    no globally reachable vertex; supervisord restarts it, it rejoins (the trace records
    the outage) and `cpf down` says that it had failed."""
    import signal

    import zenoh

    from cpf.network.zenoh_config import client_config
    from cpf.rundir import read_secret

    rd = fleet_dir / "run"
    up = cpf.run("up", str(ROOT / "scenarios" / "leader6.toml"), "--speed", "2",
                 "--run-dir", str(rd), timeout=120)
    assert up.returncode == 0, up.stderr
    info = RunInfo.load(rd)
    try:
        cfg = client_config(info.router_port, user="operator",
                            password=read_secret(info, "operator"))
        with zenoh.open(cfg) as session:
            # the shim's answer is the acknowledgement (queries within a deadline, no sleep)
            def status_now() -> dict[str, Any]:
                replies = list(session.get(f"cpf/{info.fleet}/control/status", timeout=10.0))
                return json.loads(next(r.ok for r in replies if r.ok).payload.to_bytes())

            def until(pred: Callable[[dict[str, Any]], bool], what: str) -> dict[str, Any]:
                deadline = time.monotonic() + 30.0
                status = status_now()
                while not pred(status):
                    assert time.monotonic() < deadline, f"{what}: {status}"
                    status = status_now()
                return status

            procs = json.loads((rd / "processes.json").read_text())
            leader = next(p["pid"] for p in procs if p["role"] == "vehicle" and p["id"] == 1)
            os.kill(leader, signal.SIGKILL)
            # (the report while it is out; supervisord restarts it within about a second)
            until(lambda st: bool(st["lost"]) or any(
                "vehicle 1 restarted" in f for f in st["faults"]), "never reported lost")
            back = until(lambda st: any("vehicle 1 restarted" in f for f in st["faults"]),
                         "never came back")
            assert back["lost"] == [] and back["state"] == "running"
    finally:
        dn = cpf.run("down", "--run-dir", str(rd), timeout=120)
    assert leftovers(fleet_dir) == []
    # a program of the run had failed (vehicle 1 was killed and restarted): `cpf down` says so
    assert dn.returncode == 1, dn.stderr
    assert "vehicle-1 had failed and was restarted" in dn.stderr
    sts = [m.data for m in iter_messages(Path(info.out), [f"cpf/{info.fleet}/net/status"])]
    gone = [s for s in sts if s.get("state") == "vehicle-lost"]
    # the first report is the killed leader: with it out, nobody informs the vessels
    assert (gone[0]["vehicle"], gone[0]["remaining_globally_reachable"]) == (1, False)
    assert gone[0]["lost"] == [1]
    assert "NO globally reachable vertex" in gone[0]["remaining_detail"]
    rejoined = [s for s in sts if s.get("state") == "vehicle-rejoined"]
    assert [s["vehicle"] for s in rejoined] == [1]


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_shim_rejects_and_counts_bad_vehicle_messages(fleet_dir: Path, cpf: CpfCli) -> None:
    """A process holding vehicle 1's credentials publishes malformed transmissions on its own
    chi key (the only key the ACL lets it use): the shim rejects each one with its reason,
    counts it, records it on cpf/F/net/reject, and the fleet runs on."""
    import zenoh

    from cpf.network.zenoh_config import client_config
    from cpf.rundir import read_secret

    rd = fleet_dir / "run"
    up = cpf.run("up", str(ROOT / "scenarios" / "paper.toml"), "--speed", "10",
                 "--run-dir", str(rd), timeout=120)
    assert up.returncode == 0, up.stderr
    info = RunInfo.load(rd)
    key = f"cpf/{info.fleet}/vehicle/1/chi"
    bad = [
        b"{not json",
        b'{"v": 2, "id": 1, "seq": 999, "t": 0.0, "chi": 0.0}',  # schema version
        b'{"v": 1, "id": 2, "seq": 999, "t": 0.0, "chi": 0.0}',  # id of another vehicle
        b'{"v": 1, "id": 1, "seq": 0, "t": 0.0, "chi": 0.0}',  # sequence not increasing
        b'{"v": 1, "id": 1, "seq": 100000, "t": 0.0, "chi": NaN}',  # not finite
    ]
    want = {"json": 1, "schema": 1, "sender": 1, "sequence": 1, "nonfinite": 1}
    try:
        cfg = client_config(info.router_port, user="vehicle-1",
                            password=read_secret(info, "vehicle-1"))
        op = client_config(info.router_port, user="operator",
                           password=read_secret(info, "operator"))
        with zenoh.open(cfg) as vsession:
            for payload in bad:
                vsession.put(key, payload)
        with zenoh.open(op) as session:
            # The rejections are counted by the shim's main loop; its status answer is the
            # acknowledgement we wait for (status queries within a deadline, no sleeping).
            def status_now() -> dict[str, Any]:
                replies = list(session.get(f"cpf/{info.fleet}/control/status", timeout=10.0))
                return json.loads(next(r.ok for r in replies if r.ok).payload.to_bytes())

            deadline = time.monotonic() + 60.0
            status = status_now()
            while sum(status["rejected"].values()) < len(bad) and time.monotonic() < deadline:
                status = status_now()
            assert status["rejected"] == want
            assert status["state"] == "running" and status["lost"] == []
            # 2.5 more periods of genuine traffic: the bad sequence numbers poisoned nothing
            t_bad = float(status["t"])
            while float(status["t"]) <= t_bad + 25.0 and time.monotonic() < deadline:
                status = status_now()
            assert float(status["t"]) > t_bad + 25.0
            assert status["rejected"] == want
    finally:
        cpf.run("down", "--run-dir", str(rd), timeout=120)
    assert leftovers(fleet_dir) == []
    rejects = [m.data for m in iter_messages(Path(info.out), [f"cpf/{info.fleet}/net/reject"])]
    assert sorted(r["reason"] for r in rejects) == sorted(want)
    assert all(r["key"] == key for r in rejects)


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_two_runs_at_once_do_not_see_each_other(fleet_dir: Path, cpf: CpfCli,
                                                short_scenario: ShortScenario) -> None:
    """Two fleets of the same scenario started together: each has its own fleet name, port
    and credentials; both succeed, and each trace holds only its own run's keys, exactly
    the messages of one run.  The second runs with ``--no-foxglove``: its logger writes
    the same fleet topics and none of the derived /foxglove/ channels."""
    scenario = short_scenario(60.0)
    runs = []
    for k in (1, 2):
        rd = fleet_dir / f"run{k}"
        runs.append((rd, fleet_dir / f"t{k}.mcap", cpf.start(
            "run", str(scenario), "--out", str(fleet_dir / f"t{k}.mcap"), "--run-dir", str(rd),
            *(["--no-foxglove"] if k == 2 else []))))
    for _rd, _out, launched in runs:
        rc, _ = launched.wait(240)
        assert rc == 0, launched.err
    assert leftovers(fleet_dir) == []
    infos = [RunInfo.load(rd) for rd, _, _ in runs]
    assert infos[0].fleet != infos[1].fleet and infos[0].router_port != infos[1].router_port
    counts = []
    for info, (_rd, out, _l) in zip(infos, runs, strict=True):
        # the fleet's keys (the /foxglove/... channels are derived by the logger)
        topics = [m.topic for m in iter_messages(out) if not m.topic.startswith("/foxglove/")]
        assert all(t.split("/")[1] == info.fleet for t in topics), "a key of the other run"
        counts.append(sum(t.endswith("/state") for t in topics))
    assert counts[0] == counts[1] == 3 * 61  # 61 samples (0..60 s) per vehicle, nothing more
    fox = [{m.topic for m in iter_messages(out) if m.topic.startswith("/foxglove/")}
           for _rd, out, _l in runs]
    assert fox[0] == {"/foxglove/scene"} | {f"/foxglove/vehicle/{i}/{leaf}" for i in (1, 2, 3)
                                            for leaf in ("pose", "location")}
    assert fox[1] == set()
    assert infos[0].foxglove and not infos[1].foxglove
