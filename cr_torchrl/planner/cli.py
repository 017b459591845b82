"""``cr-plan``: search-based strategies for a scenario, or the replay check of a strategies file.

    cr-plan --scenario parking_4v -o strategies.json [--allow-handover] [--body-clearance 0.3] [--budget 60]
    cr-plan --check strategies.json [--no-handover] [--body-clearance 0.3]

Planning: exit 0 with a plan (proven optimal or not, as printed), 1 when there is no plan (proven
impossible, or none found within the budget), 2 on bad input. The no-handover rule and the body clearance
are on by default when planning and off when checking (the plain grid rules).
Checking: exit 0 when the file replays cleanly, 1 when it does not (the first offending car and step are
printed), 2 when the file cannot be read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cr_opt.scenario import ScenarioError, load_scenario
from cr_opt.strategies import StrategiesError, load_strategies, write_strategies

PLAN_DEFAULTS = {"no_handover": True, "body_clearance": 0.3, "obstacle_clearance": 0.05}
CHECK_DEFAULTS = {"no_handover": False, "body_clearance": 0.0, "obstacle_clearance": None}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cr-plan", description="Joint-state A* over the grid rules (makespan, then "
                                "total moves), or the replay check of a cr-strategies/1 file.")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--scenario", help="a name under conf/scenario/ (e.g. parking_4v) or a YAML path")
    mode.add_argument("--check", metavar="FILE", help="replay a strategies file through the env and report")
    p.add_argument("-o", "--output", metavar="FILE", help="where to write the strategies (planning)")
    p.add_argument("--png", metavar="FILE", help="the strip of grid steps (default: the output with .png)")
    p.add_argument("--no-png", action="store_true", help="do not draw the strip")
    h = p.add_mutually_exclusive_group()
    h.add_argument("--no-handover", dest="no_handover", action="store_const", const=True, default=None,
                   help="no car enters a cell another car leaves in the same step (default when planning)")
    h.add_argument("--allow-handover", dest="no_handover", action="store_const", const=False,
                   help="allow it (the plain grid rules; default when checking)")
    p.add_argument("--body-clearance", type=float, metavar="M", default=None,
                   help="car bodies at their nominal poses keep this distance (m) from each other "
                        "(default 0.3 when planning, 0 when checking)")
    p.add_argument("--obstacle-clearance", type=float, metavar="M", default=None,
                   help="... and this distance (m) from the obstacles (default 0.05 when planning; when checking, "
                        "the body clearance)")
    p.add_argument("--budget", type=float, metavar="SECONDS", default=60.0, help="time budget (default 60)")
    p.add_argument("--nodes", type=int, metavar="N", default=2_000_000, help="node budget (default 2,000,000)")
    p.add_argument("--expansion", choices=("joint", "od"), default="joint",
                   help="full joint expansion (default) or operator decomposition; same optimum")
    p.add_argument("-q", "--quiet", action="store_true", help="print only the summary line")
    return p


def _options(args, defaults) -> dict:
    return {"no_handover": defaults["no_handover"] if args.no_handover is None else args.no_handover,
            "body_clearance": defaults["body_clearance"] if args.body_clearance is None else args.body_clearance,
            "obstacle_clearance": defaults["obstacle_clearance"] if args.obstacle_clearance is None
            else args.obstacle_clearance}


def _error(msg: str) -> int:
    print(f"cr-plan: error: {msg}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for name in ("body_clearance", "obstacle_clearance"):
        v = getattr(args, name)
        if v is not None and not v >= 0:
            return _error(f"--{name.replace('_', '-')}: must be a distance >= 0 in metres, got {v}")
    if args.check:
        return _check(args)
    return _plan(args)


def _check(args) -> int:
    from cr_torchrl.planner.check import check_strategies, illegal_step_report

    try:
        strategies = load_strategies(args.check)
    except StrategiesError as e:
        report = illegal_step_report(e, args.check)
        if report is None:
            return _error(str(e))
        print(f"{args.check}: {report}")
        return 1
    except (FileNotFoundError, OSError) as e:
        return _error(f"{e} (fix: give a cr-strategies/1 file written by cr-plan or cr-rollout)")
    except (KeyError, TypeError, ValueError) as e:  # malformed content the format check did not name
        return _error(f"{args.check}: not a valid cr-strategies/1 file ({type(e).__name__}: {e})")
    opts = _options(args, CHECK_DEFAULTS)
    try:
        report = check_strategies(strategies, **opts)
    except ValueError as e:  # e.g. more cars than the env has colours for
        return _error(f"{args.check}: cannot replay: {e}")
    print(f"{args.check}: {report}")
    if not args.quiet and report.ok:
        print(f"  collisions 0; options {json.dumps(opts)}")
    return 0 if report.ok else 1


def _plan(args) -> int:
    from cr_torchrl.planner.search import plan

    if not args.output:
        return _error("-o/--output: missing (fix: give the strategies file to write, e.g. -o strategies.json)")
    try:
        scenario = load_scenario(args.scenario)
    except (FileNotFoundError, ScenarioError) as e:
        return _error(str(e))
    if args.budget <= 0 or args.nodes <= 0:
        return _error("--budget and --nodes must be positive")
    opts = _options(args, PLAN_DEFAULTS)

    def progress(info: dict) -> None:
        if not args.quiet:
            print(f"  ... {info['expanded']} expanded, {info['open']} open, makespan bound "
                  f"{info['f_makespan']} (weight {info['weight']:g})", file=sys.stderr)

    try:
        result = plan(scenario, time_budget_s=args.budget, node_budget=args.nodes, expansion=args.expansion,
                      progress=progress, **opts)
    except ValueError as e:
        return _error(str(e))
    print(f"{scenario.name}: {result.summary()}")
    if not result.found:
        return 1
    out = write_strategies(args.output, result.strategies)
    if not args.quiet:
        print(f"  wrote {out}")
        for v in scenario.vehicles:
            seq = result.strategies.states[v.id]
            print(f"  car {v.id} ({v.on_arrival}): {len(seq) - 1} steps: "
                  + " ".join(f"{list(s.front)}{list(s.back)}" for s in seq))
    if not args.no_png:
        from cr_torchrl.viz import save_strip

        png = Path(args.png) if args.png else Path(args.output).with_suffix(".png")
        save_strip(result.strategies, png)
        if not args.quiet:
            print(f"  wrote {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
