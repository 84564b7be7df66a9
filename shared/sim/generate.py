"""Generated worlds: random rooms, objects, paths, noise and events, deterministic from a seed.

The shipped scenarios are four hand-made rooms whose paths were designed for the map; defaults
tuned on them fit them. `generate_worlds(seed, count)` draws as many worlds as asked in the
ordinary scenario format (`shared/sim/scenario.py`), each from a numpy Generator seeded with
(GENERATOR_VERSION, seed, index), so the same seed gives the same worlds on every machine:

- a room: 5-9 x 4-7 m (a corridor style: 2.4-3.2 m wide, 8-12 m long), walls 2.4-3 m high;
- a path of one of `PATH_STYLES`, in the room's inner area (0.8 m from the walls): perimeter
  loops, serpentines, corridors (along the long axis and back), random waypoints, out-and-back
  (a polyline driven there and back) and zig-zags; world `index` takes style index % 6, so any
  six consecutive worlds hold every style;
- 5-12 objects of distinct classes from `shared/sim/vocabulary.py` (73 classes, 69 that stay),
  their sizes drawn in each class's range, boxes at any yaw, each kept 0.45 m off the path and
  within 3 m of it, none overlapping (0.2 m apart);
- a camera 0.3-1.2 m high, pitched 0 to -25 degrees, 60-90 degrees of horizontal view;
- label noise 0.1-0.4, depth noise (0-2 cm per metre), dropouts (0-5%), RGB noise, pose jitter,
  lighting that drifts in gain and colour;
- events: a move (half the worlds, at 35-55% of the run, to a place 1 m or more away), a removal
  (30%, at 30-55%), 0-2 transients (a person, a cart, a dog, a delivery robot) present for
  10-20% of the run within its first 60%;
- 1-4 rovers (40/25/20/15%), whose laps shrink with the fleet so that every world holds about
  100-140 frames in all (fps is chosen for that): a whole split evaluates in minutes;
- one query per lasting object (a paraphrase from the vocabulary, never its class name alone
  where the vocabulary has another) and 2-3 `absent` queries for classes not in the room.

`SPLITS` fixes the `train` and `test` splits (42 worlds each, seven of every path style) by
their seeds: tune on train, report on test. `scenario_toml` writes a world as a TOML file that
`load_scenario` reads back to the same Scenario.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from crossmaps.shared.sim.scenario import (
    PlacedObject,
    Scenario,
    ScenarioError,
    parse_scenario,
)
from crossmaps.shared.sim.vocabulary import VOCABULARY, ClassEntry
from crossmaps.shared.sim.world import loop_duration_s

GENERATOR_VERSION = 1
"""Part of every world's seed: bump it when a change of the generator changes its worlds."""

PATH_STYLES: tuple[str, ...] = ("perimeter", "serpentine", "corridor", "random", "out-and-back",
                                "zigzag")
SPLITS: dict[str, tuple[int, int]] = {"train": (1, 42), "test": (2, 42)}
"""Split name -> (seed, count) of `generate_worlds`."""

WALL_MARGIN_M = 0.8
"""Paths keep this far from the walls."""
PATH_CLEARANCE_M = 0.45
"""Objects keep this far from the path (the rover body, and a camera never inside one)."""
MAX_VIEW_DISTANCE_M = 3.0
"""Every object lies within this distance of the path, so that it is seen."""
OBJECT_GAP_M = 0.2
FRAMES_TOTAL_RANGE = (100, 140)
"""Frames of all rovers together per world."""
CAMERA_WIDTH, CAMERA_HEIGHT = 128, 96
_PLACEMENT_TRIES = 200
_ROUND = 3


def _r(value: float) -> float:
    return round(float(value), _ROUND)


def _segments(points: Sequence[tuple[float, float]]) -> list[tuple[tuple[float, float],
                                                                  tuple[float, float]]]:
    return list(zip(points, [*points[1:], points[0]], strict=True))


