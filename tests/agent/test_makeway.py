"""Making way (agent/makeway.py): a parked robot asked by one it holds back leaves its goal, keeps clear of the
asker's path, and comes back once the asker has passed; and on a hand-made map, every robot arrives."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from voronav.agent.core import AgentConfig
from voronav.agent.makeway import MakeWay, MakeWayParams, aim_points, distance_to_polyline
from voronav.agent.neighbours import Neighbours
from voronav.tools.inprocess import run_inprocess
from voronav.world.messages import ARRIVED, DRIVING, MAKING_WAY, Beacon
from voronav.world.scenario import load_scenario

R = 0.3
DATA = Path(__file__).resolve().parents[1] / "data"


def corridor_clearance(x, y):
    """Free space of a 1 m corridor along y = 0 from x = -3 to 3, open rooms beyond both ends."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    inside = np.abs(x) <= 3.0
    return np.where(inside, 0.5 - np.abs(y), 3.0)


def asker(x, y, *, robot=1, waits_on=(0,), aim=(), t=0.0, status=DRIVING):
    return Beacon(robot, 1, t, x, y, 0.0, 0.0, 0.0, R, status, list(waits_on), list(aim))


def neighbours_of(*beacons):
    k = len(beacons)
    return Neighbours(np.array([[b.x, b.y] for b in beacons]).reshape(k, 2), np.zeros((k, 2)),
                      np.full(k, R), np.array([b.robot for b in beacons], np.int64),
                      np.array([b.status for b in beacons], np.int64), np.zeros(k), np.zeros(k))


def test_aim_points_are_the_path_ahead_every_step():
    x = np.linspace(0.0, 10.0, 201)  # 5 cm samples
    pts = np.asarray(aim_points(x, np.zeros_like(x), 40, MakeWayParams())).reshape(-1, 2)  # from x = 2
    assert np.allclose(pts[:, 0], 2.0 + 0.5 * np.arange(1, 13)) and np.allclose(pts[:, 1], 0.0)
    short = np.asarray(aim_points(x, np.zeros_like(x), 180, MakeWayParams())).reshape(-1, 2)  # 1 m left
    assert np.allclose(short[:, 0], [9.5, 10.0])


@settings(max_examples=300)
@given(st.integers(1, 3000), st.floats(0.0, 0.2), st.integers(0, 3000), st.integers(0, 2**31 - 1),
       st.sampled_from([(0.5, 6.0), (0.3, 5.0), (0.7, 2.2), (0.5, 0.4)]))
def test_aim_points_look_at_the_path_ahead_only_and_give_what_the_whole_path_gives(n, step, progress, seed, aim):
    """aim_points only takes the samples it needs (compiled, agent/_repair.pyx's ``aim_samples``, when built;
    else a window doubled until it spans aim_length); the points are those of the arc over the whole rest of the
    path, to the last bit, on long paths, short ones, paths with repeated samples (turns on the spot) and
    look-aheads that are no multiple of the step."""
    from voronav.agent import makeway

    rng = np.random.default_rng(seed)
    d = rng.uniform(0.0, step, n) * (rng.random(n) > 0.1)
    heading = np.cumsum(rng.normal(0.0, 0.1, n))
    x, y = np.cumsum(d * np.cos(heading)), np.cumsum(d * np.sin(heading))
    p = MakeWayParams(aim_step=aim[0], aim_length=aim[1])
    xs, ys = x[progress:], y[progress:]
    if xs.size == 0:
        assert aim_points(x, y, progress, p) == []
        return
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs), np.diff(ys)))])
    marks = np.arange(p.aim_step, p.aim_length + 1e-9, p.aim_step)
    idx = np.searchsorted(arc, marks[marks <= arc[-1]])
    idx = np.unique(np.append(idx, xs.size - 1) if arc[-1] < p.aim_length else idx)
    want = np.round(np.column_stack([xs[idx], ys[idx]]), 3).ravel().tolist()
    assert aim_points(x, y, progress, p) == want
    assert makeway._aim_points_numpy(x, y, progress, p, marks) == want  # the twin of a tree never built


