"""One MCAP file per run: ground truth, commands, delivered messages, reservation traffic, agent telemetry,
events, the final summary, and Foxglove scene topics; the resolved config as metadata.

Every topic Foxglove should read is ``json`` with a ``jsonschema`` schema in the file, so its panels work on a
run as recorded: the 3D panel draws the ``/scene/*`` topics (``foxglove.SceneUpdate``), the Plot panel plots
per-robot fields by message path (``/robot/3/state.v``, ``/robot/3/step.cost_to_go``), the Log panel lists
the events (``foxglove.Log``). One topic per robot, so that a plot needs no message-path filter; the voronav
schemas are in ``world/data/schemas/``. The bulk analysis topics stay msgpack (schema-less and compact; read
them with :func:`voronav.tools.runfile.load_run` or any msgpack reader): ``/world/state`` is the exact ground
truth that ``load_run`` reads, ``/robot/<id>/state`` a rounded per-robot copy for plotting. Log times are sim
time. ``docs/foxglove-layout.json`` is a Foxglove layout for these topics.

==========================  ========  ========================================================================
topic                       encoding  one message per
==========================  ========  ========================================================================
``/world/state``            msgpack   tick: every robot's ground truth (pose, v, omega, flags, odometer)
``/robot/<id>/state``       json      robot and tick: its ground truth, rounded (``voronav.RobotState``)
``/robot/<id>/step``        json      robot and tick it answered: command, cost-to-go, compute time, status,
                                      neighbours, replans (``voronav.RobotStep``)
``/world/events``           json      event: contact, arrival, stall, death (``voronav.Event``)
``/world/log``              json      event, as a ``foxglove.Log`` line for Foxglove's Log panel
``/agent/path``             msgpack   new chosen path of a robot
``/radio/beacons``          msgpack   tick: the beacon deliveries (sender, seq, sent at, recipients)
``/reservation/requests``   msgpack   tick with requests: what the channel delivered to the service
``/reservation/replies``    msgpack   tick with requests: the service's replies, totals, corridor states
``/run/summary``            msgpack   run: metrics, end reason, channel counters (written last)
``/scene/map``              json      ``foxglove.SceneUpdate``: the map (once)
``/scene/robots``           json      ``foxglove.SceneUpdate``: every robot, each ``scene_period`` (default:
                                      every tick, the state's 10 Hz) and at the end
``/scene/bvc``              json      ``foxglove.SceneUpdate``: the robots' cells, on the ticks the robots
                                      send them (:func:`scene_every`: every 0.5 s) and at the end
``/scene/paths``            json      ``foxglove.SceneUpdate``: a robot's new chosen path
``/scene/corridors``        json      ``foxglove.SceneUpdate``: the corridors' reservation state, per batch
==========================  ========  ========================================================================

Recordings from before the JSON telemetry have ``/agent/step`` (msgpack, all robots on one topic) instead of
the ``/robot/<id>/step`` topics, ``/world/events`` in msgpack, and no ``/robot/<id>/state`` or ``/world/log``;
``load_run`` reads both layouts.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import msgpack
import msgspec
import numpy as np
from mcap.writer import Writer

from voronav.world import scene
from voronav.world.corridors import Corridor
from voronav.world.fleet import Deliveries, FleetSim, state_arrays
from voronav.world.messages import ReplyBatch, ReservationRequest, RobotStatus, StepReply
from voronav.world.provenance import provenance
from voronav.world.scenario import Scenario, scenario_to_dict
from voronav.world.sim import Event, WorldState

STATE, EVENTS, PATH, LOG = "/world/state", "/world/events", "/agent/path", "/world/log"
BEACONS, REQUESTS, REPLIES, SUMMARY = "/radio/beacons", "/reservation/requests", "/reservation/replies", \
    "/run/summary"
STEP = "/agent/step"  # recordings before the per-robot step topics: every robot's steps, msgpack
BVC_PERIOD = 0.5  # s between the cell polygons the robots send (for drawing; see scene_every)

SCENE_MAP, SCENE_ROBOTS, SCENE_PATHS, SCENE_BVC, SCENE_CORRIDORS = (
    "/scene/map", "/scene/robots", "/scene/paths", "/scene/bvc", "/scene/corridors")
MSGPACK_TOPICS = (STATE, PATH, BEACONS, REQUESTS, REPLIES, SUMMARY)
SCENE_TOPICS = (SCENE_MAP, SCENE_ROBOTS, SCENE_PATHS, SCENE_BVC, SCENE_CORRIDORS)
STATUS_NAMES = {int(s): s.name.lower() for s in RobotStatus}  # driving, arrived, waiting, stopped, making_way

ROBOT_STATE_SCHEMA, ROBOT_STEP_SCHEMA = "voronav.RobotState", "voronav.RobotStep"
EVENT_SCHEMA = "voronav.Event"
STATE_DECIMALS = 4  # /robot/<id>/state is for plots: 0.1 mm and 1e-4 rad will do, and short numbers compress
# events in Foxglove's Log panel: contacts are warnings, a death an error, the rest information
EVENT_LEVELS = {"contact_robot": scene.LOG_WARNING, "contact_obstacle": scene.LOG_WARNING,
                "stall": scene.LOG_WARNING, "died": scene.LOG_ERROR, "arrival": scene.LOG_INFO}


def robot_state_topic(robot: int) -> str:
    return f"/robot/{int(robot)}/state"


def robot_step_topic(robot: int) -> str:
    return f"/robot/{int(robot)}/step"


def robot_of_topic(topic: str) -> tuple[int, str] | None:
    """(robot, "state" | "step") for a per-robot topic ``/robot/<id>/<kind>``, else None."""
    parts = topic.split("/")
    if len(parts) == 4 and parts[0] == "" and parts[1] == "robot" and parts[3] in ("state", "step"):
        try:
            return int(parts[2]), parts[3]
        except ValueError:
            return None
    return None


@cache
def schema_bytes(name: str) -> bytes:
    """The shipped JSON schema ``name`` (``world/data/schemas/<name>.json``), byte for byte."""
    return resources.files("voronav.world").joinpath("data", "schemas", f"{name}.json").read_bytes()


def _ns(t: float) -> int:
    return max(0, int(round(t * 1e9)))


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _plain(obj: Any) -> Any:
    """numpy scalars and arrays as the Python values JSON takes (the encoder's hook for what it does not know)."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise NotImplementedError(f"cannot record a {type(obj).__name__} as JSON")


# msgspec's JSON encoder: the same JSON as json.dumps(separators=(",", ":")) up to how a float is spelled (1e-05
# is 0.00001), at a ninth of its cost (the world of a process fleet spent an eighth of its CPU in json.dumps).
# NaN and infinities become null: JSON has no such numbers (Foxglove would reject the message), and a recording
# should not die of one odd value.
_JSON = msgspec.json.Encoder(enc_hook=_plain)


def _dumps(obj: Any) -> bytes:
    return _JSON.encode(obj)


def scene_every(dt: float) -> int:
    """Ticks between the cell polygons the robots send (they send it on those ticks only; drawing it is all it
    is for). The recorder draws the cells on those ticks."""
    return max(1, int(round(BVC_PERIOD / dt)))


def event_dict(ev: Event) -> dict:
    return {"t": ev.t, "kind": ev.kind, "robot": ev.robot, "other": ev.other, "detail": ev.detail}


def event_log(ev: Event) -> dict:
    """An event as a ``foxglove.Log`` line, named ``robot/<id>`` so that the Log panel can filter by robot."""
    text = ev.kind.replace("_", " ")
    if ev.other >= 0:
        text += f" with robot {ev.other}"
    if ev.detail:
        text += f": {ev.detail}"
    return scene.log_message(ev.t, EVENT_LEVELS.get(ev.kind, scene.LOG_INFO), f"robot {ev.robot} {text}",
                             f"robot/{ev.robot}")


def robot_state_dicts(st: WorldState, tick: int) -> list[dict]:
    """One ``voronav.RobotState`` message per robot of ``st``, in row order (floats rounded to STATE_DECIMALS;
    arrival_time -1 until arrived)."""
    r = STATE_DECIMALS
    t = round(float(st.t), 6)
    cols = [np.round(a, r).tolist() for a in (st.x, st.y, st.theta, st.v, st.omega, st.odometer)]
    arrival = np.round(np.where(np.isnan(st.arrival_time), -1.0, st.arrival_time), 6).tolist()
    touching: dict[int, list[int]] = {}
    for a, b in sorted(st.touching):
        touching.setdefault(int(a), []).append(int(b))
        touching.setdefault(int(b), []).append(int(a))
    out = []
    for i, rid in enumerate(st.ids.tolist()):
        out.append({"robot": rid, "tick": tick, "t": t, "x": cols[0][i], "y": cols[1][i], "theta": cols[2][i],
                    "v": cols[3][i], "omega": cols[4][i], "odometer": cols[5][i],
                    "arrived": bool(st.arrived[i]), "collided": bool(st.collided[i]),
                    "alive": bool(st.alive[i]), "touching_obstacle": bool(st.touching_obstacle[i]),
                    "arrival_time": arrival[i],
                    "touching": touching.get(rid, [])})
    return out


def step_dict(s: StepReply, cost_to_go: float | None) -> dict:
    """A robot's step as a ``voronav.RobotStep`` message (exact values: ``load_run`` reads them back).
    ``remaining`` is there only on the ticks it was measured and ``cost_to_go`` from the first measurement on
    (a plot then has no points where there is no value); ``costs`` lists the candidates that have a path."""
    out = {"robot": s.robot, "tick": s.tick, "t": s.t, "v": s.v, "omega": s.omega, "tick_ms": s.tick_ms,
           "replans": s.replans, "status": s.status, "neighbours": s.neighbours, "path_id": s.path_id,
           "requests": len(s.requests),
           "costs": [{"candidate": i, "cost": c} for i, c in enumerate(s.costs) if c is not None]}
    out["wait"] = s.wait
    out["wait_on"] = s.wait_on
    if s.wait_corridor is not None:
        out["wait_corridor"] = s.wait_corridor
    if s.remaining is not None:
        out["remaining"] = s.remaining
    if cost_to_go is not None:
        out["cost_to_go"] = cost_to_go
    return out


class RunRecorder:
    """A :class:`world.fleet.Sink` that writes the run to ``path`` (see the module docstring).

    ``scene_period`` is how often (sim seconds) the robots are drawn on ``/scene/robots``; None (the default)
    draws them every tick, at the rate of the state, so Foxglove's 3D panel moves them as smoothly as it can.
    The cells are drawn when the robots send them (:func:`scene_every`), whatever ``scene_period``.
    The file is flushed every ``flush_every`` wall seconds so that a crash loses at most that much.
    """

    def __init__(self, path: str | Path, scenario: Scenario, corridors: tuple[Corridor, ...], *,
                 meta: Mapping[str, Any] | None = None, scene_period: float | None = None,
                 flush_every: float = 2.0) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, chunk_size=256 * 1024)
        self._writer.start(profile="", library="voronav")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        for topic in MSGPACK_TOPICS:
            self._channels[topic] = self._writer.register_channel(topic, "msgpack", 0)
        for topic in SCENE_TOPICS:
            self._json_channel(topic, scene.SCENE_SCHEMA_NAME, scene.scene_schema_bytes())
        self._json_channel(EVENTS, EVENT_SCHEMA, schema_bytes(EVENT_SCHEMA))
        self._json_channel(LOG, scene.LOG_SCHEMA_NAME, scene.log_schema_bytes())
        ids = [int(a.id) for a in scenario.agents]
        for rid in ids:  # every robot's topics up front: they exist even for a robot that never answers
            self._robot_channels(rid)
        self._seq = 0
        self.scenario = scenario
        self.corridors = corridors
        self._corridor_dicts = [{"id": c.id, "polygon": list(c.polygon.exterior.coords),
                                 "centreline": [list(p) for p in c.centreline]} for c in corridors]
        self._corridor_by_id = {d["id"]: d for d in self._corridor_dicts}
        self._corridor_state: dict[int, dict] = {}  # what the replies topic last recorded of each corridor
        self._corridor_drawn: dict[int, dict] = {}  # what /scene/corridors last drew of each corridor
        config = {"scenario": json.dumps(scenario_to_dict(scenario)),
                  "corridors": json.dumps([c.to_dict() for c in corridors])}
        config.update({k: str(v) for k, v in provenance(scenario).items()})  # the code that made the run
        config.update({k: str(v) for k, v in (meta or {}).items()})
        self._writer.add_metadata("config", config)
        self.robots_every = 1 if scene_period is None else max(1, int(round(scene_period / scenario.dt)))
        self.bvc_every = scene_every(scenario.dt)  # the robots' bvc_every: they send cells on these ticks
        self.flush_every = flush_every
        self._last_flush = time.monotonic()
        self._finished = False
        obstacles = [list(p.exterior.coords) for p in scenario.world.obstacles]
        self._json(SCENE_MAP, 0.0, scene.map_update(tuple(scenario.world.bounds), obstacles))
        self._json(SCENE_CORRIDORS, 0.0, scene.corridors_update(0.0, self._corridor_dicts, {}))
        self._status = {rid: "driving" for rid in ids}
        self._cost_to_go: dict[int, float] = {}  # each robot's last measured cost-to-go
        self._bvc: dict[int, list] = {}
        self._undrawn: WorldState | None = None  # the last state, when it is not on /scene/robots yet
        self._initial_written = False

    # ------------------------------------------------------------------ writing
    def _json_channel(self, topic: str, schema_name: str, schema: bytes) -> None:
        if schema_name not in self._schemas:
            self._schemas[schema_name] = self._writer.register_schema(schema_name, "jsonschema", schema)
        self._channels[topic] = self._writer.register_channel(topic, "json", self._schemas[schema_name])

    def _robot_channels(self, robot: int) -> tuple[str, str]:
        """Robot ``robot``'s state and step topics, registered on first use."""
        topics = robot_state_topic(robot), robot_step_topic(robot)
        if topics[0] not in self._channels:
            self._json_channel(topics[0], ROBOT_STATE_SCHEMA, schema_bytes(ROBOT_STATE_SCHEMA))
            self._json_channel(topics[1], ROBOT_STEP_SCHEMA, schema_bytes(ROBOT_STEP_SCHEMA))
        return topics

    def _write(self, topic: str, t: float, data: bytes) -> None:
        ns = _ns(t)
        self._writer.add_message(self._channels[topic], log_time=ns, data=data, publish_time=ns,
                                 sequence=self._seq)
        self._seq += 1

    def _msg(self, topic: str, t: float, obj: Any) -> None:
        self._write(topic, t, _pack(obj))

    def _json(self, topic: str, t: float, obj: Any) -> None:
        self._write(topic, t, _dumps(obj))

    def _state(self, st: WorldState, tick: int) -> None:
        self._msg(STATE, st.t, {"tick": tick, **state_arrays(st)})
        for msg in robot_state_dicts(st, tick):
            self._json(self._robot_channels(msg["robot"])[0], st.t, msg)

    def _event(self, t: float, ev: Event, tick: int) -> None:
        self._json(EVENTS, t, {**event_dict(ev), "tick": tick})
        self._json(LOG, t, event_log(ev))

    def _draw_robots(self, st: WorldState) -> None:
        status = []
        for i, rid in enumerate(st.ids):
            rid = int(rid)
            if st.collided[i]:
                status.append("collided")
            elif not st.alive[i]:
                status.append("dead")
            elif st.arrived[i] and self._status.get(rid) != "making_way":
                status.append("arrived")
            else:
                status.append(self._status.get(rid, "driving"))
        self._json(SCENE_ROBOTS, st.t,
                   scene.robots_update(st.t, st.ids, st.x, st.y, st.theta, st.radius, status))
        self._undrawn = None

    def _draw_cells(self, t: float) -> None:
        entities: list = []
        deletions: list = []
        for rid in sorted(self._bvc):
            upd = scene.bvc_update(t, rid, [tuple(p) for p in self._bvc[rid]])
            entities += upd["entities"]
            deletions += upd["deletions"]
        self._json(SCENE_BVC, t, {"deletions": deletions, "entities": entities})

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_every:
            self._writer.flush()  # ends the chunk in progress and writes it: a crash loses at most this interval
            self._last_flush = now

    # ------------------------------------------------------------------ the Sink protocol
    def on_service(self, t: float, requests: list[ReservationRequest], result: ReplyBatch) -> None:
        self._msg(REQUESTS, t, {"t": t, "requests": [_fields(r) for r in requests]})
        # only the corridors whose state changed: a map with hundreds of corridors would otherwise write all of
        # them at every batch (``RunData.corridor_states`` adds the changes up again)
        changed = []
        for c in result.corridors:
            d = c.to_dict()
            if self._corridor_state.get(c.corridor) != d:
                self._corridor_state[c.corridor] = d
                changed.append(d)
        self._msg(REPLIES, t, {"t": t, "replies": [_fields(r) for r in result.replies],
                               "granted": result.granted, "denied": result.denied, "expired": result.expired,
                               "corridors": changed, "changed_only": True})
        states, drawn = {}, []
        for d in changed:
            holder = d["holders"][0]["robot"] if d.get("holders") else -1
            state = {"status": d["status"], "direction": d["direction"], "holder": holder}
            if self._corridor_drawn.get(d["corridor"]) != state:  # the picture changes: redraw this one
                self._corridor_drawn[d["corridor"]] = state
                states[int(d["corridor"])] = state
                drawn.append(self._corridor_by_id[int(d["corridor"])])
        if drawn:
            self._json(SCENE_CORRIDORS, t, scene.corridors_update(t, drawn, states))

    def on_tick(self, fleet: FleetSim, deliveries: Deliveries, steps: Mapping[int, StepReply],
                events: list[Event]) -> None:
        t = deliveries.t
        if not self._initial_written:
            self._initial_written = True
            self._state(fleet.initial_state, -1)
        beacons = [[b.robot, b.seq, b.t, b.x, b.y, rec] for batch in deliveries.batches.values()
                   for b, rec in zip(batch.beacons, batch.recipients)]
        if beacons:
            self._msg(BEACONS, t, {"tick": deliveries.tick, "t": t, "deliveries": beacons})
        bvc_tick = deliveries.tick % self.bvc_every == 0
        for rid in sorted(steps):
            s = steps[rid]
            if s.remaining is not None:
                self._cost_to_go[rid] = s.remaining
            self._json(self._robot_channels(rid)[1], t, step_dict(s, self._cost_to_go.get(rid)))
            self._status[rid] = STATUS_NAMES.get(s.status, "driving")
            if s.path:
                self._msg(PATH, t, {"robot": rid, "t": t, "path_id": s.path_id, "points": s.path})
                self._json(SCENE_PATHS, t, scene.path_update(t, rid, [tuple(p) for p in s.path]))
            if bvc_tick:  # robots send their cell on these ticks only
                self._bvc[rid] = s.bvc
        st = fleet.state
        self._state(st, deliveries.tick)
        for ev in events:
            self._event(ev.t, ev, deliveries.tick)
        self._undrawn = st
        if deliveries.tick % self.robots_every == 0:
            self._draw_robots(st)
        if bvc_tick:
            self._draw_cells(st.t)
        self._maybe_flush()

    def on_kill(self, t: float, event: Event) -> None:
        self._event(t, event, -1)

    # ------------------------------------------------------------------ the end
    def finish(self, summary: Mapping[str, Any]) -> Path:
        """Write the summary, the MCAP footer, and close the file (idempotent)."""
        if self._finished:
            return self.path
        self._finished = True
        if self._undrawn is not None:  # the run ended between drawings: show where the robots ended up
            last = self._undrawn
            self._draw_robots(last)
            self._draw_cells(last.t)
        self._msg(SUMMARY, float(summary.get("sim_time") or 0.0), dict(summary))
        self._writer.finish()
        self._file.close()
        return self.path


def _fields(msg) -> dict:
    return {k: getattr(msg, k) for k in msg.__dataclass_fields__}