def _path_samples(points: Sequence[tuple[float, float]], step_m: float = 0.1) -> np.ndarray:
    out = []
    for a, b in _segments(points):
        n = max(1, math.ceil(math.dist(a, b) / step_m))
        t = np.arange(n + 1) / n
        out.append(np.stack([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t], axis=1))
    return np.concatenate(out)


def _footprint_distance(obj: PlacedObject, xy: np.ndarray) -> np.ndarray:
    """Distance from each of the points (N x 2) to the object's footprint (0 inside)."""
    dx, dy = xy[:, 0] - obj.centre_m[0], xy[:, 1] - obj.centre_m[1]
    if obj.shape == "cylinder":
        return np.maximum(0.0, np.hypot(dx, dy) - obj.size_m[0] / 2.0)
    c, s = math.cos(obj.yaw_rad), math.sin(obj.yaw_rad)
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    return np.hypot(np.maximum(0.0, np.abs(lx) - obj.size_m[0] / 2.0),
                    np.maximum(0.0, np.abs(ly) - obj.size_m[1] / 2.0))


def _boxes_apart(a: tuple[float, float, float, float], b: tuple[float, float, float, float],
                 gap_m: float) -> bool:
    return (a[2] + gap_m <= b[0] or b[2] + gap_m <= a[0] or a[3] + gap_m <= b[1]
            or b[3] + gap_m <= a[1])


def make_path(style: str, size_m: tuple[float, float],
              rng: np.random.Generator) -> list[tuple[float, float]]:
    """Waypoints of one path style in a room of size_m (a closed loop, see `RoverSpec`)."""
    w, h = size_m
    lo_x, hi_x = WALL_MARGIN_M, w - WALL_MARGIN_M
    lo_y, hi_y = WALL_MARGIN_M, h - WALL_MARGIN_M
    if style == "perimeter":
        inset = rng.uniform(0.0, 0.4)
        corners = [(lo_x + inset, lo_y + inset), (hi_x - inset, lo_y + inset),
                   (hi_x - inset, hi_y - inset), (lo_x + inset, hi_y - inset)]
        start = int(rng.integers(4))
        corners = corners[start:] + corners[:start]
        return corners if rng.random() < 0.5 else corners[::-1]
    if style == "serpentine":
        rows = int(rng.integers(3, 5))
        ys = np.linspace(lo_y, hi_y, rows)
        points = []
        for i, y in enumerate(ys):
            xs = (lo_x, hi_x) if i % 2 == 0 else (hi_x, lo_x)
            points += [(xs[0], float(y)), (xs[1], float(y))]
        return points
    if style == "corridor":
        long_x = w >= h
        mid = (h if long_x else w) / 2.0
        offset = rng.uniform(0.1, 0.3)
        a, b = (lo_x, hi_x) if long_x else (lo_y, hi_y)
        lane = [(a, mid - offset), (b, mid - offset), (b, mid + offset), (a, mid + offset)]
        return lane if long_x else [(y, x) for x, y in lane]
    if style == "random":
        count = int(rng.integers(4, 8))
        points: list[tuple[float, float]] = []
        while len(points) < count:
            p = (float(rng.uniform(lo_x, hi_x)), float(rng.uniform(lo_y, hi_y)))
            if not points or math.dist(p, points[-1]) >= 1.5:
                points.append(p)
        if math.dist(points[0], points[-1]) < 0.5:
            points.pop()
        return points
    if style == "out-and-back":
        count = int(rng.integers(3, 5))
        out: list[tuple[float, float]] = [(float(rng.uniform(lo_x, hi_x)),
                                            float(rng.uniform(lo_y, hi_y)))]
        while len(out) < count:
            p = (float(rng.uniform(lo_x, hi_x)), float(rng.uniform(lo_y, hi_y)))
            if math.dist(p, out[-1]) >= 2.0:
                out.append(p)
        return out + out[-2:0:-1]
    if style == "zigzag":
        teeth = int(rng.integers(4, 7))
        flip = rng.random() < 0.5
        if w >= h:
            return [(float(x), hi_y if (i % 2 == 0) != flip else lo_y)
                    for i, x in enumerate(np.linspace(lo_x, hi_x, teeth))]
        return [(hi_x if (i % 2 == 0) != flip else lo_x, float(y))
                for i, y in enumerate(np.linspace(lo_y, hi_y, teeth))]
    raise ScenarioError(f"unknown path style {style!r}; expected one of {', '.join(PATH_STYLES)}")


