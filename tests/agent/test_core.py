"""The agent core's parts and its coordinator on small hand-made situations."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Point

from voronav.agent.bvc import HalfPlanes, buffered_voronoi_cell
from voronav.agent.core import AgentConfig, Observation, Telemetry, build_agent_core
from voronav.agent.corridor_client import path_crossings
from voronav.agent.deadlock import DeadlockParams, DeadlockResolver
from voronav.agent.gate import CorridorGate, GateParams
from voronav.agent.neighbours import NeighbourMemory, Neighbours
from voronav.agent.planner import Path as LatticePath
from voronav.agent.tracker import Limit, PathTracker, TrackerParams
from voronav.agent.variant import VariantFlags
from voronav.world.corridors import scenario_corridors
from voronav.world.messages import (
    ARRIVED,
    BOOK,
    DENIED,
    DRIVING,
    ERROR,
    GRANTED,
    STOPPED,
    WAITING,
    Beacon,
    ReservationReply,
    RobotState,
    Variant,
    WaitKind,
)
from voronav.world.scenario import load_scenario

TWO = Path(__file__).resolve().parents[1] / "data" / "two_corridors.toml"


def _beacon(rid, x, y, theta=0.0, v=0.0, t=0.0, status=DRIVING, radius=0.3, bound_for=None):
    return Beacon(rid, 1, t, x, y, theta, v, 0.0, radius, status, bound_for=bound_for)


def _line_path(x0, y0, x1, y1, step=0.05) -> LatticePath:
    n = int(round(math.hypot(x1 - x0, y1 - y0) / step)) + 1
    x, y = np.linspace(x0, x1, n), np.linspace(y0, y1, n)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    return LatticePath(np.array([0]), x, y, np.full(n, math.atan2(y1 - y0, x1 - x0)), s, s.copy())


# ------------------------------------------------------------------------------------------- variant flags
@pytest.mark.parametrize("name, bvc, lag, congestion, corridors, orca", [
    ("independent", False, False, False, False, False),
    ("bvc", True, False, False, False, False),
    ("bvc-lag", True, True, False, False, False),
    ("congestion", True, True, True, False, False),
    ("full", True, True, True, True, False),
    ("orca", False, False, False, False, True),
])
def test_each_variant_adds_one_layer(name, bvc, lag, congestion, corridors, orca):
    f = VariantFlags.of(name)
    assert (f.bvc, f.lag_aware, f.congestion, f.corridors, f.orca) == (bvc, lag, congestion, corridors, orca)
    assert f.name == Variant(name)
    assert not VariantFlags.of(name, lag_aware=False).lag_aware


@pytest.mark.parametrize("name, commit, keep, predict", [
    ("full", False, False, False),
    ("commit", True, True, True),
    ("commit-nokeep", True, False, True),
    ("commit-nopredict", True, True, False),
])
def test_the_commit_ablations_drop_one_half_each(name, commit, keep, predict):
    f = VariantFlags.of(name)
    assert (f.commit, f.keep, f.predict) == (commit, keep, predict)
    assert f.corridors and f.congestion and f.lag_aware  # everything of full underneath


def test_an_unknown_variant_is_named():
    with pytest.raises(ValueError, match="unknown variant 'fast'; known: independent, bvc"):
        VariantFlags.of("fast")


# ------------------------------------------------------------------------------------------- neighbours
def test_neighbour_memory_keeps_the_newest_beacon_and_forgets_the_old_and_far():
    mem = NeighbourMemory(0, timeout=2.0, sensing_radius=6.0)
    mem.hear([_beacon(0, 1, 1), _beacon(3, 2.0, 0.0, t=1.0), _beacon(3, 9.0, 9.0, t=0.5),  # older: ignored
              _beacon(5, 0.0, 7.0, t=1.0, status=ARRIVED), _beacon(8, 1.0, 0.0, math.pi / 2, v=0.5, t=0.2)])
    nb = mem.around(1.5, (0.0, 0.0))
    assert nb.ids.tolist() == [3, 8]  # not myself, not 5 (7 m away); by id
    assert nb.p.tolist() == [[2.0, 0.0], [1.0, 0.0]] and nb.age.tolist() == [0.5, pytest.approx(1.3)]
    assert nb.v[1] == pytest.approx([0.0, 0.5]) and nb.speed.tolist() == [0.0, 0.5]
    assert nb.ids.dtype == np.int64 and nb.status.tolist() == [DRIVING, DRIVING]
    assert mem.around(3.0, (0.0, 0.0)).ids.tolist() == [3]  # 8 not heard from for 2.8 s
    assert len(mem.around(10.0, (0.0, 0.0))) == 0


def test_neighbour_memory_around_is_the_exact_radius_test_over_everyone_heard():
    """``around`` looks only at the robots within the sensing radius along both axes before its exact test: the
    same rows, in the same order, as the exact test over every robot heard, while robots move, new ones are heard
    (in any id order) and some stand exactly on the radius along one axis."""
    rng = np.random.default_rng(11)
    mem = NeighbourMemory(0, timeout=2.0, sensing_radius=6.0)

    def everyone(t, xy):
        keep = [rid for rid in sorted(mem.beacons) if math.hypot(mem.beacons[rid].x - xy[0],
                                                                  mem.beacons[rid].y - xy[1]) <= 6.0
                and mem._kept(rid, mem.beacons[rid], t)]
        return keep

    ids = rng.permutation(np.arange(1, 60))
    for step in range(40):
        t = 0.1 * step
        heard = [_beacon(int(r), float(rng.uniform(-15, 15)), float(rng.uniform(-15, 15)), t=t)
                 for r in ids[: 20 + step]]
        heard.append(_beacon(int(ids[0]), 6.0, float(rng.uniform(-1, 1)), t=t))  # on the radius along x
        mem.hear(heard)
        xy = (float(rng.uniform(-1, 1)) if step % 2 else 0.0, 0.0)
        nb = mem.around(t, xy)
        assert nb.ids.tolist() == everyone(t, xy)
        for j, rid in enumerate(nb.ids.tolist()):
            assert nb.p[j].tolist() == [mem.beacons[rid].x, mem.beacons[rid].y]
    assert len(mem.beacons) == 59


def test_a_neighbour_heard_lately_counts_however_late_its_beacons_are():
    """With every beacon 2.5 s late (more than the timeout) the neighbour is still there while its beacons keep
    arriving, its disk grown by its age; once none has arrived for 0.5 s it is gone. (Judged by age alone, a 2 s
    beacon delay left every robot with no neighbours: all 20 collided.)"""
    mem = NeighbourMemory(0, timeout=2.0, sensing_radius=6.0)
    for k in range(10):
        t = 3.0 + 0.1 * k
        mem.hear([_beacon(4, 1.0, 0.0, v=0.5, t=t - 2.5)], t)
        nb = mem.around(t, (0.0, 0.0))
        assert nb.ids.tolist() == [4] and nb.age.tolist() == [pytest.approx(2.5)]
        assert list(mem.recent(t)) == [4]
    assert mem.around(4.3, (0.0, 0.0)).ids.tolist() == [4]  # last heard at 3.9
    assert len(mem.around(4.5, (0.0, 0.0))) == 0 and mem.recent(4.5) == {}
    fresh = NeighbourMemory(0, timeout=2.0, sensing_radius=6.0)  # a beacon younger than the timeout: the age rule
    fresh.hear([_beacon(4, 1.0, 0.0, t=3.0)], 3.5)
    assert fresh.around(4.9, (0.0, 0.0)).ids.tolist() == [4] and len(fresh.around(5.1, (0.0, 0.0))) == 0


def test_parked_neighbours_are_arrived_or_stopped():
    nb = Neighbours(np.zeros((3, 2)), np.zeros((3, 2)), np.full(3, 0.3), np.arange(3), np.array([DRIVING, ARRIVED,
                    STOPPED]), np.zeros(3), np.zeros(3))
    assert nb.parked().tolist() == [False, True, True]
    assert Neighbours.empty().parked().size == 0


# ------------------------------------------------------------------------------------------- path tracker
def test_tracker_progress_moves_forward_within_its_window():
    tr = PathTracker(TrackerParams(progress_window=10))
    tr.set_path(_line_path(0, 0, 5, 0))
    assert tr.path_id == 1 and tr.progress == 0
    assert tr.update_progress(np.array([0.2, 0.1])) == pytest.approx(0.1)
    assert tr.progress == 4
    tr.update_progress(np.array([4.0, 0.0]))  # far ahead: only the window's end
    assert tr.progress == 13
    tr.update_progress(np.array([0.0, 0.0]))  # behind: never back
    assert tr.progress == 13
    tr.set_path(_line_path(0, 0, 1, 0))
    assert tr.path_id == 2 and tr.progress == 0


def test_tracker_target_looks_ahead_stops_at_the_stop_point_and_in_the_cell():
    tr = PathTracker(TrackerParams(lookahead=0.6))
    tr.set_path(_line_path(0, 0, 5, 0))
    assert tr.target((5.0, 0.0), None, None) == pytest.approx([0.6, 0.0], abs=0.051)  # the sample at or before
    assert tr.target((5.0, 0.0), None, 4) == pytest.approx([0.2, 0.0])  # the stop point
    cell = buffered_voronoi_cell(np.array([0.0, 0.0]), 0.3, np.array([[1.0, 0.0]]), np.array([0.3]))
    assert tr.target((5.0, 0.0), cell, None)[0] <= 0.2 + 1e-9  # the cell ends at x = 0.2
    tr.progress = len(tr.path.x) - 5
    assert tr.target((5.0, 0.0), None, None) == pytest.approx([5.0, 0.0])  # the path's end: the goal itself


def _walls(*boxes):
    """The exact distance to a set of boxes (x0, y0, x1, y1), elementwise, as the controller asks it."""
    def clearance(x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        out = np.full(np.broadcast(x, y).shape, np.inf)
        for x0, y0, x1, y1 in boxes:
            dx = np.maximum(np.maximum(x0 - x, x - x1), 0.0)
            dy = np.maximum(np.maximum(y0 - y, y - y1), 0.0)
            out = np.minimum(out, np.hypot(dx, dy))
        return out if out.ndim else float(out)
    return clearance


def test_tracker_target_stays_in_sight_round_a_corner():
    """A path down a 1 m wide passage that turns right out of it below the right wall's corner (a door into a
    room, room-32-32-4): the look-ahead point beyond the corner would have the robot cut it, and the controller
    stop it at the wall for good. The target is the furthest sample whose straight line keeps the radius."""
    clearance = _walls((1.0, 1.0, 3.0, 3.0), (-2.0, -2.0, 0.0, 3.0))  # the passage is 0 <= x <= 1 above y = 1
    down, right = _line_path(0.5, 2.5, 0.5, 0.5), _line_path(0.5, 0.5, 2.5, 0.5)
    x, y = np.concatenate([down.x, right.x[1:]]), np.concatenate([down.y, right.y[1:]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    path = LatticePath(np.array([0]), x, y, np.zeros_like(x), s, s.copy())
    params = TrackerParams(lookahead=1.0)
    seen, blind = PathTracker(params, clearance, 0.3), PathTracker(params)
    for tr in (seen, blind):
        tr.set_path(path)
        tr.update_progress(np.array([0.68, 1.24]))  # off the path, 0.32 m from the right wall
    far, why = blind.limit(None, None)
    assert why is Limit.LOOKAHEAD and x[far] > 0.7  # beyond the corner: the line to it passes 0.3 m from it
    k, why = seen.limit(None, None)
    assert why is Limit.SIGHT and seen.progress < k < far
    f = np.linspace(0.0, 1.0, 200)
    line = clearance(0.68 + f * (x[k] - 0.68), 1.24 + f * (y[k] - 1.24))
    assert line.min() >= 0.3 - 1e-3  # in sight, to the check's sampling error
    nxt = k + 1  # the next sample is not
    assert clearance(0.68 + f * (x[nxt] - 0.68), 1.24 + f * (y[nxt] - 1.24)).min() < 0.3
    # Away from the walls, the look-ahead as before, with one lookup
    calls = []
    open_tr = PathTracker(params, lambda qx, qy: calls.append(1) or 5.0, 0.3)
    open_tr.set_path(_line_path(0, 0, 5, 0))
    open_tr.update_progress(np.array([0.0, 0.1]))
    assert open_tr.limit(None, None) == (20, Limit.LOOKAHEAD) and len(calls) == 1


# ------------------------------------------------------------------------------------------- deadlock resolver
def _stuck(resolver, tracker, nb, t0=0.0, until=3.0):
    out = None
    for t in np.arange(t0, until, 0.1):
        out = resolver.resolve(float(t), np.array([1.0, 0.0, 0.0]), "cell", nb, False, tracker, np.array([2.0, 0.0]),
                               replan=lambda: False, retarget=lambda: np.array([9.0, 9.0]))
    return out


def test_a_stuck_robot_yields_to_a_lower_id_and_replans_round_it():
    tr = PathTracker()
    tr.set_path(_line_path(0, 0, 5, 0))
    tr.progress = 20
    res = DeadlockResolver(5, 0.3, DeadlockParams(stuck_time=2.0, yield_time=6.0))
    nb = Neighbours.moving([[1.8, 0.0]], [[0.0, 0.0]], [0.3])  # id 0 (lower), 0.2 m gap ahead
    calls = []

    def replan():
        calls.append(res.obstacles())
        return True

    target, t = None, 0.0
    while not calls and t < 3.0:
        target = res.resolve(t, np.array([1.0, 0.0, 0.0]), "cell", nb, False, tr, np.array([2.0, 0.0]),
                             replan=replan, retarget=lambda: np.array([1.0, 1.0]))
        t = round(t + 0.1, 1)
    assert t == pytest.approx(2.1)  # after stuck_time without progress
    assert len(calls) == 1 and len(calls[0]) == 1  # the neighbour became a temporary obstacle ...
    disk = calls[0][0]
    assert disk.contains(disk.centroid) and disk.centroid.x == pytest.approx(1.8)
    assert disk.distance(__import__("shapely").geometry.Point(1.0, 0.0)) > 0  # ... that leaves the robot out
    assert target == pytest.approx([1.0, 1.0]) and res.yields == 1  # the target on the new path
    assert not res.yield_over(7.0) and res.yield_over(8.2) and res.obstacles() == ()


def test_a_stuck_robot_with_no_path_round_steps_to_the_right():
    tr = PathTracker()
    tr.set_path(_line_path(0, 0, 5, 0))
    res = DeadlockResolver(0, 0.3, DeadlockParams(stuck_time=2.0))  # id 0: nobody has priority over it
    nb = Neighbours.moving([[1.8, 0.0]], [[0.0, 0.0]], [0.3])
    step = _stuck(res, tr, nb, until=2.15)
    # to the right of the line towards the neighbour (+x): -y, tilted back
    assert step[1] < -0.5 and step[0] < 1.0 and res.detours == 1 and res.yields == 0
    assert math.hypot(step[0] - 1.0, step[1]) == pytest.approx(0.8)


def test_a_robot_held_on_purpose_is_not_stuck():
    tr = PathTracker()
    tr.set_path(_line_path(0, 0, 5, 0))
    res = DeadlockResolver(5, 0.3)
    nb = Neighbours.moving([[1.8, 0.0]], [[0.0, 0.0]], [0.3])
    for t in np.arange(0.0, 5.0, 0.1):
        out = res.resolve(float(t), np.array([1.0, 0.0, 0.0]), "cell", nb, True, tr, np.array([2.0, 0.0]),
                          replan=lambda: pytest.fail("held robots do not replan"), retarget=lambda: None)
        assert out == pytest.approx([2.0, 0.0])
    assert res.yields == res.detours == 0


def test_a_standoff_backs_off_along_the_trail_just_clear_of_the_others_path():
    tr = PathTracker()
    tr.set_path(_line_path(3, 0, -2, 0))  # westbound, came along y = 0 from x = 3
    res = DeadlockResolver(5, 0.3, DeadlockParams(stuck_time=100.0))
    nb = Neighbours.moving([[0.0, -0.6]], [[0.0, 0.0]], [0.3])
    for k, x in enumerate(np.arange(3.0, 0.29, -0.05)):  # drive in, laying the trail
        res.resolve(0.1 * k, np.array([x, 0.0, math.pi]), "cell", nb, False, tr, np.array([x - 0.5, 0.0]),
                    replan=lambda: False, retarget=lambda: None)
    here = np.array([0.3, 0.0, math.pi])
    north = np.array([[0.0, -0.6], [0.0, 0.0], [0.0, 3.0]])  # the other's position and path ahead
    assert res.back_off(10.0, here, north, 0.3) and res.backing_off and res.backoffs == 1
    goal = res.resolve(10.0, here, "cell", nb, False, tr, np.array([0.0, 0.0]), replan=lambda: False,
                       retarget=lambda: None)
    assert goal[1] == pytest.approx(0.0) and 0.3 < goal[0] <= 1.0  # back the way it came ...
    at = np.array([0.7, 0.0, 0.0])
    while res.backing_off and at[0] < 3.0:  # ... to the first trail point clear of the path by 0.7 m
        end = res.resolve(10.0, at, "cell", nb, False, tr, np.array([0.0, 0.0]), replan=lambda: False,
                          retarget=lambda: None)
        if math.hypot(end[0] - at[0], end[1] - at[1]) < 1e-9:
            break
        at = np.array([end[0], end[1], 0.0])
    assert 0.7 <= at[0] <= 0.85
    out = res.resolve(14.0, at, "cell", nb, False, tr, np.array([0.0, 0.0]), replan=lambda: False,
                      retarget=lambda: None)  # after the hold it drives on
    assert not res.backing_off and out == pytest.approx([0.0, 0.0])
    head_on = np.array([[-0.6, 0.0], [3.0, 0.0]])  # the other wants the way it came: no back-off helps
    assert not res.back_off(20.0, at, head_on, 0.3) and not res.backing_off


def _standing_at_the_end_of_a_trail():
    """A resolver that drove west along y = 0 from x = 3 to 0.3 (its trail), a neighbour at (0, -0.6) whose path
    goes north through it: (the resolver, the robot's pose, the neighbour's position and path ahead)."""
    tr = PathTracker()
    tr.set_path(_line_path(3, 0, -2, 0))
    res = DeadlockResolver(5, 0.3, DeadlockParams(stuck_time=100.0))
    nb = Neighbours.moving([[0.0, -0.6]], [[0.0, 0.0]], [0.3])
    for k, x in enumerate(np.arange(3.0, 0.29, -0.05)):
        res.resolve(0.1 * k, np.array([x, 0.0, math.pi]), "cell", nb, False, tr, np.array([x - 0.5, 0.0]),
                    replan=lambda: False, retarget=lambda: None)
    return res, np.array([0.3, 0.0, math.pi]), np.array([[0.0, -0.6], [0.0, 0.0], [0.0, 3.0]])


def test_a_standoff_does_not_back_into_a_follower():
    res, here, north = _standing_at_the_end_of_a_trail()
    follower = np.array([[1.0, 0.0]])  # 0.7 m behind it on its trail
    assert not res.back_off(10.0, here, north, 0.3, follower, np.array([0.3])) and not res.backing_off
    far = np.array([[1.0, 2.0]])  # a robot off the trail does not stop it
    assert res.back_off(10.0, here, north, 0.3, far, np.array([0.3])) and res.backing_off


def test_a_back_off_the_cell_would_not_let_the_robot_drive_is_not_started():
    """Given the region the controller keeps the robot in (its relaxed cell), a back-off whose trail leaves it is
    refused, so the standoff's other robot gets its turn; one inside it is started as before."""
    res, here, north = _standing_at_the_end_of_a_trail()
    behind_plane = HalfPlanes(np.array([[1.0, 0.0]]), np.array([0.5]))  # x <= 0.5: a robot behind it
    assert not res.back_off(10.0, here, north, 0.3, within=behind_plane) and not res.backing_off
    roomy = HalfPlanes(np.array([[1.0, 0.0]]), np.array([2.0]))
    assert res.back_off(10.0, here, north, 0.3, within=roomy) and res.backing_off


