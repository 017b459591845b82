"""Ego-coloured RGB observations, written once as a batched numpy renderer.

Each car sees the whole lot (shared/reference/parking_4v.md, section 4): walls blue, free space black,
itself orange, the other cars on the map in cyan, white, pink (the paper's), then lime, sky blue, violet
and green, by their order among the cars on the map: colours for 8 cars. Every palette colour (free,
wall, each slot's front and back) is at least 66 apart from every other in RGB, and each cell is drawn in
one flat colour, so the colours stay apart at the training resolution (2 px per cell). Goals of cars still
driving are discs of half a cell in the owner's colours, drawn only on cells free of cars. At 4 pixels per
cell and more the disc leaves the cell corners black; below that a disc would fill the whole cell, so the
goal is drawn as a checkerboard instead, which still tells a car (a filled cell) from a goal.
"""

from __future__ import annotations

import numpy as np

from cr_torchrl.grid.rules import GridCore, GridState

FREE_RGB = (0, 0, 0)
WALL_RGB = (0, 0, 255)
# (front, back) per colour slot; slot 0 is always the ego car; the first four are the paper's
SLOT_RGB = (
    ((255, 119, 0), (128, 60, 0)),  # orange
    ((0, 255, 212), (0, 140, 117)),  # cyan
    ((255, 255, 255), (128, 128, 128)),  # white
    ((255, 0, 149), (128, 0, 74)),  # pink
    ((200, 255, 0), (100, 128, 0)),  # lime
    ((0, 150, 255), (0, 75, 128)),  # sky blue
    ((170, 80, 255), (85, 40, 128)),  # violet
    ((0, 190, 60), (0, 95, 30)),  # green
)
MAX_CARS = len(SLOT_RGB)

# palette: 0 free, 1 wall, then per slot s: 2+4s car front, 3+4s car back, 4+4s goal front, 5+4s goal back
_pal = [FREE_RGB, WALL_RGB]
for _f, _b in SLOT_RGB:
    _pal += [_f, _b, _f, _b]
PALETTE = np.array(_pal, dtype=np.uint8)  # [P, 3]
IS_GOAL = np.zeros(len(PALETTE), dtype=bool)
IS_GOAL[[4 + 4 * s for s in range(MAX_CARS)] + [5 + 4 * s for s in range(MAX_CARS)]] = True


def goal_stencil(ppc: int) -> np.ndarray:
    """[ppc, ppc] pixels of a cell that a goal marker covers."""
    c = (np.arange(ppc) + 0.5) - ppc / 2
    disc = (c[:, None] ** 2 + c[None, :] ** 2) <= (ppc / 2) ** 2
    if disc.all():
        disc = (np.add.outer(np.arange(ppc), np.arange(ppc)) % 2) == 0
    return disc


