"""Benchmarks that print figures (never timed tests): ``voronav bench planner``, ``voronav bench runtime``,
``voronav bench inprocess``."""

from __future__ import annotations

import json
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from voronav.agent.lattice import build_lattice
from voronav.agent.planner import Planner
from voronav.agent.primitives import primitive_set
from voronav.world.scenario import load_scenario


def _median(xs: list[float]) -> float:
    return float(statistics.median(xs)) if xs else float("nan")


def _peak_rss_mb() -> float:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024.0 if sys.platform != "darwin" else kb / 2**20


def bench_planner(scenario_spec: str = "env1", *, resolution: float | None = None, runs: int = 5,
                  ara_queries: int = 3, progress=None) -> dict:
    """Lattice build (cold, cached), cost-to-go, path extraction, successor lookup and ARA* timings (medians)."""
    from voronav.agent.search import ara_star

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
        out.update(_bench_denials(scenario, lat, runs, say))
        out["peak_rss_mb"] = round(_peak_rss_mb(), 1)
        del lat
    return out


def _bench_denials(scenario, lat, runs: int, say) -> dict:
    """Case 3: the goal field around a denied corridor, by a fresh Dijkstra over the masked lattice (the code
    before the repair) and by the repair of the unblocked field, for each corridor and ``runs`` goals; medians
    of each and of the per-case ratio, and the share of states the repair searched. Then a replan while the
    denial lasts (a yield's disk at the robot's start added): fresh against the repair of the denial field
    (held, as the robot holds the field it drives on)."""
    from voronav.world.corridors import scenario_corridors

    corridors = scenario_corridors(scenario)
    if not corridors:
        return {}
    from shapely.geometry import Point

    fresh_t, repair_t, ratios, shares = [], [], [], []
    replan_fresh_t, replan_t, replan_ratios = [], [], []
    agents = list(scenario.agents)
    for r in range(runs):
        agent = agents[r % len(agents)]
        goal = (agent.goal[0], agent.goal[1])
        planner = Planner(lat, cache_size=4 + 2 * len(corridors))
        base = planner.cost_to_go(goal, tolerance=scenario.goal_tolerance)  # a robot has it from the start
        for c in corridors:
            say(f"denial field: goal {r + 1}, corridor {c.id}")
            blocked = (c.body,)
            t0 = time.perf_counter()
            fresh = planner.fresh_cost_to_go(goal, blocked, tolerance=scenario.goal_tolerance)
            fresh_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            denial = planner.cost_to_go(goal, blocked, tolerance=scenario.goal_tolerance)  # the robot drives on it
            repair_t.append(time.perf_counter() - t0)
            ratios.append(fresh_t[-1] / repair_t[-1])
            # a replan while the denial lasts: a yield's disk beside the robot, on top of the cached denial field
            disk = (Point(agent.start[0], agent.start[1]).buffer(0.6),)
            t0 = time.perf_counter()
            planner.fresh_cost_to_go(goal, blocked + disk, tolerance=scenario.goal_tolerance)
            replan_fresh_t.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            planner.cost_to_go(goal, blocked, tolerance=scenario.goal_tolerance, then=disk)
            replan_t.append(time.perf_counter() - t0)
            replan_ratios.append(replan_fresh_t[-1] / replan_t[-1])
            del denial
            changed = np.isfinite(base.cost) & (fresh.cost != base.cost)
            shares.append(float(np.count_nonzero(changed)) / max(1, int(np.count_nonzero(np.isfinite(base.cost)))))
    return {"denial_cases": len(ratios), "denial_fresh_s": _median(fresh_t), "denial_repair_s": _median(repair_t),
            "denial_ratio": _median(ratios),
            "denial_ratio_min": float(min(ratios)), "denial_changed_share": _median(shares),
            "replan_fresh_s": _median(replan_fresh_t), "replan_repair_s": _median(replan_t),
            "replan_ratio": _median(replan_ratios), "replan_ratio_min": float(min(replan_ratios))}


