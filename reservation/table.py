"""The corridor reservation table: a pure, deterministic core (no sockets, no clocks, no globals).

The paper (Arul & Manocha, "Deadlock Reduction and Handling Narrow Passages") keeps one record per passageway,
``reserved = (status, direction, start time, end time)``, in a shared database, with three cases:

* Case 1, unreserved: the agent books the passageway from its estimated arrival to its estimated exit.
* Case 2, reserved in the same direction: the newcomer extends the reservation's end time.
* Case 3, reserved in the opposite direction: the request is denied and the agent replans elsewhere.

We make that exact by keeping one booking per (corridor, robot) as a lease ``(direction, start, end)`` in sim
seconds. The corridor's paper-style record is the union of its bookings (see :meth:`ReservationTable.status`).
THE invariant: never two bookings of one corridor in opposite directions whose closed intervals overlap.
A booking whose end has passed (``end < now``) expires; a robot whose liveliness is gone loses all of its
bookings (:meth:`ReservationTable.release_robot`).

Time is always passed in (``now``); iteration orders are sorted, so the table is deterministic.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import astuple, dataclass
from numbers import Real
from typing import Any

from voronav.world.errors import VoronavError
from voronav.world.messages import (
    BACKWARD,
    BOOK,
    DENIED,
    ERROR,
    EXTEND,
    FORWARD,
    GRANTED,
    OPS,
    RELEASED,
    ReservationReply,
    ReservationRequest,
)

DIRECTIONS = (FORWARD, BACKWARD)
_COUNTER = {GRANTED: "granted", DENIED: "denied", ERROR: "errors", RELEASED: "released"}


class ReservationError(VoronavError):
    """The table was misused by its caller: bad construction, unknown corridor, non-finite time."""


class ReservationInvariantError(ReservationError):
    """Two bookings of one corridor in opposite directions overlap in time (or the table is inconsistent)."""


@dataclass(frozen=True)
class Booking:
    """One robot's lease on one corridor: travel in ``direction`` during the closed interval [start, end]."""

    corridor: int
    robot: int
    direction: int
    start: float
    end: float

    def overlaps(self, start: float, end: float) -> bool:
        """True when [self.start, self.end] and the closed interval [start, end] share an instant."""
        return self.start <= end and start <= self.end


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_time(value: Any) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool) and math.isfinite(value) and value >= 0


def _check_now(now: Any) -> float:
    if isinstance(now, bool) or not isinstance(now, Real) or not math.isfinite(now):
        raise ReservationError(f"now must be a finite number, got {now!r}")
    return float(now)


