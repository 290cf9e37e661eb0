"""The reservation service: a Zenoh queryable around the reservation table (``voronav reservation``).

* ``get <root>/reservation/handle`` with a RequestBatch (what the world delivers after the channel model) or a
  single ReservationRequest (any client) as payload: the ReplyBatch or ReservationReply, handled one query at a
  time (a lock serializes bookings, so two robots can never both be granted opposite directions); a payload that
  does not decode gets ``reply_err`` naming what is wrong, and changes nothing.
* ``get <root>/reservation/corridor/<id>`` (or ``.../corridor/*``): each corridor's state as JSON, the paper's
  record ``(status, direction, start, end)`` plus its holders.
* A robot whose liveliness token disappears loses its bookings.

Sim time comes from the requests: a batch carries the world's time; a lone request is handled at the latest
time the service has seen. A batch whose time goes backwards, or runs ahead of the world's clock (its progress,
once per sim second) by more than ``CLOCK_SLACK``, is refused whole; a request for a robot that is not in the run
gets an ERROR reply. Only a result that decodes as this run's summary ends the service.

With ``journal`` every input that changes the table is written and fsynced before the reply
(``reservation/journal.py``); a service started on an existing journal replays it first, so a restarted service
has exactly the state the dead one had.
"""

from __future__ import annotations

import json
import threading
from contextlib import ExitStack

import zenoh

from voronav.reservation.journal import Journal, JournalError, apply, replay
from voronav.reservation.table import ReservationError, ReservationTable
from voronav.world.bus import BusError, Inbox, fetch_run_info, is_result_of, open_session, start_retry_until
from voronav.world.corridors import scenario_corridors
from voronav.world.defaults import WORLD_WAIT
from voronav.world.keys import KeyExprError, Keys
from voronav.world.messages import (
    MessageError,
    Progress,
    RequestBatch,
    ReservationRequest,
    decode,
    encode,
)
from voronav.world.scenario import scenario_from_dict

CLOCK_SLACK = 5.0  # sim s a batch may run ahead of the world's last progress (published once per sim second)


class ReservationService:
    """The service's state: the table, the latest sim time, counters. Query handlers call into it."""

    def __init__(self, corridor_ids: list[int], keys: Keys, *, robots=None, journal: str | None = None) -> None:
        self.keys = keys
        self.robots = None if robots is None else frozenset(int(r) for r in robots)
        self.now = 0.0
        self.world_t = 0.0  # the world's clock by its progress messages
        self.lock = threading.Lock()
        self.inbox = Inbox()
        self.released: list[tuple[int, list[int]]] = []
        self.recovered = 0  # journal records replayed at start-up
        self.closed = False  # closing: callbacks still in flight change nothing (the journal is shut)
        self.journal = None
        if journal is not None:
            rec = replay(journal, corridor_ids, self.robots, run=keys.run)
            self.table, self.now, self.recovered = rec.table, rec.now, rec.records
            self.released = rec.released
            self.world_t = self.now
            self.journal = Journal(journal, run=keys.run)
        else:
            self.table = ReservationTable(corridor_ids, robots=self.robots)

    def _apply(self, rec: list):
        """Journal ``rec`` (durably), then apply it: the journal never holds less than what was answered."""
        if self.journal is not None:
            self.journal.append(rec)
        out, self.now = apply(self.table, rec, self.now)
        return out

    def on_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        try:
            if "/reservation/corridor/" in key:
                self._reply_state(query, key)
            else:
                self._reply_handle(query)
        except Exception as exc:  # a handler must never take the service down
            self.inbox.drop("handler")
            query.reply_err(json.dumps({"error": f"{type(exc).__name__}: {exc}"}))

    def _refuse(self, query: zenoh.Query, where: str, error: str) -> None:
        self.inbox.drop(where)
        query.reply_err(json.dumps({"error": error}))

    def _reply_handle(self, query: zenoh.Query) -> None:
        payload = query.payload
        if payload is None:
            self._refuse(query, "empty", "no payload: send a RequestBatch or a ReservationRequest")
            return
        data = bytes(payload)
        try:
            msg = decode(data)
        except MessageError as exc:
            self._refuse(query, "malformed", str(exc))
            return
        if not isinstance(msg, (RequestBatch, ReservationRequest)):
            self._refuse(query, "unexpected", f"expected a resv_batch or resv_req, got {msg.TAG}")
            return
        with self.lock:
            if self.closed:
                self._refuse(query, "closing", "the reservation service is stopping")
                return
            if isinstance(msg, RequestBatch):
                if msg.t < self.now - 1e-9:
                    self._refuse(query, "time backwards", f"batch time {msg.t} is before the service's {self.now}")
                    return
                ahead = max(self.now, self.world_t) + CLOCK_SLACK
                if msg.t > ahead:
                    self._refuse(query, "time ahead", f"batch time {msg.t} runs ahead of the world's clock "
                                                      f"({self.world_t}) by more than {CLOCK_SLACK:g} s")
                    return
                out = self._apply(["batch", data])
            else:
                out = self._apply(["req", self.now, data])
        query.reply(self.keys.reservation, encode(out))

    def on_progress(self, sample: zenoh.Sample) -> None:
        p = self.inbox.decode(sample, Progress, where="progress")
        if p is not None:
            with self.lock:
                self.world_t = max(self.world_t, p.t)

    def _reply_state(self, query: zenoh.Query, key: str) -> None:
        with self.lock:
            if key.rsplit("/", 1)[-1] in ("*", "**"):
                wanted = list(self.table.corridor_ids)
            else:
                try:
                    wanted = [self.keys.corridor_of(key)]
                except KeyExprError as exc:
                    query.reply_err(json.dumps({"error": str(exc)}))
                    return
            try:
                states = [self.table.status(c, self.now) for c in wanted]
            except ReservationError as exc:
                query.reply_err(json.dumps({"error": str(exc)}))
                return
        for st in states:
            query.reply(self.keys.corridor(st["corridor"]), json.dumps({**st, "t": self.now}))

    def on_liveliness(self, sample: zenoh.Sample) -> None:
        if sample.kind != zenoh.SampleKind.DELETE:
            return
        try:
            robot = self.keys.robot_of(str(sample.key_expr))
        except KeyExprError:
            self.inbox.drop("liveliness")
            return
        if self.robots is not None and robot not in self.robots:
            self.inbox.drop("liveliness of a robot not in the run")
            return
        with self.lock:
            if self.closed:  # the service is ending: a robot lost now is the next service's to journal
                return
            freed = self._apply(["lost", robot, self.now])
            self.released.append((robot, freed))

    def close(self) -> None:
        with self.lock:
            self.closed = True
            if self.journal is not None:
                self.journal.close()


