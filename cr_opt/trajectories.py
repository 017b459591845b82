"""The trajectories file, format ``cr-trajectories/1`` (``shared/formats.md``): write, read, validate.

Keys fixed by the format: ``format``, ``scenario``, ``status`` ("solved", or "failed:<stage>",
"timeout:<stage>", "interrupted:<stage>": the stage that failed, or that the time limit or a signal stopped), ``Ts``,
``dt``, ``vehicles`` ([{id, t, x, y, psi, v, delta, a, omega}], rear-axle pose, every car on the common
resample step ``dt`` from t = 0; only the last step, which ends at the car's horizon, may be shorter),
``stages`` (one record per solve) and ``verification``. This writer adds:

* ``strategies`` - the ``cr-strategies/1`` dict the trajectories were solved from;
* ``config`` - the optimisation options used (``OptConfig.to_dict()``);
* ``input_hold`` - how the input arrays are to be read between samples: ``{"period": h}`` when the inputs
  are constant on intervals of h seconds from t = 0 (the NLP's finite elements); ``{"period": null,
  "starts": [0, t1, ...]}`` when those intervals differ in length (one step time per grid step); else
  ``{"period": null}`` (each sample holds until the next);
* ``step_times`` - with one step time per grid step (``OptConfig.step_time: per_step``), each grid step's
  duration in seconds, the same for every car; ``Ts`` is then the longest of them (else null);
* ``progressive`` - per intermediate stage, per car, the trajectory it reached (for the figures), with
  the same arrays rounded to 1e-4;
* ``created`` - UTC time and the writer.

Every output is written atomically; a reader validates everything and names the file, the field and
the fix in its error.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cr_opt.atomic import atomic_write_json
from cr_opt.errors import InputError
from cr_opt.result import SIGNALS, CarTrajectory, OptResult
from cr_opt.scenario import Scenario, ScenarioError, scenario_from_dict

FORMAT = "cr-trajectories/1"
ARRAYS = ("t",) + SIGNALS
REQUIRED = ("format", "scenario", "status", "Ts", "dt", "vehicles", "stages", "verification")


class TrajectoriesError(InputError):
    """A trajectories file is invalid. The message names the file, the field and the fix."""


@dataclass
class Trajectories:
    """A loaded ``cr-trajectories/1`` file."""

    scenario: Scenario
    status: str
    Ts: float | None
    dt: float
    vehicles: dict[int, CarTrajectory]
    stages: list[dict[str, Any]]
    verification: dict[str, Any] | None
    strategies: dict[str, Any] | None = None
    config: dict[str, Any] | None = None
    input_hold: dict[str, Any] = field(default_factory=lambda: {"period": None})
    step_times: list[float] | None = None
    progressive: dict[str, dict[int, CarTrajectory]] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)
    source: str = "<dict>"

    @property
    def solved(self) -> bool:
        return self.status == "solved"


# ------------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------------
STOP_KINDS = ("failed", "timeout", "interrupted")  # <kind>:<stage> statuses of a solve that did not finish


def _clean(x: Any) -> Any:
    """JSON-safe: numpy scalars to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def _traj_dict(tr: CarTrajectory, decimals: int | None = None) -> dict[str, Any]:
    d: dict[str, Any] = {"id": int(tr.id)}
    for k in ARRAYS:
        arr = np.asarray(getattr(tr, k), float)
        d[k] = (np.round(arr, decimals) if decimals is not None and k != "t" else arr).tolist()
    return d


