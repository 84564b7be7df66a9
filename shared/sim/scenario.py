"""Simulated rover scenarios: a typed, validated description of one room, its objects, the rover
path, the camera and every noise source, read from TOML.

Format (units in key names; every key but `name`, `world.size_m` and `rover.waypoints_m` has a
default; unknown keys are errors so that a typo never silently falls back to a default):

```toml
name = "office-noisy"
seed = 3                        # non-negative; with rover index and frame seq it seeds all noise
[world]
size_m = [10.0, 8.0]            # room extent in x and y; walls stand on its border
wall_height_m = 2.5             # a ceiling closes the room at this height
[camera]
width = 160                     # pixels
height = 120
hfov_deg = 70.0
height_m = 0.5                  # optical centre above the floor
pitch_deg = -10.0               # negative = looking down
fps = 10.0
max_depth_m = 10.0              # farther surfaces give no depth reading (NaN)
[rover]
waypoints_m = [[1.0, 1.0], [9.0, 1.0], [9.0, 7.0], [1.0, 7.0]]   # closed into a loop
speed_mps = 0.5
turn_rate_deg_s = 90.0          # the rover turns in place at each waypoint
laps = 2.0
count = 1                       # rovers of the fleet; rover i starts i / count of a loop ahead
[noise]
depth_sigma_per_m = 0.01        # Gaussian depth noise, sigma = depth_sigma_per_m * depth
depth_dropout = 0.02            # fraction of pixels with no depth reading
label_noise = 0.3               # fraction of tiles whose oracle embedding is a wrong class
                                # (read by the label-oracle embedder, not by the renderer)
rgb_sigma = 2.0                 # Gaussian pixel noise in 8-bit levels
pose_jitter_m = 0.0             # per-frame odometry noise (not accumulated), metres in x and y
pose_jitter_deg = 0.0           # ... and degrees of yaw
[lighting]                      # RGB gain g_c(t) = 1 + gain_amplitude sin(2 pi t / period_s)
gain_amplitude = 0.2            #        + colour_shift sin(2 pi t / period_s + 2 pi c / 3)
colour_shift = 0.05
period_s = 30.0
[drift]                         # odometry error, accumulated along the path
yaw_deg_per_m = 0.5             # heading bias per metre driven
xy_per_m = 0.02                 # scale error: metres over-counted per metre driven
[loop_closure]
every_s = 10.0                  # "SLAM" closes a loop this often and publishes ...
publish = "map_T_odom"          # ... the true map<-odom, valid from the closure on, or
                                # "trajectory": the true map<-odom at keyframes since the last
                                # closure (a re-optimised path: nav_msgs/Path)
keyframe_every_s = 0.5          # keyframe spacing of a published trajectory
[class_colours]
chair = [200, 60, 40]           # RGB; classes not listed get a colour derived from their name
[[objects]]
class = "chair"
center_m = [3.0, 2.0]
size_m = [0.5, 0.5, 0.9]        # extent in x, y, z (a cylinder's diameter is size_m[0] = size_m[1])
shape = "box"                   # or "cylinder"
yaw_deg = 0.0                   # boxes only: rotation about z
base_z_m = 0.0                  # height of the bottom face (a monitor on a table)
transient = { from_s = 8.0, to_s = 10.0 }   # present only for from_s <= t < to_s
[[events]]
at_s = 40.0
move = "chair"                  # the first object of that class
to_m = [8.0, 6.0]
to_yaw_deg = 90.0               # optional
[[events]]
at_s = 50.0
remove = "plant"                # the first object of that class is taken away for good
[[queries]]
text = "a seat"                 # what is asked
class = "chair"                 # the class that counts as the right answer
[[queries]]
text = "a unicorn"
class = "unicorn"
absent = true                   # a question for a class that is not in the room: the right
                                # answer is "nothing like it was seen"
```

The classes "floor", "wall" and "ceiling" are the room's own and are reserved; object classes
follow them in `Scenario.class_names` in order of first appearance.
"""

from __future__ import annotations

import hashlib
import logging
import math
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

