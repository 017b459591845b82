"""Measure IPOPT linear solvers and mu strategies on the cr_opt stages.

    python scripts/bench_opt_solvers.py [strategies.json ...] [--degree 5 --elements 5]

Per variant it runs the whole ``cr_opt.solve`` pipeline and prints, per stage, the summed wall time of the
solves, the summed iterations and how many solves failed, then the total solve time and the status.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from pathlib import Path

from cr_opt.config import OptConfig
from cr_opt.solve import solve
from cr_opt.strategies import load_strategies

DATA = Path(__file__).resolve().parent.parent / "tests" / "data"
VARIANTS = {
    "mumps adaptive": {},
    "mumps monotone": {"mu_strategy": "monotone"},
    "mumps adaptive, tol 1e-3": {"tol": 1e-3},
    "mumps adaptive, MUMPS scaling on": {"ipopt": {"mumps_scaling": 77, "mumps_permuting_scaling": 7}},
    "spral adaptive": {"linear_solver": "spral"},
    "spral monotone": {"linear_solver": "spral", "mu_strategy": "monotone"},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", default=[str(DATA / "opt_1v_backout.json")])
    ap.add_argument("--degree", type=int, default=5)
    ap.add_argument("--elements", type=int, default=5)
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS))
    ap.add_argument("--max-iter", type=int, default=1000)
    args = ap.parse_args()
    for f in args.files:
        strategies = load_strategies(f)
        print(f"== {Path(f).name}: {strategies.scenario.n_vehicles} car(s), K = "
              f"{[strategies.horizon(v.id) for v in strategies.scenario.vehicles]}, degree {args.degree}, "
              f"{args.elements} elements per step")
        for name in args.variants:
            cfg = OptConfig(degree=args.degree, elements_per_step=args.elements, max_iter=args.max_iter,
                            **VARIANTS[name])
            t0 = time.perf_counter()
            r = solve(strategies, cfg)
            wall = time.perf_counter() - t0
            secs: dict[str, float] = defaultdict(float)
            its: dict[str, int] = defaultdict(int)
            bad: dict[str, int] = defaultdict(int)
            for rec in r.stages:
                secs[rec.name] += rec.seconds
                its[rec.name] += rec.iterations
                bad[rec.name] += not rec.success
            cells = ", ".join(f"{k} {secs[k]:.2f} s/{its[k]} it" + (f" ({bad[k]} failed)" if bad[k] else "")
                              for k in secs if k != "bezier")
            print(f"  {name:34s} solves {sum(secs.values()):6.2f} s, wall {wall:6.2f} s, {r.status}, "
                  f"Ts {r.Ts:.3f}: {cells}")


if __name__ == "__main__":
    main()
