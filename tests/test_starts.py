"""Exploring starts (env.random_start): valid, seeded, training-only."""

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test
from tensordict import TensorDict

from cr_torchrl import parallel_env
from cr_torchrl.envs.batched import BatchedParkingEnv
from cr_torchrl.envs.options import EnvOptions, build_core
from cr_torchrl.envs.starts import StartSampler
from cr_torchrl.planner.heuristics import UNREACHABLE, car_moves, pose_table


def body_core(scenario="parking_4v"):
    return build_core(scenario, EnvOptions(rules="body", pixels_per_cell=2))[0]


def at_start(core, state):
    return (state.front == core.start_front).all(-1) & (state.back == core.start_back).all(-1)


def test_zero_gives_the_scenario_start():
    core = body_core()
    st = StartSampler(core, 0.0, seed=1).reset(16)
    assert at_start(core, st).all() and not st.done.any() and (st.t == 0).all()


def test_random_starts_break_no_rule_and_every_car_can_arrive_alone():
    core = body_core()
    st = StartSampler(core, 1.0, seed=0).reset(256)
    moved = ~at_start(core, st)
    assert moved.mean() > 0.5  # most cars placed elsewhere (a rejected draw falls back to the start)
    present = np.ones(st.done.shape, dtype=bool)
    assert not core.colliding(st.front, st.back, present).any()
    assert not core.too_close(st.front, st.back, present).any()
    for b in range(0, 256, 17):
        assert core.pose_problem(st.front[b], st.back[b], present[b]) is None
    table = pose_table(core)
    for i in range(core.n):
        dist = car_moves(core, table, i).dist[table.index(st.front[:, i], st.back[:, i])]
        assert (dist < UNREACHABLE).all() and (dist > 0).all()
        goal = (st.front[:, i] == core.goal_front[i]).all(-1) & (st.back[:, i] == core.goal_back[i]).all(-1)
        assert not goal.any()


def test_same_seed_same_starts():
    core = body_core("parking_3v")
    a, b, c = (StartSampler(core, 0.5, seed=s).reset(64) for s in (7, 7, 8))
    assert np.array_equal(a.front, b.front) and np.array_equal(a.back, b.back)
    assert not np.array_equal(a.front, c.front)


def test_out_of_range_refused():
    with pytest.raises(ValueError, match="random_start must lie in"):
        EnvOptions(random_start=1.5)


def test_batched_env_seeds_its_starts_and_partial_resets_keep_other_copies():
    def make():
        env = BatchedParkingEnv("parking_4v", num_envs=32, pixels_per_cell=2, rules="body", random_start=0.5)
        env.set_seed(11)
        env.reset()
        return env

    e1, e2 = make(), make()
    assert np.array_equal(e1.gstate.front, e2.gstate.front)
    assert (~at_start(e1.core, e1.gstate)).any()
    before = e1.gstate.copy()
    which = torch.zeros(32, 1, dtype=torch.bool)
    which[:4] = True
    e1.reset(TensorDict({"_reset": which}, batch_size=[32]))
    assert np.array_equal(e1.gstate.front[4:], before.front[4:])
    assert np.array_equal(e1.gstate.back[4:], before.back[4:])


def test_pettingzoo_env_with_random_starts():
    env = parallel_env("parking_3v", pixels_per_cell=2, rules="body", random_start=0.5)
    parallel_api_test(env, num_cycles=100)
    starts = []
    for _ in range(2):
        env.reset(seed=5)
        starts.append((env.state_.front.copy(), env.state_.back.copy()))
    assert all(np.array_equal(x, y) for x, y in zip(*starts))


def test_training_config_reaches_the_train_env_only():
    from hydra import compose, initialize_config_dir

    from cr_torchrl.config import env_options, register_configs
    from cr_torchrl.train import CONF_DIR

    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["env.random_start=0.3"])
    assert env_options(cfg).random_start == 0.3
    assert env_options(cfg, eval=True).random_start == 0.0  # evaluation and cr-rollout: the scenario's start
