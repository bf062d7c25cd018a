"""The per-vehicle step code: plant + path following (Sec. V) + coordination (6)-(8).

``AgentCore`` is pure (no I/O, no clock): the reference simulator (``cpf.sim``) and
the vehicle process (``cpf.agents.process``) both drive it with the same calls, so a
lockstep fleet reproduces ``cpf simulate`` exactly.

State of a vehicle with a plant, integrated by fixed-step RK4:
``(x, y, psi, u, v, r, chi)`` -- eta (m, m, rad; inertial frame), nu (m/s, m/s,
rad/s; body frame) and the information state chi_i = xi_i - phi_i (m of xi).
A virtual leader integrates chi alone.  The path parameter is algebraic,
gamma = gamma(xi) (the reparameterisation of Sec. III), and the predictors of the
neighbours' information states are exact affine functions of time, (7):
chi_hat_j(t) = c_j + v_L (t - t_c_j) between resets.

Event semantics (see ARCHITECTURE.md):

* integration runs on the fixed grid ``t0 + m dt``; a step is split only at the
  agent's own event instants (telemetry samples, transmissions, deliveries and
  topology switches addressed to it), never at a grant boundary, so the result
  does not depend on how a scheduler slices time;
* on *arriving* at an instant t the agent samples telemetry and transmits
  chi_i(t^-);
* events (predictor resets, topology switches) stamped t are applied when
  integration *leaves* t, so their arrival order does not matter.

Coordination laws (:class:`CoordinationLaw`, ``coordination.law`` of a scenario): the
paper's periodic law transmits at t0 + k h and predicts chi_hat_j = c_j + v_L (t - t_c);
the zero-order hold transmits at the same instants and holds chi_hat_j = c_j; the
event-triggered law predicts like the paper but transmits at a grid instant t0 + m dt
when ``|chi_i - chi_hat_i|`` reaches the threshold of :class:`EventTrigger` (chi_hat_i:
its receivers' predictor since its last transmission), so its next possible
transmission (:meth:`AgentCore.next_send_time`) is always the next grid instant.
"""

from __future__ import annotations

import enum
import heapq
import math
from bisect import bisect_right
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial

from cpf.errors import CausalityError, CpfError, DivergenceError
from cpf.formation import FormationComponent
from cpf.pathfollow import PFGains, lyapunov, pf_control
from cpf.paths import CompositePath, Reparam, closest_gamma
from cpf.vehicle import VesselModel, _f_paper_coeffs, plant_derivative

#: Two instants closer than this are the same instant (s).  Event times are computed
#: as t0 + k*h etc. and may differ from grid points t0 + m*dt by rounding only.
TIME_TOL = 1e-9
#: A delivery applied later than t_deliver + LATE_FRACTION * h counts as late.
LATE_FRACTION = 0.1


def update_index(t0: float, h: float, t: float) -> float:
    """(t - t0) / h: the (fractional) index k of instant t (s) among t_k = t0 + k h."""
    return (t - t0) / h


def is_update_instant(t0: float, h: float, t: float) -> bool:
    """Whether t (s) is an update instant t_k = t0 + k h, k >= 0, up to rounding."""
    k = update_index(t0, h, t)
    return k > -TIME_TOL and abs(k - round(k)) <= TIME_TOL * max(1.0, abs(k))


def next_update_instant(t0: float, h: float, t: float, *, strict: bool) -> float:
    """The first update instant t_k = t0 + k h (k >= 0) after t (``strict``) or at or after
    t (s).  The one rounding rule of the project: instants within TIME_TOL relative are
    the same instant."""
    k = update_index(t0, h, t)
    kr = round(k)
    if abs(k - kr) <= TIME_TOL * max(1.0, abs(k)):
        kn = kr + 1 if strict else kr
    else:
        kn = math.ceil(k)
    return t0 + max(kn, 0) * h


class CoordinationLaw(enum.Enum):
    """When a vehicle transmits chi_i and how its neighbours predict chi_j between
    deliveries (``coordination.law`` of a scenario)."""

    #: the paper: transmit at every t_k = t0 + k h, predictor (7) chi_hat_j = c_j +
    #: v_L (t - t_c) reset by (8)
    PERIODIC = "periodic"
    #: transmit at every t_k, no predictor: chi_hat_j = c_j held between updates
    ZOH = "zoh"
    #: event-triggered: transmit when |chi_i - chi_hat_i| reaches the threshold of
    #: :class:`EventTrigger` (checked at every integration step), predictor (7)
    EVENT = "event"


@dataclass(frozen=True)
class EventTrigger:
    """The event-triggered law's threshold and minimum inter-event time.

    Vehicle i checks at every grid instant t = t0 + m dt whether
    ``|chi_i(t^-) - chi_hat_i(t)| >= delta0 + delta1 exp(-lam (t - t0))`` and
    ``t - t_last >= min_interval``, where chi_hat_i(t) = chi_i(t_last) + v_L (t - t_last)
    is the predictor its receivers run since its last transmission t_last; if so it
    transmits chi_i(t^-).  It always transmits at t0.

    Attributes:
        delta0: threshold floor, m of xi (> 0).
        delta1: decaying part of the threshold at t0, m of xi (>= 0).
        lam: decay rate lambda of the threshold, 1/s (>= 0).
        min_interval: minimum time between two transmissions, s (>= 0; the check runs
            every dt, so dt is the effective minimum).
    """

    delta0: float = 0.01
    delta1: float = 0.0
    lam: float = 0.0
    min_interval: float = 0.0

    def threshold(self, t: float, t0: float) -> float:
        """delta0 + delta1 exp(-lam (t - t0)), m of xi."""
        if self.delta1 == 0.0:
            return self.delta0
        return self.delta0 + self.delta1 * math.exp(-self.lam * (t - t0))


