"""Fleet benchmarks: lockstep fleet vs ``cpf simulate``, and scale (10/30/100 vehicles).

Usage::

    python benchmarks/bench_fleet.py [--repeats 3] [--sizes 10,30,100] [--skip-compare]
                                     [--skip-scale] [--keep DIR] [--hosts LAB.toml]

1. **Lockstep vs simulate** (the paper's scenario, 3 vehicles, 300 s): ``--repeats``
   times, interleaved, a real ``cpf run --mode lockstep`` (supervisord + shim/router +
   logger + one process per vehicle) and a ``cpf simulate`` of the same scenario, both
   writing their MCAP trace.  Figures (medians):

   * ``run phase``: the shim's own wall time from its first grant to the
     acknowledgement of its last one (the line ``shim: N grants, ... in W s wall`` of
     ``RUN/logs/shim.log``), i.e. the fleet's wall time excluding start-up;
   * ``alive->exit``: wall time from the launcher's line "all N processes alive" to the
     exit of ``cpf run`` (run phase + end-of-run handshake + supervisord shutdown);
   * ``simulate``: ``cpf simulate``'s own "in X s wall" figure (the run only: scenario
     loading and gain design excluded, MCAP writing included);
   * ratio = run phase / simulate (target <= 1.5);
   * start-up: the launcher's "all N processes alive in S s" (from the start of the
     shim to the last vehicle's liveliness token; target <= 2 s) and, for reference,
     the wall time from spawning ``cpf run`` to that line (adds the ``cpf`` command's
     own start-up, run-directory preparation and supervisord's start).

2. **Scale**: ``line_fleet_toml(n)`` (ring, h = 10 s, 300 s simulated) for each n of
   ``--sizes``, once each, lockstep: total wall time of ``cpf run`` (target for 100
   vehicles: <= 60 s including start-up), its phases, the peak of the sum of the RSS of
   every process of the run (launcher, supervisord, shim, logger, vehicles; sampled
   every 0.25 s with psutil while it runs), the CPU seconds per role (sampled; the total
   from ``wait4``), and ``cpf simulate`` of the same scenario for reference.

With ``--hosts LAB.toml`` (as root; e.g. ``deploy/lab/four-hosts.toml``), benchmark 2 also
runs every n across the hosts of that lab (``cpf run --hosts``: one network namespace per
host, one Zenoh router per host linked to the shim's), right after the single-host run of
the same n, and prints both rows (``1 host`` / ``lab``).  The lab's hosts share this
machine's cores: the figures measure the cost of the routers and links, not a speed-up.

Every run goes to a temporary directory that is removed at the end (``--keep DIR``
keeps them under DIR instead).  The machine is shared and noisy: medians and ratios
measured side by side in one invocation are what to quote.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.scenarios import line_fleet_toml  # noqa: E402
from cpf.messages import KeyKind  # noqa: E402

TARGET_RATIO = 1.5
TARGET_STARTUP_S = 2.0
TARGET_100_WALL_S = 30.0  # issue 10 (was 60 s)
#: issue 10: the 100-vehicle run against its own `cpf simulate` (whole processes), the
#: shim's start -> all alive, the peak PSS sum of the run's processes
TARGET_100_SIM_RATIO = 1.6
TARGET_100_ALIVE_S = 5.0
TARGET_100_PSS_MB = 1536.0
#: Wall seconds between two samples of the run's processes (RSS, CPU times).
SAMPLE_S = 0.25
#: A fleet run that takes longer than this is killed (the benchmark then reports it).
RUN_TIMEOUT_S = 600.0

_ALIVE_RE = re.compile(r"all (\d+) processes alive in ([\d.]+) s")
_STEP_RE = re.compile(r"(?:starting|waiting for the) (shim|logger|\d+ vehicles)\b.*?\.\.\. "
                      r"alive \(([\d.]+) s\)")
_SHIM_RE = re.compile(r"shim: (\d+) grants, (\d+) delivered, (\d+) dropped in ([\d.]+) s wall")
_SHIM_ALIVE_RE = re.compile(r"(?:starting|waiting for the) shim\b.*alive")
_SIM_RE = re.compile(r"in ([\d.]+) s wall, (\d+) grants")
ROLES = ("launcher", "supervisord", "shim", "logger", "vehicle", "spawning")


def role_of(cmdline: Sequence[str], launcher_pid: int, pid: int) -> str:
    """The role of one process of a run, from its command line."""
    if pid == launcher_pid:
        return "launcher"
    text = " ".join(cmdline)
    for needle, role in (("cpf.network.shim", "shim"), ("cpf.recorder.logger", "logger"),
                         ("cpf.agents.process", "vehicle"), ("supervisord", "supervisord")):
        if needle in text:
            return role
    return "other"


@dataclass
class Sampler:
    """Samples RSS and CPU times of a process tree every ``interval`` wall seconds.

    Keeps the peak of the summed RSS (all processes; and programs only, i.e. without
    launcher and supervisord), the last CPU time seen per pid (by role) and a time
    series of (wall s since start, CPU s per role) to attribute CPU to run phases.
    """

    root_pid: int
    t_start: float
    interval: float = SAMPLE_S
    peak_rss: int = 0
    peak_rss_programs: int = 0
    peak_rss_at: float = 0.0
    peak_procs: int = 0
    peak_pss: int = 0
    pss_every: int = 8
    cpu_last: dict[int, tuple[str, float]] = field(default_factory=dict)
    series: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _procs: dict[int, psutil.Process] = field(default_factory=dict)
    _roles: dict[int, str] = field(default_factory=dict)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def _tree(self) -> list[psutil.Process]:
        try:
            root = self._procs.setdefault(self.root_pid, psutil.Process(self.root_pid))
            kids = root.children(recursive=True)
        except psutil.Error:
            return []
        out = [root]
        for k in kids:
            out.append(self._procs.setdefault(k.pid, k))
        return out

    def sample(self, with_pss: bool = False) -> None:
        rss = rss_prog = pss = 0
        n = 0
        for p in self._tree():
            try:
                with p.oneshot():
                    role = self._roles.get(p.pid)
                    if role is None:
                        role = role_of(p.cmdline(), self.root_pid, p.pid)
                        # A program forked by supervisord but not yet exec'd still has
                        # supervisord's command line: classify it again next time.
                        if role != "supervisord" or p.ppid() == self.root_pid:
                            self._roles[p.pid] = role
                        else:
                            role = "spawning"
                    m = p.memory_info().rss
                    c = p.cpu_times()
                    if with_pss:
                        pss += p.memory_full_info().pss
            except psutil.Error:
                continue
            n += 1
            rss += m
            if role not in ("launcher", "supervisord"):
                rss_prog += m
            self.cpu_last[p.pid] = (role, c.user + c.system)
        now = time.perf_counter() - self.t_start
        if rss > self.peak_rss:
            self.peak_rss, self.peak_rss_at, self.peak_procs = rss, now, n
        self.peak_rss_programs = max(self.peak_rss_programs, rss_prog)
        self.peak_pss = max(self.peak_pss, pss)
        self.series.append((now, self.cpu_by_role()))

    def cpu_by_role(self) -> dict[str, float]:
        out = dict.fromkeys(ROLES, 0.0)
        for role, c in self.cpu_last.values():
            out[role] = out.get(role, 0.0) + c
        return out

    def cpu_at(self, t: float) -> dict[str, float]:
        """CPU seconds per role at the last sample taken at or before ``t``."""
        best = dict.fromkeys(ROLES, 0.0)
        for ts, c in self.series:
            if ts > t:
                break
            best = c
        return best

    def _loop(self) -> None:
        k = 0
        while not self._stop.is_set():
            self.sample(with_pss=k % self.pss_every == 0)
            k += 1
            self._stop.wait(self.interval)


@dataclass(frozen=True)
class FleetRun:
    """Measured figures of one ``cpf run`` (wall seconds unless stated)."""

    label: str
    rc: int
    wall_total: float  # spawn of `cpf run` -> its exit
    t_alive: float  # spawn -> "all N processes alive" line
    launcher_alive: float  # the launcher's own "alive in S s" figure
    steps: dict[str, float]  # "shim"/"logger"/"N vehicles" -> launcher's "alive (x s)"
    run_phase: float  # the shim's "in W s wall"
    grants: int
    delivered: int
    n_programs: int
    peak_rss_mb: float
    peak_rss_programs_mb: float
    peak_procs: int
    peak_pss_mb: float  # peak of the summed PSS, sampled every 2 s (shared pages split)
    cpu_total: float  # wait4 rusage of `cpf run` and all it reaped (user + sys)
    machine_busy: float  # CPU s used by the whole machine during the run (all processes)
    cpu_by_role: dict[str, float]  # sampled, last value seen per pid
    cpu_by_role_at_alive: dict[str, float]
    cpu_by_role_at_run_end: dict[str, float]  # at t_alive + run_phase (sampled)
    cpu_series: tuple[tuple[float, dict[str, float]], ...]  # (wall s since spawn, CPU s/role)
    run_dir: Path
    out: Path
    failure: str = ""  # rc != 0 (allow_failure): what failed, in brief

    @property
    def after_alive(self) -> float:
        return self.wall_total - self.t_alive


def _machine_busy() -> float:
    """CPU seconds the whole machine has spent busy (all cores, not idle/iowait)."""
    c = psutil.cpu_times()
    return float(sum(c) - c.idle - getattr(c, "iowait", 0.0))


class BenchError(RuntimeError):
    """A benchmark run failed (its logs are quoted; ``brief``: a few lines of them)."""

    def __init__(self, message: str, brief: str | None = None) -> None:
        super().__init__(message)
        self.brief = brief if brief is not None else message.splitlines()[0]


def _tail(text: str, lines: int = 3, width: int = 300) -> str:
    """The last ``lines`` lines of ``text``, each cut to ``width`` characters."""
    return " | ".join(s if len(s) <= width else s[:width] + " ..."
                      for s in text.strip().splitlines()[-lines:])


def _reader(stream: Iterator[str], t0: float, lines: list[tuple[float, str]],
            on_line: Callable[[str], None] | None) -> None:
    for line in stream:
        text = line.rstrip("\n")
        lines.append((time.perf_counter() - t0, text))
        if on_line is not None:
            on_line(text)


def run_fleet(scenario: Path, run_dir: Path, out: Path, *, mode: str = "lockstep",
              speed: float = 1.0, label: str = "", sample: bool = True,
              interval: float = SAMPLE_S,
              on_line: Callable[[str], None] | None = None,
              allow_failure: bool = False, hosts: Path | None = None,
              extra: Sequence[str] = ()) -> FleetRun:
    """One ``cpf run`` of ``scenario`` in ``run_dir``, measured (see the module docstring).

    ``on_line`` is called (in a reader thread) with each line ``cpf run`` prints, as
    it prints it.  A run that fails raises BenchError, unless ``allow_failure`` and the
    run got through its run phase (the shim printed its grants line): then the figures
    are returned with ``rc`` and ``failure`` set.  ``hosts``: run across the hosts of
    this lab file (``cpf run --hosts``).
    """
    cmd = [sys.executable, "-m", "cpf.cli", "run", str(scenario), "--out", str(out),
           "--run-dir", str(run_dir), "--mode", mode, "--speed", repr(speed), *extra]
    shim_dir = run_dir
    if hosts is not None:
        from cpf.deploy.hosts import load_hosts

        cmd += ["--hosts", str(hosts)]
        shim_dir = run_dir / load_hosts(hosts).shim  # that host's bundle
    lines: list[tuple[float, str]] = []
    m0 = _machine_busy()
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, bufsize=1)
    assert proc.stdout is not None
    reader = threading.Thread(target=_reader, args=(proc.stdout, t0, lines, on_line),
                              daemon=True)
    reader.start()
    sampler = Sampler(proc.pid, t0, interval=interval)
    if sample:
        sampler.start()
    timer = threading.Timer(RUN_TIMEOUT_S, proc.terminate)
    timer.start()
    try:
        _, status, ru = os.wait4(proc.pid, 0)
    finally:
        timer.cancel()
    wall_total = time.perf_counter() - t0
    machine = _machine_busy() - m0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if sample:
        sampler.stop()
    reader.join()
    text = "\n".join(s for _, s in lines)
    shim_log = (shim_dir / "logs" / "shim.log")
    shim_text = shim_log.read_text(errors="replace") if shim_log.exists() else ""
    m_alive = next(((t, _ALIVE_RE.search(s)) for t, s in lines if _ALIVE_RE.search(s)), None)
    m_shim = _SHIM_RE.search(shim_text)
    brief = (f"cpf run {label} failed (rc {proc.returncode}) after {wall_total:.1f} s; "
             f"{_tail(text, 1)}; shim.log ends: {_tail(shim_text)}")
    if (proc.returncode != 0 and not allow_failure) or m_alive is None or m_shim is None:
        raise BenchError(f"cpf run {label} failed (rc {proc.returncode}):\n{text}\n"
                         f"--- shim.log ---\n{shim_text}", brief=brief)
    t_alive, ma = m_alive
    assert ma is not None
    steps = {m.group(1): float(m.group(2)) for _, s in lines for m in [_STEP_RE.search(s)] if m}
    return FleetRun(
        label=label, rc=proc.returncode, wall_total=wall_total, t_alive=t_alive,
        launcher_alive=float(ma.group(2)), steps=steps, run_phase=float(m_shim.group(4)),
        grants=int(m_shim.group(1)), delivered=int(m_shim.group(2)),
        n_programs=int(ma.group(1)), peak_rss_mb=sampler.peak_rss / 2**20,
        peak_rss_programs_mb=sampler.peak_rss_programs / 2**20, peak_procs=sampler.peak_procs,
        peak_pss_mb=sampler.peak_pss / 2**20,
        cpu_total=ru.ru_utime + ru.ru_stime, machine_busy=machine,
        cpu_by_role=sampler.cpu_by_role(),
        cpu_by_role_at_alive=sampler.cpu_at(t_alive),
        cpu_by_role_at_run_end=sampler.cpu_at(t_alive + float(m_shim.group(4))),
        cpu_series=tuple(sampler.series), run_dir=run_dir, out=out,
        failure=brief if proc.returncode != 0 else "",
    )


@dataclass(frozen=True)
class SimRun:
    wall_total: float  # spawn -> exit of `cpf simulate`
    wall_run: float  # its own "in X s wall" (the run, MCAP included)
    grants: int
    cpu_total: float
    peak_rss_mb: float  # ru_maxrss


def run_simulate(scenario: Path, out: Path) -> SimRun:
    """One ``cpf simulate SCENARIO --out OUT -q`` in a fresh process, measured."""
    cmd = [sys.executable, "-m", "cpf.cli", "simulate", str(scenario), "--out", str(out), "-q"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    assert proc.stdout is not None
    data = proc.stdout.read().decode(errors="replace")
    _, status, ru = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    m = _SIM_RE.search(data)
    if proc.returncode != 0 or m is None:
        raise BenchError(f"cpf simulate failed (rc {proc.returncode}):\n{data}")
    return SimRun(wall_total=wall, wall_run=float(m.group(1)), grants=int(m.group(2)),
                  cpu_total=ru.ru_utime + ru.ru_stime, peak_rss_mb=ru.ru_maxrss / 1024)


@dataclass(frozen=True)
class Timeline:
    """Per-grant phases of a lockstep run, from the logger's receive times (ms, medians).

    For grant k (T_{k-1}, T_k]: ``busy`` = first message of any vehicle in the grant
    -> last chi at T_k (the vehicles integrating and publishing); ``route`` = that chi
    -> the last net/event of T_k (acks collected, routed, events published by the
    shim); ``restart`` = that event -> the first message of grant k+1 (the shim drains
    the telemetry, sends the next grants; a vehicle integrates to its first sample).
    """

    grants: int
    busy_ms: float
    route_ms: float
    restart_ms: float

    @property
    def per_grant_ms(self) -> float:
        return self.busy_ms + self.route_ms + self.restart_ms


Record = tuple[str, dict[str, Any], int]
"""(key, decoded message, receive wall time ns) as one client received it."""


def mcap_records(mcap: Path) -> list[Record]:
    """The messages of a trace with the logger's receive times (MCAP publish_time)."""
    from cpf.trace import iter_messages

    return [(m.topic, m.data, m.publish_time_ns) for m in iter_messages(mcap)]


