"""One exception tree for the whole project: every error voronav raises on purpose derives from VoronavError."""

from __future__ import annotations


class VoronavError(Exception):
    """Base of every error voronav raises on purpose. ``exit_code`` is what the CLI exits with (2: bad input)."""

    exit_code = 2


class RunNotMadeError(VoronavError):
    """The input was valid but the run could not be made: a router that cannot be reached, a process that never
    came up, a world that ended without a result. The CLI exits 3."""

    exit_code = 3


class MissingExtraError(VoronavError):
    """An optional dependency is not installed; the message says which extra installs it (bad input: exit 2)."""


class ScenarioError(VoronavError):
    """A scenario file or built-in scenario is invalid. The message names the file, the key and what is wrong."""

    def __init__(self, message: str, *, source: str | None = None, key: str | None = None) -> None:
        self.source = source
        self.key = key
        where = ""
        if source:
            where += f"{source}: "
        if key:
            where += f"[{key}] "
        super().__init__(f"{where}{message}")


class MapFormatError(ScenarioError):
    """A MovingAI .map or .scen file does not follow the format."""


class PlanningError(VoronavError):
    """The planner could not answer: a pose off the lattice, an unreachable goal."""


class PrimitiveError(VoronavError):
    """Motion primitives could not be generated or a primitive file is invalid."""
