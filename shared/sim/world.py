"""The simulated rover: drives the scenario's waypoint loop and yields sensor frames with poses.

Motion: the waypoints form a closed loop; the rover drives each edge at speed_mps and turns in
place at each waypoint at turn_rate_deg_s, for `laps` laps. Frames come at the camera's fps with
stamp_s = seq / fps. Rover i of N starts i / N of a loop duration ahead, so a fleet spreads
around the room (rovers do not see one another).

Frames (REP 103/105): every rover has its own odom frame, placed in the map by a fixed, known
transform (`initial_map_T_odom`: identity for rover 0, a distinct planar offset for the others)
that a deployment config would hold. Odometry integrates the true motion with the scenario's
drift (a heading bias and a scale error per metre driven), so with drift the true map<-odom
(`map_T_odom_true`) wanders while odom stays continuous; per-frame pose jitter is measurement
noise on top and is not part of map<-odom. Loop closures come every `loop_closure.every_s`
seconds and publish either the true map<-odom at the closure as `correction` (valid from the
closure's stamp on), or, with `publish = "trajectory"`, the true map<-odom at keyframes (every
`keyframe_every_s`, and the closure itself) since the previous closure as `trajectory`: what a
pose-graph optimiser knows after closing the loop. Without drift and jitter,
map_T_odom_true @ odom_T_camera is the exact camera pose used to render.

Determinism: all noise of frame `seq` comes from numpy Generators seeded with
(scenario seed, rover index, seq, stream), so frames are identical run to run and can be rendered
in any order.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from crossmaps.shared.geometry import Intrinsics, se2_matrix
from crossmaps.shared.sim.render import Renderer, apply_sensor_model, base_T_camera
from crossmaps.shared.sim.scenario import (
    PlacedObject,
    Scenario,
    ScenarioError,
    load_scenario,
)

logger = logging.getLogger(__name__)

_RENDER_STREAM = 0
_JITTER_STREAM = 1


@dataclass(frozen=True)
class SimFrame:
    """One simulated RGB-D frame with what the rover believes and what is true."""

    seq: int
    stamp_s: float
    rgb: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    class_image: NDArray[np.int32]
    class_names: tuple[str, ...]
    intrinsics: Intrinsics
    odom_T_camera: NDArray[np.float64]
    """Camera optical frame -> this rover's odom frame, as odometry believes (drift, jitter)."""
    map_T_odom_true: NDArray[np.float64]
    """Ground-truth placement of this rover's odom frame in the map at this frame."""
    correction: NDArray[np.float64] | None
    """map<-odom published at this frame by a loop closure, else None."""
    trajectory: tuple[tuple[float, NDArray[np.float64]], ...] | None = None
    """(stamp, true map<-odom) at keyframes since the last closure, published at this frame by
    a loop closure of a `trajectory` scenario, else None."""


def odom_offset(rover_index: int) -> NDArray[np.float64]:
    """The fixed map<-odom of rover i at start: identity for rover 0, distinct for the others."""
    return se2_matrix(1.5 * rover_index, -0.75 * rover_index, math.radians(30.0 * rover_index))


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class _Leg:
    """A drive (straight, fixed heading) or a turn in place, starting at start_s."""

    start_s: float
    duration_s: float
    from_xy: tuple[float, float]
    to_xy: tuple[float, float]
    from_yaw: float
    to_yaw: float


class _Loop:
    """The closed waypoint loop as timed legs; pose(t) for any t (periodic)."""

    def __init__(self, waypoints: tuple[tuple[float, float], ...], speed_mps: float,
                 turn_rate_deg_s: float) -> None:
        turn_rate = math.radians(turn_rate_deg_s)
        points = [*waypoints, waypoints[0]]
        headings = [math.atan2(b[1] - a[1], b[0] - a[0]) for a, b in itertools.pairwise(points)]
        legs: list[_Leg] = []
        t, yaw = 0.0, headings[0]
        for i, heading in enumerate(headings):
            a, b = points[i], points[i + 1]
            duration = math.dist(a, b) / speed_mps
            legs.append(_Leg(t, duration, a, b, yaw, yaw))
            t += duration
            turn = _wrap(headings[(i + 1) % len(headings)] - heading)
            if turn != 0.0:
                duration = abs(turn) / turn_rate
                legs.append(_Leg(t, duration, b, b, yaw, yaw + turn))
                t += duration
                yaw += turn
        self.legs = tuple(legs)
        self.duration_s = t
        self.lap_yaw = yaw - headings[0]  # +-2 pi per lap for a loop that winds once

    def pose(self, t_s: float) -> tuple[float, float, float]:
        """(x, y, yaw) at time t_s; yaw keeps winding from lap to lap so it stays continuous."""
        lap, within = divmod(t_s, self.duration_s)
        leg = self.legs[-1]
        for candidate in self.legs:
            if within < candidate.start_s + candidate.duration_s:
                leg = candidate
                break
        f = min(1.0, max(0.0, (within - leg.start_s) / leg.duration_s))
        x = leg.from_xy[0] + f * (leg.to_xy[0] - leg.from_xy[0])
        y = leg.from_xy[1] + f * (leg.to_xy[1] - leg.from_xy[1])
        yaw = leg.from_yaw + f * (leg.to_yaw - leg.from_yaw) + lap * self.lap_yaw
        return x, y, yaw