ROOM_CLASSES: tuple[str, ...] = ("floor", "wall", "ceiling")
FLOOR_ID, WALL_ID, CEILING_ID = 0, 1, 2
SHAPES: tuple[str, ...] = ("box", "cylinder")
_PATH_SAMPLE_STEP_M = 0.05
MAX_SIM_ROVERS = 16


class ScenarioError(ValueError):
    """A scenario that is missing keys, has unknown keys or values that cannot describe a world."""


class _Table:
    """Reads one TOML table, records which keys were used and rejects the rest."""

    def __init__(self, data: Any, where: str) -> None:
        if not isinstance(data, Mapping):
            raise ScenarioError(f"{where} must be a table")
        self._data = data
        self._where = where
        self._used: set[str] = set()

    def has(self, key: str) -> bool:
        return key in self._data

    def raw(self, key: str, default: Any = None, *, required: bool = False) -> Any:
        self._used.add(key)
        if key not in self._data:
            if required:
                raise ScenarioError(f"{self._where}: missing key '{key}'")
            return default
        return self._data[key]

    def number(self, key: str, default: float | None = None, *, required: bool = False) -> float:
        value = self.raw(key, default, required=required)
        if (isinstance(value, bool) or not isinstance(value, int | float)
                or not math.isfinite(value)):
            raise ScenarioError(f"{self._where}.{key} must be a finite number, got {value!r}")
        return float(value)

    def integer(self, key: str, default: int | None = None, *, required: bool = False) -> int:
        value = self.raw(key, default, required=required)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{self._where}.{key} must be an integer, got {value!r}")
        return value

    def text(self, key: str, default: str | None = None, *, required: bool = False) -> str:
        value = self.raw(key, default, required=required)
        if not isinstance(value, str) or not value.strip():
            raise ScenarioError(f"{self._where}.{key} must be a non-empty string, got {value!r}")
        return value

    def vector(self, key: str, length: int, default: tuple[float, ...] | None = None, *,
               required: bool = False) -> tuple[float, ...]:
        value = self.raw(key, default, required=required)
        if not isinstance(value, list | tuple) or len(value) != length:
            raise ScenarioError(f"{self._where}.{key} must be a list of {length} numbers")
        if not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                   for v in value):
            raise ScenarioError(f"{self._where}.{key} must hold finite numbers, got {value!r}")
        return tuple(float(v) for v in value)

    def table(self, key: str) -> _Table:
        return _Table(self.raw(key, {}), f"{self._where}.{key}" if self._where else key)

    def tables(self, key: str) -> Iterator[_Table]:
        items = self.raw(key, [])
        if not isinstance(items, list):
            raise ScenarioError(f"{key} must be an array of tables ([[{key}]])")
        for i, item in enumerate(items):
            yield _Table(item, f"{key}[{i}]")

    def finish(self) -> None:
        unknown = sorted(set(self._data) - self._used)
        if unknown:
            place = self._where or "scenario"
            raise ScenarioError(f"{place}: unknown key(s) {', '.join(unknown)}")


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ScenarioError(message)


@dataclass(frozen=True)
class WorldSpec:
    """The room: floor from (0, 0) to size_m, walls on its border, a ceiling on top."""

    size_m: tuple[float, float]
    wall_height_m: float = 2.5


@dataclass(frozen=True)
class CameraSpec:
    """A forward-looking pinhole camera on the rover body, pitched about the body's y axis."""

    width: int = 160
    height: int = 120
    hfov_deg: float = 70.0
    height_m: float = 0.5
    pitch_deg: float = -10.0
    fps: float = 10.0
    max_depth_m: float = 10.0


@dataclass(frozen=True)
class RoverSpec:
    """The rover drives the closed waypoint loop, turning in place at each waypoint."""

    waypoints_m: tuple[tuple[float, float], ...]
    speed_mps: float = 0.5
    turn_rate_deg_s: float = 90.0
    laps: float = 1.0
    count: int = 1
    """Rovers of the fleet that drive this loop (each from its own phase)."""


