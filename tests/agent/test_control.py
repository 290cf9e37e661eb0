import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from voronav.agent.bvc import HalfPlanes, buffered_voronoi_cell, furthest_inside_along_path
from voronav.agent.control import ControllerParams, UnicycleLimits, _worst, arc_displacement, clamp, track, wrap_angle
from voronav.agent.planner import Path
from voronav.world.scenario import RobotSpec

LIM = UnicycleLimits.from_robot(RobotSpec())  # v 1.0, ω 2.0, a 1.0, α 4.0, radius 0.3
DT = 0.1
PARAMS = ControllerParams()


# ------------------------------------------------------------------------------------------- test drivers
# The controller's closed-loop tests drive it with a minimal follower and an exact integrator of their own (the
# product's follower is agent.tracker, tested with the agent core; the world integrates in world.sim).
@dataclass(frozen=True)
class FollowParams:
    lookahead: float = 0.6  # m along the path from the robot's projection to the target point
    projection_window: float = 1.0  # m of path ahead of the current progress searched for the projection
    goal_tolerance: float = 0.05  # m: within this of the path's last sample the path is done


FOLLOW = FollowParams()


class FollowState(NamedTuple):
    """Result of ``follow_path``: progress along the path, the point to drive to, and whether the path is done."""

    progress_index: int
    target: np.ndarray  # (x, y)
    done: bool


