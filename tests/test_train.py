"""cr-train: smoke runs on both env backends, the config (one place of defaults, validation before any
work), TensorBoard tags, checkpoints through TrainState and TorchRL's buffer state_dict, resume, Ctrl-C /
SIGTERM, broken files, scenario files, and a short deterministic run on parking_1v that learns to arrive
and goes on to the best makespan. Sweeps are in test_sweep.py."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from hydra import compose, initialize_config_dir

from cr_torchrl.config import ConfigError, TrainConfig, env_options, register_configs, validate
from cr_torchrl.train import CONF_DIR, eval_rank, makespan_lower_bound, train

REPO = Path(__file__).resolve().parent.parent
TINY = ["scenario=parking_1v", "env.num_envs=8", "collector.frames_per_batch=64", "collector.total_frames=256",
        "buffer.batch_size=32", "buffer.size=2000", "train.eval_interval=128", "logger.progress=none",
        "train.checkpoint_minutes=0", "env.max_steps=32", "env.eval_max_steps=50"]
ENV = {**os.environ, "PYTHONWARNINGS": "ignore", "RL_WARNINGS": "False", "OMP_NUM_THREADS": "1"}


def cfg_of(*overrides: str):
    register_configs()
    with initialize_config_dir(config_dir=CONF_DIR, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def cli(*args: str, timeout: int = 240, cwd: Path = REPO) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cr_torchrl.train", *args], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=timeout)


def rollout_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cr_torchrl.rollout", *args], cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=120)


def one_line_error(proc: subprocess.CompletedProcess, prog: str) -> str:
    """The error a command printed: exactly one line, no traceback."""
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip() and "[torchrl]" not in ln]
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: "), proc.stderr
    return lines[0]


# ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["batched", "pettingzoo"])
def test_smoke_each_backend(tmp_path, backend):
    cfg = cfg_of(*TINY, f"env={backend}", "env.num_envs=4", "scenario=parking_2v")
    res = train(cfg, tmp_path)
    assert res["frames"] >= 256 and res["backend"] == backend and res["replay"] == "prioritized"
    assert res["agent_steps"] > 0 and res["updates"] > 0
    assert (tmp_path / "policy.pt").exists() and (tmp_path / "checkpoints" / "last.pt").exists()
    assert json.loads((tmp_path / "result.json").read_text())["frames"] == res["frames"]
    meta = torch.load(tmp_path / "policy.pt", weights_only=False)["meta"]
    assert meta["legal_actions"] and meta["legal_body"]  # the policy file says which mask it was trained with


def test_reward_group_path_reaches_the_env():
    cfg = cfg_of("reward=path")
    validate(cfg)
    opts = env_options(cfg)
    assert opts.rewards.metric == "path" and opts.rewards.collision == -1000.0  # the paper's weights kept


def test_paper_preset_smoke(tmp_path):
    cfg = cfg_of("preset=paper", "scenario=parking_1v", "env.num_envs=4", "collector.frames_per_batch=32",
                 "collector.total_frames=128", "train.eval_interval=64", "env.eval_max_steps=20",
                 "logger.backend=none", "logger.progress=none", "train.checkpoint_minutes=0")
    res = train(cfg, tmp_path)
    assert res["frames"] >= 128 and res["preset"] == "paper" and res["replay"] == "uniform"
    assert torch.load(tmp_path / "policy.pt", weights_only=False)["in_shape"] == [3, 140, 140]


def test_same_seed_same_policy(tmp_path):
    cfg = cfg_of(*TINY, "seed=3", "logger.backend=none")
    a = train(cfg, tmp_path / "a")
    b = train(cfg, tmp_path / "b")
    la = torch.load(tmp_path / "a" / "checkpoints" / "last.pt", weights_only=False)
    lb = torch.load(tmp_path / "b" / "checkpoints" / "last.pt", weights_only=False)
    pa, pb = la["policy"]["state_dict"], lb["policy"]["state_dict"]
    assert all(torch.equal(pa[k], pb[k]) for k in pa)
    assert a["final"] == {**b["final"], "wall": a["final"]["wall"]}
    c = train(cfg_of(*TINY, "seed=4", "logger.backend=none"), tmp_path / "c")  # another seed, other weights
    pc = torch.load(tmp_path / "c" / "checkpoints" / "last.pt", weights_only=False)["policy"]["state_dict"]
    assert not all(torch.equal(pa[k], pc[k]) for k in pa) and c["frames"] == a["frames"]


# ------------------------------------------------------------------------------------------------------
# the config
# ------------------------------------------------------------------------------------------------------
def test_config_groups_and_presets():
    cfg = cfg_of()
    assert cfg.scenario == "parking_4v" and cfg.preset == "fast" and cfg.train.stop == "best"
    assert cfg.buffer.prioritized and cfg.model.legal_actions and cfg.reward.scale == 1e-3
    assert cfg.model.legal_body and cfg.env.rules == "body"  # the mask skips moves the body rules refuse alone
    cfg = cfg_of("preset=paper")
    assert cfg.model.name == "nature" and cfg.env.pixels_per_cell == 10 and cfg.optim.lr == 5e-3
    assert cfg.exploration.eps_end == 0.2 and cfg.buffer.size == 100_000 and cfg.model.channels == [32, 64, 64]
    assert not cfg.model.legal_actions and not cfg.buffer.prioritized and cfg.train.stop == "first_solve"
    cfg = cfg_of("preset=paper", "model=small", "env=pettingzoo", "scenario=parking_3v")
    assert cfg.model.name == "small" and cfg.env.backend == "pettingzoo" and cfg.scenario == "parking_3v"
    assert cfg.model.channels == [16, 32]
    # model=nature under the default preset is the real NatureCNN (the preset no longer overwrites it)
    assert cfg_of("model=nature").model.channels == [32, 64, 64]
    with pytest.raises(Exception, match="chanels"):
        cfg_of("model.chanels=[1]")
    with pytest.raises(Exception, match="scale"):  # noqa: B017 - Hydra wraps the schema's type error
        cfg_of("reward.scale=abc")


def _schema_default(path: list[str]):
    node = TrainConfig()
    for p in path:
        node = getattr(node, p)
    return node


def test_config_files_hold_only_what_differs_from_the_dataclasses():
    """Defaults live in one place: no file under conf/train repeats a dataclass default."""
    conf = Path(CONF_DIR)
    assert not list(conf.rglob("default.yaml"))
    for f in sorted(conf.glob("*/*.yaml")):
        group = f.parent.name
        data = yaml.safe_load(f.read_text()) or {}
        data.pop("defaults", None)
        if group == "preset":
            flat = {(k, kk): vv for k, v in data.items() if isinstance(v, dict) for kk, vv in v.items()}
            flat |= {(k,): v for k, v in data.items() if not isinstance(v, dict)}
        else:
            flat = {(group, k): v for k, v in data.items()}
        for key, value in flat.items():
            if key == ("preset",):
                continue
            assert value != _schema_default(list(key)), f"{f}: {'.'.join(key)} repeats the default {value!r}"


@pytest.mark.parametrize("override, key", [
    ("collector.total_frames=0", "collector.total_frames"), ("exploration.eps_start=1.5", "exploration.eps_start"),
    ("exploration.eps_end=-0.1", "exploration.eps_end"), ("optim.lr=0", "optim.lr"), ("optim.lr=-1e-3", "optim.lr"),
    ("buffer.batch_size=0", "buffer.batch_size"), ("reward.scale=0", "reward.scale"),
    ("reward.scale=-1", "reward.scale"), ("env.pixels_per_cell=1", "env.pixels_per_cell"),
    ("train.stop=forever", "train.stop"), ("buffer.storage=disk", "buffer.storage"),
    ("+reward.colision=-1", "reward.colision"), ("+foo=1", "foo"), ("env.rules=strict", "env.rules"),
    ("env.body_clearance=-0.1", "env.body_clearance"), ("train.max_minutes=0", "train.max_minutes"),
    ("env.random_start=1.5", "env.random_start"),
])
def test_bad_values_and_unknown_keys_refused(override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")) as e:
        validate(cfg_of(override))
    assert "fix:" in str(e.value)


def test_time_budget_ends_the_run_like_a_spent_budget(tmp_path):
    """train.max_minutes: a wall-clock cap on the loop; the run ends with its final evaluation, checkpoint,
    policy.pt and result.json (stopped: time budget), long before its frame budget."""
    cfg = cfg_of(*TINY, "collector.total_frames=10000000", "collector.max_agent_steps=null", "train.stop=budget",
                 "train.max_minutes=0.05", "logger.backend=none")
    t0 = time.time()
    res = train(cfg, tmp_path)
    assert res["stopped"] == "time budget" and 3.0 <= res["wall_s"] < 30 and time.time() - t0 < 60
    assert 0 < res["frames"] < 10_000_000 and res["final"]["frames"] == res["frames"]
    assert (tmp_path / "policy.pt").exists() and (tmp_path / "checkpoints" / "last.pt").exists()
    assert json.loads((tmp_path / "result.json").read_text())["stopped"] == "time budget"


def test_cli_refuses_before_any_work(tmp_path):
    out = cli("+reward.colision=-1", f"hydra.run.dir={tmp_path}/a")
    assert out.returncode == 2
    line = one_line_error(out, "cr-train")
    assert "reward.colision: unknown key" in line and "did you mean reward.collision" in line
    assert not (tmp_path / "a" / "result.json").exists() and not (tmp_path / "a" / "tb").exists()
    out = cli("optim.lr=-1", f"hydra.run.dir={tmp_path}/b")
    assert out.returncode == 2 and "optim.lr: must be a positive number" in one_line_error(out, "cr-train")
    assert not (tmp_path / "b" / "checkpoints").exists()


def test_cfg_job_shows_the_schema_defaults():
    out = cli("--cfg", "job")
    assert out.returncode == 0, out.stderr[-2000:]
    job = yaml.safe_load(out.stdout)
    assert job["scenario"] == "parking_4v" and job["train"]["stop"] == "best" and "device" not in job
    assert job["env"]["rules"] == "body"  # the default preset learns under the physical rules
    paper = yaml.safe_load(cli("--cfg", "job", "preset=paper").stdout)
    assert paper["env"]["rules"] == "plain"


# ------------------------------------------------------------------------------------------------------
# evaluation order, lower bound
# ------------------------------------------------------------------------------------------------------
def test_eval_rank_success_then_makespan_then_collisions():
    def ev(success, makespan, collisions=0, arrived=4, ma=None):
        return {"success": success, "makespan": makespan, "collisions": collisions, "arrived": arrived,
                "makespan_arrived": ma}

    ranked = sorted([ev(True, 9), ev(False, 5, arrived=3, ma=5), ev(True, 7), ev(False, 6, 2, 4, 6),
                     ev(False, 6, 0, 3, 4), ev(False, 9, 0, 3, 9)], key=eval_rank, reverse=True)
    assert [(e["success"], e["makespan"]) for e in ranked[:2]] == [(True, 7), (True, 9)]
    # failures: more cars home first (4 with collisions beats 3), then fewer collisions, then shorter
    assert [(e["arrived"], e["collisions"], e["makespan_arrived"]) for e in ranked[2:]] == [
        (4, 2, 6), (3, 0, 4), (3, 0, 5), (3, 0, 9)]


def test_eval_rank_prefers_the_shorter_retimed_makespan():
    def ev(makespan, retimed, collisions=0):
        return {"success": True, "makespan": makespan, "makespan_retimed": retimed, "collisions": collisions,
                "arrived": 4, "makespan_arrived": makespan}

    # the strategies cr-rollout writes are the retimed ones: 13 -> 7 beats 8 -> 8; at equal retimed
    # makespans the policy's own shorter schedule wins; not retimed (train.retime=false): its own makespan
    ranked = sorted([ev(8, 8), ev(13, 7), ev(9, 7), ev(7, None)], key=eval_rank, reverse=True)
    assert [(e["makespan"], e["makespan_retimed"]) for e in ranked] == [(7, None), (9, 7), (13, 7), (8, 8)]


def test_makespan_lower_bound_from_single_car_bfs():
    from cr_torchrl.envs.options import EnvOptions

    opts = EnvOptions(pixels_per_cell=2)
    assert makespan_lower_bound("parking_1v", opts) == 7  # one car: its BFS distance is the optimum
    lb4 = makespan_lower_bound("parking_4v", opts)
    assert lb4 is not None and lb4 >= makespan_lower_bound("parking_1v", opts) and lb4 <= 7


# ------------------------------------------------------------------------------------------------------
# TensorBoard, checkpoints, buffer state
# ------------------------------------------------------------------------------------------------------
def _tb(run_dir: Path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scalars: dict[str, list] = {}
    images: dict[str, list] = {}
    for ev in (run_dir / "tb").rglob("events.out.tfevents.*"):
        acc = EventAccumulator(str(ev.parent), size_guidance={"images": 0, "scalars": 0})
        acc.Reload()
        for t in acc.Tags()["scalars"]:
            scalars.setdefault(t, []).extend(acc.Scalars(t))
        for t in acc.Tags()["images"]:
            images.setdefault(t, []).extend(acc.Images(t))
    return scalars, images


def test_tensorboard_tags(tmp_path):
    cfg = cfg_of(*TINY, "logger.log_interval=1")
    res = train(cfg, tmp_path)
    scalars, images = _tb(tmp_path)
    for t in ["train/episode_reward/car0", "train/episode_reward_mean", "train/success_rate",
              "train/collisions_per_episode", "train/episode_length", "train/loss", "train/q_mean",
              "train/epsilon", "train/lr", "train/frames_per_s", "eval/success", "eval/arrived_frac",
              "eval/collisions", "eval/greedy_success", "eval/escapes", "hparam/solved", "hparam/best_makespan"]:
        assert t in scalars, f"missing TensorBoard tag {t}; have {sorted(scalars)}"
    # the arrived fraction has a point at every evaluation, solved or not
    assert len(scalars["eval/arrived_frac"]) == res["evaluations"] >= 2
    # the readable Fig. 7 strip, one per evaluation (not the 28 x 28 overview frames)
    assert len(images["eval/rollout"]) == res["evaluations"]
    assert min(im.height for im in images["eval/rollout"]) >= 250 and images["eval/rollout"][0].width >= 250


def test_buffer_state_dict_round_trip(tmp_path):
    """TorchRL's prioritized buffer saved and restored through its own state_dict: the same data, the same
    priorities and the same next samples (its generator is part of the state)."""
    from cr_torchrl.train import make_replay_buffer

    cfg = cfg_of(*TINY)
    td = _transitions(300)
    rb = make_replay_buffer(cfg, tmp_path, seed=0)
    rb.extend(td)
    s = rb.sample()
    s.set("priority", torch.rand(s.shape[0]) * 5)
    rb.update_tensordict_priority(s)
    state = rb.state_dict()
    torch.save(state, tmp_path / "rb.pt")
    rb2 = make_replay_buffer(cfg, tmp_path, seed=123)
    rb2.load_state_dict(torch.load(tmp_path / "rb.pt", weights_only=False))
    assert len(rb2) == len(rb) == 300
    a, b = rb.sample(), rb2.sample()
    assert torch.equal(a["index"], b["index"]) and torch.allclose(a["priority_weight"], b["priority_weight"])
    assert torch.equal(a["agents", "observation"], b["agents", "observation"])
    assert not torch.allclose(a["priority_weight"], torch.ones_like(a["priority_weight"]))  # really prioritized


def _transitions(n: int):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(0)
    return TensorDict({"agents": {"observation": torch.randint(0, 255, (n, 3, 28, 28), dtype=torch.uint8, generator=g),
                                  "action": torch.randint(0, 7, (n,), generator=g)}}, batch_size=[n])


def test_no_hand_written_sampler():
    src = (REPO / "cr_torchrl" / "train.py").read_text()
    assert "class Priorities" not in src and "torch.multinomial" not in src and "_cursor" not in src
    assert "TensorDictPrioritizedReplayBuffer" in src


def test_checkpoint_and_resume(tmp_path):
    first = cli(*TINY, "collector.total_frames=256", f"hydra.run.dir={tmp_path}/a")
    assert first.returncode == 0, first.stderr[-3000:]
    ck = torch.load(tmp_path / "a" / "checkpoints" / "last.pt", weights_only=False)
    assert ck["kind"] == "cr-checkpoint/2" and ck["state"]["frames"] == 256
    st = ck["state"]
    assert set(st) >= {"frames", "agent_steps", "updates", "net", "loss", "optim", "buffer", "updater", "stats",
                       "best", "best_weights", "torch_rng"}
    buf = st["buffer"]  # TorchRL's own state_dict: storage, sampler (sum tree), writer, generator
    assert set(buf) >= {"_storage", "_sampler", "_writer", "_rng"} and "_sum_tree" in buf["_sampler"]
    assert buf["_storage"]["_len"] == st["agent_steps"]
    stored = buf["_storage"]["_storage"]["agents.observation"]  # the cell classes (SharedCNN.encode)
    assert stored.dtype == torch.uint8 and tuple(stored.shape[1:]) == (14, 14)  # parking_1v: 14 x 14 cells
    from cr_torchrl.train import _resume_config

    assert ck["policy"]["meta"]["rollout"] == {"escape": 0.5, "seed": 0}  # what cr-rollout replays
    assert _resume_config(cfg_of(f"resume={tmp_path}/a"), [])[0].env.eval_escape == 0.5
    old = tmp_path / "old" / "checkpoints"  # a run from before loop escapes evaluated without them
    old.mkdir(parents=True)
    del ck["config"]["env"]["eval_escape"]
    torch.save(ck, old / "last.pt")
    assert _resume_config(cfg_of(f"resume={tmp_path}/old"), [])[0].env.eval_escape == 0.0
    second = cli(f"resume={tmp_path}/a", "collector.total_frames=512", f"hydra.run.dir={tmp_path}/b")
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resuming" in second.stdout and "at frame 256" in second.stdout
    res = json.loads((tmp_path / "a" / "result.json").read_text())
    assert res["frames"] == 512
    ck2 = torch.load(tmp_path / "a" / "checkpoints" / "last.pt", weights_only=False)["state"]
    assert ck2["frames"] == 512 and ck2["updates"] > st["updates"] and ck2["evals"] > st["evals"]
    assert ck2["buffer"]["_storage"]["_len"] == ck2["agent_steps"] > buf["_storage"]["_len"]


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120) -> None:
    t0 = time.time()
    while not path.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.time() - t0 < timeout, f"{path} did not appear"
        time.sleep(0.2)


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupt_saves_and_resumes(tmp_path, sig, code):
    run = tmp_path / "run"
    # train.stop=budget: the resumed run must run to its new budget (an early solve must not stop it)
    args = [*TINY, "collector.total_frames=10000000", "train.stop=budget", "logger.backend=none",
            f"hydra.run.dir={run}"]
    proc = subprocess.Popen([sys.executable, "-m", "cr_torchrl.train", *args], cwd=REPO, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(run / "policy.pt", proc)  # written at the first evaluation: the loop is running
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err[-3000:]
    assert "Traceback" not in out + err
    lines = [ln for ln in out.splitlines() if ln.startswith("[cr-train]")]
    assert len(lines) == 1 and "interrupted by" in lines[0] and f"resume={run}" in lines[0]
    res = json.loads((run / "result.json").read_text())
    assert res["stopped"] == "interrupted" and res["signal"] == signal.Signals(sig).name
    frames = torch.load(run / "checkpoints" / "last.pt", weights_only=False)["state"]["frames"]
    assert frames == res["frames"] > 0
    if sig == signal.SIGINT:
        more = cli(f"resume={run}", f"collector.total_frames={frames + 256}", f"hydra.run.dir={tmp_path}/r")
        assert more.returncode == 0, more.stderr[-3000:]
        res2 = json.loads((run / "result.json").read_text())
        assert res2["frames"] >= frames + 256 and res2["stopped"] == "budget"
        assert res2["wall_s"] > res["wall_s"]


def test_broken_and_missing_files(tmp_path):
    run = tmp_path / "run"
    assert cli(*TINY, f"hydra.run.dir={run}").returncode == 0
    good = (run / "checkpoints" / "last.pt").read_bytes()
    (run / "checkpoints" / "last.pt").write_bytes(good[: len(good) // 3])  # truncated
    out = cli(f"resume={run}", f"hydra.run.dir={tmp_path}/x")
    assert out.returncode == 2
    line = one_line_error(out, "cr-train")
    assert "last.pt" in line and "corrupt or truncated" in line and "fix:" in line
    out = cli(f"resume={tmp_path}/nowhere", f"hydra.run.dir={tmp_path}/y")
    assert out.returncode == 2 and "no such file or directory" in one_line_error(out, "cr-train")
    # cr-rollout: an unreadable policy.pt falls back to last.pt (the best policy it holds), and says so
    (run / "checkpoints" / "last.pt").write_bytes(good)
    (run / "policy.pt").write_bytes(b"not a torch file")
    r = rollout_cli(str(run), "-o", str(tmp_path / "s.json"))
    assert r.returncode in (0, 2) and (tmp_path / "s.json").exists(), r.stderr
    assert "warning:" in r.stderr and "policy.pt" in r.stderr and "last.pt instead" in r.stderr
    (run / "checkpoints" / "last.pt").write_bytes(good[:100])
    r = rollout_cli(str(run), "-o", str(tmp_path / "s2.json"))
    assert r.returncode == 2 and "last.pt" in r.stderr.splitlines()[-1] and "Traceback" not in r.stderr
    r = rollout_cli(str(tmp_path / "nowhere"), "-o", str(tmp_path / "s3.json"))
    assert r.returncode == 2 and "no such file or directory" in one_line_error(r, "cr-rollout")


# ------------------------------------------------------------------------------------------------------
# scenario files
# ------------------------------------------------------------------------------------------------------
def _lot(tmp_path: Path, name: str = "my_lot", cars: int = 1) -> Path:
    """A scenario file outside the checkout (parking_4v's map, its first cars, another name)."""
    data = yaml.safe_load((REPO / "conf" / "scenario" / "parking_4v.yaml").read_text())
    data["name"], data["vehicles"] = name, data["vehicles"][:cars]
    path = tmp_path / "lots" / f"{name}.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data))
    return path


def test_scenario_file_outside_the_checkout(tmp_path):
    lot = _lot(tmp_path)
    out = cli(*TINY, f"scenario={lot}", f"hydra.run.dir={tmp_path}/run", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    res = json.loads((tmp_path / "run" / "result.json").read_text())
    assert res["scenario"] == "my_lot" and res["scenario_file"] == str(lot)
    # relative to the working directory, as in cr-plan
    out = cli(*TINY, "scenario=lots/my_lot.yaml", f"hydra.run.dir={tmp_path}/rel", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    # an error in the file: cr-plan's one-line error, naming the real file
    bad = tmp_path / "lots" / "bad.yaml"
    data = yaml.safe_load(lot.read_text())
    data["vehicles"][0]["start"]["back"] = [10, 7]
    bad.write_text(yaml.safe_dump(data))
    out = cli(*TINY, f"scenario={bad}", f"hydra.run.dir={tmp_path}/bad")
    line = one_line_error(out, "cr-train")
    plan = subprocess.run([sys.executable, "-m", "cr_torchrl.planner.cli", "--scenario", str(bad), "-o",
                           str(tmp_path / "p.json")], cwd=REPO, env=ENV, capture_output=True, text=True)
    assert out.returncode == 2 and str(bad) in line and "vehicles[0].start" in line
    assert line.removeprefix("cr-train: error: ") == plan.stderr.strip().removeprefix("cr-plan: error: ")


def test_learns_parking_1v_and_keeps_the_best(tmp_path):
    """The default preset on one car, evaluated often and with a shorter epsilon decay: the greedy rollout
    must arrive with no collision (fixed seed); training goes on past the first solve (train.stop=best)
    until the makespan reaches the single-car lower bound or the patience is spent; policy.pt is the best
    evaluation (ranked by the makespan after retiming), and cr-rollout reproduces both makespans."""
    from cr_opt.strategies import load_strategies
    from cr_torchrl.rollout import main as rollout_main

    cfg = cfg_of("scenario=parking_1v", "logger.progress=none", "train.checkpoint_minutes=0",
                 "train.eval_interval=4096", "train.eval_interval_solved=2048", "exploration.decay_frames=30000",
                 "collector.total_frames=100000")
    res = train(cfg, tmp_path)
    assert res["solved"], res
    first, best = res["first_solve"], res["best"]
    retimed = res["best_makespan_retimed"]
    assert best["success"] and res["best_makespan"] == best["makespan"] and retimed == best["makespan_retimed"]
    assert retimed <= best["makespan"] and retimed <= first["makespan_retimed"] <= first["makespan"]
    assert res["stopped"] in ("lower bound reached", "patience")
    fg = res["first_greedy_solve"]  # solved with no repeated configuration, so no escape move
    assert fg is None or (fg["success"] and fg["greedy_success"] and fg["escapes"] == 0)
    if res["stopped"] == "lower bound reached":
        assert retimed == res["lower_bound"] == 7
    else:
        assert res["frames"] >= first["frames"] * 2
    assert rollout_main([str(tmp_path), "-o", str(tmp_path / "s.json")]) == 0
    st = load_strategies(tmp_path / "s.json")
    assert st.complete and st.makespan == retimed and st.source["kind"] == "dqn"
    assert st.source["policy_makespan"] == best["makespan"]
    # trained under the body rules (the default): the rollout passes cr-plan's strict replay check
    assert res["rules"] == "body" and st.source["rules"]["rules"] == "body"
    chk = subprocess.run([sys.executable, "-m", "cr_torchrl.planner.cli", "--check", str(tmp_path / "s.json"),
                          "--no-handover", "--body-clearance", "0.3", "--obstacle-clearance", "0.05"], cwd=REPO,
                         env=ENV, capture_output=True, text=True)
    assert chk.returncode == 0, chk.stdout + chk.stderr
    scalars, _ = _tb(tmp_path)
    assert scalars["eval/best_makespan"][-1].value == best["makespan"]
    bm = scalars["eval/best_makespan_retimed"]
    assert bm and bm[-1].value == retimed and all(a.value >= b.value for a, b in zip(bm, bm[1:]))
    assert "eval/makespan_arrived" in scalars
