import copy
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from voronav.world import scene

SHARED_SCHEMA = Path("/work/shared/foxglove-schemas/SceneUpdate.json")


@pytest.fixture(scope="module")
def validator():
    schema = json.loads(scene.scene_schema_bytes())
    cls = jsonschema.validators.validator_for(schema, default=jsonschema.Draft202012Validator)
    cls.check_schema(schema)
    return cls(schema)


def _check(validator, msg):
    validator.validate(msg)
    assert json.loads(json.dumps(msg)) == msg  # plain JSON types only (no numpy scalars)
    return msg


CORRIDORS = [
    {"id": 0, "polygon": [(0, 0), (4, 0), (4, 1), (0, 1), (0, 0)], "centreline": [(0, 0.5), (4, 0.5)]},
    {"id": 1, "polygon": [(0, 2), (3, 2), (3, 3), (0, 3)], "centreline": [(0, 2.5), (1.5, 2.5), (3, 2.5)]},
    {"id": 2, "polygon": [(5, 5), (6, 5), (6, 8), (5, 8)], "centreline": [(5.5, 5), (5.5, 8)]},
]


def test_shipped_schema_matches_source():
    data = scene.scene_schema_bytes()
    assert scene.scene_schema_bytes() is data  # cached
    if SHARED_SCHEMA.exists():
        assert data == SHARED_SCHEMA.read_bytes()
    assert json.loads(data)["title"] == scene.SCENE_SCHEMA_NAME == "foxglove.SceneUpdate"


def test_stamp_edge_cases():
    assert scene.stamp(0) == {"sec": 0, "nsec": 0}
    assert scene.stamp(12.5) == {"sec": 12, "nsec": 500_000_000}
    s = scene.stamp(1.9999999999)  # rounds up to the next second, never nsec == 1e9
    assert s == {"sec": 2, "nsec": 0}
    s = scene.stamp(np.float64(0.1) * 3)
    assert s == {"sec": 0, "nsec": 300_000_000} and type(s["sec"]) is int and type(s["nsec"]) is int
    for t in np.linspace(0, 5, 1001):
        s = scene.stamp(t)
        assert 0 <= s["nsec"] <= 999_999_999
        assert abs(s["sec"] + s["nsec"] * 1e-9 - t) < 1e-9
    with pytest.raises(ValueError):
        scene.stamp(-1.0)


def test_map_update_validates_and_fills(validator):
    obstacles = [[(1, 1), (2, 1), (2, 2), (1, 2), (1, 1)], [(3, 3), (5, 3), (5, 4), (4, 4), (4, 5), (3, 5)]]
    msg = _check(validator, scene.map_update((0.0, 0.0, 10.0, 8.0), obstacles))
    (ent,) = msg["entities"]
    assert ent["id"] == "map" and ent["frame_id"] == scene.FRAME == "map"
    assert len(ent["lines"]) == 3  # bounds + two obstacles
    assert all(line["type"] == scene.LINE_LOOP for line in ent["lines"])
    assert len(ent["lines"][1]["points"]) == 4  # closing repeat dropped
    pts = [p for tri in ent["triangles"] for p in tri["points"]]
    assert len(pts) % 3 == 0
    area = 0.0  # triangles cover exactly the obstacle area (1 + 3 for the L-shape)
    for a, b, c in zip(pts[::3], pts[1::3], pts[2::3]):
        area += abs((b["x"] - a["x"]) * (c["y"] - a["y"]) - (c["x"] - a["x"]) * (b["y"] - a["y"])) / 2
    assert area == pytest.approx(4.0)


def test_robots_update_numpy_inputs(validator):
    n = 5
    msg = scene.robots_update(np.float64(3.25), np.arange(n), np.linspace(0, 4, n), np.zeros(n),
                              np.linspace(-np.pi, np.pi, n), np.full(n, 0.15),
                              ["driving", "waiting", "arrived", "collided", "dead"])
    _check(validator, msg)
    ents = msg["entities"]
    assert [e["id"] for e in ents] == [f"robot/{i}" for i in range(n)]
    assert ents[0]["timestamp"] == {"sec": 3, "nsec": 250_000_000}
    cyl = ents[2]["cylinders"][0]
    assert cyl["size"]["x"] == pytest.approx(0.3) and cyl["size"]["z"] == pytest.approx(0.2)
    assert len({json.dumps(e["cylinders"][0]["color"]) for e in ents}) == n  # five distinct status colours
    assert ents[3]["texts"][0]["text"] == "3"
    q = ents[2]["arrows"][0]["pose"]["orientation"]  # theta = 0 -> identity heading
    assert q["z"] == pytest.approx(0.0) and q["w"] == pytest.approx(1.0)
    q = ents[0]["arrows"][0]["pose"]["orientation"]  # theta = -pi -> yaw quaternion (0, 0, -1, 0)
    assert abs(q["z"]) == pytest.approx(1.0) and q["w"] == pytest.approx(0.0, abs=1e-12)


def test_robots_update_scalar_radius_and_length_check(validator):
    msg = _check(validator, scene.robots_update(0.0, [7], [1.0], [2.0], [0.5], 0.2, ["driving"]))
    assert msg["entities"][0]["cylinders"][0]["size"]["y"] == pytest.approx(0.4)
    with pytest.raises(ValueError):
        scene.robots_update(0.0, [1, 2], [0.0], [0.0], [0.0], 0.1, ["driving"])


