"""Benchmark: the default preset of ``cr-train`` from scratch on parking_1v .. parking_4v (not a test).

Each scenario trains in its own ``cr-train`` process until the greedy rollout brings every car home with no
collision (``train.stop_on_solve``), within the budget of the default preset. Then ``cr-rollout`` writes the
strategies file of the run, which is validated on load (and replayed through the grid rules by the
planner's check when it exists), and the rollout's makespan is put next to the planner's optimum (plain
grid rules: no extra clearances).

    python scripts/bench_train.py                      # 1, 2, 3 and 4 cars
    python scripts/bench_train.py --cars 4 --seed 1
    python scripts/bench_train.py --cars 2 -- env=pettingzoo     # extra cr-train overrides after --

Targets (issue 3): 4 cars solved in under 15 minutes of wall-clock and under 2e6 agent-steps on a 2-core CPU.
Wall-clock is the whole cr-train process (start-up included); the CPU may be shared, so it is noisy.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def optimum(scenario: str, budget: float) -> tuple[int | None, str]:
    try:
        from cr_torchrl.planner.search import plan
    except ImportError:
        return None, "no planner"
    try:
        res = plan(scenario, no_handover=False, body_clearance=0.0, obstacle_clearance=None, time_budget_s=budget)
    except Exception as e:  # noqa: BLE001 - the benchmark reports, it does not fail on the planner
        return None, f"planner error: {e}"
    return res.makespan, res.status


def replay_check(path: Path) -> str:
    try:
        from cr_torchrl.planner.check import check_strategies
    except ImportError:
        return "n/a"
    try:
        return "ok" if check_strategies(path).ok else "FAIL"
    except Exception as e:  # noqa: BLE001
        return f"error: {e}"


def run_one(n: int, out: Path, seed: int, timeout: float, extra: list[str]) -> dict:
    run_dir = out / f"parking_{n}v"
    cmd = [sys.executable, "-m", "cr_torchrl.train", f"scenario=parking_{n}v", f"seed={seed}",
           f"hydra.run.dir={run_dir}", "logger.progress=lines", *extra]
    print(f"\n=== parking_{n}v: {' '.join(cmd[2:])}", flush=True)
    t0 = time.time()
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "RL_WARNINGS": "False"}
    try:
        proc = subprocess.run(cmd, cwd=REPO, env=env, timeout=timeout, text=True, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT)
        status = proc.returncode
        log = proc.stdout
    except subprocess.TimeoutExpired as e:
        status, log = "timeout", (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
    wall = time.time() - t0
    (out / f"parking_{n}v.log").write_text(log)
    for line in log.splitlines():
        if "eval=" in line or line.startswith("[cr-train] parking"):
            print(line, flush=True)
    row = {"scenario": f"parking_{n}v", "cars": n, "wall_s": wall, "exit": status, "solved": False,
           "frames": None, "agent_steps": None, "makespan": None, "train_s": None}
    res_file = run_dir / "result.json"
    if res_file.exists():
        res = json.loads(res_file.read_text())
        row.update(solved=res["solved"], frames=res["frames"], agent_steps=res["agent_steps"], train_s=res["wall_s"])
        strat = run_dir / "strategies.json"
        rc = subprocess.run([sys.executable, "-m", "cr_torchrl.rollout", str(run_dir), "-o", str(strat)], cwd=REPO,
                            env=env, text=True, capture_output=True)
        print((rc.stdout + rc.stderr).strip(), flush=True)
        if strat.exists():
            from cr_opt.strategies import load_strategies

            st = load_strategies(strat)  # validates
            row.update(makespan=st.makespan, complete=st.complete, collisions=st.collisions,
                       strategies=str(strat), replay=replay_check(strat))
    return row


def compare_backends(out: Path, frames: int, scenario: str, copies: list[int], extra: list[str]) -> str:
    """Same preset, same frame budget, no early stop: training throughput of each env backend."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "RL_WARNINGS": "False"}
    lines = [f"backend comparison on {scenario}, {frames} env frames each (default preset, no early stop)",
             "| backend | copies | wall-clock s | train-loop s | env frames/s |", "|---|---|---|---|---|"]
    for backend, n in [("batched", c) for c in copies] + [("pettingzoo", 8)]:
        run_dir = out / f"backend_{backend}_{n}"
        cmd = [sys.executable, "-m", "cr_torchrl.train", f"scenario={scenario}", f"env={backend}",
               f"env.num_envs={n}", f"collector.total_frames={frames}", "train.stop_on_solve=false",
               f"collector.frames_per_batch={max(8 * n, 64)}", "train.checkpoint_interval=0",
               "logger.progress=none", f"hydra.run.dir={run_dir}", *extra]
        t0 = time.time()
        subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
        wall = time.time() - t0
        res = json.loads((run_dir / "result.json").read_text())
        lines.append(f"| {backend} | {n} | {wall:.0f} | {res['wall_s']:.0f} | {res['frames'] / res['wall_s']:.0f} |")
        print(lines[-1], flush=True)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cars", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="default: outputs/bench_train/<time>")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per training process")
    ap.add_argument("--planner-budget", type=float, default=60.0)
    ap.add_argument("--compare-backends", type=int, default=0, metavar="FRAMES",
                    help="instead: train each env backend for FRAMES env frames and print the throughput")
    ap.add_argument("extra", nargs="*", help="cr-train overrides (after --)")
    args = ap.parse_args(argv)
    out = args.out or REPO / "outputs" / "bench_train" / time.strftime("%Y-%m-%d_%H-%M-%S")
    out.mkdir(parents=True, exist_ok=True)
    if args.compare_backends:
        table = compare_backends(out, args.compare_backends, f"parking_{args.cars[-1]}v", [8, 128], args.extra)
        print("\n" + table)
        (out / "backends.md").write_text(table + "\n")
        return 0
    rows = []
    for n in args.cars:
        row = run_one(n, out, args.seed, args.timeout, args.extra)
        row["optimum"], row["planner"] = optimum(f"parking_{n}v", args.planner_budget)
        rows.append(row)
        (out / "bench.json").write_text(json.dumps(rows, indent=1))

    def fmt(v, spec=""):
        return "-" if v is None else format(v, spec)

    lines = [f"bench_train: default preset, seed {args.seed}, torch threads per config; {os.cpu_count()} CPUs "
             f"(load {os.getloadavg()[0]:.1f} at the end; shared machine, wall-clock is noisy)",
             "| scenario | solved | wall-clock s | train-loop s | env frames | agent-steps | rollout makespan | "
             "optimum | strategies | replay |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        valid = "valid" if r.get("strategies") else "-"
        if r.get("strategies") and not r.get("complete"):
            valid = "valid, complete: false"
        lines.append(f"| {r['scenario']} | {'yes' if r['solved'] else 'NO'} | {r['wall_s']:.0f} | "
                     f"{fmt(r['train_s'], '.0f')} | {fmt(r['frames'], ',')} | {fmt(r['agent_steps'], ',')} | "
                     f"{fmt(r['makespan'])} | {fmt(r['optimum'])} ({r['planner']}) | {valid} | "
                     f"{r.get('replay', '-')} |")
    table = "\n".join(lines)
    print("\n" + table)
    (out / "bench.md").write_text(table + "\n")
    print(f"\nwrote {out / 'bench.md'}")
    return 0 if all(r["solved"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
