"""Foxglove ``foxglove.SceneUpdate`` messages as JSON-ready dicts: the map, robots, paths, BVCs and corridors;
and ``foxglove.Log`` lines (what Foxglove's Log panel lists).

Pure: no IO except reading the shipped schemas (``world/data/foxglove/SceneUpdate.json`` and
``world/data/schemas/foxglove.Log.json``, MIT, foxglove-sdk).
Every entity carries all the array fields the schema requires (empty when unused), so each message validates.
Everything is drawn in the ``map`` frame on the z = 0 plane; numpy scalars are converted to Python numbers so
the result goes straight into ``json.dumps``. Messages share constant sub-dicts (poses, colours): don't mutate
them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache
from importlib import resources

import shapely
from shapely.geometry import Polygon

SCENE_SCHEMA_NAME = "foxglove.SceneUpdate"
LOG_SCHEMA_NAME = "foxglove.Log"
FRAME = "map"

# foxglove.LogLevel
LOG_DEBUG, LOG_INFO, LOG_WARNING, LOG_ERROR = 1, 2, 3, 4

# LinePrimitive.type
LINE_STRIP, LINE_LOOP, LINE_LIST = 0, 1, 2
# SceneEntityDeletion.type
DELETE_MATCHING_ID, DELETE_ALL = 0, 1

ROBOT_HEIGHT = 0.2
# robots are drawn every tick: their positions rounded to 0.1 mm and orientations to 6 decimals (invisible)
# compress to about 60 % of the full 17 digits
ROBOT_DECIMALS = 4

Color = dict[str, float]
Point = tuple[float, float]


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return {"r": r, "g": g, "b": b, "a": a}


STATUS_COLORS: dict[str, Color] = {
    "driving": _rgba(0.20, 0.45, 1.00),
    "waiting": _rgba(1.00, 0.75, 0.00),
    "arrived": _rgba(0.15, 0.80, 0.25),
    "collided": _rgba(0.90, 0.10, 0.10),
    "dead": _rgba(0.30, 0.30, 0.30),
    "stopped": _rgba(0.30, 0.30, 0.30),  # a robot's process is gone: it stands where it stopped
    "making_way": _rgba(0.55, 0.85, 0.30),  # arrived, away from its goal while another passes
}
UNKNOWN_STATUS_COLOR = _rgba(1.0, 0.0, 1.0)  # magenta: visibly wrong rather than crashing a recording

MAP_OUTLINE_COLOR = _rgba(0.5, 0.5, 0.5)
MAP_FILL_COLOR = _rgba(0.6, 0.6, 0.6, 0.8)
PATH_COLOR = _rgba(0.2, 0.6, 1.0, 0.8)
BVC_COLOR = _rgba(0.9, 0.5, 0.9, 0.9)
WHITE = _rgba(1.0, 1.0, 1.0)
TEXT_COLOR = _rgba(0.05, 0.05, 0.05)

CORRIDOR_FREE_COLOR = _rgba(0.15, 0.75, 0.25, 0.35)
CORRIDOR_FORWARD_COLOR = _rgba(0.20, 0.40, 1.00, 0.5)
CORRIDOR_BACKWARD_COLOR = _rgba(1.00, 0.55, 0.10, 0.5)
CORRIDOR_UNDIRECTED_COLOR = _rgba(0.60, 0.30, 0.85, 0.5)  # reserved with direction 0

_IDENTITY_Q = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
_ORIGIN_POSE = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": _IDENTITY_Q}
_ZERO_DURATION = {"sec": 0, "nsec": 0}


@lru_cache(maxsize=1)
def scene_schema_bytes() -> bytes:
    """The shipped ``foxglove.SceneUpdate`` JSON schema, byte for byte (the MCAP channel schema)."""
    return resources.files("voronav.world").joinpath("data", "foxglove", "SceneUpdate.json").read_bytes()


@lru_cache(maxsize=1)
def log_schema_bytes() -> bytes:
    """The shipped ``foxglove.Log`` JSON schema, byte for byte (the MCAP channel schema)."""
    return resources.files("voronav.world").joinpath("data", "schemas", "foxglove.Log.json").read_bytes()


def stamp(t: float) -> dict:
    """Sim time ``t >= 0`` seconds as a Foxglove time ``{"sec", "nsec"}``, rounded to the nearest ns."""
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"stamp needs a finite time, got {t}")
    ns = round(t * 1e9)
    if ns < 0:
        raise ValueError(f"stamp needs t >= 0, got {t}")
    sec, nsec = divmod(ns, 1_000_000_000)
    return {"sec": int(sec), "nsec": int(nsec)}


# ------------------------------------------------------------------------------------------------ primitives


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict:
    if yaw == 0.0:
        q = _IDENTITY_Q
    else:
        q = {"x": 0.0, "y": 0.0, "z": round(math.sin(yaw / 2), 6), "w": round(math.cos(yaw / 2), 6)}
    return {"position": {"x": x, "y": y, "z": z}, "orientation": q}


def _points(coords, z: float = 0.0) -> list[dict]:
    return [{"x": float(p[0]), "y": float(p[1]), "z": z} for p in coords]


def _line(kind: int, coords, color: Color, thickness: float = 0.05, z: float = 0.0) -> dict:
    return {"type": kind, "pose": _ORIGIN_POSE, "thickness": thickness, "scale_invariant": False,
            "points": _points(coords, z), "color": color, "colors": [], "indices": []}


def _text(x: float, y: float, z: float, text: str, color: Color = TEXT_COLOR, size: float = 0.25) -> dict:
    return {"pose": _pose(x, y, z), "billboard": True, "font_size": size, "scale_invariant": False,
            "color": color, "text": text}


def _arrow(x: float, y: float, z: float, yaw: float, length: float, width: float, color: Color) -> dict:
    head = min(0.4 * length, 3 * width)
    return {"pose": _pose(x, y, z, yaw), "shaft_length": max(length - head, 0.0), "shaft_diameter": width,
            "head_length": head, "head_diameter": 2.5 * width, "color": color}


def _entity(ts: dict, eid: str, **fields) -> dict:
    ent = {"timestamp": ts, "frame_id": FRAME, "id": eid, "lifetime": _ZERO_DURATION, "frame_locked": False,
           "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [],
           "triangles": [], "texts": [], "models": []}
    ent.update(fields)
    return ent


def _update(entities: list[dict] = (), deletions: list[dict] = ()) -> dict:
    return {"deletions": list(deletions), "entities": list(entities)}


def _open_ring(coords) -> list[Point]:
    """Polygon exterior coords without the closing repeat (a LINE_LOOP closes itself)."""
    pts = [(float(p[0]), float(p[1])) for p in coords]
    if len(pts) > 1 and pts[0] == pts[-1]:
        pts.pop()
    return pts


@lru_cache(maxsize=4096)
def _triangulate(ring: tuple[Point, ...]) -> tuple[Point, ...]:
    """Triangles filling a simple polygon, 3 points each (cached: maps and corridors are static)."""
    if len(ring) < 3:
        return ()
    poly = Polygon(ring)
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    if poly.is_empty or poly.area <= 0.0:
        return ()
    if hasattr(shapely, "constrained_delaunay_triangles"):  # shapely >= 2.1
        tris = shapely.get_parts(shapely.constrained_delaunay_triangles(poly))
    else:  # unconstrained Delaunay, keep triangles inside (can miss slivers of concave shapes)
        from shapely.ops import triangulate

        tris = [tri for tri in triangulate(poly) if poly.covers(tri.representative_point())]
    out: list[Point] = []
    for tri in tris:
        if tri.geom_type != "Polygon" or tri.is_empty:
            continue
        out.extend((float(x), float(y)) for x, y in tri.exterior.coords[:3])
    return tuple(out)


def _fill(coords, color: Color, z: float = 0.0) -> list[dict]:
    tri = _triangulate(tuple(_open_ring(coords)))
    if not tri:
        return []
    return [{"pose": _ORIGIN_POSE, "points": _points(tri, z), "color": color, "colors": [], "indices": []}]


# -------------------------------------------------------------------------------------------------- builders


def log_message(t: float, level: int, message: str, name: str) -> dict:
    """A ``foxglove.Log`` line at sim time ``t``; ``name`` is what the Log panel filters by (no file)."""
    return {"timestamp": stamp(t), "level": int(level), "message": str(message), "name": str(name),
            "file": "", "line": 0}


def map_update(bounds: tuple[float, float, float, float], obstacles: list[list[Point]],
               t: float = 0.0) -> dict:
    """The static map as entity ``map``: bounds and obstacle outlines as grey loops, obstacles filled."""
    xmin, ymin, xmax, ymax = (float(v) for v in bounds)
    lines = [_line(LINE_LOOP, [(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax)], MAP_OUTLINE_COLOR)]
    triangles: list[dict] = []
    for poly in obstacles:
        ring = _open_ring(poly)
        if len(ring) < 2:
            continue
        lines.append(_line(LINE_LOOP, ring, MAP_OUTLINE_COLOR))
        triangles.extend(_fill(ring, MAP_FILL_COLOR, z=-0.001))
    return _update([_entity(stamp(t), "map", lines=lines, triangles=triangles)])


def robots_update(t: float, ids: Sequence[int], x: Sequence[float], y: Sequence[float],
                  theta: Sequence[float], radius: Sequence[float] | float, status: Sequence[str]) -> dict:
    """Entities ``robot/<id>``: a status-coloured cylinder (diameter 2 radius), heading arrow and id label.

    ``radius`` may be one number for all robots. Unknown statuses are drawn magenta. Positions are rounded to
    ROBOT_DECIMALS places.
    """
    ts = stamp(t)
    n = len(ids)
    if isinstance(radius, (int, float)) or getattr(radius, "ndim", 1) == 0:
        radii = [float(radius)] * n
    else:
        radii = [float(r) for r in radius]
    nd = ROBOT_DECIMALS
    ids_, xs, ys = [int(i) for i in ids], [round(float(v), nd) for v in x], [round(float(v), nd) for v in y]
    ths = [float(v) for v in theta]
    if not (len(xs) == len(ys) == len(ths) == len(radii) == len(status) == n):
        raise ValueError("robots_update: ids, x, y, theta, radius and status must have the same length")
    h = ROBOT_HEIGHT
    entities = []
    for rid, px, py, th, r, st in zip(ids_, xs, ys, ths, radii, status):
        d = 2.0 * r
        cyl = {"pose": _pose(px, py, h / 2), "size": {"x": d, "y": d, "z": h}, "bottom_scale": 1.0,
               "top_scale": 1.0, "color": STATUS_COLORS.get(st, UNKNOWN_STATUS_COLOR)}
        arrow = _arrow(px, py, h + 0.01, th, max(1.2 * r, 0.05), max(0.15 * r, 0.01), WHITE)
        label = _text(px, py, h + 0.3, str(rid), size=max(0.8 * r, 0.1))
        entities.append(_entity(ts, f"robot/{rid}", cylinders=[cyl], arrows=[arrow], texts=[label]))
    return _update(entities)


def path_update(t: float, robot: int, points: list[Point]) -> dict:
    """Entity ``path/<robot>``: the robot's planned path as a LINE_STRIP."""
    return _update([_entity(stamp(t), f"path/{int(robot)}",
                            lines=[_line(LINE_STRIP, points, PATH_COLOR, 0.03, z=0.01)])])


