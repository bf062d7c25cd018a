"""Link models: what the network does with one transmission on one edge.

Shared by the reference simulator (``cpf simulate``) and the network shim: both
route every transmission ``tx`` of vehicle j along each edge j->i of the current
topology through :meth:`NetworkModel.decide`, which returns the list of
:class:`LinkDecision` for that edge -- one decision (delivered with a delay, or
dropped with a reason), or two delivered ones when the message is duplicated.
The models are configured by the scenario's ``[network]`` table, parsed by
:func:`cpf.netspec.parse_network` (see its module docstring for the schema).

Units: times and delays s, distances m, positions (x, y) m in the inertial frame,
speeds m/s, bit rates bit/s; chi in m of xi, v_L in 1/s (m of xi per s).

What happens to ``tx`` (sent at ``tx.t``) on edge j->i, in this order:

1. *Sender's modem* (``capacity`` with a ``bitrate``).  A frame takes
   airtime = frame_bits / bitrate on the medium and waits while the modem is
   busy with earlier frames (FIFO).  The default capacity is the sender's
   broadcast modem (an acoustic modem is half duplex and broadcasts): one frame
   per transmission serves all out-edges, so the queue is per sender.  An edge
   with its own ``capacity`` override is a dedicated point-to-point link with its
   own queue.  A frame that would wait behind ``queue_limit`` frames is never
   sent (dropped "capacity" on every edge it serves).  A frame occupies the modem
   whatever happens to it downstream.
2. *Scheduled windows*: "partition" and "link-down" drop everything sent in
   [t_start, t_end); then "capacity" (step 1); then "out-of-range" (acoustic,
   distance > max_range); then "loss-burst" windows drop with probability p;
   then the loss model ("loss": Bernoulli, or Gilbert-Elliott in either state);
   then the acoustic range loss ("range-loss") with probability
   p_loss(d) = base_loss + (loss_at_range - base_loss) (d / max_range)^loss_exponent.
   The first that applies names the drop (:class:`DropReason`).
3. *Delay* of a delivered message:
   delay = (queueing wait + airtime) + distance / c + d_model, where d_model is
   the random delay of the edge's delay model, or 0 if the message is
   reordered (probability ``reorder.p``: netem's reorder, which sends the
   message at once, without its gap parameter).  Without positions (a virtual
   vehicle, or no :class:`LinkContext`) distance / c and the range checks are
   skipped: a virtual leader's messages are computed where they are needed.
   Propagation uses the distance at the send instant: a receiver moving at
   speed v changes the flight time by a relative v / c (~1e-3 at 1.5 m/s).
4. *Duplication* (probability ``duplicate.p``, decided only for delivered
   messages): a second decision with the same chi and the delay
   (wait + airtime) + distance / c + an independent, uncorrelated draw of the
   delay model.
5. *Quantisation* (``capacity.chi_bits`` or ``capacity.chi_resolution``): the
   predictor-invariant part q = chi - v_L t_send (bounded in steady state, while
   chi itself grows like v_L t) is rounded to the nearest level (ties to even) and
   the receiver gets chi' = q' + v_L t_send in ``LinkDecision.chi``.  With
   ``chi_bits`` = b over ``chi_range`` = [lo, hi] the 2^b levels are
   lo + k (hi - lo) / (2^b - 1), k = 0 .. 2^b - 1, and q is clamped into [lo, hi]
   first; with ``chi_resolution`` = s the levels are the multiples of s.

The sonar model (``[network.acoustic] model = "sonar"``, :mod:`cpf.acoustics` and
docs/acoustics.md) replaces steps 1 and the acoustic parts of 2:

* the sender's modem is the vehicle's one acoustic modem (``bitrate``, ``frame_bits``
  of ``[network.acoustic]``, FIFO, no queue limit); every transmission of a vehicle with
  a position goes on the air (:meth:`NetworkModel.transmit`, called by the network
  core for each transmission whatever the topology), on air over
  [t_on, t_off] = [t + wait, t + wait + airtime] at the sender and over
  [t_on + d / c, t_off + d / c] at every other vehicle with a position, received there
  at SL - TL(d);
* instead of "out-of-range" and "range-loss": the frame is lost ("frame-error") with
  probability p_loss = 1 - (1 - BER(Eb/N0(SNR(d))))^frame_bits, one keyed draw;
* a delivered frame is then held by the network core until every frame that could
  overlap its reception is known, and :meth:`NetworkModel.verdict` drops it with
  "half-duplex" when the receiver's own frame was on air during the reception, or
  "collision" when another frame's reception overlaps it at the receiver (whoever
  sent it, whatever the topology) unless its level exceeds the total level of the
  frames overlapping it (powers summed, worst instant) by ``capture_db``, and strictly
  (:class:`cpf.acoustics.AcousticMedium`).  Overlaps are of open intervals, up to TIME_TOL.

Every decision of an edge with both positions known under ``[network.acoustic]``
carries ``range_m`` (distance at the send instant), ``p_loss`` (range model: the
range-loss probability, 1 out of range; sonar: the frame-loss probability) and, with
the sonar model, ``snr_db``; the network core copies them into the net event.

Delay models (``DelayModel``; draws before correlation):

* constant: d = mean;  uniform: d ~ U[min, max);
* normal: d = max(0, mean + jitter Z), Z ~ N(0, 1): a normal censored at 0, as
  netem clamps negative delays (its mean is mean Phi(mean/jitter) +
  jitter phi(mean/jitter), not ``mean``, when jitter is not small);
* pareto: a Pareto (type I) distribution with exactly the given mean mu and
  standard deviation sigma = jitter: shape alpha = 1 + sqrt(1 + mu^2 / sigma^2)
  (> 2) and scale x_m = mu (alpha - 1) / alpha, d = x_m U^(-1/alpha), support
  [x_m, inf).  (netem's table is a shifted Pareto of fixed shape 3; this one keeps
  the "mean and jitter" meaning of the two parameters and never goes negative.)
* ``correlation`` rho in [0, 1): d_k = (1 - rho) d_new,k + rho d_{k-1} along the
  edge's transmissions k (d_0 = d_new,0), netem's recursive mixing.  The mean is
  unchanged, the stationary variance is multiplied by (1 - rho) / (1 + rho) and
  the lag-1 autocorrelation is rho.

Gilbert-Elliott loss: a Markov chain over the edge's transmissions; at k = 0 the
state is drawn from the stationary distribution (bad with probability
p_gb / (p_gb + p_bg)), then it moves good -> bad with p_gb and bad -> good with
p_bg; the message is lost with loss_good or loss_bad.  With loss_bad = 1 and
loss_good = 0 bursts of losses are geometric with mean length 1 / p_bg.

Determinism.  No draw comes from a shared stream consumed in arrival order.  Every
uniform draw is a counter-based hash of (seed, src, dst, seq, purpose) (SplitMix64's
64-bit finaliser applied along the key, the top 53 bits mapped to (0, 1)), so the
fate of ``tx`` on j->i depends only on the seed, the edge, ``tx.seq`` and
``tx.t``.  The stateful per-edge processes (delay correlation, Gilbert-Elliott
state) are defined over *every* sequence number 0, 1, 2, ... of the sender, not
over the transmissions the model happens to see: asking for seq k advances the
chain over the skipped numbers too (and a query for an earlier k recomputes the
chain from 0), so the result does not depend on which seqs were asked, nor in
which order.  The one exception is the modem queue (capacity), which needs the
send instants of the earlier frames: for each sender (each dedicated link), its
transmissions must be presented in nondecreasing seq order -- the Router does, as
every transmission is routed on all its edges (in any order) before the next.
Frames for which no edge was asked (a sender without receivers) do not occupy the
modem.  Out-of-order use raises :class:`LinkModelError`.

Cost: a decision costs a few microseconds in CPython (a 64-bit hash is < 1 us,
``statistics.NormalDist.inv_cdf`` ~0.2 us); constructing a numpy Generator per
draw (~20 us) would not keep up with a 100-vehicle complete graph at h = 1 s.
"""

