"""The robot's progress along its chosen path and the point it drives to (the paper's Algorithm 1).

The tracker knows the path (every new one gets a new ``path_id``), how far along it the robot is (``progress``,
a sample index that never goes back on one path), and picks the look-ahead target: a point ``lookahead`` metres
ahead on the path, never past a stop point, no further than the path stays inside the Buffered Voronoi Cell, and
no further than the straight line from the robot to it keeps clear of the walls (a target beyond a corner would
have the robot cut it, and the controller stop it at the wall).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from voronav.agent.bvc import HalfPlanes, furthest_inside_along_path
from voronav.agent.planner import Path


class Limit(StrEnum):
    """What holds the look-ahead target where it is."""

    LOOKAHEAD = "lookahead"  # nothing: the target is the look-ahead distance along the path
    STOP = "stop"  # a stop point (no grant yet, the mouth queue, waiting for a corridor)
    CELL = "cell"  # the Buffered Voronoi Cell: the path leaves it before the look-ahead point
    SIGHT = "sight"  # a wall: the straight line to a further point would pass closer to it than the radius


@dataclass(frozen=True)
class TrackerParams:
    lookahead: float = 0.6  # m along the path from the robot's projection to the target point
    progress_window: int = 80  # path samples ahead of the progress searched for the robot's projection
    # a turn in place has samples at one spot: look up to this many samples on for the turn's end, so the
    # heading error shows the turn
    turn_samples: int = 40
    sight_spacing: float = 0.03  # m: the largest gap between the points a line of sight is checked at


class PathTracker:
    """The chosen path, the robot's progress along it and its look-ahead target."""

    def __init__(self, params: TrackerParams | None = None, clearance: Callable | None = None,
                 radius: float = 0.0) -> None:
        self.params = params or TrackerParams()
        # the controller's clearance (agent.control.Clearance) and the robot's radius, for the line of sight;
        # no clearance: no walls known, every target in sight
        self.clearance = clearance
        self.radius = radius
        self.path: Path | None = None
        self.path_id = 0
        self.progress = 0
        self.at: tuple[float, float] | None = None  # where the robot was when its progress was last updated
        self._limit: tuple | None = None  # the last limit() asked: (path, cell, stop_index, progress, at, answer)

    def set_path(self, path: Path) -> None:
        """A new chosen path (a new ``path_id``), followed from its first sample."""
        self.path = path
        self.path_id += 1
        self.progress = 0

    def update_progress(self, xy: np.ndarray) -> float:
        """Move the progress to the sample nearest ``xy`` within the search window; that sample's distance."""
        path = self.path
        lo = self.progress
        hi = min(path.x.size, lo + self.params.progress_window)
        d = np.hypot(path.x[lo:hi] - xy[0], path.y[lo:hi] - xy[1])
        k = int(np.argmin(d))
        self.progress = lo + k
        self.at = (float(xy[0]), float(xy[1]))
        return float(d[k])

    @property
    def arc_length(self) -> float:
        """Metres along the path at the progress."""
        return float(self.path.s[self.progress])

    def index_at_arc_length(self, s: float) -> int:
        """The last sample at or before arc length ``s``, never behind the progress."""
        return int(max(self.progress, np.searchsorted(self.path.s, s, side="right") - 1))

    def target(self, goal: tuple[float, float], cell: HalfPlanes | None, stop_index: int | None) -> np.ndarray:
        """Algorithm 1: the point ``lookahead`` ahead on the path, no further than the path stays in the cell
        and never past ``stop_index``; the goal itself once that is the path's last sample."""
        last, _ = self.limit(cell, stop_index)
        path = self.path
        if last >= path.x.size - 1:
            return np.array(goal)
        return np.array([path.x[last], path.y[last]])

    def limit(self, cell: HalfPlanes | None, stop_index: int | None) -> tuple[int, Limit]:
        """The path sample the target is at, and what put it there: the look-ahead distance, the stop point,
        the cell or the line of sight from the robot (whichever is nearest; the look-ahead when none holds it
        back). The last answer is kept: a tick asks it for its target and again for what holds the robot back,
        with the same (immutable) path and cell."""
        path = self.path
        memo = self._limit
        if memo is not None and memo[0] is path and memo[1] is cell and memo[2] == stop_index and \
                memo[3] == self.progress and memo[4] == self.at:
            return memo[5]
        s_here = path.s[self.progress]
        last = int(np.searchsorted(path.s, s_here + self.params.lookahead, side="right") - 1)
        last = max(self.progress, min(last, path.x.size - 1))
        while last + 1 < path.x.size and path.s[last] - s_here < 1e-6 and \
                last - self.progress < self.params.turn_samples:
            last += 1
        why = Limit.LOOKAHEAD
        if stop_index is not None and max(stop_index, self.progress) < last:
            last, why = max(stop_index, self.progress), Limit.STOP
        if cell is not None:
            inside = furthest_inside_along_path(cell, path.x, path.y, self.progress, last)
            if inside < last:
                last, why = inside, Limit.CELL
        if self.at is not None:
            sight = self.in_sight(self.at, self.progress, last)
            if sight < last:
                last, why = sight, Limit.SIGHT
        self._limit = (path, cell, stop_index, self.progress, self.at, (last, why))
        return last, why

    def in_sight(self, xy: tuple[float, float], first: int, last: int) -> int:
        """The furthest path sample in ``first..last`` that the robot at ``xy`` sees: the straight line to it
        keeps the clearance the controller wants (the radius, or the clearance at ``xy`` when that is less).
        ``first`` counts as seen (the robot's own projection); samples between are assumed seen when a later one
        is (a bisection: a line of sight to a corner's far side is lost once, not in and out).

        The clearance is 1-Lipschitz, so a sample within ``clearance(xy) - need`` of the robot is seen with one
        lookup (most ticks, away from walls); otherwise its line is checked at points ``sight_spacing`` apart
        (between two, a corner comes closer by at most spacing² / (8 · radius): 0.4 mm at 0.3 m)."""
        clearance = self.clearance
        if clearance is None or last <= first:
            return last
        here = float(clearance(xy[0], xy[1]))
        need = min(self.radius, here)
        if self._sees(xy, last, here, need):
            return last
        lo, hi = first, last
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if self._sees(xy, mid, here, need):
                lo = mid
            else:
                hi = mid
        return lo

    def _sees(self, xy: tuple[float, float], k: int, here: float, need: float) -> bool:
        tx, ty = float(self.path.x[k]), float(self.path.y[k])
        dx, dy = tx - xy[0], ty - xy[1]
        d = math.hypot(dx, dy)
        if here - d >= need:
            return True
        n = max(1, math.ceil(d / self.params.sight_spacing))
        f = np.arange(1, n + 1) / n
        return bool(np.min(self.clearance(xy[0] + f * dx, xy[1] + f * dy)) >= need)
