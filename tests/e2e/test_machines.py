"""One fleet across two "machines": two network namespaces the test makes, joined by a veth pair, the world, the
service and half the robots on one side and the other half on the other; on the open bus a ``voronav router`` in
each (the second joins the first); on the authenticated bus either one router that checks every process, or a
router in each that checks its own machine's processes, the two joined by mutual TLS with the run's router
certificate. These are docs/runtime.md's several-machines recipes, command for command.

Needs root (or CAP_NET_ADMIN) and ``ip``; skipped with the reason where namespaces cannot be made.
"""

from __future__ import annotations

import json
import secrets
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.e2e.conftest import wait_for_line
from voronav.tools.orchestrator import Children
from voronav.world.auth import FleetAuth
from voronav.world.scenario import load_scenario

ROOM = Path(__file__).resolve().parent.parent / "data" / "e2e_room.toml"
PORT = 7447
ROUTERS_PORT = 7448  # where a router that checks logins admits the run's other routers (tls/)


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)


class TwoMachines:
    """Namespaces ``a`` and ``b`` with addresses ``addr_a`` and ``addr_b`` on one veth link; removed by close()."""

    def __init__(self) -> None:
        tag = secrets.token_hex(3)
        self.a, self.b = f"vnv-{tag}-a", f"vnv-{tag}-b"
        net = 16 + secrets.randbelow(200)  # 10.<net>.<sub>.0/30: private, and nothing else here uses it
        sub = secrets.randbelow(250)
        self.addr_a, self.addr_b = f"10.{net}.{sub}.1", f"10.{net}.{sub}.2"
        self.made: list[str] = []
        steps = [("netns", "add", self.a), ("netns", "add", self.b),
                 ("link", "add", f"{tag}a", "type", "veth", "peer", "name", f"{tag}b"),
                 ("link", "set", f"{tag}a", "netns", self.a), ("link", "set", f"{tag}b", "netns", self.b),
                 ("-n", self.a, "addr", "add", f"{self.addr_a}/30", "dev", f"{tag}a"),
                 ("-n", self.b, "addr", "add", f"{self.addr_b}/30", "dev", f"{tag}b"),
                 ("-n", self.a, "link", "set", f"{tag}a", "up"), ("-n", self.b, "link", "set", f"{tag}b", "up"),
                 ("-n", self.a, "link", "set", "lo", "up"), ("-n", self.b, "link", "set", "lo", "up")]
        for step in steps:
            done = _ip(*step)
            if done.returncode != 0:
                self.close()
                raise OSError(f"ip {' '.join(step)}: {done.stderr.strip() or done.returncode}")
            if step[:2] == ("netns", "add"):
                self.made.append(step[2])

    def prefix(self, ns: str) -> list[str]:
        return ["ip", "netns", "exec", ns]

    def close(self) -> None:
        for ns in self.made:  # deleting a namespace deletes the veth end inside it, and so the pair
            _ip("netns", "del", ns)
        self.made = []


@pytest.fixture
def machines():
    if shutil.which("ip") is None:
        pytest.skip("no `ip` command (iproute2): cannot make network namespaces")
    try:
        m = TwoMachines()
    except OSError as exc:
        pytest.skip(f"cannot make network namespaces here (needs root or CAP_NET_ADMIN): {exc}")
    yield m
    m.close()


@pytest.mark.parametrize("auth, two_routers", [(True, False), (False, True), (True, True)],
                         ids=["authenticated-one-router", "open-two-routers", "authenticated-two-routers"])
def test_one_fleet_across_two_network_namespaces(machines, tmp_path, auth, two_routers):
    """Open bus: a router on each machine, B's joining A's, each robot on its own machine's router. Authenticated
    bus with one router (on A) that checks every process; B's robots connect to it across the link. Authenticated
    bus with two: each checks its own machine's processes, B's joins A's over tls/ with the run's certificate."""
    sc = load_scenario(ROOM)
    n = len(sc.agents)
    assert n >= 2
    run = f"two-{secrets.token_hex(3)}"
    on_a, on_b = f"tcp/{machines.addr_a}:{PORT}", f"tcp/{machines.addr_b}:{PORT}"
    kids = Children(tmp_path)
    a, b = machines.prefix(machines.a), machines.prefix(machines.b)
    login: list[str] = []
    if auth:  # one fleet file, copied to both machines
        fleet = tmp_path / "fleet.json"
        FleetAuth.new(run, range(n)).to_file(fleet)
        login = ["--auth", str(fleet)]
    try:
        # machine A: its router, the world (which records the run) and the reservation service, robots 0..n/2-1
        routers_a = f"tls/{machines.addr_a}:{ROUTERS_PORT}"
        kids.spawn("router-a", ["router", "--listen", on_a, *(["--listen", routers_a] if auth and two_routers else []),
                                *login], prefix=a)
        wait_for_line(tmp_path / "router-a.log", "listening", 30)
        if two_routers:  # machine B: its router joins A's; robots n/2..n-1 connect to B's router only
            kids.spawn("router-b", ["router", "--listen", on_b, "--connect", routers_a if auth else on_a, *login],
                       prefix=b)
            wait_for_line(tmp_path / "router-b.log", "listening", 30)
        else:
            on_b = on_a  # the one router checks every login
        common = ["--run", run, *login]
        kids.spawn("world", ["world", str(ROOM), *common, "--connect", on_a, "--mcap", str(tmp_path / "two.mcap")],
                   prefix=a)
        kids.spawn("reservation", ["reservation", *common, "--connect", on_a, "--journal",
                                   str(tmp_path / "two.journal")], prefix=a)
        side = {}
        for i in range(n):
            side[i] = "a" if i < n // 2 else "b"
            kids.spawn(f"agent-{i}", ["agent", "--id", str(i), *common, "--connect", on_a if side[i] == "a" else on_b],
                       prefix=a if side[i] == "a" else b)
        assert kids.procs["world"].wait(timeout=240) == 0, (tmp_path / "world.log").read_text()
        for i in range(n):
            assert kids.procs[f"agent-{i}"].wait(timeout=30) == 0, (tmp_path / f"agent-{i}.log").read_text()
        assert kids.procs["reservation"].wait(timeout=30) == 0
        summary = json.loads((tmp_path / "world.log").read_text().strip().splitlines()[-1])
        assert summary["success_rate"] == 1.0, summary
        # B is another machine: its robots reached the world over the link (through B's router when open)
        probe = subprocess.run([*b, "python3", "-c", f"import socket; socket.create_connection(('{machines.addr_a}', "
                                f"{PORT}), timeout=5); print('ok')"], capture_output=True, text=True, timeout=30)
        assert probe.stdout.strip() == "ok"  # the link works both ways ...
        loopback = subprocess.run([*b, "python3", "-c", "import socket\ntry:\n socket.create_connection("
                                   f"('127.0.0.1', {PORT}), timeout=2); print('open')\nexcept OSError: print('shut')"],
                                  capture_output=True, text=True, timeout=30)
        assert loopback.stdout.strip() == "shut"  # ... and B's own loopback holds no router: B is another machine
    finally:
        kids.terminate(list(kids.procs), grace=5.0)
        kids.close()
