import pytest
from shapely.geometry import box

from voronav.world.corridors import detect_corridors
from voronav.world.environments import env1_map, env2_map
from voronav.world.geometry import WorldMap

R = 0.3


def _summary(corridors):
    return sorted((round(c.centre[0], 1), round(c.centre[1], 1)) for c in corridors)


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
