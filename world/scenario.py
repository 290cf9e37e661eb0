"""Scenarios: a map, the robot model, planner and channel settings, and the agents' starts and goals.

A scenario is either a built-in name (``"env1"``, ``"env2"``: the map from ``world.environments.builtin_map``,
the agents in two swapping rows from ``world.environments.rows_agents``) or a TOML file. Everything is
validated on load; every problem is a :class:`~world.errors.ScenarioError` whose message names the file, the
dotted key (for example ``agents.list[3].start`` or ``robot.radius``) and what is wrong.

TOML layout. Only ``[map]`` and ``[agents]`` are required; every other key is optional, default shown::

    name = "my-scenario"      # default: the file stem
    seed = 0                  # integer >= 0
    time_limit = 300.0        # simulated seconds, > 0; unset: 3 x the longest independent travel time + 60 s
    dt = 0.1                  # simulation step, seconds, > 0 and <= time_limit
    goal_tolerance = 0.3      # metres, > 0
    # source = "..."          # written by scenario_to_dict to record the origin; ignored on load

    [map]                     # exactly one of builtin / bounds / movingai:
    builtin = "env1"          # "env1" | "env2" | "warehouse"
    # bounds = [xmin, ymin, xmax, ymax]
    # obstacles = [[[x, y], [x, y], [x, y]], ...]   # with bounds, optional: simple polygons, or tables
    #                           {exterior = [[x, y], ...], holes = [[[x, y], ...], ...]}
    # name = "my-map"                               # with bounds, optional; default: the scenario name
    # movingai = "maps/arena.map"                   # MovingAI .map, path relative to the TOML file
    # cell_size = 1.0                               # with movingai: metres per map cell

    [robot]                   # disc robot with unicycle kinematics
    radius = 0.3              # m
    v_max = 1.0               # m/s
    omega_max = 2.0           # rad/s
    a_max = 1.0               # linear acceleration, m/s^2
    alpha_max = 4.0           # angular acceleration, rad/s^2
    sensing_radius = 6.0      # m
    turning_radius = 0.5      # minimum turning radius of the lattice primitives, m

    [planner]
    resolution = 0.25         # lattice resolution, m
    margin = 0.05             # clearance over robot.radius required along lattice edges, m (>= 0)
    reverse = false           # allow reverse primitives
    k_c = 1.0                 # congestion weights, >= 0
    k_g = 2.0
    k_n = 1.0
    replan_period = 0.5       # s
    variant = "full"          # "independent" | "bvc" | "bvc-lag" | "congestion" | "full" | "orca"

    [channel.beacons]         # robot-to-robot state beacons
    delay_ms = 0.0            # >= 0
    jitter_ms = 0.0           # >= 0
    loss = 0.0                # probability in [0, 1]
    [channel.reservation]     # corridor-reservation traffic; same keys

    [agents]                  # exactly one of generator / list / scen:
    generator = "rows"        # two groups in rows at the top and bottom of the map that swap sides
    count = 20                # with generator (default environments.DEFAULT_AGENTS) or scen (default: all)
    spacing = 4.0             # with generator, m (default environments.DEFAULT_SPACING)
    # list = [{start = [x, y, theta], goal = [x, y, theta]}, ...]
    #     theta is optional, default: the heading from start to goal; an optional integer ``id`` per
    #     entry defaults to the entry's index
    # scen = "maps/arena.scen"
    #     MovingAI .scen, path relative to the TOML file; needs map.movingai; the first ``count`` entries,
    #     start and goal at their cell centres, heading from start to goal

Checks: unknown keys (with a close-match suggestion), types (integers are accepted for numbers, booleans are
not), ranges, starts and goals inside the bounds with the robot disk clear of obstacles, no two start disks
and no two goal disks overlapping. ``voronav.agent.navigation.check_reachable`` adds the planner's reachability
test.
"""

from __future__ import annotations

import copy
import difflib
import math
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from shapely.geometry import Polygon

from voronav.world import environments
from voronav.world.errors import ScenarioError
from voronav.world.geometry import WorldMap, polygon_from_coords
from voronav.world.messages import Variant

VARIANTS: tuple[str, ...] = tuple(v.value for v in Variant)  # see Variant
AGENT_SOURCES: tuple[str, ...] = ("generator", "list", "scen")
GENERATORS: tuple[str, ...] = ("rows",)
DEFAULT_CELL_SIZE = 1.0
BUILTIN_PREFIX = "builtin:"
BUILTIN_TIME_LIMIT = 300.0  # s, the built-in environments' limit (a scenario file without one derives its own)

_TOP_KEYS = ("name", "source", "seed", "time_limit", "dt", "goal_tolerance",
             "map", "robot", "planner", "channel", "agents")