def grant_timeline(records: Sequence[Record]) -> Timeline:
    first: dict[float, int] = {}  # T_k -> first receive of any message with t in (T_{k-1}, T_k]
    chi_last: dict[float, int] = {}
    ev_last: dict[float, int] = {}
    msgs = []
    for topic, data, recv in records:
        leaf = topic.rsplit("/", 1)[-1]
        if leaf == "chi":
            t = float(data["t"])
            chi_last[t] = max(chi_last.get(t, 0), recv)
        elif leaf == "event":  # one event, or a batch of them (the observer's stamps)
            for ev in data["events"] if data.get("kind") == "events" else (data,):
                t = float(ev["t_send"])
                ev_last[t] = max(ev_last.get(t, 0), recv)
        if leaf in ("chi", "state"):
            msgs.append((float(data["t"]), recv))
    ts = sorted(chi_last)
    for t, pub in msgs:
        k = next((T for T in ts if t <= T + 1e-9), None)
        if k is not None:
            first[k] = min(first.get(k, pub), pub)
    busy, route, restart = [], [], []
    for a, b in itertools.pairwise(ts):
        busy.append(chi_last[b] - first[b])
        if a in ev_last:
            route.append(ev_last[a] - chi_last[a])
            restart.append(first[b] - ev_last[a])
    return Timeline(grants=len(ts), busy_ms=med(busy) / 1e6, route_ms=med(route) / 1e6,
                    restart_ms=med(restart) / 1e6)