def unicycle_step(pose: Sequence[float], v: float, omega: float, dt: float) -> np.ndarray:
    """The exact pose after driving at constant (v, ω) for dt (heading not wrapped)."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    d = arc_displacement(th, v, omega, dt)
    return np.array([x + d[0], y + d[1], th + omega * dt])


# ============================================================================================ following
def follow_path(path: Path, progress_index: int, pose: Sequence[float], cell: HalfPlanes | None,
                params: FollowParams = FOLLOW) -> FollowState:
    """The robot's new progress index (nearest sample within the projection window ahead), and the target: the
    sample ``lookahead`` metres further, clipped to the last sample before the path leaves the cell."""
    n = path.x.shape[0]
    if n == 0:
        raise ValueError("empty path")
    k0 = int(np.clip(progress_index, 0, n - 1))
    px, py = float(pose[0]), float(pose[1])
    # Search forward only: progress never goes back, so a path that passes near itself cannot pull the robot back.
    k_end = int(np.searchsorted(path.s, path.s[k0] + params.projection_window, side="right"))
    k_end = max(k_end, k0 + 1)
    d2 = (path.x[k0:k_end] - px) ** 2 + (path.y[k0:k_end] - py) ** 2
    k = k0 + int(np.argmin(d2))

    goal_d = math.hypot(path.x[-1] - px, path.y[-1] - py)
    done = goal_d <= params.goal_tolerance and path.s[-1] - path.s[k] <= params.lookahead + 1e-9

    j = min(int(np.searchsorted(path.s, path.s[k] + params.lookahead, side="left")), n - 1)
    if cell is not None:
        if not cell.contains(np.array([path.x[k], path.y[k]])):
            # Algorithm 1: the next position is not in the BVC, so the robot holds where it is.
            return FollowState(k, np.array([px, py]), done)
        j = min(j, furthest_inside_along_path(cell, path.x, path.y, k))
    return FollowState(k, np.array([path.x[j], path.y[j]]), done)



coord = st.floats(-5.0, 5.0)
angle = st.floats(-math.pi, math.pi)


def _path(x: np.ndarray, y: np.ndarray) -> Path:
    """A Path from dense samples: heading from the chord, arc length from the steps, time at v_max."""
    steps = np.hypot(np.diff(x), np.diff(y))
    s = np.concatenate([[0.0], np.cumsum(steps)])
    theta = np.unwrap(np.arctan2(np.diff(y), np.diff(x)))
    theta = np.concatenate([theta, theta[-1:]])
    return Path(states=np.array([0]), x=x, y=y, theta=theta, s=s, t=s / LIM.v_max)


def _random_cell(rng: np.random.Generator, p: np.ndarray) -> HalfPlanes:
    k = int(rng.integers(1, 5))
    ang = rng.uniform(0, 2 * np.pi, k)
    dist = rng.uniform(0.61, 3.0, k)
    nbrs = p + dist[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    return buffered_voronoi_cell(p, 0.3, nbrs, np.full(k, 0.3))


def test_limits_from_robot():
    spec = RobotSpec(radius=0.4, v_max=1.5, omega_max=3.0, a_max=2.0, alpha_max=5.0)
    assert UnicycleLimits.from_robot(spec) == UnicycleLimits(1.5, 3.0, 2.0, 5.0, 0.4)


def test_unicycle_step_is_exact_on_a_circle():
    pose = np.array([1.0, 0.0, math.pi / 2])
    end = unicycle_step(pose, 1.0, 1.0, math.pi / 2)  # quarter of the unit circle about the origin
    np.testing.assert_allclose(end, [0.0, 1.0, math.pi], atol=1e-12)
    np.testing.assert_allclose(unicycle_step(pose, 2.0, 0.0, 0.5), [1.0, 1.0, math.pi / 2], atol=1e-12)
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi)


@settings(max_examples=400, deadline=None)
@given(x=coord, y=coord, th=angle, tx=coord, ty=coord, v_now=st.floats(0.0, LIM.v_max),
       w_now=st.floats(-LIM.omega_max, LIM.omega_max), use_cell=st.booleans(), use_clear=st.booleans(),
       seed=st.integers(0, 2 ** 32 - 1))
def test_controller_never_exceeds_its_limits(x, y, th, tx, ty, v_now, w_now, use_cell, use_clear, seed):
    rng = np.random.default_rng(seed)
    p = np.array([x, y])
    cell = _random_cell(rng, p) if use_cell else None
    if cell is not None and rng.random() < 0.3:  # robots outside their cell (lag) must stay within limits too
        cell = HalfPlanes(cell.normals, cell.offsets - 1.0, cell.origin)
    wall = rng.uniform(-6, 6)
    clearance = (lambda qx, qy: np.abs(qx - wall)) if use_clear else None
    v, w = track((x, y, th), v_now, w_now, (tx, ty), cell, LIM, DT, PARAMS, clearance)
    assert 0.0 <= v <= LIM.v_max
    assert abs(w) <= LIM.omega_max
    assert abs(v - v_now) <= LIM.a_max * DT + 1e-9
    assert abs(w - w_now) <= LIM.alpha_max * DT + 1e-9


def test_turns_in_place_for_a_target_behind():
    v, w = track((0.0, 0.0, 0.0), 0.0, 0.0, (-2.0, 0.3), None, LIM, DT)
    assert v == 0.0 and w == pytest.approx(LIM.alpha_max * DT)  # turning left, as fast as α allows from rest
    v, w = track((0.0, 0.0, 0.0), 0.0, 1.5, (-2.0, -0.3), None, LIM, DT)
    assert v == 0.0 and w < 1.5  # target on the right: ω decreases
    v, w = track((0.0, 0.0, 0.0), 0.5, 0.0, (-2.0, 0.3), None, LIM, DT)
    assert v == pytest.approx(0.4)  # it cannot stop at once: braking at a_max


def test_drives_straight_at_a_target_ahead():
    v, w = track((0.0, 0.0, 0.0), 1.0, 0.0, (3.0, 0.0), None, LIM, DT)
    assert v == pytest.approx(1.0) and w == pytest.approx(0.0)
    v, w = track((0.0, 0.0, 0.0), 0.0, 0.0, (3.0, 0.0), None, LIM, DT)
    assert v == pytest.approx(0.1)  # accelerating from rest at a_max


def _arc_points(pose, v, w, n=33):
    return np.array([unicycle_step(pose, v, w, f * DT)[:2] for f in np.linspace(0.0, 1.0, n)])


@settings(max_examples=400, deadline=None)
@given(th=angle, tx=coord, ty=coord, v_now=st.floats(0.0, LIM.v_max),
       w_frac=st.floats(-1.0, 1.0), seed=st.integers(0, 2 ** 32 - 1))
def test_one_tick_never_leaves_the_cell(th, tx, ty, v_now, w_frac, seed):
    """Started inside, able to stop inside (straight braking at a_max), and able to stop turning: the arc of the
    commanded tick stays in the cell."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, 2)
    cell = _random_cell(rng, np.zeros(2))
    m = PARAMS.stop_margin
    u = np.array([math.cos(th), math.sin(th)])
    stop = p + (v_now * DT + v_now ** 2 / (2 * LIM.a_max)) * u
    assume(cell.slack(p) >= m and cell.slack(stop) >= m)
    w_now = w_frac * LIM.alpha_max * DT  # ω = 0 reachable this tick
    pose = (p[0], p[1], th)
    v, w = track(pose, v_now, w_now, (tx, ty), cell, LIM, DT, PARAMS)
    assert np.all(cell.contains(_arc_points(pose, v, w), tol=1e-9))