DENIAL_RATIO_TARGET = 10.0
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
    if "denial_cases" in result:
        ok = "ok" if result["denial_ratio"] >= DENIAL_RATIO_TARGET else "SLOW"
        lines += [f"  Case 3 denial field, {result['denial_cases']} cases (goal x corridor):",
                  f"    fresh Dijkstra      {fmt_t(result['denial_fresh_s'])}",
                  f"    repair              {fmt_t(result['denial_repair_s'])}",
                  f"    speed-up median     {result['denial_ratio']:8.1f} x  {ok} "
                  f"(target >= {DENIAL_RATIO_TARGET:.0f} x); smallest {result['denial_ratio_min']:.1f} x",
                  f"    states whose cost changed (median) {100 * result['denial_changed_share']:.1f} %",
                  "  a replan during the denial (+ a yield's disk at the robot, the denial field cached):",
                  f"    fresh Dijkstra      {fmt_t(result['replan_fresh_s'])}",
                  f"    repair              {fmt_t(result['replan_repair_s'])}",
                  f"    speed-up median     {result['replan_ratio']:8.1f} x; "
                  f"smallest {result['replan_ratio_min']:.1f} x"]
    lines.append(f"  path length (median)  {result['path_length_m']:8.2f} m")
    lines.append(f"  peak RSS              {result['peak_rss_mb']:8.1f} MB")
    return "\n".join(lines)


# ============================================================================================ runtime
RUNTIME_COUNTS = (10, 30, 60, 200)
ENV1_MAX_AGENTS = 60  # env1 holds up to 60 agents at 2 m spacing; more run in the warehouse
RUNTIME_SPACING = 2.0
INPROCESS_TARGETS = {"cpu_agents": 200, "cpu_ms": 1.0, "complete_agents": 1000, "complete_sim_s": 60.0}
RUNTIME_TARGETS = {"realtime_agents": 60, "speed_agents": 200, "speed_wall_per_sim": 2.0, "live_s": 60.0,
                   "complete_agents": 500, "pss_mb": 30.0}


def runtime_env(count: int) -> str:
    """The built-in the runtime benchmarks run ``count`` agents on: env1 up to 60 agents, else the warehouse."""
    return "env1" if count <= ENV1_MAX_AGENTS else "warehouse"


def runtime_scenario(count: int, *, time_limit: float | None = None):
    """The scenario the runtime benchmark runs for ``count`` agents: env1 up to 60 agents, else the warehouse,
    rows 2 m apart; ``time_limit`` (sim s) replaces the scenario's when given."""
    from dataclasses import replace

    sc = load_scenario(runtime_env(count), agents=count, spacing=RUNTIME_SPACING)
    return replace(sc, time_limit=float(time_limit)) if time_limit else sc


def _stats(values: dict) -> tuple[float | None, float | None]:
    xs = [float(v) for v in values.values()]
    return (round(_median(xs), 1), round(max(xs), 1)) if xs else (None, None)


def _runtime_row(count: int, sc, fr, bench_wall: float) -> dict:
    """One count's figures from a FleetRun."""
    s = fr.summary
    wall, sim = s.get("wall_time"), s.get("sim_time")
    world_live = s.get("world_ready_after", s.get("live_after"))  # world s until every process was live
    steady = wall - world_live if wall is not None and world_live is not None else None
    ratio = lambda w: (w / sim) if w is not None and sim else None  # noqa: E731
    rss_med, rss_max = _stats(fr.agent_rss_mb)
    pss_med, pss_max = _stats(fr.agent_pss_mb)
    bad_exits = {k: v for k, v in fr.exit_codes.items() if v not in (0, None)}
    return {"agents": count, "env": sc.name, "ok": bool(s.get("ok")), "end_reason": s.get("end_reason"),
            "error": s.get("error"), "sim_s": sim, "wall_s": wall, "steady_wall_s": steady,
            "wall_per_sim": ratio(wall), "steady_wall_per_sim": ratio(steady),
            "tick_p50_ms": s.get("tick_p50_ms"), "tick_p99_ms": s.get("tick_p99_ms"),
            "live_after_s": fr.live_after, "world_live_after_s": world_live,
            "rss_mb_median": rss_med, "rss_mb_max": rss_max, "pss_mb_median": pss_med, "pss_mb_max": pss_max,
            "memory_samples": len(fr.agent_rss_mb), "success_rate": s.get("success_rate"),
            "arrived": s.get("arrived"), "collided": s.get("collided"), "deadlocked": s.get("deadlocked"),
            "died": s.get("died"), "bench_wall_s": bench_wall, "bad_exit_codes": bad_exits,
            "mcap": s.get("mcap")}


