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
in that window the robot is within ``tube`` of the polyline ``T_b`` between ``T_b(t_b)`` and ``T_b(τ)``: it goes
along the announced run, never ahead of its schedule, and may fall behind it or stop. The robot checks exactly
that, against every run it sent in the last C (:meth:`Commitment.keeps`), so what it keeps is what a receiver
concludes. A change of course is announced before it is driven: a new run goes along the newest binding run for
as long as that binds (its geometry is promised), and only after that does a forecast (the robot's own controller
towards its target, inside the cells of the neighbours where their runs put them, :meth:`Commitment.announce`)
add geometry. Each tick's command is the core's, if its tick and the braking run after it keep every run still
binding; else one that follows the newest run; else braking at the last curvature (:meth:`Commitment.drive`).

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
from voronav.agent.control import ControllerParams, UnicycleLimits, arc_displacement, track

_EPS = 1e-6

try:  # the tube check's loop, compiled when the package is installed (setup.py); numpy gives the same bits
    from voronav.agent import _repair as _compiled
except ImportError:
    _compiled = None
EXACT = 0.005  # m: a tick's arc (0.1 m at up to 2 rad/m) is this close to its chord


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


def swept(x0: float, y0: float, run, age: float, params: CommitParams, v_max: float, dt: float | None = None
          ) -> tuple[np.ndarray, float] | None:
    """Where a neighbour can be now by its beacon's run, as sample points and one buffer for each (see the module
    docstring): the curve from its position to the announced point ``age`` s on (to the horizon's end when the
    beacon is older), the buffer ``tube + quantum + h/2`` plus ``v_max·(age - horizon)`` past the horizon. None
    when the beacon carries no run. With the tick ``dt`` given and a sample a tick: a beacon at most a tick old
    is the run's first point, where the tick's command (chosen when the beacon was sent) took the robot, within
    the quantum and the arc's sagitta (``EXACT``)."""
    dec = decode_run(x0, y0, run)
    if dec is None:
        return None
    sample, quantum, pts = dec
    horizon = run_horizon(run, params)
    until = min(max(age, 0.0), horizon)
    if dt is not None and sample <= dt + _EPS and until <= sample + _EPS and pts.shape[0] > 1:
        return (pts[0] + min(until / sample, 1.0) * (pts[1] - pts[0]))[None, :], quantum + EXACT
    used = _prefix(pts, until / sample)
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
    pts: np.ndarray  # (k, 2) the run as announced: the robot's position, then a point every sample


