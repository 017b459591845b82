"""The PettingZoo env, its TorchRL wrapping, and the batched env's parity with it."""

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test
from tensordict import TensorDict
from torchrl.data import Composite
from torchrl.envs.utils import check_env_specs, step_mdp

from cr_torchrl import parallel_env
from cr_torchrl.envs.batched import BatchedParkingEnv
from cr_torchrl.envs.wrap import make_pettingzoo_env, wrap
from cr_torchrl.grid.render import PALETTE, SLOT_RGB, goal_stencil
from cr_torchrl.grid.rules import BODY

ORANGE_F, ORANGE_B = SLOT_RGB[0]
CYAN_F = SLOT_RGB[1][0]


def test_parallel_api_and_seed():
    parallel_api_test(parallel_env("parking_4v"), num_cycles=200)
    parallel_seed_test(lambda: parallel_env("parking_3v", pixels_per_cell=2), num_cycles=200)


def test_parallel_api_under_body_rules():
    env = parallel_env("parking_4v", pixels_per_cell=2, rules="body")
    assert env.core.rules.name == "body" and env.core.rules.no_handover
    parallel_api_test(env, num_cycles=200)
    parallel_seed_test(lambda: parallel_env("parking_3v", pixels_per_cell=2, rules="body"), num_cycles=200)


def test_rules_option():
    assert parallel_env("parking_1v").core.rules.name == "plain"  # the paper's rules by default
    env = parallel_env("parking_2v", rules="body", body_clearance=0.5, obstacle_clearance=0.1)
    assert (env.core.rules.body_clearance, env.core.rules.obstacle_clearance) == (0.5, 0.1)
    b = BatchedParkingEnv("parking_2v", num_envs=2, pixels_per_cell=2, rules="body")
    assert b.core.rules == BODY
    with pytest.raises(ValueError, match="rules: unknown value 'physics'; use one of"):
        parallel_env("parking_1v", rules="physics")
    with pytest.raises(ValueError, match="rules: unknown value"):
        BatchedParkingEnv("parking_1v", num_envs=2, rules="Body")
    with pytest.raises(ValueError, match="obstacle_clearance must be a distance >= 0"):
        parallel_env("parking_1v", rules="body", obstacle_clearance=-1)


def test_observations_paper_size_and_ego_colours():
    env = parallel_env("parking_4v", pixels_per_cell=10, channels_first=False)
    obs, infos = env.reset(seed=0)
    assert obs["vehicle_0"].shape == (140, 140, 3) and obs["vehicle_0"].dtype == np.uint8

    def px(img, cell):  # centre pixel of a cell, image row 0 = top = y 13
        return tuple(img[(13 - cell[1]) * 10 + 5, cell[0] * 10 + 5])

    o0, o1 = obs["vehicle_0"], obs["vehicle_1"]
    assert px(o0, (6, 8)) == ORANGE_F and px(o0, (6, 7)) == ORANGE_B  # car 0 sees itself orange
    assert px(o0, (8, 7)) == CYAN_F  # and car 1 in the first other colour
    assert px(o1, (8, 7)) == ORANGE_F and px(o1, (6, 8)) == CYAN_F
    assert px(o0, (0, 0)) == (0, 0, 255) and px(o0, (3, 6)) == (0, 0, 0)
    # car 0's goal (12,6)/(11,6): a disc in its colours; the cell corners stay black
    assert px(o0, (12, 6)) == ORANGE_F and px(o0, (11, 6)) == ORANGE_B
    assert tuple(o0[(13 - 6) * 10, 12 * 10]) == (0, 0, 0)
    assert infos["vehicle_1"]["front"].tolist() == [8, 7] and infos["vehicle_1"]["back"].tolist() == [9, 7]


def test_colour_follows_order_among_cars_on_the_map():
    # after car 0 leaves, car 2 takes cyan in car 1's ... car 3's view
    env = parallel_env("parking_4v", pixels_per_cell=10, channels_first=False)
    env.reset()
    st = env.state_
    st.done[0, 0], st.present[0, 0] = True, False
    obs = env.renderer.render(st)[0]
    img3 = obs[3]

    def px(cell):
        return tuple(img3[(13 - cell[1]) * 10 + 5, cell[0] * 10 + 5])

    assert px((8, 7)) == CYAN_F  # car 1: first other car on the map
    assert px((6, 5)) == SLOT_RGB[2][0]  # car 2: second
    assert px((6, 8)) == (0, 0, 0)  # car 0 is gone


@pytest.mark.parametrize("ppc", [2, 3, 4])
def test_compact_resolution_tells_car_from_goal(ppc):
    sten = goal_stencil(ppc)
    assert sten.any() and not sten.all()
    env = parallel_env("parking_4v", pixels_per_cell=ppc, channels_first=False)
    obs, _ = env.reset()
    o = obs["vehicle_0"]
    car = o[(13 - 8) * ppc:(14 - 8) * ppc, 6 * ppc:7 * ppc]  # car 0 front cell: all orange
    goal = o[(13 - 6) * ppc:(14 - 6) * ppc, 12 * ppc:13 * ppc]  # car 0 goal front cell: partly black
    assert (car == ORANGE_F).all(-1).all()
    assert not (goal == ORANGE_F).all(-1).all() and (goal == ORANGE_F).all(-1).any()


