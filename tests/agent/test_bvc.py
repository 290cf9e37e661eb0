import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import Point

from voronav.agent.bvc import (
    HalfPlanes,
    buffered_voronoi_cell,
    cell_polygon,
    furthest_inside_along_path,
    max_step_inside,
    paper_printed_cell,
)


# ----------------------------------------------------------------------------------------------- hand cases
def test_two_equal_robots_plane_at_midpoint_minus_radius():
    cell = buffered_voronoi_cell([0.0, 0.0], 0.5, np.array([[4.0, 0.0]]), [0.5])
    np.testing.assert_allclose(cell.normals, [[1.0, 0.0]])
    np.testing.assert_allclose(cell.offsets, [1.5])  # midpoint 2 minus R 0.5
    assert cell.contains(np.array([1.5, 7.0])) and not cell.contains(np.array([1.5 + 1e-9, 0.0]))
    assert cell.contains(np.array([0.0, 0.0]))


def test_unequal_radii_and_direction():
    # Neighbour up and to the right at distance 5; plane at (5 - 0.3 - 0.7) / 2 = 2 from p_i along the unit normal.
    p_i = np.array([1.0, 2.0])
    cell = buffered_voronoi_cell(p_i, 0.3, np.array([[4.0, 6.0]]), [0.7])
    n = np.array([0.6, 0.8])
    np.testing.assert_allclose(cell.normals[0], n)
    np.testing.assert_allclose(cell.offsets[0] - n @ p_i, 2.0)
    # The boundary point on the line of centres is exactly R_i + R_j from the matching point of j's cell.
    j_cell = buffered_voronoi_cell([4.0, 6.0], 0.7, np.array([p_i]), [0.3])
    b_i = p_i + 2.0 * n
    b_j = np.array([4.0, 6.0]) - 2.0 * n
    assert cell.contains(b_i, tol=1e-12) and j_cell.contains(b_j, tol=1e-12)
    assert np.linalg.norm(b_j - b_i) == pytest.approx(1.0)


def test_lag_buffer_shifts_the_plane_by_v_times_lag():
    v_max, lag = 1.5, 0.2
    base = buffered_voronoi_cell([0.0, 0.0], 0.5, np.array([[4.0, 0.0], [0.0, -3.0]]), [0.5, 0.5])
    lagged = buffered_voronoi_cell([0.0, 0.0], 0.5, np.array([[4.0, 0.0], [0.0, -3.0]]), [0.5, 0.5],
                                   lag_buffer=np.array([v_max * lag, 0.0]))
    np.testing.assert_allclose(base.offsets - lagged.offsets, [0.3, 0.0])
    scalar = buffered_voronoi_cell([0.0, 0.0], 0.5, np.array([[4.0, 0.0]]), [0.5], lag_buffer=0.3)
    np.testing.assert_allclose(scalar.offsets, [1.2])


def test_no_neighbours_is_the_whole_plane():
    cell = buffered_voronoi_cell([1.0, 1.0], 0.5, np.zeros((0, 2)), np.zeros(0))
    assert len(cell) == 0 and cell.contains(np.array([1e6, -1e6])) and cell.slack(np.array([0.0, 0.0])) == np.inf
    assert max_step_inside(cell, [1.0, 1.0], [1.0, 0.0], 3.0) == 3.0


def test_coincident_robots_get_opposite_deterministic_planes():
    p = np.array([2.0, 2.0])
    c1 = buffered_voronoi_cell(p, 0.3, np.array([p]), [0.5], self_id=1, neighbour_ids=[4])
    c4 = buffered_voronoi_cell(p, 0.5, np.array([p]), [0.3], self_id=4, neighbour_ids=[1])
    np.testing.assert_allclose(c1.normals, [[1.0, 0.0]])
    np.testing.assert_allclose(c4.normals, [[-1.0, 0.0]])
    np.testing.assert_allclose(c1.offsets - c1.normals @ p, [-0.4])
    assert not c1.contains(p) and not c4.contains(p)  # both must move out
    # Any two points of the two cells are R_i + R_j apart.
    assert (-c4.offsets[0]) - c1.offsets[0] == pytest.approx(0.8)


def test_paper_printed_sign_excludes_own_position():
    rng = np.random.default_rng(3)
    for _ in range(50):
        p_i = rng.uniform(-5, 5, 2)
        nbrs = p_i + rng.uniform(2, 6, (3, 1)) * np.stack([np.cos(a := rng.uniform(0, 6.3, 3)), np.sin(a)], 1)
        assert not paper_printed_cell(p_i, 0.5, nbrs).contains(p_i)  # as printed: never inside its own cell
        assert buffered_voronoi_cell(p_i, 0.5, nbrs, np.full(3, 0.5)).contains(p_i)  # corrected


