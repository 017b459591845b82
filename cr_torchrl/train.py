"""``cr-train``: shared-parameter DQN for every car of a scenario (Hydra app over ``conf/``).

One readable loop, in the style of TorchRL's ``sota-implementations/multiagent/iql.py``:

    collector (epsilon-greedy policy, batched or PettingZoo env)
      -> n-step returns per car (stopping at the car's own done; truncation bootstraps)
      -> replay buffer of car transitions (finished cars are masked out)
      -> DQNLoss (double DQN, TD0 over n steps via steps_to_next_obs) + target-network updater
      -> periodic greedy evaluation on one copy (early stop when every car arrives with no collision)
      -> TensorBoard scalars, a rollout image per evaluation, hparams; atomic checkpoints; policy file.

Examples::

    cr-train                                   # default preset: parking_4v, learns fast on CPU
    cr-train scenario=parking_2v env=pettingzoo
    cr-train preset=paper
    cr-train -m reward.collision=-1000,-100 reward.stop=-10,-1 hydra/launcher=joblib
    cr-train resume=outputs/2026-01-01/12-00-00   # continue a run where it stopped

Every output goes under the Hydra run directory (``hydra.run.dir``; Hydra 1.3 does not chdir): ``tb/``
(TensorBoard: scalars, a greedy-rollout image per evaluation, hparams), ``checkpoints/last.pt`` (atomic),
``policy.pt`` (the small policy file ``cr-rollout`` reads), ``train_config.yaml`` and ``result.json``.
``resume=<run dir>`` continues in that run directory with its saved config; value overrides given with it
(e.g. a larger ``collector.total_frames``) are applied on top.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict

from cr_torchrl.config import env_options, flatten, register_configs, scenario_of

GROUP = "agents"
CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")


# ------------------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------------------
def make_env(cfg: DictConfig, scenario, options):
    from cr_torchrl.envs.batched import BatchedParkingEnv

    backend, n = cfg.env.backend, int(cfg.env.num_envs)
    if backend == "batched":
        return BatchedParkingEnv(scenario, num_envs=n, options=options)
    if backend == "pettingzoo":
        from cr_torchrl.envs.wrap import make_pettingzoo_env

        if cfg.env.parallel and n > 1:
            from torchrl.envs import ParallelEnv

            return ParallelEnv(n, _PZFactory(scenario, options))
        return make_pettingzoo_env(scenario, num_copies=n, options=options)
    raise ValueError(f"env.backend: unknown backend {backend!r}; use batched or pettingzoo")


class _PZFactory:
    """Picklable env factory for ParallelEnv workers."""

    def __init__(self, scenario, options):
        self.scenario, self.options = scenario, options

    def __call__(self):
        from cr_torchrl.envs.pettingzoo_env import ParkingEnv
        from cr_torchrl.envs.wrap import wrap

        return wrap(ParkingEnv(self.scenario, options=self.options))


def linear(start: float, end: float, frac: float) -> float:
    frac = min(max(frac, 0.0), 1.0)
    return start + (end - start) * frac


def nstep_car_transitions(data: TensorDict, n_steps: int, gamma: float) -> TensorDict:
    """Per-car transitions of a collected batch ``[N, T]`` with n-step returns.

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
    out = TensorDict({
        GROUP: {"observation": obs[e, t, c], "action": action[e, t, c],
                "mask": torch.ones(M, dtype=torch.bool), "steps_to_next_obs": m[sel].unsqueeze(-1)},
        "next": {GROUP: {"observation": next_obs[e, tl, c], "reward": R[sel].unsqueeze(-1).float(),
                         "done": done[e, tl, c].unsqueeze(-1), "terminated": term[e, tl, c].unsqueeze(-1)}},
    }, batch_size=[M])
    amask = data.get((GROUP, "action_mask"), None)
    if amask is not None:
        out.set((GROUP, "action_mask"), amask[e, t, c])
        out.set(("next", GROUP, "action_mask"), nxt.get((GROUP, "action_mask"))[e, tl, c])
    return out


