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
