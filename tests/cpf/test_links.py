"""Link models (cpf.links) against their definitions on seeded samples.

Statistical tolerances are 4 standard errors of the estimator for the sample size
used (a two-sided 4-sigma band: a correct model fails with probability ~6e-5; the
draws are seeded, so every run sees the same samples).  Exact properties (acoustic
delay = distance / c, airtime, TDMA instants, determinism) are compared exactly.
"""

from __future__ import annotations

import itertools
import math
import random
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import stats

from cpf.agent import AgentConfig, AgentCore, Transmission
from cpf.formation import FormationComponent
from cpf.links import (
    DropReason,
    LinkContext,
    LinkDecision,
    LinkModelError,
    NetworkModel,
    acoustic_loss_probability,
    build_link_model,
    keyed_uniform,
    pareto_shape_scale,
    quantize_chi,
    tdma_offsets,
)
from cpf.netspec import IDEAL_NETWORK, AcousticSpec, CapacitySpec, parse_network

IDS = (1, 2, 3)
N = 20_000  # transmissions per statistical test


def model(raw: dict[str, Any], *, ids: Sequence[int] = IDS, h: float = 1.0, seed: int = 11,
          v_L: float = 1.0) -> NetworkModel:
    return build_link_model(parse_network(raw, ids=ids, h=h, t0=0.0), seed, v_L=v_L)


def series(m: NetworkModel, n: int = N, src: int = 2, dst: int = 1, h: float = 1.0,
           ctx: LinkContext | None = None) -> list[list[LinkDecision]]:
    """Decisions for transmissions seq = 0 .. n-1 of ``src`` sent at t = seq h."""
    return [m.decide(src, dst, Transmission(src, k, k * h, 0.25 * k), ctx) for k in range(n)]


def first_delays(decs: list[list[LinkDecision]]) -> np.ndarray:
    return np.array([d[0].delay for d in decs])


def lost(decs: list[list[LinkDecision]]) -> np.ndarray:
    return np.array([not d[0].delivered for d in decs])


def assert_ecdf(sample: np.ndarray, quantile_of: dict[float, float]) -> None:
    """The empirical CDF at the model's q-quantile is q within 4 binomial standard errors."""
    n = len(sample)
    for q, x in quantile_of.items():
        F = float(np.mean(sample <= x))
        assert abs(F - q) <= 4.0 * math.sqrt(q * (1 - q) / n), (q, x, F)


def run_lengths(flags: np.ndarray) -> tuple[list[int], list[int]]:
    """Lengths of the runs of True and of False, without the (censored) first and last runs."""
    change = np.flatnonzero(np.diff(flags.astype(np.int8))) + 1
    bounds = np.concatenate(([0], change, [len(flags)]))
    runs = [(bool(flags[a]), int(b - a)) for a, b in itertools.pairwise(bounds)]
    inner = runs[1:-1]
    return [n for v, n in inner if v], [n for v, n in inner if not v]


# --------------------------------------------------------------------------- ideal


def test_ideal_network_is_exactly_the_papers() -> None:
    spec = parse_network({}, ids=IDS, h=10.0, t0=0.0)
    assert spec == IDEAL_NETWORK and spec.is_ideal
    m = build_link_model(spec, 1, v_L=1.0)
    rng = np.random.default_rng(0)
    for k in range(200):
        chi = float(rng.normal(scale=1e3))
        tx = Transmission(src=1 + k % 3, seq=k, t=10.0 * k, chi=chi)
        for dst in IDS:
            if dst != tx.src:
                ctx = LinkContext((0.0, 0.0), (1e4, 0.0))
                assert m.decide(tx.src, dst, tx, ctx) == [LinkDecision(True, 0.0, None, chi)]


# --------------------------------------------------------------------------- draws


