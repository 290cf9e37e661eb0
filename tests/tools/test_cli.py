import json

import pytest

from voronav.tools.cli import main


def test_scenario_show_writes_a_picture(tmp_path, capsys):
    out = tmp_path / "env1.png"
    assert main(["scenario", "show", "env1", "--agents", "10", "--spacing", "2", "-o", str(out)]) == 0
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert "10 agents, 5 corridors" in capsys.readouterr().out


def test_scenario_corridors_json(capsys):
    assert main(["scenario", "corridors", "env2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["scenario"] == "env2" and len(doc["corridors"]) == 5
    assert {"id", "polygon", "centreline", "ends", "length", "width"} <= set(doc["corridors"][0])


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    assert main(["scenario", "show", "no-such-scenario", "-o", str(tmp_path / "x.png")]) == 2
    assert "no-such-scenario" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('[map]\nbuiltin = "env1"\n[agents]\ngenerator = "rows"\ncount = 5\n[robot]\nradius = "big"\n')
    assert main(["scenario", "corridors", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "robot.radius" in err
    with pytest.raises(SystemExit):
        main(["scenario", "show", "env1", "--agents", "zero"])


def test_scenario_check_and_bench_json(capsys):
    assert main(["scenario", "check", "env1", "--agents", "5"]) == 0
    assert "every goal reachable" in capsys.readouterr().out
    assert main(["bench", "planner", "--scenario", "env1", "--runs", "1", "--ara-queries", "1", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("primitives", "states", "edges", "build_cold_s", "build_cached_s", "cost_to_go_s",
                "path_extract_s", "successor_lookup_s", "ara_s", "peak_rss_mb"):
        assert key in doc and doc[key] > 0
    assert doc["ara_matches_cost_to_go"] is True


@pytest.mark.slow
def test_run_inprocess_json_mcap_and_picture(tmp_path, capsys):
    mcap = tmp_path / "run.mcap"
    assert main(["run", "env1", "--agents", "4", "--inprocess", "--json", "--quiet", "-o", str(mcap)]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("agents", "collided", "deadlocked", "success_rate", "path_length", "makespan", "mcap"):
        assert key in doc
    assert doc["agents"] == 4 and doc["success_rate"] == 1.0 and doc["variant"] == "full"
    assert doc["mcap"] == str(mcap) and mcap.stat().st_size > 0
    assert mcap.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    assert main(["report", str(mcap), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("agents", "arrived", "collided", "deadlocked", "success_rate", "path_length", "makespan",
                "min_separation", "replans", "bookings_granted", "tick_p50_ms"):
        assert rep[key] == doc[key], key


def test_run_rejects_bad_channel_arguments(capsys):
    with pytest.raises(SystemExit):
        main(["run", "env1", "--beacon-loss", "1.5"])
    assert "probability" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["run", "env1", "--beacon-delay", "-3"])


def test_report_of_a_file_that_is_not_a_run(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_bytes(b"not an mcap file at all")
    assert main(["report", str(bad)]) == 2
    assert "x.mcap" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "missing.mcap")]) == 2


@pytest.mark.slow
def test_table_rows_json(capsys):
    assert main(["table", "--inprocess", "--rows", "env2:4:5", "--jobs", "1", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    doc = json.loads(out[-1])
    assert [(r["env"], r["agents"], r["variant"]) for r in doc["rows"]] == [("env2", 5, "independent"),
                                                                          ("env2", 5, "full")]
    for row in doc["rows"]:
        for key in ("env", "spacing", "agents", "variant", "collided", "deadlocked", "success_rate", "path_length"):
            assert key in row
    full = doc["rows"][1]
    assert full["success_rate"] == 1.0 and full["collided"] == 0
    assert any("ours / paper" in line for line in out)
    assert main(["table", "--inprocess", "--rows", "env9:4:5"]) == 2


class _ClosedPipe:
    """A stdout whose reader has gone away, as in `voronav scenario corridors env1 | head -1`."""

    def write(self, text):
        raise BrokenPipeError(32, "Broken pipe")

    def flush(self):
        raise BrokenPipeError(32, "Broken pipe")


def test_a_closed_stdout_pipe_ends_quietly(monkeypatch, capsys):
    import sys

    monkeypatch.setattr(sys, "stdout", _ClosedPipe())
    assert main(["scenario", "corridors", "env1"]) == 0
    assert "Traceback" not in capsys.readouterr().err


# ------------------------------------------------------------------------------------------- a newcomer's edges
@pytest.mark.slow
def test_an_interrupted_table_prints_the_rows_it_made(tmp_path):
    """Ctrl-C (SIGINT to the command alone) during `voronav table` finishes the runs in flight and prints the
    table of the runs made, then exits 130: minutes of runs are not thrown away."""
    import subprocess
    import sys

    from tests.e2e.conftest import interrupt, wait_for_children

    # runs of 3-16 s each, so that some are still in flight when Ctrl-C comes even on a fast, quiet machine
    cmd = [sys.executable, "-m", "voronav", "table", "--inprocess", "--rows", "env2:4:20,env1:4:20",
           "--variants", "independent,full", "--jobs", "2", "--quiet", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    wait_for_children(proc, 2, 60)
    out, err = interrupt(proc, 300, until="finishing the")
    assert proc.returncode == 130, err
    made = int(err.split(" of 4 runs made")[0].split()[-1])
    rows = json.loads(out.strip().splitlines()[-1])["rows"]
    assert 1 <= made < 4 and len(rows) == made  # the ones in flight were finished, the rest never started
    assert "ours / paper" in out and all(r["success_rate"] is not None for r in rows)


def test_version_and_the_exit_code_table_in_every_help(capsys):
    from voronav import __version__

    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"voronav {__version__}"
    for argv in (["--help"], ["run", "--help"], ["bench", "runtime", "--help"]):
        with pytest.raises(SystemExit):
            main(argv)
        out = capsys.readouterr().out
        assert "exit codes (every command):" in out and "130" in out and "could not be made" in out


def test_every_option_has_help_text():
    import argparse

    from voronav.tools.cli import build_parser

    def walk(parser, where):
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for name, child in action.choices.items():
                    yield from walk(child, f"{where} {name}")
            elif action.option_strings and action.dest != "help":
                yield where, action

    missing = [f"{where} {a.option_strings[-1]}" for where, a in walk(build_parser(), "voronav")
               if not a.help and a.dest != "version"]
    assert not missing, missing


def test_the_recording_and_the_picture_never_share_a_path(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "env1", "--agents", "2", "--inprocess", "--quiet", "-o", "paths.png"]) == 2
    err = capsys.readouterr().err
    assert "-o names the recording (RUN.mcap)" in err and "--png paths.png" in err
    assert main(["run", "env1", "--agents", "2", "--inprocess", "--quiet", "-o", "a.mcap", "--png", "a.mcap"]) == 2
    assert "must end in .png" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())  # bad input leaves nothing behind


def test_run_with_a_separate_picture_path(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "env1", "--agents", "2", "--inprocess", "--quiet", "-o", "rec/run.mcap",
                 "--png", "pics/paths.png", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["mcap"] == "rec/run.mcap" and doc["png"] == "pics/paths.png"
    assert (tmp_path / "rec" / "run.mcap").read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert (tmp_path / "pics" / "paths.png").read_bytes()[:4] == b"\x89PNG"
    assert not (tmp_path / "rec" / "run.png").exists()


def test_orca_without_pyrvo_is_one_line_before_anything_starts(tmp_path, monkeypatch, capsys):
    import sys

    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(sys.modules, "pyrvo", None)  # as if the extra were not installed
    for argv in (["run", "env1", "--agents", "2", "--variant", "orca", "--inprocess", "--quiet"],
                 ["run", "env1", "--agents", "2", "--variant", "orca", "--quiet"],
                 ["sweep", "--variants", "full,orca", "--seeds", "0", "--quiet"],
                 ["table", "--inprocess", "--rows", "env1:4:5", "--variants", "orca", "--quiet"]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "pip install 'pyrvo>=0.4'" in err[0], err
    assert not list(tmp_path.iterdir())  # no process was started, nothing was written


def test_summary_writes_a_file_only_when_asked(tmp_path, capsys):
    import shutil
    from pathlib import Path

    src = tmp_path / "s.csv"
    shutil.copy(Path(__file__).resolve().parents[2] / "docs" / "lag-sweep.csv", src)
    assert main(["summary", str(src)]) == 0
    assert "315 runs in" in capsys.readouterr().out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.csv"]
    assert main(["summary", str(src), "--markdown", "-o", str(tmp_path / "out.csv")]) == 0
    assert capsys.readouterr().out.startswith("| variant")
    assert (tmp_path / "out.csv").read_text().splitlines()[0].startswith("env,")


def test_an_interrupted_in_process_run_says_so(tmp_path, capsys):
    from voronav.tools.inprocess import run_recorded
    from voronav.tools.runfile import load_run
    from voronav.world.scenario import load_scenario

    sc = load_scenario("env1", agents=4)
    ticks = iter(range(10**6))
    mcap = tmp_path / "cut.mcap"
    _, summary = run_recorded(sc, mcap, should_stop=lambda: next(ticks) >= 150)  # "Ctrl-C" at tick 150
    assert summary.interrupted is True and summary.ok is False and summary.end_reason == "interrupted"
    doc = summary.to_dict()
    assert doc["sim_time"] == pytest.approx(15.0)
    assert doc["arrived"] == 0 and doc["deadlocked"] == 4  # still on their way
    assert main(["report", str(mcap), "--json"]) == 0
    out = capsys.readouterr().out
    doc = json.loads(out.strip().splitlines()[-1])
    assert doc["interrupted"] is True and doc["sim_time"] == pytest.approx(15.0)
    assert "INTERRUPTED at 15.0 sim s" in out and "success rate (partial)" in out
    assert len(load_run(mcap).times) == 151


def test_a_movingai_case_runs_straight_from_its_files(tmp_path, monkeypatch, capsys):
    from pathlib import Path

    data = Path(__file__).resolve().parents[1] / "data"
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(data / "small.map"), "--scen", str(data / "small.scen"), "--agents", "2",
                 "--inprocess", "--quiet", "--json", "-o", "m.mcap"]) == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["agents"] == 2 and doc["time_limit"] > 60  # derived: 3 x the longest trip + 60 s
    assert main(["run", str(data / "small.map"), "--spacing", "2", "--inprocess", "--quiet"]) == 2
    assert "--spacing is for the row generator" in capsys.readouterr().err
    assert main(["run", "env1", "--scen", "x.scen", "--inprocess", "--quiet"]) == 2
    assert "--scen goes with a MovingAI .map" in capsys.readouterr().err
