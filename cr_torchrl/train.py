"""``cr-train``: shared-parameter DQN for every car of a scenario (Hydra app over ``conf/``).

One readable loop, in the style of TorchRL's ``sota-implementations/multiagent/iql.py``:

    collector (epsilon-greedy policy, batched or PettingZoo env)
      -> n-step returns per car (stopping at the car's own done; truncation bootstraps)
      -> TorchRL replay buffer of car transitions (prioritized by default; finished cars masked out)
      -> DQNLoss (double DQN, TD0 over n steps via steps_to_next_obs) + target-network updater
      -> periodic greedy evaluation on one copy; policy.pt is the best evaluated policy (success, then
         makespan, then collisions); ``train.stop`` decides when to stop (first_solve | best | budget)
      -> TensorBoard scalars, the Fig. 7 strip of each evaluation, hparams; atomic checkpoints.

Examples::

    cr-train                                   # default preset: parking_4v, learns fast on CPU
    cr-train scenario=parking_2v env=pettingzoo
    cr-train scenario=path/to/lot.yaml         # any scenario file
    cr-train preset=paper
    cr-train -m reward.collision=-1000,-100 reward.stop=-10,-1 hydra/launcher=joblib
    cr-train resume=outputs/2026-01-01/12-00-00   # continue a run where it stopped

Every output goes under the Hydra run directory (``hydra.run.dir``; Hydra 1.3 does not chdir): ``tb/``
(TensorBoard), ``checkpoints/last.pt`` (every ``train.checkpoint_minutes`` and at the end),
``policy.pt`` (the best evaluated policy, the small file ``cr-rollout`` reads), ``train_config.yaml`` and
``result.json``. ``train.max_minutes`` caps the loop's wall-clock: the run then ends as a spent budget does
(``stopped: time budget``), with the best evaluated policy in ``policy.pt``. Ctrl-C or SIGTERM finishes the
current batch, writes all of them (``stopped: interrupted``) and exits with one line (status 130 / 143); a
second Ctrl-C aborts at once.
``resume=<run dir>`` continues in that run directory with its saved config; value overrides given with it
(e.g. a larger ``collector.total_frames``) are applied on top.
"""

from __future__ import annotations

import copy
import math
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from cr_opt.atomic import atomic_write_json
from cr_torchrl.config import ConfigError, env_options, flatten, register_configs, rule_options, validate

GROUP = "agents"
CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf" / "train")  # not conf/: its scenario/ would be a group
PRIORITY_EPS = 1e-3  # priorities are (|TD error| + eps) ** alpha


# ------------------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------------------
def make_env(cfg: DictConfig, scenario, options):
    from cr_torchrl.envs.batched import BatchedParkingEnv

    backend, n = cfg.env.backend, int(cfg.env.num_envs)
    if backend == "batched":
        return BatchedParkingEnv(scenario, num_envs=n, options=options)
    from cr_torchrl.envs.wrap import make_pettingzoo_env

    if cfg.env.parallel and n > 1:
        from torchrl.envs import ParallelEnv

        return ParallelEnv(n, _PZFactory(scenario, options))
    return make_pettingzoo_env(scenario, num_copies=n, options=options)


class _PZFactory:
    """Picklable env factory for ParallelEnv workers."""

    def __init__(self, scenario, options):
        self.scenario, self.options = scenario, options

    def __call__(self):
        from cr_torchrl.envs.pettingzoo_env import ParkingEnv
        from cr_torchrl.envs.wrap import wrap

        return wrap(ParkingEnv(self.scenario, options=self.options))


def make_replay_buffer(cfg: DictConfig, run_dir: Path, seed: int):
    """TorchRL's replay buffer of car transitions: ``TensorDictPrioritizedReplayBuffer`` (its
    ``PrioritizedSampler`` sum tree) when ``buffer.prioritized``, else uniform. Sampling draws from its own
    seeded generator, which its ``state_dict`` saves."""
    from torchrl.data import (
        LazyMemmapStorage,
        LazyTensorStorage,
        TensorDictPrioritizedReplayBuffer,
        TensorDictReplayBuffer,
    )
    from torchrl.data.replay_buffers import RandomSampler

    size = int(cfg.buffer.size)
    storage = (LazyMemmapStorage(size, scratch_dir=str(run_dir / "buffer")) if cfg.buffer.storage == "memmap"
               else LazyTensorStorage(size))
    gen = torch.Generator().manual_seed(seed)
    if cfg.buffer.prioritized:
        return TensorDictPrioritizedReplayBuffer(alpha=float(cfg.buffer.alpha), beta=float(cfg.buffer.beta),
                                                 eps=PRIORITY_EPS, storage=storage, priority_key="priority",
                                                 batch_size=int(cfg.buffer.batch_size), generator=gen)
    return TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=int(cfg.buffer.batch_size),
                                  generator=gen)


