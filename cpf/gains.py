"""Coordination gain selection (paper Sec. VI-C).

Restricted design (14)-(15): with ``K_c = k_c h^-1 D^+`` (scalar ``k_c > 0``, dimensionless)
``expm(-K_c D h) = e^{-k_c} I`` on vehicles with neighbours, so with ``y = 1 - e^{-k_c}``

    ``E11(y) = I_{n-1} - y G D^+ F``

and the eigenvalues of ``E11`` are ``1 - y mu_i`` with ``mu_i`` the ``n - 1`` eigenvalues of
``G D^+ F``. These are the non-zero eigenvalues of ``D^+ L = D^+ F G`` (``XY`` and ``YX`` share
their non-zero spectrum, and ``G D^+ F`` is nonsingular when the graph has a globally reachable
vertex). The paper prints ``lambda_i in 1 - sigma(D^+ L) \\ {0}`` in (15); since the constraint
is ``|1 - y lambda_i| <= t`` and ``E11 = I - y G D^+ F``, the quantity that makes (15) equal to
(14) is ``lambda_i = mu_i in sigma(G D^+ F) = sigma(D^+ L) \\ {0}``, which is what is used here.
The eigenvalues move on straight lines from 1 (``y = 0``) to ``1 - mu_i`` (``y = 1``).

(15) is the SOCP ``min t  s.t.  ||[1 - y Re mu_i, -y Im mu_i]||_2 <= t,  0 <= y <= 1``, solved
with cvxpy (CLARABEL, falling back to SCS). ``k_c* = min(-ln(1 - y*), k_max)``.

The unrestricted problem (13), ``min_{k_c > 0} rho(E11(k_c))`` over the whole gain vector, is
non-convex and non-Lipschitz; :func:`per_vehicle_search` attacks it numerically (Nelder-Mead on
``log k_ci`` from the restricted optimum plus seeded random restarts).

This module is pure computation; the ``cpf gains`` command is :mod:`cpf.commands`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from cpf.errors import CoordinationParameterError, GainDesignError
from cpf.graphs import Digraph
from cpf.theory import GraphMatrices, e11_spectrum, mu_eigenvalues

__all__ = [
    "DEFAULT_K_MAX",
    "GainDesign",
    "PerVehicleResult",
    "design_gains",
    "per_vehicle_search",
    "restricted_gains",
    "socp_objective",
]

FloatArray = NDArray[np.float64]

DEFAULT_K_MAX = 5.0
"""Default cap ``k_max`` on ``k_c* = min(-ln(1 - y*), k_max)``.

