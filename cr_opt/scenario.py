"""The scenario model: grid map, cars, and the continuous data, defined once.

This module has no torch import: both `cr_torchrl` (the grid world) and `cr_opt` (the trajectory
optimisation) load scenarios through it. Cells are ``(x, y)``: x is the column from the left and y the row
from the bottom. Cell ``(x, y)`` covers ``[x L, (x+1) L] x [y L, (y+1) L]`` metres.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cr_opt.errors import InputError

WALL = "#"
FREE = "."
MAP_CHARS = {WALL, FREE}
ON_ARRIVAL = ("leave", "stay")

Cell = tuple[int, int]

# The scenarios shipped with the project live in conf/scenario/ at the repository root.
SCENARIO_DIR = Path(__file__).resolve().parent.parent / "conf" / "scenario"


class ScenarioError(InputError):
    """A scenario file or dict is invalid. The message names the source, the field and the fix."""


@dataclass(frozen=True)
class VehicleParams:
    """Body and limits of a car. Pose = rear-axle point; body spans [-rear_overhang, length-rear_overhang]."""

    length: float = 3.9
    width: float = 1.8
    wheelbase: float = 2.5
    rear_overhang: float = 0.6
    v: tuple[float, float] = (-2.5, 2.5)
    delta: tuple[float, float] = (-0.85, 0.85)
    a: tuple[float, float] = (-1.5, 1.5)
    omega: tuple[float, float] = (-1.0, 1.0)

    @property
    def front_overhang(self) -> float:
        return self.length - self.wheelbase - self.rear_overhang

    def body_box(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the body in the rear-axle frame."""
        return (-self.rear_overhang, self.length - self.rear_overhang, -self.width / 2, self.width / 2)


@dataclass(frozen=True)
class Pose2:
    """A car's grid configuration: the cells of its front and back."""

    front: Cell
    back: Cell

    @property
    def heading_index(self) -> int:
        """Heading in multiples of pi/4 (0 = +x, counter-clockwise), from back to front."""
        dx, dy = self.front[0] - self.back[0], self.front[1] - self.back[1]
        return int(round(math.atan2(dy, dx) / (math.pi / 4))) % 8


@dataclass(frozen=True)
class Vehicle:
    id: int
    start: Pose2
    goal: Pose2
    on_arrival: str = "leave"

    @property
    def stays(self) -> bool:
        """Whether the car remains on its goal after it arrives (``stay``) rather than leaving the map."""
        return self.on_arrival == "stay"

    def present_until(self, own_end: float, last_end: float) -> float:
        """Until when the car is on the map (:func:`present_until`)."""
        return present_until(self.on_arrival, own_end, last_end)


def present_until(on_arrival: str, own_end: float, last_end: float) -> float:
    """THE stay/leave presence rule, written once: until when a car is on the map, given the end of its own
    horizon and the end of the longest horizon (times, grid steps or elements alike). A ``leave`` car is
    gone after its own end; a ``stay`` car stands on its goal until the last horizon ends."""
    if on_arrival not in ON_ARRIVAL:
        raise ValueError(f"unknown on_arrival {on_arrival!r}: use one of {ON_ARRIVAL}")
    return max(own_end, last_end) if on_arrival == "stay" else own_end


