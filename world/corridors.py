"""Corridor detection from the map's clearance: the narrow passageways of the paper's Section V.

The paper builds its database of passageways by hand; we compute it. A corridor is one stretch of narrow space
between rooms and junctions, booked for one direction at a time.

**Wide and narrow.** A point of free space is *wide* if a disk wide enough for two robots side by side (diameter
``two_width``) fits around it somewhere, i.e. it lies in the morphological opening of free space by that disk.
What is free but not wide is *narrow*. One exception: a wide patch where that disk fits around one spot only
(all the centres it can take lie within one robot diameter of each other) is no room to wait or pass in but the
crossing of the narrow passages around it -- the middle of a ``+`` of 1 m aisles, whose diagonal is 1.41 m, is
such a patch -- and counts as narrow.

**The skeleton graph.** The part of the narrow region a robot's centre can be in (clearance at least the robot's
radius) is thinned to a one-cell-wide skeleton (Lam, Lee & Suen's thinning; topology-preserving). So that a
passage's skeleton runs cleanly out through its mouths, the thinning also sees the robot-centre space for
``one_width`` beyond the narrow region; the skeleton is then cut where it leaves the narrow region: a *mouth*.
Skeleton cells with three or more skeleton neighbours form *junctions*; what lies between junctions and mouths are
*stretches*. The graph is cleaned with rules in the robot's own sizes, until none applies:

- a stretch that ends blind (neither at a mouth nor at a junction) is a dead end and goes, repeatedly, so that
  dead-end slots and whole dead-end branches disappear: a corridor is a passage;
- a stretch between two junctions shorter than the larger junction's clearance lies inside that junction's
  largest empty disk: the two junctions are one (and that stretch part of its area);
- a loop at a junction shorter than twice its clearance encloses no obstacle (a thinning artefact);
- of several short stretches from one junction out through the same mouth only the longest is kept (the skeleton
  forks at a mouth);
- a stretch from a junction out to a room shorter than ``min_length`` (or than the junction's clearance) is the
  junction's own opening: it goes and the junction becomes a mouth;
- a junction left with two stretches is no junction: they join into one (a junction at a mouth stays a cut).

**Corridors.** Each remaining stretch is one corridor if one robot fits it (its clearance reaches
``one_width / 2``; narrow, so two cannot pass in it) and, for a passage on its own (room to room, no junction),
if at least ``min_length`` of it has walls on both sides. That length is one robot diameter by default: a
robot in a shorter gap (a gap in a thin wall, two pillar corners) always stands partly in the open, where the
one coming the other way meets it and they give way as anywhere else; from one diameter on a robot can be
wholly between walls, where the other can neither pass nor get round it, which is what a booking prevents. A
1 m door in a 1 m wall (a MovingAI door) is a corridor, however short.

Each corridor gets an id (ordered by position: top to bottom, then left to right), a centreline along the
skeleton (moved to the middle of the clearance ridge and smoothed), its two ends, its length and width (twice its
largest clearance outside the junction areas, plus a cell) and a polygon, the centreline buffered by half the
width with flat caps. At a mouth the centreline is carried on straight for as long as walls stand on both sides,
so that it spans the whole walled passage and stops where the room begins.

**Junctions.** A robot standing in a junction of 1 m aisles blocks every branch. So a junction belongs to every
stretch that meets it: each such corridor's centreline runs on straight to the junction's centre, and its polygon
also holds the junction's area (the largest empty disk there, with the cells of any short stretch merged into
it). A robot in a junction is therefore inside each adjoining corridor, and ``path_crossings`` reports a pass
through a junction as a crossing of every corridor meeting there: the ones the path travels along, in their
direction, and the others with the direction of the path's motion through the junction area along them. Two
robots meeting head-on in a corridor or at its junction need opposite bookings of one corridor; so do a robot
turning in a junction and one coming out of that branch towards it. Consecutive corridors of a path (a row of
aisle segments) adjoin with no room between them.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import shapely
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from shapely.geometry import LineString, MultiPoint, Point, Polygon
from shapely.ops import unary_union

from voronav.world.geometry import WorldMap, module_digest

if TYPE_CHECKING:
    from voronav.world.scenario import Scenario


@dataclass(frozen=True)
class Corridor:
    """One narrow passageway. ``ends[0]`` to ``ends[1]`` is its forward direction.

    ``junctions`` are the junction areas at its ends, as outlines (empty for a passage from room to room); the
    polygon is the centreline buffered by half the width (flat caps) together with those areas."""

    id: int
    centreline: tuple[tuple[float, float], ...]
    length: float
    width: float
    junctions: tuple[tuple[tuple[float, float], ...], ...] = field(default=())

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
        if self.junctions:
            poly = _one_polygon(unary_union([poly, *(Polygon(j) for j in self.junctions)]))
        shapely.prepare(poly)
        return poly

    @cached_property
    def body(self) -> Polygon:
        """The corridor without its junction areas: what a robot denied it must keep out of (the junctions stay
        open for the traffic across them)."""
        if not self.junctions:
            return self.polygon
        rest = self.line.buffer(self.width / 2, cap_style="flat").difference(
            unary_union([Polygon(j) for j in self.junctions]))
        return _one_polygon(rest) if not rest.is_empty else self.polygon

    @property
    def centre(self) -> tuple[float, float]:
        p = self.line.interpolate(0.5, normalized=True)
        return (p.x, p.y)

    @cached_property
    def bounds(self) -> tuple[float, float, float, float]:
        """The polygon's bounding box (xmin, ymin, xmax, ymax), computed once."""
        return tuple(float(v) for v in self.polygon.bounds)

    def contains(self, x: float, y: float) -> bool:
        """The polygon covers (x, y) (its boundary included); a point outside its bounding box is answered
        without building one (robots ask for every corridor each tick, and most are far away)."""
        x0, y0, x1, y1 = self.bounds
        if not (x0 <= x <= x1 and y0 <= y <= y1):
            return False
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


