"""The ORCA baseline (variant ``orca``): a lattice path followed with ORCA (RVO2) velocities; pure functions.

A robot of this variant follows its own lattice path like ``independent`` (no Buffered Voronoi Cell, no
congestion replanning, no corridors, no deadlock resolution) but picks its velocity with Optimal Reciprocal
Collision Avoidance (van den Berg et al. 2011; the RVO2 library through the optional ``pyrvo`` bindings):

1. the *preferred velocity* points at the path follower's lookahead target at ``v_max``, ramping down within
   ``ORCAParams.goal_slowdown`` of the goal (:func:`preferred_velocity`);
2. :func:`orca_velocity` puts this robot (agent 0) and every neighbour heard (its beacon's position, velocity
   and radius; its velocity doubles as its preferred velocity) in an RVO2 simulator that already holds the
   map's static obstacles, steps it once and reads back agent 0's new velocity;
3. :func:`unicycle_from_velocity` turns that holonomic velocity into a (v, ω) command within the drive's
   limits, with the same static-obstacle clearance guard as every other variant's controller.

Choices (each a field of :class:`ORCAParams`):

- *Time horizons.* 1 s against walls: the braking time v_max / a_max of the scenarios' robots (1 m/s, 1 m/s²),
  so a robot slows for a wall while it can still stop, and walls beside a 1 m passage do not fill the velocity
  space of a robot driving along it. 2 s against robots: two robots closing at 2 v_max both need that long to
  brake and turn; longer horizons (RVO2's examples use 5-10 s for holonomic crowds) make robots in the start
  rows, 2 m apart, slow down for neighbours that are not on a collision course.
- *Safety margin.* Every radius (this robot's and each neighbour's) gets ``margin`` (5 cm): ORCA's guarantee
  holds for a holonomic robot that takes its new velocity at once, a unicycle lags it.
- *Reciprocity.* RVO2 assumes every other agent takes half of the avoidance. Robots of this variant do; a
  robot that has arrived holds still, so passing it relies on this robot alone (ORCA's known weakness).
- *Obstacles.* The map's obstacle polygons (counter-clockwise, as RVO2 requires) and four walls just outside
  its bounds, processed once per (map, dt) into a cached simulator (:class:`ORCAObstacles`); a call only moves
  the agents into place, and RVO2's own obstacle kd-tree picks the walls within reach.
- *Beacon lag.* The core extrapolates each neighbour's position by its beacon's age at the beacon's velocity.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from voronav.agent.control import Clearance, UnicycleLimits, clamp, keep_clear, wrap_angle
from voronav.world.errors import MissingExtraError

Vertices = Sequence[tuple[float, float]]
_INSTALL_HINT = ("the orca variant needs the optional RVO2 bindings: pip install 'pyrvo>=0.4' "
                 "(voronav's [orca] extra)")


@dataclass(frozen=True)
class ORCAParams:
    """Tuning of the ORCA baseline (see the module docstring for the choices)."""

    time_horizon: float = 2.0  # s, against other robots
    time_horizon_obst: float = 1.0  # s, against static obstacles
    neighbor_dist: float = 6.0  # m; the core sets the robot's sensing radius
    max_neighbors: int = 10
    margin: float = 0.05  # m added to every radius
    goal_slowdown: float = 1.0  # m: within this of the goal the preferred speed ramps down linearly
    pref_speed: float = 1.0  # fraction of v_max the preferred velocity asks for
    k_omega: float = 2.5  # 1/s: ω = k_omega · heading error of the ORCA velocity
    stop_speed: float = 1e-3  # m/s: an ORCA velocity slower than this means stop (its heading is noise)
    wall_thickness: float = 1.0  # m, of the four walls that close the map's bounds


def _pyrvo():
    try:
        import pyrvo
    except ImportError:  # depends on the environment; tests hide the module to check the message
        raise MissingExtraError(_INSTALL_HINT) from None
    return pyrvo


def require_pyrvo() -> None:
    """MissingExtraError with the install hint unless the ORCA baseline can run here: checked before any run
    or process starts, so a missing extra is one line, not a traceback in every agent."""
    _pyrvo()


def _signed_area(vertices: Vertices) -> float:
    xs = np.asarray([float(v[0]) for v in vertices])
    ys = np.asarray([float(v[1]) for v in vertices])
    return 0.5 * float(np.sum(xs * np.roll(ys, -1) - np.roll(xs, -1) * ys))


def counter_clockwise(vertices: Vertices) -> list[tuple[float, float]]:
    """The polygon's vertices counter-clockwise (as RVO2 wants a solid obstacle), without a closing repeat."""
    pts = [(float(x), float(y)) for x, y in vertices]
    if len(pts) > 1 and pts[0] == pts[-1]:
        pts = pts[:-1]
    if len(pts) < 2:
        raise ValueError("an obstacle needs at least two vertices")
    return pts if _signed_area(pts) >= 0.0 else pts[::-1]


