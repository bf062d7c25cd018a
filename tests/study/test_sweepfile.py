"""The sweep file: schema, dotted paths, grid x replicates, every point validated up front."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from cpf.study.sweepfile import (
    SweepError,
    SweepSpec,
    grid,
    parse_dotted,
    parse_sweep,
    plan_points,
    set_dotted,
    to_toml,
)

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "scenarios" / "paper.toml"


def sweep(tmp_path: Path, body: str, base: Path = PAPER) -> Path:
    p = tmp_path / "s.toml"
    p.write_text(f'schema = 1\nbase = "{base}"\n{body}')
    return p


def parse(p: Path) -> SweepSpec:
    return parse_sweep(p.read_text(), str(p))


def test_grid_is_the_product_first_axis_slowest_and_replicates_shift_the_seed(
        tmp_path: Path) -> None:
    spec = parse(sweep(tmp_path, """
replicates = 2
[set]
"network.loss.model" = "bernoulli"
[[axes]]
field = "network.loss.p"
values = [0.0, 0.25]
[[axes]]
field = "time.h"
values = [5.0, 10.0, 20.0]
"""))
    assert spec.axis_fields == ("network.loss.p", "time.h")
    g = grid(spec)
    assert [dict(v)["time.h"] for v in g] == [5.0, 10.0, 20.0] * 2
    assert [dict(v)["network.loss.p"] for v in g] == [0.0] * 3 + [0.25] * 3
    runs = plan_points(spec)
    assert len(runs) == 12
    base_seed = tomllib.loads(PAPER.read_text())["seed"]
    assert [r.seed for r in runs[:2]] == [base_seed, base_seed + 1]
    assert [r.replicate for r in runs[:4]] == [0, 1, 0, 1]
    scn = runs[5].scenario  # point 2 (p 0, h 20), replicate 1
    assert scn.time.h == 20.0 and scn.seed == base_seed + 1
    assert scn.network.default.loss.p == 0.0
    assert len({r.run_id for r in runs}) == 12


def test_zipped_axis_sets_fields_together(tmp_path: Path) -> None:
    spec = parse(sweep(tmp_path, """
[[axes]]
fields = ["time.h", "time.dt"]
values = [[5.0, 0.05], [20.0, 0.1]]
"""))
    runs = plan_points(spec)
    assert [(r.scenario.time.h, r.scenario.time.dt) for r in runs] == [(5.0, 0.05), (20.0, 0.1)]


@pytest.mark.parametrize(("body", "field", "needle"), [
    ("schema2 = 1", "schema2", "unknown key"),
    ("replicates = 0", "replicates", "in [1, 10000]"),
    ("replicates = true", "replicates", "integer"),
    ("[[axes]]\nvalues = [1.0]", "axes[0].field", "exactly one"),
    ("[[axes]]\nfield = \"time.h\"\nvalues = []", "axes[0].values", "non-empty"),
    ("[[axes]]\nfield = \"time.h\"\nvalues = [5.0, 5.0]", "axes[0].values[1]",
     "duplicate"),
    ("[[axes]]\nfield = \"time..h\"\nvalues = [5.0]", "axes[0].field", "dotted path"),
    ("[[axes]]\nfield = \"seed\"\nvalues = [1, 2]", "axes[0].field", "replicates"),
    ("[[axes]]\nfields = [\"time.h\", \"time.dt\"]\nvalues = [[5.0]]", "axes[0].values[0]",
     "2 values"),
    ("[set]\n\"time.h\" = 5.0\n[[axes]]\nfield = \"time.h\"\nvalues = [5.0]", "axes[0].field",
     "overlaps"),
    ("[[axes]]\nfield = \"time\"\nvalues = [1]\n[[axes]]\nfield = \"time.h\"\nvalues = [2]",
     "axes[1].field", "overlaps"),
])
def test_sweep_file_errors_name_the_field(tmp_path: Path, body: str, field: str,
                                          needle: str) -> None:
    with pytest.raises(SweepError) as ei:
        parse(sweep(tmp_path, body))
    assert ei.value.field == field
    assert needle in ei.value.message


def test_missing_schema_and_bad_base(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_text('base = "x.toml"\n')
    with pytest.raises(SweepError) as ei:
        parse(p)
    assert ei.value.field == "schema"
    p.write_text('schema = 1\nbase = "nope.toml"\n')
    with pytest.raises(SweepError) as ei:
        parse(p)
    assert ei.value.field == "base (nope.toml) <file>"


def test_invalid_point_is_refused_up_front_with_its_scenario_field(tmp_path: Path) -> None:
    spec = parse(sweep(tmp_path, """
[[axes]]
field = "time.h"
values = [10.0, -1.0]
"""))
    with pytest.raises(SweepError) as ei:
        plan_points(spec)
    assert ei.value.field == "point 1 (time.h = -1.0) replicate 0: time.h"
    assert "> 0" in ei.value.message
    spec = parse(sweep(tmp_path, """
[[axes]]
field = "topology.family"
values = ["ring", "wheel"]
"""))
    with pytest.raises(SweepError) as ei:
        plan_points(spec)
    assert ei.value.field.startswith("point 1 (topology.family = 'wheel') replicate 0: topology")


def test_dotted_paths_create_tables_and_index_arrays() -> None:
    assert parse_dotted("vehicles[2].heading_deg", "f") == ("vehicles", 2, "heading_deg")
    doc: dict[str, object] = {"vehicles": [{"id": 1}, {"id": 2}], "time": {"h": 1.0}}
    set_dotted(doc, "network.loss.p", 0.5, "f")
    set_dotted(doc, "vehicles[1].heading_deg", 30.0, "f")
    assert doc["network"] == {"loss": {"p": 0.5}}
    assert doc["vehicles"] == [{"id": 1}, {"id": 2, "heading_deg": 30.0}]
    with pytest.raises(SweepError, match="no index 5"):
        set_dotted(doc, "vehicles[5].id", 3, "f")
    with pytest.raises(SweepError, match="not a table"):
        set_dotted(doc, "time.h.x", 3, "f")


def test_to_toml_round_trips() -> None:
    doc = {"a": 1, "b": -2.5e-7, "c": "q\"uo\\te\n\x7f é", "d": [1, [2.0, 3.0], {"x": True}],
           "e": {"f": {"g": [{"h": 1}, {"h": 2}]}, "empty": {}}, "inf": float("inf"),
           "big": 1e300}
    assert tomllib.loads(to_toml(doc)) == doc
    paper = tomllib.loads(PAPER.read_text())
    assert tomllib.loads(to_toml(paper)) == paper