# --------------------------------------------------------------------------- observer
@dataclass
class Observer:
    """A Zenoh client of a run that records (key, payload, receive wall ns) of some topics.

    It connects when ``cpf run`` reports the shim alive (run.json, the secrets and the
    router exist then, no vehicle has started yet), as Zenoh user ``logger`` with the
    run's own per-run password (``RUN/secrets/logger``): the logger's ACL lets it
    subscribe to the fleet's key space.  Its callback only takes the time and appends,
    so its stamps do not wait for a busy main thread to release the GIL (the logger's
    do, while it validates and writes earlier messages).  Pass :meth:`on_line` to
    :func:`run_fleet`.

    Attributes:
        run_dir: the run directory of the run to observe.
        keys: the kinds of key to subscribe to (a vehicle leaf: that leaf of every
            vehicle; otherwise the fleet-wide key), spelled by ``cpf.messages.Keys``.
    """

    run_dir: Path
    keys: tuple[KeyKind, ...]
    got: list[tuple[str, bytes, int]] = field(default_factory=list)
    error: str | None = None
    _session: Any = None
    _subs: list[Any] = field(default_factory=list)

    def on_line(self, line: str) -> None:
        if self._session is None and self.error is None and _SHIM_ALIVE_RE.search(line):
            import zenoh

            from cpf.errors import CpfError

            try:
                self._open()
            except (zenoh.ZError, CpfError, OSError) as exc:  # reported; the run goes on
                self.error = f"{type(exc).__name__}: {exc}"

    def _open(self) -> None:
        import zenoh

        from cpf.messages import Keys, Role, user_name
        from cpf.network.zenoh_config import client_config
        from cpf.rundir import RunInfo, read_secret

        run = RunInfo.load(self.run_dir)
        keys = Keys(run.fleet)
        user = user_name(Role.LOGGER)
        self._session = zenoh.open(
            client_config(run.router_port, user=user, password=read_secret(run, user)))
        got = self.got

        def cb(sample: Any) -> None:
            now = time.time_ns()
            got.append((str(sample.key_expr), sample.payload.to_bytes(), now))

        for kind in self.keys:
            expr = (keys.all_vehicles(kind) if kind in (KeyKind.CHI, KeyKind.STATE, KeyKind.INBOX)
                    else keys.of(kind))
            self._subs.append(self._session.declare_subscriber(expr, cb))

    def records(self) -> list[Record]:
        return [(k, json.loads(p), t) for k, p, t in self.got]

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()
        if self._session is not None:
            self._session.close()
            self._session = None


