"""Metrics against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cpf.analysis import metrics as mx
from cpf.graphs import Digraph, Family
from cpf.theory import GraphMatrices, chi_update_map, coordination_rho, e11_closed


def test_chi_map_equals_the_expm_of_the_augmented_system() -> None:
    rng = np.random.default_rng(11)
    for _ in range(5):
        g = Digraph.family(Family.RANDOM, range(1, 8), rng=rng, p=0.3)
        kc = rng.uniform(0.01, 0.3, size=7).tolist()
        M, _c = chi_update_map(g, kc, 3.0, 1.0)
        # both are exact maps of the same linear system; only rounding differs
        assert_allclose(mx.chi_map(g, kc, 3.0), M, atol=1e-13)


def test_disagreement_map_spectrum_is_e11_plus_zero() -> None:
    g = Digraph.family(Family.BIRING, range(1, 6))
    kc = [0.05, 0.1, 0.15, 0.2, 0.25]
    B = mx.disagreement_map(g, kc, 2.0)
    lam_b = np.sort_complex(np.linalg.eigvals(B))
    lam_e = np.sort_complex(
        np.append(np.linalg.eigvals(e11_closed(GraphMatrices.of(g), kc, 2.0)), 0)
    )
    assert_allclose(lam_b, lam_e, atol=1e-12)  # similar matrices, rounding only


def _ring_run(n: int, periods: int) -> tuple[np.ndarray, np.ndarray, float]:
    g = Digraph.family(Family.RING, range(1, n + 1))
    h = 10.0
    kc = [np.log(2.0) / h] * n
    rho = coordination_rho(g, kc, h)
    M = mx.chi_map(g, kc, h)
    chi = [np.random.default_rng(n).normal(size=n) * 5.0]
    for _ in range(periods):
        chi.append(M @ chi[-1] + h)  # + v_L h 1 with v_L = 1
    B = mx.disagreement_map(g, kc, h)
    assert mx.transient_constant(B, rho, periods) == 1.0  # circulant: normal
    return np.array(chi), np.arange(periods + 1), rho


def test_three_vehicle_ring_contracts_by_rho_every_period() -> None:
    """Paper's ring, k_c = ln 2: w = 1/2, sigma(E11) = 1/2 + 1/2 exp(+-2 pi i / 3), both of
    modulus 1/2, and B is normal, so every period halves ||e|| exactly."""
    X, k, rho = _ring_run(3, 20)
    assert_allclose(rho, 0.5, atol=1e-12)  # closed form above
    con = mx.contraction(k * 10.0, k, X, rho, 1.0)
    assert con.rho_measured is not None and con.rho_lsq is not None
    assert_allclose(con.rho_measured, 0.5, rtol=1e-10)  # double rounding only
    assert_allclose(con.rho_lsq, 0.5, rtol=1e-10)
    assert_allclose(con.ratio, 0.5, rtol=1e-8)  # relative noise grows as ||e|| shrinks
    assert con.flagged.size == 0


def test_five_vehicle_ring_stays_under_rho_k() -> None:
    """n = 5: moduli cos(pi/5) = rho and cos(2 pi/5) < rho; ||e_k|| <= rho^k ||e_0||
    (C = 1), each period contracts by at most rho and the rate tends to rho."""
    X, k, rho = _ring_run(5, 30)
    assert_allclose(rho, np.cos(np.pi / 5), atol=1e-12)
    con = mx.contraction(k * 10.0, k, X, rho, 1.0)
    assert con.flagged.size == 0
    assert np.all(con.ratio <= rho * (1 + 1e-9))
    assert_allclose(con.ratio[-1], rho, rtol=1e-3)  # fast mode gone: (0.309/0.809)^30


def test_transient_constant_bounds_every_power() -> None:
    """For a non-normal B (chain: Jordan block), C >= ||B^m|| / rho^m for all m <= K,
    with equality attained, and C > 1."""
    g = Digraph.from_text([1, 2, 3, 4], "1->2,2->3,3->4")
    kc = [0.0, 0.1, 0.1, 0.1]
    B = mx.disagreement_map(g, kc, 5.0)
    rho = coordination_rho(g, kc, 5.0)
    C = mx.transient_constant(B, rho, 15)
    norms = [np.linalg.norm(np.linalg.matrix_power(B, m), 2) / rho**m for m in range(16)]
    assert C > 1.0
    assert_allclose(C, max(norms), rtol=1e-12)
    rng = np.random.default_rng(5)
    for _ in range(20):
        e = rng.normal(size=4)
        e -= e.mean()
        for m in range(16):
            assert np.linalg.norm(np.linalg.matrix_power(B, m) @ e) <= C * rho**m * np.linalg.norm(
                e
            ) * (1 + 1e-12)


def test_contraction_flags_periods_above_the_bound() -> None:
    k = np.arange(6)
    norms_ok = 4.0 * 0.5**k
    X = np.stack([norms_ok / np.sqrt(2), -norms_ok / np.sqrt(2)], axis=1) / 1.0
    # rows with ||chi - mean|| = norms_ok (two vehicles at +-a: ||e|| = a sqrt 2)
    X = np.stack([norms_ok / np.sqrt(2), -norms_ok / np.sqrt(2)], axis=1)
    con = mx.contraction(k * 1.0, k, X, 0.5, 1.0)
    assert con.flagged.size == 0
    X2 = X.copy()
    X2[3] *= 1.01  # 1 % above C rho^3 ||e_0||
    con2 = mx.contraction(k * 1.0, k, X2, 0.5, 1.0)
    assert con2.flagged.tolist() == [3]


def test_contraction_skips_periods_below_the_noise_floor_and_gaps() -> None:
    k = np.array([0, 1, 2, 4, 5, 6])  # period 3 missing: dk = 2 there
    norms = 2.0 * 0.25**k
    norms[-1] = 1e-20  # below the floor
    X = np.stack([norms / np.sqrt(2), -norms / np.sqrt(2)], axis=1)
    con = mx.contraction(k * 1.0, k, X, 0.25, 1.0)
    assert np.isnan(con.ratio[-1])
    assert_allclose(con.ratio[:-1], 0.25, rtol=1e-12)  # the gap is taken per period
    assert con.rho_measured is not None
    assert_allclose(con.rho_measured, 0.25, rtol=1e-12)


def test_age_of_information_closed_form() -> None:
    # sent every 10 s, delivered 1.5 s later except the one sent at 20 (lost)
    send = np.array([0, 10, 30, 40]) * 10**9
    deliver = send + 1_500_000_000
    samples = np.array([0, 10, 20, 30, 40, 50]) * 10**9
    aoi = mx.age_of_information(samples, deliver, send)
    assert np.isnan(aoi[0])  # nothing delivered before t = 0
    assert_allclose(aoi[1:], [10.0, 10.0, 20.0, 10.0, 10.0])
    # zero delay: a delivery at the sample instant is not yet applied (left limit), so
    # the age is h, not 0
    aoi0 = mx.age_of_information(samples, send, send)
    assert_allclose(aoi0[1:], [10.0, 10.0, 20.0, 10.0, 10.0])


def test_age_of_information_out_of_order_deliveries() -> None:
    send = np.array([0, 10]) * 10**9
    deliver = np.array([15, 12]) * 10**9  # the newer one arrives first
    aoi = mx.age_of_information(np.array([13, 16]) * 10**9, deliver, send)
    assert_allclose(aoi, [3.0, 6.0])  # freshest held: sent at 10 in both cases


def test_jitter_recovers_noise_orthogonal_to_the_line() -> None:
    n = 50
    sim = np.arange(n) * 1.0
    noise = np.random.default_rng(3).normal(0, 1e-3, n)
    A = np.stack([np.ones(n), sim], axis=1)
    noise -= A @ np.linalg.lstsq(A, noise, rcond=None)[0]  # orthogonal to [1, t]
    speed = 4.0
    wall = 123.0 + sim / speed + noise
    j = mx.transmission_jitter(
        np.rint(sim * 1e9).astype(np.int64), np.rint(wall * 1e9).astype(np.int64)
    )
    assert j.speed is not None and j.std is not None and j.max_abs is not None
    assert_allclose(j.speed, speed, rtol=1e-6)  # ns rounding of the inputs
    assert_allclose(j.std, np.std(noise), rtol=1e-4)
    assert_allclose(j.max_abs, np.max(np.abs(noise)), rtol=1e-3)


def test_settling_time() -> None:
    t = np.arange(0.0, 10.0, 1.0)
    err = np.array([5, 4, 3, 0.5, 0.05, 0.2, 0.01, 0.01, 0.01, 0.01])
    assert mx.settling_time(t, err, 0.0, 20.0, 0.1) == 6.0  # re-enters at 5, settles at 6
    assert mx.settling_time(t, err, 0.0, 20.0, 10.0) == 0.0
    assert mx.settling_time(t, np.ones(10), 0.0, 20.0, 0.1) is None


def test_formation_error_ignores_a_common_shift() -> None:
    xi = np.array([[10.0, 5.0, 0.0], [20.0, 15.0, 10.0]])
    target = np.array([5.0, 0.0, -5.0])
    assert_allclose(mx.formation_error(xi, target), [0.0, 0.0])
    shifted = xi.copy()
    shifted[0, 0] += 1.0  # vehicle 1 one metre ahead at the first instant only
    assert_allclose(mx.formation_error(shifted, target), [2.0 / 3.0, 0.0])


def test_quantiles_match_numpy() -> None:
    x = np.random.default_rng(8).normal(size=37)
    for q in (0.0, 0.1, 0.5, 0.99, 1.0):
        got = mx.quantile(x, q)
        assert got is not None
        assert_allclose(got, np.quantile(x, q), rtol=1e-15)
    assert mx.quantile(np.array([np.nan]), 0.5) is None


def test_common_instants() -> None:
    a = np.array([0, 1, 2, 3])
    b = np.array([1, 2, 3, 4])
    c, (ia, ib) = mx.common_instants([a, b])
    assert c.tolist() == [1, 2, 3] and a[ia].tolist() == [1, 2, 3] and b[ib].tolist() == [1, 2, 3]
    c2, idx = mx.common_instants([a, a.copy()])
    assert c2.tolist() == a.tolist() and idx[0].tolist() == [0, 1, 2, 3]


@pytest.mark.parametrize("n", [2, 3, 5])
def test_along_path_pairs(n: int) -> None:
    pairs = mx.along_path_pairs(list(range(n, 0, -1)))
    assert pairs[: n - 1] == [(k, k + 1) for k in range(1, n)]
    assert len(pairs) == n - 1 + (n > 2)
    assert pairs[-1] == (1, n)