_MAP_KEYS = ("builtin", "bounds", "obstacles", "name", "movingai", "cell_size")
_MAP_MODE_KEYS: dict[str, tuple[str, ...]] = {
    "builtin": ("builtin",),
    "bounds": ("bounds", "obstacles", "name"),
    "movingai": ("movingai", "cell_size"),
}
_AGENT_KEYS = ("generator", "list", "scen", "count", "spacing")
_AGENT_MODE_KEYS: dict[str, tuple[str, ...]] = {
    "generator": ("generator", "count", "spacing"),
    "list": ("list",),
    "scen": ("scen", "count"),
}
_AGENT_ENTRY_KEYS = ("id", "start", "goal")
_CHANNEL_KEYS = ("beacons", "reservation")


# ============================================================================================ field rules
def _spec(default: Any, kind: str, rule: str | None = None, choices: tuple[str, ...] | None = None) -> Any:
    """A dataclass field with a validation rule.

    ``kind`` is 'number', 'bool' or 'str'; ``rule`` (numbers) is 'positive', 'nonneg' or 'prob';
    ``choices`` (strings) lists the allowed values.
    """
    return field(default=default, metadata={"kind": kind, "rule": rule, "choices": choices})


def _type_name(value: Any) -> str:
    return type(value).__name__


