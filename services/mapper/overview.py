"""What an operator sees of the map beside answers: where each rover is and has been, and the
LTM's landmarks.

Trajectories are kept in each rover's odom frame, as its evidence is (fleet.py): the camera
position and heading of every fused frame, thinned to one point per `min_step_m` of travel or
`min_turn_rad` of turn. They are placed in the map frame only when asked, through the rover's
current map <- odom, so a correction moves a rover's track with its evidence.

Landmarks are the LTM's cells composed in the map frame the way a query composes them: where
several rovers' LTM cells fall in one map cell their weights add and their viewpoint masks OR
(rotated into the map frame), and the confidence is `rules.cell_confidence` of that sum.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from crossmaps.services.mapper import rules
from crossmaps.services.mapper.fleet import FleetMap
from crossmaps.shared.geometry import cell_centre, cell_of, yaw_of

TRACK_POINTS = 2000
"""Thinned points kept per rover (the oldest go first)."""
MIN_STEP_M = 0.05
MIN_TURN_RAD = math.radians(10.0)


def camera_heading(pose: NDArray[np.floating]) -> float:
    """Heading about z of a camera's viewing direction (its optical z axis) in the pose's
    frame; a camera looking straight down keeps the heading of its image's up (-y) axis."""
    forward = np.asarray(pose, np.float64)[:3, 2]
    if math.hypot(forward[0], forward[1]) < 1e-6:
        up = -np.asarray(pose, np.float64)[:3, 1]
        return math.atan2(up[1], up[0])
    return math.atan2(forward[1], forward[0])


@dataclass(frozen=True)
class PlacedTrack:
    """A rover's track in the map frame: its newest pose, then up to n thinned points."""

    rover_id: str
    stamp_s: float
    x_m: float
    y_m: float
    yaw_rad: float
    points_m: NDArray[np.float64]
    """(n, 2) map-frame x, y, oldest first; the newest pose is the last point."""


class Trajectories:
    """Every rover's camera track in its odom frame, thinned, bounded, newest pose always kept."""

    def __init__(self, max_points: int = TRACK_POINTS, min_step_m: float = MIN_STEP_M,
                 min_turn_rad: float = MIN_TURN_RAD) -> None:
        if max_points < 2:
            raise ValueError("max_points >= 2")
        self.max_points, self.min_step_m, self.min_turn_rad = max_points, min_step_m, min_turn_rad
        self._kept: dict[str, deque[tuple[float, float, float, float]]] = {}
        """Per rover, thinned (stamp_s, x_m, y_m, yaw_rad) in odom."""
        self._newest: dict[str, tuple[float, float, float, float]] = {}
        self._unsaved: list[tuple[str, float, float, float, float]] = []
        """Kept points not yet handed to the map file (`take_unsaved`)."""

    def record(self, rover_id: str, stamp_s: float, odom_T_camera: NDArray[np.floating]) -> None:
        """One fused frame's camera pose; frames older than the rover's newest only extend the
        thinned track when they move or turn enough (their order is the order fused)."""
        pose = np.asarray(odom_T_camera, np.float64)
        point = (float(stamp_s), float(pose[0, 3]), float(pose[1, 3]), camera_heading(pose))
        kept = self._kept.setdefault(rover_id, deque(maxlen=self.max_points))
        newest = self._newest.get(rover_id)
        if newest is None or stamp_s >= newest[0]:
            self._newest[rover_id] = point
        if kept:
            _, x, y, yaw = kept[-1]
            turn = abs(math.remainder(point[3] - yaw, 2 * math.pi))
            if math.hypot(point[1] - x, point[2] - y) < self.min_step_m \
                    and turn < self.min_turn_rad:
                return
        kept.append(point)
        self._unsaved.append((rover_id, *point))

    def take_unsaved(self) -> list[tuple[str, float, float, float, float]]:
        """The points kept since the last call, as (rover_id, stamp_s, x_m, y_m, yaw_rad) rows
        for the map file (thinned: a rover standing still adds none; the newest pose is
        within a step or a turn of the last kept point)."""
        rows, self._unsaved = self._unsaved, []
        return rows

    def restore(self, rover_id: str, points: list[tuple[float, float, float, float]]) -> None:
        """A rover's track as a map file kept it, oldest first (its last point the newest)."""
        if not points:
            return
        kept = self._kept.setdefault(rover_id, deque(maxlen=self.max_points))
        kept.extend(points)
        self._newest[rover_id] = points[-1]

    def rovers(self) -> list[str]:
        return list(self._newest)

    def placed(self, rover_id: str,
               map_T_odom: NDArray[np.floating] | Callable[[float], NDArray[np.floating]],
               max_points: int) -> PlacedTrack:
        """The rover's track in the map: the last `max_points` - 1 thinned points and the
        newest pose, each through `map_T_odom`, one transform for all or, given a function of
        the stamp, the placement of its own time (`submaps.Track.map_T_odom_at`: a pose
        placed by today's transform would stray from the evidence fused at its time by the
        drift corrected since)."""
        stamp, x, y, yaw = self._newest[rover_id]
        kept = list(self._kept.get(rover_id, ()))[-max(0, max_points - 1):] if max_points > 1 \
            else []
        if kept and kept[-1][0] == stamp and (kept[-1][1], kept[-1][2]) == (x, y):
            kept.pop()
        points = [*kept, (stamp, x, y, yaw)]
        at = map_T_odom if callable(map_T_odom) else (lambda _, fixed=map_T_odom: fixed)
        transforms = [np.asarray(at(p[0]), np.float64) for p in points]
        placed = np.array([t[:2, :2] @ (p[1], p[2]) + t[:2, 3]
                           for p, t in zip(points, transforms, strict=True)], np.float64)
        return PlacedTrack(rover_id=rover_id, stamp_s=stamp, x_m=float(placed[-1, 0]),
                           y_m=float(placed[-1, 1]),
                           yaw_rad=math.remainder(yaw + yaw_of(transforms[-1]), 2 * math.pi),
                           points_m=placed)


