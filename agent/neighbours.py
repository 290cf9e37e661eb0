"""What a robot knows of the others: the newest beacon of each, and the neighbours it heard recently nearby as
typed arrays (position, velocity, radius, id, status, speed, age of the beacon).

Every part of the agent core that reasons about neighbours (the cell, the congestion metric, the mouth queue,
the deadlock resolver) takes a :class:`Neighbours`; the arrays line up row by row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from voronav.world.messages import ARRIVED, DRIVING, STOPPED, Beacon

STILL = 0.05  # m: a neighbour whose beacons stay within this of where it last moved to stands still
STILL_HEARD = 0.5  # s: a neighbour whose beacons still arrived this recently is kept, however old they are


@dataclass(frozen=True)
class Neighbours:
    """The neighbours a robot takes into account this tick, one row each."""

    p: np.ndarray  # (k, 2) positions in their beacons
    v: np.ndarray  # (k, 2) velocities, world frame
    r: np.ndarray  # (k,) radii
    ids: np.ndarray  # (k,) robot ids, int64
    status: np.ndarray  # (k,) RobotStatus values, int64
    speed: np.ndarray  # (k,) |v| when the beacon was sent
    age: np.ndarray  # (k,) s since the beacon was sent
    still: np.ndarray | None = None  # (k,) s it has stood (within STILL m) by its beacons; None: not tracked
    bound_for: tuple[int | None, ...] | None = None  # the corridor whose mouth queue each is in; None: not known

    @staticmethod
    def empty() -> Neighbours:
        return Neighbours(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64),
                          np.zeros(0, np.int64), np.zeros(0), np.zeros(0))

    @staticmethod
    def moving(p, v, r) -> Neighbours:
        """Neighbours known only by position, velocity and radius (driving, fresh beacons; ids 0..k-1): for the
        pure cores' tests and callers that need no more."""
        p, v, r = np.asarray(p, float).reshape(-1, 2), np.asarray(v, float).reshape(-1, 2), np.asarray(r, float)
        k = p.shape[0]
        return Neighbours(p, v, r, np.arange(k, dtype=np.int64), np.full(k, int(DRIVING), np.int64),
                          np.hypot(v[:, 0], v[:, 1]), np.zeros(k))

    def __len__(self) -> int:
        return int(self.p.shape[0])

    def parked(self) -> np.ndarray:
        """Mask of the neighbours that will not move again: arrived, or stopped for good."""
        return self.of_status(ARRIVED, STOPPED)

    def of_status(self, *statuses: int) -> np.ndarray:
        """Mask of the neighbours whose status is one of ``statuses`` (np.isin's answer, at a tenth of its
        cost on the few rows a robot has)."""
        if not statuses:
            return np.zeros(len(self), bool)
        mask = self.status == int(statuses[0])  # a plain int: numpy compares an IntEnum member 5 x slower
        for s in statuses[1:]:
            mask |= self.status == int(s)
        return mask


class NeighbourMemory:
    """The newest beacon of every other robot heard; :meth:`around` the ones that count now."""

    def __init__(self, me: int, *, timeout: float, sensing_radius: float) -> None:
        self.me = me
        self.timeout = timeout  # forget a robot not heard from for this long (s)
        self.sensing_radius = sensing_radius
        self.beacons: dict[int, Beacon] = {}
        self._heard: dict[int, float] = {}  # robot -> when its newest beacon arrived (this robot's clock)
        self._anchor: dict[int, tuple[float, float, float]] = {}  # robot -> (x, y, t) where it last moved to
        self._order: list[int] | None = None  # the robots heard, by id (kept while no new one is heard) ...
        self._slot: dict[int, int] = {}  # ... each one's index in _xs, _ys ...
        self._xs: list[float] = []  # ... and where its newest beacon places it (lists: a hearing writes one
        self._ys: list[float] = []  # element per beacon, and a list takes that at a tenth of an array's cost)

    def hear(self, beacons, t: float | None = None) -> None:
        """Keep the newest beacon of each sender (a delayed older one never replaces a newer), heard at ``t``
        (default: when it was sent)."""
        me, store, slot, heard, anchor, xs, ys = (self.me, self.beacons, self._slot, self._heard, self._anchor,
                                                  self._xs, self._ys)
        now = None if t is None else float(t)
        for b in beacons:
            rid = b.robot
            if rid == me:
                continue
            old = store.get(rid)
            if old is not None and not b.t >= old.t:
                continue
            store[rid] = b
            row = slot.get(rid)
            if row is not None:
                xs[row] = b.x
                ys[row] = b.y
            heard[rid] = b.t if now is None else max(now, b.t)
            a = anchor.get(rid)
            if a is None or math.hypot(b.x - a[0], b.y - a[1]) >= STILL:
                anchor[rid] = (b.x, b.y, b.t)

    def _kept(self, rid: int, b: Beacon, t: float) -> bool:
        """A robot counts while its newest beacon is at most ``timeout`` old, or while its beacons still arrive
        (one within ``STILL_HEARD`` s): then the channel is slow, not the robot gone. For channels that delay
        less than ``timeout - STILL_HEARD`` this is the age rule alone."""
        return t - b.t <= self.timeout or t - self._heard[rid] <= STILL_HEARD

    def recent(self, t: float) -> dict[int, Beacon]:
        """The newest beacon of every robot that counts now (:meth:`_kept`), by id."""
        return {rid: b for rid, b in self.beacons.items() if self._kept(rid, b, t)}

    def around(self, t: float, xy) -> Neighbours:
        """Robots that count (:meth:`_kept`) whose beacon places them within the sensing radius, by id. A
        channel that delays every beacon by more than the timeout leaves the robot with neighbours whose disks
        grow by their age, not with none (by age alone each robot drove as if alone, and at 2 s of beacon delay
        every one of them collided)."""
        rows = []
        bound: list[int | None] = []
        x0, y0, reach = float(xy[0]), float(xy[1]), float(self.sensing_radius)
        beacons = self.beacons
        if self._order is None or len(self._order) != len(beacons):
            self._order = sorted(beacons)
            self._slot = {rid: i for i, rid in enumerate(self._order)}
            self._xs = [beacons[rid].x for rid in self._order]
            self._ys = [beacons[rid].y for rid in self._order]
        # only those within the sensing radius along each axis can be within it (the exact test below decides);
        # in plain floats, the same subtraction and comparison numpy would make, without its arrays' cost
        ys = self._ys
        near = [i for i, x in enumerate(self._xs) if abs(x - x0) <= reach and abs(ys[i] - y0) <= reach]
        order, timeout, heard, anchor = self._order, self.timeout, self._heard, self._anchor
        for i in near:
            rid = order[i]
            b = beacons[rid]
            # within the sensing radius, and counts now (_kept)
            if math.hypot(b.x - x0, b.y - y0) > reach or not (t - b.t <= timeout or t - heard[rid] <= STILL_HEARD):
                continue
            v, th = b.v, b.theta
            rows.append((b.x, b.y, v * math.cos(th), v * math.sin(th), b.radius, t - b.t, rid, int(b.status), abs(v),
                         t - anchor[rid][2]))
            bound.append(b.bound_for)
        if not rows:
            return Neighbours.empty()
        a = np.asarray(rows, dtype=np.float64)
        return Neighbours(a[:, 0:2], a[:, 2:4], a[:, 4], a[:, 6].astype(np.int64), a[:, 7].astype(np.int64),
                          a[:, 8], a[:, 5], a[:, 9], tuple(bound))
