"""Coordination error dynamics with periodic communications (paper Sec. VI-A, VI-B).

Notation (the paper's): ``chi = xi - phi`` information states, ``chi_hat`` predictor states,
``chi_tilde = chi - chi_hat``, ``L = D - A = F G`` (:func:`cpf.graphs.factor_laplacian`, here
``G = [I_{n-1} | -1]``), coordination error ``theta = G chi``, ``z = (theta, chi_tilde)``,
``K_c = diag(k_ci)`` (units 1/s), update period ``h`` (s). Between update instants ``t_k``
``z' = Lambda z`` (10)-(11); at ``t_k`` the predictor reset (8) sets ``chi_tilde = 0``, so
``theta(t_{k+1}) = E11 theta(t_k)`` with ``E11`` the top-left ``(n-1) x (n-1)`` block of
``expm(Lambda h)`` and ``Phi = diag(I, 0) expm(Lambda h) diag(I, 0)`` (12).

Lemma 2 gives ``Lambda = P Delta P^-1`` with ``Delta = diag(-K_c D, 0_{n-1})``, hence the closed
form ``E11 = I_{n-1} - G (I_n - expm(-K_c D h)) D^+ F``; Theorem 2: ``rho(E11) < 1`` whenever
the graph has a globally reachable vertex, ``h > 0`` and ``k_ci > 0`` for every vehicle with
``d_i > 0`` (the paper sets ``k_cr = 0`` when ``d_r = 0``; such a gain multiplies zero rows of
``D``, ``A`` and ``F`` and has no effect).

Matrix-level functions take ``K_c`` as the paper's ``n x n`` diagonal matrix (a length-n vector
is accepted as its diagonal). The graph-level wrappers (:func:`e11`, :func:`coordination_rho`)
take the per-vehicle gains ``kc`` in id order and check Theorem 2's premise.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse.csgraph
from numpy.typing import ArrayLike, NDArray

from cpf.errors import CoordinationParameterError, GraphError
from cpf.graphs import Digraph, factor_laplacian

__all__ = [
    "GraphMatrices",
    "Lambda",
    "Phi",
    "check_theorem2_premise",
    "chi_update_map",
    "coordination_rho",
    "e11",
    "e11_closed",
    "e11_expm",
    "e11_spectrum",
    "lemma2",
    "mu_eigenvalues",
    "spectral_radius",
    "theta",
]

FloatArray = NDArray[np.float64]


def _frozen(a: ArrayLike) -> FloatArray:
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class GraphMatrices:
    """The matrices of Sec. VI-A for one graph (read-only arrays, id order).

    Attributes:
        A: adjacency, ``a_ij = 1`` when i receives from j.
        D: ``diag(d_i)``, number of neighbours.
        L: ``D - A``.
        D_plus: ``diag(d_i^+)``.
        F, G: ``L = F G`` from :func:`cpf.graphs.factor_laplacian`.
    """

    A: FloatArray
    D: FloatArray
    L: FloatArray
    D_plus: FloatArray
    F: FloatArray
    G: FloatArray

    @property
    def n(self) -> int:
        """Number of vehicles."""
        return int(self.A.shape[0])

    @functools.cached_property
    def spectral_blocks(self) -> tuple[SpectralBlock, ...]:
        """Strongly connected components prepared for :func:`e11_spectrum` (computed once)."""
        return _compute_blocks(self)

    @classmethod
    def from_adjacency(cls, A: ArrayLike) -> GraphMatrices:
        """Build from an adjacency matrix (row = receiver).

        Raises:
            GraphError: ``A`` is not square with n >= 2, or has a non-zero diagonal.
            NoGloballyReachableVertex: ``rank L != n - 1``.
        """
        a = np.asarray(A, dtype=float)
        if a.ndim != 2 or a.shape[0] != a.shape[1] or a.shape[0] < 2:
            raise GraphError(f"adjacency must be square with n >= 2, got shape {a.shape}")
        if np.any(np.diag(a) != 0.0):
            raise GraphError("adjacency has self loops (non-zero diagonal)")
        d = a.sum(axis=1)
        lap = np.diag(d) - a
        F, G = factor_laplacian(lap)
        d_plus = np.divide(1.0, d, out=np.zeros_like(d), where=d > 0)
        return cls(
            _frozen(a),
            _frozen(np.diag(d)),
            _frozen(lap),
            _frozen(np.diag(d_plus)),
            _frozen(F),
            _frozen(G),
        )

    @classmethod
    def of(cls, graph: Digraph) -> GraphMatrices:
        """Matrices of ``graph``.

        Raises:
            NoGloballyReachableVertex: the graph has none (message names the graph).
        """
        graph.require_globally_reachable()
        return cls.from_adjacency(graph.A)


def _matrices(source: Digraph | GraphMatrices) -> GraphMatrices:
    return source if isinstance(source, GraphMatrices) else GraphMatrices.of(source)


def _as_Kc(Kc: ArrayLike, n: int) -> FloatArray:
    """Validate ``K_c`` (n x n diagonal, or length-n diagonal) and return the matrix."""
    k = np.asarray(Kc, dtype=float)
    if k.ndim == 1:
        k = np.diag(k)
    if k.shape != (n, n):
        raise CoordinationParameterError("Kc", f"expected {n} x {n} diagonal, got {k.shape}")
    if not np.all(np.isfinite(k)):
        raise CoordinationParameterError("Kc", "gains must be finite")
    if np.any(k - np.diag(np.diag(k)) != 0.0):
        raise CoordinationParameterError("Kc", "K_c = diag(k_ci) must be diagonal")
    return k


def _as_h(h: float) -> float:
    value = float(h)
    if not np.isfinite(value):
        raise CoordinationParameterError("h", f"period must be finite, got {h!r}")
    return value


def Lambda(source: Digraph | GraphMatrices, Kc: ArrayLike) -> FloatArray:
    """``Lambda`` of (11): ``[[-G K_c F, -G K_c A], [-K_c F, -K_c A]]``, size ``2n - 1``.

    Args:
        source: the graph (must have a globally reachable vertex) or its matrices.
        Kc: ``K_c = diag(k_ci)``, 1/s.
    """
    m = _matrices(source)
    k = _as_Kc(Kc, m.n)
    return np.block([[-m.G @ k @ m.F, -m.G @ k @ m.A], [-k @ m.F, -k @ m.A]])


def Phi(Lam: ArrayLike, h: float) -> FloatArray:
    """``Phi`` of (12): ``diag(I_{n-1}, 0_n) expm(Lambda h) diag(I_{n-1}, 0_n)``.

    ``n - 1`` is inferred from the size ``2n - 1`` of ``Lambda``; ``h`` in s.
    """
    lam = np.asarray(Lam, dtype=float)
    size = lam.shape[0]
    if lam.ndim != 2 or lam.shape[1] != size or size < 3 or size % 2 != 1:
        raise GraphError(f"Lambda must be square of odd size 2n - 1 >= 3, got shape {lam.shape}")
    m = (size - 1) // 2
    selector = np.zeros((size, size))
    selector[:m, :m] = np.eye(m)
    out: FloatArray = selector @ scipy.linalg.expm(lam * _as_h(h)) @ selector
    return out


def lemma2(
    A: ArrayLike, D: ArrayLike, F: ArrayLike, G: ArrayLike, Kc: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Lemma 2: ``(P, Delta, P^-1)`` with ``Lambda = P Delta P^-1``.

    ``Delta = [[-K_c D, 0_{n x (n-1)}], [0_{(n-1) x n}, 0_{n-1}]]``,
    ``P = [[G, I_{n-1} - G D^+ F], [I_n, -D^+ F]]``,
    ``P^-1 = [[D^+ F, I_n - D^+ (D - A)], [I_{n-1}, -G]]``.

    All three are ``(2n-1) x (2n-1)`` (the paper prints ``P, Delta in R^{n x n}`` and
    ``I_{n-1}`` in the top-right block of ``P^-1``; block sizes force ``2n - 1`` and ``I_n``,
    and only then does ``P P^-1 = I`` hold). ``P^-1`` is the printed closed form, not a
    numerical inverse. The identity holds for any diagonal ``K_c``: rows of ``F`` and ``A``
    vanish where ``d_i = 0``, so ``K_c D D^+ F = K_c F`` and ``K_c D (I - D^+ L) = K_c A``.
    """
    a = np.asarray(A, dtype=float)
    d = np.asarray(D, dtype=float)
    f = np.asarray(F, dtype=float)
    g = np.asarray(G, dtype=float)
    n = a.shape[0]
    if a.shape != (n, n) or d.shape != (n, n) or f.shape != (n, n - 1) or g.shape != (n - 1, n):
        raise GraphError(
            f"inconsistent shapes A {a.shape}, D {d.shape}, F {f.shape}, G {g.shape} for n = {n}"
        )
    k = _as_Kc(Kc, n)
    diag_d = np.diag(d)
    d_plus = np.diag(np.divide(1.0, diag_d, out=np.zeros_like(diag_d), where=diag_d > 0))
    i_n, i_m = np.eye(n), np.eye(n - 1)
    P = np.block([[g, i_m - g @ d_plus @ f], [i_n, -d_plus @ f]])
    Delta = np.zeros((2 * n - 1, 2 * n - 1))
    Delta[:n, :n] = -k @ d
    P_inv = np.block([[d_plus @ f, i_n - d_plus @ (d - a)], [i_m, -g]])
    return P, Delta, P_inv


