"""Corridor logic of the paper's Section V, on the robot's side; pure (time and replies passed in).

Which corridors my path crosses, in which direction and when; book before reaching the entry, extend before the
lease ends, release on exit. Case 1 (free) and Case 2 (booked my way) are the service's grants. Case 3 (booked the
other way) comes back as a denial naming the holder and until when: the corridor becomes a temporary obstacle
until then and the agent replans through another corridor; if every route is blocked it waits clear of the entry
and retries. Until a booking is granted the robot may not pass a stop point ``standoff`` metres before the entry.

Bookings are made in path order: a chain of corridors is booked only while the robot holds (or is inside) every
chain before it on its path, and what it held further on is released when an earlier chain is lost. A robot
never holds a corridor beyond one it waits for, so no two robots each hold what the other waits for across the
room between two doors (found on room-32-32-4: robots on both sides of a 3 m room each held the far door,
booked 6 m ahead, while waiting for the near one, until the time limit). The same holds within a chain: while
one of its corridors is denied, the robot (not yet in the chain) holds none of the others (found on
room-32-32-4: a robot waiting 60 s for the first door of a chain of three doors across two rooms held the third
door all that time, while the robots of the room behind it waited to come out through it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import shapely
from shapely.geometry import Point

from voronav.agent.planner import Path
from voronav.world.corridors import Corridor
from voronav.world.messages import (
    BACKWARD,
    BOOK,
    DENIED,
    ERROR,
    EXTEND,
    FORWARD,
    GRANTED,
    RELEASE,
    ReservationReply,
    ReservationRequest,
)


@dataclass(frozen=True)
class CorridorParams:
    """When to book, for how long, and how far from the entry to wait."""

    reserve_distance: float = 6.0  # book when the entry is this close along the path (m)
    standoff: float = 2.0  # without a grant, stop this far before the entry (m)
    slack: float = 1.5  # estimated traversal time is multiplied by this ...
    margin: float = 4.0  # ... and this many seconds added: the lease
    renew_before: float = 3.0  # extend when the lease ends within this many seconds
    retry_after: float = 1.5  # resend an unanswered request (same id) after this many seconds
    block_margin: float = 1.0  # a denied corridor stays blocked until the holder's "until" plus this
    exit_clearance: float = 1.0  # keep a booking until this far out of the corridor, clear of its mouth (m)
    error_block: float = 2.0  # an ERROR reply (e.g. the service unreachable) blocks the corridor this long (s)
    # A holder that gets no nearer the entry for ``lapse_after`` s of its slot (boxed in at the mouth) gives its
    # booking up and leaves the corridor to the other direction for ``handover`` s before it books again; a
    # robot of its direction releasing the corridor meanwhile counts as progress (its queue moves)
    lapse_after: float = 40.0
    lapse_progress: float = 0.2  # m nearer the entry that counts as progress
    handover: float = 15.0
    # corridors closer than this along the path are one chain: there is no room to wait between them (None:
    # ``standoff + exit_clearance``, where the stop point before the second would still hold the first's mouth)
    chain_gap: float | None = None

    @property
    def gap(self) -> float:
        """The chain gap in effect (m)."""
        return self.standoff + self.exit_clearance if self.chain_gap is None else self.chain_gap


Reaches = Callable[[int], "float | None"]  # corridor id -> the earliest sim time the robot can be in it

ALONG = 1.0  # m along a corridor's axis that make a pass through it a passage (see path_crossings)


def corridor_chains(path: Path, crossings: list[Crossing], gap: float) -> list[list[Crossing]]:
    """The crossings a path travels along, grouped into chains: consecutive ones with at most ``gap`` metres of
    path between one's exit and the next one's entry (adjoining aisle segments, a door right after a corridor).
    A robot cannot wait between the corridors of a chain, so a chain is booked and entered as one."""
    chains: list[list[Crossing]] = []
    for cr in (c for c in crossings if c.along):
        if chains and path.s[cr.entry_index] - path.s[chains[-1][-1].exit_index] <= gap:
            chains[-1].append(cr)
        else:
            chains.append([cr])
    return chains


@dataclass(frozen=True)
class Crossing:
    """One passage of a path through a corridor (sample indices and path times of entry and exit)."""

    corridor: int
    direction: int
    entry_index: int
    exit_index: int
    along: bool = True  # the path travels along the corridor; False: it only cuts across its junction area


class BookingState(StrEnum):
    """A booking asked for and not answered yet, or granted (a lease)."""

    PENDING = "pending"
    GRANTED = "granted"


@dataclass
class _Booking:
    corridor: int
    direction: int
    request_id: str
    state: BookingState
    sent_at: float
    op: str
    start: float
    end: float
    entered: bool = False
    granted_end: float | None = None  # end of the lease last granted (kept while an extension is pending)
    nearest: float = float("inf")  # the nearest the robot has come to the entry (m along its path) ...
    progress_at: float = 0.0  # ... and when it last came nearer by ``lapse_progress`` (or its queue moved)


@dataclass
class ClientOutput:
    """What the corridor logic asks of the agent this tick."""

    requests: list[ReservationRequest] = field(default_factory=list)
    stop_index: int | None = None  # the path sample the robot may not pass (no grant yet)
    blocked_changed: bool = False  # the set of temporary obstacles changed: replan


def path_crossings(path: Path, corridors: tuple[Corridor, ...], start_index: int = 0) -> list[Crossing]:
    """The corridors the path passes through from ``start_index`` on, in order, with their direction. A pass
    that moves less than half the corridor's length (at most ``ALONG`` m) along its axis only cuts across the
    corridor's end (a junction it shares with the corridor the path does travel): ``along`` False."""
    out: list[Crossing] = []
    xs, ys = path.x[start_index:], path.y[start_index:]
    if xs.size == 0:
        return out
    for c in corridors:
        x0, y0, x1, y1 = c.bounds  # only the samples in its bounding box can be inside
        near = np.flatnonzero((xs >= x0) & (xs <= x1) & (ys >= y0) & (ys <= y1))
        if near.size == 0:
            continue
        inside = np.zeros(xs.size, bool)
        inside[near] = shapely.contains_xy(c.polygon, xs[near], ys[near])
        if not inside.any():
            continue
        edges = np.flatnonzero(np.diff(np.concatenate([[0], inside.astype(np.int8), [0]])))
        axis = np.subtract(c.ends[1], c.ends[0])
        for a, b in zip(edges[::2], edges[1::2]):
            entry, exit_ = start_index + int(a), start_index + int(b) - 1
            along = (path.x[exit_] - path.x[entry]) * axis[0] + (path.y[exit_] - path.y[entry]) * axis[1]
            travels = abs(along) / max(float(np.hypot(*axis)), 1e-9) >= min(0.5 * c.length, ALONG)
            out.append(Crossing(c.id, FORWARD if along >= 0 else BACKWARD, entry, exit_, travels))
    out.sort(key=lambda cr: cr.entry_index)
    return out


