"""The step check: a grid step that no car body can drive is found early and named."""

from cr_opt.config import OptConfig
from cr_opt.guide import car_guide
from cr_opt.scenario import Pose2, scenario_from_dict
from cr_opt.solve import solve
from cr_opt.stages.steps import check_steps
from cr_opt.strategies import Strategies

# a slot one cell wide and two deep, walled on both sides (the obstacles come from the walls), below a
# two-cell aisle. The car stands nose-in, deep in the slot, at rest.
MAP = ["########", "#......#", "#......#", "##.#####", "##.#####", "########"]
START = ((2, 1), (2, 2))
REVERSE_DIAGONAL = [START, ((2, 2), (3, 3))]  # backing out diagonally: the body would sweep the walls
REVERSE_STRAIGHT = [START, ((2, 2), (2, 3)), ((2, 3), (2, 4))]  # backing straight out into the aisle
CFG = OptConfig(degree=3, elements_per_step=3)


def _strategies(states):
    poses = [Pose2(f, b) for f, b in states]
    sc = scenario_from_dict({"name": "slot", "cell_size": 2.5, "map": MAP, "vehicles": [
        {"id": 0, "start": {"front": list(poses[0].front), "back": list(poses[0].back)},
         "goal": {"front": list(poses[-1].front), "back": list(poses[-1].back)}, "on_arrival": "stay"}]})
    return Strategies(scenario=sc, states={0: poses}, arrived={0: True}, source={"kind": "manual"})


def _verdicts(states, obstacles):
    s = _strategies(states)
    return check_steps(s.scenario, car_guide(s.scenario, s.states[0], 0, CFG), s.states[0], CFG, obstacles)


def test_an_undrivable_step_is_named_before_the_joint_stage():
    r = solve(_strategies(REVERSE_DIAGONAL), CFG)
    assert r.status in ("failed:guided", "failed:obca")
    assert [(p["car"], p["step"]) for p in r.problems] == [(0, 1)]
    reason = r.problems[0]["reason"]
    assert "backward from front [2, 1] back [2, 2] to front [2, 2] back [3, 3]" in reason
    assert "cannot be driven even alone at the slowest step time (10 s)" in reason
    assert not any(rec.name == "joint" for rec in r.stages)  # stopped early
    assert any(rec.name.endswith("_steps") for rec in r.stages)
    assert r.trajectories and r.verification is not None  # the best it has is still returned


def test_the_reason_says_whether_kinematics_or_obstacles_refuse_a_step():
    kin = _verdicts(REVERSE_DIAGONAL, obstacles=False)[0]
    assert kin.drivable is False and "speed, steering and rate limits" in kin.reason
    obs = _verdicts(REVERSE_DIAGONAL, obstacles=True)[0]
    assert obs.drivable is False and obs.step == 1


def test_drivable_steps_pass_the_check():
    for obstacles in (False, True):
        verdicts = _verdicts(REVERSE_STRAIGHT, obstacles)
        assert [v.step for v in verdicts] == [1, 2]
        assert all(v.drivable for v in verdicts), [v.reason for v in verdicts]
        assert all(v.slack <= CFG.clearance_margin / 2 for v in verdicts)


def test_the_check_can_be_switched_off():
    r = solve(_strategies(REVERSE_DIAGONAL), OptConfig(degree=3, elements_per_step=3, step_check=None,
                                                       time_limit=60))
    assert not r.problems and not any(rec.name.endswith("_steps") for rec in r.stages)
    assert not r.solved and any(rec.name == "joint" for rec in r.stages)  # found only after the joint stage


