"""``voronav run``: a whole fleet as OS processes on one Zenoh router.

It resolves and checks the scenario, warms the lattice cache (so N agents do not all build it at once), opens an
embedded router on a free loopback port (or uses ``--connect``), spawns the reservation service, the world and
one agent process per robot (``subprocess``: never a fork after a Zenoh session exists), shows the world's
progress, and waits for the world's result. Ctrl-C or SIGTERM stops the world first (it finishes the MCAP
file), then every other child; children still running after a grace period are killed, by pid.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from voronav.agent.host import CREDENTIALS_ENV, read_exit_codes, read_pids
from voronav.tools.signals import StopSignal
from voronav.world.auth import AuthError, FleetAuth, agent_role
from voronav.world.bus import BusError, open_session, zenoh_config, zenoh_reason
from voronav.world.defaults import AGENT_TIMEOUT, PARENT_ENV, START_TIMEOUT
from voronav.world.keys import KeyExprError, Keys, check_run_id
from voronav.world.messages import MessageError, Progress, RunMode, RunSummary, decode
from voronav.world.process import degrade
from voronav.world.scenario import Scenario, scenario_to_dict

GRACE = 10.0  # s a child gets to exit after SIGTERM before SIGKILL
MAX_SERVICE_RESTARTS = 20  # a service that keeps dying is not restarted for ever
MEMORY_EVERY = 2.0  # s between samples of the agent processes' memory
MEMORY_PER_SAMPLE = 16  # agents read per sample, in turn: reading /proc is ~ms per process under load, and this
# process hosts the router


def process_memory_mb(pid: int) -> tuple[float, float] | None:
    """(resident, proportional) memory of a process in MB from /proc (PSS splits shared pages among the processes
    that map them); None when the process is gone or /proc is not there."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    vals = {}
    for line in text.splitlines()[1:]:
        parts = line.split()
        if len(parts) >= 2 and parts[1].isdigit():
            vals[parts[0].rstrip(":")] = int(parts[1]) / 1024.0
    return vals.get("Rss", 0.0), vals.get("Pss", 0.0)


FORK_ABOVE = 20  # "auto": fleets of more robots than this are forked from one host (agent/host.py)


def uses_host(agent_host: str, n: int) -> bool:
    """Whether a fleet of ``n`` robots is forked from one host (``agent_host`` "fork", or "auto" above
    FORK_ABOVE) rather than spawned one interpreter each ("spawn")."""
    if agent_host not in ("auto", "fork", "spawn"):
        raise ValueError(f"unknown agent host {agent_host!r}; known: auto, fork, spawn")
    return agent_host == "fork" or (agent_host == "auto" and n > FORK_ABOVE)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def open_router(attempts: int = 5, *, auth: FleetAuth | None = None,
                folder: Path | None = None) -> tuple[zenoh.Session, str]:
    """An embedded Zenoh router listening on a free loopback port, and its endpoint. With ``auth`` it admits only
    that run's processes, each to what its role may do (``world/auth.py``); ``folder`` is where the router's
    password file goes (``zenoh-users.txt``, owner-only)."""
    last: Exception | None = None
    extra = None
    if auth is not None:
        extra = auth.router_config(folder if folder is not None else _private_folder(), peering=False)
    for _ in range(attempts):
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        try:
            return zenoh.open(zenoh_config(mode="router", listen=endpoint, extra=extra)), endpoint
        except zenoh.ZError as exc:  # the port was taken in between: try another
            last = exc
    raise BusError(f"cannot open an embedded Zenoh router on 127.0.0.1: {zenoh_reason(last) if last else '?'}")


def _private_folder() -> Path:
    """A new folder only this user can read."""
    import tempfile

    return Path(tempfile.mkdtemp(prefix="voronav-"))


def default_run_id(sc: Scenario) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return check_run_id(f"{sc.name}-{len(sc.agents)}-{stamp}-{secrets.token_hex(2)}"[:64])


