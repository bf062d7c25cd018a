"""From a validated scenario to the objects that run it (pure, shared by simulator and fleet).

``build_fleet(scenario)`` designs the gains (SOCP (15) or as given), builds the
initial topology announcement and one :class:`cpf.agent.AgentConfig` per vehicle.
The simulator, the network shim and every agent process call it on the same
scenario, so they agree on everything without exchanging it.

A topology change requested while a fleet runs goes through the same code as a
topology in the scenario file: :func:`graph_for_request` validates it with
:class:`cpf.graphs.GraphSpec` (the rules of ``[topology]``: known ids, virtual
vehicles do not receive, a globally reachable vertex) and :func:`graph_announcement`
designs its gains by the scenario's rule, as for the scenario's ``[[events]]``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from cpf.agent import AgentConfig, AgentCore, CoordinationLaw, PlantConfig, next_update_instant
from cpf.errors import CoordinationParameterError, ScenarioError
from cpf.formation import FormationSchedule, Transition
from cpf.graphs import EXPLICIT, Digraph, TopologyError, topology_graph
from cpf.messages import TopologyAnnouncement
from cpf.netspec import tdma_offsets
from cpf.pathfollow import PFGains
from cpf.paths import Arc, CompositePath, Line, Reparam
from cpf.scenario import ArcSpec, GainMode, LineSpec, PathSpec, Scenario, TopologySpec
from cpf.sim import LinkModel, NetworkCore
from cpf.tomlcheck import found
from cpf.vehicle import preset


@dataclass(frozen=True)
class Gains:
    """The coordination gains of a run.

    Attributes:
        mode: how they were obtained (auto = SOCP (15)).
        kc: the restricted scalar k_c (None for explicit per-vehicle gains).
        Kc: per-vehicle k_ci in id order, 1/s.
        rho: spectral radius of E11 with these gains (predicted contraction per period).
        design: the full JSON of the SOCP design when mode is auto.
    """

    mode: GainMode
    kc: float | None
    Kc: tuple[float, ...]
    rho: float
    design: dict[str, Any]

    def to_json(self) -> dict[str, Any]:
        return {"mode": self.mode.value, "kc": self.kc, "Kc": list(self.Kc), "rho": self.rho,
                "design": self.design}

    @classmethod
    def from_json(cls, obj: dict[str, Any]) -> Gains:
        """Inverse of :meth:`to_json` (for gains computed once per run and shared)."""
        kc = obj.get("kc")
        return cls(mode=GainMode(obj["mode"]), kc=None if kc is None else float(kc),
                   Kc=tuple(float(k) for k in obj["Kc"]), rho=float(obj["rho"]),
                   design=dict(obj.get("design", {})))


#: Realtime direct edges: the most chi per wall second a receiver takes from Zenoh itself
#: (above it, all its deliveries go through the shim, batched): measured, ten vehicles on
#: a complete graph at speed 60 (540 a second each) kept up worse direct than via the
#: shim on two cores; at speed 1 (9 a second) direct halved the receivers' latency.
DIRECT_MAX_RATE_HZ = 100.0


@dataclass(frozen=True)
class Fleet:
    """Everything needed to run a scenario.

    Attributes:
        topology: the initial topology (version 1, effective at t0).
        scheduled: the scenario's topology events as announcements (versions 2, 3, ...),
            each effective from the first update instant at or after the event's t.
    """

    scenario: Scenario
    graph: Digraph
    gains: Gains
    topology: TopologyAnnouncement
    configs: dict[int, AgentConfig]
    formation: FormationSchedule
    scheduled: tuple[TopologyAnnouncement, ...] = ()

    def make_agents(self) -> dict[int, AgentCore]:
        return {vid: AgentCore(cfg) for vid, cfg in self.configs.items()}

    def design_json(self) -> dict[str, Any]:
        """The run's design (gains and scheduled topology versions) as JSON."""
        from cpf.messages import topology_obj

        return {"gains": self.gains.to_json(),
                "scheduled": [topology_obj(a) for a in self.scheduled]}

    def link_model(self) -> LinkModel:
        """The scenario's network (the paper's ideal one when there is no [network])."""
        from cpf.links import build_link_model

        scn = self.scenario
        return build_link_model(scn.network, scn.seed, v_L=scn.coordination.v_L)

    def make_core(self, link: LinkModel | None = None, t_end: float | None = None) -> NetworkCore:
        """The network's logic for this fleet, with the scheduled topology changes.

        ``link`` defaults to the scenario's network (:meth:`link_model`).
        """
        core = NetworkCore(
            ids=self.graph.ids,
            t0=self.scenario.time.t0,
            t_end=self.t_end if t_end is None else t_end,
            h=self.scenario.time.h,
            topology=self.topology,
            link=self.link_model() if link is None else link,
            first_sends={i: c.clock_instant(c.first_send_index())
                         for i, c in self.configs.items()},
        )
        for ann in self.scheduled:
            core.schedule(ann)
        return core

    @property
    def t_end(self) -> float:
        return self.scenario.time.t0 + self.scenario.time.duration

    def direct_sources(self, speed: float) -> dict[int, tuple[int, ...]]:
        """Realtime direct edges at ``speed`` (simulated s per wall s): for each receiver
        i, the senders j whose chi_j Zenoh may carry to i itself (docs/protocol.md,
        "Direct edges"): j -> i is an edge of the initial topology or of a scheduled
        version, and its link always delivers at once and unchanged
        (:meth:`cpf.links.NetworkModel.always_delivers`).  A receiver that would take
        more than DIRECT_MAX_RATE_HZ chi per wall second that way gets none: each costs
        it a decode and the shim's checks, against one batch per instant from the shim.
        The fleet's ACL lets i subscribe to these chi keys and no others."""
        from cpf.links import build_link_model

        scn = self.scenario
        always = build_link_model(scn.network, scn.seed, v_L=scn.coordination.v_L).always_delivers
        out: dict[int, set[int]] = {i: set() for i in self.graph.ids}
        for ann in (self.topology, *self.scheduled):
            for j, i in ann.edges:
                # an event-law sender has no schedule to bound its rate by (and runs in
                # lockstep only)
                if (i in out and j != i and always(j, i)
                        and self.configs[j].law is not CoordinationLaw.EVENT):
                    out[i].add(j)
        rate = speed / self.scenario.time.h  # chi per wall second per sender
        return {i: tuple(sorted(js)) if len(js) * rate <= DIRECT_MAX_RATE_HZ else ()
                for i, js in out.items()}


