import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from voronav.agent.planner import Planner
from voronav.world.corridors import detect_corridors
from voronav.world.environments import builtin_map, rows_agents
from voronav.world.errors import PlanningError

R = 0.3
R_MIN = 0.5


def _check_path(world, path, goal):
    steps = np.hypot(np.diff(path.x), np.diff(path.y))
    assert steps.max() <= 0.05 + 1e-9  # continuous: no gaps between samples
    assert np.all(np.diff(path.t) >= -1e-12) and np.all(np.diff(path.s) >= -1e-12)
    np.testing.assert_allclose(path.s[1:] - path.s[:-1], steps, atol=1e-9)
    moving = steps > 1e-9
    curvature = np.abs(np.diff(path.theta))[moving] / steps[moving]
    assert curvature.max() <= 1 / R_MIN * (1 + 1e-3)
    assert np.abs(np.diff(path.theta)).max() <= 0.3  # no jumps in heading either
    assert world.distance_to_obstacles(path.x, path.y).min() >= R  # collision-free
    assert np.hypot(path.x[-1] - goal[0], path.y[-1] - goal[1]) <= 0.3 + 1e-9


@pytest.mark.parametrize("env", ["env1", "env2"])
def test_paths_are_collision_free_continuous_and_within_curvature(env, request):
    lat = request.getfixturevalue(f"{env}_lattice")
    world = builtin_map(env)
    planner = Planner(lat)
    for start, goal in rows_agents(world, 10, 4.0):
        ctg = planner.cost_to_go(goal[:2], tolerance=0.3)
        s = lat.nearest_state(*start)
        path = planner.extract_path(s, ctg)
        _check_path(world, path, goal)
        assert path.duration == pytest.approx(ctg.cost[s])
        assert path.states[0] == s and ctg.cost[path.states[-1]] == 0.0


def test_bellman_successor_costs(env1_lattice):
    planner = Planner(env1_lattice)
    ctg = planner.cost_to_go((12.0, 2.0))
    rng = np.random.default_rng(1)
    finite = np.flatnonzero(np.isfinite(ctg.cost) & (ctg.cost > 0))
    for s in rng.choice(finite, 200, replace=False):
        targets, costs = planner.successor_costs(int(s), ctg)
        assert costs.min() == pytest.approx(ctg.cost[s])  # cost-to-go is the best successor's
        nxt = ctg.next_state[s]
        assert nxt in targets
        via = planner.path_through(int(s), int(targets[np.argmax(costs)]), ctg) if np.isfinite(costs.max()) else None
        if via is not None:
            assert via.duration == pytest.approx(costs.max())


def test_a_candidates_timed_positions_are_its_paths_to_the_last_bit(env1_lattice):
    """Congestion replanning scores candidates by their (x, y, t) alone (timed_xy_from_states, and
    timed_xy_of_many for all of a replan's candidates at once): exactly the path's values, for sequences of every
    length down to a single state."""
    planner = Planner(env1_lattice)
    ctg = planner.cost_to_go((12.0, 2.0))
    rng = np.random.default_rng(2)
    finite = np.flatnonzero(np.isfinite(ctg.cost))
    seqs = [planner.state_sequence(int(s), ctg, max_steps=int(rng.integers(0, 20)))
            for s in rng.choice(finite, 200, replace=False)]
    assert min(map(len, seqs)) == 1
    paths = [planner.path_from_states(seq) for seq in seqs]
    for seq, path in zip(seqs, paths):
        x, y, t = planner.timed_xy_from_states(seq)
        assert np.array_equal(x, path.x) and np.array_equal(y, path.y) and np.array_equal(t, path.t)
    for (x, y, t), path in zip(planner.timed_xy_of_many(seqs[:7]) + planner.timed_xy_of_many(seqs[7:]), paths,
                               strict=True):
        assert np.array_equal(x, path.x) and np.array_equal(y, path.y) and np.array_equal(t, path.t)
    assert planner.timed_xy_of_many([]) == []


