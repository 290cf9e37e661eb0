"""Reading a run's MCAP file back: :func:`load_run` gives arrays and tables for notebooks, and
:func:`recompute_metrics` derives the run's metrics from the file alone (what ``voronav report`` prints).

>>> run = load_run("runs/env1-20.mcap")
>>> run.poses.shape          # (ticks + 1, robots, 3): x, y, theta at run.times
>>> run.path_lengths()       # metres driven per robot
>>> recompute_metrics(run).success_rate
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from mcap.reader import make_reader

from voronav.world.errors import VoronavError
from voronav.world.metrics import MetricsRecorder, RunMetrics
from voronav.world.recording import BEACONS, EVENTS, PATH, REPLIES, REQUESTS, STATE, STEP, SUMMARY, robot_of_topic
from voronav.world.scenario import Scenario, scenario_from_dict
from voronav.world.sim import Event, StallDetector, WorldState

_STATE_ARRAYS = ("x", "y", "theta", "v", "omega", "radius", "arrived", "collided", "alive", "odometer",
                 "arrival_time", "touching_obstacle")


class RunFileError(VoronavError):
    """A file that is not a readable voronav run recording."""


@dataclass
class RunData:
    """Everything a run's MCAP holds, as arrays (one row per recorded tick) and lists of dicts."""

    path: Path
    config: dict[str, str]
    ids: np.ndarray  # (N,)
    times: np.ndarray  # (T,)
    ticks: np.ndarray  # (T,), -1 for the initial state
    states: dict[str, np.ndarray]  # name -> (T, N) array, names as in world.sim.WorldState
    touching: list[list[list[int]]]
    events: list[dict]
    steps: list[dict]
    paths: list[dict]
    beacons: list[dict]
    requests: list[dict]
    replies: list[dict]
    summary: dict[str, Any] = field(default_factory=dict)
    cut_short: bool = False  # the file has no summary: the world did not finish it (a crash, kill -9)

    @property
    def cut_at(self) -> float:
        """The sim time of the last recorded state."""
        return float(self.times[-1])

    @property
    def poses(self) -> np.ndarray:
        """(T, N, 3): x, y, theta of every robot at every recorded time."""
        return np.stack([self.states["x"], self.states["y"], self.states["theta"]], axis=2)

    @property
    def scenario(self) -> Scenario:
        """The resolved scenario the run used (from the file's metadata)."""
        data = json.loads(self.config["scenario"])
        return scenario_from_dict(data, source=data.get("source", str(self.path)))

    def path_lengths(self) -> dict[int, float]:
        """Metres driven by each robot over the run (its final odometer)."""
        odo = self.states["odometer"][-1]
        return {int(r): float(d) for r, d in zip(self.ids, odo)}

    def world_state(self, row: int) -> WorldState:
        """The recorded ground truth at row ``row`` as a WorldState."""
        arrays = {k: np.array(self.states[k][row]) for k in _STATE_ARRAYS}
        return WorldState(ids=self.ids.copy(), t=float(self.times[row]),
                          touching=frozenset((int(a), int(b)) for a, b in self.touching[row]), **arrays)

    def pose_rows(self) -> list[dict]:
        """One row per robot per recorded time: t, robot, x, y, theta, v, omega, odometer and flags."""
        st = self.states
        out = []
        for k, t in enumerate(self.times):
            for i, rid in enumerate(self.ids):
                out.append({"t": float(t), "robot": int(rid), "x": float(st["x"][k, i]), "y": float(st["y"][k, i]),
                            "theta": float(st["theta"][k, i]), "v": float(st["v"][k, i]),
                            "omega": float(st["omega"][k, i]), "odometer": float(st["odometer"][k, i]),
                            "arrived": bool(st["arrived"][k, i]), "collided": bool(st["collided"][k, i]),
                            "alive": bool(st["alive"][k, i])})
        return out

    def bookings(self) -> list[dict]:
        """One row per reservation request the service answered: when, who, what, and the answer."""
        out = []
        for req_rec, rep_rec in zip(self.requests, self.replies):
            for req, rep in zip(req_rec["requests"], rep_rec["replies"]):
                out.append({"t": rep_rec["t"], "sent": req["t"], "delay": rep_rec["t"] - req["t"],
                            "robot": req["robot"], "op": req["op"], "corridor": req["corridor"],
                            "direction": req["direction"], "start": req["start"], "end": req["end"],
                            "status": rep["status"], "holder": rep["holder"], "until": rep["until"],
                            "reason": rep["reason"]})
        return out

    def corridor_states(self) -> list[tuple[float, dict[int, dict]]]:
        """After each reservation batch: (t, every corridor's state so far, by id). Recordings keep only the
        corridors whose state changed at a batch (older ones kept all of them); this adds them up."""
        now: dict[int, dict] = {}
        out = []
        for rec in self.replies:
            for c in rec.get("corridors", []):
                now[int(c["corridor"])] = c
            out.append((float(rec["t"]), dict(now)))
        return out

    def event_rows(self) -> list[dict]:
        """One row per event: t, kind, robot, other robot (-1), detail."""
        return [{k: e[k] for k in ("t", "kind", "robot", "other", "detail")} for e in self.events]

    def path_length_rows(self) -> list[dict]:
        """One row per robot: metres driven, arrived, arrival time, collided."""
        st = self.states
        return [{"robot": int(r), "path_length": float(st["odometer"][-1, i]), "arrived": bool(st["arrived"][-1, i]),
                 "arrival_time": float(st["arrival_time"][-1, i]), "collided": bool(st["collided"][-1, i])}
                for i, r in enumerate(self.ids)]

    def deliveries(self) -> list[dict]:
        """One row per delivered beacon: sender, seq, sent at, delivered at, delay (s), receiver."""
        out = []
        for rec in self.beacons:
            for sender, seq, sent, _x, _y, receivers in rec["deliveries"]:
                for r in receivers:
                    out.append({"sender": sender, "seq": seq, "sent": sent, "delivered": rec["t"],
                                "delay": rec["t"] - sent, "receiver": r})
        return out


