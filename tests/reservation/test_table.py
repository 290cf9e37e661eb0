"""The corridor reservation table: the paper's three cases by hand, then random sequences against a model."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from voronav.reservation.table import Booking, ReservationError, ReservationInvariantError, ReservationTable
from voronav.world.errors import VoronavError
from voronav.world.messages import (
    BACKWARD,
    BOOK,
    DENIED,
    ERROR,
    EXTEND,
    FORWARD,
    GRANTED,
    RELEASE,
    RELEASED,
    ReservationReply,
    ReservationRequest,
)

_ids = iter(range(10**9))


def req(robot, op, corridor, direction, start, end, rid=None, t=0.0):
    """A request with a fresh id unless one is given."""
    rid = rid if rid is not None else f"r{next(_ids)}"
    return ReservationRequest(robot=robot, seq=0, t=t, request_id=rid,
                              op=op, corridor=corridor, direction=direction, start=start, end=end)


@pytest.fixture
def table():
    return ReservationTable([0, 1, 2], max_lease=50.0)


# ---------------------------------------------------------------- the paper's cases


def test_case1_unreserved_is_booked(table):
    rep = table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0, rid="a"), now=1.0)
    assert isinstance(rep, ReservationReply)
    assert (rep.status, rep.robot, rep.t, rep.request_id) == (GRANTED, 1, 1.0, "a")
    assert (rep.corridor, rep.direction, rep.start, rep.end) == (0, FORWARD, 2.0, 8.0)
    assert (rep.holder, rep.holder_direction, rep.until) == (-1, 0, 0.0)
    assert table.bookings() == [(0, 1, FORWARD, 2.0, 8.0)]
    assert table.booking(0, 1) == Booking(0, 1, FORWARD, 2.0, 8.0)
    table.check_invariant()


def test_case2_same_direction_second_robot_granted_and_extend_grows_end(table):
    assert table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0).status == GRANTED
    assert table.handle(req(2, BOOK, 0, FORWARD, 5.0, 12.0), 1.0).status == GRANTED
    rep = table.handle(req(1, EXTEND, 0, FORWARD, 3.0, 10.0), 2.0)
    assert rep.status == GRANTED
    assert (rep.start, rep.end) == (2.0, 10.0)  # start unchanged, end grown
    # an extend to an earlier end keeps the later one
    rep = table.handle(req(1, EXTEND, 0, FORWARD, 3.0, 9.0), 2.0)
    assert rep.status == GRANTED and (rep.start, rep.end) == (2.0, 10.0)
    assert table.bookings() == [(0, 1, FORWARD, 2.0, 10.0), (0, 2, FORWARD, 5.0, 12.0)]
    st_ = table.status(0, 3.0)
    assert (st_["status"], st_["direction"], st_["start"], st_["end"]) == ("reserved", FORWARD, 2.0, 12.0)


def test_case3_opposite_direction_denied_with_holder(table):
    table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    table.handle(req(2, BOOK, 0, FORWARD, 3.0, 11.0), 1.0)
    table.handle(req(4, BOOK, 0, FORWARD, 20.0, 30.0), 1.0)  # does not overlap [4, 9]
    before = table.bookings()
    rep = table.handle(req(3, BOOK, 0, BACKWARD, 4.0, 9.0, rid="x"), 1.5)
    assert rep.status == DENIED
    assert (rep.holder, rep.holder_direction, rep.until) == (2, FORWARD, 11.0)  # the latest-ending conflict
    assert (rep.robot, rep.corridor, rep.direction, rep.start, rep.end) == (3, 0, BACKWARD, 4.0, 9.0)
    assert "opposite" in rep.reason
    assert table.bookings() == before
    # other corridors are independent
    assert table.handle(req(3, BOOK, 1, BACKWARD, 4.0, 9.0), 1.5).status == GRANTED
    assert table.stats()["denied"] == 1


def test_denial_names_the_latest_holder_lowest_id_on_ties(table):
    table.handle(req(3, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    table.handle(req(2, BOOK, 0, FORWARD, 4.0, 8.0), 1.0)
    table.handle(req(1, BOOK, 0, FORWARD, 1.0, 3.0), 1.0)
    rep = table.handle(req(0, BOOK, 0, BACKWARD, 2.5, 5.0), 1.0)
    assert rep.status == DENIED and (rep.holder, rep.holder_direction, rep.until) == (2, FORWARD, 8.0)


def test_own_booking_never_conflicts_and_is_replaced(table):
    table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    rep = table.handle(req(1, BOOK, 0, BACKWARD, 3.0, 9.0), 1.0)
    assert rep.status == GRANTED and "replaces" in rep.reason
    assert table.bookings() == [(0, 1, BACKWARD, 3.0, 9.0)]


def test_a_reply_says_when_another_robot_of_its_direction_last_released_the_corridor(table):
    """The queue rule's input (agent/corridor_client.py): a robot queued behind robots going its way learns
    from its replies that they keep leaving the corridor; its own release and the other direction's do not
    count, nor does a release of nothing."""
    assert table.handle(req(1, BOOK, 0, FORWARD, 1.0, 20.0), 1.0).queue_moved == -1.0  # none yet
    table.handle(req(2, BOOK, 0, FORWARD, 1.0, 20.0), 1.0)
    table.handle(req(5, RELEASE, 0, FORWARD, 2.0, 2.0), 2.0)  # held nothing: no mark
    assert table.handle(req(2, EXTEND, 0, FORWARD, 1.0, 21.0), 3.0).queue_moved == -1.0
    table.handle(req(1, RELEASE, 0, FORWARD, 5.0, 5.0), 5.0)  # robot 1 came out
    assert table.handle(req(2, EXTEND, 0, FORWARD, 1.0, 25.0), 6.0).queue_moved == 5.0
    rep = table.handle(req(3, BOOK, 0, BACKWARD, 6.0, 40.0), 6.0)  # the other direction: not its queue
    assert rep.status == DENIED and rep.queue_moved == -1.0
    assert table.handle(req(3, BOOK, 1, FORWARD, 6.0, 40.0), 6.0).queue_moved == -1.0  # another corridor
    table.handle(req(2, RELEASE, 0, FORWARD, 7.0, 7.0), 7.0)
    assert table.handle(req(2, BOOK, 0, FORWARD, 8.0, 20.0), 8.0).queue_moved == -1.0  # its own release
    assert table.handle(req(4, BOOK, 0, FORWARD, 8.0, 20.0), 8.0).queue_moved == 7.0
    assert table.handle(req(4, BOOK, 9, FORWARD, 8.0, 20.0), 8.0).queue_moved == -1.0  # an error: nothing


def test_back_to_back_opposite_bookings_granted(table):
    assert table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0).status == GRANTED
    assert table.handle(req(2, BOOK, 0, BACKWARD, 8.5, 12.0), 1.0).status == GRANTED
    assert table.handle(req(3, BOOK, 0, BACKWARD, 0.0, 1.9), 1.0).status == GRANTED
    # touching endpoints overlap (closed intervals)
    rep = table.handle(req(4, BOOK, 0, BACKWARD, 8.0, 8.2), 1.0)
    assert rep.status == DENIED and (rep.holder, rep.until) == (1, 8.0)
    table.check_invariant()
    # the reservation's direction follows time
    assert table.status(0, 1.0)["direction"] == BACKWARD  # robot 3 active
    assert table.status(0, 2.0)["direction"] == FORWARD  # robot 1 active, robot 3 expired
    assert table.status(0, 8.2)["direction"] == BACKWARD  # between bookings: the next one upcoming


def test_extend_blocked_by_opposite_booking_keeps_old(table):
    table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    table.handle(req(2, BOOK, 0, BACKWARD, 10.0, 14.0), 1.0)
    rep = table.handle(req(1, EXTEND, 0, FORWARD, 2.0, 11.0), 1.0)
    assert rep.status == DENIED and (rep.holder, rep.holder_direction, rep.until) == (2, BACKWARD, 14.0)
    assert (rep.start, rep.end) == (2.0, 11.0)  # the request's times
    assert table.booking(0, 1) == Booking(0, 1, FORWARD, 2.0, 8.0)


def test_extend_without_booking_is_an_error(table):
    rep = table.handle(req(1, EXTEND, 0, FORWARD, 2.0, 8.0), 1.0)
    assert rep.status == ERROR and "no booking to extend" in rep.reason
    table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    rep = table.handle(req(1, EXTEND, 0, BACKWARD, 2.0, 9.0), 1.0)  # held in the other direction
    assert rep.status == ERROR and "no booking to extend" in rep.reason
    assert table.bookings() == [(0, 1, FORWARD, 2.0, 8.0)]


def test_a_robot_holding_a_corridor_longer_than_max_lease_still_renews_it_and_is_not_run_into(table):
    """A lease is measured from now when it is extended: a robot that has held a corridor for longer than
    max_lease (50 s here: a long queue through it) renews its lease while inside, so no opposite robot is granted
    the corridor under it. Measured from the booking's first start, the renewal was refused ("longer than
    max_lease") and the lease lapsed while the robot was inside."""
    assert table.handle(req(1, BOOK, 0, FORWARD, 2.0, 40.0), 1.0).status == GRANTED
    rep = table.handle(req(1, EXTEND, 0, FORWARD, 2.0, 60.0), 38.0)  # 58 s from its start, 22 from now
    assert rep.status == GRANTED and (rep.start, rep.end) == (2.0, 60.0)
    assert table.handle(req(2, BOOK, 0, BACKWARD, 61.0, 70.0), 59.0).status == GRANTED  # after it: granted
    table.handle(req(2, RELEASE, 0, BACKWARD, 0.0, 0.0), 59.0)
    rep = table.handle(req(2, BOOK, 0, BACKWARD, 59.5, 70.0), 59.0)
    assert rep.status == DENIED and (rep.holder, rep.until) == (1, 60.0)  # while it is inside: not granted
    # an extension reaching further than max_lease from now is still refused, naming the bound
    rep = table.handle(req(1, EXTEND, 0, FORWARD, 2.0, 59.0 + 51.0), 59.0)
    assert rep.status == ERROR and "max_lease" in rep.reason
    assert table.booking(0, 1) == Booking(0, 1, FORWARD, 2.0, 60.0)
    table.check_invariant()


