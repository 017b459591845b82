"""The cr-trajectories/1 file: round trip, the fixed keys, validation errors naming file and field."""

import copy
import json
import math

import numpy as np
import pytest

from cr_opt.result import StageRecord
from cr_opt.synthetic import car, lane_scenario, make_result, straight_drive
from cr_opt.trajectories import (
    FORMAT,
    TrajectoriesError,
    load_trajectories,
    result_to_dict,
    validate_trajectories_dict,
    write_trajectories,
)
from cr_opt.verify import verify

EAST = car(0, ((2, 1), (1, 1)), ((9, 1), (8, 1)))
WEST = car(1, ((11, 2), (12, 2)), ((4, 2), (5, 2)), on_arrival="stay")


def _result(**kw):
    sc = lane_scenario([EAST, WEST])
    trajs = {0: straight_drive(0, (3.75, 3.75, 0.0), 17.5),
             1: straight_drive(1, (31.25, 6.25, math.pi), 17.5, t0=1.0)}
    res = make_result(sc, trajs, Ts=2.0, progressive={"guided": trajs}, **kw)
    res.verification = verify(sc, trajs, d_min=0.05, Ts=2.0)
    return res


def test_round_trip_keeps_the_format_keys_and_arrays(tmp_path):
    res = _result()
    path = write_trajectories(tmp_path / "trajectories.json", res, config={"dt": 0.05}, input_period=0.4)
    raw = json.loads(path.read_text())
    for key in ("format", "scenario", "status", "Ts", "dt", "vehicles", "stages", "verification"):
        assert key in raw
    assert raw["format"] == FORMAT and raw["status"] == "solved" and raw["Ts"] == 2.0
    assert set(raw["vehicles"][0]) == {"id", "t", "x", "y", "psi", "v", "delta", "a", "omega"}
    assert raw["verification"]["passed"] is True
    assert raw["stages"][1] == {"name": "joint", "vehicle": None, "status": "Solve_Succeeded", "success": True,
                                "iterations": 12, "seconds": 0.5, "objective": 1.0}
    loaded = load_trajectories(path)
    assert loaded.solved and loaded.dt == 0.05 and loaded.input_hold == {"period": 0.4}
    assert loaded.config == {"dt": 0.05}
    assert loaded.strategies["format"] == "cr-strategies/1"
    assert loaded.scenario.vehicles[1].on_arrival == "stay"
    for vid, tr in res.trajectories.items():
        for k in ("t", "x", "y", "psi", "v", "delta", "a", "omega"):
            np.testing.assert_array_equal(getattr(loaded.vehicles[vid], k), getattr(tr, k))
    assert set(loaded.progressive["guided"]) == {0, 1}
    # a car with a shorter horizon ends earlier
    assert loaded.vehicles[0].end_time < loaded.vehicles[1].end_time
    assert not list(tmp_path.glob(".*tmp"))  # the atomic writer left nothing behind


def test_failed_status_with_partial_cars_is_valid(tmp_path):
    res = _result(status="failed:joint")
    res.Ts = None
    res.trajectories.pop(1)
    res.stages.append(StageRecord(name="joint", status="Maximum_Iterations_Exceeded", success=False))
    loaded = load_trajectories(write_trajectories(tmp_path / "t.json", res))
    assert loaded.status == "failed:joint" and loaded.Ts is None and set(loaded.vehicles) == {0}
    assert loaded.stages[-1]["status"] == "Maximum_Iterations_Exceeded"


def _good():
    return result_to_dict(_result())


@pytest.mark.parametrize("mutate, field, text", [
    (lambda d: d.update(format="cr-strategies/1"), "format", "expected 'cr-trajectories/1'"),
    (lambda d: d.pop("stages"), "stages", "missing"),
    (lambda d: d.update(status="done"), "status", "failed:<stage>"),
    (lambda d: d.update(Ts=-1), "Ts", "positive number"),
    (lambda d: d["vehicles"][0]["x"].pop(), "vehicles[0].x", "samples but t has"),
    (lambda d: d["vehicles"][0].pop("omega"), "vehicles[0].omega", "missing"),
    (lambda d: d["vehicles"][0].update(id=9), "vehicles[0].id", "not a car"),
    (lambda d: d["vehicles"][1]["t"].__setitem__(5, 0.26), "vehicles[1].t[5]", "differs from dt"),
    (lambda d: d["vehicles"][0]["v"].__setitem__(3, "fast"), "vehicles[0].v", "list of numbers"),
    (lambda d: d["vehicles"].pop(), "vehicles", "needs every car"),
    (lambda d: d["scenario"].pop("map"), "scenario.map", "missing"),
    (lambda d: d["verification"].update(passed="yes"), "verification.passed", "true or false"),
    (lambda d: d["stages"].append({"name": 3}), "stages[2]", "name and status"),
])
def test_validation_errors_name_file_and_field(mutate, field, text):
    d = copy.deepcopy(_good())
    mutate(d)
    with pytest.raises(TrajectoriesError) as e:
        validate_trajectories_dict(d, source="out/trajectories.json")
    assert e.value.field == field
    assert str(e.value).startswith(f"out/trajectories.json: {field}: ")
    assert text in str(e.value)


def test_a_shorter_last_step_is_allowed():
    d = copy.deepcopy(_good())
    car0 = d["vehicles"][0]
    car0["t"][-1] = car0["t"][-2] + 0.02  # the horizon is not on the dt grid
    assert validate_trajectories_dict(d).vehicles[0].end_time == pytest.approx(car0["t"][-1])
    car0["t"][-1] = car0["t"][-2] + 0.07
    with pytest.raises(TrajectoriesError, match="differs from dt"):
        validate_trajectories_dict(d)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_trajectories(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(TrajectoriesError, match="bad.json: <file>: not valid JSON"):
        load_trajectories(bad)


def test_invalid_data_is_never_written(tmp_path):
    d = _good()
    d["vehicles"][0]["y"] = d["vehicles"][0]["y"][:-3]
    target = tmp_path / "trajectories.json"
    with pytest.raises(TrajectoriesError):
        write_trajectories(target, d)
    assert not target.exists() and not list(tmp_path.iterdir())
