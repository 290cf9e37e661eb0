"""TOML scenarios: loading, each kind of invalid input, overrides, built-ins, the resolved-dict round trip."""

from __future__ import annotations

import json
import math
import types
from pathlib import Path

import pytest
from shapely.geometry import box

from voronav.world import environments
from voronav.world import scenario as scenario_module
from voronav.world.errors import MapFormatError, ScenarioError
from voronav.world.geometry import WorldMap
from voronav.world.scenario import (
    VARIANTS,
    AgentSpec,
    ChannelModel,
    ChannelSpec,
    PlannerSpec,
    RobotSpec,
    Scenario,
    load_scenario,
    scenario_from_dict,
    scenario_to_dict,
)

DATA = Path(__file__).resolve().parents[1] / "data"
INLINE = DATA / "inline.toml"
MOVINGAI = DATA / "small_movingai.toml"


# ------------------------------------------------------------------------------------------- fake built-ins
class FakeEnvironments:
    """Stand-in for world.environments: a 20 m x 20 m map with one central box; rows at top and bottom."""

    def __init__(self) -> None:
        self.calls: list[tuple[WorldMap, int, float]] = []

    def module(self) -> types.ModuleType:
        mod = types.ModuleType("voronav.world.environments")
        mod.BUILTIN_NAMES = ("env1", "env2")  # type: ignore[attr-defined]
        mod.DEFAULT_AGENTS = 4  # type: ignore[attr-defined]
        mod.DEFAULT_SPACING = 4.0  # type: ignore[attr-defined]
        mod.builtin_map = self.builtin_map  # type: ignore[attr-defined]
        mod.rows_agents = self.rows_agents  # type: ignore[attr-defined]
        return mod

    @staticmethod
    def builtin_map(name: str) -> WorldMap:
        return WorldMap((0.0, 0.0, 20.0, 20.0), (box(8.0, 8.0, 12.0, 12.0),), name=name)

    def rows_agents(self, world_map: WorldMap, count: int, spacing: float):
        self.calls.append((world_map, count, spacing))
        xmin, ymin, xmax, ymax = world_map.bounds
        out = []
        for k in range(count):
            col, top = k // 2, k % 2 == 0
            x = xmin + 1.0 + col * spacing
            y = ymax - 1.0 if top else ymin + 1.0
            out.append(((x, y, 0.0), (x, ymin + ymax - y, 0.0)))
        return out


@pytest.fixture
def fake_env(monkeypatch: pytest.MonkeyPatch) -> FakeEnvironments:
    fake = FakeEnvironments()
    monkeypatch.setattr(scenario_module, "environments", fake.module())
    return fake


# ------------------------------------------------------------------------------------------- TOML helpers
BASE_SECTIONS = {
    "top": 'name = "t"\nseed = 1\ntime_limit = 50.0\ndt = 0.1\n',
    "map": "[map]\nbounds = [0, 0, 10, 10]\nobstacles = [[[4, 4], [6, 4], [6, 6], [4, 6]]]\n",
    "robot": "[robot]\nradius = 0.3\n",
    "planner": '[planner]\nvariant = "full"\n',
    "channel": "[channel.beacons]\nloss = 0.0\n[channel.reservation]\ndelay_ms = 10\n",
    "agents": ("[agents]\nlist = [\n  {start = [1, 1, 0], goal = [9, 9, 0]},\n"
               "  {start = [9, 1], goal = [1, 9]},\n  {start = [1, 9], goal = [9, 1]},\n]\n"),
}


def make_toml(**replace: str) -> str:
    """The base scenario text with some sections replaced (``top``, ``map``, ``robot``, ...)."""
    sections = {**BASE_SECTIONS, **replace}
    return "\n".join(sections[k] for k in ("top", "map", "robot", "planner", "channel", "agents"))


