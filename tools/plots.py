"""Pictures: the scenario map with corridors, starts and goals; later, paths of a run."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on servers and CI
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Circle, Polygon as MplPolygon  # noqa: E402

from world.corridors import Corridor  # noqa: E402
from world.geometry import WorldMap  # noqa: E402

OBSTACLE_COLOUR = "#5b6770"
CORRIDOR_COLOUR = "#f2a541"


def draw_map(ax, world: WorldMap, corridors: tuple[Corridor, ...] = (), *, label_corridors: bool = True) -> None:
    """Bounds, obstacles and corridors (with their ids) on a matplotlib axis, in metres."""
    xmin, ymin, xmax, ymax = world.bounds
    ax.add_patch(MplPolygon([(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax)], closed=True,
                            fill=False, edgecolor="black", linewidth=1.5))
    for poly in world.obstacles:
        ax.add_patch(MplPolygon(list(poly.exterior.coords), closed=True, facecolor=OBSTACLE_COLOUR,
                                edgecolor="none"))
    for c in corridors:
        ax.add_patch(MplPolygon(list(c.polygon.exterior.coords), closed=True, facecolor=CORRIDOR_COLOUR,
                                alpha=0.55, edgecolor="#b36b00", linewidth=0.8))
        if label_corridors:
            cx, cy = c.centre
            ax.text(cx, cy, f"C{c.id}", ha="center", va="center", fontsize=7, rotation=90 if
                    abs(c.ends[1][1] - c.ends[0][1]) > abs(c.ends[1][0] - c.ends[0][0]) else 0,
                    color="black", fontweight="bold",
                    bbox=dict(boxstyle="round,pad=0.15", facecolor="white", edgecolor="none", alpha=0.8))
    ax.set_xlim(xmin - 0.5, xmax + 0.5)
    ax.set_ylim(ymin - 0.5, ymax + 0.5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _map_figure(world: WorldMap):
    """A figure sized to the map's aspect ratio."""
    w, h = world.width, world.height
    scale = 9.0 / max(w, h)
    return plt.subplots(figsize=(max(4.0, w * scale) + 1.5, max(4.0, h * scale) + 0.8), dpi=130)


def _save(fig, ax, title: str, out: Path) -> Path:
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def scenario_figure(world: WorldMap, corridors: tuple[Corridor, ...], starts, goals, radius: float,
                    title: str, out: Path) -> Path:
    """Write a PNG of the map, its corridors, and each agent's start (disk, numbered) and goal (cross)."""
    fig, ax = _map_figure(world)
    draw_map(ax, world, corridors)
    cmap = plt.get_cmap("tab20")
    for i, (s, g) in enumerate(zip(starts, goals)):
        colour = cmap(i % 20)
        ax.plot([s[0], g[0]], [s[1], g[1]], color=colour, linewidth=0.5, alpha=0.35)
        ax.add_patch(Circle((s[0], s[1]), radius, facecolor=colour, edgecolor="black", linewidth=0.5))
        ax.plot(g[0], g[1], marker="x", color=colour, markersize=5, markeredgewidth=1.5)
        if len(starts) <= 60:
            ax.text(s[0], s[1], str(i), ha="center", va="center", fontsize=4.5)
    return _save(fig, ax, title, out)


def trajectory_figure(world: WorldMap, corridors: tuple[Corridor, ...], poses, radius: float, title: str,
                      out: Path, *, collided=None, arrived=None) -> Path:
    """Write a PNG of every robot's path (T, N, 3 poses) over the map, like the paper's trajectory figures: start
    as a hollow disk, end as a filled one (red edge: collided; grey fill: did not arrive)."""
    import numpy as np

    poses = np.asarray(poses)
    fig, ax = _map_figure(world)
    draw_map(ax, world, corridors)
    cmap = plt.get_cmap("tab20")
    n = poses.shape[1]
    for i in range(n):
        colour = cmap(i % 20)
        ax.plot(poses[:, i, 0], poses[:, i, 1], color=colour, linewidth=0.9, alpha=0.9)
        ax.add_patch(Circle((poses[0, i, 0], poses[0, i, 1]), radius, fill=False, edgecolor=colour, linewidth=0.8))
        bad = collided is not None and bool(collided[i])
        done = arrived is None or bool(arrived[i])
        ax.add_patch(Circle((poses[-1, i, 0], poses[-1, i, 1]), radius, facecolor=colour if done else "#bbbbbb",
                            edgecolor="red" if bad else "black", linewidth=1.2 if bad else 0.5))
    return _save(fig, ax, title, out)


def run_figure(mcap: Path | str, out: Path | str) -> Path:
    """The trajectories PNG of a recorded run (its MCAP file alone)."""
    from tools.runfile import load_run
    from world.corridors import detect_corridors

    run = load_run(mcap)
    sc = run.scenario
    corridors = detect_corridors(sc.world, sc.robot.radius, margin=sc.planner.margin)
    arrived, collided = run.states["arrived"][-1], run.states["collided"][-1]
    n = len(run.ids)
    title = (f"{sc.name} · {run.config.get('variant', '?')} · {n} agents · arrived {int(arrived.sum())}/{n}, "
             f"collided {int(collided.sum())}")
    return trajectory_figure(sc.world, corridors, run.poses, sc.robot.radius, title, Path(out),
                             collided=collided, arrived=arrived)
