"""Readers for the MovingAI benchmark formats (https://movingai.com/benchmarks/formats.html).

``.map``: four header lines and a character grid::

    type octile
    height H
    width W
    map
    <H rows of W characters>

``@ T O W`` are blocked, ``. G S`` are free; any other character is an error. Every cell becomes a square
of side ``cell_size`` metres. Row 0 is the *top* row: cell (row r, column c) covers x in [c s, (c+1) s] and
y in [(H-1-r) s, (H-r) s], and the map bounds are (0, 0, W s, H s). Blocked cells are merged into as few
polygons as their connectivity allows (holes kept).

``.scen``: a ``version 1`` line, then one problem per line with nine tab- or space-separated fields:
bucket, map name, map width, map height, start x, start y, goal x, goal y, optimal length. x is the column
and y the row counted from the top, so ``(x, y)`` indexes the map grid like ``(c, r)`` above.

Every format error is a :class:`~world.errors.MapFormatError` naming the file and the line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon, box
from shapely.geometry.polygon import orient
from shapely.ops import unary_union

from voronav.world.errors import MapFormatError, ScenarioError
from voronav.world.geometry import WorldMap

BLOCKED_CHARS = frozenset("@TOW")
FREE_CHARS = frozenset(".GS")

_SCEN_FIELDS = 9
_CHAR_HELP = f"blocked: {' '.join(sorted(BLOCKED_CHARS))}; free: {' '.join(sorted(FREE_CHARS))}"


# ------------------------------------------------------------------------------------------------ .map files
@dataclass(frozen=True)
class MapGrid:
    """The character grid of a ``.map`` file: ``blocked[r, c]`` is True for a blocked cell, row 0 on top."""

    map_type: str
    blocked: np.ndarray  # bool [height, width]

    @property
    def height(self) -> int:
        return int(self.blocked.shape[0])

    @property
    def width(self) -> int:
        return int(self.blocked.shape[1])


def parse_map_grid(text: str, source: str = "<string>") -> MapGrid:
    """Parse the text of a ``.map`` file into its blocked-cell grid; MapFormatError naming source and line."""
    lines = text.splitlines()

    def fail(lineno: int | None, message: str) -> MapFormatError:
        where = f"line {lineno}: " if lineno is not None else ""
        return MapFormatError(f"{where}{message}", source=source)

    if not lines:
        raise fail(None, "empty file, expected a 'type octile' header line")
    first = lines[0].split()
    if len(first) != 2 or first[0] != "type":
        raise fail(1, f"expected 'type <name>' (e.g. 'type octile'), got {lines[0].strip()!r}")
    map_type = first[1]

    dims: dict[str, int] = {}
    idx = 1
    while True:
        if idx >= len(lines):
            missing = [k for k in ("height", "width") if k not in dims] + ["map"]
            what = ", ".join(repr(m) for m in missing)
            raise fail(None, f"header ends before {what} (file has {len(lines)} lines)")
        lineno = idx + 1
        tokens = lines[idx].split()
        idx += 1
        if tokens == ["map"]:
            missing = [k for k in ("height", "width") if k not in dims]
            if missing:
                what = " and ".join(repr(m) for m in missing)
                raise fail(lineno, f"'map' line before the {what} header line")
            break
        if not tokens or tokens[0] not in ("height", "width"):
            got = lines[idx - 1].strip()
            raise fail(lineno, f"expected a 'height <H>', 'width <W>' or 'map' header line, got {got!r}")
        key = tokens[0]
        if key in dims:
            raise fail(lineno, f"duplicate {key!r} header line")
        if len(tokens) != 2 or not tokens[1].isdigit() or int(tokens[1]) < 1:
            raise fail(lineno, f"{key!r} must be a positive integer, got {lines[idx - 1].strip()!r}")
        dims[key] = int(tokens[1])

    height, width = dims["height"], dims["width"]
    map_line = idx  # 1-based number of the 'map' line
    rows = lines[idx:idx + height]
    if len(rows) < height:
        raise fail(None, f"header declares height {height} but only {len(rows)} map rows follow "
                         f"the 'map' line (line {map_line})")
    blocked = np.zeros((height, width), dtype=bool)
    for r, raw in enumerate(rows):
        lineno = map_line + 1 + r
        row = raw.rstrip()
        if len(row) != width:
            raise fail(lineno, f"map row {r} has {len(row)} characters, header declares width {width}")
        for c, ch in enumerate(row):
            if ch in BLOCKED_CHARS:
                blocked[r, c] = True
            elif ch not in FREE_CHARS:
                raise fail(lineno, f"column {c + 1}: invalid map character {ch!r} ({_CHAR_HELP})")
    for k, extra in enumerate(lines[idx + height:]):
        if extra.strip():
            raise fail(idx + height + k + 1,
                       f"unexpected content after the {height} map rows: {extra.strip()[:40]!r}")
    return MapGrid(map_type=map_type, blocked=blocked)


def grid_to_world(grid: MapGrid, cell_size: float, name: str = "map", source: str = "<string>") -> WorldMap:
    """A WorldMap whose obstacles are the merged blocked cells of ``grid``, one cell = ``cell_size`` m."""
    s = _check_cell_size(cell_size, source)
    h, w = grid.height, grid.width
    boxes: list[Polygon] = []
    for r in range(h):
        row = grid.blocked[r]
        if not row.any():
            continue
        # Runs of blocked cells: starts where row goes False->True, ends where True->False.
        padded = np.concatenate(([False], row, [False]))
        edges = np.flatnonzero(padded[1:] != padded[:-1])
        y0, y1 = (h - 1 - r) * s, (h - r) * s
        for c0, c1 in zip(edges[0::2], edges[1::2]):
            boxes.append(box(int(c0) * s, y0, int(c1) * s, y1))
    obstacles: list[Polygon] = []
    if boxes:
        merged = unary_union(boxes)
        parts = list(merged.geoms) if hasattr(merged, "geoms") else [merged]
        for part in parts:
            if isinstance(part, Polygon) and not part.is_empty and part.area > 0:
                obstacles.append(orient(shapely.simplify(part, 0.0), sign=1.0))
    obstacles.sort(key=lambda p: (p.bounds[1], p.bounds[0], p.bounds[3], p.bounds[2]))
    return WorldMap(bounds=(0.0, 0.0, w * s, h * s), obstacles=tuple(obstacles), name=name)


def parse_map_text(text: str, cell_size: float, source: str = "<string>") -> WorldMap:
    """A WorldMap from the text of a MovingAI ``.map`` file (see the module docstring for the conventions)."""
    name = Path(source).stem if source != "<string>" else "map"
    return grid_to_world(parse_map_grid(text, source), cell_size, name=name, source=source)


def load_map(path: str | Path, cell_size: float) -> WorldMap:
    """Read a MovingAI ``.map`` file into a WorldMap named after the file stem, one cell = ``cell_size`` m."""
    return parse_map_text(_read_text(path), cell_size, source=str(path))


def load_map_grid(path: str | Path) -> MapGrid:
    """Read only the blocked-cell grid of a MovingAI ``.map`` file."""
    return parse_map_grid(_read_text(path), source=str(path))


# ----------------------------------------------------------------------------------------------- .scen files
def cell_centre(col: int, row: int, cell_size: float, map_height: int) -> tuple[float, float]:
    """Metric centre of cell (column ``col``, row ``row`` from the top) of a map ``map_height`` rows tall."""
    return ((col + 0.5) * cell_size, (map_height - 1 - row + 0.5) * cell_size)


@dataclass(frozen=True)
class ScenEntry:
    """One problem of a ``.scen`` file; x is the grid column, y the grid row counted from the top."""

    bucket: int
    map_name: str
    map_width: int
    map_height: int
    start_x: int
    start_y: int
    goal_x: int
    goal_y: int
    optimal_length: float

    def start_xy(self, cell_size: float, map_height: int | None = None) -> tuple[float, float]:
        """Metric centre of the start cell (``map_height`` defaults to the entry's own map height)."""
        return cell_centre(self.start_x, self.start_y, cell_size,
                           self.map_height if map_height is None else map_height)

    def goal_xy(self, cell_size: float, map_height: int | None = None) -> tuple[float, float]:
        """Metric centre of the goal cell (``map_height`` defaults to the entry's own map height)."""
        return cell_centre(self.goal_x, self.goal_y, cell_size,
                           self.map_height if map_height is None else map_height)


def parse_scen_text(text: str, source: str = "<string>") -> list[ScenEntry]:
    """Parse the text of a MovingAI ``.scen`` file (``version 1``); MapFormatError naming source and line."""
    lines = text.splitlines()
    first = next((k for k, line in enumerate(lines) if line.strip()), None)
    if first is None:
        raise MapFormatError("empty file, expected a 'version 1' line", source=source)
    tokens = lines[first].split()
    if len(tokens) != 2 or tokens[0] != "version" or tokens[1] not in ("1", "1.0"):
        raise MapFormatError(f"line {first + 1}: expected 'version 1', got {lines[first].strip()!r}",
                             source=source)

    entries: list[ScenEntry] = []
    for k in range(first + 1, len(lines)):
        lineno = k + 1
        fields = lines[k].split()
        if not fields:
            continue
        if len(fields) != _SCEN_FIELDS:
            raise MapFormatError(
                f"line {lineno}: expected {_SCEN_FIELDS} fields (bucket, map, width, height, start x, "
                f"start y, goal x, goal y, optimal length), got {len(fields)}", source=source)
        names = ("bucket", "map width", "map height", "start x", "start y", "goal x", "goal y")
        raw_ints = [fields[0], *fields[2:8]]
        ints: list[int] = []
        for name, raw in zip(names, raw_ints):
            try:
                ints.append(int(raw))
            except ValueError:
                raise MapFormatError(f"line {lineno}: {name} must be an integer, got {raw!r}",
                                     source=source) from None
        try:
            optimal = float(fields[8])
        except ValueError:
            raise MapFormatError(f"line {lineno}: optimal length must be a number, got {fields[8]!r}",
                                 source=source) from None
        bucket, width, height, sx, sy, gx, gy = ints
        if width < 1 or height < 1:
            raise MapFormatError(f"line {lineno}: map width and height must be positive, "
                                 f"got {width} x {height}", source=source)
        for what, x, y in (("start", sx, sy), ("goal", gx, gy)):
            if not (0 <= x < width and 0 <= y < height):
                raise MapFormatError(f"line {lineno}: {what} cell ({x}, {y}) is outside the "
                                     f"{width} x {height} map", source=source)
        if not math.isfinite(optimal) or optimal < 0:
            raise MapFormatError(f"line {lineno}: optimal length must be a finite non-negative number, "
                                 f"got {fields[8]!r}", source=source)
        entries.append(ScenEntry(bucket, fields[1], width, height, sx, sy, gx, gy, optimal))
    return entries


def load_scen(path: str | Path) -> list[ScenEntry]:
    """Read every problem of a MovingAI ``.scen`` file, in file order."""
    return parse_scen_text(_read_text(path), source=str(path))


# -------------------------------------------------------------------------------------------------- helpers
def _read_text(path: str | Path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MapFormatError("file not found", source=str(path)) from None
    except UnicodeDecodeError as exc:
        raise MapFormatError(f"not a UTF-8/ASCII text file ({exc.reason} at byte {exc.start})",
                             source=str(path)) from None
    except OSError as exc:
        raise MapFormatError(f"cannot read file: {exc.strerror or exc}", source=str(path)) from None


def _check_cell_size(cell_size: float, source: str) -> float:
    if isinstance(cell_size, bool) or not isinstance(cell_size, (int, float)):
        raise ScenarioError(f"cell_size must be a number, got {type(cell_size).__name__}",
                            source=source, key="cell_size")
    if not math.isfinite(cell_size) or cell_size <= 0:
        raise ScenarioError(f"cell_size must be a positive number, got {cell_size!r}", source=source,
                            key="cell_size")
    return float(cell_size)
