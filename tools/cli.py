"""The ``voronav`` command line. argparse lives here only; every command is a function tests can call."""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

from voronav.tools.argtypes import csv_list
from voronav.tools.mapbench import add_maps_parser
from voronav.world.defaults import AGENT_TIMEOUT, START_TIMEOUT, WORLD_WAIT
from voronav.world.errors import RunNotMadeError, VoronavError
from voronav.world.messages import EndReason, RunMode, Variant

EXIT_MADE, EXIT_BAD_INPUT, EXIT_NOT_MADE, EXIT_DEGRADED, EXIT_INTERRUPTED = 0, 2, 3, 4, 130
EXIT_CODES = f"""exit codes (every command):
  {EXIT_MADE:<4} made (a run's success rate is in its summary, not in the code)
  {EXIT_BAD_INPUT:<4} bad input: a file, option or value; the message names it
  {EXIT_NOT_MADE:<4} could not be made: a router unreachable, a process that never came up; the message names the logs
  {EXIT_DEGRADED:<4} made but degraded: robots or the service lost, forgeries rejected, the world died
  {EXIT_INTERRUPTED:<4} interrupted (Ctrl-C or SIGTERM); a run's partial summary and recording are kept"""

VARIANT_CHOICES = tuple(Variant)
MODE_CHOICES = tuple(RunMode)


