"""Zenoh configuration of the fleet: router, clients, credentials and ACL.

Pure builders of ``zenoh.Config`` objects (eclipse-zenoh 1.10, Python API)
plus two small session helpers.  Everything below was verified on this
project's pinned eclipse-zenoh 1.10.2 (experiments and
``tests/network/test_zenoh_config.py``), against the zenoh sources
(``zenoh/src/net/routing/interceptor/access_control.rs``,
``commons/zenoh-config/src/lib.rs``, ``.../ext/auth/usrpwd.rs``) and the
manual pages "Access Control" and "User-Password authentication".

Topology
--------
* The shim opens ONE session with ``mode: "router"`` listening on
  ``tcp/127.0.0.1:<port>``; every other process opens ``mode: "client"`` with
  that single ``connect`` endpoint.  Scouting is off everywhere
  (``scouting.multicast.enabled = false``, ``scouting.gossip.enabled =
  false``), so the router is the only route between processes.  Shared memory
  is disabled too: all traffic is loopback TCP.
* Port 0 works: ``listen: tcp/127.0.0.1:0`` binds an ephemeral port.  The bound
  port is only visible through the admin space, which a Python session has OFF
  by default (``adminspace.enabled = false``): with ``adminspace=True`` the
  reply to ``session.get("@/<zid>/router")`` is JSON whose ``"locators"`` is
  ``["tcp/127.0.0.1:<port>"]`` (see :func:`router_bound_port`).  A launcher
  that must write the port into other processes' configuration before they
  start uses :func:`free_tcp_port` instead (bind-then-close; racy in theory).
* ``zenoh.open`` of the router takes about 0.5 s (1.10.2, even with port 0);
  ``zenoh.open`` of a client returns once the transport to the router is up.
  It raises ``zenoh.ZError("Unable to connect to any of [...]")`` at once when
  no router listens or when authentication fails (clients have
  ``exit_on_failure`` true by default).  After a transport loss a client
  reconnects by itself (about 1 s later); its declarations are replayed but
  what was published meanwhile is lost.

Authentication (usrpwd)
-----------------------
* Router: ``transport.auth.usrpwd.dictionary_file = <path>``; the file holds one
  ``user:password`` per line (split at the first ``:``, both sides trimmed,
  empty user or password is a config error).  :func:`write_credentials_file`.
* Client: ``transport.auth.usrpwd.user`` and ``.password`` (set both or none).
* The router then refuses, during the handshake, a wrong password, an unknown
  user AND a client that presents no credentials: the client's
  ``zenoh.open`` raises ``zenoh.ZError`` immediately.  The password never
  crosses the wire (HMAC of a nonce); there is no encryption.

Access control (``access_control``)
-----------------------------------
JSON structure (serde, ``deny_unknown_fields``)::

    access_control: {
      enabled: true,
      default_permission: "deny",            // "allow" | "deny"
      rules: [{id, permission, flows: ["ingress"|"egress"], messages: [...],
               key_exprs: [...]}],
      subjects: [{id, usernames: [...]}],   // also interfaces, cert_common_names,
                                            // link_protocols, zids
      policies: [{id?, rules: [rule ids], subjects: [subject ids]}],
    }

* ``messages``: ``put``, ``delete``, ``declare_subscriber``, ``query``,
  ``declare_queryable``, ``reply``, ``liveliness_token``,
  ``declare_liveliness_subscriber``, ``liveliness_query`` (:class:`AclMessage`).
* Rules are evaluated in the router per remote transport: ``ingress`` = a
  message the client sends to the router, ``egress`` = a message the router
  sends to the client.  The key expression of the message must be INCLUDED in
  one of the rule's ``key_exprs`` (a subscriber on ``a/*`` is not allowed by a
  rule on ``a/1``).  Explicit deny > explicit allow > ``default_permission``.
* The router's own session (the shim, same process) is a local face, not a
  transport: no ACL applies to it.  It may publish, subscribe and query
  everything; only what leaves towards a client passes that client's egress
  rules.
* What each action needs (all verified):

  - publish: ingress ``put`` on the key.  A DECLARED publisher
    (``declare_publisher``) of a client also needs egress ``declare_subscriber``
    on the key expression of the matching subscribers (e.g. the shim's
    ``cpf/F/**``): the router answers the publisher's interest with those
    declarations and, if they are filtered, the client believes nobody
    listens and silently stops sending (``matching_status`` false).
    ``session.put`` does not depend on it.
  - receive: ingress ``declare_subscriber`` on the subscriber's key expression
    and egress ``put`` on the published keys.
  - query: ingress ``query`` and egress ``reply``; a declared querier also
    needs egress ``declare_queryable`` (same mechanism as publishers).
  - liveliness: declaring a token is ingress ``liveliness_token``; observing
    tokens is ingress ``declare_liveliness_subscriber`` (subscriber) or
    ``liveliness_query`` (``liveliness().get``) plus egress
    ``liveliness_token`` on the tokens' keys.
* A denied message is dropped silently: ``put`` returns normally, a denied
  subscriber is declared locally and never receives anything, a denied token is
  invisible, a denied ``get`` returns at once with no reply.  The client has no way to learn it;
  the router logs it only at TRACE level:
  ``RUST_LOG=zenoh::net::routing::interceptor::access_control=trace`` gives
  ``<zid> on ...Username(vehicle-1)... is unauthorized to Put (ingress) on
  cpf/F/vehicle/2/chi`` (``zenoh.init_log_from_env_or`` must be called).
* A transport whose username matches no subject gets ``default_permission``
  (deny): it connects but can do nothing.

Ordering (the basis of the tests' marker technique)
---------------------------------------------------
Messages of one session with the same priority and congestion control travel
FIFO over the single TCP link and are filtered and routed by the router in
arrival order; a message dropped by the ACL does not delay the next.  So if a
client puts a forbidden sample and then an allowed marker, once the marker
reaches a subscriber the forbidden one would already have reached it.  Caveat
of zenoh-python 1.10: each Python *callback* runs in its own thread
(``pyo3-closure``) fed by a queue, so order is only preserved within one
subscriber; across subscribers use the default FIFO handler (``try_recv``),
whose channel is filled synchronously in arrival order.

Liveliness (readiness without sleeps)
-------------------------------------
``session.liveliness().declare_token(k)`` announces ``k`` while the session
lives; ``liveliness().declare_subscriber(k, cb, history=True)`` gets a
``SampleKind.PUT`` for tokens already alive and for new ones, and
``SampleKind.DELETE`` when a token is undeclared, its session closes or its
transport is lost (a reconnecting client re-declares its tokens: PUT again).
Declarations of one client are processed in order, so a client that declares
its subscribers and THEN its token is fully subscribed once the token is seen
(:func:`cpf.network.liveness.wait_for`, used both by the router and by clients).
``liveliness().get(k, timeout=...)`` returns the alive tokens; it is reliable
from the router's own session, but from a CLIENT session that has (or had) a
liveliness subscriber intersecting ``k`` it returned no token in about half of
the runs on one CPU (1.10.2): in clients, wait with a subscriber, not a get.

Congestion control, express, reliability
----------------------------------------
* ``CongestionControl.DROP`` (default for put): when a transmission queue is
  full the sample is dropped after ``transport.link.tx.queue.congestion_control
  .drop.wait_before_drop`` (1000 us).  With a slow subscriber on the router
  about two thirds of a burst of 3000 x 20 kB were dropped; the survivors
  arrive in order.  Neither side is told: count drops at the receiver from
  gaps in a per-sender sequence number (the messages' ``seq``).
* ``CongestionControl.BLOCK``: ``put`` waits for room, nothing is lost (3000 of
  3000 above) -- but if the queue stays stuck longer than
  ``...congestion_control.block.wait_before_close`` (5 s by default) the sender
  logs "Unable to push non droppable network message ... Closing transport!"
  and closes the transport, losing what was queued (the client reconnects).  A
  slow receiver therefore back-pressures the router path it hangs on.
* ``express=True`` sends without waiting to fill a batch (lower latency);
  express samples still arrived in order (verified under a DROP burst).
* ``Reliability`` (unstable in the Python API) defaults to RELIABLE; it was
  not exercised: over TCP the losses observed only came from congestion DROP
  or a closed transport.
* Declared publishers/queriers: ``declare_matching_listener`` reports the
  matching status; ``Publisher.matching_status`` returns a ``MatchingStatus``
  object (test ``.matching``; the stub's ``bool`` is wrong, the object is
  always truthy).

Shutdown
--------
Open sessions in ``try``/``finally: session.close()``; closing undeclares
everything (the router sees the tokens' DELETE) and still delivers what was
put just before.  Never ``fork`` after ``zenoh.open`` (a forked child gets
none of the runtime's threads): start other processes with ``subprocess``
(fork+exec of a fresh interpreter) and let each open its own session.
"""

