"""``voronav bench maps``: suites from a folder or a TOML, real (tiny) in-process runs, resuming, the Markdown
summary and its path ratio, pictures of failed runs, and errors that name what is wrong."""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
from pathlib import Path

import pytest

from voronav.tools import mapbench
from voronav.tools.mapbench import COLUMNS, MapCase, SuiteError, expand_suite, load_suite, read_rows

DATA = Path(__file__).resolve().parents[1] / "data"
DOOR_MAP = DATA / "mapbench_door.map"  # 12 x 8 cells, a wall with a one-cell door; 4 robots crossing it
DOOR_SCEN = DATA / "mapbench_door-random-1.scen"
SUITE = DATA / "mapbench_suite.toml"  # the door map, k = 2, full and independent


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="voronav bench")
    mapbench.add_maps_parser(p.add_subparsers(dest="what", required=True))
    return p


def bench(*argv) -> tuple[int, str]:
    """``voronav bench maps ARGV`` through the module's parser: (exit code, stdout)."""
    args = _parser().parse_args(["maps", *map(str, argv)])
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = args.func(args)
    return rc, buf.getvalue()


def _table(text: str) -> list[list[str]]:
    """The Markdown table's body rows, as cells."""
    lines = [ln for ln in text.splitlines() if ln.startswith("| ")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[1:]]


# ------------------------------------------------------------------------------------------ cases and ids
def test_run_ids_are_stable_and_short():
    assert MapCase(str(DOOR_MAP), str(DOOR_SCEN), 20, "full").run_id == "mapbench_door-r1-n20-full"
    assert MapCase(str(DOOR_MAP), str(DOOR_SCEN), 2, "bvc", 0.5).run_id == "mapbench_door-r1-n2-bvc-c0.5"
    assert mapbench.scen_tag("room-32-32-4", "x/room-32-32-4-random-3.scen") == "r3"
    assert mapbench.scen_tag("room-32-32-4", "room-32-32-4-even-1.scen") == "even-1"
    assert mapbench.scen_tag("room", "other.scen") == "other"


def test_columns_hold_every_metric():
    from voronav.tools.sweep import METRICS

    assert set(METRICS) <= set(COLUMNS) and len(set(COLUMNS)) == len(COLUMNS)
    assert COLUMNS[:6] == ("run_id", "map", "scen", "agents", "variant", "cell_size")


def test_the_packaged_suite():
    maps = mapbench.suite_from_folder(mapbench.packaged_maps())
    assert len(maps) == 7 and all(len(m.scens) == 3 for m in maps)
    cases = expand_suite(maps)
    assert len(cases) == 7 * 3 * 3 * 3 and len({c.run_id for c in cases}) == len(cases)
    assert "room-32-32-4-r1-n20-full" in {c.run_id for c in cases}
    picked = expand_suite(mapbench.suite_from_folder(mapbench.packaged_maps(), only=["empty-32-32"], scens=[2]),
                          agents=[10], variants=["independent"])
    assert [c.run_id for c in picked] == ["empty-32-32-r2-n10-independent"]


def test_a_suite_toml_and_overrides():
    name, maps = load_suite(SUITE)
    assert name == "door suite" and [m.name for m in maps] == ["mapbench_door"]
    assert [c.run_id for c in expand_suite(maps)] == ["mapbench_door-r1-n2-full", "mapbench_door-r1-n2-independent"]
    assert [c.run_id for c in expand_suite(maps, agents=[3], variants=["bvc"])] == ["mapbench_door-r1-n3-bvc"]


def test_perturbed_cases_move_every_start_a_little_and_the_same_way_for_every_variant():
    """--perturb N: N more runs per case, seeds 1..N, each start moved by at most perturb_by along each axis;
    the same moves for the same seed whatever the variant or k (a paired comparison), other moves for another
    seed, none for seed 0 (the scen file's starts)."""
    plain = MapCase(str(DOOR_MAP), str(DOOR_SCEN), 4, "full").scenario()
    full1 = MapCase(str(DOOR_MAP), str(DOOR_SCEN), 4, "full", perturb=1).scenario()
    bvc1 = MapCase(str(DOOR_MAP), str(DOOR_SCEN), 4, "bvc", perturb=1).scenario()
    full2 = MapCase(str(DOOR_MAP), str(DOOR_SCEN), 4, "full", perturb=2).scenario()
    wide = MapCase(str(DOOR_MAP), str(DOOR_SCEN), 4, "full", perturb=1, perturb_by=0.2).scenario()
    moves = [[(b.start[0] - a.start[0], b.start[1] - a.start[1]) for a, b in zip(plain.agents, sc.agents)]
             for sc in (full1, bvc1, full2, wide)]
    assert moves[0] == moves[1] and moves[0] != moves[2]
    assert all(0 < max(abs(dx), abs(dy)) <= 0.01 for dx, dy in moves[0] + moves[2])
    assert max(max(abs(dx), abs(dy)) for dx, dy in moves[3]) > 0.01
    assert [a.goal for a in full1.agents] == [a.goal for a in plain.agents]
    assert [a.start[2] for a in full1.agents] == [a.start[2] for a in plain.agents]
    name, maps = load_suite(SUITE)
    ids = [c.run_id for c in expand_suite(maps, perturb=2)]
    assert ids == [f"mapbench_door-r1-n2-{v}{p}" for v in ("full", "independent") for p in ("", "-p1", "-p2")]
    assert [c.run_id for c in expand_suite(maps, variants=["bvc"], perturb=1, perturb_by=0.05)] == \
        ["mapbench_door-r1-n2-bvc", "mapbench_door-r1-n2-bvc-p1x0.05"]
    with pytest.raises(SuiteError, match="--perturb must be a whole number >= 0"):
        expand_suite(maps, perturb=-1)
    with pytest.raises(SuiteError, match=r"--perturb-by must be a distance in \(0, 0.5\] m"):
        expand_suite(maps, perturb=1, perturb_by=0.6)


