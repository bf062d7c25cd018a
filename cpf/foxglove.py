"""Channels that Foxglove's 3D and Map panels draw, derived from the telemetry as a trace is
written (JSON-encoded, with Foxglove's well-known JSON schemas).

For every telemetry sample of a real vehicle i (``cpf/F/vehicle/i/state``) the writer adds:

* ``/foxglove/scene``: a ``foxglove.SceneUpdate`` with the entity ``vehicle-i`` -- an arrow
  at the vessel's pose (heading psi) and its id as a label, with t, pf_error, xi and chi
  as metadata -- replacing the previous one; the desired paths are one more
  ``SceneUpdate`` (entities ``path-i``, line strips) at the first sample;
* ``/foxglove/vehicle/i/pose``: a ``foxglove.PoseInFrame``;
* ``/foxglove/vehicle/i/location``: a ``foxglove.LocationFix`` for the Map panel, the
  local plane (x east, y north, m) placed on the WGS-84 sphere at ``origin`` (latitude,
  longitude in degrees) by the local tangent-plane approximation (error below 1e-6
  relative over a few km).

The frame is ``world`` (x east, y north, z up); the pose's orientation is the yaw psi
about z, ``(0, 0, sin(psi/2), cos(psi/2))``.  Time: every message carries the simulated
time t of its sample, both in its ``timestamp`` (``sec``/``nsec``) and as its MCAP
``log_time`` (ns), as for every channel of a cpf trace; Foxglove shows ``log_time`` as a
date, so t = 0 s appears as 1970-01-01 00:00:00 UTC and t = 300 s as 00:05:00.  In a
fleet trace ``publish_time`` is the wall-clock time at which the logger received the
sample (ns since the epoch).

The schemas are Foxglove's own, copied unchanged from the npm package
``@foxglove/schemas`` 2.1.0 (MIT licence, see ``cpf/foxglove_schemas/README.md``);
the tests validate every derived message against them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from json.encoder import encode_basestring_ascii
from typing import Any

from cpf.agent import Telemetry
from cpf.errors import MessageError
from cpf.messages import KeyKind, parse_key

SCENE_TOPIC = "/foxglove/scene"
FRAME = "world"
#: Mean radius of the WGS-84 ellipsoid, m (the local tangent plane's sphere).
EARTH_RADIUS_M = 6_371_008.8
#: The Map panel's origin of the local plane: latitude, longitude (deg) -- Lisbon, where
#: the paper's authors work; any origin gives the same picture.
DEFAULT_ORIGIN = (38.7369, -9.1427)
SCHEMA_NAMES = ("foxglove.SceneUpdate", "foxglove.PoseInFrame", "foxglove.LocationFix")

#: One derived message: (topic, schema name, JSON payload).
Derived = tuple[str, str, bytes]


def schema_text(name: str) -> bytes:
    """Foxglove's JSON schema ``name`` (e.g. ``"foxglove.SceneUpdate"``) as shipped here."""
    if name not in SCHEMA_NAMES:
        raise KeyError(name)
    return (resources.files("cpf") / "foxglove_schemas" / f"{name}.json").read_bytes()


def _time(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _pose(x: float, y: float, psi: float) -> dict[str, Any]:
    return {"position": {"x": x, "y": y, "z": 0.0},
            "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(psi / 2),
                            "w": math.cos(psi / 2)}}


_COLORS = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
           (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
           (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))


def _color(vid: int, alpha: float = 1.0) -> dict[str, float]:
    r, g, b = _COLORS[(vid - 1) % len(_COLORS)]
    return {"r": r, "g": g, "b": b, "a": alpha}


def _entity(t_ns: int, eid: str, **parts: Any) -> dict[str, Any]:
    out: dict[str, Any] = {
        "timestamp": _time(t_ns), "frame_id": FRAME, "id": eid,
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts",
                 "models"):
        out[kind] = parts.get(kind, [])
    if "metadata" in parts:
        out["metadata"] = parts["metadata"]
    return out


