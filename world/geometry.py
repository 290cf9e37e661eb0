"""The map every process shares: rectangular bounds, obstacle polygons, exact collision queries, and rasters.

Conventions: metres, x to the right, y up, angles in radians counter-clockwise from +x. A raster of resolution
``res`` over bounds ``(xmin, ymin, xmax, ymax)`` has ``ny x nx`` cells; cell ``[i, j]`` (row i, column j) has its
centre at ``(xmin + (j + 0.5) res, ymin + (i + 0.5) res)``. Everything outside the bounds counts as blocked.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from functools import cache, cached_property
from pathlib import Path

import numpy as np
import shapely
from scipy import ndimage
from shapely.geometry import LineString, Polygon, box
from shapely.ops import unary_union

from voronav.world.errors import ScenarioError


@dataclass(frozen=True)
class ClearanceGrid:
    """Occupancy and clearance (distance to the nearest blocked point, metres) rasterized at ``resolution``."""

    origin: tuple[float, float]
    resolution: float
    occupied: np.ndarray  # bool [ny, nx]
    clearance: np.ndarray  # float32 [ny, nx], 0 inside obstacles

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape  # type: ignore[return-value]

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """x and y of every cell centre as two [ny, nx] arrays."""
        ny, nx = self.shape
        xs = self.origin[0] + (np.arange(nx) + 0.5) * self.resolution
        ys = self.origin[1] + (np.arange(ny) + 0.5) * self.resolution
        return np.meshgrid(xs, ys)

    def cell_of(self, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Row and column of the cell holding each point (unclipped: may be outside the grid)."""
        j = np.floor((np.asarray(x) - self.origin[0]) / self.resolution).astype(np.int64)
        i = np.floor((np.asarray(y) - self.origin[1]) / self.resolution).astype(np.int64)
        return i, j

    def lookup(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Clearance at points, bilinear between cell centres; 0 outside the grid."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        ny, nx = self.shape
        fx = (x - self.origin[0]) / self.resolution - 0.5
        fy = (y - self.origin[1]) / self.resolution - 0.5
        outside = (fx < -0.5) | (fy < -0.5) | (fx > nx - 0.5) | (fy > ny - 0.5)
        fx = np.clip(fx, 0.0, nx - 1.0)
        fy = np.clip(fy, 0.0, ny - 1.0)
        j0 = np.minimum(np.floor(fx).astype(np.int64), nx - 2 if nx > 1 else 0)
        i0 = np.minimum(np.floor(fy).astype(np.int64), ny - 2 if ny > 1 else 0)
        j1 = np.minimum(j0 + 1, nx - 1)
        i1 = np.minimum(i0 + 1, ny - 1)
        tx = fx - j0
        ty = fy - i0
        c = self.clearance
        val = (c[i0, j0] * (1 - tx) * (1 - ty) + c[i0, j1] * tx * (1 - ty)
               + c[i1, j0] * (1 - tx) * ty + c[i1, j1] * tx * ty)
        return np.where(outside, 0.0, val)

    def at(self, x: float, y: float) -> float:
        """:meth:`lookup` at one point, as a float: the same arithmetic in the same order (the same value to the
        last bit), without building arrays (the controller asks it a few times per robot and tick)."""
        ny, nx = self.shape
        fx = (float(x) - self.origin[0]) / self.resolution - 0.5
        fy = (float(y) - self.origin[1]) / self.resolution - 0.5
        if fx < -0.5 or fy < -0.5 or fx > nx - 0.5 or fy > ny - 0.5:
            return 0.0
        fx = min(max(fx, 0.0), nx - 1.0)
        fy = min(max(fy, 0.0), ny - 1.0)
        j0 = min(math.floor(fx), nx - 2 if nx > 1 else 0)
        i0 = min(math.floor(fy), ny - 2 if ny > 1 else 0)
        j1 = min(j0 + 1, nx - 1)
        i1 = min(i0 + 1, ny - 1)
        tx = fx - j0
        ty = fy - i0
        c = self.clearance.item
        return (c(i0, j0) * (1 - tx) * (1 - ty) + c(i0, j1) * tx * (1 - ty)
                + c(i1, j0) * (1 - tx) * ty + c(i1, j1) * tx * ty)


@dataclass(frozen=True)
class WorldMap:
    """Rectangular bounds and obstacle polygons. Immutable; rasters and exact queries are cached."""

    bounds: tuple[float, float, float, float]
    obstacles: tuple[Polygon, ...] = field(default_factory=tuple)
    name: str = "map"

    def __post_init__(self) -> None:
        xmin, ymin, xmax, ymax = self.bounds
        if not (xmax > xmin and ymax > ymin):
            raise ScenarioError(f"map bounds must have xmax > xmin and ymax > ymin, got {self.bounds}",
                                key="map.bounds")
        for k, poly in enumerate(self.obstacles):
            if not isinstance(poly, Polygon) or poly.is_empty or not poly.is_valid or poly.area <= 0:
                raise ScenarioError(f"obstacle {k} is not a valid polygon with positive area", key="map.obstacles")

    # ----------------------------------------------------------------- exact geometry
    @property
    def width(self) -> float:
        return self.bounds[2] - self.bounds[0]

    @property
    def height(self) -> float:
        return self.bounds[3] - self.bounds[1]

    @cached_property
    def boundary_box(self) -> Polygon:
        return box(*self.bounds)

    @cached_property
    def blocked(self):
        """Obstacles plus the outside of the bounds' boundary line, as one geometry for distance queries."""
        return unary_union([*self.obstacles, self.boundary_box.exterior])

    @cached_property
    def obstacle_union(self):
        return unary_union(list(self.obstacles)) if self.obstacles else Polygon()

    @cached_property
    def free_space(self):
        """The free region: bounds minus obstacles."""
        return self.boundary_box.difference(self.obstacle_union)

    @cached_property
    def _prepared(self):
        geom = self.obstacle_union
        shapely.prepare(geom)
        blocked = self.blocked
        shapely.prepare(blocked)
        return geom, blocked

    def inside_bounds(self, x, y) -> np.ndarray:
        xmin, ymin, xmax, ymax = self.bounds
        x = np.asarray(x)
        y = np.asarray(y)
        return (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)

    def distance_to_obstacles(self, x, y) -> np.ndarray:
        """Exact distance from points to the nearest obstacle or bounds edge; 0 inside obstacles or outside."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        obst, blocked = self._prepared
        pts = shapely.points(x, y)
        d = shapely.distance(blocked, pts)
        inside = shapely.contains_xy(obst, x, y) if not obst.is_empty else np.zeros(np.shape(x), bool)
        return np.where(inside | ~self.inside_bounds(x, y), 0.0, d)

    def point_in_collision(self, x, y) -> np.ndarray:
        """True where a point is inside an obstacle or outside the bounds."""
        return self.distance_to_obstacles(x, y) <= 0.0

    def disk_in_collision(self, x, y, radius: float) -> np.ndarray:
        """True where a disk of ``radius`` centred at the point touches an obstacle or leaves the bounds."""
        return self.distance_to_obstacles(x, y) < radius

    def segment_in_collision(self, a: tuple[float, float], b: tuple[float, float], radius: float = 0.0) -> bool:
        """True if a disk of ``radius`` swept from a to b touches an obstacle or leaves the bounds."""
        obst, blocked = self._prepared
        if a[0] == b[0] and a[1] == b[1]:
            return bool(self.disk_in_collision(a[0], a[1], radius))
        seg = LineString([a, b])
        if not obst.is_empty and obst.intersects(seg):
            return True
        if not self.boundary_box.contains(seg):
            return True
        return bool(blocked.distance(seg) < radius)

    # ----------------------------------------------------------------- rasters
    def rasterize(self, resolution: float) -> ClearanceGrid:
        """Occupancy (cell centre inside an obstacle) and clearance (exact at blocked cells' edges, EDT between)."""
        if resolution <= 0:
            raise ScenarioError(f"raster resolution must be positive, got {resolution}")
        return _rasterize(self, float(resolution))

    def digest(self) -> str:
        """A stable hash of bounds and obstacles, for cache keys."""
        h = hashlib.sha256()
        h.update(np.asarray(self.bounds, dtype=np.float64).tobytes())
        for poly in self.obstacles:
            h.update(np.asarray(poly.exterior.coords, dtype=np.float64).round(9).tobytes())
            for ring in poly.interiors:
                h.update(b"hole")
                h.update(np.asarray(ring.coords, dtype=np.float64).round(9).tobytes())
        return h.hexdigest()[:16]


def cached_raster(world: WorldMap, resolution: float, *, cache_root: Path | None = None) -> ClearanceGrid:
    """``world.rasterize(resolution)``, from a disk cache beside the lattices (``<cache>/raster/<key>/``) mapped
    read-only, so that every process of a fleet shares one copy: on the 500-robot warehouse the controller's
    raster at 0.05 m is 8.9 MB, which each robot process had computed and kept for itself. The key is the map,
    the resolution and this module's source (a change to the rasterizing is a new key); a damaged entry is made
    again; what is loaded is exactly what :meth:`WorldMap.rasterize` returns (its origin and resolution are the
    map's corner and ``resolution``). Where the cache cannot be written the raster is computed, as before."""
    from voronav.agent.lattice import cache_dir

    res = float(resolution)
    key = hashlib.sha256(f"{world.digest()}|{res!r}|{module_digest(__file__)}".encode()).hexdigest()[:20]
    folder = (cache_root or cache_dir()) / "raster" / key

    def load() -> ClearanceGrid:
        if json.loads((folder / "meta.json").read_text()).get("key") != key:
            raise ValueError("another raster's entry")
        occupied, clearance = (np.asarray(np.load(folder / f"{name}.npy", mmap_mode="r"))
                               for name in ("occupied", "clearance"))
        return ClearanceGrid((world.bounds[0], world.bounds[1]), res, occupied, clearance)

    try:
        return load()
    except (OSError, ValueError, KeyError, TypeError, IndexError):
        # none yet, or damaged (entries are only ever put in place whole): made again below
        shutil.rmtree(folder, ignore_errors=True)
    grid = world.rasterize(res)
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=folder.parent))
        try:
            np.save(tmp / "occupied.npy", grid.occupied)
            np.save(tmp / "clearance.npy", grid.clearance)
            (tmp / "meta.json").write_text(json.dumps({"key": key}))
            try:
                os.rename(tmp, folder)  # atomic: a concurrent reader sees no entry or a whole one
            except OSError:
                if not (folder / "meta.json").exists():
                    raise
                # another process put its entry in place first: the same raster
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return load()
    except (OSError, ValueError):
        return grid  # a read-only cache only costs the next process the rasterizing


