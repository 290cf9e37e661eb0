"""Making way, which the paper does not treat: a robot parked at its goal that stands in another's way leaves its
goal until the other has passed, then comes back.

The paper's robots stop for good at their goals. On maps with dead-end pockets and one-wide aisles a robot parked
at its goal can be the only way to another's goal, and waiting never ends. The protocol has two sides:

- **Asking.** A robot whose Buffered Voronoi Cell ends before its path goes on names the neighbours in the way in
  its beacon (``Beacon.waits_on``) and, while it does and for ``aim_linger`` s after, its path ahead
  (``Beacon.aim``: points ``aim_step`` apart over ``aim_length``); see :func:`aim_points`.
- **Making way.** A parked robot asked by the same robot for ``patience`` s looks for the nearest spot, by the
  way there, that keeps clear of every asker's announced path (both radii plus ``margin``) and of every neighbour,
  within ``window`` m, on a ``grid``-metre grid of the free space (walls at the robot's radius plus
  ``wall_margin``, neighbours as the disks they stand in). It drives there along the grid route inside its own
  Buffered Voronoi Cell (the controller and the cell are the same as on its trip, so the safety argument of
  ``agent/bvc.py`` holds), waits until no one has asked for ``hold`` s and every robot it made way for has gone
  past (its announced path and its position keep clear of the goal), and drives back. Asked again on the spot
  (the spot was still in the way: the asker's path runs on), it moves on from there.
- **Chains.** When the only way to a spot is blocked by other parked robots (a one-wide aisle with several goals
  in it), the robot making way asks them in turn: its beacon names them, with the way it would take were they
  not there as its path ahead, and they make way for it as for any asker.

Arrival is the first time a robot reached its goal (``world/sim.py``): making way does not undo it. A robot that
finds no spot stays where it is; the world's stop rule then sees the standstill as before.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from voronav.agent.bvc import HalfPlanes
from voronav.agent.neighbours import Neighbours
from voronav.world.messages import ARRIVED, MAKING_WAY, STOPPED, Beacon

try:  # the aim's arc walk, compiled when the package is installed (setup.py); numpy gives the same points
    from voronav.agent import _repair as _compiled
except ImportError:
    _compiled = None


@dataclass(frozen=True)
class MakeWayParams:
    patience: float = 2.0  # s the same robot must ask before a parked robot makes way
    window: float = 8.0  # m: spots are searched this far from the robot (a square window)
    grid: float = 0.2  # m: the grid of the search
    margin: float = 0.15  # m: a spot keeps this clear of an asker's path, over both radii
    wall_margin: float = 0.05  # m: the route and the spot keep this clear of walls, over the radius
    neighbour_margin: float = 0.1  # m: a spot keeps this clear of every neighbour, over both radii
    hold: float = 3.0  # s with no one asking before the robot goes back
    lookahead: float = 0.4  # m along the route the controller aims at
    reached: float = 0.1  # m: this close to the end of the route it is there
    replan_period: float = 1.0  # s: a route not advanced on for this long is planned again
    aim_length: float = 6.0  # m of its path ahead an asking robot announces ...
    aim_step: float = 0.5  # ... a point every this many metres ...
    aim_linger: float = 15.0  # ... while it asks and for this long after
    ask_ahead: float = 3.0  # m: an asker's path running through a parked robot this far ahead holds it back
    ask_hold: float = 3.0  # s an asker keeps asking after it last was held back (a step aside is no answer)


def aim_points(x: np.ndarray, y: np.ndarray, progress: int, params: MakeWayParams) -> list[float]:
    """The path ahead of sample ``progress`` as flattened (x, y) pairs, one every ``aim_step`` m of arc over
    ``aim_length`` m, ending at the path's last sample when it is nearer (what ``Beacon.aim`` carries)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    marks = np.arange(params.aim_step, params.aim_length + 1e-9, params.aim_step)
    if _compiled is not None and progress >= 0 and x.flags.c_contiguous and y.flags.c_contiguous:
        idx = progress + _compiled.aim_samples(x, y, int(progress), marks, float(params.aim_length))
        return np.round(np.column_stack([x[idx], y[idx]]), 3).ravel().tolist()
    return _aim_points_numpy(x, y, progress, params, marks)