from __future__ import annotations

import enum
import json
import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from cpf.errors import CpfError, MessageError
from cpf.messages import LIMITS, Keys, Role, user_name

LOOPBACK = "127.0.0.1"
"""The only interface the fleet listens on and connects to."""

LOGGER_USER = user_name(Role.LOGGER)
OPERATOR_USER = user_name(Role.OPERATOR)
"""Default Zenoh user names of the logger and of operator commands."""

_FLEET_RE = re.compile(r"^[A-Za-z0-9_-]+$")
_USER_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


class ZenohConfigError(CpfError):
    """A Zenoh configuration cannot be built from the given parameters."""


class AclMessage(enum.Enum):
    """Message kinds an ACL rule can filter (zenoh-config ``AclMessage``)."""

    PUT = "put"
    DELETE = "delete"
    DECLARE_SUBSCRIBER = "declare_subscriber"
    QUERY = "query"
    DECLARE_QUERYABLE = "declare_queryable"
    REPLY = "reply"
    LIVELINESS_TOKEN = "liveliness_token"
    DECLARE_LIVELINESS_SUBSCRIBER = "declare_liveliness_subscriber"
    LIVELINESS_QUERY = "liveliness_query"


class AclFlow(enum.Enum):
    """Direction seen from the router: from the client (ingress) or to it (egress)."""

    INGRESS = "ingress"
    EGRESS = "egress"