@cache
def module_digest(path: str) -> str:
    """The sha256 of a source file, read once per process: part of a cache key, so that a change to the code
    that made an entry is a new key (the rasters here, the corridors in world/corridors.py)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _inside(poly: Polygon, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Which grid points (xs × ys, increasing) lie strictly inside ``poly``: [len(ys), len(xs)] bool, the same as
    ``shapely.contains_xy`` at each point.

    A scan-line fill, even-odd over the exterior and the holes, each edge half-open in y so a vertex counts once:
    O(edges × rows + crossings) instead of a point-in-polygon test per point (one merged obstacle can cover tens of
    millions of raster cells). Points on the boundary (an edge crossing a row exactly at a point, or a horizontal
    edge through it) are then taken out, as shapely takes them out.
    """
    toggles = np.zeros((ys.size, xs.size + 1), np.int8)
    on = np.zeros((ys.size, xs.size + 1), np.int8)
    for ring in (poly.exterior, *poly.interiors):
        c = np.asarray(ring.coords, dtype=np.float64)
        x0, y0, x1, y1 = c[:-1, 0], c[:-1, 1], c[1:, 0], c[1:, 1]
        flat = y0 == y1
        for hx0, hx1, hy in zip(np.minimum(x0, x1)[flat], np.maximum(x0, x1)[flat], y0[flat]):
            rows = np.flatnonzero(ys == hy)
            if rows.size:
                on[rows, np.searchsorted(xs, hx0, side="left")] += 1
                on[rows, np.searchsorted(xs, hx1, side="right")] -= 1
        x0, y0, x1, y1 = x0[~flat], y0[~flat], x1[~flat], y1[~flat]
        lo, hi = np.minimum(y0, y1)[:, None], np.maximum(y0, y1)[:, None]
        edge, row = np.nonzero((ys >= lo) & (ys <= hi))
        xc = x0[edge] + (ys[row] - y0[edge]) * (x1[edge] - x0[edge]) / (y1[edge] - y0[edge])
        left, right = np.searchsorted(xs, xc, side="left"), np.searchsorted(xs, xc, side="right")
        hit = left < right  # the crossing is one of the points
        np.add.at(on, (row[hit], left[hit]), 1)
        np.add.at(on, (row[hit], right[hit]), -1)
        counted = ys[row] < hi[edge, 0]  # half-open [lo, hi): a vertex between two edges counts once
        np.add.at(toggles, (row[counted], right[counted]), 1)
    inside = (np.cumsum(toggles, axis=1, dtype=np.int32)[:, :xs.size] & 1).astype(bool)
    return inside & (np.cumsum(on, axis=1, dtype=np.int32)[:, :xs.size] == 0)


