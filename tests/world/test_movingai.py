"""MovingAI .map / .scen readers: geometry conventions, polygon merging, entries, and format errors."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from voronav.world.errors import MapFormatError, ScenarioError
from voronav.world.movingai import (
    ScenEntry,
    cell_centre,
    load_map,
    load_map_grid,
    load_scen,
    parse_map_grid,
    parse_map_text,
    parse_scen_text,
)

DATA = Path(__file__).resolve().parents[1] / "data"
SMALL_MAP = DATA / "small.map"
SMALL_SCEN = DATA / "small.scen"

# The grid of tests/data/small.map, row 0 on top.
SMALL_ROWS = [
    "........",
    ".@@..T..",
    ".@@.....",
    "........",
    "..TTTT..",
    ".......@",
]


def _map_text(rows: list[str], header: str | None = None) -> str:
    head = header if header is not None else f"type octile\nheight {len(rows)}\nwidth {len(rows[0])}\nmap\n"
    return head + "\n".join(rows) + "\n"


# --------------------------------------------------------------------------------------------------- .map
@pytest.mark.parametrize("cell_size", [1.0, 0.5, 2])
def test_small_map_bounds_and_cells(cell_size: float) -> None:
    world = load_map(SMALL_MAP, cell_size)
    assert world.bounds == (0.0, 0.0, 8 * cell_size, 6 * cell_size)
    assert world.name == "small"
    height = len(SMALL_ROWS)
    for r, row in enumerate(SMALL_ROWS):
        for c, ch in enumerate(row):
            x, y = cell_centre(c, r, cell_size, height)
            assert bool(world.point_in_collision(x, y)) == (ch in "@T"), (r, c, ch)


def test_small_map_cell_extent_and_row_order() -> None:
    s = 0.5
    world = load_map(SMALL_MAP, s)
    # Cell (row 5, col 7) is the only '@' in the bottom row: it covers x in [3.5, 4], y in [0, 0.5].
    assert world.point_in_collision(3.75, 0.25)
    assert world.point_in_collision(3.51, 0.01)
    assert not world.point_in_collision(3.45, 0.25)  # column 6, free
    assert not world.point_in_collision(3.75, 0.55)  # row 4, column 7, free
    # Row 0 is the top: the top row is entirely free, the block '@@' of rows 1-2 sits at y in [1.5, 2.5].
    assert not world.point_in_collision(np.linspace(0.1, 3.9, 20), np.full(20, 2.75)).any()
    assert world.point_in_collision(0.75, 2.25) and world.point_in_collision(0.75, 1.75)
    assert not world.point_in_collision(0.75, 1.25)


def test_small_map_polygons_are_merged() -> None:
    world = load_map(SMALL_MAP, 1.0)
    # Four blocked regions: the 2x2 '@' block, the single 'T', the 'TTTT' run and the corner '@'.
    assert len(world.obstacles) == 4
    areas = sorted(p.area for p in world.obstacles)
    assert areas == [1.0, 1.0, 4.0, 4.0]
    for poly in world.obstacles:
        assert poly.is_valid
        assert len(poly.exterior.coords) == 5  # rectangles, collinear vertices removed
    assert math.isclose(sum(areas), sum(row.count("@") + row.count("T") for row in SMALL_ROWS))


def test_map_with_hole_and_diagonal_contacts() -> None:
    rows = [
        "@@@@@.",
        "@...@.",
        "@.@.@.",
        "@...@@",
        "@@@@.@",
    ]
    world = parse_map_text(_map_text(rows), 1.0)
    assert all(p.is_valid for p in world.obstacles)
    assert any(len(p.interiors) == 1 for p in world.obstacles)
    assert math.isclose(sum(p.area for p in world.obstacles), sum(r.count("@") for r in rows))
    for r, row in enumerate(rows):
        for c, ch in enumerate(row):
            x, y = cell_centre(c, r, 1.0, len(rows))
            assert bool(world.point_in_collision(x, y)) == (ch == "@"), (r, c)


def test_all_blocked_chars_and_free_chars() -> None:
    rows = ["@TOW", ".GS."]
    grid = parse_map_grid(_map_text(rows))
    assert grid.height == 2 and grid.width == 4
    assert grid.blocked.tolist() == [[True, True, True, True], [False, False, False, False]]
    world = parse_map_text(_map_text(rows), 1.0)
    assert len(world.obstacles) == 1 and world.obstacles[0].area == 4.0


def test_free_map_has_no_obstacles_and_crlf_is_accepted() -> None:
    text = _map_text(["...", "..."]).replace("\n", "\r\n")
    world = parse_map_text(text, 0.25)
    assert world.obstacles == ()
    assert world.bounds == (0.0, 0.0, 0.75, 0.5)


def test_header_height_width_order_is_free() -> None:
    text = "type octile\nwidth 3\nheight 2\nmap\n...\n.@.\n"
    grid = parse_map_grid(text)
    assert (grid.height, grid.width) == (2, 3)
    assert grid.blocked[1, 1] and grid.blocked.sum() == 1


def test_load_map_grid_matches_file() -> None:
    grid = load_map_grid(SMALL_MAP)
    assert grid.map_type == "octile"
    assert grid.blocked.shape == (6, 8)
    assert grid.blocked[1, 5] and grid.blocked[5, 7] and not grid.blocked[0, 0]


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("", "empty file"),
        ("height 2\nwidth 2\nmap\n..\n..\n", "line 1: expected 'type <name>'"),
        ("type octile\nheight 2\nmap\n..\n..\n", "line 3: 'map' line before the 'width'"),
        ("type octile\nheight 2\nwidth 2\n", "header ends before 'map'"),
        ("type octile\nheight two\nwidth 2\nmap\n..\n..\n", "line 2: 'height' must be a positive integer"),
        ("type octile\nheight 0\nwidth 2\nmap\n", "line 2: 'height' must be a positive integer"),
        ("type octile\nheight 2\nheight 2\nwidth 2\nmap\n..\n..\n", "line 3: duplicate 'height'"),
        ("type octile\nheight 2\ndepth 2\nwidth 2\nmap\n..\n..\n", "line 3: expected a 'height <H>'"),
        ("type octile\nheight 3\nwidth 2\nmap\n..\n..\n", "declares height 3 but only 2 map rows"),
        ("type octile\nheight 2\nwidth 2\nmap\n..\n...\n", "line 6: map row 1 has 3 characters"),
        ("type octile\nheight 2\nwidth 3\nmap\n...\n..\n", "line 6: map row 1 has 2 characters"),
        ("type octile\nheight 2\nwidth 3\nmap\n...\n.x.\n", "line 6: column 2: invalid map character 'x'"),
        ("type octile\nheight 1\nwidth 2\nmap\n..\n@@\n", "line 6: unexpected content after the 1 map rows"),
    ],
)
def test_bad_map_format(text: str, fragment: str) -> None:
    with pytest.raises(MapFormatError) as info:
        parse_map_text(text, 1.0, source="broken.map")
    message = str(info.value)
    assert "broken.map" in message
    assert fragment in message


def test_bad_map_file_names_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.map"
    path.write_text(_map_text(["....", ".@?."]))
    with pytest.raises(MapFormatError, match=r"bad\.map: line 6: column 3: invalid map character '\?'"):
        load_map(path, 1.0)


def test_missing_map_file(tmp_path: Path) -> None:
    with pytest.raises(MapFormatError, match="nowhere.map.*file not found"):
        load_map(tmp_path / "nowhere.map", 1.0)


@pytest.mark.parametrize("cell_size", [0.0, -1.0, float("nan"), True, "1"])
def test_bad_cell_size(cell_size: object) -> None:
    with pytest.raises(ScenarioError, match="cell_size"):
        parse_map_text(_map_text([".."]), cell_size, source="x.map")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------------- .scen
def test_small_scen_entries() -> None:
    entries = load_scen(SMALL_SCEN)
    assert len(entries) == 3
    assert entries[0] == ScenEntry(0, "small.map", 8, 6, 0, 0, 7, 0, 7.0)
    assert entries[2].bucket == 1
    assert entries[2].optimal_length == pytest.approx(5.41421356)


def test_scen_coordinates_are_cell_centres() -> None:
    entry = load_scen(SMALL_SCEN)[2]  # start column 3 row 1, goal column 6 row 5
    assert entry.start_xy(1.0, 6) == (3.5, 4.5)
    assert entry.goal_xy(1.0, 6) == (6.5, 0.5)
    assert entry.start_xy(0.5, 6) == (1.75, 2.25)
    assert entry.goal_xy(0.5) == (3.25, 0.25)  # map height defaults to the entry's


def test_scen_cells_are_free_on_the_map() -> None:
    world = load_map(SMALL_MAP, 1.0)
    for entry in load_scen(SMALL_SCEN):
        for x, y in (entry.start_xy(1.0, 6), entry.goal_xy(1.0, 6)):
            assert not world.disk_in_collision(x, y, 0.3)


def test_scen_version_1_0_and_spaces() -> None:
    entries = parse_scen_text("version 1.0\n\n3 arena.map 49 49 1 2 3 4 2.5\n")
    assert entries == [ScenEntry(3, "arena.map", 49, 49, 1, 2, 3, 4, 2.5)]


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("", "empty file"),
        ("0\ta.map\t8\t6\t0\t0\t7\t0\t7\n", "line 1: expected 'version 1'"),
        ("version 2\n", "line 1: expected 'version 1'"),
        ("version 1\n0\ta.map\t8\t6\t0\t0\t7\t0\n", "line 2: expected 9 fields"),
        ("version 1\n0 a.map 8 6 0 0 7 0 7\nx a.map 8 6 0 0 7 0 7\n", "line 3: bucket must be an integer"),
        ("version 1\n0 a.map 8 6 0 0 7 zero 7\n", "line 2: goal y must be an integer"),
        ("version 1\n0 a.map 8 6 0 0 7 0 long\n", "line 2: optimal length must be a number"),
        ("version 1\n0 a.map 8 6 0 0 7 0 -1\n", "line 2: optimal length must be a finite non-negative"),
        ("version 1\n0 a.map 8 6 8 0 7 0 7\n", "line 2: start cell (8, 0) is outside the 8 x 6 map"),
        ("version 1\n0 a.map 8 6 0 0 7 6 7\n", "line 2: goal cell (7, 6) is outside the 8 x 6 map"),
        ("version 1\n0 a.map 0 6 0 0 0 0 0\n", "line 2: map width and height must be positive"),
    ],
)
def test_bad_scen_format(text: str, fragment: str) -> None:
    with pytest.raises(MapFormatError) as info:
        parse_scen_text(text, source="broken.scen")
    message = str(info.value)
    assert "broken.scen" in message
    assert fragment in message


def test_bad_scen_file_names_file(tmp_path: Path) -> None:
    path = tmp_path / "bad.scen"
    path.write_text("version 1\n0 a.map 8 6 0 0 7 0\n")
    with pytest.raises(MapFormatError, match=r"bad\.scen: line 2"):
        load_scen(path)
    with pytest.raises(MapFormatError, match="missing.scen.*file not found"):
        load_scen(tmp_path / "missing.scen")
