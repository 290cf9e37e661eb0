"""Corridor detection from the map's clearance: the narrow passageways of the paper's Section V.

The paper builds its database of passageways by hand; we compute it. A point of free space is *wide* if a disk
wide enough for two robots side by side (diameter ``two_width``) fits around it somewhere, i.e. it lies in the
morphological opening of free space by that disk. What is free but not wide is *narrow*. A corridor is a connected
narrow region that

- one robot can pass (its ridge clearance reaches ``one_width / 2``),
- is a passage, not a dead end: it touches the wide region at two or more separate places,
- and is long enough to matter (``min_length``).

Each corridor gets an id (ordered by position: top to bottom, then left to right), a centreline along the ridge of
clearance, its two ends, its length and width, and a polygon (the centreline buffered by half the width).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import shapely
from scipy import ndimage
from shapely.geometry import LineString, Point, Polygon

from voronav.world.geometry import WorldMap

if TYPE_CHECKING:
    from voronav.world.scenario import Scenario


@dataclass(frozen=True)
class Corridor:
    """One narrow passageway. ``ends[0]`` to ``ends[1]`` is its forward direction."""

    id: int
    centreline: tuple[tuple[float, float], ...]
    length: float
    width: float

    @property
    def ends(self) -> tuple[tuple[float, float], tuple[float, float]]:
        return self.centreline[0], self.centreline[-1]

    @cached_property
    def line(self) -> LineString:
        return LineString(self.centreline)

    @cached_property
    def polygon(self) -> Polygon:
        # built once per corridor (agents ask "am I inside?" every tick); prepared for fast point queries
        poly = self.line.buffer(self.width / 2, cap_style="flat")
        shapely.prepare(poly)
        return poly

    @property
    def centre(self) -> tuple[float, float]:
        p = self.line.interpolate(0.5, normalized=True)
        return (p.x, p.y)

    def contains(self, x: float, y: float) -> bool:
        return self.polygon.covers(Point(x, y))

    def to_dict(self) -> dict:
        """JSON-ready description (what ``voronav scenario corridors --json`` prints)."""
        poly = self.polygon
        return {
            "id": self.id,
            "length": round(self.length, 3),
            "width": round(self.width, 3),
            "ends": [list(map(lambda v: round(v, 3), e)) for e in self.ends],
            "centreline": [[round(x, 3), round(y, 3)] for x, y in self.centreline],
            "polygon": [[round(x, 3), round(y, 3)] for x, y in poly.exterior.coords],
        }


def scenario_corridors(sc: Scenario) -> tuple[Corridor, ...]:
    """The corridors of a scenario: what every process of a run derives (the world, the service, each robot),
    so they must come from this one definition to agree on every corridor's id."""
    return detect_corridors(sc.world, sc.robot.radius, margin=sc.planner.margin)


def detect_corridors(world: WorldMap, robot_radius: float, *, margin: float = 0.05, min_length: float = 1.0,
                     resolution: float = 0.05) -> tuple[Corridor, ...]:
    """The narrow passageways of ``world`` for robots of ``robot_radius`` (see the module docstring)."""
    grid = world.rasterize(resolution)
    res = grid.resolution
    clear = grid.clearance.astype(np.float64)
    free = ~grid.occupied & (clear > 0)
    one_width = 2 * (robot_radius + margin)
    two_width = 4 * robot_radius + 2 * margin
    # Opening by a disk of radius two_width/2: centres where the disk fits, grown by the same radius.
    centres = clear >= two_width / 2
    if centres.any():
        wide = ndimage.distance_transform_edt(~centres) * res <= two_width / 2 + 1e-9
    else:
        wide = np.zeros_like(free)
    wide &= free
    narrow = free & ~wide
    labels, n = ndimage.label(narrow, structure=np.ones((3, 3), bool))
    if n == 0:
        return ()
    found: list[tuple[tuple, Corridor]] = []
    xs, ys = grid.cell_centres()
    for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        comp = labels[sl] == lab
        if clear[sl][comp].max() < one_width / 2:
            continue  # no robot fits: a pocket in a corner, a sliver along a wall
        if _contact_count(comp, wide, sl) < 2:
            continue  # a dead end
        corridor = _describe(xs[sl][comp], ys[sl][comp], clear[sl][comp], res, one_width)
        if corridor is None:
            continue
        corridor = _extend_to_mouths(world, corridor, res)
        if corridor.length < min_length:
            continue
        cx, cy = corridor.centre
        found.append(((-round(cy, 1), round(cx, 1)), corridor))
    found.sort(key=lambda item: item[0])
    return tuple(Corridor(i, c.centreline, c.length, c.width) for i, (_, c) in enumerate(found))