class AclPermission(enum.Enum):
    """Outcome of a rule; the fleet ACL only allows (default: deny)."""

    ALLOW = "allow"
    DENY = "deny"


@dataclass(frozen=True)
class AclRule:
    """One permission of one authenticated user.

    The user ``username`` may (or, with ``DENY``, may not) exchange the
    ``messages`` whose key expression is included in one of ``key_exprs``,
    in the given ``flows``.
    """

    username: str
    messages: tuple[AclMessage, ...]
    key_exprs: tuple[str, ...]
    flows: tuple[AclFlow, ...] = (AclFlow.INGRESS,)
    permission: AclPermission = AclPermission.ALLOW

    def __post_init__(self) -> None:
        _check_user(self.username)
        if not self.messages or not self.key_exprs or not self.flows:
            raise ZenohConfigError(f"ACL rule for {self.username!r}: empty messages/keys/flows")
        for k in self.key_exprs:
            _check_key_expr(k)


# --------------------------------------------------------------------------- keys


def fleet_keys(fleet: str) -> Keys:
    """The key space of ``fleet`` (:class:`cpf.messages.Keys`); ZenohConfigError if the
    name is not one key chunk of ``[A-Za-z0-9_-]``."""
    try:
        return Keys(fleet)
    except MessageError as exc:
        raise ZenohConfigError(exc.detail) from None


# --------------------------------------------------------------------------- ACL