# ------------------------------------------------------------------------------------------- corridor gate
@pytest.fixture(scope="module")
def two():
    sc = load_scenario(TWO)
    return sc, scenario_corridors(sc)


def _gate(two, robot=5):
    sc, corridors = two
    return CorridorGate(robot, corridors, sc.robot.radius, sc.world.rasterize(0.05), params=GateParams())


def test_mouth_queue_lets_only_the_robot_nearest_the_entry_drive(two):
    gate = _gate(two)
    tr = PathTracker()
    tr.set_path(_line_path(2.5, 11.5, 2.5, 1.0))
    entry = path_crossings(tr.path, two[1])[0].entry_index
    k = int(np.argmin(np.abs(tr.path.y - 9.8)))  # 1.8 m from the entry at y = 8
    tr.progress = k
    me = np.array([2.5, tr.path.y[k], -math.pi / 2])
    ahead = Neighbours.moving([[2.5, 8.5]], [[0.0, -0.5]], [0.3])  # 0.5 m from the entry: nearer, 0.7 m gap
    d = gate.queue(me, ahead, tr, None)
    assert d.stop_index == k and d.retreat is None  # in the zone: hold where it is
    close = Neighbours.moving([[2.5, 9.0]], [[0.0, -0.5]], [0.3])  # and right in front (gap 0.2 m < 0.5)
    d = gate.queue(me, close, tr, None)
    assert d.stop_index == k and d.retreat is not None and d.retreat[1] > me[1]  # backs away from it
    behind = Neighbours.moving([[2.5, 10.5]], [[0.0, -0.5]], [0.3])
    assert gate.queue(me, behind, tr, None).stop_index is None  # nobody nearer: it drives
    parked = Neighbours(ahead.p, ahead.v, ahead.r, ahead.ids, np.array([WAITING]), ahead.speed, ahead.age)
    assert gate.queue(me, parked, tr, None).stop_index is None  # a robot not driving is no one to wait for
    # outside the zone: hold at its edge
    k_far = int(np.argmin(np.abs(tr.path.y - 10.8)))
    tr.progress = k_far
    d = gate.queue(np.array([2.5, tr.path.y[k_far], 0.0]), ahead, tr, None)
    assert tr.path.s[entry] - tr.path.s[d.stop_index] == pytest.approx(2.0, abs=0.06)


