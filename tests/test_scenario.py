"""Scenario files and their validation errors."""

import copy
import math

import numpy as np
import pytest
import yaml

from cr_opt.scenario import (
    SCENARIO_DIR,
    ScenarioError,
    load_scenario,
    obstacles_from_walls,
    present_until,
    scenario_from_dict,
)

BASE = yaml.safe_load((SCENARIO_DIR / "parking_4v.yaml").read_text())


def test_parking_4v_matches_the_reference():
    s = load_scenario("parking_4v")
    assert (s.width, s.height, s.cell_size) == (14, 14, 2.5)
    assert len(s.free_cells()) == 36
    poses = [s.nominal_pose(v.start) for v in s.vehicles]
    expected = [(16.25, 18.75, math.pi / 2), (23.75, 18.75, math.pi), (16.25, 11.25, math.pi / 2),
                (11.25, 16.25, 0.0)]
    for p, e in zip(poses, expected):
        assert p == pytest.approx(e)
    goals = [s.nominal_pose(v.goal) for v in s.vehicles]
    assert goals[0] == pytest.approx((28.75, 16.25, 0.0)) and goals[1] == pytest.approx((16.25, 11.25, -math.pi / 2))
    assert [v.on_arrival for v in s.vehicles] == ["leave", "stay", "leave", "stay"]
    assert len(s.obstacles) == 6 and s.bounds == {"x": (2.5, 32.5), "y": (7.5, 27.5)}
    assert s.vehicle.front_overhang == pytest.approx(0.8)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_smaller_scenarios_are_prefixes(n):
    big, small = load_scenario("parking_4v"), load_scenario(f"parking_{n}v")
    assert small.vehicles == big.vehicles[:n] and small.map == big.map and small.obstacles == big.obstacles


def test_diagonal_nominal_pose_is_the_shared_corner():
    s = load_scenario("parking_4v")
    from cr_opt.scenario import Pose2

    x, y, psi = s.nominal_pose(Pose2(front=(7, 7), back=(6, 6)))
    assert psi == pytest.approx(math.pi / 4)
    # the cells meet at the corner (17.5, 17.5); the rear axle is wheelbase/2 behind it
    assert (x, y) == pytest.approx((17.5 - 1.25 * math.cos(math.pi / 4), 17.5 - 1.25 * math.sin(math.pi / 4)))


def test_defaults_fill_a_minimal_scenario():
    s = scenario_from_dict({"map": ["#####", "#...#", "#####"],
                            "vehicles": [{"id": 0, "start": {"front": [2, 1], "back": [1, 1]},
                                          "goal": {"front": [3, 1], "back": [2, 1]}}]})
    assert s.cell_size == 2.5 and s.vehicles[0].on_arrival == "leave"
    assert s.bounds == {"x": (2.5, 10.0), "y": (2.5, 5.0)}
    assert s.obstacles  # derived from the wall cells
    # every derived obstacle is a CCW rectangle covering wall cells only
    for poly in s.obstacles:
        (x0, y0), (x1, _), (_, y1), _ = poly
        assert x1 > x0 and y1 > y0


def test_obstacles_from_walls_cover_exactly_the_walls_next_to_free_cells():
    rows = list(BASE["map"])
    rects = obstacles_from_walls(rows, 1.0)
    covered = set()
    for (x0, y0), _, (x1, y1), _ in rects:
        covered |= {(x, y) for x in range(int(x0), int(x1)) for y in range(int(y0), int(y1))}
    s = load_scenario("parking_4v")
    for x in range(14):
        for y in range(14):
            near_free = any(not s.is_wall((x + dx, y + dy)) for dx in (-1, 0, 1) for dy in (-1, 0, 1))
            assert ((x, y) in covered) == (s.is_wall((x, y)) and near_free), (x, y)


def broken(mutate):
    d = copy.deepcopy(BASE)
    mutate(d)
    return d


