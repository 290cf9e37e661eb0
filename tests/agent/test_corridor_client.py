import numpy as np
import pytest
from shapely.geometry import box

from voronav.agent.corridor_client import CorridorClient, CorridorParams, path_crossings
from voronav.agent.planner import Path
from voronav.world.corridors import detect_corridors
from voronav.world.geometry import WorldMap
from voronav.world.messages import BACKWARD, BOOK, DENIED, EXTEND, FORWARD, GRANTED, RELEASE, ReservationReply

# one vertical 1 m corridor at x = 5 through a band y in [4, 8]
WORLD = WorldMap((0.0, 0.0, 10.0, 12.0), (box(0, 4, 4.5, 8), box(5.5, 4, 10, 8)))
CORRIDORS = detect_corridors(WORLD, 0.3)


def _down_path():
    y = np.arange(11.0, 0.99, -0.05)
    x = np.full_like(y, 5.0)
    s = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(y)))])
    return Path(np.array([0]), x, y, np.full_like(y, -np.pi / 2), s, s.copy())


def _reply(req, status, t, until=0.0, holder=-1):
    return ReservationReply(req.robot, t, req.request_id, status, req.corridor, req.direction, req.start, req.end,
                            holder, -req.direction if status == DENIED else 0, until, "")


def test_crossings_and_direction():
    assert len(CORRIDORS) == 1
    path = _down_path()
    (cr,) = path_crossings(path, CORRIDORS)
    assert cr.corridor == CORRIDORS[0].id and cr.direction == BACKWARD  # ends run bottom to top
    assert 7.9 <= path.y[cr.entry_index] <= 8.05 and 3.95 <= path.y[cr.exit_index] <= 4.1
    up = Path(path.states, path.x[::-1], path.y[::-1], -path.theta, path.s, path.t)
    assert path_crossings(up, CORRIDORS)[0].direction == FORWARD


def test_book_hold_enter_extend_release():
    path = _down_path()
    c = CorridorClient(7, CORRIDORS, CorridorParams(reserve_distance=2.0, standoff=1.0, retry_after=1.0,
                                                    renew_before=2.0, margin=1.0, slack=1.0))
    # far from the entry: nothing to book, but the robot may not pass the stop point 1 m before the entry
    out = c.update(0.0, path, 1, 0, (5.0, 11.0), [])
    assert out.requests == [] and out.stop_index is not None and path.y[out.stop_index] >= 8.9
    # within reserve_distance: a booking request, with the estimated entry and exit times
    k = int(np.argmin(np.abs(path.y - 9.0)))
    out = c.update(2.0, path, 1, k, (5.0, float(path.y[k])), [])
    (req,) = out.requests
    assert req.op == BOOK and req.direction == BACKWARD and req.start == pytest.approx(3.0, abs=0.1)
    assert out.stop_index is not None  # no grant yet
    # no answer: the same request id again after retry_after
    again = c.update(3.1, path, 1, k, (5.0, float(path.y[k])), []).requests
    assert [r.request_id for r in again] == [req.request_id]
    out = c.update(3.2, path, 1, k, (5.0, float(path.y[k])), [_reply(req, GRANTED, 3.2)])
    assert out.stop_index is None and c.holds(req.corridor)
    # inside, lease about to end: extend
    k_in = int(np.argmin(np.abs(path.y - 6.0)))
    out = c.update(req.end - 1.5, path, 1, k_in, (5.0, 6.0), [])
    assert [r.op for r in out.requests] == [EXTEND]
    # out the other side: release
    k_out = int(np.argmin(np.abs(path.y - 2.0)))
    out = c.update(req.end, path, 1, k_out, (5.0, 2.0), [])
    assert RELEASE in [r.op for r in out.requests] and not c.bookings


def test_denial_blocks_the_corridor_until_the_holder_is_done():
    path = _down_path()
    c = CorridorClient(3, CORRIDORS, CorridorParams(reserve_distance=4.0, block_margin=1.0))
    k = int(np.argmin(np.abs(path.y - 9.0)))
    (req,) = c.update(0.0, path, 1, k, (5.0, 9.0), []).requests
    out = c.update(0.5, path, 1, k, (5.0, 9.0), [_reply(req, DENIED, 0.5, until=20.0, holder=1)])
    assert out.blocked_changed and c.blocked() == (req.corridor,)
    assert out.stop_index is not None  # still may not enter
    assert c.update(5.0, path, 1, k, (5.0, 9.0), []).requests == []  # no new booking while blocked
    out = c.update(21.5, path, 1, k, (5.0, 9.0), [])
    assert out.blocked_changed and c.blocked() == ()
    assert [r.op for r in out.requests] == [BOOK]  # tries again once the holder is done


