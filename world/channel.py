"""The radio channel model: delay, jitter and loss per channel, in ticks, seeded.

The world applies this model to what robots broadcast (beacons) and to reservation traffic, in the world process
and in the in-process runner alike, so both give the same deliveries for the same seed. A message sent at tick k
is delivered at tick ``k + 1 + d`` where ``d = round((delay + U(-jitter, +jitter)) / dt)`` clamped at 0: the one
tick is structural (in lockstep a message sent while answering tick k reaches others when they answer tick
k + 1). Each delivery (each receiver of a broadcast) draws its own loss and jitter.
"""

from __future__ import annotations

import heapq
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from voronav.world.scenario import ChannelSpec


@dataclass
class ChannelStats:
    sent: int = 0
    delivered: int = 0
    dropped: int = 0


@dataclass
class Channel:
    """One channel's queue: ``send`` at a tick, ``deliver`` what is due at a tick (in send order per due tick)."""

    spec: ChannelSpec
    dt: float
    rng: np.random.Generator
    stats: ChannelStats = field(default_factory=ChannelStats)
    _queue: list = field(default_factory=list)
    _counter: int = 0
    # without jitter every delivery takes the same ticks, so deliveries fall due in send order: a FIFO in place of
    # the heap (the same order, (due, send counter)); anything sent out of that order still goes to the heap
    _fifo: deque = field(default_factory=deque)

    def __post_init__(self) -> None:
        self._fixed = None if self.spec.jitter_ms > 0 else self.delay_ticks()  # no jitter: no draw

    def delay_ticks(self) -> int:
        """Draw one delivery's extra delay in ticks (jitter uniform in ±jitter_ms)."""
        delay = self.spec.delay_ms
        if self.spec.jitter_ms > 0:
            delay += float(self.rng.uniform(-self.spec.jitter_ms, self.spec.jitter_ms))
        return max(0, int(round(delay / 1000.0 / self.dt)))

    def send(self, tick: int, receiver: int, message: Any) -> bool:
        """Queue ``message`` for ``receiver``; False if the channel lost it."""
        self.stats.sent += 1
        if self.spec.loss > 0 and float(self.rng.random()) < self.spec.loss:
            self.stats.dropped += 1
            return False
        if self._fixed is not None:
            due = tick + 1 + self._fixed
            if not self._fifo or self._fifo[-1][0] <= due:
                self._fifo.append((due, self._counter, receiver, message))
                self._counter += 1
                return True
        else:
            due = tick + 1 + self.delay_ticks()
        heapq.heappush(self._queue, (due, self._counter, receiver, message))
        self._counter += 1
        return True

    def deliver(self, tick: int) -> list[tuple[int, Any]]:
        """(receiver, message) pairs due at or before ``tick``, oldest first."""
        out = []
        q, fifo = self._queue, self._fifo
        while True:
            take_fifo = bool(fifo) and fifo[0][0] <= tick
            take_heap = bool(q) and q[0][0] <= tick
            if take_fifo and take_heap:  # both due: the older (due tick, then send order) first
                take_heap = q[0][:2] < fifo[0][:2]
                take_fifo = not take_heap
            if take_fifo:
                _, _, receiver, message = fifo.popleft()
            elif take_heap:
                _, _, receiver, message = heapq.heappop(q)
            else:
                break
            out.append((receiver, message))
        self.stats.delivered += len(out)
        return out

    def pending(self) -> int:
        return len(self._queue) + len(self._fifo)


def make_channels(beacons: ChannelSpec, reservation: ChannelSpec, dt: float, seed: int) -> tuple[Channel, Channel]:
    """The beacon and reservation channels with independent generators derived from one seed."""
    seq = np.random.SeedSequence([int(seed), 0xC4A7])
    g_beacon, g_resv = (np.random.default_rng(s) for s in seq.spawn(2))
    return Channel(beacons, dt, g_beacon), Channel(reservation, dt, g_resv)
