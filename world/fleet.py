"""The world's side of a run as a pure core: physics, the radio channel, stall detection and metrics, tick by
tick. The world process drives it over Zenoh; the in-process runner drives it with the agent cores in the same
process. Both go through this one loop, so the same seed and channel model give the same trajectories.

Per tick k (t = k dt):

1. :meth:`FleetSim.begin_tick` takes what the channels deliver at k: beacons (grouped by the spatial cell of their
   sender's position when sent, each with its recipients), reservation requests for the service, and the
   service's earlier replies for robots;
2. the caller hands the requests to the reservation service and its replies back with :meth:`service_replies`
   (they travel through the reservation channel, so a robot sees them at k + 1 at the earliest);
3. every live robot answers the tick (a :class:`StepReply`); :meth:`end_tick` sends each beacon to the robots
   within sensing range and each request to the service (through the channels, in row order, so the random draws
   do not depend on who answered first), integrates the commands and observes the metrics. A robot that did not
   answer keeps its last command (real-time mode).

The run ends when every robot has arrived (or died), at the time limit, or early on a proven deadlock (see
:class:`DeadlockProof`): a robot that has stalled for a while may still get through once what blocks it leaves,
so stalling alone never ends a run.
"""

from __future__ import annotations

from collections import defaultdict, deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from scipy.spatial import cKDTree

from voronav.world.channel import make_channels
from voronav.world.keys import cell_of, cell_size_for
from voronav.world.messages import (
    STOPPED,
    Beacon,
    CellBatch,
    EndReason,
    ReplyBatch,
    ReservationReply,
    ReservationRequest,
    RobotState,
    StepReply,
    Tick,
)
from voronav.world.metrics import MetricsRecorder, RunMetrics
from voronav.world.scenario import Scenario
from voronav.world.sim import Event, StallDetector, WorldState, world_from_scenario

SERVICE = -1  # the reservation service's address on the reservation channel
DEADLOCK_WINDOW = 60.0  # s of standstill before a deadlock counts as proven (longer than the agents' timers that
# could still change something: yield and retry times, a booking lapsing for lack of progress)
STILL = 0.05  # m: a robot that moved less than this over the window stood still
STALL_WINDOW = 30.0  # s: a robot whose cost-to-go has not dropped for this long is stalled (see StallDetector)


@dataclass
class Deliveries:
    """What the channels deliver at one tick."""

    tick: int
    t: float
    batches: dict[tuple[int, int], CellBatch]
    beacons: dict[int, list[Beacon]]  # robot -> its beacons, sorted by (sender, seq)
    cells: dict[int, list[list[int]]]  # robot -> the cells holding its beacons
    requests: list[ReservationRequest]
    replies: dict[int, list[ReservationReply]]


class Sink(Protocol):
    """Where a run is recorded (an MCAP writer); every method is optional to act on."""

    def on_tick(self, fleet: FleetSim, deliveries: Deliveries, steps: Mapping[int, StepReply],
                events: list[Event]) -> None: ...

    def on_service(self, t: float, requests: list[ReservationRequest], result: ReplyBatch) -> None: ...


@dataclass
class FleetCounters:
    replans: dict[int, int] = field(default_factory=dict)
    tick_ms: list[float] = field(default_factory=list)
    expired: int = 0
    granted: int = 0
    denied: int = 0


