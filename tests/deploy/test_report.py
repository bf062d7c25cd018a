"""Pure parts of the launcher: result summarisation and exit codes, the progress lines, the
signal bridge, and the scenario loaded once per command."""

from __future__ import annotations

import os
import signal
import threading
from pathlib import Path
from typing import Any

import pytest

from cpf.deploy import launcher as launcher_mod
from cpf.deploy.launcher import Launcher, Progress, prepare, stop_on_signals
from cpf.deploy.programs import fleet_programs, stop_order
from cpf.deploy.report import (
    ProgramResult,
    down_exit_code,
    format_table,
    parse_exit_messages,
    run_outcome,
    summarize,
    write_result,
)
from cpf.messages import RunState, RunStatus
from cpf.rundir import Mode, RunInfo

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "scenarios" / "paper.toml"
NAMES = ("shim", "logger", "vehicle-1", "vehicle-2", "vehicle-3")


def _info(tmp_path: Path) -> RunInfo:
    rd = tmp_path / "run"
    rd.mkdir(exist_ok=True)
    return RunInfo(run_id="run", fleet="paper-abcdef", scenario_path=str(PAPER),
                   mode=Mode.LOCKSTEP, speed=1.0, forever=False, router_port=7447,
                   out=str(rd / "t.mcap"), run_dir=str(rd))


def _pi(name: str, state: str, exitstatus: int = 0, pid: int = 0) -> dict[str, Any]:
    return {"name": name, "statename": state, "exitstatus": exitstatus, "pid": pid,
            "spawnerr": ""}


def _results(tmp_path: Path, infos: list[dict[str, Any]], msgs: dict[str, str] | None = None,
             killed: tuple[str, ...] = (), started: tuple[str, ...] = NAMES
             ) -> list[ProgramResult]:
    info = _info(tmp_path)
    progs = fleet_programs(info, (1, 2, 3))
    pids = {n: 100 + k for k, n in enumerate(NAMES) if n in started}
    return summarize(info, progs, infos, pids, killed=killed, messages=msgs or {})


def test_parse_exit_messages_keeps_the_last_one_per_program() -> None:
    text = ("2026-01-01 INFO spawned: 'vehicle-2' with pid 12\n"
            "2026-01-01 WARN exited: vehicle-2 (terminated by SIGKILL; not expected)\n"
            "2026-01-01 INFO stopped: shim (exit status 0)\n"
            "2026-01-01 INFO stopped: vehicle-1 (terminated by SIGTERM)\n"
            "2026-01-01 INFO stopped: vehicle-1 (terminated by SIGKILL)\n")
    assert parse_exit_messages(text) == {
        "vehicle-2": "terminated by SIGKILL; not expected", "shim": "exit status 0",
        "vehicle-1": "terminated by SIGKILL"}


def test_clean_run_is_ok(tmp_path: Path) -> None:
    res = _results(tmp_path, [_pi(n, "EXITED") for n in NAMES])
    assert not any(r.bad for r in res)
    assert run_outcome(res, interrupted=False, error=None, leftovers=[]) == (True, 0)
    assert down_exit_code(res, leftovers=[]) == 0


@pytest.mark.parametrize(("state", "exitstatus", "msg"), [
    ("EXITED", 1, "exit status 1; not expected"),
    ("EXITED", -1, "terminated by SIGKILL; not expected"),
    ("FATAL", 0, "Exited too quickly"),
    ("BACKOFF", 0, "can't find command"),
])
def test_a_failed_program_fails_run_and_down(tmp_path: Path, state: str, exitstatus: int,
                                             msg: str) -> None:
    infos = [_pi(n, "STOPPED") for n in NAMES if n != "vehicle-2"]
    infos.append(_pi("vehicle-2", state, exitstatus))
    res = _results(tmp_path, infos, {"vehicle-2": msg})
    v2 = next(r for r in res if r.program == "vehicle-2")
    assert (v2.failed, v2.killed, v2.message) == (True, False, msg)
    assert [r.program for r in res if r.bad] == ["vehicle-2"]
    assert run_outcome(res, interrupted=False, error=None, leftovers=[]) == (False, 1)
    assert run_outcome(res, interrupted=True, error=None, leftovers=[]) == (False, 130)
    assert down_exit_code(res, leftovers=[]) == 1  # `cpf down` after a failure: non-zero
    line = next(ln for ln in format_table(res) if ln.startswith("vehicle-2"))
    assert f"FAILED: {msg}" in line


