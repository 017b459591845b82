"""The Q-network pieces: the fixed cell decoder, the shared CNN over any leading dims, the policy file."""

from __future__ import annotations

import pytest
import torch

from cr_torchrl.envs.options import EnvOptions, build_core
from cr_torchrl.models import CellDecoder, SharedCNN, build_qnet, load_policy_file, save_policy_file


@pytest.mark.parametrize("ppc", [2, 3, 4, 10])
def test_cell_decoder_reads_every_cell(ppc):
    core, rend = build_core("parking_4v", EnvOptions(pixels_per_cell=ppc))
    obs = torch.from_numpy(rend.render(core.reset(1)))[0]  # [4 cars, 3, H, W]
    dec = CellDecoder(ppc)
    cls = dec(obs).argmax(1)  # [4, 14, 14]; image row 0 is y = 13
    goal = dec.n_colour - 2  # a goal's class is its car colour's class + this (the palette may grow)

    def at(car, x, y):
        return int(cls[car, 13 - y, x])

    for car, v in enumerate(core.scenario.vehicles):
        assert at(car, *v.start.front) == 2 and at(car, *v.start.back) == 3  # ego car: orange front/back
        gf = v.goal.front
        if not any(tuple(gf) in (o.start.front, o.start.back) for o in core.scenario.vehicles):
            assert at(car, *gf) == 2 + goal  # its own goal (front), not covered by a car
    assert at(1, 0, 0) == 1 and at(1, 1, 6) == 0  # wall, free
    assert at(1, 6, 8) == 4  # car 0 seen by car 1: the first other car, cyan front
    assert at(1, 12, 6) == 4 + goal  # car 0's goal seen by car 1: cyan goal front


def test_shared_cnn_any_leading_dims_and_policy_file(tmp_path):
    cfg = {"name": "small", "channels": [16, 32], "kernels": [1, 3], "strides": [1, 2], "paddings": [0, 1],
           "hidden": [32], "dueling": False, "legal_actions": True, "decode_cells": True}
    net = build_qnet(cfg, (3, 28, 28), ppc=2)
    x = torch.randint(0, 255, (5, 4, 3, 28, 28), dtype=torch.uint8)
    q = net(x)
    assert q.shape == (5, 4, 7)
    assert torch.allclose(net(x.reshape(20, 3, 28, 28)).reshape(5, 4, 7), q)  # one net for every car
    save_policy_file(tmp_path / "p.pt", net, cfg, {"seed": 0})
    net2, data = load_policy_file(tmp_path / "p.pt")
    assert torch.allclose(net2(x), q) and data["model"]["ppc"] == 2
    assert isinstance(SharedCNN((3, 28, 28)), torch.nn.Module)


@pytest.mark.parametrize("channels,kernels,strides,paddings,hidden,fold,fold_head", [
    # the default model: both convs folded into one table lookup, read by the head's first Linear in place
    ([16, 32], [1, 3], [1, 2], [0, 1], [32], True, True),
    ([16, 32, 8], [1, 3, 3], [1, 2, 1], [0, 1, 1], [32], True, False),  # a conv after the folded two
    ([16, 8], [1, 2], [1, 1], [0, 0], [32], True, True),  # even kernel, no padding
    ([16, 32], [1, 3], [1, 2], [0, 1], [], True, False),  # no hidden layer: the output layer reads the convs
    ([16], [1], [1], [0], [32], False, False),  # one conv only: the one-hot matmul lookup
])
def test_lookup_equals_the_one_hot_conv(channels, kernels, strides, paddings, hidden, fold, fold_head):
    """With the decoder and a 1 x 1 first conv, the forward pass looks the conv's weights up by class (and,
    with a second conv, the two convs' composed weights): the same function and gradients as the convs on
    the one-hot decoding."""
    cfg = {"name": "small", "channels": channels, "kernels": kernels, "strides": strides, "paddings": paddings,
           "hidden": hidden, "dueling": False, "legal_actions": True, "decode_cells": True}
    torch.manual_seed(0)
    net = build_qnet(cfg, (3, 28, 28), ppc=2)
    assert net.lookup and net.fold == fold and net.fold_head == fold_head
    core, rend = build_core("parking_4v", EnvOptions(pixels_per_cell=2))
    obs = torch.from_numpy(rend.render(core.reset(3)))  # [3, 4, 3, 28, 28]
    fast = net(obs)
    slow = net.head(net.features(net._prep(obs.reshape(-1, 3, 28, 28))))
    slow = net.out(slow).reshape(3, 4, 7)
    assert torch.allclose(fast, slow, atol=1e-6)
    params = list(net.parameters())
    g_fast = torch.autograd.grad(fast.pow(2).sum(), params)
    g_slow = torch.autograd.grad(slow.pow(2).sum(), params)
    for (name, _), a, b in zip(net.named_parameters(), g_fast, g_slow):
        assert torch.allclose(a, b, atol=1e-5, rtol=1e-4), name


