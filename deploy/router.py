"""A host's plain Zenoh router in a fleet across several hosts.

``python -m cpf.deploy.router --run-dir BUNDLE`` (a supervisord program of ``cpf host`` on
every host but the shim's): opens one session in router mode from ``BUNDLE/router.json5``
(:func:`cpf.network.zenoh_config.host_router_config_dict`): it listens on 127.0.0.1 for
the host's own processes, checks their passwords and confines each to its own keys (the
fleet ACL), and connects to the shim's router with its link password, retrying until it
answers.  It routes and does nothing else; SIGTERM or SIGINT close it (exit 0).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from cpf.rundir import exit_process

#: Exit status when the configuration cannot be read or Zenoh refuses it.
EXIT_CONFIG = 2


def main(run_dir: Path) -> int:
    import zenoh

    from cpf.deploy.bundle import ROUTER_FILE

    path = run_dir / ROUTER_FILE
    try:
        cfg = zenoh.Config.from_json5(path.read_text())
        endpoints = json.loads(path.read_text())["connect"]["endpoints"]
    except (OSError, ValueError, KeyError, zenoh.ZError) as exc:
        print(f"router: error: {path}: {exc}", file=sys.stderr, flush=True)
        return EXIT_CONFIG
    # blocked before zenoh starts its threads (they inherit the mask): only sigwait
    # below receives them
    stops = {signal.SIGTERM, signal.SIGINT}
    signal.pthread_sigmask(signal.SIG_BLOCK, stops)
    with zenoh.open(cfg):
        print(f"router: up, connecting to {', '.join(endpoints)}", file=sys.stderr, flush=True)
        got = signal.sigwait(stops)
    print(f"router: closed ({signal.Signals(got).name})", file=sys.stderr, flush=True)
    return 0


def _cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cpf.deploy.router",
                                description="A host's Zenoh router (started by 'cpf host').")
    p.add_argument("--run-dir", required=True, type=Path, help="the host's bundle")
    args = p.parse_args(argv)
    import zenoh

    try:
        return main(args.run_dir)
    except zenoh.ZError as exc:
        print(f"router: error: Zenoh: {exc}", file=sys.stderr, flush=True)
        return 1


if __name__ == "__main__":
    exit_process(_cli())
