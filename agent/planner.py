"""The lattice planner: cost-to-go from a goal to every state, and timed paths extracted from it.

The paper plans with SBPL's AD*, which searches backward from the goal so that the robot's own motion keeps the
search valid. We take that to its end: one backward Dijkstra from the goal over the reversed lattice gives the
cost-to-go of every state, so "the n paths to the goal through each successor" of Algorithm 2 are lookups plus a
descent along the Dijkstra tree. Temporary obstacles (a corridor reserved the other way, Case 3; a neighbour
yielded to; a robot parked at its goal) are handled by *repairing* the unblocked field (:meth:`Planner.repair`),
the decremental half of the incremental search the paper's AD* does:

* Removing edges never lowers a cost-to-go, so a state whose best path (its descent along the Dijkstra tree)
  touches no blocked state keeps its cost and its next state exactly.
* The others are the blocked states' subtrees in that tree. Only they are searched again: a Dijkstra over them
  alone, seeded from the unaffected states they have edges to (at those states' exact costs). The subtrees are
  walked from the blocked states along the lattice's reverse edges (a state's children are the predecessors
  whose next state it is), so the walk costs their edges only and no tree is built or kept.
* The search runs on the lattice's own arrays with buckets half the lightest edge wide for its queue (Dial's
  algorithm, compiled: agent/_repair.pyx's ``search``): no graph is gathered and no heap ordered. Its costs
  are the float64 sums a Dijkstra forms, exactly; where a state's best cost comes through several states, its
  next state is the one scipy's Dijkstra would keep (the nearest, then the one numbered last:
  ``_first_popped``), so a tie goes as it did when scipy searched, and the numpy code (a source tree never
  built) picks by the same rule.

A denied corridor shadows 2-16 % of env1's states, so the repair searches that much rather than every state:
10-12x faster than a fresh Dijkstra at 0.25 m, 11-12x at 0.1 m (``voronav bench planner``).
The repaired field is a function of the unblocked field and the blocked set alone (never of which fields happen
to be cached), so runs stay deterministic. Results are cached per (goal, blocked set).
"""

from __future__ import annotations

import mmap
import os
import weakref
from collections import OrderedDict
from dataclasses import dataclass, replace
from dataclasses import field as _field

import numpy as np
import shapely
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from voronav.agent.lattice import Lattice
from voronav.agent.primitives import NUM_HEADINGS
from voronav.world.errors import PlanningError

try:  # the repair's loops, compiled when the package is installed (setup.py); the numpy code below gives the same
    from voronav.agent import _repair as _compiled
except ImportError:  # a source tree on PYTHONPATH that was never built
    _compiled = None
COMPILED_REPAIR = _compiled is not None


def _compiled_for(lat: Lattice):
    """The compiled loops if they are built and take this lattice's arrays (int32 indices, float64 costs)."""
    if _compiled is None or lat.fwd_indptr.dtype != np.int32 or lat.rev_indptr.dtype != np.int32 or \
            lat.fwd_indices.dtype != np.int32 or lat.rev_indices.dtype != np.int32 or lat.rev_cost.dtype != np.float64:
        return None
    return _compiled

NO_NEXT = -9999  # the next state of a goal state and of an unreachable one
_NO_HOP = 255  # ... as a hop


class _Backing:
    """An unblocked field's two arrays kept in a memory file (Linux ``memfd_create``), mapped read-only. Every
    copy of the field that is then written to (a repair's starting point, a cached repair made whole again) maps
    the file privately instead: it shares the unblocked field's pages and owns only the pages it writes
    (copy-on-write, as after a fork). A denial's repair on the 500-robot warehouse (1.18 M states) changes
    0.2-0.9 % of the states, on 6-9 % of the pages: the repaired field a robot drives on costs it half a MB, not
    5.9. The values are the very same; only where they live differs. Not pickled (a field sent elsewhere is
    plain arrays there) and never shared between processes for writing (the read-only map survives a fork)."""

    def __init__(self, cost: np.ndarray, hop: np.ndarray) -> None:
        n = cost.shape[0]
        self.n = n
        self.hop_at = -(-4 * n // mmap.PAGESIZE) * mmap.PAGESIZE  # the hops start on a page of their own
        self.size = self.hop_at + max(n, 1)
        self.fd = os.memfd_create("voronav-field", os.MFD_CLOEXEC)
        try:
            os.ftruncate(self.fd, self.size)
            with mmap.mmap(self.fd, self.size, flags=mmap.MAP_SHARED) as m:
                m[:4 * n] = np.ascontiguousarray(cost, np.float32).tobytes()
                m[self.hop_at:self.hop_at + n] = np.ascontiguousarray(hop, np.uint8).tobytes()
            # every page mapped at once: the file's memory is then this process's, in its RSS and PSS (a page of
            # a memory file that no mapping has touched would be memory that no process's figures show)
            self.cost, self.hop = self._map(mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0), mmap.PROT_READ)
        except BaseException:
            os.close(self.fd)
            raise
        weakref.finalize(self, os.close, self.fd)

    def _map(self, flags: int, prot: int) -> tuple[np.ndarray, np.ndarray]:
        m = mmap.mmap(self.fd, self.size, flags=flags, prot=prot)
        return (np.frombuffer(m, np.float32, self.n, 0), np.frombuffer(m, np.uint8, self.n, self.hop_at))

    def private(self) -> tuple[np.ndarray, np.ndarray]:
        """A writable copy of the unblocked field's (cost, hop) that shares its pages until they are written."""
        return self._map(mmap.MAP_PRIVATE, mmap.PROT_READ | mmap.PROT_WRITE)

    def __reduce__(self):
        return (_no_backing, ())


