"""Figures like the paper's Figs. 8-10 (matplotlib, Agg backend; every file written atomically).

* :func:`plot_progressive` - Fig. 8: the progressive steps for one car (Bezier pose interpolation,
  strategy-guided trajectory, collision-free trajectory, poses along the final trajectory), over the
  shrunk strategy-guided constraint squares.
* :func:`plot_snapshots` - Fig. 9: all cars at several times, with bodies, obstacles and the grid.
* :func:`plot_profiles` - Fig. 10: speed, steering angle, acceleration and steering rate with their limits.

Cars 0-3 are orange, cyan, grey and magenta, as in the paper. The functions take a :class:`PlotData`,
built from an :class:`~cr_opt.result.OptResult` or from a loaded trajectories file by :func:`plot_data`.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import FancyArrow, Polygon, Rectangle  # noqa: E402

from cr_opt.atomic import atomic_write  # noqa: E402
from cr_opt.geometry import body_polygon, front_axle  # noqa: E402
from cr_opt.result import CarTrajectory, OptResult  # noqa: E402
from cr_opt.scenario import Pose2, Scenario  # noqa: E402

# orange, cyan, grey, magenta (the paper's order), then blue, green, purple, brown for lots of up to 8 cars
CAR_COLORS = ("#ff7700", "#00b8a0", "#7f7f7f", "#e0007a", "#2f6fd6", "#5aa02c", "#8e4fc2", "#a0642d")
CAR_DARK = ("#9c4700", "#00695c", "#404040", "#80004a", "#1a3f7a", "#335c19", "#512d70", "#5c3a1a")
WALL_COLOR = "#d9dee6"
OBSTACLE_COLOR = "#5f6b7a"
GRID_COLOR = "#b8c0cc"
PROGRESSIVE_STAGES = (("bezier", "Pose interpolation (Bezier)"),
                      ("guided", "Strategy-guided trajectory"),
                      ("obca", "Collision-free trajectory"))


def car_color(scenario: Scenario, vid: int, dark: bool = False) -> str:
    idx = [v.id for v in scenario.vehicles].index(vid)
    pal = CAR_DARK if dark else CAR_COLORS
    return pal[idx % len(pal)]


@dataclass
class PlotData:
    """What the figures need, whichever way the trajectories came."""

    scenario: Scenario
    trajectories: dict[int, CarTrajectory]
    Ts: float | None
    status: str = "solved"
    states: dict[int, list[Pose2]] = field(default_factory=dict)  # the strategy per car, if known
    progressive: dict[str, dict[int, CarTrajectory]] = field(default_factory=dict)
    Ts_bar: float = 3.0  # RL-step time of the single-car stages
    shrink: float = 0.5
    failed: dict[tuple[str, int | None], str] = field(default_factory=dict)  # (stage, car) -> IPOPT status
    source_stage: str | None = None  # the stage the final trajectories come from
    step_times: list[float] | None = None  # one duration per grid step (else every step lasts Ts)
    # (stage, car) -> the clock of that car's last solve in a single-car stage: its step times where they
    # were free (per-step OBCA), else its Ts_bar
    stage_clocks: dict[tuple[str, int], float | list[float]] = field(default_factory=dict)

    def end_time(self) -> float:
        return max((tr.end_time for tr in self.trajectories.values()), default=0.0)

    @property
    def clock(self) -> float | list[float] | None:
        """How long the grid steps last: the step times, or the one Ts (None: unknown)."""
        return self.step_times or self.Ts

    def clock_label(self) -> str:
        if self.step_times:
            return f"step times {min(self.step_times):.2f}-{max(self.step_times):.2f} s"
        return f"Ts = {self.Ts:.3f} s" if self.Ts else "Ts n/a"


def step_boundaries(clock, T: float) -> list[float]:
    """The times t_k at which grid step k ends (t_0 = 0), up to T: k Ts for one step time ``clock``, or the
    running sums of per-step durations."""
    if not clock or T <= 0:
        return [0.0]
    if np.ndim(clock):
        ends = np.concatenate([[0.0], np.cumsum(np.asarray(clock, float))])
        return [float(x) for x in ends if x <= T + 1e-6]
    return [k * float(clock) for k in range(int(round(T / float(clock))) + 1)]


def source_stage(result: OptResult) -> str | None:
    """Which progressive stage an OptResult's final trajectories are (by identity), if any."""
    for name, cars in result.progressive.items():
        if cars and result.trajectories and all(cars.get(i) is tr for i, tr in result.trajectories.items()):
            return name
    return None


