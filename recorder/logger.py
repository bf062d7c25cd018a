"""The logger process: one MCAP file per fleet run.

``python -m cpf.recorder.logger --run-dir DIR``

Connects to the shim's router as Zenoh user ``logger``, subscribes to the whole
fleet key space ``cpf/F/**`` and writes every valid message to the run's MCAP
file with :class:`cpf.trace.TraceWriter` (one channel per key, JSON schema
encoding, zstd chunks, flushed at least every second of wall time):

* ``log_time`` = the message's simulated time ``t`` (s -> ns); a message without a
  valid ``t`` is stamped with the last valid ``t`` seen (0 before any);
* ``publish_time`` = the wall-clock receive time (ns since the epoch).

Every message is validated (:func:`validate`): its key is parsed by
:class:`cpf.messages.Keys` and its payload goes through the decoder of that key's
message kind (the one strict decoder of :mod:`cpf.messages`: size limit, schema 1,
finite numbers, bounded integers and depth, typed fields, for ``vehicle/<i>/...``
keys an ``id`` equal to ``i``), then per-key increasing sequence numbers (``seq`` of
state/chi/net-event, ``version`` of the
topology).  A rejected message is not written to its data channel; it is counted
by reason and recorded on the topic ``cpf/F/logger/reject`` (key, reason, detail,
the start of the payload), so nothing is dropped silently.

Readiness: the token ``cpf/F/alive/logger/0`` is declared only after the
subscriber.  End of run (see ``docs/design.md``): on ``cpf/F/net/status`` with
``state == "ended"`` and ``expected`` ``{key: last_seq}`` the logger waits
(at most :data:`END_WAIT_S` wall seconds) until every expected key has reached its
last sequence number, reports what is missing, finishes the MCAP (metadata
``cpf.run``, ``cpf.sequence``, ``cpf.logger``, attachment ``scenario.toml``),
then releases its token and exits 0.  SIGTERM/SIGINT finish the MCAP the same
way.

The validation and accounting live in :class:`LogSink` and :func:`pump`, which
need no Zenoh (the unit tests feed them bytes).
"""

from __future__ import annotations

import argparse
import enum
import json
import math
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

from cpf.errors import CpfError, MessageError
from cpf.fleet import Fleet
from cpf.messages import (
    KeyKind,
    Keys,
    LoggerDone,
    Reason,
    RejectRecord,
    ReplayFilter,
    Role,
    RunState,
    SequenceTracker,
    decode_chi,
    decode_heartbeat,
    decode_inbox,
    decode_logger_done,
    decode_net_event,
    decode_reject,
    decode_status,
    decode_telemetry_obj,
    decode_topology,
    encode_logger_done,
    encode_reject,
    is_net_event_batch,
    net_event_of,
    split_net_event_items,
    user_name,
)
from cpf.network.ingress import SEQ_WINDOW, Bounds, Ingress, RejectLog
from cpf.rundir import (
    ROUTER_WAIT_S,
    RunInfo,
    exit_process,
    load_run_fleet,
    read_processes,
    read_secret,
    run_profiled,
)
from cpf.trace import METADATA_RUN, TraceWriter, seconds_to_ns

#: Wall seconds to wait, after the shim's "ended", for the expected sequence numbers.
END_WAIT_S = 10.0
#: Wall seconds the main loop blocks on the queue before checking flags and flushing.
POLL_S = 0.25
#: Wall seconds between flushes of the open MCAP chunk.
FLUSH_S = 1.0
#: Bytes of a rejected payload kept in its reject record.
REJECT_PAYLOAD_BYTES = 512
#: Rejections reported on stderr one by one (the rest are only counted).
REJECT_REPORT_LINES = 20

_MCAP_TIME_LIMIT_NS = 2**64  # MCAP log_time is a uint64 of ns

#: Exit status: the run ended but expected messages never arrived.
EXIT_INCOMPLETE = 3
#: Exit status: the trace is complete but some received messages were rejected.
EXIT_REJECTED = 4

