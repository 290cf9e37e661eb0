"""Many robot processes from one fork server (``voronav agents --ids ...``): each robot is still its own OS
process, running exactly what ``voronav agent`` runs, but forked from a process that has already imported the
code instead of started from scratch.

Why: a started robot process spends ~41 MB of private memory on its imports alone (numpy 8, scipy's csgraph with
the sparse and dense linear algebra it pulls in 18, the rest of the code 8, shapely and zenoh 2); forked after
those imports (and ``gc.freeze()``, so the collector does not dirty the shared pages), a robot starts with ~15 MB
of its own and shares the rest copy-on-write with its siblings. It also starts in milliseconds: no interpreter
start and no imports, so hundreds of robots come up in seconds and connect with the usual back-off.

The host forks every robot before it starts any thread (forking a threaded process is unsafe), a few at a time
(:func:`starting_at_once`: the next when one says it is in the run), writes ``<logs>/agents.pids.json``
({robot: pid}) for the orchestrator, then waits for them and writes
``<logs>/agents.exit.json`` ({robot: exit code}). Each robot writes its own ``<logs>/agent-<id>.log``, watches the
host as its parent (a robot whose host dies stops within seconds), and takes its own credentials from
:data:`CREDENTIALS_ENV` (the host's environment holds every robot's; a robot's keeps only its own). SIGTERM or
SIGINT to the host goes to every robot; robots still running after ``GRACE`` s are killed.
"""

from __future__ import annotations

import gc
import json
import os
import select
import signal
import sys
import time
from pathlib import Path

from voronav.world.auth import PASSWORD_ENV, USER_ENV
from voronav.world.defaults import PARENT_ENV

CREDENTIALS_ENV = "VORONAV_AGENT_CREDENTIALS"  # JSON {robot id: [user, password]} for the host's robots
READY_ENV = "VORONAV_READY_FD"  # a forked robot writes its id here once it is in the run (agent/process.py)
GRACE = 10.0  # s the robots get after the host is told to stop before they are killed


def starting_at_once() -> int:
    """Robots setting up at the same time: each spends seconds of CPU on its lattice, corridors and goal field,
    and 500 of them at once starve the router (their sessions' leases lapse and they drop out of the run)."""
    return max(2, os.cpu_count() or 2)


def notify_ready(robot: int) -> None:
    """Tell the host (if this robot was forked by one) that this robot is in the run: it may start the next."""
    fd = os.environ.pop(READY_ENV, None)
    if fd is None:
        return
    try:
        os.write(int(fd), f"{int(robot)}\n".encode())
        os.close(int(fd))
    except (OSError, ValueError):
        pass


def _preload() -> None:
    """Import everything a robot runs, so that its children share it."""
    import voronav.agent.core  # noqa: F401
    import voronav.agent.process  # noqa: F401
    import voronav.tools.cli  # noqa: F401


def size_field_cache(robots: int) -> float | None:
    """A host (or a lone agent) started by hand, e.g. another machine's share of a fleet, sizes its robots'
    caches of repaired fields as the orchestrator does (:func:`voronav.tools.orchestrator.field_cache_mb`): by
    the ``robots`` it serves and this machine's free memory, unless ``VORONAV_FIELD_CACHE_MB`` is set (the
    orchestrator sets it for the processes it starts); else every robot would keep the 512 MB meant for one
    in-process runner. The cap in MB, or None when the environment's stands."""
    if "VORONAV_FIELD_CACHE_MB" in os.environ:
        return None
    from voronav.agent.planner import SHARED_FIELDS
    from voronav.tools.orchestrator import field_cache_mb, mem_available_mb

    mb = field_cache_mb(robots, mem_available_mb())
    os.environ["VORONAV_FIELD_CACHE_MB"] = f"{mb:g}"
    SHARED_FIELDS.max_bytes = int(mb * 2**20)
    return mb


def _child(robot: int, agent_args: list[str], logs: Path, creds: dict[str, list[str]], host: int,
           ready: tuple[int, int]) -> None:
    """In the forked process: become robot ``robot`` (never returns)."""
    code = 1
    try:
        os.close(ready[0])
        os.environ[READY_ENV] = str(ready[1])
        fd = os.open(logs / f"agent-{robot}.log", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, signal.SIG_DFL)
        os.environ.pop(CREDENTIALS_ENV, None)
        mine = creds.get(str(robot))
        if mine:
            os.environ[USER_ENV], os.environ[PASSWORD_ENV] = mine[0], mine[1]
        os.environ[PARENT_ENV] = str(host)  # my parent is the host: I stop when it is gone
        from voronav.tools.cli import main

        code = main(["agent", "--id", str(robot), *agent_args])
    except BaseException as exc:  # noqa: BLE001 - the process ends here either way; say why in its log
        print(f"voronav agent {robot}: {type(exc).__name__}: {exc}", file=sys.stderr)
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)


