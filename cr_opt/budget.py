"""The time budget of a solve, and its interruption by SIGINT / SIGTERM.

A signal sets the budget's flag; inside a solver call (:meth:`Budget.solver_call`: IPOPT, and the
modelling of the stages around it, which writes no files) the handler also raises, which CasADi turns into
an aborted IPOPT run (it checks Python's signals between iterations), so Ctrl-C stops a long joint solve at
once instead of after it converges. Outside a solver call the flag is only read between stages: a handler
never raises into code that is writing files. The deadline works the same way: :meth:`Budget.alarm` arms
SIGALRM for it (main thread; elsewhere IPOPT's ``max_wall_time``, set when each problem is built, is the
only limit), so a solve stops at its deadline within one IPOPT iteration, or, while a problem is being
built, at the next Python step of the build (a large joint problem took 16 s to build, and a solve waited
for it 13 s past its limit), or when CasADi's own part of it returns.
"""

from __future__ import annotations

import math
import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager


class SolverInterrupt(Exception):
    """Raised by the signal handler inside a solver call; CasADi aborts IPOPT on it."""


class Budget:
    """Wall-clock budget (``seconds`` None: no limit) and the interrupt flag of one solve."""

    def __init__(self, seconds: float | None = None, clock=time.monotonic):
        if seconds is not None and not (isinstance(seconds, (int, float)) and seconds > 0):
            raise ValueError(f"time limit: expected a positive number of seconds or None, got {seconds!r}")
        self._clock = clock
        self.start = clock()
        self.seconds = None if seconds is None else float(seconds)
        self.deadline = math.inf if seconds is None else self.start + float(seconds)
        self.interrupted: str | None = None  # the signal's name, once one arrived
        self._in_solver = False

    def now(self) -> float:
        """The budget's clock (monotonic seconds; the deadline is on it)."""
        return self._clock()

    def elapsed(self) -> float:
        return self._clock() - self.start

    def remaining(self) -> float:
        return self.deadline - self._clock()

    @property
    def reason(self) -> str | None:
        """Why the solve must stop now: ``interrupted``, ``timeout``, or None."""
        if self.interrupted:
            return "interrupted"
        if self.remaining() <= 0:
            return "timeout"
        return None

    def interrupt(self, why: str = "interrupt") -> None:
        self.interrupted = self.interrupted or why
        if self._in_solver:
            raise SolverInterrupt(why)

    @contextmanager
    def alarm(self) -> Iterator[None]:
        """SIGALRM at the deadline, which interrupts like a signal with the reason ``timeout``."""
        if not math.isfinite(self.deadline):
            yield
            return
        try:
            old = signal.signal(signal.SIGALRM, lambda _n, _f: self._timeout())
        except ValueError:  # not the main thread
            yield
            return
        signal.setitimer(signal.ITIMER_REAL, max(self.remaining(), 1e-3))
        try:
            yield
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)

    def _timeout(self) -> None:
        self.deadline = min(self.deadline, self._clock())  # reason is "timeout" from now on
        if self._in_solver:
            raise SolverInterrupt("timeout")

    @contextmanager
    def solver_call(self, raising: bool = True) -> Iterator[None]:
        """Inside, a stop raises SolverInterrupt (``raising`` False: it only sets the flag, for code that must
        finish what it does, such as waiting for a child's answer); nests."""
        old = self._in_solver
        self._in_solver = raising
        try:
            yield
        finally:
            self._in_solver = old


@contextmanager
def interrupt_on_signals(budget: Budget, signals=(signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """While inside, SIGINT and SIGTERM interrupt ``budget`` instead of killing the process (main thread
    only; elsewhere nothing is installed)."""
    old = {}
    try:
        for s in signals:
            old[s] = signal.signal(s, lambda num, _frame: budget.interrupt(signal.Signals(num).name))
    except ValueError:  # not the main thread: signals cannot be handled here
        pass
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)
