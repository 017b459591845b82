"""cr-train: smoke runs on both env backends, multirun (basic, joblib, submitit local), TensorBoard tags,
checkpoint + resume, and a short deterministic run on parking_1v that learns to arrive."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from cr_torchrl.config import register_configs
from cr_torchrl.train import CONF_DIR, train

REPO = Path(__file__).resolve().parent.parent
TINY = ["scenario=parking_1v", "env.num_envs=8", "collector.frames_per_batch=64", "collector.total_frames=256",
        "buffer.batch_size=32", "buffer.size=2000", "train.eval_interval=128", "logger.progress=none",
        "train.checkpoint_interval=0", "env.max_steps=32", "env.eval_max_steps=50"]


def cfg_of(*overrides: str):
    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def cli(*args: str, timeout: int = 240) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "RL_WARNINGS": "False"}
    return subprocess.run([sys.executable, "-m", "cr_torchrl.train", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("backend", ["batched", "pettingzoo"])
def test_smoke_each_backend(tmp_path, backend):
    cfg = cfg_of(*TINY, f"env={backend}", "env.num_envs=4", "scenario=parking_2v")
    res = train(cfg, tmp_path)
    assert res["frames"] >= 256 and res["backend"] == backend
    assert res["agent_steps"] > 0 and res["updates"] > 0
    assert (tmp_path / "policy.pt").exists() and (tmp_path / "checkpoints" / "last.pt").exists()
    assert json.loads((tmp_path / "result.json").read_text())["frames"] == res["frames"]


def test_paper_preset_smoke(tmp_path):
    cfg = cfg_of("preset=paper", "scenario=parking_1v", "env.num_envs=4", "collector.frames_per_batch=32",
                 "collector.total_frames=128", "train.eval_interval=64", "env.eval_max_steps=20",
                 "logger.backend=none", "logger.progress=none", "train.checkpoint_interval=0")
    res = train(cfg, tmp_path)
    assert res["frames"] >= 128 and res["preset"] == "paper"
    assert torch.load(tmp_path / "policy.pt", weights_only=False)["in_shape"] == [3, 140, 140]


def test_same_seed_same_policy(tmp_path):
    cfg = cfg_of(*TINY, "seed=3", "logger.backend=none")
    a = train(cfg, tmp_path / "a")
    b = train(cfg, tmp_path / "b")
    pa = torch.load(tmp_path / "a" / "policy.pt", weights_only=False)["state_dict"]
    pb = torch.load(tmp_path / "b" / "policy.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert a["final"] == {**b["final"], "wall": a["final"]["wall"]}


def test_config_groups_and_schema():
    cfg = cfg_of("preset=paper")
    assert cfg.model.name == "nature" and cfg.env.pixels_per_cell == 10 and cfg.optim.lr == 5e-3
    assert cfg.exploration.eps_end == 0.2 and cfg.buffer.size == 100_000
    cfg = cfg_of("preset=paper", "model=small", "env=pettingzoo", "scenario=parking_3v")
    assert cfg.model.name == "small" and cfg.env.backend == "pettingzoo" and len(cfg.scenario.vehicles) == 3
    with pytest.raises(Exception, match="chanels"):
        cfg_of("model.chanels=[1]")
    with pytest.raises(Exception, match="scale"):  # noqa: B017 - Hydra wraps the schema's type error
        cfg_of("reward.scale=abc")


def test_tensorboard_tags(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = cfg_of(*TINY, "logger.log_interval=1")
    train(cfg, tmp_path)
    runs = [p.parent for p in (tmp_path / "tb").rglob("events.out.tfevents.*")]
    tags: set[str] = set()
    images: set[str] = set()
    for run in set(runs):
        acc = EventAccumulator(str(run))
        acc.Reload()
        tags |= set(acc.Tags()["scalars"])
        images |= set(acc.Tags()["images"])
    for t in ["train/episode_reward/car0", "train/episode_reward_mean", "train/success_rate",
              "train/collisions_per_episode", "train/episode_length", "train/loss", "train/q_mean",
              "train/epsilon", "train/lr", "train/frames_per_s", "eval/success", "eval/makespan",
              "hparam/final_success"]:
        assert t in tags, f"missing TensorBoard tag {t}; have {sorted(tags)}"
    assert "eval/rollout" in images
    assert any((run / "hparams").exists() or "hparams" in str(run) for run in set(runs))


def test_checkpoint_and_resume(tmp_path):
    first = cli(*TINY, "collector.total_frames=256", f"hydra.run.dir={tmp_path}/a")
    assert first.returncode == 0, first.stderr[-3000:]
    ck = torch.load(tmp_path / "a" / "checkpoints" / "last.pt", weights_only=False)
    assert ck["kind"] == "cr-checkpoint/1" and ck["counters"]["frames"] == 256
    assert ck["buffer"]["cursor"] == len(ck["buffer"]["data"]) > 0
    assert set(ck) >= {"policy", "optim", "loss", "config", "rng"}
    second = cli(f"resume={tmp_path}/a", "collector.total_frames=512", f"hydra.run.dir={tmp_path}/b")
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resuming" in second.stdout and "at frame 256" in second.stdout
    res = json.loads((tmp_path / "a" / "result.json").read_text())
    assert res["frames"] == 512
    ck2 = torch.load(tmp_path / "a" / "checkpoints" / "last.pt", weights_only=False)
    assert ck2["counters"]["frames"] == 512 and ck2["counters"]["updates"] > ck["counters"]["updates"]
    assert ck2["buffer"]["cursor"] > ck["buffer"]["cursor"]


def _sweep_dirs(root: Path) -> list[Path]:
    return sorted(p.parent for p in root.rglob("result.json"))


def test_multirun_default_launcher(tmp_path):
    out = cli("-m", *TINY, "reward.collision=-1000,-100", f"hydra.sweep.dir={tmp_path}")
    assert out.returncode == 0, out.stderr[-3000:]
    runs = _sweep_dirs(tmp_path)
    assert len(runs) == 2
    cfgs = sorted((r / "train_config.yaml").read_text().count("collision: -100.0") for r in runs)
    assert cfgs == [0, 1]


def test_multirun_joblib(tmp_path):
    out = cli("-m", "hydra/launcher=joblib", *TINY, "reward.stop=-10,-1", f"hydra.sweep.dir={tmp_path}")
    assert out.returncode == 0, out.stderr[-3000:]
    assert len(_sweep_dirs(tmp_path)) == 2


def test_multirun_submitit_local(tmp_path):
    pytest.importorskip("submitit")
    out = cli("-m", "hydra/launcher=submitit_local", *TINY, "reward.stop=-10,-1", f"hydra.sweep.dir={tmp_path}",
              timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert len(_sweep_dirs(tmp_path)) == 2



def test_submitit_slurm_config_composes():
    """The shipped Slurm launcher config resolves to submitit's SlurmLauncher (a cluster user selects it)."""
    out = cli("hydra/launcher=submitit_slurm", "--cfg", "hydra", "--package", "hydra.launcher")
    assert out.returncode == 0, out.stderr[-3000:]
    assert "SlurmLauncher" in out.stdout and "cpus_per_task: 2" in out.stdout


def test_learns_parking_1v(tmp_path):
    """The default preset on one car, evaluated often and with a shorter epsilon decay: the greedy rollout
    must arrive with no collision (fixed seed; it solves at about 29k frames, 20 s, on this machine), and
    cr-rollout writes a complete strategies file from the run directory."""
    from cr_opt.strategies import load_strategies
    from cr_torchrl.rollout import main as rollout_main

    cfg = cfg_of("scenario=parking_1v", "logger.progress=none", "logger.eval_image=false",
                 "train.checkpoint_interval=0", "train.eval_interval=4096", "exploration.decay_frames=30000",
                 "collector.total_frames=80000")
    res = train(cfg, tmp_path)
    assert res["solved"], res
    assert res["final"]["arrived"] == 1 and res["final"]["collisions"] == 0
    assert rollout_main([str(tmp_path), "-o", str(tmp_path / "s.json")]) == 0
    st = load_strategies(tmp_path / "s.json")
    assert st.complete and st.makespan == res["final"]["makespan"] and st.source["kind"] == "dqn"