def scenario_graph(scn: Scenario, topology: TopologySpec | None = None) -> Digraph:
    """The digraph of the scenario's topology (or of ``topology``, e.g. an event's)."""
    top = scn.topology if topology is None else topology
    return top.graph()


def graph_for_request(fleet: Fleet, req: Mapping[str, object]) -> Digraph:
    """The validated graph of a live topology request, by the rules of a scenario's topology.

    ``req`` is ``{"edges": "2->1,3->2"}`` or ``{"family": NAME, "leader": ID, "p": P,
    "seed": S}`` (``family`` as in a scenario, aliases accepted; ``leader`` for star only,
    ``p`` required and ``seed`` optional for random only, default the scenario's seed;
    ``{"family": "edges", "edges": ...}`` is accepted too; a key whose value is None counts
    as absent). The rules are exactly those of ``[topology]`` (the same code:
    :meth:`cpf.graphs.GraphSpec.parse` and :meth:`~cpf.graphs.GraphSpec.build`): unknown
    keys and keys of another family are refused, every id must be a vehicle of the fleet,
    virtual vehicles cannot receive, and the graph must have a globally reachable vertex.
    A random family on a fleet with a virtual leader draws the same graph as in a scenario.

    Raises:
        TopologyError: a :class:`cpf.errors.GraphError` whose one-line message starts with
            the request key at fault (``"edges: unknown vehicle id 9 in edge 9->2; ..."``);
            :class:`cpf.graphs.TopologyUnreachable` (also a
            :class:`cpf.errors.NoGloballyReachableVertex`) when no vertex is globally
            reachable.
    """
    if not isinstance(req, Mapping):
        raise TopologyError("", f"expected a request object with 'edges' or 'family', found "
                            f"{found(req)}")
    spec = {k: v for k, v in req.items() if v is not None}
    if "family" not in spec:
        if "edges" not in spec:
            raise TopologyError(
                "family", "give 'edges' (\"j->i,...\") or 'family' (ring, biring, chain, star, "
                "complete, random)"
            )
        spec["family"] = EXPLICIT
    scn = fleet.scenario
    virtual = tuple(v.id for v in scn.vehicles if v.is_virtual)
    return topology_graph(spec, fleet.graph.ids, no_input=virtual, default_seed=scn.seed)


