"""End-to-end ``cr_opt.solve`` on small hand-written strategies (coarse collocation to stay fast)."""

import math
import sys
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
from opt_helpers import DATA, assert_on_the_strategy, exact_distance
from scipy.integrate import solve_ivp

from cr_opt.config import OptConfig
from cr_opt.model import bicycle_np
from cr_opt.polytopes import body_vertices
from cr_opt.solve import solve
from cr_opt.strategies import load_strategies

CFG = dict(degree=3, elements_per_step=2, step_time="shared")  # the paper's one Ts; per-step below
# one process: a test whose hooks record calls, or whose fake clock moves, sees only what runs in it (workers
# would run the cars and the joint forms in forked copies; tests/test_parallel_solve.py compares the two)
SEQ = dict(workers=1)


def _clearance_static(scenario, tr, stride=1):
    P = body_vertices(scenario.vehicle, tr.x[::stride], tr.y[::stride], tr.psi[::stride])
    return min(exact_distance(p, np.asarray(o, float)) for p in P for o in scenario.obstacles)


def _clearance_pair(scenario, a, b):
    """Car-car distance on a's time grid; b held at its last pose after its end (stay) or gone (leave)."""
    stay_b = next(v for v in scenario.vehicles if v.id == b.id).on_arrival == "stay"
    t = a.t if stay_b else a.t[a.t <= b.t[-1] + 1e-9]
    Pa = body_vertices(scenario.vehicle, np.interp(t, a.t, a.x), np.interp(t, a.t, a.y), np.interp(t, a.t, a.psi))
    Pb = body_vertices(scenario.vehicle, np.interp(t, b.t, b.x), np.interp(t, b.t, b.y), np.interp(t, b.t, b.psi))
    return min(exact_distance(p, q) for p, q in zip(Pa, Pb, strict=True))


def _drift(tr, wb, period):
    """Integrate the inputs (held per finite element) from the first sample; largest position error."""
    def u_at(s):  # the sample nearest the middle of s's element carries that element's input
        k = int(np.argmin(np.abs(tr.t - (math.floor(s / period) + 0.5) * period)))
        return np.array([tr.a[k], tr.omega[k]])
    z0 = np.array([tr.x[0], tr.y[0], tr.psi[0], tr.v[0], tr.delta[0]])
    r = solve_ivp(lambda s, z: bicycle_np(z, u_at(s), wb), (0, tr.t[-1]), z0, t_eval=tr.t, max_step=period / 4,
                  rtol=1e-8, atol=1e-8)
    return float(np.max(np.hypot(r.y[0] - tr.x, r.y[1] - tr.y)))


@pytest.fixture(scope="module")
def one_car():
    s = load_strategies(DATA / "opt_1v_backout.json")
    lines: list[str] = []
    return s, solve(s, OptConfig(**CFG), progress=lines.append), lines


def test_one_car_solves_to_a_verified_trajectory(one_car):
    s, r, lines = one_car
    sc = s.scenario
    assert r.status == "solved" and r.solved
    assert set(r.progressive) == {"bezier", "guided", "obca", "joint"}
    tr = r.trajectories[0]
    assert tr is r.progressive["joint"][0]
    assert 0.5 <= r.Ts <= 10 and r.dt == 0.05
    assert tr.t[0] == 0 and tr.t[-1] == pytest.approx(r.Ts * s.horizon(0))
    assert np.allclose(np.diff(tr.t)[:-1], 0.05) and 0 < np.diff(tr.t)[-1] <= 0.05 + 1e-9
    # collision-free by an exact distance, within the verification tolerance
    assert _clearance_static(sc, tr) >= OptConfig().d_min - 1e-3
    # bounds
    vp = sc.vehicle
    for name, (lo, hi) in (("v", vp.v), ("delta", vp.delta), ("a", vp.a), ("omega", vp.omega)):
        q = getattr(tr, name)
        assert q.min() >= lo - 1e-6 and q.max() <= hi + 1e-6, name
    assert tr.x.min() >= sc.bounds["x"][0] - 1e-6 and tr.x.max() <= sc.bounds["x"][1] + 1e-6
    # starts at the start pose at rest, ends in the goal box (Table 1) at rest
    assert (tr.x[0], tr.y[0], tr.psi[0], tr.v[0]) == pytest.approx((16.25, 18.75, math.pi / 2, 0))
    assert 27.5 <= tr.x[-1] <= 30 and 15 <= tr.y[-1] <= 17.5 and abs(tr.psi[-1]) <= math.pi / 10 + 1e-6
    assert abs(tr.v[-1]) < 1e-6 and abs(tr.delta[-1]) < 1e-6
    # kinematically feasible: the inputs integrate to the same path
    assert _drift(tr, vp.wheelbase, r.Ts / CFG["elements_per_step"]) < 0.05
    # strategy-guided: at t = k Ts the rear axle is in the back cell of step k
    for k, st in enumerate(s.states[0]):
        x, y = np.interp(k * r.Ts, tr.t, tr.x), np.interp(k * r.Ts, tr.t, tr.y)
        L = sc.cell_size
        assert st.back[0] * L - 1e-3 <= x <= (st.back[0] + 1) * L + 1e-3, k
        assert st.back[1] * L - 1e-3 <= y <= (st.back[1] + 1) * L + 1e-3, k