def test_a_waiting_robot_holds_where_the_denial_found_it_or_beside_the_stop_point(two):
    gate = _gate(two)
    tr = PathTracker()
    tr.set_path(_line_path(2.5, 11.5, 2.5, 1.0))
    tr.progress = 10
    assert gate.hold(True, 30, tr) == (10, None)  # it stays at 10 (where it started waiting), not 30
    tr.progress = 40
    assert gate.hold(True, 30, tr)[0] == 10  # still the first waiting point
    gate.hold(False, 30, tr)  # done waiting
    stop, spot = gate.hold(True, 30, tr)  # waits again, already past the stop point: a spot beside it
    assert spot is not None and abs(spot[0] - 2.5) == pytest.approx(1.2) and spot[1] == pytest.approx(tr.path.y[30])


def test_a_sync_that_would_see_nothing_new_is_skipped_but_keeps_the_stop_point(two):
    gate = _gate(two)
    tr = PathTracker()
    tr.set_path(_line_path(2.5, 11.5, 2.5, 1.0))
    first = gate.sync(0.0, tr, (2.5, 11.5))
    assert [r.op for r in first.requests] == [BOOK] and first.stop_index is not None
    again = gate.sync(0.0, tr, (2.5, 11.5))
    assert again.requests == [] and again.stop_index == first.stop_index
    later = gate.sync(1.6, tr, (2.5, 11.5))  # time moved: the unanswered request is sent again
    assert [r.request_id for r in later.requests] == [first.requests[0].request_id]