def write(tmp_path: Path, text: str, name: str = "case.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


A0 = "{start = [1, 1], goal = [9, 9]}"
A1 = "{start = [9, 1], goal = [1, 9]}"
BIG_MAP = "[map]\nbounds = [0, 0, 30, 30]\n"


def agents_list(*entries: str) -> str:
    return "[agents]\nlist = [\n" + "".join(f"  {e},\n" for e in entries) + "]\n"


# ------------------------------------------------------------------------------------------- valid input
def test_inline_scenario_loads() -> None:
    s = load_scenario(INLINE)
    assert s.name == "inline-room"
    assert s.source == str(INLINE)
    assert s.seed == 7 and s.time_limit == 60.0 and s.dt == 0.05 and s.goal_tolerance == 0.3
    assert s.world.bounds == (0.0, 0.0, 10.0, 8.0)
    assert len(s.world.obstacles) == 2
    assert s.world.point_in_collision(3.5, 4.0) and not s.world.point_in_collision(5.0, 4.0)
    assert s.robot == RobotSpec(radius=0.25, v_max=0.8)
    assert s.planner.variant == "bvc" and s.planner.reverse is True and s.planner.resolution == 0.25
    assert s.channel.beacons == ChannelSpec(delay_ms=20.0, jitter_ms=5.0, loss=0.1)
    assert isinstance(s.channel.beacons.delay_ms, float)  # ints accepted for floats, stored as floats
    assert s.channel.reservation == ChannelSpec(delay_ms=50.0)
    assert [a.id for a in s.agents] == [0, 1, 2, 3]
    assert s.agents[0] == AgentSpec(0, (1.0, 1.0, 0.0), (9.0, 7.0, 0.0))
    # theta omitted: the heading from start to goal
    heading = math.atan2(1.0 - 7.0, 9.0 - 1.0)
    assert s.agents[1].start == (1.0, 7.0, pytest.approx(heading))
    assert s.agents[1].goal == (9.0, 1.0, pytest.approx(heading))
    assert s.agents[3].goal[2] == 1.5


def test_defaults_when_sections_are_omitted(tmp_path: Path) -> None:
    text = make_toml(top="", robot="", planner="", channel="")
    s = load_scenario(write(tmp_path, text, "defaults.toml"))
    assert s.name == "defaults"  # file stem
    assert s.seed == 0 and s.time_limit is None and s.dt == 0.1  # no limit set: derived when run
    assert load_scenario("env1").time_limit == 300.0  # the built-ins keep the paper's
    assert s.robot == RobotSpec() and s.planner == PlannerSpec() and s.channel == ChannelModel()
    assert RobotSpec() == RobotSpec(0.3, 1.0, 2.0, 1.0, 4.0, 6.0, 0.5)
    assert PlannerSpec().variant == "full" and PlannerSpec().reverse is False


def test_movingai_scenario_loads() -> None:
    s = load_scenario(MOVINGAI)
    assert s.world.bounds == (0.0, 0.0, 8.0, 6.0)
    assert s.world.name == "small"
    assert len(s.agents) == 2
    assert s.agents[0].start[:2] == (0.5, 5.5) and s.agents[0].goal[:2] == (7.5, 5.5)
    assert s.agents[1].start[:2] == (0.5, 2.5) and s.agents[1].goal[:2] == (7.5, 2.5)


def test_movingai_scen_without_count_takes_all_and_cell_size_scales(tmp_path: Path) -> None:
    text = (f'[map]\nmovingai = "{DATA / "small.map"}"\ncell_size = 2\n'
            f'[agents]\nscen = "{DATA / "small.scen"}"\n')
    s = load_scenario(write(tmp_path, text))
    assert s.world.bounds == (0.0, 0.0, 16.0, 12.0)
    assert len(s.agents) == 3
    assert s.agents[2].start[:2] == (7.0, 9.0) and s.agents[2].goal[:2] == (13.0, 1.0)
    assert s.agents[2].start[2] == pytest.approx(math.atan2(1.0 - 9.0, 13.0 - 7.0))


def test_obstacle_with_hole(tmp_path: Path) -> None:
    m = ("[map]\nbounds = [0, 0, 10, 10]\nobstacles = [\n"
         "  {exterior = [[3, 3], [7, 3], [7, 7], [3, 7]], holes = [[[4, 4], [6, 4], [6, 6], [4, 6]]]},\n]\n")
    s = load_scenario(write(tmp_path, make_toml(map=m)))
    (poly,) = s.world.obstacles
    assert len(poly.interiors) == 1
    assert s.world.point_in_collision(3.5, 5.0) and not s.world.point_in_collision(5.0, 5.0)


# ------------------------------------------------------------------------------------------- invalid input
BAD_CASES = [
    # unknown keys, with suggestions
    ("unknown-top", dict(top="sed = 3\n"), "sed", "did you mean 'seed'"),
    ("unknown-robot", dict(robot="[robot]\nraduis = 0.3\n"), "robot.raduis", "did you mean 'radius'"),
    ("unknown-planner", dict(planner="[planner]\nresoluton = 0.1\n"), "planner.resoluton", "'resolution'"),
    ("unknown-channel", dict(channel="[channel.beacon]\nloss = 0.1\n"), "channel.beacon", "'beacons'"),
    ("unknown-channel-key", dict(channel="[channel.beacons]\nlos = 0.1\n"), "channel.beacons.los", "'loss'"),
    ("unknown-map", dict(map="[map]\nbounds = [0, 0, 10, 10]\nobstacle = []\n"), "map.obstacle",
     "'obstacles'"),
    ("unknown-agents", dict(agents="[agents]\ngenerator = \"rows\"\ncont = 3\n"), "agents.cont", "'count'"),
    ("unknown-agent-entry", dict(agents=agents_list("{start = [1, 1], goal = [9, 9], gaol = [1, 1]}")),
     "agents.list[0].gaol", "'goal'"),
    # wrong types
    ("type-str", dict(robot='[robot]\nradius = "big"\n'), "robot.radius", "expected a number, got str"),
    ("type-bool", dict(robot="[robot]\nv_max = true\n"), "robot.v_max", "expected a number, got bool"),
    ("type-reverse", dict(planner="[planner]\nreverse = 1\n"), "planner.reverse", "expected a boolean"),
    ("type-variant", dict(planner="[planner]\nvariant = 3\n"), "planner.variant",
     "expected a string, got int"),
    ("type-seed", dict(top="seed = 1.5\n"), "seed", "expected an integer, got float"),
    ("type-name", dict(top="name = 5\n"), "name", "expected a string, got int"),
    ("type-table", dict(top="robot = 3\n", robot=""), "robot", "expected a table, got int"),
    ("type-nan", dict(robot="[robot]\nradius = nan\n"), "robot.radius", "expected a finite number"),
    # ranges
    ("robot-negative", dict(robot="[robot]\nradius = -0.1\n"), "robot.radius", "must be > 0"),
    ("robot-zero", dict(robot="[robot]\nturning_radius = 0\n"), "robot.turning_radius", "must be > 0"),
    ("planner-weight", dict(planner="[planner]\nk_c = -1\n"), "planner.k_c", "must be >= 0"),
    ("planner-period", dict(planner="[planner]\nreplan_period = 0\n"), "planner.replan_period",
     "must be > 0"),
    ("variant", dict(planner='[planner]\nvariant = "ful"\n'), "planner.variant", "did you mean 'full'"),
    ("loss-high", dict(channel="[channel.beacons]\nloss = 1.5\n"), "channel.beacons.loss", "[0, 1]"),
    ("loss-low", dict(channel="[channel.reservation]\nloss = -0.5\n"), "channel.reservation.loss", "[0, 1]"),
    ("delay", dict(channel="[channel.reservation]\ndelay_ms = -1\n"), "channel.reservation.delay_ms", ">= 0"),
    ("jitter", dict(channel="[channel.beacons]\njitter_ms = -2\n"), "channel.beacons.jitter_ms", ">= 0"),
    ("time-limit", dict(top="time_limit = 0\n"), "time_limit", "must be > 0"),
    ("dt", dict(top="dt = -0.1\n"), "dt", "must be > 0"),
    ("seed-negative", dict(top="seed = -1\n"), "seed", "must be >= 0"),
    ("goal-tolerance", dict(top="goal_tolerance = 0\n"), "goal_tolerance", "must be > 0"),
    # map
    ("map-missing", dict(map=""), "map", "missing [map]"),
    ("map-none", dict(map="[map]\nname = \"x\"\n"), "map", "exactly one of"),
    ("map-two", dict(map='[map]\nbuiltin = "env1"\nbounds = [0, 0, 1, 1]\n'), "map", "exactly one of"),
    ("map-extra", dict(map="[map]\nbounds = [0, 0, 10, 10]\ncell_size = 1.0\n"), "map.cell_size",
     "does not apply with map.bounds"),
    ("bounds-length", dict(map="[map]\nbounds = [0, 0, 10]\n"), "map.bounds", "[xmin, ymin, xmax, ymax]"),
    ("bounds-order", dict(map="[map]\nbounds = [0, 10, 10, 0]\n"), "map.bounds", "ymax > ymin"),
    ("bounds-type", dict(map='[map]\nbounds = [0, 0, "ten", 10]\n'), "map.bounds[2]", "expected a number"),
    ("polygon-short", dict(map="[map]\nbounds = [0, 0, 10, 10]\nobstacles = [[[4, 4], [6, 4]]]\n"),
     "map.obstacles[0]", "at least 3 vertices"),
    ("polygon-bowtie", dict(map="[map]\nbounds = [0, 0, 10, 10]\n"
                                "obstacles = [[[4, 4], [6, 6], [6, 4], [4, 6]]]\n"),
     "map.obstacles[0]", "self-intersecting"),
    ("polygon-vertex", dict(map="[map]\nbounds = [0, 0, 10, 10]\nobstacles = [[[4, 4], [6, 4], [5]]]\n"),
     "map.obstacles[0]", "vertex 2"),
    ("polygon-hole", dict(map="[map]\nbounds = [0, 0, 10, 10]\nobstacles = [{exterior = [[4, 4], [6, 4], "
                              "[6, 6], [4, 6]], holes = [[[5, 5], [8, 5], [8, 8]]]}]\n"),
     "map.obstacles[0].holes", "inside the exterior"),
    ("movingai-missing", dict(map='[map]\nmovingai = "nowhere.map"\n'), "map.movingai", "nowhere.map"),
    ("builtin-unknown", dict(map='[map]\nbuiltin = "env3"\n'), "map.builtin", "unknown built-in map 'env3'"),
    # agents
    ("agents-missing", dict(agents=""), "agents", "missing [agents]"),
    ("agents-none", dict(agents="[agents]\ncount = 3\n"), "agents", "exactly one of"),
    ("agents-two", dict(agents='[agents]\ngenerator = "rows"\nlist = []\n'), "agents", "exactly one of"),
    ("agents-count", dict(agents='[agents]\ngenerator = "rows"\ncount = 0\n'), "agents.count",
     "must be >= 1"),
    ("agents-spacing", dict(agents='[agents]\ngenerator = "rows"\nspacing = 0\n'), "agents.spacing", "> 0"),
    ("agents-generator", dict(agents='[agents]\ngenerator = "columns"\n'), "agents.generator",
     "unknown generator 'columns'"),
    ("agents-list-count", dict(agents="[agents]\nlist = []\ncount = 2\n"), "agents.count",
     "does not apply with agents.list"),
    ("agents-empty", dict(agents="[agents]\nlist = []\n"), "agents.list", "at least one agent"),
    ("agents-no-goal", dict(agents=agents_list("{start = [1, 1]}")), "agents.list[0].goal", "missing 'goal'"),
    ("agents-pose-length", dict(agents=agents_list(A0, "{start = [1], goal = [1, 9]}")),
     "agents.list[1].start", "got 1 values"),
    ("agents-pose-type", dict(agents=agents_list('{start = [1, 1], goal = [9, "x"]}')),
     "agents.list[0].goal[1]", "expected a number, got str"),
    ("agents-id", dict(agents=agents_list("{id = 1, start = [1, 1], goal = [9, 9]}",
                                          "{id = 1, start = [9, 1], goal = [1, 9]}")),
     "agents.list[1].id", "duplicate agent id 1"),
    ("start-outside", dict(agents=agents_list(A0, "{start = [11, 1], goal = [1, 9]}")),
     "agents.list[1].start", "outside the map bounds"),
    ("start-collision", dict(agents=agents_list(A0, "{start = [5, 5], goal = [1, 9]}")),
     "agents.list[1].start", "in collision"),
    ("start-near-obstacle", dict(agents=agents_list("{start = [3.8, 5], goal = [1, 9]}")),
     "agents.list[0].start", "in collision"),
    ("start-near-edge", dict(agents=agents_list("{start = [0.1, 5], goal = [1, 9]}")),
     "agents.list[0].start", "in collision"),
    ("goal-collision", dict(agents=agents_list(A0, "{start = [9, 1], goal = [4.5, 5]}")),
     "agents.list[1].goal", "in collision"),
    ("goal-outside", dict(agents=agents_list("{start = [1, 1], goal = [9, -1]}")),
     "agents.list[0].goal", "outside the map bounds"),
    ("starts-overlap", dict(agents=agents_list(A0, A1, "{start = [1.5, 1], goal = [9, 1]}")),
     "agents.list[2].start", "agent 0 (agents.list[0])"),
    ("goals-duplicate", dict(agents=agents_list(A0, "{start = [9, 1], goal = [9, 9.4]}")),
     "agents.list[1].goal", "duplicate goals"),
    ("scen-without-movingai", dict(agents='[agents]\nscen = "small.scen"\n'), "agents.scen", "map.movingai"),
]


@pytest.mark.parametrize(("replace", "key", "fragment"), [c[1:] for c in BAD_CASES],
                         ids=[c[0] for c in BAD_CASES])
def test_bad_scenario(tmp_path: Path, fake_env: FakeEnvironments, replace: dict[str, str], key: str,
                      fragment: str) -> None:
    path = write(tmp_path, make_toml(**replace), "bad-scenario.toml")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert "bad-scenario.toml" in message
    assert f"[{key}]" in message
    assert fragment in message
    assert info.value.key == key
    assert info.value.source == str(path)


def test_overlapping_starts_names_both_agents(tmp_path: Path) -> None:
    text = make_toml(agents=agents_list(A0, "{start = [1.4, 1.2], goal = [1, 9]}"))
    with pytest.raises(ScenarioError, match="overlapping starts") as info:
        load_scenario(write(tmp_path, text))
    assert "agent 1" in str(info.value) and "agent 0" in str(info.value)


BAD_MOVINGAI = [
    ("scen-count", '[agents]\nscen = "small.scen"\ncount = 9\n', "agents.count", "has only 3 entries"),
    ("scen-missing", '[agents]\nscen = "nope.scen"\n', "agents.scen", "nope.scen"),
    ("scen-generator-keys", '[agents]\nscen = "small.scen"\nspacing = 2.0\n', "agents.spacing",
     "does not apply with agents.scen"),
    ("scen-size", '[agents]\nscen = "other.scen"\n', "agents.scen[0]", "is for a 9 x 6 map"),
]


@pytest.mark.parametrize(("agents", "key", "fragment"), [c[1:] for c in BAD_MOVINGAI],
                         ids=[c[0] for c in BAD_MOVINGAI])
def test_bad_movingai_scenario(tmp_path: Path, agents: str, key: str, fragment: str) -> None:
    (tmp_path / "small.map").write_text((DATA / "small.map").read_text())
    (tmp_path / "small.scen").write_text((DATA / "small.scen").read_text())
    (tmp_path / "other.scen").write_text("version 1\n0\tother.map\t9\t6\t0\t0\t1\t1\t1.4\n")
    path = write(tmp_path, f'[map]\nmovingai = "small.map"\n{agents}', "mai.toml")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert "mai.toml" in message and f"[{key}]" in message and fragment in message


def test_scen_start_in_collision_names_entry(tmp_path: Path) -> None:
    (tmp_path / "small.map").write_text((DATA / "small.map").read_text())
    (tmp_path / "hit.scen").write_text("version 1\n0\tsmall.map\t8\t6\t1\t1\t0\t0\t2\n")  # (1, 1) is '@'
    path = write(tmp_path, '[map]\nmovingai = "small.map"\n[agents]\nscen = "hit.scen"\n', "hit.toml")
    with pytest.raises(ScenarioError, match=r"hit\.toml: \[agents\.scen\[0\]\.start\] .*in collision"):
        load_scenario(path)


def test_bad_map_file_from_toml_names_the_map(tmp_path: Path) -> None:
    (tmp_path / "broken.map").write_text("type octile\nheight 1\nwidth 2\nmap\n.x\n")
    path = write(tmp_path, '[map]\nmovingai = "broken.map"\n'
                           '[agents]\nlist = [{start = [0.5, 0.5], goal = [1, 1]}]\n')
    with pytest.raises(MapFormatError, match=r"broken\.map: line 5: column 2"):
        load_scenario(path)


def test_toml_syntax_error(tmp_path: Path) -> None:
    path = write(tmp_path, make_toml(robot="[robot]\nradius = = 0.3\n"), "syntax.toml")
    with pytest.raises(ScenarioError, match=r"syntax\.toml: invalid TOML: .*line \d+"):
        load_scenario(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"absent\.toml: scenario file not found"):
        load_scenario(tmp_path / "absent.toml")
    with pytest.raises(ScenarioError, match="absent.toml"):
        load_scenario(str(tmp_path / "absent.toml"))


# ------------------------------------------------------------------------------------------- dataclasses
@pytest.mark.parametrize(
    ("factory", "key"),
    [
        (lambda: RobotSpec(radius=0), "robot.radius"),
        (lambda: RobotSpec(a_max="1"), "robot.a_max"),
        (lambda: PlannerSpec(variant="fast"), "planner.variant"),
        (lambda: PlannerSpec(reverse="no"), "planner.reverse"),
        (lambda: ChannelSpec(loss=2.0), "channel.loss"),
        (lambda: ChannelSpec(delay_ms=-1.0), "channel.delay_ms"),
        (lambda: AgentSpec(-1, (0, 0, 0), (1, 1, 0)), "agent.id"),
        (lambda: AgentSpec(0, (0, 0), (1, 1, 0)), "agent.start"),
        (lambda: AgentSpec(0, (0, 0, 0), (1, True, 0)), "agent.goal[1]"),
    ],
)
def test_dataclasses_validate(factory, key: str) -> None:
    with pytest.raises(ScenarioError) as info:
        factory()
    assert info.value.key == key


def test_dataclasses_are_frozen_and_coerce() -> None:
    r = RobotSpec(radius=1)
    assert isinstance(r.radius, float)
    with pytest.raises(AttributeError):
        r.radius = 2.0  # type: ignore[misc]
    a = AgentSpec(3, [1, 2, 0], (4, 5, 1))  # type: ignore[arg-type]
    assert a.start == (1.0, 2.0, 0.0) and isinstance(a.start, tuple)


AGENT0 = AgentSpec(0, (1, 1, 0), (9, 9, 0))


def _scenario(**kw) -> Scenario:
    args = dict(name="s", source="direct", world=WorldMap((0.0, 0.0, 10.0, 10.0)), robot=RobotSpec(),
                planner=PlannerSpec(), channel=ChannelModel(),
                agents=(AgentSpec(0, (1, 1, 0), (9, 9, 0)), AgentSpec(1, (9, 1, 0), (1, 9, 0))))
    args.update(kw)
    return Scenario(**args)


@pytest.mark.parametrize(
    ("kw", "key"),
    [
        (dict(dt=0.0), "dt"),
        (dict(time_limit=-1.0), "time_limit"),
        (dict(dt=5.0, time_limit=1.0), "dt"),
        (dict(seed=True), "seed"),
        (dict(name=""), "name"),
        (dict(agents=()), "agents"),
        (dict(agents=(AGENT0, AgentSpec(1, (1.2, 1, 0), (1, 9, 0)))), "agents[1].start"),
        (dict(agents=(AGENT0, AgentSpec(0, (5, 5, 0), (1, 9, 0)))), "agents[1].id"),
        (dict(agents=(AgentSpec(0, (1, 1, 0), (10.2, 9, 0)),)), "agents[0].goal"),
    ],
)
def test_scenario_validates(kw: dict, key: str) -> None:
    with pytest.raises(ScenarioError) as info:
        _scenario(**kw)
    assert info.value.key == key
    assert "direct" in str(info.value)


# ------------------------------------------------------------------------------------------- overrides
def test_overrides_variant_and_seed() -> None:
    s = load_scenario(INLINE, variant="congestion", seed=11)
    assert s.planner.variant == "congestion" and s.seed == 11
    assert s.planner.reverse is True  # the rest of [planner] is kept
    base = load_scenario(INLINE)
    assert base.planner.variant == "bvc" and base.seed == 7


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_is_accepted(variant: str) -> None:
    assert load_scenario(INLINE, variant=variant).planner.variant == variant


def test_bad_overrides() -> None:
    pattern = r"inline\.toml: \[agents\] .*generator-based agents.*agents\.list"
    with pytest.raises(ScenarioError, match=pattern):
        load_scenario(INLINE, agents=3)
    with pytest.raises(ScenarioError, match=r"\[agents\]"):
        load_scenario(INLINE, spacing=2.0)
    with pytest.raises(ScenarioError, match=r"\[planner\.variant\]"):
        load_scenario(INLINE, variant="everything")
    with pytest.raises(ScenarioError, match=r"\[seed\]"):
        load_scenario(INLINE, seed=-4)


def test_generator_on_bounds_map_uses_rows_agents(tmp_path: Path, fake_env: FakeEnvironments) -> None:
    text = make_toml(map=BIG_MAP, agents='[agents]\ngenerator = "rows"\ncount = 6\n')
    path = write(tmp_path, text)
    s = load_scenario(path)
    assert len(s.agents) == 6
    world, count, spacing = fake_env.calls[-1]
    assert world.bounds == (0.0, 0.0, 30.0, 30.0) and count == 6 and spacing == 4.0
    s = load_scenario(path, agents=4, spacing=3.0)
    assert len(s.agents) == 4 and fake_env.calls[-1][1:] == (4, 3.0)
    assert s.agents[2].start == (4.0, 29.0, 0.0)


def test_generator_placement_is_validated(tmp_path: Path, fake_env: FakeEnvironments) -> None:
    text = make_toml(map=BIG_MAP, agents='[agents]\ngenerator = "rows"\ncount = 4\n')
    with pytest.raises(ScenarioError, match=r"\[agents\[2\]\.start\] .*overlapping starts"):
        load_scenario(write(tmp_path, text), spacing=0.1)  # agent 2 is 0.1 m right of agent 0
    with pytest.raises(ScenarioError, match=r"\[agents\[\d+\]\.start\] .*outside the map bounds"):
        load_scenario(write(tmp_path, text), agents=30, spacing=4.0)


# ------------------------------------------------------------------------------------------- built-ins
def test_builtin_with_fake_environments(fake_env: FakeEnvironments) -> None:
    s = load_scenario("env1")
    assert s.source == "builtin:env1" and s.name == "env1"
    assert s.world == FakeEnvironments.builtin_map("env1")
    assert len(s.agents) == 4  # DEFAULT_AGENTS of the fake
    assert fake_env.calls[-1][1:] == (4, 4.0)
    s = load_scenario("builtin:env2", agents=2, spacing=5.0, variant="independent", seed=3)
    assert s.name == "env2" and len(s.agents) == 2 and s.planner.variant == "independent" and s.seed == 3
    assert fake_env.calls[-1][1:] == (2, 5.0)


def test_builtin_bad_name_and_bad_override(fake_env: FakeEnvironments) -> None:
    with pytest.raises(ScenarioError, match=r"env3.*not a built-in name \(did you mean 'env\d'\?\)"):
        load_scenario("env3")
    with pytest.raises(ScenarioError, match=r"builtin:env1: \[agents\.count\]"):
        load_scenario("env1", agents=0)
    with pytest.raises(ScenarioError, match=r"builtin:env1: \[agents\.spacing\]"):
        load_scenario("env1", spacing=-1.0)


def test_builtin_from_toml(tmp_path: Path, fake_env: FakeEnvironments) -> None:
    path = write(tmp_path, '[map]\nbuiltin = "env2"\n[agents]\ngenerator = "rows"\ncount = 2\n', "b.toml")
    s = load_scenario(path)
    assert s.world.name == "env2" and len(s.agents) == 2 and s.source == str(path)


@pytest.mark.parametrize("name", ["env1", "env2"])
def test_builtin_with_real_environments(name: str) -> None:
    env = environments
    s = load_scenario(name)
    assert s.source == f"builtin:{name}"
    assert s.world == env.builtin_map(name)
    assert len(s.agents) == env.DEFAULT_AGENTS
    expected = env.rows_agents(s.world, env.DEFAULT_AGENTS, env.DEFAULT_SPACING)
    assert [(a.start, a.goal) for a in s.agents] == [(tuple(st), tuple(g)) for st, g in expected]
    assert len(load_scenario(name, agents=6, spacing=3.0).agents) == 6


# ------------------------------------------------------------------------------------------- export
@pytest.mark.parametrize("spec", [INLINE, MOVINGAI])
def test_scenario_to_dict_round_trips(spec: Path) -> None:
    s = load_scenario(spec)
    d = scenario_to_dict(s)
    text = json.dumps(d)
    back = scenario_from_dict(json.loads(text), source=s.source)
    assert back == s
    assert d["source"] == s.source
    assert d["map"]["bounds"] == list(s.world.bounds)
    first = s.agents[0]
    assert d["agents"]["list"][0] == {"id": 0, "start": list(first.start), "goal": list(first.goal)}


def test_round_trip_keeps_holes(tmp_path: Path) -> None:
    rows = ["@@@@@", "@...@", "@...@", "@...@", "@@@@@", ".....", "....."]
    (tmp_path / "ring.map").write_text("type octile\nheight 7\nwidth 5\nmap\n" + "\n".join(rows) + "\n")
    path = write(tmp_path, '[map]\nmovingai = "ring.map"\n[agents]\n'
                           'list = [{start = [2.5, 4.5], goal = [0.5, 0.5]}]\n', "ring.toml")
    s = load_scenario(path)
    assert len(s.world.obstacles) == 1 and len(s.world.obstacles[0].interiors) == 1
    d = json.loads(json.dumps(scenario_to_dict(s)))
    assert "holes" in d["map"]["obstacles"][0]
    assert scenario_from_dict(d, source=s.source) == s


def test_scenario_from_dict_relative_paths_use_base_dir() -> None:
    data = {"map": {"movingai": "small.map"}, "agents": {"scen": "small.scen", "count": 1}}
    s = scenario_from_dict(data, source="mem", base_dir=DATA)
    assert s.name == "mem" and len(s.agents) == 1
    s = scenario_from_dict(data, source="mem", base_dir=DATA, seed=5, variant="bvc")
    assert s.seed == 5 and s.planner.variant == "bvc"
    assert data["agents"] == {"scen": "small.scen", "count": 1}  # the overrides do not mutate the input
    assert "seed" not in data and "planner" not in data


# ------------------------------------------------------------------------------------------- any scenario file
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@st.composite
def scenario_files(draw):
    """TOML text of a valid scenario: a map with a few boxes, the robot, the planner, the channel, agents in a
    row along the bottom that go to the top (each start and goal clear of every box and of each other)."""
    width = draw(st.floats(8.0, 30.0))
    height = draw(st.floats(8.0, 30.0))
    radius = draw(st.sampled_from([0.2, 0.25, 0.3]))
    boxes = []
    for _ in range(draw(st.integers(0, 3))):
        x0 = draw(st.floats(1.0, width - 3.0))
        y0 = draw(st.floats(2.5, height - 4.5))
        boxes.append((x0, y0, x0 + draw(st.floats(0.5, 2.0)), y0 + draw(st.floats(0.5, 2.0))))
    n = draw(st.integers(1, max(1, int((width - 2) // 1.0))))
    agents = [((1.0 + k * 1.0, 1.0, 0.0), (1.0 + k * 1.0, height - 1.0, 0.0)) for k in range(n)]
    seed = draw(st.integers(0, 2**31))
    variant = draw(st.sampled_from(VARIANTS))
    delay, loss = draw(st.floats(0, 1000)), draw(st.floats(0, 1))
    dt = draw(st.sampled_from([0.05, 0.1, 0.2]))
    obstacles = ", ".join(f"[[{a}, {b}], [{c}, {b}], [{c}, {d}], [{a}, {d}]]" for a, b, c, d in boxes)
    agent_list = ", ".join(f"{{start = [{s[0]}, {s[1]}, {s[2]}], goal = [{g[0]}, {g[1]}, {g[2]}]}}" for s, g in agents)
    text = f"""name = "generated"
seed = {seed}
dt = {dt}
[map]
bounds = [0.0, 0.0, {width}, {height}]
obstacles = [{obstacles}]
[robot]
radius = {radius}
[planner]
variant = "{variant}"
[channel.beacons]
delay_ms = {delay}
loss = {loss}
[agents]
list = [{agent_list}]
"""
    return text, dict(seed=seed, dt=dt, radius=radius, variant=variant, delay=delay, loss=loss, n=n, boxes=len(boxes))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=scenario_files())
def test_any_scenario_file_round_trips(tmp_path: Path, case) -> None:
    text, want = case
    path = tmp_path / "generated.toml"
    path.write_text(text)
    s = load_scenario(path)
    assert (s.seed, s.dt, s.robot.radius, s.planner.variant, len(s.agents), len(s.world.obstacles)) == (
        want["seed"], want["dt"], want["radius"], want["variant"], want["n"], want["boxes"])
    assert s.channel.beacons.delay_ms == want["delay"] and s.channel.beacons.loss == want["loss"]
    d = scenario_to_dict(s)
    assert scenario_from_dict(json.loads(json.dumps(d)), source=s.source) == s
