"""Typed schemas of the training config, registered in Hydra's ConfigStore: the one place of its defaults.

``conf/config.yaml`` starts from ``train_schema`` (the :class:`TrainConfig` below). The defaults of every
field live here and are the default preset's (``preset=fast``); the files under ``conf/`` hold only what
differs from them (``preset=paper``, ``model=nature``, ``env=pettingzoo``, ``reward=authors``,
``logger=none``). Hydra type-checks every value when it composes the config; :func:`validate` then checks
ranges and choices and refuses keys the schema does not have, including keys added with ``+`` (Hydra
accepts those silently): all before any work starts.

Sections are flat (as in TorchRL's ``sota-implementations/multiagent/iql.py``), one per group:
env, reward, model, collector, buffer, loss, optim, exploration, logger, train; plus top-level ``scenario``
(a name under ``conf/scenario/`` or a path to a scenario YAML file), ``seed``, ``num_threads``, ``resume``
and ``preset``. Everything runs on the CPU (the grid core is numpy, the network is small).
"""

from __future__ import annotations

import difflib
import math
from dataclasses import MISSING as DC_MISSING
from dataclasses import dataclass, field, fields, is_dataclass, make_dataclass
from typing import Any, get_type_hints

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from cr_opt.errors import InputError
from cr_torchrl.grid.rules import BODY, DISTANCES, MOVE_CHECKS, RULES, Rewards, make_rules


class ConfigError(InputError):
    """A bad training-config value or key: ``"[<source>: ]<key>: <problem> (fix: <fix>)"``."""

    def __init__(self, source: str | None, field: str, problem: str, fix: str = ""):
        super().__init__(source or "", field, problem, fix)
        if not source:
            self.args = (str(self.args[0])[2:],)  # no source: start at the key

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass
class EnvConfig:
    """Which TorchRL env runs the grid world, and its observation/episode options."""

    backend: str = "batched"  # batched: BatchedParkingEnv; pettingzoo: PettingZooWrapper (+ SerialEnv copies)
    num_envs: int = 128  # copies stepped together (pettingzoo: copies in a SerialEnv/ParallelEnv)
    parallel: bool = False  # pettingzoo only: ParallelEnv worker processes instead of SerialEnv
    pixels_per_cell: int = 2  # 2: 28 x 28 observations; 10: the paper's 140 x 140
    # training episodes truncate here and bootstrap (the step limit is not part of the MDP); 100 steps keep
    # the replay full of recent, relevant starts
    max_steps: int = 100
    eval_max_steps: int = 500  # the step limit of greedy evaluation and cr-rollout
    # greedy evaluation and cr-rollout: at a joint configuration the rollout has met before (where a greedy
    # policy loops for ever), each car not home takes a random collision-free legal move with this chance,
    # seeded by ``seed`` (cr_torchrl/rollout.py); 0: the rollout stops at the first repeat
    eval_escape: float = 0.5
    arrival: Any | None = None  # None: each car's on_arrival from the scenario; or leave/stay, or a list
    # the grid rules the policy learns (and is evaluated) under: body (no handover; car bodies at their
    # nominal poses body_clearance apart and obstacle_clearance from the obstacles; a move that breaks one is
    # a collision), so its strategies are drivable; or plain, the paper's grid rules. The clearances
    # (metres, null: off) apply under body only; their defaults are cr_torchrl.grid.rules.BODY's.
    rules: str = "body"
    body_clearance: float | None = BODY.body_clearance
    obstacle_clearance: float | None = BODY.obstacle_clearance
    move_clearance: float | None = BODY.move_clearance  # the body swept along each move (null: no move check)
    move_check: str = BODY.move_check  # the moves the move check covers (all, reverse, start)
    # training only: each car's chance to start an episode at a random pose from which it can arrive alone
    # (exploring starts, cr_torchrl/envs/starts.py); evaluation and cr-rollout start at the scenario's start.
    # 0.5 solved both generated tuning lots that 0 left unsolved in 14.5 min (benchmarks/RESULTS.md)
    random_start: float = 0.5


