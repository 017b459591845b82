"""Greedy rollout of a trained Q-network, and ``cr-rollout``: policy -> ``cr-strategies/1`` file + PNG strip.

``cr-rollout CHECKPOINT_OR_RUN_DIR [--scenario NAME_OR_YAML] [-o strategies.json] [--png strip.png]``

The greedy policy (argmax Q, no exploration; ties broken by the lowest action index) drives every car
through the same grid core as the training envs, one step at a time, until every car has arrived, the
step limit is reached, or the joint configuration repeats (a deterministic policy in a deterministic world
then loops for ever). The file is always written; if some car did not arrive it says ``complete: false``
and the command exits with status 2.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cr_opt.scenario import Pose2, Scenario, load_scenario
from cr_torchrl.envs.options import EnvOptions, build_core


@dataclass
class RolloutResult:
    scenario: Scenario
    states: dict[int, list[Pose2]]
    arrived: dict[int, bool]
    collisions: int
    steps: int
    looped: bool = False
    rewards: dict[int, float] = field(default_factory=dict)
    frames: list[np.ndarray] = field(default_factory=list)  # overview images per step (if asked)

    @property
    def complete(self) -> bool:
        return all(self.arrived.values())

    @property
    def success(self) -> bool:
        """Every car home and no collision on the way."""
        return self.complete and self.collisions == 0

    @property
    def makespan(self) -> int:
        return max(len(s) - 1 for s in self.states.values())


@torch.no_grad()
def greedy_rollout(net: torch.nn.Module, scenario: str | Scenario | dict, options: EnvOptions,
                   frames: bool = False, legal: bool = False) -> RolloutResult:
    """Run the greedy policy of ``net`` ([..., 3, H, W] uint8 -> [..., 7]) on one copy of the scenario.

    ``legal``: argmax only over the moves a wall does not refuse (as the policy was trained)."""
    from cr_torchrl.models import legal_actions

    core, renderer = build_core(scenario, options)
    sc = core.scenario
    ids = [v.id for v in sc.vehicles]
    state = core.reset(1)
    states = {vid: [Pose2(tuple(map(int, state.front[0, i])), tuple(map(int, state.back[0, i])))]
              for i, vid in enumerate(ids)}
    rewards = {vid: 0.0 for vid in ids}
    imgs = [renderer.overview(state)] if frames else []
    seen = set()
    collisions, steps, looped = 0, 0, False
    was_training = net.training
    net.eval()
    try:
        while not state.done.all() and steps < core.max_steps:
            key = (state.front.tobytes(), state.back.tobytes(), state.done.tobytes())
            if key in seen:
                looped = True
                break
            seen.add(key)
            obs = torch.from_numpy(renderer.render(state))  # [1, n, 3, H, W]
            q = net(obs)
            if legal:
                q = q.masked_fill(~torch.from_numpy(legal_actions(core, state.front, state.back)), -torch.inf)
            action = q.argmax(-1).numpy()
            res = core.step(state, action)
            collisions += int((res.collided & res.active).sum())
            state = res.state
            steps += 1
            for i, vid in enumerate(ids):
                if res.active[0, i]:
                    states[vid].append(Pose2(tuple(map(int, state.front[0, i])), tuple(map(int, state.back[0, i]))))
                    rewards[vid] += float(res.reward[0, i])
            if frames:
                imgs.append(renderer.overview(state))
    finally:
        net.train(was_training)
    arrived = {vid: bool(state.done[0, i]) for i, vid in enumerate(ids)}
    return RolloutResult(scenario=sc, states=states, arrived=arrived, collisions=collisions, steps=steps,
                         looped=looped, rewards=rewards, frames=imgs)


def strip_image(frames: list[np.ndarray], max_frames: int = 40) -> np.ndarray:
    """The overview images of a rollout side by side ([H, sum W, 3] uint8), a gap between steps."""
    frames = frames[:max_frames]
    if not frames:
        return np.zeros((1, 1, 3), dtype=np.uint8)
    h = frames[0].shape[0]
    k = max(1, -(-70 // h))  # enlarge compact frames to at least 70 px
    big = [f.repeat(k, 0).repeat(k, 1) for f in frames]
    gap = np.full((big[0].shape[0], 4, 3), 255, dtype=np.uint8)
    parts = []
    for b in big:
        parts += [b, gap]
    return np.concatenate(parts[:-1], axis=1)


def git_commit() -> str | None:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, capture_output=True,
                             text=True, timeout=5)
        return out.stdout.strip() or None
    except Exception:  # noqa: BLE001 - no git is fine
        return None


def to_strategies(res: RolloutResult, source: dict[str, Any]):
    from cr_opt.strategies import Strategies

    return Strategies(scenario=res.scenario, states=res.states, arrived=res.arrived, source=source,
                      collisions=res.collisions, extra={"steps": res.steps, "looped": res.looped})


def _save_strip(strategies, res: RolloutResult, path: Path) -> Path | None:
    """The PNG strip: the project's viz.save_strip when it exists, else the overview frames side by side."""
    try:
        from cr_torchrl.viz import save_strip  # another engineer's module; optional until it lands

        save_strip(strategies, path)
        return path
    except ImportError:
        pass
    except Exception as e:  # noqa: BLE001 - a figure must not lose the strategies
        print(f"cr-rollout: viz.save_strip failed ({e}); writing the plain strip instead", file=sys.stderr)
    try:
        from PIL import Image

        Image.fromarray(strip_image(res.frames)).save(path)
        return path
    except Exception as e:  # noqa: BLE001
        print(f"cr-rollout: could not write the PNG strip: {e}", file=sys.stderr)
        return None