TABLES = ("poses", "events", "bookings", "deliveries", "steps", "paths")


def table(run: RunData, name: str) -> list[dict]:
    """One of :data:`TABLES` as a list of flat dicts (what ``voronav report --csv NAME`` prints)."""
    if name == "poses":
        return run.pose_rows()
    if name == "events":
        return run.event_rows()
    if name == "bookings":
        return run.bookings()
    if name == "deliveries":
        return run.deliveries()
    if name == "steps":
        return [{k: v for k, v in s.items() if k != "costs"} for s in run.steps]
    if name == "paths":
        return run.path_length_rows()
    raise RunFileError(f"unknown table {name!r}; known: {', '.join(TABLES)}")


def _decoder(encoding: str):
    """How to read a message of a channel with ``encoding``: msgpack, or JSON (since the per-robot telemetry;
    the events changed encoding but not topic); None for anything else."""
    if encoding == "msgpack":
        return lambda data: msgpack.unpackb(data, raw=False)
    if encoding == "json":
        return json.loads
    return None


STEP_KEYS = ("robot", "tick", "t", "v", "omega", "remaining", "cost_to_go", "tick_ms", "replans", "status",
             "neighbours", "path_id", "requests", "costs", "wait", "wait_on", "wait_corridor")
_OLD_UNREACHABLE = 1e9  # what recordings before None-for-none wrote for a candidate with no path


def _canonical_steps(steps: list[dict]) -> list[dict]:
    """Every step record in one shape, whichever recording it came from: ``remaining`` None when not measured
    that tick, ``cost_to_go`` the last measurement (None before the first), ``costs`` the candidates with a path
    as {"candidate", "cost"}. Older recordings wrote -1 for "not measured" and 1e9 for "no path", and had no
    ``cost_to_go``."""
    last: dict[int, float] = {}
    out = []
    for s in steps:
        remaining = s.get("remaining")
        if remaining is not None and remaining < 0:  # an older recording's "not measured"
            remaining = None
        if remaining is not None:
            last[s["robot"]] = remaining
        costs = s.get("costs") or []
        if costs and not isinstance(costs[0], dict):  # an older recording's plain list
            costs = [{"candidate": k, "cost": c} for k, c in enumerate(costs) if c is not None and c < _OLD_UNREACHABLE]
        row = {k: s.get(k) for k in STEP_KEYS}
        row.update(remaining=remaining, cost_to_go=last.get(s["robot"]), costs=costs, wait=s.get("wait", 0),
                   wait_on=s.get("wait_on") or [])
        out.append(row)
    return out

def load_run(path: str | Path) -> RunData:
    """A run's MCAP file as :class:`RunData`; RunFileError when it is not a voronav recording.

    Reads both layouts: the steps from the per-robot ``/robot/<id>/step`` topics (JSON) or, in older
    recordings, the one ``/agent/step`` topic (msgpack); each message is decoded by its channel's encoding.
    The ground truth is ``/world/state`` (exact; ``/robot/<id>/state`` is a rounded copy for Foxglove, not
    read). A file cut off by a crash (no summary section or footer: the seeking reader cannot open it) is read
    again as a stream, up to its last whole chunk; :attr:`RunData.cut_short` says so (the world flushes a chunk
    every 2 s of wall time, so that is about all a crash loses).
    """
    path = Path(path)
    try:
        got = _read_records(path, seeking=True)
    except RunFileError:
        raise
    except Exception:  # the mcap reader raises many types for a damaged file: try it as a stream
        got = None
    cut = got is None or got[4]
    if got is None:
        try:
            got = _read_records(path, seeking=False)
        except RunFileError:
            raise
        except Exception as exc:
            raise RunFileError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc})") from None
    config, rows, lists, summaries, torn = got
    cut = cut or torn
    if "scenario" not in config:
        raise RunFileError(f"{path}: no voronav config metadata (is this a voronav run?)")
    if not rows:
        raise RunFileError(f"{path}: no {STATE} messages")
    lists[STEP] = _canonical_steps(lists[STEP])
    rows.sort(key=lambda r: r["tick"])
    ids = np.asarray(rows[0]["ids"], dtype=np.int64)
    states = {k: np.asarray([r[k] for r in rows]) for k in _STATE_ARRAYS}
    for k in ("arrived", "collided", "alive", "touching_obstacle"):
        states[k] = states[k].astype(bool)
    return RunData(path, config, ids, np.asarray([r["t"] for r in rows], dtype=np.float64),
                   np.asarray([r["tick"] for r in rows], dtype=np.int64), states,
                   [r["touching"] for r in rows], lists[EVENTS], lists[STEP], lists[PATH], lists[BEACONS],
                   lists[REQUESTS], lists[REPLIES], summaries[-1] if summaries else {},
                   cut_short=cut or not summaries)


