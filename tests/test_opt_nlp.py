"""The NLP builder's block-by-block derivatives equal CasADi's own, on a hand-made problem and on every
problem of a real two-car solve (joint stage included)."""

import casadi as ca
import numpy as np
import pytest
from opt_helpers import DATA

from cr_opt.config import OptConfig
from cr_opt.solve import solve
from cr_opt.stages import nlp as nlp_mod
from cr_opt.stages.nlp import NLP
from cr_opt.strategies import load_strategies


def _reference(x: ca.SX, f, g: ca.SX) -> tuple[ca.Function, ca.Function, ca.Function]:
    lam_f, lam_g = ca.SX.sym("lf"), ca.SX.sym("lg", g.numel())
    H = ca.triu(ca.hessian(lam_f * f + ca.dot(lam_g, g), x)[0])
    return (ca.Function("gf", [x], [ca.gradient(f, x)]), ca.Function("jg", [x], [ca.jacobian(g, x)]),
            ca.Function("hl", [x, lam_f, lam_g], [H]))


def _assert_same(x: ca.SX, f, g: ca.SX, opts: dict, rng: np.random.Generator, trials: int = 3) -> None:
    gf, jg, hl = _reference(x, f, g)
    n, m = x.numel(), g.numel()
    for _ in range(trials):
        xv, lf, lg = rng.normal(size=n), rng.normal(), rng.normal(size=m)
        np.testing.assert_allclose(np.asarray(opts["grad_f"](xv, [])[1]).ravel(), np.asarray(gf(xv)).ravel(),
                                   rtol=1e-9, atol=1e-9)
        ours = ca.DM(opts["jac_g"](xv, [])[1])
        np.testing.assert_allclose(ours.full(), ca.DM(jg(xv)).full(), rtol=1e-9, atol=1e-9)
        Ho = ca.DM(opts["hess_lag"](xv, [], lf, lg))
        np.testing.assert_allclose(Ho.full(), ca.DM(hl(xv, lf, lg)).full(), rtol=1e-9, atol=1e-8)
        assert ca.triu(Ho).nnz() == Ho.nnz()  # the upper triangle only, as IPOPT expects


def test_block_derivatives_on_a_hand_made_problem():
    p = NLP("t")
    a = p.var("a", 3)
    b = p.var("b", 2, 2)
    c = p.var("c", 1)
    p.subject_to(a[0] * b[1, 1] + ca.sin(a[1]) * c, name="mix")  # shares a, b and c with the others
    p.subject_to(ca.vertcat(b[0, 0] ** 3 - a[2], a[0] * a[0] * b[1, 0]), name="two")
    p.subject_to(ca.SX(2.0), name="const")  # a block with no variables at all
    p.minimize(ca.sumsqr(a) * c + ca.exp(b[0, 1]) + a[2] * b[1, 1] ** 2)
    x, g = ca.vertcat(*p._x), ca.vertcat(*p._g)
    opts = nlp_mod._derivatives(x, p.f, p._g, g)
    assert set(opts) == {"grad_f", "jac_g", "hess_lag"}
    _assert_same(x, p.f, g, opts, np.random.default_rng(0))


def test_the_solution_and_multipliers_ipopt_returns_equal_casadis_recomputed_ones():
    # a convex problem. The builder skips CasADi's nlp_grad (a reverse sweep of the whole problem at every
    # build): f, g and lam_x are IPOPT's. At a solution with active bounds and constraints they must equal
    # the values CasADi computes from the gradient of the Lagrangian.
    p = NLP("kkt")
    a = p.var("a", 3, lb=[-1.0, 0.5, -2.0], ub=[1.0, 3.0, 0.2], init=0.3)
    p.subject_to(a[0] + a[1] + a[2], 1.5, 1.5, name="sum")
    p.subject_to(a[0] ** 2 + a[1] ** 2, -np.inf, 1.0, name="disc")
    p.minimize((a[0] - 2.0) ** 2 + (a[1] + 1.0) ** 2 + ca.exp(a[2]))
    prob = p.build(OptConfig())
    assert prob.solver.name() == "kkt"
    sol = prob.solve()
    assert sol.success, sol.status
    x, g = ca.vertcat(*p._x), ca.vertcat(*p._g)
    ref = ca.nlpsol("ref", "ipopt", {"x": x, "f": p.f, "g": g}, nlp_mod.solver_options(OptConfig()))
    r = ref(x0=0.3, lbx=prob.lbx, ubx=prob.ubx, lbg=prob.lbg, ubg=prob.ubg)
    np.testing.assert_allclose(sol.x, np.asarray(r["x"]).ravel(), atol=1e-6)
    np.testing.assert_allclose(sol.objective, float(r["f"]), atol=1e-6)
    np.testing.assert_allclose(sol.lam_x["a"].ravel(), np.asarray(r["lam_x"]).ravel(), atol=1e-5)
    np.testing.assert_allclose(np.concatenate([sol.lam_g["sum"], sol.lam_g["disc"]]).ravel(),
                               np.asarray(r["lam_g"]).ravel(), atol=1e-5)
    assert np.max(np.abs(sol.lam_x["a"])) > 1e-2  # some bound is active, so lam_x is not trivially zero


