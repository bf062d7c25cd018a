"""Vehicle model of the paper, Sec. II and Sec. VII: 3-DOF kinematics (1) and dynamics (2).

Frames: ``eta = (x, y, psi)`` is the pose in the inertial frame {I} (m, m, rad);
``nu = (u, v, r)`` is the velocity of {B} relative to {I}, expressed in the body frame {B}
(m/s, m/s, rad/s); ``tau = (tau_u, tau_v, tau_r)`` is the generalized control input in {B}
(N, N, N m).

* Kinematics (1): ``eta_dot = J(psi) nu`` with
  ``J(psi) = [[cos psi, -sin psi, 0], [sin psi, cos psi, 0], [0, 0, 1]]``
  and ``J_dot = r J S``, ``S = [[0, -1, 0], [1, 0, 0], [0, 0, 0]]``.
* Dynamics (2): ``M nu_dot = f(nu, eta) + tau`` with a constant symmetric positive definite
  mass matrix ``M`` (rigid body plus added mass).

Performance: the hot functions (:func:`plant_derivative`, ``VesselModel.f``) take and return
plain Python floats and tuples; no numpy, no object construction beyond tuples. numpy is used
only when a model is constructed (validation, inverse of ``M``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from types import MappingProxyType

from cpf.errors import ModelError, UnknownPresetError

__all__ = [
    "PAPER_VESSEL",
    "PRESETS",
    "Mat3",
    "Vec3",
    "VesselModel",
    "VesselParams",
    "f_paper",
    "kinematics",
    "plant_derivative",
    "preset",
    "rk4_step",
]

Vec3 = tuple[float, float, float]
"""A plain-float 3-vector (eta, nu, tau, z1, ...)."""

Mat3 = tuple[Vec3, Vec3, Vec3]
"""A plain-float 3x3 matrix, row major."""

DynamicsFn = Callable[[Vec3, Vec3], Vec3]
"""``f(nu, eta) -> forces/torques (N, N, N m)`` in the body frame, plain floats."""

# Relative tolerance for the symmetry check of M (entries of M are O(1e2..1e3) kg; this only
# absorbs rounding in user-supplied matrices).
_SYMMETRY_RTOL = 1e-12


@dataclass(frozen=True, slots=True)
class VesselParams:
    """Physical parameters of the paper's surface-vessel model (Sec. VII).

    Attributes:
        m_u: surge mass incl. added mass (kg).
        m_v: sway mass incl. added mass (kg).
        I_r: yaw moment of inertia incl. added inertia (kg m^2).
        X_u: linear surge damping (kg/s).
        X_uu: quadratic surge damping X_{|u|u} (kg/m).
        Y_v: linear sway damping (kg/s).
        Y_vv: quadratic sway damping Y_{|v|v} (kg/m; the paper prints "kg").
        N_r: linear yaw damping (kg m^2/s).
        N_rr: quadratic yaw damping N_{|r|r} (kg m^2).

    The damping coefficients enter ``D(nu)`` with a plus sign, so dissipative damping has
    negative coefficients (as in the paper). Masses must be positive; all values finite.
    """

    m_u: float
    m_v: float
    I_r: float
    X_u: float
    X_uu: float
    Y_v: float
    Y_vv: float
    N_r: float
    N_rr: float

    def __post_init__(self) -> None:
        for name in ("m_u", "m_v", "I_r", "X_u", "X_uu", "Y_v", "Y_vv", "N_r", "N_rr"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ModelError(f"VesselParams.{name} must be a real number, got {value!r}")
            if not math.isfinite(value):
                raise ModelError(f"VesselParams.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("m_u", "m_v", "I_r"):
            if getattr(self, name) <= 0.0:
                raise ModelError(f"VesselParams.{name} must be positive, got {getattr(self, name)}")


PAPER_VESSEL = VesselParams(
    m_u=500.0,
    m_v=1000.0,
    I_r=700.0,
    X_u=-1.0,
    X_uu=-25.0,
    Y_v=-10.0,
    Y_vv=-200.0,
    N_r=-0.5,
    N_rr=-1500.0,
)
"""The physical parameters of the paper's example (Sec. VII)."""


def _f_paper_coeffs(
    coeffs: tuple[float, float, float, float, float, float, float, float],
    nu: Vec3,
    eta: Vec3,
) -> Vec3:
    """Hot path of :func:`f_paper`; ``coeffs = (X_u, X_uu, Y_v, Y_vv, N_r, N_rr, m_u, m_v)``."""
    X_u, X_uu, Y_v, Y_vv, N_r, N_rr, m_u, m_v = coeffs
    u, v, r = nu
    return (
        (X_u + X_uu * abs(u)) * u - m_v * r * v,
        (Y_v + Y_vv * abs(v)) * v + m_u * r * u,
        (N_r + N_rr * abs(r)) * r,
    )


