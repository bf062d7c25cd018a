"""Path-following law of Sec. V (backstepping), exactly as printed in the paper.

With ``J = J(psi)``, ``S = [[0, -1, 0], [1, 0, 0], [0, 0, 0]]`` (``J_dot = r J S``, hence
``d/dt J^T = -r S J^T``) and the path sample ``eta_d, eta_d^gamma, eta_d^{gamma^2}`` at the
current ``gamma``:

* ``z1 := J^T (eta - eta_d)`` (body-frame position/heading error; the heading error
  ``psi - psi_d`` is wrapped to (-pi, pi] before multiplying, the third row of ``J^T`` being
  the identity), ``zeta := gamma_dot - v_d``;
* ``alpha := J^T eta_d^gamma v_d - K1 z1``,
  ``alpha^gamma := K1 J^T eta_d^gamma + J^T eta_d^{gamma^2} v_d``,
  ``alpha^t := -K1 (nu - r S z1) - r S J^T eta_d^gamma v_d + J^T eta_d^gamma v_d_dot``
  (so that ``alpha_dot = alpha^t + alpha^gamma gamma_dot``);
* ``z2 := nu - alpha``;
* ``tau = -z1 - K2 z2 - f(nu, eta) + M (alpha^t + alpha^gamma v_d)``.

Then ``V := 1/2 z1'z1 + 1/2 z2'M z2`` satisfies
``V_dot = -z1'K1 z1 - z2'K2 z2 + mu zeta`` with ``mu := -(eta_d^gamma)'J z1 - (alpha^gamma)'M z2``.

``K1, K2`` are diagonal (given as 3-tuples of their diagonals). Units: ``z1`` in (m, m, rad),
``z2`` in (m/s, m/s, rad/s), ``tau`` in (N, N, N m), ``v_d`` in (m of gamma)/s.

:func:`pf_control` is the plain-float hot path; :func:`pf_terms` is an independent numpy
matrix implementation of the same formulas, for verification.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NamedTuple

from cpf.errors import ControlParameterError
from cpf.paths import PathSample
from cpf.vehicle import Vec3, VesselModel

if TYPE_CHECKING:  # numpy only for the verification path (the vehicle process runs without it)
    import numpy as np

__all__ = [
    "PAPER_PF_GAINS",
    "PFGains",
    "PFTerms",
    "lyapunov",
    "mu",
    "pf_control",
    "pf_terms",
    "wrap_angle",
]

_PI = math.pi
_TWO_PI = 2.0 * math.pi



def _s_matrix() -> np.ndarray:
    """The skew matrix with ``J_dot = r J S`` (read-only), ``S_MATRIX``."""
    import numpy as np

    S = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    S.setflags(write=False)
    return S


def __getattr__(name: str) -> Any:
    # S_MATRIX is built on first use: importing this module must not import numpy
    if name == "S_MATRIX":
        S = _s_matrix()
        globals()["S_MATRIX"] = S
        return S
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def wrap_angle(a: float) -> float:
    """Wrap an angle (rad) to (-pi, pi]."""
    w = math.remainder(a, _TWO_PI)
    if w <= -_PI:
        w += _TWO_PI
    return w


def _gain3(name: str, value: Sequence[float]) -> Vec3:
    try:
        items = tuple(float(x) for x in value)
    except (TypeError, ValueError) as exc:
        raise ControlParameterError(f"{name} must be 3 real numbers: {exc}") from exc
    if len(items) != 3:
        raise ControlParameterError(f"{name} must have 3 entries (diagonal), got {len(items)}")
    for k, x in enumerate(items):
        if not (math.isfinite(x) and x > 0.0):
            raise ControlParameterError(f"{name}[{k}] must be positive and finite, got {x}")
    return (items[0], items[1], items[2])


@dataclass(frozen=True, slots=True)
class PFGains:
    """Diagonal path-following gains ``K1 = diag(K1)``, ``K2 = diag(K2)``, all positive.

    Attributes:
        K1: diagonal of K1 (1/s), acting on z1.
        K2: diagonal of K2 (kg/s, kg/s, kg m^2/s), acting on z2.
    """

    K1: Vec3
    K2: Vec3

    def __post_init__(self) -> None:
        object.__setattr__(self, "K1", _gain3("K1", self.K1))
        object.__setattr__(self, "K2", _gain3("K2", self.K2))

    @classmethod
    def isotropic(cls, k1: float, k2: float) -> PFGains:
        """``K1 = k1 I``, ``K2 = k2 I``."""
        return cls(K1=(k1, k1, k1), K2=(k2, k2, k2))


PAPER_PF_GAINS = PFGains(K1=(0.15, 0.15, 0.15), K2=(200.0, 200.0, 200.0))
"""The paper's gains (Sec. VII): ``K1 = 0.15 I``, ``K2 = 200 I``."""


