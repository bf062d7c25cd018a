"""Tests of cpf.paths: segment geometry, derivatives, joints, closest point, Reparam, U paths."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cpf.errors import CpfError, PathDiscontinuityError, PathError
from cpf.paths import (
    Arc,
    CompositePath,
    Line,
    Reparam,
    closest_gamma,
    sample_path,
    u_path,
)

# Central differences with step H on values of magnitude <= ~500 m: rounding error
# ~ eps * 500 / H = 1.1e-8, truncation H^2/6 |x'''| <= H^2 / (6 rho^2) ~ 1e-13 for rho >= 1 m.
H = 1e-5
ATOL_D1 = 5e-8
# Second derivatives are checked by central differences of the analytic first derivatives
# (magnitude <= 1): rounding ~ eps / H = 2.2e-11, truncation H^2 / (6 rho^3) negligible.
ATOL_D2 = 1e-9


def _fd_check(path: CompositePath, gammas: np.ndarray) -> None:
    for g in gammas:
        g = float(g)
        s0 = np.array(path.eval(g))
        sp = np.array(path.eval(g + H))
        sm = np.array(path.eval(g - H))
        assert_allclose(s0[3:6], (sp[0:3] - sm[0:3]) / (2 * H), rtol=0.0, atol=ATOL_D1)
        assert_allclose(s0[6:9], (sp[3:6] - sm[3:6]) / (2 * H), rtol=0.0, atol=ATOL_D2)
        # arc length parameterization: unit tangent, aligned with psi_d
        assert_allclose(math.hypot(s0[3], s0[4]), 1.0, rtol=0.0, atol=1e-14)
        assert_allclose(s0[3:5], (math.cos(s0[2]), math.sin(s0[2])), rtol=0.0, atol=1e-12)


def _interior_gammas(path: CompositePath, rng: np.random.Generator, n: int) -> np.ndarray:
    """Random gammas inside the segments (>= 1e-3 m from joints), plus the extensions."""
    out = []
    edges = [*path.joints, path.gamma_end]
    for a, b in itertools.pairwise(edges):
        out.append(rng.uniform(a + 1e-3, b - 1e-3, size=n))
    out.append(rng.uniform(path.gamma_start - 100.0, path.gamma_start - 1e-3, size=n))
    out.append(rng.uniform(path.gamma_end + 1e-3, path.gamma_end + 100.0, size=n))
    return np.concatenate(out)


@pytest.mark.parametrize(
    "segment",
    [
        Line(start=(1.0, -2.0), heading=0.7, length=30.0),
        Line(start=(0.0, 0.0), heading=-math.pi, length=5.0),
        Arc(center=(3.0, 4.0), radius=7.0, start_angle=0.3, sweep=2.0),  # counter-clockwise
        Arc(center=(-3.0, 1.0), radius=2.5, start_angle=-1.0, sweep=-4.0),  # clockwise
    ],
)
def test_single_segment_derivatives(segment: Line | Arc) -> None:
    rng = np.random.default_rng(1)
    path = CompositePath((segment,), gamma_start=-3.0)
    _fd_check(path, _interior_gammas(path, rng, 10))
    # the segment's own geometry at its start and end
    assert_allclose(path.eval(-3.0)[0:2], segment.start, rtol=0.0, atol=1e-12)
    assert_allclose(path.eval(-3.0 + segment.length)[0:2], segment.end, rtol=0.0, atol=1e-12)
    assert_allclose(path.eval(-3.0)[2], segment.start_heading, rtol=0.0, atol=1e-15)
    assert_allclose(
        path.eval(-3.0 + segment.length)[2], segment.end_heading, rtol=0.0, atol=1e-12
    )


def test_arc_curvature_signs() -> None:
    ccw = CompositePath((Arc(center=(0.0, 0.0), radius=4.0, start_angle=0.0, sweep=1.0),))
    cw = CompositePath((Arc(center=(0.0, 0.0), radius=4.0, start_angle=0.0, sweep=-1.0),))
    # ccw from (4, 0): heading +pi/2, curvature +1/4; cw: heading -pi/2, curvature -1/4
    assert_allclose(ccw.eval(0.0)[0:6], (4.0, 0.0, math.pi / 2, 0.0, 1.0, 0.25), atol=1e-15)
    assert_allclose(cw.eval(0.0)[0:6], (4.0, 0.0, -math.pi / 2, 0.0, -1.0, -0.25), atol=1e-15)
    # second derivative points to the centre with magnitude 1/rho in both directions
    assert_allclose(ccw.eval(0.0)[6:9], (-0.25, 0.0, 0.0), atol=1e-15)
    assert_allclose(cw.eval(0.0)[6:9], (-0.25, 0.0, 0.0), atol=1e-15)


def _mixed_path() -> CompositePath:
    """Line, ccw arc, cw arc, then a line with a heading kink of +0.5 rad."""
    a1 = Arc(center=(10.0, 5.0), radius=5.0, start_angle=-math.pi / 2, sweep=math.pi / 2)
    p1 = a1.end  # (15, 5), heading pi/2
    a2 = Arc(center=(p1[0] + 3.0, p1[1]), radius=3.0, start_angle=math.pi, sweep=-2.5)
    l2 = Line(start=a2.end, heading=a2.end_heading + 0.5, length=12.0)
    return CompositePath(
        (Line(start=(0.0, 0.0), heading=0.0, length=10.0), a1, a2, l2), gamma_start=2.0
    )


def test_composite_derivatives_and_joints() -> None:
    rng = np.random.default_rng(2)
    path = _mixed_path()
    _fd_check(path, _interior_gammas(path, rng, 8))
    assert path.joints[0] == 2.0
    assert_allclose(path.length, 10.0 + 5.0 * math.pi / 2 + 3.0 * 2.5 + 12.0, rtol=1e-15)
    for k, joint in enumerate(path.joints[1:], start=1):
        left = path.eval(math.nextafter(joint, -math.inf))
        at = path.eval(joint)
        # position continuous within the construction tolerance (1e-9 m) plus one ulp of travel
        assert_allclose(at[0:2], left[0:2], rtol=0.0, atol=1e-9)
        # right-continuous: the sample at the joint comes from the segment starting there
        assert path.segment_index(joint) == k
        seg = path.segments[k]
        expected_curv = seg.direction / seg.radius if isinstance(seg, Arc) else 0.0
        assert at[5] == pytest.approx(expected_curv, abs=1e-15)
    # tangent continuous at the first two joints, unwrapped across the cw arc, then a +0.5 kink
    j = path.joints
    assert_allclose(path.eval(j[1])[2], path.eval(math.nextafter(j[1], -1e9))[2], atol=1e-12)
    assert_allclose(path.eval(j[2])[2], path.eval(math.nextafter(j[2], -1e9))[2], atol=1e-12)
    kink = path.eval(j[3])[2] - path.eval(math.nextafter(j[3], -1e9))[2]
    assert_allclose(kink, 0.5, atol=1e-12)


def test_heading_unwrapped_across_pi() -> None:
    # ccw full-and-a-half turn: psi_d grows past pi continuously; next line keeps the branch
    arc = Arc(center=(0.0, 0.0), radius=1.0, start_angle=0.0, sweep=3 * math.pi)
    line = Line(start=arc.end, heading=-math.pi / 2, length=1.0)  # == 3.5 pi modulo 2 pi
    path = CompositePath((arc, line))
    assert_allclose(path.eval(arc.length)[2], 3.5 * math.pi, atol=1e-12)
    assert_allclose(path.eval(arc.length + 0.5)[2], 3.5 * math.pi, atol=1e-12)
    psi = sample_path(path, np.linspace(-1.0, arc.length + 2.0, 2001))[:, 2]
    assert np.max(np.abs(np.diff(psi))) < 0.01  # step 0.005 m on curvature 1 -> jumps 0.005


@pytest.mark.parametrize("i", [1, 2, 3])
def test_u_path_geometry(i: int) -> None:
    path, _ = u_path(i)
    rho = 20.0 * i
    assert path.joints == pytest.approx((-200.0, 55.0, 55.0 + math.pi * rho), abs=1e-12)
    # gamma = x on the first line, y = -25 + 20 i, heading 0
    for g in (-200.0, -5.0, 0.0, 54.9):
        assert_allclose(path.eval(g)[0:3], (g, -25.0 + rho, 0.0), atol=1e-12)
    # apex of the half circle and its end; heading -pi/2 then -pi (unwrapped, clockwise)
    mid = path.eval(55.0 + 0.5 * math.pi * rho)
    assert_allclose(mid[0:3], (55.0 + rho, -25.0, -math.pi / 2), atol=1e-12)
    assert_allclose(mid[5], -1.0 / rho, atol=1e-15)
    end_arc = 55.0 + math.pi * rho
    assert_allclose(path.eval(end_arc)[0:3], (55.0, -25.0 - rho, -math.pi), atol=1e-12)
    assert_allclose(path.eval(end_arc + 100.0)[0:3], (-45.0, -25.0 - rho, -math.pi), atol=1e-12)
    # psi_d decreases monotonically from 0 to -pi over the arc
    psi = sample_path(path, np.linspace(55.0, end_arc, 200))[:, 2]
    assert np.all(np.diff(psi) < 0.0)
    # tangent continuity at both joints (line tangent to circle)
    for joint in path.joints[1:]:
        left = path.eval(math.nextafter(joint, -math.inf))
        at = path.eval(joint)
        assert_allclose(at[0:5], left[0:5], rtol=0.0, atol=1e-9)
    _fd_check(path, _interior_gammas(path, np.random.default_rng(i), 5))


def test_closest_gamma_paper_initial_positions() -> None:
    # Sec. VII: eta_i(t0) positions give gamma(t0) = (-5, -5, 5)
    got = [closest_gamma(u_path(i)[0], p) for i, p in ((1, (-5, -5)), (2, (-5, 15)), (3, (5, 17)))]
    assert_allclose(got, (-5.0, -5.0, 5.0), rtol=0.0, atol=1e-9)


def test_closest_gamma_arcs_and_extensions() -> None:
    path, _ = u_path(2)
    rho = 40.0
    # outside the half circle at polar angle 0 -> arc apex
    assert_allclose(closest_gamma(path, (55.0 + rho + 3.0, -25.0)), 55.0 + 0.5 * math.pi * rho)
    # inside the circle at polar angle -pi/4 (clockwise from pi/2 by 3 pi/4)
    q = (55.0 + 10.0 * math.cos(-math.pi / 4), -25.0 + 10.0 * math.sin(-math.pi / 4))
    assert_allclose(closest_gamma(path, q), 55.0 + 0.75 * math.pi * rho, atol=1e-9)
    # before the start of the first line: its backward extension
    assert_allclose(closest_gamma(path, (-300.0, 16.0)), -300.0, atol=1e-9)
    # beyond the end of the last line: its forward extension (heading -pi)
    end = path.gamma_end
    assert_allclose(closest_gamma(path, (55.0 - 500.0, -66.0)), end + 100.0, atol=1e-9)
    # a single ccw arc (both extensions): before start -> backward, past end -> forward
    arc = CompositePath((Arc(center=(0.0, 0.0), radius=2.0, start_angle=0.0, sweep=math.pi / 2),))
    assert_allclose(closest_gamma(arc, (3 * math.cos(-0.4), 3 * math.sin(-0.4))), -0.8, atol=1e-12)
    assert_allclose(closest_gamma(arc, (3 * math.cos(2.0), 3 * math.sin(2.0))), 4.0, atol=1e-12)
    # arc in the middle of a path: clamped to its end points
    mid = CompositePath(
        (
            Line(start=(-1.0, -2.0), heading=0.0, length=1.0),
            Arc(center=(0.0, 0.0), radius=2.0, start_angle=-math.pi / 2, sweep=math.pi / 2),
            Line(start=(2.0, 0.0), heading=math.pi / 2, length=1.0),
        )
    )
    # projection on every segment vs a brute-force dense sampling of the path
    rng = np.random.default_rng(3)
    gs = np.linspace(-3.0, mid.gamma_end + 3.0, 200001)
    pts = sample_path(mid, gs)[:, 0:2]
    for p in rng.uniform(-4.0, 4.0, size=(30, 2)):
        g = closest_gamma(mid, p)
        d_best = np.min(np.hypot(*(pts - p).T))
        d_got = math.hypot(*(np.array(mid.eval(g)[0:2]) - p))
        # dense grid spacing 7e-5 m: the brute-force minimum is within (7e-5)^2 / (2 rho) of
        # the true one, so the exact projection can only be better by less than 1e-8
        assert d_got <= d_best + 1e-8


@pytest.mark.parametrize("i", [1, 2, 3])
def test_u_path_reparam(i: int) -> None:
    path, rep = u_path(i)
    a, b = path.joints[1], path.joints[2]
    # half circle of length 20 pi i at R = i spans 20 pi in xi (rounding ~1e-13)
    assert_allclose(rep.xi_of_gamma(b) - rep.xi_of_gamma(a), 20.0 * math.pi, atol=1e-12)
    # xi = gamma on the first line
    for g in (-200.0, -5.0, 0.0, 55.0):
        assert rep.xi_of_gamma(g) == pytest.approx(g, abs=1e-12)
        assert rep.gamma_of_xi(g) == pytest.approx(g, abs=1e-12)
    assert rep.R_of_xi(0.0) == 1.0
    assert rep.R_of_xi(55.0 + 1.0) == float(i)
    assert rep.R_of_xi(55.0) == float(i)  # right-continuous at the break
    assert rep.R_of_xi(55.0 + 20 * math.pi + 1.0) == 1.0
    assert rep.gamma_R_of_xi(60.0) == (rep.gamma_of_xi(60.0), rep.R_of_xi(60.0))


def test_reparam_round_trip_and_continuity() -> None:
    rng = np.random.default_rng(4)
    rep = Reparam.from_gamma_breaks(
        [-10.0, 0.0, 7.5, 30.0], [0.5, 2.0, 1.0, 3.0, 0.25], gamma_ref=3.0, xi_ref=-4.0
    )
    assert rep.gamma_of_xi(-4.0) == pytest.approx(3.0, abs=1e-14)
    for xi in rng.uniform(-200.0, 200.0, size=200):
        g = rep.gamma_of_xi(float(xi))
        # a few operations on O(1e2) numbers: rounding ~1e-13
        assert rep.xi_of_gamma(g) == pytest.approx(xi, abs=1e-12)
        # slope is R(xi): central difference of a piecewise-linear map is exact away from breaks
        if np.min(np.abs(np.array(rep.xi_breaks) - xi)) > 1e-3:
            slope = (rep.gamma_of_xi(float(xi) + 1e-4) - rep.gamma_of_xi(float(xi) - 1e-4)) / 2e-4
            assert slope == pytest.approx(rep.R_of_xi(float(xi)), rel=1e-8)
    for gb, xb in zip(rep.gamma_breaks, rep.xi_breaks, strict=True):
        assert rep.gamma_of_xi(xb) == pytest.approx(gb, abs=1e-12)
        assert rep.gamma_of_xi(math.nextafter(xb, -math.inf)) == pytest.approx(gb, abs=1e-12)
    assert np.all(np.diff(rep.xi_breaks) > 0)
    # piece lengths in xi = piece lengths in gamma / R
    assert_allclose(np.diff(rep.xi_breaks), np.diff(rep.gamma_breaks) / [2.0, 1.0, 3.0])


def test_reparam_from_path() -> None:
    path = _mixed_path()
    rep = Reparam.from_path(path, [1.0, 2.0, 3.0, 4.0])
    assert rep.gamma_breaks == path.joints[1:]
    assert rep.xi_of_gamma(path.gamma_start) == path.gamma_start
    with pytest.raises(PathError):
        Reparam.from_path(path, [1.0, 2.0])


@pytest.mark.parametrize(
    "make",
    [
        lambda: Line(start=(0.0, 0.0), heading=0.0, length=0.0),
        lambda: Line(start=(0.0, 0.0), heading=0.0, length=-1.0),
        lambda: Line(start=(math.nan, 0.0), heading=0.0, length=1.0),
        lambda: Line(start=(0.0, 0.0, 0.0), heading=0.0, length=1.0),  # type: ignore[arg-type]
        lambda: Line(start=(0.0, 0.0), heading=math.inf, length=1.0),
        lambda: Arc(center=(0.0, 0.0), radius=0.0, start_angle=0.0, sweep=1.0),
        lambda: Arc(center=(0.0, 0.0), radius=-2.0, start_angle=0.0, sweep=1.0),
        lambda: Arc(center=(0.0, 0.0), radius=1.0, start_angle=0.0, sweep=0.0),
        lambda: Arc(center=(0.0, 0.0), radius=1.0, start_angle=math.nan, sweep=1.0),
        lambda: Arc(center=(0.0,), radius=1.0, start_angle=0.0, sweep=1.0),  # type: ignore[arg-type]
        lambda: CompositePath(()),
        lambda: CompositePath(("line",)),  # type: ignore[arg-type]
        lambda: CompositePath((Line(start=(0.0, 0.0), heading=0.0, length=1.0),), math.inf),
        lambda: Reparam((), (0.0,)),
        lambda: Reparam((), (-1.0,)),
        lambda: Reparam((), (math.inf,)),
        lambda: Reparam((1.0,), (1.0,)),
        lambda: Reparam((1.0, 1.0), (1.0, 1.0, 1.0)),
        lambda: Reparam((2.0, 1.0), (1.0, 1.0, 1.0)),
        lambda: Reparam((math.nan,), (1.0, 1.0)),
        lambda: u_path(0),
        lambda: u_path(True),
        lambda: u_path(1.5),  # type: ignore[arg-type]
        lambda: u_path(1, line_start_x=60.0),
    ],
)
def test_bad_inputs_raise(make: object) -> None:
    with pytest.raises(PathError):
        make()  # type: ignore[operator]


def test_discontinuous_path_names_the_joint() -> None:
    a = Line(start=(0.0, 0.0), heading=0.0, length=1.0)
    b = Line(start=(1.0, 0.0), heading=0.3, length=1.0)
    c = Line(start=(3.0, 0.0), heading=0.0, length=1.0)  # b ends near (1.96, 0.30)
    with pytest.raises(PathDiscontinuityError) as info:
        CompositePath((a, b, c))
    assert info.value.joint == 2
    assert isinstance(info.value, CpfError)
    assert "joint 2" in str(info.value)
    # within tolerance: accepted
    CompositePath((a, Line(start=(1.0 + 5e-10, 0.0), heading=0.0, length=1.0)))
    with pytest.raises(PathDiscontinuityError):
        CompositePath((a, Line(start=(1.0 + 2e-9, 0.0), heading=0.0, length=1.0)))
