"""Shared helpers of the cr_opt tests: fixtures and an independent, brute-force polygon distance."""

from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parent / "data"


def _inside(p: np.ndarray, P: np.ndarray) -> bool:
    e = np.roll(P, -1, axis=0) - P
    r = p - P
    return bool(np.all(e[:, 0] * r[:, 1] - e[:, 1] * r[:, 0] >= 0))


def exact_distance(P: np.ndarray, Q: np.ndarray) -> float:
    """Distance of two convex CCW polygons (0 when they touch or overlap), from vertex-to-segment
    distances and a point-in-polygon and segment-crossing test. Written independently of cr_opt."""
    def seg(p, a, b):
        ab = b - a
        t = np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0, 1)
        return float(np.linalg.norm(p - a - t * ab))

    def cross(a, b, c, d):
        def o(p, q, r):
            return np.sign((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))
        return o(a, b, c) != o(a, b, d) and o(c, d, a) != o(c, d, b)

    n, m = len(P), len(Q)
    if any(_inside(p, Q) for p in P) or any(_inside(q, P) for q in Q):
        return 0.0
    if any(cross(P[i], P[(i + 1) % n], Q[k], Q[(k + 1) % m]) for i in range(n) for k in range(m)):
        return 0.0
    return min(min(seg(p, Q[k], Q[(k + 1) % m]) for p in P for k in range(m)),
               min(seg(q, P[i], P[(i + 1) % n]) for q in Q for i in range(n)))


def brute_distance(P: np.ndarray, Q: np.ndarray, n: int = 400) -> float:
    """Distance between densely sampled boundaries (an upper bound within the sampling error)."""
    def boundary(R):
        pts = [R[k] + s * (R[(k + 1) % len(R)] - R[k]) for k in range(len(R)) for s in np.linspace(0, 1, n)]
        return np.array(pts)
    a, b = boundary(P), boundary(Q)
    return float(np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)).min())


def assert_on_the_strategy(strategies, result, tol: float = 1e-3) -> np.ndarray:
    """Every car's trajectory ends with its last step, and its rear axle is in the back cell of each grid
    step's state at the end of that step (per-step times: ``result.step_times``); returns the step ends."""
    T = np.asarray(result.step_times, float)
    ends = np.concatenate([[0.0], np.cumsum(T)])
    L = strategies.scenario.cell_size
    for i, tr in result.trajectories.items():
        assert abs(tr.t[-1] - ends[strategies.horizon(i)]) < 1e-6, i
        for k, st in enumerate(strategies.states[i]):
            x, y = np.interp(ends[k], tr.t, tr.x), np.interp(ends[k], tr.t, tr.y)
            assert st.back[0] * L - tol <= x <= (st.back[0] + 1) * L + tol, (i, k)
            assert st.back[1] * L - tol <= y <= (st.back[1] + 1) * L + tol, (i, k)
    return ends