#: What a vehicle publishes (a restarted vehicle may publish some of it again).
_VEHICLE_KINDS = frozenset({KeyKind.CHI, KeyKind.STATE, KeyKind.HEARTBEAT})

METADATA_SEQUENCE = "cpf.sequence"
METADATA_LOGGER = "cpf.logger"


class EndReason(enum.Enum):
    """Why the logger stopped recording."""

    ENDED = "ended"  # the shim announced the end and every expected seq arrived
    INCOMPLETE = "incomplete"  # the shim announced the end; the bounded wait ran out
    SIGNAL = "signal"  # SIGTERM/SIGINT (cpf down, or the launcher stopping the run)
    ERROR = "error"  # the logger could not run (Zenoh session failed, ...)


# --------------------------------------------------------------------------- validation
@dataclass(frozen=True)
class Accepted:
    """A message that passed validation.

    Attributes:
        kind: what its key carries.
        seq: its per-key sequence number (None for unsequenced keys).
        t: its simulated time, s (None when it has none: inbox messages).
        expected: for the shim's "ended" status, the last seq per key it announced.
        sample: for telemetry, the JSON object it was decoded from (the Foxglove
            derivation reads it: no second parse).
    """

    kind: KeyKind
    seq: int | None
    t: float | None
    expected: dict[str, int] | None = None
    sample: Mapping[str, Any] | None = None


def validate(keys: Keys, key: str, payload: bytes, ingress: Ingress | None = None,
             parsed: Mapping[str, Any] | None = None) -> Accepted:
    """Validate one message received on ``key`` with the decoder of its kind
    (:mod:`cpf.messages`); MessageError (with a reason) if bad.

    With ``ingress`` (the run's bounds, :mod:`cpf.network.ingress`), a vehicle's chi and
    telemetry must also be within the bounds the shim applies, so the trace keeps only
    what the shim could have accepted (a forged ``seq`` or ``t`` cannot shadow the real
    messages).

    Sequenced keys: ``vehicle/<i>/state`` and ``vehicle/<i>/chi`` (``seq``),
    ``net/event`` (``seq``), ``topology`` (``version``).
    """
    info = keys.parse(key)
    kind, vid = info.kind, info.vehicle
    seq: int | None = None
    t: float | None = None
    expected: dict[str, int] | None = None
    sample: Mapping[str, Any] | None = None
    if kind is KeyKind.STATE:
        tm, sample = decode_telemetry_obj(payload, key_id=vid)
        if ingress is not None:
            ingress.check_telemetry(tm, math.inf)
        seq, t = tm.seq, tm.t
    elif kind is KeyKind.CHI:
        tx = decode_chi(payload, key_id=vid).tx
        if ingress is not None:
            ingress.check_transmission(tx, math.inf)
        seq, t = tx.seq, tx.t
    elif kind is KeyKind.HEARTBEAT:
        hb = decode_heartbeat(payload, key_id=vid)
        seq, t = hb.seq, hb.t
    elif kind is KeyKind.NET_EVENT:
        # an event of a batch comes parsed already (the same checks, one parse)
        ev = decode_net_event(payload) if parsed is None else net_event_of(payload, parsed)
        seq, t = ev.seq, ev.t_send
    elif kind is KeyKind.TOPOLOGY:
        ann = decode_topology(payload)
        seq, t = ann.version, ann.t_effective
    elif kind is KeyKind.INBOX:
        decode_inbox(payload)
    elif kind is KeyKind.NET_STATUS:
        st = decode_status(payload)
        t = st.t
        if st.state is RunState.ENDED:
            if st.expected is None:
                raise MessageError(Reason.TYPE.value, "'ended' status without 'expected'")
            expected = dict(st.expected)
    elif kind in (KeyKind.NET_REJECT, KeyKind.LOGGER_REJECT):
        t = decode_reject(payload).t
    elif kind is KeyKind.LOGGER_STATUS:
        decode_logger_done(payload)
    else:
        raise MessageError(Reason.KEY.value, f"the logger does not record {key[:120]}")
    if t is not None and t * 1e9 >= _MCAP_TIME_LIMIT_NS:
        raise MessageError(Reason.RANGE.value, f"t = {t:g} s is beyond an MCAP timestamp")
    if t is not None and t < 0.0:
        raise MessageError(Reason.RANGE.value, f"t = {t:g} s is negative (t0 >= 0)")
    return Accepted(kind=kind, seq=seq, t=t, expected=expected, sample=sample)


