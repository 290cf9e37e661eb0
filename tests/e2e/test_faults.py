"""Faults of the process runtime (issue 13): no orphans, no hangs."""

from __future__ import annotations

import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from tests.e2e.conftest import alive, child_pids
from voronav.tools.inprocess import run_inprocess
from voronav.tools.orchestrator import child_env, free_port
from voronav.tools.runfile import load_run
from voronav.world.bus import BusError, open_session
from voronav.world.keys import Keys
from voronav.world.messages import (
    BOOK,
    FORWARD,
    RELEASE,
    Beacon,
    CellBatch,
    RequestBatch,
    ReservationRequest,
    StepReply,
    encode,
)
from voronav.world.scenario import load_scenario


def _start_run(tmp_path, agents: int = 4) -> tuple[subprocess.Popen, list[int]]:
    """``voronav run env1`` as processes, once it records (every child is up); (orchestrator, its children)."""
    mcap = tmp_path / "orphans.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "voronav", "run", "env1", "--agents", str(agents), "--quiet",
                             "-o", str(mcap)], cwd=tmp_path, env=child_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and not (mcap.exists() and mcap.stat().st_size > 0):
        assert proc.poll() is None, "the run ended before it started recording"
        time.sleep(0.1)  # polling a file that appears once the run has started (bounded)
    kids = child_pids(proc.pid)
    assert len(kids) == agents + 2, kids  # world, reservation, the agents
    return proc, kids


def test_every_child_exits_within_2_s_of_its_orchestrators_kill_9(tmp_path):
    proc, kids = _start_run(tmp_path)
    try:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10 and any(alive(p) for p in kids):
            time.sleep(0.02)  # polling /proc (bounded)
        took = time.monotonic() - t0
    finally:
        for p in kids:  # whatever is left, by pid
            if alive(p):
                os.kill(p, signal.SIGKILL)
    assert not [p for p in kids if alive(p)]
    assert took <= 2.0, f"the last child exited {took:.2f} s after the orchestrator died"


def _burst(proc: subprocess.Popen, n: int = 20, seed: int = 0) -> None:
    rng = random.Random(seed)
    for _ in range(n):
        if proc.poll() is not None:
            return
        proc.send_signal(rng.choice((signal.SIGINT, signal.SIGTERM)))
        time.sleep(rng.uniform(0.0, 0.02))  # random gaps between the signals of the burst


def _wait_line(proc: subprocess.Popen, text: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if text in line:
            return
        assert line or proc.poll() is None, f"exited before printing {text!r}"
    raise AssertionError(f"no {text!r} within {timeout} s")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_burst_of_20_signals_never_hangs_the_router(seed):
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "voronav", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=child_env(),
                            start_new_session=True)
    try:
        _wait_line(proc, "listening")
        _burst(proc, seed=seed)
        assert proc.wait(timeout=10) in (0, 130)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("command", ["reservation", "agent", "world"])
def test_a_burst_of_20_signals_never_hangs_a_child_process(command, tmp_path):
    """Each child of a run, in its wait for a run that never starts (its longest wait), ends on a burst."""
    from voronav.tools.orchestrator import open_router

    router, endpoint = open_router()
    keys = Keys("burst")
    asked = threading.Event()  # the agent and the service ask for the run info: answered by nobody
    q = router.declare_queryable(keys.scenario, lambda _query: asked.set())
    extra = {"reservation": [], "agent": ["--id", "0"], "world": ["env1", "--agents", "2"]}[command]
    proc = subprocess.Popen([sys.executable, "-m", "voronav", command, *extra, "--run", keys.run,
                             "--connect", endpoint], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=child_env(), start_new_session=True, cwd=tmp_path)
    try:
        if command == "world":  # it serves the run info itself and waits for agents: its token says it is there
            deadline = time.monotonic() + 60
            while not list(router.liveliness().get(keys.alive_world, timeout=1.0)):
                assert time.monotonic() < deadline and proc.poll() is None, "the world never came up"
        else:
            assert asked.wait(60), f"{command} never asked for the run info"
        assert proc.poll() is None
        _burst(proc)
        assert proc.wait(timeout=15) in (0, 2, 3, 130)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        q.undeclare()
        router.close()