from __future__ import annotations

import enum
import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from statistics import NormalDist

from cpf.acoustics import AcousticMedium, Arrival, SonarLink
from cpf.agent import TIME_TOL, Transmission
from cpf.errors import CpfError
from cpf.netspec import (
    AcousticModel,
    AcousticSpec,
    CapacitySpec,
    DelayModel,
    DelaySpec,
    LinkSpec,
    LossModel,
    NetworkSpec,
    WindowKind,
    WindowSpec,
    tdma_offsets,
)

__all__ = [
    "DropReason",
    "LinkContext",
    "LinkDecision",
    "LinkModelError",
    "NetworkModel",
    "Purpose",
    "acoustic_loss_probability",
    "build_link_model",
    "keyed_uniform",
    "pareto_shape_scale",
    "quantize_chi",
    "tdma_offsets",
]


class LinkModelError(CpfError):
    """A link model was used against its contract (transmissions out of order, bad seq)."""


class DropReason(enum.StrEnum):
    """Why a transmission was not delivered on an edge (``NetEvent.reason``)."""

    PARTITION = "partition"  #: a partition window separates sender and receiver
    LINK_DOWN = "link-down"  #: a link-down window covers the edge
    CAPACITY = "capacity"  #: the sender's modem queue was full
    OUT_OF_RANGE = "out-of-range"  #: acoustic distance > max_range
    LOSS_BURST = "loss-burst"  #: a loss-burst window drew a loss
    LOSS = "loss"  #: the loss model (Bernoulli or Gilbert-Elliott) drew a loss
    RANGE_LOSS = "range-loss"  #: the acoustic range-dependent loss drew a loss
    FRAME_ERROR = "frame-error"  #: sonar model: bit errors (p_loss from the SNR) lost it
    HALF_DUPLEX = "half-duplex"  #: sonar model: it arrived while the receiver transmitted
    COLLISION = "collision"  #: sonar model: another frame's reception overlapped it


