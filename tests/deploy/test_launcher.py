"""The fleet launcher (deploy/): run preparation, supervisord config, CLI checks, and real runs.

The integration tests start the real fleet (supervisord, shim, logger, one process per
vehicle, all over Zenoh on localhost) and check with psutil that no process of the run
survives: after ``cpf run``, after ``cpf down``, after a vehicle is killed with SIGKILL
mid-run and after Ctrl-C (SIGINT to the launcher's process group).
"""

from __future__ import annotations

import json
import os
import re
import signal
import stat
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest
from conftest import ROOT, SCENARIOS, CpfCli, ShortScenario, leftovers

from cpf.deploy import cli
from cpf.deploy.fleetctl import down, status
from cpf.deploy.launcher import Launcher, prepare_run
from cpf.deploy.programs import (
    CONF_FILE,
    STOP_WAIT_S,
    SUPERVISORD_STOP_WAIT_S,
    LaunchError,
    fleet_programs,
    socket_path,
)
from cpf.deploy.supervision import run_processes
from cpf.rundir import Mode, RunInfo, read_secret
from cpf.trace import iter_messages, read_metadata

PAPER = SCENARIOS / "paper.toml"
#: Wall seconds a whole fleet may take to start on a loaded 2-core CI machine.
START_S = 90.0


# --------------------------------------------------------------------------- preparation


def test_prepare_run_writes_run_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    a = prepare_run(PAPER, None, None, 2.0, False)
    b = prepare_run(PAPER, tmp_path / "b.mcap", Mode.REALTIME, 1.0, True)
    rd = Path(a.run_dir)
    assert rd.parent == tmp_path / "runs"
    assert re.fullmatch(r"paper-\d{8}-\d{6}-[0-9a-f]{6}", rd.name)
    assert re.fullmatch(r"paper-[0-9a-f]{6}", a.fleet) and a.fleet.endswith(rd.name[-6:])
    assert a.fleet != b.fleet and a.router_port > 0
    assert RunInfo.load(rd) == a
    assert a.mode is Mode.LOCKSTEP  # the scenario's time.mode
    assert (a.out, b.out) == (str(rd / "trace.mcap"), str(tmp_path / "b.mcap"))
    assert (b.mode, b.forever, b.speed) == (Mode.REALTIME, True, 1.0)
    users = {"logger", "operator", "vehicle-1", "vehicle-2", "vehicle-3"}
    assert {p.name for p in a.secrets_dir.iterdir()} == users
    for u in users:
        assert stat.S_IMODE((a.secrets_dir / u).stat().st_mode) == 0o600
    lines = a.credentials_file.read_text().splitlines()
    assert {ln.split(":", 1)[0] for ln in lines} == users
    assert f"logger:{read_secret(a, 'logger')}" in lines
    assert (rd / CONF_FILE).is_file() and a.logs_dir.is_dir()


def test_run_json_carries_the_foxglove_opt_out(tmp_path: Path) -> None:
    """``cpf run --no-foxglove`` reaches the logger through run.json; a run.json written
    before the field existed means the channels are on; a bad value is refused by name."""
    from cpf.deploy.launcher import prepare
    from cpf.rundir import RUN_FILE, RunDirError

    info = prepare(PAPER, None, None, 1.0, False, tmp_path / "r", foxglove=False).info
    assert RunInfo.load(info.run_dir) == info and not info.foxglove
    raw = json.loads((tmp_path / "r" / RUN_FILE).read_text())
    assert raw["foxglove"] is False
    del raw["foxglove"]
    (tmp_path / "r" / RUN_FILE).write_text(json.dumps(raw))
    assert RunInfo.load(info.run_dir).foxglove
    raw["foxglove"] = "no"
    (tmp_path / "r" / RUN_FILE).write_text(json.dumps(raw))
    with pytest.raises(RunDirError, match="foxglove must be true or false, found 'no'"):
        RunInfo.load(info.run_dir)