def e11_closed(source: Digraph | GraphMatrices, Kc: ArrayLike, h: float) -> FloatArray:
    """Closed-form ``E11 = I_{n-1} - G (I_n - expm(-K_c D h)) D^+ F`` (after Lemma 2).

    ``K_c D`` is diagonal, so its exponential is taken entrywise (``-expm1`` for accuracy
    when ``k_ci d_i h`` is small).
    """
    m = _matrices(source)
    k = _as_Kc(Kc, m.n)
    w = -np.expm1(-np.diag(k) * np.diag(m.D) * _as_h(h))
    out: FloatArray = np.eye(m.n - 1) - m.G @ (w[:, None] * (m.D_plus @ m.F))
    return out


def e11_expm(source: Digraph | GraphMatrices, Kc: ArrayLike, h: float) -> FloatArray:
    """``E11`` as the top-left ``(n-1) x (n-1)`` block of ``scipy.linalg.expm(Lambda h)``."""
    m = _matrices(source)
    out: FloatArray = scipy.linalg.expm(Lambda(m, Kc) * _as_h(h))[: m.n - 1, : m.n - 1]
    return out


def spectral_radius(M: ArrayLike) -> float:
    """``rho(M) = max |lambda_i(M)|`` (0 for an empty matrix)."""
    mat = np.asarray(M, dtype=float)
    if mat.size == 0:
        return 0.0
    return float(np.max(np.abs(np.linalg.eigvals(mat))))