class Commitment:
    """One robot's announcements still binding, the command that keeps them and the run it announces next.

    The runs as announced are the whole state: the promise is checked against them (:meth:`keeps`, what a
    receiver concludes), the robot follows the newest of them when the core's command would break one, and a new
    run goes along the newest while that still binds (its geometry is promised) and is a forecast after."""

    def __init__(self, params: CommitParams, limits: UnicycleLimits, dt: float, control: ControllerParams,
                 clearance: Callable[[float, float], float] | None) -> None:
        self.params = params
        self.limits = limits
        self.dt = dt
        self.control = control
        self.clearance = clearance
        self._binding: list[_Announcement] = []
        self.h = params.horizon  # s: C of the next announcement (``observe`` sets it)
        self._ages: list[tuple[float, float]] = []  # (t, the oldest beacon age heard then) over the window
        self._kappa = 0.0  # the curvature of the last command (its braking run keeps it)
        self.refused = 0  # ticks whose core command broke the promise
        self.braked = 0  # ticks that fell back on braking

    # ------------------------------------------------------------------ the horizon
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

    # ------------------------------------------------------------------ the promise
    def forget(self) -> None:
        """Drop every announcement (the ablation ``commit-nokeep``: what it announced binds nothing)."""
        self._binding = []

    def _expire(self, t: float) -> None:
        self._binding = [a for a in self._binding if a.t + a.h >= t - _EPS]

    def _keepable(self, q, tau: float) -> bool:
        """Whether the robot may be at q at time tau: within the tube of every run still binding then, on its
        polyline from its start to the announced point at tau."""
        tube = self.params.tube + _EPS
        for a in self._binding:
            age = float(tau) - a.t
            if age <= a.h + _EPS and _polyline_distance(q, a.pts, age / self.params.sample) > tube:
                return False
        return True

    def keeps(self, t: float, points: np.ndarray, times: np.ndarray) -> bool:
        """True when every point is where every binding run, as announced, says the robot can be at its time
        (always true with nothing binding). This is what a receiver concludes (``swept``)."""
        return all(self._keepable(q, tau) for q, tau in zip(points, times))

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

    def reaches(self, t: float, near: Callable[[np.ndarray], np.ndarray]) -> float | None:
        """The earliest sim time from ``t`` the robot can be at a point for which ``near`` (on an (k, 2) array)
        is true, by its newest binding run: it is never ahead of that run's schedule, so not before the sample
        preceding the first that is near, and not before the run's end when none is. None when nothing binds
        (nothing is promised). Corridor bookings time their exit by it (``CorridorClient.update``)."""
        self._expire(t)
        if not self._binding:
            return None
        a = self._binding[-1]
        hit = np.flatnonzero(near(a.pts))
        if hit.size == 0:
            return max(t, a.t + a.h)
        return max(t, a.t + (int(hit[0]) - 1) * self.params.sample)

    # ------------------------------------------------------------------ the tick
    def drive(self, t: float, pose: np.ndarray, v_now: float, w_now: float, wanted: tuple[float, float],
              cell: HalfPlanes | None) -> tuple[float, float]:
        """This tick's command, the first that keeps every binding run for the tick and the braking run after it:
        ``wanted`` (the core's); following the newest run (pure pursuit of a point on it a braking distance ahead,
        no further than it stays in the cell) at that speed, half or a quarter of it; else braking at the last
        curvature."""
        self._expire(t + self.dt)
        lim, dt = self.limits, self.dt
        if not self._binding:
            self._kappa = wanted[1] / wanted[0] if wanted[0] > 1e-9 else self._kappa
            return wanted
        cands: list[tuple[float, float]] = [wanted]
        ref = self._binding[-1].pts
        if ref.shape[0] > 1:
            ahead = min(max(self.params.follow_min, 1.2 * v_now * v_now / (2 * lim.a_max) + 0.1),
                        self.params.lookahead)
            s_ref = _arc(ref)
            s_here = _project(pose[:2], ref, s_ref)
            fine = np.linspace(s_here, min(s_here + ahead, float(s_ref[-1])), 8)
            xs, ys = np.interp(fine, s_ref, ref[:, 0]), np.interp(fine, s_ref, ref[:, 1])
            last = furthest_inside_along_path(cell, xs, ys, 0) if cell is not None and len(cell) else 7
            fv, fw = track(pose, v_now, w_now, (float(xs[last]), float(ys[last])), cell, lim, dt, self.control,
                           self.clearance)
            v_floor = max(0.0, v_now - lim.a_max * dt)
            for f in (1.0, 0.5, 0.25):
                v = max(v_floor, fv * f)
                cands.append((v, fw * v / fv if fv > 1e-9 else fw))
        for v, w in cands:
            if self.keeps(t, *self._run(pose, v, w, t)):
                if (v, w) != wanted:
                    self.refused += 1
                self._kappa = w / v if v > 1e-9 else self._kappa
                return float(v), float(w)
        self.refused += 1
        self.braked += 1
        v = max(0.0, v_now - lim.a_max * dt)
        if v > 1e-9:
            w = float(np.clip(self._kappa * v, -lim.omega_max, lim.omega_max))
        else:  # stopped: turning on the spot moves it nowhere
            w = float(np.clip(0.0, w_now - lim.alpha_max * dt, w_now + lim.alpha_max * dt))
        return v, w

    def announce(self, t: float, pose: np.ndarray, v: float, w: float,
                 free_target: Callable[[np.ndarray], np.ndarray],
                 cell_at: Callable[[float, np.ndarray], HalfPlanes | None] | None = None) -> np.ndarray:
        """After this tick's command (v, w) from ``pose`` at t: the run announced now, a point every ``sample`` s
        over the horizon C; it becomes binding. The tick's own end first (the command is chosen); then, while the
        newest run still binds, along it as fast as the drive allows but never where a binding run does not allow
        (a robot held back announces that it stands); after that a forecast: the robot's own controller towards
        ``free_target(pose)``, inside ``cell_at(τ, xy)`` (the cell at a forecast position among the neighbours
        where their runs put them), again only where every binding run allows. Where a run does not allow a
        step, the run brakes as hard as the drive allows (a robot held back announces that it stops, along the
        way it can stop on). So a change of course is announced before it is driven, and a robot standing still
        announces a point."""
        p, lim, dt = self.params, self.limits, self.dt
        self._expire(t)
        n = max(1, int(round(self.h / dt)))
        th0 = float(pose[2])
        p1 = pose[:2] + arc_displacement(th0, v, w, dt)
        sim = np.array([p1[0], p1[1], th0 + w * dt])
        speed, omega = v, w
        out = [np.array(pose[:2], float), p1.copy()]
        ref = self._binding[-1] if self._binding else None
        if ref is not None and ref.pts.shape[0] > 1:
            s_ref = _arc(ref.pts)
            s_on = _project(p1, ref.pts, s_ref)
        for j in range(2, n + 1):
            tau = t + j * dt
            if ref is not None and ref.pts.shape[0] > 1 and tau <= ref.t + ref.h + _EPS and s_on < s_ref[-1] - 1e-6:
                # along the newest run, whose geometry is promised, as far as the robot's own controller would
                # take it that way (its step projected on the run: a robot that means to turn away announces
                # that it stands, so the old geometry runs out and a new one can be announced after it)
                cell = cell_at(tau, sim[:2]) if cell_at is not None else None
                tv, tw = track(sim, speed, omega, free_target(sim), cell, lim, dt, self.control, self.clearance)
                k = int(np.clip(np.searchsorted(s_ref, s_on, side="right") - 1, 0, s_ref.size - 2))
                seg = ref.pts[k + 1] - ref.pts[k]
                u = seg / max(float(np.hypot(*seg)), 1e-12)
                along = max(0.0, float(arc_displacement(float(sim[2]), tv, tw, dt) @ u))
                # never less than braking as hard as the drive allows covers: a robot still moving cannot
                # announce that it stands where it is (it would leave its own run)
                brake = max(0.0, speed - lim.a_max * dt) * dt
                s_next = min(s_on + brake, float(s_ref[-1]))
                for f in (1.0, 0.5, 0.25):
                    s_try = min(s_on + max(along * f, brake), float(s_ref[-1]))
                    q = np.array([np.interp(s_try, s_ref, ref.pts[:, 0]), np.interp(s_try, s_ref, ref.pts[:, 1])])
                    if self._keepable(q, tau):
                        s_next = s_try
                        break
                speed = (s_next - s_on) / dt
                omega = tw
                s_on = s_next
                sim = np.array([np.interp(s_on, s_ref, ref.pts[:, 0]), np.interp(s_on, s_ref, ref.pts[:, 1]),
                                sim[2] + tw * dt])
                out.append(sim[:2].copy())
                continue
            # the forecast
            cell = cell_at(tau, sim[:2]) if cell_at is not None else None
            tv, tw = track(sim, speed, omega, free_target(sim), cell, lim, dt, self.control, self.clearance)
            d = arc_displacement(float(sim[2]), tv, tw, dt)
            q = sim[:2] + d
            if tv > 1e-9 and not self._keepable(q, tau):
                # held back: brake as hard as the drive allows along the tick's curvature (not a stop on the
                # spot, which a moving robot cannot drive)
                vb = max(0.0, speed - lim.a_max * dt)
                tw = tw * vb / tv
                tv, q = vb, sim[:2] + arc_displacement(float(sim[2]), vb, tw, dt)
            speed, omega = tv, tw
            sim = np.array([q[0], q[1], sim[2] + tw * dt])
            out.append(sim[:2].copy())
        every = max(1, int(round(p.sample / dt)))
        run = np.asarray(out)[::every]
        self._binding.append(_Announcement(t, self.h, run))
        return run[1:]