def test_one_car_records_every_stage(one_car):
    _, r, lines = one_car
    names = [rec.name for rec in r.stages]
    assert names[:3] == ["bezier", "guided", "hobca_dual"] and "obca" in names and names[-1] == "joint"
    for rec in r.stages:
        assert rec.seconds >= 0 and rec.iterations >= 0 and rec.success, rec
        if rec.name != "bezier":
            assert rec.iterations > 0 and rec.objective is not None
    assert any(line.startswith("stage guided car 0: Solve_Succeeded") and " it, " in line for line in lines)
    assert lines[-1].startswith("result: solved")


def test_a_failed_stage_still_returns_what_it_has():
    s = load_strategies(DATA / "opt_1v_backout.json")
    r = solve(s, OptConfig(max_iter=2, **CFG))
    assert r.status.startswith("failed:") and not r.solved
    assert set(r.trajectories) == {0} and len(r.trajectories[0].t) > 10
    assert any(not rec.success for rec in r.stages)
    # the status names the stage whose failure left no solution (the joint), the table every failure
    assert r.status == "failed:joint"
    assert [rec.name for rec in r.stages if not rec.success][:1] == ["guided"]
    assert r.stage in ("bezier", "guided", "obca") and r.verification is not None and not r.verified


def test_the_time_limit_stops_the_solve_with_its_best_so_far():
    from cr_opt.budget import Budget

    s = load_strategies(DATA / "opt_2v_conflict.json")
    clock = {"t": 0.0}
    budget = Budget(10.0, clock=lambda: clock["t"])
    seen = []

    def progress(msg):  # the clock jumps past the limit once the OBCA stage of car 0 has run
        seen.append(msg)
        if msg.startswith("stage obca car 0"):
            clock["t"] = 11.0

    r = solve(s, OptConfig(**CFG, **SEQ), progress=progress, budget=budget)
    assert r.status == "timeout:obca" and not r.solved
    assert r.stage == "guided" and set(r.trajectories) == {0, 1}  # the last stage every car passed
    assert r.verification is not None  # the best trajectories are still verified
    assert not any(rec.name == "joint" for rec in r.stages)
    assert any("stopped (timeout)" in m for m in seen)


def test_the_deadline_stops_a_problem_being_built(monkeypatch):
    """A stop raises inside the modelling too: a joint problem took 16 s to build, and a solve waited for it
    13 s past its limit. Here the joint build takes 30 s of Python steps and the deadline comes 1 s in."""
    import signal
    import time

    import cr_opt.solve as solve_mod
    from cr_opt.budget import Budget

    s = load_strategies(DATA / "opt_2v_conflict.json")
    real = solve_mod.build_joint
    budget = Budget(600.0)

    def slow_build(*a, **kw):
        budget.deadline = time.monotonic() + 1.0  # the deadline moves to 1 s from now, and its alarm too
        signal.setitimer(signal.ITIMER_REAL, 1.0)
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end:  # modelling: many short Python steps
            sum(range(1000))
        return real(*a, **kw)

    monkeypatch.setattr(solve_mod, "build_joint", slow_build)
    t0 = time.monotonic()
    r = solve(s, OptConfig(**CFG), budget=budget)
    assert time.monotonic() - t0 < 25, "the build was waited out"
    assert r.status == "timeout:joint", r.status
    assert r.stage == "obca" and set(r.trajectories) == {0, 1} and r.verification is not None


def test_an_interrupt_stops_a_running_ipopt_solve(monkeypatch):
    import os
    import signal
    import threading

    from cr_opt.budget import Budget, interrupt_on_signals
    from cr_opt.stages.nlp import Problem

    s = load_strategies(DATA / "opt_2v_conflict.json")
    budget = Budget(None)
    real = Problem._run

    def run(self):  # a SIGTERM arrives while the joint stage is in IPOPT
        if self.name == "joint":
            threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGTERM)).start()
        return real(self)

    monkeypatch.setattr(Problem, "_run", run)
    with interrupt_on_signals(budget):
        r = solve(s, OptConfig(), budget=budget)
    assert r.status == "interrupted:joint", r.status
    joint = [rec for rec in r.stages if rec.name == "joint"]
    assert joint and joint[-1].status == "Stopped_By_Budget" and joint[-1].extra["solve_seconds"] < 5
    assert r.stage == "obca" and r.trajectories


