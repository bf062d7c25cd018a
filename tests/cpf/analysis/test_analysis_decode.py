"""Bulk field extraction: every tier gives exactly what json.loads gives."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cpf.agent import Telemetry
from cpf.analysis.decode import Block, Field, FieldType, decode_fields
from cpf.messages import encode_telemetry

FIELDS = (
    Field("chi", "chi", FieldType.FLOAT),
    Field("phi", "phi", FieldType.FLOAT),
    Field("pf_error", "pf_error", FieldType.OPT_FLOAT),
    Field("x", "eta", FieldType.FLOAT, 0),
    Field("y", "eta", FieldType.FLOAT, 1),
    Field("update", "update", FieldType.BOOL),
    Field("seq", "seq", FieldType.INT),
)
BLOCK = Block(("xi", "chi", "phi", "phi_dot", "pf_error"), frozenset({"xi", "phi_dot"}))


def _states(rng: np.random.Generator, n: int, virtual_every: int = 0) -> list[bytes]:
    out = []
    for k in range(n):
        virtual = virtual_every and k % virtual_every == 0
        x = rng.normal(size=3) * 10.0 ** rng.integers(-8, 4)
        v3 = (float(x[0]), float(x[1]), float(x[2]))
        tm = Telemetry(
            vehicle_id=1 + k % 3,
            seq=k + 1,
            t=k * 0.5,
            update=bool(k % 4 == 0),
            xi=float(rng.normal()),
            chi=float(rng.normal() * 1e-12),
            phi=float(rng.normal()),
            phi_dot=0.0,
            chi_hat=((2, 1.5),),
            topology_version=0,
            eta=None if virtual else v3,
            nu=None if virtual else v3,
            tau=None if virtual else v3,
            gamma=None if virtual else 1.0,
            pf_error=None if virtual else float(abs(rng.normal())),
            zeta=None if virtual else 0.0,
            v_d=None if virtual else 1.0,
            z1=None if virtual else v3,
            z2=None if virtual else v3,
            V=None if virtual else 2.0,
        )
        out.append(encode_telemetry(tm))
    return out


def _expected(payloads: list[bytes]) -> dict[str, list[object]]:
    out: dict[str, list[object]] = {f.name: [] for f in FIELDS}
    for p in payloads:
        o = json.loads(p)
        for f in FIELDS:
            v = o[f.key]
            if f.element is not None:
                v = math.nan if v is None else v[f.element]
            elif v is None:
                v = math.nan
            out[f.name].append(v)
    return out


def _assert_same(dec_cols: dict[str, np.ndarray], want: dict[str, list[object]]) -> None:
    for name, vals in want.items():
        got = dec_cols[name].tolist()
        assert len(got) == len(vals)
        for a, b in zip(got, vals, strict=True):
            assert a == b or (isinstance(a, float) and isinstance(b, float)
                              and math.isnan(a) and math.isnan(b)), name


def test_block_tier_on_canonical_states() -> None:
    p = _states(np.random.default_rng(1), 200, virtual_every=7)
    d = decode_fields(p, FIELDS, (BLOCK,))
    assert d.tier == "block" and d.rejected == {}
    _assert_same(d.columns, _expected(p))


def test_fields_tier_on_reordered_keys_and_whitespace() -> None:
    rng = np.random.default_rng(2)
    p = []
    for raw in _states(rng, 120):
        o = json.loads(raw)
        keys = list(o)
        rng.shuffle(keys)
        p.append(json.dumps({k: o[k] for k in keys}, indent=1).encode())  # spaces, newlines
    d = decode_fields(p, FIELDS, (BLOCK,))
    assert d.tier == "fields"
    _assert_same(d.columns, _expected(p))


def test_json_tier_rejects_bad_messages_and_keeps_the_rest() -> None:
    p = _states(np.random.default_rng(3), 100)
    bad = {
        10: b"{not json",
        20: b"[1, 2]",
        30: p[30].replace(b'"chi":', b'"chj":'),  # missing field
        40: p[40]
        .replace(b'"update":false', b'"update":0')
        .replace(b'"update":true', b'"update":1'),
    }
    mixed = [bad.get(k, x) for k, x in enumerate(p)]
    d = decode_fields(mixed, FIELDS, (BLOCK,))
    assert d.tier == "json"
    assert d.rejected == {"json": 1, "type": 2, "missing": 1}
    assert d.kept.tolist() == [k for k in range(100) if k not in bad]
    _assert_same(d.columns, _expected([p[k] for k in d.kept.tolist()]))


@pytest.mark.parametrize("number", [b"01", b"1.", b"+1", b".5", b"1e", b"--1"])
def test_non_json_numbers_are_not_accepted_by_the_fast_tiers(number: bytes) -> None:
    """json.loads rejects these; so must the pattern tiers (strict column validation)."""
    p = _states(np.random.default_rng(4), 80)
    p[50] = p[50].replace(b'"phi":', b'"phi":' + number + b',"phi_old":', 1)
    with pytest.raises(ValueError):
        json.loads(p[50])
    d = decode_fields(p, FIELDS, (BLOCK,))
    assert d.tier == "json" and d.rejected == {"json": 1}


def test_in_buffer_search_counts_per_buffer() -> None:
    """In buffer mode a block must match exactly the selected messages of each buffer."""
    p = _states(np.random.default_rng(5), 90)
    bufs = [(b"\x00".join(p[:50]), 50), (b"\x00".join(p[50:]), 40)]
    d = decode_fields(p, FIELDS[:3], (BLOCK,), buffers=bufs)
    assert d.tier == "block"
    want = {k: v for k, v in _expected(p).items() if k in ("chi", "phi", "pf_error")}
    _assert_same(d.columns, want)
    # a foreign state in a buffer breaks the count: the decoder must not use the buffers
    bufs_bad = [(bufs[0][0] + b"\x00" + p[0], 50), bufs[1]]
    d2 = decode_fields(p, FIELDS[:3], (BLOCK,), buffers=bufs_bad)
    assert d2.tier == "fields"
    _assert_same(d2.columns, want)


def test_strings_and_nulls() -> None:
    fields = (
        Field("reason", "reason", FieldType.OPT_STR),
        Field("d", "delay", FieldType.OPT_FLOAT),
    )
    p = [
        json.dumps(
            {
                "v": 1,
                "reason": None if k % 3 else f"loss {k}",
                "delay": None if k % 3 == 0 else k * 0.1,
            }
        ).encode()
        for k in range(100)
    ]
    d = decode_fields(p, fields)
    assert d.tier == "fields"
    assert d.columns["reason"].tolist() == [None if k % 3 else f"loss {k}" for k in range(100)]
    dl = d.columns["d"]
    assert np.isnan(dl[::3]).all() and dl[1] == 0.1
