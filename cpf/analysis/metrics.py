"""Metrics of a run, as pure functions of numpy arrays (no I/O).

Notation is the paper's: ``chi_i = xi_i - phi_i`` information states, update
instants ``t_k = t0 + k h``, ``E11`` the per-period map of the coordination error
``theta = G chi`` and ``rho = rho(E11)`` its spectral radius.

Coordination error used for the measured rate.  ``theta = G chi`` with
``G = [I | -1]`` is not an orthonormal coordinate of the disagreement, so
``||theta_{k+1}|| / ||theta_k||`` is not exactly ``rho`` even when every mode
contracts by ``rho``.  We use the disagreement ``e_k = chi(t_k^-) - mean(chi(t_k^-)) 1``
(the orthogonal projection ``P = I - 1 1^T / n`` of ``chi``): with the ideal
network ``chi(t_{k+1}^-) = M chi(t_k^-) + v_L h 1`` (:func:`cpf.theory.chi_update_map`),
``M 1 = 1``, hence ``e_{k+1} = B e_k`` with ``B = P M P``, whose spectrum is that of
``E11`` plus a 0 (:func:`chi_map` gives ``M`` in closed form).  For a normal ``B``
(the directed ring with equal gains is circulant) ``||e_{k+1}|| <= rho ||e_k||``; in the
paper's 3-vehicle ring both modes have modulus ``rho``, so ``||e_{k+1}|| = rho ||e_k||``
exactly (for ``K_c = ln 2 / h``, ``rho = |1/2 + 1/2 exp(2 pi i / 3)| = 1/2``).

* ``rho_measured``: geometric mean of the per-period contraction
  ``(||e_{k+1}|| / ||e_k||)^(1/dk)`` over the periods in which both norms are above
  the noise floor ``noise_rel * max(1, max |chi|)``, i.e.
  ``exp(sum log(||e_{k+1}|| / ||e_k||) / sum dk)``; a least-squares slope of
  ``log ||e_k||`` against ``k`` is reported next to it.
* The theory bound: ``||e_k|| <= C rho^(k - k0) ||e_{k0}||`` with
  ``C = max_{m <= K} ||B^m||_2 / rho^m`` over the horizon ``K`` of the segment
  (``C = 1`` for a normal ``B``), ``k0`` the first instant of the topology segment.
  A period is flagged when the measured norm exceeds
  ``(1 + rel_tol) C rho^(k - k0) ||e_{k0}|| + floor``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cpf.graphs import Digraph

FloatArray = NDArray[np.floating[Any]]
IntArray = NDArray[np.int64]

NOISE_REL = 1e-9
"""Noise floor of ||e_k|| relative to max(1, max |chi|) (double rounding accumulated over
the integration is ~1e-13 relative; 1e-9 keeps well clear of it)."""
BOUND_REL_TOL = 1e-6
"""Relative slack of the theory bound (RK4 integration error of the linear chi dynamics
is ~(k_c dt)^5 / 120 per step, far below this)."""


def _f(x: float | np.floating | None) -> float | None:
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def quantile(x: ArrayLike, q: float) -> float | None:
    """``q``-quantile (linear interpolation) of the finite values of ``x``, None if none."""
    return quantiles(x, (q,))[0]


def quantiles(x: ArrayLike, qs: Sequence[float]) -> list[float | None]:
    """Several quantiles with one sort; numpy's default ("linear") definition."""
    a = np.asarray(x, dtype=float)
    a = np.sort(a[np.isfinite(a)])
    n = a.size
    if n == 0:
        return [None for _ in qs]
    out: list[float | None] = []
    for q in qs:
        pos = q * (n - 1)
        lo = math.floor(pos)
        hi = min(lo + 1, n - 1)
        out.append(float(a[lo] + (pos - lo) * (a[hi] - a[lo])))
    return out