def _suggest(word: str, options: Sequence[str]) -> str:
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _number(value: Any, key: str, source: str | None) -> float:
    """``value`` as a finite float; ints are accepted, bools and everything else are not."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ScenarioError(f"expected a number, got {_type_name(value)}", source=source, key=key)
    out = float(value)
    if not math.isfinite(out):
        raise ScenarioError(f"expected a finite number, got {value!r}", source=source, key=key)
    return out


def _integer(value: Any, key: str, source: str | None, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ScenarioError(f"expected an integer, got {_type_name(value)}", source=source, key=key)
    out = int(value)
    if minimum is not None and out < minimum:
        raise ScenarioError(f"must be >= {minimum}, got {out}", source=source, key=key)
    return out


def _is_list(value: Any) -> bool:
    """True for a list-like TOML value (a sequence that is not a string)."""
    return isinstance(value, Sequence) and not isinstance(value, (str, bytes))


def _string(value: Any, key: str, source: str | None) -> str:
    if not isinstance(value, str):
        raise ScenarioError(f"expected a string, got {_type_name(value)}", source=source, key=key)
    return value


def _table(value: Any, key: str, source: str | None) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ScenarioError(f"expected a table, got {_type_name(value)}", source=source, key=key)
    return dict(value)


def _check_keys(table: Mapping[str, Any], allowed: Sequence[str], prefix: str, source: str | None) -> None:
    for k in table:
        if k not in allowed:
            key = f"{prefix}.{k}" if prefix else str(k)
            raise ScenarioError(f"unknown key {str(k)!r}{_suggest(str(k), allowed)}; "
                                f"allowed: {', '.join(allowed)}", source=source, key=key)


def _check_rule(value: float, rule: str | None, key: str, source: str | None) -> None:
    if rule == "positive" and not value > 0:
        raise ScenarioError(f"must be > 0, got {value:g}", source=source, key=key)
    if rule == "nonneg" and not value >= 0:
        raise ScenarioError(f"must be >= 0, got {value:g}", source=source, key=key)
    if rule == "prob" and not 0.0 <= value <= 1.0:
        raise ScenarioError(f"must be a probability in [0, 1], got {value:g}", source=source, key=key)


def _validate_spec_values(cls: type, values: Mapping[str, Any], prefix: str,
                          source: str | None) -> dict[str, Any]:
    """Type- and range-check the values of a spec dataclass; return them coerced (ints to floats)."""
    out: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in values:
            continue
        value = values[f.name]
        key = f"{prefix}.{f.name}"
        kind = f.metadata.get("kind")
        if kind == "number":
            num = _number(value, key, source)
            _check_rule(num, f.metadata.get("rule"), key, source)
            out[f.name] = num
        elif kind == "bool":
            if not isinstance(value, bool):
                raise ScenarioError(f"expected a boolean (true/false), got {_type_name(value)}",
                                    source=source, key=key)
            out[f.name] = value
        elif kind == "str":
            text = _string(value, key, source)
            choices = f.metadata.get("choices")
            if choices and text not in choices:
                raise ScenarioError(f"must be one of {', '.join(repr(c) for c in choices)}, got {text!r}"
                                    f"{_suggest(text, choices)}", source=source, key=key)
            out[f.name] = text
        else:
            out[f.name] = value
    return out


def _post_init_spec(obj: Any, prefix: str) -> None:
    values = {f.name: getattr(obj, f.name) for f in fields(obj)}
    for name, value in _validate_spec_values(type(obj), values, prefix, None).items():
        object.__setattr__(obj, name, value)


def _build_spec(cls: type, raw: Any, prefix: str, source: str | None) -> Any:
    """Construct spec dataclass ``cls`` from TOML table ``raw``; errors name ``source`` and ``prefix.key``."""
    table = _table(raw, prefix, source)
    _check_keys(table, [f.name for f in fields(cls)], prefix, source)
    return cls(**_validate_spec_values(cls, table, prefix, source))


def _spec_to_dict(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in fields(obj)}


# ============================================================================================ dataclasses
@dataclass(frozen=True)
class RobotSpec:
    """The disc robot: size, velocity and acceleration limits, sensing range, lattice turning radius."""

    radius: float = _spec(0.3, "number", "positive")
    v_max: float = _spec(1.0, "number", "positive")
    omega_max: float = _spec(2.0, "number", "positive")
    a_max: float = _spec(1.0, "number", "positive")
    alpha_max: float = _spec(4.0, "number", "positive")
    sensing_radius: float = _spec(6.0, "number", "positive")
    turning_radius: float = _spec(0.5, "number", "positive")

    def __post_init__(self) -> None:
        _post_init_spec(self, "robot")


@dataclass(frozen=True)
class PlannerSpec:
    """Lattice planner and replanning settings; ``variant`` selects which parts of the method are active."""

    resolution: float = _spec(0.25, "number", "positive")
    margin: float = _spec(0.05, "number", "nonneg")
    reverse: bool = _spec(False, "bool")
    k_c: float = _spec(1.0, "number", "nonneg")
    k_g: float = _spec(2.0, "number", "nonneg")
    k_n: float = _spec(1.0, "number", "nonneg")
    replan_period: float = _spec(0.5, "number", "positive")
    variant: str = _spec("full", "str", choices=VARIANTS)

    def __post_init__(self) -> None:
        _post_init_spec(self, "planner")


@dataclass(frozen=True)
class ChannelSpec:
    """One simulated message channel: fixed delay plus uniform jitter (milliseconds) and loss probability."""

    delay_ms: float = _spec(0.0, "number", "nonneg")
    jitter_ms: float = _spec(0.0, "number", "nonneg")
    loss: float = _spec(0.0, "number", "prob")

    def __post_init__(self) -> None:
        _post_init_spec(self, "channel")


@dataclass(frozen=True)
class ChannelModel:
    """The two channels: robot-to-robot state beacons and corridor-reservation traffic."""

    beacons: ChannelSpec = field(default_factory=ChannelSpec)
    reservation: ChannelSpec = field(default_factory=ChannelSpec)

    def __post_init__(self) -> None:
        for name in ("beacons", "reservation"):
            if not isinstance(getattr(self, name), ChannelSpec):
                raise ScenarioError(f"expected a ChannelSpec, got {_type_name(getattr(self, name))}",
                                    key=f"channel.{name}")


def _pose(value: Any, key: str, source: str | None,
          default_theta: float | None = None) -> tuple[float, float, float]:
    """A pose (x, y, theta) from a 3-sequence, or a 2-sequence when ``default_theta`` is given."""
    if not _is_list(value):
        raise ScenarioError(f"expected a list [x, y, theta], got {_type_name(value)}", source=source, key=key)
    allowed = (2, 3) if default_theta is not None else (3,)
    if len(value) not in allowed:
        want = "[x, y] or [x, y, theta]" if default_theta is not None else "[x, y, theta]"
        raise ScenarioError(f"expected {want}, got {len(value)} values", source=source, key=key)
    nums = [_number(v, f"{key}[{k}]", source) for k, v in enumerate(value)]
    theta = nums[2] if len(nums) == 3 else float(default_theta)  # type: ignore[arg-type]
    return (nums[0], nums[1], theta)


@dataclass(frozen=True)
class AgentSpec:
    """One robot: integer id, start pose and goal pose (x, y, theta), metres and radians."""

    id: int
    start: tuple[float, float, float]
    goal: tuple[float, float, float]

    def __post_init__(self) -> None:
        _integer(self.id, "agent.id", None, minimum=0)
        object.__setattr__(self, "id", int(self.id))
        object.__setattr__(self, "start", _pose(self.start, "agent.start", None))
        object.__setattr__(self, "goal", _pose(self.goal, "agent.goal", None))


@dataclass(frozen=True)
class Scenario:
    """A complete, validated scenario. ``source`` is the TOML path or ``builtin:<name>``."""

    name: str
    source: str
    world: WorldMap
    robot: RobotSpec
    planner: PlannerSpec
    channel: ChannelModel
    agents: tuple[AgentSpec, ...]
    seed: int = 0
    time_limit: float | None = None  # s; None: derived from the robots' independent travel times when run
    dt: float = 0.1
    goal_tolerance: float = 0.3

    def __post_init__(self) -> None:
        src = self.source if isinstance(self.source, str) else None
        _string(self.source, "source", None)
        if not _string(self.name, "name", src):
            raise ScenarioError("must not be empty", source=src, key="name")
        for name, cls in (("world", WorldMap), ("robot", RobotSpec), ("planner", PlannerSpec),
                          ("channel", ChannelModel)):
            if not isinstance(getattr(self, name), cls):
                raise ScenarioError(f"expected a {cls.__name__}, got {_type_name(getattr(self, name))}",
                                    source=src, key=name)
        object.__setattr__(self, "seed", _integer(self.seed, "seed", src, minimum=0))
        for name in ("time_limit", "dt", "goal_tolerance"):
            if name == "time_limit" and self.time_limit is None:
                continue
            value = _number(getattr(self, name), name, src)
            _check_rule(value, "positive", name, src)
            object.__setattr__(self, name, value)
        if self.time_limit is not None and self.dt > self.time_limit:
            raise ScenarioError(f"dt ({self.dt:g} s) exceeds time_limit ({self.time_limit:g} s)",
                                source=src, key="dt")
        agents = tuple(self.agents)
        if not agents:
            raise ScenarioError("a scenario needs at least one agent", source=src, key="agents")
        for k, agent in enumerate(agents):
            if not isinstance(agent, AgentSpec):
                raise ScenarioError(f"expected an AgentSpec, got {_type_name(agent)}", source=src,
                                    key=f"agents[{k}]")
        object.__setattr__(self, "agents", agents)
        _check_agents(self.world, self.robot.radius, agents, source=src, key_of=lambda k: f"agents[{k}]")

    @property
    def num_agents(self) -> int:
        """How many agents the scenario has."""
        return len(self.agents)


# ============================================================================================ agent checks
def _fmt_xy(x: float, y: float) -> str:
    return f"({x:g}, {y:g})"


def _check_agents(world: WorldMap, radius: float, agents: Sequence[AgentSpec], *, source: str | None,
                  key_of: Callable[[int], str]) -> None:
    """Unique ids; starts and goals inside the bounds and collision-free; no start (goal) disks overlap."""
    seen: dict[int, int] = {}
    for k, agent in enumerate(agents):
        if agent.id in seen:
            raise ScenarioError(f"duplicate agent id {agent.id} (also used by {key_of(seen[agent.id])})",
                                source=source, key=f"{key_of(k)}.id")
        seen[agent.id] = k
    xmin, ymin, xmax, ymax = world.bounds
    for which in ("start", "goal"):
        pts = np.array([getattr(a, which)[:2] for a in agents], dtype=np.float64).reshape(-1, 2)
        inside = world.inside_bounds(pts[:, 0], pts[:, 1])
        clearance = world.distance_to_obstacles(pts[:, 0], pts[:, 1])
        for k, agent in enumerate(agents):
            x, y = pts[k]
            key = f"{key_of(k)}.{which}"
            if not inside[k]:
                raise ScenarioError(f"agent {agent.id}: {which} {_fmt_xy(x, y)} is outside the map bounds "
                                    f"({xmin:g}, {ymin:g}, {xmax:g}, {ymax:g})", source=source, key=key)
            if clearance[k] < radius:
                raise ScenarioError(f"agent {agent.id}: {which} {_fmt_xy(x, y)} is in collision: the robot "
                                    f"disk (radius {radius:g}) is {clearance[k]:.3g} m from an obstacle or "
                                    f"the map edge", source=source, key=key)
        if len(agents) > 1:
            diff = pts[:, None, :] - pts[None, :, :]
            dist = np.hypot(diff[..., 0], diff[..., 1])
            close = np.argwhere(np.triu(dist < 2.0 * radius, k=1))
            if close.size:
                i, j = (int(v) for v in close[0])
                a, b = agents[i], agents[j]
                what = "overlapping starts" if which == "start" else "duplicate goals"
                raise ScenarioError(
                    f"{what}: agent {b.id} {which} {_fmt_xy(*pts[j])} and agent {a.id} ({key_of(i)}) {which} "
                    f"{_fmt_xy(*pts[i])} are {dist[i, j]:.3g} m apart, need at least {2 * radius:g} "
                    f"(2 x robot.radius)", source=source, key=f"{key_of(j)}.{which}")


# ============================================================================================ parsing
def _resolve_file(raw: Any, key: str, base_dir: Path | None, source: str | None, what: str) -> Path:
    text = _string(raw, key, source)
    if not text:
        raise ScenarioError("must not be empty", source=source, key=key)
    path = Path(text)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    if not path.is_file():
        raise ScenarioError(f"{what} not found: {path}", source=source, key=key)
    return path


def _exactly_one(table: Mapping[str, Any], modes: Mapping[str, tuple[str, ...]], prefix: str,
                 source: str | None) -> str:
    """The one mode key present in ``table``; ScenarioError if none, several, or another mode's key is set."""
    present = [m for m in modes if m in table]
    if len(present) != 1:
        options = " | ".join(f"{prefix}.{m}" for m in modes)
        got = f"got {', '.join(present)}" if present else "got none"
        raise ScenarioError(f"exactly one of {options} is required, {got}", source=source, key=prefix)
    mode = present[0]
    for k in table:
        if k not in modes[mode]:
            raise ScenarioError(f"{prefix}.{k} does not apply with {prefix}.{mode}", source=source,
                                key=f"{prefix}.{k}")
    return mode


