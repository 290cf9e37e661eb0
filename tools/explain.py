"""The deadlock explainer: why the robots that did not arrive did not, from a run's recording alone
(``voronav report RUN.mcap --why``).

For every robot that did not arrive it says where it stopped (inside a corridor, at a corridor's mouth, at its
goal's doorstep, or in the open), what it was waiting for at the end (its last step's wait report: the mouth
queue, a corridor's stop point, every route blocked, its cell pinned by neighbours; the corridor's holders and
until when, from the last reservation state), and the wait-for cycles among the robots: robot i waits on j
when its wait names j. A cycle is a deadlock no robot in it can break by waiting.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import Point, Polygon

from voronav.tools.runfile import RunData
from voronav.world.messages import WaitKind

MOUTH = 2.0  # m: this close to a corridor's end (outside it) a robot stands at its mouth
DOORSTEP = 2.0  # m: this close to its goal a robot that did not arrive stands at its goal's doorstep

WAIT_WORDS = {
    WaitKind.NONE: "nothing (free to drive)",
    WaitKind.CELL: "its cell: neighbours in the way",
    WaitKind.QUEUE: "the mouth queue",
    WaitKind.CORRIDOR: "a grant (stop point before the corridor)",
    WaitKind.BLOCKED: "a corridor to free up (every route blocked)",
}


@dataclass(frozen=True)
class Stuck:
    """One robot that did not arrive, as the recording shows it at the end."""

    robot: int
    x: float
    y: float
    where: str  # "in corridor C3", "at the mouth of C3", "at its goal's doorstep", "in the open"
    wait: WaitKind
    wait_on: tuple[int, ...]
    wait_corridor: int | None
    holders: tuple[tuple[int, int, float], ...] = ()  # (robot, direction, until) holding wait_corridor at the end
    collided: bool = False
    dead: bool = False
    since: float | None = None  # sim time from which it had not moved (0.05 m) until the end

    def to_dict(self) -> dict:
        return {"robot": self.robot, "x": round(self.x, 3), "y": round(self.y, 3), "where": self.where,
                "wait": self.wait.name.lower(), "wait_on": list(self.wait_on), "wait_corridor": self.wait_corridor,
                "holders": [{"robot": r, "direction": d, "until": u} for r, d, u in self.holders],
                "collided": self.collided, "dead": self.dead, "still_since": self.since}


@dataclass(frozen=True)
class Explanation:
    """Every robot that did not arrive, and the wait-for cycles among them."""

    stuck: tuple[Stuck, ...]
    cycles: tuple[tuple[int, ...], ...]
    end_reason: str | None
    sim_time: float
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"end_reason": self.end_reason, "sim_time": self.sim_time,
                "not_arrived": [s.to_dict() for s in self.stuck], "cycles": [list(c) for c in self.cycles]}


def _corridors(run: RunData) -> list[tuple[int, Polygon, tuple]]:
    """The corridors the run used, as recorded (not re-detected: the detector may have changed since)."""
    out = []
    for c in json.loads(run.config.get("corridors", "[]")):
        poly = Polygon(c["polygon"])
        shapely.prepare(poly)
        out.append((int(c["id"]), poly, tuple(tuple(e) for e in c["ends"])))
    return out


def _where(x: float, y: float, goal: tuple[float, float], corridors) -> str:
    p = Point(x, y)
    for cid, poly, _ in corridors:
        if poly.covers(p):
            return f"in corridor C{cid}"
    best = None
    for cid, _poly, ends in corridors:
        d = min(float(np.hypot(x - e[0], y - e[1])) for e in ends)
        if d <= MOUTH and (best is None or d < best[0]):
            best = (d, cid)
    if best is not None:
        return f"at the mouth of C{best[1]}"
    if np.hypot(x - goal[0], y - goal[1]) <= DOORSTEP:
        return "at its goal's doorstep"
    return "in the open"


def wait_cycles(waits: dict[int, tuple[int, ...]]) -> list[tuple[int, ...]]:
    """The elementary cycles of the wait-for graph (robot -> the robots it waits on), each once, smallest robot
    first (Tarjan's strongly connected components; a component of two or more robots, or one waiting on
    itself, holds a cycle; the cycle reported is one through its smallest robot)."""
    index: dict[int, int] = {}
    low: dict[int, int] = {}
    stack: list[int] = []
    on: set[int] = set()
    comps: list[list[int]] = []
    counter = [0]

    def strong(v: int) -> None:  # iterative enough for the few robots of a run
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in waits.get(v, ()):
            if w not in waits:
                continue
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            comps.append(comp)

    for v in sorted(waits):
        if v not in index:
            strong(v)
    cycles = []
    for comp in comps:
        members = set(comp)
        if len(comp) == 1 and comp[0] not in waits.get(comp[0], ()):
            continue
        start = min(comp)
        # a shortest cycle back to start inside the component (breadth first)
        prev = {start: None}
        frontier = [start]
        found = None
        while frontier and found is None:
            nxt = []
            for v in frontier:
                for w in sorted(waits.get(v, ())):
                    if w == start:
                        found = v
                        break
                    if w in members and w not in prev:
                        prev[w] = v
                        nxt.append(w)
                if found is not None:
                    break
            frontier = nxt
        path = []
        v = found
        while v is not None:
            path.append(v)
            v = prev[v]
        cycles.append(tuple(reversed(path)))
    return sorted(cycles)


def explain(run: RunData) -> Explanation:
    """Why the robots that did not arrive did not (see the module docstring)."""
    sc = run.scenario
    goals = {a.id: (float(a.goal[0]), float(a.goal[1])) for a in sc.agents}
    corridors = _corridors(run)
    last_step: dict[int, dict] = {}
    for s in run.steps:
        last_step[int(s["robot"])] = s
    history = run.corridor_states()
    states = history[-1][1] if history else {}
    arrived, collided, alive = (run.states[k][-1] for k in ("arrived", "collided", "alive"))
    xs, ys = run.states["x"], run.states["y"]
    stuck = []
    for i, rid in enumerate(int(r) for r in run.ids):
        if arrived[i]:
            continue
        x, y = float(xs[-1, i]), float(ys[-1, i])
        s = last_step.get(rid, {})
        kind = WaitKind(int(s.get("wait") or 0))
        corridor = s.get("wait_corridor")
        holders = ()
        if corridor is not None and corridor in states:
            holders = tuple((int(h["robot"]), int(h["direction"]), float(h["end"]))
                            for h in states[corridor].get("holders", []) if int(h["robot"]) != rid)
        far = np.flatnonzero(np.hypot(xs[:, i] - x, ys[:, i] - y) >= 0.05)  # rows it was elsewhere
        since = float(run.times[far[-1] + 1]) if far.size else float(run.times[0])
        stuck.append(Stuck(rid, x, y, _where(x, y, goals[rid], corridors), kind, tuple(s.get("wait_on") or ()),
                           corridor, holders, bool(collided[i]), not bool(alive[i]), since))
    waits = {s.robot: s.wait_on for s in stuck}
    return Explanation(tuple(stuck), tuple(wait_cycles(waits)), run.summary.get("end_reason"),
                       float(run.times[-1]))


def format_explanation(ex: Explanation) -> str:
    """The explanation as text, one robot a line, then the cycles."""
    if not ex.stuck:
        return f"every robot arrived (end: {ex.end_reason}, {ex.sim_time:.1f} sim s)"
    lines = [f"{len(ex.stuck)} robots did not arrive (end: {ex.end_reason}, {ex.sim_time:.1f} sim s):"]
    for s in ex.stuck:
        status = " collided;" if s.collided else (" dead;" if s.dead else "")
        still = f", still since {s.since:.1f} s" if s.since is not None else ""
        what = WAIT_WORDS[s.wait]
        if s.wait_corridor is not None:
            what += f" C{s.wait_corridor}"
        if s.wait_on:
            what += " — on robot" + ("s " if len(s.wait_on) > 1 else " ") + ", ".join(map(str, s.wait_on))
        if s.holders:
            what += "; held by " + ", ".join(f"robot {r} ({'forward' if d > 0 else 'backward'}, until {u:.1f} s)"
                                             for r, d, u in s.holders)
        lines.append(f"  robot {s.robot} at ({s.x:.2f}, {s.y:.2f}) {s.where}{still};{status} waiting for {what}")
    if ex.cycles:
        lines.append("wait-for cycles (each robot waits on the next, the last on the first):")
        lines += ["  " + " -> ".join(map(str, c)) + f" -> {c[0]}" for c in ex.cycles]
    else:
        lines.append("no wait-for cycle among them")
    return "\n".join(lines)
