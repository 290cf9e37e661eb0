"""The run recording as Foxglove and ``load_run`` read it: real MCAP files written by RunRecorder from
in-process runs of a small room, read back with the ``mcap`` library, every JSON message validated against the
schema the file declares, and the old (msgpack) layout still loading."""

import csv
import io
import json
import math
from contextlib import redirect_stdout
from pathlib import Path

import jsonschema
import msgpack
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from voronav.tools.cli import main
from voronav.tools.inprocess import run_inprocess
from voronav.tools.runfile import load_run, recompute_metrics, table
from voronav.world import recording, scene
from voronav.world.corridors import scenario_corridors
from voronav.world.recording import RunRecorder, robot_of_topic, scene_every
from voronav.world.scenario import load_scenario

ROOM = Path(__file__).resolve().parents[1] / "data" / "e2e_room.toml"
LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove-layout.json"
SHARED = Path("/work/shared/foxglove-schemas")


def _record(path: Path, **kw) -> Path:
    sc = load_scenario(str(ROOM))
    rec = RunRecorder(path, sc, scenario_corridors(sc),
                      meta={"variant": sc.planner.variant, "runner": "inprocess", "stall_window": 30.0}, **kw)
    res = run_inprocess(sc, sink=rec)
    rec.finish({**res.metrics.to_dict(), "end_reason": res.end_reason})
    return path


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    return _record(tmp_path_factory.mktemp("rec") / "room.mcap")


@pytest.fixture(scope="module")
def room_slow_scene(tmp_path_factory) -> Path:
    return _record(tmp_path_factory.mktemp("rec") / "room-2hz.mcap", scene_period=0.5)


def _read(path: Path):
    """(channels by topic, schemas by id, topic -> list of (log time s, raw bytes))."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        msgs: dict[str, list] = {c.topic: [] for c in summary.channels.values()}
        for _s, channel, message in reader.iter_messages():
            msgs[channel.topic].append((message.log_time / 1e9, message.data))
    return {c.topic: c for c in summary.channels.values()}, summary.schemas, msgs


def _json(msgs, topic) -> list[dict]:
    return [json.loads(data) for _t, data in msgs[topic]]


# --------------------------------------------------------------------------------------------- the schemas


def test_json_topics_declare_the_shipped_schemas(room):
    channels, schemas, _ = _read(room)
    expected = {"/world/events": "voronav.Event", "/world/log": "foxglove.Log",
                **{t: "foxglove.SceneUpdate" for t in recording.SCENE_TOPICS}}
    for rid in range(4):
        expected[f"/robot/{rid}/state"] = "voronav.RobotState"
        expected[f"/robot/{rid}/step"] = "voronav.RobotStep"
    json_topics = {t for t, c in channels.items() if c.message_encoding == "json"}
    assert json_topics == set(expected)
    for topic, name in expected.items():
        schema = schemas[channels[topic].schema_id]
        assert (schema.name, schema.encoding) == (name, "jsonschema"), topic
        assert json.loads(schema.data)["title"] == name
    assert schemas[channels["/robot/0/step"].schema_id].data == recording.schema_bytes("voronav.RobotStep")
    msgpack_topics = {t for t, c in channels.items() if c.message_encoding == "msgpack"}
    assert msgpack_topics == set(recording.MSGPACK_TOPICS)
    assert "/agent/step" not in channels  # the steps moved to the per-robot topics


def test_recorded_telemetry_validates_against_the_schema_it_declares(room):
    """Every JSON message of the file against the schema in the file's own Schema record."""
    channels, schemas, msgs = _read(room)
    validators = {}
    counted = 0
    for topic, channel in channels.items():
        if channel.message_encoding != "json":
            continue
        sid = channel.schema_id
        if sid not in validators:
            schema = json.loads(schemas[sid].data)
            cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
            cls.check_schema(schema)
            validators[sid] = cls(schema)
        assert msgs[topic], f"{topic} has no messages"
        for _t, data in msgs[topic]:
            validators[sid].validate(json.loads(data))
            counted += 1
    assert counted > 500


def _foxglove_parse(schema: dict, where: str = "") -> dict:
    """Foxglove's rules for a JSON schema it turns into message datatypes (its ``parseJsonSchema``): an object
    whose every property has one type (a list of types makes it give up on the whole channel) or is an enum of
    number constants, arrays with typed items. Returns field path -> type, e.g. {"v": "number"}."""
    assert schema.get("type") == "object", f"{where}: not an object"
    fields = {}
    for name, prop in schema["properties"].items():
        path = f"{where}.{name}" if where else name
        if "oneOf" in prop:
            assert all(isinstance(alt.get("const"), (int, float)) for alt in prop["oneOf"]), path
            fields[path] = "integer"
            continue
        kind = prop.get("type")
        assert kind in ("boolean", "string", "number", "integer", "object", "array"), \
            f"{path}: type {kind!r} is one Foxglove cannot read"
        if kind == "object":
            fields.update(_foxglove_parse(prop, path))
        elif kind == "array":
            item = prop["items"].get("type")
            assert item in ("boolean", "string", "number", "integer", "object"), f"{path}[]: {item!r}"
            if item == "object":
                fields.update(_foxglove_parse(prop["items"], path + "[]"))
            else:
                fields[path + "[]"] = item
        else:
            fields[path] = kind
    return fields