def test_bad_input_is_an_error_naming_the_field():
    s = load_strategies(DATA / "opt_1v_backout.json")
    with pytest.raises(TypeError, match="strategies"):
        solve("strategies.json", OptConfig())
    with pytest.raises(TypeError, match="config"):
        solve(s, {"degree": 3})


def test_two_cars_pruned_pairs_with_the_exact_check_match_all_pairs():
    s = load_strategies(DATA / "opt_2v_conflict.json")
    pruned = solve(s, OptConfig(pair_margin=1.5, active_set=True, **CFG))
    full = solve(s, OptConfig(pair_margin=None, active_set=True, **CFG))
    assert pruned.solved and full.solved
    jp = [rec for rec in pruned.stages if rec.name == "joint"]
    jf = [rec for rec in full.stages if rec.name == "joint"]
    assert jp[0].extra["pair_points"] < jf[0].extra["pair_points"]  # the pruning did prune
    assert pruned.Ts == pytest.approx(full.Ts, rel=1e-3)
    for i in (0, 1):
        a, b = pruned.trajectories[i], full.trajectories[i]
        n = min(len(a.t), len(b.t))
        # the same optimum within IPOPT's tol 1e-2 (the final rest point inside the goal box is flat in the cost)
        assert np.max(np.hypot(a.x[:n] - b.x[:n], a.y[:n] - b.y[:n])) < 0.05
    sc = s.scenario
    d_min = OptConfig().d_min
    tr = pruned.trajectories
    assert _clearance_pair(sc, tr[0], tr[1]) >= d_min - 1e-3  # car 1 stays parked: checked to car 0's end
    for i in (0, 1):
        assert _clearance_static(sc, tr[i], stride=2) >= d_min - 1e-3
    assert tr[1].t[-1] == pytest.approx(pruned.Ts * 5) and tr[0].t[-1] == pytest.approx(pruned.Ts * 12)


def test_a_step_too_long_for_ts_bar_is_retried_with_a_longer_step():
    # backing diagonally out of the slot cannot be driven in Ts_bar = 3 s under the shrunk squares
    s = load_strategies(DATA / "opt_1v_diagonal.json")
    r = solve(s, OptConfig(step_time="shared"))
    guided = [rec for rec in r.stages if rec.name == "guided"]
    assert not guided[0].success and guided[0].extra["Ts"] == 3.0
    assert guided[1].success and guided[1].extra["Ts"] == 4.5 and guided[1].extra["retry"]
    obca = next(rec for rec in r.stages if rec.name == "obca")
    assert obca.success and obca.extra["Ts"] == 4.5
    assert r.status == "solved" and r.Ts > 3.0  # the failure was recovered
    tr = r.trajectories[0]
    assert tr.t[-1] == pytest.approx(r.Ts * s.horizon(0))
    assert _clearance_static(s.scenario, tr, stride=2) >= OptConfig().d_min - 1e-3
    assert r.progressive["guided"][0].t[-1] == pytest.approx(4.5 * s.horizon(0))


def test_a_failed_obca_car_is_retried_with_a_longer_step(monkeypatch):
    # make the OBCA stage fail at the guided step (one IPOPT iteration), as a slot exit that the obstacles
    # make too tight for that step does; the retry at the next longer step must take over
    import cr_opt.solve as solve_mod

    real = solve_mod.build_obca
    seen = []

    def flaky(scenario, guide, cfg, Z0, U0, points, duals, **kw):
        seen.append(cfg.Ts_bar)
        return real(scenario, guide, replace(cfg, max_iter=1) if len(seen) == 1 else cfg, Z0, U0, points, duals, **kw)

    monkeypatch.setattr(solve_mod, "build_obca", flaky)
    s = load_strategies(DATA / "opt_1v_backout.json")
    r = solve(s, OptConfig(**CFG))
    obca = [rec for rec in r.stages if rec.name == "obca"]
    assert seen == [3.0, 4.5] and not obca[0].success
    assert obca[1].success and obca[1].extra["Ts"] == 4.5 and obca[1].extra["retry"]
    assert r.status == "solved"
    assert r.progressive["obca"][0].t[-1] == pytest.approx(4.5 * s.horizon(0))
    off = solve(s, OptConfig(**CFG, obca_retry=False))  # off: the single attempt of the paper
    assert [rec.extra["Ts"] for rec in off.stages if rec.name == "obca"] == [3.0]


