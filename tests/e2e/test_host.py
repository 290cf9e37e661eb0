"""Robot processes forked from one host (agent/host.py): the same run as one interpreter per robot, each robot its
own process, nothing left behind when the orchestrator dies."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tests.e2e.conftest import alive, child_pids
from voronav.agent.host import read_exit_codes, read_pids
from voronav.tools.inprocess import run_inprocess
from voronav.tools.orchestrator import child_env
from voronav.tools.runfile import load_run
from voronav.world.scenario import load_scenario


def _run(tmp_path: Path, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "voronav", "run", "env1", "--agents", "6", "--quiet", "--json",
                             "-o", str(tmp_path / "host.mcap"), *extra], cwd=tmp_path, env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)


def test_forked_robots_run_the_in_process_run_each_in_its_own_process(tmp_path):
    proc = _run(tmp_path, "--agent-host", "fork")
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()[-2000:]
    doc = json.loads(out.decode().strip().splitlines()[-1])
    assert doc["success_rate"] == 1.0
    logs = tmp_path / "host.logs"
    pids = read_pids(logs)
    assert sorted(pids) == list(range(6)) and len(set(pids.values())) == 6  # six processes, one per robot
    assert read_exit_codes(logs) == {r: 0 for r in range(6)}
    for r in range(6):
        assert (logs / f"agent-{r}.log").exists()
    ref = run_inprocess(load_scenario("env1", agents=6))
    assert np.array_equal(ref.poses, load_run(tmp_path / "host.mcap").poses)


def test_forked_robots_end_when_their_orchestrator_is_killed(tmp_path):
    proc = _run(tmp_path, "--agent-host", "fork")
    logs, mcap = tmp_path / "host.logs", tmp_path / "host.mcap"
    robots: list[int] = []
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not (mcap.exists() and mcap.stat().st_size > 0):
            assert proc.poll() is None, proc.stderr.read().decode()
            time.sleep(0.1)  # polling a file that appears once the run has started (bounded)
        robots = list(read_pids(logs).values())
        kids = child_pids(proc.pid)
        assert len(robots) == 6 and len(kids) == 3  # world, service, the host; the robots are the host's
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 15 and any(alive(p) for p in robots + kids):
            time.sleep(0.02)  # polling /proc (bounded)
        took = time.monotonic() - t0
    finally:
        for p in robots + child_pids(proc.pid):
            if alive(p):
                os.kill(p, signal.SIGKILL)
    assert not [p for p in robots if alive(p)]
    assert took <= 6.0, f"the last robot exited {took:.2f} s after the orchestrator died"  # two watchdog hops


def test_bad_robot_ids_are_named():
    proc = subprocess.run([sys.executable, "-m", "voronav", "agents", "--ids", "3-1", "--run", "x", "--connect",
                           "tcp/127.0.0.1:7447", "--logs", "/tmp"], env=child_env(), capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "expected robot ids like 0-9,12, got '3-1'" in proc.stderr
