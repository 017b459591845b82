"""A small SX problem builder: named variable blocks with bounds and initial values, constraints with
bounds, an objective. ``build`` makes the IPOPT solver once; ``Problem.solve`` runs it and never raises
for a solver failure (the status says so)."""

from __future__ import annotations

import math
import os
import pickle
import select
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from cr_opt.budget import Budget, SolverInterrupt, interrupt_on_signals
from cr_opt.config import OptConfig

INF = np.inf
STOPPED = "Stopped_By_Budget"  # the status of a solve cut short by the time limit or a signal
SLOW = "Stopped_Slow_Iterations"  # a watched solve whose iterations got too slow (see NLP.build's ``slow``)
SLOW_WINDOW = 3  # iterations the watch averages over
VIOLATED = 1e-6  # a constraint block violated by more than this at a solve's end is listed in Solution.violations
DEADLINE_SAFETY = 2.0  # a watched solve stops when less time is left than this many of its slowest recent iterations
KILL_GRACE = 2.0  # s an isolated solve gets to return its iterate after a stop, before it is killed
_BUDGET: ContextVar[Budget | None] = ContextVar("cr_opt_budget", default=None)
_IN_WORKER = [False]  # this process is a cr_opt.parallel worker: its problems are never isolated again


def in_worker(flag: bool | None = None) -> bool:
    """Whether this process is a ``cr_opt.parallel`` worker (set it with ``flag``)."""
    if flag is not None:
        _IN_WORKER[0] = bool(flag)
    return _IN_WORKER[0]


# f, g and the bound multipliers as IPOPT returns them (lam_x = z_U - z_L), not recomputed by CasADi: that
# needs its "nlp_grad" function, a reverse sweep of the whole problem at every nlpsol (on a 9k-variable joint
# problem 0.93 s of nlpsol's 0.93 s; 0.07 s without it)
NO_NLP_GRAD = {"no_nlp_grad": True, "calc_f": False, "calc_g": False, "calc_lam_x": False, "calc_lam_p": False}


class SolverKilled(SolverInterrupt):
    """An isolated solve that did not stop in time and was killed (its iterate is lost)."""


@contextmanager
def _filtered_stderr(drop: str) -> Iterator[None]:
    """C-level stderr goes through a temporary file while inside; afterwards its lines are passed on except
    those containing ``drop`` (CasADi warns "KeyboardInterruptException" on stderr when a signal aborts IPOPT,
    which is how a time limit or Ctrl-C stops a solve here: no news to the user)."""
    import tempfile

    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # no real stderr (e.g. captured): nothing to filter
        yield
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), fd)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, fd)
            os.close(saved)
            tmp.seek(0)
            text = tmp.read().decode(errors="replace")
            kept = "".join(line for line in text.splitlines(keepends=True) if drop not in line)
            if kept:
                sys.stderr.write(kept)
                sys.stderr.flush()


