"""Scenario files and their validation errors."""

import copy
import math

import pytest
import yaml

from cr_opt.scenario import SCENARIO_DIR, ScenarioError, load_scenario, obstacles_from_walls, scenario_from_dict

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