class CorridorClient:
    """Bookings of one robot: requests out, replies in, the stop point and the temporary obstacles."""

    def __init__(self, robot: int, corridors: tuple[Corridor, ...], params: CorridorParams | None = None) -> None:
        self.robot = robot
        self.corridors = {c.id: c for c in corridors}
        self.params = params or CorridorParams()
        self.bookings: dict[int, _Booking] = {}
        self.blocked_until: dict[int, float] = {}  # Case 3: corridor -> time it stops being an obstacle
        self.blocked_by: dict[int, int | None] = {}  # ... and the robot holding it (None: an ERROR reply)
        self.handing_over: dict[int, float] = {}  # corridor -> until when this robot leaves it to the others
        self.lapses = 0
        self.denials = 0
        self.grants = 0
        self._seq = 0
        self._now = 0.0
        self._xy = (float("nan"), float("nan"))
        self._crossings_for: tuple[int, list[Crossing]] | None = None
        self._chains_for: tuple[int, list[list[Crossing]]] | None = None

    # ------------------------------------------------------------------ helpers
    def _request(self, t: float, op: str, corridor: int, direction: int, start: float, end: float,
                 request_id: str | None = None) -> ReservationRequest:
        self._seq += 1
        rid = request_id or f"{self.robot}-{self._seq}"
        return ReservationRequest(self.robot, self._seq, t, rid, op, corridor, direction, float(start), float(end))

    def crossings(self, path: Path, path_id: int) -> list[Crossing]:
        """The path's crossings, computed once per path."""
        if self._crossings_for is None or self._crossings_for[0] != path_id:
            self._crossings_for = (path_id, path_crossings(path, tuple(self.corridors.values())))
        return self._crossings_for[1]

    def chains(self, path: Path, path_id: int) -> list[list[Crossing]]:
        """The path's chains of adjoining corridors (see :func:`corridor_chains`), computed once per path."""
        if self._chains_for is None or self._chains_for[0] != path_id:
            self._chains_for = (path_id, corridor_chains(path, self.crossings(path, path_id), self.params.gap))
        return self._chains_for[1]

    def blocked(self) -> tuple[int, ...]:
        """Corridors that are temporary obstacles now (sorted); never the one the robot is inside."""
        return tuple(sorted(c for c in self.blocked_until if not self.corridors[c].contains(*self._xy)))

    def holds(self, corridor: int) -> bool:
        """True while the robot holds a granted lease of the corridor (an extension may be pending)."""
        b = self.bookings.get(corridor)
        return b is not None and b.granted_end is not None and (b.granted_end > self._now or b.entered)

    # ------------------------------------------------------------------ the tick
    def update(self, t: float, path: Path, path_id: int, progress: int, xy: tuple[float, float],
               replies: list[ReservationReply], reaches: Reaches | None = None) -> ClientOutput:
        """Advance the corridor logic by one tick (see the module docstring). ``reaches(corridor)``: the earliest
        sim time the robot's committed run lets it be in that corridor (None: nothing promised); a booking's
        exit is then timed from the later of that and the path's entry time (variant ``commit``)."""
        p = self.params
        self._now = t
        self._xy = xy
        out = ClientOutput()
        for rep in replies:
            self._on_reply(t, rep, out)
        for cid in [c for c, until in self.blocked_until.items() if until <= t]:
            del self.blocked_until[cid]
            self.blocked_by.pop(cid, None)
            out.blocked_changed = True
        for cid in [c for c, until in self.handing_over.items() if until <= t]:
            del self.handing_over[cid]
        wanted: set[int] = set()
        here = path.s[min(progress, path.s.size - 1)]
        for chain in self.chains(path, path_id):
            live = [cr for cr in chain if cr.exit_index >= progress]  # the rest are passed (handled below)
            if not live:
                continue
            # a chain is booked as one: every corridor of it once its first entry is near
            to_chain = float(path.s[live[0].entry_index] - here)
            in_chain = any(self.corridors[cr.corridor].contains(*xy) or
                           (cr.corridor in self.bookings and self.bookings[cr.corridor].entered) for cr in live)
            # ... and held as one: while a corridor of it is an obstacle (denied), the rest of it is not held
            # for nothing (released below, as not wanted): a robot waiting for one door of a chain must not
            # keep the chain's other doors from robots coming the other way
            if in_chain or not any(cr.corridor in self.blocked_until for cr in live):
                for cr in live:
                    wanted.add(cr.corridor)
                    self._book_crossing(t, path, progress, xy, cr, to_chain, out, reaches)
            if not in_chain and not all(self.holds(cr.corridor) for cr in live):
                limit = path.s[live[0].entry_index] - p.standoff
                out.stop_index = int(max(progress, np.searchsorted(path.s, limit, side="right") - 1))
                break  # in path order: no chain after one it does not hold (see the module docstring)
        # release bookings this path no longer needs: exited, or replanned elsewhere
        for cid, b in list(self.bookings.items()):
            corridor = self.corridors[cid]
            inside = corridor.contains(*xy)
            if inside:
                b.entered = True
            near = b.entered and corridor.polygon.distance(Point(xy)) < p.exit_clearance
            if cid not in wanted and not inside and not near:
                out.requests.append(self._request(t, RELEASE, cid, b.direction, t, t))
                del self.bookings[cid]
        return out

    def _lease_end(self, t: float, corridor: int, t_entry: float, t_exit: float, reaches: Reaches | None) -> float:
        """The end of the lease to ask for, the path's exit ``t_exit`` s from now (asked only on the ticks that book
        or extend: ``reaches`` is a geometry query). Committed (``reaches``): the robot enters no sooner than its
        run lets it and leaves the corridor's length later; the booking still starts at the path's (full-speed)
        entry, so it only grows."""
        if reaches is not None:
            at = reaches(corridor)
            if at is not None and at - t > t_entry:
                t_exit += at - t - t_entry
        return t + t_exit * self.params.slack + self.params.margin

    def _book_crossing(self, t: float, path: Path, progress: int, xy: tuple[float, float], cr: Crossing,
                       to_chain: float, out: ClientOutput, reaches: Reaches | None = None) -> None:
        """Book, resend, extend, hand over or re-book one corridor of a chain (see :meth:`update`)."""
        p = self.params
        to_entry = float(path.s[cr.entry_index] - path.s[min(progress, path.s.size - 1)])
        t_entry = max(0.0, float(path.t[cr.entry_index] - path.t[progress]))
        t_exit = max(t_entry, float(path.t[cr.exit_index] - path.t[progress]))

        b = self.bookings.get(cr.corridor)
        if b is not None and b.state == BookingState.GRANTED and not b.entered and b.end < t:
            del self.bookings[cr.corridor]  # the lease lapsed before we got there: book again
            b = None
        if b is not None and b.direction != cr.direction:
            out.requests.append(self._request(t, RELEASE, b.corridor, b.direction, t, t))
            del self.bookings[cr.corridor]
            b = None
        if b is not None and b.state == BookingState.GRANTED and not b.entered:
            if to_entry < b.nearest - p.lapse_progress or t < b.start:  # nearer, or its slot not begun
                b.nearest, b.progress_at = min(to_entry, b.nearest), t
            elif t - b.progress_at > p.lapse_after:
                # boxed in before the entry: hand the corridor over instead of holding it for nothing
                out.requests.append(self._request(t, RELEASE, b.corridor, b.direction, t, t))
                del self.bookings[cr.corridor]
                self.handing_over[cr.corridor] = t + p.handover
                self.lapses += 1
                b = None
        if b is None:
            if to_chain <= p.reserve_distance and cr.corridor not in self.blocked_until \
                    and cr.corridor not in self.handing_over:
                req = self._request(t, BOOK, cr.corridor, cr.direction, t + t_entry,
                                    self._lease_end(t, cr.corridor, t_entry, t_exit, reaches))
                self.bookings[cr.corridor] = _Booking(cr.corridor, cr.direction, req.request_id,
                                                      BookingState.PENDING, t, BOOK, req.start, req.end)
                out.requests.append(req)
        elif b.state == BookingState.PENDING and t - b.sent_at >= p.retry_after:
            # the same id again: the service answers a repeated id with its first answer
            out.requests.append(self._request(t, b.op, b.corridor, b.direction, b.start, b.end, b.request_id))
            b.sent_at = t
        elif b.state == BookingState.GRANTED and b.end - t <= p.renew_before and t - b.sent_at >= p.retry_after:
            end = self._lease_end(t, cr.corridor, t_entry, t_exit, reaches)
            req = self._request(t, EXTEND, b.corridor, b.direction, b.start, max(end, t + p.margin))
            b.state, b.request_id, b.sent_at, b.op, b.end = BookingState.PENDING, req.request_id, t, EXTEND, req.end
            b.entered = b.entered or self.corridors[b.corridor].contains(*xy)
            out.requests.append(req)

    def _on_reply(self, t: float, rep: ReservationReply, out: ClientOutput) -> None:
        b = self.bookings.get(rep.corridor)
        if b is None or rep.request_id != b.request_id:
            return  # a stale answer (a released booking, a resent request already answered)
        if rep.status == GRANTED:
            if b.granted_end is None:  # a first grant: progress towards the entry is measured from now
                b.progress_at = t
            # a robot of my direction left the corridor: the queue I wait in moves, which is progress (else a
            # robot behind a long convoy hands over a corridor its own direction still holds)
            b.progress_at = max(b.progress_at, min(rep.queue_moved, t))
            b.state, b.start, b.end, b.granted_end = BookingState.GRANTED, rep.start, rep.end, rep.end
            self.grants += 1
        elif b.op == EXTEND and b.granted_end is not None:
            # an extension refused: the old lease stands (the service keeps it); a robot already inside goes
            # on, one still outside gives it up at the lease's end; try again after a while
            self.denials += 1
            b.state, b.end, b.sent_at = BookingState.GRANTED, b.granted_end, t
        elif b.entered or self.corridors[rep.corridor].contains(*self._xy):
            # already inside (its lease lapsed on the way): a robot in a corridor goes on through it
            self.denials += 1
            b.state, b.sent_at = BookingState.GRANTED, t
            b.entered = True
            b.granted_end = b.granted_end if b.granted_end is not None else t
        elif rep.status in (DENIED, ERROR):
            # Case 3: the corridor is an obstacle until the holder's booking ends; replan around it
            self.denials += 1
            until = rep.until if rep.status == DENIED else t + self.params.error_block
            self.blocked_until[rep.corridor] = max(until, t) + self.params.block_margin
            self.blocked_by[rep.corridor] = rep.holder if rep.status == DENIED and rep.holder >= 0 else None
            del self.bookings[rep.corridor]
            out.blocked_changed = True

    def release_all(self, t: float) -> list[ReservationRequest]:
        """Release every booking (the robot arrived or is shutting down)."""
        reqs = [self._request(t, RELEASE, b.corridor, b.direction, t, t) for b in self.bookings.values()]
        self.bookings.clear()
        return reqs
