"""docs/scenarios.md against the loader: every key the loader accepts is documented, and
every documented key is accepted (per table and per variant: a delay ``model``, a window
``kind``, a segment ``type``, a topology ``family``, a real or virtual vehicle).

How the loader's side is found: the key checks of :mod:`cpf.scenario` (``_check_keys``)
and :mod:`cpf.netspec` (``_keys``) are wrapped while a corpus of scenarios is loaded,
recording which table (its dotted path, normalised), which variant, and which keys were
allowed; every call site of those checks in the two modules (found in their source) must
have been reached by the corpus, so a new table or branch cannot slip past the test.
Topology tables are checked by :class:`cpf.graphs.GraphSpec`, whose per-family keys are
``("family", *_EXTRA[family])``.
"""

from __future__ import annotations

import ast
import inspect
import re
import sys
import tomllib
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest

import cpf.graphs as graphs
import cpf.netspec as netspec
import cpf.scenario as scenario
from cpf.errors import ScenarioError
from cpf.graphs import Family
from cpf.scenario import parse_scenario

REPO = Path(__file__).resolve().parents[2]
DOC = REPO / "docs" / "scenarios.md"
PAPER = (REPO / "scenarios" / "paper.toml").read_text(encoding="utf-8")

# --------------------------------------------------------------------------- the doc


def _heading_id(title: str) -> str | None:
    """``## `[time]``` -> "time"; ``## `[[vehicles]]``` -> "vehicles[]"; top level -> ""."""
    if title.strip() == "Top-level keys":
        return ""
    m = re.fullmatch(r"`(\[\[?)([^`\]]+)\]\]?`", title.strip())
    if m is None:
        return None
    return m.group(2) + ("[]" if m.group(1) == "[[" else "")


def parse_reference(text: str) -> dict[str, list[tuple[str, frozenset[str] | None]]]:
    """table id -> [(key, variants it applies to, or None for all)], from the doc's tables."""
    out: dict[str, list[tuple[str, frozenset[str] | None]]] = {}
    current: str | None = None
    header: list[str] | None = None
    for line in text.splitlines():
        if line.startswith("## "):
            current = _heading_id(line[3:])
            header = None
            if current is not None:
                assert current not in out, f"docs/scenarios.md: {line!r} appears twice"
                out[current] = []
            continue
        if current is None or not line.startswith("|"):
            header = None if not line.startswith("|") else header
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            header = cells
            continue
        if set(line) <= set("|- "):
            continue
        row = dict(zip(header, cells, strict=True))
        key = re.fullmatch(r"`([^`]+)`", row["key"])
        assert key is not None, f"docs/scenarios.md [{current}]: key cell {row['key']!r}"
        applies = row.get("applies to")
        variants = (None if applies in (None, "all")
                    else frozenset(re.findall(r"`([^`]+)`", applies)))
        out[current].append((key.group(1), variants))
    return out


REFERENCE = parse_reference(DOC.read_text(encoding="utf-8"))


def documented(table: str, variant: str | None) -> set[str]:
    rows = REFERENCE.get(table)
    assert rows is not None, f"docs/scenarios.md documents no table {table!r}"
    return {k for k, vs in rows if vs is None or variant is None or variant in vs}


# --------------------------------------------------------------------------- the loader


def normalise(where: str) -> str:
    """A key check's dotted path -> the doc's table id."""
    w = re.sub(r"\[\d+\]", "[]", where)
    w = re.sub(r'^network\.edges\["[^"]*"\]', 'network.edges."J->I"', w)
    w = re.sub(r'^network\.edges\."J->I"\.', "network.", w)  # sub-tables as [network.*]
    w = re.sub(r"^paths\.[^.]+", "paths.NAME", w)
    return w


def variant_of(table: str, tbl: Mapping[str, Any]) -> str | None:
    """The variant of a table whose allowed keys depend on it (None: they do not)."""
    if table in ("network.delay", "network.loss"):
        return str(tbl["model"])
    if table == "network.acoustic":
        return str(tbl.get("model", "range"))
    if table == "network.windows[]":
        return str(tbl["kind"])
    if table == "paths.NAME.segments[]":
        return str(tbl["type"])
    if table == "paths.NAME":
        return "preset" if "preset" in tbl else "segments"
    if table == "vehicles[]":
        return "virtual" if tbl.get("preset") == scenario.VIRTUAL_PRESET else "real"
    return None