def _int_at_least(minimum: int):
    """An argparse type: a whole number >= ``minimum``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"must be at least {minimum}, got {v}")
        return v
    return parse


_positive_int = _int_at_least(1)
_nonneg_int = _int_at_least(0)


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return v


def _bus_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", required=True, help="the run id (voronav run prints it; all processes share it)")
    p.add_argument("--connect", required=True, metavar="ENDPOINT", help="the Zenoh router, e.g. tcp/10.0.0.5:7447")
    p.add_argument("--auth", metavar="FLEET.json", help="log in with this process's credentials from the fleet "
                   "auth file (`voronav auth new`) the router serves")


def _login(args: argparse.Namespace, role: str) -> None:
    """With ``--auth``: this process logs in as ``role`` (its credentials go into its environment, where
    ``open_session`` finds them); the file must be for this run."""
    auth = _fleet_auth(args)
    if auth is not None:
        os.environ.update(auth.env(role))


def _fleet_auth(args: argparse.Namespace):
    """The ``--auth`` fleet file (None without one); it must be for this run."""
    if not getattr(args, "auth", None):
        return None
    from voronav.world.auth import FleetAuth

    auth = FleetAuth.from_file(args.auth)
    if auth.run != args.run:
        raise VoronavError(f"--auth {args.auth}: the file is for run {auth.run!r}, not {args.run!r}")
    return auth


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="a built-in name (env1, env2, warehouse), a scenario .toml or a MovingAI .map")
    p.add_argument("--agents", type=_positive_int, help="agent count (the row generator's, or the first N pairs "
                   "of a MovingAI .scen)")
    p.add_argument("--spacing", type=_positive_float, help="vertical spacing of the rows, m (generator only)")
    p.add_argument("--scen", metavar="FILE.scen", help="with a .map: its MovingAI scenario file (default "
                   "<map>-random-1.scen beside it)")
    p.add_argument("--cell-size", type=_positive_float, metavar="M", help="with a .map: metres per cell "
                   "(default 1)")


def cmd_scenario_show(args: argparse.Namespace) -> int:
    from voronav.tools.plots import scenario_figure
    from voronav.world.corridors import scenario_corridors

    sc = _resolve_scenario(args)
    corridors = scenario_corridors(sc)
    title = f"{sc.name}: {len(sc.agents)} agents, {len(corridors)} corridors"
    out = scenario_figure(sc.world, corridors, [a.start for a in sc.agents], [a.goal for a in sc.agents],
                          sc.robot.radius, title, Path(args.output))
    print(f"{title}\nwrote {out}")
    return 0


def cmd_scenario_corridors(args: argparse.Namespace) -> int:
    from voronav.world.corridors import scenario_corridors

    sc = _resolve_scenario(args)
    corridors = scenario_corridors(sc)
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
    from voronav.agent.navigation import check_reachable, scenario_lattice

    sc = _resolve_scenario(args)
    lattice = scenario_lattice(sc)
    check_reachable(sc, lattice)
    print(f"{sc.name}: {len(sc.agents)} agents, every goal reachable on the lattice "
          f"({lattice.n_states} states, {lattice.n_edges} edges)")
    return 0


def cmd_bench_planner(args: argparse.Namespace) -> int:
    from voronav.tools.bench import bench_planner, format_planner

    progress = None if args.json else (lambda msg: print(f"  .. {msg}", file=sys.stderr, flush=True))
    result = bench_planner(args.scenario, resolution=args.resolution, runs=args.runs, ara_queries=args.ara_queries,
                           progress=progress)
    print(format_planner(result))
    if args.json:
        print(json.dumps(result))
    return 0


def _agent_counts(text: str) -> list[int]:
    try:
        counts = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated whole numbers, got {text!r}") from None
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"expected agent counts of at least 1, got {text!r}")
    return counts


def _all_of(values, allowed: tuple[str, ...], flag: str) -> None:
    """VoronavError naming the first of ``values`` that is not one of ``allowed``."""
    bad = [v for v in values if v not in allowed]
    if bad:
        raise VoronavError(f"{flag}: {bad[0]!r} is not one of {', '.join(allowed)}")


def cmd_bench_runtime(args: argparse.Namespace) -> int:
    """``voronav bench runtime``: one fleet run per agent count; the table, JSON on the last line."""
    from voronav.tools.bench import bench_runtime, format_runtime

    def progress(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    from voronav.tools.orchestrator import ZENOH_THREADS

    _all_of(args.delivery, ("tick", "cells"), "--delivery")
    _all_of(args.agent_host, ("auto", "fork", "spawn"), "--agent-host")
    _all_of(args.zenoh_threads, tuple(ZENOH_THREADS), "--zenoh-threads")
    result = bench_runtime(args.agents, mode=args.mode, time_limit=args.time_limit,
                           workdir=Path(args.keep) if args.keep else None, memory_floor_mb=args.memory_floor,
                           progress=progress, deliveries=args.delivery, hosts=args.agent_host,
                           zenoh_threads=args.zenoh_threads)
    print(format_runtime(result))
    if args.json:
        print(json.dumps(result))
    return EXIT_MADE if all(r["ok"] for r in result["rows"]) else EXIT_NOT_MADE


def cmd_bench_inprocess(args: argparse.Namespace) -> int:
    """``voronav bench inprocess``: one in-process run per agent count; the table, JSON on the last line."""
    from voronav.tools.bench import bench_inprocess, format_inprocess

    result = bench_inprocess(args.agents, time_limit=args.time_limit,
                             progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    print(format_inprocess(result))
    if args.json:
        print(json.dumps(result))
    return EXIT_NOT_MADE if any(r.get("error") for r in result["rows"]) else EXIT_MADE


def _num(v, fmt: str) -> str:
    """A number for the summary, or "-" when the run has none (e.g. no robot ever answered a tick)."""
    return "-" if v is None else format(v, fmt)


def _print_metrics(m: dict, title: str) -> None:
    partial = bool(m.get("interrupted"))
    if partial:
        title += f"\n  INTERRUPTED at {m.get('sim_time') or 0.0:.1f} sim s: partial results (robots still on " \
                 "their way count as not arrived)"
    rows = [("agents", m["agents"]), ("arrived", m["arrived"]), ("collided", m["collided"]),
            ("not arrived yet" if partial else "deadlocked", m["deadlocked"]),
            ("success rate (partial)" if partial else "success rate", m["success_rate"]),
            ("path length (m)", m["path_length"]), ("makespan (s)", m["makespan"]),
            ("mean time to goal (s)", m["mean_time_to_goal"]), ("min separation (m)", m["min_separation"]),
            ("replans", m["replans"]), ("bookings granted/denied", f"{m['bookings_granted']}/{m['bookings_denied']}"),
            ("agent tick p50/p99 (ms)", f"{_num(m.get('tick_p50_ms'), '.2f')}/{_num(m.get('tick_p99_ms'), '.2f')}"),
            ("sim / wall time (s)", f"{_num(m.get('sim_time'), '.1f')} / {_num(m.get('wall_time'), '.1f')}")]
    print(title)
    for k, v in rows:
        if isinstance(v, float):
            v = f"{v:.3f}"
        print(f"  {k:<26}{'-' if v is None else v}")


def _channel_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("communication lag (override the scenario's channel model)")
    for chan, what in (("beacon", "robot-to-robot state beacons"), ("resv", "reservation traffic")):
        g.add_argument(f"--{chan}-delay", type=_nonneg_float, metavar="MS", help=f"delay of {what}, ms")
        g.add_argument(f"--{chan}-jitter", type=_nonneg_float, metavar="MS", help=f"jitter of {what}, ms (uniform)")
        g.add_argument(f"--{chan}-loss", type=_probability, metavar="P", help=f"loss probability of {what}")


def _nonneg_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v >= 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return v


def _probability(text: str) -> float:
    v = _nonneg_float(text)
    if v > 1:
        raise argparse.ArgumentTypeError(f"must be a probability in [0, 1], got {text}")
    return v


def _resolve_scenario(args: argparse.Namespace):
    """The scenario named on the command line, with every override applied."""
    from dataclasses import replace

    from voronav.world.scenario import load_scenario, movingai_scenario

    if str(args.scenario).endswith(".map"):  # a MovingAI case straight from its files
        if args.spacing is not None:
            raise VoronavError("--spacing is for the row generator; a MovingAI case takes --agents and --scen")
        sc = movingai_scenario(args.scenario, getattr(args, "scen", None), agents=args.agents,
                               cell_size=getattr(args, "cell_size", None) or 1.0,
                               variant=getattr(args, "variant", None), seed=getattr(args, "seed", None))
    elif getattr(args, "scen", None):
        raise VoronavError("--scen goes with a MovingAI .map as the scenario")
    else:
        sc = load_scenario(args.scenario, agents=args.agents, spacing=args.spacing,
                           variant=getattr(args, "variant", None), seed=getattr(args, "seed", None))
    chan = sc.channel
    for name, field_name in (("beacon", "beacons"), ("resv", "reservation")):
        spec = getattr(chan, field_name)
        changes = {}
        for arg, key in (("delay", "delay_ms"), ("jitter", "jitter_ms"), ("loss", "loss")):
            val = getattr(args, f"{name}_{arg}", None)
            if val is not None:
                changes[key] = val
        if changes:
            chan = replace(chan, **{field_name: replace(spec, **changes)})
    if chan is not sc.channel:
        sc = replace(sc, channel=chan)
    if getattr(args, "time_limit", None) is not None:
        sc = replace(sc, time_limit=args.time_limit)
    return sc


def _install_stop() -> threading.Event:
    """An event set soon after SIGINT or SIGTERM, or once the orchestrator that spawned this process is gone (the
    process then ends its loop cleanly; see ``tools/signals.py``: the handler never blocks)."""
    from voronav.tools.signals import StopSignal

    return StopSignal().install().event


def _output_paths(args: argparse.Namespace, default_mcap: Path) -> tuple[Path, Path]:
    """The recording (``-o``) and the paths picture (``--png``, default next to the recording): never the same
    file, and ``-o`` is not a picture."""
    mcap = Path(args.output) if args.output else default_mcap
    if mcap.suffix.lower() in (".png", ".gif", ".jpg", ".jpeg", ".svg", ".pdf"):
        raise VoronavError(f"-o {args.output}: -o names the recording (RUN.mcap); for the picture of the paths "
                           f"use --png {args.output}")
    if mcap.suffix.lower() != ".mcap":
        raise VoronavError(f"-o {args.output}: the recording's name must end in .mcap")
    png = Path(args.png) if args.png else mcap.with_suffix(".png")
    if png.suffix.lower() != ".png":
        raise VoronavError(f"--png {args.png}: the picture's name must end in .png")
    if png.absolute() == mcap.absolute():
        raise VoronavError(f"--png {args.png}: the picture and the recording would be the same file")
    return mcap, png


def _finish_run(sc, m: dict, mcap: Path | None, png: Path, args: argparse.Namespace, how: str) -> int:
    """Print the summary, write the trajectories PNG, JSON on the last line; 130 for an interrupted run (whose
    partial summary, recording and picture are still written)."""
    if mcap is not None and mcap.exists():
        from voronav.tools.plots import run_figure

        m["png"] = str(run_figure(mcap, png))
    _print_metrics(m, f"{sc.name}: {len(sc.agents)} agents, variant {m.get('variant')} ({how})")
    for key in ("mcap", "png"):
        if m.get(key):
            print(f"wrote {m[key]}")
    if args.json:
        print(json.dumps(m))
    if m.get("degraded") and not m.get("interrupted"):
        print("voronav: the run is degraded, its result not to be trusted as the method's: "
              + "; ".join(m["degraded"]), file=sys.stderr)
        return EXIT_DEGRADED
    return EXIT_INTERRUPTED if m.get("interrupted") else EXIT_MADE


def _check_variant_available(variant: str) -> None:
    """A variant whose optional dependency is missing fails here, before any run or process starts."""
    if variant == "orca":
        from voronav.agent.orca import require_pyrvo

        require_pyrvo()


def _ready(sc, bar=None):
    """The scenario as it will run: its lattice built (or loaded), every goal checked reachable, its time limit
    derived when it sets none (the progress bar says so meanwhile)."""
    from voronav.agent.navigation import check_reachable, scenario_lattice, with_time_limit

    if bar is not None:
        bar.starting("building the lattice (cached after the first run on a map) and checking every goal")
    lattice = scenario_lattice(sc, progress=bar.starting if bar is not None else None)
    if bar is not None:
        bar.starting("checking every goal is reachable")
    check_reachable(sc, lattice)
    sc = with_time_limit(sc, lattice)
    if bar is not None:
        bar.time_limit = sc.time_limit
    return sc


def cmd_run(args: argparse.Namespace) -> int:
    from voronav.tools.progress import RunProgress

    sc = _resolve_scenario(args)
    _check_variant_available(sc.planner.variant)
    if args.inprocess:
        from voronav.tools.inprocess import run_recorded

        mcap, png = _output_paths(args, Path("runs") / f"{sc.name}-{len(sc.agents)}-inprocess.mcap")
        from voronav.tools.signals import StopSignal

        stop = StopSignal().install()
        try:
            with RunProgress(len(sc.agents), time_limit=sc.time_limit, disable=args.quiet) as bar:
                sc = _ready(sc, bar)
                _, summary = run_recorded(sc, mcap, progress=bar.update, should_stop=stop)
        finally:
            stop.restore()
        return _finish_run(sc, summary.to_dict(), mcap, png, args, "in-process")

    from voronav.tools.orchestrator import FleetOptions, run_fleet

    run_id = args.run
    mcap, png = _output_paths(args, Path("runs") / f"{run_id or 'RUN'}.mcap")
    auth = None
    if args.auth:
        from voronav.world.auth import FleetAuth

        if not args.connect:
            raise VoronavError("--auth goes with --connect (the embedded router makes its own credentials)")
        auth = FleetAuth.from_file(args.auth)
        if run_id and run_id != auth.run:
            raise VoronavError(f"--run {run_id}: the --auth file is for run {auth.run!r}")
        run_id = auth.run
    opts = FleetOptions(mode=args.mode, mcap=mcap if args.output else None, connect=args.connect, run=run_id,
                        auth=auth, open_bus=args.open_bus, delivery=args.delivery, agent_host=args.agent_host)
    with RunProgress(len(sc.agents), time_limit=sc.time_limit, disable=args.quiet) as bar:
        sc = _ready(sc, bar)
        bar.starting("starting the processes")
        fr = run_fleet(sc, opts, on_progress=lambda p: bar.update(p.t, p.arrived, p.collided),
                       on_live=lambda live, n: bar.starting(f"{live}/{n} agents live"))
    m = fr.summary.to_dict()
    m["agents_live_after"] = fr.live_after
    if not m.get("ok") and not m.get("interrupted") and not m.get("degraded"):
        raise RunNotMadeError(f"the run could not be made: {m.get('error', m.get('end_reason'))}")
    if not m.get("mcap"):  # interrupted before the world started recording
        print("voronav: interrupted before the run started; nothing was recorded", file=sys.stderr)
        return EXIT_INTERRUPTED
    if not args.output and not args.png:
        png = Path(m["mcap"]).with_suffix(".png")
    return _finish_run(sc, m, Path(m["mcap"]), png, args, f"{len(sc.agents)} agent processes, {args.mode}")


def cmd_world(args: argparse.Namespace) -> int:
    from voronav.world.process import WorldOptions, run_world
    from voronav.world.scenario import scenario_from_dict

    if args.resolved:
        try:
            data = json.loads(Path(args.resolved).read_text())
        except (OSError, ValueError) as exc:
            raise VoronavError(f"{args.resolved}: cannot read the resolved scenario: {exc}") from None
        sc = scenario_from_dict(data, source=data.get("source", args.resolved))
    elif args.scenario:
        sc = _ready(_resolve_scenario(args))
    else:
        raise VoronavError("name a scenario (env1, env2 or a .toml) or pass --resolved FILE")
    _login(args, "world")
    stop = _install_stop()
    opts = WorldOptions(mode=args.mode, mcap=Path(args.mcap) if args.mcap else None,
                        start_timeout=args.start_timeout, agent_timeout=args.agent_timeout, delivery=args.delivery)
    summary = run_world(sc, args.run, args.connect, opts, stop=stop, log=lambda m: print(m, flush=True))
    print(json.dumps(summary.to_dict()), flush=True)
    return EXIT_MADE if summary.ok else EXIT_INTERRUPTED if summary.interrupted else \
        EXIT_DEGRADED if summary.get("degraded") else EXIT_NOT_MADE


def cmd_agent(args: argparse.Namespace) -> int:
    from voronav.agent.process import run_agent

    _login(args, f"agent-{args.id}")
    stop = _install_stop()
    return run_agent(args.id, args.run, args.connect, timeout=args.timeout, stop=stop,
                     log=lambda m: print(m, flush=True))


def cmd_agents(args: argparse.Namespace) -> int:
    from voronav.agent.host import CREDENTIALS_ENV, serve_agents

    auth = _fleet_auth(args)
    if auth is not None:  # every robot's credentials from the fleet file, each robot keeps its own
        from voronav.world.auth import agent_role

        os.environ[CREDENTIALS_ENV] = json.dumps({str(i): list(auth.credentials(agent_role(i))) for i in args.ids})
    agent_args = ["--run", args.run, "--connect", args.connect, "--timeout", str(args.timeout)]
    return serve_agents(args.ids, agent_args, Path(args.logs), log=lambda m: print(m, flush=True))


def _robot_ids(text: str) -> list[int]:
    """``0-9,12`` -> [0, ..., 9, 12]: whole numbers >= 0 and ranges, each id once."""
    out: list[int] = []
    try:
        for part in (p.strip() for p in text.split(",")):
            if not part:
                continue
            lo, _, hi = part.partition("-")
            a, b = int(lo), int(hi) if hi else int(lo)
            if a < 0 or b < a:
                raise ValueError
            out.extend(range(a, b + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected robot ids like 0-9,12, got {text!r}") from None
    if not out or len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"expected each robot id once, got {text!r}")
    return out


def cmd_reservation(args: argparse.Namespace) -> int:
    from voronav.reservation.service import serve

    _login(args, "service")
    stop = _install_stop()
    return serve(args.run, args.connect, stop=stop, timeout=args.timeout, journal=args.journal,
                 log=lambda m: print(m, flush=True))


def _csv_list(conv, name: str):
    return csv_list(conv, f"values for {name}")


def cmd_sweep(args: argparse.Namespace) -> int:
    from voronav.tools.sweep import expand_grid, format_summary, run_sweep, write_summary
    from voronav.world.provenance import describe_versions

    for variant in args.variants:
        _check_variant_available(variant)
    points = expand_grid(envs=args.env, agents=args.agents, spacings=args.spacing, variants=args.variants,
                         delays=args.delay, beacon_delays=args.beacon_delay, resv_delays=args.resv_delay,
                         jitters=args.jitter, losses=args.loss, seeds=args.seeds)
    out = Path(args.output)
    t0 = time.perf_counter()
    rows, made = run_sweep(points, out, jobs=args.jobs, processes=args.processes, record=not args.no_mcap,
                           progress=not args.quiet, allow_mixed=args.allow_mixed)
    wall = time.perf_counter() - t0
    wanted = {p.run_id for p in points}
    rows = [r for r in rows if r["run_id"] in wanted]
    summary = write_summary(rows, out.with_name(out.stem + "-summary.csv"))
    print(format_summary(rows))
    print(f"{len(points)} runs in the grid, {made} made now ({len(points) - made} already in {out}); "
          f"{wall:.0f} s; made by {describe_versions(rows)}\nwrote {out}\nwrote {summary}")
    if args.json:
        print(json.dumps({"csv": str(out), "summary": str(summary), "runs": len(points), "made": made,
                          "wall_s": wall}))
    return 0


def cmd_summary(args: argparse.Namespace) -> int:
    from voronav.tools.sweep import format_summary, markdown_table, read_rows, write_summary
    from voronav.world.provenance import describe_versions

    src = Path(args.source)
    if not src.is_file():
        raise VoronavError(f"{src}: no such sweep CSV")
    rows = read_rows(src)
    if args.markdown:
        print(markdown_table(rows, across=args.across))
    else:
        print(format_summary(rows))
        print(f"{len(rows)} runs in {src}, made by {describe_versions(rows)}")
    if args.output:
        print(f"wrote {write_summary(rows, Path(args.output))}")
    return 0


def cmd_rescore(args: argparse.Namespace) -> int:
    from voronav.tools.sweep import rescore

    filled, unrecorded, differ = rescore(Path(args.source), jobs=args.jobs, progress=not args.quiet)
    print(f"{args.source}: filled the missing metrics of {filled} runs from their recordings"
          + (f"; {unrecorded} runs have no recording" if unrecorded else ""))
    if differ:
        print(f"warning: the recomputed outcome differs from the CSV's for {len(differ)} runs: "
              f"{', '.join(differ[:5])}{' ...' if len(differ) > 5 else ''}", file=sys.stderr)
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    src = Path(args.source)
    if src.suffix == ".csv":
        from voronav.tools.plots import sweep_figures

        prefix = Path(args.output) if args.output else src.with_suffix("")
        for path in sweep_figures(src, prefix):
            print(f"wrote {path}")
        return 0
    if src.suffix == ".mcap":
        from voronav.tools.plots import run_figure

        out = run_figure(src, Path(args.output) if args.output else src.with_suffix(".png"))
        print(f"wrote {out}")
        return 0
    raise VoronavError(f"{src}: expected a sweep .csv or a run .mcap")


def cmd_animate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from voronav.tools.animate import animate_run

    bar = tqdm(unit="frame", disable=args.quiet, file=sys.stderr, desc="animate")

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    out = animate_run(args.mcap, args.output, every=args.every, fps=args.fps, progress=progress)
    bar.close()
    print(f"wrote {out}")
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    import zenoh

    from voronav.world.bus import check_endpoint, zenoh_config, zenoh_reason

    listen = [check_endpoint(e) for e in (args.listen or ["tcp/0.0.0.0:7447"])]
    peers = [check_endpoint(e) for e in args.connect]
    extra, how = {}, "open: any client may join (give --auth FLEET.json to admit one run's processes only)"
    if args.auth:
        import tempfile

        from voronav.world.auth import FleetAuth

        auth = FleetAuth.from_file(args.auth)
        for e in peers:
            if not e.startswith("tls/"):
                raise VoronavError(f"--connect {e}: routers that check logins join each other over tls/ (mutual TLS "
                                   f"with the run's router certificate; a tcp/ link could not tell this router whom "
                                   f"it joined): give --connect tls/HOST:PORT, where the other router has "
                                   f"--listen tls/...")
        if peers or any(e.startswith("tls/") for e in listen):
            auth.require_tls("joining another router (a tls/ endpoint)")
        extra = auth.router_config(Path(tempfile.mkdtemp(prefix="voronav-router-")))
        how = f"authenticated: run {auth.run} only, {len(auth.agents)} robots, each process to its role"
        if auth.tls is not None:
            how += "; other routers of the run by its certificate on tls/ links"
    else:
        for e in [*listen, *peers]:
            if e.startswith("tls/"):
                raise VoronavError(f"{e}: a tls/ endpoint is for routers that check logins (their certificate is in "
                                   f"the fleet file): give --auth FLEET.json")
    extra["listen/endpoints"] = json.dumps(listen)
    if peers:
        extra["connect/endpoints"] = json.dumps(peers)
    stop = _install_stop()
    try:
        session = zenoh.open(zenoh_config(mode="router", extra=extra))
    except zenoh.ZError as exc:  # zenoh says why (port taken, bad address, a certificate it cannot read)
        raise RunNotMadeError(f"cannot listen on {', '.join(listen)}: {zenoh_reason(exc)}") from None
    with session:
        joined = f", joining {', '.join(peers)}" if peers else ""
        print(f"voronav router: listening on {', '.join(listen)}{joined}, {how} (Ctrl-C to stop)", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


def cmd_auth_new(args: argparse.Namespace) -> int:
    from voronav.world.auth import FleetAuth

    path = FleetAuth.new(args.run, range(args.agents)).to_file(args.output)
    print(f"wrote {path} (run {args.run}, robots 0..{args.agents - 1}, a router certificate; readable by you only): "
          f"serve it with `voronav router --auth {path}` (other machines' routers join over tls/) and run with "
          f"`voronav run ... --connect ENDPOINT --auth {path}`")
    return EXIT_MADE


def cmd_report(args: argparse.Namespace) -> int:
    from voronav.tools.runfile import load_run, recompute_metrics, table

    run = load_run(args.mcap)
    if args.why:
        from voronav.tools.explain import explain, format_explanation

        ex = explain(run)
        print(format_explanation(ex))
        if args.png:
            from voronav.tools.plots import why_figure

            print(f"wrote {why_figure(args.mcap, args.png)}")
        if args.json:
            print(json.dumps(ex.to_dict()))
        return EXIT_MADE
    if args.png:
        raise VoronavError("--png goes with --why (the paths picture of a run: voronav plot RUN.mcap)")
    if args.csv:
        import csv

        rows = table(run, args.csv)
        writer = csv.DictWriter(sys.stdout, fieldnames=list(rows[0]) if rows else ["empty"])
        writer.writeheader()
        writer.writerows(rows)
        return 0
    m = recompute_metrics(run).to_dict()
    m["variant"] = run.config.get("variant")
    m["mcap"] = str(args.mcap)
    m["end_reason"] = run.summary.get("end_reason")
    m["interrupted"] = run.summary.get("end_reason") == EndReason.INTERRUPTED or bool(run.summary.get("interrupted"))
    if run.cut_short:
        m["cut_short"], m["cut_at"] = True, run.cut_at
        print(f"voronav: {args.mcap} was cut short at t = {run.cut_at:g} s: the world did not finish it (a crash or "
              f"kill -9); these metrics are up to then", file=sys.stderr)
    sc = run.scenario
    _print_metrics(m, f"{args.mcap}: {sc.name}, {len(sc.agents)} agents, variant {m['variant']} "
                      f"(recomputed from the recording)")
    if args.json:
        print(json.dumps(m))
    return 0


def cmd_table(args: argparse.Namespace) -> int:
    from voronav.tools.table import TableInterrupted, format_table, run_table

    for variant in args.variants.split(","):
        _check_variant_available(variant.strip())
    code = EXIT_MADE
    try:
        rows = run_table(jobs=args.jobs, only=args.rows, variants=args.variants, progress=not args.quiet,
                         processes=not args.inprocess, folder=Path(args.output))
    except TableInterrupted as stop:  # the table of the runs that were made, then the interrupted exit code
        print(f"voronav: interrupted: {stop.made} of {stop.total} runs made; their rows:", file=sys.stderr)
        rows, code = stop.rows, EXIT_INTERRUPTED
    print(format_table(rows))
    if args.json:
        print(json.dumps({"rows": rows}))
    return code


def build_parser() -> argparse.ArgumentParser:
    from voronav import __version__

    parser = argparse.ArgumentParser(prog="voronav", description="Dense multi-robot navigation: lattice planning, "
                                     "Buffered Voronoi Cells, congestion replanning, corridor reservation.",
                                     epilog=EXIT_CODES, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"voronav {__version__}")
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

    p = sub.add_parser("run", help="run a scenario as a fleet of processes (default: the env1 demo)")
    p.add_argument("scenario", nargs="?", default="env1", help="built-in name, TOML path or MovingAI .map "
                   "(default env1)")
    p.add_argument("--agents", type=_positive_int, help="agent count (the row generator's, or the first N pairs "
                   "of a MovingAI .scen)")
    p.add_argument("--scen", metavar="FILE.scen", help="with a .map: its MovingAI scenario file (default "
                   "<map>-random-1.scen beside it)")
    p.add_argument("--cell-size", type=_positive_float, metavar="M", help="with a .map: metres per cell "
                   "(default 1)")
    p.add_argument("--time-limit", type=_positive_float, metavar="S", help="sim s before the run ends (default: "
                   "the scenario's, or 3 x the longest independent travel time + 60 s)")
    p.add_argument("--spacing", type=_positive_float, help="vertical spacing of the rows, m (generator only)")
    p.add_argument("--variant", choices=VARIANT_CHOICES,
                   help="method, ablation or baseline (default: the scenario's, normally full)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--mode", choices=MODE_CHOICES, default=RunMode.LOCKSTEP,
                   help="lockstep (default, deterministic) or paced by the wall clock")
    p.add_argument("--inprocess", action="store_true", help="step every core in this process instead")
    p.add_argument("--agent-host", choices=("auto", "fork", "spawn"), default="auto",
                   help="robot processes forked from one that has loaded the code (fork: a third of the memory "
                   "each, started in ms), or one interpreter each (spawn); auto forks fleets of more than 20")
    p.add_argument("--delivery", choices=("tick", "cells"), default="tick",
                   help="how beacons reach a robot process: in its tick (default: one message per robot and tick) "
                   "or in the batches of the spatial cells it subscribes to around itself")
    p.add_argument("--connect", metavar="ENDPOINT", help="use this Zenoh router (tcp/HOST:PORT) instead of an "
                   "embedded one")
    p.add_argument("--run", help="run id (default: scenario-agents-time-random, or the --auth file's)")
    p.add_argument("--auth", metavar="FLEET.json", help="with --connect: the fleet auth file the router serves "
                   "(`voronav router --auth`); without it a --connect run goes unauthenticated, with a warning. The "
                   "embedded router always authenticates, with credentials made for the run")
    p.add_argument("--open-bus", action="store_true", help="no authentication or access control on the bus "
                   "(to measure what they cost; any client could forge the run's messages)")
    p.add_argument("-o", "--output", metavar="RUN.mcap", help="the recording (default runs/<run>.mcap; in-process "
                   "runs/<scenario>-<N>-inprocess.mcap)")
    p.add_argument("--png", metavar="PATHS.png", help="the picture of every robot's path (default: next to the "
                   "recording, RUN.png)")
    p.add_argument("--json", action="store_true", help="also print the metrics as one JSON object on the last line")
    p.add_argument("--quiet", action="store_true", help="no progress bar (it goes to stderr)")
    _channel_args(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("world", help="the world process (physics, radio, recording) of one run")
    p.add_argument("scenario", nargs="?", help="built-in name or TOML path (or --resolved)")
    p.add_argument("--agents", type=_positive_int, help="agent count (generator-based agents only)")
    p.add_argument("--spacing", type=_positive_float, help="vertical spacing of the rows, m (generator only)")
    p.add_argument("--variant", choices=VARIANT_CHOICES, help="method, ablation or baseline (default: the "
                   "scenario's)")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--resolved", metavar="FILE", help="a resolved scenario as JSON (what voronav run writes)")
    p.add_argument("--mode", choices=MODE_CHOICES, default=RunMode.LOCKSTEP,
                   help="lockstep (default, deterministic) or paced by the wall clock")
    p.add_argument("--mcap", help="record the run to this MCAP file")
    p.add_argument("--start-timeout", type=_positive_float, default=START_TIMEOUT,
                   help=f"s to wait for every agent and the reservation service (default {START_TIMEOUT:g})")
    p.add_argument("--agent-timeout", type=_positive_float, default=AGENT_TIMEOUT,
                   help=f"lockstep: s to wait for a robot's answer before it counts as dead "
                        f"(default {AGENT_TIMEOUT:g})")
    p.add_argument("--delivery", choices=("tick", "cells"), default="tick",
                   help="how beacons reach a robot process: in its tick (default: one message per robot and tick) "
                   "or in the batches of the spatial cells it subscribes to around itself")
    _bus_args(p)
    _channel_args(p)
    p.set_defaults(func=cmd_world)

    p = sub.add_parser("agent", help="one robot's process")
    p.add_argument("--id", type=_nonneg_int, required=True, help="the robot's id in the scenario")
    p.add_argument("--timeout", type=_positive_float, default=WORLD_WAIT,
                   help=f"s to wait for the world (default {WORLD_WAIT:g})")
    _bus_args(p)
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("agents", help="many robots' processes, forked from one that has loaded the code (less "
                       "memory each, started in milliseconds)")
    p.add_argument("--ids", type=_robot_ids, required=True, metavar="I,J,A-B", help="the robots' ids, e.g. 0-99")
    p.add_argument("--logs", required=True, metavar="DIR", help="where each robot writes agent-<id>.log, and the "
                   "host agents.pids.json and agents.exit.json")
    p.add_argument("--timeout", type=_positive_float, default=WORLD_WAIT,
                   help=f"s each robot waits for the world (default {WORLD_WAIT:g})")
    _bus_args(p)
    p.set_defaults(func=cmd_agents)

    p = sub.add_parser("reservation", help="the corridor reservation service of one run")
    p.add_argument("--timeout", type=_positive_float, default=WORLD_WAIT,
                   help=f"s to wait for the world (default {WORLD_WAIT:g})")
    p.add_argument("--journal", metavar="FILE",
                   help="journal every change here (fsynced before each reply) and recover from it when it exists; "
                        "voronav run always gives one (RUN.logs/reservation.journal)")
    _bus_args(p)
    p.set_defaults(func=cmd_reservation)

    p = sub.add_parser("sweep", help="runs over a grid of lag, loss, fleet and method; CSV and a summary")
    p.add_argument("--env", type=_csv_list(str, "--env"), default=["env1"], help="environments (default env1)")
    p.add_argument("--agents", type=_csv_list(int, "--agents"), default=[],
                   help="agent counts (default: the scenario's, 20 for env1/env2)")
    p.add_argument("--spacing", type=_csv_list(float, "--spacing"), default=[],
                   help="row spacings, m (default: the scenario's, 4 for env1/env2)")
    p.add_argument("--variants", type=_csv_list(str, "--variants"),
                   default=[str(v) for v in Variant],
                   help="variants (default all)")
    p.add_argument("--delay", type=_csv_list(float, "--delay"), help="delays of both channels, ms")
    p.add_argument("--beacon-delay", type=_csv_list(float, "--beacon-delay"), help="beacon delays, ms")
    p.add_argument("--resv-delay", type=_csv_list(float, "--resv-delay"), help="reservation delays, ms")
    p.add_argument("--jitter", type=_csv_list(float, "--jitter"), default=[0.0], help="jitters, ms")
    p.add_argument("--loss", type=_csv_list(float, "--loss"), default=[0.0], help="loss probabilities")
    p.add_argument("--seeds", type=_csv_list(int, "--seeds"), default=[0, 1, 2], help="seeds (default 0,1,2)")
    p.add_argument("--jobs", type=_positive_int, help="runs at a time (default: every core; 1 with --processes)")
    p.add_argument("--processes", action="store_true", help="run each as a fleet of processes over Zenoh")
    p.add_argument("--no-mcap", action="store_true", help="do not record the runs")
    p.add_argument("--allow-mixed", action="store_true", help="add rows to a CSV whose rows came from other code "
                   "(default: refuse, naming how many; each row records the code that made it)")
    p.add_argument("-o", "--output", default="runs/sweep.csv", help="the CSV (appended; resumes); the runs' MCAP "
                   "files go in a folder of the same name, the summary next to it (default runs/sweep.csv)")
    p.add_argument("--json", action="store_true", help="also print one JSON object on the last line")
    p.add_argument("--quiet", action="store_true", help="no progress bar (it goes to stderr)")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("summary", help="a finished sweep's summary over seeds, as text or a Markdown table")
    p.add_argument("source", help="a sweep .csv")
    p.add_argument("--markdown", action="store_true",
                   help="one Markdown table: SR (collided / deadlocked) per grid point, one column per value "
                        "of --across")
    p.add_argument("--across", default="beacon_delay_ms",
                   help="the parameter whose values are the columns (default beacon_delay_ms; e.g. loss)")
    p.add_argument("-o", "--output", metavar="SUMMARY.csv", help="also write the summary as CSV to this file")
    p.set_defaults(func=cmd_summary)

    p = sub.add_parser("rescore", help="fill a sweep CSV's missing metric columns from its runs' recordings")
    p.add_argument("source", help="a sweep .csv")
    p.add_argument("--jobs", type=_positive_int, help="runs at a time (default: every core)")
    p.add_argument("--quiet", action="store_true", help="no progress bar (it goes to stderr)")
    p.set_defaults(func=cmd_rescore)

    p = sub.add_parser("plot", help="PNGs from a sweep CSV, or the paths of a recorded run")
    p.add_argument("source", help="a sweep .csv or a run .mcap")
    p.add_argument("-o", "--output", help="PNG (for a run) or file prefix (for a sweep)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("animate", help="robots, cells and corridor reservations over time, from a recording")
    p.add_argument("mcap", help="the run's .mcap file")
    p.add_argument("-o", "--output", required=True, help="a .gif (or .mp4 with ffmpeg)")
    p.add_argument("--every", type=_positive_float, default=0.5, help="sim seconds per frame (default 0.5)")
    p.add_argument("--fps", type=_positive_int, default=10, help="frames per second of the animation (default 10)")
    p.add_argument("--quiet", action="store_true", help="no progress bar (it goes to stderr)")
    p.set_defaults(func=cmd_animate)

    p = sub.add_parser("router", help="a Zenoh router for runs spread over several machines")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="where to listen (repeatable; default tcp/0.0.0.0:7447); with --auth a tls/ endpoint admits "
                   "the run's other routers by their certificate")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="another machine's router to join (repeatable): the routers relay to each other, so each "
                   "machine's processes connect to their own; with --auth it is a tls/ endpoint")
    p.add_argument("--auth", metavar="FLEET.json", help="admit only this fleet file's run, each process to what "
                   "its role may do (`voronav auth new`)")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("auth", help="credentials for an authenticated bus")
    asub = p.add_subparsers(dest="auth_command", required=True)
    q = asub.add_parser("new", help="a fleet auth file: a run id, its robots, a password per process and the run's "
                        "router certificate (owner-only)")
    q.add_argument("--run", required=True, help="the run id the file is for")
    q.add_argument("--agents", type=_positive_int, required=True, help="robots 0..N-1")
    q.add_argument("-o", "--output", required=True, metavar="FLEET.json", help="where to write it")
    q.set_defaults(func=cmd_auth_new)

    p = sub.add_parser("report", help="recompute a run's metrics from its MCAP file, or print its tables")
    p.add_argument("mcap", help="the run's .mcap file")
    p.add_argument("--csv", choices=("poses", "events", "bookings", "deliveries", "steps", "paths"),
                   help="print this table as CSV instead (poses: every robot each tick; paths: metres per robot)")
    p.add_argument("--json", action="store_true", help="also print the metrics as one JSON object on the last line")
    p.add_argument("--why", action="store_true", help="explain every robot that did not arrive: where it stopped, "
                   "what it waited for, the wait-for cycles")
    p.add_argument("--png", metavar="WHY.png", help="with --why: mark them on the map")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("table", help="the paper's Table I: every row for independent and full")
    p.add_argument("--inprocess", action="store_true", help="run every row in-process (default: as processes)")
    p.add_argument("--jobs", type=_positive_int, default=2, help="in-process runs in parallel (default 2)")
    p.add_argument("-o", "--output", default="runs/table", help="folder for the runs' MCAP files (processes)")
    p.add_argument("--rows", help="only these rows, e.g. env1:4:20,env2:2:40")
    p.add_argument("--variants", default="independent,full", help="comma-separated (default independent,full)")
    p.add_argument("--json", action="store_true", help="also print {\"rows\": [...]} as JSON on the last line")
    p.add_argument("--quiet", action="store_true", help="no progress bar (it goes to stderr)")
    p.set_defaults(func=cmd_table)

    bench = sub.add_parser("bench", help="benchmarks that print figures").add_subparsers(dest="what", required=True)
    p = bench.add_parser("planner", help="lattice build, cost-to-go, path extraction, successor lookup, ARA*")
    p.add_argument("--scenario", default="env1", help="built-in name or TOML path (default env1)")
    p.add_argument("--resolution", type=_positive_float, help="lattice resolution, m (default: the scenario's)")
    p.add_argument("--runs", type=_positive_int, default=5, help="runs per figure (medians are reported)")
    p.add_argument("--ara-queries", type=_positive_int, default=3, help="ARA* queries to time")
    p.add_argument("--json", action="store_true", help="also print one JSON object on the last line")
    p.set_defaults(func=cmd_bench_planner)
    p = bench.add_parser("runtime", help="fleet runs (one process per robot): speed, tick latency, memory")
    p.add_argument("--agents", type=_agent_counts, default=[10, 30, 60, 200], metavar="N,N,...",
                   help="agent counts, comma-separated (default 10,30,60,200; up to 60 on env1, more on the "
                        "warehouse; rows 2 m apart)")
    p.add_argument("--mode", choices=MODE_CHOICES, default=RunMode.LOCKSTEP, help="default lockstep")
    p.add_argument("--time-limit", type=_positive_float, metavar="S", help="sim s per run (default: the "
                   "scenario's)")
    p.add_argument("--delivery", type=_csv_list(str, "--delivery"), default=["tick"], metavar="D,D",
                   help="beacon deliveries to run each count with: tick, cells or both, side by side "
                   "(default tick)")
    p.add_argument("--agent-host", type=_csv_list(str, "--agent-host"), default=["auto"], metavar="H,H",
                   help="robot processes: fork, spawn, auto or several, side by side (default auto: fork above "
                   "20 robots)")
    p.add_argument("--zenoh-threads", type=_csv_list(str, "--zenoh-threads"), default=["zenoh"], metavar="Z,Z",
                   help="Zenoh's threads in each child process: zenoh (its defaults, six workers), one (every "
                   "runtime on one worker) or both, side by side (default zenoh)")
    p.add_argument("--keep", metavar="DIR", help="write the recordings and logs here and keep them "
                   "(default: a temporary folder, kept only when a run fails)")
    p.add_argument("--memory-floor", type=float, default=1024.0, metavar="MB", help="interrupt a run when the "
                   "machine's available memory falls below this (default 1024; 0: never)")
    p.add_argument("--json", action="store_true", help="also print one JSON object on the last line")
    p.set_defaults(func=cmd_bench_runtime)
    p = bench.add_parser("inprocess", help="every core in one process: CPU per robot-tick, set-up, memory")
    p.add_argument("--agents", type=_agent_counts, default=[200, 1000], metavar="N,N,...",
                   help="agent counts, comma-separated (default 200,1000; up to 60 on env1, more on the "
                        "warehouse; rows 2 m apart)")
    p.add_argument("--time-limit", type=_positive_float, default=60.0, metavar="S",
                   help="sim s per run (default 60)")
    p.add_argument("--json", action="store_true", help="also print one JSON object on the last line")
    p.set_defaults(func=cmd_bench_inprocess)
    add_maps_parser(bench)
    _with_exit_codes(parser)
    return parser


def _with_exit_codes(parser: argparse.ArgumentParser) -> None:
    """Every command's --help ends with the one exit-code table."""
    parser.epilog = EXIT_CODES
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _with_exit_codes(child)


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``voronav`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    profile_dir = os.environ.get("VORONAV_PROFILE")  # a folder: write a cProfile of this process there
    try:
        if profile_dir:
            import cProfile

            prof = cProfile.Profile()
            try:
                return int(prof.runcall(args.func, args) or 0)
            finally:
                Path(profile_dir).mkdir(parents=True, exist_ok=True)
                prof.dump_stats(str(Path(profile_dir) / f"{args.command}-{os.getpid()}.prof"))
        return int(args.func(args) or 0)
    except VoronavError as exc:
        print(f"voronav: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("voronav: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # the reader went away (`voronav report ... | head`): not an error of ours
        try:
            sys.stdout = open(os.devnull, "w")  # so the interpreter's final flush does not raise again
        except OSError:
            pass
        return 0
    finally:
        if argv is None:  # the voronav program itself (not a caller's main([...])): it is about to exit
            _ignore_late_signals()


def _ignore_late_signals() -> None:
    """A program that has finished its command ignores SIGINT and SIGTERM from here on: the rest of a burst of
    Ctrl-C must not turn its exit code into a signal's while the interpreter shuts down (which restores the
    default handlers)."""
    import signal

    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)


if __name__ == "__main__":
    sys.exit(main())
