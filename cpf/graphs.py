"""Communication digraphs of the fleet (paper Sec. III and VI-A).

Conventions (the paper's):

* Vertices are vehicle ids (small positive integers). ``Digraph.ids`` is sorted and is the
  index order of every matrix (row/column ``k`` is vehicle ``ids[k]``).
* An edge ``(j, i)``, written ``j->i``, means *vehicle i receives chi_j from vehicle j*:
  ``j`` is a neighbour of ``i`` (``j in N_i``). Information flows from ``j`` to ``i``.
* Adjacency ``A``: ``a_ij = 1`` when ``i`` receives from ``j`` (row = receiver).
  ``D = diag(d_i)`` with ``d_i = |N_i|`` the row sums of ``A`` (the paper calls ``d_i`` the
  out-degree of vertex ``i``), Laplacian ``L = D - A`` (so ``L 1 = 0``) and the pseudoinverse
  ``D^+ = diag(d_i^+)`` with ``d_i^+ = 1/d_i`` if ``d_i > 0`` else ``0``.
* A vertex ``r`` is *globally reachable* when the information of ``r`` reaches every vertex
  following the ``j->i`` direction, i.e. the information-flow digraph has a spanning tree rooted
  at ``r``. Then ``rank L = n - 1`` and ``L = F G`` (:func:`factor_laplacian`), which is the
  premise of Theorem 2.

Everything here is pure (no I/O, no global state); random graphs take an explicit
``numpy.random.Generator``.
"""

from __future__ import annotations

import collections
import enum
import itertools
import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cpf.errors import GraphError, NoGloballyReachableVertex
from cpf.tomlcheck import found, show

__all__ = [
    "EXPLICIT",
    "MAX_SEED",
    "MAX_VEHICLE_ID",
    "Digraph",
    "Family",
    "GraphSpec",
    "TopologyError",
    "TopologyUnreachable",
    "factor_laplacian",
    "parse_edge",
    "parse_edges",
    "topology_graph",
]

FloatArray = NDArray[np.float64]

MAX_VEHICLE_ID = 2**31 - 1
"""Largest vehicle id in edge text (ids are small positive integers)."""

MAX_SEED = 2**64 - 1
"""Largest seed of the random family (the range of ``network.seed``)."""

_EDGE_RE = re.compile(r"\s*([0-9]+)\s*->\s*([0-9]+)\s*")
_ID_DIGITS = len(str(MAX_VEHICLE_ID))


class Family(enum.Enum):
    """Named topology families, see :meth:`Digraph.family`."""

    RING = "ring"
    """Directed ring: vehicle ``ids[k]`` receives from ``ids[k+1]``, the last from the first."""
    BIRING = "biring"
    """Bidirectional ring: the directed ring and its reverse."""
    CHAIN = "chain"
    """Chain: ``ids[k] -> ids[k+1]``; each vehicle receives from its predecessor."""
    STAR = "star"
    """Leader/star: the leader sends to every other vehicle."""
    COMPLETE = "complete"
    """Complete digraph: every vehicle receives from every other vehicle."""
    RANDOM = "random"
    """Seeded Erdos-Renyi-like digraph with a globally reachable vertex."""

    @classmethod
    def parse(cls, text: str) -> Family:
        """Parse a family name, case-insensitively, accepting aliases.

        ``"bidirectional-ring"`` -> BIRING, ``"leader"`` -> STAR, ``"directed-ring"`` /
        ``"circular"`` -> RING, ... Underscores and spaces count as hyphens.

        Raises:
            GraphError: unknown name; the message lists the valid names.
        """
        key = re.sub(r"[\s_]+", "-", text.strip().lower())
        family = _FAMILY_ALIASES.get(key)
        if family is None:
            valid = ", ".join(f.value for f in cls)
            names = {f.value for f in cls}
            aliases = ", ".join(sorted(k for k in _FAMILY_ALIASES if k not in names))
            raise GraphError(
                f"unknown topology family {show(text)}; valid families: {valid} "
                f"(aliases: {aliases})"
            )
        return family


