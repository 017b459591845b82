"""Generated parking lots: ``cr-lots -n N --seed S --cars A-B -o DIR``.

Each lot is a scenario YAML (the format of ``conf/scenario/``: a map and its cars, no obstacles and no
bounds, which the loader derives from the walls and the free cells) and ``DIR/index.json`` lists them
(format ``cr-lots/1``: the seed, the options, and per lot its file, name, car count, kind, every car's
start and goal kind, and the generator's parameters).

A lot is built from aisles (one or two, each one or two cells high) with banks of slots above and below
them (a slot is one cell wide, 2 or 3 cells deep and open to its aisle; slots stand side by side, with no
wall between them, or separated by wall cells). An aisle end is *open* (the aisle runs to the map's edge
cells: an exit) or *dead* (closed by a wall). Two aisles are joined by a cross aisle or by a passage at a
common end. Cars are parked nose-in or nose-out deep in slots, or stand in an aisle facing either way.
Goals: *swap* (another car's start slot, ``stay``), *stay* (an empty slot, deep, ``stay``) and *leave*
(the two end cells of an aisle at an open end, heading out, ``leave``).

Lot ``k`` of seed ``s`` is drawn from ``numpy.random.default_rng([s, k])`` alone, so it does not depend on
``-n``, and the same command writes byte-identical files. Cheap sanity checks run on every lot (distinct
start cells, distinct stay goals, cells free, start != goal, no stay goal cutting the lot in two);
whether a joint plan exists is for the grid planner (``cr_torchrl``, which ``cr_opt`` never imports).
"""

from __future__ import annotations

import argparse
import sys
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cr_opt.atomic import atomic_write_json, atomic_write_text
from cr_opt.scenario import Cell, Scenario, scenario_from_dict

FORMAT = "cr-lots/1"
MAX_CARS = 8
CELL_SIZE = 2.5
MAX_ATTEMPTS = 200  # layouts tried per lot before giving up (a lot needs ~1-3)
GOAL_KINDS = ("swap", "stay", "leave")


class LotsError(ValueError):
    """A bad option of cr-lots; ``str(e)`` is the one-line message."""


# ------------------------------------------------------------------------------------------------------
# the layout
# ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Slot:
    """A slot: ``column``, the row of its ``mouth`` (the cell next to the aisle), ``dir`` (+1: the slot
    runs up from the aisle, -1: down) and ``depth`` (2 or 3 cells)."""

    column: int
    mouth: int
    dir: int
    depth: int

    def cells(self) -> list[Cell]:
        return [(self.column, self.mouth + self.dir * k) for k in range(self.depth)]

    def parked(self, nose_in: bool) -> tuple[Cell, Cell]:
        """(front, back) of a car parked deep in the slot: the two innermost cells."""
        inner, deepest = self.cells()[-2:]
        return (deepest, inner) if nose_in else (inner, deepest)


@dataclass
class Layout:
    width: int
    height: int
    free: set[Cell]
    aisles: list[dict[str, Any]]
    banks: list[dict[str, Any]]
    slots: list[Slot]
    connection: dict[str, Any] | None
    middle: str | None
    kind: str

    def rows(self) -> list[str]:
        """The map, first row = highest y."""
        return ["".join("." if (x, y) in self.free else "#" for x in range(self.width))
                for y in range(self.height - 1, -1, -1)]

    def exits(self) -> list[tuple[int, str, int]]:
        """(aisle, side, row) of every aisle row that runs to the map's edge."""
        return [(i, side, y) for i, a in enumerate(self.aisles) for side in ("left", "right")
                if a["ends"][side] == "open" for y in range(a["rows"][0], a["rows"][1] + 1)]


def _choice(rng: np.random.Generator, options: list, p: list[float] | None = None):
    """One element of ``options`` (any objects), drawn with weights ``p``."""
    if p is not None:
        w = np.asarray(p, float)
        p = list(w / w.sum())
    return options[int(rng.choice(len(options), p=p))]


def _slot_columns(rng: np.random.Generator, c0: int, c1: int, excluded: set[int], layout: str) -> list[int]:
    """Columns of a bank's slots in [c0, c1]: runs of adjacent slots (no wall between them) separated by
    one wall cell (sometimes two), or single slots between walls."""
    cols: list[int] = []
    c = c0 + int(rng.random() < 0.3)
    while c <= c1:
        if c in excluded:
            c += 1
            continue
        run = {"side-by-side": int(rng.integers(2, 5)), "separated": 1,
               "mixed": int(rng.integers(1, 4))}[layout]
        while run > 0 and c <= c1 and c not in excluded:
            cols.append(c)
            c += 1
            run -= 1
        c += 1 + int(rng.random() < 0.15)
    return cols


