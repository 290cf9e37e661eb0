"""Single-query anytime search over the lattice: ARA* (Likhachev, Gordon & Thrun 2003) and A*.

The paper plans with SBPL's AD*/ARA*; voronav's :class:`agent.planner.Planner` instead runs one backward Dijkstra
per goal (exact cost-to-go from every state). This module is the paper-faithful comparison and a cross-check of
optimality: a forward, single-query weighted A* with inflation ε that reuses its search effort across a decreasing
schedule of ε (INCONS list, OPEN re-keyed, CLOSED cleared), publishing after each iteration a solution whose cost
is at most ε times the optimum. With ε = 1 and a consistent heuristic it is plain A* and optimal.

The default heuristic is the Euclidean distance from a state's lattice point to the nearest goal point divided by
the primitives' ``v_max``. Every edge's cost (travel time) is at least its chord length / ``v_max`` (straight and
arc primitives travel at most at ``v_max`` along a path at least as long as the chord; turns in place have zero
chord), so by the triangle inequality the heuristic is consistent, hence admissible. (Stored primitive costs are
rounded to 1e-9 s, which can undercut chord / v_max by ~1e-9 relative; the heuristic is deflated by 1e-6 relative
to stay exactly consistent.)

Implementation notes (pure Python + numpy, measured on env1 at 0.25 m, ~262k states, 1.3M edges): g-values, the
heuristic and the back-pointers live in Python lists during the search (indexing a list is several times cheaper
than indexing a numpy array element by element), CLOSED is a bytearray, OPEN is a ``heapq`` with lazy deletion
(an entry whose state is already CLOSED is skipped: a fresher entry for a state always has a smaller key, so it is
popped first), and each expanded row's successors come from CSR slices turned into lists.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from voronav.agent.lattice import Lattice
from voronav.agent.primitives import NUM_HEADINGS
from voronav.world.errors import PlanningError

__all__ = ["SearchResult", "ara_star", "astar", "euclidean_heuristic", "path_cost"]

# How many expansions between two looks at the clock when a time limit is set.
_CLOCK_EVERY = 512
# Primitive costs are stored rounded (to 1e-9 s), so an edge's cost can fall short of chord / v_max by ~1e-9 relative;
# deflating the Euclidean heuristic by this factor keeps it exactly consistent (and costs nothing measurable).
_HEURISTIC_DEFLATION = 1.0 - 1e-6


@dataclass(frozen=True)
class SearchResult:
    """The outcome of a search.

    ``cost`` is the travel time (s) of the returned path (``inf`` if none was found), ``states`` the lattice states
    from start to a goal state (empty if none), ``expansions`` the total number of state expansions (including an
    iteration cut short by the time limit), and ``iterations`` one ``(epsilon, cost, expansions, seconds)`` tuple
    per *completed* ARA* iteration: the inflation, the cost of the solution published then (its sub-optimality
    bound is ``epsilon``), and the expansions and wall time of that iteration alone.
    """

    cost: float
    states: list[int]
    expansions: int
    iterations: list[tuple[float, float, int, float]] = field(default_factory=list)

    @property
    def found(self) -> bool:
        return math.isfinite(self.cost)

    @property
    def epsilon(self) -> float:
        """The sub-optimality bound of the returned solution (``inf`` when no iteration completed)."""
        return self.iterations[-1][0] if self.iterations else math.inf

    @property
    def seconds(self) -> float:
        """Wall time summed over the completed iterations."""
        return float(sum(it[3] for it in self.iterations))


# ------------------------------------------------------------------ heuristic
def euclidean_heuristic(lattice: Lattice, goal_states: np.ndarray) -> np.ndarray:
    """float64 [n_states]: distance from each state's point to the nearest goal point, divided by ``v_max``
    (times ``1 - 1e-6``, a margin against the rounding of stored primitive costs); 0 at goal points."""
    goal_states = np.asarray(goal_states, np.int64)
    cells = np.unique(goal_states // NUM_HEADINGS)
    res = lattice.resolution
    gx = cells % lattice.nx * res
    gy = cells // lattice.nx * res
    px = np.arange(lattice.nx) * res
    py = np.arange(lattice.ny) * res
    best = np.full((lattice.ny, lattice.nx), np.inf)
    chunk = 64
    for i in range(0, cells.size, chunk):
        dx = px[None, None, :] - gx[i:i + chunk, None, None]
        dy = py[None, :, None] - gy[i:i + chunk, None, None]
        np.minimum(best, np.sqrt(dx * dx + dy * dy).min(axis=0), out=best)
    return np.repeat(best.ravel() * (_HEURISTIC_DEFLATION / float(lattice.primitives.v_max)), NUM_HEADINGS)


def _heuristic_values(lattice: Lattice, goals: np.ndarray, heuristic) -> np.ndarray:
    n = lattice.n_states
    if heuristic is None:
        h = euclidean_heuristic(lattice, goals)
    elif callable(heuristic):
        h = np.asarray(heuristic(np.arange(n, dtype=np.int64)), np.float64)
    else:
        h = np.asarray(heuristic, np.float64)
    if h.shape != (n,):
        raise PlanningError(f"heuristic must give one value per state ({n}), got shape {h.shape}")
    return h


# ------------------------------------------------------------------ helpers
def _edge_cost(lattice: Lattice, s: int, t: int) -> float:
    a, b = int(lattice.fwd_indptr[s]), int(lattice.fwd_indptr[s + 1])
    hit = np.flatnonzero(np.asarray(lattice.fwd_indices[a:b]) == t)
    if hit.size == 0:
        raise PlanningError(f"no lattice edge from state {s} to {t}")
    return float(np.asarray(lattice.fwd_cost[a:b])[hit].min())


def path_cost(lattice: Lattice, states: Sequence[int]) -> float:
    """Summed edge costs along a state sequence (the cheapest edge between each pair); PlanningError on a gap."""
    total = 0.0
    for s, t in zip(states[:-1], states[1:]):
        total += _edge_cost(lattice, int(s), int(t))
    return total


def _check_query(lattice: Lattice, start, goal_states) -> tuple[int, np.ndarray]:
    n = lattice.n_states
    try:
        s = int(start)
    except (TypeError, ValueError):
        raise PlanningError(f"start {start!r} is not a state index") from None
    if not (0 <= s < n) or not bool(lattice.valid[s]):
        raise PlanningError(f"start {start} is not a valid lattice state")
    goals = np.unique(np.asarray(goal_states, np.int64).ravel())
    if goals.size == 0:
        raise PlanningError("empty goal set")
    if goals[0] < 0 or goals[-1] >= n:
        raise PlanningError(f"goal states out of range [0, {n})")
    return s, goals


# ------------------------------------------------------------------ search
def ara_star(lattice: Lattice, start: int, goal_states: np.ndarray, *,
             epsilons: Sequence[float] = (3.0, 2.0, 1.5, 1.0), time_limit: float | None = None,
             heuristic: np.ndarray | Callable[[np.ndarray], np.ndarray] | None = None) -> SearchResult:
    """ARA* from ``start`` to any of ``goal_states`` over the forward lattice edges.

    ``epsilons`` is the decreasing inflation schedule (each ≥ 1); after each iteration the best path found is
    published with sub-optimality bound ε. ``time_limit`` (seconds, wall clock) stops the search early: the last
    completed iteration's solution is returned (none if the first did not complete). ``heuristic`` is ``None``
    (Euclidean distance to the nearest goal point / v_max), an array of one value per state, or a callable mapping
    an int array of states to their values (called once on all states); it should be consistent and 0 at goals
    for the ε bounds to hold.
    """
    eps_list = [float(e) for e in epsilons]
    if not eps_list:
        raise PlanningError("empty epsilon schedule")
    if any(not (e >= 1.0) for e in eps_list):
        raise PlanningError(f"inflation factors must be >= 1, got {eps_list}")
    s0, goals = _check_query(lattice, start, goal_states)
    t_start = time.perf_counter()
    deadline = None if time_limit is None else t_start + float(time_limit)

    n = lattice.n_states
    if bool(np.isin(s0, goals)):
        return SearchResult(0.0, [s0], 0, [(e, 0.0, 0, 0.0) for e in eps_list[-1:]])

    h = _heuristic_values(lattice, goals, heuristic).tolist()
    indptr = np.asarray(lattice.fwd_indptr)
    indices = np.asarray(lattice.fwd_indices)
    costs = np.asarray(lattice.fwd_cost)
    inf = math.inf
    g = [inf] * n
    bp = [-1] * n
    is_goal = bytearray(n)
    is_goal_view = np.frombuffer(is_goal, dtype=np.uint8)
    is_goal_view[goals] = 1
    g[s0] = 0.0

    goal_g = inf  # the best g over goal states (the virtual goal's g)
    goal_state = -1
    heap: list[tuple[float, int]] = [(eps_list[0] * h[s0], s0)]
    incons: list[int] = []
    iterations: list[tuple[float, float, int, float]] = []
    best_cost, best_states = inf, []
    expansions = 0
    heappush, heappop = heapq.heappush, heapq.heappop
    timed_out = False

    closed = bytearray(n)  # CLOSED of the previous ε (read when re-keying OPEN)
    for it, eps in enumerate(eps_list):
        t_it = time.perf_counter()
        if it > 0:
            # OPEN <- OPEN ∪ INCONS, re-keyed with the new ε; CLOSED <- ∅.
            open_states = {s for _, s in heap if not closed[s]}
            open_states.update(incons)
            heap = [(g[s] + eps * h[s], s) for s in open_states]
            heapq.heapify(heap)
            incons = []
        closed = bytearray(n)
        it_exp = 0
        # ImprovePath: expand while the goal's key exceeds the smallest key in OPEN.
        while heap:
            f, s = heappop(heap)
            if closed[s]:
                continue
            if goal_g <= f:
                heappush(heap, (f, s))
                break
            closed[s] = 1
            it_exp += 1
            if deadline is not None and it_exp % _CLOCK_EVERY == 0 and time.perf_counter() > deadline:
                timed_out = True
                break
            gs = g[s]
            a = indptr[s]
            b = indptr[s + 1]
            for t, c in zip(indices[a:b].tolist(), costs[a:b].tolist()):
                gt = gs + c
                if gt < g[t]:
                    g[t] = gt
                    bp[t] = s
                    if is_goal[t]:
                        if gt < goal_g:
                            goal_g, goal_state = gt, t
                    elif closed[t]:
                        incons.append(t)
                    else:
                        heappush(heap, (gt + eps * h[t], t))
        expansions += it_exp
        if timed_out:
            break
        if goal_state >= 0:
            seq = [goal_state]
            while seq[-1] != s0:
                seq.append(bp[seq[-1]])
            seq.reverse()
            best_states = seq
            best_cost = path_cost(lattice, seq)
        iterations.append((eps, best_cost, it_exp, time.perf_counter() - t_it))
        if goal_state < 0:  # OPEN ran dry: no goal state is reachable, at any ε
            break
        if deadline is not None and time.perf_counter() > deadline:
            break
    return SearchResult(best_cost, best_states, expansions, iterations)


def astar(lattice: Lattice, start: int, goal_states: np.ndarray, *, time_limit: float | None = None,
          heuristic: np.ndarray | Callable[[np.ndarray], np.ndarray] | None = None) -> SearchResult:
    """Plain (optimal) A*: ARA* with the single inflation ε = 1."""
    return ara_star(lattice, start, goal_states, epsilons=(1.0,), time_limit=time_limit, heuristic=heuristic)
