"""The shared-parameter Q-network: one CNN applied to every car's own observation.

Parameter sharing with decentralised inputs (the paper's setup) is a single CNN over the trailing
``[3, H, W]`` image dims, so the same module works on env data ``[N, n_cars, 3, H, W]`` and on per-car
replay samples ``[B, 3, H, W]``. (TorchRL's ``MultiAgentConvNet(share_params=True, centralized=False)``
computes the same function but insists on the agent dim, which per-car replay samples do not have.)

Two shapes are configured (``model=small``, the default, and ``model=nature``; fields in
``cr_torchrl/config.py``, ModelConfig):

* ``small``: the fixed cell decoder (one-hot object class per grid cell), a 1 x 1 convolution per cell, a
  3 x 3 / stride-2 convolution, then an MLP head; the two convs run as one table lookup (``_folded``). Three
  forward passes and one backward on 256 car-samples (a double-DQN update) took about 29 ms on one CPU
  thread and 23 ms on two, against 93 ms and 45 ms as two convs (2-core machine, 2026-12-20). The conv
  bias folded into the table, an in-place ReLU and the head reading the lookup's output in its own (h, w, c)
  order took that update to 0.75x on two threads and 0.85x on one (in-process A/B, 8 alternations each,
  2026-12-21). Gathering each window's table rows at precomputed grid positions from the stored uint8
  classes (no unfold, no int64 copy of the grid) took the whole update step (sampling, loss, backward,
  Adam, priorities) to 0.98x, bit-identical (the same weights after 20,480 frames of training).
* ``nature``: the NatureCNN of Stable-Baselines3's CnnPolicy (32-64-64 channels, 8/4/3 kernels, 4/2/1
  strides, Linear 512), the paper's network.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Binary
from torchrl.envs.transforms import Transform
from torchrl.modules import EGreedyModule, QValueModule

from cr_torchrl.checkpoint import POLICY_KIND, atomic_torch_save, read_torch_file
from cr_torchrl.grid.rules import N_ACTIONS

GROUP = "agents"


class CellDecoder(nn.Module):
    """A fixed (not learned) first layer: RGB pixels -> one-hot object class per grid cell.

    Each cell of ``ppc`` x ``ppc`` pixels is read at two pixels: its centre gives the colour (an entry of the
    renderer's palette: free, wall, or car slot s front/back), and a marker pixel tells a car (a filled
    cell) from a goal (a checkerboard below 4 px per cell, a disc above: the marker pixel is black for a
    goal). Output ``[B, 2 + 4 * slots, H / ppc, W / ppc]`` float. It only re-encodes what the image shows.
    """

    def __init__(self, ppc: int):
        super().__init__()
        from cr_torchrl.grid.render import PALETTE

        self.ppc = int(ppc)
        colours = [tuple(int(c) for c in PALETTE[i]) for i in range(len(PALETTE))]
        # unique colours in palette order: 0 free, 1 wall, then (front, back) of each slot (goal = car colour)
        uniq = []
        for c in colours:
            if c not in uniq:
                uniq.append(c)
        codes = torch.tensor([(r << 16) | (g << 8) | b for r, g, b in uniq], dtype=torch.int64)
        order = torch.argsort(codes)
        self.register_buffer("codes", codes[order], persistent=False)
        self.register_buffer("classes", order, persistent=False)  # sorted position -> class index
        self.n_colour = len(uniq)
        self.n_out = self.n_colour + (self.n_colour - 2)  # car cells, then goal cells of each car colour
        self.marker = (0, 1) if self.ppc < 4 else (0, 0)

    def classes_of(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, H / ppc, W / ppc]`` int64: the object class of every cell."""
        p, c = self.ppc, self.ppc // 2
        centre = x[:, :, c::p, c::p].to(torch.int64)
        mark = x[:, :, self.marker[0]::p, self.marker[1]::p]
        code = (centre[:, 0] << 16) | (centre[:, 1] << 8) | centre[:, 2]  # [B, h, w]
        pos = torch.searchsorted(self.codes, code).clamp(max=len(self.codes) - 1)
        cls = self.classes[pos]
        is_goal = (mark.sum(1) == 0) & (cls >= 2)
        return torch.where(is_goal, cls + self.n_colour - 2, cls)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.one_hot(self.classes_of(x), self.n_out).permute(0, 3, 1, 2).float()


