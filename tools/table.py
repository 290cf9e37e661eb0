"""The paper's Table I: every row run for ``independent`` (its "AD* Planner" column) and ``full`` (its method)."""

from __future__ import annotations

import math
import multiprocessing
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from voronav.tools.sweep import collect_runs, ignore_interrupts, run_in_turn
from voronav.world.errors import RunNotMadeError, VoronavError
from voronav.world.scenario import VARIANTS


@dataclass(frozen=True)
class PaperRow:
    env: str
    spacing: float
    agents: int
    ad_collided: int
    ad_path_length: float
    deadlocked: int
    collided: int
    success_rate: float
    path_length: float


PAPER_TABLE_I = (
    PaperRow("env1", 4.0, 5, 4, 37.77, 0, 0, 1.0, 42.50),
    PaperRow("env1", 4.0, 10, 9, 37.20, 0, 0, 1.0, 41.13),
    PaperRow("env1", 4.0, 20, 20, 36.95, 0, 0, 1.0, 41.96),
    PaperRow("env1", 4.0, 30, 30, 38.13, 0, 0, 1.0, 43.99),
    PaperRow("env1", 2.0, 20, 19, 36.99, 0, 0, 1.0, 41.03),
    PaperRow("env1", 2.0, 40, 40, 37.69, 0, 2, 0.95, 44.67),
    PaperRow("env1", 2.0, 60, 60, 37.36, 0, 4, 0.93, 45.36),
    PaperRow("env2", 4.0, 5, 0, 41.82, 0, 0, 1.0, 42.71),
    PaperRow("env2", 4.0, 10, 6, 40.04, 0, 0, 1.0, 41.97),
    PaperRow("env2", 4.0, 20, 20, 40.19, 0, 0, 1.0, 44.54),
    PaperRow("env2", 2.0, 20, 19, 40.07, 0, 0, 1.0, 43.13),
    PaperRow("env2", 2.0, 40, 40, 40.16, 0, 0, 1.0, 46.57),
)


def table_rows(results: dict[tuple[str, float, int, str], dict]) -> list[dict]:
    """The JSON rows: one per (row of Table I, variant) with our metrics and the paper's figures beside them."""
    rows = []
    variants = sorted({k[3] for k in results}, key=VARIANTS.index)
    for pr in PAPER_TABLE_I:
        for variant in variants:
            m = results.get((pr.env, pr.spacing, pr.agents, variant))
            if m is None:
                continue
            if variant == "independent":
                paper = {"collided": pr.ad_collided, "path_length": pr.ad_path_length}
            elif variant == "full":
                paper = {"collided": pr.collided, "deadlocked": pr.deadlocked, "success_rate": pr.success_rate,
                         "path_length": pr.path_length}
            else:
                paper = None  # the paper reports no ablations
            rows.append({"env": pr.env, "spacing": pr.spacing, "agents": pr.agents, "variant": variant,
                         "collided": m["collided"], "deadlocked": m["deadlocked"],
                         "success_rate": m["success_rate"], "path_length": m["path_length"],
                         "makespan": m.get("makespan"), "min_separation": m.get("min_separation"),
                         "wall_time": m.get("wall_time"), "paper": paper})
    return rows