def bvc_update(t: float, robot: int, polygon: list[Point]) -> dict:
    """Entity ``bvc/<robot>``: the robot's Buffered Voronoi Cell as a LINE_LOOP; empty polygon deletes it."""
    ts, eid = stamp(t), f"bvc/{int(robot)}"
    ring = _open_ring(polygon)
    if not ring:
        return _update(deletions=[{"timestamp": ts, "type": DELETE_MATCHING_ID, "id": eid}])
    return _update([_entity(ts, eid, lines=[_line(LINE_LOOP, ring, BVC_COLOR, 0.02, z=0.02)])])


def corridor_color(state: dict | None) -> Color:
    """Colour of a corridor in ``state``: free green (translucent), reserved forward blue, backward orange."""
    if not state or state.get("status", "free") != "reserved":
        return CORRIDOR_FREE_COLOR
    direction = int(state.get("direction", 0))
    if direction > 0:
        return CORRIDOR_FORWARD_COLOR
    if direction < 0:
        return CORRIDOR_BACKWARD_COLOR
    return CORRIDOR_UNDIRECTED_COLOR


def _midpoint_heading(line: list[Point]) -> tuple[float, float, float, float]:
    """Point halfway along a polyline (by arc length), the heading there, and the polyline's length."""
    seg = [(a, b, math.hypot(b[0] - a[0], b[1] - a[1])) for a, b in zip(line, line[1:])]
    total = sum(s[2] for s in seg)
    half = total / 2
    for a, b, d in seg:
        if d > 0 and half <= d:
            f = half / d
            heading = math.atan2(b[1] - a[1], b[0] - a[0])
            return a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), heading, total
        half -= d
    a, b = line[0], line[-1]
    return (a[0] + b[0]) / 2, (a[1] + b[1]) / 2, math.atan2(b[1] - a[1], b[0] - a[0]), total