def test_stitch_puts_each_checked_step_in_its_place():
    import numpy as np

    from cr_opt.stages.steps import stitch

    s = _strategies(REVERSE_STRAIGHT)
    guide = car_guide(s.scenario, s.states[0], 0, CFG)
    verdicts = _verdicts(REVERSE_STRAIGHT, obstacles=True)
    Z = stitch(s.scenario, guide, verdicts, CFG)
    span = CFG.elements_per_step * CFG.degree
    assert Z.shape == (5, guide.K * span + 1)
    for v in verdicts:  # step k's columns are that step's own solution (a shared column: the later step's start)
        last = v.step == guide.K
        np.testing.assert_array_equal(Z[:, (v.step - 1) * span:v.step * span + last], v.Z[:, :span + last])
    np.testing.assert_allclose(Z[:3, 0], guide.z0[:3])
    bad = _verdicts(REVERSE_DIAGONAL, obstacles=True)
    assert stitch(s.scenario, car_guide(s.scenario, _strategies(REVERSE_DIAGONAL).states[0], 0, CFG), bad,
                  CFG) is None  # an undrivable step: nothing to stitch


def test_a_straight_reverse_down_a_one_cell_lane_is_drivable():
    # a generated lot (cr-lots seed 34, lot_s34_014): car 1 reverses down a one-cell lane, 0.35 m from the
    # walls on each side. With the step problems' duals at their defaults the distance bounds read as cuts of
    # 3.6 and 4.3 m and the step check named steps 15 and 16 undrivable, which stopped the solve; the duals
    # fitted to the start path (as in the OBCA stage) find the steps drivable, with the body clear
    import numpy as np
    from opt_helpers import DATA

    from cr_opt.geometry import body_polygons, polygon_distance
    from cr_opt.strategies import load_strategies

    s = load_strategies(DATA / "steps_lane_reverse.json")
    cfg = OptConfig()
    g = car_guide(s.scenario, s.states[1], 1, cfg)
    verdicts = {v.step: v for v in check_steps(s.scenario, g, s.states[1], cfg, obstacles=True)}
    for step in (15, 16):
        v = verdicts[step]
        assert v.drivable is True, v.reason
        P = body_polygons(s.scenario.vehicle, v.Z[0], v.Z[1], v.Z[2])
        clear = min(float(polygon_distance(P, np.asarray(o, float)[None]).min()) for o in s.scenario.obstacles)
        assert clear >= cfg.d_min - 1e-3, (step, clear)


def test_chain_drives_the_steps_one_after_the_other_clear_of_the_walls():
    # unlike stitch, whose pieces each start anywhere in their squares, the chain is one trajectory: the
    # inputs, held per element and integrated from the start, reproduce its states at every element end,
    # and the body keeps d_min from every wall at dense samples; it ends at rest
    import numpy as np
    from opt_helpers import exact_distance
    from scipy.integrate import solve_ivp

    from cr_opt.collocation import states_at
    from cr_opt.model import bicycle_np
    from cr_opt.polytopes import body_vertices
    from cr_opt.stages.steps import chain

    s = _strategies(REVERSE_STRAIGHT)
    sc = s.scenario
    guide = car_guide(sc, s.states[0], 0, CFG)
    verdicts = _verdicts(REVERSE_STRAIGHT, obstacles=True)
    seen = []
    Z, U = chain(sc, guide, verdicts, CFG, on_solve=lambda sol, k: seen.append((k, sol.success)))
    E, d = CFG.elements_per_step, CFG.degree
    assert all(ok for _, ok in seen) and [k for k, _ in seen] == sorted(k for k, _ in seen)
    assert {k for k, _ in seen} == {1, 2}  # each step solved (again where blocks near its solution were added)
    assert Z.shape == (5, guide.K * E * d + 1) and U.shape == (2, guide.K * E)
    np.testing.assert_allclose(Z[:, 0], guide.z0, atol=1e-9)
    np.testing.assert_allclose(Z[3:, -1], 0.0, atol=1e-6)  # at rest at the end
    h = CFG.Ts_bounds[1] / E
    z = Z[:, 0].copy()
    wb = sc.vehicle.wheelbase
    for j in range(U.shape[1]):
        z = solve_ivp(lambda t, x, u=U[:, j]: bicycle_np(x, u, wb), (0, h), z, rtol=1e-9, atol=1e-9).y[:, -1]
        np.testing.assert_allclose(z[:3], Z[:3, (j + 1) * d], atol=2e-3)
    us = np.linspace(0, U.shape[1], 20 * U.shape[1] + 1)
    P = np.asarray(states_at(Z, us, d))
    bodies = body_vertices(sc.vehicle, P[0], P[1], P[2])
    clear = min(exact_distance(b, np.asarray(o, float)) for b in bodies for o in sc.obstacles)
    assert clear >= CFG.d_min - 0.01, clear