def _ring(raw: Any, key: str, source: str | None) -> list[tuple[float, float]]:
    if not _is_list(raw):
        raise ScenarioError(f"expected a list of [x, y] points, got {_type_name(raw)}", source=source,
                            key=key)
    pts: list[tuple[float, float]] = []
    for k, p in enumerate(raw):
        if not _is_list(p) or len(p) != 2:
            raise ScenarioError(f"vertex {k}: expected an [x, y] pair, got {p!r}", source=source, key=key)
        pts.append((_number(p[0], f"{key}[{k}][0]", source), _number(p[1], f"{key}[{k}][1]", source)))
    return pts


def _obstacle(raw: Any, key: str, source: str | None) -> Polygon:
    if isinstance(raw, Mapping):
        table = dict(raw)
        _check_keys(table, ("exterior", "holes"), key, source)
        if "exterior" not in table:
            raise ScenarioError("an obstacle table needs an 'exterior' ring", source=source, key=key)
        shell = polygon_from_coords(_ring(table["exterior"], f"{key}.exterior", source),
                                    key=f"{key}.exterior", source=source)
        holes_raw = table.get("holes", [])
        if not _is_list(holes_raw):
            raise ScenarioError(f"expected a list of rings, got {_type_name(holes_raw)}", source=source,
                                key=f"{key}.holes")
        holes = [polygon_from_coords(_ring(h, f"{key}.holes[{k}]", source), key=f"{key}.holes[{k}]",
                                     source=source) for k, h in enumerate(holes_raw)]
        poly = Polygon(shell.exterior.coords, [h.exterior.coords for h in holes])
        if not poly.is_valid or poly.area <= 0:
            raise ScenarioError("holes must lie inside the exterior without crossing it or each other",
                                source=source, key=f"{key}.holes")
        return poly
    return polygon_from_coords(_ring(raw, key, source), key=key, source=source)