def serve(run: str, connect: str, *, stop: threading.Event | None = None, timeout: float = WORLD_WAIT,
          journal: str | None = None, log=print) -> int:
    """Run the service for run ``run`` until ``stop`` is set or the run's result is published; exit code.
    ``journal``: the file to journal to (and to recover from, when it exists)."""
    keys = Keys(run)
    stop = stop or threading.Event()
    with open_session(connect, retry_until=start_retry_until(timeout), stop=stop) as session:
        try:
            info = fetch_run_info(session, keys, timeout, stop=stop)
        except (BusError, MessageError) as exc:
            log(f"voronav reservation: {exc}")
            return 2
        sc = scenario_from_dict(info.scenario, source=info.scenario.get("source", "bus"))
        corridors = scenario_corridors(sc)
        try:
            service = ReservationService([c.id for c in corridors], keys, robots=[a.id for a in sc.agents],
                                         journal=journal)
        except (JournalError, OSError) as exc:
            log(f"voronav reservation: cannot recover from the journal {journal}: {exc}")
            return 3
        if service.recovered:
            log(f"voronav reservation: recovered {service.recovered} journal records (sim time {service.now:g})")

        def on_result(sample) -> None:
            if is_result_of(sample.payload, run):
                stop.set()
            else:
                service.inbox.drop("result")

        with ExitStack() as entities:  # undeclared in reverse order when the service ends
            entities.callback(service.close)
            for entity in (
                    session.declare_queryable(keys.reservation, service.on_query),
                    session.declare_queryable(keys.all_corridors, service.on_query),
                    session.liveliness().declare_subscriber(keys.alive_agents, service.on_liveliness),
                    session.declare_subscriber(keys.result, on_result),
                    session.declare_subscriber(keys.progress, service.on_progress),
                    session.liveliness().declare_subscriber(
                        keys.alive_world, lambda s: stop.set() if s.kind == zenoh.SampleKind.DELETE else None),
                    session.liveliness().declare_token(keys.alive_service)):
                entities.callback(entity.undeclare)
            log(f"voronav reservation: serving {len(corridors)} corridors for run {run}"
                + ("" if journal else " (no journal: a restart would start empty)"))
            while not stop.wait(0.2):
                pass
        if service.inbox.total:
            log(f"voronav reservation: dropped {dict(service.inbox.dropped)}")
    return 0