def test_release_then_opposite_granted(table):
    table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    assert table.handle(req(2, BOOK, 0, BACKWARD, 3.0, 6.0), 1.0).status == DENIED
    rep = table.handle(req(1, RELEASE, 0, BACKWARD, 0.0, 0.0), 2.0)  # any direction releases
    assert rep.status == RELEASED and rep.reason == "released"
    assert table.bookings() == []
    assert table.handle(req(2, BOOK, 0, BACKWARD, 3.0, 6.0), 2.0).status == GRANTED
    rep = table.handle(req(1, RELEASE, 0, FORWARD, 0.0, 0.0), 2.0)
    assert rep.status == RELEASED and "nothing to release" in rep.reason
    assert table.stats()["released"] == 2


def test_expiry_frees_the_corridor(table):
    table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    table.handle(req(2, BOOK, 1, BACKWARD, 2.0, 20.0), 1.0)
    assert table.expire(8.0) == []  # end == now is still held
    assert table.expire(8.5) == [(0, 1)]
    assert table.bookings() == [(1, 2, BACKWARD, 2.0, 20.0)]
    assert table.handle(req(3, BOOK, 0, BACKWARD, 9.0, 12.0), 9.0).status == GRANTED
    assert table.stats()["expired"] == 1


def test_expiry_inside_handle(table):
    table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    # the lease has passed by the time the opposite request arrives, even though its interval reaches back
    rep = table.handle(req(2, BOOK, 0, BACKWARD, 5.0, 12.0), 9.0)
    assert rep.status == GRANTED
    assert table.bookings() == [(0, 2, BACKWARD, 5.0, 12.0)]