def scenario_corridors(sc: Scenario, *, use_cache: bool = True, cache_root: Path | None = None
                       ) -> tuple[Corridor, ...]:
    """The corridors of a scenario: what every process of a run derives (the world, the service, each robot),
    so they must come from this one definition to agree on every corridor's id.

    Cached on disk beside the lattices (``<cache>/corridors/<key>.json``), under a key of the map, the robot's
    radius and margin and this module's own source (a change to the detection is a new key): a fleet of 500
    robots then detects them once, not 500 times (0.4 s each on a 120 m warehouse). A damaged entry is detected
    again; what the file holds is exactly what detection returns (floats written as their shortest repr)."""
    if not use_cache:
        return detect_corridors(sc.world, sc.robot.radius, margin=sc.planner.margin)
    from voronav.agent.lattice import cache_dir

    key = corridor_key(sc.world, sc.robot.radius, sc.planner.margin)
    path = (cache_root or cache_dir()) / "corridors" / f"{key}.json"
    try:
        doc = json.loads(path.read_text())
        if doc.get("key") == key:
            return tuple(Corridor(int(c["id"]), tuple((float(x), float(y)) for x, y in c["centreline"]),
                                  float(c["length"]), float(c["width"]),
                                  tuple(tuple((float(x), float(y)) for x, y in j) for j in c["junctions"]))
                         for c in doc["corridors"])
    except (OSError, ValueError, KeyError, TypeError):
        pass  # none yet, or damaged: detected again and written below
    corridors = detect_corridors(sc.world, sc.robot.radius, margin=sc.planner.margin)
    doc = {"key": key, "corridors": [{"id": c.id, "centreline": c.centreline, "length": c.length, "width": c.width,
                                      "junctions": c.junctions} for c in corridors]}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key}-", dir=path.parent)
        try:
            with os.fdopen(fd, "w") as f:
                json.dump(doc, f)
            os.replace(tmp, path)  # atomic: a concurrent reader sees the old file or the whole new one
        finally:
            Path(tmp).unlink(missing_ok=True)
    except OSError:
        pass  # a read-only cache only costs the next process the detection
    return corridors


def corridor_key(world: WorldMap, robot_radius: float, margin: float) -> str:
    """Cache key of a map's corridors: the map, the robot's size and this module's source."""
    h = hashlib.sha256()
    h.update(f"{world.digest()}|{robot_radius:.9f}|{margin:.9f}|{module_digest(__file__)}".encode())
    return h.hexdigest()[:20]


def detect_corridors(world: WorldMap, robot_radius: float, *, margin: float = 0.05, min_length: float | None = None,
                     resolution: float = 0.05) -> tuple[Corridor, ...]:
    """The narrow passageways of ``world`` for robots of ``robot_radius`` (see the module docstring).

    ``min_length`` (default: one robot diameter) applies to a passage on its own, mouth to mouth."""
    if min_length is None:
        min_length = 2 * robot_radius
    grid = world.rasterize(resolution)
    res = grid.resolution
    clear = grid.clearance.astype(np.float64)
    free = ~grid.occupied & (clear > 0)
    one_width = 2 * (robot_radius + margin)
    two_width = 4 * robot_radius + 2 * margin
    wide = _wide_region(free, clear, res, two_width, 2 * robot_radius)
    narrow = free & ~wide
    fit = free & (clear >= robot_radius)  # where a robot's centre can be
    core = narrow & fit
    if not core.any():
        return ()
    # the thinning domain: the robot-centre space of the narrow region and of one_width beyond it
    rows, cols = np.nonzero(core)
    pad = int(np.ceil(one_width / res)) + 2
    r0, r1 = max(0, rows.min() - pad), min(core.shape[0], rows.max() + pad + 1)
    c0, c1 = max(0, cols.min() - pad), min(core.shape[1], cols.max() + pad + 1)
    win = (slice(r0, r1), slice(c0, c1))
    core_w, fit_w, clear_w, wide_w = core[win], fit[win], clear[win], wide[win]
    near = ndimage.distance_transform_edt(~core_w) * res <= one_width
    skel = _thin(fit_w & near)
    wide_labels, _ = ndimage.label(wide_w, structure=np.ones((3, 3), bool))
    graph = _SkeletonGraph(skel, core_w, clear_w, wide_labels, res, min_length)
    graph.simplify()
    origin = (grid.origin[0] + (c0 + 0.5) * res, grid.origin[1] + (r0 + 0.5) * res)
    occupied = np.ones((r1 - r0 + 2, c1 - c0 + 2), bool)  # outside the window counts as blocked
    occupied[1:-1, 1:-1] = ~free[win]
    found: list[tuple[tuple, Corridor]] = []
    for stretch in graph.stretches():
        corridor = _describe(stretch, graph, origin, res, occupied, one_width, min_length)
        if corridor is None:
            continue
        cx, cy = corridor.centre
        found.append(((-round(cy, 1), round(cx, 1)), corridor))
    found.sort(key=lambda item: item[0])
    return tuple(Corridor(i, c.centreline, c.length, c.width, c.junctions) for i, (_, c) in enumerate(found))


