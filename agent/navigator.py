"""The robot's goal field and the paths it chooses on it: planning, temporary obstacles, Case 3's choice between
a detour and waiting, robots parked at their goals, and congestion replanning (the paper's Algorithm 2).

The goal field is the cost-to-go of every lattice state (one backward Dijkstra from the goal). Temporary
obstacles (corridors reserved the other way, neighbours yielded to, robots parked at their goals) give a field
repaired around those regions (``Planner.repair``); the unblocked ``base_field`` stays, for the stall detector and for a
robot that finds itself inside an obstacle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import Point

from voronav.agent.congestion import CongestionParams, choose, congestion_terms, positions_at, sample_times
from voronav.agent.lattice import Lattice
from voronav.agent.neighbours import Neighbours
from voronav.agent.planner import SHARED_FIELDS, CostToGo, Planner
from voronav.agent.tracker import PathTracker
from voronav.world.errors import PlanningError


@dataclass(frozen=True)
class NavigatorParams:
    wait_factor: float = 0.5  # Case 3: a detour is taken when it costs at most this x the wait (see recompute)
    candidate_steps: int = 14  # lattice steps of each candidate path scored by the congestion metric
    parked_margin: float = 0.15  # clearance kept from robots parked at their goals (m)
    parked_stride: int = 4  # every this many path samples are checked for a parked robot nearby
    parked_near: float = 0.2  # a parked robot this much beyond its obstacle's reach of the path counts (m)
    parked_moved: float = 0.1  # a parked robot heard this far from where it was noted has moved (m)
    obstacle_clear: float = 0.1  # a parked robot's obstacle ends this far short of the robot itself (m) ...
    obstacle_min: float = 0.05  # ... and is never smaller than this (m)
    obstacle_resolution: int = 12  # segments per quarter circle of its disk


class Navigator:
    """The goal field, its temporary obstacles and the choice of path (see the module docstring)."""

    def __init__(self, robot: int, lattice: Lattice, goal: tuple[float, float], radius: float,
                 goal_tolerance: float, params: NavigatorParams | None = None,
                 congestion: CongestionParams | None = None) -> None:
        self.robot = robot
        self.lattice = lattice
        self.goal = goal
        self.radius = radius
        self.goal_tolerance = goal_tolerance
        self.params = params or NavigatorParams()
        self.congestion = congestion or CongestionParams()
        self.planner = Planner(lattice, cache=SHARED_FIELDS)
        self.base_field: CostToGo = self.planner.cost_to_go(goal, tolerance=self.goal_tolerance)
        self.field: CostToGo = self.base_field
        self.waiting = False  # every route blocked: waiting clear of the entry for a corridor to free up
        self.replans = 0
        self.last_costs: np.ndarray | None = None  # the congestion terms of the last replanning (telemetry)
        # robots at their goals near my path: static obstacles while they stay there (a robot making way leaves)
        self._parked: dict[int, tuple[float, float, object]] = {}  # id -> (x, y, its disk)
        self._candidate_memo: tuple | None = None  # (field, state, targets, runs) of the last _candidates

    def _state(self, pose: np.ndarray) -> int:
        return self.lattice.nearest_state(float(pose[0]), float(pose[1]), float(pose[2]))

    # ------------------------------------------------------------------ planning
    def plan_from(self, pose: np.ndarray, tracker: PathTracker) -> bool:
        """A new path from ``pose`` on the current field. True when the robot stood inside a temporary obstacle
        (a neighbour it yielded to moved, it was pushed into a blocked corridor's mouth) and the path is on the
        field without them: the caller drops the yield."""
        s = self._state(pose)
        dropped = False
        if not self.field.reachable(s):
            dropped = True
            self.field = self.base_field
            if not self.field.reachable(s):
                raise PlanningError(f"agent {self.robot}: goal unreachable from ({pose[0]:.2f}, {pose[1]:.2f})")
        tracker.set_path(self.planner.extract_path(s, self.field))
        return dropped

    def recompute(self, pose: np.ndarray, t: float, blocked: tuple, tracker: PathTracker, *,
                  wait: float | None = None, corridor_blocked: bool = False, then: tuple = ()) -> bool:
        """The goal field around the temporary obstacles ``blocked`` (what lasts) and ``then`` (what changes from
        one replan to the next; see :meth:`Planner.cost_to_go`); False (field unchanged) when the robot waits
        instead.

        Case 3 with a choice the paper leaves open: a robot denied a corridor (``wait``: s until the last denial
        lapses, None when there is none) takes the route around it only if that route costs no more than waiting
        for the corridor to free up (``wait_factor`` x the wait) plus the current route; otherwise, and when
        every route is blocked, it waits clear of the entry (``corridor_blocked``: a corridor blocks it now)."""
        field_ = self.planner.cost_to_go(self.goal, blocked=blocked, tolerance=self.goal_tolerance, then=then)
        s = self._state(pose)
        alt = float(field_.cost[s])
        here = float(self.field.cost[s]) if self.field.reachable(s) else math.inf
        worth = wait is None or alt <= here + self.params.wait_factor * wait
        if np.isfinite(alt) and worth:
            self.field = field_
            self.waiting = False
            tracker.set_path(self.planner.extract_path(s, field_))
            self.replans += 1
            return True
        self.waiting = corridor_blocked
        return False

    def remaining(self, x: float, y: float, theta: float) -> float | None:
        """Cost-to-go (s) from a pose on the unblocked goal field: what a stall detector watches; None off the
        lattice or where the goal is unreachable (no information)."""
        try:
            s = self.lattice.nearest_state(x, y, theta)
        except PlanningError:
            return None
        c = float(self.base_field.cost[s])
        return c if math.isfinite(c) else None

    # ------------------------------------------------------------------ robots parked at their goals
    def parked_obstacles(self) -> tuple:
        """The parked robots' disks, by robot id."""
        return tuple(self._parked[k][2] for k in sorted(self._parked))

    def note_parked(self, pose: np.ndarray, nb: Neighbours, tracker: PathTracker) -> bool:
        """Robots parked at their goals stay there unless they make way: once one stands near my remaining
        path, it becomes a static obstacle of my planner (a disk of both radii plus ``parked_margin``), so my
        path goes round it at a distance the cells allow instead of squeezing past; one heard driving again, or
        elsewhere, is one no more. True when the set changed."""
        p = self.params
        parked = nb.parked()
        grew = False
        for j in range(len(nb) if self._parked else 0):
            rid = int(nb.ids[j])
            if rid in self._parked:
                px, py, _ = self._parked[rid]
                if not parked[j] or math.hypot(float(nb.p[j, 0]) - px, float(nb.p[j, 1]) - py) > p.parked_moved:
                    del self._parked[rid]
                    grew = True
        path = tracker.path
        xs, ys = path.x[tracker.progress::p.parked_stride], path.y[tracker.progress::p.parked_stride]
        for j in np.flatnonzero(parked):
            rid = int(nb.ids[j])
            if rid in self._parked:
                continue
            reach = float(nb.r[j]) + self.radius + p.parked_margin
            px, py = float(nb.p[j, 0]), float(nb.p[j, 1])
            if xs.size == 0 or float(np.min(np.hypot(xs - px, ys - py))) > reach + p.parked_near:
                continue
            mine = math.hypot(pose[0] - px, pose[1] - py)
            disk = Point(px, py).buffer(max(p.obstacle_min, min(reach, mine - p.obstacle_clear)), p.obstacle_resolution)
            self._parked[rid] = px, py, disk
            grew = True
        return grew

    # ------------------------------------------------------------------ congestion replanning (Algorithm 2)
    def _candidates(self, s0: int) -> tuple[np.ndarray, list[tuple[float, np.ndarray, np.ndarray, np.ndarray]]]:
        """The successors of state ``s0`` with a way to the goal on the current field and, for each, its cost to
        the goal and the first ``candidate_steps`` states' path through it: (x, y) and its positions at the
        congestion metric's sample times. Kept for the next replan: a robot standing still (waiting, queued) asks
        for the same state on the same field again."""
        memo = self._candidate_memo
        if memo is not None and memo[0] is self.field and memo[1] == s0:
            return memo[2], memo[3]
        targets, costs = self.planner.successor_costs(s0, self.field)
        ok = np.isfinite(costs)
        targets, costs = targets[ok], costs[ok]
        taus = sample_times(self.congestion)
        seqs = [[int(s0)] + seq for seq in self.planner.state_sequences(targets, self.field,
                                                                         self.params.candidate_steps)]
        runs = [(float(total), cx, cy, positions_at(taus, ct, cx, cy))
                for total, (cx, cy, ct) in zip(costs, self.planner.timed_xy_of_many(seqs))]
        self._candidate_memo = (self.field, s0, targets, runs)
        return targets, runs

    def congestion_replan(self, pose: np.ndarray, nb: Neighbours, tracker: PathTracker,
                          closed: tuple = ()) -> None:
        """Score the current path and the path through each lattice successor with the congestion metric and
        follow the argmin (with hysteresis). A candidate that enters a ``closed`` region (the stretch of a
        corridor behind the robot) is no candidate."""
        s0 = self._state(pose)
        targets, runs = self._candidates(s0)
        taus = sample_times(self.congestion)
        path = tracker.path
        t_now = float(path.t[tracker.progress])
        cand_xy = [positions_at(taus, path.t, path.x, path.y, t_now)]
        totals = [float(path.duration - t_now + self.field.cost[path.states[-1]])]
        for total, cx, cy, at in runs:
            if closed and any(shapely.contains_xy(poly, cx, cy).any() for poly in closed):
                total = math.inf
            cand_xy.append(at)
            totals.append(total)
        terms = congestion_terms(np.stack(cand_xy), np.asarray(totals), self.radius, nb, self.congestion)
        self.last_costs = terms
        pick = choose(terms[:, 0], 0, self.congestion.hysteresis)
        if pick != 0:
            tracker.set_path(self.planner.path_through(s0, int(targets[pick - 1]), self.field))
            self.replans += 1
