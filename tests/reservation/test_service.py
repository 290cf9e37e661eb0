"""The reservation service over real Zenoh sessions on loopback."""

import json
import threading
import time

import pytest
import zenoh

from voronav.reservation.service import serve
from voronav.tools.orchestrator import open_router
from voronav.world.bus import zenoh_config
from voronav.world.keys import Keys
from voronav.world.messages import (
    BACKWARD,
    BOOK,
    DENIED,
    ERROR,
    FORWARD,
    GRANTED,
    ReplyBatch,
    RequestBatch,
    ReservationReply,
    ReservationRequest,
    RunInfo,
    RunMode,
    decode,
    encode,
)
from voronav.world.scenario import load_scenario, scenario_to_dict


def _wait(pred, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)  # polling a remote state, bounded by timeout
    return False


@pytest.fixture
def service():
    router, endpoint = open_router()
    keys = Keys("svc-test")
    info = RunInfo(run=keys.run, scenario=scenario_to_dict(load_scenario("env1", agents=2)),
                   mode=RunMode.LOCKSTEP, cell_size=12.0, subscribe_radius=6.7).to_json()
    q = router.declare_queryable(keys.scenario, lambda query: query.reply(keys.scenario, info))
    stop = threading.Event()
    logs = []
    th = threading.Thread(target=serve, args=(keys.run, endpoint), kwargs={"stop": stop, "log": logs.append},
                          daemon=True)
    th.start()
    assert _wait(lambda: len(list(router.liveliness().get(keys.alive_service, timeout=1.0))) > 0, 60)
    yield router, endpoint, keys
    stop.set()
    th.join(timeout=10)
    assert not th.is_alive()
    q.undeclare()
    router.close()


def _ask(session, keys, msg):
    replies = list(session.get(keys.reservation, payload=encode(msg), timeout=5.0))
    assert len(replies) == 1
    return replies[0]


def _state(session, keys, corridor="*"):
    key = keys.all_corridors if corridor == "*" else keys.corridor(corridor)
    return [json.loads(bytes(r.ok.payload)) for r in session.get(key, timeout=5.0) if r.ok is not None]


def test_book_deny_state_and_errors(service):
    router, _, keys = service
    ok = decode(bytes(_ask(router, keys, ReservationRequest(1, 1, 0.0, "a", BOOK, 0, FORWARD, 0.0, 10.0)).ok
                      .payload), ReservationReply)
    assert ok.status == GRANTED
    no = decode(bytes(_ask(router, keys, ReservationRequest(2, 1, 0.0, "b", BOOK, 0, BACKWARD, 5.0, 8.0)).ok
                      .payload), ReservationReply)
    assert no.status == DENIED and no.holder == 1 and no.holder_direction == FORWARD and no.until == 10.0
    bad = decode(bytes(_ask(router, keys, ReservationRequest(2, 2, 0.0, "c", BOOK, 99, FORWARD, 0.0, 1.0)).ok
                       .payload), ReservationReply)
    assert bad.status == ERROR and "99" in bad.reason
    batch = decode(bytes(_ask(router, keys, RequestBatch(2.0, [
        ReservationRequest(3, 1, 2.0, "d", BOOK, 1, FORWARD, 2.0, 6.0),
        ReservationRequest(4, 1, 2.0, "e", BOOK, 1, FORWARD, 3.0, 7.0)])).ok.payload), ReplyBatch)
    assert [r.status for r in batch.replies] == [GRANTED, GRANTED] and batch.granted == 3
    states = _state(router, keys)
    assert len(states) == 5
    by_id = {s["corridor"]: s for s in states}
    assert by_id[0]["status"] == "reserved" and [h["robot"] for h in by_id[0]["holders"]] == [1]
    assert [h["robot"] for h in by_id[1]["holders"]] == [3, 4] and by_id[2]["status"] == "free"
    assert _state(router, keys, 0)[0]["direction"] == FORWARD
    err = _ask(router, keys, ReservationRequest(1, 1, 0.0, "a", BOOK, 0, FORWARD, 0.0, 10.0)).ok
    assert decode(bytes(err.payload)).status == GRANTED  # a resend gets the same answer
    for junk in (b"junk", encode(ReplyBatch(0.0, [], 0, 0, 0, []))):  # garbage; a message of the wrong type
        replies = list(router.get(keys.reservation, payload=junk, timeout=5.0))
        assert len(replies) == 1 and replies[0].err is not None
        assert "error" in json.loads(bytes(replies[0].err.payload))
    missing = list(router.get(keys.corridor(42), timeout=5.0))
    assert missing and missing[0].err is not None
    # nothing of that changed the table
    assert [h["robot"] for h in _state(router, keys, 0)[0]["holders"]] == [1]


def test_bookings_of_an_agent_whose_liveliness_is_gone_are_released(service):
    router, endpoint, keys = service
    robot = zenoh.open(zenoh_config(connect=endpoint))
    token = robot.liveliness().declare_token(keys.alive_agent(7))
    rep = decode(bytes(_ask(robot, keys, ReservationRequest(7, 1, 0.0, "x", BOOK, 3, FORWARD, 0.0, 50.0)).ok
                       .payload))
    assert rep.status == GRANTED
    assert [h["robot"] for h in _state(router, keys, 3)[0]["holders"]] == [7]
    token.undeclare()
    robot.close()
    assert _wait(lambda: _state(router, keys, 3)[0]["status"] == "free")
