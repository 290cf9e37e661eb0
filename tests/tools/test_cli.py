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
