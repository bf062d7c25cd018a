"""What a vehicle process does with its inbox: grants are decoded strictly (network
payloads are validated) and applied all or nothing."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import pytest

from cpf.agent import Delivery, TopologySwitch
from cpf.errors import CausalityError, CpfError, MessageError
from cpf.fleet import build_fleet
from cpf.messages import Grant, decode_grant, encode_grant
from cpf.scenario import load_scenario
from cpf.sim import ack_of, apply_grant

ROOT = Path(__file__).resolve().parents[2]


def _grant(**over: object) -> bytes:
    g: dict[str, object] = {"v": 1, "kind": "grant", "n": 3, "T": 20.0, "final": False,
                            "deliveries": [], "switches": []}
    g.update(over)
    return json.dumps(g).encode()  # json.dumps writes NaN/Infinity literals


def test_grant_round_trip() -> None:
    d = Delivery(t_deliver=20.0, src=2, chi=1.5, t_send=20.0, seq=2)
    sw = TopologySwitch(t_effective=30.0, version=2, neighbors=(2, 3), kc=0.05)
    g = Grant(n=3, T=20.0, final=True, deliveries=(d,), switches=(sw,))
    assert decode_grant(encode_grant(g)) == g


@pytest.mark.parametrize(
    "over",
    [
        {"kind": "delivery"},
        {"n": -1},
        {"n": True},
        {"T": "20"},
        {"T": float("nan")},
        {"T": float("inf")},
        {"final": 1},
        {"deliveries": {}},
        {"deliveries": [3]},
        {"deliveries": [{"t_deliver": 1.0}]},
        {"switches": [{"kind": "switch", "t_effective": 1.0, "version": 2, "neighbors": ["x"],
                       "kc": 0.1}]},
        {"switches": [{"kind": "switch", "t_effective": 1.0, "version": 2, "neighbors": [1],
                       "kc": -0.1}]},
        {"n": 10**30},
    ],
)
def test_bad_grants_are_refused(over: dict[str, Any]) -> None:
    with pytest.raises(MessageError):
        decode_grant(_grant(**over))


def test_a_grant_with_one_event_in_the_past_is_refused_whole() -> None:
    fleet = build_fleet(load_scenario(ROOT / "scenarios" / "paper.toml"))
    agents = fleet.make_agents()
    a = agents[2]
    apply_grant(a, Grant(n=0, T=10.0, final=False))
    ok = Delivery(t_deliver=10.0, src=1, chi=3.0, t_send=10.0, seq=0)
    past = Delivery(t_deliver=5.0, src=1, chi=3.0, t_send=5.0, seq=1)
    with pytest.raises(CausalityError):
        apply_grant(a, Grant(n=1, T=20.0, final=False, deliveries=(ok, past)))
    assert a.t == 10.0  # nothing integrated, nothing queued
    ack = ack_of(a, 1, ())
    assert ack.unapplied == 1 and ack.non_neighbour == 0
    # the same vehicle then accepts a valid grant as if the bad one never came
    apply_grant(a, Grant(n=2, T=20.0, final=False, deliveries=(ok,)))
    b = build_fleet(load_scenario(ROOT / "scenarios" / "paper.toml")).make_agents()[2]
    apply_grant(b, Grant(n=0, T=10.0, final=False))
    apply_grant(b, Grant(n=1, T=20.0, final=False, deliveries=(ok,)))
    assert a.chi == b.chi and a.t == b.t


# --------------------------------------------------------------------------- start-up
def test_a_vehicle_process_imports_neither_numpy_nor_the_scenario_loader() -> None:
    """What a vehicle imports is its start-up cost on every one of ~100 processes
    (issue 10): the plain-float agent core, the wire and Zenoh, nothing else."""
    import subprocess
    import sys

    code = ("import sys, cpf.agents.process, cpf.network.zenoh_config\n"
            "heavy = [m for m in ('numpy', 'scipy', 'cvxpy', 'cpf.scenario', 'cpf.links',"
            " 'cpf.sim', 'tomllib', 'argparse') if m in sys.modules]\n"
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == "", out.stdout


def _run_info(tmp_path: Path) -> Any:
    from cpf.rundir import Mode, RunInfo

    return RunInfo(run_id="r", fleet="f-000000", scenario_path=str(tmp_path / "s.toml"),
                   mode=Mode.LOCKSTEP, speed=1.0, forever=False, router_port=1,
                   out=str(tmp_path / "t.mcap"), run_dir=str(tmp_path))


def test_vehicle_setups_round_trip_and_build_the_same_core(tmp_path: Path) -> None:
    import pickle

    from cpf.agent import AgentCore
    from cpf.rundir import load_vehicle_setup, write_vehicle_setups

    scn = load_scenario(ROOT / "scenarios" / "paper.toml")
    fleet = build_fleet(scn)
    info = _run_info(tmp_path)
    write_vehicle_setups(info, fleet.configs, scn.time.duration)
    for vid, cfg in fleet.configs.items():
        setup = load_vehicle_setup(info, vid)
        assert setup is not None
        # (the model's f is a functools.partial: equal by content, not by ==)
        assert pickle.dumps(setup.config) == pickle.dumps(cfg)
        assert setup.t_end == cfg.t0 + scn.time.duration
        a, b = AgentCore(cfg), AgentCore(setup.config)
        # the same integration, bit for bit (plain floats survive pickling exactly)
        outs_a, outs_b = a.advance(20.0), b.advance(20.0)
        assert outs_a and outs_a == outs_b
    assert load_vehicle_setup(info, 99) is None


def test_a_setup_file_may_hold_only_the_projects_classes(tmp_path: Path) -> None:
    import os
    import pickle

    from cpf.rundir import RunDirError, load_vehicle_setup, setup_path

    info = _run_info(tmp_path)
    path = setup_path(info, 1)
    path.parent.mkdir()
    # a pickle that would run a command when loaded
    path.write_bytes(pickle.dumps({"v": 1, "vid": 1, "setup": os.system}))
    with pytest.raises(RunDirError, match=r"posix\.system is not allowed in a setup file"):
        load_vehicle_setup(info, 1)
    path.write_bytes(b"\x80\x05garbage")
    with pytest.raises(RunDirError, match="damaged setup file"):
        load_vehicle_setup(info, 1)
    path.write_bytes(pickle.dumps({"v": 1, "vid": 2, "setup": None}))
    with pytest.raises(RunDirError, match="not a setup of vehicle 1"):
        load_vehicle_setup(info, 1)


def test_a_vehicle_without_a_setup_file_builds_the_same_setup(tmp_path: Path) -> None:
    """A vehicle started by hand on a run directory without setup files builds its setup
    from the run's frozen scenario: the same configuration and end of run."""
    import pickle

    from cpf.agents.process import load_setup
    from cpf.deploy.launcher import prepare_run
    from cpf.rundir import write_vehicle_setups

    info = prepare_run(ROOT / "scenarios" / "paper.toml", None, None, 1.0, False,
                       tmp_path / "run")
    built = load_setup(info, 2)
    scn = load_scenario(info.scenario_path)
    write_vehicle_setups(info, build_fleet(scn).configs, scn.time.duration)
    written = load_setup(info, 2)
    assert built.t_end == written.t_end == scn.time.t0 + scn.time.duration
    assert pickle.dumps(built.config) == pickle.dumps(written.config)
    with pytest.raises(CpfError, match="vehicle 9 is not in scenario"):
        load_setup(info, 9)