def test_keyed_uniform_is_uniform_and_independent() -> None:
    u = np.array([keyed_uniform(5, 2, 1, k, 3) for k in range(N)])
    assert np.all((u > 0) & (u < 1))
    # Kolmogorov-Smirnov: the 0.1 % critical value of D is 1.95 / sqrt(n)
    assert stats.kstest(u, "uniform").statistic < 1.95 / math.sqrt(N)
    # successive seqs, another purpose, another edge, another seed: correlations ~ 0,
    # standard error 1 / sqrt(n) each
    others = [
        np.array([keyed_uniform(5, 2, 1, k, 4) for k in range(N)]),
        np.array([keyed_uniform(5, 1, 2, k, 3) for k in range(N)]),
        np.array([keyed_uniform(6, 2, 1, k, 3) for k in range(N)]),
        u[1:],
    ]
    for v in others:
        r = np.corrcoef(u[: len(v)], v)[0, 1]
        assert abs(r) < 4.0 / math.sqrt(N)


# --------------------------------------------------------------------------- delay


def test_constant_delay() -> None:
    d = first_delays(series(model({"delay": {"model": "constant", "mean": 0.7}}), n=500))
    assert np.all(d == 0.7)


def test_uniform_delay() -> None:
    a, b = 0.2, 1.4
    d = first_delays(series(model({"delay": {"model": "uniform", "min": a, "max": b}})))
    assert np.all((d >= a) & (d < b))
    # mean (a + b) / 2, standard error (b - a) / sqrt(12 n)
    assert abs(d.mean() - (a + b) / 2) < 4.0 * (b - a) / math.sqrt(12 * N)
    assert_ecdf(d, {q: a + q * (b - a) for q in (0.05, 0.25, 0.5, 0.75, 0.95)})


def test_normal_delay_is_censored_at_zero() -> None:
    mu, sigma = 0.2, 0.2
    d = first_delays(series(model({"delay": {"model": "normal", "mean": mu, "jitter": sigma}})))
    assert d.min() == 0.0
    a = mu / sigma
    # censored normal max(0, X): E = mu Phi(a) + sigma phi(a),
    # E[X^2 1{X>0}] = (mu^2 + sigma^2) Phi(a) + mu sigma phi(a)
    mean = mu * stats.norm.cdf(a) + sigma * stats.norm.pdf(a)
    m2 = (mu**2 + sigma**2) * stats.norm.cdf(a) + mu * sigma * stats.norm.pdf(a)
    assert abs(d.mean() - mean) < 4.0 * math.sqrt((m2 - mean**2) / N)
    p0 = stats.norm.cdf(-a)  # P(d = 0)
    assert abs(np.mean(d == 0.0) - p0) < 4.0 * math.sqrt(p0 * (1 - p0) / N)
    assert_ecdf(d, {q: mu + sigma * stats.norm.ppf(q) for q in (0.25, 0.5, 0.75, 0.95, 0.99)})


def test_pareto_shape_scale_match_mean_and_jitter() -> None:
    for mu, sigma in ((1.0, 0.5), (0.3, 0.1), (2.0, 5.0)):
        alpha, x_m = pareto_shape_scale(mu, sigma)
        dist = stats.pareto(b=alpha, scale=x_m)
        assert alpha > 2.0
        assert_allclose([dist.mean(), dist.std()], [mu, sigma], rtol=1e-12)  # rounding only


def test_pareto_delay() -> None:
    mu, sigma = 1.0, 0.5
    d = first_delays(series(model({"delay": {"model": "pareto", "mean": mu, "jitter": sigma}})))
    alpha, x_m = pareto_shape_scale(mu, sigma)
    assert d.min() >= x_m
    assert abs(d.mean() - mu) < 4.0 * sigma / math.sqrt(N)  # alpha = 3.24 > 2: CLT holds
    dist = stats.pareto(b=alpha, scale=x_m)
    assert_ecdf(d, {q: float(dist.ppf(q)) for q in (0.1, 0.5, 0.9, 0.99)})