def agent_cpu(logs: Path) -> dict:
    """The median robot process's CPU split from its log's last line (``agent/process.py``): set-up s before
    its first tick, and per tick its core's ms and the rest's (decoding, encoding, Zenoh's threads)."""
    from voronav.agent.process import CPU_LINE

    setup, core, rest = [], [], []
    for log in sorted(Path(logs).glob("agent-*.log")):
        try:
            lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.startswith(CPU_LINE)]
            d = json.loads(lines[-1][len(CPU_LINE):]) if lines else None
        except (OSError, ValueError):
            d = None
        if not isinstance(d, dict) or not d.get("ticks") or d.get("setup_s") is None:
            continue
        setup.append(float(d["setup_s"]))
        core.append(1e3 * float(d["core_s"]) / d["ticks"])
        rest.append(1e3 * (float(d["run_s"]) - float(d["core_s"])) / d["ticks"])
    med = {k: _median(xs) if xs else None for k, xs in (("agent_setup_cpu_s", setup), ("agent_core_cpu_ms", core),
                                                         ("agent_rest_cpu_ms", rest))}
    return {**med, "agent_cpu_reports": len(core)}


def _cpu_s() -> tuple[float, float]:
    """(this process's, its reaped children's) user + system CPU seconds."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime


class _MemoryGuard:
    """Interrupts the current fleet run (SIGINT to this process, which run_fleet handles by stopping the
    world, then every child) when the machine's available memory falls below ``floor_mb``: better a reported
    abort than the OOM killer picking processes. Only armed in the main thread (where run_fleet catches it)."""

    def __init__(self, floor_mb: float) -> None:
        import threading

        from voronav.tools.orchestrator import mem_available_mb

        self.floor_mb = floor_mb
        self.tripped: float | None = None  # MemAvailable (MB) when it fired
        self.lowest: float | None = None
        self._stop = threading.Event()
        self._thread = None
        if floor_mb > 0 and threading.current_thread() is threading.main_thread() and mem_available_mb():
            self._thread = threading.Thread(target=self._watch, daemon=True)
            self._thread.start()

    def _watch(self) -> None:
        import signal

        from voronav.tools.orchestrator import mem_available_mb

        while not self._stop.wait(0.5):
            avail = mem_available_mb()
            if avail is None:
                continue
            self.lowest = avail if self.lowest is None else min(self.lowest, avail)
            if avail < self.floor_mb and self.tripped is None:
                self.tripped = avail
                os.kill(os.getpid(), signal.SIGINT)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)


def bench_runtime(counts: list[int] | tuple[int, ...] = RUNTIME_COUNTS, *, mode: str = "lockstep",
                  time_limit: float | None = None, workdir: Path | None = None, memory_floor_mb: float = 1024.0,
                  progress=None, deliveries: tuple[str, ...] | list[str] = ("tick",),
                  hosts: tuple[str, ...] | list[str] = ("auto",),
                  zenoh_threads: tuple[str, ...] | list[str] = ("zenoh",)) -> dict:
    """Run the fleet (one process per robot) once per agent count and report speed, latency and memory.

    Counts up to 60 run env1, more the warehouse, rows 2 m apart. Each MCAP (and the children's logs, in
    ``<mcap>.logs/``) goes to ``workdir``, or to a temporary folder that is removed unless a run failed.
    A run is interrupted when the machine's available memory falls below ``memory_floor_mb`` (0: never).
    ``progress`` gets one line per count (and one every 30 s of a run). Each count runs once per delivery of
    ``deliveries`` ("tick", "cells"), each robot host of ``hosts`` and each setting of ``zenoh_threads``
    (orchestrator.ZENOH_THREADS), one after the other: the same fleet measured side by side. CPU is this
    process's (the embedded router's) plus every child's (world, service, robots), from getrusage."""
    import shutil

    from voronav.tools.orchestrator import FleetOptions, run_fleet

    say = progress or (lambda msg: None)
    keep = workdir is not None
    root = Path(workdir) if keep else Path(tempfile.mkdtemp(prefix="voronav-bench-runtime-"))
    root.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    t_bench = time.perf_counter()
    from voronav.tools.orchestrator import uses_host

    plan = [(n, dv, h, z) for n in counts for dv in deliveries for h in hosts for z in zenoh_threads]
    for k, (n, delivery, host, zt) in enumerate(plan):
        sc = runtime_scenario(n, time_limit=time_limit)
        forked = uses_host(host, n)
        say(f"[{k + 1}/{len(plan)}] {n} agents on {sc.name} ({mode}, {delivery} delivery, "
            f"{'forked' if forked else 'spawned'}, Zenoh threads {zt}, time limit {sc.time_limit:g} s): "
            f"starting {n + 2} processes")
        mcap = root / f"runtime-{k + 1:02d}-{sc.name}-{n}-{delivery}-{'fork' if forked else 'spawn'}-{zt}.mcap"
        last = [time.perf_counter(), False]

        def on_progress(p, n=n, last=last) -> None:
            if time.perf_counter() - last[0] >= 30.0 or (p.done and not last[1]):
                last[0], last[1] = time.perf_counter(), bool(p.done)
                say(f"    {n} agents: sim {p.t:6.1f} s, arrived {p.arrived}/{p.agents}, collided {p.collided}")

        opts = FleetOptions(mode=mode, mcap=mcap, start_timeout=max(300.0, 3.0 * n), delivery=delivery,
                            agent_host=host, zenoh_threads=zt)
        t0 = time.perf_counter()
        cpu0 = _cpu_s()
        guard = _MemoryGuard(memory_floor_mb)
        try:
            fr = run_fleet(sc, opts, on_progress=on_progress, log=say)
        finally:
            guard.close()
        row = _runtime_row(n, sc, fr, time.perf_counter() - t0)
        cpu = [b - a for a, b in zip(cpu0, _cpu_s())]
        robot_ticks = fr.summary.get("robot_ticks")
        row.update(delivery=delivery, host="fork" if forked else "spawn", zenoh_threads=zt,
                   cpu_router_s=cpu[0], cpu_children_s=cpu[1],
                   cpu_ms_per_robot_tick=(1e3 * sum(cpu) / robot_ticks) if robot_ticks else None,
                   world_puts_per_robot_tick=(fr.summary.get("world_puts") / robot_ticks) if robot_ticks else None,
                   world_bytes_per_robot_tick=(fr.summary.get("world_put_bytes") / robot_ticks)
                   if robot_ticks else None)
        row["logs"] = str(mcap.with_suffix(".logs"))
        row.update(agent_cpu(mcap.with_suffix(".logs")))
        world_cpu = fr.summary.get("world_cpu_s")
        row["world_cpu_ms"] = (1e3 * world_cpu / robot_ticks) if robot_ticks and world_cpu is not None else None
        row["min_mem_available_mb"] = None if guard.lowest is None else round(guard.lowest)
        if guard.tripped is not None:
            row.update(ok=False, error=f"aborted: available memory fell to {guard.tripped:.0f} MB "
                                       f"(floor {memory_floor_mb:g} MB)")
            say(f"    {n} agents: {row['error']}")
        rows.append(row)
        keep |= not row["ok"]
        say(f"    {n} agents: {'done' if row['ok'] else 'FAILED'} in {row['bench_wall_s']:.0f} s "
            f"({row['end_reason'] or row['error']})")
        if fr.interrupted and guard.tripped is None:
            break
    out = {"mode": mode, "counts": list(counts), "rows": rows, "targets": dict(RUNTIME_TARGETS),
           "bench_wall_s": time.perf_counter() - t_bench, "cpus": os.cpu_count(),
           "workdir": str(root) if keep else None}
    if not keep:
        shutil.rmtree(root, ignore_errors=True)
    return out


