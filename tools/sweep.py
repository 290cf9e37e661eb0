"""``voronav sweep``: runs over a grid of communication lag, fleet and method parameters, one CSV row per run.

Axes: environment, agent count, spacing, variant, beacon delay, reservation delay, jitter, loss, seed. Delay may
be one axis for both channels (``delay``) or one per channel; jitter and loss apply to both channels. Runs go
in parallel (in-process by default: the runtime's e2e tests show it gives the processes' trajectories; or as
fleets of processes, one at a time). The CSV is appended run by run, so an interrupted sweep resumes where it
stopped: a run whose id is already in the CSV is not run again. :func:`summarize` gives mean and spread over
seeds per grid point.
"""

from __future__ import annotations

import csv
import itertools
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from voronav.world.errors import RunNotMadeError, VoronavError
from voronav.world.metrics import RunMetrics
from voronav.world.provenance import PROVENANCE_COLUMNS, check_resume, provenance
from voronav.world.scenario import VARIANTS, Scenario, load_scenario

PARAMS = ("env", "agents", "spacing", "variant", "beacon_delay_ms", "resv_delay_ms", "jitter_ms", "loss", "seed")
METRICS = tuple(f.name for f in fields(RunMetrics))
COLUMNS = ("run_id", *PARAMS, *(m for m in METRICS if m not in PARAMS), "collided_fraction", "deadlocked_fraction",
           "end_reason", "runner", "mcap", "run_wall_s", *PROVENANCE_COLUMNS)
# tables and figures list the variants in the method's ablation order, then the baselines
VARIANT_ORDER = ("commit", "commit-nokeep", "commit-nopredict", "full", "congestion", "bvc-lag", "bvc", "orca",
                 "independent")
SUMMARY_METRICS = ("success_rate", "collided_fraction", "deadlocked_fraction", "robot_contact",
                   "obstacle_contact", "path_length", "makespan", "min_separation")


@dataclass(frozen=True)
class SweepPoint:
    """One run of a sweep."""

    env: str
    agents: int | None  # None: the scenario's own agents (a TOML scenario with a list of agents)
    spacing: float | None
    variant: str
    beacon_delay_ms: float
    resv_delay_ms: float
    jitter_ms: float
    loss: float
    seed: int

    @property
    def run_id(self) -> str:
        """A stable id from the parameters (what resuming matches on)."""
        env = Path(self.env).stem if self.env.endswith(".toml") else self.env
        n = "-" if self.agents is None else self.agents
        sp = "-" if self.spacing is None else f"{self.spacing:g}"
        return (f"{env}-n{n}-s{sp}-{self.variant}-bd{self.beacon_delay_ms:g}"
                f"-rd{self.resv_delay_ms:g}-j{self.jitter_ms:g}-l{self.loss:g}-seed{self.seed}")

    @property
    def group(self) -> tuple:
        """The grid point without the seed (what the summary averages over)."""
        return tuple(getattr(self, p) for p in PARAMS if p != "seed")

    def scenario(self) -> Scenario:
        """The scenario of this run: the environment with these agents, variant, seed and channel model."""
        sc = load_scenario(self.env, agents=self.agents, spacing=self.spacing, variant=self.variant,
                           seed=self.seed)
        b = replace(sc.channel.beacons, delay_ms=self.beacon_delay_ms, jitter_ms=self.jitter_ms, loss=self.loss)
        r = replace(sc.channel.reservation, delay_ms=self.resv_delay_ms, jitter_ms=self.jitter_ms,
                    loss=self.loss)
        return replace(sc, channel=replace(sc.channel, beacons=b, reservation=r))


def _floats(values: Iterable, name: str, *, lo: float = 0.0, hi: float = math.inf) -> list[float]:
    out = []
    for v in values:
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise VoronavError(f"sweep: {name}: {v!r} is not a number") from None
        if not lo <= f <= hi:
            raise VoronavError(f"sweep: {name}: {f:g} is outside [{lo:g}, {hi:g}]")
        out.append(f)
    if not out:
        raise VoronavError(f"sweep: {name}: no values")
    return out