def test_halfplanes_are_read_only_and_vectorized():
    cell = HalfPlanes(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([1.0, 2.0]))
    with pytest.raises(ValueError):
        cell.normals[0, 0] = 3.0
    pts = np.array([[0.0, 0.0], [1.5, 0.0], [0.0, 2.0]])
    np.testing.assert_array_equal(cell.contains(pts), [True, False, True])
    np.testing.assert_allclose(cell.slack(pts), [1.0, -0.5, 0.0])
    assert isinstance(cell.contains(pts[0]), bool)
    with pytest.raises(ValueError):
        HalfPlanes(np.zeros((2, 2)), np.zeros(3))


def test_max_step_inside_hand_cases():
    cell = HalfPlanes(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([1.0, 2.0]))  # x <= 1, y <= 2
    assert max_step_inside(cell, [0.0, 0.0], [1.0, 0.0], 5.0) == pytest.approx(1.0)
    assert max_step_inside(cell, [0.0, 0.0], [1.0, 0.0], 0.4) == pytest.approx(0.4)
    u = np.array([1.0, 1.0]) / np.sqrt(2)
    assert max_step_inside(cell, [0.0, 0.0], u, 5.0) == pytest.approx(np.sqrt(2))
    assert max_step_inside(cell, [0.0, 0.0], [-1.0, 0.0], 5.0) == 5.0  # moving away from every plane
    assert max_step_inside(cell, [1.5, 0.0], [-1.0, 0.0], 5.0) == 0.0  # start outside
    assert max_step_inside(cell, [1.0, 0.0], [1.0, 0.0], 5.0) == 0.0  # on the boundary, moving out


def test_furthest_inside_along_path_hand_cases():
    cell = HalfPlanes(np.array([[1.0, 0.0]]), np.array([2.0]))  # x <= 2
    xs = np.array([0.0, 1.0, 2.0, 3.0, 1.0, 0.0])
    ys = np.zeros(6)
    assert furthest_inside_along_path(cell, xs, ys, 0) == 2
    assert furthest_inside_along_path(cell, xs, ys, 2) == 2
    assert furthest_inside_along_path(cell, xs, ys, 3) == 3  # first sample already outside: do not advance
    assert furthest_inside_along_path(cell, xs, ys, 4) == 5  # inside to the end
    assert furthest_inside_along_path(cell, xs[:3], ys[:3], 0) == 2


def test_cell_polygon_matches_half_planes():
    rng = np.random.default_rng(7)
    bounds = (-10.0, -10.0, 10.0, 10.0)
    p_i = np.array([0.5, -0.5])
    nbrs = np.array([[3.0, 0.0], [-2.0, 2.0], [0.0, -3.0], [-2.5, -2.0]])
    cell = buffered_voronoi_cell(p_i, 0.4, nbrs, np.full(4, 0.4))
    poly = cell_polygon(cell, bounds)
    assert poly.area > 0 and poly.contains(Point(*p_i))
    pts = rng.uniform(-10, 10, (4000, 2))
    inside = cell.contains(pts)
    in_poly = np.array([poly.buffer(1e-9).contains(Point(*q)) for q in pts])
    near_edge = np.abs(cell.slack(pts)) < 1e-6
    assert np.array_equal(inside[~near_edge], in_poly[~near_edge])
    # max_radius bounds the drawing around the origin (circumscribed polygon: never inside the disk).
    small = cell_polygon(cell, bounds, max_radius=0.5)
    assert small.contains(Point(*p_i)) and small.area <= poly.area
    assert Point(*p_i).distance(small.exterior) <= 0.5 / np.cos(np.pi / 32) + 1e-9


def test_cell_polygon_empty_cases():
    cell = HalfPlanes(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([0.0, -1.0]))  # x <= 0 and x >= 1
    assert cell_polygon(cell, (-5, -5, 5, 5)).is_empty
    outside_bounds = HalfPlanes(np.array([[1.0, 0.0]]), np.array([-20.0]))
    assert cell_polygon(outside_bounds, (-5, -5, 5, 5)).is_empty
    with pytest.raises(ValueError):
        cell_polygon(HalfPlanes(np.array([[1.0, 0.0]]), np.array([1.0])), (-5, -5, 5, 5), max_radius=1.0)


def test_the_drawn_cells_clipping_is_built_compiled():
    """The installed package carries the compiled clipping loop (CI installs it; a source tree never built
    draws with numpy, the same polygons)."""
    from voronav.agent import bvc

    assert bvc._compiled is not None and hasattr(bvc._compiled, "clip_box")


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.floats(-6, 6), st.floats(-6, 6), st.floats(0.0, 0.6)), min_size=0, max_size=24),
       st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.booleans())