# ------------------------------------------------------------------------------------------- the coordinator
def _state(rid, x, y, theta, t=0.0, v=0.0):
    return RobotState(rid, t, x, y, theta, v, 0.0)


def _reply(req, status, t, until=0.0, holder=-1):
    return ReservationReply(req.robot, t, req.request_id, status, req.corridor, req.direction, req.start, req.end,
                            holder, -req.direction if status == DENIED else 0, until, "")


@pytest.fixture(scope="module")
def two_sc():
    return load_scenario(TWO)


def _core(sc, robot=0):
    return build_agent_core(sc, sc.agents[robot])


def test_case_3_a_denied_robot_takes_the_other_corridor_when_the_wait_is_long(two_sc):
    core = _core(two_sc)
    a = two_sc.agents[0]
    act = core.step(Observation(0.0, _state(0, *a.start)))
    (req,) = act.requests
    first = path_crossings(core.path, core.corridors)
    assert req.op == BOOK and req.corridor == first[0].corridor and isinstance(act.telemetry, Telemetry)
    stop = act.telemetry.stop_index  # may not pass the stop point 2 m before the entry until granted
    assert stop is not None and core.path.y[stop] >= 10.0 - 1e-9 and act.telemetry.target[1] >= 10.0 - 1e-9
    path_id = core.path_id
    act = core.step(Observation(0.1, _state(0, *a.start, t=0.1), replies=(_reply(req, DENIED, 0.1, 100.0, 1),)))
    assert core.path_id > path_id and core.replans >= 1 and not core.waiting
    other = path_crossings(core.path, core.corridors)
    assert [c.corridor for c in other] != [first[0].corridor]  # round the denied corridor, through the other
    assert max(core.path.x) > 7.0