def test_chain_fails_where_a_step_cannot_start_from_where_the_last_ended():
    from cr_opt.stages.steps import chain

    s = _strategies(REVERSE_DIAGONAL)
    guide = car_guide(s.scenario, s.states[0], 0, CFG)
    assert chain(s.scenario, guide, _verdicts(REVERSE_DIAGONAL, obstacles=True), CFG) is None


def test_chain_solves_a_step_again_with_the_one_before_where_it_cannot_start_from_its_end():
    # a back-out with two elements per step: the last step, which must stop in the goal, is infeasible from
    # where the step before it ended; solved again together with that step, from where it started, it is not
    from opt_helpers import DATA

    from cr_opt.stages.steps import chain
    from cr_opt.strategies import load_strategies

    s = load_strategies(DATA / "opt_1v_backout.json")
    cfg = OptConfig(degree=3, elements_per_step=2)
    g = car_guide(s.scenario, s.states[0], 0, cfg)
    verdicts = check_steps(s.scenario, g, s.states[0], cfg, obstacles=True)
    seen = []
    out = chain(s.scenario, g, verdicts, cfg, on_solve=lambda sol, k: seen.append((k, sol.success, sol.size[0])))
    assert out is not None and out[0].shape == (5, g.K * 2 * 3 + 1)
    last = [(ok, n) for k, ok, n in seen if k == g.K]
    assert [ok for ok, _ in last][:2] == [False, True]
    assert last[1][1] > last[0][1]  # the second solve is the longer piece (two steps)


def test_chain_keeps_a_piece_clear_of_obstacles_it_was_not_given(monkeypatch):
    # each solve of a piece finds blocks near its solution that it was not given (here: always a new set);
    # a piece that keeps d_min from every obstacle at dense samples is kept all the same, and only then
    import itertools

    import cr_opt.stages.steps as steps

    real, tags = steps.piece_points, itertools.count(900)
    monkeypatch.setattr(steps, "piece_points", lambda sc, Z, cfg: {**real(sc, Z, cfg), (0, next(tags)): [0.0]})
    s = _strategies(REVERSE_STRAIGHT)
    guide = car_guide(s.scenario, s.states[0], 0, CFG)
    verdicts = _verdicts(REVERSE_STRAIGHT, obstacles=True)
    out = steps.chain(s.scenario, guide, verdicts, CFG)
    assert out is not None
    assert steps.clear_of_obstacles(s.scenario, out[0], CFG)
    monkeypatch.setattr(steps, "clear_of_obstacles", lambda *a: False)
    assert steps.chain(s.scenario, guide, verdicts, CFG) is None


def test_clear_of_obstacles_tells_a_clear_path_from_one_into_a_wall():
    import numpy as np

    from cr_opt.stages.steps import clear_of_obstacles

    s = _strategies(REVERSE_STRAIGHT)
    sc = s.scenario
    cfg = OptConfig(degree=1, elements_per_step=1)
    # the rear axle in the aisle, heading +x, at both ends of one element; and a path whose middle is in a wall
    y = 2.5 * (len(MAP) - 2)  # the aisle's centre line (its rows span y 7.5-12.5)
    clear = np.array([[6.0, 8.0], [y, y], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    assert clear_of_obstacles(sc, clear, cfg)
    cut = clear.copy()
    cut[1] = [y, y - 4.0]  # the second column in the walls below the aisle
    assert not clear_of_obstacles(sc, cut, cfg)