@dataclass(frozen=True)
class NoiseSpec:
    """Sensor and label noise; all zero means a perfect sensor."""

    depth_sigma_per_m: float = 0.0
    depth_dropout: float = 0.0
    label_noise: float = 0.0
    rgb_sigma: float = 0.0
    pose_jitter_m: float = 0.0
    pose_jitter_deg: float = 0.0


@dataclass(frozen=True)
class LightingSpec:
    """Slow global illumination change as a per-channel RGB gain over time."""

    gain_amplitude: float = 0.0
    colour_shift: float = 0.0
    period_s: float = 30.0

    def gains(self, t_s: float) -> tuple[float, float, float]:
        """RGB gain at sensor time t_s (1, 1, 1 when lighting is constant)."""
        phase = 2.0 * math.pi * t_s / self.period_s
        common = 1.0 + self.gain_amplitude * math.sin(phase)
        return tuple(  # type: ignore[return-value]
            common + self.colour_shift * math.sin(phase + 2.0 * math.pi * c / 3.0)
            for c in range(3)
        )


@dataclass(frozen=True)
class DriftSpec:
    """Systematic odometry error accumulated along the path."""

    yaw_deg_per_m: float = 0.0
    xy_per_m: float = 0.0

    @property
    def enabled(self) -> bool:
        return self.yaw_deg_per_m != 0.0 or self.xy_per_m != 0.0


LOOP_CLOSURE_PUBLISH = ("map_T_odom", "trajectory")


@dataclass(frozen=True)
class LoopClosureSpec:
    """Periodic "SLAM" corrections (None: never): the true map<-odom valid from the closure on
    (`map_T_odom`), or the true map<-odom at keyframes since the last closure (`trajectory`)."""

    every_s: float | None = None
    publish: str = "map_T_odom"
    keyframe_every_s: float = 0.5


@dataclass(frozen=True)
class TransientWindow:
    """An object exists only for from_s <= t < to_s."""

    from_s: float
    to_s: float

    def contains(self, t_s: float) -> bool:
        return self.from_s <= t_s < self.to_s


@dataclass(frozen=True)
class ObjectSpec:
    """One object as configured, before events move it."""

    class_name: str
    centre_m: tuple[float, float]
    size_m: tuple[float, float, float]
    shape: str = "box"
    yaw_deg: float = 0.0
    base_z_m: float = 0.0
    transient: TransientWindow | None = None


@dataclass(frozen=True)
class MoveEvent:
    """At at_s the object `object_index` (the first of `class_name`) jumps to to_m."""

    at_s: float
    class_name: str
    object_index: int
    to_m: tuple[float, float]
    to_yaw_deg: float | None = None


@dataclass(frozen=True)
class RemoveEvent:
    """At at_s the object `object_index` (the first of `class_name`) leaves the room for good."""

    at_s: float
    class_name: str
    object_index: int


@dataclass(frozen=True)
class QuerySpec:
    """A natural-language query and the object class that answers it; an `absent` query asks
    for a class that is not in the scenario (its right answer is "not found")."""

    text: str
    class_name: str
    absent: bool = False


@dataclass(frozen=True)
class PlacedObject:
    """An object as it stands at one instant: after move events, with its presence."""

    index: int
    class_name: str
    centre_m: tuple[float, float]
    size_m: tuple[float, float, float]
    shape: str
    yaw_rad: float
    base_z_m: float
    present: bool

    @property
    def top_z_m(self) -> float:
        return self.base_z_m + self.size_m[2]

    def footprint_contains(self, x_m: Any, y_m: Any) -> Any:
        """Whether floor points (scalars or numpy arrays) lie under the object."""
        dx = x_m - self.centre_m[0]
        dy = y_m - self.centre_m[1]
        if self.shape == "cylinder":
            return dx * dx + dy * dy <= (self.size_m[0] / 2.0) ** 2
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        local_x = c * dx + s * dy
        local_y = -s * dx + c * dy
        return (abs(local_x) <= self.size_m[0] / 2.0) & (abs(local_y) <= self.size_m[1] / 2.0)

    def footprint_bounds(self) -> tuple[float, float, float, float]:
        """Axis-aligned (xmin, ymin, xmax, ymax) of the footprint on the floor."""
        if self.shape == "cylinder":
            r = self.size_m[0] / 2.0
            return (self.centre_m[0] - r, self.centre_m[1] - r,
                    self.centre_m[0] + r, self.centre_m[1] + r)
        c, s = abs(math.cos(self.yaw_rad)), abs(math.sin(self.yaw_rad))
        hx = (c * self.size_m[0] + s * self.size_m[1]) / 2.0
        hy = (s * self.size_m[0] + c * self.size_m[1]) / 2.0
        return (self.centre_m[0] - hx, self.centre_m[1] - hy,
                self.centre_m[0] + hx, self.centre_m[1] + hy)