SUITE_MAP = f'[[maps]]\nmap = "{DOOR_MAP}"\n'


@pytest.mark.parametrize("text, key, also", [
    ("maps = []", "[maps]", "non-empty array"),
    ('name = "x"', "[maps]", "missing key"),
    ("agents = 5\n" + SUITE_MAP, "[agents]", "expected a list"),
    ("agents = [0]\n" + SUITE_MAP, "[agents]", ">= 1"),
    ('variants = ["fulll"]\n' + SUITE_MAP, "[variants]", "did you mean 'full'"),
    ("celsize = 1.0\n" + SUITE_MAP, "[celsize]", "did you mean 'cell_size'"),
    (SUITE_MAP + "agnets = [2]", "[maps[0].agnets]", "did you mean 'agents'"),
    (SUITE_MAP + "cell_size = -1\nscens = [1]", "[maps[0].cell_size]", "positive"),
    (SUITE_MAP, "[scens[1]]", "no scen file mapbench_door-random-2.scen"),
    ('scens = ["a.scen"]\n' + SUITE_MAP, "[scens]", "whole numbers"),
    (SUITE_MAP + "scens = [7]", "[maps[0].scens[0]]", "mapbench_door-random-7.scen"),
    (SUITE_MAP + 'scens = ["nope.scen"]', "[maps[0].scens[0]]", "not found"),
    (SUITE_MAP + 'variants = ["orc"]\nscens = [1]', "[maps[0].variants]", "unknown variant"),
    ('[[maps]]\nmap = "nope.map"', "[maps[0].map]", "not found"),
    ("[[maps]]\nscens = [1]", "[maps[0].map]", "missing key"),
    ("maps = [", "", "invalid TOML"),
])
def test_bad_suite_toml_names_the_key(tmp_path, text, key, also):
    path = tmp_path / "suite.toml"
    path.write_text(text)
    with pytest.raises(SuiteError) as err:
        load_suite(path)
    assert str(path) in str(err.value) and key in str(err.value) and also in str(err.value)


def test_only_an_unknown_map_errors(tmp_path):
    with pytest.raises(SuiteError, match=r"no map named 'mapbench_dor'.*did you mean 'mapbench_door'"):
        bench("--maps", DATA, "--only", "mapbench_dor", "-o", tmp_path / "m.csv")
    with pytest.raises(SuiteError, match="no map named 'nope'"):
        bench("--suite", SUITE, "--only", "nope", "-o", tmp_path / "m.csv")
    assert not (tmp_path / "m.csv").exists()


def test_a_missing_scen_file_errors(tmp_path):
    with pytest.raises(SuiteError, match="no scen file mapbench_door-random-2.scen"):
        bench("--maps", DATA, "--only", "mapbench_door", "--scens", "1,2", "-o", tmp_path / "m.csv")


def test_too_few_pairs_fails_before_any_run(tmp_path):
    out = tmp_path / "m.csv"
    with pytest.raises(SuiteError) as err:
        bench("--maps", DATA, "--only", "mapbench_door", "--agents", "2,5", "--variants", "independent",
              "--scens", "1", "--no-mcap", "-o", out)
    assert "nothing was run" in str(err.value) and "k = 5" in str(err.value) and "only 4 entries" in str(err.value)
    assert not out.exists()


def test_options_are_checked_and_documented(capsys):
    parser = _parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["maps", "--variants", "full,fulll"])
    assert "did you mean 'full'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args(["maps", "--agents", "10,0"])
    with pytest.raises(SystemExit):
        parser.parse_args(["maps", "--maps", "a", "--suite", "b.toml"])
    with pytest.raises(SystemExit):
        parser.parse_args(["maps", "--perturb", "-1"])
    assert "expected a whole number >= 0, got '-1'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args(["maps", "--perturb", "2", "--perturb-by", "0"])
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices["maps"]
    for action in sub._actions:
        assert action.help, action.dest
    args = parser.parse_args(["maps"])
    assert args.func is mapbench.cmd_bench_maps and args.output == "runs/maps.csv"


