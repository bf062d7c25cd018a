"""Underwater acoustic link physics: the passive sonar equation for a modem link.

Pure functions, scalar floats (a link decision costs a few microseconds; numpy's
per-call overhead would dominate), used by the ``model = "sonar"`` channel of
:mod:`cpf.links`.  See docs/acoustics.md for the derivations and the parameter
ranges.  Units: distances m, frequencies kHz (``f``) or Hz (bandwidth ``B``),
levels dB (source level re 1 uPa at 1 m, noise spectral level re 1 uPa^2/Hz),
absorption dB/km, bit rates bit/s, speeds m/s.

* Thorp's absorption (Thorp 1967, in the form of Stojanovic 2007, eq. (2); f in kHz):
  alpha(f) = 0.11 f^2 / (1 + f^2) + 44 f^2 / (4100 + f^2) + 2.75e-4 f^2 + 0.003 dB/km.
* Transmission loss over d m with spreading factor k (1 cylindrical, 1.5 practical,
  2 spherical): TL(d) = k 10 log10(d / 1 m) + alpha(f) d / 1000 dB.  Within 1 m of the
  source (the reference distance of the source level) TL = alpha(f) d / 1000 only.
* Wenz-style ambient noise (Coates 1990; Stojanovic 2007, eq. (7)), power spectral
  densities in dB re 1 uPa^2/Hz, f in kHz, shipping activity s in [0, 1], wind speed
  w in m/s:
  turbulence 17 - 30 log10 f; shipping 40 + 20 (s - 0.5) + 26 log10 f - 60 log10(f + 0.03);
  wind 50 + 7.5 sqrt(w) + 20 log10 f - 40 log10(f + 0.4); thermal -15 + 20 log10 f;
  summed in power.  The noise power in the band B Hz is NL + 10 log10 B.
* SNR = SL - TL(d) - (NL + 10 log10 B) (dB); Eb/N0 = snr B / R (linear); bit error
  rate of coherent BPSK 0.5 erfc(sqrt(Eb/N0)), of non-coherent BFSK
  0.5 exp(-Eb/(2 N0)); a frame of n bits is lost when any bit is wrong,
  p_loss = 1 - (1 - BER)^n.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

__all__ = [
    "AcousticMedium",
    "AcousticMediumError",
    "Arrival",
    "Interference",
    "Modulation",
    "SonarLink",
    "ber",
    "ebn0_linear",
    "frame_loss",
    "noise_band_db",
    "thorp_db_per_km",
    "transmission_loss_db",
    "wenz_noise_db",
]


class Modulation(enum.Enum):
    """The modem's modulation (which bit error rate curve applies)."""

    BPSK = "bpsk"  #: coherent binary phase shift keying: 0.5 erfc(sqrt(Eb/N0))
    BFSK = "bfsk"  #: non-coherent binary frequency shift keying: 0.5 exp(-Eb/(2 N0))


def thorp_db_per_km(f_khz: float) -> float:
    """Thorp's absorption coefficient alpha(f), dB/km, at frequency ``f_khz`` (kHz)."""
    f2 = f_khz * f_khz
    return 0.11 * f2 / (1.0 + f2) + 44.0 * f2 / (4100.0 + f2) + 2.75e-4 * f2 + 0.003


def transmission_loss_db(distance_m: float, spreading: float, alpha_db_per_km: float) -> float:
    """TL(d) = k 10 log10(max(d, 1 m) / 1 m) + alpha d / 1000 (dB); d in m, alpha dB/km."""
    spread = spreading * 10.0 * math.log10(distance_m) if distance_m > 1.0 else 0.0
    return spread + alpha_db_per_km * distance_m * 1e-3


def wenz_noise_db(f_khz: float, shipping: float, wind_speed: float) -> float:
    """Ambient noise power spectral density NL(f), dB re 1 uPa^2/Hz (f kHz, s in [0, 1],
    w m/s): turbulence, shipping, wind and thermal components summed in power."""
    lf = math.log10(f_khz)
    turbulence = 17.0 - 30.0 * lf
    ship = 40.0 + 20.0 * (shipping - 0.5) + 26.0 * lf - 60.0 * math.log10(f_khz + 0.03)
    wind = 50.0 + 7.5 * math.sqrt(wind_speed) + 20.0 * lf - 40.0 * math.log10(f_khz + 0.4)
    thermal = -15.0 + 20.0 * lf
    return 10.0 * math.log10(sum(10.0 ** (x / 10.0) for x in (turbulence, ship, wind, thermal)))


def noise_band_db(noise_psd_db: float, bandwidth_hz: float) -> float:
    """Noise power in the receiver's band, NL + 10 log10 B (dB re 1 uPa^2; B in Hz)."""
    return noise_psd_db + 10.0 * math.log10(bandwidth_hz)


def ebn0_linear(snr_db: float, bandwidth_hz: float, bitrate: float) -> float:
    """Eb/N0 = 10^(SNR/10) B / R (linear): energy per bit over noise spectral density."""
    return 10.0 ** (snr_db / 10.0) * bandwidth_hz / bitrate


def ber(ebn0: float, modulation: Modulation) -> float:
    """Bit error rate at Eb/N0 = ``ebn0`` (linear) for ``modulation``."""
    if modulation is Modulation.BPSK:
        return 0.5 * math.erfc(math.sqrt(ebn0))
    return 0.5 * math.exp(-0.5 * ebn0)


def frame_loss(bit_error_rate: float, frame_bits: int) -> float:
    """1 - (1 - BER)^n, computed as -expm1(n log1p(-BER)) (exact for tiny BER)."""
    if bit_error_rate <= 0.0:
        return 0.0
    if bit_error_rate >= 1.0:
        return 1.0
    return -math.expm1(frame_bits * math.log1p(-bit_error_rate))


