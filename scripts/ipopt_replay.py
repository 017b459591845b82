"""Dump the IPOPT problems of one cr_opt stage, and re-solve a dump alone with other IPOPT options.

    python scripts/ipopt_replay.py dump STRATEGIES.json OUT_DIR [--stage joint] [--set KEY=VALUE ...]
    python scripts/ipopt_replay.py solve OUT_DIR/joint_0.pkl [--ipopt KEY=VALUE ...]

``dump`` runs ``cr_opt.solve`` (in-process, no time limit) and writes every problem of the stage as it is
handed to IPOPT: the problem as a serialised CasADi function x -> (f, g), the start point, the bounds, the
multipliers it starts from and the IPOPT options it was built with. ``solve`` re-solves one dump with those
options plus the overrides, with CasADi's own derivatives, and prints the status, iterations, MUMPS
factorisations, wall and system seconds (from IPOPT's timing statistics), objective and largest violation.
The figures of the README's solver practice (the MUMPS workspace, the mu floor) were measured this way.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import re
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from cr_opt.config import OptConfig
from cr_opt.stages import nlp as nlp_mod
from cr_opt.strategies import load_strategies

FORMAT = "cr-opt-ipopt-dump/1"


def dump(strategies_file: str, out: Path, stage: str, overrides: list[str]) -> list[Path]:
    """Solve and write each problem of ``stage`` to out/<stage>_<k>.pkl; returns the files written."""
    from cr_opt.solve import solve

    # one process: the hooks below see the problems built here, and number the dumps in order
    cfg = OptConfig.from_dict({**_pairs(overrides, "--set"), "isolate_above": None, "time_limit": None,
                               "workers": 1})
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    real_build, real_solve = nlp_mod.NLP.build, nlp_mod.Problem.solve

    def build(self, config, warm=False, slow=None):
        prob = real_build(self, config, warm, slow)
        if self.name == stage:
            x = ca.vertcat(*self._x)
            g = ca.vertcat(*self._g) if self._g else ca.SX(0, 1)
            opts = nlp_mod.solver_options(config, warm)
            prob._replay = {"fn": ca.Function("nlp", [x], [self.f, g]).serialize(), "options": opts}
        return prob

    def solve_and_dump(self):
        if getattr(self, "_replay", None) is not None:
            path = out / f"{stage}_{len(written)}.pkl"
            data = {"format": FORMAT, "stage": stage, "strategies": str(strategies_file), **self._replay,
                    "x0": self.x0, "lbx": self.lbx, "ubx": self.ubx, "lbg": self.lbg, "ubg": self.ubg,
                    "lam_x0": self.lam_x0, "lam_g0": self.lam_g0}
            tmp = path.with_suffix(".tmp")
            with open(tmp, "wb") as fh:
                pickle.dump(data, fh, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, path)
            written.append(path)
        sol = real_solve(self)
        if getattr(self, "_replay", None) is not None:
            print(f"  {path.name}: {self.size[0]} variables, {self.size[1]} constraints; in the solve "
                  f"{sol.status}, {sol.iterations} iterations, {sol.seconds:.1f} s", flush=True)
        return sol

    nlp_mod.NLP.build, nlp_mod.Problem.solve = build, solve_and_dump
    try:
        result = solve(load_strategies(strategies_file), cfg, progress=lambda _: None)
    finally:
        nlp_mod.NLP.build, nlp_mod.Problem.solve = real_build, real_solve
    print(f"solve: {result.status}; {len(written)} {stage} problem(s) in {out}")
    return written


def replay(path: str, overrides: dict) -> dict:
    """Re-solve one dump; returns the figures that ``solve`` prints."""
    with open(path, "rb") as fh:
        d = pickle.load(fh)
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise SystemExit(f"{path}: not a dump of this script (format {FORMAT}); write one with `dump`")
    fn = ca.Function.deserialize(d["fn"])
    x = ca.SX.sym("x", fn.size1_in(0))
    f, g = fn(x)
    fd, log = tempfile.mkstemp(suffix=".ipopt")
    os.close(fd)
    opts = {k: v for k, v in d["options"].items() if k != "ipopt.max_wall_time"}
    opts.update({"ipopt.print_level": 0, "print_time": False, "ipopt.output_file": log,
                 "ipopt.file_print_level": 7, "ipopt.print_timing_statistics": "yes"})
    opts.update({f"ipopt.{k}": v for k, v in overrides.items()})
    try:
        solver = ca.nlpsol("replay", "ipopt", {"x": x, "f": f, "g": g}, opts)
        t0 = time.perf_counter()
        r = solver(x0=d["x0"], lbx=d["lbx"], ubx=d["ubx"], lbg=d["lbg"], ubg=d["ubg"], lam_x0=d["lam_x0"],
                   lam_g0=d["lam_g0"])
        wall = time.perf_counter() - t0
        text = Path(log).read_text(errors="replace")
    finally:
        os.remove(log)
    stats = solver.stats()
    gv = np.asarray(r["g"]).ravel()
    viol = float(max(np.max(d["lbg"] - gv, initial=0.0), np.max(gv - d["ubg"], initial=0.0)))
    m = re.search(r"OverallAlgorithm\.*:\s*[\d.]+\s*\(sys:\s*([\d.]+)", text)
    return {"status": stats["return_status"], "iterations": int(stats["iter_count"]),
            "factorizations": text.count("Calling MUMPS-2"), "reallocations": text.count("requires more memory"),
            "wall_s": wall, "system_s": float(m.group(1)) if m else float("nan"), "objective": float(r["f"]),
            "violation": viol, "size": [int(x.numel()), int(gv.size)]}


def _pairs(items: list[str], flag: str) -> dict:
    """KEY=VALUE items, values read as YAML (numbers, null, lists)."""
    import yaml

    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            sys.exit(f"{flag} {item!r}: expected KEY=VALUE")
        out[key.strip()] = yaml.safe_load(raw) if raw.strip() else None
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("dump", help="solve and write each problem of a stage")
    a.add_argument("strategies")
    a.add_argument("out")
    a.add_argument("--stage", default="joint", help="the NLP name: joint, obca, guided, ... (default joint)")
    a.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="OptConfig override")
    b = sub.add_parser("solve", help="re-solve a dump alone")
    b.add_argument("dump")
    b.add_argument("--ipopt", action="append", default=[], metavar="KEY=VALUE",
                   help="IPOPT option, e.g. mumps_mem_percent=1000")
    args = ap.parse_args(argv)
    if args.cmd == "dump":
        dump(args.strategies, Path(args.out), args.stage, args.set)
        return
    over = _pairs(args.ipopt, "--ipopt")
    out = replay(args.dump, over)
    print(f"{Path(args.dump).name} {json.dumps(over)}: {out['status']}, {out['iterations']} iterations, "
          f"{out['factorizations']} factorisations ({out['reallocations']} reallocations), {out['wall_s']:.1f} s "
          f"wall, {out['system_s']:.1f} s system, objective {out['objective']:.4f}, violation {out['violation']:.1e}, "
          f"{out['size'][0]} variables x {out['size'][1]} constraints")


if __name__ == "__main__":
    main()