_FAMILY_ALIASES: dict[str, Family] = {
    "ring": Family.RING,
    "directed-ring": Family.RING,
    "circular": Family.RING,
    "directed-circular": Family.RING,
    "cycle": Family.RING,
    "biring": Family.BIRING,
    "bi-ring": Family.BIRING,
    "bidirectional-ring": Family.BIRING,
    "undirected-ring": Family.BIRING,
    "chain": Family.CHAIN,
    "line": Family.CHAIN,
    "path": Family.CHAIN,
    "star": Family.STAR,
    "leader": Family.STAR,
    "leader-follower": Family.STAR,
    "complete": Family.COMPLETE,
    "all-to-all": Family.COMPLETE,
    "full": Family.COMPLETE,
    "random": Family.RANDOM,
    "erdos-renyi": Family.RANDOM,
}


def _family_choices(*extra: str) -> str:
    names = [f.value for f in Family] + list(extra)
    aliases = sorted(k for k in _FAMILY_ALIASES if k not in names)
    return (f"expected one of {', '.join(repr(n) for n in names)} "
            f"(aliases: {', '.join(aliases)})")


def _ids_text(ids: Iterable[int]) -> str:
    order = sorted(ids)
    if len(order) > 20:
        return ", ".join(map(str, order[:20])) + f", ... ({len(order)} ids)"
    return ", ".join(map(str, order))


def _parse_edge(token: str, known: frozenset[int] | None, like: str) -> tuple[int, int]:
    match = _EDGE_RE.fullmatch(token)
    shown = show(token.strip())
    if match is None:
        raise GraphError(
            f"bad edge token {shown}: expected {like} (j->i: vehicle i receives from vehicle j)"
        )
    for digits in match.groups():
        if len(digits.lstrip("0")) > _ID_DIGITS or int(digits) > MAX_VEHICLE_ID:
            raise GraphError(f"bad edge token {shown}: vehicle ids are at most {MAX_VEHICLE_ID}")
    j, i = int(match.group(1)), int(match.group(2))
    if j == 0 or i == 0:
        raise GraphError(f"bad edge token {shown}: vehicle ids must be positive")
    if known is not None:
        for k in (j, i):
            if k not in known:
                raise GraphError(
                    f"unknown vehicle id {k} in edge {j}->{i}; vehicle ids: {_ids_text(known)}"
                )
    if i == j:
        raise GraphError(f"self-loop {j}->{i} is not allowed (a vehicle does not receive from "
                         "itself)")
    return (j, i)


def parse_edge(token: str, ids: Iterable[int] | None = None) -> tuple[int, int]:
    """Parse one edge ``"2->1"`` into ``(2, 1)`` (vehicle 1 receives from 2).

    Whitespace around ids and the arrow is ignored. With ``ids``, both ends must be among
    them. This and :func:`parse_edges` are the only parsers of edge text in the project
    (scenario topologies, ``[network]`` edge keys and windows, live topology requests,
    ``cpf gains --edges``).

    Raises:
        GraphError: ``token`` is not ``int->int`` (the message quotes it), an id is not in
            [1, MAX_VEHICLE_ID] or not among ``ids``, or the edge is a self-loop.
    """
    if not isinstance(token, str):
        raise GraphError(f'expected an edge like "2->1", found {found(token)}')
    return _parse_edge(token, None if ids is None else frozenset(ids), 'an edge like "2->1"')


def parse_edges(text: str, ids: Iterable[int] | None = None) -> tuple[tuple[int, int], ...]:
    """Parse ``"2->1,3->2,1->3"`` into ``((2, 1), (3, 2), (1, 3))`` (order kept).

    Each comma-separated token is ``j->i`` (vehicle ``i`` receives from ``j``); whitespace
    around ids, arrows and commas is ignored. An empty or blank string is the empty edge set.
    With ``ids``, every id must be among them. The cost is linear in ``len(text)``.

    Raises:
        GraphError: ``text`` is not a string, a token is not ``int->int`` (the message quotes
            the token), an id is not positive (or too large, or not among ``ids``), an edge is
            a self-loop or is repeated.
    """
    if not isinstance(text, str):
        raise GraphError(f'expected a string like "2->1,3->2", found {found(text)}')
    if not text.strip():
        return ()
    known = None if ids is None else frozenset(ids)
    edges: list[tuple[int, int]] = []
    seen: set[tuple[int, int]] = set()
    for token in text.split(","):
        edge = _parse_edge(token, known, 'edges like "2->1,3->2"')
        if edge in seen:
            raise GraphError(f"duplicate edge {edge[0]}->{edge[1]} (it appears more than once)")
        seen.add(edge)
        edges.append(edge)
    return tuple(edges)


