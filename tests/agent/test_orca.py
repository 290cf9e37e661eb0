"""The ORCA baseline (variant ``orca``): ORCA velocities, the unicycle conversion, and an in-process run."""

import math
import sys

import numpy as np
import pytest

from voronav.agent.control import UnicycleLimits
from voronav.agent.core import AgentConfig, AgentCore, Observation
from voronav.agent.navigation import scenario_lattice
from voronav.agent.orca import (
    ORCAObstacles,
    ORCAParams,
    counter_clockwise,
    map_obstacles,
    orca_velocity,
    preferred_velocity,
    require_pyrvo,
    unicycle_from_velocity,
)
from voronav.tools.inprocess import run_inprocess
from voronav.world.errors import MissingExtraError
from voronav.world.geometry import WorldMap
from voronav.world.messages import DRIVING, Beacon, RobotState
from voronav.world.metrics import validate_run
from voronav.world.scenario import load_scenario
from voronav.world.sim import Limits

pytest.importorskip("pyrvo")  # the optional extra voronav[orca]

DT = 0.1
R = 0.3
NONE = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
LIM = UnicycleLimits(v_max=1.0, omega_max=2.0, a_max=1.0, alpha_max=4.0, radius=R)
WALL = [(1.0, -2.0), (1.5, -2.0), (1.5, 2.0), (1.0, 2.0)]  # counter-clockwise, 1 m ahead of the origin


def _holonomic_pair(steps: int = 80):
    """Two robots head-on, each choosing its ORCA velocity against the other and moving with it."""
    p = np.array([[0.0, 0.0], [4.0, 0.0]])
    v = np.array([[1.0, 0.0], [-1.0, 0.0]])
    goals = np.array([[4.0, 0.0], [0.0, 0.0]])
    ob = ORCAObstacles([], DT)
    first, gaps = None, []
    for _ in range(steps):
        new = []
        for i, j in ((0, 1), (1, 0)):
            pref = preferred_velocity(p[i], goals[i], goals[i], 1.0)
            new.append(orca_velocity(p[i], v[i], R, pref, p[j:j + 1], v[j:j + 1], np.array([R]), ob, 1.0, DT))
        v = np.array(new)
        first = v.copy() if first is None else first
        p = p + v * DT
        gaps.append(float(np.hypot(*(p[0] - p[1]))) - 2 * R)
    return first, p, gaps


def test_head_on_robots_turn_aside_to_opposite_sides_and_never_touch():
    first, p, gaps = _holonomic_pair()
    # the first ORCA velocities have sideways parts of opposite sign: the robots diverge
    assert first[0, 1] * first[1, 1] < 0 and min(abs(first[0, 1]), abs(first[1, 1])) > 0.05
    # neither keeps pointing straight into the other
    for k, toward in ((0, np.array([1.0, 0.0])), (1, np.array([-1.0, 0.0]))):
        cos = float(first[k] @ toward) / float(np.linalg.norm(first[k]))
        assert cos < math.cos(math.radians(5))
    assert min(gaps) > 0.0
    assert p[0, 0] > 3.5 and p[1, 0] < 0.5  # and they get past each other


def test_a_wall_ahead_bounds_the_velocity_and_is_never_entered():
    vel = orca_velocity((0.0, 0.0), (1.0, 0.0), R, (1.0, 0.0), *NONE, [WALL], 1.0, DT)
    # time_horizon_obst = 1 s: at most (distance to the wall - radius - margin) / 1 s towards it
    assert vel[0] <= (1.0 - R - ORCAParams().margin) + 1e-6
    # the same wall listed clockwise is turned round (RVO2 reads a clockwise polygon as an enclosure)
    cw = orca_velocity((0.0, 0.0), (1.0, 0.0), R, (1.0, 0.0), *NONE, [WALL[::-1]], 1.0, DT)
    assert np.allclose(cw, vel)
    p, v = np.zeros(2), np.array([1.0, 0.0])
    ob = ORCAObstacles([WALL], DT)
    for _ in range(60):
        v = orca_velocity(p, v, R, (1.0, 0.0), *NONE, ob, 1.0, DT)
        p = p + v * DT
        assert p[0] + R <= 1.0
    assert p[0] + R > 0.9  # it does drive up to the wall


