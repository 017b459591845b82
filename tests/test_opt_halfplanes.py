"""Half-plane static blocks (``static_form: halfplane | halfplane_fixed``): the geometry they rest on, and
joint solves with them."""

import re

import casadi as ca
import numpy as np
import pytest
from opt_helpers import DATA, exact_distance

from cr_opt.config import OptConfig
from cr_opt.geometry import polygon_distances, separating_normals
from cr_opt.polytopes import body_vertices
from cr_opt.solve import solve
from cr_opt.stages.halfplanes import add_static_halfplanes, halfplane_rows, support_cone
from cr_opt.stages.nlp import NLP
from cr_opt.strategies import load_strategies


def _box(cx, cy, w, h, a):
    c, s = np.cos(a), np.sin(a)
    L = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
    return np.stack([cx + c * L[:, 0] - s * L[:, 1], cy + s * L[:, 0] + c * L[:, 1]], -1)


def _random_boxes(rng, n):
    return np.array([_box(*rng.uniform(-3, 3, 2), *rng.uniform(0.5, 4, 2), rng.uniform(-3, 3)) for _ in range(n)])


def _gap(n, P, Q):
    return np.einsum("nd,njd->nj", n, P).min(-1) - np.einsum("nd,njd->nj", n, Q).max(-1)


def test_separating_normals_attain_the_signed_distance_and_no_direction_does_better():
    rng = np.random.default_rng(3)
    P, Q = _random_boxes(rng, 400), _random_boxes(rng, 400)
    n = separating_normals(P, Q)
    d = polygon_distances(P, Q)
    assert 0.2 < (d > 0).mean() < 0.8  # both disjoint and overlapping pairs
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert np.allclose(_gap(n, P, Q), d, atol=1e-9)
    ang = np.linspace(0, 2 * np.pi, 3600, endpoint=False)
    D = np.stack([np.cos(ang), np.sin(ang)], -1)
    best = (np.einsum("ad,njd->naj", D, P).min(-1) - np.einsum("ad,njd->naj", D, Q).max(-1)).max(1)
    assert np.all(best <= d + 1e-9) and np.all(best >= d - 5e-3)


@pytest.mark.parametrize("seed", range(4))
def test_the_support_cone_is_where_the_supporting_vertices_bound_the_obstacle(seed):
    rng = np.random.default_rng(seed)
    W = _box(*rng.uniform(-2, 2, 2), *rng.uniform(0.5, 3, 2), rng.uniform(-3, 3))
    e = np.roll(W, -1, 0) - W
    faces = np.arctan2(-e[:, 0], e[:, 1])  # the outward edge normals: a face supports there
    for a in [*rng.uniform(-np.pi, np.pi, 20), *faces]:
        n = np.array([np.cos(a), np.sin(a)])
        sup, lo, hi = support_cone(W, n)
        assert lo <= a + 1e-12 and hi >= a - 1e-12 and hi - lo < np.pi + 1e-9
        for t in np.linspace(lo, hi, 50):
            pr = W @ [np.cos(t), np.sin(t)]
            assert pr[sup].max() >= pr.max() - 1e-9  # exact inside the cone
        for t in (lo - 0.05, hi + 0.05):  # and no wider than it must be
            pr = W @ [np.cos(t), np.sin(t)]
            assert pr[sup].max() < pr.max() - 1e-6


@pytest.mark.parametrize("form", ["halfplane", "halfplane_fixed"])
def test_a_halfplane_block_keeps_the_body_clear_of_the_obstacle(form):
    """A car pose pulled into an obstacle by its objective stops d_min away, not inside."""
    sc = load_strategies(DATA / "opt_1v_backout.json").scenario
    O = np.asarray(sc.obstacles[0], float)
    c = O.mean(axis=0)
    start = np.array([c[0], O[:, 1].max() + sc.vehicle.width / 2 + 2.0])  # 2 m above it, heading along it
    Z0 = np.array([[start[0]], [start[1]], [0.0]])
    pts = {(0, 0): [0.0]}
    rows = halfplane_rows(sc, Z0, pts, degree=1, turn=form == "halfplane")
    nlp = NLP("t")
    z = nlp.var("z", 3, 1, -np.inf, np.inf, Z0)
    add_static_halfplanes(nlp, "", lambda us: z, sc, pts, 0.05, rows)
    nlp.minimize(ca.sumsqr(z[:2] - ca.DM(c)))  # the obstacle's centre
    sol = nlp.build(OptConfig()).solve()
    assert sol.success
    x, y, psi = np.asarray(sol.values["z"]).ravel()
    d = exact_distance(body_vertices(sc.vehicle, x, y, psi)[0], O)
    assert d == pytest.approx(0.05, abs=2e-3)
    assert y < start[1] - 1.5  # it did move towards it


