"""Least privilege (deploy/accounts.py, deploy/fsview.py): each program of a run started by
root runs as its own system user and holds only its own credentials.

Pure tests: the rendered ``supervisord.conf`` (``user=``, umask, HOME), the accounts, the
plan of the fleet's file-system view, the checks on the trace and on the paths the fleet
needs, and the modes and owners :func:`prepare_run` writes -- the unprivileged layout on
any machine, the privileged one only as root (the tests that need root say so when
skipped).  As root, an integration test brings a fleet up and shows, with a process
running as vehicle 1's user in the fleet's own view of the file system, that it can read
its own secret but neither the operator's nor vehicle 2's.
"""

from __future__ import annotations

import configparser
import json
import os
import pwd
import shutil
import stat
import subprocess
import sys
import threading
from pathlib import Path

import psutil
import pytest
from conftest import SCENARIOS, CpfCli, leftovers

from cpf.deploy import fsview
from cpf.deploy import launcher as launcher_mod
from cpf.deploy.accounts import (
    LOGGER_USER,
    OPERATOR_USER,
    SHIM_USER,
    Account,
    account_names,
    ensure_accounts,
    hand_over_trace,
    require_usable,
    take_back_trace,
    vehicle_user,
)
from cpf.deploy.launcher import fleet_paths, prepare_run
from cpf.deploy.programs import (
    CONF_FILE,
    LaunchError,
    config_users,
    fleet_programs,
    import_root,
    render_config,
)
from cpf.rundir import Mode, RunInfo

PAPER = SCENARIOS / "paper.toml"
NAMES = ("shim", "logger", "vehicle-1", "vehicle-2", "vehicle-3")
USERS = {"shim": "cpf-shim", "logger": "cpf-logger", "vehicle-1": "cpf-v1",
         "vehicle-2": "cpf-v2", "vehicle-3": "cpf-v3"}
IS_ROOT = os.geteuid() == 0
needs_root = pytest.mark.skipif(
    not IS_ROOT, reason="needs root: only root can create system users, chown files to them "
                        "and start programs as them (as any other user the fleet runs as "
                        "that user, which the tests without this mark cover)")


def _info(tmp_path: Path) -> RunInfo:
    rd = tmp_path / "run"
    rd.mkdir(exist_ok=True)
    return RunInfo(run_id="run", fleet="paper-abcdef", scenario_path=str(PAPER),
                   mode=Mode.LOCKSTEP, speed=1.0, forever=False, router_port=7447,
                   out=str(tmp_path / "t.mcap"), run_dir=str(rd))


def _mode(p: Path) -> int:
    return stat.S_IMODE(os.lstat(p).st_mode)


def _owner(p: Path) -> str:
    return pwd.getpwuid(os.lstat(p).st_uid).pw_name


def _sections(text: str) -> dict[str, dict[str, str]]:
    cp = configparser.RawConfigParser()
    cp.read_string(text)
    return {s.split(":", 1)[1]: dict(cp[s]) for s in cp.sections() if s.startswith("program:")}


def _environment(value: str) -> dict[str, str]:
    return {k: v.strip('"') for k, v in (kv.split("=", 1) for kv in value.split(","))}


# --------------------------------------------------------------------------- the config


def test_each_program_gets_its_own_user_umask_and_home(tmp_path: Path) -> None:
    info = _info(tmp_path)
    progs = fleet_programs(info, (3, 1, 2))
    assert account_names(progs) == USERS
    text = render_config(info, progs, python=sys.executable, pythonpath=str(import_root()),
                         users=account_names(progs))
    assert config_users(text) == USERS
    sections = _sections(text)
    assert set(sections) == set(NAMES)
    for name, sec in sections.items():
        assert (sec["user"], sec["umask"]) == (USERS[name], "077")
        env = _environment(sec["environment"])
        assert env["HOME"] == str(info.private_dir(name))
        assert (env["USER"], env["LOGNAME"]) == (USERS[name], USERS[name])
        assert env["PYTHONPATH"] == str(import_root())
        assert sec["directory"] == info.run_dir
    assert info.state_dir(2) == info.path / "state" / "vehicle-2" == info.private_dir(
        "vehicle-2")


