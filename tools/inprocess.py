"""The in-process runner: the world core, N agent cores and the reservation table stepped together in lockstep,
with an in-memory transport that applies the same channel model as the world process (delay and jitter in ticks,
loss; seeded; per channel: beacons, reservation).

Per tick k (t = k dt): deliver what the channels have due at k (beacons to robots, requests to the reservation
table, whose replies go back through the reservation channel); every agent core answers with a command, a beacon
(sent to every robot within the sensing radius) and reservation requests; the world steps; metrics observe.
The run ends when every robot has arrived, at the time limit, or on a proven deadlock (``world.fleet.DeadlockProof``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from voronav.agent.core import CLEARANCE_RESOLUTION, AgentConfig, build_agent_core
from voronav.agent.navigation import check_reachable, scenario_lattice, with_time_limit
from voronav.agent.stepper import AgentStepper
from voronav.reservation.batch import handle_batch
from voronav.reservation.table import ReservationTable
from voronav.world.corridors import scenario_corridors
from voronav.world.fleet import STALL_WINDOW, FleetSim, Sink
from voronav.world.geometry import cached_raster
from voronav.world.messages import EndReason, RequestBatch, RunMode, RunSummary, StepReply
from voronav.world.metrics import RunMetrics
from voronav.world.recording import scene_every
from voronav.world.scenario import Scenario
from voronav.world.sim import Event

RUNNER = "inprocess"  # the summary's runner: every core stepped in one process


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
    end_reason: EndReason | None = None


@dataclass
class Timing:
    """Where an in-process run's CPU went (process CPU seconds): setting up (lattice, corridors, every robot's
    core and goal field), the robots' ticks, and the rest of each tick (channels, reservation table, world)."""

    setup_s: float = 0.0
    robots_s: float = 0.0
    world_s: float = 0.0
    robot_ticks: int = 0
    ticks: int = 0


def run_inprocess(scenario: Scenario, *, variant: str | None = None, progress=None, stop_on_deadlock: bool = True,
                  stall_window: float = STALL_WINDOW, config: AgentConfig | None = None,
                  sink: Sink | None = None, should_stop: Callable[[], bool] | None = None,
                  timing: Timing | None = None) -> RunResult:
    """Run a scenario with every core in this process; ``progress(t, arrived, collided)`` is called once per
    simulated second when given; ``sink`` records the run (e.g. an MCAP recorder). When ``should_stop()``
    turns true (Ctrl-C) the run ends after the current tick with end reason "interrupted" and its metrics so
    far. ``timing``, when given, is filled with where the CPU went."""
    wall0 = time.perf_counter()
    cpu = time.process_time
    timing = timing if timing is not None else Timing()
    c0 = cpu()
    cfg = config or AgentConfig.from_scenario(scenario, variant)
    lattice = scenario_lattice(scenario)
    check_reachable(scenario, lattice)
    scenario = with_time_limit(scenario, lattice)
    corridors = scenario_corridors(scenario)
    clearance = cached_raster(scenario.world, CLEARANCE_RESOLUTION)  # one raster for every robot here
    fleet = FleetSim(scenario, stall_window=stall_window, stop_on_deadlock=stop_on_deadlock, sink=sink)
    every = scene_every(scenario.dt)
    steppers = {int(a.id): AgentStepper(build_agent_core(scenario, a, lattice=lattice, corridors=corridors,
                                                         clearance=clearance, config=cfg),
                                        telemetry=sink is not None, bvc_every=every) for a in scenario.agents}
    table = ReservationTable([c.id for c in corridors])
    times = [0.0]
    poses = [fleet.state.poses]
    c1 = cpu()
    timing.setup_s += c1 - c0
    robots = 0.0
    while not fleet.done:
        if should_stop is not None and should_stop():
            fleet.end_reason = EndReason.INTERRUPTED
            break
        d = fleet.begin_tick()
        if d.requests:
            fleet.service_replies(d.requests, handle_batch(table, RequestBatch(d.t, d.requests)))
        steps: dict[int, StepReply] = {}
        c2 = cpu()
        for rid in fleet.live_robots():
            steps[rid] = steppers[rid].step(fleet.tick_for(rid, d), d.beacons.get(rid, []))
        c3 = cpu()
        robots += c3 - c2
        timing.robot_ticks += len(steps)
        timing.ticks += 1
        fleet.end_tick(steps)
        times.append(fleet.state.t)
        poses.append(fleet.state.poses)
        if progress is not None and (fleet.k % fleet.per_second == 0 or fleet.done):
            progress(fleet.state.t, int(fleet.state.arrived.sum()), int(fleet.state.collided.sum()))
    timing.robots_s += robots
    timing.world_s += cpu() - c1 - robots
    metrics = fleet.finish(time.perf_counter() - wall0)
    state = fleet.state
    return RunResult(scenario, cfg.variant, metrics, np.asarray(times), np.stack(poses), fleet.ids,
                     np.asarray(state.arrived).copy(), np.asarray(state.collided).copy(), fleet.events,
                     {i: s.core.replans for i, s in steppers.items()}, fleet.end_reason)


def run_recorded(scenario: Scenario, mcap: Path, *, meta: dict | None = None, progress=None,
                 should_stop: Callable[[], bool] | None = None) -> tuple[RunResult | None, RunSummary]:
    """``run_inprocess`` recorded to ``mcap``; (the result, the summary written to the file). The file is
    finished even when the run raises (the result is then None and the exception propagates)."""
    from voronav.world.recording import RunRecorder

    variant = scenario.planner.variant
    if scenario.time_limit is None:  # the recording's scenario is the one run: with its derived limit
        lattice = scenario_lattice(scenario)
        check_reachable(scenario, lattice)
        scenario = with_time_limit(scenario, lattice)
    recorder = RunRecorder(mcap, scenario, scenario_corridors(scenario),
                           meta={"variant": variant, "runner": RUNNER, "mode": RunMode.LOCKSTEP,
                                 "stall_window": STALL_WINDOW, **(meta or {})})
    result = None
    summary = RunSummary.not_made("the in-process run raised", variant=variant, runner=RUNNER)
    try:
        result = run_inprocess(scenario, progress=progress, sink=recorder, should_stop=should_stop)
        summary = RunSummary.of_run(result.metrics.to_dict(), result.end_reason, variant=variant,
                                    mode=RunMode.LOCKSTEP, runner=RUNNER, run=(meta or {}).get("run"),
                                    mcap=str(mcap), extra={"time_limit": scenario.time_limit})
    finally:
        recorder.finish(summary.to_dict())
    return result, summary
