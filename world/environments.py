"""Built-in environments: reconstructions of the paper's two warehouses, and the "rows" agent generator.

The paper's figures are missing from its text, so ``env1`` and ``env2`` are rebuilt from what the text says: a
warehouse with a band of shelving crossed by single-robot-wide passageways, two groups of robots in rows at the top
and bottom that swap sides ("agents in the top rows move towards the bottom"). Sizes are calibrated so that the
independent lattice paths average 37-41 m, like the paper's "AD* Planner" column (see ``voronav table``).

- ``env1``: 24 m x 43 m, one 6 m band of shelving across the middle, five 1 m passageways.
- ``env2``: 24 m x 41.5 m, two 4 m bands whose passageways are staggered (three above, two below), so every
  route zig-zags through two passageways.
- ``warehouse``: a larger warehouse built like ``env1`` for 200 agents: 60 m x 38 m, one 6 m band with twelve
  1 m passageways 5 m apart, rows of 25 robots (default 200 agents at 2 m vertical spacing). Its rows span
  48 m, so the point-reflected trips range from 22 m (centre of the inner row) to 59 m (the corners) and
  average 39 m in a straight line. It grows with the fleet: when a group's rows would come closer than
  ``WAREHOUSE_ROW_CLEARANCE`` to the shelving, the map is made k times as wide (k x 12 passageways, rows of
  k x 25), the smallest k that fits (:func:`warehouse_scale`): 500 agents at 2 m get a 120 m map (k = 2),
  1000 a 180 m one (k = 3). The height stays, and goals there are the starts mirrored across the middle
  (same x), so the trips stay 34 m plus the way to a passageway.

Heights and the rows generator's layout were tuned so that every row of the paper's Table I averages 37-41 m of
independent lattice path (a test checks it). Each group's rows hold up to 10 robots 2 m apart, so up to 20 agents
make one row per group and the vertical spacing matters from 21 agents on.

A passageway is 1.0 m wide: a 0.6 m robot (radius 0.3) passes with 0.2 m to spare, two side by side (1.2 m) do not.
Passageway centres sit on multiples of 0.5 m so that lattices of 0.25 m and 0.1 m both have a column of states on
the centreline.
"""

from __future__ import annotations

import math

from shapely.geometry import Polygon, box

from voronav.world.errors import ScenarioError
from voronav.world.geometry import WorldMap

BUILTIN_NAMES = ("env1", "env2", "warehouse")
SIZED_BUILTINS = ("warehouse",)  # built-ins whose map fits the agents table's count and spacing
DEFAULT_AGENTS = 20
DEFAULT_SPACING = 4.0

PASSAGE_WIDTH = 1.0
WIDTH = 24.0
ENV1_HEIGHT = 43.0
ENV2_HEIGHT = 41.5
WAREHOUSE_WIDTH = 60.0
WAREHOUSE_HEIGHT = 38.0
WAREHOUSE_PASSAGES = 12
WAREHOUSE_PASSAGE_PITCH = 5.0

# The rows generator: robots per row, horizontal spacing between robots of a row, margin from the map's edge.
PER_ROW = 10
ROW_PITCH = 2.0
EDGE_MARGIN = 2.0
WAREHOUSE_PER_ROW = 25
WAREHOUSE_ROW_CLEARANCE = 2.0  # m kept between a group's innermost row and the shelving
WAREHOUSE_MAX_SCALE = 10  # the widest warehouse: 600 m, 120 passageways, rows of 250

# Per built-in map (by map name): robots per row of the rows generator, and the agents table's defaults.
BUILTIN_PER_ROW = {"warehouse": WAREHOUSE_PER_ROW}
BUILTIN_AGENT_DEFAULTS: dict[str, dict[str, float]] = {"warehouse": {"count": 200, "spacing": 2.0}}