def _layout(rng: np.random.Generator, n_cars: int) -> Layout:
    two = rng.random() < 0.45
    n_a = 2 if two else 1
    lo, hi = max(8, 5 + n_cars), min(18, 10 + 2 * n_cars)
    W = int(rng.integers(lo, hi + 1))
    heights = [2 if rng.random() < 0.8 else 1 for _ in range(n_a)]
    ends = [{s: ("open" if rng.random() < 0.6 else "dead") for s in ("left", "right")} for _ in range(n_a)]
    connection: dict[str, Any] | None = None
    if two:
        ckind = "cross" if rng.random() < 0.6 else "end"
        # a car turns out of a one-cell-high aisle only into a passage two cells wide (the diagonal
        # pose between them needs a free 2 x 2 block: the body covers all four cells)
        w = 2 if min(heights) == 1 or rng.random() < 0.4 else 1
        if ckind == "end":
            side = _choice(rng, ["left", "right"])
            ends[1][side] = ends[0][side]  # the passage joins both aisles at this end
            open_end = ends[0][side] == "open"
            x0 = (0 if open_end else 1) if side == "left" else (W - w if open_end else W - 1 - w)
            connection = {"kind": "end", "side": side, "x": [x0, x0 + w - 1]}
        else:
            x0 = int(rng.integers(3, W - 3 - w + 1))
            connection = {"kind": "cross", "x": [x0, x0 + w - 1]}

    def depth(h: int, p_none: float) -> int:
        if rng.random() < p_none:
            return 0
        return 3 if h == 1 else _choice(rng, [2, 3], [0.55, 0.45])

    # rows from the bottom: wall, [bank], aisle, [bank], ... wall
    bands: list[tuple[str, Any]] = [("wall", 1)]
    middle = None
    if not two:
        below, above = depth(heights[0], 0.3), depth(heights[0], 0.3)
        if below == 0 and above == 0:
            above = 3 if heights[0] == 1 else 2
        bands += [("bank", (0, -1, below)), ("aisle", 0), ("bank", (0, +1, above)), ("wall", 1)]
    else:
        middle = _choice(rng, ["back-to-back", "one-bank", "median"], [0.5, 0.35, 0.15])
        bands += [("bank", (0, -1, depth(heights[0], 0.4))), ("aisle", 0)]
        if middle == "back-to-back":
            bands += [("bank", (0, +1, depth(heights[0], 0.0))), ("wall", 1),
                      ("bank", (1, -1, depth(heights[1], 0.0)))]
        elif middle == "one-bank":
            if rng.random() < 0.5:
                bands += [("bank", (0, +1, depth(heights[0], 0.0))), ("wall", 1)]
            else:
                bands += [("wall", 1), ("bank", (1, -1, depth(heights[1], 0.0)))]
        else:
            bands += [("wall", int(rng.integers(1, 3)))]
        bands += [("aisle", 1), ("bank", (1, +1, depth(heights[1], 0.4))), ("wall", 1)]

    free: set[Cell] = set()
    aisles: list[dict[str, Any]] = [{} for _ in range(n_a)]
    bank_rows: list[tuple[int, int, int, int]] = []  # (aisle, dir, depth, first row)
    y = 0
    for kind, arg in bands:
        if kind == "wall":
            y += arg
        elif kind == "aisle":
            i = arg
            x0 = 0 if ends[i]["left"] == "open" else 1
            x1 = W - 1 if ends[i]["right"] == "open" else W - 2
            aisles[i] = {"rows": [y, y + heights[i] - 1], "x": [x0, x1], "height": heights[i],
                         "ends": dict(ends[i])}
            free |= {(x, yy) for x in range(x0, x1 + 1) for yy in range(y, y + heights[i])}
            y += heights[i]
        elif arg[2] > 0:
            bank_rows.append((arg[0], arg[1], arg[2], y))
            y += arg[2]
    H = y

    banks: list[dict[str, Any]] = []
    slots: list[Slot] = []
    for i, d, dp, y0 in bank_rows:
        a = aisles[i]
        c0 = a["x"][0] + (2 if a["ends"]["left"] == "open" else 0)
        c1 = a["x"][1] - (2 if a["ends"]["right"] == "open" else 0)
        between = (d == +1 and i == 0) or (d == -1 and i == 1)  # a bank between the two aisles
        excluded: set[int] = set()
        if between and connection is not None:
            cx0, cx1 = connection["x"]
            excluded = set(range(cx0 - 1, cx1 + 2))  # the passage and a wall beside it
        layout = "side-by-side" if a["height"] == 1 else _choice(rng, ["side-by-side", "separated", "mixed"])
        cols = _slot_columns(rng, c0, c1, excluded, layout)
        mouth = a["rows"][1] + 1 if d == +1 else a["rows"][0] - 1
        assert mouth == (y0 if d == +1 else y0 + dp - 1)
        bank_slots = [Slot(c, mouth, d, dp) for c in cols]
        for s in bank_slots:
            free |= set(s.cells())
        slots += bank_slots
        banks.append({"aisle": i, "side": "above" if d == +1 else "below", "depth": dp, "layout": layout,
                      "columns": cols})
    if connection is not None:
        lo_y, hi_y = aisles[0]["rows"][1] + 1, aisles[1]["rows"][0] - 1
        cx0, cx1 = connection["x"]
        free |= {(x, yy) for x in range(cx0, cx1 + 1) for yy in range(lo_y, hi_y + 1)}
        connection["rows"] = [lo_y, hi_y]

    if two:
        kind = f"two-aisles/{connection['kind']}"
    else:
        n_open = sum(e == "open" for e in ends[0].values())
        kind = "one-aisle/" + ("closed", "dead-end", "through")[n_open]
    return Layout(width=W, height=H, free=free, aisles=aisles, banks=banks, slots=slots,
                  connection=connection, middle=middle, kind=kind)