@dataclass(frozen=True)
class LandmarkCells:
    """The LTM's cells in the map frame and their composed confidence."""

    cells: NDArray[np.int64]
    """(n, 2) map cells, sorted by (iy, ix)."""
    confidence: NDArray[np.float32]
    resolution_m: float

    def __len__(self) -> int:
        return int(self.cells.shape[0])

    def centres_m(self) -> NDArray[np.float64]:
        return cell_centre(self.cells, self.resolution_m)

    def raster(self) -> tuple[tuple[float, float], NDArray[np.float32]]:
        """(origin_m of the lower-left cell's corner, height x width confidence grid; NaN
        where the LTM holds nothing). Row 0 is the lowest y, as heatmaps."""
        if len(self) == 0:
            return (0.0, 0.0), np.zeros((0, 0), np.float32)
        lo = self.cells.min(axis=0)
        hi = self.cells.max(axis=0)
        grid = np.full((int(hi[1] - lo[1] + 1), int(hi[0] - lo[0] + 1)), np.nan, np.float32)
        rel = self.cells - lo
        grid[rel[:, 1], rel[:, 0]] = self.confidence
        return (float(lo[0] * self.resolution_m), float(lo[1] * self.resolution_m)), grid


def landmarks(fleet: FleetMap) -> LandmarkCells:
    """Every rover's LTM cells that hold a landmark (a retired one's slot stays, emptied),
    placed in the map and composed (weights add, masks OR)."""
    fusion = fleet.config.fusion
    res = fusion.resolution_m
    cells, weights, masks = [], [], []
    for rover in fleet.rovers.values():
        for layer, map_T_odom in rover.layers("ltm"):
            if map_T_odom is None:
                continue  # an unplaced rover's evidence answers nothing
            shift = round(yaw_of(map_T_odom) / (2.0 * math.pi / fusion.viewpoint_bins))
            for chunk in layer:
                held = np.flatnonzero(chunk.s_norm[:chunk.size] > 0)  # not retired, emptied
                if held.size == 0:
                    continue
                centres = cell_centre(chunk.cells()[held], res)
                moved = centres @ map_T_odom[:2, :2].T + map_T_odom[:2, 3]
                cells.append(cell_of(moved, res))
                weights.append(np.asarray(chunk.weight[held], np.float64))
                masks.append(rules.rotate_mask(chunk.viewpoints[held], shift,
                                               fusion.viewpoint_bins))
    if not cells:
        return LandmarkCells(np.zeros((0, 2), np.int64), np.zeros(0, np.float32), res)
    every = np.concatenate(cells)
    order_key = every[:, 1] * (1 << 32) + (every[:, 0] + (1 << 31))
    unique_keys, first, inverse = np.unique(order_key, return_index=True, return_inverse=True)
    weight = np.zeros(unique_keys.size)
    np.add.at(weight, inverse, np.concatenate(weights))
    mask = np.zeros(unique_keys.size, np.uint8)
    np.bitwise_or.at(mask, inverse, np.concatenate(masks))
    confidence = rules.cell_confidence(weight, mask, fusion).astype(np.float32)
    return LandmarkCells(every[first], confidence, res)