@contextmanager
def use_budget(budget: Budget | None) -> Iterator[None]:
    """Every problem built inside gets ``budget`` (so the stage builders need not pass it along)."""
    token = _BUDGET.set(budget)
    try:
        yield
    finally:
        _BUDGET.reset(token)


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

    def build(self, config: OptConfig, warm: bool = False, slow: float | None = None) -> Problem:
        """Make the IPOPT solver. ``warm``: the problem will get a primal-dual warm start (IPOPT's
        warm_start_init_point, with small bound pushes and a small initial barrier parameter). Under
        :func:`use_budget`, IPOPT stops at the budget's deadline and a signal aborts the solve. ``slow``
        (ms per iteration per 1000 variables): where IPOPT's last ``SLOW_WINDOW`` iterations took longer than
        that on average, it stops and the solve fails with the status ``SLOW``. Under a budget with a deadline,
        every problem is watched for the deadline as well (see :class:`_Watch`)."""
        t0 = time.perf_counter()
        budget = _BUDGET.get()
        x = ca.vertcat(*self._x)
        g = ca.vertcat(*self._g) if self._g else ca.SX(0, 1)
        opts = solver_options(config, warm)
        if budget is not None and np.isfinite(budget.remaining()):
            opts["ipopt.max_wall_time"] = max(budget.remaining(), 1e-3)
        exact = config.hessian(self.name) == "exact"
        if not exact:
            opts["ipopt.hessian_approximation"] = "limited-memory"
        opts.update(_derivatives(x, self.f, self._g, g, hessian=exact))
        opts.update(NO_NLP_GRAD)
        watch = None
        timed = budget is not None and math.isfinite(budget.deadline)
        if slow is not None or timed:
            watch = _Watch(None if slow is None else slow * 1e-6 * x.numel(), budget if timed else None)
            opts["iteration_callback"] = watch
        solver = ca.nlpsol(self.name, "ipopt", {"x": x, "f": self.f, "g": g}, opts)

        def cat(parts: list[np.ndarray]) -> np.ndarray:
            return np.concatenate(parts) if parts else np.zeros(0)

        prob = Problem(self.name, solver, dict(self.blocks), cat(self._x0), cat(self._lbx), cat(self._ubx),
                       cat(self._lbg), cat(self._ubg), dict(self.gblocks), budget=budget,
                       isolate_above=config.isolate_above)
        prob.lam_x0, prob.lam_g0 = np.zeros(len(prob.x0)), np.zeros(len(prob.lbg))
        prob.watch = watch
        prob.build_seconds = time.perf_counter() - min(t0, self._t0)
        return prob