def test_prepare_run_refuses_used_run_dir_and_bad_scenario(tmp_path: Path) -> None:
    used = tmp_path / "used"
    used.mkdir()
    (used / "x").write_text("")
    with pytest.raises(LaunchError, match="not empty"):
        prepare_run(PAPER, None, None, 1.0, False, used)
    from cpf.errors import ScenarioError

    with pytest.raises(ScenarioError):
        prepare_run(tmp_path / "missing.toml", None, None, 1.0, False, tmp_path / "r")
    assert not (tmp_path / "r").exists()


def test_supervisord_config_is_what_supervisord_reads(tmp_path: Path) -> None:
    """Parse the generated file with supervisord's own option parser."""
    from supervisor.options import ServerOptions

    info = prepare_run(PAPER, None, None, 1.0, False, tmp_path / "run")
    opts = ServerOptions()
    opts.realize(["-c", str(tmp_path / "run" / CONF_FILE)])
    progs = {p.name: p for g in opts.process_group_configs for p in g.process_configs}
    assert set(progs) == {"shim", "logger", "vehicle-1", "vehicle-2", "vehicle-3"}
    from supervisor.datatypes import RestartWhenExitUnexpected

    for name, p in progs.items():
        # a vehicle that dies is restarted (it resumes from its checkpoint) unless it gave
        # up itself (exit 6, too many restarts); nothing else is ever restarted
        vehicle = name.startswith("vehicle-")
        assert (p.autostart, p.startsecs, p.startretries) == (False, 0, 0)
        assert p.autorestart is (RestartWhenExitUnexpected if vehicle else False)
        assert p.exitcodes == ([0, 6] if vehicle else [0])
        assert (p.stopasgroup, p.killasgroup, p.stopsignal) == (True, True, signal.SIGTERM)
        # the launcher kills at STOP_WAIT_S; supervisord's own escalation comes later
        assert STOP_WAIT_S == 2 and p.stopwaitsecs == SUPERVISORD_STOP_WAIT_S == 4
        assert p.redirect_stderr is True
        assert p.stdout_logfile == str(info.logs_dir / f"{name}.log")
        assert p.environment["PYTHONUNBUFFERED"] == "1"
        # vehicles start without site (python -S): their path names site-packages too
        path = p.environment["PYTHONPATH"]
        assert path.split(os.pathsep)[0] == str(ROOT) if vehicle else path == str(ROOT)
        assert p.command.split()[3 + vehicle:5 + vehicle] == ["--run-dir", info.run_dir]
    assert progs["vehicle-2"].command.split()[:4] == [sys.executable, "-S", "-m",
                                                      "cpf.agents.process"]
    assert progs["vehicle-2"].command.split()[-2:] == ["--vehicle", "2"]
    assert progs["shim"].command.split()[2] == "cpf.network.shim"
    assert progs["logger"].command.split()[2] == "cpf.recorder.logger"
    assert opts.nodaemon is True
    assert opts.logfile == str(tmp_path / "run" / "supervisord.log")
    assert opts.server_configs[0]["file"] == str(socket_path(info.run_dir))
    assert [p.name for p in fleet_programs(info, (3, 1, 2))] == [
        "shim", "logger", "vehicle-1", "vehicle-2", "vehicle-3"]


def test_socket_path_fits_a_unix_socket(tmp_path: Path) -> None:
    short = tmp_path / "r"
    assert socket_path(short) == short.resolve() / "supervisor.sock"
    deep = tmp_path / ("d" * 120) / "run"
    p = socket_path(deep)
    assert len(os.fsencode(p)) <= 107  # sun_path is 108 bytes including the NUL
    assert p == socket_path(deep) and p != socket_path(tmp_path / ("d" * 120) / "run2")


