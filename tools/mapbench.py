"""``voronav bench maps``: a benchmark suite over MovingAI maps, one CSV row per run, a Markdown summary.

A suite is a set of maps, each with its scenario (``.scen``) files, agent counts k (the first k start/goal pairs
of a scen file) and variants; every combination is one run (:class:`MapCase`). A suite comes from a folder of
``.map`` files with ``<map>-random-N.scen`` files beside them (default: the packaged maps,
``world/data/movingai/``), or from a suite TOML (format below and in ``docs/benchmarks.md``).

Runs go in-process and in parallel by default (``--processes``: one fleet of processes over Zenoh at a time),
each appended to the CSV as it finishes, so an interrupted suite resumes where it stopped: a run whose id is
already in the CSV is not run again (the sweep's machinery, :mod:`voronav.tools.sweep`). Before any run every
case is checked (its scen file has k pairs, starts and goals are free and apart, every goal is reachable on the
lattice; the lattices are built then, once per map, and cached). The summary has one row per map × k × variant:
means over the scen files of SR, collided, robot and obstacle contact, deadlocked, makespan, the path ratio to
``independent`` and the wall time; a failed run (SR < 1) that was recorded gets a PNG of its paths.

Suite TOML (paths relative to the TOML file; every key but ``maps`` and ``maps[i].map`` is optional)::

    name = "my-suite"              # the summary's title; default: the file stem
    agents = [10, 20, 50]          # k values for every map (default 10, 20, 50)
    variants = ["full", "bvc", "independent"]   # default these three
    scens = [1, 2, 3]              # <map>-random-N.scen beside each map (default 1, 2, 3)
    cell_size = 1.0                # metres per map cell (default 1)

    [[maps]]
    map = "maps/room-32-32-4.map"
    # scens = [1, 2] or ["room-a.scen", "room-b.scen"]: indices N of <map>-random-N.scen, or files
    # agents, variants, cell_size: this map's own values instead of the suite's
"""

from __future__ import annotations

import argparse
import csv
import difflib
import math
import multiprocessing
import os
import re
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from voronav.tools.argtypes import csv_list
from voronav.tools.sweep import collect_runs, ignore_interrupts, run_in_turn
from voronav.world.errors import RunNotMadeError, ScenarioError, VoronavError
from voronav.world.messages import Variant
from voronav.world.provenance import PROVENANCE_COLUMNS, check_resume, describe_versions

VARIANTS: tuple[str, ...] = tuple(v.value for v in Variant)
DEFAULT_AGENTS: tuple[int, ...] = (10, 20, 50)
DEFAULT_VARIANTS: tuple[str, ...] = ("full", "bvc", "independent")
DEFAULT_SCENS: tuple[int, ...] = (1, 2, 3)
DEFAULT_CELL_SIZE = 1.0
DEFAULT_OUTPUT = "runs/maps.csv"
DEFAULT_PERTURB_BY = 0.01  # m: how far --perturb moves each start, at most, along each axis
BASELINE = "independent"  # the path ratio's denominator

PARAMS = ("map", "scen", "agents", "variant", "cell_size")
# the metric columns are RunMetrics' fields (sweep.METRICS; listed here so the CLI imports no numpy) but ``agents``,
# which is a parameter and a metric: one column
_METRIC_COLUMNS = ("arrived", "collided", "deadlocked", "success_rate", "path_length", "makespan",
                   "mean_time_to_goal", "min_separation", "replans", "bookings_granted", "bookings_denied",
                   "bookings_expired", "messages_delivered", "messages_dropped", "tick_p50_ms", "tick_p99_ms",
                   "sim_time", "wall_time", "died", "stalled", "robot_contact", "obstacle_contact")
COLUMNS = ("run_id", *PARAMS, "perturb", "perturb_by", *_METRIC_COLUMNS, "collided_fraction", "deadlocked_fraction",
           "time_limit", "end_reason", "runner", "mcap", "png", "run_wall_s", "peak_rss_mb", "map_file", "scen_file",
           *PROVENANCE_COLUMNS)

_SUITE_KEYS = ("name", "agents", "variants", "scens", "cell_size", "maps")
_MAP_KEYS = ("map", "scens", "agents", "variants", "cell_size")


class SuiteError(ScenarioError):
    """A benchmark suite (a suite TOML, a maps folder, or the options that pick from it) is invalid; the message
    names the file and the key."""


# ------------------------------------------------------------------------------------------------------ cases
def packaged_maps() -> Path:
    """The MovingAI maps that ship with voronav (``world/data/movingai``)."""
    from importlib.resources import files

    return Path(str(files("voronav.world") / "data" / "movingai"))


def scen_tag(map_stem: str, scen: str | Path) -> str:
    """A scen file's short name in run ids: ``r3`` for ``<map>-random-3.scen``, else its stem without the map
    stem in front (``room-32-32-4-even-1.scen`` -> ``even-1``)."""
    stem = Path(scen).stem
    m = re.fullmatch(rf"{re.escape(map_stem)}-random-(\d+)", stem)
    if m:
        return f"r{int(m.group(1))}"
    if stem.startswith(map_stem + "-") and len(stem) > len(map_stem) + 1:
        return stem[len(map_stem) + 1:]
    return stem