class _Placer:
    """Finds places for objects: inside the room, off the path, near it, apart from others."""

    def __init__(self, size_m: tuple[float, float], path: Sequence[tuple[float, float]],
                 rng: np.random.Generator) -> None:
        self.size_m = size_m
        self.samples = _path_samples(path)
        self.rng = rng
        self.taken: list[tuple[float, float, float, float]] = []

    def fits(self, obj: PlacedObject, extra: Sequence[tuple[float, float, float, float]] = ()
             ) -> bool:
        bounds = obj.footprint_bounds()
        if (bounds[0] < 0.05 or bounds[1] < 0.05 or bounds[2] > self.size_m[0] - 0.05
                or bounds[3] > self.size_m[1] - 0.05):
            return False
        distance = _footprint_distance(obj, self.samples)
        if distance.min() < PATH_CLEARANCE_M or distance.min() > MAX_VIEW_DISTANCE_M:
            return False
        return all(_boxes_apart(bounds, other, OBJECT_GAP_M) for other in [*self.taken, *extra])

    def place(self, entry: ClassEntry, size: tuple[float, float, float], yaw_deg: float,
              avoid: Sequence[tuple[float, float, float, float]] = (),
              away_from: tuple[float, float] | None = None) -> PlacedObject | None:
        """A place for the object (None when 200 draws found none)."""
        for _ in range(_PLACEMENT_TRIES):
            centre = (_r(self.rng.uniform(0.0, self.size_m[0])),
                      _r(self.rng.uniform(0.0, self.size_m[1])))
            if away_from is not None and math.dist(centre, away_from) < 1.0:
                continue
            obj = PlacedObject(0, entry.name, centre, size, entry.shape, math.radians(yaw_deg),
                               entry.base_z_m, True)
            if self.fits(obj, avoid):
                return obj
        return None


def _size(entry: ClassEntry, rng: np.random.Generator) -> tuple[float, float, float]:
    size = [_r(rng.uniform(a, b)) for a, b in zip(entry.size_min_m, entry.size_max_m,
                                                  strict=True)]
    if entry.shape == "cylinder":
        size[1] = size[0]
    return (size[0], size[1], size[2])


def world_data(seed: int, index: int, style: str | None = None) -> dict[str, Any]:
    """The TOML-shaped description of generated world `index` of `seed` (see the module doc)."""
    if seed < 0 or index < 0:
        raise ScenarioError("seed and index must be >= 0")
    style = style or PATH_STYLES[index % len(PATH_STYLES)]
    if style not in PATH_STYLES:
        raise ScenarioError(f"unknown path style {style!r}")
    rng = np.random.default_rng([GENERATOR_VERSION, seed, index])
    for _ in range(20):  # a room whose objects do not fit is drawn again
        data = _draw_world(seed, index, style, rng)
        if data is not None:
            return data
    raise ScenarioError(f"world {index} of seed {seed}: no room fitted its objects")


