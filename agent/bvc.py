"""Buffered Voronoi Cells (Zhou et al. 2017, as used by Arul & Manocha): the region a robot may move in this tick.

The cell of robot i is an intersection of half-planes, one per neighbour j. With
``a_ij = (p_j - p_i) / ||p_j - p_i||`` and ``d_ij = ||p_j - p_i||``::

    cell_i = { p | a_ijᵀ (p - p_i) <= (d_ij - R_i - R_j) / 2 - b_j   for every neighbour j }

where ``b_j = v_max_j * lag_j`` is the lag buffer: how far j can have moved since the data i holds about it. With
equal radii the offset reduces to ``d_ij / 2 - R``: the bisector pulled back towards i by its radius.

**The paper's printed formula has the wrong sign.** It writes ``(p - (p_i + p_j)/2)ᵀ p_ij + R_i ||p_ij|| <= 0`` with
``p_ij = p_i - p_j``; at ``p = p_i`` the left side is ``||p_ij||² / 2 + R_i ||p_ij|| > 0``, so p_i is never inside its
own cell. Using ``p_ji = p_j - p_i`` instead gives exactly the form above.

Why it is safe (no lag). Take p in cell_i and q in cell_j; j's plane for i has normal ``a_ji = -a_ij`` and the same
distance d. Adding the two constraints::

    a_ijᵀ (p - p_i) - a_ijᵀ (q - p_j) <= d - R_i - R_j
    a_ijᵀ (p - q) + a_ijᵀ (p_j - p_i) = a_ijᵀ (p - q) + d <= d - R_i - R_j
    =>  ||q - p|| >= a_ijᵀ (q - p) >= R_i + R_j

so any two robots that each stay inside their own cell never overlap, whatever point of the cell each picks.

Under lag i knows only ``p~_j`` with ``||p~_j - p_j|| <= b_j`` (and j knows ``p~_i``, ``||p~_i - p_i|| <= b_i``), so
the two planes come from different pairs of points and the sum above no longer applies directly. Compare i's plane
with the ideal lag-free one built from the true p_j: with ``a~ = (p~_j - p_i)/d~`` and ``d~ <= d + b_j``, any p in
i's cell that is within s of p_i satisfies::

    a_ijᵀ (p - p_i) = a~ᵀ (p - p_i) + (a_ij - a~)ᵀ (p - p_i)
                    <= d~/2 - (R_i + R_j)/2 - b_j + ||a_ij - a~|| s
                    <= d/2  - (R_i + R_j)/2 - b_j/2 + (2 b_j / d) s       (||a_ij - a~|| <= 2 b_j / d)

Half of the buffer pays for the offset error, the other half for the rotation of the normal as long as
``s <= d/4``. Then p lies in the ideal lag-free cell, and so does every point j can reach in its own (equally
buffered) cell; the lag-free sum gives ``||p - q|| >= R_i + R_j``. Since d >= R_i + R_j for robots not in contact,
a step per tick of at most ``(R_i + R_j)/4`` (0.15 m for two 0.3 m robots; 0.1 m at 1 m/s and dt = 0.1 s) is enough.
With half the buffer a randomized adversarial search finds overlaps of a third of a metre; with the full buffer
none.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from shapely.geometry import Polygon

try:  # the telemetry polygon's clipping loop, compiled when the package is installed (setup.py)
    from voronav.agent import _repair as _compiled
except ImportError:
    _compiled = None

COINCIDENT_EPS = 1e-9  # m: closer than this, two positions give no direction for the plane's normal


@dataclass(frozen=True)
class HalfPlanes:
    """A convex region ``{p | normals @ p <= offsets}``; no planes means the whole plane.

    ``origin`` (optional) is the robot position the cell was built for; telemetry uses it to bound the polygon.
    """

    normals: np.ndarray  # float64 [k, 2]
    offsets: np.ndarray  # float64 [k]
    origin: np.ndarray | None = None  # float64 [2]

    def __post_init__(self) -> None:
        normals = np.asarray(self.normals, dtype=np.float64).reshape(-1, 2)
        offsets = np.asarray(self.offsets, dtype=np.float64).reshape(-1)
        if normals.shape[0] != offsets.shape[0]:
            raise ValueError(f"{normals.shape[0]} normals but {offsets.shape[0]} offsets")
        # Frozen means frozen: a caller mutating the arrays in place would silently change a shared cell.
        normals.setflags(write=False)
        offsets.setflags(write=False)
        object.__setattr__(self, "normals", normals)
        object.__setattr__(self, "offsets", offsets)
        if self.origin is not None:
            origin = np.asarray(self.origin, dtype=np.float64).reshape(2)
            origin.setflags(write=False)
            object.__setattr__(self, "origin", origin)

    def __len__(self) -> int:
        return int(self.offsets.shape[0])

    def slack(self, points: np.ndarray) -> np.ndarray | float:
        """min over planes of ``offsets - normals · p`` (positive inside, +inf with no planes); one per point."""
        pts = np.asarray(points, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        if self.offsets.shape[0] == 0:
            out = np.full(flat.shape[0], np.inf)
        else:
            out = (self.offsets[None, :] - flat @ self.normals.T).min(axis=1)
        return float(out[0]) if pts.ndim == 1 else out.reshape(pts.shape[:-1])

    def contains(self, points: np.ndarray, tol: float = 0.0) -> np.ndarray | bool:
        """True where a point satisfies every plane (boundary included, relaxed by ``tol``)."""
        s = self.slack(points)
        return bool(s >= -tol) if isinstance(s, float) else s >= -tol

    def shrunk(self, margin: float) -> HalfPlanes:
        """The cell with every plane moved ``margin`` inwards (normals are unit for cells built here)."""
        n = self.normals  # |normal|, as np.linalg.norm(axis=1) computes it
        scale = np.sqrt(n[:, 0] * n[:, 0] + n[:, 1] * n[:, 1])
        return HalfPlanes.trusted(n, self.offsets - margin * scale, self.origin)

    @staticmethod
    def trusted(normals: np.ndarray, offsets: np.ndarray, origin: np.ndarray | None) -> HalfPlanes:
        """A cell from arrays already of its shapes and dtype (a cell's own, or float64 arrays made from them),
        without the constructor's conversions; the arrays are made read-only as the constructor makes them."""
        out = object.__new__(HalfPlanes)
        normals.setflags(write=False)
        offsets.setflags(write=False)
        object.__setattr__(out, "normals", normals)
        object.__setattr__(out, "offsets", offsets)
        object.__setattr__(out, "origin", origin)
        return out


def _per_neighbour(values, k: int) -> np.ndarray:
    """``values`` (a scalar or one per neighbour) as k float64 values."""
    if not k:
        return np.zeros(0)
    a = np.asarray(values, dtype=np.float64)
    return a if a.shape == (k,) else np.broadcast_to(a, (k,))


def buffered_voronoi_cell(p_i: Sequence[float] | np.ndarray, r_i: float, neighbours_p: np.ndarray,
                          neighbours_r: np.ndarray | Sequence[float], lag_buffer: np.ndarray | float = 0.0, *,
                          self_id: int | None = None, neighbour_ids: Sequence[int] | None = None) -> HalfPlanes:
    """Robot i's buffered Voronoi cell against its neighbours (see the module docstring for the formula).

    Coincident positions (closer than 1e-9 m) have no line of centres. The pair then gets the plane
    ``a·(p - p_i) <= -(R_i + R_j)/2 - b_j`` along the x axis, with ``a = +x`` if ``self_id < neighbour_id`` and
    ``-x`` otherwise, so the two robots pick opposite sides and their cells are still ``R_i + R_j`` apart (the sum
    argument holds unchanged). Without ids the axis is +x for both, which keeps each cell well defined but not the
    pair's separation: pass ids whenever robots can coincide.
    """
    p_i = np.asarray(p_i, dtype=np.float64).reshape(2)
    nbr = np.asarray(neighbours_p, dtype=np.float64).reshape(-1, 2)
    k = nbr.shape[0]
    r_j = _per_neighbour(neighbours_r, k)
    lag = _per_neighbour(lag_buffer, k)
    if not np.isfinite(p_i).all() or not np.isfinite(nbr).all():
        raise ValueError("positions must be finite")
    if r_i < 0 or (r_j < 0).any() or (lag < 0).any():
        raise ValueError("radii and lag buffers must be >= 0")
    if k == 0:
        return HalfPlanes(np.zeros((0, 2)), np.zeros(0), p_i)

    delta = nbr - p_i
    dist = np.hypot(delta[:, 0], delta[:, 1])
    coincident = dist < COINCIDENT_EPS
    normals = np.empty((k, 2))
    safe = np.where(coincident, 1.0, dist)
    normals[:] = delta / safe[:, None]
    if coincident.any():
        if neighbour_ids is not None and self_id is not None:
            ids = np.asarray(neighbour_ids).reshape(k)
            sign = np.where(self_id < ids, 1.0, -1.0)
        else:
            sign = np.ones(k)
        normals[coincident] = np.stack([sign[coincident], np.zeros(int(coincident.sum()))], axis=1)
    rel = np.where(coincident, 0.0, dist)
    rel_offsets = 0.5 * (rel - r_i - r_j) - lag  # relative to p_i, along the normal
    origin = p_i.view()  # read-only, as the constructor makes it (p_i may be a view of the caller's pose)
    origin.setflags(write=False)
    return HalfPlanes.trusted(normals, rel_offsets + normals @ p_i, origin)  # float64 (k, 2), (k,), (2,)


def paper_printed_cell(p_i: np.ndarray, r_i: float, neighbours_p: np.ndarray) -> HalfPlanes:
    """The BVC exactly as printed in the paper (wrong sign), kept only so tests can show why it is wrong.

    ``(p - (p_i+p_j)/2)ᵀ p_ij + R_i ||p_ij|| <= 0`` with ``p_ij = p_i - p_j``, rewritten as ``n·p <= o``.
    """
    p_i = np.asarray(p_i, dtype=np.float64).reshape(2)
    nbr = np.asarray(neighbours_p, dtype=np.float64).reshape(-1, 2)
    p_ij = p_i - nbr
    mid = 0.5 * (p_i + nbr)
    offsets = np.einsum("kd,kd->k", mid, p_ij) - r_i * np.hypot(p_ij[:, 0], p_ij[:, 1])
    return HalfPlanes(p_ij, offsets, p_i)


def _clip_convex(poly: np.ndarray, n: np.ndarray, o: float) -> np.ndarray:
    """Sutherland–Hodgman: the part of a convex polygon (vertices [m, 2], CCW) with ``n·p <= o``."""
    if poly.shape[0] == 0:
        return poly
    val = (poly[:, 0] * n[0] + poly[:, 1] * n[1]) - o  # written out (a matrix product may fuse): clip_box's bits
    inside = val <= 0.0
    if inside.all():
        return poly
    if not inside.any():
        return poly[:0]
    out: list[np.ndarray] = []
    m = poly.shape[0]
    for a in range(m):
        b = (a + 1) % m
        pa, pb, va, vb = poly[a], poly[b], val[a], val[b]
        if inside[a]:
            out.append(pa)
        if inside[a] != inside[b]:
            out.append(pa + (va / (va - vb)) * (pb - pa))
    return np.asarray(out).reshape(-1, 2)


def _clip_box_numpy(normals: np.ndarray, offsets: np.ndarray, bounds) -> np.ndarray:
    """The bounds box clipped by each half-plane in turn (agent/_repair.pyx's ``clip_box`` in numpy)."""
    xmin, ymin, xmax, ymax = bounds
    poly = np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]], dtype=np.float64)
    for n, o in zip(normals, offsets):
        poly = _clip_convex(poly, n, float(o))
        if poly.shape[0] < 3:
            break
    return poly