# ------------------------------------------------------------------------------------------- against the table
from hypothesis import event, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule  # noqa: E402

from voronav.reservation.table import ReservationTable  # noqa: E402
from voronav.world.messages import ERROR, ReservationRequest  # noqa: E402


class ClientAgainstTable(RuleBasedStateMachine):
    """One robot drives down through the corridor with its client, over a lossy link to a real reservation
    table that another robot books too. Whatever the losses, delays and the other robot do, the client's view
    of its grants agrees with the table, and the robot enters only on a grant."""

    ME, OTHER = 7, 9

    def __init__(self) -> None:
        super().__init__()
        self.path = _down_path()
        self.client = CorridorClient(self.ME, CORRIDORS)
        self.table = ReservationTable([c.id for c in CORRIDORS])
        self.corridor = CORRIDORS[0]
        self.t = 0.0
        self.k = 0
        self.inbox: list[ReservationReply] = []  # replies on their way to the robot
        self.stop_index: int | None = None
        self.other_seq = 0

    def _xy(self):
        return (float(self.path.x[self.k]), float(self.path.y[self.k]))

    @rule(dt=st.sampled_from([0.1, 0.5, 2.0]), lose=st.booleans(), late=st.booleans(),
          speed=st.sampled_from([0.0, 0.5, 1.0]))
    def tick(self, dt, lose, late, speed):
        """The robot drives for ``dt`` as far as its last stop point lets it, never faster than the path's v_max
        (1 m/s); then time is up, the client runs on what arrived, and its requests reach the table unless
        lost."""
        was_inside = self.corridor.contains(*self._xy())
        held = self.client.holds(self.corridor.id)
        steps = int(round(speed * dt / 0.05))
        limit = self.path.x.size - 1 if self.stop_index is None else max(self.k, self.stop_index)
        self.k = min(self.k + steps, limit, self.path.x.size - 1)
        t_before, self.t = self.t, round(self.t + dt, 6)
        if self.corridor.contains(*self._xy()) and not was_inside:
            event("the robot entered the corridor")
            assert held, "entered the corridor without a grant"
            b = self.table.booking(self.corridor.id, self.ME)
            assert b is not None and b.direction == BACKWARD and b.start <= self.t and b.end >= t_before
        replies, self.inbox = (self.inbox, []) if not late else ([], self.inbox)
        out = self.client.update(self.t, self.path, 1, self.k, self._xy(), replies)
        for req in out.requests:
            assert req.robot == self.ME and req.start <= req.end and req.corridor == self.corridor.id
            assert req.direction in (FORWARD, BACKWARD)
            if not lose:
                self.inbox.append(self.table.handle(req, self.t))
        self.stop_index = out.stop_index

    @rule(direction=st.sampled_from([FORWARD, BACKWARD]), ahead=st.sampled_from([0.0, 3.0]),
          length=st.sampled_from([1.0, 10.0]))
    def other_books(self, direction, ahead, length):
        self.other_seq += 1
        req = ReservationRequest(self.OTHER, self.other_seq, self.t, f"o-{self.other_seq}", BOOK, self.corridor.id,
                                 direction, self.t + ahead, self.t + ahead + length)
        self.table.handle(req, self.t)

    @rule()
    def service_error(self):
        """The service could not be reached: every pending request of the robot is answered ERROR."""
        for b in list(self.client.bookings.values()):
            self.inbox.append(ReservationReply(self.ME, self.t, b.request_id, ERROR, b.corridor, b.direction,
                                               b.start, b.end, reason="reservation service unavailable"))

    @invariant()
    def grants_agree_with_the_table(self):
        self.table.check_invariant()
        for cid, b in self.client.bookings.items():
            if self.client.holds(cid) and not b.entered:
                held = self.table.booking(cid, self.ME)
                assert held is not None and held.direction == b.direction and held.end >= self.t, \
                    f"the client holds corridor {cid} until {b.granted_end}, the table has {held}"

    @invariant()
    def no_stop_point_inside_or_with_a_grant(self):
        inside = self.corridor.contains(*self._xy())
        if self.stop_index is not None and self.stop_index > self.k:
            assert not inside