def test_summary_means_and_path_ratio():
    def row(m, k, v, scen, path, sr=1.0, makespan=30.0):
        return {"run_id": f"{m}-{scen}-n{k}-{v}", "map": m, "scen": scen, "agents": k, "variant": v,
                "cell_size": 1.0, "success_rate": sr, "collided": round((1 - sr) * k), "robot_contact": 1,
                "obstacle_contact": 0, "deadlocked": 0, "makespan": makespan, "path_length": path,
                "run_wall_s": 2.0, "end_reason": "all arrived", "mcap": "", "png": ""}
    rows = [row("a", 10, "full", "r1", 12.0), row("a", 10, "full", "r2", 14.0),
            row("a", 10, "independent", "r1", 10.0, sr=0.5), row("a", 10, "independent", "r2", 10.0),
            row("b", 10, "full", "r1", 20.0, makespan=None)]
    s = {(x["map"], x["variant"]): x for x in mapbench.summarize_maps(rows)}
    assert s["a", "full"]["path_ratio"] == pytest.approx(1.3) and s["a", "full"]["runs"] == 2
    assert s["a", "independent"]["success_rate"] == pytest.approx(0.75)
    assert s["a", "independent"]["robot_contact"] == pytest.approx(0.1)
    assert s["b", "full"]["path_ratio"] is None
    table = _table(mapbench.markdown_summary(rows))
    assert [r[:3] for r in table] == [["a", "10", "full"], ["a", "10", "independent"], ["b", "10", "full"]]
    assert table[0][10] == "1.30" and table[1][10] == "1.00" and table[2][10] == "–" and table[2][9] == "–"
    md = mapbench.markdown_summary(rows)
    assert "Failed runs (SR < 1): 1 of 5" in md and "no picture (the run was not recorded" in md


# ---------------------------------------------------------------------------------------------- real runs
@pytest.fixture(scope="module")
def unrecorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("mapbench") / "m.csv"
    rc, text = bench("--maps", DATA, "--only", "mapbench_door", "--agents", "2,4", "--variants", "full,independent",
                     "--scens", "1", "--no-mcap", "--jobs", "1", "--quiet", "--json", "-o", out)
    return out, rc, text


def test_one_row_per_run(unrecorded):
    out, rc, text = unrecorded
    assert rc == 0 and json.loads(text.splitlines()[-1])["made"] == 4
    with open(out, newline="") as f:
        assert tuple(next(csv.reader(f))) == COLUMNS
    rows = {r["run_id"]: r for r in read_rows(out)}
    assert sorted(rows) == sorted(f"mapbench_door-r1-n{k}-{v}" for k in (2, 4) for v in ("full", "independent"))
    for r in rows.values():
        assert r["runner"] == "inprocess" and r["mcap"] == "" and r["png"] == ""
        assert r["time_limit"] > 0 and 0.0 <= r["success_rate"] <= 1.0 and r["run_wall_s"] > 0
        assert r["agents"] in (2, 4) and r["map"] == "mapbench_door" and r["scen"] == "r1"
        assert r["collided_fraction"] == pytest.approx(r["collided"] / r["agents"])
    # no avoidance: the robots meet head-on in the door
    crossing = rows["mapbench_door-r1-n2-independent"]
    assert crossing["success_rate"] < 1 and crossing["robot_contact"] > 0


def test_a_perturbed_run_is_a_row_of_its_own(tmp_path):
    """--perturb 1: each case twice, the second with its starts moved, in rows that say so; the summary counts
    both runs of the case."""
    out = tmp_path / "p.csv"
    rc, text = bench("--maps", DATA, "--only", "mapbench_door", "--agents", "2", "--variants", "full",
                     "--scens", "1", "--perturb", "1", "--no-mcap", "--jobs", "1", "--quiet", "--json", "-o", out)
    assert rc == 0 and json.loads(text.splitlines()[-1])["made"] == 2
    rows = {r["run_id"]: r for r in read_rows(out)}
    assert sorted(rows) == ["mapbench_door-r1-n2-full", "mapbench_door-r1-n2-full-p1"]
    assert (rows["mapbench_door-r1-n2-full"]["perturb"], rows["mapbench_door-r1-n2-full"]["perturb_by"]) == (0, 0)
    assert (rows["mapbench_door-r1-n2-full-p1"]["perturb"], rows["mapbench_door-r1-n2-full-p1"]["perturb_by"]) == \
        (1, 0.01)
    md = mapbench.markdown_summary(list(rows.values()))
    assert _table(md)[0][3] == "2"  # runs of map x k x variant
    srs = [r["success_rate"] for r in rows.values()]
    given = rows["mapbench_door-r1-n2-full"]["success_rate"]
    spread = md.split("### How far a case swings with its starts")[1]
    assert f"| mapbench_door | 2 | r1 | {given:.2f}; {sum(srs) / 2:.2f} ({min(srs):.2f}–{max(srs):.2f}, 2 runs) |" \
        in spread
    assert "How far a case swings" not in mapbench.markdown_summary([rows["mapbench_door-r1-n2-full"]])