@pytest.mark.parametrize("mutate,field,words", [
    (lambda d: d["map"].__setitem__(3, d["map"][3] + "#"), "map[3]", "same length"),
    (lambda d: d["map"].__setitem__(4, "######x##.####"), "map[4]", "unknown map character 'x'"),
    (lambda d: d["vehicles"][1]["start"].__setitem__("back", [10, 7]), "vehicles[1].start", "8-neighbours"),
    (lambda d: d["vehicles"][0]["goal"].update(front=[13, 6], back=[12, 6]), "vehicles[0].goal.front", "wall"),
    (lambda d: d["vehicles"][0]["goal"].update(front=[14, 6], back=[13, 6]), "vehicles[0].goal.front", "off the"),
    (lambda d: d["vehicles"][3]["start"].update(front=[6, 7], back=[5, 7]), "vehicles[3].start.front",
     "already taken by vehicles[0]"),
    (lambda d: d["vehicles"][2].__setitem__("id", 0), "vehicles[2].id", "duplicate id 0"),
    (lambda d: d["vehicles"][2].__setitem__("on_arrival", "park"), "vehicles[2].on_arrival", "unknown mark"),
    (lambda d: d.__setitem__("colour", 1), "colour", "unknown field"),
    (lambda d: d["vehicle"].__setitem__("v", [2, -2]), "vehicle.v", "not below"),
    (lambda d: d["obstacles"][0].reverse(), "obstacles[0]", "counter-clockwise"),
    (lambda d: d["obstacles"][0][1].__setitem__(0, float("nan")), "obstacles[0][1]", "not finite"),
    (lambda d: d["obstacles"][2][3].__setitem__(1, float("inf")), "obstacles[2][3]", "not finite"),
    (lambda d: d["bounds"].__setitem__("x", [2.5, float("inf")]), "bounds.x", "finite"),
    (lambda d: d["bounds"].__setitem__("y", [float("nan"), 27.5]), "bounds.y", "finite"),
    (lambda d: d["vehicle"].__setitem__("delta", [-float("inf"), 0.85]), "vehicle.delta", "finite"),
    # car 0 starts with its rear axle at (16.25, 18.75): a box up to y = 18 leaves it out
    (lambda d: d["bounds"].__setitem__("y", [7.5, 18.0]), "bounds",
     "start rear-axle point (16.25, 18.75) of vehicles[0] (id 0) lies outside x [2.5, 32.5], y [7.5, 18]"),
    # car 0's goal rear axle is at x = 28.75
    (lambda d: d["bounds"].__setitem__("x", [2.5, 28.0]), "bounds",
     "goal rear-axle point (28.75, 16.25) of vehicles[0] (id 0)"),
    # cars 1 and 3 both stay; car 3's goal now overlaps car 1's
    (lambda d: d["vehicles"][3]["goal"].update(front=[6, 4], back=[6, 5]), "vehicles[3].goal",
     "cell [6, 4] is also the goal of vehicles[1] (id 1), and both cars stay"),
])
def test_validation_errors_name_file_and_field(mutate, field, words, tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(broken(mutate)))
    with pytest.raises(ScenarioError) as e:
        load_scenario(path)
    msg = str(e.value)
    assert str(path) in msg and f": {field}:" in msg and words in msg, msg


def test_unknown_scenario_name_lists_the_known_ones():
    with pytest.raises(FileNotFoundError, match="parking_4v"):
        load_scenario("parking_9v")


def test_round_trip_through_dict():
    s = load_scenario("parking_4v")
    s2 = scenario_from_dict(s.to_dict())
    assert s2.vehicles == s.vehicles and s2.obstacles == s.obstacles and s2.vehicle == s.vehicle


def test_bounds_error_names_the_fix():
    d = broken(lambda d: d["bounds"].__setitem__("y", [12.0, 27.5]))
    with pytest.raises(ScenarioError, match=r"\(fix: widen bounds"):
        scenario_from_dict(d)


def test_stay_goals_may_share_a_cell_with_a_leave_goal_but_not_with_a_stay_goal():
    d = broken(lambda d: d["vehicles"][3]["goal"].update(front=[6, 4], back=[6, 5]))
    d["vehicles"][3]["on_arrival"] = "leave"  # it drives through and leaves: allowed
    s = scenario_from_dict(d)
    with pytest.raises(ScenarioError, match=r"on_arrival\[3\]: cell \[6, 4\] is also the goal of vehicles\[1\]"):
        s.with_arrival("stay")
    assert s.with_arrival("leave").vehicles[3].on_arrival == "leave"


def test_car_lookup_by_id():
    d = copy.deepcopy(BASE)
    for k, v in enumerate(d["vehicles"]):
        v["id"] = 10 + k
    s = scenario_from_dict(d)
    assert s.car(12) is s.vehicles[2]
    with pytest.raises(KeyError, match=r"no car with id 2 \(its cars are \[10, 11, 12, 13\]\)"):
        s.car(2)


def test_presence_rule_stay_until_the_last_end_leave_until_its_own():
    s = load_scenario("parking_4v")  # cars 0 and 2 leave, 1 and 3 stay
    ends = {0: 7.0, 1: 4.0, 2: 9.5, 3: 3.0}
    assert s.present_until(0, ends) == 7.0 and s.present_until(2, ends) == 9.5
    assert s.present_until(1, ends) == 9.5 and s.present_until(3, ends) == 9.5
    t = np.array([0.0, 3.0, 5.0, 7.0, 8.0, 9.5, 10.0])
    np.testing.assert_array_equal(s.present(0, t, ends), [1, 1, 1, 1, 0, 0, 0])
    np.testing.assert_array_equal(s.present(3, t, ends), [1, 1, 1, 1, 1, 1, 0])
    assert s.present(1, 9.5, ends) is True and s.present(0, 7.0 + 1e-12, ends) is True
    assert s.present(0, 7.01, ends) is False
    # the rule for a pair alone: both present up to the pair's own extent
    pair = {1: 4.0, 3: 3.0}
    assert min(s.present_until(1, pair), s.present_until(3, pair)) == 4.0
    assert s.vehicles[1].stays and not s.vehicles[0].stays
    assert s.vehicles[0].present_until(2.0, 5.0) == 2.0 and s.vehicles[1].present_until(2.0, 5.0) == 5.0
    assert present_until("stay", 3, 7) == 7 and present_until("leave", 3, 7) == 3  # grid steps, elements
    with pytest.raises(ValueError, match="unknown on_arrival 'park'"):
        present_until("park", 1.0, 2.0)
