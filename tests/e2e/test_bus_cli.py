"""The process commands against a router the test opens, as on several machines (--connect), and their errors."""

import json
import subprocess
import sys
import tempfile
from pathlib import Path

from voronav.tools.orchestrator import child_env, open_router

REPO = Path(__file__).resolve().parents[2]
ROOM = REPO / "tests" / "data" / "e2e_room.toml"


def voronav(*args, timeout=180.0):
    with tempfile.TemporaryDirectory() as elsewhere:  # not the repository: nothing may depend on the folder
        return subprocess.run([sys.executable, "-m", "voronav", *args], cwd=elsewhere, env=child_env(),
                              capture_output=True, text=True, timeout=timeout)


def test_run_against_an_existing_router(tmp_path):
    router, endpoint = open_router()
    try:
        proc = voronav("run", str(ROOM), "--connect", endpoint, "--run", "on-router", "--json", "--quiet",
                       "-o", str(tmp_path / "r.mcap"))
    finally:
        router.close()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert doc["run"] == "on-router" and doc["success_rate"] == 1.0


def test_bad_endpoint_is_named():
    proc = voronav("world", "env1", "--run", "x", "--connect", "localhost")
    assert proc.returncode == 2 and "endpoint 'localhost' is not valid" in proc.stderr


def test_unreachable_router_is_one_line_not_a_hang():
    from voronav.tools.orchestrator import free_port

    refused = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    for args in (("agent", "--id", "0", "--run", "x"), ("run", str(ROOM), "--quiet")):
        proc = voronav(*args, "--connect", refused, timeout=60)
        assert proc.returncode == 3, proc.stderr  # could not be made
        lines = proc.stderr.strip().splitlines()
        assert lines[-1].startswith(f"voronav: error: cannot reach the Zenoh router at {refused}: "), lines
        assert "refused" in lines[-1] and ".rs" not in proc.stderr and "Traceback" not in proc.stderr


def test_port_out_of_range_is_named():
    proc = voronav("run", str(ROOM), "--connect", "tcp/127.0.0.1:70000")
    assert proc.returncode == 2 and "port 70000 is out of range (1-65535)" in proc.stderr


def test_agent_of_a_run_nobody_serves_gives_up():
    router, endpoint = open_router()
    try:
        proc = voronav("agent", "--id", "0", "--run", "no-such-run", "--connect", endpoint, "--timeout", "1")
    finally:
        router.close()
    assert proc.returncode == 2 and "nobody answers" in proc.stdout + proc.stderr


def test_bad_run_id_is_named():
    proc = voronav("run", str(ROOM), "--run", "bad id!")
    assert proc.returncode == 2 and "run id 'bad id!' is not valid" in proc.stderr


def test_a_whole_run_on_a_voronav_router(tmp_path):
    """The several-machines recipe of the README on one machine: router, world, service, agents, by hand."""
    import time

    from voronav.tools.orchestrator import Children, free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    kids = Children(tmp_path)
    try:
        kids.spawn("router", ["router", "--listen", endpoint])
        common = ["--run", "by-hand", "--connect", endpoint]
        deadline = time.monotonic() + 30
        while "listening" not in (tmp_path / "router.log").read_text() and time.monotonic() < deadline:
            time.sleep(0.1)  # polling the router's log line, bounded
        kids.spawn("world", ["world", str(ROOM), *common, "--mcap", str(tmp_path / "h.mcap")])
        kids.spawn("reservation", ["reservation", *common])
        for i in range(4):
            kids.spawn(f"agent-{i}", ["agent", "--id", str(i), *common])
        assert kids.procs["world"].wait(timeout=180) == 0, (tmp_path / "world.log").read_text()
        for i in range(4):
            assert kids.procs[f"agent-{i}"].wait(timeout=30) == 0
        assert kids.procs["reservation"].wait(timeout=30) == 0
        summary = json.loads((tmp_path / "world.log").read_text().strip().splitlines()[-1])
        assert summary["success_rate"] == 1.0 and (tmp_path / "h.mcap").stat().st_size > 0
    finally:
        kids.terminate(list(kids.procs), grace=5.0)
        kids.close()


def test_sweep_as_fleets_of_processes_equals_in_process(tmp_path):
    """`voronav sweep --processes` runs each point as a real fleet; its rows equal the in-process sweep's."""
    from voronav.tools.sweep import read_rows

    grid = ["--env", str(ROOM), "--variants", "full", "--delay", "100", "--loss", "0.2", "--seeds", "0",
            "--quiet"]
    procs = voronav("sweep", *grid, "--processes", "-o", str(tmp_path / "p.csv"))
    assert procs.returncode == 0, procs.stdout + procs.stderr
    inproc = voronav("sweep", *grid, "-o", str(tmp_path / "i.csv"))
    assert inproc.returncode == 0, inproc.stdout + inproc.stderr
    (p,), (i,) = read_rows(tmp_path / "p.csv"), read_rows(tmp_path / "i.csv")
    assert p["runner"] == "processes" and i["runner"] == "inprocess"
    assert p["messages_dropped"] > 0  # the lossy radio was in play
    for key in ("success_rate", "arrived", "collided", "deadlocked", "path_length", "makespan", "min_separation",
                "messages_delivered", "messages_dropped", "bookings_granted"):
        assert p[key] == i[key], key
    assert Path(p["mcap"]).is_file()