@dataclass(frozen=True, eq=False)
class SpectralBlock:
    """One strongly connected component of the information flow, for :func:`e11_spectrum`.

    Attributes:
        members: matrix indices of the component's vehicles.
        root: True for the unique source component (the globally reachable vertices).
        DpL: ``(D^+ L)[C, C]`` for a non-root block (empty for the root).
        G_sub, DpF_sub: ``G_c`` and ``D_c^+ F_c`` of the root component's own factorization
            (empty unless root with more than one vehicle).
    """

    members: NDArray[np.intp]
    root: bool
    DpL: FloatArray
    G_sub: FloatArray
    DpF_sub: FloatArray


def _compute_blocks(m: GraphMatrices) -> tuple[SpectralBlock, ...]:
    n_comp, labels = scipy.sparse.csgraph.connected_components(
        m.A, directed=True, connection="strong"
    )
    dpl = m.D_plus @ m.L
    empty = np.zeros((0, 0))
    blocks: list[SpectralBlock] = []
    for comp in range(n_comp):
        members = np.flatnonzero(labels == comp)
        outside = np.flatnonzero(labels != comp)
        if np.any(m.A[np.ix_(members, outside)] != 0.0):
            blocks.append(
                SpectralBlock(members, False, _frozen(dpl[np.ix_(members, members)]), empty, empty)
            )
        elif members.size > 1:
            sub = GraphMatrices.from_adjacency(m.A[np.ix_(members, members)])
            blocks.append(SpectralBlock(members, True, empty, sub.G, _frozen(sub.D_plus @ sub.F)))
        else:
            blocks.append(SpectralBlock(members, True, empty, empty, empty))
    if sum(b.root for b in blocks) != 1:  # pragma: no cover - rank L = n - 1 was checked
        raise GraphError("internal error: expected exactly one source component")
    return tuple(blocks)


def _blockwise_spectrum(m: GraphMatrices, w: FloatArray) -> NDArray[np.complex128]:
    """``sigma(I_{n-1} - G diag(w) D^+ F)`` via the strongly connected components.

    ``T = I_n - diag(w) D^+ L`` has the same spectrum plus one eigenvalue 1 (``XY``/``YX``
    share their non-zero spectrum). Ordering vehicles by strongly connected components
    (sources first) makes ``T`` block lower-triangular, so ``sigma(T)`` is the union of the
    diagonal blocks' spectra. The unique source component (the globally reachable vertices)
    receives only from itself; its block carries the eigenvalue 1, which is removed exactly by
    evaluating the ``E11`` form on that sub-graph. This avoids ``eigvals`` on matrices with
    large Jordan blocks (chains, trees), where rounding moves eigenvalues by ``O(eps^(1/m))``.
    """
    values: list[NDArray[np.complex128]] = []
    for block in m.spectral_blocks:
        w_c = w[block.members]
        if not block.root:
            t = np.eye(block.members.size) - w_c[:, None] * block.DpL
        elif block.members.size > 1:
            t = np.eye(block.members.size - 1) - block.G_sub @ (w_c[:, None] * block.DpF_sub)
        else:
            continue
        values.append(np.linalg.eigvals(t).astype(complex))
    out = np.concatenate(values) if values else np.zeros(0, dtype=complex)
    order = np.lexsort((-out.imag.round(12), out.real.round(12)))
    return np.asarray(out[order], dtype=np.complex128)