def test_without_users_every_program_runs_as_the_invoking_user(tmp_path: Path) -> None:
    info = _info(tmp_path)
    text = render_config(info, fleet_programs(info, (1, 2, 3)), python=sys.executable,
                         pythonpath=str(import_root()))
    assert config_users(text) == {}
    for sec in _sections(text).values():
        assert "user" not in sec and "umask" not in sec
        assert "HOME" not in _environment(sec["environment"])


def test_a_bad_user_name_is_refused(tmp_path: Path) -> None:
    info = _info(tmp_path)
    progs = fleet_programs(info, (1,))
    with pytest.raises(LaunchError, match="not a valid user name"):
        render_config(info, progs, python=sys.executable, pythonpath="/x",
                      users={**account_names(progs), "vehicle-1": "x\nuser=root"})


def test_secret_owners_cover_every_zenoh_user_but_the_shim(tmp_path: Path) -> None:
    from cpf.deploy.accounts import FleetAccounts

    progs = fleet_programs(_info(tmp_path), (1, 2))
    accounts = FleetAccounts(
        {p.name: Account(USERS[p.name], 1000 + k, 2000 + k) for k, p in enumerate(progs)},
        Account(OPERATOR_USER, 999, 998))
    assert accounts.secret_owners(progs) == {
        "operator": (999, 998), "logger": (1001, 2001), "vehicle-1": (1002, 2002),
        "vehicle-2": (1003, 2003)}
    assert (vehicle_user(12), SHIM_USER, LOGGER_USER) == ("cpf-v12", "cpf-shim", "cpf-logger")


