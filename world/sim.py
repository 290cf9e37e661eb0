"""The world core: a pure step function over all robots' unicycle kinematics, contact detection and arrival.

No sockets, no clocks, no globals, no randomness: :meth:`World.step` maps (state, commands) to (state, events)
and the same inputs always give the same outputs. The world process (the shell) owns time and the channel; this
module owns the physics.

Model, per step of ``dt`` seconds, for every robot (arrays in the fixed order of ``WorldState.ids``):

1. **Command.** A robot that is dead (``alive`` False) gets v = omega = 0 and does not move. Any other robot's
   commanded (v, omega) (an arrived one's too: it may make way for another and come back) is clipped to
   ``[v_min, v_max]`` and ``[-omega_max, omega_max]``. A robot with **no command** this step (or a command with a
   NaN component) is commanded (0, 0): its current (v, omega) decays toward zero under the acceleration limits,
   it does not keep its last command (the lockstep shell always sends one; a real-time shell that wants "the
   last command stands" passes the last command itself).
2. **Acceleration.** v and omega move toward the clipped command by at most ``a_max * dt`` and
   ``alpha_max * dt``. The new (v, omega) is held constant over the step.
3. **Integration.** Exact unicycle arc: the chord has length ``v dt sinc(omega dt / 2)`` and direction
   ``theta + omega dt / 2`` (this is the closed form ``x + v/omega (sin(theta + omega dt) - sin theta)``, ...,
   written so that it is exact and smooth through omega = 0; for |omega| < 1e-9 it is the straight line to
   rounding). The odometer grows by ``|v| dt``.
4. **Contact**, swept over the step, each robot moving on the straight chord from its start to its end position
   (the arc's sagitta, at most ``|v| |omega| dt^2 / 8``, i.e. 2.5 mm at 1 m/s, 2 rad/s, dt = 0.1 s, is not modelled):

   - robot-robot: the closed-form minimum over s in [0, 1] of the distance between two linearly moving centres;
     contact when it is below ``r_i + r_j - 1e-9``. Only pairs whose start distance is below
     ``r_i + r_j + d_i + d_j`` (d = chord length) can touch; a KD-tree finds them.
   - robot-obstacle: the disk swept along the chord comes within ``r - 1e-9`` of an obstacle polygon (exact,
     shapely STRtree ``dwithin``) or leaves the bounds (the bounds are convex, so the two end disks decide).
     Robots are culled before the exact query: with ``obstacle_check="exact"`` (default) by comparing bounding
     boxes with the obstacles' (up to CULL_MAX_OBSTACLES obstacles), with ``"raster"`` by a conservative
     clearance raster (a lower bound on the exact distance, built once; meant for maps with many obstacles such as
     MovingAI grids). Culling never changes the answer: both modes give identical results.

   Contact makes ``collided`` True for good and emits a ``contact_robot`` / ``contact_obstacle`` event when it
   *begins*: a pair (or a robot and the obstacles) in contact in consecutive steps is reported once; a pair that
   separates and touches again is reported again. A collided robot keeps moving (the metrics count it; the
   simulation does not stop it). Dead and arrived robots still take part in contact detection as obstacles.
5. **Arrival.** A robot whose end position is within ``goal_tolerance`` of its goal (position only, heading
   ignored) becomes ``arrived`` for good, ``arrival_time`` is the time after the step, and it stops: its v and
   omega are set to 0 at once (the trip is over; braking is not modelled). Arrival is the first time it got
   there: a robot that later leaves its goal to make way for another stays arrived.

Deadlock is not the world's business (it does not know the planner's cost-to-go); :class:`StallDetector` turns a
caller-supplied "distance left" series into a stalled mask.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import shapely
from scipy import ndimage
from scipy.spatial import cKDTree

from voronav.world.geometry import WorldMap
from voronav.world.messages import RobotState
from voronav.world.scenario import RobotSpec, Scenario

EPS_CONTACT = 1e-9  # overlap tolerance: touching exactly is not a contact
STRAIGHT_OMEGA = 1e-9  # below this |omega| the motion is a straight line (the sinc form is exact anyway)
CULL_MAX_OBSTACLES = 256  # above this many obstacles "exact" skips its bounding-box culling
EVENT_KINDS = ("contact_robot", "contact_obstacle", "arrival", "stall", "died")
ObstacleCheck = Literal["exact", "raster"]


# ============================================================================================ data
@dataclass(frozen=True)
class Limits:
    """Velocity and acceleration limits of a unicycle robot (v_min < 0 allows driving in reverse)."""

    v_max: float
    omega_max: float
    a_max: float
    alpha_max: float
    v_min: float = 0.0

    def __post_init__(self) -> None:
        for name in ("v_max", "omega_max", "a_max", "alpha_max"):
            val = getattr(self, name)
            if not (math.isfinite(val) and val > 0):
                raise ValueError(f"Limits.{name} must be a positive finite number, got {val!r}")
        if not (math.isfinite(self.v_min) and self.v_min <= 0.0):
            raise ValueError(f"Limits.v_min must be finite and <= 0 (0 = forward only), got {self.v_min!r}")

    @classmethod
    def from_robot(cls, robot: RobotSpec, *, v_min: float = 0.0) -> Limits:
        """The limits of a scenario's robot model (forward only unless ``v_min`` < 0)."""
        return cls(v_max=robot.v_max, omega_max=robot.omega_max, a_max=robot.a_max,
                   alpha_max=robot.alpha_max, v_min=v_min)