def test_approach_at_full_speed_stops_inside_the_cell():
    cell = HalfPlanes(np.array([[1.0, 0.0]]), np.array([2.0]))  # a wall of a cell at x = 2
    pose, v, w = np.array([0.0, 0.0, 0.0]), 0.0, 0.0
    xs = []
    for _ in range(100):
        v, w = track(pose, v, w, (10.0, 0.0), cell, LIM, DT, PARAMS)
        pose = unicycle_step(pose, v, w, DT)
        xs.append(pose[0])
    assert max(xs) <= 2.0 - PARAMS.stop_margin + 1e-9
    assert xs[-1] > 2.0 - PARAMS.stop_margin - 0.05 and v < 0.05  # it gets close, and stops


def test_clearance_slows_the_robot_before_a_wall():
    wall = 1.0
    clearance = lambda qx, qy: np.maximum(0.0, wall - qx)  # noqa: E731
    pose, v, w = np.array([0.0, 0.0, 0.0]), 0.0, 0.0
    for _ in range(60):
        v, w = track(pose, v, w, (5.0, 0.0), None, LIM, DT, PARAMS, clearance)
        pose = unicycle_step(pose, v, w, DT)
        assert clearance(pose[0], pose[1]) >= LIM.radius - 1e-9
    # Already too close (a raster's error): it may still drive away.
    v, w = track((0.8, 0.0, math.pi), 0.5, 0.0, (-5.0, 0.0), None, LIM, DT, PARAMS, clearance)
    assert v == pytest.approx(0.6)


def test_follow_path_projection_lookahead_and_cell_clip():
    x = np.linspace(0.0, 5.0, 101)  # 5 cm samples
    path = _path(x, np.zeros_like(x))
    st0 = follow_path(path, 0, (1.02, 0.1, 0.0), None)
    assert isinstance(st0, FollowState)
    assert st0.progress_index == 20 and st0.target[0] == pytest.approx(1.6) and not st0.done
    # Progress never goes back, and the projection only looks a window ahead.
    assert follow_path(path, 30, (1.0, 0.0, 0.0), None).progress_index == 30
    assert follow_path(path, 0, (4.0, 0.0, 0.0), None).progress_index == 20
    # The cell cuts the path at x = 1.3: the target is the last sample inside.
    cell = HalfPlanes(np.array([[1.0, 0.0]]), np.array([1.3]))
    k, target, done = follow_path(path, 0, (1.0, 0.0, 0.0), cell)
    assert k == 20 and target[0] == pytest.approx(1.3)
    # The next sample is outside the cell: hold position (Algorithm 1).
    k, target, done = follow_path(path, 20, (1.34, 0.05, 0.0), HalfPlanes(np.array([[1.0, 0.0]]), np.array([1.31])))
    assert k == 27
    np.testing.assert_allclose(target, [1.34, 0.05])
    # Done at the end only.
    assert follow_path(path, 90, (4.98, 0.01, 0.0), None).done
    assert not follow_path(path, 90, (4.9, 0.0, 0.0), None).done


def _run(path: Path, pose0, steps: int = 400):
    pose, v, w, k = np.asarray(pose0, float), 0.0, 0.0, 0
    worst = 0.0
    for _ in range(steps):
        k, target, done = follow_path(path, k, pose, None)
        if done:
            break
        v, w = track(pose, v, w, target, None, LIM, DT, PARAMS)
        pose = unicycle_step(pose, v, w, DT)
        worst = max(worst, float(np.min(np.hypot(path.x - pose[0], path.y - pose[1]))))
    return pose, done, worst


def test_closed_loop_straight_path():
    x = np.linspace(0.0, 8.0, 161)
    path = _path(x, np.full_like(x, 1.0))
    pose, done, worst = _run(path, (0.0, 1.0, 0.0))
    assert done and worst < 0.1
    assert math.hypot(pose[0] - 8.0, pose[1] - 1.0) <= FOLLOW.goal_tolerance


@pytest.mark.parametrize("radius", [0.5, 1.0, 2.0])
def test_closed_loop_quarter_circle(radius):
    a = np.linspace(-math.pi / 2, 0.0, int(radius * math.pi / 2 / 0.02) + 1)
    lead = np.linspace(-1.0, 0.0, 51)[:-1]  # a straight run-in, so the robot starts on the path at rest
    x = np.concatenate([lead, radius * np.cos(a)]) - 0.0
    y = np.concatenate([np.full_like(lead, -radius), radius * np.sin(a)])
    path = _path(x, y)
    pose, done, worst = _run(path, (x[0], y[0], 0.0))
    assert done and worst < 0.1
    assert math.hypot(pose[0] - x[-1], pose[1] - y[-1]) <= FOLLOW.goal_tolerance


