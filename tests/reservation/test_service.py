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
    Progress,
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


class Service:
    """The service in a thread of the test process, on a router of its own (robots 0..7 in the run)."""

    def __init__(self, journal=None) -> None:
        self.router, self.endpoint = open_router()
        self.keys = Keys("svc-test")
        info = RunInfo(run=self.keys.run, scenario=scenario_to_dict(load_scenario("env1", agents=8)),
                       mode=RunMode.LOCKSTEP, cell_size=12.0, subscribe_radius=6.7).to_json()
        self.q = self.router.declare_queryable(self.keys.scenario, lambda query: query.reply(self.keys.scenario, info))
        self.journal = journal
        self.logs: list[str] = []
        self.start()

    def start(self) -> None:
        self.stop = threading.Event()
        self.th = threading.Thread(target=serve, args=(self.keys.run, self.endpoint), daemon=True,
                                   kwargs={"stop": self.stop, "log": self.logs.append, "journal": self.journal})
        self.th.start()
        assert _wait(lambda: len(list(self.router.liveliness().get(self.keys.alive_service, timeout=1.0))) > 0, 60)

    def halt(self) -> None:
        self.stop.set()
        self.th.join(timeout=10)
        assert not self.th.is_alive()
        assert _wait(lambda: not list(self.router.liveliness().get(self.keys.alive_service, timeout=1.0)))

    def close(self) -> None:
        self.halt()
        self.q.undeclare()
        self.router.close()


@pytest.fixture
def service():
    svc = Service()
    yield svc.router, svc.endpoint, svc.keys
    svc.close()


def _ask(session, keys, msg):
    replies = list(session.get(keys.reservation, payload=encode(msg), timeout=5.0))
    assert len(replies) == 1
    return replies[0]


def _state(session, keys, corridor="*"):
    key = keys.all_corridors if corridor == "*" else keys.corridor(corridor)
    return sorted((json.loads(bytes(r.ok.payload)) for r in session.get(key, timeout=5.0) if r.ok is not None),
                  key=lambda st: st["corridor"])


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


def _batch(session, keys, t, *reqs):
    reply = _ask(session, keys, RequestBatch(t, list(reqs)))
    return reply.err, (decode(bytes(reply.ok.payload), ReplyBatch) if reply.ok is not None else None)


def test_robots_outside_the_run_and_clocks_that_jump_are_refused(service):
    router, _, keys = service
    _, out = _batch(router, keys, 1.0, ReservationRequest(999, 1, 1.0, "f", BOOK, 0, FORWARD, 1.0, 9.0),
                    ReservationRequest(1, 1, 1.0, "g", BOOK, 1, FORWARD, 1.0, 9.0))
    assert out.replies[0].status == ERROR and "not in this run" in out.replies[0].reason
    assert out.replies[1].status == GRANTED
    # a batch far ahead of the world's clock would expire every booking at once: refused whole
    err, out = _batch(router, keys, 1e9, ReservationRequest(2, 1, 1e9, "h", BOOK, 2, FORWARD, 1e9, 1e9 + 5))
    assert out is None and "ahead of the world's clock" in json.loads(bytes(err.payload))["error"]
    err, out = _batch(router, keys, 0.5, ReservationRequest(2, 2, 0.5, "i", BOOK, 2, FORWARD, 0.5, 5.0))
    assert out is None and "before the service's" in json.loads(bytes(err.payload))["error"]
    state = {s["corridor"]: s for s in _state(router, keys)}
    assert [h["robot"] for h in state[1]["holders"]] == [1] and state[0]["status"] == "free"
    assert state[2]["status"] == "free" and state[1]["t"] == 1.0  # the clock did not move


def test_a_result_that_is_not_this_runs_summary_does_not_end_the_service(service):
    router, _, keys = service
    for junk in (b"x", json.dumps({"ok": True, "run": "another-run"}).encode(), b"{}"):
        router.put(keys.result, junk)
    # a barrier instead of a fixed wait: a progress put after them, on the same session, reaches the service
    # after them; once a batch at its time is no longer refused as ahead of the world, the service has seen all
    router.put(keys.progress, encode(Progress(1000, 100.0, 10, 0, 0, 10, 0)))
    assert _wait(lambda: _batch(router, keys, 100.0)[1] is not None), \
        "the service never saw the progress put after the results"
    assert list(router.liveliness().get(keys.alive_service, timeout=1.0))
    ok = decode(bytes(_ask(router, keys, ReservationRequest(1, 9, 100.0, "z", BOOK, 4, FORWARD, 100.0, 103.0)).ok
                      .payload), ReservationReply)
    assert ok.status == GRANTED


def test_a_restarted_service_recovers_exactly_its_journal(tmp_path):
    journal = tmp_path / "reservation.journal"
    svc = Service(journal=str(journal))
    try:
        router, keys = svc.router, svc.keys
        _, first = _batch(router, keys, 1.0, ReservationRequest(1, 1, 1.0, "a", BOOK, 0, FORWARD, 1.0, 30.0),
                          ReservationRequest(2, 1, 1.0, "b", BOOK, 1, BACKWARD, 1.0, 30.0))
        _, second = _batch(router, keys, 2.0, ReservationRequest(3, 1, 2.0, "c", BOOK, 0, BACKWARD, 2.0, 20.0))
        assert [r.status for r in first.replies + second.replies] == [GRANTED, GRANTED, DENIED]
        before = _state(router, keys)
        svc.halt()  # a kill -9 loses no more: each record is fsynced before its reply
        svc.start()
        assert any("recovered 2 journal records" in line for line in svc.logs)
        assert _state(router, keys) == before
        # a grant the dead service gave still holds: the other direction is denied, and a resend of an old
        # request gets its old answer (the remembered replies came back too)
        _, again = _batch(router, keys, 3.0, ReservationRequest(4, 1, 3.0, "d", BOOK, 1, FORWARD, 3.0, 9.0),
                          ReservationRequest(1, 1, 1.0, "a", BOOK, 0, FORWARD, 1.0, 30.0))
        assert again.replies[0].status == DENIED and again.replies[0].holder == 2
        assert again.replies[1] == first.replies[0]
    finally:
        svc.close()
    from voronav.reservation.journal import replay

    rec = replay(journal, list(range(5)), robots=range(8))
    assert rec.records == 3 and not rec.torn and rec.now == 3.0
    assert rec.table.status(1, 3.0)["holders"][0]["robot"] == 2 and rec.table.status(0, 3.0)["direction"] == FORWARD
