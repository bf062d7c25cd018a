"""Mutated scenario files: load_scenario raises ScenarioError (one line) and nothing else.

A few thousand copies of scenarios/*.toml, each mutated by a seeded numpy Generator:
values replaced by huge integers, strings, tables, arrays, NaN/inf, booleans, dates or
deep nesting; keys deleted or added; tables duplicated; text truncated; random bytes
(often not UTF-8) written over or inserted. A mutation may leave the scenario valid;
what matters is that no other exception escapes and that every refusal is one line
naming a field.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cpf.errors import ScenarioError
from cpf.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
BASES = sorted((ROOT / "scenarios").glob("*.toml"))
CASES = 3000
SEED = 20240611

# --------------------------------------------------------------------------- TOML writer


def _key(k: str) -> str:
    return json.dumps(k)  # a TOML basic string is a valid (quoted) key


def _value(v: Any) -> str:
    """One TOML value; tables become inline tables (so the whole file is ``k = v`` lines)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        if v.bit_length() > 4000:  # beyond Python's int -> decimal str limit: write hex
            return ("-" if v < 0 else "") + hex(abs(v))
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, datetime.date | datetime.time):
        return v.isoformat()
    raise TypeError(type(v))  # pragma: no cover


def dumps(doc: dict[str, Any]) -> str:
    return "".join(f"{_key(k)} = {_value(v)}\n" for k, v in doc.items())


# --------------------------------------------------------------------------- mutations


def _bad_value(rng: np.random.Generator) -> Any:
    choices: list[Callable[[], Any]] = [
        lambda: 10**400,
        lambda: -(10**400),
        lambda: 2**64,
        lambda: 2**63,
        lambda: -(2**63) - 1,
        lambda: 16 ** 20_000,  # written in hex: ~24,000 decimal digits
        lambda: int(rng.integers(-5, 10)),
        lambda: 0,
        lambda: float("nan"),
        lambda: float("inf"),
        lambda: -float("inf"),
        lambda: 1e308,
        lambda: -1e308,
        lambda: 5e-324,
        lambda: -0.0,
        lambda: True,
        lambda: "",
        lambda: "x" * int(rng.integers(1, 5000)),
        lambda: "2->1,3->2," * int(rng.integers(1, 50)),
        lambda: "9" * 5000 + "->1",
        lambda: "\u00e9\u4e2d\U0001f600",
        lambda: [],
        lambda: [1, "a", {}, []],
        lambda: [float("nan")] * 3,
        lambda: [10**400, 1.0, 2.0],
        lambda: {},
        lambda: {"a": {"b": 1}},
        lambda: {"model": "normal", "mean": float("nan")},
        lambda: datetime.date(1979, 5, 27),
        lambda: datetime.datetime(1979, 5, 27, 7, 32, tzinfo=datetime.UTC),
        lambda: _nested(int(rng.integers(20, 60))),
    ]
    return choices[int(rng.integers(len(choices)))]()


def _nested(depth: int) -> Any:
    v: Any = 1
    for k in range(depth):
        v = [v] if k % 2 else {"a": v}
    return v