def graph_announcement(
    scn: Scenario, graph: Digraph, version: int, t_effective: float
) -> TopologyAnnouncement:
    """The announcement of a topology change to ``graph``, gains by the scenario's rule.

    The gains are designed as for the scenario's own topology (:func:`compute_gains`: SOCP
    (15), restricted or explicit, with ``k_max``) and must pass the RK4 step check
    (:func:`check_integration_step`); used for the scenario's ``[[events]]`` and for live
    requests (after :func:`graph_for_request`).

    Raises:
        ScenarioError: the gains do not converge (explicit ``Kc``) or are too fast for
            ``time.dt``.
        GainDesignError: the SOCP solvers failed.
    """
    gains = compute_gains(scn, graph)
    check_integration_step(scn, graph, gains.Kc)
    return announcement(scn, graph, gains, version, t_effective)


def announcement(
    scn: Scenario, graph: Digraph, gains: Gains, version: int, t_effective: float
) -> TopologyAnnouncement:
    """The announcement of ``graph`` with ``gains`` holding from ``t_effective`` (s)."""
    return TopologyAnnouncement(
        version=version,
        t_effective=t_effective,
        ids=graph.ids,
        edges=tuple(sorted(graph.edges)),
        h=scn.time.h,
        kc=gains.kc,
        Kc=gains.Kc,
        rho=gains.rho,
        gains_mode=gains.mode.value,
    )


def compute_gains(scn: Scenario, graph: Digraph) -> Gains:
    """Gains as the scenario asks: SOCP (auto), restricted k_c h^-1 D^+, or explicit.

    cvxpy and scipy are imported here, not at module level: agent processes receive
    the gains computed once per run and start without them.
    """
    from cpf.gains import DEFAULT_K_MAX, design_gains, restricted_gains
    from cpf.theory import coordination_rho

    h = scn.time.h
    coord = scn.coordination
    if coord.gains is GainMode.AUTO:
        k_max = coord.k_max if coord.k_max is not None else DEFAULT_K_MAX
        d = design_gains(graph, h, k_max)
        return Gains(GainMode.AUTO, d.kc, tuple(d.Kc), d.rho, d.to_json_dict())
    if coord.gains is GainMode.RESTRICTED:
        if coord.kc is None:
            raise ScenarioError("coordination.kc", "required when gains = 'restricted'")
        Kc = restricted_gains(graph, coord.kc, h)
        return Gains(GainMode.RESTRICTED, coord.kc, Kc, coordination_rho(graph, Kc, h), {})
    if coord.Kc is None:
        raise ScenarioError("coordination.Kc", "required when gains = 'explicit'")
    Kc = tuple(coord.Kc)
    try:
        rho = coordination_rho(graph, Kc, h)
    except CoordinationParameterError as exc:  # a zero gain on a vehicle with neighbours
        raise ScenarioError("coordination.Kc", exc.message) from None
    if not rho < 1.0 - 1e-12:
        raise ScenarioError(
            "coordination.Kc", f"rho(E11) = {rho:.6g} >= 1: the coordination does not converge "
            "(a zero gain on a vehicle with neighbours, or gains so large that "
            "exp(-k_ci d_i h) vanishes, leave eigenvalues on the unit circle)"
        )
    return Gains(GainMode.EXPLICIT, None, Kc, rho, {})


#: RK4 is stable on the real axis for |lambda dt| < 2.785; keep a margin.
RK4_STABLE = 2.5


def check_integration_step(scn: Scenario, graph: Digraph, Kc: tuple[float, ...]) -> None:
    """Refuse gains whose coordination mode -k_ci d_i is too fast for the RK4 step dt."""
    dt = scn.time.dt
    for k, vid in enumerate(graph.ids):
        lam = Kc[k] * len(graph.neighbors(vid))
        if lam * dt > RK4_STABLE:
            raise ScenarioError(
                "time.dt", f"k_c{vid} d_{vid} dt = {lam * dt:.3g} exceeds {RK4_STABLE} (RK4 "
                f"would be unstable): reduce dt below {RK4_STABLE / lam:.3g} s or the gains"
            )


def build_path(spec: PathSpec) -> tuple[CompositePath, Reparam]:
    """A path and its xi -> gamma reparameterisation from its scenario spec."""
    segs: list[Line | Arc] = []
    for s in spec.segments:
        if isinstance(s, LineSpec):
            segs.append(Line(start=s.start, heading=s.heading, length=s.length))
        elif isinstance(s, ArcSpec):
            segs.append(
                Arc(center=s.center, radius=s.radius, start_angle=s.start_angle, sweep=s.sweep)
            )
    path = CompositePath(tuple(segs), gamma_start=spec.gamma_start)
    rep = Reparam.from_path(
        path, [s.R for s in spec.segments], gamma_ref=spec.gamma_ref, xi_ref=spec.xi_ref
    )
    return path, rep


