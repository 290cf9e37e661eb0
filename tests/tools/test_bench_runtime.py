"""``format_runtime`` on a hand-made result (pure: no fleet is run)."""

from __future__ import annotations

from voronav.agent.process import CPU_LINE
from voronav.tools.bench import RUNTIME_TARGETS, agent_cpu, format_runtime, runtime_verdicts


def _row(agents: int, env: str, **kw) -> dict:
    row = {"agents": agents, "env": env, "ok": True, "end_reason": "all arrived", "error": None, "sim_s": 60.0,
           "wall_s": 30.0, "steady_wall_s": 24.0, "wall_per_sim": 0.5, "steady_wall_per_sim": 0.4,
           "tick_p50_ms": 1.25, "tick_p99_ms": 14.5, "live_after_s": 6.3, "rss_mb_median": 70.2,
           "rss_mb_max": 75.9, "pss_mb_median": 40.1, "pss_mb_max": 44.4, "success_rate": 1.0, "collided": 0,
           "deadlocked": 0}
    row.update(kw)
    return row


def _result() -> dict:
    return {"mode": "lockstep", "cpus": 2, "bench_wall_s": 1234.0, "targets": dict(RUNTIME_TARGETS),
            "rows": [_row(10, "env1"),
                     _row(60, "env1", sim_s=120.0, wall_s=150.0, steady_wall_s=132.0, wall_per_sim=1.25,
                          steady_wall_per_sim=1.1, rss_mb_max=91.5, collided=2, deadlocked=1,
                          success_rate=0.95),
                     _row(200, "warehouse", ok=False, end_reason="interrupted", error="aborted: memory",
                          sim_s=None, wall_s=None, steady_wall_s=None, wall_per_sim=None,
                          steady_wall_per_sim=None, tick_p50_ms=None, tick_p99_ms=None)]}


def test_format_runtime_shows_the_figures() -> None:
    text = format_runtime(_result())
    assert "lockstep" in text and "2 CPUs" in text and "1234 s" in text
    lines = text.splitlines()
    row10 = next(line for line in lines if line.split()[:2] == ["10", "env1"])
    for figure in ("60.0", "30.0", "0.50", "0.40", "1.25", "14.50", "6.3", "70.2/75.9", "40.1/44.4", "1.00",
                   "all arrived"):
        assert figure in row10
    row60 = next(line for line in lines if line.split()[:2] == ["60", "env1"])
    for figure in ("120.0", "150.0", "1.25", "1.10", "70.2/91.5", "0.95"):
        assert figure in row60
    assert row60.split()[-5:-2] == ["0.95", "2", "1"]  # success, collided, deadlocked
    row200 = next(line for line in lines if line.split()[:2] == ["200", "warehouse"])
    assert "FAILED: aborted: memory" in row200 and " - " in row200


def test_format_runtime_targets() -> None:
    text = format_runtime(_result())
    assert "MISS 60 agents lockstep at least as fast as real time: steady wall/sim 1.10 (total 1.25)" in text
    assert "--  200 agents: <= 2 wall s per sim s steady, all live <= 60 s: not measured" in text
    assert "MISS median agent PSS <= 30 MB: largest median PSS 40.1 MB (at 200 agents)" in text
    verdicts = runtime_verdicts({"rows": [_row(10, "env1", pss_mb_median=25.0)], "targets": dict(RUNTIME_TARGETS)})
    assert [met for _, met, _ in verdicts] == [None, None, None, True]
    fast = runtime_verdicts({"rows": [_row(200, "warehouse", steady_wall_per_sim=1.8, live_after_s=70.0),
                                      _row(500, "warehouse-x2")], "targets": dict(RUNTIME_TARGETS)})
    assert [met for _, met, _ in fast][1:3] == [False, True]  # too slow to come up; 500 completed
    assert "--  60 agents" in format_runtime({"rows": [_row(10, "env1")], "mode": "lockstep"})


def test_the_inprocess_bench_measures_a_small_run_in_a_process_of_its_own() -> None:
    from voronav.tools.bench import bench_inprocess, format_inprocess, inprocess_verdicts

    result = bench_inprocess([4], time_limit=2.0)
    (row,) = result["rows"]
    assert row["agents"] == 4 and row["env"] == "env1" and row["sim_s"] == 2.0
    assert row["robot_ticks"] == 4 * 20 and row["setup_s"] > 0 and row["peak_rss_mb"] > 50
    assert row["cpu_ms"] > 0 and abs(row["robot_cpu_ms"] + row["world_cpu_ms"] - row["cpu_ms"]) < 1e-9
    text = format_inprocess(result)
    line = next(ln for ln in text.splitlines() if ln.split()[:2] == ["4", "env1"])
    assert f"{row['cpu_ms']:.3f}" in line and "time limit" in line
    assert [met for _, met, _ in inprocess_verdicts(result)] == [None, None]  # 200 and 1000 not measured
    fake = dict(result, rows=[dict(row, agents=200, cpu_ms=0.9, robot_cpu_ms=0.8, world_cpu_ms=0.1),
                              dict(row, agents=1000, sim_s=41.0, end_reason="interrupted")])
    assert [met for _, met, _ in inprocess_verdicts(fake)] == [True, False]
    oom = dict(result, rows=[{"agents": 1000, "env": "warehouse", "wall_s": 812.0,
                              "error": "_ArrayMemoryError: Unable to allocate 10.2 MiB"}])
    assert "1000 warehouse  FAILED after 812 s: _ArrayMemoryError" in format_inprocess(oom)
    assert inprocess_verdicts(oom)[1][1] is False


def test_the_median_robots_cpu_split_comes_from_the_agents_logs(tmp_path) -> None:
    for i, (setup, core, run, ticks) in enumerate([(1.0, 0.2, 0.5, 100), (3.0, 0.4, 0.6, 100), (2.0, 0.3, 0.9, 100)]):
        (tmp_path / f"agent-{i}.log").write_text(f"something else\n{CPU_LINE} "
                                                 f'{{"setup_s": {setup}, "core_s": {core}, "run_s": {run}, '
                                                 f'"ticks": {ticks}}}\n')
    (tmp_path / "agent-7.log").write_text("voronav agent 7: Traceback ...\n")  # died before reporting
    (tmp_path / "agent-8.log").write_text(f"{CPU_LINE} {{not json\n")
    cpu = agent_cpu(tmp_path)
    assert cpu["agent_cpu_reports"] == 3
    assert cpu["agent_setup_cpu_s"] == 2.0
    assert abs(cpu["agent_core_cpu_ms"] - 3.0) < 1e-9 and abs(cpu["agent_rest_cpu_ms"] - 3.0) < 1e-9
    assert agent_cpu(tmp_path / "none")["agent_cpu_reports"] == 0
    text = format_runtime({**_result(), "rows": [_row(10, "env1", **cpu, world_cpu_ms=0.5)]})
    assert "core 3.000  rest 3.000  world 0.500  set-up 2.00 s  (3 robots reported)" in text