def map_obstacles(world, wall_thickness: float = 1.0) -> list[list[tuple[float, float]]]:
    """A WorldMap's obstacles for RVO2: each polygon's exterior (holes ignored: they are not reachable free
    space) and four walls of ``wall_thickness`` just outside its bounds, all counter-clockwise."""
    out = [counter_clockwise(list(poly.exterior.coords)) for poly in world.obstacles]
    x0, y0, x1, y1 = (float(b) for b in world.bounds)
    w = float(wall_thickness)
    for bx0, by0, bx1, by1 in ((x0 - w, y0 - w, x1 + w, y0), (x0 - w, y1, x1 + w, y1 + w),
                               (x0 - w, y0, x0, y1), (x1, y0, x1 + w, y1)):
        out.append([(bx0, by0), (bx1, by0), (bx1, by1), (bx0, by1)])
    return out


class ORCAObstacles:
    """An RVO2 simulator with a fixed set of static obstacles already processed (built once per map and dt),
    reused by :func:`orca_velocity` on every call.

    Its agents are a pool that only grows: pyrvo 0.4's ``clear_agents`` leaves the removed agents in RVO2's
    agent kd-tree (which only appends agents beyond its old size), so a cleared and refilled simulator sees
    stale, freed neighbours. A call instead moves the agents it needs into place and parks the rest far away
    (and far apart).
    """

    def __init__(self, obstacles: Sequence[Vertices], dt: float) -> None:
        if dt <= 0:
            raise ValueError(f"dt must be positive, got {dt}")
        rvo = _pyrvo()
        self.dt = float(dt)
        self.obstacles = [counter_clockwise(o) for o in obstacles]
        # the defaults are never used: every agent gets its own parameters
        self.sim = rvo.RVOSimulator(self.dt, 1.0, 1, 1.0, 1.0, 0.1, 1.0)
        for poly in self.obstacles:
            self.sim.add_obstacle(poly)
        self.sim.process_obstacles()
        self.size = 0  # agents in the pool

    def place(self, agents: Sequence[tuple], params: ORCAParams) -> None:
        """Pool agent k := ``agents[k]``, a tuple (position, velocity, radius, max speed, preferred velocity);
        the pool grows to fit, the agents beyond are parked."""
        sim, hp = self.sim, params
        while self.size < len(agents):
            sim.add_agent(_parking(self.size), hp.neighbor_dist, hp.max_neighbors, hp.time_horizon,
                          hp.time_horizon_obst, 0.1, 0.0, (0.0, 0.0))
            self.size += 1
        for k in range(self.size):
            if k < len(agents):
                pos, vel, radius, vmax, pref = agents[k]
            else:
                pos, vel, radius, vmax, pref = _parking(k), (0.0, 0.0), 0.1, 0.0, (0.0, 0.0)
            sim.set_agent_position(k, pos)
            sim.set_agent_velocity(k, vel)
            sim.set_agent_pref_velocity(k, pref)
            sim.set_agent_radius(k, radius)
            sim.set_agent_max_speed(k, vmax)
            sim.set_agent_neighbor_dist(k, hp.neighbor_dist)
            sim.set_agent_max_neighbors(k, hp.max_neighbors)
            sim.set_agent_time_horizon(k, hp.time_horizon)
            sim.set_agent_time_horizon_obst(k, hp.time_horizon_obst)


def _parking(k: int) -> tuple[float, float]:
    """Where unused pool agent k waits: far from any map and from one another."""
    return (-1.0e5 - 100.0 * k, -1.0e5)


def preferred_velocity(p: Sequence[float], target: Sequence[float], goal: Sequence[float], v_max: float,
                       params: ORCAParams = ORCAParams()) -> np.ndarray:
    """Towards ``target`` at ``pref_speed · v_max``, slowing linearly within ``goal_slowdown`` of the goal."""
    d = np.asarray(target, dtype=np.float64)[:2] - np.asarray(p, dtype=np.float64)[:2]
    n = float(np.hypot(d[0], d[1]))
    if n < 1e-9:
        return np.zeros(2)
    to_goal = math.hypot(float(goal[0]) - float(p[0]), float(goal[1]) - float(p[1]))
    speed = params.pref_speed * v_max * min(1.0, to_goal / max(params.goal_slowdown, 1e-9))
    return d / n * speed


