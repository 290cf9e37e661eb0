"""The reservation journal (pure): replay rebuilds the table exactly; a torn tail is dropped; damage is named."""

import pytest

from voronav.reservation.batch import handle_batch
from voronav.reservation.journal import Journal, JournalError, read_records, replay
from voronav.reservation.table import ReservationTable
from voronav.world.messages import BACKWARD, BOOK, FORWARD, RELEASE, RequestBatch, ReservationRequest, encode


def _req(robot, rid, op, corridor, direction, start, end, t):
    return ReservationRequest(robot, 1, t, rid, op, corridor, direction, start, end)


BATCHES = [RequestBatch(1.0, [_req(1, "a", BOOK, 0, FORWARD, 1.0, 20.0, 1.0),
                              _req(2, "b", BOOK, 0, BACKWARD, 1.0, 20.0, 1.0)]),
           RequestBatch(4.0, [_req(1, "c", RELEASE, 0, FORWARD, 4.0, 4.0, 4.0),
                              _req(2, "d", BOOK, 0, BACKWARD, 4.0, 30.0, 4.0)])]


def test_replay_rebuilds_the_table_the_records_made(tmp_path):
    path = tmp_path / "j"
    live = ReservationTable([0, 1])
    j = Journal(path)
    for b in BATCHES:
        j.append(["batch", encode(b)])
        handle_batch(live, b)
    j.append(["lost", 2, 5.0])
    live.release_robot(2, 5.0)
    j.close()
    rec = replay(path, [0, 1])
    assert rec.records == 3 and rec.now == 4.0 and not rec.torn and rec.released == [(2, [0])]
    assert rec.table.snapshot(6.0) == live.snapshot(6.0) and rec.table.stats() == live.stats()


def test_a_torn_last_record_is_dropped_and_cut_before_new_ones(tmp_path):
    path = tmp_path / "j"
    j = Journal(path)
    for b in BATCHES:
        j.append(["batch", encode(b)])
    j.close()
    whole = path.read_bytes()
    path.write_bytes(whole[:-3])  # the crash came in the middle of writing the second record
    records, _, torn = read_records(path)
    assert len(records) == 1 and torn
    j = Journal(path)  # reopened: the torn bytes go, the next record follows the whole one
    j.append(["lost", 1, 2.0])
    j.close()
    records, _, torn = read_records(path)
    assert [r[0] for r in records] == ["batch", "lost"] and not torn


def test_damage_in_the_middle_is_named(tmp_path):
    path = tmp_path / "j"
    j = Journal(path)
    j.append(["batch", encode(BATCHES[0])])
    j.append(["batch", encode(BATCHES[1])])
    j.close()
    data = bytearray(path.read_bytes())
    data[6] ^= 0xFF  # inside the first record's msgpack
    path.write_bytes(bytes(data))
    with pytest.raises(JournalError):
        replay(path, [0, 1])


def test_a_robot_lost_while_the_service_closes_changes_nothing(tmp_path):
    """A liveliness callback still in flight when the service closes its journal is ignored, not a crash (500
    robots dropping out at once once raised EBADF from the closed journal inside Zenoh's callback)."""
    import zenoh

    from voronav.reservation.service import ReservationService
    from voronav.world.keys import Keys

    keys = Keys("closing")
    path = tmp_path / "j.journal"
    service = ReservationService([0, 1], keys, robots=[0, 1], journal=str(path))

    class Lost:
        kind = zenoh.SampleKind.DELETE
        key_expr = keys.alive_agent(1)

    service.on_liveliness(Lost())
    assert read_records(path)[0] == [["run", "closing"], ["lost", 1, 0.0]]  # journalled while open
    service.close()
    service.on_liveliness(Lost())  # after close: nothing happens, nothing raises
    assert len(read_records(path)[0]) == 2


def test_a_journal_of_another_run_is_refused_and_one_of_this_run_recovered(tmp_path):
    """A journal names its run first; a service of another run refuses it with both names (a stale journal in a
    reused folder once replayed an earlier run's clock, and the new run's requests were all 'time backwards')."""
    from voronav.reservation.service import ReservationService
    from voronav.world.keys import Keys

    path = tmp_path / "reservation.journal"
    first = ReservationService([0], Keys("run-a"), robots=[1, 2], journal=str(path))
    first._apply(["batch", encode(BATCHES[0])])
    first.close()
    with pytest.raises(JournalError, match="journal of run 'run-a', not of run 'run-b'"):
        ReservationService([0], Keys("run-b"), robots=[1, 2], journal=str(path))
    again = ReservationService([0], Keys("run-a"), robots=[1, 2], journal=str(path))
    assert again.recovered == 1 and again.now == 1.0  # the header is no record of the table's
    again.close()
    assert read_records(path)[0][0] == ["run", "run-a"] and len(read_records(path)[0]) == 2