def build_formation(scn: Scenario) -> FormationSchedule:
    f = scn.formation
    return FormationSchedule(
        initial=tuple(f.initial),
        transitions=tuple(
            Transition(t_start=c.t, phi=tuple(c.phi), duration=c.duration) for c in f.changes
        ),
    )


def build_fleet(
    scn: Scenario,
    gains: Gains | None = None,
    scheduled: tuple[TopologyAnnouncement, ...] | None = None,
) -> Fleet:
    """Design gains (unless given) and build every agent's configuration for ``scn``.

    ``gains`` and ``scheduled`` (the announcements of the scenario's topology events)
    let processes of one run share the design made once by the shim (see
    :meth:`Fleet.design_json`), so they start without cvxpy.
    """
    graph = scenario_graph(scn)
    graph.require_globally_reachable()
    if gains is None:
        gains = compute_gains(scn, graph)
    elif len(gains.Kc) != graph.n:
        raise ScenarioError("coordination.Kc", f"{len(gains.Kc)} gains for {graph.n} vehicles")
    check_integration_step(scn, graph, gains.Kc)
    formation = build_formation(scn)
    ids = graph.ids
    topology = announcement(scn, graph, gains, 1, scn.time.t0)
    planned: list[TopologyAnnouncement] = []
    for k, ev in enumerate(scn.events if scheduled is None else ()):
        t_eff = next_update_instant(scn.time.t0, scn.time.h, ev.t, strict=False)
        if t_eff <= scn.time.t0 or (planned and t_eff <= planned[-1].t_effective):
            raise ScenarioError(
                f"events[{k}].t", f"takes effect at update instant {t_eff:g} s, which is not "
                "after t0 and after the previous change"
            )
        planned.append(graph_announcement(scn, scenario_graph(scn, ev.topology), k + 2, t_eff))
    if scheduled is not None:
        if len(scheduled) != len(scn.events):
            raise ScenarioError("events", f"{len(scheduled)} shared announcements for "
                                f"{len(scn.events)} events")
        planned = list(scheduled)
    comp = scn.coordination.compensation
    offsets = tdma_offsets(scn.network, ids, scn.time.h)
    configs: dict[int, AgentConfig] = {}
    for k, vid in enumerate(ids):
        v = scn.vehicle(vid)
        plant: PlantConfig | None = None
        if not v.is_virtual:
            assert v.path is not None and v.eta0 is not None
            path, rep = build_path(scn.path(v.path))
            ctl = scn.controller_for(vid)
            plant = PlantConfig(
                model=preset(v.preset),
                gains=PFGains(K1=ctl.K1, K2=ctl.K2),
                path=path,
                reparam=rep,
                eta0=v.eta0,
                nu0=v.nu0 if v.nu0 is not None else (0.0, 0.0, 0.0),
                gamma0=v.gamma0,
            )
        xi0 = v.xi0 if v.xi0 is not None else 0.0
        if not math.isfinite(xi0):
            raise ScenarioError(f"vehicles[{k}].xi0", "not finite")
        configs[vid] = AgentConfig(
            vehicle_id=vid,
            t0=scn.time.t0,
            dt=scn.time.dt,
            h=scn.time.h,
            v_L=scn.coordination.v_L,
            kc=gains.Kc[k],
            neighbors=graph.neighbors(vid),
            formation=formation.component(k),
            telemetry_period=scn.time.telemetry_period,
            plant=plant,
            xi0=xi0,
            compensation=comp,
            tx_offset=offsets.get(vid, 0.0),
            clock_offset=v.clock_offset,
            clock_drift=v.clock_drift,
            law=scn.coordination.law,
            event=scn.coordination.event,
        )
    return Fleet(
        scenario=scn,
        graph=graph,
        gains=gains,
        topology=topology,
        configs=configs,
        formation=formation,
        scheduled=tuple(planned),
    )


def build_fleet_from_design(scn: Scenario, design: dict[str, Any]) -> Fleet:
    """:func:`build_fleet` with the gains and scheduled versions of :meth:`Fleet.design_json`."""
    from cpf.errors import MessageError
    from cpf.messages import topology_from_obj

    try:
        gains = Gains.from_json(design["gains"])
        scheduled = tuple(topology_from_obj(a) for a in design["scheduled"])
    except (KeyError, TypeError, ValueError, MessageError) as exc:
        raise ScenarioError("gains.json", f"malformed shared design: {exc}") from None
    return build_fleet(scn, gains=gains, scheduled=scheduled)