Seen = dict[tuple[str, str | None], set[str]]


def _recording(fn: Callable[..., None], seen: Seen, sites: set[tuple[str, int]],
               where_arg: int) -> Callable[..., None]:
    def wrapper(tbl: Mapping[str, Any], *args: Any, **kw: Any) -> None:
        caller = sys._getframe(1)
        sites.add((Path(caller.f_code.co_filename).name, caller.f_lineno))
        where, allowed = args[where_arg], args[where_arg + 1]
        table = normalise(where)
        seen.setdefault((table, variant_of(table, tbl)), set()).update(allowed)
        fn(tbl, *args, **kw)
    return wrapper


def call_sites(module: Any, name: str) -> set[tuple[str, int]]:
    """(file name, line) of every call of ``name`` in ``module``'s source."""
    src = inspect.getsource(module)
    file = Path(inspect.getfile(module)).name
    return {(file, node.lineno) for node in ast.walk(ast.parse(src))
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
            and node.func.id == name}


def _net(extra: str) -> str:
    return PAPER + "\n" + extra


# The corpus: the repository's scenarios plus the variants they do not use.
CORPUS: list[str] = [
    *(p.read_text(encoding="utf-8") for p in sorted((REPO / "scenarios").glob("*.toml"))),
    PAPER.replace('family = "ring"         # 2->1, 3->2, 1->3',
                  'family = "edges"\nedges = "2->1,3->2,1->3"')
    + "\n[paths.u9]\npreset = \"u\"\nindex = 9\n",
    *(_net(f"[network.delay]\n{d}\n") for d in (
        'model = "constant"\nmean = 0.5',
        'model = "uniform"\nmin = 0.1\nmax = 0.5\ncorrelation = 0.1',
        'model = "normal"\nmean = 0.5\njitter = 0.1',
        'model = "pareto"\nmean = 0.5\njitter = 0.1')),
    *(_net(f"[network.loss]\n{d}\n") for d in (
        'model = "none"', 'model = "bernoulli"\np = 0.1',
        'model = "gilbert-elliott"\np_gb = 0.05\np_bg = 0.5')),
    PAPER.replace('compensation = "none"',
                  'compensation = "none"\nlaw = "event"\n[coordination.event]\ndelta0 = 0.02'),
    _net("[network]\nseed = 3\n[network.duplicate]\np = 0.1\n[network.reorder]\np = 0.1\n"
         "[network.capacity]\nbitrate = 80.0\nframe_bits = 64\nchi_bits = 16\n"
         "chi_range = [-50.0, 50.0]\n[network.tdma]\nslot = 2.0\n"
         "[network.acoustic]\nmax_range = 2000.0\n"
         '[network.edges."2->1"]\ndelay = { model = "constant", mean = 1.5 }\n'
         '[[network.windows]]\nkind = "link-down"\nt_start = 1.0\nt_end = 2.0\n'
         '[[network.windows]]\nkind = "partition"\nt_start = 1.0\nt_end = 2.0\n'
         'groups = [[1], [2, 3]]\n'
         '[[network.windows]]\nkind = "loss-burst"\nt_start = 1.0\nt_end = 2.0\np = 0.5\n'),
]


@pytest.fixture(scope="module")
def loader_keys() -> Iterator[tuple[Seen, set[tuple[str, int]]]]:
    seen: Seen = {}
    sites: set[tuple[str, int]] = set()
    mp = pytest.MonkeyPatch()
    mp.setattr(scenario, "_check_keys", _recording(scenario._check_keys, seen, sites, 0))
    mp.setattr(netspec, "_keys", _recording(netspec._keys, seen, sites, 0))
    try:
        for text in CORPUS:
            parse_scenario(text)
        yield seen, sites
    finally:
        mp.undo()