def test_without_neighbours_the_preferred_velocity_is_kept_within_v_max():
    vel = orca_velocity((0.0, 0.0), (0.0, 0.0), R, (0.3, 0.4), *NONE, [], 1.0, DT)
    assert np.allclose(vel, [0.3, 0.4], atol=1e-6)
    fast = orca_velocity((0.0, 0.0), (0.0, 0.0), R, (3.0, 4.0), *NONE, [], 1.0, DT)
    assert np.allclose(fast, [0.6, 0.8], atol=1e-6)


def test_a_reused_simulator_gives_what_a_fresh_one_gives():
    # pyrvo's clear_agents leaves stale agents in RVO2's kd-tree; the pool must not see them
    rng = np.random.default_rng(1)
    ob = ORCAObstacles([WALL], DT)
    for k in [8, 1, 5, 0, 9, 2, 7, 3]:
        nb = (rng.uniform(-3, 3, (k, 2)), rng.uniform(-1, 1, (k, 2)), np.full(k, R))
        reused = orca_velocity((0.0, 0.0), (0.5, 0.0), R, (1.0, 0.2), *nb, ob, 1.0, DT)
        fresh = orca_velocity((0.0, 0.0), (0.5, 0.0), R, (1.0, 0.2), *nb, [WALL], 1.0, DT)
        assert np.array_equal(reused, fresh)


def test_a_missing_pyrvo_names_the_optional_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrvo", None)
    with pytest.raises(MissingExtraError, match=r"pip install 'pyrvo>=0.4'.*\[orca\] extra"):
        orca_velocity((0.0, 0.0), (0.0, 0.0), R, (1.0, 0.0), *NONE, [], 1.0, DT)
    with pytest.raises(MissingExtraError):
        require_pyrvo()


def test_map_obstacles_are_counter_clockwise_and_close_the_bounds():
    world = WorldMap((0.0, 0.0, 10.0, 5.0), ())
    polys = map_obstacles(world)
    assert len(polys) == 4
    assert all(counter_clockwise(p) == p for p in polys)
    # a robot next to the top edge heading out of the map is held in
    vel = orca_velocity((5.0, 4.5), (0.0, 1.0), R, (0.0, 1.0), *NONE, polys, 1.0, DT)
    assert vel[1] <= 0.5 - R - ORCAParams().margin + 1e-6


def test_preferred_velocity_aims_at_the_target_and_slows_near_the_goal():
    far = preferred_velocity((0.0, 0.0), (0.0, 0.6), (0.0, 10.0), 1.0)
    assert np.allclose(far, [0.0, 1.0])
    near = preferred_velocity((0.0, 0.0), (0.5, 0.0), (0.5, 0.0), 1.0)
    assert np.allclose(near, [0.5, 0.0])
    assert np.allclose(preferred_velocity((1.0, 1.0), (1.0, 1.0), (1.0, 1.0), 1.0), 0.0)


def test_unicycle_conversion_turns_first_and_respects_the_limits():
    rng = np.random.default_rng(2)
    for _ in range(300):
        v_now, w_now = rng.uniform(0, 1), rng.uniform(-2, 2)
        vel = rng.uniform(-1.5, 1.5, 2)
        v, w = unicycle_from_velocity((0.0, 0.0, rng.uniform(-3, 3)), v_now, w_now, vel, LIM, DT)
        assert 0.0 <= v <= LIM.v_max + 1e-12 and abs(w) <= LIM.omega_max + 1e-12
        assert abs(v - v_now) <= LIM.a_max * DT + 1e-12 and abs(w - w_now) <= LIM.alpha_max * DT + 1e-12
    # velocity straight ahead: full speed, no turn
    assert unicycle_from_velocity((0, 0, 0), 1.0, 0.0, (1.0, 0.0), LIM, DT) == pytest.approx((1.0, 0.0))
    # velocity behind: brake (a_max) and turn (alpha_max) towards it
    v, w = unicycle_from_velocity((0, 0, 0), 1.0, 0.0, (-1.0, 0.1), LIM, DT)
    assert v == pytest.approx(0.9) and w == pytest.approx(0.4)
    # 60 degrees off: cos slows it to half the speed
    v, w = unicycle_from_velocity((0, 0, 0), 0.5, 0.0, (0.5, 0.5 * math.sqrt(3)), LIM, DT)
    assert v == pytest.approx(0.5) and w > 0
    # a velocity of (nearly) zero: brake, no turn
    assert unicycle_from_velocity((0, 0, 1.0), 0.05, 0.0, (0.0, 0.0), LIM, DT) == pytest.approx((0.0, 0.0))


