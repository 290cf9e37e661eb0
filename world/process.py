"""The world as an OS process (``voronav world``): the simulator of physics and radio around FleetSim.

It serves the resolved scenario (so processes on other machines need only the run id and the router), waits
until every agent and the reservation service are live (liveliness tokens, bounded), then ticks:

* **lockstep** (default): publish the tick's cell batches and every live robot's Tick, wait for every live
  robot's StepReply, step. Same seed, same trajectories, however loaded the machine.
* **realtime**: paced by the wall clock (one tick per ``dt``); a robot whose reply is late keeps its last
  command, and its late reply is used at the next tick (that measures compute lag too).

Reservation requests the channel delivers go to the service as one query per tick; its replies go back through
the channel. A robot whose liveliness token vanishes stops where it is and stays as an obstacle (the world
broadcasts it). The run ends on all arrived, the time limit, everyone left stalled, or a stop request; the
world then writes the MCAP summary and publishes the result (which ends the other processes).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from voronav.world.bus import Inbox, open_session, start_retry_until, zenoh_reason
from voronav.world.corridors import scenario_corridors
from voronav.world.defaults import AGENT_TIMEOUT, START_TIMEOUT
from voronav.world.fleet import STALL_WINDOW, Deliveries, FleetSim
from voronav.world.keys import KeyExprError, Keys, cell_size_for
from voronav.world.messages import (
    DELIVERIES,
    ERROR,
    EndReason,
    MessageError,
    Progress,
    ReplyBatch,
    RequestBatch,
    ReservationReply,
    RunInfo,
    RunMode,
    RunSummary,
    StepReply,
    check_in_run,
    encode,
    encode_tick,
)
from voronav.world.recording import scene_every
from voronav.world.scenario import Scenario, scenario_to_dict

RUNNER = "processes"  # the summary's runner: a fleet of processes over Zenoh
LIVELINESS_GRACE = 3.0  # lockstep: s a robot's vanished liveliness token may take to come back (a flap)


@dataclass
class WorldOptions:
    """How the world runs a scenario (see the module docstring)."""

    mode: RunMode = RunMode.LOCKSTEP
    mcap: Path | None = None
    start_timeout: float = START_TIMEOUT  # s for every agent and the service to become live
    agent_timeout: float = AGENT_TIMEOUT  # lockstep: the cap, s to wait for a live robot's reply before it is dead
    agent_warn: float = 5.0  # lockstep: s of waiting for a tick's replies before the world says so
    service_timeout: float = 5.0  # s to wait for the reservation service's answer
    # lockstep: s to wait for a reservation service that is down (restarting) before answering "unavailable"
    service_wait: float = 60.0
    stall_window: float = STALL_WINDOW
    telemetry: bool = True
    # "tick": each robot's beacons ride in its tick (one message per robot and tick); "cells": in batches per
    # spatial cell that robots subscribe to around themselves (1 + 1-4 messages per robot and tick)
    delivery: str = "tick"
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        try:
            self.mode = RunMode(self.mode)
        except ValueError:
            raise ValueError(f"unknown mode {self.mode!r}; known: {', '.join(RunMode)}") from None
        if self.delivery not in DELIVERIES:
            raise ValueError(f"unknown delivery {self.delivery!r}; known: {', '.join(DELIVERIES)}")


def subscribe_radius(sc: Scenario) -> float:
    """How far around itself a robot subscribes to cells: its sensing radius plus how far it can drive while a
    beacon is on its way (the channel's delay and jitter, the structural tick) plus half a metre."""
    spec = sc.channel.beacons
    lag = (spec.delay_ms + spec.jitter_ms) / 1000.0 + 2 * sc.dt
    return sc.robot.sensing_radius + sc.robot.v_max * lag + 0.5


class WorldShell:
    """The world's Zenoh side (see the module docstring)."""

    def __init__(self, session: zenoh.Session, keys: Keys, scenario: Scenario, opts: WorldOptions, *,
                 log: Callable[[str], None] = print,
                 on_progress: Callable[[Progress], None] | None = None) -> None:
        self.session = session
        self.keys = keys
        self.sc = scenario
        self.opts = opts
        self.log = log
        self.on_progress = on_progress
        self.ids = [int(a.id) for a in scenario.agents]
        self.id_set = frozenset(self.ids)
        self.service_outages = 0  # times the world found the service down and waited for it
        self.inbox = Inbox()
        self.cond = threading.Condition()
        self.steps: dict[int, dict[int, StepReply]] = {}
        self.latest: dict[int, StepReply] = {}  # realtime: newest unused reply per robot
        self.live: set[int] = set()
        self.gone_at: dict[int, float] = {}  # robot -> when its liveliness token vanished (monotonic)
        self.slow_ticks = 0  # lockstep ticks on which the world warned that it was still waiting
        self.puts = 0  # messages the world published to robots (ticks and, with cell delivery, cell batches) ...
        self.put_bytes = 0  # ... and their bytes
        self.robot_ticks = 0  # ticks sent to robots
        self.service_live = False
        self.service_failures = 0
        self.timing: list[tuple[float, float, float]] = []  # per tick: publish, wait for replies, step (s)
        self.stop = threading.Event()
        self.info = RunInfo(run=keys.run, scenario=scenario_to_dict(scenario), mode=opts.mode,
                            cell_size=cell_size_for(scenario.robot.sensing_radius),
                            subscribe_radius=subscribe_radius(scenario), telemetry=opts.telemetry,
                            bvc_every=scene_every(scenario.dt), delivery=opts.delivery)
        self._info_bytes = self.info.to_json()
        self._pubs: dict[str, zenoh.Publisher] = {}
        # every entity is undeclared when the shell closes, in reverse order (ExitStack)
        self._entities = ExitStack()
        for entity in (
                session.declare_queryable(keys.scenario, self._on_scenario_query),
                session.declare_subscriber(keys.all_steps, self._on_step),
                session.liveliness().declare_subscriber(keys.alive_agents, self._on_agent_alive, history=True),
                session.liveliness().declare_subscriber(keys.alive_service, self._on_service_alive, history=True),
                session.liveliness().declare_token(keys.alive_world)):
            self._entities.callback(_undeclare, entity)

    # ------------------------------------------------------------------ callbacks
    def _on_scenario_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.scenario, self._info_bytes)

    def _on_step(self, sample: zenoh.Sample) -> None:
        step = self.inbox.decode(sample, StepReply, where="step")
        if step is None:
            return
        try:
            robot = self.keys.robot_of(str(sample.key_expr))
        except KeyExprError:
            robot = -1
        if robot != step.robot or robot not in self.id_set:
            self.inbox.drop("step from the wrong key")
            return
        try:  # the ids inside (beacon, requests, waits) are the key's robot and robots of the run
            check_in_run(step, self.id_set, sender=robot)
        except MessageError:
            self.inbox.drop("step naming other robots")
            return
        with self.cond:
            self.steps.setdefault(step.tick, {})[robot] = step
            self.latest[robot] = step
            self.cond.notify_all()

    def _on_agent_alive(self, sample: zenoh.Sample) -> None:
        try:
            robot = self.keys.robot_of(str(sample.key_expr))
        except KeyExprError:
            self.inbox.drop("liveliness")
            return
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                self.live.add(robot)
                self.gone_at.pop(robot, None)  # back (a flap under load): not dead, unless already declared so
            else:
                self.live.discard(robot)
                self.gone_at.setdefault(robot, time.monotonic())
            self.cond.notify_all()

    def _on_service_alive(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.service_live = sample.kind == zenoh.SampleKind.PUT
            self.cond.notify_all()

    # ------------------------------------------------------------------ helpers
    def _to_robots(self, key: str, data: bytes) -> None:
        self._put(key, data)
        self.puts += 1
        self.put_bytes += len(data)

    def _put(self, key: str, data: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._entities.callback(_undeclare, pub)
        pub.put(data)

    def wait_ready(self) -> list[int]:
        """Wait (bounded) until every agent and the service are live; the robots still missing."""
        deadline = time.monotonic() + self.opts.start_timeout
        want = set(self.ids)
        with self.cond:
            while not self.stop.is_set():
                if want <= self.live and self.service_live:
                    return []
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.cond.wait(min(left, 0.5))
            return sorted(want - self.live)

    def _ask_service(self, batch: RequestBatch) -> ReplyBatch | None:
        try:
            for reply in self.session.get(self.keys.reservation, payload=encode(batch),
                                          timeout=self.opts.service_timeout):
                if reply.ok is None:
                    continue
                out = self.inbox.decode(reply.ok, ReplyBatch, where="service reply")
                if out is not None and len(out.replies) == len(batch.requests):
                    return out
        except zenoh.ZError as exc:  # the session is closing
            self.log(f"voronav world: reservation query failed: {zenoh_reason(exc)}")
        return None

    def _service(self, d: Deliveries, fleet: FleetSim) -> ReplyBatch:
        """The service's replies to this tick's requests. In lockstep a service that is down (its liveliness token
        gone, or no answer) is waited for, up to ``service_wait`` s, and asked again: the orchestrator restarts it
        from its journal, and a request it journaled before dying gets the same reply again (request ids make
        requests idempotent), so sim time does not run on without it. Before each new ask the world says where
        its clock is (a progress message): a service restarted from a journal whose last record is seconds old
        knows no later time, and refuses a batch that far ahead of what it knows."""
        batch = RequestBatch(d.t, d.requests)
        out = self._ask_service(batch)
        if out is not None:
            return out
        if self.opts.mode == RunMode.LOCKSTEP:
            self.service_outages += 1
            self.log(f"voronav world: the reservation service did not answer at t = {d.t:g}; waiting up to "
                     f"{self.opts.service_wait:g} s for it")
            deadline = time.monotonic() + self.opts.service_wait
            while out is None and not self.stop.is_set() and time.monotonic() < deadline:
                with self.cond:
                    self.cond.wait_for(lambda: self.service_live or self.stop.is_set(),
                                       timeout=max(0.0, min(1.0, deadline - time.monotonic())))
                if self.service_live:
                    self._progress(fleet)
                    out = self._ask_service(batch)
                    if out is None:
                        self.stop.wait(0.1)  # a token up a moment before the queryable: bounded by deadline
            if out is not None:
                self.log(f"voronav world: the reservation service answers again (t = {d.t:g})")
                return out
        self.service_failures += 1
        errors = [ReservationReply(r.robot, d.t, r.request_id, ERROR, r.corridor, r.direction, r.start, r.end,
                                   reason="reservation service unavailable") for r in d.requests]
        return ReplyBatch(d.t, errors, 0, 0, 0, [])

    def _collect(self, fleet: FleetSim, tick: int, deadline_wall: float | None) -> dict[int, StepReply]:
        with self.cond:
            if deadline_wall is None:  # lockstep: every live robot's reply to this tick
                # Slow is not dead: a robot whose liveliness token is up is waited for (a warning after
                # agent_warn s) up to the agent_timeout cap; one whose token is gone and stays gone for
                # LIVELINESS_GRACE s (a flap under load comes back) is dead; only the robots that fail count.
                t0 = time.monotonic()
                limit = t0 + self.opts.agent_timeout
                warned = False
                while not self.stop.is_set():
                    now = time.monotonic()
                    for rid, since in sorted(self.gone_at.items()):
                        if now - since >= LIVELINESS_GRACE:
                            fleet.kill(rid, "liveliness lost")
                    need = [r for r in fleet.live_robots() if r not in self.steps.get(tick, {})]
                    if not need:
                        break
                    if not warned and now - t0 >= self.opts.agent_warn:
                        warned = True
                        self.slow_ticks += 1
                        self.log(f"voronav world: still waiting for robots {need[:10]} at tick {tick} after "
                                 f"{now - t0:.0f} s (slow, not dead while their liveliness is up; the cap is "
                                 f"{self.opts.agent_timeout:g} s)")
                    left = limit - now
                    if left <= 0:
                        for rid in need:
                            self.log(f"voronav world: robot {rid} did not answer tick {tick} within "
                                     f"{self.opts.agent_timeout:g} s; it counts as dead")
                            fleet.kill(rid, f"no answer within {self.opts.agent_timeout:g} s")
                        break
                    self.cond.wait(min(left, 0.5))
                got = self.steps.pop(tick, {})
                for r in got:
                    self.latest.pop(r, None)
            else:  # real time: whatever has come in by the deadline
                while not self.stop.is_set():
                    left = deadline_wall - time.monotonic()
                    if left <= 0:
                        break
                    self.cond.wait(left)
                for rid in sorted(self.gone_at):
                    fleet.kill(rid, "liveliness lost")
                got = {r: s for r, s in self.latest.items() if s.tick <= tick}
                for r in got:
                    self.latest.pop(r, None)
            for k in [k for k in self.steps if k <= tick]:
                del self.steps[k]
            live = set(fleet.live_robots())
            return {r: s for r, s in got.items() if r in live}

    # ------------------------------------------------------------------ the run
    def run(self, fleet: FleetSim) -> None:
        """Tick until the run ends or :attr:`stop` is set."""
        start = time.monotonic()
        realtime = self.opts.mode == RunMode.REALTIME
        while not fleet.done and not self.stop.is_set():
            t0 = time.perf_counter()
            d = fleet.begin_tick()
            if d.requests:
                fleet.service_replies(d.requests, self._service(d, fleet))
            inline = self.opts.delivery == "tick"
            if not inline:
                for (cx, cy), batch in d.batches.items():
                    self._to_robots(self.keys.cell(cx, cy), encode(batch))
            packed: dict = {}  # each beacon of this tick packed once, for every robot it goes to
            for rid in fleet.live_robots():
                self._to_robots(self.keys.tick(rid), encode_tick(fleet.tick_for(rid, d, inline=inline), packed))
                self.robot_ticks += 1
            deadline = start + (d.tick + 1) * fleet.dt if realtime else None
            t1 = time.perf_counter()
            steps = self._collect(fleet, d.tick, deadline)
            t2 = time.perf_counter()
            fleet.end_tick(steps)
            self.timing.append((t1 - t0, t2 - t1, time.perf_counter() - t2))
            if fleet.k % fleet.per_second == 0 or fleet.done:
                self._progress(fleet)
        if self.stop.is_set() and not fleet.done:
            fleet.end_reason = EndReason.INTERRUPTED
        self._progress(fleet)

    def _progress(self, fleet: FleetSim) -> None:
        s = fleet.state
        p = Progress(fleet.k, float(s.t), fleet.state.n, int(s.arrived.sum()), int(s.collided.sum()),
                     int(s.alive.sum()), int(fleet.done))
        self._put(self.keys.progress, encode(p))
        if self.on_progress is not None:
            self.on_progress(p)

    def timing_summary(self) -> dict[str, float]:
        """Median ms per tick the world spent publishing, waiting for the robots, and stepping; its CPU time."""
        import resource

        import numpy as np

        out: dict[str, float] = {}
        if self.timing:
            arr = np.asarray(self.timing) * 1e3
            for i, name in enumerate(("publish", "wait", "step")):
                out[f"world_{name}_ms"] = float(np.median(arr[:, i]))
        use = resource.getrusage(resource.RUSAGE_SELF)
        out["world_cpu_s"] = float(use.ru_utime + use.ru_stime)
        return out

    def publish_result(self, summary: RunSummary) -> None:
        self._put(self.keys.result, json.dumps(summary.to_dict()).encode())

    def close(self) -> None:
        self._entities.close()


def _undeclare(entity) -> None:
    try:
        entity.undeclare()
    except zenoh.ZError:  # already gone with the session
        pass


def degraded_reasons(summary: RunSummary) -> list[str]:
    """Why a made run's result cannot be trusted as a run of the method: robots lost to their processes, a
    reservation service that did not answer, forged or malformed messages that were rejected."""
    reasons = []
    died = int(summary.get("died") or 0)
    if died:
        reasons.append(f"{died} robots lost (their process died or stopped answering)")
    failures = int(summary.get("service_failures") or 0)
    if failures:
        reasons.append(f"the reservation service did not answer {failures} times (its replies were errors)")
    malformed = int(summary.get("malformed") or 0)
    if malformed:
        reasons.append(f"{malformed} malformed or forged messages rejected")
    return reasons


def degrade(summary: RunSummary, more: list[str] | tuple[str, ...] = ()) -> RunSummary:
    """``summary`` marked degraded (``ok`` false, the reasons in ``degraded``) when it has reasons to be."""
    reasons = [*summary.get("degraded", []), *(r for r in (*degraded_reasons(summary), *more)
                                               if r not in summary.get("degraded", []))]
    if not reasons or summary.interrupted:
        return summary
    return summary.replace(ok=False, extra={**summary.extra, "degraded": reasons})


def run_world(scenario: Scenario, run: str, connect: str, opts: WorldOptions, *,
              stop: threading.Event | None = None, log: Callable[[str], None] = print,
              on_progress: Callable[[Progress], None] | None = None) -> RunSummary:
    """Run a scenario as the world process; the summary (metrics, end reason, counters). ``summary.ok`` is
    False when the run could not be made (agents or the service never became live) or was interrupted."""
    from voronav.world.recording import RunRecorder

    keys = Keys(run)
    wall0 = time.perf_counter()
    with open_session(connect, retry_until=start_retry_until(opts.start_timeout), stop=stop) as session:
        shell = WorldShell(session, keys, scenario, opts, log=log, on_progress=on_progress)
        if stop is not None:
            threading.Thread(target=lambda: (stop.wait(), shell.stop.set()), daemon=True).start()
        recorder = None
        try:
            missing = shell.wait_ready()
            if missing or not shell.service_live or shell.stop.is_set():
                why = "interrupted while starting" if shell.stop.is_set() else (
                    f"{len(missing)} agents never became live (e.g. {missing[:5]})" if missing
                    else "the reservation service never became live")
                log(f"voronav world: {why}")
                summary = RunSummary.not_made(why, run=run, interrupted=shell.stop.is_set(),
                                              variant=scenario.planner.variant, mode=opts.mode, runner=RUNNER)
                shell.publish_result(summary)
                return summary
            live_at = time.perf_counter() - wall0
            if opts.mcap is not None:
                corridors = scenario_corridors(scenario)
                recorder = RunRecorder(opts.mcap, scenario, corridors,
                                       meta={"run": run, "mode": opts.mode, "variant": scenario.planner.variant,
                                             "stall_window": opts.stall_window, "runner": RUNNER, **opts.meta})
            fleet = FleetSim(scenario, stall_window=opts.stall_window, sink=recorder)
            shell.run(fleet)
            metrics = fleet.finish(time.perf_counter() - wall0)
            summary = RunSummary.of_run(
                metrics.to_dict(), fleet.end_reason, variant=scenario.planner.variant, mode=opts.mode,
                runner=RUNNER, run=run, mcap=str(opts.mcap) if opts.mcap else None,
                extra={"time_limit": scenario.time_limit, "malformed": shell.inbox.total,
                       "malformed_by_key": dict(shell.inbox.dropped), "service_failures": shell.service_failures,
                       "service_outages": shell.service_outages, "slow_ticks": shell.slow_ticks,
                       "world_ready_after": live_at, "delivery": opts.delivery, "robot_ticks": shell.robot_ticks,
                       "world_puts": shell.puts, "world_put_bytes": shell.put_bytes,
                       **shell.timing_summary()})
            summary = degrade(summary)
            if recorder is not None:
                recorder.finish(summary.to_dict())
                recorder = None
            shell.publish_result(summary)
            return summary
        finally:
            if recorder is not None:  # an exception: still leave a readable file
                recorder.finish(RunSummary.not_made("world error", run=run).to_dict())
            shell.close()