def test_every_declared_schema_is_one_foxglove_can_read(room):
    channels, schemas, _ = _read(room)
    for sid in {c.schema_id for c in channels.values() if c.message_encoding == "json"}:
        _foxglove_parse(json.loads(schemas[sid].data), schemas[sid].name)
    state = _foxglove_parse(json.loads(recording.schema_bytes("voronav.RobotState")))
    step = _foxglove_parse(json.loads(recording.schema_bytes("voronav.RobotStep")))
    assert state["v"] == state["x"] == "number" and state["arrived"] == "boolean"
    assert step["cost_to_go"] == step["remaining"] == step["tick_ms"] == "number"
    with pytest.raises(AssertionError):  # the checker does reject what Foxglove rejects
        _foxglove_parse({"type": "object", "properties": {"a": {"type": ["number", "null"]}}})


def test_shipped_log_schema_is_foxglove_s():
    data = scene.log_schema_bytes()
    if (SHARED / "Log.json").exists():
        assert data == (SHARED / "Log.json").read_bytes()
    assert json.loads(data)["title"] == "foxglove.Log"


# ------------------------------------------------------------------------------------------ the telemetry


def test_robot_state_is_the_ground_truth_rounded(room):
    run = load_run(room)
    _, _, msgs = _read(room)
    for i, rid in enumerate(run.ids):
        rows = _json(msgs, f"/robot/{rid}/state")
        assert [r["tick"] for r in rows] == run.ticks.tolist()  # one per recorded tick, the initial one first
        for k in ("x", "y", "theta", "v", "omega", "odometer"):
            assert np.allclose([r[k] for r in rows], run.states[k][:, i], rtol=0, atol=0.6e-4), k
        for k in ("arrived", "collided", "alive", "touching_obstacle"):
            assert [r[k] for r in rows] == run.states[k][:, i].tolist(), k
        arrival = run.states["arrival_time"][:, i]
        assert np.allclose([r["arrival_time"] for r in rows], np.where(np.isnan(arrival), -1.0, arrival))
        assert all(r["robot"] == rid for r in rows)
    assert run.states["arrived"][-1].all()


def test_steps_are_per_robot_and_cost_to_go_holds_the_last_measurement(room):
    _, _, msgs = _read(room)
    for rid in range(4):
        rows = _json(msgs, f"/robot/{rid}/step")
        assert rows and all(r["robot"] == rid for r in rows)
        assert [r["tick"] for r in rows] == list(range(len(rows)))
        last = None
        for r in rows:
            if "remaining" in r:  # measured this tick
                last = r["remaining"]
            assert r.get("cost_to_go") == last  # absent until the first measurement, then held
        measured = [r["remaining"] for r in rows if "remaining" in r]
        assert len(measured) >= len(rows) // 10 - 1 and measured[0] > 2 * measured[-1]  # it got closer


def test_events_are_on_both_event_topics(room):
    run = load_run(room)
    _, _, msgs = _read(room)
    events, logs = _json(msgs, "/world/events"), _json(msgs, "/world/log")
    assert events == run.events and len(logs) == len(events) > 0
    assert sum(e["kind"] == "arrival" for e in events) == 4
    for e, line in zip(events, logs):
        assert line["name"] == f"robot/{e['robot']}" and line["message"].startswith(f"robot {e['robot']} ")
        assert line["level"] == recording.EVENT_LEVELS[e["kind"]]
        assert line["timestamp"]["sec"] + line["timestamp"]["nsec"] * 1e-9 == pytest.approx(e["t"], abs=1e-9)


def test_scene_robots_every_tick_by_default_and_cells_when_the_robots_send_them(room, room_slow_scene):
    run = load_run(room)
    dt = run.scenario.dt
    ticks = len(run.times) - 1
    every = scene_every(dt)
    _, _, fast = _read(room)
    _, _, slow = _read(room_slow_scene)
    assert len(fast["/scene/robots"]) == ticks  # 10 Hz: every tick's state
    assert [round(t / dt) for t, _ in fast["/scene/robots"]] == list(range(1, ticks + 1))
    slow_ticks = [round(t / dt) - 1 for t, _ in slow["/scene/robots"]]
    assert all(k % every == 0 for k in slow_ticks[:-1]) and slow_ticks[-1] == ticks - 1  # and at the end
    for msgs in (fast, slow):  # the cells are drawn on the ticks the robots send them, at either robots' rate
        bvc_ticks = [round(t / dt) - 1 for t, _ in msgs["/scene/bvc"]]
        assert all(k % every == 0 for k in bvc_ticks[:-1])
        drawn = [json.loads(data)["entities"] for _t, data in msgs["/scene/bvc"]]
        assert sum(len(e) for e in drawn[:3]) > 0  # real polygons, not deletions
    assert np.array_equal(load_run(room_slow_scene).poses, run.poses)