def _raw_states(strat: dict[str, Any]) -> dict[int, list[Pose2]]:
    out: dict[int, list[Pose2]] = {}
    try:
        for v in strat.get("vehicles", []):
            out[int(v["id"])] = [Pose2(tuple(s["front"]), tuple(s["back"])) for s in v["states"]]
    except (KeyError, TypeError, ValueError):
        return {}
    return out


def plot_data(obj: Any, config: dict[str, Any] | None = None) -> PlotData:
    """A :class:`PlotData` from an OptResult or a :class:`cr_opt.trajectories.Trajectories`."""
    from cr_opt.strategies import StrategiesError, validate_strategies_dict

    cfg = dict(config or getattr(obj, "config", None) or {})
    states: dict[int, list[Pose2]] = {}
    strat = getattr(obj, "strategies", None)
    if isinstance(obj, OptResult):
        trajs = obj.trajectories
        if strat is not None:
            states = strat.states
    else:
        trajs = obj.vehicles
        if isinstance(strat, dict):
            try:
                states = validate_strategies_dict(strat, source="<trajectories.strategies>").states
            except StrategiesError:  # draw what the file says, even if it is not a valid strategy
                states = _raw_states(strat)
    stages = [st.to_dict() if hasattr(st, "to_dict") else st for st in (obj.stages or [])]
    failed = {(st["name"], st.get("vehicle")): st["status"] for st in stages if not st.get("success", True)}
    src = source_stage(obj) if isinstance(obj, OptResult) else (getattr(obj, "extra", {}) or {}).get("source_stage")
    clocks = {}
    for st in stages:  # in solve order: the last record of a (stage, car) is the solve its trajectory has
        clock = st.get("step_times", st.get("Ts"))
        if st.get("vehicle") is not None and clock is not None:
            clocks[(st["name"], int(st["vehicle"]))] = clock
    return PlotData(scenario=obj.scenario, trajectories=dict(trajs), Ts=obj.Ts, status=obj.status, states=states,
                    progressive=dict(obj.progressive or {}), Ts_bar=float(cfg.get("Ts_bar", 3.0)),
                    shrink=float(cfg.get("shrink", 0.5)), failed=failed, source_stage=src,
                    step_times=getattr(obj, "step_times", None), stage_clocks=clocks)


