"""Every message type that crosses between processes (or between cores in one process), with its codec.

Each message is a frozen dataclass carrying sim time ``t``, the robot id and a sequence number where it has one.
``encode`` packs a message as msgpack ``[version, type tag, field values...]``; ``decode`` checks the version, the
tag, the field count and every field's type, and raises MessageError naming what is wrong, so a process can count
and drop malformed input instead of crashing.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field, fields
from enum import IntEnum, StrEnum
from typing import Any, ClassVar

import msgpack

from voronav.world.errors import VoronavError

PROTOCOL_VERSION = 6  # 2: optional fields (None), corridor states as messages, wait reports; 3: make-way asks;
# 4: committed runs in beacons; 5: a tick may carry its robot's beacons; 6: replies say when the queue last moved


# ------------------------------------------------------------------------------------------- vocabularies
class Variant(StrEnum):
    """The method and its ablations and baselines, in the ablation order (each adds one layer to the last).

    ``independent``: each robot follows its own lattice path, no avoidance (the paper's "AD* Planner" column);
    ``bvc``: + Buffered Voronoi Cell following with a one-tick buffer (the plain method); ``bvc-lag``: + the
    lag-aware buffer; ``congestion``: + congestion replanning; ``full``: + corridor reservation (the paper's
    method); ``commit``: + committed runs, ``full`` made lag-tolerant (beyond the paper: ``agent/commit.py``);
    ``orca``: the lattice path followed with ORCA instead of BVC (a baseline). Two ablations of ``commit``:
    ``commit-nokeep`` shares its forecast runs and receivers place it on them, but it does not keep to them;
    ``commit-nopredict`` keeps to its runs, but receivers ignore them (the lag-aware buffer, as ``full``).
    """

    INDEPENDENT = "independent"
    BVC = "bvc"
    BVC_LAG = "bvc-lag"
    CONGESTION = "congestion"
    FULL = "full"
    COMMIT = "commit"
    ORCA = "orca"
    COMMIT_NOKEEP = "commit-nokeep"
    COMMIT_NOPREDICT = "commit-nopredict"


class RunMode(StrEnum):
    """How the world paces a run: ``lockstep`` waits for every robot's answer (deterministic), ``realtime``
    ticks by the wall clock (a late robot's last command stands)."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


class EndReason(StrEnum):
    """Why a run ended (the summary's ``end_reason``)."""

    ALL_ARRIVED = "all arrived"
    ARRIVED_OR_DIED = "every robot arrived or died"
    DEADLOCK = "proven deadlock"  # nothing moved for a long while and every robot left waits on another
    TIME_LIMIT = "time limit"
    INTERRUPTED = "interrupted"  # stopped from outside (Ctrl-C, SIGTERM)


class RobotStatus(IntEnum):
    """A beacon's status: on its way, at its goal, holding for a corridor, stopped for good (its process died:
    the world broadcasts it on its behalf, as a robot's sensors would see it), away from its goal making way for
    another (``agent/makeway.py``)."""

    DRIVING = 0
    ARRIVED = 1
    WAITING = 2
    STOPPED = 3
    MAKING_WAY = 4


class WaitKind(IntEnum):
    """What a robot that is not driving freely waits for (its step's ``wait``; the deadlock explainer and the
    world's stop rule read it)."""

    NONE = 0  # driving: nothing holds it back (or it has arrived)
    CELL = 1  # its Buffered Voronoi Cell ends before the path goes on: the neighbours ``wait_on`` are in the way
    QUEUE = 2  # the mouth queue of corridor ``wait_corridor``: it gives way to ``wait_on``, nearer the entry
    CORRIDOR = 3  # the stop point of corridor ``wait_corridor``: no grant yet (held by ``wait_on``, or unanswered)
    BLOCKED = 4  # every route is blocked: it waits for corridor ``wait_corridor`` held by ``wait_on``


# reservation operations and reply statuses
BOOK, EXTEND, RELEASE = "book", "extend", "release"
OPS = (BOOK, EXTEND, RELEASE)
GRANTED, DENIED, RELEASED, ERROR = "granted", "denied", "released", "error"
STATUSES = (GRANTED, DENIED, RELEASED, ERROR)
FORWARD, BACKWARD = 1, -1  # along a corridor's centreline from ends[0] to ends[1], or the other way
DRIVING, ARRIVED, WAITING, STOPPED, MAKING_WAY = RobotStatus  # the beacon statuses as plain names


class MessageError(VoronavError):
    """A message could not be decoded or is not valid."""


@dataclass(frozen=True)
class Beacon:
    """What a robot broadcasts about itself every tick: position, heading, velocity, radius, status.

    A robot held back by others says by whom (``waits_on``, robot ids) and, while it does and for a while after,
    where it is going (``aim``: its path ahead as flattened x, y pairs), so that a robot parked at its goal in
    its way can make way and knows when it has passed (``agent/makeway.py``). Both are empty while it drives
    freely, so the common beacon stays small. Near a corridor's mouth it says which corridor it is bound for
    (``bound_for``): a mouth queue is of the robots bound for that corridor (``agent/gate.py``). A robot of
    variant ``commit`` announces where it will be over the next seconds (``run``: whole centimetres from its
    position, ``agent/commit.py``), and keeps to it."""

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
    waits_on: list[int] = field(default_factory=list)
    aim: list[float] = field(default_factory=list)
    bound_for: int | None = None  # the corridor whose mouth queue it is in (None: none)
    run: list[int] = field(default_factory=list)  # variant commit: its committed run (agent/commit.encode_run)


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
    """The service's answer. A denial names who holds the corridor, in which direction, until when.
    ``queue_moved``: the last sim time another robot released a booking of this corridor in the request's
    direction (-1: none yet), so a robot queued behind robots going its way knows that its queue moves."""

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
    queue_moved: float = -1.0


@dataclass(frozen=True)
class Tick:
    """The world to one robot: advance to tick ``tick`` (sim time ``t``) from ground-truth ``state``.

    The beacons the radio delivers to this robot at this tick come one of two ways (the run's
    :attr:`RunInfo.delivery`): in ``delivered`` itself ("tick": one message per robot and tick), or in the
    batches of the spatial cells listed in ``cells`` ("cells": the robot subscribes to the cells around it).
    ``beacons`` is how many there are (the barrier a lockstep agent waits on: cross-subscriber order is not
    kept); ``replies`` are the reservation replies the channel delivers to it at this tick.
    """

    TAG: ClassVar[str] = "tick"
    robot: int
    tick: int
    t: float
    state: RobotState
    cells: list[list[int]]
    beacons: int
    replies: list[ReservationReply]
    delivered: list[Beacon] = field(default_factory=list)


@dataclass(frozen=True)
class StepReply:
    """One robot's answer to a tick: its command, its beacon and reservation requests (which the world sends
    through the channel model), and telemetry for the recording.

    ``remaining`` is its cost-to-go (s) on its unblocked goal field, which the world's stall detector watches,
    or None when it has none to report (not measured this tick, off the lattice, goal unreachable from here);
    ``neighbours`` how many robots it currently knows of (heard recently, within its sensing radius); ``path``
    is its chosen path as [x, y] points, sent only when ``path_id`` changed;
    ``bvc`` its Buffered Voronoi Cell polygon ([] when it has none); ``costs`` the congestion costs of its last
    replanning (None for a candidate with no path); ``tick_ms`` its compute time for this tick; ``wait`` what
    holds it back (a :class:`WaitKind`), on which robots and which corridor.
    """

    TAG: ClassVar[str] = "step"
    robot: int
    tick: int
    t: float
    v: float
    omega: float
    beacon: Beacon
    requests: list[ReservationRequest]
    remaining: float | None
    tick_ms: float
    replans: int
    status: int
    neighbours: int
    path_id: int
    path: list[list[float]]
    bvc: list[list[float]]
    costs: list[float | None]
    wait: int = WaitKind.NONE
    wait_on: list[int] = dataclasses.field(default_factory=list)
    wait_corridor: int | None = None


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
class CorridorHolder:
    """One robot's lease in a corridor's state: its direction and [start, end]."""

    TAG: ClassVar[str] = "holder"
    robot: int
    direction: int
    start: float
    end: float


@dataclass(frozen=True)
class CorridorState:
    """A corridor's record after a batch: the paper's (status, direction, start, end), with its holders.
    ``status`` is "free" (direction 0, no start or end) or "reserved"."""

    TAG: ClassVar[str] = "corridor_state"
    corridor: int
    status: str
    direction: int
    start: float | None
    end: float | None
    holders: list[CorridorHolder]

    @staticmethod
    def from_status(d: dict) -> CorridorState:
        """From the reservation table's JSON-ready status of a corridor."""
        return CorridorState(d["corridor"], d["status"], d["direction"], d["start"], d["end"],
                             [CorridorHolder(h["robot"], h["direction"], h["start"], h["end"])
                              for h in d["holders"]])

    def to_dict(self) -> dict:
        """The same JSON-ready dict the table's status gives (what recordings store)."""
        return {"corridor": self.corridor, "status": self.status, "direction": self.direction,
                "start": self.start, "end": self.end,
                "holders": [{"robot": h.robot, "direction": h.direction, "start": h.start, "end": h.end}
                            for h in self.holders]}


@dataclass(frozen=True)
class ReplyBatch:
    """The service's replies to a RequestBatch, in the same order; its running totals of bookings granted,
    denied and expired; and every corridor's state after the batch (for the recording)."""

    TAG: ClassVar[str] = "resv_replies"
    t: float
    replies: list[ReservationReply]
    granted: int
    denied: int
    expired: int
    corridors: list[CorridorState]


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


# ------------------------------------------------------------------------------------------- JSON contracts
# The run info and the result travel as JSON, so that any Zenoh client can read them; these dataclasses are
# their one definition, with the checks a process applies before it acts on what it received.
def _require(d: Any, key: str, kinds: tuple[type, ...], what: str):
    if not isinstance(d, dict):
        raise MessageError(f"{what}: expected a JSON object, got {type(d).__name__}")
    if key not in d:
        raise MessageError(f"{what}: missing {key!r}")
    val = d[key]
    if isinstance(val, bool) and bool not in kinds or not isinstance(val, kinds):
        raise MessageError(f"{what}.{key}: expected {' or '.join(k.__name__ for k in kinds)}, "
                           f"got {type(val).__name__}")
    return val


DELIVERIES = ("tick", "cells")


def _delivery(value: str, what: str) -> str:
    if value not in DELIVERIES:
        raise MessageError(f"{what}.delivery: {value!r} is not one of {', '.join(DELIVERIES)}")
    return value


@dataclass(frozen=True)
class RunInfo:
    """What the world serves on ``<root>/world/scenario`` for every other process of the run: the resolved
    scenario, how it is run, and the spatial cells' size and the radius a robot subscribes to."""

    run: str
    scenario: dict
    mode: RunMode
    cell_size: float
    subscribe_radius: float
    telemetry: bool = True  # robots send their path, cell and congestion costs for the recording
    bvc_every: int = 5  # ticks between the cell polygons robots send (for drawing)
    delivery: str = "tick"  # how beacons reach a robot: in its tick ("tick") or in cell batches ("cells")

    def to_json(self) -> str:
        return json.dumps({"run": self.run, "scenario": self.scenario, "mode": str(self.mode),
                           "cell_size": self.cell_size, "subscribe_radius": self.subscribe_radius,
                           "telemetry": self.telemetry, "bvc_every": self.bvc_every, "delivery": self.delivery})

    @staticmethod
    def from_dict(d: Any) -> RunInfo:
        """The run info in a decoded JSON reply; MessageError naming the missing or bad key."""
        what = "run info"
        mode = _require(d, "mode", (str,), what)
        if mode not in RunMode.__members__.values():
            raise MessageError(f"{what}.mode: {mode!r} is not one of {', '.join(RunMode)}")
        return RunInfo(run=_require(d, "run", (str,), what), scenario=_require(d, "scenario", (dict,), what),
                       mode=RunMode(mode), cell_size=float(_require(d, "cell_size", (int, float), what)),
                       subscribe_radius=float(_require(d, "subscribe_radius", (int, float), what)),
                       telemetry=bool(_require(d, "telemetry", (bool,), what)),
                       bvc_every=int(_require(d, "bvc_every", (int,), what)),
                       delivery=_delivery(_require(d, "delivery", (str,), what), what))


# keys of a summary that are not metrics (everything else a runner adds goes to ``extra``)
_SUMMARY_KEYS = ("ok", "interrupted", "error", "run", "variant", "mode", "runner", "end_reason", "mcap", "logs")


@dataclass(frozen=True)
class RunSummary:
    """A run's outcome, as every runner reports it: whether it was made, why it ended, the metrics (the fields
    of ``world.metrics.RunMetrics``), and what else the runner measured (``extra``: the world's malformed
    counts and timings, start-up times). :meth:`to_dict` is the flat JSON object the world publishes, the
    recording keeps and ``--json`` prints."""

    ok: bool
    variant: str = ""
    mode: str = RunMode.LOCKSTEP
    runner: str = ""
    run: str | None = None
    end_reason: str | None = None
    interrupted: bool = False
    error: str | None = None
    mcap: str | None = None
    logs: str | None = None
    metrics: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    @staticmethod
    def of_run(metrics: dict, end_reason: str, *, variant: str, mode: str, runner: str, run: str | None = None,
               mcap: str | None = None, extra: dict | None = None) -> RunSummary:
        """A run that was made (an interrupted one is made too, partially: ``ok`` is False for it)."""
        interrupted = end_reason == EndReason.INTERRUPTED
        return RunSummary(ok=not interrupted, variant=str(variant), mode=str(mode), runner=runner, run=run,
                          end_reason=str(end_reason), interrupted=interrupted, mcap=mcap, metrics=dict(metrics),
                          extra=dict(extra or {}))

    @staticmethod
    def not_made(error: str, *, run: str | None = None, interrupted: bool = False, variant: str = "",
                 mode: str = RunMode.LOCKSTEP, runner: str = "") -> RunSummary:
        """A run that could not be made (or was interrupted before it started): the reason, no metrics."""
        return RunSummary(ok=False, error=error, run=run, interrupted=interrupted, variant=str(variant),
                          mode=str(mode), runner=runner)

    def get(self, key: str, default: Any = None) -> Any:
        """A field, a metric or an extra by its key in :meth:`to_dict`."""
        return self.to_dict().get(key, default)

    def replace(self, **changes) -> RunSummary:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        out: dict[str, Any] = {"ok": self.ok, "interrupted": self.interrupted, **self.metrics,
                               "variant": self.variant, "end_reason": self.end_reason, "run": self.run,
                               "mode": str(self.mode), "runner": self.runner, "mcap": self.mcap, **self.extra}
        if self.error is not None:
            out["error"] = self.error
        if self.logs is not None:
            out["logs"] = self.logs
        return out

    @staticmethod
    def from_dict(d: Any) -> RunSummary:
        """The summary in a decoded JSON object; MessageError when it is not one."""
        ok = _require(d, "ok", (bool,), "run summary")
        from voronav.world.metrics import METRIC_KEYS  # imported here: metrics imports this module

        metrics = {k: d[k] for k in METRIC_KEYS if k in d}
        extra = {k: v for k, v in d.items() if k not in _SUMMARY_KEYS and k not in metrics}
        known = {k: d[k] for k in _SUMMARY_KEYS if k in d and k != "ok"}
        return RunSummary(ok=ok, metrics=metrics, extra=extra, **known)


MESSAGE_TYPES = (Beacon, RobotState, Command, ReservationRequest, ReservationReply, Tick, StepReply, CellBatch,
                 RequestBatch, CorridorHolder, CorridorState, ReplyBatch, Progress)
_BY_TAG = {cls.TAG: cls for cls in MESSAGE_TYPES}
_BY_NAME = {cls.__name__: cls for cls in MESSAGE_TYPES}
_FIELD_TYPES = {cls: [(f.name, f.type) for f in fields(cls)] for cls in MESSAGE_TYPES}
_SCALARS = ("float", "int", "str")


def _nested(typ: str) -> int:
    """0: plain msgpack value; 1: a message; 2: a list of messages."""
    if typ in _BY_NAME:
        return 1
    if typ.startswith("list[") and typ[5:-1] in _BY_NAME:
        return 2
    return 0


_PLAN = {cls: [(name, _nested(typ)) for name, typ in _FIELD_TYPES[cls]] for cls in MESSAGE_TYPES}


def _pack(msg, plan: list[tuple[str, int]] | None = None) -> list:
    """A message's field values as a msgpack-able list; nested messages become their field lists (no header).
    ``plan``: only these of its fields (default all)."""
    out = []
    for name, nested in _PLAN[type(msg)] if plan is None else plan:
        value = getattr(msg, name)
        if nested == 1:
            value = _pack(value)
        elif nested == 2:
            value = [_pack(v) for v in value]
        out.append(value)
    return out


def encode(msg) -> bytes:
    """msgpack bytes of a message: ``[version, tag, *fields]`` (nested messages as field lists)."""
    return msgpack.packb([PROTOCOL_VERSION, msg.TAG, *_pack(msg)], use_bin_type=True)


def _array_header(n: int) -> bytes:
    """msgpack's header of an array of ``n`` items (the shortest form, as msgpack writes it)."""
    if n < 16:
        return bytes([0x90 | n])
    if n < 0x10000:
        return b"\xdc" + n.to_bytes(2, "big")
    return b"\xdd" + n.to_bytes(4, "big")


_TICK_HEAD = _PLAN[Tick][:-1]  # every field of a Tick but the last, its delivered beacons
if _PLAN[Tick][-1] != ("delivered", 2) or len(_PLAN[Tick]) + 2 >= 16:  # encode_tick's layout: a fixarray
    raise RuntimeError("encode_tick expects a Tick whose last field is delivered, in under 14 fields")


def encode_tick(tick: Tick, memo: dict[int, tuple[Beacon, bytes]]) -> bytes:
    """``encode(tick)``, the same bytes, with each delivered beacon packed once per ``memo``: a tick's beacons go
    to every robot near their sender, so the world packs each once, not once per receiver. ``memo`` maps a
    beacon's id to (the beacon, its packed fields); keep one per tick."""
    head = msgpack.packb([PROTOCOL_VERSION, Tick.TAG, *_pack(tick, _TICK_HEAD)], use_bin_type=True)
    parts = [bytes([head[0] + 1]), head[1:], _array_header(len(tick.delivered))]  # one item more: delivered
    for b in tick.delivered:
        got = memo.get(id(b))
        if got is None or got[0] is not b:
            got = memo[id(b)] = (b, msgpack.packb(_pack(b), use_bin_type=True))
        parts.append(got[1])
    return b"".join(parts)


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


def decode_cell_batch_for(data: bytes, robot: int) -> tuple[int, int, int, list[Beacon]]:
    """(tick, cx, cy, the beacons addressed to ``robot``) from a CellBatch's bytes, checking the envelope and
    only the beacons it returns (the others are someone else's business); MessageError when malformed."""
    try:
        items = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise MessageError(f"not msgpack: {exc}") from None
    if type(items) is not list or len(items) != 8 or items[0] != PROTOCOL_VERSION or items[1] != CellBatch.TAG:
        raise MessageError("not a cell batch of this protocol version")
    tick, t, cx, cy, beacons, recipients = items[2:]
    for name, val in (("tick", tick), ("cx", cx), ("cy", cy)):
        _check_int(val, "cell", name)
    _check_float(t, "cell", "t")
    if type(beacons) is not list or type(recipients) is not list or len(beacons) != len(recipients):
        raise MessageError("cell: beacons and recipients must be lists of the same length")
    mine = []
    for i, (b, rec) in enumerate(zip(beacons, recipients)):
        if type(rec) is not list:
            raise MessageError(f"cell.recipients[{i}]: expected a list, got {type(rec).__name__}")
        if robot in rec:
            mine.append(_build(Beacon, b, f"cell.beacons[{i}]"))
    return tick, cx, cy, mine


def check_in_run(msg, robots: frozenset[int] | set[int], *, sender: int | None = None) -> None:
    """MessageError unless a decoded message makes sense in a run of ``robots``: every robot id it names is one
    of them (and ``sender`` where the key it came on names one), radii are positive, statuses and waits known.
    Envelope-valid messages that fail this count as malformed, like those that do not decode."""

    def robot(rid: int, what: str) -> None:
        if rid not in robots:
            raise MessageError(f"{what}: robot {rid} is not in this run")

    if isinstance(msg, Beacon):
        robot(msg.robot, "beacon")
        if sender is not None and msg.robot != sender:
            raise MessageError(f"beacon of robot {msg.robot} sent as robot {sender}")
        if not 0.0 < msg.radius < 100.0:
            raise MessageError(f"beacon of robot {msg.robot}: radius {msg.radius} is not a robot's")
        if msg.status not in RobotStatus._value2member_map_:
            raise MessageError(f"beacon of robot {msg.robot}: unknown status {msg.status}")
        for other in msg.waits_on:
            robot(other, f"beacon of robot {msg.robot}: waits_on")
        if len(msg.aim) % 2:
            raise MessageError(f"beacon of robot {msg.robot}: aim is not a list of x, y pairs")
    elif isinstance(msg, ReservationRequest):
        robot(msg.robot, "reservation request")
        if sender is not None and msg.robot != sender:
            raise MessageError(f"reservation request for robot {msg.robot} sent as robot {sender}")
    elif isinstance(msg, StepReply):
        robot(msg.robot, "step")
        if sender is not None and msg.robot != sender:
            raise MessageError(f"step of robot {msg.robot} sent as robot {sender}")
        check_in_run(msg.beacon, robots, sender=msg.robot)
        for req in msg.requests:
            check_in_run(req, robots, sender=msg.robot)
        for other in msg.wait_on:
            robot(other, f"step of robot {msg.robot}: wait_on")
        if msg.wait not in WaitKind._value2member_map_:
            raise MessageError(f"step of robot {msg.robot}: unknown wait {msg.wait}")
    elif isinstance(msg, Tick):
        robot(msg.robot, "tick")
        for rep in msg.replies:
            robot(rep.robot, "tick: reservation reply")
        for b in msg.delivered:
            check_in_run(b, robots)
    elif isinstance(msg, RequestBatch):
        for req in msg.requests:
            check_in_run(req, robots)


def _build(cls, values, where):
    """A ``cls`` from its field list, every field checked; ``where`` names it in errors (str or a callable)."""
    return _BUILDERS[cls](values, where)


def _build_checked(cls, values, where):
    """:func:`_build` field by field: what a builder falls back on to name what is wrong."""
    checkers = _CHECKERS[cls]
    if type(values) is not list:
        raise MessageError(f"{_where(where)}: expected a {cls.TAG} as a list, got {type(values).__name__}")
    if len(values) != len(checkers):
        raise MessageError(f"{_where(where)}: expected {len(checkers)} fields, got {len(values)}")
    return cls(*[check(val, where, name) for (name, check), val in zip(checkers, values)])


def _where(where) -> str:
    return where() if callable(where) else where


def _fail(where, name, what: str):
    raise MessageError(f"{_where(where)}.{name}: {what}")


def _check_float(val, where, name):
    if type(val) is not float:
        if type(val) is not int:
            _fail(where, name, f"expected a number, got {type(val).__name__}")
        val = float(val)
    if val - val != 0.0:  # nan or infinite
        _fail(where, name, "not a finite number")
    return val


def _check_int(val, where, name):
    if type(val) is not int:
        _fail(where, name, f"expected an integer, got {type(val).__name__}")
    return val


def _check_str(val, where, name):
    if type(val) is not str:
        _fail(where, name, f"expected a string, got {type(val).__name__}")
    return val


def _make_checker(typ: str):
    """A fast checker ``(value, where, name) -> value`` for a field type string."""
    if typ.endswith(" | None"):  # optional: None, or the inner type
        inner_opt = _make_checker(typ[:-len(" | None")])

        def check_optional(val, where, name):
            return None if val is None else inner_opt(val, where, name)

        return check_optional
    if typ == "float":
        return _check_float
    if typ == "int":
        return _check_int
    if typ == "str":
        return _check_str
    if typ.startswith("list[") and typ.endswith("]"):
        inner = _make_checker(typ[5:-1])

        def check_list(val, where, name):
            if type(val) is not list:
                _fail(where, name, f"expected a list, got {type(val).__name__}")
            try:
                return [inner(v, where, name) for v in val]
            except MessageError:  # again, slowly, to name the element
                for i, v in enumerate(val):
                    inner(v, where, f"{name}[{i}]")
                raise

        return check_list
    if typ in _BY_NAME:
        cls = _BY_NAME[typ]

        def check_message(val, where, name):
            return _build(cls, val, lambda: f"{_where(where)}.{name}")

        return check_message
    raise TypeError(f"unsupported field type {typ}")  # pragma: no cover - a programming error


_CHECKERS = {cls: [(name, _make_checker(typ)) for name, typ in _FIELD_TYPES[cls]] for cls in MESSAGE_TYPES}


def _make_builder(cls):
    """``build(values, where)``: :func:`_build_checked`'s answer, the same checks in the same order, generated
    for ``cls`` with the scalar checks inline, and the message made without its frozen ``__init__`` (one
    ``object.__setattr__`` per field): half the time of a robot's decoding of a tick with its fifty beacons.
    Anything not a well-formed list goes to :func:`_build_checked`, which names what is wrong."""
    names = [name for name, _ in _FIELD_TYPES[cls]]
    env = {"cls": cls, "_build_checked": _build_checked, "_check_float": _check_float, "_check_int": _check_int,
           "_check_str": _check_str, "_new": object.__new__, "_set": object.__setattr__}
    lines = ["def build(values, where):",
             f"    if type(values) is not list or len(values) != {len(names)}:",
             "        return _build_checked(cls, values, where)"]
    if names:
        lines.append(f"    {', '.join(f'v{i}' for i in range(len(names)))}, = values")
    for i, ((name, check), (_, typ)) in enumerate(zip(_CHECKERS[cls], _FIELD_TYPES[cls])):
        if typ == "float":
            lines.append(f"    if type(v{i}) is not float or v{i} - v{i} != 0.0:")
            lines.append(f"        v{i} = _check_float(v{i}, where, {name!r})")
        elif typ in ("int", "str"):
            lines.append(f"    if type(v{i}) is not {typ}:")
            lines.append(f"        _check_{typ}(v{i}, where, {name!r})")
        else:
            env[f"c{i}"] = check
            lines.append(f"    v{i} = c{i}(v{i}, where, {name!r})")
    lines.append("    o = _new(cls)")
    lines.append(f"    _set(o, '__dict__', {{{', '.join(f'{n!r}: v{i}' for i, n in enumerate(names))}}})")
    lines.append("    return o")
    exec("\n".join(lines), env)  # noqa: S102 - our own field names and types, not input
    return env["build"]


_BUILDERS = {cls: _make_builder(cls) for cls in MESSAGE_TYPES}
