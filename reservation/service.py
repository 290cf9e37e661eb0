"""The reservation service: a Zenoh queryable around the reservation table (``voronav reservation``).

* ``get <root>/reservation/handle`` with a RequestBatch (what the world delivers after the channel model) or a
  single ReservationRequest (any client) as payload: the ReplyBatch or ReservationReply, handled one query at a
  time (a lock serializes bookings, so two robots can never both be granted opposite directions); a payload that
  does not decode gets ``reply_err`` naming what is wrong, and changes nothing.
* ``get <root>/reservation/corridor/<id>`` (or ``.../corridor/*``): each corridor's state as JSON, the paper's
  record ``(status, direction, start, end)`` plus its holders.
* A robot whose liveliness token disappears loses its bookings.

Sim time comes from the requests: a batch carries the world's time; a lone request is handled at the latest
time the service has seen.
"""

from __future__ import annotations

import json
import threading
from contextlib import ExitStack

import zenoh

from voronav.reservation.batch import handle_batch
from voronav.reservation.table import ReservationError, ReservationTable
from voronav.world.bus import BusError, Inbox, fetch_run_info, open_session
from voronav.world.corridors import scenario_corridors
from voronav.world.defaults import WORLD_WAIT
from voronav.world.keys import KeyExprError, Keys
from voronav.world.messages import MessageError, RequestBatch, ReservationRequest, decode, encode
from voronav.world.scenario import scenario_from_dict


class ReservationService:
    """The service's state: the table, the latest sim time, counters. Query handlers call into it."""

    def __init__(self, corridor_ids: list[int], keys: Keys) -> None:
        self.table = ReservationTable(corridor_ids)
        self.keys = keys
        self.now = 0.0
        self.lock = threading.Lock()
        self.inbox = Inbox()
        self.released: list[tuple[int, list[int]]] = []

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

    def _reply_handle(self, query: zenoh.Query) -> None:
        payload = query.payload
        if payload is None:
            self.inbox.drop("empty")
            query.reply_err(json.dumps({"error": "no payload: send a RequestBatch or a ReservationRequest"}))
            return
        try:
            msg = decode(bytes(payload))
        except MessageError as exc:
            self.inbox.drop("malformed")
            query.reply_err(json.dumps({"error": str(exc)}))
            return
        with self.lock:
            if isinstance(msg, RequestBatch):
                self.now = max(self.now, msg.t)
                out = handle_batch(self.table, msg)
            elif isinstance(msg, ReservationRequest):
                out = self.table.handle(msg, self.now)
            else:
                self.inbox.drop("unexpected")
                query.reply_err(json.dumps({"error": f"expected a resv_batch or resv_req, got {msg.TAG}"}))
                return
        query.reply(self.keys.reservation, encode(out))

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
        with self.lock:
            freed = self.table.release_robot(robot, self.now)
            self.released.append((robot, freed))


def serve(run: str, connect: str, *, stop: threading.Event | None = None, timeout: float = WORLD_WAIT,
          log=print) -> int:
    """Run the service for run ``run`` until ``stop`` is set or the run's result is published; exit code."""
    keys = Keys(run)
    stop = stop or threading.Event()
    with open_session(connect) as session:
        try:
            info = fetch_run_info(session, keys, timeout, stop=stop)
        except (BusError, MessageError) as exc:
            log(f"voronav reservation: {exc}")
            return 2
        sc = scenario_from_dict(info.scenario, source=info.scenario.get("source", "bus"))
        corridors = scenario_corridors(sc)
        service = ReservationService([c.id for c in corridors], keys)
        with ExitStack() as entities:  # undeclared in reverse order when the service ends
            for entity in (
                    session.declare_queryable(keys.reservation, service.on_query),
                    session.declare_queryable(keys.all_corridors, service.on_query),
                    session.liveliness().declare_subscriber(keys.alive_agents, service.on_liveliness),
                    session.declare_subscriber(keys.result, lambda _s: stop.set()),
                    session.liveliness().declare_subscriber(
                        keys.alive_world, lambda s: stop.set() if s.kind == zenoh.SampleKind.DELETE else None),
                    session.liveliness().declare_token(keys.alive_service)):
                entities.callback(entity.undeclare)
            log(f"voronav reservation: serving {len(corridors)} corridors for run {run}")
            while not stop.wait(0.2):
                pass
        if service.inbox.total:
            log(f"voronav reservation: dropped {dict(service.inbox.dropped)}")
    return 0
