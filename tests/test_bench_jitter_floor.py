"""The jitter floor's benchmark on real processes: it accounts every message, a stamp is
never before its instant, the work it is given is done, a process that fails ends the
run at once with nothing left behind, and its defaults are a vehicle's."""

from __future__ import annotations

import sys
from pathlib import Path

import psutil
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.bench_jitter_floor import (  # noqa: E402
    HEARTBEAT_S,
    POLL_S,
    TIMER_SLACK_NS,
    FloorError,
    Rx,
    parse_args,
    run_floor,
)

N, INSTANTS, PERIOD, PREWAKE = 3, 4, 0.1, 0.02


@pytest.mark.integration
@pytest.mark.parametrize("rx", list(Rx), ids=[r.value for r in Rx])
def test_every_message_is_accounted_and_no_stamp_precedes_its_instant(rx: Rx) -> None:
    work = 0.015  # s of CPU per sender and instant: 0.18 s in all, far above the rest
    run = run_floor(N, INSTANTS, PERIOD, rx, PREWAKE, work)  # FloorError on any loss
    assert len(run.jitter_ms) == N * INSTANTS
    assert len(run.by_rank_p50_ms) == len(run.by_rank_p99_ms) == N
    assert run.received == (N * (N - 1) * INSTANTS if rx.subscribes else 0)
    # the wait ends only once the clock reads the instant; time.time()'s float near
    # 1.8e9 s resolves 0.24 us, the stamp's time_ns() 1 ns: -1 us covers the rounding
    assert min(run.jitter_ms) >= -1e-3
    # each sender burnt `work` of its own CPU at every instant: the run's CPU holds it
    assert run.cpu_s >= N * INSTANTS * work
    assert run.slack_cut  # Linux: prctl(PR_SET_TIMERSLACK) needs no privilege


@pytest.mark.integration
def test_a_run_longer_than_the_receipt_wait_ends_well() -> None:
    # the listener of a `wake` run has nothing to hear: it is finished before the run
    # and must still wait for the end (it once gave up after the receipt wait, mid-run)
    run = run_floor(N, 6, PERIOD, Rx.WAKE, PREWAKE, receipt_wait=0.2)
    assert len(run.jitter_ms) == N * 6


@pytest.mark.integration
def test_a_process_that_fails_ends_the_run_at_once_and_leaves_nothing(
        tmp_path: Path) -> None:
    # an interpreter that exits 3 at once: no process ever becomes ready
    bad = tmp_path / "python"
    bad.write_text("#!/bin/sh\nexit 3\n")
    bad.chmod(0o755)
    before = {p.pid for p in psutil.Process().children(recursive=True)}
    with pytest.raises(FloorError, match=r"ready: .* exited with status 3 first"):
        run_floor(N, INSTANTS, PERIOD, Rx.CALLBACK, PREWAKE, python=str(bad))
    left = [p for p in psutil.Process().children(recursive=True) if p.pid not in before]
    assert left == []


def test_its_defaults_are_a_vehicles() -> None:
    from cpf.agents.process import POLL_S as VEHICLE_POLL_S
    from cpf.agents.process import TIMER_SLACK_NS as VEHICLE_SLACK_NS
    from cpf.messages import HEARTBEAT_PERIOD_S

    assert (POLL_S, HEARTBEAT_S, TIMER_SLACK_NS) == (
        VEHICLE_POLL_S, HEARTBEAT_PERIOD_S, VEHICLE_SLACK_NS)
    args = parse_args([])
    assert (args.poll, args.heartbeat) == (POLL_S, HEARTBEAT_S)


def test_bench_realtime_refuses_a_floor_it_does_not_model(
        capsys: pytest.CaptureFixture[str]) -> None:
    from benchmarks.bench_realtime import main as realtime_main

    for argv, says in ((["--floor", "--topology", "ring"], "--topology complete"),
                       (["--floor", "--tdma-slot", "0.1"], "no --tdma-slot"),
                       (["--floor", "--speed", "500"], "--speed in [0.1, 200]"),
                       (["--floor", "--via-shim"], "--via-shim"),
                       (["--floor", "--keep-up", "2"], "--keep-up")):
        with pytest.raises(SystemExit) as exc:
            realtime_main(argv)
        assert exc.value.code == 2
        assert says in capsys.readouterr().err


def test_bad_arguments_name_the_option(capsys: pytest.CaptureFixture[str]) -> None:
    for argv, option in ((["--vehicles", "1"], "--vehicles"),
                         (["--prewake", "2", "--period", "1"], "--prewake"),
                         (["--period", "0"], "--period"),
                         (["--prewake", "0.01", "--work", "0.01"], "--work"),
                         (["--prewake", "0", "--work", "0.001"], "--work"),
                         (["--heartbeat", "0.001"], "--heartbeat"),
                         (["--rx", "psychic"], "--rx")):
        with pytest.raises(SystemExit) as exc:
            parse_args(argv)
        assert exc.value.code == 2
        assert option in capsys.readouterr().err
    # no first wake and no work is a valid run
    args = parse_args(["--prewake", "0", "--work", "0"])
    assert (args.prewake, args.work) == (0.0, 0.0)