def test_an_error_reply_blocks_briefly_so_the_robot_waits_and_then_books_again(two_sc):
    core = _core(two_sc)
    a = two_sc.agents[0]
    (req,) = core.step(Observation(0.0, _state(0, *a.start))).requests
    path_id = core.path_id
    act = core.step(Observation(0.1, _state(0, *a.start, t=0.1), replies=(_reply(req, ERROR, 0.1),)))
    # blocked for error_block + block_margin = 3 s: waiting is cheaper than the 10 m detour
    assert core.waiting and core.path_id == path_id and act.requests == ()
    assert act.beacon.status == DRIVING  # the beacon says what it was at the start of the tick
    act = core.step(Observation(0.2, _state(0, *a.start, t=0.2)))
    assert act.beacon.status == WAITING and act.command.v == 0.0
    t, requests = 0.2, []
    while not requests and t < 5.0:
        t = round(t + 0.1, 1)
        requests = core.step(Observation(t, _state(0, *a.start, t=t))).requests
    assert 3.0 <= t <= 3.3 and [r.op for r in requests] == [BOOK] and requests[0].corridor == req.corridor


def test_a_lease_that_lapses_inside_the_corridor_does_not_stop_the_robot(two_sc):
    core = _core(two_sc)
    a = two_sc.agents[0]
    (req,) = core.step(Observation(0.0, _state(0, *a.start))).requests
    core.step(Observation(0.1, _state(0, *a.start, t=0.1), replies=(_reply(req, GRANTED, 0.1),)))
    assert core.gate.client.holds(req.corridor)
    core.step(Observation(3.0, _state(0, 2.5, 7.8, -math.pi / 2, t=3.0, v=0.8)))  # in, on its lease
    # the robot is now half way through the corridor, long after its lease ended
    t = req.end + 5.0
    act = core.step(Observation(t, _state(0, 2.5, 6.0, -math.pi / 2, t=t, v=0.5)))
    assert act.telemetry.stop_index is None and act.command.v > 0.0  # it goes on through
    assert all(r.op != BOOK for r in act.requests) and core.gate.client.holds(req.corridor)