def resolve_policy(path: str | Path) -> Path:
    """A policy file, a checkpoint, or a run directory (its policy file, else its last checkpoint)."""
    p = Path(path)
    if p.is_dir():
        for cand in (p / "policy.pt", p / "checkpoints" / "last.pt"):
            if cand.exists():
                return cand
        raise FileNotFoundError(f"{p}: no policy.pt or checkpoints/last.pt in this run directory")
    if not p.exists():
        raise FileNotFoundError(f"{p} does not exist")
    return p


def load_for_rollout(path: str | Path):
    """(net, meta) from a policy file or a training checkpoint. meta holds scenario, env options, seed."""
    from cr_torchrl.models import build_qnet, load_policy_file

    p = resolve_policy(path)
    data = torch.load(p, map_location="cpu", weights_only=False)
    if data.get("kind") == "cr-policy/1":
        net, data = load_policy_file(p)
        return net, data["meta"], p
    if data.get("kind") == "cr-checkpoint/1":
        net = build_qnet(data["policy"]["model"], data["policy"]["in_shape"])
        net.load_state_dict(data["policy"]["state_dict"])
        return net, data["policy"]["meta"], p
    raise ValueError(f"{p}: neither a cr-policy/1 file nor a cr-checkpoint/1 checkpoint")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cr-rollout", description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", help="policy file, checkpoint, or training run directory")
    ap.add_argument("--scenario", default=None, help="scenario name under conf/scenario/ or a YAML path "
                    "(default: the one the policy was trained on)")
    ap.add_argument("-o", "--output", default="strategies.json", help="strategies file to write")
    ap.add_argument("--png", default=None, help="PNG strip (default: next to the output, .png)")
    ap.add_argument("--seed", type=int, default=0, help="torch seed (the greedy rollout is deterministic)")
    ap.add_argument("--max-steps", type=int, default=None, help="step limit (default: the policy's eval limit)")
    args = ap.parse_args(argv)

    from cr_opt.strategies import write_strategies
    from cr_torchrl.grid.rules import Rewards

    torch.manual_seed(args.seed)
    net, meta, path = load_for_rollout(args.policy)
    scenario = load_scenario(args.scenario) if args.scenario else load_scenario(meta["scenario"])
    opts = meta["env_options"]
    options = EnvOptions(rewards=Rewards(**opts["rewards"]), max_steps=int(args.max_steps or opts["max_steps"]),
                         arrival=tuple(opts["arrival"]) if isinstance(opts["arrival"], list) else opts["arrival"],
                         pixels_per_cell=int(opts["pixels_per_cell"]), channels_first=True)
    if scenario.n_vehicles != len(meta["scenario"]["vehicles"]):
        print(f"cr-rollout: note: the policy was trained with {len(meta['scenario']['vehicles'])} cars, "
              f"scenario {scenario.name} has {scenario.n_vehicles}", file=sys.stderr)
    res = greedy_rollout(net, scenario, options, frames=True, legal=bool(meta.get("legal_actions", False)))
    source = {"kind": "dqn", "checkpoint": str(Path(path).resolve()), "seed": args.seed, "commit": git_commit(),
              "train_seed": meta.get("seed"), "makespan": res.makespan, "steps": res.steps,
              "frames": meta.get("frames"), "agent_steps": meta.get("agent_steps")}
    strategies = to_strategies(res, source)
    out = write_strategies(args.output, strategies)
    png = Path(args.png) if args.png else Path(out).with_suffix(".png")
    _save_strip(strategies, res, png)
    n_arr = sum(res.arrived.values())
    if res.complete:
        print(f"cr-rollout: {scenario.name}: all {scenario.n_vehicles} cars arrived in {res.makespan} steps, "
              f"{res.collisions} collisions -> {out} ({png})")
        return 0
    why = "the policy loops" if res.looped else f"step limit {options.max_steps} reached"
    print(f"cr-rollout: {scenario.name}: INCOMPLETE: {n_arr}/{scenario.n_vehicles} cars arrived ({why}), "
          f"{res.collisions} collisions; wrote {out} with complete: false", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
