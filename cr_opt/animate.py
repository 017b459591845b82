"""An animated GIF of all cars (matplotlib Agg frames, written with Pillow; atomically, and kept small)."""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from cr_opt.atomic import atomic_write  # noqa: E402
from cr_opt.plots import PlotData, draw_lot, draw_scene, set_view, view_box  # noqa: E402


def frame_times(data: PlotData, fps: int = 10, speed: float = 2.0, max_frames: int = 90) -> np.ndarray:
    """Frame times: ``speed`` x real time at ``fps``, thinned to at most ``max_frames``; the end included."""
    T = data.end_time()
    n = int(np.ceil(T * fps / speed)) + 1
    n = max(2, min(n, max_frames))
    return np.linspace(0.0, T, n)


def write_gif(data: PlotData, path: str | Path, *, fps: int = 10, speed: float = 2.0, max_frames: int = 90,
              width_px: int = 560, colors: int = 64, hold_end_s: float = 1.5) -> Path:
    """Render the scene at :func:`frame_times` and write an optimised, palette GIF; returns the path."""
    sc = data.scenario
    box = view_box(sc)
    w, h = box[1] - box[0], box[3] - box[2]
    dpi = 80
    fig_w = width_px / dpi
    fig, ax = plt.subplots(figsize=(fig_w, fig_w * h / w + 0.35), dpi=dpi)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.01, top=0.93)
    frames: list[Image.Image] = []
    times = frame_times(data, fps, speed, max_frames)
    draw_lot(ax, sc)  # the static background once; only the cars are redrawn per frame
    set_view(ax, box)
    ax.set_xticks([])
    ax.set_yticks([])
    artists: list = []
    for t in times:
        for a in artists:
            a.remove()
        artists = draw_scene(ax, data, float(t), ghosts=False, lot=False)
        ax.set_title(f"{sc.name}   t = {t:5.2f} s", fontsize=9, family="monospace")
        fig.canvas.draw()
        rgba = np.asarray(fig.canvas.buffer_rgba())
        frames.append(Image.fromarray(rgba[..., :3].copy()))
    plt.close(fig)
    picks = sorted({0, len(frames) // 3, 2 * len(frames) // 3, len(frames) - 1})
    sheet = Image.new("RGB", (frames[0].width, frames[0].height * len(picks)))
    for j, k in enumerate(picks):  # one palette for all frames, from a few spread over the animation
        sheet.paste(frames[k], (0, j * frames[0].height))
    palette = sheet.quantize(colors=colors, method=Image.Quantize.MEDIANCUT)
    pal_frames = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    durations = [int(1000 / fps)] * len(pal_frames)
    durations[-1] = int(hold_end_s * 1000)
    buf = io.BytesIO()
    pal_frames[0].save(buf, format="GIF", save_all=True, append_images=pal_frames[1:], duration=durations,
                       loop=0, optimize=True, disposal=1)
    return atomic_write(path, lambda f: f.write(buf.getvalue()))