# ------------------------------------------------------------------------------------------------ regions
def _wide_region(free: np.ndarray, clear: np.ndarray, res: float, two_width: float,
                 min_extent: float) -> np.ndarray:
    """The opening of free space by a disk of diameter ``two_width``, without the patches where that disk fits
    around one spot only (its centres all within ``min_extent`` of each other)."""
    centres = clear >= two_width / 2
    if not centres.any():
        return np.zeros_like(free)
    wide = (ndimage.distance_transform_edt(~centres) * res <= two_width / 2 + 1e-9) & free
    labels, n = ndimage.label(wide, structure=np.ones((3, 3), bool))
    boxes = ndimage.find_objects(np.where(centres, labels, 0), max_label=n)
    spot = np.zeros(n + 1, bool)
    for lab, sl in enumerate(boxes, start=1):
        if sl is not None:
            extent = res * np.hypot(sl[0].stop - sl[0].start - 1, sl[1].stop - sl[1].start - 1)
            spot[lab] = extent < min_extent
    return wide & ~spot[labels]


# ---------------------------------------------------------------------------------------------- thinning


def _thinning_luts() -> tuple[np.ndarray, np.ndarray]:
    """Deletion tables of the two subiterations of Lam, Lee & Suen's thinning (IEEE PAMI 1992, Guo-Hall A1),
    indexed by the neighbour code: bit k set for ring position k (E, NE, N, NW, W, SW, S, SE), rows upwards."""
    def bits(n: int) -> list[bool]:
        return [bool(n >> i & 1) for i in range(8)]

    def g1(b: list[bool]) -> bool:  # exactly one 8-connected run of neighbours
        return sum(1 for i in (0, 2, 4, 6) if not b[i] and (b[i + 1] or b[(i + 2) % 8])) == 1

    def g2(b: list[bool]) -> bool:  # not an end point, not interior
        n1 = sum(1 for k in (1, 3, 5, 7) if b[k] or b[k - 1])
        n2 = sum(1 for k in (1, 3, 5, 7) if b[k] or b[(k + 1) % 8])
        return min(n1, n2) in (2, 3)

    def g3(b: list[bool]) -> bool:
        return not ((b[1] or b[2] or not b[7]) and b[0])

    def g3p(b: list[bool]) -> bool:
        return not ((b[5] or b[6] or not b[3]) and b[4])

    first = np.array([g1(bits(n)) and g2(bits(n)) and g3(bits(n)) for n in range(256)])
    second = np.array([g1(bits(n)) and g2(bits(n)) and g3p(bits(n)) for n in range(256)])
    return first, second


_THIN_LUTS = _thinning_luts()


def _thin(mask: np.ndarray) -> np.ndarray:
    """One-cell-wide, topology-preserving skeleton of ``mask`` (8-connected).

    The two subiterations look only at cells whose neighbourhood changed since that subiteration last looked at
    them (the others would get the same answer), which makes the result that of the plain algorithm."""
    h, w = mask.shape
    img = np.zeros((h + 2, w + 2), np.uint8)
    img[1:-1, 1:-1] = mask
    flat = img.ravel()
    step = w + 2
    offsets = np.array([1, step + 1, step, step - 1, -1, -step - 1, -step, -step + 1])  # E NE N NW W SW S SE
    slot = np.zeros(flat.size, np.int64)

    def unique(cells: np.ndarray) -> np.ndarray:  # without sorting: each cell once
        slot[cells] = np.arange(cells.size)
        return cells[slot[cells] == np.arange(cells.size)]

    pending = [np.flatnonzero(flat)] * 2
    while pending[0].size or pending[1].size:
        for sub, lut in enumerate(_THIN_LUTS):
            cells = pending[sub]
            cells = cells[flat[cells] > 0]
            code = np.zeros(cells.size, np.int64)
            for bit, off in enumerate(offsets):
                code |= flat[cells + off].astype(np.int64) << bit
            gone = cells[lut[code]]
            flat[gone] = 0
            touched = (gone[:, None] + offsets[None, :]).ravel()
            touched = unique(touched[flat[touched] > 0])
            pending[sub] = touched
            if touched.size:
                pending[1 - sub] = unique(np.concatenate([pending[1 - sub], touched]))
    return img[1:-1, 1:-1].astype(bool)