def test_a_fields_one_byte_hops_decode_to_the_searchs_next_states(env1_lattice):
    """Fields keep the next state as which edge it takes (a byte): decoded, every state's next state is the
    backward Dijkstra's predecessor, and next_of walks the same chain; a next state that is no successor is
    refused."""
    from scipy.sparse.csgraph import dijkstra

    from voronav.agent.planner import NO_NEXT, encode_hops

    planner = Planner(env1_lattice)
    ctg = planner.cost_to_go((12.0, 2.0))
    _, pred, _ = dijkstra(env1_lattice.reverse_graph, directed=True, indices=ctg.goal_states, min_only=True,
                          return_predecessors=True)
    assert np.array_equal(ctg.next_state, np.where(pred >= 0, pred, NO_NEXT)) and ctg.hop.dtype == np.uint8
    for s in np.random.default_rng(3).choice(env1_lattice.n_states, 500, replace=False):
        assert ctg.next_of(int(s)) == (int(pred[s]) if pred[s] >= 0 else NO_NEXT)
    s = int(np.flatnonzero(pred >= 0)[0])
    with pytest.raises(ValueError, match="not one of its successors"):
        encode_hops(env1_lattice.fwd_indptr, env1_lattice.fwd_indices, np.array([s]), np.array([s]))


def test_blocked_corridors_reroute_and_can_disconnect(env1_lattice):
    world = builtin_map("env1")
    corridors = detect_corridors(world, R)
    planner = Planner(env1_lattice)
    start = env1_lattice.nearest_state(12.0, 40.0, -np.pi / 2)
    free = planner.extract_path(start, planner.cost_to_go((12.0, 2.0)))
    used = [c for c in corridors if any(c.contains(x, y) for x, y in zip(free.x[::5], free.y[::5]))]
    assert len(used) == 1
    blocked = (used[0].polygon,)
    ctg = planner.cost_to_go((12.0, 2.0), blocked=blocked)
    detour = planner.extract_path(start, ctg)
    assert not any(used[0].contains(x, y) for x, y in zip(detour.x, detour.y))
    assert detour.duration > free.duration
    everything = tuple(c.polygon for c in corridors)
    cut = planner.cost_to_go((12.0, 2.0), blocked=everything)
    assert not np.isfinite(cut.cost[start])
    with pytest.raises(PlanningError, match="unreachable"):
        planner.extract_path(start, cut)


def test_goal_off_lattice_is_an_error(env1_lattice):
    with pytest.raises(PlanningError, match="not on a free lattice point"):
        Planner(env1_lattice).cost_to_go((3.4, 21.0))  # inside the shelving
    with pytest.raises(PlanningError):
        Planner(env1_lattice).cost_to_go((100.0, 2.0))


TABLE_ROWS = [("env1", 4.0, n) for n in (5, 10, 20, 30)] + [("env1", 2.0, n) for n in (20, 40, 60)] + \
    [("env2", 4.0, n) for n in (5, 10, 20)] + [("env2", 2.0, n) for n in (20, 40)]


@pytest.mark.slow
def test_builtin_environments_are_calibrated_to_the_papers_path_lengths(env1_lattice, env2_lattice):
    # the paper's "AD* Planner" column: independent paths average 37-41 m on every row of Table I
    lattices = {"env1": env1_lattice, "env2": env2_lattice}
    planners = {env: Planner(lat, cache_size=512) for env, lat in lattices.items()}
    for env, spacing, n in TABLE_ROWS:
        lat, planner = lattices[env], planners[env]
        lengths = []
        for start, goal in rows_agents(builtin_map(env), n, spacing):
            path = planner.extract_path(lat.nearest_state(*start), planner.cost_to_go(goal[:2], tolerance=0.3))
            lengths.append(path.length)
        assert 37.0 <= np.mean(lengths) <= 41.0, (env, spacing, n, np.mean(lengths))