@dataclass(frozen=True)
class LinkDecision:
    """What the network does with one transmission on one edge.

    Attributes:
        delivered: False when dropped.
        delay: s from the send instant to the delivery (0 when dropped).
        reason: a :class:`DropReason` value when dropped, None when delivered.
        chi: the chi the receiver gets (m of xi): the sent chi, or its quantised value;
            None when dropped.
        range_m: acoustic edge: distance sender-receiver at the send instant, m.
        snr_db: sonar model: SNR at the receiver, dB.
        p_loss: acoustic edge: the loss probability of the channel's draw (range-loss or
            frame-error; 1 out of range).
        rx_start, rx_end: sonar model, delivered: the reception interval at the receiver
            (s); the frame still awaits :meth:`NetworkModel.verdict` (half-duplex,
            collision).  None otherwise.
    """

    delivered: bool
    delay: float = 0.0
    reason: str | None = None
    chi: float | None = None
    range_m: float | None = None
    snr_db: float | None = None
    p_loss: float | None = None
    rx_start: float | None = None
    rx_end: float | None = None


@dataclass(frozen=True)
class LinkContext:
    """Positions of sender and receiver at the send instant (x, y in m, inertial frame).

    None for a vehicle without a position (a virtual vehicle): then the edge has no
    propagation delay and no range limit or range loss.
    """

    src_xy: tuple[float, float] | None = None
    dst_xy: tuple[float, float] | None = None


class Purpose(enum.IntEnum):
    """The ``purpose`` component of a draw's key: one independent stream per use."""

    GE_STATE = 1
    LOSS = 2
    DELAY = 3
    DUPLICATE = 4
    DUPLICATE_DELAY = 5
    REORDER = 6
    RANGE_LOSS = 7
    FRAME_ERROR = 8
    WINDOW = 16  #: + the window's index in ``NetworkSpec.windows``


