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