# --------------------------------------------------------------------------- path following
def path_following(t: FloatArray, pf_error: FloatArray, settle_t: float) -> dict[str, object]:
    """Path-following error summary of one vehicle.

    Args:
        t: sample times, s (ascending).
        pf_error: ``||p - p_d(gamma)||``, m (nan for a virtual vehicle).
        settle_t: the max/rms "after settling" use the samples with ``t >= settle_t``, s.
    """
    ok = np.isfinite(pf_error)
    if not ok.any():
        return {
            "virtual": True,
            "pf_error_final": None,
            "pf_error_max": None,
            "pf_error_max_after_settle": None,
            "pf_error_rms_after_settle": None,
        }
    tt, e = t[ok], pf_error[ok]
    after = e[tt >= settle_t]
    return {
        "virtual": False,
        "pf_error_final": float(e[-1]),
        "pf_error_max": float(e.max()),
        "pf_error_max_after_settle": float(after.max()) if after.size else None,
        "pf_error_rms_after_settle": float(np.sqrt(np.mean(after**2))) if after.size else None,
    }


# --------------------------------------------------------------------------- alignment
def common_instants(times: Sequence[IntArray]) -> tuple[IntArray, list[IntArray]]:
    """Instants (ns) present in every array and, per array, the index of each one.

    Each array must be sorted ascending; duplicates keep their first occurrence.
    """
    if not times:
        return np.zeros(0, dtype=np.int64), []
    first = times[0]
    if all(t.shape == first.shape and np.array_equal(t, first) for t in times[1:]):
        if first.size < 2 or bool(np.all(first[1:] > first[:-1])):
            ar = np.arange(first.size)
            return first, [ar for _ in times]  # the usual case: same instants everywhere
    common = first
    for t in times[1:]:
        common = np.intersect1d(common, t, assume_unique=False)
    common = np.unique(common)
    idx = [np.searchsorted(t, common, side="left") for t in times]
    return common, idx


# --------------------------------------------------------------------------- along path
def along_path_pairs(ids: Sequence[int]) -> list[tuple[int, int]]:
    """The pairs reported: consecutive ids (Fig. 4's xi_12, xi_23) and (first, last)."""
    s = sorted(ids)
    pairs = [(s[k], s[k + 1]) for k in range(len(s) - 1)]
    if len(s) > 2:
        pairs.append((s[0], s[-1]))
    return pairs


def along_path(
    t: FloatArray,
    xi_i: FloatArray,
    xi_j: FloatArray,
    phi_i: FloatArray,
    phi_j: FloatArray,
    settle_t: float,
) -> dict[str, float | None]:
    """``xi_i - xi_j`` against the desired ``phi_i - phi_j`` at common instants ``t`` (s)."""
    if t.size == 0:
        return {
            "final": None,
            "desired_final": None,
            "error_final": None,
            "error_max_after_settle": None,
        }
    d = xi_i - xi_j
    want = phi_i - phi_j
    err = d - want
    after = np.abs(err[t >= settle_t])
    return {
        "final": float(d[-1]),
        "desired_final": float(want[-1]),
        "error_final": float(err[-1]),
        "error_max_after_settle": float(after.max()) if after.size else None,
    }


# --------------------------------------------------------------------------- formation settling
def formation_error(xi: FloatArray, phi_target: FloatArray) -> FloatArray:
    """``max_i |(xi_i - mean xi) - (phi*_i - mean phi*)|`` per instant (rows = instants), m.

    Invariant to a common shift of ``xi``: it measures the shape of the formation against
    the target offsets ``phi*`` only.
    """
    dev = (xi - xi.mean(axis=1, keepdims=True)) - (phi_target - phi_target.mean())
    out: FloatArray = np.max(np.abs(dev), axis=1)
    return out


def settling_time(
    t: FloatArray, err: FloatArray, t_event: float, t_stop: float, tol: float
) -> float | None:
    """Time after ``t_event`` from which ``err <= tol`` holds until ``t_stop`` (s).

    None if the error is still above ``tol`` at the last sample before ``t_stop``;
    0 if it never exceeds ``tol`` in the window.
    """
    w = (t >= t_event) & (t < t_stop)
    if not w.any():
        return None
    tw, ew = t[w], err[w]
    above = np.flatnonzero(ew > tol)
    if above.size == 0:
        return 0.0
    last = int(above[-1])
    if last == tw.size - 1:
        return None
    return float(tw[last + 1] - t_event)