def runtime_verdicts(result: dict) -> list[tuple[str, bool | None, str]]:
    """(target, met or None when not measured, detail) for the runtime benchmark's three targets."""
    t = result.get("targets", RUNTIME_TARGETS)
    by_n = {r["agents"]: r for r in result["rows"]}
    out: list[tuple[str, bool | None, str]] = []
    rt = by_n.get(t["realtime_agents"])
    label = f"{t['realtime_agents']} agents {result.get('mode', 'lockstep')} at least as fast as real time"
    if rt is None or rt.get("steady_wall_per_sim") is None:
        out.append((label, None, "not measured"))
    else:
        out.append((label, rt["steady_wall_per_sim"] <= 1.0,
                    f"steady wall/sim {rt['steady_wall_per_sim']:.2f} (total {rt['wall_per_sim']:.2f})"))
    fast = by_n.get(t["speed_agents"])
    label = (f"{t['speed_agents']} agents: <= {t['speed_wall_per_sim']:g} wall s per sim s steady, all live "
             f"<= {t['live_s']:g} s")
    if fast is None or fast.get("steady_wall_per_sim") is None:
        out.append((label, None, "not measured"))
    else:
        live = fast.get("live_after_s")
        met = fast["steady_wall_per_sim"] <= t["speed_wall_per_sim"] and live is not None and live <= t["live_s"]
        out.append((label, met, f"steady wall/sim {fast['steady_wall_per_sim']:.2f}, live after "
                                f"{'-' if live is None else format(live, '.1f')} s"))
    big = by_n.get(t["complete_agents"])
    label = f"{t['complete_agents']} agents complete a run"
    if big is None:
        out.append((label, None, "not measured"))
    else:
        detail = big.get("end_reason") if big["ok"] else (big.get("error") or big.get("end_reason"))
        out.append((label, bool(big["ok"]), str(detail)))
    meds = [(r["pss_mb_median"], r["agents"]) for r in result["rows"] if r.get("pss_mb_median") is not None]
    label = f"median agent PSS <= {t['pss_mb']:g} MB"
    if not meds:
        out.append((label, None, "not measured"))
    else:
        worst, n = max(meds)
        out.append((label, worst <= t["pss_mb"], f"largest median PSS {worst:.1f} MB (at {n} agents)"))
    return out


