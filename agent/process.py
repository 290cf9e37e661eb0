"""One robot as an OS process (``voronav agent --id I --run R --connect tcp/HOST:PORT``).

It fetches the resolved scenario from the world, builds its lattice planner and core, subscribes to its tick
key and to the spatial cells its sensing disk overlaps (plus a margin for the channel's delay; re-subscribed as
it moves), declares its liveliness token, then answers every tick with a StepReply.

A tick names the cells that hold this robot's beacons for that tick; in lockstep the agent waits (bounded) until
those batches are in, because callbacks of different subscribers are not ordered. In real-time mode it does not
wait long: it answers the newest tick with what has arrived within a fifth of a tick. Nothing inside the tick blocks on
the network: reservation requests go out with the reply and their answers come with later ticks.
"""

from __future__ import annotations

import ctypes
import json
import queue
import threading
import time

import zenoh

from voronav.agent.core import build_agent_core
from voronav.agent.host import notify_ready, size_field_cache
from voronav.agent.stepper import AgentStepper
from voronav.world.bus import BusError, Inbox, fetch_run_info, is_result_of, open_session, start_retry_until
from voronav.world.defaults import WORLD_WAIT
from voronav.world.keys import Keys, cells_in_disk
from voronav.world.messages import (
    Beacon,
    MessageError,
    RunInfo,
    RunMode,
    Tick,
    check_in_run,
    decode_cell_batch_for,
    encode,
)
from voronav.world.scenario import scenario_from_dict

BATCH_WAIT = 10.0  # lockstep: longest wait for a tick's cell batches before answering without them (s)