# ------------------------------------------------------------------------------------------------------
# cars and goals
# ------------------------------------------------------------------------------------------------------
@dataclass
class Car:
    id: int
    start: tuple[Cell, Cell]  # (front, back)
    goal: tuple[Cell, Cell]
    on_arrival: str
    start_kind: str  # nose-in, nose-out, aisle-east, aisle-west
    goal_kind: str  # swap, stay, leave
    note: str = ""


def _aisle_poses(lay: Layout) -> list[tuple[int, tuple[Cell, Cell], str]]:
    """(aisle, (front, back), kind) of every car standing lengthwise in an aisle, clear of the exits."""
    out = []
    for i, a in enumerate(lay.aisles):
        x0, x1 = a["x"]
        lo = x0 + (2 if a["ends"]["left"] == "open" else 0)
        hi = x1 - (2 if a["ends"]["right"] == "open" else 0)
        for y in range(a["rows"][0], a["rows"][1] + 1):
            for x in range(lo, hi):
                out.append((i, ((x + 1, y), (x, y)), "aisle-east"))
                out.append((i, ((x, y), (x + 1, y)), "aisle-west"))
    return out


def _place_cars(rng: np.random.Generator, lay: Layout, n: int) -> list[Car] | None:
    """Starts and goals of ``n`` cars, or None when this layout has no room for them."""
    slots = list(lay.slots)
    # aisle cars: at most one per one-cell-high aisle (they cannot pass), two per two-cell-high aisle
    cap = {i: (2 if a["height"] == 2 else 1) for i, a in enumerate(lay.aisles)}
    kinds = ["aisle" if rng.random() < 0.4 else "slot" for _ in range(n)]
    n_slot = sum(k == "slot" for k in kinds)
    if len(slots) < n_slot + 2:  # room to manoeuvre: at least two slots nobody starts in
        return None
    order = rng.permutation(len(slots))
    start_slots = [slots[j] for j in order[:n_slot]]
    taken: set[Cell] = set()
    for s in start_slots:
        taken |= set(s.cells())
    poses = _aisle_poses(lay)
    starts: list[tuple[tuple[Cell, Cell], str, Slot | None]] = []
    it = iter(start_slots)
    for k in kinds:
        if k == "slot":
            s = next(it)
            nose_in = bool(rng.random() < 0.5)
            starts.append((s.parked(nose_in), "nose-in" if nose_in else "nose-out", s))
            continue
        ok = []
        for i, (f, b), pk in poses:
            if cap[i] == 0:
                continue
            # a free cell between aisle cars of one row, so that they are not bumper to bumper
            near = {(c[0] + dx, c[1]) for c in (f, b) for dx in (-1, 0, 1)}
            if not near & taken:
                ok.append((i, (f, b), pk))
        if not ok:
            return None
        i, fb, pk = ok[int(rng.integers(len(ok)))]
        cap[i] -= 1
        taken |= set(fb)
        starts.append((fb, pk, None))

    # goals
    exits = lay.exits()
    start_slot_of = {c: s for c, (_, _, s) in enumerate(starts) if s is not None}
    used_slots: set[Slot] = set()  # slots that are some car's stay goal
    free_slots = [s for s in slots if s not in start_slots]
    cars: list[Car] = []
    goal_of: dict[int, tuple[tuple[Cell, Cell], str, str, str]] = {}
    for c in rng.permutation(n):
        c = int(c)
        own = start_slot_of.get(c)
        swap = [s for j, s in start_slot_of.items() if j != c and s not in used_slots]
        stay = [s for s in free_slots if s not in used_slots]
        options, weights = [], []
        if exits:
            options.append("leave")
            weights.append(1.0)
        if swap:
            options.append("swap")
            weights.append(1.0)
        if stay:
            options.append("stay")
            weights.append(0.8)
        if not options:
            return None
        g = _choice(rng, options, weights)
        if g == "leave":
            i, side, y = exits[int(rng.integers(len(exits)))]
            fb = ((0, y), (1, y)) if side == "left" else ((lay.width - 1, y), (lay.width - 2, y))
            goal_of[c] = (fb, "leave", "leave", f"leaves at the {side} end of aisle {i}")
            continue
        pool = swap if g == "swap" else stay
        s = pool[int(rng.integers(len(pool)))]
        assert s is not own
        used_slots.add(s)
        nose_in = bool(rng.random() < 0.6)
        goal_of[c] = (s.parked(nose_in), "stay", g, "parks nose-in" if nose_in else "parks nose-out")
    for c, (fb, sk, _) in enumerate(starts):
        gfb, mark, gk, note = goal_of[c]
        cars.append(Car(id=c, start=fb, goal=gfb, on_arrival=mark, start_kind=sk, goal_kind=gk, note=note))
    return cars


