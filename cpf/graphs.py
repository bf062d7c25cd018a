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

import enum
import itertools
import re
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from cpf.errors import GraphError, NoGloballyReachableVertex

__all__ = [
    "Digraph",
    "Family",
    "factor_laplacian",
    "parse_edges",
]

FloatArray = NDArray[np.float64]

_EDGE_RE = re.compile(r"^\s*(\d+)\s*->\s*(\d+)\s*$")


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
                f"unknown topology family {text!r}; valid families: {valid} (aliases: {aliases})"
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


def parse_edges(text: str) -> tuple[tuple[int, int], ...]:
    """Parse ``"2->1,3->2,1->3"`` into ``((2, 1), (3, 2), (1, 3))`` (order kept).

    Each comma-separated token is ``j->i`` (vehicle ``i`` receives from ``j``); whitespace
    around ids, arrows and commas is ignored. An empty or blank string is the empty edge set.

    Raises:
        GraphError: a token is not ``int->int`` (the message quotes the token), an id is not
            positive, or an edge is repeated.
    """
    if not text.strip():
        return ()
    edges: list[tuple[int, int]] = []
    seen: set[tuple[int, int]] = set()
    for token in text.split(","):
        match = _EDGE_RE.match(token)
        if match is None:
            raise GraphError(
                f"bad edge token {token.strip()!r} in {text!r}: expected 'j->i' "
                "(vehicle i receives from vehicle j), tokens separated by commas"
            )
        edge = (int(match.group(1)), int(match.group(2)))
        if edge[0] <= 0 or edge[1] <= 0:
            raise GraphError(f"bad edge token {token.strip()!r}: vehicle ids must be positive")
        if edge in seen:
            raise GraphError(f"edge {edge[0]}->{edge[1]} appears more than once in {text!r}")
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
        duplicates = sorted({k for k in raw_ids if raw_ids.count(k) > 1})
        if duplicates:
            raise GraphError(f"duplicate vehicle ids: {duplicates}")
        ids = tuple(sorted(raw_ids))
        known = set(ids)
        edges: set[tuple[int, int]] = set()
        for edge in self.edges:
            if len(edge) != 2:
                raise GraphError(f"edge {edge!r} is not a (sender, receiver) pair")
            j, i = _as_id(edge[0]), _as_id(edge[1])
            for k in (j, i):
                if k not in known:
                    raise GraphError(
                        f"edge {j}->{i} refers to unknown vehicle id {k} (known ids: {list(ids)})"
                    )
            if i == j:
                raise GraphError(f"self loop {j}->{i} is not allowed")
            edges.add((j, i))
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "edges", frozenset(edges))

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_text(cls, ids: Iterable[int] | None, text: str) -> Digraph:
        """Build from ``"2->1,3->2,1->3"``; ``ids=None`` infers the ids from the edges."""
        edges = parse_edges(text)
        if ids is None:
            inferred = sorted({k for e in edges for k in e})
            if not inferred:
                raise GraphError("cannot infer vehicle ids from an empty edge list")
            return cls(tuple(inferred), frozenset(edges))
        return cls(tuple(ids), frozenset(edges))

    @classmethod
    def family(
        cls,
        family: Family,
        ids: Iterable[int],
        *,
        leader: int | None = None,
        rng: np.random.Generator | None = None,
        p: float = 0.3,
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
          generator state. Requires ``rng``.

        Raises:
            GraphError: fewer than 2 ids, ``leader`` not among ids or given for a family other
                than STAR, RANDOM without ``rng``, ``p`` outside [0, 1].
        """
        order = tuple(sorted(_as_id(k) for k in ids))
        n = len(order)
        if n < 2:
            raise GraphError(f"a {family.value} graph needs at least 2 vehicles, got {n}")
        if leader is not None and family is not Family.STAR:
            raise GraphError(f"leader= only applies to the star family, not {family.value}")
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
            edges = _random_edges(order, rng, p)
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
    def _reach_sets(self) -> dict[int, frozenset[int]]:
        """For each vertex r, the vertices its information reaches (r included)."""
        out: dict[int, list[int]] = {k: [] for k in self.ids}
        for j, i in self.edges:
            out[j].append(i)
        reach: dict[int, frozenset[int]] = {}
        for r in self.ids:
            seen = {r}
            stack = [r]
            while stack:
                for nxt in out[stack.pop()]:
                    if nxt not in seen:
                        seen.add(nxt)
                        stack.append(nxt)
            reach[r] = frozenset(seen)
        return reach

    def globally_reachable_vertices(self) -> tuple[int, ...]:
        """Vertices whose information reaches every vertex along ``j->i`` edges, ascending.

        Non-empty iff the information-flow digraph has a spanning tree (then rank L = n - 1).
        """
        everyone = frozenset(self.ids)
        return tuple(r for r, s in self._reach_sets().items() if s == everyone)

    def has_globally_reachable_vertex(self) -> bool:
        """True iff some vertex is globally reachable (Theorem 2's graph premise)."""
        return bool(self.globally_reachable_vertices())

    def root_groups(self) -> tuple[tuple[int, ...], ...]:
        """The source strongly connected components of the information flow.

        Each group receives nothing from outside itself; there is a globally reachable vertex
        iff there is exactly one group (its members are then the globally reachable vertices).
        """
        reach = self._reach_sets()
        groups: list[tuple[int, ...]] = []
        done: set[int] = set()
        for r in self.ids:
            if r in done:
                continue
            component = tuple(k for k in self.ids if r in reach[k] and k in reach[r])
            done.update(component)
            # Source component: nobody outside reaches it.
            if all(k in component or r not in reach[k] for k in self.ids):
                groups.append(component)
        return tuple(groups)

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


def _random_edges(
    order: tuple[int, ...], rng: np.random.Generator, p: float
) -> set[tuple[int, int]]:
    if not 0.0 <= p <= 1.0:
        raise GraphError(f"edge probability p={p} is outside [0, 1]")
    n = len(order)
    draws = rng.random((n, n))
    edges = {(order[j], order[i]) for i in range(n) for j in range(n) if i != j and draws[i, j] < p}
    root = order[int(rng.integers(n))]
    while True:
        reached = Digraph(order, frozenset(edges))._reach_sets()[root]
        unreached = [k for k in order if k not in reached]
        if not unreached:
            return edges
        sources = [k for k in order if k in reached]
        sender = sources[int(rng.integers(len(sources)))]
        receiver = unreached[int(rng.integers(len(unreached)))]
        edges.add((sender, receiver))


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