def expand_grid(*, envs: list[str], agents: list[int | None], spacings: list[float | None], variants: list[str],
                delays: list[float] | None = None, beacon_delays: list[float] | None = None,
                resv_delays: list[float] | None = None, jitters: list[float] = (0.0,),
                losses: list[float] = (0.0,), seeds: list[int] = (0,)) -> list[SweepPoint]:
    """Every combination; ``delays`` sets both channels' delay together (then the per-channel lists must be
    unset); VoronavError naming a bad value."""
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise VoronavError(f"sweep: unknown variant(s) {bad}; known: {', '.join(VARIANTS)}")
    if delays is not None and (beacon_delays is not None or resv_delays is not None):
        raise VoronavError("sweep: give --delay (both channels) or --beacon-delay/--resv-delay, not both")
    agents = list(agents) or [None]
    if any(a is not None and int(a) < 1 for a in agents):
        raise VoronavError("sweep: agent counts must be at least 1")
    if any(int(s) < 0 for s in seeds) or not seeds:
        raise VoronavError("sweep: seeds must be integers >= 0")
    spacings = list(spacings) or [None]
    if spacings != [None]:
        spacings = _floats(spacings, "spacing", lo=1e-9)
    jitters = _floats(jitters, "jitter")
    losses = _floats(losses, "loss", hi=1.0)
    if delays is not None:
        pairs = [(d, d) for d in _floats(delays, "delay")]
    else:
        pairs = list(itertools.product(_floats(beacon_delays or [0.0], "beacon delay"),
                                       _floats(resv_delays or [0.0], "reservation delay")))
    points = []
    for env, n, sp, var, (bd, rd), j, loss, seed in itertools.product(envs, agents, spacings, variants, pairs,
                                                                        jitters, losses, seeds):
        points.append(SweepPoint(env, None if n is None else int(n), sp, var, bd, rd, j, loss, int(seed)))
    return points


# ---------------------------------------------------------------------------------------------------- running
def run_one(sc: Scenario, run_id: str, mcap: Path | None, *, processes: bool = False,
            fleet_mcap: Path | None = None) -> tuple[dict, str, str, Path | None]:
    """One run of a scenario for a table of runs (a sweep, the map suite): in-process (recorded to ``mcap``
    when given) or as a fleet of processes (recorded to ``mcap`` or ``fleet_mcap``); (its metrics, the end
    reason, the runner, the recording). RunNotMadeError when a fleet could not be made."""
    if processes:
        from voronav.tools.orchestrator import FleetOptions, run_fleet

        fr = run_fleet(sc, FleetOptions(mcap=mcap or fleet_mcap))
        if fr.interrupted:  # the fleet took the Ctrl-C and stopped part-way: its run is no row (resuming makes it)
            raise KeyboardInterrupt
        if not fr.summary.ok and not fr.summary.get("degraded"):
            raise RunNotMadeError(f"{run_id}: the run could not be made: {fr.summary.error}")
        summary = fr.summary.to_dict()
        return ({**{k: summary.get(k) for k in METRICS}, **provenance(sc)}, str(summary.get("end_reason") or ""),
                "processes",
                Path(fr.summary.mcap).absolute() if fr.summary.mcap else mcap)
    from voronav.tools.inprocess import run_inprocess, run_recorded

    if mcap is not None:
        result, _ = run_recorded(sc, mcap, meta={"run": run_id})
    else:
        result = run_inprocess(sc)
    return {**result.metrics.to_dict(), **provenance(sc)}, str(result.end_reason or ""), "inprocess", mcap