def test_a_car_failing_every_obca_start_is_retried_from_its_checked_steps(monkeypatch):
    # the OBCA stage fails from the guided path at every step time (one IPOPT iteration, as a path that cuts a
    # wall does); the step check then finds each step drivable alone, and the retries start from those steps'
    # solutions, stitched, up to the slowest step time, at which each step was found drivable
    import cr_opt.solve as solve_mod

    real_build, real_stitch = solve_mod.build_obca, solve_mod.stitch
    seen, stitched = [], []

    def flaky(scenario, guide, cfg, Z0, U0, points, duals, **kw):
        seen.append((cfg.Ts_bar, Z0.copy()))
        return real_build(scenario, guide, replace(cfg, max_iter=1) if len(seen) < 4 else cfg, Z0, U0, points, duals,
                          **kw)

    def keep(*a, **k):
        stitched.append(real_stitch(*a, **k))
        return stitched[-1]

    monkeypatch.setattr(solve_mod, "build_obca", flaky)
    monkeypatch.setattr(solve_mod, "stitch", keep)
    s = load_strategies(DATA / "opt_1v_backout.json")
    r = solve(s, OptConfig(**CFG, step_chain=False))  # the chain is tested below
    assert [Ts for Ts, _ in seen[:4]] == [3.0, 4.5, 6.0, 10.0]
    assert len(stitched) == 1 and stitched[0] is not None
    for Ts, Z0 in seen[1:4]:  # the stitched path, driven at the retry's step time
        np.testing.assert_allclose(Z0[[0, 1, 2, 4]], stitched[0][[0, 1, 2, 4]])
        np.testing.assert_allclose(Z0[3] * Ts, stitched[0][3] * 10.0)
    assert not np.allclose(seen[0][1][:2], stitched[0][:2])  # the first start was the guided path
    obca = [rec for rec in r.stages if rec.name == "obca"]
    assert obca[3].success and obca[3].extra["Ts"] == 10.0
    assert r.status == "solved" and r.verified


def test_with_chained_steps_the_retry_starts_from_them_at_the_slowest_step_times(monkeypatch):
    # as above, but per grid step: the step check's steps are chained (each from where the last ended), and
    # the one retry starts from that trajectory with every step time at the slowest, the chain's own
    import cr_opt.solve as solve_mod

    real_build, real_chain = solve_mod.build_obca, solve_mod.chain
    seen, chains = [], []

    def flaky(scenario, guide, cfg, Z0, U0, points, duals, **kw):
        seen.append((Z0.copy(), U0.copy(), kw.get("step_times")))
        return real_build(scenario, guide, replace(cfg, max_iter=1) if len(seen) == 1 else cfg, Z0, U0, points,
                          duals, **kw)

    def keep(*a, **k):
        chains.append(real_chain(*a, **k))
        return chains[-1]

    monkeypatch.setattr(solve_mod, "build_obca", flaky)
    monkeypatch.setattr(solve_mod, "chain", keep)
    s = load_strategies(DATA / "opt_1v_backout.json")
    r = solve(s, OptConfig(degree=3, elements_per_step=2))
    assert len(chains) == 1 and chains[0] is not None
    Zc, Uc = chains[0]
    obca = [rec for rec in r.stages if rec.name == "obca"]
    retries = [rec for rec in obca if rec.extra.get("retry")]
    assert len(retries) == 1 and retries[0].extra["Ts"] == 10.0  # one retry, not one per guided_retry factor
    Z0, U0, T0 = seen[1]  # the retry
    np.testing.assert_array_equal(Z0, Zc)
    np.testing.assert_array_equal(U0, Uc)
    np.testing.assert_array_equal(T0, np.full(s.horizon(0), 10.0))
    assert any(rec.name == "obca_chain" for rec in r.stages)
    assert r.status == "solved" and r.verified