# --------------------------------------------------------------------------- the sink
class LogSink:
    """Validates, accounts and writes the messages of one run (no I/O but the writer).

    Args:
        fleet: the run's key-space fleet name F.
        writer: the MCAP writer; :meth:`close` finishes it (exactly once).
        report: where one-line rejection reports go (the first few only).
    """

    def __init__(
        self, fleet: str, writer: TraceWriter, *, report: Callable[[str], None] | None = None,
        ingress: Ingress | None = None,
    ) -> None:
        self.fleet = fleet
        self.keys = Keys(fleet)
        self.writer = writer
        self.ingress = ingress
        self.tracker = SequenceTracker(window=SEQ_WINDOW)
        self.replays = ReplayFilter()
        #: the time (s) of the last accepted chi or telemetry, per vehicle key
        self._vehicle_t: dict[str, float] = {}
        #: heartbeats received (not written: liveness, not data)
        self.heartbeats = 0
        self.received = 0
        self.written = 0
        self.rejected: dict[str, int] = {}
        self.rejected_by_key: dict[str, int] = {}
        self.last_t: float | None = None
        self.expected: dict[str, int] | None = None
        self.t_end: float | None = None
        self._report = report
        self._closed = False

    # ------------------------------------------------------------------ input
    def feed(self, key: str, payload: bytes, wall_ns: int) -> str | None:
        """Take one received message; None if written, else the reason it was rejected.

        A batch of net events (:func:`cpf.messages.encode_net_events`) is taken as its
        events, one by one."""
        if key == self.keys.net_event and is_net_event_batch(payload):
            try:
                events = split_net_event_items(payload)
            except MessageError as exc:
                self.received += 1
                self._reject(key, exc.reason, exc.detail, payload, wall_ns)
                return exc.reason
            bad = [why for ev, obj in events if (why := self._feed_one(key, ev, wall_ns, obj))]
            return bad[0] if bad else None
        return self._feed_one(key, payload, wall_ns)

    def _feed_one(self, key: str, payload: bytes, wall_ns: int,
                  parsed: Mapping[str, Any] | None = None) -> str | None:
        """One message, never split (a batch inside a batch is refused as a bad event);
        ``parsed``: an event of a batch, as parsed with it."""
        self.received += 1
        try:
            acc = validate(self.keys, key, payload, self.ingress, parsed)
            if acc.seq is not None:
                if (acc.kind in _VEHICLE_KINDS and acc.seq <= self.tracker.last.get(key, -1)
                        and self.replays.is_replay(key, acc.seq, payload)):
                    return None  # a restarted vehicle published it again: kept once
                bounded = acc.kind is not KeyKind.HEARTBEAT
                self.tracker.check(key, acc.seq, bounded=bounded,
                                   allow=self._seq_allowance(key, acc) if bounded else 0)
                self.replays.remember(key, acc.seq, payload)
                if acc.kind in _VEHICLE_KINDS and acc.t is not None:
                    self._vehicle_t[key] = acc.t
        except MessageError as exc:
            self._reject(key, exc.reason, exc.detail, payload, wall_ns)
            return exc.reason
        if acc.t is not None:
            self.last_t = acc.t
        self.writer.write(key, self._log_time_ns(), payload, wall_ns, sample=acc.sample)
        self.written += 1
        if acc.expected is not None:
            # Announced twice? The later announcement wins (it knows at least as much).
            self.expected = acc.expected
            self.t_end = acc.t
        return None

    def _seq_allowance(self, key: str, acc: Accepted) -> int:
        """How far beyond the sequence window a vehicle's chi or telemetry may jump:
        what its schedule allows in the simulated time since its previous accepted
        message (a logger that was frozen takes the stream up again, the gap counted;
        a forged seq far ahead of its t is still refused).  Needs the run's bounds."""
        if self.ingress is None or acc.t is None or acc.kind not in (KeyKind.CHI, KeyKind.STATE):
            return 0
        vid = self.keys.parse(key).vehicle
        if vid is None or vid not in self.ingress.bounds.configs:
            return 0
        return self.ingress.bounds.seq_allowance(vid, acc.kind, acc.t, self._vehicle_t.get(key))

    def _log_time_ns(self) -> int:
        return seconds_to_ns(self.last_t if self.last_t is not None else 0.0)

    def _reject(self, key: str, reason: str, detail: str, payload: bytes, wall_ns: int) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.rejected_by_key[key] = self.rejected_by_key.get(key, 0) + 1
        record = RejectRecord(
            t=self.last_t if self.last_t is not None else 0.0, key=key[:256], reason=reason,
            detail=detail, size=len(payload),
            payload=payload[:REJECT_PAYLOAD_BYTES].decode("utf-8", errors="replace"))
        self.writer.write(self.keys.logger_reject, self._log_time_ns(), encode_reject(record),
                          wall_ns)
        total = sum(self.rejected.values())
        if self._report is not None and total <= REJECT_REPORT_LINES:
            more = " (further rejections are only counted)" if total == REJECT_REPORT_LINES else ""
            self._report(f"logger: rejected message on {key} ({reason}): {detail}{more}")

    # ------------------------------------------------------------------ end of run
    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def missing(self) -> dict[str, dict[str, int | None]]:
        """Expected keys whose last sequence number has not arrived yet (empty before "ended").

        A last_seq below 0 means the sender sent nothing; it is never missing.
        """
        if self.expected is None:
            return {}
        out: dict[str, dict[str, int | None]] = {}
        for key, last in sorted(self.expected.items()):
            have = self.tracker.last.get(key)
            if last >= 0 and (have is None or have < last):
                out[key] = {"expected_last_seq": last, "last_seq": have}
        return out

    def logger_metadata(self, end: EndReason) -> dict[str, str]:
        """The ``cpf.logger`` metadata record: counts, end reason, what was missing."""
        return {
            "received": str(self.received),
            "written": str(self.written),
            "rejected_total": str(self.rejected_total),
            "replays": json.dumps(dict(sorted(self.replays.replays.items()))),
            "heartbeats": str(self.heartbeats),
            "rejected": json.dumps(dict(sorted(self.rejected.items()))),
            "rejected_by_key": json.dumps(dict(sorted(self.rejected_by_key.items()))),
            "end": end.value,
            "t_end": json.dumps(self.t_end),
            "t_last": json.dumps(self.last_t),
            "expected": json.dumps(self.expected, sort_keys=True),
            "missing_at_end": json.dumps(self.missing(), sort_keys=True),
        }

    def sequence_metadata(self) -> dict[str, str]:
        """The ``cpf.sequence`` metadata record: SequenceTracker.account() per sender key."""
        return {k: json.dumps(v, sort_keys=True) for k, v in self.tracker.account().items()}

    def close(
        self,
        end: EndReason,
        *,
        run_metadata: Mapping[str, str] | None = None,
        scenario_toml: str | None = None,
    ) -> None:
        """Write the metadata and attachment and finish the MCAP file (once; idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            if run_metadata is not None:
                self.writer.add_metadata(METADATA_RUN, run_metadata)
            self.writer.add_metadata(METADATA_SEQUENCE, self.sequence_metadata())
            self.writer.add_metadata(METADATA_LOGGER, self.logger_metadata(end))
            if scenario_toml is not None:
                self.writer.add_attachment(
                    "scenario.toml", scenario_toml.encode(), "application/toml"
                )
        finally:
            self.writer.finish()


def build_sink(fleet: Fleet, fleet_name: str, out: str | Path, *, t_end: float,
               foxglove: bool, report: Callable[[str], None] | None = None,
               flush_interval: float = FLUSH_S) -> LogSink:
    """The logger's sink for a run of ``fleet`` on the key space of ``fleet_name``,
    writing ``out``: the run's bounds up to ``t_end`` (s; inf: until stopped) and, with
    ``foxglove``, the derived channels, whose path scene is encoded now (before the
    run, not at its first sample)."""
    ingress = Ingress(Keys(fleet_name), Bounds.of(fleet.configs, t_end),
                      RejectLog(lambda _rec: None))
    fox = None
    if foxglove:
        from cpf.foxglove import channels_for

        fox = channels_for(fleet.scenario)
        fox.prepare(seconds_to_ns(fleet.scenario.time.t0))
    return LogSink(fleet_name, TraceWriter(out, flush_interval=flush_interval, foxglove=fox),
                   report=report, ingress=ingress)


Item = tuple[str, bytes, int]
"""What the Zenoh callback enqueues: (key, payload bytes, wall receive time ns)."""


def drain(sink: LogSink, rx: queue.SimpleQueue[Item]) -> int:
    """Feed everything already queued (no blocking); the number of messages fed."""
    n = 0
    while True:
        try:
            item = rx.get_nowait()
        except queue.Empty:
            return n
        sink.feed(*item)
        n += 1


def pump(
    sink: LogSink,
    rx: queue.SimpleQueue[Item],
    stop: threading.Event,
    *,
    end_wait: float = END_WAIT_S,
    poll: float = POLL_S,
    clock: Callable[[], float] = time.monotonic,
) -> EndReason:
    """Feed queued messages to ``sink`` until the run ends or ``stop`` is set.

    Returns ENDED once the shim's "ended" status has arrived and every expected
    sequence number with it, INCOMPLETE if they are still missing ``end_wait``
    seconds (of ``clock``) after the status, SIGNAL when ``stop`` is set.  The
    open chunk is flushed at least every writer flush interval, also when idle.
    """
    deadline: float | None = None
    while True:
        try:
            item = rx.get(timeout=poll)
        except queue.Empty:
            pass
        else:
            sink.feed(*item)
            drain(sink, rx)
        sink.writer.maybe_flush()
        if sink.expected is not None:
            if not sink.missing():
                return EndReason.ENDED
            if deadline is None:
                deadline = clock() + end_wait
            if clock() >= deadline:
                return EndReason.INCOMPLETE
        if stop.is_set():
            return EndReason.SIGNAL


# --------------------------------------------------------------------------- the process
def _load_fleet(run: RunInfo) -> Fleet:
    """The run's Fleet, with the design the shim shared (so no second SOCP)."""
    fleet: Fleet = load_run_fleet(run)
    return fleet