def test_resuming_runs_nothing(unrecorded):
    out, _, _ = unrecorded
    rc, text = bench("--maps", DATA, "--only", "mapbench_door", "--agents", "2,4", "--variants", "full,independent",
                     "--scens", "1", "--no-mcap", "--quiet", "--json", "-o", out)
    assert rc == 0 and json.loads(text.splitlines()[-1])["made"] == 0 and len(read_rows(out)) == 4


def test_markdown_rows_and_path_ratio(unrecorded):
    out, _, text = unrecorded
    rows = {(r["agents"], r["variant"]): r for r in read_rows(out)}
    table = _table(text)
    assert [r[1:3] for r in table] == [["2", "full"], ["2", "independent"], ["4", "full"], ["4", "independent"]]
    for cells in table:
        k, variant = int(cells[1]), cells[2]
        r, base = rows[k, variant], rows[k, "independent"]
        assert cells[3] == "1" and cells[4] == f"{r['success_rate']:.2f}"
        assert cells[10] == f"{r['path_length'] / base['path_length']:.2f}"
    assert out.with_suffix(".md").read_text().strip() in text
    assert "no picture (the run was not recorded: --no-mcap)" in text
    # the summary alone, from the CSV: the same table; without independent the ratio is "–"
    rc, again = bench("--summary-only", "-o", out)
    assert rc == 0 and _table(again) == table
    rc, full_only = bench("--summary-only", "--variants", "full", "-o", out)
    assert [r[10] for r in _table(full_only)] == ["–", "–"]


def test_a_failed_recorded_run_gets_a_picture(tmp_path):
    out = tmp_path / "suite.csv"
    rc, text = bench("--suite", SUITE, "--jobs", "1", "--quiet", "-o", out)
    assert rc == 0
    rows = {r["variant"]: r for r in read_rows(out)}
    assert set(rows) == {"full", "independent"}
    for r in rows.values():
        assert Path(r["mcap"]).is_file() and Path(r["mcap"]).parent == tmp_path / "suite"
        assert bool(r["png"]) == (r["success_rate"] < 1)
    png = Path(rows["independent"]["png"])
    assert png.is_file() and png.stat().st_size > 0 and png.with_suffix(".mcap") == Path(rows["independent"]["mcap"])
    assert f"picture [{png.name}](suite/{png.name})" in text and "## door suite" in text


@pytest.mark.slow
def test_parallel_runs(tmp_path, monkeypatch):
    pools = []

    class Pool(mapbench.ProcessPoolExecutor):
        def __init__(self, *a, **kw):
            pools.append(kw)
            super().__init__(*a, **kw)
    monkeypatch.setattr(mapbench, "ProcessPoolExecutor", Pool)
    out = tmp_path / "p.csv"
    rc, text = bench("--suite", SUITE, "--agents", "2,3", "--variants", "independent", "--no-mcap", "--jobs", "2",
                     "--json", "-o", out)
    assert rc == 0 and sorted(r["agents"] for r in read_rows(out)) == [2, 3]
    assert "mapbench_door-r1-n3-independent: SR" in text  # a line per run
    assert json.loads(text.splitlines()[-1])["made"] == 2
    assert [(p["max_workers"], p["mp_context"].get_start_method()) for p in pools] == [(2, "spawn")]


@pytest.mark.e2e
def test_a_fleet_of_processes(tmp_path):
    out = tmp_path / "f.csv"
    rc, _ = bench("--suite", SUITE, "--variants", "full", "--processes", "--quiet", "-o", out)
    (row,) = read_rows(out)
    assert rc == 0 and row["runner"] == "processes" and Path(row["mcap"]).is_file()


def test_the_results_table_in_the_docs_is_the_committed_suite():
    """docs/benchmarks.md's results table is the summary of docs/maps-suite.csv, cell for cell."""
    from voronav.tools.mapbench import markdown_summary

    repo = Path(__file__).resolve().parents[2]
    rows = read_rows(repo / "docs" / "maps-suite.csv")
    assert len(rows) == 189
    md = markdown_summary(rows)
    table = md[md.index("| map | k |"):md.index("\n\n", md.index("| map | k |"))]
    assert table in (repo / "docs" / "benchmarks.md").read_text()
