"""Radau collocation on finite elements, written once and used by every stage.

Textbook form (Biegler 2010, ch. 10): on element j of length h the state is the Lagrange polynomial through
its start point tau_0 = 0 and the d Radau roots tau_1..tau_d (tau_d = 1). The dynamics are enforced at the
d roots only; the input is held constant over the element. Because tau_d = 1 the element's last point is
the next element's start, so one state matrix Z of shape (nx, N d + 1) holds every point with continuity
built in: column 0 is t = 0, column j d + c is t = h (j + tau_c). The running cost uses the Radau
quadrature weights (exact for polynomials of degree 2d - 2).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np


@dataclass(frozen=True)
class Radau:
    degree: int
    tau: np.ndarray  # (d+1,) 0 and the roots
    C: np.ndarray  # (d+1, d): dX/dtau at root c = sum_r C[r, c] X_r
    B: np.ndarray  # (d,) quadrature weights on the roots

    def lagrange(self, s: np.ndarray) -> np.ndarray:
        """Basis values (len(s), d+1) at local times s in [0, 1]."""
        s = np.asarray(s, float)[:, None]
        out = np.ones((s.shape[0], self.degree + 1))
        for r in range(self.degree + 1):
            for q in range(self.degree + 1):
                if q != r:
                    out[:, r] *= (s[:, 0] - self.tau[q]) / (self.tau[r] - self.tau[q])
        return out


@lru_cache(maxsize=16)
def radau(degree: int) -> Radau:
    """Collocation data for Radau roots of any degree."""
    if degree < 1:
        raise ValueError(f"degree: expected >= 1, got {degree}")
    tau = np.array([0.0, *ca.collocation_points(degree, "radau")])
    d = degree
    C = np.zeros((d + 1, d))
    B = np.zeros(d)
    for r in range(d + 1):
        p = np.poly1d([1.0])
        for q in range(d + 1):
            if q != r:
                p *= np.poly1d([1.0, -tau[q]]) / (tau[r] - tau[q])
        dp = np.polyder(p)
        for c in range(1, d + 1):
            C[r, c - 1] = dp(tau[c])
        if r > 0:
            B[r - 1] = np.polyint(p)(1.0)
    return Radau(d, tau, C, B)


def n_points(n_elements: int, degree: int) -> int:
    return n_elements * degree + 1


def point_times(n_elements: int, degree: int, h: float) -> np.ndarray:
    """Times of the columns of Z."""
    rd = radau(degree)
    t = [0.0]
    for j in range(n_elements):
        t.extend(h * (j + rd.tau[1:]))
    return np.array(t)


def dynamics_residuals(Z, U, h, f: ca.Function, degree: int) -> list:
    """Collocation equations (each must be 0): sum_r C[r, c] Z_r - h f(Z_c, U_j) on every element and root.

    Z: (nx, N d + 1) symbols, U: (nu, N), h: a number or a symbol (the joint stage's Ts / E)."""
    rd = radau(degree)
    d = degree
    N = U.shape[1]
    res = []
    for j in range(N):
        cols = [Z[:, j * d + r] for r in range(d + 1)]
        for c in range(1, d + 1):
            dz = sum(rd.C[r, c - 1] * cols[r] for r in range(d + 1))
            res.append(dz - h * f(cols[c], U[:, j]))
    return res


def quadrature(Z, U, h, L: ca.Function, degree: int):
    """Integral of the running cost L(z, u) with the Radau weights."""
    rd = radau(degree)
    d = degree
    total = 0
    for j in range(U.shape[1]):
        for c in range(1, d + 1):
            total += rd.B[c - 1] * L(Z[:, j * d + c], U[:, j])
    return h * total


def evaluate(Z: np.ndarray, U: np.ndarray, h: float, degree: int,
             t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Evaluate the collocation polynomials (states) and the held inputs at arbitrary times t in
    [0, N h] (clipped): returns (nx, len(t)) and (nu, len(t)). At an element boundary the input of the
    element that starts there is returned (the last element's at the very end)."""
    rd = radau(degree)
    d = degree
    Z, U = np.asarray(Z, float), np.asarray(U, float)
    N = U.shape[1]
    t = np.clip(np.asarray(t, float), 0.0, N * h)
    j = np.clip(np.floor(t / h + 1e-9).astype(int), 0, N - 1)
    s = t / h - j
    basis = rd.lagrange(s)  # (n, d+1)
    idx = j[:, None] * d + np.arange(d + 1)[None, :]  # (n, d+1) columns of each element
    states = np.einsum("nr,xnr->xn", basis, Z[:, idx])
    return states, U[:, j]