@dataclass(frozen=True)
class Scenario:
    """A whole validated scenario (see the module docstring for the file format)."""

    name: str
    seed: int
    world: WorldSpec
    rover: RoverSpec
    camera: CameraSpec = CameraSpec()
    noise: NoiseSpec = NoiseSpec()
    lighting: LightingSpec = LightingSpec()
    drift: DriftSpec = DriftSpec()
    loop_closure: LoopClosureSpec = LoopClosureSpec()
    objects: tuple[ObjectSpec, ...] = ()
    events: tuple[MoveEvent, ...] = ()
    removals: tuple[RemoveEvent, ...] = ()
    queries: tuple[QuerySpec, ...] = ()
    class_colours: Mapping[str, tuple[int, int, int]] = field(default_factory=dict)

    @property
    def class_names(self) -> tuple[str, ...]:
        """Room classes first (floor 0, wall 1, ceiling 2), then object classes as they appear."""
        names = list(ROOM_CLASSES)
        for obj in self.objects:
            if obj.class_name not in names:
                names.append(obj.class_name)
        return tuple(names)

    def colour_of(self, class_name: str) -> tuple[int, int, int]:
        """The configured RGB colour of a class, else one derived from its name."""
        if class_name in self.class_colours:
            return self.class_colours[class_name]
        return default_colour(class_name)

    def placed_objects(self, t_s: float) -> tuple[PlacedObject, ...]:
        """Every configured object as it stands at sensor time t_s (absent ones included)."""
        centres = [obj.centre_m for obj in self.objects]
        yaws = [math.radians(obj.yaw_deg) for obj in self.objects]
        for event in sorted(self.events, key=lambda e: e.at_s):
            if event.at_s <= t_s:
                centres[event.object_index] = event.to_m
                if event.to_yaw_deg is not None:
                    yaws[event.object_index] = math.radians(event.to_yaw_deg)
        removed = {event.object_index for event in self.removals if event.at_s <= t_s}
        return tuple(
            PlacedObject(
                index=i, class_name=obj.class_name, centre_m=centres[i], size_m=obj.size_m,
                shape=obj.shape, yaw_rad=yaws[i], base_z_m=obj.base_z_m,
                present=((obj.transient is None or obj.transient.contains(t_s))
                         and i not in removed),
            )
            for i, obj in enumerate(self.objects)
        )


_ROOM_COLOURS: dict[str, tuple[int, int, int]] = {
    "floor": (150, 140, 125),
    "wall": (215, 210, 200),
    "ceiling": (235, 235, 230),
}


def default_colour(class_name: str) -> tuple[int, int, int]:
    """A saturated colour that depends only on the class name (stable across runs and machines)."""
    if class_name in _ROOM_COLOURS:
        return _ROOM_COLOURS[class_name]
    digest = hashlib.sha256(class_name.encode("utf-8")).digest()
    hue = digest[0] / 256.0 + digest[1] / 65536.0
    saturation = 0.55 + 0.35 * digest[2] / 255.0
    value = 0.55 + 0.4 * digest[3] / 255.0
    sector = int(hue * 6.0) % 6
    f = hue * 6.0 - math.floor(hue * 6.0)
    p = value * (1 - saturation)
    q = value * (1 - f * saturation)
    t = value * (1 - (1 - f) * saturation)
    r, g, b = [(value, t, p), (q, value, p), (p, value, t),
               (p, q, value), (t, p, value), (value, p, q)][sector]
    return (round(r * 255), round(g * 255), round(b * 255))