def e11_spectrum(
    source: Digraph | GraphMatrices, Kc: ArrayLike, h: float
) -> NDArray[np.complex128]:
    """``sigma(E11)``, computed blockwise on strongly connected components (robust for trees).

    Equal (as a multiset) to ``eigvals(e11_closed(source, Kc, h))`` up to rounding; sorted by
    real part, then decreasing imaginary part.
    """
    m = _matrices(source)
    k = _as_Kc(Kc, m.n)
    w = -np.expm1(-np.diag(k) * np.diag(m.D) * _as_h(h))
    return _blockwise_spectrum(m, w)


def mu_eigenvalues(source: Digraph | GraphMatrices) -> NDArray[np.complex128]:
    """``mu_i in sigma(G D^+ F) = sigma(D^+ L)`` minus one 0; ``sigma(E11(y)) = 1 - y mu_i``.

    Computed blockwise as ``1 - sigma(I - G D^+ F)`` (see :func:`e11_spectrum`).
    """
    m = _matrices(source)
    out: NDArray[np.complex128] = 1.0 - _blockwise_spectrum(m, np.ones(m.n))
    return out


def check_theorem2_premise(graph: Digraph, kc: Sequence[float] | ArrayLike, h: float) -> None:
    """Check Theorem 2's premise: globally reachable vertex, ``h > 0``, ``k_ci > 0`` if ``d_i > 0``.

    Args:
        graph: communication graph.
        kc: per-vehicle gains ``k_ci`` (1/s) in ``graph.ids`` order; where ``d_i = 0`` any
            finite ``k_ci >= 0`` is accepted (the paper sets it to 0; it has no effect).
        h: update period, s.

    Raises:
        NoGloballyReachableVertex: the graph has none.
        CoordinationParameterError: ``h`` or ``kc`` violate the premise (names which).
    """
    graph.require_globally_reachable()
    value = float(h)
    if not np.isfinite(value) or value <= 0.0:
        raise CoordinationParameterError("h", f"update period must be finite and > 0 s, got {h!r}")
    k = np.asarray(kc, dtype=float)
    if k.shape != (graph.n,):
        raise CoordinationParameterError(
            "kc", f"expected {graph.n} gains (one per vehicle {list(graph.ids)}), got {k.shape}"
        )
    if not np.all(np.isfinite(k)):
        raise CoordinationParameterError("kc", "gains must be finite")
    d = graph.degrees
    for idx, vid in enumerate(graph.ids):
        if d[idx] > 0 and k[idx] <= 0.0:
            raise CoordinationParameterError(
                "kc",
                f"k_c{vid} = {k[idx]} must be > 0: vehicle {vid} has {int(d[idx])} neighbour(s)",
            )
        if k[idx] < 0.0:
            raise CoordinationParameterError("kc", f"k_c{vid} = {k[idx]} must not be negative")


def e11(graph: Digraph, kc: Sequence[float] | ArrayLike, h: float) -> FloatArray:
    """Closed-form ``E11`` for per-vehicle gains ``kc`` (1/s, id order) and period ``h`` (s).

    Checks :func:`check_theorem2_premise` first.
    """
    check_theorem2_premise(graph, kc, h)
    return e11_closed(GraphMatrices.of(graph), np.asarray(kc, dtype=float), h)


def coordination_rho(graph: Digraph, kc: Sequence[float] | ArrayLike, h: float) -> float:
    """``rho(E11)``: per-period contraction factor of ``theta`` at update instants.

    Checks :func:`check_theorem2_premise`; uses :func:`e11_spectrum`.
    """
    check_theorem2_premise(graph, kc, h)
    spectrum = e11_spectrum(GraphMatrices.of(graph), np.asarray(kc, dtype=float), h)
    return float(np.max(np.abs(spectrum)))


def theta(graph: Digraph, chi: ArrayLike) -> FloatArray:
    """Coordination error ``theta = G chi`` (``chi_k - chi_n`` in id order), length n - 1."""
    x = np.asarray(chi, dtype=float)
    if x.shape != (graph.n,):
        raise CoordinationParameterError("chi", f"expected {graph.n} values, got {x.shape}")
    out: FloatArray = GraphMatrices.of(graph).G @ x
    return out


