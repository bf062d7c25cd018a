"""Operator commands: short-lived Zenoh clients talking to a running shim's control plane.

``cpf topology set [--fleet F] (--edges "2->1,..." | --family ring [--leader I])``
asks the shim of fleet F for a new topology.  The shim validates it (known
vehicles, a globally reachable vertex), designs the gains (SOCP (15)) and answers
accept -- with the version and the update instant from which it holds, at which
every agent switches -- or reject with the reason; the command then exits 1 and
prints the reason.  ``cpf topology show [--fleet F]`` prints the shim's status.

The fleet is found as by every fleet command (``--fleet F``, ``--run-dir DIR``, or the
only fleet that is up; see :mod:`cpf.deploy.fleetctl`) through its run directory, which
holds the router port and the operator's password.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import IO, Any

from cpf.errors import CpfError, MessageError
from cpf.messages import (
    STATUS_REQUEST,
    Keys,
    Role,
    RunStatus,
    TopologyReply,
    TopologyRequest,
    decode_status,
    decode_topology_reply,
    encode_topology_request,
    status_obj,
    user_name,
)
from cpf.rundir import RunDirError, RunInfo, read_secret

#: Wall seconds to wait for the shim's answer.
REPLY_TIMEOUT_S = 60.0
EXIT_OK, EXIT_REJECTED, EXIT_BAD_INPUT, EXIT_UNREACHABLE = 0, 1, 2, 3


EXIT_CODES = (" Exit codes: 0 accepted/answered, 1 rejected by the shim (the reason is "
              "printed), 2 bad arguments or unknown fleet, 3 the shim does not answer.")


class OperatorError(CpfError):
    """The fleet cannot be reached or answered nonsense."""


def find_run(fleet: str | None, run_dir: str | None, root: Path) -> RunInfo:
    """The run of ``--fleet``/``--run-dir``, or the only fleet up under ``root``
    (:func:`cpf.deploy.fleetctl.resolve_run`, the rule of every fleet command)."""
    from cpf.deploy.fleetctl import FleetNotFound, resolve_run

    try:
        return RunInfo.load(resolve_run(fleet, run_dir, root))
    except FleetNotFound as exc:
        raise OperatorError(str(exc)) from None


def _root(args: argparse.Namespace) -> Path:
    from cpf.deploy.fleetctl import default_root

    return default_root(args.runs_dir)


def query(info: RunInfo, key: str, payload: bytes) -> bytes:
    """One query to ``key`` of the run's shim; the payload of its first answer."""
    import zenoh

    from cpf.network.zenoh_config import client_config

    user = user_name(Role.OPERATOR)
    cfg = client_config(info.router_port, user=user, password=read_secret(info, user))
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise OperatorError(f"cannot reach the shim of {info.fleet} at "
                            f"{info.router_endpoint}: {exc}") from None
    try:
        replies = list(session.get(key, payload=payload, timeout=REPLY_TIMEOUT_S))
    finally:
        session.close()
    for r in replies:
        if r.ok is not None:
            return bytes(r.ok.payload.to_bytes())
    raise OperatorError(f"no answer from the shim of {info.fleet} "
                        f"({len(replies)} replies, none usable; is the fleet running?)")


def request_topology(info: RunInfo, req: TopologyRequest) -> TopologyReply:
    """Ask the shim of the run for a new topology; its (decoded) answer."""
    raw = query(info, Keys(info.fleet).control_topology, encode_topology_request(req))
    try:
        return decode_topology_reply(raw)
    except MessageError as exc:
        raise OperatorError(f"the shim's answer is not a topology reply: {exc}") from None


def request_status(info: RunInfo) -> RunStatus:
    """The shim's status (its answer to ``control/status``)."""
    raw = query(info, Keys(info.fleet).control_status, STATUS_REQUEST)
    try:
        return decode_status(raw)
    except MessageError as exc:
        raise OperatorError(f"the shim's answer is not a status: {exc}") from None


def topology_set(args: argparse.Namespace, out: IO[str], err: IO[str]) -> int:
    if (args.edges is None) == (args.family is None):
        print("cpf topology set: error: give exactly one of --edges or --family", file=err)
        return EXIT_BAD_INPUT
    if args.edges is not None:
        req = TopologyRequest(edges=args.edges)
    else:
        req = TopologyRequest(family=args.family, leader=args.leader, p=args.p, seed=args.seed)
    try:
        info = find_run(args.fleet, args.run_dir, _root(args))
    except (OperatorError, RunDirError, MessageError) as exc:
        print(f"cpf topology set: error: {exc}", file=err)
        return EXIT_BAD_INPUT
    try:
        ans = request_topology(info, req)
    except (OperatorError, RunDirError) as exc:
        print(f"cpf topology set: error: {exc}", file=err)
        return EXIT_UNREACHABLE
    if ans.accepted:
        print(f"accepted: topology version {ans.version} ({ans.edges}) holds from "
              f"t = {ans.t_effective} s; rho(E11) = {ans.rho}", file=out)
        if args.json:
            print(json.dumps(reply_obj(ans), sort_keys=True), file=out)
        return EXIT_OK
    print(f"cpf topology set: rejected: {ans.reason or 'no reason given'}", file=err)
    return EXIT_REJECTED


def reply_obj(ans: TopologyReply) -> dict[str, Any]:
    """The answer as the JSON object ``--json`` prints."""
    return {"accepted": ans.accepted, "reason": ans.reason, "version": ans.version,
            "t_effective": ans.t_effective, "rho": ans.rho, "Kc": list(ans.Kc),
            "edges": ans.edges}


def topology_show(args: argparse.Namespace, out: IO[str], err: IO[str]) -> int:
    try:
        info = find_run(args.fleet, args.run_dir, _root(args))
    except (OperatorError, RunDirError, MessageError) as exc:
        print(f"cpf topology show: error: {exc}", file=err)
        return EXIT_BAD_INPUT
    try:
        st = request_status(info)
    except (OperatorError, RunDirError) as exc:
        print(f"cpf topology show: error: {exc}", file=err)
        return EXIT_UNREACHABLE
    print(json.dumps(status_obj(st), indent=2, sort_keys=True), file=out)
    return EXIT_OK


def _run(args: argparse.Namespace) -> int:
    fn = topology_set if args.action == "set" else topology_show
    return fn(args, sys.stdout, sys.stderr)


def add_parsers(sub: Any) -> None:
    from cpf.deploy.cli import add_fleet_options

    p = sub.add_parser(
        "topology",
        help="change or show the topology of a running fleet",
        description=(__doc__.split("\n\n")[1] if __doc__ else "") + EXIT_CODES,
    )
    acts = p.add_subparsers(dest="action", metavar="ACTION")
    acts.required = True
    for name, helptext in (("set", "request a new topology (exit 1 when the shim rejects it)"),
                           ("show", "print the shim's status and topology versions")):
        q = acts.add_parser(name, help=helptext, description=helptext + "." + EXIT_CODES)
        add_fleet_options(q)
        if name == "set":
            q.add_argument("--edges", metavar="EDGES",
                           help='edges "j->i,..." (vehicle i receives from j)')
            q.add_argument("--family", metavar="FAMILY",
                           help="ring, biring, chain, star, complete or random")
            q.add_argument("--leader", type=int, metavar="ID", help="leader for --family star")
            q.add_argument("--p", type=float, help="edge probability for --family random")
            q.add_argument("--seed", type=int, help="seed for --family random")
            q.add_argument("--json", action="store_true", help="also print the answer as JSON")
        q.set_defaults(func=_run)