def _trim_heap() -> None:
    """Give the planner's start-up temporaries back to the OS (glibc keeps freed arenas otherwise)."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc: nothing to do
        pass


CPU_LINE = "voronav agent cpu:"  # the last line of an agent's log: its CPU split (``voronav bench runtime``)


class AgentShell:
    """The agent's Zenoh side around an AgentStepper (see the module docstring)."""

    def __init__(self, session, keys: Keys, robot: int, info: RunInfo, *, log=print) -> None:
        self.session = session
        self.keys = keys
        self.robot = int(robot)
        self.log = log
        sc = scenario_from_dict(info.scenario, source=info.scenario.get("source", "bus"))
        spec = {a.id: a for a in sc.agents}.get(self.robot)
        if spec is None:
            ids = sorted(a.id for a in sc.agents)
            raise BusError(f"robot {robot} is not in the run's scenario (ids {ids[0]}..{ids[-1]})")
        self.robots = frozenset(int(a.id) for a in sc.agents)
        self.realtime = info.mode == RunMode.REALTIME
        self.dt = sc.dt
        self.cell_size = info.cell_size
        self.subscribe_radius = info.subscribe_radius
        self.stepper = AgentStepper(build_agent_core(sc, spec), telemetry=info.telemetry, bvc_every=info.bvc_every)
        _trim_heap()
        self.inbox = Inbox()
        self.ticks: queue.Queue[Tick] = queue.Queue()
        self.batches: dict[int, dict[tuple[int, int], list[Beacon]]] = {}  # tick -> cell -> my beacons
        self.cond = threading.Condition()
        self.cell_subs: dict[tuple[int, int], object] = {}
        self.inline = info.delivery == "tick"  # my beacons ride in my ticks: no cell subscriptions
        self.missed_cells = 0
        # CPU seconds of this process: before its first tick (imports, lattice, goal field), its main thread in
        # the core's steps, and all of it while it answered ticks (the rest: decoding, encoding, Zenoh's threads)
        self.cpu = {"setup_s": None, "core_s": 0.0, "run_s": 0.0, "ticks": 0}
        self.stop = threading.Event()
        self.pub = session.declare_publisher(keys.step(self.robot), congestion_control=zenoh.CongestionControl.BLOCK)
        self.tick_sub = session.declare_subscriber(keys.tick(self.robot), self._on_tick)
        self.end_sub = session.declare_subscriber(keys.result, self._on_result)
        self.world_sub = session.liveliness().declare_subscriber(keys.alive_world, self._on_world)
        self._resubscribe(spec.start[0], spec.start[1])
        self.token = session.liveliness().declare_token(keys.alive_agent(self.robot))

    def _finish(self) -> None:
        self.stop.set()
        self.ticks.put(None)  # wake the loop

    # ------------------------------------------------------------------ callbacks (Zenoh threads)
    def _on_world(self, sample) -> None:
        if sample.kind == zenoh.SampleKind.DELETE:  # the world is gone: so is the run
            self._finish()

    def _on_result(self, sample) -> None:
        if is_result_of(sample.payload, self.keys.run):  # only this run's summary ends the agent
            self._finish()
        else:
            self.inbox.drop("result")

    def _on_tick(self, sample) -> None:
        tick = self.inbox.decode(sample, Tick, where="tick")
        if tick is None:
            return
        if tick.robot != self.robot:
            self.inbox.drop("tick for another robot")
            return
        try:
            check_in_run(tick, self.robots)
        except MessageError:
            self.inbox.drop("tick naming robots not in the run")
            return
        self.ticks.put(tick)

    def _on_cell(self, sample) -> None:
        try:
            tick, cx, cy, mine = decode_cell_batch_for(bytes(sample.payload), self.robot)
            for b in mine:  # envelope-valid but naming robots not in the run, or not robots at all: malformed
                check_in_run(b, self.robots)
            if (cx, cy) != self.keys.cell_of_key(str(sample.key_expr)):
                raise MessageError(f"cell ({cx}, {cy}) sent on another cell's key")
        except MessageError:
            self.inbox.drop("cell")
            return
        with self.cond:
            # the first batch of a cell for a tick is the one (the world sends one): a second is dropped
            if (cx, cy) in self.batches.setdefault(tick, {}):
                self.inbox.drop("second cell batch")
                return
            self.batches[tick][(cx, cy)] = mine
            self.cond.notify_all()

    # ------------------------------------------------------------------ subscriptions
    def _resubscribe(self, x: float, y: float) -> None:
        if self.inline:
            return
        want = cells_in_disk(x, y, self.subscribe_radius, self.cell_size)
        for c in sorted(set(self.cell_subs) - want):
            self.cell_subs.pop(c).undeclare()
        for c in sorted(want - set(self.cell_subs)):
            self.cell_subs[c] = self.session.declare_subscriber(self.keys.cell(*c), self._on_cell)

    # ------------------------------------------------------------------ the loop
    def _next_tick(self) -> Tick | None:
        while not self.stop.is_set():
            try:
                tick = self.ticks.get(timeout=0.5)
            except queue.Empty:
                continue
            if tick is None:
                return None
            if self.realtime:  # answer the newest tick; older ones are stale
                while True:
                    try:
                        newer = self.ticks.get_nowait()
                    except queue.Empty:
                        break
                    if newer is None:
                        return None
                    tick = newer
            return tick
        return None

    def _beacons_for(self, tick: Tick) -> list[Beacon]:
        if self.inline:
            if len(tick.delivered) != tick.beacons or tick.cells:
                self.inbox.drop("tick whose beacons do not add up")
                return []
            return sorted(tick.delivered, key=lambda b: (b.robot, b.seq))  # the in-process runner's order
        needed = [tuple(c) for c in tick.cells]
        missing = [c for c in needed if c not in self.cell_subs]
        if missing:  # beacons from cells outside my subscriptions: this tick's are gone, subscribe for later
            self.missed_cells += len(missing)
            needed = [c for c in needed if c in self.cell_subs]
        # real time: the batches were published just before the tick; give them a fifth of a tick to arrive
        deadline = time.monotonic() + (0.2 * self.dt if self.realtime else BATCH_WAIT)
        with self.cond:
            while True:
                have = self.batches.get(tick.tick, {})
                if all(c in have for c in needed) or self.stop.is_set():
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    self.missed_cells += sum(1 for c in needed if c not in have)
                    break
                self.cond.wait(left)
            got = [b for c in needed if c in have for b in have[c]]
            for k in [k for k in self.batches if k <= tick.tick]:
                del self.batches[k]
        got.sort(key=lambda b: (b.robot, b.seq))  # the order the in-process runner hands the core
        return got

    def run(self) -> int:
        """Answer ticks until the run ends; exit code 0."""
        cpu = self.cpu
        while True:
            tick = self._next_tick()
            if tick is None:
                break
            if cpu["setup_s"] is None:
                cpu["setup_s"] = time.process_time()
            beacons = self._beacons_for(tick)
            c0 = time.thread_time()
            reply = self.stepper.step(tick, beacons)
            cpu["core_s"] += time.thread_time() - c0
            cpu["ticks"] += 1
            # subscriptions first, then the reply on the same link: the router has the new cells before the
            # world, answered, publishes the next tick's batches
            self._resubscribe(tick.state.x, tick.state.y)
            self.pub.put(encode(reply))
        if cpu["setup_s"] is not None:
            cpu["run_s"] = time.process_time() - cpu["setup_s"]
        return 0

    def close(self) -> None:
        for entity in (self.token, self.tick_sub, self.end_sub, self.world_sub, self.pub, *self.cell_subs.values()):
            try:
                entity.undeclare()
            except zenoh.ZError:  # already gone with the session
                pass
        if self.inbox.total or self.missed_cells:
            self.log(f"voronav agent {self.robot}: dropped {dict(self.inbox.dropped)}, "
                     f"missed cell batches {self.missed_cells}")
        self.log(f"{CPU_LINE} {json.dumps(self.cpu)}")


def run_agent(robot: int, run: str, connect: str, *, timeout: float = WORLD_WAIT,
              stop: threading.Event | None = None, log=print) -> int:
    """The agent process's main: exit code 0 at the run's end, 2 when it cannot join the run."""
    size_field_cache(1)  # one robot in a process of its own, started by hand: a robot process's cache (48 MB),
    # not the 512 MB an in-process runner shares among hundreds (a forked or orchestrated robot has it set)
    keys = Keys(run)
    with open_session(connect, retry_until=start_retry_until(timeout), stop=stop) as session:
        try:
            info = fetch_run_info(session, keys, timeout, stop=stop)
            shell = AgentShell(session, keys, robot, info, log=log)
            notify_ready(robot)  # a host forking robots a few at a time may start the next
        except (BusError, MessageError) as exc:
            log(f"voronav agent {robot}: {exc}")
            return 2
        if stop is not None:
            threading.Thread(target=lambda: (stop.wait(), shell._finish()), daemon=True).start()
        try:
            return shell.run()
        finally:
            shell.close()
