import msgpack
import pytest

from voronav.world.messages import (
    BOOK,
    DENIED,
    FORWARD,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    Beacon,
    CellBatch,
    Command,
    CorridorHolder,
    CorridorState,
    MessageError,
    Progress,
    ReplyBatch,
    RequestBatch,
    ReservationReply,
    ReservationRequest,
    RobotState,
    StepReply,
    Tick,
    decode,
    decode_cell_batch_for,
    encode,
)

BEACON = Beacon(3, 7, 1.5, 2.0, 3.0, 0.5, 0.8, 0.1, 0.3, 2)
REQ = ReservationRequest(3, 8, 1.5, "3-8", BOOK, 2, FORWARD, 4.0, 9.0)
REP = ReservationReply(3, 1.6, "3-8", DENIED, 2, FORWARD, 4.0, 9.0, holder=5, holder_direction=-1, until=12.0)
STATE = RobotState(3, 1.5, 2.0, 3.0, 0.5, 0.8, 0.1)
EXAMPLES = [
    BEACON, STATE, Command(3, 7, 1.5, 0.8, -0.2), REQ, REP,
    Tick(3, 15, 1.5, STATE, [[0, 1], [1, 1]], 4, [REP]),
    StepReply(3, 15, 1.5, 0.8, 0.1, BEACON, [REQ], 31.5, 0.9, 4, 0, 5, 2, [[0.0, 1.0], [1.0, 2.0]],
              [[0.0, 0.0], [1.0, 0.0], [0.5, 1.0]], [1.0, 2.5]),
    CellBatch(15, 1.5, 0, 1, [BEACON], [[1, 4]]),
    RequestBatch(1.5, [REQ, REQ]),
    ReplyBatch(1.5, [REP], 3, 1, 0, [CorridorState(2, "reserved", 1, 0.5, 9.0, [CorridorHolder(4, 1, 0.5, 9.0)]),
                                     CorridorState(3, "free", 0, None, None, [])]),
    StepReply(3, 16, 1.6, 0.0, 0.0, BEACON, [], None, 0.5, 4, 1, 0, 2, [], [], [None, 2.5]),  # nothing measured
    Progress(15, 1.5, 10, 2, 0, 10, 0),
    CorridorHolder(4, 1, 0.5, 9.0),
    CorridorState(3, "free", 0, None, None, []),
]


def test_every_message_type_has_an_example():
    assert {type(m) for m in EXAMPLES} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: m.TAG)
def test_round_trip(msg):
    assert decode(encode(msg)) == msg
    assert decode(encode(msg), type(msg)) == msg


def test_wrong_expected_type_is_an_error():
    with pytest.raises(MessageError, match="expected a tick message, got 'beacon'"):
        decode(encode(BEACON), Tick)


@pytest.mark.parametrize("data, match", [
    (b"", "not msgpack"),
    (b"\xc1", "not msgpack"),
    (msgpack.packb({"a": 1}), "not a voronav message"),
    (msgpack.packb([PROTOCOL_VERSION + 1, "beacon"]), "protocol version"),
    (msgpack.packb([PROTOCOL_VERSION, "nope", 1]), "unknown message type 'nope'"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1, 2]), "beacon: expected 10 fields, got 2"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1, 2, "x", 0, 0, 0, 0, 0, 0, 0]), "beacon.t: expected a number"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1.5, 2, 0, 0, 0, 0, 0, 0, 0, 0]),
     "beacon.robot: expected an integer"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", True, 2, 0, 0, 0, 0, 0, 0, 0, 0]),
     "beacon.robot: expected an integer"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1, 2, float("nan"), 0, 0, 0, 0, 0, 0, 0]), "not a finite"),
])
def test_malformed_input_names_the_problem(data, match):
    with pytest.raises(MessageError, match=match):
        decode(data)


def test_nested_fields_are_checked_too():
    good = msgpack.unpackb(encode(EXAMPLES[5]))
    bad = list(good)
    bad[5] = [1, 2]  # state: a robot_state needs 7 fields
    with pytest.raises(MessageError, match="tick.state: expected 7 fields"):
        decode(msgpack.packb(bad))
    bad = list(good)
    bad[6] = [[0, "x"]]
    with pytest.raises(MessageError, match=r"tick.cells\[0\]\[1\]: expected an integer"):
        decode(msgpack.packb(bad))
    bad = list(good)
    bad[8] = "replies"
    with pytest.raises(MessageError, match="tick.replies: expected a list"):
        decode(msgpack.packb(bad))


def test_an_agent_decodes_only_the_beacons_addressed_to_it():
    other = Beacon(4, 1, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3)
    data = encode(CellBatch(15, 1.5, 2, -1, [BEACON, other], [[1, 4], [2]]))
    assert decode_cell_batch_for(data, 1) == (15, 2, -1, [BEACON])
    assert decode_cell_batch_for(data, 2) == (15, 2, -1, [other])
    assert decode_cell_batch_for(data, 9)[3] == []
    raw = msgpack.unpackb(data)
    raw[6][0][2] = "late"  # a broken beacon for robots 1 and 4
    bad = msgpack.packb(raw)
    assert decode_cell_batch_for(bad, 2)[3] == [other]
    with pytest.raises(MessageError, match=r"cell.beacons\[0\].t: expected a number"):
        decode_cell_batch_for(bad, 1)
    for junk in (b"", encode(BEACON), msgpack.packb([PROTOCOL_VERSION, "cell", 1, 0.0, 0, 0, [[1]], []])):
        with pytest.raises(MessageError):
            decode_cell_batch_for(junk, 1)
