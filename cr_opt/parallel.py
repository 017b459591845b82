"""Tasks in forked worker processes, a few at a time, under a solve's budget.

A solve's independent pieces (the joint stage's static forms, raced: ``OptConfig.workers``) run in children
forked from the solve, so each starts from the solve's state as it is, and sends back a picklable answer.
At most ``workers`` run at once, in the order given. With ``accept``, the tasks are alternatives in order of
preference: the answer is the first task's (by position) that ``accept`` takes, and a task after an accepted
one is not started, or is killed, since the sequence would never have reached it. So the outcome is the one
of running them one after the other, sooner.

A child stops itself at the budget's deadline and on SIGINT / SIGTERM (its own handlers, as a solve in the
parent would); the parent forwards a signal it gets, and kills a child that has not answered
``KILL_GRACE`` s after a stop. No child outlives the call. Inside a worker, problems are never isolated in a
further child (``cr_opt.stages.nlp.in_worker``): the worker is that isolation.
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from cr_opt.budget import Budget, interrupt_on_signals
from cr_opt.stages import nlp as nlp_mod

KILL_GRACE = nlp_mod.KILL_GRACE  # s a child gets to answer after a stop before it is killed (as an isolated solve)


def cpus() -> int:
    """The CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def can_fork() -> bool:
    """Whether tasks can run in forked children here (POSIX, the main thread: signals are handled there)."""
    import threading

    return hasattr(os, "fork") and threading.current_thread() is threading.main_thread()


@dataclass
class Outcome:
    """A task's end: ``kind`` "ok" (``value`` its answer), "raised" (``value`` the exception), "killed" (no
    answer in time after the budget's stop, or not started after it) or "dropped" (stopped, or never started,
    because an earlier task was accepted)."""

    kind: str
    value: Any = None
    seconds: float = 0.0


_SEND: list[int | None] = [None]  # in a worker whose parent takes its messages: the pipe to the parent
_STOPS = {signal.SIGINT, signal.SIGTERM, signal.SIGALRM}


def _frame(kind: bytes, payload: bytes) -> bytes:
    return kind + struct.pack("<Q", len(payload)) + payload


def _send(data: bytes) -> None:
    """Write ``data`` whole to the parent: the stop signals wait meanwhile, so a handler that raises cannot
    leave half a frame in the pipe."""
    fd = _SEND[0]
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOPS)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def relayed(say: Callable[[str], None]) -> Callable[[str], None]:
    """``say``, which inside a worker hands each message to the parent's ``messages`` (see ``run_tasks``)
    instead, so progress from the workers reaches the parent's own printer or list."""

    def relay(msg: str) -> None:
        if _SEND[0] is None:
            say(msg)
        else:
            _send(_frame(b"M", str(msg).encode()))

    return relay