@dataclass(frozen=True)
class Scenario:
    """A fully resolved scenario: every optional field holds its value."""

    name: str
    cell_size: float
    map: tuple[str, ...]
    vehicles: tuple[Vehicle, ...]
    obstacles: tuple[tuple[tuple[float, float], ...], ...]
    bounds: dict[str, tuple[float, float]]
    vehicle: VehicleParams = field(default_factory=VehicleParams)
    source: str = "<dict>"

    # -- grid geometry ---------------------------------------------------------------------------------
    @property
    def width(self) -> int:
        return len(self.map[0])

    @property
    def height(self) -> int:
        return len(self.map)

    @property
    def n_vehicles(self) -> int:
        return len(self.vehicles)

    def car(self, vid: int) -> Vehicle:
        """The car with id ``vid``. (``Scenario.vehicle`` is the body and limits, shared by all cars.)"""
        for v in self.vehicles:
            if v.id == vid:
                return v
        raise KeyError(f"scenario {self.name}: no car with id {vid!r} (its cars are "
                       f"{[v.id for v in self.vehicles]})")

    def present_until(self, vid: int, ends: Mapping[int, float]) -> float:
        """Until when car ``vid`` is on the map, given the horizon end of every car in ``ends`` (car id ->
        time, or grid steps, or elements): :meth:`Vehicle.present_until` with the longest of ``ends``."""
        return self.car(vid).present_until(ends[vid], max(ends.values()))

    def present(self, vid: int, t: Any, ends: Mapping[int, float], tol: float = 1e-9) -> Any:
        """Whether car ``vid`` is on the map at time(s) ``t`` (a number or an array) under the stay/leave
        rule (:meth:`present_until`); a bool for a number, a bool array for an array."""
        on = np.asarray(t) <= self.present_until(vid, ends) + tol
        return bool(on) if on.ndim == 0 else on

    def is_wall(self, cell: Cell) -> bool:
        """True for wall cells and for cells off the map."""
        x, y = cell
        if not (0 <= x < self.width and 0 <= y < self.height):
            return True
        return self.map[self.height - 1 - y][x] == WALL

    def wall_grid(self) -> list[list[bool]]:
        """walls[x][y] for every cell on the map."""
        return [[self.is_wall((x, y)) for y in range(self.height)] for x in range(self.width)]

    def free_cells(self) -> list[Cell]:
        return [(x, y) for x in range(self.width) for y in range(self.height) if not self.is_wall((x, y))]

    def cell_center(self, cell: Cell) -> tuple[float, float]:
        L = self.cell_size
        return ((cell[0] + 0.5) * L, (cell[1] + 0.5) * L)

    def nominal_pose(self, state: Pose2) -> tuple[float, float, float]:
        """Rear-axle pose (x, y, psi) of a car standing in its two cells.

        The rear axle sits on the point where the cells meet, moved back by wheelbase/2 along the
        heading. For an axis-aligned car with wheelbase = cell size this is the centre of the back cell.
        """
        fx, fy = self.cell_center(state.front)
        bx, by = self.cell_center(state.back)
        psi = math.atan2(fy - by, fx - bx)
        mx, my = (fx + bx) / 2, (fy + by) / 2
        half = self.vehicle.wheelbase / 2
        return (mx - half * math.cos(psi), my - half * math.sin(psi), psi)

    def with_arrival(self, on_arrival: str | list[str] | None) -> Scenario:
        """A copy with every car's (or each car's) arrival mark overridden; None keeps the file's."""
        if on_arrival is None:
            return self
        marks = [on_arrival] * self.n_vehicles if isinstance(on_arrival, str) else list(on_arrival)
        if len(marks) != self.n_vehicles:
            raise ScenarioError(self.source, "on_arrival", f"{len(marks)} marks for {self.n_vehicles} cars",
                                "give one mark, or one per car")
        for k, m in enumerate(marks):
            if m not in ON_ARRIVAL:
                raise ScenarioError(self.source, f"on_arrival[{k}]", f"unknown mark {m!r}",
                                    f"use one of {ON_ARRIVAL}")
        cars = tuple(replace(v, on_arrival=m) for v, m in zip(self.vehicles, marks))
        _check_stay_goals(self.source, cars, field_of=lambda k: f"on_arrival[{k}]")
        return replace(self, vehicles=cars)

    def subset(self, n: int) -> Scenario:
        """The first n cars (the smaller parking scenarios are prefixes of the 4-car table)."""
        return replace(self, name=f"{self.name}[:{n}]", vehicles=self.vehicles[:n])

    # -- serialisation ---------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The fully resolved scenario, with the same keys as the YAML file."""
        return {
            "name": self.name,
            "cell_size": self.cell_size,
            "map": list(self.map),
            "vehicles": [
                {
                    "id": v.id,
                    "start": {"front": list(v.start.front), "back": list(v.start.back)},
                    "goal": {"front": list(v.goal.front), "back": list(v.goal.back)},
                    "on_arrival": v.on_arrival,
                }
                for v in self.vehicles
            ],
            "obstacles": [[list(p) for p in poly] for poly in self.obstacles],
            "bounds": {k: list(b) for k, b in self.bounds.items()},
            "vehicle": {k: (list(val) if isinstance(val, tuple) else val)
                        for k, val in asdict(self.vehicle).items()},
        }


