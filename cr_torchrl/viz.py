"""Pictures of grid strategies: a strip of panels, one per grid step (as the paper's Fig. 7).

Shared by ``cr-plan`` and ``cr-rollout``. Each panel shows the walls, every car on the map in its colour
(car k of the scenario: orange, cyan, white, pink, lime; front cell bright, back cell dark, the car id in
the front cell) and, as rings, the goals of the cars still driving. A ``leave`` car is gone after the
step it arrives in; a ``stay`` car stays on its goal.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cr_opt.atomic import atomic_write
from cr_opt.scenario import Pose2
from cr_opt.strategies import Strategies
from cr_torchrl.grid.render import SLOT_RGB

WALL_COLOR = (0.16, 0.22, 0.55)
FREE_COLOR = (0.06, 0.06, 0.07)
GRID_COLOR = (0.30, 0.30, 0.33)


def car_colors(k: int) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(front, back) colours of the k-th car of a scenario, as 0..1 RGB."""
    f, b = SLOT_RGB[k % len(SLOT_RGB)]
    return tuple(c / 255 for c in f), tuple(c / 255 for c in b)


def poses_at(strategies: Strategies, step: int) -> list[Pose2 | None]:
    """Where each car is after ``step`` grid steps (None: it has left the map)."""
    out: list[Pose2 | None] = []
    for v in strategies.scenario.vehicles:
        seq = strategies.states[v.id]
        if step < len(seq):
            out.append(seq[step])
        elif strategies.arrived[v.id] and v.on_arrival == "leave":
            out.append(None)
        else:
            out.append(seq[-1])  # parked on its goal (stay), or waiting where its list ended
    return out


def _view(scenario) -> tuple[int, int, int, int]:
    """Cell window (x0, x1, y0, y1), inclusive: the free cells plus a one-cell margin."""
    free = scenario.free_cells()
    xs, ys = [c[0] for c in free], [c[1] for c in free]
    return (max(min(xs) - 1, 0), min(max(xs) + 1, scenario.width - 1),
            max(min(ys) - 1, 0), min(max(ys) + 1, scenario.height - 1))


def panel_steps(makespan: int, max_panels: int) -> list[int]:
    """Every step 0 .. makespan, or ``max_panels`` of them evenly spread (first and last included)."""
    if makespan + 1 <= max_panels:
        return list(range(makespan + 1))
    return sorted({round(i * makespan / (max_panels - 1)) for i in range(max_panels)})


def save_strip(strategies: Strategies, path: str | Path, cols: int | None = None, max_panels: int = 48) -> Path:
    """Draw one panel per grid step (0 .. makespan) and write the PNG atomically to ``path``.

    A long strategy (e.g. a rollout that never arrives, up to the 500-step limit) gets ``max_panels``
    panels at evenly spread steps, each labelled with its step."""
    fig = strip_figure(strategies, cols, max_panels)
    return atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=150))