@pytest.mark.integration
def test_supervisord_lifecycle_status_and_down(fleet_dir: Path) -> None:
    """Real supervisord, no program started: status says not all RUNNING; down stops it."""
    info = prepare_run(PAPER, None, None, 1.0, True, fleet_dir / "run")
    launcher = Launcher(info, stop=threading.Event(), detach=True)
    launcher.start_supervisord()
    assert launcher.proc is not None
    pid = launcher.proc.pid
    assert psutil.pid_exists(pid)
    assert status(info.run_dir) == 1  # every program STOPPED
    assert status(None, root=fleet_dir) == 1  # found as the most recent run that is up
    assert down(None, root=fleet_dir) == 0
    assert launcher.proc.wait(timeout=30) == 0
    assert run_processes(info.run_dir) == []
    result = json.loads((info.path / "result.json").read_text())
    assert [p["message"] for p in result["programs"]] == ["not started"] * 5


# --------------------------------------------------------------------------- CLI checks


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["run", str(PAPER), "--out", "OUT", "--speed", "0"], "--speed"),
        (["run", str(PAPER), "--out", "OUT", "--speed", "-1"], "--speed"),
        (["run", str(PAPER), "--out", "OUT", "--speed", "nan"], "--speed"),
        (["run", str(PAPER), "--out", "OUT", "--speed", "inf"], "--speed"),
        (["run", str(PAPER), "--out", "OUT", "--speed", "fast"], "--speed"),
        (["up", str(PAPER), "--speed", "0"], "--speed"),
        (["run", str(PAPER), "--out", "OUT", "--mode", "warp"], "--mode"),
        (["run", str(PAPER)], "--out"),
        (["run", str(PAPER), "--out", "NODIR/x.mcap"], "does not exist"),
        (["run", str(PAPER), "--out", "TMP"], "is a directory"),
        (["run", "MISSING.toml", "--out", "OUT"], "cannot read scenario"),
        (["run", "BAD.toml", "--out", "OUT"], "time.duration"),
        (["run", "UNREACHABLE.toml", "--out", "OUT"], "no globally reachable vertex"),
        (["run", str(PAPER), "--out", "OUT", "--run-dir", "USED"], "not empty"),
        (["status", "--run-dir", "TMP"], "not a run directory"),
        (["down", "--run-dir", "TMP"], "not a run directory"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(argv: list[str], needle: str, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text().replace("duration = 300.0", "duration = -5.0"))
    unreachable = tmp_path / "unreachable.toml"
    unreachable.write_text(PAPER.read_text().replace('family = "ring"',
                                                     'family = "edges"\nedges = "2->1"'))
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "x").write_text("")
    subst = {"OUT": str(tmp_path / "o.mcap"), "NODIR/x.mcap": str(tmp_path / "no" / "x.mcap"),
             "TMP": str(tmp_path), "MISSING.toml": str(tmp_path / "missing.toml"),
             "BAD.toml": str(bad), "UNREACHABLE.toml": str(unreachable),
             "USED": str(tmp_path / "used")}
    rc = cli.main([subst.get(a, a) for a in argv])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"cpf {argv[0]}: error: ") and needle in lines[0], lines[0]
    assert not (tmp_path / "runs").exists() and not (tmp_path / "o.mcap").exists()