def test_pixels_per_cell_one_is_refused():
    with pytest.raises(ValueError, match="pixels_per_cell"):
        parallel_env("parking_1v", pixels_per_cell=1)


def test_unknown_option_is_refused():
    with pytest.raises(TypeError, match="unknown env option"):
        parallel_env("parking_1v", pixel_per_cell=2)


def test_render_modes():
    env = parallel_env("parking_2v", pixels_per_cell=2, render_mode="rgb_array")
    env.reset()
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[0] >= 140


# a corridor where cars reach their goals in one or two moves, so that random play finishes cars often
NEAR = {"name": "near", "map": ["#######", ".......", "...#..."],
        "vehicles": [{"id": 0, "start": {"front": [2, 1], "back": [1, 1]}, "goal": {"front": [3, 1], "back": [2, 1]}},
                     {"id": 1, "start": {"front": [4, 0], "back": [5, 0]}, "goal": {"front": [4, 1], "back": [5, 0]},
                      "on_arrival": "stay"},
                     {"id": 2, "start": {"front": [0, 0], "back": [1, 0]}, "goal": {"front": [0, 1], "back": [1, 0]}}]}


def test_wrapper_keeps_episode_going_after_one_car_finishes():
    env = wrap(parallel_env(NEAR, pixels_per_cell=2))
    check_env_specs(env)
    td = env.reset()
    td["agents", "action"] = torch.tensor([2, 0, 0])  # car 0 drives forward onto its goal
    out = env.step(td)
    nxt = out["next"]
    assert nxt["agents", "terminated"].flatten().tolist() == [True, False, False]
    assert nxt["agents", "mask"].tolist() == [False, True, True]
    assert not nxt["done"].item()
    assert nxt["agents", "reward"][0].item() == pytest.approx(-1 + 1e4)
    td = step_mdp(out)
    td["agents", "action"] = torch.tensor([5, 0, 0])  # the finished car's action is ignored
    nxt = env.step(td)["next"]
    assert nxt["agents", "observation"][0].abs().sum() == 0 and nxt["agents", "reward"][0].item() == 0
    assert nxt["agents", "done"].flatten().tolist() == [True, False, False]


def _leaves(spec: Composite) -> dict:
    return {k: (type(v).__name__, tuple(v.shape), v.dtype) for k, v in spec.items(True, True)}


def test_batched_env_has_the_wrapped_env_specs():
    pz = parallel_env("parking_3v", pixels_per_cell=2)
    w = wrap(pz)
    b = BatchedParkingEnv.like(pz, 5)
    check_env_specs(b)
    for name in ("full_observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec"):
        assert _leaves(getattr(w, name)) == _leaves(getattr(b, name + "_unbatched")), name
    assert w.reset_keys == b.reset_keys


@pytest.mark.parametrize("scenario,ppc,max_steps,rules", [
    (NEAR, 2, 20, "plain"), ("parking_1v", 2, 12, "plain"), ("parking_2v", 3, 25, "plain"),
    ("parking_4v", 2, 40, "plain"), ("parking_4v", 10, 15, "plain"), (NEAR, 2, 20, "body"),
    ("parking_4v", 2, 40, "body")])