def strip_array(strategies: Strategies, max_panels: int = 24, dpi: int = 90) -> np.ndarray:
    """The same strip as an ``[H, W, 3]`` uint8 image (TensorBoard's ``eval/rollout``)."""
    fig = strip_figure(strategies, None, max_panels)
    fig.set_dpi(dpi)
    canvas = fig.canvas
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def strip_figure(strategies: Strategies, cols: int | None = None, max_panels: int = 48):
    """The matplotlib Figure of :func:`save_strip` (no pyplot)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Circle, Rectangle

    sc = strategies.scenario
    shown_steps = panel_steps(strategies.makespan, max(2, max_panels))
    steps = len(shown_steps)
    cols = max(1, min(cols or min(steps, 4 if steps <= 12 else 6 if steps <= 30 else 8), steps))
    rows = math.ceil(steps / cols)
    x0, x1, y0, y1 = _view(sc)
    wc, hc = x1 - x0 + 1, y1 - y0 + 1
    scale = 0.28  # inches per cell
    fig_h = rows * (hc * scale + 0.35) + 0.5
    fig = Figure(figsize=(cols * wc * scale + 0.2, fig_h))
    FigureCanvasAgg(fig)  # no pyplot: no global state, works without a display
    axes = fig.subplots(rows, cols, squeeze=False)
    walls = np.array(sc.wall_grid(), dtype=bool)  # [W, H]
    img = np.where(walls[x0:x1 + 1, y0:y1 + 1].T[..., None], WALL_COLOR, FREE_COLOR)  # [y, x, 3]
    done_at = {v.id: (len(strategies.states[v.id]) - 1 if strategies.arrived[v.id] else None)
               for v in sc.vehicles}
    for panel in range(rows * cols):
        ax = axes[panel // cols][panel % cols]
        ax.set_axis_off()
        if panel >= steps:
            continue
        t = shown_steps[panel]
        ax.imshow(img, origin="lower", extent=(x0, x1 + 1, y0, y1 + 1), interpolation="nearest")
        # the grid lines as two collections, not one artist per line (with the titles below: 0.58 s instead of
        # 1.0 s for parking_4v's strip, which TensorBoard's eval/rollout draws at every evaluation)
        ax.vlines(range(x0, x1 + 2), y0, y1 + 1, colors=GRID_COLOR, lw=0.3)
        ax.hlines(range(y0, y1 + 2), x0, x1 + 1, colors=GRID_COLOR, lw=0.3)
        poses = poses_at(strategies, t)
        for k, v in enumerate(sc.vehicles):  # goals of the cars still driving
            if done_at[v.id] is not None and t >= done_at[v.id]:
                continue
            fc, _ = car_colors(k)  # the front ring solid, the back ring dashed, both bright
            for cell, ls in ((v.goal.front, "-"), (v.goal.back, (0, (2, 1.5)))):
                ax.add_patch(Circle((cell[0] + 0.5, cell[1] + 0.5), 0.34, fill=False, ec=fc, lw=1.5, ls=ls))
        for k, v in enumerate(sc.vehicles):
            p = poses[k]
            if p is None:
                continue
            fc, bc = car_colors(k)
            for cell, c in ((p.back, bc), (p.front, fc)):
                ax.add_patch(Rectangle((cell[0] + 0.07, cell[1] + 0.07), 0.86, 0.86, fc=c, ec="none"))
            # a bar joining the two cells shows which cells form one car
            (fx, fy), (bx, by) = p.front, p.back
            ax.plot([bx + 0.5, fx + 0.5], [by + 0.5, fy + 0.5], color=fc, lw=2.0, solid_capstyle="round")
            ax.text(fx + 0.5, fy + 0.5, str(v.id), ha="center", va="center", fontsize=6.5, color="black",
                    fontweight="bold")
        ax.set_xlim(x0, x1 + 1)
        ax.set_ylim(y0, y1 + 1)
        ax.set_aspect("equal")
        arrived = [str(v.id) for v in sc.vehicles if done_at[v.id] is not None and done_at[v.id] == t]
        if arrived:
            label = f"t = {t}  (" + (f"car {arrived[0]} arrives)" if len(arrived) == 1
                                      else f"cars {', '.join(arrived)} arrive)")
        else:
            label = f"t = {t}"
        # y given: matplotlib skips its automatic title placement (which measures every axis; with the axes
        # off it would put the title at 1.0 too)
        ax.set_title(label, fontsize=8, pad=2, y=1.0)
    src = strategies.source or {}
    title = f"{sc.name}: {src.get('kind', '?')}, makespan {strategies.makespan}"
    if src.get("kind") == "planner":
        title += ", proven optimal" if src.get("optimal") else ", not proven optimal"
    if not strategies.complete:
        title += ", incomplete"
    if steps < strategies.makespan + 1:
        title += f" ({steps} of {strategies.makespan + 1} steps shown)"
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(pad=0.3, h_pad=0.4, w_pad=0.3, rect=(0, 0, 1, 1 - 0.3 / fig_h))  # room for the title
    return fig
