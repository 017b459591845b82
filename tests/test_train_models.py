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


def test_lookup_equals_the_one_hot_conv():
    """With the decoder and a 1 x 1 first conv, the forward pass looks the conv's weights up by class: the
    same function (and gradients) as the conv on the one-hot decoding."""
    cfg = {"name": "small", "channels": [16, 32], "kernels": [1, 3], "strides": [1, 2], "paddings": [0, 1],
           "hidden": [32], "dueling": False, "legal_actions": True, "decode_cells": True}
    net = build_qnet(cfg, (3, 28, 28), ppc=2)
    assert net.lookup
    core, rend = build_core("parking_4v", EnvOptions(pixels_per_cell=2))
    obs = torch.from_numpy(rend.render(core.reset(3)))  # [3, 4, 3, 28, 28]
    fast = net(obs)
    slow = net.head(net.features(net._prep(obs.reshape(-1, 3, 28, 28))))
    slow = net.out(slow).reshape(3, 4, 7)
    assert torch.allclose(fast, slow, atol=1e-6)
    g1 = torch.autograd.grad(fast.sum(), net.features[0].weight)[0]
    g2 = torch.autograd.grad(slow.sum(), net.features[0].weight)[0]
    assert torch.allclose(g1, g2, atol=1e-5)
