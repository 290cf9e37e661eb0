"""The field cache keeps repaired fields as their changes to the unblocked field and gives back the very arrays."""

from __future__ import annotations

import gc

import numpy as np

from voronav.agent.planner import FieldCache, Planner
from voronav.world.corridors import detect_corridors
from voronav.world.environments import builtin_map

GOAL = (12.0, 2.0)


def _bits(field) -> tuple[bytes, bytes]:
    return field.cost.tobytes(), field.hop.tobytes()


def test_a_repaired_field_comes_back_to_the_last_bit_from_a_fraction_of_its_bytes(env1_lattice) -> None:
    corridors = detect_corridors(builtin_map("env1"), 0.3)
    reference = Planner(env1_lattice, cache_size=100)  # a private cache of whole fields
    full = reference.cost_to_go(GOAL).nbytes
    cache = FieldCache(max_bytes=3 * full)  # room for three whole fields: the unblocked one and two repaired
    planner = Planner(env1_lattice, cache=cache)
    base = planner.cost_to_go(GOAL)
    want = {}
    for c in corridors:
        got = planner.cost_to_go(GOAL, blocked=(c.polygon,))
        want[c.id] = _bits(reference.cost_to_go(GOAL, blocked=(c.polygon,)))
        assert _bits(got) == want[c.id]
        del got
    gc.collect()  # nobody holds the repaired fields now
    assert len(corridors) > 3 and len(cache) == 1 + len(corridors)  # all kept: as changes once room ran out
    kept = cache.nbytes - full
    assert 0 < kept < 2 * full < 0.5 * full * len(corridors)
    for c in corridors:
        again = planner.cost_to_go(GOAL, blocked=(c.polygon,))
        assert _bits(again) == want[c.id]
        assert again.blocked_key == (c.polygon.wkb,) and np.array_equal(again.goal_states, base.goal_states)
        # asked again while it is held: the same object, no copy
        assert planner.cost_to_go(GOAL, blocked=(c.polygon,)) is again


def test_a_field_still_held_is_found_after_the_cache_let_it_go(env1_lattice) -> None:
    corridors = detect_corridors(builtin_map("env1"), 0.3)
    cache = FieldCache(max_items=2)
    planner = Planner(env1_lattice, cache=cache)
    held = planner.cost_to_go(GOAL, blocked=(corridors[0].polygon,))
    for c in corridors[1:4]:
        planner.cost_to_go(GOAL, blocked=(c.polygon,))
    assert len(cache) == 2 and not any(k[-1] == held.blocked_key for k in cache._items)  # let go
    assert planner.cost_to_go(GOAL, blocked=(corridors[0].polygon,)) is held


def test_changes_bigger_than_the_field_are_kept_whole(env1_lattice) -> None:
    planner = Planner(env1_lattice, cache_size=4)
    base = planner.cost_to_go(GOAL)
    cache = FieldCache(max_items=4)
    other = Planner(env1_lattice, cache_size=1).cost_to_go((12.0, 40.0))  # another goal: every cost differs
    cache.put(("far",), other, base)
    assert cache.nbytes == other.nbytes
    assert cache.get(("far",)) is other
    assert cache.get(("missing",)) is None


def test_the_changes_from_a_repairs_searched_states_are_all_the_changes(env1_lattice) -> None:
    from voronav.agent.planner import _Changes

    corridors = detect_corridors(builtin_map("env1"), 0.3)
    planner = Planner(env1_lattice, cache_size=4)
    base = planner.cost_to_go(GOAL)
    for c in corridors:
        field, touched = planner._repair(base, planner.blocked_states((c.polygon,)), (c.polygon.wkb,))
        every, hinted = _Changes.of(field, base), _Changes.of(field, base, touched)
        assert touched.size >= every.index.size > 0
        assert np.array_equal(np.sort(hinted.index), every.index)
        assert _bits(hinted.field()) == _bits(field) == _bits(every.field())


def test_a_replans_field_keeps_the_field_of_what_lasts_at_hand(env1_lattice) -> None:
    from shapely.geometry import Point

    corridors = detect_corridors(builtin_map("env1"), 0.3)
    planner = Planner(env1_lattice, cache=FieldCache(max_bytes=64 * 2**20))
    blocked = (corridors[0].polygon,)
    first = planner.cost_to_go(GOAL, blocked=blocked, then=(Point(12.0, 30.0).buffer(0.6),))
    gc.collect()  # nobody else holds the denial's field: the replan's field does
    second = planner.cost_to_go(GOAL, blocked=blocked, then=(Point(12.0, 31.0).buffer(0.6),))
    assert first.parent is not None and second.parent is first.parent  # found as it is, not made again
    assert planner.cost_to_go(GOAL, blocked=blocked) is first.parent


def test_a_replans_field_knows_every_state_that_can_differ_from_the_unblocked_one(env1_lattice) -> None:
    from shapely.geometry import Point

    from voronav.agent.planner import _Changes

    corridors = detect_corridors(builtin_map("env1"), 0.3)
    planner = Planner(env1_lattice, cache_size=8)
    base = planner.cost_to_go(GOAL)
    for c in corridors[:3]:
        field = planner.cost_to_go(GOAL, blocked=(c.polygon,), then=(Point(12.0, 30.0).buffer(0.6),))
        assert np.unique(field.touched).size == field.touched.size  # each state once
        assert np.array_equal(np.sort(_Changes.of(field, base, field.touched).index), _Changes.of(field, base).index)


def test_a_robot_process_small_cache_keeps_changes_at_once_and_a_large_one_whole_until_it_is_full(env1_lattice):
    corridors = detect_corridors(builtin_map("env1"), 0.3)
    for budget, whole in ((16 * 2**20, False), (512 * 2**20, True)):
        cache = FieldCache(max_bytes=budget)
        planner = Planner(env1_lattice, cache=cache)
        base = planner.cost_to_go(GOAL)
        held = planner.cost_to_go(GOAL, blocked=(corridors[0].polygon,))
        assert (cache.nbytes == base.nbytes + held.nbytes) is whole
        assert _bits(planner.cost_to_go(GOAL, blocked=(corridors[0].polygon,))) == _bits(held)