def test_a_problem_without_objective_solves():
    p = NLP("feasibility")
    a = p.var("a", 2, lb=-5.0, ub=5.0, init=1.0)
    p.subject_to(a[0] ** 2 + a[1] ** 2, 1.0, 1.0)
    p.subject_to(a[0] - a[1])
    sol = p.build(OptConfig()).solve()
    assert sol.success, sol.status
    np.testing.assert_allclose(sol.values["a"].ravel(), [np.sqrt(0.5)] * 2, atol=1e-6)


def _ipopt_options(monkeypatch, config: OptConfig, warm: bool) -> dict:
    seen = {}
    real = nlp_mod.ca.nlpsol

    def spy(name, plugin, problem, opts):
        seen.update(opts)
        return real(name, plugin, problem, opts)

    monkeypatch.setattr(nlp_mod.ca, "nlpsol", spy)
    p = NLP("t")
    a = p.var("a", 2, lb=-5.0, ub=5.0, init=1.0)
    p.subject_to(a[0] ** 2 + a[1] ** 2, 1.0, 1.0)
    p.minimize(a[0])
    p.build(config, warm=warm)
    return seen


def test_only_warm_started_problems_get_the_mu_floor(monkeypatch):
    assert "ipopt.mu_min" not in _ipopt_options(monkeypatch, OptConfig(), warm=False)
    assert _ipopt_options(monkeypatch, OptConfig(), warm=True)["ipopt.mu_min"] == 1e-6
    assert "ipopt.mu_min" not in _ipopt_options(monkeypatch, OptConfig(warm_mu_min=None), warm=True)
    mine = OptConfig(ipopt={"mu_min": 1e-9})  # the user's own IPOPT option wins
    assert _ipopt_options(monkeypatch, mine, warm=True)["ipopt.mu_min"] == 1e-9


@pytest.mark.parametrize("fixture", ["opt_2v_conflict.json"])
def test_block_derivatives_on_every_stage_of_a_two_car_solve(fixture, monkeypatch):
    seen: dict[str, tuple] = {}
    real = ca.nlpsol

    def spy(name, plugin, problem, opts):
        seen.setdefault(name.split("_")[0], (problem["x"], problem["f"], problem["g"], opts))
        return real(name, plugin, problem, opts)

    monkeypatch.setattr(nlp_mod.ca, "nlpsol", spy)
    # one process: the spy records the nlpsol calls made here (workers would make them in forked copies)
    res = solve(load_strategies(DATA / fixture), OptConfig(degree=3, elements_per_step=2, workers=1))
    assert res.status == "solved"
    assert {"guided", "hobca", "obca", "joint"} <= set(seen)
    rng = np.random.default_rng(1)
    for name, (x, f, g, opts) in seen.items():
        assert "hess_lag" in opts, name
        _assert_same(x, f, g, opts, rng, trials=2)


def test_a_limited_memory_hessian_in_the_joint_stage_only(monkeypatch):
    # joint_hessian: IPOPT's L-BFGS there (no second derivatives built), exact elsewhere
    seen: dict[str, dict] = {}
    real = ca.nlpsol

    def spy(name, plugin, problem, opts):
        seen.setdefault(name if name in ("joint", "joint_dual") else name.split("_")[0], opts)
        return real(name, plugin, problem, opts)

    monkeypatch.setattr(nlp_mod.ca, "nlpsol", spy)
    cfg = OptConfig(degree=3, elements_per_step=2, joint_hessian="limited-memory", workers=1)  # the spy is here
    res = solve(load_strategies(DATA / "opt_2v_conflict.json"), cfg)
    assert res.status == "solved" and res.verified, res.verification["problems"]
    assert seen["joint"]["ipopt.hessian_approximation"] == "limited-memory" and "hess_lag" not in seen["joint"]
    for name in ("guided", "hobca", "obca", "joint_dual"):
        assert "ipopt.hessian_approximation" not in seen[name] and "hess_lag" in seen[name], name
    exact = solve(load_strategies(DATA / "opt_2v_conflict.json"), OptConfig(degree=3, elements_per_step=2))
    assert exact.verified and sum(res.step_times) == pytest.approx(sum(exact.step_times), rel=0.05)
    with pytest.raises(ValueError, match="joint_hessian"):
        OptConfig(joint_hessian="bfgs")


