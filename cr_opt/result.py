"""What the optimisation hands to verification, plotting and the file writer.

The NLP side (stages, collocation) fills these; the I/O side (trajectories file, verify, plots, CLI) only
reads them. Keep both sides to this interface.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cr_opt.scenario import Scenario
from cr_opt.strategies import Strategies

SIGNALS = ("x", "y", "psi", "v", "delta", "a", "omega")


@dataclass
class StageRecord:
    """One solve (or one analytic step) of the progressive pipeline."""

    name: str  # e.g. "bezier", "guided", "hobca_dual", "obca", "joint_dual", "joint"
    status: str  # IPOPT return status, or "ok" for analytic steps
    iterations: int = 0
    seconds: float = 0.0
    objective: float | None = None
    vehicle: int | None = None  # the car, for single-car stages; None for joint stages
    success: bool = True
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "vehicle": self.vehicle, "status": self.status, "success": self.success,
                "iterations": int(self.iterations), "seconds": float(self.seconds),
                "objective": None if self.objective is None else float(self.objective), **self.extra}


@dataclass
class CarTrajectory:
    """Samples of one car's trajectory on a common time grid starting at t = 0 (rear-axle pose)."""

    id: int
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    v: np.ndarray
    delta: np.ndarray
    a: np.ndarray
    omega: np.ndarray

    @property
    def end_time(self) -> float:
        return float(self.t[-1])

    def to_dict(self) -> dict[str, Any]:
        return {"id": self.id, "t": self.t.tolist(), **{k: getattr(self, k).tolist() for k in SIGNALS}}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CarTrajectory:
        return cls(id=int(d["id"]), t=np.asarray(d["t"], float),
                   **{k: np.asarray(d[k], float) for k in SIGNALS})


@dataclass
class OptResult:
    """The outcome of ``cr_opt.solve``: final trajectories plus every intermediate stage, for plots."""

    scenario: Scenario
    strategies: Strategies
    status: str  # "solved" or "failed:<stage>"
    Ts: float | None  # the shared sampling time of the last solved stage (one RL step lasts Ts seconds);
    # with one step time per grid step, the longest of them
    dt: float  # resample step of the arrays
    stages: list[StageRecord]
    trajectories: dict[int, CarTrajectory]  # the best trajectories reached, resampled at dt
    progressive: dict[str, dict[int, CarTrajectory]] = field(default_factory=dict)  # stage -> car -> traj
    verification: dict[str, Any] | None = None
    stage: str | None = None  # the stage the final trajectories come from
    input_period: float | None = None  # inputs are held constant per this many seconds (None: per sample)
    step_times: list[float] | None = None  # one duration per grid step (OptConfig.step_time "per_step")
    input_starts: list[float] | None = None  # with step_times: the start times of the held inputs' intervals
    warnings: list[str] = field(default_factory=list)
    problems: list[dict[str, Any]] = field(default_factory=list)  # named causes: {car, step, reason}
    wall_seconds: float = 0.0

    @property
    def solved(self) -> bool:
        return self.status == "solved"

    @property
    def verified(self) -> bool:
        return bool((self.verification or {}).get("passed", False))
