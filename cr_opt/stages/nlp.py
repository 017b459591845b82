"""A small SX problem builder: named variable blocks with bounds and initial values, constraints with
bounds, an objective. ``build`` makes the IPOPT solver once; ``Problem.solve`` runs it and never raises
for a solver failure (the status says so)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from cr_opt.config import OptConfig

INF = np.inf


def _full(value, shape: tuple[int, int]) -> np.ndarray:
    """A scalar, an array of the shape, or a flat array in column-major order -> flat column-major."""
    v = np.asarray(value, float)
    if v.ndim == 1 and v.size == shape[0] * shape[1] and v.shape != shape:
        return v.copy()
    return np.broadcast_to(v, shape).reshape(-1, order="F")


class NLP:
    def __init__(self, name: str):
        self.name = name
        self._x: list = []
        self._lbx: list[np.ndarray] = []
        self._ubx: list[np.ndarray] = []
        self._x0: list[np.ndarray] = []
        self._g: list = []
        self._lbg: list[np.ndarray] = []
        self._ubg: list[np.ndarray] = []
        self.blocks: dict[str, tuple[int, tuple[int, int]]] = {}
        self._n = 0
        self.f = 0

    def var(self, name: str, rows: int, cols: int = 1, lb=-INF, ub=INF, init=0.0) -> ca.SX:
        if name in self.blocks:
            raise KeyError(f"variable {name} defined twice")
        sym = ca.SX.sym(name, rows, cols)
        self.blocks[name] = (self._n, (rows, cols))
        self._n += rows * cols
        self._x.append(ca.vec(sym))
        self._lbx.append(_full(lb, (rows, cols)))
        self._ubx.append(_full(ub, (rows, cols)))
        self._x0.append(_full(init, (rows, cols)))
        return sym

    def subject_to(self, expr, lb=0.0, ub=0.0) -> None:
        e = ca.vec(ca.SX(expr)) if not isinstance(expr, ca.SX) else ca.vec(expr)
        if e.numel() == 0:
            return
        self._g.append(e)
        self._lbg.append(_full(lb, (e.numel(), 1)))
        self._ubg.append(_full(ub, (e.numel(), 1)))

    def minimize(self, f) -> None:
        self.f = f

    def build(self, config: OptConfig) -> Problem:
        t0 = time.perf_counter()
        x = ca.vertcat(*self._x)
        g = ca.vertcat(*self._g) if self._g else ca.SX(0, 1)
        solver = ca.nlpsol(self.name, "ipopt", {"x": x, "f": self.f, "g": g}, config.ipopt_options())

        def cat(parts: list[np.ndarray]) -> np.ndarray:
            return np.concatenate(parts) if parts else np.zeros(0)

        prob = Problem(self.name, solver, dict(self.blocks), cat(self._x0), cat(self._lbx), cat(self._ubx),
                       cat(self._lbg), cat(self._ubg))
        prob.build_seconds = time.perf_counter() - t0
        return prob


@dataclass
class Solution:
    name: str
    status: str
    success: bool
    iterations: int
    seconds: float
    objective: float
    values: dict[str, np.ndarray]
    x: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    max_violation: float = 0.0
    build_seconds: float = 0.0
    size: tuple[int, int] = (0, 0)


@dataclass
class Problem:
    name: str
    solver: ca.Function
    blocks: dict[str, tuple[int, tuple[int, int]]]
    x0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    build_seconds: float = 0.0  # nlpsol creation (the symbolic derivatives), not counting the modelling

    @property
    def size(self) -> tuple[int, int]:
        """(variables, constraints)."""
        return len(self.x0), len(self.lbg)

    def set_initial(self, name: str, value) -> None:
        start, shape = self.blocks[name]
        n = shape[0] * shape[1]
        v = _full(value, shape)
        lo, hi = self.lbx[start:start + n], self.ubx[start:start + n]
        self.x0[start:start + n] = np.clip(v, lo, hi)  # a guess outside the bounds only costs iterations

    def unpack(self, x: np.ndarray) -> dict[str, np.ndarray]:
        return {k: x[s:s + sh[0] * sh[1]].reshape(sh, order="F") for k, (s, sh) in self.blocks.items()}

    def solve(self) -> Solution:
        t0 = time.perf_counter()
        try:
            r = self.solver(x0=self.x0, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg)
            stats = self.solver.stats()
            status = str(stats.get("return_status", "unknown"))
            success = bool(stats.get("success", False))
            iters = int(stats.get("iter_count", 0))
            x = np.asarray(r["x"]).ravel()
            f = float(r["f"])
            g = np.asarray(r["g"]).ravel()
            viol = float(max(np.max(self.lbg - g, initial=0.0), np.max(g - self.ubg, initial=0.0)))
        except RuntimeError as e:  # an evaluation error inside IPOPT: report, do not raise
            status, success, iters, x = f"error: {e}"[:200], False, 0, self.x0.copy()
            f, viol = float("nan"), float("inf")
        secs = time.perf_counter() - t0
        return Solution(self.name, status, success, iters, secs, f, self.unpack(x), x, viol,
                        self.build_seconds, self.size)
