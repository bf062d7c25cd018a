"""The vehicle process: one OS process per vehicle, a Zenoh adapter around ``AgentCore``.

``python -m cpf.agents.process --run-dir DIR --vehicle I``

The process builds the very same :class:`cpf.agent.AgentCore` as ``cpf simulate``
from the run's scenario and gains, connects to the shim's router as Zenoh user
``vehicle-I`` and from then on talks only through it:

* publishes telemetry on ``cpf/F/vehicle/I/state`` and each transmission of chi_I on
  ``cpf/F/vehicle/I/chi`` (reliable, congestion control BLOCK: nothing is dropped);
* learns its neighbours' chi_j only from its inbox ``cpf/F/vehicle/I/inbox``.

Time modes (one code path, two clocks):

* lockstep: the inbox is a queryable; each query is a grant "advance to T" carrying the
  deliveries due up to T.  The agent applies them, integrates, publishes its outputs
  and replies with an acknowledgement listing its transmissions and its next send
  instant.  A grant marked ``final`` ends the run.
* realtime: the inbox is a subscription; after the shim's ``start`` message the agent
  integrates up to t0 + (wall - wall0) * speed, waking at its own event instants or
  when a delivery arrives (applied at its delivery time, or now if that has passed).

Every inbox message is validated; bad ones are counted and reported on stderr,
never fatal.
"""

from __future__ import annotations

import math
import os
import pickle
import queue
import signal
import struct
import sys
import threading
import time
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

from cpf.agent import (
    LATE_FRACTION,
    TIME_TOL,
    AgentCore,
    Delivery,
    Telemetry,
    TopologySwitch,
    Transmission,
)
from cpf.agents.direct import DirectIn
from cpf.errors import CpfError, MessageError
from cpf.lockstep import ack_of, apply_grant
from cpf.messages import (
    HEARTBEAT_PERIOD_S,
    LIMITS,
    End,
    Heartbeat,
    InboxBatch,
    Keys,
    Reason,
    Role,
    Start,
    decode_grant,
    decode_inbox,
    dumps,
    encode_ack,
    encode_chi_unstamped,
    encode_heartbeat,
    encode_ready,
    encode_telemetry,
    stamp_chi,
    user_name,
)
from cpf.network.ingress import DIRECT_BURST, DIRECT_RATE_FACTOR, RateBudget, direct_bounds
from cpf.rundir import (
    ROUTER_WAIT_S,
    Mode,
    RunInfo,
    VehicleSetup,
    exit_process,
    load_run_fleet,
    load_vehicle_setup,
    read_secret,
    run_profiled,
)

#: Realtime: how far (a fraction of h) a vehicle's state may lag the simulated clock
#: between its output instants, so deliveries that arrive within that lag of their
#: instant are applied at it (see run_realtime); below LATE_FRACTION, what counts late.
LAG_FRACTION = 0.5 * LATE_FRACTION
#: Wall seconds a vehicle may take to end after SIGTERM before it ends at once.
STOP_GRACE_S = 1.5
#: How often a blocked main loop wakes to check for SIGTERM, s (wall).
POLL_S = 0.1
#: A realtime vehicle integrates ahead to this fraction of a step dt before its next
#: instant (the grid point one step before it; see run_realtime).
PRE_STEP_FRACTION = 1.0 - 1e-6
#: Exit status of a vehicle whose shim disappeared mid-run.
EXIT_SHIM_LOST = 3
#: Exit status when the run's router cannot be reached.
EXIT_NO_ROUTER = 1
#: Exit status of a vehicle that finished but never heard the shim's End.
EXIT_NO_END = 5
#: Exit status of a vehicle restarted more than MAX_RESTARTS times (a crash loop):
#: supervisord does not restart it again (deploy/programs.py: EXIT_GAVE_UP).
EXIT_GAVE_UP = 6
#: Restarts from a checkpoint a vehicle accepts in one run.
MAX_RESTARTS = 3
#: Wall seconds a finished vehicle waits for the shim's End before it leaves anyway.
END_WAIT_S = 30.0


class StopRequested(Exception):
    """SIGTERM/SIGINT arrived: leave the loop and close the session."""


class ShimLost(Exception):
    """The shim's liveliness token disappeared: no router, no run."""


