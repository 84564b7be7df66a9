"""Rerun recordings of the map: `crossmaps map export --format rrd` and `crossmaps up --rerun`.

Everything is logged under `map/` in map metres, on the timeline `sensor_time` (seconds of the
map's sensor clock); `map` itself carries a y flip, so that Rerun's 2D views (y down) show north
up. Entities:

- `map/heatmap/<memory>/<text>`: the question's heatmap H as an RGBA image (viridis over its own
  range, transparent where unobserved), placed by a transform: pixel (column, row) is the cell
  whose lower-left corner is origin + (column, row) * resolution;
- `map/confidence/<memory>`: cell confidence in [0, 1] as a grey image, placed the same way;
- `map/landmarks`: the LTM's cells as points (composed over rovers; brighter = more confident);
- `map/targets/<memory>/<text>`: the question's targets as points labelled by rank;
- `map/rovers/<rover>/track` (a line strip) and `map/rovers/<rover>/pose` (a point and a heading
  arrow), from a running stack;
- `rovers/<rover>/rgb` and `rovers/<rover>/depth`: the frames, where asked for.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

logger = logging.getLogger(__name__)

APPLICATION_ID = "crossmaps"
TIMELINE = "sensor_time"


def _viridis_rgba(values: NDArray[np.floating]) -> NDArray[np.uint8]:
    """RGBA viridis of a grid over its own range, alpha 0 where NaN (rows as given)."""
    observed = np.isfinite(values)
    if not observed.any():
        return np.zeros((*values.shape, 4), np.uint8)
    lo, hi = float(np.min(values[observed])), float(np.max(values[observed]))
    scaled = np.where(observed, (values - lo) / (hi - lo) if hi > lo else 0.5, 0.0)
    levels = np.rint(np.clip(scaled, 0, 1) * 255).astype(np.uint8)
    rgb = cv2.applyColorMap(levels, cv2.COLORMAP_VIRIDIS)[..., ::-1]
    return np.dstack([rgb, np.where(observed, 255, 0).astype(np.uint8)])


class MapRecording:
    """A Rerun recording stream writing to a file (`target` a path) or to a viewer it spawns
    (`target` "spawn")."""

    def __init__(self, target: str | Path, recording_name: str = "crossmaps") -> None:
        import rerun as rr

        self.rr = rr
        self.stream = rr.RecordingStream(APPLICATION_ID)
        self.stream.send_recording_name(recording_name)
        if str(target) == "spawn":
            self.stream.spawn()
        else:
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            self.stream.save(str(target))
        self.stream.log("map", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)

    def _path(self, *parts: str) -> str:
        return "/".join(self.rr.escape_entity_path_part(p) for p in parts)

    def at(self, stamp_s: float) -> None:
        """What is logged next happened at sensor time `stamp_s`."""
        self.stream.set_time(TIMELINE, duration=float(stamp_s))

    def _grid_image(self, path: str, image: NDArray[np.uint8], origin_m: Sequence[float],
                    resolution_m: float) -> None:
        rr = self.rr
        self.stream.log(path, rr.Image(np.ascontiguousarray(image)), rr.Transform3D(
            translation=[float(origin_m[0]), float(origin_m[1]), 0.0],
            scale=[resolution_m, resolution_m, 1.0]))

    def heatmap(self, memory: str, text: str, values: NDArray[np.floating],
                origin_m: Sequence[float], resolution_m: float) -> None:
        """A heatmap grid (row 0 = the lowest y, NaN unobserved)."""
        self._grid_image(self._path("map", "heatmap", memory, text), _viridis_rgba(values),
                         origin_m, resolution_m)

    def confidence(self, memory: str, values: NDArray[np.floating], origin_m: Sequence[float],
                   resolution_m: float) -> None:
        """A confidence grid in [0, 1] (NaN unobserved) as grey with alpha."""
        observed = np.isfinite(values)
        grey = np.rint(np.clip(np.where(observed, values, 0.0), 0, 1) * 255).astype(np.uint8)
        image = np.dstack([grey, grey, grey, np.where(observed, 255, 0).astype(np.uint8)])
        self._grid_image(self._path("map", "confidence", memory), image, origin_m, resolution_m)

    def landmarks(self, centres_m: NDArray[np.floating], confidence: NDArray[np.floating],
                  resolution_m: float) -> None:
        level = np.rint(80 + 175 * np.clip(np.asarray(confidence, np.float64), 0, 1))
        colours = np.repeat(level.astype(np.uint8)[:, None], 3, axis=1)
        self.stream.log("map/landmarks", self.rr.Points2D(
            np.asarray(centres_m, np.float32).reshape(-1, 2), colors=colours,
            radii=resolution_m / 2))

    def targets(self, memory: str, text: str, xy_m: NDArray[np.floating]) -> None:
        points = np.asarray(xy_m, np.float32).reshape(-1, 2)
        self.stream.log(self._path("map", "targets", memory, text), self.rr.Points2D(
            points, labels=[str(i + 1) for i in range(len(points))], radii=0.12,
            colors=[(255, 82, 82)] + [(255, 255, 255)] * (len(points) - 1)))

    def rover(self, rover_id: str, x_m: float, y_m: float, yaw_rad: float,
              track_m: NDArray[np.floating]) -> None:
        rr = self.rr
        self.stream.log(self._path("map", "rovers", rover_id, "track"),
                        rr.LineStrips2D([np.asarray(track_m, np.float32).reshape(-1, 2)]))
        self.stream.log(self._path("map", "rovers", rover_id, "pose"),
                        rr.Points2D([[x_m, y_m]], labels=[rover_id], radii=0.1),
                        rr.Arrows2D(origins=[[x_m, y_m]],
                                    vectors=[[0.4 * math.cos(yaw_rad), 0.4 * math.sin(yaw_rad)]]))

    def frame(self, rover_id: str, rgb: NDArray[np.uint8], depth_m: NDArray[np.floating]) -> None:
        rr = self.rr
        self.stream.log(self._path("rovers", rover_id, "rgb"), rr.Image(rgb))
        self.stream.log(self._path("rovers", rover_id, "depth"),
                        rr.DepthImage(np.nan_to_num(np.asarray(depth_m, np.float32)), meter=1.0))

    def close(self) -> None:
        self.stream.flush()
        self.stream.disconnect()

    def __enter__(self) -> MapRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_entities(path: str | Path) -> dict[str, dict[str, int]]:
    """Per entity path of an .rrd file: for each component column, the number of values it
    holds over every row (points, strips, images...), so a test or a user can check a file."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, int]] = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        counts = out.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if ":" not in name or name.startswith("rerun."):
                continue
            column = batch.column(name)
            total = 0
            for row in column.to_pylist():
                total += len(row) if isinstance(row, list) else int(row is not None)
            counts[name] = counts.get(name, 0) + total
    return out
