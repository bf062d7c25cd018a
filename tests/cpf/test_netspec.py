"""cpf.netspec: the [network] table parsed into typed specs, and every kind of refusal."""

from __future__ import annotations

import re
import textwrap
import tomllib
from typing import Any

import pytest

import cpf.netspec as netspec
from cpf.errors import ScenarioError
from cpf.netspec import (
    IDEAL_NETWORK,
    CapacitySpec,
    DelayModel,
    DelaySpec,
    LinkSpec,
    LossModel,
    LossSpec,
    WindowKind,
    parse_network,
    tdma_offsets,
)

IDS = (1, 2, 3)


def parse(raw: dict[str, Any], h: float = 10.0) -> netspec.NetworkSpec:
    return parse_network(raw, ids=IDS, h=h, t0=0.0)


def docstring_example() -> dict[str, Any]:
    doc = netspec.__doc__
    assert doc is not None
    m = re.search(r"```toml\n(.*?)```", doc, re.S)
    assert m is not None
    return tomllib.loads(textwrap.dedent(m.group(1)))["network"]


def test_absent_table_is_the_ideal_network() -> None:
    spec = parse({})
    assert spec == IDEAL_NETWORK
    assert spec.is_ideal
    assert spec.link(2, 1) == LinkSpec()
    # explicitly ideal tables are ideal too
    raw = {"delay": {"model": "constant", "mean": 0.0}, "loss": {"model": "none"},
           "duplicate": {"p": 0.0}, "reorder": {"p": 0.5}, "tdma": {"slot": 1.0}}
    assert parse(raw).is_ideal
    assert not parse({"loss": {"model": "bernoulli", "p": 0.0}}).is_ideal  # a model is set


def test_docstring_example_parses() -> None:
    spec = parse(docstring_example())
    assert spec.seed == 7
    d = spec.default
    assert d.delay == DelaySpec(DelayModel.NORMAL, mean=0.5, jitter=0.1, correlation=0.25)
    assert d.loss == LossSpec(LossModel.GILBERT_ELLIOTT, p_gb=0.05, p_bg=0.5, loss_good=0.0,
                              loss_bad=1.0)
    assert d.loss.mean_burst_length == 2.0
    assert (d.duplicate, d.reorder) == (0.01, 0.02)
    assert d.capacity == CapacitySpec(bitrate=80.0, frame_bits=64, queue_limit=4, chi_bits=16,
                                      chi_range=(-50.0, 50.0))
    assert d.capacity.airtime == 64 / 80
    assert d.capacity.chi_step == 100.0 / (2**16 - 1)
    assert not d.dedicated
    assert tdma_offsets(spec, IDS, 10.0) == {1: 0.0, 2: 2.0, 3: 4.0}
    ac = spec.acoustic
    assert ac is not None and (ac.c, ac.max_range, ac.loss_at_range) == (1500.0, 2000.0, 0.5)
    l21 = spec.link(2, 1)
    assert l21.delay == DelaySpec(DelayModel.CONSTANT, mean=1.5)
    assert l21.loss == LossSpec(LossModel.BERNOULLI, p=0.2)
    assert l21.duplicate == 0.01  # inherited
    assert l21.dedicated and l21.capacity == CapacitySpec(bitrate=400.0, frame_bits=64)
    assert spec.link(1, 2) == d
    kinds = [w.kind for w in spec.windows]
    assert kinds == [WindowKind.LINK_DOWN, WindowKind.PARTITION, WindowKind.LOSS_BURST]
    down, part, burst = spec.windows
    assert down.edges == ((2, 1),) and down.affects(2, 1) and not down.affects(1, 2)
    assert part.groups == ((1, 2), (3,))
    assert part.affects(1, 3) and part.affects(3, 2) and not part.affects(2, 1)
    assert burst.edges is None and burst.p == 0.8 and burst.affects(3, 1)


def test_defaults_of_optional_keys() -> None:
    spec = parse({"loss": {"model": "gilbert-elliott", "p_gb": 0.1, "p_bg": 0.2},
                  "tdma": {"slot": 1.0}, "acoustic": {},
                  "windows": [{"kind": "loss-burst", "t_start": 0.0, "t_end": 1.0}]})
    assert (spec.default.loss.loss_good, spec.default.loss.loss_bad) == (0.0, 1.0)
    assert spec.tdma is not None
    assert (spec.tdma.guard, spec.tdma.offset, spec.tdma.order) == (0.0, 0.0, IDS)
    assert spec.acoustic == netspec.AcousticSpec(c=1500.0, max_range=None)
    assert spec.windows[0].p == 1.0 and spec.windows[0].edges is None
    assert spec.seed is None