def loop_duration_s(waypoints_m: tuple[tuple[float, float], ...], speed_mps: float,
                    turn_rate_deg_s: float) -> float:
    """Seconds of one lap of a closed waypoint loop: its drives and its turns in place."""
    return _Loop(waypoints_m, speed_mps, turn_rate_deg_s).duration_s


class SimWorld:
    """Simulated frames of one rover of a fleet driving a scenario; iterate for every frame."""

    def __init__(self, scenario: Scenario | str | Path, rover_index: int = 0,
                 rover_count: int = 1) -> None:
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario)
        if rover_count < 1 or not 0 <= rover_index < rover_count:
            raise ScenarioError(f"rover_index {rover_index} must lie in [0, {rover_count})")
        self.scenario = scenario
        self.rover_index = rover_index
        self.rover_count = rover_count
        camera = scenario.camera
        self.class_names = scenario.class_names
        self._renderer = Renderer(camera, scenario.world, self.class_names,
                                  [scenario.colour_of(name) for name in self.class_names])
        self.intrinsics = self._renderer.intrinsics
        self._base_T_camera = base_T_camera(camera)
        loop = _Loop(scenario.rover.waypoints_m, scenario.rover.speed_mps,
                     scenario.rover.turn_rate_deg_s)
        self._frame_count = max(1, math.floor(scenario.rover.laps * loop.duration_s * camera.fps
                                              + 1e-9))
        phase_s = loop.duration_s * rover_index / rover_count
        self._map_T_base = [se2_matrix(*loop.pose(phase_s + seq / camera.fps))
                            for seq in range(self._frame_count)]
        self._odom_T_base = self._integrate_odometry()
        closures = self._loop_closure_frames()
        if scenario.loop_closure.publish == "trajectory":
            self._corrections: dict[int, NDArray[np.float64]] = {}
            self._trajectories = self._closure_trajectories(sorted(closures))
        else:
            self._corrections, self._trajectories = closures, {}
        logger.debug("sim world %s rover %d/%d: %d frames over %.1f s", scenario.name,
                     rover_index, rover_count, self._frame_count, self._frame_count / camera.fps)

    @property
    def frame_count(self) -> int:
        return self._frame_count

    @property
    def initial_map_T_odom(self) -> NDArray[np.float64]:
        """The configured map<-odom of this rover, what a deployment config would hold."""
        return odom_offset(self.rover_index)

    def stamp_of(self, seq: int) -> float:
        return seq / self.scenario.camera.fps

    def map_T_base_true(self, seq: int) -> NDArray[np.float64]:
        """True rover body pose in the map at frame seq."""
        return self._map_T_base[self._check_seq(seq)].copy()

    def map_T_camera_true(self, seq: int) -> NDArray[np.float64]:
        """True optical-frame pose in the map at frame seq (the pose the frame is rendered from)."""
        return self._map_T_base[self._check_seq(seq)] @ self._base_T_camera

    def map_T_odom_true(self, seq: int) -> NDArray[np.float64]:
        """True placement of this rover's odom in the map at frame seq (jitter excluded)."""
        seq = self._check_seq(seq)
        return self._map_T_base[seq] @ np.linalg.inv(self._odom_T_base[seq])

    def objects_at(self, t_s: float) -> tuple[PlacedObject, ...]:
        """Every object of the scenario at time t_s, after moves, with `present` for transients."""
        return self.scenario.placed_objects(t_s)

    def class_footprint(self, class_name: str, t_s: float,
                        resolution_m: float) -> frozenset[tuple[int, int]]:
        """Map cells (ix, iy) = floor(xy / resolution_m) under the present instances of a class
        at t_s: cells whose centre lies in a footprint, plus the cell holding each instance's
        centre so that objects smaller than a cell still count."""
        if class_name not in self.class_names:
            raise ScenarioError(f"no class '{class_name}' in scenario {self.scenario.name}")
        if not resolution_m > 0:
            raise ValueError("resolution_m must be positive")
        cells: set[tuple[int, int]] = set()
        for obj in self.objects_at(t_s):
            if obj.class_name != class_name or not obj.present:
                continue
            xmin, ymin, xmax, ymax = obj.footprint_bounds()
            ix = np.arange(math.floor(xmin / resolution_m), math.floor(xmax / resolution_m) + 1)
            iy = np.arange(math.floor(ymin / resolution_m), math.floor(ymax / resolution_m) + 1)
            gx, gy = np.meshgrid(ix, iy, indexing="ij")
            inside = obj.footprint_contains((gx + 0.5) * resolution_m, (gy + 0.5) * resolution_m)
            cells.update(zip(gx[inside].tolist(), gy[inside].tolist(), strict=True))
            cells.add((math.floor(obj.centre_m[0] / resolution_m),
                       math.floor(obj.centre_m[1] / resolution_m)))
        return frozenset(cells)

    def frame(self, seq: int) -> SimFrame:
        """Render frame seq (any order; the result depends only on scenario, rover and seq)."""
        seq = self._check_seq(seq)
        scenario = self.scenario
        stamp = self.stamp_of(seq)
        render_rng = np.random.default_rng([scenario.seed, self.rover_index, seq, _RENDER_STREAM])
        view = self._renderer.render(self.map_T_camera_true(seq), self.objects_at(stamp))
        view = apply_sensor_model(view, scenario.noise, scenario.lighting.gains(stamp), render_rng)
        correction = self._corrections.get(seq)
        trajectory = self._trajectories.get(seq)
        return SimFrame(
            seq=seq, stamp_s=stamp, rgb=view.rgb, depth_m=view.depth_m,
            class_image=view.class_image, class_names=self.class_names,
            intrinsics=self.intrinsics,
            odom_T_camera=self._believed_odom_T_base(seq) @ self._base_T_camera,
            map_T_odom_true=self.map_T_odom_true(seq),
            correction=None if correction is None else correction.copy(),
            trajectory=None if trajectory is None else tuple(
                (stamp, pose.copy()) for stamp, pose in trajectory),
        )

    def __iter__(self) -> Iterator[SimFrame]:
        for seq in range(self._frame_count):
            yield self.frame(seq)

    def __len__(self) -> int:
        return self._frame_count

    def _check_seq(self, seq: int) -> int:
        if not 0 <= seq < self._frame_count:
            raise IndexError(f"frame {seq} outside [0, {self._frame_count})")
        return seq

    def _integrate_odometry(self) -> list[NDArray[np.float64]]:
        """Odometry poses: the true body-frame increments with the drift model applied."""
        drift = self.scenario.drift
        poses = [np.linalg.inv(self.initial_map_T_odom) @ self._map_T_base[0]]
        yaw_bias = math.radians(drift.yaw_deg_per_m)
        for prev, cur in itertools.pairwise(self._map_T_base):
            delta = np.linalg.inv(prev) @ cur
            dx, dy = delta[0, 3], delta[1, 3]
            dyaw = math.atan2(delta[1, 0], delta[0, 0])
            dist = math.hypot(dx, dy)
            scale = 1.0 + drift.xy_per_m
            poses.append(poses[-1] @ se2_matrix(scale * dx, scale * dy, dyaw + yaw_bias * dist))
        return poses

    def _believed_odom_T_base(self, seq: int) -> NDArray[np.float64]:
        noise = self.scenario.noise
        pose = self._odom_T_base[seq]
        if noise.pose_jitter_m == 0 and noise.pose_jitter_deg == 0:
            return pose.copy()
        rng = np.random.default_rng([self.scenario.seed, self.rover_index, seq, _JITTER_STREAM])
        jx, jy = rng.normal(0.0, noise.pose_jitter_m, 2) if noise.pose_jitter_m else (0.0, 0.0)
        jyaw = (rng.normal(0.0, math.radians(noise.pose_jitter_deg))
                if noise.pose_jitter_deg else 0.0)
        return pose @ se2_matrix(float(jx), float(jy), float(jyaw))

    def _closure_trajectories(self, closures: list[int]
                              ) -> dict[int, tuple[tuple[float, NDArray[np.float64]], ...]]:
        """Closure seq -> (stamp, true map<-odom) at the keyframes since the previous closure
        (the first frame for the first), the closure's own frame last."""
        step = self.scenario.loop_closure.keyframe_every_s
        out = {}
        previous = 0
        for seq in closures:
            keyframes, next_at = [], self.stamp_of(previous)
            for k in range(previous, seq + 1):
                if self.stamp_of(k) >= next_at - 1e-9 or k == seq:
                    keyframes.append((self.stamp_of(k), self.map_T_odom_true(k)))
                    next_at = self.stamp_of(k) + step
            out[seq] = tuple(keyframes)
            previous = seq
        return out

    def _loop_closure_frames(self) -> dict[int, NDArray[np.float64]]:
        """Frame seq -> true map<-odom at the first frame of each every_s period but the first."""
        every = self.scenario.loop_closure.every_s
        if every is None:
            return {}
        out: dict[int, NDArray[np.float64]] = {}
        for seq in range(1, self._frame_count):
            if math.floor(self.stamp_of(seq) / every + 1e-9) > math.floor(
                    self.stamp_of(seq - 1) / every + 1e-9):
                out[seq] = self.map_T_odom_true(seq)
        return out