@pytest.mark.parametrize("form", ["halfplane", "halfplane_fixed"])
def test_two_cars_solve_and_verify_with_halfplane_blocks(form):
    s = load_strategies(DATA / "opt_2v_conflict.json")
    base = dict(degree=3, elements_per_step=2)
    ref = solve(s, OptConfig(**base, static_form="obca"))
    r = solve(s, OptConfig(**base, static_form=form, halfplane_corners=None))
    assert r.status == "solved" and r.verification["passed"], r.verification
    joint = [st for st in r.stages if st.name == "joint"]
    ref_joint = [st for st in ref.stages if st.name == "joint"]
    assert joint[0].extra["variables"] < ref_joint[0].extra["variables"]  # no static duals
    if form == "halfplane":  # exact inside the cones: the same optimum, within IPOPT's tolerance
        assert sum(r.step_times) == pytest.approx(sum(ref.step_times), rel=0.03)


def test_a_failed_refit_round_keeps_the_clean_round_before_it(monkeypatch):
    import cr_opt.solve as S

    s = load_strategies(DATA / "opt_2v_conflict.json")
    calls = []
    real = S.build_joint

    def build(*a, **k):  # every joint round after the first fails, with NaN for its values
        prob = real(*a, **k)
        calls.append(1)
        if len(calls) > 1:
            solve_ = prob.solve

            def failing():
                sol = solve_()
                sol.success, sol.status = False, "Infeasible_Problem_Detected"
                sol.values = {key: np.full_like(np.asarray(v, float), np.nan) for key, v in sol.values.items()}
                return sol

            prob.solve = failing
        return prob

    monkeypatch.setattr(S, "build_joint", build)
    lines: list[str] = []
    r = solve(s, OptConfig(degree=3, elements_per_step=2, static_form="halfplane_fixed", halfplane_refits=1),
              progress=lines.append)
    joint = [st for st in r.stages if st.name == "joint"]
    assert len(joint) == 2 and joint[0].success and not joint[1].success
    assert r.status == "solved" and r.stage == "joint" and r.verification["passed"]
    assert any("keeping the clean round before it" in m for m in lines)
    assert "last_iterate" not in joint[1].extra  # a NaN iterate is not described


def _halfplanes_failing(real, starts: list | None = None):
    """``build_joint`` whose half-plane problems all end infeasible; ``starts`` gets (form, the warm start's Z,
    joint_slow_iteration) of every problem built."""

    def build(scenario, guides, config, static_points, pair_points, init, *a, **k):
        if starts is not None:
            starts.append((config.static_form, {i: z.copy() for i, z in init.Z.items()}, config.joint_slow_iteration))
        prob = real(scenario, guides, config, static_points, pair_points, init, *a, **k)
        if config.static_form != "obca":
            solve_ = prob.solve

            def failing():
                sol = solve_()
                sol.success, sol.status = False, "Infeasible_Problem_Detected"
                return sol

            prob.solve = failing
        return prob

    return build


def test_a_joint_stage_that_fails_with_halfplanes_is_solved_again_with_the_fallback_form(monkeypatch):
    import cr_opt.solve as S

    s = load_strategies(DATA / "opt_2v_conflict.json")
    monkeypatch.setattr(S, "build_joint", _halfplanes_failing(S.build_joint))  # every half-plane problem fails
    base = dict(degree=3, elements_per_step=2, static_form="halfplane_fixed")
    lines: list[str] = []
    r = solve(s, OptConfig(**base, static_fallback="obca"), progress=lines.append)
    joint = [st for st in r.stages if st.name == "joint"]
    assert [st.extra["static_form"] for st in joint][:2] == ["halfplane_fixed", "obca"]
    assert not joint[0].success and joint[1].success
    assert not any(st.name == "seq" for st in r.stages)  # the fallback came before the sequential retry
    assert r.status == "solved" and r.stage == "joint" and r.verification["passed"]
    assert any("again with obca blocks from the same start" in m for m in lines)

    r = solve(s, OptConfig(**base, static_fallback=None))  # no fallback: the sequential retry, half-planes
    joint = [st for st in r.stages if st.name == "joint"]
    assert all(st.extra["static_form"] == "halfplane_fixed" and not st.success for st in joint)
    assert any(st.name == "seq" for st in r.stages)
    assert r.stage != "joint"  # no joint round converged: the result is the sequential stage's, or older
    # the result says where the last failed joint solve broke down (its iterate converged: only a tiny residual)
    assert r.status == "failed:joint"
    assert [w for w in r.warnings if w.startswith("the joint stage's last failed solve ended "
                                                  "Infeasible_Problem_Detected with halfplane_fixed blocks")]