def lot_problems(lay: Layout, cars: list[Car]) -> list[str]:
    """Cheap sanity checks of a lot; [] when it is sound. (Whether a joint plan exists is not checked.)"""
    out: list[str] = []
    owner: dict[Cell, int] = {}
    stay_cells: dict[Cell, int] = {}
    for car in cars:
        for what, (f, b) in (("start", car.start), ("goal", car.goal)):
            if max(abs(f[0] - b[0]), abs(f[1] - b[1])) != 1:
                out.append(f"car {car.id}: {what} cells {f} {b} are not 8-neighbours")
            for c in (f, b):
                if c not in lay.free:
                    out.append(f"car {car.id}: {what} cell {c} is not free")
        if car.start == car.goal:
            out.append(f"car {car.id}: start and goal are the same")
        for c in car.start:
            if c in owner:
                out.append(f"cars {owner[c]} and {car.id} start on cell {c}")
            owner[c] = car.id
        if car.on_arrival == "stay":
            for c in car.goal:
                if c in stay_cells:
                    out.append(f"cars {stay_cells[c]} and {car.id} both stay on cell {c}")
                stay_cells[c] = car.id
    if not _connected(lay.free):
        out.append("the free cells are not connected")
    # a parked (stay) car must not cut the lot in two: every other cell a car needs stays reachable
    rest = lay.free - set(stay_cells)
    need = {c for car in cars for c in car.start if c not in stay_cells}
    need |= {c for car in cars if car.on_arrival == "leave" for c in car.goal}
    need |= {n for c in stay_cells for n in ((c[0] + 1, c[1]), (c[0] - 1, c[1]), (c[0], c[1] + 1),
                                             (c[0], c[1] - 1)) if n in rest}  # the way into each slot
    if not _connected(rest, need):
        out.append("the stay goals cut the lot in two")
    return out


def _connected(cells: set[Cell], must: set[Cell] | None = None) -> bool:
    """Whether ``cells`` are 4-connected (or, given ``must``, whether those all lie in one component)."""
    target = cells if must is None else must
    if not target:
        return must is not None
    if not target <= cells:
        return False
    seed = next(iter(sorted(target)))
    seen = {seed}
    todo = deque([seed])
    while todo:
        x, y = todo.popleft()
        for n in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if n in cells and n not in seen:
                seen.add(n)
                todo.append(n)
    return target <= seen


