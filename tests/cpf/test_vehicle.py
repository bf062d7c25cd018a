"""Tests of cpf.vehicle: the paper's model (Sec. VII), M validation, plant derivative, RK4."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from cpf.errors import CpfError, ModelError, UnknownPresetError
from cpf.vehicle import (
    PAPER_VESSEL,
    PRESETS,
    Vec3,
    VesselModel,
    VesselParams,
    f_paper,
    kinematics,
    plant_derivative,
    preset,
    rk4_step,
)


def test_paper_parameters_are_the_printed_ones() -> None:
    p = PAPER_VESSEL
    assert (p.m_u, p.m_v, p.I_r) == (500.0, 1000.0, 700.0)
    damping = (p.X_u, p.X_uu, p.Y_v, p.Y_vv, p.N_r, p.N_rr)
    assert damping == (-1.0, -25.0, -10.0, -200.0, -0.5, -1500.0)


@pytest.mark.parametrize(
    ("nu", "expected"),
    [
        # hand computation of D(nu) nu + C(nu) nu with the Sec. VII coefficients:
        # f_u = (-1 - 25*2)*2 - 1000*0.5*(-1) = -102 + 500 = 398
        # f_v = (-10 - 200*1)*(-1) + 500*0.5*2 = 210 + 500 = 710
        # f_r = (-0.5 - 1500*0.5)*0.5 = -375.25
        ((2.0, -1.0, 0.5), (398.0, 710.0, -375.25)),
        # f_u = (-1 - 25)*(-1) - 1000*(-0.1)*0.2 = 26 + 20 = 46
        # f_v = (-10 - 200*0.2)*0.2 + 500*(-0.1)*(-1) = -10 + 50 = 40
        # f_r = (-0.5 - 1500*0.1)*(-0.1) = 15.05
        ((-1.0, 0.2, -0.1), (46.0, 40.0, 15.05)),
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ],
)
def test_f_paper_matches_hand_computation(nu: Vec3, expected: Vec3) -> None:
    eta = (3.0, -4.0, 0.7)
    # a handful of float operations on O(1e3) numbers: rounding << 1e-12 relative
    assert_allclose(f_paper(PAPER_VESSEL, nu, eta), expected, rtol=1e-12, atol=1e-12)
    assert_allclose(VesselModel.paper().f(nu, eta), expected, rtol=1e-12, atol=1e-12)


def test_paper_model_mass_matrix_and_inverse() -> None:
    model = VesselModel.paper()
    assert model.M == ((500.0, 0.0, 0.0), (0.0, 1000.0, 0.0), (0.0, 0.0, 700.0))
    # inverse of a diagonal matrix: exact up to one rounding
    assert_allclose(
        np.array(model.M_inv), np.diag([1 / 500, 1 / 1000, 1 / 700]), rtol=1e-15, atol=0.0
    )


def _zero_f(nu: Vec3, eta: Vec3) -> Vec3:
    return (0.0, 0.0, 0.0)


@pytest.mark.parametrize(
    "M",
    [
        ((1.0, 0.1, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),  # not symmetric
        ((1.0, 2.0, 0.0), (2.0, 1.0, 0.0), (0.0, 0.0, 1.0)),  # symmetric, eigenvalue -1
        ((1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)),  # singular (PSD only)
        ((1.0, 0.0, 0.0), (0.0, -5.0, 0.0), (0.0, 0.0, 1.0)),  # negative definite direction
        ((1.0, 0.0), (0.0, 1.0)),  # wrong shape
        ((1.0, 0.0, 0.0), (0.0, math.nan, 0.0), (0.0, 0.0, 1.0)),  # not finite
    ],
)
def test_mass_matrix_validation_rejects(M: tuple[tuple[float, ...], ...]) -> None:
    with pytest.raises(ModelError):
        VesselModel(M=M, f=_zero_f)  # type: ignore[arg-type]


def test_vessel_model_rejects_non_callable_f() -> None:
    with pytest.raises(ModelError):
        VesselModel(M=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), f=3.0)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "change", [{"m_u": 0.0}, {"I_r": -1.0}, {"X_u": math.nan}, {"N_rr": math.inf}, {"m_v": "1"}]
)
def test_vessel_params_validation(change: dict[str, object]) -> None:
    values: dict[str, object] = {
        "m_u": 1.0, "m_v": 1.0, "I_r": 1.0, "X_u": 0.0, "X_uu": 0.0,
        "Y_v": 0.0, "Y_vv": 0.0, "N_r": 0.0, "N_rr": 0.0,
    }  # fmt: skip
    values.update(change)
    with pytest.raises(ModelError):
        VesselParams(**values)  # type: ignore[arg-type]


def test_presets() -> None:
    assert preset("paper-vessel") is PRESETS["paper-vessel"]
    assert preset("paper-vessel").M == VesselModel.paper().M
    with pytest.raises(UnknownPresetError) as info:
        preset("submarine")
    assert isinstance(info.value, CpfError)
    assert info.value.valid == ("paper-vessel",)
    assert "paper-vessel" in str(info.value)
    with pytest.raises(TypeError):
        PRESETS["x"] = VesselModel.paper()  # type: ignore[index]


def test_plant_derivative_general_M_against_numpy() -> None:
    rng = np.random.default_rng(7)
    B = rng.normal(size=(3, 3))
    M_np = B @ B.T + 3.0 * np.eye(3)
    M = tuple(tuple(float(x) for x in row) for row in M_np)

    def f(nu: Vec3, eta: Vec3) -> Vec3:
        return (-2.0 * nu[0] + eta[2], -nu[1] * abs(nu[1]), math.sin(eta[0]) - nu[2])

    model = VesselModel(M=M, f=f)  # type: ignore[arg-type]
    for _ in range(20):
        eta = tuple(rng.normal(size=3).tolist())
        nu = tuple(rng.normal(size=3).tolist())
        tau = tuple(rng.normal(size=3).tolist())
        eta_dot, nu_dot = plant_derivative(model, eta, nu, tau)
        psi = eta[2]
        J = np.array(
            [[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]]
        )
        # kinematics (1): exact formula, rounding only
        assert_allclose(eta_dot, J @ np.array(nu), rtol=1e-13, atol=1e-14)
        assert_allclose(kinematics(eta, nu), J @ np.array(nu), rtol=1e-13, atol=1e-14)
        # dynamics (2): M nu_dot = f + tau; cond(M) is small (M >= 3I), so 1e-12 covers rounding
        rhs = np.array(f(nu, eta)) + np.array(tau)
        assert_allclose(M_np @ np.array(nu_dot), rhs, rtol=1e-12, atol=1e-12)


def test_rk4_linear_surge_damping_closed_form() -> None:
    # m u_dot = X_u u + tau_u with X_uu = 0 and v = r = 0, psi = 0:
    # u(t) = u_ss + (u0 - u_ss) exp(X_u t / m), u_ss = -tau_u / X_u,
    # x(t) = u_ss t + (u0 - u_ss) m / (-X_u) (1 - exp(X_u t / m)).
    params = VesselParams(
        m_u=500.0, m_v=1000.0, I_r=700.0, X_u=-100.0, X_uu=0.0,
        Y_v=-10.0, Y_vv=-200.0, N_r=-0.5, N_rr=-1500.0,
    )  # fmt: skip
    model = VesselModel.paper(params)
    u0, tau_u, dt, n = 2.0, 50.0, 0.05, 200
    lam = params.X_u / params.m_u  # -0.2 1/s
    u_ss = -tau_u / params.X_u
    eta: Vec3 = (1.0, 2.0, 0.0)
    nu: Vec3 = (u0, 0.0, 0.0)
    for _ in range(n):
        eta, nu = rk4_step(model, eta, nu, (tau_u, 0.0, 0.0), dt)
    t = n * dt
    u_exact = u_ss + (u0 - u_ss) * math.exp(lam * t)
    x_exact = 1.0 + u_ss * t + (u0 - u_ss) / (-lam) * (1.0 - math.exp(lam * t))
    # RK4 on y' = lam y: per-step relative error ~ (lam dt)^5 / 120 = 8.3e-13, times 200 steps
    # ~1.7e-10 relative on the transient (u0 - u_ss) = 1.5 m/s -> atol 1e-9 m/s (and m for x,
    # whose error is the time integral of u's, <= 10 s * 1.7e-10 * 1.5).
    assert_allclose(nu[0], u_exact, rtol=0.0, atol=1e-9)
    assert_allclose(eta[0], x_exact, rtol=0.0, atol=1e-9)
    assert nu[1:] == (0.0, 0.0)
    assert eta[1:] == (2.0, 0.0)