def _aim_points_numpy(x: np.ndarray, y: np.ndarray, progress: int, params: MakeWayParams,
                      marks: np.ndarray) -> list[float]:
    """:func:`aim_points` in numpy (agent/_repair.pyx's ``aim_samples`` walks the same arc)."""
    window = 512  # samples looked at: doubled until they span aim_length or reach the end (cumsum is a prefix sum,
    while True:  # so the arc over the window is the arc over the whole rest, as far as it goes)
        xs, ys = x[progress:progress + window], y[progress:progress + window]
        if xs.size == 0:
            return []
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs), np.diff(ys)))])
        if arc[-1] > params.aim_length + params.aim_step or progress + window >= x.size:
            break
        window *= 2
    idx = np.searchsorted(arc, marks[marks <= arc[-1]])
    idx = np.unique(np.append(idx, xs.size - 1) if arc[-1] < params.aim_length else idx)
    return np.round(np.column_stack([xs[idx], ys[idx]]), 3).ravel().tolist()


def beacon_path(b: Beacon) -> np.ndarray:
    """An asker's position followed by its announced path, (m, 2)."""
    aim = np.asarray(b.aim, float).reshape(-1, 2) if len(b.aim) % 2 == 0 else np.zeros((0, 2))
    return np.vstack([[b.x, b.y], aim])