#: The event trigger's defaults (delta0 = 0.01 m of xi, no decaying part, no minimum).
DEFAULT_EVENT = EventTrigger()


class Compensation(enum.Enum):
    """How a delivered chi_j(t_send) resets the predictor at delivery time t_now."""

    NONE = "none"  #: plain reset (8): chi_hat_j = chi_j(t_send)
    DELAY = "delay"  #: predictor model (7): chi_hat_j = chi_j(t_send) + v_L (t_now - t_send)


@dataclass(frozen=True)
class PlantConfig:
    """The physical part of a vehicle.

    Attributes:
        model: 3-DOF vessel model (M, f), (1)-(2).
        gains: path-following gains K1, K2 (Sec. V).
        path: desired path eta_d(gamma), gamma = arc length (m).
        reparam: xi -> gamma reparameterisation with scale R(xi) (Sec. III).
        eta0: initial pose (x m, y m, psi rad), inertial frame.
        nu0: initial body velocity (u m/s, v m/s, r rad/s).
        gamma0: initial path parameter (m); None selects the closest point (the paper).
    """

    model: VesselModel
    gains: PFGains
    path: CompositePath
    reparam: Reparam
    eta0: tuple[float, float, float]
    nu0: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gamma0: float | None = None


@dataclass(frozen=True)
class AgentConfig:
    """Everything one vehicle needs to know, fixed for the run.

    Attributes:
        vehicle_id: id of this vehicle (>= 1).
        t0: initial time and first update instant, s.
        dt: RK4 step, s.
        h: communication period, s; update instants t_k = t0 + k h.
        v_L: leader speed, 1/s (m of xi per s).
        kc: coordination gain k_ci, 1/s.
        neighbors: ids this vehicle receives from (N_i).
        formation: phi_i(t) of this vehicle.
        telemetry_period: period of telemetry samples, s.
        plant: the vehicle's plant, or None for a virtual leader.
        xi0: initial xi of a virtual vehicle (ignored with a plant), m.
        compensation: predictor reset rule on delayed deliveries.
        tx_offset: transmission offset within the period (TDMA), s, 0 <= offset < h.
        clock_offset: this vehicle's clock reads t + clock_offset + clock_drift (t - t0), s.
        clock_drift: rate error of this vehicle's clock, s/s (> -1).  The vehicle sends
            when its own clock reads t0 + k h + tx_offset, so transmissions of vehicles
            with different clocks are not simultaneous.  (Message time stamps and delay
            compensation use the true time.)
        law: the coordination law (periodic, zero-order hold, event-triggered).
        event: the event-triggered law's parameters (used only with ``law`` EVENT);
            the event law sends on the integration grid and allows neither
            ``tx_offset`` nor clock errors.
    """

    vehicle_id: int
    t0: float
    dt: float
    h: float
    v_L: float
    kc: float
    neighbors: tuple[int, ...]
    formation: FormationComponent
    telemetry_period: float
    plant: PlantConfig | None
    xi0: float = 0.0
    compensation: Compensation = Compensation.NONE
    tx_offset: float = 0.0
    clock_offset: float = 0.0
    clock_drift: float = 0.0
    law: CoordinationLaw = CoordinationLaw.PERIODIC
    event: EventTrigger = DEFAULT_EVENT

    def __post_init__(self) -> None:
        for name in ("t0", "dt", "h", "v_L", "kc", "telemetry_period", "xi0", "tx_offset",
                     "clock_offset", "clock_drift"):
            if not math.isfinite(getattr(self, name)):
                raise CpfError(f"agent {self.vehicle_id}: {name} is not finite")
        if self.dt <= 0 or self.h <= 0 or self.telemetry_period <= 0:
            raise CpfError(f"agent {self.vehicle_id}: dt, h and telemetry_period must be > 0")
        if self.kc < 0:
            raise CpfError(f"agent {self.vehicle_id}: kc must be >= 0")
        if not 0.0 <= self.tx_offset < self.h:
            raise CpfError(f"agent {self.vehicle_id}: tx_offset must lie in [0, h)")
        if not -0.5 < self.clock_drift < 0.5:
            raise CpfError(f"agent {self.vehicle_id}: clock_drift must lie in (-0.5, 0.5)")
        if self.vehicle_id in self.neighbors:
            raise CpfError(f"agent {self.vehicle_id}: a vehicle cannot be its own neighbour")
        if self.law is CoordinationLaw.ZOH and self.compensation is Compensation.DELAY:
            raise CpfError(f"agent {self.vehicle_id}: delay compensation needs the predictor "
                           "(7); the zoh law has none")
        if self.law is CoordinationLaw.EVENT:
            ev = self.event
            for name in ("delta0", "delta1", "lam", "min_interval"):
                if not math.isfinite(getattr(ev, name)):
                    raise CpfError(f"agent {self.vehicle_id}: event.{name} is not finite")
            if ev.delta0 <= 0 or ev.delta1 < 0 or ev.lam < 0 or ev.min_interval < 0:
                raise CpfError(f"agent {self.vehicle_id}: event trigger needs delta0 > 0 and "
                               "delta1, lambda, min_interval >= 0")
            if self.tx_offset != 0.0 or self.clock_offset != 0.0 or self.clock_drift != 0.0:
                raise CpfError(f"agent {self.vehicle_id}: the event law sends on the "
                               "integration grid: no tx_offset (TDMA) or clock errors")

    def clock_instant(self, k: int) -> float:
        """When this vehicle's clock reads t0 + k h + tx_offset (true time, s)."""
        if self.clock_offset == 0.0 and self.clock_drift == 0.0:
            return self.t0 + k * self.h + self.tx_offset
        return self.t0 + (k * self.h + self.tx_offset - self.clock_offset) / (
            1.0 + self.clock_drift
        )

    def first_send_index(self) -> int:
        """The first k whose clock instant is at or after t0 (a clock ahead skips some)."""
        k = 0
        while self.clock_instant(k) < self.t0 - TIME_TOL:
            k += 1
        return k

    def telemetry_instants(self, t_end: float) -> list[float]:
        """Every telemetry instant in [t0, t_end], s: the sample instants
        t0 + q telemetry_period and the transmission instants, instants within TIME_TOL
        being one (exactly where :meth:`AgentCore.advance` emits a sample)."""
        samples = []
        q = 0
        while self.t0 + q * self.telemetry_period <= t_end + TIME_TOL:
            samples.append(self.t0 + q * self.telemetry_period)
            q += 1
        out: list[float] = []
        for t in sorted(samples + self.send_instants(t_end)):
            if not out or t - out[-1] > TIME_TOL:
                out.append(t)
        return out

    def send_instants(self, t_end: float) -> list[float]:
        """Every transmission instant in [t0, t_end], s, of the periodic laws (the
        event-triggered law's instants depend on the run: CpfError)."""
        if self.law is CoordinationLaw.EVENT:
            raise CpfError(f"agent {self.vehicle_id}: the event law's transmission instants "
                           "are not known before the run")
        k = self.first_send_index()
        out = []
        while self.clock_instant(k) <= t_end + TIME_TOL:
            out.append(self.clock_instant(k))
            k += 1
        return out


