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


# ------------------------------------------------------------------------------------------- the stop rule
def test_a_run_is_not_ended_by_stalling_alone():
    """Two robots head-on in a 1.4 m passage: one waits a long while (stalled, by the old rule's measure) and
    then gets through; the run goes on until both arrive instead of ending when both had stalled."""
    from pathlib import Path

    sc = load_scenario(str(Path(__file__).resolve().parents[1] / "data" / "passage_1_4.toml"))
    result = run_inprocess(sc)
    assert result.end_reason == "all arrived" and result.metrics.arrived == 2 and result.metrics.collided == 0


def _still_state(sc, t, positions, arrived=None):
    from dataclasses import replace as dreplace

    from voronav.world.sim import world_from_scenario

    _, st = world_from_scenario(sc)
    arr = np.zeros(len(sc.agents), bool) if arrived is None else np.asarray(arrived)
    return dreplace(st, t=float(t), x=np.asarray(positions)[:, 0].copy(), y=np.asarray(positions)[:, 1].copy(),
                    arrived=arr)


def test_a_deadlock_is_proven_only_by_a_long_standstill_of_robots_that_all_wait_on_each_other():
    from voronav.world.fleet import DeadlockProof
    from voronav.world.messages import WaitKind

    sc = load_scenario("env1", agents=3)
    pos = np.array([[5.0, 5.0], [6.0, 5.0], [7.0, 5.0]])

    def run(waits, *, move=None, arrived=None, seconds=61):
        proof = DeadlockProof(sc_ids, window=60.0)
        for rid, (kind, on) in waits.items():
            proof.report(rid, kind, on)
        for t in range(seconds + 1):
            p = pos.copy()
            if move is not None and t == move:
                p[0, 0] += 0.2
            proof.observe(_still_state(sc, t, p, arrived))
        return proof.proven

    sc_ids = [a.id for a in sc.agents]
    cycle = {0: (WaitKind.CELL, [1]), 1: (WaitKind.QUEUE, [2]), 2: (WaitKind.BLOCKED, [0])}
    assert run(cycle)  # a cycle, nothing moved for 60 s
    assert not run(cycle, seconds=50)  # not long enough
    assert not run(cycle, move=30)  # something moved within the window
    assert not run({**cycle, 2: (WaitKind.NONE, [])})  # robot 2 is free to go
    assert not run({**cycle, 2: (WaitKind.CORRIDOR, [])})  # robot 2 waits for an answer: a timer
    assert run({0: (WaitKind.CELL, [2]), 1: (WaitKind.CELL, [2]), 2: (WaitKind.NONE, [])},
               arrived=[False, False, True])  # waiting on a robot parked at its goal


@pytest.mark.slow
def test_env2_with_sixty_robots_at_two_metres_every_robot_arrives():
    """The paper's hardest density on env2 (SR 0.75 when the MovingAI work began: holders boxed in at a mouth kept
    corridor C3 for 270 s). About two minutes in-process."""
    m = run_inprocess(load_scenario("env2", agents=60, spacing=2.0)).metrics
    assert m.success_rate == 1.0 and m.collided == 0


@pytest.mark.slow
def test_under_a_second_of_beacon_delay_committed_runs_get_every_robot_through():
    """env1 with five robots and every beacon a second late: the paper's method leaves robots standing at the
    corridor mouths (2 of 5 at the time limit when measured), variant commit gets all five through, with no
    contact of any kind (the independent validator agrees)."""
    from dataclasses import replace

    from voronav.world.scenario import ChannelModel, ChannelSpec

    sc = load_scenario("env1", agents=5, spacing=4.0)
    sc = replace(sc, channel=ChannelModel(ChannelSpec(delay_ms=1000.0), ChannelSpec()))
    res = run_inprocess(sc, variant="commit")
    m = res.metrics
    assert m.success_rate == 1.0 and m.robot_contact == 0 and m.obstacle_contact == 0, m
    assert m.min_separation > 0.0
    assert validate_run(sc.world, res.poses, sc.robot.radius, Limits.from_robot(sc.robot), sc.dt) == []
