"""``cr-plan``: search-based strategies for a scenario, or the replay check of a strategies file.

    cr-plan --scenario parking_4v -o strategies.json [--rules body|plain] [--budget 60] [--nodes N]
    cr-plan --check strategies.json [--rules plain|body] [--no-handover] [--body-clearance 0.3] ...

Both use the grid core's rules (``cr_torchrl.grid.rules.Rules``). ``--rules body`` (the default when
planning): no handover, 0.3 m between the car bodies at their nominal poses, 0.05 m from the bodies to the
obstacles, and the move check (the body swept along cr_opt's Bezier from a car's start pose cuts at most
0.5 m into an obstacle; ``--move-check all --move-clearance 0.05`` applies it to every move).
``--rules plain`` (the default when checking): the paper's grid rules. ``--no-handover``/``--allow-handover``,
``--body-clearance``, ``--obstacle-clearance`` and ``--move-clearance`` (a distance in metres, or ``off``)
set single checks on top of either, so ``--check FILE --no-handover --body-clearance 0.3
--obstacle-clearance 0.05`` is the body rules without the move check.

Planning: exit 0 with a plan (proven optimal or not, as printed), 1 when there is no plan (proven
impossible, or none found within the budget), 2 on bad input.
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
from cr_torchrl.grid.rules import MOVE_CHECKS, RULES, Rules, make_rules

PLAN_RULES = "body"
CHECK_RULES = "plain"
_CLEARANCES = ("body_clearance", "obstacle_clearance", "move_clearance")


def _clearance(text: str, signed: bool = False) -> float | None:
    """A clearance flag's value: metres >= 0 (any sign if ``signed``), or ``off``; ValueError otherwise."""
    if text.lower() in ("off", "none"):
        return None
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"expected a distance in metres or 'off', got {text!r}") from None
    if not ((v >= 0 or signed) and abs(v) != float("inf") and v == v):
        raise ValueError(f"must be a distance >= 0 in metres (or 'off'), got {text}")
    return v


_UNSET = object()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cr-plan", description="Joint-state A* over the grid rules (makespan, then "
                                "total moves), or the replay check of a cr-strategies/1 file.")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--scenario", help="a name under conf/scenario/ (e.g. parking_4v) or a YAML path")
    mode.add_argument("--check", metavar="FILE", help="replay a strategies file through the env and report")
    p.add_argument("-o", "--output", metavar="FILE", help="where to write the strategies (planning)")
    p.add_argument("--png", metavar="FILE", help="the strip of grid steps (default: the output with .png)")
    p.add_argument("--no-png", action="store_true", help="do not draw the strip")
    p.add_argument("--rules", choices=RULES, default=None,
                   help="the grid rules: body (no handover, body and obstacle clearances, the move check; default "
                        "when planning) or plain (the paper's; default when checking)")
    h = p.add_mutually_exclusive_group()
    h.add_argument("--no-handover", dest="no_handover", action="store_const", const=True, default=None,
                   help="no car enters a cell another car held before the step (on under --rules body)")
    h.add_argument("--allow-handover", dest="no_handover", action="store_const", const=False,
                   help="allow it (as the plain rules do)")
    p.add_argument("--body-clearance", metavar="M", default=_UNSET,
                   help="car bodies at their nominal poses keep this distance (m) from each other, or 'off' "
                        "(body rules: 0.3)")
    p.add_argument("--obstacle-clearance", metavar="M", default=_UNSET,
                   help="... and this distance (m) from the obstacles, or 'off' (body rules: 0.05)")
    p.add_argument("--move-clearance", metavar="M", default=_UNSET,
                   help="the move check: a car's body swept along each move (cr_opt's Bezier, a proxy path) keeps "
                        "this distance (m; negative: a tolerated penetration) from the obstacles, or 'off' "
                        "(body rules: -0.5)")
    p.add_argument("--move-check", choices=MOVE_CHECKS, default=None,
                   help="the moves the move check covers: all, reverse, or those from a car's start pose (body "
                        "rules: start)")
    p.add_argument("--budget", type=float, metavar="SECONDS", default=60.0, help="time budget (default 60)")
    p.add_argument("--nodes", type=int, metavar="N", default=2_000_000, help="node budget (default 2,000,000)")
    p.add_argument("--expansion", choices=("joint", "od"), default="joint",
                   help="full joint expansion (default) or operator decomposition; same optimum")
    p.add_argument("-q", "--quiet", action="store_true", help="print only the summary line")
    return p


def _rules(args, default: str) -> Rules:
    """The rules named by --rules (or the mode's default) with the single-check flags on top."""
    kw = {name: getattr(args, name) for name in _CLEARANCES if getattr(args, name) is not _UNSET}
    return make_rules(args.rules or default, no_handover=args.no_handover, move_check=args.move_check, **kw)


def _error(msg: str) -> int:
    print(f"cr-plan: error: {msg}", file=sys.stderr)
    return 2


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for name in _CLEARANCES:
        if getattr(args, name) is not _UNSET:
            try:
                setattr(args, name, _clearance(getattr(args, name), signed=name == "move_clearance"))
            except ValueError as e:
                return _error(f"--{name.replace('_', '-')}: {e}")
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
    rules = _rules(args, CHECK_RULES)
    try:
        report = check_strategies(strategies, rules=rules)
    except ValueError as e:  # e.g. more cars than the env has colours for
        return _error(f"{args.check}: cannot replay: {e}")
    print(f"{args.check}: {report}")
    if not args.quiet:
        print(f"  rules {json.dumps(rules.to_dict())}")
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
    rules = _rules(args, PLAN_RULES)

    def progress(info: dict) -> None:
        if args.quiet:
            return
        if "message" in info:
            print(f"  ... {info['message']}", file=sys.stderr)
        else:
            print(f"  ... {info['expanded']} expanded, {info['open']} open, makespan bound "
                  f"{info['f_makespan']} (weight {info['weight']:g})", file=sys.stderr)

    if not args.quiet:
        print(f"{scenario.name}: {scenario.n_vehicles} cars, rules {json.dumps(rules.to_dict())}", file=sys.stderr)
    try:
        result = plan(scenario, rules=rules, time_budget_s=args.budget, node_budget=args.nodes,
                      expansion=args.expansion, progress=progress)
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