@pytest.mark.parametrize("kernels,strides,paddings", [([1, 3], [1, 2], [0, 1]), ([3, 3], [1, 2], [1, 1])])
def test_stored_cell_classes_give_the_images_values(kernels, strides, paddings):
    """The replay buffer stores ``encode(obs)``, the decoder's cell classes (uint8, 12x smaller than the
    28 x 28 image): the net gives them the same action values and gradients as the images, with the 1 x 1
    lookup and with a first conv that is not one."""
    cfg = {"name": "small", "channels": [16, 32], "kernels": kernels, "strides": strides, "paddings": paddings,
           "hidden": [32], "dueling": False, "legal_actions": True, "decode_cells": True}
    net = build_qnet(cfg, (3, 28, 28), ppc=2)
    core, rend = build_core("parking_4v", EnvOptions(pixels_per_cell=2))
    obs = torch.from_numpy(rend.render(core.reset(3)))  # [3, 4, 3, 28, 28]
    cells = net.encode(obs)
    assert cells.shape == (3, 4, 14, 14) and cells.dtype == torch.uint8
    assert obs.numel() / cells.numel() == 12
    q_img, q_cells = net(obs), net(cells)
    assert torch.equal(q_img, q_cells)
    first = net.features[0].weight
    g1 = torch.autograd.grad(q_img.sum(), first)[0]
    g2 = torch.autograd.grad(q_cells.sum(), first)[0]
    assert torch.allclose(g1, g2)
    assert len(set(cells.unique().tolist())) > 3  # walls, free cells, cars and goals are told apart


def test_without_the_decoder_the_image_is_stored():
    cfg = {"name": "small", "channels": [8], "kernels": [2], "strides": [2], "paddings": [0],
           "hidden": [16], "dueling": False, "legal_actions": True, "decode_cells": False}
    net = build_qnet(cfg, (3, 28, 28), ppc=2)
    x = torch.randint(0, 255, (2, 3, 28, 28), dtype=torch.uint8)
    assert net.encode(x) is x and net(x).shape == (2, 7)


# --- the legal-move mask under the body rules ---------------------------------------------------------------
# turning FR from (0,1)/(0,0) ends diagonally beside the wall cell (0,2): the nominal body is 0.9 m inside the
# obstacle derived from that wall; no wall refuses the move and (1,1) is free, so only the body rules refuse it
_ROWS, _CARS = ["#....", ".....", "....."], [((0, 1), (0, 0), (4, 0), (3, 0))]


class _PrefersFR(torch.nn.Module):
    """A stand-in Q-network whose greedy choice is FR, then F, for every car."""

    def forward(self, obs):
        q = torch.tensor([0.0, 10.0, 5.0, 1.0, 1.0, 1.0, 1.0])
        return q.expand(*obs.shape[:-3], 7).clone()


