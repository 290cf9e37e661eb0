"""The fleet runtime end to end: real processes, real Zenoh on loopback, real MCAP files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from tests.e2e.conftest import alive, child_pids, interrupt
from voronav.tools.inprocess import run_inprocess
from voronav.tools.orchestrator import child_env
from voronav.tools.runfile import load_run, recompute_metrics
from voronav.world.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]
METRIC_KEYS = ("agents", "arrived", "collided", "deadlocked", "success_rate", "path_length", "makespan",
               "mean_time_to_goal", "min_separation", "replans", "bookings_granted", "bookings_denied",
               "bookings_expired", "messages_delivered", "messages_dropped", "tick_p50_ms", "tick_p99_ms",
               "sim_time", "died", "stalled", "robot_contact", "obstacle_contact")


def voronav(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    """The CLI as a user runs it, in its own process."""
    with tempfile.TemporaryDirectory() as elsewhere:  # not the repository: nothing may depend on the folder
        return subprocess.run([sys.executable, "-m", "voronav", *args], cwd=elsewhere, env=child_env(),
                              capture_output=True, text=True, timeout=timeout)


def last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def env1_runs(tmp_path_factory):
    """The 10-agent env1 demo run twice with the same seed, as processes, through `voronav run`: the second into
    the same recording and log folder as the first, whose leftovers (the service's journal above all, which once
    replayed the first run's bookings and clock into the second) are no part of it."""
    import shutil

    tmp = tmp_path_factory.mktemp("env1")
    mcap = tmp / "a.mcap"
    runs = []
    for name in ("a", "b"):
        proc = voronav("run", "env1", "--agents", "10", "--json", "--quiet", "-o", str(mcap))
        assert proc.returncode == 0, proc.stdout + proc.stderr
        kept = tmp / f"{name}-kept.mcap"  # the second run writes over the first's recording and picture
        shutil.copy(mcap, kept)
        shutil.copy(mcap.with_suffix(".png"), kept.with_suffix(".png"))
        runs.append((last_json(proc.stdout), kept, proc.stdout))
    service_log = (tmp / "a.logs" / "reservation.log").read_text()
    assert "recovered" not in service_log and "journal of run" not in service_log, service_log
    return runs


def test_env1_ten_agents_as_processes_succeed(env1_runs):
    doc, mcap, out = env1_runs[0]
    for key in ("agents", "collided", "deadlocked", "success_rate", "path_length", "makespan", "mcap"):
        assert key in doc, key
    assert doc["agents"] == 10 and doc["success_rate"] == 1.0 and doc["collided"] == 0
    assert doc["end_reason"] == "all arrived" and doc["malformed"] == 0
    assert Path(doc["mcap"]) == mcap.parent / "a.mcap"  # where `-o` said (kept: a copy, run b wrote there too)
    assert mcap.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"
    assert "success rate" in out  # the summary table is printed


def test_every_robot_process_reports_its_cpu_split(env1_runs):
    """The last line of each agent's log is its CPU split, which `voronav bench runtime` prints per robot-tick."""
    from voronav.tools.bench import agent_cpu

    doc, mcap, _ = env1_runs[1]
    cpu = agent_cpu(mcap.parent / "a.logs")
    assert cpu["agent_cpu_reports"] == doc["agents"] == 10
    assert cpu["agent_setup_cpu_s"] > 0 and cpu["agent_core_cpu_ms"] > 0 and cpu["agent_rest_cpu_ms"] > 0


def test_report_recomputes_what_run_printed(env1_runs):
    doc, mcap, _ = env1_runs[0]
    proc = voronav("report", str(mcap), "--json")
    assert proc.returncode == 0, proc.stderr
    rep = last_json(proc.stdout)
    for key in METRIC_KEYS:
        assert rep[key] == doc[key], key


def test_recording_reads_back_with_the_mcap_library(env1_runs):
    from mcap.reader import make_reader

    _, mcap, _ = env1_runs[0]
    with open(mcap, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic: ch for ch in summary.channels.values()}
        counts = {topics_id: n for topics_id, n in summary.statistics.channel_message_counts.items()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    for topic in ("/world/state", "/world/events", "/robot/0/step", "/robot/0/state", "/world/log",
                  "/radio/beacons", "/reservation/requests",
                  "/reservation/replies", "/run/summary", "/scene/robots", "/scene/corridors", "/scene/bvc",
                  "/scene/paths", "/scene/map"):
        assert topic in topics, topic
        assert counts.get(topics[topic].id, 0) > 0, topic
    assert topics["/scene/robots"].message_encoding == "json"
    assert summary.schemas[topics["/scene/robots"].schema_id].name == "foxglove.SceneUpdate"
    cfg = json.loads(meta["config"]["scenario"])
    assert cfg["name"] == "env1" and len(cfg["agents"]["list"]) == 10 and meta["config"]["runner"] == "processes"


def test_scene_topics_validate_against_foxglove_schema(env1_runs):
    import jsonschema
    from mcap.reader import make_reader

    _, mcap, _ = env1_runs[0]
    schema = json.loads((REPO / "world" / "data" / "foxglove" / "SceneUpdate.json").read_text())
    validator = jsonschema.Draft202012Validator(schema)
    seen: dict[str, int] = {}
    with open(mcap, "rb") as f:
        for _s, channel, message in make_reader(f).iter_messages(
                topics=["/scene/map", "/scene/robots", "/scene/paths", "/scene/bvc", "/scene/corridors"]):
            if seen.get(channel.topic, 0) >= 15:
                continue
            validator.validate(json.loads(message.data))
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    assert len(seen) == 5


def test_same_seed_twice_in_lockstep_gives_identical_trajectories(env1_runs):
    a, b = (load_run(m) for _, m, _ in env1_runs)
    assert a.poses.shape == b.poses.shape
    assert np.array_equal(a.poses, b.poses)
    assert env1_runs[0][0]["path_length"] == env1_runs[1][0]["path_length"]


def test_processes_give_the_in_process_trajectories(env1_runs):
    _, mcap, _ = env1_runs[0]
    run = load_run(mcap)
    ref = run_inprocess(load_scenario("env1", agents=10))
    assert ref.poses.shape == run.poses.shape
    assert np.array_equal(ref.poses, run.poses)
    assert ref.metrics.path_length == recompute_metrics(run).path_length


@pytest.mark.parametrize("delivery", ["tick", "cells"])
def test_lossy_jittered_channel_processes_match_in_process(fleet_factory, room, delivery):
    """The room scenario has 100 ms beacon delay, 50 ms jitter, 20 % loss and 100 ms reservation delay. The
    beacons ride in each robot's tick (one message per robot-tick) or in cell batches: the same run either way,
    and with ticks alone the world publishes one message per robot-tick."""
    fleet = fleet_factory(room, delivery=delivery)
    res = fleet.wait(180)
    assert res["ok"] and res["end_reason"] == "all arrived"
    assert res["delivery"] == delivery
    per_robot_tick = res["world_puts"] / res["robot_ticks"]
    assert per_robot_tick == 1.0 if delivery == "tick" else per_robot_tick > 1.0
    ref = run_inprocess(room)
    run = load_run(fleet.mcap)
    assert np.array_equal(ref.poses, run.poses)
    assert res["messages_dropped"] == ref.metrics.messages_dropped > 0


def test_malformed_messages_are_counted_and_change_nothing(fleet_factory, room):
    fleet = fleet_factory(room)
    assert fleet.progress.wait(120), "the run never started"
    k = fleet.keys
    junk = [b"", b"\x00\xff garbage", b"\x93\x01\xa4tick\x01", json.dumps({"v": 1}).encode()]
    for data in junk:
        for key in (k.step(0), k.step(3), k.tick(1), k.cell(0, 0), k.progress):
            fleet.router.put(key, data)
    replies = list(fleet.router.get(k.reservation, payload=b"\x01\x02", timeout=5.0))
    assert len(replies) == 1 and replies[0].err is not None
    assert "not msgpack" in json.loads(bytes(replies[0].err.payload))["error"]
    res = fleet.wait(180)
    # counted, and the run is marked degraded for them (what it did is the undisturbed run all the same)
    assert res["malformed"] >= len(junk) * 2 and not res["ok"]
    assert any("malformed or forged" in why for why in res["degraded"])
    ref = run_inprocess(room)
    assert np.array_equal(ref.poses, load_run(fleet.mcap).poses)


def test_reservation_state_readable_with_plain_get_and_dead_agent_released(fleet_factory):
    """Kill the robot holding a corridor booking: the others run to the end and its bookings are released."""
    sc = load_scenario("env1", agents=10)
    fleet = fleet_factory(sc)
    k = fleet.keys
    holder = None
    deadline = time.monotonic() + 180
    while holder is None and time.monotonic() < deadline:
        for reply in fleet.router.get(k.all_corridors, timeout=2.0):
            if reply.ok is None:
                continue
            state = json.loads(bytes(reply.ok.payload))
            assert {"corridor", "status", "direction", "start", "end", "holders"} <= set(state)
            if state["holders"]:
                holder = state["holders"][0]["robot"]
        if holder is None:
            fleet.progress.wait(0.2)
    assert holder is not None, "no robot ever held a corridor"
    victim = fleet.pid(f"agent-{holder}")
    os.kill(victim, signal.SIGKILL)
    released = False
    deadline = time.monotonic() + 20
    while not released and time.monotonic() < deadline:
        states = [json.loads(bytes(r.ok.payload)) for r in fleet.router.get(k.all_corridors, timeout=2.0)
                  if r.ok is not None]
        released = bool(states) and all(h["robot"] != holder for s in states for h in s["holders"])
        if not released:
            fleet.done.wait(0.2)
    assert released, "the dead robot's bookings were not released"
    res = fleet.wait(300)
    assert res["died"] == 1 and not res["ok"] and res["degraded"] == ["1 robots lost (their process died or "
                                                                    "stopped answering)"]
    codes = {n: p.returncode for n, p in fleet.children.procs.items()}
    assert codes.pop(f"agent-{holder}") == -signal.SIGKILL
    assert codes.pop("world") == 4  # degraded: a robot was lost
    assert all(c == 0 for c in codes.values()), codes
    run = load_run(fleet.mcap)
    died = [e for e in run.events if e["kind"] == "died"]
    assert [e["robot"] for e in died] == [holder]
    row = list(run.ids).index(holder)
    after = run.times >= died[0]["t"] + 0.5
    assert np.ptp(run.states["x"][after, row]) == 0.0  # it stopped where it was


def test_ctrl_c_leaves_no_child_and_a_readable_mcap(tmp_path):
    mcap = tmp_path / "int.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "voronav", "run", "env1", "--agents", "10", "--quiet",
                             "--json", "-o", str(mcap)], cwd=tmp_path, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not (mcap.exists() and mcap.stat().st_size > 0):
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.2)  # polling a file that appears once the run has started (bounded)
        assert mcap.exists(), "the run never started recording"
        kids = child_pids(proc.pid)
        assert len(kids) == 12  # world, reservation, 10 agents
        out, err = interrupt(proc, 90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err.decode()
    assert not [p for p in kids if alive(p)]
    run = load_run(mcap)
    assert run.summary.get("end_reason") == "interrupted" and len(run.times) >= 1
    # the partial summary says so, with its sim time; the picture is still drawn
    doc = last_json(out.decode())
    assert doc["interrupted"] is True and doc["sim_time"] == pytest.approx(float(run.times[-1]))
    assert "INTERRUPTED at" in out.decode() and "success rate (partial)" in out.decode()
    assert mcap.with_suffix(".png").read_bytes()[:4] == b"\x89PNG"


def test_realtime_mode_run_completes(tmp_path):
    mcap = tmp_path / "rt.mcap"
    proc = voronav("run", str(REPO / "tests" / "data" / "e2e_room.toml"), "--mode", "realtime", "--json",
                   "--quiet", "-o", str(mcap))
    assert proc.returncode == 0, proc.stdout + proc.stderr
    doc = last_json(proc.stdout)
    assert doc["mode"] == "realtime" and doc["end_reason"] == "all arrived" and doc["collided"] == 0
    # paced by the wall clock: the run took at least its simulated time
    assert doc["wall_time"] >= doc["sim_time"]


def test_a_run_that_could_not_be_made_leaves_only_its_logs(tmp_path):
    from voronav.tools.orchestrator import FleetOptions, run_fleet

    sc = load_scenario(str(REPO / "tests" / "data" / "e2e_room.toml"))
    mcap = tmp_path / "never.mcap"
    # the world gives up at once: no agent can be live 10 ms after it starts
    # (the agents give up on the world after 5 s)
    fr = run_fleet(sc, FleetOptions(mcap=mcap, start_timeout=5.0, extra_world_args=["--start-timeout", "0.01"]),
                   log=lambda m: None)
    assert fr.summary.ok is False and "never became live" in fr.summary.error
    assert not mcap.exists() and fr.summary.mcap is None
    logs = Path(fr.summary.logs)
    assert logs == mcap.with_suffix(".logs").absolute() and (logs / "world.log").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["never.logs"]
