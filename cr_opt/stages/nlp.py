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
        self._t0 = time.perf_counter()  # build_seconds counts the modelling as well as nlpsol
        self._x: list = []
        self._lbx: list[np.ndarray] = []
        self._ubx: list[np.ndarray] = []
        self._x0: list[np.ndarray] = []
        self._g: list = []
        self._lbg: list[np.ndarray] = []
        self._ubg: list[np.ndarray] = []
        self.blocks: dict[str, tuple[int, tuple[int, int]]] = {}
        self.gblocks: dict[str, tuple[int, int]] = {}  # constraint block name -> (start, size)
        self._n = 0
        self._m = 0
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

    def subject_to(self, expr, lb=0.0, ub=0.0, name: str | None = None) -> None:
        """Constrain lb <= expr <= ub. A named block keeps its multipliers across rebuilt problems."""
        e = ca.vec(ca.SX(expr)) if not isinstance(expr, ca.SX) else ca.vec(expr)
        if e.numel() == 0:
            return
        name = name or f"_g{len(self._g)}"
        if name in self.gblocks:
            raise KeyError(f"constraint block {name} defined twice")
        self.gblocks[name] = (self._m, e.numel())
        self._m += e.numel()
        self._g.append(e)
        self._lbg.append(_full(lb, (e.numel(), 1)))
        self._ubg.append(_full(ub, (e.numel(), 1)))

    def minimize(self, f) -> None:
        self.f = f

    def build(self, config: OptConfig, warm: bool = False) -> Problem:
        """Make the IPOPT solver. ``warm``: the problem will get a primal-dual warm start (IPOPT's
        warm_start_init_point, with small bound pushes and a small initial barrier parameter)."""
        t0 = time.perf_counter()
        x = ca.vertcat(*self._x)
        g = ca.vertcat(*self._g) if self._g else ca.SX(0, 1)
        opts = config.ipopt_options()
        if warm:
            opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
                         "ipopt.warm_start_slack_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6,
                         "ipopt.mu_init": 1e-4})
        solver = ca.nlpsol(self.name, "ipopt", {"x": x, "f": self.f, "g": g}, opts)

        def cat(parts: list[np.ndarray]) -> np.ndarray:
            return np.concatenate(parts) if parts else np.zeros(0)

        prob = Problem(self.name, solver, dict(self.blocks), cat(self._x0), cat(self._lbx), cat(self._ubx),
                       cat(self._lbg), cat(self._ubg), dict(self.gblocks))
        prob.lam_x0, prob.lam_g0 = np.zeros(len(prob.x0)), np.zeros(len(prob.lbg))
        prob.build_seconds = time.perf_counter() - min(t0, self._t0)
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
    lam_x: dict[str, np.ndarray] = field(repr=False, default_factory=dict)  # by variable block
    lam_g: dict[str, np.ndarray] = field(repr=False, default_factory=dict)  # by constraint block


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
    gblocks: dict[str, tuple[int, int]] = field(default_factory=dict)
    build_seconds: float = 0.0  # modelling and nlpsol creation (the symbolic derivatives)
    lam_x0: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    lam_g0: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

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

    def warm_start(self, sol: Solution, primal: bool = True) -> int:
        """Copy the values and multipliers of every block of ``sol`` with the same name and size; returns
        how many constraint blocks matched."""
        for name, (s, sh) in self.blocks.items():
            n = sh[0] * sh[1]
            if name in sol.values and sol.values[name].size == n:
                if primal:
                    self.set_initial(name, sol.values[name])
                if name in sol.lam_x:
                    self.lam_x0[s:s + n] = sol.lam_x[name].reshape(-1, order="F")
        hits = 0
        for name, (s, n) in self.gblocks.items():
            if name in sol.lam_g and sol.lam_g[name].size == n:
                self.lam_g0[s:s + n] = sol.lam_g[name]
                hits += 1
        return hits

    def unpack(self, x: np.ndarray) -> dict[str, np.ndarray]:
        return {k: x[s:s + sh[0] * sh[1]].reshape(sh, order="F") for k, (s, sh) in self.blocks.items()}

    def solve(self) -> Solution:
        t0 = time.perf_counter()
        try:
            r = self.solver(x0=self.x0, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg,
                            lam_x0=self.lam_x0, lam_g0=self.lam_g0)
            stats = self.solver.stats()
            status = str(stats.get("return_status", "unknown"))
            success = bool(stats.get("success", False))
            iters = int(stats.get("iter_count", 0))
            x = np.asarray(r["x"]).ravel()
            f = float(r["f"])
            g = np.asarray(r["g"]).ravel()
            viol = float(max(np.max(self.lbg - g, initial=0.0), np.max(g - self.ubg, initial=0.0)))
            lx, lg = np.asarray(r["lam_x"]).ravel(), np.asarray(r["lam_g"]).ravel()
        except RuntimeError as e:  # an evaluation error inside IPOPT: report, do not raise
            status, success, iters, x = f"error: {e}"[:200], False, 0, self.x0.copy()
            lx, lg = np.zeros(len(self.x0)), np.zeros(len(self.lbg))
            f, viol = float("nan"), float("inf")
        secs = time.perf_counter() - t0
        lam_x = {k: lx[s:s + sh[0] * sh[1]].reshape(sh, order="F") for k, (s, sh) in self.blocks.items()}
        lam_g = {k: lg[s:s + n] for k, (s, n) in self.gblocks.items()}
        return Solution(self.name, status, success, iters, secs, f, self.unpack(x), x, viol,
                        self.build_seconds, self.size, lam_x, lam_g)
