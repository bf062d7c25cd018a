"""What the shim accepts from a vehicle: bounded, validated, never trusted.

Every vehicle process is treated as possibly hostile or broken.  A message on
``vehicle/{i}/chi`` or ``vehicle/{i}/state`` passes, in order:

1. the key: one of this fleet's vehicles, a leaf the shim consumes;
2. the strict decoder of :mod:`cpf.messages` (size limit per kind, UTF-8 JSON
   object, schema 1, finite numbers, integers of at most 19 digits, bounded depth,
   every field typed, sender id equal to the key's id);
3. semantic bounds derived from the scenario (:class:`Bounds`):

   * a chi's send time ``t`` lies within one period h of the sender's own schedule
     for its ``seq`` (TDMA offset and clock errors included), not after the shim's
     clock by more than h, and not after the end of the run;
   * ``|chi| <= chi_limit(t)`` (see :meth:`Bounds.chi_limit`);
   * a telemetry sample's ``t`` lies in [t0 - h, now + h], not after the end of the
     run, and its position within
     :data:`POSITION_LIMIT_M` of the origin;
   * ``seq`` strictly increases per key and jumps at most :data:`SEQ_WINDOW` ahead of
     the last accepted one, plus what the sender could honestly have published in the
     simulated time between the two messages (:meth:`Bounds.max_rate`): a receiver
     that missed a stretch of messages (a frozen logger) takes the stream up again,
     while a forged ``seq`` far ahead of its ``t`` is refused (heartbeats, numbered by
     wall time, only increase).

Only then is the sequence number adopted: a rejected message changes no state.  An
exact replay of a message accepted before (a vehicle restarted from its checkpoint
publishes again what it had published) is dropped and counted, not rejected.
Rejections are counted per (key, reason) and summarised by :class:`RejectLog` into
at most one record per second per key and reason, each carrying its count, so a
flood costs one record a second and nothing goes unaccounted.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

from cpf.agent import TIME_TOL, AgentConfig, AgentCore, CoordinationLaw, Telemetry, Transmission
from cpf.errors import CpfError, MessageError
from cpf.messages import (
    Heartbeat,
    KeyKind,
    Keys,
    Reason,
    RejectRecord,
    ReplayFilter,
    SequenceTracker,
    decode_chi,
    decode_heartbeat,
    decode_telemetry,
)

if TYPE_CHECKING:  # the core never imports this package; it only uses the fleet's data
    from cpf.fleet import Fleet

#: Largest accepted jump of a sequence number above the previous one.
SEQ_WINDOW = 1000
#: Largest accepted |x|, |y| of a telemetry position, m.
POSITION_LIMIT_M = 1e7
#: Safety factor of the chi bound (see Bounds.chi_limit).
CHI_MARGIN = 10.0
#: Wall seconds between two reject records of one (key, reason).
REJECT_RECORD_PERIOD_S = 1.0


@dataclass(frozen=True)
class Bounds:
    """The scenario's limits on what a vehicle may say.

    Attributes:
        t0: initial time, s.  h: period, s.  v_L: leader speed, 1/s.
        chi0_max: max_i |chi_i(t0)|, m of xi.
        configs: each vehicle's schedule (its AgentConfig).
    """

    t0: float
    h: float
    v_L: float
    chi0_max: float
    configs: Mapping[int, AgentConfig]
    t_end: float = math.inf

    @classmethod
    def of(cls, configs: Mapping[int, AgentConfig], t_end: float = math.inf) -> Bounds:
        """The bounds of a run of these vehicles ending at ``t_end`` (s; inf: until
        stopped)."""
        any_cfg = next(iter(configs.values()))
        chi0 = max(abs(AgentCore(c).chi) for c in configs.values())
        return cls(t0=any_cfg.t0, h=any_cfg.h, v_L=any_cfg.v_L, chi0_max=chi0,
                   configs=configs, t_end=t_end)

    def chi_limit(self, t: float) -> float:
        """|chi| allowed at time t (s): CHI_MARGIN x (1 + max_i |chi_i(t0)| + |v_L| (|t - t0|
        + h)).  chi_i = xi_i - phi_i moves at about v_L (the coordination law steers xi_dot
        around v_L), so a factor of ten over the furthest any vehicle can have gone is
        far beyond any honest value and far below an overflow."""
        return CHI_MARGIN * (1.0 + self.chi0_max + abs(self.v_L) * (abs(t - self.t0) + self.h))

    def send_instant(self, vid: int, seq: int) -> float:
        """The instant of vehicle ``vid``'s transmission number ``seq`` (s); periodic
        schedules only (see :meth:`event_triggered`)."""
        cfg = self.configs[vid]
        return cfg.clock_instant(cfg.first_send_index() + seq)

    def max_rate(self, vid: int, kind: KeyKind) -> float:
        """An upper bound on how many messages vehicle ``vid`` publishes on a key of
        ``kind`` (CHI or STATE) per simulated second, 1/s: twice the schedule's rate (one
        chi per period h, or per integration step dt under the event law; a telemetry
        sample per telemetry period and one at each transmission), so clock drift and
        rounding never make an honest stream exceed it."""
        cfg = self.configs[vid]
        chi_rate = 1.0 / cfg.dt if self.event_triggered(vid) else 1.0 / cfg.h
        if kind is KeyKind.CHI:
            return 2.0 * chi_rate
        return 2.0 * (1.0 / cfg.telemetry_period + chi_rate)

    def seq_allowance(self, vid: int, kind: KeyKind, t: float, t_prev: float | None) -> int:
        """How far above :data:`SEQ_WINDOW` a message of ``vid`` at time ``t`` (s) may
        jump over the previous accepted one on its key, sent at ``t_prev`` (None: none
        accepted yet, counted from t0): what :meth:`max_rate` allows in between."""
        since = self.t0 if t_prev is None else t_prev
        span = t - since
        if not span > 0.0:  # also NaN-safe
            return 0
        allow = min(span, 1e12) * self.max_rate(vid, kind)
        return math.ceil(allow) if allow < 1e15 else 10**15

    def event_triggered(self, vid: int) -> bool:
        """Whether ``vid`` transmits by the event law (at grid instants t0 + m dt of its
        own choosing, not on a schedule)."""
        return self.configs[vid].law is CoordinationLaw.EVENT


def direct_bounds(fleet: Fleet, speed: float, vids: Iterable[int] | None = None,
                  t_end: float | None = None) -> dict[int, Bounds]:
    """For each receiver of ``vids`` (default all) with direct edges
    (:meth:`cpf.fleet.Fleet.direct_sources`), the shim's bounds (run ending at ``t_end``,
    default the scenario's end) restricted to its direct senders: a vehicle checks what
    they send it exactly as the shim does."""
    full = Bounds.of(fleet.configs, fleet.t_end if t_end is None else t_end)
    src = fleet.direct_sources(speed)
    return {i: replace(full, configs={j: fleet.configs[j] for j in src[i]})
            for i in (fleet.graph.ids if vids is None else vids) if src.get(i)}


@dataclass
class RejectLog:
    """Counts rejections per (key, reason); at most one record per period per pair.

    ``emit(record)`` receives each summarising :class:`RejectRecord` (its ``count`` is
    the number of rejections since the previous record of that pair); :meth:`flush`
    emits what is still pending (at the end of the run), so the records' counts sum
    to :attr:`total`.
    """

    emit: Callable[[RejectRecord], None]
    period_s: float = REJECT_RECORD_PERIOD_S
    clock: Callable[[], float] = time.monotonic
    by_reason: dict[str, int] = field(default_factory=dict)
    by_key: dict[str, int] = field(default_factory=dict)
    _pending: dict[tuple[str, str], tuple[int, RejectRecord]] = field(default_factory=dict)
    _last: dict[tuple[str, str], float] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.by_reason.values())

    def reject(self, t: float, key: str, reason: str, detail: str, size: int) -> bool:
        """Count one rejection; True when a record was emitted for it now."""
        self.by_reason[reason] = self.by_reason.get(reason, 0) + 1
        self.by_key[key] = self.by_key.get(key, 0) + 1
        pair = (key, reason)
        n, _ = self._pending.get(pair, (0, None))
        rec = RejectRecord(t=t, key=key, reason=reason, detail=detail, size=size)
        self._pending[pair] = (n + 1, rec)
        now = self.clock()
        last = self._last.get(pair)
        if last is None or now - last >= self.period_s:
            self._emit(pair, now)
            return True
        return False

    def _emit(self, pair: tuple[str, str], now: float) -> None:
        n, rec = self._pending.pop(pair)
        self._last[pair] = now
        self.emit(RejectRecord(t=rec.t, key=rec.key, reason=rec.reason, detail=rec.detail,
                               size=rec.size, count=n))

    def tick(self) -> None:
        """Emit the pending summaries whose period has passed."""
        now = self.clock()
        for pair in [p for p in self._pending if now - self._last.get(p, -math.inf)
                     >= self.period_s]:
            self._emit(pair, now)

    def flush(self) -> None:
        now = self.clock()
        for pair in list(self._pending):
            self._emit(pair, now)


Accepted = Transmission | Telemetry | Heartbeat

#: A direct edge's burst allowance at its receiver (messages) and the refill of every
#: direct-edge budget, in multiples of the honest rate (one chi per period h): a flood
#: is cut to this rate.  A sender that catches up after a freeze of more than
#: SHIM_DIRECT_BURST periods exceeds the shim's allowance: its edges then go through the
#: shim (no loss, only the shim's latency).
DIRECT_BURST = 1000
DIRECT_RATE_FACTOR = 4.0
#: The shim's allowance per direct sender: a tenth of the receivers', so the shim takes
#: a flooding sender's edges back (it forwards them again) long before any receiver cuts.
SHIM_DIRECT_BURST = 100


class RateBudget:
    """A token bucket: at most ``burst`` messages at once and ``rate_per_s`` after that
    (wall clock ``clock``, s); :meth:`take` is False, and counts in :attr:`dropped`, for
    a message over it.  Cheap enough for a Zenoh callback."""

    def __init__(self, rate_per_s: float, burst: int,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not (rate_per_s > 0 and burst >= 1):
            raise CpfError(f"a rate budget needs rate > 0 and burst >= 1, got {rate_per_s!r}, "
                           f"{burst!r}")
        self.rate = rate_per_s
        self.burst = float(burst)
        self.clock = clock
        self.tokens = float(burst)
        self.last = clock()
        self.dropped = 0

    def take(self, now: float | None = None) -> bool:
        """One message (arrived at ``now``, s on ``clock``'s scale; default: now)."""
        if now is None:
            now = self.clock()
        # a clock stepped back refills nothing (and takes nothing back)
        self.tokens = min(self.burst, self.tokens + max(0.0, now - self.last) * self.rate)
        self.last = max(self.last, now)
        if self.tokens < 1.0:
            self.dropped += 1
            return False
        self.tokens -= 1.0
        return True


class Ingress:
    """Validates what vehicles publish (see the module docstring).

    Args:
        keys: the fleet's key space.
        bounds: the scenario's limits.
        rejects: where rejections are counted and recorded.
    """

    def __init__(self, keys: Keys, bounds: Bounds, rejects: RejectLog) -> None:
        self.keys = keys
        self.bounds = bounds
        self.rejects = rejects
        self.tracker = SequenceTracker(window=SEQ_WINDOW)
        self.replays = ReplayFilter()
        #: last accepted sequence number, and its message's time (s), per key
        self.last: dict[str, int] = {}
        self.last_t: dict[str, float] = {}
        self.accepted = 0

    def accept(self, key: str, raw: bytes, now: float) -> Accepted | None:
        """The validated transmission or telemetry sample of ``raw`` received on ``key``
        when the shim's clock reads ``now`` (s); None when rejected (and recorded)."""
        try:
            info = self.keys.parse(key)
            vid = info.vehicle
            if vid is None or vid not in self.bounds.configs or info.kind not in (
                KeyKind.CHI, KeyKind.STATE, KeyKind.HEARTBEAT
            ):
                raise MessageError(Reason.KEY.value, f"the shim does not consume {key[:120]}")
            out: Accepted
            if info.kind is KeyKind.CHI:
                tx = decode_chi(raw, key_id=vid).tx
                self._check_chi(tx, now)
                seq, t = tx.seq, tx.t
                out = tx
            elif info.kind is KeyKind.STATE:
                tm = decode_telemetry(raw, key_id=vid)
                self._check_telemetry(tm, now)
                seq, t = tm.seq, tm.t
                out = tm
            else:
                hb = decode_heartbeat(raw, key_id=vid)
                seq, t = hb.seq, hb.t
                out = hb
            if seq <= self.last.get(key, -1) and self.replays.is_replay(key, seq, raw):
                return None  # a restarted vehicle publishing again what it had published
            bounded = not isinstance(out, Heartbeat)
            allow = (self.bounds.seq_allowance(vid, info.kind, t, self.last_t.get(key))
                     if bounded else 0)
            self.tracker.check(key, seq, bounded=bounded, allow=allow)
        except MessageError as exc:
            self.rejects.reject(now, key[:256], exc.reason, exc.detail, len(raw))
            return None
        except CpfError as exc:  # a bound computed from a bad value (never expected)
            self.rejects.reject(now, key[:256], Reason.RANGE.value, str(exc)[:200], len(raw))
            return None
        self.last[key] = seq
        self.last_t[key] = t
        self.replays.remember(key, seq, raw)
        self.accepted += 1
        return out

    def check_transmission(self, tx: Transmission, now: float) -> None:
        """The bounds of a chi (a lockstep acknowledgement lists the vehicle's
        transmissions); MessageError when one is violated."""
        if tx.src not in self.bounds.configs:
            raise MessageError(Reason.SENDER.value, f"unknown vehicle {tx.src}")
        self._check_chi(tx, now)

    def _check_chi(self, tx: Transmission, now: float) -> None:
        b = self.bounds
        if b.event_triggered(tx.src):
            cfg = b.configs[tx.src]
            m = (tx.t - cfg.t0) / cfg.dt
            if tx.t < cfg.t0 - TIME_TOL or abs(m - round(m)) > 1e-6 * max(1.0, abs(m)):
                raise MessageError(Reason.TIME.value,
                                   f"t = {tx.t:.6g} s is not an integration instant t0 + m dt "
                                   "(event law)")
        elif abs(tx.t - (expected := b.send_instant(tx.src, tx.seq))) > b.h + TIME_TOL:
            raise MessageError(Reason.TIME.value,
                               f"t = {tx.t:.6g} s is more than h from transmission {tx.seq}'s "
                               f"instant {expected:.6g} s")
        if tx.t > now + b.h + TIME_TOL:
            raise MessageError(Reason.TIME.value,
                               f"t = {tx.t:.6g} s is ahead of the shim's clock {now:.6g} s")
        if tx.t > b.t_end + TIME_TOL:
            raise MessageError(Reason.TIME.value,
                               f"t = {tx.t:.6g} s is after the end of the run {b.t_end:.6g} s")
        lim = b.chi_limit(tx.t)
        if abs(tx.chi) > lim:
            raise MessageError(Reason.RANGE.value, f"|chi| = {abs(tx.chi):.6g} exceeds {lim:.6g}")

    def check_telemetry(self, tm: Telemetry, now: float) -> None:
        """The bounds of a telemetry sample; MessageError when one is violated."""
        if tm.vehicle_id not in self.bounds.configs:
            raise MessageError(Reason.SENDER.value, f"unknown vehicle {tm.vehicle_id}")
        self._check_telemetry(tm, now)

    def _check_telemetry(self, tm: Telemetry, now: float) -> None:
        b = self.bounds
        if not b.t0 - b.h - TIME_TOL <= tm.t <= now + b.h + TIME_TOL:
            raise MessageError(Reason.TIME.value,
                               f"t = {tm.t:.6g} s outside [{b.t0 - b.h:.6g}, {now + b.h:.6g}]")
        if tm.t > b.t_end + TIME_TOL:
            raise MessageError(Reason.TIME.value,
                               f"t = {tm.t:.6g} s is after the end of the run {b.t_end:.6g} s")
        if tm.eta is not None and (abs(tm.eta[0]) > POSITION_LIMIT_M
                                   or abs(tm.eta[1]) > POSITION_LIMIT_M):
            raise MessageError(Reason.RANGE.value,
                               f"position beyond {POSITION_LIMIT_M:g} m of the origin")
        lim = b.chi_limit(tm.t)
        if abs(tm.chi) > lim:
            raise MessageError(Reason.RANGE.value, f"|chi| = {abs(tm.chi):.6g} exceeds {lim:.6g}")