def test_status_and_down_without_a_fleet_up(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(tmp_path)
    assert cli.main(["status"]) == 1
    assert cli.main(["down"]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"cpf status: error: no fleet is up under {tmp_path / 'runs'}",
                     f"cpf down: error: no fleet is up under {tmp_path / 'runs'}"]


def test_cpf_has_the_fleet_commands() -> None:
    """``cpf run/up/status/down`` are registered in the ``cpf`` command (cpf/commands.py)."""
    from cpf.cli import build_parser

    parser = build_parser()
    for argv in (["run", "s.toml", "--out", "o.mcap"], ["up", "s.toml"], ["status"], ["down"]):
        args = parser.parse_args(argv)
        assert args.func.__module__ == "cpf.deploy.cli", argv


# --------------------------------------------------------------------------- real fleets


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_cpf_run_lockstep_writes_the_simulators_trace(fleet_dir: Path, cpf: CpfCli,
                                                      short_scenario: ShortScenario) -> None:
    from cpf.commands import Summary, simulate
    from cpf.fleet import build_fleet
    from cpf.scenario import load_scenario

    scn = short_scenario(40.0)
    out = fleet_dir / "fleet.mcap"
    rd = fleet_dir / "run"
    res = cpf.run("run", str(scn), "--out", str(out), "--run-dir", str(rd), timeout=180)
    assert res.returncode == 0, res.stderr + res.stdout
    # the shim starts with the others and waits for the design (cpf.rundir.await_design)
    assert re.search(r"design written; waiting for the shim \.\.\. alive \(\d+\.\d s\)",
                     res.stderr), res.stderr
    assert "ok" in res.stdout.splitlines()[-1]
    assert leftovers(fleet_dir) == []

    result = json.loads((rd / "result.json").read_text())
    assert result["ok"] is True and result["rc"] == 0
    assert [(p["program"], p["state"], p["exitstatus"]) for p in result["programs"]] == [
        (n, "EXITED", 0) for n in ("shim", "logger", "vehicle-1", "vehicle-2", "vehicle-3")]
    procs = json.loads((rd / "processes.json").read_text())
    assert sorted((p["role"], p["id"]) for p in procs) == [
        ("logger", 0), ("shim", 0), ("vehicle", 1), ("vehicle", 2), ("vehicle", 3)]

    fleet = RunInfo.load(rd).fleet
    meta = read_metadata(out)
    lg = meta["cpf.logger"]
    assert (lg["end"], lg["rejected_total"], json.loads(lg["missing_at_end"])) == (
        "ended", "0", {})
    assert json.loads(meta["cpf.run"]["processes"]) == procs
    assert meta["cpf.run"]["run_fleet"] == fleet
    seq = {k: json.loads(v) for k, v in meta["cpf.sequence"].items()}
    assert all(a["gaps"] == 0 and a["rejected"] == 0 for a in seq.values()), seq

    # Same payloads as `cpf simulate` on the same topics (lockstep: bit for bit).
    ref = fleet_dir / "sim.mcap"
    simulate(build_fleet(load_scenario(scn)), ref, progress=None, summary=Summary())
    got = [m for m in iter_messages(out) if m.topic != f"cpf/{fleet}/net/status"]
    topics = {m.topic for m in got}
    for vid in (1, 2, 3):
        assert {f"cpf/{fleet}/vehicle/{vid}/state", f"cpf/{fleet}/vehicle/{vid}/chi"} <= topics
    for kind in ("state", "chi"):
        for vid in (1, 2, 3):
            mine = [m.data for m in got if m.topic == f"cpf/{fleet}/vehicle/{vid}/{kind}"]
            theirs = [m.data for m in iter_messages(ref, [f"cpf/paper/vehicle/{vid}/{kind}"])]
            assert mine == theirs, (kind, vid)
    events = sorted((m.data["seq"], json.dumps(m.data, sort_keys=True)) for m in got
                    if m.topic == f"cpf/{fleet}/net/event")
    ref_events = sorted((m.data["seq"], json.dumps(m.data, sort_keys=True))
                        for m in iter_messages(ref, ["cpf/paper/net/event"]))
    assert events == ref_events


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_cpf_up_status_down_leaves_nothing(fleet_dir: Path, cpf: CpfCli,
                                           short_scenario: ShortScenario) -> None:
    scn = short_scenario(300.0)
    up = cpf.run("up", str(scn), "--speed", "1", timeout=180)
    assert up.returncode == 0, up.stderr + up.stdout
    rd = Path(re.search(r"(?m)^run dir: (.+)$", up.stdout).group(1))  # type: ignore[union-attr]
    assert rd.parent == fleet_dir / "runs"
    info = RunInfo.load(rd)
    # the fleet outlives `cpf up`; supervisord's pid is in the run directory
    pid = int((rd / "supervisord.pid").read_text())
    assert psutil.pid_exists(pid)
    assert len(run_processes(rd)) == 6  # supervisord + shim + logger + 3 vehicles

    st = cpf.run("status", timeout=60)
    assert st.returncode == 0, st.stderr + st.stdout
    rows = [ln.split() for ln in st.stdout.splitlines()[2:]]
    assert sorted(r[0] for r in rows) == ["logger", "shim", "vehicle-1", "vehicle-2",
                                          "vehicle-3"]
    assert all(r[1] == "RUNNING" and int(r[2]) > 0 for r in rows)

    dn = cpf.run("down", timeout=120)
    assert dn.returncode == 0, dn.stderr + dn.stdout
    assert leftovers(fleet_dir) == []
    assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    assert cpf.run("status", "--run-dir", str(rd), timeout=60).returncode == 1
    # SIGTERM made the logger finish the trace
    lg = read_metadata(info.out)["cpf.logger"]
    assert lg["end"] == "signal"
    assert any(m.topic == f"cpf/{info.fleet}/topology" for m in iter_messages(info.out))


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_killed_vehicle_fails_the_run_and_leaves_nothing(fleet_dir: Path, cpf: CpfCli,
                                                         short_scenario: ShortScenario) -> None:
    """A vehicle killed mid-run is restarted by supervisord and rejoins; the run still
    fails (a fault happened), says so, and leaves nothing behind."""
    scn = short_scenario(300.0)
    rd = fleet_dir / "run"
    run = cpf.start("run", str(scn), "--out", str(fleet_dir / "t.mcap"), "--mode", "realtime",
                    "--speed", "20", "--run-dir", str(rd))
    run.wait_line(r"all 5 processes alive", START_S)
    procs = {p["program"]: p["pid"] for p in json.loads((rd / "processes.json").read_text())}
    os.kill(procs["vehicle-2"], signal.SIGKILL)
    rc, out = run.wait(150)
    assert rc == 1, "".join(run.err) + out
    assert "vehicle-2 was restarted" in "".join(run.err)
    result = json.loads((rd / "result.json").read_text())
    assert result["restarts"] == {"vehicle-2": 1} and result["ok"] is False
    shim = next(p for p in result["programs"] if p["program"] == "shim")
    assert (shim["failed"], shim["exitstatus"]) == (True, 5)  # completed with a fault
    assert shim["log"] in result["failed_logs"]
    assert "vehicle 2 restarted" in Path(shim["log"]).read_text()
    assert leftovers(fleet_dir) == []
    assert read_metadata(fleet_dir / "t.mcap")["cpf.logger"]["end"] == "ended"


@pytest.mark.integration
@pytest.mark.timeout(180)  # well below the shim's own bound on the wait (DESIGN_WAIT_S)
def test_a_failed_gain_design_ends_the_run_at_once_and_leaves_nothing(
        fleet_dir: Path, cpf: CpfCli, short_scenario: ShortScenario,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """On Linux the shim, the logger and the vehicles start while the launcher designs
    the gains, and the shim waits for the design.  A design that fails ends the run at
    once: the launcher says why and exits non-zero, the waiting shim fails on the
    marker (not after its 600 s bound), and nothing is left behind.  The design is made
    to fail in the launcher only: a sitecustomize on the launcher's own path (the shim
    and the logger run with the run's PYTHONPATH, without it; the vehicles run
    ``python -S``, which imports no sitecustomize)."""
    inject = fleet_dir / "inject"
    inject.mkdir()
    (inject / "sitecustomize.py").write_text(
        "import cpf.fleet\n"
        "from cpf.errors import GainDesignError\n"
        "def _fail(self):\n"
        "    raise GainDesignError('injected by the test: no feasible gains')\n"
        "cpf.fleet.Fleet.design_json = _fail\n")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        [str(inject), *filter(None, [os.environ.get("PYTHONPATH")])]))
    rd = fleet_dir / "run"
    run = cpf.start("run", str(short_scenario(60.0)), "--out", str(fleet_dir / "t.mcap"),
                    "--run-dir", str(rd))
    rc, out = run.wait(150)
    err = "".join(run.err)
    assert rc != 0, err + out
    assert "gain design failed: injected by the test: no feasible gains" in err
    assert not re.search(r"all \d+ processes alive", err), err
    assert not (rd / "gains.json").exists()
    result = json.loads((rd / "result.json").read_text())
    assert (result["ok"], result["rc"], result["error"]) == (
        False, rc, "gain design failed: injected by the test: no feasible gains")
    # The shim either saw the failed marker and ended on its own (exit 1, the design's
    # failure in its log) or was stopped by the launcher before it began to wait (a
    # loaded machine: still importing).  Never anything else.
    shim = next(p for p in result["programs"] if p["program"] == "shim")
    shim_log = Path(shim["log"]).read_text()
    if shim["message"] == "terminated by SIGTERM":
        assert "Traceback" not in shim_log, shim_log
    else:
        assert shim["exitstatus"] == 1, shim
        assert "the launcher's gain design failed" in shim_log, shim_log
    # every program stopped within supervisord's stop window (none had to be killed)
    assert not any(p["killed"] for p in result["programs"]), result["programs"]
    assert leftovers(fleet_dir) == []


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_ctrl_c_stops_the_fleet_and_leaves_nothing(fleet_dir: Path, cpf: CpfCli,
                                                   short_scenario: ShortScenario) -> None:
    scn = short_scenario(300.0)
    rd = fleet_dir / "run"
    run = cpf.start("run", str(scn), "--out", str(fleet_dir / "t.mcap"), "--mode", "realtime",
                    "--run-dir", str(rd))
    run.wait_line(r"all 5 processes alive", START_S)
    t0 = time.monotonic()
    os.killpg(run.proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does
    rc, out = run.wait(120)
    assert rc == 130, "".join(run.err) + out
    assert time.monotonic() - t0 < 5.0
    result = json.loads((rd / "result.json").read_text())
    assert result["interrupted"] is True
    assert {p["state"] for p in result["programs"]} == {"STOPPED"}
    assert not any(p["failed"] for p in result["programs"])
    assert leftovers(fleet_dir) == []
    assert read_metadata(fleet_dir / "t.mcap")["cpf.logger"]["end"] == "signal"


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_sigterm_stops_a_lockstep_run_within_seconds(fleet_dir: Path, cpf: CpfCli) -> None:
    """SIGTERM to `cpf run` alone (what a service manager or `kill` sends) stops the run like
    Ctrl-C: the whole fleet is down within a few seconds, nothing of the run is left."""
    rd = fleet_dir / "run"
    run = cpf.start("run", str(PAPER), "--out", str(fleet_dir / "t.mcap"), "--mode", "lockstep",
                    "--run-dir", str(rd))
    run.wait_line(r"running \(lockstep\)", START_S)
    assert (rd / "processes.json").is_file()  # written once every program was RUNNING
    fleet = [p for p in run_processes(rd) if p.pid != run.proc.pid]
    assert len(fleet) == 6  # supervisord + shim + logger + 3 vehicles
    t0 = time.monotonic()
    run.proc.send_signal(signal.SIGTERM)
    rc, out = run.wait(30)
    elapsed = time.monotonic() - t0
    assert rc in (130, 1), "".join(run.err) + out
    assert elapsed < 5.0, elapsed
    _, alive = psutil.wait_procs(fleet, timeout=0)
    assert alive == []
    assert leftovers(rd) == []
    result = json.loads((rd / "result.json").read_text())
    assert result["interrupted"] is True and result["rc"] == rc
    assert "interrupted: stopping the fleet" in "".join(run.err)
    assert out.splitlines()[-1].startswith("run run: interrupted")


@pytest.mark.integration
@pytest.mark.timeout(240)
def test_killed_launcher_takes_the_fleet_down(fleet_dir: Path, cpf: CpfCli,
                                              short_scenario: ShortScenario) -> None:
    """SIGKILL to `cpf run` itself: supervisord gets SIGTERM (PR_SET_PDEATHSIG) and stops all."""
    scn = short_scenario(300.0)
    rd = fleet_dir / "run"
    run = cpf.start("run", str(scn), "--out", str(fleet_dir / "t.mcap"), "--mode", "realtime",
                    "--run-dir", str(rd))
    run.wait_line(r"all 5 processes alive", START_S)
    procs = [p for p in run_processes(rd) if p.pid != run.proc.pid]
    assert len(procs) == 6  # supervisord + shim + logger + 3 vehicles
    run.proc.kill()
    run.wait(30)
    _, alive = psutil.wait_procs(procs, timeout=90)
    assert alive == []
    assert read_metadata(fleet_dir / "t.mcap")["cpf.logger"]["end"] == "signal"


def test_vehicles_start_without_site_and_find_everything(tmp_path: Path) -> None:
    """Vehicles run ``python -S`` (no site start-up, issue 10) with a PYTHONPATH that
    holds the import root and this interpreter's non-stdlib directories: they import
    the vehicle module and Zenoh, and still do not import numpy."""
    import subprocess

    from cpf.deploy.programs import vehicle_path

    path = vehicle_path()
    assert path.split(os.pathsep)[0] == str(ROOT)
    code = ("import sys, cpf.agents.process, zenoh\n"
            "assert sys.flags.no_site and 'numpy' not in sys.modules\n")
    env = {**os.environ, "PYTHONPATH": path}
    out = subprocess.run([sys.executable, "-S", "-c", code], env=env, capture_output=True,
                         text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 0, out.stderr


def test_warm_bytecode_compiles_stale_files_only(tmp_path: Path) -> None:
    import importlib.util

    from cpf.deploy.programs import warm_bytecode

    pkg = tmp_path / "cpf"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("X = 1\n")
    (pkg / "sub" / "b.py").write_text("Y = 2\n")
    assert warm_bytecode(tmp_path) == 2
    pyc = Path(importlib.util.cache_from_source(str(pkg / "a.py")))
    assert pyc.exists()
    assert warm_bytecode(tmp_path) == 0  # current: nothing to do
    (pkg / "a.py").write_text("X = 10  # changed, so its size differs\n")
    assert warm_bytecode(tmp_path) == 1


def test_programs_that_finished_before_their_token_was_seen_count_as_alive() -> None:
    """The logger and the vehicles start before the launcher's Zenoh session exists: in a
    short run on a busy machine a token can come and go before the launcher subscribes
    (no history holds it). A program that exited 0 meanwhile did its part; when every
    program still awaited did so, the wait ends (it once timed out after 60 s, loaded
    suite run). One that exited otherwise is still an error."""
    import threading
    from types import SimpleNamespace
    from typing import Any, cast

    from cpf.deploy.launcher import Launcher, LaunchError, _AllFinished

    class Prog:
        def __init__(self, name: str) -> None:
            self.name = name

        def alive_key(self, fleet: str) -> str:
            return f"cpf/{fleet}/alive/{self.name}"

        def log_file(self, info: Any) -> Path:
            return Path("/nonexistent") / f"{self.name}.log"

    states = {"logger": ("EXITED", 0), "vehicle-1": ("EXITED", 0), "vehicle-2": ("EXITED", 0)}
    me = SimpleNamespace(
        stop=threading.Event(), info=SimpleNamespace(fleet="f", path=Path("/nonexistent")),
        liveness=SimpleNamespace(seen=frozenset({"cpf/f/alive/vehicle-2"})),
        rpc=SimpleNamespace(info=lambda n: {"statename": states[n][0],
                                            "exitstatus": states[n][1]}),
        _rel=str)
    progs = cast(Any, [Prog(n) for n in states])
    with pytest.raises(_AllFinished):
        Launcher._check(cast(Any, me), progs, finished=True)
    Launcher._check(cast(Any, me), progs)  # without `finished`: no error, keep waiting
    states["vehicle-1"] = ("RUNNING", 0)  # one still to come: keep waiting
    Launcher._check(cast(Any, me), progs, finished=True)
    states["vehicle-1"] = ("EXITED", 2)
    with pytest.raises(LaunchError, match="vehicle-1 stopped before it came alive"):
        Launcher._check(cast(Any, me), progs, finished=True)
