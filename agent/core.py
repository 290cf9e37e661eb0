"""One robot's brain as a pure core: (own state, neighbours as received, reservation replies, time) -> (command,
beacon, reservation requests, telemetry). No sockets, no clocks: the runner or the agent process passes time in.

The core is a short coordinator of parts with one job each:

* :class:`~voronav.agent.variant.VariantFlags`, which layers of the method run (derived once from the variant);
* :class:`~voronav.agent.neighbours.NeighbourMemory`, the newest beacon of every robot, and the typed
  :class:`~voronav.agent.neighbours.Neighbours` heard recently nearby;
* :class:`~voronav.agent.navigator.Navigator`, the goal field, its temporary obstacles and the choice of path,
  congestion replanning (Algorithm 2) among it;
* :class:`~voronav.agent.gate.CorridorGate` (variant ``full``), bookings, the stop point, the mouth queue, the
  holding point;
* :class:`~voronav.agent.deadlock.DeadlockResolver`, yield and the right-hand step;
* :class:`~voronav.agent.makeway.MakeWay`, a robot parked at its goal leaving it while another passes (asked by
  the robots it holds back: their beacons name it, with their path ahead);
* :class:`~voronav.agent.tracker.PathTracker`, progress along the path and the look-ahead target (Algorithm 1);
* the Buffered Voronoi Cell (``agent/bvc.py``) and the tracking controller (``agent/control.py``).

Per tick: keep the newest beacon of every neighbour; book ahead and hold before an entry not yet granted (a
denial, Case 3, blocks that corridor and the goal field is recomputed around it); every ``replan_period`` choose
among the current path and the paths through the lattice successors by the congestion metric; build the cell of
the neighbours heard, inflated by how far each can have moved since its beacon; advance along the path only as
far as it stays inside the cell and track that point within the robot's limits.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import shapely

from voronav.agent import deadlock
from voronav.agent.bvc import HalfPlanes, buffered_voronoi_cell
from voronav.agent.commit import Commitment, CommitParams, encode_run, predicted, run_horizon, swept
from voronav.agent.congestion import CongestionParams
from voronav.agent.control import ControllerParams, UnicycleLimits, relaxed_cell, track
from voronav.agent.corridor_client import CorridorParams
from voronav.agent.deadlock import DeadlockParams, DeadlockResolver
from voronav.agent.gate import CorridorGate, GateParams
from voronav.agent.lattice import Lattice
from voronav.agent.makeway import MakeWay, MakeWayParams, aim_points, beacon_path
from voronav.agent.navigator import Navigator, NavigatorParams
from voronav.agent.neighbours import NeighbourMemory, Neighbours
from voronav.agent.orca import (
    ORCAObstacles,
    ORCAParams,
    map_obstacles,
    orca_velocity,
    preferred_velocity,
    unicycle_from_velocity,
)
from voronav.agent.tracker import Limit, PathTracker, TrackerParams
from voronav.agent.variant import VariantFlags
from voronav.world.corridors import Corridor
from voronav.world.geometry import ClearanceGrid, cached_raster
from voronav.world.messages import (
    ARRIVED,
    DRIVING,
    MAKING_WAY,
    WAITING,
    Beacon,
    Command,
    ReservationReply,
    ReservationRequest,
    RobotState,
    Variant,
    WaitKind,
)
from voronav.world.scenario import AgentSpec, Scenario

CLEARANCE_RESOLUTION = 0.05  # m: the raster the controller and the detours look clearance up in


@dataclass(frozen=True)
class AgentConfig:
    """Everything an agent core is parameterised by; ``from_scenario`` fills it from a scenario."""

    robot_radius: float
    limits: UnicycleLimits
    dt: float
    goal_tolerance: float
    sensing_radius: float
    variant: str = Variant.FULL
    replan_period: float = 0.5  # s between congestion replannings
    beacon_timeout: float = 2.0  # forget a neighbour not heard from for this long (s)
    # inflate each neighbour's buffer by how far it can have moved since its beacon, else by one tick; variant
    # "bvc" is the plain method (never lag-aware), "bvc-lag" the same with it
    lag_aware: bool = True
    replan_deviation: float = 0.6  # re-extract the path when the robot is this far from it (m)
    # near walls the exact distance replaces the raster's (within this many raster cells of the radius), less
    # this margin: the controller checks points of the tick's arc, the chord between them can pass a corner a
    # little closer
    exact_clearance_cells: float = 2.0
    corner_margin: float = 0.02
    congestion: CongestionParams = field(default_factory=CongestionParams)
    corridor: CorridorParams = field(default_factory=CorridorParams)
    control: ControllerParams = field(default_factory=ControllerParams)
    tracker: TrackerParams = field(default_factory=TrackerParams)
    navigator: NavigatorParams = field(default_factory=NavigatorParams)
    gate: GateParams = field(default_factory=GateParams)
    deadlock: DeadlockParams = field(default_factory=DeadlockParams)
    make_way: MakeWayParams = field(default_factory=MakeWayParams)
    commit: CommitParams = field(default_factory=CommitParams)

    def __post_init__(self) -> None:
        VariantFlags.of(self.variant)  # ValueError naming the known variants

    @staticmethod
    def from_scenario(sc: Scenario, variant: str | None = None) -> AgentConfig:
        pl = sc.planner
        return AgentConfig(
            robot_radius=sc.robot.radius, limits=UnicycleLimits.from_robot(sc.robot), dt=sc.dt,
            goal_tolerance=sc.goal_tolerance, sensing_radius=sc.robot.sensing_radius,
            variant=variant or pl.variant, replan_period=pl.replan_period,
            congestion=CongestionParams(k_c=pl.k_c, k_g=pl.k_g, k_n=pl.k_n))


@dataclass(frozen=True)
class Observation:
    t: float
    state: RobotState
    beacons: tuple[Beacon, ...] = ()
    replies: tuple[ReservationReply, ...] = ()


@dataclass(frozen=True)
class Telemetry:
    """What the core reports of a tick besides its command (for the recording and tests)."""

    path_id: int  # the chosen path's id (a new one on every change)
    progress: int  # sample index along it
    neighbours: int  # robots taken into account (heard recently, within the sensing radius)
    waiting: bool  # every route blocked: waiting for a corridor
    stop_index: int | None  # the sample the robot may not pass; None: no limit
    target: tuple[float, float] | None  # the point driven to; None once arrived
    wait: WaitKind = WaitKind.NONE  # what holds it back, if anything
    wait_on: tuple[int, ...] = ()  # the robots it waits for
    wait_corridor: int | None = None  # the corridor it waits for


@dataclass(frozen=True)
class Action:
    command: Command
    beacon: Beacon
    requests: tuple[ReservationRequest, ...]
    telemetry: Telemetry


class AgentCore:
    """The paper's method for one robot (or one of its ablations, by ``config.variant``)."""

    def __init__(self, agent: AgentSpec, config: AgentConfig, lattice: Lattice, corridors: tuple[Corridor, ...],
                 clearance: ClearanceGrid | None = None) -> None:
        cfg = config
        self.id = agent.id
        self.agent = agent
        self.cfg = cfg
        self.variant = VariantFlags.of(cfg.variant, lag_aware=cfg.lag_aware)
        self.lattice = lattice
        self.goal = (float(agent.goal[0]), float(agent.goal[1]))
        self.corridors = corridors
        self.clearance = clearance
        self._clearance = self._clearance_fn()  # built once: the controller asks it every tick
        self.neighbours = NeighbourMemory(agent.id, timeout=cfg.beacon_timeout, sensing_radius=cfg.sensing_radius)
        self.navigator = Navigator(agent.id, lattice, self.goal, cfg.robot_radius, cfg.goal_tolerance,
                                   cfg.navigator, cfg.congestion)
        self.tracker = PathTracker(cfg.tracker, self._clearance, cfg.robot_radius)
        self.gate = CorridorGate(agent.id, corridors, cfg.robot_radius, clearance, corridor_params=cfg.corridor,
                                 params=cfg.gate) if self.variant.corridors else None
        self.resolver = DeadlockResolver(agent.id, cfg.robot_radius, cfg.deadlock,
                                         clearance=clearance.lookup if clearance is not None else None,
                                         allowed=self.gate.allowed if self.gate is not None else lambda xy: True,
                                         allowed_from=self.gate.allowed_from if self.gate is not None
                                         else lambda start, xy: True)
        self.make_way = MakeWay(agent.id, cfg.robot_radius, self.goal,
                                clearance.lookup if clearance is not None else None, cfg.make_way)
        self.last_replan = -math.inf
        self.seq = 0
        self.arrived = False
        self._asking: tuple[float, tuple[int, ...]] = (-math.inf, ())  # when it last waited on robots, on whom
        # the driving robots that held it back last tick (its beacon names them too, with its aim) and, of those
        # whose beacons name it in turn (a standoff), since when and where it stood then, and when the asker last
        # named it (variant commit keeps a standoff a while after: _check_standoff)
        self._held_by: tuple[float, tuple[int, ...]] = (-math.inf, ())
        self._standoff: dict[int, tuple[float, float, float, float]] = {}
        # variant commit: where it stands and, since it stood there, when each robot last held it back (_lately)
        self._held_lately: tuple[float, float, dict[int, float]] = (math.nan, math.nan, {})
        self._aim_memo: tuple | None = None  # (path, progress, its aim points): see _aim_ahead
        self.last_cell: HalfPlanes | None = None  # the Buffered Voronoi Cell of the last tick (telemetry)
        self._sweeps: list | None = None  # variant commit: where each neighbour can be now (commit.swept)
        self._plane_ids: np.ndarray | None = None  # the robot each plane of the last cell is for (commit: several)
        self._orca: ORCAObstacles | None = None  # variant orca: the map's obstacles in RVO2, built on first use
        # variant commit: the run it announces and keeps to (agent/commit.py)
        self.commitment = Commitment(cfg.commit, cfg.limits, cfg.dt, cfg.control, self._clearance) \
            if self.variant.commit else None

    # ------------------------------------------------------------------ what the stepper and tests read
    @property
    def path(self):
        return self.tracker.path

    @property
    def path_id(self) -> int:
        return self.tracker.path_id

    @property
    def replans(self) -> int:
        return self.navigator.replans

    @property
    def waiting(self) -> bool:
        return self.navigator.waiting

    @property
    def last_costs(self) -> np.ndarray | None:
        return self.navigator.last_costs

    def status(self) -> int:
        """The status the beacon carries: arrived (parked at its goal), waiting for a corridor, or driving (on
        its way), or making way."""
        if self.arrived:
            return MAKING_WAY if self.make_way.active else ARRIVED
        return WAITING if self.waiting else DRIVING

    def remaining(self, x: float, y: float, theta: float) -> float | None:
        """Cost-to-go (s) from a pose on the unblocked goal field (what a stall detector watches), 0 once
        arrived; None when there is none (off the lattice, goal unreachable from there)."""
        return 0.0 if self.arrived else self.navigator.remaining(x, y, theta)

    # ------------------------------------------------------------------ the goal field
    def _replan(self, pose: np.ndarray, t: float) -> bool:
        """The goal field around every temporary obstacle now (corridors reserved the other way, neighbours
        yielded to, robots parked); see :meth:`Navigator.recompute`."""
        gate = self.gate
        lasting = (gate.blocked_polygons() if gate else ()) + self.navigator.parked_obstacles()
        changing = (gate.behind((pose[0], pose[1])) if gate else ()) + self.resolver.obstacles()
        return self.navigator.recompute(pose, t, lasting, self.tracker, wait=gate.wait(t) if gate else None,
                                        corridor_blocked=gate is not None and gate.blocks_now(), then=changing)

    def _plan_from(self, pose: np.ndarray) -> None:
        if self.navigator.plan_from(pose, self.tracker):
            self.resolver.forget_yield()

    # ------------------------------------------------------------------ the tick
    def step(self, obs: Observation) -> Action:
        """One tick of the robot (see the module docstring)."""
        cfg, flags, tracker, gate = self.cfg, self.variant, self.tracker, self.gate
        t = obs.t
        st = obs.state
        pose = np.array([st.x, st.y, st.theta])
        self.neighbours.hear(obs.beacons, t)
        if self.commitment is not None:  # the delay beacons take to arrive: what this robot's commitment covers
            self.commitment.observe(t, [t - b.t for b in obs.beacons if b.robot != self.id])
        requests: list[ReservationRequest] = []
        self.seq += 1
        beacon = self._beacon(t, st)
        if not self.arrived and math.hypot(st.x - self.goal[0], st.y - self.goal[1]) <= cfg.goal_tolerance:
            self.arrived = True
            if gate:
                requests += gate.release_all(t)
        if self.arrived:
            return self._parked(t, pose, st, beacon, tuple(requests))

        if tracker.path is None:
            self._plan_from(pose)
        if tracker.update_progress(pose[:2]) > cfg.replan_deviation:
            self._plan_from(pose)
        nb = self._around(t, pose)
        if flags.bvc and self.navigator.note_parked(pose, nb, tracker):
            self._replan(pose, t)
        if self.resolver.yield_over(t):
            self._replan(pose, t)

        stop_index = None
        xy = (st.x, st.y)
        if gate is not None:
            reaches = self._reaches(t)
            out = gate.sync(t, tracker, xy, obs.replies, reaches)
            requests += out.requests
            if out.blocked_changed:
                self._replan(pose, t)
                out = gate.sync(t, tracker, xy, (), reaches)
                requests += out.requests
            stop_index = out.stop_index
        if flags.congestion and t - self.last_replan >= cfg.replan_period - 1e-9 and not self.waiting:
            self.last_replan = t
            self.navigator.congestion_replan(pose, nb, tracker, gate.behind(xy) if gate is not None else ())
            tracker.update_progress(pose[:2])
            if gate is not None:
                out = gate.sync(t, tracker, xy, (), reaches)
                requests += out.requests
                stop_index = out.stop_index

        retreat, queue = None, None
        if gate is not None:
            decision = gate.queue(pose, nb, tracker, stop_index)
            stop_index, retreat, queue = decision.stop_index, decision.retreat, decision.queue

        cell = self._cell(pose, nb) if flags.bvc and len(nb) else None
        self.last_cell = cell
        target = base = self._target(cell, stop_index)
        if flags.orca:
            v, w = self._orca_command(pose, st, target, nb)
        else:
            if flags.bvc:
                holding = (stop_index is not None and stop_index <= tracker.progress + 2) or self.waiting
                target = self.resolver.resolve(t, pose, cell, nb, holding, tracker, target,
                                               replan=lambda: self._replan(pose, t),
                                               retarget=lambda: self._target(cell, stop_index))
            if retreat is not None:
                target = retreat
            v, w = track(pose, st.v, st.omega, target, cell, cfg.limits, cfg.dt, cfg.control, self._clearance)
            if flags.bvc:
                v, w, target = self._unfreeze(t, pose, st, v, w, target, cell, nb, stop_index, queue, retreat)

        if self.commitment is not None:
            free = (lambda sim: self._free_target(sim, stop_index)) if target is base else \
                _fixed(target)
            v, w, beacon = self._commit(t, pose, st, v, w, cell, beacon, free)
        wait, wait_on, wait_corridor = self._wait(cell, nb, stop_index, queue)
        if flags.bvc:
            self._ask(t, nb, wait, wait_on)
            if cfg.deadlock.standoff and not flags.orca:
                self._check_standoff(t, pose, nb, wait, wait_on)
        telemetry = Telemetry(tracker.path_id, tracker.progress, len(nb), self.waiting, stop_index,
                              (float(target[0]), float(target[1])), wait, wait_on, wait_corridor)
        return Action(Command(self.id, self.seq, t, v, w), beacon, tuple(requests), telemetry)

    def _ask(self, t: float, nb: Neighbours, wait: WaitKind, wait_on: tuple[int, ...]) -> None:
        """Robots parked at their goals (or already making way) that hold this one back: its cell ends at one,
        or its path runs through one (there was no way round it) within ``ask_ahead`` m; named in the next
        beacons (asking them to make way), until neither has held for ``ask_hold`` s."""
        p = self.cfg.make_way
        parked = nb.of_status(ARRIVED, MAKING_WAY)
        on: set[int] = set()
        if parked.any():
            ids = nb.ids[parked]
            if wait is WaitKind.CELL:
                on.update(int(r) for r in ids if int(r) in wait_on)
            path, k = self.tracker.path, self.tracker.progress
            end = self.tracker.index_at_arc_length(path.s[k] + p.ask_ahead)
            xs, ys = path.x[k:end + 1], path.y[k:end + 1]
            if xs.size:
                for (px, py), r, rid in zip(nb.p[parked], nb.r[parked], ids):
                    if float(np.min(np.hypot(xs - px, ys - py))) < self.cfg.robot_radius + float(r):
                        on.add(int(rid))
        since, before = self._asking
        if on:
            self._asking = (t, tuple(sorted(on)))
        elif before and t - since > p.ask_hold:
            self._asking = (since, ())

    def _check_standoff(self, t: float, pose: np.ndarray, nb: Neighbours, wait: WaitKind,
                        wait_on: tuple[int, ...]) -> None:
        """A standoff: a driving robot holds this one back (any wait kind) and its beacon names this one as
        holding it back, both standing still for ``standoff_time``; or, longer, a wait-for cycle through the
        beacons of up to ``CYCLE_LENGTH`` robots back to a still robot that names this one (its asker). One of
        the two (of the cycle, each robot facing its asker) backs off along its trail (the resolver's
        :meth:`~DeadlockResolver.back_off`), or steps aside to a free spot when the trail has none clear of the
        asker's path (:meth:`_step_aside`): the one waiting for a corridor or a mouth queue (the other holds the
        corridor, or is ahead, and cannot move for it); of two held back by cells the higher id, and the lower id
        when the standoff lasts ``standoff_escalate`` times as long (the other found no way clear of its
        path). Variant commit (its neighbours heard through lag): the standoff outlives the beacons that show it
        while the robot stands (:meth:`_lately`, :meth:`_standoff_grace`), and a back-off or a step aside must
        stay inside the cell its controller drives in (:meth:`_drivable`)."""
        p = self.cfg.deadlock
        lately = self.commitment is not None and wait is not WaitKind.NONE and not self.resolver.backing_off
        if (wait is WaitKind.NONE or not wait_on or self.resolver.backing_off) and not lately:
            self._held_by = (t, ())
            self._standoff = {}
            return
        still = {int(r): float(s) for r, s in zip(nb.ids, nb.still)} if nb.still is not None else {}
        held = tuple(int(r) for r in wait_on if int(r) in still)
        if lately:
            held = self._lately(t, pose, held, still)
        self._held_by = (t, held)
        found: dict[int, tuple[float, float, float, float]] = {}
        for rid in self._askers(held, still):
            since, x0, y0, _ = self._standoff.get(rid, (t, float(pose[0]), float(pose[1]), t))
            if math.hypot(pose[0] - x0, pose[1] - y0) > p.stuck_progress:
                since, x0, y0 = t, float(pose[0]), float(pose[1])
            found[rid] = (since, x0, y0, t)
        if lately:  # a standoff heard through lagging beacons comes and goes: it lasts while the robot stands
            grace = self._standoff_grace()
            for rid, (since, x0, y0, named) in self._standoff.items():
                if rid not in found and rid in still and t - named <= grace and \
                        math.hypot(pose[0] - x0, pose[1] - y0) <= p.stuck_progress:
                    found[rid] = (since, x0, y0, named)
        self._standoff = found
        within: HalfPlanes | None = None
        for rid, (since, _, _, _) in sorted(found.items()):
            if t - since < p.standoff_time or still[rid] < p.standoff_time:
                continue
            b = self.neighbours.beacons[rid]
            if wait is WaitKind.CELL and self.id < rid and t - since < p.standoff_escalate * p.standoff_time:
                continue
            if lately and within is None:  # only once a robot is to act: the region it may make way in
                within = self._drivable(pose)
            rest = nb.ids != rid
            if self.resolver.back_off(t, pose, beacon_path(b), b.radius, nb.p[rest], nb.r[rest], within) or \
                    self._step_aside(t, pose, b, nb, within):
                self._standoff = {}
                self._held_lately = (math.nan, math.nan, {})
                return

    def _lately(self, t: float, pose: np.ndarray, held: tuple[int, ...], still: Mapping[int, float]
                ) -> tuple[int, ...]:
        """Variant commit: the robots holding it back now and those that did within the standoff grace while it
        has stood where it stands (beacons that name a robot's waits arrive late and with gaps; a robot whose
        wait flips between two neighbours, or to a booking not yet answered, still stands in the same
        standoff)."""
        x0, y0, last = self._held_lately
        if math.isnan(x0) or math.hypot(pose[0] - x0, pose[1] - y0) > self.cfg.deadlock.stuck_progress:
            x0, y0, last = float(pose[0]), float(pose[1]), {}
        for rid in held:
            last[rid] = t
        grace = self._standoff_grace()
        last = {r: s for r, s in last.items() if t - s <= grace}
        self._held_lately = (x0, y0, last)
        return tuple(sorted(r for r in last if r in still))

    def _standoff_grace(self) -> float:
        """How long a standoff outlives the beacons that show it (variant commit): the standoff time and a
        round trip of the delay its commitment covers."""
        return self.cfg.deadlock.standoff_time + 2.0 * self.commitment.h

    def _drivable(self, pose: np.ndarray) -> HalfPlanes | None:
        """The cell the controller keeps the robot in (relaxed as it relaxes it): a way out of a standoff that
        leaves it is never driven, and the robot would stand in its standoff thinking it makes way."""
        cell = self.last_cell
        return relaxed_cell(cell, pose[:2], self.cfg.control.stop_margin) if cell is not None and len(cell) \
            else None

    def _askers(self, held: tuple[int, ...], still: Mapping[int, float]) -> list[int]:
        """The still robots heard that name this one as holding them back and are reached from it along the
        wait-for edges the beacons carry (each robot to those its beacon waits on, driving or waiting ones only),
        ``held`` first, at most ``CYCLE_LENGTH`` - 1 steps: this robot's standoffs (a pair when ``held`` names
        the asker itself)."""
        beacons = self.neighbours.beacons

        def waits(rid: int) -> tuple[int, ...]:
            b = beacons.get(rid)
            return tuple(b.waits_on) if b is not None and b.status in (DRIVING, WAITING) else ()

        reached, frontier = set(held), list(held)
        for _ in range(deadlock.CYCLE_LENGTH - 2):
            frontier = [r for q in frontier for r in waits(q) if r != self.id and r not in reached]
            reached.update(frontier)
        return sorted(r for r in reached if r in still and self.id in waits(r))

    def _step_aside(self, t: float, pose: np.ndarray, b: Beacon, nb: Neighbours,
                    within: HalfPlanes | None = None) -> bool:
        """Drive to the nearest free spot clear of the asker's path ahead (found as a robot making way at its goal
        finds one) when the way there and the spot enter no corridor the robot holds no lease of (and stay in
        ``within`` when given)."""
        route = self.make_way.route_to_spot(np.asarray(pose[:2], float), [b], nb, within)
        if route is None or (self.gate is not None and
                             not all(self.gate.allowed_from(pose[:2], q) for q in route)):
            return False
        return self.resolver.step_aside(t, route)

    def _beacon(self, t: float, st: RobotState) -> Beacon:
        """This tick's beacon: the robots it waited on last tick and, while it does and for a while after, its
        path ahead (so a parked robot in its way can make way, and knows when it has passed)."""
        cfg = self.cfg
        since, on = self._asking
        held_at, held = self._held_by
        if held and not self.arrived:
            on, since = tuple(sorted(set(on) | set(held))), max(since, held_at)
        aim: list[float] = []
        if self.arrived:  # making way, and asking parked robots in its way to make way in turn
            on, aim = self.make_way.asks, self.make_way.ask_aim
        elif self.variant.bvc and self.tracker.path is not None and t - since <= cfg.make_way.aim_linger:
            aim = self._aim_ahead()
        bound = self.gate.bound_for if self.gate is not None and not self.arrived else None
        return Beacon(self.id, self.seq, t, st.x, st.y, st.theta, st.v, st.omega, cfg.robot_radius, self.status(),
                      list(on), aim, bound)

    def _aim_ahead(self) -> list[float]:
        """:func:`aim_points` of the path ahead of the progress; the last answer again while the path and the
        progress are the same (a robot held back asks for tick after tick standing where it is)."""
        path, k = self.tracker.path, self.tracker.progress
        memo = self._aim_memo
        if memo is None or memo[0] is not path or memo[1] != k:
            memo = self._aim_memo = (path, k, aim_points(path.x, path.y, k, self.cfg.make_way))
        return list(memo[2])

    def _parked(self, t: float, pose: np.ndarray, st: RobotState, beacon: Beacon,
                requests: tuple[ReservationRequest, ...]) -> Action:
        """A tick at the goal: stand, or make way for a robot this one holds back (and come back)."""
        cfg = self.cfg
        target = None
        cell = None
        if self.variant.bvc:
            nb = self._around(t, pose)
            target = self.make_way.step(t, pose, self.neighbours.recent(t), nb)
            if target is not None:
                cell = self._cell(pose, nb) if len(nb) else None
        if target is None:
            v, w = track(pose, st.v, st.omega, pose[:2], None, cfg.limits, cfg.dt, cfg.control, None)
            if self.commitment is not None:
                v, w, beacon = self._commit(t, pose, st, v, w, cell, beacon,
                                            _fixed(pose[:2]))
        else:
            escape = self.resolver.escape_target(t, pose)
            target = target if escape is None else escape
            v, w = track(pose, st.v, st.omega, target, cell, cfg.limits, cfg.dt, cfg.control, self._clearance)
            # wedged against a wall on the way (a corridor's corner): back off it as a driving robot does
            if self.resolver.frozen(t, pose, *self._wedged(pose, st, v, w, target, cell)):
                target = self.resolver.escape_target(t, pose)
                v, w = track(pose, st.v, st.omega, target, cell, cfg.limits, cfg.dt, cfg.control, self._clearance)
            if self.commitment is not None:
                v, w, beacon = self._commit(t, pose, st, v, w, cell, beacon,
                                            _fixed(target))
        self.last_cell = cell
        tracker = self.tracker
        return Action(Command(self.id, self.seq, t, v, w), beacon, requests,
                      Telemetry(tracker.path_id, tracker.progress, 0, False, None,
                                None if target is None else (float(target[0]), float(target[1]))))

    def _wedged(self, pose, st, v, w, target, cell, free=lambda: True) -> tuple[bool, bool]:
        """(moving, wall) for the resolver's :meth:`~DeadlockResolver.frozen`: the controller gave a speed; or it
        did not, the target is not where the robot stands, ``free()`` (nothing else holds it back) and the
        controller would move it were the walls not there. A turn on the spot is not moving: a robot the walls
        hold at a corner's edge turns a little each time its path is replanned, and its turn rate decays for a
        second after (it was never frozen, and stood there for good)."""
        cfg = self.cfg
        moving = abs(v) > 1e-3
        wall = not moving and math.hypot(target[0] - pose[0], target[1] - pose[1]) > cfg.control.deadband and \
            free() and track(pose, st.v, st.omega, target, cell, cfg.limits, cfg.dt, cfg.control, None)[0] > 1e-3
        return moving, wall

    def _unfreeze(self, t, pose, st, v, w, target, cell, nb, stop_index, queue, retreat):
        """A robot the controller will not move because of a wall (it would move it were the walls not there),
        while nothing else holds it back, backs off the wall along the clearance's gradient and then replans
        from where it stands (the resolver's escape); (v, ω, target) for this tick."""
        cfg, resolver = self.cfg, self.resolver
        if resolver.escaping and not resolver.detouring:  # off the wall: a path from here
            resolver.escaping = False
            self._plan_from(pose)
        moving, wall = self._wedged(pose, st, v, w, target, cell, lambda: retreat is None and
                                    self._wait(cell, nb, stop_index, queue)[0] is WaitKind.NONE)
        if resolver.frozen(t, pose, moving, wall):
            target = resolver.resolve(t, pose, cell, nb, True, self.tracker, target,
                                      replan=lambda: False, retarget=lambda: target)
            v, w = track(pose, st.v, st.omega, target, cell, cfg.limits, cfg.dt, cfg.control, self._clearance)
        return v, w, target

    def _wait(self, cell: HalfPlanes | None, nb: Neighbours, stop_index: int | None,
              queue: tuple[int, int] | None) -> tuple[WaitKind, tuple[int, ...], int | None]:
        """What holds the robot back this tick (for the deadlock explainer and the world's stop rule): every
        route blocked, the mouth queue, a stop point without a grant, or its cell; nothing while it drives."""
        gate, tracker = self.gate, self.tracker
        if gate is not None and self.waiting:
            blocked = gate.client.blocked()
            corridor = blocked[0] if blocked else gate.next_corridor(tracker)
            holders = tuple(sorted({h for c in blocked if (h := gate.holder_of(c)) is not None}))
            return WaitKind.BLOCKED, holders, corridor
        last, why = tracker.limit(cell, stop_index)
        if why is Limit.STOP and gate is not None:
            if queue is not None:
                return WaitKind.QUEUE, (queue[1],), queue[0]
            corridor = gate.next_corridor(tracker)
            holder = gate.holder_of(corridor) if corridor is not None else None
            return WaitKind.CORRIDOR, () if holder is None else (holder,), corridor
        if why is Limit.CELL and cell is not None:
            path = tracker.path
            k = min(last + 1, path.x.size - 1)
            p = np.array([path.x[k], path.y[k]])
            over = np.flatnonzero(cell.normals @ p > cell.offsets)  # the planes the next sample crosses
            owners = self._plane_ids if self._plane_ids is not None else nb.ids
            return WaitKind.CELL, tuple(sorted({int(owners[j]) for j in over if j < len(owners)})), None
        return WaitKind.NONE, (), None

    def _target(self, cell: HalfPlanes | None, stop_index: int | None) -> np.ndarray:
        """The look-ahead target, held where the gate says a robot waiting for a corridor stands."""
        if self.gate is not None:
            stop_index, spot = self.gate.hold(self.waiting, stop_index, self.tracker)
            if spot is not None:
                return spot
        return self.tracker.target(self.goal, cell, stop_index)

    def _cell(self, pose: np.ndarray, nb: Neighbours) -> HalfPlanes:
        """The Buffered Voronoi Cell of the neighbours heard. Each neighbour's buffer is how far it can have moved
        since its beacon (its speed then, accelerating at a_max, never above v_max) when lag-aware, else one
        tick's worth."""
        cfg = self.cfg
        lag = np.maximum(nb.age, cfg.dt) if self.variant.lag_aware else np.full(len(nb), cfg.dt)
        reach = np.minimum(cfg.limits.v_max, nb.speed + cfg.limits.a_max * lag) * lag
        self._plane_ids = None
        if self._sweeps is not None:  # variant commit: one plane per sample of each neighbour's committed run
            pts, radii, buf, ids = [], [], [], []
            for j, sw in enumerate(self._sweeps):
                if sw is None:
                    sw = (nb.p[j:j + 1], float(reach[j]))
                pts.append(sw[0])
                m = sw[0].shape[0]
                radii.append(np.full(m, nb.r[j]))
                buf.append(np.full(m, sw[1]))
                ids.append(np.full(m, nb.ids[j], np.int64))
            self._plane_ids = np.concatenate(ids)
            return buffered_voronoi_cell(pose[:2], cfg.robot_radius, np.vstack(pts), np.concatenate(radii),
                                         np.concatenate(buf), self_id=self.id, neighbour_ids=self._plane_ids)
        return buffered_voronoi_cell(pose[:2], cfg.robot_radius, nb.p, nb.r, reach, self_id=self.id,
                                     neighbour_ids=nb.ids)

    # ------------------------------------------------------------------ variant commit
    def _around(self, t: float, pose: np.ndarray) -> Neighbours:
        """The neighbours heard nearby; in variant commit each placed where its committed run says it is now,
        with the stretch of run it can be on kept for the cell (``_sweeps``)."""
        nb = self.neighbours.around(t, pose[:2])
        self._sweeps = None
        if self.commitment is None or not self.variant.predict or not len(nb):
            return nb
        sweeps, p = [], nb.p.copy()
        for j, rid in enumerate(nb.ids):
            b = self.neighbours.beacons[int(rid)]
            sw = swept(b.x, b.y, b.run, float(nb.age[j]), self.cfg.commit, self.cfg.limits.v_max, self.cfg.dt) \
                if b.run \
                else None
            sweeps.append(sw)
            if sw is not None:
                p[j] = sw[0][-1]
        self._sweeps = sweeps
        return dataclasses.replace(nb, p=p)

    def _free_target(self, sim: np.ndarray, stop_index: int | None) -> np.ndarray:
        """Where the robot would drive from a forecast pose with no neighbours: the look-ahead point on its path
        from the nearest sample ahead of its progress (never past the stop point), or its holding spot."""
        tracker = self.tracker
        if self.gate is not None:
            _, spot = self.gate.hold(self.waiting, stop_index, tracker)
            if spot is not None:
                return spot
        path = tracker.path
        lo = tracker.progress
        hi = min(path.x.size, lo + tracker.params.progress_window)
        k = lo + int(np.argmin(np.hypot(path.x[lo:hi] - sim[0], path.y[lo:hi] - sim[1])))
        last = int(np.searchsorted(path.s, path.s[k] + tracker.params.lookahead, side="right") - 1)
        last = max(k, min(last, path.x.size - 1))
        while last + 1 < path.x.size and path.s[last] - path.s[k] < 1e-6 and last - k < tracker.params.turn_samples:
            last += 1
        if stop_index is not None:
            last = min(last, max(stop_index, lo))
        last = tracker.in_sight((float(sim[0]), float(sim[1])), k, last)
        if last >= path.x.size - 1:
            return np.asarray(self.goal, float)
        return np.array([path.x[last], path.y[last]])

    def _cell_at(self, t: float, pose: np.ndarray):
        """For the forecast: ``cell_at(τ, xy)``, the cell at xy among the neighbours heard now, each where its run
        says it will be at τ (held at the run's end past its horizon), one without a run where it was, the tube as
        the buffer. Optimistic on purpose: the forecast is what the robot announces it may do, not what it does; a
        tick is only driven inside the cell of what the robot knows then, and stopping always keeps the promise. A
        forecast that assumed every neighbour grows by its age would announce standing still for ever."""
        cfg = self.cfg
        nb = self.neighbours.around(t, pose[:2])
        if not len(nb):
            return None
        beacons = [self.neighbours.beacons[int(rid)] for rid in nb.ids]

        def cell_at(tau: float, xy: np.ndarray) -> HalfPlanes:
            pts, buf = np.empty((len(beacons), 2)), np.empty(len(beacons))
            for j, b in enumerate(beacons):
                got = None
                if b.run and self.variant.predict:
                    age = min(tau - b.t, run_horizon(b.run, cfg.commit))
                    got = predicted(b.x, b.y, b.run, age, cfg.commit, cfg.limits.v_max)
                pts[j], buf[j] = got if got is not None else (np.array([b.x, b.y]), cfg.commit.tube)
            return buffered_voronoi_cell(xy, cfg.robot_radius, pts, nb.r, buf, self_id=self.id,
                                         neighbour_ids=nb.ids)
        return cell_at

    def _reaches(self, t: float):
        """Variant commit (keeping its runs): when its newest binding run lets the robot be in a corridor, the
        corridor's polygon padded by the tube and the quantum (what a receiver allows); None otherwise."""
        c = self.commitment
        if c is None or not self.variant.keep:
            return None
        pad = self.cfg.commit.tube + self.cfg.commit.quantum
        by_id = self.gate.by_id
        return lambda cid: c.reaches(t, lambda pts: shapely.dwithin(by_id[cid].polygon, shapely.points(pts), pad))

    def _commit(self, t: float, pose: np.ndarray, st: RobotState, v: float, w: float, cell: HalfPlanes | None,
                beacon: Beacon, free) -> tuple[float, float, Beacon]:
        """Variant commit: the command that keeps the robot's announced runs, and this tick's beacon with the
        run it announces now."""
        c = self.commitment
        if self.variant.keep:
            v, w = c.drive(t, pose, st.v, st.omega, (v, w), cell)
        else:  # ablation commit-nokeep: each run is a fresh forecast that binds nothing
            c.forget()
        pts = c.announce(t, pose, v, w, free, self._cell_at(t, pose))
        p = self.cfg.commit
        return v, w, dataclasses.replace(beacon, run=encode_run(st.x, st.y, pts, p.sample, p.quantum))

    def _orca_command(self, pose: np.ndarray, st: RobotState, target: np.ndarray,
                      nb: Neighbours) -> tuple[float, float]:
        """Variant orca (see agent.orca): the ORCA velocity towards the path's target against the neighbours
        heard (positions extrapolated by their beacons' age) and the map, as a unicycle command."""
        cfg = self.cfg
        params = ORCAParams(neighbor_dist=cfg.sensing_radius)
        if self._orca is None:
            self._orca = ORCAObstacles(map_obstacles(self.lattice.world, params.wall_thickness), cfg.dt)
        lim = cfg.limits
        pref = preferred_velocity(pose[:2], target, self.goal, lim.v_max, params)
        vel_now = (st.v * math.cos(st.theta), st.v * math.sin(st.theta))
        nb_p = nb.p + nb.v * nb.age[:, None] if len(nb) else nb.p
        vel = orca_velocity(pose[:2], vel_now, cfg.robot_radius, pref, nb_p, nb.v, nb.r, self._orca, lim.v_max,
                            cfg.dt, params)
        return unicycle_from_velocity(pose, st.v, st.omega, vel, lim, cfg.dt, params, self._clearance)

    def _clearance_fn(self):
        """The controller's clearance (:data:`agent.control.Clearance`): on floats or arrays, the corner margin
        off, and a lower bound of the distance to the walls."""
        grid = self.clearance
        if grid is None:
            return None
        world = self.lattice.world
        res = grid.resolution
        near = self.cfg.robot_radius + self.cfg.exact_clearance_cells * res
        margin = self.cfg.corner_margin

        def clearance(x, y):
            # The raster answers far from obstacles, less its error of about a cell (so what it says is a lower
            # bound, and still above the radius: it answers only beyond ``near``); close to them, where that error
            # matters (a robot squeezing round a corridor's corner), the exact distance does.
            if np.ndim(x) == 0:
                c = grid.at(x, y)
                return (c - res if c > near else float(world.distance_to_obstacles(x, y))) - margin
            c = grid.lookup(x, y)
            close = c <= near
            c = c - res
            if close.any():
                c[close] = world.distance_to_obstacles(x[close], y[close])
            return c - margin
        return clearance


def _fixed(point):
    """A forecast's target that stays where it is (a detour's end, a holding spot, the robot's own place)."""
    fixed = np.array(point[:2], float)
    return lambda sim: fixed


def build_agent_core(sc: Scenario, spec: AgentSpec, *, lattice: Lattice | None = None,
                     corridors: tuple[Corridor, ...] | None = None, clearance: ClearanceGrid | None = None,
                     config: AgentConfig | None = None, variant: str | None = None) -> AgentCore:
    """One robot's core for a scenario: the one way every runner and process builds it (the scenario's
    lattice, corridors and clearance raster unless given, shared by robots of one process)."""
    from voronav.agent.navigation import scenario_lattice
    from voronav.world.corridors import scenario_corridors

    return AgentCore(spec, config or AgentConfig.from_scenario(sc, variant),
                     lattice if lattice is not None else scenario_lattice(sc),
                     corridors if corridors is not None else scenario_corridors(sc),
                     clearance if clearance is not None else cached_raster(sc.world, CLEARANCE_RESOLUTION))