class _Watch(ca.Callback):
    """IPOPT's iteration callback. It asks IPOPT to stop, and sets ``reason``:
    - "slow": its last SLOW_WINDOW iterations averaged more than ``limit`` seconds. A degenerate joint problem
      (its KKT regularisation at 1e14, MUMPS's workspace grown 256-fold) took 3.8 s an iteration where healthy
      ones of its size took under 0.1 s;
    - "deadline": less of ``budget`` is left than DEADLINE_SAFETY times its slowest recent iteration. IPOPT
      then returns its iterate and iteration count; a stop at the deadline itself (a signal inside IPOPT, or
      the isolated child killed inside a 70k-variable factorisation) loses both.
    It reads only the clock, so it takes none of IPOPT's vectors (every input is empty)."""

    def __init__(self, limit: float | None, budget: Budget | None):
        ca.Callback.__init__(self)
        self.limit, self.budget = limit, budget
        self.times: list[float] = []
        self.reason: str | None = None
        self.construct("watch", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity(0, 0)

    def reset(self) -> None:
        self.times.clear()
        self.reason = None

    def eval(self, arg):
        t = self.times
        t.append(self.budget.now() if self.budget is not None else time.perf_counter())
        if len(t) > SLOW_WINDOW:
            window = np.diff(t[-1 - SLOW_WINDOW:])
            if self.limit is not None and window.mean() > self.limit:
                self.reason = "slow"
            elif self.budget is not None and self.budget.deadline - t[-1] < DEADLINE_SAFETY * window.max():
                self.reason = "deadline"
        return [1 if self.reason else 0]


def solver_options(config: OptConfig, warm: bool = False) -> dict:
    """The nlpsol options of a problem (without its derivative functions and deadline): the config's, and for a
    primal-dual warm start IPOPT's warm_start_init_point with small bound pushes, a small initial mu and the
    ``warm_mu_min`` floor (unless the user's own ``ipopt: {mu_min: ...}``)."""
    opts = config.ipopt_options()
    if warm:
        opts.update({"ipopt.warm_start_init_point": "yes", "ipopt.warm_start_bound_push": 1e-6,
                     "ipopt.warm_start_slack_bound_push": 1e-6, "ipopt.warm_start_mult_bound_push": 1e-6,
                     "ipopt.mu_init": 1e-4})
        if config.warm_mu_min is not None and "mu_min" not in config.ipopt:
            opts["ipopt.mu_min"] = config.warm_mu_min
    return opts


def _derivatives(x: ca.SX, f, blocks: list[ca.SX], g: ca.SX, hessian: bool = True) -> dict[str, ca.Function]:
    """IPOPT's derivative functions (nlpsol's grad_f, jac_g and hess_lag options), built block by block.

    CasADi's own derivatives of the whole problem colour the full Jacobian and Hessian and sweep the whole
    expression graph once per colour. Here every constraint block is differentiated with respect to the
    variables it holds only, and the pieces are scattered into place (the Hessian's overlapping entries
    summed), so a sweep covers one block; the values are the same. ``g`` is the blocks stacked. Without
    ``hessian`` (IPOPT's limited-memory approximation) only the gradient and the Jacobian are built."""
    n = x.numel()
    f = ca.SX(f)  # a problem without an objective has f = 0
    if n == 0 or len(ca.symvar(x)) != n:  # x is distinct symbols by construction; if not, let casadi differentiate
        return {}
    p = ca.SX(0, 1)
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", sum(b.numel() for b in blocks))
    # each block's variables and their positions in x: x = arange(n) evaluated through them, one call
    syms = [ca.symvar(b) for b in blocks]
    Vs = [ca.vertcat(*v) for v in syms]
    pos = np.asarray(ca.Function("positions", [x], [ca.vertcat(*Vs) if Vs else ca.SX(0, 1)])(np.arange(n)),
                     float).ravel().astype(np.int64)
    bounds = np.cumsum([0] + [len(v) for v in syms])
    jac = []
    hvals: list[ca.SX] = []  # Hessian terms of the upper triangle, with their (row, col)
    hrows: list[np.ndarray] = []
    hcols: list[np.ndarray] = []

    def add_upper(H: ca.SX, cols: np.ndarray) -> None:
        rr, cc = (np.asarray(q, np.int64) for q in H.sparsity().get_triplet())
        a, b = cols[rr], cols[cc]
        keep = np.nonzero(a <= b)[0]
        if len(keep):
            hvals.append(H.nz[keep.tolist()])
            hrows.append(a[keep])
            hcols.append(b[keep])

    if hessian:
        add_upper(lam_f * ca.hessian(f, x)[0], np.arange(n))
    r = 0
    for q, b in enumerate(blocks):
        k = b.numel()
        if syms[q]:
            cols = pos[bounds[q]:bounds[q + 1]]
            V = Vs[q]
            P = ca.DM(ca.Sparsity.triplet(len(cols), n, list(range(len(cols))), cols.tolist()), 1.0)
            jac.append(ca.mtimes(ca.jacobian(b, V), P))
            if hessian:
                add_upper(ca.hessian(ca.dot(lam_g[r:r + k], b), V)[0], cols)
        else:
            jac.append(ca.SX(k, n))
        r += k
    J = ca.vertcat(*jac) if jac else ca.SX(0, n)
    out = {"grad_f": ca.Function("nlp_grad_f", [x, p], [f, ca.gradient(f, x)], ["x", "p"], ["f", "grad_f_x"]),
           "jac_g": ca.Function("nlp_jac_g", [x, p], [g, J], ["x", "p"], ["g", "jac_g_x"])}
    if not hessian:  # IPOPT's limited-memory approximation: no second derivatives
        return out
    # entries that several blocks share are summed by one sparse 0/1 matrix product
    keys = np.concatenate(hcols) * n + np.concatenate(hrows) if hvals else np.zeros(0, np.int64)
    unique, slot = np.unique(keys, return_inverse=True)  # column-major: the order of the nonzeros
    S = ca.DM(ca.Sparsity.triplet(len(unique), len(keys), slot.tolist(), list(range(len(keys)))), 1.0)
    sp = ca.Sparsity.triplet(n, n, (unique % n).tolist(), (unique // n).tolist())
    H = ca.SX(sp, ca.mtimes(S, ca.vertcat(*hvals))) if len(unique) else ca.SX(n, n)
    out["hess_lag"] = ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [H], ["x", "p", "lam_f", "lam_g"],
                                  ["triu_hess_gamma_x_x"])
    return out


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
    max_slack: float = 0.0  # the largest elastic slack (soft OBCA), set by the caller that checks it
    killed: bool = False  # an isolated solve killed after a stop: iterations unknown, values the warm start
    # a failed solve's constraint blocks violated beyond 1e-6 at the returned point -> the largest violation
    violations: dict[str, float] = field(repr=False, default_factory=dict)
    meta: dict = field(repr=False, default_factory=dict)  # the builder's notes on its problem (Problem.meta)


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
    budget: Budget | None = field(repr=False, default=None)
    isolate_above: int | None = None  # OptConfig.isolate_above
    watch: _Watch | None = field(repr=False, default=None)  # NLP.build's watch, kept alive
    meta: dict = field(repr=False, default_factory=dict)  # a stage builder's notes, passed on to each Solution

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

    def _run(self) -> tuple:
        """One IPOPT call: (x, f, g, lam_x, lam_g, return_status, success, iterations, the watch's reason)."""
        r = self.solver(x0=self.x0, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg, ubg=self.ubg,
                        lam_x0=self.lam_x0, lam_g0=self.lam_g0)
        stats = self.solver.stats()
        return (np.asarray(r["x"]).ravel(), float(r["f"]), np.asarray(r["g"]).ravel(), np.asarray(r["lam_x"]).ravel(),
                np.asarray(r["lam_g"]).ravel(), str(stats.get("return_status", "unknown")),
                bool(stats.get("success", False)), int(stats.get("iter_count", 0)),
                None if self.watch is None else self.watch.reason)

    def isolated(self) -> bool:
        """Whether this solve runs in a child process (see ``OptConfig.isolate_above``)."""
        b = self.budget
        return (b is not None and math.isfinite(b.deadline) and self.isolate_above is not None and not _IN_WORKER[0]
                and len(self.x0) > self.isolate_above and hasattr(os, "fork")
                and threading.current_thread() is threading.main_thread())

    def _run_in_child(self, budget: Budget) -> tuple:
        """``_run`` in a forked child. The child stops itself at the deadline or on SIGINT / SIGTERM (its own
        handlers, at IPOPT's next function evaluation); the parent forwards its own stop to the child, and
        kills it ``KILL_GRACE`` s later if it has not answered, inside a factorisation that no signal
        reaches. A killed child raises SolverInterrupt here: its iterate is lost, the warm start kept."""
        sys.stdout.flush()
        sys.stderr.flush()
        rfd, wfd = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: never returns
            code = 1
            try:
                os.close(rfd)
                try:  # the budget's own handlers (timers are not inherited; the parent's may differ)
                    with interrupt_on_signals(budget), budget.alarm(), budget.solver_call(), \
                            _filtered_stderr("KeyboardInterruptException"):
                        if budget.reason:  # a stop that came before the handlers could raise
                            raise SolverInterrupt(budget.reason)
                        out = ("ok", self._run())
                except (RuntimeError, SolverInterrupt) as e:
                    out = ("raised", (str(e), budget.interrupted))
                # the answer is written whole: a stop the parent forwards now (its deadline passed while IPOPT
                # finished) would otherwise kill the child mid-write, under the default SIGTERM action
                for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGALRM):
                    signal.signal(sig, signal.SIG_IGN)
                with os.fdopen(wfd, "wb") as pipe:
                    pickle.dump(out, pipe, protocol=pickle.HIGHEST_PROTOCOL)
                code = 0
            finally:
                os._exit(code)
        os.close(wfd)
        chunks: list[bytes] = []
        forwarded: float | None = None
        done = killed = False
        try:
            with os.fdopen(rfd, "rb", buffering=0) as pipe:
                while not done:
                    now = time.monotonic()
                    if budget.reason and forwarded is None:
                        os.kill(pid, signal.SIGTERM)  # stop at the next evaluation, with the iterate
                        forwarded = now
                    if forwarded is not None and now - forwarded > KILL_GRACE:
                        killed = True
                        break
                    if select.select([pipe], [], [], 0.1)[0]:
                        chunk = pipe.read(1 << 20)
                        done = not chunk
                        chunks.append(chunk)
        finally:
            if not done:  # killed, or an exception here (e.g. KeyboardInterrupt): no orphan left
                os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        if killed:
            raise SolverKilled(f"no answer {KILL_GRACE:g} s after the stop: killed")
        if not any(chunks):
            raise SolverInterrupt("the solver process ended without a result")
        try:
            kind, out = pickle.loads(b"".join(chunks))
        except (pickle.UnpicklingError, EOFError, ValueError, TypeError) as e:  # the child died mid-write
            raise SolverInterrupt(f"the solver process's answer is incomplete ({e})") if budget.reason \
                else RuntimeError(f"the solver process's answer is incomplete ({e})") from None
        if kind == "raised":
            message, signal_name = out
            # a signal only the child got stops the parent too; not the SIGTERM this parent forwarded itself
            # (at its deadline: that stop stays a timeout)
            if signal_name and not budget.interrupted and forwarded is None:
                budget.interrupt(signal_name)
            raise SolverInterrupt(message) if budget.reason else RuntimeError(message)
        return out

    def solve(self) -> Solution:
        """Run IPOPT from the initial point. A solve that the budget cuts short (its deadline, or a signal)
        has the status ``STOPPED`` and is not a success."""
        t0 = time.perf_counter()
        budget = self.budget
        killed = False
        if self.watch is not None:
            self.watch.reset()
        try:
            if budget is not None and budget.reason:
                raise SolverInterrupt(budget.reason)
            if budget is None:
                out = self._run()
            elif self.isolated():
                with budget.solver_call(raising=False):  # the parent forwards a stop and waits for the answer
                    out = self._run_in_child(budget)
            else:
                with budget.solver_call(), _filtered_stderr("KeyboardInterruptException"):
                    if budget.reason:  # a stop that came before the handler could raise
                        raise SolverInterrupt(budget.reason)
                    out = self._run()
            x, f, g, lx, lg, status, success, iters, stopped_by = out
            if budget is not None and (budget.reason or status == "Maximum_WallTime_Exceeded"):
                status, success = STOPPED, False
            elif status == "User_Requested_Stop" and stopped_by == "deadline":
                status, success = STOPPED, False
            elif status == "User_Requested_Stop" and stopped_by == "slow":
                status, success = SLOW, False
            gap = np.maximum(self.lbg - g, g - self.ubg)
            viol = float(np.max(gap, initial=0.0))
        except (RuntimeError, SolverInterrupt) as e:  # an evaluation error inside IPOPT, or a stop
            killed = isinstance(e, SolverKilled)
            status = STOPPED if budget is not None and budget.reason else f"error: {e}"[:200]
            success, iters, x = False, 0, self.x0.copy()
            lx, lg = np.zeros(len(self.x0)), np.zeros(len(self.lbg))
            f, viol = float("nan"), float("inf")
        secs = time.perf_counter() - t0
        lam_x = {k: lx[s:s + sh[0] * sh[1]].reshape(sh, order="F") for k, (s, sh) in self.blocks.items()}
        lam_g = {k: lg[s:s + n] for k, (s, n) in self.gblocks.items()}
        violations = {}
        if not success and not killed and np.isfinite(viol) and viol > VIOLATED:  # only failed solves are described
            for k, (s, n) in self.gblocks.items():
                worst = float(np.max(gap[s:s + n], initial=0.0))
                if worst > VIOLATED:
                    violations[k] = worst
        return Solution(self.name, status, success, iters, secs, f, self.unpack(x), x, viol,
                        self.build_seconds, self.size, lam_x, lam_g, killed=killed, violations=violations,
                        meta=self.meta)
