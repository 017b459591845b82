"""The cr-opt command: solve (against a stand-in solver and end to end), verify, plot, and the error cases."""

import dataclasses
import importlib.util
import json
import math
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import cr_opt.solve as real_solve
from cr_opt.cli import main
from cr_opt.plots import source_stage
from cr_opt.result import StageRecord
from cr_opt.scenario import Pose2
from cr_opt.strategies import Strategies, write_strategies
from cr_opt.synthetic import car, lane_scenario, make_result, straight_drive
from cr_opt.trajectories import load_trajectories

DATA = Path(__file__).parent / "data"
EAST = car(0, ((2, 1), (1, 1)), ((9, 1), (8, 1)))
WEST = car(1, ((11, 2), (12, 2)), ((4, 2), (5, 2)), on_arrival="stay")
TS = 1.25  # element length Ts / 5 = 0.25 s: the drives' input switches (2.0, 8.75, 10.75 s) lie on it


def lane_strategies():
    sc = lane_scenario([EAST, WEST])
    east = [Pose2((2 + k, 1), (1 + k, 1)) for k in range(8)]
    west = [Pose2((11 - k, 2), (12 - k, 2)) for k in range(8)]
    return Strategies(scenario=sc, states={0: east, 1: west}, arrived={0: True, 1: True},
                      source={"kind": "manual"})


def drives():
    return {0: straight_drive(0, (3.75, 3.75, 0.0), 17.5), 1: straight_drive(1, (31.25, 6.25, math.pi), 17.5)}


class FakeSolver:
    """Stands in for cr_opt.solve: returns a prepared OptResult and records what it was given."""

    def __init__(self, make):
        self.make, self.calls = make, []

    def solve(self, strategies, config, progress=None, budget=None):
        self.calls.append((strategies, config))
        if progress:
            progress("stage fake: ok")
        result = self.make(strategies)
        result.stage = result.stage or source_stage(result)
        return real_solve.finish(result, config)  # finished as the real solve finishes its results


@pytest.fixture
def strategies_file(tmp_path):
    return write_strategies(tmp_path / "strategies.json", lane_strategies())


def install(monkeypatch, make):
    fake = FakeSolver(make)
    mod = types.ModuleType("cr_opt.solve")
    mod.solve = fake.solve
    mod.verification = real_solve.verification
    monkeypatch.setitem(sys.modules, "cr_opt.solve", mod)
    return fake


def solved(strategies):
    trajs = drives()
    return make_result(strategies.scenario, trajs, Ts=TS, strategies=strategies,
                       progressive={"bezier": drives(), "guided": drives(), "obca": drives(), "joint": trajs})


def test_solve_writes_everything_and_passes(monkeypatch, strategies_file, tmp_path, capsys):
    fake = install(monkeypatch, solved)
    out = tmp_path / "out"
    rc = main(["solve", str(strategies_file), "-o", str(out), "--car", "all"])
    text = capsys.readouterr().out
    assert rc == 0, text
    names = {p.name for p in out.iterdir()}
    assert names == {"trajectories.json", "progressive_car0.png", "progressive_car1.png", "snapshots.png",
                     "profiles.png", "clearance.png", "animation.gif", "summary.txt"}
    for n in names - {"trajectories.json", "animation.gif", "summary.txt"}:
        with Image.open(out / n) as im:
            assert im.format == "PNG" and im.width > 600
    with Image.open(out / "animation.gif") as im:
        assert im.n_frames > 10 and im.width <= 600
    assert (out / "animation.gif").stat().st_size < 2_000_000
    tr = load_trajectories(out / "trajectories.json")
    assert tr.solved and tr.Ts == TS and set(tr.vehicles) == {0, 1}
    assert tr.verification["passed"] and tr.input_hold == {"period": TS / 5}
    assert tr.config["dt"] == 0.05 and tr.extra["source_stage"] == "joint"
    assert set(tr.progressive) == {"bezier", "guided", "obca", "joint"}
    # the summary: status, Ts, per-car horizon, stage table, verification
    assert "stage fake: ok" in text
    assert "status   solved" in text and "Ts       1.2500 s" in text
    assert "10.75 s" in text and "joint" in text and "Solve_Succeeded" in text
    assert "verification PASSED" in text and "vehicles 0.7000 m" in text
    assert len(fake.calls) == 1
    assert (out / "summary.txt").read_text().splitlines()[1].startswith("status   solved")