def pf_control(
    model: VesselModel,
    K1: Vec3,
    K2: Vec3,
    eta: Vec3,
    nu: Vec3,
    sample: PathSample,
    v_d: float,
    v_d_dot: float,
) -> tuple[Vec3, Vec3, Vec3]:
    """The Sec. V path-following law, plain floats (hot path).

    Args:
        model: vehicle model (its ``M`` and ``f`` are used, as in the paper).
        K1, K2: diagonals of the positive gains (not validated here; see :class:`PFGains`).
        eta: pose (x, y, psi) (m, m, rad), inertial.
        nu: body velocity (u, v, r) (m/s, m/s, rad/s).
        sample: ``path.eval(gamma)`` at the current gamma.
        v_d: desired along-path speed (m/s of gamma).
        v_d_dot: its time derivative (m/s^2).

    Returns:
        ``(tau, z1, z2)``.
    """
    x, y, psi = eta
    u, v, r = nu
    xd, yd, psid, xp, yp, psip, xpp, ypp, psipp = sample
    k1x, k1y, k1p = K1
    k2x, k2y, k2p = K2
    c = math.cos(psi)
    s = math.sin(psi)
    ex = x - xd
    ey = y - yd
    ep = math.remainder(psi - psid, _TWO_PI)
    if ep <= -_PI:
        ep += _TWO_PI
    # z1 = J^T (eta - eta_d)
    z1x = c * ex + s * ey
    z1y = c * ey - s * ex
    # J^T eta_d^gamma and J^T eta_d^{gamma^2}
    t0 = c * xp + s * yp
    t1 = c * yp - s * xp
    tt0 = c * xpp + s * ypp
    tt1 = c * ypp - s * xpp
    # z2 = nu - alpha, alpha = J^T eta_d^gamma v_d - K1 z1
    z2x = u - (t0 * v_d - k1x * z1x)
    z2y = v - (t1 * v_d - k1y * z1y)
    z2p = r - (psip * v_d - k1p * ep)
    # w = alpha^t + alpha^gamma v_d
    rv = r * v_d
    w0 = -k1x * (u + r * z1y) + rv * t1 + t0 * v_d_dot + (k1x * t0 + tt0 * v_d) * v_d
    w1 = -k1y * (v - r * z1x) - rv * t0 + t1 * v_d_dot + (k1y * t1 + tt1 * v_d) * v_d
    w2 = -k1p * r + psip * v_d_dot + (k1p * psip + psipp * v_d) * v_d
    f0, f1, f2 = model.f(nu, eta)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = model.M_flat
    return (
        (
            -z1x - k2x * z2x - f0 + (m00 * w0 + m01 * w1 + m02 * w2),
            -z1y - k2y * z2y - f1 + (m10 * w0 + m11 * w1 + m12 * w2),
            -ep - k2p * z2p - f2 + (m20 * w0 + m21 * w1 + m22 * w2),
        ),
        (z1x, z1y, ep),
        (z2x, z2y, z2p),
    )


def lyapunov(model: VesselModel, z1: Vec3, z2: Vec3) -> float:
    """``V = 1/2 z1'z1 + 1/2 z2' M z2`` (Sec. V)."""
    a, b, c = z1
    p, q, w = z2
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = model.M_flat
    quad = (
        p * (m00 * p + m01 * q + m02 * w)
        + q * (m10 * p + m11 * q + m12 * w)
        + w * (m20 * p + m21 * q + m22 * w)
    )
    return 0.5 * (a * a + b * b + c * c) + 0.5 * quad


