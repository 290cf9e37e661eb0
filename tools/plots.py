"""Pictures: the scenario map with corridors, starts and goals; later, paths of a run."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; no display on servers and CI
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from matplotlib.patches import Polygon as MplPolygon

from voronav.world.corridors import Corridor  # noqa: E402
from voronav.world.geometry import WorldMap  # noqa: E402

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
    from voronav.tools.runfile import load_run
    from voronav.world.corridors import scenario_corridors

    run = load_run(mcap)
    sc = run.scenario
    corridors = scenario_corridors(sc)
    arrived, collided = run.states["arrived"][-1], run.states["collided"][-1]
    n = len(run.ids)
    title = (f"{sc.name} · {run.config.get('variant', '?')} · {n} agents · arrived {int(arrived.sum())}/{n}, "
             f"collided {int(collided.sum())}")
    return trajectory_figure(sc.world, corridors, run.poses, sc.robot.radius, title, Path(out),
                             collided=collided, arrived=arrived)


def why_figure(mcap: Path | str, out: Path | str) -> Path:
    """The robots that did not arrive, on the map at the end of the run: each with what it waits for, an arrow
    to every robot it waits on (red along a wait-for cycle), the corridors as recorded."""
    import json

    from shapely.geometry import Polygon

    from voronav.tools.explain import explain
    from voronav.tools.runfile import load_run

    run = load_run(mcap)
    sc = run.scenario
    ex = explain(run)
    fig, ax = _map_figure(sc.world)
    draw_map(ax, sc.world, ())
    for c in json.loads(run.config.get("corridors", "[]")):
        poly = Polygon(c["polygon"])
        ax.add_patch(MplPolygon(list(poly.exterior.coords), closed=True, facecolor=CORRIDOR_COLOUR, alpha=0.45,
                                edgecolor="#b36b00", linewidth=0.6))
        ax.text(poly.centroid.x, poly.centroid.y, f"C{c['id']}", ha="center", va="center", fontsize=6)
    row = {int(r): i for i, r in enumerate(run.ids)}
    fx, fy = run.states["x"][-1], run.states["y"][-1]
    arrived = run.states["arrived"][-1]
    for i in range(len(run.ids)):
        ax.add_patch(Circle((fx[i], fy[i]), sc.robot.radius, facecolor="#cfe8cf" if arrived[i] else "#eeeeee",
                            edgecolor="#888888", linewidth=0.4))
    on_cycle = {(c[k], c[(k + 1) % len(c)]) for c in ex.cycles for k in range(len(c))}
    for s in ex.stuck:
        ax.add_patch(Circle((s.x, s.y), sc.robot.radius, facecolor="#ff9999", edgecolor="red", linewidth=1.0))
        ax.text(s.x, s.y + sc.robot.radius + 0.15, f"{s.robot}:{s.wait.name.lower()}", ha="center", fontsize=6)
        for o in s.wait_on:
            if o in row and o != s.robot:
                j = row[o]
                red = (s.robot, o) in on_cycle
                ax.annotate("", xy=(fx[j], fy[j]), xytext=(s.x, s.y),
                            arrowprops=dict(arrowstyle="->", color="red" if red else "#444444",
                                            linewidth=1.2 if red else 0.7))
    title = (f"{sc.name} · {run.config.get('variant', '?')} · {len(ex.stuck)} of {len(run.ids)} did not arrive · "
             f"{len(ex.cycles)} wait-for cycles · end: {ex.end_reason}")
    return _save(fig, ax, title, Path(out))


SWEEP_PANELS = (("success_rate", "success rate"), ("collided_fraction", "collided fraction"),
                ("deadlocked_fraction", "deadlocked fraction"))


# each variant keeps its colour (tab10 index, by VARIANT_ORDER) and dash in every sweep figure
VARIANT_DASHES = ("-", "--", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1)))


def _sweep_axis_figure(rows: list[dict], x: str, xlabel: str, fixed: dict, title: str, out: Path) -> Path:
    """Three panels (SR, collided, deadlocked) against ``x``; one line per variant: the mean over seeds, and a
    band from the lowest to the highest seed."""
    import numpy as np

    from voronav.tools.sweep import VARIANT_ORDER

    order = {v: i for i, v in enumerate(VARIANT_ORDER)}
    variants = sorted({r["variant"] for r in rows}, key=lambda v: (order.get(v, len(order)), v))
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8), sharex=True)
    cmap = plt.get_cmap("tab10")
    for col, (metric, label) in enumerate(SWEEP_PANELS):
        ax = axes[col]
        for var in variants:
            # one colour and dash per variant in every figure; dashes keep coinciding lines visible
            i = order.get(var, len(order) + sorted(variants).index(var))
            style = VARIANT_DASHES[i % len(VARIANT_DASHES)]
            sel = [r for r in rows if r["variant"] == var and all(r[k] == v for k, v in fixed.items())]
            xs = sorted({float(r[x]) for r in sel})
            if not xs:
                continue
            vals = [[float(r[metric]) for r in sel if float(r[x]) == xv and r[metric] is not None] for xv in xs]
            mean = np.array([np.mean(v) if v else np.nan for v in vals])
            lo = np.array([np.min(v) if v else np.nan for v in vals])
            hi = np.array([np.max(v) if v else np.nan for v in vals])
            ax.plot(xs, mean, marker="o", markersize=4, color=cmap(i % 10), label=var, linewidth=1.6,
                    linestyle=style)
            ax.fill_between(xs, lo, hi, color=cmap(i % 10), alpha=0.15, linewidth=0)
        ax.set_xlabel(xlabel)
        ax.set_title(label)
        ax.set_ylim(-0.03, 1.03)
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="center right", title="variant", title_fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.91, 1))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def sweep_figures(csv_path: Path | str, out_prefix: Path | str) -> list[Path]:
    """PNGs from a sweep's CSV: SR, collided and deadlocked fractions against delay (one figure per loss value)
    and against loss (one per delay value), one line per variant, the band spanning the seeds."""
    from voronav.tools.sweep import read_rows
    from voronav.world.errors import VoronavError

    rows = read_rows(Path(csv_path))
    if not rows:
        raise VoronavError(f"{csv_path}: no runs in this sweep CSV")
    prefix = Path(out_prefix)
    for r in rows:
        r["delay"] = max(float(r["beacon_delay_ms"]), float(r["resv_delay_ms"]))
    others = ("env", "agents", "spacing", "jitter_ms")
    written = []
    for key in sorted({tuple(r[k] for k in others) for r in rows}):
        base = dict(zip(others, key))
        sub = [r for r in rows if all(r[k] == v for k, v in base.items())]
        env = Path(str(base["env"])).stem
        n = base["agents"] or sub[0].get("agents_run") or "-"
        sp = "-" if base["spacing"] is None else f"{base['spacing']:g}"
        what = f"{env}, {n} agents, spacing {sp} m, jitter {base['jitter_ms']:g} ms"
        tag = f"{env}-n{n}-s{sp}-j{base['jitter_ms']:g}"
        if len({r["delay"] for r in sub}) > 1:
            for loss in sorted({r["loss"] for r in sub}):
                out = prefix.parent / f"{prefix.name}-{tag}-delay-loss{loss:g}.png"
                written.append(_sweep_axis_figure(sub, "delay", "delay (ms, both channels)", {"loss": loss},
                                                  f"{what}, loss {loss:g}", out))
        if len({r["loss"] for r in sub}) > 1:
            for delay in sorted({r["delay"] for r in sub}):
                out = prefix.parent / f"{prefix.name}-{tag}-loss-delay{delay:g}.png"
                written.append(_sweep_axis_figure(sub, "loss", "loss probability (both channels)",
                                                  {"delay": delay}, f"{what}, delay {delay:g} ms", out))
    if not written:
        raise VoronavError(f"{csv_path}: delay and loss each take a single value: nothing to plot against")
    return written
