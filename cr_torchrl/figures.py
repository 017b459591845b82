"""The paper's figures, from this project's own outputs. One command each:

    cr-figures scenario      [--scenario parking_4v] -o figs/    # Fig. 1, the scenario
    cr-figures grid          [--scenario parking_4v] -o figs/    # Fig. 2, grid map and grid dynamics
    cr-figures observations  [--scenario parking_4v] -o figs/    # Fig. 3, observations of cars 0 and 1
    cr-figures reward RUN_DIR                        -o figs/    # Fig. 6, training reward (EWM 0.92)
    cr-figures steps strategies.json                 -o figs/    # Fig. 7, the RL steps
    cr-figures opt trajectories.json                 -o figs/    # Figs. 8-10 (same as cr-opt plot)
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import FancyArrowPatch, Polygon, Rectangle  # noqa: E402

from cr_opt.atomic import atomic_write  # noqa: E402
from cr_opt.scenario import Pose2, Scenario, load_scenario  # noqa: E402
from cr_torchrl.grid.render import SLOT_RGB  # noqa: E402
from cr_torchrl.grid.rules import ACTION_NAMES, apply_action  # noqa: E402

# the paper's colours for cars 0-3 (orange, cyan, grey, magenta), then lime
CAR_COLORS = ["#ff7700", "#00c8a8", "#8c8c8c", "#e0007f", "#9acd00"]
WALL_COLOR = "#3b5bdb"


def _save(fig, path: Path, dpi: int = 160) -> Path:
    path = Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    atomic_write(path, lambda f: fig.savefig(f, format=fmt, dpi=dpi, bbox_inches="tight"))
    plt.close(fig)
    return path


def _rgb(c: tuple[int, int, int]) -> tuple[float, float, float]:
    return tuple(v / 255 for v in c)


# ---------------------------------------------------------------------------------------------------------
# Fig. 1: the scenario
# ---------------------------------------------------------------------------------------------------------
def _bezier(p0, psi0, p1, psi1, reverse=False, n=60):
    d = math.dist(p0, p1) / 2.5
    s = -1 if reverse else 1
    c0 = np.array(p0) + s * d * np.array([math.cos(psi0), math.sin(psi0)])
    c1 = np.array(p1) - s * d * np.array([math.cos(psi1), math.sin(psi1)])
    t = np.linspace(0, 1, n)[:, None]
    return ((1 - t) ** 3 * np.array(p0) + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t ** 2 * c1
            + t ** 3 * np.array(p1))


def fig_scenario(scenario: Scenario, path: Path) -> Path:
    """Obstacles, the cars at their start poses (rear axle -> front axle arrows) and their intentions."""
    from cr_opt.geometry import body_polygon

    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    L = scenario.cell_size
    bx, by = scenario.bounds["x"], scenario.bounds["y"]
    ax.add_patch(Rectangle((bx[0], by[0]), bx[1] - bx[0], by[1] - by[0], fill=False, ec="0.3", lw=1.2))
    for poly in scenario.obstacles:
        ax.add_patch(Polygon(poly, closed=True, fc="#9db4ff", ec=WALL_COLOR, lw=0.8, hatch="///", alpha=0.9))
    wb = scenario.vehicle.wheelbase
    for k, v in enumerate(scenario.vehicles):
        col = CAR_COLORS[k % len(CAR_COLORS)]
        x, y, psi = scenario.nominal_pose(v.start)
        gx, gy, gpsi = scenario.nominal_pose(v.goal)
        ax.add_patch(Polygon(body_polygon(scenario.vehicle, x, y, psi), closed=True, fc="white", ec="black", lw=1.5))
        ax.add_patch(FancyArrowPatch((x, y), (x + wb * math.cos(psi), y + wb * math.sin(psi)),
                                     arrowstyle="-|>", mutation_scale=10, color="black", lw=1.2))
        ax.text(x - 0.9 * math.cos(psi), y - 0.9 * math.sin(psi), str(v.id), ha="center", va="center",
                fontsize=10, weight="bold", color=col)
        # intention: rear axle from start to goal, reversing when the goal lies behind the car
        behind = (gx - x) * math.cos(psi) + (gy - y) * math.sin(psi) < 0
        curve = _bezier((x, y), psi, (gx, gy), gpsi, reverse=behind)
        ax.plot(curve[:, 0], curve[:, 1], ls="--", color=col, lw=2)
        ax.add_patch(Polygon(body_polygon(scenario.vehicle, gx, gy, gpsi), closed=True, fill=False, ec=col,
                             lw=1.2, ls=":"))
    ax.set_xlim(bx[0] - L / 2, bx[1] + L / 2)
    ax.set_ylim(by[0] - L / 2, by[1] + L / 2)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{scenario.name}: obstacles (hatched), cars at start, intentions (dashed), goals (dotted)",
                 fontsize=9)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------------------
# Fig. 2: grid map and grid dynamics
# ---------------------------------------------------------------------------------------------------------
def _draw_grid(ax, scenario: Scenario, crop: tuple[int, int, int, int] | None = None) -> None:
    W, H = scenario.width, scenario.height
    for x in range(W):
        for y in range(H):
            if scenario.is_wall((x, y)):
                ax.add_patch(Rectangle((x, y), 1, 1, fc=WALL_COLOR, ec="white", lw=0.4))
            else:
                ax.add_patch(Rectangle((x, y), 1, 1, fc="white", ec="0.75", lw=0.5))
    x0, x1, y0, y1 = crop or (0, W, 0, H)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xticks(np.arange(x0, x1) + 0.5, [str(i) for i in range(x0, x1)], fontsize=6)
    ax.set_yticks(np.arange(y0, y1) + 0.5, [str(i) for i in range(y0, y1)], fontsize=6)
    ax.tick_params(length=0)


def _draw_cells(ax, state: Pose2, k: int, label: str | None = None, alpha: float = 1.0, outline=False) -> None:
    front, back = SLOT_RGB[k % len(SLOT_RGB)]
    if k == 2:  # white would vanish on white: the paper draws car 2 in grey
        front, back = (190, 190, 190), (110, 110, 110)
    for cell, rgb, tag in ((state.front, front, "F"), (state.back, back, "B")):
        ax.add_patch(Rectangle(cell, 1, 1, fc="none" if outline else _rgb(rgb), ec=_rgb(rgb) if outline else "k",
                               lw=1.5 if outline else 0.6, alpha=alpha))
        if label is not None:
            ax.text(cell[0] + 0.5, cell[1] + 0.5, f"{label}{tag}", ha="center", va="center", fontsize=6,
                    color="white" if tag == "B" else "black")


def fig_grid(scenario: Scenario, path: Path) -> Path:
    """(a) the grid map with every car's front/back cells; (b) one car's six moves in a free grid."""
    fig = plt.figure(figsize=(10, 4.6))
    gs = fig.add_gridspec(2, 5, width_ratios=[3.2, 0.15, 1, 1, 1], wspace=0.08, hspace=0.25)
    a = fig.add_subplot(gs[:, 0])
    _draw_grid(a, scenario)
    for k, v in enumerate(scenario.vehicles):
        _draw_cells(a, v.start, k, label=str(v.id))
        gf, gb = SLOT_RGB[k % len(SLOT_RGB)]
        for cell, rgb in ((v.goal.front, gf), (v.goal.back, gb)):
            a.add_patch(plt.Circle((cell[0] + 0.5, cell[1] + 0.5), 0.3, fc="none", ec=_rgb(rgb), lw=1.5))
    a.set_title("(a) grid map: start cells (F/B), goals (circles)", fontsize=9)
    free = Scenario(name="free", cell_size=1.0, map=tuple(["...."] * 4), vehicles=(), obstacles=(),
                    bounds={"x": (0, 4), "y": (0, 4)})
    start = Pose2(front=(1, 2), back=(1, 1))  # the reference's worked example
    f0, b0 = np.array([[list(start.front)]]), np.array([[list(start.back)]])
    for n, a_idx in enumerate([3, 2, 1, 4, 5, 6]):  # FL F FR / BL B BR
        ax = fig.add_subplot(gs[n // 3, 2 + n % 3])
        _draw_grid(ax, free)
        ax.set_xticks([])
        ax.set_yticks([])
        nf, nb = apply_action(f0, b0, a_idx)
        _draw_cells(ax, Pose2(front=tuple(nf[0, 0]), back=tuple(nb[0, 0])), 0, label="")
        _draw_cells(ax, start, 0, outline=True)
        ax.set_title(ACTION_NAMES[a_idx], fontsize=9)
    fig.text(0.73, 0.96, "(b) one step from front (1,2), back (1,1) (outlined)", ha="center", fontsize=9)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------------------
# Fig. 3: observations
# ---------------------------------------------------------------------------------------------------------
def fig_observations(scenario: Scenario, path: Path, cars: tuple[int, ...] = (0, 1), ppc: int = 10) -> Path:
    from cr_torchrl.envs.pettingzoo_env import parallel_env

    env = parallel_env(scenario, pixels_per_cell=ppc, channels_first=False)
    obs, _ = env.reset()
    fig, axes = plt.subplots(1, len(cars), figsize=(3.4 * len(cars), 3.6))
    for ax, k in zip(np.atleast_1d(axes), cars):
        agent = env.possible_agents[k]
        ax.imshow(obs[agent], interpolation="nearest")
        ax.set_title(f"observation of vehicle {scenario.vehicles[k].id} ({obs[agent].shape[1]} x "
                     f"{obs[agent].shape[0]})", fontsize=9)
        ax.set_axis_off()
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------------------
# Fig. 6: training reward
# ---------------------------------------------------------------------------------------------------------
def read_scalars(run_dir: Path, tag: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of a scalar tag from every TensorBoard event file under ``run_dir``."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = sorted(Path(run_dir).rglob("events.out.tfevents.*"))
    if not files:
        raise FileNotFoundError(f"no TensorBoard event files under {run_dir}")
    steps, values = [], []
    for f in files:
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        if tag in acc.Tags().get("scalars", []):
            for e in acc.Scalars(tag):
                steps.append(e.step)
                values.append(e.value)
    if not steps:
        raise KeyError(f"tag {tag!r} not found in the event files under {run_dir}")
    order = np.argsort(steps, kind="stable")
    return np.asarray(steps)[order], np.asarray(values)[order]


def ewm(values: np.ndarray, weight: float = 0.92) -> np.ndarray:
    """TensorBoard-style debiased exponential moving average."""
    out, last, norm = np.empty(len(values)), 0.0, 0.0
    for i, v in enumerate(values):
        last = weight * last + (1 - weight) * v
        norm = weight * norm + (1 - weight)
        out[i] = last / norm
    return out


def fig_reward(run_dir: Path, path: Path, tag: str = "train/episode_reward_mean", weight: float = 0.92) -> Path:
    steps, values = read_scalars(run_dir, tag)
    fig, ax = plt.subplots(figsize=(6, 3.4))
    ax.plot(steps, values, color="#ff7700", alpha=0.25, lw=1, label="raw")
    ax.plot(steps, ewm(values, weight), color="#ff7700", lw=2, label=f"EWM {weight}")
    ax.set_xlabel("env frames")
    ax.set_ylabel("episode reward (mean over cars)")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title(f"training reward, {Path(run_dir).name}", fontsize=9)
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cr-figures", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="fig", required=True)
    for name in ("scenario", "grid", "observations"):
        s = sub.add_parser(name)
        s.add_argument("--scenario", default="parking_4v")
        s.add_argument("-o", "--out", default="figures")
    s = sub.add_parser("reward")
    s.add_argument("run_dir")
    s.add_argument("--tag", default="train/episode_reward_mean")
    s.add_argument("-o", "--out", default="figures")
    s = sub.add_parser("steps")
    s.add_argument("strategies")
    s.add_argument("-o", "--out", default="figures")
    s = sub.add_parser("opt")
    s.add_argument("trajectories")
    s.add_argument("-o", "--out", default="figures")
    args = p.parse_args(argv)
    out = Path(args.out)
    try:
        if args.fig in ("scenario", "grid", "observations"):
            sc = load_scenario(args.scenario)
            fn = {"scenario": (fig_scenario, "fig1_scenario.png"), "grid": (fig_grid, "fig2_grid.png"),
                  "observations": (fig_observations, "fig3_observations.png")}[args.fig]
            written = [fn[0](sc, out / fn[1])]
        elif args.fig == "reward":
            written = [fig_reward(Path(args.run_dir), out / "fig6_reward.png", tag=args.tag)]
        elif args.fig == "steps":
            from cr_opt.strategies import load_strategies
            from cr_torchrl.viz import save_strip

            written = [save_strip(load_strategies(args.strategies), out / "fig7_steps.png")]
        else:
            from cr_opt.cli import main as opt_main

            return opt_main(["plot", args.trajectories, "-o", str(out)])
    except (FileNotFoundError, KeyError, ValueError) as e:
        print(f"cr-figures: error: {e}", file=sys.stderr)
        return 2
    for w in written:
        print(f"wrote {w}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