def test_a_single_car_stage_result_has_one_clock(monkeypatch):
    # car 0's OBCA stage needs the longer step, car 1's does not, and the joint stage fails: the result is
    # the OBCA stage's, with both cars driven at the longer step (its verification integrates the inputs
    # held for Ts / elements_per_step, which holds only if every car runs on that clock)
    import cr_opt.solve as solve_mod

    real_build, real_joint = solve_mod.build_obca, solve_mod.build_joint
    first = []

    def car0_retried(scenario, guide, cfg, Z0, U0, points, duals, **kw):
        first.append(guide.id)
        slow = guide.id == 0 and first.count(0) == 1
        return real_build(scenario, guide, replace(cfg, max_iter=1) if slow else cfg, Z0, U0, points, duals, **kw)

    monkeypatch.setattr(solve_mod, "build_obca", car0_retried)
    monkeypatch.setattr(solve_mod, "build_joint", lambda sc, g, config, *a, **k: real_joint(
        sc, g, replace(config, max_iter=1), *a, **k))
    s = load_strategies(DATA / "opt_2v_pass.json")
    r = solve(s, OptConfig(**CFG, joint_retry=False, step_check=None))
    assert r.status == "failed:joint" and r.stage == "obca" and r.Ts == 4.5
    for vid, tr in r.trajectories.items():
        assert tr.t[-1] == pytest.approx(4.5 * s.horizon(vid))
    assert r.progressive["obca"][1].t[-1] == pytest.approx(3.0 * s.horizon(1))  # the stage's own, as solved
    assert r.verification["max_drift"] < 0.1 and r.verification["kinematics_ok"]


def test_retimed_keeps_the_path_and_the_dynamics():
    from cr_opt.collocation import dynamics_residuals
    from cr_opt.model import bicycle
    from cr_opt.solve import retimed

    rng = np.random.default_rng(0)
    d, N, h, wb = 3, 4, 0.6, 2.7
    Z = rng.normal(size=(5, N * d + 1))
    U = rng.normal(size=(2, N))
    res = np.asarray(dynamics_residuals(ca.DM(Z), ca.DM(U), h, bicycle(wb), d))
    Z2, U2 = retimed(Z, U, 0.75)  # elements 4/3 as long: v * 0.75, a * 0.5625, omega * 0.75
    res2 = np.asarray(dynamics_residuals(ca.DM(Z2), ca.DM(U2), h / 0.75, bicycle(wb), d))
    np.testing.assert_allclose(Z2[[0, 1, 2, 4]], Z[[0, 1, 2, 4]])
    np.testing.assert_allclose(Z2[3], 0.75 * Z[3])
    np.testing.assert_allclose(res2[[0, 1, 2, 4]], res[[0, 1, 2, 4]], atol=1e-12)  # x, y, psi, delta: same
    np.testing.assert_allclose(res2[3], 0.75 * res[3], atol=1e-12)  # v: scaled with it (0 stays 0)


def test_a_failed_joint_stage_is_retried_from_the_sequential_stage(monkeypatch):
    import cr_opt.solve as solve_mod

    real = solve_mod.build_joint
    calls = []

    def first_fails(scenario, guides, config, *a, **k):
        calls.append(1)  # the first joint solve gets one iteration: it fails as a hard start does
        return real(scenario, guides, replace(config, max_iter=1) if len(calls) == 1 else config, *a, **k)

    monkeypatch.setattr(solve_mod, "build_joint", first_fails)
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**CFG, static_fallback=None))  # the retry after a fallback form: its own test
    names = [rec.name for rec in r.stages]
    first_joint = names.index("joint")
    assert not r.stages[first_joint].success and "seq" in names[first_joint:]
    assert r.status == "solved" and r.stage in ("joint", "seq") and r.verified
    calls.clear()
    off = solve(s, OptConfig(**CFG, joint_retry=False, static_fallback=None))  # off: no second way in
    assert "seq" not in [rec.name for rec in off.stages] and off.status == "failed:joint"


class _Failing:
    """A problem whose solve is reported infeasible (the values are those of the real solve)."""

    def __init__(self, prob):
        self.prob = prob

    def solve(self):
        return replace(self.prob.solve(), success=False, status="Infeasible_Problem_Detected")


def _nothing_first(real_sel):
    """``static_selection`` that selects nothing in its first two calls (the blocks of the two cars' OBCA
    stages), so that both cars' first OBCA solves miss the obstacles."""
    calls = []

    def sel(scenario, Z, degree, margin, tag=0, **kw):
        calls.append(1)
        return {} if len(calls) <= 2 else real_sel(scenario, Z, degree, margin, tag, **kw)

    return sel


def test_the_obca_stage_is_checked_exactly_and_re_solved(monkeypatch):
    # the static blocks are pruned to where the guided path comes near an obstacle; a car that the OBCA solve
    # moves into another obstacle was accepted before. Here no block at all is selected from the guided path:
    # the exact check must find the penetration, add points and re-solve until the car is clear
    import cr_opt.solve as solve_mod

    nothing_first = _nothing_first(solve_mod.static_selection)

    monkeypatch.setattr(solve_mod, "static_selection", nothing_first)
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**CFG))
    refined = [rec for rec in r.stages if rec.name == "obca" and rec.extra.get("refine")]
    assert refined and all(rec.success for rec in refined)  # re-solved after the exact check, and clear
    assert r.status == "solved" and r.verified
    for vid in refined[:1]:
        tr = r.progressive["obca"][vid.vehicle]
        assert _clearance_static(s.scenario, tr, stride=2) >= OptConfig().d_min - 1e-3
    # the last re-solve got the exact check too (obca_cut_limit), and its record says what it found
    assert all(rec.extra["end_clearance"] >= OptConfig().d_min - 1e-3 for rec in refined)