def f_paper(params: VesselParams, nu: Vec3, eta: Vec3) -> Vec3:
    """The paper's ``f(nu, eta) = D(nu) nu + C(nu) nu`` (Sec. VII), exactly as printed.

    ``D(nu) = diag(X_u + X_uu|u|, Y_v + Y_vv|v|, N_r + N_rr|r|)`` and
    ``C(nu) = [[0, -m_v r, 0], [m_u r, 0, 0], [0, 0, 0]]``; ``eta`` is unused.

    Args:
        params: vessel parameters.
        nu: body velocity (u, v, r) in (m/s, m/s, rad/s).
        eta: inertial pose (x, y, psi) in (m, m, rad) (unused by this model).

    Returns:
        (N, N, N m) in the body frame.
    """
    p = params
    return _f_paper_coeffs((p.X_u, p.X_uu, p.Y_v, p.Y_vv, p.N_r, p.N_rr, p.m_u, p.m_v), nu, eta)


def _as_mat3(M: Sequence[Sequence[float]]) -> Mat3:
    try:
        rows = tuple(tuple(float(x) for x in row) for row in M)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"M must be a 3x3 matrix of real numbers: {exc}") from exc
    if len(rows) != 3 or any(len(row) != 3 for row in rows):
        raise ModelError(f"M must be 3x3, got shape {[len(row) for row in rows]}")
    if not all(math.isfinite(x) for row in rows for x in row):
        raise ModelError("M must have finite entries")
    r0, r1, r2 = rows
    return ((r0[0], r0[1], r0[2]), (r1[0], r1[1], r1[2]), (r2[0], r2[1], r2[2]))


def _flat9(A: Mat3) -> tuple[float, float, float, float, float, float, float, float, float]:
    (a, b, c), (d, e, f), (g, h, i) = A
    return (a, b, c, d, e, f, g, h, i)


@dataclass(frozen=True, slots=True)
class VesselModel:
    """A generic vehicle model of the class (1)-(2): constant mass matrix ``M`` and ``f``.

    Attributes:
        M: 3x3 symmetric positive definite mass matrix (kg, kg, kg m^2 on the diagonal),
            row-major tuple of plain floats. Validated at construction.
        f: ``f(nu, eta) -> (N, N, N m)``: all remaining forces and torques in {B} (Coriolis,
            centripetal, damping), taking and returning plain-float 3-tuples.
        name: a label for traces and error messages.
        M_flat: ``M`` flattened row-major (9 floats), derived.
        M_inv_flat: ``M^{-1}`` flattened row-major (9 floats), derived.
    """

    M: Mat3
    f: DynamicsFn
    name: str = "custom"
    M_flat: tuple[float, ...] = field(init=False, repr=False, compare=False)
    M_inv_flat: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        import numpy as np  # here only: a vehicle process unpickles its model without numpy

        M = _as_mat3(self.M)
        A = np.array(M, dtype=float)
        scale = float(np.max(np.abs(A)))
        if not np.allclose(A, A.T, rtol=0.0, atol=_SYMMETRY_RTOL * max(scale, 1.0)):
            raise ModelError(f"M must be symmetric, got {M}")
        A = 0.5 * (A + A.T)
        try:
            np.linalg.cholesky(A)
        except np.linalg.LinAlgError as exc:
            raise ModelError(
                f"M must be positive definite, eigenvalues {np.linalg.eigvalsh(A).tolist()}"
            ) from exc
        if not callable(self.f):
            raise ModelError(f"f must be callable f(nu, eta) -> tuple3, got {self.f!r}")
        A_inv = np.linalg.inv(A)
        A_inv = 0.5 * (A_inv + A_inv.T)
        M_sym = _as_mat3(A.tolist())
        object.__setattr__(self, "M", M_sym)
        object.__setattr__(self, "M_flat", _flat9(M_sym))
        object.__setattr__(self, "M_inv_flat", tuple(float(x) for x in A_inv.ravel()))

    @classmethod
    def paper(cls, params: VesselParams = PAPER_VESSEL) -> VesselModel:
        """The paper's model (Sec. VII).

        ``M = diag(m_u, m_v, I_r)`` and ``f = D(nu) nu + C(nu) nu`` (see :func:`f_paper`).
        """
        p = params
        coeffs = (p.X_u, p.X_uu, p.Y_v, p.Y_vv, p.N_r, p.N_rr, p.m_u, p.m_v)
        M: Mat3 = ((p.m_u, 0.0, 0.0), (0.0, p.m_v, 0.0), (0.0, 0.0, p.I_r))
        return cls(M=M, f=partial(_f_paper_coeffs, coeffs), name="paper-vessel")

    @property
    def M_inv(self) -> Mat3:
        """``M^{-1}`` as a row-major plain-float 3x3 tuple."""
        a, b, c, d, e, f, g, h, i = self.M_inv_flat
        return ((a, b, c), (d, e, f), (g, h, i))


