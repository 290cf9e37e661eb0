"""The agent's bus adapter: a Tick and the beacons delivered with it in, a StepReply out.

Both the agent process and the in-process runner step their cores through this one function, so the process
run and the in-process run make the same decisions. The telemetry (chosen path when it changes, the Buffered
Voronoi Cell as a polygon, the congestion costs) is what the recording draws.
"""

from __future__ import annotations

import time

import numpy as np

from voronav.agent.bvc import cell_polygon
from voronav.agent.core import AgentCore, Observation
from voronav.world.messages import Beacon, StepReply, Tick

MAX_PATH_POINTS = 400  # a chosen path is sent decimated to at most this many points


class AgentStepper:
    """Steps one AgentCore from ticks; remembers which path it last reported."""

    def __init__(self, core: AgentCore, *, telemetry: bool = True, bvc_every: int = 5) -> None:
        self.core = core
        self.telemetry = telemetry
        self.bvc_every = max(1, int(bvc_every))  # the cell polygon is for drawing: every few ticks is enough
        # the world's stall detector looks once per simulated second, at the reply to the tick before it
        self.remaining_every = max(1, int(round(1.0 / core.cfg.dt)))
        self._sent_path_id = -1
        self._sent_costs = None

    def step(self, tick: Tick, beacons: list[Beacon]) -> StepReply:
        """One tick of the robot: the core's decision plus telemetry, as the message the world expects."""
        core = self.core
        st = tick.state
        t0 = time.perf_counter()
        action = core.step(Observation(tick.t, st, tuple(beacons), tuple(tick.replies)))
        tick_ms = (time.perf_counter() - t0) * 1e3
        # None when not measured this tick: the world keeps the last value
        remaining = core.remaining(st.x, st.y, st.theta) if (tick.tick + 1) % self.remaining_every == 0 else None
        path: list[list[float]] = []
        bvc: list[list[float]] = []
        costs: list[float | None] = []
        if self.telemetry:
            if core.path is not None and core.path_id != self._sent_path_id:
                self._sent_path_id = core.path_id
                step = max(1, int(np.ceil(len(core.path.x) / MAX_PATH_POINTS)))
                path = np.round(np.column_stack([core.path.x[::step], core.path.y[::step]]), 3).tolist()
            cell = core.last_cell
            if cell is not None and len(cell) and tick.tick % self.bvc_every == 0:
                r = core.cfg.sensing_radius
                box = (st.x - r, st.y - r, st.x + r, st.y + r)
                poly = cell_polygon(cell, box)
                if not poly.is_empty:
                    bvc = np.round(np.asarray(poly.exterior.coords)[:-1], 3).tolist()
            if core.last_costs is not None and core.last_costs is not self._sent_costs:  # a new replanning
                self._sent_costs = core.last_costs
                total = np.round(np.asarray(core.last_costs)[:, 0], 4)
                costs = [float(c) if np.isfinite(c) else None for c in total]  # None: no path that way
        cmd = action.command
        return StepReply(robot=core.id, tick=tick.tick, t=tick.t, v=float(cmd.v), omega=float(cmd.omega),
                         beacon=action.beacon, requests=list(action.requests),
                         remaining=None if remaining is None else float(remaining), tick_ms=float(tick_ms),
                         replans=int(core.replans), status=int(core.status()),
                         neighbours=int(action.telemetry.neighbours),
                         path_id=int(core.path_id), path=path, bvc=bvc, costs=costs,
                         wait=int(action.telemetry.wait), wait_on=list(action.telemetry.wait_on),
                         wait_corridor=action.telemetry.wait_corridor)