def _draw_world(seed: int, index: int, style: str,
                rng: np.random.Generator) -> dict[str, Any] | None:
    if style == "corridor":
        size = (_r(rng.uniform(8.0, 12.0)), _r(rng.uniform(2.4, 3.2)))
        if rng.random() < 0.5:
            size = (size[1], size[0])
    else:
        size = (_r(rng.uniform(5.0, 9.0)), _r(rng.uniform(4.0, 7.0)))
    wall_height = _r(rng.uniform(2.4, 3.0))
    path = [(_r(x), _r(y)) for x, y in make_path(style, size, rng)]
    placer = _Placer(size, path, rng)
    lasting = [e for e in VOCABULARY if not e.transient
               and e.base_z_m + e.size_max_m[2] < wall_height]
    passing = [e for e in VOCABULARY if e.transient]
    wanted = int(rng.integers(5, 13))
    objects: list[dict[str, Any]] = []
    placed: list[tuple[ClassEntry, PlacedObject]] = []
    for k in rng.permutation(len(lasting)):
        if len(placed) == wanted:
            break
        entry = lasting[int(k)]
        size_m = _size(entry, rng)
        yaw = 0.0 if entry.shape == "cylinder" else _r(rng.uniform(0.0, 180.0))
        obj = placer.place(entry, size_m, yaw)
        if obj is None:
            continue
        placer.taken.append(obj.footprint_bounds())
        placed.append((entry, obj))
    if len(placed) < 5:
        return None
    for entry, obj in placed:
        objects.append(_object_table(entry, obj))

    camera = {"width": CAMERA_WIDTH, "height": CAMERA_HEIGHT,
              "hfov_deg": _r(rng.uniform(60.0, 90.0)),
              "height_m": _r(rng.uniform(0.3, 1.2)), "pitch_deg": _r(rng.uniform(-25.0, 0.0)),
              "max_depth_m": 10.0}
    rovers = int(rng.choice([1, 2, 3, 4], p=[0.4, 0.25, 0.2, 0.15]))
    speed = _r(rng.uniform(0.5, 1.0))
    laps = _r(1.6 / rovers + 0.4)
    lap_s = loop_duration_s(tuple(path), speed, 90.0)
    run_s = laps * lap_s
    frames = rng.uniform(*FRAMES_TOTAL_RANGE)
    camera["fps"] = _r(min(8.0, max(0.5, frames / (rovers * run_s))))

    events: list[dict[str, Any]] = []
    movable = [i for i, (e, o) in enumerate(placed) if o.size_m[0] * o.size_m[1] <= 2.0]
    moved: int | None = None
    if movable and rng.random() < 0.5:
        i = int(rng.choice(movable))
        entry, obj = placed[i]
        yaw = 0.0 if entry.shape == "cylinder" else _r(rng.uniform(0.0, 180.0))
        others = [o.footprint_bounds() for j, (_, o) in enumerate(placed) if j != i]
        saved, placer.taken = placer.taken, others
        target = placer.place(entry, obj.size_m, yaw, away_from=obj.centre_m)
        placer.taken = saved
        if target is not None:
            placer.taken.append(target.footprint_bounds())
            event: dict[str, Any] = {"at_s": _r(rng.uniform(0.35, 0.55) * run_s),
                                     "move": entry.name, "to_m": list(target.centre_m)}
            if entry.shape == "box":
                event["to_yaw_deg"] = yaw
            events.append(event)
            moved = i
    removable = [i for i in range(len(placed)) if i != moved]
    if rng.random() < 0.3:
        i = int(rng.choice(removable))
        events.append({"at_s": _r(rng.uniform(0.3, 0.55) * run_s), "remove": placed[i][0].name})
    for k in rng.permutation(len(passing))[:int(rng.integers(0, 3))]:
        entry = passing[int(k)]
        obj = placer.place(entry, _size(entry, rng), _r(rng.uniform(0.0, 180.0)))
        if obj is None:
            continue
        placer.taken.append(obj.footprint_bounds())
        start = rng.uniform(0.1, 0.4) * run_s
        table = _object_table(entry, obj)
        table["transient"] = {"from_s": _r(start),
                              "to_s": _r(start + rng.uniform(0.1, 0.2) * run_s)}
        objects.append(table)

    queries = []
    for entry, _ in placed:
        queries.append({"text": str(rng.choice(list(entry.queries))), "class": entry.name})
    present = {entry.name for entry, _ in placed}
    absent = [e for e in lasting if e.name not in present]
    for k in rng.permutation(len(absent))[:int(rng.integers(2, 4))]:
        entry = absent[int(k)]
        queries.append({"text": str(rng.choice(list(entry.queries))), "class": entry.name,
                        "absent": True})
    return {
        "name": f"gen-s{seed}-{index:03d}-{style}",
        "seed": int(rng.integers(0, 2**31)),
        "world": {"size_m": list(size), "wall_height_m": wall_height},
        "camera": camera,
        "rover": {"waypoints_m": [list(p) for p in path], "speed_mps": speed,
                  "turn_rate_deg_s": 90.0, "laps": laps, "count": rovers},
        "noise": {"depth_sigma_per_m": _r(rng.uniform(0.0, 0.02)),
                  "depth_dropout": _r(rng.uniform(0.0, 0.05)),
                  "label_noise": _r(rng.uniform(0.1, 0.4)),
                  "rgb_sigma": _r(rng.uniform(0.0, 4.0)),
                  "pose_jitter_m": _r(rng.uniform(0.0, 0.01)),
                  "pose_jitter_deg": _r(rng.uniform(0.0, 0.3))},
        "lighting": {"gain_amplitude": _r(rng.uniform(0.0, 0.25)),
                     "colour_shift": _r(rng.uniform(0.0, 0.08)),
                     "period_s": _r(rng.uniform(20.0, 60.0))},
        "objects": objects,
        "events": sorted(events, key=lambda e: e["at_s"]),
        "queries": queries,
    }


