import math

import numpy as np
import pytest

from voronav.agent.navigation import check_reachable, scenario_lattice, unreachable_agents
from voronav.world.errors import ScenarioError
from voronav.world.scenario import load_scenario, scenario_from_dict

# a room with a closed box in one corner: a goal inside the box is free space but unreachable
ROOM = {
    "name": "boxed",
    "map": {"bounds": [0, 0, 10, 10],
            "obstacles": [[[6, 6], [10, 6], [10, 6.5], [6.5, 6.5], [6.5, 10], [6, 10]]]},
    "agents": {"list": [{"start": [1, 1, 0], "goal": [3, 8, 0]},
                        {"start": [1, 3, 0], "goal": [8.5, 8.5, 0]}]},
}


def test_unreachable_goal_is_named():
    sc = scenario_from_dict(ROOM, source="boxed.toml")
    lat = scenario_lattice(sc)
    assert [i for i, _ in unreachable_agents(sc, lat)] == [1]
    with pytest.raises(ScenarioError) as err:
        check_reachable(sc, lat)
    msg = str(err.value)
    assert "boxed.toml" in msg and "agents[1]" in msg and "unreachable" in msg


def test_reachable_scenario_passes():
    data = dict(ROOM, agents={"list": ROOM["agents"]["list"][:1]})
    sc = scenario_from_dict(data, source="ok.toml")
    check_reachable(sc, scenario_lattice(sc))


def test_a_scenario_without_a_time_limit_gets_one_from_the_travel_times():
    from dataclasses import replace

    from voronav.agent.navigation import independent_travel_times, with_time_limit
    from voronav.agent.planner import Planner

    sc = load_scenario("env1", agents=6)
    lat = scenario_lattice(sc)
    times = independent_travel_times(sc, lat)
    planner = Planner(lat)
    exact = [planner.cost_to_go(a.goal[:2], tolerance=sc.goal_tolerance).cost[lat.nearest_state(*a.start)]
             for a in sc.agents]
    assert np.allclose(times, exact, rtol=0.12)  # the grid estimate is close to each lattice path's cost
    free = with_time_limit(replace(sc, time_limit=None), lat)
    assert free.time_limit == math.ceil(3 * max(times) + 60)
    assert with_time_limit(sc, lat) is sc  # a scenario's own limit stands
