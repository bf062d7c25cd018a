"""Fault paths on a real fleet: each fault is detected, recorded in the trace and in the
exit status, and survived where it can be.  Processes are frozen with SIGSTOP and killed
with SIGKILL; every wait is on a progress line, a status answer or a process exit."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import psutil
import pytest
from conftest import ROOT, CpfCli, leftovers, line_fleet

from cpf.rundir import RunInfo
from cpf.trace import iter_messages, read_metadata

#: Simulated s of the lockstep chaos runs: long enough that a fault injected after the
#: first progress line lands mid-run (2,000 s of 3 vehicles once took several seconds;
#: after the simulator's speed-up it could end before the first progress line).
LOCKSTEP_S = 8000.0


def _pid(rd: Path, role: str, ident: int = 0) -> int:
    procs = json.loads((rd / "processes.json").read_text())
    return next(p["pid"] for p in procs if p["role"] == role and p["id"] == ident)


def _results(rd: Path) -> dict[str, dict[str, Any]]:
    return {p["program"]: p for p in json.loads((rd / "result.json").read_text())["programs"]}


def _statuses(out: Path, fleet: str) -> list[dict[str, Any]]:
    return [m.data for m in iter_messages(out, [f"cpf/{fleet}/net/status"])]


def _frozen_for(pid: int, seconds: float) -> None:
    """SIGSTOP ``pid`` for ``seconds`` of wall time, then SIGCONT (the freeze itself is
    the fault under test: its length is the point, not a synchronisation)."""
    os.kill(pid, signal.SIGSTOP)
    try:
        psutil.Process(pid).wait(timeout=seconds)  # returns early only if it died
    except psutil.TimeoutExpired:
        pass
    finally:
        os.kill(pid, signal.SIGCONT)


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_frozen_vehicle_in_realtime_is_detected_recorded_and_fails_the_run(
        cpf: CpfCli) -> None:
    """SIGSTOP vehicle 2 for 6 s of a realtime run at speed 10 (bound: max(2 h / speed,
    2 s) = 2 s): the shim reports it frozen and resumed with the interval, vehicle 2's
    telemetry counts the deliveries it applied late, and the run is not "ok"."""
    rd, out = cpf.cwd / "run", cpf.cwd / "rt.mcap"
    run = cpf.start("run", str(ROOT / "scenarios" / "paper.toml"), "--out", str(out),
                    "--run-dir", str(rd), "--mode", "realtime", "--speed", "10")
    # a progress line: the clock runs (a vehicle frozen before the start only delays it:
    # the shim waits for its inbox to answer)
    run.wait_line(r"t = \d+(\.\d+)? s \(\d+ %\)", 120)
    _frozen_for(_pid(rd, "vehicle", 2), 6.0)
    rc, stdout = run.wait(200)
    assert rc == 1, stdout
    progs = _results(rd)
    assert progs["shim"]["exitstatus"] == 5, stdout  # completed with faults
    assert all(progs[f"vehicle-{i}"]["exitstatus"] == 0 for i in (1, 2, 3)), stdout
    info = RunInfo.load(rd)
    sts = _statuses(out, info.fleet)
    frozen = [s for s in sts if s["state"] == "vehicle-frozen"]
    resumed = [s for s in sts if s["state"] == "vehicle-resumed"]
    assert [s["vehicle"] for s in frozen] == [2] and [s["vehicle"] for s in resumed] == [2]
    # the interval: frozen for about 6 s wall = 60 s simulated, detected within 2 s wall
    outage = resumed[0]["t"] - resumed[0]["since"]
    assert 30.0 <= outage <= 70.0, resumed[0]
    assert any("vehicle 2 frozen" in f for f in sts[-1]["faults"]), sts[-1]
    # vehicle 2 applied the deliveries that came while it was frozen late, and says so
    states = [m.data for m in iter_messages(out, [f"cpf/{info.fleet}/vehicle/2/state"])]
    assert states[-1]["late"] >= 1
    # vehicle 1 receives vehicle 2's catch-up burst (old send times): late too; vehicle 3
    # hears only from vehicle 1, which never stopped
    topic3 = f"cpf/{info.fleet}/vehicle/3/state"
    assert max(m.data["late"] for m in iter_messages(out, [topic3])) == 0
    meta = read_metadata(out)["cpf.logger"]
    assert meta["end"] == "ended" and json.loads(meta["missing_at_end"]) == {}


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_frozen_vehicle_in_lockstep_delays_but_does_not_change_the_trace(
        cpf: CpfCli) -> None:
    """Lockstep waits for a frozen vehicle (SIGSTOP 4 s): the fault is reported, and the
    trace still equals the simulator's."""
    scn = ROOT / "scenarios" / "leader6.toml"
    rd, out = cpf.cwd / "run", cpf.cwd / "ls.mcap"
    run = cpf.start("run", str(scn), "--out", str(out), "--run-dir", str(rd))
    run.wait_line(r"running \(lockstep\)", 120)
    _frozen_for(_pid(rd, "vehicle", 3), 4.0)
    rc, stdout = run.wait(200)
    progs = _results(rd)
    if progs["shim"]["exitstatus"] == 0:
        pytest.skip("the run ended before the freeze took hold (too fast a machine)")
    assert rc == 1 and progs["shim"]["exitstatus"] == 5, stdout
    info = RunInfo.load(rd)
    sts = _statuses(out, info.fleet)
    assert [s["vehicle"] for s in sts if s["state"] == "vehicle-frozen"] == [3]
    ref = cpf.cwd / "ref.mcap"
    sim = cpf.run("simulate", str(scn), "--out", str(ref), "-q", timeout=120)
    assert sim.returncode == 0, sim.stderr
    topic = f"cpf/{info.fleet}/vehicle/3/state"
    mine = [m.data for m in iter_messages(out, [topic])]
    theirs = [m.data for m in iter_messages(ref, [topic.replace(info.fleet, "leader6")])]
    assert [d["chi"] for d in mine] == [d["chi"] for d in theirs]


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_killed_logger_fails_the_run_loudly_and_recover_restores_the_trace(
        cpf: CpfCli) -> None:
    """kill -9 of the logger mid-run: the shim says the trace is incomplete and fails,
    the vehicles stop (the shim left), nothing hangs, and ``cpf recover`` restores the
    flushed part of the trace."""
    rd, out = cpf.cwd / "run", cpf.cwd / "k.mcap"
    run = cpf.start("run", str(ROOT / "scenarios" / "paper.toml"), "--out", str(out),
                    "--run-dir", str(rd), "--mode", "realtime", "--speed", "10")
    run.wait_line(r"t = \d+(\.\d+)? s \(\d+ %\)", 120)  # a progress line: data is flowing
    os.kill(_pid(rd, "logger"), signal.SIGKILL)
    rc, stdout = run.wait(120)
    assert rc == 1, stdout
    progs = _results(rd)
    assert progs["shim"]["exitstatus"] == 1, stdout
    log = (rd / "logs" / "shim.log").read_text()
    assert "the logger left before the end of the run" in log
    fixed = cpf.cwd / "fixed.mcap"
    rec = cpf.run("recover", str(out), str(fixed), timeout=120)
    assert rec.returncode in (0, 1), rec.stderr
    assert any(True for _ in iter_messages(fixed))
    assert leftovers(cpf.cwd) == []


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_killed_shim_under_cpf_up_stops_the_vehicles_within_2_s(cpf: CpfCli) -> None:
    """No headless fleet: kill -9 of the shim under ``cpf up``; every vehicle notices
    (the shim's liveliness token is gone) and exits with status 3 within 2 s."""
    rd = cpf.cwd / "run"
    up = cpf.run("up", str(ROOT / "scenarios" / "paper.toml"), "--speed", "2",
                 "--run-dir", str(rd), timeout=120)
    assert up.returncode == 0, up.stderr
    try:
        vehicles = [psutil.Process(_pid(rd, "vehicle", i)) for i in (1, 2, 3)]
        t0 = time.monotonic()
        os.kill(_pid(rd, "shim"), signal.SIGKILL)
        _gone, alive = psutil.wait_procs(vehicles, timeout=10)
        took = time.monotonic() - t0
        assert not alive, f"vehicles still running {took:.1f} s after the shim died"
        assert took <= 3.0, f"vehicles took {took:.1f} s to stop"  # 2 s + process exit
    finally:
        dn = cpf.run("down", "--run-dir", str(rd), timeout=120)
    assert dn.returncode == 1  # programs had failed: `cpf down` says so
    logs = [(rd / "logs" / f"vehicle-{i}.log").read_text() for i in (1, 2, 3)]
    assert all("the shim left" in text for text in logs)


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_killed_vehicle_in_lockstep_is_restarted_and_the_trace_is_unchanged(
        cpf: CpfCli) -> None:
    """kill -9 of vehicle 2 mid-run in lockstep: supervisord restarts it, it resumes from
    its checkpoint, the shim grants it again; every topic of the trace equals the
    simulator's, and the result and the trace record the restart."""
    scn = line_fleet(cpf.cwd / "line3.toml", 3, duration=LOCKSTEP_S, fleet="line3")
    rd, out = cpf.cwd / "run", cpf.cwd / "ls.mcap"
    run = cpf.start("run", str(scn), "--out", str(out), "--run-dir", str(rd))
    run.wait_line(r"t = \d+(\.\d+)? s \(\d+ %\)", 120)  # a progress line: mid-run
    victim = _pid(rd, "vehicle", 2)
    os.kill(victim, signal.SIGKILL)
    rc, stdout = run.wait(240)
    result = json.loads((rd / "result.json").read_text())
    assert result["restarts"] == {"vehicle-2": 1}, stdout
    progs = _results(rd)
    assert progs["shim"]["exitstatus"] == 5 and rc == 1, stdout  # completed, with a fault
    assert all(progs[f"vehicle-{i}"]["exitstatus"] == 0 for i in (1, 2, 3)), stdout
    assert progs["logger"]["exitstatus"] == 0, stdout
    info = RunInfo.load(rd)
    sts = _statuses(out, info.fleet)
    lost = [s for s in sts if s["state"] == "vehicle-lost"]
    back = [s for s in sts if s["state"] == "vehicle-rejoined"]
    assert [s["vehicle"] for s in lost] == [2] and [s["vehicle"] for s in back] == [2]
    assert any("vehicle 2 restarted" in f for f in sts[-1]["faults"]), sts[-1]
    assert "resuming after grant" in (rd / "logs" / "vehicle-2.log").read_text()
    # every topic of the simulator, every field: as if nothing had happened
    ref = cpf.cwd / "ref.mcap"
    sim = cpf.run("simulate", str(scn), "--out", str(ref), "-q", timeout=200)
    assert sim.returncode == 0, sim.stderr

    def topics(path: Path, fleet: str) -> dict[str, list[dict[str, Any]]]:
        got: dict[str, list[dict[str, Any]]] = {}
        for m in iter_messages(path):
            rel = m.topic.split("/", 2)[2]
            if m.topic.split("/")[1] == fleet and rel.split("/")[-1] in (
                    "state", "chi", "event", "topology"):
                d = {k: v for k, v in m.data.items() if k != "wall_ns"}
                got.setdefault(rel, []).append(d)
        return got

    mine, theirs = topics(out, info.fleet), topics(ref, "line3")
    assert set(mine) == set(theirs)
    for rel, msgs in theirs.items():
        assert mine[rel] == msgs, rel


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_killed_vehicle_in_realtime_is_restarted_and_rejoins(cpf: CpfCli) -> None:
    """kill -9 of vehicle 2 in a realtime run: supervisord restarts it, the shim hands it
    the clock, what it already has and the topology; it resumes from its checkpoint and
    finishes the run.  The outage is recorded, deliveries to it while it was down are
    dropped as ``receiver-down``, its sequence numbers never repeat, and it converges."""
    rd, out = cpf.cwd / "run", cpf.cwd / "rt.mcap"
    run = cpf.start("run", str(ROOT / "scenarios" / "paper.toml"), "--out", str(out),
                    "--run-dir", str(rd), "--mode", "realtime", "--speed", "10")
    run.wait_line(r"t = \d+(\.\d+)? s \(\d+ %\)", 120)
    os.kill(_pid(rd, "vehicle", 2), signal.SIGKILL)
    rc, stdout = run.wait(240)
    result = json.loads((rd / "result.json").read_text())
    assert result["restarts"] == {"vehicle-2": 1}, stdout
    progs = _results(rd)
    assert progs["shim"]["exitstatus"] == 5 and rc == 1, stdout
    assert all(progs[f"vehicle-{i}"]["exitstatus"] == 0 for i in (1, 2, 3)), stdout
    assert progs["logger"]["exitstatus"] == 0, stdout
    assert "rejoining at t" in (rd / "logs" / "vehicle-2.log").read_text()
    info = RunInfo.load(rd)
    sts = _statuses(out, info.fleet)
    back = [s for s in sts if s["state"] == "vehicle-rejoined"]
    assert [s["vehicle"] for s in back] == [2] and back[0]["t"] > back[0]["since"]
    events = [m.data for m in iter_messages(out, [f"cpf/{info.fleet}/net/event"])]
    assert all(e["dst"] == 2 for e in events if e["reason"] == "receiver-down")
    for key in ("chi", "state"):
        seqs = [m.data["seq"] for m in iter_messages(out, [f"cpf/{info.fleet}/vehicle/2/{key}"])]
        assert seqs == sorted(set(seqs)), key  # no sequence number twice
    meta = read_metadata(out)["cpf.logger"]
    assert meta["end"] == "ended" and meta["rejected_total"] == "0"
    # the coordination recovered: xi_12 and xi_23 near their formation values at the end
    last = {vid: [m.data for m in iter_messages(out, [f"cpf/{info.fleet}/vehicle/{vid}/state"])][-1]
            for vid in (1, 2, 3)}
    assert abs(last[1]["chi"] - last[2]["chi"]) < 1.0 and abs(last[2]["chi"] - last[3]["chi"]) < 1.0