def _dumps(obj: Mapping[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def sample_of(tm: Telemetry) -> dict[str, Any]:
    """What :meth:`FoxgloveChannels.derive` reads of a telemetry sample the simulator
    produced, as decoding its encoding would give it (its numbers are floats, which
    round-trip through JSON exactly): the ``sample`` that spares the derivation a
    decode.  Not for a received sample: a number sent as an integer would be given as
    its float, so the logger passes the JSON object it decoded instead
    (:func:`cpf.messages.decode_telemetry_obj`)."""
    return {"id": tm.vehicle_id, "t": tm.t, "pf_error": tm.pf_error,
            "eta": None if tm.eta is None else list(tm.eta), "xi": tm.xi, "chi": tm.chi}


@lru_cache(maxsize=1024)
def _vehicle_parts(vid: int) -> tuple[str, str, str]:
    """The constant JSON text around one vessel's scene entity: (start of the entity up
    to its timestamp, after the arrow's pose up to the label's pose, after the label's
    pose up to the metadata)."""
    color = json.dumps(_color(vid), separators=(",", ":"))
    return ('{"deletions":[],"entities":[{"timestamp":',
            ',"shaft_length":3.0,"shaft_diameter":0.8,"head_length":1.5,'
            f'"head_diameter":1.8,"color":{color}}}],"cubes":[],"spheres":[],'
            '"cylinders":[],"lines":[],"triangles":[],"texts":[{"pose":',
            f',"billboard":true,"font_size":14.0,"scale_invariant":true,"color":{color},'
            f'"text":{json.dumps(str(vid))}}}],"models":[]}}]}}')


@lru_cache(maxsize=4096)
def _is_state_key(topic: str) -> bool:
    """Whether ``topic`` is a vehicle's telemetry key (cached: a trace has few topics)."""
    if not topic.endswith("/state"):  # every telemetry key does (cpf.messages.Keys)
        return False
    try:
        return parse_key(topic).kind is KeyKind.STATE
    except MessageError:
        return False
_COVARIANCE = "[" + ",".join(["0.0"] * 9) + "]"


@dataclass(frozen=True)
class FoxgloveChannels:
    """Derives the Foxglove channels of one trace (see the module docstring).

    Attributes:
        paths: desired path of each vehicle, ``{id: ((x, y), ...)}`` in m (drawn once).
        origin: (latitude, longitude) in degrees of the local plane's origin.
    """

    paths: Mapping[int, Sequence[tuple[float, float]]] = field(default_factory=dict)
    origin: tuple[float, float] = DEFAULT_ORIGIN
    #: path scenes already encoded, by timestamp (ns): see :meth:`prepare`
    _scenes: dict[int, bytes] = field(default_factory=dict, compare=False, repr=False)

    def prepare(self, t_ns: int) -> None:
        """Encode the path scene of a first telemetry sample at ``t_ns`` now (up to 2,000
        points a path: tens of milliseconds), so the logger does not spend that time
        when the run starts, while the whole fleet sends its first messages."""
        self.path_scene(t_ns)

    def latlon(self, x: float, y: float) -> tuple[float, float]:
        """(latitude, longitude) in degrees of the point (x east, y north) in m."""
        lat0, lon0 = self.origin
        lat = lat0 + math.degrees(y / EARTH_RADIUS_M)
        lon = lon0 + math.degrees(x / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        return lat, lon

    def path_scene(self, t_ns: int) -> bytes:
        """The ``SceneUpdate`` drawing the desired paths (entities ``path-i``)."""
        cached = self._scenes.get(t_ns)
        if cached is not None:
            return cached
        entities = [
            _entity(t_ns, f"path-{vid}", lines=[{
                "type": 0, "pose": _pose(0.0, 0.0, 0.0), "thickness": 0.5,
                "scale_invariant": False, "color": _color(vid, 0.5), "colors": [],
                "indices": [],
                "points": [{"x": float(x), "y": float(y), "z": 0.0} for x, y in pts],
            }])
            for vid, pts in sorted(self.paths.items())
        ]
        data = _dumps({"deletions": [], "entities": entities})
        if len(self._scenes) < 4:  # the first sample's instant; a few at most
            self._scenes[t_ns] = data
        return data

    def derive(self, topic: str, t_ns: int, data: bytes, *, first: bool,
               sample: Mapping[str, Any] | None = None) -> Iterator[Derived]:
        """The Foxglove messages of one message written on ``topic`` at ``t_ns``
        (nothing for messages other than a real vehicle's telemetry); ``first``: no
        telemetry was written before (the paths are drawn then).  ``sample``: ``data``
        as decoded JSON, when the caller has it (at least id, eta, t, pf_error, xi and
        chi; the simulator), saving a decode."""
        if not _is_state_key(topic):
            return
        try:
            obj = json.loads(data) if sample is None else sample
            vid = int(obj["id"])
            eta = obj.get("eta")
        except (ValueError, KeyError, TypeError):
            return  # a malformed sample (the logger records and counts those)
        if not (isinstance(eta, list) and len(eta) == 3):
            return  # a virtual vehicle has no pose
        x, y, psi = eta
        if not (isinstance(x, int | float) and isinstance(y, int | float)
                and isinstance(psi, int | float)
                and math.isfinite(x) and math.isfinite(y) and math.isfinite(psi)):
            return
        if first and self.paths:
            yield SCENE_TOPIC, "foxglove.SceneUpdate", self.path_scene(t_ns)
        get = obj.get
        yield from self._encode(t_ns, vid, float(x), float(y), float(psi),
                                (("t", str(get("t"))), ("pf_error", str(get("pf_error"))),
                                 ("xi", str(get("xi"))), ("chi", str(get("chi")))))

    def sample_objects(self, t_ns: int, vid: int, x: float, y: float, psi: float,
                       meta: Sequence[tuple[str, str]]) -> list[tuple[str, str, Any]]:
        """The messages of one vessel sample at ``t_ns`` as (topic, schema, object): the
        definition of what :meth:`derive` writes (it encodes the same objects directly,
        to the bytes of ``json.dumps(obj, separators=(",", ":"))``; the tests compare).
        ``meta``: (key, value) pairs shown with the entity (t, pf_error, xi, chi)."""
        arrow = {"pose": _pose(x, y, psi), "shaft_length": 3.0, "shaft_diameter": 0.8,
                 "head_length": 1.5, "head_diameter": 1.8, "color": _color(vid)}
        label = {"pose": _pose(x, y + 2.5, 0.0), "billboard": True, "font_size": 14.0,
                 "scale_invariant": True, "color": _color(vid), "text": str(vid)}
        scene = {"deletions": [],
                 "entities": [_entity(t_ns, f"vehicle-{vid}", arrows=[arrow], texts=[label],
                                      metadata=[{"key": k, "value": v} for k, v in meta])]}
        lat, lon = self.latlon(x, y)
        return [
            (SCENE_TOPIC, "foxglove.SceneUpdate", scene),
            (f"/foxglove/vehicle/{vid}/pose", "foxglove.PoseInFrame",
             {"timestamp": _time(t_ns), "frame_id": FRAME, "pose": _pose(x, y, psi)}),
            (f"/foxglove/vehicle/{vid}/location", "foxglove.LocationFix",
             {"timestamp": _time(t_ns), "frame_id": FRAME, "latitude": lat,
              "longitude": lon, "altitude": 0.0, "position_covariance": [0.0] * 9,
              "position_covariance_type": 0}),
        ]

    def _encode(self, t_ns: int, vid: int, x: float, y: float, psi: float,
                meta: Sequence[tuple[str, str]]) -> Iterator[Derived]:
        """:meth:`sample_objects`, JSON-encoded by hand (x, y, psi finite: floats are
        written by ``float.__repr__`` as :mod:`json` does)."""
        head, mid, tail = _vehicle_parts(vid)
        stamp = f'{{"sec":{t_ns // 1_000_000_000},"nsec":{t_ns % 1_000_000_000}}}'
        pose = (f'{{"position":{{"x":{x!r},"y":{y!r},"z":0.0}},"orientation":{{"x":0.0,'
                f'"y":0.0,"z":{math.sin(psi / 2)!r},"w":{math.cos(psi / 2)!r}}}}}')
        label = (f'{{"position":{{"x":{x!r},"y":{(y + 2.5)!r},"z":0.0}},"orientation":'
                 f'{{"x":0.0,"y":0.0,"z":{math.sin(0.0)!r},"w":{math.cos(0.0)!r}}}}}')
        meta_text = ",".join(
            f'{{"key":{encode_basestring_ascii(k)},"value":{encode_basestring_ascii(v)}}}'
            for k, v in meta)
        scene = (f'{head}{stamp},"frame_id":"{FRAME}","id":"vehicle-{vid}","lifetime":'
                 f'{{"sec":0,"nsec":0}},"frame_locked":false,"metadata":[{meta_text}],'
                 f'"arrows":[{{"pose":{pose}{mid}{label}{tail}')
        yield SCENE_TOPIC, "foxglove.SceneUpdate", scene.encode()
        yield (f"/foxglove/vehicle/{vid}/pose", "foxglove.PoseInFrame",
               f'{{"timestamp":{stamp},"frame_id":"{FRAME}","pose":{pose}}}'.encode())
        lat, lon = self.latlon(x, y)
        yield (f"/foxglove/vehicle/{vid}/location", "foxglove.LocationFix",
               (f'{{"timestamp":{stamp},"frame_id":"{FRAME}","latitude":{lat!r},'
                f'"longitude":{lon!r},"altitude":0.0,"position_covariance":{_COVARIANCE},'
                '"position_covariance_type":0}').encode())


def channels_for(scenario: Any, *, samples_per_m: float = 0.5) -> FoxgloveChannels:
    """The channels of a run of ``scenario`` (a :class:`cpf.scenario.Scenario`), with its
    desired paths sampled every ``1 / samples_per_m`` m (at most 2000 points a path)."""
    from cpf.errors import CpfError
    from cpf.fleet import build_path

    paths: dict[int, tuple[tuple[float, float], ...]] = {}
    for v in scenario.vehicles:
        if v.path is None:
            continue
        try:
            path, _rep = build_path(scenario.path(v.path))
        except CpfError:
            continue
        span = path.gamma_end - path.gamma_start
        n = int(min(2000, max(2, span * samples_per_m)))
        pts = []
        for k in range(n + 1):
            p = path.eval(path.gamma_start + span * k / n)
            pts.append((round(float(p[0]), 4), round(float(p[1]), 4)))
        paths[v.id] = tuple(pts)
    return FoxgloveChannels(paths=paths)
