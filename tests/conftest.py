"""Shared fixtures: scenario paths, a cached run of the paper's example, the analysis tests'
golden traces, and a harness for real fleets (``cpf`` child processes, leftover checks).

Test modules get these through fixtures or, for plain helpers and types, ``from conftest
import ...``; they never import each other.  This is the only ``conftest.py`` under tests/
(a second one would replace ``sys.modules["conftest"]`` for the modules collected after it,
and mypy would see two modules named ``conftest``)."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import psutil
import pytest

if TYPE_CHECKING:
    from cpf.sim import Record, RecordKind

P = TypeVar("P")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """A ``slow`` test is outside the fast lane too: it also counts as ``integration``, so
    ``python -m pytest -m "not integration"`` (the fast lane) skips both kinds."""
    for item in items:
        if item.get_closest_marker("slow") is not None:
            item.add_marker(pytest.mark.integration)

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"


def line_fleet(path: Path, n: int, **kw: Any) -> Path:
    """Write ``benchmarks.scenarios.line_fleet_toml(n, **kw)`` (n paper vessels on
    parallel lines) to ``path`` and return it: the fleets the chaos tests break."""
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from benchmarks.scenarios import line_fleet_toml

    path.write_text(line_fleet_toml(n, **kw))
    return path
GOLDEN = Path(__file__).resolve().parent / "cpf" / "analysis" / "golden"


@pytest.fixture(scope="session")
def paper_scenario_path() -> Path:
    return SCENARIOS / "paper.toml"


@pytest.fixture(scope="session")
def paper_trace(tmp_path_factory: pytest.TempPathFactory, paper_scenario_path: Path) -> Path:
    """The paper's example simulated once per test session, as an MCAP file."""
    from cpf.commands import Summary, simulate
    from cpf.fleet import build_fleet
    from cpf.scenario import load_scenario

    out = tmp_path_factory.mktemp("paper") / "paper.mcap"
    fleet = build_fleet(load_scenario(paper_scenario_path))
    simulate(fleet, out, progress=None, summary=Summary())
    return out


@pytest.fixture(scope="session")
def golden() -> Path:
    """The analysis tests' golden traces (tests/cpf/analysis/golden/, see make_golden.py)."""
    return GOLDEN


def payloads(records: Iterable[Record], kind: RecordKind, cls: type[P]) -> list[P]:
    """The payloads of the simulator records of ``kind``, each checked to be a ``cls``."""
    out: list[P] = []
    for r in records:
        if r.kind is kind:
            assert isinstance(r.payload, cls), r
            out.append(r.payload)
    return out


# --------------------------------------------------------------------------- real fleets
CPF = [sys.executable, "-m", "cpf.cli"]


def child_env() -> dict[str, str]:
    """The environment of a ``cpf`` child process: this one's (CPF_RUNS_DIR included)."""
    return {**os.environ, "PYTHONUNBUFFERED": "1"}


@pytest.fixture(autouse=True)
def _runs_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test's run directories go under its own ``tmp_path / "runs"`` (CPF_RUNS_DIR),
    never into the user's state directory, also for the ``cpf`` processes it starts."""
    monkeypatch.setenv("CPF_RUNS_DIR", str(tmp_path / "runs"))


def leftovers(path: Path) -> list[psutil.Process]:
    """Live processes whose command line mentions ``path`` (zombies count as gone)."""
    needle = str(path.resolve())
    out = []
    for p in psutil.process_iter(["cmdline", "status"]):
        if p.pid == os.getpid() or p.info["status"] == psutil.STATUS_ZOMBIE:
            continue
        if any(needle in part for part in (p.info["cmdline"] or ())):
            out.append(p)
    return out


@pytest.fixture
def fleet_dir(tmp_path: Path) -> Iterator[Path]:
    """``tmp_path`` for a real fleet; afterwards nothing started under it may still run
    (killed if so, and the test fails)."""
    yield tmp_path
    left = leftovers(tmp_path)
    for p in left:
        p.kill()
    psutil.wait_procs(left, timeout=10)
    assert not left, f"processes left behind: {[p.pid for p in left]}"