def _band(y0: float, y1: float, passage_centres: list[float], width: float = WIDTH) -> list[Polygon]:
    """Shelving blocks filling y in [y0, y1] across the map, leaving a passageway at each centre."""
    blocks: list[Polygon] = []
    x = 0.0
    for cx in sorted(passage_centres):
        left = cx - PASSAGE_WIDTH / 2
        if left > x:
            blocks.append(box(x, y0, left, y1))
        x = cx + PASSAGE_WIDTH / 2
    if x < width:
        blocks.append(box(x, y0, width, y1))
    return blocks


def env1_map() -> WorldMap:
    """The paper's environment 1: one band of shelving with five passageways."""
    mid = ENV1_HEIGHT / 2
    obstacles = _band(mid - 3.0, mid + 3.0, [3.0, 7.5, 12.0, 16.5, 21.0])
    return WorldMap((0.0, 0.0, WIDTH, ENV1_HEIGHT), tuple(obstacles), name="env1")


def env2_map() -> WorldMap:
    """The paper's environment 2: two bands with staggered passageways."""
    mid = ENV2_HEIGHT / 2
    upper = _band(mid + 2.0, mid + 6.0, [4.0, 12.0, 20.0])
    lower = _band(mid - 6.0, mid - 2.0, [8.0, 16.0])
    return WorldMap((0.0, 0.0, WIDTH, ENV2_HEIGHT), tuple(upper + lower), name="env2")


def warehouse_passages(scale: int = 1) -> list[float]:
    """The passageway centres of a warehouse ``scale`` widths wide: ``scale`` x ``WAREHOUSE_PASSAGES`` of them,
    ``WAREHOUSE_PASSAGE_PITCH`` apart, symmetric about the middle (2.5, 7.5, ..., 57.5 at scale 1)."""
    cx = WAREHOUSE_WIDTH * scale / 2
    n = WAREHOUSE_PASSAGES * scale
    return [cx + (k - (n - 1) / 2) * WAREHOUSE_PASSAGE_PITCH for k in range(n)]


