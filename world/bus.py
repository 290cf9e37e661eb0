"""The Zenoh side shared by every process: one helper builds the session config, one decodes what arrives.

Every process is a client of one router (the orchestrator's embedded one, or any zenohd named by
``--connect``); multicast scouting is off so nothing leaves the endpoints given.
"""

from __future__ import annotations

import json
import os
import re
import socket
import threading
import time
from collections import Counter
from typing import Any

import zenoh

from voronav.world.defaults import PARENT_ENV
from voronav.world.errors import RunNotMadeError, VoronavError
from voronav.world.messages import MessageError, RunInfo, RunSummary, decode

_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.-]+):(\d+)$")
_RUST_LOCATION = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")  # zenoh's errors end with the Rust source line
PROBE_TIMEOUT = 2.0  # s: a TCP router that does not accept a connection by then is reported unreachable


class BusError(VoronavError):
    """A bus endpoint, session or peer problem (bad endpoint, router unreachable, service missing)."""


class RouterUnreachableError(BusError, RunNotMadeError):
    """A well-formed endpoint with no Zenoh router answering there (exit 3: the run could not be made)."""


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` if it looks like ``tcp/HOST:PORT`` with a port in 1..65535, else BusError naming the
    problem."""
    m = _ENDPOINT.match(str(endpoint))
    if not m:
        raise BusError(f"endpoint {endpoint!r} is not valid: expected PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447")
    port = int(m.group(3))
    if not 0 < port < 65536:
        raise BusError(f"endpoint {endpoint!r}: port {port} is out of range (1-65535)")
    return endpoint


def zenoh_reason(exc: BaseException) -> str:
    """A zenoh error as one line for people: without the Rust source path it ends with."""
    text = " ".join(str(exc).split())
    return _RUST_LOCATION.sub("", text).rstrip(" .") or type(exc).__name__


def probe_router(endpoint: str, timeout: float = PROBE_TIMEOUT) -> None:
    """RouterUnreachableError unless a TCP connection to ``endpoint``'s host and port opens within ``timeout``:
    a refused or silent port is named in one line within seconds, instead of zenoh's retries ending in a Rust
    path. Other protocols are left to zenoh."""
    m = _ENDPOINT.match(check_endpoint(endpoint))
    if m.group(1) != "tcp":
        return
    host = m.group(2).strip("[]")
    try:
        with socket.create_connection((host, int(m.group(3))), timeout=timeout):
            pass
    except TimeoutError:
        raise RouterUnreachableError(f"cannot reach the Zenoh router at {endpoint}: no answer within "
                                     f"{timeout:g} s") from None
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise RouterUnreachableError(f"cannot reach the Zenoh router at {endpoint}: {reason.lower()}") from None


def zenoh_config(*, connect: str | None = None, listen: str | None = None, mode: str = "client",
                 credentials: tuple[str, str] | None = None, extra: dict[str, str] | None = None) -> zenoh.Config:
    """A session config: ``mode`` client (connects to ``connect``) or router (listens on ``listen``);
    ``credentials`` (user, password) to log in with; ``extra`` more config keys as JSON5 values (a router's
    authentication and access control, ``world/auth.py``)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # no shared-memory transport: it maps a 16 MB segment into every process, and our messages are small
    conf.insert_json5("transport/shared_memory/enabled", "false")
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps([check_endpoint(listen)]))
    if connect is not None:
        conf.insert_json5("connect/endpoints", json.dumps([check_endpoint(connect)]))
    if mode == "client":
        # fail fast when the router is not there instead of retrying for ever
        conf.insert_json5("connect/timeout_ms", "5000")
    if credentials is not None:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": credentials[0], "password": credentials[1]}))
    for key, value in (extra or {}).items():
        conf.insert_json5(key, value)
    return conf


def open_session(connect: str, *, probe: bool = True, credentials: tuple[str, str] | None = None,
                 retry_until: float | None = None, stop: threading.Event | None = None) -> zenoh.Session:
    """:func:`connect_once`, retried with back-off (0.2 s doubling to 3 s) until ``retry_until`` (monotonic) or
    ``stop``: hundreds of processes starting at once on a loaded machine may each take a few tries."""
    delay = 0.2
    while True:
        try:
            return connect_once(connect, probe=probe, credentials=credentials)
        except RouterUnreachableError:
            if retry_until is None or time.monotonic() + delay >= retry_until or (stop is not None and stop.is_set()):
                raise
        _pause(delay, stop)  # back-off between connection attempts, bounded by retry_until
        delay = min(3.0, delay * 2)


def start_retry_until(timeout: float) -> float | None:
    """How long a process keeps trying to connect: until ``timeout`` s from now when an orchestrator spawned it
    (its router exists; a failure is load), not at all when a user started it by hand (a wrong endpoint should
    say so at once)."""
    return time.monotonic() + timeout if os.environ.get(PARENT_ENV) else None


def connect_once(connect: str, *, probe: bool = True, credentials: tuple[str, str] | None = None) -> zenoh.Session:
    """A client session on the router at ``connect``, logged in with ``credentials`` (default: those the
    orchestrator put in this process's environment, if any); RouterUnreachableError (one line) when it cannot be
    reached or refuses the login. ``probe`` first checks that the port accepts a connection (fast, clear
    failure)."""
    from voronav.world.auth import credentials_from_env

    creds = credentials if credentials is not None else credentials_from_env()
    if probe:
        probe_router(connect)
    else:
        check_endpoint(connect)
    try:
        return zenoh.open(zenoh_config(connect=connect, credentials=creds))
    except zenoh.ZError as exc:
        if probe:  # the port answers, so the router turned the session down
            how = f"as {creds[0]!r} (wrong credentials, or another run's router)" if creds else \
                "without credentials (it requires a login: give the fleet auth file with --auth FILE)"
            raise RouterUnreachableError(f"the Zenoh router at {connect} did not accept a session {how}: "
                                         f"{zenoh_reason(exc)}") from None
        raise RouterUnreachableError(f"cannot reach the Zenoh router at {connect}: {zenoh_reason(exc)}") from None


class Inbox:
    """Decodes messages from the bus and counts what it drops (malformed, unexpected type), never raising."""

    def __init__(self) -> None:
        self.dropped: Counter[str] = Counter()
        self._lock = threading.Lock()

    def decode(self, sample_or_bytes: Any, expected: type, *, where: str = ""):
        """The message, or None (counted) when it is malformed or not ``expected``."""
        data = sample_or_bytes
        if hasattr(data, "payload"):
            data = data.payload
        try:
            return decode(bytes(data), expected)
        except (MessageError, TypeError, ValueError):
            with self._lock:
                self.dropped[where or expected.TAG] += 1
            return None

    def drop(self, where: str) -> None:
        with self._lock:
            self.dropped[where] += 1

    @property
    def total(self) -> int:
        return sum(self.dropped.values())


def fetch_run_info(session: zenoh.Session, keys, timeout: float, *, stop: threading.Event | None = None) -> RunInfo:
    """The run info the world serves (retried until ``timeout`` s pass while the world is still starting, or
    ``stop`` is set); BusError when nobody serves it, MessageError when what is served is not a run info."""
    return RunInfo.from_dict(get_json(session, keys.scenario, timeout=2.0, retry_until=time.monotonic() + timeout,
                                      stop=stop))


def get_json(session: zenoh.Session, key: str, *, timeout: float, retry_until: float | None = None,
             stop: threading.Event | None = None) -> Any:
    """The JSON payload of the first reply to ``get(key)``; retries until ``retry_until`` (monotonic) while no
    queryable answers (a process that is still starting); BusError if none ever does, or once ``stop`` is set."""
    while True:
        if stop is not None and stop.is_set():
            raise BusError(f"stopped while waiting for {key}")
        for reply in session.get(key, timeout=timeout):
            if reply.ok is not None:
                try:
                    return json.loads(bytes(reply.ok.payload))
                except ValueError as exc:
                    raise BusError(f"{key}: reply is not JSON: {exc}") from None
        if retry_until is None or time.monotonic() >= retry_until:
            raise BusError(f"nobody answers {key} (is the world process running on this router and run id?)")
        _pause(0.1, stop)  # polling a queryable that is not up yet; bounded by retry_until


def _pause(seconds: float, stop: threading.Event | None) -> None:
    """Wait ``seconds``, or less when ``stop`` is set meanwhile."""
    (stop or threading.Event()).wait(seconds)


def is_result_of(payload: bytes, run: str) -> bool:
    """True when ``payload`` is the JSON summary of run ``run`` (what ends the processes of a run)."""
    try:
        summary = RunSummary.from_dict(json.loads(bytes(payload)))
    except (ValueError, TypeError, MessageError):
        return False
    return summary.run == run
