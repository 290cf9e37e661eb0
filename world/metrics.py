"""Run metrics (the paper's, made exact) and an independent trajectory validator.

Definitions, per agent at the end of a run:

- **collided**: its disk overlapped another robot's disk or an obstacle (or left the bounds) at any time. It
  counts as collided whether or not it later arrived or got stuck.
- **deadlocked**: not collided, and not at its goal when the run ends (time limit, or the run was stopped), or
  stalled (:class:`world.sim.StallDetector`) at the end. A robot that arrived is never deadlocked. A robot whose
  process died and that had not arrived counts here too (``died`` counts them separately).
- **success** = arrived and not collided; SR = 1 - DF - CF with DF = deadlocked / N and CF = collided / N.
- **robot_contact** / **obstacle_contact**: how many agents touched another robot / an obstacle (or the
  bounds) at some time. They split ``collided`` by what was hit (an agent can count in both): the BVC's guarantee is
  about robots, the controller's clearance about obstacles.

``path_length`` is the mean odometer of the agents that arrived (collided or not), ``makespan`` the last arrival
time, ``mean_time_to_goal`` the mean arrival time of the agents that arrived; all NaN when none arrived.
``min_separation`` is the minimum over the run and over all pairs of (centre distance - r_i - r_j), negative =
overlap, measured along the straight chords between consecutive observed states (the same motion model as the
world's contact check), so a pass-through inside one step shows up; NaN with fewer than two agents.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np
import shapely
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

from voronav.world.geometry import WorldMap
from voronav.world.sim import Event, Limits, WorldState, swept_pair_min_distance

COUNTER_KEYS = ("replans", "bookings_granted", "bookings_denied", "bookings_expired",
                "messages_delivered", "messages_dropped")
NEAR_CUTOFF = 3.0  # metres of gap within which min_separation uses the KD-tree's exact swept pairs


@dataclass(frozen=True)
class RunMetrics:
    """One run's outcome: counts, rates, path statistics, channel and compute counters."""

    agents: int
    arrived: int
    collided: int
    deadlocked: int
    success_rate: float
    path_length: float
    makespan: float
    mean_time_to_goal: float
    min_separation: float
    replans: int
    bookings_granted: int
    bookings_denied: int
    bookings_expired: int
    messages_delivered: int
    messages_dropped: int
    tick_p50_ms: float
    tick_p99_ms: float
    sim_time: float
    wall_time: float
    died: int = 0  # agents whose process died (already counted in collided or deadlocked unless they arrived)
    stalled: int = 0  # deadlocked agents that were stalled at the end (the rest ran out of time still moving)
    robot_contact: int = 0  # agents that touched another robot at some time
    obstacle_contact: int = 0  # agents that touched an obstacle or the bounds at some time

    @property
    def collision_rate(self) -> float:
        """CF = collided / N."""
        return self.collided / self.agents if self.agents else math.nan

    @property
    def deadlock_rate(self) -> float:
        """DF = deadlocked / N."""
        return self.deadlocked / self.agents if self.agents else math.nan

    def to_dict(self) -> dict[str, int | float | None]:
        """JSON-ready dict of every field; NaN and infinities become None."""
        out: dict[str, int | float | None] = {}
        for key, val in asdict(self).items():
            if isinstance(val, float) and not math.isfinite(val):
                out[key] = None
            else:
                out[key] = val
        return out


METRIC_KEYS: tuple[str, ...] = tuple(f.name for f in fields(RunMetrics))  # the metrics in a RunSummary