@dataclass(frozen=True)
class _MapInfo:
    world: WorldMap
    builtin: str | None = None
    cell_size: float | None = None
    grid_shape: tuple[int, int] | None = None  # (height, width) of a MovingAI map


def _fleet_size(agents: Any) -> dict[str, Any]:
    """The generator's count and spacing, when they are numbers (a built-in map may size itself to them; bad
    values are named by the agents table's own checks)."""
    if not isinstance(agents, Mapping) or "generator" not in agents:
        return {}
    env = environments
    out: dict[str, Any] = {}
    count, spacing = agents.get("count", env.DEFAULT_AGENTS), agents.get("spacing", env.DEFAULT_SPACING)
    if isinstance(count, int) and not isinstance(count, bool):
        out["agents"] = count
    if isinstance(spacing, (int, float)) and not isinstance(spacing, bool):
        out["spacing"] = float(spacing)
    return out


def _parse_map(raw: Any, *, name: str, source: str, base_dir: Path | None,
               fleet: Mapping[str, Any] | None = None) -> _MapInfo:
    table = _table(raw, "map", source)
    _check_keys(table, _MAP_KEYS, "map", source)
    mode = _exactly_one(table, _MAP_MODE_KEYS, "map", source)
    if mode == "builtin":
        builtin = _string(table["builtin"], "map.builtin", source)
        env = environments
        known = tuple(env.BUILTIN_NAMES)
        if builtin not in known:
            raise ScenarioError(f"unknown built-in map {builtin!r}{_suggest(builtin, known)}; known: "
                                f"{', '.join(known)}", source=source, key="map.builtin")
        sized = builtin in getattr(env, "SIZED_BUILTINS", ())
        try:
            world = env.builtin_map(builtin, **(fleet or {})) if sized else env.builtin_map(builtin)
        except ScenarioError as exc:
            raise ScenarioError(str(exc).removeprefix(f"[{exc.key}] "), source=source, key=exc.key) from None
        return _MapInfo(world=world, builtin=builtin)
    if mode == "bounds":
        bounds_raw = table["bounds"]
        if not _is_list(bounds_raw) or len(bounds_raw) != 4:
            raise ScenarioError("expected [xmin, ymin, xmax, ymax]", source=source, key="map.bounds")
        b = tuple(_number(v, f"map.bounds[{k}]", source) for k, v in enumerate(bounds_raw))
        if not (b[2] > b[0] and b[3] > b[1]):
            raise ScenarioError(f"need xmax > xmin and ymax > ymin, got {list(b)}", source=source,
                                key="map.bounds")
        obstacles_raw = table.get("obstacles", [])
        if not _is_list(obstacles_raw):
            raise ScenarioError(f"expected a list of polygons, got {_type_name(obstacles_raw)}",
                                source=source, key="map.obstacles")
        obstacles = tuple(_obstacle(o, f"map.obstacles[{k}]", source) for k, o in enumerate(obstacles_raw))
        map_name = _string(table.get("name", name), "map.name", source)
        bounds = (b[0], b[1], b[2], b[3])
        return _MapInfo(world=WorldMap(bounds=bounds, obstacles=obstacles, name=map_name))
    # movingai
    from voronav.world import movingai

    cell_size = _number(table.get("cell_size", DEFAULT_CELL_SIZE), "map.cell_size", source)
    _check_rule(cell_size, "positive", "map.cell_size", source)
    path = _resolve_file(table["movingai"], "map.movingai", base_dir, source, "MovingAI map file")
    grid = movingai.load_map_grid(path)
    world = movingai.grid_to_world(grid, cell_size, name=path.stem, source=str(path))
    return _MapInfo(world=world, cell_size=cell_size, grid_shape=(grid.height, grid.width))