# ------------------------------------------------------------------------------------------------------
# one lot
# ------------------------------------------------------------------------------------------------------
@dataclass
class Lot:
    index: int
    seed: int
    name: str
    layout: Layout
    cars: list[Car]
    attempts: int
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def kind(self) -> str:
        return self.layout.kind

    def goal_counts(self) -> dict[str, int]:
        return {g: sum(c.goal_kind == g for c in self.cars) for g in GOAL_KINDS}

    def params(self) -> dict[str, Any]:
        lay = self.layout
        return {"width": lay.width, "height": lay.height, "free_cells": len(lay.free),
                "aisles": lay.aisles, "banks": lay.banks, "slots": len(lay.slots), "middle": lay.middle,
                "connection": lay.connection, "attempts": self.attempts}


def max_free_cells(n_cars: int) -> int:
    """The largest lot (in free cells) drawn for ``n_cars``: the joint grid planner's effort grows with
    the free cells to the power of the cars, so lots with more cars are kept smaller (from 6 cars on,
    beyond what the planner searches quickly anyway, the cars need the room)."""
    return max(150 - 15 * n_cars, 16 * n_cars)


def min_free_cells(n_cars: int) -> int:
    """The smallest lot for ``n_cars``: below ~12 free cells per car (the car itself holds 2) the cars
    mostly wait for each other, and the planner's searches get long."""
    return 12 * n_cars


def lot_name(seed: int, index: int) -> str:
    return f"lot_s{seed}_{index:03d}"


def generate_lot(seed: int, index: int, cars: tuple[int, int]) -> Lot:
    """Lot ``index`` of ``seed`` with a car count drawn from ``cars = (lo, hi)``; a pure function."""
    rng = np.random.default_rng([seed, index])
    n = int(rng.integers(cars[0], cars[1] + 1))
    for attempt in range(1, MAX_ATTEMPTS + 1):
        lay = _layout(rng, n)
        if not min_free_cells(n) <= len(lay.free) <= max_free_cells(n):
            continue
        placed = _place_cars(rng, lay, n)
        if placed is None:
            continue
        if lot_problems(lay, placed):
            continue
        # mix the goals: a lot of three or more cars should not ask the same of every car
        if n >= 3 and len({c.goal_kind for c in placed}) == 1:
            continue
        return Lot(index=index, seed=seed, name=lot_name(seed, index), layout=lay, cars=placed,
                   attempts=attempt)
    raise RuntimeError(f"lot {index} of seed {seed}: no sound lot for {n} cars in {MAX_ATTEMPTS} layouts")


def _cell(c: Cell) -> str:
    return f"[{c[0]}, {c[1]}]"


def lot_yaml(lot: Lot) -> str:
    """The scenario file of a lot (map and cars only; obstacles and bounds come from the loader)."""
    lay = lot.layout
    lines = [f"# {lot.name}: generated by cr-lots (seed {lot.seed}, lot {lot.index}): {lot.kind}, "
             f"{lay.width} x {lay.height} cells, {len(lot.cars)} cars",
             "# no obstacles and no bounds: the loader derives them from the walls and the free cells",
             f"name: {lot.name}", f"cell_size: {CELL_SIZE}",
             "map:                 # first row = highest y; '#' wall, '.' free"]
    lines += [f'  - "{row}"' for row in lay.rows()]
    lines.append("vehicles:")
    for c in lot.cars:
        lines += [f"  - id: {c.id}            # {c.start_kind} -> {c.goal_kind}: {c.note}",
                  f"    start: {{front: {_cell(c.start[0])}, back: {_cell(c.start[1])}}}",
                  f"    goal:  {{front: {_cell(c.goal[0])}, back: {_cell(c.goal[1])}}}",
                  f"    on_arrival: {c.on_arrival}"]
    return "\n".join(lines) + "\n"


def lot_scenario(lot: Lot, source: str = "<lot>") -> Scenario:
    """The lot's YAML text, loaded and validated the way every scenario file is."""
    return scenario_from_dict(yaml.safe_load(lot_yaml(lot)), source=source)