# ------------------------------------------------------------------------------------------------------
# Loading and validation
# ------------------------------------------------------------------------------------------------------
def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A name under conf/scenario/ or a path to a YAML file."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.exists():
            raise FileNotFoundError(f"scenario file {p} does not exist")
        return p
    cand = SCENARIO_DIR / f"{name_or_path}.yaml"
    if cand.exists():
        return cand
    known = sorted(q.stem for q in SCENARIO_DIR.glob("*.yaml"))
    raise FileNotFoundError(f"unknown scenario {name_or_path!r}: not a file, and not one of {known} "
                            f"in {SCENARIO_DIR}")


def load_scenario(scenario: str | Path | dict | Scenario) -> Scenario:
    """Load and validate a scenario from a name, a YAML path, a dict, or pass a Scenario through."""
    if isinstance(scenario, Scenario):
        return scenario
    if isinstance(scenario, dict):
        return scenario_from_dict(scenario, source="<dict>")
    path = resolve_scenario_path(scenario)
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise ScenarioError(str(path), "<file>", f"not valid YAML: {e}", "fix the YAML syntax") from e
    return scenario_from_dict(data, source=str(path))


def _cell(source: str, fld: str, value: Any) -> Cell:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(c, int) and not isinstance(c, bool) for c in value)):
        raise ScenarioError(source, fld, f"expected a cell [x, y] of two integers, got {value!r}",
                            "write it as [x, y]")
    return (int(value[0]), int(value[1]))


def _pose(source: str, fld: str, value: Any) -> Pose2:
    if not isinstance(value, dict) or set(value) != {"front", "back"}:
        raise ScenarioError(source, fld, f"expected {{front: [x, y], back: [x, y]}}, got {value!r}",
                            "give exactly the keys front and back")
    return Pose2(_cell(source, f"{fld}.front", value["front"]), _cell(source, f"{fld}.back", value["back"]))


def _interval(source: str, fld: str, value: Any) -> tuple[float, float]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)):
        raise ScenarioError(source, fld, f"expected [low, high], got {value!r}", "write it as [low, high]")
    lo, hi = float(value[0]), float(value[1])
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ScenarioError(source, fld, f"expected finite numbers, got {list(value)!r}",
                            "give finite limits (NaN and infinity are not allowed)")
    if not lo < hi:
        raise ScenarioError(source, fld, f"low {lo} is not below high {hi}", "swap or widen the interval")
    return (lo, hi)


def _number(source: str, fld: str, value: Any, positive: bool = True) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise ScenarioError(source, fld, f"expected a number, got {value!r}")
    if positive and value <= 0:
        raise ScenarioError(source, fld, f"must be positive, got {value}")
    return float(value)


_TOP_KEYS = {"name", "cell_size", "map", "vehicles", "obstacles", "bounds", "vehicle"}
_VEHICLE_KEYS = {"id", "start", "goal", "on_arrival"}


