import math

import numpy as np
import pytest
import shapely

from voronav.tools.inprocess import run_inprocess
from voronav.world.corridors import detect_corridors
from voronav.world.metrics import validate_run
from voronav.world.scenario import load_scenario, scenario_from_dict
from voronav.world.sim import Limits


@pytest.fixture(scope="module")
def env1_five_full():
    return run_inprocess(load_scenario("env1", agents=5, spacing=4.0), variant="full")


@pytest.mark.slow
def test_full_method_reaches_every_goal_without_contact(env1_five_full):
    m = env1_five_full.metrics
    assert m.success_rate == 1.0 and m.collided == 0 and m.deadlocked == 0
    assert m.min_separation > 0
    sc = env1_five_full.scenario
    # the independent validator agrees: no overlap, no obstacle, within the drive's limits
    assert validate_run(sc.world, env1_five_full.poses, sc.robot.radius, Limits.from_robot(sc.robot), sc.dt) == []


def test_independent_baseline_collides_like_the_papers():
    m = run_inprocess(load_scenario("env1", agents=5, spacing=4.0), variant="independent").metrics
    assert m.collided >= 3 and m.success_rate < 1.0  # the paper's AD* column: 4 of 5 collided
    assert m.path_length == pytest.approx(38.3, abs=1.5)


@pytest.mark.slow
def test_seeded_run_twice_gives_identical_trajectories():
    sc = load_scenario("env1", agents=4, spacing=4.0, seed=3)
    lossy = scenario_from_dict({"map": {"builtin": "env1"}, "agents": {"generator": "rows", "count": 4},
                                "seed": 3, "time_limit": 20.0,
                                "channel": {"beacons": {"delay_ms": 100.0, "jitter_ms": 50.0, "loss": 0.2}}},
                               source="lossy")
    for scenario in (sc, lossy):
        a = run_inprocess(scenario, variant="full")
        b = run_inprocess(scenario, variant="full")
        np.testing.assert_array_equal(a.poses, b.poses)
        assert a.metrics.to_dict() | {"wall_time": 0, "tick_p50_ms": 0, "tick_p99_ms": 0} == \
            b.metrics.to_dict() | {"wall_time": 0, "tick_p50_ms": 0, "tick_p99_ms": 0}


# two robots that both want the same single-robot corridor from opposite sides; a second corridor exists
SWAP = {
    "name": "swap",
    "time_limit": 120.0,
    "map": {"bounds": [0, 0, 12, 16],
            "obstacles": [[[0, 6.5], [2.5, 6.5], [2.5, 9.5], [0, 9.5]],
                          [[3.5, 6.5], [8.5, 6.5], [8.5, 9.5], [3.5, 9.5]],
                          [[9.5, 6.5], [12, 6.5], [12, 9.5], [9.5, 9.5]]]},
    "agents": {"list": [{"start": [3, 14, -1.5708], "goal": [3.5, 2, 0]},
                        {"start": [3.5, 2, 1.5708], "goal": [3, 14, 0]}]},
}


def test_corridor_is_used_one_direction_at_a_time():
    sc = scenario_from_dict(SWAP, source="swap")
    corridors = detect_corridors(sc.world, sc.robot.radius)
    assert len(corridors) == 2
    result = run_inprocess(sc, variant="full")
    m = result.metrics
    assert m.success_rate == 1.0 and m.collided == 0
    assert m.bookings_granted >= 2 and m.bookings_denied >= 1  # one of them met Case 3
    # never two robots inside one corridor moving opposite ways
    poses = result.poses
    for c in corridors:
        inside = shapely.contains_xy(c.polygon, poses[:, :, 0], poses[:, :, 1])
        assert not np.any(inside.all(axis=1)), f"both robots inside corridor {c.id} at once"


def test_independent_variant_ignores_neighbours():
    sc = scenario_from_dict(SWAP, source="swap")
    m = run_inprocess(sc, variant="independent").metrics
    assert m.collided == 2 and m.bookings_granted == 0 and m.replans == 0
    assert math.isclose(m.success_rate, 0.0)
