"""Sweep summaries: one row per job of a ``cr-train -m`` sweep, as CSV, Markdown and a PNG.

The Hydra callback :class:`SweepSummary` (``hydra.callbacks.sweep_summary`` in ``conf/config.yaml``, on
by default) writes ``sweep_summary.csv``, ``sweep_summary.md`` and ``sweep_summary.png`` into the sweep
folder when the sweep ends, whatever the launcher (basic, joblib, submitit): the rows are read from the job
folders, not from the launcher. ``cr-sweep-report SWEEP_DIR`` rebuilds them for a finished or an
interrupted sweep.

Each row: the job number, its overrides, the status (solved, unsolved, interrupted, failed, no result,
not started), the frames and agent-steps of the first solve, the best makespan and its collisions, the
frames and agent-steps in all, the wall-clock, the run folder and the error of a failed job. The jobs a
sweep was to run come from its ``multirun.yaml`` (the sweep's own overrides, expanded as Hydra's basic
sweeper does), so a job that never started is a row too.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
import traceback
from pathlib import Path
from typing import Any

import yaml

from cr_opt.atomic import atomic_write, atomic_write_json, atomic_write_text

try:  # the callback base class; the report command works without a Hydra run
    from hydra.experimental.callback import Callback
except ImportError:  # pragma: no cover - hydra is a dependency
    Callback = object  # type: ignore[misc,assignment]

ERROR_FILE = "job_error.json"
COLUMNS = ["job", "overrides", "status", "first_solve_frames", "first_solve_agent_steps", "best_makespan",
           "lower_bound", "collisions", "arrived", "frames", "agent_steps", "wall_s", "run_dir", "error"]


def record_job_error(job_dir: str | Path, e: BaseException) -> Path:
    """The error of a failed job, in its folder: the summary's row reads it."""
    tb = "".join(traceback.format_exception(type(e), e, e.__traceback__))[-4000:]
    return atomic_write_json(Path(job_dir) / ERROR_FILE, {"error": f"{type(e).__name__}: {e}", "traceback": tb})


# ------------------------------------------------------------------------------------------------------
# reading a sweep folder
# ------------------------------------------------------------------------------------------------------
def expected_jobs(sweep_dir: Path) -> list[list[str]] | None:
    """The override lists of every job the sweep was to run (from ``multirun.yaml``), or None."""
    path = sweep_dir / "multirun.yaml"
    if not path.exists():
        return None
    try:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser

        task = (yaml.safe_load(path.read_text()) or {}).get("hydra", {}).get("overrides", {}).get("task", [])
        parsed = OverridesParser.create().parse_overrides(overrides=list(task))
        batches = BasicSweeper.split_arguments(parsed, max_batch_size=None)
        return [list(job) for batch in batches for job in batch]
    except Exception:  # noqa: BLE001 - a sweeper of another kind: rows from the job folders only
        return None


def job_dirs(sweep_dir: Path) -> dict[int, Path]:
    """Job number -> job folder, for every job that started (it has ``.hydra/hydra.yaml``)."""
    out: dict[int, Path] = {}
    for hy in sorted(sweep_dir.rglob(".hydra/hydra.yaml")):
        if ".submitit" in hy.parts:
            continue
        job = hy.parent.parent
        try:
            num = int(((yaml.safe_load(hy.read_text()) or {}).get("hydra", {}).get("job", {}) or {}).get("num"))
        except (TypeError, ValueError, yaml.YAMLError):
            try:
                num = int(job.name)
            except ValueError:
                continue
        out[num] = job
    return out


def _overrides_of(job: Path) -> list[str]:
    p = job / ".hydra" / "overrides.yaml"
    try:
        return [str(o) for o in (yaml.safe_load(p.read_text()) or [])]
    except (OSError, yaml.YAMLError):
        return []


