"""Who is alive: the one liveliness tracker of the project.

Every process of a fleet run holds a Zenoh liveliness token
``cpf/F/alive/{role}/{id}`` while its session lives.  A :class:`Liveness` is fed by
a liveliness subscriber (:meth:`Liveness.subscribe`, i.e.
``session.liveliness().declare_subscriber(key_expr, tracker.on_sample,
history=True)``) and keeps

* ``alive``: the keys whose token is alive now;
* ``seen``: every key that was ever alive (a token seen once stays seen);
* departures: one :class:`Departure` per token that went away (undeclared, its
  session closed or its transport lost), queued until the owner drains them with
  :meth:`Liveness.departures`.

Waiting is Condition based: :meth:`Liveness.wait` blocks until a predicate over a
consistent :class:`LiveView` holds, the timeout passes (False, nothing raised) or a
stop event is set (False).  A :class:`StopEvent` wakes the waiters at once; any other
``threading.Event`` is looked at every :data:`STOP_CHECK_S`.

The core is pure: :meth:`Liveness.update` takes ``(key, is_put)`` pairs, so it is
tested without Zenoh.  The Zenoh callback :meth:`Liveness.on_sample` never blocks:
it parses the key (:meth:`cpf.messages.Keys.parse`) before taking the lock, holds the
lock only to update three containers and notify, and calls nothing external while
holding it.  The predicate of :meth:`Liveness.wait` is evaluated on a snapshot
outside the lock.

Clients that only need "wait until this token is alive" call :func:`wait_for`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass
from typing import Any

from cpf.errors import MessageError
from cpf.messages import KeyKind, Keys, Role

#: Longest wait slice when the stop event is a plain ``threading.Event``, s.
STOP_CHECK_S = 0.1

_PUT: Any = None


def _put_kind() -> Any:
    """``zenoh.SampleKind.PUT``, imported once (the pure core never needs zenoh)."""
    global _PUT
    if _PUT is None:
        import zenoh

        _PUT = zenoh.SampleKind.PUT
    return _PUT


@dataclass(frozen=True)
class Departure:
    """A token that went away: its key and, for a key of the fleet, role and id."""

    key: str
    role: Role | None
    ident: int | None


@dataclass(frozen=True)
class LiveView:
    """A consistent snapshot of a :class:`Liveness` (what predicates see)."""

    alive: frozenset[str]
    seen: frozenset[str]
    roles: tuple[tuple[str, Role | None, int | None], ...] = ()

    @property
    def gone(self) -> frozenset[str]:
        """Keys seen once and not alive now."""
        return self.seen - self.alive

    def ids(self, role: Role, *, alive: bool = True) -> frozenset[int]:
        """Ids of ``role`` whose token is alive (``alive=False``: seen, then gone)."""
        want = self.alive if alive else self.gone
        return frozenset(i for k, r, i in self.roles if r is role and i is not None and k in want)


class StopEvent(threading.Event):
    """A ``threading.Event`` whose :meth:`set` also wakes every :meth:`Liveness.wait`
    given it as its stop event (so a signal handler's ``stop.set()`` ends the wait at
    once instead of within :data:`STOP_CHECK_S`)."""

    def __init__(self) -> None:
        super().__init__()
        self._wakers: list[Callable[[], None]] = []

    def set(self) -> None:
        super().set()
        for wake in tuple(self._wakers):  # list ops are atomic: no lock (signal handlers)
            wake()

    def add_waker(self, wake: Callable[[], None]) -> None:
        self._wakers.append(wake)

    def remove_waker(self, wake: Callable[[], None]) -> None:
        try:
            self._wakers.remove(wake)
        except ValueError:
            pass


class Liveness:
    """Liveliness tokens alive, ever seen, and departed, fed by a liveliness subscriber.

    Args:
        keys: the fleet's key space; each key is parsed with :meth:`Keys.parse` and
            anything but an ``alive/{role}/{id}`` key of this fleet is ignored (and
            counted in :attr:`ignored`).  None: every key counts, without role or id.
    """

    def __init__(self, keys: Keys | None = None) -> None:
        self.keys = keys
        self._cond = threading.Condition(threading.RLock())
        self._alive: set[str] = set()
        self._seen: set[str] = set()
        self._roles: dict[str, tuple[Role | None, int | None]] = {}
        self._departures: list[Departure] = []
        self._changes = 0  # bumped by every update and by wake(): waiters re-check
        #: Samples whose key is not a liveliness key of the fleet.
        self.ignored = 0

    # ------------------------------------------------------------------ feeding
    def update(self, key: str, is_put: bool) -> None:
        """The pure core: token ``key`` came alive (``is_put``) or went away."""
        role: Role | None = None
        ident: int | None = None
        if self.keys is not None:
            try:
                info = self.keys.parse(key)
            except MessageError:
                info = None
            if info is None or info.kind is not KeyKind.ALIVE:
                with self._cond:
                    self.ignored += 1
                return
            role, ident = info.role, info.ident
        with self._cond:
            if is_put:
                self._alive.add(key)
                self._seen.add(key)
                self._roles[key] = (role, ident)
            elif key in self._alive:
                self._alive.discard(key)
                self._departures.append(Departure(key, role, ident))
            else:
                return  # a DELETE of a token never seen alive (or already gone)
            self._changes += 1
            self._cond.notify_all()

    def on_sample(self, sample: Any) -> None:
        """The Zenoh liveliness subscriber's callback (never blocks, never raises)."""
        self.update(str(sample.key_expr), sample.kind == _put_kind())

    def subscribe(self, session: Any, key_expr: str | None = None) -> Any:
        """Declare the liveliness subscriber (with history) feeding this tracker.

        ``key_expr``: default ``cpf/F/alive/**`` of :attr:`keys`.  Returns the
        subscriber (``undeclare()`` it, or close the session, to stop).
        """
        if key_expr is None:
            if self.keys is None:
                raise ValueError("give key_expr (this Liveness has no Keys)")
            key_expr = self.keys.alive_of()
        return session.liveliness().declare_subscriber(key_expr, self.on_sample, history=True)

    # ------------------------------------------------------------------ reading
    def view(self) -> LiveView:
        """A consistent snapshot of alive and seen keys."""
        with self._cond:
            return self._view()

    def _view(self) -> LiveView:
        return LiveView(frozenset(self._alive), frozenset(self._seen),
                        tuple((k, r, i) for k, (r, i) in self._roles.items()))

    @property
    def alive(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._alive)

    @property
    def seen(self) -> frozenset[str]:
        with self._cond:
            return frozenset(self._seen)

    def departures(self) -> list[Departure]:
        """The departures since the last call, oldest first (the queue is emptied)."""
        with self._cond:
            out, self._departures = self._departures, []
        return out

    # ------------------------------------------------------------------ waiting
    def wake(self) -> None:
        """Make every waiter re-check its predicate and its stop event now."""
        with self._cond:
            self._changes += 1
            self._cond.notify_all()

    def wait(self, pred: Callable[[LiveView], bool], timeout: float,
             stop: threading.Event | None = None) -> bool:
        """Block until ``pred(view)`` holds (True), ``timeout`` s pass or ``stop`` is set
        (False).  Raises nothing on timeout; ``pred`` runs outside the lock."""
        deadline = time.monotonic() + timeout
        waker = isinstance(stop, StopEvent)
        if waker:
            stop.add_waker(self.wake)  # type: ignore[union-attr]
        try:
            with self._cond:
                view, seen_changes = self._view(), self._changes
            while True:
                if pred(view):
                    return True
                if stop is not None and stop.is_set():
                    return False
                with self._cond:
                    while self._changes == seen_changes:
                        left = deadline - time.monotonic()
                        if left <= 0:
                            return False
                        if stop is not None and not waker:
                            if stop.is_set():
                                return False
                            left = min(left, STOP_CHECK_S)
                        self._cond.wait(left)
                    view, seen_changes = self._view(), self._changes
        finally:
            if waker:
                stop.remove_waker(self.wake)  # type: ignore[union-attr]

    def wait_alive(self, keys: Collection[str], timeout: float,
                   stop: threading.Event | None = None) -> bool:
        """Block until every key of ``keys`` is alive at once (see :meth:`wait`)."""
        want = frozenset(keys)
        return self.wait(lambda v: want <= v.alive, timeout, stop)

    def wait_seen(self, keys: Iterable[str], timeout: float,
                  check: Callable[[], None] | None = None, *, check_every: float = 0.25,
                  stop: threading.Event | None = None) -> bool:
        """Block until every key of ``keys`` has been alive at least once (True) or
        ``timeout`` s pass or ``stop`` is set (False).

        ``check`` runs every ``check_every`` s while waiting (outside the lock) and
        raises to abort the wait (e.g. a process that died before it came alive).
        """
        want = frozenset(keys)
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if self.wait(lambda v: want <= v.seen, max(0.0, min(left, check_every)), stop):
                return True
            if left <= check_every or (stop is not None and stop.is_set()):
                return False
            if check is not None:
                check()


def wait_for(session: Any, key_expr: str, timeout: float,
             stop: threading.Event | None = None) -> bool:
    """Block until a liveliness token matching ``key_expr`` is alive (True), or
    ``timeout`` s pass or ``stop`` is set (False).

    A liveliness subscriber with history, so a token declared before the call counts
    too; no polling, no sleep.
    """
    tracker = Liveness()
    sub = tracker.subscribe(session, key_expr)
    try:
        return tracker.wait(lambda v: bool(v.alive), timeout, stop)
    finally:
        sub.undeclare()