def _as_id(value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise GraphError(f"vehicle id {value!r} is not an integer")
    k = int(value)
    if k <= 0:
        raise GraphError(f"vehicle id {k} is not positive")
    return k


@dataclass(frozen=True)
class Digraph:
    """A time-invariant directed communication graph.

    Attributes:
        ids: vehicle ids, sorted ascending; the index order of all matrices.
        edges: set of ``(j, i)`` pairs, ``j->i``: vehicle ``i`` receives from vehicle ``j``.

    Construction normalises ``ids`` (sorted tuple) and ``edges`` (frozenset) and validates:
    at least one id, ids unique positive integers, edges between known ids, no self loops.
    """

    ids: tuple[int, ...]
    edges: frozenset[tuple[int, int]]

    def __post_init__(self) -> None:
        raw_ids = [_as_id(k) for k in self.ids]
        if not raw_ids:
            raise GraphError("a graph needs at least one vehicle id")
        duplicates = sorted(k for k, c in collections.Counter(raw_ids).items() if c > 1)
        if duplicates:
            raise GraphError(f"duplicate vehicle ids: {duplicates}")
        ids = tuple(sorted(raw_ids))
        known = set(ids)
        edges: set[tuple[int, int]] = set()
        for edge in self.edges:
            if len(edge) != 2:
                raise GraphError(f"edge {edge!r} is not a (sender, receiver) pair")
            j, i = edge
            if type(j) is not int or type(i) is not int:  # fast path: plain ints (not bool)
                j, i = _as_id(j), _as_id(i)
            if j not in known or i not in known:
                k = j if j not in known else i
                raise GraphError(
                    f"edge {j}->{i} refers to unknown vehicle id {k} (known ids: {_ids_text(ids)})"
                )
            if i == j:
                raise GraphError(f"self-loop {j}->{i} is not allowed")
            edges.add((j, i))
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "edges", frozenset(edges))

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_text(cls, ids: Iterable[int] | None, text: str) -> Digraph:
        """Build from ``"2->1,3->2,1->3"``; ``ids=None`` infers the ids from the edges."""
        order = None if ids is None else tuple(ids)
        edges = parse_edges(text, order)
        if order is None:
            inferred = sorted({k for e in edges for k in e})
            if not inferred:
                raise GraphError("cannot infer vehicle ids from an empty edge list")
            return cls(tuple(inferred), frozenset(edges))
        return cls(order, frozenset(edges))

    @classmethod
    def family(
        cls,
        family: Family,
        ids: Iterable[int],
        *,
        leader: int | None = None,
        rng: np.random.Generator | None = None,
        p: float = 0.3,
        no_input: Iterable[int] = (),
    ) -> Digraph:
        """A graph of a named family on ``ids`` (taken in ascending order).

        * RING: ``ids[k+1] -> ids[k]`` and ``ids[0] -> ids[-1]``; on (1, 2, 3) this is the
          paper's directed circular graph ``2->1, 3->2, 1->3``.
        * BIRING: the ring and its reverse (for n = 2 a single pair of opposite edges).
        * CHAIN: ``ids[k] -> ids[k+1]``; ``ids[0]`` is the root (receives from nobody).
        * STAR: ``leader -> i`` for every other ``i``; ``leader`` defaults to ``ids[0]``.
        * COMPLETE: ``j -> i`` for every ordered pair ``j != i``.
        * RANDOM: each ordered pair independently with probability ``p``; then a root ``r``
          is drawn uniformly and, while some vertex is not reached from ``r``, an edge from a
          uniformly drawn reached vertex to a uniformly drawn unreached vertex is added. The
          result always has ``r`` globally reachable; it is a deterministic function of the
          generator state. Requires ``rng``. ``no_input`` (random only, at most one vertex,
          e.g. a virtual leader) names a vertex that must receive from nobody: no edge into
          it is drawn or added, and it is the root ``r`` (no draw for the root then).

        Raises:
            GraphError: fewer than 2 ids, ``leader`` not among ids or given for a family other
                than STAR, ``no_input`` given for a family other than RANDOM or not among the
                ids, RANDOM without ``rng``, ``p`` outside [0, 1].
            NoGloballyReachableVertex: more than one ``no_input`` vertex.
        """
        order = tuple(sorted(_as_id(k) for k in ids))
        n = len(order)
        if n < 2:
            raise GraphError(f"a {family.value} graph needs at least 2 vehicles, got {n}")
        if leader is not None and family is not Family.STAR:
            raise GraphError(f"leader= only applies to the star family, not {family.value}")
        mute = tuple(sorted({_as_id(k) for k in no_input}))
        if mute and family is not Family.RANDOM:
            raise GraphError(f"no_input= only applies to the random family, not {family.value}")
        edges: set[tuple[int, int]] = set()
        if family in (Family.RING, Family.BIRING):
            for k in range(n):
                edges.add((order[(k + 1) % n], order[k]))
                if family is Family.BIRING:
                    edges.add((order[k], order[(k + 1) % n]))
        elif family is Family.CHAIN:
            edges.update((order[k], order[k + 1]) for k in range(n - 1))
        elif family is Family.STAR:
            root = order[0] if leader is None else _as_id(leader)
            if root not in order:
                raise GraphError(f"leader {root} is not one of the vehicle ids {list(order)}")
            edges.update((root, i) for i in order if i != root)
        elif family is Family.COMPLETE:
            edges.update(itertools.permutations(order, 2))
        elif family is Family.RANDOM:
            if rng is None:
                raise GraphError("the random family needs a seeded numpy.random.Generator (rng=)")
            edges = _random_edges(order, rng, p, mute)
        else:  # pragma: no cover - exhaustive over Family
            raise GraphError(f"unhandled family {family!r}")
        return cls(order, frozenset(edges))

    # ----------------------------------------------------------------- text
    def to_text(self) -> str:
        """Edges as ``"j->i,..."``, sorted by receiver then sender (ring: ``2->1,3->2,1->3``)."""
        return ",".join(f"{j}->{i}" for j, i in sorted(self.edges, key=lambda e: (e[1], e[0])))

    def __str__(self) -> str:
        return f"Digraph(ids={list(self.ids)}, edges={self.to_text() or '(none)'!r})"

    # ----------------------------------------------------------------- structure
    @property
    def n(self) -> int:
        """Number of vehicles."""
        return len(self.ids)

    def index(self, i: int) -> int:
        """Matrix index of vehicle ``i``.

        Raises:
            GraphError: ``i`` is not a vehicle of this graph.
        """
        try:
            return self.ids.index(i)
        except ValueError as exc:
            raise GraphError(f"unknown vehicle id {i} (known ids: {list(self.ids)})") from exc

    def neighbors(self, i: int) -> tuple[int, ...]:
        """``N_i``: ids that vehicle ``i`` receives from, ascending."""
        self.index(i)
        return tuple(sorted(j for j, r in self.edges if r == i))

    @property
    def A(self) -> FloatArray:
        """Adjacency matrix, ``a_ij = 1`` when vehicle ``ids[i]`` receives from ``ids[j]``."""
        a = np.zeros((self.n, self.n))
        pos = {k: m for m, k in enumerate(self.ids)}
        for j, i in self.edges:
            a[pos[i], pos[j]] = 1.0
        return a

    @property
    def degrees(self) -> FloatArray:
        """``d_i = |N_i|`` (row sums of ``A``), as a float vector in id order."""
        return self.A.sum(axis=1)

    @property
    def D(self) -> FloatArray:
        """``D = diag(d_i)``, ``d_i`` the number of neighbours of vehicle i (paper: out-degree)."""
        return np.diag(self.degrees)

    @property
    def L(self) -> FloatArray:
        """Laplacian ``L = D - A`` (``L 1 = 0``)."""
        a = self.A
        return np.diag(a.sum(axis=1)) - a

    @property
    def D_plus(self) -> FloatArray:
        """``D^+ = diag(d_i^+)``, ``d_i^+ = 1/d_i`` if ``d_i > 0`` else 0."""
        d = self.degrees
        return np.diag(np.divide(1.0, d, out=np.zeros_like(d), where=d > 0))

    # ----------------------------------------------------------------- reachability
    def _source_components(self) -> list[tuple[int, ...]]:
        """Strongly connected components that receive nothing from outside themselves.

        Each is sorted; the list is sorted by smallest member. Linear in n + |edges|
        (Kosaraju, iterative: no recursion limit).
        """
        out: dict[int, list[int]] = {k: [] for k in self.ids}
        into: dict[int, list[int]] = {k: [] for k in self.ids}
        for j, i in self.edges:
            out[j].append(i)
            into[i].append(j)
        seen: set[int] = set()
        finished: list[int] = []
        for start in self.ids:
            if start in seen:
                continue
            seen.add(start)
            stack = [(start, iter(out[start]))]
            while stack:
                vertex, successors = stack[-1]
                for nxt in successors:
                    if nxt not in seen:
                        seen.add(nxt)
                        stack.append((nxt, iter(out[nxt])))
                        break
                else:
                    stack.pop()
                    finished.append(vertex)
        component: dict[int, int] = {}
        members: list[list[int]] = []
        for start in reversed(finished):
            if start in component:
                continue
            c = len(members)
            component[start] = c
            group = [start]
            todo = [start]
            while todo:
                for prev in into[todo.pop()]:
                    if prev not in component:
                        component[prev] = c
                        group.append(prev)
                        todo.append(prev)
            members.append(group)
        informed = {component[i] for j, i in self.edges if component[j] != component[i]}
        return sorted(
            (tuple(sorted(g)) for c, g in enumerate(members) if c not in informed),
            key=lambda g: g[0],
        )

    def globally_reachable_vertices(self) -> tuple[int, ...]:
        """Vertices whose information reaches every vertex along ``j->i`` edges, ascending.

        Non-empty iff the information-flow digraph has a spanning tree (then rank L = n - 1).
        """
        sources = self._source_components()
        return sources[0] if len(sources) == 1 else ()

    def has_globally_reachable_vertex(self) -> bool:
        """True iff some vertex is globally reachable (Theorem 2's graph premise)."""
        return len(self._source_components()) == 1

    def root_groups(self) -> tuple[tuple[int, ...], ...]:
        """The source strongly connected components of the information flow.

        Each group receives nothing from outside itself; there is a globally reachable vertex
        iff there is exactly one group (its members are then the globally reachable vertices).
        """
        return tuple(self._source_components())

    def require_globally_reachable(self) -> None:
        """Raise unless the graph has a globally reachable vertex.

        Raises:
            NoGloballyReachableVertex: the message names the graph and the independent groups
                of vehicles that nobody else informs.
        """
        if self.has_globally_reachable_vertex():
            return
        groups = "; ".join("{" + ", ".join(map(str, g)) + "}" for g in self.root_groups())
        raise NoGloballyReachableVertex(
            f"graph {self} has no globally reachable vertex: no single vehicle's information "
            f"reaches all others (independent groups that receive from no one else: {groups}); "
            "Theorem 2 requires at least one globally reachable vertex"
        )