def cell_polygon(cell: HalfPlanes, bounds: tuple[float, float, float, float], *, max_radius: float | None = None,
                 centre: Sequence[float] | None = None) -> Polygon:
    """The cell clipped to the bounds box (and to a 32-gon of ``max_radius`` around ``centre`` or the cell's
    origin) as a shapely Polygon, possibly empty; for telemetry."""
    xmin, ymin, xmax, ymax = bounds
    normals = np.asarray(cell.normals, dtype=np.float64).reshape(-1, 2)
    offsets = np.asarray(cell.offsets, dtype=np.float64).reshape(-1)
    if max_radius is not None:
        c = np.asarray(centre if centre is not None else cell.origin, dtype=np.float64)
        if c.shape != (2,):
            raise ValueError("max_radius needs a centre: pass centre= or build the cell with an origin")
        # Circumscribed 32-gon: never cuts into the disk, so the drawn cell is never smaller than the real one.
        ang = np.linspace(0.0, 2 * np.pi, 32, endpoint=False)
        ring = np.column_stack([np.cos(ang), np.sin(ang)])
        normals = np.concatenate([normals, ring])
        offsets = np.concatenate([offsets, [float(n @ c + max_radius) for n in ring]])
    poly = None
    if _compiled is not None:
        poly = _compiled.clip_box(np.ascontiguousarray(normals), np.ascontiguousarray(offsets),
                                  float(xmin), float(ymin), float(xmax), float(ymax))
    if poly is None:
        poly = _clip_box_numpy(normals, offsets, bounds)
    if poly.shape[0] < 3:
        return Polygon()
    out = Polygon(poly)
    return out if out.is_valid and out.area > 0 else Polygon()