class ReservationTable:
    """Per-corridor, per-robot direction leases with the paper's three cases and idempotent requests.

    ``corridor_ids`` are the passageways that exist; ``max_lease`` caps the length ``end - start`` of any one
    request; ``remember`` is how many recent (robot, request_id) keys are kept for idempotent replies.
    """

    def __init__(
        self, corridor_ids: Iterable[int], *, max_lease: float = 120.0, remember: int = 4096,
        robots: Iterable[int] | None = None
    ) -> None:
        """A table with no bookings over the given corridors; ReservationError on bad arguments. ``robots``: the
        run's robot ids (a request for any other robot is an ERROR reply); None accepts any id >= 0."""
        self.robots: frozenset[int] | None = None if robots is None else frozenset(int(r) for r in robots)
        ids = list(corridor_ids)
        for c in ids:
            if not _is_int(c):
                raise ReservationError(f"corridor ids must be integers, got {c!r}")
        if len(set(ids)) != len(ids):
            raise ReservationError(f"duplicate corridor ids in {sorted(ids)}")
        if isinstance(max_lease, bool) or not isinstance(max_lease, Real) or not math.isfinite(max_lease) \
                or max_lease <= 0:
            raise ReservationError(f"max_lease must be a positive finite number, got {max_lease!r}")
        if not _is_int(remember) or remember < 0:
            raise ReservationError(f"remember must be a non-negative integer, got {remember!r}")
        self.corridor_ids: tuple[int, ...] = tuple(sorted(ids))
        self.max_lease = float(max_lease)
        self.remember = remember
        self._bookings: dict[int, dict[int, Booking]] = {c: {} for c in self.corridor_ids}
        self._replies: OrderedDict[tuple[Any, str], ReservationReply] = OrderedDict()
        # (corridor, direction) -> (sim time, robot) of the last release of a booking in that direction
        self._released: dict[tuple[int, int], tuple[float, int]] = {}
        self._stats = {"granted": 0, "denied": 0, "errors": 0, "released": 0, "expired": 0,
                       "revoked": 0, "duplicates": 0}

    # ------------------------------------------------------------------ requests

    def handle(self, req: ReservationRequest, now: float) -> ReservationReply:
        """Answer one request at sim time ``now``.

        A (robot, request_id) seen among the last ``remember`` requests gets the very same reply object as the
        first time and changes nothing (not even expiry), whatever happened since. Otherwise expired bookings
        are dropped first, then the request is validated (ERROR with a reason, no state change) and applied:
        ``book`` (Case 1/2 grant, Case 3 denial), ``extend`` (grow the end of one's own booking), ``release``.
        """
        now = _check_now(now)
        key = self._key(req)
        if key is not None and key in self._replies:
            self._replies.move_to_end(key)
            self._stats["duplicates"] += 1
            return self._replies[key]
        self.expire(now)
        problem = self._validate(req, now)
        if problem:
            reply = self._reply(req, now, ERROR, reason=problem)
        elif req.op == BOOK:
            reply = self._book(req, now)
        elif req.op == EXTEND:
            reply = self._extend(req, now)
        else:
            reply = self._release(req, now)
        self._stats[_COUNTER[reply.status]] += 1
        if key is not None and self.remember > 0:
            self._replies[key] = reply
            while len(self._replies) > self.remember:
                self._replies.popitem(last=False)
        return reply

    @staticmethod
    def _key(req: ReservationRequest) -> tuple[Any, str] | None:
        rid = getattr(req, "request_id", None)
        robot = getattr(req, "robot", None)
        if not isinstance(rid, str) or not rid:
            return None
        try:
            hash(robot)
        except TypeError:
            return None
        return (robot, rid)

    def _validate(self, req: ReservationRequest, now: float) -> str:
        """'' when the request is well formed, else what is wrong with it."""
        if not isinstance(req.request_id, str) or not req.request_id:
            return "empty request_id"
        if not _is_int(req.robot) or req.robot < 0:
            return f"bad robot id {req.robot!r} (must be an integer >= 0)"
        if self.robots is not None and req.robot not in self.robots:
            return f"robot {req.robot} is not in this run"
        if req.op not in OPS:
            return f"unknown op {req.op!r} (expected one of {', '.join(OPS)})"
        if not _is_int(req.corridor) or req.corridor not in self._bookings:
            return f"unknown corridor {req.corridor!r}"
        if not _is_int(req.direction) or req.direction not in DIRECTIONS:
            return f"bad direction {req.direction!r} (must be {FORWARD} or {BACKWARD})"
        for name in ("start", "end"):
            value = getattr(req, name)
            if not _is_time(value):
                return f"bad {name} time {value!r} (must be finite and >= 0)"
        if req.end < req.start:
            return f"end {req.end} is before start {req.start}"
        # a lease is measured from when it starts, or, for an extension, from now: a robot that has held a
        # corridor for longer than max_lease (a long queue through it) may still renew its lease while inside;
        # measured from the booking's first start its extension was refused and the lease lapsed under it
        since = max(req.start, now) if req.op == EXTEND else req.start
        if req.end - since > self.max_lease:
            return f"lease {req.end - since:g} s is longer than max_lease {self.max_lease:g} s"
        if req.op in (BOOK, EXTEND) and req.end <= now:
            return f"end {req.end} is not after now {now}"
        return ""

    def _reply(self, req: ReservationRequest, now: float, status: str, *, start: float | None = None,
               end: float | None = None, reason: str = "", conflicts: list[Booking] | None = None
               ) -> ReservationReply:
        holder, holder_direction, until = -1, 0, 0.0
        moved, by = (-1.0, -1) if status == ERROR else self._released.get((req.corridor, req.direction), (-1.0, -1))
        if by == req.robot:
            moved = -1.0  # its own release says nothing about the queue it waits in
        if conflicts:
            latest = max(conflicts, key=lambda b: (b.end, -b.robot))  # latest end, lowest robot id on ties
            holder, holder_direction, until = latest.robot, latest.direction, latest.end
        return ReservationReply(
            robot=req.robot, t=now, request_id=req.request_id, status=status, corridor=req.corridor,
            direction=req.direction, start=req.start if start is None else start,
            end=req.end if end is None else end, holder=holder, holder_direction=holder_direction,
            until=until, reason=reason, queue_moved=moved)

    def _conflicts(
        self, corridor: int, robot: int, direction: int, start: float, end: float
    ) -> list[Booking]:
        """Bookings of ``corridor`` by other robots, in the other direction, overlapping [start, end]."""
        return [b for r, b in sorted(self._bookings[corridor].items())
                if r != robot and b.direction != direction and b.overlaps(start, end)]

    def _book(self, req: ReservationRequest, now: float) -> ReservationReply:
        conflicts = self._conflicts(req.corridor, req.robot, req.direction, req.start, req.end)
        if conflicts:
            return self._reply(req, now, DENIED, conflicts=conflicts,
                               reason=f"corridor {req.corridor} reserved in the opposite direction")
        booking = Booking(req.corridor, req.robot, req.direction, float(req.start), float(req.end))
        previous = self._bookings[req.corridor].get(req.robot)
        self._bookings[req.corridor][req.robot] = booking
        reason = "booked" if previous is None else "booked (replaces the previous booking)"
        return self._reply(req, now, GRANTED, start=booking.start, end=booking.end, reason=reason)

    def _extend(self, req: ReservationRequest, now: float) -> ReservationReply:
        old = self._bookings[req.corridor].get(req.robot)
        if old is None or old.direction != req.direction:
            why = "" if old is None else f" (robot holds it in direction {old.direction})"
            return self._reply(req, now, ERROR, reason=f"no booking to extend{why}")
        new_end = max(old.end, float(req.end))
        conflicts = self._conflicts(req.corridor, req.robot, req.direction, old.start, new_end)
        if conflicts:
            return self._reply(req, now, DENIED, conflicts=conflicts,
                               reason=f"extension overlaps a reservation of corridor {req.corridor} "
                                      f"in the opposite direction")
        booking = Booking(old.corridor, old.robot, old.direction, old.start, new_end)
        self._bookings[req.corridor][req.robot] = booking
        reason = "extended" if new_end > old.end else "already booked until then"
        return self._reply(req, now, GRANTED, start=booking.start, end=booking.end, reason=reason)

    def _release(self, req: ReservationRequest, now: float) -> ReservationReply:
        old = self._bookings[req.corridor].pop(req.robot, None)
        if old is not None:
            self._released[(req.corridor, old.direction)] = (now, req.robot)
        reason = "released" if old is not None else "nothing to release: robot held no booking"
        return self._reply(req, now, RELEASED, reason=reason)

    # ------------------------------------------------------------------ maintenance

    def expire(self, now: float) -> list[tuple[int, int]]:
        """Drop every booking whose end is before ``now``; the (corridor, robot) pairs dropped, sorted."""
        now = _check_now(now)
        dropped = []
        for c in self.corridor_ids:
            held = self._bookings[c]
            for r in sorted(held):
                if held[r].end < now:
                    del held[r]
                    dropped.append((c, r))
        self._stats["expired"] += len(dropped)
        return dropped

    def release_robot(self, robot: int, now: float) -> list[int]:
        """Drop every booking of ``robot`` (its liveliness is gone); the corridors it held, sorted.

        Expired bookings are dropped first, so the corridors returned are the ones it still held at ``now``.
        """
        self.expire(now)
        freed = [c for c in self.corridor_ids if self._bookings[c].pop(robot, None) is not None]
        self._stats["revoked"] += len(freed)
        return freed

    # ------------------------------------------------------------------ queries

    def stats(self) -> dict[str, int]:
        """Counters: replies granted / denied / errors / released, bookings expired / revoked (release_robot),
        and repeated requests answered from memory (duplicates)."""
        return dict(self._stats)

    def booking(self, corridor: int, robot: int) -> Booking | None:
        """The booking ``robot`` holds on ``corridor``, or None (no expiry is applied)."""
        return self._bookings.get(corridor, {}).get(robot)

    def bookings(self) -> list[tuple[int, int, int, float, float]]:
        """Every booking as (corridor, robot, direction, start, end), sorted (no expiry is applied)."""
        return sorted(astuple(b) for held in self._bookings.values() for b in held.values())

    def status(self, corridor: int, now: float) -> dict[str, Any]:
        """JSON-ready state of one corridor at ``now`` (after expiry): the paper's (status, direction, start,
        end).

        ``{"corridor", "status": "free"|"reserved", "direction": 1|-1|0, "start", "end", "holders": [...]}``:
        ``start``/``end`` are the earliest start and latest end of its bookings (None when free);
        ``direction`` is that of the bookings active at ``now``, else of the earliest upcoming one, 0 when
        free; ``holders`` lists {"robot", "direction", "start", "end"} sorted by robot.
        ReservationError for an unknown corridor.
        """
        if not _is_int(corridor) or corridor not in self._bookings:
            raise ReservationError(f"unknown corridor {corridor!r}")
        self.expire(now)
        return self._status(corridor, float(now))

    def _status(self, corridor: int, now: float) -> dict[str, Any]:
        held = [self._bookings[corridor][r] for r in sorted(self._bookings[corridor])]
        if not held:
            return {"corridor": corridor, "status": "free", "direction": 0, "start": None, "end": None,
                    "holders": []}
        active = [b for b in held if b.start <= now <= b.end]
        lead = active[0] if active else min(held, key=lambda b: (b.start, b.robot))
        return {
            "corridor": corridor,
            "status": "reserved",
            "direction": lead.direction,
            "start": min(b.start for b in held),
            "end": max(b.end for b in held),
            "holders": [{"robot": b.robot, "direction": b.direction, "start": b.start, "end": b.end}
                        for b in held],
        }

    def snapshot(self, now: float) -> list[dict[str, Any]]:
        """:meth:`status` of every corridor at ``now``, sorted by corridor id."""
        self.expire(now)
        now = float(now)
        return [self._status(c, now) for c in self.corridor_ids]

    def check_invariant(self) -> None:
        """Raise ReservationInvariantError if two bookings of one corridor in opposite directions overlap in
        time (or a booking is malformed: filed under the wrong key, bad direction, end before start)."""
        for c in self.corridor_ids:
            held = [self._bookings[c][r] for r in sorted(self._bookings[c])]
            for r, b in zip(sorted(self._bookings[c]), held):
                if b.corridor != c or b.robot != r or b.direction not in DIRECTIONS or not b.start <= b.end:
                    raise ReservationInvariantError(
                        f"malformed booking {b} filed under corridor {c}, robot {r}")
            for i, a in enumerate(held):
                for b in held[i + 1:]:
                    if a.direction != b.direction and a.overlaps(b.start, b.end):
                        raise ReservationInvariantError(
                            f"corridor {c}: robot {a.robot} [{a.start}, {a.end}] dir {a.direction} overlaps "
                            f"robot {b.robot} [{b.start}, {b.end}] dir {b.direction}")