def _same_field(lattice, got, want, mask):
    """``got`` is an optimal field of the graph ``want`` was computed on: same reachability, costs equal to
    float32 rounding, and every next state an edge whose cost plus the next state's cost is the state's cost."""
    fin = np.isfinite(want.cost)
    np.testing.assert_array_equal(np.isfinite(got.cost), fin)
    np.testing.assert_allclose(got.cost[fin], want.cost[fin], rtol=1e-6, atol=1e-5)
    s = np.flatnonzero(fin & (got.next_state >= 0))
    nxt = got.next_state[s]
    assert not mask[nxt].any() and not mask[s].any()
    a, b = lattice.fwd_indptr[s], lattice.fwd_indptr[s + 1]
    for si, ai, bi, ni in zip(s[::97], a[::97], b[::97], nxt[::97]):
        edge = np.flatnonzero(lattice.fwd_indices[ai:bi] == ni)
        assert edge.size, f"state {si}: next state {ni} is not a successor"
        step = lattice.fwd_cost[ai:bi][edge].min()
        assert got.cost[si] == pytest.approx(step + got.cost[ni], rel=1e-6, abs=1e-5)
    # only goal states (and unreachable ones) have no next state
    assert set(np.flatnonzero(fin & (got.next_state < 0))) <= set(want.goal_states.tolist())


@pytest.mark.parametrize("seed", range(4))
def test_repaired_field_equals_a_fresh_dijkstra(env1_lattice, seed):
    """A field repaired around blocked corridors and disks (what Case 3 denials, yields and parked robots block)
    is exactly the optimal field of the lattice with those states removed, for random goals and blocked sets."""
    from shapely.geometry import Point

    rng = np.random.default_rng(seed)
    corridors = detect_corridors(builtin_map("env1"), R)
    planner = Planner(env1_lattice)
    free = np.flatnonzero(env1_lattice.valid)
    goal = tuple(env1_lattice.state_pose(rng.choice(free))[:2])
    lasting = tuple(corridors[i].polygon for i in rng.choice(len(corridors), rng.integers(1, 3), replace=False))
    changing = tuple(Point(xy).buffer(rng.uniform(0.2, 0.8))
                     for xy in env1_lattice.state_pose(rng.choice(free, rng.integers(1, 4)))[:, :2])
    for blocked, then in ((lasting, ()), (lasting, changing), ((), changing)):
        repaired = planner.cost_to_go(goal, blocked=blocked, then=then)
        fresh = planner.fresh_cost_to_go(goal, blocked=blocked + then)
        _same_field(env1_lattice, repaired, fresh, planner.blocked_states(blocked + then))
    # the unblocked field outlives the shared cache's evictions (every repair starts from it)
    base = planner.cost_to_go(goal)
    for _ in range(20):
        planner._cache.put(("filler", _), base)
    assert planner.cost_to_go(goal) is base
    # the two stages are cached apart from a one-stage field of the same obstacles
    assert planner.cost_to_go(goal, blocked=lasting + changing) is not planner.cost_to_go(goal, lasting, then=changing)


