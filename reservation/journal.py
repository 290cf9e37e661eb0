"""The reservation service's journal: every input that changes the table, written and fsynced before the reply.

The table is deterministic, so its inputs are its state: a restarted service replays the journal into an empty
table and has exactly the bookings, remembered replies (idempotent request ids), counters and clock it had when it
died. A record is ``[kind, ...]`` in msgpack behind a 4-byte little-endian length:

* ``["batch", <RequestBatch bytes>]``: a batch the world relayed, handled at its time;
* ``["req", now, <ReservationRequest bytes>]``: a lone request, handled at the service's clock ``now``;
* ``["lost", robot, now]``: a robot whose liveliness token vanished; its bookings were released at ``now``;
* ``["run", run id]``: first, the run the journal is of. A service of another run refuses it (a stale journal
  left in a reused folder would otherwise replay an earlier run's bookings and clock into this one's).

A record cut short by a crash was never answered (the reply follows the fsync), so recovery drops it, and the
file is truncated to its last whole record before the service appends again.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path

import msgpack

from voronav.reservation.batch import handle_batch
from voronav.reservation.table import ReservationTable
from voronav.world.messages import MessageError, RequestBatch, ReservationRequest, decode

_LEN = struct.Struct("<I")
MAX_RECORD = 64 * 1024 * 1024  # a longer length prefix is a damaged file, not a record


class JournalError(Exception):
    """A journal that cannot be read back (not a torn tail: damage in the middle)."""


@dataclass
class Recovered:
    """What a replay of the journal rebuilt."""

    table: ReservationTable
    now: float
    records: int  # the table's records replayed (the run's record is none of them)
    torn: bool  # the file ended inside a record (dropped: it was never answered)
    released: list[tuple[int, list[int]]]
    of_run: str | None = None  # the run its first record names (None: a journal written without one)


def read_records(path: str | Path) -> tuple[list[list], int, bool]:
    """(records, bytes of whole records, torn tail) of a journal file; [] for a missing file."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return [], 0, False
    out, pos = [], 0
    while pos < len(data):
        if pos + _LEN.size > len(data):
            return out, pos, True
        (n,) = _LEN.unpack_from(data, pos)
        if n > MAX_RECORD:
            raise JournalError(f"{path}: record at byte {pos} claims {n} bytes")
        if pos + _LEN.size + n > len(data):
            return out, pos, True
        try:
            rec = msgpack.unpackb(data[pos + _LEN.size: pos + _LEN.size + n], raw=False)
        except Exception as exc:  # msgpack raises several unrelated types for garbage
            raise JournalError(f"{path}: record at byte {pos} does not decode: {exc}") from None
        if type(rec) is not list or not rec or rec[0] not in ("batch", "req", "lost", "run"):
            raise JournalError(f"{path}: record at byte {pos} is not a journal record")
        out.append(rec)
        pos += _LEN.size + n
    return out, pos, False


def apply(table: ReservationTable, rec: list, now: float):
    """Apply one record to ``table``; (what it returned, the service's clock after it)."""
    kind = rec[0]
    try:
        if kind == "run":
            return None, now
        if kind == "batch":
            batch = decode(rec[1], RequestBatch)
            return handle_batch(table, batch), max(now, batch.t)
        if kind == "req":
            return table.handle(decode(rec[2], ReservationRequest), float(rec[1])), now
        return table.release_robot(int(rec[1]), float(rec[2])), now
    except (MessageError, TypeError, ValueError, IndexError) as exc:
        raise JournalError(f"a {kind} record does not apply: {exc}") from None


def journal_run(records: list[list]) -> str | None:
    """The run a journal's records say they are of (its first record); None for a journal without one."""
    return str(records[0][1]) if records and records[0][0] == "run" and len(records[0]) > 1 else None


def replay(path: str | Path, corridor_ids, robots=None, run: str | None = None) -> Recovered:
    """A fresh table with every record of the journal at ``path`` applied, in order. With ``run``: JournalError
    naming both runs when the journal is of another run."""
    table = ReservationTable(corridor_ids, robots=robots)
    records, _, torn = read_records(path)
    of = journal_run(records)
    if run is not None and of is not None and of != run:
        raise JournalError(f"{path} is the journal of run {of!r}, not of run {run!r} (remove it to start empty)")
    now = 0.0
    released = []
    for rec in records:
        out, now = apply(table, rec, now)
        if rec[0] == "lost":
            released.append((int(rec[1]), out))
    return Recovered(table, now, len(records) - (of is not None), torn, released, of)


class Journal:
    """Appends records and makes each durable (write + fsync) before it returns."""

    def __init__(self, path: str | Path, run: str | None = None) -> None:
        """Append to the journal at ``path`` (created when missing); a new one starts with ``run``'s record."""
        self.path = Path(path)
        _, whole, torn = read_records(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o600)
        if torn:  # drop the torn tail, so that new records follow whole ones
            os.ftruncate(self._fd, whole)
        os.lseek(self._fd, whole, os.SEEK_SET)
        self.appended = 0
        if whole == 0 and run is not None:
            self.append(["run", str(run)])

    def append(self, rec: list) -> None:
        data = msgpack.packb(rec, use_bin_type=True)
        buf = _LEN.pack(len(data)) + data
        view = memoryview(buf)
        while view:
            view = view[os.write(self._fd, view):]
        os.fsync(self._fd)
        self.appended += 1

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
