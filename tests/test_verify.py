"""cr_opt.verify on analytic trajectories with known clearances, planted faults and stay/leave semantics."""

import dataclasses
import math

import numpy as np
import pytest

from cr_opt.result import CarTrajectory
from cr_opt.synthetic import car, lane_scenario, parked, simulate, straight_drive
from cr_opt.verify import VerifyInputError, clearance_series, integrate_inputs, summary_lines, verify

# lane 1 (y = 3.75) eastbound, lane 2 (y = 6.25) westbound
EAST = car(0, ((2, 1), (1, 1)), ((9, 1), (8, 1)))
WEST = car(1, ((11, 2), (12, 2)), ((4, 2), (5, 2)))


def east_drive(**kw):
    return straight_drive(0, (3.75, 3.75, 0.0), 17.5, **kw)


def west_drive(vid=1, y=6.25, **kw):
    return straight_drive(vid, (31.25, y, math.pi), 17.5, **kw)


def test_two_cars_passing_pass_with_known_clearances():
    sc = lane_scenario([EAST, WEST])
    rep = verify(sc, [east_drive(), west_drive()], d_min=0.05, Ts=2.0)
    assert rep["passed"], rep["problems"]
    assert rep["min_clearance_static"] == pytest.approx(0.35, abs=1e-9)
    assert rep["min_clearance_vehicles"] == pytest.approx(0.7, abs=1e-9)
    assert rep["max_drift"] < 1e-6
    assert rep["bounds_ok"] and rep["goals_ok"] and rep["sampling_ok"]
    assert rep["problems"] == []
    assert rep["details"]["per_car"]["0"]["goal"]["rear_in_back_cell"]
    assert rep["details"]["worst_vehicles"]["pair"] == [0, 1]
    # they are side by side (0.7 m) for a whole interval: the reported time lies inside it
    t = rep["details"]["worst_vehicles"]["t"]
    tr0, tr1 = east_drive(), west_drive()
    k = int(round(t / 0.05))
    assert -1.2 <= tr1.x[k] - tr0.x[k] <= 6.6  # the bodies overlap along x


def test_turning_trajectory_is_consistent_with_its_inputs():
    dt = 0.05
    n = 121
    tt = np.arange(n) * dt
    a = np.where(tt < 2, 0.8, np.where(tt < 4, -0.8, 0.0))
    w = np.where(tt < 1, 0.4, np.where(tt < 3, -0.4, np.where(tt < 4, 0.4, 0.0)))
    tr = simulate(0, 5.0, 5.0, 0.0, a, w, dt)
    sim = integrate_inputs(tr, 2.5)
    assert np.max(np.hypot(sim["x"] - tr.x, sim["y"] - tr.y)) < 1e-6
    assert np.max(np.abs(tr.psi)) > 0.1  # it really turned
    # the same trajectory with a mis-scaled steering rate drifts
    bad = dataclasses.replace(tr, omega=tr.omega * 1.5)
    sim = integrate_inputs(bad, 2.5)
    assert np.max(np.hypot(sim["x"] - tr.x, sim["y"] - tr.y)) > 0.1


def test_planted_obstacle_collision_detected():
    block = [[15.0, 2.5], [16.0, 2.5], [16.0, 3.5], [15.0, 3.5]]  # a bollard in lane 1
    sc = lane_scenario([EAST, WEST], extra_obstacles=[block])
    rep = verify(sc, [east_drive(), west_drive()], d_min=0.05, Ts=2.0)
    assert not rep["passed"]
    assert rep["min_clearance_static"] < 0  # penetration, signed
    w = rep["details"]["worst_static"]
    assert w["vehicle"] == 0 and w["obstacle"] == 2
    viol = rep["details"]["static_violations"]
    assert viol and viol[0]["vehicle"] == 0 and viol[0]["t_from"] < viol[0]["t_to"]
    assert any("obstacle 2" in p for p in rep["problems"])
    assert rep["bounds_ok"] and rep["goals_ok"] and rep["max_drift"] < 1e-6  # only the collision fails


def test_planted_car_car_collision_detected():
    head_on = car(1, ((11, 1), (12, 1)), ((4, 1), (5, 1)))
    sc = lane_scenario([EAST, head_on])
    rep = verify(sc, [east_drive(), west_drive(y=3.75)], d_min=0.05, Ts=2.0)
    assert not rep["passed"]
    assert rep["min_clearance_vehicles"] < 0
    assert rep["details"]["worst_vehicles"]["pair"] == [0, 1]
    assert rep["details"]["vehicle_violations"][0]["pair"] == [0, 1]
    assert rep["min_clearance_static"] == pytest.approx(0.35, abs=1e-9)


