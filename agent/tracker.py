"""The robot's progress along its chosen path and the point it drives to (the paper's Algorithm 1).

The tracker knows the path (every new one gets a new ``path_id``), how far along it the robot is (``progress``,
a sample index that never goes back on one path), and picks the look-ahead target: a point ``lookahead`` metres
ahead on the path, never past a stop point and no further than the path stays inside the Buffered Voronoi Cell.
"""

from __future__ import annotations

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


@dataclass(frozen=True)
class TrackerParams:
    lookahead: float = 0.6  # m along the path from the robot's projection to the target point
    progress_window: int = 80  # path samples ahead of the progress searched for the robot's projection
    # a turn in place has samples at one spot: look up to this many samples on for the turn's end, so the
    # heading error shows the turn
    turn_samples: int = 40


class PathTracker:
    """The chosen path, the robot's progress along it and its look-ahead target."""

    def __init__(self, params: TrackerParams | None = None) -> None:
        self.params = params or TrackerParams()
        self.path: Path | None = None
        self.path_id = 0
        self.progress = 0
        self._limit: tuple | None = None  # the last limit() asked: (path, cell, stop_index, progress, answer)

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
        """The path sample the target is at, and what put it there: the look-ahead distance, the stop point
        or the cell (whichever is nearest; the look-ahead when none holds it back). The last answer is kept: a
        tick asks it for its target and again for what holds the robot back, with the same (immutable) path and
        cell."""
        path = self.path
        memo = self._limit
        if memo is not None and memo[0] is path and memo[1] is cell and memo[2] == stop_index and \
                memo[3] == self.progress:
            return memo[4]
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
        self._limit = (path, cell, stop_index, self.progress, (last, why))
        return last, why
