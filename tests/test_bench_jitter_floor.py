"""The jitter floor's benchmark on real processes: it accounts every message, a stamp is
never before its instant, and its ranks order the senders of one instant."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks.bench_jitter_floor import main, run_floor  # noqa: E402

pytestmark = pytest.mark.integration

N, INSTANTS, PERIOD, PREWAKE = 3, 4, 0.1, 0.01


@pytest.mark.parametrize("rx", ["callback", "fifo", "none", "wake"])
def test_every_message_is_accounted_and_no_stamp_precedes_its_instant(rx: str) -> None:
    run = run_floor(N, INSTANTS, PERIOD, rx, PREWAKE)  # raises FloorError on a loss
    assert len(run.jitter_ms) == N * INSTANTS
    # each sender receives the chi of the N - 1 others at every instant, when subscribed
    assert run.received == (N * (N - 1) * INSTANTS if rx in ("callback", "fifo") else 0)
    # the wait ends only once the clock reads the instant; time.time()'s float near
    # 1.8e9 s resolves 0.24 us, the stamp's time_ns() 1 ns: -1 us covers the rounding
    assert min(run.jitter_ms) >= -1e-3
    fig = run.figures(PERIOD)
    assert len(fig["by_rank_p99_ms"]) == N
    # the k-th sender of an instant stamps no earlier than the (k-1)-th of that instant,
    # so each rank's median is at least the one before it
    assert fig["by_rank_p50_ms"] == sorted(fig["by_rank_p50_ms"])
    assert fig["p50_ms"] <= fig["p99_ms"] <= fig["max_ms"]


def test_bad_arguments_name_the_field(capsys: pytest.CaptureFixture[str]) -> None:
    for argv, field in ((["--vehicles", "1"], "--vehicles"),
                        (["--prewake", "2", "--period", "1"], "--prewake"),
                        (["--period", "0"], "--period")):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2
        assert field in capsys.readouterr().err