def _reach_more(
    reached: set[int], start: int, out: Mapping[int, Iterable[int]]
) -> None:
    """Add to ``reached`` every vertex reachable from ``start`` (itself included)."""
    if start in reached:
        return
    reached.add(start)
    stack = [start]
    while stack:
        for nxt in out.get(stack.pop(), ()):
            if nxt not in reached:
                reached.add(nxt)
                stack.append(nxt)


def _random_edges(
    order: tuple[int, ...], rng: np.random.Generator, p: float, mute: tuple[int, ...] = ()
) -> set[tuple[int, int]]:
    if not 0.0 <= p <= 1.0:
        raise GraphError(f"edge probability p={p} is outside [0, 1]")
    unknown = [k for k in mute if k not in order]
    if unknown:
        raise GraphError(f"no_input vertex {unknown[0]} is not one of the ids {list(order)}")
    if len(mute) > 1:
        raise NoGloballyReachableVertex(
            f"no globally reachable vertex is possible with {len(mute)} vertices that receive "
            "from nobody"
        )
    n = len(order)
    silent = set(mute)
    draws = rng.random((n, n))
    edges = {
        (order[j], order[i])
        for i in range(n)
        for j in range(n)
        if i != j and order[i] not in silent and draws[i, j] < p
    }
    root = mute[0] if mute else order[int(rng.integers(n))]
    out: dict[int, list[int]] = {}
    for j, i in edges:
        out.setdefault(j, []).append(i)
    reached: set[int] = set()
    _reach_more(reached, root, out)
    while True:
        unreached = [k for k in order if k not in reached and k not in silent]
        if not unreached:
            return edges
        sources = [k for k in order if k in reached]
        sender = sources[int(rng.integers(len(sources)))]
        receiver = unreached[int(rng.integers(len(unreached)))]
        edges.add((sender, receiver))
        out.setdefault(sender, []).append(receiver)
        _reach_more(reached, receiver, out)