def test_a_last_re_solve_left_inside_an_obstacle_fails_the_try_and_the_car_is_retried(monkeypatch):
    # on a generated lot the last allowed re-solve converged 1.36 m inside a wall and was accepted; from there
    # every joint form failed. Here the exact check of that re-solve is made to report a 0.8-m cut.
    import cr_opt.solve as solve_mod

    real_check = solve_mod.dense_check
    cuts = []

    def check(*a, **kw):
        chk = real_check(*a, **kw)
        if sys._getframe(1).f_code.co_name == "_cut_check" and not cuts:
            cuts.append(chk.min_static)
            chk = replace(chk, min_static=-0.8)
        return chk

    monkeypatch.setattr(solve_mod, "static_selection", _nothing_first(solve_mod.static_selection))
    monkeypatch.setattr(solve_mod, "dense_check", check)
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**CFG, **SEQ))
    recs = [rec for rec in r.stages if rec.name == "obca"]
    cut = [k for k, rec in enumerate(recs) if rec.status == solve_mod.INSIDE_OBSTACLE]
    assert cuts and len(cut) == 1
    assert recs[cut[0]].extra["refine"] == 1 and recs[cut[0]].extra["end_clearance"] == -0.8
    assert not recs[cut[0]].success
    later = [rec for rec in recs[cut[0] + 1:] if rec.vehicle == recs[cut[0]].vehicle]
    assert later and later[0].extra.get("retry") is True  # the failed try hands the car to its retries
    assert r.status == "solved" and r.verified


def test_without_the_cut_limit_the_last_re_solve_is_not_checked(monkeypatch):
    import cr_opt.solve as solve_mod

    monkeypatch.setattr(solve_mod, "static_selection", _nothing_first(solve_mod.static_selection))
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**CFG, **SEQ, obca_cut_limit=None))
    refined = [rec for rec in r.stages if rec.name == "obca" and rec.extra.get("refine")]
    assert refined and not any("end_clearance" in rec.extra for rec in refined)


def test_the_exact_check_re_solve_is_capped_and_a_capped_one_restarts_from_the_start_path(monkeypatch):
    # on a generated lot one such re-solve ran IPOPT's 1000 iterations in 198 s of a 300 s budget, where the
    # restart from the start path then took 205; with obca_refine_max_iter the re-solve gives way early
    import cr_opt.solve as solve_mod

    real_build = solve_mod.build_obca
    iters = []

    def build(scenario, guide, cfg, *a, **kw):
        iters.append(cfg.max_iter)
        return real_build(scenario, guide, cfg, *a, **kw)

    monkeypatch.setattr(solve_mod, "static_selection", _nothing_first(solve_mod.static_selection))
    monkeypatch.setattr(solve_mod, "build_obca", build)
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**CFG, **SEQ, obca_refine_max_iter=2, obca_refine_restart=True))
    recs = [rec for rec in r.stages if rec.name == "obca"]
    first = [k for k, rec in enumerate(recs) if rec.extra.get("refine") and not rec.extra.get("restart")][0]
    assert recs[first].status == "Maximum_Iterations_Exceeded" and recs[first].iterations == 2
    assert recs[first + 1].extra.get("restart") is True and recs[first + 1].iterations > 2  # not capped
    assert iters[first] == 2 and iters[0] == OptConfig().max_iter
    assert r.status == "solved" and r.verified


def test_without_the_restart_a_failed_exact_check_re_solve_fails_the_try_and_the_car_is_retried(monkeypatch):
    import cr_opt.solve as solve_mod

    monkeypatch.setattr(solve_mod, "static_selection", _nothing_first(solve_mod.static_selection))
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**CFG, **SEQ, obca_refine_max_iter=2, obca_refine_restart=False))
    recs = [rec for rec in r.stages if rec.name == "obca"]
    first = [k for k, rec in enumerate(recs) if rec.extra.get("refine")][0]
    assert recs[first].status == "Maximum_Iterations_Exceeded"
    assert not any(rec.extra.get("restart") for rec in recs)  # no solve from the start path
    car = recs[first].vehicle
    later = [rec for rec in recs[first + 1:] if rec.vehicle == car]
    assert later and later[0].extra.get("retry") is True  # the failed try hands the car to its retries
    assert r.status == "solved" and r.verified