def _parse_world(table: _Table) -> WorldSpec:
    size = table.vector("size_m", 2, required=True)
    world = WorldSpec(size_m=(size[0], size[1]),
                      wall_height_m=table.number("wall_height_m", 2.5))
    table.finish()
    _check(size[0] > 0 and size[1] > 0, "world.size_m must be positive")
    _check(world.wall_height_m > 0, "world.wall_height_m must be positive")
    return world


def _parse_camera(table: _Table, world: WorldSpec) -> CameraSpec:
    camera = CameraSpec(
        width=table.integer("width", 160), height=table.integer("height", 120),
        hfov_deg=table.number("hfov_deg", 70.0), height_m=table.number("height_m", 0.5),
        pitch_deg=table.number("pitch_deg", -10.0), fps=table.number("fps", 10.0),
        max_depth_m=table.number("max_depth_m", 10.0),
    )
    table.finish()
    _check(camera.width >= 2 and camera.height >= 2, "camera width and height must be >= 2")
    _check(1.0 <= camera.hfov_deg <= 170.0, "camera.hfov_deg must lie in [1, 170]")
    _check(0.0 < camera.height_m < world.wall_height_m,
           "camera.height_m must lie between the floor and the ceiling")
    _check(-89.0 <= camera.pitch_deg <= 89.0, "camera.pitch_deg must lie in [-89, 89]")
    _check(camera.fps > 0, "camera.fps must be positive")
    _check(camera.max_depth_m > 0, "camera.max_depth_m must be positive")
    return camera


def _parse_rover(table: _Table, world: WorldSpec) -> RoverSpec:
    raw = table.raw("waypoints_m", required=True)
    if not isinstance(raw, list) or len(raw) < 2:
        raise ScenarioError("rover.waypoints_m must be a list of at least 2 [x, y] points")
    points: list[tuple[float, float]] = []
    for i, point in enumerate(raw):
        if (not isinstance(point, list) or len(point) != 2
                or not all(isinstance(v, int | float) and not isinstance(v, bool)
                           and math.isfinite(v) for v in point)):
            raise ScenarioError(f"rover.waypoints_m[{i}] must be [x, y] in metres")
        x, y = float(point[0]), float(point[1])
        _check(0.0 < x < world.size_m[0] and 0.0 < y < world.size_m[1],
               f"rover.waypoints_m[{i}] = {point} lies outside the room")
        points.append((x, y))
    if points[-1] == points[0]:
        points.pop()  # the loop closes itself
    _check(len(points) >= 2, "rover.waypoints_m must hold at least 2 distinct points")
    for a, b in zip(points, [*points[1:], points[0]], strict=True):
        _check(a != b, f"rover.waypoints_m repeats {list(a)}: consecutive points must differ")
    rover = RoverSpec(
        waypoints_m=tuple(points), speed_mps=table.number("speed_mps", 0.5),
        turn_rate_deg_s=table.number("turn_rate_deg_s", 90.0), laps=table.number("laps", 1.0),
        count=table.integer("count", 1),
    )
    table.finish()
    _check(rover.speed_mps > 0, "rover.speed_mps must be positive")
    _check(rover.turn_rate_deg_s > 0, "rover.turn_rate_deg_s must be positive")
    _check(rover.laps > 0, "rover.laps must be positive")
    _check(1 <= rover.count <= MAX_SIM_ROVERS, f"rover.count must lie in [1, {MAX_SIM_ROVERS}]")
    return rover