def index_entry(lot: Lot, file: str, png: str | None) -> dict[str, Any]:
    entry: dict[str, Any] = {"index": lot.index, "file": file, "name": lot.name, "cars": len(lot.cars),
                             "kind": lot.kind, "goals": lot.goal_counts(),
                             "vehicles": [{"id": c.id, "start": c.start_kind, "goal": c.goal_kind,
                                           "on_arrival": c.on_arrival} for c in lot.cars],
                             "params": lot.params()}
    if png is not None:
        entry["png"] = png
    return entry


# ------------------------------------------------------------------------------------------------------
# the command
# ------------------------------------------------------------------------------------------------------
def parse_cars(text: str) -> tuple[int, int]:
    """``N`` or ``A-B`` (1 <= A <= B <= MAX_CARS)."""
    parts = text.split("-")
    try:
        if len(parts) == 1:
            lo = hi = int(parts[0])
        elif len(parts) == 2:
            lo, hi = int(parts[0]), int(parts[1])
        else:
            raise ValueError
    except ValueError:
        raise LotsError(f"--cars: expected N or A-B (e.g. 3-5), got {text!r}") from None
    if lo < 1 or hi < 1:
        raise LotsError(f"--cars: {text!r}: a lot needs at least 1 car (fix: e.g. --cars 3-5)")
    if lo > hi:
        raise LotsError(f"--cars: {text!r}: the range is empty, {lo} > {hi} (fix: write it low-high, "
                        f"e.g. --cars {hi}-{lo})")
    if hi > MAX_CARS:
        raise LotsError(f"--cars: {text!r}: at most {MAX_CARS} cars per lot (fix: e.g. --cars 3-{MAX_CARS})")
    return lo, hi


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit code 2
        raise LotsError(f"{message} (see cr-lots --help)")


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cr-lots", description="Generate parking-lot scenarios (YAML) and an index.json.")
    p.add_argument("-n", type=int, default=20, help="number of lots (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed: lot k of seed s is the same whatever -n is")
    p.add_argument("--cars", default="3-5", help="cars per lot: N or A-B, drawn per lot (default 3-5, at "
                   f"most {MAX_CARS})")
    p.add_argument("-o", "--out", required=True, help="output folder (created if missing)")
    p.add_argument("--png", action="store_true", help="also draw each lot to <name>.png")
    return p


def write_lots(out: Path, n: int, seed: int, cars: tuple[int, int], png: bool = False,
               progress=print) -> dict[str, Any]:
    """Generate lots 0..n-1 of ``seed`` into ``out``; returns the index (also written as index.json)."""
    lots = []
    for k in range(n):
        lot = generate_lot(seed, k, cars)
        path = out / f"{lot.name}.yaml"
        text = lot_yaml(lot)
        scenario_from_dict(yaml.safe_load(text), source=str(path))  # every file written must load
        atomic_write_text(path, text)
        png_name = None
        if png:
            from cr_opt.plots import plot_lot  # matplotlib only when asked for

            png_name = f"{lot.name}.png"
            plot_lot(lot_scenario(lot, str(path)), out / png_name,
                     title=f"{lot.name}: {lot.kind}", notes={c.id: c.goal_kind for c in lot.cars})
        lots.append(index_entry(lot, path.name, png_name))
        g = lot.goal_counts()
        progress(f"lot {k + 1}/{n}: {path} ({lot.kind}, {lot.layout.width} x {lot.layout.height}, "
                 f"{len(lot.cars)} cars: {g['swap']} swap, {g['stay']} stay, {g['leave']} leave)")
    index = {"format": FORMAT, "seed": seed, "options": {"n": n, "cars": list(cars), "png": bool(png)},
             "generator": "cr_opt.lots", "lots": lots}
    atomic_write_json(out / "index.json", index)
    return index


def main(argv: list[str] | None = None) -> int:
    try:
        args = _parser().parse_args(argv)
        cars = parse_cars(args.cars)
        if args.n < 1:
            raise LotsError(f"-n: {args.n}: give at least one lot (fix: e.g. -n 20)")
        if args.seed < 0:
            raise LotsError(f"--seed: {args.seed}: seeds are non-negative integers")
        out = Path(args.out)
        if out.exists() and not out.is_dir():
            raise LotsError(f"-o: {out} is a file, not a folder (fix: name a folder, or remove the file)")
    except LotsError as e:
        print(f"cr-lots: error: {e}", file=sys.stderr)
        return 2
    index = write_lots(out, args.n, args.seed, cars, png=args.png)
    print(f"wrote {len(index['lots'])} lots and {out / 'index.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