def _extend_to_mouths(world: WorldMap, corridor: Corridor, step: float) -> Corridor:
    """Grow the centreline at both ends for as long as walls stand on both sides, so it spans the whole passage."""
    pts = [np.asarray(p, float) for p in corridor.centreline]
    side = corridor.width / 2 + step
    for end, inner in ((0, 1), (-1, -2)):
        d = pts[end] - pts[inner]
        d /= np.linalg.norm(d)
        n = np.array([-d[1], d[0]])
        p = pts[end]
        for _ in range(int(4 * corridor.width / step) + 1):
            q = p + step * d
            walls = world.point_in_collision([q[0] + side * n[0], q[0] - side * n[0]],
                                             [q[1] + side * n[1], q[1] - side * n[1]])
            if not walls.all() or world.point_in_collision(q[0], q[1]):
                break
            p = q
        pts[end] = p
    coords = tuple((float(a), float(b)) for a, b in pts)
    return Corridor(corridor.id, coords, float(LineString(coords).length), corridor.width)


def _contact_count(comp: np.ndarray, wide: np.ndarray, sl: tuple[slice, slice]) -> int:
    """How many separate places a narrow component touches the wide region."""
    ny, nx = wide.shape
    r0, r1 = max(0, sl[0].start - 2), min(ny, sl[0].stop + 2)
    c0, c1 = max(0, sl[1].start - 2), min(nx, sl[1].stop + 2)
    local = np.zeros((r1 - r0, c1 - c0), bool)
    local[sl[0].start - r0:sl[0].stop - r0, sl[1].start - c0:sl[1].stop - c0] = comp
    grown = ndimage.binary_dilation(local, structure=np.ones((3, 3), bool), iterations=2)
    contact = grown & wide[r0:r1, c0:c1]
    _, k = ndimage.label(contact, structure=np.ones((3, 3), bool))
    return int(k)


def _describe(x: np.ndarray, y: np.ndarray, clear: np.ndarray, res: float, one_width: float) -> Corridor | None:
    """Centreline through the part of the component a robot's centre can be in, binned along its principal axis.

    Only cells where a robot fits (clearance of at least half of ``one_width``) count: at a corridor's mouths the
    narrow region also holds slivers beside the opening that no robot centre reaches.
    """
    fit = clear >= one_width / 2 - res
    if fit.sum() < 2:
        return None
    pts = np.stack([x[fit], y[fit]], axis=1)
    ridge_clear = clear[fit]
    mean = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - mean, full_matrices=False)
    axis = vt[0]
    if abs(axis[1]) > abs(axis[0]):  # orient bottom-to-top for vertical corridors, left-to-right otherwise
        axis = axis if axis[1] > 0 else -axis
    else:
        axis = axis if axis[0] > 0 else -axis
    u = (pts - mean) @ axis
    bins = np.floor((u - u.min()) / res + 1e-9).astype(np.int64)
    counts = np.bincount(bins)
    used = counts > 0
    centroid = np.stack([np.bincount(bins, weights=pts[:, d])[used] / counts[used] for d in range(2)], axis=1)
    if centroid.shape[0] < 2:
        return None
    # Smooth the centroids (a window of ~0.5 m) and simplify them into a few vertices.
    k = max(1, int(round(0.25 / res)))
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    padded = np.pad(centroid, ((k, k), (0, 0)), mode="edge")
    smooth = np.stack([np.convolve(padded[:, d], kernel, mode="valid") for d in range(2)], axis=1)
    smooth[0], smooth[-1] = centroid[0], centroid[-1]
    line = LineString(smooth).simplify(res)
    width = 2 * float(ridge_clear.max()) + res  # clearance is measured to the blocked cells' edges
    coords = tuple((float(a), float(b)) for a, b in line.coords)
    return Corridor(-1, coords, float(line.length), width)
