"""An unblocked field lives in a memory file, and the fields repaired from it share its pages: they own only the
pages they write, and hold the very values a plain copy would (agent/planner.py, ``_Backing``)."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest

from voronav.agent import planner as planner_mod
from voronav.agent.planner import Planner
from voronav.world.corridors import detect_corridors
from voronav.world.environments import builtin_map

GOAL = (12.0, 2.0)
needs_memfd = pytest.mark.skipif(not hasattr(os, "memfd_create"), reason="no memfd_create on this system: fields "
                                 "are plain arrays here (the fallback, tested below)")


def _bits(field) -> tuple[bytes, bytes]:
    return field.cost.tobytes(), field.hop.tobytes()


def _smaps_kb(array: np.ndarray, field: str) -> int:
    """``field`` (e.g. ``Rss:``) of the mapping that holds ``array``, in /proc/self/smaps."""
    at = array.__array_interface__["data"][0]
    inside = False
    with open("/proc/self/smaps") as f:
        for line in f:
            head = line.split()[0]
            if "-" in head and not head.endswith(":"):
                lo, hi = (int(x, 16) for x in head.split("-"))
                inside = lo <= at < hi
            elif inside and head == field:
                return int(line.split()[1])
    raise AssertionError("the array's mapping is not in /proc/self/smaps")


def _owned_kb(array: np.ndarray) -> int:
    """The anonymous memory of the mapping that holds ``array`` (/proc/self/smaps): the pages copied on write.
    (Not Private_Dirty: a memory file's pages are always dirty, and count as private where one mapping alone
    has touched them, though they are the file's and shared.)"""
    return _smaps_kb(array, "Anonymous:")


@needs_memfd
def test_repaired_fields_own_only_the_pages_they_write_and_equal_a_plain_repair(env1_lattice, monkeypatch) -> None:
    corridors = detect_corridors(builtin_map("env1"), 0.3)
    planner = Planner(env1_lattice, cache_size=100)
    base = planner.cost_to_go(GOAL)
    assert base.backing is not None and not base.cost.flags.writeable and not base.hop.flags.writeable
    with pytest.raises(ValueError):
        base.cost[0] = 1.0  # nobody writes into the unblocked field every repair shares
    n = env1_lattice.n_states
    # the whole memory file is mapped, so the process's RSS and PSS show it (no page of it left out of sight)
    assert _smaps_kb(base.cost, "Rss:") >= (4 * n + n) // 1024
    monkeypatch.setattr(planner_mod, "_backed", lambda cost, hop: (cost, hop, None))
    plain = Planner(env1_lattice, cache_size=100)  # the same planner with plain arrays
    assert plain.cost_to_go(GOAL).backing is None
    whole_kb = (4 * n + n) // 1024
    owned = []
    for c in corridors:
        got = planner.cost_to_go(GOAL, blocked=(c.polygon,))
        want = plain.cost_to_go(GOAL, blocked=(c.polygon,))
        assert _bits(got) == _bits(want)
        assert got.backing is base.backing and got.cost.flags.writeable
        # the pages written: those of the states the repair searched again, and of the goal's states (set to 0)
        written = np.union1d(got.touched, base.goal_states)
        pages = np.unique(written // 1024).size + np.unique(got.touched // 4096).size
        owned.append(_owned_kb(got.cost))
        assert owned[-1] <= 4 * pages < whole_kb
    assert max(owned) > 0
    # a replan on top of a denial (a yield's disk): copied from the denial's field, which knows what it changed
    disk = (corridors[0].polygon.centroid.buffer(0.6),)
    got = planner.cost_to_go(GOAL, blocked=(corridors[1].polygon,), then=disk)
    want = plain.cost_to_go(GOAL, blocked=(corridors[1].polygon,), then=disk)
    assert _bits(got) == _bits(want) and got.backing is base.backing
    assert _owned_kb(got.cost) < whole_kb


def test_without_memory_files_fields_are_plain_arrays_with_the_same_bits(env1_lattice, monkeypatch) -> None:
    corridors = detect_corridors(builtin_map("env1"), 0.3)
    want = {c.id: _bits(Planner(env1_lattice, cache_size=4).cost_to_go(GOAL, blocked=(c.polygon,)))
            for c in corridors[:3]}

    def no_memfd(*args):
        raise OSError(24, "Too many open files")

    monkeypatch.setattr(os, "memfd_create", no_memfd, raising=False)
    planner = Planner(env1_lattice, cache_size=100)
    base = planner.cost_to_go(GOAL)
    assert base.backing is None and base.cost.flags.writeable
    for c in corridors[:3]:
        got = planner.cost_to_go(GOAL, blocked=(c.polygon,))
        assert got.backing is None and _bits(got) == want[c.id]


def test_a_field_sent_to_another_process_is_plain_arrays_there(env1_lattice) -> None:
    corridors = detect_corridors(builtin_map("env1"), 0.3)
    planner = Planner(env1_lattice, cache_size=4)
    field = planner.cost_to_go(GOAL, blocked=(corridors[0].polygon,))
    again = pickle.loads(pickle.dumps(field))
    assert again.backing is None and _bits(again) == _bits(field)
    # and a copy made from it is a plain copy (nothing of the first process's memory file is assumed)
    cost, hop, backing = planner_mod._writable_copy(again)
    assert backing is None and cost.tobytes() == field.cost.tobytes() and hop.tobytes() == field.hop.tobytes()