@dataclass(frozen=True)
class Delivery:
    """A neighbour's information state handed to this vehicle by the network.

    Attributes:
        t_deliver: instant at which the reset applies, s.
        src: sender id j.
        chi: chi_j(t_send), m of xi.
        t_send: send instant, s.
        seq: sender's transmission sequence number.
    """

    t_deliver: float
    src: int
    chi: float
    t_send: float
    seq: int


@dataclass(frozen=True)
class TopologySwitch:
    """New neighbour set and gain applied from ``t_effective`` (s) on."""

    t_effective: float
    version: int
    neighbors: tuple[int, ...]
    kc: float


@dataclass(frozen=True)
class Transmission:
    """chi_i(t^-) sent at its transmission instant."""

    src: int
    seq: int
    t: float
    chi: float


@dataclass(frozen=True)
class Telemetry:
    """One telemetry sample (the ``state`` message of docs/protocol.md); plant fields are
    None for a virtual vehicle.

    Units: t s; eta (m, m, rad); nu (m/s, m/s, rad/s); tau (N, N, N m); gamma m;
    xi, chi, phi m of xi; phi_dot m/s; pf_error m; zeta, v_d m/s; z1 (m, m, rad)
    body frame; z2 (m/s, m/s, rad/s); V Lyapunov function of Sec. V.  ``late``: the
    deliveries applied so far more than 0.1 h after their delivery instant (a realtime
    vehicle that was slow or frozen; always 0 in lockstep).
    """

    vehicle_id: int
    seq: int
    t: float
    update: bool
    xi: float
    chi: float
    phi: float
    phi_dot: float
    chi_hat: tuple[tuple[int, float], ...]
    topology_version: int
    eta: tuple[float, float, float] | None = None
    nu: tuple[float, float, float] | None = None
    tau: tuple[float, float, float] | None = None
    gamma: float | None = None
    pf_error: float | None = None
    zeta: float | None = None
    v_d: float | None = None
    z1: tuple[float, float, float] | None = None
    z2: tuple[float, float, float] | None = None
    V: float | None = None
    late: int = 0


Output = Transmission | Telemetry


@dataclass(order=True)
class _Queued:
    t: float
    rank: int  # 0: topology switch, 1: delivery -- switches first at one instant
    order: int
    event: Delivery | TopologySwitch = field(compare=False)