@dataclass(frozen=True)
class Event:
    """Something that happened during a step: ``kind`` is one of EVENT_KINDS; ``other`` the second robot or -1."""

    t: float
    kind: str
    robot: int
    other: int = -1
    detail: str = ""


_ARRAY_FIELDS = ("ids", "x", "y", "theta", "v", "omega", "radius", "arrived", "collided", "alive",
                 "odometer", "arrival_time", "touching_obstacle")


@dataclass(frozen=True, eq=False)
class WorldState:
    """Ground truth of all robots at time ``t``: one row per robot, in the fixed order of ``ids``.

    Arrays are read-only (arrays passed in are flagged read-only, not copied). ``touching`` (pairs of robot ids,
    the robot in the lower row first) and ``touching_obstacle`` say who
    was in contact during the step that led here, so that a contact is reported once when it begins.
    Compare states with :meth:`equals` (``==`` is identity: the fields are arrays).
    """

    ids: np.ndarray  # int64 [N]
    x: np.ndarray  # float64 [N]
    y: np.ndarray
    theta: np.ndarray  # radians in [-pi, pi)
    v: np.ndarray  # m/s, held over the step that led here
    omega: np.ndarray  # rad/s
    t: float
    radius: np.ndarray  # float64 [N]
    arrived: np.ndarray  # bool [N], sticky
    collided: np.ndarray  # bool [N], sticky
    alive: np.ndarray  # bool [N]; False: the robot's process died, it stays where it is as an obstacle
    odometer: np.ndarray  # metres driven
    arrival_time: np.ndarray  # sim seconds, nan until arrived
    touching_obstacle: np.ndarray  # bool [N]: in contact with an obstacle or the bounds during the last step
    touching: frozenset[tuple[int, int]] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        n = len(self.ids)
        for name in _ARRAY_FIELDS:
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray) or arr.shape != (n,):
                raise ValueError(f"WorldState.{name} must be an array of shape ({n},)")
            if arr.flags.writeable:
                arr.setflags(write=False)

    @property
    def n(self) -> int:
        """Number of robots."""
        return len(self.ids)

    @property
    def positions(self) -> np.ndarray:
        """Centres as an [N, 2] array (a new array)."""
        return np.column_stack([self.x, self.y])

    @property
    def poses(self) -> np.ndarray:
        """(x, y, theta) as an [N, 3] array (a new array)."""
        return np.column_stack([self.x, self.y, self.theta])

    def index_of(self, robot_id: int) -> int:
        """Row of a robot id; KeyError if there is no such robot."""
        hits = np.flatnonzero(self.ids == robot_id)
        if hits.size == 0:
            raise KeyError(f"no robot with id {robot_id}")
        return int(hits[0])

    def robot_states(self) -> list[RobotState]:
        """Every robot's ground truth as a bus message."""
        return [RobotState(robot=int(self.ids[i]), t=float(self.t), x=float(self.x[i]), y=float(self.y[i]),
                           theta=float(self.theta[i]), v=float(self.v[i]), omega=float(self.omega[i]))
                for i in range(self.n)]

    def equals(self, other: WorldState) -> bool:
        """True when every field is identical (NaNs in the same places count as equal)."""
        if not isinstance(other, WorldState) or self.n != other.n or self.t != other.t:
            return False
        if self.touching != other.touching:
            return False
        return all(np.array_equal(getattr(self, f), getattr(other, f), equal_nan=getattr(self, f).dtype.kind == "f")
                   for f in _ARRAY_FIELDS)


