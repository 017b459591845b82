"""cr_opt.parallel: tasks in forked children, a few at a time, under a Budget.

Timing bounds are generous (a noisy 2-core machine); every test finishes in a few seconds.
"""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from cr_opt.budget import Budget, SolverInterrupt, interrupt_on_signals
from cr_opt.parallel import KILL_GRACE, Outcome, can_fork, cpus, run_tasks
from cr_opt.stages import nlp as nlp_mod

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="run_tasks forks")


# --- helpers -------------------------------------------------------------------------------------------------


def sleeper(seconds: float, value):
    def task():
        time.sleep(seconds)
        return value

    return task


def write_pid(path: Path) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(str(os.getpid()))
    tmp.replace(path)  # whole, so a reader never sees an empty file


def wait_for(path: Path, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > end:
            raise AssertionError(f"{path} never appeared")
        time.sleep(0.005)


def long_sleeper(pid_file: Path, seconds: float = 30.0, step: float = 0.05):
    """Writes its pid, then sleeps ``seconds`` in short steps (a plain task: no solver call)."""

    def task():
        write_pid(pid_file)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            time.sleep(step)
        return "finished"

    return task


def assert_gone(pid_file: Path) -> None:
    pid = int(pid_file.read_text())
    assert pid != os.getpid()
    with pytest.raises(ProcessLookupError):  # killed and reaped (waitpid): no process, not even a zombie
        os.kill(pid, 0)


def first_accepted(outcomes: list[Outcome], accept) -> int | None:
    """The answer as the callers read it: the first task by position that is ok and accepted."""
    for k, o in enumerate(outcomes):
        if o.kind == "ok" and accept(o.value):
            return k
    return None


# --- cpus / can_fork -----------------------------------------------------------------------------------------


def test_cpus_is_a_positive_int():
    n = cpus()
    assert isinstance(n, int) and not isinstance(n, bool)
    assert n >= 1
    if hasattr(os, "sched_getaffinity"):
        assert n == len(os.sched_getaffinity(0))


def test_can_fork_only_in_the_main_thread():
    assert can_fork() is True
    seen = []
    t = threading.Thread(target=lambda: seen.append(can_fork()))
    t.start()
    t.join()
    assert seen == [False]


# --- map semantics -------------------------------------------------------------------------------------------


def test_empty_task_list():
    assert run_tasks([], 3, Budget()) == []


def test_values_in_task_order_even_when_later_tasks_finish_first():
    tasks = [sleeper(0.4, "a"), sleeper(0.2, "b"), sleeper(0.0, "c")]
    out = run_tasks(tasks, 3, Budget())
    assert [o.kind for o in out] == ["ok", "ok", "ok"]
    assert [o.value for o in out] == ["a", "b", "c"]
    # each task's own time, not the call's
    assert out[0].seconds >= 0.35
    assert out[2].seconds < out[0].seconds


def test_values_are_any_picklable_object_and_each_task_runs_its_own_callable():
    tasks = [lambda i=i: {"i": i, "sq": [i * i] * 3, "pid": os.getpid()} for i in range(5)]
    out = run_tasks(tasks, 2, Budget())
    assert [o.kind for o in out] == ["ok"] * 5
    assert [o.value["i"] for o in out] == list(range(5))
    assert [o.value["sq"] for o in out] == [[i * i] * 3 for i in range(5)]
    pids = {o.value["pid"] for o in out}
    assert os.getpid() not in pids  # run in children
    assert len(pids) == 5  # one child per task


def test_a_large_answer_comes_back_whole():
    big = bytes(range(256)) * (3 * 4096 + 7)  # ~3 MB: several pipe buffers and several reads
    out = run_tasks([lambda: big, lambda: "small"], 2, Budget())
    assert out[0].kind == "ok" and out[0].value == big
    assert out[1].value == "small"


def test_children_start_from_the_parent_state_and_cannot_change_it():
    state = {"x": 41}

    def task():
        state["x"] += 1  # in the child's copy
        return state["x"], nlp_mod.in_worker()

    assert nlp_mod.in_worker() is False
    out = run_tasks([task, task], 1, Budget())
    assert [o.value for o in out] == [(42, True), (42, True)]  # each child forked from the unchanged parent
    assert state == {"x": 41}
    assert nlp_mod.in_worker() is False  # only the children are workers


def test_a_raising_task_is_reported_and_the_others_still_run():
    def bad():
        raise ValueError("bad input 17")

    out = run_tasks([sleeper(0.05, 1), bad, sleeper(0.0, 3)], 2, Budget())
    assert [o.kind for o in out] == ["ok", "raised", "ok"]
    assert out[0].value == 1 and out[2].value == 3
    assert isinstance(out[1].value, ValueError)
    assert str(out[1].value) == "bad input 17"


def test_system_exit_in_a_task_is_raised_not_fatal():
    def leave():
        raise SystemExit(5)

    out = run_tasks([leave, sleeper(0.0, "next")], 1, Budget())
    assert out[0].kind == "raised" and isinstance(out[0].value, SystemExit)
    assert out[1].kind == "ok" and out[1].value == "next"


def test_an_unpicklable_answer_is_a_runtime_error_not_a_hang():
    t0 = time.monotonic()
    out = run_tasks([lambda: (lambda: 1), sleeper(0.0, "fine")], 2, Budget())
    assert time.monotonic() - t0 < 5
    assert out[0].kind == "raised"
    assert isinstance(out[0].value, RuntimeError)
    assert "cannot be sent" in str(out[0].value)
    assert out[1].kind == "ok" and out[1].value == "fine"


def test_a_child_that_dies_without_an_answer_is_a_runtime_error():
    out = run_tasks([lambda: os._exit(3), sleeper(0.0, "fine")], 1, Budget())
    assert out[0].kind == "raised" and isinstance(out[0].value, RuntimeError)
    assert out[1].kind == "ok" and out[1].value == "fine"


# --- parallelism ---------------------------------------------------------------------------------------------


def test_two_workers_run_side_by_side():
    t0 = time.monotonic()
    out = run_tasks([sleeper(0.5, k) for k in range(3)], 2, Budget())
    wall = time.monotonic() - t0
    assert [o.value for o in out] == [0, 1, 2]
    assert wall >= 0.95  # 3 tasks on 2 workers: two rounds
    assert wall < 1.3, wall  # well below the 1.5 s of one after the other


def test_one_worker_runs_them_one_after_the_other():
    t0 = time.monotonic()
    out = run_tasks([sleeper(0.5, k) for k in range(3)], 1, Budget())
    wall = time.monotonic() - t0
    assert [o.value for o in out] == [0, 1, 2]
    assert wall >= 1.5, wall


@pytest.mark.parametrize("workers", [0, -3])
def test_fewer_than_one_worker_means_one(workers):
    t0 = time.monotonic()
    out = run_tasks([sleeper(0.2, k) for k in range(2)], workers, Budget())
    assert [o.value for o in out] == [0, 1]
    assert time.monotonic() - t0 >= 0.4


def test_at_most_workers_at_once_started_in_order():
    def task():
        t = time.monotonic()  # CLOCK_MONOTONIC: one clock for all processes
        time.sleep(0.15)
        return t, time.monotonic()

    out = run_tasks([task] * 6, 2, Budget())
    spans = [o.value for o in out]
    for k, (s, _) in enumerate(spans):
        # started in the order given: when task k runs, k tasks were started before it and at most one of
        # them still runs (a child's own clock reading can lag its fork a little, so no strict sort)
        assert sum(1 for _, e2 in spans if e2 <= s) >= k - 1
        assert all(s <= s2 + 0.1 for s2, _ in spans[k + 1:])
    for s, _ in spans:  # at no start are more than 2 running
        assert sum(1 for s2, e2 in spans if s2 <= s < e2) <= 2
    assert max(sum(1 for s2, e2 in spans if s2 <= s < e2) for s, _ in spans) == 2  # and it does run 2


# --- accept --------------------------------------------------------------------------------------------------


def test_accept_waits_for_an_earlier_rejected_task_and_does_not_start_later_ones(tmp_path):
    marker = tmp_path / "task2_started"

    def task2():
        marker.write_text("x")
        return "t2"

    def accept(v):
        return v != "slow-no"

    t0 = time.monotonic()
    out = run_tasks([sleeper(0.6, "slow-no"), sleeper(0.0, "fast-yes"), task2], 2, Budget(), accept=accept)
    wall = time.monotonic() - t0
    assert [o.kind for o in out] == ["ok", "ok", "dropped"]
    assert out[0].value == "slow-no" and out[1].value == "fast-yes"
    assert out[2].value is None
    assert out[2].seconds == 0.0  # never started (a started, then stopped task has its time)
    assert wall >= 0.55  # it waited for task 0, though task 1 was accepted long before
    assert not marker.exists()  # task 2 was never started
    assert first_accepted(out, accept) == 1


def test_accept_prefers_the_earlier_task_and_drops_a_running_later_one(tmp_path):
    pid_file = tmp_path / "task2.pid"
    calls = []

    def accept(v):
        calls.append(v)
        return True

    def task1():
        wait_for(pid_file)  # task 2 is surely running when task 1 is accepted
        return "t1"

    def task0():
        # task 2 is killed as soon as task 1 is accepted, while this one still runs: see it go
        wait_for(pid_file)
        pid = int(pid_file.read_text())
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                time.sleep(0.3)  # and finish well after task 1
                return "t0: task 2 was gone"
            time.sleep(0.01)
        return "t0: task 2 still ran"

    t0 = time.monotonic()
    out = run_tasks([task0, task1, long_sleeper(pid_file)], 3, Budget(), accept=accept)
    wall = time.monotonic() - t0
    assert wall < 5, wall  # not the 30 s of task 2
    assert wall >= 0.25  # task 0 was waited for
    assert [o.kind for o in out] == ["ok", "ok", "dropped"]
    assert out[0].value == "t0: task 2 was gone"
    assert out[1].value == "t1"  # still reported
    assert out[2].seconds > 0  # it was started, then stopped
    assert first_accepted(out, accept) == 0
    assert calls[0] == "t1" and calls[1].startswith("t0")  # accept runs in the parent, as answers come
    assert "finished" not in calls
    assert_gone(pid_file)


def test_accept_after_a_raising_earlier_task():
    def bad():
        time.sleep(0.2)
        raise KeyError("k")

    out = run_tasks([bad, sleeper(0.0, 5), sleeper(0.3, 6)], 2, Budget(), accept=lambda v: v == 5)
    assert [o.kind for o in out] == ["raised", "ok", "dropped"]
    assert isinstance(out[0].value, KeyError)
    assert out[1].value == 5


def test_nothing_accepted_is_plain_map():
    out = run_tasks([sleeper(0.1, k) for k in range(4)], 2, Budget(), accept=lambda v: False)
    assert [o.kind for o in out] == ["ok"] * 4
    assert [o.value for o in out] == [0, 1, 2, 3]


def test_first_task_accepted_with_one_worker_starts_no_other(tmp_path):
    marker = tmp_path / "later"

    def later():
        marker.write_text("x")
        return 2

    t0 = time.monotonic()
    out = run_tasks([sleeper(0.0, 1), later, later], 1, Budget(), accept=lambda v: v == 1)
    assert time.monotonic() - t0 < 3
    assert [o.kind for o in out] == ["ok", "dropped", "dropped"]
    assert [o.seconds for o in out[1:]] == [0.0, 0.0]  # never started
    assert not marker.exists()


def test_an_error_in_accept_leaves_no_child(tmp_path):
    pid_file = tmp_path / "task1.pid"

    def task0():
        wait_for(pid_file)
        return "x"

    def accept(v):
        raise ZeroDivisionError("accept failed")

    t0 = time.monotonic()
    with pytest.raises(ZeroDivisionError, match="accept failed"):
        run_tasks([task0, long_sleeper(pid_file)], 2, Budget(), accept=accept)
    assert time.monotonic() - t0 < 5
    assert_gone(pid_file)


# --- budget --------------------------------------------------------------------------------------------------


def test_a_task_that_ignores_the_deadline_is_killed_after_the_grace(tmp_path):
    pid_file = tmp_path / "task.pid"
    t0 = time.monotonic()
    budget = Budget(0.5)
    out = run_tasks([long_sleeper(pid_file, seconds=20.0)], 1, budget)
    wall = time.monotonic() - t0
    assert out[0].kind in {"killed", "raised"}
    if out[0].kind == "raised":
        assert isinstance(out[0].value, SolverInterrupt)
    else:
        assert wall >= 0.5 + KILL_GRACE  # the grace was given
    assert wall < 0.5 + KILL_GRACE + 1.5, wall
    assert_gone(pid_file)


def test_the_deadline_interrupts_a_solver_call_in_the_child():
    budget = Budget(0.4)

    def solving():
        end = time.monotonic() + 20
        while time.monotonic() < end:
            with budget.solver_call():  # the child's own alarm raises in here
                time.sleep(0.02)
        return "finished"

    t0 = time.monotonic()
    out = run_tasks([solving, sleeper(0.0, "quick")], 2, budget)
    wall = time.monotonic() - t0
    assert out[0].kind == "raised"
    assert isinstance(out[0].value, SolverInterrupt)
    assert str(out[0].value) == "timeout"
    assert out[1].kind == "ok" and out[1].value == "quick"
    assert wall < 0.4 + 1.0, wall  # the child stopped itself: no wait for the kill


def test_a_signal_to_the_parent_is_forwarded_to_the_children():
    budget = Budget()

    def solving():
        end = time.monotonic() + 20
        while time.monotonic() < end:
            with budget.solver_call():
                time.sleep(0.02)
        return "finished"

    t0 = time.monotonic()
    with interrupt_on_signals(budget):
        timer = threading.Timer(0.3, os.kill, (os.getpid(), signal.SIGINT))
        timer.start()
        try:
            out = run_tasks([solving, solving], 2, budget)
        finally:
            timer.join()
    wall = time.monotonic() - t0
    assert budget.interrupted == "SIGINT"
    assert [o.kind for o in out] == ["raised", "raised"]
    for o in out:  # the parent sent SIGTERM, which each child's own handler turned into a stop
        assert isinstance(o.value, SolverInterrupt)
        assert str(o.value) == "SIGTERM"
    assert wall < 0.3 + KILL_GRACE, wall  # answered, not killed


def test_no_task_starts_after_the_budget_stops(tmp_path):
    """With one worker, a task that outlasts the deadline leaves the ones after it unstarted: they come back
    "killed" (the stop), not "dropped" (an accepted task), and none of them ran."""
    marker = tmp_path / "ran"

    def quick():
        marker.write_text("ran")
        return 1

    out = run_tasks([sleeper(0.6, 0), quick, quick], 1, Budget(0.3))
    assert [o.kind for o in out[1:]] == ["killed", "killed"]
    assert not marker.exists()


class Strict(Exception):
    def __init__(self, a, b):  # pickles, but cannot be rebuilt from its args in the parent
        super().__init__(f"{a}{b}")


def test_an_answer_that_cannot_be_read_says_so():
    def task():
        raise Strict(1, 2)

    (o,) = run_tasks([task], 1, Budget(None))
    assert o.kind == "raised" and isinstance(o.value, RuntimeError)
    assert "cannot be read" in str(o.value)
