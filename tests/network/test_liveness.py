"""The liveliness tracker's pure core (cpf.network.liveness), fed (key, is_put) pairs: no Zenoh."""

from __future__ import annotations

import threading
import time
from types import SimpleNamespace

import pytest

from cpf.messages import Keys, Role
from cpf.network.liveness import STOP_CHECK_S, Departure, Liveness, StopEvent

K = Keys("fleet-abc123")
SHIM, LOGGER = K.alive(Role.SHIM), K.alive(Role.LOGGER)
V1, V2 = K.alive(Role.VEHICLE, 1), K.alive(Role.VEHICLE, 2)


def test_alive_seen_and_departures() -> None:
    live = Liveness(K)
    live.update(SHIM, True)
    live.update(V1, True)
    live.update(V2, True)
    live.update(V1, False)
    assert live.alive == {SHIM, V2}
    assert live.seen == {SHIM, V1, V2}
    view = live.view()
    assert view.gone == {V1}
    assert view.ids(Role.VEHICLE) == {2} and view.ids(Role.VEHICLE, alive=False) == {1}
    assert view.ids(Role.SHIM) == {0} and view.ids(Role.LOGGER) == frozenset()
    assert live.departures() == [Departure(V1, Role.VEHICLE, 1)]
    assert live.departures() == []  # drained
    # a reconnecting client declares its token again: alive again, seen once
    live.update(V1, True)
    assert live.alive == {SHIM, V1, V2} and live.departures() == []


def test_delete_of_unknown_token_and_foreign_keys_are_ignored() -> None:
    live = Liveness(K)
    live.update(V1, False)  # never seen alive: no departure
    live.update(V1, True)
    live.update(V1, False)
    live.update(V1, False)  # twice: one departure
    assert live.departures() == [Departure(V1, Role.VEHICLE, 1)]
    for key in ("cpf/other-fleet/alive/vehicle/1", K.chi(1), "cpf/fleet-abc123/alive/pilot/1",
                "not a key", "cpf/fleet-abc123/alive/vehicle/01"):
        live.update(key, True)
    assert live.ignored == 5 and live.seen == {V1} and live.alive == frozenset()


def test_without_keys_every_key_counts() -> None:
    live = Liveness()
    live.update("some/key", True)
    live.update("some/key", False)
    assert live.seen == {"some/key"} and live.alive == frozenset()
    assert live.departures() == [Departure("some/key", None, None)]


def test_on_sample_reads_zenoh_samples() -> None:
    import zenoh

    live = Liveness(K)
    live.on_sample(SimpleNamespace(key_expr=V1, kind=zenoh.SampleKind.PUT))
    assert live.alive == {V1}
    live.on_sample(SimpleNamespace(key_expr=V1, kind=zenoh.SampleKind.DELETE))
    assert live.alive == frozenset() and live.seen == {V1}


def test_wait_returns_at_once_when_the_predicate_holds_and_false_on_timeout() -> None:
    live = Liveness(K)
    live.update(SHIM, True)
    assert live.wait(lambda v: SHIM in v.alive, 0.0)
    t0 = time.monotonic()
    assert live.wait(lambda v: V1 in v.alive, 0.05) is False  # no exception
    assert time.monotonic() - t0 >= 0.05
    assert live.wait_alive([SHIM], 0.0) and not live.wait_alive([SHIM, V1], 0.0)


def test_wait_is_woken_by_an_update_from_another_thread() -> None:
    live = Liveness(K)
    go = threading.Event()

    def feed() -> None:
        go.wait()
        live.update(V1, True)
        live.update(V2, True)

    t = threading.Thread(target=feed)
    t.start()
    t0 = time.monotonic()
    go.set()
    assert live.wait(lambda v: {V1, V2} <= v.alive, 10.0)
    assert time.monotonic() - t0 < 5.0
    t.join()


def test_wait_for_departure_with_the_shims_predicate() -> None:
    live = Liveness(K)
    for k in (V1, V2, LOGGER):
        live.update(k, True)
    vehicles = {V1, V2}

    def leave() -> None:
        for k in (V1, V2):
            live.update(k, False)

    threading.Thread(target=leave).start()
    assert live.wait(lambda v: not (vehicles & v.alive), 10.0)
    assert {d.ident for d in live.departures()} == {1, 2}


def test_a_stop_event_wakes_the_wait_at_once() -> None:
    live = Liveness(K)
    stop = StopEvent()
    threading.Timer(0.05, stop.set).start()
    t0 = time.monotonic()
    assert live.wait(lambda v: V1 in v.alive, 30.0, stop) is False
    assert time.monotonic() - t0 < 2.0
    assert stop._wakers == []  # unregistered after the wait


def test_a_plain_event_stops_the_wait_within_the_check_interval() -> None:
    live = Liveness(K)
    stop = threading.Event()
    stop.set()
    assert live.wait(lambda v: False, 30.0, stop) is False
    stop.clear()
    threading.Timer(0.05, stop.set).start()
    t0 = time.monotonic()
    assert live.wait(lambda v: False, 30.0, stop) is False
    assert time.monotonic() - t0 < 0.05 + STOP_CHECK_S + 1.0


def test_predicate_runs_outside_the_lock() -> None:
    """A predicate that itself takes the tracker's lock from another thread cannot deadlock."""
    live = Liveness(K)
    seen_in_other_thread = []

    def pred(v: object) -> bool:
        t = threading.Thread(target=lambda: seen_in_other_thread.append(live.alive))
        t.start()
        t.join(5.0)
        return not t.is_alive()

    assert live.wait(pred, 1.0)
    assert seen_in_other_thread == [frozenset()]


def test_wait_seen_runs_check_and_propagates_its_exception() -> None:
    live = Liveness(K)
    calls = []

    def check() -> None:
        calls.append(1)
        if len(calls) == 2:
            raise RuntimeError("vehicle-1 died")

    with pytest.raises(RuntimeError, match="died"):
        live.wait_seen({V1}, 30.0, check, check_every=0.01)
    assert len(calls) == 2
    # seen once is enough, even when gone since
    live.update(V1, True)
    live.update(V1, False)
    assert live.wait_seen({V1}, 0.0)
    assert live.wait_seen({V1, V2}, 0.05, check_every=0.01) is False


def test_wait_seen_stops_on_the_stop_event() -> None:
    live = Liveness(K)
    stop = StopEvent()
    threading.Timer(0.05, stop.set).start()
    t0 = time.monotonic()
    assert live.wait_seen({V1}, 30.0, lambda: None, check_every=10.0, stop=stop) is False
    assert time.monotonic() - t0 < 2.0


def test_wait_for_a_real_token() -> None:
    """wait_for over Zenoh (a peer session alone, no router): a token declared before the call
    counts; an absent one times out."""
    import zenoh

    from cpf.network.liveness import wait_for

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    with zenoh.open(conf) as session:
        token = session.liveliness().declare_token(V1)
        try:
            assert wait_for(session, V1, 10.0)
            assert wait_for(session, K.alive_of(Role.VEHICLE), 10.0)
            assert not wait_for(session, V2, 0.2)
        finally:
            token.undeclare()