def test_delay_correlation_is_netem_mixing() -> None:
    """d_k = (1-rho) d_new + rho d_{k-1}: a Gaussian AR(1) for a normal model far from 0."""
    mu, sigma, rho = 10.0, 1.0, 0.6
    raw = {"delay": {"model": "normal", "mean": mu, "jitter": sigma, "correlation": rho}}
    d = first_delays(series(model(raw)))[100:]  # drop the start-up transient (rho^200 ~ 0)
    n = len(d)
    var = sigma**2 * (1 - rho) / (1 + rho)  # stationary variance of the mixture
    assert abs(d.mean() - mu) < 4.0 * math.sqrt(var * (1 + rho) / ((1 - rho) * n))
    # Var(s^2) of a Gaussian AR(1) ~ 2 var^2 (1 + rho^2) / ((1 - rho^2) n)
    assert abs(d.var() - var) < 4.0 * math.sqrt(2 * var**2 * (1 + rho**2) / ((1 - rho**2) * n))
    r1 = np.corrcoef(d[:-1], d[1:])[0, 1]
    assert abs(r1 - rho) < 4.0 * math.sqrt((1 - rho**2) / n)  # Bartlett: Var(r1) ~ (1-rho^2)/n
    # the recursion itself, term by term, from fresh draws of an uncorrelated twin model
    fresh = model({"delay": {"model": "normal", "mean": mu, "jitter": sigma}})
    dn = first_delays(series(fresh, n=50))
    dc = first_delays(series(model(raw), n=50))
    expect = [dn[0]]
    for k in range(1, 50):
        expect.append((1 - rho) * dn[k] + rho * expect[-1])
    assert_allclose(dc, expect, rtol=1e-15, atol=0)  # same arithmetic: rounding at most


def test_reorder_skips_the_random_delay() -> None:
    p = 0.3
    raw = {"delay": {"model": "constant", "mean": 1.0}, "reorder": {"p": p}}
    d = first_delays(series(model(raw)))
    assert set(np.unique(d)) == {0.0, 1.0}
    assert abs(np.mean(d == 0.0) - p) < 4.0 * math.sqrt(p * (1 - p) / N)


def test_duplicate_is_a_second_copy_with_an_independent_delay() -> None:
    p = 0.2
    raw = {"delay": {"model": "uniform", "min": 0.0, "max": 1.0, "correlation": 0.5},
           "duplicate": {"p": p}}
    decs = series(model(raw))
    dup = [d for d in decs if len(d) == 2]
    assert all(len(d) in (1, 2) for d in decs)
    assert abs(len(dup) / N - p) < 4.0 * math.sqrt(p * (1 - p) / N)
    assert all(a.delivered and b.delivered and a.chi == b.chi for a, b in dup)
    d2 = np.array([b.delay for _, b in dup])
    # uncorrelated U[0, 1) draws, not the correlated chain: mean 1/2, variance 1/12
    assert abs(d2.mean() - 0.5) < 4.0 * math.sqrt(1 / 12 / len(d2))
    assert_ecdf(d2, {q: q for q in (0.1, 0.5, 0.9)})
    r = np.corrcoef([a.delay for a, _ in dup], d2)[0, 1]
    assert abs(r) < 4.0 / math.sqrt(len(dup))


# --------------------------------------------------------------------------- loss


def test_bernoulli_loss() -> None:
    p = 0.15
    decs = series(model({"loss": {"model": "bernoulli", "p": p}}))
    x = lost(decs)
    assert {d[0].reason for d in decs if not d[0].delivered} == {DropReason.LOSS}
    assert all(d[0].chi is None and d[0].delay == 0.0 for d in decs if not d[0].delivered)
    assert abs(x.mean() - p) < 4.0 * math.sqrt(p * (1 - p) / N)
    r1 = np.corrcoef(x[:-1], x[1:])[0, 1]  # independent draws: standard error 1/sqrt(n)
    assert abs(r1) < 4.0 / math.sqrt(N)


def test_gilbert_elliott_bursts() -> None:
    p_gb, p_bg = 0.05, 0.25
    raw = {"loss": {"model": "gilbert-elliott", "p_gb": p_gb, "p_bg": p_bg}}
    x = lost(series(model(raw), n=50_000))
    n = len(x)
    pi_b = p_gb / (p_gb + p_bg)
    lam = 1.0 - p_gb - p_bg  # second eigenvalue of the chain
    # variance of the mean of a stationary two-state chain: pi(1-pi)(1+lam)/((1-lam) n)
    assert abs(x.mean() - pi_b) < 4.0 * math.sqrt(pi_b * (1 - pi_b) * (1 + lam) / ((1 - lam) * n))
    bursts, gaps = run_lengths(x)
    # sojourns are geometric: mean 1/r, variance (1-r)/r^2, independent
    for runs, r in ((bursts, p_bg), (gaps, p_gb)):
        assert abs(np.mean(runs) - 1 / r) < 4.0 * math.sqrt((1 - r) / r**2 / len(runs))
    assert parse_network(raw, ids=IDS, h=1.0, t0=0.0).default.loss.mean_burst_length == 1 / p_bg


