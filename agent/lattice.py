"""The state lattice over a map: states (x, y, heading), edges = motion primitives whose swept disk is free.

State index ``s = (iy * nx + ix) * H + k`` for lattice point ``(ix, iy)`` at ``(xmin + ix res, ymin + iy res)`` and
heading bin ``k`` of ``H = 16``. Adjacency is stored twice as CSR arrays (forward: row = source state, and reverse:
row = target state) with per-edge travel time and primitive id. A built lattice is cached on disk under a key that
hashes map, primitives, robot radius and margin; loading memory-maps the arrays, so many processes on one machine
share one copy in the page cache.

Cache layout: ``<cache>/lattice/<key>/{meta.json, valid.npy, fwd_indptr.npy, fwd_indices.npy, fwd_cost.npy,
fwd_prim.npy, rev_indptr.npy, rev_indices.npy, rev_cost.npy, rev_prim.npy}``; ``<cache>`` is ``$VORONAV_CACHE`` or
``~/.cache/voronav``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix

from voronav.agent.primitives import NUM_HEADINGS, PrimitiveSet, heading_angles, nearest_heading
from voronav.world.errors import PlanningError
from voronav.world.geometry import ClearanceGrid, WorldMap

LATTICE_FORMAT_VERSION = 1
_ARRAYS = ("valid", "fwd_indptr", "fwd_indices", "fwd_cost", "fwd_prim",
           "rev_indptr", "rev_indices", "rev_cost", "rev_prim")


def cache_dir() -> Path:
    """Where built lattices are cached: ``$VORONAV_CACHE`` or ``~/.cache/voronav``."""
    root = os.environ.get("VORONAV_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "voronav"


def collision_raster_resolution(lattice_resolution: float) -> float:
    """Resolution of the clearance raster used to check swept disks: fine enough that its error is small."""
    return min(0.025, lattice_resolution / 4)


@dataclass(frozen=True)
class Lattice:
    """A built lattice: geometry of the index space plus forward and reverse CSR adjacency."""

    world: WorldMap
    primitives: PrimitiveSet
    robot_radius: float
    margin: float
    nx: int
    ny: int
    valid: np.ndarray  # bool [n_states]: the robot's disk (+margin) is free at the state's point
    fwd_indptr: np.ndarray
    fwd_indices: np.ndarray
    fwd_cost: np.ndarray
    fwd_prim: np.ndarray
    rev_indptr: np.ndarray
    rev_indices: np.ndarray
    rev_cost: np.ndarray
    rev_prim: np.ndarray
    key: str = ""

    # -------------------------------------------------------------- index space
    @property
    def resolution(self) -> float:
        return self.primitives.resolution

    @property
    def n_states(self) -> int:
        return self.nx * self.ny * NUM_HEADINGS

    @property
    def n_edges(self) -> int:
        return int(self.fwd_indices.shape[0])

    @cached_property
    def angles(self) -> np.ndarray:
        return heading_angles()

    def state_index(self, ix, iy, k):
        """State index of lattice point (ix, iy) and heading bin k (vectorized)."""
        return (np.asarray(iy) * self.nx + np.asarray(ix)) * NUM_HEADINGS + np.asarray(k)

    def state_cell(self, s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ix, iy, k) of state indices."""
        s = np.asarray(s)
        k = s % NUM_HEADINGS
        cell = s // NUM_HEADINGS
        return cell % self.nx, cell // self.nx, k

    def state_pose(self, s) -> np.ndarray:
        """(x, y, θ) of state indices, shape (..., 3)."""
        return self.pose_of_cell(*self.state_cell(s))

    def pose_of_cell(self, ix, iy, k) -> np.ndarray:
        """(x, y, θ) of lattice points and headings (:meth:`state_cell`'s answer), shape (..., 3)."""
        xmin, ymin = self.world.bounds[0], self.world.bounds[1]
        return np.stack([xmin + ix * self.resolution, ymin + iy * self.resolution, self.angles[k]], axis=-1)

    def goal_states(self, x: float, y: float, tolerance: float | None = None) -> np.ndarray:
        """Valid states at the lattice point nearest (x, y), every heading (goals are 2-D positions, as in the
        paper). With ``tolerance``, every valid state within that distance of (x, y)."""
        res = self.resolution
        xmin, ymin = self.world.bounds[0], self.world.bounds[1]
        if tolerance is None:
            ix = int(round((x - xmin) / res))
            iy = int(round((y - ymin) / res))
            if not (0 <= ix < self.nx and 0 <= iy < self.ny):
                return np.zeros(0, np.int64)
            states = self.state_index(ix, iy, np.arange(NUM_HEADINGS))
        else:
            r = int(np.ceil(tolerance / res))
            ix0 = int(round((x - xmin) / res))
            iy0 = int(round((y - ymin) / res))
            ixs, iys = np.meshgrid(np.arange(ix0 - r, ix0 + r + 1), np.arange(iy0 - r, iy0 + r + 1))
            ok = (ixs >= 0) & (ixs < self.nx) & (iys >= 0) & (iys < self.ny)
            ok &= np.hypot(xmin + ixs * res - x, ymin + iys * res - y) <= tolerance + 1e-9
            cells = (iys[ok] * self.nx + ixs[ok])[:, None] * NUM_HEADINGS + np.arange(NUM_HEADINGS)[None, :]
            states = cells.ravel()
        states = np.asarray(states, np.int64)
        return states[self.valid[states]]

    def nearest_state(self, x: float, y: float, theta: float, search_radius: float = 1.0) -> int:
        """The valid state nearest a continuous pose: nearest point by distance, then nearest heading bin.

        When the nearest point is not valid (too close to an obstacle), the nearest valid point within
        ``search_radius`` is taken; PlanningError if there is none.
        """
        res = self.resolution
        xmin, ymin = self.world.bounds[0], self.world.bounds[1]
        k = nearest_heading(theta)
        fx, fy = (x - xmin) / res, (y - ymin) / res
        ix0, iy0 = int(round(fx)), int(round(fy))
        # the nearest point, when it is valid and no other is as near (not within 1e-9 of a half-way tie): the
        # search's own answer, without it
        if 0 <= ix0 < self.nx and 0 <= iy0 < self.ny and abs(abs(fx - ix0) - 0.5) > 1e-9 and \
                abs(abs(fy - iy0) - 0.5) > 1e-9:
            s0 = (iy0 * self.nx + ix0) * NUM_HEADINGS + k
            if self.valid[s0]:
                return int(s0)
        return self._nearest_by_search(x, y, k, search_radius)

    def _nearest_by_search(self, x: float, y: float, k: int, search_radius: float) -> int:
        """:meth:`nearest_state` (heading bin ``k``) by its search over the points around the nearest one."""
        res = self.resolution
        fx, fy = (x - self.world.bounds[0]) / res, (y - self.world.bounds[1]) / res
        r = int(np.ceil(search_radius / res)) + 1
        ix0, iy0 = int(round(fx)), int(round(fy))
        ixs, iys = np.meshgrid(np.arange(ix0 - r, ix0 + r + 1), np.arange(iy0 - r, iy0 + r + 1))
        ixs, iys = ixs.ravel(), iys.ravel()
        ok = (ixs >= 0) & (ixs < self.nx) & (iys >= 0) & (iys < self.ny)
        ixs, iys = ixs[ok], iys[ok]
        states = self.state_index(ixs, iys, k)
        ok = self.valid[states]
        if not ok.any():
            raise PlanningError(f"no free lattice state within {search_radius} m of ({x:.2f}, {y:.2f})")
        ixs, iys, states = ixs[ok], iys[ok], states[ok]
        d = np.hypot(ixs - fx, iys - fy)
        return int(states[np.argmin(d)])

    def successors(self, s: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(target states, edge costs, primitive ids) of the edges leaving state s."""
        a, b = self.fwd_indptr[s], self.fwd_indptr[s + 1]
        return self.fwd_indices[a:b], self.fwd_cost[a:b], self.fwd_prim[a:b]

    @cached_property
    def edge_cost_range(self) -> tuple[float, float]:
        """The lightest and the heaviest edge's cost (0, 0 without edges): the repair's buckets are sized by them."""
        if self.rev_cost.size == 0:
            return 0.0, 0.0
        return float(self.rev_cost.min()), float(self.rev_cost.max())

    @cached_property
    def reverse_graph(self) -> csr_matrix:
        """Reverse adjacency as a scipy CSR matrix (row = target state): Dijkstra on it gives cost-to-go."""
        n = self.n_states
        return csr_matrix((self.rev_cost, self.rev_indices, self.rev_indptr), shape=(n, n), copy=False)


# ------------------------------------------------------------------ building
def lattice_key(world: WorldMap, primitives: PrimitiveSet, robot_radius: float, margin: float) -> str:
    """Cache key: a hash of everything the lattice depends on."""
    h = hashlib.sha256()
    h.update(f"v{LATTICE_FORMAT_VERSION}|{world.digest()}|{primitives.digest()}|{robot_radius:.6f}|{margin:.6f}"
             .encode())
    return h.hexdigest()[:20]


def build_lattice(world: WorldMap, primitives: PrimitiveSet, robot_radius: float, margin: float = 0.05,
                  *, use_cache: bool = True, cache_root: Path | None = None,
                  progress: Callable[[str], None] | None = None) -> Lattice:
    """The lattice of ``world`` for a robot of ``robot_radius`` (+``margin`` of clearance), from cache if built.
    ``progress(text)`` is told what a cold build is doing (it takes seconds to a minute on a large map)."""
    key = lattice_key(world, primitives, robot_radius, margin)
    folder = (cache_root or cache_dir()) / "lattice" / key
    if use_cache and (folder / "meta.json").exists():
        try:
            return _load(folder, world, primitives, robot_radius, margin, key)
        except (OSError, ValueError, KeyError):
            shutil.rmtree(folder, ignore_errors=True)  # a damaged cache entry: rebuilt below
    arrays, nx, ny = _build_arrays(world, primitives, robot_radius, margin, progress or (lambda text: None))
    if use_cache:
        _store(folder, arrays, nx, ny, key)
        return _load(folder, world, primitives, robot_radius, margin, key)
    return Lattice(world, primitives, robot_radius, margin, nx, ny, key=key, **arrays)


def _store(folder: Path, arrays: dict[str, np.ndarray], nx: int, ny: int, key: str) -> None:
    """Write atomically: a temporary folder renamed into place, so concurrent builders never see half a cache."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}-", dir=folder.parent))
    try:
        for name, arr in arrays.items():
            np.save(tmp / f"{name}.npy", arr)
        (tmp / "meta.json").write_text(json.dumps({"nx": nx, "ny": ny, "key": key,
                                                   "version": LATTICE_FORMAT_VERSION}))
        try:
            os.rename(tmp, folder)
        except OSError:
            if not (folder / "meta.json").exists():  # not a lost race with another builder: replace the stale one
                shutil.rmtree(folder, ignore_errors=True)
                os.rename(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _load(folder: Path, world: WorldMap, primitives: PrimitiveSet, robot_radius: float, margin: float,
          key: str) -> Lattice:
    meta = json.loads((folder / "meta.json").read_text())
    if meta.get("version") != LATTICE_FORMAT_VERSION or meta.get("key") != key:
        raise ValueError("stale lattice cache")
    # memory-mapped, read-only, shared by every process that loads it; as plain arrays over the mapping (a
    # np.memmap pays a Python call per element read, and the planner reads single elements in its inner loops)
    arrays = {name: np.asarray(np.load(folder / f"{name}.npy", mmap_mode="r")) for name in _ARRAYS}
    return Lattice(world, primitives, robot_radius, margin, int(meta["nx"]), int(meta["ny"]), key=key, **arrays)


def _build_arrays(world: WorldMap, primitives: PrimitiveSet, robot_radius: float, margin: float,
                  progress: Callable[[str], None]) -> tuple[dict[str, np.ndarray], int, int]:
    res = primitives.resolution
    xmin, ymin, xmax, ymax = world.bounds
    nx = int(np.floor((xmax - xmin) / res + 1e-9)) + 1
    ny = int(np.floor((ymax - ymin) / res + 1e-9)) + 1
    progress("building the lattice: the clearance raster")
    grid: ClearanceGrid = world.rasterize(collision_raster_resolution(res))
    # Bilinear clearance over a raster of cell c is off by at most about c from the true distance; demand that much
    # more so the swept disk is free in the exact geometry too.
    need = robot_radius + margin + grid.resolution
    ixs, iys = np.meshgrid(np.arange(nx), np.arange(ny))
    px = xmin + ixs.ravel() * res
    py = ymin + iys.ravel() * res
    point_clear = grid.lookup(px, py)
    point_ok = point_clear >= need  # [nx*ny] in cell order iy*nx+ix
    cells = np.flatnonzero(point_ok)
    cells_clear = point_clear[cells]
    del point_clear
    cix, ciy = cells % nx, cells // nx
    src_l, dst_l, cost_l, prim_l = [], [], [], []
    n_prims = len(primitives.primitives)
    for i, prim in enumerate(primitives.primitives):
        if i % 8 == 0:
            progress(f"building the lattice: primitive {i + 1}/{n_prims} ({cells.size} points)")
        tix, tiy = cix + prim.dx, ciy + prim.dy
        inside = (tix >= 0) & (tix < nx) & (tiy >= 0) & (tiy < ny)
        cand = np.flatnonzero(inside)
        cand = cand[point_ok[tiy[cand] * nx + tix[cand]]]
        if cand.size == 0:
            continue
        sx = prim.samples[:, 0]
        sy = prim.samples[:, 1]
        moving = (np.abs(sx) > 1e-12) | (np.abs(sy) > 1e-12)
        if moving.any():
            # The bilinear clearance changes by at most sqrt(2) per metre (each axis by at most 1, the raster being
            # a distance field), so a start point clearer than need + 1.5 x the primitive's reach needs no samples:
            # the same edges as checking them all, in a fraction of the time on open maps.
            reach = float(np.hypot(sx[moving], sy[moving]).max())
            doubt = cand[cells_clear[cand] < need + 1.5 * reach]
            qx = px[cells[doubt]][:, None] + sx[moving][None, :]
            qy = py[cells[doubt]][:, None] + sy[moving][None, :]
            blocked = doubt[~(grid.lookup(qx, qy) >= need).all(axis=1)]
            cand = np.setdiff1d(cand, blocked, assume_unique=True)
        src = cells[cand] * NUM_HEADINGS + prim.start_heading
        dst = (tiy[cand] * nx + tix[cand]) * NUM_HEADINGS + prim.end_heading
        src_l.append(src)
        dst_l.append(dst)
        cost_l.append(np.full(src.shape, prim.cost))
        prim_l.append(np.full(src.shape, prim.id))
    n_states = nx * ny * NUM_HEADINGS
    src = np.concatenate(src_l) if src_l else np.zeros(0, np.int64)
    dst = np.concatenate(dst_l) if dst_l else np.zeros(0, np.int64)
    cost = np.concatenate(cost_l) if cost_l else np.zeros(0)
    prim = np.concatenate(prim_l) if prim_l else np.zeros(0, np.int32)
    # Keep the cheapest primitive per (source, target) pair: scipy would sum duplicate entries.
    order = np.lexsort((cost, dst, src))
    src, dst, cost, prim = src[order], dst[order], cost[order], prim[order]
    first = np.ones(src.shape, bool)
    first[1:] = (src[1:] != src[:-1]) | (dst[1:] != dst[:-1])
    src, dst, cost, prim = src[first], dst[first], cost[first], prim[first]
    valid = np.repeat(point_ok, NUM_HEADINGS)
    arrays: dict[str, np.ndarray] = {"valid": valid}
    for tag, rows, cols in (("fwd", src, dst), ("rev", dst, src)):
        order = np.argsort(rows, kind="stable")
        indptr = np.zeros(n_states + 1, np.int64)
        np.cumsum(np.bincount(rows, minlength=n_states), out=indptr[1:])
        arrays[f"{tag}_indptr"] = indptr.astype(np.int32 if indptr[-1] < 2**31 else np.int64)
        arrays[f"{tag}_indices"] = cols[order].astype(np.int32)
        arrays[f"{tag}_cost"] = cost[order].astype(np.float64)
        arrays[f"{tag}_prim"] = prim[order].astype(np.int16)
    return arrays, nx, ny

