"""StopSignal: a flag set by SIGINT/SIGTERM, and the handlers it leaves behind."""

import os
import signal
import time

from voronav.tools.signals import StopSignal


def _wait(stop: StopSignal, timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not stop() and time.monotonic() < deadline:
        time.sleep(0.01)  # the handler runs between bytecodes of the main thread (bounded)
    return stop()


def test_restore_puts_the_handlers_back_when_no_stop_was_asked_for():
    before = signal.getsignal(signal.SIGTERM)
    stop = StopSignal(parent_pid=None).install()
    assert signal.getsignal(signal.SIGTERM) != before
    stop.restore()
    assert signal.getsignal(signal.SIGTERM) == before


def test_after_a_signal_the_rest_of_a_burst_cannot_kill_the_program_while_it_finishes():
    before = signal.getsignal(signal.SIGTERM)
    stop = StopSignal(parent_pid=None).install()
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        assert _wait(stop)
        stop.restore()  # stopping: the flag handler stays
        os.kill(os.getpid(), signal.SIGTERM)  # with the default handler back this would end the test run
        assert _wait(stop)
        assert signal.getsignal(signal.SIGTERM) != before
    finally:
        stop.restore(force=True)
    assert signal.getsignal(signal.SIGTERM) == before


def test_a_signal_sets_the_event_the_process_waits_on_and_the_watcher_sleeps_until_then():
    stop = StopSignal(parent_pid=None).install()
    try:
        assert not stop.event.wait(0.2)
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.event.wait(5.0)  # woken by the handler's byte, not by a clock
    finally:
        stop.restore(force=True)


def _running(pid: int) -> bool:
    """The process exists and is not a zombie (its new parent may not have reaped it yet)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return not any(line.startswith("State:") and "Z" in line.split()[1] for line in f)
    except FileNotFoundError:
        return False


_CHILD = """
import os, sys, time
from voronav.tools.signals import StopSignal
stop = StopSignal(parent_pid=os.getppid())
t0 = time.process_time()
time.sleep(float(sys.argv[1]))
print(f"idle cpu {time.process_time() - t0:.6f}", flush=True)
stop.event.wait(float(sys.argv[2]))
print("orphaned" if stop.orphaned else "not orphaned", flush=True)
"""


def test_an_idle_watcher_costs_no_cpu_and_a_parents_death_still_ends_the_child(tmp_path):
    """A child with a parent to watch spends no CPU while nothing happens (it used to wake every 50 ms: 2.5 ms of
    CPU per second), and still sees its parent die at once (a pidfd), then exits hard."""
    import subprocess
    import sys

    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    # the parent: a shell-less Python that starts the child, says its pid, and waits to be killed
    parent = subprocess.Popen([sys.executable, "-c", (
        "import subprocess, sys, time\n"
        f"c = subprocess.Popen([sys.executable, {str(script)!r}, '2.0', '30'], stdout=sys.stdout)\n"
        "print(c.pid, flush=True)\n"
        "time.sleep(60)\n")], stdout=subprocess.PIPE, text=True)
    child = None
    try:
        child = int(parent.stdout.readline())
        idle = parent.stdout.readline()  # after the child's 2 s of sleep
        assert idle.startswith("idle cpu ") and float(idle.split()[-1]) < 0.002, idle
        t0 = time.monotonic()
        parent.kill()
        parent.wait(10)
        deadline = t0 + 10.0
        while time.monotonic() < deadline:  # the child ends (bounded): its exit code is its parent's to read
            if not _running(child):
                break
            time.sleep(0.02)
        else:
            raise AssertionError("the child outlived its parent by 10 s")
        assert time.monotonic() - t0 < 5.0  # the parent's death seen at once, then PARENT_GRACE s to stop
    finally:
        for pid in (child,):
            if pid is not None:
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        if parent.poll() is None:
            parent.kill()
            parent.wait(10)
