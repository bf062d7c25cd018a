"""Foxglove channels of a trace (cpf.foxglove): every derived message validates against
Foxglove's published JSON schemas (npm @foxglove/schemas 2.1.0, shipped in
cpf/foxglove_schemas/), carries the sample's simulated time, and shows what the telemetry
says (pose, heading, position on the map)."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader
from numpy.testing import assert_allclose

from cpf.commands import Summary, simulate
from cpf.fleet import build_fleet
from cpf.foxglove import (
    DEFAULT_ORIGIN,
    EARTH_RADIUS_M,
    SCENE_TOPIC,
    SCHEMA_NAMES,
    schema_text,
)
from cpf.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
SCHEMA_DIR = ROOT / "cpf" / "foxglove_schemas"


@pytest.fixture(scope="module")
def leader6_trace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("fox") / "leader6.mcap"
    simulate(build_fleet(load_scenario(ROOT / "scenarios" / "leader6.toml")), out,
             progress=None, summary=Summary())
    return out


def _messages(path: Path) -> list[tuple[str, str, bytes, int, bytes, str, str]]:
    with open(path, "rb") as f:
        return [(ch.topic, s.name if s else "", s.data if s else b"", m.log_time, m.data,
                 s.encoding if s else "", ch.message_encoding)
                for s, ch, m in make_reader(f).iter_messages(log_time_order=True)]


def test_the_shipped_schemas_are_foxgloves_unchanged() -> None:
    """The README's checksums (taken from the npm package's export) still hold."""
    readme = (SCHEMA_DIR / "README.md").read_text()
    for name in SCHEMA_NAMES:
        digest = hashlib.sha256((SCHEMA_DIR / f"{name}.json").read_bytes()).hexdigest()
        assert f"{digest}  {name}.json" in readme
        schema = json.loads(schema_text(name))
        assert schema["title"] == name
        jsonschema.Draft202012Validator.check_schema(schema)


def test_every_derived_message_validates_against_foxglove_schemas(paper_trace: Path) -> None:
    msgs = _messages(paper_trace)  # cpf simulate scenarios/paper.toml (conftest)
    fox = [m for m in msgs if m[0].startswith("/foxglove/")]
    validators = {n: jsonschema.Draft202012Validator(json.loads(schema_text(n)))
                  for n in SCHEMA_NAMES}
    seen = set()
    for topic, schema, data, log_ns, payload, enc, msg_enc in fox:
        assert schema in SCHEMA_NAMES and data == schema_text(schema)
        assert (enc, msg_enc) == ("jsonschema", "json")
        obj = json.loads(payload)
        errors = list(validators[schema].iter_errors(obj))
        assert errors == [], (topic, errors[0].message)
        seen.add(schema)
        # the simulated time of the sample, in the message and as its log_time
        stamps = ([e["timestamp"] for e in obj["entities"]] if schema.endswith("SceneUpdate")
                  else [obj["timestamp"]])
        assert all(s["sec"] * 10**9 + s["nsec"] == log_ns for s in stamps)
    assert seen == set(SCHEMA_NAMES)
    # one of each per telemetry sample of each vessel, plus the paths' scene
    n_states = sum(1 for m in msgs if m[0].endswith("/state"))
    assert sum(1 for m in fox if m[0].endswith("/pose")) == n_states
    assert sum(1 for m in fox if m[0] == SCENE_TOPIC) == n_states + 1


def test_the_validation_can_fail(paper_trace: Path) -> None:
    """The schemas are strict enough to refuse what Foxglove would not draw."""
    msgs = _messages(paper_trace)
    pose = next(json.loads(m[4]) for m in msgs if m[0].endswith("/pose"))
    v = jsonschema.Draft202012Validator(json.loads(schema_text("foxglove.PoseInFrame")))
    bad = dict(pose)
    del bad["frame_id"]
    assert list(v.iter_errors(bad))
    bad = {**pose, "timestamp": {"sec": -1, "nsec": 0}}
    assert list(v.iter_errors(bad))


def test_poses_and_map_positions_are_the_telemetry(paper_trace: Path) -> None:
    msgs = _messages(paper_trace)
    states = {(m[0].split("/")[3], m[3]): json.loads(m[4]) for m in msgs
              if m[0].endswith("/state")}
    lat0, lon0 = DEFAULT_ORIGIN
    for topic, _s, _d, log_ns, payload, _e, _m in msgs:
        if not topic.startswith("/foxglove/vehicle/"):
            continue
        vid = topic.split("/")[3]
        x, y, psi = states[(vid, log_ns)]["eta"]
        obj = json.loads(payload)
        if topic.endswith("/pose"):
            p, q = obj["pose"]["position"], obj["pose"]["orientation"]
            assert (p["x"], p["y"], p["z"]) == (x, y, 0.0)
            # yaw about z: q = (0, 0, sin(psi/2), cos(psi/2)), the angle modulo 2 pi;
            # 1e-12 rad: double rounding of sin, cos and atan2
            yaw = 2 * math.atan2(q["z"], q["w"])
            assert abs(math.remainder(yaw - psi, 2 * math.pi)) < 1e-12
            assert (q["x"], q["y"]) == (0.0, 0.0)
            assert_allclose(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2, 1.0,
                            atol=1e-15)
        else:
            # the local tangent plane inverted: y = R dlat, x = R cos(lat0) dlon; the
            # round trip through degrees keeps ~1e-9 m
            assert_allclose(math.radians(obj["latitude"] - lat0) * EARTH_RADIUS_M, y,
                            atol=1e-6)
            assert_allclose(math.radians(obj["longitude"] - lon0) * EARTH_RADIUS_M
                            * math.cos(math.radians(lat0)), x, atol=1e-6)


def test_the_paths_are_drawn_once_and_virtual_vehicles_have_no_pose(
    leader6_trace: Path,
) -> None:
    msgs = _messages(leader6_trace)  # vehicle 1 is a virtual leader
    topics = {m[0] for m in msgs}
    assert "/foxglove/vehicle/1/pose" not in topics and "/foxglove/vehicle/2/pose" in topics
    scenes = [json.loads(m[4]) for m in msgs if m[0] == SCENE_TOPIC]
    paths = [s for s in scenes if s["entities"][0]["id"].startswith("path-")]
    assert len(paths) == 1
    ids = [e["id"] for e in paths[0]["entities"]]
    assert ids == [f"path-{k}" for k in range(2, 7)]
    first = paths[0]["entities"][0]["lines"][0]["points"][0]
    assert (first["x"], first["y"]) == (-50.0, 20.0)  # scenarios/leader6.toml: paths.line1


@pytest.mark.parametrize("name", SCHEMA_NAMES)
def test_schema_names_are_the_well_known_ones(name: str) -> None:
    assert name.startswith("foxglove.") and (SCHEMA_DIR / f"{name}.json").is_file()


def test_no_foxglove_drops_exactly_the_derived_channels(tmp_path: Path, paper_trace: Path,
                                                        paper_scenario_path: Path) -> None:
    """``cpf simulate --no-foxglove``: the same trace without the /foxglove/ channels and
    their schemas; every other channel holds the same messages, byte for byte."""
    from cpf.cli import main

    out = tmp_path / "plain.mcap"
    assert main(["simulate", str(paper_scenario_path), "--out", str(out), "-q",
                 "--no-foxglove"]) == 0
    full, plain = _messages(paper_trace), _messages(out)
    derived = [m for m in full if m[0].startswith("/foxglove/")]
    assert {m[0] for m in derived} == {SCENE_TOPIC} | {
        f"/foxglove/vehicle/{i}/{leaf}" for i in (1, 2, 3) for leaf in ("pose", "location")}
    assert [m for m in full if not m[0].startswith("/foxglove/")] == plain
    assert not any(m[0].startswith("/foxglove/") or m[1].startswith("foxglove.")
                   for m in plain)
    with open(out, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert not any(s.name.startswith("foxglove.") for s in summary.schemas.values())


@pytest.mark.parametrize(
    ("x", "y", "psi", "meta"),
    [
        (-9.0, 61.0, 0.0, (("t", "0.0"), ("pf_error", "1.0"), ("xi", "-9.0"), ("chi", "-9.0"))),
        (-0.0, 1e-300, -math.pi, (("t", "1e-05"), ("pf_error", "None"), ("xi", "nan"),
                                  ("chi", 'a "quoted" \\ \u00e9 value'))),
        (123456.789, -2.5, 3 * math.pi + 0.1, (("t", "1e+20"),)),
        (5e-324, -1.7e308, 1e-17, ()),
    ],
)
def test_hand_encoding_is_json_dumps_of_the_objects(x: float, y: float, psi: float,
                                                   meta: tuple[tuple[str, str], ...]) -> None:
    """derive's hand-written JSON = json.dumps(separators=(",", ":")) of sample_objects,
    byte for byte (the trace's content must not depend on the encoder)."""
    from cpf.foxglove import FoxgloveChannels

    fx = FoxgloveChannels()
    for vid, t_ns in ((3, 0), (12, 1_234_567_890_123), (1, 999_999_999)):
        got = list(fx._encode(t_ns, vid, x, y, psi, meta))
        want = [(topic, schema, json.dumps(obj, separators=(",", ":"),
                                           allow_nan=False).encode())
                for topic, schema, obj in fx.sample_objects(t_ns, vid, x, y, psi, meta)]
        assert got == want