def test_clearance_just_below_d_min_fails_and_just_above_passes():
    # lane 2 shifted down so the side-by-side gap is exactly g
    sc = lane_scenario([EAST, WEST])
    for gap, ok in ((0.0485, False), (0.0495, True)):
        y = 3.75 + 1.8 + gap
        rep = verify(sc, [east_drive(), west_drive(y=y)], d_min=0.05, Ts=2.0, **{"goal_v_tol": 0.05})
        assert rep["min_clearance_vehicles"] == pytest.approx(gap, abs=1e-9)
        assert rep["clearance_ok"] is ok


def test_bound_violations_detected_and_named():
    sc = lane_scenario([EAST, WEST])
    fast = east_drive(accel=2.0, v_max=3.0)
    rep = verify(sc, [fast, west_drive()], d_min=0.05, Ts=2.0)
    assert not rep["passed"] and not rep["bounds_ok"]
    failed = {(f["vehicle"], f["signal"]) for f in rep["details"]["bound_violations"]}
    assert failed == {(0, "a"), (0, "v")}
    assert rep["details"]["per_car"]["1"]["bounds_ok"]
    # a violation of 1e-7 is within tolerance, 1e-5 is not
    tr = west_drive()
    for eps, ok in ((1e-7, True), (1e-5, False)):
        bad = dataclasses.replace(tr, delta=tr.delta.copy())
        bad.delta[10] = 0.85 + eps
        rep = verify(sc, [east_drive(), bad], d_min=0.05, Ts=2.0)
        assert rep["bounds_ok"] is ok


def test_rear_axle_box_checked():
    sc = lane_scenario([EAST, WEST])
    tr = east_drive()
    out = dataclasses.replace(tr, y=tr.y - 1.3)  # rear axle at y = 2.45 < 2.5
    rep = verify(sc, [out, west_drive()], d_min=0.05, Ts=2.0)
    assert (0, "y") in {(f["vehicle"], f["signal"]) for f in rep["details"]["bound_violations"]}


def test_inconsistent_input_profile_detected_by_drift():
    sc = lane_scenario([EAST, WEST])
    tr = east_drive()
    lazy = dataclasses.replace(tr, a=tr.a * 0.9)  # the inputs do not produce these positions
    rep = verify(sc, [lazy, west_drive()], d_min=0.05, Ts=2.0)
    assert not rep["passed"] and not rep["drift_ok"]
    assert rep["max_drift"] > 0.1
    assert rep["details"]["per_car"]["0"]["max_drift"] > 0.1
    assert rep["details"]["per_car"]["1"]["max_drift"] < 1e-6
    assert any("drifts" in p for p in rep["problems"])


def test_stay_car_blocks_later_path_leave_car_does_not():
    for mark, ok in (("stay", False), ("leave", True)):
        blocker = car(1, ((7, 1), (6, 1)), ((7, 1), (6, 1)), on_arrival=mark)
        sc = lane_scenario([EAST, blocker])
        stand = parked(1, (16.25, 3.75, 0.0), T=1.0)  # its horizon ends at t = 1 s, before car 0 gets there
        rep = verify(sc, [east_drive(), stand], d_min=0.05, Ts=2.0)
        assert rep["passed"] is ok, rep["problems"]
        if mark == "stay":
            assert rep["min_clearance_vehicles"] < 0
            assert rep["details"]["worst_vehicles"]["after_end"] == [False, True]
        else:
            assert rep["min_clearance_vehicles"] > 5  # compared only while both exist (t <= 1 s)


def test_goal_not_reached_and_not_at_rest():
    sc = lane_scenario([EAST, WEST])
    short = straight_drive(0, (3.75, 3.75, 0.0), 14.0)
    rep = verify(sc, [short, west_drive()], d_min=0.05, Ts=2.0)
    assert not rep["goals_ok"] and not rep["passed"]
    assert rep["details"]["per_car"]["0"]["goal"]["rear_in_back_cell"] is False
    tr = east_drive()
    rolling = dataclasses.replace(tr, v=tr.v.copy())
    rolling.v[-1] = 0.3
    g = verify(sc, [rolling, west_drive()], d_min=0.05, Ts=2.0)["details"]["per_car"]["0"]["goal"]
    assert g["at_rest"] is False and g["ok"] is False