# ============================================================================================ geometry helpers
def swept_pair_min_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> np.ndarray:
    """Minimum over s in [0, 1] of |(q0 + s (q1 - q0)) - (p0 + s (p1 - p0))| for arrays of pairs ([K, 2] each)."""
    d0 = q0 - p0
    w = (q1 - q0) - (p1 - p0)
    ww = np.einsum("ij,ij->i", w, w)
    dw = np.einsum("ij,ij->i", d0, w)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(ww > 0.0, np.clip(-dw / np.where(ww > 0.0, ww, 1.0), 0.0, 1.0), 0.0)
    closest = d0 + s[:, None] * w
    return np.hypot(closest[:, 0], closest[:, 1])


def _clip(a: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """np.clip without its overhead (a few microseconds a call, and the step makes several)."""
    return np.minimum(np.maximum(a, lo), hi)


def _wrap(theta: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-pi, pi)."""
    return (theta + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class _SafeRaster:
    """Conservative obstacle clearance: ``lower(x, y)`` never exceeds the exact distance to the obstacles.

    A cell is occupied when its square touches an obstacle (so thin walls are never lost); the EDT between cell
    centres minus ``sqrt(2) * res`` (half a diagonal at each end) bounds the exact distance from below.
    """

    origin: tuple[float, float]
    res: float
    lower_grid: np.ndarray  # [ny, nx]

    @classmethod
    def build(cls, world_map: WorldMap, res: float) -> _SafeRaster:
        xmin, ymin, xmax, ymax = world_map.bounds
        nx = max(1, int(math.ceil((xmax - xmin) / res)))
        ny = max(1, int(math.ceil((ymax - ymin) / res)))
        occupied = np.zeros((ny, nx), bool)
        for poly in world_map.obstacles:  # only the cells inside each obstacle's bounding box can touch it
            bx0, by0, bx1, by1 = poly.bounds
            j0 = max(0, int(math.floor((bx0 - xmin) / res)) - 1)
            i0 = max(0, int(math.floor((by0 - ymin) / res)) - 1)
            j1 = min(nx, int(math.floor((bx1 - xmin) / res)) + 2)
            i1 = min(ny, int(math.floor((by1 - ymin) / res)) + 2)
            if j1 <= j0 or i1 <= i0:
                continue
            jj, ii = np.meshgrid(np.arange(j0, j1), np.arange(i0, i1))
            x0 = xmin + jj * res
            y0 = ymin + ii * res
            if poly.equals(poly.envelope):  # a rectangle: every cell its bounding box touches, touches it
                hit = (x0 <= bx1) & (x0 + res >= bx0) & (y0 <= by1) & (y0 + res >= by0)
            else:
                shapely.prepare(poly)
                hit = shapely.intersects(poly, shapely.box(x0, y0, x0 + res, y0 + res))
            occupied[i0:i1, j0:j1] |= hit
        if not occupied.any():
            lower = np.full((ny, nx), np.inf)
        else:
            lower = ndimage.distance_transform_edt(~occupied) * res - math.sqrt(2.0) * res
            lower[occupied] = 0.0
        return cls((xmin, ymin), res, lower)

    def lower(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ny, nx = self.lower_grid.shape
        j = np.floor((x - self.origin[0]) / self.res).astype(np.int64)
        i = np.floor((y - self.origin[1]) / self.res).astype(np.int64)
        inside = (i >= 0) & (i < ny) & (j >= 0) & (j < nx)
        out = np.zeros(np.shape(x))
        out[inside] = self.lower_grid[i[inside], j[inside]]
        return out


# ============================================================================================ the world
class World:
    """The static parts of a simulation (map, goals, limits, dt) and the pure step function over a WorldState.

    ``goals[k]`` is the goal (x, y) of the robot in row k of the states this world steps. ``obstacle_check`` and
    ``raster_resolution`` choose how robots far from obstacles are culled (see the module docstring).
    """

    def __init__(self, world_map: WorldMap, goals: np.ndarray, limits: Limits, dt: float, goal_tolerance: float,
                 *, obstacle_check: ObstacleCheck = "exact", raster_resolution: float = 0.1) -> None:
        goals = np.asarray(goals, dtype=np.float64)
        if goals.ndim != 2 or goals.shape[1] < 2:
            raise ValueError(f"goals must be an (N, 2) array, got shape {goals.shape}")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be positive, got {dt!r}")
        if not (math.isfinite(goal_tolerance) and goal_tolerance > 0):
            raise ValueError(f"goal_tolerance must be positive, got {goal_tolerance!r}")
        if obstacle_check not in ("exact", "raster"):
            raise ValueError(f"obstacle_check must be 'exact' or 'raster', got {obstacle_check!r}")
        self.world_map = world_map
        self.goals = goals[:, :2].copy()
        self.goals.setflags(write=False)
        self.limits = limits
        self.dt = float(dt)
        self.goal_tolerance = float(goal_tolerance)
        self.obstacle_check = obstacle_check
        self._obstacles = list(world_map.obstacles)
        self._tree = shapely.STRtree(self._obstacles) if self._obstacles else None
        self._obstacle_bounds = shapely.bounds(np.array(self._obstacles, dtype=object)).reshape(-1, 4)
        self._raster = (_SafeRaster.build(world_map, float(raster_resolution))
                        if obstacle_check == "raster" and self._obstacles else None)
        self._index_cache: tuple[bytes, np.ndarray, np.ndarray] | None = None

    @property
    def n(self) -> int:
        """Number of robots (rows of ``goals``)."""
        return len(self.goals)

    # ------------------------------------------------------------------ construction
    def initial_state(self, ids: Sequence[int], starts: np.ndarray, radius: float | Sequence[float],
                      t: float = 0.0) -> WorldState:
        """Robots at rest at ``starts`` ((N, 3): x, y, theta); ValueError if start disks overlap or touch obstacles."""
        ids_arr = np.asarray(ids, dtype=np.int64)
        starts = np.asarray(starts, dtype=np.float64)
        n = len(ids_arr)
        if n != self.n:
            raise ValueError(f"{n} robot ids for {self.n} goals")
        if len(np.unique(ids_arr)) != n:
            raise ValueError("robot ids must be unique")
        if starts.shape != (n, 3):
            raise ValueError(f"starts must be an ({n}, 3) array, got shape {starts.shape}")
        rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,)).copy()
        if not np.all(np.isfinite(rad) & (rad > 0)):
            raise ValueError("every radius must be positive")
        zeros = np.zeros(n)
        state = WorldState(ids=ids_arr, x=starts[:, 0].copy(), y=starts[:, 1].copy(), theta=_wrap(starts[:, 2]),
                           v=zeros.copy(), omega=zeros.copy(), t=float(t), radius=rad,
                           arrived=np.zeros(n, bool), collided=np.zeros(n, bool), alive=np.ones(n, bool),
                           odometer=zeros.copy(), arrival_time=np.full(n, np.nan),
                           touching_obstacle=np.zeros(n, bool))
        pos = state.positions
        pairs, _ = self._robot_contacts(pos, pos, rad, np.zeros(n))
        if len(pairs):
            i, j = pairs[0]
            raise ValueError(f"start disks of robots {ids_arr[i]} and {ids_arr[j]} overlap")
        bad = np.flatnonzero(self._obstacle_contacts(pos, pos, rad, np.zeros(n)))
        if len(bad):
            raise ValueError(f"start disk of robot {ids_arr[bad[0]]} touches an obstacle or leaves the bounds")
        return state

    # ------------------------------------------------------------------ step
    def step(self, state: WorldState, commands: Mapping[int, tuple[float, float]]) -> tuple[WorldState, list[Event]]:
        """Advance all robots by dt under ``commands`` (robot id -> (v, omega)); the new state and its events."""
        n = state.n
        if n != self.n:
            raise ValueError(f"state has {n} robots, the world {self.n}")
        lim, dt = self.limits, self.dt
        cmd_v = np.zeros(n)
        cmd_w = np.zeros(n)
        if commands:
            keys = np.fromiter(commands.keys(), dtype=np.int64, count=len(commands))
            vals = np.array(list(commands.values()), dtype=np.float64)
            if vals.shape != (len(keys), 2):
                raise ValueError("every command must be a (v, omega) pair of numbers")
            rows = self._rows(state.ids, keys)
            given = ~np.isnan(vals).any(axis=1)  # a NaN component: treated as no command
            cmd_v[rows[given]] = vals[given, 0]
            cmd_w[rows[given]] = vals[given, 1]
        active = state.alive & ~state.arrived  # on its way: may arrive this step
        cmd_v = _clip(cmd_v, lim.v_min, lim.v_max)
        cmd_w = _clip(cmd_w, -lim.omega_max, lim.omega_max)
        dv, dw = lim.a_max * dt, lim.alpha_max * dt
        v = _clip(state.v + _clip(cmd_v - state.v, -dv, dv), lim.v_min, lim.v_max)
        w = _clip(state.omega + _clip(cmd_w - state.omega, -dw, dw), -lim.omega_max, lim.omega_max)
        v = np.where(state.alive, v, 0.0)
        w = np.where(state.alive, w, 0.0)

        half = 0.5 * w * dt
        chord = v * dt * np.sinc(half / np.pi)  # np.sinc(x) = sin(pi x) / (pi x)
        heading = state.theta + half
        x1 = state.x + chord * np.cos(heading)
        y1 = state.y + chord * np.sin(heading)
        theta1 = _wrap(state.theta + w * dt)
        odometer = state.odometer + np.abs(v) * dt
        t1 = round(state.t + dt, 12)  # no drift: k steps of 0.1 s give exactly the double nearest 0.1 k

        # ---- contact, swept along each chord
        p0 = state.positions
        p1 = np.column_stack([x1, y1])
        disp = np.abs(chord)
        pairs, gaps = self._robot_contacts(p0, p1, state.radius, disp)
        obst = self._obstacle_contacts(p0, p1, state.radius, disp)
        ids = state.ids
        events: list[Event] = []
        touching = frozenset((int(ids[i]), int(ids[j])) for i, j in pairs)
        for (i, j), gap in zip(pairs, gaps):
            key = (int(ids[i]), int(ids[j]))
            if key not in state.touching:
                events.append(Event(t1, "contact_robot", key[0], key[1], f"overlap {-gap:.4f} m"))
        for i in np.flatnonzero(obst & ~state.touching_obstacle):
            events.append(Event(t1, "contact_obstacle", int(ids[i])))
        collided = state.collided.copy()
        if len(pairs):
            collided[pairs[:, 0]] = True
            collided[pairs[:, 1]] = True
        collided |= obst

        # ---- arrival
        near = np.hypot(x1 - self.goals[:, 0], y1 - self.goals[:, 1]) <= self.goal_tolerance
        new_arrival = active & near
        arrived = state.arrived | new_arrival
        arrival_time = np.where(new_arrival, t1, state.arrival_time)
        for i in np.flatnonzero(new_arrival):
            events.append(Event(t1, "arrival", int(ids[i]), detail=f"odometer {odometer[i]:.3f} m"))
        v = np.where(new_arrival, 0.0, v)
        w = np.where(new_arrival, 0.0, w)

        new = WorldState(ids=state.ids, x=x1, y=y1, theta=theta1, v=v, omega=w, t=t1, radius=state.radius,
                         arrived=arrived, collided=collided, alive=state.alive, odometer=odometer,
                         arrival_time=arrival_time, touching_obstacle=obst, touching=touching)
        return new, events

    def kill(self, state: WorldState, robot_id: int) -> WorldState:
        """The state with robot ``robot_id`` dead: it stops at once and stays as an obstacle (see
        :meth:`died_event`)."""
        k = state.index_of(robot_id)
        alive = state.alive.copy()
        v = state.v.copy()
        w = state.omega.copy()
        alive[k] = False
        v[k] = 0.0
        w[k] = 0.0
        return replace(state, alive=alive, v=v, omega=w)

    @staticmethod
    def died_event(state: WorldState, robot_id: int, detail: str = "") -> Event:
        """The ``died`` event to record with :meth:`kill` (kill returns only the state)."""
        return Event(float(state.t), "died", int(robot_id), detail=detail)

    # ------------------------------------------------------------------ internals
    def _rows(self, ids: np.ndarray, keys: np.ndarray) -> np.ndarray:
        """Rows of robot ids ``keys`` in ``ids``; ValueError naming an unknown id."""
        key = ids.tobytes()
        if self._index_cache is None or self._index_cache[0] != key:
            order = np.argsort(ids, kind="stable")
            self._index_cache = (key, order, ids[order])
        _, order, sorted_ids = self._index_cache
        pos = np.minimum(np.searchsorted(sorted_ids, keys), len(sorted_ids) - 1)
        bad = sorted_ids[pos] != keys
        if bad.any():
            raise ValueError(f"command for unknown robot id {int(keys[np.flatnonzero(bad)[0]])}")
        return order[pos]

    @staticmethod
    def _robot_contacts(p0: np.ndarray, p1: np.ndarray, radius: np.ndarray,
                        disp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Index pairs (i < j, sorted) whose disks overlap at some time of the step, and their (negative) gaps."""
        n = len(p0)
        if n < 2:
            return np.zeros((0, 2), np.int64), np.zeros(0)
        reach = 2.0 * float(radius.max()) + 2.0 * float(disp.max()) + 1e-6
        cand = cKDTree(p0).query_pairs(reach, output_type="ndarray")
        if len(cand) == 0:
            return np.zeros((0, 2), np.int64), np.zeros(0)
        i, j = cand[:, 0], cand[:, 1]
        start_d = np.hypot(*(p0[j] - p0[i]).T)
        keep = start_d < radius[i] + radius[j] + disp[i] + disp[j] + 1e-6
        i, j = i[keep], j[keep]
        gap = swept_pair_min_distance(p0[i], p1[i], p0[j], p1[j]) - radius[i] - radius[j]
        hit = gap < -EPS_CONTACT
        pairs = np.column_stack([np.minimum(i, j), np.maximum(i, j)])[hit]
        gaps = gap[hit]
        order = np.lexsort((pairs[:, 1], pairs[:, 0]))
        return pairs[order], gaps[order]

    def _obstacle_contacts(self, p0: np.ndarray, p1: np.ndarray, radius: np.ndarray,
                           disp: np.ndarray) -> np.ndarray:
        """Per robot: does the disk swept from p0 to p1 touch an obstacle or leave the bounds?"""
        xmin, ymin, xmax, ymax = self.world_map.bounds
        lo = np.minimum(p0, p1)
        hi = np.maximum(p0, p1)
        r = radius - EPS_CONTACT
        hit = (lo[:, 0] - r < xmin) | (lo[:, 1] - r < ymin) | (hi[:, 0] + r > xmax) | (hi[:, 1] + r > ymax)
        if self._tree is None:
            return hit
        ob = self._obstacle_bounds
        if self._raster is None and len(ob) > CULL_MAX_OBSTACLES:
            check = np.ones(len(p0), bool)  # too many boxes to compare: the STRtree alone ("raster" is faster)
        elif self._raster is None:
            # Cull by bounding boxes: only a swept disk whose box meets an obstacle's box can touch it.
            check = np.zeros(len(p0), bool)
            for k in range(0, len(ob), 64):
                b = ob[k:k + 64]
                check |= ((lo[:, 0:1] - r[:, None] <= b[None, :, 2]) & (hi[:, 0:1] + r[:, None] >= b[None, :, 0])
                          & (lo[:, 1:2] - r[:, None] <= b[None, :, 3])
                          & (hi[:, 1:2] + r[:, None] >= b[None, :, 1])).any(axis=1)
        else:
            ca = self._raster.lower(p0[:, 0], p0[:, 1])
            cb = self._raster.lower(p1[:, 0], p1[:, 1])
            # Every point of the chord is within s of p0 and L - s of p1: clearance >= (ca + cb - L) / 2.
            check = 0.5 * (ca + cb - disp) <= radius + 1e-6
        idx = np.flatnonzero(check)
        if idx.size:
            moving = disp[idx] > 0.0
            geoms = np.empty(idx.size, dtype=object)
            mv, st = idx[moving], idx[~moving]
            if mv.size:
                geoms[moving] = shapely.linestrings(np.stack([p0[mv], p1[mv]], axis=1))
            if st.size:
                geoms[~moving] = shapely.points(p0[st])
            found = self._tree.query(geoms, predicate="dwithin", distance=r[idx])[0]
            hit[idx[np.unique(found)]] = True
        return hit


def world_from_scenario(scenario: Scenario, *, obstacle_check: ObstacleCheck = "exact",
                        v_min: float = 0.0) -> tuple[World, WorldState]:
    """The World of a scenario (its map, goals, robot limits, dt, tolerance) and the robots at rest at their starts."""
    agents = scenario.agents
    goals = np.array([a.goal[:2] for a in agents], dtype=np.float64).reshape(-1, 2)
    starts = np.array([a.start for a in agents], dtype=np.float64).reshape(-1, 3)
    world = World(scenario.world, goals, Limits.from_robot(scenario.robot, v_min=v_min), scenario.dt,
                  scenario.goal_tolerance, obstacle_check=obstacle_check)
    return world, world.initial_state([a.id for a in agents], starts, scenario.robot.radius)


# ============================================================================================ stalls
class StallDetector:
    """Deadlock detection from a caller-supplied "distance left" (e.g. the planner's cost-to-go) per robot.

    Let best_i(t) be the lowest value robot i has reported up to time t. At time t, a robot that has not arrived is
    **stalled** when ``best_i(t - window) - best_i(t) < min_progress``: its best value has not improved by
    ``min_progress`` within the last ``window`` seconds. Until ``window`` seconds of history exist no robot is
    stalled. NaN values are "no information" (they never improve the best); +inf (unreachable) never improves
    either, so a robot that stays unreachable stalls. A stalled robot that makes progress again is no longer
    stalled. Arrived robots (the ``arrived`` mask, or progress <= 0) are never stalled.
    """

    def __init__(self, window: float = 30.0, min_progress: float = 0.25) -> None:
        if not (window > 0 and min_progress > 0):
            raise ValueError("window and min_progress must be positive")
        self.window = float(window)
        self.min_progress = float(min_progress)
        self._history: deque[tuple[float, np.ndarray]] = deque()
        self._best: np.ndarray | None = None
        self.stalled: np.ndarray | None = None
        self._newly: np.ndarray | None = None

    def update(self, t: float, progress: np.ndarray, arrived: np.ndarray | None = None) -> np.ndarray:
        """Record the robots' remaining values at time ``t`` (non-decreasing); the stalled mask (bool [N])."""
        progress = np.asarray(progress, dtype=np.float64)
        if self._best is None:
            self._best = np.full(progress.shape, np.inf)
        elif progress.shape != self._best.shape:
            raise ValueError(f"progress has shape {progress.shape}, expected {self._best.shape}")
        if self._history and t < self._history[-1][0]:
            raise ValueError(f"time went backwards: {t} after {self._history[-1][0]}")
        self._best = np.fmin(self._best, progress)  # fmin ignores NaN
        self._history.append((float(t), self._best.copy()))
        horizon = t - self.window
        while len(self._history) >= 2 and self._history[1][0] <= horizon:
            self._history.popleft()
        done = progress <= 0.0
        if arrived is not None:
            done = done | np.asarray(arrived, bool)
        ref_t, ref_best = self._history[0]
        if ref_t <= horizon:
            with np.errstate(invalid="ignore"):  # inf - inf = nan: no improvement
                gained = ref_best - self._best
            stalled = ~(gained >= self.min_progress) & ~done
        else:
            stalled = np.zeros(progress.shape, bool)
        previous = self.stalled if self.stalled is not None else np.zeros(progress.shape, bool)
        self._newly = stalled & ~previous
        self.stalled = stalled
        return stalled.copy()

    def events(self, t: float, ids: Sequence[int]) -> list[Event]:
        """``stall`` events for the robots that became stalled at the last :meth:`update`."""
        if self._newly is None:
            return []
        return [Event(float(t), "stall", int(ids[i]), detail=f"no {self.min_progress} progress in {self.window} s")
                for i in np.flatnonzero(self._newly)]


__all__ = ["EVENT_KINDS", "Event", "Limits", "StallDetector", "World", "WorldState", "swept_pair_min_distance",
           "world_from_scenario"]
