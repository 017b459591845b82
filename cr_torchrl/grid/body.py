"""Car-body tables for the ``body`` grid rules: exact polygon distances, built once per scenario.

A grid pose is a back cell ``b`` and a heading ``h`` (multiples of pi/4); its car body is
``VehicleParams.body_box`` placed at ``Scenario.nominal_pose``. The nominal pose is an affine function of
the cells, so the body of pose ``(b, h)`` is the body of ``((0, 0), h)`` moved by ``cell_size * b``. Three
tables follow, all exact (``cr_opt.geometry.polygon_distances``) and all linear in the map or smaller:

- ``pair[hi, hj, dx, dy]``: the distance between a body at ``((0, 0), hi)`` and one at ``((dx, dy), hj)``,
  for ``|dx|, |dy| <= R``. Two bodies whose back cells are further apart cannot come within the clearance:
  every body point lies within ``rho`` (the largest rear-axle offset from the back-cell centre plus the body
  radius) of its back-cell centre, so ``R = floor((2 rho + clearance) / cell_size)`` cells (3 for the
  paper's car, 2.5 m cells and 0.3 m). ``8 * 8 * (2R + 1)^2`` entries whatever the map.
- ``obstacle[pose]``: the distance from each pose's body to the nearest obstacle polygon.
- ``swept[pose, action]`` (built only where the move check covers every move; :func:`swept_at` gives it
  for a few poses): the smallest distance to the obstacles of the body swept along the move, i.e.
  along the piecewise Bezier interpolation between the two nominal poses that ``cr_opt`` starts from
  (``cr_opt.bezier.bezier_guess``), sampled so that no body corner (and so no body point: the motion is
  rigid) moves more than ``MOVE_SPACING`` between samples; a sampled distance overestimates the true one by
  at most half of that.

Pose ids index the map padded by one ring of cells, as :class:`~cr_torchrl.grid.rules.GridCore` does:
``pose = cell_id(back) * 8 + h``. Obstacle and swept distances are exact where below ``cut`` (the clearance
they were built for plus 1 m) and ``+inf`` beyond, and ``+inf`` for poses and moves that leave the free
cells (the wall rule refuses those first).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from cr_opt.bezier import bezier_guess
from cr_opt.geometry import body_polygons, body_radius, polygon_distances
from cr_opt.scenario import Pose2, Scenario

MOVE_SPACING = 0.1  # m: the most any body point moves between two samples of a swept move
_CHUNK = 65_536  # body-obstacle pairs per polygon_distances call (bounds the temporary memory)
_CACHE: OrderedDict[tuple, BodyTables] = OrderedDict()
_CACHE_SIZE = 16


@dataclass(frozen=True)
class BodyTables:
    """Exact body distances of one scenario (see the module doc)."""

    R: int  # pair-table reach in cells (Chebyshev distance of the back cells)
    pair: np.ndarray  # [8, 8, 2R+1, 2R+1] float64
    obstacle: np.ndarray  # [cells * 8] float64
    swept: np.ndarray  # [cells * 8, 7] float64 (Stop: the pose's own distance)
    cut: float  # distances at or above this are stored as +inf

    def pair_distance(self, back_i: np.ndarray, h_i: np.ndarray, back_j: np.ndarray, h_j: np.ndarray) -> np.ndarray:
        """Body distance of pose pairs (back cells [..., 2], headings [...]); +inf beyond the reach R."""
        d = np.asarray(back_j) - np.asarray(back_i)
        inside = (np.abs(d) <= self.R).all(-1)
        dc = np.clip(d, -self.R, self.R) + self.R
        out = self.pair[h_i, h_j, dc[..., 0], dc[..., 1]]
        return np.where(inside, out, np.inf)


def reference_poses(scenario: Scenario) -> np.ndarray:
    """[8, 3] nominal (x, y, psi) of the pose with back cell (0, 0) and each heading (the translation
    origin of every table)."""
    from cr_torchrl.grid.rules import DIRS

    return np.array([scenario.nominal_pose(Pose2(front=(int(d[0]), int(d[1])), back=(0, 0))) for d in DIRS])


def reach(scenario: Scenario, clearance: float) -> int:
    """Cells between two back cells beyond which the bodies are surely more than ``clearance`` apart."""
    ref = reference_poses(scenario)
    L = scenario.cell_size
    centre = np.array([L / 2, L / 2])
    rho = float(np.max(np.hypot(*(ref[:, :2] - centre).T))) + body_radius(scenario.vehicle)
    return int(math.floor((2 * rho + clearance) / L))


def _pair_table(scenario: Scenario, R: int) -> np.ndarray:
    ref = reference_poses(scenario)
    L, vp = scenario.cell_size, scenario.vehicle
    hi, hj, dx, dy = np.meshgrid(np.arange(8), np.arange(8), np.arange(-R, R + 1), np.arange(-R, R + 1),
                                 indexing="ij")
    hi, hj, dx, dy = (a.reshape(-1) for a in (hi, hj, dx, dy))
    A = body_polygons(vp, ref[hi, 0], ref[hi, 1], ref[hi, 2])
    B = body_polygons(vp, ref[hj, 0] + L * dx, ref[hj, 1] + L * dy, ref[hj, 2])
    return polygon_distances(A, B).reshape(8, 8, 2 * R + 1, 2 * R + 1)


def _swept_samples(scenario: Scenario, h: int, action: int) -> tuple[np.ndarray, np.ndarray]:
    """(relative back cell of the target pose [2], sampled bodies [S, 4, 2] relative to back (0, 0))."""
    from cr_torchrl.grid.rules import DIRS, MOVE, apply_action

    vp = scenario.vehicle
    f0, b0 = np.array(DIRS[h]), np.zeros(2, np.int64)
    f1, b1 = apply_action(f0, b0, action)
    p0 = np.array(scenario.nominal_pose(Pose2((int(f0[0]), int(f0[1])), (0, 0))))
    p1 = np.array(scenario.nominal_pose(Pose2((int(f1[0]), int(f1[1])), (int(b1[0]), int(b1[1])))))
    p1[2] = p0[2] + (p1[2] - p0[2] + math.pi) % (2 * math.pi) - math.pi  # unwrap, as cr_opt.guide does
    nominal = np.stack([p0, p1])

    def bodies(s):
        z = bezier_guess(nominal, [int(MOVE[action])], 1.0, s, vp.wheelbase, vp.delta[1])
        return body_polygons(vp, z[0], z[1], z[2])

    fine = np.linspace(0.0, 1.0, 1001)
    corners = bodies(fine)  # [1001, 4, 2]
    step = np.linalg.norm(np.diff(corners, axis=0), axis=-1).max(-1)  # worst corner per fine step
    arc = np.concatenate([[0.0], np.cumsum(step)])
    n = max(2, int(math.ceil(arc[-1] / MOVE_SPACING)) + 1)
    s = np.interp(np.linspace(0.0, arc[-1], n), arc, fine)
    return b1, bodies(s)


def _bbox(polys: np.ndarray) -> np.ndarray:
    """[..., 4] (xmin, ymin, xmax, ymax) of polygons [..., m, 2]."""
    return np.concatenate([polys.min(-2), polys.max(-2)], -1)


def _bbox_gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distances between boxes a [M, 4] and b [K, 4] -> [M, K] (a lower bound on any polygon distance)."""
    gx = np.maximum(0.0, np.maximum(b[None, :, 0] - a[:, None, 2], a[:, None, 0] - b[None, :, 2]))
    gy = np.maximum(0.0, np.maximum(b[None, :, 1] - a[:, None, 3], a[:, None, 1] - b[None, :, 3]))
    return np.hypot(gx, gy)