def orca_velocity(p: Sequence[float], v: Sequence[float], radius: float, pref_velocity: Sequence[float],
                  neighbours_p: np.ndarray, neighbours_v: np.ndarray, neighbours_r: np.ndarray,
                  obstacles: Sequence[Vertices] | ORCAObstacles, v_max: float, dt: float,
                  params: ORCAParams = ORCAParams()) -> np.ndarray:
    """This robot's ORCA velocity (2,) against its neighbours and the static obstacles.

    ``obstacles`` is an :class:`ORCAObstacles` built for this ``dt`` (fast: reused every tick) or a list of
    vertex lists (any orientation; a simulator is built for this call only). Neighbours take their current
    velocity as their preferred one. The result is no faster than ``v_max``.
    """
    if not isinstance(obstacles, ORCAObstacles) or abs(obstacles.dt - dt) > 1e-12:
        polys = obstacles.obstacles if isinstance(obstacles, ORCAObstacles) else obstacles
        obstacles = ORCAObstacles(polys, dt)
    hp = params
    pref = np.asarray(pref_velocity, dtype=np.float64)
    sp = float(np.hypot(pref[0], pref[1]))
    if sp > v_max:
        pref = pref * (v_max / sp)
    agents = [((float(p[0]), float(p[1])), (float(v[0]), float(v[1])), float(radius) + hp.margin,
               float(v_max), (float(pref[0]), float(pref[1])))]
    nb_p = np.asarray(neighbours_p, dtype=np.float64).reshape(-1, 2)
    nb_v = np.asarray(neighbours_v, dtype=np.float64).reshape(-1, 2)
    nb_r = np.asarray(neighbours_r, dtype=np.float64).reshape(-1)
    for k in range(nb_p.shape[0]):
        vel = (float(nb_v[k, 0]), float(nb_v[k, 1]))
        agents.append(((float(nb_p[k, 0]), float(nb_p[k, 1])), vel, float(nb_r[k]) + hp.margin,
                       max(float(v_max), math.hypot(*vel)), vel))
    obstacles.place(agents, hp)
    sim = obstacles.sim
    sim.do_step()
    out = np.asarray(sim.get_agent_velocity(0).to_tuple(), dtype=np.float64)
    n = float(np.hypot(out[0], out[1]))
    return out * (v_max / n) if n > v_max else out


def unicycle_from_velocity(pose: Sequence[float], v_now: float, omega_now: float, vel: Sequence[float],
                           limits: UnicycleLimits, dt: float, params: ORCAParams = ORCAParams(),
                           clearance: Clearance | None = None) -> tuple[float, float]:
    """A (v, ω) command that follows the holonomic velocity ``vel``.

    The robot turns towards ``vel``'s heading (ω = k_omega · heading error) and drives at
    ``|vel| · max(0, cos(heading error))``: it slows while turning and stops to turn in place once the error
    exceeds 90°. Both are then clipped to the drive's range (0..v_max, ±omega_max) and to what the
    accelerations allow from the current (v_now, omega_now) this tick; a velocity slower than ``stop_speed``
    brakes to a stop without turning. With ``clearance`` (distance to the static obstacles) the speed is
    lowered, as in :func:`agent.control.track`, until the tick's arc and the braking run after it keep
    ``limits.radius``; a robot braking as hard as it can whose turn still runs it into a wall turns as
    ``track``'s does.
    """
    if dt <= 0:
        raise ValueError(f"dt must be positive, got {dt}")
    th = float(pose[2])
    speed = math.hypot(float(vel[0]), float(vel[1]))
    if speed < params.stop_speed:
        v_des, w_des = 0.0, 0.0
    else:
        err = wrap_angle(math.atan2(float(vel[1]), float(vel[0])) - th)
        w_des = params.k_omega * err
        v_des = speed * max(0.0, math.cos(err))
    dv, dw = limits.a_max * dt, limits.alpha_max * dt
    v = float(np.clip(np.clip(v_des, 0.0, limits.v_max), v_now - dv, v_now + dv))
    w = float(np.clip(np.clip(w_des, -limits.omega_max, limits.omega_max), omega_now - dw, omega_now + dw))
    v_floor = min(max(0.0, v_now - dv), v_now + dv)
    if clearance is not None:
        v, w = keep_clear(clearance, np.array([float(pose[0]), float(pose[1])]), th, v, w, v_now, omega_now, v_floor,
                          clamp(-limits.omega_max, omega_now - dw, omega_now + dw),
                          clamp(limits.omega_max, omega_now - dw, omega_now + dw), dt, limits)
    return float(v), float(w)