class Cpf:
    """The ``cpf`` command as a child process in its own session (process group);
    its stderr lines are streamed to a queue so a test can wait on progress lines."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.stdout_path = cwd / f"cpf-{os.getpid()}-{id(self)}.out"
        self._out = open(self.stdout_path, "w")  # closed in wait()
        self.proc = subprocess.Popen(
            [*CPF, *args], cwd=cwd, env=child_env(), stdout=self._out, stderr=subprocess.PIPE,
            text=True, start_new_session=True,
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.err: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)
            self.lines.put(line)
        self.lines.put(None)

    def wait_line(self, pattern: str, timeout: float) -> str:
        """Block until a stderr line matches ``pattern`` (AssertionError after timeout)."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise AssertionError(
                    f"no line /{pattern}/ within {timeout} s: {self.err}") from None
            if line is None:
                raise AssertionError(f"cpf ended before /{pattern}/: {self.err}")
            if re.search(pattern, line):
                return line

    def wait(self, timeout: float) -> tuple[int, str]:
        """Its exit status and stdout (SIGTERM to its group if it outlives ``timeout``)."""
        try:
            rc = self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGTERM)
                self.proc.wait(timeout=60)
            self._out.close()
        return rc, self.stdout_path.read_text()


def run_cpf(args: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    """``cpf ARGS`` to completion (TimeoutExpired after ``timeout`` s)."""
    return subprocess.run([*CPF, *args], cwd=cwd, env=child_env(), capture_output=True, text=True,
                          timeout=timeout)


class CpfCli:
    """Runs ``cpf`` commands in one test's fleet directory."""

    def __init__(self, cwd: Path) -> None:
        self.cwd = cwd

    def run(self, *args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
        return run_cpf(list(args), self.cwd, timeout)

    def start(self, *args: str) -> Cpf:
        return Cpf(list(args), self.cwd)


@pytest.fixture
def cpf(fleet_dir: Path) -> CpfCli:
    """``cpf`` in ``fleet_dir`` (which is checked for leftover processes afterwards)."""
    return CpfCli(fleet_dir)


#: ``short_scenario(duration)``: see the fixture.
ShortScenario = Callable[[float], Path]


@pytest.fixture
def short_scenario(tmp_path: Path) -> ShortScenario:
    """``short_scenario(duration)``: the paper's scenario with its duration (s) replaced,
    written to ``tmp_path / "short.toml"`` (the test's ``fleet_dir``)."""

    def make(duration: float) -> Path:
        text, n = re.subn(r"(?m)^duration = 300\.0", f"duration = {duration}",
                          (SCENARIOS / "paper.toml").read_text())
        assert n == 1
        p = tmp_path / "short.toml"
        p.write_text(text)
        return p

    return make


def only_fell_behind(mcap: Path) -> bool:
    """Whether the one fault of a realtime run is that the fleet did not keep up with its
    speed (``behind`` statuses, and every fault line of the final status says so).  On
    a machine loaded on purpose a whole fleet sometimes misses a period by a few hundred
    milliseconds: that is reported, and a test about something else (accounting,
    convergence) accepts it, never any other fault."""
    from cpf.trace import iter_messages

    st = [m.data for m in iter_messages(mcap) if m.topic.endswith("/net/status")]
    if not st or st[-1].get("state") != "ended" or not st[-1].get("faults"):
        return False
    return (any(x.get("state") == "behind" for x in st)
            and all("does not keep up" in f for f in st[-1]["faults"]))


class Ports:
    """A realtime shim's ports that record every put (tests of the shim without Zenoh)."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []
        self.probes: list[int] = []

    def put(self, key: str, data: bytes) -> None:
        self.puts.append((key, data))

    def grant(self, vid: int, n: int, data: bytes) -> None:
        raise AssertionError("no grants in realtime")

    def probe(self, vid: int) -> None:
        self.probes.append(vid)


class Clock:
    """A wall clock the test sets (``now``, s)."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now
