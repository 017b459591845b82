"""cr-lots: determinism, every file loads, the variety of a suite, the sanity rules, bad options, pictures."""

import json
import math
from collections import Counter

import pytest
import yaml
from PIL import Image

from cr_opt.lots import (
    GOAL_KINDS,
    Car,
    generate_lot,
    lot_problems,
    lot_scenario,
    main,
    max_free_cells,
    min_free_cells,
)
from cr_opt.scenario import load_scenario

SUITE = 40  # lots of seed 0 checked for variety


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    out = tmp_path_factory.mktemp("lots")
    assert main(["-n", str(SUITE), "--seed", "0", "--cars", "3-5", "-o", str(out)]) == 0
    return out, json.loads((out / "index.json").read_text())


def test_same_command_same_bytes_and_lot_k_independent_of_n(tmp_path, suite):
    out, _ = suite
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["-n", "6", "--seed", "0", "--cars", "3-5", "-o", str(a)]) == 0
    assert main(["-n", "6", "--seed", "0", "--cars", "3-5", "-o", str(b)]) == 0
    files = sorted(p.name for p in a.iterdir())
    assert files == sorted(p.name for p in b.iterdir()) and len(files) == 7
    for name in files:
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    # lot k is the same in a 6-lot and a 40-lot run
    for name in files:
        if name != "index.json":
            assert (a / name).read_bytes() == (out / name).read_bytes(), name
    small, big = json.loads((a / "index.json").read_text()), json.loads((out / "index.json").read_text())
    assert small["lots"] == big["lots"][:6]
    # another seed gives other lots
    c = tmp_path / "c"
    assert main(["-n", "2", "--seed", "1", "--cars", "3-5", "-o", str(c)]) == 0
    assert (c / "lot_s1_000.yaml").read_text().split("name:")[1] != (a / "lot_s0_000.yaml").read_text().split(
        "name:")[1]


def test_index_format(suite):
    out, index = suite
    assert index["format"] == "cr-lots/1" and index["seed"] == 0
    assert index["options"] == {"n": SUITE, "cars": [3, 5], "png": False}
    assert [e["index"] for e in index["lots"]] == list(range(SUITE))
    for e in index["lots"]:
        assert (out / e["file"]).exists() and e["name"] == e["file"].removesuffix(".yaml")
        assert set(e) >= {"file", "name", "cars", "kind", "params", "vehicles", "goals"}
        assert e["cars"] == len(e["vehicles"]) and sum(e["goals"].values()) == e["cars"]
        assert {"width", "height", "aisles", "banks", "connection"} <= set(e["params"])


def test_every_file_loads_and_is_sound(suite):
    out, index = suite
    for e in index["lots"]:
        path = out / e["file"]
        raw = yaml.safe_load(path.read_text())
        assert "obstacles" not in raw and "bounds" not in raw  # derived by the loader
        sc = load_scenario(path)
        assert 3 <= sc.n_vehicles <= 5 and sc.n_vehicles == e["cars"]
        assert 8 <= sc.width <= 18
        assert sc.obstacles and sc.bounds
        starts = [c for v in sc.vehicles for c in (v.start.front, v.start.back)]
        assert len(starts) == len(set(starts)), e["file"]
        stays = [c for v in sc.vehicles if v.on_arrival == "stay" for c in (v.goal.front, v.goal.back)]
        assert len(stays) == len(set(stays)), e["file"]
        aisle_rows = {y for a in e["params"]["aisles"] for y in range(a["rows"][0], a["rows"][1] + 1)}
        start_of = {v.id: v.start for v in sc.vehicles}
        for v, meta in zip(sc.vehicles, e["vehicles"]):
            assert v.start != v.goal
            assert all(not sc.is_wall(c) for c in (v.goal.front, v.goal.back, v.start.front, v.start.back))
            assert meta["on_arrival"] == v.on_arrival
            if meta["goal"] == "leave":
                # the aisle's two end cells at the map's edge, heading out
                assert v.on_arrival == "leave" and v.goal.front[1] == v.goal.back[1] in aisle_rows
                assert v.goal.front[0] in (0, sc.width - 1)
                assert abs(v.goal.front[0] - v.goal.back[0]) == 1
                assert (v.goal.front[0] == 0) == (v.goal.back[0] == 1)
            else:
                assert v.on_arrival == "stay"
                x = v.goal.front[0]
                assert v.goal.back[0] == x and not {v.goal.front[1], v.goal.back[1]} & aisle_rows
                ys = sorted((v.goal.front[1], v.goal.back[1]))
                # deep in a slot: a wall beyond one end, the way in beyond the other
                assert sc.is_wall((x, ys[1] + 1)) != sc.is_wall((x, ys[0] - 1)), (e["file"], v.id)
            if meta["goal"] == "swap":
                assert any(v.goal in (s, type(s)(s.back, s.front)) and j != v.id for j, s in start_of.items())
            if meta["start"].startswith("aisle"):
                assert v.start.front[1] == v.start.back[1] in aisle_rows
                east = v.start.front[0] > v.start.back[0]
                assert meta["start"] == ("aisle-east" if east else "aisle-west")
            else:
                assert v.start.front[0] == v.start.back[0]