# ------------------------------------------------------------------------------------------ skeleton graph
JUNCTION, MOUTH, CUT = "junction", "mouth", "cut"  # what a stretch's end is


@dataclass
class _Node:
    """A junction (cells of the skeleton with three or more neighbours, and short stretches merged into it) or a
    stretch's free end (``cells`` is that one cell; ``mouth`` tells whether it leaves the narrow region)."""

    cells: list[int]
    junction: bool
    mouth: bool = False
    wide_label: int = 0
    merged: list[list[int]] = field(default_factory=list)  # cell chains of short stretches merged into it
    centre: int = -1
    clearance: float = 0.0


@dataclass
class _Edge:
    u: int
    v: int
    cells: np.ndarray  # ordered from u to v (flat indices into the window)
    length: float


class _SkeletonGraph:
    """Junctions, mouths and the stretches between them, from a skeleton cut at the narrow region's edge."""

    def __init__(self, skel: np.ndarray, core: np.ndarray, clear: np.ndarray, wide_labels: np.ndarray,
                 res: float, stub: float) -> None:
        self.shape = skel.shape
        self.res = res
        self.stub = stub  # a stretch from a junction out to a room shorter than this is the junction's mouth
        self.clear = clear.ravel()
        inside = skel & core
        # a cell of the skeleton inside the narrow region next to one outside it is where it leaves by a mouth
        outside = skel & ~core
        exit_ = inside & ndimage.binary_dilation(outside, structure=np.ones((3, 3), bool))
        self.wide_labels = wide_labels
        idx = np.flatnonzero(inside.ravel())
        self.nodes: dict[int, _Node] = {}
        self.edges: dict[int, _Edge] = {}
        self._next_node = 0
        self._next_edge = 0
        if idx.size == 0:
            return
        n = idx.size
        pid = np.full(skel.size, -1, np.int64)
        pid[idx] = np.arange(n)
        pid2 = pid.reshape(self.shape)
        a_list, b_list, w_list = [], [], []
        h, wd = self.shape
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):  # each pair of 8-neighbours once
            src = pid2[0:h - dr, max(0, -dc):wd - max(0, dc)]
            dst = pid2[dr:h, max(0, dc):wd - max(0, -dc)]
            ok = (src >= 0) & (dst >= 0)
            a_list.append(src[ok])
            b_list.append(dst[ok])
            w_list.append(np.full(int(ok.sum()), res * (np.sqrt(2.0) if dr and dc else 1.0)))
        a, b, w = np.concatenate(a_list), np.concatenate(b_list), np.concatenate(w_list)
        degree = np.bincount(np.concatenate([a, b]), minlength=n)
        is_junction = degree >= 3
        jmask = np.zeros(skel.size, bool)
        jmask[idx[is_junction]] = True
        jlabels, _ = ndimage.label(jmask.reshape(self.shape), structure=np.ones((3, 3), bool))
        jlab = jlabels.ravel()[idx]  # junction label of each skeleton cell (0: not a junction)
        junction_node = {lab: self._add_node(_Node(list(map(int, cells)), junction=True))
                         for lab, cells in _groups(jlab[is_junction], idx[is_junction]).items()}
        # stretches: the skeleton without its junction cells, ordered along themselves by a double sweep
        keep = (~is_junction[a]) & (~is_junction[b])
        m = coo_matrix((w[keep], (a[keep], b[keep])), shape=(n, n)).tocsr()
        blabels, nb = ndimage.label((inside.ravel() & ~jmask).reshape(self.shape), structure=np.ones((3, 3), bool))
        blab = blabels.ravel()[idx]
        if nb == 0:
            return
        order = np.argsort(blab, kind="stable")
        starts = np.searchsorted(blab[order], np.arange(1, nb + 2))
        members = [order[starts[k]:starts[k + 1]] for k in range(nb)]
        seeds = np.array([mem[0] for mem in members])
        d0 = dijkstra(m, directed=False, indices=seeds, min_only=True)
        far = np.array([mem[np.argmax(np.where(np.isfinite(d0[mem]), d0[mem], -1))] for mem in members])
        d1 = dijkstra(m, directed=False, indices=far, min_only=True)
        # contacts of stretch cells with junction cells
        contact_a = np.concatenate([a[~keep], b[~keep]])
        contact_b = np.concatenate([b[~keep], a[~keep]])
        sel = (~is_junction[contact_a]) & is_junction[contact_b]
        ca, cb = contact_a[sel], contact_b[sel]
        contacts: dict[int, list[tuple[float, int]]] = {}
        for cell, jcell in zip(ca.tolist(), cb.tolist()):
            contacts.setdefault(int(blab[cell]), []).append((float(d1[cell]), junction_node[int(jlab[jcell])]))
        is_exit = exit_.ravel()[idx]
        for k, mem in enumerate(members, start=1):
            mem = mem[np.argsort(d1[mem], kind="stable")]
            cells = idx[mem]
            length = float(d1[mem[-1]]) + res
            touch = sorted(contacts.get(k, []))
            u = v = None
            if touch:
                half = float(d1[mem[-1]]) / 2
                first = [t for t in touch if t[0] <= half]
                last = [t for t in touch if t[0] > half]
                if len(touch) >= 2 and (not first or not last):
                    first, last = touch[:1], touch[-1:]  # a short stretch between two junctions (or a loop)
                if first:
                    u = first[0][1]
                if last:
                    v = last[-1][1]
            if u is None:
                u = self._free_end(mem[:3], idx, is_exit)
            if v is None:
                v = self._free_end(mem[-3:], idx, is_exit)
            self._add_edge(u, v, cells, length)
        for node in self.nodes.values():
            self._centre(node)

    # ---------------------------------------------------------------- building
    def _add_node(self, node: _Node) -> int:
        k = self._next_node
        self._next_node += 1
        self.nodes[k] = node
        return k

    def _add_edge(self, u: int, v: int, cells: np.ndarray, length: float) -> int:
        k = self._next_edge
        self._next_edge += 1
        self.edges[k] = _Edge(u, v, np.asarray(cells, np.int64), float(length))
        return k

    def _free_end(self, mem: np.ndarray, idx: np.ndarray, is_exit: np.ndarray) -> int:
        hits = mem[is_exit[mem]]
        cell = int(idx[hits[0]] if hits.size else idx[mem[0]])
        mouth = bool(hits.size)
        node = _Node([cell], junction=False, mouth=mouth, wide_label=self._wide_near(cell) if mouth else 0)
        node.centre, node.clearance = cell, float(self.clear[cell])
        return self._add_node(node)

    def _wide_near(self, cell: int, reach: int = 4) -> int:
        """The wide component nearest to a cell (0 if none within ``reach`` cells)."""
        r, c = divmod(int(cell), self.shape[1])
        r0, c0 = max(0, r - reach), max(0, c - reach)
        box_ = self.wide_labels[r0:r + reach + 1, c0:c + reach + 1]
        rr, cc = np.nonzero(box_)
        if rr.size == 0:
            return 0
        k = int(np.argmin((rr + r0 - r) ** 2 + (cc + c0 - c) ** 2))
        return int(box_[rr[k], cc[k]])

    def _centre(self, node: _Node) -> None:
        cells = np.asarray(node.cells, np.int64)
        best = cells[np.argmax(self.clear[cells])]
        node.centre, node.clearance = int(best), float(self.clear[best])

    def ridge_points(self, cells: np.ndarray) -> np.ndarray:
        """(column, row) of cells moved to the middle of the clearance ridge they are on: the mean of the cell and
        its neighbours of (nearly) the same clearance. Two cells of equal clearance side by side (a passage an even
        number of cells wide) give the point between them."""
        cells = np.asarray(cells, np.int64)
        h, w = self.shape
        r, c = np.divmod(cells, w)
        base = self.clear[cells]
        sr = np.zeros(cells.size)
        sc = np.zeros(cells.size)
        cnt = np.zeros(cells.size)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                ok = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
                val = np.full(cells.size, -1.0)
                val[ok] = self.clear[rr[ok] * w + cc[ok]]
                use = val >= base - 0.25 * self.res
                sr += use * dr
                sc += use * dc
                cnt += use
        return np.stack([c + sc / cnt, r + sr / cnt], axis=1)

    def xy(self, cell: int) -> tuple[float, float]:
        """Window cell -> (column, row) offsets in cells (the caller maps them to metres)."""
        r, c = divmod(int(cell), self.shape[1])
        return float(c), float(r)

    def _dist(self, c1: int, c2: int) -> float:
        r1, q1 = divmod(int(c1), self.shape[1])
        r2, q2 = divmod(int(c2), self.shape[1])
        return self.res * float(np.hypot(r1 - r2, q1 - q2))

    # ---------------------------------------------------------------- cleaning
    def degree(self) -> dict[int, int]:
        deg = {k: 0 for k in self.nodes}
        for e in self.edges.values():
            deg[e.u] += 1
            deg[e.v] += 1
        return deg

    def _incident(self) -> dict[int, list[int]]:
        inc: dict[int, list[int]] = {k: [] for k in self.nodes}
        for k, e in self.edges.items():
            inc[e.u].append(k)
            if e.v != e.u:
                inc[e.v].append(k)
        return inc

    def simplify(self) -> None:
        """Apply the cleaning rules of the module docstring until none applies."""
        for _ in range(10_000):
            if not (self._drop_dead_ends() | self._drop_small_loops() | self._merge_close_junctions()
                    | self._join_through() | self._merge_mouth_forks() | self._junctions_at_mouths()):
                break
        for k in [k for k, d in self.degree().items() if d == 0]:
            del self.nodes[k]

    def _drop_dead_ends(self) -> bool:
        changed = False
        while True:
            deg = self.degree()
            dead = [k for k, e in self.edges.items()
                    if any(deg[w] == 1 and not self.nodes[w].mouth for w in (e.u, e.v))
                    or (e.u == e.v and deg[e.u] == 2 and not self.nodes[e.u].mouth)]
            if not dead:
                return changed
            for k in dead:
                del self.edges[k]
            changed = True

    def _drop_small_loops(self) -> bool:
        small = [k for k, e in self.edges.items() if e.u == e.v and e.length < 2 * self.nodes[e.u].clearance]
        for k in small:
            e = self.edges.pop(k)
            self.nodes[e.u].merged.append(list(map(int, e.cells)))
        return bool(small)

    def _merge_close_junctions(self) -> bool:
        changed = False
        for k in list(self.edges):
            e = self.edges.get(k)
            if e is None or e.u == e.v:
                continue
            nu, nv = self.nodes[e.u], self.nodes[e.v]
            if not (nu.junction and nv.junction) or e.length >= max(nu.clearance, nv.clearance):
                continue
            del self.edges[k]
            nu.cells += nv.cells
            nu.merged += nv.merged + [list(map(int, e.cells))]
            nu.mouth = nu.mouth or nv.mouth
            nu.wide_label = nu.wide_label or nv.wide_label
            for other in self.edges.values():
                if other.u == e.v:
                    other.u = e.u
                if other.v == e.v:
                    other.v = e.u
            del self.nodes[e.v]
            self._centre(nu)
            changed = True
        return changed

    def _terminal_mouth_edges(self, deg: dict[int, int]) -> dict[int, list[tuple[int, int]]]:
        """Junction -> [(edge, the mouth end)] for stretches from a junction straight out through a mouth."""
        out: dict[int, list[tuple[int, int]]] = {}
        for k, e in self.edges.items():
            for j, w in ((e.u, e.v), (e.v, e.u)):
                if j != w and self.nodes[j].junction and not self.nodes[w].junction and self.nodes[w].mouth \
                        and deg[w] == 1:
                    out.setdefault(j, []).append((k, w))
        return out

    def _merge_mouth_forks(self) -> bool:
        changed = False
        deg = self.degree()
        for j, spurs in self._terminal_mouth_edges(deg).items():
            if len(spurs) < 2 or deg[j] < 3:
                continue
            radius = 2 * self.nodes[j].clearance
            spurs = sorted(spurs, key=lambda s: -self.edges[s[0]].length)
            kept: list[tuple[int, int]] = []
            for k, w in spurs:
                same = [kw for kw in kept if self.nodes[kw[1]].wide_label == self.nodes[w].wide_label
                        and self._dist(self.nodes[kw[1]].centre, self.nodes[w].centre) < radius]
                if same and deg[j] >= 3:
                    del self.edges[k]  # a fork of the skeleton at the mouth, not a second way out
                    deg[j] -= 1
                    deg[w] -= 1
                    changed = True
                else:
                    kept.append((k, w))
        return changed

    def _junctions_at_mouths(self) -> bool:
        changed = False
        deg = self.degree()
        for j, spurs in self._terminal_mouth_edges(deg).items():
            node = self.nodes[j]
            limit = max(node.clearance, self.stub)
            for k, w in sorted(spurs, key=lambda s: self.edges[s[0]].length):
                if self.edges[k].length >= limit or not (deg[j] >= 3 or node.mouth and deg[j] >= 2):
                    continue
                # shorter than a robot (or within the junction's empty disk): the junction is at the mouth
                del self.edges[k]
                node.mouth = True
                node.wide_label = node.wide_label or self.nodes[w].wide_label
                deg[j] -= 1
                deg[w] -= 1
                changed = True
        return changed

    def _join_through(self) -> bool:
        changed = False
        inc = self._incident()
        for j in list(inc):
            ks = inc.get(j)
            node = self.nodes.get(j)
            if node is None or ks is None or not node.junction or node.mouth or len(ks) != 2:
                continue  # a junction at a mouth stays a cut
            e1, e2 = self.edges[ks[0]], self.edges[ks[1]]
            if e1.u == e1.v or e2.u == e2.v:
                continue
            a_cells = e1.cells if e1.v == j else e1.cells[::-1]
            a_end = e1.u if e1.v == j else e1.v
            b_cells = e2.cells if e2.u == j else e2.cells[::-1]
            b_end = e2.v if e2.u == j else e2.u
            middle = self._bridge(int(a_cells[-1]), node, int(b_cells[0]))
            cells = np.concatenate([a_cells, middle, b_cells])
            length = e1.length + e2.length + self._chain_length(np.concatenate([a_cells[-1:], middle, b_cells[:1]]))
            old = set(ks)
            del self.edges[ks[0]], self.edges[ks[1]]
            new = self._add_edge(a_end, b_end, cells, length)
            for end in {a_end, b_end}:
                inc[end] = [k for k in inc[end] if k not in old] + [new]
            del self.nodes[j], inc[j]
            changed = True
        return changed

    def _bridge(self, a: int, node: _Node, b: int) -> np.ndarray:
        """Cells of a dissolved junction, in order from the end of one stretch to the start of the next."""
        cells = np.asarray(node.cells, np.int64)
        ra, ca = divmod(a, self.shape[1])
        rb, cb = divmod(b, self.shape[1])
        rr, cc = np.divmod(cells, self.shape[1])
        da = np.hypot(rr - ra, cc - ca)
        db = np.hypot(rr - rb, cc - cb)
        return cells[np.argsort(da - db, kind="stable")]

    def _chain_length(self, cells: np.ndarray) -> float:
        if cells.size < 2:
            return 0.0
        rr, cc = np.divmod(cells, self.shape[1])
        return self.res * float(np.hypot(np.diff(rr), np.diff(cc)).sum())

    # ---------------------------------------------------------------- result
    def stretches(self) -> list[tuple[_Edge, str, str]]:
        """Every stretch with what each end is: ``junction``, ``mouth`` or ``cut`` (where a loop from a junction
        back to itself is split in two, so that each half runs from one place to another)."""
        deg = self.degree()
        out: list[tuple[_Edge, str, str]] = []

        def kind(k: int) -> str:
            return JUNCTION if deg[k] >= 2 and self.nodes[k].junction else MOUTH

        for e in self.edges.values():
            if e.u == e.v:
                half = e.cells.size // 2
                if half >= 2:
                    out.append((_Edge(e.u, -1, e.cells[:half], e.length / 2), kind(e.u), CUT))
                    out.append((_Edge(-1, e.v, e.cells[half:], e.length / 2), CUT, kind(e.v)))
                continue
            out.append((e, kind(e.u), kind(e.v)))
        return out

    def junction_outline(self, k: int, to_xy) -> Polygon:
        """The area of junction ``k``: its largest empty disk, with the cells of the short stretches merged in."""
        node = self.nodes[k]
        x, y = to_xy(node.centre)
        parts = [Point(x, y).buffer(node.clearance, quad_segs=8)]
        for chain in node.merged:
            chain = np.asarray(chain, np.int64)
            if chain.size == 0:
                continue
            r = float(self.clear[chain].max())
            pts = [to_xy(c) for c in chain[:: max(1, chain.size // 8)]] + [to_xy(chain[-1])]
            geom = LineString(pts) if len(set(pts)) > 1 else Point(pts[0])
            parts.append(geom.buffer(r, quad_segs=8))
        cells = np.asarray(node.cells, np.int64)
        if cells.size > 1:
            pts = MultiPoint([to_xy(c) for c in cells])
            parts.append(pts.convex_hull.buffer(float(self.clear[cells].min()), quad_segs=8))
        return _one_polygon(unary_union(parts).simplify(self.res / 2))


def _groups(keys: np.ndarray, values: np.ndarray) -> dict[int, np.ndarray]:
    order = np.argsort(keys, kind="stable")
    keys, values = keys[order], values[order]
    uniq, starts = np.unique(keys, return_index=True)
    bounds = list(starts) + [keys.size]
    return {int(u): values[bounds[i]:bounds[i + 1]] for i, u in enumerate(uniq)}


def _one_polygon(geom) -> Polygon:
    if isinstance(geom, Polygon):
        return geom
    parts = [g for g in getattr(geom, "geoms", []) if isinstance(g, Polygon)]
    if not parts:
        return Polygon()
    return max(parts, key=lambda g: g.area)


# ------------------------------------------------------------------------------------------- description
def _describe(stretch: tuple[_Edge, str, str], graph: _SkeletonGraph, origin: tuple[float, float], res: float,
              occupied: np.ndarray, one_width: float, min_length: float) -> Corridor | None:
    """The corridor of one stretch: centreline, width, junction areas (None if no robot fits it, or it is a
    passage on its own with less than ``min_length`` between walls)."""
    edge, *kinds = stretch
    cells = edge.cells
    clear = graph.clear[cells]
    if clear.max() < one_width / 2:
        return None  # no robot fits with its margin
    pts = graph.ridge_points(cells) * res + np.asarray(origin)
    # width: the widest the stretch gets outside the junction areas at its ends
    away = np.ones(cells.size, bool)
    centres: list[np.ndarray | None] = []
    for kind, node_id in zip(kinds, (edge.u, edge.v)):
        if kind == JUNCTION:
            node = graph.nodes[node_id]
            centre = graph.ridge_points(np.array([node.centre]))[0] * res + np.asarray(origin)
            away &= np.hypot(*(pts - centre).T) > node.clearance
            centres.append(centre)
        else:
            centres.append(None)
    width = 2 * float((clear[away] if away.any() else clear).max()) + res
    # inside a junction's empty disk the skeleton bends to the junction's centre: the stretch's own line stops
    # there and is carried on straight
    if away.sum() >= 2:
        pts = pts[away]
    line = _smooth(pts, res)
    if line.shape[0] < 2 and centres[0] is not None and centres[1] is not None:
        line = np.vstack([centres[0], centres[1]])
    if line.shape[0] < 2 or np.allclose(line[0], line[-1]):
        return None
    # at a junction, carry the centreline on straight to the junction's centre (its foot on the line); at a
    # mouth, on to where the walls stop
    head = _to_junction(line, centres[0]) if kinds[0] == JUNCTION else \
        _to_mouth(line, width, res, origin, occupied) if kinds[0] == MOUTH else np.empty((0, 2))
    tail = _to_junction(line[::-1], centres[1]) if kinds[1] == JUNCTION else \
        _to_mouth(line[::-1], width, res, origin, occupied) if kinds[1] == MOUTH else np.empty((0, 2))
    ls = LineString(np.vstack([head, line, tail[::-1]])).simplify(res / 2)
    coords = [(float(a), float(b)) for a, b in ls.coords]
    if len(coords) < 2:
        return None
    length = float(ls.length)
    if kinds == [MOUTH, MOUTH] and _walled_length(ls, width, res, origin, occupied) < min_length:
        return None  # no robot is ever wholly between its walls: a gap, not a passage
    (x0, y0), (x1, y1) = coords[0], coords[-1]
    dx, dy = x1 - x0, y1 - y0
    if (dy < 0) if abs(dy) > abs(dx) else (dx < 0):  # bottom to top for vertical corridors, left to right else
        coords.reverse()

    def to_xy(cell: int) -> tuple[float, float]:
        c, r = graph.xy(cell)
        return (origin[0] + c * res, origin[1] + r * res)

    junctions = []
    for kind, node_id in zip(kinds, (edge.u, edge.v)):
        if kind == JUNCTION:
            outline = graph.junction_outline(node_id, to_xy)
            if not outline.is_empty:
                junctions.append(tuple((float(a), float(b)) for a, b in outline.exterior.coords))
    return Corridor(-1, tuple(coords), length, width, tuple(junctions))


def _blocked(p: np.ndarray, origin: tuple[float, float], res: float, occupied: np.ndarray) -> np.ndarray:
    """Whether the window cells under points ``p`` [..., 2] are blocked (outside the window counts as blocked)."""
    j = np.floor((p[..., 0] - origin[0]) / res + 0.5).astype(np.int64) + 1
    i = np.floor((p[..., 1] - origin[1]) / res + 0.5).astype(np.int64) + 1
    ok = (i >= 0) & (i < occupied.shape[0]) & (j >= 0) & (j < occupied.shape[1])
    out = np.ones(p.shape[:-1], bool)
    out[ok] = occupied[i[ok], j[ok]]
    return out


def _walled_length(line: LineString, width: float, res: float, origin: tuple[float, float],
                   occupied: np.ndarray) -> float:
    """How much of the centreline has walls on both sides within half the width (perpendicular to it)."""
    n = max(2, int(np.ceil(line.length / res)) + 1)
    at = np.linspace(0.0, line.length, n)
    pts = np.array([line.interpolate(a).coords[0] for a in at])
    tangent = np.gradient(pts, axis=0)
    tangent /= np.maximum(np.hypot(*tangent.T), 1e-12)[:, None]
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    reach = np.arange(1, int(np.ceil((width / 2 + res) / res)) + 1) * res
    left = _blocked(pts[:, None, :] + reach[None, :, None] * normal[:, None, :], origin, res, occupied).any(axis=1)
    right = _blocked(pts[:, None, :] - reach[None, :, None] * normal[:, None, :], origin, res, occupied).any(axis=1)
    return float((left & right).sum()) * line.length / (n - 1) if n > 1 else 0.0


def _smooth(pts: np.ndarray, res: float) -> np.ndarray:
    """The skeleton cells as a line: a moving average over ~0.5 m, its ends kept."""
    if pts.shape[0] < 3:
        return pts
    k = max(1, min(int(round(0.25 / res)), (pts.shape[0] - 1) // 2))
    kernel = np.ones(2 * k + 1) / (2 * k + 1)
    padded = np.pad(pts, ((k, k), (0, 0)), mode="edge")
    smooth = np.stack([np.convolve(padded[:, d], kernel, mode="valid") for d in range(2)], axis=1)
    smooth[0], smooth[-1] = pts[0], pts[-1]
    return smooth


def _outwards(line: np.ndarray) -> np.ndarray | None:
    """The unit direction in which ``line`` leaves its first point: from a point up to 0.5 m back along it."""
    seg = np.hypot(*np.diff(line, axis=0).T)
    along = np.concatenate([[0.0], np.cumsum(seg)])
    back = line[min(int(np.searchsorted(along, min(0.5, along[-1]))), line.shape[0] - 1)]
    d = line[0] - back
    norm = float(np.hypot(*d))
    return d / norm if norm > 1e-9 else None


def _to_junction(line: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """The point before ``line[0]`` where the line, carried on straight, comes nearest to a junction's centre."""
    d = _outwards(line)
    if d is None:
        return np.empty((0, 2))
    ahead = float((centre - line[0]) @ d)
    return (line[0] + ahead * d)[None, :] if ahead > 0 else np.empty((0, 2))


def _to_mouth(line: np.ndarray, width: float, res: float, origin: tuple[float, float],
              occupied: np.ndarray) -> np.ndarray:
    """Points beyond ``line[0]`` (outwards, nearest first reversed so they precede it) for as long as walls stand on
    both sides at half the width and the centre is free: the rest of the walled passage up to the room."""
    end = line[0]
    d = _outwards(line)
    if d is None:
        return np.empty((0, 2))
    n = np.array([-d[1], d[0]])
    side = width / 2 + res
    steps = np.arange(1, int(2 * width / res) + 2)[:, None] * res
    q = end + steps * d

    walled = _blocked(q + side * n, origin, res, occupied) & _blocked(q - side * n, origin, res, occupied) \
        & ~_blocked(q, origin, res, occupied)
    stop = int(np.argmin(walled)) if not walled.all() else walled.size
    return q[:stop][::-1]