class Priorities:
    """Proportional prioritized replay over the replay buffer's storage slots (Schaul et al. 2016).

    TorchRL's ``PrioritizedSampler`` needs its compiled sum-tree extension, which this torch build lacks;
    at these buffer sizes ``torch.multinomial`` over the priorities costs well under a millisecond.
    New transitions get the highest priority seen; the loss reads the importance weights from
    ``priority_weight`` and writes ``td_error``, which becomes the new priority.
    """

    def __init__(self, size: int, alpha: float, beta: float, eps: float = 1e-3):
        self.p = torch.zeros(size)
        self.alpha, self.beta, self.eps, self.max_p = alpha, beta, eps, 1.0

    def add(self, index: torch.Tensor) -> None:
        self.p[index] = self.max_p

    def sample(self, rb, batch_size: int) -> TensorDict:
        n = len(rb)
        w = self.p[:n]
        idx = torch.multinomial(w, batch_size, replacement=True)
        data = rb.storage[idx]
        prob = w[idx] / w.sum()
        weight = (n * prob).pow(-self.beta)
        data.set("priority_weight", weight / weight.max())
        data.set("index", idx)
        return data

    def update(self, index: torch.Tensor, td_error: torch.Tensor) -> None:
        pr = (td_error.detach().reshape(-1).sqrt() + self.eps).pow(self.alpha)  # td_error holds the squared error
        self.p[index] = pr
        self.max_p = max(self.max_p, float(pr.max()))

    def state_dict(self) -> dict[str, Any]:
        return {"p": self.p.clone(), "max_p": self.max_p}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        self.p.copy_(sd["p"])
        self.max_p = sd["max_p"]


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
        return {"ret": self.ret, "coll": self.coll, "arrived": self.arrived, "len": self.len}

    def load_state_dict(self, sd: dict[str, Any]) -> None:
        if sd["ret"].shape == self.ret.shape:
            self.ret, self.coll, self.arrived, self.len = sd["ret"], sd["coll"], sd["arrived"], sd["len"]


class Progress:
    """tqdm bar on a terminal, plain live lines otherwise."""

    def __init__(self, mode: str, total: int):
        if mode == "auto":
            mode = "bar" if sys.stderr.isatty() else "lines"
        self.mode, self.bar, self.last_line = mode, None, 0.0
        if mode == "bar":
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="fr", unit_scale=True, dynamic_ncols=True)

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