class AgentCore:
    """One vehicle's plant and controllers, advanced by grants.

    Use: ``queue(event)`` for every delivery/topology switch addressed to this
    vehicle (at any time before integration reaches it), ``advance(T)`` to
    integrate up to the grant T; it returns the outputs produced on the way
    (telemetry samples and transmissions, in time order).
    """

    def __init__(self, config: AgentConfig) -> None:
        self.config = config
        c = config
        self._t = c.t0
        self._m = 0  # index of the last grid point reached (t0 + m dt)
        self._started = False
        self._kc = c.kc
        self._neighbors = c.neighbors
        self._topology_version = 1
        self._queue: list[_Queued] = []
        self._order = 0
        self._tx_seq = 0
        self._tm_seq = 0
        self._k_send = 0  # index of the next transmission instant
        self._k_first = config.first_send_index()
        self._tx_next = config.clock_instant(self._k_first)  # send_instant(self._k_send)
        # the predictor's slope: v_L (7), or 0 for the zero-order hold
        self._slope = 0.0 if c.law is CoordinationLaw.ZOH else c.v_L
        self._event = c.law is CoordinationLaw.EVENT
        self._checked_m = -1  # event law: last grid index checked
        self._own_hat = (0.0, c.t0)  # event law: (chi_i(t_last), t_last), the receivers' model
        self._q_sample = 0  # index of the next periodic sample
        phi0 = c.formation.at(c.t0)[0]
        plant = c.plant
        if plant is None:
            xi0 = c.xi0
            self._x: tuple[float, ...] = (xi0 - phi0,)
        else:
            g0 = (
                plant.gamma0
                if plant.gamma0 is not None
                else closest_gamma(plant.path, (plant.eta0[0], plant.eta0[1]))
            )
            xi0 = plant.reparam.xi_of_gamma(g0)
            self._x = (*plant.eta0, *plant.nu0, xi0 - phi0)
        chi0 = self._x[-1]
        # Predictors before any delivery: the agent's own chi (no coordination force
        # from a neighbour never heard from); the first reset at t0 overwrites them.
        self._hat: dict[int, tuple[float, float]] = {j: (chi0, c.t0) for j in c.neighbors}
        self._hat_sum0 = 0.0
        self._recompute_hat_sum()
        # the fused RK4 step of the paper's vessel (bit-identical to _rk4 over _deriv)
        self._step = None if plant is None else paper_vessel_step(plant, c.v_L, c.formation)
        #: events refused because their instant was already past (causality)
        self.causality_rejects = 0
        #: deliveries ignored because the sender is not (or no longer) a neighbour
        self.non_neighbour_deliveries = 0
        #: deliveries ignored as duplicates or overtaken by newer ones
        self.stale_deliveries = 0
        #: deliveries applied more than LATE_FRACTION h after their delivery instant (a
        #: realtime vehicle that was frozen or could not keep up; network latency of a
        #: few ms is not late)
        self.late_deliveries = 0
        self._last_seq: dict[int, int] = {}
        self._pos_at_send: tuple[float, float] | None = None

    # ------------------------------------------------------------------ pickling
    def __getstate__(self) -> dict[str, object]:
        """The agent's state without its fused step (a closure, rebuilt from the config
        on unpickling): vehicle processes checkpoint their AgentCore with pickle."""
        state = self.__dict__.copy()
        del state["_step"]
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        plant = self.config.plant
        self._step = (None if plant is None
                      else paper_vessel_step(plant, self.config.v_L, self.config.formation))

    # ------------------------------------------------------------------ queries
    @property
    def t(self) -> float:
        """Time up to which the agent has integrated, s."""
        return self._t

    @property
    def vehicle_id(self) -> int:
        return self.config.vehicle_id

    @property
    def chi(self) -> float:
        return self._x[-1]

    @property
    def neighbors(self) -> tuple[int, ...]:
        return self._neighbors

    @property
    def topology_version(self) -> int:
        """The topology version applied last (1 until a switch)."""
        return self._topology_version

    @property
    def last_telemetry_seq(self) -> int:
        """Sequence number of the last telemetry sample produced (0: none yet)."""
        return self._tm_seq

    @property
    def last_transmission_seq(self) -> int:
        """Sequence number of the last transmission (-1: none yet)."""
        return self._tx_seq - 1

    def send_instant(self, k: int) -> float:
        """The k-th transmission instant at or after t0, s (see AgentConfig.clock_instant)."""
        return self.config.clock_instant(k + self._k_first)

    def next_send_time(self) -> float:
        """The next transmission instant not yet reached (or reached but not yet sent);
        for the event law the next grid instant not yet checked (a possible one)."""
        if self._event:
            return self.config.t0 + (self._checked_m + 1) * self.config.dt
        return self._tx_next

    def position(self) -> tuple[float, float] | None:
        """Current position (x, y), m, inertial frame; None for a virtual vehicle."""
        if self.config.plant is None:
            return None
        return (self._x[0], self._x[1])

    def position_at_last_send(self) -> tuple[float, float] | None:
        """Position (m) at the instant of the last transmission (None if virtual)."""
        return self._pos_at_send

    def next_output_time(self) -> float:
        """Next instant at which this agent publishes (a transmission or a telemetry
        sample), s."""
        c = self.config
        return min(self.next_send_time(), c.t0 + self._q_sample * c.telemetry_period)

    def next_wake_time(self) -> float:
        """Next instant at which this agent produces output or applies an event, s.

        (Grid points excluded: a realtime driver need not wake for them.)
        """
        nxt = self.next_output_time()
        if self._queue:
            nxt = min(nxt, self._queue[0].t)
        return nxt

    def chi_hat(self, t: float) -> dict[int, float]:
        """Predictor values chi_hat_j(t) for the current neighbours (m of xi): c_j + v_L
        (t - t_c) (7), or c_j held (zoh)."""
        v = self._slope
        return {j: cj + v * (t - tj) for j, (cj, tj) in self._hat.items()}

    # ------------------------------------------------------------------ events
    def queue(self, event: Delivery | TopologySwitch, at: float | None = None) -> None:
        """Schedule a predictor reset or topology switch at its instant.

        ``at`` (s) overrides the instant of application; a realtime driver passes its
        current time for a delivery that arrived after its delivery time.  Such a late
        reset is extrapolated with the predictor model (7) from ``t_deliver`` to the
        instant of application, so it equals the on-time reset followed by the model.
        """
        te = self._instant(event, at)
        if not math.isfinite(te) or te < self._t - TIME_TOL:
            self.causality_rejects += 1
            raise CausalityError(
                f"agent {self.vehicle_id}: event at t={te} is before the agent's time {self._t}"
            )
        if isinstance(event, Delivery) and te > event.t_deliver + LATE_FRACTION * self.config.h:
            self.late_deliveries += 1
        self._push(event, te)

    def queue_all(self, events: Sequence[Delivery | TopologySwitch]) -> None:
        """Queue every event of a grant, or none: when one event is in the past nothing is
        queued and CausalityError names it (the grant is refused as a whole)."""
        instants = [self._instant(ev, None) for ev in events]
        for ev, te in zip(events, instants, strict=True):
            if not math.isfinite(te) or te < self._t - TIME_TOL:
                self.causality_rejects += 1
                raise CausalityError(
                    f"agent {self.vehicle_id}: {type(ev).__name__} at t={te} is before the "
                    f"agent's time {self._t}; the grant was not applied"
                )
        for ev, te in zip(events, instants, strict=True):
            self._push(ev, te)

    @staticmethod
    def _instant(event: Delivery | TopologySwitch, at: float | None) -> float:
        if at is not None:
            return at
        return event.t_deliver if isinstance(event, Delivery) else event.t_effective

    def _push(self, event: Delivery | TopologySwitch, te: float) -> None:
        self._order += 1
        rank = 1 if isinstance(event, Delivery) else 0
        heapq.heappush(self._queue, _Queued(te, rank, self._order, event))

    def _apply_due_events(self) -> None:
        """Apply queued events stamped at the current instant (leaving it)."""
        q = self._queue
        changed = False
        while q and q[0].t <= self._t + TIME_TOL:
            ev = heapq.heappop(q).event
            if isinstance(ev, Delivery):
                if ev.src not in self._hat:
                    # not (or no longer) a neighbour: the network should not have sent it
                    self.non_neighbour_deliveries += 1
                    continue
                if ev.seq <= self._last_seq.get(ev.src, -1):
                    # a duplicate, or overtaken by a newer transmission (reordering):
                    # applying it would move the predictor back in time
                    self.stale_deliveries += 1
                    continue
                self._last_seq[ev.src] = ev.seq
                # reset at t_deliver: (8), or (7) over the modelled delay with compensation
                value = ev.chi
                if self.config.compensation is Compensation.DELAY:
                    value = ev.chi + self.config.v_L * (ev.t_deliver - ev.t_send)
                # applied late (realtime transport): extrapolate with the model (7)
                self._hat[ev.src] = (value, ev.t_deliver)
            else:
                old = self._hat
                chi_now = self._x[-1]
                self._hat = {j: old.get(j, (chi_now, self._t)) for j in ev.neighbors}
                self._neighbors = ev.neighbors
                self._kc = ev.kc
                self._topology_version = ev.version
            changed = True
        if changed:
            self._recompute_hat_sum()

    def _recompute_hat_sum(self) -> None:
        v = self._slope
        # sum_j chi_hat_j(t) = hat_sum0 + d v_L t (v_L: the predictor's slope, 0 for zoh)
        self._hat_sum0 = sum(cj - v * tj for cj, tj in self._hat.values())

    # ------------------------------------------------------------------ dynamics
    def _coordination(self, t: float, chi: float) -> tuple[float, float, float, float]:
        """(chi_dot, phi, phi_dot, phi_ddot) at t for information state chi."""
        c = self.config
        d = len(self._hat)
        phi, phid, phidd = c.formation.at(t)
        hat_sum = self._hat_sum0 + d * self._slope * t
        chi_dot = c.v_L - self._kc * (d * chi - hat_sum)
        return chi_dot, phi, phid, phidd

    def _deriv(self, t: float, x: tuple[float, ...]) -> tuple[float, ...]:
        chi = x[-1]
        chi_dot, phi, phid, phidd = self._coordination(t, chi)
        plant = self.config.plant
        if plant is None:
            return (chi_dot,)
        v_L = self.config.v_L
        xi = chi + phi
        rep = plant.reparam
        gamma, R = rep.gamma_R_of_xi(xi)
        v_d = R * (v_L + phid)
        v_d_dot = R * phidd
        eta = (x[0], x[1], x[2])
        nu = (x[3], x[4], x[5])
        sample = plant.path.eval(gamma)
        g = plant.gains
        tau, _, _ = pf_control(plant.model, g.K1, g.K2, eta, nu, sample, v_d, v_d_dot)
        (e0, e1, e2), (n0, n1, n2) = plant_derivative(plant.model, eta, nu, tau)
        return (e0, e1, e2, n0, n1, n2, chi_dot)

    def _rk4(self, t: float, x: tuple[float, ...], h: float) -> tuple[float, ...]:
        """One classical RK4 step of size h (s) from (t, x)."""
        f = self._deriv
        h2 = 0.5 * h
        h6 = h / 6.0
        if len(x) == 7:  # plant + chi, unrolled (hot path)
            x0, x1, x2, x3, x4, x5, x6 = x
            a0, a1, a2, a3, a4, a5, a6 = f(t, x)
            b0, b1, b2, b3, b4, b5, b6 = f(t + h2, (
                x0 + h2 * a0, x1 + h2 * a1, x2 + h2 * a2, x3 + h2 * a3, x4 + h2 * a4,
                x5 + h2 * a5, x6 + h2 * a6))
            c0, c1, c2, c3, c4, c5, c6 = f(t + h2, (
                x0 + h2 * b0, x1 + h2 * b1, x2 + h2 * b2, x3 + h2 * b3, x4 + h2 * b4,
                x5 + h2 * b5, x6 + h2 * b6))
            d0, d1, d2, d3, d4, d5, d6 = f(t + h, (
                x0 + h * c0, x1 + h * c1, x2 + h * c2, x3 + h * c3, x4 + h * c4,
                x5 + h * c5, x6 + h * c6))
            return (
                x0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0),
                x1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
                x2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
                x3 + h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3),
                x4 + h6 * (a4 + 2.0 * b4 + 2.0 * c4 + d4),
                x5 + h6 * (a5 + 2.0 * b5 + 2.0 * c5 + d5),
                x6 + h6 * (a6 + 2.0 * b6 + 2.0 * c6 + d6),
            )
        k1 = f(t, x)
        k2 = f(t + h2, tuple(a + h2 * b for a, b in zip(x, k1, strict=True)))
        k3 = f(t + h2, tuple(a + h2 * b for a, b in zip(x, k2, strict=True)))
        k4 = f(t + h, tuple(a + h * b for a, b in zip(x, k3, strict=True)))
        return tuple(
            a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)
        )

    # ------------------------------------------------------------------ outputs
    def telemetry(self, update: bool) -> Telemetry:
        """A telemetry sample of the current state (left limit at the current instant).

        Recomputes the terms of :meth:`_deriv` (kept inline there: it is the hot path).
        """
        t = self._t
        x = self._x
        chi = x[-1]
        chi_dot, phi, phid, phidd = self._coordination(t, chi)
        xi = chi + phi
        hats = tuple(sorted(self.chi_hat(t).items()))
        self._tm_seq += 1
        plant = self.config.plant
        if plant is None:
            return Telemetry(
                vehicle_id=self.vehicle_id,
                seq=self._tm_seq,
                t=t,
                update=update,
                xi=xi,
                chi=chi,
                phi=phi,
                phi_dot=phid,
                chi_hat=hats,
                topology_version=self._topology_version,
                late=self.late_deliveries,
            )
        rep = plant.reparam
        gamma, R = rep.gamma_R_of_xi(xi)
        v_d = R * (self.config.v_L + phid)
        gamma_dot = R * (chi_dot + phid)
        eta = (x[0], x[1], x[2])
        nu = (x[3], x[4], x[5])
        sample = plant.path.eval(gamma)
        g = plant.gains
        tau, z1, z2 = pf_control(plant.model, g.K1, g.K2, eta, nu, sample, v_d, R * phidd)
        pf_error = math.hypot(x[0] - sample[0], x[1] - sample[1])
        return Telemetry(
            vehicle_id=self.vehicle_id,
            seq=self._tm_seq,
            t=t,
            update=update,
            xi=xi,
            chi=chi,
            phi=phi,
            phi_dot=phid,
            chi_hat=hats,
            topology_version=self._topology_version,
            eta=eta,
            nu=nu,
            tau=tau,
            gamma=gamma,
            pf_error=pf_error,
            zeta=gamma_dot - v_d,
            v_d=v_d,
            z1=z1,
            z2=z2,
            V=lyapunov(plant.model, z1, z2),
            late=self.late_deliveries,
        )

    def _arrive(self, out: list[Output]) -> None:
        """Outputs due on arriving at the current instant."""
        c = self.config
        t = self._t
        # a finite sum has finite terms (inf and nan propagate); else check each term
        if not math.isfinite(sum(self._x)) and not all(math.isfinite(v) for v in self._x):
            # checked where the state leaves the agent: a non-finite value persists, so
            # it cannot reach a sample or a transmission unseen
            raise DivergenceError(
                f"vehicle {self.vehicle_id}: the state diverged to a non-finite value by "
                f"t = {t:g} s (integration step {c.dt:g} s too large for the gains, or an "
                "unstable configuration)"
            )
        is_send = self._event_due(t) if self._event else (
            abs(t - self._tx_next) <= TIME_TOL)
        while c.t0 + self._q_sample * c.telemetry_period < t - TIME_TOL:
            self._q_sample += 1
        is_sample = abs(t - (c.t0 + self._q_sample * c.telemetry_period)) <= TIME_TOL
        if is_sample or is_send:
            out.append(self.telemetry(update=is_send))
        if is_sample:
            self._q_sample += 1
        if is_send:
            self._pos_at_send = self.position()
            out.append(Transmission(src=self.vehicle_id, seq=self._tx_seq, t=t, chi=self._x[-1]))
            self._tx_seq += 1
            self._k_send += 1
            self._tx_next = self.send_instant(self._k_send)
            self._own_hat = (self._x[-1], t)

    def _event_due(self, t: float) -> bool:
        """Event law, on arriving at t: whether t is a grid instant not yet checked where
        the trigger fires (always at t0)."""
        c = self.config
        if self._m <= self._checked_m or abs(t - (c.t0 + self._m * c.dt)) > TIME_TOL:
            return False
        self._checked_m = self._m
        if self._tx_seq == 0:
            return True
        c_last, t_last = self._own_hat
        if t - t_last < c.event.min_interval - TIME_TOL:
            return False
        gap = abs(self._x[-1] - (c_last + c.v_L * (t - t_last)))
        return gap >= c.event.threshold(t, c.t0)

    # ------------------------------------------------------------------ stepping
    def _next_event_time(self) -> float:
        c = self.config
        nxt = min(
            c.t0 + (self._m + 1) * c.dt,
            c.t0 + (self._checked_m + 1) * c.dt if self._event else self._tx_next,
            c.t0 + self._q_sample * c.telemetry_period,
        )
        if self._queue:
            nxt = min(nxt, self._queue[0].t)
        return nxt

    def _grid_run(self, t_grant: float) -> None:
        """Integrate over the grid points t0 + m dt that lie more than TIME_TOL before
        the agent's next own event (send, sample, queued event) and not after ``t_grant``
        (s): what :meth:`advance`'s loop does at such a point (no event is due, the
        arrival has nothing to output) without its checks, so bit-identical to it."""
        c = self.config
        step = self._step
        assert step is not None
        q = self._queue
        limit = min(self._tx_next, c.t0 + self._q_sample * c.telemetry_period,
                    q[0].t if q else math.inf) - TIME_TOL
        end = t_grant + TIME_TOL
        t0, dt = c.t0, c.dt
        m, t, x = self._m, self._t, self._x
        d = len(self._hat)
        hs0, ds, kc = self._hat_sum0, d * self._slope, self._kc
        isfinite = math.isfinite
        while True:
            grid = t0 + (m + 1) * dt
            if not (grid < limit and grid <= end):
                break
            m += 1
            if grid - t > TIME_TOL:
                x = step(t, x, grid - t, hs0, ds, d, kc)
            t = grid
            if not isfinite(sum(x)):
                break
        self._m, self._t, self._x = m, t, x
        if not isfinite(sum(x)):
            nothing: list[Output] = []
            self._arrive(nothing)  # raises DivergenceError at t if a term is not finite
            assert not nothing  # no own event at t (t < limit)

    def advance(self, t_grant: float) -> list[Output]:
        """Integrate up to the grant ``t_grant`` (s) and return the outputs on the way.

        The agent stops at its last own event instant <= t_grant (grid points are own
        events), so the slicing of time by grants never changes the trajectory.
        """
        out: list[Output] = []
        if not self._started:
            self._started = True
            self._arrive(out)
        c = self.config
        # the fused vessel step on a periodic law: between two own events (sends, samples,
        # queued events, the grant) the loop below would only integrate from grid point
        # to grid point; this does exactly that, without the loop's checks
        fast = self._step is not None and not self._event
        while True:
            if fast:
                self._grid_run(t_grant)
            nxt = self._next_event_time()
            if nxt > t_grant + TIME_TOL:
                break
            q = self._queue
            if q and q[0].t <= self._t + TIME_TOL:  # else _apply_due_events has nothing to do
                self._apply_due_events()
                nxt = self._next_event_time()
                if nxt > t_grant + TIME_TOL:
                    break
            grid = c.t0 + (self._m + 1) * c.dt
            if abs(nxt - grid) <= TIME_TOL:
                nxt = grid
                self._m += 1
            if nxt - self._t > TIME_TOL:
                step = self._step
                if step is None:
                    self._x = self._rk4(self._t, self._x, nxt - self._t)
                else:
                    d = len(self._hat)
                    self._x = step(self._t, self._x, nxt - self._t, self._hat_sum0,
                                   d * self._slope, d, self._kc)
            self._t = nxt
            self._arrive(out)
        return out