def test_gilbert_elliott_starts_in_the_stationary_distribution() -> None:
    p_gb, p_bg = 0.2, 0.3
    ids = tuple(range(1, 71))
    raw = {"loss": {"model": "gilbert-elliott", "p_gb": p_gb, "p_bg": p_bg}}
    m = model(raw, ids=ids)
    # seq 0 on 4830 independent edges: lost (bad state) with pi_b = p_gb / (p_gb + p_bg)
    x = np.array([not m.decide(j, i, Transmission(j, 0, 0.0, 0.0))[0].delivered
                  for j in ids for i in ids if i != j])
    pi_b = p_gb / (p_gb + p_bg)
    assert abs(x.mean() - pi_b) < 4.0 * math.sqrt(pi_b * (1 - pi_b) / len(x))


def test_gilbert_elliott_loss_rate_with_partial_losses() -> None:
    p_gb, p_bg, lg, lb = 0.1, 0.3, 0.02, 0.6
    raw = {"loss": {"model": "gilbert-elliott", "p_gb": p_gb, "p_bg": p_bg,
                    "loss_good": lg, "loss_bad": lb}}
    x = lost(series(model(raw), n=50_000))
    n = len(x)
    pi_b = p_gb / (p_gb + p_bg)
    rate = (1 - pi_b) * lg + pi_b * lb
    assert_allclose(parse_network(raw, ids=IDS, h=1.0, t0=0.0).default.loss.loss_rate, rate,
                    rtol=1e-15)
    lam = 1.0 - p_gb - p_bg
    # Var(mean) = [m(1-m) + 2 (lb-lg)^2 pi_b pi_g lam/(1-lam)] / n (covariances lam^k)
    var = rate * (1 - rate) + 2 * (lb - lg) ** 2 * pi_b * (1 - pi_b) * lam / (1 - lam)
    assert abs(x.mean() - rate) < 4.0 * math.sqrt(var / n)


# --------------------------------------------------------------------------- capacity


def test_capacity_airtime_and_queue() -> None:
    cap = {"capacity": {"bitrate": 80.0, "frame_bits": 64}}  # airtime 0.8 s
    d = first_delays(series(model(cap), n=50, h=1.0))
    assert np.all(d == 64 / 80)  # modem free at every send
    # sends every 0.5 s: the k-th frame waits k (0.8 - 0.5) s (Lindley recursion)
    d = first_delays(series(model(cap), n=50, h=0.5))
    assert_allclose(d, 0.8 + 0.3 * np.arange(50), atol=1e-12)  # float sums of 50 terms


def test_capacity_is_the_senders_broadcast_modem() -> None:
    raw = {"capacity": {"bitrate": 80.0, "frame_bits": 64},
           "edges": {"1->3": {"capacity": {"bitrate": 640.0, "frame_bits": 64}}}}
    m = model(raw)
    for k in range(20):
        tx = Transmission(1, k, float(k), 0.0)
        # one frame per transmission serves 1->2 (and 2 does not queue behind 1->3)
        assert m.decide(1, 2, tx)[0].delay == 0.8
        assert m.decide(1, 3, tx)[0].delay == 0.1  # dedicated link: 64 / 640 s
        tx3 = Transmission(3, k, float(k), 0.0)
        assert m.decide(3, 2, tx3)[0].delay == 0.8  # another sender, another modem
        assert m.decide(3, 1, tx3)[0].delay == 0.8


