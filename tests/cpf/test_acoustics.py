"""The sonar model (issue 14): physics against hand-computed and published values, the
[network.acoustic] model = "sonar" schema, half-duplex and collisions with constructed
timings, and the frame-loss draws of a long lockstep run against their p_loss."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import pytest
from numpy.testing import assert_allclose
from scipy import stats

from cpf.acoustics import (
    AcousticMedium,
    AcousticMediumError,
    Arrival,
    Interference,
    Modulation,
    ber,
    ebn0_linear,
    frame_loss,
    noise_band_db,
    thorp_db_per_km,
    transmission_loss_db,
    wenz_noise_db,
)
from cpf.agent import Delivery, Transmission
from cpf.errors import ScenarioError
from cpf.fleet import build_fleet
from cpf.links import DropReason, LinkContext, build_link_model
from cpf.messages import (
    MAX_RANGE_M,
    NetEvent,
    Outcome,
    decode_net_event,
    encode_net_event,
)
from cpf.netspec import AcousticModel, NoiseModel, SonarSpec, parse_network
from cpf.scenario import parse_scenario
from cpf.sim import NetworkCore, Record, run_lockstep

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
IDS = (1, 2, 3)


# --------------------------------------------------------------------------- physics
def test_thorp_absorption_by_hand() -> None:
    # alpha(f) = 0.11 f^2/(1+f^2) + 44 f^2/(4100+f^2) + 2.75e-4 f^2 + 0.003 dB/km
    # f = 10 kHz: 0.11*100/101 + 44*100/4200 + 0.0275 + 0.003 = 0.108911 + 1.047619 + 0.0305
    assert_allclose(thorp_db_per_km(10.0), 1.18703, rtol=1e-5)  # 6 digits by hand
    # f = 25 kHz: 0.11*625/626 + 44*625/4725 + 2.75e-4*625 + 0.003 = 0.10982+5.82011+0.17188+0.003
    assert_allclose(thorp_db_per_km(25.0), 6.10481, rtol=1e-5)  # 6 digits by hand
    # f = 1 kHz: 0.11/2 + 44/4101 + 2.75e-4 + 0.003
    assert_allclose(thorp_db_per_km(1.0), 0.069004, rtol=1e-5)  # 5 digits by hand
    # published: Thorp's curve gives ~1.2 dB/km at 10 kHz (Urick, Principles of underwater
    # sound, Fig. 5.5); 2 digits read off the figure
    assert abs(thorp_db_per_km(10.0) - 1.2) < 0.05


def test_transmission_loss_by_hand() -> None:
    # TL(d) = k 10 log10(d) + alpha d / 1000: d = 1000 m, k = 1.5: 45 + 1.18703
    assert_allclose(transmission_loss_db(1000.0, 1.5, 1.18703), 46.18703, rtol=1e-12)
    # spherical (k = 2) over 100 m with alpha = 6.1: 40 + 0.61
    assert_allclose(transmission_loss_db(100.0, 2.0, 6.1), 40.61, rtol=1e-12)
    # cylindrical (k = 1) over 10 km, no absorption: 40 dB
    assert_allclose(transmission_loss_db(1e4, 1.0, 0.0), 40.0, rtol=1e-12)
    # within the 1 m reference distance only absorption counts
    assert transmission_loss_db(0.5, 1.5, 2.0) == 0.5 * 2.0 / 1000.0


def test_wenz_noise_by_hand() -> None:
    # f = 1 kHz, s = 0.5, w = 0 m/s (log10 f = 0):
    # turbulence 17; shipping 40 - 60 log10(1.03) = 39.22977; wind 50 - 40 log10(1.4) = 44.15488;
    # thermal -15; 10 log10(10^1.7 + 10^3.922977 + 10^4.415488 + 10^-1.5) = 45.3726
    assert_allclose(wenz_noise_db(1.0, 0.5, 0.0), 45.3726, atol=1e-4)  # 4 decimals by hand
    # f = 25 kHz, s = 0.5, w = 10 m/s: wind dominates, 50 + 7.5 sqrt(10) + 20 log10 25
    # - 40 log10 25.4 = 45.4825; the others are -24.9, -7.6 and 12.96 dB: total 45.4850
    assert_allclose(wenz_noise_db(25.0, 0.5, 10.0), 45.4850, atol=1e-4)  # 4 decimals by hand
    # shipping adds 20 (s - 0.5) dB to its own component: at 100 Hz it dominates
    # (f = 0.1: 40 + 20*0.5 + 26*(-1) - 60 log10(0.13) = 77.17 for s = 1)
    assert wenz_noise_db(0.1, 1.0, 0.0) > wenz_noise_db(0.1, 0.0, 0.0) + 15.0
    # noise power in the band: NL + 10 log10 B
    assert_allclose(noise_band_db(45.0, 5000.0), 45.0 + 36.9897, atol=1e-4)


def test_ber_and_frame_loss_by_hand_and_published() -> None:
    # BPSK: 0.5 erfc(sqrt(Eb/N0)); published: BER 1e-5 needs Eb/N0 = 9.6 dB (Proakis,
    # Digital communications, Fig. 4.2-4): 9.74e-6 by hand at exactly 9.6 dB
    assert_allclose(ber(10**0.96, Modulation.BPSK), 9.736e-6, rtol=1e-3)  # 4 digits by hand
    # BPSK at Eb/N0 = 1: 0.5 erfc(1) = 0.5 * 0.157299 = 0.0786496
    assert_allclose(ber(1.0, Modulation.BPSK), 0.0786496, rtol=1e-6)  # 6 digits by hand
    # non-coherent BFSK: 0.5 exp(-Eb/(2 N0)); published 1e-5 at 13.35 dB: 1.006e-5 by hand
    assert_allclose(ber(10**1.335, Modulation.BFSK), 1.006e-5, rtol=1e-3)  # 4 digits by hand
    assert_allclose(ber(4.0, Modulation.BFSK), 0.5 * math.exp(-2.0), rtol=1e-15)
    # frame loss 1 - (1 - BER)^n: n = 100, BER = 1e-3: 1 - 0.999^100 = 0.0952079
    assert_allclose(frame_loss(1e-3, 100), 0.0952079, rtol=1e-6)  # 6 digits by hand
    # tiny BER: ~ n BER (the expm1/log1p form keeps the digits)
    assert_allclose(frame_loss(1e-15, 256), 256e-15, rtol=1e-9)
    assert frame_loss(0.0, 64) == 0.0 and frame_loss(1.0, 64) == 1.0
    # Eb/N0 = 10^(SNR/10) B / R: 3 dB, B = 5000, R = 2500 -> 10^0.3 * 2
    assert_allclose(ebn0_linear(3.0, 5000.0, 2500.0), 3.990525, rtol=1e-6)


def test_sonar_equation_end_to_end_by_hand() -> None:
    spec = SonarSpec(frequency_khz=10.0, bandwidth_hz=1000.0, bitrate=1000.0, frame_bits=100,
                     source_level_db=150.0, spreading=1.5, noise_level_db=60.0)
    link = spec.link()
    # SNR = SL - TL - (NL + 10 log10 B) = 150 - (45 + 1.18703) - (60 + 30) at 1000 m
    assert_allclose(link.snr_db(1000.0), 150.0 - 46.18703 - 90.0, atol=1e-5)
    # Eb/N0 = 10^(13.81297/10) * 1000/1000 = 24.0658; BPSK BER 0.5 erfc(4.90569) = 2.3e-12;
    # frame loss ~ 100 BER = 2.3e-10
    p = link.loss_probability(link.snr_db(1000.0))
    assert 1e-10 < p < 5e-10
    # at 10 km: 150 - (60 + 11.8703) - 90 = -11.8703 dB: Eb/N0 = 0.0650, BER = 0.5 erfc(0.2550)
    # = 0.3591, the frame is lost for sure
    assert_allclose(link.snr_db(1e4), -11.8703, atol=1e-4)
    assert link.loss_probability(link.snr_db(1e4)) > 1.0 - 1e-15


# --------------------------------------------------------------------------- schema
SONAR: dict[str, Any] = {
    "model": "sonar", "c": 1500.0, "frequency_khz": 25.0, "bandwidth_hz": 5000.0,
    "bitrate": 2500.0, "frame_bits": 256, "source_level_db": 110.0, "noise": "wenz",
    "shipping": 0.5, "wind_speed": 10.0,
}


def parse(raw: dict[str, Any], h: float = 10.0) -> Any:
    return parse_network(raw, ids=IDS, h=h, t0=0.0)


def test_sonar_table_parses_with_defaults() -> None:
    ac = parse({"acoustic": SONAR}).acoustic
    assert ac.model is AcousticModel.SONAR and ac.c == 1500.0
    assert ac.sonar == SonarSpec(frequency_khz=25.0, bandwidth_hz=5000.0, bitrate=2500.0,
                                 frame_bits=256, source_level_db=110.0, spreading=1.5,
                                 modulation=Modulation.BPSK, noise=NoiseModel.WENZ,
                                 shipping=0.5, wind_speed=10.0)
    assert ac.sonar.airtime == 256 / 2500.0
    const = {k: v for k, v in SONAR.items() if k not in ("noise", "shipping", "wind_speed")}
    s = parse({"acoustic": {**const, "noise_level_db": 50.0, "modulation": "bfsk",
                            "spreading": 2.0, "capture_db": 6.0}}).acoustic.sonar
    assert (s.noise, s.noise_level_db, s.modulation, s.spreading, s.capture_db) == (
        NoiseModel.CONSTANT, 50.0, Modulation.BFSK, 2.0, 6.0)
    # the range model is the default, as before
    assert parse({"acoustic": {"max_range": 100.0}}).acoustic.model is AcousticModel.RANGE


def _without(*keys: str) -> dict[str, Any]:
    return {k: v for k, v in SONAR.items() if k not in keys}


BAD: list[tuple[str, dict[str, Any], str, str]] = [
    ("model", {"acoustic": {**SONAR, "model": "sonr"}}, "network.acoustic.model", "'range'"),
    ("freq-low", {"acoustic": {**SONAR, "frequency_khz": 0.01}},
     "network.acoustic.frequency_khz", "in [0.1, 1000]"),
    ("freq-type", {"acoustic": {**SONAR, "frequency_khz": "25"}},
     "network.acoustic.frequency_khz", "number"),
    ("freq-missing", {"acoustic": _without("frequency_khz")},
     "network.acoustic.frequency_khz", "required"),
    ("band-zero", {"acoustic": {**SONAR, "bandwidth_hz": 0.0}},
     "network.acoustic.bandwidth_hz", "in [1, 1e+06]"),
    ("band-wider-than-carrier", {"acoustic": {**SONAR, "bandwidth_hz": 60000.0}},
     "network.acoustic.bandwidth_hz", "2 x the carrier"),
    ("bitrate", {"acoustic": {**SONAR, "bitrate": -1.0}}, "network.acoustic.bitrate",
     "in [1, 1e+06]"),
    ("bitrate-high", {"acoustic": {**SONAR, "bitrate": 2e6}}, "network.acoustic.bitrate",
     "in [1, 1e+06]"),
    # 1e-300 bit/s: a frame would last 2.6e302 s
    ("bitrate-tiny", {"acoustic": {**SONAR, "bitrate": 1e-300}}, "network.acoustic.bitrate",
     "in [1, 1e+06]"),
    # a binary modulation carries at most 1 bit/s per Hz (Nyquist): R <= B
    ("bitrate-above-band", {"acoustic": {**SONAR, "bitrate": 5001.0}},
     "network.acoustic.bitrate", "at most bandwidth_hz = 5000.0"),
    # 5e-324 m/s: d / c overflows to an infinite delay; sound in water is ~1400-1600 m/s
    ("c-tiny", {"acoustic": {**SONAR, "c": 5e-324}}, "network.acoustic.c", "in [1000, 2000]"),
    ("c-range-model", {"acoustic": {"c": 3e8}}, "network.acoustic.c", "in [1000, 2000]"),
    ("c-bool", {"acoustic": {**SONAR, "c": True}}, "network.acoustic.c", "boolean"),
    ("frame-bits-float", {"acoustic": {**SONAR, "frame_bits": 256.0}},
     "network.acoustic.frame_bits", "integer"),
    ("frame-bits-zero", {"acoustic": {**SONAR, "frame_bits": 0}},
     "network.acoustic.frame_bits", ">= 1"),
    ("sl", {"acoustic": {**SONAR, "source_level_db": 300.0}},
     "network.acoustic.source_level_db", "in [50, 250]"),
    ("spreading", {"acoustic": {**SONAR, "spreading": 3.0}}, "network.acoustic.spreading",
     "in [1, 2]"),
    ("modulation", {"acoustic": {**SONAR, "modulation": "qpsk"}},
     "network.acoustic.modulation", "'bpsk', 'bfsk'"),
    ("noise", {"acoustic": {**SONAR, "noise": "pink"}}, "network.acoustic.noise", "'wenz'"),
    ("shipping", {"acoustic": {**SONAR, "shipping": 1.5}}, "network.acoustic.shipping",
     "in [0, 1]"),
    ("wind", {"acoustic": {**SONAR, "wind_speed": -1.0}}, "network.acoustic.wind_speed",
     "in [0, 50]"),
    ("wind-missing", {"acoustic": _without("wind_speed")}, "network.acoustic.wind_speed",
     "required"),
    ("nl-with-wenz", {"acoustic": {**SONAR, "noise_level_db": 50.0}},
     "network.acoustic.noise_level_db", 'only allowed with noise = "constant"'),
    ("nl-missing", {"acoustic": _without("noise", "shipping", "wind_speed")},
     "network.acoustic.noise_level_db", "required"),
    ("nl-range", {"acoustic": {**_without("noise", "shipping", "wind_speed"),
                               "noise_level_db": 200.0}},
     "network.acoustic.noise_level_db", "in [0, 140]"),
    ("shipping-with-constant", {"acoustic": {**_without("noise", "wind_speed"),
                                             "noise_level_db": 50.0}},
     "network.acoustic.shipping", 'only allowed with noise = "wenz"'),
    ("capture", {"acoustic": {**SONAR, "capture_db": -3.0}}, "network.acoustic.capture_db",
     "in [0, 100]"),
    ("range-key-with-sonar", {"acoustic": {**SONAR, "max_range": 100.0}},
     "network.acoustic.max_range", 'with model = "sonar"'),
    ("sonar-key-with-range", {"acoustic": {"bitrate": 80.0}}, "network.acoustic.bitrate",
     'with model = "range"'),
    ("capacity-bitrate", {"acoustic": SONAR, "capacity": {"bitrate": 80.0, "frame_bits": 64}},
     "network.capacity.bitrate", 'not allowed with network.acoustic.model = "sonar"'),
    ("edge-capacity", {"acoustic": SONAR,
                       "edges": {"2->1": {"capacity": {"bitrate": 80.0, "frame_bits": 64}}}},
     'network.edges["2->1"].capacity.bitrate', "not allowed"),
    ("chi-bits", {"acoustic": {**SONAR, "frame_bits": 8},
                  "capacity": {"chi_bits": 16, "chi_range": [-1.0, 1.0]}},
     "network.capacity.chi_bits", "network.acoustic.frame_bits = 8"),
    ("tdma-airtime", {"acoustic": SONAR, "tdma": {"slot": 0.1, "guard": 0.05}},
     "network.acoustic.frame_bits", "more than a TDMA slot"),
]


@pytest.mark.parametrize(("name", "raw", "field", "text"), BAD, ids=[b[0] for b in BAD])
def test_sonar_refusals_name_the_field(name: str, raw: dict[str, Any], field: str,
                                       text: str) -> None:
    with pytest.raises(ScenarioError) as ei:
        parse(raw)
    assert ei.value.field == field, name
    assert text in ei.value.message, ei.value.message


# --------------------------------------------------------------------------- decisions
def _sonar_model(**over: Any) -> Any:
    raw = {**SONAR, **over}
    return build_link_model(parse({"acoustic": raw}), 1, v_L=1.0)


def test_decision_carries_range_snr_and_p_loss_of_the_sonar_equation() -> None:
    m = _sonar_model(source_level_db=120.0)
    link = parse({"acoustic": {**SONAR, "source_level_db": 120.0}}).acoustic.sonar.link()
    a, b = (0.0, 0.0), (30.0, 40.0)  # 50 m
    tx = Transmission(1, 0, 10.0, 3.0)
    m.transmit(tx, {1: a, 2: b, 3: None})
    (dec,) = m.decide(1, 2, tx, LinkContext(a, b))
    # SNR(50 m) = 120 - (15 log10 50 + 6.10481 * 0.05) - (45.4850 + 10 log10 5000)
    assert_allclose(dec.snr_db, 120.0 - (25.48455 + 0.30524) - (45.48498 + 36.98970),
                    atol=1e-4)  # 5 digits by hand
    assert dec.range_m == 50.0 and dec.p_loss == link.loss_probability(dec.snr_db)
    assert dec.delivered and dec.reason is None
    # delay = airtime + d / c; reception over [t + d / c, t + airtime + d / c]
    assert dec.delay == 256 / 2500.0 + 50.0 / 1500.0
    assert dec.rx_end == 10.0 + dec.delay and dec.rx_start == dec.rx_end - 256 / 2500.0


def test_virtual_sender_has_no_acoustic_modem() -> None:
    # docs/acoustics.md: a virtual vehicle (no position) has no acoustic modem, its
    # messages are delivered as before (the ideal link: no airtime, no queue), and its
    # transmissions leave the real vehicles' modems alone
    m = _sonar_model()
    a = (0.0, 0.0)
    for k in range(3):
        tx = Transmission(1, k, 0.0, 0.0)  # three at once: a modem would queue them
        m.transmit(tx, {1: None, 2: a, 3: None})
        (dec,) = m.decide(1, 2, tx, LinkContext(None, a))
        assert dec.delivered and dec.delay == 0.0 and dec.rx_end is None
        assert dec.range_m is None and dec.p_loss is None
    # a real sender still pays airtime, to a virtual receiver too
    tx = Transmission(2, 0, 0.0, 0.0)
    m.transmit(tx, {1: None, 2: a, 3: None})
    (dec,) = m.decide(2, 3, tx, LinkContext(a, None))
    assert dec.delivered and dec.delay == 256 / 2500.0


def test_frame_error_frequency_matches_p_loss() -> None:
    m = _sonar_model()
    a, b = (0.0, 0.0), (35.0, 0.0)
    n = 20_000
    drops = 0
    p = None
    for k in range(n):
        tx = Transmission(1, k, float(k), 0.0)
        (dec,) = m.decide(1, 2, tx, LinkContext(a, b))
        p = dec.p_loss
        drops += not dec.delivered
        assert dec.delivered or dec.reason is DropReason.FRAME_ERROR
    assert p is not None and 0.05 < p < 0.5
    # a two-sided 4-sigma band of the binomial (fails with probability ~6e-5; seeded)
    assert abs(drops / n - p) < 4.0 * math.sqrt(p * (1.0 - p) / n)


# --------------------------------------------------------------------------- the medium
def test_medium_overlaps_by_hand() -> None:
    med = AcousticMedium(capture_db=None, tol=1e-9)
    med.transmit(1, 0, 0.0, 0.5, [Arrival(3, 1.0, 1.5, 80.0)])
    med.transmit(2, 0, 0.5, 1.0, [Arrival(3, 1.5, 2.0, 90.0)])  # touches: no overlap
    med.transmit(3, 0, 1.9, 2.4, [])  # 3 transmits over [1.9, 2.4]: 2's frame ends at 2.0
    assert med.verdict(1, 0, 3) is None
    assert med.verdict(2, 0, 3) is Interference.HALF_DUPLEX
    with pytest.raises(AcousticMediumError):
        med.verdict(1, 0, 2)
    med.forget(1.6)  # 1's arrival at 3 ended at 1.5
    with pytest.raises(AcousticMediumError):
        med.verdict(1, 0, 3)
    assert med.verdict(2, 0, 3) is Interference.HALF_DUPLEX


def _capture_medium(capture: float | None, *arrivals: tuple[float, float, float]
                    ) -> AcousticMedium:
    """Frame k of sender k + 1 heard at vehicle 9 over [start, end] at a level (dB)."""
    med = AcousticMedium(capture_db=capture, tol=1e-9)
    for k, (start, end, level) in enumerate(arrivals):
        med.transmit(k + 1, 0, start - 1.0, end - 1.0, [Arrival(9, start, end, level)])
    return med


def _fates(med: AcousticMedium, n: int) -> list[str]:
    return [(v.value if (v := med.verdict(k + 1, 0, 9)) is not None else "received")
            for k in range(n)]


def test_capture_threshold_equality_and_ties() -> None:
    # exactly capture_db louder: captured ("at least"); 1e-6 dB short: lost
    assert _fates(_capture_medium(6.0, (0.0, 1.0, 90.0), (0.5, 1.5, 84.0)), 2) == [
        "received", "collision"]
    assert _fates(_capture_medium(6.0, (0.0, 1.0, 90.0), (0.5, 1.5, 84.000001)), 2) == [
        "collision", "collision"]
    # capture_db = 0: the strictly stronger frame wins; two equally loud frames (SIR 0 dB)
    # both lose -- neither is "the stronger"
    assert _fates(_capture_medium(0.0, (0.0, 1.0, 80.0), (0.5, 1.5, 80.0)), 2) == [
        "collision", "collision"]
    assert _fates(_capture_medium(0.0, (0.0, 1.0, 80.1), (0.5, 1.5, 80.0)), 2) == [
        "received", "collision"]


def test_capture_against_interference_summed_in_power() -> None:
    # three frames: 1 at 100 dB, 2 and 3 at 96 dB each, both on air during 1's reception at
    # once: 2 + 3 sum to 96 + 10 log10 2 = 99.01 dB, SIR 0.99 dB < 3 dB: all three lost
    # (pairwise, 1 would beat each by 4 dB)
    med = _capture_medium(3.0, (0.0, 1.0, 100.0), (0.2, 1.2, 96.0), (0.4, 1.4, 96.0))
    assert _fates(med, 3) == ["collision", "collision", "collision"]
    # the same interferers one after the other (2 over [0.1, 0.5], 3 over [0.5, 0.9]): the
    # worst instant has one 96 dB frame, SIR 4 dB >= 3 dB: 1 is captured
    med = _capture_medium(3.0, (0.0, 1.0, 100.0), (0.1, 0.5, 96.0), (0.5, 0.9, 96.0))
    assert _fates(med, 3) == ["received", "collision", "collision"]
    # no capture: any overlap loses, however weak
    med = _capture_medium(None, (0.0, 1.0, 100.0), (0.99, 1.5, 10.0))
    assert _fates(med, 2) == ["collision", "collision"]


def _core(positions: dict[int, tuple[float, float]], edges: tuple[tuple[int, int], ...],
          **over: Any) -> NetworkCore:
    from cpf.messages import TopologyAnnouncement

    # SL 200 dB: SNR > 40 dB at a few km, p_loss = 0: only the medium drops
    raw = {**SONAR, "source_level_db": 200.0, "bitrate": 512.0, "frame_bits": 256, **over}
    link = build_link_model(parse({"acoustic": raw}), 1, v_L=1.0)
    ann = TopologyAnnouncement(version=1, t_effective=0.0, ids=IDS, edges=edges, h=10.0,
                               kc=None, Kc=(0.1, 0.1, 0.1), rho=0.5)
    core = NetworkCore(ids=IDS, t0=0.0, t_end=100.0, h=10.0, topology=ann, link=link,
                       first_sends={1: 0.0, 2: 0.0, 3: 0.0})
    for vid, xy in positions.items():
        core.set_position(vid, xy)
    return core


def _events(out: list[tuple[int, Delivery | None, NetEvent]]) -> dict[tuple[int, int], str]:
    return {(ev.src, ev.dst): ev.reason or "delivered" for _d, _dl, ev in out}


@pytest.mark.parametrize(("t2", "fate"), [(1.2, "half-duplex"), (1.5 - 1e-3, "half-duplex"),
                                          (0.5 + 1e-3, "half-duplex"), (1.5, "delivered"),
                                          (0.5, "delivered"), (0.3, "delivered")])
def test_half_duplex_with_constructed_timings(t2: float, fate: str) -> None:
    # 1 and 2 are 1500 m apart (1 s of flight); a frame is 256 / 512 = 0.5 s long.
    # 1 sends at 0: heard at 2 over [1.0, 1.5].  2 sends at t2, on air over [t2, t2 + 0.5]:
    # 1->2 is lost iff the two overlap, t2 in (0.5, 1.5) (touching is no overlap).
    # 2's frame is heard at 1 over [t2 + 1, t2 + 1.5], after 1's own [0, 0.5]: received.
    core = _core({1: (0.0, 0.0), 2: (1500.0, 0.0), 3: (0.0, 3000.0)}, ((1, 2), (2, 1)))
    assert core.route(Transmission(1, 0, 0.0, 1.0)) == []  # held on air
    assert core.settle(t2 - 1e-6) == []  # 2 may still send before 1.5: not judged yet
    assert core.route(Transmission(2, 0, t2, 2.0)) == []
    got = _events(core.settle(math.inf))
    assert got == {(1, 2): fate, (2, 1): "delivered"}


def _collision_core(**over: Any) -> NetworkCore:
    # receiver 3 at the origin; 1 at 1500 m (1 s), 2 at 750 m (0.5 s) on the same side
    return _core({1: (1500.0, 0.0), 2: (750.0, 0.0), 3: (0.0, 0.0)}, ((1, 3), (2, 3)), **over)


def test_collision_with_constructed_timings() -> None:
    core = _collision_core()
    core.route(Transmission(1, 0, 0.0, 1.0))   # at 3 over [1.0, 1.5]
    core.route(Transmission(2, 0, 0.7, 2.0))   # at 3 over [1.2, 1.7]: overlaps
    got = _events(core.settle(math.inf))
    assert got == {(1, 3): "collision", (2, 3): "collision"}
    core = _collision_core()
    core.route(Transmission(1, 0, 0.0, 1.0))   # at 3 over [1.0, 1.5]
    core.route(Transmission(2, 0, 1.0, 2.0))   # at 3 over [1.5, 2.0]: touches only
    assert _events(core.settle(math.inf)) == {(1, 3): "delivered", (2, 3): "delivered"}
    # the interferer need not be a neighbour: 2 -> 3 is not an edge, its frame still collides
    core = _core({1: (1500.0, 0.0), 2: (750.0, 0.0), 3: (0.0, 0.0)}, ((1, 3),))
    core.route(Transmission(1, 0, 0.0, 1.0))
    assert core.route(Transmission(2, 0, 0.7, 2.0)) == []
    assert _events(core.settle(math.inf)) == {(1, 3): "collision"}


def test_three_frames_chained_overlaps_and_a_queued_own_frame() -> None:
    # 1 (1500 m, 1 s of flight) and 2 (750 m, 0.5 s) heard at 3; frames last 0.5 s.
    # At 3: 1/0 (sent at 0) over [1.0, 1.5], 2/0 (0.9) over [1.4, 1.9], 1/1 (0.85, 1's
    # modem free since 0.5) over [1.85, 2.35]: 1/0 overlaps 2/0, 2/0 overlaps 1/1, 1/0
    # and 1/1 do not -- a chain: all three are lost
    core = _collision_core()
    core.route(Transmission(1, 0, 0.0, 1.0))
    core.route(Transmission(2, 0, 0.9, 2.0))
    core.route(Transmission(1, 1, 0.85, 3.0))
    evs = core.settle(math.inf)
    got = {(ev.src, ev.tx_seq): ev.reason for _d, _dl, ev in evs}
    assert got == {(1, 0): "collision", (2, 0): "collision", (1, 1): "collision"}
    # 3 itself sends twice at 0.2: its modem puts the second frame on air over [0.7, 1.2]
    # (FIFO after [0.2, 0.7]); 1's frame heard over [1.0, 1.5] meets the queued one
    core = _collision_core()
    core.route(Transmission(3, 0, 0.2, 0.0))
    core.route(Transmission(3, 1, 0.2, 0.0))
    core.route(Transmission(1, 0, 0.0, 1.0))
    assert _events(core.settle(math.inf)) == {(1, 3): "half-duplex"}
    # only the first of 3's frames: it ends at 0.7, before 1's reception starts: received
    core = _collision_core()
    core.route(Transmission(3, 0, 0.2, 0.0))
    core.route(Transmission(1, 0, 0.0, 1.0))
    assert _events(core.settle(math.inf)) == {(1, 3): "delivered"}


def test_capture_threshold() -> None:
    # received levels at 3: 2 (750 m) is louder than 1 (1500 m) by
    # 15 log10(2) + 6.10481 * 0.75 = 4.51545 + 4.57861 = 9.0941 dB (Thorp at 25 kHz)
    for capture, fate in ((9.0, {(1, 3): "collision", (2, 3): "delivered"}),
                          (9.2, {(1, 3): "collision", (2, 3): "collision"})):
        core = _collision_core(capture_db=capture)
        core.route(Transmission(1, 0, 0.0, 1.0))
        core.route(Transmission(2, 0, 0.7, 2.0))
        assert _events(core.settle(math.inf)) == fate, capture


def test_settle_waits_for_the_horizon_and_deliveries_keep_their_instants() -> None:
    core = _collision_core()
    core.route(Transmission(1, 0, 0.0, 1.0))   # rx_end 1.5 at 3
    assert core.next_due() == 1.5
    assert core.settle(1.4) == []
    ((dst, dl, ev),) = core.settle(1.5)
    assert dst == 3 and isinstance(dl, Delivery) and dl.t_deliver == 1.5
    assert ev.outcome is Outcome.DELIVERED and ev.range_m == 1500.0 and ev.delay == 1.5
    assert core.take(3) == [dl]


# --------------------------------------------------------------------------- net events
def test_net_event_acoustic_fields_round_trip_and_bounds() -> None:
    ev = NetEvent(seq=3, src=1, dst=2, tx_seq=4, t_send=10.0, outcome=Outcome.DROPPED,
                  reason="frame-error", range_m=40.0, snr_db=-3.25, p_loss=0.375)
    assert decode_net_event(encode_net_event(ev)) == ev
    plain = NetEvent(seq=3, src=1, dst=2, tx_seq=4, t_send=10.0, outcome=Outcome.DELIVERED,
                     t_deliver=10.5, delay=0.5)
    raw = encode_net_event(plain)
    assert b"range_m" not in raw and decode_net_event(raw) == plain
    from cpf.errors import MessageError

    for field, bad in (("range_m", -1.0), ("p_loss", 1.5), ("snr_db", 1e10)):
        text = raw.decode().replace('"reason":null', f'"reason":null,"{field}":{bad}')
        with pytest.raises(MessageError, match=field):
            decode_net_event(text)


@pytest.mark.parametrize("distance", [4e4, MAX_RANGE_M])
def test_any_snr_the_model_produces_survives_the_decoder(distance: float) -> None:
    # the worst link the schema accepts: 1 MHz carrier (Thorp 318.9 dB/km), spherical
    # spreading, SL 50 dB, NL 140 dB in 1 MHz: at 40 km SNR ~ -1.3e4 dB, at 1e9 m ~ -3.2e8
    raw = {"model": "sonar", "frequency_khz": 1000.0, "bandwidth_hz": 1e6, "bitrate": 1e6,
           "frame_bits": 1, "source_level_db": 50.0, "spreading": 2.0,
           "noise_level_db": 140.0}
    m = build_link_model(parse({"acoustic": raw}), 1, v_L=1.0)
    a, b = (0.0, 0.0), (distance, 0.0)
    tx = Transmission(1, 0, 0.0, 0.0)
    m.transmit(tx, {1: a, 2: b, 3: None})
    (dec,) = m.decide(1, 2, tx, LinkContext(a, b))
    # Eb/N0 -> 0: BER -> 0.5, a one-bit frame is lost with probability 1 - 0.5^1
    assert dec.snr_db is not None and dec.snr_db < -1e4 and dec.p_loss == 0.5
    ev = NetEvent(seq=0, src=1, dst=2, tx_seq=0, t_send=0.0, outcome=Outcome.DROPPED,
                  reason=dec.reason, range_m=dec.range_m, snr_db=dec.snr_db,
                  p_loss=dec.p_loss)
    assert decode_net_event(encode_net_event(ev)) == ev  # the logger keeps it


# --------------------------------------------------------------------------- lockstep
def _records(text: str) -> list[Record]:
    fleet = build_fleet(parse_scenario(text))
    out: list[Record] = []
    run_lockstep(fleet.make_agents(), fleet.make_core(), out.append)
    return out


def _net(records: list[Record]) -> list[NetEvent]:
    return [r.payload for r in records if isinstance(r.payload, NetEvent)]


SONAR_TEXT = (SCENARIOS / "paper-sonar.toml").read_text()


def test_paper_sonar_loses_updates_on_the_long_edge_only() -> None:
    evs = _net(_records(SONAR_TEXT))
    assert all(ev.range_m is not None and ev.snr_db is not None and ev.p_loss is not None
               for ev in evs)
    far = [ev for ev in evs if (ev.src, ev.dst) == (1, 3)]
    near = [ev for ev in evs if (ev.src, ev.dst) != (1, 3)]
    assert max(float(ev.range_m or 0.0) for ev in far) > 39.0  # across the U: 60 - 20 m
    assert any(ev.reason == "frame-error" for ev in far)
    assert all(ev.outcome is Outcome.DELIVERED for ev in near)
    # once the formation has spread out (t >= 30 s) the 40 m edge is the weakest
    assert min(float(ev.snr_db or 0.0) for ev in near) > max(
        float(ev.snr_db or 0.0) for ev in far if ev.t_send >= 30.0)


def test_same_seed_same_trace_other_seed_other_drops() -> None:
    a, b = _records(SONAR_TEXT), _records(SONAR_TEXT)
    assert a == b
    c = _records(SONAR_TEXT.replace("seed = 1", "seed = 3", 1))
    lost = [[ev.tx_seq for ev in _net(r) if ev.outcome is Outcome.DROPPED] for r in (a, c)]
    assert lost[0] != lost[1]


@pytest.mark.slow
def test_empirical_loss_of_a_long_lockstep_run_matches_mean_p_loss() -> None:
    # 3000 s at h = 10 s: 300 frames on the 40 m edge with p_loss ~0.22, 600 near-certain
    text = SONAR_TEXT.replace("duration = 300.0", "duration = 3000.0", 1)
    evs = [ev for ev in _net(_records(text)) if ev.p_loss is not None]
    assert len(evs) >= 900
    assert {ev.reason for ev in evs} <= {None, "frame-error"}  # TDMA: no half-duplex, collision
    lost = sum(ev.reason == "frame-error" for ev in evs)
    mean_p = sum(ev.p_loss for ev in evs if ev.p_loss is not None) / len(evs)
    # each frame is lost independently with its own p_loss: the count is Poisson-binomial,
    # whose variance is below the binomial's with the mean p, so the binomial test is
    # conservative; two-sided, rejected below 1e-3
    res = stats.binomtest(lost, len(evs), mean_p)
    assert res.pvalue > 1e-3, (lost, len(evs), mean_p)
    assert lost > 20  # the test has power: tens of losses


def test_no_tdma_means_half_duplex_everywhere() -> None:
    # without TDMA every vessel sends at t_k: each frame reaches its receiver (20-40 m,
    # < 27 ms of flight) while the receiver's own 0.1 s frame is on air: nothing arrives
    text = re.sub(r"^\[network\.tdma\].*?^order = \[1, 2, 3\]\n", "", SONAR_TEXT,
                  flags=re.S | re.M)
    assert "tdma" not in text.split("\n[network]\n")[1]
    text = text.replace("duration = 300.0", "duration = 50.0", 1)
    evs = _net(_records(text))
    # (a frame already lost to bit errors keeps that reason: "frame-error" comes first)
    assert evs and {ev.reason for ev in evs} <= {"half-duplex", "frame-error"}
    assert sum(ev.reason == "half-duplex" for ev in evs) > len(evs) // 2