def job_row(num: int, job: Path | None, overrides: list[str]) -> dict[str, Any]:
    """The summary row of one job, from what its folder holds."""
    row: dict[str, Any] = {c: None for c in COLUMNS}
    row.update(job=num, overrides=" ".join(overrides), run_dir=str(job) if job else None)
    if job is None:
        row["status"] = "not started"
        return row
    res_file, err_file = job / "result.json", job / ERROR_FILE
    if res_file.exists():
        try:
            res = json.loads(res_file.read_text())
        except (OSError, json.JSONDecodeError) as e:
            row.update(status="failed", error=f"unreadable result.json: {e}")
            return row
        best, first = res.get("best") or {}, res.get("first_solve") or {}
        status = ("interrupted" if res.get("stopped") == "interrupted" else
                  "solved" if res.get("solved") else "unsolved")
        row.update(status=status, first_solve_frames=first.get("frames"),
                   first_solve_agent_steps=first.get("agent_steps"),
                   best_makespan=res.get("best_makespan"), lower_bound=res.get("lower_bound"),
                   collisions=best.get("collisions"),
                   arrived=f"{best.get('arrived', 0)}/{res.get('n_cars', '?')}", frames=res.get("frames"),
                   agent_steps=res.get("agent_steps"), wall_s=round(float(res.get("wall_s", 0.0)), 1))
        return row
    if err_file.exists():
        try:
            err = json.loads(err_file.read_text()).get("error")
        except (OSError, json.JSONDecodeError):
            err = "unreadable job_error.json"
        row.update(status="failed", error=err)
        return row
    row["status"] = "no result (running, or killed)"
    return row


def collect_rows(sweep_dir: str | Path) -> list[dict[str, Any]]:
    """One row per job: every expected job, plus any job folder the expansion did not predict."""
    sweep_dir = Path(sweep_dir)
    found = job_dirs(sweep_dir)
    expected = expected_jobs(sweep_dir) or []
    nums = sorted(set(range(len(expected))) | set(found))
    return [job_row(n, found.get(n), _overrides_of(found[n]) if n in found else
                    (expected[n] if n < len(expected) else [])) for n in nums]


def swept_keys(rows: list[dict[str, Any]]) -> list[str]:
    """The override keys whose values differ between jobs, in the order they first appear."""
    values: dict[str, set[str]] = {}
    for r in rows:
        for o in (r["overrides"] or "").split():
            k, _, v = o.partition("=")
            values.setdefault(k.lstrip("+~"), set()).add(v)
    return [k for k, vs in values.items() if len(vs) > 1]


def _value(row: dict[str, Any], key: str) -> str | None:
    for o in (row["overrides"] or "").split():
        k, _, v = o.partition("=")
        if k.lstrip("+~") == key:
            return v
    return None


# ------------------------------------------------------------------------------------------------------
# writing the summary
# ------------------------------------------------------------------------------------------------------
def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, int) and not isinstance(v, bool):
        return f"{v:,}"
    return str(v)


def to_markdown(rows: list[dict[str, Any]], sweep_dir: Path) -> str:
    keys = swept_keys(rows)
    n_solved = sum(r["status"] == "solved" for r in rows)
    n_failed = sum(r["status"] == "failed" for r in rows)
    head = ["job", *keys, "status", "first-solve frames", "first-solve agent-steps", "best makespan",
            "lower bound", "collisions", "arrived", "frames", "wall-clock s", "run folder"]
    lines = [f"# Sweep summary: {sweep_dir}", "",
             f"{len(rows)} jobs: {n_solved} solved, {n_failed} failed. Best makespan = the best evaluated "
             "policy's (policy.pt); collisions and arrived are that evaluation's.", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        run = Path(r["run_dir"]).name if r["run_dir"] else "-"
        cells = [str(r["job"]), *[_value(r, k) or "-" for k in keys], r["status"],
                 _fmt(r["first_solve_frames"]), _fmt(r["first_solve_agent_steps"]), _fmt(r["best_makespan"]),
                 _fmt(r["lower_bound"]), _fmt(r["collisions"]), _fmt(r["arrived"]), _fmt(r["frames"]),
                 _fmt(r["wall_s"]), run]
        lines.append("| " + " | ".join(cells) + " |")
    errors = [r for r in rows if r["error"]]
    if errors:
        lines += ["", "Errors:", ""]
        for r in errors:
            swept = " ".join(f"{k}={_value(r, k)}" for k in keys if _value(r, k) is not None) or r["overrides"]
            lines.append(f"- job {r['job']} (`{swept}`): {r['error']}")
    if not keys and rows:
        lines += ["", f"Overrides of every job: `{rows[0]['overrides']}`"]
    return "\n".join(lines) + "\n"


def to_csv(rows: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: "" if r[k] is None else r[k] for k in COLUMNS})
    return buf.getvalue()


def _number(v: str | None) -> float | None:
    try:
        return float(v) if v is not None else None
    except ValueError:
        return None