def test_capacity_queue_limit() -> None:
    raw0 = {"capacity": {"bitrate": 80.0, "frame_bits": 64, "queue_limit": 0}}
    decs = series(model(raw0), n=8, h=0.5)
    # limit 0: a frame arriving while one is on air (0.8 s > 0.5 s) is dropped
    assert [d[0].reason for d in decs] == [None, "capacity"] * 4
    raw1 = {"capacity": {"bitrate": 80.0, "frame_bits": 64, "queue_limit": 1}}
    decs = series(model(raw1), n=7, h=0.5)
    # by hand: f0 on air [0, 0.8); f1 (t 0.5) waits, [0.8, 1.6); f2 (t 1.0) waits, [1.6, 2.4);
    # f3 (t 1.5) finds f2 waiting: dropped; f4 (t 2.0) [2.4, 3.2); f5 (2.5) [3.2, 4.0); f6 drop
    expect = [0.8, 1.1, 1.4, None, 1.2, 1.5, None]
    got = [d[0].delay if d[0].delivered else None for d in decs]
    assert [g is None for g in got] == [e is None for e in expect]
    assert_allclose([g for g in got if g is not None], [e for e in expect if e is not None],
                    atol=1e-12)


def test_capacity_drop_applies_to_every_edge_of_the_frame() -> None:
    m = model({"capacity": {"bitrate": 80.0, "frame_bits": 64, "queue_limit": 0}})
    for k in range(6):
        tx = Transmission(1, k, 0.5 * k, 0.0)
        a, b = m.decide(1, 3, tx)[0], m.decide(1, 2, tx)[0]
        assert a == b and a.delivered == (k % 2 == 0)


def test_capacity_needs_seq_order_per_sender() -> None:
    m = model({"capacity": {"bitrate": 80.0, "frame_bits": 64}})
    m.decide(1, 2, Transmission(1, 5, 5.0, 0.0))
    m.decide(2, 1, Transmission(2, 1, 1.0, 0.0))  # another sender: fine
    with pytest.raises(LinkModelError, match="seq 4"):
        m.decide(1, 3, Transmission(1, 4, 4.0, 0.0))


def test_quantisation_over_a_range() -> None:
    v_L, lo, hi, bits = 2.0, -1.0, 1.0, 4
    raw = {"capacity": {"chi_bits": bits, "chi_range": [lo, hi]}}
    m = model(raw, v_L=v_L)
    levels = lo + np.arange(2**bits) * (hi - lo) / (2**bits - 1)
    step = (hi - lo) / (2**bits - 1)
    rng = np.random.default_rng(3)
    for k in range(300):
        t = 1.0 * k
        q = float(rng.uniform(-1.5, 1.5))
        tx = Transmission(2, k, t, v_L * t + q)
        (dec,) = m.decide(2, 1, tx)
        assert dec.delivered and dec.delay == 0.0 and dec.chi is not None
        got = dec.chi - v_L * t
        nearest = levels[np.argmin(np.abs(levels - min(max(q, lo), hi)))]
        # chi' = level + v_L t in floating point: rounding of |v_L t| <= 600 ~ 1e-13
        assert_allclose(got, nearest, atol=1e-12)
        if lo <= q <= hi:
            assert abs(got - q) <= step / 2 + 1e-12


def test_quantisation_to_a_resolution() -> None:
    cap = CapacitySpec(chi_resolution=0.01)
    for chi, t in ((3.14159, 0.0), (-2.71828, 5.0), (1e3 + 0.004, 1e3)):
        got = quantize_chi(chi, t, 1.0, cap)
        k = (got - t) / 0.01
        assert_allclose(k, round(k), atol=1e-8)  # a multiple of the step (rounding of 1e3)
        assert abs(got - chi) <= 0.005 + 1e-12
    assert quantize_chi(1.2345, 7.0, 1.0, CapacitySpec(bitrate=1.0, frame_bits=1)) == 1.2345


# --------------------------------------------------------------------------- acoustic