@dataclass(frozen=True)
class MapCase:
    """One run of a suite: a map, one of its scen files, the first ``agents`` pairs, a variant, a cell size."""

    map: str  # path of the .map file
    scen: str  # path of the .scen file
    agents: int
    variant: str
    cell_size: float = DEFAULT_CELL_SIZE
    perturb: int = 0  # 0: the scen file's starts; N: each start moved by up to perturb_by m, seeded by N
    perturb_by: float = DEFAULT_PERTURB_BY

    @property
    def map_name(self) -> str:
        return Path(self.map).stem

    @property
    def scen_name(self) -> str:
        return scen_tag(self.map_name, self.scen)

    @property
    def run_id(self) -> str:
        """A stable id (what resuming matches on), e.g. ``room-32-32-4-r1-n20-full``; a cell size other than 1 m
        adds ``-c<size>``."""
        cell = "" if self.cell_size == DEFAULT_CELL_SIZE else f"-c{self.cell_size:g}"
        moved = "" if not self.perturb else f"-p{self.perturb}" + (
            "" if self.perturb_by == DEFAULT_PERTURB_BY else f"x{self.perturb_by:g}")
        return f"{self.map_name}-{self.scen_name}-n{self.agents}-{self.variant}{cell}{moved}"

    def params(self) -> dict[str, Any]:
        """The CSV's parameter columns."""
        return {"map": self.map_name, "scen": self.scen_name, "agents": self.agents, "variant": self.variant,
                "cell_size": self.cell_size, "perturb": self.perturb,
                "perturb_by": self.perturb_by if self.perturb else 0.0}

    def scenario(self):
        """The run's scenario (its time limit still unset: derived when run). With ``perturb`` N, every start
        is moved by up to ``perturb_by`` m along each axis (uniform, seeded by N alone: every variant and k gets
        the same moves for the same N, robot by robot)."""
        from dataclasses import replace

        from voronav.world.scenario import movingai_scenario

        sc = movingai_scenario(self.map, self.scen, agents=self.agents, cell_size=self.cell_size,
                               variant=self.variant)
        if not self.perturb:
            return sc
        import numpy as np

        moves = np.random.default_rng(self.perturb).uniform(-self.perturb_by, self.perturb_by, (len(sc.agents), 2))
        return replace(sc, agents=tuple(replace(a, start=(a.start[0] + float(dx), a.start[1] + float(dy), a.start[2]))
                                        for a, (dx, dy) in zip(sc.agents, moves)))


@dataclass(frozen=True)
class SuiteMap:
    """One map of a suite with what to run on it."""

    map: Path
    scens: tuple[Path, ...]
    agents: tuple[int, ...] = DEFAULT_AGENTS
    variants: tuple[str, ...] = DEFAULT_VARIANTS
    cell_size: float = DEFAULT_CELL_SIZE

    @property
    def name(self) -> str:
        return self.map.stem


