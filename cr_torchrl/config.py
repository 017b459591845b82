"""Typed schemas of the training config, registered in Hydra's ConfigStore.

``conf/config.yaml`` starts from ``train_schema`` (the :class:`TrainConfig` below), so every config group
(``conf/env/*.yaml``, ``conf/model/*.yaml``, ...) is validated against its section's dataclass when Hydra
composes it: a misspelt key or a wrong type fails before training starts. The scenario group reuses the
scenario files of ``conf/scenario/`` as they are, typed by :class:`ScenarioSchema` and turned into the
validated scenario model by :func:`cr_opt.scenario.scenario_from_dict`.

Sections are flat (as in TorchRL's ``sota-implementations/multiagent/iql.py``), one per group:
scenario, env, reward, model, collector, buffer, loss, optim, exploration, logger; plus ``train`` (budget,
evaluation, checkpoints) and top-level ``seed``, ``num_threads``, ``resume``, ``preset``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, make_dataclass
from typing import Any, get_type_hints

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from cr_torchrl.grid.rules import Rewards


@dataclass
class ScenarioSchema:
    """A scenario file of ``conf/scenario/`` (format: shared/formats.md). Optional parts default there."""

    name: str = MISSING
    cell_size: float = 2.5
    map: list[str] = MISSING
    vehicles: list[Any] = MISSING
    obstacles: list[Any] | None = None
    bounds: dict[str, Any] | None = None
    vehicle: dict[str, Any] | None = None


@dataclass
class EnvConfig:
    """Which TorchRL env runs the grid world, and its observation/episode options."""

    backend: str = "batched"  # batched: BatchedParkingEnv; pettingzoo: PettingZooWrapper (+ SerialEnv copies)
    num_envs: int = 128  # copies stepped together (pettingzoo: copies in a SerialEnv/ParallelEnv)
    parallel: bool = False  # pettingzoo only: ParallelEnv worker processes instead of SerialEnv
    pixels_per_cell: int = 2  # 2: 28 x 28 observations; 10: the paper's 140 x 140
    max_steps: int = 500  # training episodes truncate here (and bootstrap): a truncation is not an MDP end
    eval_max_steps: int = 500  # the step limit of greedy evaluation and cr-rollout
    arrival: Any | None = None  # None: each car's on_arrival from the scenario; or leave/stay, or a list


def _schema_of(cls: type, name: str) -> type:
    """A plain (mutable) dataclass with the fields and defaults of ``cls``: the single source of truth for
    the reward weights stays ``cr_torchrl.grid.rules.Rewards``."""
    hints = get_type_hints(cls)
    return make_dataclass(name, [(f.name, hints[f.name], field(default=f.default)) for f in fields(cls)])


RewardConfig = _schema_of(Rewards, "RewardConfig")
RewardConfig.__doc__ = "The reward weights of cr_torchrl.grid.rules.Rewards; ``scale`` > 0 multiplies the total."


@dataclass
class ModelConfig:
    name: str = "small"
    channels: list[int] = field(default_factory=lambda: [8, 16])
    kernels: list[int] = field(default_factory=lambda: [2, 3])
    strides: list[int] = field(default_factory=lambda: [2, 1])
    paddings: list[int] | None = None
    hidden: list[int] = field(default_factory=lambda: [128])
    dueling: bool = False
    # choose only among moves that a wall does not refuse (those are never better than Stop); the mask is
    # computed from the car's own cells, which its observation shows
    legal_actions: bool = False
    # a fixed first layer that re-encodes each grid cell's pixels as a one-hot object class (wall, free,
    # car front/back or goal front/back of each colour), then the CNN runs on the [classes, 14, 14] grid
    decode_cells: bool = False


@dataclass
class CollectorConfig:
    frames_per_batch: int = 1024  # env frames (env steps x copies) per collected batch
    total_frames: int = 2_000_000  # env-frame budget
    max_agent_steps: int | None = None  # optional budget in agent-steps (car transitions)
    init_random_frames: int = 0  # frames collected with uniform random actions before learning


@dataclass
class BufferConfig:
    size: int = 100_000  # car transitions
    batch_size: int = 256  # car transitions per gradient step
    storage: str = "tensor"  # tensor (RAM) or memmap (files under the run directory)
    prioritized: bool = False  # prioritized replay (TD-error priorities, importance weights)
    alpha: float = 0.6
    beta: float = 0.4


@dataclass
class LossConfig:
    gamma: float = 0.99
    double_dqn: bool = True
    n_steps: int = 1  # n-step returns (TD0 over n steps: steps_to_next_obs)
    loss_function: str = "l2"  # l2 or smooth_l1
    target_update: str = "hard"  # hard (every hard_update_interval updates) or soft (tau)
    hard_update_interval: int = 250
    tau: float = 0.005


@dataclass
class OptimConfig:
    lr: float = 1e-3
    lr_end: float | None = None  # linear decay to lr_end over lr_decay_frac of the budget; None: constant
    lr_decay_frac: float = 0.7
    replay_ratio: float = 1.0  # car-samples trained on per car transition collected
    max_grad_norm: float | None = 10.0
    weight_decay: float = 0.0


@dataclass
class ExplorationConfig:
    eps_start: float = 1.0
    eps_end: float = 0.05
    decay_frac: float | None = None  # decay over this fraction of collector.total_frames ...
    decay_frames: int | None = 100_000  # ... or over this many env frames
    # per-copy epsilons (Ape-X style): copy i of N explores with eps ** (1 + spread * i / (N - 1)), so some
    # copies act almost greedily while others explore; 0 gives every copy the same eps
    spread: float = 0.0


@dataclass
class LoggerConfig:
    backend: str = "tensorboard"  # tensorboard or none
    exp_name: str = "dqn"
    log_interval: int = 5  # batches between scalar logs
    progress: str = "auto"  # bar (tqdm), lines, none; auto: bar on a terminal, lines otherwise
    eval_image: bool = True


@dataclass
class TrainSectionConfig:
    eval_interval: int = 20_000  # env frames between greedy evaluations
    stop_on_solve: bool = True  # stop at the first evaluation that brings every car home, no collision
    checkpoint_interval: int = 100_000  # env frames between checkpoints (0: only at the end)
    policy_file: str = "policy.pt"


@dataclass
class TrainConfig:
    scenario: ScenarioSchema = MISSING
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
    num_threads: int = 1
    device: str = "cpu"
    resume: str | None = None  # a run directory (or a checkpoint file) to continue


def register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(name="train_schema", node=TrainConfig)


def scenario_of(cfg: DictConfig):
    """The validated scenario model of the composed config."""
    from cr_opt.scenario import scenario_from_dict

    data = OmegaConf.to_container(cfg.scenario, resolve=True)
    data = {k: v for k, v in data.items() if v is not None}
    return scenario_from_dict(data, source=f"conf/scenario/{data.get('name', '?')}")


def env_options(cfg: DictConfig, eval: bool = False):
    """The EnvOptions of the composed config (eval: the evaluation step limit)."""
    from cr_torchrl.envs.options import EnvOptions

    r = cfg.reward
    rewards = Rewards(**{f.name: r[f.name] for f in fields(Rewards)})
    arrival = cfg.env.arrival
    if arrival is not None and not isinstance(arrival, str):
        arrival = tuple(arrival)
    return EnvOptions(rewards=rewards, max_steps=int(cfg.env.eval_max_steps if eval else cfg.env.max_steps),
                      arrival=arrival, pixels_per_cell=int(cfg.env.pixels_per_cell), channels_first=True)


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