def run_point(point: SweepPoint, folder: str, processes: bool, record: bool) -> dict:
    """One run, as a CSV row (parameters, metrics, MCAP path). Module-level so a process pool can call it."""
    t0 = time.perf_counter()
    sc = point.scenario()
    mcap = Path(folder) / f"{point.run_id}.mcap" if record else None
    metrics, end, runner, mcap = run_one(sc, point.run_id, mcap, processes=processes,
                                         fleet_mcap=Path(folder) / f"{point.run_id}.mcap")
    row: dict[str, Any] = {"run_id": point.run_id, **asdict(point), **metrics}
    n = max(1, int(metrics.get("agents") or 1))
    row["collided_fraction"] = (metrics.get("collided") or 0) / n
    row["deadlocked_fraction"] = (metrics.get("deadlocked") or 0) / n
    row.update({"end_reason": end, "runner": runner, "mcap": str(mcap) if mcap else "",
                "run_wall_s": round(time.perf_counter() - t0, 3)})
    return row


def _read_csv(path: Path) -> tuple[list[str], list[dict]]:
    """A sweep CSV's header and rows as text; VoronavError naming the columns a sweep's must have."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        header = list(reader.fieldnames or [])
        missing = [c for c in ("run_id", *PARAMS) if c not in header]
        if missing:
            raise VoronavError(f"{path}: not a voronav sweep CSV (missing columns {missing})")
        return header, list(reader)


def read_rows(path: Path) -> list[dict]:
    """The rows of a sweep CSV (numbers parsed); [] when it does not exist."""
    if not path.exists():
        return []
    return [{k: _parse(v) for k, v in row.items()} for row in _read_csv(path)[1]]


def _parse(text: str):
    if text is None or text == "":
        return None
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def run_sweep(points: list[SweepPoint], out: Path, *, jobs: int | None = None, processes: bool = False,
              record: bool = True, progress: bool = True, allow_mixed: bool = False,
              on_row: Callable[[dict], None] | None = None) -> tuple[list[dict], int]:
    """Run every point not already in ``out`` (appending a row as each finishes); (all rows, runs made now).
    Resuming a CSV with rows from other code is refused (VoronavError) unless ``allow_mixed``
    (``world/provenance.check_resume``)."""
    from voronav.tools.progress import make_bar

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    rows = read_rows(out)
    done = {r["run_id"] for r in rows}
    todo = [p for p in points if p.run_id not in done]
    if todo:
        check_resume(out, rows, allow_mixed=allow_mixed, what="sweep CSV")
    ids = [p.run_id for p in points]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise VoronavError(f"sweep: the grid repeats runs {dupes[:3]}")
    folder = out.with_suffix("")  # MCAP files go in a folder named after the CSV
    if record:
        folder.mkdir(parents=True, exist_ok=True)
    new_file = not out.exists() or out.stat().st_size == 0
    if not new_file:
        _upgrade_header(out)
    jobs = jobs or (1 if processes else (os.cpu_count() or 1))
    bar = make_bar(len(points), initial=len(points) - len(todo), unit="run", disable=not progress, desc="sweep")
    made = 0
    with open(out, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        if new_file:
            writer.writeheader()
            f.flush()

        def keep(row: dict) -> None:
            nonlocal made
            writer.writerow(row)
            f.flush()
            made += 1
            bar.set_postfix_str(f"{row['run_id']}: SR {row['success_rate']}", refresh=False)
            bar.update(1)
            if on_row is not None:
                on_row(row)

        if jobs <= 1 or len(todo) <= 1:
            run_in_turn(((p, run_point, (p, str(folder), processes, record)) for p in todo),
                        lambda _point, row: keep(row))
        else:
            ctx = multiprocessing.get_context("spawn")  # never fork a process that may hold threads
            with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=ignore_interrupts) as pool:
                # longest runs first keeps every worker busy to the end
                order = sorted(todo, key=lambda p: -(p.agents or 0))
                collect_runs(pool, ((p, run_point, (p, str(folder), processes, record)) for p in order),
                             lambda _point, row: keep(row))
    bar.close()
    return read_rows(out), made


def ignore_interrupts() -> None:
    """A pool worker's initializer: Ctrl-C at a terminal reaches every process of the group, and a worker must
    finish its run (its parent decides, :func:`collect_runs`) rather than die half-way through it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def collect_runs(pool: ProcessPoolExecutor, calls: Iterable[tuple[Any, Callable, tuple]],
                 keep: Callable[[Any, Any], None], *, say: Callable[[str], None] | None = None,
                 poll: float = 0.25) -> None:
    """Submit each of ``calls`` ((point, function, arguments)) to ``pool`` and hand each result to
    ``keep(point, result)`` as it finishes. On the first Ctrl-C or SIGTERM no more runs start and the ones in
    flight are finished and kept, so the CSV loses no run that was made; on a second, the workers are ended and
    their runs dropped. Either way KeyboardInterrupt is raised at the end (the command exits 130; resuming runs
    the rest). The handlers only count signals: a row is never cut half-written. The workers must ignore SIGINT
    (:func:`ignore_interrupts`)."""
    say = say or (lambda msg: print(msg, file=sys.stderr, flush=True))
    signals = [0]

    def count(signum, frame) -> None:
        signals[0] += 1

    previous = {}
    main = threading.current_thread() is threading.main_thread()
    if main:
        previous = {sig: signal.signal(sig, count) for sig in (signal.SIGINT, signal.SIGTERM)}
    pending: dict = {}
    try:
        for point, fn, args in calls:
            if signals[0]:
                break
            if main:  # a submit may spawn a worker, which inherits an ignored SIGINT: one still importing when a
                signal.signal(signal.SIGINT, signal.SIG_IGN)  # terminal's Ctrl-C came would die of it and break
            try:  # the whole pool (a Ctrl-C in these few milliseconds is not seen)
                pending[pool.submit(fn, *args)] = point
            finally:
                if main:
                    signal.signal(signal.SIGINT, count)
        told = False
        while pending:
            if signals[0] >= 2:
                _end_workers(pool)
                break
            if signals[0] and not told:
                told = True
                for fut in list(pending):
                    if fut.cancel():
                        pending.pop(fut)
                say(f"voronav: interrupted: finishing the {len(pending)} run(s) in flight and keeping their rows "
                    "(interrupt again to drop them)")
            finished, _ = wait(pending, timeout=poll, return_when=FIRST_COMPLETED)
            for fut in finished:
                keep(pending.pop(fut), fut.result())
    except BaseException:
        for fut in pending:
            fut.cancel()  # an error: none of the rest starts
        raise
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if signals[0]:
        raise KeyboardInterrupt