def vehicle_rules(fleet: str, vehicle_id: int,
                  direct_from: Sequence[int] = ()) -> tuple[AclRule, ...]:
    """The rules of vehicle i (user ``vehicle-{i}``): its own keys and nothing else.

    ``direct_from``: the senders j whose ``vehicle/{j}/chi`` it may also subscribe to and
    receive (realtime direct edges, :meth:`cpf.fleet.Fleet.direct_sources`); nothing else
    of theirs.

    Publish only ``vehicle/{i}/chi``, ``vehicle/{i}/state`` and
    ``vehicle/{i}/heartbeat``; subscribe only
    to ``vehicle/{i}/inbox`` and ``topology``; answer the lockstep grants (a
    queryable on its own inbox: ingress declare_queryable and reply, egress
    query); declare the token ``alive/vehicle/{i}``; observe the shim's tokens
    ``alive/shim/**``.  Egress ``declare_subscriber`` on ``cpf/F/**`` only lets
    the router tell the vehicle that its publications have subscribers (needed
    by declared publishers); it grants no data.
    """
    k = fleet_keys(fleet)
    u = user_name(Role.VEHICLE, _check_id(vehicle_id))
    own_inbox = (k.inbox(vehicle_id),)
    inbox = (k.inbox(vehicle_id), k.topology)
    shim_alive = k.alive_of(Role.SHIM)
    ing, eg = (AclFlow.INGRESS,), (AclFlow.EGRESS,)
    m = AclMessage
    heard = tuple(k.chi(_check_id(j)) for j in direct_from if j != vehicle_id)
    return (
        AclRule(u, (m.PUT,), (k.chi(vehicle_id), k.state(vehicle_id),
                              k.heartbeat(vehicle_id)), ing),
        AclRule(u, (m.DECLARE_SUBSCRIBER,), inbox + heard, ing),
        AclRule(u, (m.PUT,), inbox + heard, eg),
        AclRule(u, (m.DECLARE_QUERYABLE, m.REPLY), own_inbox, ing),
        AclRule(u, (m.QUERY,), own_inbox, eg),
        AclRule(u, (m.LIVELINESS_TOKEN,), (k.alive(Role.VEHICLE, vehicle_id),), ing),
        AclRule(u, (m.DECLARE_LIVELINESS_SUBSCRIBER, m.LIVELINESS_QUERY), (shim_alive,), ing),
        AclRule(u, (m.LIVELINESS_TOKEN,), (shim_alive,), eg),
        AclRule(u, (m.DECLARE_SUBSCRIBER,), (k.everything,), eg),
    )


def logger_rules(fleet: str, *, username: str = LOGGER_USER) -> tuple[AclRule, ...]:
    """The logger: subscribe to ``cpf/F/**``, watch ``alive/**``, token ``alive/logger/0``,
    put its end-of-trace message on ``logger/status``."""
    k = fleet_keys(fleet)
    ing, eg = (AclFlow.INGRESS,), (AclFlow.EGRESS,)
    m = AclMessage
    everything, alive = (k.everything,), (k.alive_of(),)
    return (
        AclRule(username, (m.DECLARE_SUBSCRIBER,), everything, ing),
        AclRule(username, (m.PUT, m.DELETE), everything, eg),
        AclRule(username, (m.LIVELINESS_TOKEN,), (k.alive(Role.LOGGER, 0),), ing),
        AclRule(username, (m.PUT,), (k.logger_status,), ing),
        AclRule(username, (m.DECLARE_LIVELINESS_SUBSCRIBER, m.LIVELINESS_QUERY), alive, ing),
        AclRule(username, (m.LIVELINESS_TOKEN,), alive, eg),
    )


def operator_rules(fleet: str, *, username: str = OPERATOR_USER) -> tuple[AclRule, ...]:
    """Operator commands: put/query on ``cpf/F/control/**`` and get the replies.

    Also: tokens ``alive/operator/*`` (several commands may run at once),
    observing ``alive/**``, and the egress declarations that declared
    publishers/queriers on ``control/**`` need to see the shim.
    """
    k = fleet_keys(fleet)
    ing, eg = (AclFlow.INGRESS,), (AclFlow.EGRESS,)
    m = AclMessage
    control, alive = (f"{k.prefix}/control/**",), (k.alive_of(),)
    return (
        AclRule(username, (m.PUT, m.QUERY), control, ing),
        AclRule(username, (m.REPLY,), control, eg),
        AclRule(username, (m.DECLARE_SUBSCRIBER, m.DECLARE_QUERYABLE), (k.everything,), eg),
        AclRule(username, (m.LIVELINESS_TOKEN,), (f"{k.prefix}/alive/{Role.OPERATOR.value}/*",),
                ing),
        AclRule(username, (m.DECLARE_LIVELINESS_SUBSCRIBER, m.LIVELINESS_QUERY), alive, ing),
        AclRule(username, (m.LIVELINESS_TOKEN,), alive, eg),
    )


