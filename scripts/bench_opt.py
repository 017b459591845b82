"""Benchmark of cr_opt on parking_4v: per-stage wall time and iterations, total, verification;
car-car pair pruning on (the default) and off (every pair at every point).

    python scripts/bench_opt.py [--scenarios parking_4v,parking_3v] [strategies.json ...] [--no-all-pairs]

Without arguments, the strategies come from the grid planner (``cr-plan --scenario parking_4v``
defaults); ``--scenarios`` plans these scenarios, and files (e.g. a trained policy's rollouts) are solved
after them. Every set is solved with the defaults; the first also with all pairs. The joint stage's
iteration count swings by 2-4x with small changes (even the rounding order of its derivatives), so judge
a change on several sets, not on one.
Targets (issue 5, this 2-core machine): the whole 4-car solve under 20 s, the joint stage under 10 s, and
verification passes.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np

from cr_opt.config import OptConfig
from cr_opt.solve import solve
from cr_opt.strategies import load_strategies


def planner_strategies(scenario: str = "parking_4v"):
    from cr_torchrl.planner import plan

    r = plan(scenario)
    print(f"strategies: cr-plan {scenario}, {r.summary()}")
    return r.strategies


def run(strategies, label: str, **overrides) -> dict:
    config = OptConfig.from_dict(overrides)
    result = solve(strategies, config)
    wall = result.wall_seconds
    ver = result.verification or {}
    per = defaultdict(lambda: [0, 0, 0.0, 0, 0.0])  # solves, iterations, seconds, failures, IPOPT seconds
    for r in result.stages:
        p = per[r.name]
        p[0] += 1
        p[1] += r.iterations
        p[2] += r.seconds
        p[3] += 0 if r.success else 1
        p[4] += float(r.extra.get("solve_seconds", r.seconds))
    print(f"\n== {label}: status {result.status}, Ts {result.Ts:.3f} s, wall {wall:.1f} s")
    print(f"  {'stage':<12}{'solves':>7}{'failed':>7}{'iter':>7}{'seconds':>9}{'IPOPT s':>9}")
    for name, (n, it, sec, bad, ip) in per.items():
        print(f"  {name:<12}{n:>7}{bad:>7}{it:>7}{sec:>9.2f}{ip:>9.2f}")
    tot = [sum(p[k] for p in per.values()) for k in range(5)]
    print(f"  {'total':<12}{tot[0]:>7}{tot[3]:>7}{tot[1]:>7}{tot[2]:>9.2f}{tot[4]:>9.2f}")
    print("  (seconds = building the NLP + creating the solver + IPOPT; IPOPT s = IPOPT alone)")
    print(f"  verification passed: {ver.get('passed')}  clearance static {ver.get('min_clearance_static')} m, "
          f"vehicles {ver.get('min_clearance_vehicles')} m, drift {ver.get('max_drift')} m, "
          f"bounds {ver.get('bounds_ok')}, goals {ver.get('goals_ok')}")
    joint = per.get("joint", [0, 0, 0.0, 0, 0.0])
    return {"label": label, "wall": wall, "joint": joint[2], "joint_ipopt": joint[4], "passed": bool(ver.get("passed")),
            "Ts": result.Ts, "rounds": joint[0], "iterations": joint[1], "cars": len(result.scenario.vehicles),
            "trajectories": result.trajectories}


def max_gap(a: dict, b: dict) -> float:
    """Largest rear-axle distance between two solutions' trajectories over their common samples."""
    gap = 0.0
    for i, ta in a.items():
        tb = b[i]
        n = min(len(ta.t), len(tb.t))
        gap = max(gap, float(np.max(np.hypot(ta.x[:n] - tb.x[:n], ta.y[:n] - tb.y[:n]))))
    return gap


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("strategies", nargs="*", help="cr-strategies/1 files (default: plan parking_4v)")
    ap.add_argument("--scenarios", default="", help="comma-separated scenarios to plan and solve as well")
    ap.add_argument("--no-all-pairs", action="store_true", help="skip the slow all-pairs run")
    args = ap.parse_args()
    scenarios = list(filter(None, args.scenarios.split(","))) or ([] if args.strategies else ["parking_4v"])
    sets = [(f"planner {sc}", planner_strategies(sc)) for sc in scenarios]
    sets += [(f, load_strategies(f)) for f in args.strategies]
    rows = []
    for k, (name, strategies) in enumerate(sets):
        rows.append(run(strategies, f"{name}: pruned pairs (default)"))
        if k == 0 and not args.no_all_pairs:
            rows.append(run(strategies, f"{name}: all pairs", pair_margin=None))
            a, b = rows[-2], rows[-1]
            print(f"  pruned vs all pairs: Ts {a['Ts']:.4f} vs {b['Ts']:.4f} s, largest position gap "
                  f"{max_gap(a['trajectories'], b['trajectories']):.3f} m")
    w = max(len(r["label"]) for r in rows) + 2
    print(f"\n{'variant':<{w}}{'wall s':>8}{'joint s':>9}{'(IPOPT)':>9}{'rounds':>7}{'iter':>6}{'Ts':>8}  verified"
          "   targets (4 cars): wall < 20 s, joint < 10 s")
    for r in rows:
        ok = "yes" if r["wall"] < 20 and r["joint"] < 10 and r["passed"] else "no"
        print(f"{r['label']:<{w}}{r['wall']:>8.1f}{r['joint']:>9.1f}{r['joint_ipopt']:>9.1f}{r['rounds']:>7}"
              f"{r['iterations']:>6}{r['Ts']:>8.3f}  {str(r['passed']):<9}  "
              f"within targets: {'(reference)' if 'all pairs' in r['label'] else ok if r['cars'] == 4 else '-'}")


if __name__ == "__main__":
    main()