def _parse_noise(table: _Table) -> NoiseSpec:
    noise = NoiseSpec(
        depth_sigma_per_m=table.number("depth_sigma_per_m", 0.0),
        depth_dropout=table.number("depth_dropout", 0.0),
        label_noise=table.number("label_noise", 0.0),
        rgb_sigma=table.number("rgb_sigma", 0.0),
        pose_jitter_m=table.number("pose_jitter_m", 0.0),
        pose_jitter_deg=table.number("pose_jitter_deg", 0.0),
    )
    table.finish()
    _check(noise.depth_sigma_per_m >= 0, "noise.depth_sigma_per_m must be >= 0")
    _check(0.0 <= noise.depth_dropout < 1.0, "noise.depth_dropout must lie in [0, 1)")
    _check(0.0 <= noise.label_noise <= 1.0, "noise.label_noise must lie in [0, 1]")
    _check(noise.rgb_sigma >= 0, "noise.rgb_sigma must be >= 0")
    _check(noise.pose_jitter_m >= 0 and noise.pose_jitter_deg >= 0,
           "noise.pose_jitter_m and noise.pose_jitter_deg must be >= 0")
    return noise


def _parse_lighting(table: _Table) -> LightingSpec:
    lighting = LightingSpec(
        gain_amplitude=table.number("gain_amplitude", 0.0),
        colour_shift=table.number("colour_shift", 0.0),
        period_s=table.number("period_s", 30.0),
    )
    table.finish()
    _check(lighting.gain_amplitude >= 0 and lighting.colour_shift >= 0,
           "lighting.gain_amplitude and lighting.colour_shift must be >= 0")
    _check(lighting.gain_amplitude + lighting.colour_shift < 1.0,
           "lighting.gain_amplitude + lighting.colour_shift must stay below 1 (no negative gain)")
    _check(lighting.period_s > 0, "lighting.period_s must be positive")
    return lighting


def _parse_drift(table: _Table) -> DriftSpec:
    drift = DriftSpec(yaw_deg_per_m=table.number("yaw_deg_per_m", 0.0),
                      xy_per_m=table.number("xy_per_m", 0.0))
    table.finish()
    _check(abs(drift.xy_per_m) < 0.5, "drift.xy_per_m must lie in (-0.5, 0.5)")
    return drift


def _parse_loop_closure(table: _Table) -> LoopClosureSpec:
    every = table.number("every_s") if table.has("every_s") else None
    publish = table.text("publish", "map_T_odom")
    keyframe = table.number("keyframe_every_s", 0.5)
    table.finish()
    _check(every is None or every > 0, "loop_closure.every_s must be positive")
    _check(publish in LOOP_CLOSURE_PUBLISH,
           f"loop_closure.publish must be one of {', '.join(LOOP_CLOSURE_PUBLISH)}")
    _check(keyframe > 0, "loop_closure.keyframe_every_s must be positive")
    return LoopClosureSpec(every_s=every, publish=publish, keyframe_every_s=keyframe)


def _parse_colours(table: _Table, data: Mapping[str, Any]) -> dict[str, tuple[int, int, int]]:
    colours: dict[str, tuple[int, int, int]] = {}
    for name in data:
        rgb = table.vector(name, 3)
        _check(all(0 <= v <= 255 and v == int(v) for v in rgb),
               f"class_colours.{name} must be three integers in [0, 255]")
        colours[name] = (int(rgb[0]), int(rgb[1]), int(rgb[2]))
    table.finish()
    return colours


def _parse_object(table: _Table, world: WorldSpec) -> ObjectSpec:
    where = table._where
    class_name = table.text("class", required=True).strip()
    _check(class_name not in ROOM_CLASSES, f"{where}: class '{class_name}' is reserved")
    centre = table.vector("center_m", 2, required=True)
    size = table.vector("size_m", 3, required=True)
    shape = table.text("shape", "box")
    transient = None
    if table.has("transient"):
        window = table.table("transient")
        transient = TransientWindow(from_s=window.number("from_s", required=True),
                                    to_s=window.number("to_s", required=True))
        window.finish()
        _check(transient.from_s < transient.to_s, f"{where}.transient: from_s must be < to_s")
    obj = ObjectSpec(
        class_name=class_name, centre_m=(centre[0], centre[1]), size_m=(size[0], size[1], size[2]),
        shape=shape, yaw_deg=table.number("yaw_deg", 0.0),
        base_z_m=table.number("base_z_m", 0.0), transient=transient,
    )
    table.finish()
    _check(shape in SHAPES, f"{where}.shape must be one of {', '.join(SHAPES)}, got '{shape}'")
    _check(all(v > 0 for v in size), f"{where}.size_m must be positive")
    if shape == "cylinder":
        _check(math.isclose(size[0], size[1]),
               f"{where}: a cylinder needs size_m[0] == size_m[1] (its diameter)")
        _check(obj.yaw_deg == 0.0, f"{where}: yaw_deg has no meaning for a cylinder")
    _check(obj.base_z_m >= 0, f"{where}.base_z_m must be >= 0")
    _check(obj.base_z_m + size[2] <= world.wall_height_m,
           f"{where}: the object reaches above the ceiling")
    _check_inside_room(_placed(obj, 0, obj.centre_m, math.radians(obj.yaw_deg)), world, where)
    return obj