def test_config_composition(monkeypatch, strategies_file, tmp_path):
    fake = install(monkeypatch, solved)
    conf = tmp_path / "opt.yaml"
    conf.write_text("max_iter: 50\ncost: authors\ndt: 0.04\n")
    rc = main(["solve", str(strategies_file), "-o", str(tmp_path / "o"), "--config", str(conf), "--dt", "0.025",
               "--set", "pair_margin=null", "--set", "Ts_bounds=[0.5, 8]", "--no-figures", "--no-gif", "-q"])
    assert rc == 0
    cfg = fake.calls[0][1]
    assert (cfg.max_iter, cfg.cost, cfg.dt, cfg.pair_margin, cfg.Ts_bounds) == (50, "authors", 0.025, None,
                                                                                (0.5, 8.0))
    assert sorted(p.name for p in (tmp_path / "o").iterdir()) == ["summary.txt", "trajectories.json"]
    default = Path(__file__).parent.parent / "conf" / "opt" / "default.yaml"
    if default.exists():  # the project's own config file composes too
        assert main(["solve", str(strategies_file), "-o", str(tmp_path / "d"), "--config", str(default),
                     "--max-iter", "77", "--no-figures", "--no-gif", "-q"]) == 0
        assert fake.calls[-1][1].max_iter == 77 and fake.calls[-1][1].d_min == 0.05


def test_failed_solve_writes_what_exists_and_exits_1(monkeypatch, strategies_file, tmp_path, capsys):
    def failed(strategies):
        res = solved(strategies)
        res.status = "failed:obca"
        res.progressive.pop("joint")
        res.trajectories = res.progressive["guided"]
        res.stages = [StageRecord("bezier", "ok"), StageRecord("guided", "Solve_Succeeded", 20, 0.1, 3.0),
                      StageRecord("obca", "Infeasible_Problem_Detected", 300, 2.0, None, success=False)]
        return res

    install(monkeypatch, failed)
    out = tmp_path / "out"
    rc = main(["solve", str(strategies_file), "-o", str(out), "--no-gif", "-q"])
    cap = capsys.readouterr()
    assert rc == 1
    assert "failed:obca" in cap.err
    assert "not converged: obca (Infeasible_Problem_Detected)" in cap.out
    tr = load_trajectories(out / "trajectories.json")
    assert tr.status == "failed:obca" and tr.stages[-1]["status"] == "Infeasible_Problem_Detected"
    assert tr.extra["source_stage"] == "guided" and (out / "snapshots.png").exists()


def test_failed_solve_without_trajectories(monkeypatch, strategies_file, tmp_path, capsys):
    def nothing(strategies):
        res = make_result(strategies.scenario, {}, Ts=TS, strategies=strategies, status="failed:guided",
                          stages=[StageRecord("guided", "Restoration_Failed", 80, 1.0, success=False)])
        res.Ts = None
        return res

    install(monkeypatch, nothing)
    out = tmp_path / "out"
    assert main(["solve", str(strategies_file), "-o", str(out), "-q"]) == 1
    cap = capsys.readouterr()
    assert "failed:guided" in cap.err and "no trajectories" in cap.out
    tr = load_trajectories(out / "trajectories.json")
    assert tr.status == "failed:guided" and tr.vehicles == {} and tr.verification is None
    assert sorted(p.name for p in out.iterdir()) == ["summary.txt", "trajectories.json"]


def test_nonfinite_arrays_are_left_out_not_fatal(monkeypatch, strategies_file, tmp_path, capsys):
    def diverged(strategies):
        res = solved(strategies)
        t1 = res.trajectories[1]
        res.trajectories[1] = dataclasses.replace(t1, v=t1.v * float("nan"))
        res.progressive = {"guided": dict(res.trajectories)}
        return res

    install(monkeypatch, diverged)
    out = tmp_path / "out"
    assert main(["solve", str(strategies_file), "-o", str(out), "--no-gif", "-q"]) == 1
    cap = capsys.readouterr()
    assert "NaN/inf" in cap.out and "failed:nonfinite" in cap.err
    tr = load_trajectories(out / "trajectories.json")
    assert tr.status == "failed:nonfinite" and set(tr.vehicles) == {0} and set(tr.progressive["guided"]) == {0}


def test_solved_but_unverified_exits_1(monkeypatch, strategies_file, tmp_path, capsys):
    def collide(strategies):
        res = solved(strategies)
        t1 = res.trajectories[1]
        res.trajectories[1] = dataclasses.replace(t1, y=t1.y - 2.5)  # westbound in the eastbound lane
        return res

    install(monkeypatch, collide)
    rc = main(["solve", str(strategies_file), "-o", str(tmp_path / "o"), "--no-figures", "--no-gif", "-q"])
    cap = capsys.readouterr()
    assert rc == 1 and "do not pass verification" in cap.err
    assert "verification FAILED" in cap.out and "cars 0 and 1" in cap.out
    assert load_trajectories(tmp_path / "o" / "trajectories.json").verification["passed"] is False


