"""Boxed-in holders hand over (issue 16.5): a robot that holds a corridor booking but can no longer move towards
the entry gives the corridor up, so a robot from the other side gets through; with the lapse turned off it never
does. Real cores, reservation table and world, in-process."""

import math
from dataclasses import replace
from pathlib import Path

from voronav.agent.core import AgentConfig
from voronav.tools import inprocess
from voronav.tools.inprocess import run_inprocess
from voronav.world.scenario import load_scenario

DATA = Path(__file__).resolve().parents[1] / "data"


def _arrived(result) -> list[int]:
    return sorted(int(i) for i in result.ids[result.final_arrived])


def _hold_wheels(monkeypatch, robot: int, from_y: float) -> None:
    """Robot ``robot``'s commands become zero for good once it has reached ``from_y`` (north): a holder that can no
    longer move, for whatever reason, with its core still running (it keeps its bookings and extends them)."""
    real = inprocess.build_agent_core

    def build(sc, spec, **kw):
        core = real(sc, spec, **kw)
        if spec.id == robot:
            step, held = core.step, []

            def held_step(obs):
                act = step(obs)
                if held or obs.state.y >= from_y:
                    held.append(obs.t)
                    act = replace(act, command=replace(act.command, v=0.0, omega=0.0))
                return act
            core.step = held_step
        return core
    monkeypatch.setattr(inprocess, "build_agent_core", build)


def test_a_holder_that_cannot_move_hands_its_corridor_over_and_is_not_queued_behind(monkeypatch):
    sc = load_scenario(str(DATA / "boxed_in_holder.toml"))
    _hold_wheels(monkeypatch, robot=0, from_y=2.0)
    base = AgentConfig.from_scenario(sc)
    result = run_inprocess(sc, config=base, stop_on_deadlock=False)
    # robot 2 drove past the stuck holder into the corridor, robot 1 got the corridor from it
    assert _arrived(result) == [1, 2], _arrived(result)
    # no lapse: robot 0 keeps extending its booking and robot 1 waits at the north mouth to the end
    no_lapse = replace(base, corridor=replace(base.corridor, lapse_after=math.inf))
    assert _arrived(run_inprocess(sc, config=no_lapse, stop_on_deadlock=False)) == [2]
    # a mouth queue that waits on a robot however long it has stood: robot 2 waits behind robot 0 to the end
    no_patience = replace(base, gate=replace(base.gate, queue_patience=math.inf))
    assert _arrived(run_inprocess(sc, config=no_patience, stop_on_deadlock=False)) == [1]
