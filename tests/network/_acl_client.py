"""Zenoh client run as a subprocess by tests/network/test_zenoh_config.py.

Usage: ``python _acl_client.py PORT USER PASSWORD ACTIONS_JSON``
(``USER``/``PASSWORD`` = ``-`` for no credentials).  ``ACTIONS_JSON`` is a list
of steps executed in order:

* ``["sub", key]``          subscriber with the default FIFO handler
* ``["marker", key]``       subscriber whose first sample sets the marker event
* ``["token", key]``        liveliness token
* ``["put", key, payload]`` ``session.put`` (congestion control BLOCK)
* ``["pub", key, payload]`` declared publisher (BLOCK): wait (bounded) until it
  matches a subscriber, record the matching status, put
* ``["get", key]``          ``session.get``; record the replies
* ``["live_get", key]``     ``liveliness().get``; record the alive tokens
* ``["wait_token", key]``   wait (bounded) until a token matching key is alive
* ``["wait_marker"]``       wait (bounded) for the marker sample
* ``["wait_line"]``         block until the test writes a line on stdin
* ``["hold"]``              block until stdin is closed by the test

At the end (or at the first failure) one JSON report is printed on stdout:
``{"connected", "error", "marker", "received": {key: [[key, payload], ...]},
"matching": {key: bool}, "replies": {key: [[key, payload], ...]},
"tokens": {key: [alive keys] or bool}}``.  The FIFO
subscribers are drained with ``try_recv`` only after the marker arrived: their
channels are filled synchronously, in arrival order, by the zenoh RX thread,
so anything routed before the marker is already there.
"""

from __future__ import annotations

import json
import sys
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from cpf.network.liveness import wait_for
from cpf.network.zenoh_config import client_config

WAIT_S = 10.0


def _set_when_matching(event: threading.Event) -> Callable[[zenoh.MatchingStatus], None]:
    def callback(status: zenoh.MatchingStatus) -> None:
        if status.matching:
            event.set()

    return callback


def main(argv: list[str]) -> int:
    port, user, password, actions = int(argv[0]), argv[1], argv[2], json.loads(argv[3])
    report: dict[str, Any] = {
        "connected": False,
        "error": None,
        "marker": False,
        "received": {},
        "matching": {},
        "replies": {},
        "tokens": {},
    }
    creds = (None, None) if user == "-" else (user, password)
    try:
        session = zenoh.open(client_config(port, user=creds[0], password=creds[1]))
    except zenoh.ZError as exc:
        report["error"] = str(exc)
        print(json.dumps(report), flush=True)
        return 0
    report["connected"] = True
    fifo: dict[str, Any] = {}
    keep: list[Any] = []
    marker = threading.Event()

    def on_marker(sample: zenoh.Sample) -> None:
        report["received"].setdefault(str(sample.key_expr), []).append(
            [str(sample.key_expr), sample.payload.to_string()]
        )
        marker.set()

    try:
        for step in actions:
            op = step[0]
            if op == "sub":
                fifo[step[1]] = session.declare_subscriber(step[1])
            elif op == "marker":
                keep.append(session.declare_subscriber(step[1], on_marker))
            elif op == "token":
                keep.append(session.liveliness().declare_token(step[1]))
            elif op == "put":
                session.put(step[1], step[2], congestion_control=zenoh.CongestionControl.BLOCK)
            elif op == "pub":
                pub = session.declare_publisher(
                    step[1], congestion_control=zenoh.CongestionControl.BLOCK
                )
                matched = threading.Event()
                listener = pub.declare_matching_listener(_set_when_matching(matched))
                # stub says bool; 1.10.2 returns a MatchingStatus (always truthy)
                status: Any = pub.matching_status
                if status.matching:
                    matched.set()
                report["matching"][step[1]] = matched.wait(WAIT_S)
                listener.undeclare()
                pub.put(step[2])
                keep.append(pub)
            elif op == "get":
                replies = session.get(step[1], timeout=WAIT_S)
                report["replies"][step[1]] = [
                    [str(r.ok.key_expr), r.ok.payload.to_string()] for r in replies if r.ok
                ]
            elif op == "live_get":
                replies = session.liveliness().get(step[1], timeout=WAIT_S)
                report["tokens"][step[1]] = [str(r.ok.key_expr) for r in replies if r.ok]
            elif op == "wait_token":
                report["tokens"][step[1]] = wait_for(session, step[1], WAIT_S)
            elif op == "wait_marker":
                report["marker"] = marker.wait(WAIT_S)
            elif op == "wait_line":
                sys.stdin.readline()
            elif op == "hold":
                sys.stdin.read()
            else:
                raise ValueError(f"unknown action {op!r}")
        for key, sub in fifo.items():
            got = report["received"].setdefault(key, [])
            while (sample := sub.try_recv()) is not None:
                got.append([str(sample.key_expr), sample.payload.to_string()])
    except (zenoh.ZError, ValueError) as exc:
        report["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        session.close()
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
