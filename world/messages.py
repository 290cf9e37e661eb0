"""Every message type that crosses between processes (or between cores in one process), with its codec.

Each message is a frozen dataclass carrying sim time ``t``, the robot id and a sequence number where it has one.
``encode`` packs a message as msgpack ``[version, type tag, field values...]``; ``decode`` checks the version, the
tag, the field count and every field's type, and raises MessageError naming what is wrong, so a process can count
and drop malformed input instead of crashing.
"""

from __future__ import annotations

from dataclasses import astuple, dataclass, fields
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
DRIVING, ARRIVED, WAITING = 0, 1, 2  # a beacon's status: on its way, at its goal, holding for a corridor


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


MESSAGE_TYPES = (Beacon, RobotState, Command, ReservationRequest, ReservationReply)
_BY_TAG = {cls.TAG: cls for cls in MESSAGE_TYPES}
_FIELD_TYPES = {cls: [(f.name, f.type) for f in fields(cls)] for cls in MESSAGE_TYPES}


def encode(msg) -> bytes:
    """msgpack bytes of a message: ``[version, tag, *fields]``."""
    return msgpack.packb([PROTOCOL_VERSION, msg.TAG, *astuple(msg)], use_bin_type=True)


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
    spec = _FIELD_TYPES[cls]
    values = items[2:]
    if len(values) != len(spec):
        raise MessageError(f"{tag}: expected {len(spec)} fields, got {len(values)}")
    out = []
    for (name, typ), val in zip(spec, values):
        out.append(_check(tag, name, typ, val))
    return cls(*out)


def _check(tag: str, name: str, typ: str, val):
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