def _child(task: Callable[[], Any], budget: Budget, wfd: int, relay: bool) -> None:
    """Run ``task`` in this forked child and write its messages (with ``relay``) and its outcome to ``wfd``;
    never returns."""
    code = 1
    try:
        nlp_mod.in_worker(True)
        _SEND[0] = wfd if relay else None
        try:
            # as in the solve that forked it (whose loop here only sets the flag): a stop raises, in the modelling too
            with interrupt_on_signals(budget), budget.alarm(), budget.solver_call():
                out = ("ok", task())
        except BaseException as e:  # noqa: BLE001 - every failure goes back to the parent
            out = ("raised", e)
        for sig in _STOPS:  # the answer is written whole
            signal.signal(sig, signal.SIG_IGN)
        try:
            data = pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as e:  # noqa: BLE001 - an unpicklable answer is an error of its own
            data = pickle.dumps(("raised", RuntimeError(f"the worker's answer cannot be sent: {e}")))
        _SEND[0] = wfd
        _send(_frame(b"R", data))
        os.close(wfd)
        code = 0
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def run_tasks(tasks: list[Callable[[], Any]], workers: int, budget: Budget,
              accept: Callable[[Any], bool] | None = None,
              messages: Callable[[str], None] | None = None) -> list[Outcome]:
    """Run ``tasks`` in forked children, at most ``workers`` at once, started in order; one Outcome per task.
    With ``accept`` (see the module's text) the tasks after the first accepted one are dropped. With
    ``messages``, what a task says through a :func:`relayed` function is passed to it here, as it comes."""
    n = len(tasks)
    out: list[Outcome | None] = [None] * n
    running: dict[int, tuple[int, Any, bytearray, float]] = {}  # task -> (pid, pipe, unread bytes, start)
    answers: dict[int, bytes] = {}
    state = {"next": 0, "won": n, "stop_seen": None, "forwarded": False}  # the next task, the first accepted

    def start(k: int) -> None:
        sys.stdout.flush()
        sys.stderr.flush()
        rfd, wfd = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(rfd)
            _child(tasks[k], budget, wfd, messages is not None)
        os.close(wfd)
        running[k] = (pid, os.fdopen(rfd, "rb", buffering=0), bytearray(), time.monotonic())

    def end(k: int, kind: str | None = None) -> None:
        """Reap task k's child; with ``kind``, kill it first and record that outcome."""
        pid, pipe, _, t0 = running.pop(k)
        if kind is not None:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            out[k] = Outcome(kind, seconds=time.monotonic() - t0)
        pipe.close()
        os.waitpid(pid, 0)

    def receive(k: int) -> None:
        chunk = running[k][1].read(1 << 20)
        buf = running[k][2]
        buf += chunk
        while len(buf) >= 9:  # whole frames: a message, or the answer
            size = struct.unpack("<Q", buf[1:9])[0]
            if len(buf) < 9 + size:
                break
            kind, payload = bytes(buf[:1]), bytes(buf[9:9 + size])
            del buf[:9 + size]
            if kind == b"R":
                answers[k] = payload
            elif messages is not None:
                messages(payload.decode(errors="replace"))
        if chunk:
            return
        t0 = running[k][3]
        end(k)
        data = answers.pop(k, None)
        try:
            if data is None:
                raise EOFError("no answer")
            kind, value = pickle.loads(data)
        except Exception as e:  # noqa: BLE001 - the child died without a whole answer
            kind, value = "raised", RuntimeError(f"the worker's answer cannot be read ({type(e).__name__}: {e})"
                                                 if data is not None else "the worker process ended without an answer")
        out[k] = Outcome(kind, value, time.monotonic() - t0)
        if kind == "ok" and accept is not None and k < state["won"] and accept(value):
            state["won"] = k

    def loop() -> None:
        while True:
            won = state["won"]
            while state["next"] < won and len(running) < max(1, workers) and not budget.reason:
                start(state["next"])
                state["next"] += 1
            for k in [k for k in running if k > won]:  # an earlier task was accepted: this one cannot win
                end(k, "dropped")
            if won < n and all(out[k] is not None for k in range(won)):
                return  # the accepted task is the first that could be
            if not running:
                return
            now = time.monotonic()
            if budget.reason and state["stop_seen"] is None:
                state["stop_seen"] = now
            if budget.interrupted and not state["forwarded"]:  # a signal the parent got (a deadline each child
                state["forwarded"] = True  # sees for itself)
                for pid, *_ in running.values():
                    os.kill(pid, signal.SIGTERM)
            if state["stop_seen"] is not None and now - state["stop_seen"] > KILL_GRACE:
                for k in list(running):
                    end(k, "killed")
                return
            pipes = {running[k][1]: k for k in running}
            for pipe in select.select(list(pipes), [], [], 0.1)[0]:
                receive(pipes[pipe])

    try:
        with budget.solver_call(raising=False):  # a signal only sets the flag here; it is forwarded above
            loop()
    finally:
        for k in list(running):  # dropped, or an exception here (e.g. KeyboardInterrupt): no orphan left
            end(k, "dropped" if state["won"] < k else "killed")
    return [o if o is not None else Outcome("dropped" if state["won"] < k else "killed") for k, o in enumerate(out)]


__all__ = ["KILL_GRACE", "Outcome", "can_fork", "cpus", "relayed", "run_tasks"]