class _Obstacles:
    """The obstacle polygons grouped by vertex count, with their boxes."""

    def __init__(self, scenario: Scenario):
        polys = [np.asarray(p, float) for p in scenario.obstacles]
        self.box = np.array([_bbox(p) for p in polys]).reshape(-1, 4)
        self.count = np.array([len(p) for p in polys], dtype=np.int64)
        self.groups = {int(m): (np.nonzero(self.count == m)[0], np.stack([p for p in polys if len(p) == m]))
                       for m in np.unique(self.count)}
        self.slot = np.zeros(len(polys), dtype=np.int64)  # index of each obstacle inside its group
        for idx, _ in self.groups.values():
            self.slot[idx] = np.arange(len(idx))

    def min_distance(self, rel: np.ndarray, offsets: np.ndarray, cut: float) -> np.ndarray:
        """For bodies ``rel`` [S, 4, 2] moved by each of ``offsets`` [M, 2]: the smallest distance of any of
        the S bodies to any obstacle, [M]; +inf where it is at least ``cut``."""
        M = len(offsets)
        out = np.full(M, np.inf)
        if not len(self.box) or not M:
            return out
        box = _bbox(rel.reshape(-1, 2)[None])[0]
        gap = _bbox_gap(box[None] + np.concatenate([offsets, offsets], -1), self.box)  # [M, K]
        m_idx, k_idx = np.nonzero(gap < cut)
        S = len(rel)
        for members, stack in self.groups.values():
            sel = np.isin(k_idx, members)
            mi, ki = m_idx[sel], self.slot[k_idx[sel]]
            per = max(1, _CHUNK // S)
            for c in range(0, len(mi), per):
                a, k = mi[c:c + per], ki[c:c + per]
                bodies = (rel[None] + offsets[a][:, None, None, :]).reshape(-1, 4, 2)
                d = polygon_distances(bodies, np.repeat(stack[k], S, axis=0)).reshape(len(a), S).min(1)
                np.minimum.at(out, a, d)
        out[out >= cut] = np.inf
        return out


def body_tables(scenario: Scenario, body_clearance: float, obstacle_clearance: float,
                move_check: bool) -> BodyTables:
    """The tables of a scenario (cached per map, obstacles, car and clearances)."""
    key = (scenario.map, scenario.cell_size, scenario.obstacles, scenario.vehicle, float(body_clearance),
           float(obstacle_clearance), bool(move_check), MOVE_SPACING)
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    tables = _build(scenario, body_clearance, obstacle_clearance, move_check)
    _CACHE[key] = tables
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return tables


class _Grid:
    """Free cells of the padded map and the pose ids over it."""

    def __init__(self, scenario: Scenario):
        self.W, self.H = scenario.width, scenario.height
        self.free = np.zeros((self.W + 2, self.H + 2), dtype=bool)
        self.free[1:-1, 1:-1] = ~np.array(scenario.wall_grid(), dtype=bool)
        self.cells = np.argwhere(self.free) - 1  # [C, 2] free cells (x, y)

    def cid(self, c: np.ndarray) -> np.ndarray:
        return (c[..., 0] + 1) * (self.H + 2) + (c[..., 1] + 1)

    def is_free(self, c: np.ndarray) -> np.ndarray:
        ok = (c[..., 0] >= -1) & (c[..., 0] <= self.W) & (c[..., 1] >= -1) & (c[..., 1] <= self.H)
        cc = np.clip(c + 1, 0, [self.W + 1, self.H + 1])
        return ok & self.free[cc[..., 0], cc[..., 1]]


def _swept_rows(scenario: Scenario, obs: _Obstacles, grid: _Grid, backs: np.ndarray, h: int, cut: float,
                out: np.ndarray) -> None:
    """Fill ``out[M, 7]`` with the swept distances of every move of the poses (backs [M, 2], heading h)
    that stays on free cells (the others stay +inf)."""
    from cr_torchrl.grid.rules import DIRS, N_ACTIONS, STOP, apply_action

    for a in range(N_ACTIONS):
        if a == STOP:
            continue
        f1, b1 = apply_action(backs + DIRS[h], backs, np.full(len(backs), a))
        ok = grid.is_free(f1) & grid.is_free(b1)
        if ok.any():
            _, rel = _swept_samples(scenario, h, a)
            out[ok, a] = obs.min_distance(rel, scenario.cell_size * backs[ok].astype(float), cut)


def swept_at(scenario: Scenario, front: np.ndarray, back: np.ndarray, clearance: float) -> np.ndarray:
    """[M, 7] swept-body distances of the moves from a few poses (cells [M, 2]; Stop: +inf), exact below
    ``clearance + 1`` m: the move check where only some poses need it (a car's start pose)."""
    from cr_torchrl.grid.rules import N_ACTIONS, heading_index

    grid, obs = _Grid(scenario), _Obstacles(scenario)
    front, back = np.asarray(front).reshape(-1, 2), np.asarray(back).reshape(-1, 2)
    h = heading_index(front, back)
    out = np.full((len(back), N_ACTIONS), np.inf)
    for hh in np.unique(h):
        rows = np.nonzero(h == hh)[0]
        part = np.full((len(rows), N_ACTIONS), np.inf)
        _swept_rows(scenario, obs, grid, back[rows], int(hh), float(clearance) + 1.0, part)
        out[rows] = part
    return out


def _build(scenario: Scenario, body_clearance: float, obstacle_clearance: float, move_check: bool) -> BodyTables:
    from cr_torchrl.grid.rules import DIRS, N_ACTIONS, STOP

    W, H, L = scenario.width, scenario.height, scenario.cell_size
    R = reach(scenario, body_clearance)
    pair = _pair_table(scenario, R)
    cut = float(obstacle_clearance) + 1.0
    grid, obs = _Grid(scenario), _Obstacles(scenario)
    ref = reference_poses(scenario)
    vp = scenario.vehicle
    n_pose = (W + 2) * (H + 2) * 8
    obstacle = np.full(n_pose, np.inf)
    swept = np.full((n_pose, N_ACTIONS), np.inf)
    for h in range(8):
        backs = grid.cells[grid.is_free(grid.cells + DIRS[h])]  # poses (b, h) with both cells free
        if not len(backs):
            continue
        pid = grid.cid(backs) * 8 + h
        body = body_polygons(vp, ref[h:h + 1, 0], ref[h:h + 1, 1], ref[h:h + 1, 2])  # [1, 4, 2]
        obstacle[pid] = obs.min_distance(body, L * backs.astype(float), cut)
        swept[pid, STOP] = obstacle[pid]
        if move_check:
            part = np.full((len(backs), N_ACTIONS), np.inf)
            _swept_rows(scenario, obs, grid, backs, h, cut, part)
            swept[pid, 1:] = part[:, 1:]
    return BodyTables(R=R, pair=pair, obstacle=obstacle, swept=swept, cut=cut)