def _f(v, fmt: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return format(v, fmt)


def format_table(rows: list[dict]) -> str:
    """Side by side with the paper: AD*/independent collided and path length; proposed/full deadlocked,
    collided, SR, path length (ours / paper's)."""
    by = {(r["env"], r["spacing"], r["agents"], r["variant"]): r for r in rows}
    head = (f"{'env':<5}{'spacing':>8}{'agents':>7} | {'indep. collided':>16}{'path m':>14} | "
            f"{'deadlocked':>11}{'collided':>10}{'SR':>12}{'path m':>14}")
    lines = ["ours / paper", head, "-" * len(head)]
    for pr in PAPER_TABLE_I:
        ind = by.get((pr.env, pr.spacing, pr.agents, "independent"))
        full = by.get((pr.env, pr.spacing, pr.agents, "full"))
        if ind is None and full is None:
            continue
        left = (f"{_f(ind and ind['collided'], 'd'):>7} / {pr.ad_collided:<6}"
                f"{_f(ind and ind['path_length'], '.2f'):>7} / {pr.ad_path_length:<5.2f}")
        right = (f"{_f(full and full['deadlocked'], 'd'):>4} / {pr.deadlocked:<4}"
                 f"{_f(full and full['collided'], 'd'):>4} / {pr.collided:<3}"
                 f"{_f(full and full['success_rate'], '.2f'):>5} / {pr.success_rate:<4.2f}"
                 f"{_f(full and full['path_length'], '.2f'):>7} / {pr.path_length:<5.2f}")
        lines.append(f"{pr.env:<5}{pr.spacing:>6.0f} m{pr.agents:>7} | {left} | {right}")
    return "\n".join(lines)


def _parse_rows(only: str | None) -> list[PaperRow]:
    if not only:
        return list(PAPER_TABLE_I)
    wanted = []
    for item in only.split(","):
        parts = item.strip().split(":")
        try:
            env, spacing, agents = parts[0], float(parts[1]), int(parts[2])
        except (IndexError, ValueError):
            raise VoronavError(f"--rows: {item!r} is not ENV:SPACING:AGENTS (e.g. env1:4:20)") from None
        match = [r for r in PAPER_TABLE_I if (r.env, r.spacing, r.agents) == (env, spacing, agents)]
        if not match:
            known = ", ".join(f"{r.env}:{r.spacing:g}:{r.agents}" for r in PAPER_TABLE_I)
            raise VoronavError(f"--rows: {item!r} is not a row of Table I; rows: {known}")
        wanted += match
    return wanted


def _one_run(env: str, spacing: float, agents: int, variant: str) -> dict:
    from voronav.tools.inprocess import run_inprocess
    from voronav.world.scenario import load_scenario

    result = run_inprocess(load_scenario(env, agents=agents, spacing=spacing), variant=variant)
    return result.metrics.to_dict()


def _one_fleet(env: str, spacing: float, agents: int, variant: str, folder: Path) -> dict:
    """One run as a fleet of processes (world, reservation service, one process per robot)."""
    from voronav.tools.orchestrator import FleetOptions, run_fleet
    from voronav.world.scenario import load_scenario

    sc = load_scenario(env, agents=agents, spacing=spacing, variant=variant)
    fr = run_fleet(sc, FleetOptions(mcap=folder / f"{env}-{spacing:g}m-{agents}-{variant}.mcap"))
    if fr.interrupted:  # the fleet took the Ctrl-C and stopped part-way: no row of it
        raise KeyboardInterrupt
    if not fr.summary.get("ok"):
        raise RunNotMadeError(f"{env} {spacing:g} m {agents} agents {variant}: the run could not be made: "
                           f"{fr.summary.get('error', fr.summary.get('end_reason'))}")
    return fr.summary.to_dict()


def run_table(*, jobs: int = 2, only: str | None = None, variants: str = "independent,full",
              progress: bool = True, processes: bool = False, folder: Path | None = None) -> list[dict]:
    """Run the chosen rows of Table I for the chosen variants with a progress bar: in-process, ``jobs`` runs at
    a time, or (``processes``) each run as a fleet of processes, one run at a time (a fleet uses every core),
    recorded to ``folder``."""
    from voronav.tools.progress import make_bar

    chosen = [v.strip() for v in variants.split(",") if v.strip()]
    bad = [v for v in chosen if v not in VARIANTS]
    if bad or not chosen:
        raise VoronavError(f"--variants: unknown {bad or variants!r}; known: {', '.join(VARIANTS)}")
    work = [(r.env, r.spacing, r.agents, v) for r in _parse_rows(only) for v in chosen]
    work.sort(key=lambda w: -w[2])  # the longest runs first keeps both workers busy to the end
    results: dict[tuple[str, float, int, str], dict] = {}
    bar = make_bar(len(work), unit="run", desc="table", disable=not progress)
    interrupted = False

    def keep(w: tuple, metrics: dict) -> None:
        results[w] = metrics
        bar.set_postfix_str(f"done {w[0]} {w[1]:g} m {w[2]} agents {w[3]}")
        bar.update(1)

    if processes or jobs <= 1:
        folder = Path(folder or "runs/table")

        def one(w: tuple) -> dict:
            bar.set_postfix_str(f"{w[0]} {w[1]:g} m {w[2]} agents {w[3]}")
            return _one_fleet(*w, folder) if processes else _one_run(*w)

        try:
            run_in_turn(((w, one, (w,)) for w in work), keep)
        except KeyboardInterrupt:
            interrupted = True
    else:
        ctx = multiprocessing.get_context("spawn")  # never fork a process that may hold threads or sessions
        with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=ignore_interrupts) as pool:
            try:
                collect_runs(pool, ((w, _one_run, w) for w in work), keep)
            except KeyboardInterrupt:
                interrupted = True
    bar.close()
    rows = table_rows(results)
    global_order = {(r.env, r.spacing, r.agents): i for i, r in enumerate(PAPER_TABLE_I)}
    rows.sort(key=lambda r: (global_order[(r["env"], r["spacing"], r["agents"])], r["variant"] != "independent"))
    if interrupted:
        raise TableInterrupted(rows, len(results), len(work))
    return rows


class TableInterrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM during :func:`run_table`: the rows of the runs that were made (with ``jobs`` > 1 the
    runs in flight were finished first)."""

    def __init__(self, rows: list[dict], made: int, total: int) -> None:
        super().__init__(f"{made} of {total} runs made")
        self.rows, self.made, self.total = rows, made, total