def _schema_of(cls: type, name: str, **defaults: Any) -> type:
    """A plain (mutable) dataclass with the fields of ``cls``; the field defaults are ``cls``'s except the
    ones given. The reward weights' single source stays ``cr_torchrl.grid.rules.Rewards``."""
    hints = get_type_hints(cls)
    return make_dataclass(name, [(f.name, hints[f.name], field(default=defaults.get(f.name, f.default)))
                                 for f in fields(cls)])


# the paper's weights; scale 1e-3 keeps the TD targets O(1-10) (a positive factor: the same optimum)
RewardConfig = _schema_of(Rewards, "RewardConfig", scale=1e-3)
RewardConfig.__doc__ = "The reward weights of cr_torchrl.grid.rules.Rewards; ``scale`` > 0 multiplies the total."


@dataclass
class ModelConfig:
    """A fixed cell decoder, then a 1 x 1 conv per cell and a 3 x 3 / stride-2 conv, then an MLP head."""

    name: str = "small"
    channels: list[int] = field(default_factory=lambda: [16, 32])
    kernels: list[int] = field(default_factory=lambda: [1, 3])
    strides: list[int] = field(default_factory=lambda: [1, 2])
    paddings: list[int] | None = field(default_factory=lambda: [0, 1])
    hidden: list[int] = field(default_factory=lambda: [128])
    dueling: bool = False
    # choose only among moves that a wall does not refuse (those are never better than Stop); the mask is
    # computed from the car's own cells, which its observation shows. Without it every 4-car run collapsed
    # to "everybody stops".
    legal_actions: bool = True
    # with legal_actions, under env.rules=body: skip also the moves that the body rules refuse for the car
    # alone (its body at the new pose too close to an obstacle, or the move check); like wall blocks they are
    # never better than Stop, so the optimum is unchanged (no effect under plain rules)
    legal_body: bool = True
    # a fixed first layer that re-encodes each grid cell's pixels as a one-hot object class (wall, free,
    # car front/back or goal front/back of each colour), then the CNN runs on the [classes, 14, 14] grid
    decode_cells: bool = True


@dataclass
class CollectorConfig:
    frames_per_batch: int = 1024  # env frames (env steps x copies) per collected batch
    total_frames: int = 600_000  # env-frame budget
    max_agent_steps: int | None = 2_000_000  # optional budget in agent-steps (car transitions)
    init_random_frames: int = 0  # frames collected with uniform random actions before learning


@dataclass
class BufferConfig:
    size: int = 100_000  # car transitions
    batch_size: int = 256  # car transitions per gradient step
    storage: str = "tensor"  # tensor (RAM) or memmap (files under the run directory)
    # TorchRL's TensorDictPrioritizedReplayBuffer: priority |TD error|, importance weights, new
    # transitions at the highest priority seen
    prioritized: bool = True
    alpha: float = 0.6
    beta: float = 0.4


@dataclass
class LossConfig:
    gamma: float = 0.99
    double_dqn: bool = True
    n_steps: int = 3  # n-step returns (TD0 over n steps: steps_to_next_obs)
    loss_function: str = "l2"  # l2 or smooth_l1
    target_update: str = "hard"  # hard (every hard_update_interval updates) or soft (tau)
    hard_update_interval: int = 200
    tau: float = 0.005


@dataclass
class OptimConfig:
    lr: float = 1e-3
    lr_end: float | None = None  # linear decay to lr_end over lr_decay_frac of the budget; None: constant
    lr_decay_frac: float = 0.7
    replay_ratio: float = 3.0  # car-samples trained on per car transition collected (3 made 4 cars learn)
    max_grad_norm: float | None = 10.0
    weight_decay: float = 0.0


@dataclass
class ExplorationConfig:
    eps_start: float = 1.0
    eps_end: float = 0.05
    decay_frac: float | None = None  # decay over this fraction of collector.total_frames ...
    decay_frames: int | None = 150_000  # ... or over this many env frames
    # per-copy epsilons (Ape-X style): copy i of N explores with eps ** (1 + spread * i / (N - 1)), so some
    # copies act almost greedily while others explore; 0 gives every copy the same eps
    spread: float = 0.0


@dataclass
class LoggerConfig:
    backend: str = "tensorboard"  # tensorboard or none
    exp_name: str = "dqn"
    log_interval: int = 5  # batches between scalar logs
    progress: str = "auto"  # bar (tqdm), lines, none; auto: bar on a terminal, lines otherwise
    eval_image: bool = True  # the Fig. 7 strip of the greedy rollout at each evaluation (eval/rollout)


