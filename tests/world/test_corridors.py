from pathlib import Path as FilePath

import numpy as np
import pytest
import shapely
from shapely.geometry import box

import voronav.world
from voronav.agent.corridor_client import path_crossings
from voronav.agent.planner import Path
from voronav.world import movingai
from voronav.world.corridors import detect_corridors
from voronav.world.environments import env1_map, env2_map
from voronav.world.geometry import WorldMap
from voronav.world.messages import BACKWARD, FORWARD

R = 0.3
MOVINGAI = FilePath(voronav.world.__file__).parent / "data" / "movingai"


def _summary(corridors):
    return sorted((round(c.centre[0], 1), round(c.centre[1], 1)) for c in corridors)


def _match(corridors, expected, tol):
    """Pair every corridor with one expected (end, end) pair, either way round, ends within ``tol``."""
    left = list(expected)
    for c in corridors:
        a, b = np.asarray(c.ends[0]), np.asarray(c.ends[1])
        hit = [e for e in left if (np.hypot(*(a - e[0])) < tol and np.hypot(*(b - e[1])) < tol)
               or (np.hypot(*(a - e[1])) < tol and np.hypot(*(b - e[0])) < tol)]
        assert hit, f"corridor {c.id} {c.ends} is none of the expected segments"
        left.remove(hit[0])
    assert not left, f"segments not found: {left}"


