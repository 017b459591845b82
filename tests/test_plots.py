"""Figures and GIF on analytic trajectories: files are valid images, stay/leave presence, times chosen."""

import math

import pytest
from PIL import Image

from cr_opt.animate import frame_times, write_gif
from cr_opt.plots import (
    CAR_COLORS,
    car_color,
    plot_clearance,
    plot_data,
    plot_profiles,
    plot_progressive,
    plot_snapshots,
    present,
    snapshot_times,
)
from cr_opt.result import StageRecord
from cr_opt.synthetic import car, lane_scenario, make_result, parked, straight_drive
from cr_opt.trajectories import load_trajectories, write_trajectories

EAST = car(0, ((2, 1), (1, 1)), ((9, 1), (8, 1)), on_arrival="leave")
PARK = car(1, ((12, 2), (11, 2)), ((12, 2), (11, 2)), on_arrival="stay")


@pytest.fixture
def data():
    sc = lane_scenario([EAST, PARK])
    trajs = {0: straight_drive(0, (3.75, 3.75, 0.0), 17.5), 1: parked(1, (28.75, 6.25, 0.0), T=3.0)}
    res = make_result(sc, trajs, Ts=1.25, progressive={"bezier": trajs, "guided": trajs},
                      stages=[StageRecord("bezier", "ok"), StageRecord("obca", "Infeasible_Problem_Detected",
                                                                      vehicle=0, success=False)])
    return plot_data(res, {"Ts_bar": 1.25, "shrink": 0.5})


def test_colors_follow_the_paper():
    sc = lane_scenario([EAST, PARK])
    assert car_color(sc, 0) == CAR_COLORS[0] == "#ff7700"  # orange
    assert car_color(sc, 1) == CAR_COLORS[1]  # cyan


def test_presence_and_times(data):
    assert present(data, 0, 5.0) and not present(data, 0, 11.0)  # leave: gone after 10.75 s
    assert present(data, 1, 2.0) and present(data, 1, 10.0)  # stay: remains after its 3 s
    ts = snapshot_times(data, 4)
    assert ts[0] == 0.0 and ts[-1] == pytest.approx(10.75) and len(ts) == 4
    assert all(abs(t / 1.25 - round(t / 1.25)) < 1e-9 for t in ts[:-1])  # on RL steps
    ft = frame_times(data, fps=10, speed=2.0, max_frames=30)
    assert len(ft) == 30 and ft[-1] == pytest.approx(10.75)
    assert data.failed == {("obca", 0): "Infeasible_Problem_Detected"} and data.source_stage == "bezier"


def test_every_figure_is_a_png(data, tmp_path):
    for fn, name in ((lambda p: plot_progressive(data, 0, p), "prog.png"), (lambda p: plot_snapshots(data, p),
                     "snap.png"), (lambda p: plot_profiles(data, p), "prof.png"),
                     (lambda p: plot_clearance(data, p, 0.05), "clear.png")):
        path = fn(tmp_path / name)
        with Image.open(path) as im:
            assert im.format == "PNG" and im.width > 800 and im.height > 400
            # not blank: many colours
            assert len(im.convert("RGB").getcolors(maxcolors=1 << 20)) > 50
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clear.png", "prof.png", "prog.png", "snap.png"]


def test_gif_is_small_and_animated(data, tmp_path):
    path = write_gif(data, tmp_path / "a.gif", max_frames=20)
    with Image.open(path) as im:
        assert im.format == "GIF" and im.n_frames == 20 and im.width <= 600
    assert path.stat().st_size < 500_000


def test_figures_from_a_loaded_file(data, tmp_path):
    sc = lane_scenario([EAST, PARK])
    trajs = {0: straight_drive(0, (3.75, 3.75, 0.0), 17.5), 1: parked(1, (28.75, 6.25, math.pi * 0), T=3.0)}
    res = make_result(sc, trajs, Ts=1.25, progressive={"guided": trajs})
    f = write_trajectories(tmp_path / "t.json", res, config={"Ts_bar": 1.25, "shrink": 0.3})
    d = plot_data(load_trajectories(f))
    assert d.shrink == 0.3 and set(d.states) == {0, 1} and set(d.progressive) == {"guided"}
    with Image.open(plot_progressive(d, 1, tmp_path / "p.png")) as im:
        assert im.format == "PNG"


def test_figures_with_one_step_time_per_grid_step(tmp_path):
    sc = lane_scenario([EAST, PARK])
    trajs = {0: straight_drive(0, (3.75, 3.75, 0.0), 17.5), 1: parked(1, (28.75, 6.25, 0.0), T=3.0)}
    res = make_result(sc, trajs, Ts=4.0, progressive={"guided": trajs})
    res.step_times = [4.0, 1.0, 1.0, 2.0, 1.0, 1.75]  # 10.75 s, car 0's horizon
    f = write_trajectories(tmp_path / "t.json", res, config={"Ts_bar": 1.25})
    d = plot_data(load_trajectories(f))
    assert d.step_times == res.step_times and d.clock == res.step_times
    ts = snapshot_times(d, 4)  # on the ends of the (unequal) grid steps
    ends = [0.0, 4.0, 5.0, 6.0, 8.0, 9.0, 10.75]
    assert all(any(abs(t - e) < 1e-9 for e in ends) for t in ts) and ts[-1] == pytest.approx(10.75)
    for fn, name in ((lambda p: plot_progressive(d, 0, p), "prog.png"), (lambda p: plot_snapshots(d, p), "snap.png"),
                     (lambda p: plot_profiles(d, p), "prof.png")):
        with Image.open(fn(tmp_path / name)) as im:
            assert im.format == "PNG" and len(im.convert("RGB").getcolors(maxcolors=1 << 20)) > 50


def test_single_car_panels_mark_the_steps_of_that_cars_own_solve(tmp_path):
    # per-step OBCA frees each car's step times: its panel marks the ends of those steps, not k Ts_bar; the
    # last record of a (stage, car) is the solve whose trajectory the panel shows
    sc = lane_scenario([EAST, PARK])
    trajs = {0: straight_drive(0, (3.75, 3.75, 0.0), 17.5), 1: parked(1, (28.75, 6.25, 0.0), T=3.0)}
    own = [4.0, 1.0, 1.0, 2.0, 1.0, 1.75]
    res = make_result(sc, trajs, Ts=4.0, progressive={"guided": trajs, "obca": trajs},
                      stages=[StageRecord("guided", "Solve_Succeeded", vehicle=0, extra={"Ts": 1.25}),
                              StageRecord("obca", "Infeasible_Problem_Detected", vehicle=0, success=False,
                                          extra={"Ts": 1.25, "step_times": [3.0] * 6}),
                              StageRecord("obca", "Solve_Succeeded", vehicle=0, extra={"Ts": 1.25, "step_times": own})])
    d = plot_data(load_trajectories(write_trajectories(tmp_path / "t.json", res, config={"Ts_bar": 1.25})))
    assert d.stage_clocks[("guided", 0)] == 1.25 and d.stage_clocks[("obca", 0)] == own
    assert ("obca", 1) not in d.stage_clocks
    with Image.open(plot_progressive(d, 0, tmp_path / "prog.png")) as im:
        assert im.format == "PNG"