# --------------------------------------------------------------------------- coordination
def disagreement_norms(chi: FloatArray) -> FloatArray:
    """``||chi_k - mean(chi_k) 1||_2`` for each row ``chi_k`` (rows = update instants)."""
    e = chi - chi.mean(axis=1, keepdims=True)
    out: FloatArray = np.linalg.norm(e, axis=1)
    return out


def chi_map(graph: Digraph, kc: Sequence[float], h: float) -> FloatArray:
    """``M`` of ``chi(t_{k+1}^-) = M chi(t_k^-) + v_L h 1`` in closed form.

    ``S`` of :func:`cpf.theory.chi_update_map` is block upper-triangular with diagonal
    block ``-K_c D``, so ``expm(S h)`` has ``expm(-K_c D h)`` and
    ``(K_c D)^-1 (I - expm(-K_c D h)) K_c A`` in its first block row, i.e.
    ``M = I - diag(w) D^+ L`` with ``w_i = 1 - exp(-k_ci d_i h)`` (the ``T`` of
    :func:`cpf.theory.e11_spectrum`).  O(n^2) instead of an expm of size 2n + 1; the tests
    check it against :func:`cpf.theory.chi_update_map`.
    """
    a = graph.A
    d = a.sum(axis=1)
    k = np.asarray(kc, dtype=float)
    w = -np.expm1(-k * d * float(h))
    dplus = np.divide(1.0, d, out=np.zeros_like(d), where=d > 0)
    L = np.diag(d) - a
    out: FloatArray = np.eye(graph.n) - (w * dplus)[:, None] * L
    return out


def disagreement_map(graph: Digraph, kc: Sequence[float], h: float) -> FloatArray:
    """``B = P M P``: the one-period map of ``e = P chi`` under the ideal network."""
    M = chi_map(graph, kc, h)
    n = graph.n
    P = np.eye(n) - np.full((n, n), 1.0 / n)
    out: FloatArray = P @ M @ P
    return out


def transient_constant(B: FloatArray, rho: float, horizon: int) -> float:
    """``C = max_{0 <= m <= horizon} ||B^m||_2 / rho^m`` (1 for a normal ``B``).

    For ``rho = 0`` (a nilpotent map) returns ``max_m ||B^m||_2`` over ``m`` with
    ``B^m != 0`` (the bound then uses ``||B^m||`` directly).
    """
    comm = B @ B.T - B.T @ B
    scale = max(1.0, float(np.linalg.norm(B)) ** 2)
    if rho > 0.0 and float(np.linalg.norm(comm)) <= 1e-12 * scale:
        return 1.0
    c = 1.0
    Bm = np.eye(B.shape[0])
    for m in range(1, horizon + 1):
        Bm = Bm @ B
        nm = float(np.linalg.norm(Bm, 2))
        if rho > 0.0:
            c = max(c, nm / rho**m)
        else:
            c = max(c, nm)
    return c


@dataclass(frozen=True)
class Contraction:
    """Measured contraction of the disagreement over one topology segment.

    Attributes:
        k: period index of each instant (``round((t_k - t0) / h)``).
        t: the instants, s.
        norms: ``||e_k||``.
        ratio: per-period contraction ``(||e_{k+1}|| / ||e_k||)^(1/dk)`` for each
            consecutive pair (nan where either norm is at or below the floor).
        floor: noise floor used.
        rho_measured: geometric mean of ``ratio`` (None if no period is above the floor).
        rho_lsq: ``exp`` of the least-squares slope of ``log ||e_k||`` (None if < 2 points).
        bound: theory bound at each instant.
        flagged: indices (into ``k``) where ``norms > bound``.
        C: transient constant used.
    """

    k: IntArray
    t: FloatArray
    norms: FloatArray
    ratio: FloatArray
    floor: float
    rho_measured: float | None
    rho_lsq: float | None
    bound: FloatArray
    flagged: IntArray
    C: float