def warehouse_scale(count: int, spacing: float) -> int:
    """How many warehouse widths ``count`` agents in rows ``spacing`` apart need: the smallest k for which each
    group (rows of k x ``WAREHOUSE_PER_ROW``) stops ``WAREHOUSE_ROW_CLEARANCE`` short of the shelving."""
    if count < 1 or not spacing > 0:
        return 1  # the rows generator names the bad value
    room = WAREHOUSE_HEIGHT / 2 - 3.0 - EDGE_MARGIN - WAREHOUSE_ROW_CLEARANCE  # from the first row to the last
    rows = int(room // spacing) + 1
    group = count - count // 2
    scale = max(1, math.ceil(group / (rows * WAREHOUSE_PER_ROW)))
    if scale > WAREHOUSE_MAX_SCALE:
        raise ScenarioError(f"{count} agents in rows {spacing:g} m apart need a warehouse {scale} times as wide; "
                            f"at most {WAREHOUSE_MAX_SCALE} x ({WAREHOUSE_MAX_SCALE * rows * WAREHOUSE_PER_ROW * 2} "
                            f"agents at this spacing): use a smaller spacing or fewer agents", key="agents")
    return scale


def warehouse_map(scale: int = 1) -> WorldMap:
    """A larger warehouse built like env1: one 6 m band with twelve passageways per 60 m of width, ``scale``
    widths wide (named ``warehouse`` at 1, ``warehouse-x<scale>`` wider)."""
    mid = WAREHOUSE_HEIGHT / 2
    width = WAREHOUSE_WIDTH * scale
    obstacles = _band(mid - 3.0, mid + 3.0, warehouse_passages(scale), width=width)
    name = "warehouse" if scale == 1 else f"warehouse-x{scale}"
    return WorldMap((0.0, 0.0, width, WAREHOUSE_HEIGHT), tuple(obstacles), name=name)


def builtin_map(name: str, *, agents: int | None = None, spacing: float | None = None) -> WorldMap:
    """The map of a built-in environment by name; the warehouse's width fits ``agents`` in rows ``spacing``
    apart (default: its 200 agents at 2 m)."""
    if name == "env1":
        return env1_map()
    if name == "env2":
        return env2_map()
    if name == "warehouse":
        defaults = BUILTIN_AGENT_DEFAULTS["warehouse"]
        return warehouse_map(warehouse_scale(int(agents if agents is not None else defaults["count"]),
                                             float(spacing if spacing is not None else defaults["spacing"])))
    raise ScenarioError(f"unknown built-in environment {name!r}; known: {', '.join(BUILTIN_NAMES)}", key="map.builtin")


def builtin_per_row(world_map: WorldMap) -> int:
    """Robots per row of the rows generator on a map: ``BUILTIN_PER_ROW`` by name, k x 25 on a warehouse k
    widths wide, else ``PER_ROW``."""
    if world_map.name.startswith("warehouse-x"):
        return WAREHOUSE_PER_ROW * round((world_map.bounds[2] - world_map.bounds[0]) / WAREHOUSE_WIDTH)
    return BUILTIN_PER_ROW.get(world_map.name, PER_ROW)


Pose = tuple[float, float, float]


def rows_agents(world_map: WorldMap, count: int, spacing: float,
                per_row: int | None = None, mirror: str | None = None) -> list[tuple[Pose, Pose]]:
    """Two groups in rows at the top and bottom of the map that swap sides.

    Agents alternate between the top group and the bottom group. Each group fills rows of up to ``per_row``
    robots (default: :func:`builtin_per_row`) ``ROW_PITCH`` apart, centred
    horizontally; rows are ``spacing`` apart vertically (the paper's "vertical agent
    spacing"), starting ``EDGE_MARGIN`` from the top (bottom) edge. Each goal is the start reflected through the
    map's centre, so every robot crosses the shelving and the two groups' streams meet in the passageways.
    ``mirror="vertical"`` (the default on a warehouse wider than one, whose rows are too long for
    point-reflected trips) reflects it through the horizontal centre line instead: the same x, the other side.
    """
    if count < 1:
        raise ScenarioError(f"agent count must be at least 1, got {count}", key="agents.count")
    if not spacing > 0:
        raise ScenarioError(f"spacing must be positive, got {spacing}", key="agents.spacing")
    if per_row is None:
        per_row = builtin_per_row(world_map)
    if per_row < 1:
        raise ScenarioError(f"robots per row must be at least 1, got {per_row}", key="agents")
    if mirror is None:
        mirror = "vertical" if world_map.name.startswith("warehouse-x") else "point"
    if mirror not in ("point", "vertical"):
        raise ScenarioError(f"mirror must be 'point' or 'vertical', got {mirror!r}", key="agents")
    xmin, ymin, xmax, ymax = world_map.bounds
    cx = (xmin + xmax) / 2
    cy = (ymin + ymax) / 2
    n_top = count - count // 2
    n_bottom = count // 2
    out: list[tuple[Pose, Pose]] = []
    slots = {True: _group_slots(n_top, per_row), False: _group_slots(n_bottom, per_row)}
    taken = {True: 0, False: 0}
    for a in range(count):
        top = a % 2 == 0
        row, offset = slots[top][taken[top]]
        taken[top] += 1
        x = cx + offset
        if top:
            y = ymax - EDGE_MARGIN - row * spacing
            heading = -math.pi / 2
        else:
            y = ymin + EDGE_MARGIN + row * spacing
            heading = math.pi / 2
        gx, gy = (2 * cx - x if mirror == "point" else x), 2 * cy - y
        out.append(((x, y, heading), (gx, gy, heading)))
    return out


def _group_slots(n: int, per_row: int = PER_ROW) -> list[tuple[int, float]]:
    """(row, horizontal offset from the centre) for the n robots of one group, ``per_row`` to a row."""
    slots: list[tuple[int, float]] = []
    for row in range(math.ceil(n / per_row)):
        in_row = min(per_row, n - row * per_row)
        for c in range(in_row):
            slots.append((row, (c - (in_row - 1) / 2) * ROW_PITCH))
    return slots