def _heading(start: Sequence[float], goal: Sequence[float]) -> float:
    dx, dy = goal[0] - start[0], goal[1] - start[1]
    return math.atan2(dy, dx) if (dx or dy) else 0.0


def _raw_xy(value: Any) -> tuple[float, float] | None:
    """The x, y of a raw pose if it is well-formed enough to compute a heading from, else None."""
    if not _is_list(value) or len(value) < 2:
        return None
    x, y = value[0], value[1]
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in (x, y)):
        return None
    return float(x), float(y)


def _parse_agents(raw: Any, info: _MapInfo, *, source: str,
                  base_dir: Path | None) -> tuple[tuple[AgentSpec, ...], Callable[[int], str]]:
    """The agents and a function naming the TOML key of agent ``k`` for error messages."""
    table = _table(raw, "agents", source)
    _check_keys(table, _AGENT_KEYS, "agents", source)
    mode = _exactly_one(table, _AGENT_MODE_KEYS, "agents", source)
    world = info.world

    if mode == "list":
        entries = table["list"]
        if not _is_list(entries):
            raise ScenarioError(f"expected a list of {{start = [...], goal = [...]}} tables, got "
                                f"{_type_name(entries)}", source=source, key="agents.list")
        if not entries:
            raise ScenarioError("must list at least one agent", source=source, key="agents.list")
        agents: list[AgentSpec] = []
        for k, entry in enumerate(entries):
            key = f"agents.list[{k}]"
            item = _table(entry, key, source)
            _check_keys(item, _AGENT_ENTRY_KEYS, key, source)
            for needed in ("start", "goal"):
                if needed not in item:
                    raise ScenarioError(f"missing {needed!r}", source=source, key=f"{key}.{needed}")
            s_xy, g_xy = _raw_xy(item["start"]), _raw_xy(item["goal"])
            heading = _heading(s_xy, g_xy) if s_xy and g_xy else 0.0
            start = _pose(item["start"], f"{key}.start", source, default_theta=heading)
            goal = _pose(item["goal"], f"{key}.goal", source, default_theta=heading)
            agent_id = _integer(item.get("id", k), f"{key}.id", source, minimum=0)
            agents.append(AgentSpec(agent_id, start, goal))
        return tuple(agents), lambda k: f"agents.list[{k}]"

    if mode == "scen":
        from voronav.world import movingai

        if info.grid_shape is None or info.cell_size is None:
            raise ScenarioError("agents.scen needs a MovingAI map (map.movingai)", source=source,
                                key="agents.scen")
        path = _resolve_file(table["scen"], "agents.scen", base_dir, source, "MovingAI scenario file")
        entries_scen = movingai.load_scen(path)
        if not entries_scen:
            raise ScenarioError(f"{path} has no entries", source=source, key="agents.scen")
        count = len(entries_scen)
        if "count" in table:
            count = _integer(table["count"], "agents.count", source, minimum=1)
            if count > len(entries_scen):
                raise ScenarioError(f"asks for {count} agents but {path} has only {len(entries_scen)} "
                                    f"entries", source=source, key="agents.count")
        height, width = info.grid_shape
        agents = []
        for k, e in enumerate(entries_scen[:count]):
            if (e.map_width, e.map_height) != (width, height):
                raise ScenarioError(f"entry {k} of {path} is for a {e.map_width} x {e.map_height} map but "
                                    f"the map is {width} x {height}", source=source, key=f"agents.scen[{k}]")
            sx, sy = e.start_xy(info.cell_size, height)
            gx, gy = e.goal_xy(info.cell_size, height)
            heading = _heading((sx, sy), (gx, gy))
            agents.append(AgentSpec(k, (sx, sy, heading), (gx, gy, heading)))
        return tuple(agents), lambda k: f"agents.scen[{k}]"

    # generator
    generator = _string(table["generator"], "agents.generator", source)
    if generator not in GENERATORS:
        raise ScenarioError(f"unknown generator {generator!r}{_suggest(generator, GENERATORS)}; known: "
                            f"{', '.join(GENERATORS)}", source=source, key="agents.generator")
    env = environments
    count = _integer(table.get("count", env.DEFAULT_AGENTS), "agents.count", source, minimum=1)
    spacing = _number(table.get("spacing", env.DEFAULT_SPACING), "agents.spacing", source)
    _check_rule(spacing, "positive", "agents.spacing", source)
    try:
        pairs = env.rows_agents(world, count, spacing)
    except (ScenarioError, ValueError) as exc:
        raise ScenarioError(f"generator 'rows' failed for count={count}, spacing={spacing:g}: {exc}",
                            source=source, key="agents") from None
    agents = [AgentSpec(k, tuple(start), tuple(goal)) for k, (start, goal) in enumerate(pairs)]
    if len(agents) != count:
        raise ScenarioError(f"generator 'rows' placed {len(agents)} agents, {count} requested",
                            source=source, key="agents.count")
    return tuple(agents), lambda k: f"agents[{k}]"


