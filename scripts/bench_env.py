"""Env-steps/s of the raw PettingZoo env, the wrapped env and the batched env, side by side in one run.

    python scripts/bench_env.py [--scenario parking_4v] [--ppc 2 10] [--seconds 3] [--threads 1]
                                [--rules plain body]

An env-step is one simultaneous step of all cars of one copy (so N copies stepped once = N env-steps).
Actions are uniformly random; finished episodes are reset. Targets (issue 2): the batched env at N = 256 at
least 30x the wrapped PettingZoo env, and the raw PettingZoo env at 140 x 140 at least 1,000 env-steps/s.
Issue 11: under the body rules (``--rules``: the raw and the batched envs are measured under each) the
batched env at N = 256 runs at no less than 0.7x the plain rules' env-steps/s, measured in the same run.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torchrl.envs import PettingZooWrapper
from torchrl.envs.utils import step_mdp

from cr_torchrl import parallel_env
from cr_torchrl.envs.batched import BatchedParkingEnv
from cr_torchrl.envs.wrap import wrap


def timed(fn, seconds: float) -> float:
    """Calls ``fn`` (which returns env-steps done) until ``seconds`` pass; env-steps per second."""
    fn()  # warm up
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        steps += fn()
    return steps / (time.perf_counter() - t0)


def bench_raw(scenario: str, ppc: int, seconds: float, rules: str = "plain") -> float:
    env = parallel_env(scenario, pixels_per_cell=ppc, rules=rules)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def run(k: int = 200) -> int:
        for _ in range(k):
            env.step({a: int(rng.integers(7)) for a in env.agents})
            if not env.agents:
                env.reset()
        return k

    return timed(run, seconds)


def bench_torchrl(env, seconds: float, batch: int) -> float:
    gen = torch.Generator().manual_seed(0)
    n = env.full_action_spec["agents", "action"].shape[-1]
    state = {"td": env.reset()}

    def run(k: int = 50) -> int:
        td = state["td"]
        for _ in range(k):
            td["agents", "action"] = torch.randint(0, 7, (*env.batch_size, n), generator=gen)
            td, td_next = env.step_and_maybe_reset(td)
            td = td_next
        state["td"] = td
        return k * batch

    return timed(run, seconds)


def bench_array_backends() -> None:
    """Why the grid core is numpy: the same block of small elementwise ops in numpy and in torch."""
    import timeit

    print("array backend for the core: one block of 6 elementwise ops on [B, 4, 4] int arrays")
    for B in (1, 256, 2401):
        a = np.random.default_rng(0).integers(0, 9, (B, 4, 4))
        b = np.random.default_rng(1).integers(0, 9, (B, 4, 4))
        ta, tb = torch.from_numpy(a), torch.from_numpy(b)

        def f_np(a=a, b=b):
            return (np.where((a == b) | (a < b), a, b) * 2 + a).any(-1)

        def f_t(ta=ta, tb=tb):
            return (torch.where((ta == tb) | (ta < tb), ta, tb) * 2 + ta).any(-1)

        n = timeit.timeit(f_np, number=2000) / 2000 * 1e6
        t = timeit.timeit(f_t, number=2000) / 2000 * 1e6
        print(f"  B={B:<5} numpy {n:7.1f} us   torch {t:7.1f} us   torch/numpy {t / n:4.1f}x")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="parking_4v")
    p.add_argument("--ppc", type=int, nargs="+", default=[2, 10], help="pixels per cell (10 = 140 x 140)")
    p.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 256], help="batched env sizes N")
    p.add_argument("--backends", action="store_true", help="also time numpy against torch for the core's ops")
    p.add_argument("--rules", nargs="+", default=["plain", "body"], help="grid rules to measure the raw and "
                   "batched envs under (the wrappers: plain only)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    if args.backends:
        bench_array_backends()
    _ = step_mdp  # imported for users reading this file: step_and_maybe_reset does the step_mdp
    print(f"scenario {args.scenario}, torch threads {args.threads}, {args.seconds:.0f} s per figure")
    print(f"{'env':<44}{'obs':>10}{'env-steps/s':>14}{'x wrapped':>11}")
    ratios = []
    for ppc in args.ppc:
        side = 14 * ppc
        obs = f"{side}x{side}"
        rows = []
        pz = parallel_env(args.scenario, pixels_per_cell=ppc)
        plain = PettingZooWrapper(pz, group_map={"agents": pz.possible_agents}, use_mask=True,
                                  done_on_any=False, categorical_actions=True)
        wrapped = bench_torchrl(plain, args.seconds, 1)
        rows.append(("PettingZooWrapper(PettingZoo env)", wrapped))
        rows.append(("ParkingWrapper (agents lookup fixed)", bench_torchrl(wrap(pz), args.seconds, 1)))
        by_rules = {}
        for rules in args.rules:
            rows.append((f"PettingZoo env (raw), {rules}", bench_raw(args.scenario, ppc, args.seconds, rules)))
            for n in args.sizes:
                env = BatchedParkingEnv(args.scenario, num_envs=n, pixels_per_cell=ppc, rules=rules)
                v = bench_torchrl(env, args.seconds, n)
                by_rules[rules, n] = v
                rows.append((f"BatchedParkingEnv N={n}, {rules}", v))
        for name, v in rows:
            print(f"{name:<44}{obs:>10}{v:>14,.0f}{v / wrapped:>10.1f}x")
        for n in args.sizes:
            if ("plain", n) in by_rules and ("body", n) in by_rules:
                ratios.append((obs, n, by_rules["body", n] / by_rules["plain", n]))
    for obs, n, r in ratios:
        print(f"body / plain rules, BatchedParkingEnv N={n}, {obs}: {r:.2f}x")
    print("targets: batched N=256 >= 30x PettingZooWrapper; raw PettingZoo env at 140x140 >= 1,000 env-steps/s; "
          "body >= 0.7x plain at N=256")


if __name__ == "__main__":
    main()
