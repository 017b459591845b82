"""Benchmark of the grid planner: wall time, expanded nodes, makespan and proven optimality, 1 to 4 cars.

    python scripts/bench_plan.py [--budget 60] [--repeat 1] [--batches 1,64,256]

Rows: every parking scenario under the cr-plan defaults (the body rules: no handover, 0.3 m between car
bodies, 0.05 m to the obstacles, the move check off), "strict" (0.3 m to the obstacles too: a much harder
proof), "cars-only" (the bodies may touch the obstacles, not overlap them), "nomove" (the move check off),
and under the plain grid rules. Then the batch size
of the expansion (nodes whose joint actions go through one core.step call) on parking_4v, and
the full joint expansion against operator decomposition. Timings are the
best of --repeat runs; the machine may be shared.
"""

from __future__ import annotations

import argparse
import sys
import time

from cr_torchrl.planner import check_strategies, plan

VARIANTS = (
    ("default", {"rules": "body"}),
    ("strict", {"rules": "body", "obstacle_clearance": 0.3}),
    ("cars-only", {"rules": "body", "obstacle_clearance": 0.0}),
    ("nomove", {"rules": "body", "move_clearance": None}),
    ("plain", {"rules": "plain"}),
)



def run(name: str, repeat: int, **kw):
    best = None
    for _ in range(repeat):
        t = time.perf_counter()
        r = plan(name, **kw)
        wall = time.perf_counter() - t
        if best is None or wall < best[0]:
            best = (wall, r)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=float, default=60.0, help="time budget per plan (s)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per row; the fastest is shown")
    ap.add_argument("--batches", default="1,64,256", help="batch sizes to compare on parking_4v")
    ap.add_argument("--cars", default="1,2,3,4", help="which parking_<n>v scenarios")
    args = ap.parse_args(argv)

    head = (f"{'scenario':<11} {'options':<10} {'wall s':>7} {'expanded':>9} {'generated':>10} "
            f"{'makespan':>8} {'moves':>5} {'optimal':>7} {'replay':>6}")
    print(head)
    print("-" * len(head))
    ok = True
    for n in (int(c) for c in args.cars.split(",")):
        for label, opts in VARIANTS:
            wall, r = run(f"parking_{n}v", args.repeat, time_budget_s=args.budget, **opts)
            replay = check_strategies(r.strategies, **opts).ok if r.found else False
            ok &= replay and r.optimal
            print(f"parking_{n}v  {label:<10} {wall:>7.2f} {r.expanded:>9} {r.generated:>10} "
                  f"{r.makespan if r.found else '-':>8} {r.total_moves if r.found else '-':>5} "
                  f"{'yes' if r.optimal else 'no':>7} {'ok' if replay else 'FAIL':>6}")
            sys.stdout.flush()
    print()
    print("expansion: full joint (all joint actions of a node in one core.step) vs operator decomposition")
    print(f"{'scenario':<11} {'options':<10} {'expansion':<9} {'wall s':>7} {'expanded':>9} {'generated':>10} "
          f"{'makespan':>8}")
    for n in (int(c) for c in args.cars.split(",")):
        if n < 3:
            continue
        for label, opts in VARIANTS[:2]:
            for expansion in ("joint", "od"):
                wall, r = run(f"parking_{n}v", args.repeat, time_budget_s=args.budget, expansion=expansion, **opts)
                ok &= r.optimal
                print(f"parking_{n}v  {label:<10} {expansion:<9} {wall:>7.2f} {r.expanded:>9} {r.generated:>10} "
                      f"{r.makespan if r.found else '-':>8}")
                sys.stdout.flush()
    if args.batches:
        print()
        print("batch size of the expansion (nodes per core.step call), parking_4v:")
        print(f"{'options':<10} {'batch':>5} {'wall s':>7} {'expanded':>9}")
        for label, opts in VARIANTS[:2]:
            for b in (int(x) for x in args.batches.split(",")):
                wall, r = run("parking_4v", args.repeat, time_budget_s=args.budget, batch=b, **opts)
                print(f"{label:<10} {b:>5} {wall:>7.2f} {r.expanded:>9}")
                sys.stdout.flush()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