def test_missing_car_fails_goals():
    sc = lane_scenario([EAST, WEST])
    rep = verify(sc, [east_drive()], d_min=0.05, Ts=2.0)
    assert not rep["passed"] and not rep["goals_ok"]
    assert rep["min_clearance_vehicles"] is None


def test_coarse_sampling_is_refused():
    sc = lane_scenario([EAST, WEST])
    tr = east_drive()
    coarse = CarTrajectory(id=0, **{k: getattr(tr, k)[::4] for k in ("t", "x", "y", "psi", "v", "delta",
                                                                    "a", "omega")})
    rep = verify(sc, [coarse, west_drive()], d_min=0.05, Ts=2.0)  # 0.2 s > Ts / 20 = 0.1 s
    assert not rep["sampling_ok"] and not rep["passed"]
    assert any("too coarse" in p for p in rep["problems"])
    rep = verify(sc, [east_drive(), west_drive()], d_min=0.05)  # no Ts: said, not failed
    assert rep["passed"] and any("Ts not given" in p for p in rep["problems"])


def test_bad_arrays_raise_clear_errors():
    sc = lane_scenario([EAST, WEST])
    tr = east_drive()
    with pytest.raises(VerifyInputError, match="car 0: x has shape"):
        verify(sc, [dataclasses.replace(tr, x=tr.x[:-1])], Ts=2.0)
    nan = dataclasses.replace(tr, v=tr.v.copy())
    nan.v[3] = np.nan
    with pytest.raises(VerifyInputError, match="NaN"):
        verify(sc, [nan], Ts=2.0)
    with pytest.raises(VerifyInputError, match="not a car"):
        verify(sc, [dataclasses.replace(tr, id=7)], Ts=2.0)
    with pytest.raises(TypeError, match="unknown option"):
        verify(sc, [tr], Ts=2.0, hold_on=True)


def test_summary_lines():
    sc = lane_scenario([EAST, WEST])
    rep = verify(sc, [east_drive(), west_drive(y=3.75)], d_min=0.05, Ts=2.0)
    lines = summary_lines(rep)
    assert lines[0].startswith("verification FAILED")
    assert any("cars 0 and 1" in ln for ln in lines)


def test_inputs_held_per_element_off_the_sample_grid():
    """The NLP holds its inputs per finite element (h = 0.57 s here, not a multiple of dt = 0.05 s)."""
    h, fine, T = 0.57, 0.01, 5.7
    tt = np.arange(int(round(T / fine)) + 1) * fine
    j = np.minimum(np.floor(tt / h + 1e-9).astype(int), 9)
    rng = np.random.default_rng(3)
    a_el, w_el = rng.uniform(-1.2, 1.2, 10), rng.uniform(-0.5, 0.5, 10)
    truth = simulate(0, 5.0, 5.0, 0.3, a_el[j], w_el[j], fine, substeps=8)
    sub = slice(None, None, 5)  # the 0.05 s resample of the exact solution
    tr = CarTrajectory(id=0, **{k: getattr(truth, k)[sub] for k in ("t", "x", "y", "psi", "v", "delta", "a",
                                                                   "omega")})
    per_sample = integrate_inputs(tr, 2.5)
    per_element = integrate_inputs(tr, 2.5, period=h)
    d_sample = np.max(np.hypot(per_sample["x"] - tr.x, per_sample["y"] - tr.y))
    d_element = np.max(np.hypot(per_element["x"] - tr.x, per_element["y"] - tr.y))
    assert d_element < 1e-6
    assert d_sample > 100 * d_element  # holding per sample is only approximate here
    sc = lane_scenario([EAST, WEST])
    rep = verify(sc, [tr], Ts=2.75, hold_period=h)
    assert rep["details"]["per_car"]["0"]["dynamics"]["max_drift"] < 1e-6


def test_clearance_series_matches_the_report():
    blocker = car(1, ((7, 1), (6, 1)), ((7, 1), (6, 1)), on_arrival="stay")
    sc = lane_scenario([EAST, blocker])
    trajs = [east_drive(), parked(1, (16.25, 3.75, 0.0), T=1.0)]
    static, pairs = clearance_series(sc, trajs)
    rep = verify(sc, trajs, Ts=2.0)
    assert min(d.min() for _, d in static.values()) == pytest.approx(rep["min_clearance_static"], abs=1e-6)
    t, d = pairs[(0, 1)]
    assert t[-1] == pytest.approx(east_drive().t[-1])  # the stay car is compared until the end
    assert d.min() == pytest.approx(rep["min_clearance_vehicles"], abs=1e-6)