def scenario_from_dict(data: Any, source: str = "<dict>") -> Scenario:
    """Validate a scenario dict (as in the YAML file) and fill every default."""
    if not isinstance(data, dict):
        raise ScenarioError(source, "<file>", f"expected a mapping at the top level, got {type(data).__name__}")
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ScenarioError(source, sorted(unknown)[0], "unknown field", f"known fields are {sorted(_TOP_KEYS)}")
    for req in ("map", "vehicles"):
        if req not in data:
            raise ScenarioError(source, req, "missing", "every scenario needs a map and its vehicles")

    name = str(data.get("name", Path(source).stem if source != "<dict>" else "scenario"))
    cell_size = _number(source, "cell_size", data.get("cell_size", 2.5))

    rows = data["map"]
    if not isinstance(rows, list) or not rows or not all(isinstance(r, str) for r in rows):
        raise ScenarioError(source, "map", "expected a non-empty list of text rows", 'e.g. - "#..#"')
    for k, row in enumerate(rows):
        if len(row) != len(rows[0]):
            raise ScenarioError(source, f"map[{k}]", f"row has {len(row)} characters but row 0 has "
                                f"{len(rows[0])}", "make every row the same length")
        bad = set(row) - MAP_CHARS
        if bad:
            col = min(row.index(c) for c in bad)
            raise ScenarioError(source, f"map[{k}]", f"unknown map character {row[col]!r} at column {col}",
                                "use '#' for walls and '.' for free cells")
    width, height = len(rows[0]), len(rows)

    def is_wall(c: Cell) -> bool:
        return not (0 <= c[0] < width and 0 <= c[1] < height) or rows[height - 1 - c[1]][c[0]] == WALL

    vspec = data["vehicles"]
    if not isinstance(vspec, list) or not vspec:
        raise ScenarioError(source, "vehicles", "expected a non-empty list of cars")
    cars: list[Vehicle] = []
    seen_ids: dict[int, int] = {}
    owner: dict[Cell, str] = {}
    for k, v in enumerate(vspec):
        fld = f"vehicles[{k}]"
        if not isinstance(v, dict):
            raise ScenarioError(source, fld, "expected a mapping with id, start and goal")
        unknown = set(v) - _VEHICLE_KEYS
        if unknown:
            raise ScenarioError(source, f"{fld}.{sorted(unknown)[0]}", "unknown field",
                                f"known fields are {sorted(_VEHICLE_KEYS)}")
        vid = v.get("id", k)
        if not isinstance(vid, int) or isinstance(vid, bool) or vid < 0:
            raise ScenarioError(source, f"{fld}.id", f"expected a non-negative integer, got {vid!r}")
        if vid in seen_ids:
            raise ScenarioError(source, f"{fld}.id", f"duplicate id {vid} (also vehicles[{seen_ids[vid]}])",
                                "give every car its own id")
        seen_ids[vid] = k
        for key in ("start", "goal"):
            if key not in v:
                raise ScenarioError(source, f"{fld}.{key}", "missing", "give {front: [x, y], back: [x, y]}")
        start = _pose(source, f"{fld}.start", v["start"])
        goal = _pose(source, f"{fld}.goal", v["goal"])
        for key, pose in (("start", start), ("goal", goal)):
            f, b = pose.front, pose.back
            if max(abs(f[0] - b[0]), abs(f[1] - b[1])) != 1:
                raise ScenarioError(source, f"{fld}.{key}", f"front {list(f)} and back {list(b)} are not "
                                    "8-neighbours", "the two cells of a car must touch by a side or a corner")
            for part, c in (("front", f), ("back", b)):
                if not (0 <= c[0] < width and 0 <= c[1] < height):
                    raise ScenarioError(source, f"{fld}.{key}.{part}", f"cell {list(c)} is off the "
                                        f"{width} x {height} map", "use x in [0, width), y in [0, height)")
                if is_wall(c):
                    raise ScenarioError(source, f"{fld}.{key}.{part}", f"cell {list(c)} is a wall",
                                        "put cars and goals on free '.' cells")
        for part, c in (("front", start.front), ("back", start.back)):
            if c in owner:
                raise ScenarioError(source, f"{fld}.start.{part}", f"cell {list(c)} is already taken by "
                                    f"{owner[c]}", "two cars cannot start on one cell")
            owner[c] = f"vehicles[{k}]"
        mark = v.get("on_arrival", "leave")
        if mark not in ON_ARRIVAL:
            raise ScenarioError(source, f"{fld}.on_arrival", f"unknown mark {mark!r}",
                                f"use one of {list(ON_ARRIVAL)}")
        cars.append(Vehicle(id=vid, start=start, goal=goal, on_arrival=mark))

    params = _vehicle_params(source, data.get("vehicle", {}))
    free = [(x, y) for x in range(width) for y in range(height) if not is_wall((x, y))]
    if "bounds" in data:
        b = data["bounds"]
        if not isinstance(b, dict) or set(b) != {"x", "y"}:
            raise ScenarioError(source, "bounds", f"expected {{x: [lo, hi], y: [lo, hi]}}, got {b!r}")
        bounds = {k: _interval(source, f"bounds.{k}", b[k]) for k in ("x", "y")}
    else:  # the bounding box of the free cells
        xs = [c[0] for c in free]
        ys = [c[1] for c in free]
        bounds = {"x": (min(xs) * cell_size, (max(xs) + 1) * cell_size),
                  "y": (min(ys) * cell_size, (max(ys) + 1) * cell_size)}
    if "obstacles" in data:
        obstacles = _obstacles(source, data["obstacles"])
    else:
        obstacles = obstacles_from_walls(rows, cell_size)
    _check_stay_goals(source, cars, field_of=lambda k: f"vehicles[{k}].goal")
    sc = Scenario(name=name, cell_size=cell_size, map=tuple(rows), vehicles=tuple(cars),
                  obstacles=obstacles, bounds=bounds, vehicle=params, source=source)
    _check_poses_in_bounds(sc, derived="bounds" not in data)
    return sc