def fleet_acl(
    fleet: str,
    vehicle_ids: Sequence[int],
    *,
    logger_user: str | None = LOGGER_USER,
    operator_user: str | None = OPERATOR_USER,
    extra_rules: Sequence[AclRule] = (),
    direct: Mapping[int, Sequence[int]] | None = None,
) -> tuple[AclRule, ...]:
    """All ACL rules of a fleet: vehicles, logger, operator, then ``extra_rules``.

    ``direct``: receiver -> the senders whose chi it may subscribe to (realtime direct
    edges, :meth:`cpf.fleet.Fleet.direct_sources`); None or absent: none.

    ``logger_user``/``operator_user`` = None leaves that role out (its user then
    matches no subject and is denied everything).  The shim needs no rule: its
    session lives in the router process.
    """
    if len(set(vehicle_ids)) != len(vehicle_ids):
        raise ZenohConfigError(f"duplicate vehicle ids in {list(vehicle_ids)}")
    rules: list[AclRule] = []
    for i in vehicle_ids:
        rules.extend(vehicle_rules(fleet, i, () if direct is None else direct.get(i, ())))
    if logger_user is not None:
        rules.extend(logger_rules(fleet, username=logger_user))
    if operator_user is not None:
        rules.extend(operator_rules(fleet, username=operator_user))
    rules.extend(extra_rules)
    return tuple(rules)


def access_control_section(
    rules: Sequence[AclRule], *, default_permission: AclPermission = AclPermission.DENY
) -> dict[str, Any]:
    """The ``access_control`` JSON object: one subject and one policy per user."""
    users = list(dict.fromkeys(r.username for r in rules))
    json_rules: list[dict[str, Any]] = []
    rule_ids: dict[str, list[str]] = {u: [] for u in users}
    for n, r in enumerate(rules):
        rid = f"r{n}:{r.username}"
        rule_ids[r.username].append(rid)
        json_rules.append(
            {
                "id": rid,
                "permission": r.permission.value,
                "flows": [f.value for f in r.flows],
                "messages": [m.value for m in r.messages],
                "key_exprs": list(r.key_exprs),
            }
        )
    return {
        "enabled": True,
        "default_permission": default_permission.value,
        "rules": json_rules,
        "subjects": [{"id": f"user:{u}", "usernames": [u]} for u in users],
        "policies": [
            {"id": f"policy:{u}", "rules": rule_ids[u], "subjects": [f"user:{u}"]} for u in users
        ],
    }


# --------------------------------------------------------------------------- configs


def _scouting_off() -> dict[str, Any]:
    # delay 0: with scouting off there is nothing to wait for; the default makes a
    # router's zenoh.open take 500 ms (measured on 1.10.2).
    return {"delay": 0, "multicast": {"enabled": False}, "gossip": {"enabled": False}}


def router_config_dict(
    listen_port: int,
    *,
    credentials_file: str | os.PathLike[str] | None,
    acl: Sequence[AclRule] | None,
    adminspace: bool = False,
) -> dict[str, Any]:
    """JSON of the shim's router session (see :func:`router_config`)."""
    _check_port(listen_port, allow_zero=True)
    if acl is not None and credentials_file is None:
        raise ZenohConfigError("an ACL on user names needs a credentials file (usrpwd)")
    cfg: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": [f"tcp/{LOOPBACK}:{listen_port}"]},
        "connect": {"endpoints": []},
        "scouting": _scouting_off(),
        "adminspace": {"enabled": adminspace},
        "transport": {"shared_memory": {"enabled": False}},
    }
    if credentials_file is not None:
        cfg["transport"]["auth"] = {
            "usrpwd": {"dictionary_file": str(Path(credentials_file).resolve())}
        }
    if acl is not None:
        cfg["access_control"] = access_control_section(acl)
        cfg["low_pass_filter"] = [chi_size_filter()]
    return cfg


