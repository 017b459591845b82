"""Greedy rollout of a trained Q-network, and ``cr-rollout``: policy -> ``cr-strategies/1`` file + PNG strip.

``cr-rollout CHECKPOINT_OR_RUN_DIR [--scenario NAME_OR_YAML] [-o strategies.json] [--png strip.png]``

The greedy policy is the training's own policy module (:func:`cr_torchrl.models.q_policy`: argmax Q, ties
to the lowest action index, over the legal moves when the policy was trained with them), acting in one
copy of the batched TorchRL env with the same transforms as training. It drives every car until every car
has arrived or the step limit is reached. A deterministic policy in a deterministic world that meets a joint
configuration again loops for ever (two cars of a swap waiting for each other, a car rocking between two
poses). With ``escape`` = 0 the rollout stops there. With ``escape`` > 0 (the default preset's 0.5, which
the policy file records) each car that is not home takes, with that chance, a uniformly random legal move
at every configuration the rollout has seen before, the joint move drawn again (up to 8 times) until it
collides with nothing; the draws come from a generator seeded with ``seed``, so the same policy and seed
give the same strategy. The retiming then cuts the detours of the escapes out of the paths. The file is
always written; if some car did not arrive it says ``complete: false`` and the command exits with status 2.

A run directory's ``policy.pt`` is the best evaluated policy of the run; where it is unreadable,
``cr-rollout`` says so and takes the best policy saved in ``checkpoints/last.pt``.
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

from cr_opt.scenario import Pose2, Scenario, ScenarioError, load_scenario
from cr_torchrl.checkpoint import (
    CHECKPOINT_KIND,
    OLD_CHECKPOINT_KINDS,
    POLICY_KIND,
    CheckpointError,
    checkpoint_path,
    read_torch_file,
)
from cr_torchrl.envs.options import EnvOptions
from cr_torchrl.grid.rules import N_ACTIONS
from cr_torchrl.planner.retime import RETIME_SECONDS, retime

GROUP = "agents"


@dataclass
class RolloutResult:
    scenario: Scenario
    states: dict[int, list[Pose2]]
    arrived: dict[int, bool]
    collisions: int
    steps: int
    looped: bool = False  # a joint configuration came again (with escape = 0 the rollout stopped there)
    rewards: dict[int, float] = field(default_factory=dict)
    escapes: int = 0  # steps at which some car took a random escape move other than its greedy one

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

    @property
    def makespan_arrived(self) -> int | None:
        """The step at which the last of the cars that arrived did so (None if none did)."""
        done = [len(self.states[v]) - 1 for v, a in self.arrived.items() if a]
        return max(done) if done else None


def make_eval_env(scenario: str | Scenario | dict, options: EnvOptions, legal: bool, body: bool = True):
    """One copy of the batched env, with the legal-move mask of training when ``legal`` (``body``: the mask
    skips the moves the body rules refuse for the car alone too, ``model.legal_body``)."""
    from cr_torchrl.envs.batched import BatchedParkingEnv

    env = BatchedParkingEnv(scenario, num_envs=1, options=options)
    if legal:
        from torchrl.envs import TransformedEnv

        from cr_torchrl.models import LegalActions

        env = TransformedEnv(env, LegalActions(env.core, body=body))
    return env


def greedy_policy(net: torch.nn.Module, env, legal: bool):
    """The training's greedy policy module over ``net`` for ``env``'s action spec."""
    from cr_torchrl.models import q_policy

    return q_policy(net, env.full_action_spec_unbatched, masked=legal)


ESCAPE_DRAWS = 8  # joint escape moves drawn at a repeated configuration before the greedy move is kept


def escape_move(core, state, action: np.ndarray, legal: np.ndarray, p: float,
                rng: np.random.Generator) -> np.ndarray | None:
    """A joint action for one copy at a configuration seen before: each car not home takes, with chance
    ``p``, a uniformly random move of ``legal`` [n, 7] (its greedy move among them) instead of ``action``
    [n]; drawn again (up to ``ESCAPE_DRAWS`` times) until no car is penalised for a collision (walls
    included). None where every draw picked no car or collided: the greedy move is kept."""
    active = ~state.done[0]
    for _ in range(ESCAPE_DRAWS):
        pick = active & (rng.random(len(action)) < p)
        if not pick.any():
            continue
        a = action.copy()
        for i in np.nonzero(pick)[0]:
            a[i] = rng.choice(np.nonzero(legal[i])[0])
        if not (core.step(state, a[None]).collided[0] & active).any():
            return a
    return None


@torch.no_grad()
def greedy_rollout(policy, env, escape: float = 0.0, seed: int = 0) -> RolloutResult:
    """Run ``policy`` (a TensorDict module writing ``("agents", "action")``) in ``env`` (one copy, from
    :func:`make_eval_env`) from the start until every car arrives or the step limit; at a repeated joint
    configuration it stops (``escape`` = 0) or takes seeded random escape moves (:func:`escape_move`)."""
    if not 0.0 <= escape <= 1.0:
        raise ValueError(f"escape must lie in [0, 1], got {escape!r}")
    base = getattr(env, "base_env", env)
    sc = base.scenario
    ids = [v.id for v in sc.vehicles]
    rng = np.random.default_rng(seed)
    td = env.reset()
    st = base.gstate

    def pose(i: int) -> Pose2:
        return Pose2(tuple(map(int, st.front[0, i])), tuple(map(int, st.back[0, i])))

    states = {vid: [pose(i)] for i, vid in enumerate(ids)}
    rewards = {vid: 0.0 for vid in ids}
    seen: set[bytes] = set()
    collisions, steps, looped, escapes = 0, 0, False, 0
    modules = [m for m in policy.modules() if isinstance(m, torch.nn.Module)]
    was_training = [m.training for m in modules]
    policy.eval()
    try:
        while not st.done.all() and steps < base.core.max_steps:
            key = st.front.tobytes() + st.back.tobytes() + st.done.tobytes()
            repeat = key in seen
            looped |= repeat
            if repeat and escape == 0.0:
                break
            seen.add(key)
            active = ~st.done[0]
            td = policy(td)
            if repeat:
                act = td.get((GROUP, "action")).reshape(-1).numpy()
                mask = td.get((GROUP, "action_mask"), None)
                legal = (mask.reshape(len(ids), -1).numpy() if mask is not None
                         else np.ones((len(ids), N_ACTIONS), dtype=bool))
                new = escape_move(base.core, st, act, legal, escape, rng)
                if new is not None:
                    td.set((GROUP, "action"), torch.as_tensor(new).reshape(td.get((GROUP, "action")).shape))
                    escapes += bool((new != act).any())  # a draw may repeat every picked car's greedy move
            td = env.step(td).get("next")
            st = base.gstate
            steps += 1
            coll = td.get((GROUP, "info", "collision")).reshape(-1).numpy() > 0
            rew = td.get((GROUP, "reward")).reshape(-1).numpy()
            collisions += int((coll & active).sum())
            for i, vid in enumerate(ids):
                if active[i]:
                    states[vid].append(pose(i))
                    rewards[vid] += float(rew[i])
    finally:
        for m, t in zip(modules, was_training):
            m.train(t)
    arrived = {vid: bool(st.done[0, i]) for i, vid in enumerate(ids)}
    return RolloutResult(scenario=sc, states=states, arrived=arrived, collisions=collisions, steps=steps,
                         looped=looped, rewards=rewards, escapes=escapes)


def rollout_net(net: torch.nn.Module, scenario: str | Scenario | dict, options: EnvOptions,
                legal: bool, escape: float = 0.0, seed: int = 0, body: bool = True) -> RolloutResult:
    """The rollout of a bare Q-network (the env and policy module built here)."""
    env = make_eval_env(scenario, options, legal, body)
    return greedy_rollout(greedy_policy(net, env, legal), env, escape=escape, seed=seed)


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
                      collisions=res.collisions,
                      extra={"steps": res.steps, "looped": res.looped, "escapes": res.escapes})


# ------------------------------------------------------------------------------------------------------
# loading a policy
# ------------------------------------------------------------------------------------------------------
RUN_FIX = "give a cr-train run directory, its policy.pt, or its checkpoints/last.pt"


def _record_of_checkpoint(data: dict) -> dict:
    """The best evaluated policy a checkpoint holds (the current one when there is no best yet)."""
    if data["kind"] == CHECKPOINT_KIND:
        return data.get("best_policy") or data["policy"]
    return data["policy"]  # an older checkpoint: its current policy


def load_for_rollout(path: str | Path, warn=None) -> tuple[torch.nn.Module, dict, Path]:
    """(net, meta, file) from a policy file, a checkpoint, or a run directory. A run directory's
    ``policy.pt`` comes first; where it is missing or unreadable, its ``checkpoints/last.pt`` (``warn``
    is told why). Every failure is a :class:`CheckpointError` naming the file and the fix."""
    from cr_torchrl.models import net_from_record

    kinds = (POLICY_KIND, CHECKPOINT_KIND, *OLD_CHECKPOINT_KINDS)
    p = Path(path)
    if not p.exists():
        raise CheckpointError(str(p), "<path>", "no such file or directory", RUN_FIX)
    if p.is_dir():
        pol, last = p / "policy.pt", checkpoint_path(p)
        if not pol.exists() and not last.exists():
            raise CheckpointError(str(p), "<path>", "no policy.pt or checkpoints/last.pt in this directory", RUN_FIX)
        data, used = None, pol
        if pol.exists():
            try:
                data = read_torch_file(pol, kinds, RUN_FIX)
            except CheckpointError as e:
                if not last.exists():
                    raise
                if warn is not None:
                    warn(f"{e.source}: {e.problem}; using the best policy saved in {last} instead")
        if data is None:
            data, used = read_torch_file(last, kinds, RUN_FIX), last
    else:
        data, used = read_torch_file(p, kinds, RUN_FIX), p
    record = data if data["kind"] == POLICY_KIND else _record_of_checkpoint(data)
    try:
        net = net_from_record(record)
    except (KeyError, RuntimeError, TypeError, ValueError) as e:
        raise CheckpointError(str(used), "state_dict", f"does not fit its model ({type(e).__name__})", RUN_FIX) from e
    return net, record["meta"], used


def options_of(meta: dict, max_steps: int | None = None) -> EnvOptions:
    """The evaluation env options a policy was trained with."""
    from cr_torchrl.config import RULE_KEYS
    from cr_torchrl.grid.rules import Rewards

    opts = meta["env_options"]
    extra = {k: opts[k] for k in RULE_KEYS if k in opts}  # a policy from before the rules option: plain
    return EnvOptions(rewards=Rewards(**opts["rewards"]), max_steps=int(max_steps or opts["max_steps"]),
                      arrival=tuple(opts["arrival"]) if isinstance(opts["arrival"], list) else opts["arrival"],
                      pixels_per_cell=int(opts["pixels_per_cell"]), channels_first=True, **extra)


def escape_of(meta: dict, escape: float | None = None, seed: int | None = None) -> tuple[float, int]:
    """The escape chance and seed of a rollout: those given, else the ones training evaluated the policy
    with (``meta["rollout"]``; a policy file from before escapes: 0, seed 0)."""
    rec = meta.get("rollout") or {}
    return (float(rec.get("escape", 0.0)) if escape is None else float(escape),
            int(rec.get("seed", 0)) if seed is None else int(seed))


def _error(msg: str) -> int:
    print(f"cr-rollout: error: {msg}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cr-rollout", description=__doc__.split("\n\n")[0])
    ap.add_argument("policy", help="policy file, checkpoint, or training run directory")
    ap.add_argument("--scenario", default=None, help="scenario name under conf/scenario/ or a YAML path "
                    "(default: the one the policy was trained on)")
    ap.add_argument("-o", "--output", default="strategies.json", help="strategies file to write")
    ap.add_argument("--png", default=None, help="PNG strip (default: next to the output, .png)")
    ap.add_argument("--escape", type=float, default=None, help="chance of a random escape move for each car not "
                    "home at a repeated configuration; 0: stop there (default: what training evaluated with, "
                    "recorded in the policy file; 0 for older files)")
    ap.add_argument("--seed", type=int, default=None, help="seed of the escape moves (default: the one training "
                    "evaluated with, so the strategy is the one training ranked)")
    ap.add_argument("--max-steps", type=int, default=None, help="step limit (default: the policy's eval limit)")
    ap.add_argument("--no-retime", action="store_true", help="write the policy's own schedule (default: retime "
                    "it: the same paths with their loops and detours cut, each car as early as the rules allow)")
    ap.add_argument("--retime-seconds", type=float, default=RETIME_SECONDS,
                    help=f"time budget of the retiming search (default {RETIME_SECONDS:g})")
    args = ap.parse_args(argv)

    from cr_opt.strategies import write_strategies
    from cr_torchrl.viz import save_strip

    try:
        net, meta, path = load_for_rollout(args.policy, warn=lambda m: print(f"cr-rollout: warning: {m}",
                                                                             file=sys.stderr))
        scenario = load_scenario(args.scenario) if args.scenario else load_scenario(meta["scenario"])
    except (CheckpointError, ScenarioError, FileNotFoundError) as e:
        return _error(str(e))
    if args.max_steps is not None and args.max_steps < 1:
        return _error(f"--max-steps: must be at least 1, got {args.max_steps}")
    options = options_of(meta, args.max_steps)
    escape, seed = escape_of(meta, args.escape, args.seed)
    if not 0.0 <= escape <= 1.0:
        return _error(f"--escape: must lie in [0, 1], got {escape:g}")
    torch.manual_seed(seed)
    if scenario.n_vehicles != len(meta["scenario"]["vehicles"]):
        print(f"cr-rollout: note: the policy was trained with {len(meta['scenario']['vehicles'])} cars, "
              f"scenario {scenario.name} has {scenario.n_vehicles}", file=sys.stderr)
    try:
        res = rollout_net(net, scenario, options, legal=bool(meta.get("legal_actions", False)), escape=escape,
                          seed=seed, body=bool(meta.get("legal_body", True)))
    except (RuntimeError, ValueError) as e:  # e.g. a scenario whose observations do not fit the network
        return _error(f"{path}: cannot drive scenario {scenario.name} with this policy ({type(e).__name__}: "
                      f"{str(e).splitlines()[0] if str(e) else ''})")
    source = {"kind": "dqn", "checkpoint": str(Path(path).resolve()), "seed": seed, "commit": git_commit(),
              "train_seed": meta.get("seed"), "makespan": res.makespan, "policy_makespan": res.makespan,
              "steps": res.steps, "escape": escape, "escapes": res.escapes,
              "frames": meta.get("frames"), "agent_steps": meta.get("agent_steps"),
              "rules": options_rules(options)}
    strategies = to_strategies(res, source)
    ev = meta.get("evaluation") or {}
    same_run = args.scenario is None and args.max_steps is None and args.escape is None and args.seed is None
    if same_run and ev and (ev.get("success"), ev.get("makespan")) != (res.success, res.makespan):
        print(f"cr-rollout: warning: training evaluated this policy as success={ev.get('success')} with makespan "
              f"{ev.get('makespan')}, this rollout gives success={res.success} with makespan {res.makespan} "
              "(a near-tie of Q-values rounded differently?)", file=sys.stderr)
    retimed = None
    if res.complete and not args.no_retime:
        try:
            retimed = retime(strategies, options.grid_rules(), time_budget_s=args.retime_seconds)
            strategies = retimed.strategies
        except Exception as e:  # noqa: BLE001 - retiming is an improvement; the policy's schedule is kept
            print(f"cr-rollout: warning: retiming failed ({type(e).__name__}: {e}); writing the policy's own "
                  "schedule", file=sys.stderr)
    out = write_strategies(args.output, strategies)
    png = Path(args.png) if args.png else Path(out).with_suffix(".png")
    try:
        save_strip(strategies, png)
    except Exception as e:  # noqa: BLE001 - a figure must not lose the strategies
        print(f"cr-rollout: could not write the PNG strip {png}: {e}", file=sys.stderr)
    n_arr = sum(res.arrived.values())
    if res.complete:
        print(f"cr-rollout: {scenario.name}: all {scenario.n_vehicles} cars arrived in {res.makespan} steps, "
              f"{res.collisions} collisions -> {out} ({png})")
        if retimed is not None:
            print(f"cr-rollout: retimed: {retimed.summary()}")
        return 0
    why = ("the policy loops" if res.looped and escape == 0.0 else f"step limit {options.max_steps} reached"
           + (f", {res.escapes} steps with escape moves" if escape > 0 else ""))
    print(f"cr-rollout: {scenario.name}: INCOMPLETE: {n_arr}/{scenario.n_vehicles} cars arrived ({why}), "
          f"{res.collisions} collisions; wrote {out} with complete: false", file=sys.stderr)
    return 2


def options_rules(options: EnvOptions) -> dict[str, Any]:
    """The grid rules the options select, every check (cr-plan --check can replay them)."""
    return options.grid_rules().to_dict()


if __name__ == "__main__":
    sys.exit(main())