STOPS = ("first_solve", "best", "budget")


@dataclass
class TrainSectionConfig:
    eval_interval: int = 16_384  # env frames between greedy evaluations
    # once solved, evaluate this often (env frames; the greedy rollout is cheap) to catch good snapshots
    eval_interval_solved: int = 4_096
    # first_solve: stop at the first evaluation that brings every car home with no collision;
    # best: go on after that until the best makespan reaches the lower bound (the longest single-car
    # shortest path) or the patience is spent; budget: run the whole budget. policy.pt is always the best
    # evaluated policy (success, then makespan, then collisions).
    stop: str = "best"
    # stop=best: after the first solve, at most patience x (the frames the first solve took) more frames
    patience: float = 1.0
    checkpoint_minutes: float = 2.0  # wall-clock minutes between checkpoints (0: only at the end)
    # a wall-clock budget for the training loop (minutes, counted across resumes; null: none): the run then
    # ends like a spent frame budget (stopped: time budget), with its final evaluation, checkpoint,
    # policy.pt (the best evaluated policy) and result.json. Unlike the frame budgets it depends on the
    # machine's speed, so a capped run is reproducible only up to where the cap cut it
    max_minutes: float | None = None
    policy_file: str = "policy.pt"
    # rank successful evaluations by the makespan of their strategies after retiming (cr_torchrl/planner/
    # retime.py: the same paths, loops and detours cut, every car as early as the rules allow), which is
    # what cr-rollout writes; the stop at the lower bound uses it too. false: the policy's own makespan
    retime: bool = True