def _rasterize(world: WorldMap, res: float) -> ClearanceGrid:
    xmin, ymin, xmax, ymax = world.bounds
    nx = max(1, int(round((xmax - xmin) / res)))
    ny = max(1, int(round((ymax - ymin) / res)))
    # each obstacle tested only at the cell centres of its bounding box: a large map's raster has tens of millions
    # of cells, most of them far from any given obstacle
    occupied = np.zeros((ny, nx), bool)
    for poly in world.obstacles:
        bx0, by0, bx1, by1 = poly.bounds
        c0, c1 = max(0, int(np.floor((bx0 - xmin) / res))), min(nx, int(np.ceil((bx1 - xmin) / res)) + 1)
        r0, r1 = max(0, int(np.floor((by0 - ymin) / res))), min(ny, int(np.ceil((by1 - ymin) / res)) + 1)
        if c1 <= c0 or r1 <= r0:
            continue
        occupied[r0:r1, c0:c1] |= _inside(poly, xmin + (np.arange(c0, c1) + 0.5) * res,
                                          ymin + (np.arange(r0, r1) + 0.5) * res)
    # Distance transform on a grid padded with a ring of blocked cells (outside the bounds is blocked).
    # EDT measures centre-to-centre; the nearest blocked point lies about half a cell closer.
    padded = np.zeros((ny + 2, nx + 2), bool)
    padded[1:-1, 1:-1] = ~occupied
    edt = ndimage.distance_transform_edt(padded)[1:-1, 1:-1] * res
    clearance = np.maximum(edt - 0.5 * res, 0.0)
    clearance[occupied] = 0.0
    return ClearanceGrid((xmin, ymin), res, occupied, clearance.astype(np.float32))


def polygon_from_coords(coords, *, key: str, source: str | None = None) -> Polygon:
    """A validated polygon from a list of [x, y] pairs; ScenarioError naming ``key`` otherwise."""
    try:
        pts = [(float(p[0]), float(p[1])) for p in coords]
    except (TypeError, ValueError, IndexError):
        raise ScenarioError("a polygon must be a list of [x, y] number pairs", source=source, key=key) from None
    if len(pts) < 3:
        raise ScenarioError(f"a polygon needs at least 3 vertices, got {len(pts)}", source=source, key=key)
    poly = Polygon(pts)
    if not poly.is_valid or poly.area <= 0:
        raise ScenarioError("polygon is self-intersecting or has zero area", source=source, key=key)
    return poly