def test_wrong_start_detected():
    sc = lane_scenario([EAST, WEST])
    tr = east_drive()
    moved = dataclasses.replace(tr, x=tr.x + 0.5)  # consistent dynamics, but not from the start cells
    rep = verify(sc, [moved, west_drive()], d_min=0.05, Ts=2.0)
    assert not rep["starts_ok"] and not rep["passed"]
    assert rep["details"]["per_car"]["0"]["start"]["position_error"] == pytest.approx(0.5)
    assert any("start pose" in p for p in rep["problems"])


# -- v and delta against the poses, on real solutions --------------------------------------------------
SOLVED = ("solved_1v_diagonal.json", "solved_2v_conflict.json")  # cr-opt solve of opt_1v_diagonal / 2v_conflict


def solved(name):
    from opt_helpers import DATA

    from cr_opt.trajectories import load_trajectories

    T = load_trajectories(DATA / name)
    return T, {"d_min": T.config["d_min"], "Ts": T.Ts, "hold_period": T.input_hold["period"]}


@pytest.mark.parametrize("name", SOLVED)
def test_real_solutions_pass_the_kinematics_check(name):
    T, kw = solved(name)
    rep = verify(T.scenario, T.vehicles, **kw)
    assert rep["passed"] and rep["kinematics_ok"], rep["problems"]
    assert rep["max_speed_error"] < 0.01 and rep["max_yaw_rate_error"] < 0.01
    for vid in T.vehicles:
        k = rep["details"]["per_car"][str(vid)]["kinematics"]
        assert k["ok"] and k["max_side_speed"] < 0.01 and k["speed_tol"] >= 0.05


FAULTS = {
    "v negated": lambda tr: dataclasses.replace(tr, v=-tr.v),
    "v zeroed": lambda tr: dataclasses.replace(tr, v=np.zeros_like(tr.v)),
    "v x1.5": lambda tr: dataclasses.replace(tr, v=1.5 * tr.v),
    "delta halved": lambda tr: dataclasses.replace(tr, delta=0.5 * tr.delta),
}


@pytest.mark.parametrize("name", SOLVED)
@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_planted_speed_and_steering_faults_fail(name, fault):
    T, kw = solved(name)
    car = max(T.vehicles, key=lambda i: np.abs(np.diff(np.unwrap(T.vehicles[i].psi))).sum())  # the one that turns
    trajs = {i: (FAULTS[fault](tr) if i == car else tr) for i, tr in T.vehicles.items()}
    rep = verify(T.scenario, trajs, **kw)
    assert not rep["passed"] and not rep["kinematics_ok"]
    assert not rep["details"]["per_car"][str(car)]["kinematics"]["ok"]
    assert all(rep["details"]["per_car"][str(i)]["kinematics"]["ok"] for i in trajs if i != car)
    # the other checks do not see it: positions and inputs are untouched, the drift stays tiny
    assert rep["drift_ok"] and rep["clearance_ok"] and rep["starts_ok"]
    big = rep["max_speed_error"] > 0.5 if fault.startswith("v") else rep["max_yaw_rate_error"] > 0.1
    assert big, (rep["max_speed_error"], rep["max_yaw_rate_error"])
    assert any(f"car {car}: v and delta disagree with its poses" in p for p in rep["problems"])
    assert "v/delta DISAGREE" in summary_lines(rep)[0]


def test_a_short_local_speed_fault_is_caught():
    T, kw = solved("solved_2v_conflict.json")
    tr = T.vehicles[0]
    k = int(np.argmax(np.abs(tr.v)))
    v = tr.v.copy()
    v[k - 2:k + 3] = 0.0  # a quarter of a second of "standing still" while the poses move on
    rep = verify(T.scenario, {**T.vehicles, 0: dataclasses.replace(tr, v=v)}, **kw)
    assert not rep["kinematics_ok"] and rep["max_speed_error"] > 1.0
    assert tr.t[k - 3] - 1e-6 <= rep["details"]["per_car"]["0"]["kinematics"]["t_speed"] <= tr.t[k + 2] + 1e-6