def _rosenbrock_chain(n: int = 40) -> NLP:
    p = NLP("chain")
    a = p.var("a", n, lb=-5.0, ub=5.0, init=-1.0)
    p.subject_to(a[0] + a[-1], -10.0, 10.0, name="ends")
    p.minimize(sum(100 * (a[k + 1] - a[k] ** 2) ** 2 + (1 - a[k]) ** 2 for k in range(n - 1)))
    return p


def test_an_isolated_solve_returns_what_the_in_process_solve_returns():
    from cr_opt.budget import Budget

    plain = _rosenbrock_chain().build(OptConfig()).solve()
    with nlp_mod.use_budget(Budget(60.0)):
        prob = _rosenbrock_chain().build(OptConfig(isolate_above=0))
    assert prob.isolated()
    iso = prob.solve()
    assert plain.success and iso.success, (plain.status, iso.status)
    assert (iso.status, iso.iterations) == (plain.status, plain.iterations)
    np.testing.assert_array_equal(iso.values["a"], plain.values["a"])
    np.testing.assert_array_equal(iso.lam_g["ends"], plain.lam_g["ends"])
    with nlp_mod.use_budget(Budget(60.0)):  # at or under the threshold, or without a deadline: in-process
        assert not _rosenbrock_chain().build(OptConfig()).isolated()
    with nlp_mod.use_budget(Budget(None)):
        assert not _rosenbrock_chain().build(OptConfig(isolate_above=0)).isolated()


def test_an_isolated_solve_deaf_to_signals_is_killed_just_after_the_time_limit(monkeypatch):
    """A MUMPS factorisation lets no signal through; here the child blocks them and sleeps instead."""
    import signal
    import time

    from cr_opt.budget import Budget

    def deaf(self):
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM, signal.SIGINT, signal.SIGTERM})
        time.sleep(60)

    budget = Budget(1.0)
    with nlp_mod.use_budget(budget):
        prob = _rosenbrock_chain().build(OptConfig(isolate_above=0))
    monkeypatch.setattr(nlp_mod.Problem, "_run", deaf)
    t0 = time.monotonic()
    sol = prob.solve()
    waited = time.monotonic() - t0
    assert sol.status == nlp_mod.STOPPED and not sol.success and sol.killed
    assert waited < 1.0 + nlp_mod.KILL_GRACE + 1.0, waited
    np.testing.assert_array_equal(sol.values["a"].ravel(), -1.0)  # the warm start is what it keeps


def test_the_stop_the_parent_forwards_at_its_deadline_stays_a_timeout(monkeypatch):
    """At the deadline the parent sends the child SIGTERM; a child that hears that before its own alarm
    reports the signal, and the solve read "interrupted:joint" on a generated lot although nobody had
    signalled it. The stop is the parent's own: the budget's reason stays the timeout."""
    import signal
    import time

    from cr_opt.budget import Budget

    def deaf_to_its_alarm(self):  # its own SIGALRM blocked: only the parent's SIGTERM can stop it
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGALRM})
        while True:
            time.sleep(0.01)

    budget = Budget(1.0)
    with nlp_mod.use_budget(budget):
        prob = _rosenbrock_chain().build(OptConfig(isolate_above=0))
    monkeypatch.setattr(nlp_mod.Problem, "_run", deaf_to_its_alarm)
    sol = prob.solve()
    assert sol.status == nlp_mod.STOPPED and not sol.killed
    assert budget.interrupted is None and budget.reason == "timeout"


def test_an_isolated_solve_that_hears_signals_stops_at_the_limit_and_its_errors_stay_errors(monkeypatch):
    """A child that hears signals stops itself at the deadline, well before it would be killed; an error
    inside the child's solve is an error status, not a stop."""
    import time

    from cr_opt.budget import Budget

    def listening(self):  # a long solve that checks signals, as IPOPT does at each function evaluation
        while True:
            time.sleep(0.01)

    with nlp_mod.use_budget(Budget(1.0)):
        prob = _rosenbrock_chain().build(OptConfig(isolate_above=0))
    monkeypatch.setattr(nlp_mod.Problem, "_run", listening)
    t0 = time.monotonic()
    sol = prob.solve()
    assert sol.status == nlp_mod.STOPPED and time.monotonic() - t0 < 1.0 + nlp_mod.KILL_GRACE / 2
    assert not sol.killed

    def broken(self):
        raise RuntimeError("Error in Function::call for 'nlp_hess_l'")

    with nlp_mod.use_budget(Budget(60.0)):
        prob = _rosenbrock_chain().build(OptConfig(isolate_above=0))
    monkeypatch.setattr(nlp_mod.Problem, "_run", broken)
    sol = prob.solve()
    assert sol.status.startswith("error: ") and "nlp_hess_l" in sol.status and not sol.success