# --------------------------------------------------------------------------- draws

_M64 = (1 << 64) - 1
_U53 = 2.0**-53


def _mix(z: int) -> int:
    """SplitMix64 step: add the golden gamma, then the 64-bit finaliser (a bijection)."""
    z = (z + 0x9E3779B97F4A7C15) & _M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


def _edge_key(seed: int, src: int, dst: int) -> int:
    return _mix(_mix(_mix(seed) ^ src) ^ dst)


def _u(key: int, purpose: int) -> float:
    """Uniform in (0, 1): the top 53 bits of the hash, centred in their cell."""
    return ((_mix(key ^ purpose) >> 11) + 0.5) * _U53


def keyed_uniform(seed: int, src: int, dst: int, seq: int, purpose: int) -> float:
    """The uniform draw in (0, 1) the models use for (seed, edge src->dst, seq, purpose)."""
    return _u(_mix(_edge_key(seed, src, dst) ^ seq), purpose)


_STD_NORMAL = NormalDist()


def pareto_shape_scale(mean: float, jitter: float) -> tuple[float, float]:
    """(alpha, x_m) of the Pareto distribution with mean ``mean`` and std ``jitter`` (s).

    alpha = 1 + sqrt(1 + mean^2 / jitter^2), x_m = mean (alpha - 1) / alpha; from
    mean = alpha x_m / (alpha - 1) and var / mean^2 = 1 / (alpha (alpha - 2)).
    """
    alpha = 1.0 + math.sqrt(1.0 + (mean / jitter) ** 2)
    return alpha, mean * (alpha - 1.0) / alpha


def _sampler(spec: DelaySpec) -> Callable[[float], float]:
    """The delay model's draw (s) as a function of one uniform u in (0, 1)."""
    model = spec.model
    if model is DelayModel.CONSTANT:
        mean = spec.mean
        return lambda u: mean
    if model is DelayModel.UNIFORM:
        low, width = spec.low, spec.high - spec.low
        return lambda u: low + width * u
    if model is DelayModel.NORMAL:
        mu, sigma = spec.mean, spec.jitter
        inv = _STD_NORMAL.inv_cdf
        return lambda u: max(0.0, mu + sigma * inv(u))
    alpha, x_m = pareto_shape_scale(spec.mean, spec.jitter)
    e = -1.0 / alpha
    return lambda u: x_m * u**e


def quantize_chi(chi: float, t_send: float, v_L: float, cap: CapacitySpec) -> float:
    """chi as received after quantisation of q = chi - v_L t_send (m of xi; t_send s).

    Returns ``chi`` itself when ``cap`` does not quantise; see the module docstring.
    """
    drift = v_L * t_send
    q = chi - drift
    if cap.chi_resolution is not None:
        s = cap.chi_resolution
        return s * round(q / s) + drift
    if cap.chi_bits is not None and cap.chi_range is not None:
        lo, hi = cap.chi_range
        step = (hi - lo) / (2**cap.chi_bits - 1)
        k = round((min(max(q, lo), hi) - lo) / step)
        return lo + k * step + drift
    return chi


def acoustic_loss_probability(distance: float, spec: AcousticSpec) -> float:
    """p_loss(d) for d (m) within range: base_loss + (loss_at_range - base_loss)
    (d / max_range)^loss_exponent; ``base_loss`` without ``max_range``."""
    if spec.max_range is None:
        return spec.base_loss
    ratio = min(distance / spec.max_range, 1.0)
    return spec.base_loss + (spec.loss_at_range - spec.base_loss) * ratio**spec.loss_exponent


# --------------------------------------------------------------------------- state


