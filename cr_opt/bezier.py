"""Piecewise cubic Bezier interpolation between nominal poses: the first initial guess.

Each RL step is one cubic from pose k to pose k+1 with arms dist/2.5 long along the headings. A reversing
step flips both headings by pi first, so the curve leaves and arrives along the direction of motion; the
car's heading is the tangent flipped back. A stop step holds the pose.
"""

from __future__ import annotations

import numpy as np

ARM_RATIO = 2.5


def bezier_segment(p0: np.ndarray, p1: np.ndarray, direction: int, s: np.ndarray):
    """One step at curve parameters s in [0, 1]: positions (n, 2), heading (n,), ds-derivative norm (n,),
    signed curvature (n,) in the motion direction."""
    s = np.asarray(s, float)[:, None]
    if direction == 0:
        n = len(s)
        return np.tile(p0[:2], (n, 1)), np.full(n, p0[2]), np.zeros(n), np.zeros(n)
    flip = 0.0 if direction > 0 else np.pi
    h0, h1 = p0[2] + flip, p1[2] + flip
    a, d = p0[:2], p1[:2]
    arm = np.linalg.norm(d - a) / ARM_RATIO
    b = a + arm * np.array([np.cos(h0), np.sin(h0)])
    c = d - arm * np.array([np.cos(h1), np.sin(h1)])
    pos = (1 - s) ** 3 * a + 3 * (1 - s) ** 2 * s * b + 3 * (1 - s) * s ** 2 * c + s ** 3 * d
    d1 = 3 * (1 - s) ** 2 * (b - a) + 6 * (1 - s) * s * (c - b) + 3 * s ** 2 * (d - c)
    d2 = 6 * (1 - s) * (c - 2 * b + a) + 6 * s * (d - 2 * c + b)
    speed = np.linalg.norm(d1, axis=1)
    tangent = np.unwrap(np.arctan2(d1[:, 1], d1[:, 0]))
    tangent += np.round((h0 - tangent[0]) / (2 * np.pi)) * 2 * np.pi  # keep the unwrapped branch of h0
    curv = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(speed, 1e-9) ** 3
    return pos, tangent - flip, speed, curv


def bezier_guess(nominal: np.ndarray, directions: list[int], Ts: float, t: np.ndarray,
                 wheelbase: float, delta_max: float) -> np.ndarray:
    """States (5, len(t)) = x, y, psi, v, delta along the piecewise Bezier, RL step k over [k Ts, (k+1) Ts].

    v is the path speed (negative when reversing), delta the steering that matches the curvature,
    clipped to +-delta_max."""
    t = np.asarray(t, float)
    K = len(directions)
    k = np.clip(np.floor(t / Ts).astype(int), 0, max(K - 1, 0))
    out = np.zeros((5, len(t)))
    if K == 0:
        out[:3] = nominal[0][:, None]
        return out
    for step in range(K):
        m = k == step
        if not m.any():
            continue
        s = np.clip(t[m] / Ts - step, 0.0, 1.0)
        pos, psi, speed, curv = bezier_segment(nominal[step], nominal[step + 1], directions[step], s)
        dirn = directions[step]
        out[0, m], out[1, m], out[2, m] = pos[:, 0], pos[:, 1], psi
        out[3, m] = dirn * speed / Ts
        # d psi/dt = kappa |ds/dt| and = v tan(delta) / wb: tan(delta) = wb kappa forward, -wb kappa reversing
        out[4, m] = np.clip(np.arctan(wheelbase * curv), -delta_max, delta_max) * (1 if dirn >= 0 else -1)
    return out