def classify(arrived: np.ndarray, collided: np.ndarray, stalled: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-agent (success, collided, deadlocked) masks under the definitions above; each agent in exactly one."""
    arrived = np.asarray(arrived, bool)
    collided = np.asarray(collided, bool)
    stalled = np.zeros_like(arrived) if stalled is None else np.asarray(stalled, bool)
    # "Not at its goal when the run ends, or stalled": a stalled robot has by definition not arrived (an arrived
    # robot is never stalled), so the stalled mask adds nobody; it says why (the ``stalled`` count), and it is what
    # lets a shell end a run early once everyone left is stalled.
    stalled_left = stalled & ~arrived
    deadlocked = ~collided & (~arrived | stalled_left)
    success = arrived & ~collided
    return success, collided.copy(), deadlocked


class MetricsRecorder:
    """Accumulates what the metrics need while a run steps; :meth:`finish` turns it into RunMetrics."""

    def __init__(self, *, keep_trajectory: bool = False) -> None:
        self._prev: np.ndarray | None = None
        self._min_sep = math.inf
        self._collided: np.ndarray | None = None
        self._touched: dict[str, set[int]] = {"contact_robot": set(), "contact_obstacle": set()}
        self._event_counts: dict[str, int] = {}
        self._ticks: list[np.ndarray] = []
        self._keep = keep_trajectory
        self._traj: list[np.ndarray] = []
        self.steps = 0

    @property
    def event_counts(self) -> dict[str, int]:
        """How many events of each kind were observed."""
        return dict(self._event_counts)

    @property
    def min_separation(self) -> float:
        """The minimum gap seen so far (inf before two agents were observed)."""
        return self._min_sep

    def observe(self, state: WorldState, events: Iterable[Event] = ()) -> None:
        """Record one state (normally after every step) and the events that step produced."""
        pos = state.positions
        n = state.n
        if self._collided is None or len(self._collided) != n:
            self._collided = np.zeros(n, bool)
        self._collided |= state.collided
        index = {int(r): k for k, r in enumerate(state.ids)}
        for ev in events:
            self._event_counts[ev.kind] = self._event_counts.get(ev.kind, 0) + 1
            if ev.kind in ("contact_robot", "contact_obstacle"):
                for rid in (ev.robot, ev.other):
                    if rid in index:
                        self._collided[index[rid]] = True
                        self._touched[ev.kind].add(int(rid))
        if n >= 2:
            prev = self._prev if self._prev is not None and self._prev.shape == pos.shape else pos
            self._min_sep = min(self._min_sep, _min_gap(prev, pos, state.radius))
        self._prev = pos
        if self._keep:
            self._traj.append(state.poses)
        self.steps += 1

    def add_tick_times(self, ms: float | Sequence[float] | np.ndarray) -> None:
        """Record per-tick compute times in milliseconds (one agent's tick, or many at once)."""
        arr = np.atleast_1d(np.asarray(ms, dtype=np.float64)).ravel()
        if arr.size:
            self._ticks.append(arr)

    def trajectory(self) -> np.ndarray:
        """The observed poses as a (T, N, 3) array (needs ``keep_trajectory=True``)."""
        if not self._keep:
            raise RuntimeError("MetricsRecorder(keep_trajectory=True) is needed to keep the trajectory")
        return np.stack(self._traj) if self._traj else np.zeros((0, 0, 3))

    def finish(self, state: WorldState, stalled_mask: np.ndarray | None = None,
               counters: Mapping[str, float] | None = None, wall_time: float = math.nan) -> RunMetrics:
        """The run's metrics from the final state, the stalled mask at the end and the shell's counters.

        ``counters`` may hold the COUNTER_KEYS (missing = 0) and ``tick_ms`` (per-tick compute times in ms, added
        to those from :meth:`add_tick_times`); any other key is a ValueError.
        """
        counters = dict(counters or {})
        ticks = list(self._ticks)
        if "tick_ms" in counters:
            ticks.append(np.atleast_1d(np.asarray(counters.pop("tick_ms"), dtype=np.float64)).ravel())
        unknown = sorted(set(counters) - set(COUNTER_KEYS))
        if unknown:
            raise ValueError(f"unknown counters {unknown}; known: {', '.join(COUNTER_KEYS)}, tick_ms")
        n = state.n
        collided = state.collided.copy()
        if self._collided is not None and len(self._collided) == n:
            collided |= self._collided
        stalled = np.zeros(n, bool) if stalled_mask is None else np.asarray(stalled_mask, bool)
        if stalled.shape != (n,):
            raise ValueError(f"stalled_mask has shape {stalled.shape}, expected ({n},)")
        arrived = state.arrived
        success, collided, deadlocked = classify(arrived, collided, stalled)
        n_arr = int(arrived.sum())
        times = state.arrival_time[arrived]
        tick_all = np.concatenate(ticks) if ticks else np.zeros(0)
        min_sep = self._min_sep
        if n >= 2 and self.steps == 0:
            min_sep = _min_gap(state.positions, state.positions, state.radius)
        return RunMetrics(
            agents=n,
            arrived=n_arr,
            collided=int(collided.sum()),
            deadlocked=int(deadlocked.sum()),
            success_rate=float(success.sum() / n) if n else math.nan,
            path_length=float(state.odometer[arrived].mean()) if n_arr else math.nan,
            makespan=float(times.max()) if n_arr else math.nan,
            mean_time_to_goal=float(times.mean()) if n_arr else math.nan,
            min_separation=float(min_sep) if n >= 2 else math.nan,
            **{k: int(counters.get(k, 0)) for k in COUNTER_KEYS},
            tick_p50_ms=float(np.percentile(tick_all, 50)) if tick_all.size else math.nan,
            tick_p99_ms=float(np.percentile(tick_all, 99)) if tick_all.size else math.nan,
            sim_time=float(state.t),
            wall_time=float(wall_time),
            died=int((~state.alive).sum()),
            stalled=int((deadlocked & stalled).sum()),
            robot_contact=len(self._touched["contact_robot"]),
            obstacle_contact=len(self._touched["contact_obstacle"]),
        )


def _min_gap(p0: np.ndarray, p1: np.ndarray, radius: np.ndarray) -> float:
    """Minimum over pairs of the swept gap between chords p0 -> p1; exact (all pairs) when nothing is near."""
    disp = np.hypot(*(p1 - p0).T)
    reach = 2.0 * float(radius.max()) + 2.0 * float(disp.max()) + NEAR_CUTOFF
    pairs = cKDTree(p0).query_pairs(reach, output_type="ndarray")
    if len(pairs):
        i, j = pairs[:, 0], pairs[:, 1]
        gap = swept_pair_min_distance(p0[i], p1[i], p0[j], p1[j]) - radius[i] - radius[j]
        return float(gap.min())
    # Everyone is far apart: the sampled gap over all pairs (the swept one cannot be below the cutoff).
    iu, ju = np.triu_indices(len(p1), 1)  # pdist's pair order
    return float((pdist(p1) - radius[iu] - radius[ju]).min())


# ============================================================================================ validation
def validate_run(world_map: WorldMap, trajectory: np.ndarray, radius: float | Sequence[float] | np.ndarray,
                 limits: Limits, dt: float, *, ids: Sequence[int] | None = None,
                 max_messages: int = 50) -> list[str]:
    """Human-readable violations of a recorded (T, N, 3) trajectory (empty list = valid).

    Independent of the simulator's contact code (plain numpy and shapely), it checks at every recorded step:
    every pair's centre distance >= r_i + r_j, every disk clear of the obstacles and inside the bounds, and
    between consecutive steps: chord speed <= v_max (1 + 1e-6), heading rate <= omega_max (1 + 1e-6), and no
    backward motion when ``limits.v_min`` is 0. At most ``max_messages`` lines, then a count of the rest.
    """
    traj = np.asarray(trajectory, dtype=np.float64)
    if traj.ndim != 3 or traj.shape[2] < 3:
        return [f"trajectory must have shape (T, N, 3), got {traj.shape}"]
    steps, n = traj.shape[0], traj.shape[1]
    rad = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,))
    names = list(ids) if ids is not None else list(range(n))
    out: list[str] = []
    extra = 0

    def report(msg: str) -> None:
        nonlocal extra
        if len(out) < max_messages:
            out.append(msg)
        else:
            extra += 1

    if not np.all(np.isfinite(traj[:, :, :3])):
        report("trajectory holds non-finite values")
        traj = np.nan_to_num(traj)
    tol = 1e-9
    # --- robot-robot separation at every recorded step
    rsum = rad[:, None] + rad[None, :]
    iu, ju = np.triu_indices(n, 1)
    for k in range(steps):
        xy = traj[k, :, :2]
        diff = xy[:, None, :] - xy[None, :, :]
        dist = np.sqrt((diff ** 2).sum(axis=-1))
        bad = np.flatnonzero(dist[iu, ju] < rsum[iu, ju] - tol)
        for b in bad:
            i, j = iu[b], ju[b]
            report(f"step {k} (t={k * dt:.2f} s): robots {names[i]} and {names[j]} overlap: separation "
                   f"{dist[i, j]:.4f} m < {rsum[i, j]:.4f} m")
    # --- robot-obstacle and bounds
    xs = traj[:, :, 0].ravel()
    ys = traj[:, :, 1].ravel()
    rr = np.tile(rad, steps)
    if world_map.obstacles:
        obstacles = shapely.union_all(list(world_map.obstacles))
        d_obs = shapely.distance(obstacles, shapely.points(xs, ys))
        inside = shapely.contains_xy(obstacles, xs, ys)
        d_obs = np.where(inside, 0.0, d_obs)
        for f in np.flatnonzero(d_obs < rr - tol):
            k, i = divmod(int(f), n)
            report(f"step {k} (t={k * dt:.2f} s): robot {names[i]} hits an obstacle: clearance "
                   f"{d_obs[f]:.4f} m < radius {rr[f]:.4f} m")
    xmin, ymin, xmax, ymax = world_map.bounds
    out_b = (xs - rr < xmin - tol) | (ys - rr < ymin - tol) | (xs + rr > xmax + tol) | (ys + rr > ymax + tol)
    for f in np.flatnonzero(out_b):
        k, i = divmod(int(f), n)
        report(f"step {k} (t={k * dt:.2f} s): robot {names[i]} leaves the map bounds at "
               f"({xs[f]:.3f}, {ys[f]:.3f})")
    # --- speed and turn rate between recorded steps
    if steps >= 2:
        dxy = np.diff(traj[:, :, :2], axis=0)
        speed = np.sqrt((dxy ** 2).sum(axis=-1)) / dt
        dth = np.diff(traj[:, :, 2], axis=0)
        dth = (dth + np.pi) % (2 * np.pi) - np.pi
        rate = np.abs(dth) / dt
        v_cap = max(limits.v_max, -limits.v_min) * (1 + 1e-6) + 1e-12
        w_cap = limits.omega_max * (1 + 1e-6) + 1e-12
        for k, i in zip(*np.nonzero(speed > v_cap)):
            report(f"step {k}->{k + 1} (t={k * dt:.2f} s): robot {names[i]} moves at {speed[k, i]:.4f} m/s "
                   f"> v_max {limits.v_max} m/s")
        for k, i in zip(*np.nonzero(rate > w_cap)):
            report(f"step {k}->{k + 1} (t={k * dt:.2f} s): robot {names[i]} turns at {rate[k, i]:.4f} rad/s "
                   f"> omega_max {limits.omega_max} rad/s")
        if limits.v_min >= 0.0:
            mid = traj[:-1, :, 2] + 0.5 * dth  # the chord of an arc points along the mean heading
            along = dxy[..., 0] * np.cos(mid) + dxy[..., 1] * np.sin(mid)
            for k, i in zip(*np.nonzero(along < -1e-9)):
                report(f"step {k}->{k + 1} (t={k * dt:.2f} s): robot {names[i]} drives backwards "
                       f"({along[k, i] / dt:.4f} m/s) but v_min is 0")
    if extra:
        out.append(f"... and {extra} more violations")
    return out


__all__ = ["COUNTER_KEYS", "MetricsRecorder", "RunMetrics", "classify", "validate_run"]
