"""One MCAP file per run: ground truth, commands, delivered messages, reservation traffic, agent telemetry,
events, the final summary, and Foxglove scene topics; the resolved config as metadata.

Analysis topics are msgpack (schema-less; read them with :func:`read_run` or any msgpack reader). Visual topics
are ``json`` with the ``foxglove.SceneUpdate`` JSON schema, so Foxglove draws them. Log times are sim time.

==========================  ========  ==========================================================================
topic                       encoding  one message per
==========================  ========  ==========================================================================
``/world/state``            msgpack   tick: every robot's ground truth (x, y, theta, v, omega, flags, odometer)
``/world/events``           msgpack   event: contact, arrival, stall, death
``/agent/step``             msgpack   robot and tick: command, remaining cost-to-go, compute time, status
``/agent/path``             msgpack   new chosen path of a robot
``/radio/beacons``          msgpack   tick: the beacon deliveries (sender, seq, sent at, recipients)
``/reservation/requests``   msgpack   tick with requests: what the channel delivered to the service
``/reservation/replies``    msgpack   tick with requests: the service's replies, totals, corridor states
``/run/summary``            msgpack   run: metrics, end reason, channel counters (written last)
``/scene/map`` ...          json      Foxglove SceneUpdate: map, robots, paths, BVCs, corridors
==========================  ========  ==========================================================================
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Mapping

import msgpack
from mcap.writer import Writer

from voronav.world import scene
from voronav.world.corridors import Corridor
from voronav.world.fleet import Deliveries, FleetSim, state_arrays
from voronav.world.messages import ReplyBatch, ReservationRequest, StepReply
from voronav.world.scenario import Scenario, scenario_to_dict
from voronav.world.sim import Event

STATE, EVENTS, STEP, PATH = "/world/state", "/world/events", "/agent/step", "/agent/path"
BEACONS, REQUESTS, REPLIES, SUMMARY = "/radio/beacons", "/reservation/requests", "/reservation/replies", \
    "/run/summary"
SCENE_PERIOD = 0.5  # s between drawings of the robots and their cells

SCENE_MAP, SCENE_ROBOTS, SCENE_PATHS, SCENE_BVC, SCENE_CORRIDORS = (
    "/scene/map", "/scene/robots", "/scene/paths", "/scene/bvc", "/scene/corridors")
MSGPACK_TOPICS = (STATE, EVENTS, STEP, PATH, BEACONS, REQUESTS, REPLIES, SUMMARY)
SCENE_TOPICS = (SCENE_MAP, SCENE_ROBOTS, SCENE_PATHS, SCENE_BVC, SCENE_CORRIDORS)
STATUS_NAMES = {0: "driving", 1: "arrived", 2: "waiting"}


def _ns(t: float) -> int:
    return max(0, int(round(t * 1e9)))


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def scene_every(dt: float) -> int:
    """Ticks between drawings of robots and cells (robots send their cell polygon on those ticks)."""
    return max(1, int(round(SCENE_PERIOD / dt)))


def event_dict(ev: Event) -> dict:
    return {"t": ev.t, "kind": ev.kind, "robot": ev.robot, "other": ev.other, "detail": ev.detail}


class RunRecorder:
    """A :class:`world.fleet.Sink` that writes the run to ``path`` (see the module docstring).

    ``scene_period`` is how often (sim seconds) robots and BVCs are drawn; the analysis topics get every tick.
    The file is flushed every ``flush_every`` wall seconds so that a crash loses at most that much.
    """

    def __init__(self, path: str | Path, scenario: Scenario, corridors: tuple[Corridor, ...], *,
                 meta: Mapping[str, Any] | None = None, scene_period: float = SCENE_PERIOD,
                 flush_every: float = 2.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=256 * 1024)
        self._writer.start(profile="", library="voronav")
        self._channels: dict[str, int] = {}
        for topic in MSGPACK_TOPICS:
            self._channels[topic] = self._writer.register_channel(topic, "msgpack", 0)
        schema = self._writer.register_schema(scene.SCENE_SCHEMA_NAME, "jsonschema", scene.scene_schema_bytes())
        for topic in SCENE_TOPICS:
            self._channels[topic] = self._writer.register_channel(topic, "json", schema)
        self._seq = 0
        self.scenario = scenario
        self.corridors = corridors
        self._corridor_dicts = [{"id": c.id, "polygon": list(c.polygon.exterior.coords),
                                 "centreline": [list(p) for p in c.centreline]} for c in corridors]
        config = {"scenario": json.dumps(scenario_to_dict(scenario)),
                  "corridors": json.dumps([c.to_dict() for c in corridors])}
        config.update({k: str(v) for k, v in (meta or {}).items()})
        self._writer.add_metadata("config", config)
        self.scene_every = max(1, int(round(scene_period / scenario.dt)))
        self.flush_every = flush_every
        self._last_flush = time.monotonic()
        self._finished = False
        obstacles = [list(p.exterior.coords) for p in scenario.world.obstacles]
        self._json(SCENE_MAP, 0.0, scene.map_update(tuple(scenario.world.bounds), obstacles))
        self._json(SCENE_CORRIDORS, 0.0, scene.corridors_update(0.0, self._corridor_dicts, {}))
        self._status = {int(a.id): "driving" for a in scenario.agents}
        self._bvc: dict[int, list] = {}
        self._initial_written = False

    # ------------------------------------------------------------------ writing
    def _write(self, topic: str, t: float, data: bytes) -> None:
        ns = _ns(t)
        self._writer.add_message(self._channels[topic], log_time=ns, data=data, publish_time=ns,
                                 sequence=self._seq)
        self._seq += 1

    def _msg(self, topic: str, t: float, obj: Any) -> None:
        self._write(topic, t, _pack(obj))

    def _json(self, topic: str, t: float, obj: Any) -> None:
        self._write(topic, t, json.dumps(obj, separators=(",", ":")).encode())

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_every:
            self._file.flush()
            self._last_flush = now

    # ------------------------------------------------------------------ the Sink protocol
    def on_service(self, t: float, requests: list[ReservationRequest], result: ReplyBatch) -> None:
        self._msg(REQUESTS, t, {"t": t, "requests": [_fields(r) for r in requests]})
        corridors = json.loads(result.corridors)
        self._msg(REPLIES, t, {"t": t, "replies": [_fields(r) for r in result.replies],
                               "granted": result.granted, "denied": result.denied, "expired": result.expired,
                               "corridors": corridors})
        states = {}
        for c in corridors:
            holder = c["holders"][0]["robot"] if c.get("holders") else -1
            states[int(c["corridor"])] = {"status": c["status"], "direction": c["direction"], "holder": holder}
        self._json(SCENE_CORRIDORS, t, scene.corridors_update(t, self._corridor_dicts, states))

    def on_tick(self, fleet: FleetSim, deliveries: Deliveries, steps: Mapping[int, StepReply],
                events: list[Event]) -> None:
        t = deliveries.t
        if not self._initial_written:
            self._initial_written = True
            self._msg(STATE, 0.0, {"tick": -1, **state_arrays(fleet.initial_state)})
        beacons = [[b.robot, b.seq, b.t, b.x, b.y, rec] for batch in deliveries.batches.values()
                   for b, rec in zip(batch.beacons, batch.recipients)]
        if beacons:
            self._msg(BEACONS, t, {"tick": deliveries.tick, "t": t, "deliveries": beacons})
        for rid in sorted(steps):
            s = steps[rid]
            self._msg(STEP, t, {"robot": s.robot, "tick": s.tick, "t": s.t, "v": s.v, "omega": s.omega,
                                "remaining": s.remaining, "tick_ms": s.tick_ms, "replans": s.replans,
                                "status": s.status, "neighbours": s.neighbours, "path_id": s.path_id,
                                "requests": len(s.requests),
                                "costs": s.costs})
            self._status[rid] = STATUS_NAMES.get(s.status, "driving")
            if s.path:
                self._msg(PATH, t, {"robot": rid, "t": t, "path_id": s.path_id, "points": s.path})
                self._json(SCENE_PATHS, t, scene.path_update(t, rid, [tuple(p) for p in s.path]))
            if deliveries.tick % self.scene_every == 0:  # robots send their cell on these ticks only
                self._bvc[rid] = s.bvc
        st = fleet.state
        self._msg(STATE, st.t, {"tick": deliveries.tick, **state_arrays(st)})
        for ev in events:
            self._msg(EVENTS, ev.t, {**event_dict(ev), "tick": deliveries.tick})
        if deliveries.tick % self.scene_every == 0 or fleet.done:
            status = []
            for i, rid in enumerate(st.ids):
                rid = int(rid)
                if st.collided[i]:
                    status.append("collided")
                elif not st.alive[i]:
                    status.append("dead")
                elif st.arrived[i]:
                    status.append("arrived")
                else:
                    status.append(self._status.get(rid, "driving"))
            self._json(SCENE_ROBOTS, st.t, scene.robots_update(st.t, st.ids, st.x, st.y, st.theta, st.radius,
                                                               status))
            entities: list = []
            deletions: list = []
            for rid in sorted(self._bvc):
                upd = scene.bvc_update(st.t, rid, [tuple(p) for p in self._bvc[rid]])
                entities += upd["entities"]
                deletions += upd["deletions"]
            self._json(SCENE_BVC, st.t, {"deletions": deletions, "entities": entities})
        self._maybe_flush()

    def on_kill(self, t: float, event: Event) -> None:
        self._msg(EVENTS, t, {**event_dict(event), "tick": -1})

    # ------------------------------------------------------------------ the end
    def finish(self, summary: Mapping[str, Any]) -> Path:
        """Write the summary, the MCAP footer, and close the file (idempotent)."""
        if self._finished:
            return self.path
        self._finished = True
        self._msg(SUMMARY, float(summary.get("sim_time") or 0.0), dict(summary))
        self._writer.finish()
        self._file.close()
        return self.path


def _fields(msg) -> dict:
    return {k: getattr(msg, k) for k in msg.__dataclass_fields__}
