"""The unicycle tracking controller, pure functions (DESIGN "The algorithm" item 4).

The point to drive to comes from the path tracker (``agent/tracker.py``: a look-ahead point on the chosen path,
never past the first sample that leaves the Buffered Voronoi Cell, the paper's Algorithm 1). ``track`` turns that
point into a (v, ω) command and then makes it safe, in this order: the drive's velocity and
acceleration limits; the BVC (the robot must be able to stop inside its cell); static obstacles (clearance).

Commands are held constant over a tick of length ``dt`` (the world integrates them exactly as an arc), so every
check below is made on that arc.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from voronav.agent.bvc import HalfPlanes, StepsFrom
from voronav.world.scenario import RobotSpec


def clamp(x: float, lo: float, hi: float) -> float:
    """``float(np.clip(x, lo, hi))`` for scalars, the same bits (signed zeros and NaN included) at a tenth of
    the cost: hi when lo > hi."""
    if x != x or lo != lo or hi != hi:
        return math.nan
    return float(min(max(x, lo), hi))


_OMEGA_EPS = 1e-9  # rad/s: below this the arc formulas divide by ~0; use the straight-line limit
_TANGENT_MAX_TURN = 1.0  # rad per tick: up to here the tangent triangle bounds the arc (see _arc_probe_points)
_RUN_SPACING = 0.03  # m: the largest gap between the points a braking run's clearance is checked at (see _worst)

# Distance to the static obstacles at points, elementwise on floats or arrays; a lower bound of the true distance
# and 1-Lipschitz (the controller relies on both: see _worst)
Clearance = Callable[[float, float], float]


@dataclass(frozen=True)
class UnicycleLimits:
    """The drive's limits and the robot's radius (what the controller needs from a RobotSpec)."""

    v_max: float  # m/s, forward only
    omega_max: float  # rad/s
    a_max: float  # m/s², linear acceleration and braking
    alpha_max: float  # rad/s², angular acceleration
    radius: float  # m, for the clearance check

    @classmethod
    def from_robot(cls, robot: RobotSpec) -> UnicycleLimits:
        """The limits of a scenario's robot."""
        return cls(robot.v_max, robot.omega_max, robot.a_max, robot.alpha_max, robot.radius)


@dataclass(frozen=True)
class ControllerParams:
    """Tuning of the path follower and tracking controller."""

    k_omega: float = 2.5  # 1/s: ω = k_omega · heading error
    turn_in_place_threshold: float = 0.8  # rad: a larger heading error stops forward motion and turns in place
    goal_slowdown: float = 0.3  # m: within this distance of the target the speed ramps linearly to zero
    stop_margin: float = 0.02  # m: the robot must be able to stop this far inside its cell
    deadband: float = 0.01  # m: a target this close counts as reached (its bearing is noise)


