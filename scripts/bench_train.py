"""Benchmark: the default preset of ``cr-train`` from scratch (not a test).

Each run trains in its own ``cr-train`` process under the default ``train.stop=best``: past the first
evaluation that brings every car home with no collision, until the best makespan reaches the single-car
lower bound or the patience is spent. Then ``cr-rollout`` writes the strategies of the run's best policy,
which are validated on load and replayed through the grid rules by the planner's check, and the makespan
is put next to the planner's optimum under the same rules.

    python scripts/bench_train.py                            # parking_4v, seeds 0-4: the makespan target
    python scripts/bench_train.py --scenarios parking_1v parking_2v --seeds 0
    python scripts/bench_train.py --seeds 1 -- env=pettingzoo     # extra cr-train overrides after --
    python scripts/bench_train.py --compare-replay /tmp/cr_old    # TorchRL's replay vs an older checkout
    python scripts/bench_train.py --suite lots/ --max-lots 6       # the lots of a cr-lots folder (issue 11)

Targets. Issue 12: parking_4v, seeds 0-4, mean best makespan <= 8 (optimum 7), every seed done within
6 minutes on the project's 2-core CPU. Issue 11 (``--suite``, at least 6 generated lots of 3-4 cars plus
parking_4v): every lot solved within 15 minutes, the rollout's makespan within 1.25x of the planner's
optimum under the same rules on average, every rollout optimised by cr-opt and verified.
Wall-clock is the whole cr-train process (start-up included); run it under the shared lock
(``flock /tmp/cr_heavy.lock``), the machine is shared.

Each training run is capped by ``--max-minutes`` (cr-train's ``train.max_minutes``, the loop's wall-clock):
by default 5.5 minutes per seed (the 6-minute target less the process start-up and the final save) and
14.5 minutes per lot with ``--suite``; a run the cap stops ends cleanly (``stopped: time budget``) with its
best evaluated policy, which is what its row reports. ``--max-minutes 0`` runs uncapped. With ``--suite`` the
preset's frame budget (600,000 frames, which a 3-car lot reaches in about 8 minutes) is lifted, so that
each lot gets the 15 minutes of the target.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONWARNINGS": "ignore", "RL_WARNINGS": "False", "OMP_NUM_THREADS": "1"}


def fmt(v: Any, spec: str = "") -> str:
    return "-" if v is None else format(v, spec)


def optimum(scenario: str, budget: float, rules: str) -> tuple[int | None, str]:
    """The planner's optimum under the same rules as the training env."""
    try:
        from cr_torchrl.planner.search import plan
    except ImportError:
        return None, "no planner"
    try:
        try:
            res = plan(scenario, rules=rules, time_budget_s=budget)
        except TypeError:  # a planner without the rules option: its plain-rule switches
            res = plan(scenario, no_handover=False, body_clearance=0.0, obstacle_clearance=None,
                       time_budget_s=budget)
    except Exception as e:  # noqa: BLE001 - the benchmark reports, it does not fail on the planner
        return None, f"planner error: {e}"
    return res.makespan, res.status


def replay_check(path: Path, rules: str) -> str:
    try:
        from cr_torchrl.planner.check import check_strategies
    except ImportError:
        return "n/a"
    try:
        try:
            rep = check_strategies(path, rules=rules)
        except TypeError:
            rep = check_strategies(path)
        return "ok" if rep.ok else "FAIL"
    except Exception as e:  # noqa: BLE001
        return f"error: {e}"


def replay_label(replay: str, complete: bool, collisions: int) -> str:
    """The replay verdict, qualified where the rollout is not a solve: a bounced or unfinished rollout is
    still a legal sequence of configurations, so a bare "ok" would read as a solve."""
    if replay != "ok":
        return replay
    if not complete:
        return "ok (incomplete)"
    return f"ok ({collisions} collision{'s' if collisions != 1 else ''})" if collisions else "ok"


def train_cmd(scenario: str, seed: int, run_dir: Path, extra: list[str], python: str = sys.executable) -> list[str]:
    return [python, "-m", "cr_torchrl.train", f"scenario={scenario}", f"seed={seed}", f"hydra.run.dir={run_dir}",
            "logger.progress=lines", *extra]


