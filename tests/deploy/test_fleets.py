"""Fleets found from anywhere: one per-user runs directory, ``cpf fleets``, and the one rule
by which every fleet command (status, down, topology) names its fleet: ``--fleet F``,
``--run-dir DIR``, or the only fleet that is up (an error listing them when several are)."""

from __future__ import annotations

import io
import json
import re
import threading
from pathlib import Path

import psutil
import pytest
from conftest import SCENARIOS, CpfCli, ShortScenario, leftovers

from cpf.cli import main
from cpf.deploy.fleetctl import (
    EXIT_BAD_FLEET,
    EXIT_NONE_UP,
    FleetNotFound,
    down,
    fleets,
    fleets_up,
    resolve_run,
    status,
)
from cpf.deploy.launcher import Launcher, prepare_run
from cpf.rundir import Mode, RunInfo, runs_root

PAPER = SCENARIOS / "paper.toml"


def test_runs_root_precedence(tmp_path: Path) -> None:
    home = {"HOME": "/home/u"}
    assert runs_root(None, home) == Path("/home/u/.local/state/cpf/runs")
    assert runs_root(None, {**home, "XDG_STATE_HOME": "/xdg"}) == Path("/xdg/cpf/runs")
    # a relative XDG_STATE_HOME is ignored (XDG base directory specification)
    assert runs_root(None, {**home, "XDG_STATE_HOME": "rel"}) == Path(
        "/home/u/.local/state/cpf/runs")
    env = {**home, "XDG_STATE_HOME": "/xdg", "CPF_RUNS_DIR": str(tmp_path / "e")}
    assert runs_root(None, env) == tmp_path / "e"
    assert runs_root(tmp_path / "x", env) == tmp_path / "x"