def _placed(obj: ObjectSpec, index: int, centre_m: tuple[float, float],
            yaw_rad: float) -> PlacedObject:
    return PlacedObject(index=index, class_name=obj.class_name, centre_m=centre_m,
                        size_m=obj.size_m, shape=obj.shape, yaw_rad=yaw_rad,
                        base_z_m=obj.base_z_m, present=True)


def _check_inside_room(placed: PlacedObject, world: WorldSpec, where: str) -> None:
    xmin, ymin, xmax, ymax = placed.footprint_bounds()
    eps = 1e-9
    _check(xmin >= -eps and ymin >= -eps and xmax <= world.size_m[0] + eps
           and ymax <= world.size_m[1] + eps,
           f"{where}: the object at {list(placed.centre_m)} does not fit inside the room "
           f"{list(world.size_m)}")


def _parse_event(table: _Table, objects: tuple[ObjectSpec, ...],
                 world: WorldSpec) -> MoveEvent | RemoveEvent:
    where = table._where
    at_s = table.number("at_s", required=True)
    if table.has("remove"):
        _check(not table.has("move"), f"{where}: an event either moves or removes an object")
        target = table.text("remove").strip()
        table.finish()
        _check(at_s >= 0, f"{where}.at_s must be >= 0")
        index = next((i for i, obj in enumerate(objects) if obj.class_name == target), None)
        if index is None:
            raise ScenarioError(f"{where}: no object of class '{target}' to remove")
        return RemoveEvent(at_s=at_s, class_name=target, object_index=index)
    target = table.text("move", required=True).strip()
    to_m = table.vector("to_m", 2, required=True)
    to_yaw = table.number("to_yaw_deg") if table.has("to_yaw_deg") else None
    table.finish()
    _check(at_s >= 0, f"{where}.at_s must be >= 0")
    index = next((i for i, obj in enumerate(objects) if obj.class_name == target), None)
    if index is None:
        raise ScenarioError(f"{where}: no object of class '{target}' to move")
    obj = objects[index]
    _check(to_yaw is None or obj.shape == "box", f"{where}: only boxes take to_yaw_deg")
    yaw = math.radians(obj.yaw_deg if to_yaw is None else to_yaw)
    _check_inside_room(_placed(obj, index, (to_m[0], to_m[1]), yaw), world, where)
    return MoveEvent(at_s=at_s, class_name=target, object_index=index, to_m=(to_m[0], to_m[1]),
                     to_yaw_deg=to_yaw)


def _check_path_clear(scenario: Scenario) -> None:
    """The camera must never stand inside an object, wherever events put it."""
    poses: list[PlacedObject] = []
    for i, obj in enumerate(scenario.objects):
        poses.append(_placed(obj, i, obj.centre_m, math.radians(obj.yaw_deg)))
    for event in scenario.events:
        obj = scenario.objects[event.object_index]
        yaw = obj.yaw_deg if event.to_yaw_deg is None else event.to_yaw_deg
        poses.append(_placed(obj, event.object_index, event.to_m, math.radians(yaw)))
    points = scenario.rover.waypoints_m
    for a, b in zip(points, [*points[1:], points[0]], strict=True):
        steps = max(1, math.ceil(math.dist(a, b) / _PATH_SAMPLE_STEP_M))
        for k in range(steps + 1):
            x = a[0] + (b[0] - a[0]) * k / steps
            y = a[1] + (b[1] - a[1]) * k / steps
            for placed in poses:
                if placed.footprint_contains(x, y):
                    raise ScenarioError(
                        f"the rover path passes through the {placed.class_name} at "
                        f"{list(placed.centre_m)} (near [{x:.2f}, {y:.2f}])")