@dataclass
class Counters:
    rejected: dict[str, int] = field(default_factory=dict)
    grants: int = 0
    deliveries: int = 0
    published: int = 0

    def reject(self, reason: str, detail: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        n = self.rejected[reason]
        if n <= 20 or n % 1000 == 0:
            print(f"agent: rejected inbox message ({reason}, {n} so far): {detail}",
                  file=sys.stderr, flush=True)


def load_setup(run: RunInfo, vehicle: int) -> VehicleSetup:
    """Vehicle ``vehicle``'s setup: the launcher's setup file or, when there is none (a
    vehicle started by hand), one built from the run's scenario and shared gains (which
    imports the scenario loader and numpy)."""
    setup = load_vehicle_setup(run, vehicle)
    if setup is not None:
        return setup
    fleet = load_run_fleet(run)
    if vehicle not in fleet.configs:
        raise CpfError(f"vehicle {vehicle} is not in scenario {run.scenario_path}")
    cfg = fleet.configs[vehicle]
    direct = None
    if run.mode is Mode.REALTIME and run.direct:  # as the launcher's setup would say
        direct = direct_bounds(
            fleet, run.speed, [vehicle], t_end=math.inf if run.forever else None).get(vehicle)
    return VehicleSetup(config=cfg, t_end=cfg.t0 + fleet.scenario.time.duration,
                        direct=direct)


def load_core(run: RunInfo, vehicle: int) -> AgentCore:
    """The agent core of ``vehicle`` at the start of the run."""
    return AgentCore(load_setup(run, vehicle).config)


@dataclass
class Resume:
    """What a restarted vehicle resumes from: its core after the last acknowledged
    grant ``n`` and that grant's acknowledgement (re-sent if the shim asks again)."""

    n: int
    core: AgentCore
    ack: bytes


class Checkpoint:
    """The vehicle's checkpoint: written after each grant it applied and before it
    acknowledges it, in its own private directory of the run, and read back only by the
    same vehicle after a restart.

    Two slots, ``checkpoint-0`` and ``checkpoint-1``, are written in turn, in place
    (no rename, no truncation to zero: on ext4 both force the data out, 0.5-6 ms per
    grant against 0.03 ms; BENCHMARKS.md, issue 10).  A slot is a header (magic,
    sequence number, length, CRC-32 of the payload) and the pickled state; the loader
    takes the valid slot with the highest sequence number, so a kill in the middle of a
    write leaves the previous checkpoint in the other slot.

    A kill between the outputs and the checkpoint makes the restarted vehicle apply
    the grant again from the previous checkpoint and publish the same outputs again
    (bit-identical: the integration is deterministic); receivers drop such exact
    duplicates.  A kill between the checkpoint and the ack makes the shim ask again
    and the vehicle answer the stored ack.  (Crash consistency, not power loss: no
    fsync.)
    """

    VERSION = 1
    MAGIC = b"CPFK"
    #: magic, sequence number, payload length, CRC-32 of the payload
    HEADER = struct.Struct("<4sQQI")

    def __init__(self, directory: Path, vid: int) -> None:
        self.path = directory / "checkpoint-0"
        self.slots = (self.path, directory / "checkpoint-1")
        self.vid = vid
        self._fds: dict[int, int] = {}  # slot -> open file, each created when first written
        self._seq = -1  # the last written (or loaded) slot's sequence number
        self.loaded: Path | None = None  # the slot :meth:`load` resumed from

    def save(self, n: int, core: AgentCore, ack: bytes) -> None:
        data = pickle.dumps({"v": self.VERSION, "vid": self.vid, "n": n, "core": core,
                             "ack": ack}, protocol=pickle.HIGHEST_PROTOCOL)
        seq = self._seq + 1
        slot = seq % 2
        fd = self._fds.get(slot)
        if fd is None:
            fd = self._fds[slot] = os.open(self.slots[slot], os.O_RDWR | os.O_CREAT, 0o600)
        blob = memoryview(self.HEADER.pack(self.MAGIC, seq, len(data), zlib.crc32(data))
                          + data)
        done = 0
        while done < len(blob):  # pwrite may write less than asked
            done += os.pwrite(fd, blob[done:], done)
        os.ftruncate(fd, len(blob))
        self._seq = seq  # only a complete write counts: the other slot stays the older one

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds = {}

    def _read(self, slot: Path) -> tuple[int, bytes] | None:
        """(sequence number, payload) of a valid slot; None if absent or damaged."""
        try:
            raw = slot.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise CpfError(f"{slot}: cannot read the checkpoint: {exc.strerror}") from None
        size = self.HEADER.size
        if len(raw) < size:
            return None
        magic, seq, length, crc = self.HEADER.unpack_from(raw)
        data = raw[size:size + length]
        if magic != self.MAGIC or len(data) != length or zlib.crc32(data) != crc:
            return None  # a write that a kill interrupted
        return seq, data

    def load(self) -> Resume | None:
        """The last checkpoint, or None when there is none (a first start)."""
        found = [(r[0], i, r[1]) for i, r in enumerate(map(self._read, self.slots))
                 if r is not None]
        if not found:
            # slot 1 is written only after a complete write of slot 0: without it, no save
            # ever completed (a kill during the first one) and this is a first start
            if self.slots[1].exists() and self.slots[1].stat().st_size > 0:
                raise CpfError(f"{self.path.parent}: no valid checkpoint slot (both damaged)")
            return None
        seq, i, raw = max(found)
        self.loaded = self.slots[i]
        try:
            obj = pickle.loads(raw)  # written by this vehicle, in its private directory
        except (pickle.UnpicklingError, EOFError, AttributeError, ValueError) as exc:
            raise CpfError(f"{self.path}: damaged checkpoint: {exc}") from None
        if (not isinstance(obj, dict) or obj.get("v") != self.VERSION
                or obj.get("vid") != self.vid or not isinstance(obj.get("core"), AgentCore)):
            raise CpfError(f"{self.path}: not a checkpoint of vehicle {self.vid}")
        self._seq = seq  # the next save goes to the other slot
        return Resume(n=int(obj["n"]), core=obj["core"], ack=bytes(obj["ack"]))

    def count_restart(self) -> int:
        """Count one more restart of this vehicle in this run; the count so far."""
        counter = self.path.with_name("restarts")
        try:
            n = int(counter.read_text() or "0") + 1
        except FileNotFoundError:
            n = 1
        except (OSError, ValueError) as exc:
            raise CpfError(f"{counter}: cannot read the restart count: {exc}") from None
        tmp = counter.with_suffix(".tmp")
        tmp.write_text(str(n))
        os.replace(tmp, counter)
        return n


def state_dir(run: RunInfo, vid: int) -> Path:
    """The vehicle's private directory of the run (the launcher creates it, owned by the
    vehicle's user; created here too when the process is started by hand)."""
    d = run.state_dir(vid)
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    return d


#: Timer slack of a realtime vehicle's main thread, ns (Linux default 50 us): the wait
#: for a transmission instant ends up to the slack late.  Measured on the 2-core VM, the
#: lateness of a timed wait, median: 132 us with the default, 62 us with 1 us.
TIMER_SLACK_NS = 1_000
_PR_SET_TIMERSLACK = 29


def cut_timer_slack() -> int | None:
    """Set the calling thread's timer slack to TIMER_SLACK_NS (Linux; no privilege
    needed); the slack set, None where it could not be."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)  # the process's own symbols: libc's prctl
    if libc.prctl(_PR_SET_TIMERSLACK, TIMER_SLACK_NS, 0, 0, 0) != 0:
        return None
    return TIMER_SLACK_NS


class Outputs:
    """Publishes telemetry and transmissions of one vehicle."""

    def __init__(self, session: Any, keys: Keys, vid: int, counters: Counters,
                 wall_stamp: bool) -> None:
        import zenoh

        kw = {
            "congestion_control": zenoh.CongestionControl.BLOCK,
            "reliability": zenoh.Reliability.RELIABLE,
        }
        self._state = session.declare_publisher(keys.state(vid), **kw)
        self._chi = session.declare_publisher(keys.chi(vid), **kw)
        self._counters = counters
        self._wall = wall_stamp
        #: a rejoining vehicle publishes nothing up to these (its predecessor did)
        self.skip_chi = -1
        self.skip_state = -1
        self.skipped = 0

    def prepare(self, outs: list[Telemetry | Transmission]) -> list[Prepared]:
        """Outputs in the order they go out, each encoded (a transmission without the wall
        stamp of its put, which :meth:`send` adds: at the instant only the stamp and the
        put remain); at one instant the transmission goes before the telemetry (it is
        what the other vehicles wait for).  What a rejoining vehicle's predecessor
        already published is left out."""
        ready: list[Prepared] = []
        for out in sorted(outs, key=lambda o: (o.t, isinstance(o, Telemetry))):
            if isinstance(out, Telemetry):
                if out.seq <= self.skip_state:
                    self.skipped += 1
                    continue
                ready.append((out, encode_telemetry(out)))
            else:
                if out.seq <= self.skip_chi:
                    self.skipped += 1
                    continue
                ready.append((out, encode_chi_unstamped(out)))
        return ready

    def send(self, ready: list[Prepared]) -> list[Transmission]:
        """Put prepared outputs; the transmissions among them."""
        txs: list[Transmission] = []
        for out, data in ready:
            if isinstance(out, Telemetry):
                self._state.put(data)
            else:
                self._chi.put(stamp_chi(data, time.time_ns()) if self._wall else data)
                txs.append(out)
            self._counters.published += 1
        return txs

    def publish(self, outs: list[Telemetry | Transmission]) -> list[Transmission]:
        """Publish outputs now (:meth:`prepare`, then :meth:`send`)."""
        return self.send(self.prepare(outs))


#: An output ready to go: telemetry with its payload, or a transmission with its payload
#: before the wall stamp (:func:`~cpf.messages.encode_chi_unstamped`).
Prepared = tuple[Telemetry | Transmission, bytes]


class Inbox:
    """Zenoh callbacks only enqueue here (never block); the main thread takes."""

    SHIM_LOST = object()

    def __init__(self) -> None:
        self.q: queue.SimpleQueue[Any] = queue.SimpleQueue()

    def take(self, stop: threading.Event, timeout: float) -> Any:
        """The next item, or None after ``timeout`` s; raises on stop or shim loss."""
        if stop.is_set():
            raise StopRequested()
        try:
            item = self.q.get(timeout=max(0.0, timeout))
        except queue.Empty:
            return None
        if item is Inbox.SHIM_LOST:
            raise ShimLost()
        return item


def on_inbox_sample(inbox: Inbox) -> Callable[[Any], None]:
    """The inbox subscriber's callback: the payload (its size only, when over the limit)."""
    def on_inbox(sample: Any) -> None:
        size = len(sample.payload)
        inbox.q.put(sample.payload.to_bytes() if size <= LIMITS.inbox else size)

    return on_inbox


def watch_shim(session: Any, keys: Keys, inbox: Inbox) -> Any:
    """A liveliness subscriber that tells ``inbox`` when the shim's token goes away."""
    import zenoh

    def on_sample(sample: Any) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:
            inbox.q.put(Inbox.SHIM_LOST)

    return session.liveliness().declare_subscriber(keys.alive(Role.SHIM, 0), on_sample,
                                                   history=True)


def await_end(inbox: Inbox, stop: threading.Event, counters: Counters) -> int:
    """After the vehicle's last output: wait until the shim confirms it received it all
    (its :class:`End`), so closing the session loses nothing still queued.  0 once
    confirmed, EXIT_NO_END after END_WAIT_S."""
    deadline = time.monotonic() + END_WAIT_S
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            print(f"agent: error: no End from the shim within {END_WAIT_S:g} s of the end of "
                  "the run", file=sys.stderr, flush=True)
            return EXIT_NO_END
        item = inbox.take(stop, min(POLL_S, left))
        if item is None:
            continue
        if not isinstance(item, bytes):  # a late query (lockstep): nothing to grant
            item.reply_err(dumps({"v": 1, "error": "the run has ended"}))
            continue
        try:
            if isinstance(decode_inbox(item), End):
                return 0
        except MessageError as exc:
            counters.reject(exc.reason, str(exc))


def run_lockstep(core: AgentCore, session: Any, run: RunInfo, stop: threading.Event,
                 counters: Counters, ckpt: Checkpoint, resume: Resume | None = None) -> int:
    """Answer grants until the final one.  With ``resume`` (a restart), the core and the
    last grant come from the checkpoint: that grant asked again is answered with its
    stored acknowledgement, the next one is applied as usual."""
    vid = core.vehicle_id
    keys = Keys(run.fleet)
    outputs = Outputs(session, keys, vid, counters, wall_stamp=False)
    inbox = Inbox()
    qable = session.declare_queryable(keys.inbox(vid), inbox.q.put)
    sub = session.declare_subscriber(keys.inbox(vid), on_inbox_sample(inbox))
    shim = watch_shim(session, keys, inbox)
    token = session.liveliness().declare_token(keys.alive(Role.VEHICLE, vid))
    last_n, last_ack = (-1, b"") if resume is None else (resume.n, resume.ack)
    try:
        while True:
            query = inbox.take(stop, POLL_S)
            if query is None:
                continue
            if isinstance(query, bytes | int):  # a put on the inbox: only End, at the end
                counters.reject(Reason.SEQUENCE.value, "an inbox message before the final grant")
                continue
            try:
                payload = query.payload
                grant = decode_grant(payload.to_bytes() if payload is not None else b"")
                if grant.n == last_n and last_ack:
                    # asked again (we were restarted after acknowledging it): same answer
                    query.reply(query.key_expr, last_ack)
                    if grant.final:
                        return await_end(inbox, stop, counters)
                    continue
                if grant.n <= last_n:
                    raise MessageError(Reason.SEQUENCE.value,
                                       f"grant {grant.n} not above previous {last_n}")
                outs = apply_grant(core, grant)  # all or nothing
            except (MessageError, CpfError) as exc:
                counters.reject(getattr(exc, "reason", "invalid"), str(exc))
                query.reply_err(dumps({"v": 1, "error": str(exc)[:400]}))
                continue
            counters.grants += 1
            counters.deliveries += len(grant.deliveries)
            txs = outputs.publish(outs)
            last_n, last_ack = grant.n, encode_ack(ack_of(core, grant.n, txs))
            ckpt.save(last_n, core, last_ack)
            query.reply(query.key_expr, last_ack)
            del query
            if grant.final:
                return await_end(inbox, stop, counters)
    finally:
        token.undeclare()
        shim.undeclare()
        sub.undeclare()
        qable.undeclare()


#: What a direct edge's subscriber hands the main thread: (key, payload or its size when
#: over the limit, wall time of arrival s).
DirectItem = tuple[str, bytes | int, float]


def on_direct_sample(pending: deque[DirectItem], key: str,
                     budget: RateBudget) -> Callable[[Any], None]:
    """The callback of a direct edge's subscriber (``key``: the sender's chi key): appends
    to ``pending`` without waking the main thread (it takes them before it next advances
    the state, as of their arrival: see run_realtime); nothing beyond ``budget``."""
    def on_chi(sample: Any) -> None:
        if budget.dropped:  # cut once: nothing more (the receiver gives the edge up)
            budget.dropped += 1
            return
        if not budget.take():
            return
        size = len(sample.payload)
        pending.append((key, sample.payload.to_bytes() if size <= LIMITS.chi else size,
                        time.time()))

    return on_chi


def run_realtime(core: AgentCore, session: Any, run: RunInfo, stop: threading.Event,
                 counters: Counters, t_end: float | None, ckpt: Checkpoint,
                 resumed: bool = False, direct: DirectIn | None = None) -> int:
    """Integrate against the wall clock from the shim's ``start`` until t_end.

    ``direct``: the checks of this vehicle's direct edges; it then subscribes to the chi
    of their senders itself (docs/protocol.md, "Direct edges").

    A checkpoint is written after every transmission.  A vehicle restarted from one
    (``resumed``) waits for the shim's ``start`` of its rejoin, which also says what the
    shim already has from it; it integrates from its checkpoint to now and publishes
    only what comes after that; its predictors are reset by the next deliveries.
    """
    vid = core.vehicle_id
    keys = Keys(run.fleet)
    outputs = Outputs(session, keys, vid, counters, wall_stamp=True)
    inbox = Inbox()
    sub = session.declare_subscriber(keys.inbox(vid), on_inbox_sample(inbox))
    heard = () if direct is None else direct.sources
    # a flood on a direct edge is cut before it is copied (the shim, which sees the same
    # stream, takes the sender's edges back at a tenth of this: see Shim.on_sample)
    budgets = {j: RateBudget(DIRECT_RATE_FACTOR * run.speed / core.config.h, DIRECT_BURST)
               for j in heard}
    pending: deque[DirectItem] = deque()
    subs = [session.declare_subscriber(keys.chi(j),
                                       on_direct_sample(pending, keys.chi(j), budgets[j]))
            for j in heard]
    # The shim probes the inbox before it starts the run (or hands a restarted vehicle
    # the clock) and sends nothing to it until this answers: declared after the
    # subscribers, so once the shim's router knows this, it knows the subscriptions
    # (declarations travel in order).  The answer lists the direct edges subscribed to.
    # The query's payload is not read.
    ready = encode_ready(heard)
    probe = session.declare_queryable(
        keys.inbox(vid), lambda query: query.reply(query.key_expr, ready))
    shim = watch_shim(session, keys, inbox)
    token = session.liveliness().declare_token(keys.alive(Role.VEHICLE, vid))
    t0 = core.t
    speed = run.speed
    wall0: float | None = None

    def target() -> float:
        """Now on the simulated clock, never past the end of the run (s)."""
        assert wall0 is not None
        now_sim = t0 + (time.time() - wall0) * speed
        return now_sim if t_end is None else min(now_sim, t_end)

    dt = core.config.dt
    counted_misjudged = 0  # direct chi a late switch showed were applied wrongly
    started_at = math.inf  # wall clock when the start message was taken
    unsaved = False  # a transmission went out since the last checkpoint
    # the outputs of the next instant, computed up to one step dt before it and sent at it;
    # only where a step is short against h: a delivery that arrives in that step is
    # applied at the instant, up to dt late, which must stay below what counts as late
    held: list[Prepared] = []
    held_at = 0.0
    hold_ahead = dt <= LATE_FRACTION * core.config.h

    def send(ready: list[Prepared]) -> None:
        nonlocal unsaved
        if outputs.send(ready):
            unsaved = True

    # Between its output instants the state may lag the wall clock by `lag`: a delivery
    # that arrives shortly after its instant (the shim's and the machine's latency) is
    # then applied at the instant itself, as in lockstep, not when it arrived.  Outputs
    # stay on time: the state reaches each output instant when it comes.
    lag = LAG_FRACTION * core.config.h

    def due(tgt: float) -> float:
        """How far the state must be when the simulated clock reads ``tgt`` (s)."""
        if t_end is not None and tgt >= t_end - TIME_TOL:
            return tgt  # the end: all the way
        out_next = core.next_output_time()
        return max(tgt - lag, out_next) if out_next <= tgt + TIME_TOL else tgt - lag

    def take_direct() -> None:
        """Apply what the direct edges brought, each as of its arrival: only this thread
        advances the state, and it takes these before it does, so this is what handling
        each at once would have done (up to the advance that may run while one arrives,
        at most a step dt, as on the inbox path) -- without waking for every one (ten
        vehicles on a complete graph: nine wakes each per instant).  Each is handled as
        its own pass of the loop would have: outputs held for an instant that had come
        by its arrival go out first, then the state moves to ``due`` of its arrival (a
        vehicle frozen while it held outputs applies what came meanwhile late, and
        counts it)."""
        nonlocal held
        assert direct is not None
        if wall0 is None:  # no clock yet: judged once the start has come (bounded by
            return         # the budgets)
        while pending:
            key, data, arrived = pending.popleft()
            now = max(t0, t0 + (arrived - wall0) * speed)  # as the shim's clock
            if t_end is not None:
                now = min(now, t_end)  # as target()
            if resumed and arrived < started_at:
                # before the rejoin's start: possibly routed while the shim counted this
                # vehicle as down; refused, as an inbox delivery before the start is
                direct.before_start(key, data if isinstance(data, int) else len(data), now)
                continue
            if isinstance(data, int):
                direct.oversize(key, data, now)
                continue
            if held and now >= held_at - TIME_TOL:
                send(held)  # its instant had come when this chi arrived
                held = []
            if not held and (upto := due(now)) >= core.t:
                send(outputs.prepare(core.advance(upto)))
            dl = direct.accept(key, data, now, agent_t=core.t)
            if dl is not None:
                core.queue(dl, at=max(dl.t_deliver, core.t))
                counters.deliveries += 1
        for j, budget in budgets.items():  # cut: its subscriber appends nothing more
            if budget.dropped:
                direct.give_up(j)

    try:
        while True:
            if wall0 is None:
                timeout = POLL_S  # (what the direct edges bring waits for the start)
            else:
                tgt = target()
                if held and tgt >= held_at - TIME_TOL:
                    send(held)  # the instant has come: first (what came is applied after it)
                    held = []
                if pending:
                    take_direct()
                if not held and (upto := due(tgt)) >= core.t:  # (the start comes before t0)
                    send(outputs.prepare(core.advance(upto)))
                if t_end is not None and tgt >= t_end and not held:
                    if unsaved:
                        ckpt.save(-1, core, b"")
                    return await_end(inbox, stop, counters)
                # the next output instant: queued deliveries and switches need no wake
                # of their own, they are applied when the state passes them (see `due`)
                nxt = core.next_output_time()
                if t_end is not None:
                    nxt = min(nxt, t_end)
                # Wake once about one step dt before the next instant and integrate up to
                # there; then compute the instant's outputs at once, ahead of the wall
                # clock, and send them when it comes: at the instant only the puts remain
                # (the transmission leaves on time, and the fleet's CPU is not all wanted
                # at the same wall instant).  A delivery that arrives in that last step
                # is applied at the instant (at most dt late).  The checkpoint of the last
                # transmission is written then too, off the instant (a kill before it
                # only makes the restarted vehicle publish again what receivers drop as
                # replays).
                if held:
                    wake = held_at
                elif tgt < nxt - dt * PRE_STEP_FRACTION - TIME_TOL:
                    # (by the clock: the state itself may lag it, see `due`)
                    wake = nxt - dt * PRE_STEP_FRACTION
                else:
                    if unsaved:  # what was sent, before computing what is not yet
                        ckpt.save(-1, core, b"")
                        unsaved = False
                    if hold_ahead:
                        held, held_at = outputs.prepare(core.advance(nxt)), nxt
                    wake = nxt
                timeout = min(POLL_S, max(0.0, (wake - t0) / speed + wall0 - time.time()))
            raw = inbox.take(stop, timeout)
            if raw is None:
                continue  # (the loop sends what is held, then takes `pending`)
            if pending:  # (before what the inbox brings advances the state)
                take_direct()
            try:
                if isinstance(raw, int):
                    raise MessageError(Reason.SIZE.value, f"{raw} bytes, more than "
                                                          f"{LIMITS.inbox}")
                msg = decode_inbox(raw)
                if isinstance(msg, Start):
                    if wall0 is None:
                        wall0, t0 = msg.wall0, msg.t0
                        started_at = time.time()
                        outputs.skip_chi, outputs.skip_state = msg.chi_seq, msg.state_seq
                        if resumed:
                            print(f"agent: rejoining at t = {target():.3f} s from t = "
                                  f"{core.t:.3f} s; the shim has chi up to seq "
                                  f"{msg.chi_seq}, state up to {msg.state_seq}",
                                  file=sys.stderr, flush=True)
                    continue
                if wall0 is None:
                    raise MessageError(Reason.SEQUENCE.value,
                                       f"{type(msg).__name__} before the start message")
                if not held and (upto := due(target())) >= core.t:
                    send(outputs.prepare(core.advance(upto)))
                for item in msg.items if isinstance(msg, InboxBatch) else (msg,):
                    if isinstance(item, TopologySwitch):
                        core.queue(item, at=max(item.t_effective, core.t))
                        if direct is not None:  # chi judged before it came (a late switch)
                            for dl in direct.switch(item, core.t):
                                core.queue(dl, at=max(dl.t_deliver, core.t))
                                counters.deliveries += 1
                            core.late_deliveries += direct.misjudged - counted_misjudged
                            counted_misjudged = direct.misjudged
                    elif isinstance(item, Delivery):
                        core.queue(item, at=max(item.t_deliver, core.t))
                        counters.deliveries += 1
                    else:
                        raise MessageError(Reason.SEQUENCE.value,
                                           "End before the end of the run")
            except (MessageError, CpfError) as exc:
                counters.reject(getattr(exc, "reason", "invalid"), str(exc))
    finally:
        token.undeclare()
        shim.undeclare()
        probe.undeclare()
        for s in subs:
            s.undeclare()
        sub.undeclare()
        if direct is not None:
            direct.rejects.flush()
            for reason, n in direct.rejects.by_reason.items():
                counters.rejected[f"direct-{reason}"] = n
            flood = {j: b.dropped for j, b in budgets.items() if b.dropped}
            if flood:
                counters.rejected["direct-flood"] = sum(flood.values())
                print(f"agent: direct chi over the rate allowance, not read: {flood} (by "
                      "sender)", file=sys.stderr, flush=True)


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGTERM/SIGINT set ``stop``; the process then ends within STOP_GRACE_S even if
    closing its session hangs (it says so on stderr), inside the launcher's 2 s stop
    window rather than being killed."""
    def handler(signum: int, frame: FrameType | None) -> None:
        if not stop.is_set():
            timer = threading.Timer(STOP_GRACE_S, _stop_overdue)
            timer.daemon = True
            timer.start()
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _stop_overdue() -> None:
    print(f"agent: stopping took more than {STOP_GRACE_S:g} s (closing the Zenoh session); "
          "exiting now", file=sys.stderr, flush=True)
    exit_process(0)


class Heartbeats:
    """A thread that publishes a :class:`Heartbeat` every HEARTBEAT_PERIOD_S of wall time
    while the process runs, so the shim tells a frozen vehicle (no heartbeats) from a
    slow one.  It reads the core's time only (a float, read atomically)."""

    def __init__(self, session: Any, keys: Keys, core: AgentCore) -> None:
        import zenoh

        # DROP: a heartbeat must never block the process (the next comes 0.5 s later and
        # the shim's freeze bound is four periods)
        self._pub = session.declare_publisher(
            keys.heartbeat(core.vehicle_id), congestion_control=zenoh.CongestionControl.DROP,
            express=True)
        self._core = core
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name="heartbeat", daemon=True)

    def _run(self) -> None:
        period_ns = int(HEARTBEAT_PERIOD_S * 1e9)
        seq = -1
        while True:
            wall = time.time_ns()
            # numbered by wall time, so a restarted vehicle goes on where it left off
            seq = max(seq + 1, wall // period_ns)
            self._pub.put(encode_heartbeat(Heartbeat(
                vid=self._core.vehicle_id, seq=seq, t=self._core.t, wall_ns=wall)))
            if self._done.wait(HEARTBEAT_PERIOD_S):  # a period, not a synchronisation
                return

    def __enter__(self) -> Heartbeats:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._done.set()
        self._thread.join(timeout=1.0)
        self._pub.undeclare()


def main(run_dir: Path, vehicle: int, *, log: Callable[[str], None] | None = None) -> int:
    """Run vehicle ``vehicle`` of the run in ``run_dir`` until the run ends."""
    import zenoh

    from cpf.network.zenoh_config import client_config

    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    run = RunInfo.load(run_dir)
    ckpt = Checkpoint(state_dir(run, vehicle), vehicle)
    resume = ckpt.load()
    if resume is not None and ckpt.count_restart() > MAX_RESTARTS:
        say(f"vehicle {vehicle}: error: restarted more than {MAX_RESTARTS} times in this "
            "run; giving up")
        return EXIT_GAVE_UP
    user = user_name(Role.VEHICLE, vehicle)
    # Started with the gain design (before the shim), the vehicle waits for the router;
    # its setup file exists once the router listens.  A restart connects at once or fails.
    cfg = client_config(run.router_port, user=user, password=read_secret(run, user),
                        wait_s=None if run.router_was_up else ROUTER_WAIT_S)
    # SIGTERM while waiting for the router ends the process at once (default action): a
    # Python handler would run only once zenoh.open returned
    try:
        opened = zenoh.open(cfg)
    except zenoh.ZError as exc:
        say(f"vehicle {vehicle}: error: cannot connect to {run.router_endpoint} as {user}: "
            f"{exc}")
        return EXIT_NO_ROUTER
    with opened as session:
        stop = threading.Event()
        install_stop_handlers(stop)
        setup = load_setup(run, vehicle)
        core = AgentCore(setup.config) if resume is None else resume.core
        if resume is not None:
            after = f"grant {resume.n}" if resume.n >= 0 else "its last transmission"
            say(f"vehicle {vehicle}: restarted; resuming after {after} "
                f"(t = {core.t:.3f} s) from {ckpt.loaded}")
        counters = Counters()
        scn_end = setup.t_end
        say(f"vehicle {vehicle}: connected to {run.router_endpoint} as {user} ({run.mode.value})")
        try:
            with Heartbeats(session, Keys(run.fleet), core):
                if run.mode is Mode.LOCKSTEP:
                    rc = run_lockstep(core, session, run, stop, counters, ckpt, resume)
                else:
                    direct = None if setup.direct is None or not run.direct else DirectIn(
                        Keys(run.fleet), vehicle, setup.direct, core.neighbors, say,
                        version=core.topology_version)
                    if (slack := cut_timer_slack()) is not None:
                        say(f"vehicle {vehicle}: timer slack {slack / 1000:g} us")
                    rc = run_realtime(core, session, run, stop, counters,
                                      None if run.forever else scn_end, ckpt,
                                      resumed=resume is not None, direct=direct)
                    if direct is not None:
                        say(f"vehicle {vehicle}: direct edges from {list(direct.sources)}: "
                            f"{direct.accepted} accepted, {direct.rejects.total} refused, "
                            f"{direct.not_neighbour} from non-neighbours (not applied), "
                            f"{direct.misjudged} judged under an old topology")
        except StopRequested:
            say(f"vehicle {vehicle}: stop requested at t = {core.t:.3f} s")
            rc = 0
        except ShimLost:
            say(f"vehicle {vehicle}: error: the shim left at t = {core.t:.3f} s; stopping")
            rc = EXIT_SHIM_LOST
    say(
        f"vehicle {vehicle}: done at t = {core.t:.3f} s; grants {counters.grants}, "
        f"deliveries {counters.deliveries}, published {counters.published}, "
        f"rejected {sum(counters.rejected.values())} {counters.rejected or ''}, "
        f"deliveries ignored: {core.non_neighbour_deliveries} from non-neighbours, "
        f"{core.stale_deliveries} stale or duplicate, {core.causality_rejects} past their "
        f"instant; {core.late_deliveries} applied after their delivery instant"
    )
    return rc


def parse_args(argv: list[str]) -> tuple[Path, int]:
    """(run directory, vehicle id) of the command line.

    The form supervisord uses, ``--run-dir DIR --vehicle N``, is read directly
    (argparse and gettext cost a vehicle 10 ms at start, 1 CPU-s for 100 vehicles);
    anything else (``--help``, an error, another order) goes through argparse."""
    if (len(argv) == 4 and argv[0] == "--run-dir" and argv[2] == "--vehicle"
            and argv[3].isascii() and argv[3].isdigit() and argv[1]
            and not argv[1].startswith("-")):
        return Path(argv[1]), int(argv[3])
    import argparse

    p = argparse.ArgumentParser(
        prog="python -m cpf.agents.process",
        description="One vehicle of a fleet run (started by 'cpf run'/'cpf up').",
    )
    p.add_argument("--run-dir", required=True, type=Path, help="the run directory")
    p.add_argument("--vehicle", required=True, type=int, help="vehicle id")
    args = p.parse_args(argv)
    return args.run_dir, args.vehicle


def _cli(argv: list[str] | None = None) -> int:
    run_dir, vehicle = parse_args(sys.argv[1:] if argv is None else argv)
    import zenoh

    try:
        return main(run_dir, vehicle)
    except CpfError as exc:
        print(f"agent {vehicle}: error: {exc}", file=sys.stderr)
        return 2
    except zenoh.ZError as exc:
        print(f"agent {vehicle}: error: Zenoh: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    exit_process(run_profiled(_cli, "vehicle"))