def _no_backing() -> None:
    return None


def _backed(cost: np.ndarray, hop: np.ndarray) -> tuple[np.ndarray, np.ndarray, _Backing | None]:
    """(cost, hop, backing): the arrays moved into a memory file where the system has them (Linux), else as
    they are (copies are then plain copies: the same values, more memory)."""
    if not hasattr(os, "memfd_create"):
        return cost, hop, None
    try:
        b = _Backing(cost, hop)
    except OSError:  # out of file descriptors or memory files: plain arrays, the same answers
        return cost, hop, None
    return b.cost, b.hop, b


def _writable_copy(field: CostToGo) -> tuple[np.ndarray, np.ndarray, _Backing | None]:
    """``field``'s (cost, hop) as new arrays to write to, and the backing they share pages with. A field on the
    unblocked field's backing (that field itself, or one repaired from it that knows the states it may have
    changed, ``touched``) is copied by mapping the unblocked field's pages privately and writing only those
    states; any other field is copied whole (backing None)."""
    b = field.backing
    if b is not None and (field.cost is b.cost or field.touched is not None):
        cost, hop = b.private()
        if field.cost is not b.cost:
            t = field.touched
            cost[t] = field.cost[t]
            hop[t] = field.hop[t]
        return cost, hop, b
    return field.cost.copy(), field.hop.copy(), None


@dataclass(frozen=True)
class CostToGo:
    """Cost-to-go (seconds of travel) from every state to a goal, and each state's next state on its best path.

    The next state is kept as a hop: which of the state's lattice edges it takes (one byte; a state has at most
    a few), decoded through the lattice's forward edges. Five bytes a state instead of eight: the in-process
    runner holds one field per robot, and a thousand robots' fields on a 1.8 M-state warehouse are 8.8 GB instead
    of 14."""

    goal: tuple[float, float]
    goal_states: np.ndarray
    cost: np.ndarray  # float32 [n_states], inf where the goal cannot be reached (s; float32 is ample: 1e-5 s)
    hop: np.ndarray  # uint8 [n_states]: the edge (fwd_indices[fwd_indptr[s] + hop]) to the next state; 255: none
    fwd_indptr: np.ndarray  # the lattice's forward edges (shared, not copied)
    fwd_indices: np.ndarray
    blocked_key: tuple = ()
    # a replan's field (see Planner.cost_to_go's ``then``) holds the field of what lasts it was repaired from, so
    # that the next replan finds that one as it is, not made whole again from the cache's changes
    parent: CostToGo | None = _field(default=None, repr=False, compare=False)
    # a repaired field's states that can differ from the unblocked field (None: not known), what the cache keeps
    touched: np.ndarray | None = _field(default=None, repr=False, compare=False)
    # the unblocked field's memory file (see _Backing): this field's arrays are its pages, shared or written
    backing: _Backing | None = _field(default=None, repr=False, compare=False)

    def reachable(self, s: int) -> bool:
        return bool(np.isfinite(self.cost[s]))

    def next_of(self, s: int) -> int:
        """The next state on the best path from state s; NO_NEXT at a goal state or an unreachable one."""
        h = int(self.hop[s])
        return NO_NEXT if h == _NO_HOP else int(self.fwd_indices[int(self.fwd_indptr[s]) + h])

    @property
    def next_state(self) -> np.ndarray:
        """Every state's next state (int32 [n_states], NO_NEXT where none): decoded, a temporary."""
        out = np.full(self.hop.shape[0], NO_NEXT, np.int32)
        has = np.flatnonzero(self.hop != _NO_HOP)
        out[has] = self.fwd_indices[self.fwd_indptr[has].astype(np.int64) + self.hop[has]]
        return out

    @property
    def nbytes(self) -> int:
        return int(self.cost.nbytes + self.hop.nbytes + self.goal_states.nbytes)