def serve_agents(robots: list[int], agent_args: list[str], logs: Path, *, log=print) -> int:
    """Fork one process per robot running ``voronav agent --id <robot> <agent_args>``; wait for them all. Exit
    code 0 when every robot exited 0, else the first robot's (by id) that did not."""
    logs.mkdir(parents=True, exist_ok=True)
    creds = json.loads(os.environ.get(CREDENTIALS_ENV) or "{}")
    _preload()
    size_field_cache(len(robots))
    sys.stdout.flush()
    sys.stderr.flush()
    gc.collect()
    gc.freeze()  # what the children share stays shared: the collector no longer writes to these objects
    host = os.getpid()
    pids: dict[int, int] = {}
    by_pid: dict[int, int] = {}
    codes: dict[int, int] = {}
    ready = os.pipe()
    os.set_blocking(ready[0], False)
    pending, setting_up, buf = list(robots), set(), b""
    limit = starting_at_once()
    while pending or setting_up:  # a few at a time: the next robot forks when one is in the run (or gone)
        while pending and len(setting_up) < limit:
            robot = pending.pop(0)
            pid = os.fork()
            if pid == 0:
                _child(robot, agent_args, logs, creds, host, ready)
            pids[robot], by_pid[pid] = pid, robot
            setting_up.add(robot)
        select.select([ready[0]], [], [], 0.05)
        try:
            buf += os.read(ready[0], 65536)
        except BlockingIOError:
            pass
        *lines, buf = buf.split(b"\n")
        for line in lines:
            setting_up.discard(int(line))
        while True:  # a robot that died while setting up frees its place too
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:  # none left
                setting_up.clear()
                break
            if pid == 0:
                break
            robot = by_pid[pid]
            codes[robot] = os.waitstatus_to_exitcode(status)
            setting_up.discard(robot)
    os.close(ready[0])
    os.close(ready[1])
    _write_json(logs / "agents.pids.json", {str(r): p for r, p in pids.items()})
    log(f"voronav agents: {len(pids)} robot processes forked (pids in {logs / 'agents.pids.json'})")
    # only now a thread: the stop signal's watcher (the orchestrator's death ends this host, and so the robots)
    from voronav.tools.signals import StopSignal

    stop = StopSignal().install().event
    told_at: float | None = None
    while len(codes) < len(pids):
        if stop.is_set() and told_at is None:
            told_at = time.monotonic()
            for p in by_pid:
                if by_pid[p] not in codes:
                    _signal(p, signal.SIGTERM)
        if told_at is not None and time.monotonic() - told_at > GRACE:
            for p in by_pid:
                if by_pid[p] not in codes:
                    _signal(p, signal.SIGKILL)
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            break
        if pid == 0:
            stop.wait(0.05)
            continue
        if pid in by_pid:
            codes[by_pid[pid]] = os.waitstatus_to_exitcode(status)
    _write_json(logs / "agents.exit.json", {str(r): c for r, c in sorted(codes.items())})
    bad = [(r, c) for r, c in sorted(codes.items()) if c != 0]
    if bad:
        log(f"voronav agents: {len(bad)} of {len(pids)} robots exited with an error (robot {bad[0][0]}: "
            f"{bad[0][1]}); see their logs")
        return bad[0][1] if bad[0][1] > 0 else 1
    return 0


def _signal(pid: int, sig: int) -> None:
    try:
        os.kill(pid, sig)
    except ProcessLookupError:
        pass


def read_pids(logs: Path) -> dict[int, int]:
    """{robot: pid} of a host's robots, once it has forked them all ({} before)."""
    try:
        return {int(r): int(p) for r, p in json.loads((logs / "agents.pids.json").read_text()).items()}
    except (OSError, ValueError):
        return {}


def read_exit_codes(logs: Path) -> dict[int, int]:
    """{robot: exit code} of a host's robots, once they have all exited ({} before)."""
    try:
        return {int(r): int(c) for r, c in json.loads((logs / "agents.exit.json").read_text()).items()}
    except (OSError, ValueError):
        return {}
