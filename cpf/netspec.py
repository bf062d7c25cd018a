"""The scenario's ``[network]`` table -> typed frozen specs of the link models, validated.

The link models themselves live in :mod:`cpf.links`; this module only turns the raw
TOML table into data and refuses what cannot be simulated.  Every refusal raises
:class:`cpf.errors.ScenarioError` whose ``field`` is the dotted path of the
offending entry: ``network.delay.jitter``, ``network.edges["2->1"].loss.p``,
``network.tdma.slot``, ``network.windows[0].t_end``,
``network.capacity.chi_range[1]`` (list indices 0-based, in file order).

Rules: unknown keys are refused at every level, and so are keys that do not
apply to the chosen model (``jitter`` with ``model = "uniform"``); a boolean is not
a number; non-finite numbers are refused; probabilities lie in [0, 1]; a TDMA frame
whose slots do not fit in the communication period h is refused.

No ``[network]`` table (or an empty one) is the paper's ideal network: every
transmission is delivered with delay exactly 0 and chi unchanged.

Units: times and delays in s, distances in m, speeds in m/s, bit rates in bit/s,
frame and chi sizes in bits; chi in m of xi.  Edges are written ``"j->i"``: the
link on which vehicle i receives from vehicle j (the convention of
``topology.edges``).

Full example (every table and every key with a default is optional):

    ```toml
    [network]
    seed = 7                  # optional; default: the scenario's seed

    [network.delay]           # default for every edge (netem's delay)
    model = "normal"          # "constant" (mean) | "uniform" (min, max)
                              # | "normal" (mean, jitter) | "pareto" (mean, jitter)
    mean = 0.5                # s
    jitter = 0.1              # s, standard deviation
    correlation = 0.25        # in [0, 1): d_k = (1 - rho) d_new + rho d_{k-1} per edge

    [network.loss]
    model = "gilbert-elliott" # "none" | "bernoulli" (p) | "gilbert-elliott"
    p_gb = 0.05               # P(good -> bad) per transmission (netem gemodel p)
    p_bg = 0.5                # P(bad -> good) (netem r); mean burst length 1 / p_bg
    loss_good = 0.0           # loss probability in the good state (netem 1-k)
    loss_bad = 1.0            # loss probability in the bad state (netem 1-h)

    [network.duplicate]
    p = 0.01                  # a second copy with an independent delay draw

    [network.reorder]
    p = 0.02                  # the message skips the random delay (delay model -> 0)

    [network.capacity]        # the sender's modem (shared by all its out-edges)
    bitrate = 80.0            # bit/s
    frame_bits = 64           # bits per frame: airtime frame_bits / bitrate = 0.8 s
    queue_limit = 4           # frames waiting behind the one on air (default: no limit)
    chi_bits = 16             # chi - v_L t_send quantised to 2^16 levels over chi_range
    chi_range = [-50.0, 50.0] # m of xi (or chi_resolution = 0.01: a step, no clamping)

    [network.tdma]
    slot = 2.0                # s; vehicle order[k] sends at t_k + offset + k slot
    guard = 0.2               # s, silent tail of each slot (frames must fit in slot - guard)
    offset = 0.0              # s, start of slot 0 within the period
    order = [1, 2, 3]         # default: vehicle ids ascending

    [network.acoustic]        # needs the vehicles' positions (virtual vehicles: none)
    model = "range"           # "range" (default, the keys below) | "sonar" (see below)
    c = 1500.0                # m/s in [1000, 2000] (default 1500); delay = distance / c
    max_range = 2000.0        # m; beyond: dropped "out-of-range" (default: no limit)
    base_loss = 0.0           # p_loss(d) = base_loss (default 0)
    loss_at_range = 0.5       #   + (loss_at_range - base_loss) (d / max_range)^loss_exponent
    loss_exponent = 2.0       # (defaults 0 and 2; both need max_range)

    # or, the sonar equation with half-duplex modems and collisions (docs/acoustics.md):
    # [network.acoustic]
    # model = "sonar"
    # c = 1500.0              # m/s
    # frequency_khz = 25.0    # carrier, kHz, in [0.1, 1000] (Thorp's absorption)
    # bandwidth_hz = 5000.0   # B, Hz, in [1, 1e6] and <= 2000 frequency_khz
    # bitrate = 500.0         # R, bit/s, in [1, 1e6] and <= bandwidth_hz
    # frame_bits = 256        # bits per frame (airtime frame_bits / bitrate, s)
    # source_level_db = 170.0 # SL, dB re 1 uPa at 1 m, in [50, 250]
    # spreading = 1.5         # k in [1, 2] (default 1.5)
    # modulation = "bpsk"     # "bpsk" (default) | "bfsk" (non-coherent)
    # noise = "constant"      # "constant" (default: noise_level_db) | "wenz"
    # noise_level_db = 50.0   # NL, dB re 1 uPa^2/Hz, in [0, 140] (noise = "constant")
    # shipping = 0.5          # in [0, 1]    (noise = "wenz", required)
    # wind_speed = 5.0        # m/s, [0, 50] (noise = "wenz", required)
    # capture_db = 10.0       # dB in [0, 100]; default: no capture (overlaps drop both)

    [network.edges."2->1"]    # per-edge overrides: whole sub-tables replace the defaults
    delay = { model = "constant", mean = 1.5 }
    loss = { model = "bernoulli", p = 0.2 }
    capacity = { bitrate = 400.0, frame_bits = 64 }   # a dedicated link with its own queue

    [[network.windows]]       # scheduled impairments, active for t_start <= t_send < t_end
    kind = "link-down"        # "link-down" | "partition" | "loss-burst"
    t_start = 100.0
    t_end = 130.0
    edges = "2->1"            # link-down, loss-burst (default: every edge)

    [[network.windows]]
    kind = "partition"
    t_start = 200.0
    t_end = 220.0
    groups = [[1, 2], [3]]    # edges between groups dropped; unlisted ids: one more group

    [[network.windows]]
    kind = "loss-burst"
    t_start = 250.0
    t_end = 260.0
    p = 0.8                   # loss probability in the window (default 1)
    ```

Defaults when a table is absent: delay 0, no loss, no duplication, no
reordering, no capacity limit and no quantisation, no TDMA (every vehicle sends at
t_k), no acoustic channel, no windows.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from cpf.acoustics import (
    Modulation,
    SonarLink,
    noise_band_db,
    thorp_db_per_km,
    wenz_noise_db,
)
from cpf.errors import GraphError, ScenarioError
from cpf.graphs import MAX_VEHICLE_ID, parse_edge, parse_edges
from cpf.tomlcheck import at_most as _at_most
from cpf.tomlcheck import did_you_mean as _did_you_mean
from cpf.tomlcheck import found as _found
from cpf.tomlcheck import integer as _int
from cpf.tomlcheck import nonneg as _nonneg
from cpf.tomlcheck import number as _float
from cpf.tomlcheck import positive as _positive
from cpf.tomlcheck import show as _show
from cpf.tomlcheck import table as _table

#: Two instants (s) closer than this are equal when checking that TDMA slots fit in h
#: (``offset + n slot`` is computed in floating point: 3 * 0.1 > 0.3).  Same value as
#: ``cpf.agent.TIME_TOL``.
FIT_TOL = 1e-9

#: Most bits a quantised chi may use (2^32 levels is already far below double resolution
#: over any sensible range).
MAX_CHI_BITS = 32

#: Largest frame (bits) and queue (frames) of a modem: far beyond any acoustic modem, and
#: small enough that frame_bits / bitrate is an exact float division.
MAX_FRAME_BITS = 2**32
MAX_QUEUE_LIMIT = 2**32

#: Speeds of sound accepted for ``[network.acoustic] c`` (m/s): water is 1400-1600 m/s
#: (fresh water at 0 C to warm deep sea water); far outside, d / c is no acoustic delay
#: (and at 5e-324 m/s it overflows).
C_MIN = 1000.0
C_MAX = 2000.0

_E = TypeVar("_E", bound=enum.Enum)


# --------------------------------------------------------------------------- enums


class DelayModel(enum.Enum):
    """Distribution of the random delay of a message (netem's ``delay``)."""

    CONSTANT = "constant"  #: d = mean
    UNIFORM = "uniform"  #: d ~ U[min, max]
    NORMAL = "normal"  #: d = max(0, N(mean, jitter^2)) (censored at 0)
    PARETO = "pareto"  #: Pareto (type I) with mean ``mean`` and std ``jitter``


class LossModel(enum.Enum):
    """Random loss process of an edge (netem's ``loss random`` / ``loss gemodel``)."""

    NONE = "none"
    BERNOULLI = "bernoulli"
    GILBERT_ELLIOTT = "gilbert-elliott"


class AcousticModel(enum.Enum):
    """How the acoustic channel decides losses."""

    RANGE = "range"  #: p_loss a polynomial of distance (max_range, base_loss, ...)
    SONAR = "sonar"  #: the sonar equation, half-duplex modems and collisions


class NoiseModel(enum.Enum):
    """Ambient noise of the sonar model."""

    CONSTANT = "constant"  #: a constant spectral level noise_level_db
    WENZ = "wenz"  #: Wenz-style turbulence + shipping + wind + thermal at the carrier


class WindowKind(enum.Enum):
    """A scheduled impairment."""

    LINK_DOWN = "link-down"  #: listed edges drop everything
    PARTITION = "partition"  #: edges between groups drop everything
    LOSS_BURST = "loss-burst"  #: listed edges drop with probability p


# --------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class DelaySpec:
    """The random delay of one edge (s).

    Attributes:
        model: the distribution.
        mean: s (constant, normal, pareto).
        jitter: s, standard deviation (normal: of the normal before censoring; pareto:
            of the Pareto distribution itself).
        low, high: s, bounds of the uniform distribution (TOML keys ``min``, ``max``).
        correlation: rho in [0, 1); d_k = (1 - rho) d_new,k + rho d_{k-1} along the
            edge's transmissions (see :mod:`cpf.links`).
    """

    model: DelayModel = DelayModel.CONSTANT
    mean: float = 0.0
    jitter: float = 0.0
    low: float = 0.0
    high: float = 0.0
    correlation: float = 0.0

    @property
    def is_zero(self) -> bool:
        """True when every draw is exactly 0 s."""
        if self.model is DelayModel.CONSTANT:
            return self.mean == 0.0
        if self.model is DelayModel.UNIFORM:
            return self.high == 0.0
        return False


@dataclass(frozen=True)
class LossSpec:
    """The random loss process of one edge.

    Bernoulli: every transmission is lost with probability ``p``, independently.
    Gilbert-Elliott: a two-state Markov chain advanced once per transmission, from
    good to bad with probability ``p_gb`` and back with ``p_bg``; a transmission is
    lost with ``loss_good`` in the good state and ``loss_bad`` in the bad one (netem
    ``gemodel p r 1-h 1-k`` = ``p_gb p_bg loss_bad loss_good``).
    """

    model: LossModel = LossModel.NONE
    p: float = 0.0
    p_gb: float = 0.0
    p_bg: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0

    @property
    def stationary_bad(self) -> float:
        """Stationary probability of the bad state, p_gb / (p_gb + p_bg) (0 unless GE)."""
        if self.model is not LossModel.GILBERT_ELLIOTT:
            return 0.0
        return self.p_gb / (self.p_gb + self.p_bg)

    @property
    def loss_rate(self) -> float:
        """Long-run fraction of transmissions lost."""
        if self.model is LossModel.NONE:
            return 0.0
        if self.model is LossModel.BERNOULLI:
            return self.p
        pb = self.stationary_bad
        return (1.0 - pb) * self.loss_good + pb * self.loss_bad

    @property
    def mean_burst_length(self) -> float:
        """Mean number of consecutive transmissions in the bad state, 1 / p_bg.

        (Gilbert-Elliott; 0 for the other models, which have no bad state.)  With
        loss_bad = 1 and loss_good = 0 it is the mean length of a burst of losses.
        """
        if self.model is not LossModel.GILBERT_ELLIOTT:
            return 0.0
        return 1.0 / self.p_bg


@dataclass(frozen=True)
class CapacitySpec:
    """A modem: serialisation of frames and quantisation of chi.

    Attributes:
        bitrate: bit/s, or None for no serialisation delay.
        frame_bits: bits per frame (with ``bitrate``); airtime = frame_bits / bitrate (s).
        queue_limit: most frames waiting behind the one on air; a frame that would have
            to wait behind that many is dropped ("capacity"). None: no limit.
        chi_bits: quantise q = chi - v_L t_send to 2^chi_bits levels spread evenly over
            ``chi_range`` (end points included, q clamped into the range).
        chi_range: (lo, hi), m of xi, lo < hi (with ``chi_bits``).
        chi_resolution: quantise q to a multiple of this step (m of xi), no clamping;
            exclusive with ``chi_bits``.
    """

    bitrate: float | None = None
    frame_bits: int | None = None
    queue_limit: int | None = None
    chi_bits: int | None = None
    chi_range: tuple[float, float] | None = None
    chi_resolution: float | None = None

    @property
    def airtime(self) -> float:
        """Time to put one frame on the medium, frame_bits / bitrate (s); 0 without bitrate."""
        if self.bitrate is None or self.frame_bits is None:
            return 0.0
        return self.frame_bits / self.bitrate

    @property
    def quantizes(self) -> bool:
        """True when chi is quantised before sending."""
        return self.chi_bits is not None or self.chi_resolution is not None

    @property
    def chi_step(self) -> float | None:
        """Quantisation step of q (m of xi), None without quantisation."""
        if self.chi_resolution is not None:
            return self.chi_resolution
        if self.chi_bits is not None and self.chi_range is not None:
            lo, hi = self.chi_range
            return (hi - lo) / (2**self.chi_bits - 1)
        return None


@dataclass(frozen=True)
class LinkSpec:
    """Everything that decides the fate of a transmission on one edge (resolved).

    Attributes:
        delay: random delay.
        loss: random loss.
        duplicate: probability of a second copy.
        reorder: probability that the message skips the random delay.
        capacity: the modem, or None (no serialisation, no quantisation).
        dedicated: True when ``capacity`` is the edge's own (a per-edge override: a
            point-to-point link with its own queue); False when it is the sender's
            broadcast modem, shared by all its out-edges.
    """

    delay: DelaySpec = DelaySpec()
    loss: LossSpec = LossSpec()
    duplicate: float = 0.0
    reorder: float = 0.0
    capacity: CapacitySpec | None = None
    dedicated: bool = False

    @property
    def is_ideal(self) -> bool:
        """True when this link delivers everything at once, unchanged."""
        return (
            self.delay.is_zero
            and self.loss.model is LossModel.NONE
            and self.duplicate == 0.0
            and self.capacity is None
        )


@dataclass(frozen=True)
class EdgeOverride:
    """``[network.edges."j->i"]``: sub-tables replacing the defaults on edge j->i.

    A field left None inherits the default.  ``capacity`` set makes the edge a
    dedicated link (its own queue), see :class:`LinkSpec`.
    """

    src: int
    dst: int
    delay: DelaySpec | None = None
    loss: LossSpec | None = None
    duplicate: float | None = None
    reorder: float | None = None
    capacity: CapacitySpec | None = None


@dataclass(frozen=True)
class TdmaSpec:
    """Time-division access: vehicle ``order[k]`` sends at t_k + offset + k slot (s).

    Slot k occupies [offset + k slot, offset + (k+1) slot) of each period; its last
    ``guard`` seconds are silent, so a frame must fit in slot - guard.  For collision
    free reception over an acoustic channel choose guard >= max_range / c.
    """

    slot: float
    guard: float
    offset: float
    order: tuple[int, ...]


@dataclass(frozen=True)
class SonarSpec:
    """The sonar-equation channel (``model = "sonar"``), see :mod:`cpf.acoustics`.

    Attributes:
        frequency_khz: carrier frequency f, kHz (Thorp's absorption, Wenz noise).
        bandwidth_hz: receiver band B, Hz.
        bitrate: R, bit/s; with ``frame_bits`` the modem's airtime frame_bits / R, s.
        frame_bits: n, bits per frame (frame loss 1 - (1 - BER)^n).
        source_level_db: SL, dB re 1 uPa at 1 m.
        spreading: k, 1 (cylindrical) .. 2 (spherical).
        modulation: BPSK (coherent) or BFSK (non-coherent).
        noise: constant or Wenz.
        noise_level_db: NL, dB re 1 uPa^2/Hz (constant noise).
        shipping: shipping activity in [0, 1] (Wenz).  wind_speed: m/s (Wenz).
        capture_db: a frame overlapping others at a receiver survives when its received
            level exceeds their total level (powers summed, at the worst instant) by at
            least this many dB, and strictly; None: no capture (every overlapping frame
            is lost).
    """

    frequency_khz: float
    bandwidth_hz: float
    bitrate: float
    frame_bits: int
    source_level_db: float
    spreading: float = 1.5
    modulation: Modulation = Modulation.BPSK
    noise: NoiseModel = NoiseModel.CONSTANT
    noise_level_db: float | None = None
    shipping: float | None = None
    wind_speed: float | None = None
    capture_db: float | None = None

    @property
    def airtime(self) -> float:
        """Duration of one frame on the medium, frame_bits / bitrate (s)."""
        return self.frame_bits / self.bitrate

    @property
    def noise_psd_db(self) -> float:
        """Noise spectral level at the carrier, dB re 1 uPa^2/Hz."""
        if self.noise is NoiseModel.WENZ:
            assert self.shipping is not None and self.wind_speed is not None
            return wenz_noise_db(self.frequency_khz, self.shipping, self.wind_speed)
        assert self.noise_level_db is not None
        return self.noise_level_db

    def link(self) -> SonarLink:
        """The distance-independent terms of the sonar equation."""
        return SonarLink(
            source_level_db=self.source_level_db,
            spreading=self.spreading,
            alpha_db_per_km=thorp_db_per_km(self.frequency_khz),
            noise_db=noise_band_db(self.noise_psd_db, self.bandwidth_hz),
            bandwidth_hz=self.bandwidth_hz,
            bitrate=self.bitrate,
            frame_bits=self.frame_bits,
            modulation=self.modulation,
        )


@dataclass(frozen=True)
class AcousticSpec:
    """Underwater acoustic channel between vehicles with known positions.

    Attributes:
        c: speed of sound, m/s (delay = distance / c).
        max_range: m; beyond it a transmission is dropped "out-of-range"; None: no limit.
        base_loss: loss probability at distance 0.
        loss_at_range: loss probability at ``max_range``.
        loss_exponent: > 0; p_loss(d) = base_loss + (loss_at_range - base_loss)
            (d / max_range)^loss_exponent (base_loss alone without ``max_range``).
        model: range (the four keys above) or sonar (``sonar``).
        sonar: the sonar-equation parameters (``model = "sonar"``), else None.
    """

    c: float = 1500.0
    max_range: float | None = None
    base_loss: float = 0.0
    loss_at_range: float = 0.0
    loss_exponent: float = 2.0
    model: AcousticModel = AcousticModel.RANGE
    sonar: SonarSpec | None = None


@dataclass(frozen=True)
class WindowSpec:
    """A scheduled impairment, active for transmissions sent in [t_start, t_end) (s).

    Attributes:
        kind: what happens.
        t_start, t_end: s.
        edges: affected edges ``(j, i)`` (link-down, loss-burst); None: every edge.
        groups: partition groups (ids); vehicles listed in no group form one more
            group together.
        p: loss probability (loss-burst; 1 for the others).
    """

    kind: WindowKind
    t_start: float
    t_end: float
    edges: tuple[tuple[int, int], ...] | None = None
    groups: tuple[tuple[int, ...], ...] = ()
    p: float = 1.0

    def affects(self, src: int, dst: int) -> bool:
        """True when the window applies to edge src -> dst (whatever the time)."""
        if self.kind is WindowKind.PARTITION:
            return _group_of(self.groups, src) != _group_of(self.groups, dst)
        return self.edges is None or (src, dst) in self.edges


def _group_of(groups: tuple[tuple[int, ...], ...], vid: int) -> int:
    for k, g in enumerate(groups):
        if vid in g:
            return k
    return len(groups)


@dataclass(frozen=True)
class NetworkSpec:
    """The whole validated ``[network]`` table.

    Attributes:
        seed: seed of the link models; None: the scenario's seed.
        default: the link of every edge without an override.
        overrides: per-edge overrides, sorted by (src, dst).
        tdma: TDMA frame, or None (every vehicle sends at t_k).
        acoustic: acoustic channel, or None.
        windows: scheduled impairments, in file order.
    """

    seed: int | None = None
    default: LinkSpec = LinkSpec()
    overrides: tuple[EdgeOverride, ...] = ()
    tdma: TdmaSpec | None = None
    acoustic: AcousticSpec | None = None
    windows: tuple[WindowSpec, ...] = ()

    def override(self, src: int, dst: int) -> EdgeOverride | None:
        """The override of edge src -> dst, if any."""
        for o in self.overrides:
            if o.src == src and o.dst == dst:
                return o
        return None

    def link(self, src: int, dst: int) -> LinkSpec:
        """The resolved link of edge src -> dst: the default with the edge's override."""
        o = self.override(src, dst)
        d = self.default
        if o is None:
            return d
        return LinkSpec(
            delay=o.delay if o.delay is not None else d.delay,
            loss=o.loss if o.loss is not None else d.loss,
            duplicate=o.duplicate if o.duplicate is not None else d.duplicate,
            reorder=o.reorder if o.reorder is not None else d.reorder,
            capacity=o.capacity if o.capacity is not None else d.capacity,
            dedicated=o.capacity is not None,
        )

    @property
    def is_ideal(self) -> bool:
        """True for the paper's network: every decision is "delivered, delay 0, chi as sent"."""
        return (
            self.default.is_ideal
            and all(self.link(o.src, o.dst).is_ideal for o in self.overrides)
            and self.acoustic is None
            and not self.windows
        )


IDEAL_NETWORK = NetworkSpec()
"""The spec of an absent ``[network]`` table."""


# --------------------------------------------------------------------------- TDMA


def tdma_offsets(spec: NetworkSpec, ids: Sequence[int], h: float) -> dict[int, float]:
    """Transmission offset of every vehicle within the period (s, each in [0, h)).

    offset_i = tdma.offset + k slot for i = tdma.order[k]; 0 for every vehicle without
    TDMA.  These are ``AgentConfig.tx_offset``: vehicle i sends at t0 + k h + offset_i.

    Raises:
        ScenarioError: ``network.tdma.order`` if ``ids`` are not the vehicles of the
            order, ``network.tdma.slot`` if the slots do not fit in h.
    """
    tdma = spec.tdma
    if tdma is None:
        return {i: 0.0 for i in ids}
    _check_tdma(tdma, tuple(ids), h)
    return {vid: tdma.offset + k * tdma.slot for k, vid in enumerate(tdma.order)}


def _check_tdma(tdma: TdmaSpec, ids: tuple[int, ...], h: float) -> None:
    if sorted(tdma.order) != sorted(ids):
        raise ScenarioError(
            "network.tdma.order",
            f"expected every vehicle id exactly once ({', '.join(map(str, sorted(ids)))}), "
            f"found {list(tdma.order)}",
        )
    n = len(tdma.order)
    need = tdma.offset + n * tdma.slot
    if need > h + FIT_TOL:
        raise ScenarioError(
            "network.tdma.slot",
            f"{n} slots of {tdma.slot!r} s after offset {tdma.offset!r} s need {need!r} s, "
            f"more than the period h = {h!r} s",
        )


# --------------------------------------------------------------------------- primitives


def _keys(tbl: Mapping[str, Any], where: str, allowed: Iterable[str], why: str = "") -> None:
    allowed_t = tuple(allowed)
    for key in tbl:
        if key not in allowed_t:
            raise ScenarioError(
                f"{where}.{key}",
                f"unknown key {_show(key)}{why}{_did_you_mean(key, allowed_t)} (allowed keys: "
                f"{', '.join(allowed_t)}; see docs/scenarios.md)",
            )


def _require(tbl: Mapping[str, Any], where: str, key: str, why: str = "") -> Any:
    if key not in tbl:
        raise ScenarioError(f"{where}.{key}", f"required key is missing{why}")
    return tbl[key]


def _prob(value: object, where: str) -> float:
    x = _float(value, where)
    if not 0.0 <= x <= 1.0:
        raise ScenarioError(where, f"expected a probability in [0, 1], found {x!r}")
    return x


def _opt(
    tbl: Mapping[str, Any], where: str, key: str, conv: Callable[[object, str], float]
) -> float | None:
    return conv(tbl[key], f"{where}.{key}") if key in tbl else None


def _id(value: object, where: str, ids: Sequence[int]) -> int:
    vid = _at_most(_int(value, where, minimum=1), where, MAX_VEHICLE_ID)
    if vid not in ids:
        raise ScenarioError(
            where, f"unknown vehicle id {vid}; vehicle ids: {', '.join(map(str, ids))}"
        )
    return vid


def _edge(text: str, where: str, ids: Sequence[int]) -> tuple[int, int]:
    """One edge ``"j->i"`` (a ``[network.edges]`` key), parsed by :func:`cpf.graphs.parse_edge`."""
    try:
        return parse_edge(text, ids)
    except GraphError as exc:
        raise ScenarioError(where, str(exc)) from None


def _edge_list(value: object, where: str, ids: Sequence[int]) -> tuple[tuple[int, int], ...]:
    """Edges ``"j->i,..."`` (at least one), parsed by :func:`cpf.graphs.parse_edges`."""
    if not isinstance(value, str):
        raise ScenarioError(where, f'expected a string like "2->1,3->2", found {_found(value)}')
    if not value.strip():
        raise ScenarioError(where, "expected at least one edge, found an empty string")
    try:
        return tuple(sorted(parse_edges(value, ids)))
    except GraphError as exc:
        raise ScenarioError(where, str(exc)) from None


# --------------------------------------------------------------------------- tables

_DELAY_KEYS: dict[DelayModel, tuple[str, ...]] = {
    DelayModel.CONSTANT: ("model", "mean"),
    DelayModel.UNIFORM: ("model", "min", "max", "correlation"),
    DelayModel.NORMAL: ("model", "mean", "jitter", "correlation"),
    DelayModel.PARETO: ("model", "mean", "jitter", "correlation"),
}

_LOSS_KEYS: dict[LossModel, tuple[str, ...]] = {
    LossModel.NONE: ("model",),
    LossModel.BERNOULLI: ("model", "p"),
    LossModel.GILBERT_ELLIOTT: ("model", "p_gb", "p_bg", "loss_good", "loss_bad"),
}


def _enum_value(cls: type[_E], value: object, where: str) -> _E:
    if not isinstance(value, str):
        raise ScenarioError(where, f"expected a string, found {_found(value)}")
    for member in cls:
        if member.value == value:
            return member
    valid = ", ".join(repr(m.value) for m in cls)
    raise ScenarioError(where, f"expected one of {valid}, found {_show(value)}")


def _parse_delay(raw: object, where: str) -> DelaySpec:
    if isinstance(raw, int | float) and not isinstance(raw, bool):
        name = where.rsplit(".", 1)[-1]
        raise ScenarioError(where, f"expected a table, found {_found(raw)}; write "
                            f'{name} = {{ model = "constant", mean = {raw!r} }}')
    tbl = _table(raw, where)
    model = _enum_value(DelayModel, _require(tbl, where, "model"), f"{where}.model")
    _keys(tbl, where, _DELAY_KEYS[model], f" with model = {model.value!r}")
    rho = _float(tbl.get("correlation", 0.0), f"{where}.correlation")
    if not 0.0 <= rho < 1.0:
        raise ScenarioError(f"{where}.correlation", f"expected a value in [0, 1), found {rho!r}")
    if model is DelayModel.CONSTANT:
        return DelaySpec(model, mean=_nonneg(_require(tbl, where, "mean"), f"{where}.mean"))
    if model is DelayModel.UNIFORM:
        low = _nonneg(_require(tbl, where, "min"), f"{where}.min")
        high = _nonneg(_require(tbl, where, "max"), f"{where}.max")
        if high < low:
            raise ScenarioError(f"{where}.max", f"expected max >= min = {low!r}, found {high!r}")
        return DelaySpec(model, low=low, high=high, correlation=rho)
    if model is DelayModel.NORMAL:
        mean = _nonneg(_require(tbl, where, "mean"), f"{where}.mean")
        jitter = _nonneg(_require(tbl, where, "jitter"), f"{where}.jitter")
        return DelaySpec(model, mean=mean, jitter=jitter, correlation=rho)
    mean = _positive(_require(tbl, where, "mean"), f"{where}.mean")
    jitter = _positive(_require(tbl, where, "jitter"), f"{where}.jitter")
    return DelaySpec(model, mean=mean, jitter=jitter, correlation=rho)


def _parse_loss(raw: object, where: str) -> LossSpec:
    tbl = _table(raw, where)
    model = _enum_value(LossModel, _require(tbl, where, "model"), f"{where}.model")
    _keys(tbl, where, _LOSS_KEYS[model], f" with model = {model.value!r}")
    if model is LossModel.NONE:
        return LossSpec()
    if model is LossModel.BERNOULLI:
        return LossSpec(model, p=_prob(_require(tbl, where, "p"), f"{where}.p"))
    p_gb = _prob(_require(tbl, where, "p_gb"), f"{where}.p_gb")
    p_bg = _prob(_require(tbl, where, "p_bg"), f"{where}.p_bg")
    if p_bg == 0.0:
        raise ScenarioError(
            f"{where}.p_bg", "expected p_bg > 0 (with 0 the bad state never ends), found 0.0"
        )
    return LossSpec(
        model,
        p_gb=p_gb,
        p_bg=p_bg,
        loss_good=_prob(tbl.get("loss_good", 0.0), f"{where}.loss_good"),
        loss_bad=_prob(tbl.get("loss_bad", 1.0), f"{where}.loss_bad"),
    )


def _parse_p(raw: object, where: str) -> float:
    tbl = _table(raw, where)
    _keys(tbl, where, ("p",))
    return _prob(_require(tbl, where, "p"), f"{where}.p")


def _parse_capacity(raw: object, where: str) -> CapacitySpec:
    tbl = _table(raw, where)
    keys = ("bitrate", "frame_bits", "queue_limit", "chi_bits", "chi_range", "chi_resolution")
    _keys(tbl, where, keys)
    bitrate = _opt(tbl, where, "bitrate", _positive)
    frame_bits = (
        _at_most(_int(tbl["frame_bits"], f"{where}.frame_bits", minimum=1),
                 f"{where}.frame_bits", MAX_FRAME_BITS)
        if "frame_bits" in tbl
        else None
    )
    if bitrate is not None and frame_bits is None:
        raise ScenarioError(f"{where}.frame_bits", "required key is missing (with bitrate)")
    if frame_bits is not None and bitrate is None:
        raise ScenarioError(f"{where}.bitrate", "required key is missing (with frame_bits)")
    queue_limit: int | None = None
    if "queue_limit" in tbl:
        if bitrate is None:
            raise ScenarioError(f"{where}.queue_limit", "only allowed with bitrate")
        queue_limit = _at_most(
            _int(tbl["queue_limit"], f"{where}.queue_limit", minimum=0),
            f"{where}.queue_limit", MAX_QUEUE_LIMIT,
        )
    chi_bits: int | None = None
    chi_range: tuple[float, float] | None = None
    chi_resolution = _opt(tbl, where, "chi_resolution", _positive)
    if "chi_bits" in tbl:
        if chi_resolution is not None:
            raise ScenarioError(
                f"{where}.chi_resolution", "not allowed together with chi_bits (choose one)"
            )
        chi_bits = _int(tbl["chi_bits"], f"{where}.chi_bits", minimum=1, maximum=MAX_CHI_BITS)
        if frame_bits is not None and chi_bits > frame_bits:
            raise ScenarioError(
                f"{where}.chi_bits",
                f"expected chi_bits <= frame_bits = {frame_bits}, found {chi_bits}",
            )
        rr = _require(tbl, where, "chi_range", " (with chi_bits)")
        if not isinstance(rr, list) or len(rr) != 2:
            raise ScenarioError(
                f"{where}.chi_range", f"expected an array [lo, hi], found {_found(rr)}"
            )
        lo = _float(rr[0], f"{where}.chi_range[0]")
        hi = _float(rr[1], f"{where}.chi_range[1]")
        if not hi > lo:
            raise ScenarioError(
                f"{where}.chi_range[1]", f"expected hi > lo = {lo!r}, found {hi!r}"
            )
        chi_range = (lo, hi)
    elif "chi_range" in tbl:
        raise ScenarioError(f"{where}.chi_range", "only allowed with chi_bits")
    return CapacitySpec(
        bitrate=bitrate,
        frame_bits=frame_bits,
        queue_limit=queue_limit,
        chi_bits=chi_bits,
        chi_range=chi_range,
        chi_resolution=chi_resolution,
    )


def _parse_tdma(raw: object, ids: tuple[int, ...], h: float) -> TdmaSpec:
    where = "network.tdma"
    tbl = _table(raw, where)
    _keys(tbl, where, ("slot", "guard", "offset", "order"))
    slot = _positive(_require(tbl, where, "slot"), f"{where}.slot")
    guard = _nonneg(tbl.get("guard", 0.0), f"{where}.guard")
    if guard >= slot:
        raise ScenarioError(f"{where}.guard", f"expected guard < slot = {slot!r}, found {guard!r}")
    offset = _nonneg(tbl.get("offset", 0.0), f"{where}.offset")
    order: tuple[int, ...] = ids
    if "order" in tbl:
        ro = tbl["order"]
        if not isinstance(ro, list):
            raise ScenarioError(f"{where}.order", f"expected an array of ids, found {_found(ro)}")
        seen: list[int] = []
        for k, v in enumerate(ro):
            vid = _id(v, f"{where}.order[{k}]", ids)
            if vid in seen:
                raise ScenarioError(f"{where}.order[{k}]", f"vehicle {vid} is listed twice")
            seen.append(vid)
        order = tuple(seen)
    spec = TdmaSpec(slot=slot, guard=guard, offset=offset, order=order)
    _check_tdma(spec, ids, h)
    return spec


_RANGE_KEYS = ("max_range", "base_loss", "loss_at_range", "loss_exponent")
_SONAR_KEYS = ("frequency_khz", "bandwidth_hz", "bitrate", "frame_bits", "source_level_db",
               "spreading", "modulation", "noise", "noise_level_db", "shipping", "wind_speed",
               "capture_db")
_NOISE_KEYS: dict[NoiseModel, tuple[str, ...]] = {
    NoiseModel.CONSTANT: ("noise_level_db",),
    NoiseModel.WENZ: ("shipping", "wind_speed"),
}


def _in_range(value: object, where: str, lo: float, hi: float, unit: str) -> float:
    """A number in [lo, hi] (``unit`` names it in the message)."""
    x = _float(value, where)
    if not lo <= x <= hi:
        raise ScenarioError(where, f"expected {unit} in [{lo:g}, {hi:g}], found {x!r}")
    return x


def _parse_sonar(tbl: Mapping[str, Any], where: str) -> SonarSpec:
    def req(key: str) -> Any:
        return _require(tbl, where, key, ' (with model = "sonar")')

    freq = _in_range(req("frequency_khz"), f"{where}.frequency_khz", 0.1, 1000.0,
                     "a carrier frequency (kHz)")
    band = _in_range(req("bandwidth_hz"), f"{where}.bandwidth_hz", 1.0, 1e6,
                     "a bandwidth (Hz)")
    if band > 2000.0 * freq:
        raise ScenarioError(
            f"{where}.bandwidth_hz",
            f"expected a band of at most 2 x the carrier ({2000.0 * freq:g} Hz for "
            f"frequency_khz = {freq!r}: the band cannot reach below 0 Hz), found {band!r}",
        )
    bitrate = _in_range(req("bitrate"), f"{where}.bitrate", 1.0, 1e6, "a bit rate (bit/s)")
    if bitrate > band:
        raise ScenarioError(
            f"{where}.bitrate",
            f"expected a bit rate of at most bandwidth_hz = {band!r} bit/s (a binary "
            f"modulation carries at most 1 bit/s per Hz), found {bitrate!r}",
        )
    frame_bits = _at_most(_int(req("frame_bits"), f"{where}.frame_bits", minimum=1),
                          f"{where}.frame_bits", MAX_FRAME_BITS)
    sl = _in_range(req("source_level_db"), f"{where}.source_level_db", 50.0, 250.0,
                   "a source level (dB re 1 uPa at 1 m)")
    spreading = _in_range(tbl.get("spreading", 1.5), f"{where}.spreading", 1.0, 2.0,
                          "a spreading factor k (1 cylindrical, 2 spherical)")
    modulation = _enum_value(Modulation, tbl.get("modulation", "bpsk"), f"{where}.modulation")
    noise = _enum_value(NoiseModel, tbl.get("noise", "constant"), f"{where}.noise")
    for other, keys in _NOISE_KEYS.items():
        if other is noise:
            continue
        for key in keys:
            if key in tbl:
                raise ScenarioError(f"{where}.{key}",
                                    f'only allowed with noise = "{other.value}"')
    nl = ship = wind = None
    if noise is NoiseModel.CONSTANT:
        nl = _in_range(_require(tbl, where, "noise_level_db", ' (with noise = "constant")'),
                       f"{where}.noise_level_db", 0.0, 140.0,
                       "a noise spectral level (dB re 1 uPa^2/Hz)")
    else:
        why = ' (with noise = "wenz")'
        ship = _in_range(_require(tbl, where, "shipping", why), f"{where}.shipping", 0.0, 1.0,
                         "a shipping activity")
        wind = _in_range(_require(tbl, where, "wind_speed", why), f"{where}.wind_speed",
                         0.0, 50.0, "a wind speed (m/s)")
    capture = (_in_range(tbl["capture_db"], f"{where}.capture_db", 0.0, 100.0,
                         "a capture threshold (dB)")
               if "capture_db" in tbl else None)
    return SonarSpec(frequency_khz=freq, bandwidth_hz=band, bitrate=bitrate,
                     frame_bits=frame_bits, source_level_db=sl, spreading=spreading,
                     modulation=modulation, noise=noise, noise_level_db=nl, shipping=ship,
                     wind_speed=wind, capture_db=capture)


def _parse_acoustic(raw: object) -> AcousticSpec:
    where = "network.acoustic"
    tbl = _table(raw, where)
    model = _enum_value(AcousticModel, tbl.get("model", "range"), f"{where}.model")
    c = _in_range(tbl.get("c", 1500.0), f"{where}.c", C_MIN, C_MAX,
                  "a speed of sound in water (m/s)")
    if model is AcousticModel.SONAR:
        _keys(tbl, where, ("model", "c", *_SONAR_KEYS), ' with model = "sonar"')
        return AcousticSpec(c=c, model=model, sonar=_parse_sonar(tbl, where))
    _keys(tbl, where, ("model", "c", *_RANGE_KEYS), ' with model = "range"')
    max_range = _opt(tbl, where, "max_range", _positive)
    if max_range is None:
        for key in ("loss_at_range", "loss_exponent"):
            if key in tbl:
                raise ScenarioError(f"{where}.{key}", "only allowed with max_range")
    return AcousticSpec(
        c=c,
        max_range=max_range,
        base_loss=_prob(tbl.get("base_loss", 0.0), f"{where}.base_loss"),
        loss_at_range=_prob(tbl.get("loss_at_range", 0.0), f"{where}.loss_at_range"),
        loss_exponent=_positive(tbl.get("loss_exponent", 2.0), f"{where}.loss_exponent"),
    )


def _parse_window(raw: object, where: str, ids: tuple[int, ...], t0: float) -> WindowSpec:
    tbl = _table(raw, where)
    kind = _enum_value(WindowKind, _require(tbl, where, "kind"), f"{where}.kind")
    extra = {
        WindowKind.LINK_DOWN: ("edges",),
        WindowKind.PARTITION: ("groups",),
        WindowKind.LOSS_BURST: ("edges", "p"),
    }[kind]
    _keys(tbl, where, ("kind", "t_start", "t_end", *extra), f" with kind = {kind.value!r}")
    t_start = _float(_require(tbl, where, "t_start"), f"{where}.t_start")
    t_end = _float(_require(tbl, where, "t_end"), f"{where}.t_end")
    if not t_end > t_start:
        raise ScenarioError(
            f"{where}.t_end", f"expected t_end > t_start = {t_start!r}, found {t_end!r}"
        )
    if t_end <= t0:
        raise ScenarioError(
            f"{where}.t_end", f"expected t_end > t0 = {t0!r} (else never active), found {t_end!r}"
        )
    edges = _edge_list(tbl["edges"], f"{where}.edges", ids) if "edges" in tbl else None
    groups: list[tuple[int, ...]] = []
    if kind is WindowKind.PARTITION:
        rg = _require(tbl, where, "groups")
        gw = f"{where}.groups"
        if not isinstance(rg, list) or not rg:
            raise ScenarioError(gw, f"expected a non-empty array of id arrays, found {_found(rg)}")
        listed: set[int] = set()
        for k, g in enumerate(rg):
            if not isinstance(g, list) or not g:
                raise ScenarioError(
                    f"{gw}[{k}]", f"expected a non-empty array of ids, found {_found(g)}"
                )
            members: list[int] = []
            for m, v in enumerate(g):
                vid = _id(v, f"{gw}[{k}][{m}]", ids)
                if vid in listed:
                    raise ScenarioError(f"{gw}[{k}][{m}]", f"vehicle {vid} is in two groups")
                listed.add(vid)
                members.append(vid)
            groups.append(tuple(sorted(members)))
    p = _prob(tbl.get("p", 1.0), f"{where}.p")
    return WindowSpec(
        kind=kind, t_start=t_start, t_end=t_end, edges=edges, groups=tuple(groups), p=p
    )


_LINK_KEYS = ("delay", "loss", "duplicate", "reorder", "capacity")


def _parse_link_tables(tbl: Mapping[str, Any], where: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if "delay" in tbl:
        out["delay"] = _parse_delay(tbl["delay"], f"{where}.delay")
    if "loss" in tbl:
        out["loss"] = _parse_loss(tbl["loss"], f"{where}.loss")
    if "duplicate" in tbl:
        out["duplicate"] = _parse_p(tbl["duplicate"], f"{where}.duplicate")
    if "reorder" in tbl:
        out["reorder"] = _parse_p(tbl["reorder"], f"{where}.reorder")
    if "capacity" in tbl:
        out["capacity"] = _parse_capacity(tbl["capacity"], f"{where}.capacity")
    return out


def _check_airtime(cap: CapacitySpec | None, tdma: TdmaSpec | None, where: str) -> None:
    if cap is None or tdma is None or cap.bitrate is None:
        return
    room = tdma.slot - tdma.guard
    if cap.airtime > room + FIT_TOL:
        raise ScenarioError(
            f"{where}.frame_bits",
            f"a frame takes frame_bits / bitrate = {cap.airtime!r} s, more than a TDMA slot "
            f"minus its guard ({room!r} s)",
        )


def _check_sonar_capacity(cap: CapacitySpec | None, sonar: SonarSpec, where: str) -> None:
    """With the sonar model the modem is [network.acoustic]'s: a capacity table may only
    quantise chi."""
    if cap is None:
        return
    for key, value in (("bitrate", cap.bitrate), ("frame_bits", cap.frame_bits),
                       ("queue_limit", cap.queue_limit)):
        if value is not None:
            raise ScenarioError(
                f"{where}.{key}",
                'not allowed with network.acoustic.model = "sonar" (the modem is '
                "network.acoustic.bitrate and frame_bits, one per vehicle, no queue limit)",
            )
    if cap.chi_bits is not None and cap.chi_bits > sonar.frame_bits:
        raise ScenarioError(
            f"{where}.chi_bits",
            f"expected chi_bits <= network.acoustic.frame_bits = {sonar.frame_bits}, "
            f"found {cap.chi_bits}",
        )


def parse_network(
    raw: Mapping[str, Any], *, ids: Sequence[int], h: float, t0: float
) -> NetworkSpec:
    """Validate the scenario's ``[network]`` table.

    Args:
        raw: the table as read from TOML (``{}`` when absent: the ideal network).
        ids: the vehicle ids (virtual vehicles included).
        h: communication period, s (> 0).
        t0: initial time, s.

    Returns:
        The typed spec; ``NetworkSpec()`` (ideal) for an empty table.

    Raises:
        ScenarioError: with the dotted field path (see the module docstring).
    """
    where = "network"
    tbl = _table(raw, where)
    id_t = tuple(sorted(ids))
    _keys(tbl, where, ("seed", *_LINK_KEYS, "tdma", "acoustic", "edges", "windows"))
    seed: int | None = None
    if "seed" in tbl:
        seed = _int(tbl["seed"], "network.seed", minimum=0, maximum=2**64 - 1)
    default = LinkSpec(**_parse_link_tables(tbl, where))
    tdma = _parse_tdma(tbl["tdma"], id_t, h) if "tdma" in tbl else None
    acoustic = _parse_acoustic(tbl["acoustic"]) if "acoustic" in tbl else None
    sonar = acoustic.sonar if acoustic is not None else None
    _check_airtime(default.capacity, tdma, "network.capacity")
    if sonar is not None:
        _check_sonar_capacity(default.capacity, sonar, "network.capacity")
        _check_airtime(CapacitySpec(bitrate=sonar.bitrate, frame_bits=sonar.frame_bits), tdma,
                       "network.acoustic")

    overrides: list[EdgeOverride] = []
    if "edges" in tbl:
        redges = _table(tbl["edges"], "network.edges")
        seen: dict[tuple[int, int], str] = {}
        for key, rv in redges.items():
            ew = f'network.edges["{key}"]'
            j, i = _edge(key, ew, id_t)
            if (j, i) in seen:
                raise ScenarioError(ew, f'edge {j}->{i} is also given as "{seen[(j, i)]}"')
            seen[(j, i)] = key
            et = _table(rv, ew)
            _keys(et, ew, _LINK_KEYS)
            parts = _parse_link_tables(et, ew)
            _check_airtime(parts.get("capacity"), tdma, f"{ew}.capacity")
            if sonar is not None:
                _check_sonar_capacity(parts.get("capacity"), sonar, f"{ew}.capacity")
            overrides.append(EdgeOverride(src=j, dst=i, **parts))
    overrides.sort(key=lambda o: (o.src, o.dst))

    windows: list[WindowSpec] = []
    if "windows" in tbl:
        rw = tbl["windows"]
        if not isinstance(rw, list):
            raise ScenarioError(
                "network.windows", f"expected an array of tables, found {_found(rw)}"
            )
        windows = [_parse_window(w, f"network.windows[{k}]", id_t, t0) for k, w in enumerate(rw)]

    return NetworkSpec(
        seed=seed,
        default=default,
        overrides=tuple(overrides),
        tdma=tdma,
        acoustic=acoustic,
        windows=tuple(windows),
    )