def test_a_burst_of_20_signals_ends_a_fleet_run_and_every_child(tmp_path):
    proc, kids = _start_run(tmp_path)
    try:
        _burst(proc, seed=3)
        assert proc.wait(timeout=90) == 130
        deadline = time.monotonic() + 10  # the orchestrator waited for its children: all gone already
        left = [p for p in kids if alive(p)]
        while left and time.monotonic() < deadline:
            time.sleep(0.05)  # polling /proc (bounded)
            left = [p for p in kids if alive(p)]
        assert not left, left
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for p in kids:
            if alive(p):
                os.kill(p, signal.SIGKILL)


# ---------------------------------------------------------------------------------------------- forgeries
def _router(auth_file) -> tuple[subprocess.Popen, str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "voronav", "router", "--listen", endpoint, "--auth", str(auth_file)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=child_env(),
                            start_new_session=True)
    _wait_line(proc, "listening")
    return proc, endpoint


def _forge(session, keys, robots, stop) -> dict[str, int]:
    """Every forgery of issue 13's table, again and again until ``stop``: what got an answer."""
    answered = {"reservation": 0, "corridor state": 0}
    forged_step = encode(StepReply(3, 5, 0.5, 1.0, 3.0, Beacon(3, 9, 0.5, 0.0, 0.0, 0.0, 1.0, 0.0, 0.3), [], None,
                                   0.0, 0, 0, 0, 0, [], [], []))
    garbage_cell = encode(CellBatch(5, 0.5, 0, 0, [Beacon(999, 1, 0.5, 1.0, 1.0, 0.0, 0.0, 0.0, 0.3)], [[0, 1]]))
    while not stop.is_set():
        session.put(keys.result, b"x")
        session.put(keys.step(3), forged_step)
        session.put(keys.cell(0, 0), garbage_cell)
        for req in (ReservationRequest(999, 1, 0.0, "f-999", BOOK, 0, FORWARD, 0.0, 100.0),
                    ReservationRequest(robots[1], 1, 0.0, "f-rel", RELEASE, 0, FORWARD, 0.0, 0.0)):
            answered["reservation"] += sum(r.ok is not None for r in session.get(keys.reservation, payload=encode(req),
                                                                                 timeout=0.5))
        batch = RequestBatch(1e9, [ReservationRequest(robots[0], 2, 1e9, "f-t", BOOK, 1, FORWARD, 1e9, 1e9 + 9)])
        answered["reservation"] += sum(r.ok is not None for r in session.get(keys.reservation, payload=encode(batch),
                                                                             timeout=0.5))
        stop.wait(0.2)
    return answered


def test_an_insider_with_a_robots_credentials_cannot_forge_anything(tmp_path):
    """On an authenticated router the strongest outsider is a robot's own login: it tries every forgery of the
    issue's table for the whole run. None is delivered, and the run is the undisturbed one (lockstep: the same
    trajectories as in-process). A client without credentials cannot even connect."""
    from voronav.world.auth import FleetAuth

    sc = load_scenario("env1", agents=4)
    auth_file = FleetAuth.new("forge-test", [a.id for a in sc.agents]).to_file(tmp_path / "fleet.json")
    auth = FleetAuth.from_file(auth_file)
    router, endpoint = _router(auth_file)
    mcap = tmp_path / "forge.mcap"
    try:
        with pytest.raises(BusError, match="without credentials"):
            open_session(endpoint)
        run = subprocess.Popen([sys.executable, "-m", "voronav", "run", "env1", "--agents", "4", "--connect",
                                endpoint, "--auth", str(auth_file), "-o", str(mcap), "--quiet", "--json"],
                               cwd=tmp_path, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               start_new_session=True)
        with open_session(endpoint, credentials=auth.credentials("agent-0")) as attacker:
            stop = threading.Event()
            answered: dict = {}
            th = threading.Thread(target=lambda: answered.update(_forge(attacker, Keys(auth.run), [0, 1], stop)),
                                  daemon=True)
            th.start()
            try:
                out, err = run.communicate(timeout=300)
            finally:
                stop.set()
                th.join(timeout=30)
                if run.poll() is None:
                    run.kill()
                    run.wait()
    finally:
        router.kill()
        router.wait()
    assert run.returncode == 0, err.decode()[-2000:]
    assert answered == {"reservation": 0, "corridor state": 0}
    doc = json.loads(out.decode().strip().splitlines()[-1])
    assert doc["success_rate"] == 1.0 and doc["malformed"] == 0  # nothing forged even reached the world
    got = load_run(mcap)
    ref = run_inprocess(sc)
    np.testing.assert_array_equal(got.states["x"], ref.poses[:, :, 0])
    np.testing.assert_array_equal(got.states["y"], ref.poses[:, :, 1])