class FleetSim:
    """The world core of a run (see the module docstring)."""

    def __init__(self, scenario: Scenario, *, cell_size: float | None = None, stall_window: float = STALL_WINDOW,
                 stop_on_deadlock: bool = True, sink: Sink | None = None) -> None:
        self.scenario = scenario
        self.world, self.state = world_from_scenario(scenario)
        self.initial_state = self.state
        self.ids = self.state.ids.copy()
        self.rows = {int(r): i for i, r in enumerate(self.ids)}
        self.dt = scenario.dt
        self.sensing = scenario.robot.sensing_radius
        self.cell_size = float(cell_size or cell_size_for(scenario.robot.sensing_radius))
        self.beacon_channel, self.resv_channel = make_channels(
            scenario.channel.beacons, scenario.channel.reservation, scenario.dt, scenario.seed)
        self.metrics = MetricsRecorder()
        self.metrics.observe(self.state)
        self.stall = StallDetector(window=stall_window)
        self.stop_on_deadlock = stop_on_deadlock
        self.proof = DeadlockProof(self.ids)
        self.stalled = np.zeros(len(self.ids), bool)
        self.remaining = np.full(len(self.ids), np.nan)
        self.last_command: dict[int, tuple[float, float]] = {}
        self._seq: dict[int, int] = {}
        self.counters = FleetCounters()
        self.events: list[Event] = []
        self.sink = sink
        self.k = 0
        if scenario.time_limit is None:
            raise ValueError(f"{scenario.name}: no time limit (agent.navigation.with_time_limit derives one)")
        self.n_ticks = int(round(scenario.time_limit / scenario.dt))
        self.per_second = max(1, int(round(1.0 / scenario.dt)))
        self.end_reason: EndReason | None = None
        self._deliveries: Deliveries | None = None

    # ------------------------------------------------------------------ the tick
    @property
    def t(self) -> float:
        return self.k * self.dt

    @property
    def done(self) -> bool:
        return self.end_reason is not None

    def robot_state(self, robot: int) -> RobotState:
        """Ground truth of one robot now (what its odometry tells it)."""
        s, i = self.state, self.rows[robot]
        return RobotState(robot=int(robot), t=float(s.t), x=float(s.x[i]), y=float(s.y[i]),
                          theta=float(s.theta[i]), v=float(s.v[i]), omega=float(s.omega[i]))

    def tick_for(self, robot: int, d: Deliveries, *, inline: bool = False) -> Tick:
        """The Tick this robot gets for the deliveries ``d``: its state, its reservation replies, and its beacons
        (``inline``) or the cells whose batches hold them."""
        mine = d.beacons.get(robot, [])
        if inline:
            return Tick(robot, d.tick, d.t, self.robot_state(robot), [], len(mine), d.replies.get(robot, []),
                        list(mine))
        return Tick(robot, d.tick, d.t, self.robot_state(robot), d.cells.get(robot, []), len(mine),
                    d.replies.get(robot, []))

    def live_robots(self) -> list[int]:
        """Robots whose process is alive, in row order."""
        return [int(r) for r, a in zip(self.ids, self.state.alive) if a]

    def begin_tick(self) -> Deliveries:
        """What the channels deliver now (see the module docstring, step 1)."""
        k, t = self.k, self.t
        grouped: dict[tuple[int, int], list[int]] = {}
        beacon_of: dict[tuple[int, int], Beacon] = {}
        per_robot: dict[int, list[Beacon]] = defaultdict(list)
        for rid, b in self.beacon_channel.deliver(k):
            key = (b.robot, b.seq)
            if key not in grouped:
                grouped[key] = []
                beacon_of[key] = b
            grouped[key].append(int(rid))
            per_robot[int(rid)].append(b)
        cells: dict[tuple[int, int], list[tuple[int, int]]] = defaultdict(list)
        for key in sorted(grouped):
            b = beacon_of[key]
            cells[cell_of(b.x, b.y, self.cell_size)].append(key)
        batches = {}
        cells_of_robot: dict[int, set[tuple[int, int]]] = defaultdict(set)
        for c in sorted(cells):
            keys = cells[c]
            batches[c] = CellBatch(k, t, c[0], c[1], [beacon_of[key] for key in keys],
                                   [sorted(grouped[key]) for key in keys])
            for key in keys:
                for rid in grouped[key]:
                    cells_of_robot[rid].add(c)
        for lst in per_robot.values():
            lst.sort(key=lambda b: (b.robot, b.seq))
        requests: list[ReservationRequest] = []
        replies: dict[int, list[ReservationReply]] = defaultdict(list)
        for rid, msg in self.resv_channel.deliver(k):
            if rid == SERVICE and isinstance(msg, ReservationRequest):
                row = self.rows.get(msg.robot)
                if row is not None and self.state.alive[row]:  # a dead robot's requests in flight are void
                    requests.append(msg)
            elif isinstance(msg, ReservationReply) and rid in self.rows:
                replies[int(rid)].append(msg)
        self._deliveries = Deliveries(k, t, batches, dict(per_robot),
                                      {r: [list(c) for c in sorted(cs)] for r, cs in cells_of_robot.items()},
                                      requests, dict(replies))
        return self._deliveries

    def service_replies(self, requests: list[ReservationRequest], result: ReplyBatch) -> None:
        """The service's answers to this tick's requests: into the reservation channel, back to the robots."""
        if len(result.replies) != len(requests):
            raise ValueError(f"{len(requests)} requests but {len(result.replies)} replies")
        for rep in result.replies:
            self.resv_channel.send(self.k, rep.robot, rep)
        c = self.counters
        c.granted, c.denied, c.expired = (max(c.granted, result.granted), max(c.denied, result.denied),
                                          max(c.expired, result.expired))
        if self.sink is not None:
            self.sink.on_service(self.t, requests, result)

    def end_tick(self, steps: Mapping[int, StepReply]) -> list[Event]:
        """Send what the robots said, integrate their commands, observe; the events of this step."""
        k = self.k
        state = self.state
        pos = state.positions
        tree = cKDTree(pos)
        commands: dict[int, tuple[float, float]] = {}
        for row, rid in enumerate(self.ids):
            rid = int(rid)
            if not state.alive[row]:
                self._broadcast_stopped(row, tree, pos)
                continue
            step = steps.get(rid)
            if step is None:  # late (real-time mode): its last command stands
                commands[rid] = self.last_command.get(rid, (0.0, 0.0))
                continue
            commands[rid] = (step.v, step.omega)
            self.last_command[rid] = commands[rid]
            self._seq[rid] = step.beacon.seq
            for other in sorted(tree.query_ball_point(pos[row], self.sensing)):
                if other != row:
                    self.beacon_channel.send(k, int(self.ids[other]), step.beacon)
            for req in step.requests:
                self.resv_channel.send(k, SERVICE, req)
            if step.remaining is not None:  # robots report it once per simulated second
                self.remaining[row] = step.remaining
            self.counters.replans[rid] = step.replans
            self.counters.tick_ms.append(step.tick_ms)
            self.proof.report(rid, step.wait, step.wait_on)
        self.state, events = self.world.step(state, commands)
        self.metrics.observe(self.state, events)
        if (k + 1) % self.per_second == 0 or self.state.arrived.all():
            rem = np.where(self.state.arrived, 0.0, self.remaining)
            self.stalled = self.stall.update(self.state.t, rem, self.state.arrived)
            events = events + self.stall.events(self.state.t, self.ids)
            self.proof.observe(self.state)
        self.events.extend(events)
        if self.sink is not None and self._deliveries is not None:
            self.sink.on_tick(self, self._deliveries, steps, events)
        self.k += 1
        self._check_end()
        return events

    def _broadcast_stopped(self, row: int, tree: cKDTree, pos: np.ndarray) -> None:
        """A dead robot's beacon, sent by the world on its behalf (what the others' sensors would see)."""
        rid = int(self.ids[row])
        s = self.state
        self._seq[rid] = self._seq.get(rid, 0) + 1
        b = Beacon(rid, self._seq[rid], float(s.t), float(s.x[row]), float(s.y[row]), float(s.theta[row]), 0.0,
                   0.0, float(s.radius[row]), STOPPED)
        for other in sorted(tree.query_ball_point(pos[row], self.sensing)):
            if other != row:
                self.beacon_channel.send(self.k, int(self.ids[other]), b)

    def kill(self, robot: int, detail: str = "") -> Event | None:
        """Robot ``robot``'s process died: it stops where it is and stays as an obstacle."""
        row = self.rows.get(int(robot))
        if row is None or not self.state.alive[row]:
            return None
        ev = self.world.died_event(self.state, robot, detail)
        self.state = self.world.kill(self.state, robot)
        self.events.append(ev)
        if self.sink is not None and hasattr(self.sink, "on_kill"):
            self.sink.on_kill(self.t, ev)
        self._check_end()
        return ev

    def _check_end(self) -> None:
        s = self.state
        finished = s.arrived | ~s.alive
        if s.arrived.all():
            self.end_reason = EndReason.ALL_ARRIVED
        elif finished.all():
            self.end_reason = EndReason.ARRIVED_OR_DIED
        elif self.stop_on_deadlock and self.proof.proven:
            self.end_reason = EndReason.DEADLOCK
        elif self.k >= self.n_ticks:
            self.end_reason = EndReason.TIME_LIMIT

    # ------------------------------------------------------------------ the end
    def counter_dict(self) -> dict[str, int]:
        return {
            "replans": sum(self.counters.replans.values()),
            "bookings_granted": self.counters.granted,
            "bookings_denied": self.counters.denied,
            "bookings_expired": self.counters.expired,
            "messages_delivered": self.beacon_channel.stats.delivered + self.resv_channel.stats.delivered,
            "messages_dropped": self.beacon_channel.stats.dropped + self.resv_channel.stats.dropped,
        }

    def finish(self, wall_time: float) -> RunMetrics:
        """The run's metrics."""
        return self.metrics.finish(self.state, self.stalled,
                                   {**self.counter_dict(), "tick_ms": self.counters.tick_ms}, wall_time)


