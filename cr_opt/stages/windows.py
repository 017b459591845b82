"""The joint stage in windows of grid steps: the data of each window, cut from the whole-horizon data.

A long horizon makes one joint problem of every car and every step large (50-60k variables at 33-46 grid
steps) and hard for IPOPT: on generated lots such problems ran past a 300 s budget. With per-step times
(``OptConfig.step_time: per_step``) the steps are coupled only through the states at their boundaries, so
the joint problem can be solved a window of grid steps at a time, as in receding-horizon control: window
``k0..k1`` starts every car at the state the previous window reached at step k0 and keeps (commits) the
first ``window`` steps, the ``overlap`` steps after them are solved but only warm-start the next window.
Each committed boundary state is one from which that window's own solution drove on, clear of the other
cars, for ``overlap`` more steps. The last window reaches every car's goal.

A window's guide of each car is its strategy from state k0 to state k1 (:func:`cr_opt.guide.guide_piece`):
a car whose strategy ends inside the window gets its final condition there; a ``stay`` car that has
arrived before k0 stands at its final state (no steps); a ``leave`` car that has arrived is gone. Element
coordinates are per window: element e of the whole horizon is e - k0 E in a window starting at k0.
"""

from __future__ import annotations

import numpy as np

from cr_opt.guide import CarGuide, guide_piece
from cr_opt.stages.obca import Points, ukey

Window = tuple[int, int, int]  # (k0, k1, kc): solve grid steps k0..k1, keep k0..kc


def window_plan(K: int, window: int | None, overlap: int) -> list[Window]:
    """The windows over K grid steps: ``window`` steps kept per window and ``overlap`` more solved; one
    window of the whole horizon where that is no longer than window + overlap (or ``window`` is None)."""
    if window is None or K <= window + overlap:
        return [(0, K, K)]
    out: list[Window] = []
    k0 = 0
    while True:
        k1 = min(K, k0 + window + overlap)
        kc = K if k1 == K else k0 + window
        out.append((k0, k1, kc))
        if kc == K:
            return out
        k0 = kc


def window_guides(guides: dict[int, CarGuide], k0: int, k1: int,
                  starts: dict[int, np.ndarray]) -> dict[int, CarGuide]:
    """Every car on the map during steps k0..k1, as the piece of its strategy there, starting at
    ``starts[i]`` (its state at step k0, or its final state where it has arrived)."""
    out = {}
    for i, g in guides.items():
        if k0 > 0 and g.K <= k0 and g.on_arrival == "leave":
            continue  # arrived and gone
        out[i] = guide_piece(g, k0, k1, starts[i])
    return out


def window_points(points: Points, e0: int, e1: int) -> Points:
    """The block points of elements e0..e1 in the window's element coordinates (u - e0). A later window's
    start (u = e0) is a fixed state that the window before checked, so it gets no block."""
    lo = -1e-9 if e0 == 0 else 1e-9  # window coordinates from which a point gets a block
    out: Points = {}
    for key, us in points.items():
        sel = [ukey(u - e0) for u in us if u - e0 >= lo and u <= e1 + 1e-9]
        if sel:
            out[key] = sel
    return out


def window_columns(Z: np.ndarray, U: np.ndarray, e0: int, e1: int, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """The state columns and inputs of elements e0..e1, clipped to the car's horizon (past it: its final
    state, no inputs)."""
    N = U.shape[1]
    a, b = min(e0, N), min(e1, N)
    return Z[:, a * degree:b * degree + 1].copy(), U[:, a:b].copy()


def put_columns(Z: np.ndarray, U: np.ndarray, e0: int, Zw: np.ndarray, Uw: np.ndarray, degree: int) -> None:
    """Write a window's solution (``Zw``, ``Uw``, from element e0) into the whole-horizon arrays, in place."""
    n = Uw.shape[1]
    if n:
        Z[:, e0 * degree:(e0 + n) * degree + 1] = Zw
        U[:, e0:e0 + n] = Uw