@dataclass
class TrainConfig:
    scenario: str = "parking_4v"  # a name under conf/scenario/ or a path to a scenario YAML file
    env: EnvConfig = field(default_factory=EnvConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    collector: CollectorConfig = field(default_factory=CollectorConfig)
    buffer: BufferConfig = field(default_factory=BufferConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    train: TrainSectionConfig = field(default_factory=TrainSectionConfig)
    preset: str = "fast"
    seed: int = 0
    # torch threads of the gradient updates: 2 trained 1.39x faster than 1 on the idle 2-core CPU (30,720
    # frames, 2026-12-17); give 1 per job when jobs run side by side (the joblib launcher)
    num_threads: int = 2
    resume: str | None = None  # a run directory (or a checkpoint file) to continue


def register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)


def schema_config() -> DictConfig:
    """The defaults, as a typed config (what ``cr-train`` composes with no overrides, minus the preset files)."""
    return OmegaConf.structured(TrainConfig)


# ------------------------------------------------------------------------------------------------------
# validation: before any work
# ------------------------------------------------------------------------------------------------------
def _unknown_keys(data: Any, schema: type, prefix: str = "") -> list[tuple[str, list[str]]]:
    """(dotted key, known keys at that level) for every key of ``data`` that ``schema`` does not have."""
    out: list[tuple[str, list[str]]] = []
    if not isinstance(data, dict):
        return out
    hints = get_type_hints(schema)
    known = [f.name for f in fields(schema)]
    for k, v in data.items():
        if k not in known:
            out.append((f"{prefix}{k}", known))
            continue
        sub = hints[k]
        if is_dataclass(sub):
            out += _unknown_keys(v, sub, f"{prefix}{k}.")
    return out


def _fail(key: str, problem: str, fix: str = "", source: str | None = None) -> ConfigError:
    return ConfigError(source, key, problem, fix)


def validate(cfg: DictConfig | dict, source: str | None = None) -> None:
    """Refuse unknown keys and bad values with one :class:`ConfigError` naming the key and the fix."""
    data = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    data = {k: v for k, v in data.items() if k != "hydra"}
    unknown = _unknown_keys(data, TrainConfig)
    if unknown:
        key, known = unknown[0]
        leaf = key.rsplit(".", 1)[-1]
        near = difflib.get_close_matches(leaf, known, n=1)
        parent = key.rsplit(".", 1)[0] + "." if "." in key else ""
        hint = f"did you mean {parent}{near[0]}?" if near else f"the keys here are {', '.join(known)}"
        raise _fail(key, "unknown key (the schema has no such field; a '+' does not add one)", hint, source)

    def get(path: str) -> Any:
        node: Any = data
        for part in path.split("."):
            node = node[part]
        return node

    def check(path: str, ok: bool, problem: str, fix: str) -> None:
        if not ok:
            raise _fail(path, f"{problem}, got {get(path)!r}", fix, source)

    def positive(path: str, integer: bool = False) -> None:
        v = get(path)
        check(path, v is not None and v > 0 and (not integer or float(v).is_integer()),
              "must be a positive " + ("integer" if integer else "number"), "give a value > 0")

    def choice(path: str, options: tuple[str, ...]) -> None:
        check(path, get(path) in options, "unknown choice", f"use one of {', '.join(options)}")

    def unit(path: str, closed_low: bool = True) -> None:
        v = get(path)
        ok = v is not None and (0 <= v <= 1 if closed_low else 0 < v <= 1)
        check(path, ok, "must lie in " + ("[0, 1]" if closed_low else "(0, 1]"), "give a fraction")

    choice("env.backend", ("batched", "pettingzoo"))
    choice("env.rules", RULES)
    choice("env.move_check", MOVE_CHECKS)
    for k in ("body_clearance", "obstacle_clearance", "move_clearance"):
        try:
            make_rules("body", **{k: get(f"env.{k}")})
        except (ValueError, TypeError) as e:
            raise _fail(f"env.{k}", f"{e}", "give a distance in metres, or null to switch the check off",
                        source) from None
    positive("env.num_envs", integer=True)
    unit("env.random_start")
    check("env.pixels_per_cell", get("env.pixels_per_cell") >= 2, "must be at least 2",
          "use 2 (28 x 28 observations) or more; 10 gives the paper's 140 x 140")
    positive("env.max_steps", integer=True)
    positive("env.eval_max_steps", integer=True)
    unit("env.eval_escape")
    r = get("reward")
    check("reward.metric", r["metric"] in DISTANCES, "unknown distance", f"use one of {', '.join(DISTANCES)}")
    check("reward.scale", r["scale"] is not None and r["scale"] > 0, "must be positive (a factor on the whole "
          "reward; it may not change what is optimised)", "give a value > 0, e.g. 1e-3")
    for k in ("collision", "stop", "distance", "time", "goal"):
        check(f"reward.{k}", r[k] is not None and math.isfinite(r[k]), "must be a finite number", "give a number")
    for k in ("channels", "kernels", "strides", "hidden"):
        v = get(f"model.{k}")
        check(f"model.{k}", all(isinstance(x, int) and x > 0 for x in v), "must be positive integers",
              "e.g. [16, 32]")
    m = get("model")
    check("model.kernels", len(m["channels"]) == len(m["kernels"]) == len(m["strides"]),
          f"channels, kernels and strides must have the same length ({len(m['channels'])}, {len(m['kernels'])}, "
          f"{len(m['strides'])})", "give one entry per conv layer")
    check("model.paddings", m["paddings"] is None or len(m["paddings"]) == len(m["channels"]),
          "must have one entry per conv layer", "give one padding per entry of model.channels, or null")
    positive("collector.frames_per_batch", integer=True)
    positive("collector.total_frames", integer=True)
    if get("collector.max_agent_steps") is not None:
        positive("collector.max_agent_steps", integer=True)
    check("collector.init_random_frames", get("collector.init_random_frames") >= 0, "must be >= 0", "give 0 or more")
    positive("buffer.size", integer=True)
    positive("buffer.batch_size", integer=True)
    check("buffer.batch_size", get("buffer.batch_size") <= get("buffer.size"), "is larger than buffer.size "
          f"({get('buffer.size')})", "raise buffer.size or lower buffer.batch_size")
    choice("buffer.storage", ("tensor", "memmap"))
    check("buffer.alpha", get("buffer.alpha") >= 0, "must be >= 0", "0 is uniform sampling, 0.6 is usual")
    check("buffer.beta", get("buffer.beta") >= 0, "must be >= 0", "0.4 is usual")
    check("loss.gamma", 0 < get("loss.gamma") <= 1, "must lie in (0, 1]", "e.g. 0.99")
    positive("loss.n_steps", integer=True)
    choice("loss.loss_function", ("l2", "smooth_l1"))
    choice("loss.target_update", ("hard", "soft"))
    positive("loss.hard_update_interval", integer=True)
    unit("loss.tau", closed_low=False)
    positive("optim.lr")
    if get("optim.lr_end") is not None:
        positive("optim.lr_end")
    unit("optim.lr_decay_frac", closed_low=False)
    positive("optim.replay_ratio")
    if get("optim.max_grad_norm") is not None:
        positive("optim.max_grad_norm")
    check("optim.weight_decay", get("optim.weight_decay") >= 0, "must be >= 0", "give 0 or more")
    unit("exploration.eps_start")
    unit("exploration.eps_end")
    e = get("exploration")
    if e["decay_frames"] is None and e["decay_frac"] is None:
        raise _fail("exploration.decay_frames", "decay_frames and decay_frac are both null",
                    "give one of them", source)
    if e["decay_frames"] is not None:
        positive("exploration.decay_frames", integer=True)
    else:
        unit("exploration.decay_frac", closed_low=False)
    check("exploration.spread", e["spread"] >= 0, "must be >= 0", "0 gives every copy the same epsilon")
    choice("logger.backend", ("tensorboard", "none"))
    choice("logger.progress", ("auto", "bar", "lines", "none"))
    positive("logger.log_interval", integer=True)
    positive("train.eval_interval", integer=True)
    positive("train.eval_interval_solved", integer=True)
    choice("train.stop", STOPS)
    check("train.patience", get("train.patience") >= 0, "must be >= 0", "e.g. 1.0: as many frames again as the "
          "first solve took")
    check("train.checkpoint_minutes", get("train.checkpoint_minutes") >= 0, "must be >= 0",
          "0 writes a checkpoint only at the end")
    if get("train.max_minutes") is not None:
        positive("train.max_minutes")
    check("train.policy_file", bool(get("train.policy_file")), "must be a file name", "e.g. policy.pt")
    positive("num_threads", integer=True)
    check("scenario", bool(get("scenario")), "missing", "give a name under conf/scenario/ or a YAML path")


# ------------------------------------------------------------------------------------------------------
# views of the composed config
# ------------------------------------------------------------------------------------------------------
def load_scenario_of(cfg: DictConfig):
    """The validated scenario model of ``cfg.scenario`` (a name or a YAML path; its errors name the file)."""
    from cr_opt.scenario import load_scenario

    return load_scenario(str(cfg.scenario))


def env_options(cfg: DictConfig, eval: bool = False):
    """The EnvOptions of the composed config (eval: the evaluation step limit)."""
    from cr_torchrl.envs.options import EnvOptions

    r = cfg.reward
    rewards = Rewards(**{f.name: r[f.name] for f in fields(Rewards)})
    arrival = cfg.env.arrival
    if arrival is not None and not isinstance(arrival, str):
        arrival = tuple(arrival)
    return EnvOptions(rewards=rewards, max_steps=int(cfg.env.eval_max_steps if eval else cfg.env.max_steps),
                      arrival=arrival, pixels_per_cell=int(cfg.env.pixels_per_cell), channels_first=True,
                      random_start=0.0 if eval else float(cfg.env.random_start), **rule_options(cfg))


RULE_KEYS = ("rules", "body_clearance", "obstacle_clearance", "move_clearance", "move_check")


def rule_options(cfg: DictConfig) -> dict[str, Any]:
    """The EnvOptions keywords of the grid rules (also stored in policy files, for cr-rollout)."""
    return {k: (str(cfg.env[k]) if k in ("rules", "move_check") else cfg.env[k]) for k in RULE_KEYS}


def flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    """A flat dict of scalars (for TensorBoard hparams); lists become strings."""
    if isinstance(d, DictConfig):
        d = OmegaConf.to_container(d, resolve=True)
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        elif isinstance(v, (int, float, str, bool)):
            out[key] = v
        elif v is None:
            out[key] = "None"
        else:
            out[key] = str(v)
    return out


def defaults_of(cls: type) -> dict[str, Any]:
    """The field defaults of a schema dataclass (for docs and tests)."""
    out = {}
    for f in fields(cls):
        if f.default is not DC_MISSING:
            out[f.name] = f.default
        elif f.default_factory is not DC_MISSING:  # type: ignore[misc]
            out[f.name] = f.default_factory()  # type: ignore[misc]
    return out
