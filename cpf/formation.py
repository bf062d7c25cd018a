"""Time-varying formation pattern phi(t) (Sec. III).

The desired offsets of the coordination states, ``phi(t)`` (m of xi, one entry per
vehicle), switch between constant patterns through smooth transitions.  A
transition from ``phi_a`` to ``phi_b`` starting at ``t_s`` with duration ``T`` uses
the quintic smoothstep s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5 (tau = (t - t_s)/T),
which is C^2: phi, phi_dot and phi_ddot are continuous, and phi_dot, phi_ddot
vanish at both ends.  A duration of 0 gives a step (phi_dot = phi_ddot = 0,
the impulse of the step is not represented).

The speed assignment of the path follower uses phi_dot and the feed-forward
v_d_dot uses phi_ddot (Sec. III: v_d = R(xi) (v_L + phi_dot)).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass

from cpf.errors import CpfError


class FormationError(CpfError):
    """A formation schedule is malformed."""


@dataclass(frozen=True)
class Transition:
    """One change of formation.

    Attributes:
        t_start: start of the transition, s.
        phi: target pattern, one entry per vehicle (id order), m of xi.
        duration: length of the transition, s (0 means a step).
    """

    t_start: float
    phi: tuple[float, ...]
    duration: float


def _smoothstep(tau: float) -> tuple[float, float, float]:
    """Quintic smoothstep s(tau) and its first two derivatives in tau, tau in [0, 1]."""
    t2 = tau * tau
    t3 = t2 * tau
    s = t3 * (10.0 - 15.0 * tau + 6.0 * t2)
    ds = 30.0 * t2 * (1.0 - 2.0 * tau + t2)
    dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2)
    return s, ds, dds


@dataclass(frozen=True)
class FormationSchedule:
    """phi(t) built from an initial pattern and a sequence of transitions.

    Attributes:
        initial: phi(t0), one entry per vehicle (id order), m of xi.
        transitions: changes sorted by start time; a transition must end before the
            next one starts.
    """

    initial: tuple[float, ...]
    transitions: tuple[Transition, ...] = ()

    def __post_init__(self) -> None:
        n = len(self.initial)
        if n == 0:
            raise FormationError("formation.initial: empty pattern")
        prev_end = -math.inf
        for k, tr in enumerate(self.transitions):
            if len(tr.phi) != n:
                raise FormationError(
                    f"formation.changes[{k}].phi: expected {n} entries, got {len(tr.phi)}"
                )
            vals = (tr.t_start, tr.duration, *tr.phi)
            if not all(math.isfinite(v) for v in vals):
                raise FormationError(f"formation.changes[{k}]: non-finite value")
            if tr.duration < 0.0:
                raise FormationError(f"formation.changes[{k}].duration: must be >= 0")
            if tr.t_start < prev_end:
                raise FormationError(
                    f"formation.changes[{k}].t: starts at {tr.t_start} before the previous "
                    f"transition ends at {prev_end}"
                )
            prev_end = tr.t_start + tr.duration
        if not all(math.isfinite(v) for v in self.initial):
            raise FormationError("formation.initial: non-finite value")

    @property
    def n(self) -> int:
        return len(self.initial)

    def component(self, index: int) -> FormationComponent:
        """The scalar schedule phi_i(t) of the vehicle at matrix index ``index``."""
        return FormationComponent(
            initial=self.initial[index],
            starts=tuple(tr.t_start for tr in self.transitions),
            durations=tuple(tr.duration for tr in self.transitions),
            targets=tuple(tr.phi[index] for tr in self.transitions),
        )

    def at(self, t: float) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """(phi, phi_dot, phi_ddot) at time t (s), vectors in id order."""
        comps = [self.component(i).at(t) for i in range(self.n)]
        return (
            tuple(c[0] for c in comps),
            tuple(c[1] for c in comps),
            tuple(c[2] for c in comps),
        )


@dataclass(frozen=True)
class FormationComponent:
    """phi_i(t) for one vehicle, evaluated in plain floats (hot path of the agent)."""

    initial: float
    starts: tuple[float, ...]
    durations: tuple[float, ...]
    targets: tuple[float, ...]

    def at(self, t: float) -> tuple[float, float, float]:
        """(phi_i, phi_i_dot, phi_i_ddot) at time t: m, m/s, m/s^2 of xi."""
        k = bisect_right(self.starts, t) - 1
        if k < 0:
            return self.initial, 0.0, 0.0
        prev = self.initial if k == 0 else self.targets[k - 1]
        target = self.targets[k]
        dur = self.durations[k]
        elapsed = t - self.starts[k]
        if dur <= 0.0 or elapsed >= dur:
            return target, 0.0, 0.0
        s, ds, dds = _smoothstep(elapsed / dur)
        delta = target - prev
        return prev + delta * s, delta * ds / dur, delta * dds / (dur * dur)

