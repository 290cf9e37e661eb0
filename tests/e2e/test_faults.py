"""Faults of the process runtime (issue 13): no orphans, no hangs."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time

import pytest

from tests.e2e.conftest import alive, child_pids
from voronav.tools.orchestrator import child_env, free_port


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
    """Each child of a run, waiting for a world that never comes (its longest wait), ends on a burst."""
    port = free_port()
    router = subprocess.Popen([sys.executable, "-m", "voronav", "router", "--listen", f"tcp/127.0.0.1:{port}"],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=child_env(),
                              start_new_session=True)
    extra = {"reservation": [], "agent": ["--id", "0"], "world": ["env1", "--agents", "2"]}[command]
    try:
        _wait_line(router, "listening")
        proc = subprocess.Popen([sys.executable, "-m", "voronav", command, *extra, "--run", "burst",
                                 "--connect", f"tcp/127.0.0.1:{port}"], stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, env=child_env(), start_new_session=True, cwd=tmp_path)
        try:
            time.sleep(3.0)  # into its wait for the run (what is measured is the exit after the burst, bounded)
            assert proc.poll() is None
            _burst(proc)
            assert proc.wait(timeout=15) in (0, 2, 3, 130)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    finally:
        router.kill()
        router.wait()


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
