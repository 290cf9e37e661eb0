"""Progress bars for long work (tqdm: a well-kept, dependency-free bar that degrades to plain lines off a tty)."""

from __future__ import annotations

import sys

from tqdm import tqdm


class RunProgress:
    """A bar over simulated time for one run: sim time, arrived/N, collisions."""

    def __init__(self, time_limit: float, agents: int, *, disable: bool = False) -> None:
        self.agents = agents
        self.bar = tqdm(total=round(time_limit), unit="sim s", disable=disable, file=sys.stderr,
                        bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} sim s [{elapsed}<{remaining}] {postfix}")
        self._last = 0.0

    def update(self, t: float, arrived: int, collided: int) -> None:
        self.bar.update(round(t) - round(self._last))
        self._last = t
        self.bar.set_postfix_str(f"arrived {arrived}/{self.agents}, collided {collided}", refresh=False)

    def __enter__(self) -> "RunProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.bar.close()