def keep_freed_memory() -> bool:
    """Have glibc's malloc keep freed blocks of up to 64 MiB for reuse instead of returning them to the
    kernel. Every gradient step allocates and frees the same activation tensors of 1-2 MB; under glibc's
    default thresholds many of them are fresh mmaps whose pages the kernel zeroes again each time. Same
    results; a no-op (False) where the C library is not glibc."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's mallopt parameters (malloc.h)
        return bool(libc.mallopt(m_mmap_threshold, 64 << 20)) and bool(libc.mallopt(m_trim_threshold, 256 << 20))
    except (OSError, AttributeError):
        return False


def linear(start: float, end: float, frac: float) -> float:
    frac = min(max(frac, 0.0), 1.0)
    return start + (end - start) * frac


def nstep_car_transitions(data: TensorDict, n_steps: int, gamma: float,
                          encode: Callable[[torch.Tensor], torch.Tensor] | None = None) -> TensorDict:
    """Per-car transitions of a collected batch ``[N, T]`` with n-step returns.

    ``encode``: what is stored of each observation (``SharedCNN.encode``: its cell classes); default the
    image itself.

    For the car at (env e, step t) the return sums gamma^k r_{t+k} for k < m, where m stops at n, at the
    car's own done (arrival or truncation, inclusive) and at the end of the batch; the bootstrap is the
    observation after step t+m-1 with discount gamma^m (``steps_to_next_obs`` = m), and ``terminated`` is
    that step's. Cars that were not driving at step t (mask False) are dropped.
    """
    obs = data.get((GROUP, "observation"))  # [N, T, n, C, H, W]
    N, T, n = obs.shape[:3]
    nxt = data.get("next")
    rew = nxt.get((GROUP, "reward")).reshape(N, T, n)
    done = nxt.get((GROUP, "done")).reshape(N, T, n)
    term = nxt.get((GROUP, "terminated")).reshape(N, T, n)
    mask = data.get((GROUP, "mask")).reshape(N, T, n)
    action = data.get((GROUP, "action")).reshape(N, T, n)
    t_idx = torch.arange(T).view(1, T, 1).expand(N, T, n)
    R = rew.clone()
    last = t_idx.clone()
    m = torch.ones(N, T, n, dtype=torch.int64)
    alive = ~done
    e_idx = torch.arange(N).view(N, 1, 1).expand(N, T, n)
    c_idx = torch.arange(n).view(1, 1, n).expand(N, T, n)
    for k in range(1, n_steps):
        tk = t_idx + k
        inb = tk < T
        tkc = tk.clamp(max=T - 1)
        valid = alive & inb
        r_k = rew[e_idx, tkc, c_idx]
        R = R + valid * (gamma ** k) * r_k
        last = torch.where(valid, tkc, last)
        m = m + valid
        alive = valid & ~done[e_idx, tkc, c_idx]
    sel = mask
    e, t, c = e_idx[sel], t_idx[sel], c_idx[sel]
    tl = last[sel]
    next_obs = nxt.get((GROUP, "observation"))
    M = e.numel()
    encode = encode or (lambda x: x)
    out = TensorDict({
        GROUP: {"observation": encode(obs[e, t, c]), "action": action[e, t, c],
                "mask": torch.ones(M, dtype=torch.bool), "steps_to_next_obs": m[sel].unsqueeze(-1)},
        "next": {GROUP: {"observation": encode(next_obs[e, tl, c]), "reward": R[sel].unsqueeze(-1).float(),
                         "done": done[e, tl, c].unsqueeze(-1), "terminated": term[e, tl, c].unsqueeze(-1)}},
    }, batch_size=[M])
    amask = data.get((GROUP, "action_mask"), None)
    if amask is not None:
        out.set((GROUP, "action_mask"), amask[e, t, c])
        out.set(("next", GROUP, "action_mask"), nxt.get((GROUP, "action_mask"))[e, tl, c])
    return out


class EpisodeStats:
    """Running per-env episode accumulators over collected batches (copies end episodes at different times)."""

    def __init__(self, N: int, n: int):
        self.ret = np.zeros((N, n))
        self.coll = np.zeros(N)
        self.arrived = np.zeros((N, n), dtype=bool)
        self.len = np.zeros(N, dtype=np.int64)
        self.done_eps: list[dict[str, Any]] = []

    def update(self, data: TensorDict) -> None:
        nxt = data.get("next")
        N, T = data.batch_size[:2]
        rew = nxt.get((GROUP, "reward")).reshape(N, T, -1).numpy()
        term = nxt.get((GROUP, "terminated")).reshape(N, T, -1).numpy()
        mask = data.get((GROUP, "mask")).reshape(N, T, -1).numpy()
        coll = nxt.get((GROUP, "info", "collision")).reshape(N, T, -1).numpy()
        root_done = nxt.get("done").reshape(N, T).numpy()
        for t in range(T):
            self.ret += rew[:, t]
            self.coll += (coll[:, t] * mask[:, t]).sum(-1)
            self.arrived |= term[:, t] & mask[:, t]
            self.len += 1
            for e in np.nonzero(root_done[:, t])[0]:
                self.done_eps.append({"ret": self.ret[e].copy(), "coll": float(self.coll[e]),
                                      "success": float(self.arrived[e].mean()), "len": int(self.len[e])})
                self.ret[e] = 0
                self.coll[e] = 0
                self.arrived[e] = False
                self.len[e] = 0

    def pop(self) -> list[dict[str, Any]]:
        eps, self.done_eps = self.done_eps, []
        return eps

    def state_dict(self) -> dict[str, Any]:
        return {"ret": self.ret.copy(), "coll": self.coll.copy(), "arrived": self.arrived.copy(),
                "len": self.len.copy()}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        if sd["ret"].shape == self.ret.shape:  # the same number of copies (num_envs may change on resume)
            self.ret, self.coll, self.arrived, self.len = sd["ret"], sd["coll"], sd["arrived"], sd["len"]


class TargetUpdater:
    """TorchRL's HardUpdate / SoftUpdate with a ``state_dict`` (HardUpdate counts updates since its copy)."""

    def __init__(self, loss, cfg: DictConfig):
        from torchrl.objectives import HardUpdate, SoftUpdate

        self.inner = (HardUpdate(loss, value_network_update_interval=int(cfg.loss.hard_update_interval))
                      if cfg.loss.target_update == "hard" else SoftUpdate(loss, tau=float(cfg.loss.tau)))

    def step(self) -> None:
        self.inner.step()

    def state_dict(self) -> dict[str, Any]:
        return {"counter": int(getattr(self.inner, "counter", 0))}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        if hasattr(self.inner, "counter"):
            self.inner.counter = int(sd["counter"])


