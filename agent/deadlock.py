"""Deadlock resolution, which the paper does not treat: yield, temporary obstacles, the right-hand step.

A robot that has not advanced along its path for ``stuck_time`` (while not holding for a corridor) yields: the
neighbours blocking it that have priority (a lower id) or will not move again become temporary obstacles for
``yield_time`` and it replans around them, as the paper does for reserved corridors. When that leaves no path it
falls back on the right-hand rule of the BVC method (Zhou et al. 2017): it steps to the right of the line
towards its nearest neighbour for up to ``detour_time``.

A standoff (two robots each held back by the other, both standing still for ``standoff_time``: their beacons name
each other) is resolved by one of them backing off along its own trail just far enough to be clear of the other's
path ahead (its beacon's ``aim``), then holding there for ``backoff_hold``; when no point of the trail within
``backoff_max`` is clear of that path, it steps aside instead (:meth:`DeadlockResolver.step_aside`: to the nearest
free spot clear of it, found as a robot making way at its goal finds one, ``agent/makeway.py``), and when there is
none either (head-on in an aisle) it does not move at all. A standoff is also a longer wait-for cycle, up to
``CYCLE_LENGTH`` robots: the robot the last one waits on names the first, and the cycle is resolved the same way
(the first robot clears the path of the one that waits on it).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from shapely.geometry import Point

from voronav.agent.bvc import HalfPlanes
from voronav.agent.makeway import distance_to_polyline
from voronav.agent.neighbours import Neighbours
from voronav.agent.tracker import PathTracker

# robots in the longest wait-for cycle treated as a standoff (2: the pair only). Not a parameter: the cycles are
# looked for among the neighbours heard, and any length that fits in the sensing radius is worth resolving
CYCLE_LENGTH = 6


@dataclass(frozen=True)
class DeadlockParams:
    stuck_time: float = 2.0  # s without advancing before the robot yields
    stuck_progress: float = 0.05  # m of path progress (or of motion, across a new path) that counts as advancing
    yield_gap: float = 0.6  # neighbours closer than this (gap between disks, m) count as blocking
    yield_time: float = 6.0  # s the neighbours yielded to stay temporary obstacles
    yield_margin: float = 0.15  # a yielded-to neighbour's obstacle: both radii plus this (m) ...
    obstacle_clear: float = 0.1  # ... but ending this far short of the robot itself (m) ...
    obstacle_min: float = 0.05  # ... and never smaller than this (m)
    obstacle_resolution: int = 8  # segments per quarter circle of those disks
    detour_distance: float = 0.8  # m of the right-hand step
    detour_time: float = 3.0  # s the step is driven at most
    detour_reached: float = 0.1  # m: this close to the step's end, it is done
    detour_tilt: float = 0.6  # each side step leans away from the neighbour by this (a unit-length share)
    detour_clearance: float = 0.1  # the step's end must be this clear of walls, over the radius (m)
    # A robot the controller will not move (wedged against a wall: every step towards its target would get
    # closer to it) for ``frozen_time`` backs off ``escape_distance`` along the clearance's gradient, then replans
    frozen_time: float = 1.0
    escape_distance: float = 0.3
    # a standoff (each held back by the other, both still this long) is resolved by one backing off along its
    # trail (positions ``trail_step`` apart, ``trail_length`` of them) to the first point this far clear of the
    # other's path ahead, over both radii; not when that takes more than ``backoff_max`` m
    standoff: bool = True
    standoff_time: float = 2.0
    standoff_escalate: float = 2.5  # the robot with priority backs off after this many standoff_time
    backoff_margin: float = 0.1
    backoff_max: float = 2.0
    backoff_min: float = 0.1  # m: a back-off shorter than this is no back-off
    backoff_hold: float = 3.0  # s it stands at the end of the back-off before going on
    backoff_time: float = 12.0  # s the back-off is driven at most
    trail_step: float = 0.1
    trail_length: int = 40


class DeadlockResolver:
    """Notices a robot that no longer advances and gets it moving again (see the module docstring)."""

    def __init__(self, robot: int, radius: float, params: DeadlockParams | None = None, *,
                 clearance: Callable[[float, float], float] | None = None,
                 allowed: Callable[[np.ndarray], bool] = lambda xy: True,
                 allowed_from: Callable[[np.ndarray, np.ndarray], bool] = lambda start, xy: True) -> None:
        self.robot = robot
        self.radius = radius
        self.params = params or DeadlockParams()
        self.clearance = clearance  # raster clearance lookup (m), for where a step may end
        self.allowed = allowed  # False where a step must not end (a corridor the robot holds no lease of)
        self.allowed_from = allowed_from  # the same for a back-off from where it stands (gate.allowed_from)
        # (time, path arc length, path id, x, y) when the robot last advanced along its path; a new path restarts
        # the measure only once the robot has moved (congestion replanning picks a new path twice a second, and
        # a robot that replans on the spot is as stuck as one that does not)
        self._mark: tuple[float, float, int, float, float] = (0.0, -math.inf, 0, math.nan, math.nan)
        self._frozen_since: float | None = None  # when the controller last started refusing to move it
        self.escaping = False  # backing off a wall; the caller replans once the step is done
        self.escapes = 0
        self._detour: tuple[np.ndarray, float] | None = None  # (target, until)
        self._yield: tuple[tuple, float] | None = None  # (obstacle disks, until)
        self.detours = 0
        self.yields = 0
        self._trail: deque[tuple[float, float]] = deque(maxlen=self.params.trail_length)  # where it has been
        self._backoff: tuple[list[np.ndarray], float, float | None] | None = None  # (route, until, hold until)
        self.backoffs = 0
        self.steps_aside = 0  # back-offs to a spot off the trail (step_aside)

    # ------------------------------------------------------------------ temporary obstacles
    def obstacles(self) -> tuple:
        """The disks of the neighbours yielded to, while the yield lasts."""
        return self._yield[0] if self._yield is not None else ()

    def yield_over(self, t: float) -> bool:
        """True (once) when the yield has lasted ``yield_time``: the goal field must forget its obstacles."""
        if self._yield is not None and t >= self._yield[1]:
            self._yield = None
            return True
        return False

    def forget_yield(self) -> None:
        """The robot stands inside a yielded-to disk: plan without them."""
        self._yield = None

    # ------------------------------------------------------------------ the tick
    def resolve(self, t: float, pose: np.ndarray, cell: HalfPlanes | None, nb: Neighbours, holding: bool,
                tracker: PathTracker, target: np.ndarray, replan: Callable[[], bool],
                retarget: Callable[[], np.ndarray]) -> np.ndarray:
        """The point to drive to: ``target``, or a detour when the robot is stuck. ``holding``: it is held on
        purpose (a stop point, waiting for a corridor), which is not being stuck. ``replan()`` recomputes the goal
        field around :meth:`obstacles` (False when there is no path); ``retarget()`` is the target on the new
        path."""
        p = self.params
        here = (float(pose[0]), float(pose[1]))
        s_now = tracker.arc_length
        if self._backoff is not None:
            goal = self._backoff_target(t, pose)
            if goal is not None:
                return goal
            self._mark = (t, s_now, tracker.path_id, *here)
        elif not self._trail or math.hypot(here[0] - self._trail[-1][0],
                                           here[1] - self._trail[-1][1]) >= p.trail_step:
            self._trail.append(here)
        mark_t, mark_s, mark_path, mx, my = self._mark
        if mark_path != tracker.path_id:
            if math.isnan(mx) or math.hypot(here[0] - mx, here[1] - my) >= p.stuck_progress:
                mark_s = -math.inf  # a new path, and the robot moved: progress on it is measured afresh
            else:
                mark_s = s_now  # replanned where it stood: still stuck since mark_t
                self._mark = (mark_t, s_now, tracker.path_id, mx, my)
        if s_now > mark_s + p.stuck_progress or holding:
            self._mark = (t, s_now, tracker.path_id, *here)
        if self._detour is not None:
            goal, until = self._detour
            if t < until and math.hypot(goal[0] - pose[0], goal[1] - pose[1]) > p.detour_reached:
                return goal
            self._detour = None
            self._mark = (t, s_now, tracker.path_id, *here)
        if cell is None or not len(nb) or t - self._mark[0] < p.stuck_time:
            return target
        self._mark = (t, s_now, tracker.path_id, *here)
        gap = np.hypot(nb.p[:, 0] - pose[0], nb.p[:, 1] - pose[1]) - nb.r - self.radius
        yield_to = (gap < p.yield_gap) & ((nb.ids < self.robot) | nb.parked())
        if yield_to.any() and self._yield is None:
            d = gap[yield_to] + nb.r[yield_to] + self.radius
            disks = tuple(Point(float(x), float(y)).buffer(
                float(max(p.obstacle_min, min(r + self.radius + p.yield_margin, dd - p.obstacle_clear))),
                p.obstacle_resolution) for (x, y), r, dd in zip(nb.p[yield_to], nb.r[yield_to], d))
            self._yield = (disks, t + p.yield_time)
            self.yields += 1
            if replan():
                return retarget()
            self._yield = None
        return self._right_hand_step(t, pose, nb)

    @property
    def detouring(self) -> bool:
        return self._detour is not None

    @property
    def backing_off(self) -> bool:
        return self._backoff is not None

    # ------------------------------------------------------------------ standoffs
    def back_off(self, t: float, pose: np.ndarray, other: np.ndarray, other_radius: float,
                 behind: np.ndarray | None = None, behind_r: np.ndarray | None = None,
                 within: HalfPlanes | None = None) -> bool:
        """Start backing off along the trail to its first point clear of ``other`` (the other robot's position
        and path ahead, a polyline) by both radii and ``backoff_margin``; False (nothing done) when no point
        within ``backoff_max`` m of trail is, the way there enters a corridor the robot holds no lease of and
        does not stand in, or it passes within both radii and the margin of another robot (``behind``, (k, 2)
        positions with radii ``behind_r``: a follower on its trail, that backing off would only push into), or,
        given ``within`` (a convex region: the cell the controller keeps the robot in), leaves it."""
        p = self.params
        need = self.radius + other_radius + p.backoff_margin
        if behind is None or len(behind) == 0:
            behind, behind_r = np.zeros((0, 2)), np.zeros(0)
        else:
            behind, behind_r = np.asarray(behind, float).reshape(-1, 2), np.asarray(behind_r, float)
        clear_of = behind_r + self.radius + p.backoff_margin
        route: list[np.ndarray] = []
        prev = np.asarray(pose[:2], float)
        travelled = 0.0
        for k in range(len(self._trail) - 1, -1, -1):
            q = np.asarray(self._trail[k], float)
            travelled += float(np.hypot(*(q - prev)))
            prev = q
            if travelled > p.backoff_max or not self.allowed_from(pose[:2], q):
                return False
            if len(behind) and bool(np.any(np.hypot(behind[:, 0] - q[0], behind[:, 1] - q[1]) < clear_of)):
                return False
            if within is not None and not bool(within.contains(q.reshape(1, 2))[0]):
                return False
            route.append(q)
            if travelled >= p.backoff_min and float(distance_to_polyline(q[:1], q[1:], other)[0]) >= need:
                for _ in range(len(self._trail) - k):
                    self._trail.pop()
                self._backoff = (route, t + p.backoff_time, None)
                self._detour = None
                self.backoffs += 1
                return True
        return False

    def step_aside(self, t: float, route: np.ndarray) -> bool:
        """Drive ``route`` ((m, 2) points, ending at a spot clear of the other's path) as a back-off, when the
        trail has no such point (:meth:`back_off` gave False)."""
        if len(route) < 2:
            return False
        self._backoff = ([np.asarray(q, float) for q in route[1:]], t + self.params.backoff_time, None)
        self._detour = None
        self.backoffs += 1
        self.steps_aside += 1
        return True

    def _backoff_target(self, t: float, pose: np.ndarray) -> np.ndarray | None:
        """The trail point backed off to, the robot's own position while it holds at the end, None once done."""
        p = self.params
        route, until, hold = self._backoff
        if t < until and (hold is None or t < hold):
            while len(route) > 1 and math.hypot(route[0][0] - pose[0], route[0][1] - pose[1]) < 2 * p.detour_reached:
                route.pop(0)
            if hold is None and math.hypot(route[0][0] - pose[0], route[0][1] - pose[1]) > p.detour_reached:
                return route[0]
            if hold is None:
                self._backoff = (route, until, t + p.backoff_hold)
            return route[0]
        self._backoff = None
        return None

    def frozen(self, t: float, pose: np.ndarray, moving: bool, free: bool) -> bool:
        """Call after the controller: ``moving`` (it gave a speed), ``free`` (nothing holds the robot
        back and its target is not where it stands). True when it has been refused motion for ``frozen_time``:
        then it backs off the wall along the clearance's gradient (:attr:`escaping`, a detour)."""
        if moving or not free or self._detour is not None or self._backoff is not None or self.clearance is None:
            self._frozen_since = None
            return False
        if self._frozen_since is None:
            self._frozen_since = t
        if t - self._frozen_since < self.params.frozen_time:
            return False
        self._frozen_since = None
        h = 0.05
        x, y = float(pose[0]), float(pose[1])
        grad = np.array([self.clearance(x + h, y) - self.clearance(x - h, y),
                         self.clearance(x, y + h) - self.clearance(x, y - h)])
        norm = float(np.hypot(*grad))
        if norm < 1e-9:
            return False
        self._detour = (pose[:2] + self.params.escape_distance * grad / norm, t + self.params.detour_time)
        self.escaping = True
        self.escapes += 1
        return True

    def escape_target(self, t: float, pose: np.ndarray) -> np.ndarray | None:
        """While backing off a wall (after :meth:`frozen`), the point backed off to; None otherwise (a robot
        making way at its goal drives its own route and uses only this part of the resolver)."""
        if self._detour is None:
            return None
        goal, until = self._detour
        if t < until and math.hypot(goal[0] - pose[0], goal[1] - pose[1]) > self.params.detour_reached:
            return goal
        self._detour = None
        self.escaping = False
        return None

    def _right_hand_step(self, t: float, pose: np.ndarray, nb: Neighbours) -> np.ndarray:
        """To the right of the line towards the nearest neighbour; where a wall stands there, back away from the
        neighbour instead, and only then to the left (each tilted away from the neighbour: sliding exactly along
        the cell's boundary leaves no room to move)."""
        p = self.params
        j = int(np.argmin(np.hypot(nb.p[:, 0] - pose[0], nb.p[:, 1] - pose[1])))
        a = nb.p[j] - pose[:2]
        a /= max(float(np.hypot(*a)), 1e-9)
        right, left = np.array([a[1], -a[0]]) - p.detour_tilt * a, np.array([-a[1], a[0]]) - p.detour_tilt * a
        options = (right / np.linalg.norm(right), -a, left / np.linalg.norm(left))
        goal = pose[:2]
        for direction in options:
            cand = pose[:2] + p.detour_distance * direction
            if self.allowed(cand) and (self.clearance is None or
                                       float(self.clearance(cand[0], cand[1])) >= self.radius + p.detour_clearance):
                goal = cand
                break
        self._detour = (goal, t + p.detour_time)
        self.detours += 1
        return goal