def _arc(pts: np.ndarray) -> np.ndarray:
    """Cumulative arc length along a polyline's points."""
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])


def _project(q: np.ndarray, pts: np.ndarray, s: np.ndarray) -> float:
    """Arc length of the point of a polyline nearest q (the first of equally near ones)."""
    a, b = pts[:-1], pts[1:]
    e = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", e, e), 1e-18)
    u = np.clip(np.einsum("ij,ij->i", q[None, :] - a, e) / L2, 0.0, 1.0)
    d = np.hypot(*(a + u[:, None] * e - q[None, :]).T)
    k = int(np.flatnonzero(d <= d.min() + 1e-9)[0])
    return float(s[k] + u[k] * (s[k + 1] - s[k]))


def _polyline_distance(q: np.ndarray, pts: np.ndarray, upto: float) -> float:
    """Distance from a point to the polyline through ``pts`` from its first point up to fractional index
    ``upto`` (a run's samples: index k is k samples after the beacon). Compiled when built
    (agent/_repair.pyx's ``polyline_distance``: the same bits)."""
    n = pts.shape[0]
    upto = min(max(upto, 0.0), n - 1.0)
    k = int(math.floor(upto + _EPS))
    frac = upto - k
    interp = frac > _EPS and k + 1 < n
    if k == 0 and not interp:
        return float(math.hypot(q[0] - pts[0, 0], q[1] - pts[0, 1]))
    if _compiled is not None and pts.dtype == np.float64 and pts.flags.c_contiguous and pts.shape[1] == 2:
        return _compiled.polyline_distance(float(q[0]), float(q[1]), pts, k, frac, interp)
    return _polyline_distance_numpy(q, pts, upto)


def _polyline_distance_numpy(q: np.ndarray, pts: np.ndarray, upto: float) -> float:
    used = _prefix(pts, upto)
    if used.shape[0] == 1:
        return float(math.hypot(q[0] - used[0, 0], q[1] - used[0, 1]))
    a, b = used[:-1], used[1:]
    e = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", e, e), 1e-18)
    u = np.clip(np.einsum("ij,ij->i", q[None, :] - a, e) / L2, 0.0, 1.0)
    d = a + u[:, None] * e - q[None, :]
    return float(np.sqrt(np.min(np.einsum("ij,ij->i", d, d))))


def _prefix(pts: np.ndarray, upto: float) -> np.ndarray:
    """A run's points from its start up to fractional index ``upto`` (the last one interpolated)."""
    upto = min(max(upto, 0.0), pts.shape[0] - 1.0)
    k = int(math.floor(upto + _EPS))
    frac = upto - k
    if frac > _EPS and k + 1 < pts.shape[0]:
        return np.vstack([pts[:k + 1], pts[k] + frac * (pts[k + 1] - pts[k])])
    return pts[:k + 1]