def test_closed_loop_with_cells_two_robots_head_on():
    """Two robots swap along one line; cells from true positions each tick: they stop instead of colliding."""
    x = np.linspace(-3.0, 3.0, 121)
    paths = [_path(x, np.zeros_like(x)), _path(x[::-1].copy(), np.zeros_like(x))]
    poses = [np.array([-3.0, 0.0, 0.0]), np.array([3.0, 0.0, math.pi])]
    vel = [(0.0, 0.0), (0.0, 0.0)]
    prog = [0, 0]
    min_gap = np.inf
    for _ in range(150):
        new = []
        for i in range(2):
            j = 1 - i
            cell = buffered_voronoi_cell(poses[i][:2], LIM.radius, poses[j][None, :2], [LIM.radius])
            prog[i], target, _ = follow_path(paths[i], prog[i], poses[i], cell)
            vel[i] = track(poses[i], *vel[i], target, cell, LIM, DT, PARAMS)
            new.append(unicycle_step(poses[i], *vel[i], DT))
        poses = new
        min_gap = min(min_gap, float(np.hypot(*(poses[0][:2] - poses[1][:2]))))
    assert min_gap >= 2 * LIM.radius
    assert min_gap < 2 * LIM.radius + 0.2  # they do come close: the cells, not timidity, keep them apart


def test_braking_into_a_turn_towards_a_wall_never_touches_it():
    """A robot driving along a wall whose target keeps pulling it towards the wall (turning out of a door into
    a room, room-32-32-4: a robot grazed the wall as the turn it wanted changed while it braked). From every
    start whose braking run (keeping its curvature) is clear, the clearance never drops below the radius."""
    lim = UnicycleLimits(1.0, 2.0, 1.0, 4.0, 0.3)

    def wall(x, y):  # the half-plane y >= -1 is free
        return np.asarray(y, float) + 1.0

    rng = np.random.default_rng(0)
    worst, runs = math.inf, 0
    for _ in range(400):
        pose = np.array([0.0, rng.uniform(-0.5, 0.5), rng.uniform(-1.2, 0.3)])
        v, w = rng.uniform(0.5, 1.0), rng.uniform(-2.0, 0.5)
        reach = rng.uniform(0.5, 3.0)
        run = [pose[:2] + arc_displacement(pose[2], 1.0, w / v, f * v * v / 2) for f in np.linspace(0, 1, 20)]
        if min(wall(*q) for q in run) < lim.radius:
            continue  # it cannot stop short of the wall whatever it does
        runs += 1
        for _ in range(40):
            target = pose[:2] + reach * np.array([math.cos(pose[2] - 1.0), math.sin(pose[2] - 1.0)])
            v, w = track(pose, v, w, target, None, lim, 0.1, ControllerParams(), wall)
            pose = unicycle_step(pose, v, w, 0.1)
            worst = min(worst, wall(*pose[:2]))
    assert runs > 100 and worst >= lim.radius - 1e-9


_SCALARS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1.0, -1.0]))


@settings(max_examples=400, deadline=None)
@given(_SCALARS, _SCALARS, _SCALARS)
def test_clamp_gives_np_clips_bits(x, lo, hi):
    """The controller's scalar clamp is np.clip to the bit (signed zeros, NaN, lo > hi), so swapping it in
    changed no run."""
    want, got = float(np.clip(x, lo, hi)), clamp(x, lo, hi)
    assert (math.isnan(want) and math.isnan(got)) or np.float64(want).tobytes() == np.float64(got).tobytes()


def _box_clearance(x0, y0, x1, y1):
    """The exact distance to the box [x0, x1] × [y0, y1] (elementwise, as the controller asks it)."""
    def clearance(x, y):
        x, y = np.asarray(x, float), np.asarray(y, float)
        dx = np.maximum(np.maximum(x0 - x, x - x1), 0.0)
        dy = np.maximum(np.maximum(y0 - y, y - y1), 0.0)
        return np.hypot(dx, dy)
    return clearance


def _closest_on_tick(clearance, pose, v, w, n=41):
    return float(np.min(clearance(*_arc_points(pose, v, w, n).T)))


