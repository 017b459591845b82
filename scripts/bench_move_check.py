"""Does the move check pay? Plan lots under several grid rules, optimise each plan with cr-opt, compare.

    python scripts/bench_move_check.py LOT.yaml|DIR ... [-o OUT] [--variants plain,body,move] [--budget 30]
                                       [--time-limit 150] [--move-clearance 0.05]

Per lot and rules variant: the planner's makespan (proven optimal or not), then ``cr-opt solve PLAN -o DIR
--no-gif --no-figures`` (a plan identical to one already solved is not solved again), and from its
``trajectories.json``: the status, the cars whose single-car OBCA stage failed at its first step time
(``obca1``) and at every step time it tried (``obca*``), the verification and the wall time. Per car the
smallest swept-body clearance of its plan's moves is listed too (the move check's measure: the body swept
along cr_opt's Bezier interpolation, to the obstacles). Variants: ``plain`` (the paper's rules),
``body`` (the body rules as they are by default), ``nomove`` (the body rules, the move check off), ``move``
(the move check on every move, at ``--move-clearance``), ``reverse`` (on the reversing moves only, at
``--reverse-clearance``), ``start`` (on the moves from a car's start pose only, at ``--start-clearance``).
Run it under the heavy-job lock: ``flock /tmp/cr_heavy.lock python scripts/bench_move_check.py ...``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cr_opt.scenario import load_scenario
from cr_opt.strategies import write_strategies
from cr_torchrl.grid.rules import GridCore, make_rules
from cr_torchrl.planner import plan
from cr_torchrl.planner.check import check_strategies


def variants(move_clearance: float, reverse_clearance: float, start_clearance: float) -> dict:
    """name -> rules."""
    return {"plain": make_rules("plain"), "body": make_rules("body"),
            "nomove": make_rules("body", move_clearance=None),
            "move": make_rules("body", move_clearance=move_clearance, move_check="all"),
            "reverse": make_rules("body", move_clearance=reverse_clearance, move_check="reverse"),
            "start": make_rules("body", move_clearance=start_clearance, move_check="start")}


def lot_files(args: list[str]) -> list[Path]:
    out: list[Path] = []
    for a in args:
        p = Path(a)
        out += sorted(p.glob("*.yaml")) if p.is_dir() else [p]
    return out


def swept_minima(strategies) -> dict[int, float]:
    """Per car: the smallest swept-body clearance (Bezier, to the obstacles) over the moves of its plan."""
    core = GridCore(strategies.scenario, rules=make_rules("body", move_clearance=0.0, move_check="all"))
    out = {}
    for v in strategies.scenario.vehicles:
        seq, best = strategies.states[v.id], np.inf
        for a0, a1 in zip(seq[:-1], seq[1:]):
            f0, b0 = np.array(a0.front), np.array(a0.back)
            nf, nb = core.apply(np.repeat(f0[None], 7, 0), np.repeat(b0[None], 7, 0), np.arange(7))
            a = int(np.nonzero((nf == a1.front).all(-1) & (nb == a1.back).all(-1))[0][0])
            best = min(best, float(core.tables.swept[core._pose_id(f0, b0), a]))
        out[v.id] = best
    return out


def optimise(path: Path, out: Path, time_limit: float) -> dict:
    t0 = time.perf_counter()
    cmd = [sys.executable, "-m", "cr_opt", "solve", str(path), "-o", str(out), "--no-gif", "--no-figures", "-q",
           "--overwrite", "--time-limit", str(time_limit)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    traj = out / "trajectories.json"
    if not traj.exists():
        return {"status": f"no output (exit {proc.returncode})", "wall": wall, "obca1": [], "obca_all": [],
                "verified": False}
    d = json.loads(traj.read_text())
    tries: dict[int, list[bool]] = {}
    for s in d["stages"]:
        if s["name"] == "obca" and s.get("vehicle") is not None:
            tries.setdefault(int(s["vehicle"]), []).append(bool(s["success"]))
    obca1 = sorted(v for v, t in tries.items() if not t[0])
    obca_all = sorted(v for v, t in tries.items() if not any(t))
    return {"status": d["status"], "wall": wall, "obca1": obca1, "obca_all": obca_all,
            "verified": bool(d.get("verification", {}).get("passed")), "Ts": d.get("Ts")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("lots", nargs="+", help="scenario YAML files or folders of them (e.g. a cr-lots output)")
    ap.add_argument("-o", "--out", default="outputs/bench_move_check", help="work folder")
    ap.add_argument("--variants", default="plain,nomove,move", help="comma list of plain, body, nomove, move")
    ap.add_argument("--budget", type=float, default=30.0, help="planner time budget per plan (s)")
    ap.add_argument("--time-limit", type=float, default=150.0, help="cr-opt time limit per solve (s)")
    ap.add_argument("--move-clearance", type=float, default=0.05, help="the 'move' variant's move clearance (m)")
    ap.add_argument("--reverse-clearance", type=float, default=-1.2,
                    help="the 'reverse' variant: the move check on reversing moves only, at this clearance (m; "
                         "negative: a tolerated penetration of the Bezier proxy path)")
    ap.add_argument("--start-clearance", type=float, default=-0.5,
                    help="the 'start' variant: the move check on the moves from a car's start pose only (m)")
    ap.add_argument("--no-opt", action="store_true", help="plan only")
    args = ap.parse_args(argv)
    table = variants(args.move_clearance, args.reverse_clearance, args.start_clearance)
    names = args.variants.split(",")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    print("| lot | cars | rules | makespan | plan s | cr-opt status | OBCA failed first / at every Ts | verified "
          "| cr-opt s | min swept per car (m) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for f in lot_files(args.lots):
        sc = load_scenario(f)
        solved: dict[str, dict] = {}
        for name in names:
            rules = table[name]
            t0 = time.perf_counter()
            r = plan(sc, rules=rules, time_budget_s=args.budget)
            t_plan = time.perf_counter() - t0
            row = {"lot": sc.name, "cars": sc.n_vehicles, "rules": name, "plan_status": r.status,
                   "makespan": r.makespan, "plan_s": t_plan}
            if r.found:
                assert check_strategies(r.strategies, rules=rules).ok
                key = json.dumps({k: [[list(p.front), list(p.back)] for p in v]
                                  for k, v in r.strategies.states.items()})
                row["swept"] = swept_minima(r.strategies)
                path = write_strategies(out / sc.name / f"{name}.json", r.strategies)
                if not args.no_opt:
                    if key not in solved:
                        solved[key] = optimise(path, out / sc.name / name, args.time_limit)
                    row.update(solved[key])
            rows.append(row)
            ms = f"{r.makespan}{'' if r.optimal else ' (' + r.status + ')'}" if r.found else r.status
            ob = (f"{row['obca1'] or '-'} / {row['obca_all'] or '-'}" if "obca1" in row else "")
            sw = " ".join(f"{v:.2f}" for v in row.get("swept", {}).values())
            print(f"| {sc.name} | {sc.n_vehicles} | {name} | {ms} | {t_plan:.1f} | {row.get('status', '')} | {ob} | "
                  f"{row.get('verified', '')} | {row.get('wall', 0):.0f} | {sw} |", flush=True)
    (out / "results.json").write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