def med(xs: Sequence[float]) -> float:
    return statistics.median(xs)


def fmt_roles(c: dict[str, float]) -> str:
    return ", ".join(f"{r} {c.get(r, 0.0):.1f}" for r in ROLES)


# --------------------------------------------------------------------------- benchmark 1
def bench_compare(work: Path, repeats: int) -> None:
    scn = ROOT / "scenarios" / "paper.toml"
    print(f"== 1. lockstep fleet vs cpf simulate: {scn.relative_to(ROOT)} "
          f"(3 vehicles, 300 s), {repeats} repeats, interleaved")
    fleets: list[FleetRun] = []
    sims: list[SimRun] = []
    hdr = (f"{'rep':>3s} {'run phase':>9s} {'simulate':>8s} {'ratio':>6s} {'alive->exit':>11s} "
           f"{'startup':>7s} {'spawn->alive':>12s} {'shim/logger/veh':>16s} {'total':>6s}")
    print(hdr)
    for r in range(repeats):
        f = run_fleet(scn, work / f"paper-fleet-{r}", work / f"paper-fleet-{r}.mcap",
                      label=f"paper #{r}")
        s = run_simulate(scn, work / f"paper-sim-{r}.mcap")
        fleets.append(f)
        sims.append(s)
        st = "/".join(f"{v:.1f}" for v in f.steps.values())
        print(f"{r:3d} {f.run_phase:9.3f} {s.wall_run:8.3f} {f.run_phase / s.wall_run:6.2f} "
              f"{f.after_alive:11.2f} {f.launcher_alive:7.2f} {f.t_alive:12.2f} {st:>16s} "
              f"{f.wall_total:6.2f}")
        if f.grants != s.grants:
            raise BenchError(f"fleet made {f.grants} grants, simulate {s.grants}")
    tls = [grant_timeline(mcap_records(f.out)) for f in fleets]
    # One more run, with an observer client, to time the grant phases without the
    # logger's GIL in the receive stamps (not used for the figures above).
    obs = Observer(work / "paper-observed", (KeyKind.CHI, KeyKind.STATE, KeyKind.NET_EVENT))
    try:
        fo = run_fleet(scn, work / "paper-observed", work / "paper-observed.mcap",
                       label="paper observed", on_line=obs.on_line)
    finally:
        obs.close()
    ratios = [f.run_phase / s.wall_run for f, s in zip(fleets, sims, strict=True)]
    ratios_all = [f.after_alive / s.wall_run for f, s in zip(fleets, sims, strict=True)]
    ratio = med(ratios)
    start = med([f.launcher_alive for f in fleets])
    print(f"median: run phase {med([f.run_phase for f in fleets]):.3f} s, simulate "
          f"{med([s.wall_run for s in sims]):.3f} s (whole process "
          f"{med([s.wall_total for s in sims]):.2f} s), ratio {ratio:.2f} "
          f"({'meets' if ratio <= TARGET_RATIO else 'MISSES'} <= {TARGET_RATIO}); "
          f"alive->exit / simulate {med(ratios_all):.2f}")
    print(f"median start-up (launcher: shim start -> all alive) {start:.2f} s "
          f"({'meets' if start <= TARGET_STARTUP_S else 'MISSES'} <= {TARGET_STARTUP_S:g} s); "
          f"spawn of cpf run -> all alive {med([f.t_alive for f in fleets]):.2f} s; "
          f"whole cpf run {med([f.wall_total for f in fleets]):.2f} s")
    for step in fleets[0].steps:
        print(f"  start-up step {step}: median {med([f.steps[step] for f in fleets]):.2f} s")
    print(f"  pre-launch (cpf command start-up, prepare_run, supervisord): median "
          f"{med([f.t_alive - f.launcher_alive for f in fleets]):.2f} s")
    cpu = {r: med([f.cpu_by_role[r] for f in fleets]) for r in ROLES}
    cpu_run = {r: med([f.cpu_by_role[r] - f.cpu_by_role_at_alive[r] for f in fleets])
               for r in ROLES}
    print(f"  CPU s by role, whole run (sampled): {fmt_roles(cpu)}; total (wait4) "
          f"{med([f.cpu_total for f in fleets]):.2f} s vs simulate process "
          f"{med([s.cpu_total for s in sims]):.2f} s")
    print(f"  CPU s by role after all alive (sampled): {fmt_roles(cpu_run)}")
    busy = med([f.cpu_total / f.wall_total for f in fleets])
    print(f"  cores busy during cpf run: the run {busy:.2f}, other processes of the machine "
          f"{med([(f.machine_busy - f.cpu_total) / f.wall_total for f in fleets]):.2f}")
    per_sim = med([1e3 * s.wall_run / s.grants for s in sims])
    print(f"  per grant: simulate {per_sim:.2f} ms; fleet run phase / grants "
          f"{med([1e3 * f.run_phase / f.grants for f in fleets]):.2f} ms, split (median over "
          f"grants) by receive times into: vehicles busy (first sample -> last chi) | shim "
          f"collects acks + routes (-> last net event) | shim drains + sends the next grant + "
          f"a vehicle integrates to its first sample:")
    tl_rows = [("logger stamps, median of the repeats",
                Timeline(tls[0].grants, med([t.busy_ms for t in tls]),
                         med([t.route_ms for t in tls]), med([t.restart_ms for t in tls])))]
    tl_rows.append(("logger stamps, observed run", grant_timeline(mcap_records(fo.out))))
    if obs.error is None:
        tl_rows.append(("observer stamps, observed run", grant_timeline(obs.records())))
    else:
        print(f"  observer could not connect: {obs.error}")
    for label, tl in tl_rows:
        print(f"    {label:38s} {tl.busy_ms:6.2f} | {tl.route_ms:5.2f} | {tl.restart_ms:6.2f} ms"
              f"  (sum {tl.per_grant_ms:.2f} ms)")
    print(f"    (observed run: run phase {fo.run_phase:.3f} s = "
          f"{1e3 * fo.run_phase / fo.grants:.2f} ms per grant)")