def test_partition_unlisted_vehicles_form_one_group() -> None:
    spec = parse({"windows": [{"kind": "partition", "t_start": 0.0, "t_end": 1.0,
                               "groups": [[2]]}]})
    w = spec.windows[0]
    assert w.affects(2, 1) and w.affects(3, 2) and not w.affects(1, 3) and not w.affects(3, 1)


def test_tdma_exact_fit_accepted() -> None:
    ids = tuple(range(1, 11))
    spec = parse_network({"tdma": {"slot": 0.1}}, ids=ids, h=1.0, t0=0.0)  # 10 * 0.1 > 1.0
    assert spec.tdma is not None and spec.tdma.slot == 0.1
    with pytest.raises(ScenarioError) as info:
        tdma_offsets(spec, ids[:-1], 1.0)
    assert info.value.field == "network.tdma.order"


GE = {"model": "gilbert-elliott", "p_gb": 0.1, "p_bg": 0.2}
CAP = {"bitrate": 80.0, "frame_bits": 64}

BAD: list[tuple[str, dict[str, Any], str, str]] = [
    ("not-table", {"delay": 3}, "network.delay", "expected a table"),
    ("unknown-top", {"jitter": 0.1}, "network.jitter", "unknown key"),
    ("seed-negative", {"seed": -1}, "network.seed", "integer in [0,"),
    ("seed-float", {"seed": 1.5}, "network.seed", "integer"),
    ("delay-no-model", {"delay": {"mean": 1.0}}, "network.delay.model", "required"),
    ("delay-bad-model", {"delay": {"model": "lognormal"}}, "network.delay.model", "'pareto'"),
    ("delay-jitter-negative", {"delay": {"model": "normal", "mean": 0.5, "jitter": -0.1}},
     "network.delay.jitter", ">= 0"),
    ("delay-jitter-nan", {"delay": {"model": "normal", "mean": 0.5, "jitter": float("nan")}},
     "network.delay.jitter", "finite"),
    ("delay-jitter-inf", {"delay": {"model": "pareto", "mean": 0.5, "jitter": float("inf")}},
     "network.delay.jitter", "finite"),
    ("delay-jitter-bool", {"delay": {"model": "normal", "mean": 0.5, "jitter": True}},
     "network.delay.jitter", "expected a number, found boolean"),
    ("delay-jitter-on-constant", {"delay": {"model": "constant", "mean": 1.0, "jitter": 0.1}},
     "network.delay.jitter", "with model = 'constant'"),
    ("delay-uniform-reversed", {"delay": {"model": "uniform", "min": 0.5, "max": 0.1}},
     "network.delay.max", "max >= min"),
    ("delay-uniform-no-max", {"delay": {"model": "uniform", "min": 0.5}},
     "network.delay.max", "required"),
    ("delay-correlation-1", {"delay": {"model": "normal", "mean": 1.0, "jitter": 0.1,
                                       "correlation": 1.0}},
     "network.delay.correlation", "[0, 1)"),
    ("delay-pareto-zero-jitter", {"delay": {"model": "pareto", "mean": 1.0, "jitter": 0.0}},
     "network.delay.jitter", "> 0"),
    ("delay-negative-mean", {"delay": {"model": "constant", "mean": -1.0}},
     "network.delay.mean", ">= 0"),
    ("loss-p-above-1", {"loss": {"model": "bernoulli", "p": 1.5}}, "network.loss.p",
     "probability in [0, 1]"),
    ("loss-p-missing", {"loss": {"model": "bernoulli"}}, "network.loss.p", "required"),
    ("loss-ge-p", {"loss": {**GE, "p": 0.1}}, "network.loss.p", "unknown key"),
    ("loss-ge-p_bg-zero", {"loss": {**GE, "p_bg": 0.0}}, "network.loss.p_bg", "p_bg > 0"),
    ("loss-ge-loss_bad", {"loss": {**GE, "loss_bad": -0.1}}, "network.loss.loss_bad",
     "probability"),
    ("duplicate-bool", {"duplicate": {"p": False}}, "network.duplicate.p", "boolean"),
    ("reorder-key", {"reorder": {"p": 0.1, "gap": 5}}, "network.reorder.gap", "unknown key"),
    ("edge-override-p", {"edges": {"2->1": {"loss": {"model": "bernoulli", "p": 2.0}}}},
     'network.edges["2->1"].loss.p', "probability"),
    ("edge-override-jitter", {"edges": {"2->1": {"delay": {"model": "normal", "mean": 1.0,
                                                           "jitter": float("nan")}}}},
     'network.edges["2->1"].delay.jitter', "finite"),
    ("edge-bad-syntax", {"edges": {"2-1": {}}}, 'network.edges["2-1"]', "like"),
    ("edge-unknown-id", {"edges": {"9->1": {}}}, 'network.edges["9->1"]', "unknown vehicle id 9"),
    ("edge-self-loop", {"edges": {"1->1": {}}}, 'network.edges["1->1"]', "self-loop"),
    ("edge-twice", {"edges": {"2->1": {}, " 2 -> 1 ": {}}}, 'network.edges[" 2 -> 1 "]',
     "also given"),
    ("edge-unknown-table", {"edges": {"2->1": {"tdma": {"slot": 1.0}}}},
     'network.edges["2->1"].tdma', "unknown key"),
    ("edge-not-table", {"edges": {"2->1": 0.5}}, 'network.edges["2->1"]', "expected a table"),
    ("tdma-does-not-fit", {"tdma": {"slot": 4.0}}, "network.tdma.slot", "period h = 10.0"),
    ("tdma-offset-does-not-fit", {"tdma": {"slot": 3.0, "offset": 1.5}}, "network.tdma.slot",
     "more than the period"),
    ("tdma-guard", {"tdma": {"slot": 2.0, "guard": 2.0}}, "network.tdma.guard", "guard < slot"),
    ("tdma-slot-zero", {"tdma": {"slot": 0.0}}, "network.tdma.slot", "> 0"),
    ("tdma-slot-missing", {"tdma": {"guard": 0.1}}, "network.tdma.slot", "required"),
    ("tdma-order-missing-id", {"tdma": {"slot": 1.0, "order": [1, 2]}}, "network.tdma.order",
     "exactly once"),
    ("tdma-order-twice", {"tdma": {"slot": 1.0, "order": [1, 1, 2]}}, "network.tdma.order[1]",
     "twice"),
    ("tdma-order-unknown", {"tdma": {"slot": 1.0, "order": [4, 1, 2]}},
     "network.tdma.order[0]", "unknown vehicle id 4"),
    ("tdma-frame-too-long", {"tdma": {"slot": 1.0, "guard": 0.3}, "capacity": CAP},
     "network.capacity.frame_bits", "slot minus its guard"),
    ("tdma-edge-frame-too-long", {"tdma": {"slot": 1.0, "guard": 0.3},
                                  "edges": {"3->2": {"capacity": CAP}}},
     'network.edges["3->2"].capacity.frame_bits', "slot minus its guard"),
    ("capacity-no-frame-bits", {"capacity": {"bitrate": 80.0}}, "network.capacity.frame_bits",
     "required"),
    ("capacity-no-bitrate", {"capacity": {"frame_bits": 64}}, "network.capacity.bitrate",
     "required"),
    ("capacity-bitrate-zero", {"capacity": {"bitrate": 0.0, "frame_bits": 64}},
     "network.capacity.bitrate", "> 0"),
    ("capacity-frame-float", {"capacity": {"bitrate": 80.0, "frame_bits": 64.5}},
     "network.capacity.frame_bits", "integer"),
    ("capacity-queue-without-bitrate", {"capacity": {"queue_limit": 3}},
     "network.capacity.queue_limit", "only allowed with bitrate"),
    ("capacity-queue-negative", {"capacity": {**CAP, "queue_limit": -1}},
     "network.capacity.queue_limit", ">= 0"),
    ("chi-bits-zero", {"capacity": {"chi_bits": 0, "chi_range": [0.0, 1.0]}},
     "network.capacity.chi_bits", "in [1, 32]"),
    ("chi-bits-40", {"capacity": {"chi_bits": 40, "chi_range": [0.0, 1.0]}},
     "network.capacity.chi_bits", "in [1, 32]"),
    ("chi-bits-over-frame", {"capacity": {"bitrate": 80.0, "frame_bits": 8, "chi_bits": 16,
                                          "chi_range": [0.0, 1.0]}},
     "network.capacity.chi_bits", "frame_bits = 8"),
    ("chi-range-missing", {"capacity": {"chi_bits": 8}}, "network.capacity.chi_range",
     "required"),
    ("chi-range-reversed", {"capacity": {"chi_bits": 8, "chi_range": [1.0, -1.0]}},
     "network.capacity.chi_range[1]", "hi > lo"),
    ("chi-range-nan", {"capacity": {"chi_bits": 8, "chi_range": [float("nan"), 1.0]}},
     "network.capacity.chi_range[0]", "finite"),
    ("chi-range-length", {"capacity": {"chi_bits": 8, "chi_range": [1.0]}},
     "network.capacity.chi_range", "[lo, hi]"),
    ("chi-range-alone", {"capacity": {"chi_range": [0.0, 1.0]}}, "network.capacity.chi_range",
     "only allowed with chi_bits"),
    ("chi-both", {"capacity": {"chi_bits": 8, "chi_range": [0.0, 1.0], "chi_resolution": 0.1}},
     "network.capacity.chi_resolution", "choose one"),
    ("chi-resolution-zero", {"capacity": {"chi_resolution": 0.0}},
     "network.capacity.chi_resolution", "> 0"),
    ("acoustic-c", {"acoustic": {"c": 0.0}}, "network.acoustic.c", "in [1000, 2000]"),
    ("acoustic-loss-without-range", {"acoustic": {"loss_at_range": 0.5}},
     "network.acoustic.loss_at_range", "only allowed with max_range"),
    ("acoustic-base-loss", {"acoustic": {"base_loss": 1.2}}, "network.acoustic.base_loss",
     "probability"),
    ("acoustic-exponent", {"acoustic": {"max_range": 10.0, "loss_exponent": 0.0}},
     "network.acoustic.loss_exponent", "> 0"),
    ("acoustic-unknown", {"acoustic": {"speed": 1500.0}}, "network.acoustic.speed",
     "unknown key"),
    ("windows-not-array", {"windows": {"kind": "link-down"}}, "network.windows",
     "array of tables"),
    ("window-kind", {"windows": [{"kind": "storm", "t_start": 0.0, "t_end": 1.0}]},
     "network.windows[0].kind", "'link-down'"),
    ("window-no-kind", {"windows": [{"t_start": 0.0, "t_end": 1.0}]},
     "network.windows[0].kind", "required"),
    ("window-t-end", {"windows": [{"kind": "link-down", "t_start": 5.0, "t_end": 5.0}]},
     "network.windows[0].t_end", "t_end > t_start"),
    ("window-before-t0", {"windows": [{"kind": "link-down", "t_start": -5.0, "t_end": -1.0}]},
     "network.windows[0].t_end", "t0"),
    ("window-t-start-missing", {"windows": [{"kind": "link-down", "t_end": 1.0}]},
     "network.windows[0].t_start", "required"),
    ("window-p-on-link-down", {"windows": [{"kind": "link-down", "t_start": 0.0, "t_end": 1.0,
                                            "p": 0.5}]},
     "network.windows[0].p", "with kind = 'link-down'"),
    ("window-edges-on-partition", {"windows": [{"kind": "partition", "t_start": 0.0,
                                                "t_end": 1.0, "groups": [[1]],
                                                "edges": "2->1"}]},
     "network.windows[0].edges", "unknown key"),
    ("window-no-groups", {"windows": [{"kind": "partition", "t_start": 0.0, "t_end": 1.0}]},
     "network.windows[0].groups", "required"),
    ("window-group-twice", {"windows": [{"kind": "partition", "t_start": 0.0, "t_end": 1.0,
                                         "groups": [[1, 2], [2]]}]},
     "network.windows[0].groups[1][0]", "two groups"),
    ("window-group-empty", {"windows": [{"kind": "partition", "t_start": 0.0, "t_end": 1.0,
                                         "groups": [[1], []]}]},
     "network.windows[0].groups[1]", "non-empty"),
    ("window-group-unknown", {"windows": [{"kind": "partition", "t_start": 0.0, "t_end": 1.0,
                                           "groups": [[1, 7]]}]},
     "network.windows[0].groups[0][1]", "unknown vehicle id 7"),
    ("window-edges-bad", {"windows": [{"kind": "link-down", "t_start": 0.0, "t_end": 1.0,
                                       "edges": "2->1,2->1"}]},
     "network.windows[0].edges", "duplicate edge"),
    ("window-edges-empty", {"windows": [{"kind": "loss-burst", "t_start": 0.0, "t_end": 1.0,
                                         "edges": " "}]},
     "network.windows[0].edges", "at least one edge"),
    ("window-p", {"windows": [{"kind": "loss-burst", "t_start": 0.0, "t_end": 1.0,
                               "p": 2.0}]},
     "network.windows[0].p", "probability"),
    ("window-second", {"windows": [{"kind": "loss-burst", "t_start": 0.0, "t_end": 1.0},
                                   {"kind": "link-down", "t_start": 1.0, "t_end": "2"}]},
     "network.windows[1].t_end", "expected a number, found string"),
]