def test_release_robot(table):
    table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    table.handle(req(1, BOOK, 2, BACKWARD, 2.0, 30.0), 1.0)
    table.handle(req(1, BOOK, 1, BACKWARD, 2.0, 3.0), 1.0)
    table.handle(req(2, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    assert table.release_robot(1, 4.0) == [0, 2]  # corridor 1's booking had already expired
    assert table.bookings() == [(0, 2, FORWARD, 2.0, 8.0)]
    assert table.release_robot(1, 4.0) == []
    assert table.stats()["revoked"] == 2


def test_status_and_snapshot(table):
    assert table.status(0, 0.0) == {"corridor": 0, "status": "free", "direction": 0, "start": None,
                                    "end": None,
                                    "holders": []}
    table.handle(req(3, BOOK, 0, BACKWARD, 4.0, 9.0), 1.0)
    table.handle(req(1, BOOK, 0, BACKWARD, 2.0, 6.0), 1.0)
    s = table.status(0, 1.0)
    assert s == {
        "corridor": 0, "status": "reserved", "direction": BACKWARD, "start": 2.0, "end": 9.0,
        "holders": [{"robot": 1, "direction": BACKWARD, "start": 2.0, "end": 6.0},
                    {"robot": 3, "direction": BACKWARD, "start": 4.0, "end": 9.0}],
    }
    snap = table.snapshot(1.0)
    assert [x["corridor"] for x in snap] == [0, 1, 2]
    assert snap[0] == s and snap[1]["status"] == snap[2]["status"] == "free"
    json.dumps(snap)  # JSON-ready
    assert table.snapshot(9.5)[0]["status"] == "free"
    with pytest.raises(ReservationError, match="unknown corridor"):
        table.status(7, 1.0)


# ---------------------------------------------------------------- errors and idempotency

ERROR_CASES = [
    (dict(corridor=7), "unknown corridor"),
    (dict(corridor=True), "unknown corridor"),
    (dict(direction=0), "direction"),
    (dict(direction=2), "direction"),
    (dict(direction=True), "direction"),
    (dict(op="reserve"), "unknown op"),
    (dict(start=math.nan), "start"),
    (dict(end=math.inf), "end"),
    (dict(start=-1.0), "start"),
    (dict(start=6.0, end=5.0), "before start"),
    (dict(start=2.0, end=60.0), "max_lease"),
    (dict(start=0.5, end=1.0), "not after now"),
    (dict(op=EXTEND, start=0.5, end=1.0), "not after now"),
    (dict(request_id=""), "request_id"),
    (dict(robot=-1), "robot"),
]


@pytest.mark.parametrize("change,word", ERROR_CASES)
def test_errors_change_nothing_and_say_why(table, change, word):
    table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    table.handle(req(2, BOOK, 1, BACKWARD, 2.0, 8.0), 1.0)
    before = table.bookings()
    fields = dict(robot=2, op=BOOK, corridor=0, direction=FORWARD, start=2.0, end=8.0, request_id="e")
    fields.update(change)
    r = ReservationRequest(seq=0, t=1.0, **fields)
    rep = table.handle(r, 1.0)
    assert rep.status == ERROR
    assert word in rep.reason
    assert (rep.robot, rep.request_id, rep.t) == (r.robot, r.request_id, 1.0)
    assert table.bookings() == before
    assert table.stats()["errors"] == 1


def test_release_with_bad_fields_is_an_error_too(table):
    table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0), 1.0)
    rep = table.handle(req(1, RELEASE, 0, 0, 0.0, 0.0), 1.0)
    assert rep.status == ERROR and "direction" in rep.reason
    assert table.bookings() == [(0, 1, FORWARD, 2.0, 8.0)]


