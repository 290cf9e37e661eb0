"""The corridor gate: everything that stands between a robot and a narrow corridor (variant ``full``).

It books ahead, extends and releases through the :class:`~voronav.agent.corridor_client.CorridorClient` (the
paper's Section V) and turns its answers into where the robot may go this tick:

* a **stop point** before an entry not yet granted;
* the **mouth queue**: within ``queue_radius`` of the next entry only the robot closest to it of those bound for
  that corridor (their beacons say so) or coming out of it drives, the others hold at the edge of that zone (or
  where they are), and one that is in the way of the robot ahead backs away. Robots bound for other corridors
  are no part of it: in a small room with several doors the queues would otherwise wait on each other;
* the **holding point** of a robot whose every route is blocked: where the denial found it, or beside its stop
  point, clear of the entry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry import Point
from shapely.ops import substring

from voronav.agent.corridor_client import ClientOutput, CorridorClient, CorridorParams, Reaches
from voronav.agent.neighbours import Neighbours
from voronav.agent.tracker import PathTracker
from voronav.world.corridors import Corridor
from voronav.world.geometry import ClearanceGrid
from voronav.world.messages import DRIVING, FORWARD, ReservationReply, ReservationRequest


@dataclass(frozen=True)
class GateParams:
    queue_radius: float = 2.0  # near a corridor entry, give way to robots closer to it (m)
    queue_lookout: float = 2.0  # the queue is looked at from this far beyond the zone's edge (m)
    retreat_gap: float = 0.5  # in the zone, a robot this close (gap between disks, m) to the one ahead backs off
    retreat_step: float = 0.6  # ... by this much, away from it (m)
    wait_offset: float = 1.2  # waiting inside the stop point: stand this far beside it instead (m)
    wait_clearance: float = 0.15  # the spot beside it must be this clear of walls, over the radius (m)
    wait_heading_samples: int = 5  # path samples either side of the stop point that give the path's direction
    queue_patience: float = 10.0  # s: a robot ahead that has stood this long is boxed in, not queued: go on
    behind_gap: float = 0.5  # m: inside a corridor, the stretch behind the robot from this far back is closed


@dataclass(frozen=True)
class GateDecision:
    """Where the gate lets the robot go this tick."""

    stop_index: int | None  # the path sample the robot may not pass; None: no limit
    retreat: np.ndarray | None = None  # a point to back off to (making room at a mouth), overriding the target
    queue: tuple[int, int] | None = None  # (corridor, robot) the mouth queue gives way to, when it holds the robot


class CorridorGate:
    """Bookings, the stop point, the mouth queue and the holding point of one robot."""

    def __init__(self, robot: int, corridors: tuple[Corridor, ...], radius: float,
                 clearance: ClearanceGrid | None, *, corridor_params: CorridorParams | None = None,
                 params: GateParams | None = None) -> None:
        self.robot = robot
        self.radius = radius
        self.params = params or GateParams()
        self.client = CorridorClient(robot, corridors, corridor_params)
        self.corridors = corridors
        self.by_id = {c.id: c for c in corridors}
        self.clearance = clearance
        self._wait_index: int | None = None  # path sample where the robot started waiting for a corridor
        self.bound_for: int | None = None  # the corridor whose mouth queue the robot is in (its beacon says so)
        self._synced: tuple | None = None  # (t, path_id, progress, xy) of the last sync without replies
        self._last: ClientOutput | None = None

    # ------------------------------------------------------------------ bookings
    def sync(self, t: float, tracker: PathTracker, xy: tuple[float, float],
             replies: list[ReservationReply] | tuple = (), reaches: Reaches | None = None) -> ClientOutput:
        """Advance the bookings for the tracker's path and position (and the replies received), the requests to
        send and the stop point. Called again after the path changes within a tick; a call that would see the
        very same path, progress, position and time, with no replies, changes nothing and is skipped.
        ``reaches``: when the robot's committed run lets it be in a corridor (see ``CorridorClient.update``)."""
        key = (t, tracker.path_id, tracker.progress, xy)
        if not replies and self._last is not None and key == self._synced:
            return ClientOutput(stop_index=self._last.stop_index)
        out = self.client.update(t, tracker.path, tracker.path_id, tracker.progress, xy, list(replies), reaches)
        self._synced, self._last = key, out
        return out

    def release_all(self, t: float) -> list[ReservationRequest]:
        """Release every booking (arrived)."""
        return self.client.release_all(t)

    def blocked_polygons(self) -> tuple:
        """Corridors reserved the other way (Case 3): temporary obstacles of the goal field (their bodies: the
        junctions they share with other corridors stay open)."""
        return tuple(self.by_id[c].body for c in self.client.blocked())

    def behind(self, xy: tuple[float, float]) -> tuple:
        """Inside a corridor it entered on a lease, the stretch the robot has come along (from ``behind_gap``
        behind it back to the entry): a replanned path must not turn back through it, against its own lease and
        into the robots that follow it in (a robot that replans round a parked robot or a denial ahead would
        otherwise meet them head-on)."""
        out = []
        p = Point(xy)
        for cid, b in self.client.bookings.items():
            c = self.by_id[cid]
            if not (b.entered and self.client.holds(cid) and c.contains(float(xy[0]), float(xy[1]))):
                continue
            s = c.line.project(p)
            a, e = (0.0, s - self.params.behind_gap) if b.direction == FORWARD else \
                (s + self.params.behind_gap, c.line.length)
            if e - a > 1e-3:
                out.append(substring(c.line, a, e).buffer(c.width / 2 + self.radius, cap_style="flat"))
        return tuple(out)

    def blocks_now(self) -> bool:
        """True while some corridor is a temporary obstacle."""
        return bool(self.client.blocked())

    def wait(self, t: float) -> float | None:
        """How long until the last Case 3 obstacle lapses (s); None when there is none."""
        if not self.client.blocked_until:
            return None
        return max(0.0, max(self.client.blocked_until.values()) - t)

    def next_corridor(self, tracker: PathTracker) -> int | None:
        """The next corridor the path enters ahead of the robot (None when there is none)."""
        for cr in self.client.crossings(tracker.path, tracker.path_id):
            if cr.along and cr.exit_index >= tracker.progress:
                return cr.corridor
        return None

    def holder_of(self, corridor: int) -> int | None:
        """Who holds a corridor the robot was denied (None: not denied, or the service did not answer)."""
        return self.client.blocked_by.get(corridor)

    def allowed(self, xy: np.ndarray) -> bool:
        """False for a point inside a corridor the robot holds no lease of (a detour must not slip into one)."""
        for c in self.corridors:
            if c.contains(float(xy[0]), float(xy[1])) and not self.client.holds(c.id):
                return False
        return True

    def allowed_from(self, start: np.ndarray, xy: np.ndarray) -> bool:
        """False for a point inside a corridor the robot holds no lease of and does not stand in at ``start``
        (a back-off along its trail may go on inside the corridors it stands in, not slip into another)."""
        for c in self.corridors:
            if c.contains(float(xy[0]), float(xy[1])) and not self.client.holds(c.id) and \
                    not c.contains(float(start[0]), float(start[1])):
                return False
        return True

    # ------------------------------------------------------------------ the mouth queue
    def queue(self, pose: np.ndarray, nb: Neighbours, tracker: PathTracker, stop_index: int | None) -> GateDecision:
        """One robot at a time near a corridor's mouth (see the module docstring). Robots coming out of the
        corridor are in the zone too, so the crowd waiting to go in leaves them a lane."""
        p = self.params
        path = tracker.path
        nxt = [cr for cr in self.client.crossings(path, tracker.path_id)
               if cr.along and cr.entry_index > tracker.progress
               and not self.by_id[cr.corridor].contains(float(pose[0]), float(pose[1]))]
        self.bound_for = None
        if not nxt:
            return GateDecision(stop_index)
        zone = p.queue_radius
        entry = nxt[0].entry_index
        e = np.array([path.x[entry], path.y[entry]])
        d_me = float(np.hypot(*(pose[:2] - e)))
        if d_me > zone + p.queue_lookout:
            return GateDecision(stop_index)
        corridor = self.by_id[nxt[0].corridor]
        self.bound_for = corridor.id
        if not len(nb):
            return GateDecision(stop_index)
        d = np.hypot(nb.p[:, 0] - e[0], nb.p[:, 1] - e[1])
        moving = nb.status == int(DRIVING)
        if nb.still is not None:
            moving = moving & (nb.still < p.queue_patience)
        if nb.bound_for is not None:  # in this queue: bound for the corridor, or coming out of it
            moving = moving & np.array([b == corridor.id or (dd < zone and corridor.contains(float(x), float(y)))
                                        for b, dd, (x, y) in zip(nb.bound_for, d, nb.p)], bool)
        # a strict order (distance to the entry, then id) so that exactly one robot in the zone drives
        ahead = moving & (d < zone) & ((d < d_me) | ((d == d_me) & (nb.ids < self.robot)))
        if not np.any(ahead):
            return GateDecision(stop_index)
        retreat = None
        first = int(nb.ids[np.flatnonzero(ahead)[np.argmin(d[ahead])]])  # the robot nearest the entry
        if d_me >= zone:
            hold = tracker.index_at_arc_length(path.s[entry] - zone)
        else:
            hold = tracker.progress
            gap = np.hypot(nb.p[:, 0] - pose[0], nb.p[:, 1] - pose[1]) - nb.r - self.radius
            close = ahead & (gap < p.retreat_gap)
            if np.any(close):
                j = int(np.flatnonzero(close)[np.argmin(gap[close])])
                away = pose[:2] - nb.p[j]
                cand = pose[:2] + p.retreat_step * away / max(float(np.hypot(*away)), 1e-9)
                retreat = cand if self.allowed(cand) else None
        held = stop_index is None or hold < stop_index
        return GateDecision(hold if stop_index is None else min(stop_index, hold), retreat,
                            (nxt[0].corridor, first) if held else None)

    # ------------------------------------------------------------------ waiting for a corridor
    def hold(self, waiting: bool, stop_index: int | None, tracker: PathTracker) -> tuple[int | None, np.ndarray | None]:
        """Where a robot whose every route is blocked waits: it holds where the denial found it (some metres
        out), not at the mouth, so waiting robots spread along their approaches instead of crowding the lane the
        other direction comes out of; one already closer than the stop point goes to a spot beside it, clear of
        the entry. (stop index, spot): the spot when it must go there, else the stop index to hold at."""
        if not (waiting and stop_index is not None):
            self._wait_index = None
            return stop_index, None
        if self._wait_index is None:
            self._wait_index = tracker.progress
        if self._wait_index > stop_index:
            return stop_index, self._waiting_spot(stop_index, tracker)
        return min(stop_index, self._wait_index), None

    def _waiting_spot(self, stop_index: int, tracker: PathTracker) -> np.ndarray:
        """Beside the path's stop point, clear of the entry, right side first."""
        p = self.params
        path = tracker.path
        k = int(np.clip(stop_index, 0, path.x.size - 1))
        here = np.array([path.x[k], path.y[k]])
        w = p.wait_heading_samples
        j = min(path.x.size - 1, k + w)
        d = np.array([path.x[j] - path.x[max(0, k - w)], path.y[j] - path.y[max(0, k - w)]])
        if np.hypot(*d) < 1e-9:
            return here
        d /= np.hypot(*d)
        for side in (np.array([d[1], -d[0]]), np.array([-d[1], d[0]])):
            q = here + p.wait_offset * side
            if self.clearance is None or float(self.clearance.lookup(q[0], q[1])) >= self.radius + p.wait_clearance:
                return q
        return here