def _one_line_error(capsys, rc, *needles):
    cap = capsys.readouterr()
    assert rc == 2
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cr-opt: error: "), cap.err
    assert "Traceback" not in cap.err
    for n in needles:
        assert n in lines[0]
    return lines[0]


def test_solver_errors(monkeypatch, strategies_file, tmp_path, capsys):
    def bad(_):
        raise ValueError("strategies.vehicles[id=1].states: car 1, step 3: not a grid move")

    install(monkeypatch, bad)
    rc = main(["solve", str(strategies_file), "-o", str(tmp_path / "o"), "-q"])
    _one_line_error(capsys, rc, "strategies.json", "car 1, step 3")

    def boom(_):
        raise RuntimeError("segfault-ish")

    install(monkeypatch, boom)
    rc = main(["solve", str(strategies_file), "-o", str(tmp_path / "o"), "-q"])
    cap = capsys.readouterr()
    assert rc == 1 and "internal error" in cap.err and "segfault-ish" in cap.err
    assert "RuntimeError" in (tmp_path / "o" / "error.log").read_text()


def test_input_errors_are_one_line_exit_2(monkeypatch, strategies_file, tmp_path, capsys):
    install(monkeypatch, solved)
    o = str(tmp_path / "o")
    rc = main(["solve", str(tmp_path / "missing.json"), "-o", o])
    _one_line_error(capsys, rc, "missing.json", "does not exist")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    _one_line_error(capsys, main(["solve", str(bad), "-o", o]), "bad.json", "not valid JSON")
    # a non-adjacent strategy: the file, the car and the step are named
    d = json.loads(strategies_file.read_text())
    d["vehicles"][1]["states"][3] = d["vehicles"][1]["states"][5]
    jump = tmp_path / "jump.json"
    jump.write_text(json.dumps(d))
    line = _one_line_error(capsys, main(["solve", str(jump), "-o", o]), "jump.json", "vehicles[1].states[3]",
                           "not a single grid move")
    assert line.startswith("cr-opt: error: car 1, step 3: ")
    s = str(strategies_file)
    _one_line_error(capsys, main(["solve", s, "-o", o, "--set", "bogus=1"]), "bogus", "unknown option")
    _one_line_error(capsys, main(["solve", s, "-o", o, "--set", "max_iter"]), "KEY=VALUE")
    _one_line_error(capsys, main(["solve", s, "-o", o, "--cost", "cheap"]), "cost", "paper")
    _one_line_error(capsys, main(["solve", s, "-o", o, "--config", "nope.yaml"]), "nope.yaml", "does not exist")
    y = tmp_path / "bad.yaml"
    y.write_text("max_iter: [1,\n")
    _one_line_error(capsys, main(["solve", s, "-o", o, "--config", str(y)]), "bad.yaml", "YAML")
    _one_line_error(capsys, main(["solve", s, "-o", o, "--car", "7"]), "--car 7")
    with pytest.raises(SystemExit) as e:
        main(["solve", s])
    _one_line_error(capsys, e.value.code, "-o/--out")
    with pytest.raises(SystemExit) as e:
        main(["solve", s, "-o", o, "--dt", "fast"])
    _one_line_error(capsys, e.value.code, "--dt")
    assert not (tmp_path / "o").exists()  # nothing was written for any of these


