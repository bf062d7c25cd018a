"""The shim started during the launcher's gain design waits for it (cpf.rundir
.await_design): woken by inotify's events, not by its periodic look (these tests give
it a 30 s period and require it to wake within seconds); it fails at once when the
design failed or the launcher went away, and is bounded in time."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from cpf.rundir import (
    DESIGN_FILE,
    DESIGN_PENDING,
    Mode,
    RunDirError,
    RunInfo,
    await_design,
    clear_design_pending,
    design_wait_supported,
    fail_design_pending,
    mark_design_pending,
    write_run_design,
    write_shared,
)

pytestmark = pytest.mark.skipif(not design_wait_supported(), reason="Linux inotify only")

#: The waiter's periodic look in these tests: far longer than any of them may take, so
#: only an inotify event can end a wait in time.
SLOW_POLL_S = 30.0
#: Wall seconds a woken wait may take on the loaded 2-core machine.
WAKE_BOUND_S = 10.0


def _run(tmp_path: Path) -> RunInfo:
    return RunInfo(run_id="r", fleet="f", scenario_path=str(tmp_path / "s.toml"),
                   mode=Mode.LOCKSTEP, speed=1.0, forever=False, router_port=7447,
                   out=str(tmp_path / "t.mcap"), run_dir=str(tmp_path))


class Waiter:
    """await_design in a thread; ``looked`` is set once it has made its first look (its
    watch exists then), so what the test does next happens during the wait."""

    def __init__(self, run: RunInfo) -> None:
        self.looked = threading.Event()
        self.result: list[bool | BaseException] = []
        self.elapsed = 0.0

        def stopped() -> bool:
            self.looked.set()
            return False

        def wait() -> None:
            t0 = time.monotonic()
            try:
                self.result.append(await_design(run, stopped, timeout_s=120.0,
                                                poll_s=SLOW_POLL_S))
            except BaseException as exc:  # reported in the test's thread
                self.result.append(exc)
            self.elapsed = time.monotonic() - t0

        self.thread = threading.Thread(target=wait)
        self.thread.start()
        assert self.looked.wait(WAKE_BOUND_S)

    def join(self) -> bool | BaseException:
        self.thread.join(WAKE_BOUND_S)
        assert not self.thread.is_alive(), "the wait was not woken by the event"
        assert self.elapsed < WAKE_BOUND_S
        assert len(self.result) == 1
        return self.result[0]


def test_nothing_pending_returns_at_once(tmp_path: Path) -> None:
    assert await_design(_run(tmp_path), lambda: False, timeout_s=5.0) is False


def test_the_design_written_during_the_wait_ends_it(tmp_path: Path) -> None:
    run = _run(tmp_path)
    mark_design_pending(run)
    waiter = Waiter(run)
    # as the launcher's design thread does: the file (a rename), then the marker away
    write_run_design(run, {"v": 1})
    clear_design_pending(run)
    assert waiter.join() is True
    assert (tmp_path / DESIGN_FILE).exists() and not (tmp_path / DESIGN_PENDING).exists()


def test_the_design_and_the_marker_gone_between_two_looks_is_a_design(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The launcher renames the design in, then removes the marker: a shim that looked
    for the design just before the rename and looks at the marker just after its
    removal must still take the design, not fail the run."""
    import cpf.rundir as rundir

    run = _run(tmp_path)
    mark_design_pending(run)
    real = rundir._pending_state

    def launcher_between_the_looks(path: Path) -> str | None:
        write_run_design(run, {"v": 1})
        clear_design_pending(run)
        return real(path)

    monkeypatch.setattr(rundir, "_pending_state", launcher_between_the_looks)
    assert await_design(run, lambda: False, timeout_s=5.0) is True


@pytest.mark.parametrize(("end", "why"), [
    (fail_design_pending, "the launcher's gain design failed"),
    (clear_design_pending, "the launcher ended the gain design without writing it"),
])
def test_a_design_that_ended_without_a_file_fails_the_wait(
        tmp_path: Path, end: Callable[[RunInfo], None], why: str) -> None:
    run = _run(tmp_path)
    mark_design_pending(run)
    waiter = Waiter(run)
    end(run)
    err = waiter.join()
    assert isinstance(err, RunDirError) and why in str(err), err


def test_a_marker_left_by_a_launcher_that_is_gone_fails_at_once(tmp_path: Path) -> None:
    """A launcher killed during the design leaves its marker: a shim started by hand
    later fails at once, naming it, instead of waiting for the bound."""
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    run = _run(tmp_path)
    write_shared(tmp_path / DESIGN_PENDING, f"{gone}\n")
    with pytest.raises(RunDirError, match=rf"the launcher \(pid {gone}\) is gone"):
        await_design(run, lambda: False, timeout_s=60.0, poll_s=SLOW_POLL_S)
    write_shared(tmp_path / DESIGN_PENDING, f"{os.getpid()}\n")  # alive: it waits
    with pytest.raises(RunDirError, match=r"no gains\.json within 0\.2 s"):
        await_design(run, lambda: False, timeout_s=0.2)


def test_the_wait_is_bounded_and_ends_on_stop(tmp_path: Path) -> None:
    run = _run(tmp_path)
    mark_design_pending(run)
    t0 = time.monotonic()
    with pytest.raises(RunDirError, match=r"no gains\.json within 0\.2 s"):
        await_design(run, lambda: False, timeout_s=0.2)
    assert time.monotonic() - t0 < WAKE_BOUND_S  # bounded (0.2 s plus the machine's noise)
    calls: list[int] = []

    def stopped() -> bool:
        calls.append(1)
        return len(calls) >= 2  # a SIGTERM after the first look

    assert await_design(run, stopped, timeout_s=60.0, poll_s=0.01) is False
    assert len(calls) == 2