# Zenoh's own threads in a child (its ZENOH_RUNTIME setting, read once when its first session opens): "zenoh"
# keeps Zenoh's defaults (six async workers over five runtimes, app, acc, tx, rx x2 and net, each with its blocking
# pool), "one" hands every runtime over to a single app worker. Hundreds of robot processes on two cores then run
# hundreds, not a thousand and more, of Zenoh's threads.
ZENOH_THREADS = {"zenoh": None,
                 "one": "(app: (worker_threads: 1, max_blocking_threads: 4), acc: (handover: app), "
                        "tx: (handover: app), rx: (handover: app), net: (handover: app))"}


def mem_available_mb() -> float | None:
    """The machine's available memory (MB, /proc/meminfo's MemAvailable); None where it cannot be read."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    return None


FIELD_CACHE_MB = (8.0, 48.0)  # a robot process's cache of repaired goal fields: at least, at most (MB)
FIELD_CACHE_SHARE = 0.25  # the share of the machine's available memory all robot processes' caches may take


def field_cache_mb(agents: int | None, available_mb: float | None) -> float:
    """The cap on each robot process's cache of goal fields around blocked regions (MB) for a fleet of
    ``agents`` processes on a machine with ``available_mb`` free: a quarter of the free memory shared among the
    robots, within 8..48 MB (500 processes at the 48 MB that suits 60 of them are the whole 24 GB machine).
    The cap only decides how often a field is computed again; a robot's moves are the same under any cap."""
    lo, hi = FIELD_CACHE_MB
    if not agents or available_mb is None:
        return hi
    return min(hi, max(lo, int(FIELD_CACHE_SHARE * available_mb / agents * 10) / 10))  # down to 0.1 MB


def child_env(zenoh_threads: str = "zenoh", agents: int | None = None) -> dict[str, str]:
    """The children's environment: one BLAS thread each (N processes on few cores; also less memory), a
    fixed glibc mmap threshold so that the planner's large temporaries go back to the OS when freed (the
    dynamic threshold would keep them in the heap of every robot process), and a cap on each robot process's
    cache of goal fields that follows the fleet's size (``agents`` robot processes; see
    :func:`field_cache_mb`). A value already in the environment wins."""
    env = dict(os.environ)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    env.setdefault("MALLOC_MMAP_THRESHOLD_", "131072")
    env.setdefault("MALLOC_ARENA_MAX", "2")
    # a robot process keeps at most this many MB of goal fields around blocked regions (its own unblocked field
    # is kept regardless): hundreds of processes must not each grow to the in-process runner's 512 MB
    env.setdefault("VORONAV_FIELD_CACHE_MB", f"{field_cache_mb(agents, mem_available_mb() if agents else None):g}")
    if ZENOH_THREADS[zenoh_threads] is not None:
        env.setdefault("ZENOH_RUNTIME", ZENOH_THREADS[zenoh_threads])
    return env


@dataclass
class FleetOptions:
    mode: RunMode = RunMode.LOCKSTEP
    mcap: Path | None = None
    connect: str | None = None
    run: str | None = None
    start_timeout: float = START_TIMEOUT
    agent_timeout: float = AGENT_TIMEOUT
    logs: Path | None = None  # folder for the children's output (default: next to the MCAP)
    # the bus's credentials: None makes them for the embedded router (always authenticated); with ``connect``,
    # the fleet file's (the router must serve the same one); ``open_bus`` runs without (an open router)
    auth: FleetAuth | None = None
    open_bus: bool = False
    delivery: str = "tick"  # how beacons reach the robots: in their ticks, or in cell batches (WorldOptions)
    # the robots' processes: "spawn" one interpreter each, "fork" them from one host that has loaded the code
    # (agent/host.py: a third of the memory each), "auto" forks fleets of more than FORK_ABOVE
    agent_host: str = "auto"
    zenoh_threads: str = "zenoh"  # the children's Zenoh threads (ZENOH_THREADS): Zenoh's defaults, or one each
    extra_world_args: list[str] = field(default_factory=list)


@dataclass
class FleetRun:
    """The outcome of :func:`run_fleet`."""

    summary: RunSummary
    run: str
    endpoint: str
    exit_codes: dict[str, int | None]
    pids: dict[str, int]
    live_after: float | None  # wall s from the first spawn until every agent was live
    interrupted: bool = False
    agent_rss_mb: dict[int, float] = field(default_factory=dict)  # peak sampled resident memory per agent
    agent_pss_mb: dict[int, float] = field(default_factory=dict)  # peak sampled proportional memory per agent