def _f(v, spec: str = ".1f") -> str:
    """A figure of a benchmark table, or "-" when it was not measured."""
    return "-" if v is None else format(v, spec)


def _target_lines(verdicts: list[tuple[str, bool | None, str]]) -> list[str]:
    """The "targets:" block of a benchmark table: ok, MISS or -- (not measured) for each."""
    return ["targets:"] + [f"{'  -- ' if met is None else ('  ok ' if met else '  MISS')} {label}: {detail}"
                           for label, met, detail in verdicts]


def format_runtime(result: dict) -> str:
    """Human-readable table of a runtime benchmark, with the targets."""
    f = _f
    head = (f"{'agents':>6} {'env':<12} {'deliv':<5} {'host':<5} {'zt':<5} {'sim s':>6} {'wall s':>7} {'w/sim':>6} "
            f"{'steady':>6} {'tick p50':>8} {'p99 ms':>7} {'live s':>6} {'RSS med/max':>12} {'PSS med/max':>12} "
            f"{'CPU ms':>6} {'msg':>4} {'success':>7} {'coll':>4} {'dead':>4}  end")
    lines = [f"runtime benchmark: one process per robot, {result.get('mode', 'lockstep')}, "
             f"{result.get('cpus') or '?'} CPUs, bench wall {f(result.get('bench_wall_s'), '.0f')} s", head]
    for r in result["rows"]:
        end = r.get("end_reason") if r.get("ok") else f"FAILED: {r.get('error') or r.get('end_reason')}"
        lines.append(
            f"{r['agents']:>6} {r['env']:<12} {r.get('delivery', 'cells'):<5} {r.get('host', 'spawn'):<5} "
            f"{r.get('zenoh_threads', 'zenoh'):<5} {f(r.get('sim_s')):>6} "
            f"{f(r.get('wall_s')):>7} "
            f"{f(r.get('wall_per_sim'), '.2f'):>6} {f(r.get('steady_wall_per_sim'), '.2f'):>6} "
            f"{f(r.get('tick_p50_ms'), '.2f'):>8} {f(r.get('tick_p99_ms'), '.2f'):>7} "
            f"{f(r.get('live_after_s')):>6} {f(r.get('rss_mb_median')) + '/' + f(r.get('rss_mb_max')):>12} "
            f"{f(r.get('pss_mb_median')) + '/' + f(r.get('pss_mb_max')):>12} "
            f"{f(r.get('cpu_ms_per_robot_tick'), '.2f'):>6} {f(r.get('world_puts_per_robot_tick'), '.2f'):>4} "
            f"{f(r.get('success_rate'), '.2f'):>7} "
            f"{f(r.get('collided'), 'd'):>4} {f(r.get('deadlocked'), 'd'):>4}  {end}")
    lines.append("  w/sim: wall s per sim s with start-up; steady: without the wait until all were live;")
    lines.append("  zt: Zenoh's threads per child (zenoh: its defaults; one: a single worker); live s: first spawn "
                 "to every agent live; memory: peak sampled MB per agent process")
    lines.append("  CPU ms: every process's CPU (router, world, service, robots, set-up included) per robot-tick; "
                 "msg: messages the world publishes per robot-tick")
    lines.append(f"  {'agents':>6}  CPU per robot-tick, ms: median robot's core, its rest (decode, encode, Zenoh), "
                 f"the world's share; median robot set-up CPU s")
    for r in result["rows"]:
        lines.append(f"  {r['agents']:>6}  core {f(r.get('agent_core_cpu_ms'), '.3f')}  rest "
                     f"{f(r.get('agent_rest_cpu_ms'), '.3f')}  world {f(r.get('world_cpu_ms'), '.3f')}  set-up "
                     f"{f(r.get('agent_setup_cpu_s'), '.2f')} s  ({r.get('agent_cpu_reports', 0)} robots reported)")
    lines += _target_lines(runtime_verdicts(result))
    if result.get("workdir"):
        lines.append(f"recordings and logs kept in {result['workdir']}")
    return "\n".join(lines)


