"""Real processes over real Zenoh on loopback: a router in the test process, the world, the reservation
service and one process per robot, spawned and ended by pid (tools.orchestrator.Children)."""

from __future__ import annotations

import json
import os
import secrets
import signal
import threading
import time
from pathlib import Path

import pytest

from voronav.tools.orchestrator import Children, open_router
from voronav.world.keys import Keys
from voronav.world.scenario import Scenario, load_scenario, scenario_to_dict

DATA = Path(__file__).resolve().parent.parent / "data"
ROOM = DATA / "e2e_room.toml"


def child_pids(pid: int) -> list[int]:
    """Pids whose parent is ``pid`` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        fields = text[text.rindex(")") + 2:].split()
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def wait_for_line(log: Path, text: str, timeout: float) -> None:
    """Poll a child's log until it says ``text`` (bounded by ``timeout`` s)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:  # polling the log, bounded
        if log.exists() and text in log.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f"{log.name} never said {text!r}: {log.read_text() if log.exists() else '(no log)'}")


def wait_for_children(proc, n: int, timeout: float) -> None:
    """Poll until ``proc`` has ``n`` children (a pool's workers: its runs are submitted as they start), bounded
    by ``timeout`` s; ``proc`` must still be running then."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None and len(child_pids(proc.pid)) < n:
        time.sleep(0.05)  # polling /proc, bounded
    assert proc.poll() is None, proc.communicate()


def interrupt(proc, timeout: float, *, until: str | None = None, group: bool = False):
    """SIGINT to ``proc`` alone (as `kill -INT` sends it), or to its process group (``group``: as a terminal's
    Ctrl-C; ``proc`` must have its own session), then its (stdout, stderr) once it exits within ``timeout`` s;
    killed by pid if it does not. ``until``: what ``proc`` says on stderr when it has taken the signal; not said
    within 3 s (a signal that came while it could not take it), the signal is sent again, up to five times."""
    out: list = []
    err: list = []
    empty = "" if proc.text_mode else b""
    readers = [threading.Thread(target=lambda s=stream, b=buf: b.extend(s), daemon=True)
               for stream, buf in ((proc.stdout, out), (proc.stderr, err)) if stream is not None]
    for r in readers:
        r.start()
    try:
        for _ in range(5 if until else 1):
            if group:
                os.killpg(proc.pid, signal.SIGINT)
            else:
                os.kill(proc.pid, signal.SIGINT)
            deadline = time.monotonic() + 3
            while until and time.monotonic() < deadline and proc.poll() is None and until not in empty.join(err):
                time.sleep(0.05)  # polling what it has said so far, bounded
            if not until or until in empty.join(err) or proc.poll() is not None:
                break
        proc.wait(timeout=timeout)
        for r in readers:
            r.join(timeout=10)
        return empty.join(out), empty.join(err)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return text[text.rindex(")") + 2:].split()[0] != "Z"


class Fleet:
    """A run whose processes the test starts itself, as a user on several machines would (``--connect``)."""

    def __init__(self, tmp: Path, sc: Scenario, *, mode: str = "lockstep", start: bool = True,
                 delivery: str = "tick") -> None:
        self.sc = sc
        self.router, self.endpoint = open_router()
        self.run = f"e2e-{secrets.token_hex(3)}"
        self.keys = Keys(self.run)
        self.mcap = tmp / f"{self.run}.mcap"
        self.logs = tmp / f"{self.run}.logs"
        self.logs.mkdir()
        resolved = self.logs / "scenario.json"
        resolved.write_text(json.dumps(scenario_to_dict(sc)))
        self.result: dict = {}
        self.done = threading.Event()
        self.progress = threading.Event()
        self._subs = [self.router.declare_subscriber(self.keys.result, self._on_result),
                      self.router.declare_subscriber(self.keys.progress, lambda _s: self.progress.set())]
        self.children = Children(self.logs)
        common = ["--run", self.run, "--connect", self.endpoint]
        if start:
            self.children.spawn("reservation", ["reservation", *common])
            self.children.spawn("world", ["world", "--resolved", str(resolved), *common, "--mode", mode,
                                          "--mcap", str(self.mcap), "--agent-timeout", "60",
                                          "--delivery", delivery])
            for a in sc.agents:
                self.children.spawn(f"agent-{a.id}", ["agent", "--id", str(a.id), *common])

    def _on_result(self, sample) -> None:
        self.result.update(json.loads(bytes(sample.payload)))
        self.done.set()

    def pid(self, name: str) -> int:
        return self.children.procs[name].pid

    def wait(self, timeout: float) -> dict:
        """The world's result (bounded wait), after every child has exited by itself."""
        assert self.done.wait(timeout), f"no result within {timeout} s; logs in {self.logs}"
        deadline = time.monotonic() + 30
        for p in self.children.procs.values():
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        return self.result

    def log(self, name: str) -> str:
        return (self.logs / f"{name}.log").read_text()

    def close(self) -> None:
        self.children.terminate(list(self.children.procs), grace=5.0)
        self.children.close()
        for s in self._subs:
            s.undeclare()
        self.router.close()


@pytest.fixture
def fleet_factory(tmp_path):
    made: list[Fleet] = []

    def make(sc: Scenario, **kw) -> Fleet:
        f = Fleet(tmp_path, sc, **kw)
        made.append(f)
        return f

    yield make
    for f in made:
        f.close()


@pytest.fixture(scope="session")
def room() -> Scenario:
    return load_scenario(ROOM)
