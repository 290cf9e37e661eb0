"""The Zenoh side shared by every process: one helper builds the session config, one decodes what arrives.

Every process is a client of one router (the orchestrator's embedded one, or any zenohd named by
``--connect``); multicast scouting is off so nothing leaves the endpoints given.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections import Counter
from typing import Any

import zenoh

from voronav.world.errors import VoronavError
from voronav.world.messages import MessageError, decode

_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.-]+):(\d{1,5})$")


class BusError(VoronavError):
    """A bus endpoint, session or peer problem (bad endpoint, router unreachable, service missing)."""


def check_endpoint(endpoint: str) -> str:
    """``endpoint`` if it looks like ``tcp/HOST:PORT``, else BusError naming the problem."""
    m = _ENDPOINT.match(str(endpoint))
    if not m or not 0 < int(m.group(3)) < 65536:
        raise BusError(f"endpoint {endpoint!r} is not valid: expected PROTO/HOST:PORT, e.g. tcp/127.0.0.1:7447")
    return endpoint


def zenoh_config(*, connect: str | None = None, listen: str | None = None, mode: str = "client") -> zenoh.Config:
    """A session config: ``mode`` client (connects to ``connect``) or router (listens on ``listen``)."""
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
    return conf


def open_session(connect: str) -> zenoh.Session:
    """A client session on the router at ``connect``; BusError when it cannot be reached."""
    check_endpoint(connect)
    try:
        return zenoh.open(zenoh_config(connect=connect))
    except Exception as exc:  # zenoh raises ZError with the reason
        raise BusError(f"cannot reach the Zenoh router at {connect}: {exc}") from None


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
        except (MessageError, TypeError, ValueError) as exc:
            with self._lock:
                self.dropped[where or expected.TAG] += 1
            self.last_error = str(exc)
            return None

    def drop(self, where: str) -> None:
        with self._lock:
            self.dropped[where] += 1

    @property
    def total(self) -> int:
        return sum(self.dropped.values())


def get_json(session: zenoh.Session, key: str, *, timeout: float, retry_until: float | None = None) -> Any:
    """The JSON payload of the first reply to ``get(key)``; retries until ``retry_until`` (monotonic) while no
    queryable answers (a process that is still starting); BusError if none ever does."""
    while True:
        for reply in session.get(key, timeout=timeout):
            if reply.ok is not None:
                try:
                    return json.loads(bytes(reply.ok.payload))
                except ValueError as exc:
                    raise BusError(f"{key}: reply is not JSON: {exc}") from None
        if retry_until is None or time.monotonic() >= retry_until:
            raise BusError(f"nobody answers {key} (is the world process running on this router and run id?)")
        time.sleep(0.1)  # polling a queryable that is not up yet; bounded by retry_until
