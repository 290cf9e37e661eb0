import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import box

from voronav.world.environments import env1_map, rows_agents
from voronav.world.geometry import WorldMap
from voronav.world.scenario import RobotSpec
from voronav.world.sim import (
    Event,
    Limits,
    StallDetector,
    World,
    WorldState,
    swept_pair_min_distance,
    world_from_scenario,
)

FAST = Limits(v_max=20.0, omega_max=10.0, a_max=1e6, alpha_max=1e6)  # reaches any command in one step
ROOM = WorldMap((0.0, 0.0, 20.0, 20.0))


def make(starts, goals=None, *, limits=FAST, world_map=ROOM, dt=0.1, tol=0.3, radius=0.3, **kw):
    starts = np.asarray(starts, dtype=float)
    goals = np.full((len(starts), 2), 19.0) if goals is None else np.asarray(goals, dtype=float)
    world = World(world_map, goals, limits, dt, tol, **kw)
    return world, world.initial_state(list(range(len(starts))), starts, radius)


def run(world, state, commands, steps):
    events = []
    for _ in range(steps):
        state, ev = world.step(state, commands)
        events += ev
    return state, events


# ------------------------------------------------------------------ kinematics
def test_limits_from_robot_and_validation():
    lim = Limits.from_robot(RobotSpec())
    assert (lim.v_max, lim.omega_max, lim.a_max, lim.alpha_max, lim.v_min) == (1.0, 2.0, 1.0, 4.0, 0.0)
    with pytest.raises(ValueError):
        Limits(1.0, 1.0, 1.0, 1.0, v_min=0.5)
    with pytest.raises(ValueError):
        Limits(0.0, 1.0, 1.0, 1.0)


def test_straight_line_exact():
    world, s = make([[2.0, 3.0, math.pi / 6]])
    s, _ = run(world, s, {0: (1.5, 0.0)}, 20)
    assert s.t == pytest.approx(2.0)
    assert s.x[0] == pytest.approx(2.0 + 3.0 * math.cos(math.pi / 6), abs=1e-12)
    assert s.y[0] == pytest.approx(3.0 + 3.0 * math.sin(math.pi / 6), abs=1e-12)
    assert s.theta[0] == pytest.approx(math.pi / 6, abs=1e-12)
    assert s.odometer[0] == pytest.approx(3.0, abs=1e-12)


def test_circle_arc_exact():
    v, w, steps, dt = 1.0, 0.5, 25, 0.1
    world, s = make([[10.0, 5.0, 0.0]], dt=dt)
    s, _ = run(world, s, {0: (v, w)}, steps)
    T = steps * dt
    R = v / w
    assert s.x[0] == pytest.approx(10.0 + R * math.sin(w * T), abs=1e-12)
    assert s.y[0] == pytest.approx(5.0 + R * (1 - math.cos(w * T)), abs=1e-12)
    assert s.theta[0] == pytest.approx(w * T, abs=1e-12)
    assert s.odometer[0] == pytest.approx(v * T, abs=1e-12)


def test_full_circle_comes_back():
    w = 2 * math.pi / 4.0  # one revolution in 40 steps
    world, s = make([[10.0, 5.0, 1.0]])
    s, _ = run(world, s, {0: (1.0, w)}, 40)
    assert (s.x[0], s.y[0]) == (pytest.approx(10.0, abs=1e-9), pytest.approx(5.0, abs=1e-9))
    assert math.remainder(s.theta[0] - 1.0, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)


def test_acceleration_limits_from_rest():
    lim = Limits(v_max=1.0, omega_max=2.0, a_max=1.0, alpha_max=4.0)
    world, s = make([[5.0, 5.0, 0.0]], limits=lim)
    s1, _ = world.step(s, {0: (1.0, 0.0)})
    assert s1.v[0] == pytest.approx(lim.a_max * 0.1)
    # the position follows the new velocity held over the step
    assert s1.x[0] == pytest.approx(5.0 + 0.1 * 0.1)
    s1, _ = world.step(s, {0: (0.0, 2.0)})
    assert s1.omega[0] == pytest.approx(lim.alpha_max * 0.1)
    s, _ = run(world, s, {0: (1.0, 2.0)}, 30)
    assert s.v[0] == pytest.approx(1.0) and s.omega[0] == pytest.approx(2.0)