def test_acoustic_delay_is_distance_over_c() -> None:
    m = model({"acoustic": {}})  # c = 1500 m/s, no range limit
    rng = np.random.default_rng(4)
    for k in range(500):
        a = (float(rng.uniform(-3e3, 3e3)), float(rng.uniform(-3e3, 3e3)))
        b = (float(rng.uniform(-3e3, 3e3)), float(rng.uniform(-3e3, 3e3)))
        (dec,) = m.decide(1, 2, Transmission(1, k, float(k), 0.0), LinkContext(a, b))
        assert dec.delivered and dec.delay == math.hypot(b[0] - a[0], b[1] - a[1]) / 1500.0
    m = model({"acoustic": {"c": 1480.0}, "capacity": {"bitrate": 80.0, "frame_bits": 64}})
    (dec,) = m.decide(1, 2, Transmission(1, 0, 0.0, 0.0), LinkContext((0.0, 0.0), (300.0, 400.0)))
    assert dec.delay == 0.8 + 500.0 / 1480.0


def test_acoustic_range_and_range_loss() -> None:
    spec: dict[str, Any] = {"max_range": 2000.0, "base_loss": 0.05, "loss_at_range": 0.5,
                            "loss_exponent": 2.0}
    m = model({"acoustic": spec})
    far = m.decide(1, 2, Transmission(1, 0, 0.0, 0.0), LinkContext((0.0, 0.0), (2000.1, 0.0)))
    # an acoustic edge's decision carries its range and the loss probability (1 out of range)
    assert far == [LinkDecision(False, 0.0, "out-of-range", None, range_m=2000.1, p_loss=1.0)]
    d = 1500.0
    p = 0.05 + (0.5 - 0.05) * (d / 2000.0) ** 2
    assert_allclose(acoustic_loss_probability(d, AcousticSpec(**spec)), p, rtol=1e-15)
    decs = series(m, src=1, dst=2, ctx=LinkContext((0.0, 0.0), (0.0, d)))
    x = lost(decs)
    assert {dd[0].reason for dd in decs if not dd[0].delivered} == {"range-loss"}
    assert abs(x.mean() - p) < 4.0 * math.sqrt(p * (1 - p) / N)
    assert all(dd[0].delay == d / 1500.0 for dd in decs if dd[0].delivered)
    assert all(dd[0].range_m == d and dd[0].p_loss == p and dd[0].snr_db is None for dd in decs)


def test_acoustic_without_positions_is_instantaneous_and_lossless() -> None:
    m = model({"acoustic": {"max_range": 10.0, "base_loss": 1.0}})
    assert m.needs_positions
    for ctx in (None, LinkContext(None, (5e3, 0.0)), LinkContext((0.0, 0.0), None)):
        assert m.decide(1, 2, Transmission(1, 0, 0.0, 1.5), ctx) == [
            LinkDecision(True, 0.0, None, 1.5)
        ]
    assert not model({}).needs_positions


# --------------------------------------------------------------------------- TDMA


def test_tdma_offsets_as_configured() -> None:
    spec = parse_network({"tdma": {"slot": 0.3, "guard": 0.05, "offset": 0.1,
                                   "order": [3, 1, 2]}}, ids=IDS, h=1.0, t0=0.0)
    assert tdma_offsets(spec, IDS, 1.0) == {3: 0.1, 1: 0.1 + 0.3, 2: 0.1 + 2 * 0.3}
    spec = parse_network({"tdma": {"slot": 2.0}}, ids=IDS, h=10.0, t0=0.0)
    assert tdma_offsets(spec, IDS, 10.0) == {1: 0.0, 2: 2.0, 3: 4.0}
    assert tdma_offsets(IDEAL_NETWORK, IDS, 10.0) == {1: 0.0, 2: 0.0, 3: 0.0}
    # ten slots of 0.1 s fill h = 1 s exactly (10 * 0.1 rounds above 1.0)
    ten = tuple(range(1, 11))
    spec = parse_network({"tdma": {"slot": 0.1}}, ids=ten, h=1.0, t0=0.0)
    off = tdma_offsets(spec, ten, 1.0)
    assert all(0.0 <= o < 1.0 for o in off.values())