def test_the_recording_says_which_code_and_inputs_made_it(room):
    from voronav.world.provenance import code_id, code_version, run_digest

    with open(room, "rb") as f:
        meta = {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}
    config = meta["config"]
    assert config["code"] == code_id() and config["run_digest"] == run_digest(load_scenario(str(ROOM)))
    assert config["code_commit"] == code_version()["commit"]


def test_nan_is_written_as_null():
    assert recording._dumps({"a": 1.5, "b": [float("nan"), float("inf")]}) == b'{"a":1.5,"b":[null,null]}'
    assert recording._dumps({"a": 0.1}) == b'{"a":0.1}'


def test_recorded_json_is_what_json_dumps_reads_back_as():
    """The recording's JSON encoder (msgspec) against the standard library's: the same values back, numpy
    scalars as numbers, and a clear error for what JSON cannot hold."""
    import json

    import numpy as np

    obj = {"x": 1e-05, "y": [1e22, -0.0, 2.5], "n": np.float64(0.25), "k": np.int64(7), "f": np.float32(0.5),
           "a": np.array([1.0, 2.0]), "s": "é", 3: None, "t": (1, 2), "b": True}
    want = json.loads(json.dumps({k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in obj.items()}))
    assert json.loads(recording._dumps(obj)) == want
    with pytest.raises(NotImplementedError, match="cannot record a object as JSON"):
        recording._dumps({"bad": object()})


def test_robot_of_topic():
    assert robot_of_topic("/robot/12/step") == (12, "step")
    assert robot_of_topic(recording.robot_state_topic(3)) == (3, "state")
    for topic in ("/robot/x/step", "/robot/1/other", "/agent/step", "/robot/1/step/extra"):
        assert robot_of_topic(topic) is None


# ------------------------------------------------------------------------------------- the Foxglove layout


def _layout_paths(layout: dict) -> tuple[set[str], list[str]]:
    """(every topic the layout names, the Plot panels' message paths)."""
    topics, plots = set(), []
    for panel_id, cfg in layout["configById"].items():
        kind = panel_id.split("!")[0]
        if kind == "3D":
            topics |= set(cfg["topics"])
        elif kind == "Plot":
            plots += [p["value"] for p in cfg["paths"]]
        elif kind == "RawMessages":
            topics.add(cfg["topicPath"].split(".")[0])
        elif kind == "RosOut":
            topics.add(cfg["topicToRender"])
    topics |= {p.split(".")[0] for p in plots}
    return topics, plots


def test_layout_names_recorded_topics_and_plots_numbers(room):
    layout = json.loads(LAYOUT.read_text())
    assert {"configById", "layout", "globalVariables", "userNodes", "playbackConfig"} <= set(layout)

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(layout["configById"])
    kinds = {p.split("!")[0] for p in layout["configById"]}
    assert {"3D", "Plot", "RosOut"} <= kinds
    topics, plots = _layout_paths(layout)
    assert {"/scene/robots", "/scene/bvc", "/world/log"} <= topics
    assert any(p.endswith("/state.v") for p in plots) and any(p.endswith("/step.cost_to_go") for p in plots)
    channels, schemas, msgs = _read(room)
    for topic in topics:
        assert topic in channels and msgs[topic], f"the layout names {topic}, which the recording lacks"
    for path in plots:  # what the Plot panel does with a path: the topic's messages, the field of each
        topic, field = path.split(".", 1)
        declared = _foxglove_parse(json.loads(schemas[channels[topic].schema_id].data))
        assert declared[field] in ("number", "integer"), path
        # a field may be absent from a message (no value then, e.g. before the first measurement): no point
        values = [m[field] for m in (json.loads(data) for _t, data in msgs[topic]) if field in m]
        assert len(values) >= len(msgs[topic]) // 2, path  # most messages have a point
        assert all(isinstance(v, (int, float)) and math.isfinite(v) for v in values), path


# --------------------------------------------------------------------------------- old and new recordings


OLD_STEP_KEYS = ("robot", "tick", "t", "v", "omega", "remaining", "tick_ms", "replans", "status",
                 "neighbours", "path_id", "requests", "costs")