#: A chi larger than this (bytes) never leaves a router towards its local clients: it is
#: far over the chi limit (every receiver refuses it), and with direct edges vehicles
#: subscribe to each other's chi.  The router's own session (the shim) and the links
#: between routers are not filtered, so the shim still sees and records it.
CHI_EGRESS_LIMIT = 2 * LIMITS.chi
#: The interface of the fleet's client links (they all connect to 127.0.0.1).
LOOPBACK_INTERFACE = "lo"


def chi_size_filter() -> dict[str, Any]:
    """Zenoh's low-pass filter (verified on 1.10: the router's own subscribers still get
    the message, a client on the filtered interface does not): egress puts on every
    vehicle's chi key over CHI_EGRESS_LIMIT, on the loopback links only."""
    return {"id": "chi-size", "interfaces": [LOOPBACK_INTERFACE], "flows": ["egress"],
            "messages": ["put"], "key_exprs": ["cpf/*/vehicle/*/chi"],
            "size_limit": CHI_EGRESS_LIMIT}


def router_config(
    listen_port: int,
    *,
    credentials_file: str | os.PathLike[str] | None,
    acl: Sequence[AclRule] | None,
    adminspace: bool = False,
) -> zenoh.Config:
    """Config of the shim's session: a router on ``tcp/127.0.0.1:listen_port``.

    Args:
        listen_port: TCP port, 0 for an ephemeral one (then pass
            ``adminspace=True`` and read it with :func:`router_bound_port`).
        credentials_file: usrpwd dictionary (:func:`write_credentials_file`);
            None accepts any client without authentication.
        acl: rules (e.g. :func:`fleet_acl`), enforced with default deny; None
            disables access control (everything allowed).  Requires
            ``credentials_file``.
        adminspace: serve the ``@/<zid>/**`` admin space to the local session.
    """
    return _to_config(
        router_config_dict(
            listen_port, credentials_file=credentials_file, acl=acl, adminspace=adminspace
        )
    )


#: A waiting client's connection retries (Zenoh's own): first after 20 ms, then 1.5 times
#: longer each time, at most 100 ms apart.
_CONNECT_RETRY = {"period_init_ms": 20, "period_max_ms": 100, "period_increase_factor": 1.5}


def client_config_dict(
    router_port: int, *, user: str | None, password: str | None, wait_s: float | None = None
) -> dict[str, Any]:
    """JSON of a fleet client session (see :func:`client_config`)."""
    _check_port(router_port, allow_zero=False)
    if (user is None) != (password is None):
        raise ZenohConfigError("user and password must be given together")
    connect: dict[str, Any] = {"endpoints": [f"tcp/{LOOPBACK}:{router_port}"]}
    if wait_s is not None:
        if not 0.0 < wait_s <= 3600.0:
            raise ZenohConfigError(f"wait_s {wait_s!r} must lie in (0, 3600] s")
        connect.update(timeout_ms=int(wait_s * 1000), exit_on_failure=True,
                       retry=dict(_CONNECT_RETRY))
    cfg: dict[str, Any] = {
        "mode": "client",
        "connect": connect,
        "listen": {"endpoints": []},
        "scouting": _scouting_off(),
        "transport": {"shared_memory": {"enabled": False}},
    }
    if user is not None and password is not None:
        _check_user(user)
        _check_password(password)
        cfg["transport"]["auth"] = {"usrpwd": {"user": user, "password": password}}
    return cfg


def client_config(router_port: int, *, user: str | None, password: str | None,
                  wait_s: float | None = None) -> zenoh.Config:
    """Config of a client that talks only to the router on ``127.0.0.1:router_port``.

    ``wait_s``: ``zenoh.open`` waits up to that long (s) for the router to listen, Zenoh
    retrying the connection itself; None: it fails at once when nobody listens."""
    return _to_config(client_config_dict(router_port, user=user, password=password,
                                         wait_s=wait_s))


def _to_config(cfg: Mapping[str, Any]) -> zenoh.Config:
    try:
        return zenoh.Config.from_json5(json.dumps(cfg))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"zenoh rejected the configuration: {exc}") from None


# --------------------------------------------------------------------------- credentials


