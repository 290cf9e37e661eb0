"""Routers that check logins, joined (issue 15, several machines): two real ``voronav router`` processes on
loopback, B joining A over mutual TLS with the run's router certificate. A robot logged in on B reaches the world
logged in on A and back; B still checks its own robots; a router with another fleet file of the same run id (a
certificate from another authority) relays nothing into A."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest

from tests.e2e.conftest import wait_for_line
from voronav.tools.orchestrator import Children, child_env, free_port
from voronav.world.auth import FleetAuth
from voronav.world.bus import open_session
from voronav.world.keys import Keys

RUN = "peer-test"


class Inbox:
    """Payloads heard on one key expression, with a bounded wait for a given one."""

    def __init__(self, session, key: str) -> None:
        self.got: list[tuple[str, bytes]] = []
        self.cv = threading.Condition()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self.cv:
            self.got.append((str(sample.key_expr), bytes(sample.payload.to_bytes())))
            self.cv.notify_all()

    def wait_for(self, payload: bytes, timeout: float) -> bool:
        with self.cv:
            return self.cv.wait_for(lambda: any(p == payload for _, p in self.got), timeout)


class Routers(Children):
    """``voronav router`` children (ended by pid), each started once its log says it listens."""

    def start(self, name: str, *args: str) -> None:
        self.spawn(name, ["router", *args])
        wait_for_line(self.logs / f"{name}.log", "listening", 30)


@pytest.fixture
def routers(tmp_path):
    r = Routers(tmp_path)
    yield r
    r.terminate(list(r.procs), grace=10.0)
    r.close()


def _until_heard(send, inbox: Inbox, tag: bytes, timeout: float = 30.0) -> bool:
    """Send ``tag`` again and again until ``inbox`` hears it (the routers' link comes up in its own time)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        send(tag)
        if inbox.wait_for(tag, 0.25):
            return True
    return False


def test_two_authenticating_routers_admit_each_other_by_the_runs_certificate(tmp_path, routers):
    auth = FleetAuth.new(RUN, range(3))
    fleet = auth.to_file(tmp_path / "fleet.json")
    k = Keys(RUN)
    on_a, tls_a, on_b = (f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}",
                         f"tcp/127.0.0.1:{free_port()}")
    routers.start("router-a", "--listen", on_a, "--listen", tls_a, "--auth", str(fleet))
    routers.start("router-b", "--listen", on_b, "--connect", tls_a, "--auth", str(fleet))
    assert "other routers of the run by its certificate" in (tmp_path / "router-b.log").read_text()
    with open_session(on_a, credentials=auth.credentials("world")) as world, \
            open_session(on_b, credentials=auth.credentials("agent-1")) as robot:
        steps, ticks = Inbox(world, k.all_steps), Inbox(robot, k.tick(1))
        # robot 1 on B -> the world on A, and the world's tick for robot 1 back to B: the routers relay both ways
        assert _until_heard(lambda t: robot.put(k.step(1), t), steps, b"step of 1 from B")
        assert _until_heard(lambda t: world.put(k.tick(1), t), ticks, b"tick for 1 from A")
        # B checks its own robots: robot 1 cannot speak for robot 0, though the routers trust each other
        for _ in range(5):
            robot.put(k.step(0), b"forged step of 0")
        assert _until_heard(lambda t: robot.put(k.step(1), t), steps, b"after the forgery")
        assert not any(p == b"forged step of 0" for _, p in steps.got)

        # a router with another fleet file of the same run id: the same names, a certificate of another authority
        other = FleetAuth.new(RUN, range(3))
        other_file = other.to_file(tmp_path / "other.json")
        on_c = f"tcp/127.0.0.1:{free_port()}"
        routers.start("router-c", "--listen", on_c, "--connect", tls_a, "--auth", str(other_file))
        with open_session(on_c, credentials=other.credentials("agent-2")) as intruder:
            deadline = time.monotonic() + 5.0  # C retries its link all the while; the legit path keeps flowing
            n = 0
            while time.monotonic() < deadline:
                intruder.put(k.step(2), b"step of 2 through C")
                n += 1
                assert _until_heard(lambda t: robot.put(k.step(1), t), steps, f"legit {n}".encode())
        assert not any(p == b"step of 2 through C" for _, p in steps.got)
        assert all(key == k.step(1) for key, _ in steps.got), {key for key, _ in steps.got}


def test_router_endpoints_that_cannot_work_are_named(tmp_path):
    auth = FleetAuth.new(RUN, range(2))
    fleet = auth.to_file(tmp_path / "fleet.json")
    old = json.loads(fleet.read_text())
    del old["tls"], old["passwords"]["router"]
    (tmp_path / "old.json").write_text(json.dumps(old))

    def router(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "voronav", "router", *args], capture_output=True, text=True,
                              env=child_env(), timeout=60)

    tcp, tls = f"tcp/127.0.0.1:{free_port()}", f"tls/127.0.0.1:{free_port()}"
    joined_by_tcp = router("--listen", tcp, "--connect", f"tcp/127.0.0.1:{free_port()}", "--auth", str(fleet))
    assert joined_by_tcp.returncode == 2 and "join each other over tls/" in joined_by_tcp.stderr
    unauthenticated_tls = router("--listen", tls)
    assert unauthenticated_tls.returncode == 2 and "give --auth FLEET.json" in unauthenticated_tls.stderr
    older_file = router("--listen", tcp, "--listen", tls, "--auth", str(tmp_path / "old.json"))
    assert older_file.returncode == 2 and "make a new one with `voronav auth new`" in older_file.stderr