def factor_laplacian(L: NDArray[np.floating] | list[list[float]]) -> tuple[FloatArray, FloatArray]:
    """Factor ``L = F G`` (Sec. VI-A) with ``G = [I_{n-1} | -1]`` and ``F = L[:, :n-1]``.

    Then ``G 1 = 0``, ``rank F = rank G = n - 1`` and ``theta = G chi`` has components
    ``chi_k - chi_n`` (differences to the last vehicle in id order). ``F G = L`` holds because
    ``L 1 = 0`` makes the last column of ``L`` minus the sum of the others.

    Args:
        L: n x n Laplacian (rows summing to zero), n >= 2.

    Returns:
        ``(F, G)``, F n x (n-1), G (n-1) x n.

    Raises:
        GraphError: ``L`` is not square with n >= 2 or its rows do not sum to zero.
        NoGloballyReachableVertex: ``rank L != n - 1``.
    """
    lap = np.asarray(L, dtype=float)
    if lap.ndim != 2 or lap.shape[0] != lap.shape[1] or lap.shape[0] < 2:
        raise GraphError(f"Laplacian must be square with n >= 2, got shape {lap.shape}")
    n = lap.shape[0]
    scale = max(1.0, float(np.abs(lap).max()))
    if not np.all(np.isfinite(lap)) or np.abs(lap.sum(axis=1)).max() > 1e-12 * n * scale:
        raise GraphError("rows of a Laplacian must sum to zero (L 1 = 0)")
    rank = int(np.linalg.matrix_rank(lap))
    if rank != n - 1:
        raise NoGloballyReachableVertex(
            f"rank L = {rank} != n - 1 = {n - 1}: the graph has no globally reachable vertex, "
            "so L cannot be factored as F G with rank n - 1 (Theorem 2 premise)"
        )
    G = np.hstack([np.eye(n - 1), -np.ones((n - 1, 1))])
    F = lap[:, : n - 1].copy()
    if not np.allclose(F @ G, lap, rtol=0.0, atol=1e-12 * n * scale):
        raise GraphError("internal error: L != F G")  # pragma: no cover - L 1 = 0 checked above
    return F, G