def _path(points, step=0.05):
    """A dense path through ``points`` (straight pieces), 1 m/s."""
    xs, ys = [], []
    for (x0, y0), (x1, y1) in zip(points[:-1], points[1:]):
        n = max(1, int(round(np.hypot(x1 - x0, y1 - y0) / step)))
        u = np.arange(n) / n
        xs.append(x0 + u * (x1 - x0))
        ys.append(y0 + u * (y1 - y0))
    x = np.concatenate(xs + [[points[-1][0]]])
    y = np.concatenate(ys + [[points[-1][1]]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
    theta = np.arctan2(np.gradient(y), np.gradient(x))
    return Path(np.array([0]), x, y, theta, s, s.copy())


# the paper's environments, recorded before junction splitting was added: ids, order and ends must not change
ENV1_ENDS = [((x, 18.525), (x, 24.475)) for x in (3.0, 7.5, 12.0, 16.5, 21.0)]
ENV2_ENDS = [((x, 22.775), (x, 26.725)) for x in (4.0, 12.0, 20.0)] + [((x, 14.775), (x, 18.725)) for x in (8.0, 16.0)]


@pytest.mark.parametrize("world, expected", [(env1_map(), ENV1_ENDS), (env2_map(), ENV2_ENDS)], ids=["env1", "env2"])
def test_paper_environments_unchanged(world, expected):
    cs = detect_corridors(world, R)
    assert [c.id for c in cs] == list(range(len(expected))) == list(range(5))
    for c, ends in zip(cs, expected):
        assert np.allclose(c.ends, ends, atol=0.03), (c.id, c.ends, ends)
        assert c.junctions == ()


def test_env1_passageways_exactly():
    world = env1_map()
    cs = detect_corridors(world, R)
    mid = world.height / 2
    assert _summary(cs) == sorted((x, round(mid, 1)) for x in (3.0, 7.5, 12.0, 16.5, 21.0))
    for c in cs:
        assert c.width == pytest.approx(1.0, abs=0.06)
        assert c.length == pytest.approx(6.0, abs=0.15)
        (x0, y0), (x1, y1) = c.ends
        assert abs(x1 - x0) < 0.05 and y1 > y0  # vertical, oriented bottom to top
    assert [c.id for c in cs] == list(range(5))


def test_env2_passageways_exactly():
    world = env2_map()
    cs = detect_corridors(world, R)
    mid = world.height / 2
    expected = [(x, round(mid + 4, 1)) for x in (4.0, 12.0, 20.0)] + [(x, round(mid - 4, 1)) for x in (8.0, 16.0)]
    assert _summary(cs) == sorted(expected)
    for c in cs:
        assert c.length == pytest.approx(4.0, abs=0.15)
        assert c.width == pytest.approx(1.0, abs=0.06)


def test_no_corridors_in_open_space():
    assert detect_corridors(WorldMap((0.0, 0.0, 20.0, 20.0)), R) == ()
    # obstacles with wide gaps between them and walls
    pillars = tuple(box(x, y, x + 1, y + 1) for x in (4, 9, 14) for y in (4, 9, 14))
    assert detect_corridors(WorldMap((0.0, 0.0, 20.0, 20.0), pillars), R) == ()


@pytest.mark.parametrize("obstacles, why", [
    ((box(0, 9, 9.5, 9.2), box(10.5, 9, 20, 9.2)), "a gap in a thin wall is too short to matter"),
    ((box(0, 0, 9.5, 10), box(10.5, 10, 20, 20)), "two corners 1 m apart: no robot is ever between walls"),
    ((box(0, 8, 9.25, 12), box(10.75, 8, 20, 12)), "1.5 m: two robots pass side by side"),
    ((box(0, 8, 9.5, 12), box(10.5, 8, 20, 12), box(9.5, 8, 10.5, 8.5)), "a dead-end slot"),
    ((box(0, 8, 9.8, 12), box(10.2, 8, 20, 12)), "0.4 m: no robot fits"),
])
def test_not_corridors(obstacles, why):
    assert detect_corridors(WorldMap((0.0, 0.0, 20.0, 20.0), obstacles), R) == (), why


def test_single_passage_with_bend_is_one_corridor():
    # an L-shaped 1 m passage through a block: one corridor whose length follows the bend
    block = box(0, 6, 20, 14).difference(box(9.5, 6, 10.5, 10.5)).difference(box(9.5, 9.5, 14.5, 10.5)) \
        .difference(box(13.5, 9.5, 14.5, 14))
    parts = tuple(getattr(block, "geoms", [block]))
    cs = detect_corridors(WorldMap((0.0, 0.0, 20.0, 20.0), parts), R)
    assert len(cs) == 1
    assert cs[0].length > 10.0
    d = cs[0].to_dict()
    assert set(d) >= {"id", "length", "width", "ends", "centreline", "polygon"}


# ------------------------------------------------------------------------------------------ junctions
def _aisle_grid():
    """Three parallel 1 m aisles (y in [4, 5], [7, 8], [10, 11]) from x = 3 to 21 between open ends, joined by
    two 1 m cross aisles (x in [8, 9] and [15, 16]): T-junctions on the outer aisles, + on the middle one."""
    block = box(3, 3, 21, 12)
    for y in (4, 7, 10):
        block = block.difference(box(3, y, 21, y + 1))
    for x in (8, 15):
        block = block.difference(box(x, 4, x + 1, 11))
    return WorldMap((0.0, 0.0, 24.0, 15.0), tuple(block.geoms))


def test_aisle_grid_is_split_at_its_junctions():
    cs = detect_corridors(_aisle_grid(), R)
    along = [((x0, y), (x1, y)) for y in (4.5, 7.5, 10.5) for x0, x1 in ((3.0, 8.5), (8.5, 15.5), (15.5, 21.0))]
    across = [((x, y0), (x, y1)) for x in (8.5, 15.5) for y0, y1 in ((4.5, 7.5), (7.5, 10.5))]
    assert len(cs) == 13
    _match(cs, along + across, tol=0.2)  # a T's centre lies 0.15 m into its stem
    for c in cs:
        assert c.width == pytest.approx(1.0, abs=0.06)
        (x0, y0), (x1, y1) = c.ends
        assert min(abs(x1 - x0), abs(y1 - y0)) < 0.05  # straight along one aisle, nothing round a corner
    # a junction belongs to every segment meeting there
    for x in (8.5, 15.5):
        for y, meeting in ((4.5, 3), (7.5, 4), (10.5, 3)):
            assert sum(c.contains(x, y) for c in cs) == meeting
    # the open ends and the aisles' walls bound the segments: nothing reaches into the rooms beyond the mouths
    for c in cs:
        xmin, _, xmax, _ = c.polygon.bounds
        assert xmin >= 3.0 - 0.05 and xmax <= 21.0 + 0.05


def _tee():
    """A 1 m aisle y in [5, 6] from x = 2 to 18 (open at both ends) with a 1 m stem x in [9.5, 10.5] down to a
    room below y = 3."""
    return WorldMap((0.0, 0.0, 20.0, 14.0), (box(2, 6, 18, 14), box(2, 3, 9.5, 5), box(10.5, 3, 18, 5)))


def test_t_junction_crossings_are_all_seen():
    cs = detect_corridors(_tee(), R)
    assert len(cs) == 3
    left = next(c for c in cs if c.centre[0] < 9 and c.centre[1] > 5)
    right = next(c for c in cs if c.centre[0] > 11)
    stem = next(c for c in cs if c.centre[1] < 5)
    _match(cs, [((2.0, 5.5), (10.0, 5.5)), ((10.0, 5.5), (18.0, 5.5)), ((10.0, 3.0), (10.0, 5.5))], tol=0.2)
    # turning from the aisle into the stem: along the left bar (eastwards), down the stem (southwards)
    turn = _path([(1.0, 5.5), (10.0, 5.5), (10.0, 1.0)])
    crossings = path_crossings(turn, cs)
    by_id = {cr.corridor: cr for cr in crossings}
    assert {left.id, stem.id} <= set(by_id)
    assert by_id[left.id].direction == FORWARD and by_id[stem.id].direction == BACKWARD
    assert by_id[left.id].entry_index < by_id[stem.id].entry_index <= by_id[left.id].exit_index
    assert turn.x[by_id[left.id].entry_index] == pytest.approx(2.0, abs=0.1)
    assert turn.y[by_id[stem.id].exit_index] == pytest.approx(3.0, abs=0.1)
    # in the junction the robot is inside every branch: the right bar sees the pass through its junction end
    assert right.id in by_id
    cr = by_id[right.id]
    assert np.hypot(turn.x[cr.entry_index] - 10.0, turn.y[cr.entry_index] - 5.5) < 0.8
    assert np.hypot(turn.x[cr.exit_index] - 10.0, turn.y[cr.exit_index] - 5.5) < 0.8
    for c in cs:
        assert c.contains(10.0, 5.5)
    # straight along the aisle: both bars in order, and the stem's junction end
    straight = path_crossings(_path([(1.0, 5.5), (19.0, 5.5)]), cs)
    bars = [cr for cr in straight if cr.corridor in (left.id, right.id)]
    assert [cr.corridor for cr in bars] == [left.id, right.id]
    assert all(cr.direction == FORWARD for cr in bars)
    assert stem.id in {cr.corridor for cr in straight}


# ------------------------------------------------------------------------------------------ doors
ROOMS_WITH_DOOR = """type octile
height 5
width 11
map
.....@.....
.....@.....
...........
.....@.....
.....@.....
"""


def test_one_cell_door_is_a_corridor():
    world = movingai.parse_map_text(ROOMS_WITH_DOOR, 1.0)
    (c,) = detect_corridors(world, R)
    assert np.allclose(c.ends, ((5.0, 2.5), (6.0, 2.5)), atol=0.05)  # through the 1 m wall, left to right
    assert c.length == pytest.approx(1.0, abs=0.06)
    assert c.width == pytest.approx(1.0, abs=0.06)
    assert c.contains(5.5, 2.5)
    xmin, ymin, xmax, ymax = c.polygon.bounds
    assert xmin >= 4.95 and xmax <= 6.05 and ymin >= 1.95 and ymax <= 3.05  # a clean square, the door itself


def test_two_cell_opening_is_not_a_corridor():
    rows = ROOMS_WITH_DOOR.splitlines()
    rows[-2] = "..........."  # the door is now two cells wide
    world = movingai.parse_map_text("\n".join(rows) + "\n", 1.0)
    assert detect_corridors(world, R) == ()


def _door_cells(blocked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres (x, y) of the door cells: free cells whose left and right, or upper and lower, neighbours are
    both blocked (outside the map counts as blocked) while the other two are free -- a passage, not a dead-end
    notch in the map's border."""
    b = np.pad(blocked, 1, constant_values=True)
    free = ~b[1:-1, 1:-1]
    left, right, up, down = b[1:-1, :-2], b[1:-1, 2:], b[:-2, 1:-1], b[2:, 1:-1]
    door = free & ((left & right & ~up & ~down) | (up & down & ~left & ~right))
    rows, cols = np.nonzero(door)
    return cols + 0.5, (blocked.shape[0] - 1 - rows) + 0.5


def test_room_map_every_door_is_in_a_corridor():
    grid = movingai.load_map_grid(MOVINGAI / "room-32-32-4.map")
    cs = detect_corridors(movingai.grid_to_world(grid, 1.0), R)
    x, y = _door_cells(grid.blocked)
    assert x.size == 90
    inside = np.array([shapely.contains_xy(c.polygon, x, y) for c in cs])
    assert inside.any(axis=0).all(), list(zip(x[~inside.any(axis=0)], y[~inside.any(axis=0)]))
    assert (inside.sum(axis=1) == 1).all()  # one door each: a corridor per door
    for c in cs:  # and no arrow shapes: every door corridor is a 1 m square
        xmin, ymin, xmax, ymax = c.polygon.bounds
        assert xmax - xmin <= 1.1 and ymax - ymin <= 1.1


def test_movingai_warehouse_one_corridor_per_aisle_segment():
    world = movingai.load_map(MOVINGAI / "warehouse-10-20-10-2-1.map", 1.0)
    cs = detect_corridors(world, R)
    # 21 one-cell aisles cut by the 9 gaps between 10 shelves into 10 segments each, and 9 columns of gaps
    # cut by the aisles into 20 segments each
    assert len(cs) == 21 * 10 + 9 * 20
    for c in cs:
        (x0, y0), (x1, y1) = c.ends
        assert min(abs(x1 - x0), abs(y1 - y0)) < 0.05 and c.length < 11.5
        assert c.width == pytest.approx(1.0, abs=0.06)


def test_corridors_are_cached_exactly_and_a_damaged_entry_is_detected_again(tmp_path):
    """A fleet detects a map's corridors once: the cache gives exactly what detection gives (the same ids,
    centrelines to the last bit, junctions), under a key that changes with the robot; a damaged file is
    detected again and rewritten."""
    from voronav.world.corridors import corridor_key, scenario_corridors
    from voronav.world.scenario import movingai_scenario

    sc = movingai_scenario(FilePath(voronav.world.__file__).parent / "data" / "movingai" / "room-32-32-4.map",
                           agents=5)
    fresh = scenario_corridors(sc, use_cache=False)
    assert len(fresh) > 20
    cold = scenario_corridors(sc, cache_root=tmp_path)
    (entry,) = (tmp_path / "corridors").iterdir()
    warm = scenario_corridors(sc, cache_root=tmp_path)
    assert cold == fresh and warm == fresh
    assert [c.polygon.wkb for c in warm] == [c.polygon.wkb for c in fresh]
    entry.write_text('{"key": "' + entry.stem + '", "corridors": [{"id": 1}]}')  # damaged
    assert scenario_corridors(sc, cache_root=tmp_path) == fresh
    assert scenario_corridors(sc, cache_root=tmp_path) == fresh and "centreline" in entry.read_text()
    assert corridor_key(sc.world, 0.3, 0.05) != corridor_key(sc.world, 0.25, 0.05)