def test_tdma_instants_of_the_agents() -> None:
    """Vehicle i transmits at t0 + k h + offset_i with AgentConfig.tx_offset = offset_i."""
    h, t0 = 10.0, 5.0
    spec = parse_network({"tdma": {"slot": 3.0, "order": [2, 3, 1]}}, ids=IDS, h=h, t0=t0)
    flat = FormationComponent(initial=0.0, starts=(), durations=(), targets=())
    for vid, off in tdma_offsets(spec, IDS, h).items():
        a = AgentCore(AgentConfig(vehicle_id=vid, t0=t0, dt=0.5, h=h, v_L=1.0, kc=0.0,
                                  neighbors=(), formation=flat, telemetry_period=1.0,
                                  plant=None, tx_offset=off))
        sent = [o.t for o in a.advance(40.0) if isinstance(o, Transmission)]
        assert sent == [t0 + k * h + off for k in range(4) if t0 + k * h + off <= 40.0]
        assert off == 3.0 * [2, 3, 1].index(vid)


# --------------------------------------------------------------------------- windows


def test_link_down_window() -> None:
    raw = {"windows": [{"kind": "link-down", "t_start": 100.0, "t_end": 130.0,
                        "edges": "2->1"}]}
    m = model(raw)
    decs = series(m, n=200)
    down = [k for k, d in enumerate(decs) if not d[0].delivered]
    assert down == list(range(100, 130))
    assert {decs[k][0].reason for k in down} == {"link-down"}
    assert all(d[0].delivered for d in series(m, n=200, src=3, dst=1))


def test_partition_window() -> None:
    raw = {"windows": [{"kind": "partition", "t_start": 10.0, "t_end": 20.0,
                        "groups": [[1, 2]]}]}  # 3 is in the remaining group
    m = model(raw)
    t_in, t_out = 15.0, 20.0
    for src, dst, cut in ((1, 2, False), (2, 1, False), (1, 3, True), (3, 2, True)):
        (a,) = m.decide(src, dst, Transmission(src, 15, t_in, 0.0))
        (b,) = m.decide(src, dst, Transmission(src, 20, t_out, 0.0))
        assert a.delivered is not cut and b.delivered
        if cut:
            assert a.reason == "partition"


def test_loss_burst_window() -> None:
    p = 0.4
    raw = {"windows": [{"kind": "loss-burst", "t_start": 1000.0, "t_end": 6000.0, "p": p}]}
    x = lost(series(model(raw), n=7000))
    inside = x[1000:6000]
    assert not x[:1000].any() and not x[6000:].any()
    assert abs(inside.mean() - p) < 4.0 * math.sqrt(p * (1 - p) / len(inside))


def test_window_takes_precedence_over_random_loss() -> None:
    raw = {"loss": {"model": "bernoulli", "p": 1.0},
           "windows": [{"kind": "link-down", "t_start": 0.0, "t_end": 5.0}]}
    reasons = [d[0].reason for d in series(model(raw), n=10)]
    assert reasons == ["link-down"] * 5 + ["loss"] * 5


# --------------------------------------------------------------------------- overrides


def test_per_edge_override() -> None:
    raw = {"delay": {"model": "constant", "mean": 0.5},
           "loss": {"model": "bernoulli", "p": 0.5},
           "edges": {"2->1": {"delay": {"model": "constant", "mean": 1.5}}}}
    m = model(raw)
    d21 = series(m, n=2000, src=2, dst=1)
    d12 = series(m, n=2000, src=1, dst=2)
    assert {d[0].delay for d in d21 if d[0].delivered} == {1.5}
    assert {d[0].delay for d in d12 if d[0].delivered} == {0.5}
    # the loss sub-table is inherited on 2->1: rate 1/2, standard error sqrt(1/4 / 2000)
    assert abs(lost(d21).mean() - 0.5) < 4.0 * math.sqrt(0.25 / 2000)


# --------------------------------------------------------------------------- determinism