def test_a_car_whose_obca_solve_fails_is_retried_with_the_obstacles_along_its_strategy(monkeypatch):
    # the warm start's blocks miss the slot walls a car drives between (no block is selected from the guided
    # path), and the car's first OBCA solve fails: its retries take the obstacles near each step's nominal
    # poses (obstacle_corridor), so the retry has the walls from the start and needs no exact-check re-solve
    import cr_opt.solve as solve_mod
    from cr_opt.stages.obca import corridor_selection

    real_sel, real_build = solve_mod.static_selection, solve_mod.build_obca
    builds, failed = [], []

    nothing_first = _nothing_first(real_sel)


    def build(scenario, guide, cfg, Z0, U0, points, duals, **kw):
        builds.append((guide.id, cfg.Ts_bar, {k: list(v) for k, v in points.items()}))
        prob = real_build(scenario, guide, cfg, Z0, U0, points, duals, **kw)
        if guide.id == 1 and not failed:  # car 1 drives down the slot
            failed.append(1)
            return _Failing(prob)
        return prob

    monkeypatch.setattr(solve_mod, "static_selection", nothing_first)
    monkeypatch.setattr(solve_mod, "build_obca", build)
    s = load_strategies(DATA / "opt_2v_conflict.json")
    cfg = OptConfig(**CFG, **SEQ, step_check=None)
    r = solve(s, cfg)
    car1 = [(Ts, pts) for vid, Ts, pts in builds if vid == 1]
    assert car1[0][1] == {} and car1[1][0] > car1[0][0]  # the first solve had no blocks; the retry longer steps
    from cr_opt.guide import car_guide
    g = car_guide(s.scenario, s.states[1], 1, cfg)
    want = corridor_selection(s.scenario, g.nominal, g.K * cfg.elements_per_step, cfg.degree,
                              cfg.elements_per_step, cfg.obstacle_corridor)
    assert {k[0] for k in want} == {0, 1}  # the slot walls
    got = car1[1][1]
    for (m, _), us in want.items():
        assert set(us) <= {u for k, v in got.items() if k[0] == m for u in v}
    obca1 = [rec for rec in r.stages if rec.name == "obca" and rec.vehicle == 1]
    assert obca1[-1].success and not any(rec.extra.get("refine") for rec in obca1)
    assert r.status == "solved" and r.verified
    assert _clearance_static(s.scenario, r.progressive["obca"][1], stride=2) >= cfg.d_min - 1e-3


def test_a_failed_exact_check_re_solve_starts_over_from_the_start_path(monkeypatch):
    # the re-solve after the exact check starts from the checked solution, which may sit inside the obstacle
    # it met; when that fails, the car is solved again from its start path with the added points
    import cr_opt.solve as solve_mod

    real_sel, real_build = solve_mod.static_selection, solve_mod.build_obca
    builds = []

    nothing_first = _nothing_first(real_sel)


    failed = []

    def build(scenario, guide, cfg, Z0, U0, points, duals, **kw):
        again = guide.id in builds  # the car's second build: the re-solve after its exact check
        builds.append(guide.id)
        prob = real_build(scenario, guide, cfg, Z0, U0, points, duals, **kw)
        if again and not failed:
            failed.append(guide.id)
            return _Failing(prob)
        return prob

    checked = []  # the single-car exact checks: (car, the path checked)

    def check(scenario, guides, Z, U, Ts, config, pair_points, static_points, tag=1):
        if len(Z) == 1:
            checked.append((next(iter(Z)), next(iter(Z.values())).copy()))
        return real_check(scenario, guides, Z, U, Ts, config, pair_points, static_points, tag)

    real_check = solve_mod.dense_check
    monkeypatch.setattr(solve_mod, "static_selection", nothing_first)
    monkeypatch.setattr(solve_mod, "build_obca", build)
    monkeypatch.setattr(solve_mod, "dense_check", check)
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**CFG, **SEQ, obstacle_corridor=None, obca_refine_restart=True))
    assert failed
    car = failed[0]
    recs = [rec for rec in r.stages if rec.name == "obca" and rec.vehicle == car]
    assert [rec.success for rec in recs[:3]] == [True, False, True], [(x.status, x.extra) for x in recs]
    assert recs[1].extra.get("refine") == 1 and recs[2].extra.get("restart") is True
    assert r.status == "solved" and r.verified
    assert _clearance_static(s.scenario, r.progressive["obca"][car], stride=2) >= OptConfig().d_min - 1e-3
    # the restart went its own way from the start path, so its solution had an exact check of its own
    # (obca_refine_rounds 1: without the restart, the car would be checked once)
    mine = [Z for c, Z in checked if c == car]
    assert len(mine) == 2 and not np.allclose(mine[0], mine[1])  # the first solve's path, then the restart's