def wrap_angle(a: float) -> float:
    """An angle in [-π, π)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def arc_displacement(theta: float, v: float, omega: float, dt: float) -> np.ndarray:
    """(dx, dy) of a unicycle driving at constant (v, ω) for dt from heading theta."""
    if abs(omega) < _OMEGA_EPS:
        return np.array([v * dt * math.cos(theta), v * dt * math.sin(theta)])
    r = v / omega
    th1 = theta + omega * dt
    return np.array([r * (math.sin(th1) - math.sin(theta)), -r * (math.cos(th1) - math.cos(theta))])


# ============================================================================================ tracking
def track(pose: Sequence[float], v_now: float, omega_now: float, target: Sequence[float], cell: HalfPlanes | None,
          limits: UnicycleLimits, dt: float, params: ControllerParams = ControllerParams(),
          clearance: Clearance | None = None) -> tuple[float, float]:
    """A (v, ω) command towards ``target`` within the drive's limits, that can stop inside ``cell`` and keeps
    ``clearance(x, y) >= limits.radius`` along the tick and the braking run after it (``clearance``: see
    :data:`Clearance`)."""
    if dt <= 0:
        raise ValueError(f"dt must be positive, got {dt}")
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    p = np.array([x, y])
    dx, dy = float(target[0]) - x, float(target[1]) - y
    dist = math.hypot(dx, dy)

    # ---- nominal command
    if dist < params.deadband:
        v_des, w_des = 0.0, 0.0
    else:
        err = wrap_angle(math.atan2(dy, dx) - th)
        w_des = params.k_omega * err
        if abs(err) > params.turn_in_place_threshold:
            v_des = 0.0
        else:
            # Ramp near the target and respect the braking distance so the robot arrives instead of overshooting;
            # slowing with cos(err) while turning keeps the arc close to the path.
            v_des = min(limits.v_max, limits.v_max * dist / max(params.goal_slowdown, 1e-9),
                        math.sqrt(2.0 * limits.a_max * dist)) * max(0.0, math.cos(err))

    # ---- (1) limits: clip to the drive's range, then to what is reachable from the current velocity this tick.
    # If the current velocity is itself out of range the reachable interval wins: physics cannot be commanded away.
    dv, dw = limits.a_max * dt, limits.alpha_max * dt
    v = clamp(clamp(v_des, 0.0, limits.v_max), v_now - dv, v_now + dv)
    w = clamp(clamp(w_des, -limits.omega_max, limits.omega_max), omega_now - dw, omega_now + dw)
    v_floor = min(max(0.0, v_now - dv), v_now + dv)  # the hardest braking available this tick
    w_lo = clamp(-limits.omega_max, omega_now - dw, omega_now + dw)
    w_hi = clamp(limits.omega_max, omega_now - dw, omega_now + dw)

    # ---- (2) BVC: stop inside the cell
    safe = None
    if cell is not None and len(cell):
        safe = StepsFrom(relaxed_cell(cell, p, params.stop_margin), p)
        v_stop = _stopping_speed_bound(safe, th, limits, dt)

        def bound(omega: float) -> float:
            return min(v_stop, _arc_speed_bound(safe, th, omega, dt, max(v, v_floor)))

        b = bound(w)
        if b >= v_floor:
            v = min(v, b)
        else:
            # Even the hardest braking does not keep the stop (or this tick's arc) inside the cell: brake as hard as
            # the drive allows and, if some reachable turn rate keeps at least this tick's arc inside, take the one
            # closest to the wanted ω.
            v = v_floor
            if _arc_speed_bound(safe, th, w, dt, v_floor) < v_floor:
                options = [om for om in (clamp(0.0, w_lo, w_hi), w_lo, w_hi)
                           if _arc_speed_bound(safe, th, om, dt, v_floor) >= v_floor]
                if options:
                    w = min(options, key=lambda om: abs(om - w))

    # ---- (3) static obstacles: the tick's arc and the braking run after it keep clearance >= radius
    if clearance is not None:
        v, w = keep_clear(clearance, p, th, v, w, v_now, omega_now, v_floor, w_lo, w_hi, dt, limits, safe)
    return float(v), float(w)


def keep_clear(clearance: Clearance, p: np.ndarray, th: float, v: float, w: float, v_now: float, omega_now: float,
               v_floor: float, w_lo: float, w_hi: float, dt: float, limits: UnicycleLimits,
               safe: StepsFrom | None = None) -> tuple[float, float]:
    """(v, ω) made safe against the static obstacles, for every controller (``track``, ORCA's conversion): the
    largest speed up to ``v`` whose tick and braking run keep clearance >= the radius (or the clearance now, when
    it is less); and a robot braking as hard as it can (``v_floor``) whose turn still runs it into a wall turns
    as :func:`_braking_turn` chooses (its tick kept inside ``safe``, the cell, when given)."""
    if not (v > v_floor or v_floor > 0.0):
        return v, w
    here = float(clearance(float(p[0]), float(p[1])))
    need = min(limits.radius, here)
    if v > v_floor:
        v = _clearance_speed(clearance, p, th, w, dt, v, v_floor, limits, need, here)
    if v <= v_floor and v_floor > 0.0 and not _clear(clearance, p, th, w, dt, v_floor, limits, need, here):
        w = _braking_turn(clearance, p, th, w, omega_now, v_now, v_floor, w_lo, w_hi, dt, limits, need, here, safe)
    return v, w


def relaxed_cell(cell: HalfPlanes, p: np.ndarray, margin: float) -> HalfPlanes:
    """The cell shrunk by ``margin``, except that a plane the robot already violates becomes "get no closer".

    Without the relaxation a robot inside the margin band (or outside a cell inflated by lag) could not move at all,
    not even away from the plane; with it, moving away is allowed and every command still stays in the real cell
    whenever the robot starts in it.
    """
    shrunk = cell.shrunk(margin)
    offsets = np.maximum(shrunk.offsets, shrunk.normals @ p)
    return HalfPlanes.trusted(shrunk.normals, offsets, cell.origin)


def _stopping_speed_bound(cell: StepsFrom, th: float, limits: UnicycleLimits, dt: float) -> float:
    """Largest v whose straight run ``v·dt + v²/(2 a_max)`` along the heading stays in the cell."""
    u = np.array([math.cos(th), math.sin(th)])
    a = limits.a_max
    reach = limits.v_max * dt + limits.v_max ** 2 / (2 * a) + 1.0
    d = cell.max_step(u, reach)
    # Positive root of v²/(2a) + v·dt - d = 0.
    return a * (-dt + math.sqrt(dt * dt + 2.0 * d / a))


def _linear_speed_bound(cell: StepsFrom, disp_per_v: np.ndarray, v_cap: float) -> float:
    """Largest v <= v_cap with ``p + v·disp_per_v`` inside the (convex) cell, p its point."""
    length = float(np.hypot(disp_per_v[0], disp_per_v[1]))
    if length < 1e-15:
        return v_cap
    return cell.max_step(disp_per_v / length, v_cap * length) / length


def _arc_probe_points(th: float, omega: float, dt: float) -> list[np.ndarray]:
    """Displacements per unit speed whose hull contains the whole arc of this tick.

    For a turn of |Δ| < π the arc lies in the triangle (start, tangent intersection, end); the start is the robot's
    position, so the tangent point and the end suffice. Larger turns are covered by sampling the arc.
    """
    turn = omega * dt
    if abs(turn) <= _TANGENT_MAX_TURN:
        half = 0.5 * dt if abs(turn) < 1e-9 else dt * math.tan(0.5 * turn) / turn
        return [np.array([half * math.cos(th), half * math.sin(th)]), arc_displacement(th, 1.0, omega, dt)]
    return [arc_displacement(th, 1.0, omega, f * dt) for f in np.linspace(1.0 / 16, 1.0, 16)]


def _arc_speed_bound(cell: StepsFrom, th: float, omega: float, dt: float, v_cap: float) -> float:
    """Largest v <= v_cap whose arc at (v, ω) over dt stays in the cell (scaling v scales the arc about p, the
    cell's point)."""
    return min(_linear_speed_bound(cell, d, v_cap) for d in _arc_probe_points(th, omega, dt))


def _worst(clearance: Clearance, p: np.ndarray, th: float, omega: float, dt: float, speed: float,
           limits: UnicycleLimits, need: float, here: float) -> float:
    """A lower bound of the clearance along the tick at (speed, ω) and the braking run after it, exact to within
    the sampling's error where it is below ``need + L`` (``here``: the clearance at ``p``).

    Tick and run are one arc: the run keeps the tick's curvature κ = ω/speed for speed²/(2 a_max) more, so the
    path is an arc of length L = speed·dt + speed²/(2 a_max) from p. Clearance is 1-Lipschitz, so ``here - L``
    bounds it when that is at least ``need`` (one lookup: the usual case away from walls). Otherwise the arc is
    checked at points at most ``_RUN_SPACING`` apart, all in one call. Between two of them a wall's corner can
    come closer than both by at most spacing² / (8 · need), 0.4 mm for a 0.3 m radius, which the corner margin
    (``AgentConfig.corner_margin``) covers. Three points (the tick's end, the run's middle and end), as before,
    let a corner slip 10 mm between them; a robot braking past a door's corner grazed it that way.
    """
    length = speed * dt + speed * speed / (2.0 * limits.a_max)
    if length <= 0.0:
        return here
    if here - length >= need:
        return here - length
    n = max(1, math.ceil(length / _RUN_SPACING))
    s = np.arange(1, n + 1) * (length / n)
    kappa = omega / speed
    if abs(kappa) * length < 1e-9:
        xs, ys = p[0] + s * math.cos(th), p[1] + s * math.sin(th)
    else:
        a = th + kappa * s
        xs = p[0] + (np.sin(a) - math.sin(th)) / kappa
        ys = p[1] - (np.cos(a) - math.cos(th)) / kappa
    return float(np.min(clearance(xs, ys)))


def _clear(clearance: Clearance, p: np.ndarray, th: float, omega: float, dt: float, speed: float,
           limits: UnicycleLimits, need: float, here: float) -> bool:
    """The tick at (speed, ω) and the braking run after it (keeping the tick's curvature) keep clearance >=
    ``need`` (see :func:`_worst`)."""
    return _worst(clearance, p, th, omega, dt, speed, limits, need, here) >= need


def _clearance_speed(clearance: Clearance, p: np.ndarray, th: float, omega: float, dt: float, v: float,
                     v_floor: float, limits: UnicycleLimits, need: float, here: float) -> float:
    """The largest speed in [v_floor, v] (by bisection) whose tick and braking run keep clearance >= ``need``
    (the radius, or the clearance now when it is less).

    The braking run is checked as well as the tick: with the tick alone a robot driving at a wall at full speed
    stops 4 cm inside it. Keeping the curvature follows a path around a corner instead of braking for the wall
    beyond it. A robot already closer than its radius (the clearance raster's error, or a contact) may still move
    as long as it does not get closer, so it can always drive out.
    """

    def ok(speed: float) -> bool:
        return _clear(clearance, p, th, omega, dt, speed, limits, need, here)

    if ok(v):
        return v
    if not ok(v_floor):
        return v_floor
    lo, hi = v_floor, v
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if ok(mid):
            lo = mid
        else:
            hi = mid
    return lo


def _braking_turn(clearance: Clearance, p: np.ndarray, th: float, w: float, omega_now: float, v_now: float,
                  v_floor: float, w_lo: float, w_hi: float, dt: float, limits: UnicycleLimits, need: float,
                  here: float, safe: StepsFrom | None) -> float:
    """The turn rate for a robot that brakes as hard as it can and whose wanted turn ``w`` still runs it into a
    wall: of the reachable rates [w_lo, w_hi], one whose braking run keeps ``need`` (and whose tick stays in the
    cell ``safe``), the closest to ``w``; if none does, the one that keeps the most clearance.

    The last tick's curvature comes first: its run from here is the tail of the run checked last tick
    (v_floor·dt + v_floor²/(2a) <= v_now²/(2a)), so it is clear whenever that one was and the drive can hold
    the curvature (|κ|·a_max·dt <= α_max·dt). The other candidates (nine rates across the reachable range, and
    going straight) are there for when the cell moved across it or it cannot be held; with four candidates, as
    before, a robot squeezed between its cell and a door's corner found none and kept turning into the corner.
    """
    kept = clamp(omega_now * v_floor / v_now, w_lo, w_hi) if v_now > 1e-9 else w
    # each rate once (kept, straight and the range's ends often coincide), in this order: ties go to the first
    cands = list(dict.fromkeys([kept, *(w_lo + (w_hi - w_lo) * i / 8 for i in range(9)), clamp(0.0, w_lo, w_hi)]))
    in_cell = [om for om in cands if safe is None or _arc_speed_bound(safe, th, om, dt, v_floor) >= v_floor]
    scored = [(om, _worst(clearance, p, th, om, dt, v_floor, limits, need, here)) for om in (in_cell or cands)]
    clear = [om for om, c in scored if c >= need]
    if clear:
        return min(clear, key=lambda om: abs(om - w))
    return max(scored, key=lambda oc: (oc[1], -abs(oc[0] - w)))[0]