def test_path_update(validator):
    pts = np.array([[0.0, 0.0], [1.0, 0.5], [2.0, 2.0]])
    msg = _check(validator, scene.path_update(1.0, np.int64(4), [tuple(p) for p in pts]))
    (ent,) = msg["entities"]
    assert ent["id"] == "path/4" and ent["lines"][0]["type"] == scene.LINE_STRIP == 0
    assert [(p["x"], p["y"]) for p in ent["lines"][0]["points"]] == [(0.0, 0.0), (1.0, 0.5), (2.0, 2.0)]


def test_bvc_update_and_empty_deletion(validator):
    msg = _check(validator, scene.bvc_update(2.0, 3, [(0, 0), (1, 0), (1, 1), (0, 1)]))
    assert msg["entities"][0]["id"] == "bvc/3" and msg["entities"][0]["lines"][0]["type"] == scene.LINE_LOOP
    assert msg["deletions"] == []
    msg = _check(validator, scene.bvc_update(2.5, 3, []))
    assert msg["entities"] == []
    assert msg["deletions"] == [{"timestamp": {"sec": 2, "nsec": 500_000_000}, "type": 0, "id": "bvc/3"}]


def test_corridors_update_colours(validator):
    states = {1: {"status": "reserved", "direction": 1, "holder": 9},
              2: {"status": "reserved", "direction": -1, "holder": 4}}
    msg = _check(validator, scene.corridors_update(4.0, CORRIDORS, states))
    ents = {e["id"]: e for e in msg["entities"]}
    assert set(ents) == {"corridor/0", "corridor/1", "corridor/2"}

    def colour(e):
        return (e["triangles"][0]["color"] if e["triangles"] else e["lines"][0]["color"])

    free, fwd, bwd = colour(ents["corridor/0"]), colour(ents["corridor/1"]), colour(ents["corridor/2"])
    assert free != fwd and free != bwd and fwd != bwd
    assert free["a"] == pytest.approx(0.35)
    assert ents["corridor/0"]["arrows"] == [] and len(ents["corridor/1"]["arrows"]) == 1
    assert ents["corridor/0"]["texts"][0]["text"] == "C0"
    assert "C1" in ents["corridor/1"]["texts"][0]["text"] and "9" in ents["corridor/1"]["texts"][0]["text"]
    # corridor 2's centreline points +y; reserved backward, so the arrow points -y (yaw -pi/2 or +3pi/2)
    q = ents["corridor/2"]["arrows"][0]["pose"]["orientation"]
    yaw = 2 * np.arctan2(q["z"], q["w"])
    assert np.sin(yaw) == pytest.approx(-1.0)
    # the same corridor changes colour as its state changes
    reserved_back = {0: {"status": "reserved", "direction": -1, "holder": 1}}
    again = scene.corridors_update(5.0, CORRIDORS[:1], reserved_back)
    assert colour(again["entities"][0]) == bwd


def test_broken_message_fails_validation(validator):
    msg = scene.robots_update(0.0, [1], [0.0], [0.0], [0.0], 0.1, ["driving"])
    validator.validate(msg)
    broken = copy.deepcopy(msg)
    del broken["entities"][0]["frame_id"]
    assert not validator.is_valid(broken)
    with pytest.raises(jsonschema.ValidationError):
        validator.validate(broken)
    broken = copy.deepcopy(msg)
    broken["entities"][0]["timestamp"]["nsec"] = 1_000_000_000
    assert not validator.is_valid(broken)


def test_log_message_validates_against_the_shipped_log_schema():
    schema = json.loads(scene.log_schema_bytes())
    assert scene.log_schema_bytes() is scene.log_schema_bytes()  # cached
    shared = SHARED_SCHEMA.parent / "Log.json"
    if shared.exists():
        assert scene.log_schema_bytes() == shared.read_bytes()
    assert schema["title"] == scene.LOG_SCHEMA_NAME == "foxglove.Log"
    validator = jsonschema.Draft202012Validator(schema)
    line = scene.log_message(np.float64(12.25), scene.LOG_WARNING, "robot 3 contact", "robot/3")
    msg = _check(validator, line)
    assert msg == {"timestamp": {"sec": 12, "nsec": 250_000_000}, "level": 3, "message": "robot 3 contact",
                   "name": "robot/3", "file": "", "line": 0}
    levels = {alt["title"]: alt["const"] for alt in schema["properties"]["level"]["oneOf"]}
    assert (levels["DEBUG"], levels["INFO"], levels["WARNING"], levels["ERROR"]) == (
        scene.LOG_DEBUG, scene.LOG_INFO, scene.LOG_WARNING, scene.LOG_ERROR)
    assert not validator.is_valid({**msg, "level": 9})


def test_robots_are_drawn_rounded(validator):
    msg = _check(validator, scene.robots_update(0.1, [0], [1.23456789], [2.0000004], [0.300004], 0.15,
                                                ["driving"]))
    ent = msg["entities"][0]
    pos = ent["cylinders"][0]["pose"]["position"]
    assert (pos["x"], pos["y"]) == (1.2346, 2.0)
    assert ent["texts"][0]["pose"]["position"]["x"] == 1.2346
    q = ent["arrows"][0]["pose"]["orientation"]
    assert q["z"] == round(np.sin(0.150002), 6) and q["w"] == round(np.cos(0.150002), 6)
    assert q["z"] ** 2 + q["w"] ** 2 == pytest.approx(1.0, abs=1e-5)