class _Channel:
    """A FIFO modem: frames of ``airtime`` s, at most ``limit`` waiting (None: no limit)."""

    __slots__ = ("airtime", "busy_until", "last_delay", "last_seq", "last_t", "limit", "waiting")

    def __init__(self, cap: CapacitySpec) -> None:
        self.airtime = cap.airtime
        self.limit = cap.queue_limit
        self.busy_until = -math.inf  # instant at which the last accepted frame ends, s
        self.waiting: deque[float] = deque()  # start instants of frames not yet on air
        self.last_seq = -1
        self.last_t = -math.inf
        self.last_delay: float | None = None

    def frame(self, who: str, seq: int, t: float) -> float | None:
        """Wait + airtime (s) of the frame of transmission ``seq`` sent at t; None: dropped."""
        if seq == self.last_seq:
            return self.last_delay
        if seq < self.last_seq or t < self.last_t - TIME_TOL:
            raise LinkModelError(
                f"{who}: transmission seq {seq} at t={t!r} presented after seq "
                f"{self.last_seq} at t={self.last_t!r} (the modem queue needs seq order)"
            )
        q = self.waiting
        while q and q[0] <= t + TIME_TOL:
            q.popleft()
        wait = self.busy_until - t
        result: float | None
        if wait <= TIME_TOL:
            result = self.airtime
            self.busy_until = t + self.airtime
        elif self.limit is not None and len(q) >= self.limit:
            result = None
        else:
            result = wait + self.airtime
            q.append(self.busy_until)
            self.busy_until += self.airtime
        self.last_seq, self.last_t, self.last_delay = seq, t, result
        return result


class _Edge:
    """Resolved spec and per-edge state of one edge src -> dst."""

    __slots__ = (
        "blocking",
        "bursts",
        "channel",
        "cor_d",
        "cor_seq",
        "ge_bad",
        "ge_seq",
        "key",
        "link",
        "quant",
        "rho",
        "sample",
        "trivial",
    )

    def __init__(
        self,
        link: LinkSpec,
        key: int,
        windows: tuple[tuple[WindowSpec, int], ...],
        channel: _Channel | None,
        trivial: bool,
    ) -> None:
        self.link = link
        self.key = key
        self.blocking = tuple(w for w, _ in windows if w.kind is not WindowKind.LOSS_BURST)
        self.bursts = tuple((w, k) for w, k in windows if w.kind is WindowKind.LOSS_BURST)
        self.channel = channel
        cap = link.capacity
        self.quant = cap if cap is not None and cap.quantizes else None
        self.sample = _sampler(link.delay)
        self.rho = link.delay.correlation
        self.cor_seq = -1
        self.cor_d = 0.0
        self.ge_seq = -1
        self.ge_bad = False
        self.trivial = trivial

    def model_delay(self, seq: int, key: int) -> float:
        """d_model of transmission ``seq`` (s), with the correlation chain over 0..seq."""
        rho = self.rho
        if rho == 0.0:
            return self.sample(_u(key, Purpose.DELAY))
        if seq < self.cor_seq:
            self.cor_seq, self.cor_d = -1, 0.0
        if seq == self.cor_seq:
            return self.cor_d
        d = self.cor_d
        for s in range(self.cor_seq + 1, seq + 1):
            ks = key if s == seq else _mix(self.key ^ s)
            dn = self.sample(_u(ks, Purpose.DELAY))
            d = dn if s == 0 else (1.0 - rho) * dn + rho * d
        self.cor_seq, self.cor_d = seq, d
        return d

    def ge_state_bad(self, seq: int, key: int) -> bool:
        """Gilbert-Elliott state at transmission ``seq`` (chain over 0..seq)."""
        if seq < self.ge_seq:
            self.ge_seq, self.ge_bad = -1, False
        if seq == self.ge_seq:
            return self.ge_bad
        loss = self.link.loss
        p_gb, p_bg = loss.p_gb, loss.p_bg
        bad = self.ge_bad
        for s in range(self.ge_seq + 1, seq + 1):
            u = _u(key if s == seq else _mix(self.key ^ s), Purpose.GE_STATE)
            if s == 0:
                bad = u < loss.stationary_bad
            elif bad:
                bad = u >= p_bg
            else:
                bad = u < p_gb
        self.ge_seq, self.ge_bad = seq, bad
        return bad