def run_in_turn(calls: Iterable[tuple[Any, Callable, tuple]], keep: Callable[[Any, Any], None]) -> None:
    """:func:`collect_runs` one run at a time, in this process: on the first Ctrl-C or SIGTERM the run under way
    is finished and kept and no other starts; a second one stops it (it is dropped; never while a row is being
    kept). KeyboardInterrupt is raised at the end either way. A fleet of processes takes the signal itself and
    stops part-way (``run_one`` then raises KeyboardInterrupt: its run is dropped)."""
    signals, keeping = [0], [False]

    def count(signum, frame) -> None:
        signals[0] += 1
        if signals[0] == 1:  # os.write: no buffered stream is touched from a handler
            os.write(2, b"voronav: interrupted: finishing the run under way and keeping its row "
                        b"(interrupt again to drop it)\n")
        elif not keeping[0]:
            raise KeyboardInterrupt

    previous = {}
    if threading.current_thread() is threading.main_thread():
        previous = {sig: signal.signal(sig, count) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        for point, fn, args in calls:
            if signals[0]:
                break
            result = fn(*args)
            keeping[0] = True
            keep(point, result)
            keeping[0] = False
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if signals[0]:
        raise KeyboardInterrupt


def _end_workers(pool: ProcessPoolExecutor) -> None:
    """Terminate a pool's workers (a second interrupt: their runs are dropped). The executor has no public way
    before Python 3.14; its worker table is the same in 3.11-3.13."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        try:
            proc.terminate()
        except (OSError, ValueError):
            pass


def _write_rows_atomically(path: Path, fieldnames: list[str], rows: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)


def _upgraded(header: list[str]) -> list[str]:
    """Today's columns, then any an older version wrote that are gone now (kept, so no value is lost)."""
    return [*COLUMNS, *(c for c in header if c not in COLUMNS)]


def _upgrade_header(path: Path) -> None:
    """A CSV written by a version with other columns is rewritten with today's (its rows keep every value; a
    column it lacks stays empty), so appending rows never misaligns them."""
    header, raw = _read_csv(path)
    if header != list(COLUMNS):
        _write_rows_atomically(path, _upgraded(header), raw)


RESCORE_CHECK = ("arrived", "collided", "deadlocked", "success_rate")


def rescore(path: Path, *, jobs: int | None = None, progress: bool = True) -> tuple[int, int, list[str]]:
    """Fill the metric columns a sweep CSV lacks (written before those metrics existed) by recomputing each
    run's metrics from its MCAP. Columns that have values are kept. Returns (rows filled, rows without a
    recording, run ids whose recomputed outcome (arrived, collided, deadlocked, SR) differs from the
    CSV's)."""
    from voronav.tools.progress import make_bar

    path = Path(path)
    if not path.is_file():
        raise VoronavError(f"{path}: no such sweep CSV")
    header, raw = _read_csv(path)
    recorded = [bool(r.get("mcap")) and Path(r["mcap"]).is_file() for r in raw]
    want = [i for i, r in enumerate(raw)
            if recorded[i] and any(r.get(m, "") == "" for m in METRICS if m not in PARAMS)]
    differ: list[str] = []
    bar = make_bar(len(want), unit="run", disable=not progress, desc="rescore")
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs or os.cpu_count() or 1, mp_context=ctx) as pool:
        for i, metrics in zip(want, pool.map(_metrics_of, [raw[i]["mcap"] for i in want])):
            row = raw[i]
            if any(row.get(m, "") != "" and _parse(row[m]) != _parse(str(metrics[m])) for m in RESCORE_CHECK):
                differ.append(row["run_id"])
            for m in METRICS:
                if m not in PARAMS and row.get(m, "") == "":
                    row[m] = "" if metrics[m] is None else metrics[m]
            bar.update(1)
    bar.close()
    _write_rows_atomically(path, _upgraded(header), raw)
    return len(want), recorded.count(False), differ