def _object_table(entry: ClassEntry, obj: PlacedObject) -> dict[str, Any]:
    table: dict[str, Any] = {"class": entry.name, "center_m": list(obj.centre_m),
                             "size_m": list(obj.size_m), "shape": entry.shape}
    if entry.shape == "box":
        table["yaw_deg"] = _r(math.degrees(obj.yaw_rad))
    if entry.base_z_m:
        table["base_z_m"] = entry.base_z_m
    return table


def generate_world(seed: int, index: int, style: str | None = None) -> Scenario:
    """Generated world `index` of `seed`, validated as any scenario."""
    return parse_scenario(world_data(seed, index, style))


def generate_worlds(seed: int, count: int) -> list[Scenario]:
    """Worlds 0 .. count-1 of `seed` (every path style among any six in a row)."""
    if count < 1:
        raise ScenarioError("count must be >= 1")
    return [generate_world(seed, i) for i in range(count)]


def split_worlds(split: str) -> list[Scenario]:
    """The worlds of a fixed split (`SPLITS`: train, test)."""
    if split not in SPLITS:
        raise ScenarioError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    seed, count = SPLITS[split]
    return generate_worlds(seed, count)


# ---------------------------------------------------------------------------------------------
# TOML, written by hand: the format needs tables, arrays of tables, inline tables and numbers.


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def scenario_toml(data: Mapping[str, Any], comment: str = "") -> str:
    """TOML text of a TOML-shaped scenario description (`world_data`'s)."""
    lines = [f"# {line}" for line in comment.splitlines()]
    tables, arrays = [], []
    for key, value in data.items():
        if isinstance(value, Mapping):
            tables.append((key, value))
        elif isinstance(value, list) and value and isinstance(value[0], Mapping):
            arrays.append((key, value))
        elif not (isinstance(value, list) and not value):
            lines.append(f"{key} = {_toml_value(value)}")
    for key, table in tables:
        lines += ["", f"[{key}]", *(f"{k} = {_toml_value(v)}" for k, v in table.items())]
    for key, items in arrays:
        for item in items:
            lines += ["", f"[[{key}]]", *(f"{k} = {_toml_value(v)}" for k, v in item.items())]
    return "\n".join(lines) + "\n"