# --------------------------------------------------------------------------- topology specs

EXPLICIT = "edges"
"""Family name of an explicit edge list in a topology spec (``family = "edges"``)."""

_PARAMS = ("edges", "leader", "p", "seed")
_EXTRA: dict[Family | None, tuple[str, ...]] = {
    None: ("edges",),
    Family.STAR: ("leader",),
    Family.RANDOM: ("p", "seed"),
}


class TopologyError(GraphError):
    """A topology spec (a scenario's ``[topology]``, an event's, a live request) is refused.

    Attributes:
        key: the spec key at fault (``"family"``, ``"edges"``, ``"leader"``, ``"p"``,
            ``"seed"``, an unknown key, or ``""`` for the spec as a whole).
        message: one line saying what was expected and what was found.

    ``str(error)`` is ``"key: message"``.
    """

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}" if key else message)


class TopologyUnreachable(TopologyError, NoGloballyReachableVertex):
    """The spec's graph has no globally reachable vertex (Theorem 2's premise fails)."""


def _spec_int(value: object, key: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TopologyError(key, f"expected an integer, found {found(value)}")
    k = int(value)
    if k < lo:
        raise TopologyError(key, f"expected an integer >= {lo}, found {show(k)}")
    if k > hi:
        raise TopologyError(key, f"expected an integer <= {hi}, found {show(k)}")
    return k


def _spec_probability(value: object, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TopologyError(key, f"expected a number, found {found(value)}")
    try:
        x = float(value)
    except OverflowError:
        x = math.inf
    if not 0.0 <= x <= 1.0:  # NaN fails too
        raise TopologyError(key, f"expected a probability in [0, 1], found {show(value)}")
    return x


def _family_of(value: object) -> Family | None:
    """The family named ``value`` (None for ``"edges"``); aliases as :meth:`Family.parse`."""
    if not isinstance(value, str):
        raise TopologyError("family", f"expected a string, found {found(value)}")
    if value.strip().lower() == EXPLICIT:
        return None
    try:
        return Family.parse(value)
    except GraphError:
        raise TopologyError(
            "family", f"unknown topology family {show(value)}; {_family_choices(EXPLICIT)}"
        ) from None


@dataclass(frozen=True)
class GraphSpec:
    """A topology as written (family and parameters), validated without the vehicle ids.

    The one definition of the topology rules, shared by scenario files (``[topology]``,
    ``[[events]]`` topologies) and live requests (``cpf topology set``): see :meth:`parse`
    and :meth:`build`.

    Attributes:
        family: the family, or None for an explicit edge list (``family = "edges"``).
        edges: the explicit edges ``(j, i)`` in the order written (``family`` None only).
        leader: the star's centre as given (None: the smallest id).
        p: edge probability of the random family.
        seed: seed of the random family (the default seed when not given).
    """

    family: Family | None
    edges: tuple[tuple[int, int], ...] = ()
    leader: int | None = None
    p: float | None = None
    seed: int | None = None

    @property
    def name(self) -> str:
        """The family's name (``"edges"`` for an explicit edge list)."""
        return EXPLICIT if self.family is None else self.family.value

    @classmethod
    def parse(cls, raw: Mapping[str, object], *, default_seed: int = 0) -> GraphSpec:
        """Validate a spec ``{"family": NAME, ...}`` on its own (keys, types, ranges).

        Keys: ``family`` (required: a :class:`Family` name or alias, or ``"edges"``);
        ``edges`` (``"j->i,..."``, family ``"edges"`` only, required there); ``leader``
        (star only, a vehicle id); ``p`` (random only, required there, in [0, 1]);
        ``seed`` (random only, in [0, MAX_SEED], default ``default_seed``). Any other key,
        or a key of another family, is refused.

        Raises:
            TopologyError: ``key`` names the offending key.
        """
        if not isinstance(raw, Mapping):
            raise TopologyError("", f"expected a table, found {found(raw)}")
        if "family" not in raw:
            if "edges" in raw:
                raise TopologyError(
                    "family", f'required key is missing: add family = "{EXPLICIT}" to use the '
                    "edges given here"
                )
            raise TopologyError("family", f"required key is missing; {_family_choices(EXPLICIT)}")
        family = _family_of(raw["family"])
        name = EXPLICIT if family is None else family.value
        extra = _EXTRA.get(family, ())
        for key in _PARAMS:
            if key in raw and key not in extra:
                raise TopologyError(key, f"not allowed with family = {name!r}")
        allowed = ("family", *extra)
        for key in raw:
            if key not in allowed:
                raise TopologyError(
                    str(key), f"unknown key {show(key)}; allowed keys: {', '.join(allowed)}"
                )
        if family is None:
            if "edges" not in raw:
                raise TopologyError("edges", f'required when family = "{EXPLICIT}"')
            text = raw["edges"]
            if not isinstance(text, str):
                raise TopologyError("edges", f'expected a string like "2->1,3->2", found '
                                    f"{found(text)}")
            try:
                edges = parse_edges(text)
            except GraphError as exc:
                raise TopologyError("edges", str(exc)) from None
            return cls(None, edges=edges)
        if family is Family.STAR:
            leader = raw.get("leader")
            return cls(family, leader=None if leader is None
                       else _spec_int(leader, "leader", 1, MAX_VEHICLE_ID))
        if family is Family.RANDOM:
            if "p" not in raw:
                raise TopologyError("p", 'required when family = "random"')
            return cls(family, p=_spec_probability(raw["p"], "p"),
                       seed=_spec_int(raw.get("seed", default_seed), "seed", 0, MAX_SEED))
        return cls(family)

    def build(self, ids: Iterable[int], *, no_input: Iterable[int] = ()) -> Digraph:
        """The graph of this spec on the vehicles ``ids``, with Theorem 2's premise checked.

        ``no_input``: vehicles that cannot receive (virtual leaders: no coordination input).
        The random family draws no edge into them and roots its spanning tree at such a
        vehicle (see :meth:`Digraph.family`). On a single vehicle every family is the empty
        graph.

        Raises:
            TopologyError: an id of an explicit edge or the leader is not a vehicle
                (``key`` "edges" / "leader"), a ``no_input`` vehicle would receive (``key``
                "edges" for explicit edges, else "family").
            TopologyUnreachable: no globally reachable vertex (same keys).
        """
        order = tuple(sorted(ids))
        known = frozenset(order)
        mute = tuple(sorted(set(no_input)))
        where = "edges" if self.family is None else "family"
        try:
            if self.family is None:
                for j, i in self.edges:
                    for k in (j, i):
                        if k not in known:
                            raise TopologyError("edges", f"unknown vehicle id {k} in edge "
                                                f"{j}->{i}; vehicle ids: {_ids_text(order)}")
                graph = Digraph(order, frozenset(self.edges))
            elif self.family is Family.STAR and self.leader is not None \
                    and self.leader not in known:
                raise TopologyError("leader", f"unknown vehicle id {self.leader}; vehicle ids: "
                                    f"{_ids_text(order)}")
            elif len(order) < 2:
                graph = Digraph(order, frozenset())
            elif self.family is Family.RANDOM:
                if self.p is None:
                    raise TopologyError("p", 'required when family = "random"')
                if len(mute) > 1:
                    raise TopologyUnreachable(
                        "family", f"no globally reachable vertex is possible with {len(mute)} "
                        "virtual vehicles (none of them receives)"
                    )
                rng = np.random.default_rng(0 if self.seed is None else self.seed)
                graph = Digraph.family(self.family, order, rng=rng, p=self.p, no_input=mute)
            else:
                graph = Digraph.family(self.family, order, leader=self.leader)
        except TopologyError:
            raise
        except GraphError as exc:
            raise TopologyError(where, str(exc)) from None
        silent = frozenset(mute)
        bad = min((e for e in graph.edges if e[1] in silent), default=None)
        if bad is not None:
            raise TopologyError(where, f"virtual vehicle {bad[1]} cannot receive (it has no "
                                f"coordination input), found edge {bad[0]}->{bad[1]}")
        groups = graph.root_groups()
        if len(groups) != 1:
            shown = ",".join(f"{j}->{i}" for j, i in sorted(graph.edges)) or "(no edges)"
            if len(shown) > 200:
                shown = shown[:197] + "..."
            listed = "; ".join("{" + _ids_text(g) + "}" for g in groups[:10])
            raise TopologyUnreachable(
                where, f"no globally reachable vertex (Theorem 2 premise) in {shown}: "
                f"{len(groups)} groups of vehicles receive from no one else ({listed})"
            )
        return graph


def topology_graph(
    raw: Mapping[str, object],
    ids: Iterable[int],
    *,
    no_input: Iterable[int] = (),
    default_seed: int = 0,
) -> Digraph:
    """A topology spec to its validated graph: ``GraphSpec.parse(raw).build(ids)``.

    Raises:
        TopologyError: see :meth:`GraphSpec.parse` and :meth:`GraphSpec.build`.
    """
    return GraphSpec.parse(raw, default_seed=default_seed).build(ids, no_input=no_input)