def test_inside_a_corridor_the_way_back_is_closed(two_sc):
    """A robot inside a corridor it entered on a lease may not replan back through the stretch it came along
    (warehouse-10-20-10-2-1: a robot turned round in an aisle segment, round a robot parked ahead, into the one
    following it in; both stood head-on until the time limit)."""
    core = _core(two_sc)
    a = two_sc.agents[0]
    (req,) = core.step(Observation(0.0, _state(0, *a.start))).requests
    core.step(Observation(0.1, _state(0, *a.start, t=0.1), replies=(_reply(req, GRANTED, 0.1),)))
    core.step(Observation(3.0, _state(0, 2.5, 7.8, -math.pi / 2, t=3.0, v=0.8)))  # in, on its lease
    (closed,) = core.gate.behind((2.5, 6.0))
    assert closed.contains(Point(2.5, 7.0)) and not closed.contains(Point(2.5, 5.8))
    assert not closed.contains(Point(2.5, 5.0))
    assert core.gate.behind((2.5, 12.0)) == ()  # outside every corridor


def test_the_mouth_queue_makes_the_second_robot_back_off(two_sc):
    core = _core(two_sc)
    a = two_sc.agents[0]
    (req,) = core.step(Observation(0.0, _state(0, *a.start))).requests
    core.step(Observation(0.1, _state(0, *a.start, t=0.1), replies=(_reply(req, GRANTED, 0.1),)))
    # robot 0 stands 1.4 m from the entry; robot 3 (higher id, but nearer the entry, bound for the same
    # corridor) drives just in front
    st = _state(0, 2.5, 9.4, -math.pi / 2, t=0.2)
    ahead = _beacon(3, 2.5, 8.85, -math.pi / 2, v=0.3, t=0.2, bound_for=req.corridor)
    act = core.step(Observation(0.2, st, beacons=(ahead,)))
    assert act.telemetry.target[1] > 9.4  # backing away from the robot ahead, up the approach
    assert act.telemetry.neighbours == 1 and act.telemetry.wait is WaitKind.QUEUE
    assert core.step(Observation(0.3, st, beacons=(ahead,))).beacon.bound_for == req.corridor  # its queue


def test_the_mouth_queue_is_of_the_robots_bound_for_that_corridor(two_sc):
    """A robot nearer the entry that is bound for another corridor (a room with several doors) is no part of the
    queue: queues for different doors must not wait on each other."""
    core = _core(two_sc)
    a = two_sc.agents[0]
    (req,) = core.step(Observation(0.0, _state(0, *a.start))).requests
    core.step(Observation(0.1, _state(0, *a.start, t=0.1), replies=(_reply(req, GRANTED, 0.1),)))
    st = _state(0, 2.5, 9.4, -math.pi / 2, t=0.2)
    other = _beacon(3, 3.3, 8.85, 0.0, v=0.3, t=0.2, bound_for=req.corridor + 1)
    act = core.step(Observation(0.2, st, beacons=(other,)))
    assert act.telemetry.wait is not WaitKind.QUEUE and act.telemetry.target[1] < 9.4


def test_an_arrived_robot_releases_its_bookings_and_stops(two_sc):
    core = _core(two_sc)
    a = two_sc.agents[0]
    (req,) = core.step(Observation(0.0, _state(0, *a.start))).requests
    core.step(Observation(0.1, _state(0, *a.start, t=0.1), replies=(_reply(req, GRANTED, 0.1),)))
    gx, gy, gth = a.goal
    act = core.step(Observation(30.0, _state(0, gx, gy, gth, t=30.0, v=0.3)))
    assert core.arrived and [r.op for r in act.requests] == ["release"]
    assert act.telemetry.target is None and act.telemetry.neighbours == 0 and act.command.v < 0.3
    assert core.remaining(gx, gy, gth) == 0.0
    nxt = core.step(Observation(30.1, _state(0, gx, gy, gth, t=30.1)))
    assert nxt.beacon.status == ARRIVED


def test_remaining_is_none_off_the_lattice(two_sc):
    core = _core(two_sc)
    assert core.remaining(5.0, 6.0, 0.0) is None  # inside the shelving
    assert core.remaining(*two_sc.agents[0].start) > 5.0


def test_config_rejects_an_unknown_variant(two_sc):
    with pytest.raises(ValueError, match="unknown variant"):
        AgentConfig.from_scenario(two_sc, "nope")


