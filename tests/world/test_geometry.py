import math

import numpy as np
import pytest
import shapely
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import Point, Polygon, box

from voronav.world.errors import ScenarioError
from voronav.world.geometry import WorldMap, _inside, polygon_from_coords


@pytest.fixture()
def square_room():
    # 10 x 10 room with a 2 x 2 block in the middle
    return WorldMap((0.0, 0.0, 10.0, 10.0), (box(4, 4, 6, 6),))


def test_exact_distance_on_known_shapes(square_room):
    d = square_room.distance_to_obstacles([1.5, 5.0, 2.0, 5.0, 3.0], [5.0, 8.0, 2.0, 5.0, 3.0])
    # (1.5,5): left wall 1.5; (5,8): block top 2, top wall 2; (2,2): walls 2, block corner 2.83;
    # (5,5): inside the block; (3,3): block corner at sqrt(2)
    np.testing.assert_allclose(d, [1.5, 2.0, 2.0, 0.0, math.sqrt(2)], atol=1e-9)


@pytest.mark.parametrize("res", [0.05, 0.1])
def test_raster_clearance_matches_known_answers(res):
    disk = Point(5, 5).buffer(1.5, 256)
    world = WorldMap((0.0, 0.0, 10.0, 10.0), (disk,))
    grid = world.rasterize(res)
    xs, ys = grid.cell_centres()
    truth = np.minimum.reduce([np.hypot(xs - 5, ys - 5) - 1.5, xs, ys, 10 - xs, 10 - ys])
    free = truth > res
    err = np.abs(grid.clearance[free] - truth[free])
    assert err.max() <= res, err.max()
    assert np.all(grid.clearance[truth < -res] == 0)
    # bilinear lookup between cell centres stays within a cell of the truth too
    px = np.array([2.0, 8.3, 5.0, 0.4])
    py = np.array([5.0, 5.0, 9.1, 0.7])
    exact = world.distance_to_obstacles(px, py)
    assert np.all(np.abs(grid.lookup(px, py) - exact) <= 1.5 * res)


@settings(max_examples=300)
@given(st.floats(-1.0, 11.0), st.floats(-1.0, 11.0), st.sampled_from([0.05, 0.1, 0.25]))
def test_the_one_point_lookup_is_the_array_lookup_to_the_last_bit(x, y, res):
    """``at`` is what the controller asks several times a tick; it must give exactly ``lookup``'s value (runs
    are compared bit for bit across code versions), inside, on the edges and outside the grid."""
    grid = WorldMap((0.0, 0.0, 10.0, 10.0), (box(4, 4, 6, 6), Point(2, 7).buffer(0.7))).rasterize(res)
    assert grid.at(x, y) == float(grid.lookup(x, y))
    cx, cy = grid.origin[0] + 0.5 * res, grid.origin[1] + 0.5 * res  # a cell centre and the grid's corner
    for px, py in ((cx, cy), grid.origin, (10.0, 10.0), (x, 10.0 + 0.5 * res)):
        assert grid.at(px, py) == float(grid.lookup(px, py))


def test_collision_queries(square_room):
    assert square_room.point_in_collision(5.0, 5.0)
    assert square_room.point_in_collision(-0.1, 5.0)
    assert not square_room.point_in_collision(2.0, 2.0)
    assert square_room.disk_in_collision(3.8, 5.0, 0.3)
    assert not square_room.disk_in_collision(3.6, 5.0, 0.3)
    assert square_room.disk_in_collision(0.2, 5.0, 0.3)  # leaves the bounds
    assert square_room.segment_in_collision((2, 5), (8, 5))  # through the block
    assert not square_room.segment_in_collision((2, 2), (8, 2), radius=0.3)
    assert square_room.segment_in_collision((2, 3.8), (8, 3.8), radius=0.3)  # grazes the block
    assert square_room.segment_in_collision((5, 9), (5, 11))  # leaves the bounds


def test_bad_geometry_is_rejected():
    with pytest.raises(ScenarioError, match="bounds"):
        WorldMap((0.0, 0.0, -1.0, 5.0))
    with pytest.raises(ScenarioError, match="self-intersecting"):
        polygon_from_coords([[0, 0], [1, 1], [1, 0], [0, 1]], key="map.obstacles[0]")
    with pytest.raises(ScenarioError, match="at least 3"):
        polygon_from_coords([[0, 0], [1, 1]], key="map.obstacles[0]")


def test_digest_is_stable_and_sensitive(square_room):
    same = WorldMap((0.0, 0.0, 10.0, 10.0), (box(4, 4, 6, 6),))
    other = WorldMap((0.0, 0.0, 10.0, 10.0), (box(4, 4, 6, 6.5),))
    assert square_room.digest() == same.digest() != other.digest()


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 8), st.integers(0, 8)), min_size=3, max_size=9),
       st.lists(st.tuples(st.integers(0, 8), st.integers(0, 8)), min_size=0, max_size=4))
def test_scan_line_fill_is_contains_xy_on_and_off_the_boundary(ring, hole):
    # Vertices on a grid of half-metres and points on a quarter-metre grid: many points lie exactly on edges and
    # vertices, where the fill must say "outside" just as shapely does.
    poly = Polygon([(x * 0.5, y * 0.5) for x, y in ring])
    if not poly.is_valid or poly.area == 0:
        poly = poly.convex_hull
    assume(isinstance(poly, Polygon) and poly.area > 0)
    if len(hole) >= 3:
        cut = Polygon([(x * 0.5, y * 0.5) for x, y in hole]).convex_hull
        if isinstance(cut, Polygon) and cut.area > 0 and poly.contains(cut.buffer(0.01)):
            poly = Polygon(poly.exterior.coords, [cut.exterior.coords])
    xs = np.arange(-0.25, 4.5, 0.25)
    ys = np.arange(-0.5, 4.5, 0.125)
    cx, cy = np.meshgrid(xs, ys)
    np.testing.assert_array_equal(_inside(poly, xs, ys), shapely.contains_xy(poly, cx, cy))