class DeadlockProof:
    """When a run may stop before its time limit although robots are still on their way: only when it is
    proven that none of them will move again. That is the case when, for ``window`` seconds, no robot on its
    way has moved more than ``still`` metres, and every one of them says it waits (its step's ``wait``) on
    other robots — each of which is itself on its way and standing still, or parked for good (arrived or
    dead) — never on a timer alone (a request nobody has answered yet) and never on nothing (a robot free to
    go that stands still, e.g. turning in place, will move). The waits then form cycles or end at parked
    robots, and nothing that could release them is under way."""

    def __init__(self, ids, *, window: float = DEADLOCK_WINDOW, still: float = STILL) -> None:
        self.ids = [int(r) for r in ids]
        self.window = window
        self.still = still
        self.waits: dict[int, tuple[int, tuple[int, ...]]] = {}  # robot -> (WaitKind, robots) of its last step
        self._history: deque[tuple[float, np.ndarray]] = deque()  # (t, positions) once per simulated second
        self.proven = False
        self.why: str = ""

    def report(self, robot: int, wait: int, on: list[int]) -> None:
        self.waits[int(robot)] = (int(wait), tuple(int(r) for r in on))

    def observe(self, state: WorldState) -> None:
        """Once per simulated second: does the proof hold now?"""
        pos = state.positions.copy()
        self._history.append((float(state.t), pos))
        while len(self._history) >= 2 and self._history[1][0] <= state.t - self.window:
            self._history.popleft()
        t0, first = self._history[0]
        on_way = state.alive & ~state.arrived & ~state.collided
        if state.t - t0 < self.window - 1e-9 or not on_way.any():
            return
        moved = max(float(np.max(np.hypot(*(p - first).T)[on_way])) for _, p in self._history)
        if moved >= self.still:
            return
        waiting = {int(state.ids[i]) for i in np.flatnonzero(on_way)}
        parked = {int(state.ids[i]) for i in np.flatnonzero(~on_way)}
        for rid in sorted(waiting):
            kind, on = self.waits.get(rid, (0, ()))
            if kind == 0 or not on or not all(o in waiting or o in parked for o in on):
                return
        self.proven = True
        self.why = (f"no robot on its way moved {self.still:g} m in {self.window:g} s and each of the "
                    f"{len(waiting)} waits on another (robots {sorted(waiting)[:10]})")


def state_arrays(state: WorldState) -> dict[str, list]:
    """A WorldState as plain lists (for recording)."""
    return {"t": float(state.t), "ids": state.ids.tolist(), "x": state.x.tolist(), "y": state.y.tolist(),
            "theta": state.theta.tolist(), "v": state.v.tolist(), "omega": state.omega.tolist(),
            "radius": state.radius.tolist(), "arrived": state.arrived.tolist(),
            "collided": state.collided.tolist(), "alive": state.alive.tolist(),
            "odometer": state.odometer.tolist(), "arrival_time": state.arrival_time.tolist(),
            "touching_obstacle": state.touching_obstacle.tolist(),
            "touching": sorted([int(a), int(b)] for a, b in state.touching)}
