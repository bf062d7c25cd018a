"""Tests of cpf.pathfollow: the Sec. V law, its derivation and the closed-loop Lyapunov decay."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cpf.errors import ControlParameterError, CpfError
from cpf.pathfollow import (
    PAPER_PF_GAINS,
    PFGains,
    lyapunov,
    mu,
    pf_control,
    pf_terms,
    wrap_angle,
)
from cpf.paths import Arc, CompositePath, Line, closest_gamma, u_path
from cpf.vehicle import Vec3, VesselModel, plant_derivative

MODEL = VesselModel.paper()
K1 = PAPER_PF_GAINS.K1
K2 = PAPER_PF_GAINS.K2


def _coupled_model() -> VesselModel:
    """A model with a full (non-diagonal) M, to exercise the general formulas."""
    M = ((500.0, 30.0, -20.0), (30.0, 1000.0, 50.0), (-20.0, 50.0, 700.0))

    def f(nu: Vec3, eta: Vec3) -> Vec3:
        u, v, r = nu
        return (-5.0 * u * abs(u) + 40.0 * r * v, -30.0 * v - 60.0 * r * u, -80.0 * r * abs(r))

    return VesselModel(M=M, f=f, name="coupled")


def _paths() -> dict[str, CompositePath]:
    return {
        "line": CompositePath((Line(start=(0.0, 0.0), heading=0.3, length=100.0),)),
        "ccw-arc": CompositePath(
            (Arc(center=(0.0, 0.0), radius=30.0, start_angle=0.0, sweep=math.pi / 2),)
        ),
        "cw-arc": CompositePath(
            (Arc(center=(5.0, -3.0), radius=12.0, start_angle=1.0, sweep=-2.0),)
        ),
        "u-path-2": u_path(2)[0],
    }


def test_gains_validation() -> None:
    assert PAPER_PF_GAINS.K1 == (0.15, 0.15, 0.15)
    assert PAPER_PF_GAINS.K2 == (200.0, 200.0, 200.0)
    assert PFGains.isotropic(0.15, 200.0) == PAPER_PF_GAINS
    for bad in [
        {"K1": (0.1, 0.0, 0.1), "K2": (1.0, 1.0, 1.0)},
        {"K1": (0.1, 0.1, 0.1), "K2": (1.0, -1.0, 1.0)},
        {"K1": (0.1, math.nan, 0.1), "K2": (1.0, 1.0, 1.0)},
        {"K1": (0.1, 0.1), "K2": (1.0, 1.0, 1.0)},
        {"K1": (0.1, 0.1, 0.1), "K2": (1.0, 1.0, math.inf)},
        {"K1": "abc", "K2": (1.0, 1.0, 1.0)},
    ]:
        with pytest.raises(ControlParameterError) as info:
            PFGains(**bad)  # type: ignore[arg-type]
        assert isinstance(info.value, CpfError)


def test_wrap_angle() -> None:
    assert wrap_angle(math.pi) == math.pi
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi, abs=1e-15)
    assert wrap_angle(0.25) == 0.25
    assert wrap_angle(-0.25) == -0.25
    assert wrap_angle(2 * math.pi + 0.1) == pytest.approx(0.1, abs=1e-15)
    assert wrap_angle(-7.0) == pytest.approx(-7.0 + 2 * math.pi, abs=1e-15)


def _random_state(
    rng: np.random.Generator, path: CompositePath
) -> tuple[Vec3, Vec3, float, float, float]:
    """Random (eta, nu, gamma, v_d, v_d_dot) near the path, gamma inside a segment."""
    k = int(rng.integers(len(path.segments)))
    a = path.joints[k]
    b = path.gamma_end if k == len(path.segments) - 1 else path.joints[k + 1]
    gamma = float(rng.uniform(a + 0.1 * (b - a), b - 0.1 * (b - a)))
    s = path.eval(gamma)
    eta = (
        s[0] + float(rng.normal(0.0, 3.0)),
        s[1] + float(rng.normal(0.0, 3.0)),
        s[2] + float(rng.uniform(-2.5, 2.5)) + 2 * math.pi * float(rng.integers(-2, 3)),
    )
    nu = (float(rng.normal(0.0, 1.0)), float(rng.normal(0.0, 0.5)), float(rng.normal(0.0, 0.1)))
    return eta, nu, gamma, float(rng.uniform(0.3, 1.5)), float(rng.normal(0.0, 0.05))


@pytest.mark.parametrize("model", [MODEL, _coupled_model()], ids=["paper", "coupled"])
def test_pf_control_matches_matrix_form(model: VesselModel) -> None:
    rng = np.random.default_rng(11)
    k1, k2 = (0.15, 0.3, 0.2), (200.0, 150.0, 300.0)
    for path in _paths().values():
        for _ in range(25):
            eta, nu, gamma, v_d, v_d_dot = _random_state(rng, path)
            sample = path.eval(gamma)
            tau, z1, z2 = pf_control(model, k1, k2, eta, nu, sample, v_d, v_d_dot)
            ref = pf_terms(model, k1, k2, eta, nu, sample, v_d, v_d_dot)
            # same formulas, different operation order: rounding on |tau| <~ 1e4 -> 1e-9
            assert_allclose(tau, ref.tau, rtol=1e-12, atol=1e-9)
            assert_allclose(z1, ref.z1, rtol=1e-12, atol=1e-12)
            assert_allclose(z2, ref.z2, rtol=1e-12, atol=1e-12)
            assert_allclose(np.array(nu) - z2, ref.alpha, rtol=1e-12, atol=1e-12)
            assert abs(z1[2]) <= math.pi  # heading error wrapped before use
            m = mu(model, k1, eta, sample, v_d, z1, z2)
            assert_allclose(m, ref.mu, rtol=1e-11, atol=1e-9)
            V = lyapunov(model, z1, z2)
            z1a, z2a = np.array(z1), np.array(z2)
            V_ref = 0.5 * z1a @ z1a + 0.5 * z2a @ np.array(model.M) @ z2a
            assert_allclose(V, V_ref, rtol=1e-13)


def test_steady_state_tau_closed_forms() -> None:
    # On the path with nu = alpha (z1 = z2 = 0) and constant v_d, the law reduces to
    # tau = -f(nu): alpha^t + alpha^gamma v_d = 0 (derived by hand for lines and circles).
    v_d = 1.2
    line = CompositePath((Line(start=(1.0, 2.0), heading=0.4, length=50.0),))
    s = line.eval(10.0)
    tau, z1, z2 = pf_control(MODEL, K1, K2, (s[0], s[1], s[2]), (v_d, 0.0, 0.0), s, v_d, 0.0)
    # tau_u = -(X_u + X_|u|u v_d) v_d = -(-1 - 25*1.2)*1.2 = 37.2 N
    assert_allclose(tau, (37.2, 0.0, 0.0), rtol=1e-13, atol=1e-12)
    assert_allclose(z1 + z2, (0.0,) * 6, atol=1e-12)
    rho = 25.0
    ccw = CompositePath((Arc(center=(0.0, 0.0), radius=rho, start_angle=0.2, sweep=3.0),))
    s = ccw.eval(7.0)
    r = v_d / rho
    tau, z1, z2 = pf_control(MODEL, K1, K2, (s[0], s[1], s[2]), (v_d, 0.0, r), s, v_d, 0.0)
    # tau = -f: (37.2, -m_u r u, -(N_r + N_|r|r |r|) r); r = 0.048 rad/s
    expected = (37.2, -500.0 * r * v_d, -(-0.5 - 1500.0 * r) * r)
    assert_allclose(tau, expected, rtol=1e-12, atol=1e-11)
    assert_allclose(z1 + z2, (0.0,) * 6, atol=1e-12)


def test_heading_error_is_wrapped() -> None:
    path = _paths()["line"]
    s = path.eval(3.0)
    for turns in (-2, -1, 1, 3):
        eta = (s[0], s[1], s[2] + 0.1 + 2 * math.pi * turns)
        tau, z1, _ = pf_control(MODEL, K1, K2, eta, (0.0, 0.0, 0.0), s, 1.0, 0.0)
        eta0 = (s[0], s[1], s[2] + 0.1)
        tau0, _, _ = pf_control(MODEL, K1, K2, eta0, (0.0, 0.0, 0.0), s, 1.0, 0.0)
        assert z1[2] == pytest.approx(0.1, abs=1e-12)
        assert_allclose(tau, tau0, rtol=1e-10, atol=1e-9)  # |psi| up to 20 rad: cos/sin rounding
    # the boundary: a heading error of exactly -pi maps to +pi (interval (-pi, pi])
    flat = CompositePath((Line(start=(0.0, 0.0), heading=0.0, length=1.0),)).eval(0.5)
    _, z1, _ = pf_control(MODEL, K1, K2, (0.5, 0.0, -math.pi), (0.0, 0.0, 0.0), flat, 1.0, 0.0)
    assert z1[2] == math.pi


def _v_d_profile(t: float) -> tuple[float, float]:
    """A smooth time-varying desired speed and its derivative."""
    return 0.9 + 0.2 * math.sin(0.3 * t), 0.06 * math.cos(0.3 * t)


def _shift(x: tuple[float, ...], d: tuple[float, ...], h: float) -> tuple[float, ...]:
    return tuple(a + h * b for a, b in zip(x, d, strict=True))


def _shift3(x: Vec3, d: Vec3, h: float) -> Vec3:
    return (x[0] + h * d[0], x[1] + h * d[1], x[2] + h * d[2])


def _alpha_along(
    path: CompositePath,
    eta: Vec3,
    eta_dot: Vec3,
    nu: Vec3,
    gamma: float,
    gamma_dot: float,
    t: float,
    hh: float,
) -> np.ndarray:
    """alpha at the point reached after moving hh along (eta_dot, gamma_dot, t_dot = 1)."""
    v_d, v_d_dot = _v_d_profile(t + hh)
    sample = path.eval(gamma + hh * gamma_dot)
    return pf_terms(MODEL, K1, K2, _shift3(eta, eta_dot, hh), nu, sample, v_d, v_d_dot).alpha


def _V_along(
    model: VesselModel,
    k1: Vec3,
    k2: Vec3,
    path: CompositePath,
    eta: Vec3,
    eta_dot: Vec3,
    nu: Vec3,
    nu_dot: Vec3,
    gamma: float,
    gamma_dot: float,
    t: float,
    hh: float,
) -> float:
    """V at the point reached after moving hh along the closed-loop vector field."""
    v_d, v_d_dot = _v_d_profile(t + hh)
    sample = path.eval(gamma + hh * gamma_dot)
    e = _shift3(eta, eta_dot, hh)
    n = _shift3(nu, nu_dot, hh)
    _, z1, z2 = pf_control(model, k1, k2, e, n, sample, v_d, v_d_dot)
    return lyapunov(model, z1, z2)


@pytest.mark.parametrize("name", ["line", "ccw-arc", "cw-arc", "u-path-2"])
def test_alpha_dot_equals_alpha_t_plus_alpha_gamma_gamma_dot(name: str) -> None:
    # alpha depends on (eta, gamma, t); move along eta_dot = J nu, gamma_dot (any), t_dot = 1.
    path = _paths()[name]
    rng = np.random.default_rng(5)
    h = 1e-6
    for _ in range(20):
        eta, nu, gamma, _, _ = _random_state(rng, path)
        t = float(rng.uniform(0.0, 30.0))
        gamma_dot = float(rng.uniform(-0.5, 2.0))
        eta_dot, _ = plant_derivative(MODEL, eta, nu, (0.0, 0.0, 0.0))
        v_d, v_d_dot = _v_d_profile(t)
        terms = pf_terms(MODEL, K1, K2, eta, nu, path.eval(gamma), v_d, v_d_dot)
        args = (path, eta, eta_dot, nu, gamma, gamma_dot, t)
        fd = (_alpha_along(*args, h) - _alpha_along(*args, -h)) / (2 * h)
        # central difference, h = 1e-6 on |alpha| <~ 10: rounding ~ eps*10/h = 2e-9,
        # truncation h^2/6 |alpha'''| ~ 1e-12 -> atol 1e-7
        assert_allclose(fd, terms.alpha_t + terms.alpha_gamma * gamma_dot, rtol=0.0, atol=1e-7)


@pytest.mark.parametrize("model", [MODEL, _coupled_model()], ids=["paper", "coupled"])
@pytest.mark.parametrize("name", ["line", "ccw-arc", "cw-arc", "u-path-2"])
def test_closed_loop_v_dot_identity(model: VesselModel, name: str) -> None:
    # V_dot = -z1'K1z1 - z2'K2z2 + mu zeta along the closed-loop flow with gamma_dot = v_d + zeta
    path = _paths()[name]
    rng = np.random.default_rng(6)
    h = 1e-5
    k1, k2 = (0.15, 0.25, 0.1), (200.0, 120.0, 260.0)
    for _ in range(20):
        eta, nu, gamma, _, _ = _random_state(rng, path)
        t = float(rng.uniform(0.0, 30.0))
        zeta = float(rng.normal(0.0, 0.5))
        v_d, v_d_dot = _v_d_profile(t)
        sample = path.eval(gamma)
        tau, z1, z2 = pf_control(model, k1, k2, eta, nu, sample, v_d, v_d_dot)
        eta_dot, nu_dot = plant_derivative(model, eta, nu, tau)
        gamma_dot = v_d + zeta

        args_v = (model, k1, k2, path, eta, eta_dot, nu, nu_dot, gamma, gamma_dot, t)
        fd = (_V_along(*args_v, h) - _V_along(*args_v, -h)) / (2 * h)
        m = mu(model, k1, eta, sample, v_d, z1, z2)
        terms = (
            -sum(k * z * z for k, z in zip(k1, z1, strict=True)),
            -sum(k * z * z for k, z in zip(k2, z2, strict=True)),
            m * zeta,
        )
        scale = 1.0 + sum(abs(x) for x in terms) + lyapunov(model, z1, z2)
        # V <~ 1e4: rounding eps*V/h ~ 2e-7, truncation h^2/6 |V'''| ~ 1e-10 * V'''; both are
        # below 1e-7 relative to the scale of V and its rate -> rtol-like bound 1e-7 * scale
        assert abs(fd - sum(terms)) <= 1e-7 * scale, (fd, terms)


def _simulate_zeta0(
    path: CompositePath,
    eta0: Vec3,
    T: float,
    dt: float = 0.05,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """RK4 of plant + pf_control with gamma_dot = v_d = 1 (zeta = 0), tau evaluated per stage."""

    def rhs(x: tuple[float, ...]) -> tuple[float, ...]:
        eta = (x[0], x[1], x[2])
        nu = (x[3], x[4], x[5])
        tau, _, _ = pf_control(MODEL, K1, K2, eta, nu, path.eval(x[6]), 1.0, 0.0)
        ed, nd = plant_derivative(MODEL, eta, nu, tau)
        return (*ed, *nd, 1.0)

    def sample(x: tuple[float, ...]) -> tuple[float, Vec3, Vec3]:
        eta = (x[0], x[1], x[2])
        nu = (x[3], x[4], x[5])
        _, z1, z2 = pf_control(MODEL, K1, K2, eta, nu, path.eval(x[6]), 1.0, 0.0)
        return lyapunov(MODEL, z1, z2), z1, z2

    x: tuple[float, ...] = (*eta0, 0.0, 0.0, 0.0, closest_gamma(path, eta0[0:2]))
    n = round(T / dt)
    ts, Vs, z1s, z2s = [0.0], [], [], []
    V, z1, z2 = sample(x)
    Vs.append(V)
    z1s.append(z1)
    z2s.append(z2)
    add: Callable[[tuple[float, ...], tuple[float, ...], float], tuple[float, ...]] = _shift
    for k in range(n):
        k1 = rhs(x)
        k2 = rhs(add(x, k1, dt / 2))
        k3 = rhs(add(x, k2, dt / 2))
        k4 = rhs(add(x, k3, dt))
        x = tuple(
            xi + dt / 6 * (a + 2 * b + 2 * c + d)
            for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)
        )
        V, z1, z2 = sample(x)
        ts.append((k + 1) * dt)
        Vs.append(V)
        z1s.append(z1)
        z2s.append(z2)
    return np.array(ts), np.array(Vs), np.array(z1s), np.array(z2s)


@pytest.mark.parametrize(
    ("name", "eta0"),
    [
        ("line", (2.0, -4.0, 1.2)),
        ("ccw-arc", (36.0, 5.0, -0.5)),  # outside the circle, heading off by ~2 rad
        ("cw-arc", (5.0, -3.0, 2.0)),  # at the centre of the circle
    ],
)
def test_closed_loop_zeta0_lyapunov_decreases(name: str, eta0: Vec3) -> None:
    path = _paths()[name]
    ts, V, z1, z2 = _simulate_zeta0(path, eta0, T=120.0)
    # V_dot = -z1'K1z1 - z2'K2z2 < 0; RK4 local error O(dt^5) is far below the per-step decrease
    # (>= ~1.5% of V per step at the slowest closed-loop rate ~0.15 1/s), so V must decrease at
    # every sample up to rounding (1e-9 relative slack)
    assert np.all(V[1:] <= V[:-1] * (1.0 + 1e-9))
    assert V[0] > 1.0
    # slowest linear error mode has rate ~0.158 1/s (K1 = 0.15, K2/M = 0.2..0.4): from |z| ~ 10
    # to 1e-3 takes ~60 s plus the transient; check z1, z2 < 1e-3 from t = 100 s on
    late = ts >= 100.0
    assert np.max(np.abs(z1[late])) < 1e-3
    assert np.max(np.abs(z2[late])) < 1e-3