@dataclass
class TrainState:
    """Everything ``resume=`` needs, saved and restored in one place (:meth:`state_dict` /
    :meth:`load_state_dict`): plain counters and records as they are, and each stateful object through its
    own ``state_dict`` (the network, the loss with its target network, the optimiser, TorchRL's replay
    buffer: storage, sampler, writer and generator; the target updater and the episode accumulators)."""

    frames: int = 0
    agent_steps: int = 0
    updates: int = 0
    batches: int = 0
    evals: int = 0
    update_credit: float = 0.0
    elapsed_s: float = 0.0  # training wall-clock before this process
    history: list[dict[str, Any]] = field(default_factory=list)  # every evaluation
    best: dict[str, Any] | None = None  # the best evaluation so far
    first_solve: dict[str, Any] | None = None  # the first evaluation that solved
    best_weights: dict[str, Any] | None = None  # the Q-network's state_dict at the best evaluation
    net: Any = None
    loss: Any = None
    optim: Any = None
    buffer: Any = None
    updater: Any = None
    stats: Any = None

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.state_dict() if hasattr(v, "state_dict") else copy.deepcopy(v)
        out["torch_rng"] = torch.get_rng_state()
        return out

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if hasattr(v, "load_state_dict"):
                v.load_state_dict(sd[f.name])
            else:
                setattr(self, f.name, sd[f.name])
        torch.set_rng_state(sd["torch_rng"])


def eval_env_rules(env) -> dict[str, Any]:
    """The rules the evaluation env's core applies (every check, as in cr-plan --check's options)."""
    return getattr(env, "base_env", env).core.rules.to_dict()


def eval_rank(ev: dict[str, Any]) -> tuple:
    """Order of evaluations: a success beats any failure; among successes the shorter makespan after
    retiming (where it was retimed), then the shorter makespan of the policy, then fewer collisions; among
    failures more cars home, then fewer collisions, then the arrived cars' makespan."""
    if ev["success"]:
        return (1, -strategy_makespan(ev), -ev["makespan"], -ev["collisions"])
    return (0, ev["arrived"], -ev["collisions"], -(ev["makespan_arrived"] or 0))


def rollout_key(res) -> str:
    """What identifies a rollout's schedule (every car's cells at every step): the caches' key."""
    return repr(sorted((k, [(p.front, p.back) for p in v]) for k, v in res.states.items()))


def strategy_makespan(ev: dict[str, Any]) -> int:
    """The makespan of the strategies a successful evaluation gives: retimed where it was retimed."""
    m = ev.get("makespan_retimed")
    return int(ev["makespan"] if m is None else m)


def makespan_lower_bound(scenario, options) -> int | None:
    """The longest single-car shortest path to arrival (BFS in the grid core, each car alone): no joint
    plan is shorter. None if some car cannot arrive even alone."""
    from cr_torchrl.envs.options import build_core
    from cr_torchrl.planner.heuristics import UNREACHABLE, car_moves, pose_table

    core, _ = build_core(scenario, options)
    table = pose_table(core)
    worst = 0
    for i, v in enumerate(core.scenario.vehicles):
        d = int(car_moves(core, table, i).dist[table.index_of(v.start)])
        if d >= UNREACHABLE:
            return None
        worst = max(worst, d)
    return worst


