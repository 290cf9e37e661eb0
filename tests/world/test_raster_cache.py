"""The controller's clearance raster comes from a disk cache, mapped read-only and shared by every process of a
fleet, and is exactly what rasterizing gives (world/geometry.py, ``cached_raster``)."""

from __future__ import annotations

import os

import numpy as np

from voronav.world.environments import builtin_map
from voronav.world.geometry import cached_raster


def _same(a, b) -> bool:
    return (a.origin == b.origin and a.resolution == b.resolution and a.occupied.tobytes() == b.occupied.tobytes()
            and a.clearance.tobytes() == b.clearance.tobytes() and a.clearance.dtype == b.clearance.dtype)


def _mapped_file(array: np.ndarray) -> str | None:
    """The file whose mapping holds ``array`` (/proc/self/maps), None for anonymous memory."""
    at = array.__array_interface__["data"][0]
    with open("/proc/self/maps") as f:
        for line in f:
            parts = line.split()
            lo, hi = (int(x, 16) for x in parts[0].split("-"))
            if lo <= at < hi:
                return parts[5] if len(parts) > 5 else None
    return None


def test_the_cached_raster_is_the_raster_mapped_from_one_file(tmp_path) -> None:
    world = builtin_map("env2")
    want = world.rasterize(0.05)
    first = cached_raster(world, 0.05, cache_root=tmp_path)
    again = cached_raster(world, 0.05, cache_root=tmp_path)
    assert _same(first, want) and _same(again, want)
    assert not again.clearance.flags.writeable and not again.occupied.flags.writeable
    if os.path.exists("/proc/self/maps"):
        assert _mapped_file(again.clearance).endswith("clearance.npy")
    # another resolution or map is another entry
    assert _same(cached_raster(world, 0.1, cache_root=tmp_path), world.rasterize(0.1))
    assert _same(cached_raster(builtin_map("env1"), 0.05, cache_root=tmp_path), builtin_map("env1").rasterize(0.05))
    assert len(list((tmp_path / "raster").iterdir())) == 3


def test_a_damaged_entry_is_made_again_and_a_read_only_cache_only_costs_the_rasterizing(tmp_path) -> None:
    world = builtin_map("env1")
    want = world.rasterize(0.05)
    cached_raster(world, 0.05, cache_root=tmp_path)
    (entry,) = (tmp_path / "raster").iterdir()
    data = (entry / "clearance.npy").read_bytes()
    (entry / "clearance.npy").write_bytes(data[: len(data) // 2])  # cut short
    assert _same(cached_raster(world, 0.05, cache_root=tmp_path), want)
    assert (entry / "clearance.npy").read_bytes() == data  # written whole again
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("a file where the cache's folder would be: nothing can be written under it")
    got = cached_raster(world, 0.05, cache_root=blocked)
    assert _same(got, want) and got.clearance.flags.writeable  # computed here, not from the cache


def test_a_robot_built_for_a_scenario_looks_clearance_up_in_the_shared_raster() -> None:
    from voronav.agent.core import CLEARANCE_RESOLUTION, build_agent_core
    from voronav.world.scenario import load_scenario

    sc = load_scenario("env1", agents=2)
    core = build_agent_core(sc, sc.agents[0])
    assert _same(core.clearance, sc.world.rasterize(CLEARANCE_RESOLUTION))
    assert not core.clearance.clearance.flags.writeable  # the cache's mapping, not a copy of its own