def test_a_parked_robot_waits_for_patience_then_leaves_clear_of_the_askers_path_and_comes_back():
    goal = (0.0, 0.0)
    mw = MakeWay(0, R, goal, corridor_clearance, MakeWayParams())
    pose = np.array([0.0, 0.0, 0.0])
    aim = [x for k in range(1, 13) for x in (-2.0 + 0.5 * k, 0.0)]  # the asker's path: on along the corridor
    b = asker(-1.0, 0.0, aim=aim)
    assert mw.step(0.0, pose, {1: b}, neighbours_of(b)) is None  # asked, not yet for long
    assert mw.step(1.9, pose, {1: replace(b, t=1.9)}, neighbours_of(b)) is None
    target = mw.step(2.0, pose, {1: replace(b, t=2.0)}, neighbours_of(b))
    assert target is not None and mw.active and mw.times == 1
    route = mw._route
    end = route[-1]
    # the spot: out of the corridor at its far end (the way back is the asker), clear of its path and of walls
    line = np.vstack([[-1.0, 0.0], np.reshape(aim, (-1, 2))])
    assert end[0] > 3.0 and float(distance_to_polyline(end[:1], end[1:], line)[0]) >= 2 * R + 0.15
    assert np.all(corridor_clearance(route[:, 0], route[:, 1]) >= R + 0.05 - 1e-9)
    assert np.all(np.diff(route[:, 0]) >= -1e-9)  # never towards the asker
    # drive the route (teleporting along it), the asker still asking: it stays away
    t = 2.0
    for p in route:
        t += 0.1
        mw.step(t, np.array([p[0], p[1], 0.0]), {1: replace(b, t=t)}, neighbours_of(b))
    at_spot = np.array([end[0], end[1], 0.0])
    assert np.allclose(mw.step(t + 0.1, at_spot, {}, Neighbours.empty()), end)  # waits there (hold)
    # the asker has gone past the goal and on: after `hold` s without an ask, the way back ends at the goal
    passed = asker(3.0, 0.0, waits_on=(), aim=[x for k in range(1, 5) for x in (3.0 + 0.5 * k, 0.0)], t=t + 4)
    back = mw.step(t + 4.0, at_spot, {1: passed}, Neighbours.empty())
    assert back is not None and np.allclose(mw._route[-1], goal)
    t += 4.0
    for p in mw._route:
        t += 0.1
        out = mw.step(t, np.array([p[0], p[1], 0.0]), {}, Neighbours.empty())
    assert out is None and not mw.active  # parked again


def test_a_parked_robot_does_not_go_back_while_the_askers_path_still_runs_over_its_goal():
    mw = MakeWay(0, R, (0.0, 0.0), corridor_clearance, MakeWayParams())
    aim = [x for k in range(1, 13) for x in (-2.0 + 0.5 * k, 0.0)]
    b = asker(-1.0, 0.0, aim=aim)
    for k in range(21):
        mw.step(0.1 * k, np.zeros(3), {1: replace(b, t=0.1 * k)}, neighbours_of(b))
    route = mw._route
    for p in route:  # at the spot
        mw.step(2.1, np.array([p[0], p[1], 0.0]), {}, Neighbours.empty())
    spot = np.array([route[-1][0], route[-1][1], 0.0])
    # no longer asking (blocked by someone else now), long past `hold`, but its path still runs over the goal
    still = replace(b, waits_on=[], t=20.0)
    assert np.allclose(mw.step(20.0, spot, {1: still}, neighbours_of(still)), spot[:2]) and mw.active
    # out of hearing: it goes back
    assert mw.step(21.0, spot, {}, Neighbours.empty()) is not None and np.allclose(mw._route[-1], (0, 0))


def test_a_parked_robot_not_asked_stays():
    mw = MakeWay(0, R, (0.0, 0.0), corridor_clearance, MakeWayParams())
    other = asker(-1.0, 0.0, waits_on=(5,))  # waits on someone else
    parked = asker(-1.0, 0.0, robot=2, waits_on=(), status=ARRIVED)
    for k in range(40):
        t = 0.1 * k
        assert mw.step(t, np.zeros(3), {1: replace(other, t=t), 2: replace(parked, t=t)},
                       neighbours_of(other, parked)) is None
    assert not mw.active and mw.times == 0


def test_a_parked_robot_boxed_in_by_another_asks_it_in_turn():
    """The only way to a spot runs through a second parked robot: the first names it (its ``asks``, with the
    way it would take as its aim), and makes way itself once the second has gone."""
    mw = MakeWay(0, R, (0.0, 0.0), corridor_clearance, MakeWayParams())
    aim = [x for k in range(1, 13) for x in (-2.0 + 0.5 * k, 0.0)]
    b = asker(-1.0, 0.0, aim=aim)
    second = asker(1.5, 0.0, robot=2, waits_on=(), status=ARRIVED)  # parked further along the corridor
    for k in range(21):
        t = 0.1 * k
        out = mw.step(t, np.zeros(3), {1: replace(b, t=t), 2: replace(second, t=t)}, neighbours_of(b, second))
    assert out is None and not mw.active and mw.asks == (2,)
    way = np.asarray(mw.ask_aim).reshape(-1, 2)
    assert len(way) >= 2 and np.all(way[:, 0] > 0.0)  # on along the corridor, through the second robot
    gone = asker(6.0, 2.0, robot=2, waits_on=(), status=MAKING_WAY, t=3.2)  # it made way
    out = mw.step(3.2, np.zeros(3), {1: replace(b, t=3.2), 2: gone}, neighbours_of(b, gone))
    assert out is not None and mw.active and mw.asks == ()


