"""Tests for cpf.theory: Lambda (11), Phi (12), Lemma 2, closed-form E11, Theorem 2."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
from numpy.testing import assert_allclose

from cpf.errors import CoordinationParameterError, NoGloballyReachableVertex
from cpf.graphs import Digraph, Family
from cpf.theory import (
    GraphMatrices,
    Lambda,
    Phi,
    check_theorem2_premise,
    chi_update_map,
    coordination_rho,
    e11,
    e11_closed,
    e11_expm,
    e11_spectrum,
    lemma2,
    mu_eigenvalues,
    spectral_radius,
    theta,
)

N_RANDOM_CASES = 200


def _random_case(
    rng: np.random.Generator,
) -> tuple[Digraph, np.ndarray, float]:
    """Seeded random graph (n in 2..8, random density), gains in [1e-2, 2] 1/s, h in [0.1, 20] s."""
    n = int(rng.integers(2, 9))
    graph = Digraph.family(Family.RANDOM, range(1, n + 1), rng=rng, p=float(rng.uniform(0.0, 0.7)))
    kc = np.exp(rng.uniform(np.log(1e-2), np.log(2.0), n))
    h = float(rng.uniform(0.1, 20.0))
    return graph, kc, h


def _cases(seed: int) -> list[tuple[Digraph, np.ndarray, float]]:
    rng = np.random.default_rng(seed)
    return [_random_case(rng) for _ in range(N_RANDOM_CASES)]


# ----------------------------------------------------------------------------- Lemma 2


def test_lemma2_similarity_on_random_graphs() -> None:
    for graph, kc, _h in _cases(11):
        m = GraphMatrices.of(graph)
        Kc = np.diag(kc)
        P, Delta, P_inv = lemma2(m.A, m.D, m.F, m.G, Kc)
        size = 2 * graph.n - 1
        assert P.shape == Delta.shape == P_inv.shape == (size, size)
        # Rounding in a product of three matrices is bounded by ~ size * eps * ||P|| ||Delta||
        # ||P^-1|| (entries here are O(1) to O(n * max k)); 1e-9 times that norm product leaves
        # a margin of > 1e4 over the double-precision bound while any algebra slip is O(1).
        norms = float(np.linalg.norm(P, 2) * np.linalg.norm(Delta, 2) * np.linalg.norm(P_inv, 2))
        scale = max(1.0, norms)
        assert_allclose(P @ Delta @ P_inv, Lambda(m, Kc), rtol=0, atol=1e-9 * scale)
        # P P^-1 = I with the printed closed-form inverse (entries are small integers and
        # 1/d_i, so the products are exact up to a few ulps).
        inv_scale = max(1.0, float(np.linalg.norm(P, 2) * np.linalg.norm(P_inv, 2)))
        assert_allclose(P @ P_inv, np.eye(size), rtol=0, atol=1e-9 * inv_scale)
        assert_allclose(P_inv @ P, np.eye(size), rtol=0, atol=1e-9 * inv_scale)


@pytest.mark.slow
def test_closed_form_e11_equals_expm_block_on_random_graphs() -> None:
    for graph, kc, h in _cases(12):
        m = GraphMatrices.of(graph)
        Kc = np.diag(kc)
        closed = e11_closed(m, Kc, h)
        by_expm = e11_expm(m, Kc, h)
        # expm (scaling and squaring + Pade) has relative backward error ~ eps; the forward error
        # is amplified by the conditioning of the eigenvector matrix P (moderate for n <= 8:
        # worst observed 3e-14). atol 1e-9 relative to ||expm(Lambda h)|| leaves a wide margin.
        scale = max(1.0, float(np.linalg.norm(scipy.linalg.expm(Lambda(m, Kc) * h), 2)))
        assert_allclose(closed, by_expm, rtol=0, atol=1e-9 * scale)
        # Phi (12): E11 in the top-left block, zero elsewhere; n eigenvalues at 0.
        phi = Phi(Lambda(m, Kc), h)
        n = graph.n
        assert_allclose(phi[: n - 1, : n - 1], by_expm, rtol=0, atol=1e-12 * scale)
        assert np.count_nonzero(phi[n - 1 :, :]) == 0 and np.count_nonzero(phi[:, n - 1 :]) == 0


def test_theorem2_rho_below_one_on_random_graphs() -> None:
    """Theorem 2: rho(E11) < 1 for globally reachable graphs, h > 0, positive gains."""
    worst = 0.0
    for graph, kc, h in _cases(13):
        rho = coordination_rho(graph, kc, h)
        assert rho < 1.0
        # The same through the plain eigenvalue computation of the closed form.
        assert spectral_radius(e11(graph, kc, h)) < 1.0
        worst = max(worst, rho)
    assert worst > 0.5  # the cases include slow ones, not just trivially contracting ones


def test_gain_of_a_vehicle_without_neighbours_has_no_effect() -> None:
    """k_cr multiplies zero rows of D, A and F when d_r = 0 (the paper sets it to 0)."""
    chain = Digraph.family(Family.CHAIN, (1, 2, 3, 4))
    base = np.array([0.0, 0.3, 0.2, 0.5])
    other = base.copy()
    other[0] = 7.0
    assert_allclose(e11(chain, other, 2.0), e11(chain, base, 2.0), rtol=0, atol=0)


# ----------------------------------------------------------------------------- closed forms


@pytest.mark.parametrize("n", [3, 4, 6])
def test_ring_spectrum_closed_form(n: int) -> None:
    """Directed ring with uniform k_c h = a: sigma(E11) = 1 - (1 - e^-a)(1 - w^m), m = 1..n-1."""
    ring = Digraph.family(Family.RING, range(1, n + 1))
    a, h = 0.7, 3.0
    expected = 1.0 - (1.0 - np.exp(-a)) * (1.0 - np.exp(2j * np.pi * np.arange(1, n) / n))
    got = np.linalg.eigvals(e11(ring, np.full(n, a / h), h))
    # Eigenvalues of a normal-ish 5x5 matrix: error ~ 1e-15; 1e-12 for margin.
    assert_allclose(np.sort_complex(got), np.sort_complex(expected), rtol=0, atol=1e-12)
    assert_allclose(
        np.sort_complex(e11_spectrum(ring, np.full(n, a / h), h)),
        np.sort_complex(expected),
        rtol=0,
        atol=1e-12,
    )


def test_chain_spectrum_is_exact_despite_jordan_blocks() -> None:
    """Chain: E11 is similar to a triangular matrix with diagonal e^{-k_ci d_i h}.

    With equal gains it has one Jordan block of size n - 1, where plain eigvals loses
    accuracy as eps^(1/(n-1)); e11_spectrum works blockwise and stays exact.
    """
    n, h = 8, 1.0
    chain = Digraph.family(Family.CHAIN, range(1, n + 1))
    kc = np.r_[0.0, np.full(n - 1, 5.0)]
    assert_allclose(e11_spectrum(chain, kc, h), np.full(n - 1, np.exp(-5.0)), rtol=1e-13, atol=0)
    assert coordination_rho(chain, kc, h) == pytest.approx(np.exp(-5.0), rel=1e-13)
    distinct = np.r_[0.0, np.linspace(0.1, 1.0, n - 1)]
    assert_allclose(
        np.sort(e11_spectrum(chain, distinct, h).real),
        np.sort(np.exp(-distinct[1:] * h)),
        rtol=1e-12,
        atol=0,
    )


def test_e11_spectrum_matches_eigvals_on_random_graphs() -> None:
    checked = 0
    for graph, kc, h in _cases(14)[:80]:
        E = e11(graph, kc, h)
        vals, vecs = np.linalg.eig(E)
        if np.linalg.cond(vecs) > 1e6:
            continue  # nearly defective: plain eigvals is itself inaccurate
        # Well-conditioned eigenvalues: error <= cond(V) * eps * ||E|| << 1e-8.
        assert_allclose(
            np.sort_complex(e11_spectrum(graph, kc, h)), np.sort_complex(vals), rtol=0, atol=1e-8
        )
        checked += 1
    assert checked > 30


def test_large_gain_limit_is_one_minus_laplacian_spectrum() -> None:
    """Sec. VI-C: as k_ci -> inf, sigma(E11) -> 1 - sigma(D^+ L) minus the zero eigenvalue."""
    graph = Digraph.from_text(None, "2->1,3->1,1->2,4->3,2->4,1->4")
    m = GraphMatrices.of(graph)
    limit = 1.0 - np.linalg.eigvals(m.D_plus @ m.L)
    limit = np.delete(limit, np.argmin(np.abs(limit - 1.0)))  # drop the zero of D^+ L
    big = e11_spectrum(graph, np.full(4, 40.0), 1.0)  # e^{-40 d_i} ~ 4e-18
    assert_allclose(np.sort_complex(big), np.sort_complex(limit), rtol=0, atol=1e-10)
    assert_allclose(np.sort_complex(1.0 - mu_eigenvalues(m)), np.sort_complex(limit), atol=1e-10)
    # And at zero gain E11 = I.
    assert_allclose(e11_closed(m, np.zeros(4), 1.0), np.eye(3), rtol=0, atol=0)


# ----------------------------------------------------------------------------- premise checks


def test_check_theorem2_premise() -> None:
    ring = Digraph.family(Family.RING, (1, 2, 3))
    check_theorem2_premise(ring, [0.1, 0.2, 0.3], 1.0)
    with pytest.raises(NoGloballyReachableVertex, match="no globally reachable vertex"):
        check_theorem2_premise(Digraph.from_text(None, "1->3,2->3"), [0.1, 0.1, 0.1], 1.0)
    for h in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(CoordinationParameterError, match="h:"):
            check_theorem2_premise(ring, [0.1, 0.2, 0.3], h)
    with pytest.raises(CoordinationParameterError, match=r"k_c2 = 0\.0 must be > 0"):
        check_theorem2_premise(ring, [0.1, 0.0, 0.3], 1.0)
    with pytest.raises(CoordinationParameterError, match="3 gains"):
        check_theorem2_premise(ring, [0.1, 0.2], 1.0)
    with pytest.raises(CoordinationParameterError, match="finite"):
        check_theorem2_premise(ring, [0.1, float("nan"), 0.3], 1.0)
    chain = Digraph.family(Family.CHAIN, (1, 2, 3))
    check_theorem2_premise(chain, [0.0, 0.2, 0.3], 1.0)  # k_c1 = 0 allowed: d_1 = 0
    with pytest.raises(CoordinationParameterError, match="negative"):
        check_theorem2_premise(chain, [-0.1, 0.2, 0.3], 1.0)
    with pytest.raises(CoordinationParameterError, match="Kc"):
        Lambda(ring, np.ones((3, 3)))


# ----------------------------------------------------------------------------- chi map


def _simulate_period(
    graph: Digraph, kc: np.ndarray, h: float, v_L: float, chi0: np.ndarray
) -> np.ndarray:
    """Integrate (6)-(7) over one period from a reset (8): chi_hat(t) = chi(t_k) + v_L t."""
    A = graph.A
    d = A.sum(axis=1)

    def rhs(t: float, chi: np.ndarray) -> np.ndarray:
        chi_hat = chi0 + v_L * t
        return v_L - kc * d * chi + kc * (A @ chi_hat)

    sol = scipy.integrate.solve_ivp(rhs, (0.0, h), chi0, method="DOP853", rtol=1e-12, atol=1e-13)
    assert sol.success
    return np.asarray(sol.y[:, -1])


def test_chi_update_map_matches_numerical_integration() -> None:
    rng = np.random.default_rng(99)
    for _ in range(5):
        graph, kc, h = _random_case(rng)
        h = min(h, 8.0)
        v_L = float(rng.uniform(-1.0, 2.0))
        M, c = chi_update_map(graph, kc, h, v_L)
        chi = rng.normal(0.0, 10.0, graph.n)
        for _period in range(3):  # three periods, resetting the predictors each time
            direct = _simulate_period(graph, kc, h, v_L, chi)
            mapped = M @ chi + c
            # DOP853 at rtol 1e-12 on |chi| <= ~50 over <= 8 s: global error ~1e-10.
            assert_allclose(mapped, direct, rtol=0, atol=1e-8)
            chi = direct


def test_chi_update_map_consistent_with_e11() -> None:
    """G M = E11 G (theta(t_{k+1}) = E11 theta(t_k)) and consensus moves at v_L."""
    for graph, kc, h in _cases(15)[:50]:
        v_L = 1.3
        M, c = chi_update_map(graph, kc, h, v_L)
        m = GraphMatrices.of(graph)
        E = e11_closed(m, kc, h)
        # Both sides come from exponentials of O(n max k h) matrices: ~1e-13 rounding.
        assert_allclose(m.G @ M, E @ m.G, rtol=0, atol=1e-9)
        assert_allclose(M @ np.ones(graph.n), np.ones(graph.n), rtol=0, atol=1e-9)
        assert_allclose(c, v_L * h * np.ones(graph.n), rtol=0, atol=1e-9 * max(1.0, v_L * h))


def test_theta_is_difference_to_last_vehicle() -> None:
    ring = Digraph.family(Family.RING, (1, 2, 3, 4))
    chi = np.array([1.0, 4.0, -2.0, 0.5])
    assert_allclose(theta(ring, chi), chi[:3] - chi[3], rtol=0, atol=0)
    assert_allclose(theta(ring, np.full(4, 3.25)), np.zeros(3), rtol=0, atol=0)
    with pytest.raises(CoordinationParameterError, match="chi"):
        theta(ring, chi[:3])
