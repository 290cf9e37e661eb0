"""The in-process runner: the world core, N agent cores and the reservation table stepped together in lockstep,
with an in-memory transport that applies the same channel model as the world process (delay and jitter in ticks,
loss; seeded; per channel: beacons, reservation).

Per tick k (t = k dt): deliver what the channels have due at k (beacons to robots, requests to the reservation
table, whose replies go back through the reservation channel); every agent core answers with a command, a beacon
(sent to every robot within the sensing radius) and reservation requests; the world steps; metrics observe.
The run ends when every robot has arrived, at the time limit, or once every robot still on its way is stalled.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from agent.core import AgentConfig, AgentCore, Observation
from agent.navigation import check_reachable, scenario_lattice
from reservation.table import ReservationTable
from world.channel import make_channels
from world.corridors import detect_corridors
from world.messages import ReservationReply, ReservationRequest
from world.errors import PlanningError
from world.metrics import MetricsRecorder, RunMetrics
from world.scenario import Scenario
from world.sim import Event, StallDetector, world_from_scenario

SERVICE = -1  # the reservation table's address on the reservation channel


@dataclass
class RunResult:
    """A finished run: metrics, the trajectory (every tick), events, and per-agent counters."""

    scenario: Scenario
    variant: str
    metrics: RunMetrics
    times: np.ndarray  # (T,)
    poses: np.ndarray  # (T, N, 3)
    ids: np.ndarray  # (N,)
    final_arrived: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    final_collided: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    events: list[Event] = field(default_factory=list)
    replans: dict[int, int] = field(default_factory=dict)


def run_inprocess(scenario: Scenario, *, variant: str | None = None, progress=None, stop_when_stalled: bool = True,
                  stall_window: float = 30.0, config: AgentConfig | None = None) -> RunResult:
    """Run a scenario with every core in this process; ``progress(t, arrived, collided)`` is called once per
    simulated second when given."""
    wall0 = time.perf_counter()
    cfg = config or AgentConfig.from_scenario(scenario, variant)
    lattice = scenario_lattice(scenario)
    check_reachable(scenario, lattice)
    corridors = detect_corridors(scenario.world, scenario.robot.radius, margin=scenario.planner.margin)
    clearance = scenario.world.rasterize(0.05)
    world, state = world_from_scenario(scenario)
    ids = state.ids.copy()
    cores = {int(a.id): AgentCore(a, cfg, lattice, corridors, clearance) for a in scenario.agents}
    table = ReservationTable([c.id for c in corridors])
    beacons, resv = make_channels(scenario.channel.beacons, scenario.channel.reservation, scenario.dt, scenario.seed)
    recorder = MetricsRecorder()
    recorder.observe(state)
    stall = StallDetector(window=stall_window)
    sensing = scenario.robot.sensing_radius
    dt = scenario.dt
    n_ticks = int(round(scenario.time_limit / dt))
    times = [0.0]
    poses = [state.poses]
    events: list[Event] = []
    inbox_b: dict[int, list] = {i: [] for i in cores}
    inbox_r: dict[int, list] = {i: [] for i in cores}
    tick_ms: list[float] = []
    stalled = np.zeros(len(ids), bool)
    base_fields = {i: core.base_field for i, core in cores.items()}
    per_second = max(1, int(round(1.0 / dt)))
    for k in range(n_ticks):
        t = k * dt
        for rid, msg in beacons.deliver(k):
            inbox_b[rid].append(msg)
        for rid, msg in resv.deliver(k):
            if rid == SERVICE and isinstance(msg, ReservationRequest):
                resv.send(k, msg.robot, table.handle(msg, t))
            elif isinstance(msg, ReservationReply) and rid in inbox_r:
                inbox_r[rid].append(msg)
        commands: dict[int, tuple[float, float]] = {}
        robot_states = state.robot_states()
        pos = state.positions
        tree = cKDTree(pos)
        for row, rs in enumerate(robot_states):
            rid = rs.robot
            if not state.alive[row]:
                continue
            t0 = time.perf_counter()
            action = cores[rid].step(Observation(t, rs, tuple(inbox_b[rid]), tuple(inbox_r[rid])))
            tick_ms.append((time.perf_counter() - t0) * 1e3)
            inbox_b[rid].clear()
            inbox_r[rid].clear()
            commands[rid] = (action.command.v, action.command.omega)
            for other in tree.query_ball_point(pos[row], sensing):
                if other != row:
                    beacons.send(k, int(ids[other]), action.beacon)
            for req in action.requests:
                resv.send(k, SERVICE, req)
        state, evs = world.step(state, commands)
        events.extend(evs)
        recorder.observe(state, evs)
        times.append(state.t)
        poses.append(state.poses)
        if (k + 1) % per_second == 0 or state.arrived.all():
            remaining = np.array([_remaining(cores[int(i)], base_fields[int(i)], state, r)
                                  for r, i in enumerate(ids)])
            stalled = stall.update(state.t, remaining, state.arrived)
            events.extend(stall.events(state.t, ids))
            if progress is not None:
                progress(state.t, int(state.arrived.sum()), int(state.collided.sum()))
        if state.arrived.all():
            break
        if stop_when_stalled and np.all(state.arrived | stalled):
            break
    counters = {
        "replans": sum(c.replans for c in cores.values()),
        "bookings_granted": table.stats().get("granted", 0),
        "bookings_denied": table.stats().get("denied", 0),
        "bookings_expired": table.stats().get("expired", 0),
        "messages_delivered": beacons.stats.delivered + resv.stats.delivered,
        "messages_dropped": beacons.stats.dropped + resv.stats.dropped,
    }
    metrics = recorder.finish(state, stalled, {**counters, "tick_ms": tick_ms}, time.perf_counter() - wall0)
    return RunResult(scenario, cfg.variant, metrics, np.asarray(times), np.stack(poses), ids,
                     np.asarray(state.arrived).copy(), np.asarray(state.collided).copy(), events,
                     {i: c.replans for i, c in cores.items()})


def _remaining(core: AgentCore, field_, state, row: int) -> float:
    """The robot's remaining cost-to-go on its unblocked goal field (what the stall detector watches)."""
    if state.arrived[row]:
        return 0.0
    lat = core.lattice
    try:
        s = lat.nearest_state(float(state.x[row]), float(state.y[row]), float(state.theta[row]))
    except PlanningError:  # off the lattice (e.g. pushed into a corner): no information this second
        return float("nan")
    return float(field_.cost[s])
