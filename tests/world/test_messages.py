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
    Tick(3, 15, 1.5, STATE, [], 1, [REP], [BEACON]),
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
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1, 2]), "beacon: expected 14 fields, got 2"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1, 2, "x", 0, 0, 0, 0, 0, 0, 0, [], [], None, []]),
     "beacon.t: expected a number"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1.5, 2, 0, 0, 0, 0, 0, 0, 0, 0, [], [], None, []]),
     "beacon.robot: expected an integer"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", True, 2, 0, 0, 0, 0, 0, 0, 0, 0, [], [],
                    None, []]),
     "beacon.robot: expected an integer"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1, 2, float("nan"), 0, 0, 0, 0, 0, 0, 0, [], [], None, []]),
     "not a finite"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1, 2, 0.0, 0, 0, 0, 0, 0, 0, 0, [1.5], [], None, []]),
     r"beacon.waits_on\[0\]: expected an integer"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1, 2, 0.0, 0, 0, 0, 0, 0, 0, 0, [], ["x"], None, []]),
     r"beacon.aim\[0\]: expected a number"),
    (msgpack.packb([PROTOCOL_VERSION, "beacon", 1, 2, 0.0, 0, 0, 0, 0, 0, 0, 0, [], [], None, [0.5]]),
     r"beacon.run\[0\]: expected an integer"),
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


# ------------------------------------------------------------------------------------------- any message
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from voronav.world.messages import _FIELD_TYPES, RunInfo, RunMode, RunSummary  # noqa: E402


def _field_strategy(typ: str):
    """Values of a message field type as the codec declares it (finite floats: the codec refuses others)."""
    if typ.endswith(" | None"):
        return st.none() | _field_strategy(typ[: -len(" | None")])
    if typ == "float":
        return st.floats(allow_nan=False, allow_infinity=False)
    if typ == "int":
        return st.integers(-(2**63), 2**64 - 1)  # what msgpack can carry
    if typ == "str":
        return st.text(max_size=20)
    if typ.startswith("list["):
        return st.lists(_field_strategy(typ[5:-1]), max_size=4)
    return _message_strategy(next(cls for cls in MESSAGE_TYPES if cls.__name__ == typ))


def _message_strategy(cls):
    return st.builds(cls, *[st.deferred(lambda t=t: _field_strategy(t)) for _, t in _FIELD_TYPES[cls]])


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.TAG)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_any_message_round_trips(cls, data):
    msg = data.draw(_message_strategy(cls))
    assert decode(encode(msg), cls) == msg


@settings(max_examples=60, deadline=None)
@given(run=st.from_regex(r"[a-z0-9][a-z0-9-]{0,20}", fullmatch=True), cell=st.floats(0.5, 50), radius=st.floats(1, 30),
       mode=st.sampled_from(list(RunMode)), telemetry=st.booleans(), every=st.integers(1, 50))
def test_run_info_round_trips_through_json(run, cell, radius, mode, telemetry, every):
    import json

    info = RunInfo(run, {"name": "x"}, mode, cell, radius, telemetry, every)
    assert RunInfo.from_dict(json.loads(info.to_json())) == info


@pytest.mark.parametrize("bad, match", [
    ([], "expected a JSON object"), ({}, "missing 'mode'"),
    ({"mode": "fast", "run": "r"}, "mode: 'fast' is not one of lockstep, realtime"),
    ({"mode": "lockstep", "run": "r", "scenario": {}, "cell_size": "big"}, r"cell_size: expected int or float"),
])
def test_a_bad_run_info_is_named(bad, match):
    with pytest.raises(MessageError, match=match):
        RunInfo.from_dict(bad)


@settings(max_examples=60, deadline=None)
@given(ok=st.booleans(), arrived=st.integers(0, 100), sr=st.floats(0, 1), extra=st.dictionaries(
    st.sampled_from(["malformed", "world_cpu_s", "service_failures"]), st.integers(0, 10)))
def test_run_summary_round_trips_through_its_dict(ok, arrived, sr, extra):
    s = RunSummary(ok=ok, variant="full", mode="lockstep", runner="processes", run="r-1", end_reason="time limit",
                   metrics={"arrived": arrived, "success_rate": sr}, extra=extra)
    assert RunSummary.from_dict(s.to_dict()) == s
    with pytest.raises(MessageError, match="run summary: missing 'ok'"):
        RunSummary.from_dict({"arrived": 3})


@settings(max_examples=60, deadline=None)
@given(data=st.data(), extra=st.sampled_from([0, 1, 14, 15, 16, 40]))
def test_a_tick_encoded_with_its_beacons_packed_once_is_the_same_bytes(data, extra):
    """The world packs each beacon of a tick once for all its receivers (encode_tick): the bytes must be
    encode()'s, whatever the beacons, however many (msgpack's array header changes form at 16), and with a memo
    shared by the ticks of every robot."""
    from voronav.world.messages import Beacon, Tick, encode_tick

    tick = data.draw(_message_strategy(Tick))
    more = data.draw(st.lists(_message_strategy(Beacon), min_size=extra, max_size=extra))
    tick = Tick(tick.robot, tick.tick, tick.t, tick.state, tick.cells, tick.beacons, tick.replies,
                tick.delivered + more)
    memo: dict = {}
    assert encode_tick(tick, memo) == encode(tick)
    other = Tick((tick.robot + 1) % 2**63, tick.tick, tick.t, tick.state, [], len(more), [], more[::-1])
    assert encode_tick(other, memo) == encode(other)  # the same beacons, packed by the first tick
    assert decode(encode_tick(other, memo), Tick) == other


_ANY_VALUE = st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(), st.text(max_size=3),
                       st.lists(st.integers(-2, 2), max_size=2), st.lists(st.floats(), max_size=2))


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.TAG)
@settings(max_examples=80, deadline=None)
@given(data=st.data())
def test_the_generated_decoder_accepts_and_refuses_as_the_field_checks_do(cls, data):
    """A message's generated builder (scalar checks inline, made without the frozen __init__) gives what the
    field-by-field checks give: the same message for good fields (equal to the constructor's), the same error
    (the same words) for a field replaced by anything, a field too many or too few."""
    from voronav.world.messages import _BUILDERS, _build_checked, _pack

    values = _pack(data.draw(_message_strategy(cls)))
    if data.draw(st.booleans()) and values:
        i = data.draw(st.integers(0, len(values) - 1))
        values[i] = data.draw(_ANY_VALUE)
    if data.draw(st.integers(0, 9)) == 0:
        values = values + [0] if data.draw(st.booleans()) else values[:-1]

    def outcome(build):
        try:
            return "ok", build(list(values))
        except MessageError as exc:
            return "error", str(exc)

    want = outcome(lambda v: _build_checked(cls, v, cls.TAG))
    got = outcome(lambda v: _BUILDERS[cls](v, cls.TAG))
    assert got == want
    if got[0] == "ok":
        assert got[1] == cls(*[getattr(got[1], name) for name, _ in _FIELD_TYPES[cls]])