def test_repeated_request_id_returns_the_first_reply(table):
    first = table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0, rid="same"), 1.0)
    table.handle(req(1, RELEASE, 0, FORWARD, 0.0, 0.0), 1.5)
    table.handle(req(2, BOOK, 0, BACKWARD, 2.0, 8.0), 1.5)
    before = table.bookings()
    again = table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0, rid="same"), 3.0)
    assert again is first and again.status == GRANTED and again.t == 1.0
    assert table.bookings() == before == [(0, 2, BACKWARD, 2.0, 8.0)]
    # errors are remembered too
    e1 = table.handle(req(1, BOOK, 9, FORWARD, 2.0, 8.0, rid="bad"), 3.0)
    assert e1.status == ERROR
    assert table.handle(req(1, BOOK, 0, FORWARD, 2.0, 8.0, rid="bad"), 3.0) is e1
    # ids are scoped per robot: another robot's identical id is a different request
    other = table.handle(req(3, BOOK, 1, FORWARD, 4.0, 8.0, rid="same"), 3.0)
    assert other is not first and other.robot == 3 and other.status == GRANTED
    assert table.stats()["duplicates"] == 2


def test_remember_is_lru_bounded():
    t = ReservationTable([0], remember=2)
    a = t.handle(req(1, BOOK, 0, FORWARD, 1.0, 5.0, rid="a"), 0.0)
    t.handle(req(1, BOOK, 0, FORWARD, 1.0, 6.0, rid="b"), 0.0)
    assert t.handle(req(1, BOOK, 0, FORWARD, 1.0, 7.0, rid="a"), 0.0) is a  # refreshes "a"
    t.handle(req(1, BOOK, 0, FORWARD, 1.0, 8.0, rid="c"), 0.0)  # evicts "b"
    assert t.handle(req(1, BOOK, 0, FORWARD, 1.0, 5.0, rid="a"), 0.0) is a
    b2 = t.handle(req(1, BOOK, 0, FORWARD, 1.0, 9.0, rid="b"), 0.0)  # forgotten: handled afresh
    assert b2.end == 9.0 and t.bookings() == [(0, 1, FORWARD, 1.0, 9.0)]