def _masked_env(rules: str, body: bool = True):
    from grid_helpers import small_scenario
    from torchrl.envs import TransformedEnv

    from cr_torchrl.envs.batched import BatchedParkingEnv
    from cr_torchrl.models import LegalActions

    env = BatchedParkingEnv(small_scenario(_ROWS, _CARS), num_envs=1,
                            options=EnvOptions(pixels_per_cell=2, rules=rules))
    return TransformedEnv(env, LegalActions(env.core, body=body))


@pytest.mark.parametrize("rules", ["plain", "body"])
def test_body_mask_refused_alone_moves_and_greedy_never_picks_them(rules):
    import numpy as np

    from cr_torchrl.grid.rules import FR
    from cr_torchrl.models import MASK_KEY, egreedy, legal_actions, q_policy

    env = _masked_env(rules)
    core = env.base_env.core
    st = core.reset(1)
    refused = bool(core.alone_refused(st.front, st.back, np.array([[FR]]))[0, 0])
    assert refused == (rules == "body")  # the body rules refuse it for the car alone; the plain rules do not
    # taken, the move is not made and costs r_c: never better than Stop
    res = core.step(core.reset(1), np.array([[FR]]))
    assert bool(res.collided[0, 0]) == refused and ((res.state.front == st.front).all() == refused)
    mask = legal_actions(core, st.front, st.back)[0, 0]
    walls_only = legal_actions(core, st.front, st.back, body=False)[0, 0]
    assert walls_only[FR] and mask[FR] == (not refused)
    assert (mask == walls_only).tolist() == [a != FR or not refused for a in range(7)]
    # the transform's mask is the same, and the greedy policy (a network that prefers FR) never picks FR
    td = env.reset()
    assert td.get(MASK_KEY)[0, 0].tolist() == mask.tolist()
    spec = env.full_action_spec_unbatched
    act = int(q_policy(_PrefersFR(), spec, masked=True)(td.clone()).get(("agents", "action"))[0, 0])
    q = _PrefersFR()(torch.zeros(1, 3, 1, 1)).numpy()[0]
    assert act == int(np.argmax(np.where(mask, q, -np.inf))) and (act == FR) == (not refused)
    # nor does the random choice of epsilon-greedy
    explore = egreedy(spec, 1.0, masked=True)
    picks = {int(explore(q_policy(_PrefersFR(), spec, masked=True)(td.clone())).get(("agents", "action"))[0, 0])
             for _ in range(300)}
    assert (FR in picks) == (not refused) and picks <= set(np.nonzero(mask)[0].tolist())


def test_body_mask_is_the_car_alone_rule_everywhere_and_a_no_op_under_plain():
    """On every pose of every car of parking_4v and of the small walled map: under body the mask is the
    walls-only mask minus exactly the moves the core refuses for the car alone; under plain it is the
    walls-only mask (nothing changes)."""
    import numpy as np
    from grid_helpers import small_scenario

    from cr_torchrl.grid.rules import DIRS
    from cr_torchrl.models import legal_actions

    for sc in ("parking_4v", small_scenario(_ROWS, _CARS)):
        for rules in ("plain", "body"):
            core, _ = build_core(sc, EnvOptions(pixels_per_cell=2, rules=rules))
            poses = [(b + DIRS[h], b) for x in range(core.W) for y in range(core.H) for h in range(8)
                     for b in [np.array([x, y])] if not core.wall(b) and not core.wall(b + DIRS[h])]
            f = np.stack([p[0] for p in poses])[:, None].repeat(core.n, 1)  # every pose, for every car
            b = np.stack([p[1] for p in poses])[:, None].repeat(core.n, 1)
            m, w = legal_actions(core, f, b), legal_actions(core, f, b, body=False)
            alone = np.stack([core.alone_refused(f, b, np.full(f.shape[:2], a)) for a in range(7)], -1)
            if rules == "plain":
                assert (m == w).all() and not alone.any()
            else:
                assert (m == (w & ~alone)).all()