# --------------------------------------------------------------------------- benchmark 2
def print_series(f: FleetRun, every: float) -> None:
    """The sampled cumulative CPU seconds per role, one line per ``every`` wall seconds."""
    print(f"  CPU series of {f.label} (wall s since spawn: cumulative CPU s per role; alive at "
          f"{f.t_alive:.1f} s, run phase until {f.t_alive + f.run_phase:.1f} s)")
    nxt = 0.0
    for t, c in f.cpu_series:
        if t >= nxt:
            print(f"    {t:6.1f}: {fmt_roles(c)}")
            nxt = t + every


def bench_scale(work: Path, sizes: Sequence[int], series: float | None,
                json_out: dict[str, Any] | None = None, hosts: Path | None = None) -> list[int]:
    """Benchmark 2; returns the sizes whose run failed (each is reported, the others go on).
    ``hosts``: each n also across the hosts of this lab file, right after its single-host
    run (row ``lab``).  ``json_out``: filled with the figures of every run."""
    print(f"== 2. scale: line_fleet_toml(n), ring, h = 10 s, 300 s simulated, lockstep, "
          f"once per n ({os.cpu_count()} cores)")
    print(f"{'n':>4s} {'where':>6s} {'total':>7s} {'spawn->alive':>12s} {'launcher':>8s} "
          f"{'shim/logger/veh':>16s} {'run phase':>9s} {'after run':>9s} {'peak RSS':>9s} "
          f"{'programs':>9s} {'PSS':>8s} {'procs':>5s} {'sim run':>8s} {'sim CPU':>7s} "
          f"{'phase/sim':>9s}")
    results: list[tuple[int, FleetRun, SimRun]] = []
    failed: list[int] = []
    wheres: list[tuple[str, Path | None]] = [("1 host", None)]
    if hosts is not None:
        wheres.append(("lab", hosts))
    for n, (where, lab) in itertools.product(sizes, wheres):
        scn = work / f"line{n}.toml"
        scn.write_text(line_fleet_toml(n, duration=300.0, fleet=f"line{n}"))
        tag = "" if lab is None else "-lab"
        try:
            f = run_fleet(scn, work / f"line{n}-fleet{tag}", work / f"line{n}-fleet{tag}.mcap",
                          label=f"line {n} ({where})", allow_failure=True, hosts=lab)
        except BenchError as exc:
            print(f"{n:4d} {where:>6s} FAILED: {exc.brief}", flush=True)
            failed.append(n)
            continue
        s = run_simulate(scn, work / f"line{n}-sim.mcap")
        results.append((n, f, s))
        if series is not None:
            print_series(f, series)
        st = "/".join(f"{v:.1f}" for v in f.steps.values()) or "-"
        after = f.after_alive - f.run_phase
        print(f"{n:4d} {where:>6s} {f.wall_total:7.2f} {f.t_alive:12.2f} {f.launcher_alive:8.2f} "
              f"{st:>16s} {f.run_phase:9.2f} {after:9.2f} {f.peak_rss_mb:7.0f}MB "
              f"{f.peak_rss_programs_mb:7.0f}MB {f.peak_pss_mb:6.0f}MB {f.peak_procs:5d} "
              f"{s.wall_run:8.2f} "
              f"{s.cpu_total:7.2f} {f.run_phase / s.wall_run:9.2f}")
        if f.rc != 0:
            print(f"     ^ FAILED (figures measured anyway): {f.failure}", flush=True)
            failed.append(n)
    for n, f, _sim in results:
        alive = f.cpu_by_role_at_alive
        per_veh_start = alive["vehicle"] / n
        run_end = f.cpu_by_role_at_run_end
        run_cpu = {r: run_end[r] - alive[r] for r in ROLES}
        end_cpu = {r: f.cpu_by_role[r] - run_end[r] for r in ROLES}
        n_label = f"{n} ({f.label.split('(')[-1].rstrip(')')})"
        print(f"  n = {n_label}: CPU s until all alive: {fmt_roles(alive)} "
              f"({per_veh_start:.2f} s per vehicle)")
        print(f"  n = {n_label}: CPU s in the run phase: {fmt_roles(run_cpu)}")
        print(f"  n = {n_label}: CPU s after the run phase: {fmt_roles(end_cpu)}; total (wait4) "
              f"{f.cpu_total:.1f} s over {f.wall_total:.1f} s wall = "
              f"{f.cpu_total / f.wall_total:.2f} cores busy (whole machine: "
              f"{f.machine_busy / f.wall_total:.2f}, i.e. "
              f"{(f.machine_busy - f.cpu_total) / f.wall_total:.2f} by other processes); shim "
              f"{1e3 * run_cpu['shim'] / f.grants:.1f} ms CPU per grant ({f.grants} grants, "
              f"{1e3 * f.run_phase / f.grants:.0f} ms wall per grant)")
    big = [(n, f, sim) for n, f, sim in results if n == 100]
    for _, f, sim in big:
        def verdict(value: float, target: float) -> str:
            return ("meets" if value <= target else "MISSES") + f" <= {target:g}"

        failed_run = f"the run FAILED (rc {f.rc}); " if f.rc != 0 else ""
        where = f.label.split("(")[-1].rstrip(")")
        whole = f.wall_total / sim.wall_total
        print(f"100 vehicles ({where}): {failed_run}{f.wall_total:.1f} s wall including "
              f"start-up: {verdict(f.wall_total, TARGET_100_WALL_S)} s "
              f"(ratio {f.wall_total / TARGET_100_WALL_S:.2f}); against `cpf simulate` "
              f"({sim.wall_total:.1f} s whole): {whole:.2f}, "
              f"{verdict(whole, TARGET_100_SIM_RATIO)}; all alive {f.launcher_alive:.1f} s "
              f"after the shim's start: {verdict(f.launcher_alive, TARGET_100_ALIVE_S)} s; "
              f"peak PSS {f.peak_pss_mb:.0f} MB: {verdict(f.peak_pss_mb, TARGET_100_PSS_MB)} MB")
    if json_out is not None:
        json_out["scale"] = [
            {"n": n, "where": f.label.split("(")[-1].rstrip(")"), "rc": f.rc,
             "total_s": f.wall_total, "spawn_to_alive_s": f.t_alive,
             "shim_start_to_alive_s": f.launcher_alive, "run_phase_s": f.run_phase,
             "peak_rss_mb": f.peak_rss_mb, "peak_pss_mb": f.peak_pss_mb,
             "cpu_s_by_role": dict(f.cpu_by_role), "grants": f.grants,
             "simulate_total_s": sim.wall_total, "simulate_run_s": sim.wall_run,
             "ratio_whole": f.wall_total / sim.wall_total}
            for n, f, sim in results]
    return failed


