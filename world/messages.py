"""Every message type that crosses between processes (or between cores in one process), with its codec.

Each message is a frozen dataclass carrying sim time ``t``, the robot id and a sequence number where it has one.
``encode`` packs a message as msgpack ``[version, type tag, field values...]``; ``decode`` checks the version, the
tag, the field count and every field's type, and raises MessageError naming what is wrong, so a process can count
and drop malformed input instead of crashing.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import ClassVar

import msgpack

from world.errors import VoronavError

PROTOCOL_VERSION = 1

# reservation operations and reply statuses
BOOK, EXTEND, RELEASE = "book", "extend", "release"
OPS = (BOOK, EXTEND, RELEASE)
GRANTED, DENIED, RELEASED, ERROR = "granted", "denied", "released", "error"
STATUSES = (GRANTED, DENIED, RELEASED, ERROR)
FORWARD, BACKWARD = 1, -1  # along a corridor's centreline from ends[0] to ends[1], or the other way
# a beacon's status: on its way, at its goal, holding for a corridor, stopped for good (its process died: the
# world broadcasts it on its behalf, as a robot's sensors would see it)
DRIVING, ARRIVED, WAITING, STOPPED = 0, 1, 2, 3


class MessageError(VoronavError):
    """A message could not be decoded or is not valid."""


@dataclass(frozen=True)
class Beacon:
    """What a robot broadcasts about itself every tick: position, heading, velocity, radius."""

    TAG: ClassVar[str] = "beacon"
    robot: int
    seq: int
    t: float
    x: float
    y: float
    theta: float
    v: float
    omega: float
    radius: float
    status: int = DRIVING


@dataclass(frozen=True)
class RobotState:
    """Ground truth of one robot as the world integrates it (the robot's own odometry, without lag)."""

    TAG: ClassVar[str] = "state"
    robot: int
    t: float
    x: float
    y: float
    theta: float
    v: float
    omega: float


@dataclass(frozen=True)
class Command:
    """A robot's velocity command for the next tick."""

    TAG: ClassVar[str] = "command"
    robot: int
    seq: int
    t: float
    v: float
    omega: float


@dataclass(frozen=True)
class ReservationRequest:
    """Book, extend or release a corridor in one direction for [start, end] (sim seconds).

    ``request_id`` makes the request idempotent: the service answers a repeated id with the same reply.
    """

    TAG: ClassVar[str] = "resv_req"
    robot: int
    seq: int
    t: float
    request_id: str
    op: str
    corridor: int
    direction: int
    start: float
    end: float


@dataclass(frozen=True)
class ReservationReply:
    """The service's answer. A denial names who holds the corridor, in which direction, until when."""

    TAG: ClassVar[str] = "resv_rep"
    robot: int
    t: float
    request_id: str
    status: str
    corridor: int
    direction: int
    start: float
    end: float
    holder: int = -1
    holder_direction: int = 0
    until: float = 0.0
    reason: str = ""


@dataclass(frozen=True)
class Tick:
    """The world to one robot: advance to tick ``tick`` (sim time ``t``) from ground-truth ``state``.

    ``cells`` lists the spatial cells whose beacon batches of this tick hold deliveries for this robot, and
    ``beacons`` how many there are (the barrier a lockstep agent waits on: cross-subscriber order is not kept);
    ``replies`` are the reservation replies the channel delivers to it at this tick.
    """

    TAG: ClassVar[str] = "tick"
    robot: int
    tick: int
    t: float
    state: RobotState
    cells: list[list[int]]
    beacons: int
    replies: list[ReservationReply]


@dataclass(frozen=True)
class StepReply:
    """One robot's answer to a tick: its command, its beacon and reservation requests (which the world sends
    through the channel model), and telemetry for the recording.

    ``remaining`` is its cost-to-go (s) on its unblocked goal field (-1 when unknown), which the world's stall
    detector watches; ``path`` is its chosen path as [x, y] points, sent only when ``path_id`` changed;
    ``bvc`` its Buffered Voronoi Cell polygon ([] when it has none); ``costs`` the congestion costs of its last
    replanning; ``tick_ms`` its compute time for this tick.
    """

    TAG: ClassVar[str] = "step"
    robot: int
    tick: int
    t: float
    v: float
    omega: float
    beacon: Beacon
    requests: list[ReservationRequest]
    remaining: float
    tick_ms: float
    replans: int
    status: int
    path_id: int
    path: list[list[float]]
    bvc: list[list[float]]
    costs: list[float]


@dataclass(frozen=True)
class CellBatch:
    """The beacons the channel delivers at tick ``tick`` whose senders were in spatial cell (cx, cy) when they
    sent them; ``recipients[i]`` are the robots ``beacons[i]`` is delivered to (each delivery has its own loss
    and delay, as a radio has)."""

    TAG: ClassVar[str] = "cell"
    tick: int
    t: float
    cx: int
    cy: int
    beacons: list[Beacon]
    recipients: list[list[int]]


@dataclass(frozen=True)
class RequestBatch:
    """The reservation requests the channel delivers to the service at sim time ``t``, in delivery order."""

    TAG: ClassVar[str] = "resv_batch"
    t: float
    requests: list[ReservationRequest]


@dataclass(frozen=True)
class ReplyBatch:
    """The service's replies to a RequestBatch, in the same order; its running totals of bookings granted,
    denied and expired; and every corridor's state after the batch as JSON (for the recording)."""

    TAG: ClassVar[str] = "resv_replies"
    t: float
    replies: list[ReservationReply]
    granted: int
    denied: int
    expired: int
    corridors: str


@dataclass(frozen=True)
class Progress:
    """The world's progress, once per simulated second and at the end."""

    TAG: ClassVar[str] = "progress"
    tick: int
    t: float
    agents: int
    arrived: int
    collided: int
    alive: int
    done: int


MESSAGE_TYPES = (Beacon, RobotState, Command, ReservationRequest, ReservationReply, Tick, StepReply, CellBatch,
                 RequestBatch, ReplyBatch, Progress)
_BY_TAG = {cls.TAG: cls for cls in MESSAGE_TYPES}
_BY_NAME = {cls.__name__: cls for cls in MESSAGE_TYPES}
_FIELD_TYPES = {cls: [(f.name, f.type) for f in fields(cls)] for cls in MESSAGE_TYPES}
_SCALARS = ("float", "int", "str")


def _pack(value):
    """Field values as plain msgpack-able lists; nested messages become their field lists (no header)."""
    if hasattr(value, "TAG"):
        return [_pack(getattr(value, name)) for name, _ in _FIELD_TYPES[type(value)]]
    if isinstance(value, (list, tuple)):
        return [_pack(v) for v in value]
    return value


def encode(msg) -> bytes:
    """msgpack bytes of a message: ``[version, tag, *fields]`` (nested messages as field lists)."""
    return msgpack.packb([PROTOCOL_VERSION, msg.TAG, *_pack(msg)], use_bin_type=True)


def decode(data: bytes, expected: type | None = None):
    """The message in ``data``; MessageError naming what is wrong when it is malformed or not ``expected``."""
    try:
        items = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise MessageError(f"not msgpack: {exc}") from None
    if not isinstance(items, list) or len(items) < 2:
        raise MessageError("not a voronav message (expected [version, tag, ...])")
    version, tag = items[0], items[1]
    if version != PROTOCOL_VERSION:
        raise MessageError(f"protocol version {version!r}, expected {PROTOCOL_VERSION}")
    cls = _BY_TAG.get(tag) if isinstance(tag, str) else None
    if cls is None:
        raise MessageError(f"unknown message type {tag!r}")
    if expected is not None and cls is not expected:
        raise MessageError(f"expected a {expected.TAG} message, got {tag!r}")
    return _build(cls, items[2:], tag)


def _build(cls, values, where: str):
    spec = _FIELD_TYPES[cls]
    if not isinstance(values, list):
        raise MessageError(f"{where}: expected a {cls.TAG} as a list, got {type(values).__name__}")
    if len(values) != len(spec):
        raise MessageError(f"{where}: expected {len(spec)} fields, got {len(values)}")
    return cls(*[_check(where, name, typ, val) for (name, typ), val in zip(spec, values)])


def _check(tag: str, name: str, typ: str, val):
    if typ.startswith("list[") and typ.endswith("]"):
        if not isinstance(val, list):
            raise MessageError(f"{tag}.{name}: expected a list, got {type(val).__name__}")
        inner = typ[5:-1]
        return [_check(tag, f"{name}[{i}]", inner, v) for i, v in enumerate(val)]
    if typ in _BY_NAME:
        return _build(_BY_NAME[typ], val, f"{tag}.{name}")
    if typ == "float":
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise MessageError(f"{tag}.{name}: expected a number, got {type(val).__name__}")
        val = float(val)
        if val != val or val in (float("inf"), float("-inf")):
            raise MessageError(f"{tag}.{name}: not a finite number")
        return val
    if typ == "int":
        if isinstance(val, bool) or not isinstance(val, int):
            raise MessageError(f"{tag}.{name}: expected an integer, got {type(val).__name__}")
        return val
    if typ == "str":
        if not isinstance(val, str):
            raise MessageError(f"{tag}.{name}: expected a string, got {type(val).__name__}")
        return val
    raise MessageError(f"{tag}.{name}: unsupported field type {typ}")  # pragma: no cover
