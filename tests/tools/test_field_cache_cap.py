"""The cap on a robot process's cache of goal fields follows the fleet's size (pure, and the environment the
orchestrator hands its children; no process is started)."""

from __future__ import annotations

import os
import subprocess

import pytest

from voronav.tools import orchestrator
from voronav.tools.orchestrator import FIELD_CACHE_MB, Children, child_env, field_cache_mb


def test_the_cap_is_a_quarter_of_the_free_memory_shared_among_the_robots_within_its_bounds() -> None:
    lo, hi = FIELD_CACHE_MB
    assert field_cache_mb(500, 24_000.0) == 12.0  # 500 x 12 MB = 6 GB, a quarter of 24 GB
    assert field_cache_mb(200, 24_000.0) == 30.0
    assert field_cache_mb(60, 24_000.0) == hi  # small fleets keep the full cache
    assert field_cache_mb(1000, 24_000.0) == lo  # and huge ones a floor that still holds a few fields
    assert field_cache_mb(None, 24_000.0) == hi and field_cache_mb(500, None) == hi  # unknown: as before
    sizes = [field_cache_mb(n, 24_000.0) for n in (10, 100, 150, 300, 500, 800)]
    assert sizes == sorted(sizes, reverse=True)  # more robots, less each
    assert all(n * field_cache_mb(n, 24_000.0) <= 0.25 * 24_000.0 for n in range(125, 750))


def test_child_env_sizes_the_cache_by_the_fleet_and_keeps_a_value_the_user_set(monkeypatch) -> None:
    monkeypatch.delenv("VORONAV_FIELD_CACHE_MB", raising=False)
    monkeypatch.setattr(orchestrator, "mem_available_mb", lambda: 20_000.0)
    assert child_env(agents=500)["VORONAV_FIELD_CACHE_MB"] == "10"
    assert child_env(agents=20)["VORONAV_FIELD_CACHE_MB"] == "48"
    assert child_env()["VORONAV_FIELD_CACHE_MB"] == "48"
    monkeypatch.setenv("VORONAV_FIELD_CACHE_MB", "16")
    assert child_env(agents=500)["VORONAV_FIELD_CACHE_MB"] == "16"


def test_every_child_of_a_fleet_gets_the_fleets_cap(monkeypatch, tmp_path) -> None:
    monkeypatch.delenv("VORONAV_FIELD_CACHE_MB", raising=False)
    monkeypatch.setattr(orchestrator, "mem_available_mb", lambda: 24_000.0)
    seen: list[dict[str, str]] = []

    class Recorded:
        def __init__(self, args, **kw) -> None:
            seen.append(kw["env"])

    monkeypatch.setattr(subprocess, "Popen", Recorded)
    children = Children(tmp_path, agents=300)
    children.spawn("host-0", ["host"])
    children.spawn("agent-1", ["agent"], env={"EXTRA": "1"})
    assert [e["VORONAV_FIELD_CACHE_MB"] for e in seen] == ["20", "20"]
    assert seen[1]["EXTRA"] == "1"


def test_a_bad_thread_setting_is_refused_by_name(tmp_path) -> None:
    with pytest.raises(ValueError, match="zenoh threads 'many'"):
        Children(tmp_path, "many", agents=10)


def test_a_host_started_by_hand_sizes_its_robots_caches_by_the_robots_it_serves(monkeypatch) -> None:
    from voronav.agent import host
    from voronav.agent.planner import SHARED_FIELDS

    monkeypatch.setattr(SHARED_FIELDS, "max_bytes", SHARED_FIELDS.max_bytes)  # restored after the test
    monkeypatch.setattr(orchestrator, "mem_available_mb", lambda: 16_000.0)
    monkeypatch.setenv("VORONAV_FIELD_CACHE_MB", "0")  # recorded: the environment is restored after the test
    monkeypatch.delenv("VORONAV_FIELD_CACHE_MB")
    assert host.size_field_cache(1) == 48.0  # a lone `voronav agent`: a robot process's cache
    monkeypatch.delenv("VORONAV_FIELD_CACHE_MB")
    assert host.size_field_cache(250) == 16.0
    assert SHARED_FIELDS.max_bytes == 16 * 2**20
    assert os.environ["VORONAV_FIELD_CACHE_MB"] == "16"  # and its forked robots inherit it
    monkeypatch.setenv("VORONAV_FIELD_CACHE_MB", "40")  # the orchestrator's hosts get it set: it stands
    assert host.size_field_cache(250) is None and SHARED_FIELDS.max_bytes == 16 * 2**20
