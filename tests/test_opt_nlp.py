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


def test_a_problem_without_objective_solves():
    p = NLP("feasibility")
    a = p.var("a", 2, lb=-5.0, ub=5.0, init=1.0)
    p.subject_to(a[0] ** 2 + a[1] ** 2, 1.0, 1.0)
    p.subject_to(a[0] - a[1])
    sol = p.build(OptConfig()).solve()
    assert sol.success, sol.status
    np.testing.assert_allclose(sol.values["a"].ravel(), [np.sqrt(0.5)] * 2, atol=1e-6)


@pytest.mark.parametrize("fixture", ["opt_2v_conflict.json"])
def test_block_derivatives_on_every_stage_of_a_two_car_solve(fixture, monkeypatch):
    seen: dict[str, tuple] = {}
    real = ca.nlpsol

    def spy(name, plugin, problem, opts):
        seen.setdefault(name.split("_")[0], (problem["x"], problem["f"], problem["g"], opts))
        return real(name, plugin, problem, opts)

    monkeypatch.setattr(nlp_mod.ca, "nlpsol", spy)
    res = solve(load_strategies(DATA / fixture), OptConfig(degree=3, elements_per_step=2))
    assert res.status == "solved"
    assert {"guided", "hobca", "obca", "joint"} <= set(seen)
    rng = np.random.default_rng(1)
    for name, (x, f, g, opts) in seen.items():
        assert "hess_lag" in opts, name
        _assert_same(x, f, g, opts, rng, trials=2)