class Progress:
    """tqdm bar on a terminal, plain live lines otherwise."""

    def __init__(self, mode: str, total: int, initial: int = 0):
        if mode == "auto":
            mode = "bar" if sys.stderr.isatty() else "lines"
        self.mode, self.bar, self.last_line = mode, None, 0.0
        if mode == "bar":
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, unit="fr", unit_scale=True, dynamic_ncols=True)

    def update(self, frames: int, total_frames: int, info: dict[str, Any], force: bool = False) -> None:
        text = " ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in info.items())
        if self.bar is not None:
            self.bar.n = frames
            self.bar.set_postfix_str(text, refresh=False)
            self.bar.refresh()
        elif self.mode == "lines" and (force or time.time() - self.last_line > 5.0):
            self.last_line = time.time()
            print(f"[cr-train] frames {frames}/{total_frames} {text}", flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


_SECOND_SIGNAL = False  # a KeyboardInterrupt from the second signal (the loop had been asked to stop)


class StopSignals:
    """SIGINT / SIGTERM ask the loop to stop after the current batch (it then saves everything); a second
    one raises KeyboardInterrupt at once. Installed only in the main thread (Python's rule)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self):
        self.received: int | None = None
        self._previous: dict[int, Any] = {}

    def _handler(self, signum, frame) -> None:
        global _SECOND_SIGNAL
        if self.received is not None:
            _SECOND_SIGNAL = True
            raise KeyboardInterrupt
        self.received = signum
        print(f"\n[cr-train] {signal.Signals(signum).name}: stopping after this batch and saving (again to abort)",
              file=sys.stderr, flush=True)

    def __enter__(self) -> StopSignals:
        try:
            for s in self.SIGNALS:
                self._previous[s] = signal.signal(s, self._handler)
        except ValueError:  # not the main thread: leave the process's handlers alone
            self._previous = {}
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._previous.items():
            signal.signal(s, h)

    @property
    def name(self) -> str | None:
        return signal.Signals(self.received).name if self.received is not None else None


# ------------------------------------------------------------------------------------------------------
# the training run
# ------------------------------------------------------------------------------------------------------
def train(cfg: DictConfig, run_dir: str | Path, resume_ckpt: dict | None = None, scenario=None) -> dict[str, Any]:
    """Train under ``cfg`` writing into ``run_dir``; returns the result summary (also result.json).

    ``scenario``: the scenario model (default: ``cfg.scenario`` loaded; a resumed run passes the one its
    checkpoint holds). Bad config values raise :class:`ConfigError` before anything is built."""
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.objectives import DQNLoss, ValueEstimators

    from cr_opt.scenario import load_scenario
    from cr_torchrl.checkpoint import CHECKPOINT_KIND, atomic_torch_save, checkpoint_path
    from cr_torchrl.models import build_qnet, egreedy, policy_record, q_policy, save_policy_file
    from cr_torchrl.rollout import greedy_rollout, make_eval_env, to_strategies

    validate(cfg)
    scenario = load_scenario(scenario if scenario is not None else str(cfg.scenario))
    t_start = time.time()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(cfg.num_threads))
    keep_freed_memory()
    seed = int(cfg.seed)
    torch.manual_seed(seed)  # exploration and init; replay sampling has its own generator (the world is deterministic)

    options, eval_options = env_options(cfg), env_options(cfg, eval=True)
    env = make_env(cfg, scenario, options)
    masked, body_mask = bool(cfg.model.legal_actions), bool(cfg.model.legal_body)
    if masked:
        from torchrl.envs import TransformedEnv

        from cr_torchrl.envs.options import build_core
        from cr_torchrl.models import LegalActions

        env = TransformedEnv(env, LegalActions(build_core(scenario, options)[0], body=body_mask))
    env.set_seed(seed)
    n_cars = scenario.n_vehicles
    action_spec = env.full_action_spec_unbatched
    obs_shape = tuple(env.observation_spec[GROUP, "observation"].shape[-3:])
    eval_env = make_eval_env(scenario, eval_options, masked)
    if masked:  # evaluate with the training's mask (make_eval_env's LegalActions masks body moves by default)
        from cr_torchrl.models import LegalActions

        assert isinstance(eval_env.transform, LegalActions), type(eval_env.transform)
        eval_env.transform.body = body_mask

    net = build_qnet(cfg.model, obs_shape, ppc=int(cfg.env.pixels_per_cell))
    policy = q_policy(net, action_spec, masked=masked)
    explore = egreedy(action_spec, cfg.exploration.eps_start, masked=masked)
    explore_policy = TensorDictSequential(policy, explore)

    loss = DQNLoss(policy, delay_value=True, double_dqn=bool(cfg.loss.double_dqn), action_space=action_spec,
                   loss_function=cfg.loss.loss_function)
    loss.set_keys(action_value=(GROUP, "action_value"), action=(GROUP, "action"),
                  value=(GROUP, "chosen_action_value"), reward=(GROUP, "reward"), done=(GROUP, "done"),
                  terminated=(GROUP, "terminated"))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=float(cfg.loss.gamma))
    loss.value_estimator.set_keys(steps_to_next_obs=(GROUP, "steps_to_next_obs"))
    loss.loss_mask_key = (GROUP, "mask")
    updater = TargetUpdater(loss, cfg)
    optim = torch.optim.Adam(loss.parameters(), lr=float(cfg.optim.lr), weight_decay=float(cfg.optim.weight_decay))
    rb = make_replay_buffer(cfg, run_dir, seed)
    prioritized = bool(cfg.buffer.prioritized)

    S = TrainState(net=net, loss=loss, optim=optim, buffer=rb, updater=updater,
                   stats=EpisodeStats(int(cfg.env.num_envs), n_cars))
    if resume_ckpt is not None:
        S.load_state_dict(resume_ckpt["state"])
    lower_bound = makespan_lower_bound(scenario, eval_options)

    logger = None
    if cfg.logger.backend == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        logger = TensorboardLogger(exp_name=str(cfg.logger.exp_name), log_dir=str(run_dir / "tb"))

    def log(name: str, value: float) -> None:
        if logger is not None:
            logger.log_scalar(name, float(value), step=S.frames)

    def wall() -> float:
        return S.elapsed_s + time.time() - t_start

    meta = {"scenario": scenario.to_dict(), "seed": seed, "preset": cfg.preset, "legal_actions": masked,
            "legal_body": body_mask,
            "env_options": {"rewards": dict(OmegaConf.to_container(cfg.reward)),
                            "max_steps": int(cfg.env.eval_max_steps),
                            "arrival": OmegaConf.to_container(cfg.env, resolve=True)["arrival"],
                            "pixels_per_cell": int(cfg.env.pixels_per_cell), **rule_options(cfg)}}
    rollout_rec = {"escape": float(cfg.env.eval_escape), "seed": seed}  # what every evaluation of this process uses
    model_cfg = {**OmegaConf.to_container(cfg.model, resolve=True), "ppc": int(cfg.env.pixels_per_cell)}

    def policy_meta(ev: dict[str, Any] | None) -> dict[str, Any]:
        at = ev or {"frames": S.frames, "agent_steps": S.agent_steps}
        # the escapes of the evaluation itself (a resumed run may evaluate with others than its best was)
        return {**meta, "rollout": at.get("rollout", rollout_rec), "frames": at["frames"],
                "agent_steps": at["agent_steps"],
                "evaluation": ev and {k: ev[k] for k in ("success", "arrived", "collisions", "makespan")}}

    def save_checkpoint() -> Path:
        before = S.elapsed_s
        S.elapsed_s = wall()  # the checkpoint's total; this process goes on counting from t_start
        ckpt = {"kind": CHECKPOINT_KIND, "config": OmegaConf.to_container(cfg, resolve=True),
                "scenario": scenario.to_dict(),
                "policy": policy_record(net, model_cfg, policy_meta(None)),
                "best_policy": (policy_record(net, model_cfg, policy_meta(S.best), S.best_weights)
                                if S.best_weights is not None else None),
                "state": S.state_dict()}
        try:
            return atomic_torch_save(ckpt, checkpoint_path(run_dir))
        finally:
            S.elapsed_s = before

    strip_cache: dict[str, Any] = {}
    retime_cache: dict[str, Any] = {}
    eval_rules = getattr(eval_env, "base_env", eval_env).core.rules

    def retimed_makespan(res) -> int | None:
        """The makespan of a successful rollout after retiming (what cr-rollout writes); cached per rollout."""
        if not (cfg.train.retime and res.success):
            return None
        from cr_torchrl.planner.retime import retime

        key = rollout_key(res)
        if retime_cache.get("key") != key:
            t0 = time.time()
            try:
                value = retime(to_strategies(res, {"kind": "dqn"}), eval_rules).makespan
            except Exception as e:  # noqa: BLE001 - an evaluation must not end the run; rank it unretimed
                print(f"[cr-train] warning: retiming the evaluation failed ({type(e).__name__}: {e})", flush=True)
                value = None
            retime_cache.update(key=key, value=value, seconds=retime_cache.get("seconds", 0.0) + time.time() - t0)
        return retime_cache["value"]

    def log_strip(res) -> None:
        """The Fig. 7 strip (``cr-figures steps``) of the rollout; redrawn only when the rollout changed."""
        from cr_torchrl.viz import strip_array

        key = rollout_key(res)
        if strip_cache.get("key") != key:
            strip_cache.update(key=key, img=strip_array(to_strategies(res, {"kind": "dqn"})))
        logger.experiment.add_image("eval/rollout", strip_cache["img"], global_step=S.frames, dataformats="HWC")

    eval_seconds = [0.0]  # this process's seconds in evaluate() (rollout, retiming, strip, policy.pt)

    def evaluate() -> dict[str, Any]:
        t0 = time.time()
        try:
            return _evaluate()
        finally:
            eval_seconds[0] += time.time() - t0

    def _evaluate() -> dict[str, Any]:
        res = greedy_rollout(policy, eval_env, escape=rollout_rec["escape"], seed=rollout_rec["seed"])
        S.evals += 1
        ev = {"frames": S.frames, "agent_steps": S.agent_steps, "success": res.success, "complete": res.complete,
              "escapes": res.escapes, "greedy_success": res.success and not res.looped, "rollout": rollout_rec,
              "arrived": sum(res.arrived.values()), "collisions": res.collisions, "makespan": res.makespan,
              "makespan_arrived": res.makespan_arrived, "steps": res.steps,
              "makespan_retimed": retimed_makespan(res),
              "reward": float(np.mean(list(res.rewards.values()))), "wall": wall()}
        S.history.append(ev)
        if ev["success"] and S.first_solve is None:
            S.first_solve = ev
        if S.best is None or eval_rank(ev) > eval_rank(S.best):
            S.best = ev
            S.best_weights = {k: v.detach().clone() for k, v in net.state_dict().items()}
            save_policy_file(run_dir / cfg.train.policy_file, net, model_cfg, policy_meta(ev))
        log("eval/success", float(res.success))
        log("eval/greedy_success", float(ev["greedy_success"]))  # solved with no repeated configuration
        log("eval/escapes", res.escapes)
        log("eval/arrived_frac", ev["arrived"] / n_cars)
        log("eval/collisions", res.collisions)
        log("eval/reward_mean", ev["reward"])
        if res.makespan_arrived is not None:  # the cars that arrived: a point at every evaluation with arrivals
            log("eval/makespan_arrived", res.makespan_arrived)
        if res.complete:
            log("eval/makespan", res.makespan)
        if ev["makespan_retimed"] is not None:
            log("eval/makespan_retimed", ev["makespan_retimed"])
        if S.best["success"]:
            log("eval/best_makespan", S.best["makespan"])
            log("eval/best_makespan_retimed", strategy_makespan(S.best))
        if logger is not None and cfg.logger.eval_image:
            log_strip(res)
        return ev

    if resume_ckpt is None:
        OmegaConf.save(cfg, run_dir / "train_config.yaml")
    collector = Collector(env, explore_policy, frames_per_batch=int(cfg.collector.frames_per_batch),
                          total_frames=-1, auto_register_policy_transforms=False)
    collector.set_seed(seed + S.frames)

    total_frames = int(cfg.collector.total_frames)
    max_agent_steps = cfg.collector.max_agent_steps
    batch_size = int(cfg.buffer.batch_size)
    gamma, n_steps = float(cfg.loss.gamma), int(cfg.loss.n_steps)
    eps_frames = (cfg.exploration.decay_frames if cfg.exploration.decay_frames is not None
                  else cfg.exploration.decay_frac * total_frames)
    lr_end = cfg.optim.lr_end
    init_random = int(cfg.collector.init_random_frames)
    progress = Progress(str(cfg.logger.progress), total_frames, initial=S.frames)
    n_copies = int(cfg.env.num_envs)
    spread = float(cfg.exploration.spread)
    eps_pow = (1.0 + spread * torch.arange(n_copies, dtype=torch.float32).view(-1, 1) / max(n_copies - 1, 1)
               if spread > 0 and n_copies > 1 else torch.ones(()))

    def eval_interval() -> int:
        return int(cfg.train.eval_interval_solved if S.first_solve else cfg.train.eval_interval)

    next_eval = (S.frames // eval_interval() + 1) * eval_interval()
    ckpt_s = float(cfg.train.checkpoint_minutes) * 60.0
    max_wall_s = float(cfg.train.max_minutes) * 60.0 if cfg.train.max_minutes is not None else math.inf
    next_ckpt = time.time() + ckpt_s if ckpt_s > 0 else math.inf
    t_log, f_log = time.time(), S.frames
    last_loss, last_q, recent_eps = float("nan"), float("nan"), []
    stop_mode = str(cfg.train.stop)
    stopped_reason = "budget"

    def should_stop() -> str | None:
        """After an evaluation: the reason to stop under ``train.stop``, or None."""
        if S.first_solve is None or stop_mode == "budget":
            return None
        if stop_mode == "first_solve":
            return "solved"
        if lower_bound is not None and strategy_makespan(S.best) <= lower_bound:
            return "lower bound reached"
        if S.frames >= S.first_solve["frames"] * (1.0 + float(cfg.train.patience)):
            return "patience"
        return None

    with StopSignals() as signals:
        try:
            for data in collector:
                if data.ndim == 1:
                    data = data.unsqueeze(0)
                S.frames += data.numel()
                S.batches += 1
                # exploration and learning-rate schedules (set directly: EGreedyModule.step is a Python loop)
                eps = linear(cfg.exploration.eps_start, cfg.exploration.eps_end, S.frames / max(eps_frames, 1))
                explore.eps = (torch.ones(()) if S.frames < init_random else eps ** eps_pow)
                lr = float(cfg.optim.lr) if lr_end is None else linear(
                    float(cfg.optim.lr), float(lr_end), S.frames / max(cfg.optim.lr_decay_frac * total_frames, 1))
                for g in optim.param_groups:
                    g["lr"] = lr

                S.stats.update(data)
                mask = data.get((GROUP, "mask"))
                new = int(mask.sum())
                S.agent_steps += new
                qv = data.get((GROUP, "chosen_action_value"), None)
                if qv is not None and new:
                    last_q = float(qv.reshape(mask.shape)[mask].mean())
                rb.extend(nstep_car_transitions(data, n_steps, gamma, net.encode))

                if S.frames >= init_random and len(rb) >= batch_size:
                    S.update_credit += float(cfg.optim.replay_ratio) * new / batch_size
                    n_up = int(S.update_credit)
                    S.update_credit -= n_up
                    for _ in range(n_up):
                        sample = rb.sample()
                        out = loss(sample)
                        optim.zero_grad(set_to_none=True)
                        out["loss"].backward()
                        if cfg.optim.max_grad_norm is not None:
                            torch.nn.utils.clip_grad_norm_(loss.parameters(), float(cfg.optim.max_grad_norm))
                        optim.step()
                        updater.step()
                        if prioritized:  # the loss wrote the squared TD error; the priority is its root
                            sample.set("priority", sample.get("td_error").sqrt())
                            rb.update_tensordict_priority(sample)
                        S.updates += 1
                        last_loss = float(out["loss"].detach())

                eps_done = S.stats.pop()
                recent_eps = (recent_eps + eps_done)[-200:]
                if eps_done:
                    rets = np.stack([e["ret"] for e in eps_done])
                    for i, v in enumerate(scenario.vehicles):
                        log(f"train/episode_reward/car{v.id}", rets[:, i].mean())
                    log("train/episode_reward_mean", rets.mean())
                    log("train/success_rate", np.mean([e["success"] for e in eps_done]))
                    log("train/collisions_per_episode", np.mean([e["coll"] for e in eps_done]))
                    log("train/episode_length", np.mean([e["len"] for e in eps_done]))
                if S.batches % int(cfg.logger.log_interval) == 0:
                    now = time.time()
                    fps = (S.frames - f_log) / max(now - t_log, 1e-9)
                    t_log, f_log = now, S.frames
                    log("train/loss", last_loss)
                    log("train/q_mean", last_q)
                    log("train/epsilon", float(explore.eps.float().mean()))
                    log("train/lr", lr)
                    log("train/frames_per_s", fps)
                    log("train/agent_steps", S.agent_steps)
                    log("train/updates", S.updates)

                best = S.best or {}
                info = {"eps": float(explore.eps.float().mean()), "loss": last_loss, "q": last_q, "upd": S.updates,
                        "succ": float(np.mean([e["success"] for e in recent_eps])) if recent_eps else float("nan"),
                        "best": (f"T={best['makespan']}" + (f"->{best['makespan_retimed']}" if
                                 best.get("makespan_retimed") is not None else "") if best.get("success") else
                                 f"{best.get('arrived', 0)}/{n_cars}")}
                progress.update(S.frames, total_frames, info)

                if S.frames >= next_eval:
                    ev = evaluate()
                    next_eval = (S.frames // eval_interval() + 1) * eval_interval()
                    progress.update(S.frames, total_frames, {**info, "eval": f"{ev['arrived']}/{n_cars} "
                                    f"coll={ev['collisions']} T={ev['makespan']}"}, force=True)
                    reason = should_stop()
                    if reason:
                        stopped_reason = reason
                        break
                if signals.received is not None:
                    stopped_reason = "interrupted"
                    break
                if time.time() >= next_ckpt:
                    save_checkpoint()
                    next_ckpt = time.time() + ckpt_s
                if S.frames >= total_frames:
                    break
                if max_agent_steps is not None and S.agent_steps >= int(max_agent_steps):
                    stopped_reason = "agent-step budget"
                    break
                if wall() >= max_wall_s:
                    stopped_reason = "time budget"
                    break
        finally:
            collector.shutdown()
            progress.close()

        final = evaluate() if not S.history or S.history[-1]["frames"] != S.frames else S.history[-1]
        save_checkpoint()
        wall_s = wall()
        best = S.best
        result = {"scenario": scenario.name, "scenario_file": str(cfg.scenario), "n_cars": n_cars,
                  "stopped": stopped_reason, "signal": signals.name, "stop": stop_mode,
                  "solved": bool(best["success"]), "lower_bound": lower_bound,
                  "best_makespan": best["makespan"] if best["success"] else None,
                  "best_makespan_retimed": strategy_makespan(best) if best["success"] else None,
                  "first_solve": S.first_solve, "best": best, "final": final,
                  # the first evaluation solved with no repeated configuration, hence no escape move (one
                  # from before loop escapes had none)
                  "first_greedy_solve": next((e for e in S.history if e.get("greedy_success", e["success"])), None),
                  "frames": S.frames, "agent_steps": S.agent_steps, "updates": S.updates, "evaluations": S.evals,
                  "wall_s": wall_s, "retime_s": retime_cache.get("seconds", 0.0), "eval_s": eval_seconds[0],
                  "run_dir": str(run_dir),
                  "seed": seed, "preset": cfg.preset,
                  "backend": cfg.env.backend, "replay": "prioritized" if prioritized else "uniform",
                  "rules": str(cfg.env.rules), "grid_rules": eval_env_rules(eval_env)}
        atomic_write_json(run_dir / "result.json", result)
    if logger is not None:
        hp = {k: v for k, v in flatten(cfg).items() if k != "resume"}
        fs = S.first_solve
        logger.experiment.add_hparams(hp, {"hparam/solved": float(best["success"]),
                                           "hparam/best_makespan": float(best["makespan"]) if best["success"]
                                           else float("nan"),
                                           "hparam/arrived_frac": best["arrived"] / n_cars,
                                           "hparam/first_solve_frames": float(fs["frames"]) if fs else float("nan"),
                                           "hparam/frames": float(S.frames)}, run_name="hparams")
        logger.experiment.flush()
    if stopped_reason == "interrupted":
        print(f"[cr-train] {scenario.name}: interrupted by {signals.name} at frame {S.frames}; saved "
              f"{checkpoint_path(run_dir)}, {cfg.train.policy_file} and result.json; continue with: cr-train "
              f"resume={run_dir}", flush=True)
    else:
        first = f"first solve at frame {S.first_solve['frames']} (makespan {S.first_solve['makespan']}), " \
            if S.first_solve else ""
        rt = f"retimed {strategy_makespan(best)}, " if best.get("makespan_retimed") is not None else ""
        bm = (f"best makespan {best['makespan']} ({rt}lower bound {lower_bound})" if best["success"] else
              f"best {best['arrived']}/{n_cars} arrived")
        print(f"[cr-train] {scenario.name}: stopped: {stopped_reason}; {first}{bm}; frames {S.frames}, agent-steps "
              f"{S.agent_steps}, {wall_s:.1f} s; run dir {run_dir}", flush=True)
    return result


# ------------------------------------------------------------------------------------------------------
# Hydra entry point
# ------------------------------------------------------------------------------------------------------
class Refused(Exception):
    """A one-line error for the user (bad config, bad file): printed as ``cr-train: error: ...``."""


def _resume_config(cfg: DictConfig, overrides: list[str]) -> tuple[DictConfig, dict, Path]:
    """The saved config of ``cfg.resume`` with the explicit overrides of this command line on top."""
    from cr_torchrl.checkpoint import find_checkpoint, load_checkpoint
    from cr_torchrl.config import TrainConfig

    path = find_checkpoint(cfg.resume)
    ckpt = load_checkpoint(path)
    saved = OmegaConf.merge(OmegaConf.structured(TrainConfig), ckpt["config"])
    if "eval_escape" not in ckpt["config"].get("env", {}):  # a run from before loop escapes evaluated without
        saved.env.eval_escape = 0.0
    extra = [o.lstrip("+") for o in overrides if o.split("=")[0].lstrip("+~") != "resume" and not o.startswith("~")]
    if extra:
        validate(OmegaConf.merge(saved, OmegaConf.from_dotlist(extra)))
        saved = OmegaConf.merge(saved, OmegaConf.from_dotlist(extra))
    saved.resume = None
    return saved, ckpt, path


def _run(cfg: DictConfig) -> None:
    import hydra
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    from cr_opt.scenario import ScenarioError
    from cr_torchrl.checkpoint import CheckpointError

    hc = HydraConfig.get()
    multirun = hc.mode == RunMode.MULTIRUN
    run_dir = Path(hc.runtime.output_dir)
    try:
        overrides = list(hc.overrides.task)
        validate(cfg)
        ckpt, scenario = None, None
        if cfg.resume:
            cfg.resume = hydra.utils.to_absolute_path(str(cfg.resume))
            cfg, ckpt, path = _resume_config(cfg, overrides)
            if not any(o.lstrip("+").split("=")[0] == "scenario" for o in overrides):
                scenario = ckpt["scenario"]  # the scenario the run was trained on, even if its file moved
            run_dir = path.parent.parent if path.parent.name == "checkpoints" else run_dir
            print(f"[cr-train] resuming {path} at frame {ckpt['state']['frames']} into {run_dir}", flush=True)
        elif Path(str(cfg.scenario)).suffix in (".yaml", ".yml"):
            cfg.scenario = hydra.utils.to_absolute_path(str(cfg.scenario))  # jobs may run from another cwd
        result = train(cfg, run_dir, resume_ckpt=ckpt, scenario=scenario)
    except (ConfigError, ScenarioError, CheckpointError, FileNotFoundError) as e:
        _job_failed(run_dir, e, multirun)
        raise Refused(str(e)) from None
    except KeyboardInterrupt:
        raise
    except Exception as e:  # noqa: BLE001 - in a sweep a failed job is a row of the summary, not an abort
        if not multirun:
            raise
        _job_failed(run_dir, e, multirun)
        return
    if result["stopped"] == "interrupted":
        if multirun:
            from cr_torchrl.sweep import write_summary

            write_summary(Path(hc.sweep.dir))
        raise SystemExit(128 + int(getattr(signal, result["signal"] or "SIGINT")))


def _job_failed(run_dir: Path, e: BaseException, multirun: bool) -> None:
    """Record a job's error in its folder (the sweep summary's row); in a sweep, say so and go on."""
    if multirun:
        from cr_torchrl.sweep import record_job_error

        record_job_error(run_dir, e)
        print(f"[cr-train] job failed ({type(e).__name__}: {e}); the sweep goes on; see {run_dir}", file=sys.stderr,
              flush=True)


def main() -> None:
    import hydra

    register_configs()
    app = hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")(_run_checked)
    try:
        app()
    except KeyboardInterrupt:
        print("\n[cr-train] aborted " + ("(a second interrupt): no final save; the last periodic checkpoint stands"
                                        if _SECOND_SIGNAL else "before training started: nothing to save"),
              file=sys.stderr)
        sys.exit(130)
    from cr_torchrl.sweep import FAILED_JOBS

    if FAILED_JOBS:  # a sweep ran every job, and some failed: their rows say why
        print(f"[cr-train] {len(FAILED_JOBS)} job(s) of the sweep failed: {FAILED_JOBS}", file=sys.stderr)
        sys.exit(1)


def _run_checked(cfg: DictConfig) -> None:
    try:
        _run(cfg)
    except Refused as e:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        if HydraConfig.get().mode != RunMode.MULTIRUN:  # in a sweep the job's row holds it (printed once)
            print(f"cr-train: error: {e}", file=sys.stderr, flush=True)
            raise SystemExit(2) from None


if __name__ == "__main__":
    main()