@pytest.mark.parametrize(
    ("raw", "field", "fragment"), [c[1:] for c in BAD], ids=[c[0] for c in BAD]
)
def test_refused(raw: dict[str, Any], field: str, fragment: str) -> None:
    with pytest.raises(ScenarioError) as info:
        parse(raw)
    err = info.value
    assert err.field == field, str(err)
    assert fragment in err.message, err.message
    assert "\n" not in str(err)


def test_loss_spec_properties() -> None:
    assert LossSpec().loss_rate == 0.0
    assert LossSpec(LossModel.BERNOULLI, p=0.3).loss_rate == 0.3
    ge = LossSpec(LossModel.GILBERT_ELLIOTT, p_gb=0.1, p_bg=0.3, loss_good=0.0, loss_bad=1.0)
    assert ge.stationary_bad == 0.1 / 0.4 and ge.loss_rate == 0.1 / 0.4
    assert ge.mean_burst_length == 1 / 0.3
    assert LossSpec(LossModel.BERNOULLI, p=0.3).mean_burst_length == 0.0  # no bad state


CAP64 = {"bitrate": 80.0, "frame_bits": 64}
HUGE = 10**400

SIZES: list[tuple[str, dict[str, Any], str, str]] = [
    ("frame-bits-huge", {"capacity": {"bitrate": 80.0, "frame_bits": HUGE}},
     "network.capacity.frame_bits", "64-bit"),
    ("frame-bits-over-limit", {"capacity": {"bitrate": 80.0, "frame_bits": 2**33}},
     "network.capacity.frame_bits", f"<= {netspec.MAX_FRAME_BITS}"),
    ("queue-limit-huge", {"capacity": {**CAP64, "queue_limit": 2**40}},
     "network.capacity.queue_limit", f"<= {netspec.MAX_QUEUE_LIMIT}"),
    ("delay-mean-huge", {"delay": {"model": "constant", "mean": HUGE}}, "network.delay.mean",
     "finite number, found integer <integer of about 401 digits>"),
    ("seed-huge", {"seed": HUGE}, "network.seed", "in [0, 18446744073709551615]"),
    ("tdma-order-huge-id", {"tdma": {"slot": 1.0, "order": [1, 2, HUGE]}},
     "network.tdma.order[2]", "64-bit"),
    ("edge-key-huge-id", {"edges": {"9" * 5000 + "->1": {}}},
     'network.edges["' + "9" * 5000 + '->1"]', "at most 2147483647"),
    ("edge-key-list", {"edges": {"2->1,3->2": {}}}, 'network.edges["2->1,3->2"]',
     'expected an edge like "2->1"'),
    ("window-edges-huge-id", {"windows": [{"kind": "link-down", "t_start": 0.0, "t_end": 1.0,
                                           "edges": "2->1," + "7" * 50 + "->2"}]},
     "network.windows[0].edges", "at most 2147483647"),
    ("window-edges-unknown", {"windows": [{"kind": "link-down", "t_start": 0.0, "t_end": 1.0,
                                           "edges": "2->1,4->2"}]},
     "network.windows[0].edges", "unknown vehicle id 4 in edge 4->2; vehicle ids: 1, 2, 3"),
    ("delay-model-long", {"delay": {"model": "x" * 10_000}}, "network.delay.model", "..."),
]


@pytest.mark.parametrize(
    ("raw", "field", "fragment"), [c[1:] for c in SIZES], ids=[c[0] for c in SIZES]
)
def test_refused_sizes(raw: dict[str, Any], field: str, fragment: str) -> None:
    with pytest.raises(ScenarioError) as info:
        parse(raw)
    err = info.value
    assert err.field == field, str(err)[:300]
    assert fragment in err.message, err.message[:300]
    assert "\n" not in str(err) and len(err.message) < 300


def test_edges_share_the_graph_parser() -> None:
    spec = parse({"edges": {" 3 -> 1 ": {"loss": {"model": "bernoulli", "p": 0.5}}},
                  "windows": [{"kind": "link-down", "t_start": 0.0, "t_end": 1.0,
                               "edges": "3->2, 2->1"}]})
    assert spec.link(3, 1).loss.p == 0.5
    assert spec.windows[0].edges == ((2, 1), (3, 2))  # sorted, as before
