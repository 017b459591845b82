"""``cr-opt``: strategies to verified trajectories, figures and a GIF (also ``python -m cr_opt``).

    cr-opt solve strategies.json -o outdir/ [--config conf/opt/default.yaml] [--set key=value ...]
                 [--time-limit S] [--overwrite] [--dt S] [--d-min M] [--linear-solver mumps|spral]
                 [--cost paper|authors] [--max-iter N]
    cr-opt verify outdir/trajectories.json [--json] [--write] [--d-min M] [--hold-period S|sample]
    cr-opt plot outdir/trajectories.json [-o outdir/]

Exit codes: 0 solved and verified; 1 the solve failed, stopped at its time limit, was interrupted (SIGINT,
SIGTERM) or the verification failed (the best trajectories, the figures and the stage table are still
written); 2 a bad file, option, output folder or strategy (one line naming it and the fix, before any work).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from pathlib import Path
from typing import Any

from cr_opt.atomic import atomic_write_text

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2

# config options with their own flags: flag dest -> OptConfig field
FLAG_FIELDS = {"dt": "dt", "d_min": "d_min", "linear_solver": "linear_solver", "cost": "cost",
               "max_iter": "max_iter", "final": "final", "Ts_bar": "Ts_bar", "shrink": "shrink",
               "time_limit": "time_limit", "step_time": "step_time"}


class UsageError(Exception):
    """A bad input: printed as one line, exit code 2."""


def _err(msg: str) -> None:
    print(f"cr-opt: error: {msg}", file=sys.stderr)


# ------------------------------------------------------------------------------------------------------
# arguments
# ------------------------------------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line and exit 2, like every other input error
        _err(f"{message} (see `{self.prog} --help`)")
        raise SystemExit(EXIT_USAGE)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cr-opt", description="Strategy-guided trajectory optimisation: strategies -> "
                "collision-free trajectories (paper section 4), verification, figures, GIF.")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, required=True)

    s = sub.add_parser("solve", help="solve a cr-strategies/1 file and write trajectories, figures, a GIF")
    s.add_argument("strategies", help="a cr-strategies/1 JSON file (from cr-rollout, cr-plan or by hand)")
    s.add_argument("-o", "--out", required=True, help="output folder (created if missing)")
    s.add_argument("--config", help="a YAML file of OptConfig fields (e.g. conf/opt/default.yaml)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="set an OptConfig field (YAML value), repeatable; applied last")
    s.add_argument("--dt", type=float, help="resample step of the output arrays [s] (default 0.05)")
    s.add_argument("--d-min", dest="d_min", type=float, help="minimum clearance [m] (default 0.05)")
    s.add_argument("--linear-solver", dest="linear_solver", help="IPOPT linear solver: mumps | spral")
    s.add_argument("--cost", help="stage cost: paper | authors")
    s.add_argument("--final", help="final condition: paper | authors")
    s.add_argument("--max-iter", dest="max_iter", type=int, help="IPOPT iteration cap per solve")
    s.add_argument("--Ts-bar", dest="Ts_bar", type=float, help="RL-step time of the single-car stages [s]")
    s.add_argument("--shrink", type=float, help="inward shrink of the strategy-guided squares [m]")
    s.add_argument("--step-time", dest="step_time", choices=("shared", "per_step"),
                   help="per_step (default): one time per grid step, shared by the cars; shared: the paper's one Ts")
    s.add_argument("--on-arrival", dest="on_arrival", choices=("stay", "leave"),
                   help="override every car's arrival mark (default: the scenario's)")
    s.add_argument("--car", default="first", help="car(s) for the progressive-steps figure: an id, "
                   "'first' or 'all' (default first)")
    s.add_argument("--time-limit", dest="time_limit", type=float, metavar="SECONDS",
                   help="stop after this long, keeping the best trajectories so far (default 300; 0: none)")
    s.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty folder that is not an earlier cr-opt output")
    s.add_argument("--no-figures", action="store_true", help="write no PNG figures")
    s.add_argument("--no-gif", action="store_true", help="write no GIF")
    s.add_argument("-q", "--quiet", action="store_true", help="no per-stage progress lines")

    v = sub.add_parser("verify", help="re-run the verification of a trajectories file")
    v.add_argument("trajectories", help="a cr-trajectories/1 file")
    v.add_argument("--d-min", dest="d_min", type=float, help="default: the file's config, else 0.05")
    v.add_argument("--json", action="store_true", help="print the whole report as JSON")
    v.add_argument("--write", action="store_true", help="store the new report in the file (atomically)")
    v.add_argument("--hold-period", dest="hold_period", default=None, metavar="S|sample",
                   help="inputs held constant per S seconds, or 'sample' (per sample); default: the file's "
                   "input_hold")

    g = sub.add_parser("plot", help="(re)draw the figures and the GIF of a trajectories file")
    g.add_argument("trajectories", help="a cr-trajectories/1 file")
    g.add_argument("-o", "--out", help="output folder (default: the file's folder)")
    g.add_argument("--car", default="first", help="car(s) for the progressive-steps figure")
    g.add_argument("--no-gif", action="store_true", help="write no GIF")
    return p


# ------------------------------------------------------------------------------------------------------
# configuration
# ------------------------------------------------------------------------------------------------------
def _load_yaml_config(path: str) -> dict[str, Any]:
    import yaml

    p = Path(path)
    if not p.is_file():
        raise UsageError(f"--config {path}: file does not exist (fix: give a YAML file such as "
                         "conf/opt/default.yaml)")
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as e:
        raise UsageError(f"--config {path}: not valid YAML: {str(e).splitlines()[0]}") from None
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise UsageError(f"--config {path}: expected a mapping of OptConfig fields, got {type(data).__name__}")
    if isinstance(data.get("opt"), dict):  # a composed Hydra config with the node `opt`
        data = data["opt"]
    data.pop("defaults", None)
    return data


def build_config(args: argparse.Namespace):
    """OptConfig from the defaults, then --config, then the explicit flags, then --set (in order)."""
    import yaml

    from cr_opt.config import OptConfig

    values: dict[str, Any] = {}
    if args.config:
        values.update(_load_yaml_config(args.config))
    for dest, fld in FLAG_FIELDS.items():
        val = getattr(args, dest, None)
        if val is not None:
            values[fld] = val
    for item in args.set:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise UsageError(f"--set {item!r}: expected KEY=VALUE (fix: e.g. --set max_iter=500)")
        try:
            values[key] = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError:
            values[key] = raw
    if values.get("time_limit") == 0:  # --time-limit 0: no limit
        values["time_limit"] = None
    try:
        return OptConfig.from_dict(values)
    except (ValueError, TypeError) as e:
        source = f"--config {args.config} / options" if args.config else "options"
        raise UsageError(f"{source}: {e}") from None


# ------------------------------------------------------------------------------------------------------
# solve
# ------------------------------------------------------------------------------------------------------
def _progress_printer(quiet: bool):
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        if not quiet:
            print(f"[{time.perf_counter() - t0:7.2f} s] {msg}", flush=True)

    return say


def _pick_cars(spec: str, ids: list[int]) -> list[int]:
    if spec == "all":
        return ids
    if spec == "first":
        return ids[:1]
    try:
        vid = int(spec)
    except ValueError:
        raise UsageError(f"--car {spec!r}: expected a car id, 'first' or 'all'") from None
    if vid not in ids:
        raise UsageError(f"--car {vid}: no such car with a trajectory (cars: {ids})")
    return [vid]


def write_figures(data, out: Path, cars: list[int], figures: bool = True, gif: bool = True,
                  d_min: float = 0.05) -> tuple[list, list]:
    """All figures and the GIF; a failing figure is reported, not fatal. Returns (paths, warnings)."""
    from cr_opt.animate import write_gif
    from cr_opt.plots import plot_clearance, plot_profiles, plot_progressive, plot_snapshots

    jobs = []
    if figures:
        for vid in cars:
            jobs.append((f"progressive_car{vid}.png", lambda p, v=vid: plot_progressive(data, v, p)))
        jobs.append(("snapshots.png", lambda p: plot_snapshots(data, p)))
        jobs.append(("profiles.png", lambda p: plot_profiles(data, p)))
        jobs.append(("clearance.png", lambda p: plot_clearance(data, p, d_min)))
    if gif:
        jobs.append(("animation.gif", lambda p: write_gif(data, p)))
    written, warnings = [], []
    for name, job in jobs:
        try:
            written.append(job(out / name))
        except Exception as e:  # noqa: BLE001 - a figure must never cost the results
            warnings.append(f"{name} not written: {type(e).__name__}: {e}")
    return written, warnings


def _name_car_and_step(e: Exception, path: str) -> str:
    """A strategies error, with 'car <id>, step <k>' spelled out when the field is vehicles[i].states[k]."""
    import re

    msg = str(e)
    m = re.match(r"vehicles\[(\d+)\]\.states\[(-?\d+)\]", getattr(e, "field", "") or "")
    if not m:
        return msg
    try:
        vid = json.loads(Path(path).read_text())["vehicles"][int(m.group(1))]["id"]
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        vid = m.group(1)
    return f"car {vid}, step {m.group(2)}: {msg}"


def cmd_solve(args: argparse.Namespace) -> int:
    from cr_opt.budget import Budget, interrupt_on_signals
    from cr_opt.outdir import OutputDirError, prepare
    from cr_opt.solve import solve
    from cr_opt.strategies import StrategiesError, load_strategies

    try:
        strategies = load_strategies(args.strategies)
    except FileNotFoundError as e:
        raise UsageError(f"{e} (fix: give the path of a cr-strategies/1 file)") from None
    except StrategiesError as e:
        raise UsageError(_name_car_and_step(e, args.strategies)) from None
    config = build_config(args)
    if args.on_arrival:
        from dataclasses import replace

        from cr_opt.scenario import ScenarioError

        try:
            strategies = replace(strategies, scenario=strategies.scenario.with_arrival(args.on_arrival))
        except ScenarioError as e:
            raise UsageError(f"--on-arrival {args.on_arrival}: {e}") from None
    cars_all = [v.id for v in strategies.scenario.vehicles]
    cars = _pick_cars(args.car, cars_all)
    try:  # before any work: a folder that cannot take the results is an error now, not after the solve
        out = prepare(Path(args.out), overwrite=args.overwrite)
    except OutputDirError as e:
        raise UsageError(str(e)) from None
    say = _progress_printer(args.quiet)
    sc = strategies.scenario
    limit = "no time limit" if config.time_limit is None else f"time limit {config.time_limit:g} s"
    say(f"solving {args.strategies}: scenario {sc.name}, {sc.n_vehicles} car(s), steps "
        f"{ {i: strategies.horizon(i) for i in cars_all} }, complete={strategies.complete}, {limit}")
    budget = Budget(config.time_limit)
    with interrupt_on_signals(budget):  # a signal stops the solve, and cannot cut the writing short
        try:
            result = solve(strategies, config, progress=say, budget=budget)
        except (ValueError, TypeError) as e:
            raise UsageError(f"{args.strategies}: {e}") from None
        except Exception as e:  # noqa: BLE001 - an internal error: one line here, the traceback in a file
            log = atomic_write_text(out / "error.log", traceback.format_exc())
            _err(f"internal error in the solver: {type(e).__name__}: {e} (traceback in {log})")
            return EXIT_FAIL
        return _write_solve(args, config, result, out, cars)


def _write_solve(args: argparse.Namespace, config, result, out: Path, cars: list[int]) -> int:
    from cr_opt.outdir import remove_stale
    from cr_opt.plots import plot_data
    from cr_opt.trajectories import write_trajectories

    extra = {"source_stage": result.stage, "wall_seconds": round(result.wall_seconds, 3),
             "strategies_file": str(args.strategies), "warnings": result.warnings}
    path = write_trajectories(out / "trajectories.json", result, config=config.to_dict(),
                              input_period=result.input_period, extra=extra)
    files = [path]
    warnings = list(result.warnings)
    if result.trajectories:
        data = plot_data(result, config.to_dict())
        figs, fig_warnings = write_figures(data, out, [c for c in cars if c in result.trajectories],
                                           figures=not args.no_figures, gif=not args.no_gif, d_min=config.d_min)
        files += figs
        warnings += fig_warnings
    else:
        warnings.append("no trajectories: no figures")
    lines = summary_lines(result, files + [out / "summary.txt"], warnings)
    files.append(atomic_write_text(out / "summary.txt", "\n".join(lines) + "\n"))
    stale = remove_stale(out, files)
    print("\n" + "\n".join(lines))
    if stale:
        print(f"removed  {', '.join(stale)} (left by an earlier solve in this folder)")
    if not result.solved:
        what = {"timeout": f"stopped at the time limit ({config.time_limit:g} s)", "interrupted": "interrupted"}
        kind = result.status.split(":", 1)[0]
        _err(f"{what.get(kind, 'the solve failed')} ({result.status}; see the stage table); wrote the best "
             f"trajectories it has to {out}")
        return EXIT_FAIL
    if not result.verified:
        _err(f"the trajectories do not pass verification; wrote them to {path}")
        return EXIT_FAIL
    return EXIT_OK


# ------------------------------------------------------------------------------------------------------
# the summary
# ------------------------------------------------------------------------------------------------------
def stage_table(stages: list[dict[str, Any]]) -> list[str]:
    """Stages grouped by name, in order: solves, successes, iterations, seconds, the statuses seen."""
    groups: dict[str, dict[str, Any]] = {}
    for s in stages:
        g = groups.setdefault(s["name"], {"n": 0, "ok": 0, "it": 0, "sec": 0.0, "status": [], "cars": set()})
        g["n"] += 1
        g["ok"] += bool(s.get("success", True))
        g["it"] += int(s.get("iterations") or 0)
        g["sec"] += float(s.get("seconds") or 0.0)
        if s["status"] not in g["status"]:
            g["status"].append(s["status"])
        if s.get("vehicle") is not None:
            g["cars"].add(s["vehicle"])
    lines = [f"  {'stage':<12} {'solves':>6} {'ok':>4} {'iter':>6} {'seconds':>8}  status"]
    for name, g in groups.items():
        st = ", ".join(g["status"])
        lines.append(f"  {name:<12} {g['n']:>6} {g['ok']:>4} {g['it']:>6} {g['sec']:>8.2f}  {st[:60]}")
    tot_it = sum(g["it"] for g in groups.values())
    tot_s = sum(g["sec"] for g in groups.values())
    lines.append(f"  {'total':<12} {sum(g['n'] for g in groups.values()):>6} "
                 f"{sum(g['ok'] for g in groups.values()):>4} {tot_it:>6} {tot_s:>8.2f}")
    return lines


def car_table(scenario, trajectories, steps: dict[int, int], verification: dict[str, Any] | None) -> list[str]:
    from cr_opt.verify import fmt_small

    per_car = (verification or {}).get("details", {}).get("per_car", {})
    lines = [f"  {'car':>3} {'arrival':<7} {'steps':>5} {'horizon':>9} {'clear. static':>13} {'drift':>8}  goal"]
    for v in scenario.vehicles:
        tr = trajectories.get(v.id)
        pc = per_car.get(str(v.id), {})
        hz = f"{tr.end_time:7.2f} s" if tr is not None else "      n/a"
        cl = pc.get("min_clearance_static")
        dr = pc.get("max_drift")
        goal = "ok" if pc.get("goal_ok") else ("n/a" if not pc else "NOT REACHED")
        cl_s = "n/a" if cl is None else f"{cl:.4f} m"
        dr_s = "n/a" if dr is None else fmt_small(dr)
        lines.append(f"  {v.id:>3} {v.on_arrival:<7} {steps.get(v.id, 0):>5} {hz:>9} {cl_s:>13} {dr_s:>8}  {goal}")
    return lines


def summary_lines(result, files: list[Path], warnings: list[str]) -> list[str]:
    """The one-screen summary of a solve: status, cars, stages, verification, files."""
    from cr_opt.verify import summary_lines as verification_lines

    sc = result.scenario
    steps = {i: result.strategies.horizon(i) for i in result.strategies.states}
    out = [f"== cr-opt: {sc.name}, {sc.n_vehicles} car(s), strategies from "
           f"{result.strategies.source.get('kind', '?')} ==",
           f"status   {result.status}   (final trajectories from stage {result.stage or 'n/a'})",
           f"Ts       {f'{result.Ts:.4f} s' if result.Ts else 'n/a'}"
           f"{'' if not result.step_times else ' (the longest step)'}   wall time {result.wall_seconds:.2f} s",
           *([] if not result.step_times else
             ["steps    " + " ".join(f"{x:.2f}" for x in result.step_times)
              + f" s, {sum(result.step_times):.1f} s in all"]),
           "cars", *car_table(sc, result.trajectories, steps, result.verification),
           "stages", *stage_table([s.to_dict() for s in result.stages])]
    failed = [s for s in result.stages if not s.success]
    if failed:
        out.append("not converged: " + "; ".join(
            f"{s.name}{'' if s.vehicle is None else f' car {s.vehicle}'} ({s.status})" for s in failed[:6])
            + (f"; ... {len(failed) - 6} more" if len(failed) > 6 else ""))
    for p in result.problems:
        out.append(f"problem: car {p.get('car')}, step {p.get('step')}: {p.get('reason')}")
    if result.verification is not None:
        out += verification_lines(result.verification)
    else:
        out.append("verification: nothing to verify (no trajectories)")
    out += [f"warning: {w}" for w in warnings]
    out.append("wrote    " + "\n         ".join(str(f) for f in files))
    return out


# ------------------------------------------------------------------------------------------------------
# verify, plot
# ------------------------------------------------------------------------------------------------------
def _load(path: str):
    from cr_opt.trajectories import TrajectoriesError, load_trajectories

    try:
        return load_trajectories(path)
    except FileNotFoundError as e:
        raise UsageError(f"{e} (fix: give the trajectories.json written by cr-opt solve)") from None
    except TrajectoriesError as e:
        raise UsageError(str(e)) from None


def _hold_text(hold) -> str:
    return "per sample" if hold is None else "per finite element" if isinstance(hold, list) else f"per {hold:.4f} s"


def cmd_verify(args: argparse.Namespace) -> int:
    from cr_opt.trajectories import write_trajectories
    from cr_opt.verify import summary_lines

    tr = _load(args.trajectories)
    d_min = args.d_min if args.d_min is not None else float((tr.config or {}).get("d_min", 0.05))
    hold = tr.input_hold.get("period")
    if hold is None and tr.input_hold.get("starts") is not None:
        hold = tr.input_hold["starts"]
    if args.hold_period is not None:
        if args.hold_period == "sample":
            hold = None
        else:
            try:
                hold = float(args.hold_period)
                if not hold > 0:
                    raise ValueError
            except ValueError:
                raise UsageError(f"--hold-period {args.hold_period!r}: expected seconds > 0 or 'sample'") from None
    from cr_opt.solve import verification

    rep = verification(tr.scenario, tr.vehicles, d_min, min(tr.step_times) if tr.step_times else tr.Ts, hold)
    if rep is None:
        print(f"{args.trajectories}: status {tr.status}, no trajectories to verify")
        return EXIT_FAIL
    if args.json:
        print(json.dumps(rep, indent=1))
    else:
        print(f"{args.trajectories}: {tr.scenario.name}, status {tr.status}, Ts "
              f"{'n/a' if tr.Ts is None else f'{tr.Ts:.4f} s'}, dt {tr.dt} s, inputs held "
              f"{_hold_text(hold)}")
        steps = {int(v["id"]): len(v["states"]) - 1 for v in (tr.strategies or {}).get("vehicles", [])
                 if isinstance(v, dict) and isinstance(v.get("states"), list) and "id" in v}
        for line in car_table(tr.scenario, tr.vehicles, steps, rep):
            print(line)
        for line in summary_lines(rep):
            print(line)
    if args.write:
        d = json.loads(Path(args.trajectories).read_text())
        d["verification"] = rep
        write_trajectories(args.trajectories, d)
    return EXIT_OK if rep["passed"] else EXIT_FAIL


def cmd_plot(args: argparse.Namespace) -> int:
    from cr_opt.plots import plot_data

    tr = _load(args.trajectories)
    if not tr.vehicles:
        raise UsageError(f"{args.trajectories}: vehicles: no trajectories to draw")
    out = Path(args.out) if args.out else Path(args.trajectories).parent
    cars = _pick_cars(args.car, sorted(tr.vehicles))
    d_min = float((tr.config or {}).get("d_min", 0.05))
    files, warnings = write_figures(plot_data(tr), out, cars, gif=not args.no_gif, d_min=d_min)
    for w in warnings:
        print(f"warning: {w}")
    print("wrote " + ", ".join(str(f) for f in files))
    return EXIT_FAIL if warnings else EXIT_OK


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return {"solve": cmd_solve, "verify": cmd_verify, "plot": cmd_plot}[args.command](args)
    except UsageError as e:
        _err(str(e))
        return EXIT_USAGE
    except BrokenPipeError:  # e.g. `cr-opt verify f.json | head`
        sys.stderr.close()
        return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
