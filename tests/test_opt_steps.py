"""The step check: a grid step that no car body can drive is found early and named."""

import numpy as np
import pytest

from cr_opt.config import OptConfig
from cr_opt.guide import car_guide
from cr_opt.scenario import Pose2, scenario_from_dict
from cr_opt.solve import solve
from cr_opt.stages.steps import check_steps
from cr_opt.strategies import Strategies

# a generated lot (cr-lots seed 100, lot 9) with one of its cars and the planner's plan for it (the grid
# rules without the move check): a one-cell aisle at y = 4 between slot banks, walled by wall cells (the
# obstacles come from the walls). The car stands nose-in deep in the lower bank; its first move reverses
# diagonally out of the slot, where the wall beside it leaves the body no room.
LOT = {"name": "reverse_out_of_slot", "cell_size": 2.5,
       "map": ["###########", "##...#..###", "##...#..###", "##...#..###", "..........#",
               "##....##..#", "##....##..#", "##....##..#", "###########"],
       "vehicles": [{"id": 0, "start": {"front": [5, 1], "back": [5, 2]},
                     "goal": {"front": [4, 6], "back": [4, 7]}, "on_arrival": "stay"}]}
PLAN = [((5, 1), (5, 2)), ((5, 2), (4, 3)), ((5, 2), (4, 3)), ((4, 3), (4, 4)), ((4, 4), (4, 5)), ((4, 5), (4, 6)),
        ((4, 6), (4, 7))]
STRAIGHT = [((5 - k, 4), (6 - k, 4)) for k in range(6)]  # along the aisle, driven straight west


def _strategies(states, start=None):
    lot = dict(LOT)
    if start is not None:
        lot["vehicles"] = [{**LOT["vehicles"][0], "start": start}]
    sc = scenario_from_dict(lot)
    poses = [Pose2(f, b) for f, b in states]
    arrived = poses[-1] == sc.vehicles[0].goal
    return Strategies(scenario=sc, states={0: poses}, arrived={0: arrived}, source={"kind": "manual"})


def test_an_undrivable_step_is_named_before_the_joint_stage():
    s = _strategies(PLAN)
    r = solve(s, OptConfig(degree=3, elements_per_step=3))
    assert r.status in ("failed:guided", "failed:obca")
    assert [p["car"] for p in r.problems] == [0] and r.problems[0]["step"] == 1
    reason = r.problems[0]["reason"]
    assert "backward from front [5, 1] back [5, 2] to front [5, 2] back [4, 3]" in reason
    assert "obstacle" in reason and "cannot be driven" in reason
    assert not any(rec.name == "joint" for rec in r.stages)  # stopped early
    assert any(rec.name.endswith("_steps") for rec in r.stages)
    assert r.trajectories and r.verification is not None  # the best it has is still returned


def test_drivable_steps_pass_the_check():
    s = _strategies(STRAIGHT, start={"front": [5, 4], "back": [6, 4]})
    cfg = OptConfig(degree=3, elements_per_step=3)
    g = car_guide(s.scenario, s.states[0], 0, cfg)
    verdicts = check_steps(s.scenario, g, s.states[0], cfg, obstacles=True)
    assert len(verdicts) == 5 and all(v.drivable for v in verdicts), [v.reason for v in verdicts]
    assert all(v.slack <= cfg.clearance_margin / 2 for v in verdicts)


def test_the_check_can_be_switched_off():
    s = _strategies(PLAN)
    r = solve(s, OptConfig(degree=3, elements_per_step=3, step_check=None, time_limit=60))
    assert not r.problems and not any(rec.name.endswith("_steps") for rec in r.stages)
    assert not r.solved


@pytest.mark.parametrize("obstacles", [False, True])
def test_a_step_checked_without_obstacles_ignores_them(obstacles):
    s = _strategies(PLAN)
    cfg = OptConfig(degree=3, elements_per_step=3)
    g = car_guide(s.scenario, s.states[0], 0, cfg)
    v = check_steps(s.scenario, g, s.states[0], cfg, obstacles=obstacles)[0]
    assert v.step == 1
    # the reversing diagonal is within the kinematics (drivable without obstacles), not clear of the walls
    assert v.drivable is (not obstacles)
    if obstacles:
        assert v.slack > 0.1 and np.isfinite(v.slack)