def test_a_suite_has_every_kind_and_goal(suite):
    _, index = suite
    lots = index["lots"]
    assert {e["kind"] for e in lots} == {"one-aisle/through", "one-aisle/dead-end", "one-aisle/closed",
                                         "two-aisles/cross", "two-aisles/end"}
    goals = Counter(v["goal"] for e in lots for v in e["vehicles"])
    assert set(goals) == set(GOAL_KINDS) and min(goals.values()) >= 10
    starts = Counter(v["start"] for e in lots for v in e["vehicles"])
    assert set(starts) == {"nose-in", "nose-out", "aisle-east", "aisle-west"}
    aisles = [a for e in lots for a in e["params"]["aisles"]]
    assert {a["height"] for a in aisles} == {1, 2}
    assert {end for a in aisles for end in a["ends"].values()} == {"open", "dead"}
    banks = [b for e in lots for b in e["params"]["banks"]]
    assert {b["side"] for b in banks} == {"above", "below"}
    assert {b["depth"] for b in banks} == {2, 3}
    # side by side (adjacent columns) and separated by walls (a gap of one wall cell)
    gaps = Counter(c1 - c0 for b in banks for c0, c1 in zip(b["columns"], b["columns"][1:]))
    assert gaps[1] > 0 and gaps[2] > 0
    assert {e["params"]["connection"]["kind"] for e in lots if e["params"]["connection"]} == {"cross", "end"}
    # every lot (of 3 or more cars) mixes its goals
    assert sum(len({v["goal"] for v in e["vehicles"]}) >= 2 for e in lots) == len(lots)
    assert Counter(e["cars"] for e in lots).keys() == {3, 4, 5}
    assert len({e["params"]["width"] for e in lots}) >= 6


@pytest.mark.parametrize("cars", [1, 2, 6, 8])
def test_car_counts_from_one_to_eight(tmp_path, cars):
    assert main(["-n", "4", "--cars", str(cars), "-o", str(tmp_path)]) == 0
    index = json.loads((tmp_path / "index.json").read_text())
    for e in index["lots"]:
        sc = load_scenario(tmp_path / e["file"])
        assert sc.n_vehicles == cars
        assert min_free_cells(cars) <= len(sc.free_cells()) <= max_free_cells(cars)


def test_sanity_checks_catch_planted_faults():
    lot = generate_lot(0, 3, (4, 4))
    assert lot_problems(lot.layout, lot.cars) == []
    a = lot.cars[0]

    def with_car(k, **kw):
        cars = list(lot.cars)
        c = cars[k]
        cars[k] = Car(**{**c.__dict__, **kw})
        return cars

    assert any("start on cell" in p for p in lot_problems(lot.layout, with_car(1, start=a.start)))
    assert any("start and goal are the same" in p for p in lot_problems(lot.layout, with_car(0, goal=a.start)))
    stay = next(c for c in lot.cars if c.on_arrival == "stay")
    other = next(c for c in lot.cars if c is not stay)
    k = lot.cars.index(other)
    assert any("both stay on cell" in p for p in
               lot_problems(lot.layout, with_car(k, goal=stay.goal, on_arrival="stay")))
    wall = next((x, y) for x in range(lot.layout.width) for y in range(lot.layout.height)
                if (x, y) not in lot.layout.free and (x + 1, y) in lot.layout.free)
    assert any("not free" in p for p in lot_problems(lot.layout, with_car(0, goal=(wall, (wall[0] + 1, wall[1])))))
    assert any("not 8-neighbours" in p for p in
               lot_problems(lot.layout, with_car(0, goal=(a.goal[0], (a.goal[0][0] + 2, a.goal[0][1])))))