class Children:
    """The spawned processes, by name; ended by pid."""

    def __init__(self, logs: Path, zenoh_threads: str = "zenoh", agents: int | None = None) -> None:
        if zenoh_threads not in ZENOH_THREADS:
            raise ValueError(f"zenoh threads {zenoh_threads!r} is not one of {', '.join(ZENOH_THREADS)}")
        self.zenoh_threads = zenoh_threads
        self.agents = agents  # the fleet's robot processes (sizes their field caches; see child_env)
        # made once: every child gets the same cap, read from the machine's memory before the fleet took any
        self._env = child_env(zenoh_threads, agents)
        self.procs: dict[str, subprocess.Popen] = {}
        self.exited: list[tuple[str, subprocess.Popen]] = []  # restarted children's earlier processes
        self.logs = logs
        self._files = []

    def spawn(self, name: str, args: list[str], *, append: bool = False,
              env: dict[str, str] | None = None, prefix: list[str] | None = None) -> subprocess.Popen:
        """Start ``voronav ARGS`` as child ``name``; ``env``: more environment (its credentials); ``prefix``: a
        command that execs the rest (``ip netns exec NS``: the child runs in that network namespace, same pid)."""
        out = open(self.logs / f"{name}.log", "ab" if append else "wb")
        self._files.append(out)
        # the user's working directory is inherited and every path the children get is absolute, so a run works
        # from any folder and with any install (nothing resolves against the package's location)
        proc = subprocess.Popen([*(prefix or []), sys.executable, "-m", "voronav", *args], stdout=out,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                # PARENT_ENV: a child whose orchestrator dies stops within seconds, and it retries
                                # connecting to the router (which exists) until its start timeout
                                env={**self._env, PARENT_ENV: str(os.getpid()), **(env or {})},
                                start_new_session=True)
        self.procs[name] = proc
        return proc

    def respawn(self, name: str, args: list[str], env: dict[str, str] | None = None) -> subprocess.Popen:
        """Start ``name`` again (its output appended to its log); the old process, which has exited, is kept in
        :attr:`exited` for its exit code."""
        self.exited.append((name, self.procs.pop(name)))
        return self.spawn(name, args, append=True, env=env)

    def terminate(self, names: list[str], grace: float = GRACE) -> None:
        """SIGTERM to these children, wait up to ``grace``, then SIGKILL whoever is left."""
        procs = [self.procs[n] for n in names if n in self.procs and self.procs[n].poll() is None]
        for p in procs:
            try:
                p.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace
        for p in procs:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)

    def wait_all(self, timeout: float) -> None:
        """Let the children exit by themselves (they do when the result is published); then end stragglers."""
        deadline = time.monotonic() + timeout
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        self.terminate(list(self.procs))

    def close(self) -> None:
        for f in self._files:
            f.close()


def _without_result(sc: Scenario, run: str, opts: FleetOptions, mcap: Path, code: int | None,
                    logs: Path) -> RunSummary:
    """The summary when the world published none: a run that was never made, or a world that died mid-run, whose
    recording (cut short, read back as far as it was flushed) gives the metrics up to its death."""
    why = f"the world ended without a result (exit code {code}); see {logs / 'world.log'}"
    if mcap.exists() and mcap.stat().st_size > 0:
        from voronav.tools.runfile import RunFileError, load_run, recompute_metrics

        try:
            rec = load_run(mcap)
        except RunFileError:
            rec = None
        if rec is not None:
            metrics = recompute_metrics(rec).to_dict()
            made = RunSummary.of_run(metrics, "world died", variant=sc.planner.variant, mode=opts.mode,
                                     runner="processes", run=run,
                                     extra={"cut_short": True, "cut_at": rec.cut_at, "time_limit": sc.time_limit})
            return degrade(made, [f"the world died at t = {rec.cut_at:g} s (exit code {code}): its recording is "
                                  f"cut short there"])
    return RunSummary.not_made(why, run=run, variant=sc.planner.variant, mode=opts.mode, runner="processes")