def test_a_restart_whose_own_exact_check_fails_fails_the_car(monkeypatch):
    # a solve from the start path that its exact check finds too close to an obstacle, and whose re-solve
    # fails, is not recorded as a solved car (once a car went 0.84 m into a wall that way, unchecked); no
    # second restart is tried
    import cr_opt.solve as solve_mod

    real_sel, real_build, real_check = solve_mod.static_selection, solve_mod.build_obca, solve_mod.dense_check
    events, target = [], []

    nothing_first = _nothing_first(real_sel)


    def build(scenario, guide, cfg, Z0, U0, points, duals, **kw):
        prob = real_build(scenario, guide, cfg, Z0, U0, points, duals, **kw)
        after_check = bool(events) and events[-1][:3] == ("check", guide.id, True)
        events.append(("build", guide.id))
        if after_check and target in ([], [guide.id]):  # the first car re-solved after a check: it fails
            target[:] = [guide.id]
            return _Failing(prob)
        return prob

    def check(scenario, guides, Z, U, Ts, config, pair_points, static_points, tag=1):
        chk = real_check(scenario, guides, Z, U, Ts, config, pair_points, static_points, tag)
        if len(Z) == 1:
            car = next(iter(Z))
            before = [e for e in events if e[0] == "check" and e[1] == car]
            if target == [car] and len(before) == 1:  # the restart's own check: a miss its blocks did not hold
                chk.new_static = {car: {k: [0.999 * u for u in us] for k, us in before[0][3].items()}}
                chk.min_static = -0.5
            events.append(("check", car, bool(chk.new_static.get(car)), chk.new_static.get(car) or {}))
        return chk

    monkeypatch.setattr(solve_mod, "static_selection", nothing_first)
    monkeypatch.setattr(solve_mod, "build_obca", build)
    monkeypatch.setattr(solve_mod, "dense_check", check)
    s = load_strategies(DATA / "opt_2v_conflict.json")
    r = solve(s, OptConfig(**CFG, **SEQ, obstacle_corridor=None, step_check=None, obca_retry=False,
                           obca_refine_restart=True))
    assert target
    car = target[0]
    recs = [rec for rec in r.stages if rec.name == "obca" and rec.vehicle == car]
    flow = [(rec.success, rec.extra.get("refine"), rec.extra.get("restart", False)) for rec in recs]
    # first solve; the re-solve after its check fails; the restart solves; its own check finds a miss; that
    # re-solve fails: the car has failed its OBCA stage, and no second restart is tried
    assert flow[:4] == [(True, None, False), (False, 1, False), (True, 1, True), (False, 2, False)], flow
    assert sum(f[2] for f in flow) == 1 and not any(f[0] for f in flow[3:]), flow


def test_per_step_times_keep_the_cars_synchronised_and_verify():
    # one step time per grid step: each step lasts its own T_k, the same for both cars; the strategy squares
    # hold at the step ends, the inputs are held per (unequal) element, and the independent check passes
    s = load_strategies(DATA / "opt_2v_conflict.json")
    shared = solve(s, OptConfig(**CFG))
    r = solve(s, OptConfig(**{**CFG, "step_time": "per_step"}))
    assert shared.solved and r.solved and r.verified, r.verification["problems"]
    K = max(s.horizon(i) for i in s.states)
    T = np.asarray(r.step_times)
    assert len(T) == K and np.all((T >= 0.5 - 1e-6) & (T <= 10 + 1e-6)) and r.Ts == pytest.approx(T.max())
    assert T.max() - T.min() > 0.1  # the steps did not all take the same time
    assert sum(T) < shared.Ts * K  # freeing the steps can only shorten the makespan, which the cost prices
    assert_on_the_strategy(s, r)  # the rear axle in the back cell of step k at its end
    sc = s.scenario
    h = np.repeat(T / CFG["elements_per_step"], CFG["elements_per_step"])
    assert r.input_period is None and r.input_starts == pytest.approx(list(np.cumsum(h) - h))
    assert _clearance_pair(sc, r.trajectories[0], r.trajectories[1]) >= OptConfig().d_min - 1e-3
    # the inputs integrate to the same path only when read per element: a planted uniform hold fails
    from cr_opt.verify import verify
    wrong = verify(sc, r.trajectories, d_min=0.05, Ts=float(T.min()), hold_period=float(T.mean()) / 2)
    assert not wrong["passed"] and wrong["max_drift"] > r.verification["max_drift"]
