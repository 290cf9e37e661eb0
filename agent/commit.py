"""Committed trajectories: the lag-tolerant variant ``commit`` (beyond the paper's stated limit on lag).

The paper's robots share their state; under a delay of a second the lag-aware buffer makes every neighbour a
disk a metre wider, whatever it is doing, and in 1 m passages robots stay where they are. Here every beacon also
carries the robot's **committed run**: where it will be over the next ``horizon`` seconds (sampled every
``sample`` s, in centimetres relative to the beacon's position), and the robot keeps a promise about it.

**The horizon C.** A run binds its sender for as long as beacons take to arrive: each robot takes C from the
delays of the beacons it hears (the oldest age on arrival over the last ``window`` s plus ``margin``, in whole
samples, from one sample up to ``horizon``), and announces exactly C's worth of points, so a receiver reads C off
the run. With no lag C is one tick: the run is where the tick's command, already chosen, takes the robot, and no
later command is bound (the variant drives as ``full`` does, with its neighbours where they are now instead of
disks grown by their age). A channel that delays others' beacons to a robot is assumed to delay its own as much.

**The promise.** Let a beacon sent at ``t_b`` announce the run ``T_b(τ)``, ``τ ∈ [t_b, t_b + C]``. For every τ
in that window the robot is within ``tube`` of the curve ``T_b`` between ``T_b(t_b)`` and ``T_b(τ)``: it goes
along the announced curve, never ahead of the announced schedule, and may fall behind it or
stop (a stop is always inside the tube: braking keeps its curvature, see below). A change of course is announced
before it is driven: the curve's geometry is frozen as far as any announcement of the last C seconds reached
(``frozen``), and only beyond that does a new forecast (the robot's own controller driven towards its target,
with no neighbours, :meth:`Commitment.announce`) add geometry. Each tick's command is the core's, if its tick and
the braking run after it keep the promise of every announcement still binding; else one that follows the
committed curve; else braking at the last verified curvature. So the promise is an invariant: each tick ends
where a braking run that keeps it can start (:meth:`Commitment.drive`).

**What a receiver knows.** Holding j's newest beacon, of age ``a <= C``, robot i knows that j is in
``S_j = T_b([t_b, t_b + a]) ⊕ (tube + q)`` now (q the quantisation). The cell takes one half-plane per sample of
that stretch of curve (and its end, the prediction *now*), each with the buffer ``tube + q + h/2`` (h the longest
gap between samples), instead of one at the stale position with ``(|v| + a_max·age)·age``. A robot standing still
announces a point; one driving along a passage a thin stretch of it.

**Why it is safe.** Take any true position p_j ∈ S_j: some sample q_k is within ``b = tube + q + h/2`` of it, and
i's plane for q_k with buffer b keeps i's cell inside the lag-free cell of the pair (p_i, p_j), by the argument of
``agent/bvc.py`` (step per tick at most (R_i + R_j)/4). j does the same for i. Both cells then lie in the lag-free
cells of the true pair, and the BVC sum gives ``||p_i - p_j|| >= R_i + R_j`` for every point either may reach this
tick. Assumptions: the delay is at most C (else the beacon has expired, below) and the robots' clocks agree (sim
time). Loss only ages the newest beacon held.

**Beyond the horizon.** A beacon older than C no longer binds its sender after ``t_b + C``: the cell then takes
the announced curve up to ``t_b + C`` with ``tube + q + h/2 + v_max·(a - C)`` (the lag-aware bound from the end of
the commitment). A neighbour that announces nothing (another variant, a stopped robot the world speaks for) gets
the lag-aware buffer at its stale position.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from voronav.agent.bvc import HalfPlanes, furthest_inside_along_path
from voronav.agent.control import ControllerParams, UnicycleLimits, arc_displacement, track, wrap_angle

_EPS = 1e-6


@dataclass(frozen=True)
class CommitParams:
    """The promise a robot of variant ``commit`` keeps about its announced run."""

    horizon: float = 2.0  # s: the longest an announcement binds (a run announces its own C, up to this)
    margin: float = 0.0  # s: C is the oldest beacon age heard over ``window`` plus this, in whole samples
    window: float = 5.0  # s of beacon ages the horizon is chosen from
    tube: float = 0.05  # m: how far off its announced curve the robot may be
    sample: float = 0.1  # s between the announced points
    quantum: float = 0.01  # m: announced points are whole multiples of this relative to the beacon's position
    lookahead: float = 0.6  # m: the point followed on the committed curve is at most this far ahead
    follow_min: float = 0.25  # m: and at least this far (else a braking distance and 0.1 m)
    history: float = 0.5  # m of committed curve kept behind the robot (a tube check near its start needs it)
    brake_checks: int = 6  # points of the braking run checked against the promise


def encode_run(x0: float, y0: float, pts: np.ndarray, sample: float, quantum: float) -> list[int]:
    """A run as the beacon carries it: ``[sample ms, quantum mm, dx_1, dy_1, ...]`` in quanta from (x0, y0)."""
    q = np.rint((np.asarray(pts, float).reshape(-1, 2) - (x0, y0)) / quantum).astype(np.int64)
    return [int(round(sample * 1000)), int(round(quantum * 1000))] + [int(v) for v in q.reshape(-1)]


def decode_run(x0: float, y0: float, run) -> tuple[float, float, np.ndarray] | None:
    """(sample s, quantum m, (k, 2) points with the beacon's position first) of a beacon's run; None when it
    announces none or it is not well formed (odd length, a sample or quantum that is not positive)."""
    if len(run) < 4 or len(run) % 2 or run[0] <= 0 or run[1] <= 0:
        return None
    sample, quantum = run[0] / 1000.0, run[1] / 1000.0
    d = np.asarray(run[2:], float).reshape(-1, 2) * quantum
    return sample, quantum, np.vstack([[x0, y0], d + (x0, y0)])


def run_horizon(run, params: CommitParams) -> float:
    """C of a well-formed run: how long it binds its sender, the stretch it announces (at most ``horizon``)."""
    n = (len(run) - 2) // 2
    return min(n * run[0] / 1000.0, params.horizon)


def swept(x0: float, y0: float, run, age: float, params: CommitParams, v_max: float
          ) -> tuple[np.ndarray, float] | None:
    """Where a neighbour can be now by its beacon's run, as sample points and one buffer for each (see the module
    docstring): the curve from its position to the announced point ``age`` s on (to the horizon's end when the
    beacon is older), the buffer ``tube + quantum + h/2`` plus ``v_max·(age - horizon)`` past the horizon. None
    when the beacon carries no run."""
    dec = decode_run(x0, y0, run)
    if dec is None:
        return None
    sample, quantum, pts = dec
    horizon = run_horizon(run, params)
    until = min(max(age, 0.0), horizon)
    k = int(math.floor(until / sample + _EPS))
    used = pts[:k + 1]
    frac = until / sample - k
    if frac > _EPS and k + 1 < pts.shape[0]:
        used = np.vstack([used, pts[k] + frac * (pts[k + 1] - pts[k])])
    gaps = np.hypot(*np.diff(used, axis=0).T) if used.shape[0] > 1 else np.zeros(1)
    buffer = params.tube + quantum + 0.5 * float(np.max(gaps))
    if age > horizon:
        buffer += v_max * (age - horizon)
    return used, buffer


def predicted(x0: float, y0: float, run, age: float, params: CommitParams, v_max: float
              ) -> tuple[np.ndarray, float] | None:
    """Where a neighbour's run says it is ``age`` s after its beacon, and how far off that can be: the tube and the
    quantum, plus ``v_max·(age - horizon)`` past the horizon (for forecasts: where it will be if it keeps to it).
    None when the beacon carries no run."""
    dec = decode_run(x0, y0, run)
    if dec is None:
        return None
    sample, quantum, pts = dec
    horizon = run_horizon(run, params)
    until = min(max(age, 0.0), horizon)
    k = min(int(math.floor(until / sample + _EPS)), pts.shape[0] - 1)
    frac = until / sample - k
    q = pts[k] + frac * (pts[k + 1] - pts[k]) if frac > _EPS and k + 1 < pts.shape[0] else pts[k]
    return q, params.tube + quantum + (v_max * (age - horizon) if age > horizon else 0.0)


@dataclass
class _Announcement:
    t: float
    h: float  # s: how long it binds
    times: np.ndarray  # (m,) sim times
    arc: np.ndarray  # (m,) arc length along the committed curve at those times (the schedule)
    pts: np.ndarray | None = None  # (k, 2) the run as announced: the robot's position, then a point every sample


class Commitment:
    """One robot's committed curve, its announcements still binding and the command that keeps them."""

    def __init__(self, params: CommitParams, limits: UnicycleLimits, dt: float, control: ControllerParams,
                 clearance: Callable[[float, float], float] | None) -> None:
        self.params = params
        self.limits = limits
        self.dt = dt
        self.control = control
        self.clearance = clearance
        # the committed curve: samples about a tick apart, their arc length (absolute: it only grows) and heading
        self.x = np.zeros(0)
        self.y = np.zeros(0)
        self.s = np.zeros(0)
        self.heading = np.zeros(0)
        self._binding: list[_Announcement] = []
        self.h = params.horizon  # s: C of the next announcement (``observe`` sets it)
        self._ages: list[tuple[float, float]] = []  # (t, the oldest beacon age heard then) over the window
        self._kappa = 0.0  # the curvature of the last command (its braking run keeps it)
        self.refused = 0  # ticks whose core command broke the promise
        self.braked = 0  # ticks that fell back on braking

    # ------------------------------------------------------------------ the promise
    def observe(self, t: float, ages) -> float:
        """Choose C from the beacon ages heard: the oldest over the last ``window`` s plus ``margin``, rounded up
        to whole samples, from one sample to ``horizon``. A channel that delays others' beacons to this robot is
        taken to delay its own as much (one channel model for all)."""
        p = self.params
        oldest = float(np.max(ages)) if len(ages) else 0.0
        self._ages = [(ta, a) for ta, a in self._ages if ta > t - p.window] + [(t, oldest)]
        need = max(a for _, a in self._ages) + p.margin
        self.h = min(p.horizon, max(p.sample, math.ceil(need / p.sample - _EPS) * p.sample))
        return self.h

    def _expire(self, t: float) -> None:
        self._binding = [a for a in self._binding if a.t + a.h >= t - _EPS]

    def cap(self, tau: float) -> float:
        """The furthest arc length the robot may have reached at ``tau`` (+inf with nothing binding then)."""
        out = math.inf
        for a in self._binding:
            if tau <= a.t + a.h + _EPS:
                out = min(out, float(np.interp(tau, a.times, a.arc)))
        return out

    def frozen(self) -> float:
        """Arc length up to which the curve's geometry is promised (-inf with nothing binding)."""
        return max((float(a.arc[-1]) for a in self._binding), default=-math.inf)

    def _project(self, q: np.ndarray) -> tuple[float, float]:
        """(distance to the committed curve, arc length of the nearest point) of a point."""
        if self.x.size == 0:
            return math.inf, 0.0
        if self.x.size == 1:
            return float(math.hypot(q[0] - self.x[0], q[1] - self.y[0])), float(self.s[0])
        ax, ay, bx, by = self.x[:-1], self.y[:-1], self.x[1:], self.y[1:]
        ex, ey = bx - ax, by - ay
        L2 = np.maximum(ex * ex + ey * ey, 1e-18)
        u = np.clip(((q[0] - ax) * ex + (q[1] - ay) * ey) / L2, 0.0, 1.0)
        cx, cy = ax + u * ex, ay + u * ey
        d = np.hypot(cx - q[0], cy - q[1])
        # of the (near) nearest segments the first: a curve that doubles back is followed in its order
        k = int(np.flatnonzero(d <= d.min() + 1e-9)[0])
        return float(d[k]), float(self.s[k] + u[k] * (self.s[k + 1] - self.s[k]))

    def _distance(self, q: np.ndarray, upto: float) -> float:
        """Distance from a point to the committed curve up to arc length ``upto`` (+inf for an empty one)."""
        if self.x.size == 0:
            return math.inf
        if self.x.size == 1 or upto <= self.s[0]:
            return float(math.hypot(q[0] - self.x[0], q[1] - self.y[0]))
        ax, ay, bx, by = self.x[:-1], self.y[:-1], self.x[1:], self.y[1:]
        ds = self.s[1:] - self.s[:-1]
        live = self.s[:-1] <= upto + 1e-12
        u_max = np.where(ds > 1e-12, np.clip((upto - self.s[:-1]) / np.maximum(ds, 1e-12), 0.0, 1.0), 1.0)
        ex, ey = bx - ax, by - ay
        L2 = np.maximum(ex * ex + ey * ey, 1e-18)
        u = np.clip(((q[0] - ax) * ex + (q[1] - ay) * ey) / L2, 0.0, u_max)
        d = np.hypot(ax + u * ex - q[0], ay + u * ey - q[1])
        return float(np.min(np.where(live, d, np.inf)))

    def keeps(self, t: float, points: np.ndarray, times: np.ndarray) -> bool:
        """True when every point is where every binding run, as announced, says the robot can be at its time:
        within the tube of the run's polyline from its start to the announced point then (always true with
        nothing binding). This is what a receiver concludes (``swept``), so it holds whatever the committed curve
        the runs were made from."""
        tube = self.params.tube + _EPS
        for a in self._binding:
            if a.pts is None:
                continue
            for q, tau in zip(points, times):
                age = float(tau) - a.t
                if age > a.h + _EPS:
                    continue
                if _polyline_distance(q, a.pts, age / self.params.sample) > tube:
                    return False
        return True

    def _run(self, pose: np.ndarray, v: float, w: float, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The tick's end and the braking run after it (keeping the tick's curvature), as points and times."""
        lim, dt = self.limits, self.dt
        th = float(pose[2])
        end = pose[:2] + arc_displacement(th, v, w, dt)
        pts, times = [end], [t + dt]
        if v > 1e-9:
            kappa, th1 = w / v, th + w * dt
            t_stop = v / lim.a_max
            for f in np.linspace(1.0 / self.params.brake_checks, 1.0, self.params.brake_checks):
                tt = f * t_stop
                dist = v * tt - 0.5 * lim.a_max * tt * tt
                pts.append(end + arc_displacement(th1, 1.0, kappa, dist))
                times.append(t + dt + tt)
        return np.asarray(pts), np.asarray(times)

    # ------------------------------------------------------------------ the tick
    def drive(self, t: float, pose: np.ndarray, v_now: float, w_now: float, wanted: tuple[float, float],
              cell: HalfPlanes | None) -> tuple[float, float]:
        """This tick's command, the first that keeps the promise of every binding announcement: following the
        committed curve (pure pursuit of a point a braking distance ahead on it, no further than it stays in the
        cell), at that speed or slower on the same arc; ``wanted`` (the core's); turning on the spot towards the
        curve; else braking at the last verified curvature, which always keeps it (the invariant)."""
        self._expire(t + self.dt)
        lim, dt = self.limits, self.dt
        if not self._binding or self.x.size == 0:
            self._kappa = wanted[1] / wanted[0] if wanted[0] > 1e-9 else self._kappa
            return wanted
        cands: list[tuple[float, float]] = [wanted]
        _, s_here = self._project(pose[:2])
        k = int(np.clip(np.searchsorted(self.s, s_here, side="right") - 1, 0, self.x.size - 1))
        ahead = min(max(self.params.follow_min, 1.2 * v_now * v_now / (2 * lim.a_max) + 0.1), self.params.lookahead)
        last = int(np.searchsorted(self.s, s_here + ahead, side="right") - 1)
        if cell is not None and len(cell):
            last = min(last, furthest_inside_along_path(cell, self.x, self.y, k))
        last = max(k, min(last, self.x.size - 1))
        target = (float(self.x[last]), float(self.y[last]))
        fv, fw = track(pose, v_now, w_now, target, cell, lim, dt, self.control, self.clearance)
        v_floor = max(0.0, v_now - lim.a_max * dt)
        for f in (1.0, 0.5, 0.25):
            v = max(v_floor, fv * f)
            cands.append((v, fw * v / fv if fv > 1e-9 else fw))
        cands.append((v_floor, fw if v_floor < 1e-9 else self._kappa * v_floor))
        for v, w in cands:
            if self.keeps(t, *self._run(pose, v, w, t)):
                if (v, w) != wanted:
                    self.refused += 1
                self._kappa = w / v if v > 1e-9 else self._kappa
                return float(v), float(w)
        self.refused += 1
        self.braked += 1
        v = v_floor
        if v > 1e-9:
            w = float(np.clip(self._kappa * v, -lim.omega_max, lim.omega_max))
        else:  # stopped: turning on the spot moves it nowhere
            w = float(np.clip(0.0, w_now - lim.alpha_max * dt, w_now + lim.alpha_max * dt))
        return v, w

    def announce(self, t: float, pose: np.ndarray, v: float, w: float,
                 free_target: Callable[[np.ndarray], np.ndarray],
                 cell_at: Callable[[float, np.ndarray], HalfPlanes | None] | None = None) -> np.ndarray:
        """After this tick's command (v, w) from ``pose`` at t: the run announced now, points every ``sample``
        s after the robot's position over the horizon; it becomes binding. Along the frozen curve the schedule
        speeds up as the drive allows but never past a binding one, and waits at its end while any binds; beyond
        it the robot's own controller drives towards ``free_target(pose)`` (the forecast), which extends the
        curve. ``cell_at(τ, xy)`` is the cell at a forecast position among the neighbours where their runs put
        them at τ: the schedule goes no further along the curve than it stays in it, and the forecast drives
        inside it. A robot held back thus announces that it stands, and its frozen curve runs out within the
        horizon, so it can change course; one that follows another announces that it follows."""
        p, lim, dt = self.params, self.limits, self.dt
        self._expire(t)
        n = max(1, int(round(self.h / dt)))
        th0 = float(pose[2])
        p1 = pose[:2] + arc_displacement(th0, v, w, dt)
        th1 = th0 + w * dt
        frozen = self.frozen()
        sim: np.ndarray | None = None  # (x, y, heading) once past the frozen curve
        vw = (v, w)
        if self._binding and self.x.size:
            # never ahead of a binding schedule, even where the robot's projection on the curve is (it may be,
            # by up to the tube: a robot inside a bend projects ahead of the distance it drove)
            _, s0 = self._project(pose[:2])
            s0 = min(s0, self.cap(t))
            keep = (self.s >= s0 - p.history) & (self.s <= frozen + 1e-9)
            cx, cy, cs, ch = list(self.x[keep]), list(self.y[keep]), list(self.s[keep]), list(self.heading[keep])
            if not cs or cs[0] > s0:
                cx, cy = [self._point_at(s0)[0]] + cx, [self._point_at(s0)[1]] + cy
                cs, ch = [s0] + cs, [self._heading_at(s0)] + ch
            if cs[-1] < frozen - 1e-9 and self.s[-1] > cs[-1]:  # the promised curve ends between two samples
                fx, fy = self._point_at(frozen)
                cx, cy, cs, ch = cx + [fx], cy + [fy], cs + [frozen], ch + [self._heading_at(frozen)]
            d1, s1 = self._project(p1)
            s1 = max(s0, min(s1, self.cap(t + dt)))
            end_s = cs[-1]
            if s1 >= end_s - 1e-6:  # at the frozen curve's end: the forecast goes on from the robot itself
                sim = np.array([p1[0], p1[1], th1])
                step = float(math.hypot(p1[0] - cx[-1], p1[1] - cy[-1]))
                cx.append(float(p1[0])), cy.append(float(p1[1])), cs.append(cs[-1] + step), ch.append(th1)
                s1 = cs[-1]
            s1 = min(s1, end_s) if sim is None else s1
        else:
            s0 = float(self.s[-1]) + 1.0 if self.s.size else 0.0
            step = float(math.hypot(p1[0] - pose[0], p1[1] - pose[1]))
            cx, cy, cs, ch = [float(pose[0]), float(p1[0])], [float(pose[1]), float(p1[1])], [s0, s0 + step], \
                [th0, th1]
            s1, end_s = s0 + step, s0
            sim = np.array([p1[0], p1[1], th1])
        times, arc = [t, t + dt], [s0, s1]
        speed = v
        fs, fh = np.asarray(cs), np.asarray(ch)
        for j in range(2, n + 1):
            tau = t + j * dt
            cap = self.cap(tau)
            if sim is None:  # along the frozen curve
                # as fast as the drive allows (an upper bound on its progress is all a receiver needs; the
                # binding schedules, the forecasts that made the curve, keep it to their pace)
                speed = min(speed + lim.a_max * dt, lim.v_max)
                want = arc[-1] + speed * dt
                if cell_at is not None:
                    here = self._point_at_arrays(fs, cx, cy, arc[-1])
                    cell = cell_at(tau, here)
                    if cell is not None and len(cell):
                        want = min(want, self._inside_upto(cell, cx, cy, cs, arc[-1]))
                if want < end_s or math.isfinite(cap):
                    s_next = max(arc[-1], min(want, cap, end_s))
                    speed = max(0.0, (s_next - arc[-1]) / dt)
                    times.append(tau)
                    arc.append(s_next)
                    continue
                # past the frozen curve's end while nothing binds it to stay: the forecast from there, this
                # tick already (a step from the end: ahead of where it can be, which a receiver may assume)
                sim = np.array([cx[-1], cy[-1], ch[-1]])
                kap = self._end_curvature(fs, fh)
                vw = (speed, float(np.clip(kap * speed, -lim.omega_max, lim.omega_max)))
            # the forecast, beyond it
            if math.isfinite(cap) and cs[-1] >= cap - 1e-9:  # bound to stay: it may turn on the spot
                cell = cell_at(tau, sim[:2]) if cell_at is not None else None
                tv, tw = track(sim, 0.0, vw[1], free_target(sim), cell, lim, dt, self.control, self.clearance)
                vw = (0.0, tw if tv <= 1e-9 else 0.0)
                sim = np.array([sim[0], sim[1], sim[2] + vw[1] * dt])
            else:
                cell = cell_at(tau, sim[:2]) if cell_at is not None else None
                vw = track(sim, vw[0], vw[1], free_target(sim), cell, lim, dt, self.control, self.clearance)
                d = arc_displacement(float(sim[2]), vw[0], vw[1], dt)
                sim = np.array([sim[0] + d[0], sim[1] + d[1], sim[2] + vw[1] * dt])
                step = float(math.hypot(d[0], d[1]))
                if step > 1e-9:
                    cx.append(float(sim[0])), cy.append(float(sim[1])), cs.append(cs[-1] + step)
                    ch.append(float(sim[2]))
            s_next = cs[-1]
            times.append(tau)
            arc.append(s_next)
        self.x, self.y, self.s, self.heading = np.asarray(cx), np.asarray(cy), np.asarray(cs), np.asarray(ch)
        every = max(1, int(round(p.sample / dt)))
        pick = np.asarray(arc)[every::every]
        out = np.stack([np.interp(pick, self.s, self.x), np.interp(pick, self.s, self.y)], axis=1)
        self._binding.append(_Announcement(t, self.h, np.asarray(times), np.asarray(arc),
                                           np.vstack([pose[:2], out])))
        return out

    @staticmethod
    def _point_at_arrays(fs: np.ndarray, cx, cy, s: float) -> np.ndarray:
        return np.array([np.interp(s, fs, cx[:fs.size]), np.interp(s, fs, cy[:fs.size])])

    @staticmethod
    def _inside_upto(cell: HalfPlanes, cx, cy, cs, s_from: float) -> float:
        """The furthest arc length from ``s_from`` that the curve's samples stay inside the cell."""
        xs, ys, ss = np.asarray(cx), np.asarray(cy), np.asarray(cs)
        k = int(np.clip(np.searchsorted(ss, s_from, side="right") - 1, 0, ss.size - 1))
        last = furthest_inside_along_path(cell, xs, ys, k)
        return float(ss[last]) if last > k or cell.contains(np.array([xs[k], ys[k]])) else s_from

    def _point_at(self, s: float) -> tuple[float, float]:
        return float(np.interp(s, self.s, self.x)), float(np.interp(s, self.s, self.y))

    def _heading_at(self, s: float) -> float:
        k = int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, self.s.size - 1))
        return float(self.heading[k])

    @staticmethod
    def _end_curvature(fs: np.ndarray, fh: np.ndarray, over: float = 0.1) -> float:
        """The curvature of the curve's last ``over`` m (heading change over arc length; 0 when shorter)."""
        if fs.size < 2 or fs[-1] - fs[0] < 1e-6:
            return 0.0
        j = int(np.clip(np.searchsorted(fs, fs[-1] - over, side="right") - 1, 0, fs.size - 2))
        return wrap_angle(float(fh[-1] - fh[j])) / max(float(fs[-1] - fs[j]), over)


def _polyline_distance(q: np.ndarray, pts: np.ndarray, upto: float) -> float:
    """Distance from a point to the polyline through ``pts`` from its first point up to fractional index
    ``upto`` (a run's samples: index k is k samples after the beacon)."""
    upto = min(max(upto, 0.0), pts.shape[0] - 1.0)
    k = int(math.floor(upto + _EPS))
    used = pts[:k + 1]
    frac = upto - k
    if frac > _EPS and k + 1 < pts.shape[0]:
        used = np.vstack([used, pts[k] + frac * (pts[k + 1] - pts[k])])
    if used.shape[0] == 1:
        return float(math.hypot(q[0] - used[0, 0], q[1] - used[0, 1]))
    a, b = used[:-1], used[1:]
    e = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", e, e), 1e-18)
    u = np.clip(np.einsum("ij,ij->i", q[None, :] - a, e) / L2, 0.0, 1.0)
    d = a + u[:, None] * e - q[None, :]
    return float(np.sqrt(np.min(np.einsum("ij,ij->i", d, d))))