class _Presets(Mapping[str, VesselModel]):
    """Named vehicle models (read-only), each built (and validated with numpy) on first
    use, so that importing this module does not import numpy."""

    _makers: Mapping[str, Callable[[], VesselModel]] = MappingProxyType(
        {"paper-vessel": VesselModel.paper})

    def __init__(self) -> None:
        self._built: dict[str, VesselModel] = {}

    def __getitem__(self, name: str) -> VesselModel:
        model = self._built.get(name)
        if model is None:
            model = self._built[name] = self._makers[name]()
        return model

    def __iter__(self) -> Iterator[str]:
        return iter(self._makers)

    def __len__(self) -> int:
        return len(self._makers)


PRESETS: Mapping[str, VesselModel] = _Presets()
"""Named vehicle models (read-only)."""


def preset(name: str) -> VesselModel:
    """Return the named vehicle model; raises :class:`UnknownPresetError` listing valid names."""
    try:
        return PRESETS[name]
    except KeyError:
        raise UnknownPresetError(name, tuple(sorted(PRESETS))) from None


def kinematics(eta: Vec3, nu: Vec3) -> Vec3:
    """Kinematics (1): ``eta_dot = J(psi) nu`` in (m/s, m/s, rad/s), inertial frame."""
    psi = eta[2]
    u, v, r = nu
    c = math.cos(psi)
    s = math.sin(psi)
    return (c * u - s * v, s * u + c * v, r)


def plant_derivative(model: VesselModel, eta: Vec3, nu: Vec3, tau: Vec3) -> tuple[Vec3, Vec3]:
    """Right-hand side of (1)-(2): ``(eta_dot, nu_dot)`` with ``nu_dot = M^{-1}(f(nu, eta) + tau)``.

    Args:
        model: the vehicle model.
        eta: inertial pose (x, y, psi) (m, m, rad).
        nu: body velocity (u, v, r) (m/s, m/s, rad/s).
        tau: body-frame input (N, N, N m).

    Returns:
        ``eta_dot`` (m/s, m/s, rad/s) in {I} and ``nu_dot`` (m/s^2, m/s^2, rad/s^2) in {B}.
    """
    psi = eta[2]
    u, v, r = nu
    c = math.cos(psi)
    s = math.sin(psi)
    f0, f1, f2 = model.f(nu, eta)
    g0 = f0 + tau[0]
    g1 = f1 + tau[1]
    g2 = f2 + tau[2]
    a, b, cc, d, e, ff, g, h, i = model.M_inv_flat
    return (
        (c * u - s * v, s * u + c * v, r),
        (a * g0 + b * g1 + cc * g2, d * g0 + e * g1 + ff * g2, g * g0 + h * g1 + i * g2),
    )


def rk4_step(model: VesselModel, eta: Vec3, nu: Vec3, tau: Vec3, dt: float) -> tuple[Vec3, Vec3]:
    """One classical RK4 step of the plant (1)-(2) alone, ``tau`` held constant over the step.

    Args:
        model: the vehicle model.
        eta, nu: state at the start of the step.
        tau: input held over the step (N, N, N m).
        dt: step (s).

    Returns:
        ``(eta, nu)`` at the end of the step.
    """
    h2 = 0.5 * dt
    e1, n1 = plant_derivative(model, eta, nu, tau)
    eta2 = (eta[0] + h2 * e1[0], eta[1] + h2 * e1[1], eta[2] + h2 * e1[2])
    nu2 = (nu[0] + h2 * n1[0], nu[1] + h2 * n1[1], nu[2] + h2 * n1[2])
    e2, n2 = plant_derivative(model, eta2, nu2, tau)
    eta3 = (eta[0] + h2 * e2[0], eta[1] + h2 * e2[1], eta[2] + h2 * e2[2])
    nu3 = (nu[0] + h2 * n2[0], nu[1] + h2 * n2[1], nu[2] + h2 * n2[2])
    e3, n3 = plant_derivative(model, eta3, nu3, tau)
    eta4 = (eta[0] + dt * e3[0], eta[1] + dt * e3[1], eta[2] + dt * e3[2])
    nu4 = (nu[0] + dt * n3[0], nu[1] + dt * n3[1], nu[2] + dt * n3[2])
    e4, n4 = plant_derivative(model, eta4, nu4, tau)
    w = dt / 6.0
    eta_next = (
        eta[0] + w * (e1[0] + 2.0 * e2[0] + 2.0 * e3[0] + e4[0]),
        eta[1] + w * (e1[1] + 2.0 * e2[1] + 2.0 * e3[1] + e4[1]),
        eta[2] + w * (e1[2] + 2.0 * e2[2] + 2.0 * e3[2] + e4[2]),
    )
    nu_next = (
        nu[0] + w * (n1[0] + 2.0 * n2[0] + 2.0 * n3[0] + n4[0]),
        nu[1] + w * (n1[1] + 2.0 * n2[1] + 2.0 * n3[1] + n4[1]),
        nu[2] + w * (n1[2] + 2.0 * n2[2] + 2.0 * n3[2] + n4[2]),
    )
    return eta_next, nu_next