def _metrics_of(mcap: str) -> dict:
    from voronav.tools.runfile import load_run, recompute_metrics

    return recompute_metrics(load_run(mcap)).to_dict()


def summarize(rows: list[dict]) -> list[dict]:
    """Per grid point (every parameter but the seed): the number of seeds, and mean, std, min and max of the
    success rate, collided and deadlocked fractions, path length, makespan and minimum separation."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[p] for p in PARAMS if p != "seed"), []).append(r)
    out = []
    for key, rs in groups.items():
        s: dict[str, Any] = dict(zip([p for p in PARAMS if p != "seed"], key))
        s["seeds"] = len(rs)
        for m in SUMMARY_METRICS:
            vals = [float(r[m]) for r in rs if r.get(m) is not None and r.get(m) != ""]
            vals = [v for v in vals if math.isfinite(v)]
            if vals:
                mean = sum(vals) / len(vals)
                std = math.sqrt(sum((v - mean) ** 2 for v in vals) / len(vals))
                s.update({f"{m}_mean": mean, f"{m}_std": std, f"{m}_min": min(vals), f"{m}_max": max(vals)})
            else:
                s.update({f"{m}_mean": None, f"{m}_std": None, f"{m}_min": None, f"{m}_max": None})
        out.append(s)
    return out


def write_summary(rows: list[dict], path: Path) -> Path:
    """The summary as CSV."""
    summary = summarize(rows)
    if not summary:
        raise VoronavError("sweep: no rows to summarize")
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(summary[0]))
        writer.writeheader()
        writer.writerows(summary)
    return path


def format_summary(rows: list[dict]) -> str:
    """A plain-text table of the summary: one line per grid point."""
    lines = [f"{'env':<6}{'n':>4}{'sp':>4} {'variant':<12}{'bd':>6}{'rd':>6}{'jit':>5}{'loss':>6}{'seeds':>6}"
             f"{'SR':>12}{'collided':>12}{'deadlocked':>12}{'path m':>8}"]
    for s in summarize(rows):
        def ms(m, s=s):
            if s[f"{m}_mean"] is None:
                return "-"
            return f"{s[f'{m}_mean']:.2f}±{s[f'{m}_std']:.2f}"
        env = Path(s["env"]).stem if str(s["env"]).endswith(".toml") else s["env"]
        path = f"{s['path_length_mean']:.1f}" if s["path_length_mean"] is not None else "-"
        lines.append(f"{env:<6}{s['agents'] or '-':>4}{s['spacing'] or '-':>4} {s['variant']:<12}"
                     f"{s['beacon_delay_ms']:>6g}"
                     f"{s['resv_delay_ms']:>6g}{s['jitter_ms']:>5g}{s['loss']:>6g}{s['seeds']:>6}"
                     f"{ms('success_rate'):>12}{ms('collided_fraction'):>12}{ms('deadlocked_fraction'):>12}"
                     f"{path:>8}")
    return "\n".join(lines)


def markdown_table(rows: list[dict], across: str = "beacon_delay_ms") -> str:
    """A Markdown table of the summary with one column per value of ``across`` (default the beacon delay) and
    one row per combination of the other parameters that vary in ``rows`` (the seed aside). Each cell is the
    mean over seeds of ``SR (collided / deadlocked)``; a grid point with no runs is ``–``."""
    if across not in PARAMS or across == "seed":
        raise VoronavError(f"sweep table: cannot put {across!r} across; choose one of "
                           f"{', '.join(p for p in PARAMS if p != 'seed')}")
    summary = summarize(rows)
    if not summary:
        raise VoronavError("sweep table: no rows to summarize")
    others = [p for p in PARAMS if p not in ("seed", across)]
    # A delay given for both channels (``--delay``) varies both columns together: show it once, as "delay".
    one_delay = across != "resv_delay_ms" and all(s["resv_delay_ms"] == s["beacon_delay_ms"] for s in summary)
    if one_delay:
        others.remove("resv_delay_ms")
    varying = [p for p in others if len({s[p] for s in summary}) > 1]
    names = {"beacon_delay_ms": "delay ms" if one_delay else "beacon delay ms",
             "resv_delay_ms": "resv delay ms", "jitter_ms": "jitter ms"}
    xs = sorted({s[across] for s in summary}, key=_sort_key)
    cells: dict[tuple, str] = {}
    for s in summary:
        cells[tuple(s[p] for p in varying), s[across]] = (f"{s['success_rate_mean']:.2f} "
                                                         f"({s['collided_fraction_mean']:.2f}/"
                                                         f"{s['deadlocked_fraction_mean']:.2f})")

    def rank(label: tuple) -> tuple:
        return tuple((VARIANT_ORDER.index(v) if p == "variant" and v in VARIANT_ORDER else len(VARIANT_ORDER),
                      *_sort_key(v)) for p, v in zip(varying, label))
    labels = sorted({label for label, _ in cells}, key=rank)

    def fmt(v):
        return f"{v:g}" if isinstance(v, float) else (Path(v).stem if str(v).endswith(".toml") else str(v))
    unit = " ms" if across.endswith("_ms") else ""
    head = [names.get(p, p) for p in varying] + [f"{fmt(x)}{unit}" for x in xs]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label in labels:
        cols = [fmt(v) for v in label] + [cells.get((label, x), "–") for x in xs]
        lines.append("| " + " | ".join(cols) + " |")
    return "\n".join(lines)


def _sort_key(v):
    return (0, v, "") if isinstance(v, (int, float)) else (1, 0, str(v))