def test_the_compiled_cell_clipping_is_numpys(nbrs, x, y, ring):
    """agent/_repair.pyx's ``clip_box`` gives numpy's Sutherland-Hodgman polygon to the bit: the same vertices
    in the same order, and nothing left in the same cases."""
    from voronav.agent import bvc

    assume(bvc._compiled is not None)
    p = np.array([x, y])
    q = np.array([(a, b) for a, b, _ in nbrs]).reshape(-1, 2)
    keep = np.hypot(q[:, 0] - x, q[:, 1] - y) > 1e-3
    cell = buffered_voronoi_cell(p, 0.3, q[keep], np.array([r for _, _, r in nbrs])[keep])
    normals, offsets = cell.normals.reshape(-1, 2), cell.offsets.reshape(-1)
    if ring:  # the drawing's 32-gon around the robot, and planes that cut everything away
        ang = np.linspace(0.0, 2 * np.pi, 32, endpoint=False)
        normals = np.concatenate([normals, np.column_stack([np.cos(ang), np.sin(ang)])])
        offsets = np.concatenate([offsets, np.full(32, 0.2 + abs(x))])
    bounds = (x - 5.0, y - 5.0, x + 5.0, y + 5.0)
    fast = bvc._compiled.clip_box(np.ascontiguousarray(normals), np.ascontiguousarray(offsets), *bounds)
    slow = bvc._clip_box_numpy(normals, offsets, bounds)
    assert fast is not None
    assert (fast.shape[0] < 3) == (slow.shape[0] < 3)
    if slow.shape[0] >= 3:
        assert np.array_equal(fast, slow)


# ----------------------------------------------------------------------------------------------- properties
def _separated_robots(data, n_min: int, n_max: int, extent: float = 6.0):
    n = data.draw(st.integers(n_min, n_max), label="n")
    radii = np.array(data.draw(st.lists(st.floats(0.1, 0.8), min_size=n, max_size=n), label="radii"))
    pos = np.array(data.draw(st.lists(st.tuples(st.floats(-extent, extent), st.floats(-extent, extent)),
                                      min_size=n, max_size=n), label="positions"))
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    need = radii[:, None] + radii[None, :]
    off = ~np.eye(n, dtype=bool)
    assume(np.all(d[off] > need[off]))
    return pos, radii


def _cells(pos, radii):
    n = pos.shape[0]
    out = []
    for i in range(n):
        others = np.arange(n) != i
        out.append(buffered_voronoi_cell(pos[i], radii[i], pos[others], radii[others]))
    return out


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_own_position_is_inside_own_cell(data):
    pos, radii = _separated_robots(data, 2, 8)
    for i, cell in enumerate(_cells(pos, radii)):
        assert cell.contains(pos[i])
        assert cell_polygon(cell, (-20, -20, 20, 20)).buffer(1e-9).contains(Point(*pos[i]))


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_robots_moving_inside_their_cells_never_overlap(data):
    pos, radii = _separated_robots(data, 2, 6)
    seed = data.draw(st.integers(0, 2 ** 32 - 1), label="seed")
    rng = np.random.default_rng(seed)
    n = pos.shape[0]
    need = radii[:, None] + radii[None, :]
    off = ~np.eye(n, dtype=bool)
    for _ in range(6):
        cells = _cells(pos, radii)
        new = pos.copy()
        for i, cell in enumerate(cells):
            cand = pos[i] + rng.uniform(-3.0, 3.0, (64, 2))
            ok = cand[cell.contains(cand)]
            if ok.size and rng.random() < 0.9:  # sometimes a robot stays where it is
                new[i] = ok[rng.integers(ok.shape[0])]
        pos = new
        d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
        assert np.all(d[off] >= need[off] - 1e-9)


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_lag_buffer_keeps_robots_apart_with_stale_positions(data):
    """Each robot sees the others one tick late and everyone moves at most ``step`` per tick, so the buffer is step.

    bvc's docstring proves this safe for step <= (R_i + R_j)/4; half the robots pick the candidate closest to a
    neighbour, to push at the boundary.
    """
    pos, radii = _separated_robots(data, 2, 5, extent=3.0)
    n = pos.shape[0]
    need = radii[:, None] + radii[None, :]
    off = ~np.eye(n, dtype=bool)
    step = data.draw(st.floats(0.005, float(need[off].min()) / 4), label="step")
    seed = data.draw(st.integers(0, 2 ** 32 - 1), label="seed")
    rng = np.random.default_rng(seed)
    greedy = rng.random(n) < 0.5
    stale = pos.copy()
    for _ in range(10):
        new = pos.copy()
        for i in range(n):
            others = np.arange(n) != i
            cell = buffered_voronoi_cell(pos[i], radii[i], stale[others], radii[others], lag_buffer=step)
            ang = rng.uniform(0, 2 * np.pi, 64)
            cand = pos[i] + rng.uniform(0, step, (64, 1)) * np.stack([np.cos(ang), np.sin(ang)], 1)
            ok = cand[cell.contains(cand)]
            if not ok.size:
                continue
            if greedy[i]:
                gap = np.linalg.norm(ok[:, None, :] - pos[others][None], axis=2) - radii[others][None]
                new[i] = ok[np.argmin(gap.min(axis=1))]
            else:
                new[i] = ok[rng.integers(ok.shape[0])]
        stale, pos = pos, new
        d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
        assert np.all(d[off] >= need[off] - 1e-9)