TestClientAgainstTable = ClientAgainstTable.TestCase
TestClientAgainstTable.settings = settings(max_examples=200, stateful_step_count=40, deadline=None)


# ------------------------------------------------------------------------------------------- boxed-in holders
def _granted_at_mouth(c, path, t0=0.0):
    k = int(np.argmin(np.abs(path.y - 9.0)))  # 1 m before the entry
    (req,) = c.update(t0, path, 1, k, (5.0, 9.0), []).requests
    long = ReservationReply(req.robot, t0 + 0.5, req.request_id, GRANTED, req.corridor, req.direction, req.start,
                            req.start + 100.0)  # a long lease: only the lapse can end it here
    out = c.update(t0 + 0.5, path, 1, k, (5.0, 9.0), [long])
    assert out.stop_index is None and c.holds(req.corridor)
    return req, k


def test_a_holder_that_gets_no_nearer_the_entry_hands_the_corridor_over():
    path = _down_path()
    p = CorridorParams(lapse_after=15.0, handover=15.0)  # shorter than the default, for a short test
    c = CorridorClient(3, CORRIDORS, p)
    req, k = _granted_at_mouth(c, path)
    t = 1.0
    while t < 15.4:  # boxed in: it stands 1 m before the entry, holding the corridor
        out = c.update(t, path, 1, k, (5.0, 9.0), [])
        assert all(r.op != RELEASE for r in out.requests) and c.holds(req.corridor)
        t = round(t + 0.5, 1)
    out = c.update(16.5, path, 1, k, (5.0, 9.0), [])  # over 15 s of its slot without getting nearer: given up
    assert [r.op for r in out.requests] == [RELEASE] and not c.holds(req.corridor) and c.lapses == 1
    assert out.stop_index is not None  # and it may not go in without a grant
    assert c.update(25.0, path, 1, k, (5.0, 9.0), []).requests == []  # it leaves the corridor to others ...
    assert [r.op for r in c.update(32.0, path, 1, k, (5.0, 9.0), []).requests] == [BOOK]  # ... for 15 s


def test_a_holder_queued_behind_robots_of_its_direction_keeps_its_booking_while_they_come_out():
    """The queue rule: a robot standing at the mouth behind a convoy going its way gets no nearer the entry,
    but its replies say that robots of its direction keep releasing the corridor: that is progress, and it
    does not hand over a corridor its own direction holds. Once they stop coming out, it lapses as before."""
    path = _down_path()
    c = CorridorClient(3, CORRIDORS, CorridorParams(lapse_after=15.0, handover=15.0))
    k = int(np.argmin(np.abs(path.y - 9.0)))
    moved, replies, released_at = -1.0, [], None
    for t in np.arange(0.0, 70.0, 0.5):
        t = float(t)
        out = c.update(t, path, 1, k, (5.0, 9.0), replies)
        if any(r.op == RELEASE for r in out.requests):
            released_at = t
            break
        if t < 40.0:
            moved = t  # robots ahead come out until 40 s, then no more
        # the service grants every request a short lease (so the robot renews it every few seconds)
        replies = [ReservationReply(3, t, r.request_id, GRANTED, r.corridor, r.direction, r.start, t + 5.0,
                                    queue_moved=moved) for r in out.requests]
    assert c.lapses == 1 and released_at is not None
    assert 40.0 + 15.0 <= released_at <= 40.0 + 15.0 + 5.0  # 15 s after the queue last moved, not at 15 s


def test_a_holder_waiting_for_its_slot_or_driving_in_keeps_it():
    path = _down_path()
    c = CorridorClient(3, CORRIDORS, CorridorParams(lapse_after=15.0))
    k = int(np.argmin(np.abs(path.y - 9.0)))
    (req,) = c.update(0.0, path, 1, k, (5.0, 9.0), []).requests
    late = ReservationReply(3, 0.5, req.request_id, GRANTED, req.corridor, req.direction, 30.0, 60.0)
    c.update(0.5, path, 1, k, (5.0, 9.0), [late])  # granted from t = 30 s on (the other way is busy until then)
    for t in np.arange(1.0, 40.0, 0.5):  # waits for 29 s, then stands 10 s more: within lapse_after of its slot
        assert all(r.op != RELEASE for r in c.update(float(t), path, 1, k, (5.0, 9.0), []).requests)
    assert c.lapses == 0
    k2 = k
    for t in np.arange(40.0, 80.0, 1.0):  # creeping on (0.25 m a second): progress, never a lapse
        k2 = min(k2 + 5, len(path.y) - 1)
        c.update(float(t), path, 1, k2, (5.0, float(path.y[k2])), [])
    assert c.lapses == 0


