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
    for c in range(1, d + 1):  # quadrature weights: the Lagrange basis on the d roots alone, integrated
        p = np.poly1d([1.0])
        for q in range(1, d + 1):
            if q != c:
                p *= np.poly1d([1.0, -tau[q]]) / (tau[c] - tau[q])
        B[c - 1] = np.polyint(p)(1.0)
    return Radau(d, tau, C, B)


def n_points(n_elements: int, degree: int) -> int:
    return n_elements * degree + 1


def element_lengths(h, n_elements: int) -> np.ndarray:
    """Each element's length in seconds: ``h`` is one length for all, or one per element."""
    h = np.asarray(h, float).ravel()
    if h.size == 1:
        return np.full(n_elements, float(h[0]))
    if h.size < n_elements:
        raise ValueError(f"element lengths: {h.size} given for {n_elements} elements")
    return h[:n_elements]


def step_element_lengths(step_times, n_steps: int, elements_per_step: int):
    """Element lengths of a car with ``n_steps`` grid steps: step k's time split over its elements
    (``step_times``: one time for every step, or one per step, at least n_steps of them). A (1, K) symbol
    row (free step times) gives a (1, n_steps E) symbol row."""
    E = elements_per_step
    if isinstance(step_times, (ca.SX, ca.MX)):
        return ca.reshape(ca.repmat(step_times[:, :n_steps] / E, E, 1), 1, n_steps * E)
    T = element_lengths(step_times, n_steps) if n_steps else np.zeros(0)
    return np.repeat(T / E, E)


def u_to_t(u, h, n_elements: int) -> np.ndarray:
    """Element coordinates to seconds (piecewise linear; held after the horizon)."""
    hh = element_lengths(h, n_elements)
    b = np.concatenate([[0.0], np.cumsum(hh)])
    u = np.clip(np.asarray(u, float), 0.0, n_elements)
    j = np.clip(np.floor(u + 1e-12).astype(int), 0, max(n_elements - 1, 0))
    return b[j] + (u - j) * (hh[j] if n_elements else 0.0)


def t_to_u(t, h, n_elements: int) -> np.ndarray:
    """Seconds to element coordinates (clipped to the horizon)."""
    hh = element_lengths(h, n_elements)
    b = np.concatenate([[0.0], np.cumsum(hh)])
    t = np.clip(np.asarray(t, float), 0.0, b[-1])
    j = np.clip(np.searchsorted(b, t + 1e-9 * max(b[-1], 1.0), side="right") - 1, 0, n_elements - 1)
    return j + (t - b[j]) / hh[j]


def point_times(n_elements: int, degree: int, h) -> np.ndarray:
    """Times of the columns of Z (``h``: one element length, or one per element)."""
    return u_to_t(column_u(n_elements, degree), h, n_elements)


@lru_cache(maxsize=64)
def _derivative_matrix(n_elements: int, degree: int) -> ca.DM:
    """Sparse D with (Z @ D)[:, j d + c - 1] = dZ/dtau at root c of element j."""
    rd = radau(degree)
    d = degree
    D = np.zeros((n_elements * d + 1, n_elements * d))
    for j in range(n_elements):
        D[j * d:(j + 1) * d + 1, j * d:(j + 1) * d] = rd.C
    return ca.sparsify(ca.DM(D))


def _held(U, degree: int):
    """Inputs repeated at every root: column j d + c - 1 holds U[:, j]."""
    N = U.shape[1]
    return U[:, [j for j in range(N) for _ in range(degree)]]


def _numel(h) -> int:
    return int(h.numel()) if hasattr(h, "numel") else int(np.size(h))


def horizon(h, N: int):
    """The total time of N elements (``h``: one length, or one per element; numbers or symbols)."""
    return h * N if _numel(h) == 1 else ca.sum1(ca.vec(h)) if isinstance(h, (ca.SX, ca.MX, ca.DM)) \
        else float(np.sum(h))


def _per_root(h, N: int, degree: int):
    """h at every root column: one length for all elements (returned as is), or one per element (N numbers
    or symbols) repeated at each of its d roots, as a (1, N d) row."""
    n = _numel(h)
    if n == 1:
        return h
    if n != N:
        raise ValueError(f"element lengths: {n} given for {N} elements")
    h = ca.reshape(h, 1, N) if isinstance(h, (ca.SX, ca.MX, ca.DM)) else ca.DM(np.reshape(h, (1, N)))
    return h[:, [j for j in range(N) for _ in range(degree)]]