class Renderer:
    """Renders [B, n, 3, H*ppc, W*ppc] (or channels-last) uint8 observations for a GridCore."""

    def __init__(self, core: GridCore, pixels_per_cell: int = 10, channels_first: bool = True):
        if not isinstance(pixels_per_cell, int) or pixels_per_cell < 2:
            raise ValueError(f"pixels_per_cell must be an integer >= 2 (1 px per cell cannot tell a car "
                             f"from a goal), got {pixels_per_cell!r}")
        if core.n > MAX_CARS:
            raise ValueError(f"observations have colours for at most {MAX_CARS} cars; scenario "
                             f"{core.scenario.name} has {core.n}")
        self.core, self.ppc, self.channels_first = core, pixels_per_cell, channels_first
        W, H, p = core.W, core.H, pixels_per_cell
        self.shape = (3, H * p, W * p) if channels_first else (H * p, W * p, 3)
        walls = np.array(core.scenario.wall_grid(), dtype=np.uint8)  # [W, H]
        self._base = walls.reshape(-1)  # palette index per cell id x * H + y
        # cell ids in image order (row 0 = top = highest y), and one pixel tile per palette entry
        ys, xs = np.meshgrid(np.arange(H - 1, -1, -1), np.arange(W), indexing="ij")
        self._img_cells = (xs * H + ys).reshape(-1)  # [H*W]
        sten = goal_stencil(p)
        tiles = np.broadcast_to(PALETTE[:, :, None, None], (len(PALETTE), 3, p, p)).copy()
        tiles[IS_GOAL] *= sten[None, None].astype(np.uint8)
        self._tiles_chw = tiles  # [P, 3, p, p]
        self._tiles_hwc = np.ascontiguousarray(tiles.transpose(0, 2, 3, 1))  # [P, p, p, 3]
        self._sten = sten.astype(np.uint8)
        goal_cells = sorted({(int(x), int(y)) for x, y in np.concatenate([core.goal_front, core.goal_back])})
        self._goal_pix = [((H - 1 - y) * W + x, ((H - 1 - y) * p, x * p)) for x, y in goal_cells]
        self._gf = core.goal_front[:, 0] * H + core.goal_front[:, 1]
        self._gb = core.goal_back[:, 0] * H + core.goal_back[:, 1]
        self._eye = np.eye(core.n, dtype=bool)

    def slots(self, present: np.ndarray) -> np.ndarray:
        """[B, ego, car] colour slot: 0 for the ego, else 1 + rank among the other cars on the map."""
        before = np.cumsum(present, axis=1) - present  # present cars with a lower index
        n = self.core.n
        i = np.arange(n)
        ego_before = present[:, :, None] & (i[:, None] < i[None, :])[None]  # the ego itself counted
        return np.where(self._eye[None], 0, 1 + before[:, None, :] - ego_before)

    def cells(self, state: GridState) -> np.ndarray:
        """[B, ego, W*H] palette index of every cell as each car sees it."""
        H, n = self.core.H, self.core.n
        Bn = state.batch
        slot = self.slots(state.present)  # [B, ego, car]
        ego = self._eye[None]  # [1, ego, car]
        cf = state.front[..., 0] * H + state.front[..., 1]  # [B, car]
        cb = state.back[..., 0] * H + state.back[..., 1]
        shape = (Bn, n, n)
        # paint operations, each (cell, palette value, priority); the highest priority wins a cell:
        # other goals < own goal < other cars < own car. Goals only of cars still driving.
        drive = np.broadcast_to(~state.done[:, None, :], shape)
        here = np.broadcast_to(state.present[:, None, :], shape)
        cell = np.stack([np.broadcast_to(self._gf, shape), np.broadcast_to(self._gb, shape),
                         np.broadcast_to(cf[:, None, :], shape), np.broadcast_to(cb[:, None, :], shape)], -1)
        value = 4 * slot[..., None] + np.array([4, 5, 2, 3])
        prio = np.where(ego, 1, 0)[..., None] + np.array([1, 1, 3, 3])
        valid = np.stack([drive, drive, here, here], -1)
        code = np.where(valid, prio * 64 + value, 0)
        painted = np.zeros((Bn, n, self._base.size), dtype=np.int64)
        rows = (np.arange(Bn)[:, None] * n + np.arange(n)[None, :])[..., None, None] * self._base.size
        np.maximum.at(painted.reshape(-1), (rows + cell).reshape(-1), code.reshape(-1))
        return np.where(painted > 0, painted % 64, self._base)

    def render(self, state: GridState) -> np.ndarray:
        """Observations of every car of every copy (cars that are done too: the env decides)."""
        Bn, n = state.batch, self.core.n
        W, H, p = self.core.W, self.core.H, self.ppc
        pal = self.cells(state)[:, :, self._img_cells]  # [B, n, H*W] in image order
        rgb = PALETTE[pal].reshape(Bn, n, H, W, 3)
        # upsample by a broadcast write into the final layout (3x faster than gathering pixel tiles)
        if self.channels_first:
            out = np.empty((Bn, n, 3, H * p, W * p), dtype=np.uint8)
            out.reshape(Bn, n, 3, H, p, W, p)[:] = rgb.transpose(0, 1, 4, 2, 3)[:, :, :, :, None, :, None]
        else:
            out = np.empty((Bn, n, H * p, W * p, 3), dtype=np.uint8)
            out.reshape(Bn, n, H, p, W, p, 3)[:] = rgb[:, :, :, None, :, None, :]
        # goal markers can only stand on the goal cells: carve their stencil there
        for pos, (r, c) in self._goal_pix:
            sel = IS_GOAL[pal[:, :, pos]]
            if sel.any():
                if self.channels_first:
                    block = out[:, :, :, r:r + p, c:c + p]
                    block[sel] = block[sel] * self._sten[None]
                else:
                    block = out[:, :, r:r + p, c:c + p, :]
                    block[sel] = block[sel] * self._sten[:, :, None]
        return out

    def overview(self, state: GridState, index: int = 0) -> np.ndarray:
        """[H*ppc, W*ppc, 3] view of copy ``index`` with every car in its own colour (car k = slot k)."""
        core, H = self.core, self.core.H
        layer = self._base.copy()
        s = state.index(slice(index, index + 1))
        for j in range(core.n):
            if not s.done[0, j]:
                layer[self._gf[j]], layer[self._gb[j]] = 4 + 4 * j, 5 + 4 * j
        for j in range(core.n):
            if s.present[0, j]:
                layer[s.front[0, j, 0] * H + s.front[0, j, 1]] = 2 + 4 * j
                layer[s.back[0, j, 0] * H + s.back[0, j, 1]] = 3 + 4 * j
        p = self.ppc
        tiles = self._tiles_hwc[layer[self._img_cells]].reshape(H, core.W, p, p, 3)
        return np.ascontiguousarray(tiles.transpose(0, 2, 1, 3, 4)).reshape(H * p, core.W * p, 3)