def test_stay_goal_cutting_a_corridor_is_refused():
    lot = generate_lot(0, 0, (3, 3))
    lay = lot.layout
    # a lot that is a one-cell corridor with a car parked across it
    corridor = {(x, 1) for x in range(1, 9)}
    lay2 = type(lay)(**{**lay.__dict__, "free": corridor, "width": 10, "height": 3})
    cars = [Car(0, ((2, 1), (1, 1)), ((8, 1), (7, 1)), "leave", "aisle-east", "leave"),
            Car(1, ((5, 1), (4, 1)), ((6, 1), (5, 1)), "stay", "aisle-east", "stay")]
    assert any("cut the lot in two" in p for p in lot_problems(lay2, cars))
    cars[1] = Car(1, ((5, 1), (4, 1)), ((8, 1), (7, 1)), "stay", "aisle-east", "stay")  # at the far end
    cars[0] = Car(0, ((2, 1), (1, 1)), ((6, 1), (5, 1)), "stay", "aisle-east", "stay")
    assert lot_problems(lay2, cars) == []


@pytest.mark.parametrize("args,words", [
    (["--cars", "0"], "--cars: '0': a lot needs at least 1 car"),
    (["--cars", "5-3"], "--cars: '5-3': the range is empty"),
    (["--cars", "9"], "at most 8 cars"),
    (["--cars", "three"], "expected N or A-B"),
    (["-n", "0"], "-n: 0: give at least one lot"),
    (["-n", "x"], "argument -n: invalid int value"),
    (["--seed", "-1"], "--seed: -1"),
])
def test_bad_options_one_line_exit_2(tmp_path, capsys, args, words):
    assert main([*args, "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("cr-lots: error: ") and words in err, err
    assert not (tmp_path / "out").exists()


def test_output_that_is_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("x")
    assert main(["-n", "1", "-o", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is a file, not a folder" in err and str(f) in err
    assert f.read_text() == "x"
    assert main(["-n", "1"]) == 2  # -o is required
    assert "-o" in capsys.readouterr().err


def test_progress_lines_and_pngs(tmp_path, capsys):
    assert main(["-n", "2", "--seed", "3", "--cars", "4", "-o", str(tmp_path), "--png"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [ln.split(":")[0] for ln in out[:2]] == ["lot 1/2", "lot 2/2"]
    assert "4 cars" in out[0] and out[-1].startswith("wrote 2 lots")
    index = json.loads((tmp_path / "index.json").read_text())
    for e in index["lots"]:
        png = tmp_path / e["png"]
        with Image.open(png) as im:
            w, h = im.size
            sc = load_scenario(tmp_path / e["file"])
            assert w > h * 0.8 * sc.width / sc.height  # the lot's shape, plus a legend at the side
            assert im.getextrema() != ((255, 255), (255, 255), (255, 255))  # not blank
        assert png.stat().st_size < 200_000


def test_lot_is_a_pure_function_of_seed_and_index():
    a, b = generate_lot(7, 5, (3, 5)), generate_lot(7, 5, (3, 5))
    assert a.layout.rows() == b.layout.rows() and a.cars == b.cars
    assert generate_lot(7, 6, (3, 5)).layout.rows() != a.layout.rows()
    assert math.isfinite(a.attempts)


def test_some_lots_have_a_joint_plan():
    """The grid planner (cr_torchrl) finds a joint plan for small lots; the benchmark measures the rest."""
    from cr_torchrl.planner import check_strategies, plan

    for k in (3, 8, 16):
        lot = generate_lot(0, k, (3, 3))
        res = plan(lot_scenario(lot), time_budget_s=10.0)
        assert res.found, (k, res.summary())
        assert check_strategies(res.strategies).ok


def test_cr_lots_never_imports_torch(tmp_path):
    import subprocess
    import sys

    code = ("import sys, cr_opt.lots; cr_opt.lots.main(['-n', '1', '--png', '-o', sys.argv[1]]); "
            "assert 'torch' not in sys.modules and 'cr_torchrl' not in sys.modules, 'torch imported'")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