def generate_credentials(
    usernames: Iterable[str], *, token_hex: Callable[[int], str] | None = None
) -> dict[str, str]:
    """A fresh random password per user: ``token_hex(16)`` (128 bits, hex).

    ``token_hex`` defaults to :func:`secrets.token_hex` (OS entropy); pass
    another ``nbytes -> str`` function only in tests.
    """
    if token_hex is None:
        import secrets  # here, not at module level: a vehicle imports this module

        token_hex = secrets.token_hex
    creds: dict[str, str] = {}
    for u in usernames:
        _check_user(u)
        if u in creds:
            raise ZenohConfigError(f"duplicate user {u!r}")
        pw = token_hex(16)
        _check_password(pw)
        creds[u] = pw
    return creds


def credentials_text(credentials: Mapping[str, str]) -> str:
    """The usrpwd dictionary: one ``user:password`` line per user."""
    lines = []
    for u, pw in credentials.items():
        _check_user(u)
        _check_password(pw)
        lines.append(f"{u}:{pw}\n")
    return "".join(lines)


def write_credentials_file(credentials: Mapping[str, str], path: str | os.PathLike[str]) -> Path:
    """Write the router's usrpwd dictionary (mode 0600) and return its path."""
    text = credentials_text(credentials)
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    return p


# --------------------------------------------------------------------------- helpers


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (bind to 0, close)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        port: int = s.getsockname()[1]
        return port


def router_bound_port(session: zenoh.Session, *, timeout: float = 5.0) -> int:
    """The TCP port a router session (opened with ``adminspace=True``) listens on."""
    replies = session.get(f"@/{session.zid()}/router", timeout=timeout)
    for reply in replies:
        sample = reply.ok
        if sample is None:
            continue
        info = json.loads(sample.payload.to_string())
        for loc in info.get("locators", []):
            m = re.fullmatch(r"tcp/(?:[0-9.]+|\[[0-9a-f:]+\]):(\d+)", loc)
            if m:
                return int(m.group(1))
    raise ZenohConfigError("router admin space gave no tcp locator (adminspace disabled?)")


# --------------------------------------------------------------------------- checks


def _check_id(ident: int) -> int:
    if isinstance(ident, bool) or not isinstance(ident, int) or ident < 0:
        raise ZenohConfigError(f"id {ident!r} must be a non-negative integer")
    return ident


def _check_port(port: int, *, allow_zero: bool) -> None:
    lo = 0 if allow_zero else 1
    if isinstance(port, bool) or not isinstance(port, int) or not lo <= port < 65536:
        raise ZenohConfigError(f"port {port!r} out of range [{lo}, 65535]")


def _check_user(user: str) -> None:
    if not _USER_RE.match(user):
        raise ZenohConfigError(f"user name {user!r} must match [A-Za-z0-9_.-]+")


def _check_password(password: str) -> None:
    if not password or password != password.strip() or any(c in password for c in "\r\n"):
        raise ZenohConfigError("password must be non-empty, single-line, without edge spaces")


def _check_key_expr(key_expr: str) -> None:
    try:
        canon = str(zenoh.KeyExpr.autocanonize(key_expr))
    except zenoh.ZError as exc:
        raise ZenohConfigError(f"invalid key expression {key_expr!r}: {exc}") from None
    if canon != key_expr:
        raise ZenohConfigError(f"key expression {key_expr!r} is not canonical ({canon!r})")


# --------------------------------------------------------------------------- several hosts
#
# One router per host (docs/hosts.md).  The shim's session is the router of the
# coordinating host; it listens on 127.0.0.1 for its local clients and on the host's
# address for the other hosts' routers.  Every other host runs a plain router that listens
# on 127.0.0.1 only and connects to the shim's router (a star: the shim is the only path
# between vehicles, so links between the other routers would carry nothing).  Verified on
# 1.10.2 (tests/multihost): usrpwd authenticates a router link like a client (the
# connecting router presents ``user``/``password``, the shim's router checks its
# dictionary), and the ACL applies per transport, router links included.

#: Lease (ms) of every transport of a multi-host router: a link silent this long is
#: closed, and its liveliness tokens deleted (a host that vanishes without closing its
#: TCP connection is noticed within it; a killed router closes its connection at once).
HOST_LEASE_MS = 1500
#: Keep-alive messages per lease (zenoh's default is 4).
HOST_KEEP_ALIVE = 4
#: Batches per priority queue of a multi-host router's transports (zenoh allows 1..16).
HOST_QUEUE_BATCHES = 16


