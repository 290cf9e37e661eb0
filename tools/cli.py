"""The ``voronav`` command line. argparse lives here only; every command is a function tests can call."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from world.errors import VoronavError


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return v


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a built-in name (env1, env2) or a path to a scenario .toml")
    p.add_argument("--agents", type=_positive_int, help="agent count (generator-based agents only)")
    p.add_argument("--spacing", type=_positive_float, help="vertical spacing of the rows, m (generator only)")


def cmd_scenario_show(args: argparse.Namespace) -> int:
    from tools.plots import scenario_figure
    from world.corridors import detect_corridors
    from world.scenario import load_scenario

    sc = load_scenario(args.scenario, agents=args.agents, spacing=args.spacing)
    corridors = detect_corridors(sc.world, sc.robot.radius, margin=sc.planner.margin)
    title = f"{sc.name}: {len(sc.agents)} agents, {len(corridors)} corridors"
    out = scenario_figure(sc.world, corridors, [a.start for a in sc.agents], [a.goal for a in sc.agents],
                          sc.robot.radius, title, Path(args.output))
    print(f"{title}\nwrote {out}")
    return 0


def cmd_scenario_corridors(args: argparse.Namespace) -> int:
    from world.corridors import detect_corridors
    from world.scenario import load_scenario

    sc = load_scenario(args.scenario, agents=args.agents, spacing=args.spacing)
    corridors = detect_corridors(sc.world, sc.robot.radius, margin=sc.planner.margin)
    if args.json:
        print(json.dumps({"scenario": sc.name, "corridors": [c.to_dict() for c in corridors]}))
    else:
        print(f"{sc.name}: {len(corridors)} corridors")
        for c in corridors:
            (x0, y0), (x1, y1) = c.ends
            print(f"  C{c.id}: ({x0:.2f}, {y0:.2f}) -> ({x1:.2f}, {y1:.2f})  length {c.length:.2f} m  "
                  f"width {c.width:.2f} m")
    return 0


def cmd_scenario_check(args: argparse.Namespace) -> int:
    from agent.navigation import check_reachable, scenario_lattice
    from world.scenario import load_scenario

    sc = load_scenario(args.scenario, agents=args.agents, spacing=args.spacing)
    lattice = scenario_lattice(sc)
    check_reachable(sc, lattice)
    print(f"{sc.name}: {len(sc.agents)} agents, every goal reachable on the lattice "
          f"({lattice.n_states} states, {lattice.n_edges} edges)")
    return 0


def cmd_bench_planner(args: argparse.Namespace) -> int:
    from tools.bench import bench_planner, format_planner

    progress = None if args.json else (lambda msg: print(f"  .. {msg}", file=sys.stderr, flush=True))
    result = bench_planner(args.scenario, resolution=args.resolution, runs=args.runs, ara_queries=args.ara_queries,
                           progress=progress)
    print(format_planner(result))
    if args.json:
        print(json.dumps(result))
    return 0


def _print_metrics(m: dict, title: str) -> None:
    rows = [("agents", m["agents"]), ("arrived", m["arrived"]), ("collided", m["collided"]),
            ("deadlocked", m["deadlocked"]), ("success rate", m["success_rate"]),
            ("path length (m)", m["path_length"]), ("makespan (s)", m["makespan"]),
            ("mean time to goal (s)", m["mean_time_to_goal"]), ("min separation (m)", m["min_separation"]),
            ("replans", m["replans"]), ("bookings granted/denied", f"{m['bookings_granted']}/{m['bookings_denied']}"),
            ("agent tick p50/p99 (ms)", f"{m['tick_p50_ms']:.2f}/{m['tick_p99_ms']:.2f}"),
            ("sim / wall time (s)", f"{m['sim_time']:.1f} / {m['wall_time']:.1f}")]
    print(title)
    for k, v in rows:
        if isinstance(v, float):
            v = f"{v:.3f}"
        print(f"  {k:<26}{'-' if v is None else v}")


def cmd_run(args: argparse.Namespace) -> int:
    from tools.inprocess import run_inprocess
    from tools.plots import trajectory_figure
    from tools.progress import RunProgress
    from world.corridors import detect_corridors
    from world.scenario import load_scenario

    if not args.inprocess:
        raise VoronavError("the fleet runtime (one process per robot over Zenoh) is not built yet: "
                           "run with --inprocess")
    sc = load_scenario(args.scenario, agents=args.agents, spacing=args.spacing, variant=args.variant,
                       seed=args.seed)
    with RunProgress(sc.time_limit, len(sc.agents), disable=args.quiet) as bar:
        result = run_inprocess(sc, variant=args.variant, progress=bar.update)
    m = result.metrics.to_dict()
    m["variant"] = result.variant
    if args.output:
        corridors = detect_corridors(sc.world, sc.robot.radius, margin=sc.planner.margin)
        png = trajectory_figure(sc.world, corridors, result.poses, sc.robot.radius,
                                f"{sc.name} · {result.variant} · {len(sc.agents)} agents · SR "
                                f"{result.metrics.success_rate:.2f}", Path(args.output),
                                collided=result.final_collided, arrived=result.final_arrived)
        m["png"] = str(png)
    _print_metrics(m, f"{sc.name}: {len(sc.agents)} agents, variant {result.variant} (in-process)")
    if args.output:
        print(f"wrote {m['png']}")
    if args.json:
        print(json.dumps(m))
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    from tools.table import format_table, run_table

    if not args.inprocess:
        raise VoronavError("the fleet runtime is not built yet: run the table with --inprocess")
    rows = run_table(jobs=args.jobs, only=args.rows, variants=args.variants, progress=not args.quiet)
    print(format_table(rows))
    if args.json:
        print(json.dumps({"rows": rows}))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="voronav", description="Dense multi-robot navigation: lattice planning, "
                                     "Buffered Voronoi Cells, congestion replanning, corridor reservation.")
    sub = parser.add_subparsers(dest="command", required=True)

    scen = sub.add_parser("scenario", help="inspect a scenario").add_subparsers(dest="action", required=True)
    p = scen.add_parser("show", help="draw the map, corridors, starts and goals to a PNG")
    _scenario_args(p)
    p.add_argument("-o", "--output", default="scenario.png", help="PNG file to write (default scenario.png)")
    p.set_defaults(func=cmd_scenario_show)
    p = scen.add_parser("corridors", help="list the detected corridors")
    _scenario_args(p)
    p.add_argument("--json", action="store_true", help="print the corridor list as JSON")
    p.set_defaults(func=cmd_scenario_corridors)
    p = scen.add_parser("check", help="validate a scenario, including that every goal is reachable")
    _scenario_args(p)
    p.set_defaults(func=cmd_scenario_check)

    p = sub.add_parser("run", help="run a scenario and print the paper-style metrics")
    p.add_argument("scenario", nargs="?", default="env1", help="built-in name or TOML path (default env1)")
    p.add_argument("--agents", type=_positive_int, help="agent count (generator-based agents only)")
    p.add_argument("--spacing", type=_positive_float, help="vertical spacing of the rows, m (generator only)")
    p.add_argument("--variant", choices=("independent", "bvc", "congestion", "full"),
                   help="method or ablation (default: the scenario's, normally full)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--inprocess", action="store_true", help="step every core in this process (lockstep)")
    p.add_argument("-o", "--output", help="write a PNG of the robots' paths")
    p.add_argument("--json", action="store_true", help="also print the metrics as one JSON object on the last line")
    p.add_argument("--quiet", action="store_true", help="no progress bar (it goes to stderr)")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("table", help="the paper's Table I: every row for independent and full")
    p.add_argument("--inprocess", action="store_true", help="run every row in-process")
    p.add_argument("--jobs", type=_positive_int, default=2, help="runs in parallel (default 2)")
    p.add_argument("--rows", help="only these rows, e.g. env1:4:20,env2:2:40")
    p.add_argument("--variants", default="independent,full", help="comma-separated (default independent,full)")
    p.add_argument("--json", action="store_true", help="also print {\"rows\": [...]} as JSON on the last line")
    p.add_argument("--quiet", action="store_true", help="no progress bar (it goes to stderr)")
    p.set_defaults(func=cmd_table)

    bench = sub.add_parser("bench", help="benchmarks that print figures").add_subparsers(dest="what", required=True)
    p = bench.add_parser("planner", help="lattice build, cost-to-go, path extraction, successor lookup, ARA*")
    p.add_argument("--scenario", default="env1")
    p.add_argument("--resolution", type=_positive_float, help="lattice resolution, m (default: the scenario's)")
    p.add_argument("--runs", type=_positive_int, default=5, help="runs per figure (medians are reported)")
    p.add_argument("--ara-queries", type=_positive_int, default=3, help="ARA* queries to time")
    p.add_argument("--json", action="store_true", help="also print one JSON object on the last line")
    p.set_defaults(func=cmd_bench_planner)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``voronav`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except VoronavError as exc:
        print(f"voronav: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("voronav: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