def corridors_update(t: float, corridors: list[dict], states: dict[int, dict]) -> dict:
    """Entities ``corridor/<id>``: polygon filled by reservation colour, direction arrow, ``C<id>`` label.

    ``states[id]`` is ``{"status": "free"|"reserved", "direction": 1|-1|0, "holder": int}``; missing = free.
    """
    ts = stamp(t)
    entities = []
    for c in corridors:
        cid = int(c["id"])
        state = states.get(cid) or states.get(str(cid))
        reserved = bool(state) and state.get("status") == "reserved"
        color = corridor_color(state)
        ring = _open_ring(c["polygon"])
        centre = [(float(p[0]), float(p[1])) for p in c.get("centreline", ())]
        triangles = _fill(ring, color)
        outline = {**color, "a": min(1.0, color["a"] + 0.4)}
        lines = [_line(LINE_LOOP, ring, outline, 0.03 if triangles else 0.08, z=0.005)] if ring else []
        arrows, texts = [], []
        if len(centre) >= 2:
            mx, my, heading, length = _midpoint_heading(centre)
        elif ring:
            mx, my = sum(p[0] for p in ring) / len(ring), sum(p[1] for p in ring) / len(ring)
            heading, length = 0.0, 0.0
        else:
            mx = my = heading = length = 0.0
        direction = int(state.get("direction", 0)) if reserved else 0
        if direction != 0 and length > 0:
            yaw = heading if direction > 0 else heading + math.pi
            alen = min(max(0.4 * length, 0.3), 2.0)
            back = alen / 2  # centre the arrow on the midpoint
            ax, ay = mx - back * math.cos(yaw), my - back * math.sin(yaw)
            arrows.append(_arrow(ax, ay, 0.05, yaw, alen, 0.06, {**color, "a": 1.0}))
        label = f"C{cid}"
        if reserved and state.get("holder") is not None:
            label += f" ({int(state['holder'])})"
        texts.append(_text(mx, my, 0.4, label))
        entities.append(_entity(ts, f"corridor/{cid}", triangles=triangles, lines=lines, arrows=arrows,
                                texts=texts))
    return _update(entities)