def test_constructor_and_now_validation():
    with pytest.raises(ReservationError):
        ReservationTable([0, 0])
    with pytest.raises(ReservationError):
        ReservationTable([0, "a"])
    with pytest.raises(ReservationError):
        ReservationTable([0], max_lease=0.0)
    with pytest.raises(ReservationError):
        ReservationTable([0], remember=-1)
    t = ReservationTable([0])
    with pytest.raises(ReservationError, match="now"):
        t.handle(req(1, BOOK, 0, FORWARD, 1.0, 5.0), math.nan)
    assert issubclass(ReservationInvariantError, VoronavError)


def test_check_invariant_detects_a_corrupt_table():
    t = ReservationTable([0])
    t.handle(req(1, BOOK, 0, FORWARD, 1.0, 5.0), 0.0)
    t.check_invariant()
    t._bookings[0][2] = Booking(0, 2, BACKWARD, 5.0, 6.0)  # touches robot 1's end: overlap
    with pytest.raises(ReservationInvariantError, match="corridor 0"):
        t.check_invariant()


# ---------------------------------------------------------------- property-based, against a model

CORRIDORS = (0, 1, 2)
ROBOTS = (0, 1, 2, 3)
MAX_LEASE = 4.0
OFFSETS = [i * 0.5 for i in range(-2, 9)]  # a request's start relative to now, on a 0.5 s grid
LENGTHS = [0.5, 1.0, 2.0, 3.0, 3.5, 4.0, 4.0, 0.0]
# one way of making a well-formed request invalid (None, most of the time: leave it well formed)
CORRUPTIONS = [None] * 40 + [
    ("robot", -1), ("op", "bogus"), ("corridor", 5), ("direction", 0), ("direction", 2), ("start", -1.0),
    ("start", math.nan), ("end", math.inf), ("end", "before"), ("end", "too_long"), ("end", "past"),
    ("request_id", ""),
]

REQUEST = st.tuples(
    st.just("request"),
    st.sampled_from(ROBOTS),
    st.sampled_from((BOOK, BOOK, BOOK, BOOK, EXTEND, EXTEND, RELEASE)),
    st.sampled_from(CORRIDORS[:1] * 3 + CORRIDORS),  # corridor 0 is the busy one
    st.sampled_from((FORWARD, BACKWARD)),
    st.sampled_from(OFFSETS),
    st.sampled_from(LENGTHS),
    st.sampled_from(CORRUPTIONS),
    st.one_of(st.none(), st.none(), st.none(), st.integers(0, 99)),  # n: replay the n-th (robot, id) seen
    st.integers(0, 7),  # extend: which holder / booking to extend (when >= 6: the drawn robot and corridor)
    st.integers(0, 99),  # book, extend: aim at the n-th booking to provoke Cases 2, 3 (n % 5 == 4: don't)
)
ACTION = st.one_of(
    REQUEST,
    REQUEST,
    REQUEST,
    REQUEST,
    st.tuples(st.just("advance"), st.sampled_from([0.0, 0.5, 0.5, 1.0, 2.0])),
    st.tuples(st.just("expire")),
    st.tuples(st.just("release_robot"), st.sampled_from(ROBOTS)),
    st.tuples(st.just("status"), st.sampled_from(CORRIDORS)),
)


