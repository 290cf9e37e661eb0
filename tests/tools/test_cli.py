import json

import pytest

from tools.cli import main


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