def test_the_mouth_queue_does_not_wait_on_a_robot_that_has_stood_for_long(two):
    gate = _gate(two)
    tr = PathTracker()
    tr.set_path(_line_path(2.5, 11.5, 2.5, 1.0))
    k = int(np.argmin(np.abs(tr.path.y - 9.8)))
    tr.progress = k
    me = np.array([2.5, tr.path.y[k], -math.pi / 2])
    ahead = Neighbours.moving([[2.5, 8.5]], [[0.0, 0.0]], [0.3])
    assert gate.queue(me, ahead, tr, None).stop_index == k  # queued behind it ...
    boxed = Neighbours(ahead.p, ahead.v, ahead.r, ahead.ids, ahead.status, ahead.speed, ahead.age,
                       still=np.array([GateParams().queue_patience + 1.0]))
    assert gate.queue(me, boxed, tr, None).stop_index is None  # ... but not behind one boxed in for long


def test_neighbour_memory_knows_how_long_each_has_stood():
    mem = NeighbourMemory(0, timeout=5.0, sensing_radius=6.0)
    for t in np.arange(0.0, 3.01, 0.5):
        x = 1.0 + (0.5 * t if t <= 1.0 else 0.5)  # moves for 1 s, then stands
        mem.hear([_beacon(4, x, 0.0, t=float(t))])
    nb = mem.around(3.0, (0.0, 0.0))
    assert nb.still[0] == pytest.approx(2.0)


def test_a_robot_wedged_against_a_wall_backs_off_along_the_clearance_and_replans(two_sc):
    """The clearance at the robot is exactly its radius and drops along its path (a shelf corner): the controller
    refuses every step towards the target. After frozen_time the robot steps off along the clearance's gradient
    and plans again from there."""
    core = _core(two_sc)
    x0, y0 = 2.5, 10.5
    radius = two_sc.robot.radius

    def wedge(x, y):  # rises away from the wall (+x), falls steeply along the path (-y)
        return radius + 0.2 * (x - x0) - 5.0 * max(0.0, y0 - y) - 5.0 * max(0.0, y - y0 - 0.5)

    core._clearance = wedge
    core.resolver.clearance = wedge
    st = _state(0, x0, y0, -math.pi / 2)
    reqs = core.step(Observation(0.0, st)).requests
    core.step(Observation(0.1, st, replies=tuple(_reply(r, GRANTED, 0.1) for r in reqs)))
    path_id = core.path_id
    t, moved = 0.1, []
    while core.resolver.escapes == 0 and t < 3.0:
        t = round(t + 0.1, 1)
        act = core.step(Observation(t, _state(0, x0, y0, st.theta, t=t)))
        moved.append(act.command.v)
    assert core.resolver.escapes == 1 and 1.0 <= t <= 1.5 and max(moved[:-1]) == 0.0  # frozen, then escaping
    target = act.telemetry.target
    # 0.3 m up the clearance's gradient: clearer than where it stands
    assert math.hypot(target[0] - x0, target[1] - y0) == pytest.approx(0.3, abs=1e-6)
    assert wedge(*target) > wedge(x0, y0)
    tx, ty = (target[0] - x0) / 0.3, (target[1] - y0) / 0.3
    for k in range(40):  # drive the step (turn, then out), then it replans from where it ends
        t = round(t + 0.1, 1)
        d = min(0.3, 0.01 * k)
        core.step(Observation(t, _state(0, x0 + d * tx, y0 + d * ty, math.atan2(ty, tx), t=t)))
        if not core.resolver.escaping:
            break
    assert not core.resolver.escaping and core.path_id > path_id


def _commit_ticks(sc, variant, ticks=12):
    """A core of ``variant`` driving off from robot 0's start for ``ticks`` with robot 1 heard 1 s late, 1.5 m
    ahead of it, announcing a run that stands still: (core, the cells of each tick)."""
    from voronav.agent.commit import encode_run

    core = build_agent_core(sc, sc.agents[0], variant=variant)
    x, y, th = sc.agents[0].start
    ox, oy = x + 1.5 * math.cos(th), y + 1.5 * math.sin(th)
    run = encode_run(ox, oy, np.array([[ox, oy]] * 10), 0.1, 0.01)
    pose, v, cells = np.array([x, y, th]), 0.0, []
    for k in range(ticks):
        t = 1.0 + 0.1 * k
        b = Beacon(1, k + 1, t - 1.0, ox, oy, th, 0.0, 0.0, 0.3, DRIVING, run=run)
        act = core.step(Observation(t, RobotState(0, t, *pose, v, 0.0), beacons=(b,)))
        cells.append(core.last_cell)
        v, w = act.command.v, act.command.omega
        pose = pose + 0.1 * np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w])
    return core, cells


def test_commit_nopredict_reads_no_run_and_commit_nokeep_keeps_none(two_sc):
    """The ablations of variant commit: ``commit-nopredict`` places a neighbour at its beacon with the lag-aware
    buffer, as ``full`` does (the same cell, tick for tick, until their commands differ), where ``commit`` places
    it on its run; ``commit-nokeep`` announces runs that bind nothing (never refuses its core's command), where
    ``commit`` has a second's worth of runs binding it."""
    full, full_cells = _commit_ticks(two_sc, "full", 1)
    blind, blind_cells = _commit_ticks(two_sc, "commit-nopredict", 1)
    seer, seer_cells = _commit_ticks(two_sc, "commit", 1)
    assert blind._sweeps is None and seer._sweeps is not None
    np.testing.assert_allclose(blind_cells[0].offsets, full_cells[0].offsets)
    assert not np.allclose(seer_cells[0].offsets, full_cells[0].offsets)  # on the run: no second of growth
    nokeep, _ = _commit_ticks(two_sc, "commit-nokeep")
    keep, _ = _commit_ticks(two_sc, "commit")
    assert keep.commitment.h == pytest.approx(1.0) and nokeep.commitment.h == pytest.approx(1.0)
    assert nokeep.commitment.refused == 0 and len(nokeep.commitment._binding) == 1
    assert len(keep.commitment._binding) > 5