def test_new_runs_go_under_the_runs_directory_whatever_the_cwd(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    monkeypatch.setenv("CPF_RUNS_DIR", str(tmp_path / "state"))
    info = prepare_run(PAPER, None, None, 1.0, True)
    assert Path(info.run_dir).parent == tmp_path / "state"
    assert not (elsewhere / "runs").exists()


def test_naming_a_fleet_that_is_not_up(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    a = prepare_run(PAPER, None, None, 1.0, True, root / "a")
    b = prepare_run(PAPER, None, None, 1.0, True, root / "b")
    assert resolve_run(a.fleet, None, root) == Path(a.run_dir)
    assert resolve_run("b", None, root) == Path(b.run_dir)  # the run directory's name
    assert resolve_run(None, b.run_dir, root) == Path(b.run_dir)
    with pytest.raises(FleetNotFound) as exc:
        resolve_run("nope", None, root)
    assert exc.value.code == EXIT_BAD_FLEET
    assert str(exc.value) == f"no fleet 'nope' under {root}; no fleet is up there"
    with pytest.raises(FleetNotFound) as exc:
        resolve_run(None, None, root)
    assert exc.value.code == EXIT_NONE_UP and "no fleet is up under" in str(exc.value)
    with pytest.raises(FleetNotFound) as exc:
        resolve_run(None, tmp_path, root)
    assert exc.value.code == EXIT_BAD_FLEET and "not a run directory" in str(exc.value)
    out = io.StringIO()
    assert fleets(root, out=out) == 0 and out.getvalue() == f"no fleet is up under {root}\n"


@pytest.mark.integration
def test_two_supervisords_one_rule(tmp_path: Path) -> None:
    """Two runs up (their supervisords, no programs started): `cpf fleets` lists both;
    status without a fleet refuses and lists them; `down --fleet` stops the one named;
    then the other is the only one up and is the default."""
    root = tmp_path / "runs"
    launchers = []
    infos = []
    for name in ("one", "two"):
        info = prepare_run(PAPER, None, Mode.REALTIME, 1.0, True, root / name)
        la = Launcher(info, stop=threading.Event(), detach=True)
        la.start_supervisord()
        launchers.append(la)
        infos.append(info)
    try:
        up = fleets_up(root)
        assert sorted(f.info.fleet for f in up) == sorted(i.fleet for i in infos)
        assert all((f.running, f.programs) == (0, 5) for f in up)
        out = io.StringIO()
        assert fleets(root, out=out, as_json=True) == 0
        listed = json.loads(out.getvalue())
        assert {d["fleet"] for d in listed} == {i.fleet for i in infos}
        assert all(d["mode"] == "realtime" and d["forever"] for d in listed)
        err = io.StringIO()
        assert status(None, root=root, out=io.StringIO(), err=err) == EXIT_BAD_FLEET
        line = err.getvalue().strip()
        assert line.startswith(f"cpf status: error: 2 fleets are up under {root}: ")
        assert all(i.fleet in line for i in infos) and line.endswith("choose one with --fleet F")
        assert down(None, fleet=infos[0].fleet, root=root, out=io.StringIO(),
                    err=io.StringIO()) == 0
        assert launchers[0].proc is not None and launchers[0].proc.wait(timeout=30) == 0
        assert [f.info.fleet for f in fleets_up(root)] == [infos[1].fleet]
        assert status(None, root=root, out=io.StringIO(), err=io.StringIO()) == 1  # STOPPED
        assert down(None, root=root, out=io.StringIO(), err=io.StringIO()) == 0
        assert launchers[1].proc is not None and launchers[1].proc.wait(timeout=30) == 0
    finally:
        for la in launchers:
            if la.proc is not None and la.proc.poll() is None:
                la.proc.kill()
                la.proc.wait(timeout=30)


@pytest.mark.integration
@pytest.mark.timeout(400)
def test_fleets_started_in_two_directories_are_found_from_a_third(
    fleet_dir: Path, short_scenario: ShortScenario
) -> None:
    """The issue's case: `cpf up` in directory A and in directory B; from directory C
    `cpf fleets` lists both, `cpf topology show` and `cpf down` without --fleet refuse and
    list them, and `cpf down --fleet X` stops X and only X; then the other is the default."""
    scn = short_scenario(300.0)
    dirs = {k: fleet_dir / k for k in "ABC"}
    for d in dirs.values():
        d.mkdir()
    names = []
    for k in "AB":
        up = CpfCli(dirs[k]).run("up", str(scn), "--speed", "1", timeout=180)
        assert up.returncode == 0, up.stderr + up.stdout
        m = re.search(r"(?m)^fleet: (\S+)$", up.stdout)
        assert m is not None, up.stdout
        names.append(m.group(1))
    c = CpfCli(dirs["C"])
    try:
        ls = c.run("fleets", timeout=60)
        assert ls.returncode == 0, ls.stderr
        rows = [ln.split() for ln in ls.stdout.splitlines()[1:]]
        assert sorted(r[0] for r in rows) == sorted(names)
        assert all(r[1] == "realtime" and "5/5" in r for r in rows), ls.stdout
        for argv in (["topology", "show"], ["down"], ["status"]):
            r = c.run(*argv, timeout=60)
            assert r.returncode == 2 and "2 fleets are up" in r.stderr, (argv, r.stderr)
            assert all(n in r.stderr for n in names)
        dn = c.run("down", "--fleet", names[0], timeout=120)
        assert dn.returncode == 0, dn.stderr + dn.stdout
        left = json.loads(c.run("fleets", "--json", timeout=60).stdout)
        assert [f["fleet"] for f in left] == [names[1]]
        show = c.run("topology", "show", timeout=90)  # the only fleet up: the default
        assert show.returncode == 0, show.stderr
        assert json.loads(show.stdout)["fleet"] == names[1]
        assert c.run("down", timeout=120).returncode == 0
    finally:
        for d in (fleet_dir / "runs").iterdir():
            pid = d / "supervisord.pid"
            if pid.exists() and psutil.pid_exists(int(pid.read_text())):
                main(["down", "--run-dir", str(d)])
    assert leftovers(fleet_dir) == []
    assert all(RunInfo.load(d).forever for d in (fleet_dir / "runs").iterdir())