def _check_stay_goals(source: str, cars, field_of) -> None:
    """Two ``stay`` cars cannot both end parked on one cell (no joint plan could exist)."""
    owner: dict[Cell, int] = {}
    for k, v in enumerate(cars):
        if not v.stays:
            continue
        for c in (v.goal.front, v.goal.back):
            if c in owner:
                j = owner[c]
                raise ScenarioError(source, field_of(k), f"cell {list(c)} is also the goal of vehicles[{j}] "
                                    f"(id {cars[j].id}), and both cars stay", "give cars that stay distinct "
                                    "goal cells, or mark one of them on_arrival: leave")
            owner[c] = k


def _check_poses_in_bounds(sc: Scenario, derived: bool, tol: float = 1e-9) -> None:
    """Every car's start and goal rear-axle point (Scenario.nominal_pose) must lie in the bounds box."""
    (x0, x1), (y0, y1) = sc.bounds["x"], sc.bounds["y"]
    for k, v in enumerate(sc.vehicles):
        for what, state in (("start", v.start), ("goal", v.goal)):
            x, y, _ = sc.nominal_pose(state)
            if not (x0 - tol <= x <= x1 + tol and y0 - tol <= y <= y1 + tol):
                fix = ("the vehicle's wheelbase puts the rear axle off the free cells; use a shorter wheelbase "
                       "or give bounds" if derived else
                       "widen bounds to hold every car's start and goal rear-axle point, or leave bounds out "
                       "(the free cells' box)")
                raise ScenarioError(sc.source, "bounds", f"the {what} rear-axle point ({x:.4g}, {y:.4g}) of "
                                    f"vehicles[{k}] (id {v.id}) lies outside x [{x0:g}, {x1:g}], "
                                    f"y [{y0:g}, {y1:g}]", fix)