def _default_name(source: str) -> str:
    if source.startswith(BUILTIN_PREFIX):
        return source[len(BUILTIN_PREFIX):]
    return Path(source).stem or "scenario"


def _apply_overrides(data: dict[str, Any], *, source: str, agents: int | None, spacing: float | None,
                     variant: str | None, seed: int | None) -> dict[str, Any]:
    """A copy of ``data`` with the command-line overrides written into it."""
    if agents is None and spacing is None and variant is None and seed is None:
        return data
    data = copy.deepcopy(data)
    if agents is not None or spacing is not None:
        table = data.get("agents")
        if not isinstance(table, Mapping) or "generator" not in table:
            uses = next((m for m in AGENT_SOURCES if isinstance(table, Mapping) and m in table), None)
            what = f"it uses agents.{uses}" if uses else "it has no agents.generator"
            raise ScenarioError(f"the agents/spacing overrides need generator-based agents, but {what}",
                                source=source, key="agents")
        table = dict(table)
        if agents is not None:
            table["count"] = agents
        if spacing is not None:
            table["spacing"] = spacing
        data["agents"] = table
    if variant is not None:
        planner = data.get("planner", {})
        planner = dict(planner) if isinstance(planner, Mapping) else planner
        if isinstance(planner, dict):
            planner["variant"] = variant
        data["planner"] = planner
    if seed is not None:
        data["seed"] = seed
    return data


def scenario_from_dict(data: Mapping[str, Any], *, source: str, base_dir: Path | None = None,
                       agents: int | None = None, spacing: float | None = None, variant: str | None = None,
                       seed: int | None = None) -> Scenario:
    """Validate a scenario given as a dict in the TOML layout (see the module docstring).

    ``source`` names the origin in error messages (a file path or ``builtin:<name>``); relative paths in
    ``map.movingai`` and ``agents.scen`` are resolved against ``base_dir`` (default: the working directory).
    The keyword overrides replace the corresponding values (``agents`` is ``agents.count``); ``data`` itself
    is not modified.
    """
    data = _table(data, "", source)
    data = _apply_overrides(data, source=source, agents=agents, spacing=spacing, variant=variant, seed=seed)
    _check_keys(data, _TOP_KEYS, "", source)
    if "source" in data:
        _string(data["source"], "source", source)
    name = _string(data.get("name", _default_name(source)), "name", source)
    if not name:
        raise ScenarioError("must not be empty", source=source, key="name")
    for needed in ("map", "agents"):
        if needed not in data:
            raise ScenarioError(f"missing [{needed}] table", source=source, key=needed)

    scen_seed = _integer(data.get("seed", 0), "seed", source, minimum=0)
    scalars: dict[str, float | None] = {"time_limit": None}  # unset (or None when exported): derived when run
    for key, default in (("time_limit", None), ("dt", 0.1), ("goal_tolerance", 0.3)):
        value = data.get(key, default)
        if value is not None:
            scalars[key] = _number(value, key, source)
            _check_rule(scalars[key], "positive", key, source)

    robot = _build_spec(RobotSpec, data.get("robot", {}), "robot", source)
    planner = _build_spec(PlannerSpec, data.get("planner", {}), "planner", source)
    channel_raw = _table(data.get("channel", {}), "channel", source)
    _check_keys(channel_raw, _CHANNEL_KEYS, "channel", source)
    channel = ChannelModel(
        beacons=_build_spec(ChannelSpec, channel_raw.get("beacons", {}), "channel.beacons", source),
        reservation=_build_spec(ChannelSpec, channel_raw.get("reservation", {}), "channel.reservation",
                                source),
    )
    info = _parse_map(data["map"], name=name, source=source, base_dir=base_dir, fleet=_fleet_size(data["agents"]))
    agent_specs, key_of = _parse_agents(data["agents"], info, source=source, base_dir=base_dir)
    _check_agents(info.world, robot.radius, agent_specs, source=source, key_of=key_of)
    return Scenario(name=name, source=source, world=info.world, robot=robot, planner=planner, channel=channel,
                    agents=agent_specs, seed=scen_seed, **scalars)