class Model:
    """An independent, naive statement of the rules: a dict (corridor, robot) -> (dir, start, end)."""

    def __init__(self):
        self.b = {}

    def expire(self, now):
        gone = sorted(k for k, (_, _, e) in self.b.items() if e < now)
        for k in gone:
            del self.b[k]
        return gone

    def conflicts(self, c, robot, d, s, e):
        return [(r, dd, ss, ee) for (cc, r), (dd, ss, ee) in self.b.items()
                if cc == c and r != robot and dd != d and ss <= e and s <= ee]

    def valid(self, r, now):
        ok_time = all(isinstance(x, float) and math.isfinite(x) and x >= 0 for x in (r.start, r.end))
        return (r.request_id != "" and r.robot >= 0 and r.op in (BOOK, EXTEND, RELEASE)
                and r.corridor in CORRIDORS
                and r.direction in (1, -1) and ok_time and r.end >= r.start
                and r.end - (max(r.start, now) if r.op == EXTEND else r.start) <= MAX_LEASE  # extensions: from now
                and (r.op == RELEASE or r.end > now))

    def apply(self, r, now):
        """(status, holder, until, start, end) the table should answer, applying the change."""
        self.expire(now)
        if not self.valid(r, now):
            return (ERROR, -1, 0.0, r.start, r.end)
        k = (r.corridor, r.robot)
        if r.op == RELEASE:
            self.b.pop(k, None)
            return (RELEASED, -1, 0.0, r.start, r.end)
        if r.op == EXTEND:
            if k not in self.b or self.b[k][0] != r.direction:
                return (ERROR, -1, 0.0, r.start, r.end)
            s, e = self.b[k][1], max(self.b[k][2], r.end)
        else:
            s, e = r.start, r.end
        cs = self.conflicts(r.corridor, r.robot, r.direction, s, e)
        if cs:
            until = max(c[3] for c in cs)
            holder = min(c[0] for c in cs if c[3] == until)
            return (DENIED, holder, until, r.start, r.end)
        self.b[k] = (r.direction, s, e)
        return (GRANTED, -1, 0.0, s, e)

    def bookings(self):
        return sorted((c, r, d, s, e) for (c, r), (d, s, e) in self.b.items())