def chi_update_map(
    graph: Digraph, kc: Sequence[float] | ArrayLike, h: float, v_L: float
) -> tuple[FloatArray, FloatArray]:
    """Exact one-period map ``chi(t_{k+1}^-) = M chi(t_k) + c`` of the closed loop (6)-(8).

    On ``[t_k, t_{k+1})`` the loop (9a)-(9b) is linear and time-invariant in the augmented
    state ``s = [chi; chi_hat; 1]`` (length 2n + 1)::

        s' = S s,  S = [[-K_c D, K_c A, v_L 1],
                        [   0,     0,   v_L 1],
                        [   0,     0,     0  ]]

    and the reset (8)/(9c) at ``t_k`` gives ``s(t_k) = [chi(t_k); chi(t_k); 1]`` (every replica
    of ``chi_hat_j`` equals ``chi_j(t_k)``; the predictors then move at ``v_L``). Hence
    ``chi(t_{k+1}^-) = [I 0 0] expm(S h) s(t_k)``, i.e. ``M = E[:n, :n] + E[:n, n:2n]`` and
    ``c = E[:n, 2n]`` with ``E = expm(S h)``. Consistency with the error dynamics:
    ``G M = E11 G`` and ``c = v_L h 1`` (consensus moves at the leader speed).

    Args:
        graph: communication graph (no premise check beyond shapes; any graph works here).
        kc: per-vehicle gains ``k_ci`` (1/s), id order.
        h: period, s.
        v_L: leader speed (units of xi per s; the paper's example uses 1 s^-1).

    Returns:
        ``(M, c)``: n x n matrix and length-n vector.
    """
    n = graph.n
    k = np.asarray(kc, dtype=float)
    if k.shape != (n,) or not np.all(np.isfinite(k)):
        raise CoordinationParameterError("kc", f"expected {n} finite gains, got {k!r}")
    period = _as_h(h)
    a = graph.A
    S = np.zeros((2 * n + 1, 2 * n + 1))
    S[:n, :n] = -np.diag(k * a.sum(axis=1))
    S[:n, n : 2 * n] = k[:, None] * a
    S[: 2 * n, 2 * n] = float(v_L)
    E = scipy.linalg.expm(S * period)
    M: FloatArray = E[:n, :n] + E[:n, n : 2 * n]
    c: FloatArray = E[:n, 2 * n].copy()
    return M, c


def delayed_reset_speed(a: float, h: float, tau: float, v_L: float, compensated: bool) -> float:
    """Common speed of the information states in steady state with a constant delay.

    Every reset (8) of period k happens at t_k + tau (0 <= tau < h) instead of t_k, and
    every vehicle has the same a = k_ci d_i (1/s), as with the restricted gains
    K_c = k_c h^-1 D^+ (then a = k_c / h).  In the consensus mode all chi_i equal c(t),
    all predictors equal chi_hat(t), and e = c - chi_hat obeys e' = -a e between resets
    with, at t_k + tau, chi_hat := c(t_k) + delta, delta = v_L tau with delay
    compensation (the predictor model (7)) and 0 with the plain reset.  The periodic
    solution has e(t_k + tau^+) = E with

        E (1 + exp(-a (h - tau)) - exp(-a h)) = v_L tau - delta,

    and c advances per period by v_L h - E (1 - exp(-a h)), so the common speed is

        s = v_L - E (1 - exp(-a h)) / h.

    Compensated: E = 0 and s = v_L exactly (the paper's behaviour).  Plain reset:
    s = v_L [1 - tau (1 - e^{-ah}) / (h (1 + e^{-a(h-tau)} - e^{-ah}))] < v_L: the
    formation pattern is unchanged (a uniform input does not affect the disagreement)
    but the whole fleet falls behind the schedule xi = v_L t, so the path followers see
    zeta = R (s - v_L) != 0 and their errors settle at a non-zero value.

    Args:
        a: k_ci d_i, 1/s (> 0).  h: period, s.  tau: delay, s, in [0, h).
        v_L: leader speed, 1/s.  compensated: delay-compensated resets.
    """
    if not (a > 0 and h > 0 and 0 <= tau < h):
        raise CoordinationParameterError("tau", "need a > 0, h > 0 and 0 <= tau < h")
    delta = v_L * tau if compensated else 0.0
    E = (v_L * tau - delta) / (1.0 + np.exp(-a * (h - tau)) - np.exp(-a * h))
    return float(v_L - E * (1.0 - np.exp(-a * h)) / h)