def mu(
    model: VesselModel,
    K1: Vec3,
    eta: Vec3,
    sample: PathSample,
    v_d: float,
    z1: Vec3,
    z2: Vec3,
) -> float:
    """``mu = -(eta_d^gamma)' J z1 - (alpha^gamma)' M z2`` (Sec. V).

    With it ``V_dot = -z1'K1 z1 - z2'K2 z2 + mu zeta``, ``zeta = gamma_dot - v_d``.
    """
    psi = eta[2]
    c = math.cos(psi)
    s = math.sin(psi)
    _, _, _, xp, yp, psip, xpp, ypp, psipp = sample
    t0 = c * xp + s * yp
    t1 = c * yp - s * xp
    tt0 = c * xpp + s * ypp
    tt1 = c * ypp - s * xpp
    ag0 = K1[0] * t0 + tt0 * v_d
    ag1 = K1[1] * t1 + tt1 * v_d
    ag2 = K1[2] * psip + psipp * v_d
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = model.M_flat
    p, q, w = z2
    Mz0 = m00 * p + m01 * q + m02 * w
    Mz1 = m10 * p + m11 * q + m12 * w
    Mz2 = m20 * p + m21 * q + m22 * w
    # (eta_d^gamma)' J z1 = (J^T eta_d^gamma)' z1
    return -(t0 * z1[0] + t1 * z1[1] + psip * z1[2]) - (ag0 * Mz0 + ag1 * Mz1 + ag2 * Mz2)


class PFTerms(NamedTuple):
    """All intermediate quantities of the Sec. V law as numpy arrays (verification)."""

    z1: np.ndarray
    alpha: np.ndarray
    alpha_gamma: np.ndarray
    alpha_t: np.ndarray
    z2: np.ndarray
    tau: np.ndarray
    mu: float


def pf_terms(
    model: VesselModel,
    K1: Sequence[float],
    K2: Sequence[float],
    eta: Sequence[float],
    nu: Sequence[float],
    sample: Sequence[float],
    v_d: float,
    v_d_dot: float,
) -> PFTerms:
    """Matrix-form (numpy) evaluation of the Sec. V formulas, independent of :func:`pf_control`.

    Not for the hot path; used to cross-check the unrolled code and the derivation.
    """
    import numpy as np

    S_MATRIX = _s_matrix()
    eta_a = np.asarray(eta, dtype=float)
    nu_a = np.asarray(nu, dtype=float)
    smp = np.asarray(sample, dtype=float)
    eta_d, eta_d_g, eta_d_gg = smp[0:3], smp[3:6], smp[6:9]
    psi = float(eta_a[2])
    r = float(nu_a[2])
    J = np.array(
        [[math.cos(psi), -math.sin(psi), 0.0], [math.sin(psi), math.cos(psi), 0.0], [0, 0, 1]]
    )
    K1m = np.diag(np.asarray(K1, dtype=float))
    K2m = np.diag(np.asarray(K2, dtype=float))
    M = np.array(model.M, dtype=float)
    err = eta_a - eta_d
    err[2] = wrap_angle(float(err[2]))
    z1 = J.T @ err
    alpha = J.T @ eta_d_g * v_d - K1m @ z1
    alpha_gamma = K1m @ J.T @ eta_d_g + J.T @ eta_d_gg * v_d
    alpha_t = (
        -K1m @ (nu_a - r * S_MATRIX @ z1)
        - r * S_MATRIX @ J.T @ eta_d_g * v_d
        + J.T @ eta_d_g * v_d_dot
    )
    z2 = nu_a - alpha
    nu_t = (float(nu_a[0]), float(nu_a[1]), float(nu_a[2]))
    eta_t = (float(eta_a[0]), float(eta_a[1]), float(eta_a[2]))
    f = np.asarray(model.f(nu_t, eta_t), dtype=float)
    tau = -z1 - K2m @ z2 - f + M @ (alpha_t + alpha_gamma * v_d)
    mu_val = float(-(eta_d_g @ J @ z1) - alpha_gamma @ M @ z2)
    return PFTerms(z1, alpha, alpha_gamma, alpha_t, z2, tau, mu_val)
