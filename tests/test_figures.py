"""The paper-figure commands produce real images from the project's data."""

import numpy as np
import pytest
from PIL import Image

from cr_torchrl.figures import ewm, main, read_scalars


@pytest.mark.parametrize("fig,name", [("scenario", "fig1_scenario.png"), ("grid", "fig2_grid.png"),
                                      ("observations", "fig3_observations.png")])
def test_static_figures(fig, name, tmp_path):
    assert main([fig, "--scenario", "parking_4v", "-o", str(tmp_path)]) == 0
    img = Image.open(tmp_path / name)
    assert img.size[0] > 400 and img.size[1] > 300
    px = np.asarray(img.convert("RGB"))
    assert px.std() > 20  # not blank


def test_ewm_matches_tensorboard_smoothing():
    v = np.array([1.0, 0.0, 0.0, 4.0])
    s = ewm(v, 0.5)
    assert s[0] == pytest.approx(1.0)  # debiased: the first value is kept
    assert s[1] == pytest.approx((0.5 * 0.5 * 1.0) / (1 - 0.25))
    assert s[-1] > s[-2]


def test_reward_figure_reads_tensorboard_events(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    w = SummaryWriter(str(tmp_path / "run" / "tb"))
    for k in range(30):
        w.add_scalar("train/episode_reward_mean", float(k), k * 100)
    w.close()
    steps, vals = read_scalars(tmp_path / "run", "train/episode_reward_mean")
    assert steps.tolist() == [k * 100 for k in range(30)] and vals[-1] == 29.0
    assert main(["reward", str(tmp_path / "run"), "-o", str(tmp_path / "figs")]) == 0
    assert (tmp_path / "figs" / "fig6_reward.png").stat().st_size > 5000
    assert main(["reward", str(tmp_path / "nothing"), "-o", str(tmp_path / "figs")]) == 2