# ------------------------------------------------------------------------------------------------------
# the training run
# ------------------------------------------------------------------------------------------------------
def train(cfg: DictConfig, run_dir: str | Path, resume_ckpt: dict | None = None) -> dict[str, Any]:
    """Train under ``cfg`` writing into ``run_dir``; returns the result summary (also result.json)."""
    from tensordict.nn import TensorDictSequential
    from torchrl.collectors import Collector
    from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers import RandomSampler
    from torchrl.objectives import DQNLoss, HardUpdate, SoftUpdate, ValueEstimators

    from cr_torchrl.checkpoint import CHECKPOINT_KIND, atomic_torch_save, checkpoint_path
    from cr_torchrl.models import build_qnet, egreedy, q_policy, save_policy_file
    from cr_torchrl.rollout import greedy_rollout, strip_image

    t_start = time.time()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(int(cfg.num_threads))
    seed = int(cfg.seed)
    torch.manual_seed(seed)  # the only RNG: exploration, replay sampling, init (the grid world is deterministic)

    scenario = scenario_of(cfg)
    options, eval_options = env_options(cfg), env_options(cfg, eval=True)
    env = make_env(cfg, scenario, options)
    masked = bool(cfg.model.legal_actions)
    if masked:
        from torchrl.envs import TransformedEnv

        from cr_torchrl.envs.options import build_core
        from cr_torchrl.models import LegalActions

        env = TransformedEnv(env, LegalActions(build_core(scenario, options)[0]))
    env.set_seed(seed)
    n_cars = scenario.n_vehicles
    action_spec = env.full_action_spec_unbatched
    obs_shape = tuple(env.observation_spec[GROUP, "observation"].shape[-3:])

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
    if cfg.loss.target_update == "hard":
        updater = HardUpdate(loss, value_network_update_interval=int(cfg.loss.hard_update_interval))
    elif cfg.loss.target_update == "soft":
        updater = SoftUpdate(loss, tau=float(cfg.loss.tau))
    else:
        raise ValueError(f"loss.target_update: unknown {cfg.loss.target_update!r}; use hard or soft")
    optim = torch.optim.Adam(loss.parameters(), lr=float(cfg.optim.lr), weight_decay=float(cfg.optim.weight_decay))

    size = int(cfg.buffer.size)
    if cfg.buffer.storage == "memmap":
        storage = LazyMemmapStorage(size, scratch_dir=str(run_dir / "buffer"))
    elif cfg.buffer.storage == "tensor":
        storage = LazyTensorStorage(size)
    else:
        raise ValueError(f"buffer.storage: unknown {cfg.buffer.storage!r}; use tensor or memmap")
    rb = TensorDictReplayBuffer(storage=storage, sampler=RandomSampler(), batch_size=int(cfg.buffer.batch_size))
    per = Priorities(size, float(cfg.buffer.alpha), float(cfg.buffer.beta)) if cfg.buffer.prioritized else None

    total_frames = int(cfg.collector.total_frames)
    max_agent_steps = cfg.collector.max_agent_steps
    frames, agent_steps, updates, n_batches, n_evals = 0, 0, 0, 0, 0
    update_credit = 0.0
    stats = EpisodeStats(int(cfg.env.num_envs), n_cars)
    best: dict[str, Any] = {"success": False}
    history: list[dict[str, Any]] = []
    elapsed_before = 0.0
    if resume_ckpt is not None:
        net.load_state_dict(resume_ckpt["policy"]["state_dict"])
        loss.load_state_dict(resume_ckpt["loss"])
        optim.load_state_dict(resume_ckpt["optim"])
        c = resume_ckpt["counters"]
        frames, agent_steps, updates, n_batches, n_evals = (c["frames"], c["agent_steps"], c["updates"],
                                                            c["batches"], c["evals"])
        update_credit, elapsed_before = c["update_credit"], c.get("elapsed", 0.0)
        buf = resume_ckpt.get("buffer")
        if buf is not None and buf["data"] is not None:
            rb.extend(buf["data"])
            rb._writer._cursor = buf["cursor"]
        if per is not None and resume_ckpt.get("priorities") is not None:
            per.load_state_dict(resume_ckpt["priorities"])
        stats.load_state_dict(resume_ckpt["stats"])
        history = resume_ckpt.get("history", [])
        best = resume_ckpt.get("best", best)
        if hasattr(updater, "counter"):  # HardUpdate: updates since the last copy
            updater.counter = resume_ckpt.get("updater_counter", 0)
        torch.set_rng_state(resume_ckpt["rng"]["torch"])

    logger = None
    if cfg.logger.backend == "tensorboard":
        from torchrl.record.loggers import TensorboardLogger

        logger = TensorboardLogger(exp_name=str(cfg.logger.exp_name), log_dir=str(run_dir / "tb"))
    elif cfg.logger.backend != "none":
        raise ValueError(f"logger.backend: unknown {cfg.logger.backend!r}; use tensorboard or none")

    def log(name: str, value: float) -> None:
        if logger is not None:
            logger.log_scalar(name, float(value), step=frames)

    meta = {"scenario": scenario.to_dict(), "seed": seed, "preset": cfg.preset, "legal_actions": masked,
            "env_options": {"rewards": dict(OmegaConf.to_container(cfg.reward)),
                            "max_steps": int(cfg.env.eval_max_steps), "arrival": OmegaConf.to_container(
                                cfg.env, resolve=True)["arrival"], "pixels_per_cell": int(cfg.env.pixels_per_cell)}}
    model_cfg = {**OmegaConf.to_container(cfg.model, resolve=True), "ppc": int(cfg.env.pixels_per_cell)}

    def save_checkpoint() -> Path:
        n_buf = len(rb)
        data = rb.storage[:n_buf].clone() if n_buf else None
        ckpt = {"kind": CHECKPOINT_KIND, "config": OmegaConf.to_container(cfg, resolve=True),
                "policy": {"model": model_cfg, "in_shape": list(obs_shape), "state_dict": net.state_dict(),
                           "meta": {**meta, "frames": frames, "agent_steps": agent_steps}},
                "loss": loss.state_dict(), "optim": optim.state_dict(),
                "buffer": {"data": data, "cursor": int(rb._writer._cursor), "size": size},
                "counters": {"frames": frames, "agent_steps": agent_steps, "updates": updates, "batches": n_batches,
                             "evals": n_evals, "update_credit": update_credit,
                             "elapsed": elapsed_before + time.time() - t_start},
                "priorities": per.state_dict() if per is not None else None,
                "stats": stats.state_dict(), "history": history, "best": best,
                "updater_counter": getattr(updater, "counter", 0),
                "rng": {"torch": torch.get_rng_state()}}
        return atomic_torch_save(ckpt, checkpoint_path(run_dir))

    def evaluate() -> dict[str, Any]:
        nonlocal n_evals
        res = greedy_rollout(net, scenario, eval_options, frames=bool(cfg.logger.eval_image), legal=masked)
        n_evals += 1
        ev = {"frames": frames, "agent_steps": agent_steps, "success": res.success, "complete": res.complete,
              "arrived": sum(res.arrived.values()), "collisions": res.collisions, "makespan": res.makespan,
              "steps": res.steps, "reward": float(np.mean(list(res.rewards.values()))),
              "wall": elapsed_before + time.time() - t_start}
        log("eval/success", float(res.success))
        log("eval/arrived_frac", ev["arrived"] / n_cars)
        log("eval/collisions", res.collisions)
        log("eval/makespan", res.makespan)
        log("eval/reward_mean", ev["reward"])
        if cfg.logger.eval_image and res.frames:
            img = strip_image(res.frames)
            if logger is not None:
                logger.experiment.add_image("eval/rollout", img, global_step=frames, dataformats="HWC")
        history.append(ev)
        return ev

    if resume_ckpt is None:
        OmegaConf.save(cfg, run_dir / "train_config.yaml")
    collector = Collector(env, explore_policy, frames_per_batch=int(cfg.collector.frames_per_batch),
                          total_frames=-1, auto_register_policy_transforms=False)
    collector.set_seed(seed + frames)

    gamma, n_steps = float(cfg.loss.gamma), int(cfg.loss.n_steps)
    eps_frames = (cfg.exploration.decay_frames if cfg.exploration.decay_frames is not None
                  else cfg.exploration.decay_frac * total_frames)
    lr_end = cfg.optim.lr_end
    init_random = int(cfg.collector.init_random_frames)
    progress = Progress(str(cfg.logger.progress), total_frames)
    n_copies = int(cfg.env.num_envs)
    spread = float(cfg.exploration.spread)
    eps_pow = (1.0 + spread * torch.arange(n_copies, dtype=torch.float32).view(-1, 1) / max(n_copies - 1, 1)
               if spread > 0 and n_copies > 1 else torch.ones(()))
    next_eval = (frames // int(cfg.train.eval_interval) + 1) * int(cfg.train.eval_interval)
    ckpt_int = int(cfg.train.checkpoint_interval)
    next_ckpt = (frames // ckpt_int + 1) * ckpt_int if ckpt_int > 0 else math.inf
    t_log, f_log = time.time(), frames
    last_loss, last_q, recent_eps = float("nan"), float("nan"), []
    stopped_reason = "budget"
    solved_at: dict[str, Any] | None = best.get("at") if best.get("success") else None

    try:
        for data in collector:
            if data.ndim == 1:
                data = data.unsqueeze(0)
            bf = data.numel()
            frames += bf
            n_batches += 1
            # exploration and learning-rate schedules (set directly: EGreedyModule.step is a Python loop)
            eps = linear(cfg.exploration.eps_start, cfg.exploration.eps_end, frames / max(eps_frames, 1))
            explore.eps = (torch.ones(()) if frames < init_random else eps ** eps_pow)
            lr = float(cfg.optim.lr) if lr_end is None else linear(
                float(cfg.optim.lr), float(lr_end), frames / max(cfg.optim.lr_decay_frac * total_frames, 1))
            for g in optim.param_groups:
                g["lr"] = lr

            stats.update(data)
            mask = data.get((GROUP, "mask"))
            new = int(mask.sum())
            agent_steps += new
            qv = data.get((GROUP, "chosen_action_value"), None)
            if qv is not None and new:
                last_q = float(qv.reshape(mask.shape)[mask].mean())
            idx = rb.extend(nstep_car_transitions(data, n_steps, gamma))
            if per is not None:
                per.add(idx)

            if frames >= init_random and len(rb) >= int(cfg.buffer.batch_size):
                update_credit += float(cfg.optim.replay_ratio) * new / int(cfg.buffer.batch_size)
                n_up = int(update_credit)
                update_credit -= n_up
                for _ in range(n_up):
                    sample = rb.sample() if per is None else per.sample(rb, int(cfg.buffer.batch_size))
                    out = loss(sample)
                    optim.zero_grad(set_to_none=True)
                    out["loss"].backward()
                    if cfg.optim.max_grad_norm is not None:
                        torch.nn.utils.clip_grad_norm_(loss.parameters(), float(cfg.optim.max_grad_norm))
                    optim.step()
                    updater.step()
                    if per is not None:
                        per.update(sample.get("index"), sample.get("td_error"))
                    updates += 1
                    last_loss = float(out["loss"].detach())

            eps_done = stats.pop()
            recent_eps = (recent_eps + eps_done)[-200:]
            if eps_done:
                rets = np.stack([e["ret"] for e in eps_done])
                for i, v in enumerate(scenario.vehicles):
                    log(f"train/episode_reward/car{v.id}", rets[:, i].mean())
                log("train/episode_reward_mean", rets.mean())
                log("train/success_rate", np.mean([e["success"] for e in eps_done]))
                log("train/collisions_per_episode", np.mean([e["coll"] for e in eps_done]))
                log("train/episode_length", np.mean([e["len"] for e in eps_done]))
            if n_batches % int(cfg.logger.log_interval) == 0:
                now = time.time()
                fps = (frames - f_log) / max(now - t_log, 1e-9)
                t_log, f_log = now, frames
                log("train/loss", last_loss)
                log("train/q_mean", last_q)
                log("train/epsilon", float(explore.eps.float().mean()))
                log("train/lr", lr)
                log("train/frames_per_s", fps)
                log("train/agent_steps", agent_steps)
                log("train/updates", updates)

            info = {"eps": float(explore.eps.float().mean()), "loss": last_loss, "q": last_q, "upd": updates,
                    "succ": float(np.mean([e["success"] for e in recent_eps])) if recent_eps else float("nan"),
                    "best_eval": f"{best.get('arrived', 0)}/{n_cars}"}
            progress.update(frames, total_frames, info)

            if frames >= next_eval:
                next_eval += int(cfg.train.eval_interval)
                ev = evaluate()
                if ev["arrived"] > best.get("arrived", -1) or (ev["success"] and not best.get("success")):
                    best = {**ev, "at": ev}
                progress.update(frames, total_frames, {**info, "eval": f"{ev['arrived']}/{n_cars} "
                                f"coll={ev['collisions']} T={ev['makespan']}"}, force=True)
                if ev["success"]:
                    solved_at = solved_at or ev
                    if cfg.train.stop_on_solve:
                        stopped_reason = "solved"
                        break
            if frames >= next_ckpt:
                next_ckpt += ckpt_int
                save_checkpoint()
            if frames >= total_frames:
                break
            if max_agent_steps is not None and agent_steps >= int(max_agent_steps):
                stopped_reason = "agent-step budget"
                break
    finally:
        collector.shutdown()
        progress.close()

    final = evaluate() if not history or history[-1]["frames"] != frames else history[-1]
    save_checkpoint()
    save_policy_file(run_dir / cfg.train.policy_file, net, model_cfg,
                     {**meta, "frames": frames, "agent_steps": agent_steps})
    wall = elapsed_before + time.time() - t_start
    result = {"scenario": scenario.name, "n_cars": n_cars, "stopped": stopped_reason, "solved": bool(final["success"]),
              "first_solved": solved_at, "final": final, "frames": frames, "agent_steps": agent_steps,
              "updates": updates, "wall_s": wall, "run_dir": str(run_dir), "seed": seed, "preset": cfg.preset,
              "backend": cfg.env.backend}
    (run_dir / "result.json").write_text(json.dumps(result, indent=1, default=str))
    if logger is not None:
        hp = flatten(cfg)
        hp = {k: v for k, v in hp.items() if not k.startswith("scenario.")} | {"scenario.name": scenario.name}
        logger.experiment.add_hparams(hp, {"hparam/final_success": float(final["success"]),
                                           "hparam/final_arrived_frac": final["arrived"] / n_cars,
                                           "hparam/final_makespan": float(final["makespan"]),
                                           "hparam/frames": float(frames)}, run_name="hparams")
        logger.experiment.flush()
    print(f"[cr-train] {scenario.name}: {stopped_reason}; final greedy rollout {final['arrived']}/{n_cars} arrived, "
          f"{final['collisions']} collisions, makespan {final['makespan']}; frames {frames}, agent-steps "
          f"{agent_steps}, {wall:.1f} s; run dir {run_dir}", flush=True)
    return result


# ------------------------------------------------------------------------------------------------------
# Hydra entry point
# ------------------------------------------------------------------------------------------------------
def _run(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    from cr_torchrl.checkpoint import find_checkpoint, load_checkpoint

    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    ckpt = None
    if cfg.resume:
        path = find_checkpoint(cfg.resume)
        ckpt = load_checkpoint(path)
        saved = OmegaConf.create(ckpt["config"])
        # the saved config, plus what this command line sets explicitly (e.g. a larger budget)
        extra = [o for o in hc.overrides.task if not o.split("=")[0].lstrip("+~") == "resume"]
        if extra:
            saved = OmegaConf.merge(saved, OmegaConf.from_dotlist([o.lstrip("+") for o in extra]))
        saved.resume = None
        cfg = saved
        run_dir = path.parent.parent if path.parent.name == "checkpoints" else run_dir
        print(f"[cr-train] resuming {path} at frame {ckpt['counters']['frames']} into {run_dir}", flush=True)
    result = train(cfg, run_dir, resume_ckpt=ckpt)
    return float(result["final"]["arrived"]) / result["n_cars"]


def main() -> None:
    import hydra

    register_configs()
    app = hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")(_run)
    app()


if __name__ == "__main__":
    main()
