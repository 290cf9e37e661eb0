"""Benchmarks that print figures (never timed tests): ``voronav bench planner``."""

from __future__ import annotations

import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from agent.lattice import build_lattice
from agent.planner import Planner
from agent.primitives import primitive_set
from world.scenario import load_scenario


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs)) if xs else float("nan")


def _peak_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20


def bench_planner(scenario_spec: str = "env1", *, resolution: float | None = None, runs: int = 5,
                  ara_queries: int = 3, progress=None) -> dict:
    """Lattice build (cold, cached), cost-to-go, path extraction, successor lookup and ARA* timings (medians)."""
    from agent.search import ara_star

    scenario = load_scenario(scenario_spec)
    robot, pl = scenario.robot, scenario.planner
    res = resolution or pl.resolution
    prims = primitive_set(resolution=res, turning_radius=robot.turning_radius, v_max=robot.v_max,
                          omega_max=robot.omega_max, reverse=pl.reverse)
    say = progress or (lambda msg: None)
    out: dict = {"scenario": scenario.name, "resolution": res, "primitives": len(prims.primitives), "runs": runs}
    with tempfile.TemporaryDirectory(prefix="voronav-bench-") as tmp:
        cold = []
        for r in range(max(1, min(runs, 3))):
            root = Path(tmp) / f"cold{r}"
            say(f"cold lattice build {r + 1}")
            t0 = time.perf_counter()
            lat = build_lattice(scenario.world, prims, robot.radius, pl.margin, cache_root=root)
            cold.append(time.perf_counter() - t0)
        cached = []
        for _ in range(runs):
            t0 = time.perf_counter()
            lat = build_lattice(scenario.world, prims, robot.radius, pl.margin, cache_root=Path(tmp) / "cold0")
            cached.append(time.perf_counter() - t0)
        out.update(states=int(lat.n_states), valid_states=int(np.count_nonzero(lat.valid)), edges=int(lat.n_edges),
                   build_cold_s=_median(cold), build_cached_s=_median(cached))
        agents = list(scenario.agents)
        ctg_t, path_t, succ_t, lengths = [], [], [], []
        for r in range(runs):
            agent = agents[r % len(agents)]
            planner = Planner(lat, cache_size=1)  # a fresh cache: every run computes its field
            say(f"cost-to-go {r + 1}")
            t0 = time.perf_counter()
            ctg = planner.cost_to_go((agent.goal[0], agent.goal[1]), tolerance=scenario.goal_tolerance)
            ctg_t.append(time.perf_counter() - t0)
            s = lat.nearest_state(*agent.start)
            t0 = time.perf_counter()
            path = planner.extract_path(s, ctg)
            path_t.append(time.perf_counter() - t0)
            lengths.append(path.length)
            # successor lookup along the path: what congestion replanning asks at every tick
            states = path.states[:: max(1, len(path.states) // 50)]
            reps = 20
            t0 = time.perf_counter()
            for _ in range(reps):
                for st in states:
                    planner.successor_costs(int(st), ctg)
            succ_t.append((time.perf_counter() - t0) / (reps * len(states)))
        out.update(cost_to_go_s=_median(ctg_t), path_extract_s=_median(path_t), successor_lookup_s=_median(succ_t),
                   path_length_m=_median(lengths))
        ara_t, ara_ok = [], True
        planner = Planner(lat, cache_size=1)
        for r in range(max(1, ara_queries)):
            agent = agents[r % len(agents)]
            s = lat.nearest_state(*agent.start)
            goals = lat.goal_states(agent.goal[0], agent.goal[1], scenario.goal_tolerance)
            say(f"ARA* {r + 1}")
            t0 = time.perf_counter()
            result = ara_star(lat, s, goals, epsilons=(1.0,))
            ara_t.append(time.perf_counter() - t0)
            ctg = planner.cost_to_go((agent.goal[0], agent.goal[1]), tolerance=scenario.goal_tolerance)
            ara_ok &= bool(abs(result.cost - ctg.cost[s]) <= 1e-6)
        out.update(ara_s=_median(ara_t), ara_matches_cost_to_go=ara_ok)
        out["peak_rss_mb"] = round(_peak_rss_mb(), 1)
        del lat
    return out


PLANNER_TARGETS = {"build_cached_s": 0.5, "cost_to_go_s": 0.5, "path_extract_s": 0.005, "successor_lookup_s": 50e-6}


def format_planner(result: dict) -> str:
    """Human-readable table of a planner benchmark, with the issue's targets."""
    def fmt_t(v: float) -> str:
        if v < 1e-3:
            return f"{v * 1e6:8.1f} µs"
        if v < 1:
            return f"{v * 1e3:8.2f} ms"
        return f"{v:8.3f} s "

    lines = [f"planner benchmark: {result['scenario']} at {result['resolution']} m, medians of {result['runs']} runs",
             f"  primitives            {result['primitives']:>10}",
             f"  lattice states        {result['states']:>10}  ({result['valid_states']} free)",
             f"  lattice edges         {result['edges']:>10}"]
    for key, label in (("build_cold_s", "build (cold)"), ("build_cached_s", "build (from cache)"),
                       ("cost_to_go_s", "cost-to-go from goal"), ("path_extract_s", "path extraction"),
                       ("successor_lookup_s", "cost via every successor"), ("ara_s", "ARA* (eps=1)")):
        target = PLANNER_TARGETS.get(key)
        mark = "" if target is None else ("  ok   (< " + fmt_t(target).strip() + ")" if result[key] < target
                                          else "  SLOW (target < " + fmt_t(target).strip() + ")")
        lines.append(f"  {label:<22}{fmt_t(result[key])}{mark}")
    lines.append(f"  ARA* cost == cost-to-go: {result['ara_matches_cost_to_go']}")
    lines.append(f"  path length (median)  {result['path_length_m']:8.2f} m")
    lines.append(f"  peak RSS              {result['peak_rss_mb']:8.1f} MB")
    return "\n".join(lines)