def test_fallback_forms_are_tried_in_turn_each_from_the_same_start(monkeypatch):
    import cr_opt.solve as S

    s = load_strategies(DATA / "opt_2v_conflict.json")
    starts = []  # both half-plane forms fail
    monkeypatch.setattr(S, "build_joint", _halfplanes_failing(S.build_joint, starts))
    lines: list[str] = []
    cfg = OptConfig(degree=3, elements_per_step=2, static_form="halfplane_fixed", workers=1,  # `starts` is here
                    static_fallback=["halfplane", "obca"], joint_slow_iteration=100.0)
    r = solve(s, cfg, progress=lines.append)
    joint = [st for st in r.stages if st.name == "joint"]
    assert [st.extra["static_form"] for st in joint] == ["halfplane_fixed", "halfplane", "obca"]
    assert not joint[0].success and not joint[1].success and joint[2].success
    assert r.status == "solved" and r.stage == "joint" and r.verification["passed"]
    assert any(re.search("with halfplane_fixed blocks; (solving|solved beside it) again with halfplane blocks", m)
               for m in lines)
    assert any(re.search("with halfplane blocks; (solving|solved beside it) again with obca blocks", m) for m in lines)
    # every form starts from the same trajectories; all but the last are watched
    for _, Z, _ in starts[1:]:
        assert all(np.array_equal(Z[i], starts[0][1][i]) for i in Z)
    assert [w for _, _, w in starts] == [100.0, 100.0, None]


def test_the_fallback_form_is_validated():
    from cr_opt.config import OptConfigError

    with pytest.raises(OptConfigError, match="static_fallback"):
        OptConfig(static_fallback="halfplanes").validate()
    OptConfig(static_fallback="obca").validate()
    for bad in ([], ["halfplane", "obcaa"], [1]):
        with pytest.raises(OptConfigError, match="static_fallback"):
            OptConfig(static_fallback=bad).validate()
    cfg = OptConfig(static_form="halfplane_fixed", static_fallback=("halfplane", "halfplane_fixed", "obca"))
    cfg.validate()
    assert cfg.joint_forms() == ["halfplane_fixed", "halfplane", "obca"]
    assert OptConfig(static_form="obca", static_fallback="obca").joint_forms() == ["obca"]
    assert OptConfig(static_fallback=None).joint_forms() == ["halfplane_fixed"]


def test_a_watched_halfplane_joint_solve_that_is_too_slow_hands_over_to_the_fallback():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(degree=3, elements_per_step=2, static_form="halfplane_fixed", static_fallback="obca",
                           joint_slow_iteration=1e-9))  # every watched iteration is too slow
    joint = [st for st in r.stages if st.name == "joint"]
    assert joint[0].status == "Stopped_Slow_Iterations" and joint[0].extra["static_form"] == "halfplane_fixed"
    assert all(st.extra["static_form"] == "obca" for st in joint[1:]) and joint[1].success  # not watched
    assert r.status == "solved" and r.verification["passed"]


def test_a_form_with_a_fallback_hands_over_after_joint_handover_iter_iterations():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    base = dict(degree=3, elements_per_step=2, static_form="halfplane_fixed", joint_handover_iter=3)
    r = solve(s, OptConfig(**base, static_fallback="halfplane"))
    joint = [st for st in r.stages if st.name == "joint"]
    assert joint[0].extra["static_form"] == "halfplane_fixed"
    assert joint[0].status == "Maximum_Iterations_Exceeded" and joint[0].iterations == 3
    later = [st for st in joint if st.extra["static_form"] == "halfplane"]
    assert later and later[0].iterations > 3  # the last form is not capped
    assert r.status == "solved" and r.verification["passed"]
    r = solve(s, OptConfig(**base, static_fallback=["halfplane", "obca"]))  # a middle form is not capped
    joint = [st for st in r.stages if st.name == "joint"]
    assert [st.extra["static_form"] for st in joint][:2] == ["halfplane_fixed", "halfplane"]
    assert joint[0].iterations == 3 and joint[1].success and joint[1].iterations > 3
    assert "obca" not in [st.extra["static_form"] for st in joint] and r.status == "solved"
    r = solve(s, OptConfig(**base, static_fallback=None))  # no fallback: the only form is not capped
    joint = [st for st in r.stages if st.name == "joint"]
    assert joint[0].success and joint[0].iterations > 3 and r.status == "solved"
