"""``voronav animate RUN.mcap -o run.gif``: the robots, their Buffered Voronoi Cells and the corridors'
reservation state over time, from the recording alone (GIF via Pillow; MP4 when ffmpeg is on the PATH)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Circle, Patch  # noqa: E402
from matplotlib.patches import Polygon as MplPolygon

from voronav.tools.plots import draw_map  # noqa: E402
from voronav.world.errors import VoronavError  # noqa: E402

STATUS_COLOURS = {"driving": "#3373ff", "waiting": "#ffbf00", "arrived": "#2ca02c", "collided": "#d62728",
                  "dead": "#555555"}
CORRIDOR_COLOURS = {0: "#2ca02c", 1: "#1f5fd6", -1: "#ff7f0e"}  # free, reserved forward, reserved backward


def _bvc_frames(mcap: Path) -> list[tuple[float, dict[int, list]]]:
    """(t, robot -> polygon) from the recording's /scene/bvc topic."""
    from mcap.reader import make_reader

    out = []
    with open(mcap, "rb") as f:
        for _s, _c, message in make_reader(f).iter_messages(topics=["/scene/bvc"]):
            upd = json.loads(message.data)
            polys = {}
            for ent in upd.get("entities", []):
                rid = int(ent["id"].split("/")[1])
                if ent["lines"]:
                    polys[rid] = [(p["x"], p["y"]) for p in ent["lines"][0]["points"]]
            out.append((message.log_time / 1e9, polys))
    return out


def animate_run(mcap: Path | str, out: Path | str, *, every: float = 0.5, fps: int = 10,
                progress=None) -> Path:
    """Write an animation of the run: one frame per ``every`` sim seconds, ``fps`` frames per second."""
    from voronav.tools.runfile import load_run
    from voronav.world.corridors import scenario_corridors

    mcap, out = Path(mcap), Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise VoronavError(f"{out}: the animation must be a .gif or .mp4 file")
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise VoronavError("writing .mp4 needs ffmpeg on the PATH; write a .gif instead")
    run = load_run(mcap)
    sc = run.scenario
    corridors = scenario_corridors(sc)
    step = max(1, int(round(every / sc.dt)))
    rows = list(range(0, len(run.times), step))
    if rows[-1] != len(run.times) - 1:
        rows.append(len(run.times) - 1)
    bvcs = _bvc_frames(mcap)
    bvc_t = np.array([t for t, _ in bvcs]) if bvcs else np.zeros(0)
    resv = run.corridor_states()
    resv_t = np.array([t for t, _ in resv]) if resv else np.zeros(0)

    xmin, ymin, xmax, ymax = sc.world.bounds
    w, h = xmax - xmin, ymax - ymin
    # the map fills 94 % of the width and 86 % of the height (the title above, the legend below)
    fig_w = max(3.0, 9.0 * w / max(w, h))
    fig, ax = plt.subplots(figsize=(fig_w, fig_w * 0.94 * (h / w) / 0.86))
    draw_map(ax, sc.world, corridors)
    corridor_patches = []
    for c in corridors:
        patch = MplPolygon(np.asarray(c.polygon.exterior.coords), closed=True, alpha=0.45,
                           facecolor=CORRIDOR_COLOURS[0], edgecolor="none", zorder=2)
        ax.add_patch(patch)
        corridor_patches.append((c.id, patch))
    n = len(run.ids)
    radius = run.states["radius"][0]
    discs = [Circle((0, 0), radius[i], zorder=4, linewidth=0.6, edgecolor="black") for i in range(n)]
    for d in discs:
        ax.add_patch(d)
    cells = [MplPolygon(np.zeros((3, 2)), closed=True, fill=False, edgecolor="#7f7f7f", linewidth=0.6,
                        zorder=3, visible=False) for _ in range(n)]
    for c in cells:
        ax.add_patch(c)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_xlabel("")
    ax.set_ylabel("")
    title = ax.set_title("", fontsize=9)
    legend = [Patch(facecolor=c, edgecolor="black", linewidth=0.5, label=name)
              for name, c in STATUS_COLOURS.items()]
    legend += [Patch(facecolor=CORRIDOR_COLOURS[k], alpha=0.6, label=name)
               for k, name in ((0, "corridor free"), (1, "reserved forward"), (-1, "reserved backward"))]
    legend.append(Line2D([], [], color="#7f7f7f", linewidth=0.8, label="buffered Voronoi cell"))
    fig.legend(handles=legend, loc="lower center", ncol=3, fontsize=7, frameon=False)
    fig.subplots_adjust(left=0.03, right=0.97, top=0.95, bottom=0.09)
    status_steps: dict[int, int] = {}
    steps_by_tick: dict[int, dict[int, int]] = {}
    for s in run.steps:
        steps_by_tick.setdefault(int(s["tick"]), {})[int(s["robot"])] = int(s["status"])

    def frame(k: int):
        row = rows[k]
        tick = int(run.ticks[row])
        for t in range(max(0, tick - step), tick + 1):
            status_steps.update(steps_by_tick.get(t, {}))
        t = float(run.times[row])
        st = run.states
        for i in range(n):
            discs[i].center = (st["x"][row, i], st["y"][row, i])
            if st["collided"][row, i]:
                name = "collided"
            elif not st["alive"][row, i]:
                name = "dead"
            elif st["arrived"][row, i]:
                name = "arrived"
            else:
                name = "waiting" if status_steps.get(int(run.ids[i])) == 2 else "driving"
            discs[i].set_facecolor(STATUS_COLOURS[name])
        if bvc_t.size:
            j = int(np.searchsorted(bvc_t, t + 1e-9) - 1)
            polys = bvcs[j][1] if j >= 0 else {}
            for i in range(n):
                poly = polys.get(int(run.ids[i]))
                cells[i].set_visible(bool(poly) and len(poly) >= 3)
                if poly and len(poly) >= 3:
                    cells[i].set_xy(np.asarray(poly))
        states = {}
        if resv_t.size:
            j = int(np.searchsorted(resv_t, t + 1e-9) - 1)
            states = resv[j][1] if j >= 0 else {}
        for cid, patch in corridor_patches:
            cs = states.get(cid)
            key = 0 if cs is None or cs.get("status") != "reserved" else int(cs.get("direction") or 1)
            patch.set_facecolor(CORRIDOR_COLOURS.get(key, CORRIDOR_COLOURS[1]))
        arrived = int(st["arrived"][row].sum())
        collided = int(st["collided"][row].sum())
        title.set_text(f"{sc.name} · {run.config.get('variant', '?')} · t = {t:5.1f} s · arrived {arrived}/{n}"
                       f" · collided {collided}")
        if progress is not None:
            progress(k + 1, len(rows))
        return [*discs, *cells, *(p for _, p in corridor_patches), title]

    anim = FuncAnimation(fig, frame, frames=len(rows), blit=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    writer = PillowWriter(fps=fps) if suffix == ".gif" else FFMpegWriter(fps=fps)
    anim.save(str(out), writer=writer, dpi=80)
    plt.close(fig)
    return out
