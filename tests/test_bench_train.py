"""scripts/bench_train.py --suite: which lots it trains on, and what its table and verdict say.

Training, the planner and cr-opt are replaced by stand-ins here (the real run is a benchmark of hours): what
is tested is the suite's own bookkeeping, i.e. lots without a plan skipped and named, ``--max-lots``, the
targets' verdict.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "bench_train.py"


@pytest.fixture()
def bench(monkeypatch):
    spec = importlib.util.spec_from_file_location("bench_train_under_test", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    trained: list[str] = []
    optima = {"parking_4v": 7, "lot_a": 10, "lot_b": None, "lot_c": 8, "lot_d": 9}
    makespans = {"parking_4v": 7, "lot_a": 12, "lot_c": 8, "lot_d": 9}

    def run_one(sc, seed, out, timeout, extra):
        name = Path(sc).stem
        trained.append(name)
        return {"scenario": name, "seed": seed, "wall_s": 300.0, "solved": True, "rules": "body",
                "first_s": 120.0, "first_frames": 50_000, "agent_steps": 123_456, "makespan": makespans[name],
                "greedy_s": 200.0, "greedy_frames": 80_000,
                "complete": True, "strategies": f"/x/{name}.json"}

    def optimum(sc, budget, rules):
        best = optima[Path(sc).stem]
        return best, ("optimal" if best is not None else "infeasible")

    monkeypatch.setattr(mod, "run_one", run_one)
    monkeypatch.setattr(mod, "optimum", optimum)
    monkeypatch.setattr(mod, "optimise", lambda *a: {"opt_status": "solved", "verified": True, "opt_s": 20.0})
    monkeypatch.setattr(mod, "load_scenario_cars", lambda sc: [0, 1, 2])
    return mod, trained


def _lots(tmp_path: Path) -> Path:
    folder = tmp_path / "lots"
    folder.mkdir()
    index = {"format": "cr-lots/1", "seed": 5,
             "lots": [{"file": f"{n}.yaml", "name": n} for n in ("lot_a", "lot_b", "lot_c", "lot_d")]}
    (folder / "index.json").write_text(json.dumps(index))
    return folder


def test_lots_without_a_plan_are_skipped_and_named(bench, tmp_path):
    mod, trained = bench
    table, ok = mod.run_suite(_lots(tmp_path), tmp_path / "out", 0, 60, 10, [], "parking_4v", [])
    assert trained == ["parking_4v", "lot_a", "lot_c", "lot_d"]  # lot_b has no plan: never trained
    assert "skipped (no plan): lot_b (infeasible)" in table
    assert "| lot_a | 3 | yes | 120 (50,000) | 300 |" in table and "| 1.20 |" in table
    assert table.splitlines()[3].endswith("| 20 | 200 (80,000) |")  # cr-opt s, then the first greedy solve
    assert "4/4 solved" in table and "mean makespan ratio 1.050 over 4 complete rollouts" in table
    assert ok  # mean ratio (1 + 1.2 + 1 + 1) / 4 <= 1.25, all verified, all within 15 min
    rows = json.loads((tmp_path / "out" / "suite.json").read_text())
    assert [r["scenario"] for r in rows] == trained  # written lot by lot


def test_max_lots_counts_kept_lots_besides_the_baseline(bench, tmp_path):
    mod, trained = bench
    mod.run_suite(_lots(tmp_path), tmp_path / "out", 0, 60, 10, [], "parking_4v", [], max_lots=2)
    assert trained == ["parking_4v", "lot_a", "lot_c"]


def test_the_verdict_fails_on_any_missed_target(bench):
    mod, _ = bench
    good = {"scenario": "x", "cars": 3, "solved": True, "wall_s": 300.0, "makespan": 8, "optimum": 8,
            "planner": "optimal", "complete": True, "verified": True}
    assert mod.suite_table([good], "h")[1]
    for bad in ({"wall_s": 901.0}, {"verified": False}, {"solved": False}, {"makespan": 13},
                {"complete": False}):
        table, ok = mod.suite_table([good, {**good, **bad}], "h")
        assert not ok, bad
    assert not mod.suite_table([], "h")[1]


def test_an_unsolved_lot_reads_as_such(bench):
    mod, _ = bench
    row = {"scenario": "x", "cars": 3, "solved": False, "wall_s": 870.0, "makespan": 13, "optimum": 10,
           "planner": "optimal", "complete": False, "verified": False}
    table, ok = mod.suite_table([row], "h")
    assert "| 13 (incomplete) |" in table  # the arrived cars' makespan, not a strategy's
    assert "every lot solved within 15 min: no" in table and not ok


def test_the_replay_column_does_not_read_as_a_solve_for_a_failed_rollout(bench):
    mod, _ = bench
    assert mod.replay_label("ok", True, 0) == "ok"
    assert mod.replay_label("ok", False, 0) == "ok (incomplete)"
    assert mod.replay_label("ok", True, 1) == "ok (1 collision)"
    assert mod.replay_label("FAIL", False, 0) == "FAIL"


def test_the_seeds_verdict_reads_the_strategies_and_names_what_is_missed(bench):
    mod, _ = bench
    row = {"seed": 0, "solved": True, "replay": "ok", "makespan": 7, "best_makespan": 9, "wall_s": 300.0}
    text, ok = mod.seeds_verdict([row, {**row, "seed": 1, "makespan": 9}])
    assert ok and ": met;" in text and "own greedy schedules: mean 9.00 (> 8)" in text
    for bad, why in (({"makespan": 11}, "mean makespan 9.00 > 8"), ({"wall_s": 361.0}, "seed(s) 1 over 6 min"),
                     ({"solved": False, "makespan": None}, "1/2 seeds solved"),
                     ({"replay": "FAIL"}, "fails the replay check")):
        text, ok = mod.seeds_verdict([row, {**row, "seed": 1, **bad}])
        assert not ok and why in text, (bad, text)
    assert not mod.seeds_verdict([])[1]
