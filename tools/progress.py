"""Progress for long work, honest about what it counts.

On a terminal: a tqdm bar (a well-kept, dependency-free bar). Anywhere else (a log file, CI, a pipe): one plain
line every :data:`LINE_EVERY` seconds and a last one at the end, never the bar's ``\\r`` redraws.

A run's bar counts what the user waits for, robots arrived of N, with sim time, collisions and the sim rate
beside it. It shows no ETA: arrivals come in bursts near the end of a run, so a rate of arrivals would promise
minutes for a one-minute run. Before the first tick it says what is happening ("starting: 12/20 agents live").
"""

from __future__ import annotations

import sys
import time
from typing import IO

from tqdm import tqdm

LINE_EVERY = 10.0  # s between plain progress lines when stderr is not a terminal


def _is_tty(stream: IO[str]) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or not a real stream
        return False


class LineProgress:
    """The subset of tqdm's interface the project uses, printing a plain line every ``every`` seconds."""

    def __init__(self, total: int | None = None, *, desc: str = "", unit: str = "it", initial: int = 0,
                 file: IO[str] | None = None, every: float = LINE_EVERY, clock=time.monotonic) -> None:
        self.total = total
        self.n = initial
        self.desc = desc
        self.unit = unit
        self.file = file or sys.stderr
        self.every = every
        self._clock = clock
        self._t0 = clock()
        self._last = float("-inf")  # the first line at once, then one every ``every`` s
        self._postfix = ""
        self._closed = False

    def _line(self) -> str:
        count = f"{self.n}/{self.total} {self.unit}" if self.total is not None else f"{self.n} {self.unit}"
        head = f"{self.desc}: " if self.desc else ""
        tail = f", {self._postfix}" if self._postfix else ""
        return f"{head}{count}{tail} ({self._clock() - self._t0:.0f} s)"

    def _maybe_print(self, force: bool = False) -> None:
        now = self._clock()
        if force or now - self._last >= self.every:
            self._last = now
            print(self._line(), file=self.file, flush=True)

    def update(self, k: int = 1) -> None:
        self.n += k
        self._maybe_print()

    def set_postfix_str(self, text: str, refresh: bool = True) -> None:
        self._postfix = text
        self._maybe_print()

    def set_description_str(self, text: str, refresh: bool = True) -> None:
        self.desc = text

    def refresh(self) -> None:
        self._maybe_print()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._maybe_print(force=True)


def make_bar(total: int | None = None, *, desc: str = "", unit: str = "it", initial: int = 0,
             disable: bool = False, file: IO[str] | None = None, bar_format: str | None = None):
    """A tqdm bar on a terminal, :class:`LineProgress` elsewhere, or a disabled tqdm (``disable``)."""
    stream = file or sys.stderr
    if disable or _is_tty(stream):
        return tqdm(total=total, desc=desc or None, unit=unit, initial=initial, disable=disable, file=stream,
                    bar_format=bar_format, dynamic_ncols=True)
    return LineProgress(total, desc=desc, unit=unit, initial=initial, file=stream)


class RunProgress:
    """One run's progress: "starting" while processes come up, then robots arrived of N with sim time and
    collisions beside it."""

    BAR = "{desc}{percentage:3.0f}%|{bar}| {n}/{total} arrived [{elapsed}]{postfix}"

    def __init__(self, agents: int, *, time_limit: float | None = None, disable: bool = False,
                 file: IO[str] | None = None) -> None:
        self.agents = agents
        self.time_limit = time_limit
        self.bar = make_bar(agents, unit="arrived", disable=disable, file=file, bar_format=self.BAR)
        self.bar.set_postfix_str("starting", refresh=True)
        self._wall0 = time.monotonic()
        self._started = False

    def starting(self, what: str) -> None:
        """Before the first tick: what is being waited for, e.g. ``12/20 agents live``."""
        self.bar.set_postfix_str(f"starting: {what}", refresh=True)

    def update(self, t: float, arrived: int, collided: int) -> None:
        """The world's progress: sim time ``t``, robots arrived and collided so far."""
        if not self._started:
            self._started = True
            self._wall0 = time.monotonic()
        self.bar.update(int(arrived) - self.bar.n)
        wall = time.monotonic() - self._wall0
        rate = f", {t / wall:.1f} sim s/s" if wall > 1.0 and t > 0 else ""
        limit = f"/{self.time_limit:.0f}" if self.time_limit else ""
        self.bar.set_postfix_str(f"sim {t:.0f}{limit} s, collided {collided}{rate}", refresh=True)

    def __enter__(self) -> RunProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()