def test_omega_clipped_and_v_min_respected():
    world, s = make([[10.0, 10.0, 0.0]], limits=Limits(1.0, 2.0, 100.0, 100.0))
    s1, _ = world.step(s, {0: (-1.0, 50.0)})
    assert s1.omega[0] == 2.0
    assert s1.v[0] == 0.0  # forward only
    assert s1.x[0] == 10.0
    world, s = make([[10.0, 10.0, 0.0]], limits=Limits(1.0, 2.0, 100.0, 100.0, v_min=-0.5))
    s1, _ = world.step(s, {0: (-3.0, -50.0)})
    assert s1.v[0] == -0.5 and s1.omega[0] == -2.0
    assert s1.x[0] < 10.0  # reversed


def test_missing_command_decays_under_accel_limits():
    world, s = make([[5.0, 5.0, 0.0]], limits=Limits(1.0, 2.0, 1.0, 4.0))
    s, _ = run(world, s, {0: (1.0, 1.0)}, 30)
    assert s.v[0] == pytest.approx(1.0)
    s1, _ = world.step(s, {})
    assert s1.v[0] == pytest.approx(0.9) and s1.omega[0] == pytest.approx(0.6)
    s2, _ = world.step(s, {0: (float("nan"), 0.0)})  # NaN = no command
    assert s2.equals(s1)


def test_unknown_robot_command_is_an_error():
    world, s = make([[5.0, 5.0, 0.0]])
    with pytest.raises(ValueError, match="unknown robot"):
        world.step(s, {7: (1.0, 0.0)})


# ------------------------------------------------------------------ contact
def test_swept_pass_through_detected_where_endpoints_miss():
    # Head-on at 10 m/s each: they swap places within one step; start and end separations are both 1.0 > 0.6.
    world, s = make([[5.0, 10.0, 0.0], [6.0, 10.0, math.pi]])
    s1, ev = world.step(s, {0: (10.0, 0.0), 1: (10.0, 0.0)})
    assert math.hypot(s.x[1] - s.x[0], s.y[1] - s.y[0]) > 0.6
    assert math.hypot(s1.x[1] - s1.x[0], s1.y[1] - s1.y[0]) > 0.6  # an endpoint-only check sees nothing
    assert s1.x[0] == pytest.approx(6.0) and s1.x[1] == pytest.approx(5.0)
    assert [(e.kind, e.robot, e.other) for e in ev] == [("contact_robot", 0, 1)]
    assert s1.collided.tolist() == [True, True]
    assert s1.touching == frozenset({(0, 1)})