# ---------------------------------------------------------------------------------------------- service kills
def _cmdline(pid: int) -> str:
    try:
        return open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _opposite_ends_inside(run, corridors) -> list[tuple[int, float]]:
    """(corridor, t) whenever two robots that entered one corridor from its two ends are inside it together,
    from the recorded poses."""
    from shapely import contains_xy

    xs, ys = run.states["x"], run.states["y"]
    bad = []
    for c in corridors:
        a, b = np.asarray(c.ends[0]), np.asarray(c.ends[1])
        inside = contains_xy(c.line.buffer(c.width / 2, cap_style="flat"), xs, ys)  # (T, N)
        entered_from = np.zeros(xs.shape[1], int)  # 0 outside; 1: end a; 2: end b
        for k in range(xs.shape[0]):
            for i in np.flatnonzero(inside[k] & (entered_from == 0)):
                p = np.array([xs[k, i], ys[k, i]])
                entered_from[i] = 1 if np.hypot(*(p - a)) <= np.hypot(*(p - b)) else 2
            entered_from[~inside[k]] = 0
            if (entered_from == 1).any() and (entered_from == 2).any():
                bad.append((c.id, float(run.times[k])))
    return bad


def test_the_service_killed_at_several_moments_is_restarted_from_its_journal(tmp_path):
    """kill -9 of the reservation service three times during an env1 run of 10 robots: the orchestrator restarts
    it from its journal each time, each restart recovers every record written before, every robot arrives, and
    the recorded poses never show two robots inside one corridor from opposite ends."""
    from voronav.reservation.journal import journal_run, read_records
    from voronav.world.corridors import scenario_corridors

    mcap = tmp_path / "kills.mcap"
    logs = mcap.with_suffix(".logs")
    proc = subprocess.Popen([sys.executable, "-m", "voronav", "run", "env1", "--agents", "10", "--quiet", "--json",
                             "-o", str(mcap)], cwd=tmp_path, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    at_kill = []
    try:
        deadline = time.monotonic() + 300
        kills = 0
        next_kill = 0.0
        journal = logs / "reservation.journal"
        while proc.poll() is None and time.monotonic() < deadline and kills < 3:
            time.sleep(0.1)  # polling for the next moment to kill at (bounded by deadline)
            # a moment with bookings in place: a few more journal records than at the last kill, seconds later
            if time.monotonic() < next_kill or len(read_records(journal)[0]) < (at_kill[-1] if at_kill else 0) + 4:
                continue
            service_log = logs / "reservation.log"
            if not service_log.exists() or service_log.read_text().count("serving") < kills + 1:
                continue  # the restarted service is not serving yet: kill the one that is, not one starting
            svc = [p for p in child_pids(proc.pid) if " reservation " in _cmdline(p) and alive(p)]
            if not svc:
                continue
            os.kill(svc[0], signal.SIGKILL)
            while alive(svc[0]):
                time.sleep(0.01)  # bounded: a killed process is reaped at once
            records = read_records(logs / "reservation.journal")[0]
            at_kill.append(len(records) - (journal_run(records) is not None))  # the run's record is no table's
            kills += 1
            next_kill = time.monotonic() + 1.0
        out, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err.decode()[-2000:]
    assert len(at_kill) == 3 and at_kill[0] > 0
    doc = json.loads(out.decode().strip().splitlines()[-1])
    assert doc["success_rate"] == 1.0 and doc["service_restarts"] == 3 and doc["service_failures"] == 0
    log = (logs / "reservation.log").read_text()
    recovered = [int(m) for m in re.findall(r"recovered (\d+) journal records", log)]
    assert recovered == at_kill, (recovered, at_kill)
    run = load_run(mcap)
    assert _opposite_ends_inside(run, scenario_corridors(load_scenario("env1", agents=10))) == []


def test_a_world_killed_mid_run_leaves_a_cut_recording_that_reports(tmp_path):
    """kill -9 of the world: the orchestrator exits too (degraded, exit 4) with the metrics read back from the
    recording up to the world's death, and `voronav report` reads the cut file and says when it was cut."""
    mcap = tmp_path / "world-killed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "voronav", "run", "env1", "--agents", "4", "--quiet", "--json",
                             "-o", str(mcap)], cwd=tmp_path, env=child_env(), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, start_new_session=True)
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not (mcap.exists() and mcap.stat().st_size > 200_000):
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.1)  # polling a file that grows as the run goes (bounded)
        world = [p for p in child_pids(proc.pid) if " world " in _cmdline(p)]
        assert len(world) == 1
        size = mcap.stat().st_size
        while time.monotonic() < deadline and mcap.stat().st_size == size:
            time.sleep(0.1)  # polling for the next flush, so that what is killed has flushed mid-run (bounded)
        os.kill(world[0], signal.SIGKILL)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 4, err.decode()[-2000:]
    doc = json.loads(out.decode().strip().splitlines()[-1])
    assert doc["end_reason"] == "world died" and doc["cut_short"] and not doc["ok"]
    assert any("the world died" in why for why in doc["degraded"])
    rep = subprocess.run([sys.executable, "-m", "voronav", "report", str(mcap), "--json"], capture_output=True,
                         text=True, env=child_env(), timeout=120)
    assert rep.returncode == 0 and "cut short at t = " in rep.stderr
    assert json.loads(rep.stdout.strip().splitlines()[-1])["cut_at"] == pytest.approx(doc["cut_at"])