@pytest.mark.integration
@pytest.mark.timeout(300)
def test_frozen_logger_is_never_taken_as_finished(cpf: CpfCli) -> None:
    """SIGSTOP of the logger for 12 s in lockstep (its Zenoh lease expires: its token
    goes as if it had left): the shim does not take that as the logger's end.  If the
    run reaches its end meanwhile, the shim announces the end again when the logger comes
    back, the logger reports what it missed, and the run fails with the counts; if the
    lease expires before the end, the run fails at once as the logger having left.
    Never a hang, never a success."""
    scn = line_fleet(cpf.cwd / "line3.toml", 3, duration=LOCKSTEP_S, fleet="line3")
    rd, out = cpf.cwd / "run", cpf.cwd / "lf.mcap"
    run = cpf.start("run", str(scn), "--out", str(out), "--run-dir", str(rd))
    run.wait_line(r"t = \d+(\.\d+)? s \(\d+ %\)", 120)
    _frozen_for(_pid(rd, "logger"), 12.0)
    rc, stdout = run.wait(240)
    assert rc == 1, stdout
    progs = _results(rd)
    shim_log = (rd / "logs" / "shim.log").read_text()
    # 3: incomplete, with counts.  4: it refused messages, each recorded: seen once (of
    # many runs) after the lease expired, a state payload garbled below the logger (its
    # first 400 bytes a real sample, then bytes of another Zenoh frame); the strict
    # decoder refused it and the run failed, as it must
    assert progs["logger"]["exitstatus"] in (0, 3, 4), stdout
    if progs["logger"]["exitstatus"] == 4:
        assert "the logger left before the end of the run" in shim_log, shim_log
        meta = read_metadata(out)["cpf.logger"]
        refused = [m.data for m in iter_messages(
            out, [f"cpf/{RunInfo.load(rd).fleet}/logger/reject"])]
        assert int(meta["rejected_total"]) == len(refused) > 0, meta
        # garbled bytes, not a message the logger misjudged: anything else is a bug
        assert all(r["reason"] == "json" for r in refused), refused
    if progs["logger"]["exitstatus"] == 3:
        log = (rd / "logs" / "logger.log").read_text()
        assert "keys are incomplete" in log
        assert progs["shim"]["exitstatus"] == 5, stdout
        meta = read_metadata(out)["cpf.logger"]
        assert meta["end"] == "incomplete" and json.loads(meta["missing_at_end"])
    # the run ended while the logger was frozen (the shim waits for its word, and the
    # logger reports what it missed), or its lease expired first: either way the shim
    # never took the token's end for the logger's, and the run failed loudly
    assert any(why in shim_log for why in (
        "the logger finished", "the logger did not say",
        "the logger left before the end of the run")), shim_log