def test_an_isolated_answer_survives_a_stop_that_comes_while_it_is_written(monkeypatch):
    """The deadline may pass just as IPOPT finishes: the parent forwards SIGTERM while the child writes its
    answer. The answer still arrives whole (before: the child died mid-write and the parent raised an
    UnpicklingError, which ended a whole benchmark); an answer that does arrive broken is an error status."""
    import os
    import pickle
    import signal

    from cr_opt.budget import Budget

    real_dump = pickle.dump

    def stopped_while_writing(obj, f, protocol=None):
        os.kill(os.getpid(), signal.SIGTERM)  # what the parent does once its deadline passes
        os.kill(os.getpid(), signal.SIGINT)
        real_dump(obj, f, protocol=protocol)

    plain = _rosenbrock_chain().build(OptConfig()).solve()
    with nlp_mod.use_budget(Budget(60.0)):
        prob = _rosenbrock_chain().build(OptConfig(isolate_above=0))
    monkeypatch.setattr(nlp_mod.pickle, "dump", stopped_while_writing)
    sol = prob.solve()
    assert sol.success and sol.iterations == plain.iterations, sol.status

    def truncated(obj, f, protocol=None):
        f.write(pickle.dumps(obj, protocol=protocol)[:40])

    monkeypatch.setattr(nlp_mod.pickle, "dump", truncated)
    with nlp_mod.use_budget(Budget(60.0)):
        sol = _rosenbrock_chain().build(OptConfig(isolate_above=0)).solve()
    assert sol.status.startswith("error: ") and "incomplete" in sol.status and not sol.success


def test_a_watched_solve_stops_when_its_iterations_are_too_slow_in_process_and_isolated():
    from cr_opt.budget import Budget

    plain = _rosenbrock_chain().build(OptConfig()).solve()
    assert plain.success and plain.iterations > 10
    fast = _rosenbrock_chain().build(OptConfig(), slow=1e6).solve()  # far above what it takes: no stop
    assert (fast.status, fast.iterations) == (plain.status, plain.iterations)
    slow = _rosenbrock_chain().build(OptConfig(), slow=1e-9).solve()  # any iteration is too slow
    assert slow.status == nlp_mod.SLOW and not slow.success
    assert slow.iterations == nlp_mod.SLOW_WINDOW  # stopped as soon as the window is full
    with nlp_mod.use_budget(Budget(60.0)):
        prob = _rosenbrock_chain().build(OptConfig(isolate_above=0), slow=1e-9)
    assert prob.isolated()
    iso = prob.solve()
    assert (iso.status, iso.iterations) == (slow.status, slow.iterations)


@pytest.mark.parametrize("isolate_above", [None, 0])
def test_a_solve_that_would_overrun_its_deadline_stops_before_it_with_its_iterate(isolate_above):
    """The budget's clock here moves 1 s at every reading in IPOPT's process (in an isolated solve the parent's
    stays put, so only the child's watch can stop it). With less left than DEADLINE_SAFETY iterations, IPOPT is
    asked to stop: the iterate and the iteration count come back, nothing is killed."""
    import itertools
    import os

    from cr_opt.budget import Budget

    plain = _rosenbrock_chain().build(OptConfig()).solve()
    parent, ticks = os.getpid(), itertools.count()

    def clock() -> float:
        return float(next(ticks)) if isolate_above is None or os.getpid() != parent else 0.0

    budget = Budget(30.0, clock=clock)
    with nlp_mod.use_budget(budget):
        prob = _rosenbrock_chain().build(OptConfig(isolate_above=isolate_above))
    assert prob.isolated() == (isolate_above == 0)
    sol = prob.solve()
    assert sol.status == nlp_mod.STOPPED and not sol.success and not sol.killed
    assert nlp_mod.SLOW_WINDOW < sol.iterations < 30 < plain.iterations
    assert not np.allclose(sol.values["a"], -1.0)  # the iterate, not the start
    assert np.isfinite(sol.objective) and sol.objective < 39 * 4  # f at the start (every a = -1): 39 terms of 4