def test_every_key_check_of_the_loader_is_reached_by_the_corpus(
    loader_keys: tuple[Seen, set[tuple[str, int]]],
) -> None:
    _seen, sites = loader_keys
    expected = call_sites(scenario, "_check_keys") | call_sites(netspec, "_keys")
    assert expected - sites == set(), "key checks no corpus scenario reaches"


def test_every_key_the_loader_accepts_is_documented_and_the_reverse(
    loader_keys: tuple[Seen, set[tuple[str, int]]],
) -> None:
    seen, _sites = loader_keys
    problems = []
    for (table, variant), allowed in sorted(seen.items(), key=str):
        doc = documented(table, variant)
        if allowed - doc:
            problems.append(f"[{table}] {variant or ''}: accepted but undocumented "
                            f"{sorted(allowed - doc)}")
        if doc - allowed:
            problems.append(f"[{table}] {variant or ''}: documented but refused "
                            f"{sorted(doc - allowed)}")
    assert problems == []


def test_every_documented_table_is_one_the_loader_reads(
    loader_keys: tuple[Seen, set[tuple[str, int]]],
) -> None:
    seen, _sites = loader_keys
    read = {table for table, _v in seen} | {"topology"}
    assert set(REFERENCE) - read == set()


def test_topology_keys_per_family_match_the_graph_spec() -> None:
    for family in (*Family, None):
        name = graphs.EXPLICIT if family is None else family.value
        allowed = {"family", *graphs._EXTRA.get(family, ())}
        assert documented("topology", name) == allowed, name
    # and every family is a documented value of `family`
    row = next(line for line in DOC.read_text().splitlines() if line.startswith("| `family`"))
    for family in Family:
        assert f'"{family.value}"' in row


def test_each_table_has_an_example_using_only_documented_keys() -> None:
    text = DOC.read_text(encoding="utf-8")
    sections = re.split(r"^## ", text, flags=re.M)[1:]
    for sec in sections:
        title = sec.splitlines()[0]
        table = _heading_id(title)
        if table is None:
            continue
        blocks = re.findall(r"```toml\n(.*?)```", sec, flags=re.S)
        assert len(blocks) == 1, f"{title}: expected one example"
        doc = tomllib.loads(blocks[0])
        node: Any = doc
        path = [p.strip('"') for p in table.replace("[]", "").split(".") if p]
        for part in path:
            if part in ("NAME", "J->I"):  # the example's own name or edge
                part = next(iter(node))
            node = node[part]
            if isinstance(node, list):
                node = node[0]
        keys = set(node)
        assert keys <= {k for k, _v in REFERENCE[table]}, title


@pytest.mark.parametrize("snippet", [
    s for s in re.findall(r"```toml\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)
    if s.startswith("[network") or s.startswith("[[network")
])
def test_network_examples_load(snippet: str) -> None:
    parse_scenario(_net(snippet))


# --------------------------------------------------------------------------- hints


def test_edges_without_family_says_to_add_it() -> None:
    text = PAPER.replace('family = "ring"         # 2->1, 3->2, 1->3', 'edges = "2->1,3->2,1->3"')
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(text)
    assert exc.value.field == "topology.family"
    assert 'add family = "edges"' in str(exc.value)


def test_a_misspelt_key_gets_a_did_you_mean() -> None:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(PAPER.replace("heading_deg = 60.0", "heading = 60.0"))
    assert exc.value.field == "vehicles[0].heading"
    assert "did you mean 'heading_deg'?" in str(exc.value)
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(_net('[network.delay]\nmodel = "normal"\nmean = 0.5\njiter = 0.1\n'))
    assert "did you mean 'jitter'?" in str(exc.value)


def test_a_number_for_a_delay_table_shows_the_table_to_write() -> None:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(_net("[network]\ndelay = 0.5\n"))
    assert exc.value.field == "network.delay"
    assert 'delay = { model = "constant", mean = 0.5 }' in str(exc.value)


def test_h_longer_than_the_run_is_refused() -> None:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(PAPER.replace("duration = 300.0        # s", "duration = 5.0"))
    assert exc.value.field == "time.h"
    assert "h <= duration = 5.0" in str(exc.value)