# ------------------------------------------------------------------------------------------- chains of corridors
def _tee_world():
    """A 1 m aisle y in [5, 6] from x = 2 to 18 with a 1 m stem x in [9.5, 10.5] down to a room below y = 3:
    three corridors meeting in a T-junction at (10, 5.5)."""
    return WorldMap((0.0, 0.0, 20.0, 14.0), (box(2, 6, 18, 14), box(2, 3, 9.5, 5), box(10.5, 3, 18, 5)))


def _line(points, step=0.05):
    xs, ys = [points[0][0]], [points[0][1]]
    for (x0, y0), (x1, y1) in zip(points, points[1:]):
        n = max(1, int(round(np.hypot(x1 - x0, y1 - y0) / step)))
        xs += list(np.linspace(x0, x1, n + 1)[1:])
        ys += list(np.linspace(y0, y1, n + 1)[1:])
    x, y = np.array(xs), np.array(ys)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    return Path(np.array([0]), x, y, np.zeros_like(x), s, s.copy())


def test_a_path_through_a_junction_books_its_chain_as_one_and_ignores_the_branch_it_cuts_across():
    from voronav.agent.corridor_client import corridor_chains

    cs = detect_corridors(_tee_world(), 0.3)
    left = next(c for c in cs if c.centre[0] < 9 and c.centre[1] > 5)
    right = next(c for c in cs if c.centre[0] > 11)
    stem = next(c for c in cs if c.centre[1] < 5)
    path = _line([(0.5, 5.5), (19.5, 5.5)])  # straight along the aisle, across the stem's junction end
    crossings = path_crossings(path, cs)
    assert {cr.corridor: cr.along for cr in crossings} == {left.id: True, right.id: True, stem.id: False}
    (chain,) = corridor_chains(path, crossings, 1.0)
    assert [cr.corridor for cr in chain] == [left.id, right.id]
    c = CorridorClient(4, cs, CorridorParams(reserve_distance=3.0, standoff=1.0))
    out = c.update(0.0, path, 1, 0, (0.5, 5.5), [])
    assert sorted(r.corridor for r in out.requests) == sorted([left.id, right.id])  # both at once, not the stem
    assert all(r.op == BOOK for r in out.requests)
    left_req = next(r for r in out.requests if r.corridor == left.id)
    right_req = next(r for r in out.requests if r.corridor == right.id)
    out = c.update(0.5, path, 1, 0, (0.5, 5.5), [_reply(left_req, GRANTED, 0.5)])
    assert out.stop_index is not None and path.x[out.stop_index] < 2.0  # half the chain: it may not go in
    out = c.update(1.0, path, 1, 0, (0.5, 5.5), [_reply(right_req, GRANTED, 1.0)])
    assert out.stop_index is None  # the whole chain is its own


def test_a_chain_with_a_denied_corridor_is_not_entered():
    cs = detect_corridors(_tee_world(), 0.3)
    right = next(c for c in cs if c.centre[0] > 11)
    path = _line([(0.5, 5.5), (19.5, 5.5)])
    c = CorridorClient(4, cs, CorridorParams(reserve_distance=3.0, standoff=1.0))
    reqs = c.update(0.0, path, 1, 0, (0.5, 5.5), []).requests
    replies = [_reply(r, DENIED if r.corridor == right.id else GRANTED, 0.5, until=30.0, holder=8) for r in reqs]
    out = c.update(0.5, path, 1, 0, (0.5, 5.5), replies)
    assert out.blocked_changed and c.blocked() == (right.id,)
    assert out.stop_index is not None and path.x[out.stop_index] < 2.0  # the first half alone leads nowhere
    assert c.blocked_by[right.id] == 8


