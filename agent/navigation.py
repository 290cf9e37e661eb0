"""What a robot needs before it moves: the scenario's lattice and planner, and the reachability of its goal."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components

from voronav.agent.lattice import Lattice, build_lattice
from voronav.agent.planner import Planner
from voronav.agent.primitives import primitive_set
from voronav.world.errors import PlanningError, ScenarioError
from voronav.world.scenario import Scenario


def scenario_lattice(scenario: Scenario, *, resolution: float | None = None, use_cache: bool = True,
                     cache_root: Path | None = None, progress=None) -> Lattice:
    """The lattice for a scenario's map and robot, at its planner resolution unless ``resolution`` is given."""
    robot, planner = scenario.robot, scenario.planner
    prims = primitive_set(resolution=resolution or planner.resolution, turning_radius=robot.turning_radius,
                          v_max=robot.v_max, omega_max=robot.omega_max, reverse=planner.reverse)
    return build_lattice(scenario.world, prims, robot.radius, planner.margin, use_cache=use_cache,
                         cache_root=cache_root, progress=progress)


def unreachable_agents(scenario: Scenario, lattice: Lattice) -> list[tuple[int, str]]:
    """(agent id, reason) for every agent whose goal the lattice cannot reach from its start.

    Strongly connected components answer most agents at once; an agent whose start and goal fall in different
    components gets an exact backward Dijkstra from its goal.
    """
    _, comp = connected_components(lattice.reverse_graph, directed=True, connection="strong")
    planner = Planner(lattice, cache_size=2)
    bad: list[tuple[int, str]] = []
    for agent in scenario.agents:
        try:
            s = lattice.nearest_state(*agent.start, search_radius=scenario.robot.radius)
        except PlanningError:
            bad.append((agent.id, f"start ({agent.start[0]:.2f}, {agent.start[1]:.2f}) has no free lattice state "
                                  f"nearby"))
            continue
        goals = lattice.goal_states(agent.goal[0], agent.goal[1], scenario.goal_tolerance)
        if goals.size == 0:
            bad.append((agent.id, f"goal ({agent.goal[0]:.2f}, {agent.goal[1]:.2f}) has no free lattice state "
                                  f"within the goal tolerance"))
            continue
        if np.any(comp[goals] == comp[s]):
            continue
        ctg = planner.cost_to_go((agent.goal[0], agent.goal[1]), tolerance=scenario.goal_tolerance)
        if not np.isfinite(ctg.cost[s]):
            bad.append((agent.id, f"goal ({agent.goal[0]:.2f}, {agent.goal[1]:.2f}) is unreachable from start "
                                  f"({agent.start[0]:.2f}, {agent.start[1]:.2f}) on the lattice"))
    return bad


def check_reachable(scenario: Scenario, lattice: Lattice) -> None:
    """ScenarioError naming the first agents whose goals are unreachable."""
    bad = unreachable_agents(scenario, lattice)
    if bad:
        lines = "; ".join(f"agents[{i}]: {why}" for i, why in bad[:5])
        more = f" (and {len(bad) - 5} more)" if len(bad) > 5 else ""
        raise ScenarioError(lines + more, source=scenario.source, key="agents")


TIME_LIMIT_FACTOR = 3.0  # a derived time limit: this many times the longest independent travel time ...
TIME_LIMIT_MARGIN = 60.0  # ... plus this many seconds


def independent_travel_times(scenario: Scenario, lattice: Lattice) -> np.ndarray:
    """Each robot's travel time (s) from its start to its goal alone, estimated at v_max along the shortest
    8-connected path over the lattice points its disk fits at (within about 10 % of its lattice path's cost;
    one grid search per goal, much cheaper than the lattice's)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    nx, ny, res = lattice.nx, lattice.ny, lattice.resolution
    ok = np.asarray(lattice.valid[::16]).reshape(ny, nx)
    rows, cols, dist = [], [], []
    idx = np.arange(nx * ny).reshape(ny, nx)
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        # a: points with a neighbour at (+dx, +dy); b: those neighbours
        a = idx[0:ny - dy, max(0, -dx):nx - max(0, dx)]
        b = idx[dy:ny, max(0, dx):nx + min(0, dx)]
        both = ok.ravel()[a.ravel()] & ok.ravel()[b.ravel()]
        rows.append(a.ravel()[both])
        cols.append(b.ravel()[both])
        dist.append(np.full(int(both.sum()), res * math.hypot(dx, dy)))
    graph = coo_matrix((np.concatenate(dist), (np.concatenate(rows), np.concatenate(cols))),
                       shape=(nx * ny, nx * ny)).tocsr()
    xmin, ymin = lattice.world.bounds[0], lattice.world.bounds[1]

    def point(x: float, y: float) -> int:
        return int(np.clip(round((y - ymin) / res), 0, ny - 1)) * nx + int(np.clip(round((x - xmin) / res), 0, nx - 1))

    goals = np.array([point(a.goal[0], a.goal[1]) for a in scenario.agents])
    starts = np.array([point(a.start[0], a.start[1]) for a in scenario.agents])
    out = np.empty(len(goals))
    for lo in range(0, len(goals), 64):  # a few goals at a time: one row of distances per goal
        d = dijkstra(graph, directed=False, indices=goals[lo:lo + 64])
        out[lo:lo + 64] = d[np.arange(d.shape[0]), starts[lo:lo + 64]]
    return out / scenario.robot.v_max


def with_time_limit(scenario: Scenario, lattice: Lattice) -> Scenario:
    """The scenario with its time limit: its own, or (when it sets none) ``TIME_LIMIT_FACTOR`` times the
    longest independent travel time plus ``TIME_LIMIT_MARGIN``, rounded up to whole seconds."""
    if scenario.time_limit is not None:
        return scenario
    longest = float(np.max(independent_travel_times(scenario, lattice)))
    if not math.isfinite(longest):
        longest = 0.0  # a goal the grid does not reach (check_reachable names it): the margin alone
    return replace(scenario, time_limit=float(math.ceil(TIME_LIMIT_FACTOR * longest + TIME_LIMIT_MARGIN)))
