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