# ------------------------------------------------------------------------------------------------------
# drawing helpers
# ------------------------------------------------------------------------------------------------------
def draw_lot(ax, scenario: Scenario, *, walls: bool = True, grid: bool = True, bounds: bool = False,
             labels: bool = False) -> None:
    """Wall cells, the grid, the obstacles and (optionally) the rear-axle box."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import ListedColormap

    L = scenario.cell_size
    W, H = scenario.width * L, scenario.height * L
    ax.set_facecolor("white")
    if walls:
        wall = np.array(scenario.wall_grid(), float).T  # [y][x]
        ax.imshow(np.ma.masked_equal(wall, 0.0), origin="lower", extent=(0, W, 0, H), interpolation="nearest",
                  cmap=ListedColormap([WALL_COLOR]), vmin=0, vmax=1, zorder=0, aspect="equal")
    if grid:
        segs = [[(x * L, 0), (x * L, H)] for x in range(scenario.width + 1)]
        segs += [[(0, y * L), (W, y * L)] for y in range(scenario.height + 1)]
        ax.add_collection(LineCollection(segs, colors=GRID_COLOR, linewidths=0.4, zorder=0.5))
    for m, poly in enumerate(scenario.obstacles):
        ax.add_patch(Polygon(np.asarray(poly), closed=True, facecolor=OBSTACLE_COLOR, edgecolor="#2f3640",
                             lw=0.8, alpha=0.9, zorder=1))
        if labels:
            c = np.mean(np.asarray(poly), axis=0)
            ax.text(c[0], c[1], f"O{m}", color="white", fontsize=6, ha="center", va="center", zorder=1.1)
    if bounds:
        (x0, x1), (y0, y1) = scenario.bounds["x"], scenario.bounds["y"]
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls=(0, (4, 3)), lw=0.6,
                               edgecolor="#8893a3", zorder=0.6))
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)


def view_box(scenario: Scenario, pad: float = 0.6) -> tuple[float, float, float, float]:
    """The region worth showing: the rear-axle box and the obstacles, plus ``pad``, within the map."""
    (x0, x1), (y0, y1) = scenario.bounds["x"], scenario.bounds["y"]
    for poly in scenario.obstacles:
        arr = np.asarray(poly)
        x0, x1 = min(x0, arr[:, 0].min()), max(x1, arr[:, 0].max())
        y0, y1 = min(y0, arr[:, 1].min()), max(y1, arr[:, 1].max())
    L = scenario.cell_size
    W, H = scenario.width * L, scenario.height * L
    return (max(0.0, x0 - pad), min(W, x1 + pad), max(0.0, y0 - pad), min(H, y1 + pad))


def set_view(ax, box: tuple[float, float, float, float]) -> None:
    ax.set_xlim(box[0], box[1])
    ax.set_ylim(box[2], box[3])


def draw_car(ax, scenario: Scenario, vid: int, x: float, y: float, psi: float, *, alpha: float = 0.85,
             fill: bool = True, lw: float = 0.9, zorder: float = 3, label: str | None = None,
             ls: Any = "-", arrow: bool = True) -> list:
    """A car body with a heading mark (and a label at the front axle); returns the artists."""
    color = car_color(scenario, vid)
    dark = car_color(scenario, vid, dark=True)
    body = body_polygon(scenario.vehicle, x, y, psi)
    out = [ax.add_patch(Polygon(body, closed=True, facecolor=color if fill else "none", edgecolor=dark, lw=lw,
                                alpha=alpha, zorder=zorder, ls=ls))]
    p = scenario.vehicle
    nose = p.length - p.rear_overhang
    c, s = math.cos(psi), math.sin(psi)
    if arrow:
        L0, L1 = 0.1 * nose, 0.45 * nose
        out.append(ax.add_patch(FancyArrow(x + L0 * c, y + L0 * s, (L1 - L0) * c, (L1 - L0) * s, width=0.12,
                                           head_width=0.7, head_length=0.55, length_includes_head=True,
                                           color=dark, alpha=min(1.0, alpha + 0.1), zorder=zorder + 0.1, lw=0)))
    if label is not None:
        fx, fy = front_axle(p, x, y, psi)
        out.append(ax.text(float(fx), float(fy), label, fontsize=7, color="white" if fill else dark,
                           ha="center", va="center", zorder=zorder + 0.2, fontweight="bold"))
    return out


def draw_squares(ax, scenario: Scenario, vid: int, states: list[Pose2], shrink: float) -> None:
    """The shrunk strategy-guided squares of every step: front (light) and back (dark), and their step k."""
    L = scenario.cell_size
    color = car_color(scenario, vid)
    dark = car_color(scenario, vid, dark=True)
    seen: dict[tuple[int, int], list[int]] = {}
    for k, s in enumerate(states):
        for cell, col, a in ((s.front, color, 0.16), (s.back, dark, 0.16)):
            ax.add_patch(Rectangle((cell[0] * L + shrink, cell[1] * L + shrink), L - 2 * shrink, L - 2 * shrink,
                                   facecolor=col, edgecolor=col, lw=0.7, alpha=a, zorder=1.5))
            ax.add_patch(Rectangle((cell[0] * L + shrink, cell[1] * L + shrink), L - 2 * shrink, L - 2 * shrink,
                                   facecolor="none", edgecolor=col, lw=0.7, alpha=0.7, zorder=1.6))
        seen.setdefault(s.back, []).append(k)
    for cell, ks in seen.items():
        ax.text(cell[0] * L + 0.15, (cell[1] + 1) * L - 0.15, ",".join(map(str, ks)), fontsize=5.5,
                color=dark, ha="left", va="top", zorder=1.7)


def _step_index(tr: CarTrajectory, clock) -> list[int]:
    """Sample indices nearest to the ends of the grid steps (``clock``: Ts, or the step times)."""
    return [int(np.argmin(np.abs(tr.t - min(t, tr.end_time)))) for t in step_boundaries(clock, tr.end_time)]


def draw_path(ax, scenario: Scenario, tr: CarTrajectory, step_time, *, lw: float = 1.6,
              axles: bool = True) -> None:
    """Rear-axle path; at the end of every grid step (``step_time``: Ts, or the step times) the rear axle
    (with heading arrow) and the front axle."""
    color = car_color(scenario, tr.id)
    dark = car_color(scenario, tr.id, dark=True)
    ax.plot(tr.x, tr.y, color=dark, lw=lw, zorder=4, solid_capstyle="round")
    if not axles or not step_time:
        return
    wb = scenario.vehicle.wheelbase
    for k in _step_index(tr, step_time):
        x, y, psi = tr.x[k], tr.y[k], tr.psi[k]
        fx, fy = x + wb * math.cos(psi), y + wb * math.sin(psi)
        ax.plot([x, fx], [y, fy], color=dark, lw=0.6, alpha=0.6, zorder=4.1)
        ax.plot(fx, fy, "o", ms=3.2, mfc=color, mec=dark, mew=0.6, zorder=4.2)
        ax.add_patch(FancyArrow(x, y, 0.9 * math.cos(psi), 0.9 * math.sin(psi), width=0.08, head_width=0.45,
                                head_length=0.4, length_includes_head=True, color=dark, zorder=4.3, lw=0))
        ax.plot(x, y, "o", ms=3.2, color=dark, zorder=4.3)


def _pose_groups(tr: CarTrajectory, ks: list[int], tol: float = 0.6) -> list[tuple[int, int]]:
    """Runs of consecutive steps (j0, j1) at which the car stands (nearly) still, to label them once."""
    groups: list[tuple[int, int]] = []
    for j, k in enumerate(ks):
        if groups:
            k0 = ks[groups[-1][0]]
            if (math.hypot(tr.x[k] - tr.x[k0], tr.y[k] - tr.y[k0]) < tol
                    and abs(tr.psi[k] - tr.psi[k0]) < 0.05):
                groups[-1] = (groups[-1][0], j)
                continue
        groups.append((j, j))
    return groups


def _region(scenario: Scenario, trs: list[CarTrajectory], states: list[Pose2], pad: float = 3.0):
    """A view box around a car's squares and paths, at least the lot's aisle-wide extent."""
    L = scenario.cell_size
    xs, ys = [], []
    for tr in trs:
        xs += [float(np.min(tr.x)), float(np.max(tr.x))]
        ys += [float(np.min(tr.y)), float(np.max(tr.y))]
    for s in states:
        for c in (s.front, s.back):
            xs += [c[0] * L, (c[0] + 1) * L]
            ys += [c[1] * L, (c[1] + 1) * L]
    full = view_box(scenario)
    box = [min(xs) - pad, max(xs) + pad, min(ys) - pad, max(ys) + pad]
    box = [max(box[0], full[0]), min(box[1], full[1]), max(box[2], full[2]), min(box[3], full[3])]
    return tuple(box)


def _save(fig, path: str | Path, dpi: int = 150) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight", facecolor="white")
    plt.close(fig)
    return atomic_write(path, lambda f: f.write(buf.getvalue()))


# ------------------------------------------------------------------------------------------------------
# a scenario at a glance (cr-lots --png)
# ------------------------------------------------------------------------------------------------------
def plot_lot(scenario: Scenario, path: str | Path, *, title: str | None = None,
             notes: dict[int, str] | None = None, dpi: int = 90) -> Path:
    """The lot: walls, the derived obstacles, every car at its start (filled, numbered) and at its goal
    (dashed outline; an arrow out of the lot for a ``leave`` goal), with a legend of the goals."""
    L = scenario.cell_size
    W, H = scenario.width * L, scenario.height * L
    fig, ax = plt.subplots(figsize=(1.0 + 0.32 * scenario.width, 0.9 + 0.32 * scenario.height))
    draw_lot(ax, scenario)
    handles = []
    for v in scenario.vehicles:
        color, dark = car_color(scenario, v.id), car_color(scenario, v.id, dark=True)
        gx, gy, gpsi = scenario.nominal_pose(v.goal)
        draw_car(ax, scenario, v.id, gx, gy, gpsi, fill=False, lw=1.3, ls=(0, (3, 2)), zorder=2.5,
                 label=str(v.id), arrow=False)
        if not v.stays:
            fx, fy = front_axle(scenario.vehicle, gx, gy, gpsi)
            ax.annotate("", xy=(fx + 1.6 * math.cos(gpsi), fy + 1.6 * math.sin(gpsi)), xytext=(fx, fy),
                        arrowprops={"arrowstyle": "-|>", "color": dark, "lw": 1.4}, zorder=2.6,
                        annotation_clip=False)
        x, y, psi = scenario.nominal_pose(v.start)
        draw_car(ax, scenario, v.id, x, y, psi, alpha=0.9, zorder=3.5, label=str(v.id))
        what = (notes or {}).get(v.id, v.on_arrival)
        handles.append(Rectangle((0, 0), 1, 1, facecolor=color, edgecolor=dark,
                                 label=f"car {v.id}: {what}" + ("" if what == v.on_arrival else
                                                                f" ({v.on_arrival})")))
    ax.set_xlim(0, W)
    ax.set_ylim(0, H)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, frameon=False,
              title="filled: start, dashed: goal", title_fontsize=7)
    ax.set_title(title or scenario.name, fontsize=8)
    return _save(fig, path, dpi=dpi)


# ------------------------------------------------------------------------------------------------------
# Fig. 8: progressive steps for one car
# ------------------------------------------------------------------------------------------------------
def plot_progressive(data: PlotData, vid: int, path: str | Path) -> Path:
    sc = data.scenario
    states = data.states.get(vid, [])
    final = data.trajectories.get(vid)
    panels: list[tuple[str, CarTrajectory | None, Any]] = []
    for key, title in PROGRESSIVE_STAGES:
        bad = data.failed.get((key, vid))
        panels.append((title + (f"\n(not converged: {bad})" if bad else ""),
                       data.progressive.get(key, {}).get(vid), data.stage_clocks.get((key, vid), data.Ts_bar)))
    final_ts = data.clock or data.Ts_bar
    src = f" (stage {data.source_stage})" if data.source_stage not in (None, "joint") else ""
    panels.append(("Poses along the trajectory" + src, final, final_ts))
    trs = [p[1] for p in panels if p[1] is not None]
    box = _region(sc, trs, states) if trs else view_box(sc)
    w = box[1] - box[0]
    h = box[3] - box[2]
    fig, axes = plt.subplots(2, 2, figsize=(10, 10 * h / w * 0.98 + 0.9), constrained_layout=True)
    letters = "abcd"
    for n, (ax, (title, tr, step)) in enumerate(zip(axes.flat, panels, strict=True)):
        draw_lot(ax, sc)
        if states:
            draw_squares(ax, sc, vid, states, data.shrink)
        if tr is None:
            ax.text(0.5, 0.5, "stage not reached", transform=ax.transAxes, ha="center", va="center",
                    fontsize=10, color="#a00000", bbox=dict(facecolor="white", edgecolor="#a00000"))
        elif n < 3:
            draw_path(ax, sc, tr, step)
        else:
            ks = _step_index(tr, step) if step else [0, len(tr.t) - 1]
            extra = np.linspace(0, len(tr.t) - 1, 2 * max(1, len(ks) - 1) + 1).round().astype(int)
            for k in sorted(set(extra) - set(ks)):
                draw_car(ax, sc, vid, tr.x[k], tr.y[k], tr.psi[k], fill=False, alpha=0.35, lw=0.5, zorder=2.5,
                         arrow=False)
            for n_g, (j0, j1) in enumerate(_pose_groups(tr, ks)):
                k = ks[j1]
                first_last = j0 == 0 or j1 == len(ks) - 1
                draw_car(ax, sc, vid, tr.x[k], tr.y[k], tr.psi[k], alpha=0.2 + 0.65 * first_last, lw=0.8,
                         zorder=3 + 0.01 * n_g, label=str(j0) if j0 == j1 else f"{j0}-{j1}", arrow=False)
            draw_path(ax, sc, tr, None, lw=1.2)
        set_view(ax, box)
        ax.set_title(f"({letters[n]}) {title}", fontsize=10, color="#a00000" if "not converged" in title else "k")
        if n >= 2:
            ax.set_xlabel("x [m]", fontsize=8)
        if n % 2 == 0:
            ax.set_ylabel("y [m]", fontsize=8)
    fig.suptitle(f"{sc.name}: progressive steps for car {vid}   (squares shrunk by {data.shrink:g} m; "
                 f"rear axle = arrow, front axle = dot at the end of each grid step)", fontsize=10)
    return _save(fig, path)


# ------------------------------------------------------------------------------------------------------
# Fig. 9: snapshots of all cars
# ------------------------------------------------------------------------------------------------------
def present(data: PlotData, vid: int, t: float) -> bool:
    """Whether car ``vid`` is on the lot at time t (:meth:`Scenario.present`: a ``leave`` car is gone
    after its horizon, a ``stay`` car stays until the last one ends)."""
    ends = {i: tr.end_time for i, tr in data.trajectories.items()}
    return data.scenario.present(vid, t, ends)


def pose_at(tr: CarTrajectory, t: float) -> tuple[float, float, float]:
    tc = min(max(t, 0.0), tr.end_time)
    psi = np.unwrap(tr.psi)
    return (float(np.interp(tc, tr.t, tr.x)), float(np.interp(tc, tr.t, tr.y)), float(np.interp(tc, tr.t, psi)))


def snapshot_times(data: PlotData, n: int = 4) -> list[float]:
    """n times from start to end, on the ends of grid steps where possible."""
    T = data.end_time()
    if data.clock and T > 0:
        ends = step_boundaries(data.clock, T)
        K = len(ends) - 1
        if K >= n - 1:
            ks = sorted({int(round(j * K / (n - 1))) for j in range(n)})
            return [min(ends[k], T) for k in ks]
    return [T * j / (n - 1) for j in range(n)]


def draw_scene(ax, data: PlotData, t: float, *, trails: bool = True, ghosts: bool = True,
               goals: bool = True, lot: bool = True) -> list:
    """All cars at time t: bodies, past paths, faded bodies at earlier RL steps, goal cells.

    Returns the artists drawn for the cars (not the lot), so an animation can remove and redraw them."""
    sc = data.scenario
    L = sc.cell_size
    if lot:
        draw_lot(ax, sc)
    art: list = []
    for v in sc.vehicles:
        if v.id not in data.trajectories:
            continue
        tr = data.trajectories[v.id]
        dark = car_color(sc, v.id, dark=True)
        if goals:
            for cell in (v.goal.front, v.goal.back):
                art.append(ax.add_patch(Rectangle((cell[0] * L, cell[1] * L), L, L, fill=False, edgecolor=dark,
                                                  lw=0.9, ls=(0, (3, 2)), alpha=0.8, zorder=1.4)))
        m = tr.t <= t + 1e-9
        if trails and m.sum() > 1:
            art += ax.plot(tr.x[m], tr.y[m], color=dark, lw=1.1, alpha=0.9, zorder=2.8)
        if ghosts and data.clock:
            for k in _step_index(tr, data.clock):
                if tr.t[k] < t - 1e-6:
                    art += draw_car(ax, sc, v.id, tr.x[k], tr.y[k], tr.psi[k], alpha=0.12, lw=0.4, zorder=2.2,
                                    arrow=False)
        if present(data, v.id, t):
            x, y, psi = pose_at(tr, t)
            art += draw_car(ax, sc, v.id, x, y, psi, alpha=0.9, zorder=3.5, label=str(v.id))
        else:
            x, y, psi = pose_at(tr, tr.end_time)
            art += draw_car(ax, sc, v.id, x, y, psi, fill=False, alpha=0.6, lw=0.7, zorder=3, ls=(0, (2, 2)),
                            arrow=False)
            art.append(ax.text(x + 1.3 * math.cos(psi), y + 1.3 * math.sin(psi), "left", fontsize=6, color=dark,
                               ha="center", va="center", zorder=3.1))
    return art


def plot_snapshots(data: PlotData, path: str | Path, times: list[float] | None = None) -> Path:
    sc = data.scenario
    times = times or snapshot_times(data)
    box = view_box(sc)
    w, h = box[1] - box[0], box[3] - box[2]
    ncols = 2 if len(times) > 1 else 1
    nrows = math.ceil(len(times) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 5.2 * nrows * h / w + 0.8),
                             constrained_layout=True, squeeze=False)
    for ax, t in zip(axes.flat, times, strict=False):
        draw_scene(ax, data, t)
        set_view(ax, box)
        ends = step_boundaries(data.clock, data.end_time())
        on = [k for k, e in enumerate(ends) if abs(e - t) < 1e-6]
        k = f", k = {on[0]}" if data.clock and on else ""
        ax.set_title(f"t = {t:.2f} s{k}", fontsize=10)
    for ax in list(axes.flat)[len(times):]:
        ax.axis("off")
    handles = [Rectangle((0, 0), 1, 1, facecolor=car_color(sc, v.id), edgecolor=car_color(sc, v.id, True),
                         label=f"car {v.id} ({v.on_arrival})") for v in sc.vehicles if v.id in data.trajectories]
    handles.append(Rectangle((0, 0), 1, 1, facecolor=OBSTACLE_COLOR, label="obstacles"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, -0.04))
    fig.suptitle(f"{sc.name}: snapshots ({data.status}, {data.clock_label()}; dashed squares = goal cells)",
                 fontsize=11)
    return _save(fig, path)


# ------------------------------------------------------------------------------------------------------
# Fig. 10: profiles
# ------------------------------------------------------------------------------------------------------
PROFILE_ROWS = (("v", "speed v [m/s]"), ("delta", "steering δ [rad]"), ("a", "acceleration a [m/s²]"),
                ("omega", "steering rate ω [rad/s]"))


def plot_profiles(data: PlotData, path: str | Path) -> Path:
    sc = data.scenario
    p = sc.vehicle
    fig, axes = plt.subplots(4, 1, figsize=(8, 8.5), sharex=True, constrained_layout=True)
    T = data.end_time()
    for ax, (key, label) in zip(axes, PROFILE_ROWS, strict=True):
        lo, hi = getattr(p, key)
        ax.axhspan(hi, hi + 0.15 * (hi - lo), color="#f2d7d5", zorder=0)
        ax.axhspan(lo - 0.15 * (hi - lo), lo, color="#f2d7d5", zorder=0)
        for lim in (lo, hi):
            ax.axhline(lim, color="#c0392b", lw=0.9, ls="--", zorder=1)
        ax.axhline(0, color="#999999", lw=0.5, zorder=1)
        for tk in step_boundaries(data.clock, T)[1:]:
            ax.axvline(tk, color="#cccccc", lw=0.5, ls=":", zorder=0.5)
        for v in sc.vehicles:
            tr = data.trajectories.get(v.id)
            if tr is None:
                continue
            ax.plot(tr.t, getattr(tr, key), color=car_color(sc, v.id), lw=1.6, label=f"car {v.id}", zorder=2,
                    drawstyle="steps-post" if key in ("a", "omega") else "default")
        ax.set_ylim(lo - 0.15 * (hi - lo), hi + 0.15 * (hi - lo))
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.25, lw=0.5)
        ax.tick_params(labelsize=8)
    axes[0].legend(loc="upper right", ncol=len(sc.vehicles), fontsize=8, framealpha=0.9)
    axes[-1].set_xlabel("t [s]" + ("   (dotted: ends of the grid steps)" if data.clock else ""), fontsize=9)
    axes[-1].set_xlim(0, max(T, 1e-6))
    fig.suptitle(f"{sc.name}: states and inputs (dashed: limits)", fontsize=11)
    return _save(fig, path)


# ------------------------------------------------------------------------------------------------------
# verification: clearance over time
# ------------------------------------------------------------------------------------------------------
PAIR_STYLES = ("-", "--", "-.", ":")


def plot_clearance(data: PlotData, path: str | Path, d_min: float = 0.05, ymax: float = 1.5) -> Path:
    """Exact clearances over time: each car to the nearest obstacle, and each pair of cars (while both are on
    the lot, under the stay/leave rules), with d_min; values below d_min - 1e-3 are marked red."""
    from cr_opt.verify import clearance_series

    sc = data.scenario
    static, pairs = clearance_series(sc, data.trajectories)
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True, constrained_layout=True)
    panels = ((axes[0], "car to obstacles [m]", [(f"car {i}", car_color(sc, i), "-", *static[i])
                                                 for i in sorted(static)]),
              (axes[1], "car to car [m]", [(f"cars {i}-{j}", car_color(sc, i), PAIR_STYLES[n % 4], *pairs[(i, j)])
                                           for n, (i, j) in enumerate(sorted(pairs))]))
    for ax, label, rows in panels:
        ax.axhspan(-1.0, d_min, color="#f2d7d5", zorder=0)
        ax.axhline(d_min, color="#c0392b", lw=0.9, ls="--", zorder=1, label=f"d_min = {d_min:g} m")
        lo = 0.0
        for name, color, ls, t, d in rows:
            ax.plot(t, d, color=color, ls=ls, lw=1.4, label=f"{name} (min {np.min(d):.3f})", zorder=2)
            bad = d < d_min - 1e-3
            if bad.any():
                ax.plot(t[bad], d[bad], "o", ms=3, color="#c0392b", zorder=3)
            lo = min(lo, float(np.min(d)))
        ax.set_ylim(min(-0.05, lo - 0.05), ymax)
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.25, lw=0.5)
        ax.tick_params(labelsize=8)
        if rows:
            ax.legend(fontsize=7, loc="upper right", ncol=2, framealpha=0.9)
        else:
            ax.text(0.5, 0.5, "no pairs of cars", transform=ax.transAxes, ha="center", va="center")
    axes[-1].set_xlabel("t [s]", fontsize=9)
    axes[-1].set_xlim(0, max(data.end_time(), 1e-6))
    fig.suptitle(f"{sc.name}: exact clearances (clipped at {ymax:g} m; red dots: below d_min - 1e-3)", fontsize=10)
    return _save(fig, path)