def test_parity_wrapped_vs_batched(scenario, ppc, max_steps, rules):
    """Random actions: identical cells, rewards, dones, masks and observations, resets included."""
    N, steps = 3, 700 if ppc < 10 else 120
    opts = dict(pixels_per_cell=ppc, max_steps=max_steps, arrival="stay" if scenario == "parking_2v" else None,
                distance="center" if scenario == "parking_1v" else "frobenius", rules=rules)
    wrapped = [wrap(parallel_env(scenario, **opts)) for _ in range(N)]
    batched = BatchedParkingEnv(scenario, num_envs=N, **opts)
    n = batched.n_agents
    rng = np.random.default_rng(0)
    # bias towards progress so that cars do arrive: mostly forward/backward moves
    tds = [w.reset() for w in wrapped]
    tb = batched.reset()
    finished = arrived = 0
    collisions = {"plain": 0, "body": 0}
    plain = BatchedParkingEnv(scenario, num_envs=N, **{**opts, "rules": "plain"}).core
    for _ in range(steps):
        acts = torch.as_tensor(rng.choice(7, size=(N, n), p=[.1, .15, .2, .15, .15, .1, .15]))
        prev = batched.gstate.copy()
        outs = []
        for k, w in enumerate(wrapped):
            tds[k]["agents", "action"] = acts[k]
            outs.append(w.step(tds[k]))
        tb["agents", "action"] = acts
        ob = batched.step(tb)
        ref = torch.stack([o["next"] for o in outs])
        if rules == "body":  # the same moves under the plain rules, from the same cells
            collisions["plain"] += int(plain.step(prev, acts.numpy()).collided.sum())
            collisions["body"] += int(ob["next", "agents", "info", "collision"].sum())
        assert set(ref.keys(True, True)) == set(ob["next"].keys(True, True))
        for key in ref.keys(True, True):
            assert torch.equal(ref[key], ob["next"][key]), key
        done = ob["next", "done"].reshape(N)
        finished += int(done.sum())
        arrived += int((ob["next", "agents", "terminated"].squeeze(-1) & ob["agents", "mask"]).sum())
        tds = [step_mdp(o) for o in outs]
        tb = step_mdp(ob)
        if done.any():
            for k in torch.nonzero(done).flatten().tolist():
                tds[k] = wrapped[k].reset()
            tb.set("_reset", done.reshape(N, 1))
            tb = batched.reset(tb)
            for k in torch.nonzero(done).flatten().tolist():
                for key in ("observation", "mask"):
                    assert torch.equal(tds[k]["agents", key], tb["agents", key][k]), key
    assert finished > 0
    if scenario is NEAR:
        assert arrived > 20  # cars finished mid-episode, so the dead-agent conventions were compared
    if rules == "body":  # the body rules refused something the plain rules allow, in the same random play
        assert collisions["body"] > collisions["plain"]


def test_serial_copies_of_pettingzoo_env():
    env = make_pettingzoo_env("parking_2v", num_copies=2, pixels_per_cell=2)
    td = env.rollout(5)
    assert td["agents", "observation"].shape[:3] == (2, 5, 2)


def test_batched_partial_reset_only_touches_selected_copies():
    env = BatchedParkingEnv("parking_2v", num_envs=4, pixels_per_cell=2)
    td = env.reset()
    td["agents", "action"] = torch.full((4, 2), 5)  # back up: both cars move
    td = step_mdp(env.step(td))
    moved = env.gstate.front.copy()
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False], [False], [True]])}, batch_size=[4]))
    assert np.array_equal(env.gstate.front[1:3], moved[1:3])
    assert np.array_equal(env.gstate.front[0], env.core.start_front)


# eight cars parked nose to tail in two lanes of a 9 x 4 lot, every goal one step ahead
EIGHT = {"name": "eight", "map": [".........", ".........", ".........", "........."],
         "vehicles": [{"id": k, "start": {"front": [2 * (k % 4) + 1, k // 4 * 2], "back": [2 * (k % 4), k // 4 * 2]},
                       "goal": {"front": [2 * (k % 4) + 1, k // 4 * 2 + 1], "back": [2 * (k % 4), k // 4 * 2 + 1]}}
                      for k in range(8)]}


def test_eight_cars_have_distinct_colours_at_the_training_resolution():
    env = parallel_env(EIGHT, pixels_per_cell=2, channels_first=False)
    obs, _ = env.reset()
    assert len(obs) == 8 and obs["vehicle_0"].shape == (8, 18, 3)
    for k in range(8):
        img = obs[f"vehicle_{k}"]
        seen = []
        for v in EIGHT["vehicles"]:
            for part in ("front", "back"):
                x, y = v["start"][part]
                block = img[(3 - y) * 2:(4 - y) * 2, x * 2:(x + 1) * 2].reshape(-1, 3)
                assert (block == block[0]).all()  # a car cell is one flat colour, all 4 pixels of it
                seen.append(tuple(block[0]))
        assert len(set(seen)) == 16  # 8 cars x (front, back), all different, in every car's own view
        assert seen[2 * k] == SLOT_RGB[0][0] and seen[2 * k + 1] == SLOT_RGB[0][1]  # itself orange
    # the paper's colours first, then the new ones; every colour far from every other
    assert SLOT_RGB[:4] == (((255, 119, 0), (128, 60, 0)), ((0, 255, 212), (0, 140, 117)),
                            ((255, 255, 255), (128, 128, 128)), ((255, 0, 149), (128, 0, 74)))
    colours = np.unique(PALETTE.astype(float), axis=0)
    assert len(colours) == 2 + 16
    gap = np.linalg.norm(colours[:, None] - colours[None], axis=-1) + 1e9 * np.eye(len(colours))
    assert gap.min() >= 60
    b = BatchedParkingEnv(EIGHT, num_envs=2, pixels_per_cell=2)
    td = b.reset()
    assert td["agents", "observation"].shape == (2, 8, 3, 8, 18)
    nine = {**EIGHT, "vehicles": EIGHT["vehicles"] + [{"id": 8, "start": {"front": [8, 1], "back": [8, 0]},
                                                       "goal": {"front": [8, 3], "back": [8, 2]}}]}
    with pytest.raises(ValueError, match="observations have colours for at most 8 cars"):
        parallel_env(nine, pixels_per_cell=2)
