"""One robot's brain as a pure core: (own state, neighbours as received, reservation replies, time) -> (command,
beacon, reservation requests, telemetry). No sockets, no clocks: the runner or the agent process passes time in.

Per tick (the paper's Algorithm 1 with Algorithm 2 every ``replan_period``):

1. keep the newest beacon of every neighbour; forget those not heard from for ``beacon_timeout``;
2. corridor logic (variant ``full``): book ahead, and a stop point before an entry not yet granted; a denial
   (Case 3) blocks that corridor and the goal field is recomputed around it;
3. congestion replanning (``congestion``, ``full``): the current path and the path through each lattice successor,
   scored by the congestion metric, argmin with hysteresis;
4. the Buffered Voronoi Cell of the neighbours heard (not ``independent``), inflated by how far each neighbour can
   have moved since its beacon was sent;
5. advance along the path only as far as it stays inside the cell, and track that point with the unicycle
   controller within the robot's limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import Point

from voronav.agent.bvc import HalfPlanes, buffered_voronoi_cell, furthest_inside_along_path
from voronav.agent.congestion import CongestionParams, Neighbours, choose, congestion_terms, positions_at, sample_times
from voronav.agent.control import ControllerParams, UnicycleLimits, track
from voronav.agent.corridor_client import CorridorClient, CorridorParams
from voronav.agent.lattice import Lattice
from voronav.agent.orca import (
    ORCAObstacles,
    ORCAParams,
    map_obstacles,
    orca_velocity,
    preferred_velocity,
    unicycle_from_velocity,
)
from voronav.agent.planner import CostToGo, Path, Planner
from voronav.world.corridors import Corridor
from voronav.world.errors import PlanningError
from voronav.world.geometry import ClearanceGrid
from voronav.world.messages import (
    ARRIVED,
    DRIVING,
    STOPPED,
    WAITING,
    Beacon,
    Command,
    ReservationReply,
    ReservationRequest,
    RobotState,
)
from voronav.world.scenario import VARIANTS, AgentSpec, Scenario


@dataclass(frozen=True)
class AgentConfig:
    """Everything an agent core is parameterised by; ``from_scenario`` fills it from a scenario."""

    robot_radius: float
    limits: UnicycleLimits
    dt: float
    goal_tolerance: float
    sensing_radius: float
    variant: str = "full"
    replan_period: float = 0.5
    congestion: CongestionParams = field(default_factory=CongestionParams)
    corridor: CorridorParams = field(default_factory=CorridorParams)
    control: ControllerParams = field(default_factory=ControllerParams)
    beacon_timeout: float = 2.0  # forget a neighbour not heard from for this long (s)
    # inflate each neighbour's buffer by how far it can have moved since its beacon, else by one tick; variant
    # "bvc" is the plain method (never lag-aware), "bvc-lag" the same with it
    lag_aware: bool = True
    replan_deviation: float = 0.6  # re-extract the path when the robot is this far from it (m)
    candidate_steps: int = 14  # lattice steps of each candidate path scored by the congestion metric
    # Deadlock resolution. A robot that has not advanced along its path for ``stuck_time`` (while not holding
    # for a corridor) yields: the neighbours blocking it that have priority (a lower id) or have arrived become
    # temporary obstacles for ``yield_time`` and it replans around them, as the paper does for reserved
    # corridors. When no such path exists it falls back on the right-hand rule of the BVC method (Zhou et al.
    # 2017): it steps to the right of the line towards its nearest neighbour for up to ``detour_time``.
    stuck_time: float = 2.0
    stuck_progress: float = 0.05  # m of path progress that counts as advancing
    yield_gap: float = 0.6  # neighbours closer than this (gap between disks, m) count as blocking
    yield_time: float = 6.0
    parked_margin: float = 0.15  # clearance kept from robots parked at their goals (m)
    wait_factor: float = 0.5  # Case 3: a detour is taken when it costs at most this x the wait (see above)
    queue_radius: float = 2.0  # near a corridor entry, give way to robots closer to it (m)
    wait_offset: float = 1.2  # waiting inside the stop point: stand this far beside it instead (m)
    detour_distance: float = 0.8
    detour_time: float = 3.0

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; known: {', '.join(VARIANTS)}")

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
class Action:
    command: Command
    beacon: Beacon
    requests: tuple[ReservationRequest, ...]
    telemetry: dict


class AgentCore:
    """The paper's method for one robot (or one of its ablations, by ``config.variant``)."""

    def __init__(self, agent: AgentSpec, config: AgentConfig, lattice: Lattice, corridors: tuple[Corridor, ...],
                 clearance: ClearanceGrid | None = None) -> None:
        self.id = agent.id
        self.agent = agent
        self.cfg = config
        self.lattice = lattice
        self.planner = Planner(lattice, cache_size=4)
        self.goal = (float(agent.goal[0]), float(agent.goal[1]))
        self.corridors = corridors
        self._corridor_by_id = {c.id: c for c in corridors}
        self.clearance = clearance
        self._clearance = self._clearance_fn()  # built once: the controller asks it every tick
        self.client = CorridorClient(agent.id, corridors, config.corridor) if config.variant == "full" else None
        self.neighbours: dict[int, Beacon] = {}
        self.base_field: CostToGo = self.planner.cost_to_go(self.goal, tolerance=config.goal_tolerance)
        self.field: CostToGo = self.base_field
        self.path: Path | None = None
        self.path_id = 0
        self.progress = 0
        self.last_replan = -math.inf
        self.seq = 0
        self.replans = 0
        self.arrived = False
        self.waiting = False  # every route blocked: waiting clear of the entry for a corridor to free up
        self.last_costs: np.ndarray | None = None
        self.last_cell: HalfPlanes | None = None  # the Buffered Voronoi Cell of the last tick (telemetry)
        self._advance_mark = (0.0, -1.0)  # (time, path arc length) when the robot last advanced
        self._detour: tuple[np.ndarray, float] | None = None  # (target, until)
        self._yield: tuple[tuple, float] | None = None  # (obstacle disks, until)
        self._retreat: np.ndarray | None = None  # making room at a corridor mouth for the robot ahead
        self._parked: dict[int, object] = {}  # robots at their goals near my path: static obstacles from now on
        self._wait_index: int | None = None  # path sample where the robot started waiting for a corridor
        self.detours = 0
        self.yields = 0
        self._orca: ORCAObstacles | None = None  # variant orca: the map's obstacles in RVO2, built on first use

    # ------------------------------------------------------------------ paths
    def _set_path(self, path: Path) -> None:
        self.path = path
        self.path_id += 1
        self.progress = 0
        self._advance_mark = (self._advance_mark[0], -1.0)

    def _plan_from(self, pose: np.ndarray) -> None:
        s = self.lattice.nearest_state(float(pose[0]), float(pose[1]), float(pose[2]))
        if not self.field.reachable(s):
            # the robot stands inside a temporary obstacle (a neighbour it yielded to moved, it was pushed into
            # a blocked corridor's mouth): plan on the field without temporary obstacles
            self._yield = None
            self.field = self.base_field
            if not self.field.reachable(s):
                raise PlanningError(f"agent {self.id}: goal unreachable from its state")
        self._set_path(self.planner.extract_path(s, self.field))

    def _update_progress(self, xy: np.ndarray) -> float:
        path = self.path
        lo = self.progress
        hi = min(path.x.size, lo + 80)
        d = np.hypot(path.x[lo:hi] - xy[0], path.y[lo:hi] - xy[1])
        k = int(np.argmin(d))
        self.progress = lo + k
        return float(d[k])

    def _blocked_geoms(self) -> tuple:
        """Temporary obstacles now: corridors reserved the other way (Case 3) and neighbours yielded to."""
        blocked = tuple(self._corridor_by_id[c].polygon for c in self.client.blocked()) if self.client else ()
        if self._yield is not None:
            blocked += self._yield[0]
        return blocked + tuple(self._parked[k] for k in sorted(self._parked))

    def _recompute_field(self, pose: np.ndarray, t: float) -> bool:
        """Goal field around the temporary obstacles; False (field unchanged) when the robot waits instead.

        Case 3 with a choice the paper leaves open: a robot denied a corridor takes the route around it only if
        that route costs no more than waiting for the corridor to free up (``wait_factor`` x the wait) plus the
        current route; otherwise, and when every route is blocked, it waits clear of the entry.
        """
        blocked = self._blocked_geoms()
        field_ = self.planner.cost_to_go(self.goal, blocked=blocked, tolerance=self.cfg.goal_tolerance)
        s = self.lattice.nearest_state(float(pose[0]), float(pose[1]), float(pose[2]))
        alt = float(field_.cost[s])
        wait = 0.0
        if self.client is not None and self.client.blocked_until:
            wait = max(0.0, max(self.client.blocked_until.values()) - t)
        here = float(self.field.cost[s]) if self.field.reachable(s) else math.inf
        worth = not self.client or not self.client.blocked_until or alt <= here + self.cfg.wait_factor * wait
        if np.isfinite(alt) and worth:
            self.field = field_
            self.waiting = False
            self._set_path(self.planner.extract_path(s, field_))
            self.replans += 1
            return True
        self.waiting = self.client is not None and bool(self.client.blocked())
        return False

    # ------------------------------------------------------------------ congestion (Algorithm 2)
    def _congestion_replan(self, pose: np.ndarray, nb: Neighbours) -> None:
        cfg = self.cfg
        lat = self.lattice
        s0 = lat.nearest_state(float(pose[0]), float(pose[1]), float(pose[2]))
        targets, costs = self.planner.successor_costs(s0, self.field)
        ok = np.isfinite(costs)
        targets, costs = targets[ok], costs[ok]
        taus = sample_times(cfg.congestion)
        path = self.path
        t_now = float(path.t[self.progress])
        cand_xy = [positions_at(taus, path.t, path.x, path.y, t_now)]
        totals = [float(path.duration - t_now + self.field.cost[path.states[-1]])]
        for succ, total in zip(targets, costs):
            seq = [int(s0)] + self.planner.state_sequence(int(succ), self.field, max_steps=cfg.candidate_steps)
            cand = self.planner.path_from_states(seq)
            cand_xy.append(positions_at(taus, cand.t, cand.x, cand.y))
            totals.append(float(total))
        terms = congestion_terms(np.stack(cand_xy), np.asarray(totals), cfg.robot_radius, nb, cfg.congestion)
        self.last_costs = terms
        pick = choose(terms[:, 0], 0, cfg.congestion.hysteresis)
        if pick != 0:
            self._set_path(self.planner.path_through(s0, int(targets[pick - 1]), self.field))
            self.replans += 1

    # ------------------------------------------------------------------ the tick
    def _neighbour_arrays(self, t: float, xy: np.ndarray) -> tuple[Neighbours, np.ndarray, np.ndarray]:
        """Neighbours heard recently within the sensing radius; their beacons' ages; rows of (id, status)."""
        rows = []
        for rid, b in sorted(self.neighbours.items()):
            if t - b.t > self.cfg.beacon_timeout:
                continue
            if math.hypot(b.x - xy[0], b.y - xy[1]) > self.cfg.sensing_radius:
                continue
            rows.append((b.x, b.y, b.v * math.cos(b.theta), b.v * math.sin(b.theta), b.radius, t - b.t, rid,
                         b.status, abs(b.v)))
        if not rows:
            return Neighbours.empty(), np.zeros(0), np.zeros((0, 3))
        a = np.asarray(rows, dtype=np.float64)
        return Neighbours(a[:, 0:2], a[:, 2:4], a[:, 4]), a[:, 5], a[:, 6:9]

    def step(self, obs: Observation) -> Action:
        """One tick of the robot (see the module docstring)."""
        cfg = self.cfg
        t = obs.t
        st = obs.state
        pose = np.array([st.x, st.y, st.theta])
        for b in obs.beacons:
            if b.robot != self.id:
                old = self.neighbours.get(b.robot)
                if old is None or b.t >= old.t:
                    self.neighbours[b.robot] = b
        requests: list[ReservationRequest] = []
        self.seq += 1
        status = ARRIVED if self.arrived else (WAITING if self.waiting else DRIVING)
        beacon = Beacon(self.id, self.seq, t, st.x, st.y, st.theta, st.v, st.omega, cfg.robot_radius, status)
        if not self.arrived and math.hypot(st.x - self.goal[0], st.y - self.goal[1]) <= cfg.goal_tolerance:
            self.arrived = True
            if self.client:
                requests += self.client.release_all(t)
        if self.arrived:
            v, w = track(pose, st.v, st.omega, pose[:2], None, cfg.limits, cfg.dt, cfg.control, None)
            return Action(Command(self.id, self.seq, t, v, w), beacon, tuple(requests), {"arrived": True})

        if self.path is None:
            self._plan_from(pose)
        if self._update_progress(pose[:2]) > cfg.replan_deviation:
            self._plan_from(pose)
        nb, age, who = self._neighbour_arrays(t, pose[:2])
        if cfg.variant not in ("independent", "orca") and self._plan_around_parked(pose, nb, who):
            self._recompute_field(pose, t)
        if self._yield is not None and t >= self._yield[1]:
            self._yield = None
            self._recompute_field(pose, t)

        stop_index = None
        if self.client is not None:
            out = self.client.update(t, self.path, self.path_id, self.progress, (st.x, st.y), list(obs.replies))
            requests += out.requests
            if out.blocked_changed:
                self._recompute_field(pose, t)
                out2 = self.client.update(t, self.path, self.path_id, self.progress, (st.x, st.y), [])
                requests += out2.requests
                stop_index = out2.stop_index
            else:
                stop_index = out.stop_index
        if cfg.variant in ("congestion", "full") and t - self.last_replan >= cfg.replan_period - 1e-9 \
                and not self.waiting:
            self.last_replan = t
            self._congestion_replan(pose, nb)
            self._update_progress(pose[:2])
            if self.client is not None:
                out = self.client.update(t, self.path, self.path_id, self.progress, (st.x, st.y), [])
                requests += out.requests
                stop_index = out.stop_index

        self._retreat = None
        if self.client is not None:
            stop_index = self._mouth_queue(pose, nb, who, stop_index)

        cell: HalfPlanes | None = None
        if cfg.variant not in ("independent", "orca") and len(nb):
            lag_aware = cfg.lag_aware and cfg.variant != "bvc"
            lag = np.maximum(age, cfg.dt) if lag_aware else np.full(len(nb), cfg.dt)
            # how far each neighbour can have moved since its beacon: its speed then, accelerating at a_max,
            # never above v_max
            reach = np.minimum(cfg.limits.v_max, who[:, 2] + cfg.limits.a_max * lag) * lag
            cell = buffered_voronoi_cell(pose[:2], cfg.robot_radius, nb.p, nb.r, reach,
                                         self_id=self.id, neighbour_ids=who[:, 0].astype(np.int64))

        self.last_cell = cell
        target = self._target(pose, cell, stop_index)
        if cfg.variant == "orca":
            v, w = self._orca_command(pose, st, target, nb, age)
        else:
            target = self._resolve_deadlock(t, pose, cell, nb, who, stop_index, target)
            if self._retreat is not None:
                target = self._retreat
            v, w = track(pose, st.v, st.omega, target, cell, cfg.limits, cfg.dt, cfg.control, self._clearance)
        telemetry = {"path_id": self.path_id, "progress": self.progress, "neighbours": len(nb),
                     "waiting": self.waiting, "stop_index": stop_index, "target": (float(target[0]),
                                                                                     float(target[1]))}
        return Action(Command(self.id, self.seq, t, v, w), beacon, tuple(requests), telemetry)

    def _orca_command(self, pose: np.ndarray, st: RobotState, target: np.ndarray, nb: Neighbours,
                      age: np.ndarray) -> tuple[float, float]:
        """Variant orca (see agent.orca): the ORCA velocity towards the path's target against the neighbours
        heard (positions extrapolated by their beacons' age) and the map, as a unicycle command."""
        cfg = self.cfg
        params = ORCAParams(neighbor_dist=cfg.sensing_radius)
        if self._orca is None:
            self._orca = ORCAObstacles(map_obstacles(self.lattice.world, params.wall_thickness), cfg.dt)
        lim = cfg.limits
        pref = preferred_velocity(pose[:2], target, self.goal, lim.v_max, params)
        vel_now = (st.v * math.cos(st.theta), st.v * math.sin(st.theta))
        nb_p = nb.p + nb.v * age[:, None] if len(nb) else nb.p
        vel = orca_velocity(pose[:2], vel_now, cfg.robot_radius, pref, nb_p, nb.v, nb.r, self._orca, lim.v_max,
                            cfg.dt, params)
        return unicycle_from_velocity(pose, st.v, st.omega, vel, lim, cfg.dt, params, self._clearance)

    def remaining(self, x: float, y: float, theta: float) -> float:
        """Cost-to-go (s) from a pose on the unblocked goal field: what a stall detector watches; -1 off the
        lattice (no information)."""
        if self.arrived:
            return 0.0
        try:
            s = self.lattice.nearest_state(x, y, theta)
        except PlanningError:
            return -1.0
        c = float(self.base_field.cost[s])
        return c if math.isfinite(c) else 1e9

    def _plan_around_parked(self, pose: np.ndarray, nb: Neighbours, who: np.ndarray) -> bool:
        """Robots that have arrived never move again: once one stands near my remaining path, it becomes a
        static obstacle of my planner (a disk of both radii plus ``parked_margin``), so my path goes round it
        at a distance the cells allow instead of squeezing past. True when the set grew."""
        parked = np.isin(who[:, 1], (ARRIVED, STOPPED)) if len(nb) else np.zeros(0, bool)
        grew = False
        path = self.path
        xs, ys = path.x[self.progress::4], path.y[self.progress::4]
        for j in np.flatnonzero(parked):
            rid = int(who[j, 0])
            if rid in self._parked:
                continue
            reach = float(nb.r[j]) + self.cfg.robot_radius + self.cfg.parked_margin
            px, py = float(nb.p[j, 0]), float(nb.p[j, 1])
            if xs.size == 0 or float(np.min(np.hypot(xs - px, ys - py))) > reach + 0.2:
                continue
            mine = math.hypot(pose[0] - px, pose[1] - py)
            self._parked[rid] = Point(px, py).buffer(max(0.05, min(reach, mine - 0.1)), 12)
            grew = True
        return grew

    def _allowed(self, xy: np.ndarray) -> bool:
        """False for a point inside a corridor the robot holds no lease of (a detour must not slip into one)."""
        if self.client is None:
            return True
        for c in self.corridors:
            if c.contains(float(xy[0]), float(xy[1])) and not self.client.holds(c.id):
                return False
        return True

    def _mouth_queue(self, pose: np.ndarray, nb: Neighbours, who: np.ndarray, stop_index: int | None
                     ) -> int | None:
        """One robot at a time near a corridor's mouth: within ``queue_radius`` of the next entry only the robot
        closest to it may drive; the others hold at the edge of that zone (or where they are, if already in it,
        backing away from a robot ahead that they are in the way of). Robots coming out of the corridor are in
        the zone too, so the crowd waiting to go in leaves them a lane."""
        path = self.path
        nxt = [cr for cr in self.client.crossings(path, self.path_id) if cr.entry_index > self.progress
               and not self._corridor_by_id[cr.corridor].contains(float(pose[0]), float(pose[1]))]
        if not nxt or not len(nb):
            return stop_index
        zone = self.cfg.queue_radius
        entry = nxt[0].entry_index
        e = np.array([path.x[entry], path.y[entry]])
        d_me = float(np.hypot(*(pose[:2] - e)))
        if d_me > zone + 2.0:
            return stop_index
        d = np.hypot(nb.p[:, 0] - e[0], nb.p[:, 1] - e[1])
        moving = who[:, 1] == DRIVING
        # a strict order (distance to the entry, then id) so that exactly one robot in the zone drives
        ahead = moving & (d < zone) & ((d < d_me) | ((d == d_me) & (who[:, 0] < self.id)))
        if not np.any(ahead):
            return stop_index
        if d_me >= zone:
            edge = path.s[entry] - zone
            hold = int(max(self.progress, np.searchsorted(path.s, edge, side="right") - 1))
        else:
            hold = self.progress
            gap = np.hypot(nb.p[:, 0] - pose[0], nb.p[:, 1] - pose[1]) - nb.r - self.cfg.robot_radius
            close = ahead & (gap < 0.5)
            if np.any(close):
                j = int(np.flatnonzero(close)[np.argmin(gap[close])])
                away = pose[:2] - nb.p[j]
                cand = pose[:2] + 0.6 * away / max(float(np.hypot(*away)), 1e-9)
                self._retreat = cand if self._allowed(cand) else None
        return hold if stop_index is None else min(stop_index, hold)

    def _waiting_spot(self, stop_index: int) -> np.ndarray:
        """Where to wait for a corridor: beside the path's stop point, clear of the entry, right side first."""
        path = self.path
        k = int(np.clip(stop_index, 0, path.x.size - 1))
        p = np.array([path.x[k], path.y[k]])
        j = min(path.x.size - 1, k + 5)
        d = np.array([path.x[j] - path.x[max(0, k - 5)], path.y[j] - path.y[max(0, k - 5)]])
        if np.hypot(*d) < 1e-9:
            return p
        d /= np.hypot(*d)
        for side in (np.array([d[1], -d[0]]), np.array([-d[1], d[0]])):
            q = p + self.cfg.wait_offset * side
            if self.clearance is None or float(self.clearance.lookup(q[0], q[1])) >= self.cfg.robot_radius + 0.15:
                return q
        return p

    def _target(self, pose: np.ndarray, cell: HalfPlanes | None, stop_index: int | None) -> np.ndarray:
        """Algorithm 1: the point ``lookahead`` ahead on the path, no further than the path stays in the cell and
        never past the corridor stop point."""
        path = self.path
        if self.waiting and stop_index is not None:
            # hold where the denial found the robot (some metres out), not at the mouth: waiting robots then
            # spread along their approaches instead of crowding the lane the other direction comes out of;
            # one already closer than the stop point goes to a spot beside it, clear of the entry
            if self._wait_index is None:
                self._wait_index = self.progress
            if self._wait_index > stop_index:
                return self._waiting_spot(stop_index)
            stop_index = min(stop_index, self._wait_index)
        else:
            self._wait_index = None
        s_here = path.s[self.progress]
        last = int(np.searchsorted(path.s, s_here + self.cfg.control.lookahead, side="right") - 1)
        last = max(self.progress, min(last, path.x.size - 1))
        # a turn in place: aim further along so the heading error shows the turn
        while last + 1 < path.x.size and path.s[last] - s_here < 1e-6 and last - self.progress < 40:
            last += 1
        if stop_index is not None:
            last = min(last, max(stop_index, self.progress))
        if cell is not None:
            last = min(last, furthest_inside_along_path(cell, path.x, path.y, self.progress))
        if last >= path.x.size - 1:
            return np.array(self.goal)
        return np.array([path.x[last], path.y[last]])

    def _resolve_deadlock(self, t: float, pose: np.ndarray, cell: HalfPlanes | None, nb: Neighbours,
                          who: np.ndarray, stop_index: int | None, target: np.ndarray) -> np.ndarray:
        """Deadlock resolution (see ``AgentConfig.stuck_time``): yield and replan, or the right-hand detour."""
        cfg = self.cfg
        s_now = float(self.path.s[self.progress])
        mark_s = self._advance_mark[1]
        holding = stop_index is not None and stop_index <= self.progress + 2
        if s_now > mark_s + cfg.stuck_progress or holding or self.waiting:
            self._advance_mark = (t, s_now)
        if self._detour is not None:
            goal, until = self._detour
            if t < until and math.hypot(goal[0] - pose[0], goal[1] - pose[1]) > 0.1:
                return goal
            self._detour = None
            self._advance_mark = (t, s_now)
        if cell is None or not len(nb) or t - self._advance_mark[0] < cfg.stuck_time:
            return target
        self._advance_mark = (t, s_now)
        gap = np.hypot(nb.p[:, 0] - pose[0], nb.p[:, 1] - pose[1]) - nb.r - cfg.robot_radius
        yield_to = (gap < cfg.yield_gap) & ((who[:, 0] < self.id) | np.isin(who[:, 1], (ARRIVED, STOPPED)))
        if yield_to.any() and self._yield is None:
            d = gap[yield_to] + nb.r[yield_to] + cfg.robot_radius
            disks = tuple(Point(float(x), float(y)).buffer(float(max(0.05, min(r + cfg.robot_radius + 0.15,
                                                                                   dd - 0.1))), 8)
                          for (x, y), r, dd in zip(nb.p[yield_to], nb.r[yield_to], d))
            self._yield = (disks, t + cfg.yield_time)
            self.yields += 1
            if self._recompute_field(pose, t):
                return self._target(pose, cell, stop_index)
            self._yield = None
        j = int(np.argmin(np.hypot(nb.p[:, 0] - pose[0], nb.p[:, 1] - pose[1])))
        a = nb.p[j] - pose[:2]
        a /= max(float(np.hypot(*a)), 1e-9)
        # to the right of the line towards the neighbour; where a wall stands there, back away from the
        # neighbour instead, and only then to the left
        # (each tilted away from the neighbour: sliding exactly along the cell's boundary leaves no room to move)
        right, left = np.array([a[1], -a[0]]) - 0.6 * a, np.array([-a[1], a[0]]) - 0.6 * a
        options = (right / np.linalg.norm(right), -a, left / np.linalg.norm(left))
        goal = pose[:2]
        for direction in options:
            cand = pose[:2] + cfg.detour_distance * direction
            if self._allowed(cand) and (self.clearance is None or
                                        float(self.clearance.lookup(cand[0], cand[1])) >= cfg.robot_radius + 0.1):
                goal = cand
                break
        self._detour = (goal, t + cfg.detour_time)
        self.detours += 1
        return goal

    def _clearance_fn(self):
        grid = self.clearance
        if grid is None:
            return None
        world = self.lattice.world
        near = self.cfg.robot_radius + 2 * grid.resolution

        def clearance(x: float, y: float) -> float:
            # the raster answers far from obstacles; close to them, where its error of about a cell matters
            # (a robot squeezing round a corridor's corner), the exact distance does
            # (less 2 cm: the controller checks points of the tick's arc, the chord between them can pass a
            # corner a little closer)
            c = float(grid.lookup(x, y))
            return (c if c > near else float(world.distance_to_obstacles(x, y))) - 0.02
        return clearance