def result_to_dict(result: OptResult, *, config: dict[str, Any] | None = None,
                   input_period: float | None = None, verification: dict[str, Any] | None = None,
                   include_progressive: bool = True, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The ``cr-trajectories/1`` dict of an :class:`OptResult` (``extra``: more top-level fields)."""
    ver = verification if verification is not None else result.verification
    d: dict[str, Any] = {
        "format": FORMAT,
        "scenario": result.scenario.to_dict(),
        "status": result.status,
        "Ts": None if result.Ts is None else float(result.Ts),
        "dt": float(result.dt),
        "vehicles": [_traj_dict(result.trajectories[v.id]) for v in result.scenario.vehicles
                     if v.id in result.trajectories],
        "stages": [s.to_dict() for s in result.stages],
        "verification": ver,
        "strategies": result.strategies.to_dict() if result.strategies is not None else None,
        "config": config,
        "input_hold": ({"period": input_period} if result.input_starts is None or input_period is not None
                       else {"period": None, "starts": list(result.input_starts)}),
        "step_times": None if result.step_times is None else [float(x) for x in result.step_times],
        "created": {"utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "by": "cr_opt"},
    }
    for k, v in (extra or {}).items():
        if k in REQUIRED:
            raise ValueError(f"extra field {k!r} would replace a {FORMAT} field")
        d[k] = v
    if include_progressive and result.progressive:
        d["progressive"] = {name: [_traj_dict(tr, 4) for _, tr in sorted(cars.items())]
                            for name, cars in result.progressive.items()}
    return _clean(d)


def write_trajectories(path: str | Path, data: OptResult | dict[str, Any], **kw: Any) -> Path:
    """Validate, then write atomically. ``data`` is an OptResult (``kw`` as for :func:`result_to_dict`)
    or an already built dict."""
    d = result_to_dict(data, **kw) if isinstance(data, OptResult) else _clean(data)
    validate_trajectories_dict(d, source=str(path))
    return atomic_write_json(path, d, indent=None)


# ------------------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------------------
def load_trajectories(path: str | Path) -> Trajectories:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"trajectories file {path} does not exist")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise TrajectoriesError(str(path), "<file>", f"not valid JSON: {e}",
                                "was the file written by cr-opt solve?") from e
    return validate_trajectories_dict(data, source=str(path))


def _number(source: str, fld: str, v: Any, allow_none: bool = False) -> float | None:
    if v is None and allow_none:
        return None
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v <= 0:
        raise TrajectoriesError(source, fld, f"expected a positive number, got {v!r}")
    return float(v)


def _car(source: str, fld: str, v: Any, dt: float, ids: set[int]) -> CarTrajectory:
    if not isinstance(v, dict):
        raise TrajectoriesError(source, fld, f"expected an object with id and {', '.join(ARRAYS)}")
    vid = v.get("id")
    if not isinstance(vid, int) or isinstance(vid, bool) or vid not in ids:
        raise TrajectoriesError(source, f"{fld}.id", f"{vid!r} is not a car of the scenario {sorted(ids)}",
                                "use the scenario's car ids")
    arrays = {}
    for k in ARRAYS:
        if k not in v:
            raise TrajectoriesError(source, f"{fld}.{k}", "missing", f"every car needs {list(ARRAYS)}")
        val = v[k]
        if not isinstance(val, list) or not all(isinstance(q, (int, float)) and not isinstance(q, bool)
                                                for q in val):
            raise TrajectoriesError(source, f"{fld}.{k}", "expected a list of numbers")
        arr = np.asarray(val, float)
        if not np.all(np.isfinite(arr)):
            raise TrajectoriesError(source, f"{fld}.{k}", "holds NaN or infinite values")
        arrays[k] = arr
    n = len(arrays["t"])
    if n < 1:
        raise TrajectoriesError(source, f"{fld}.t", "is empty", "every car needs at least one sample")
    for k in SIGNALS:
        if len(arrays[k]) != n:
            raise TrajectoriesError(source, f"{fld}.{k}", f"has {len(arrays[k])} samples but t has {n}",
                                    "give every array one value per time")
    t = arrays["t"]
    if abs(t[0]) > 1e-9:
        raise TrajectoriesError(source, f"{fld}.t", f"starts at {t[0]}, not 0", "times start at t = 0")
    if n > 1:
        # every step is dt, except that the last one may be shorter: it ends exactly at the horizon
        step = np.diff(t)
        tol = 1e-6 * max(1.0, dt)
        bad = np.abs(step - dt) > tol
        bad[-1] = not (0 < step[-1] <= dt + tol)
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            raise TrajectoriesError(source, f"{fld}.t[{k + 1}]", f"step {step[k]:.6g} s differs from dt = "
                                    f"{dt}", "every car's arrays share the resample step dt (only the "
                                    "last step, to the horizon, may be shorter)")
    return CarTrajectory(id=vid, **arrays)


def validate_trajectories_dict(data: Any, source: str = "<dict>") -> Trajectories:
    """Check a ``cr-trajectories/1`` dict and build a :class:`Trajectories`."""
    if not isinstance(data, dict):
        raise TrajectoriesError(source, "<file>", "expected a JSON object")
    fmt = data.get("format")
    if fmt != FORMAT:
        raise TrajectoriesError(source, "format", f"expected {FORMAT!r}, got {fmt!r}",
                                "is this a trajectories file from cr-opt solve?")
    for key in REQUIRED:
        if key not in data:
            raise TrajectoriesError(source, key, "missing", f"a {FORMAT} file has the keys {list(REQUIRED)}")
    try:
        scenario = scenario_from_dict(data["scenario"], source=f"{source}#scenario")
    except ScenarioError as e:
        raise TrajectoriesError(source, f"scenario.{e.field}", e.problem, e.fix) from e
    status = data["status"]
    kind, _, stage = status.partition(":") if isinstance(status, str) else ("", "", "")
    if not (status == "solved" or (kind in STOP_KINDS and stage)):
        raise TrajectoriesError(source, "status", "expected 'solved', 'failed:<stage>', 'timeout:<stage>' or "
                                f"'interrupted:<stage>', got {status!r}")
    Ts = _number(source, "Ts", data["Ts"], allow_none=status != "solved")
    dt = _number(source, "dt", data["dt"])
    assert dt is not None
    ids = {v.id for v in scenario.vehicles}
    if not isinstance(data["vehicles"], list):
        raise TrajectoriesError(source, "vehicles", "expected a list of cars")
    vehicles: dict[int, CarTrajectory] = {}
    for k, v in enumerate(data["vehicles"]):
        tr = _car(source, f"vehicles[{k}]", v, dt, ids)
        if tr.id in vehicles:
            raise TrajectoriesError(source, f"vehicles[{k}].id", f"duplicate car {tr.id}",
                                    "give each car once")
        vehicles[tr.id] = tr
    if status == "solved" and set(vehicles) != ids:
        raise TrajectoriesError(source, "vehicles", f"a solved file needs every car {sorted(ids)}, has "
                                f"{sorted(vehicles)}", "add the missing cars or set status failed:<stage>")
    stages = data["stages"]
    if not isinstance(stages, list):
        raise TrajectoriesError(source, "stages", "expected a list of stage records")
    for k, s in enumerate(stages):
        if (not isinstance(s, dict) or not isinstance(s.get("name"), str)
                or not isinstance(s.get("status"), str)):
            raise TrajectoriesError(source, f"stages[{k}]", "expected an object with name and status "
                                    "strings")
        for key in ("iterations", "seconds"):
            if key in s and (not isinstance(s[key], (int, float)) or isinstance(s[key], bool)):
                raise TrajectoriesError(source, f"stages[{k}].{key}", f"expected a number, got {s[key]!r}")
    ver = data["verification"]
    if ver is not None:
        if not isinstance(ver, dict):
            raise TrajectoriesError(source, "verification", "expected an object or null")
        for key in ("passed", "bounds_ok", "goals_ok"):
            if key not in ver or not isinstance(ver[key], bool):
                raise TrajectoriesError(source, f"verification.{key}", "expected true or false",
                                        "re-run `cr-opt verify` on this file")
    hold = data.get("input_hold") or {"period": None}
    if not isinstance(hold, dict) or "period" not in hold:
        raise TrajectoriesError(source, "input_hold", f"expected {{period: seconds or null}}, got {hold!r}")
    _number(source, "input_hold.period", hold["period"], allow_none=True)
    if hold.get("starts") is not None:
        st = hold["starts"]
        if (not isinstance(st, list) or not st or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                          for x in st)
                or abs(st[0]) > 1e-9 or any(b <= a for a, b in zip(st, st[1:]))):
            raise TrajectoriesError(source, "input_hold.starts", "expected start times increasing from 0",
                                    "write them as cr_opt does, or drop the key")
    steps = data.get("step_times")
    if steps is not None and (not isinstance(steps, list) or not steps or not all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 for x in steps)):
        raise TrajectoriesError(source, "step_times", f"expected a list of positive seconds or null, got {steps!r}")
    progressive: dict[str, dict[int, CarTrajectory]] = {}
    prog = data.get("progressive") or {}
    if not isinstance(prog, dict):
        raise TrajectoriesError(source, "progressive", "expected an object stage -> list of cars")
    for name, cars in prog.items():
        if not isinstance(cars, list):
            raise TrajectoriesError(source, f"progressive.{name}", "expected a list of cars")
        progressive[name] = {}
        for k, v in enumerate(cars):
            step = _infer_dt(v)
            tr = _car(source, f"progressive.{name}[{k}]", v, step, ids)
            progressive[name][tr.id] = tr
    known = set(REQUIRED) | {"strategies", "config", "input_hold", "step_times", "progressive"}
    return Trajectories(scenario=scenario, status=status, Ts=Ts, dt=dt, vehicles=vehicles, stages=stages,
                        verification=ver, strategies=data.get("strategies"), config=data.get("config"),
                        input_hold=dict(hold), step_times=None if steps is None else [float(x) for x in steps],
                        progressive=progressive,
                        extra={k: v for k, v in data.items() if k not in known}, source=source)


def _infer_dt(v: Any) -> float:
    """Progressive trajectories may have their own (uniform) step: take it from their first interval."""
    try:
        t = v["t"]
        return float(t[1] - t[0]) if len(t) > 1 and t[1] > t[0] else 1.0
    except (KeyError, TypeError, IndexError):
        return 1.0