def run_train(cmd: list[str], cwd: Path, log: Path, timeout: float) -> tuple[Any, float, str]:
    t0 = time.time()
    try:
        proc = subprocess.run(cmd, cwd=cwd, env={**ENV, "PYTHONPATH": str(cwd)}, timeout=timeout, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        status, out = proc.returncode, proc.stdout
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        status = "timeout"
    wall = time.time() - t0
    log.write_text(out)
    return status, wall, out


def run_one(scenario: str, seed: int, out: Path, timeout: float, extra: list[str]) -> dict[str, Any]:
    name = Path(scenario).stem
    run_dir = out / f"{name}_seed{seed}"
    cmd = train_cmd(scenario, seed, run_dir, extra)
    print(f"\n=== {name} seed {seed}: {' '.join(cmd[2:])}", flush=True)
    status, wall, log = run_train(cmd, REPO, out / f"{name}_seed{seed}.log", timeout)
    for line in log.splitlines():
        if "eval=" in line or line.startswith(f"[cr-train] {name}") or "error" in line:
            print(line, flush=True)
    row: dict[str, Any] = {"scenario": name, "seed": seed, "wall_s": wall, "exit": status, "solved": False}
    res_file = run_dir / "result.json"
    if not res_file.exists():
        return row
    res = json.loads(res_file.read_text())
    first, best = res.get("first_solve") or {}, res.get("best") or {}
    row.update(solved=res["solved"], frames=res["frames"], agent_steps=res["agent_steps"], train_s=res["wall_s"],
               stopped=res["stopped"], lower_bound=res.get("lower_bound"),
               first_frames=first.get("frames"), first_makespan=first.get("makespan"), first_s=first.get("wall"),
               greedy_frames=(res.get("first_greedy_solve") or {}).get("frames"),
               greedy_s=(res.get("first_greedy_solve") or {}).get("wall"),
               best_makespan=res.get("best_makespan"), best_frames=best.get("frames"),
               rules=res.get("rules", "plain"))
    strat = run_dir / "strategies.json"
    rc = subprocess.run([sys.executable, "-m", "cr_torchrl.rollout", str(run_dir), "-o", str(strat)], cwd=REPO,
                        env=ENV, text=True, capture_output=True)
    print((rc.stdout + rc.stderr).strip(), flush=True)
    if strat.exists():
        from cr_opt.strategies import load_strategies

        st = load_strategies(strat)  # validates
        row.update(makespan=st.makespan, policy_makespan=st.source.get("policy_makespan", st.makespan),
                   escapes=st.source.get("escapes"),
                   complete=st.complete, collisions=st.collisions, strategies=str(strat),
                   replay=replay_label(replay_check(strat, row["rules"]), st.complete, st.collisions))
    return row


def _mean(rows: list[dict[str, Any]], key: str) -> float | None:
    """The mean of ``key`` over the rows, None unless every row has it (an unsolved seed has no makespan)."""
    vals = [r.get(key) for r in rows]
    return statistics.mean(vals) if vals and all(v is not None for v in vals) else None


def seeds_verdict(rows: list[dict[str, Any]]) -> tuple[str, bool]:
    """Issue 12's target over one scenario's seeds, and whether it is met: every seed solved with a strategy
    that replays clean, the mean makespan of the strategies cr-rollout writes <= 8, every seed within 6 min.
    The policies' own greedy schedules are named beside it (they are not retimed)."""
    missed = []
    if not rows or not all(r["solved"] for r in rows):
        missed.append(f"{sum(r['solved'] for r in rows)}/{len(rows)} seeds solved")
    if not all(r.get("replay") == "ok" for r in rows):
        missed.append("a strategy fails the replay check")
    mean = _mean(rows, "makespan")
    if mean is None or mean > 8:
        missed.append(f"strategies' mean makespan {fmt(mean, '.2f')} > 8")
    slow = [r["seed"] for r in rows if r["wall_s"] > 360]
    if slow:
        missed.append(f"seed(s) {', '.join(map(str, slow))} over 6 min")
    own = _mean(rows, "best_makespan")
    text = ("target (every seed solved, the strategies' mean makespan <= 8, each seed within 6 min): "
            + ("met" if not missed else "missed: " + "; ".join(missed))
            + f"; the policies' own greedy schedules: mean {fmt(own, '.2f')}"
            + ("" if own is None else f" ({'<=' if own <= 8 else '>'} 8)"))
    return text, not missed


def seeds_table(rows: list[dict[str, Any]], optima: dict[str, tuple[int | None, str]]) -> str:
    lines = [f"bench_train: default preset (train.stop=best), torch threads per config; {os.cpu_count()} CPUs "
             f"(load {os.getloadavg()[0]:.1f} at the end; shared machine, wall-clock is noisy)",
             "| scenario | seed | solved | first solve: frames | makespan | s | best makespan | at frames | "
             "stopped | frames | agent-steps | wall-clock s | rollout: policy | rollout: retimed | optimum | replay |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        opt, status = optima.get(r["scenario"], (None, ""))
        lines.append(f"| {r['scenario']} | {r['seed']} | {'yes' if r['solved'] else 'NO'} | "
                     f"{fmt(r.get('first_frames'), ',')} | {fmt(r.get('first_makespan'))} | "
                     f"{fmt(r.get('first_s'), '.0f')} | {fmt(r.get('best_makespan'))} | "
                     f"{fmt(r.get('best_frames'), ',')} | {r.get('stopped', r['exit'])} | "
                     f"{fmt(r.get('frames'), ',')} | "
                     f"{fmt(r.get('agent_steps'), ',')} | {r['wall_s']:.0f} | {fmt(r.get('policy_makespan'))} | "
                     f"{fmt(r.get('makespan'))} | {fmt(opt)} ({status}) | {r.get('replay', '-')} |")
    for sc in dict.fromkeys(r["scenario"] for r in rows):
        rs = [r for r in rows if r["scenario"] == sc]
        lines.append(f"\n{sc}: {sum(r['solved'] for r in rs)}/{len(rs)} solved; mean best makespan "
                     f"{fmt(_mean(rs, 'best_makespan'), '.2f')} (at the first solve: "
                     f"{fmt(_mean(rs, 'first_makespan'), '.2f')}); the strategies cr-rollout writes (retimed): mean "
                     f"makespan {fmt(_mean(rs, 'makespan'), '.2f')} over the {len(rs)} rollouts, "
                     f"{fmt(_mean([r for r in rs if r['solved']], 'makespan'), '.2f')} over the "
                     f"{sum(r['solved'] for r in rs)} solved runs; longest wall-clock "
                     f"{max(r['wall_s'] for r in rs):.0f} s; {sum(r['wall_s'] <= 360 for r in rs)}/{len(rs)} "
                     f"within 6 min." + (f"\n{sc}: {seeds_verdict(rs)[0]}" if sc == "parking_4v" else ""))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------------
# TorchRL's replay buffer against an older checkout (the hand-written sampler), side by side
# ------------------------------------------------------------------------------------------------------
def sampler_micro(old: Path, size: int = 100_000, batch: int = 256, reps: int = 300) -> str:
    """The replay component alone, in this process: fill a buffer of ``size`` car transitions (28 x 28
    observations), then time ``reps`` x (sample ``batch`` + update their priorities) for the old
    hand-written sampler over a uniform TorchRL buffer and for TorchRL's prioritized buffer, alternating."""
    import ast

    import torch
    from omegaconf import OmegaConf
    from tensordict import TensorDict

    from cr_torchrl.train import make_replay_buffer

    # the old sampler class alone (its module imports the old config, which this checkout does not have)
    tree = ast.parse((old / "cr_torchrl" / "train.py").read_text())
    node = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Priorities")
    ns: dict[str, Any] = {"torch": torch, "TensorDict": TensorDict, "Any": Any}
    exec(compile(ast.Module(body=[node], type_ignores=[]), "old_train.Priorities", "exec"), ns)
    Priorities = ns["Priorities"]
    torch.manual_seed(0)
    n = size
    data = TensorDict({"agents": {"observation": torch.randint(0, 255, (n, 3, 28, 28), dtype=torch.uint8),
                                  "action": torch.randint(0, 7, (n,))},
                       "next": {"agents": {"observation": torch.randint(0, 255, (n, 3, 28, 28), dtype=torch.uint8),
                                           "reward": torch.randn(n, 1)}}}, batch_size=[n])
    cfg = OmegaConf.create({"buffer": {"size": size, "batch_size": batch, "storage": "tensor", "prioritized": True,
                                       "alpha": 0.6, "beta": 0.4}})
    new_rb = make_replay_buffer(cfg, Path("/tmp"), 0)
    new_rb.extend(data)
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers import RandomSampler

    old_rb = TensorDictReplayBuffer(storage=LazyTensorStorage(size), sampler=RandomSampler(), batch_size=batch)
    idx = old_rb.extend(data)
    per = Priorities(size, 0.6, 0.4)
    per.add(idx)
    times: dict[str, list[float]] = {"old": [], "new": []}
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(reps):
            smp = per.sample(old_rb, batch)
            per.update(smp.get("index"), torch.rand(batch))
        times["old"].append((time.perf_counter() - t0) / reps * 1e3)
        t0 = time.perf_counter()
        for _ in range(reps):
            smp = new_rb.sample()
            smp.set("priority", torch.rand(batch))
            new_rb.update_tensordict_priority(smp)
        times["new"].append((time.perf_counter() - t0) / reps * 1e3)
    o, nw = statistics.median(times["old"]), statistics.median(times["new"])
    return (f"sample {batch} + priority update, buffer of {size:,} (median of 3 x {reps}): hand-written sampler "
            f"{o:.2f} ms, TorchRL TensorDictPrioritizedReplayBuffer {nw:.2f} ms ({nw / o:.2f}x)")


def compare_replay(old: Path, out: Path, scenario: str, frames: int, seeds: list[int], timeout: float,
                   extra: list[str]) -> str:
    """Alternating old/new in one run: throughput over a fixed frame budget (no early stop), then the time
    to the first solve for each seed. Both evaluate at the same interval, without the TensorBoard image."""
    def versions():
        return (("old", old, ["train.stop_on_solve=false", "train.checkpoint_interval=0"],
                 ["train.stop_on_solve=true", "train.checkpoint_interval=0"]),
                ("new", REPO, ["train.stop=budget", "train.checkpoint_minutes=0", "env.rules=plain"],
                 ["train.stop=first_solve", "train.checkpoint_minutes=0", "env.rules=plain"]))  # the old rules

    rows = []
    for rep in range(2):
        for name, cwd, budget, _ in versions():
            run_dir = out / f"fps_{name}_{rep}"
            cmd = train_cmd(scenario, 0, run_dir, [f"collector.total_frames={frames}", "logger.eval_image=false",
                                                   *budget, *extra])
            status, wall, _ = run_train(cmd, cwd, out / f"fps_{name}_{rep}.log", timeout)
            res = json.loads((run_dir / "result.json").read_text()) if (run_dir / "result.json").exists() else {}
            fps = res["frames"] / res["wall_s"] if res else None
            rows.append(("fps", name, rep, fps, res.get("updates"), res.get("wall_s"), wall))
            print(f"throughput {name} #{rep}: {fmt(fps, '.0f')} env frames/s ({res.get('updates')} updates, "
                  f"{fmt(res.get('wall_s'), '.0f')} s)", flush=True)
    for seed in seeds:
        for name, cwd, _, first in versions():
            run_dir = out / f"solve_{name}_seed{seed}"
            cmd = train_cmd(scenario, seed, run_dir, ["logger.eval_image=false", *first, *extra])
            status, wall, _ = run_train(cmd, cwd, out / f"solve_{name}_seed{seed}.log", timeout)
            res = json.loads((run_dir / "result.json").read_text()) if (run_dir / "result.json").exists() else {}
            solved = bool(res.get("solved"))
            at = (res.get("first_solve") or res.get("first_solved") or {}) if res else {}
            rows.append(("solve", name, seed, solved, res.get("frames"), res.get("wall_s"), wall, at.get("makespan")))
            print(f"time to solve {name} seed {seed}: solved={solved} frames={res.get('frames')} "
                  f"train-loop {fmt(res.get('wall_s'), '.0f')} s, process {wall:.0f} s", flush=True)
    micro = sampler_micro(old)
    print(micro, flush=True)
    lines = [f"replay: TorchRL TensorDictPrioritizedReplayBuffer (new, {REPO}) vs the hand-written sampler (old, "
             f"{old}); {scenario}, default preset, runs alternating in one process sequence", "", micro, "",
             f"| version | run | env frames/s ({frames:,} frames, no early stop) | updates | train-loop s |",
             "|---|---|---|---|---|"]
    for r in rows:
        if r[0] == "fps":
            lines.append(f"| {r[1]} | {r[2]} | {fmt(r[3], '.0f')} | {fmt(r[4], ',')} | {fmt(r[5], '.0f')} |")
    fps = {n: [r[3] for r in rows if r[0] == "fps" and r[1] == n and r[3]] for n in ("old", "new")}
    if fps["old"] and fps["new"]:
        lines.append(f"\nnew / old throughput: {statistics.mean(fps['new']) / statistics.mean(fps['old']):.2f}x")
    lines += ["", "| version | seed | solved | frames to first solve | train-loop s | process s | makespan |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r[0] == "solve":
            lines.append(f"| {r[1]} | {r[2]} | {'yes' if r[3] else 'NO'} | {fmt(r[4], ',')} | {fmt(r[5], '.0f')} | "
                         f"{r[6]:.0f} | {fmt(r[7])} |")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------------
# a suite of generated lots (cr-lots): train, roll out, optimise, verify
# ------------------------------------------------------------------------------------------------------
def optimise(strategies: Path, out: Path, timeout: float, opt_args: list[str]) -> dict[str, Any]:
    """cr-opt solve on a rollout's strategies: its status, verification and wall-clock."""
    t0 = time.time()
    try:
        proc = subprocess.run([sys.executable, "-m", "cr_opt", "solve", str(strategies), "-o", str(out), "--overwrite",
                               *opt_args], cwd=REPO, env=ENV, text=True, capture_output=True, timeout=timeout)
        (out.parent / f"{out.name}.log").write_text(proc.stdout + proc.stderr)
    except subprocess.TimeoutExpired:
        return {"opt_status": "timeout", "verified": False, "opt_s": time.time() - t0}
    traj = out / "trajectories.json"
    if not traj.exists():
        tail = (proc.stderr or proc.stdout).strip().splitlines()
        return {"opt_status": f"no trajectories ({tail[-1] if tail else proc.returncode})", "verified": False,
                "opt_s": time.time() - t0}
    t = json.loads(traj.read_text())
    return {"opt_status": t.get("status"), "verified": bool((t.get("verification") or {}).get("passed")),
            "opt_s": time.time() - t0}


def run_suite(folder: Path, out: Path, seed: int, timeout: float, planner_budget: float, opt_args: list[str],
              baseline: str | None, extra: list[str], max_lots: int | None = None) -> tuple[str, bool]:
    """Every lot of a cr-lots folder (and ``baseline`` first): the default preset trained from scratch,
    its rollout against the planner's optimum under the same rules, then cr-opt and its verification.
    As in bench_suite.py, a lot is kept only where the planner finds a plan (the optimum is planned before
    training); ``max_lots``: stop after that many kept lots besides the baseline."""
    index_file = folder / "index.json"
    if not index_file.exists():
        raise SystemExit(f"bench_train: error: {index_file}: no such file (fix: give a folder written by cr-lots)")
    index = json.loads(index_file.read_text())
    lots = ([baseline] if baseline else []) + [str((folder / e["file"]).resolve()) for e in index["lots"]]
    out.mkdir(parents=True, exist_ok=True)
    rows, skipped = [], []
    for sc in lots:
        if max_lots is not None and len(rows) >= max_lots + (1 if baseline else 0):
            break
        best, status = optimum(sc, planner_budget, "body")  # the default preset's rules
        if best is None:
            print(f"{Path(sc).stem}: no plan under the body rules ({status}), skipped", flush=True)
            skipped.append(f"{Path(sc).stem} ({status})")
            continue
        row = run_one(sc, seed, out, timeout, extra)
        row["cars"] = len(load_scenario_cars(sc))
        row["optimum"], row["planner"] = ((best, status) if row.get("rules", "body") == "body"
                                          else optimum(sc, planner_budget, row["rules"]))
        if row.get("strategies") and row.get("complete"):
            row.update(optimise(Path(row["strategies"]), out / f"{row['scenario']}_opt", timeout, opt_args))
        rows.append(row)
        (out / "suite.json").write_text(json.dumps(rows, indent=1))
    header = (f"bench_train --suite {folder} (cr-lots seed {index.get('seed')}): default preset, seed {seed}, "
              f"cr-train overrides: {' '.join(extra) or 'none'}; {os.cpu_count()} CPUs, "
              f"load {os.getloadavg()[0]:.1f} at the end")
    return suite_table(rows, header, skipped)


def suite_table(rows: list[dict[str, Any]], header: str, skipped: list[str] = ()) -> tuple[str, bool]:
    """The suite's markdown table and summary line, and whether every target is met: every lot solved with
    its whole training run within 15 min, the mean rollout/optimum makespan ratio <= 1.25, every rollout
    optimised and verified."""
    lines = [header,
             "| lot | cars | solved | first solve s (frames) | train wall-clock s | agent-steps | rollout makespan: "
             "policy | escapes | retimed | optimum (same rules) | ratio (retimed) | ratio (policy) | cr-opt status | "
             "verified | cr-opt s | first greedy solve s (frames) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    ratios, policy_ratios = [], []
    for r in rows:
        ratio = r["makespan"] / r["optimum"] if r.get("complete") and r.get("optimum") else None
        pm = r.get("policy_makespan", r.get("makespan"))
        p_ratio = pm / r["optimum"] if ratio is not None and pm is not None else None
        if ratio is not None:
            ratios.append(ratio)
            policy_ratios.append(p_ratio)
        first = (f"{r['first_s']:.0f} ({r['first_frames']:,})" if r.get("first_s") is not None
                 and r.get("first_frames") is not None else "-")
        greedy = (f"{r['greedy_s']:.0f} ({r['greedy_frames']:,})" if r.get("greedy_s") is not None
                  and r.get("greedy_frames") is not None else "-")
        rollout = fmt(r.get("makespan")) + ("" if r.get("complete") or r.get("makespan") is None else " (incomplete)")
        lines.append(f"| {r['scenario']} | {r['cars']} | {'yes' if r['solved'] else 'NO'} | {first} | "
                     f"{r['wall_s']:.0f} | {fmt(r.get('agent_steps'), ',')} | "
                     f"{fmt(r.get('policy_makespan', r.get('makespan')))} | {fmt(r.get('escapes'))} | {rollout} | "
                     f"{fmt(r['optimum'])} ({r['planner']}) | {fmt(ratio, '.2f')} | {fmt(p_ratio, '.2f')} | "
                     f"{r.get('opt_status', '-')} | "
                     f"{'yes' if r.get('verified') else 'NO'} | {fmt(r.get('opt_s'), '.0f')} | {greedy} |")
    ok_time = all(r["solved"] and r["wall_s"] <= 900 for r in rows)
    mean_ratio = statistics.mean(ratios) if ratios else None
    ok = bool(rows) and all(r["solved"] for r in rows) and ok_time and all(r.get("verified") for r in rows) \
        and len(ratios) == len(rows) and mean_ratio <= 1.25
    lines.append(f"\n{sum(r['solved'] for r in rows)}/{len(rows)} solved, "
                 f"every lot solved within 15 min: {'yes' if ok_time else 'no'}; "
                 f"mean makespan ratio {fmt(mean_ratio, '.3f')} over {len(ratios)} complete rollouts (target <= 1.25; "
                 f"the policy's own schedules: {fmt(_avg(policy_ratios), '.3f')}); "
                 f"{sum(bool(r.get('verified')) for r in rows)}/{len(rows)} optimised and verified")
    if skipped:
        lines.append(f"skipped (no plan): {', '.join(skipped)}")
    return "\n".join(lines), ok


def _avg(vals: list[float]) -> float | None:
    return statistics.mean(vals) if vals else None


def load_scenario_cars(scenario: str):
    from cr_opt.scenario import load_scenario

    return load_scenario(scenario).vehicles


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=["parking_4v"], help="names or scenario YAML paths")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--out", type=Path, default=None, help="default: outputs/bench_train/<time>")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per training process")
    ap.add_argument("--planner-budget", type=float, default=60.0)
    ap.add_argument("--compare-replay", type=Path, default=None, metavar="OLD_CHECKOUT",
                    help="instead: TorchRL's replay (this checkout) vs OLD_CHECKOUT (e.g. a git worktree of the "
                         "commit before), alternating: frames/s and time to the first solve")
    ap.add_argument("--frames", type=int, default=32768, help="--compare-replay: frames of the throughput runs")
    ap.add_argument("--suite", type=Path, default=None, metavar="LOTS_DIR",
                    help="instead: every lot of a cr-lots folder (parking_4v first): train (first --seeds entry), "
                         "cr-rollout, the planner's optimum under the same rules, cr-opt solve, verification")
    ap.add_argument("--no-baseline", action="store_true", help="--suite: leave parking_4v out")
    ap.add_argument("--max-lots", type=int, default=None, metavar="N",
                    help="--suite: stop after N lots with a plan (besides parking_4v)")
    ap.add_argument("--opt", nargs="*", default=[], metavar="ARG", help="--suite: extra cr-opt solve arguments")
    ap.add_argument("--max-minutes", type=float, default=None,
                    help="wall-clock cap of each training loop (train.max_minutes; default 5.5, with --suite 14.5; "
                         "0: none)")
    ap.add_argument("extra", nargs="*", help="cr-train overrides (after --)")
    args = ap.parse_args(argv)
    cap = args.max_minutes if args.max_minutes is not None else (14.5 if args.suite else 5.5)
    if cap < 0:
        ap.error(f"--max-minutes: must be >= 0, got {cap}")
    if cap > 0 and not args.compare_replay:
        args.extra = [f"train.max_minutes={cap}", *args.extra]
    if args.suite:  # only the time cap and train.stop end a lot's run, not the preset's frame budget
        args.extra = ["collector.total_frames=1000000000", "collector.max_agent_steps=null", *args.extra]
    out = args.out or REPO / "outputs" / "bench_train" / time.strftime("%Y-%m-%d_%H-%M-%S")
    out.mkdir(parents=True, exist_ok=True)
    if args.compare_replay:
        table = compare_replay(args.compare_replay.resolve(), out, args.scenarios[0], args.frames, args.seeds,
                               args.timeout, args.extra)
        print("\n" + table)
        (out / "replay.md").write_text(table + "\n")
        return 0
    if args.suite:
        table, ok = run_suite(args.suite, out, args.seeds[0], args.timeout, args.planner_budget, args.opt,
                              None if args.no_baseline else "parking_4v", args.extra, args.max_lots)
        print("\n" + table)
        (out / "suite.md").write_text(table + "\n")
        print(f"\nwrote {out / 'suite.md'}")
        return 0 if ok else 1
    rows = []
    for sc in args.scenarios:
        for seed in args.seeds:
            rows.append(run_one(sc, seed, out, args.timeout, args.extra))
            (out / "bench.json").write_text(json.dumps(rows, indent=1))
    optima = {}
    for sc in dict.fromkeys(args.scenarios):
        rules = next((r.get("rules") for r in rows if r["scenario"] == Path(sc).stem and r.get("rules")), "plain")
        optima[Path(sc).stem] = optimum(sc, args.planner_budget, rules)
    table = seeds_table(rows, optima)
    print("\n" + table)
    (out / "bench.md").write_text(table + "\n")
    print(f"\nwrote {out / 'bench.md'}")
    return 0 if all(r["solved"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