# ============================================================================================ in-process
def _inprocess_row(count: int, time_limit: float | None) -> dict:
    """One in-process run of ``count`` agents (in a process of its own: its peak RSS is this run's)."""
    from voronav.tools.inprocess import Timing, run_inprocess

    sc = runtime_scenario(count, time_limit=time_limit)
    timing = Timing()
    w0 = time.perf_counter()

    def progress(t: float, arrived: int, collided: int) -> None:  # every 10 sim s, to the bench's stderr
        if round(t, 6) % 10.0 < 1e-6:
            print(f"    {count} agents: sim {t:5.1f} s, arrived {arrived}, {time.perf_counter() - w0:.0f} s wall",
                  file=sys.stderr, flush=True)

    res = run_inprocess(sc, timing=timing, progress=progress)
    wall = time.perf_counter() - w0
    m = res.metrics
    sim = float(res.times[-1]) if len(res.times) else 0.0
    per = (lambda s: 1e3 * s / timing.robot_ticks) if timing.robot_ticks else (lambda s: None)  # noqa: E731
    return {"agents": count, "env": sc.name, "sim_s": sim, "wall_s": wall, "setup_s": timing.setup_s,
            "wall_per_sim": (wall / sim) if sim else None,
            "steady_wall_per_sim": ((wall - timing.setup_s) / sim) if sim else None,
            "robot_cpu_ms": per(timing.robots_s), "world_cpu_ms": per(timing.world_s),
            "cpu_ms": per(timing.robots_s + timing.world_s), "robot_ticks": timing.robot_ticks,
            "peak_rss_mb": _peak_rss_mb(), "success_rate": m.success_rate, "arrived": m.arrived,
            "collided": m.collided, "end_reason": str(res.end_reason) if res.end_reason is not None else None,
            "time_limit": sc.time_limit}