@contextlib.contextmanager
def workdir(keep: Path | None) -> Iterator[Path]:
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        yield keep.resolve()
        return
    d = Path(tempfile.mkdtemp(prefix="cpf-bench-fleet-"))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="repeats of benchmark 1 (default 3)")
    ap.add_argument("--sizes", default="10,30,100", help="fleet sizes of benchmark 2")
    ap.add_argument("--skip-compare", action="store_true", help="skip benchmark 1")
    ap.add_argument("--skip-scale", action="store_true", help="skip benchmark 2")
    ap.add_argument("--series", type=float, default=None, metavar="S",
                    help="print each scale run's CPU per role every S wall seconds")
    ap.add_argument("--keep", type=Path, default=None, help="keep the runs under this directory")
    ap.add_argument("--json", type=Path, default=None, metavar="FILE",
                    help="also write the scale figures as JSON to FILE")
    ap.add_argument("--hosts", type=Path, default=None, metavar="LAB.toml",
                    help="benchmark 2 also across the hosts of this lab (as root), e.g. "
                         "deploy/lab/four-hosts.toml")
    args = ap.parse_args(argv)
    sizes = [int(x) for x in args.sizes.split(",") if x.strip()]
    print(f"bench_fleet: {time.strftime('%Y-%m-%d %H:%M')}, {os.cpu_count()} cores, "
          f"python {sys.version.split()[0]}, load average {os.getloadavg()[0]:.2f}")
    t0 = time.perf_counter()
    failed: list[int] = []
    with workdir(args.keep) as work:
        if not args.skip_compare:
            bench_compare(work, args.repeats)
        if not args.skip_scale:
            out: dict[str, Any] = {}
            failed = bench_scale(work, sizes, args.series, out,
                                 None if args.hosts is None else args.hosts.resolve())
            if args.json is not None:
                args.json.write_text(json.dumps(out, indent=2))
    print(f"bench_fleet: done in {time.perf_counter() - t0:.0f} s")
    if failed:
        print(f"bench_fleet: the runs of {', '.join(map(str, failed))} vehicles failed",
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BenchError as exc:
        print(f"bench_fleet: error: {exc}", file=sys.stderr)
        sys.exit(1)