def test_run_profiled_writes_a_profile_only_when_asked(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import pstats

    from cpf.rundir import PROFILE_ENV, run_profiled

    monkeypatch.delenv(PROFILE_ENV, raising=False)
    assert run_profiled(lambda: 7, "vehicle") == 7
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setenv(PROFILE_ENV, str(tmp_path))
    assert run_profiled(lambda: 3, "vehicle") == 3
    (prof,) = tmp_path.glob("vehicle-*.prof")
    assert pstats.Stats(str(prof)).total_calls > 0  # type: ignore[attr-defined]


# --------------------------------------------------------------------------- checkpoints
def _core(vid: int = 1) -> Any:
    fleet = build_fleet(load_scenario(ROOT / "scenarios" / "paper.toml"))
    return fleet.make_agents()[vid]


def test_checkpoint_slots_alternate_and_the_newest_valid_one_is_loaded(tmp_path: Path) -> None:
    from cpf.agents.process import Checkpoint

    core = _core()
    ck = Checkpoint(tmp_path, 1)
    assert ck.load() is None  # a first start
    for n in range(3):
        core.advance(10.0 * (n + 1))
        ck.save(n, core, f"ack{n}".encode())
    ck.close()
    res = Checkpoint(tmp_path, 1).load()
    assert res is not None and res.n == 2 and res.ack == b"ack2"
    assert res.core.t == core.t and res.core.telemetry(False) == core.telemetry(False)
    # a kill in the middle of writing the newest slot (n = 2 went to slot 0): the other
    # slot still holds n = 1
    slot0 = tmp_path / "checkpoint-0"
    raw = slot0.read_bytes()
    slot0.write_bytes(raw[: len(raw) // 2])
    res = Checkpoint(tmp_path, 1).load()
    assert res is not None and res.n == 1
    # the next save after a resume goes to the slot that did not hold it
    ck = Checkpoint(tmp_path, 1)
    res = ck.load()
    assert res is not None
    ck.save(7, res.core, b"ack7")
    ck.close()
    assert Checkpoint(tmp_path, 1).load().n == 7  # type: ignore[union-attr]
    assert len((tmp_path / "checkpoint-1").read_bytes()) < len(raw) + 64  # rewritten in place


def test_damaged_or_foreign_checkpoints_are_refused(tmp_path: Path) -> None:
    from cpf.agents.process import Checkpoint

    ck = Checkpoint(tmp_path, 1)
    ck.save(0, _core(), b"")
    assert not (tmp_path / "checkpoint-1").exists()  # created when first written
    ck.save(1, _core(), b"")
    ck.close()
    with pytest.raises(CpfError, match="not a checkpoint of vehicle 2"):
        Checkpoint(tmp_path, 2).load()
    bad = Checkpoint.HEADER.pack(b"CPFK", 0, 10, 12345) + b"x" * 10  # its CRC is wrong
    (tmp_path / "checkpoint-0").write_bytes(bad)
    (tmp_path / "checkpoint-1").write_bytes(bad)
    with pytest.raises(CpfError, match="both damaged"):
        Checkpoint(tmp_path, 1).load()


def test_a_kill_during_the_first_checkpoint_is_a_first_start(tmp_path: Path) -> None:
    """The first save torn (slot 1 never written): no checkpoint, not a damaged one, so
    the restarted vehicle starts afresh instead of failing at every restart."""
    from cpf.agents.process import Checkpoint

    ck = Checkpoint(tmp_path, 1)
    ck.save(0, _core(), b"")
    ck.close()
    raw = (tmp_path / "checkpoint-0").read_bytes()
    for torn in (b"", raw[:10], raw[: len(raw) // 2]):
        (tmp_path / "checkpoint-0").write_bytes(torn)
        assert Checkpoint(tmp_path, 1).load() is None


@pytest.mark.parametrize("argv", [
    ["--run-dir", "/r/x", "--vehicle", "12"],
    ["--vehicle", "12", "--run-dir", "/r/x"],
    ["--run-dir=/r/x", "--vehicle=12"],
])
def test_the_vehicle_command_line_reads_the_same_either_way(argv: list[str]) -> None:
    from cpf.agents.process import parse_args

    assert parse_args(argv) == (Path("/r/x"), 12)


@pytest.mark.parametrize(("argv", "code", "needle"), [
    (["--run-dir", "/r/x", "--vehicle", "x"], 2, "--vehicle: invalid int value: 'x'"),
    (["--run-dir", "/r/x"], 2, "the following arguments are required: --vehicle"),
    (["--help"], 0, "One vehicle of a fleet run"),
])
def test_the_vehicle_command_line_refuses_or_helps_through_argparse(
        argv: list[str], code: int, needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    from cpf.agents.process import parse_args

    with pytest.raises(SystemExit) as ex:
        parse_args(argv)
    out = capsys.readouterr()
    assert ex.value.code == code
    assert needle in out.out + out.err


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux prctl only")
def test_the_realtime_wait_has_a_1_us_timer_slack_on_its_own_thread() -> None:
    """cut_timer_slack sets the calling thread's slack (read back with PR_GET_TIMERSLACK),
    and only that thread's: the Zenoh and heartbeat threads keep theirs."""
    import ctypes
    import threading

    from cpf.agents.process import TIMER_SLACK_NS, cut_timer_slack

    libc = ctypes.CDLL(None, use_errno=True)
    pr_get_timerslack = 30
    before = libc.prctl(pr_get_timerslack, 0, 0, 0, 0)
    got: list[tuple[int | None, int]] = []

    def worker() -> None:
        got.append((cut_timer_slack(), libc.prctl(pr_get_timerslack, 0, 0, 0, 0)))

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert got == [(TIMER_SLACK_NS, TIMER_SLACK_NS)]
    assert libc.prctl(pr_get_timerslack, 0, 0, 0, 0) == before != TIMER_SLACK_NS
