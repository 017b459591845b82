"""cr_opt on generated lots: planner -> cr-opt solve -> verification, parking_4v first as the baseline.

    python scripts/bench_suite.py --seed 7 [-n 16] [--cars 3-5] [--out DIR] [--set key=value ...]
    python scripts/bench_suite.py --lots DIR          # an existing cr-lots folder

The suite comes from ``cr-lots`` (``-n`` lots of ``--seed``; more are drawn until ``-n`` of them have a
plan, since a lot is kept only if the grid planner finds one). Every lot, and parking_4v before them, is
planned with the ``cr-plan`` defaults and solved with the ``cr-opt`` defaults (plus ``--set``), in this one
process, one after another, so the times are side by side. The whole-solve time is ``solve()``'s wall time
(all stages and the verification; not the figures). The table has one row per lot; the summary gives the
success rate and the median, p90 and maximum of the whole-solve time as ratios to parking_4v's. A stage's
seconds and iterations add up its solves; with ``workers`` some of them ran side by side (the cars, the joint
stage's raced forms), so a stage's seconds can exceed the whole solve's.

Targets (issue 10): every lot solved and verified; median ratio <= 1.5, maximum <= 3; parking_4v itself no
slower than before (about 15 s on a quiet machine). Tune on one seed, report on a fresh one.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cr_opt.config import OptConfig
from cr_opt.scenario import load_scenario
from cr_opt.solve import solve
from cr_opt.strategies import load_strategies, write_strategies
from cr_opt.trajectories import write_trajectories

STAGES = ("guided", "obca", "seq", "joint")


def plan_lot(scenario, budget: float):
    from cr_torchrl.planner import plan

    return plan(scenario, time_budget_s=budget)


def stage_sums(result) -> dict[str, tuple[float, int, int]]:
    """stage -> (seconds, iterations, failed solves)."""
    out: dict[str, list] = {}
    for r in result.stages:
        s = out.setdefault(r.name, [0.0, 0, 0])
        s[0] += r.seconds
        s[1] += r.iterations
        s[2] += 0 if r.success else 1
    return {k: tuple(v) for k, v in out.items()}


def get_strategies(name: str, scenario, plan_budget: float, plans: Path | None):
    """(strategies, makespan, plan status, plan seconds), or None where there is no plan."""
    t0 = time.perf_counter()
    if plans is not None:  # strategies planned before (e.g. by another version of the planner)
        f = plans / f"{scenario.name}.json"
        if not f.exists():
            print(f"  {name}: no plan in {plans}, skipped", flush=True)
            return None
        strategies = load_strategies(f)
        return strategies, strategies.makespan, strategies.source.get("status", "file"), 0.0
    p = plan_lot(scenario, plan_budget)
    if not p.found:
        print(f"  {name}: no plan ({p.status}: {p.reason}), skipped", flush=True)
        return None
    return p.strategies, p.makespan, p.status, time.perf_counter() - t0


def solve_one(name: str, planned, config: OptConfig, out: Path | None, label: str = "") -> dict:
    strategies, makespan, plan_status, plan_s = planned
    result = solve(strategies, config)
    ver = result.verification or {}
    row = {"lot": name, "variant": label, "cars": strategies.scenario.n_vehicles, "makespan": makespan,
           "plan_status": plan_status, "plan_s": plan_s, "status": result.status,
           "verified": bool(ver.get("passed")), "wall": result.wall_seconds, "Ts": result.Ts,
           "stages": stage_sums(result), "rounds": sum(1 for r in result.stages if r.name == "joint"),
           "problems": [p.get("reason") for p in result.problems]}
    if out is not None:
        d = out / name / label if label else out / name
        d.mkdir(parents=True, exist_ok=True)
        write_strategies(d / "strategies.json", strategies)
        write_trajectories(d / "trajectories.json", result, config=config.to_dict(), input_period=result.input_period,
                           extra={"source_stage": result.stage, "wall_seconds": result.wall_seconds})
    st = row["stages"]
    print(f"  {name}{' [' + label + ']' if label else ''}: {row['cars']} cars, makespan {row['makespan']}, "
          f"{row['status']}, verified {row['verified']}, {row['wall']:.1f} s ("
          + ", ".join(f"{k} {st[k][0]:.1f} s/{st[k][1]} it" for k in STAGES if k in st) + ")", flush=True)
    return row


def generate(seed: int, n: int, cars: str, folder: Path) -> list[Path]:
    # this interpreter's cr-lots (``python -m``): a virtual environment need not be activated
    subprocess.run([sys.executable, "-m", "cr_opt.lots", "-n", str(n), "--seed", str(seed), "--cars", cars,
                    "-o", str(folder)], check=True, stdout=subprocess.DEVNULL)
    index = json.loads((folder / "index.json").read_text())
    return [folder / e["file"] for e in index["lots"]]


def table(rows: list[dict], base: float) -> list[str]:
    head = ("| lot | cars | makespan | guided s/it | obca s/it | seq s/it | joint s/it | rounds | status | verified "
            "| solve s | x parking_4v |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    def cell(st, k):
        if k not in st:
            return "-"
        return f"{st[k][0]:.1f}/{st[k][1]}" + (f" ({st[k][2]} failed)" if st[k][2] else "")

    for r in rows:
        st = r["stages"]
        lines.append(f"| {r['lot']} | {r['cars']} | {r['makespan']} | {cell(st, 'guided')} | {cell(st, 'obca')} | "
                     f"{cell(st, 'seq')} | {cell(st, 'joint')} | {r['rounds']} | {r['status']} | "
                     f"{'yes' if r['verified'] else 'NO'} | {r['wall']:.1f} | {r['wall'] / base:.2f} |")
    return lines


def parse_overrides(items: list[str]) -> dict:
    import yaml

    out = {}
    for item in items:
        for part in filter(None, item.split(",")):
            k, _, v = part.partition("=")
            out[k.strip()] = yaml.safe_load(v)
    return out


def summarize(suite: list[dict], base: float) -> tuple[list[str], bool]:
    ratios = np.array([r["wall"] / base for r in suite])
    ok = [r for r in suite if r["status"] == "solved" and r["verified"]]
    rate = 100 * len(ok) / max(len(suite), 1)
    return [f"suite: {len(suite)} lots, solved and verified {len(ok)}/{len(suite)} ({rate:.0f} %)",
            f"whole-solve time / parking_4v ({base:.1f} s): median {np.median(ratios):.2f}x, "
            f"p90 {np.percentile(ratios, 90):.2f}x, max {ratios.max():.2f}x   (targets: 100 %, median <= 1.5x, "
            "max <= 3x)"], len(ok) == len(suite)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0, help="cr-lots seed of the suite")
    ap.add_argument("-n", type=int, default=16, help="lots with a plan to solve (default 16)")
    ap.add_argument("--cars", default="3-5", help="cars per lot, N or A-B (default 3-5)")
    ap.add_argument("--lots", help="an existing cr-lots folder instead of generating one")
    ap.add_argument("--out", help="folder for the generated lots and each lot's strategies and trajectories")
    ap.add_argument("--plan-budget", type=float, default=60.0, help="planner budget per lot, s (cr-plan's default)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="OptConfig override")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                    help="solve every lot with each variant in turn (paired figures); repeatable")
    ap.add_argument("--no-baseline", action="store_true", help="skip parking_4v")
    ap.add_argument("--plans", help="a folder of <lot name>.json strategies to solve instead of planning")
    args = ap.parse_args()
    common = parse_overrides(args.set)
    variants = []
    for v in args.variant or [":"]:
        name, _, rest = v.partition(":")
        variants.append((name, OptConfig.from_dict({**common, **parse_overrides([rest])})))
    out = Path(args.out) if args.out else None
    plans = Path(args.plans) if args.plans else None
    if args.lots:
        index = json.loads((Path(args.lots) / "index.json").read_text())
        files = [Path(args.lots) / e["file"] for e in index["lots"]]
    else:
        folder = (out or Path(f"/tmp/bench_suite_s{args.seed}")) / "lots"
        files = generate(args.seed, max(2 * args.n, args.n + 8), args.cars, folder)
    print(f"bench_suite: {len(files)} candidate lots, overrides {common or 'none'}, variants "
          f"{[n for n, _ in variants]}", flush=True)
    t_all = time.perf_counter()
    jobs = [] if args.no_baseline else [("parking_4v", load_scenario("parking_4v"))]
    rows: dict[str, list[dict]] = {n: [] for n, _ in variants}
    kept = 0
    for name, sc in jobs + [(f.stem, None) for f in files]:
        if name != "parking_4v" and kept >= args.n:
            break
        sc = sc or load_scenario(next(f for f in files if f.stem == name))
        planned = get_strategies(name, sc, args.plan_budget, plans)
        if planned is None:
            continue
        kept += name != "parking_4v"
        for vname, cfg in variants:
            rows[vname].append(solve_one(name, planned, cfg, out, vname))
    if not any(r["lot"] != "parking_4v" for vrows in rows.values() for r in vrows):
        where = f"no strategies file <lot>.json in {plans} matched" if plans else "no lot got a plan"
        print(f"bench_suite: error: nothing to report: {where} (fix: check --seed/--lots against the files)",
              file=sys.stderr)
        return 2
    ok_all = True
    report = []
    for vname, vrows in rows.items():
        base_rows = [r for r in vrows if r["lot"] == "parking_4v"]
        suite = [r for r in vrows if r["lot"] != "parking_4v"]
        base = base_rows[0]["wall"] if base_rows else float(np.median([r["wall"] for r in suite]))
        summary, ok = summarize(suite, base)
        ok_all &= ok
        report += [f"### variant {vname or 'default'}", ""] + table(vrows, base) + [""] + summary + [""]
    if len(rows) > 1:
        names = list(rows)
        for other in names[1:]:
            r = [b["wall"] / a["wall"] for a, b in zip(rows[names[0]], rows[other], strict=True)]
            report.append(f"paired: {other} / {names[0] or 'default'} whole-solve time per lot: median "
                          f"{np.median(r):.2f}, min {min(r):.2f}, max {max(r):.2f}")
    report.append(f"total wall {time.perf_counter() - t_all:.0f} s")
    print("\n" + "\n".join(report))
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "suite.md").write_text("\n".join(report) + "\n")
        (out / "suite.json").write_text(json.dumps({"rows": rows, "common": common,
                                                   "variants": {n: c.to_dict() for n, c in variants}},
                                                  indent=1, default=str))
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