class SharedCNN(nn.Module):
    """uint8 images ``[..., 3, H, W]`` -> action values ``[..., n_actions]``."""

    def __init__(self, in_shape: Sequence[int], channels: Sequence[int] = (8, 16), kernels: Sequence[int] = (2, 3),
                 strides: Sequence[int] = (2, 1), paddings: Sequence[int] | None = None,
                 hidden: Sequence[int] = (128,), n_actions: int = N_ACTIONS, dueling: bool = False,
                 decode_cells: int | None = None):
        super().__init__()
        self.decoder = CellDecoder(decode_cells) if decode_cells else None
        self.decode_cells = decode_cells
        if not (len(channels) == len(kernels) == len(strides)):
            raise ValueError(f"model: channels {list(channels)}, kernels {list(kernels)} and strides "
                             f"{list(strides)} must have the same length")
        paddings = list(paddings) if paddings is not None else [0] * len(channels)
        if len(paddings) != len(channels):
            raise ValueError(f"model: paddings {paddings} must have one entry per conv layer")
        layers: list[nn.Module] = []
        c_in = self.decoder.n_out if self.decoder is not None else in_shape[0]
        for c, k, s, p in zip(channels, kernels, strides, paddings):
            layers += [nn.Conv2d(c_in, c, k, s, padding=p), nn.ReLU()]
            c_in = c
        layers.append(nn.Flatten())
        self.features = nn.Sequential(*layers)
        with torch.no_grad():
            n_feat = self.features(self._prep(torch.zeros(1, *in_shape, dtype=torch.uint8))).shape[-1]
        head: list[nn.Module] = []
        d = n_feat
        for h in hidden:
            head += [nn.Linear(d, h), nn.ReLU()]
            d = h
        self.dueling = dueling
        self.head = nn.Sequential(*head)
        self.out = nn.Linear(d, n_actions)
        self.value = nn.Linear(d, 1) if dueling else None
        self.in_shape = tuple(in_shape)
        # the decoder's output, one class per cell: what the replay buffer stores (see encode)
        self.cell_shape = ((in_shape[1] // self.decoder.ppc, in_shape[2] // self.decoder.ppc)
                           if self.decoder is not None else None)
        first = self.features[0]
        # a 1 x 1 conv on the decoder's one-hot classes, computed as a scattered one-hot times the weight (a
        # matmul): the same function and parameters as the conv (and as an embedding lookup), 1.3x faster per
        # update step than either on one CPU thread (scripts/bench_train.py; embedding's backward is slow)
        self.lookup = (self.decoder is not None and first.kernel_size == (1, 1) and first.stride == (1, 1)
                       and first.padding == (0, 0))
        # with a second conv after it, both fold into one table lookup (see _folded): relu(1 x 1 conv) of a
        # one-hot is a row of relu(W1^T + b1), so the second conv of it sums, over its kernel offsets, rows of
        # that table times its kernel: the same function and parameters (timings in the module docstring)
        self.fold = self.lookup and len(self.features) > 3 and isinstance(self.features[2], nn.Conv2d)
        if self.fold:
            second = self.features[2]
            kh, kw = second.kernel_size
            # row offset of each kernel position in the folded table; one extra class per position: the
            # zero padding outside the grid (its table row is zero, as the padded input of the conv is)
            self.register_buffer("fold_offsets", torch.arange(kh * kw).view(1, 1, 1, kh, kw)
                                 * (self.decoder.n_out + 1), persistent=False)
            (sh, sw), (ph, pw) = second.stride, second.padding
            hp, wp = self.cell_shape[0] + 2 * ph, self.cell_shape[1] + 2 * pw
            self.fold_out = ((hp - kh) // sh + 1, (wp - kw) // sw + 1)
            # the flat position in the padded cell grid of every (window, kernel position), windows in (h, w)
            # order: one gather per batch gives the classes under the kernel (no unfold, no int64 copy of the
            # grid). A constant, not a buffer: the buffers are in checkpoints (the loss's parameter copies)
            self._fold_positions = torch.arange(hp * wp).view(hp, wp).unfold(0, kh, sh).unfold(1, kw, sw).reshape(-1)
        # when the second conv's output goes straight into the head's first Linear (Flatten only between),
        # that Linear reads it in (h, w, c) order with its weight permuted to match: no copy of the activations
        # into (c, h, w) order (see _folded)
        self.fold_head = (self.fold and len(self.features) == 5 and len(self.head) > 0
                          and isinstance(self.head[0], nn.Linear))

    def _prep(self, x: torch.Tensor) -> torch.Tensor:
        if self.decoder is not None:
            return self.decoder(x)
        return x.float().div_(255.0)

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """What to store for ``obs`` ``[..., 3, H, W]``: with the decoder, its cell classes ``[..., h, w]`` uint8
        (the fixed first layer applied once, at storage: 12x less memory than the image, and no decoding
        per gradient step); without it, the image. ``forward`` takes either."""
        if self.decoder is None:
            return obs
        lead = obs.shape[:-3]
        cls = self.decoder.classes_of(obs.reshape(-1, *obs.shape[-3:]))
        return cls.to(torch.uint8).reshape(*lead, *cls.shape[-2:])

    def _is_cells(self, obs: torch.Tensor) -> bool:
        # unambiguous: an image's last two dims are ppc >= 2 times the cell grid's
        return self.cell_shape is not None and tuple(obs.shape[-2:]) == self.cell_shape

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs``: uint8 images ``[..., 3, H, W]``, or (with the decoder) their cell classes ``[..., h, w]``
        from :meth:`encode`; returns the action values ``[..., n_actions]``."""
        if self._is_cells(obs):
            lead = obs.shape[:-2]
            cls = obs.reshape(-1, *obs.shape[-2:])  # uint8 as stored; _folded gathers from it as it is
        else:
            lead = obs.shape[:-3]
            x = obs.reshape(-1, *obs.shape[-3:])
            cls = self.decoder.classes_of(x) if self.decoder is not None else None
        if cls is None:
            h = self.head(self.features(x.float().div_(255.0)))
        elif self.fold_head:
            h = self.head[1:](self._folded(cls))  # _folded applies the head's first Linear too
        elif self.fold:
            h = self.head(self._folded(cls))
        elif self.lookup:
            conv = self.features[0]
            b, hh, ww = cls.shape
            w = conv.weight[:, :, 0, 0]  # [C_out, classes]
            onehot = torch.zeros(b * hh * ww, w.shape[1], dtype=w.dtype).scatter_(1, cls.reshape(-1, 1).long(), 1.0)
            y = nn.functional.linear(onehot, w, conv.bias).view(b, hh, ww, -1).permute(0, 3, 1, 2)
            h = self.head(self.features[1:](y))
        else:
            h = self.head(self.features(nn.functional.one_hot(cls.long(), self.decoder.n_out).permute(0, 3, 1, 2)
                                        .float()))
        q = self.out(h)
        if self.value is not None:
            q = self.value(h) + q - q.mean(-1, keepdim=True)
        return q.reshape(*lead, q.shape[-1])

    def _folded(self, cls: torch.Tensor) -> torch.Tensor:
        """The first two conv layers (and their ReLUs) on cell classes ``[b, h, w]`` as one table lookup; with
        ``fold_head``, also the head's first Linear (before its activation)."""
        first, second = self.features[0], self.features[2]
        (kh, kw), (ph, pw) = second.kernel_size, second.padding
        n = self.decoder.n_out
        rows = torch.relu(first.weight[:, :, 0, 0].t() + first.bias)  # [classes, C1]: the first layer's outputs
        rows = torch.cat([rows, rows.new_zeros(1, rows.shape[1])])  # the padding class
        table = torch.einsum("omhw,cm->hwco", second.weight, rows).reshape(kh * kw, n + 1, -1)
        # the second conv's bias in the rows of kernel position 0: every window has exactly one entry there,
        # so each output gets it once (one add on the small table, not on every output)
        table = torch.cat([table[:1] + second.bias, table[1:]]).reshape(kh * kw * (n + 1), -1)
        b = cls.shape[0]
        oh, ow = self.fold_out
        padded = nn.functional.pad(cls, (pw, pw, ph, ph), value=n).view(b, -1)
        win = padded[:, self._fold_positions].view(b * oh * ow, kh * kw)
        idx = win + self.fold_offsets.view(1, kh * kw)  # int64 rows of the table
        y = _BagSum.apply(table, idx).relu_()  # [b*oh*ow, C2]
        if not self.fold_head:
            return self.features[4:](y.view(b, oh, ow, -1).permute(0, 3, 1, 2))
        lin = self.head[0]
        # the Linear's weight from (c, h, w) to (h, w, c) order: the same function, without copying y
        w = lin.weight.view(lin.out_features, y.shape[1], oh, ow).permute(0, 2, 3, 1).reshape(lin.out_features, -1)
        return nn.functional.linear(y.view(b, -1), w, lin.bias)


class _BagSum(torch.autograd.Function):
    """``embedding_bag(idx, table, mode="sum")`` with a faster backward on CPU: one ``index_add_`` per bag
    column (its own is a sort of every index, 2.5x slower here)."""

    @staticmethod
    def forward(ctx, table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(idx)
        ctx.n_rows = table.shape[0]
        return nn.functional.embedding_bag(idx, table, mode="sum")

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (idx,) = ctx.saved_tensors
        out = grad.new_zeros(ctx.n_rows, grad.shape[1])
        for k in range(idx.shape[1]):
            out.index_add_(0, idx[:, k], grad)
        return out, None


def build_qnet(model_cfg, obs_shape: Sequence[int], ppc: int | None = None) -> SharedCNN:
    """The Q-network of a model config (a DictConfig or the dict stored in a policy file)."""
    m = dict(model_cfg)
    decode = m.get("decode_cells", False)
    return SharedCNN(obs_shape, channels=list(m["channels"]), kernels=list(m["kernels"]), strides=list(m["strides"]),
                     paddings=list(m["paddings"]) if m.get("paddings") is not None else None,
                     hidden=list(m["hidden"]), dueling=bool(m.get("dueling", False)),
                     decode_cells=int(m.get("ppc") or ppc) if decode else None)


MASK_KEY = (GROUP, "action_mask")


def legal_actions(core, front: np.ndarray, back: np.ndarray, body: bool = True) -> np.ndarray:
    """[..., 7] bool: the actions whose move is not refused by a wall (step 1 of the rules) and does not end
    diagonally between two wall cells (the walled "X"); with ``body`` (the default), also not refused by the
    core's body rules for the car alone (``GridCore.alone_refused``: its body at the new pose too close to an
    obstacle, or the move check; nothing under the plain rules). All of these are never better than Stop:
    the car stays where it is either way and is penalised ``r_c`` instead of ``r_s``; Stop is always legal.
    The mask depends only on the car's own cells (``front``, ``back`` [..., n, 2], the car dim last, as the
    start-pose move check needs) and the scenario: never on the other cars."""
    front = np.asarray(front, dtype=np.int64)
    back = np.asarray(back, dtype=np.int64)
    out = np.ones((*front.shape[:-1], N_ACTIONS), dtype=bool)
    for a in range(1, N_ACTIONS):
        act = np.full(front.shape[:-1], a, dtype=np.int64)
        nf, nb = core.apply(front, back, act)
        blocked = core.wall(nf) | core.wall(nb)
        if body:
            blocked |= core.alone_refused(front, back, act)
        diag = (nf[..., 0] != nb[..., 0]) & (nf[..., 1] != nb[..., 1])
        c1 = np.stack([nf[..., 0], nb[..., 1]], -1)
        c2 = np.stack([nb[..., 0], nf[..., 1]], -1)
        out[..., a] = ~(blocked | (diag & core.wall(c1) & core.wall(c2)))
    return out


class LegalActions(Transform):
    """Adds ``("agents", "action_mask")`` [..., n_cars, 7] from each car's cells (``("agents", "info")``);
    ``body``: :func:`legal_actions`'s (the moves the body rules refuse for a car alone are masked too)."""

    def __init__(self, core, body: bool = True):
        super().__init__(in_keys=[], out_keys=[MASK_KEY])
        self.core = core
        self.body = bool(body)

    def _mask(self, td):
        info = td.get((GROUP, "info"))
        front = info.get("front").to(torch.int64).cpu().numpy()
        back = info.get("back").to(torch.int64).cpu().numpy()
        alive = td.get((GROUP, "mask")).cpu().numpy().astype(bool)
        m = legal_actions(self.core, front, back, self.body)
        m[~alive] = False
        m[~alive, 0] = True  # finished cars: Stop only (their action is ignored)
        return torch.from_numpy(m)

    def _call(self, next_tensordict):
        next_tensordict.set(MASK_KEY, self._mask(next_tensordict))
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        group = observation_spec[GROUP]
        group["action_mask"] = Binary(n=N_ACTIONS, shape=(*group.shape, N_ACTIONS), dtype=torch.bool,
                                      device=observation_spec.device)
        return observation_spec


def q_policy(net: nn.Module, action_spec, masked: bool = False) -> TensorDictSequential:
    """The greedy Q-value actor over the agent group: observation -> action_value -> action."""
    in_keys = [(GROUP, "observation")]
    value = TensorDictModule(net, in_keys=in_keys, out_keys=[(GROUP, "action_value")])
    qv = QValueModule(action_space=None, spec=action_spec, action_mask_key=MASK_KEY if masked else None,
                      action_value_key=(GROUP, "action_value"),
                      out_keys=[(GROUP, "action"), (GROUP, "action_value"), (GROUP, "chosen_action_value")])
    return TensorDictSequential(value, qv)


def egreedy(action_spec, eps: float, masked: bool = False) -> EGreedyModule:
    return EGreedyModule(spec=action_spec, eps_init=float(eps), eps_end=0.0, annealing_num_steps=1,
                         action_key=(GROUP, "action"), action_mask_key=MASK_KEY if masked else None)


def policy_record(net: SharedCNN, model_cfg: dict, meta: dict, state_dict: dict | None = None) -> dict:
    """What a policy file holds: the architecture, the weights (``state_dict``, default the net's own) and
    ``meta`` (scenario, env options, seed, frames); no training config is needed to use it."""
    return {"kind": POLICY_KIND, "model": {**dict(model_cfg), "ppc": net.decode_cells}, "in_shape": list(net.in_shape),
            "state_dict": state_dict if state_dict is not None else net.state_dict(), "meta": meta}


def save_policy_file(path, net: SharedCNN, model_cfg: dict, meta: dict, state_dict: dict | None = None) -> None:
    """The small self-contained policy file (atomic)."""
    atomic_torch_save(policy_record(net, model_cfg, meta, state_dict), path)


def net_from_record(record: dict) -> SharedCNN:
    """The Q-network of a policy record (a policy file, or one of a checkpoint's), in eval mode."""
    net = build_qnet(record["model"], record["in_shape"])
    net.load_state_dict(record["state_dict"])
    net.eval()
    return net


def load_policy_file(path) -> tuple[SharedCNN, dict]:
    data = read_torch_file(path, (POLICY_KIND,), "give a policy.pt written by cr-train, or its run directory")
    return net_from_record(data), data
