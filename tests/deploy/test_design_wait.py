"""The shim started during the launcher's gain design waits for it (cpf.rundir
.await_design): on inotify's events, never on a sleep; it fails at once when the
design ends without a file, and is bounded in time."""

from __future__ import annotations

import threading
import time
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
    mark_design_pending,
    write_run_design,
)

pytestmark = pytest.mark.skipif(not design_wait_supported(), reason="Linux inotify only")


def _run(tmp_path: Path) -> RunInfo:
    return RunInfo(run_id="r", fleet="f", scenario_path=str(tmp_path / "s.toml"),
                   mode=Mode.LOCKSTEP, speed=1.0, forever=False, router_port=7447,
                   out=str(tmp_path / "t.mcap"), run_dir=str(tmp_path))


def test_nothing_pending_returns_at_once(tmp_path: Path) -> None:
    assert await_design(_run(tmp_path), lambda: False, timeout_s=5.0) is False


def test_the_design_written_by_another_thread_ends_the_wait(tmp_path: Path) -> None:
    run = _run(tmp_path)
    mark_design_pending(run)
    waiting = threading.Event()
    got: list[bool | BaseException] = []

    def wait() -> None:
        waiting.set()
        try:
            got.append(await_design(run, lambda: False, timeout_s=60.0))
        except BaseException as exc:  # reported below, in the test's thread
            got.append(exc)

    t = threading.Thread(target=wait)
    t.start()
    assert waiting.wait(10.0)
    # as the launcher's design thread does: the file (a rename), then the marker away
    write_run_design(run, {"v": 1})
    clear_design_pending(run)
    t.join(30.0)
    assert not t.is_alive()
    assert got == [True]
    assert (tmp_path / DESIGN_FILE).exists() and not (tmp_path / DESIGN_PENDING).exists()


def test_a_design_that_ended_without_a_file_fails_the_wait(tmp_path: Path) -> None:
    run = _run(tmp_path)
    mark_design_pending(run)
    clear_design_pending(run)  # the launcher's design failed (its finally)
    # nothing pending any more: the shim designs itself as when started by hand
    assert await_design(run, lambda: False, timeout_s=5.0) is False
    mark_design_pending(run)
    done = threading.Event()
    errors: list[BaseException] = []

    def wait() -> None:
        try:
            await_design(run, lambda: False, timeout_s=60.0)
        except RunDirError as exc:
            errors.append(exc)
        done.set()

    t = threading.Thread(target=wait)
    t.start()
    clear_design_pending(run)
    assert done.wait(30.0)
    t.join()
    assert len(errors) == 1 and "without writing gains.json" in str(errors[0])


def test_the_wait_is_bounded_and_ends_on_stop(tmp_path: Path) -> None:
    run = _run(tmp_path)
    mark_design_pending(run)
    t0 = time.monotonic()
    with pytest.raises(RunDirError, match=r"no gains\.json within 0\.2 s"):
        await_design(run, lambda: False, timeout_s=0.2)
    assert time.monotonic() - t0 < 10.0  # bounded (0.2 s plus the machine's noise)
    calls: list[int] = []

    def stopped() -> bool:
        calls.append(1)
        return len(calls) >= 2  # a SIGTERM after the first look

    assert await_design(run, stopped, timeout_s=60.0, poll_s=0.01) is False
    assert len(calls) == 2
