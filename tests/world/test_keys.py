
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from voronav.world.keys import KeyExprError, Keys, cell_of, cells_in_disk, check_run_id


def test_keys_live_under_the_run():
    k = Keys("demo-1")
    keys = [k.tick(3), k.step(3), k.cell(-1, 2), k.scenario, k.progress, k.result, k.reservation, k.corridor(4),
            k.alive_agent(3), k.alive_world, k.alive_service]
    assert all(key.startswith("voronav/demo-1/") for key in keys)
    assert len(set(keys)) == len(keys)
    assert k.robot_of(k.step(12)) == 12 and k.robot_of(k.alive_agent(7)) == 7
    assert k.corridor_of(k.corridor(4)) == 4


@pytest.mark.parametrize("bad", ["", "a/b", "has space", "*", "x" * 65, "-lead", None])
def test_bad_run_ids_are_rejected(bad):
    with pytest.raises(KeyExprError, match="run id"):
        check_run_id(bad)


def test_robot_of_a_key_without_one():
    with pytest.raises(KeyExprError, match="no robot id"):
        Keys("r").robot_of("voronav/r/world/progress")


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-30, 30), y=st.floats(-30, 30), r=st.floats(0.1, 15), size=st.sampled_from([2.0, 5.0, 12.0]))
def test_cells_in_disk_are_exactly_those_the_disk_touches(x, y, r, size):
    """Brute force, independent of the formula: a grid of points over each cell near the disk (cells are
    half-open, [c·size, (c+1)·size), as ``cell_of`` assigns points; 2 cm apart at most); a cell with a point
    inside the disk must be listed, and a listed cell must have a point within a grid step of the disk."""
    got = cells_in_disk(x, y, r, size)
    assert cell_of(x, y, size) in got
    n = int(np.ceil(size / 0.02)) + 1
    lo_x, hi_x = int(np.floor((x - r) / size)) - 1, int(np.floor((x + r) / size)) + 1
    lo_y, hi_y = int(np.floor((y - r) / size)) - 1, int(np.floor((y + r) / size)) + 1
    step = size / n
    for cx in range(lo_x, hi_x + 1):
        xs = np.linspace(cx * size, (cx + 1) * size, n, endpoint=False)
        for cy in range(lo_y, hi_y + 1):
            ys = np.linspace(cy * size, (cy + 1) * size, n, endpoint=False)
            # the nearest grid point of this cell to the centre: per axis, the clipped coordinate, rounded
            px = xs[np.argmin(np.abs(xs - x))]
            py = ys[np.argmin(np.abs(ys - y))]
            near = float(np.hypot(px - x, py - y))
            if near <= r:
                assert (cx, cy) in got, (cx, cy)
            if (cx, cy) in got:
                assert near <= r + step * 1.5, (cx, cy, near, r)
    assert all(lo_x <= cx <= hi_x and lo_y <= cy <= hi_y for cx, cy in got)