def distance_to_polyline(px: np.ndarray, py: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of every point (px, py) to the polyline ``line`` (a single point when it has one vertex)."""
    best = np.hypot(px - line[0, 0], py - line[0, 1])
    for (ax, ay), (bx, by) in zip(line[:-1], line[1:]):
        dx, dy = bx - ax, by - ay
        ll = dx * dx + dy * dy
        s = np.clip(((px - ax) * dx + (py - ay) * dy) / ll, 0.0, 1.0) if ll > 0 else 0.0
        best = np.minimum(best, np.hypot(px - (ax + s * dx), py - (ay + s * dy)))
    return best


def _shifted(a: np.ndarray, di: int, dj: int) -> np.ndarray:
    """``a`` at (i + di, j + dj) for every (i, j); False outside."""
    n, m = a.shape
    out = np.zeros_like(a)
    out[max(-di, 0):n - max(di, 0), max(-dj, 0):m - max(dj, 0)] = a[max(di, 0):n - max(-di, 0),
                                                                    max(dj, 0):m - max(-dj, 0)]
    return out


def _subset(nb: Neighbours, mask: np.ndarray) -> Neighbours:
    """The neighbours of ``mask``."""
    return Neighbours(nb.p[mask], nb.v[mask], nb.r[mask], nb.ids[mask], nb.status[mask], nb.speed[mask],
                      nb.age[mask], None if nb.still is None else nb.still[mask],
                      None if nb.bound_for is None else tuple(b for b, m in zip(nb.bound_for, mask) if m))


class MakeWay:
    """A parked robot's side of making way (see the module docstring): :meth:`step` gives the point to drive to,
    or None while it stays parked at its goal."""

    def __init__(self, robot: int, radius: float, goal: tuple[float, float],
                 clearance: Callable[[np.ndarray, np.ndarray], np.ndarray] | None,
                 params: MakeWayParams | None = None) -> None:
        self.robot = robot
        self.radius = radius
        self.goal = goal
        self.clearance = clearance  # raster clearance lookup (m) on arrays of points; None: no walls known
        self.params = params or MakeWayParams()
        self._asked: dict[int, float] = {}  # since when each robot has asked without a break
        self._for: set[int] = set()  # the robots made way for, until it is back at its goal
        self._last_asked = -math.inf
        self._route: np.ndarray | None = None  # (m, 2) points to drive through
        self._route_i = 0  # the route point aimed at
        self._moved_at = -math.inf  # when the route was planned or last advanced on
        self._leaving = False  # True: away from the goal (on the way to a spot, or at one)
        self._searched_at = -math.inf  # when it last looked for a spot and found none
        self._spot_memo: tuple | None = None  # (what route_to_spot was asked, its answer) the last time
        self.asks: tuple[int, ...] = ()  # parked robots it asks to make way in turn (its beacon's waits_on) ...
        self.ask_aim: list[float] = []  # ... and the way it would take (its beacon's aim)
        self.times = 0  # how often it made way

    @property
    def active(self) -> bool:
        """Away from its goal (leaving, waiting at a spot, or on the way back)."""
        return self._leaving or self._route is not None

    def step(self, t: float, pose: np.ndarray, beacons: Mapping[int, Beacon], nb: Neighbours) -> np.ndarray | None:
        """This tick's target: None while parked; otherwise the point on the route to aim at (its own position
        while it waits at a spot). ``beacons``: the newest of every robot that still counts
        (:meth:`~voronav.agent.neighbours.NeighbourMemory.recent`; one that does not is out of hearing)."""
        p = self.params
        asking = {rid: b for rid, b in beacons.items() if self.robot in b.waits_on and b.status != STOPPED}
        self._asked = {rid: self._asked.get(rid, t) for rid in asking}
        ripe = [rid for rid in asking if t - self._asked[rid] >= p.patience]
        if ripe:
            self._last_asked = t
            self._for.update(ripe)
        xy = np.asarray(pose[:2], float)
        stalled = t - self._moved_at >= p.replan_period
        if not asking:
            self.asks, self.ask_aim = (), []
        if ripe and (not self._leaving or self._route is None or stalled) and \
                t - self._searched_at >= p.replan_period:
            askers = [asking[r] for r in sorted(asking)]
            route = self.route_to_spot(xy, askers, nb)
            if route is not None:
                self._set_route(route, t)
                self.asks, self.ask_aim = (), []
                if not self._leaving:
                    self.times += 1
                self._leaving = True
            else:
                self._searched_at = t
                self._ask_in_turn(xy, askers, nb)
        elif self._leaving and t - self._last_asked >= p.hold and self._passed(beacons) and \
                (self._route is None or stalled):
            route = self._route_to_goal(xy, nb)
            if route is not None:
                self._set_route(route, t)
                self._leaving = False
        elif self._route is not None and not self._leaving and stalled:  # on the way back and blocked
            route = self._route_to_goal(xy, nb)
            if route is not None:
                self._set_route(route, t)
        return self._aim(t, xy)

    def _ask_in_turn(self, xy: np.ndarray, askers: list[Beacon], nb: Neighbours) -> None:
        """No spot: if one is there but for parked robots in the way, ask those to make way (see Chains)."""
        p = self.params
        parked = nb.of_status(ARRIVED, MAKING_WAY)
        self.asks, self.ask_aim = (), []
        if not parked.any():
            return
        route = self.route_to_spot(xy, askers, _subset(nb, ~parked))
        if route is None:
            return
        near = [int(nb.ids[j]) for j in np.flatnonzero(parked)
                if float(np.min(np.hypot(route[:, 0] - nb.p[j, 0], route[:, 1] - nb.p[j, 1]))) <
                self.radius + float(nb.r[j]) + p.margin]
        if near:
            self.asks = tuple(sorted(near))
            self.ask_aim = aim_points(route[:, 0], route[:, 1], 0, p)

    # ------------------------------------------------------------------ following the route
    def _set_route(self, route: np.ndarray, t: float) -> None:
        self._route, self._route_i, self._moved_at = route, 0, t

    def _aim(self, t: float, xy: np.ndarray) -> np.ndarray | None:
        p = self.params
        if self._route is None:
            return xy.copy() if self._leaving else None
        route = self._route
        while self._route_i < len(route) - 1 and float(np.hypot(*(route[self._route_i] - xy))) < p.lookahead:
            self._route_i += 1
            self._moved_at = t
        if self._route_i == len(route) - 1 and float(np.hypot(*(route[-1] - xy))) <= p.reached:
            self._route = None  # there: at the spot (waits), or back at the goal (parked again)
            if not self._leaving:
                self._for.clear()
                return None
            return xy.copy()
        return route[self._route_i].copy()

    def _passed(self, beacons: Mapping[int, Beacon]) -> bool:
        """Every robot it made way for has gone (arrived, out of hearing) or keeps clear of the goal."""
        gx, gy = self.goal
        for rid in self._for:
            b = beacons.get(rid)
            if b is None or b.status in (ARRIVED, STOPPED):
                continue
            reach = self.radius + b.radius + self.params.margin
            if float(distance_to_polyline(np.array([gx]), np.array([gy]), beacon_path(b))[0]) < reach:
                return False
        return True

    # ------------------------------------------------------------------ the grid search
    def _search(self, xy: np.ndarray, nb: Neighbours, within: HalfPlanes | None = None):
        """The free grid around ``xy`` (inside ``within`` when given) and the way from ``xy`` to every cell: (X, Y,
        free, dist, predecessors, start index)."""
        p = self.params
        n = 2 * int(round(p.window / p.grid)) + 1
        offs = (np.arange(n) - n // 2) * p.grid
        X, Y = np.meshgrid(xy[0] + offs, xy[1] + offs)
        free = np.ones(X.shape, bool)
        if within is not None and len(within):
            free &= within.contains(np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)
        if self.clearance is not None:
            free &= np.asarray(self.clearance(X, Y)) >= self.radius + p.wall_margin
        for j in range(len(nb)):
            free &= np.hypot(X - nb.p[j, 0], Y - nb.p[j, 1]) >= self.radius + float(nb.r[j])
        start = (n // 2) * n + n // 2
        free.flat[start] = True
        idx = np.arange(n * n).reshape(n, n)
        rows, cols, weights = [], [], []
        for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
            ok = free & _shifted(free, di, dj)
            if di and dj:  # a diagonal step does not cut a corner
                ok &= _shifted(free, di, 0) & _shifted(free, 0, dj)
            rows.append(idx[ok])
            cols.append(idx[ok] + di * n + dj)
            weights.append(np.full(int(ok.sum()), p.grid * math.hypot(di, dj)))
        graph = coo_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(n * n, n * n)).tocsr()
        dist, pred = dijkstra(graph, directed=False, indices=start, return_predecessors=True)
        return X, Y, free, dist.reshape(n, n), pred, start

    @staticmethod
    def _chain(X: np.ndarray, Y: np.ndarray, pred: np.ndarray, start: int, end: int) -> np.ndarray:
        cells = [end]
        while cells[-1] != start:
            cells.append(int(pred[cells[-1]]))
        cells.reverse()
        return np.column_stack([X.flat[cells], Y.flat[cells]])

    def route_to_spot(self, xy: np.ndarray, askers: list[Beacon], nb: Neighbours,
                      within: HalfPlanes | None = None) -> np.ndarray | None:
        """The route to the nearest spot clear of every asker's path and of every neighbour; None if none.
        ``within``: a convex region the route must stay in (a robot in a standoff: its cell, which its controller
        keeps it in). The answer depends on nothing else (the walls are fixed), so the last one is kept: a robot
        in a standoff asks again every tick, standing where it stood among neighbours that stand still too."""
        paths = [(beacon_path(b), float(b.radius)) for b in askers]
        key = (float(xy[0]), float(xy[1]), tuple((q.tobytes(), r) for q, r in paths), nb.p.tobytes(),
               nb.r.tobytes(), None if within is None else (within.normals.tobytes(), within.offsets.tobytes()))
        if self._spot_memo is not None and self._spot_memo[0] == key:
            route = self._spot_memo[1]
        else:
            route = self._route_to_spot(xy, paths, nb, within)
            self._spot_memo = (key, route)
        return None if route is None else route.copy()

    def _route_to_spot(self, xy: np.ndarray, paths: list[tuple[np.ndarray, float]], nb: Neighbours,
                       within: HalfPlanes | None = None) -> np.ndarray | None:
        p = self.params
        X, Y, free, dist, pred, start = self._search(xy, nb, within)
        ok = free & np.isfinite(dist)
        for path, r in paths:
            ok &= distance_to_polyline(X, Y, path) >= self.radius + r + p.margin
        for j in range(len(nb)):
            ok &= np.hypot(X - nb.p[j, 0], Y - nb.p[j, 1]) >= self.radius + float(nb.r[j]) + p.neighbour_margin
        if not ok.any():
            return None
        end = int(np.argmin(np.where(ok, dist, np.inf)))
        return self._chain(X, Y, pred, start, end)

    def _route_to_goal(self, xy: np.ndarray, nb: Neighbours) -> np.ndarray | None:
        """The route back to the goal (ending at the goal itself); None while there is none in the window."""
        X, Y, free, dist, pred, start = self._search(xy, nb)
        near = np.hypot(X - self.goal[0], Y - self.goal[1])
        end = int(np.argmin(np.where(free & np.isfinite(dist), near, np.inf)))
        if not np.isfinite(dist.flat[end]) or near.flat[end] > self.params.grid:
            return None
        return np.vstack([self._chain(X, Y, pred, start, end), [self.goal]])