# --------------------------------------------------------------------------- model


class NetworkModel:
    """The link models of a whole network; deterministic given (spec, seed, v_L).

    Holds per-edge and per-sender state (correlation and Gilbert-Elliott chains,
    modem queues), created lazily per edge; see the module docstring for the
    ordering contract (per sender, nondecreasing seq when a capacity is set).
    """

    def __init__(self, spec: NetworkSpec, seed: int, v_L: float) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= _M64:
            raise LinkModelError(f"seed must be an integer in [0, 2^64), found {seed!r}")
        if not math.isfinite(v_L):
            raise LinkModelError(f"v_L must be finite, found {v_L!r}")
        self.spec = spec
        self.seed = seed
        self.v_L = v_L
        self._ideal = spec.is_ideal
        self._acoustic = spec.acoustic
        self._edges: dict[tuple[int, int], _Edge] = {}
        self._modems: dict[int, _Channel] = {}
        ac = spec.acoustic
        sonar = ac.sonar if ac is not None and ac.model is AcousticModel.SONAR else None
        self._sonar: SonarLink | None = None if sonar is None else sonar.link()
        self._modem_cap = (None if sonar is None else
                           CapacitySpec(bitrate=sonar.bitrate, frame_bits=sonar.frame_bits))
        self._medium = (None if sonar is None else
                        AcousticMedium(capture_db=sonar.capture_db, tol=TIME_TOL))

    @property
    def needs_positions(self) -> bool:
        """True when decisions depend on :class:`LinkContext` positions (acoustic channel)."""
        return self._acoustic is not None

    @property
    def shares_medium(self) -> bool:
        """True with the sonar model: frames interfere (half-duplex, collisions), so the
        network core calls :meth:`transmit` for every transmission and holds delivered
        frames until :meth:`verdict` can be asked."""
        return self._medium is not None

    def _sonar_modem(self, src: int) -> _Channel:
        channel = self._modems.get(src)
        if channel is None:
            assert self._modem_cap is not None
            channel = self._modems[src] = _Channel(self._modem_cap)
        return channel

    def transmit(self, tx: Transmission,
                 positions: Mapping[int, tuple[float, float] | None]) -> None:
        """Put the frame of ``tx`` on the acoustic medium (sonar model; else nothing).

        Its on-air interval at the sender (after the modem's queue) and its arrival
        interval and received level SL - TL(d) at every other vehicle with a position
        (``positions``: x, y m at the send instant).  A sender without a position (a
        virtual vehicle) does not use the acoustic medium.
        """
        medium, sonar, ac = self._medium, self._sonar, self._acoustic
        if medium is None or sonar is None or ac is None:
            return
        src_xy = positions.get(tx.src)
        if src_xy is None:
            return
        if tx.seq < 0:
            raise LinkModelError(f"sender {tx.src}: negative seq {tx.seq}")
        chan = self._sonar_modem(tx.src)
        cd = chan.frame(f"sender {tx.src}", tx.seq, tx.t)
        assert cd is not None  # no queue limit
        t_off = tx.t + cd
        t_on = t_off - chan.airtime
        arrivals: list[Arrival] = []
        c = ac.c
        for vid, xy in positions.items():
            if vid == tx.src or xy is None:
                continue
            d = math.hypot(xy[0] - src_xy[0], xy[1] - src_xy[1])
            prop = d / c
            arrivals.append(Arrival(dst=vid, start=t_on + prop, end=t_off + prop,
                                    level_db=sonar.received_level_db(d)))
        medium.transmit(tx.src, tx.seq, t_on, t_off, arrivals)

    def verdict(self, src: int, dst: int, seq: int) -> DropReason | None:
        """Half-duplex or collision of frame ``seq`` of ``src`` at ``dst`` (None: received).

        Only once every frame that could overlap its reception has been transmitted
        (:meth:`transmit`): the network core asks when its horizon has passed rx_end.
        """
        if self._medium is None:
            return None
        v = self._medium.verdict(src, seq, dst)
        return None if v is None else DropReason(v.value)

    def forget(self, before: float) -> None:
        """Drop medium intervals ending before ``before`` (s): no frame still to be judged
        starts earlier."""
        if self._medium is not None:
            self._medium.forget(before)

    def always_delivers(self, src: int, dst: int) -> bool:
        """Whether edge src -> dst delivers every transmission at once and unchanged,
        whatever its time, sequence number or the positions: an ideal link outside every
        outage window, with no acoustic channel (what :meth:`decide` then returns does not
        depend on anything but ``tx``).  Such an edge can be routed by Zenoh itself in
        realtime (see docs/protocol.md, "Direct edges").  Creates no edge state."""
        if self._ideal:
            return True
        if self._acoustic is not None:
            return False
        return (self.spec.link(src, dst).is_ideal
                and not any(w.affects(src, dst) for w in self.spec.windows))

    def _edge(self, src: int, dst: int) -> _Edge:
        link = self.spec.link(src, dst)
        windows = tuple(
            (w, Purpose.WINDOW + k)
            for k, w in enumerate(self.spec.windows)
            if w.affects(src, dst)
        )
        channel: _Channel | None = None
        cap = link.capacity
        if self._sonar is not None:
            channel = self._sonar_modem(src)
        elif cap is not None and cap.bitrate is not None:
            if link.dedicated:
                channel = _Channel(cap)
            else:
                channel = self._modems.get(src)
                if channel is None:
                    channel = self._modems[src] = _Channel(cap)
        e = _Edge(link, _edge_key(self.seed, src, dst), windows, channel,
                  self.always_delivers(src, dst))
        self._edges[(src, dst)] = e
        return e

    def decide(
        self, src: int, dst: int, tx: Transmission, ctx: LinkContext | None = None
    ) -> list[LinkDecision]:
        """The fate of transmission ``tx`` (of vehicle ``src``) on edge src -> dst.

        Args:
            src: sender id j (``tx.src``).
            dst: receiver id i.
            tx: the transmission (seq >= 0, send instant tx.t in s, chi in m of xi).
            ctx: positions at the send instant (only used with an acoustic channel).

        Returns:
            One decision (delivered or dropped), or two delivered ones (duplicate);
            never empty.
        """
        e = self._edges.get((src, dst))
        if e is None:
            e = self._edge(src, dst)
        if e.trivial or self._ideal:
            return [LinkDecision(True, 0.0, None, tx.chi)]
        seq = tx.seq
        if seq < 0:
            raise LinkModelError(f"edge {src}->{dst}: negative seq {seq}")
        t = tx.t
        key = _mix(e.key ^ seq)

        # 1. the sender's modem (advanced whatever happens downstream)
        chan_delay = 0.0
        modem_drop = False
        channel = e.channel
        if self._sonar is not None and (ctx is None or ctx.src_xy is None):
            channel = None  # no position (a virtual vehicle): no acoustic modem (transmit)
        if channel is not None:
            who = f"edge {src}->{dst}" if e.link.dedicated else f"sender {src}"
            cd = channel.frame(who, seq, t)
            if cd is None:
                modem_drop = True
            else:
                chan_delay = cd

        # the acoustic channel's view of the edge (annotates every decision)
        prop = 0.0
        distance: float | None = None
        snr: float | None = None
        p_ch = 0.0
        out_of_range = False
        ac = self._acoustic
        sonar = self._sonar
        if ac is not None and ctx is not None and ctx.src_xy is not None and ctx.dst_xy is not None:
            distance = math.hypot(ctx.dst_xy[0] - ctx.src_xy[0], ctx.dst_xy[1] - ctx.src_xy[1])
            prop = distance / ac.c
            if sonar is not None:
                snr = sonar.snr_db(distance)
                p_ch = sonar.loss_probability(snr)
            elif ac.max_range is not None and distance > ac.max_range:
                out_of_range = True
                p_ch = 1.0
            else:
                p_ch = acoustic_loss_probability(distance, ac)
        ann = _Annotation(distance, snr, None if distance is None else p_ch)

        # 2. drops, in order of precedence
        for w in e.blocking:
            if w.t_start - TIME_TOL <= t < w.t_end - TIME_TOL:
                return [ann.drop(DropReason(w.kind.value))]
        if modem_drop:
            return [ann.drop(DropReason.CAPACITY)]
        if out_of_range:
            return [ann.drop(DropReason.OUT_OF_RANGE)]
        for w, purpose in e.bursts:
            if w.t_start - TIME_TOL <= t < w.t_end - TIME_TOL and _u(key, purpose) < w.p:
                return [ann.drop(DropReason.LOSS_BURST)]
        loss = e.link.loss
        if loss.model is LossModel.BERNOULLI:
            if _u(key, Purpose.LOSS) < loss.p:
                return [ann.drop(DropReason.LOSS)]
        elif loss.model is LossModel.GILBERT_ELLIOTT:
            p = loss.loss_bad if e.ge_state_bad(seq, key) else loss.loss_good
            if _u(key, Purpose.LOSS) < p:
                return [ann.drop(DropReason.LOSS)]
        if distance is not None and p_ch > 0.0:
            if sonar is not None:
                if _u(key, Purpose.FRAME_ERROR) < p_ch:
                    return [ann.drop(DropReason.FRAME_ERROR)]
            elif _u(key, Purpose.RANGE_LOSS) < p_ch:
                return [ann.drop(DropReason.RANGE_LOSS)]

        # 3.-5. delivered: delay, quantised chi, duplicate
        link = e.link
        fixed = chan_delay + prop
        if link.reorder > 0.0 and _u(key, Purpose.REORDER) < link.reorder:
            d_model = 0.0
        else:
            d_model = e.model_delay(seq, key)
        chi = tx.chi
        if e.quant is not None:
            chi = quantize_chi(chi, t, self.v_L, e.quant)
        rx_start = rx_end = None
        if sonar is not None and distance is not None and e.channel is not None:
            rx_end = t + fixed  # the frame's last bit reaches the receiver
            rx_start = rx_end - e.channel.airtime
        out = [LinkDecision(True, fixed + d_model, None, chi, ann.range_m, ann.snr_db,
                            ann.p_loss, rx_start, rx_end)]
        if link.duplicate > 0.0 and _u(key, Purpose.DUPLICATE) < link.duplicate:
            d_dup = e.sample(_u(key, Purpose.DUPLICATE_DELAY))
            out.append(LinkDecision(True, fixed + d_dup, None, chi, ann.range_m, ann.snr_db,
                                    ann.p_loss, rx_start, rx_end))
        return out


@dataclass(frozen=True)
class _Annotation:
    """What an acoustic edge's decisions carry (see :class:`LinkDecision`)."""

    range_m: float | None
    snr_db: float | None
    p_loss: float | None

    def drop(self, reason: DropReason) -> LinkDecision:
        return LinkDecision(False, 0.0, reason, None, self.range_m, self.snr_db, self.p_loss)


def build_link_model(spec: NetworkSpec, seed: int, *, v_L: float) -> NetworkModel:
    """The network's link models.

    Args:
        spec: the validated ``[network]`` table (``cpf.netspec.IDEAL_NETWORK`` if absent).
        seed: the scenario's seed; ``spec.seed``, when set, takes precedence.
        v_L: leader speed, 1/s (m of xi per s), for the quantisation of chi - v_L t.
    """
    return NetworkModel(spec, spec.seed if spec.seed is not None else seed, v_L)
