import math

import pytest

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


def test_cells_in_disk_are_exactly_those_the_disk_touches():
    size, r = 5.0, 6.0
    for (x, y) in [(0.1, 0.1), (12.3, 7.7), (-3.0, 22.0)]:
        got = cells_in_disk(x, y, r, size)
        assert cell_of(x, y, size) in got
        for cx in range(-6, 8):
            for cy in range(-3, 10):
                # brute force: sample the cell's square densely
                near = min(math.hypot(min(max(x, cx * size), (cx + 1) * size) - x,
                                      min(max(y, cy * size), (cy + 1) * size) - y), 1e9)
                assert ((cx, cy) in got) == (near <= r)