def test_a_program_killed_while_stopping_is_reported_and_fails_down(tmp_path: Path) -> None:
    infos = [_pi(n, "STOPPED") for n in NAMES]
    # vehicle-1: killed by the launcher; vehicle-3: by supervisord's stopwaitsecs
    res = _results(tmp_path, infos, {"vehicle-1": "terminated by SIGKILL",
                                     "vehicle-2": "terminated by SIGTERM",
                                     "vehicle-3": "terminated by SIGKILL"},
                   killed=("vehicle-1",))
    assert [r.program for r in res if r.killed] == ["vehicle-1", "vehicle-3"]
    assert not any(r.failed for r in res)
    assert down_exit_code(res, leftovers=[]) == 1
    assert run_outcome(res, interrupted=True, error=None, leftovers=[]) == (False, 130)
    table = format_table(res)
    assert "KILLED: terminated by SIGKILL" in next(t for t in table if t.startswith("vehicle-1"))
    assert "KILLED" not in next(t for t in table if t.startswith("vehicle-2"))
    info = _info(tmp_path)
    write_result(info, res, ok=False, rc=1, interrupted=True, error=None, leftovers=[])
    import json

    doc = json.loads((info.path / "result.json").read_text())
    assert doc["killed"] == ["vehicle-1", "vehicle-3"] and doc["failed_logs"] == []
    assert [p["killed"] for p in doc["programs"]] == [False, False, True, False, True]


def test_clean_stop_by_down_is_zero(tmp_path: Path) -> None:
    res = _results(tmp_path, [_pi(n, "STOPPED") for n in NAMES],
                   {n: "terminated by SIGTERM" for n in NAMES})
    assert down_exit_code(res, leftovers=[]) == 0
    assert down_exit_code(res, leftovers=["pid 1: x"]) == 1
    assert down_exit_code(res, leftovers=[], supervisord_killed=True) == 1
    # a run that was stopped (not EXITED by itself) is not ok
    assert run_outcome(res, interrupted=False, error=None, leftovers=[]) == (False, 1)


def test_not_started_programs_and_errors(tmp_path: Path) -> None:
    res = _results(tmp_path, [_pi(n, "STOPPED") for n in NAMES], started=())
    assert [r.message for r in res] == ["not started"] * 5
    assert not any(r.bad for r in res) and all(r.exitstatus is None for r in res)
    assert down_exit_code(res, leftovers=[]) == 0
    ok_run = _results(tmp_path, [_pi(n, "EXITED") for n in NAMES])
    assert run_outcome(ok_run, interrupted=False, error="boom", leftovers=[]) == (False, 1)
    assert run_outcome(ok_run, interrupted=False, error=None, leftovers=["x"]) == (False, 1)
    assert run_outcome([], interrupted=False, error=None, leftovers=[]) == (False, 1)


def test_stop_order_is_vehicles_shim_logger(tmp_path: Path) -> None:
    progs = fleet_programs(_info(tmp_path), (2, 1))
    assert [[p.name for p in ph] for ph in stop_order(progs)] == [
        ["vehicle-1", "vehicle-2"], ["shim"], ["logger"]]


# --------------------------------------------------------------------------- progress


def test_progress_asks_every_two_seconds_and_prints_every_tenth() -> None:
    now = [0.0]
    lines: list[str] = []
    asked: list[object] = []
    p = Progress(0.0, 300.0, lines.append, asked.append, clock=lambda: now[0])
    p.report()
    assert asked == []  # not yet due
    now[0] = 2.0
    p.report()
    assert asked == [p.on_status]
    p.on_status(RunStatus(state=RunState.RUNNING, t=31.0, delivered=12, dropped=1))
    now[0] = 2.25
    p.report()
    assert lines == ["  t = 31.0 s (10 %), 12 delivered, 1 dropped, wall 2.2 s"]
    p.on_status(RunStatus(state=RunState.RUNNING, t=45.0))
    p.report()
    assert len(lines) == 1  # 15 %: the next line is at 20 %
    p.on_status(RunStatus(state=RunState.RUNNING, t=300.0))
    p.report()
    assert lines[-1].startswith("  t = 300.0 s (100 %)")
    forever = Progress(0.0, None, lines.append, asked.append, clock=lambda: now[0])
    now[0] = 100.0
    forever.report()
    assert len(asked) == 1  # `cpf run` of a forever run: no questions, no lines


# --------------------------------------------------------------------------- signals


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signals_set_the_stop_event(sig: signal.Signals) -> None:
    stop = threading.Event()
    before = signal.getsignal(sig)
    with stop_on_signals(stop):
        os.kill(os.getpid(), sig)
        assert stop.wait(10.0)
    assert signal.getsignal(sig) is before


# --------------------------------------------------------------------------- one load


def test_the_scenario_is_loaded_once_per_run(tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []
    real = launcher_mod.load_scenario

    def counting(path: Any) -> Any:
        calls.append(path)
        return real(path)

    monkeypatch.setattr(launcher_mod, "load_scenario", counting)
    run = prepare(PAPER, None, None, 1.0, False, tmp_path / "run")
    launcher = Launcher(run.info, stop=threading.Event(), scenario=run.scenario)
    assert [p.name for p in launcher.programs] == list(NAMES)
    assert launcher.scenario is run.scenario and len(calls) == 1