def _paths(doc: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every location (key or index path) in the document."""
    out: list[tuple[Any, ...]] = []
    if isinstance(doc, dict):
        items: Any = doc.items()
    else:
        items = enumerate(doc) if isinstance(doc, list) else ()
    for k, v in items:
        out.append((*prefix, k))
        out.extend(_paths(v, (*prefix, k)))
    return out


def _parent(doc: Any, path: tuple[Any, ...]) -> Any:
    for k in path[:-1]:
        doc = doc[k]
    return doc


def _mutate_doc(doc: dict[str, Any], rng: np.random.Generator) -> None:
    for _ in range(int(rng.integers(1, 4))):
        locations = _paths(doc)
        if not locations:
            return
        path = locations[int(rng.integers(len(locations)))]
        parent = _parent(doc, path)
        op = rng.random()
        if op < 0.6:
            parent[path[-1]] = _bad_value(rng)
        elif op < 0.8:
            del parent[path[-1]]
        elif op < 0.9 and isinstance(parent, dict):
            parent[f"extra{int(rng.integers(100))}"] = _bad_value(rng)
        elif isinstance(parent, list):
            parent.append(parent[path[-1]])  # e.g. a second vehicle with the same id
        else:
            parent[path[-1]] = {"nested": parent[path[-1]]}


def _mutate_text(text: str, rng: np.random.Generator) -> bytes:
    data = text.encode()
    op = rng.random()
    if op < 0.25:  # truncate
        return data[: int(rng.integers(len(data)))]
    if op < 0.5:  # overwrite a few bytes with random ones (often not UTF-8)
        buf = bytearray(data)
        for _ in range(int(rng.integers(1, 8))):
            buf[int(rng.integers(len(buf)))] = int(rng.integers(256))
        return bytes(buf)
    if op < 0.65:  # insert random bytes
        at = int(rng.integers(len(data)))
        junk = rng.integers(0, 256, int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
        return data[:at] + junk + data[at:]
    lines = text.splitlines(keepends=True)
    if op < 0.8:  # duplicate a table (header and body) or a line
        headers = [k for k, ln in enumerate(lines) if ln.startswith("[")]
        start = headers[int(rng.integers(len(headers)))] if headers else 0
        end = next((k for k in range(start + 1, len(lines)) if lines[k].startswith("[")),
                   len(lines))
        return "".join(lines[:end] + lines[start:end] + lines[end:]).encode()
    if op < 0.9:  # delete a line
        del lines[int(rng.integers(len(lines)))]
        return "".join(lines).encode()
    # deep nesting in the text itself (beyond what tomllib can recurse into)
    depth = int(rng.integers(100, 3000))
    if rng.random() < 0.5:
        return (text + "deep = " + "[" * depth + "]" * depth + "\n").encode()
    return (text + "\n[network]\n" + "x" + ".x" * depth + " = 1\n").encode()


def _mutants(rng: np.random.Generator) -> list[bytes]:
    import tomllib

    assert BASES, "no scenarios/*.toml to mutate"
    texts = [p.read_text(encoding="utf-8") for p in BASES]
    docs = [tomllib.loads(t) for t in texts]
    out: list[bytes] = []
    for _ in range(CASES):
        k = int(rng.integers(len(texts)))
        if rng.random() < 0.6:
            doc = json.loads(json.dumps(docs[k], default=str))
            _mutate_doc(doc, rng)
            out.append(dumps(doc).encode())
        else:
            out.append(_mutate_text(texts[k], rng))
    return out


# --------------------------------------------------------------------------- tests


def test_writer_round_trips_the_scenarios(tmp_path: Path) -> None:
    """The fuzzer's TOML writer is faithful: an unmutated rewrite loads to the same data."""
    import tomllib

    for base in BASES:
        doc = tomllib.loads(base.read_text(encoding="utf-8"))
        out = tmp_path / base.name
        out.write_text(dumps(doc), encoding="utf-8")
        assert tomllib.loads(out.read_text(encoding="utf-8")) == doc
        a, b = load_scenario(base), load_scenario(out)
        assert (a.topology, a.vehicles, a.network) == (b.topology, b.vehicles, b.network)


@pytest.mark.slow
def test_mutated_scenarios_raise_only_scenario_error(tmp_path: Path) -> None:
    rng = np.random.default_rng(SEED)
    mutants = _mutants(rng)
    refused = 0
    worst = 0.0
    started = time.perf_counter()
    for k, data in enumerate(mutants):
        path = tmp_path / f"m{k % 50}.toml"
        path.write_bytes(data)
        t = time.perf_counter()
        try:
            load_scenario(path)
        except ScenarioError as exc:
            refused += 1
            assert exc.field and "\n" not in str(exc), (k, str(exc)[:300])
            assert len(str(exc)) < 2000, (k, str(exc)[:300])
        except Exception as exc:  # pragma: no cover - the failure being tested for
            (tmp_path / "failing.toml").write_bytes(data)
            pytest.fail(f"mutant {k} raised {type(exc).__name__}: {str(exc)[:200]} "
                        f"(kept as {tmp_path / 'failing.toml'})")
        worst = max(worst, time.perf_counter() - t)
    elapsed = time.perf_counter() - started
    assert refused > CASES // 2  # most mutants are invalid: the test exercises refusals
    assert worst < 2.0, f"one file took {worst:.2f} s"  # bounded cost
    assert elapsed < 60.0


def test_files_that_are_not_scenarios(tmp_path: Path) -> None:
    cases: dict[str, Path] = {}
    cases["directory"] = tmp_path
    cases["missing"] = tmp_path / "missing.toml"
    (tmp_path / "latin1.toml").write_bytes("fleet = \"caf\u00e9\"\n".encode("latin-1"))
    cases["latin1"] = tmp_path / "latin1.toml"
    (tmp_path / "empty.toml").write_bytes(b"")
    cases["empty"] = tmp_path / "empty.toml"
    (tmp_path / "binary.toml").write_bytes(bytes(range(256)) * 4)
    cases["binary"] = tmp_path / "binary.toml"
    (tmp_path / "big.toml").write_bytes(b"# " + b"x" * (17 * 2**20) + b"\n")
    cases["too-big"] = tmp_path / "big.toml"
    cases["nul-in-name"] = Path(str(tmp_path / "a\0b.toml"))
    unreadable = tmp_path / "unreadable.toml"
    unreadable.write_text((ROOT / "scenarios" / "paper.toml").read_text())
    unreadable.chmod(0)
    if os.geteuid() != 0:  # root reads anything
        cases["unreadable"] = unreadable
    for name, path in cases.items():
        with pytest.raises(ScenarioError) as info:
            load_scenario(path)
        assert info.value.field in ("<file>", "<toml>", "schema"), (name, str(info.value))
        assert "\n" not in str(info.value), name