def contraction(
    t: FloatArray,
    k: IntArray,
    chi: FloatArray,
    rho: float,
    C: float,
    *,
    noise_rel: float = NOISE_REL,
    rel_tol: float = BOUND_REL_TOL,
    anchor: float | None = None,
) -> Contraction:
    """Measured contraction and the theory check for one segment (see module docstring).

    Args:
        t: update instants, s (ascending); k: their period indices.
        chi: ``chi(t_k^-)``, rows = instants, columns = vehicles.
        rho: predicted contraction per period; C: transient constant.
        anchor: the bound's value at the segment's first instant (None: the measured
            ``||e_0||``).  After a topology switch the previous segment's bound at the
            switch instant: ``||e_ks|| <= B(ks)``, so ``C rho^m B(ks)`` still bounds the
            error and the bound carries over the switch instead of restarting from the
            (already small) measured error.
    """
    norms = disagreement_norms(chi) if chi.size else np.zeros(0)
    scale = max(1.0, float(np.max(np.abs(chi)))) if chi.size else 1.0
    floor = noise_rel * scale
    if norms.size >= 2:
        dk = np.diff(k).astype(float)
        valid = (norms[:-1] > floor) & (norms[1:] > floor) & (dk > 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            lr = np.where(valid, np.log(norms[1:] / norms[:-1]) / np.where(dk > 0, dk, 1.0), np.nan)
        ratio = np.exp(lr)
        if valid.any():
            rho_meas: float | None = float(np.exp(np.sum(lr[valid] * dk[valid]) / dk[valid].sum()))
        else:
            rho_meas = None
        above = norms > floor
        if above.sum() >= 2:
            slope = np.polyfit(k[above].astype(float), np.log(norms[above]), 1)[0]
            rho_lsq: float | None = float(np.exp(slope))
        else:
            rho_lsq = None
    else:
        ratio = np.zeros(0)
        rho_meas = rho_lsq = None
    if norms.size:
        m = (k - k[0]).astype(float)
        e0 = float(norms[0]) if anchor is None else float(anchor)
        bound = (1.0 + rel_tol) * C * np.power(rho, m) * e0 + floor
        if rho == 0.0:
            bound = np.where(m == 0, e0, C * e0) * (1.0 + rel_tol) + floor
        flagged = np.flatnonzero(norms > bound).astype(np.int64)
    else:
        bound = np.zeros(0)
        flagged = np.zeros(0, dtype=np.int64)
    return Contraction(k, t, norms, ratio, floor, rho_meas, rho_lsq, bound, flagged, C)


# --------------------------------------------------------------------------- network
def age_of_information(sample_ns: IntArray, deliver_ns: IntArray, send_ns: IntArray) -> FloatArray:
    """Age of information of one edge at the receiver's sample instants, s.

    ``AoI(t) = t - max{t_send : t_deliver < t}``: the age of the freshest neighbour state
    that the receiver holds just before ``t`` (the left limit, like the samples).  nan
    before the first delivery.
    """
    if sample_ns.size == 0:
        return np.zeros(0)
    if deliver_ns.size == 0:
        return np.full(sample_ns.size, np.nan)
    order = np.argsort(deliver_ns, kind="stable")
    d = deliver_ns[order]
    freshest = np.maximum.accumulate(send_ns[order])
    pos = np.searchsorted(d, sample_ns, side="left") - 1
    out = np.full(sample_ns.size, np.nan)
    ok = pos >= 0
    out[ok] = (sample_ns[ok] - freshest[pos[ok]]) * 1e-9
    return out


@dataclass(frozen=True)
class EdgeStats:
    """Per-edge network statistics (delays and ages in s).

    Attributes:
        sent: transmissions routed on the edge (distinct transmission sequence numbers).
        delivered: transmissions delivered at least once.
        duplicates: extra copies delivered (the network duplicated the message).
        dropped: dropped transmissions by reason (sent = delivered + sum(dropped)).
        delay_*: over every delivered copy.  aoi_*: see :func:`age_of_information`
            (aoi_samples: the defined ones).
    """

    sent: int
    delivered: int
    duplicates: int
    dropped: dict[str, int]
    delay_p50: float | None
    delay_p99: float | None
    delay_max: float | None
    aoi_p50: float | None
    aoi_p99: float | None
    aoi_max: float | None
    aoi_samples: int

    def to_json(self) -> dict[str, object]:
        return {
            "sent": self.sent,
            "delivered": self.delivered,
            "duplicates": self.duplicates,
            "dropped": dict(sorted(self.dropped.items())),
            "dropped_total": sum(self.dropped.values()),
            "delay_p50": self.delay_p50,
            "delay_p99": self.delay_p99,
            "delay_max": self.delay_max,
            "aoi_p50": self.aoi_p50,
            "aoi_p99": self.aoi_p99,
            "aoi_max": self.aoi_max,
            "aoi_samples": self.aoi_samples,
        }


def edge_stats(
    tx_seq: IntArray,
    delivered: NDArray[np.bool_],
    reasons: Sequence[str | None],
    delay: FloatArray,
    aoi: FloatArray,
) -> EdgeStats:
    """Statistics of the events of one edge: one event per copy delivered, or one drop.

    Args:
        tx_seq: transmission sequence number of each event.
        delivered: event outcome.  reasons: drop reason per event (None if delivered).
        delay: delivery delay per event, s (nan for drops).  aoi: age samples, s.
    """
    dropped: dict[str, int] = {}
    for ok, r in zip(delivered.tolist(), reasons, strict=True):
        if not ok:
            key = r or "unknown"
            dropped[key] = dropped.get(key, 0) + 1
    n_delivered = int(np.unique(tx_seq[delivered]).size)
    d50, d99, dmax = quantiles(delay[delivered], (0.5, 0.99, 1.0))
    a50, a99, amax = quantiles(aoi, (0.5, 0.99, 1.0))
    return EdgeStats(
        sent=int(np.unique(tx_seq).size),
        delivered=n_delivered,
        duplicates=int(delivered.sum()) - n_delivered,
        dropped=dropped,
        delay_p50=d50,
        delay_p99=d99,
        delay_max=dmax,
        aoi_p50=a50,
        aoi_p99=a99,
        aoi_max=amax,
        aoi_samples=int(np.isfinite(aoi).sum()),
    )


# --------------------------------------------------------------------------- timing
@dataclass(frozen=True)
class Jitter:
    """Timing of one vehicle's transmissions in a realtime run.

    ``wall = offset + sim / speed`` is fitted by least squares to the (simulated send
    instant, wall publish time) pairs; the residuals are the jitter.

    Attributes:
        n: transmissions used.
        speed: fitted pacing factor (simulated s per wall s).
        std, p99_abs, max_abs: residual statistics, wall s.
        interval_std: standard deviation of the wall intervals between consecutive
            transmissions minus their nominal ``dt_sim / speed``, wall s.
    """

    n: int
    speed: float | None
    std: float | None
    p99_abs: float | None
    max_abs: float | None
    interval_std: float | None

    def to_json(self) -> dict[str, object]:
        return {
            "n": self.n,
            "speed": self.speed,
            "jitter_std": self.std,
            "jitter_p99_abs": self.p99_abs,
            "jitter_max_abs": self.max_abs,
            "interval_jitter_std": self.interval_std,
        }


def transmission_jitter(log_ns: IntArray, pub_ns: IntArray) -> Jitter:
    """Jitter of transmissions: simulated send times ``log_ns`` vs wall ``pub_ns`` (ns)."""
    n = int(log_ns.size)
    if n < 3:
        return Jitter(n, None, None, None, None, None)
    sim = (log_ns - log_ns[0]) * 1e-9
    wall = (pub_ns - pub_ns[0]) * 1e-9
    A = np.stack([np.ones(n), sim], axis=1)
    coef, *_ = np.linalg.lstsq(A, wall, rcond=None)
    res = wall - A @ coef
    slope = float(coef[1])
    speed = 1.0 / slope if slope > 0 else None
    dsim = np.diff(sim)
    dwall = np.diff(wall)
    interval = dwall - dsim * slope
    return Jitter(
        n=n,
        speed=speed,
        std=float(np.std(res)),
        p99_abs=float(np.quantile(np.abs(res), 0.99)),
        max_abs=float(np.max(np.abs(res))),
        interval_std=float(np.std(interval)),
    )
