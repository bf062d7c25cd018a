"""A fleet across several hosts: ``cpf deploy render``, ``cpf host``, ``cpf lab``, and
``cpf run --hosts`` (see docs/hosts.md).

* ``cpf deploy render SCENARIO HOSTS.toml --out DIR`` writes one bundle per host
  (:mod:`cpf.deploy.bundle`); a user copies ``DIR/<host>`` to that machine;
* ``cpf host DIR/<host>`` runs that host's part under its own supervisord and waits: on
  the shim's host it drives the run (shim, logger, waits for every host's processes),
  elsewhere it starts the host's router and then its vehicles;
* ``cpf lab up|down LAB.toml`` makes or removes the network namespaces standing in for
  the hosts on one machine (:mod:`cpf.deploy.lab`);
* ``cpf run SCENARIO --hosts LAB.toml --out x.mcap`` renders the bundles into the run
  directory, brings the lab up if it is not (and down again afterwards), runs ``cpf host``
  in each namespace (``ip netns exec``) and returns the shim's host's exit status, or 1
  if another host failed.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from cpf.errors import CpfError, ScenarioError

#: Wall seconds the other hosts may run on after the shim's host has finished (their
#: vehicles end when the shim announces the end; beyond this they are stopped).
LINGER_S = 30.0
#: Wall seconds a host's ``cpf host`` may take to exit after SIGTERM before SIGKILL.
HOST_STOP_S = 10.0


def _fail(cmd: str, msg: str) -> int:
    print(f"cpf {cmd}: error: {msg}", file=sys.stderr)
    return 2


def _load_hosts(cmd: str, path: str) -> Any:
    from cpf.deploy.hosts import load_hosts

    try:
        return load_hosts(path)
    except ScenarioError as exc:
        _fail(cmd, f"{path}: {exc}")
        return None


# --------------------------------------------------------------------------- deploy render


def cmd_render(args: argparse.Namespace) -> int:
    from cpf.deploy.bundle import render_bundles

    hosts = _load_hosts("deploy render", args.hosts)
    if hosts is None:
        return 2
    try:
        b = render_bundles(args.scenario, hosts, args.out)
    except ScenarioError as exc:
        return _fail("deploy render", f"{args.scenario}: {exc}")
    except (CpfError, OSError) as exc:
        return _fail("deploy render", str(exc))
    for name, d in b.hosts.items():
        role = " (shim: run it last, it drives the run)" if name == b.coordinator else ""
        print(f"{name}: {d}{role}")
    print(f"fleet {b.fleet}: copy each folder to its host and run 'cpf host <folder>' there")
    return 0


# --------------------------------------------------------------------------- host


def run_host(bundle: str | Path, *, progress: IO[str] | None = None,
             report: IO[str] | None = None) -> int:
    """``cpf host BUNDLE``: this host's part of the run, until it ends (exit code)."""
    from cpf.deploy.bundle import install
    from cpf.deploy.launcher import launch

    inst = install(bundle)
    return launch(inst.info, detach=False, progress=progress, report=report, host=inst)


def cmd_host(args: argparse.Namespace) -> int:
    try:
        return run_host(args.bundle)
    except ScenarioError as exc:
        return _fail("host", f"{args.bundle}: {exc}")
    except (CpfError, OSError) as exc:
        return _fail("host", str(exc))


# --------------------------------------------------------------------------- lab


def cmd_lab(args: argparse.Namespace) -> int:
    from cpf.deploy.lab import LabError, lab_down, lab_up

    hosts = _load_hosts(f"lab {args.action}", args.hosts)
    if hosts is None:
        return 2
    try:
        if args.action == "up":
            st = lab_up(hosts)
            assert hosts.lab is not None
            for h in hosts.hosts:
                print(f"{h.name}: namespace {hosts.lab.namespace(h.name)}, {h.address}"
                      f"/{hosts.lab.prefix_len} on eth0")
            print(f"lab {st.name} up: bridge {hosts.lab.bridge}; 'cpf lab down {args.hosts}' "
                  "removes it")
        else:
            for line in lab_down(hosts):
                print(f"removed {line}")
    except LabError as exc:
        print(f"cpf lab {args.action}: error: {exc}", file=sys.stderr)
        return 1
    return 0


# --------------------------------------------------------------------------- run --hosts


def _pump(stream: IO[bytes], prefix: str, sink: IO[str]) -> None:
    for raw in iter(stream.readline, b""):
        print(f"{prefix}{raw.decode(errors='replace').rstrip()}", file=sink, flush=True)