def test_swept_pair_distance_closed_form():
    p0 = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    p1 = np.array([[2.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    q0 = np.array([[2.0, 1.0], [3.0, 4.0], [3.0, 0.0]])
    q1 = np.array([[0.0, 1.0], [3.0, 4.0], [4.0, 0.0]])
    np.testing.assert_allclose(swept_pair_min_distance(p0, p1, q0, q1), [1.0, 5.0, 3.0])


def test_no_false_contact_when_passing_at_more_than_2r():
    # Opposite lanes 0.62 m apart (2r = 0.6), crossing each other fast.
    world, s = make([[2.0, 10.0, 0.0], [8.0, 10.62, math.pi]])
    s, ev = run(world, s, {0: (5.0, 0.0), 1: (5.0, 0.0)}, 12)
    assert s.x[0] > s.x[1]  # they did pass
    assert ev == [] and not s.collided.any()


def test_thin_wall_swept_contact_detected():
    wall = box(10.0, 0.0, 10.01, 20.0)  # 1 cm thick: thinner than the prefilter raster
    world_map = WorldMap((0.0, 0.0, 20.0, 20.0), (wall,))
    for mode in ("exact", "raster"):
        world, s = make([[9.5, 5.0, 0.0]], world_map=world_map, obstacle_check=mode)
        s1, ev = world.step(s, {0: (10.0, 0.0)})  # 9.5 -> 10.5: both end disks are clear of the wall
        assert world_map.distance_to_obstacles(s1.x[0], s1.y[0]) > 0.3
        assert [(e.kind, e.robot) for e in ev] == [("contact_obstacle", 0)], mode
        assert s1.collided[0]
        # a robot keeps moving after a collision; collided stays set
        s2, ev = world.step(s1, {0: (1.0, 0.0)})
        assert s2.x[0] > s1.x[0] and ev == [] and s2.collided[0]


def test_leaving_bounds_is_a_contact():
    world, s = make([[1.0, 5.0, math.pi]])
    s, ev = run(world, s, {0: (1.0, 0.0)}, 10)  # x reaches 0.0; the disk leaves from x < 0.3 on
    assert [e.kind for e in ev] == ["contact_obstacle"] and s.collided[0]


def test_start_overlap_rejected():
    with pytest.raises(ValueError, match="overlap"):
        make([[5.0, 5.0, 0.0], [5.5, 5.0, 0.0]])
    with pytest.raises(ValueError, match="obstacle"):
        make([[0.1, 5.0, 0.0]])


def test_pair_contact_reported_once_per_contact():
    world, s = make([[5.0, 10.0, 0.0], [5.7, 10.0, 0.0]], limits=Limits(1.0, 2.0, 100.0, 100.0))
    kinds = []
    # robot 0 drives into robot 1 and stays overlapping for several steps
    for _ in range(5):
        s, ev = world.step(s, {0: (1.0, 0.0), 1: (0.0, 0.0)})
        kinds += [(e.kind, e.robot, e.other) for e in ev]
    assert kinds == [("contact_robot", 0, 1)]
    # separate: robot 1 drives away fast, robot 0 stops; then robot 0 catches up again
    for _ in range(10):
        s, ev = world.step(s, {0: (0.0, 0.0), 1: (1.0, 0.0)})
        kinds += [(e.kind, e.robot, e.other) for e in ev]
    assert s.touching == frozenset()
    for _ in range(30):
        s, ev = world.step(s, {0: (1.0, 0.0), 1: (0.0, 0.0)})
        kinds += [(e.kind, e.robot, e.other) for e in ev]
    assert kinds == [("contact_robot", 0, 1), ("contact_robot", 0, 1)]


# ------------------------------------------------------------------ arrival, death
def test_arrival_and_stop():
    world, s = make([[5.0, 5.0, 0.0]], goals=[[7.05, 5.0]], limits=Limits(1.0, 2.0, 100.0, 100.0))
    arrivals = []
    for _ in range(40):
        s, ev = world.step(s, {0: (0.0 if s.arrived[0] else 1.0, 0.0)})
        arrivals += [e for e in ev if e.kind == "arrival"]
    assert len(arrivals) == 1 and arrivals[0].robot == 0
    assert s.arrived[0] and s.v[0] == 0.0 and s.omega[0] == 0.0
    assert s.arrival_time[0] == pytest.approx(1.8)  # x = 5 + 0.1 k is within 0.3 of 7.05 from k = 18
    assert s.x[0] == pytest.approx(6.8)
    assert s.odometer[0] == pytest.approx(1.8)


def test_an_arrived_robot_may_leave_its_goal_and_stays_arrived():
    """Making way: an arrived robot moves as commanded; arrival (its time, its event) is the first one."""
    world, s = make([[5.0, 5.0, 0.0]], goals=[[5.5, 5.0]], limits=Limits(1.0, 2.0, 100.0, 100.0))
    events = []
    for _ in range(30):  # 0.5 m to the goal, then on for another 2.5 m and back
        s, ev = world.step(s, {0: (1.0, 0.0)})
        events += ev
    x_away = s.x[0]
    for _ in range(16):  # turn about (3.2 rad at 2 rad/s)
        s, ev = world.step(s, {0: (0.0, 2.0)})
    for _ in range(30):
        s, ev = world.step(s, {0: (1.0, 0.0)})
        events += ev
    assert x_away == pytest.approx(8.0)
    assert s.arrived[0] and [e.kind for e in events] == ["arrival"]
    assert s.arrival_time[0] == pytest.approx(0.3)  # within 0.3 m of the goal after 0.3 s
    assert s.x[0] < 6.0  # it came back past its goal


def test_dead_robot_stays_and_is_an_obstacle():
    world, s = make([[5.0, 10.0, 0.0], [8.0, 10.0, math.pi]], limits=Limits(1.0, 2.0, 100.0, 100.0))
    s, _ = run(world, s, {0: (1.0, 0.0), 1: (1.0, 0.0)}, 3)
    s = world.kill(s, 1)
    assert world.died_event(s, 1) == Event(s.t, "died", 1)
    x1 = s.x[1]
    assert not s.alive[1] and s.v[1] == 0.0
    events = []
    for _ in range(30):
        s, ev = world.step(s, {0: (1.0, 0.0), 1: (1.0, 0.0)})
        events += ev
    assert s.x[1] == x1 and s.odometer[1] == pytest.approx(0.3)
    assert [(e.kind, e.robot, e.other) for e in events] == [("contact_robot", 0, 1)]
    with pytest.raises(KeyError):
        world.kill(s, 9)


def test_state_is_read_only():
    world, s = make([[5.0, 5.0, 0.0]])
    with pytest.raises(ValueError):
        s.x[0] = 1.0


# ------------------------------------------------------------------ determinism, modes, scenario
def _crowd_run(mode="exact", steps=100):
    m = env1_map()
    agents = rows_agents(m, 40, 2.0)
    starts = np.array([a[0] for a in agents])
    goals = np.array([a[1][:2] for a in agents])
    world = World(m, goals, Limits(1.0, 2.0, 1.0, 4.0), 0.1, 0.3, obstacle_check=mode)
    s = world.initial_state(list(range(100, 140)), starts, 0.3)
    states, events = [], []
    for k in range(steps):
        cmds = {100 + i: (1.0, 1.5 * math.sin(0.07 * k + i)) for i in range(40) if (k + i) % 7}
        s, ev = world.step(s, cmds)
        states.append(s)
        events += ev
    return states, events


def test_deterministic():
    a, ea = _crowd_run()
    b, eb = _crowd_run()
    assert all(x.equals(y) for x, y in zip(a, b)) and ea == eb
    assert len(ea) > 0  # the run exercises contacts


def test_raster_prefilter_matches_exact():
    a, ea = _crowd_run("exact", 150)
    b, eb = _crowd_run("raster", 150)
    assert all(x.equals(y) for x, y in zip(a, b)) and ea == eb
    assert any(e.kind == "contact_obstacle" for e in ea)


def test_obstacle_check_agrees_with_geometry_on_random_segments():
    m = env1_map()
    rng = np.random.default_rng(3)
    n = 400
    p0 = np.column_stack([rng.uniform(0, 24, n), rng.uniform(16, 27, n)])  # around the shelving band
    ang = rng.uniform(-np.pi, np.pi, n)
    length = rng.uniform(0, 1.0, n)
    p1 = p0 + length[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    rad = np.full(n, 0.3)
    truth = np.array([m.segment_in_collision(tuple(a), tuple(b), 0.3) for a, b in zip(p0, p1)])
    assert 0.2 < truth.mean() < 0.9
    for mode in ("exact", "raster"):
        world = World(m, np.zeros((n, 2)), FAST, 0.1, 0.3, obstacle_check=mode)
        got = world._obstacle_contacts(p0, p1, rad, np.hypot(*(p1 - p0).T))
        assert np.array_equal(got, truth), mode


def test_world_from_scenario():
    from voronav.world.scenario import load_scenario

    sc = load_scenario("env1")
    world, s = world_from_scenario(sc)
    assert s.n == len(sc.agents) and world.dt == sc.dt
    assert [r.robot for r in s.robot_states()] == [a.id for a in sc.agents]


# ------------------------------------------------------------------ property: limits always hold
finite_or_not = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(finite_or_not, finite_or_not) | st.none(), min_size=1, max_size=40),
       st.floats(-1.0, 0.0))
def test_limits_hold_for_any_commands(cmds, v_min):
    lim = Limits(v_max=1.0, omega_max=2.0, a_max=1.0, alpha_max=4.0, v_min=v_min)
    world, s = make([[10.0, 10.0, 0.0]], goals=[[100.0, 100.0]], limits=lim, world_map=WorldMap((-1e4, -1e4, 1e4, 1e4)))
    for c in cmds:
        s1, _ = world.step(s, {} if c is None else {0: c})
        assert lim.v_min - 1e-12 <= s1.v[0] <= lim.v_max + 1e-12
        assert abs(s1.omega[0]) <= lim.omega_max + 1e-12
        assert abs(s1.v[0] - s.v[0]) <= lim.a_max * world.dt + 1e-12
        assert abs(s1.omega[0] - s.omega[0]) <= lim.alpha_max * world.dt + 1e-12
        assert np.isfinite([s1.x[0], s1.y[0], s1.theta[0]]).all()
        assert math.hypot(s1.x[0] - s.x[0], s1.y[0] - s.y[0]) <= abs(s1.v[0]) * world.dt + 1e-12
        s = s1


# ------------------------------------------------------------------ stall detector
def test_stall_detector_basic():
    det = StallDetector(window=3.0, min_progress=0.5)
    out = []
    # robot 0 makes steady progress; robot 1 is stuck from t = 2; robot 2 arrived
    for k in range(11):
        t = float(k)
        prog = np.array([20.0 - k, 10.0 - min(k, 2), 0.0])
        out.append(det.update(t, prog, arrived=np.array([False, False, True])))
    assert not any(o[0] for o in out) and not any(o[2] for o in out)
    # robot 1: best 8 from t=2; stalled once best(t-3) - best(t) < 0.5, i.e. t - 3 >= 2 -> t >= 5
    assert [bool(o[1]) for o in out] == [False] * 5 + [True] * 6
    ev = det.events(10.0, [7, 8, 9])
    assert ev == []  # it became stalled at t = 5, not at the last update


def test_stall_detector_events_nan_inf_and_recovery():
    det = StallDetector(window=2.0, min_progress=0.25)
    series = [(0, [5.0, np.inf]), (1, [5.0, np.nan]), (2, [5.0, np.inf]), (3, [4.9, np.inf]), (4, [3.0, np.inf])]
    masks = []
    for t, p in series:
        masks.append(det.update(float(t), np.array(p)))
        if t == 2:
            assert [(e.kind, e.robot) for e in det.events(2.0, [10, 11])] == [("stall", 10), ("stall", 11)]
    assert [m.tolist() for m in masks] == [[False, False], [False, False], [True, True], [True, True],
                                          [False, True]]
    with pytest.raises(ValueError):
        det.update(1.0, np.array([1.0, 1.0]))


def test_world_state_equals():
    world, s = make([[5.0, 5.0, 0.0]])
    assert s.equals(world.initial_state([0], np.array([[5.0, 5.0, 0.0]]), 0.3))
    assert not s.equals(world.step(s, {0: (1.0, 0.0)})[0])
    assert isinstance(s, WorldState)
