"""ARA* / A* over the real env1 lattice, cross-checked against the planner's exact backward Dijkstra."""

from __future__ import annotations

import math

import numpy as np
import pytest

from voronav.agent.lattice import build_lattice
from voronav.agent.planner import Planner
from voronav.agent.primitives import NUM_HEADINGS, primitive_set
from voronav.agent.search import SearchResult, ara_star, astar, euclidean_heuristic, path_cost
from voronav.world.environments import env1_map
from voronav.world.errors import PlanningError

EPSILONS = (3.0, 2.0, 1.5, 1.0)
N_QUERIES = 10


def _band(world):
    """(y_min, y_max) of env1's band of shelving: the span of its obstacles."""
    ys = [b for poly in world.obstacles for b in (poly.bounds[1], poly.bounds[3])]
    return min(ys), max(ys)


BAND = _band(env1_map())


@pytest.fixture(scope="module")
def lattice(tmp_path_factory):
    return build_lattice(env1_map(), primitive_set(), 0.3, 0.05, cache_root=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def planner(lattice):
    return Planner(lattice, cache_size=N_QUERIES + 4)


def _valid_states(lattice, y_min=-math.inf, y_max=math.inf):
    states = np.flatnonzero(lattice.valid)
    y = lattice.state_pose(states)[:, 1]
    return states[(y >= y_min) & (y <= y_max)]


@pytest.fixture(scope="module")
def queries(lattice, planner):
    """(start state, goal point, goal states, ARA* result, exact cost-to-go field) for seeded random queries; every
    other query crosses the shelving band (start above it, goal below)."""
    rng = np.random.default_rng(20240611)
    every = _valid_states(lattice)
    above = _valid_states(lattice, y_min=BAND[1] + 0.5)
    below = _valid_states(lattice, y_max=BAND[0] - 0.5)
    out = []
    for i in range(N_QUERIES):
        starts, goals = (above, below) if i % 2 == 0 else (every, every)
        start = int(rng.choice(starts))
        gx, gy, _ = lattice.state_pose(int(rng.choice(goals)))
        goal = (float(gx), float(gy))
        goal_states = lattice.goal_states(*goal)
        assert goal_states.size == NUM_HEADINGS
        result = ara_star(lattice, start, goal_states, epsilons=EPSILONS)
        out.append((start, goal, goal_states, result, planner.cost_to_go(goal)))
    return out


def _edge_cost(lattice, s, t):
    a, b = lattice.fwd_indptr[s], lattice.fwd_indptr[s + 1]
    targets = np.asarray(lattice.fwd_indices[a:b])
    hit = np.flatnonzero(targets == t)
    assert hit.size >= 1, f"no lattice edge {s} -> {t}"
    return float(np.asarray(lattice.fwd_cost[a:b])[hit].min())


# ------------------------------------------------------------------ heuristic
def test_every_edge_costs_at_least_its_chord_over_vmax(lattice):
    """The claim behind the default heuristic's consistency, over every edge of the lattice."""
    src = np.repeat(np.arange(lattice.n_states), np.diff(lattice.fwd_indptr))
    dst = np.asarray(lattice.fwd_indices)
    p, q = lattice.state_pose(src), lattice.state_pose(dst)
    chord = np.hypot(q[:, 0] - p[:, 0], q[:, 1] - p[:, 1])
    cost = np.asarray(lattice.fwd_cost)
    assert cost.size == lattice.n_edges > 0
    assert np.all(cost > 0)
    assert np.all(cost >= chord / lattice.primitives.v_max - 1e-9)


def test_default_heuristic_is_consistent_and_admissible(lattice, queries):
    src = np.repeat(np.arange(lattice.n_states), np.diff(lattice.fwd_indptr))
    dst = np.asarray(lattice.fwd_indices)
    cost = np.asarray(lattice.fwd_cost)
    for _, _, goal_states, _, ctg in queries[:3]:
        h = euclidean_heuristic(lattice, goal_states)
        assert h.shape == (lattice.n_states,)
        assert np.all(h[goal_states] == 0.0)
        assert np.all(h <= ctg.cost)  # admissible (trivially where the goal is unreachable: inf)
        assert np.all(h[src] <= cost + h[dst])  # consistent, on every edge
        # and it is the straight-line time to the goal point (up to the 1e-6 deflation)
        some = np.arange(0, lattice.n_states, 997)
        p = lattice.state_pose(some)
        g = lattice.state_pose(int(goal_states[0]))
        direct = np.hypot(p[:, 0] - g[0], p[:, 1] - g[1]) / lattice.primitives.v_max
        np.testing.assert_allclose(h[some], direct, rtol=2e-6, atol=1e-12)


# ------------------------------------------------------------------ optimality and bounds
def test_optimal_cost_matches_backward_dijkstra(queries):
    for start, goal, _, result, ctg in queries:
        optimal = float(ctg.cost[start])
        assert math.isfinite(result.cost) == math.isfinite(optimal), (start, goal)
        if math.isfinite(optimal):
            # the field stores float32 (ample: 1e-6 relative); ARA* adds its float64 edge costs
            assert result.cost == pytest.approx(optimal, rel=1e-6), (start, goal)
        assert result.iterations[-1][0] == 1.0
        assert result.epsilon == 1.0


def test_each_iteration_respects_its_bound(queries):
    for start, goal, _, result, ctg in queries:
        optimal = float(ctg.cost[start])
        assert [it[0] for it in result.iterations] == list(EPSILONS)
        costs = [it[1] for it in result.iterations]
        assert all(b <= a + 1e-12 for a, b in zip(costs, costs[1:])), costs  # anytime: never worse
        for eps, cost, exp, seconds in result.iterations:
            tol = 1e-6 * max(1.0, optimal)  # the field's float32
            assert cost <= eps * optimal + tol, (start, goal, eps, cost, optimal)
            assert cost >= optimal - tol
            assert exp >= 0 and seconds >= 0
        assert sum(it[2] for it in result.iterations) == result.expansions


def test_returned_path_is_connected_and_costs_what_is_reported(lattice, planner, queries):
    for start, _, goal_states, result, _ in queries:
        assert isinstance(result, SearchResult)
        states = result.states
        assert states[0] == start and states[-1] in set(goal_states.tolist())
        assert all(isinstance(s, int) for s in states)
        assert len(set(states)) == len(states)  # no cycles
        total = sum(_edge_cost(lattice, s, t) for s, t in zip(states[:-1], states[1:]))
        assert total == pytest.approx(result.cost, abs=1e-9)
        assert path_cost(lattice, states) == pytest.approx(result.cost, abs=1e-9)
        assert planner.path_from_states(states).duration == pytest.approx(result.cost, abs=1e-6)


def test_astar_equals_last_arastar_iteration(lattice, queries):
    for start, _, goal_states, result, ctg in queries[:4]:
        a = astar(lattice, start, goal_states)
        assert [it[0] for it in a.iterations] == [1.0]
        assert a.cost == pytest.approx(float(ctg.cost[start]), abs=1e-6)
        # reusing earlier iterations' effort never loses to a fresh A* by much; here just check both are optimal
        assert a.cost == pytest.approx(result.cost, abs=1e-6)


def test_uninformed_heuristics_still_optimal(lattice, queries):
    start, _, goal_states, _, ctg = queries[0]
    euclid = astar(lattice, start, goal_states)
    zeros = astar(lattice, start, goal_states, heuristic=np.zeros(lattice.n_states))  # Dijkstra
    assert zeros.cost == pytest.approx(float(ctg.cost[start]), abs=1e-6)
    assert zeros.expansions >= euclid.expansions
    # the exact cost-to-go as heuristic (perfect information): only states on (near-)optimal paths are expanded
    exact = astar(lattice, start, goal_states, heuristic=lambda s: np.where(np.isfinite(ctg.cost), ctg.cost, 1e9)[s])
    assert exact.cost == pytest.approx(float(ctg.cost[start]), abs=1e-6)
    assert len(exact.states) - 1 <= exact.expansions <= euclid.expansions


# ------------------------------------------------------------------ edge cases
def test_start_inside_goal_set(lattice, queries):
    _, _, goal_states, _, _ = queries[0]
    r = ara_star(lattice, int(goal_states[3]), goal_states)
    assert r.cost == 0.0 and r.states == [int(goal_states[3])] and r.expansions == 0


def test_unreachable_goal_gives_inf(lattice):
    """A state inside the shelving has no incoming edge: unreachable, as backward Dijkstra agrees."""
    blocked = np.flatnonzero(~np.asarray(lattice.valid))
    pose = lattice.state_pose(blocked)
    inside = blocked[(pose[:, 1] > BAND[0] + 1) & (pose[:, 1] < BAND[1] - 1)]
    goal = int(inside[0])
    assert lattice.rev_indptr[goal + 1] == lattice.rev_indptr[goal]
    start = int(_valid_states(lattice, y_min=30.0)[0])
    r = ara_star(lattice, start, np.array([goal]))
    assert r.cost == math.inf and r.states == [] and not r.found
    assert len(r.iterations) == 1 and r.iterations[0][1] == math.inf


def test_invalid_queries_raise(lattice, queries):
    _, _, goal_states, _, _ = queries[0]
    invalid = int(np.flatnonzero(~np.asarray(lattice.valid))[0])
    for bad in (invalid, -1, lattice.n_states):
        with pytest.raises(PlanningError):
            ara_star(lattice, bad, goal_states)
    start = int(_valid_states(lattice)[0])
    with pytest.raises(PlanningError):
        ara_star(lattice, start, np.zeros(0, np.int64))
    with pytest.raises(PlanningError):
        ara_star(lattice, start, goal_states, epsilons=(2.0, 0.5))
    with pytest.raises(PlanningError):
        ara_star(lattice, start, goal_states, heuristic=np.zeros(3))


def test_time_limit(lattice, queries):
    # the slowest query (most expansions at ε=1)
    start, _, goal_states, result, ctg = max(queries, key=lambda q: q[3].iterations[-1][2])
    assert result.iterations[-1][2] > 2000
    cut = astar(lattice, start, goal_states, time_limit=0.0)
    assert not cut.found and cut.states == [] and cut.iterations == [] and 0 < cut.expansions < 2000
    generous = ara_star(lattice, start, goal_states, time_limit=60.0)
    assert generous.cost == pytest.approx(float(ctg.cost[start]), abs=1e-6)
    assert [it[0] for it in generous.iterations] == list(EPSILONS)
