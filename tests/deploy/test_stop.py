"""Bounded stop under a real supervisord with stand-in programs (no Zenoh, no fleet): a program
that ignores SIGTERM is killed about 2 s later and reported, one that had failed makes
``cpf down`` exit 1, and nothing of the run is left."""

from __future__ import annotations

import io
import json
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import psutil
import pytest

from cpf.deploy.fleetctl import down
from cpf.deploy.launcher import Launcher, prepare_run
from cpf.deploy.programs import CONF_FILE, STOP_WAIT_S, Program, import_root, render_config
from cpf.deploy.supervision import STOP_LIMIT_S, Supervisor, run_processes, stop_programs
from cpf.messages import Role
from cpf.rundir import RunInfo

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "scenarios" / "paper.toml"

pytestmark = pytest.mark.integration  # a real supervisord and its programs

STUB = '''
import signal, sys
mode, fifo = sys.argv[1], sys.argv[2]
if mode == "stubborn":
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
with open(fifo, "w") as f:
    f.write("ready")
if mode == "fail":
    sys.exit(3)
while True:
    signal.pause()
'''


class Stub(Program):
    """A program running the stand-in script instead of a fleet module."""

    def argv(self, python: str) -> list[str]:
        return [python, *self.args]


def _until(pred: Callable[[], bool], timeout: float) -> bool:
    """A bounded wait for a supervisord state (it has no notification to wait on)."""
    deadline = time.monotonic() + timeout
    tick = threading.Event()
    while not pred():
        if time.monotonic() > deadline:
            return False
        tick.wait(0.02)
    return True


@pytest.fixture
def stub_run(tmp_path: Path) -> Iterator[tuple[RunInfo, Supervisor]]:
    """A run directory of the paper scenario whose programs are stand-ins, supervisord up."""
    info = prepare_run(PAPER, None, None, 1.0, True, tmp_path / "run")
    modes = {"shim": "polite", "logger": "polite", "vehicle-1": "polite",
             "vehicle-2": "stubborn", "vehicle-3": "fail"}
    script = tmp_path / "stub.py"
    script.write_text(STUB)
    progs = []
    for name, mode in modes.items():
        fifo = tmp_path / f"{name}.fifo"
        os.mkfifo(fifo)
        role = Role.VEHICLE if name.startswith("vehicle") else Role(name)
        progs.append(Stub(name, role, 0, "", (str(script), mode, str(fifo), "--run-dir",
                                              info.run_dir), 100))
    conf = render_config(info, progs, python=sys.executable, pythonpath=str(import_root()))
    (Path(info.run_dir) / CONF_FILE).write_text(conf)
    launcher = Launcher(info, stop=threading.Event(), detach=True)
    launcher.start_supervisord()
    rpc = Supervisor(launcher.rpc.sock)
    for name in modes:
        rpc.start(name)
        assert (tmp_path / f"{name}.fifo").read_text() == "ready"  # blocks until it is set up
    assert _until(lambda: rpc.info("vehicle-3")["statename"] == "EXITED", 10.0)
    try:
        yield info, rpc
    finally:
        rpc.shutdown()  # a no-op when `cpf down` already did it
        rpc.close()
        assert launcher.proc is not None
        launcher.proc.wait(timeout=10)
        left = run_processes(info.run_dir)
        for p in left:
            p.kill()
        psutil.wait_procs(left, timeout=10)
        assert not left, [p.pid for p in left]


def test_start_many_names_each_program_supervisord_refused(
        stub_run: tuple[RunInfo, Supervisor]) -> None:
    """One multicall starts many programs; each one that cannot start is named with
    supervisord's reason, the others are unaffected."""
    _info, rpc = stub_run
    failed = rpc.start_many(["no-such-program", "vehicle-1"])
    assert set(failed) == {"no-such-program", "vehicle-1"}
    assert "BAD_NAME" in failed["no-such-program"]
    assert "ALREADY_STARTED" in failed["vehicle-1"]  # it is running: refused, untouched
    assert rpc.info("vehicle-1")["statename"] == "RUNNING"


def test_down_kills_a_stubborn_program_and_exits_1(stub_run: tuple[RunInfo, Supervisor]) -> None:
    info, _rpc = stub_run
    out, err = io.StringIO(), io.StringIO()
    t0 = time.monotonic()
    rc = down(info.run_dir, out=out, err=err)
    elapsed = time.monotonic() - t0
    assert rc == 1, err.getvalue()
    assert STOP_WAIT_S - 0.2 < elapsed < 3.5, elapsed  # waited for SIGTERM, then SIGKILL
    assert run_processes(info.run_dir) == []
    result = json.loads((info.path / "result.json").read_text())
    by = {p["program"]: p for p in result["programs"]}
    assert (by["vehicle-2"]["killed"], by["vehicle-2"]["failed"]) == (True, False)
    assert "SIGKILL" in by["vehicle-2"]["message"]
    assert (by["vehicle-3"]["failed"], by["vehicle-3"]["exitstatus"]) == (True, 3)
    for name in ("shim", "logger", "vehicle-1"):
        assert (by[name]["state"], by[name]["failed"], by[name]["killed"]) == (
            "STOPPED", False, False), by[name]
    assert result["killed"] == ["vehicle-2"] and result["rc"] == 1
    lines = err.getvalue().splitlines()
    assert lines[:2] == ["stopped vehicle-1", lines[1]] and lines[1].startswith(
        "killed vehicle-2 (SIGKILL): still running 2.0 s after SIGTERM")
    assert "stopped shim" in lines and "stopped logger" in lines
    assert lines.index("stopped shim") < lines.index("stopped logger")
    assert any("vehicle-3 had failed (exit status 3" in ln for ln in lines)
    assert any("vehicle-2 had to be killed" in ln for ln in lines)
    table = out.getvalue()
    assert "KILLED: terminated by SIGKILL" in table and "FAILED: exit status 3" in table


def test_stop_programs_respects_the_overall_limit(stub_run: tuple[RunInfo, Supervisor]) -> None:
    """With a grace longer than the limit, the limit wins."""
    _info, rpc = stub_run
    t0 = time.monotonic()
    outcome = stop_programs(rpc, [["vehicle-1", "vehicle-2", "vehicle-3"], ["shim"], ["logger"]],
                            grace=60.0, limit=0.5)
    assert time.monotonic() - t0 < 0.5 + 1.5
    assert outcome.killed == ["vehicle-2"]
    assert outcome.stopped == ["vehicle-1", "shim", "logger"]
    assert outcome.infos is not None
    states = {i["name"]: i["statename"] for i in outcome.infos}
    assert states == {"shim": "STOPPED", "logger": "STOPPED", "vehicle-1": "STOPPED",
                      "vehicle-2": "STOPPED", "vehicle-3": "EXITED"}
    assert STOP_LIMIT_S <= 3.0