def run_fleet(sc: Scenario, opts: FleetOptions, *, on_progress: Callable[[Progress], None] | None = None,
              on_live: Callable[[int, int], None] | None = None,
              log: Callable[[str], None] = lambda m: print(m, file=sys.stderr)) -> FleetRun:
    """Run ``sc`` as processes (see the module docstring). ``on_live(live, n)`` is called while the agents come
    up; ``on_progress`` with the world's progress once it ticks. When the run could not be made, the recording
    is removed and only the logs folder (named in the summary's error) is left."""
    from voronav.agent.navigation import check_reachable, scenario_lattice, with_time_limit

    lattice = scenario_lattice(sc)  # also warms the lattice cache for the agents
    check_reachable(sc, lattice)
    sc = with_time_limit(sc, lattice)  # every process runs the same, resolved scenario
    run = check_run_id(opts.run) if opts.run else opts.auth.run if opts.auth else default_run_id(sc)
    keys = Keys(run)
    shown = Path(opts.mcap) if opts.mcap else Path("runs") / f"{run}.mcap"  # as the user named it
    mcap = shown.absolute()
    logs = (Path(opts.logs) if opts.logs else mcap.with_suffix(".logs")).absolute()
    logs.mkdir(parents=True, exist_ok=True)
    # what an earlier run into the same folder left behind is no part of this one: its service journal (this
    # service would refuse it) and the agent host's pid and exit files (pids of processes long gone)
    for stale in ("reservation.journal", "agents.pids.json", "agents.exit.json"):
        (logs / stale).unlink(missing_ok=True)
    resolved = logs / "scenario.json"
    resolved.write_text(json.dumps(scenario_to_dict(sc)))
    router = None
    auth = opts.auth
    if auth is not None and auth.run != run:
        raise AuthError(f"the fleet auth file is for run {auth.run!r}, not {run!r}")
    if auth is not None and set(auth.agents) != {a.id for a in sc.agents}:
        raise AuthError(f"the fleet auth file of run {auth.run} names robots {list(auth.agents)[:5]}..., the "
                        f"scenario has {len(sc.agents)} robots with other ids")
    if opts.connect:
        endpoint = opts.connect
        if auth is None and not opts.open_bus:
            log(f"voronav: warning: the router at {endpoint} is used without authentication: any client on it can "
                f"forge this run's messages (serve a fleet file with `voronav router --auth FILE` and pass "
                f"--auth FILE here)")
        session = open_session(endpoint, credentials=auth.credentials("orchestrator") if auth else None)
    else:
        if auth is None and not opts.open_bus:
            auth = FleetAuth.new(run, [a.id for a in sc.agents], routers=False)  # no router joins this one
        router, endpoint = open_router(auth=auth, folder=logs)
        session = router

    def creds(role: str) -> dict[str, str] | None:
        return auth.env(role) if auth is not None else None
    result: list[RunSummary] = []
    done = threading.Event()
    live: set[int] = set()
    live_at: list[float] = []
    n = len(sc.agents)

    def on_result(sample) -> None:
        try:
            summary = RunSummary.from_dict(json.loads(bytes(sample.payload)))
        except (ValueError, TypeError, MessageError):  # not the world's summary: ignored
            return
        if summary.run != run:  # another run's, or a forgery naming none
            return
        result.append(summary)
        done.set()

    def on_prog(sample) -> None:
        try:
            p = decode(bytes(sample.payload), Progress)
        except MessageError:
            return
        if on_progress is not None:
            on_progress(p)

    def on_alive(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            try:
                live.add(keys.robot_of(str(sample.key_expr)))
            except KeyExprError:
                return
            if on_live is not None:
                on_live(len(live), n)
            if len(live) == n and not live_at:
                live_at.append(time.monotonic())

    subs = [session.declare_subscriber(keys.result, on_result),
            session.declare_subscriber(keys.progress, on_prog),
            session.liveliness().declare_subscriber(keys.alive_agents, on_alive)]
    children = Children(logs, opts.zenoh_threads, agents=n)
    forked = uses_host(opts.agent_host, n)
    host_pids: dict[int, int] = {}
    interrupted = StopSignal().install()  # its handler only sets a flag: a burst of signals cannot hang it
    t_spawn = time.monotonic()
    rss: dict[int, float] = {}
    pss: dict[int, float] = {}
    restarts = 0
    try:
        common = ["--run", run, "--connect", endpoint]
        service_args = ["reservation", *common, "--journal", str(logs / "reservation.journal")]
        children.spawn("reservation", service_args, env=creds("service"))
        world_args = ["world", "--resolved", str(resolved), *common, "--mode", opts.mode, "--mcap", str(mcap),
                      "--start-timeout", str(opts.start_timeout), "--agent-timeout", str(opts.agent_timeout),
                      "--delivery", opts.delivery, *opts.extra_world_args]
        children.spawn("world", world_args, env=creds("world"))
        if forked:
            mine = {str(a.id): list(auth.credentials(agent_role(a.id))) for a in sc.agents} if auth else {}
            children.spawn("agents", ["agents", "--ids", ",".join(str(a.id) for a in sc.agents), *common,
                                      "--timeout", str(opts.start_timeout), "--logs", str(logs)],
                           env={CREDENTIALS_ENV: json.dumps(mine)})
        for a in ([] if forked else sc.agents):
            if interrupted.is_set():
                break
            children.spawn(f"agent-{a.id}", ["agent", "--id", str(a.id), *common,
                                             "--timeout", str(opts.start_timeout)], env=creds(agent_role(a.id)))
        world = children.procs["world"]
        next_sample = time.monotonic()
        sample_at = 0
        while not done.is_set():
            if time.monotonic() >= next_sample and live_at:
                next_sample = time.monotonic() + MEMORY_EVERY
                turn = [sc.agents[(sample_at + i) % n] for i in range(min(n, MEMORY_PER_SAMPLE))]
                sample_at += len(turn)
                if forked and not host_pids:
                    host_pids.update(read_pids(logs))
                for a in turn:
                    proc = children.procs.get(f"agent-{a.id}")
                    pid = host_pids.get(a.id) if forked else (proc.pid if proc is not None else None)
                    mem = process_memory_mb(pid) if pid is not None else None
                    if mem is not None:
                        rss[a.id] = max(rss.get(a.id, 0.0), mem[0])
                        pss[a.id] = max(pss.get(a.id, 0.0), mem[1])
            if interrupted.is_set():
                log("voronav: interrupted: stopping the world (it finishes the MCAP file), then every child")
                children.terminate(["world"], grace=30.0)
                break
            if world.poll() is not None:
                done.wait(2.0)  # its result may still be on the way
                break
            service = children.procs["reservation"]
            if service.poll() is not None and restarts < MAX_SERVICE_RESTARTS:
                # supervised: a dead service is restarted from its journal (the world waits for it meanwhile)
                restarts += 1
                log(f"voronav: the reservation service exited ({service.returncode}); restart {restarts} "
                    f"from its journal")
                children.respawn("reservation", service_args, env=creds("service"))
            done.wait(0.2)
        if interrupted.is_set() or not done.is_set():
            children.terminate([name for name in children.procs if name != "world"])
        else:
            children.wait_all(GRACE)
    finally:
        children.terminate(list(children.procs))
        children.close()
        for s in subs:
            s.undeclare()
        session.close()
        interrupted.restore()
    codes = {name: p.returncode for name, p in children.procs.items()}
    pids = {name: p.pid for name, p in children.procs.items()}
    if forked:  # each robot's own exit code and pid, from its host
        host_pids.update(read_pids(logs))
        codes.update({f"agent-{r}": c for r, c in read_exit_codes(logs).items()})
        pids.update({f"agent-{r}": p for r, p in host_pids.items()})
    summary = result[0] if result else _without_result(sc, run, opts, mcap, codes.get("world"), logs)
    if interrupted.is_set():
        summary = summary.replace(interrupted=True)
    summary = summary.replace(extra={**summary.extra, "service_restarts": restarts})
    if restarts >= MAX_SERVICE_RESTARTS:
        summary = degrade(summary, [f"the reservation service died {restarts} times and was not restarted again"])
    if summary.ok or summary.get("degraded") or (summary.interrupted and mcap.exists()):
        summary = summary.replace(mcap=str(shown))
    else:
        mcap.unlink(missing_ok=True)  # a run that was not made leaves only its logs behind
        summary = summary.replace(mcap=None, logs=str(logs))
    return FleetRun(summary, run, endpoint, codes, pids, (live_at[0] - t_spawn) if live_at else None,
                    interrupted.is_set(), rss, pss)