class Harness:
    """Runs one action on the table and on the model and checks the table against the model and the rules."""

    def __init__(self):
        self.table = ReservationTable(CORRIDORS, max_lease=MAX_LEASE, remember=10_000)
        self.model = Model()
        self.now = 0.0
        self.seen = {}  # (robot, request_id) -> first reply, in order of first use
        self.fresh = 0

    def request(self, robot, op, corridor, direction, offset, length, corruption, replay, pick, aim):
        held = sorted((c, d, e) for (c, r), (d, _, e) in self.model.b.items() if r == robot)
        everyone = self.model.bookings()
        start = max(0.0, self.now + offset)
        if op == EXTEND and everyone and not held and pick < 6:  # mostly extend something somebody holds
            robot = everyone[pick % len(everyone)][1]
            held = sorted((c, d, e) for (c, r), (d, _, e) in self.model.b.items() if r == robot)
        if op == EXTEND and held and pick < 6:  # ... around its end
            corridor, direction, e = held[pick % len(held)]
            start = max(0.0, e - 1.0 + offset / 2)
            others = [b for b in everyone if b[0] == corridor and b[1] != robot and b[2] != direction]
            if others and aim % 5 != 4:  # reach to just before, at or past the start of another's booking
                start = max(0.0, others[aim % len(others)][3] + offset / 4 - length)
        elif op == BOOK and everyone and aim % 5 != 4:  # just before, into or after another's booking
            corridor, _, d, s, e = everyone[aim % len(everyone)]
            direction = -d if aim % 3 else d
            if aim % 4 == 0:  # exactly its interval: ties between holders, exact overlaps
                start, length = s, e - s
            elif aim % 4 == 1:  # overlapping its end, touching it or just after
                start = max(0.0, e - 1.0 + offset / 2)
            else:  # strictly after it: back-to-back bookings in turns
                start = e + 0.5 + offset / 4
        fields = dict(robot=robot, op=op, corridor=corridor, direction=direction, start=start,
                      end=start + length)
        if corruption is not None:
            name, value = corruption
            if value == "before":
                value = start - 0.5
            elif value == "too_long":
                value = start + MAX_LEASE + 0.5
            elif value == "past":
                fields["start"], value = max(0.0, self.now - 1.0), self.now
            fields[name] = value
        if self.seen and replay is not None:  # replay an id used before, with whatever new fields
            seen = list(self.seen)
            fields["robot"], fields["request_id"] = seen[replay % len(seen)]
        elif "request_id" not in fields:
            self.fresh += 1
            fields["request_id"] = f"id{self.fresh}"
        r = ReservationRequest(seq=self.fresh, t=self.now, **fields)
        robot, rid, corridor, direction = r.robot, r.request_id, r.corridor, r.direction
        start, end = r.start, r.end

        before = self.table.bookings()
        rep = self.table.handle(r, self.now)
        key = (robot, rid)
        if key in self.seen:  # a repeated id: the first reply again, and nothing changes
            assert rep is self.seen[key]
            assert self.table.bookings() == before
            return
        status, holder, until, s, e = self.model.apply(r, self.now)
        assert rep.status == status, (r, rep, status)
        echoed = (rep.robot, rep.t, rep.request_id, rep.corridor, rep.direction)
        assert echoed == (robot, self.now, rid, corridor, direction)
        assert (rep.holder, rep.until) == (holder, until), (r, rep)
        assert rep.start == s or (math.isnan(s) and math.isnan(rep.start))
        assert rep.end == e or (math.isnan(e) and math.isnan(rep.end))
        if status == DENIED:
            assert rep.holder_direction == -direction
        if status == ERROR:  # nothing but expiry may have happened
            assert rep.reason
            assert self.table.bookings() == [b for b in before if b[4] >= self.now]
        if status == GRANTED and op == BOOK:  # the robot now holds exactly what it asked for
            mine = [b for b in self.table.bookings() if b[0] == corridor and b[1] == robot]
            assert mine == [(corridor, robot, direction, start, end)]
        if rid:
            self.seen[key] = rep

    def advance(self, dt):
        self.now += dt

    def expire(self):
        assert self.table.expire(self.now) == self.model.expire(self.now)

    def release_robot(self, robot):
        self.model.expire(self.now)
        expected = sorted(c for (c, r) in self.model.b if r == robot)
        for c in expected:
            del self.model.b[(c, robot)]
        assert self.table.release_robot(robot, self.now) == expected

    def status(self, corridor):
        s = self.table.status(corridor, self.now)
        self.model.expire(self.now)
        mine = sorted((r, d, ss, ee) for (c, r), (d, ss, ee) in self.model.b.items() if c == corridor)
        assert [(h["robot"], h["direction"], h["start"], h["end"]) for h in s["holders"]] == mine
        if not mine:
            assert (s["status"], s["direction"]) == ("free", 0)
        else:
            assert (s["status"], s["start"], s["end"]) == ("reserved", min(m[2] for m in mine),
                                                         max(m[3] for m in mine))
            active = {d for _, d, ss, ee in mine if ss <= self.now <= ee}
            assert len(active) <= 1
            assert s["direction"] == (active.pop() if active else min(mine, key=lambda m: (m[2], m[0]))[1])

    def check(self):
        self.table.check_invariant()
        assert self.table.bookings() == self.model.bookings()


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(ACTION, min_size=30, max_size=90))
def test_random_sequences_keep_the_invariant_and_match_the_model(actions):
    h = Harness()
    for kind, *args in actions:
        getattr(h, kind)(*args)
        h.check()
