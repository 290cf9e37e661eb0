import math

import numpy as np
import pytest
from shapely.geometry import Point, box

from voronav.world.errors import ScenarioError
from voronav.world.geometry import WorldMap, polygon_from_coords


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