def test_verify_and_plot_commands(monkeypatch, strategies_file, tmp_path, capsys):
    install(monkeypatch, solved)
    out = tmp_path / "out"
    assert main(["solve", str(strategies_file), "-o", str(out), "--no-figures", "--no-gif", "-q"]) == 0
    capsys.readouterr()
    f = out / "trajectories.json"
    assert main(["verify", str(f)]) == 0
    text = capsys.readouterr().out
    assert "verification PASSED" in text and "inputs held per 0.2500 s" in text
    assert main(["verify", str(f), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["passed"] is True
    assert main(["verify", str(f), "--hold-period", "sample"]) == 0  # the drives switch on the sample grid
    assert "inputs held per sample" in capsys.readouterr().out
    assert main(["verify", str(f), "--hold-period", "0.3", "--json"]) == 1  # the wrong hold: drift
    assert json.loads(capsys.readouterr().out)["drift_ok"] is False
    _one_line_error(capsys, main(["verify", str(f), "--hold-period", "-1"]), "--hold-period")
    # plant a collision in the file: verify fails (exit 1), --write stores the failing report
    d = json.loads(f.read_text())
    d["vehicles"][0]["y"] = [y + 2.3 for y in d["vehicles"][0]["y"]]
    f.write_text(json.dumps(d))
    assert main(["verify", str(f), "--write"]) == 1
    assert "verification FAILED" in capsys.readouterr().out
    assert load_trajectories(f).verification["passed"] is False
    # a broken file: one line, exit 2
    d["vehicles"][0]["x"] = d["vehicles"][0]["x"][:-1]
    f.write_text(json.dumps(d))
    _one_line_error(capsys, main(["verify", str(f)]), "trajectories.json", "vehicles[0].x")
    _one_line_error(capsys, main(["verify", str(tmp_path / "none.json")]), "does not exist")
    # plot redraws the figures from a (good) file
    assert main(["solve", str(strategies_file), "-o", str(out), "--no-figures", "--no-gif", "-q"]) == 0
    assert main(["plot", str(f), "-o", str(tmp_path / "figs"), "--no-gif"]) == 0
    assert {p.name for p in (tmp_path / "figs").iterdir()} == {"progressive_car0.png", "snapshots.png",
                                                                "profiles.png", "clearance.png"}


def test_python_dash_m(monkeypatch, strategies_file, tmp_path):
    install(monkeypatch, solved)
    out = tmp_path / "out"
    assert main(["solve", str(strategies_file), "-o", str(out), "--no-figures", "--no-gif", "-q"]) == 0
    r = subprocess.run([sys.executable, "-m", "cr_opt", "verify", str(out / "trajectories.json")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "verification PASSED" in r.stdout
    r = subprocess.run([sys.executable, "-m", "cr_opt", "solve", str(tmp_path / "x.json"), "-o", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "x.json" in r.stderr


def _solver_available() -> bool:
    return importlib.util.find_spec("cr_opt.solve") is not None and importlib.util.find_spec("casadi") is not None


@pytest.mark.skipif(not _solver_available(), reason="the NLP side (cr_opt.solve) is not installed")
@pytest.mark.parametrize("name, figures", [("opt_2v_pass.json", True), ("opt_1v_backout.json", False)])
def test_end_to_end_fixture_solves_and_verifies(name, figures, tmp_path, capsys):
    path = DATA / name
    if not path.exists():
        pytest.skip(f"{path} not present")
    out = tmp_path / "out"
    rc = main(["solve", str(path), "-o", str(out), "--no-gif", "-q"] + ([] if figures else ["--no-figures"]))
    text = capsys.readouterr().out
    assert rc == 0, text
    tr = load_trajectories(out / "trajectories.json")
    v = tr.verification
    assert tr.solved and v["passed"], v["problems"]
    assert v["min_clearance_static"] >= 0.05 - 1e-3 and v["max_drift"] < 0.1
    assert (out / "snapshots.png").exists() is figures
    # the verifier catches faults planted in a real solution: a dynamics violation and a collision
    from cr_opt.verify import verify

    period = tr.input_hold["period"] if tr.input_hold["period"] is not None else tr.input_hold["starts"]
    assert tr.step_times and len(tr.step_times) == max(len(v["states"]) - 1 for v in tr.strategies["vehicles"])
    base = dict(tr.vehicles)
    car0 = base[0]
    faked = {**base, 0: dataclasses.replace(car0, a=car0.a + 0.2)}  # inputs that do not drive these states
    rep = verify(tr.scenario, faked, d_min=0.05, Ts=tr.Ts, hold_period=period)
    assert not rep["passed"] and not rep["drift_ok"] and rep["max_drift"] > 0.1
    obst = np.asarray(tr.scenario.obstacles[0])
    k = len(car0.t) // 2  # move car 0 onto the centre of obstacle 0 for its second half
    cx, cy = obst.mean(axis=0)
    x, y = car0.x.copy(), car0.y.copy()
    x[k:], y[k:] = cx, cy
    rep = verify(tr.scenario, {**base, 0: dataclasses.replace(car0, x=x, y=y)}, d_min=0.05, Ts=tr.Ts,
                 hold_period=period)
    assert not rep["passed"] and rep["min_clearance_static"] < 0
    assert rep["details"]["worst_static"]["vehicle"] == 0 and rep["details"]["worst_static"]["obstacle"] == 0


def test_the_io_side_never_imports_torch():
    code = ("import sys, cr_opt.cli, cr_opt.verify, cr_opt.trajectories, cr_opt.plots, cr_opt.animate, "
            "cr_opt.geometry; bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'cr_torchrl')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_the_output_folder_is_checked_before_any_work(monkeypatch, strategies_file, tmp_path, capsys):
    fake = install(monkeypatch, solved)
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    _one_line_error(capsys, main(["solve", str(strategies_file), "-o", str(blocker / "out"), "-q"]),
                    "a_file is a file")
    _one_line_error(capsys, main(["solve", str(strategies_file), "-o", str(blocker), "-q"]), "not a folder")
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    _one_line_error(capsys, main(["solve", str(strategies_file), "-o", str(busy), "-q"]),
                    "not an earlier cr-opt output", "--overwrite")
    assert fake.calls == []  # refused before the solve ran
    # --overwrite writes into it and leaves the user's file alone
    assert main(["solve", str(strategies_file), "-o", str(busy), "--overwrite", "--no-gif", "-q"]) == 0
    assert (busy / "notes.txt").read_text() == "mine" and (busy / "trajectories.json").exists()


def test_a_read_only_folder_is_refused_at_once(monkeypatch, strategies_file, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        probe = ro / "probe"
        try:
            probe.write_text("x")
            probe.unlink()
            pytest.skip("this user can write into a read-only folder (root)")
        except OSError:
            pass
        fake = install(monkeypatch, solved)
        _one_line_error(capsys, main(["solve", str(strategies_file), "-o", str(ro / "out"), "-q"]), "not writable")
        assert fake.calls == []
    finally:
        ro.chmod(0o700)


def test_an_earlier_output_is_reused_and_its_stale_files_removed(monkeypatch, strategies_file, tmp_path, capsys):
    install(monkeypatch, solved)
    out = tmp_path / "out"
    assert main(["solve", str(strategies_file), "-o", str(out), "--car", "all", "--no-gif", "-q"]) == 0
    assert (out / "progressive_car1.png").exists()
    (out / "keep.txt").write_text("not ours")
    assert main(["solve", str(strategies_file), "-o", str(out), "--no-figures", "--no-gif", "-q"]) == 0
    assert "removed" in capsys.readouterr().out
    # no stale figure beside the new trajectories; files that are not cr-opt outputs stay
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt", "summary.txt", "trajectories.json"]


ISOLATED = pytest.mark.parametrize("isolate", [[], ["--set", "isolate_above=0"]], ids=["in-process", "isolated"])


@pytest.mark.skipif(not _solver_available(), reason="the NLP side (cr_opt.solve) is not installed")
@ISOLATED
def test_a_solve_killed_at_its_time_limit_leaves_a_readable_file(tmp_path, isolate):
    out = tmp_path / "out"
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "cr_opt", "solve", str(DATA / "opt_2v_conflict.json"), "-o", str(out),
                        "--time-limit", "1.5", "--no-gif", *isolate], capture_output=True, text=True, timeout=120)
    wall = time.monotonic() - t0
    assert r.returncode == 1, r.stdout + r.stderr
    assert "time limit" in r.stderr and r.stderr.count("\n") == 1
    tr = load_trajectories(out / "trajectories.json")
    assert tr.status.startswith("timeout:") and tr.vehicles and tr.verification is not None
    assert (out / "snapshots.png").exists() and "status   timeout:" in (out / "summary.txt").read_text()
    # the solve stops at its limit: within an IPOPT iteration, and an isolated one at most KILL_GRACE later
    from cr_opt.stages.nlp import KILL_GRACE

    assert tr.extra["wall_seconds"] < 1.5 + 1.0 + (KILL_GRACE if isolate else 0.0)
    assert wall < 90  # the rest is start-up, verification and figures (slow on a loaded machine)


@pytest.mark.skipif(not _solver_available(), reason="the NLP side (cr_opt.solve) is not installed")
@ISOLATED
def test_sigint_stops_the_solve_and_writes_what_it_has(tmp_path, isolate):
    import signal

    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "cr_opt", "solve", str(DATA / "opt_2v_conflict.json"), "-o",
                          str(out), "--no-gif", "--no-figures", *isolate], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    for line in p.stdout:  # interrupt once the single-car stages run
        if "stage obca car 0" in line:
            p.send_signal(signal.SIGINT)
            break
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 1, stdout + stderr
    assert "Traceback" not in stderr and "interrupted" in stderr
    tr = load_trajectories(out / "trajectories.json")
    assert tr.status.startswith("interrupted:") and tr.vehicles