# =========================================================================== hot path
#: One RK4 step of a vessel agent: ``step(t, x, h, hs0, ds, d, kc) -> x_next`` with x the
#: state (eta, nu, chi), h the step (s) and the coordination terms held over the step
#: (``hat_sum0``, ``d v_L``, ``d`` and ``k_c``, see :meth:`AgentCore._coordination`).
VesselStep = Callable[[float, tuple[float, ...], float, float, float, int, float],
                      tuple[float, ...]]


def paper_vessel_step(plant: PlantConfig, v_L: float,
                      formation: FormationComponent) -> VesselStep | None:
    """The fused RK4 step of a vessel whose model is the paper's (:meth:`VesselModel.paper`),
    or None for another model.

    It performs exactly the floating-point operations of :meth:`AgentCore._rk4` over
    :meth:`AgentCore._deriv` (coordination law, :func:`cpf.pathfollow.pf_control`,
    :func:`cpf.vehicle.plant_derivative` and the paper's ``f``), in the same order, so
    its result is bit-identical; what it saves is the calls, tuples and attribute
    look-ups between them (``f(nu, eta)`` and ``cos``/``sin(psi)`` are computed once per
    derivative instead of twice: same arguments, same values).
    """
    f = plant.model.f
    if not (isinstance(f, partial) and f.func is _f_paper_coeffs and not f.keywords
            and len(f.args) == 1):
        return None
    X_u, X_uu, Y_v, Y_vv, N_r, N_rr, m_u, m_v = f.args[0]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = plant.model.M_flat
    a, b, cc, dd, e, ff, g, hh, ii = plant.model.M_inv_flat
    k1x, k1y, k1p = plant.gains.K1
    k2x, k2y, k2p = plant.gains.K2
    xb, anchors = plant.reparam.anchor_table()
    interior, lines = plant.path.line_table()
    path_eval = plant.path.eval
    form_at = formation.at
    const_phi = not formation.starts  # then at(t) = (initial, 0.0, 0.0) for every t
    phi0 = formation.initial
    cos = math.cos
    sin = math.sin
    remainder = math.remainder
    two_pi = 2.0 * math.pi  # as cpf.pathfollow._TWO_PI
    pi = math.pi

    def deriv(t: float, x: float, y: float, psi: float, u: float, v: float, r: float,
              chi: float, hs0: float, ds: float, d: int, kc: float
              ) -> tuple[float, float, float, float, float, float, float]:
        if const_phi:
            phi, phid, phidd = phi0, 0.0, 0.0
        else:
            phi, phid, phidd = form_at(t)
        chi_dot = v_L - kc * (d * chi - (hs0 + ds * t))
        xi = chi + phi
        ga, xa, R = anchors[bisect_right(xb, xi)]  # Reparam.gamma_R_of_xi
        gamma = ga + R * (xi - xa)
        v_d = R * (v_L + phid)
        v_d_dot = R * phidd
        line = lines[bisect_right(interior, gamma)]  # CompositePath.eval
        if line is None:
            xd, yd, psid, xp, yp, psip, xpp, ypp, psipp = path_eval(gamma)
        else:
            g0, lx0, ly0, psid, xp, yp = line
            dl = gamma - g0
            xd = lx0 + xp * dl
            yd = ly0 + yp * dl
            psip = xpp = ypp = psipp = 0.0
        c = cos(psi)
        s = sin(psi)
        ex = x - xd
        ey = y - yd
        ep = remainder(psi - psid, two_pi)
        if ep <= -pi:
            ep += two_pi
        z1x = c * ex + s * ey
        z1y = c * ey - s * ex
        t0 = c * xp + s * yp
        t1 = c * yp - s * xp
        tt0 = c * xpp + s * ypp
        tt1 = c * ypp - s * xpp
        z2x = u - (t0 * v_d - k1x * z1x)
        z2y = v - (t1 * v_d - k1y * z1y)
        z2p = r - (psip * v_d - k1p * ep)
        rv = r * v_d
        w0 = -k1x * (u + r * z1y) + rv * t1 + t0 * v_d_dot + (k1x * t0 + tt0 * v_d) * v_d
        w1 = -k1y * (v - r * z1x) - rv * t0 + t1 * v_d_dot + (k1y * t1 + tt1 * v_d) * v_d
        w2 = -k1p * r + psip * v_d_dot + (k1p * psip + psipp * v_d) * v_d
        f0 = (X_u + X_uu * abs(u)) * u - m_v * r * v
        f1 = (Y_v + Y_vv * abs(v)) * v + m_u * r * u
        f2 = (N_r + N_rr * abs(r)) * r
        g0 = f0 + (-z1x - k2x * z2x - f0 + (m00 * w0 + m01 * w1 + m02 * w2))
        g1 = f1 + (-z1y - k2y * z2y - f1 + (m10 * w0 + m11 * w1 + m12 * w2))
        g2 = f2 + (-ep - k2p * z2p - f2 + (m20 * w0 + m21 * w1 + m22 * w2))
        return (c * u - s * v, s * u + c * v, r,
                a * g0 + b * g1 + cc * g2, dd * g0 + e * g1 + ff * g2,
                g * g0 + hh * g1 + ii * g2, chi_dot)

    def step(t: float, xs: tuple[float, ...], h: float, hs0: float, ds: float, d: int,
             kc: float) -> tuple[float, ...]:
        h2 = 0.5 * h
        h6 = h / 6.0
        x0, x1, x2, x3, x4, x5, x6 = xs
        a0, a1, a2, a3, a4, a5, a6 = deriv(t, x0, x1, x2, x3, x4, x5, x6, hs0, ds, d, kc)
        th = t + h2
        b0, b1, b2, b3, b4, b5, b6 = deriv(
            th, x0 + h2 * a0, x1 + h2 * a1, x2 + h2 * a2, x3 + h2 * a3, x4 + h2 * a4,
            x5 + h2 * a5, x6 + h2 * a6, hs0, ds, d, kc)
        c0, c1, c2, c3, c4, c5, c6 = deriv(
            th, x0 + h2 * b0, x1 + h2 * b1, x2 + h2 * b2, x3 + h2 * b3, x4 + h2 * b4,
            x5 + h2 * b5, x6 + h2 * b6, hs0, ds, d, kc)
        d0, d1, d2, d3, d4, d5, d6 = deriv(
            t + h, x0 + h * c0, x1 + h * c1, x2 + h * c2, x3 + h * c3, x4 + h * c4,
            x5 + h * c5, x6 + h * c6, hs0, ds, d, kc)
        return (
            x0 + h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0),
            x1 + h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
            x2 + h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
            x3 + h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3),
            x4 + h6 * (a4 + 2.0 * b4 + 2.0 * c4 + d4),
            x5 + h6 * (a5 + 2.0 * b5 + 2.0 * c5 + d5),
            x6 + h6 * (a6 + 2.0 * b6 + 2.0 * c6 + d6),
        )

    return step
