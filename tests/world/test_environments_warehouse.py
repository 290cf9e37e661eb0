"""The ``warehouse`` built-in (env1's construction, wide enough for 200 agents) and env1 left unchanged."""

from __future__ import annotations

import math

import numpy as np
import pytest

from voronav.world import environments as env
from voronav.world.corridors import scenario_corridors
from voronav.world.errors import ScenarioError
from voronav.world.scenario import load_scenario


@pytest.fixture(scope="module")
def warehouse():
    return load_scenario("warehouse")


def test_warehouse_is_a_builtin() -> None:
    assert "warehouse" in env.BUILTIN_NAMES
    wm = env.builtin_map("warehouse")
    assert wm.name == "warehouse"
    assert wm.bounds == (0.0, 0.0, env.WAREHOUSE_WIDTH, env.WAREHOUSE_HEIGHT)


def test_warehouse_defaults_to_200_agents_at_2m(warehouse) -> None:
    assert len(warehouse.agents) == 200
    mid = env.WAREHOUSE_HEIGHT / 2
    top = sorted({a.start[1] for a in warehouse.agents if a.start[1] > mid}, reverse=True)
    assert top == [36.0, 34.0, 32.0, 30.0]  # four rows of 25, 2 m apart
    in_first_row = [a for a in warehouse.agents if a.start[1] == 36.0]
    assert len(in_first_row) == env.WAREHOUSE_PER_ROW == 25


def test_warehouse_starts_do_not_overlap_and_are_free(warehouse) -> None:
    r = warehouse.robot.radius
    starts = [a.start[:2] for a in warehouse.agents]
    assert len(set(starts)) == len(starts)
    for i, (x1, y1) in enumerate(starts):
        for x2, y2 in starts[i + 1:]:
            assert math.hypot(x1 - x2, y1 - y2) >= 2 * r
    xmin, ymin, xmax, ymax = warehouse.world.bounds
    for x, y in starts:
        assert xmin + r <= x <= xmax - r and ymin + r <= y <= ymax - r


def test_warehouse_goals_are_the_point_reflection(warehouse) -> None:
    xmin, ymin, xmax, ymax = warehouse.world.bounds
    cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
    for a in warehouse.agents:
        assert a.goal[0] == pytest.approx(2 * cx - a.start[0])
        assert a.goal[1] == pytest.approx(2 * cy - a.start[1])
    assert {a.goal[:2] for a in warehouse.agents} == {a.start[:2] for a in warehouse.agents}


def test_warehouse_straight_trips_average_37_to_45_m(warehouse) -> None:
    trips = [math.hypot(a.goal[0] - a.start[0], a.goal[1] - a.start[1]) for a in warehouse.agents]
    assert 37.0 <= sum(trips) / len(trips) <= 45.0


def test_warehouse_corridors_are_its_passages(warehouse) -> None:
    corridors = scenario_corridors(warehouse)
    assert len(corridors) == env.WAREHOUSE_PASSAGES == 12
    xs = sorted(round((c.ends[0][0] + c.ends[1][0]) / 2, 1) for c in corridors)
    assert xs == pytest.approx(env.warehouse_passages())
    for c in corridors:
        assert c.width == pytest.approx(env.PASSAGE_WIDTH, abs=0.1)


def test_warehouse_passage_centres_on_half_metres() -> None:
    for x in env.warehouse_passages():
        assert (x * 2) == int(x * 2)


def test_warehouse_overrides_still_apply() -> None:
    sc = load_scenario("warehouse", agents=60, spacing=3.0)
    assert len(sc.agents) == 60  # 30 per group: two rows
    assert sorted({a.start[1] for a in sc.agents})[:2] == [2.0, 5.0]


def test_env1_unchanged() -> None:
    sc = load_scenario("env1")
    assert len(sc.agents) == env.DEFAULT_AGENTS == 20
    down, up = -math.pi / 2, math.pi / 2
    # hard-coded from before the warehouse was added
    assert sc.agents[0].start == (3.0, 41.0, down) and sc.agents[0].goal == (21.0, 2.0, down)
    assert sc.agents[1].start == (3.0, 2.0, up) and sc.agents[1].goal == (21.0, 41.0, up)
    assert sc.agents[2].start == (5.0, 41.0, down) and sc.agents[2].goal == (19.0, 2.0, down)
    assert sc.agents[19].start == (21.0, 2.0, up) and sc.agents[19].goal == (3.0, 41.0, up)
    sc60 = load_scenario("env1", agents=60, spacing=2.0)
    assert sc60.agents[59].start == (21.0, 6.0, up) and sc60.agents[59].goal == (3.0, 37.0, up)
    for name, n, s in (("env1", 60, 2.0), ("env2", 40, 2.0), ("env1", 7, 4.0)):
        sc = load_scenario(name, agents=n, spacing=s)
        pairs = env.rows_agents(env.builtin_map(name), n, s, per_row=env.PER_ROW)
        assert [(a.start, a.goal) for a in sc.agents] == pairs


def test_rows_agents_per_row_parameter() -> None:
    wm = env.env1_map()
    pairs = env.rows_agents(wm, 8, 2.0, per_row=2)
    top_rows = sorted({start[1] for start, _ in pairs[::2]}, reverse=True)
    assert top_rows == [41.0, 39.0]
    with pytest.raises(ScenarioError):
        env.rows_agents(wm, 8, 2.0, per_row=0)


@pytest.mark.parametrize("count, scale", [(300, 1), (500, 2), (1000, 3)])
def test_warehouse_grows_to_fit_the_fleet(count, scale) -> None:
    """`voronav run warehouse --agents N` fits N up to 1000: the map widens by whole warehouses until each
    group's rows stop short of the shelving; starts are free and apart, goals across the shelving."""
    sc = load_scenario("warehouse", agents=count, spacing=2.0)
    assert len(sc.agents) == count
    xmin, ymin, xmax, ymax = sc.world.bounds
    assert (xmax - xmin, ymax - ymin) == (env.WAREHOUSE_WIDTH * scale, env.WAREHOUSE_HEIGHT)
    assert len(sc.world.obstacles) == env.WAREHOUSE_PASSAGES * scale + 1  # the band, cut by every passage
    mid, r = env.WAREHOUSE_HEIGHT / 2, sc.robot.radius
    shelf_gap = min(abs(a.start[1] - mid) for a in sc.agents) - 3.0
    assert shelf_gap >= env.WAREHOUSE_ROW_CLEARANCE  # no row against the shelving
    starts = np.array([a.start[:2] for a in sc.agents])
    d = np.hypot(*(starts[:, None, :] - starts[None, :, :]).transpose(2, 0, 1))
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 2 * r
    for a in sc.agents:
        assert (a.start[1] - mid) * (a.goal[1] - mid) < 0  # every trip crosses the shelving
        if scale > 1:
            assert a.goal[0] == a.start[0] and a.goal[1] == pytest.approx(2 * mid - a.start[1])
    assert {a.goal[:2] for a in sc.agents} == {a.start[:2] for a in sc.agents}


def test_a_fleet_too_big_for_any_warehouse_is_named() -> None:
    with pytest.raises(ScenarioError, match=r"5000 agents in rows 2 m apart .* at most 10 x"):
        load_scenario("warehouse", agents=5000, spacing=2.0)
    assert env.warehouse_scale(200, 2.0) == 1 and env.warehouse_scale(200, 4.0) == 1
