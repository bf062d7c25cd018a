"""Planar paths parameterized by arc length, and their reparameterization (Sec. III).

A path is ``eta_d(gamma) = (x_d, y_d, psi_d)`` (m, m, rad) in the inertial frame, with the
path parameter ``gamma`` the arc length (m). ``psi_d`` is the tangent direction, unwrapped
continuously along the path (so a "U" path goes from heading 0 to -pi, not to +pi).

Paths are chains of :class:`Line` and :class:`Arc` segments (:class:`CompositePath`). Beyond
either end a path continues along its end segment's geometry (a line continues straight, an
arc continues on its circle), so ``gamma`` ranges over all reals.

:class:`Reparam` is the piecewise-linear map ``xi -> gamma`` with piecewise-constant
``R(xi) = d gamma / d xi > 0`` used by the coordination law (3).

Hot functions (``CompositePath.eval``, ``Reparam.gamma_of_xi``, ``Reparam.R_of_xi``,
``Reparam.xi_of_gamma``) take and return plain floats / tuples; segment lookup is a bisection
on precomputed breakpoints.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field
from numbers import Integral, Real
from typing import TYPE_CHECKING, Any

from cpf.errors import PathDiscontinuityError, PathError

# numpy is imported only where an array is made (a vehicle process runs without it)
if TYPE_CHECKING:
    import numpy as np

__all__ = [
    "JOINT_TOLERANCE",
    "Arc",
    "CompositePath",
    "Line",
    "PathSample",
    "Reparam",
    "Segment",
    "closest_gamma",
    "sample_path",
    "u_path",
]

PathSample = tuple[float, float, float, float, float, float, float, float, float]
"""``(x_d, y_d, psi_d, x', y', psi', x'', y'', psi'')``: ``eta_d``, ``eta_d^gamma`` and
``eta_d^{gamma^2}`` (derivatives with respect to gamma; units m, m, rad; 1, 1, rad/m;
1/m, 1/m, rad/m^2)."""

JOINT_TOLERANCE = 1e-9
"""Maximum position gap (m) between consecutive segments of a :class:`CompositePath`."""

_TWO_PI = 2.0 * math.pi
_KIND_LINE = 0
_KIND_ARC = 1


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise PathError(f"{name} must be a real number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise PathError(f"{name} must be finite, got {value!r}")
    return x


def _point(name: str, value: object) -> tuple[float, float]:
    # a sequence or an array (numpy is not imported here: anything with __array__)
    if not isinstance(value, Sequence) and not hasattr(value, "__array__"):
        raise PathError(f"{name} must be a pair (x, y), got {value!r}")
    pair: Any = value
    if len(pair) != 2:
        raise PathError(f"{name} must be a pair (x, y), got {value!r}")
    return (_finite(f"{name}[0]", pair[0]), _finite(f"{name}[1]", pair[1]))


@dataclass(frozen=True, slots=True)
class Line:
    """A straight segment.

    Attributes:
        start: start point (x, y) (m), inertial frame.
        heading: direction of travel (rad), counter-clockwise from the x axis.
        length: length (m), > 0.
    """

    start: tuple[float, float]
    heading: float
    length: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", _point("Line.start", self.start))
        object.__setattr__(self, "heading", _finite("Line.heading", self.heading))
        length = _finite("Line.length", self.length)
        if length <= 0.0:
            raise PathError(f"Line.length must be positive, got {length}")
        object.__setattr__(self, "length", length)

    def point(self, s: float) -> tuple[float, float]:
        """Position (m) at distance ``s`` (m) from the start (extended beyond the ends)."""
        return (
            self.start[0] + s * math.cos(self.heading),
            self.start[1] + s * math.sin(self.heading),
        )

    @property
    def end(self) -> tuple[float, float]:
        """End point (m)."""
        return self.point(self.length)

    @property
    def start_heading(self) -> float:
        """Tangent direction at the start (rad)."""
        return self.heading

    @property
    def end_heading(self) -> float:
        """Tangent direction at the end (rad), continuous with :attr:`start_heading`."""
        return self.heading


@dataclass(frozen=True, slots=True)
class Arc:
    """A circular arc.

    Attributes:
        center: centre (x, y) (m), inertial frame.
        radius: radius (m), > 0.
        start_angle: polar angle (rad) of the start point about the centre.
        sweep: signed swept angle (rad), nonzero: positive = counter-clockwise,
            negative = clockwise.
    """

    center: tuple[float, float]
    radius: float
    start_angle: float
    sweep: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _point("Arc.center", self.center))
        radius = _finite("Arc.radius", self.radius)
        if radius <= 0.0:
            raise PathError(f"Arc.radius must be positive, got {radius}")
        object.__setattr__(self, "radius", radius)
        object.__setattr__(self, "start_angle", _finite("Arc.start_angle", self.start_angle))
        sweep = _finite("Arc.sweep", self.sweep)
        if sweep == 0.0:
            raise PathError("Arc.sweep must be nonzero")
        object.__setattr__(self, "sweep", sweep)

    @property
    def direction(self) -> float:
        """+1.0 for counter-clockwise, -1.0 for clockwise."""
        return 1.0 if self.sweep > 0.0 else -1.0

    @property
    def length(self) -> float:
        """Arc length (m)."""
        return self.radius * abs(self.sweep)

    def point(self, s: float) -> tuple[float, float]:
        """Position (m) at arc length ``s`` (m) from the start (extended on the circle)."""
        theta = self.start_angle + self.direction * s / self.radius
        return (
            self.center[0] + self.radius * math.cos(theta),
            self.center[1] + self.radius * math.sin(theta),
        )

    @property
    def start(self) -> tuple[float, float]:
        """Start point (m)."""
        return self.point(0.0)

    @property
    def end(self) -> tuple[float, float]:
        """End point (m)."""
        return self.point(self.length)

    @property
    def start_heading(self) -> float:
        """Tangent direction at the start (rad)."""
        return self.start_angle + self.direction * 0.5 * math.pi

    @property
    def end_heading(self) -> float:
        """Tangent direction at the end (rad), continuous with :attr:`start_heading`."""
        return self.start_heading + self.sweep


Segment = Line | Arc


def _nearest_representative(angle: float, reference: float) -> float:
    """The representative ``angle + 2 pi k`` closest to ``reference`` (rad)."""
    d = math.remainder(angle - reference, _TWO_PI)
    return reference + d


@dataclass(frozen=True, slots=True)
class CompositePath:
    """A chain of segments parameterized by arc length ``gamma`` (m).

    Segment ``k`` covers ``gamma`` in ``[joints[k], joints[k+1])`` (right-continuous at
    joints); segment 0 also covers ``gamma < gamma_start`` and the last segment also covers
    ``gamma >= gamma_end``, extended along their own geometry.

    Attributes:
        segments: the segments, consecutive ones continuous in position within
            :data:`JOINT_TOLERANCE`.
        gamma_start: value of ``gamma`` at the start of the first segment (m).
        joints: ``gamma`` at the start of each segment (m), derived.
        gamma_end: ``gamma`` at the end of the last segment (m), derived.
        psi_starts: unwrapped ``psi_d`` at the start of each segment (rad), derived.
    """

    segments: tuple[Segment, ...]
    gamma_start: float = 0.0
    joints: tuple[float, ...] = field(init=False)
    gamma_end: float = field(init=False)
    psi_starts: tuple[float, ...] = field(init=False)
    _interior: list[float] = field(init=False, repr=False, compare=False)
    _params: tuple[tuple[float, ...], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        segments = tuple(self.segments)
        if not segments:
            raise PathError("CompositePath needs at least one segment")
        for k, seg in enumerate(segments):
            if not isinstance(seg, Line | Arc):
                raise PathError(f"segment {k} must be a Line or an Arc, got {seg!r}")
        gamma_start = _finite("CompositePath.gamma_start", self.gamma_start)
        for k in range(1, len(segments)):
            ex, ey = segments[k - 1].end
            sx, sy = segments[k].start
            gap = math.hypot(sx - ex, sy - ey)
            if not gap <= JOINT_TOLERANCE:
                raise PathDiscontinuityError(k, gap)
        joints: list[float] = []
        psi_starts: list[float] = []
        params: list[tuple[float, ...]] = []
        g = gamma_start
        psi_prev_end = 0.0
        for k, seg in enumerate(segments):
            psi0 = (
                seg.start_heading
                if k == 0
                else _nearest_representative(seg.start_heading, psi_prev_end)
            )
            joints.append(g)
            psi_starts.append(psi0)
            if isinstance(seg, Line):
                c = math.cos(seg.heading)
                s = math.sin(seg.heading)
                params.append((_KIND_LINE, g, seg.start[0], seg.start[1], psi0, c, s))
                psi_prev_end = psi0
            else:
                dirn = seg.direction
                params.append(
                    (
                        _KIND_ARC,
                        g,
                        seg.center[0],
                        seg.center[1],
                        psi0,
                        seg.radius,
                        seg.start_angle,
                        dirn,
                        dirn / seg.radius,
                        1.0 / seg.radius,
                    )
                )
                psi_prev_end = psi0 + seg.sweep
            g = g + seg.length
        object.__setattr__(self, "segments", segments)
        object.__setattr__(self, "gamma_start", gamma_start)
        object.__setattr__(self, "joints", tuple(joints))
        object.__setattr__(self, "gamma_end", g)
        object.__setattr__(self, "psi_starts", tuple(psi_starts))
        object.__setattr__(self, "_interior", joints[1:])
        object.__setattr__(self, "_params", tuple(params))

    @property
    def length(self) -> float:
        """Total length of the segments (m)."""
        return self.gamma_end - self.gamma_start

    def segment_index(self, gamma: float) -> int:
        """Index of the segment used at ``gamma`` (right-continuous at joints)."""
        return bisect_right(self._interior, gamma)

    def line_table(self) -> tuple[list[float], tuple[tuple[float, ...] | None, ...]]:
        """For hot loops that inline :meth:`eval` on lines: (the interior joints, to
        index segments with ``bisect_right``; per segment ``(g0, x0, y0, psi0, cos psi0,
        sin psi0)`` for a line, where ``eval(g) = (x0 + c d, y0 + s d, psi0, c, s, 0, 0,
        0, 0)`` with ``d = g - g0``, or None for an arc (call :meth:`eval`)).  Read-only."""
        return self._interior, tuple(
            p[1:] if p[0] == _KIND_LINE else None for p in self._params)

    def eval(self, gamma: float) -> PathSample:
        """``eta_d(gamma)`` and its first and second gamma-derivatives, plain floats.

        Args:
            gamma: path parameter = arc length (m), any real.

        Returns:
            ``(x_d, y_d, psi_d, x', y', psi', x'', y'', psi'')``; see :data:`PathSample`.
        """
        p = self._params[bisect_right(self._interior, gamma)]
        if p[0] == _KIND_LINE:
            _, g0, x0, y0, psi0, c, s = p
            d = gamma - g0
            return (x0 + c * d, y0 + s * d, psi0, c, s, 0.0, 0.0, 0.0, 0.0)
        _, g0, cx, cy, psi0, rho, th0, dirn, kappa, inv_rho = p
        d = gamma - g0
        dth = kappa * d
        theta = th0 + dth
        ct = math.cos(theta)
        st = math.sin(theta)
        return (
            cx + rho * ct,
            cy + rho * st,
            psi0 + dth,
            -dirn * st,
            dirn * ct,
            kappa,
            -inv_rho * ct,
            -inv_rho * st,
            0.0,
        )


def sample_path(path: CompositePath, gammas: Sequence[float] | np.ndarray) -> np.ndarray:
    """Convenience (not hot): ``path.eval`` at each gamma, as an ``(N, 9)`` array."""
    import numpy as np

    return np.array([path.eval(float(g)) for g in np.asarray(gammas, dtype=float).ravel()])


def _closest_on_line(
    seg: Line, px: float, py: float, allow_before: bool, allow_after: bool
) -> tuple[float, float]:
    """(squared distance, s) of the closest point on the (possibly extended) line."""
    c = math.cos(seg.heading)
    s = math.sin(seg.heading)
    dx = px - seg.start[0]
    dy = py - seg.start[1]
    t = dx * c + dy * s
    if t < 0.0 and not allow_before:
        t = 0.0
    if t > seg.length and not allow_after:
        t = seg.length
    qx, qy = seg.point(t)
    return ((px - qx) ** 2 + (py - qy) ** 2, t)


def _closest_on_arc(
    seg: Arc, px: float, py: float, allow_before: bool, allow_after: bool
) -> tuple[float, float]:
    """(squared distance, s) of the closest point on the (possibly extended) arc.

    The closest point of the whole circle (polar angle of the point) is used when it lies on
    the arc or on an allowed extension (the extension with the smaller overshoot when both
    are allowed); otherwise the nearer end point.
    """
    dx = px - seg.center[0]
    dy = py - seg.center[1]
    phi = math.atan2(dy, dx)
    # angle travelled from the start, in the direction of motion, in [0, 2 pi)
    a = (seg.direction * (phi - seg.start_angle)) % _TWO_PI
    length = seg.length
    s_fwd = a * seg.radius
    if s_fwd <= length:
        candidates = [s_fwd]
    else:
        options: list[tuple[float, float]] = []
        if allow_after:
            options.append((s_fwd - length, s_fwd))
        if allow_before:
            s_back = s_fwd - _TWO_PI * seg.radius
            options.append((-s_back, s_back))
        candidates = [min(options)[1]] if options else [0.0, length]
    best = (math.inf, 0.0)
    for s in candidates:
        qx, qy = seg.point(s)
        d2 = (px - qx) ** 2 + (py - qy) ** 2
        if d2 < best[0]:
            best = (d2, s)
    return best


def closest_gamma(path: CompositePath, point: Sequence[float] | np.ndarray) -> float:
    """Global closest-point projection of ``point`` (x, y) (m) onto the path.

    Exact per segment (clamped projection on lines, angle clamp on arcs) including the
    extensions beyond the first and last segments; ties between segments go to the earlier
    segment. Used to
    initialise ``gamma(t0)`` (Sec. VII).

    Returns:
        ``gamma`` (m) of the closest point.
    """
    px, py = _point("point", point)
    n = len(path.segments)
    best_d2 = math.inf
    best_gamma = path.gamma_start
    for k, seg in enumerate(path.segments):
        before = k == 0
        after = k == n - 1
        if isinstance(seg, Line):
            d2, s = _closest_on_line(seg, px, py, before, after)
        else:
            d2, s = _closest_on_arc(seg, px, py, before, after)
        if d2 < best_d2:
            best_d2 = d2
            best_gamma = path.joints[k] + s
    return best_gamma


@dataclass(frozen=True, slots=True)
class Reparam:
    """Piecewise-linear reparameterization ``gamma = gamma(xi)``, ``R(xi) = d gamma/d xi``.

    Piece ``k`` covers ``gamma`` in ``[gamma_breaks[k-1], gamma_breaks[k])`` (the first and
    last pieces extend to -inf and +inf; right-continuous at breaks) and has constant slope
    ``R_values[k] > 0`` (m of gamma per unit of xi). ``gamma(xi_ref) = gamma_ref``.

    Attributes:
        gamma_breaks: strictly increasing interior breakpoints in gamma (m).
        R_values: one positive finite ``R`` per piece (``len(gamma_breaks) + 1`` values).
        gamma_ref: anchor gamma (m).
        xi_ref: xi at the anchor.
        xi_breaks: the breakpoints in xi, derived.
    """

    gamma_breaks: tuple[float, ...]
    R_values: tuple[float, ...]
    gamma_ref: float = 0.0
    xi_ref: float = 0.0
    xi_breaks: tuple[float, ...] = field(init=False)
    _gb: list[float] = field(init=False, repr=False, compare=False)
    _xb: list[float] = field(init=False, repr=False, compare=False)
    _anchors: tuple[tuple[float, float, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        gb = [_finite(f"gamma_breaks[{k}]", g) for k, g in enumerate(self.gamma_breaks)]
        Rv = [_finite(f"R_values[{k}]", R) for k, R in enumerate(self.R_values)]
        if len(Rv) != len(gb) + 1:
            raise PathError(
                f"Reparam needs len(R_values) == len(gamma_breaks) + 1, got {len(Rv)} and {len(gb)}"
            )
        for k, R in enumerate(Rv):
            if R <= 0.0:
                raise PathError(f"R_values[{k}] must be positive, got {R}")
        for k in range(1, len(gb)):
            if not gb[k] > gb[k - 1]:
                raise PathError(f"gamma_breaks must be strictly increasing (index {k})")
        gamma_ref = _finite("gamma_ref", self.gamma_ref)
        xi_ref = _finite("xi_ref", self.xi_ref)
        # xi at each break, propagated outwards from the piece holding the reference.
        m = len(Rv)
        k_ref = bisect_right(gb, gamma_ref)
        xb = [0.0] * len(gb)
        for j in range(k_ref, m - 1):  # break j ends piece j
            g_prev, x_prev = (gamma_ref, xi_ref) if j == k_ref else (gb[j - 1], xb[j - 1])
            xb[j] = x_prev + (gb[j] - g_prev) / Rv[j]
        for j in range(k_ref - 1, -1, -1):  # break j starts piece j + 1
            g_next, x_next = (gamma_ref, xi_ref) if j == k_ref - 1 else (gb[j + 1], xb[j + 1])
            xb[j] = x_next - (g_next - gb[j]) / Rv[j + 1]
        for k in range(1, len(xb)):
            if not xb[k] > xb[k - 1]:
                raise PathError("Reparam pieces too short: xi breakpoints not increasing")
        anchors: list[tuple[float, float, float]] = []
        for k in range(m):
            if k == k_ref:
                anchors.append((gamma_ref, xi_ref, Rv[k]))
            elif k > 0:
                anchors.append((gb[k - 1], xb[k - 1], Rv[k]))
            else:
                anchors.append((gb[0], xb[0], Rv[0]))
        object.__setattr__(self, "gamma_breaks", tuple(gb))
        object.__setattr__(self, "R_values", tuple(Rv))
        object.__setattr__(self, "gamma_ref", gamma_ref)
        object.__setattr__(self, "xi_ref", xi_ref)
        object.__setattr__(self, "xi_breaks", tuple(xb))
        object.__setattr__(self, "_gb", gb)
        object.__setattr__(self, "_xb", xb)
        object.__setattr__(self, "_anchors", tuple(anchors))

    @classmethod
    def from_gamma_breaks(
        cls,
        gamma_breaks: Sequence[float],
        R_values: Sequence[float],
        gamma_ref: float = 0.0,
        xi_ref: float = 0.0,
    ) -> Reparam:
        """Build from interior gamma breakpoints (m) and one ``R`` per piece."""
        return cls(tuple(gamma_breaks), tuple(R_values), gamma_ref, xi_ref)

    @classmethod
    def from_path(
        cls,
        path: CompositePath,
        R_values: Sequence[float],
        gamma_ref: float | None = None,
        xi_ref: float | None = None,
    ) -> Reparam:
        """One ``R`` per path segment, breaks at the path's joints.

        Defaults: ``gamma_ref = path.gamma_start`` and ``xi_ref = gamma_ref``.
        """
        g_ref = path.gamma_start if gamma_ref is None else gamma_ref
        x_ref = g_ref if xi_ref is None else xi_ref
        if len(R_values) != len(path.segments):
            raise PathError(f"need one R per segment ({len(path.segments)}), got {len(R_values)}")
        return cls(tuple(path.joints[1:]), tuple(R_values), g_ref, x_ref)

    def gamma_of_xi(self, xi: float) -> float:
        """``gamma(xi)`` (m)."""
        g, x, R = self._anchors[bisect_right(self._xb, xi)]
        return g + R * (xi - x)

    def R_of_xi(self, xi: float) -> float:
        """``R(xi) = d gamma / d xi`` (right-continuous at breaks)."""
        return self._anchors[bisect_right(self._xb, xi)][2]

    def anchor_table(self) -> tuple[list[float], tuple[tuple[float, float, float], ...]]:
        """For hot loops that inline :meth:`gamma_R_of_xi`: (the xi breaks, the anchors
        ``(g, x, R)`` indexed by ``bisect_right`` on them; ``gamma = g + R (xi - x)``).
        Read-only."""
        return self._xb, self._anchors

    def gamma_R_of_xi(self, xi: float) -> tuple[float, float]:
        """``(gamma(xi), R(xi))`` with a single lookup."""
        g, x, R = self._anchors[bisect_right(self._xb, xi)]
        return (g + R * (xi - x), R)

    def xi_of_gamma(self, gamma: float) -> float:
        """Inverse map ``xi(gamma)``."""
        g, x, R = self._anchors[bisect_right(self._gb, gamma)]
        return x + (gamma - g) / R


def u_path(
    i: int, *, line_start_x: float = -200.0, exit_length: float = 400.0
) -> tuple[CompositePath, Reparam]:
    """The paper's "U" path for vehicle ``i`` (Sec. VII, as reconstructed in docs/paper-example.md).

    Line ``y = -25 + 20 i`` with heading 0 from ``x = line_start_x`` up to ``x = 55``
    (``gamma = x`` on it), a clockwise half circle of radius ``20 i`` m centred on (55, -25),
    then the line ``y = -25 - 20 i`` with heading -pi of length ``exit_length`` (m).
    ``R = 1`` on the lines and ``R = i`` on the half circle, ``xi = gamma`` on the first
    line, so the half circle spans ``20 pi`` in xi for every vehicle.

    Args:
        i: vehicle index, >= 1.
        line_start_x: x (m) where the first line starts, < 55.
        exit_length: length (m) of the last line, > 0.
    """
    if isinstance(i, bool) or not isinstance(i, Integral) or i < 1:
        raise PathError(f"u_path: vehicle index must be an integer >= 1, got {i!r}")
    x0 = _finite("line_start_x", line_start_x)
    if not x0 < 55.0:
        raise PathError(f"u_path: line_start_x must be < 55, got {x0}")
    radius = 20.0 * int(i)
    cx, cy = 55.0, -25.0
    path = CompositePath(
        (
            Line(start=(x0, cy + radius), heading=0.0, length=55.0 - x0),
            Arc(center=(cx, cy), radius=radius, start_angle=0.5 * math.pi, sweep=-math.pi),
            Line(start=(cx, cy - radius), heading=-math.pi, length=exit_length),
        ),
        gamma_start=x0,
    )
    reparam = Reparam.from_path(path, (1.0, float(i), 1.0), gamma_ref=0.0, xi_ref=0.0)
    return path, reparam
