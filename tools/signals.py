"""Stopping a process cleanly: on SIGINT/SIGTERM, and when the orchestrator that started it dies.

A Python signal handler runs between two bytecodes of the main thread, possibly inside another handler or while
the main thread holds a lock: a handler that takes a lock (``threading.Event.set`` does) can deadlock when a second
signal arrives while the first is handled. Here the handler only assigns an attribute and writes a byte to a
non-blocking pipe (a system call, no lock); a watcher thread, asleep on that pipe, turns it into an
:class:`threading.Event` the process waits on.

The same thread watches the parent: the orchestrator names itself in ``VORONAV_PARENT_PID`` when it spawns a child,
and a child whose parent has gone (it was re-parented: ``kill -9`` of the orchestrator, which also hosts the
router) stops as if signalled, and exits hard ``PARENT_GRACE`` s later if its clean stop has not finished by then
(its router is gone with the parent, so nothing it waits for may come).

The watcher sleeps until something happens: on the pipe and on a pidfd of the parent (Linux; it becomes readable
when the parent exits), not on a clock. It used to look every 50 ms, which cost each process 2.5 ms of CPU per
second (a wake-up of a Python thread is ~125 µs here): at 200 robot processes, a sixth of the machine. Where
pidfds are missing it still looks at the parent every ``poll`` s.
"""

from __future__ import annotations

import os
import select
import signal
import threading

from voronav.world.defaults import PARENT_ENV

POLL = 0.05  # s between looks at the flag and at the parent
PARENT_GRACE = 1.5  # s a child has to stop cleanly once its parent is gone, then it exits hard
EXIT_ORPHANED = 130  # the exit code of a child whose parent died (it was, in effect, interrupted)


class StopSignal:
    """Set by SIGINT/SIGTERM or by the parent's death; :attr:`event` is set (from a thread) soon after."""

    def __init__(self, *, parent_pid: int | None = None, poll: float = POLL,
                 parent_grace: float = PARENT_GRACE) -> None:
        self.requested = False  # set by the handler: a plain assignment, nothing that can block
        self.orphaned = False
        self.event = threading.Event()
        self.parent_pid = parent_pid if parent_pid is not None else _parent_from_env()
        self._poll = poll
        self._grace = parent_grace
        self._previous: dict[int, object] = {}
        self._wake_r, self._wake_w = os.pipe()  # the handler's byte wakes the watcher
        os.set_blocking(self._wake_w, False)
        threading.Thread(target=self._watch, name="voronav-stop", daemon=True).start()

    def __call__(self) -> bool:
        return self.requested or self.event.is_set()

    def is_set(self) -> bool:
        return self()

    def install(self) -> StopSignal:
        """Handle SIGINT and SIGTERM (main thread only; elsewhere nothing is installed)."""
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handler)
        return self

    def restore(self, *, force: bool = False) -> None:
        """Put back the handlers :meth:`install` replaced, unless a stop was asked for: the program is then
        stopping, and the rest of a burst of signals must not kill it (with the default handlers back) while it
        writes its summary and picture (``force``: put them back anyway)."""
        if self.requested and not force:
            return
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handler(self, _signum, _frame) -> None:
        self.request()

    def request(self) -> None:
        """Ask for a stop, as a signal does: safe inside a signal handler (an assignment and a non-blocking write)."""
        self.requested = True
        try:
            os.write(self._wake_w, b"\0")
        except OSError:  # the pipe is full: the watcher has bytes to wake on already
            pass

    def _parent_fd(self) -> int | None:
        """A pidfd of the parent (readable once it has exited), or None: no parent to watch, or no pidfds here."""
        if self.parent_pid is None or not hasattr(os, "pidfd_open"):
            return None
        try:
            return os.pidfd_open(self.parent_pid)
        except OSError:  # gone already (the first look at getppid sees it), or pidfds not supported
            return None

    def _parent_gone(self) -> bool:
        return self.parent_pid is not None and os.getppid() != self.parent_pid

    def _watch(self) -> None:
        # runs for the life of the process: a clean stop that hangs after a signal must not outlive the parent
        parent = self._parent_fd() if not self._parent_gone() else None
        waits = [self._wake_r] + ([parent] if parent is not None else [])
        # with a pidfd (or no parent) nothing needs a clock; else the parent is looked at every poll s
        timeout = None if parent is not None or self.parent_pid is None else self._poll
        while not self._parent_gone():
            if self.requested and not self.event.is_set():
                self.event.set()
            ready, _, _ = select.select(waits, [], [], timeout)
            if self._wake_r in ready:
                os.read(self._wake_r, 4096)
            if parent is not None and parent in ready:
                break  # the parent exited (getppid may still name it for a moment: it has not been reaped)
        self.orphaned = True
        self.event.set()
        threading.Event().wait(self._grace)  # the clean stop gets PARENT_GRACE s; then the process ends here
        os._exit(EXIT_ORPHANED)


def _parent_from_env() -> int | None:
    raw = os.environ.get(PARENT_ENV)
    if not raw:
        return None
    try:
        pid = int(raw)
    except ValueError:
        return None
    # started by an orchestrator that has already died: the watcher sees it at once
    return pid if pid > 0 else None
