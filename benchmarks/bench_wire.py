"""Wire decoding cost: each decoder's time per message on real payloads, through the
fast path of :func:`cpf.messages.parse` (numbers checked by the C parser) and, side by
side in the same run, through its strict path (a Python hook per number, what every
payload took before issue 10).

Usage::

    python benchmarks/bench_wire.py [--repeats 7] [--n 3000] [--json]

The payloads are those of a real run (``line_fleet_toml(30)``: vehicle 2's telemetry,
transmissions and lockstep acknowledgement after 30 s).  Figures: the best of
``--repeats`` timings of ``--n`` decodes each (the machine is shared: best-of and the
fast/strict ratio of one run are what to quote).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.scenarios import line_fleet_toml  # noqa: E402
from cpf import messages  # noqa: E402
from cpf.agent import AgentCore, Telemetry, Transmission  # noqa: E402
from cpf.fleet import build_fleet  # noqa: E402
from cpf.lockstep import ack_of  # noqa: E402
from cpf.scenario import parse_scenario  # noqa: E402


def payloads() -> dict[str, tuple[Callable[[bytes], Any], list[bytes]]]:
    fleet = build_fleet(parse_scenario(line_fleet_toml(30)))
    core = AgentCore(fleet.configs[2])
    outs = core.advance(30.0)
    txs = [o for o in outs if isinstance(o, Transmission)]
    tms = [messages.encode_telemetry(o) for o in outs if isinstance(o, Telemetry)]
    chis = [messages.encode_chi(messages.ChiMessage(t, time.time_ns())) for t in txs]
    ack = messages.encode_ack(ack_of(core, 3, txs))
    return {
        "telemetry": (messages.decode_telemetry, tms),
        "chi": (messages.decode_chi, chis),
        "ack": (lambda raw: messages.decode_ack(raw, 2, 3), [ack]),
    }


def best_us(fn: Callable[[bytes], Any], items: list[bytes], n: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for i in range(n):
            fn(items[i % len(items)])
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main(repeats: int, n: int, as_json: bool) -> int:
    results: dict[str, dict[str, float]] = {}
    fast_risk = messages._number_risk
    for kind, (fn, items) in payloads().items():
        row: dict[str, float] = {"bytes": float(len(items[0]))}
        for _ in range(2):  # interleaved: fast, strict, fast, strict
            for path in ("fast", "strict"):
                messages._number_risk = fast_risk if path == "fast" else (lambda d: True)
                try:
                    us = best_us(fn, items, n, repeats)
                finally:
                    messages._number_risk = fast_risk
                row[path] = min(row.get(path, float("inf")), us)
        row["ratio"] = row["strict"] / row["fast"]
        results[kind] = row
    if as_json:
        print(json.dumps(results, indent=2))
        return 0
    print(f"{'message':>10s} {'bytes':>6s} {'fast us':>8s} {'strict us':>9s} {'strict/fast':>11s}")
    for kind, r in results.items():
        print(f"{kind:>10s} {r['bytes']:6.0f} {r['fast']:8.1f} {r['strict']:9.1f} "
              f"{r['ratio']:11.2f}")
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7, help="timings per figure (best kept)")
    ap.add_argument("--n", type=int, default=3000, help="decodes per timing")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    a = ap.parse_args()
    sys.exit(main(a.repeats, a.n, a.json))