def _read_records(path: Path, *, seeking: bool):
    """(config, state rows, lists by topic, summaries, cut short) of the file; the stream reader keeps what it
    read before a torn end."""
    from mcap.stream_reader import StreamReader

    config: dict[str, str] = {}
    rows: list[dict] = []
    lists: dict[str, list] = {EVENTS: [], STEP: [], PATH: [], BEACONS: [], REQUESTS: [], REPLIES: []}
    summaries: list[dict] = []
    route: dict[int, tuple[Any, list | None]] = {}  # channel id -> (decoder, where its messages go or None)

    def take(channel, data: bytes) -> None:
        where = route.get(channel.id)
        if where is None:
            topic, per_robot = channel.topic, robot_of_topic(channel.topic)
            if topic == STATE:
                dest = rows
            elif topic == SUMMARY:
                dest = summaries
            elif per_robot is not None and per_robot[1] == "step":
                dest = lists[STEP]
            else:
                dest = lists.get(topic)
            where = route[channel.id] = (_decoder(channel.message_encoding), dest)
        decode, dest = where
        if dest is not None and decode is not None:
            dest.append(decode(data))

    with open(path, "rb") as f:
        if seeking:
            reader = make_reader(f)
            for meta in reader.iter_metadata():
                if meta.name == "config":
                    config = dict(meta.metadata)
            for _schema, channel, message in reader.iter_messages(log_time_order=False):
                take(channel, message.data)
            return config, rows, lists, summaries, False
        from mcap.records import Channel, Message, Metadata

        channels: dict[int, Channel] = {}
        torn = False
        try:
            for rec in StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True).records:
                if isinstance(rec, Metadata) and rec.name == "config":
                    config = dict(rec.metadata)
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    take(channels[rec.channel_id], rec.data)
        except RunFileError:
            raise
        except Exception:  # the torn end of a file cut off by a crash: what came before it stands
            torn = True
        return config, rows, lists, summaries, torn


def recompute_metrics(run: RunData, *, stall_window: float | None = None) -> RunMetrics:
    """The run's metrics derived from the recording: ground truth replayed through the metrics recorder, the
    stall detector replayed on the robots' reported cost-to-go, counters from the recorded traffic; the channel's
    delivered/dropped counts and the wall time come from the summary record."""
    sc = run.scenario
    window = stall_window if stall_window is not None else float(run.config.get("stall_window", 30.0))
    per_second = max(1, int(round(1.0 / sc.dt)))
    rec = MetricsRecorder()
    stall = StallDetector(window=window)
    n = len(run.ids)
    row_of = {int(r): i for i, r in enumerate(run.ids)}
    events_by_tick: dict[int, list[Event]] = {}
    for e in run.events:
        events_by_tick.setdefault(int(e["tick"]), []).append(Event(e["t"], e["kind"], e["robot"], e["other"],
                                                                   e["detail"]))
    steps_by_tick: dict[int, list[dict]] = {}
    for s in run.steps:
        steps_by_tick.setdefault(int(s["tick"]), []).append(s)
    remaining = np.full(n, np.nan)
    replans: dict[int, int] = {}
    tick_ms: list[float] = []
    stalled = np.zeros(n, bool)
    state = None
    for row in range(len(run.times)):
        state = run.world_state(row)
        tick = int(run.ticks[row])
        if tick < 0:
            rec.observe(state)
            continue
        for s in steps_by_tick.get(tick, ()):
            i = row_of[int(s["robot"])]
            if s["remaining"] is not None:
                remaining[i] = s["remaining"]
            replans[int(s["robot"])] = int(s["replans"])
            tick_ms.append(float(s["tick_ms"]))
        evs = [e for e in events_by_tick.get(tick, []) if e.kind not in ("stall", "died")]
        rec.observe(state, evs)
        if (tick + 1) % per_second == 0 or state.arrived.all():
            stalled = stall.update(state.t, np.where(state.arrived, 0.0, remaining), state.arrived)
    last = run.replies[-1] if run.replies else {}
    summary = run.summary or {}
    counters = {
        "replans": sum(replans.values()),
        "bookings_granted": int(last.get("granted", 0)),
        "bookings_denied": int(last.get("denied", 0)),
        "bookings_expired": int(last.get("expired", 0)),
        "messages_delivered": int(summary.get("messages_delivered") or 0),
        "messages_dropped": int(summary.get("messages_dropped") or 0),
        "tick_ms": tick_ms,
    }
    wall = summary.get("wall_time")
    return rec.finish(state, stalled, counters, float(wall) if wall is not None else math.nan)
