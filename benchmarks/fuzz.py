"""Fuzz every decoder of the wire and the scenario loader; print counts by outcome.

    python3 benchmarks/fuzz.py                      # 100,000 payloads per decoder, 5,000 files
    python3 benchmarks/fuzz.py --payloads 10000 --files 1000 --json

Payloads (seeded ``numpy.random.Generator``): random bytes, valid messages of every kind
mutated byte-wise (flips, insertions, deletions, splices of JSON punctuation), valid
objects with fields replaced by values of other types (huge integers, 1e999, NaN,
strings, lists, objects, booleans, null), deep nesting, oversized payloads.  Each goes
through every decoder of :mod:`cpf.messages`, the shim's :class:`Ingress` and the
logger's :func:`validate`.  Scenario files: ``scenarios/*.toml`` mutated line-wise
(values replaced by huge numbers, wrong types, tables; lines deleted, duplicated or
truncated; random bytes) and loaded with :func:`cpf.scenario.load_scenario`.

Outcomes: ``ok`` (accepted), ``refused`` (the project's own error: MessageError,
ScenarioError), ``unexpected`` (any other exception: a defect, printed with its
payload).  Exit status 1 when anything was unexpected.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

Decoder = Callable[[bytes], object]


def _valid_payloads() -> list[bytes]:
    """One valid payload of every message kind."""
    from cpf.agent import Delivery, Telemetry, TopologySwitch, Transmission
    from cpf.messages import (
        Ack,
        ChiMessage,
        End,
        Grant,
        Heartbeat,
        InboxBatch,
        NetEvent,
        Outcome,
        RejectRecord,
        RunState,
        RunStatus,
        Start,
        TopologyAnnouncement,
        TopologyReply,
        TopologyRequest,
        encode_ack,
        encode_chi,
        encode_grant,
        encode_heartbeat,
        encode_inbox,
        encode_net_event,
        encode_net_events,
        encode_reject,
        encode_status,
        encode_telemetry,
        encode_topology,
        encode_topology_reply,
        encode_topology_request,
    )

    tx = Transmission(src=1, seq=3, t=30.0, chi=1.5)
    dl = Delivery(t_deliver=30.0, src=1, chi=1.5, t_send=30.0, seq=3)
    sw = TopologySwitch(t_effective=40.0, version=2, neighbors=(1, 3), kc=0.05)
    tm = Telemetry(vehicle_id=1, seq=7, t=30.0, update=True, xi=1.0, chi=1.5, phi=0.0,
                   phi_dot=0.0, chi_hat=((2, 1.0),), topology_version=1,
                   eta=(1.0, 2.0, 0.1), nu=(1.0, 0.0, 0.0), tau=(1.0, 0.0, 0.0), gamma=1.0,
                   pf_error=0.1, zeta=0.0, v_d=1.0, z1=(0.0, 0.0, 0.0), z2=(0.0, 0.0, 0.0),
                   V=0.0)
    ann = TopologyAnnouncement(version=1, t_effective=0.0, ids=(1, 2, 3),
                               edges=((2, 1), (3, 2), (1, 3)), h=10.0, kc=0.69,
                               Kc=(0.07, 0.07, 0.07), rho=0.5)
    return [
        encode_chi(ChiMessage(tx)), encode_chi(ChiMessage(tx, wall_ns=1_700_000_000)),
        encode_telemetry(tm), encode_heartbeat(Heartbeat(1, 9, 30.0, 1_700_000_000)),
        encode_inbox(dl), encode_inbox(sw), encode_inbox(Start(1.7e9, 0.0, 30.0)),
        encode_inbox(End(300.0)), encode_inbox(InboxBatch((dl, sw, dl))),
        encode_grant(Grant(n=3, T=30.0, final=False, deliveries=(dl,), switches=(sw,))),
        encode_ack(Ack(vid=1, n=3, t=30.0, next_send=40.0, state_seq=7, chi_seq=3,
                       transmissions=(tx,), p=(1.0, 2.0), p_send=(1.0, 2.0))),
        encode_net_event(NetEvent(seq=0, src=1, dst=2, tx_seq=3, t_send=30.0,
                                  outcome=Outcome.DELIVERED, t_deliver=30.0, delay=0.0)),
        encode_net_events([encode_net_event(NetEvent(
            seq=k, src=1, dst=2, tx_seq=3, t_send=30.0, outcome=Outcome.DROPPED,
            reason="loss", range_m=10.0, p_loss=0.5)) for k in range(3)]),
        encode_topology(ann),
        encode_status(RunStatus(state=RunState.ENDED, t=300.0, versions=(ann,),
                                expected={"cpf/F/net/event": 3}, faults=("x",))),
        encode_reject(RejectRecord(t=1.0, key="cpf/F/vehicle/1/chi", reason="json",
                                   detail="d")),
        encode_topology_request(TopologyRequest(family="random", p=0.5, seed=1)),
        encode_topology_reply(TopologyReply(accepted=True, version=2, t_effective=50.0,
                                            rho=0.5, Kc=(0.1,), edges="2->1")),
    ]


def decoders() -> dict[str, Decoder]:
    """Every decoder of the wire, the shim's ingress and the logger's validation."""
    from cpf import messages as m
    from cpf.fleet import build_fleet
    from cpf.network.ingress import Bounds, Ingress, RejectLog
    from cpf.recorder.logger import validate
    from cpf.scenario import load_scenario

    fleet = build_fleet(load_scenario(ROOT / "scenarios" / "paper.toml"))
    keys = m.Keys("F")
    ingress = Ingress(keys, Bounds.of(fleet.configs, fleet.t_end), RejectLog(lambda r: None))
    logger_ingress = Ingress(keys, Bounds.of(fleet.configs, fleet.t_end),
                             RejectLog(lambda r: None))

    def shim(raw: bytes) -> object:
        for key in (keys.chi(1), keys.state(1), keys.heartbeat(1)):
            ingress.accept(key, raw, 30.0)  # never raises: refusals are counted
        return None

    def logger(raw: bytes) -> object:
        for key in (keys.chi(1), keys.state(1), keys.net_event, keys.net_status,
                    keys.topology, keys.inbox(2), keys.net_reject):
            try:
                validate(keys, key, raw, logger_ingress)
            except m.MessageError:
                pass
        return None

    return {
        "chi": lambda b: m.decode_chi(b, key_id=1),
        "telemetry": lambda b: m.decode_telemetry(b, key_id=1),
        "heartbeat": lambda b: m.decode_heartbeat(b, key_id=1),
        "inbox": m.decode_inbox,
        "grant": m.decode_grant,
        "ack": lambda b: m.decode_ack(b, 1, 3),
        "net_event": m.decode_net_event,
        "net_event_batch": m.split_net_events,
        "topology": m.decode_topology,
        "status": m.decode_status,
        "reject": m.decode_reject,
        "topology_request": m.decode_topology_request,
        "topology_reply": m.decode_topology_reply,
        "shim_ingress": shim,
        "logger_validate": logger,
    }


_WEIRD_VALUES: list[Any] = [
    10**400, -(10**30), 1e308, -0.0, "x" * 50, "", [], {}, [1, [2, [3]]], {"a": {"b": 1}},
    True, False, None, 2**63, -1, 0.5, [None] * 5, "NaN",
]
_PUNCT = list(b'[]{}",:0123456789eE-+.tnfrualsNI\\')


def _replace_field(rng: np.random.Generator, payload: bytes) -> bytes:
    obj = json.loads(payload)
    if not obj:
        return payload
    k = list(obj)[int(rng.integers(len(obj)))]
    obj[k] = _WEIRD_VALUES[int(rng.integers(len(_WEIRD_VALUES)))]
    text = json.dumps(obj)  # NaN/Infinity allowed here on purpose
    if rng.random() < 0.2:
        text = text.replace("0.5", "NaN", 1).replace("1e+308", "1e999", 1)
    return text.encode()


def _mutate_bytes(rng: np.random.Generator, payload: bytes) -> bytes:
    data = bytearray(payload)
    for _ in range(int(rng.integers(1, 6))):
        if not data:
            break
        pos = int(rng.integers(len(data)))
        op = int(rng.integers(4))
        if op == 0:
            data[pos] = int(rng.integers(256))
        elif op == 1:
            del data[pos]
        elif op == 2:
            data[pos:pos] = bytes(int(x) for x in rng.choice(_PUNCT, int(rng.integers(1, 5))))
        else:
            n = int(rng.integers(1, 20))
            data[pos:pos + n] = b""
    return bytes(data)


def payloads(rng: np.random.Generator, n: int) -> list[bytes]:
    """``n`` hostile payloads, a seeded mix of the generators above."""
    valid = _valid_payloads()
    out = []
    for i in range(n):
        kind = i % 6
        seed = valid[int(rng.integers(len(valid)))]
        if kind == 0:
            out.append(bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8)))
        elif kind in (1, 2):
            out.append(_mutate_bytes(rng, seed))
        elif kind == 3:
            out.append(_replace_field(rng, seed))
        elif kind == 4:
            depth = int(rng.integers(5, 3000))
            inner = b'{"v":1,"a":' + b"[" * depth + b"]" * depth + b"}"
            out.append(inner if rng.random() < 0.5 else b"[" * depth)
        else:
            digits = int(rng.integers(18, 500))
            out.append(b'{"v":1,"id":1,"seq":' + b"9" * digits + b',"t":0.0,"chi":0.0}')
    return out


def fuzz_payloads(n: int, seed: int) -> dict[str, Counter[str]]:
    """Every decoder on the same ``n`` payloads; outcomes per decoder."""
    from cpf.errors import MessageError

    rng = np.random.default_rng(seed)
    cases = payloads(rng, n)
    result: dict[str, Counter[str]] = {}
    for name, dec in decoders().items():
        c: Counter[str] = Counter()
        for raw in cases:
            try:
                dec(raw)
                c["ok"] += 1
            except MessageError:
                c["refused"] += 1
            except Exception as exc:
                c["unexpected"] += 1
                print(f"UNEXPECTED {name}: {type(exc).__name__}: {exc}: {raw[:120]!r}",
                      file=sys.stderr)
        result[name] = c
    return result


def _mutate_toml(rng: np.random.Generator, text: str) -> bytes:
    lines = text.splitlines()
    for _ in range(int(rng.integers(1, 4))):
        if not lines:
            break
        i = int(rng.integers(len(lines)))
        op = int(rng.integers(7))
        line = lines[i]
        if op == 0 and "=" in line:
            key = line.split("=", 1)[0]
            val = ["9" * int(rng.integers(19, 600)), "-1e999", "nan", "inf", '"x"', "[]",
                   "{}", "[[1], [2]]", "true", "{ a = 1 }", "1e308", "-0", "0x7fffffffffff"]
            lines[i] = f"{key}= {val[int(rng.integers(len(val)))]}"
        elif op == 1:
            del lines[i]
        elif op == 2:
            lines.insert(i, line)
        elif op == 3:
            lines[i] = line[: int(rng.integers(len(line) + 1))]
        elif op == 4:
            lines.insert(i, "[" * int(rng.integers(1, 300)))
        elif op == 5:
            lines[i] = line.replace("1", "-1", 1).replace("0.", "-0.", 1)
        else:
            return ("\n".join(lines).encode()
                    + bytes(rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8)))
    return "\n".join(lines).encode()


def fuzz_scenarios(n: int, seed: int) -> Counter[str]:
    """``n`` mutated copies of ``scenarios/*.toml`` through the loader."""
    from cpf.errors import ScenarioError
    from cpf.scenario import load_scenario

    rng = np.random.default_rng(seed)
    sources = [p.read_text() for p in sorted((ROOT / "scenarios").glob("*.toml"))]
    c: Counter[str] = Counter()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fuzz.toml"
        for _ in range(n):
            path.write_bytes(_mutate_toml(rng, sources[int(rng.integers(len(sources)))]))
            try:
                load_scenario(path)
                c["ok"] += 1
            except ScenarioError:
                c["refused"] += 1
            except Exception as exc:
                c["unexpected"] += 1
                print(f"UNEXPECTED scenario: {type(exc).__name__}: {exc}", file=sys.stderr)
    return c


def main(payload_count: int, file_count: int, seed: int, as_json: bool) -> int:
    t0 = time.perf_counter()
    per_decoder = fuzz_payloads(payload_count, seed)
    t1 = time.perf_counter()
    files = fuzz_scenarios(file_count, seed)
    t2 = time.perf_counter()
    unexpected = sum(c["unexpected"] for c in per_decoder.values()) + files["unexpected"]
    if as_json:
        print(json.dumps({"payloads": payload_count, "files": file_count, "seed": seed,
                          "decoders": {k: dict(v) for k, v in per_decoder.items()},
                          "scenarios": dict(files), "unexpected": unexpected,
                          "payload_s": round(t1 - t0, 3), "scenario_s": round(t2 - t1, 3)},
                         sort_keys=True))
    else:
        print(f"{payload_count} payloads per decoder ({t1 - t0:.1f} s), "
              f"{file_count} scenario files ({t2 - t1:.1f} s), seed {seed}")
        print(f"{'decoder':18s} {'ok':>8s} {'refused':>8s} {'unexpected':>10s}")
        for name, c in per_decoder.items():
            print(f"{name:18s} {c['ok']:8d} {c['refused']:8d} {c['unexpected']:10d}")
        print(f"{'scenario files':18s} {files['ok']:8d} {files['refused']:8d} "
              f"{files['unexpected']:10d}")
        rate = payload_count * len(per_decoder) / max(t1 - t0, 1e-9)
        print(f"{unexpected} unexpected; {rate:,.0f} decodes/s")
    return 1 if unexpected else 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description="Fuzz the wire decoders and the scenario loader "
                                "(counts by outcome; exit 1 if anything unexpected).")
    p.add_argument("--payloads", type=int, default=100_000,
                   help="payloads per decoder (default 100000)")
    p.add_argument("--files", type=int, default=5000,
                   help="mutated scenario files (default 5000)")
    p.add_argument("--seed", type=int, default=20261216, help="seed of the generator")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    a = p.parse_args()
    sys.exit(main(a.payloads, a.files, a.seed, a.json))
