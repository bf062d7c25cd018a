"""The fuzzer of benchmarks/fuzz.py at CI size: 10,000 hostile payloads through every
decoder of the wire (and the shim's and the logger's validation), 1,000 mutated scenario
files through the loader; zero exceptions other than the project's own errors."""

from __future__ import annotations

import sys

import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT))
from benchmarks import fuzz


@pytest.mark.slow
def test_ten_thousand_payloads_per_decoder_raise_nothing_unexpected() -> None:
    result = fuzz.fuzz_payloads(10_000, seed=20261216)
    assert set(result) >= {"chi", "telemetry", "grant", "ack", "status", "shim_ingress"}
    for name, c in result.items():
        assert c["unexpected"] == 0, (name, c)
        assert c["ok"] + c["refused"] == 10_000, (name, c)
    # the mix is hostile: nearly everything is refused by the strict decoder
    assert result["chi"]["refused"] > 9000


@pytest.mark.slow
def test_a_thousand_mutated_scenarios_raise_nothing_unexpected() -> None:
    c = fuzz.fuzz_scenarios(1000, seed=20261216)
    assert c["unexpected"] == 0 and c["ok"] + c["refused"] == 1000, c
    assert c["refused"] > 500


def test_the_fast_decoding_path_agrees_with_the_strict_one(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """cpf.messages.parse decodes most payloads without per-number hooks (issue 10);
    every fuzzed payload (the benchmark's generator: random bytes, mutated valid
    messages, deep nesting, huge numbers) must give the very same object, or an error
    of the very same reason, as the strict number-by-number path."""
    import numpy as np

    from cpf import messages
    from cpf.errors import MessageError

    def outcome(raw: bytes) -> tuple[str, object]:
        try:
            return ("ok", messages.parse(raw, max_bytes=1 << 20))
        except MessageError as exc:
            return ("error", exc.reason)

    corpus = [
        *fuzz.payloads(np.random.default_rng(7), 4000),
        b'{"v":1,"x":' + b"9" * 19 + b"}", b'{"v":1,"x":' + b"9" * 20 + b"}",
        b'{"v":1,"x":1e308}', b'{"v":1,"x":1e309}', b'{"v":1,"x":1.5e-400}',
        b'{"v":1,"x":-' + b"1" * 400 + b'.0}', b'{"v":1,"x":NaN}', b"[" * 100000,
        b'{"v":1,"a":[[[[[[1]]]]]]}', b'{"v":1,"a":[[[[[1]]]]]}', b'{"v":1,"s":"[[[[[[["}',
    ]
    fast = [outcome(raw) for raw in corpus]
    monkeypatch.setattr(messages, "_number_risk", lambda data: True)
    strict = [outcome(raw) for raw in corpus]
    assert fast == strict
    kinds = {o[0] for o in fast}
    assert kinds == {"ok", "error"}  # the corpus exercises both outcomes