def test_a_user_that_cannot_be_created_fails_with_one_line(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from cpf.deploy import accounts

    fake = tmp_path / "useradd"
    fake.write_text("#!/bin/sh\necho \"$*\" >> \"$0.calls\"\n"
                    "echo 'useradd: cannot lock /etc/passwd; try again later.' >&2\nexit 10\n")
    fake.chmod(0o755)
    monkeypatch.setattr(accounts.shutil, "which", lambda name: str(fake))
    monkeypatch.setattr(accounts.time, "sleep", lambda s: None)
    name = "cpf-test-no-such-user"
    with pytest.raises(LaunchError) as err:
        accounts.ensure_user(name)
    msg = str(err.value)
    assert "\n" not in msg and f"cannot create the system user {name}" in msg
    assert "cannot lock /etc/passwd" in msg and "run cpf as a non-root user" in msg
    calls = (tmp_path / "useradd.calls").read_text().splitlines()
    assert len(calls) == accounts.USERADD_TRIES  # a held lock is retried
    assert calls[0].split() == ["--system", "--no-create-home", "--home-dir", "/nonexistent",
                                "--shell", calls[0].split()[5], "--user-group", "--comment",
                                "cpf-fleet", "run", name]
    assert calls[0].split()[5].endswith(("nologin", "false"))
    with pytest.raises(LaunchError, match="uid 0"):
        accounts.ensure_user("root")


# --------------------------------------------------------------------------- the view


def test_view_masks_the_topmost_directory_others_cannot_enter() -> None:
    closed = {Path("/root"), Path("/root/.pyenv/private"), Path("/tmp/pytest-of-root"),
              Path("/tmp/pytest-of-root/pytest-3")}
    masks = fsview.plan(
        [Path("/root/.pyenv/versions/3.11"), Path("/root/.pyenv/versions/3.11/bin/python3"),
         Path("/root/.pyenv/private/x"), Path("/tmp/pytest-of-root/pytest-3/t0/run"),
         Path("/tmp/pytest-of-root/pytest-3/t0/out.mcap"), Path("/work/main"),
         Path("/usr/bin/python3")],
        enterable=lambda p: p not in closed)
    assert masks == (
        fsview.Mask(Path("/root"), (Path("/root/.pyenv/private/x"),
                                    Path("/root/.pyenv/versions/3.11"))),
        fsview.Mask(Path("/tmp/pytest-of-root"), (
            Path("/tmp/pytest-of-root/pytest-3/t0/out.mcap"),
            Path("/tmp/pytest-of-root/pytest-3/t0/run"))),
    )
    assert fsview.plan([Path("/work/main"), Path("/usr")], enterable=lambda p: True) == ()


def test_view_command_runs_the_helper_isolated_or_nothing() -> None:
    argv = ["/py", "-m", "supervisor.supervisord", "-n"]
    assert fsview.command((), "/py", argv) == argv
    cmd = fsview.command((fsview.Mask(Path("/root"), (Path("/root/a"), Path("/root/b"))),),
                         "/py", argv)
    assert cmd[:3] == ["/py", "-I", str(Path(fsview.__file__).resolve())]
    assert cmd[3:] == ["--expose", "/root/a", "--expose", "/root/b", "--", *argv]
    # the helper imports nothing of cpf: it runs as a script in isolated mode
    text = Path(fsview.__file__).read_text()
    assert "import cpf" not in text and "from cpf" not in text


def test_fleet_paths_cover_the_interpreter_the_package_and_the_run(tmp_path: Path) -> None:
    info = _info(tmp_path)
    paths = fleet_paths(info, sys.executable)
    assert {Path(sys.executable), Path(sys.base_prefix), import_root(), info.path,
            Path(info.out)} <= set(paths)
    assert info.path not in fleet_paths(info, sys.executable, run_dir=False)


def test_require_usable_names_the_path_others_cannot_use(tmp_path: Path) -> None:
    shut = tmp_path / "shut"
    shut.mkdir(mode=0o700)
    os.chmod(shut, 0o700)
    require_usable([Path(sys.executable), import_root()])
    with pytest.raises(LaunchError, match=rf"cannot use {shut} \(mode 0700\)"):
        require_usable([import_root(), shut])


# --------------------------------------------------------------------------- the trace


def test_the_trace_is_handed_over_in_place_and_taken_back(tmp_path: Path) -> None:
    me = Account(pwd.getpwuid(os.geteuid()).pw_name, os.geteuid(), os.getegid())
    out = tmp_path / "t.mcap"
    out.write_bytes(b"old")
    hand_over_trace(out, me)
    assert out.read_bytes() == b"" and _mode(out) == 0o600
    link = tmp_path / "link.mcap"
    link.symlink_to(tmp_path / "elsewhere")
    with pytest.raises(LaunchError, match="cannot create the trace"):
        hand_over_trace(link, me)
    assert not (tmp_path / "elsewhere").exists()
    hard = tmp_path / "hard.mcap"
    os.link(out, hard)
    with pytest.raises(LaunchError, match="single link"):
        hand_over_trace(hard, me)
    os.unlink(hard)
    # taken back: an empty one (the logger never wrote) is removed, a written one is 0644
    assert take_back_trace(out, me.uid) is False and not out.exists()
    hand_over_trace(out, me)
    out.write_bytes(b"MCAP")
    assert take_back_trace(out, me.uid) is True
    assert _mode(out) == 0o644 and out.read_bytes() == b"MCAP"
    assert take_back_trace(tmp_path / "missing.mcap", me.uid) is False


# --------------------------------------------------------------------------- prepare_run


def test_unprivileged_run_dir_belongs_to_the_invoking_user(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """What a user other than root gets (forced here when the tests run as root)."""
    monkeypatch.setattr(launcher_mod, "privileged", lambda: False)
    info = prepare_run(PAPER, tmp_path / "t.mcap", None, 1.0, False, tmp_path / "run")
    me = pwd.getpwuid(os.geteuid()).pw_name
    assert config_users((info.path / CONF_FILE).read_text()) == {}
    assert _mode(info.secrets_dir) == 0o700
    for p in info.secrets_dir.iterdir():
        assert (_mode(p), _owner(p)) == (0o600, me)
    assert _mode(info.credentials_file) == 0o600
    for name in NAMES:
        d = info.private_dir(name)
        assert d.is_dir() and (_mode(d), _owner(d)) == (0o700, me)
    for f in ("run.json", "scenario.toml"):
        assert _mode(info.path / f) == 0o644
    assert not (tmp_path / "t.mcap").exists()  # the logger creates it, as before


@needs_root
def test_privileged_run_dir_gives_each_user_only_its_own(tmp_path: Path) -> None:
    out = tmp_path / "t.mcap"
    rd = tmp_path / "run"
    rd.mkdir()
    os.chown(rd, 65534, 65534)  # an empty run directory someone else made
    info = prepare_run(PAPER, out, None, 1.0, False, rd)
    progs = fleet_programs(info, (1, 2, 3))
    ensure_accounts(progs)  # they exist now (prepare_run created the missing ones)
    for u in (*USERS.values(), OPERATOR_USER):
        pw = pwd.getpwnam(u)
        assert pw.pw_uid != 0 and pw.pw_shell.endswith(("nologin", "false"))
    assert config_users((rd / CONF_FILE).read_text()) == USERS
    assert (_mode(rd), _owner(rd)) == (0o755, "root")
    for f in ("run.json", "scenario.toml", CONF_FILE):
        assert (_mode(rd / f), _owner(rd / f)) == (0o644, "root"), f
    assert (_mode(info.secrets_dir), _owner(info.secrets_dir)) == (0o711, "root")
    owners = {"logger": "cpf-logger", "operator": "cpf-operator", "vehicle-1": "cpf-v1",
              "vehicle-2": "cpf-v2", "vehicle-3": "cpf-v3"}
    assert {p.name for p in info.secrets_dir.iterdir()} == set(owners)
    for secret, user in owners.items():
        p = info.secrets_dir / secret
        assert (_mode(p), _owner(p)) == (0o600, user), secret
    assert (_mode(info.credentials_file), _owner(info.credentials_file)) == (0o600, "cpf-shim")
    assert (_mode(info.logs_dir), _owner(info.logs_dir)) == (0o700, "root")
    assert (_mode(info.state_root), _owner(info.state_root)) == (0o755, "root")
    for name, user in USERS.items():
        d = info.private_dir(name)
        assert (_mode(d), _owner(d)) == (0o700, user), name
    assert (_mode(out), _owner(out), out.stat().st_size) == (0o600, "cpf-logger", 0)
    # what supervisord reads: each program's uid
    from supervisor.options import ServerOptions

    opts = ServerOptions()
    opts.realize(["-c", str(rd / CONF_FILE)])
    uids = {p.name: p.uid for g in opts.process_group_configs for p in g.process_configs}
    assert uids == {n: pwd.getpwnam(u).pw_uid for n, u in USERS.items()}
    # the launcher's design, shared with every program, is readable by all
    launcher_mod.Launcher(info, stop=threading.Event())._design()
    assert _mode(rd / "gains.json") == 0o644


# --------------------------------------------------------------------------- a real fleet

PROBE = r"""
import json, os, sys
out = {}
for op in sys.argv[1:]:
    what, path = op.split(":", 1)
    try:
        if what == "read":
            open(path, "rb").close()
        elif what == "list":
            os.listdir(path)
        else:
            with open(path, "w") as f:
                f.write("x")
            os.unlink(path)
        out[op] = "ok"
    except PermissionError:
        out[op] = "denied"
    except OSError as exc:
        out[op] = type(exc).__name__
print(json.dumps(out))
"""


def _as_user_in_view_of(pid: int, user: str, ops: list[str]) -> dict[str, str]:
    """Run PROBE as ``user`` in the mount namespace of process ``pid`` (the fleet's view of
    the file system, see deploy/fsview.py; ours when supervisord needed no view)."""
    res = subprocess.run(
        ["nsenter", "--target", str(pid), "--mount", "--", "runuser", "-u", user, "--",
         sys.executable, "-c", PROBE, *ops],
        capture_output=True, text=True, timeout=60, check=False)
    assert res.returncode == 0, res.stderr
    answer: dict[str, str] = json.loads(res.stdout)
    return answer


@needs_root
@pytest.mark.integration
@pytest.mark.timeout(240)
@pytest.mark.skipif(not (shutil.which("nsenter") and shutil.which("runuser")),
                    reason="needs nsenter and runuser (util-linux)")
def test_a_vehicle_cannot_read_the_operators_or_another_vehicles_secret(
        fleet_dir: Path, cpf: CpfCli) -> None:
    rd = fleet_dir / "run"
    up = cpf.run("up", str(PAPER), "--speed", "5", "--run-dir", str(rd), timeout=180)
    assert up.returncode == 0, up.stderr + up.stdout
    info = RunInfo.load(rd)
    try:
        procs = {p["program"]: p["pid"] for p in json.loads((rd / "processes.json").read_text())}
        assert set(procs) == set(NAMES)
        for name, pid in procs.items():
            p = psutil.Process(pid)
            assert p.username() == USERS[name], name
            assert 0 not in p.uids() and 0 not in p.gids(), (name, p.uids(), p.gids())
            assert p.environ()["HOME"] == str(info.private_dir(name))
        sup = int((rd / "supervisord.pid").read_text())
        assert psutil.Process(sup).username() == "root"
        if fsview.plan(fleet_paths(info, sys.executable)):
            # the fleet runs in its own view of the file system (e.g. /root is closed)
            assert (os.readlink(f"/proc/{procs['vehicle-1']}/ns/mnt")
                    != os.readlink("/proc/self/ns/mnt"))

        s = info.secrets_dir
        ops = [f"read:{s / 'vehicle-1'}", f"read:{s / 'operator'}", f"read:{s / 'vehicle-2'}",
               f"read:{s / 'logger'}", f"list:{s}", f"read:{info.credentials_file}",
               f"read:{info.out}", f"list:{info.state_dir(2)}", f"list:{info.logs_dir}",
               f"write:{info.state_dir(1) / 'probe'}", f"write:{rd / 'probe'}",
               f"read:{rd / 'run.json'}", f"read:{rd / 'gains.json'}"]
        got = _as_user_in_view_of(procs["vehicle-1"], "cpf-v1", ops)
        ok = {ops[0], f"write:{info.state_dir(1) / 'probe'}", f"read:{rd / 'run.json'}",
              f"read:{rd / 'gains.json'}"}
        assert got == {op: "ok" if op in ok else "denied" for op in ops}
        # and vehicle 2 cannot read vehicle 1's
        assert _as_user_in_view_of(procs["vehicle-2"], "cpf-v2", [
            f"read:{s / 'vehicle-1'}", f"read:{s / 'vehicle-2'}"]) == {
            f"read:{s / 'vehicle-1'}": "denied", f"read:{s / 'vehicle-2'}": "ok"}

        # root, the operator, still reaches the shim's control plane with the secret
        show = cpf.run("topology", "show", "--run-dir", str(rd), timeout=90)
        assert show.returncode == 0, show.stderr
        assert json.loads(show.stdout)["lost"] == []
    finally:
        dn = cpf.run("down", "--run-dir", str(rd), timeout=120)
    assert dn.returncode == 0, dn.stderr + dn.stdout
    assert leftovers(fleet_dir) == []
    # the finished trace is root's again and complete
    out = Path(info.out)
    assert (_owner(out), _mode(out)) == ("root", 0o644)
    from cpf.trace import read_metadata

    assert read_metadata(out)["cpf.logger"]["end"] == "signal"
