"""Every Zenoh key expression of a run, in one place: ``voronav/<run>/...``.

Robots find neighbours through spatial cells: the world publishes each tick's beacon deliveries to the cell of
the sender's position (``cell/<cx>/<cy>``) and a robot subscribes to the cells its sensing disk overlaps, so
Zenoh routes a robot only its surroundings' traffic. Per robot: ``agent/<id>/tick`` (world to robot) and
``agent/<id>/step`` (robot to world). The reservation service answers queries on ``reservation/handle`` and
serves its state on ``reservation/corridor/<id>``. Liveliness tokens live under ``alive/``.
"""

from __future__ import annotations

import math
import re

from voronav.world.errors import VoronavError

ROOT = "voronav"
_RUN_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class KeyExprError(VoronavError):
    """A run id or key expression that is not valid."""


def check_run_id(run: str) -> str:
    """``run`` if it is a valid run id (letters, digits, ``_ . -``; at most 64), else a KeyExprError."""
    if not isinstance(run, str) or not _RUN_ID.match(run):
        raise KeyExprError(f"run id {run!r} is not valid: use 1-64 letters, digits, '_', '.' or '-', "
                        "starting with a letter or digit")
    return run


class Keys:
    """The key expressions of one run."""

    def __init__(self, run: str) -> None:
        self.run = check_run_id(run)
        self.root = f"{ROOT}/{run}"

    # world <-> robots
    def tick(self, robot: int) -> str:
        return f"{self.root}/agent/{int(robot)}/tick"

    def step(self, robot: int) -> str:
        return f"{self.root}/agent/{int(robot)}/step"

    @property
    def all_steps(self) -> str:
        return f"{self.root}/agent/*/step"

    def cell(self, cx: int, cy: int) -> str:
        return f"{self.root}/cell/{int(cx)}/{int(cy)}"

    @property
    def all_cells(self) -> str:
        return f"{self.root}/cell/*/*"

    # the world
    @property
    def scenario(self) -> str:
        """Queryable: the resolved scenario as JSON (processes on other machines fetch it)."""
        return f"{self.root}/world/scenario"

    @property
    def progress(self) -> str:
        return f"{self.root}/world/progress"

    @property
    def result(self) -> str:
        """The final metrics as JSON, published once when the run ends."""
        return f"{self.root}/world/result"

    # the reservation service
    @property
    def reservation(self) -> str:
        return f"{self.root}/reservation/handle"

    def corridor(self, corridor: int) -> str:
        return f"{self.root}/reservation/corridor/{int(corridor)}"

    @property
    def all_corridors(self) -> str:
        return f"{self.root}/reservation/corridor/*"

    # liveliness
    def alive_agent(self, robot: int) -> str:
        return f"{self.root}/alive/agent/{int(robot)}"

    @property
    def alive_agents(self) -> str:
        return f"{self.root}/alive/agent/*"

    @property
    def alive_world(self) -> str:
        return f"{self.root}/alive/world"

    @property
    def alive_service(self) -> str:
        return f"{self.root}/alive/reservation"

    @property
    def everything(self) -> str:
        return f"{self.root}/**"

    def robot_of(self, key: str) -> int:
        """The robot id in ``.../agent/<id>/...`` or ``.../alive/agent/<id>``; KeyExprError when there is none."""
        parts = str(key).split("/")
        for i, part in enumerate(parts[:-1]):
            if part == "agent" and parts[i + 1].isdigit():
                return int(parts[i + 1])
        raise KeyExprError(f"no robot id in key {key!r}")

    def cell_of_key(self, key: str) -> tuple[int, int] | None:
        """(cx, cy) of a ``.../cell/<cx>/<cy>`` key; None when it is not one."""
        parts = str(key).split("/")
        if len(parts) >= 3 and parts[-3] == "cell":
            try:
                return int(parts[-2]), int(parts[-1])
            except ValueError:
                return None
        return None

    def corridor_of(self, key: str) -> int:
        """The corridor id in ``.../reservation/corridor/<id>``; KeyExprError when there is none."""
        last = str(key).rsplit("/", 1)[-1]
        if not last.lstrip("-").isdigit():
            raise KeyExprError(f"no corridor id in key {key!r}")
        return int(last)


CELLS_PER_SENSING = 0.5  # a spatial cell is two sensing radii wide: a robot listens to 1-4 cells, not 4-9


def cell_size_for(sensing_radius: float) -> float:
    """The side of the spatial cells (m) for robots that sense this far."""
    return float(sensing_radius) / CELLS_PER_SENSING


def cell_of(x: float, y: float, size: float) -> tuple[int, int]:
    """The spatial cell (cx, cy) holding point (x, y) for cells of ``size`` metres."""
    return int(math.floor(x / size)), int(math.floor(y / size))


def cells_in_disk(x: float, y: float, radius: float, size: float) -> set[tuple[int, int]]:
    """Every cell of ``size`` metres that a disk of ``radius`` around (x, y) overlaps."""
    out = set()
    cx0, cy0 = cell_of(x - radius, y - radius, size)
    cx1, cy1 = cell_of(x + radius, y + radius, size)
    r2 = radius * radius
    for cx in range(cx0, cx1 + 1):
        for cy in range(cy0, cy1 + 1):
            # distance from the centre to the nearest point of the cell's square
            dx = max(cx * size - x, 0.0, x - (cx + 1) * size)
            dy = max(cy * size - y, 0.0, y - (cy + 1) * size)
            if dx * dx + dy * dy <= r2:
                out.add((cx, cy))
    return out