def main(run_dir: Path, *, log: Callable[[str], None] | None = None) -> int:
    """Record the run in ``run_dir`` to its MCAP file until it ends; exit code 0 on success."""
    import zenoh

    # the heavy imports (scenario, fleet, trace, numpy) while the router may not be up yet
    import cpf.commands  # noqa: F401
    from cpf.network.zenoh_config import client_config

    say = log or (lambda s: print(s, file=sys.stderr, flush=True))
    run = RunInfo.load(run_dir)
    user = user_name(Role.LOGGER)
    # Started with the gain design (before the shim), the logger waits for the router;
    # the design is in the run directory once the router listens.  SIGTERM meanwhile
    # ends it at once (its handler below is installed only once connected).
    cfg = client_config(run.router_port, user=user, password=read_secret(run, user),
                        wait_s=None if run.router_was_up else ROUTER_WAIT_S)
    try:
        opened = zenoh.open(cfg)
    except zenoh.ZError as exc:
        say(f"logger: error: cannot connect to {run.router_endpoint} as {user}: {exc}")
        return 1
    try:
        return _record(run, opened, say)
    finally:
        opened.close()


def _record(run: RunInfo, session: Any, say: Callable[[str], None]) -> int:
    """Record the run on the open ``session`` (closed by the caller)."""
    import zenoh

    from cpf.commands import run_metadata

    fleet = _load_fleet(run)
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    rx: queue.SimpleQueue[Item] = queue.SimpleQueue()  # C: the callback's put is cheap

    heartbeats = [0]

    def on_sample(sample: Any) -> None:
        key = str(sample.key_expr)
        if key.endswith("/heartbeat"):
            # liveness, not data: the shim watches them and records freezes; counted here
            heartbeats[0] += 1
            return
        payload = sample.payload
        rx.put((key, payload.to_bytes() if payload is not None else b"", time.time_ns()))

    keys = Keys(run.fleet)
    sink = build_sink(fleet, run.fleet, run.out, t_end=math.inf if run.forever else fleet.t_end,
                      foxglove=run.foxglove, report=say)
    end = EndReason.ERROR
    sub: Any = None
    token: Any = None
    rc = 1
    try:
        sub = session.declare_subscriber(keys.everything, on_sample)
        token = session.liveliness().declare_token(keys.alive(Role.LOGGER, 0))
        say(f"logger: recording cpf/{run.fleet}/** to {run.out}")
        end = pump(sink, rx, stop)
        sub.undeclare()
        sub = None
        drain(sink, rx)
        missing = sink.missing()
        if end is EndReason.INCOMPLETE:
            say(f"logger: run ended but {len(missing)} keys are incomplete after "
                f"{END_WAIT_S:g} s: " + ", ".join(
                    f"{k} (last seq {v['last_seq']}, expected {v['expected_last_seq']})"
                    for k, v in missing.items()))
        # an incomplete trace is a failed run, and so is one in which messages were
        # rejected (a broken or hostile sender): the launcher reports the exit status
        if end is EndReason.INCOMPLETE:
            rc = EXIT_INCOMPLETE
        elif sink.rejected_total:
            say(f"logger: {sink.rejected_total} messages were rejected "
                f"({json.dumps(dict(sorted(sink.rejected.items())))}); see the topic "
                f"{sink.keys.logger_reject}")
            rc = EXIT_REJECTED
        else:
            rc = 0
    finally:
        try:
            meta: dict[str, str] | None = None
            try:
                meta = dict(run_metadata(fleet, run.mode.value, read_processes(run)))
                meta.update(run_fleet=run.fleet, run_id=run.run_id, speed=repr(run.speed),
                            forever=json.dumps(run.forever))
            finally:
                sink.heartbeats = heartbeats[0]
                sink.close(end, run_metadata=meta, scenario_toml=fleet.scenario.source_text)
            say(f"logger: {end.value}; received {sink.received}, written {sink.written}, "
                f"rejected {sink.rejected_total} {sink.rejected or ''}; trace {run.out}")
            if end in (EndReason.ENDED, EndReason.INCOMPLETE):
                # the trace is finished: tell the shim (it waits for this, not for our
                # token to disappear, which a frozen logger's token does too)
                session.put(keys.logger_status, encode_logger_done(LoggerDone(
                    end=end.value, received=sink.received, written=sink.written,
                    rejected=sink.rejected_total, missing=len(sink.missing()))),
                    congestion_control=zenoh.CongestionControl.BLOCK)
        finally:
            if token is not None:
                token.undeclare()
            if sub is not None:
                sub.undeclare()
    return rc


def _cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m cpf.recorder.logger",
        description="The logger of a fleet run (started by 'cpf run'/'cpf up'): writes "
        "every message of the fleet's key space to the run's MCAP file.",
    )
    p.add_argument("--run-dir", required=True, type=Path, help="the run directory")
    args = p.parse_args(argv)
    try:
        return main(args.run_dir)
    except CpfError as exc:
        print(f"logger: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    exit_process(run_profiled(_cli, "logger"))
