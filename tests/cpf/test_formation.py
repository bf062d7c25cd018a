"""phi(t) schedule: quintic transitions against their closed form."""

from __future__ import annotations

import pytest
from numpy.testing import assert_allclose

from cpf.formation import FormationError, FormationSchedule, Transition


def _schedule(duration: float = 20.0) -> FormationSchedule:
    return FormationSchedule(
        initial=(0.0, 0.0, 0.0),
        transitions=(Transition(t_start=150.0, phi=(5 / 3, -10 / 3, 5 / 3), duration=duration),),
    )


def test_before_during_after() -> None:
    s = _schedule()
    phi, phid, phidd = s.at(100.0)
    assert phi == (0.0, 0.0, 0.0) and phid == (0.0, 0.0, 0.0) and phidd == (0.0, 0.0, 0.0)
    # midpoint of a quintic smoothstep: s(1/2) = 1/2, s'(1/2) = 15/8 (closed form)
    phi, phid, _ = s.at(160.0)
    assert_allclose(phi, (5 / 6, -10 / 6, 5 / 6), atol=1e-12)
    assert_allclose(phid, tuple(15 / 8 * p / 20.0 for p in (5 / 3, -10 / 3, 5 / 3)), atol=1e-12)
    phi, phid, phidd = s.at(170.0)
    assert_allclose(phi, (5 / 3, -10 / 3, 5 / 3), atol=1e-12)
    assert phid == (0.0, 0.0, 0.0)


def test_derivatives_match_finite_differences() -> None:
    c = _schedule().component(1)
    eps = 1e-5
    for t in (151.0, 155.5, 163.2, 169.0):
        p_plus, pd_plus, _ = c.at(t + eps)
        p_minus, pd_minus, _ = c.at(t - eps)
        _, pd, pdd = c.at(t)
        # central differences: truncation O(eps^2 * p''') ~ 1e-10, rounding ~ 1e-16/eps
        assert_allclose((p_plus - p_minus) / (2 * eps), pd, atol=1e-8)
        assert_allclose((pd_plus - pd_minus) / (2 * eps), pdd, atol=1e-8)


def test_step_when_duration_zero() -> None:
    c = _schedule(duration=0.0).component(0)
    assert c.at(149.999) == (0.0, 0.0, 0.0)
    assert c.at(150.0) == (5 / 3, 0.0, 0.0)


def test_invalid_schedules_refused() -> None:
    with pytest.raises(FormationError, match="expected 3 entries"):
        FormationSchedule(initial=(0.0, 0.0, 0.0), transitions=(Transition(1.0, (1.0,), 1.0),))
    with pytest.raises(FormationError, match="before the previous"):
        FormationSchedule(
            initial=(0.0,),
            transitions=(Transition(10.0, (1.0,), 10.0), Transition(15.0, (2.0,), 1.0)),
        )
    with pytest.raises(FormationError, match="duration"):
        FormationSchedule(initial=(0.0,), transitions=(Transition(10.0, (1.0,), -1.0),))