It limits ``k_c`` when ``y*`` is at or near 1 (e.g. star and chain graphs, where every
``mu_i = 1`` and the SOCP optimum is ``y* = 1``, i.e. ``k_c = +inf``). With ``k_max = 5`` the
applied ``y = 1 - e^{-5} = 0.9933``, so such graphs still contract by at least ``e^{-5}``.
"""

_SOLVERS = ("CLARABEL", "SCS")


def _check_h(h: float) -> float:
    value = float(h)
    if not math.isfinite(value) or value <= 0.0:
        raise CoordinationParameterError("h", f"update period must be finite and > 0 s, got {h!r}")
    return value


def _check_k_max(k_max: float) -> float:
    value = float(k_max)
    if not math.isfinite(value) or value <= 0.0:
        raise CoordinationParameterError("k_max", f"must be finite and > 0, got {k_max!r}")
    return value


def restricted_gains(graph: Digraph, kc: float, h: float) -> tuple[float, ...]:
    """Per-vehicle gains of the restricted form ``K_c = k_c h^-1 D^+`` (1/s, id order).

    ``k_ci = k_c / (h d_i)`` for vehicles with ``d_i > 0`` and 0 for the others.
    """
    period = _check_h(h)
    d = graph.degrees
    return tuple(float(kc) / (period * float(di)) if di > 0 else 0.0 for di in d)


def socp_objective(mu: Sequence[complex] | NDArray[np.complex128], y: float) -> float:
    """``max_i |1 - y mu_i|``: the spectral radius of ``E11(y)`` by the straight-line property."""
    values = np.asarray(mu, dtype=complex)
    return float(np.max(np.abs(1.0 - float(y) * values)))


def _solve_socp(mu: NDArray[np.complex128]) -> tuple[float, float]:
    """Solve (15) for ``(y*, t*)``."""
    import cvxpy as cp  # imported here: ~1 s, only where the SOCP is solved

    y = cp.Variable()
    t = cp.Variable()
    constraints = [y >= 0.0, y <= 1.0]
    for m in mu:
        constraints.append(cp.norm(cp.hstack([1.0 - y * m.real, -y * m.imag]), 2) <= t)
    problem = cp.Problem(cp.Minimize(t), constraints)
    available = set(cp.installed_solvers())
    failures: list[str] = []
    for solver in _SOLVERS:
        if solver not in available:
            failures.append(f"{solver}: not installed")
            continue
        try:
            problem.solve(solver=solver)
        except cp.error.SolverError as exc:
            failures.append(f"{solver}: {exc}")
            continue
        if problem.status == cp.OPTIMAL and y.value is not None and t.value is not None:
            return float(np.clip(float(y.value), 0.0, 1.0)), float(t.value)
        failures.append(f"{solver}: status {problem.status}")
    raise GainDesignError("SOCP (15) failed: " + "; ".join(failures))


@dataclass(frozen=True)
class GainDesign:
    """Result of the restricted gain design (14)-(15).

    Attributes:
        kc: applied scalar gain ``k_c* = min(-ln(1 - y*), k_max)`` (dimensionless).
        y: SOCP optimum ``y*`` of (15) in [0, 1].
        y_applied: ``1 - e^{-k_c*}`` (differs from ``y`` only when ``k_max`` binds).
        socp_value: optimal ``t*`` of (15), i.e. ``rho(E11(y*))``.
        rho: ``rho(E11*)`` recomputed from the closed-form ``E11`` with the applied gains
            (spectrum by :func:`cpf.theory.e11_spectrum`).
        eigenvalues: ``sigma(E11*)``, sorted by real part then decreasing imaginary part.
        Kc: per-vehicle gains ``k_c h^-1 d_i^+`` (1/s), in ``ids`` order.
        h: update period, s.
        k_max: the cap used.
        ids: vehicle ids (matrix order).
        edges: the graph as ``"j->i,..."`` text.
    """

    kc: float
    y: float
    y_applied: float
    socp_value: float
    rho: float
    eigenvalues: tuple[complex, ...]
    Kc: tuple[float, ...]
    h: float
    k_max: float
    ids: tuple[int, ...]
    edges: str

    def to_json_dict(self) -> dict[str, Any]:
        """JSON-ready dict; complex eigenvalues as ``[re, im]`` pairs."""
        return {
            "kc": self.kc,
            "y": self.y,
            "y_applied": self.y_applied,
            "socp_value": self.socp_value,
            "rho": self.rho,
            "eigenvalues": [[z.real, z.imag] for z in self.eigenvalues],
            "Kc": list(self.Kc),
            "ids": list(self.ids),
            "h": self.h,
            "k_max": self.k_max,
            "edges": self.edges,
        }


def design_gains(graph: Digraph, h: float, k_max: float = DEFAULT_K_MAX) -> GainDesign:
    """Restricted optimal coordination gains (Sec. VI-C, (14)-(15)).

    Args:
        graph: communication graph; must have a globally reachable vertex.
        h: update period, s (> 0).
        k_max: cap on ``k_c`` (> 0), see :data:`DEFAULT_K_MAX`.

    Returns:
        The design; for the paper's directed ring on 3 vehicles with ``h = 10`` s:
        ``kc = ln 2``, ``y = 0.5``, ``rho = 0.5``, ``sigma(E11*) = 0.25 -+ 0.433i``,
        ``Kc = 0.0693`` 1/s each.

    Raises:
        NoGloballyReachableVertex: the graph has none.
        CoordinationParameterError: ``h`` or ``k_max`` out of range.
        GainDesignError: the SOCP solvers failed.
    """
    period = _check_h(h)
    cap = _check_k_max(k_max)
    m = GraphMatrices.of(graph)
    mu = mu_eigenvalues(m)
    y_star, t_star = _solve_socp(mu)
    kc = cap if y_star >= 1.0 else min(-math.log1p(-y_star), cap)
    Kc = restricted_gains(graph, kc, period)
    eigs = e11_spectrum(m, np.asarray(Kc), period)
    return GainDesign(
        kc=float(kc),
        y=y_star,
        y_applied=float(-math.expm1(-kc)),
        socp_value=t_star,
        rho=float(np.max(np.abs(eigs))),
        eigenvalues=tuple(complex(z) for z in eigs),
        Kc=Kc,
        h=period,
        k_max=cap,
        ids=graph.ids,
        edges=graph.to_text(),
    )


@dataclass(frozen=True)
class PerVehicleResult:
    """Result of the numerical search for (13) over the per-vehicle gain vector.

    Attributes:
        ids: vehicle ids (order of the vectors).
        h: update period, s.
        kc: best per-vehicle gains found (1/s); 0 for vehicles without neighbours.
        kc_restricted: the restricted optimum ``k_c* h^-1 d_i^+`` (the first start point).
        rho_restricted: ``rho(E11)`` at ``kc_restricted``.
        rho_per_vehicle: ``rho(E11)`` at ``kc`` (never above ``rho_restricted``).
        improved: ``rho_per_vehicle < rho_restricted - 1e-9``.
        restarts: number of random restarts (besides the restricted start).
        evaluations: number of ``rho(E11)`` evaluations spent.
        exponent_bounds: box for ``k_ci d_i h`` the search was confined to.
    """

    ids: tuple[int, ...]
    h: float
    kc: tuple[float, ...]
    kc_restricted: tuple[float, ...]
    rho_restricted: float
    rho_per_vehicle: float
    improved: bool
    restarts: int
    evaluations: int
    exponent_bounds: tuple[float, float]

    def to_json_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return {
            "ids": list(self.ids),
            "h": self.h,
            "kc": list(self.kc),
            "kc_restricted": list(self.kc_restricted),
            "rho_restricted": self.rho_restricted,
            "rho_per_vehicle": self.rho_per_vehicle,
            "improved": self.improved,
            "restarts": self.restarts,
            "evaluations": self.evaluations,
            "exponent_bounds": list(self.exponent_bounds),
        }


def per_vehicle_search(
    graph: Digraph,
    h: float,
    rng: np.random.Generator,
    restarts: int = 8,
    exponent_bounds: tuple[float, float] | None = None,
    k_max: float = DEFAULT_K_MAX,
) -> PerVehicleResult:
    """Numerical search for (13): ``min rho(E11(k_c))`` over per-vehicle gains.

    The search variable is, for each vehicle with ``d_i > 0``, the dimensionless exponent
    ``a_i = k_ci d_i h`` (so ``expm(-K_c D h) = diag(e^{-a_i})``; the restricted design is
    ``a_i = k_c`` for all i), searched as ``log a_i`` clipped to ``log exponent_bounds``;
    vehicles without neighbours keep ``k_ci = 0``. The default box ``(1e-4, k_max)`` applies the
    same cap as the restricted design, so ``improved`` means better under the same limit
    (``k_ci = a_i / (d_i h)`` in 1/s). Nelder-Mead runs from the restricted optimum
    (:func:`design_gains` with ``k_max``, clipped into the box) and from ``restarts`` points
    drawn log-uniformly in the box with ``rng``. The best point is kept; if nothing beats the
    exact restricted optimum, that is returned, so ``rho_per_vehicle <= rho_restricted``.
    Deterministic for a given generator state.

    Args:
        graph: communication graph with a globally reachable vertex.
        h: update period, s.
        rng: seeded generator for the restarts.
        restarts: number of random restarts (>= 0).
        exponent_bounds: ``(a_lo, a_hi)``, bounds on ``k_ci d_i h``; default ``(1e-4, k_max)``.
        k_max: cap of the restricted design (and default ``a_hi``).

    Raises:
        NoGloballyReachableVertex, CoordinationParameterError, GainDesignError.
    """
    period = _check_h(h)
    cap = _check_k_max(k_max)
    if restarts < 0:
        raise CoordinationParameterError("restarts", f"must be >= 0, got {restarts}")
    lo, hi = (1e-4, cap) if exponent_bounds is None else exponent_bounds
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo < hi):
        raise CoordinationParameterError(
            "exponent_bounds", f"need 0 < a_lo < a_hi finite, got {(lo, hi)}"
        )
    design = design_gains(graph, period, cap)
    m = GraphMatrices.of(graph)
    d = graph.degrees
    free = np.flatnonzero(d > 0)
    scale = 1.0 / (d[free] * period)  # k_ci = a_i / (d_i h)
    log_lo, log_hi = math.log(lo), math.log(hi)
    evaluations = 0

    def gains(u: FloatArray) -> FloatArray:
        k = np.zeros(graph.n)
        k[free] = np.exp(np.clip(u, log_lo, log_hi)) * scale
        return k

    def rho(k: FloatArray) -> float:
        nonlocal evaluations
        evaluations += 1
        return float(np.max(np.abs(e11_spectrum(m, k, period))))

    k_restricted = np.asarray(design.Kc)
    rho_restricted = rho(k_restricted)
    best_k, best_rho = k_restricted, rho_restricted
    u_restricted = np.log(np.clip(k_restricted[free] / scale, lo, hi))
    starts = [u_restricted] + [rng.uniform(log_lo, log_hi, free.size) for _ in range(restarts)]
    dim = free.size
    for u0 in starts:
        import scipy.optimize

        result = scipy.optimize.minimize(
            lambda u: rho(gains(u)),
            u0,
            method="Nelder-Mead",
            options={"xatol": 1e-8, "fatol": 1e-12, "maxiter": 400 * dim, "maxfev": 600 * dim},
        )
        k = gains(np.asarray(result.x, dtype=float))
        value = rho(k)
        if value < best_rho:
            best_k, best_rho = k, value
    return PerVehicleResult(
        ids=graph.ids,
        h=period,
        kc=tuple(float(v) for v in best_k),
        kc_restricted=tuple(float(v) for v in k_restricted),
        rho_restricted=rho_restricted,
        rho_per_vehicle=best_rho,
        improved=best_rho < rho_restricted - 1e-9,
        restarts=restarts,
        evaluations=evaluations,
        exponent_bounds=(lo, hi),
    )