def test_a_wedged_robot_that_keeps_turning_a_little_is_frozen_all_the_same(two_sc):
    """The walls hold the robot at a corner's edge while its heading is a little off the path: the controller
    refuses every speed but turns it, the turn decaying as the heading comes round, and each replanned path
    restarts the turn. A turn on the spot is no motion: it escapes after frozen_time as if it stood still (it
    stood at a door of room-32-32-4 for 200 s when the turn counted as moving)."""
    core = _core(two_sc)
    x0, y0 = 2.5, 10.5
    radius = two_sc.robot.radius

    def wedge(x, y):
        return radius + 0.2 * (x - x0) - 5.0 * max(0.0, y0 - y) - 5.0 * max(0.0, y - y0 - 0.5)

    core._clearance = wedge
    core.resolver.clearance = wedge
    off = -math.pi / 2 + 0.3  # 0.3 rad off the path down x = 2.5
    st = _state(0, x0, y0, off)
    reqs = core.step(Observation(0.0, st)).requests
    core.step(Observation(0.1, st, replies=tuple(_reply(r, GRANTED, 0.1) for r in reqs)))
    t, theta, omega, turns, speeds = 0.1, off, 0.0, [], []
    while core.resolver.escapes == 0 and t < 4.0:
        t = round(t + 0.1, 1)
        if abs(t - round(t)) < 1e-9:  # every second the turn starts again
            theta = off
        act = core.step(Observation(t, RobotState(0, t, x0, y0, theta, 0.0, omega)))
        omega = act.command.omega
        theta += omega * 0.1
        turns.append(abs(omega))
        speeds.append(act.command.v)
    assert max(turns) > 0.1 and max(speeds[:-1]) == 0.0  # it turned, and the walls let it go nowhere
    assert core.resolver.escapes == 1 and t <= 1.5


@pytest.mark.parametrize("cycle_length, resolved", [(6, True), (2, False)])
def test_a_wait_for_cycle_of_three_is_a_standoff_and_the_robot_steps_aside(two_sc, cycle_length, resolved,
                                                                           monkeypatch):
    """Robot 0 waits on robot 1, 1 on 2, and 2 on 0 (their beacons say so), all still: no two wait on each
    other, yet none can move. Robot 0 clears the path of the one that waits on it (2, coming west along
    y = 10.5 through it): it has no trail to back along (it has just started), so it steps aside to the nearest
    free spot clear of 2's path by both radii and the margin. With cycles of two only, nothing happens."""
    monkeypatch.setattr("voronav.agent.deadlock.CYCLE_LENGTH", cycle_length)
    core = _core(two_sc)
    pose = np.array([2.5, 10.5, -math.pi / 2])
    west = [3.3, 10.5, 1.0, 10.5]  # 2's path ahead, through robot 0
    for k in range(30):
        t = round(0.1 * k, 1)
        b1 = Beacon(1, k + 1, t, 2.5, 9.8, -math.pi / 2, 0.0, 0.0, 0.3, WAITING, [2], [])
        b2 = Beacon(2, k + 1, t, 3.3, 10.5, math.pi, 0.0, 0.0, 0.3, DRIVING, [0], west)
        core.neighbours.hear([b1, b2], t)
        nb = core._around(t, pose)
        core._check_standoff(t, pose, nb, WaitKind.CORRIDOR, (1,))
    assert core.resolver.backing_off is resolved and core.resolver.steps_aside == int(resolved)
    if resolved:
        route, _, _ = core.resolver._backoff
        end = route[-1]
        assert abs(end[1] - 10.5) >= 0.3 + 0.3 + core.cfg.make_way.margin - 1e-9  # clear of 2's path
        assert core._clearance(*end) >= 0.3 and math.hypot(end[0] - 2.5, end[1] - 9.8) >= 0.6  # free


@pytest.mark.parametrize("variant, resolved", [("commit", True), ("full", False)])
def test_a_standoff_heard_through_lagging_beacons_lasts_while_the_robot_stands(two_sc, variant, resolved):
    """Robot 0 waits for a corridor held by robot 2, which waits on 0; 2's beacons name 0 for 1.5 s, then not
    for 0.5 s (late, lost, or 2's wait flipping to a booking not yet answered), over and over. ``full`` takes
    each gap for the end of the standoff and starts counting again, so the 2 s never pass; ``commit`` keeps the
    standoff while robot 0 stands (for its standoff time and a round trip of its delay) and steps aside."""
    core = build_agent_core(two_sc, two_sc.agents[0], variant=variant)
    pose = np.array([2.5, 10.5, -math.pi / 2])
    west = [3.3, 10.5, 1.0, 10.5]  # 2's path ahead, through robot 0
    for k in range(100):
        t = round(0.1 * k, 1)
        names = [0] if k % 20 < 15 else []
        b2 = Beacon(2, k + 1, t, 3.3, 10.5, math.pi, 0.0, 0.0, 0.3, DRIVING, names, west)
        core.neighbours.hear([b2], t)
        nb = core._around(t, pose)
        core._check_standoff(t, pose, nb, WaitKind.CORRIDOR, (2,) if names else ())
        if core.resolver.backing_off:
            break
    assert core.resolver.backing_off is resolved
    if resolved:
        assert 2.0 <= t <= 4.0  # once it has lasted its standoff time, counted across the gaps
