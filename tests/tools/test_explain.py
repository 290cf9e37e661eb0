"""The deadlock explainer, from recordings alone."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from voronav.tools.cli import main
from voronav.tools.explain import explain, wait_cycles
from voronav.tools.inprocess import run_recorded
from voronav.tools.runfile import load_run
from voronav.world.messages import WaitKind
from voronav.world.scenario import load_scenario

DATA = Path(__file__).resolve().parents[1] / "data"


def test_wait_cycles_finds_each_cycle_once():
    assert wait_cycles({0: (1,), 1: (0,)}) == [(0, 1)]
    assert wait_cycles({0: (1,), 1: (2,), 2: (0,), 3: (0,), 4: ()}) == [(0, 1, 2)]  # 3 waits on the cycle
    assert wait_cycles({0: (1,), 1: (), 2: (2,)}) == [(2,)]  # a robot waiting on itself
    assert wait_cycles({5: (6, 7), 6: (5,), 7: (8,), 8: (7,)}) == [(5, 6), (7, 8)]
    assert wait_cycles({0: (9,)}) == []  # on a robot that arrived: no cycle


@pytest.fixture(scope="module")
def head_on(tmp_path_factory):
    mcap = tmp_path_factory.mktemp("explain") / "head_on.mcap"
    run_recorded(load_scenario(str(DATA / "head_on_corridor.toml")), mcap)
    return mcap


def test_two_robots_head_on_in_a_corridor_are_a_cycle(head_on):
    ex = explain(load_run(head_on))
    assert [s.robot for s in ex.stuck] == [0, 1] and ex.end_reason == "time limit"
    for s, other in zip(ex.stuck, (1, 0)):
        assert s.where == "in corridor C0" and s.wait is WaitKind.CELL and s.wait_on == (other,)
        assert s.since is not None and s.since <= ex.sim_time
    assert ex.cycles == ((0, 1),)


def test_report_why_prints_it_and_draws_it(head_on, tmp_path, capsys):
    png = tmp_path / "why.png"
    assert main(["report", str(head_on), "--why", "--png", str(png), "--json"]) == 0
    out = capsys.readouterr().out
    assert "2 robots did not arrive" in out and "0 -> 1 -> 0" in out and "in corridor C0" in out
    doc = json.loads(out.strip().splitlines()[-1])
    assert doc["cycles"] == [[0, 1]] and [r["wait"] for r in doc["not_arrived"]] == ["cell", "cell"]
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert main(["report", str(head_on), "--png", str(png)]) == 2  # a picture only with --why


def test_a_run_where_everyone_arrived_says_so(tmp_path, capsys):
    mcap = tmp_path / "ok.mcap"
    run_recorded(load_scenario("env1", agents=2), mcap)
    assert main(["report", str(mcap), "--why"]) == 0
    assert "every robot arrived" in capsys.readouterr().out