def run_on_lab(args: argparse.Namespace, *, mode: Any, speed: float, out: Path) -> int:
    """``cpf run SCENARIO --hosts LAB.toml``: every host's part in its lab namespace."""
    from cpf.deploy.bundle import render_bundles
    from cpf.deploy.lab import LabError, lab_down, lab_namespace, lab_up, read_state
    from cpf.deploy.launcher import stop_on_signals
    from cpf.deploy.programs import RUNS_DIR
    from cpf.deploy.supervision import die_with_parent
    from cpf.network.liveness import StopEvent

    hosts = _load_hosts("run", args.hosts)
    if hosts is None:
        return 2
    if hosts.lab is None:
        return _fail("run", f"--hosts {args.hosts}: no [lab] table; on real hosts run "
                            "'cpf deploy render' and 'cpf host' on each (docs/hosts.md)")
    if args.run_dir is not None:
        rd = Path(args.run_dir).resolve()
    else:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        rd = (Path.cwd() / RUNS_DIR / f"hosts-{stamp}-{secrets.token_hex(3)}").resolve()
    try:
        bundles = render_bundles(args.scenario, hosts, rd, out=out, mode=mode, speed=speed)
    except ScenarioError as exc:
        return _fail("run", f"{args.scenario}: {exc}")
    except (CpfError, OSError) as exc:
        return _fail("run", str(exc))
    made_lab = False
    try:
        if read_state(hosts.lab) is None:
            lab_up(hosts)
            made_lab = True
            print(f"lab {hosts.lab.name} up ({len(hosts.hosts)} namespaces)", file=sys.stderr)
        spaces = {h.name: lab_namespace(hosts, h.name) for h in hosts.hosts}
    except LabError as exc:
        print(f"cpf run: error: {exc}", file=sys.stderr)
        return 1
    python = sys.executable  # the venv's own (its realpath would lose the venv)
    procs: dict[str, subprocess.Popen[bytes]] = {}
    pumps: list[threading.Thread] = []
    stop = StopEvent()
    rc = 1
    try:
        with stop_on_signals(stop):
            # the other hosts first: their routers keep trying the shim's until it listens
            order = [h.name for h in hosts.hosts if h.name != hosts.shim] + [hosts.shim]
            for name in order:
                argv = ["ip", "netns", "exec", spaces[name], python, "-m", "cpf.cli", "host",
                        str(bundles.hosts[name])]
                coordinator = name == hosts.shim
                procs[name] = subprocess.Popen(
                    argv, stdin=subprocess.DEVNULL,
                    stdout=None if coordinator else subprocess.PIPE,
                    stderr=None if coordinator else subprocess.STDOUT,
                    preexec_fn=die_with_parent(), start_new_session=True)
                if not coordinator:
                    out_stream = procs[name].stdout
                    assert out_stream is not None
                    t = threading.Thread(target=_pump, args=(out_stream, f"[{name}] ",
                                                             sys.stderr), daemon=True)
                    t.start()
                    pumps.append(t)
            rc = _wait_hosts(procs, hosts.shim, stop)
    finally:
        for p in procs.values():
            _stop_host(p)
        for t in pumps:
            t.join(2.0)
        if made_lab:
            try:
                lab_down(hosts)
                print(f"lab {hosts.lab.name} down", file=sys.stderr)
            except LabError as exc:
                print(f"cpf run: error: lab down: {exc}", file=sys.stderr)
                rc = rc or 1
    return rc


def _wait_hosts(procs: dict[str, subprocess.Popen[bytes]], shim: str,
                stop: threading.Event) -> int:
    """Wait for the shim's host, then (LINGER_S at most) for the others; forward a stop
    request to all.  The shim's host's exit status, or 1 if another host failed."""
    coord = procs[shim]
    forwarded = False
    while coord.poll() is None:
        if stop.wait(0.2) and not forwarded:
            for p in procs.values():
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
            forwarded = True
    rc = coord.returncode
    # a failed shim's host ends the run: the others have nothing to wait for
    deadline = time.monotonic() + (LINGER_S if rc == 0 else 0.0)
    for name, p in procs.items():
        if name == shim:
            continue
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            if rc == 0:
                print(f"cpf run: host {name} still runs {LINGER_S:g} s after the shim's "
                      "host ended: stopping it", file=sys.stderr)
            _stop_host(p)
        if p.returncode not in (0, None) and rc == 0:
            print(f"cpf run: host {name} failed (exit {p.returncode})", file=sys.stderr)
            rc = 1
    return rc


def _stop_host(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        p.send_signal(signal.SIGTERM)
    try:
        p.wait(HOST_STOP_S)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()


# --------------------------------------------------------------------------- parsers


def add_parsers(sub: Any) -> None:
    """Add ``deploy``, ``host`` and ``lab`` to the ``cpf`` subcommands."""
    p = sub.add_parser("deploy", help="render a fleet's per-host bundles (several machines)",
                       description="Commands for a fleet across several hosts.")
    dsub = p.add_subparsers(dest="deploy_command", metavar="SUBCOMMAND")
    dsub.required = True
    r = dsub.add_parser(
        "render", help="write one folder per host of a hosts file",
        description="Write DIR/<host> for every host of HOSTS.toml: its supervisord "
                    "configuration, its router's Zenoh configuration (listen, connect, "
                    "scouting off, authentication, ACL) and only the credentials of the "
                    "processes that run there. Copy each to its host and run 'cpf host'.")
    r.add_argument("scenario", help="scenario TOML file")
    r.add_argument("hosts", help="hosts file (see deploy/lab/three-hosts.toml)")
    r.add_argument("--out", required=True, metavar="DIR", help="folder to create")
    r.set_defaults(func=cmd_render)

    p = sub.add_parser("host", help="run one host's part of a fleet (a rendered bundle)",
                       description="Run the bundle's router and processes under its own "
                                   "supervisord until the run ends; on the shim's host this "
                                   "drives the run. Ctrl-C stops this host's part.")
    p.add_argument("bundle", help="a folder written by 'cpf deploy render'")
    p.set_defaults(func=cmd_host)

    p = sub.add_parser("lab", help="network namespaces standing in for hosts (as root)",
                       description="'up' creates one network namespace per host of LAB.toml, "
                                   "joined by veth pairs to a bridge; 'down' removes exactly "
                                   "what 'up' created.")
    p.add_argument("action", choices=["up", "down"])
    p.add_argument("hosts", metavar="LAB.toml", help="hosts file with a [lab] table")
    p.set_defaults(func=cmd_lab)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="cpf", description="Fleet commands across hosts.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    add_parsers(sub)
    args = parser.parse_args(argv)
    rc: int = args.func(args)
    return rc


if __name__ == "__main__":
    sys.exit(main())