def _vehicle_params(source: str, spec: Any) -> VehicleParams:
    if not isinstance(spec, dict):
        raise ScenarioError(source, "vehicle", f"expected a mapping, got {spec!r}")
    defaults = VehicleParams()
    known = set(asdict(defaults))
    unknown = set(spec) - known
    if unknown:
        raise ScenarioError(source, f"vehicle.{sorted(unknown)[0]}", "unknown field", f"known: {sorted(known)}")
    kw: dict[str, Any] = {}
    for k, val in spec.items():
        if isinstance(getattr(defaults, k), tuple):
            kw[k] = _interval(source, f"vehicle.{k}", val)
        else:
            kw[k] = _number(source, f"vehicle.{k}", val, positive=(k != "rear_overhang"))
    p = replace(defaults, **kw)
    if p.wheelbase + p.rear_overhang > p.length:
        raise ScenarioError(source, "vehicle", "wheelbase + rear_overhang exceeds the length",
                            "the front axle must lie inside the body")
    return p


def _obstacles(source: str, spec: Any) -> tuple[tuple[tuple[float, float], ...], ...]:
    if not isinstance(spec, list):
        raise ScenarioError(source, "obstacles", "expected a list of polygons")
    polys = []
    for k, poly in enumerate(spec):
        fld = f"obstacles[{k}]"
        if not isinstance(poly, list) or len(poly) < 3:
            raise ScenarioError(source, fld, "expected at least 3 vertices [x, y]")
        pts = []
        for j, p in enumerate(poly):
            if (not isinstance(p, (list, tuple)) or len(p) != 2
                    or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in p)):
                raise ScenarioError(source, f"{fld}[{j}]", f"expected a vertex [x, y], got {p!r}")
            if not all(math.isfinite(c) for c in p):
                raise ScenarioError(source, f"{fld}[{j}]", f"vertex {list(p)!r} is not finite",
                                    "give finite coordinates in metres (NaN and infinity are not allowed)")
            pts.append((float(p[0]), float(p[1])))
        if not _is_convex_ccw(pts):
            raise ScenarioError(source, fld, "polygon is not convex and counter-clockwise",
                                "list the vertices of a convex polygon counter-clockwise")
        polys.append(tuple(pts))
    return tuple(polys)


def _is_convex_ccw(pts: list[tuple[float, float]]) -> bool:
    n = len(pts)
    for i in range(n):
        (x0, y0), (x1, y1), (x2, y2) = pts[i], pts[(i + 1) % n], pts[(i + 2) % n]
        if (x1 - x0) * (y2 - y1) - (y1 - y0) * (x2 - x1) <= 1e-12:
            return False
    return True


def obstacles_from_walls(rows: list[str] | tuple[str, ...], cell_size: float):
    """Convex (rectangular) obstacles covering every wall cell that touches a free cell.

    Wall cells deep inside solid rock cannot be reached and are left out. The remaining cells are merged
    greedily: maximal runs along x, then runs of equal extent stacked along y.
    """
    height, width = len(rows), len(rows[0])

    def wall(x: int, y: int) -> bool:
        return not (0 <= x < width and 0 <= y < height) or rows[height - 1 - y][x] == WALL

    def relevant(x: int, y: int) -> bool:
        return wall(x, y) and any(not wall(x + dx, y + dy) for dx in (-1, 0, 1) for dy in (-1, 0, 1))

    runs: dict[tuple[int, int], list[int]] = {}  # (x0, x1) -> rows y where that exact run exists
    for y in range(height):
        x = 0
        while x < width:
            if relevant(x, y):
                x0 = x
                while x < width and relevant(x, y):
                    x += 1
                runs.setdefault((x0, x), []).append(y)
            else:
                x += 1
    rects = []
    for (x0, x1), ys in sorted(runs.items()):
        ys.sort()
        start = prev = ys[0]
        for y in ys[1:] + [None]:
            if y is not None and y == prev + 1:
                prev = y
                continue
            rects.append((x0, x1, start, prev + 1))
            if y is not None:
                start = prev = y
    L = cell_size
    return tuple(((x0 * L, y0 * L), (x1 * L, y0 * L), (x1 * L, y1 * L), (x0 * L, y1 * L))
                 for x0, x1, y0, y1 in sorted(rects, key=lambda r: (r[2], r[0])))


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))