def parse_scenario(data: Mapping[str, Any]) -> Scenario:
    """A validated Scenario from a parsed TOML document."""
    top = _Table(data, "")
    name = top.text("name", required=True)
    seed = top.integer("seed", 0)
    _check(seed >= 0, "seed must be >= 0")
    if not top.has("world"):
        raise ScenarioError("scenario: missing table [world]")
    if not top.has("rover"):
        raise ScenarioError("scenario: missing table [rover]")
    world = _parse_world(top.table("world"))
    camera = _parse_camera(top.table("camera"), world)
    rover = _parse_rover(top.table("rover"), world)
    noise = _parse_noise(top.table("noise"))
    lighting = _parse_lighting(top.table("lighting"))
    drift = _parse_drift(top.table("drift"))
    loop_closure = _parse_loop_closure(top.table("loop_closure"))
    colour_data = data.get("class_colours", {})
    colours = _parse_colours(top.table("class_colours"),
                             colour_data if isinstance(colour_data, Mapping) else {})
    objects = tuple(_parse_object(t, world) for t in top.tables("objects"))
    parsed = [_parse_event(t, objects, world) for t in top.tables("events")]
    events = tuple(e for e in parsed if isinstance(e, MoveEvent))
    removals = tuple(e for e in parsed if isinstance(e, RemoveEvent))
    _check(len({e.object_index for e in removals}) == len(removals),
           "an object can be removed only once")
    known = {obj.class_name for obj in objects}
    queries = []
    for table in top.tables("queries"):
        absent = table.raw("absent", False)
        _check(isinstance(absent, bool), f"{table._where}.absent must be true or false")
        query = QuerySpec(text=table.text("text", required=True),
                          class_name=table.text("class", required=True).strip(), absent=absent)
        table.finish()
        if absent:
            _check(query.class_name not in known and query.class_name not in ROOM_CLASSES,
                   f"absent query '{query.text}': class '{query.class_name}' is in the scenario")
        else:
            _check(query.class_name in known,
                   f"query '{query.text}': no object of class '{query.class_name}' in the "
                   "scenario")
        queries.append(query)
    top.finish()
    scenario = Scenario(
        name=name, seed=seed, world=world, camera=camera, rover=rover, noise=noise,
        lighting=lighting, drift=drift, loop_closure=loop_closure, objects=objects, events=events,
        removals=removals, queries=tuple(queries), class_colours=colours,
    )
    _check_path_clear(scenario)
    return scenario


def scenario_from_toml(text: str) -> Scenario:
    """Parse and validate a scenario from TOML text."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"not valid TOML: {exc}") from exc
    return parse_scenario(data)


def shipped_scenarios() -> tuple[str, ...]:
    """Names of the scenarios shipped in crossmaps/scenarios/."""
    folder = resources.files("crossmaps") / "scenarios"
    return tuple(sorted(entry.name.removesuffix(".toml") for entry in folder.iterdir()
                        if entry.name.endswith(".toml")))


def load_scenario(source: str | Path) -> Scenario:
    """A scenario from a TOML file path, or by the name of a shipped one ("office-noisy")."""
    path = Path(source)
    if path.suffix != ".toml" and path.parent == Path(".") and not path.exists():
        if str(source) not in shipped_scenarios():
            raise ScenarioError(f"no shipped scenario '{source}' (have: "
                                f"{', '.join(shipped_scenarios())})")
        text = (resources.files("crossmaps") / "scenarios" / f"{source}.toml").read_text("utf-8")
        logger.debug("loading shipped scenario %s", source)
        return scenario_from_toml(text)
    try:
        text = path.read_text("utf-8")
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {path}: {exc}") from exc
    return scenario_from_toml(text)