def encode_hops(fwd_indptr: np.ndarray, fwd_indices: np.ndarray, states: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """The hop (edge index among each state's forward edges) that takes each of ``states`` to its ``nxt`` state;
    255 where ``nxt`` is negative (no next state). ValueError if some next state is not a successor."""
    states = np.ascontiguousarray(states, np.int64)
    nxt = np.ascontiguousarray(nxt, np.int64)
    if _compiled is not None and fwd_indptr.dtype == np.int32 and fwd_indices.dtype == np.int32 and \
            fwd_indptr.flags.c_contiguous and fwd_indices.flags.c_contiguous:
        hop, bad = _compiled.encode_hops(fwd_indptr, fwd_indices, states, nxt)
        if bad >= 0:
            raise ValueError(f"state {bad}'s next state is not one of its successors")
        return hop
    hop = np.full(states.size, _NO_HOP, np.uint8)
    want = np.flatnonzero(nxt >= 0)
    if want.size == 0:
        return hop
    start = fwd_indptr[states[want]].astype(np.int64)
    degree = fwd_indptr[states[want] + 1].astype(np.int64) - start
    found = np.zeros(want.size, bool)
    for k in range(int(degree.max())):
        ok = ~found & (k < degree)
        ok[ok] = fwd_indices[start[ok] + k] == nxt[want[ok]]
        hop[want[ok]] = k
        found |= ok
    if not found.all():
        bad = int(states[want[np.flatnonzero(~found)[0]]])
        raise ValueError(f"state {bad}'s next state is not one of its successors")
    return hop


@dataclass(frozen=True)
class _Changes:
    """A repaired field kept as its changes to the unblocked field it was repaired from: the states whose cost or
    next state differ (a denied corridor's shadow, a tenth or two of the states), 9 bytes each instead of 5 bytes
    for every state. :meth:`field` gives back the very arrays."""

    base: CostToGo
    index: np.ndarray  # int32: the states that differ
    cost: np.ndarray  # float32: their costs
    hop: np.ndarray  # uint8: their hops
    goal_states: np.ndarray
    blocked_key: tuple

    @staticmethod
    def of(field: CostToGo, base: CostToGo, touched: np.ndarray | None = None) -> _Changes:
        """``field``'s changes to ``base``; ``touched``: the only states that can differ (a repair's), if known."""
        if touched is None:
            index = np.flatnonzero((field.cost != base.cost) | (field.hop != base.hop)).astype(np.int32)
        else:
            index = touched[(field.cost[touched] != base.cost[touched]) |
                            (field.hop[touched] != base.hop[touched])].astype(np.int32)
        return _Changes(base, index, field.cost[index], field.hop[index], field.goal_states, field.blocked_key)

    @property
    def nbytes(self) -> int:
        return int(self.index.nbytes + self.cost.nbytes + self.hop.nbytes + self.goal_states.nbytes)

    def field(self) -> CostToGo:
        b = self.base
        cost, hop, backing = _writable_copy(b)
        cost[self.index] = self.cost
        hop[self.index] = self.hop
        return CostToGo(b.goal, self.goal_states, cost, hop, b.fwd_indptr, b.fwd_indices, self.blocked_key,
                        touched=self.index, backing=backing)


EAGER_BELOW = 64 * 2**20  # a cache this small (a robot process's) keeps a repaired field as its changes at once


class FieldCache:
    """Cost-to-go fields kept for reuse, least recently used first out, within ``max_bytes`` and ``max_items``.
    One cache can serve every robot of a process (the in-process runner has hundreds): its size is set by
    memory, not by how many robots share it.

    A field put with the unblocked field it was repaired from (``base``) is kept whole until the cache runs out
    of room; then, oldest first, it is kept as its changes to that field when they are smaller (:class:`_Changes`:
    a tenth to a third of the bytes), and made whole again when asked for; only then are fields let go. A cache
    smaller than :data:`EAGER_BELOW` (a robot process's) keeps the changes at once: memory before CPU there. A field
    someone still holds (a robot's current field) is found as it is, without a copy, whether or not it is still
    among the kept ones. Every field given out is the one that was put, to the last bit."""

    def __init__(self, *, max_bytes: int | None = None, max_items: int | None = None) -> None:
        self.max_bytes = max_bytes
        self.max_items = max_items
        self._items: OrderedDict[tuple, CostToGo | _Changes] = OrderedDict()
        self._shrinkable: OrderedDict[tuple, CostToGo] = OrderedDict()  # key -> base of a field kept whole
        self._live: weakref.WeakValueDictionary[tuple, CostToGo] = weakref.WeakValueDictionary()
        self.nbytes = 0

    def get(self, key: tuple) -> CostToGo | None:
        item = self._items.get(key)
        if item is not None:
            self._items.move_to_end(key)
        live = self._live.get(key)
        if live is not None or not isinstance(item, _Changes):
            return live if live is not None else item
        field = self._live[key] = item.field()
        return field

    def put(self, key: tuple, field: CostToGo, base: CostToGo | None = None) -> None:
        """Keep ``field``; with ``base``, it may be kept as its changes to it once room runs out (the states that
        can differ: ``field.touched`` when the field knows them)."""
        if key in self._items:
            return
        self._live[key] = field
        self._items[key] = field
        self.nbytes += field.nbytes
        if base is not None and base is not field:
            self._shrinkable[key] = base
            if self.max_bytes is not None and self.max_bytes < EAGER_BELOW:  # a robot process's small cache:
                self._shrink(key)  # memory first, changes at once
        while len(self._items) > 1 and ((self.max_items is not None and len(self._items) > self.max_items) or
                                        (self.max_bytes is not None and self.nbytes > self.max_bytes)):
            if self.max_bytes is not None and self.nbytes > self.max_bytes and self._shrinkable:
                self._shrink(next(iter(self._shrinkable)))
                continue
            old_key, old = self._items.popitem(last=False)
            self._shrinkable.pop(old_key, None)
            self.nbytes -= old.nbytes

    def _shrink(self, key: tuple) -> None:
        """Keep the whole field under ``key`` as its changes to its base, if they are smaller."""
        base = self._shrinkable.pop(key)
        whole = self._items[key]
        changes = _Changes.of(whole, base, whole.touched)
        if changes.nbytes < whole.nbytes:
            self._items[key] = changes
            self.nbytes += changes.nbytes - whole.nbytes

    def __len__(self) -> int:
        return len(self._items)


def _first_popped(dist: np.ndarray, data: np.ndarray, cols: np.ndarray, indptr: np.ndarray, nr: int) -> np.ndarray:
    """Each of the first ``nr`` nodes' predecessor on a shortest path of a graph (rows: an edge's tail) whose
    distances are ``dist``: of the nodes its distance comes through, the nearest, and of two as near the one
    numbered last. scipy's Dijkstra (a heap of (-distance, node) pairs, largest first; a node's predecessor
    is the first popped that reaches it at its distance) chooses exactly so, and so does the compiled
    search (agent/_repair.pyx's ``search``), whatever order it meets them in; -1 where none."""
    rows = np.repeat(np.arange(indptr.size - 1), np.diff(indptr))
    inner = cols < nr
    r, c = rows[inner], cols[inner]
    via = dist[r]
    best = np.isfinite(via) & (via + data[inner] == dist[c])
    r, c, via = r[best], c[best], via[best]
    order = np.lexsort((-r, via, c))
    c, r = c[order], r[order]
    first = np.ones(c.size, bool)
    first[1:] = c[1:] != c[:-1]
    pred = np.full(nr, -1, np.int64)
    pred[c[first]] = r[first]
    return pred


def _union(a: np.ndarray | None, b: np.ndarray, n: int) -> np.ndarray | None:
    """The states of ``a`` and then those of ``b`` not in ``a`` (``n``: the lattice's states); None if ``a`` is."""
    if a is None:
        return None
    seen = np.zeros(n, bool)
    seen[a] = True
    return np.concatenate([a, b[~seen[b]]])


def _shared_budget() -> int:
    """Bytes the shared field cache may hold: ``$VORONAV_FIELD_CACHE_MB``, else 512 MB."""
    return int(float(os.environ.get("VORONAV_FIELD_CACHE_MB", "512")) * 2**20)


SHARED_FIELDS = FieldCache(max_bytes=_shared_budget())  # the robots of one process share it


def _rows(indptr: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The entry indices of CSR ``rows`` (concatenated, in order) and, for each, its position in ``rows``."""
    starts = indptr[rows].astype(np.int64)
    counts = indptr[rows + 1].astype(np.int64) - starts
    total = int(counts.sum())
    owner = np.repeat(np.arange(rows.size), counts)
    first = np.cumsum(counts) - counts
    return np.arange(total, dtype=np.int64) + np.repeat(starts - first, counts), owner


@dataclass(frozen=True)
class Path:
    """A dense timed path: poses (x, y, θ), arc length s (m) and time t (s) at each sample, plus lattice states."""

    states: np.ndarray  # lattice states visited, first = start
    x: np.ndarray
    y: np.ndarray
    theta: np.ndarray
    s: np.ndarray
    t: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1]) if self.s.size else 0.0

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if self.t.size else 0.0

    @property
    def poses(self) -> np.ndarray:
        return np.stack([self.x, self.y, self.theta], axis=1)


class Planner:
    """Cost-to-go queries and path extraction over one lattice; a small LRU cache of cost-to-go fields."""

    def __init__(self, lattice: Lattice, cache_size: int = 8, *, cache: FieldCache | None = None) -> None:
        """``cache``: a shared FieldCache (e.g. :data:`SHARED_FIELDS`); else a private one of ``cache_size``."""
        self.lattice = lattice
        self._cache = cache if cache is not None else FieldCache(max_items=cache_size)
        # the unblocked fields this planner made (a robot's one goal): kept whatever the shared cache evicts,
        # since every repair starts from one and recomputing it costs a full Dijkstra
        self._bases: dict[tuple, CostToGo] = {}
        self._pieces = self._build_pieces()

    # ---------------------------------------------------------------- cost-to-go
    def cost_to_go(self, goal_xy: tuple[float, float], blocked: tuple = (), tolerance: float | None = None, *,
                   then: tuple = ()) -> CostToGo:
        """Cost-to-go to a goal around temporary obstacles: ``blocked`` and ``then`` are tuples of shapely
        geometries whose states no edge enters or leaves.

        The unblocked field is a backward Dijkstra from the goal's lattice states. ``blocked`` is repaired into
        it; ``then`` into that field in turn. The caller puts what lasts (corridors reserved the other way,
        robots parked) in ``blocked`` and what changes every replan (a yield's disks, the stretch behind the
        robot) in ``then``: the first stage is cached and shared by every replan while it lasts, and each
        replan repairs only the shadow of what changed."""
        lat = self.lattice
        blocked_key = tuple(g.wkb for g in blocked) + ((None,) + tuple(g.wkb for g in then) if then else ())
        key = (lat.key or id(lat), round(goal_xy[0], 6), round(goal_xy[1], 6), tolerance, blocked_key)
        hit = self._bases.get(key) or self._cache.get(key)
        if hit is not None:
            return hit
        base = None
        if then:
            parent = self.cost_to_go(goal_xy, blocked, tolerance)
            base = self.cost_to_go(goal_xy, tolerance=tolerance)
            ctg, searched = self._repair(parent, self.blocked_states(blocked + then), blocked_key)
            ctg = replace(ctg, parent=parent, touched=_union(parent.touched, searched, lat.n_states)
                          if parent is not base else searched)
        elif blocked:
            base = self.cost_to_go(goal_xy, tolerance=tolerance)
            ctg, searched = self._repair(base, self.blocked_states(blocked), blocked_key)
            ctg = replace(ctg, touched=searched)
        else:
            goals = lat.goal_states(goal_xy[0], goal_xy[1], tolerance)
            if goals.size == 0:
                raise PlanningError(f"goal ({goal_xy[0]:.2f}, {goal_xy[1]:.2f}) is not on a free lattice point")
            dist, pred, _ = dijkstra(lat.reverse_graph, directed=True, indices=goals, min_only=True,
                                     return_predecessors=True)
            ctg = self._field(goal_xy, goals, dist, pred, blocked_key)
            cost, hop, backing = _backed(ctg.cost, ctg.hop)  # its repairs share its pages (see _Backing)
            ctg = replace(ctg, cost=cost, hop=hop, backing=backing)
            self._bases[key] = ctg
        self._cache.put(key, ctg, base)
        return ctg

    def fresh_cost_to_go(self, goal_xy: tuple[float, float], blocked: tuple = (), tolerance: float | None = None
                         ) -> CostToGo:
        """The same field by a full backward Dijkstra over the lattice with the blocked states' edges removed, not
        cached: what :meth:`repair` must equal (tests, ``voronav bench planner``)."""
        goals = self.lattice.goal_states(goal_xy[0], goal_xy[1], tolerance)
        graph = self._masked_reverse(blocked) if blocked else self.lattice.reverse_graph
        dist, pred, _ = dijkstra(graph, directed=True, indices=goals, min_only=True, return_predecessors=True)
        return self._field(goal_xy, goals, dist, pred, tuple(g.wkb for g in blocked))

    def _field(self, goal_xy, goals: np.ndarray, dist: np.ndarray, pred: np.ndarray, blocked_key: tuple) -> CostToGo:
        """A field from a backward Dijkstra's distances and predecessors (each state's next state)."""
        lat = self.lattice
        n = lat.n_states
        hop = encode_hops(lat.fwd_indptr, lat.fwd_indices, np.arange(n), pred)  # scipy's "none" is negative
        return CostToGo((float(goal_xy[0]), float(goal_xy[1])), goals, dist.astype(np.float32), hop,
                        lat.fwd_indptr, lat.fwd_indices, blocked_key)

    # ---------------------------------------------------------------- repair
    _OFFSET = 1.0  # added to the seeds' costs so that no seed edge weighs 0 (a goal state's cost)

    def repair(self, base: CostToGo, mask: np.ndarray, blocked_key: tuple = ()) -> CostToGo:
        """``base`` with the states of ``mask`` blocked (no edge enters or leaves them), searching only the states
        whose best path in ``base`` touches a blocked state (see the module docstring). ``mask`` includes what
        ``base`` itself was blocked around (its goal states are sources whether blocked or not)."""
        return self._repair(base, mask, blocked_key)[0]

    def _repair(self, base: CostToGo, mask: np.ndarray, blocked_key: tuple) -> tuple[CostToGo, np.ndarray]:
        """:meth:`repair`, and the states it searched again: the only ones whose cost or next state can differ
        from ``base``'s."""
        lat = self.lattice
        cost0 = base.cost
        seeds = np.flatnonzero(mask & np.isfinite(cost0))
        cost, hop, backing = _writable_copy(base)
        affected = seeds[:0]
        if seeds.size:
            affected = self._subtrees(base, seeds, mask)
            cost[affected] = np.inf
            hop[affected] = _NO_HOP
            cost[base.goal_states] = 0.0  # a blocked goal state is still a source, as in a fresh search
            redo = affected[~mask[affected]]
            if redo.size:
                got, nxt = self._search(redo, cost, mask)
                hop[got] = encode_hops(lat.fwd_indptr, lat.fwd_indices, got, nxt)
        field_ = CostToGo(base.goal, base.goal_states, cost, hop, lat.fwd_indptr, lat.fwd_indices, blocked_key,
                          backing=backing)
        return field_, affected

    def _search(self, redo: np.ndarray, cost: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Dijkstra over the states ``redo`` (cost inf in ``cost`` now), seeded from the known states (finite cost,
        not in ``mask``) they have edges to; writes their costs into ``cost`` and gives (the states reached, their
        next states)."""
        lat = self.lattice
        fast = _compiled_for(lat)
        w_min, w_max = lat.edge_cost_range
        if fast is not None and w_min > 0 and np.isfinite(w_max):
            found = fast.search(lat.rev_indptr, lat.rev_indices, lat.rev_cost, lat.fwd_indptr, lat.fwd_indices,
                                np.ascontiguousarray(redo, np.int64), cost, mask.view(np.uint8), self._OFFSET,
                                w_min, w_max)
            if found is not None:
                return found
        if fast is not None:
            data, cols, indptr, nodes = fast.search_graph(
                lat.rev_indptr, lat.rev_indices, lat.rev_cost, lat.fwd_indptr, lat.fwd_indices,
                np.ascontiguousarray(redo, np.int64), cost, mask.view(np.uint8), self._OFFSET)
        else:
            data, cols, indptr, nodes = self._search_graph_numpy(redo, cost, np.isfinite(cost) & ~mask)
        m = nodes.size
        dist = dijkstra(csr_matrix((data, cols, indptr), shape=(m + 1, m + 1)), directed=True, indices=m)
        pred = _first_popped(dist, data, cols, indptr, redo.size)
        got = np.isfinite(dist[:redo.size])
        cost[redo[got]] = (dist[:redo.size][got] - self._OFFSET).astype(np.float32)
        return redo[got], nodes[pred[got]]

    def _search_graph_numpy(self, redo: np.ndarray, cost: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, ...]:
        """The search's graph (agent/_repair.pyx's ``search_graph``, in numpy): (data, columns, row pointers,
        nodes). Nodes: the redone states, then the ``known`` states they have an edge to; row m is a virtual
        source with an edge to each of those at its cost (+ an offset, so that no edge weighs 0)."""
        lat = self.lattice
        n = lat.n_states
        fwd_ptr = np.asarray(lat.fwd_indptr)
        succ = np.asarray(lat.fwd_indices)[_rows(fwd_ptr, redo)[0]]
        seed_mark = np.zeros(n, bool)
        seed_mark[succ[known[succ]]] = True
        border = np.flatnonzero(seed_mark)  # known states a redone state has an edge to
        nodes = np.concatenate([redo, border])
        local = np.full(n, -1, np.int32)
        local[redo] = np.arange(redo.size, dtype=np.int32)  # only redone states are a search's targets
        # rows = every node (target of a forward edge), columns = the redone states that have an edge into it
        edges, row = _rows(np.asarray(lat.rev_indptr), nodes)
        src = local[np.asarray(lat.rev_indices)[edges]]
        keep = src >= 0
        m = nodes.size
        counts = np.bincount(row[keep], minlength=m)
        indptr = np.zeros(m + 2, np.int64)
        np.cumsum(counts, out=indptr[1:m + 1])
        indptr[m + 1] = indptr[m] + border.size
        data = np.concatenate([np.asarray(lat.rev_cost)[edges[keep]], cost[border].astype(np.float64) + self._OFFSET])
        cols = np.concatenate([src[keep], np.arange(redo.size, m, dtype=np.int32)])
        return data, cols, indptr, nodes

    def _subtrees(self, base: CostToGo, seeds: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The states whose descent in ``base`` reaches a seed (the seeds' subtrees of its Dijkstra tree), in
        breadth-first order from the seeds: level by level, each state's children in ascending order. A child of
        ``s`` is a lattice predecessor whose next state is ``s``: found along the lattice's reverse edges (whose
        rows are ascending), so no tree is built and the walk costs the subtrees' edges only. A seed met again
        below another seed is not walked twice (``mask`` marks every seed)."""
        lat = self.lattice
        fast = _compiled_for(lat)
        if fast is not None:
            return fast.subtrees(lat.rev_indptr, lat.rev_indices, lat.fwd_indptr, lat.fwd_indices, base.hop,
                                      mask.view(np.uint8), np.ascontiguousarray(seeds, np.int64))
        return self._subtrees_numpy(base, seeds, mask)

    def _subtrees_numpy(self, base: CostToGo, seeds: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """:meth:`_subtrees` level by level in numpy (agent/_repair.pyx's ``subtrees`` is the same walk)."""
        lat = self.lattice
        rev_ptr, rev_idx = np.asarray(lat.rev_indptr), np.asarray(lat.rev_indices)
        fwd_ptr, fwd_idx = np.asarray(lat.fwd_indptr), np.asarray(lat.fwd_indices)
        hop = base.hop
        levels, frontier = [seeds], seeds
        while frontier.size:
            edges, owner = _rows(rev_ptr, frontier)
            pred = rev_idx[edges]
            h = hop[pred]
            has = h != _NO_HOP
            pred, owner, h = pred[has], owner[has], h[has]
            child = (fwd_idx[fwd_ptr[pred].astype(np.int64) + h] == frontier[owner]) & ~mask[pred]
            frontier = pred[child]
            levels.append(frontier)
        return np.concatenate(levels)

    def blocked_states(self, blocked: tuple) -> np.ndarray:
        """Bool mask over states whose lattice point lies inside any blocked geometry."""
        lat = self.lattice
        res = lat.resolution
        xmin, ymin = lat.world.bounds[0], lat.world.bounds[1]
        mask_cells = np.zeros(lat.nx * lat.ny, bool)
        for geom in blocked:
            gx0, gy0, gx1, gy1 = geom.bounds
            ix0, ix1 = max(0, int(np.floor((gx0 - xmin) / res))), min(lat.nx - 1, int(np.ceil((gx1 - xmin) / res)))
            iy0, iy1 = max(0, int(np.floor((gy0 - ymin) / res))), min(lat.ny - 1, int(np.ceil((gy1 - ymin) / res)))
            if ix1 < ix0 or iy1 < iy0:
                continue
            ixs, iys = np.meshgrid(np.arange(ix0, ix1 + 1), np.arange(iy0, iy1 + 1))
            inside = shapely.intersects_xy(geom, xmin + ixs * res, ymin + iys * res)
            mask_cells[(iys[inside] * lat.nx + ixs[inside])] = True
        return np.repeat(mask_cells, NUM_HEADINGS)

    def _masked_reverse(self, blocked: tuple) -> csr_matrix:
        lat = self.lattice
        mask = self.blocked_states(blocked)
        rev_indptr = np.asarray(lat.rev_indptr)
        # an edge goes when its target (the row) or its source is blocked; temporaries only (robot processes
        # keep no per-edge arrays of their own)
        keep = ~(np.repeat(mask, np.diff(rev_indptr)) | mask[lat.rev_indices])
        kept_before = np.zeros(keep.size + 1, np.int32)
        np.cumsum(keep, dtype=np.int32, out=kept_before[1:])
        n = lat.n_states
        return csr_matrix((np.asarray(lat.rev_cost)[keep], np.asarray(lat.rev_indices)[keep],
                           kept_before[rev_indptr]), shape=(n, n))

    # ---------------------------------------------------------------- successors
    def successor_costs(self, s: int, ctg: CostToGo) -> tuple[np.ndarray, np.ndarray]:
        """For each edge leaving s: (target state, edge cost + cost-to-go of the target)."""
        lat = self.lattice
        a, b = lat.fwd_indptr[s], lat.fwd_indptr[s + 1]
        targets = lat.fwd_indices[a:b]
        return targets, lat.fwd_cost[a:b] + ctg.cost[targets]

    # ---------------------------------------------------------------- paths
    def state_sequence(self, s: int, ctg: CostToGo, max_steps: int | None = None) -> list[int]:
        """States from s to the goal following the Dijkstra tree; PlanningError when the goal is unreachable."""
        if not np.isfinite(ctg.cost[s]):
            raise PlanningError(f"goal {ctg.goal} is unreachable from state {s}")
        seq = [int(s)]
        limit = max_steps if max_steps is not None else self.lattice.n_states
        nxt = ctg.next_of(seq[-1])
        while nxt >= 0 and len(seq) <= limit:
            seq.append(nxt)
            nxt = ctg.next_of(nxt)
        return seq

    def state_sequences(self, starts: np.ndarray, ctg: CostToGo, max_steps: int) -> list[list[int]]:
        """:meth:`state_sequence` of each start with ``max_steps`` (the same lists), every start's next state
        looked up in one array operation per step (a congestion replan follows the path through each successor);
        PlanningError when some start cannot reach the goal."""
        cur = np.asarray(starts, np.int64).reshape(-1)
        if cur.size and not np.isfinite(ctg.cost[cur]).all():
            bad = int(cur[np.flatnonzero(~np.isfinite(ctg.cost[cur]))[0]])
            raise PlanningError(f"goal {ctg.goal} is unreachable from state {bad}")
        out = [[s] for s in cur.tolist()]
        live = np.arange(cur.size)
        for _ in range(max_steps):
            h = ctg.hop[cur[live]]
            go = h != _NO_HOP
            live, h = live[go], h[go]
            if live.size == 0:
                break
            nxt = ctg.fwd_indices[ctg.fwd_indptr[cur[live]].astype(np.int64) + h]
            cur[live] = nxt
            for i, s in zip(live.tolist(), nxt.tolist()):
                out[i].append(s)
        return out

    def _pieces_of(self, states: list[int]) -> tuple[np.ndarray, np.ndarray, list[tuple]]:
        """The states as an array, their poses, and the primitive piece of each edge between them."""
        lat = self.lattice
        seq = np.asarray(states, np.int64)
        ix, iy, k = lat.state_cell(seq)
        poses0 = lat.pose_of_cell(ix, iy, k)
        return seq, poses0, self._edge_pieces(states, k.tolist(), np.diff(ix).tolist(), np.diff(iy).tolist(),
                                              0, seq.size)

    def _edge_pieces(self, states, k: list, dix: list, diy: list, a: int, b: int) -> list[tuple]:
        """The primitive piece of each edge between the states a..b-1 of lists of headings ``k`` and cell steps
        ``dix``, ``diy`` (each step from one state to the next)."""
        try:
            return [self._pieces[(k[i], dix[i], diy[i], k[i + 1])] for i in range(a, b - 1)]
        except KeyError as exc:
            raise PlanningError(f"states {list(states)} are not joined by lattice edges: no primitive {exc}") from None

    @staticmethod
    def _timed_xy(poses0: np.ndarray, pieces: list[tuple]) -> tuple[np.ndarray, ...]:
        """(x, y, t, counts, samples) of the dense path through ``pieces`` (at least one) from ``poses0``:
        ``counts`` the samples of each piece, ``samples`` their (dx, dy, θ) rows."""
        counts = np.fromiter((pc[0].shape[0] for pc in pieces), np.int64, len(pieces))
        seg = np.concatenate([pc[0] for pc in pieces])
        t_rel = np.concatenate([pc[2] for pc in pieces])
        costs = np.fromiter((pc[4] for pc in pieces), np.float64, len(pieces))
        t_off = np.repeat(np.concatenate([[0.0], np.cumsum(costs)[:-1]]), counts)
        x = np.concatenate([poses0[:1, 0], np.repeat(poses0[:-1, 0], counts) + seg[:, 0]])
        y = np.concatenate([poses0[:1, 1], np.repeat(poses0[:-1, 1], counts) + seg[:, 1]])
        return x, y, np.concatenate([[0.0], t_off + t_rel]), counts, seg

    def path_from_states(self, states: list[int]) -> Path:
        """The dense timed path along a sequence of lattice states joined by edges."""
        seq, poses0, pieces = self._pieces_of(states)
        if not pieces:
            return Path(seq, poses0[:, 0].copy(), poses0[:, 1].copy(), poses0[:, 2].copy(), np.zeros(1),
                        np.zeros(1))
        x, y, t, counts, seg = self._timed_xy(poses0, pieces)
        s_rel = np.concatenate([pc[1] for pc in pieces])
        lengths = np.fromiter((pc[3] for pc in pieces), np.float64, len(pieces))
        s_off = np.repeat(np.concatenate([[0.0], np.cumsum(lengths)[:-1]]), counts)
        theta = np.unwrap(np.concatenate([poses0[:1, 2], seg[:, 2]]))
        return Path(seq, x, y, theta, np.concatenate([[0.0], s_off + s_rel]), t)

    def timed_xy_from_states(self, states: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, t) of :meth:`path_from_states`'s path, the same values, without its headings and arc length
        (what scoring a candidate needs)."""
        return self.timed_xy_of_many([states])[0]

    def timed_xy_of_many(self, sequences: list[list[int]]) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """:meth:`timed_xy_from_states` of each sequence, the same values (each piece's samples added to its
        start as :meth:`_timed_xy` adds them, its time offset the same running sum), with one pass over the
        lattice and one array operation of each kind for all of them (a congestion replan scores the paths
        through every successor). The answers are views of one array each for x, y and t."""
        lat = self.lattice
        flat = np.fromiter((s for seq in sequences for s in seq), np.int64)
        ix, iy, k = lat.state_cell(flat)
        poses = lat.pose_of_cell(ix, iy, k)
        kl, dix, diy = k.tolist(), np.diff(ix).tolist(), np.diff(iy).tolist()
        pieces: list[tuple] = []
        t_off: list[float] = []  # each piece's start time along its sequence (the running sum of costs)
        edge_from: list[int] = []  # the flat index of each piece's first state
        firsts: list[int] = []
        heads: list[int] = []  # where each sequence's values begin in the answer's arrays: its first point ...
        ends: list[int] = []  # ... then its pieces' samples, up to here
        a = end = 0
        for seq in sequences:
            b = a + len(seq)
            own = self._edge_pieces(seq, kl, dix, diy, a, b)
            acc = 0.0
            heads.append(end)
            end += 1
            for pc in own:
                t_off.append(acc)
                acc = acc + pc[4]
                end += pc[0].shape[0]
            ends.append(end)
            pieces += own
            edge_from += range(a, b - 1)
            firsts.append(a)
            a = b
        counts = np.fromiter((pc[0].shape[0] for pc in pieces), np.int64, len(pieces))
        x, y, t = np.empty(end), np.empty(end), np.empty(end)
        x[heads], y[heads], t[heads] = poses[firsts, 0], poses[firsts, 1], 0.0
        if pieces:
            where = np.ones(x.size, bool)
            where[heads] = False
            seg = np.concatenate([pc[0] for pc in pieces])
            x[where] = np.repeat(poses[edge_from, 0], counts) + seg[:, 0]
            y[where] = np.repeat(poses[edge_from, 1], counts) + seg[:, 1]
            t[where] = np.repeat(np.asarray(t_off), counts) + np.concatenate([pc[2] for pc in pieces])
        return [(x[h:e], y[h:e], t[h:e]) for h, e in zip(heads, ends)]

    def _build_pieces(self) -> dict[tuple[int, int, int, int], tuple]:
        """Per (start heading, dx, dy, end heading): the cheapest primitive's samples after its first, their arc
        length and time from the primitive's start, its length and its cost."""
        pieces: dict[tuple[int, int, int, int], tuple] = {}
        for prim in self.lattice.primitives.primitives:
            key = (prim.start_heading, prim.dx, prim.dy, prim.end_heading)
            if key in pieces and pieces[key][4] <= prim.cost:
                continue
            smp = prim.samples
            d = np.hypot(np.diff(smp[:, 0]), np.diff(smp[:, 1]))
            cum_s = np.cumsum(d)
            if prim.length > 1e-12:
                frac = cum_s / cum_s[-1]
            else:  # a turn in place: time follows the heading change
                dth = np.abs(np.diff(smp[:, 2]))
                frac = np.cumsum(dth) / max(float(dth.sum()), 1e-12)
            pieces[key] = (smp[1:].copy(), cum_s, frac * prim.cost, float(cum_s[-1]) if cum_s.size else 0.0,
                           float(prim.cost))
        return pieces

    def extract_path(self, s: int, ctg: CostToGo) -> Path:
        """The best path from state s to the goal as dense timed poses."""
        return self.path_from_states(self.state_sequence(s, ctg))

    def path_through(self, s: int, successor: int, ctg: CostToGo) -> Path:
        """The path that takes the edge s -> successor and then the best path to the goal."""
        return self.path_from_states([int(s)] + self.state_sequence(successor, ctg))