def test_unicycle_conversion_keeps_clearance_from_walls():
    # a wall at x = 1: the robot (radius 0.3) at x = 0.3 driving at it is slowed to what it can stop in
    v, _ = unicycle_from_velocity((0.3, 0, 0), 0.8, 0.0, (1.0, 0.0), LIM, DT, clearance=lambda x, y: 1.0 - x)
    free, _ = unicycle_from_velocity((0.3, 0, 0), 0.8, 0.0, (1.0, 0.0), LIM, DT)
    assert free == pytest.approx(0.9) and v < 0.85
    run = v * DT + v * v / (2 * LIM.a_max)
    assert 0.3 + run <= 1.0 - R + 1e-6


def _beacon(rid: int, x: float, y: float, theta: float, v: float) -> Beacon:
    return Beacon(rid, 1, 0.0, x, y, theta, v, 0.0, R, DRIVING)


def test_the_core_uses_orca_and_no_cell():
    sc = load_scenario("env1", agents=2, variant="orca")
    lat = scenario_lattice(sc)
    cfg = AgentConfig.from_scenario(sc)
    a = sc.agents[0]
    core = AgentCore(a, cfg, lat, (), sc.world.rasterize(0.05))
    x, y, th = a.start
    st = RobotState(a.id, 0.0, x, y, th, 1.0, 0.0)
    # a robot driving straight at it, 1.5 m ahead
    ahead = _beacon(99, x + 1.5 * math.cos(th), y + 1.5 * math.sin(th), th + math.pi, 1.0)
    act = core.step(Observation(0.0, st, (ahead,)))
    assert core.last_cell is None and act.telemetry.neighbours == 1
    assert abs(act.command.omega) > 0.05 or act.command.v < 0.95  # it reacts: turns or slows
    free = AgentCore(a, cfg, lat, (), sc.world.rasterize(0.05)).step(Observation(0.0, st))
    assert free.command.v == pytest.approx(1.0) and abs(free.command.omega) < 0.2


# ------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def env1_ten():
    return {v: run_inprocess(load_scenario("env1", agents=10, variant=v)) for v in ("orca", "independent")}


@pytest.mark.slow
def test_env1_orca_run_ends_moves_every_robot_and_collides_less_than_independent(env1_ten):
    orca, ind = env1_ten["orca"], env1_ten["independent"]
    m = orca.metrics
    assert orca.variant == "orca" and orca.end_reason
    assert m.agents == 10 and m.arrived + m.collided + m.deadlocked >= 10
    travelled = np.hypot(*np.diff(orca.poses[:, :, :2], axis=0).transpose(2, 0, 1)).sum(axis=0)
    assert np.all(travelled > 5.0)
    # every robot got closer to its goal
    goals = np.array([a.goal[:2] for a in orca.scenario.agents])
    d0 = np.hypot(*(orca.poses[0, :, :2] - goals).T)
    d1 = np.hypot(*(orca.poses[-1, :, :2] - goals).T)
    assert np.all(d1 < d0 - 5.0)
    assert m.collided < ind.metrics.collided
    sc = orca.scenario
    if m.collided == 0:  # the independent validator agrees: no overlap, no obstacle, within the limits
        assert validate_run(sc.world, orca.poses, sc.robot.radius, Limits.from_robot(sc.robot), sc.dt) == []