def _builtin_data(name: str) -> dict[str, Any]:
    defaults = getattr(environments, "BUILTIN_AGENT_DEFAULTS", {}).get(name, {})
    # the built-ins keep the paper's fixed limit, so their results stay comparable across agent counts
    return {"name": name, "time_limit": BUILTIN_TIME_LIMIT, "map": {"builtin": name},
            "agents": {"generator": "rows", **defaults}}


def load_scenario(spec: str | Path, *, agents: int | None = None, spacing: float | None = None,
                  variant: str | None = None, seed: int | None = None) -> Scenario:
    """Load a built-in scenario (``"env1"``, ``"env2"``, or ``"builtin:env1"``) or a TOML scenario file.

    The overrides replace the scenario's values: ``agents`` (agent count) and ``spacing`` only for
    generator-based agents (ScenarioError otherwise), ``variant`` (planner.variant) and ``seed`` always.
    """
    overrides = {"agents": agents, "spacing": spacing, "variant": variant, "seed": seed}
    text = str(spec)
    if isinstance(spec, str):
        bare = text[len(BUILTIN_PREFIX):] if text.startswith(BUILTIN_PREFIX) else text
        looks_builtin = text.startswith(BUILTIN_PREFIX) or (
            not text.endswith(".toml") and "/" not in text and "\\" not in text and not Path(text).is_file())
        if looks_builtin:
            env = environments
            known = tuple(env.BUILTIN_NAMES)
            if bare in known:
                source = BUILTIN_PREFIX + bare
                return scenario_from_dict(_builtin_data(bare), source=source, **overrides)
            raise ScenarioError(f"unknown scenario {text!r}: not a built-in name{_suggest(bare, known)} "
                                f"(known: {', '.join(known)}) and no such file", source=text)
    path = Path(spec)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ScenarioError("scenario file not found", source=text) from None
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario file: {exc.strerror or exc}", source=text) from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"not a UTF-8 text file ({exc.reason} at byte {exc.start})",
                            source=text) from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"invalid TOML: {exc}", source=text) from None
    return scenario_from_dict(data, source=text, base_dir=path.parent, **overrides)


# ============================================================================================ export
def _ring_coords(coords: Any) -> list[list[float]]:
    pts = [[float(x), float(y)] for x, y, *_ in coords]
    return pts[:-1] if len(pts) > 1 and pts[0] == pts[-1] else pts


def movingai_scenario(map_path: str | Path, scen_path: str | Path | None = None, *, agents: int | None = None,
                      cell_size: float = DEFAULT_CELL_SIZE, variant: str | None = None, seed: int | None = None,
                      time_limit: float | None = None) -> Scenario:
    """A MovingAI case without a TOML file: the ``.map``, the first ``agents`` start/goal pairs of the
    ``.scen`` (default: ``<map>-random-1.scen`` beside the map; every pair when ``agents`` is None), robots
    as the defaults, the time limit derived when not given."""
    map_path = Path(map_path)
    if scen_path is None:
        scen_path = map_path.with_name(f"{map_path.stem}-random-1.scen")
        if not scen_path.is_file():
            raise ScenarioError(f"no scenario file given and no {scen_path.name} beside the map: pass --scen",
                                source=str(map_path))
    data: dict[str, Any] = {"name": map_path.stem,
                            "map": {"movingai": str(map_path.absolute()), "cell_size": cell_size},
                            "agents": {"scen": str(Path(scen_path).absolute())}}
    if agents is not None:
        data["agents"]["count"] = agents
    if time_limit is not None:
        data["time_limit"] = time_limit
    return scenario_from_dict(data, source=str(map_path), variant=variant, seed=seed)


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """The resolved scenario as a JSON-serializable dict in the TOML layout (map as bounds + obstacle rings).

    ``scenario_from_dict(scenario_to_dict(s), source=s.source)`` reproduces ``s``. The top-level ``source``
    key records the origin and is ignored on load.
    """
    obstacles: list[Any] = []
    for poly in s.world.obstacles:
        exterior = _ring_coords(poly.exterior.coords)
        if poly.interiors:
            holes = [_ring_coords(ring.coords) for ring in poly.interiors]
            obstacles.append({"exterior": exterior, "holes": holes})
        else:
            obstacles.append(exterior)
    return {
        "name": s.name,
        "source": s.source,
        "seed": s.seed,
        "time_limit": s.time_limit,
        "dt": s.dt,
        "goal_tolerance": s.goal_tolerance,
        "map": {"name": s.world.name, "bounds": [float(v) for v in s.world.bounds], "obstacles": obstacles},
        "robot": _spec_to_dict(s.robot),
        "planner": _spec_to_dict(s.planner),
        "channel": {"beacons": _spec_to_dict(s.channel.beacons),
                    "reservation": _spec_to_dict(s.channel.reservation)},
        "agents": {"list": [{"id": a.id, "start": list(a.start), "goal": list(a.goal)} for a in s.agents]},
    }