def bench_inprocess(counts: list[int] | tuple[int, ...] = (200, 1000), *, time_limit: float | None = 60.0,
                    progress=None) -> dict:
    """Every robot's core, the world and the reservation table stepped in one process, once per agent count
    (the runtime benchmark's scenarios: env1 up to 60 agents, else the warehouse), each count in a fresh process
    one after the other. CPU per robot-tick is process CPU over the run's ticks (set-up apart): the robots'
    own, and the rest (channels, table, world)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    say = progress or (lambda msg: None)
    rows = []
    t0 = time.perf_counter()
    for k, n in enumerate(counts):
        limit = "the scenario's" if time_limit is None else f"{time_limit:g} s"
        say(f"[{k + 1}/{len(counts)}] {n} agents in-process, time limit {limit}")
        w0 = time.perf_counter()
        try:
            with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn")) as pool:
                row = pool.submit(_inprocess_row, n, time_limit).result()
        except (MemoryError, OSError, RuntimeError) as exc:  # the run's process ran out of memory or died
            row = {"agents": n, "env": runtime_env(n), "error": f"{type(exc).__name__}: {exc}",
                   "wall_s": time.perf_counter() - w0}
            say(f"    {n} agents: FAILED after {row['wall_s']:.0f} s ({row['error']})")
        else:
            say(f"    {n} agents: {row['sim_s']:.1f} sim s in {row['wall_s']:.0f} s wall "
                f"({row['cpu_ms']:.2f} ms CPU per robot-tick), SR {row['success_rate']:.2f}")
        rows.append(row)
    return {"counts": list(counts), "rows": rows, "targets": dict(INPROCESS_TARGETS),
            "bench_wall_s": time.perf_counter() - t0, "cpus": os.cpu_count()}


def inprocess_verdicts(result: dict) -> list[tuple[str, bool | None, str]]:
    """(target, met or None when not measured, detail) for the in-process targets; a count that failed misses."""
    t = result.get("targets", INPROCESS_TARGETS)
    by_n = {r["agents"]: r for r in result["rows"]}

    def verdict(n: int, label: str, judge) -> tuple[str, bool | None, str]:
        r = by_n.get(n)
        if r is None:
            return label, None, "not measured"
        return (label, False, r["error"]) if r.get("error") else (label, *judge(r))

    return [
        verdict(t["cpu_agents"], f"{t['cpu_agents']} agents: <= {t['cpu_ms']:g} ms CPU per robot-tick",
                lambda r: (r["cpu_ms"] <= t["cpu_ms"], f"{r['cpu_ms']:.3f} ms (robots {r['robot_cpu_ms']:.3f}, "
                                                        f"the rest {r['world_cpu_ms']:.3f})")),
        verdict(t["complete_agents"], f"{t['complete_agents']} agents complete {t['complete_sim_s']:g} sim s",
                lambda r: (r["sim_s"] >= t["complete_sim_s"] - 1e-6 or r.get("end_reason") == "all arrived",
                           f"{r['sim_s']:.1f} sim s ({r.get('end_reason')}), {r['wall_s']:.0f} s wall, "
                           f"peak RSS {r['peak_rss_mb']:.0f} MB")),
    ]


def format_inprocess(result: dict) -> str:
    """Human-readable table of the in-process benchmark, with the targets."""
    f = _f

    lines = [f"in-process benchmark: every core in one process, {result.get('cpus') or '?'} CPUs, bench wall "
             f"{f(result.get('bench_wall_s'), '.0f')} s",
             f"{'agents':>6} {'env':<10} {'sim s':>6} {'wall s':>7} {'setup s':>7} {'w/sim':>6} {'steady':>6} "
             f"{'CPU ms':>6} {'robots':>6} {'rest':>6} {'RSS MB':>7} {'success':>7} {'coll':>4}  end"]
    for r in result["rows"]:
        if r.get("error"):
            lines.append(f"{r['agents']:>6} {r['env']:<10} FAILED after {f(r['wall_s'], '.0f')} s: {r['error']}")
            continue
        lines.append(f"{r['agents']:>6} {r['env']:<10} {f(r['sim_s']):>6} {f(r['wall_s']):>7} {f(r['setup_s']):>7} "
                     f"{f(r['wall_per_sim'], '.2f'):>6} {f(r['steady_wall_per_sim'], '.2f'):>6} "
                     f"{f(r['cpu_ms'], '.3f'):>6} {f(r['robot_cpu_ms'], '.3f'):>6} {f(r['world_cpu_ms'], '.3f'):>6} "
                     f"{f(r['peak_rss_mb'], '.0f'):>7} {f(r['success_rate'], '.2f'):>7} {r['collided']:>4}  "
                     f"{r['end_reason']}")
    lines.append("  CPU ms: process CPU per robot-tick over the run's ticks (robots: their cores; rest: channels, "
                 "reservation table, world); setup s: CPU before the first tick (lattice, corridors, goal fields);")
    lines.append("  steady: wall s per sim s without the set-up; RSS: the run's process, peak")
    lines += _target_lines(inprocess_verdicts(result))
    return "\n".join(lines)