FULL: dict[str, Any] = {
    "delay": {"model": "pareto", "mean": 0.4, "jitter": 0.2, "correlation": 0.5},
    "loss": {"model": "gilbert-elliott", "p_gb": 0.1, "p_bg": 0.4, "loss_good": 0.05},
    "duplicate": {"p": 0.1},
    "reorder": {"p": 0.1},
    "acoustic": {"max_range": 3000.0, "loss_at_range": 0.3},
    "windows": [{"kind": "loss-burst", "t_start": 20.0, "t_end": 40.0, "p": 0.5}],
    "edges": {"3->1": {"delay": {"model": "normal", "mean": 1.0, "jitter": 0.3}}},
}
POS = {1: (0.0, 0.0), 2: (1200.0, 300.0), 3: (-400.0, 2500.0)}


def _ctx(j: int, i: int) -> LinkContext:
    return LinkContext(POS[j], POS[i])


def _all_queries(n: int) -> list[tuple[int, int, Transmission]]:
    return [(j, i, Transmission(j, k, 1.0 * k, 0.1 * k + j)) for k in range(n)
            for j in IDS for i in IDS if i != j]


def test_decisions_do_not_depend_on_query_order() -> None:
    queries = _all_queries(80)
    m1 = model(FULL)
    ref = {(j, i, tx.seq): m1.decide(j, i, tx, _ctx(j, i)) for j, i, tx in queries}
    shuffled = list(queries)
    random.Random(1).shuffle(shuffled)  # any order, even seqs backwards on an edge
    m2 = model(FULL)
    got = {(j, i, tx.seq): m2.decide(j, i, tx, _ctx(j, i)) for j, i, tx in shuffled}
    assert got == ref
    # an edge asked only at a few seqs (others skipped) sees the same decisions
    m3 = model(FULL)
    for k in (0, 7, 50, 51, 3, 79):
        tx = Transmission(2, k, 1.0 * k, 0.1 * k + 2)
        assert m3.decide(2, 1, tx, _ctx(2, 1)) == ref[(2, 1, k)]
    # another seed: other decisions
    m4 = model(FULL, seed=12)
    assert {(j, i, tx.seq): m4.decide(j, i, tx, _ctx(j, i)) for j, i, tx in queries} != ref
    # network.seed takes precedence over the scenario seed
    m5 = model({**FULL, "seed": 11}, seed=999)
    assert {(j, i, tx.seq): m5.decide(j, i, tx, _ctx(j, i)) for j, i, tx in queries} == ref


def test_capacity_decisions_do_not_depend_on_edge_or_sender_order() -> None:
    raw = {**FULL, "capacity": {"bitrate": 100.0, "frame_bits": 64, "queue_limit": 2,
                                "chi_bits": 12, "chi_range": [-10.0, 10.0]}}
    rounds = [[(j, i, Transmission(j, k, 0.5 * k, 0.3 * k)) for j in IDS for i in IDS if i != j]
              for k in range(60)]
    m1 = model(raw)
    ref = {(j, i, tx.seq): m1.decide(j, i, tx, _ctx(j, i)) for r in rounds for j, i, tx in r}
    m2 = model(raw)
    rnd = random.Random(2)
    got = {}
    for r in rounds:  # a round's transmissions and edges in any order
        r2 = list(r)
        rnd.shuffle(r2)
        for j, i, tx in r2:
            got[(j, i, tx.seq)] = m2.decide(j, i, tx, _ctx(j, i))
    assert got == ref
    assert any(d[0].reason == "capacity" for d in ref.values())  # the queue did fill up


def test_decisions_are_never_empty_and_reasons_are_known() -> None:
    m = model(FULL)
    known = {r.value for r in DropReason}
    for j, i, tx in _all_queries(300):
        decs = m.decide(j, i, tx, _ctx(j, i))
        assert 1 <= len(decs) <= 2
        for d in decs:
            if d.delivered:
                assert d.reason is None and math.isfinite(d.delay) and d.delay >= 0.0
                assert d.chi == tx.chi
            else:
                assert len(decs) == 1 and d.reason in known and d.chi is None


def test_bad_seed_and_seq_refused() -> None:
    with pytest.raises(LinkModelError, match="seed"):
        build_link_model(IDEAL_NETWORK, -1, v_L=1.0)
    m = model({"loss": {"model": "bernoulli", "p": 0.1}})
    with pytest.raises(LinkModelError, match="negative seq"):
        m.decide(1, 2, Transmission(1, -1, 0.0, 0.0))
