"""``cr-pipeline``: the whole chain on one scenario, into one report folder.

    cr-pipeline                                   # train the DQN, roll out, optimise, verify, figures
    cr-pipeline strategy=planner                  # strategies from the grid planner instead
    cr-pipeline strategy=file path=strategies.json
    cr-pipeline checkpoint=outputs/.../final_policy.pt   # skip training
    cr-pipeline scenario=parking_2v
    cr-pipeline scenario=path/to/lot.yaml         # any scenario file

Each stage runs the project's own command (cr-train, cr-rollout, cr-plan, cr-opt, cr-figures) as a child
process in this Python, with its output streamed live and kept in ``<report>/logs/``. The report folder
is the Hydra run directory: ``strategies.json``, ``trajectories.json``, every figure, the GIF and
``summary.md``. A failing stage keeps everything made before it, and the summary says which stage failed
and why. The strategies pass the replay check (``cr-plan --check``) under the physical rules by default:
no handover, car bodies 0.3 m apart and 0.05 m clear of the obstacles (``check=[]`` for the plain rules).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import MISSING, OmegaConf

from cr_opt.atomic import atomic_write_text


@dataclass
class PipelineConfig:
    scenario: str = "parking_4v"  # a name under conf/scenario/ or a path to a scenario YAML file
    strategy: str = "dqn"  # dqn | planner | file
    path: str | None = None  # the strategies file, for strategy=file
    checkpoint: str | None = None  # a trained policy (or run dir): skip training
    train: list[str] = field(default_factory=list)  # extra cr-train overrides, e.g. ["collector.total_frames=1e5"]
    plan: list[str] = field(default_factory=lambda: ["--budget", "60"])  # extra cr-plan arguments
    # cr-plan --check options: the physical rules by default
    check: list[str] = field(default_factory=lambda: ["--no-handover", "--body-clearance", "0.3",
                                                      "--obstacle-clearance", "0.05"])
    opt: list[str] = field(default_factory=list)  # extra cr-opt solve arguments
    figures: bool = True
    seed: int = 0
    out: str = MISSING  # filled from the Hydra run directory
    scenario_name: str = "parking_4v"  # filled from the loaded scenario


cs = ConfigStore.instance()
cs.store(name="pipeline_schema", node=PipelineConfig)

STRATEGIES = ("dqn", "planner", "file")


class StageFailed(RuntimeError):
    def __init__(self, stage: str, why: str):
        self.stage, self.why = stage, why
        super().__init__(f"stage {stage} failed: {why}")


@dataclass
class Report:
    out: Path
    stages: list[dict[str, Any]] = field(default_factory=list)
    failed: StageFailed | None = None

    def run(self, stage: str, args: list[str], ok_codes: tuple[int, ...] = (0,)) -> int:
        """Run ``python -m <args>``, streaming its output to the terminal and to logs/<stage>.log."""
        log_dir = self.out / "logs"
        log_dir.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", *args]
        print(f"\n=== [{stage}] {' '.join(args)}", flush=True)
        t0 = time.perf_counter()
        with open(log_dir / f"{stage}.log", "w") as log:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1)
            tail: list[str] = []
            for line in proc.stdout:  # type: ignore[union-attr]
                sys.stdout.write(f"  [{stage}] {line}")
                sys.stdout.flush()
                log.write(line)
                tail = (tail + [line.rstrip()])[-5:]
            rc = proc.wait()
        seconds = time.perf_counter() - t0
        self.stages.append({"stage": stage, "command": " ".join(args), "exit": rc, "seconds": round(seconds, 1)})
        print(f"=== [{stage}] exit {rc} after {seconds:.1f} s", flush=True)
        if rc not in ok_codes:
            why = next((t for t in reversed(tail) if t.strip()), f"exit code {rc}")
            raise StageFailed(stage, f"{why} (exit {rc}; full log: logs/{stage}.log)")
        return rc


def find_policy(train_dir: Path) -> Path:
    """The final (or latest) policy written by cr-train under its run directory."""
    for name in ("final_policy.pt", "policy.pt"):
        hits = sorted(train_dir.rglob(name))
        if hits:
            return hits[-1]
    return train_dir  # cr-rollout also accepts a run directory


def make_strategies(cfg: PipelineConfig, rep: Report) -> Path:
    out = rep.out / "strategies.json"
    if cfg.strategy == "file":
        if not cfg.path:
            raise StageFailed("strategies", "strategy=file needs path=<strategies.json>")
        from cr_opt.strategies import load_strategies

        src = Path(hydra.utils.to_absolute_path(cfg.path))
        load_strategies(src)  # validates, with a clear error
        shutil.copyfile(src, out)
        rep.stages.append({"stage": "strategies", "command": f"copy {src}", "exit": 0, "seconds": 0.0})
    elif cfg.strategy == "planner":
        rep.run("plan", ["cr_torchrl.planner.cli", "--scenario", cfg.scenario, "-o", str(out),
                         "--png", str(rep.out / "fig7_steps.png"), *cfg.plan])
    else:
        policy = cfg.checkpoint and Path(hydra.utils.to_absolute_path(cfg.checkpoint))
        if not policy:
            train_dir = rep.out / "train"
            rep.run("train", ["cr_torchrl.train", f"scenario={hydra_quote(cfg.scenario)}", f"seed={cfg.seed}",
                              f"hydra.run.dir={hydra_quote(str(train_dir))}", *cfg.train])
            policy = find_policy(train_dir)
        rep.run("rollout", ["cr_torchrl.rollout", str(policy), "--scenario", cfg.scenario, "-o", str(out),
                            "--png", str(rep.out / "fig7_steps.png")])
    return out


def write_summary(cfg: PipelineConfig, rep: Report, wall: float) -> Path:
    out = rep.out
    lines = [f"# cr-pipeline report: {cfg.scenario_name}", ""]
    status = f"FAILED at stage `{rep.failed.stage}`: {rep.failed.why}" if rep.failed else "all stages passed"
    lines += [f"- status: **{status}**", f"- strategy source: `{cfg.strategy}`", f"- wall-clock: {wall:.0f} s",
              ""]
    sp = out / "strategies.json"
    if sp.exists():
        s = json.loads(sp.read_text())
        src = s.get("source", {})
        lines += ["## Strategies", "", f"- complete: {s.get('complete')}, makespan: {s.get('makespan')} grid steps,"
                  f" collisions: {s.get('collisions', 0)}", f"- source: `{json.dumps(src)}`", ""]
        lines += ["| car | on arrival | steps | arrived |", "|---|---|---|---|"]
        marks = {v["id"]: v.get("on_arrival", "leave") for v in s["scenario"]["vehicles"]}
        for v in s["vehicles"]:
            lines.append(f"| {v['id']} | {marks.get(v['id'])} | {len(v['states']) - 1} | {v['arrived']} |")
        lines.append("")
    tp = out / "trajectories.json"
    if tp.exists():
        t = json.loads(tp.read_text())
        ver = t.get("verification") or {}
        lines += ["## Trajectories", "", f"- status: `{t.get('status')}`, Ts = {t.get('Ts')} s per grid step, "
                  f"resampled every {t.get('dt')} s"]
        if ver:
            lines += [f"- verification passed: **{ver.get('passed')}** (min clearance to obstacles "
                      f"{ver.get('min_clearance_static')} m, between cars {ver.get('min_clearance_vehicles')} m, "
                      f"max drift {ver.get('max_drift')} m, bounds ok {ver.get('bounds_ok')}, goals ok "
                      f"{ver.get('goals_ok')})"]
        lines += ["", "| stage | car | status | iterations | seconds |", "|---|---|---|---|---|"]
        for st in t.get("stages", []):
            lines.append(f"| {st.get('name')} | {st.get('vehicle', '')} | {st.get('status')} | "
                         f"{st.get('iterations')} | {st.get('seconds', 0):.2f} |")
        lines.append("")
    figs = sorted(p for p in out.glob("*.png")) + sorted(out.glob("*.gif"))
    if figs:
        lines += ["## Figures", ""]
        lines += [f"![{p.stem}]({p.name})" for p in figs]
        lines.append("")
    lines += ["## Stages run", "", "| stage | exit | seconds | command |", "|---|---|---|---|"]
    lines += [f"| {s['stage']} | {s['exit']} | {s['seconds']} | `{s['command']}` |" for s in rep.stages]
    return atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")


def hydra_quote(value: str) -> str:
    """A Hydra override value that stays one value (quoted where it holds spaces, commas, '=' ...)."""
    if re.fullmatch(r"[A-Za-z0-9_./:+-]+", value):
        return value
    return "'" + value.replace("'", "\\'") + "'"


def run_pipeline(cfg: PipelineConfig) -> int:
    from cr_opt.scenario import ScenarioError, load_scenario

    if cfg.strategy not in STRATEGIES:
        print(f"cr-pipeline: error: strategy={cfg.strategy!r}; use one of {STRATEGIES}", file=sys.stderr)
        return 2
    try:  # the scenario first: a bad file is one line naming it, before any stage runs
        cfg.scenario_name = load_scenario(cfg.scenario).name
    except (ScenarioError, FileNotFoundError) as e:
        print(f"cr-pipeline: error: {e}", file=sys.stderr)
        return 2
    rep = Report(out=Path(cfg.out))
    rep.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    print(f"cr-pipeline: scenario {cfg.scenario_name}, strategy {cfg.strategy}; report in {rep.out}", flush=True)
    try:
        strategies = make_strategies(cfg, rep)
        rep.run("check", ["cr_torchrl.planner.cli", "--check", str(strategies), *cfg.check])
        # the report folder holds the strategies and logs too: cr-opt writes its files beside them
        rep.run("opt", ["cr_opt", "solve", str(strategies), "-o", str(rep.out), "--overwrite", *cfg.opt])
    except StageFailed as e:
        rep.failed = e
    except Exception as e:  # a bad file or option: report it as the failing stage, keep what exists
        rep.failed = StageFailed("setup", f"{type(e).__name__}: {e}")
    if cfg.figures:
        for fig in ("scenario", "grid", "observations"):
            try:
                rep.run(f"fig-{fig}", ["cr_torchrl.figures", fig, "--scenario", cfg.scenario, "-o", str(rep.out)])
            except StageFailed as e:
                print(f"cr-pipeline: warning: {e}", file=sys.stderr)
        if (rep.out / "train").exists():
            try:
                rep.run("fig-reward", ["cr_torchrl.figures", "reward", str(rep.out / "train"), "-o", str(rep.out)])
            except StageFailed as e:
                print(f"cr-pipeline: warning: {e}", file=sys.stderr)
    summary = write_summary(cfg, rep, time.perf_counter() - t0)
    print(f"\ncr-pipeline: {'FAILED at ' + rep.failed.stage if rep.failed else 'done'} in "
          f"{time.perf_counter() - t0:.0f} s; summary: {summary}", flush=True)
    if rep.failed:
        print(f"cr-pipeline: error: {rep.failed}", file=sys.stderr)
        return 1
    return 0


# absolute: cr-pipeline runs from any directory; conf/pipeline, not conf/, so that scenario= is a plain value
CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf" / "pipeline")
_exit_code = 0  # hydra.main drops the task's return value: keep the exit code here


@hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")
def _app(cfg) -> None:
    global _exit_code
    hc = HydraConfig.get()
    cfg.out = hc.runtime.output_dir
    if Path(str(cfg.scenario)).suffix in (".yaml", ".yml"):
        cfg.scenario = hydra.utils.to_absolute_path(str(cfg.scenario))
    _exit_code = run_pipeline(PipelineConfig(**OmegaConf.to_container(cfg, resolve=True)))


def main() -> None:
    _app()
    sys.exit(_exit_code)


if __name__ == "__main__":
    main()
