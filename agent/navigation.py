"""What a robot needs before it moves: the scenario's lattice and planner, and the reachability of its goal."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.sparse.csgraph import connected_components

from voronav.agent.lattice import Lattice, build_lattice
from voronav.agent.planner import Planner
from voronav.agent.primitives import primitive_set
from voronav.world.errors import PlanningError, ScenarioError
from voronav.world.scenario import Scenario


def scenario_lattice(scenario: Scenario, *, resolution: float | None = None, use_cache: bool = True,
                     cache_root: Path | None = None) -> Lattice:
    """The lattice for a scenario's map and robot, at its planner resolution unless ``resolution`` is given."""
    robot, planner = scenario.robot, scenario.planner
    prims = primitive_set(resolution=resolution or planner.resolution, turning_radius=robot.turning_radius,
                          v_max=robot.v_max, omega_max=robot.omega_max, reverse=planner.reverse)
    return build_lattice(scenario.world, prims, robot.radius, planner.margin, use_cache=use_cache,
                         cache_root=cache_root)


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