def max_step_inside(cell: HalfPlanes, p: Sequence[float] | np.ndarray, direction_unit: Sequence[float] | np.ndarray,
                    max_dist: float) -> float:
    """Largest d in [0, max_dist] with ``p + d·u`` inside the cell (the cell is convex, so the whole segment is);
    0 when p itself is outside."""
    return StepsFrom(cell, np.asarray(p, dtype=np.float64).reshape(2)).max_step(
        np.asarray(direction_unit, dtype=np.float64).reshape(2), max_dist)


class StepsFrom:
    """:func:`max_step_inside` from one point of one cell in several directions (the controller asks it for
    the stop and for each probe of the tick's arc): the slack of every plane at the point is computed once, the
    same values each time."""

    __slots__ = ("cell", "slack", "outside")

    def __init__(self, cell: HalfPlanes, p: np.ndarray) -> None:
        self.cell = cell
        self.slack = cell.offsets - cell.normals @ p if len(cell) else None
        self.outside = bool((self.slack < 0.0).any()) if self.slack is not None else False

    def max_step(self, u: np.ndarray, max_dist: float) -> float:
        """Largest d in [0, max_dist] with ``p + d·u`` inside the cell, for a unit ``u`` (float64, shape (2,))."""
        if max_dist <= 0.0:
            return 0.0
        if self.slack is None:
            return float(max_dist)
        if self.outside:
            return 0.0
        rate = self.cell.normals @ u
        ahead = rate > 0.0  # only planes the motion approaches can stop it
        if not ahead.any():
            return float(max_dist)
        return float(min(max_dist, (self.slack[ahead] / rate[ahead]).min()))


def furthest_inside_along_path(cell: HalfPlanes, xs: np.ndarray, ys: np.ndarray, start_index: int,
                               stop_index: int | None = None) -> int:
    """Algorithm 1's advance: the last index i such that samples start_index..i all lie in the cell, or
    start_index itself when that sample is already outside (the robot must not advance). With ``stop_index``
    only the samples up to it are looked at: the answer is the same whenever it is below ``stop_index``, and
    ``stop_index`` (or more) otherwise (a caller that takes the smaller of the two needs no more)."""
    xs = np.asarray(xs, dtype=np.float64)
    ys = np.asarray(ys, dtype=np.float64)
    n = xs.shape[0]
    if n == 0:
        raise ValueError("empty path")
    start = min(max(int(start_index), 0), n - 1)
    end = n if stop_index is None else min(n, max(int(stop_index), start) + 1)
    inside = np.atleast_1d(cell.contains(np.stack([xs[start:end], ys[start:end]], axis=1)))
    outside = np.flatnonzero(~inside)
    if outside.size == 0:
        return end - 1 if end < n else n - 1
    return start + max(int(outside[0]) - 1, 0)