def _suggest(word: str, options: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _random_scens(map_path: Path, indices: Sequence[int], *, source: str, key: str | None) -> tuple[Path, ...]:
    out = []
    for i in indices:
        scen = map_path.with_name(f"{map_path.stem}-random-{i}.scen")
        if not scen.is_file():
            raise SuiteError(f"{map_path.name}: no scen file {scen.name} beside the map", source=source, key=key)
        out.append(scen)
    return tuple(out)


def check_variants(variants: Iterable[str], *, source: str | None = None, key: str | None = "variants"
                   ) -> tuple[str, ...]:
    """The variants, each one of :class:`~voronav.world.messages.Variant`; SuiteError naming a bad one."""
    variants = tuple(variants)
    if not variants:
        raise SuiteError("no variants", source=source, key=key)
    for v in variants:
        if not isinstance(v, str) or v not in VARIANTS:
            raise SuiteError(f"unknown variant {v!r}{_suggest(str(v), VARIANTS)}; known: {', '.join(VARIANTS)}",
                             source=source, key=key)
    return variants


def _check_counts(values: Iterable[int], what: str, *, source: str | None, key: str | None) -> tuple[int, ...]:
    values = tuple(values)
    if not values:
        raise SuiteError(f"no {what}", source=source, key=key)
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise SuiteError(f"expected {what} as whole numbers >= 1, got {v!r}", source=source, key=key)
    return values


def suite_from_folder(folder: str | Path, *, scens: Sequence[int] = DEFAULT_SCENS, only: Sequence[str] | None = None,
                      agents: Sequence[int] = DEFAULT_AGENTS, variants: Sequence[str] = DEFAULT_VARIANTS,
                      cell_size: float = DEFAULT_CELL_SIZE) -> list[SuiteMap]:
    """Every ``.map`` in ``folder`` (those named in ``only``, by stem, when given) with its
    ``<map>-random-N.scen`` files for N in ``scens``; SuiteError naming a missing file or an unknown name."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SuiteError("no such maps folder", source=str(folder))
    maps = sorted(folder.glob("*.map"))
    if not maps:
        raise SuiteError("no .map files in the folder", source=str(folder))
    agents = _check_counts(agents, "agent counts", source=None, key="--agents")
    variants = check_variants(variants, key="--variants")
    scens = _check_counts(scens, "scen indices", source=None, key="--scens")
    cell_size = _cell_size(cell_size, source=None, key="--cell-size")
    maps = _pick(maps, only, lambda m: m.stem, source=str(folder))
    return [SuiteMap(m, _random_scens(m, scens, source=str(folder), key="--scens"), agents, variants, cell_size)
            for m in maps]


def _pick(items: list, only: Sequence[str] | None, name: Callable[[Any], str], *, source: str) -> list:
    if not only:
        return items
    known = [name(i) for i in items]
    for want in only:
        if want not in known:
            raise SuiteError(f"--only: no map named {want!r}{_suggest(want, known)}; the suite has "
                             f"{', '.join(known)}", source=source)
    return [i for i in items if name(i) in only]


def _cell_size(value: Any, *, source: str | None, key: str | None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise SuiteError(f"expected a positive number of metres per cell, got {value!r}", source=source, key=key)
    return float(value)


def load_suite(path: str | Path, *, only: Sequence[str] | None = None) -> tuple[str, list[SuiteMap]]:
    """A suite TOML's (name, maps); every problem a SuiteError naming the file and the key (``maps[2].agents``)."""
    import tomllib

    path = Path(path)
    src = str(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SuiteError("suite file not found", source=src) from None
    except UnicodeDecodeError as exc:
        raise SuiteError(f"not a UTF-8 text file ({exc.reason})", source=src) from None
    except OSError as exc:
        raise SuiteError(f"cannot read the suite file: {exc.strerror or exc}", source=src) from None
    except tomllib.TOMLDecodeError as exc:
        raise SuiteError(f"invalid TOML: {exc}", source=src) from None
    _check_keys(data, _SUITE_KEYS, "", src)
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not name:
        raise SuiteError(f"expected a non-empty string, got {name!r}", source=src, key="name")
    defaults = {
        "agents": _check_counts(_list(data.get("agents", list(DEFAULT_AGENTS)), src, "agents"), "agent counts",
                                source=src, key="agents"),
        "variants": check_variants(_list(data.get("variants", list(DEFAULT_VARIANTS)), src, "variants"),
                                   source=src, key="variants"),
        "cell_size": _cell_size(data.get("cell_size", DEFAULT_CELL_SIZE), source=src, key="cell_size"),
    }
    scens = _check_counts(_list(data.get("scens", list(DEFAULT_SCENS)), src, "scens"), "scen indices", source=src,
                          key="scens")  # at the top only indices: files are a map's own
    if "maps" not in data:
        raise SuiteError("missing key: the suite lists its maps as [[maps]] tables with map = \"FILE.map\"",
                         source=src, key="maps")
    raw_maps = data["maps"]
    if not isinstance(raw_maps, list) or not raw_maps or not all(isinstance(m, dict) for m in raw_maps):
        raise SuiteError("expected a non-empty array of tables ([[maps]])", source=src, key="maps")
    out = []
    for i, entry in enumerate(raw_maps):
        key = f"maps[{i}]"
        _check_keys(entry, _MAP_KEYS, key + ".", src)
        if "map" not in entry:
            raise SuiteError("missing key map (the .map file, relative to the suite file)", source=src,
                             key=f"{key}.map")
        m = entry["map"]
        if not isinstance(m, str) or not m.endswith(".map"):
            raise SuiteError(f"expected the path of a .map file, got {m!r}", source=src, key=f"{key}.map")
        map_path = (path.parent / m) if not Path(m).is_absolute() else Path(m)
        if not map_path.is_file():
            raise SuiteError(f"map file not found: {map_path}", source=src, key=f"{key}.map")
        agents = defaults["agents"]
        if "agents" in entry:
            agents = _check_counts(_list(entry["agents"], src, f"{key}.agents"), "agent counts", source=src,
                                   key=f"{key}.agents")
        variants = defaults["variants"]
        if "variants" in entry:
            variants = check_variants(_list(entry["variants"], src, f"{key}.variants"), source=src,
                                      key=f"{key}.variants")
        cell = defaults["cell_size"]
        if "cell_size" in entry:
            cell = _cell_size(entry["cell_size"], source=src, key=f"{key}.cell_size")
        own = _list(entry.get("scens", list(scens)), src, f"{key}.scens")
        where = f"{key}.scens" if "scens" in entry else "scens"  # the suite's scens, when the map has none
        if not own:
            raise SuiteError("no scen files", source=src, key=where)
        files: list[Path] = []
        for j, s in enumerate(own):
            if isinstance(s, int) and not isinstance(s, bool):
                if s < 1:
                    raise SuiteError(f"a scen index must be >= 1, got {s}", source=src, key=f"{where}[{j}]")
                files.extend(_random_scens(map_path, [s], source=src, key=f"{where}[{j}]"))
            elif isinstance(s, str) and s.endswith(".scen"):
                f = (path.parent / s) if not Path(s).is_absolute() else Path(s)
                if not f.is_file():
                    raise SuiteError(f"scen file not found: {f}", source=src, key=f"{where}[{j}]")
                files.append(f)
            else:
                raise SuiteError(f"expected an index N of <map>-random-N.scen or a .scen file, got {s!r}",
                                 source=src, key=f"{where}[{j}]")
        out.append(SuiteMap(map_path, tuple(files), agents, variants, cell))
    return name, _pick(out, only, lambda s: s.name, source=src)


def _check_keys(table: Mapping[str, Any], allowed: Sequence[str], prefix: str, source: str) -> None:
    for k in table:
        if k not in allowed:
            raise SuiteError(f"unknown key{_suggest(k, allowed)}; allowed: {', '.join(allowed)}", source=source,
                             key=prefix + k)


def _list(value: Any, source: str, key: str) -> list:
    if not isinstance(value, list):
        raise SuiteError(f"expected a list, got {type(value).__name__}", source=source, key=key)
    return value


def expand_suite(maps: Sequence[SuiteMap], *, agents: Sequence[int] | None = None,
                 variants: Sequence[str] | None = None, scens: Sequence[int] | None = None,
                 perturb: int = 0, perturb_by: float = DEFAULT_PERTURB_BY) -> list[MapCase]:
    """Every case of the suite: each map × its scen files × its k values × its variants. ``agents``,
    ``variants`` and ``scens`` (indices N of ``<map>-random-N.scen``), when given, replace every map's own.
    ``perturb`` N adds N runs of each case with its starts moved (seeds 1..N, up to ``perturb_by`` m).
    SuiteError for an empty suite or two cases with one run id."""
    if isinstance(perturb, bool) or not isinstance(perturb, int) or perturb < 0:
        raise SuiteError(f"--perturb must be a whole number >= 0, got {perturb!r}")
    if not (isinstance(perturb_by, (int, float)) and math.isfinite(perturb_by) and 0 < perturb_by <= 0.5):
        raise SuiteError(f"--perturb-by must be a distance in (0, 0.5] m, got {perturb_by!r}")
    if agents is not None:
        agents = _check_counts(agents, "agent counts", source=None, key="--agents")
    if variants is not None:
        variants = check_variants(variants, key="--variants")
    if scens is not None:
        scens = _check_counts(scens, "scen indices", source=None, key="--scens")
    cases = []
    for m in maps:
        files = m.scens if scens is None else _random_scens(m.map, scens, source=str(m.map), key="--scens")
        for scen in files:
            for k in (m.agents if agents is None else agents):
                for v in (m.variants if variants is None else variants):
                    for seed in range(perturb + 1):
                        cases.append(MapCase(str(m.map), str(scen), int(k), v, m.cell_size, seed, float(perturb_by)))
    if not cases:
        raise SuiteError("the suite has no runs")
    seen: dict[str, MapCase] = {}
    for c in cases:
        if c.run_id in seen:
            raise SuiteError(f"two runs have the id {c.run_id!r} ({seen[c.run_id].map} and {c.map}): give the "
                             "maps different names or cell sizes")
        seen[c.run_id] = c
    return cases


# ---------------------------------------------------------------------------------------------------- checking
def check_cases(cases: Sequence[MapCase], *, pool: ProcessPoolExecutor | None = None) -> None:
    """Before any run: each scen file has the pairs its largest k needs, the starts and goals are free and
    apart, every goal is reachable on the lattice (built here, once per map, and cached, so the runs only load
    it). The first k pairs are a prefix of the largest k's, so one check per map, scen file and cell size covers
    every k. ScenarioError naming every case that fails."""
    biggest: dict[tuple[str, str, float], int] = {}
    for c in cases:
        key = (c.map, c.scen, c.cell_size)
        biggest[key] = max(biggest.get(key, 0), c.agents)
    if any(c.variant == "orca" for c in cases):
        from voronav.agent.orca import require_pyrvo

        require_pyrvo()
    problems = []
    per_map: dict[tuple[str, float], list[tuple[str, int]]] = {}
    for (m, s, cell), k in biggest.items():
        try:
            MapCase(m, s, k, "full", cell).scenario()
        except VoronavError as exc:
            problems.append(f"{Path(m).stem} with {Path(s).name}, k = {k}: {exc}")
            continue
        per_map.setdefault((m, cell), []).append((s, k))
    if not problems:
        tasks = list(per_map.items())
        if pool is not None and len(tasks) > 1:
            results = pool.map(_reachable_problems, [m for (m, _), _ in tasks], [c for (_, c), _ in tasks],
                               [p for _, p in tasks])
        else:
            results = (_reachable_problems(m, c, p) for (m, c), p in tasks)
        for found in results:
            problems.extend(found)
    if problems:
        more = f"\n  (and {len(problems) - 10} more)" if len(problems) > 10 else ""
        raise SuiteError(f"{len(problems)} case(s) of the suite cannot run (nothing was run):\n  "
                         + "\n  ".join(problems[:10]) + more)


def _reachable_problems(map_path: str, cell_size: float, pairs: list[tuple[str, int]]) -> list[str]:
    """Module-level so a process pool can call it: build the map's lattice, check every goal is reachable."""
    from voronav.agent.navigation import check_reachable, scenario_lattice

    problems = []
    lattice = None
    for scen, k in pairs:
        try:
            sc = MapCase(map_path, scen, k, "full", cell_size).scenario()
            if lattice is None:
                lattice = scenario_lattice(sc)
            check_reachable(sc, lattice)
        except VoronavError as exc:
            problems.append(f"{Path(map_path).stem} with {Path(scen).name}, k = {k}: {exc}")
    return problems


# ----------------------------------------------------------------------------------------------------- running
def run_case(case: MapCase, folder: str, processes: bool = False, record: bool = True) -> dict:
    """One run as a CSV row (parameters, metrics, derived time limit, recording and picture paths, wall time).
    In-process by default (recorded to ``<folder>/<run id>.mcap`` with ``record``); ``processes``: a fleet of
    processes over Zenoh (always recorded: the world process writes the file). A run with SR < 1 that was
    recorded gets ``<folder>/<run id>.png``. Module-level so a process pool can call it."""
    from voronav.agent.navigation import scenario_lattice, with_time_limit

    t0 = time.perf_counter()
    sc = case.scenario()
    sc = with_time_limit(sc, scenario_lattice(sc))  # derived once here: the row says what limit the run had
    folder_path = Path(folder).absolute()
    mcap: Path | None = folder_path / f"{case.run_id}.mcap" if (record or processes) else None
    from voronav.tools.sweep import run_one

    metrics, end, runner, mcap = run_one(sc, case.run_id, mcap, processes=processes)
    n = max(1, int(metrics.get("agents") or case.agents))
    png = ""
    sr = metrics.get("success_rate")
    if mcap is not None and mcap.is_file() and sr is not None and sr < 1:
        png = _picture(mcap, case.run_id)
    row: dict[str, Any] = {"run_id": case.run_id, **metrics, **case.params()}
    row.update({"collided_fraction": (metrics.get("collided") or 0) / n,
                "deadlocked_fraction": (metrics.get("deadlocked") or 0) / n,
                "time_limit": sc.time_limit, "end_reason": end, "runner": runner,
                "mcap": str(mcap) if mcap is not None and mcap.is_file() else "", "png": png,
                "run_wall_s": round(time.perf_counter() - t0, 3), "peak_rss_mb": _peak_rss_mb(),
                "map_file": str(Path(case.map).absolute()), "scen_file": str(Path(case.scen).absolute())})
    return row


def _peak_rss_mb() -> int:
    """The peak resident memory of this process so far, MB: with parallel jobs every run has a process of its
    own (``max_tasks_per_child=1``), so it is that run's peak; run one at a time, the suite's peak so far."""
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def _picture(mcap: Path, run_id: str) -> str:
    """The paths PNG of a recorded run next to its MCAP; "" (and a warning) when it cannot be drawn."""
    from voronav.tools.plots import run_figure

    try:
        return str(run_figure(mcap, mcap.with_suffix(".png")))
    except Exception as exc:  # a picture is a convenience: its failure must not lose the run's row
        print(f"voronav: warning: {run_id}: no picture ({type(exc).__name__}: {exc})", file=sys.stderr)
        return ""


def _run_case_safely(case: MapCase, folder: str, processes: bool, record: bool) -> tuple[dict | None, str]:
    """(row, "") or (None, why the run could not be made): one case's failure does not stop the others."""
    try:
        return run_case(case, folder, processes, record), ""
    except VoronavError as exc:
        return None, str(exc)


def _read_csv(path: Path) -> tuple[list[str], list[dict]]:
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        header = list(reader.fieldnames or [])
        missing = [c for c in ("run_id", *PARAMS) if c not in header]
        if missing:
            raise VoronavError(f"{path}: not a voronav bench maps CSV (missing columns {missing})")
        return header, list(reader)


def read_rows(path: str | Path) -> list[dict]:
    """The rows of a suite CSV (numbers parsed; map, scen and variant kept as text); [] when it does not
    exist."""
    from voronav.tools.sweep import _parse

    path = Path(path)
    if not path.exists():
        return []
    rows = []
    for raw in _read_csv(path)[1]:
        row = {k: _parse(v) for k, v in raw.items()}
        for k in ("run_id", "map", "scen", "variant", "end_reason", "runner", "mcap", "png", "map_file",
                  "scen_file"):
            if k in raw:
                row[k] = raw[k] or ""
        rows.append(row)
    return rows


def _upgrade_header(path: Path) -> None:
    """A CSV written with other columns is rewritten with today's first (no value lost), so appending never
    misaligns rows."""
    from voronav.tools.sweep import _write_rows_atomically

    header, raw = _read_csv(path)
    if header != list(COLUMNS):
        _write_rows_atomically(path, [*COLUMNS, *(c for c in header if c not in COLUMNS)], raw)


def _cost(case: MapCase, sizes: dict[str, float]) -> float:
    """A run's expected length, for longest-first: robots × the map's side."""
    if case.map not in sizes:
        from voronav.world.movingai import load_map_grid

        grid = load_map_grid(case.map)
        sizes[case.map] = math.sqrt(grid.width * grid.height) * case.cell_size
    return case.agents * sizes[case.map]


def run_suite(cases: Sequence[MapCase], out: str | Path, *, jobs: int | None = None, processes: bool = False,
              record: bool = True, progress: bool = True, on_row: Callable[[dict], None] | None = None,
              allow_mixed: bool = False) -> tuple[list[dict], int, list[tuple[str, str]]]:
    """Run every case not already in ``out`` (appending its row as it finishes; MCAP files and pictures in a
    folder named after the CSV), after checking every case to run (:func:`check_cases`: nothing runs when one
    is invalid). Returns (every row of the CSV, runs made now, [(run id, why) for runs that could not be
    made]). ``jobs``: runs at a time (default every core; 1 with ``processes``), longest first."""
    from voronav.tools.progress import make_bar

    out = Path(out)
    ids = [c.run_id for c in cases]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise SuiteError(f"the suite repeats runs {dupes[:3]}")
    rows = read_rows(out)
    done = {r["run_id"] for r in rows}
    todo = [c for c in cases if c.run_id not in done]
    if todo:
        check_resume(out, rows, allow_mixed=allow_mixed, what="bench maps CSV")
    folder = out.with_suffix("")  # MCAP files (and pictures) go in a folder named after the CSV
    jobs = jobs or (1 if processes else (os.cpu_count() or 1))
    parallel = jobs > 1 and len(todo) > 1
    made, failed = 0, []
    pool = None
    if parallel:
        ctx = multiprocessing.get_context("spawn")  # never fork a process that may hold threads
        # a process per run: its peak memory is the run's (and nothing one run leaves behind slows the next)
        pool = ProcessPoolExecutor(max_workers=min(jobs, len(todo)), mp_context=ctx, max_tasks_per_child=1,
                                   initializer=ignore_interrupts)
    try:
        if progress and todo:
            n_maps = len({(c.map, c.cell_size) for c in todo})
            print(f"maps: checking {len(todo)} runs on {n_maps} map(s) before any starts (each map's lattice is "
                  "built once and cached)", file=sys.stderr, flush=True)
        check_cases(todo, pool=pool)
        out.parent.mkdir(parents=True, exist_ok=True)
        if todo and (record or processes):
            folder.mkdir(parents=True, exist_ok=True)
        new_file = not out.exists() or out.stat().st_size == 0
        if not new_file:
            _upgrade_header(out)
        bar = make_bar(len(cases), unit="run", desc="maps", disable=not progress, initial=len(cases) - len(todo))
        with open(out, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
            if new_file:
                writer.writeheader()
                f.flush()

            def keep(case: MapCase, row: dict | None, error: str) -> None:
                nonlocal made
                bar.update(1)  # the count first: a plain progress line may print at either call
                if row is None:
                    failed.append((case.run_id, error))
                    bar.set_postfix_str(f"{case.run_id}: not made")
                else:
                    writer.writerow(row)
                    f.flush()
                    made += 1
                    bar.set_postfix_str(f"{row['run_id']}: SR {row['success_rate']:.2f}, {row['run_wall_s']:.0f} s")
                if on_row is not None:
                    on_row(row if row is not None else {"run_id": case.run_id, "error": error})

            sizes: dict[str, float] = {}
            order = sorted(todo, key=lambda c: -_cost(c, sizes))  # longest first keeps every worker busy to the end
            if pool is None:
                run_in_turn(((c, _run_case_safely, (c, str(folder), processes, record)) for c in order),
                            lambda case, got: keep(case, *got))
            else:
                collect_runs(pool, ((c, _run_case_safely, (c, str(folder), processes, record)) for c in order),
                             lambda case, got: keep(case, *got))
        bar.close()
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    return read_rows(out), made, failed


# ----------------------------------------------------------------------------------------------------- summary
def _mean(values: Iterable) -> float | None:
    vals = [float(v) for v in values if v is not None and v != "" and not isinstance(v, str)]
    vals = [v for v in vals if math.isfinite(v)]
    return sum(vals) / len(vals) if vals else None


def _frac(row: dict, key: str) -> float | None:
    n, v = row.get("agents"), row.get(key)
    if v is None or v == "" or not n:
        return None
    return float(v) / float(n)


def summarize_maps(rows: Sequence[dict]) -> list[dict]:
    """One dict per map × cell size × k × variant, ordered by map, k and variant (the ablation order): the
    number of runs (scen files), and the means over them of SR, the collided, robot contact, obstacle contact and
    deadlocked fractions of the k robots, makespan, path length and wall time per run; ``path_ratio`` is the mean
    path length over the mean path length of ``independent`` on the same map × k (None when it was not run)."""
    from voronav.tools.sweep import VARIANT_ORDER

    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((str(r["map"]), float(r["cell_size"] or DEFAULT_CELL_SIZE), int(r["agents"]),
                           str(r["variant"])), []).append(r)
    out = []
    for (m, cell, k, v), rs in groups.items():
        out.append({"map": m, "cell_size": cell, "agents": k, "variant": v, "runs": len(rs),
                    "scens": sorted({str(r["scen"]) for r in rs}),
                    "success_rate": _mean(r.get("success_rate") for r in rs),
                    "collided": _mean(_frac(r, "collided") for r in rs),
                    "robot_contact": _mean(_frac(r, "robot_contact") for r in rs),
                    "obstacle_contact": _mean(_frac(r, "obstacle_contact") for r in rs),
                    "deadlocked": _mean(_frac(r, "deadlocked") for r in rs),
                    "makespan": _mean(r.get("makespan") for r in rs),
                    "path_length": _mean(r.get("path_length") for r in rs),
                    "wall_s": _mean(r.get("run_wall_s") for r in rs),
                    "peak_mb": max((float(r["peak_rss_mb"]) for r in rs if r.get("peak_rss_mb") not in (None, "")),
                                   default=None)})
    base = {(s["map"], s["cell_size"], s["agents"]): s["path_length"] for s in out if s["variant"] == BASELINE}
    for s in out:
        b = base.get((s["map"], s["cell_size"], s["agents"]))
        s["path_ratio"] = s["path_length"] / b if b and s["path_length"] is not None else None

    def rank(s: dict) -> tuple:
        v = s["variant"]
        return (s["map"], s["cell_size"], s["agents"], VARIANT_ORDER.index(v) if v in VARIANT_ORDER else 99, v)
    return sorted(out, key=rank)


SUMMARY_HEADER = ("map", "k", "variant", "runs", "SR", "collided", "robot", "obstacle", "deadlocked", "makespan s",
                  "path ratio", "wall s", "peak MB")


def _f(v: float | None, fmt: str) -> str:
    return "–" if v is None else format(v, fmt)


def markdown_summary(rows: Sequence[dict], *, title: str | None = None, base: str | Path | None = None) -> str:
    """The suite's Markdown: one table row per map × k × variant (:func:`summarize_maps`), a line on what the
    columns mean, and every failed run (SR < 1) with its picture, or why it has none. Picture paths are
    relative to ``base`` (the folder the Markdown file is in) when given."""
    if not rows:
        raise VoronavError("bench maps: no runs to summarize")
    summary = summarize_maps(rows)
    maps = sorted({s["map"] for s in summary})
    ks = sorted({s["agents"] for s in summary})
    variants = [s["variant"] for s in summary]
    variants = list(dict.fromkeys(variants))
    scens = sorted({str(r["scen"]) for r in rows})
    head = title or "MovingAI benchmark suite"
    lines = [f"## {head}", "",
             f"{len(rows)} runs: {len(maps)} map(s) × k ∈ {{{', '.join(map(str, ks))}}} × "
             f"{', '.join(variants)} × scen files {', '.join(scens)}.", "",
             "| " + " | ".join(SUMMARY_HEADER) + " |",
             "|---|---:|---|---:|" + "---:|" * (len(SUMMARY_HEADER) - 4)]
    for s in summary:
        name = s["map"] if s["cell_size"] == DEFAULT_CELL_SIZE else f"{s['map']} ({s['cell_size']:g} m)"
        lines.append("| " + " | ".join([
            name, str(s["agents"]), s["variant"], str(s["runs"]), _f(s["success_rate"], ".2f"),
            _f(s["collided"], ".2f"), _f(s["robot_contact"], ".2f"), _f(s["obstacle_contact"], ".2f"),
            _f(s["deadlocked"], ".2f"), _f(s["makespan"], ".1f"), _f(s["path_ratio"], ".2f"),
            _f(s["wall_s"], ".1f"), _f(s["peak_mb"], ".0f")]) + " |")
    lines += ["", "SR, collided, robot, obstacle, deadlocked: fractions of the k robots (robot / obstacle: robots "
              "that touched another robot / an obstacle; a robot can count in both), mean over the runs (scen "
              "files). makespan: the last arrival, s. path ratio: mean path length over `independent`'s on the "
              "same map and k (– when it was not run). wall s: per run, lattice loading included. peak MB: the largest "
              "resident memory of one run's process (all k robots in one process)."]
    lines += ["", f"Made by {describe_versions(rows)} (`world/provenance.py`)."]
    lines += _perturbed_spread(rows)
    failed = [r for r in rows if _failed(r)]
    order = {(s["map"], s["agents"], s["variant"]): i for i, s in enumerate(summary)}
    failed.sort(key=lambda r: (order.get((str(r["map"]), int(r["agents"]), str(r["variant"])), 0), str(r["scen"])))
    lines += ["", f"### Failed runs (SR < 1): {len(failed)} of {len(rows)}", ""]
    for r in failed:
        collided = int(r.get("collided") or 0)
        what = (f"SR {float(r['success_rate']):.2f}, collided {collided} (robot {int(r.get('robot_contact') or 0)}, "
                f"obstacle {int(r.get('obstacle_contact') or 0)}), deadlocked {int(r.get('deadlocked') or 0)} "
                f"of {r['agents']}; {r.get('end_reason') or '?'}")
        lines.append(f"- `{r['run_id']}`: {what}; {_picture_note(r, base)}")
    if not failed:
        lines.append("none")
    return "\n".join(lines)


def _perturbed_spread(rows: Sequence[dict]) -> list[str]:
    """With runs whose starts were moved (``--perturb``): each case's SR as given and over every run of it, per
    variant, so a difference between variants can be read against how far one case swings on its own."""
    moved = [r for r in rows if (r.get("perturb") or 0) > 0]
    if not moved:
        return []
    cases: dict[tuple, dict[str, list[tuple[int, float]]]] = {}
    for r in rows:
        if r.get("success_rate") in (None, ""):
            continue
        key = (str(r["map"]), int(r["agents"]), str(r["scen"]))
        cases.setdefault(key, {}).setdefault(str(r["variant"]), []).append(
            (int(r.get("perturb") or 0), float(r["success_rate"])))
    by = sorted({float(r["perturb_by"]) for r in moved})
    variants = list(dict.fromkeys(str(r["variant"]) for r in rows))
    out = ["", "### How far a case swings with its starts", "",
           f"Each case's SR with the scen file's starts, then the mean and range over all its runs (the starts also "
           f"moved by up to {', '.join(f'{b:g}' for b in by)} m, `--perturb`; the same moves for every variant).", "",
           "| map | k | scen | " + " | ".join(variants) + " |", "|---|---:|---|" + "---|" * len(variants)]
    for (m, k, scen), per in sorted(cases.items()):
        cells = []
        for v in variants:
            runs = sorted(per.get(v, []))
            if not runs:
                cells.append("–")
                continue
            srs = [sr for _, sr in runs]
            given = next((f"{sr:.2f}" for p, sr in runs if p == 0), "–")
            cells.append(f"{given}; {sum(srs) / len(srs):.2f} ({min(srs):.2f}–{max(srs):.2f}, {len(srs)} runs)")
        out.append(f"| {m} | {k} | {scen} | " + " | ".join(cells) + " |")
    return out


def _failed(row: dict) -> bool:
    """SR < 1 (a run without an SR, which has no robots, is not a failure)."""
    sr = row.get("success_rate")
    return isinstance(sr, (int, float)) and sr < 1


def _picture_note(row: dict, base: str | Path | None) -> str:
    png, mcap = row.get("png") or "", row.get("mcap") or ""
    if png and Path(png).is_file():
        shown = os.path.relpath(png, base) if base is not None else png
        return f"picture [{Path(shown).name}]({shown})"
    if not mcap:
        return "no picture (the run was not recorded: --no-mcap)"
    if png:
        return f"no picture (missing: {png})"
    return f"no picture (it could not be drawn; try `voronav plot {mcap}`)"


# --------------------------------------------------------------------------------------------------------- CLI
def _csv_of(conv: Callable[[str], Any], what: str):
    return csv_list(conv, what)


def _whole_at_least_0(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 0, got {text!r}")
    return value


def _whole_at_least_1(text: str) -> int:
    v = int(text)
    if v < 1:
        raise ValueError(text)
    return v


def _variant(text: str) -> str:
    if text not in VARIANTS:
        raise argparse.ArgumentTypeError(f"unknown variant {text!r}{_suggest(text, VARIANTS)}; known: "
                                         f"{', '.join(VARIANTS)}")
    return text


def _variants(text: str) -> list[str]:
    vals = [_variant(v.strip()) for v in text.split(",") if v.strip()]
    if not vals:
        raise argparse.ArgumentTypeError(f"no variants in {text!r}")
    return vals


def _jobs(text: str) -> int:
    try:
        return _whole_at_least_1(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None


def _metres(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text!r}")
    return v


def add_maps_parser(bench_subparsers) -> argparse.ArgumentParser:
    """Add ``maps`` to the ``voronav bench`` subcommands (``set_defaults(func=cmd_bench_maps)``)."""
    p = bench_subparsers.add_parser(
        "maps", help="a benchmark suite over MovingAI maps: resumable CSV, Markdown summary, pictures of failures",
        description="Run every map x scen file x k x variant of a suite (default: the packaged MovingAI maps,\n"
                    f"k = {','.join(map(str, DEFAULT_AGENTS))}, variants {','.join(DEFAULT_VARIANTS)}, scen files "
                    "random-1,2,3), in-process and in parallel. Each run is\nappended to the CSV as it finishes "
                    "(an interrupted suite resumes); the Markdown summary is printed\nand written next to it. "
                    "See docs/benchmarks.md.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--maps", metavar="DIR", help="a folder of .map files with <map>-random-N.scen files beside "
                     "them (default: the packaged maps, world/data/movingai)")
    src.add_argument("--suite", metavar="SUITE.toml", help="a suite TOML: its maps, scen files, k values, "
                     "variants and cell sizes (see docs/benchmarks.md)")
    p.add_argument("--only", type=_csv_of(str, "map names"), metavar="NAME,NAME",
                   help="only these maps, by file stem (e.g. room-32-32-4,empty-32-32)")
    p.add_argument("--agents", type=_csv_of(_whole_at_least_1, "whole numbers >= 1"), metavar="K,K",
                   help=f"k values: the first k start/goal pairs of each scen file (default "
                        f"{','.join(map(str, DEFAULT_AGENTS))}; with --suite: replaces the suite's)")
    p.add_argument("--variants", type=_variants, metavar="V,V",
                   help=f"variants (default {','.join(DEFAULT_VARIANTS)}; known: {', '.join(VARIANTS)}; with "
                        "--suite: replaces the suite's)")
    p.add_argument("--scens", type=_csv_of(_whole_at_least_1, "whole numbers >= 1"), metavar="N,N",
                   help=f"which <map>-random-N.scen files (default {','.join(map(str, DEFAULT_SCENS))}; with "
                        "--suite: replaces the suite's scen files)")
    p.add_argument("--cell-size", type=_metres, metavar="M", help=f"metres per map cell with --maps (default "
                   f"{DEFAULT_CELL_SIZE:g}; a suite TOML sets its own)")
    p.add_argument("--perturb", type=_whole_at_least_0, default=0, metavar="N",
                   help="also run each case N more times with every start moved by up to --perturb-by (seeds "
                        "1..N, the same moves for every variant): how far a case's result swings with its starts "
                        "(default 0)")
    p.add_argument("--perturb-by", type=_metres, default=DEFAULT_PERTURB_BY, metavar="M",
                   help=f"with --perturb: the largest move of a start along each axis, m (default "
                        f"{DEFAULT_PERTURB_BY:g}; at most 0.5)")
    p.add_argument("--jobs", type=_jobs, metavar="N", help="runs at a time (default: every core; 1 with --processes)")
    p.add_argument("--processes", action="store_true", help="run each case as a fleet of processes over Zenoh "
                   "(one process per robot; always recorded)")
    p.add_argument("--no-mcap", action="store_true", help="do not record the in-process runs (then a failed run "
                   "has no picture)")
    p.add_argument("-o", "--output", default=DEFAULT_OUTPUT, metavar="CSV",
                   help=f"the CSV (appended; resumes); recordings and pictures go in a folder of the same name, "
                        f"the Markdown summary next to it as .md (default {DEFAULT_OUTPUT})")
    p.add_argument("--allow-mixed", action="store_true", help="add rows to a CSV whose rows came from other code "
                   "(default: refuse, naming how many; each row records the code that made it)")
    p.add_argument("--summary-only", action="store_true", help="run nothing: print the Markdown summary of the "
                   "CSV's runs (those of --only/--agents/--variants/--scens when given)")
    p.add_argument("--quiet", action="store_true", help="no progress bar and no line per run (the summary and "
                   "totals still print)")
    p.add_argument("--json", action="store_true", help="also print one JSON object on the last line")
    p.set_defaults(func=cmd_bench_maps)
    return p


def suite_cases(args: argparse.Namespace) -> tuple[str, list[MapCase]]:
    """The suite's (title, cases) from ``voronav bench maps`` options."""
    if args.suite:
        if getattr(args, "cell_size", None) is not None:
            raise SuiteError("--cell-size is for --maps; a suite TOML sets cell_size itself", source=args.suite)
        title, maps = load_suite(args.suite, only=args.only)
        return title, expand_suite(maps, agents=args.agents, variants=args.variants, scens=args.scens,
                                   perturb=args.perturb, perturb_by=args.perturb_by)
    folder = Path(args.maps) if args.maps else packaged_maps()
    maps = suite_from_folder(folder, scens=args.scens or DEFAULT_SCENS, only=args.only,
                             agents=args.agents or DEFAULT_AGENTS, variants=args.variants or DEFAULT_VARIANTS,
                             cell_size=args.cell_size or DEFAULT_CELL_SIZE)
    title = "MovingAI benchmark suite" if not args.maps else f"MovingAI benchmark suite: {folder.name}"
    return title, expand_suite(maps, perturb=args.perturb, perturb_by=args.perturb_by)


def _selected(rows: list[dict], args: argparse.Namespace) -> list[dict]:
    keep = rows
    if args.only:
        keep = [r for r in keep if str(r["map"]) in args.only]
    if args.agents:
        keep = [r for r in keep if int(r["agents"]) in args.agents]
    if args.variants:
        keep = [r for r in keep if str(r["variant"]) in args.variants]
    if args.scens:
        keep = [r for r in keep if str(r["scen"]) in {f"r{i}" for i in args.scens}]
    return keep


def cmd_bench_maps(args: argparse.Namespace) -> int:
    """``voronav bench maps``: run the suite (or, with ``--summary-only``, read its CSV), print the Markdown
    summary and write it next to the CSV; 0 when every run was made, RunNotMadeError (exit 3) naming those that
    were not (the others' rows are kept; running again retries them)."""
    import json

    out = Path(args.output)
    md = out.with_suffix(".md")
    if args.summary_only:
        if not out.is_file():
            raise VoronavError(f"{out}: no such bench maps CSV")
        rows = _selected(read_rows(out), args)
        if not rows:
            raise VoronavError(f"{out}: no runs match the options")
        print(markdown_summary(rows, base=md.parent))
        if args.json:
            print(json.dumps({"csv": str(out), "runs": len(rows),
                              "failed": [r["run_id"] for r in rows if _failed(r)]}))
        return 0
    title, cases = suite_cases(args)
    t0 = time.perf_counter()

    def say(row: dict) -> None:
        from tqdm import tqdm

        if "error" in row:
            msg = f"  {row['run_id']}: NOT MADE: {row['error']}"
        else:
            msg = (f"  {row['run_id']}: SR {row['success_rate']:.2f} (collided {row['collided']}, deadlocked "
                   f"{row['deadlocked']}), makespan {_f(row.get('makespan'), '.1f')} s, "
                   f"{row['run_wall_s']:.1f} s wall")
        tqdm.write(msg, file=sys.stdout)

    rows, made, failed = run_suite(cases, out, jobs=args.jobs, processes=args.processes, record=not args.no_mcap,
                                   progress=not args.quiet, on_row=None if args.quiet else say,
                                   allow_mixed=args.allow_mixed)
    wall = time.perf_counter() - t0
    wanted = {c.run_id for c in cases}
    rows = [r for r in rows if r["run_id"] in wanted]
    text = markdown_summary(rows, title=title, base=md.parent) if rows else "no runs were made"
    if rows:
        md.write_text(text + "\n")
    print(text)
    run_time = sum(float(r["run_wall_s"] or 0) for r in rows)
    print(f"\n{len(cases)} runs in the suite, {made} made now ({len(cases) - made - len(failed)} already in {out}"
          f"{f', {len(failed)} not made' if failed else ''}); suite wall time {wall:.1f} s (run time of its rows "
          f"{run_time:.1f} s)\nwrote {out}" + (f"\nwrote {md}" if rows else ""))
    if args.json:
        print(json.dumps({"csv": str(out), "markdown": str(md) if rows else None, "runs": len(cases), "made": made,
                          "not_made": [i for i, _ in failed],
                          "failed": [r["run_id"] for r in rows if _failed(r)],
                          "wall_s": round(wall, 3)}))
    if failed:
        raise RunNotMadeError(f"{len(failed)} run(s) could not be made (run again to retry them): "
                              + "; ".join(f"{i}: {e}" for i, e in failed[:3]) + (" ..." if len(failed) > 3 else ""))
    return 0


__all__ = ["COLUMNS", "PARAMS", "MapCase", "SuiteError", "SuiteMap", "add_maps_parser", "check_cases",
           "cmd_bench_maps", "expand_suite", "load_suite", "markdown_summary", "packaged_maps", "read_rows",
           "run_case", "run_suite", "scen_tag", "suite_cases", "suite_from_folder", "summarize_maps"]