def _as_old_layout(new: Path, old: Path) -> Path:
    """``new`` rewritten in the layout recordings had before the JSON telemetry: the steps of every robot on
    one msgpack ``/agent/step`` topic (without cost_to_go), ``/world/events`` msgpack, no per-robot topics and
    no ``/world/log``; the other topics and the config metadata as they are."""
    with open(new, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        messages = [(c.topic, c.message_encoding, c.schema_id, m) for _s, c, m in reader.iter_messages()]
        schemas = reader.get_summary().schemas
    with open(old, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="voronav")
        channels: dict[str, int] = {}
        scene_schema = None

        def channel(topic, encoding, schema_id=0):
            if topic not in channels:
                channels[topic] = w.register_channel(topic, encoding, schema_id)
            return channels[topic]

        for name, data in meta.items():
            w.add_metadata(name, data)
        for topic, encoding, schema_id, m in messages:
            per_robot = robot_of_topic(topic)
            if topic == "/world/log" or (per_robot and per_robot[1] == "state"):
                continue
            if per_robot:  # a step
                step = json.loads(m.data)
                # what older recordings wrote: -1 for "not measured", every candidate's cost with 1e9 for "no path"
                step["remaining"] = step.get("remaining", -1.0)
                n = max([c["candidate"] for c in step["costs"]], default=-1) + 1
                costs = [1e9] * n
                for c in step["costs"]:
                    costs[c["candidate"]] = c["cost"]
                step["costs"] = costs
                data = msgpack.packb({k: step[k] for k in OLD_STEP_KEYS})
                topic, encoding = "/agent/step", "msgpack"
            elif topic == "/world/events":
                data, encoding = msgpack.packb(json.loads(m.data)), "msgpack"
            else:
                data = m.data
            sid = 0
            if encoding == "json":
                if scene_schema is None:
                    s = schemas[schema_id]
                    scene_schema = w.register_schema(s.name, s.encoding, s.data)
                sid = scene_schema
            w.add_message(channel(topic, encoding, sid), log_time=m.log_time, data=data,
                          publish_time=m.publish_time, sequence=m.sequence)
        w.finish()
    return old


def test_old_and_new_layouts_load_the_same(room, tmp_path):
    old = _as_old_layout(room, tmp_path / "old.mcap")
    channels, _, _ = _read(old)
    assert channels["/agent/step"].message_encoding == channels["/world/events"].message_encoding == "msgpack"
    assert not any(robot_of_topic(t) for t in channels)
    a, b = load_run(room), load_run(old)
    waits = ("wait", "wait_on", "wait_corridor")  # older recordings have no wait reports: empty there

    def unwaited(steps):
        return [{k: v for k, v in s.items() if k not in waits} for s in steps]

    assert unwaited(a.steps) == unwaited(b.steps) and a.events == b.events and a.paths == b.paths
    assert all(s["wait"] == 0 and s["wait_on"] == [] and s["wait_corridor"] is None for s in b.steps)
    assert any(s["wait"] != 0 for s in a.steps)
    assert np.array_equal(a.ticks, b.ticks) and np.array_equal(a.poses, b.poses)
    assert all(np.array_equal(a.states[k], b.states[k], equal_nan=True) for k in a.states)
    assert a.summary == b.summary and a.config == b.config
    for name in ("events", "poses", "bookings"):
        assert table(a, name) == table(b, name)
    assert unwaited(table(a, "steps")) == unwaited(table(b, "steps"))
    assert list(table(b, "steps")[0]) == ["robot", "tick", "t", "v", "omega", "remaining", "cost_to_go",
                                          "tick_ms", "replans", "status", "neighbours", "path_id", "requests",
                                          *waits]
    assert recompute_metrics(a).to_dict() == recompute_metrics(b).to_dict()


def _report(*args) -> str:
    out = io.StringIO()
    with redirect_stdout(out):
        assert main(["report", *map(str, args)]) == 0
    return out.getvalue()


def test_report_reads_old_and_new_layouts(room, tmp_path):
    old = _as_old_layout(room, tmp_path / "old.mcap")
    new_doc = json.loads(_report(room, "--json").splitlines()[-1])
    old_doc = json.loads(_report(old, "--json").splitlines()[-1])
    assert new_doc.pop("mcap") == str(room) and old_doc.pop("mcap") == str(old)
    assert new_doc == old_doc and new_doc["arrived"] == 4
    rows = list(csv.DictReader(_report(old, "--csv", "steps").splitlines()))
    assert rows and "cost_to_go" in rows[0]
    new_rows = list(csv.DictReader(_report(room, "--csv", "steps").splitlines()))
    waits = ("wait", "wait_on", "wait_corridor")
    assert [{k: v for k, v in r.items() if k not in waits} for r in rows] == \
        [{k: v for k, v in r.items() if k not in waits} for r in new_rows]