def link_user(host: str) -> str:
    """Zenoh user name the router of ``host`` authenticates its link with."""
    user = f"router-{host}"
    _check_user(user)
    return user


def link_rules(rules: Sequence[AclRule], username: str) -> tuple[AclRule, ...]:
    """The rules of a router link: the union of the rules of the users behind it,
    given to the link's user.  The shim's router thus confines a whole host to what its
    own processes may do, whatever that host's router lets through."""
    return tuple(AclRule(username, r.messages, r.key_exprs, r.flows, r.permission)
                 for r in rules)


def uplink_policy(fleet: str, shim_zid: str) -> dict[str, Any]:
    """ACL entries (rules, subjects, policies to append) for a host router's link to the
    shim's router, identified by its Zenoh id: everything of the fleet's key space, both
    ways (the shim's router already confines every process behind it)."""
    if not re.fullmatch(r"[1-9a-f][0-9a-f]{0,31}", shim_zid):
        raise ZenohConfigError(f"Zenoh id {shim_zid!r} must be 1-32 lower-case hex digits, "
                               "not starting with 0")
    k = fleet_keys(fleet)
    return {
        "rules": [{"id": "uplink", "permission": "allow", "flows": ["ingress", "egress"],
                   "messages": [m.value for m in AclMessage], "key_exprs": [k.everything]}],
        "subjects": [{"id": "shim-router", "zids": [shim_zid]}],
        "policies": [{"id": "policy:uplink", "rules": ["uplink"], "subjects": ["shim-router"]}],
    }


def host_router_config_dict(
    *,
    local_port: int,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    credentials_file: str | os.PathLike[str],
    acl: Sequence[AclRule],
    zid: str | None = None,
    link_auth: tuple[str, str] | None = None,
    uplink: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """JSON of one host's router in a multi-host fleet.

    Args:
        local_port: port on 127.0.0.1 for the host's own clients.
        listen: further endpoints (``tcp/<address>:<port>``) for the other routers.
        connect: the routers this one connects to (retried until they answer).
        credentials_file: the usrpwd dictionary of everyone who connects to it.
        acl: the rules of its local clients and of the links it accepts.
        zid: its Zenoh id (hex); the shim's router has a fixed one, so the others can name
            its link in their ACL.
        link_auth: (user, password) it presents when it connects to another router.
        uplink: :func:`uplink_policy` for the link it opens to the shim's router.
    """
    cfg = router_config_dict(local_port, credentials_file=credentials_file, acl=acl)
    for ep in (*listen, *connect):
        if not re.fullmatch(r"tcp/[0-9.]+:\d{1,5}", ep):
            raise ZenohConfigError(f"endpoint {ep!r} is not tcp/<IPv4>:<port>")
    cfg["listen"]["endpoints"] += list(listen)
    cfg["connect"]["endpoints"] = list(connect)
    if zid is not None:
        if not re.fullmatch(r"[1-9a-f][0-9a-f]{0,31}", zid):
            raise ZenohConfigError(f"Zenoh id {zid!r} must be 1-32 lower-case hex digits, "
                                   "not starting with 0")
        cfg["id"] = zid
    if link_auth is not None:
        _check_user(link_auth[0])
        _check_password(link_auth[1])
        cfg["transport"]["auth"]["usrpwd"].update(user=link_auth[0], password=link_auth[1])
    cfg["transport"]["link"] = {"tx": {
        "lease": HOST_LEASE_MS, "keep_alive": HOST_KEEP_ALIVE,
        # a router link carries the traffic of every process of a host: deeper queues than
        # a client's (zenoh's default is 2 batches per priority), so that a burst of BLOCK
        # samples (telemetry) does not crowd out the DROP ones (heartbeats)
        "queue": {"size": {p: HOST_QUEUE_BATCHES for p in ("data_high", "data", "data_low")}}}}
    if uplink is not None:
        ac = cfg["access_control"]
        for part in ("rules", "subjects", "policies"):
            ac[part] = ac[part] + list(uplink[part])
    return cfg