def test_a_robot_waiting_for_one_corridor_of_a_chain_holds_none_of_the_others():
    """Granted the left aisle, denied the right one of the same chain: it gives the left one up at once (held
    while it waits, it would keep the robots coming the other way out for nothing), books nothing of the chain
    while the denial lasts and books the whole chain again after it."""
    cs = detect_corridors(_tee_world(), 0.3)
    left = next(c for c in cs if c.centre[0] < 9 and c.centre[1] > 5)
    right = next(c for c in cs if c.centre[0] > 11)
    path = _line([(0.5, 5.5), (19.5, 5.5)])
    c = CorridorClient(4, cs, CorridorParams(reserve_distance=3.0, standoff=1.0, block_margin=1.0))
    reqs = c.update(0.0, path, 1, 0, (0.5, 5.5), []).requests
    replies = [_reply(r, DENIED if r.corridor == right.id else GRANTED, 0.5, until=10.0, holder=8) for r in reqs]
    out = c.update(0.5, path, 1, 0, (0.5, 5.5), replies)
    assert [(r.op, r.corridor) for r in out.requests] == [(RELEASE, left.id)]
    assert not c.holds(left.id) and c.bookings == {}
    for t in np.arange(1.0, 11.0, 0.5):  # the denial lasts until 10 + 1 s: nothing of the chain is booked
        out = c.update(float(t), path, 1, 0, (0.5, 5.5), [])
        assert out.requests == [] and out.stop_index is not None
    out = c.update(11.5, path, 1, 0, (0.5, 5.5), [])
    assert sorted((r.op, r.corridor) for r in out.requests) == sorted([(BOOK, left.id), (BOOK, right.id)])


# two one-cell doors 3 m apart along x = 5 (a 3 m room between them): y in [8, 9] and [5, 6]
ROOM = WorldMap((0.0, 0.0, 10.0, 14.0), (box(0, 8, 4.5, 9), box(5.5, 8, 10, 9), box(0, 5, 4.5, 6), box(5.5, 5, 10, 6)))


def test_corridors_are_booked_in_path_order_so_no_robot_holds_one_beyond_one_it_waits_for():
    """Robot 7 comes down through the upper door, then the lower one; both entries are within reserve_distance.
    It books the upper door only; the lower one once it holds the upper; and when the upper is lost again (its
    lease lapsed before the robot got there, a denial on re-booking) it gives the lower one up. Booking both at
    once, robots on both sides of the room each held the far door while they waited for the near one."""
    doors = detect_corridors(ROOM, 0.3)
    assert len(doors) == 2
    y = np.arange(11.0, 1.99, -0.05)
    s = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(y)))])
    path = Path(np.array([0]), np.full_like(y, 5.0), y, np.full_like(y, -np.pi / 2), s, s.copy())
    upper, lower = (cr.corridor for cr in path_crossings(path, doors))
    c = CorridorClient(7, doors, CorridorParams(reserve_distance=7.0, standoff=1.0))
    k = int(np.argmin(np.abs(path.y - 10.5)))
    out = c.update(0.0, path, 1, k, (5.0, 10.5), [])
    (req,) = out.requests
    assert req.op == BOOK and req.corridor == upper and path.y[out.stop_index] >= 9.9  # the near door only
    out = c.update(0.5, path, 1, k, (5.0, 10.5), [_reply(req, GRANTED, 0.5, until=req.end)])
    (nxt,) = out.requests
    assert nxt.op == BOOK and nxt.corridor == lower  # held the upper: now the lower
    out = c.update(0.6, path, 1, k, (5.0, 10.5), [_reply(nxt, GRANTED, 0.6, until=nxt.end)])
    assert out.stop_index is None and c.holds(upper) and c.holds(lower)
    # standing where it is until the upper lease lapses: it books the upper again, and gives up the lower door
    # (beyond one it no longer holds) in the same tick
    late = c.bookings[upper].end + 0.1
    out = c.update(late, path, 1, k, (5.0, 10.5), [])
    assert sorted((r.op, r.corridor) for r in out.requests) == sorted([(BOOK, upper), (RELEASE, lower)])
    assert not c.holds(lower) and path.y[out.stop_index] >= 9.9
    (again,) = [r for r in out.requests if r.op == BOOK]
    out = c.update(late + 0.1, path, 1, k, (5.0, 10.5), [_reply(again, DENIED, late + 0.1, until=late + 30)])
    assert out.requests == [] and c.blocked() == (upper,)  # denied: nothing booked beyond it