def test_braking_past_a_corner_never_touches_it():
    """A robot cutting round a wall's corner (a door's jamb, room-32-32-4: a robot braking as hard as it could
    grazed one by < 1 mm; its three-point check let the corner slip between two points, and its four candidate
    turns were all outside its cell). Its target lies beyond the corner, so the straight line to it clips the
    corner. From every start whose braking run (keeping its curvature) is clear, every point of every tick's arc
    keeps the radius, to within the check's sampling error (spacing² / (8 · radius) < 1 mm)."""
    lim = UnicycleLimits(1.0, 2.0, 1.0, 4.0, 0.3)
    corner = _box_clearance(0.0, -3.0, 3.0, 0.0)  # a block below y = 0, right of x = 0: its corner at the origin
    rng = np.random.default_rng(1)
    worst, runs, braked = math.inf, 0, 0
    for _ in range(300):
        ang = rng.uniform(0.0, math.pi / 2)  # start above the block, heading down-left into the gap beside it
        pose = np.array([*(rng.uniform(0.45, 1.2) * np.array([math.cos(ang), math.sin(ang)])),
                         rng.uniform(-2.6, -1.6)])
        v, w = rng.uniform(0.4, 1.0), rng.uniform(-1.5, 1.5)
        if _worst(corner, pose[:2], pose[2], w, 0.1, v, lim, lim.radius, float(corner(*pose[:2]))) < lim.radius:
            continue  # it cannot stop short of the corner whatever it does
        runs += 1
        target = np.array([rng.uniform(-0.6, -0.3), rng.uniform(-2.5, -1.0)])  # in the gap, below the corner
        for _ in range(40):
            v_new, w_new = track(pose, v, w, target, None, lim, 0.1, ControllerParams(), corner)
            braked += v_new < v - 0.099
            worst = min(worst, _closest_on_tick(corner, pose, v_new, w_new))
            pose, v, w = unicycle_step(pose, v_new, w_new, 0.1), v_new, w_new
    assert runs > 100 and braked > 100  # many ran at the corner hard enough to brake as hard as they could
    assert worst >= lim.radius - 1e-3


def test_braking_past_a_corner_with_a_neighbour_pushing_towards_it_never_touches_it():
    """As above, with a parked neighbour across the gap whose cell plane pushes the robot towards the corner:
    the turns that would clear the corner may leave the cell, so the controller has to find one that does
    both (room-32-32-4: the robot found none among four candidates and grazed the door's jamb)."""
    lim = UnicycleLimits(1.0, 2.0, 1.0, 4.0, 0.3)
    corner = _box_clearance(0.0, -3.0, 3.0, 0.0)
    rng = np.random.default_rng(2)
    worst, runs, braked = math.inf, 0, 0
    for _ in range(300):
        ang = rng.uniform(0.0, math.pi / 2)
        pose = np.array([*(rng.uniform(0.45, 1.2) * np.array([math.cos(ang), math.sin(ang)])),
                         rng.uniform(-2.6, -1.6)])
        v, w = rng.uniform(0.4, 1.0), rng.uniform(-1.5, 1.5)
        other = np.array([rng.uniform(-1.6, -0.7), rng.uniform(-0.6, 0.9)])
        cell = buffered_voronoi_cell(pose[:2], lim.radius, other[None], [lim.radius])
        stop = pose[:2] + (v * 0.1 + v * v / 2) * np.array([math.cos(pose[2]), math.sin(pose[2])])
        if (_worst(corner, pose[:2], pose[2], w, 0.1, v, lim, lim.radius, float(corner(*pose[:2]))) < lim.radius
                or cell.slack(pose[:2]) < PARAMS.stop_margin or cell.slack(stop) < PARAMS.stop_margin):
            continue  # it cannot stop short of the corner, or inside its cell, whatever it does
        runs += 1
        target = np.array([rng.uniform(-0.6, -0.3), rng.uniform(-2.5, -1.0)])
        for _ in range(40):
            cell = buffered_voronoi_cell(pose[:2], lim.radius, other[None], [lim.radius])
            v_new, w_new = track(pose, v, w, target, cell, lim, 0.1, PARAMS, corner)
            braked += v_new < v - 0.099
            worst = min(worst, _closest_on_tick(corner, pose, v_new, w_new))
            pose, v, w = unicycle_step(pose, v_new, w_new, 0.1), v_new, w_new
    assert runs > 50 and braked > 50
    assert worst >= lim.radius - 1e-3