@pytest.mark.parametrize("seed", range(3))
def test_the_repairs_walk_is_the_breadth_first_order_of_the_dijkstra_tree(env1_lattice, seed):
    """The states a repair searches again, walked along the lattice's reverse edges, come in exactly the order
    of a breadth-first search of the field's Dijkstra tree from the blocked states (the order the repair
    searched them in before; a repaired field's tie-breaks, and so every run, depend on it)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import breadth_first_order
    from shapely.geometry import Point

    rng = np.random.default_rng(seed)
    planner = Planner(env1_lattice)
    free = np.flatnonzero(env1_lattice.valid)
    goal = tuple(env1_lattice.state_pose(rng.choice(free))[:2])
    base = planner.cost_to_go(goal)
    n = env1_lattice.n_states
    nxt = base.next_state
    child = np.flatnonzero(nxt >= 0)
    order = np.argsort(nxt[child], kind="stable")
    indptr = np.concatenate([[0], np.cumsum(np.bincount(nxt[child], minlength=n))])
    corridors = detect_corridors(builtin_map("env1"), R)
    for geoms in ((corridors[seed % len(corridors)].polygon,),
                  tuple(Point(*xy).buffer(0.6) for xy in env1_lattice.state_pose(rng.choice(free, 4))[:, :2])):
        mask = planner.blocked_states(geoms)
        seeds = np.flatnonzero(mask & np.isfinite(base.cost))
        walk = csr_matrix((np.ones(child.size + seeds.size), np.concatenate([child[order], seeds]),
                           np.concatenate([indptr, [indptr[-1] + seeds.size]])), shape=(n + 1, n + 1))
        want = breadth_first_order(walk, n, directed=True, return_predecessors=False)[1:]
        got = planner._subtrees(base, seeds, mask)
        assert seeds.size and want.size > seeds.size
        np.testing.assert_array_equal(got, want)


def test_the_sequences_from_many_starts_are_each_starts_own(env1_lattice):
    """state_sequences (a replan's successors all at once) gives each start's state_sequence: the same states,
    ending at the goal or after max_steps, whichever comes first; and refuses a start that cannot reach the
    goal as state_sequence does."""
    planner = Planner(env1_lattice)
    ctg = planner.cost_to_go((12.0, 2.0))
    rng = np.random.default_rng(5)
    finite = np.flatnonzero(np.isfinite(ctg.cost))
    near_goal = finite[np.argsort(ctg.cost[finite])[:20]]  # goal states and states a few steps from them
    starts = np.concatenate([near_goal, rng.choice(finite, 40, replace=False)])
    for steps in (0, 1, 14, 400):
        want = [planner.state_sequence(int(s), ctg, max_steps=steps) for s in starts]
        assert planner.state_sequences(starts, ctg, steps) == want
    assert any(len(q) == 1 for q in want) and max(map(len, want)) > 15  # some end at the goal, some go on
    assert planner.state_sequences(np.zeros(0, np.int64), ctg, 14) == []
    unreachable = np.flatnonzero(~np.isfinite(ctg.cost))[:1]
    with pytest.raises(PlanningError, match="unreachable"):
        planner.state_sequences(np.concatenate([starts[:3], unreachable]), ctg, 14)


def test_the_repairs_compiled_loops_are_built():
    """An installed voronav runs the repair's loops compiled (agent/_repair.pyx, built by `pip install`); only a
    source tree that was never built falls back to the numpy code."""
    from voronav.agent import planner as planner_module

    assert planner_module.COMPILED_REPAIR, "voronav.agent._repair is not built: run `pip install -e .`"


@pytest.mark.parametrize("seed", range(3))
def test_the_compiled_repair_is_the_numpy_repair_to_the_last_bit(env1_lattice, seed, monkeypatch):
    """Each compiled loop gives exactly the numpy code's arrays (the subtree walk's order, the search's graph,
    the hops; the bucket search, scipy's Dijkstra on that graph), so a repaired field, and every run, is the
    same whichever code made it."""
    from shapely.geometry import Point

    from voronav.agent import planner as planner_module
    from voronav.agent.planner import encode_hops

    rng = np.random.default_rng(seed)
    planner = Planner(env1_lattice, cache_size=1)
    lat = env1_lattice
    free = np.flatnonzero(lat.valid)
    goal = tuple(lat.state_pose(rng.choice(free))[:2])
    corridors = detect_corridors(builtin_map("env1"), R)
    cases = [tuple(Point(*xy).buffer(rng.uniform(0.2, 0.9)) for xy in lat.state_pose(rng.choice(free, 3))[:, :2]),
             (corridors[seed % len(corridors)].polygon,)]
    base = planner.cost_to_go(goal)
    for geoms in cases:
        mask = planner.blocked_states(geoms)
        seeds = np.flatnonzero(mask & np.isfinite(base.cost))
        fast = planner.repair(base, mask)
        walk = planner._subtrees(base, seeds, mask)
        cost = base.cost.copy()
        cost[walk] = np.inf
        redo = walk[~mask[walk]]
        graph = planner_module._compiled.search_graph(lat.rev_indptr, lat.rev_indices, lat.rev_cost, lat.fwd_indptr,
                                                      lat.fwd_indices, redo, cost, mask.view(np.uint8),
                                                      planner._OFFSET)
        with monkeypatch.context() as m:
            m.setattr(planner_module, "_compiled", None)
            slow = planner.repair(base, mask)
            slow_walk = planner._subtrees(base, seeds, mask)
            slow_hops = encode_hops(lat.fwd_indptr, lat.fwd_indices, redo, base.next_state[redo])
        slow_graph = planner._search_graph_numpy(redo, cost, np.isfinite(cost) & ~mask)
        assert redo.size > 100 and np.array_equal(walk, slow_walk) and walk.dtype == slow_walk.dtype
        for a, b in zip(graph, slow_graph):
            assert a.dtype == b.dtype and np.array_equal(a, b)
        np.testing.assert_array_equal(encode_hops(lat.fwd_indptr, lat.fwd_indices, redo, base.next_state[redo]),
                                      slow_hops)
        assert np.array_equal(fast.cost, slow.cost) and np.array_equal(fast.hop, slow.hop)
        assert np.count_nonzero(fast.cost != base.cost) > 0  # the blocked states moved the field
        # the bucket search is scipy's Dijkstra on that graph, its predecessors too (what the repair ran before)
        data, cols, indptr, nodes = graph
        n_g = nodes.size + 1
        dist, pred = dijkstra(csr_matrix((data, cols, indptr), shape=(n_g, n_g)), indices=n_g - 1,
                              return_predecessors=True)
        reach = np.isfinite(dist[:redo.size])
        cost_b = cost.copy()  # as the graph was gathered from
        got, nxt = planner_module._compiled.search(
            lat.rev_indptr, lat.rev_indices, lat.rev_cost, lat.fwd_indptr, lat.fwd_indices,
            np.ascontiguousarray(redo, np.int64), cost_b, mask.view(np.uint8), planner._OFFSET,
            *lat.edge_cost_range)
        assert np.array_equal(got, redo[reach]) and np.array_equal(nxt, nodes[pred[:redo.size][reach]])
        assert np.array_equal(cost_b[got], (dist[:redo.size][reach] - planner._OFFSET).astype(np.float32))
        unreached = np.ones(lat.n_states, bool)
        unreached[got] = False
        # its marks in the costs are all undone, to the bit (a seed of cost 0 was marked -0)
        assert np.array_equal(cost_b[unreached].view(np.uint32), cost[unreached].view(np.uint32))
        # buckets wider than the lightest edge cannot hold the search: it says so rather than give a wrong field,
        # and leaves the costs as they were
        cost_w = cost.copy()
        assert planner_module._compiled.search(
            lat.rev_indptr, lat.rev_indices, lat.rev_cost, lat.fwd_indptr, lat.fwd_indices,
            np.ascontiguousarray(redo, np.int64), cost_w, mask.view(np.uint8), planner._OFFSET,
            4 * lat.edge_cost_range[1], lat.edge_cost_range[1]) is None
        assert np.array_equal(cost_w.view(np.uint32), cost.view(np.uint32))
    # a next state that is not a successor: the same error from both
    s = int(free[0])
    with pytest.raises(ValueError, match=f"state {s}'s next state is not one of its successors"):
        encode_hops(lat.fwd_indptr, lat.fwd_indices, np.array([s]), np.array([s]))


@pytest.mark.parametrize("seed", range(3))
def test_a_predecessor_is_the_nearest_of_those_its_distance_comes_through_then_the_last(seed):
    """The rule the repair's search picks a state's next state by (``_first_popped``: of the nodes its best
    distance comes through, the nearest, then the one numbered last) is scipy's Dijkstra's own, on graphs full
    of ties (few distinct weights, rows in no order): so the repair's ties go as they did when scipy searched."""
    from voronav.agent.planner import _first_popped

    rng = np.random.default_rng(seed)
    for _ in range(200):
        n = int(rng.integers(3, 40))
        edges = {(int(a), int(b)): float(rng.choice([0.1, 0.2, 0.3, 0.5, 1.0, 1.5]))
                 for a, b in zip(rng.integers(0, n, 4 * n), rng.integers(0, n, 4 * n)) if a != b}
        tail = np.array([e[0] for e in edges])
        order = np.lexsort((rng.random(tail.size), tail))  # each row's columns shuffled
        tail, head = tail[order], np.array([e[1] for e in edges])[order]
        w = np.array(list(edges.values()))[order]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(tail, minlength=n))])
        src = int(rng.integers(0, n))
        dist, pred = dijkstra(csr_matrix((w, head.astype(np.int32), indptr), shape=(n, n)), indices=src,
                              return_predecessors=True)
        mine = _first_popped(dist, w, head, indptr, n)
        reach = np.isfinite(dist) & (np.arange(n) != src)
        assert np.array_equal(mine[reach], pred[reach])