@dataclass(frozen=True)
class SonarLink:
    """The distance-independent terms of the sonar equation of one network.

    Attributes:
        source_level_db: SL, dB re 1 uPa at 1 m.
        spreading: k (1 cylindrical .. 2 spherical).
        alpha_db_per_km: Thorp's absorption at the carrier frequency, dB/km.
        noise_db: noise power in the band, NL + 10 log10 B, dB re 1 uPa^2.
        bandwidth_hz: B, Hz.  bitrate: R, bit/s.  frame_bits: n.
        modulation: which BER curve.
    """

    source_level_db: float
    spreading: float
    alpha_db_per_km: float
    noise_db: float
    bandwidth_hz: float
    bitrate: float
    frame_bits: int
    modulation: Modulation

    def received_level_db(self, distance_m: float) -> float:
        """SL - TL(d), dB re 1 uPa at the receiver (d m)."""
        return self.source_level_db - transmission_loss_db(
            distance_m, self.spreading, self.alpha_db_per_km
        )

    def snr_db(self, distance_m: float) -> float:
        """SNR(d) = SL - TL(d) - (NL + 10 log10 B), dB."""
        return self.received_level_db(distance_m) - self.noise_db

    def loss_probability(self, snr_db: float) -> float:
        """Frame loss probability at ``snr_db``: 1 - (1 - BER(Eb/N0))^n."""
        eb = ebn0_linear(snr_db, self.bandwidth_hz, self.bitrate)
        return frame_loss(ber(eb, self.modulation), self.frame_bits)


# --------------------------------------------------------------------------- the medium


class Interference(enum.Enum):
    """Why a frame that survived its bit errors is still lost at a receiver."""

    HALF_DUPLEX = "half-duplex"  #: the receiver's own frame was on air during the reception
    COLLISION = "collision"  #: another frame's reception overlapped it, none captured


@dataclass(frozen=True)
class Arrival:
    """One frame as heard at one vehicle: reception over [start, end] (s) at a received
    level ``level_db`` (SL - TL(d), dB re 1 uPa)."""

    dst: int
    start: float
    end: float
    level_db: float


class AcousticMediumError(ValueError):
    """The medium was asked about a frame it never carried."""


class AcousticMedium:
    """The on-air intervals of every frame at every vehicle (half-duplex and collisions).

    ``transmit`` records a frame (its sender's on-air interval and its arrivals);
    ``verdict`` judges one arrival against what was recorded: it must be asked only once
    every frame whose interval could overlap it is recorded (the caller's horizon).
    Intervals overlap when each starts more than ``tol`` s before the other ends
    (touching frames do not collide).  ``forget`` bounds the memory.

    Args:
        capture_db: a frame survives overlapping frames whose received levels are all at
            least this many dB below its own (those are lost); None: no capture.
        tol: s, instants closer than this are one instant.
    """

    __slots__ = ("_arrivals", "_capture", "_heard", "_last_seq", "_on_air", "_tol")

    def __init__(self, *, capture_db: float | None, tol: float) -> None:
        self._capture = capture_db
        self._tol = tol
        # per vehicle: its own frames on air, (t_on, t_off)
        self._on_air: dict[int, list[tuple[float, float]]] = {}
        # per vehicle: the frames it hears, (start, end, level, src, seq)
        self._heard: dict[int, list[tuple[float, float, float, int, int]]] = {}
        self._arrivals: dict[tuple[int, int, int], tuple[float, float, float]] = {}
        self._last_seq: dict[int, int] = {}

    def transmit(self, src: int, seq: int, t_on: float, t_off: float,
                 arrivals: list[Arrival]) -> None:
        """Record frame ``seq`` of ``src``: on air over [t_on, t_off] (s) at the sender and
        heard as ``arrivals``.  A sender's frames are recorded in seq order; recording a
        frame again (or an older one) does nothing."""
        if seq <= self._last_seq.get(src, -1):
            return
        self._last_seq[src] = seq
        self._on_air.setdefault(src, []).append((t_on, t_off))
        for a in arrivals:
            self._heard.setdefault(a.dst, []).append((a.start, a.end, a.level_db, src, seq))
            self._arrivals[(src, seq, a.dst)] = (a.start, a.end, a.level_db)

    def verdict(self, src: int, seq: int, dst: int) -> Interference | None:
        """Half-duplex, collision or None (received) for frame ``seq`` of ``src`` at ``dst``."""
        got = self._arrivals.get((src, seq, dst))
        if got is None:
            raise AcousticMediumError(f"frame {seq} of vehicle {src} was never heard at {dst} "
                                      "(transmit it first, or it was forgotten)")
        start, end, level = got
        tol = self._tol
        for t_on, t_off in self._on_air.get(dst, ()):
            if t_on < end - tol and start < t_off - tol:
                return Interference.HALF_DUPLEX
        cap = self._capture
        for b_start, b_end, b_level, b_src, b_seq in self._heard.get(dst, ()):
            if b_src == src and b_seq == seq:
                continue
            if b_start < end - tol and start < b_end - tol and (
                    cap is None or level - b_level < cap):
                return Interference.COLLISION
        return None

    def forget(self, before: float) -> None:
        """Drop intervals that end at or before ``before`` - tol (s)."""
        limit = before - self._tol
        for vid, lst in self._on_air.items():
            if lst and lst[0][1] <= limit:
                self._on_air[vid] = [iv for iv in lst if iv[1] > limit]
        for vid, heard in self._heard.items():
            if heard and any(h[1] <= limit for h in heard):
                keep = []
                for h in heard:
                    if h[1] > limit:
                        keep.append(h)
                    else:
                        self._arrivals.pop((h[3], h[4], vid), None)
                self._heard[vid] = keep
