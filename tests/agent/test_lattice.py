import numpy as np
import pytest
from shapely.geometry import box

from voronav.agent.lattice import build_lattice, lattice_key
from voronav.agent.primitives import NUM_HEADINGS, nearest_heading, primitive_set
from voronav.world.errors import PlanningError
from voronav.world.geometry import WorldMap

R, MARGIN = 0.3, 0.05


@pytest.fixture(scope="module")
def room():
    return WorldMap((0.0, 0.0, 8.0, 6.0), (box(3, 2, 5, 4),), name="room")


def test_cache_round_trip_is_memory_mapped_and_equal(room, tmp_path):
    prims = primitive_set()
    fresh = build_lattice(room, prims, R, MARGIN, use_cache=False)
    first = build_lattice(room, prims, R, MARGIN, cache_root=tmp_path)
    again = build_lattice(room, prims, R, MARGIN, cache_root=tmp_path)
    # mapped from the file (read-only; the mapping is the array's base), not read into this process
    assert isinstance(again.fwd_indices.base, np.memmap) and not again.fwd_indices.flags.writeable
    for name in ("valid", "fwd_indptr", "fwd_indices", "fwd_cost", "rev_indptr", "rev_indices", "rev_cost"):
        np.testing.assert_array_equal(getattr(fresh, name), getattr(again, name))
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert len(list((tmp_path / "lattice").iterdir())) == 1


def test_cache_key_depends_on_map_primitives_and_robot(room):
    prims = primitive_set()
    base = lattice_key(room, prims, R, MARGIN)
    assert base == lattice_key(room, prims, R, MARGIN)
    assert base != lattice_key(room, prims, 0.35, MARGIN)
    assert base != lattice_key(room, prims, R, 0.1)
    assert base != lattice_key(room, primitive_set(resolution=0.1), R, MARGIN)
    assert base != lattice_key(WorldMap((0.0, 0.0, 8.0, 6.0)), prims, R, MARGIN)


def test_damaged_cache_is_rebuilt(room, tmp_path):
    prims = primitive_set()
    lat = build_lattice(room, prims, R, MARGIN, cache_root=tmp_path)
    folder = tmp_path / "lattice" / lat.key
    (folder / "fwd_cost.npy").write_bytes(b"garbage")
    again = build_lattice(room, prims, R, MARGIN, cache_root=tmp_path)
    assert again.n_edges == lat.n_edges


def test_every_edge_is_collision_free_in_exact_geometry(room):
    lat = build_lattice(room, primitive_set(), R, MARGIN, use_cache=False)
    prims = lat.primitives.primitives
    src = np.repeat(np.arange(lat.n_states), np.diff(lat.fwd_indptr))
    assert src.size == lat.n_edges > 1000
    xs, ys = [], []
    for s, p in zip(src, lat.fwd_prim):
        x0, y0, _ = lat.state_pose(s)
        xs.append(x0 + prims[p].samples[:, 0])
        ys.append(y0 + prims[p].samples[:, 1])
    d = room.distance_to_obstacles(np.concatenate(xs), np.concatenate(ys))
    assert d.min() >= R  # the swept disk never touches the block or the walls


def test_edges_end_where_their_primitive_ends(env1_lattice):
    lat = env1_lattice
    rng = np.random.default_rng(0)
    prims = lat.primitives.primitives
    for e in rng.choice(lat.n_edges, 300, replace=False):
        s = np.searchsorted(lat.fwd_indptr, e, side="right") - 1
        t, p = lat.fwd_indices[e], prims[lat.fwd_prim[e]]
        ps, pt = lat.state_pose(s), lat.state_pose(t)
        np.testing.assert_allclose(pt[:2], ps[:2] + p.samples[-1, :2], atol=1e-9)
        assert lat.state_cell(s)[2] == p.start_heading and lat.state_cell(t)[2] == p.end_heading
        assert lat.fwd_cost[e] == pytest.approx(p.cost)


def test_reverse_adjacency_mirrors_forward(room):
    lat = build_lattice(room, primitive_set(), R, MARGIN, use_cache=False)
    fwd = {(int(s), int(t)) for s, t in zip(np.repeat(np.arange(lat.n_states), np.diff(lat.fwd_indptr)),
                                            lat.fwd_indices)}
    rev = {(int(s), int(t)) for t, s in zip(np.repeat(np.arange(lat.n_states), np.diff(lat.rev_indptr)),
                                            lat.rev_indices)}
    assert fwd == rev


def test_nearest_state(room):
    lat = build_lattice(room, primitive_set(), R, MARGIN, use_cache=False)
    s = lat.nearest_state(1.02, 1.1, 0.05)
    np.testing.assert_allclose(lat.state_pose(s), [1.0, 1.0, 0.0])
    s = lat.nearest_state(2.9, 3.0, np.pi / 2)  # too close to the block: the nearest free point instead
    x, y, th = lat.state_pose(s)
    assert lat.valid[s] and room.distance_to_obstacles(x, y) >= R + MARGIN
    assert th == pytest.approx(np.pi / 2) and abs(x - 2.9) <= 0.5
    with pytest.raises(PlanningError):
        lat.nearest_state(4.0, 3.0, 0.0, search_radius=0.3)  # inside the block
    assert lat.state_cell(lat.state_index(3, 2, 5)) == (3, 2, 5)
    assert lat.n_states == lat.nx * lat.ny * NUM_HEADINGS


def test_nearest_state_takes_the_searchs_answer(room):
    """The shortcut (the nearest point, when valid and not at a half-way tie) gives what the search over the
    window gives, on random poses and on poses at exact half-way ties and near obstacles."""
    lat = build_lattice(room, primitive_set(), R, MARGIN, use_cache=False)
    rng = np.random.default_rng(3)
    xmin, ymin, xmax, ymax = room.bounds
    res = lat.resolution
    poses = [(rng.uniform(xmin, xmax), rng.uniform(ymin, ymax), rng.uniform(-4, 4)) for _ in range(300)]
    poses += [(xmin + (rng.integers(0, lat.nx) + 0.5) * res, ymin + rng.integers(0, lat.ny) * res, 0.3)
              for _ in range(100)]
    checked = 0
    for x, y, th in poses:
        try:
            want = lat._nearest_by_search(x, y, nearest_heading(th), 1.0)
        except PlanningError:
            with pytest.raises(PlanningError):
                lat.nearest_state(x, y, th)
            continue
        assert lat.nearest_state(x, y, th) == want
        checked += 1
    assert checked > 300