def dynamics_residuals(Z, U, h, f: ca.Function, degree: int):
    """Collocation equations, one matrix (nx, N d) that must be 0: sum_r C[r, c] Z_r - h_j f(Z_c, U_j) on
    every element j and root c.

    Z: (nx, N d + 1) symbols, U: (nu, N), h: a number or a symbol (the joint stage's Ts / E), or one per
    element (one step time per grid step)."""
    N = U.shape[1]
    if N == 0:
        return ca.SX(Z.shape[0], 0)
    rhs = f.map(N * degree)(Z[:, 1:], _held(U, degree))
    hr = _per_root(h, N, degree)
    scaled = hr * rhs if _numel(hr) == 1 else ca.repmat(hr, Z.shape[0], 1) * rhs
    return ca.mtimes(Z, _derivative_matrix(N, degree)) - scaled


def quadrature(Z, U, h, L: ca.Function, degree: int):
    """Integral of the running cost L(z, u) with the Radau weights (``h`` as in dynamics_residuals)."""
    N = U.shape[1]
    if N == 0:
        return 0
    w = ca.DM(np.tile(radau(degree).B, N)).T
    vals = L.map(N * degree)(Z[:, 1:], _held(U, degree))
    return ca.sum2(w * _per_root(h, N, degree) * vals)


def evaluate_u(Z: np.ndarray, U: np.ndarray, degree: int, u) -> tuple[np.ndarray, np.ndarray]:
    """The collocation polynomials (states) and the held inputs at element coordinates u in [0, N]
    (clipped): (nx, len(u)) and (nu, len(u)). At an element boundary the input of the element that starts
    there is returned (the last element's at the very end)."""
    rd = radau(degree)
    d = degree
    Z, U = np.asarray(Z, float), np.asarray(U, float)
    N = U.shape[1]
    u = np.clip(np.asarray(u, float), 0.0, N)
    j = np.clip(np.floor(u + 1e-9).astype(int), 0, N - 1)
    s = u - j
    basis = rd.lagrange(s)  # (n, d+1)
    idx = j[:, None] * d + np.arange(d + 1)[None, :]  # (n, d+1) columns of each element
    states = np.einsum("nr,xnr->xn", basis, Z[:, idx])
    return states, U[:, j]


def evaluate(Z: np.ndarray, U: np.ndarray, h, degree: int, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`evaluate_u` at times t in seconds (``h``: one element length, or one per element)."""
    N = np.asarray(U).shape[1]
    return evaluate_u(Z, U, degree, t_to_u(t, h, N))


def column_u(n_elements: int, degree: int) -> np.ndarray:
    """The columns of Z in element units u = t / h: 0, then j + tau_c."""
    rd = radau(degree)
    return np.concatenate([[0.0], (np.arange(n_elements)[:, None] + rd.tau[1:][None, :]).ravel()])


def interpolation_matrix(n_elements: int, degree: int, us) -> ca.DM:
    """Sparse W with (Z @ W)[:, q] = the state polynomial at u = us[q] (element units, clipped to the
    horizon). A u on a column picks that column exactly; any other u interpolates inside its element, so an
    OBCA block can sit between collocation points at no extra variables. Built from its nonzeros (at most
    d + 1 a column): a dense (N d + 1) x len(us) array grew with the horizon squared."""
    rd = radau(degree)
    d = degree
    u = np.clip(np.asarray(list(us), float).reshape(-1), 0.0, float(n_elements))
    nq = len(u)
    j = np.minimum(np.floor(u + 1e-12).astype(int), n_elements - 1)
    s = u - j
    near = np.abs(rd.tau[None, :] - s[:, None]) < 1e-9  # (nq, d+1): u on a column of its element
    hit = near.any(axis=1)
    basis = rd.lagrange(s)
    rows, cols, vals = [], [], []
    for q in range(nq):
        if hit[q]:
            rows.append(j[q] * d + int(np.argmax(near[q])))
            cols.append(q)
            vals.append(1.0)
        else:
            rows.extend(range(j[q] * d, (j[q] + 1) * d + 1))
            cols.extend([q] * (d + 1))
            vals.extend(basis[q].tolist())
    sp = ca.Sparsity.triplet(n_elements * d + 1, nq, rows, cols)
    return ca.DM(sp, ca.DM(vals))


def states_at(Z, us, degree: int):
    """Z's state polynomials at element coordinates us (SX or DM in, same out), held after the horizon."""
    N = (Z.shape[1] - 1) // degree
    if N == 0:
        return ca.repmat(Z[:, 0], 1, len(us))
    return ca.mtimes(Z, interpolation_matrix(N, degree, list(us)))