def test_a_robot_that_is_slow_is_waited_for_not_declared_dead(fleet_factory):
    """SIGSTOP one agent for 6 s mid-run (its liveliness stays up: the link lease is longer), then SIGCONT: the
    lockstep world warns and waits, nobody dies, and the run is the undisturbed one."""
    sc = load_scenario("env1", agents=4)
    fleet = fleet_factory(sc)
    assert fleet.progress.wait(120), "the run never started"
    victim = fleet.pid("agent-2")
    os.kill(victim, signal.SIGSTOP)
    try:
        time.sleep(6.0)  # the stall being tested (bounded)
    finally:
        os.kill(victim, signal.SIGCONT)
    res = fleet.wait(300)
    assert res["ok"] and res["died"] == 0 and res["slow_ticks"] >= 1 and res["success_rate"] == 1.0
    assert "still waiting for robots [2]" in fleet.log("world")
    np.testing.assert_array_equal(load_run(fleet.mcap).poses, run_inprocess(sc).poses)


def test_a_spawned_process_retries_connecting_until_the_router_is_up():
    """A router that comes up 1.5 s late (a machine under load): the session opens on a later try."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    started: list = []

    def later():
        time.sleep(1.5)  # the late router being tested
        import zenoh

        from voronav.world.bus import zenoh_config

        started.append(zenoh.open(zenoh_config(mode="router", listen=endpoint)))

    th = threading.Thread(target=later, daemon=True)
    th.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(BusError):  # without retries: at once
            open_session(endpoint)
        assert time.monotonic() - t0 < 1.5
        with open_session(endpoint, retry_until=time.monotonic() + 20) as session:
            assert session is not None
        assert time.monotonic() - t0 >= 1.5
    finally:
        th.join(timeout=10)
        for r in started:
            r.close()
