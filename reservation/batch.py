"""The reservation service's one operation on its table: answer a batch of requests at one sim time.

The Zenoh service and the in-process runner both call :func:`handle_batch`, so both answer alike.
"""

from __future__ import annotations

from voronav.reservation.table import ReservationTable
from voronav.world.messages import CorridorState, ReplyBatch, RequestBatch


def handle_batch(table: ReservationTable, batch: RequestBatch) -> ReplyBatch:
    """Every request of ``batch`` handled in order at ``batch.t``; the replies, running totals and the state."""
    replies = [table.handle(req, batch.t) for req in batch.requests]
    stats = table.stats()
    states = [CorridorState.from_status(s) for s in table.snapshot(batch.t)]
    return ReplyBatch(t=batch.t, replies=replies, granted=stats.get("granted", 0), denied=stats.get("denied", 0),
                      expired=stats.get("expired", 0), corridors=states)
