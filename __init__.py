"""voronav: decentralized dense multi-robot navigation (Arul & Manocha): lattice planning, Buffered Voronoi Cells,
congestion replanning, corridor reservation; every robot its own process over Zenoh.

The repository's top-level folders are this package's subpackages (``pyproject.toml`` maps them):
``voronav.world`` (map, scenarios, bus protocol, the world process), ``voronav.agent`` (one robot's brain),
``voronav.reservation`` (the corridor table and its service) and ``voronav.tools`` (CLI, runners, analysis).
"""

from __future__ import annotations

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("voronav")
except _metadata.PackageNotFoundError:  # imported from a source tree that was never installed
    __version__ = "0+unknown"