def test_parked_in_a_corridor_makes_way_and_every_robot_arrives():
    """A robot parked at its goal in the middle of a 1 m corridor; another must pass it (maze-32-32-4, scen 2,
    10 robots: robot 1 waited on robot 7 until the time limit). It makes way; without it the second never
    arrives."""
    sc = load_scenario(str(DATA / "parked_in_corridor.toml"))
    for variant in ("full", "bvc"):
        result = run_inprocess(sc, variant=variant)
        assert result.end_reason == "all arrived" and result.metrics.collided == 0, variant
        goal = sc.agents[0].goal
        arrived_at = next(e.t for e in result.events if e.kind == "arrival" and e.robot == 0)
        after = result.times >= arrived_at
        away = np.hypot(result.poses[after, 0, 0] - goal[0], result.poses[after, 0, 1] - goal[1])
        assert away.max() > 1.0, variant  # it left its goal
    base = AgentConfig.from_scenario(sc)
    never = run_inprocess(sc, config=replace(base, make_way=replace(base.make_way, patience=math.inf)))
    assert never.metrics.arrived == 1


def test_parked_twice_in_a_corridor_the_robots_make_way_in_turn_and_every_robot_arrives():
    """Two robots parked in a 1 m corridor, a third passing through both (warehouse-10-20-10-2-1, scen 1, 50
    robots: the robot making way was boxed in by a second parked further along the aisle)."""
    sc = load_scenario(str(DATA / "parked_twice_in_corridor.toml"))
    for variant in ("full", "bvc"):
        result = run_inprocess(sc, variant=variant)
        assert result.end_reason == "all arrived" and result.metrics.collided == 0, variant



def test_the_route_to_a_spot_asked_again_is_the_one_searched_afresh():
    """route_to_spot keeps its last answer for the same question (a robot in a standoff asks every tick): asked
    again, or after other questions, each answer is what a fresh MakeWay searches; one that changed (the robot
    moved, a neighbour moved, the asker announced another path) is searched again."""
    mw = MakeWay(0, R, (0.0, 0.0), corridor_clearance, MakeWayParams())
    aim = [x for k in range(1, 13) for x in (-2.0 + 0.5 * k, 0.0)]
    b, other = asker(-1.0, 0.0, aim=aim), asker(3.5, -1.0, robot=2, waits_on=())  # in the room beyond
    questions = [(np.array([0.0, 0.0]), [b], neighbours_of(b, other)),
                 (np.array([0.0, 0.0]), [b], neighbours_of(b, other)),  # the same again
                 (np.array([0.1, 0.0]), [b], neighbours_of(b, other)),  # the robot moved
                 (np.array([0.1, 0.0]), [b], neighbours_of(b, replace(other, y=1.0))),  # a neighbour moved
                 (np.array([0.1, 0.0]), [replace(b, aim=aim[:4])], neighbours_of(b, replace(other, y=1.0)))]
    answers = [mw.route_to_spot(*q) for q in questions]
    fresh = [MakeWay(0, R, (0.0, 0.0), corridor_clearance, MakeWayParams()).route_to_spot(*q) for q in questions]
    assert all(a is not None for a in answers)
    for a, f in zip(answers, fresh, strict=True):
        assert np.array_equal(a, f)
    assert not np.array_equal(answers[2][-1], answers[3][-1])  # the moved neighbour changes the spot
    answers[0][0, 0] = 99.0  # an answer is the caller's: changing it changes no later answer
    assert np.array_equal(mw.route_to_spot(*questions[1]), fresh[1])


def test_a_route_to_a_spot_asked_within_a_region_stays_in_it():
    """A robot in a standoff steps aside only where its controller lets it drive (variant commit passes its
    relaxed cell): the route, the spot included, stays inside the region, or there is none. In a 1 m corridor
    with the asker behind, the nearest spot is in the room beyond its end; a region that holds the way there
    gives the same route, one that stops short of the room gives none."""
    from voronav.agent.bvc import HalfPlanes

    mw = MakeWay(0, R, (0.0, 0.0), corridor_clearance, MakeWayParams())
    aim = [x for k in range(1, 13) for x in (-2.0 + 0.5 * k, 0.0)]
    b = asker(-1.0, 0.0, aim=aim)
    free = mw.route_to_spot(np.array([0.0, 0.0]), [b], neighbours_of(b))
    assert free is not None and free[-1][0] > 3.0  # out of the corridor
    wide = HalfPlanes(np.array([[1.0, 0.0]]), np.array([float(free[:, 0].max()) + 1.0]))
    assert np.array_equal(mw.route_to_spot(np.array([0.0, 0.0]), [b], neighbours_of(b), wide), free)
    short = HalfPlanes(np.array([[1.0, 0.0]]), np.array([2.0]))  # its cell ends before the corridor does
    assert mw.route_to_spot(np.array([0.0, 0.0]), [b], neighbours_of(b), short) is None
