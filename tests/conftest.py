"""Shared fixtures: a private lattice cache per test session, and the built-in maps' lattices."""

from __future__ import annotations

import os

import pytest
from hypothesis import settings

E2E = os.path.join("tests", "e2e") + os.sep

# property tests draw the same examples on every run (a test run must not pass or fail by the draw);
# `pytest --hypothesis-profile=explore` searches afresh, with more examples, to look for new counterexamples
settings.register_profile("deterministic", derandomize=True, database=None)
settings.register_profile("explore", derandomize=False, max_examples=500)
settings.load_profile("deterministic")


def pytest_collection_modifyitems(config, items):
    """Everything under tests/e2e is an end-to-end test (real processes over Zenoh)."""
    for item in items:
        if E2E in str(item.fspath):
            item.add_marker(pytest.mark.e2e)


@pytest.fixture(scope="session", autouse=True)
def _private_cache(tmp_path_factory):
    """Keep lattice caches out of the user's home: every session builds into its own folder."""
    old = os.environ.get("VORONAV_CACHE")
    os.environ["VORONAV_CACHE"] = str(tmp_path_factory.mktemp("voronav-cache"))
    yield
    if old is None:
        os.environ.pop("VORONAV_CACHE", None)
    else:
        os.environ["VORONAV_CACHE"] = old


@pytest.fixture(scope="session")
def env1_lattice(_private_cache):
    from voronav.agent.lattice import build_lattice
    from voronav.agent.primitives import primitive_set
    from voronav.world.environments import env1_map

    return build_lattice(env1_map(), primitive_set(), 0.3, 0.05)


@pytest.fixture(scope="session")
def env2_lattice(_private_cache):
    from voronav.agent.lattice import build_lattice
    from voronav.agent.primitives import primitive_set
    from voronav.world.environments import env2_map

    return build_lattice(env2_map(), primitive_set(), 0.3, 0.05)