def plot(rows: list[dict[str, Any]], path: Path) -> Path:
    """Best makespan (top) and frames to the first solve (bottom) against each swept parameter; unsolved
    jobs as red crosses on the top edge, failed and unfinished jobs left out (they are in the table)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    keys = swept_keys(rows) or ["job"]
    fig = Figure(figsize=(3.6 * len(keys) + 0.6, 5.4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(keys), squeeze=False)
    for j, key in enumerate(keys):
        vals = [str(r["job"]) if key == "job" else _value(r, key) for r in rows]
        nums = [_number(v) for v in vals]
        numeric = all(n is not None for n in nums)
        cats = sorted({v for v in vals if v is not None}, key=lambda v: (_number(v) is None, _number(v) or 0, v))
        xs = nums if numeric else [cats.index(v) if v in cats else None for v in vals]
        for i, (metric, label) in enumerate((("best_makespan", "best makespan"),
                                             ("first_solve_frames", "frames to first solve"))):
            ax = axes[i][j]
            ok = [(x, r[metric]) for x, r in zip(xs, rows) if x is not None and r[metric] is not None]
            if ok:
                ax.scatter([x for x, _ in ok], [y for _, y in ok], color="#ff7700", zorder=3)
            bad = [x for x, r in zip(xs, rows) if x is not None and r["status"] in ("unsolved", "interrupted")]
            if bad:
                ax.scatter(bad, [1.0] * len(bad), marker="x", color="#d00000", transform=ax.get_xaxis_transform(),
                           clip_on=False, zorder=4, label="not solved")
                ax.legend(fontsize=7, loc="lower right")
            if not numeric:
                ax.set_xticks(range(len(cats)), cats, fontsize=7, rotation=20)
            elif len(cats) <= 8:  # a sweep's few values: a tick at each
                ax.set_xticks([_number(c) for c in cats], cats, fontsize=7)
            ax.tick_params(labelsize=7)
            ax.set_xlabel(key, fontsize=8)
            ax.set_ylabel(label, fontsize=8)
            ax.grid(alpha=0.3)
    n_solved = sum(r["status"] == "solved" for r in rows)
    fig.suptitle(f"sweep: {len(rows)} jobs, {n_solved} solved", fontsize=9)
    fig.tight_layout()
    return atomic_write(path, lambda f: fig.savefig(f, format="png", dpi=130))


def write_summary(sweep_dir: str | Path, quiet: bool = False) -> list[Path]:
    """Write sweep_summary.csv / .md / .png into ``sweep_dir``; returns the paths."""
    sweep_dir = Path(sweep_dir)
    rows = collect_rows(sweep_dir)
    FAILED_JOBS[:] = [r["job"] for r in rows if r["status"] == "failed"]
    paths = [atomic_write_text(sweep_dir / "sweep_summary.csv", to_csv(rows)),
             atomic_write_text(sweep_dir / "sweep_summary.md", to_markdown(rows, sweep_dir))]
    try:
        paths.append(plot(rows, sweep_dir / "sweep_summary.png"))
    except Exception as e:  # noqa: BLE001 - the table matters more than the figure
        print(f"[cr-train] sweep summary: no figure ({type(e).__name__}: {e})", file=sys.stderr)
    if not quiet:
        n_solved = sum(r["status"] == "solved" for r in rows)
        n_failed = sum(r["status"] == "failed" for r in rows)
        print(f"[cr-train] sweep summary: {len(rows)} jobs, {n_solved} solved, {n_failed} failed -> "
              f"{sweep_dir / 'sweep_summary.md'} (.csv, .png)", flush=True)
    return paths


FAILED_JOBS: list[int] = []  # the failed jobs of the last summary written in this process (cr-train's exit code)


class SweepSummary(Callback):
    """Hydra callback: the sweep summary when a multirun ends (in the launching process)."""

    def on_multirun_end(self, config, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        if sweep_dir.exists():
            write_summary(sweep_dir)


# ------------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="cr-sweep-report", description="Rebuild sweep_summary.csv/.md/.png of a "
                                 "cr-train -m sweep folder (finished or interrupted) and print the table.")
    ap.add_argument("sweep_dir", help="the sweep folder (hydra.sweep.dir, e.g. multirun/2026-12-16/10-00-00)")
    args = ap.parse_args(argv)
    d = Path(args.sweep_dir)
    if not d.is_dir():
        print(f"cr-sweep-report: error: {d}: no such directory (fix: give the folder of a cr-train -m sweep)",
              file=sys.stderr)
        return 2
    if not (d / "multirun.yaml").exists() and not job_dirs(d):
        print(f"cr-sweep-report: error: {d}: not a sweep folder: no multirun.yaml and no job folders (fix: give "
              "the folder of a cr-train -m sweep, the one that holds multirun.yaml)", file=sys.stderr)
        return 2
    write_summary(d, quiet=True)
    print((d / "sweep_summary.md").read_text(), end="")
    print(f"wrote {d / 'sweep_summary.csv'}, {d / 'sweep_summary.md'}, {d / 'sweep_summary.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
